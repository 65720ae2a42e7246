"""
Run a grid of trainings (algorithm x env x seed x hyperparameter overrides), one RL Zoo run per task
(``scripts/train.py`` with the algorithm's ``zoo_configs/<algo>.yml``), each evaluated over ``--eval-episodes``
attempts, in local worker processes or on a Ray cluster. Every run gets a folder with its zoo logs, its
``episodes.csv`` and a ``summary.json``; the sweep gathers them into ``results.csv`` / ``results.json``, which
``scripts/evaluate.py`` and ``scripts/plot.py`` read. Finished runs are skipped when a sweep is started again.

Examples::

    python scripts/sweep.py --algos simplified_q dr3 --envs VacuumGraspState-v0 --seeds 0 1 2 --cpu-scale \\
        --grid ntk_coef=0.1,0.2 --out sweeps/grasp_state --workers 2
    python scripts/sweep.py ... --ray-address auto          # an existing Ray cluster (out on a shared file system)
    python scripts/sweep.py ... --ray-address local         # a Ray cluster of this machine, started for the sweep

Override values are Python literals, as the zoo's ``-params`` takes them (quote strings: ``demos="'d.hdf5'"``).
"""

from __future__ import annotations

import argparse
import ast
import itertools
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAIN_SCRIPT = os.path.join(REPO_ROOT, "scripts", "train.py")


def parse_assignments(items: list[str], multiple: bool) -> dict[str, list[str]]:
    """``key=v1,v2`` (``multiple``) or ``key=value`` -> {key: [values]} (values kept as Python-literal strings)."""
    parsed = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"Expected key=value, got {item!r}")
        parsed[key] = value.split(",") if multiple else [value]
    return parsed


def make_tasks(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The grid: one task per algorithm, env, seed and combination of the ``--grid`` values."""
    fixed = {key: values[0] for key, values in parse_assignments(args.set, multiple=False).items()}
    grid = parse_assignments(args.grid, multiple=True)
    combos = [dict(zip(grid, values)) for values in itertools.product(*grid.values())] if grid else [{}]
    tasks = []
    for algo, env_id, combo, seed in itertools.product(args.algos, args.envs, combos, args.seeds):
        slug = "_".join(f"{key}={value}" for key, value in combo.items()) or "default"
        tasks.append(
            {
                "algo": algo,
                "env_id": env_id,
                "seed": seed,
                "overrides": {**fixed, **combo},
                "grid": combo,
                "run_dir": os.path.join(os.path.abspath(args.out), "runs", algo, env_id, slug, f"seed_{seed}"),
                "conf": os.path.abspath(os.path.join(args.conf_dir, f"{algo}.yml")),
                "cpu_scale": args.cpu_scale,
                "env_kwargs": args.env_kwargs,
                "eval_episodes": args.eval_episodes,
                "threads": args.threads,
            }
        )
    return tasks


def train_command(task: dict[str, Any]) -> list[str]:
    """The ``scripts/train.py`` command line of a task."""
    params = [f"{key}:{value}" for key, value in task["overrides"].items()]
    if task["cpu_scale"]:
        params.insert(0, "cpu_scale:True")
    command = [sys.executable, TRAIN_SCRIPT, "--algo", task["algo"], "--env", task["env_id"], "-conf", task["conf"]]
    command += ["--seed", str(task["seed"]), "-f", os.path.join(task["run_dir"], "logs"), "--eval-freq", "-1"]
    command += ["--num-threads", str(task["threads"]), "--verbose", "0"]
    if task["env_kwargs"]:
        command += ["--env-kwargs", *(f"{kv.partition('=')[0]}:{kv.partition('=')[2]}" for kv in task["env_kwargs"])]
    if params:
        command += ["-params", *params]
    return command


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """
    Train one run through the zoo (a subprocess), evaluate its model and write its ``summary.json``.

    :param task: A task of ``make_tasks``
    :return: The run's row of the results table (``status`` is ``"ok"`` or ``"failed"``)
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import json

    import gymnasium as gym

    import sb3_simplified_q.envs  # noqa: F401 - registers the envs
    from sb3_simplified_q import ALGOS
    from sb3_simplified_q.common.evaluation import evaluate_policy_success
    from sb3_simplified_q.common.results import SUMMARY, write_summary

    summary_path = os.path.join(task["run_dir"], SUMMARY)
    if os.path.isfile(summary_path):
        with open(summary_path) as file:
            done = json.load(file)
        if done.get("status") == "ok":
            return {**done, "run_dir": task["run_dir"]}
    os.makedirs(task["run_dir"], exist_ok=True)
    row: dict[str, Any] = {key: task[key] for key in ("algo", "env_id", "seed", "overrides", "eval_episodes")}
    start = time.time()
    env_var = {**os.environ, "OMP_NUM_THREADS": str(task["threads"]), "MKL_NUM_THREADS": str(task["threads"])}
    with open(os.path.join(task["run_dir"], "train.log"), "w") as log:
        completed = subprocess.run(train_command(task), cwd=REPO_ROOT, stdout=log, stderr=subprocess.STDOUT, env=env_var)
    zoo_dir = os.path.join(task["run_dir"], "logs", task["algo"], f"{task['env_id']}_1")
    model_path = os.path.join(zoo_dir, f"{task['env_id']}.zip")
    if completed.returncode != 0 or not os.path.isfile(model_path):
        row.update(status="failed", error=f"train.py exited with {completed.returncode}, see train.log")
    else:
        env_kwargs = {kv.partition("=")[0]: ast.literal_eval(kv.partition("=")[2]) for kv in task["env_kwargs"]}
        model = ALGOS[task["algo"]].load(model_path, device="cpu")
        env = gym.make(task["env_id"], **env_kwargs)
        try:
            results = evaluate_policy_success(model, env, n_episodes=task["eval_episodes"], seed=1_000_000)
        finally:
            env.close()
        row.update(
            status="ok",
            success_rate=results["success_rate"],
            p_stop_rate=results["p_stop_rate"],
            mean_return=results["mean_return"],
            model=os.path.relpath(model_path, task["run_dir"]),
            episodes=os.path.relpath(os.path.join(zoo_dir, "episodes.csv"), task["run_dir"]),
        )
    row["wall_time_s"] = time.time() - start
    write_summary(task["run_dir"], row)
    return {**row, "run_dir": task["run_dir"]}


def run_local(tasks: list[dict[str, Any]], workers: int) -> list[dict[str, Any]]:
    """Run the tasks in ``workers`` local processes."""
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(run_task, tasks))


def run_ray(tasks: list[dict[str, Any]], address: str, workers: int) -> list[dict[str, Any]]:
    """
    Run the tasks on Ray, one CPU each.

    :param tasks: The tasks
    :param address: ``"local"`` starts a cluster of this machine with ``workers`` CPUs; else a cluster address
        (``"auto"``, ``"ray://host:10001"``...)
    :param workers: CPUs of a local cluster
    :return: The rows, in the order of the tasks
    """
    try:
        import ray
    except ImportError as error:
        raise ImportError('Ray sweeps need Ray: pip install "ray[default]" (or the "ray" extra)') from error
    init_kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if address == "local":
        init_kwargs["num_cpus"] = workers
    else:
        init_kwargs["address"] = address
    ray.init(**init_kwargs)
    try:
        remote = ray.remote(num_cpus=1)(run_task)
        return ray.get([remote.remote(task) for task in tasks])
    finally:
        ray.shutdown()


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", required=True, help="Algorithms (zoo names: simplified_q, cql, ...)")
    parser.add_argument("--envs", nargs="+", required=True, help="Env ids")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], help="Seeds")
    parser.add_argument("--grid", nargs="*", default=[], metavar="KEY=V1,V2", help="Hyperparameters to sweep")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="Hyperparameters fixed for all runs")
    parser.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY=VALUE", help="Env keyword arguments")
    parser.add_argument("--cpu-scale", action="store_true", help="Use the configs' cpu_scale variants")
    parser.add_argument("--conf-dir", default=os.path.join(REPO_ROOT, "zoo_configs"), help="Folder of <algo>.yml")
    parser.add_argument("--eval-episodes", type=int, default=50, help="Evaluation attempts per run")
    parser.add_argument("--threads", type=int, default=1, help="PyTorch threads per run")
    parser.add_argument("--out", default="sweeps/sweep", help="Folder of the sweep")
    parser.add_argument("--workers", type=int, default=1, help="Parallel runs (local processes or local Ray CPUs)")
    parser.add_argument("--ray-address", help="Run on Ray: a cluster address, or 'local' for a cluster of this machine")
    parser.add_argument("--dry-run", action="store_true", help="Print the training commands only")
    args = parser.parse_args(argv)

    from sb3_simplified_q.common.results import write_table

    tasks = make_tasks(args)
    if args.dry_run:
        for task in tasks:
            print(" ".join(train_command(task)))
        return []
    if args.ray_address:
        rows = run_ray(tasks, args.ray_address, args.workers)
    else:
        rows = run_local(tasks, args.workers)
    csv_path, json_path = write_table(rows, os.path.abspath(args.out))
    for row in rows:
        scores = f"success {row['success_rate']:.0%} P-stop {row['p_stop_rate']:.0%}" if row["status"] == "ok" else "FAILED"
        print(f"{row['algo']:>13} {row['env_id']} seed {row['seed']} {row['overrides'] or ''}: {scores}")
    print(f"Results: {csv_path} and {json_path}")
    return rows


if __name__ == "__main__":
    main()
