"""
Run results as the scripts exchange them: a run folder holds ``summary.json`` (algorithm, env, seed, evaluation
success and P-stop rates, the paths of its model and episode log); a sweep gathers its runs into one table
(``results.csv`` and ``results.json``). ``scripts/evaluate.py`` and ``scripts/plot.py`` read either.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

SUMMARY = "summary.json"
#: Columns of a results table (a run may hold more keys; the JSON table keeps them all)
TABLE_FIELDS = (
    "algo",
    "env_id",
    "seed",
    "success_rate",
    "p_stop_rate",
    "mean_return",
    "eval_episodes",
    "overrides",
    "run_dir",
    "model",
    "episodes",
    "wall_time_s",
    "status",
)
_NUMERIC = {"seed": int, "success_rate": float, "p_stop_rate": float, "mean_return": float, "eval_episodes": int}


@contextmanager
def atomic_path(path: str, prefix: str | None = None, suffix: str = "") -> Iterator[str]:
    """
    A temporary file beside ``path`` for the block to write; renamed onto ``path`` when the block ends, removed when
    it raises, so the file on disk is always whole (the folder is created when missing).

    :param path: The file
    :param prefix: Prefix of the temporary file's name (default ``.<name>.``)
    :param suffix: Suffix of the temporary file's name (e.g. ``.zip`` for a writer that adds a missing one)
    :return: The temporary file's path, to write
    """
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=prefix or f".{os.path.basename(path)}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text_atomic(path: str, text: str) -> None:
    """
    Write ``text`` to ``path`` so that the file on disk is always whole: a temporary file beside it, flushed to the
    disk, renamed into place (``atomic_path``; the folder is created when missing).

    :param path: The file
    :param text: Its new content (newlines written as they are)
    """
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as file:
        file.write(text)
        file.flush()
        os.fsync(file.fileno())


def write_summary(run_dir: str, summary: dict[str, Any]) -> str:
    """
    Write a run's ``summary.json`` atomically.

    :param run_dir: The run folder
    :param summary: At least ``algo``, ``env_id``, ``seed``; ``model`` and ``episodes`` relative to ``run_dir``
    :return: The file
    """
    path = os.path.join(run_dir, SUMMARY)
    write_text_atomic(path, json.dumps(summary, indent=2, default=str))
    return path


def write_table(rows: list[dict[str, Any]], out_dir: str) -> tuple[str, str]:
    """
    Write a results table as ``results.csv`` (columns ``TABLE_FIELDS``) and ``results.json`` (every key).

    :param rows: One dict per run
    :param out_dir: Folder of the table
    :return: The CSV and JSON paths
    """
    csv_path, json_path = os.path.join(out_dir, "results.csv"), os.path.join(out_dir, "results.json")
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=TABLE_FIELDS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({key: json.dumps(value) if isinstance(value, dict) else value for key, value in row.items()})
    write_text_atomic(csv_path, buffer.getvalue())
    write_text_atomic(json_path, json.dumps(rows, indent=2, default=str))
    return csv_path, json_path


def _resolve(row: dict[str, Any], base: str) -> dict[str, Any]:
    """Make a run's file paths absolute (they are stored relative to its folder)."""
    row = dict(row)
    run_dir = row.get("run_dir") or base
    row["run_dir"] = os.path.abspath(run_dir if os.path.isabs(run_dir) else os.path.join(base, run_dir))
    for key in ("model", "episodes"):
        if row.get(key):
            row[key] = row[key] if os.path.isabs(row[key]) else os.path.join(row["run_dir"], row[key])
    return row


def _typed(row: dict[str, Any]) -> dict[str, Any]:
    typed = dict(row)
    for key, cast in _NUMERIC.items():
        if typed.get(key) not in (None, ""):
            typed[key] = cast(typed[key])
    if isinstance(typed.get("overrides"), str) and typed["overrides"].startswith("{"):
        typed["overrides"] = json.loads(typed["overrides"])
    return typed


def read_runs(paths: list[str]) -> list[dict[str, Any]]:
    """
    Read runs from run folders (with ``summary.json``), folders holding a results table, or table files
    (``.csv`` / ``.json``).

    :param paths: The inputs
    :return: One dict per run, with absolute ``run_dir``, ``model`` and ``episodes`` paths
    """
    rows: list[dict[str, Any]] = []
    for path in paths:
        if os.path.isdir(path):
            if os.path.isfile(os.path.join(path, SUMMARY)):
                with open(os.path.join(path, SUMMARY)) as file:
                    rows.append(_resolve({**json.load(file), "run_dir": path}, path))
                continue
            table = os.path.join(path, "results.json")
            if not os.path.isfile(table):
                raise FileNotFoundError(f"{path}: neither a run folder ({SUMMARY}) nor a sweep folder (results.json)")
            path = table
        base = os.path.dirname(os.path.abspath(path))
        if path.endswith(".json"):
            with open(path) as file:
                loaded = json.load(file)
        elif path.endswith(".csv"):
            with open(path, newline="") as file:
                loaded = list(csv.DictReader(file))
        else:
            raise ValueError(f"{path}: expected a run folder, a sweep folder or a results table (.csv / .json)")
        if not isinstance(loaded, list):
            raise ValueError(f"{path}: a results table is a list of runs")
        rows.extend(_resolve(_typed(row), base) for row in loaded)
    for row in rows:
        missing = {"algo", "env_id"} - set(row)
        if missing:
            raise ValueError(f"A run in {row.get('run_dir')} lacks {sorted(missing)}")
    return rows


def score_matrices(rows: list[dict[str, Any]], metric: str) -> tuple[dict[str, np.ndarray], list[str]]:
    """
    Scores per algorithm as rliable wants them: ``(n_runs, n_tasks)`` with one column per env. Every algorithm
    must have the same number of runs on every env (the stratified bootstrap resamples runs within each env).

    :param rows: Runs with ``algo``, ``env_id`` and the metric
    :param metric: Key of the score (``success_rate``, ``p_stop_rate``...)
    :return: Algorithm -> scores, and the env ids of the columns
    """
    by_algo: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        if row.get(metric) in (None, ""):
            raise ValueError(f"Run {row.get('run_dir')} ({row['algo']}, {row['env_id']}) has no {metric}")
        by_algo[row["algo"]][row["env_id"]].append(float(row[metric]))
    envs = sorted({row["env_id"] for row in rows})
    matrices = {}
    for algo, per_env in by_algo.items():
        counts = {env: len(per_env.get(env, [])) for env in envs}
        if len(set(counts.values())) != 1:
            raise ValueError(f"{algo} needs the same number of runs on every env, got {counts}")
        matrices[algo] = np.array([per_env[env] for env in envs]).T
    return matrices, envs


def evaluation_record(
    name: str,
    algo: str,
    env_id: str,
    seed: int,
    phase: str,
    offline_steps: int,
    result: dict[str, Any],
    model: Any = None,
    **extra: Any,
) -> dict[str, Any]:
    """
    One held-out evaluation as a record of the studies' JSONL files (``scripts/study_report.py`` reads them): the run's
    name, algorithm, env, seed, phase and budget, the rates, and the policy diagnostics on 1000 demo state-action pairs
    of the model's demo store (``policy_diagnostics``) when a model with demos is given.

    :param name: Name of the configuration
    :param algo: Algorithm key (``ALGOS``)
    :param env_id: Env id
    :param seed: Seed of the run
    :param phase: ``"offline"``, ``"online"`` or ``"zero-shot"``
    :param offline_steps: Offline gradient steps done
    :param result: ``episodes`` (online attempts done), ``n_episodes``, ``success_rate``, ``p_stop_rate``,
        ``mean_return`` and optionally ``train_success_rate`` / ``train_p_stop_rate`` (``HeldOutEvalCallback``'s)
    :param model: The model, for the diagnostics
    :param extra: More entries (JSON-serialisable)
    :return: The record
    """
    diag: dict[str, Any] = {}
    buffer = getattr(model, "replay_buffer", None)
    if buffer is not None and getattr(buffer, "demo_size", lambda: 0)() > 0:
        from sb3_simplified_q.common.diagnostics import policy_diagnostics, sample_state_actions

        observations, actions = sample_state_actions(buffer, n=1000, seed=0, offline=True)
        diag = policy_diagnostics(model, observations, actions)
    return {
        "name": name,
        "algo": algo,
        "env": env_id,
        "seed": seed,
        "phase": phase,
        "offline_steps": int(offline_steps),
        "attempts": result.get("episodes", 0),
        "eval_episodes": result["n_episodes"],
        "success": result["success_rate"],
        "p_stop": result["p_stop_rate"],
        "mean_return": result["mean_return"],
        "train_success": result.get("train_success_rate"),
        "train_p_stop": result.get("train_p_stop_rate"),
        **{key: value.tolist() if hasattr(value, "tolist") else value for key, value in diag.items()},
        **extra,
    }


def append_record(path: str | os.PathLike, record: dict[str, Any]) -> None:
    """Append one record to a JSONL file (its folder made when missing)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "a") as file:
        file.write(json.dumps(record) + "\n")
