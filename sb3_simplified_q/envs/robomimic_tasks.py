"""
robomimic's Lift, Can and Square tasks (robosuite, Panda, OSC_POSE at 20 Hz) as Gymnasium envs,
with robomimic's low-dim observations and scripted demonstrators of proficient (PH) or mixed (MH) skill.

robosuite is imported by this module only, so registering the envs costs nothing until one is made.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_simplified_q.envs.actions import validate_action
from sb3_simplified_q.envs.headless import configure_headless_rendering

#: our task name -> robosuite env name (robomimic's ``env_name``)
ROBOSUITE_ENV_NAMES: dict[str, str] = {"Lift": "Lift", "Can": "PickPlaceCan", "Square": "NutAssemblySquare"}
#: robomimic's evaluation horizons: 400 steps for proficient-human data, 500 for multi-human data
HORIZONS: dict[str, int] = {"ph": 400, "mh": 500}
#: robomimic's low-dim observation keys, in the order of the flat ``"box"`` observation
OBS_KEYS: tuple[str, ...] = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")
#: robomimic's ``EnvType.ROBOSUITE_TYPE``
ROBOSUITE_ENV_TYPE = 1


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
        configure_headless_rendering()  # before robosuite imports MuJoCo
        with quiet_robosuite():
            import robosuite

            self.robosuite_env = robosuite.make(self.env_name, **self.robosuite_kwargs)
            self.robosuite_version = robosuite.__version__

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
        self.robosuite_env.reset()
        # robosuite's object-to-eef observations read a cache filled by the same update: read them a second time,
        # so that the first observation is not zero there.
        raw = self.robosuite_env._get_observations(force_update=True)
        return self._format(raw), {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        action = validate_action(action, self.action_space, f"Robomimic{self.task}-v0")
        action = np.clip(action, self.action_space.low, self.action_space.high)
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


def _wrap(angle: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _nearest(angle: float, reference: float, period: float) -> float:
    """The angle ``angle + k * period`` closest to ``reference``."""
    return reference + _wrap((angle - reference) * 2 * np.pi / period) * period / (2 * np.pi)


def _yaw(quat_wxyz: np.ndarray) -> float:
    w, x, y, z = quat_wxyz
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _axis_angle(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector (axis times angle) of a 3x3 rotation matrix."""
    cos = np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    if angle < 1e-6:
        return axis / 2
    return axis * angle / (2 * np.sin(angle))


@dataclass(frozen=True)
class Operator:
    """
    Skill profile of a scripted operator.

    :param name: Name of the profile
    :param speed: Largest translation action (1 = the controller's full 5 cm step)
    :param noise: Standard deviation of the Gaussian noise added to the arm's actions
    :param hesitation: Probability, at each step, of pausing
    :param pause_steps: Length of a pause (steps)
    :param fumble: Probability that the first grasp closes too early, above the object (then re-grasped)
    :param grasp_error: Standard deviation (m) of the error of every grasp position
    :param settle_steps: Steps spent closing or opening the gripper
    :param height_range: Range of the approach height above the grasp point (m), drawn per episode
    """

    name: str
    speed: float = 1.0
    noise: float = 0.0
    hesitation: float = 0.0
    pause_steps: int = 0
    fumble: float = 0.0
    grasp_error: float = 0.0
    settle_steps: int = 8
    height_range: tuple[float, float] = (0.08, 0.08)


#: robomimic's PH data: one proficient operator
PH_OPERATORS = (Operator("proficient", noise=0.02, height_range=(0.06, 0.1)),)
#: robomimic's MH data: operators of three skill levels ("better", "okay", "worse"), one drawn per episode
MH_OPERATORS = (
    Operator("better", speed=0.9, noise=0.04, hesitation=0.01, pause_steps=5, fumble=0.1, height_range=(0.05, 0.15)),
    Operator(
        "okay",
        speed=0.7,
        noise=0.06,
        hesitation=0.015,
        pause_steps=8,
        fumble=0.3,
        grasp_error=0.003,
        settle_steps=10,
        height_range=(0.05, 0.2),
    ),
    Operator(
        "worse",
        speed=0.5,
        noise=0.08,
        hesitation=0.02,
        pause_steps=10,
        fumble=0.6,
        grasp_error=0.005,
        settle_steps=15,
        height_range=(0.1, 0.25),
    ),
)


class RobomimicDemonstrator:
    """
    Scripted operator of the robomimic tasks, acting on privileged simulator state.

    A task script decides where the gripper goes (approach from above, grasp, check the grasp and re-grasp
    after a miss, then lift / carry to the bin and drop / carry the nut over the peg and let it slide down);
    the operator's profile decides how well: speed, noise, hesitation pauses, fumbled first grasps.
    ``quality="ph"`` uses one proficient operator; ``quality="mh"`` draws one of three operators of different
    skill per episode, so the data is suboptimal and multi-modal as robomimic's multi-human data.

    :param env: A ``RobomimicEnv`` (or a wrapper of one)
    :param quality: ``"ph"`` or ``"mh"``
    :param seed: Seed of the operator draws and noise
    """

    def __init__(self, env: gym.Env, quality: str = "ph", seed: int | None = None) -> None:
        if not isinstance(env.unwrapped, RobomimicEnv):
            raise TypeError(f"RobomimicDemonstrator needs a RobomimicEnv, got {type(env.unwrapped).__name__}")
        if quality not in ("ph", "mh"):
            raise ValueError(f"Unknown quality {quality!r}; expected 'ph' or 'mh'")
        self.env = env.unwrapped
        self.quality = quality
        self.operators = PH_OPERATORS if quality == "ph" else MH_OPERATORS
        self.rng = np.random.default_rng(seed)
        robosuite_env = self.env.robosuite_env
        self._eef_site = robosuite_env.robots[0].eef_site_id["right"]
        self._finger_qpos = robosuite_env.robots[0]._ref_gripper_joint_pos_indexes["right"]
        self._object_body = {
            "Lift": lambda: robosuite_env.cube_body_id,
            "Can": lambda: robosuite_env.obj_body_id["Can"],
            "Square": lambda: robosuite_env.obj_body_id["SquareNut"],
        }[self.env.task]()
        self._script: Iterator[None] | None = None

    # --- privileged state ---
    @property
    def _data(self) -> Any:
        return self.env.sim.data

    def _eef(self) -> np.ndarray:
        return np.array(self._data.site_xpos[self._eef_site])

    def _gripper_angle(self) -> float:
        """Direction of the fingers' closing axis in the horizontal plane."""
        rotation = self._data.site_xmat[self._eef_site].reshape(3, 3)
        return float(np.arctan2(rotation[1, 0], rotation[0, 0]))

    def _finger_gap(self) -> float:
        qpos = self._data.qpos[self._finger_qpos]
        return float(qpos[0] - qpos[1])

    def _object_pos(self) -> np.ndarray:
        return np.array(self._data.xpos[self._object_body])

    def _object_yaw(self) -> float:
        return _yaw(self._data.xquat[self._object_body])

    def _held(self) -> bool:
        """Whether the object is between the fingers (they have not closed on nothing) and near the gripper."""
        return self._finger_gap() > 0.01 and float(np.linalg.norm(self._object_pos() - self._eef())) < 0.1

    # --- operator ---
    def reset(self) -> None:
        """Draw the operator and its approach height for the next episode."""
        self.operator = self.operators[int(self.rng.integers(len(self.operators)))]
        self._height = float(self.rng.uniform(*self.operator.height_range))
        self._target = self._eef()
        self._angle = self._gripper_angle()
        self._grip = -1.0
        self._pause = 0
        self._script = {"Lift": self._lift, "Can": self._can, "Square": self._square}[self.env.task]()

    def __call__(self, obs: Any) -> np.ndarray:
        if self._script is None:
            self.reset()
        operator = self.operator
        if self._pause > 0:
            self._pause -= 1
            return self._action(hold=True)
        if operator.hesitation > 0 and self.rng.random() < operator.hesitation:
            self._pause = operator.pause_steps
            return self._action(hold=True)
        next(self._script, None)
        return self._action(hold=False)

    def _action(self, hold: bool) -> np.ndarray:
        action = np.zeros(7)
        if not hold:
            translation = (self._target - self._eef()) / 0.05  # the controller's position scale
            largest = np.max(np.abs(translation))
            if largest > self.operator.speed:
                translation *= self.operator.speed / largest
            action[:3] = translation
        angle = self._angle
        desired = np.array([[np.cos(angle), np.sin(angle), 0.0], [np.sin(angle), -np.cos(angle), 0.0], [0.0, 0.0, -1.0]]).T
        current = self._data.site_xmat[self._eef_site].reshape(3, 3)
        action[3:6] = _axis_angle(desired @ current.T) / 0.5  # the controller's rotation scale
        action[:6] += self.rng.normal(0.0, self.operator.noise, 6) if self.operator.noise > 0 else 0.0
        action[6] = self._grip
        return np.clip(action, -1.0, 1.0)

    # --- motion primitives (generators: one yield per env step) ---
    def _move_to(
        self,
        target: Any,
        tolerance: float = 0.01,
        max_steps: int = 120,
        stall_steps: int | None = 10,
        held: bool = False,
        until: Callable[[], bool] | None = None,
    ) -> Iterator[None]:
        """
        Go to ``target`` (a point, or a callable giving one at every step) until within ``tolerance``, blocked
        (no progress over ``stall_steps``, unless ``None``), ``until()`` holds, or, with ``held``, the object is dropped.
        """
        distances: list[float] = []
        for _ in range(max_steps):
            self._target = np.asarray(target() if callable(target) else target, dtype=np.float64)
            distances.append(float(np.linalg.norm(self._target - self._eef())))
            if distances[-1] < tolerance or (held and not self._held()) or (until is not None and until()):
                return
            if stall_steps and len(distances) > stall_steps:
                if min(distances[-stall_steps:]) > min(distances[:-stall_steps]) - 0.002:
                    return  # blocked (e.g. by the table)
            yield

    def _wait(self, steps: int) -> Iterator[None]:
        for _ in range(steps):
            yield

    def _actuate(self, grip: float) -> Iterator[None]:
        self._grip = grip
        yield from self._wait(self.operator.settle_steps)

    def _grasp(self, point: Any, angle: Any) -> Iterator[None]:
        """Approach from above, grasp and lift a little; open and try again until the object is held."""
        up = np.array([0.0, 0.0, 1.0])
        for attempt in range(5):
            error = self.rng.normal(0.0, self.operator.grasp_error, 3) * np.array([1.0, 1.0, 0.3])
            if attempt == 0 and self.rng.random() < self.operator.fumble:
                error[2] += self.rng.uniform(0.03, 0.05)  # closes too early, above the grasp point

            def above(height: float, error: np.ndarray = error) -> np.ndarray:
                """Grasp pose ``height`` above the object, followed as it moves (it may still be falling)."""
                self._angle = angle()
                return point() + error + height * up

            yield from self._actuate(-1.0)
            yield from self._move_to(lambda: above(self._height))
            yield from self._move_to(lambda: above(0.0), tolerance=0.005)
            yield from self._actuate(1.0)
            start = self._object_pos()[2]
            yield from self._move_to(self._eef() + 0.05 * up, max_steps=40)
            if self._held() and self._object_pos()[2] > start + 0.035:
                return
            yield from self._actuate(-1.0)
            yield from self._move_to(self._eef() + self._height * up)

    # --- task scripts (repeated until the env ends the episode: a dropped object is grasped again) ---
    def _lift(self) -> Iterator[None]:
        while True:
            yield from self._grasp(self._object_pos, lambda: _nearest(self._object_yaw(), self._gripper_angle(), np.pi / 2))
            yield from self._move_to(self._eef() + np.array([0.0, 0.0, 0.2]), held=True)

    def _can(self) -> Iterator[None]:
        robosuite_env = self.env.robosuite_env
        # the can's quadrant of the target bin, aimed off its centre towards the robot (the far corner is out of reach)
        goal = robosuite_env.target_bin_placements[robosuite_env.object_to_id["can"]] - np.array([0.04, 0.06, 0.0])
        carry = goal[2] + 0.2 + self._height / 2
        while True:
            yield from self._grasp(self._object_pos, self._gripper_angle)
            yield from self._move_to(np.array([*self._eef()[:2], carry]), tolerance=0.02, held=True)
            yield from self._move_to(np.array([*goal[:2], carry]), tolerance=0.02, held=True)
            yield from self._move_to(np.array([*goal[:2], goal[2] + 0.15]), tolerance=0.02, held=True)
            yield from self._actuate(-1.0)
            yield from self._move_to(np.array([*self._eef()[:2], carry]))

    def _square(self) -> Iterator[None]:
        robosuite_env = self.env.robosuite_env
        handle = robosuite_env.sim.model.site_name2id("SquareNut_handle_site")
        peg = np.array(self._data.xpos[robosuite_env.peg1_body_id])
        table = robosuite_env.table_offset[2]
        carry = peg[2] + 0.15 + self._height / 4
        nut_yaw = 0.0

        def over_peg(height: float) -> np.ndarray:
            """Gripper position that puts the nut's centre over the peg, turning it to fit; lowered to ``height`` only
            while the nut is aligned with the peg."""
            turn = _wrap(nut_yaw - self._object_yaw())
            self._angle = self._gripper_angle() + turn
            nut = self._object_pos()
            aligned = np.linalg.norm(peg[:2] - nut[:2]) < 0.007 and abs(turn) < 0.08
            return self._eef() + np.array([peg[0] - nut[0], peg[1] - nut[1], (height if aligned else carry) - nut[2]])

        while True:
            # fingers close across the handle, which points along the nut's x axis
            yield from self._grasp(
                lambda: np.array(self._data.site_xpos[handle]),
                lambda: _nearest(self._object_yaw() + np.pi / 2, self._gripper_angle(), np.pi),
            )
            # the square hole fits the peg every quarter turn: of the two within a quarter turn, point the handle more
            # towards the robot, so that the gripper holding it stays within reach over the peg
            yaw = self._object_yaw()
            nearest = _nearest(0.0, yaw, np.pi / 2)
            turns = [nearest + k * np.pi / 2 for k in (-1, 0, 1) if abs(nearest + k * np.pi / 2 - yaw) <= np.pi / 2]
            nut_yaw = min(turns, key=np.cos)
            yield from self._move_to(np.array([*self._eef()[:2], carry + 0.02]), tolerance=0.02, held=True)
            yield from self._move_to(lambda: over_peg(carry), tolerance=0.004, max_steps=200, held=True)
            yield from self._move_to(
                lambda: over_peg(table + 0.02),
                tolerance=0.0,
                max_steps=100,
                stall_steps=None,  # hovers while it aligns the nut
                held=True,
                until=lambda: self._object_pos()[2] < table + 0.04,
            )
            yield from self._actuate(-1.0)
            yield from self._move_to(self._eef() + np.array([0.0, 0.0, 0.12]))
