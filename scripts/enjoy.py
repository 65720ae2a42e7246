"""
Watch or replay a trained agent with the RL Zoo: ``rl_zoo3.enjoy`` with the package registered.

Example::

    python scripts/enjoy.py --algo simplified_q --env VacuumGraspState-v0 -f logs --no-render -n 600 --deterministic
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from rl_zoo3.enjoy import enjoy

from sb3_simplified_q.zoo import register

if __name__ == "__main__":
    register()
    enjoy()
