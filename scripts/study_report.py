"""
Aggregate the records of ``scripts/study.py`` over seeds: for each configuration and evaluation point, the success
and P-stop rates over seeds as IQM and mean with 95% stratified bootstrap CIs (rliable), and the pooled success over
all evaluation attempts with its Wilson 95% interval (and the sampled actions' success where ``study.py
--eval-stochastic`` recorded it); then, per configuration with an online phase, the paper's
ablation metric: the success and P-stop rates over all training attempts of the online phase (``[overall]`` lines);
then, per configuration with several offline evaluations, the best evaluation of each seed (the paper's protocol:
the best checkpoint) beside its last one (``[best]`` lines).

    python scripts/study_report.py results/study/records.jsonl [--names sq bc] [--min-seeds 3]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

import numpy as np

from sb3_simplified_q.common.aggregation import aggregate_scores
from sb3_simplified_q.common.plotting import wilson_interval


def read_records(paths: list[str]) -> list[dict]:
    records = []
    for path in paths:
        with open(path) as file:
            records += [json.loads(line) for line in file if line.strip()]
    return records


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("records", nargs="+")
    parser.add_argument("--names", nargs="*", default=None, help="Configurations to report (default: all)")
    parser.add_argument("--min-seeds", type=int, default=1)
    args = parser.parse_args(argv)
    groups: dict[tuple, dict[int, dict]] = defaultdict(dict)
    for record in read_records(args.records):
        if args.names and record["name"] not in args.names:
            continue
        key = (record["name"], record["env"], record["phase"], record["offline_steps"], record["attempts"])
        groups[key][record["seed"]] = record  # a rerun of a seed replaces the earlier record
    for key in sorted(groups, key=lambda k: (k[0], k[1], k[2] != "offline", k[3], k[4])):
        runs = groups[key]
        if len(runs) < args.min_seeds:
            continue
        name, env, phase, offline_steps, attempts = key
        seeds = sorted(runs)
        success = np.array([[runs[s]["success"]] for s in seeds])
        p_stop = np.array([[runs[s]["p_stop"]] for s in seeds])
        stats = aggregate_scores({"success": success, "p_stop": p_stop}, reps=2000)
        n_eval = sum(runs[x].get("eval_episodes", 50) for x in seeds)
        low, high = wilson_interval(success.mean(), n_eval)
        s, p = stats["success"], stats["p_stop"]
        train = [runs[x]["train_success"] for x in seeds if runs[x].get("train_success") is not None]
        train_text = f" train_success_mean={np.mean(train):.2f}" if train else ""
        sampled = [runs[x].get("success_stochastic") for x in seeds]
        if all(v is not None for v in sampled):  # (study.py --eval-stochastic)
            train_text += f" stochastic mean {np.mean(sampled):.2f} (per seed {' '.join(f'{v:.2f}' for v in sampled)})"
        print(
            f"[report] {name} {env} {phase} offline={offline_steps} attempts={attempts} seeds={seeds} "
            f"success IQM {s['iqm']:.2f} [{s['iqm_ci'][0]:.2f}, {s['iqm_ci'][1]:.2f}] mean {s['mean']:.2f} "
            f"(per seed {' '.join(f'{v:.2f}' for v in success[:, 0])}; pooled 95% {low:.2f}-{high:.2f}) "
            f"p_stop mean {p['mean']:.2f} [{p['mean_ci'][0]:.2f}, {p['mean_ci'][1]:.2f}]{train_text}"
        )

    overall(list(groups.values()), args.min_seeds)
    best_and_last(list(groups.values()), args.min_seeds)


def best_and_last(groups: list[dict[int, dict]], min_seeds: int) -> None:
    """Per configuration with more than one offline evaluation: each seed's best and last offline success."""
    curves: dict[tuple[str, str], dict[int, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for runs in groups:
        for seed, record in runs.items():
            if record["phase"] == "offline":
                curves[(record["name"], record["env"])][seed].append(record)
    for (name, env), per_seed in sorted(curves.items()):
        seeds = sorted(per_seed)
        if len(seeds) < min_seeds or all(len(per_seed[seed]) < 2 for seed in seeds):
            continue
        best, last, at = [], [], []
        for seed in seeds:
            records = sorted(per_seed[seed], key=lambda r: r["offline_steps"])
            top = max(records, key=lambda r: r["success"])
            best.append(top["success"])
            at.append(top["offline_steps"])
            last.append(records[-1]["success"])
        steps = sorted({r["offline_steps"] for seed in seeds for r in per_seed[seed]})
        print(
            f"[best] {name} {env} seeds={seeds} evaluations at {steps}: best mean {np.mean(best):.2f} (per seed "
            f"{' '.join(f'{v:.2f}@{k}' for v, k in zip(best, at))}), last mean {np.mean(last):.2f} (per seed "
            f"{' '.join(f'{v:.2f}' for v in last)})"
        )


def overall(groups: list[dict[int, dict]], min_seeds: int) -> None:
    """Per configuration: training success and P-stop rates over all online attempts (the paper's ablation metric)."""
    blocks: dict[str, dict[int, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for runs in groups:
        for seed, record in runs.items():
            if record["phase"] == "online" and record.get("train_success") is not None:
                blocks[record["name"]][seed].append(record)
    for name in sorted(blocks):
        per_seed = blocks[name]
        if len(per_seed) < min_seeds:
            continue
        seeds = sorted(per_seed)
        rates = {}
        for key in ("train_success", "train_p_stop"):
            # blocks of attempts between evaluations, weighted by their numbers of attempts
            rates[key] = []
            for seed in seeds:
                records = sorted(per_seed[seed], key=lambda r: r["attempts"])
                sizes = np.diff([0] + [r["attempts"] for r in records])
                rates[key].append(float(np.average([r[key] for r in records], weights=sizes)))
        attempts = [max(r["attempts"] for r in per_seed[seed]) for seed in seeds]
        low, high = wilson_interval(np.mean(rates["train_success"]), sum(attempts))
        print(
            f"[overall] {name} seeds={seeds} attempts={attempts[0]} training success mean "
            f"{np.mean(rates['train_success']):.3f} (per seed {' '.join(f'{v:.2f}' for v in rates['train_success'])}; "
            f"pooled 95% {low:.2f}-{high:.2f}) P-stop mean {np.mean(rates['train_p_stop']):.3f} "
            f"(per seed {' '.join(f'{v:.2f}' for v in rates['train_p_stop'])})"
        )


if __name__ == "__main__":
    main()
