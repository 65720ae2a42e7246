"""Gymnasium environments of the package, registered on import.

``VacuumGrasp-v0`` is a MuJoCo model of the paper's image-based vacuum-grasping task (``VacuumGraspState-v0``:
the same env with ``obs_mode="state"``);
``RobomimicLift-v0``, ``RobomimicCan-v0`` and ``RobomimicSquare-v0`` wrap robosuite with
robomimic's low-dim observations. Entry points are strings, so importing this module does
not import MuJoCo models or robosuite.
"""

from gymnasium.envs.registration import register, registry

from sb3_simplified_q.envs.headless import configure_headless_rendering

configure_headless_rendering()  # before anything imports MuJoCo: a headless backend when there is no display

from sb3_simplified_q.envs.demo_cache import ensure_demos  # noqa: E402
from sb3_simplified_q.envs.demonstrators import collect_demos, make_demonstrator  # noqa: E402

if "VacuumGrasp-v0" not in registry:
    register(
        id="VacuumGrasp-v0",
        entry_point="sb3_simplified_q.envs.vacuum_grasp:VacuumGraspEnv",
        max_episode_steps=60,
    )

# The state mode under its own id, so that the RL Zoo (which keys hyperparameters by env id) can hold both modes
if "VacuumGraspState-v0" not in registry:
    register(
        id="VacuumGraspState-v0",
        entry_point="sb3_simplified_q.envs.vacuum_grasp:VacuumGraspEnv",
        max_episode_steps=60,
        kwargs={"obs_mode": "state"},
    )

for _task in ("Lift", "Can", "Square"):
    if f"Robomimic{_task}-v0" not in registry:
        register(
            id=f"Robomimic{_task}-v0",
            entry_point="sb3_simplified_q.envs.robomimic_tasks:RobomimicEnv",
            kwargs={"task": _task},
        )

__all__ = ["collect_demos", "ensure_demos", "make_demonstrator"]
