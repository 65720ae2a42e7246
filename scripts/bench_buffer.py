"""Benchmark DictDemoReplayBuffer against SB3's DictReplayBuffer: sample() throughput and bytes per transition.

Observations: a 64x64x3 uint8 image (channel-first, as SB3's VecTransposeImage gives it to the algorithm) and a 20-d
float32 vector; 7-d actions; 60-step episodes. Both buffers hold the same online transitions; the demo buffer also
holds 50 demo episodes and samples half of each batch from them (3-step returns). Timings are medians over rounds
that alternate between the buffers, so both see the same machine load.

    python scripts/bench_buffer.py [--transitions 10000] [--rounds 7] [--calls 20]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer

from sb3_simplified_q.data.buffers import DictDemoReplayBuffer
from sb3_simplified_q.data.datasets import DemoDataset, Episode

EPISODE_LENGTH = 60
OBS_SPACE = spaces.Dict(
    {"image": spaces.Box(0, 255, (3, 64, 64), np.uint8), "state": spaces.Box(-np.inf, np.inf, (20,), np.float32)}
)
ACTION_SPACE = spaces.Box(-1, 1, (7,), np.float32)


def observation(rng: np.random.Generator, pool: np.ndarray) -> dict[str, np.ndarray]:
    return {"image": pool[rng.integers(len(pool))][None], "state": rng.normal(size=(1, 20)).astype(np.float32)}


def fill(buffers: list, n_transitions: int, rng: np.random.Generator, pool: np.ndarray) -> None:
    obs = observation(rng, pool)
    for t in range(n_transitions):
        next_obs = observation(rng, pool)
        done = np.array([(t + 1) % EPISODE_LENGTH == 0])
        infos = [{"TimeLimit.truncated": bool(done[0])}]
        action, reward = rng.uniform(-1, 1, (1, 7)).astype(np.float32), rng.normal(size=1).astype(np.float32)
        for buffer in buffers:
            buffer.add(obs, next_obs, action, reward, done, infos)
        obs = observation(rng, pool) if done[0] else next_obs


def demo_dataset(n_episodes: int, rng: np.random.Generator, pool: np.ndarray) -> DemoDataset:
    episodes = []
    for _ in range(n_episodes):
        frames = [observation(rng, pool) for _ in range(EPISODE_LENGTH + 1)]
        stacked = {key: np.concatenate([frame[key] for frame in frames]) for key in OBS_SPACE.spaces}
        episodes.append(
            Episode(
                observations={key: value[:-1] for key, value in stacked.items()},
                next_observations={key: value[1:] for key, value in stacked.items()},
                actions=rng.uniform(-1, 1, (EPISODE_LENGTH, 7)).astype(np.float32),
                rewards=rng.normal(size=EPISODE_LENGTH).astype(np.float32),
                dones=np.eye(EPISODE_LENGTH, dtype=bool)[-1],
                success=True,
            )
        )
    return DemoDataset(episodes=episodes)


def sb3_nbytes(buffer: DictReplayBuffer) -> int:
    arrays = [*buffer.observations.values(), *buffer.next_observations.values()]
    arrays += [buffer.actions, buffer.rewards, buffer.dones, buffer.timeouts]
    return sum(array.nbytes for array in arrays)


def seconds_per_call(sample, calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        sample()
    return (time.perf_counter() - start) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--transitions", type=int, default=10_000, help="online transitions (and buffer size)")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--calls", type=int, default=20, help="sample() calls per round")
    args = parser.parse_args()
    th.set_num_threads(1)
    rng = np.random.default_rng(0)
    np.random.seed(0)
    pool = rng.integers(0, 256, (256, 3, 64, 64), dtype=np.uint8)

    sb3 = DictReplayBuffer(args.transitions, OBS_SPACE, ACTION_SPACE, device="cpu")
    ours = DictDemoReplayBuffer(args.transitions, OBS_SPACE, ACTION_SPACE, device="cpu", n_steps=3, demo_ratio=0.5)
    fill([sb3, ours], args.transitions, rng, pool)
    ours.add_demos(demo_dataset(50, rng, pool))

    sb3_bytes = sb3_nbytes(sb3) / sb3.size()
    our_bytes = ours.online.nbytes / ours.online_size()
    obs_bytes = sum(int(np.prod(space.shape)) * space.dtype.itemsize for space in OBS_SPACE.spaces.values())
    print(
        f"bytes/transition: SB3 DictReplayBuffer {sb3_bytes:.0f}, DictDemoReplayBuffer {our_bytes:.0f} "
        f"(ratio {our_bytes / sb3_bytes:.3f}; {our_bytes / obs_bytes:.3f}x one observation of {obs_bytes} bytes)"
    )
    for batch_size in (256, 512):
        cases = {
            "sb3": lambda n=batch_size: sb3.sample(n),
            "ours": lambda n=batch_size: ours.sample(n),
            "ours+aug": lambda n=batch_size: ours.sample(n, offline=True),
        }
        times: dict[str, list[float]] = {name: [] for name in cases}
        for _ in range(args.rounds):
            for name, sample in cases.items():
                times[name].append(seconds_per_call(sample, args.calls))
        median = {name: float(np.median(values)) for name, values in times.items()}
        print(
            f"batch {batch_size}: sample() ms: SB3 {median['sb3'] * 1e3:.2f}, ours {median['ours'] * 1e3:.2f} "
            f"(speed ratio SB3/ours {median['sb3'] / median['ours']:.2f}), ours + random shift (offline) "
            f"{median['ours+aug'] * 1e3:.2f} (ratio {median['sb3'] / median['ours+aug']:.2f})"
        )


if __name__ == "__main__":
    main()
