"""
Evaluate a saved model: success rate over N rollouts of a registered env.

Example::

    python scripts/evaluate.py --algo simplified_q --model logs/sq_lift.zip --env RobomimicLift-v0 --n 50
    python scripts/evaluate.py --algo bc --model bc_can.zip --env RobomimicCan-v0 --env-kwargs horizon=mh
    python scripts/evaluate.py --algo simplified_q --model m.zip --env RobomimicCan-v0 --n 0 --diagnostics demos/can.hdf5

``--diagnostics DEMOS`` prints the policy diagnostics of ``policy_diagnostics`` on 1000 state-action pairs of a demo
file: per action dimension the deterministic action's error and sign agreement, the critic's slope, the BC term's
force and the spread of the sampled actions (``action_std``, the pre-tanh standard deviation), and Q(data) / Q(pi) /
Q(uniform); ``--n 0`` skips the rollouts. ``--select-by-critic K`` acts with the best of K sampled actions and the
deterministic one by the critic's ensemble minimum (``CriticSelectedPolicy``).

Aggregate runs over seeds (run folders with ``summary.json``, sweep folders or results tables): interquartile mean
(IQM) of the success and P-stop rates with 95% stratified bootstrap confidence intervals, and the probability of
improvement of one algorithm over another (rliable), as a table and a JSON file. ``--reevaluate`` rolls out every
run's saved model again over ``--n`` attempts (runs without rates are always evaluated)::

    python scripts/evaluate.py --runs sweeps/grasp_state --compare simplified_q:dr3 --out sweeps/grasp_state/eval.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym
import torch as th

import sb3_simplified_q.envs  # noqa: F401  (registers the envs)
from sb3_simplified_q import ALGOS
from sb3_simplified_q.common.aggregation import aggregate_scores, probability_of_improvement
from sb3_simplified_q.common.diagnostics import policy_diagnostics, sample_state_actions
from sb3_simplified_q.common.evaluation import CriticSelectedPolicy, evaluate_policy_success
from sb3_simplified_q.common.results import read_runs, score_matrices
from sb3_simplified_q.data import load_demos

sys.path.insert(0, str(Path(__file__).resolve().parent))
from collect_demos import parse_env_kwargs


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=sorted(ALGOS), help="Algorithm the model was trained with")
    parser.add_argument("--model", help="Saved model (.zip)")
    parser.add_argument("--env", help="Registered env id, e.g. RobomimicLift-v0")
    parser.add_argument("--n", type=int, default=50, help="Number of rollouts (0: none, with --diagnostics)")
    parser.add_argument("--seed", type=int, default=0, help="Seed of the first rollout (rollout k uses seed + k)")
    parser.add_argument("--stochastic", action="store_true", help="Sample actions instead of the deterministic ones")
    parser.add_argument(
        "--select-by-critic",
        type=int,
        default=0,
        metavar="K",
        help="Act with the best of K sampled actions and the deterministic one by the critic (CriticSelectedPolicy)",
    )
    parser.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY=VALUE", help="Keyword arguments of gym.make")
    parser.add_argument("--runs", nargs="*", default=[], help="Aggregate these runs (folders or results tables)")
    parser.add_argument("--reevaluate", action="store_true", help="Roll out every run's model again (with --runs)")
    parser.add_argument("--compare", nargs="*", default=None, metavar="A:B", help="Probability that A improves on B")
    parser.add_argument("--reps", type=int, default=2000, help="Bootstrap resamples of the confidence intervals")
    parser.add_argument("--out", help="JSON file of the aggregate (with --runs)")
    parser.add_argument("--diagnostics", metavar="DEMOS", help="Print the policy diagnostics on this demo file's pairs")
    args = parser.parse_args(argv)
    if args.runs:
        return aggregate(args)
    if not (args.algo and args.model and args.env):
        parser.error("give --algo, --model and --env (one model), or --runs (aggregate over seeds)")
    env_kwargs = parse_env_kwargs(args.env_kwargs)
    if args.n < (0 if args.diagnostics else 1):
        parser.error(f"--n must be at least {0 if args.diagnostics else 1}, got {args.n}")
    results: dict[str, Any] = {}
    if args.n > 0:
        results = evaluate_model(
            args.algo, args.model, args.env, env_kwargs, args.n, not args.stochastic, args.seed, args.select_by_critic
        )
        print(
            f"{args.env} {env_kwargs or ''} {args.algo} {args.model}: success rate {results['success_rate']:.1%} "
            f"over {args.n} rollouts, P-stop rate {results['p_stop_rate']:.1%}, mean return {results['mean_return']:.3f}, "
            f"mean length {results['mean_length']:.1f}"
        )
    if args.diagnostics:
        results["diagnostics"] = demo_diagnostics(args.algo, args.model, args.env, env_kwargs, args.diagnostics)
        print(f"{args.model} on {args.diagnostics}:")
        for key, value in results["diagnostics"].items():
            text = " ".join(f"{v:.4g}" for v in value) if hasattr(value, "__len__") else f"{value:.4g}"
            print(f"  {key}: {text}")
    return results


def demo_diagnostics(
    algo: str, model_path: str, env_id: str, env_kwargs: dict[str, Any], demos: str, n: int = 1000, seed: int = 0
) -> dict[str, Any]:
    """
    Load a saved model with its env, put a demo file into its (empty) demo store and return ``policy_diagnostics`` on
    ``n`` of its state-action pairs (drawn with ``seed``).
    """
    env = gym.make(env_id, **env_kwargs)
    try:
        model = ALGOS[algo].load(model_path, env=env, device="cpu")
        model.replay_buffer.add_demos(load_demos(demos), source=demos)
        observations, actions = sample_state_actions(model.replay_buffer, n=n, seed=seed, offline=True)
        return policy_diagnostics(model, observations, actions)
    finally:
        env.close()


def evaluate_model(
    algo: str,
    model_path: str,
    env_id: str,
    env_kwargs: dict[str, Any],
    n: int,
    deterministic: bool,
    seed: int,
    select_by_critic: int = 0,
) -> dict[str, Any]:
    """
    Load a saved model and roll it out ``n`` times (see ``evaluate_policy_success``); with ``select_by_critic`` K > 0
    it acts with the best of K sampled actions and its deterministic one by the critic (``CriticSelectedPolicy``,
    torch seeded with ``seed``).
    """
    model = ALGOS[algo].load(model_path, device="cpu")
    env = gym.make(env_id, **env_kwargs)
    try:
        if select_by_critic > 0:
            th.manual_seed(seed)
            policy = CriticSelectedPolicy(model, n_samples=select_by_critic)
            return evaluate_policy_success(policy, env, n_episodes=n, seed=seed)
        return evaluate_policy_success(model, env, n_episodes=n, deterministic=deterministic, seed=seed)
    finally:
        env.close()


def _interval(stats: dict[str, Any], key: str) -> str:
    low, high = stats[f"{key}_ci"]
    return f"{stats[key]:.3f} [{low:.3f}, {high:.3f}]"


def aggregate(args: argparse.Namespace) -> dict[str, Any]:
    """IQM and CIs of the success and P-stop rates per algorithm, and probabilities of improvement, over runs."""
    runs = read_runs(args.runs)
    for run in runs:
        if args.reevaluate or run.get("success_rate") in (None, ""):
            if not run.get("model") or not os.path.isfile(run["model"]):
                raise FileNotFoundError(f"Run {run['run_dir']} has no saved model to evaluate")
            results = evaluate_model(run["algo"], run["model"], run["env_id"], {}, args.n, not args.stochastic, args.seed)
            run.update(success_rate=results["success_rate"], p_stop_rate=results["p_stop_rate"], eval_episodes=args.n)
    success, envs = score_matrices(runs, "success_rate")
    p_stop, _ = score_matrices(runs, "p_stop_rate")
    algos = sorted(success)
    if args.compare is None:
        pairs = list(itertools.permutations(algos, 2))
    else:
        pairs = [tuple(spec.split(":")) for spec in args.compare]
        if any(len(pair) != 2 for pair in pairs):
            raise ValueError(f"--compare takes A:B pairs, got {args.compare}")
    safety = {algo: -scores for algo, scores in p_stop.items()}
    report: dict[str, Any] = {
        "envs": envs,
        "success_rate": aggregate_scores(success, reps=args.reps, seed=args.seed),
        "p_stop_rate": aggregate_scores(p_stop, reps=args.reps, seed=args.seed),
        "probability_of_improvement": {
            "success_rate": probability_of_improvement(success, pairs, reps=args.reps, seed=args.seed),
            # lower is better: the probability that A P-stops less often than B
            "p_stop_rate": probability_of_improvement(safety, pairs, reps=args.reps, seed=args.seed),
        },
        "runs": runs,
    }
    print(f"Envs: {', '.join(envs)} (IQM over runs and envs, 95% stratified bootstrap CI)")
    print("| algorithm | runs | success rate | P-stop rate |")
    print("| --- | --- | --- | --- |")
    for algo in algos:
        stats = report["success_rate"][algo]
        print(f"| {algo} | {stats['n_runs']} | {_interval(stats, 'iqm')} | {_interval(report['p_stop_rate'][algo], 'iqm')} |")
    if pairs:
        print("| comparison | P(higher success rate) | P(lower P-stop rate) |")
        print("| --- | --- | --- |")
        for key, stats in report["probability_of_improvement"]["success_rate"].items():
            safer = report["probability_of_improvement"]["p_stop_rate"][key]
            print(
                f"| {key} | {stats['probability']:.3f} [{stats['ci'][0]:.3f}, {stats['ci'][1]:.3f}] | "
                f"{safer['probability']:.3f} [{safer['ci'][0]:.3f}, {safer['ci'][1]:.3f}] |"
            )
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as file:
            json.dump(report, file, indent=2, default=str)
        print(f"Wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
