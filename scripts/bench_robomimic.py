"""
Benchmark the robomimic tasks: env steps per second, and the scripted demonstrators' success rates and mean
episode lengths for PH (horizon 400) and MH (horizon 500).

Example::

    python scripts/bench_robomimic.py --attempts 20
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np

import sb3_simplified_q.envs  # noqa: F401  (registers the envs)
from sb3_simplified_q.common.evaluation import evaluate_policy_success
from sb3_simplified_q.envs.robomimic_tasks import RobomimicDemonstrator

TASKS = ("Lift", "Can", "Square")


def steps_per_second(env_id: str, n_steps: int, seed: int = 0) -> float:
    """Env steps per second with uniformly random actions (resets excluded)."""
    env = gym.make(env_id)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(n_steps)]
    elapsed = 0.0
    for action in actions:
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        elapsed += time.perf_counter() - start
        if terminated or truncated:
            env.reset()
    env.close()
    return n_steps / elapsed


def demonstrator_figures(env_id: str, quality: str, attempts: int, seed: int = 0) -> dict[str, float]:
    """Success rate and episode lengths of the scripted demonstrator over ``attempts`` episodes."""
    env = gym.make(env_id, horizon=quality)
    start = time.perf_counter()
    results = evaluate_policy_success(RobomimicDemonstrator(env, quality=quality, seed=seed), env, attempts, seed=seed)
    elapsed = time.perf_counter() - start
    env.close()
    lengths = np.array(results["lengths"])[np.array(results["successes"])]
    return {
        "success_rate": results["success_rate"],
        "mean_length": float(lengths.mean()) if lengths.size else float("nan"),
        "std_length": float(lengths.std()) if lengths.size else float("nan"),
        "seconds": elapsed,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--attempts", type=int, default=20, help="Demonstrator episodes per task and quality")
    parser.add_argument("--steps", type=int, default=1000, help="Steps of the speed measurement")
    parser.add_argument("--tasks", nargs="*", default=list(TASKS), choices=TASKS)
    args = parser.parse_args(argv)
    print(f"load average before: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)")
    for task in args.tasks:
        print(f"Robomimic{task}-v0: {steps_per_second(f'Robomimic{task}-v0', args.steps):.0f} steps/s (random actions)")
    for task in args.tasks:
        for quality in ("ph", "mh"):
            figures = demonstrator_figures(f"Robomimic{task}-v0", quality, args.attempts)
            print(
                f"Robomimic{task}-v0 {quality.upper()}: success {figures['success_rate']:.0%} of {args.attempts}, "
                f"length of successes {figures['mean_length']:.0f} +- {figures['std_length']:.0f} steps "
                f"({figures['seconds']:.0f} s)"
            )
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
