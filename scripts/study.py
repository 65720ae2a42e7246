"""
Learning study on the grasping env: one run of an algorithm (offline phase, then the paper's online protocol) with
held-out evaluations along the way. Every evaluation prints one ``[study]`` line and appends a JSON record to
``--out``; ``scripts/study_report.py`` aggregates the records over seeds (IQM and 95% bootstrap CIs).

    python scripts/study.py --name sq --algo simplified_q --seed 0 --offline-steps 5000 --offline-evals 2500 5000 \\
        --episodes 200 --eval-every 50 --kwargs '{"cql_alpha": 1.0}' --out results/study/records.jsonl

Evaluation attempt ``k`` is reset with seed ``1_000_000 + k`` (never a training or demo seed); deterministic actions.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from torch import nn

import sb3_simplified_q.envs  # noqa: F401 - registers the envs
from sb3_simplified_q import ALGOS
from sb3_simplified_q.common.evaluation import evaluate_policy_success
from sb3_simplified_q.envs import ensure_demos

EVAL_SEED = 1_000_000
#: The CPU-scale base configuration of the study (state mode); ``--kwargs`` overrides any entry
BASE_KWARGS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "batch_size": 256,
    "buffer_size": 100_000,
    "train_freq": (1, "episode"),
    "gradient_steps": 60,
    "n_steps": 3,
    "gamma": 0.99,
    "ent_coef": "auto_0.01",
    "cql_alpha": 1.0,
    "ntk_coef": 0.2,
    "policy_kwargs": {
        "net_arch": {"pi": [64, 64], "qf": [256, 256]},
        "activation_fn": nn.Tanh,
        "critic_activation_fn": nn.ReLU,
    },
}
#: Keys of BASE_KWARGS that BC takes
BC_KEYS = ("learning_rate", "batch_size", "buffer_size")


class OnlineStudyCallback(BaseCallback):
    """
    Counts online attempts (with their success and P-stop), evaluates the policy every ``eval_every`` attempts
    (after that attempt's gradient steps) and stops training after ``n_episodes`` attempts.
    """

    def __init__(self, n_episodes: int, eval_every: int, evaluate: Any):
        super().__init__()
        self.n_episodes, self.eval_every, self.evaluate = n_episodes, eval_every, evaluate
        self.episodes, self.successes, self.p_stops = 0, [], []
        self.stop = False

    def _on_rollout_start(self) -> None:
        if self.episodes > 0 and self.episodes % self.eval_every == 0 and self.episodes < self.n_episodes:
            self.evaluate(self.episodes, self.successes[-self.eval_every :], self.p_stops[-self.eval_every :])
        self.stop = self.episodes >= self.n_episodes

    def _on_step(self) -> bool:
        if self.stop:
            return False
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done:
                self.episodes += 1
                self.successes.append(bool(info.get("is_success", False)))
                self.p_stops.append(bool(info.get("p_stop", False)))
        return True


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--name", required=True, help="Name of the configuration (a column of the report)")
    parser.add_argument("--algo", default="simplified_q", choices=sorted(ALGOS))
    parser.add_argument("--env", default="VacuumGraspState-v0")
    parser.add_argument("--env-kwargs", default="{}", help="JSON keyword arguments of gym.make")
    parser.add_argument("--demos", default=None, help="Demo file (default demos/<env>_50.hdf5, recorded when missing)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--offline-steps", type=int, default=5000)
    parser.add_argument("--offline-evals", type=int, nargs="*", default=None, help="Offline steps to evaluate at")
    parser.add_argument("--episodes", type=int, default=200, help="Online attempts (0: offline only)")
    parser.add_argument("--eval-every", type=int, default=50, help="Online attempts between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--kwargs", default="{}", help="JSON overrides of the algorithm's keyword arguments")
    parser.add_argument("--out", default="results/study/records.jsonl")
    parser.add_argument("--threads", type=int, default=1)
    return parser.parse_args(argv)


def build_model(args: argparse.Namespace, env: gym.Env, demos: str) -> Any:
    overrides = json.loads(args.kwargs)
    kwargs = {**BASE_KWARGS, **overrides}
    if "policy_kwargs" in overrides:
        kwargs["policy_kwargs"] = {**BASE_KWARGS["policy_kwargs"], **overrides["policy_kwargs"]}
    for key in ("activation_fn", "critic_activation_fn"):
        if isinstance(kwargs["policy_kwargs"].get(key), str):
            kwargs["policy_kwargs"][key] = getattr(nn, kwargs["policy_kwargs"][key])
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    if args.algo == "bc":
        bc_kwargs = {key: kwargs[key] for key in BC_KEYS if key in kwargs}
        bc_kwargs["policy_kwargs"] = kwargs["policy_kwargs"]  # the same actor (the critic entries are ignored)
        return ALGOS["bc"]("MultiInputPolicy", env, demos=demos, seed=args.seed, **bc_kwargs)
    return ALGOS[args.algo]("MultiInputPolicy", env, demos=demos, seed=args.seed, **kwargs)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    th.set_num_threads(args.threads)
    env_kwargs = json.loads(args.env_kwargs)
    demos = ensure_demos(args.demos or f"demos/{args.env}_50.hdf5", args.env, env_kwargs, n=50, verbose=0)
    env = gym.make(args.env, **env_kwargs)
    env.reset(seed=args.seed)
    eval_env = gym.make(args.env, **env_kwargs)
    model = build_model(args, env, demos)
    model.set_logger(configure(None, []))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    start = time.time()

    def evaluate(phase: str, offline_steps: int, attempts: int, train_success: list[bool], train_p_stop: list[bool]) -> None:
        result = evaluate_policy_success(model, eval_env, n_episodes=args.eval_episodes, seed=EVAL_SEED)
        stats = {key: value for key, value in model.logger.name_to_value.items() if key.startswith("train/")}
        record = {
            "name": args.name,
            "algo": args.algo,
            "env": args.env,
            "seed": args.seed,
            "phase": phase,
            "offline_steps": offline_steps,
            "attempts": attempts,
            "success": result["success_rate"],
            "p_stop": result["p_stop_rate"],
            "mean_return": result["mean_return"],
            "train_success": sum(train_success) / len(train_success) if train_success else None,
            "train_p_stop": sum(train_p_stop) / len(train_p_stop) if train_p_stop else None,
            "q_mean": stats.get("train/q_mean"),
            "ent_coef": stats.get("train/ent_coef"),
            "wall_s": round(time.time() - start, 1),
            "kwargs": args.kwargs,
        }
        with open(args.out, "a") as file:
            file.write(json.dumps(record) + "\n")
        extra = "" if record["train_success"] is None else f" train_success={record['train_success']:.2f}"
        print(
            f"[study] {args.name} seed={args.seed} {phase} offline={offline_steps} attempts={attempts} "
            f"success={record['success']:.2f} p_stop={record['p_stop']:.2f} return={record['mean_return']:.1f}{extra} "
            f"q={record['q_mean']} ent={record['ent_coef']} wall={record['wall_s']}s",
            flush=True,
        )

    evals = sorted(set(args.offline_evals or [args.offline_steps]))
    done = 0
    for step in evals:
        if step > done:
            model.learn_offline(step - done) if args.algo != "bc" else model.learn(step - done)
            done = step
        evaluate("offline", done, 0, [], [])
    if args.episodes > 0 and args.algo != "bc":
        model._offline_steps_done = max(model._offline_steps_done, done)
        callback = OnlineStudyCallback(
            args.episodes, args.eval_every, lambda k, s, p: evaluate("online", done, k, s, p)
        )
        model.learn(total_timesteps=10 * 60 * args.episodes, callback=callback)
        last = args.episodes % args.eval_every or args.eval_every
        evaluate("online", done, callback.episodes, callback.successes[-last:], callback.p_stops[-last:])


if __name__ == "__main__":
    main()
