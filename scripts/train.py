"""
Train with the RL Zoo: ``rl_zoo3.train`` with the package registered (``sb3_simplified_q.zoo.register``), so every
option of the zoo works with the package's algorithms and envs.

Examples::

    python scripts/train.py --algo simplified_q --env VacuumGrasp-v0 -conf zoo_configs/simplified_q.yml --seed 0
    python scripts/train.py --algo cql --env VacuumGraspState-v0 -conf zoo_configs/cql.yml --eval-freq 600 \\
        --save-freq 600 --save-replay-buffer
    python scripts/train.py --algo simplified_q --env VacuumGraspState-v0 -conf zoo_configs/simplified_q.yml \\
        -i logs/simplified_q/VacuumGraspState-v0_1/VacuumGraspState-v0.zip
    python scripts/train.py --algo simplified_q --env VacuumGraspState-v0 -conf zoo_configs/simplified_q.yml \\
        -optimize --n-trials 20 --storage logs/optuna.log --study-name sq_state
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from rl_zoo3.train import train

from sb3_simplified_q.zoo import register

if __name__ == "__main__":
    register()
    train()
