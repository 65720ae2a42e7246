import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
th.set_num_threads(1)


class DictImageEnv(gym.Env):
    """A tiny Dict env shaped like the grasp task: a 64x64x3 uint8 image, a vector and a scalar, Box actions."""

    def __init__(self, episode_length: int = 20, action_dim: int = 3):
        super().__init__()
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (64, 64, 3), dtype=np.uint8),
                "proprio": spaces.Box(-np.inf, np.inf, (5,), dtype=np.float32),
                "vacuum": spaces.Box(0.0, 1.0, (1,), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), dtype=np.float32)
        self.episode_length = episode_length

    def _obs(self) -> dict:
        return {
            "image": self.np_random.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "proprio": self.np_random.standard_normal(5).astype(np.float32),
            "vacuum": self.np_random.random(1).astype(np.float32),
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        reward = float(-np.square(action).sum())
        truncated = self.t >= self.episode_length
        return self._obs(), reward, False, truncated, {"is_success": truncated and reward > -0.5}


@pytest.fixture
def dict_image_env():
    return DictImageEnv()
