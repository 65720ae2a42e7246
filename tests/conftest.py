import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
th.set_num_threads(1)

from sb3_simplified_q.common import performance  # noqa: E402

#: What ``mixed_precision="auto"`` picks on this machine's CPU (bf16 where it is native); the replacement below keeps it
#: as ``.real``, for an import of this module (as ``tests.conftest``) while the fixture is in place
REAL_AUTO_MIXED_PRECISION = getattr(performance.auto_mixed_precision, "real", performance.auto_mixed_precision)


def _float32(device) -> None:
    return None


_float32.real = REAL_AUTO_MIXED_PRECISION


@pytest.fixture(autouse=True)
def float32_unless_asked():
    """
    ``mixed_precision="auto"`` (the models' default) resolves to float32 in the tests, whatever the CPU of the machine
    that runs them: the tests' tolerances and learning thresholds were measured in float32, and the CPU changes from one
    machine to the next. The tests of ``"auto"`` itself restore ``REAL_AUTO_MIXED_PRECISION``; the bf16 path has its own
    tests (``mixed_precision="bf16"``). The patch has a context of its own, so that a test's ``monkeypatch.undo()``
    cannot lift it.
    """
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(performance, "auto_mixed_precision", _float32)
        yield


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


class ChainEnv(gym.Env):
    """
    A chain of ``n_states`` states with a one-hot Box observation and a continuous action: ``action[0] > threshold``
    moves right, otherwise left (the left end is a wall; further action components are ignored). Reaching the right end
    gives reward 1 and terminates the episode (``info["is_success"]``); every other step gives 0. Episodes are
    truncated after ``horizon`` steps.
    """

    def __init__(self, n_states: int = 6, horizon: int = 12, action_dim: int = 1, threshold: float = 0.0):
        super().__init__()
        self.n_states, self.horizon, self.threshold = n_states, horizon, threshold
        self.observation_space = spaces.Box(0.0, 1.0, (n_states,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), dtype=np.float32)

    def obs(self, state: int) -> np.ndarray:
        one_hot = np.zeros(self.n_states, dtype=np.float32)
        one_hot[state] = 1.0
        return one_hot

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state, self.t = 0, 0
        return self.obs(self.state), {}

    def step(self, action):
        self.t += 1
        right = float(np.asarray(action).reshape(-1)[0]) > self.threshold
        self.state = min(self.state + 1, self.n_states - 1) if right else max(self.state - 1, 0)
        terminated = self.state == self.n_states - 1
        truncated = not terminated and self.t >= self.horizon
        return self.obs(self.state), float(terminated), terminated, truncated, {"is_success": terminated}


def chain_demos(env: ChainEnv, n_episodes: int = 1, action: float = 1.0):
    """Episodes of the demonstrator that always moves right with ``action``: ``n_states - 1`` steps to the goal."""
    from sb3_simplified_q.data.datasets import DemoDataset, Episode

    n = env.n_states - 1
    obs = np.stack([env.obs(i) for i in range(n + 1)])
    episode = Episode(
        observations={"obs": obs[:-1]},
        next_observations={"obs": obs[1:]},
        actions=np.full((n, 1), action, dtype=np.float32),
        rewards=np.eye(n, dtype=np.float32)[-1],
        dones=np.eye(n, dtype=bool)[-1],
        success=True,
    )
    return DemoDataset(episodes=[episode] * n_episodes)


@pytest.fixture
def minari_store(tmp_path, monkeypatch):
    """Minari's local store in a temporary folder (``MINARI_DATASETS_PATH``), so tests never touch the user's."""
    store = tmp_path / "minari_store"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(store))
    return store
