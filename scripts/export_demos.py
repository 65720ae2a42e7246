"""
Convert demonstrations, or the recorded episodes of a training run, between robomimic HDF5 and Minari.

    # our demo file -> Minari's local store (MINARI_DATASETS_PATH, else ~/.minari/datasets)
    python scripts/export_demos.py --demos demos/VacuumGraspState-v0_50.hdf5 --to minari --dataset-id vacuum_grasp/state-50-v0
    # the online attempts of a run (scripts/main_job.py --record-episodes), success flags included
    python scripts/export_demos.py --demos results/main_job/online_episodes.hdf5 --to minari --dataset-id vacuum_grasp/run-v0
    # any source back to HDF5
    python scripts/export_demos.py --demos minari:vacuum_grasp/state-50-v0 --to hdf5 --out demos/from_minari.hdf5

The sources are read with ``load_demos`` (HDF5 files, ``minari:<dataset id>``, Minari dataset folders) and checked
against the env they were recorded on (``env_args``) before anything is written; a failed write leaves nothing.
"""

from __future__ import annotations

import argparse
import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym

import sb3_simplified_q.envs  # noqa: F401 - registers the envs
from sb3_simplified_q.data.datasets import DemoDataError, write_robomimic_hdf5
from sb3_simplified_q.data.sources import load_demos


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", nargs="+", required=True, help="Source(s): HDF5 files, minari:<id>, dataset folders")
    parser.add_argument("--to", required=True, choices=["minari", "hdf5"], help="Output format")
    parser.add_argument("--dataset-id", default=None, help="Minari dataset id, (namespace/)name-v<version> (--to minari)")
    parser.add_argument("--out", default=None, help="Output HDF5 file (--to hdf5)")
    parser.add_argument("--only-success", action="store_true", help="Keep only the successful episodes")
    parser.add_argument("--overwrite", action="store_true", help="Replace a Minari dataset of that id")
    args = parser.parse_args(argv)
    if args.to == "minari" and not args.dataset_id:
        parser.error("--to minari needs --dataset-id")
    if args.to == "hdf5" and not args.out:
        parser.error("--to hdf5 needs --out")
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    dataset = load_demos(args.demos)
    env_name = dataset.env_args.get("env_name")
    if env_name in gym.registry:  # check against the env the episodes come from before writing anything
        env = gym.make(env_name, **dataset.env_args.get("env_kwargs", {}))
        dataset = load_demos(dataset, env=env)
        env.close()
    if args.only_success:
        dataset.episodes = [episode for episode in dataset.episodes if episode.success]
        if not dataset.episodes:
            raise DemoDataError(f"{', '.join(args.demos)}: no successful episode to export")
    if args.to == "minari":
        from sb3_simplified_q.data.minari_io import write_minari

        where = str(write_minari(dataset, args.dataset_id, overwrite=args.overwrite))
    else:
        write_robomimic_hdf5(args.out, dataset)
        where = args.out
    successes = sum(episode.success for episode in dataset.episodes)
    print(f"Wrote {dataset.num_episodes} episodes ({len(dataset)} steps, {successes} successful) to {where}")
    return {"episodes": dataset.num_episodes, "steps": len(dataset), "successes": successes, "where": where}


if __name__ == "__main__":
    main()
