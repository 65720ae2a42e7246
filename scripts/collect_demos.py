"""
Collect scripted demonstrations of a registered env into a robomimic-format HDF5 file.

Example::

    python scripts/collect_demos.py --env VacuumGrasp-v0 --n 50 --out demos/vacuum_grasp_50.hdf5
    python scripts/collect_demos.py --env VacuumGrasp-v0 --n 50 --out demos/vg_state.hdf5 --env-kwargs obs_mode=state
"""

from __future__ import annotations

import argparse
import ast
import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import sb3_simplified_q.envs  # registers the envs


def parse_env_kwargs(pairs: list[str]) -> dict[str, Any]:
    """
    Parse ``key=value`` pairs; values are Python literals when they parse as one (``n_items=3``), else strings.

    :param pairs: The ``key=value`` strings
    :return: The keyword arguments
    """
    kwargs: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--env-kwargs expects key=value, got {pair!r}")
        try:
            kwargs[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            kwargs[key] = value
    return kwargs


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True, help="Registered env id, e.g. VacuumGrasp-v0")
    parser.add_argument("--n", type=int, default=50, help="Number of successful episodes to keep")
    parser.add_argument("--out", required=True, help="Output HDF5 file (written atomically)")
    parser.add_argument("--quality", default="ph", choices=["ph", "mh"], help="Demonstrator quality")
    parser.add_argument("--seed", type=int, default=0, help="Seed of the first attempt (attempt k uses seed + k)")
    parser.add_argument("--max-attempts", type=int, default=None, help="Give up after this many attempts (default 20 n)")
    parser.add_argument("--keep-failures", action="store_true", help="Keep failed attempts too")
    parser.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY=VALUE", help="Keyword arguments of gym.make")
    args = parser.parse_args(argv)
    env_kwargs = parse_env_kwargs(args.env_kwargs)
    _, stats = sb3_simplified_q.envs.collect_demos(
        args.env,
        args.n,
        out=args.out,
        env_kwargs=env_kwargs,
        quality=args.quality,
        seed=args.seed,
        max_attempts=args.max_attempts,
        only_success=not args.keep_failures,
    )
    print(
        f"{args.env} ({args.quality}) {env_kwargs or ''}: kept {stats['kept']} of {stats['attempts']} attempts, "
        f"demonstrator success rate {stats['success_rate']:.1%}, P-stop rate {stats['p_stop_rate']:.1%}, "
        f"mean length {stats['mean_length']:.1f} -> {args.out}"
    )
    return stats


if __name__ == "__main__":
    main()
