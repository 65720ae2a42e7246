"""Registry of the scripted demonstrators and the demo collector shared by every env.

A demonstrator is a class ``Demonstrator(env, quality="ph", seed=None)`` with ``reset()``
(called after each ``env.reset``) and ``__call__(obs) -> action`` (an action of the env's
action space). It may read privileged state from ``env.unwrapped``.
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium as gym

#: env id -> "module:Class" of its scripted demonstrator
DEMONSTRATORS: dict[str, str] = {
    "VacuumGrasp-v0": "sb3_simplified_q.envs.vacuum_grasp:VacuumGraspDemonstrator",
    "VacuumGraspState-v0": "sb3_simplified_q.envs.vacuum_grasp:VacuumGraspDemonstrator",
    "RobomimicLift-v0": "sb3_simplified_q.envs.robomimic_tasks:RobomimicDemonstrator",
    "RobomimicCan-v0": "sb3_simplified_q.envs.robomimic_tasks:RobomimicDemonstrator",
    "RobomimicSquare-v0": "sb3_simplified_q.envs.robomimic_tasks:RobomimicDemonstrator",
}


def _env_id(env: gym.Env) -> str:
    spec = env.unwrapped.spec if env.unwrapped.spec is not None else env.spec
    if spec is None:
        raise ValueError("The env has no registered spec: cannot find its scripted demonstrator.")
    return spec.id


def make_demonstrator(env: gym.Env, quality: str = "ph", seed: int | None = None) -> Any:
    """
    Build the scripted demonstrator of a registered env.

    :param env: The env (a ``gym.make`` of one of the ids in ``DEMONSTRATORS``)
    :param quality: ``"ph"`` (proficient) or ``"mh"`` (operators of mixed skill)
    :param seed: Seed of the demonstrator's own noise
    :return: A callable ``obs -> action`` with a ``reset()`` method
    """
    env_id = _env_id(env)
    if env_id not in DEMONSTRATORS:
        raise ValueError(f"No scripted demonstrator for env {env_id!r}; known: {sorted(DEMONSTRATORS)}")
    module_name, class_name = DEMONSTRATORS[env_id].split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(env, quality=quality, seed=seed)


def collect_demos(
    env_id: str,
    n: int,
    out: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    quality: str = "ph",
    seed: int = 0,
    max_attempts: int | None = None,
    only_success: bool = True,
) -> tuple[Any, dict[str, Any]]:
    """
    Roll out the scripted demonstrator of ``env_id`` and keep ``n`` (successful) episodes.

    :param env_id: Registered env id
    :param n: Number of episodes to keep
    :param out: Where to write the robomimic-format HDF5 file (atomically); ``None`` keeps it in memory
    :param env_kwargs: Keyword arguments of ``gym.make``
    :param quality: Demonstrator quality, ``"ph"`` or ``"mh"``
    :param seed: Seed of the first attempt (attempt ``k`` uses ``seed + k``)
    :param max_attempts: Give up after this many attempts (default ``20 * n``)
    :param only_success: Keep only episodes that end with ``info["is_success"]``
    :return: The dataset and statistics (attempts, success rate, mean length)
    """
    from sb3_simplified_q.data.datasets import record_episodes, write_robomimic_hdf5

    env = gym.make(env_id, **(env_kwargs or {}))
    try:
        demonstrator = make_demonstrator(env, quality=quality, seed=seed)
        dataset, stats = record_episodes(
            env,
            demonstrator,
            n_episodes=n,
            seed=seed,
            only_success=only_success,
            max_attempts=max_attempts if max_attempts is not None else 20 * n,
            env_kwargs=env_kwargs,
        )
    finally:
        env.close()
    if out is not None:
        write_robomimic_hdf5(out, dataset)
    return dataset, stats
