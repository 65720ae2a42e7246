"""
The robomimic study of ``docs/robomimic.md``: BC, CQL and Simplified Q offline on the same 50 scripted demos, 3 seeds,
one ``scripts/study.py`` run per (algorithm, task, seed), evaluated on 50 held-out attempts every ``--eval-every``
gradient steps. Each run checkpoints after every evaluation (``--checkpoint``), so the same command started again
resumes the runs where they stopped and skips the finished ones (their last evaluation is in the records).

    python scripts/robomimic_study.py --tasks RobomimicLift-v0 RobomimicCan-v0 --steps 50000 --jobs 2
    python scripts/robomimic_study.py --quality mh ...   # scripted mixed-skill (MH) demos, horizon 500, rm-*-mh-*

``--jobs`` runs at a time, one PyTorch thread each. The records go to ``docs/records/robomimic_study.jsonl``;
``python scripts/study_report.py docs/records/robomimic_study.jsonl`` prints the table, with each seed's best
evaluation (the paper's best checkpoint) beside its last one.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: The study's algorithms: name -> (study.py --algo, --kwargs). Simplified Q and CQL take the package's settings with
#: demonstrations ("auto": the margin penalty, the BC term scaled by the critic's slope, ent_coef 0.01), written out
CONFIGS: dict[str, tuple[str, dict]] = {
    "bc": ("bc", {}),
    "cql": ("cql", {"cql_mode": "margin", "actor_bc_coef": 1.0, "actor_bc_scale": "grad", "ent_coef": 0.01}),
    "sq": ("simplified_q", {"cql_mode": "margin", "actor_bc_coef": 1.0, "actor_bc_scale": "grad", "ent_coef": 0.01}),
}
#: The same with the TD targets raised to the demos' Monte Carlo returns to go (``return_floor``)
CONFIGS.update({f"{name}-floor": (CONFIGS[name][0], {**CONFIGS[name][1], "return_floor": True}) for name in ("cql", "sq")})


def finished(records: str, name: str, env: str, seed: int, steps: int) -> bool:
    """Whether the records hold the run's last evaluation."""
    if not os.path.exists(records):
        return False
    with open(records) as file:
        for line in file:
            record = json.loads(line)
            key = (record["name"], record["env"], record["seed"], record["phase"], record["offline_steps"])
            if key == (name, env, seed, "offline", steps):
                return True
    return False


def run_name(config: str, args: argparse.Namespace) -> str:
    """The records' name of a configuration: ``rm-<config>[-mh]-<steps / 1000>k``."""
    return f"rm-{tag(config, args)}-{args.steps // 1000}k"


def tag(config: str, args: argparse.Namespace) -> str:
    """A configuration and, other than PH, the demos' quality: ``sq``, ``sq-mh``."""
    return config if args.quality == "ph" else f"{config}-{args.quality}"


def command(config: str, env: str, seed: int, args: argparse.Namespace) -> list[str]:
    algo, kwargs = CONFIGS[config]
    evals = [str(step) for step in range(args.eval_every, args.steps + 1, args.eval_every)]
    return [
        sys.executable,
        os.path.join(REPO_ROOT, "scripts", "study.py"),
        "--name", run_name(config, args),
        "--algo", algo,
        "--env", env,
        "--seed", str(seed),
        "--demo-quality", args.quality,
        "--offline-steps", str(args.steps),
        "--offline-evals", *evals,
        "--episodes", "0",
        "--eval-episodes", str(args.eval_episodes),
        "--kwargs", json.dumps(kwargs),
        "--out", args.records,
        "--checkpoint", os.path.join(args.checkpoints, f"{tag(config, args)}-{env}-{seed}"),
        *(["--env-kwargs", json.dumps({"horizon": "mh"})] if args.quality == "mh" else []),  # robomimic's MH horizon
    ]  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["RobomimicLift-v0", "RobomimicCan-v0"])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--quality", default="ph", choices=["ph", "mh"], help="The scripted demonstrator: PH or MH")
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--records", default="docs/records/robomimic_study.jsonl")
    parser.add_argument("--checkpoints", default="results/robomimic_study")
    parser.add_argument("--logs", default="results/robomimic_study/logs")
    args = parser.parse_args()
    os.makedirs(args.logs, exist_ok=True)
    runs = [
        (config, env, seed)
        for env in args.tasks
        for config in args.configs
        for seed in args.seeds
        if not finished(args.records, run_name(config, args), env, seed, args.steps)
    ]
    print(f"[robomimic_study] {len(runs)} runs to do", flush=True)
    environ = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def run(task: tuple[str, str, int]) -> int:
        config, env, seed = task
        log = os.path.join(args.logs, f"{tag(config, args)}-{env}-{seed}.log")
        start = time.time()
        with open(log, "a") as file:
            code = subprocess.call(command(config, env, seed, args), stdout=file, stderr=subprocess.STDOUT, env=environ)
        print(f"[robomimic_study] {config} {env} seed={seed} exit={code} {time.time() - start:.0f}s (log {log})", flush=True)
        return code

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        codes = list(pool.map(run, runs))
    sys.exit(max(codes, default=0))


if __name__ == "__main__":
    main()
