"""
Calibrate ``VacuumGrasp-v0``: the scripted demonstrator's success rate, a random policy's P-stop rate, and BC trained
on 50 successful demos, each over the same held-out attempts.

The task is hard enough for the paper's comparison when BC from 50 demos is clearly below the demonstrator (the
paper's real robot: 34% for BC).

Example::

    python scripts/calibrate_vacuum_grasp.py --obs-mode state --gradient-steps 10000
    python scripts/calibrate_vacuum_grasp.py --obs-mode image --gradient-steps 3000
"""

from __future__ import annotations

import argparse
import os
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym
import numpy as np
import torch as th

from sb3_simplified_q.bc import BC
from sb3_simplified_q.envs import collect_demos, make_demonstrator

EVAL_SEED = 10_000  # evaluation attempts use seeds the demos never saw


def evaluate(
    env: gym.Env, policy: Callable[[Any], np.ndarray], n_attempts: int, reset: Callable[[], None] | None = None
) -> dict:
    """
    Run ``n_attempts`` attempts, attempt ``k`` reset with seed ``EVAL_SEED + k``.

    :param env: The env
    :param policy: ``obs -> action``
    :param n_attempts: Number of attempts
    :param reset: Called after each reset (a demonstrator's ``reset``)
    :return: Success rate, P-stop rate, P-stop reasons, mean return and mean length
    """
    successes, returns, lengths, reasons = 0, [], [], Counter()
    for k in range(n_attempts):
        obs, _ = env.reset(seed=EVAL_SEED + k)
        if reset is not None:
            reset()
        total, done, length = 0.0, False, 0
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            total, length, done = total + reward, length + 1, terminated or truncated
        successes += bool(info["is_success"])
        reasons[info["p_stop_reason"]] += bool(info["p_stop"])
        returns.append(total)
        lengths.append(length)
    return {
        "success_rate": successes / n_attempts,
        "p_stop_rate": sum(reasons.values()) / n_attempts,
        "p_stop_reasons": {reason: count for reason, count in reasons.items() if count},
        "mean_return": float(np.mean(returns)),
        "mean_length": float(np.mean(lengths)),
    }


def report(name: str, result: dict) -> None:
    print(
        f"{name:34s}: success {result['success_rate']:6.1%}  P-stop {result['p_stop_rate']:6.1%} {result['p_stop_reasons']}  "
        f"return {result['mean_return']:5.1f}  length {result['mean_length']:4.1f}"
    )


def main(argv: list[str] | None = None) -> dict[str, dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--obs-mode", default="state", choices=["state", "image"])
    parser.add_argument("--n-demos", type=int, default=50)
    parser.add_argument("--n-attempts", type=int, default=50, help="Evaluation attempts per policy")
    parser.add_argument("--gradient-steps", type=int, default=10_000, help="BC gradient steps")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quality", default="ph", choices=["ph", "mh"])
    parser.add_argument("--no-augment", action="store_true", help="BC without DrQ random shifts of the demo images")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    env_kwargs = {"obs_mode": args.obs_mode}
    results: dict[str, dict] = {}
    env = gym.make("VacuumGrasp-v0", **env_kwargs)

    demonstrator = make_demonstrator(env, quality=args.quality, seed=args.seed + 1)
    results["demonstrator"] = evaluate(env, demonstrator, args.n_attempts, demonstrator.reset)
    report(f"demonstrator ({args.quality})", results["demonstrator"])

    env.action_space.seed(args.seed)
    results["random"] = evaluate(env, lambda _: env.action_space.sample(), args.n_attempts)
    report("random (uniform each step)", results["random"])
    rng = np.random.default_rng(args.seed)
    held: list[np.ndarray] = []
    results["random_constant"] = evaluate(
        env, lambda _: held[-1], args.n_attempts, lambda: held.append(rng.uniform(-1, 1, 7).astype(np.float32))
    )
    report("random (one action per attempt)", results["random_constant"])

    start = time.perf_counter()
    dataset, stats = collect_demos("VacuumGrasp-v0", args.n_demos, env_kwargs=env_kwargs, quality=args.quality, seed=args.seed)
    print(
        f"demos: kept {stats['kept']} of {stats['attempts']} attempts (success {stats['success_rate']:.1%}, "
        f"P-stop {stats['p_stop_rate']:.1%}), {len(dataset)} transitions, {time.perf_counter() - start:.0f} s"
    )
    start = time.perf_counter()
    buffer_kwargs = {"augment_offline": not args.no_augment}
    model = BC(
        "MultiInputPolicy", env, demos=dataset, batch_size=args.batch_size, replay_buffer_kwargs=buffer_kwargs, seed=args.seed
    )
    model.learn(args.gradient_steps)
    print(f"BC: {args.gradient_steps} gradient steps in {time.perf_counter() - start:.0f} s")
    results["bc"] = evaluate(env, lambda obs: model.predict(obs, deterministic=True)[0], args.n_attempts)
    augment = "" if args.no_augment or args.obs_mode == "state" else ", DrQ shifts"
    report(f"BC, {args.n_demos} demos, {args.obs_mode} obs{augment}", results["bc"])
    env.close()
    return results


if __name__ == "__main__":
    main()
