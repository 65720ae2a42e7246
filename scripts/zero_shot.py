"""
Zero-shot generalisation of trained grasping policies (the paper's appendix): each run's final model, with no further
updates, on the env's variants it was not trained on (another item colour, the other item type, three items in the
bin, dimmer and brighter light), ``--n`` held-out attempts each, beside the training distribution.

Each run is a main-job results folder (``scripts/main_job.py``: its ``summary.json`` names the env and its keyword
arguments, ``model.zip`` the policy). Every evaluation is appended to ``--out`` as a record of ``scripts/study.py``'s
format (name ``<run name>@<variant>``, phase ``zero-shot``), so ``scripts/study_report.py`` aggregates them over seeds::

    python scripts/zero_shot.py --runs results/img_s0 results/img_s1 results/img_s2 --name img --out zero_shot.jsonl
    python scripts/study_report.py zero_shot.jsonl

A variant whose observations have other shapes than the policy's (the state mode's item state grows with
``n_items``) is skipped with its reason; the image mode's observations keep their shapes in every variant.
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
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space

import sb3_simplified_q.envs  # noqa: F401  (registers the envs)
from sb3_simplified_q import ALGOS
from sb3_simplified_q.common.evaluation import evaluate_policy_success
from sb3_simplified_q.common.extractors import channel_first_shape
from sb3_simplified_q.common.results import append_record, evaluation_record
from sb3_simplified_q.envs.vacuum_grasp import ITEM_COLORS, ITEM_TYPES, LIGHTING

#: Variant name -> env keyword arguments over the run's (the training distribution is "train"): every value of the
#: env's variant arguments other than the training one (the orange bag, alone, in the default light)
VARIANTS: dict[str, dict[str, Any]] = {
    "train": {},
    **{f"item_color={color}": {"item_color": color} for color in ITEM_COLORS if color != "orange"},
    **{f"item_type={item}": {"item_type": item} for item in ITEM_TYPES if item != "bag"},
    **{f"n_items={n}": {"n_items": n} for n in (2, 3)},
    **{f"lighting={light}": {"lighting": light} for light in LIGHTING if light != "default"},
}
#: Attempt k of every variant is reset with EVAL_SEED + k: seeds neither training nor the main job's evaluations use
EVAL_SEED = 2_000_000


def observation_shapes(space: spaces.Dict) -> dict[str, tuple[int, ...]]:
    """:return: Key -> shape, images channel-first (SB3 transposes a model's image spaces)"""
    return {
        key: channel_first_shape(sub) if is_image_space(sub, check_channels=False) else sub.shape
        for key, sub in space.spaces.items()
    }


def evaluate_run(run: str, summary: dict[str, Any], variants: list[str], n: int, seed: int) -> list[dict[str, Any]]:
    """
    :param run: A main-job results folder
    :param summary: Its ``summary.json``
    :param variants: Names of ``VARIANTS``
    :param n: Attempts per variant
    :param seed: Seed of the first attempt
    :return: One result per variant: ``variant``, ``success_rate``, ``p_stop_rate``, ... or ``skipped`` and its reason
    """
    model = ALGOS[summary["algo"]].load(os.path.join(run, "model.zip"), device="cpu")
    results = []
    for variant in variants:
        env_kwargs = {**summary["env_kwargs"], **VARIANTS[variant]}
        env = gym.make(summary["env_id"], **env_kwargs)
        try:
            ours, policy = observation_shapes(env.observation_space), observation_shapes(model.observation_space)
            mismatch = {key: (shape, policy.get(key)) for key, shape in ours.items() if shape != policy.get(key)}
            if mismatch:
                results.append({"variant": variant, "skipped": f"observation shapes (variant, policy) {mismatch}"})
                continue
            result = evaluate_policy_success(model, env, n_episodes=n, seed=seed)
            results.append({"variant": variant, "env_kwargs": env_kwargs, **result})
        finally:
            env.close()
    return results


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="+", required=True, help="Main-job results folders (one per seed)")
    parser.add_argument("--name", required=True, help="Name of the configuration in the records")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--n", type=int, default=50, help="Attempts per variant")
    parser.add_argument("--seed", type=int, default=EVAL_SEED, help="Seed of the first attempt (attempt k: seed + k)")
    parser.add_argument("--out", required=True, help="JSONL file the records are appended to")
    parser.add_argument("--threads", type=int, default=1, help="PyTorch threads")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    records = []
    for run in args.runs:
        with open(os.path.join(run, "summary.json")) as file:
            summary = json.load(file)
        start = time.time()
        for result in evaluate_run(run, summary, args.variants, args.n, args.seed):
            if "skipped" in result:
                print(f"[zero-shot] {args.name} seed={summary['seed']} {result['variant']}: skipped ({result['skipped']})")
                continue
            record = evaluation_record(
                f"{args.name}@{result['variant']}",
                summary["algo"],
                summary["env_id"],
                summary["seed"],
                "zero-shot",
                summary["offline_gradient_steps"],
                {**result, "episodes": summary["online_episodes"]},
                env_kwargs=result["env_kwargs"],
                run=os.path.basename(os.path.normpath(run)),
                wall_s=round(time.time() - start, 1),
            )
            records.append(record)
            append_record(args.out, record)
            print(
                f"[zero-shot] {args.name} seed={record['seed']} {result['variant']}: success {record['success']:.2f} "
                f"p_stop {record['p_stop']:.2f} over {args.n} attempts",
                flush=True,
            )
    return records


if __name__ == "__main__":
    main()
