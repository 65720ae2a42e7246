"""
The paper's figures (PNG) from runs and saved models.

Learning curves of the success and P-stop rates per 10 online episodes, IQM over seeds with 95% stratified bootstrap
CIs, one curve per algorithm, from run folders (``summary.json`` + ``episodes.csv``) or sweep tables::

    python scripts/plot.py --runs sweeps/grasp_state --out figures/

Diagnostics of models on the same 512 stored state-action pairs (drawn from the last model's replay buffer: its demo
store, or ``--replay-buffer``): heat maps of min(Phi(s,a)^T Phi(s',a'), 1e4), Q-values against 1/(1-gamma), action
histograms::

    python scripts/plot.py --algo simplified_q --models "after offline=results/main_job/model_offline.zip" \\
        "after online=results/main_job/model.zip" --out figures/
"""

from __future__ import annotations

import argparse
import os
from collections import defaultdict

from sb3_simplified_q import ALGOS
from sb3_simplified_q.common.callbacks import read_episode_log
from sb3_simplified_q.common.diagnostics import sample_state_actions
from sb3_simplified_q.common.plotting import diagnostic_figures, learning_curves_from_logs
from sb3_simplified_q.common.results import read_runs


def parse_models(specs: list[str]) -> dict[str, str]:
    """``LABEL=PATH`` (or a bare path, labelled by its file name) -> {label: path}."""
    models = {}
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep:
            label, path = os.path.splitext(os.path.basename(spec))[0], spec
        if not os.path.isfile(path):
            raise FileNotFoundError(f"Model file {path} not found")
        models[label] = path
    return models


def main(argv: list[str] | None = None) -> list[str]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="*", default=[], help="Run folders, sweep folders or results tables")
    parser.add_argument("--label-by", nargs="+", default=["algo"], help="Run keys that name a curve (e.g. algo env_id)")
    parser.add_argument("--block", type=int, default=10, help="Episodes per point of the learning curves")
    parser.add_argument("--models", nargs="*", default=[], metavar="LABEL=PATH", help="Saved models to diagnose")
    parser.add_argument("--algo", default="simplified_q", choices=sorted(ALGOS), help="Algorithm of --models")
    parser.add_argument("--replay-buffer", help="Replay buffer pickle to draw the state-action pairs from")
    parser.add_argument("--n-pairs", type=int, default=512, help="Number of state-action pairs of the diagnostics")
    parser.add_argument("--seed", type=int, default=0, help="Seed of the draw and of the bootstrap")
    parser.add_argument("--reps", type=int, default=2000, help="Bootstrap resamples of the CIs")
    parser.add_argument("--out", default="figures", help="Folder of the PNG files")
    args = parser.parse_args(argv)
    if not args.runs and not args.models:
        parser.error("nothing to plot: give --runs and/or --models")
    paths = []
    if args.runs:
        logs = defaultdict(list)
        for run in read_runs(args.runs):
            if not run.get("episodes") or not os.path.isfile(run["episodes"]):
                raise FileNotFoundError(f"Run {run['run_dir']} has no episode log (episodes.csv)")
            logs[" ".join(str(run.get(key)) for key in args.label_by)].append(read_episode_log(run["episodes"]))
        paths.append(
            learning_curves_from_logs(
                dict(logs), os.path.join(args.out, "learning_curves.png"), args.block, args.reps, args.seed
            )
        )
    if args.models:
        models = {label: ALGOS[args.algo].load(path, device="cpu") for label, path in parse_models(args.models).items()}
        source = list(models.values())[-1]
        if args.replay_buffer:
            source.load_replay_buffer(args.replay_buffer)
        observations, actions = sample_state_actions(source.replay_buffer, n=args.n_pairs, seed=args.seed)
        paths += diagnostic_figures(models, observations, actions, args.out)
    for path in paths:
        print(f"Wrote {path}")
    return paths


if __name__ == "__main__":
    main()
