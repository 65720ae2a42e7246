"""
Benchmark: asynchronous against serial acting and learning on the real-time grasping env.

``VacuumGraspState-v0`` with ``realtime=True`` (each step takes 0.1 s of wall time, as the robot's 10 Hz loop),
the 50 scripted demos in the demo store, ``--attempts`` attempts of 60 steps and one gradient step per env step
collected (the paper's 60 updates after each attempt), at a critic width where 60 updates take about as long as an
attempt (``--width auto`` measures it first). Serial: SB3's loop (the updates run between attempts while the robot
waits). Async: ``async_learning=True`` with ``async_utd=1`` and ``async_max_lag=60`` (the policy is at most one attempt
behind the serial schedule). Both runs do the same env steps and the same number of updates; the last line reads
``async/serial online wall time: <ratio>`` (the ideal is 0.5 when 60 updates take one attempt's time).

    python scripts/bench_async.py [--attempts 20] [--width auto] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym
import torch as th
from stable_baselines3.common.logger import configure

import sb3_simplified_q.envs  # noqa: F401 - registers the envs
from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.common.performance import keep_freed_memory
from sb3_simplified_q.envs import ensure_demos

ENV_ID = "VacuumGraspState-v0"
ATTEMPT_STEPS = 60
STEP_S = 0.1
WIDTHS = (256, 512, 768, 1024, 1536, 2048)


def make_model(width: int, seed: int, demos: str, **kwargs) -> SimplifiedQ:
    env = gym.make(ENV_ID, realtime=True)
    model = SimplifiedQ(
        "MultiInputPolicy",
        env,
        demos=demos,
        batch_size=256,
        buffer_size=100_000,
        train_freq=(1, "episode"),
        gradient_steps=-1,
        ent_coef=0.01,
        actor_bc_coef=0.4,
        actor_bc_scale="q",
        cql_mode="weighted",
        seed=seed,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], qf=[width, width])),
        **kwargs,
    )
    model.set_logger(configure(None, []))
    return model


def time_updates(width: int, demos: str, n: int = 10) -> float:
    """Seconds per gradient step at this critic width (after two warm-up steps)."""
    model = make_model(width, 0, demos)
    model.train(2, model.batch_size)
    start = time.perf_counter()
    model.train(n, model.batch_size)
    return (time.perf_counter() - start) / n


def run(mode: str, width: int, attempts: int, seed: int, demos: str) -> dict[str, float]:
    kwargs = dict(async_learning=True, async_utd=1.0, async_max_lag=ATTEMPT_STEPS) if mode == "async" else {}
    model = make_model(width, seed, demos, **kwargs)
    updates0 = model._n_updates
    start = time.perf_counter()
    model.learn(total_timesteps=attempts * ATTEMPT_STEPS)
    wall = time.perf_counter() - start
    result = {
        "wall_s": wall,
        "steps": model.num_timesteps,
        "updates": model._n_updates - updates0,
        "attempts": model._episode_num,
    }
    print(
        f"[bench_async] {mode}: width={width} attempts={result['attempts']} steps={result['steps']} "
        f"updates={result['updates']} online wall={wall:.1f}s (env time alone {result['steps'] * STEP_S:.1f}s)",
        flush=True,
    )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--attempts", type=int, default=20)
    parser.add_argument("--width", default="auto", help="Critic width, or 'auto': 60 updates closest to one attempt")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    keep_freed_memory()  # (serial and async alike)
    demos = ensure_demos(f"demos/{ENV_ID}_50.hdf5", ENV_ID, {}, n=50, verbose=0)
    if args.width == "auto":
        per_update = {}
        for width in WIDTHS:
            per_update[width] = time_updates(width, demos)
            print(f"[bench_async] width {width}: 60 updates take {60 * per_update[width]:.2f}s", flush=True)
            if 60 * per_update[width] > ATTEMPT_STEPS * STEP_S:
                break
        width = min(per_update, key=lambda w: abs(60 * per_update[w] - ATTEMPT_STEPS * STEP_S))
    else:
        width = int(args.width)
    print(f"[bench_async] threads={args.threads} critic width={width}", flush=True)
    serial = run("serial", width, args.attempts, args.seed, demos)
    asynchronous = run("async", width, args.attempts, args.seed, demos)
    ideal = max(serial["steps"] * STEP_S, serial["wall_s"] - serial["steps"] * STEP_S) / serial["wall_s"]
    print(f"[bench_async] ideal ratio at these timings: {ideal:.2f}")
    print(f"async/serial online wall time: {asynchronous['wall_s'] / serial['wall_s']:.2f}")


if __name__ == "__main__":
    main()
