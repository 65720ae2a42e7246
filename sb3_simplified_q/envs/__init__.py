"""Gymnasium environments of the package, registered on import.

``VacuumGrasp-v0`` is a MuJoCo model of the paper's image-based vacuum-grasping task;
``RobomimicLift-v0``, ``RobomimicCan-v0`` and ``RobomimicSquare-v0`` wrap robosuite with
robomimic's low-dim observations. Entry points are strings, so importing this module does
not import MuJoCo models or robosuite.
"""

from gymnasium.envs.registration import register, registry

from sb3_simplified_q.envs.demonstrators import collect_demos, make_demonstrator

if "VacuumGrasp-v0" not in registry:
    register(
        id="VacuumGrasp-v0",
        entry_point="sb3_simplified_q.envs.vacuum_grasp:VacuumGraspEnv",
        max_episode_steps=60,
    )

for _task in ("Lift", "Can", "Square"):
    if f"Robomimic{_task}-v0" not in registry:
        register(
            id=f"Robomimic{_task}-v0",
            entry_point="sb3_simplified_q.envs.robomimic_tasks:RobomimicEnv",
            kwargs={"task": _task},
        )

__all__ = ["collect_demos", "make_demonstrator"]
