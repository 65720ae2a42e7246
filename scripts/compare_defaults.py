"""
Out-of-the-box comparison without demonstrations: SB3's SAC and ``SimplifiedQ`` with every setting at its default
(``"auto"``: SAC's settings when there are no demos), the same env, seed and budget, in one run.

    python scripts/compare_defaults.py [--env Pendulum-v1] [--steps 5000] [--seeds 0 1 2]

Prints one line per algorithm and seed (mean return over 10 evaluation episodes) and the means over seeds.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_simplified_q import SimplifiedQ


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    returns: dict[str, list[float]] = {"SAC": [], "SimplifiedQ": []}
    for seed in args.seeds:
        for name, cls in (("SAC", SAC), ("SimplifiedQ", SimplifiedQ)):
            model = cls("MlpPolicy", args.env, seed=seed)
            model.learn(args.steps)
            mean, std = evaluate_policy(model, model.get_env(), n_eval_episodes=10, deterministic=True)
            returns[name].append(float(mean))
            head = f"[defaults] {args.env} {name} seed={seed} steps={args.steps}"
            print(f"{head}: mean return {mean:.1f} +- {std:.1f}", flush=True)
    line = ", ".join(f"{name} {np.mean(values):.1f}" for name, values in returns.items())
    print(f"[defaults] {args.env} {args.steps} steps, mean over seeds {args.seeds}: {line}")


if __name__ == "__main__":
    main()
