"""
robomimic's Lift, Can and Square tasks (robosuite, Panda, OSC_POSE at 20 Hz) as Gymnasium envs,
with robomimic's low-dim observations and scripted demonstrators of proficient (PH) or mixed (MH) skill.

robosuite is imported by this module only, so registering the envs costs nothing until one is made.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Iterator
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: our task name -> robosuite env name (robomimic's ``env_name``)
ROBOSUITE_ENV_NAMES: dict[str, str] = {"Lift": "Lift", "Can": "PickPlaceCan", "Square": "NutAssemblySquare"}
#: robomimic's evaluation horizons: 400 steps for proficient-human data, 500 for multi-human data
HORIZONS: dict[str, int] = {"ph": 400, "mh": 500}
#: robomimic's low-dim observation keys, in the order of the flat ``"box"`` observation
OBS_KEYS: tuple[str, ...] = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")
#: robomimic's ``EnvType.ROBOSUITE_TYPE``
ROBOSUITE_ENV_TYPE = 1
#: robosuite's robot observables that robomimic's low-dim keys do not use (not computed, to save time)
_UNUSED_ROBOT_OBSERVABLES = ("joint_pos_cos", "joint_pos_sin", "joint_vel", "joint_acc", "eef_quat_site", "gripper_qvel")


class _BelowError(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR


@contextlib.contextmanager
def quiet_robosuite() -> Iterator[None]:
    """Silence robosuite's console log (below ERROR) and Python warnings inside the block."""
    logger = logging.getLogger("robosuite_logs")  # the logger robosuite creates on import
    log_filter = _BelowError()
    logger.addFilter(log_filter)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.removeFilter(log_filter)


def robosuite_env_kwargs(render: bool = False) -> dict[str, Any]:
    """
    Keyword arguments of ``robosuite.make`` for robomimic's low-dim setting (recorded as ``env_kwargs``).

    :param render: Whether to create the offscreen renderer (for ``render_mode="rgb_array"``)
    :return: JSON-serialisable keyword arguments, as robomimic's ``EnvRobosuite`` would pass them
    """
    with quiet_robosuite():
        from robosuite.controllers import load_composite_controller_config

        controller_configs = load_composite_controller_config(robot="Panda")  # OSC_POSE arm + gripper, robosuite 1.5
    return {
        "robots": ["Panda"],
        "controller_configs": controller_configs,
        "control_freq": 20,
        "reward_shaping": False,
        "has_renderer": False,
        "has_offscreen_renderer": render,
        "ignore_done": True,
        "use_object_obs": True,
        "use_camera_obs": False,
        "camera_depths": False,
        "camera_names": "agentview",
        "hard_reset": False,
        "seed": 0,
    }


class RobomimicEnv(gym.Env):
    """
    robosuite manipulation task with robomimic's low-dim observations.

    Observations are robomimic's keys ``robot0_eef_pos`` (3), ``robot0_eef_quat`` (4, xyzw),
    ``robot0_gripper_qpos`` (2) and ``object`` (robosuite's ``object-state``: 10 for Lift, 14 for Can and Square),
    as a Dict space or concatenated in that order into one Box. Actions are OSC_POSE deltas and the gripper
    command, in [-1, 1]^7. The reward is 1 on success and 0 otherwise; the episode terminates on success
    and is truncated at the horizon. ``info["is_success"]`` is set at every step.

    Each reset draws robosuite's random state from ``self.np_random``, so ``reset(seed=s)`` gives the same
    episode for the same actions.

    :param task: ``"Lift"``, ``"Can"`` (robosuite's PickPlaceCan) or ``"Square"`` (NutAssemblySquare)
    :param horizon: Episode length: ``"ph"`` (400 steps), ``"mh"`` (500 steps), as robomimic, or a number of steps
    :param obs_format: ``"dict"`` (robomimic's keys) or ``"box"`` (the keys concatenated)
    :param render_mode: ``None`` or ``"rgb_array"`` (offscreen agentview frames; set ``MUJOCO_GL=egl`` headless)
    :param render_size: Height and width of rendered frames
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task: str = "Lift",
        horizon: int | str = "ph",
        obs_format: str = "dict",
        render_mode: str | None = None,
        render_size: tuple[int, int] = (256, 256),
    ) -> None:
        if task not in ROBOSUITE_ENV_NAMES:
            raise ValueError(f"Unknown task {task!r}; expected one of {sorted(ROBOSUITE_ENV_NAMES)}")
        if isinstance(horizon, str):
            if horizon not in HORIZONS:
                raise ValueError(f"Unknown horizon {horizon!r}; expected 'ph', 'mh' or a number of steps")
            horizon = HORIZONS[horizon]
        if int(horizon) <= 0:
            raise ValueError(f"horizon must be positive, got {horizon}")
        if obs_format not in ("dict", "box"):
            raise ValueError(f"Unknown obs_format {obs_format!r}; expected 'dict' or 'box'")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"Unsupported render_mode {render_mode!r}; expected None or 'rgb_array'")
        self.task = task
        self.horizon = int(horizon)
        self.obs_format = obs_format
        self.render_mode = render_mode
        self.render_size = tuple(render_size)

        self.env_name = ROBOSUITE_ENV_NAMES[task]
        self.robosuite_kwargs = robosuite_env_kwargs(render=render_mode == "rgb_array")
        with quiet_robosuite():
            import robosuite

            self.robosuite_env = robosuite.make(self.env_name, **self.robosuite_kwargs)
            self.robosuite_version = robosuite.__version__
        for name in _UNUSED_ROBOT_OBSERVABLES:
            self.robosuite_env.modify_observable(f"robot0_{name}", attribute="enabled", modifier=False)

        first = self._select(self.robosuite_env.reset())
        self._obs_shapes = {key: value.shape for key, value in first.items()}
        low, high = self.robosuite_env.action_spec
        self.action_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        dict_space = spaces.Dict(
            {key: spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float64) for key, shape in self._obs_shapes.items()}
        )
        if obs_format == "dict":
            self.observation_space = dict_space
        else:
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=(spaces.flatdim(dict_space),), dtype=np.float64)
        self._steps = 0

    @property
    def sim(self) -> Any:
        """robosuite's ``MjSim`` of the task."""
        return self.robosuite_env.sim

    @property
    def env_args(self) -> dict[str, Any]:
        """robomimic's ``env_meta`` of this env (``env_name``, ``type``/``env_type``, ``env_version``, ``env_kwargs``)."""
        return {
            "env_name": self.env_name,
            "env_version": self.robosuite_version,
            "type": ROBOSUITE_ENV_TYPE,
            "env_type": ROBOSUITE_ENV_TYPE,
            "env_kwargs": dict(self.robosuite_kwargs, has_offscreen_renderer=False),
        }

    def get_state(self) -> np.ndarray:
        """The flattened MuJoCo state (time, qpos, qvel), as robomimic's ``states``."""
        return np.array(self.sim.get_state().flatten())

    def get_model_xml(self) -> str:
        """The MJCF of the loaded scene, as robomimic's ``model_file``."""
        return self.sim.model.get_xml()

    def is_success(self) -> bool:
        """Whether the task's success condition holds now."""
        return bool(self.robosuite_env._check_success())

    def _select(self, raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {
            "robot0_eef_pos": np.array(raw["robot0_eef_pos"], dtype=np.float64),
            "robot0_eef_quat": np.array(raw["robot0_eef_quat"], dtype=np.float64),
            "robot0_gripper_qpos": np.array(raw["robot0_gripper_qpos"], dtype=np.float64),
            "object": np.array(raw["object-state"], dtype=np.float64),
        }

    def _format(self, raw: dict[str, np.ndarray]) -> dict[str, np.ndarray] | np.ndarray:
        obs = self._select(raw)
        if self.obs_format == "dict":
            return obs
        return np.concatenate([obs[key] for key in OBS_KEYS])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        # Re-seed robosuite's generator in place: its placement samplers hold a reference to it.
        robosuite_seed = int(self.np_random.integers(2**63))
        self.robosuite_env.rng.bit_generator.state = np.random.default_rng(robosuite_seed).bit_generator.state
        self._steps = 0
        raw = self.robosuite_env.reset()
        return self._format(raw), {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        action = np.clip(np.asarray(action, dtype=np.float64), self.action_space.low, self.action_space.high)
        raw, _, _, _ = self.robosuite_env.step(action)
        self._steps += 1
        success = self.is_success()
        truncated = not success and self._steps >= self.horizon
        return self._format(raw), float(success), success, truncated, {"is_success": success}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        height, width = self.render_size
        return self.sim.render(camera_name="agentview", height=height, width=width)[::-1]

    def close(self) -> None:
        self.robosuite_env.close()
