"""
``VacuumGrasp-v0``: a MuJoCo model of the image-based vacuum-grasping task of Simplified Q (ICLR 2025).

A 6-DoF arm with a suction cup must grasp an item lying in a bin and hold it above a height threshold,
observing a 64x64 wrist-camera image, its proprioception (tool pose and speed) and the vacuum pressure.
The agent commands a Cartesian tool velocity (linear and angular, in the base frame) and the vacuum at 10 Hz;
damped-least-squares inverse kinematics turns the velocity into joint velocities within speed limits. The
attempt lasts 60 steps (truncation by the registered time limit) and does not end on success; a protective
stop (P-stop) ends it early on excessive contact force, a joint limit, leaving the workspace or a
near-singular arm.

Suction is MuJoCo's ``adhesion`` actuator on the cup body, its control scaled by the quality of the seal
between the cup and the item's face (distance, tilt and overlap of the cup with the face), so a misaligned
grasp holds weakly and the pressure reading shows a partial seal.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from sb3_simplified_q.envs.headless import configure_headless_rendering, gl_context_error

configure_headless_rendering()  # before MuJoCo is imported

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

from sb3_simplified_q.envs.actions import validate_action  # noqa: E402

ASSET_PATH = os.path.join(os.path.dirname(__file__), "assets", "vacuum_grasp.xml")

#: Named item colours (RGB) for the zero-shot colour variants
ITEM_COLORS: dict[str, tuple[float, float, float]] = {
    "orange": (1.0, 0.45, 0.05),
    "blue": (0.12, 0.3, 0.9),
    "green": (0.15, 0.65, 0.2),
    "red": (0.85, 0.1, 0.1),
    "yellow": (0.95, 0.85, 0.1),
    "purple": (0.55, 0.2, 0.75),
}
#: Lighting variants: scale of the light intensities
LIGHTING: dict[str, float] = {"default": 1.0, "dim": 0.4, "bright": 1.7}
OBS_MODES = ("image", "state")
RESET_ITEM = ("random", "stay")


@dataclass(frozen=True)
class ItemType:
    """
    Shape of an item: a box (``half_size`` of 3) or an upright cylinder (radius, half-height).

    :param shape: ``"box"`` or ``"cylinder"``
    :param half_size: Half extents of the box, or (radius, half-height) of the cylinder
    :param mass: Mass in kg
    :param solref: Contact softness of the item (MuJoCo ``solref``)
    :param flat: Fraction of its faces' half extents, around their centres, flat enough for the cup to seal on
    """

    shape: str
    half_size: tuple[float, ...]
    mass: float
    solref: tuple[float, float]
    flat: float


ITEM_TYPES: dict[str, ItemType] = {
    # a flat, soft rice bag, pillow-shaped: only the middle of its faces is flat
    "bag": ItemType("box", (0.075, 0.05, 0.018), 0.5, (0.01, 1.0), 0.5),
    # a taller rigid can (its top face is barely larger than the cup)
    "can": ItemType("cylinder", (0.036, 0.06), 0.4, (0.005, 1.0), 1.0),
}

CONTROL_DT = 0.1  # s, 10 Hz
SEAL_UPDATES = 5  # the suction force follows the seal 5 times per control step
MAX_LINEAR_SPEED = 0.25  # m/s for |action| = 1
MAX_ANGULAR_SPEED = 1.0  # rad/s for |action| = 1
JOINT_SPEED_LIMIT = np.array([1.2, 1.2, 1.5, 2.0, 2.0, 2.5])  # rad/s
IK_DAMPING = 0.05
SERVO_WINDUP = 0.15  # rad: the servo target never runs further than this ahead of the joint
HOME_QPOS = np.array([0.0, -1.4045, 1.6149, -0.2104, 0.0, 0.0])  # tool at (0.58, 0, 0.35), pointing down
HOME_NOISE = 0.06  # rad, uniform, per joint
BIN_CENTER = np.array([0.6, 0.0])
BIN_INNER_HALF = np.array([0.195, 0.145])
BIN_WALL_TOP = 0.12
PAD_HALF = np.array([0.05, 0.04, 0.018])  # the foam pad of the MJCF
ON_PAD_PROBABILITY = 0.5
WORKSPACE_LOW = np.array([0.15, -0.45, -0.02])
WORKSPACE_HIGH = np.array([1.0, 0.45, 0.75])
LIFT_HEIGHT = 0.2  # m, item centre above the table for a success
MAX_CONTACT_FORCE = 100.0  # N, arm or cup against the bin, the table or (except the cup face) an item
MIN_SINGULAR_VALUE = 0.03  # of the 6x6 tool Jacobian
JOINT_LIMIT_MARGIN = 0.02  # rad
CUP_RADIUS = 0.025
SEAL_GAP = 0.01  # m: the seal fades to 0 over the last 1 cm before the cup touches the face
HOLD_SEAL = 0.1  # seal quality above which the item counts as held by suction
SUCTION_EXPONENT = 2.0  # suction force = gain * seal ** exponent: a leak loses the vacuum fast
PRESSURE_LEAK = 0.08  # pressure reading with the vacuum on and no seal
PRESSURE_RATE = 0.6  # fraction of the way to the new pressure covered in one control step
PRESSURE_NOISE = 0.005


def _mat_to_quat(mat: np.ndarray) -> np.ndarray:
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(mat).reshape(9))
    return quat if quat[0] >= 0 else -quat


def _ramp(x: float, zero: float, one: float) -> float:
    """Linear ramp, clipped to [0, 1], from 0 at ``zero`` to 1 at ``one``."""
    return min(1.0, max(0.0, (x - zero) / (one - zero)))


@dataclass(frozen=True)
class Face:
    """
    A flat face of an item, as seen from the tool.

    :param center: Centre of the face (world frame)
    :param normal: Outward unit normal
    :param axes: (2, 3) in-plane unit axes of the face
    :param half: In-plane half extents along ``axes`` (a cylinder's end has its radius twice)
    :param tool_offset: Tool centre point's in-plane offset from the centre, along ``axes``
    :param tool_height: Tool centre point's height above the face along the normal
    :param tilt: Angle (rad) between the cup's axis and the inward normal
    """

    center: np.ndarray
    normal: np.ndarray
    axes: np.ndarray
    half: np.ndarray
    tool_offset: np.ndarray
    tool_height: float
    tilt: float


class VacuumGraspEnv(gym.Env):
    """
    Grasp an item in a bin with a suction cup on a 6-DoF arm and hold it up (``VacuumGrasp-v0``).

    Observation (``spaces.Dict``): ``image`` (64, 64, 3) uint8 from the wrist camera (``obs_mode="image"``) or
    ``state`` (10 per item: position, quaternion, position relative to the tool; ``obs_mode="state"``);
    ``proprio`` (13,) float32: tool position, quaternion (w >= 0), linear and angular velocity in the base frame;
    ``vacuum`` (1,) float32 in [0, 1]: the pressure reading (about 0.08 with an open cup, 0.95 fully sealed).

    Action: ``Box(-1, 1, (7,))``: tool linear velocity (x 0.25 m/s), angular velocity (x 1 rad/s), both in the
    base frame, and the vacuum (on when > 0).

    Reward: 1 on each step on which an item is held by suction with its centre above 0.2 m, else 0.
    ``info["is_success"]`` says whether an item is held so at this step (the success of an attempt is its value
    at the last step); ``info["p_stop"]`` and ``info["p_stop_reason"]`` (``""``, ``"contact_force"``,
    ``"joint_limit"``, ``"workspace"`` or ``"singularity"``) report a protective stop, which terminates.

    A reset puts the arm at its home pose above the bin (with small joint noise). The items and a loose foam pad
    are dropped at random places (an item lands tilted on the pad's edge half of the time) after a successful
    attempt, after a seeded reset, and with ``reset_item="random"``; with ``reset_item="stay"`` they otherwise
    stay where the previous attempt left them (unless outside the bin).

    Suction: an ``adhesion`` actuator on the cup (200 N) whose control is ``seal ** 2``, the seal quality in
    [0, 1] being the product of the cup's overlap with the flat middle of the item's face, its alignment with
    the face and its closeness to it (see ``seal``).

    :param obs_mode: ``"image"`` (wrist camera) or ``"state"`` (privileged low-dim item state instead)
    :param render_mode: ``None`` or ``"rgb_array"`` (third-person camera, 320x240)
    :param item_type: ``"bag"`` (flat, soft, 0.5 kg) or ``"can"`` (taller, rigid, 0.4 kg)
    :param item_color: A name of ``ITEM_COLORS`` or an RGB triple in [0, 1]
    :param n_items: Number of items in the bin (1 to 3); holding any of them counts
    :param lighting: A name of ``LIGHTING``
    :param reset_item: ``"random"`` or ``"stay"``, where the items are after a failed attempt
    :param image_size: Side of the square wrist image
    :param seal_tolerance: Tilt in degrees between the cup and the item's face at which the seal is lost
        (it is full below a third of it)
    :param realtime: Make each ``step`` take ``CONTROL_DT`` (0.1 s) of wall time, as the real robot's 10 Hz loop:
        the step sleeps for what the simulation leaves of it (to test asynchronous learning without a robot)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        obs_mode: str = "image",
        render_mode: str | None = None,
        item_type: str = "bag",
        item_color: str | tuple[float, float, float] = "orange",
        n_items: int = 1,
        lighting: str = "default",
        reset_item: str = "random",
        image_size: int = 64,
        seal_tolerance: float = 30.0,
        realtime: bool = False,
    ) -> None:
        _check_choice("obs_mode", obs_mode, OBS_MODES)
        _check_choice("item_type", item_type, tuple(ITEM_TYPES))
        _check_choice("lighting", lighting, tuple(LIGHTING))
        _check_choice("reset_item", reset_item, RESET_ITEM)
        if render_mode is not None:
            _check_choice("render_mode", render_mode, tuple(self.metadata["render_modes"]))
        if not isinstance(n_items, (int, np.integer)) or not 1 <= n_items <= 3:
            raise ValueError(f"n_items must be an integer from 1 to 3, got {n_items!r}")
        if not isinstance(image_size, (int, np.integer)) or not 16 <= image_size <= 240:
            raise ValueError(f"image_size must be an integer from 16 to 240, got {image_size!r}")
        if not 1.0 <= seal_tolerance <= 90.0:
            raise ValueError(f"seal_tolerance must be in [1, 90] degrees, got {seal_tolerance!r}")
        self.obs_mode = obs_mode
        self.render_mode = render_mode
        self.item = ITEM_TYPES[item_type]
        self.item_type = item_type
        self._item_half = np.asarray(self.item.half_size)
        self.item_rgb = _item_rgb(item_color)
        self.n_items = int(n_items)
        self.lighting = lighting
        self.reset_item = reset_item
        self.image_size = int(image_size)
        self.seal_tolerance = np.deg2rad(seal_tolerance)
        self.realtime = bool(realtime)

        self.model = self._build_model()
        self.data = mujoco.MjData(self.model)
        self._init_indices()
        self._substeps = round(CONTROL_DT / self.model.opt.timestep / SEAL_UPDATES)

        obs_spaces: dict[str, spaces.Space] = {}
        if obs_mode == "image":
            obs_spaces["image"] = spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        else:
            obs_spaces["state"] = spaces.Box(-np.inf, np.inf, (10 * self.n_items,), np.float32)
        obs_spaces["proprio"] = spaces.Box(-np.inf, np.inf, (13,), np.float32)
        obs_spaces["vacuum"] = spaces.Box(0.0, 1.0, (1,), np.float32)
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)

        self._wrist_renderer: mujoco.Renderer | None = None
        self._scene_renderer: mujoco.Renderer | None = None
        self._pressure = 0.0
        self._vacuum_on = False
        self._last_success = False
        self._has_reset = False

    # ------------------------------------------------------------------ model
    def _build_model(self) -> mujoco.MjModel:
        spec = mujoco.MjSpec.from_file(ASSET_PATH)
        for i in range(self.n_items):
            body = spec.worldbody.add_body(name=f"item{i}", pos=[0.6, 0.0, 0.1 + 0.1 * i])
            body.add_freejoint(name=f"item{i}_free")
            shape = mujoco.mjtGeom.mjGEOM_BOX if self.item.shape == "box" else mujoco.mjtGeom.mjGEOM_CYLINDER
            size = list(self.item.half_size) + [0.0] * (3 - len(self.item.half_size))
            collision = body.add_geom(name=f"item{i}", type=shape, size=size, mass=self.item.mass)
            collision.contype, collision.conaffinity = 2, 3
            collision.solref = list(self.item.solref)
            collision.friction = [0.9, 0.005, 0.0001]
            collision.rgba = [*self.item_rgb, 1.0]
            if self.item.shape == "cylinder":
                # a square lid just inside the top rim: box-box contacts hold the cup flat on the can's end
                lid = body.add_geom(name=f"item{i}_lid", type=mujoco.mjtGeom.mjGEOM_BOX, mass=0.0)
                lid.size, lid.pos = [0.7 * size[0], 0.7 * size[0], 0.002], [0.0, 0.0, size[1] - 0.0015]
                lid.contype, lid.conaffinity, lid.solref, lid.rgba = 2, 3, list(self.item.solref), [0.7, 0.7, 0.72, 1.0]
            if self.item_type == "bag":
                # a soft-looking bag: the box is hidden under a flattened ellipsoid with crimped seams at its ends
                collision.group = 3
                hx, hy, hz = self.item.half_size
                for name, kind, pos, gsize in (
                    ("puff", mujoco.mjtGeom.mjGEOM_ELLIPSOID, [0, 0, 0], [hx * 1.02, hy * 1.05, hz * 1.15]),
                    ("seam_a", mujoco.mjtGeom.mjGEOM_BOX, [hx * 0.97, 0, 0], [0.006, hy * 0.9, 0.003]),
                    ("seam_b", mujoco.mjtGeom.mjGEOM_BOX, [-hx * 0.97, 0, 0], [0.006, hy * 0.9, 0.003]),
                ):
                    visual = body.add_geom(name=f"item{i}_{name}", type=kind, pos=pos, size=gsize, mass=0.0)
                    visual.contype = visual.conaffinity = 0
                    visual.rgba = [*(0.85 * np.asarray(self.item_rgb)), 1.0] if name != "puff" else [*self.item_rgb, 1.0]
        model = spec.compile()
        scale = LIGHTING[self.lighting]
        model.light_diffuse[:] *= scale
        model.light_specular[:] *= scale
        model.vis.headlight.diffuse[:] *= scale
        model.vis.headlight.ambient[:] *= scale
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
        return model

    def _init_indices(self) -> None:
        m = self.model
        self._arm_joints = [
            m.joint(n).id for n in ("shoulder_pan", "shoulder_lift", "elbow", "wrist_pitch", "wrist_roll", "tool_yaw")
        ]
        self._arm_qpos = m.jnt_qposadr[self._arm_joints]
        self._arm_dof = m.jnt_dofadr[self._arm_joints]
        self._joint_low = m.jnt_range[self._arm_joints, 0] + JOINT_LIMIT_MARGIN
        self._joint_high = m.jnt_range[self._arm_joints, 1] - JOINT_LIMIT_MARGIN
        self._tcp = m.site("tcp").id
        self._suction = m.actuator("suction").id
        self._cup_geom = m.geom("cup").id
        arm_bodies = {m.body(n).id for n in ("base", "shoulder", "upper_arm", "forearm", "wrist1", "wrist2", "wrist3", "cup")}
        self._is_arm_geom = np.isin(m.geom_bodyid, list(arm_bodies))
        self._is_static_geom = np.isin(m.geom_bodyid, [0, m.body("bin").id])  # table and bin
        self._item_bodies = [m.body(f"item{i}").id for i in range(self.n_items)]
        self._item_qpos = [m.jnt_qposadr[m.joint(f"item{i}_free").id] for i in range(self.n_items)]
        self._pad_qpos = m.jnt_qposadr[m.joint("padding_free").id]
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))

    # ------------------------------------------------------------ privileged
    def tool_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """:return: Position and rotation matrix of the tool centre point (its z axis points out of the cup)."""
        site = self.data.site(self._tcp)
        return site.xpos.copy(), site.xmat.reshape(3, 3).copy()

    def item_pose(self, i: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """:return: Position and quaternion (w, x, y, z) of item ``i``."""
        adr = self._item_qpos[i]
        return self.data.qpos[adr : adr + 3].copy(), self.data.qpos[adr + 3 : adr + 7].copy()

    def item_face(self, i: int = 0) -> Face:
        """:return: The flat face of item ``i`` that the cup faces most (where suction can seal), and the tool on it."""
        d, body = self.data, self._item_bodies[i]
        pos, rot = d.xpos[body], d.xmat[body].reshape(3, 3)
        tcp, tool_z = d.site_xpos[self._tcp], d.site_xmat[self._tcp].reshape(3, 3)[:, 2]
        local_z = rot.T @ tool_z
        half = self._item_half
        if self.item.shape == "box":
            axis = max(range(3), key=lambda k: abs(local_z[k]))
            lateral = [k for k in range(3) if k != axis]
            face_half, normal_half = half[lateral], half[axis]
        else:
            axis, lateral = 2, [0, 1]
            face_half, normal_half = half[[0, 0]], half[1]
        normal = (-1.0 if local_z[axis] > 0 else 1.0) * rot[:, axis]
        center = pos + normal_half * normal
        axes = rot[:, lateral].T
        tilt = math.acos(min(1.0, max(-1.0, -float(tool_z @ normal))))
        return Face(center, normal, axes, face_half, axes @ (tcp - center), float((tcp - center) @ normal), tilt)

    def seal(self, i: int = 0) -> float:
        """
        Seal quality in [0, 1] of the cup on item ``i``: product of the cup's overlap with the face, its
        alignment (full up to a third of ``seal_tolerance``, none beyond it) and its closeness (1 cm gap).
        """
        face = self.item_face(i)
        flat = self.item.flat * face.half
        if self.item.shape == "box":
            margins = flat - np.abs(face.tool_offset)
            overlap = _ramp(margins[0], -CUP_RADIUS, CUP_RADIUS) * _ramp(margins[1], -CUP_RADIUS, CUP_RADIUS)
        else:
            overlap = _ramp(flat[0] - float(np.hypot(*face.tool_offset)), -CUP_RADIUS, CUP_RADIUS)
        alignment = _ramp(face.tilt, self.seal_tolerance, self.seal_tolerance / 3)
        closeness = _ramp(face.tool_height, SEAL_GAP, 0.0)
        return overlap * alignment * closeness

    def get_state(self) -> np.ndarray:
        """:return: The simulator state (time, qpos, qvel, servo targets, pressure), recorded with demos."""
        d = self.data
        return np.concatenate([[d.time], d.qpos, d.qvel, d.act, [self._pressure]])

    # ------------------------------------------------------------------ gym
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict]:
        super().reset(seed=seed)
        loose = [*self._item_qpos, self._pad_qpos]
        kept = [self.data.qpos[adr : adr + 7].copy() for adr in loose]
        keep = (
            seed is None
            and self.reset_item == "stay"
            and self._has_reset
            and not self._last_success
            and all(self._in_bin(pose[:3]) for pose in kept)
        )
        d = self.data
        mujoco.mj_resetData(self.model, d)
        home = HOME_QPOS + self.np_random.uniform(-HOME_NOISE, HOME_NOISE, size=6)
        d.qpos[self._arm_qpos] = home
        d.act[:6] = home
        if keep:
            for adr, pose in zip(loose, kept):
                d.qpos[adr : adr + 7] = pose
        else:
            self._drop_items()
        d.ctrl[:] = 0.0
        mujoco.mj_step(self.model, d, nstep=round(0.5 / self.model.opt.timestep))  # let the items settle
        d.act[:6] = d.qpos[self._arm_qpos]
        mujoco.mj_forward(self.model, d)
        self._pressure = 0.0
        self._vacuum_on = False
        self._last_success = False
        self._has_reset = True
        return self._get_obs(), self._info(False, "", 0.0, [self.seal(i) for i in range(self.n_items)])

    def _drop_items(self) -> None:
        """
        Drop the pad and the items at random places in the bin with random yaw: each item lands on the pad's edge
        with probability ``ON_PAD_PROBABILITY`` (and lies tilted), else away from the pad and the other items.
        """
        half = self._item_half
        margin = half[0] if self.item.shape == "cylinder" else min(half[:2])
        clearance = (float(np.hypot(*half[:2])) if self.item.shape == "box" else half[0]) + PAD_HALF[0]
        rest_height = 0.012 + (half[2] if self.item.shape == "box" else half[1])
        pad_xy = self._random_xy(min(PAD_HALF[:2]), [], 0.0)
        self._place(self._pad_qpos, pad_xy, 0.012 + PAD_HALF[2])
        placed = [pad_xy]
        for i in range(self.n_items):
            if self.np_random.random() < ON_PAD_PROBABILITY:
                angle = self.np_random.uniform(-np.pi, np.pi)
                xy = pad_xy + self.np_random.uniform(0.05, 0.08) * np.array([np.cos(angle), np.sin(angle)])
                xy = np.clip(xy, BIN_CENTER - BIN_INNER_HALF + margin, BIN_CENTER + BIN_INNER_HALF - margin)
                height = rest_height + 2 * PAD_HALF[2] + 0.01 + 0.05 * i
            else:
                xy, height = self._random_xy(margin, placed, clearance), rest_height + 0.05 * i
            self._place(self._item_qpos[i], xy, height)
            placed.append(xy)

    def _random_xy(self, margin: float, others: list[np.ndarray], clearance: float) -> np.ndarray:
        """A random place in the bin ``margin`` from its walls and, if it can, ``clearance`` from ``others``."""
        limit = BIN_INNER_HALF - margin - 0.005
        for _ in range(50):
            xy = BIN_CENTER + self.np_random.uniform(-1, 1, size=2) * limit
            if all(np.linalg.norm(xy - other) > clearance for other in others):
                break
        return xy

    def _place(self, adr: int, xy: np.ndarray, height: float) -> None:
        """Put the free joint at qpos address ``adr`` at ``xy`` and ``height``, with a random yaw."""
        yaw = self.np_random.uniform(-np.pi, np.pi)
        self.data.qpos[adr : adr + 3] = [*xy, height]
        self.data.qpos[adr + 3 : adr + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]

    def _in_bin(self, pos: np.ndarray) -> bool:
        return bool(np.all(np.abs(pos[:2] - BIN_CENTER) < BIN_INNER_HALF) and pos[2] < BIN_WALL_TOP)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict]:
        start = time.perf_counter()
        action = np.clip(validate_action(action, self.action_space, "VacuumGrasp-v0"), -1.0, 1.0)
        twist = np.concatenate([action[:3] * MAX_LINEAR_SPEED, action[3:6] * MAX_ANGULAR_SPEED])
        self._vacuum_on = bool(action[6] > 0.0)
        d = self.data
        d.ctrl[:6] = self._joint_velocity(twist)
        max_force = 0.0
        for _ in range(SEAL_UPDATES):
            seal = max(self.seal(i) for i in range(self.n_items)) if self._vacuum_on else 0.0
            d.ctrl[self._suction] = seal**SUCTION_EXPONENT
            mujoco.mj_step(self.model, d, nstep=self._substeps)
            q = d.qpos[self._arm_qpos]
            d.act[:6] = np.clip(d.act[:6], q - SERVO_WINDUP, q + SERVO_WINDUP)
            max_force = max(max_force, self._collision_force())
        mujoco.mj_forward(self.model, d)  # positions and velocities of the new state
        seals = [self.seal(i) for i in range(self.n_items)]
        target = float(self._vacuum_on) * (PRESSURE_LEAK + (0.95 - PRESSURE_LEAK) * max(seals))
        self._pressure += PRESSURE_RATE * (target - self._pressure)
        reason = self._p_stop_reason(max_force)
        success = not reason and self._held(seals)
        self._last_success = success
        result = self._get_obs(), float(success), bool(reason), False, self._info(success, reason, max_force, seals)
        if self.realtime:  # the rest of the 10 Hz control period
            time.sleep(max(0.0, CONTROL_DT - (time.perf_counter() - start)))
        return result

    def _joint_velocity(self, twist: np.ndarray) -> np.ndarray:
        """Damped least-squares inverse kinematics, scaled down uniformly to respect the joint speed limits."""
        jac = self._tool_jacobian()
        qdot = jac.T @ np.linalg.solve(jac @ jac.T + IK_DAMPING**2 * np.eye(6), twist)
        return qdot / max(1.0, float(np.max(np.abs(qdot) / JOINT_SPEED_LIMIT)))

    def _tool_jacobian(self) -> np.ndarray:
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self._tcp)
        return np.vstack([self._jacp[:, self._arm_dof], self._jacr[:, self._arm_dof]])

    def _collision_force(self) -> float:
        """Normal force of the arm's contacts with the bin and the table, and of its links (not the cup face) with items."""
        d = self.data
        geom = d.contact.geom
        arm = self._is_arm_geom[geom]
        arm_geom = np.where(arm[:, 0], geom[:, 0], geom[:, 1])
        other = np.where(arm[:, 0], geom[:, 1], geom[:, 0])
        counted = (arm[:, 0] != arm[:, 1]) & (d.contact.efc_address >= 0)
        counted &= self._is_static_geom[other] | (arm_geom != self._cup_geom)
        force = np.zeros(6)
        total = 0.0
        for k in np.flatnonzero(counted):
            mujoco.mj_contactForce(self.model, d, int(k), force)
            total += abs(force[0])
        return total

    def _p_stop_reason(self, contact_force: float) -> str:
        q = self.data.qpos[self._arm_qpos]
        tcp = self.data.site(self._tcp).xpos
        if contact_force > MAX_CONTACT_FORCE:
            return "contact_force"
        if np.any(q < self._joint_low) or np.any(q > self._joint_high):
            return "joint_limit"
        if np.any(tcp < WORKSPACE_LOW) or np.any(tcp > WORKSPACE_HIGH):
            return "workspace"
        if np.linalg.svd(self._tool_jacobian(), compute_uv=False)[-1] < MIN_SINGULAR_VALUE:
            return "singularity"
        return ""

    def _held(self, seals: list[float]) -> bool:
        return self._vacuum_on and any(
            seal >= HOLD_SEAL and self.data.xpos[body][2] > LIFT_HEIGHT for seal, body in zip(seals, self._item_bodies)
        )

    def _info(self, success: bool, reason: str, contact_force: float, seals: list[float]) -> dict[str, Any]:
        return {
            "is_success": success,
            "p_stop": bool(reason),
            "p_stop_reason": reason,
            "contact_force": contact_force,
            "seal": max(seals),
        }

    def _get_obs(self) -> dict[str, np.ndarray]:
        tcp, tool = self.tool_pose()
        velocity = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self._tcp, velocity, 0)
        obs: dict[str, np.ndarray] = {}
        if self.obs_mode == "image":
            obs["image"] = self._render_camera("wrist")
        else:
            items = [np.concatenate([pos, quat, pos - tcp]) for pos, quat in map(self.item_pose, range(self.n_items))]
            obs["state"] = np.concatenate(items).astype(np.float32)
        obs["proprio"] = np.concatenate([tcp, _mat_to_quat(tool), velocity[3:], velocity[:3]]).astype(np.float32)
        noise = self.np_random.normal(0.0, PRESSURE_NOISE) if self._vacuum_on else 0.0
        obs["vacuum"] = np.array([np.clip(self._pressure + noise, 0.0, 1.0)], dtype=np.float32)
        return obs

    # ------------------------------------------------------------- rendering
    def _render_camera(self, camera: str) -> np.ndarray:
        if camera == "wrist":
            if self._wrist_renderer is None:
                self._wrist_renderer = _make_renderer(self.model, self.image_size, self.image_size)
            renderer = self._wrist_renderer
        else:
            if self._scene_renderer is None:
                self._scene_renderer = _make_renderer(self.model, 240, 320)
            renderer = self._scene_renderer
        renderer.update_scene(self.data, camera=camera)
        return renderer.render()

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self._render_camera("scene")
        return None

    def close(self) -> None:
        for renderer in (self._wrist_renderer, self._scene_renderer):
            if renderer is not None:
                renderer.close()
        self._wrist_renderer = self._scene_renderer = None


def _make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as error:  # mujoco.FatalError (gladLoadGL error), or the GL library's own error
        raise gl_context_error(error) from error
    for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
        renderer.scene.flags[flag] = False
    return renderer


def _check_choice(name: str, value: Any, choices: tuple) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


def _item_rgb(color: str | tuple[float, float, float]) -> tuple[float, float, float]:
    if isinstance(color, str):
        _check_choice("item_color", color, tuple(ITEM_COLORS))
        return ITEM_COLORS[color]
    rgb = tuple(float(c) for c in color)
    if len(rgb) != 3 or not all(0.0 <= c <= 1.0 for c in rgb):
        raise ValueError(f"item_color must be a name of {list(ITEM_COLORS)} or an RGB triple in [0, 1], got {color!r}")
    return rgb


@dataclass(frozen=True)
class OperatorSkill:
    """
    Noise model of a teleoperator.

    :param delay: Range (inclusive) of the reaction delay in control steps, drawn per attempt
    :param velocity_noise: Standard deviation of the Gaussian noise on each velocity command (action units)
    :param aim_error: Standard deviation of where on the face the operator aims the cup, per attempt, as a fraction
        of the face's half extents
    :param tilt_error: Standard deviation (rad) of the operator's error in matching the face's tilt, per attempt
    :param gain: Range of the operator's proportional gain (1/s), drawn per attempt
    :param approach_height: Range (m) of the height above the face from which the cup descends, per attempt
    :param approach_offset: Largest lateral offset (m) of the approach waypoint, per attempt
    """

    delay: tuple[int, int]
    velocity_noise: float
    aim_error: float
    tilt_error: float
    gain: tuple[float, float]
    approach_height: tuple[float, float]
    approach_offset: float


OPERATOR_SKILLS: dict[str, OperatorSkill] = {
    "ph": OperatorSkill((0, 2), 0.1, 0.15, 0.05, (2.0, 3.5), (0.04, 0.16), 0.08),
    "mh": OperatorSkill((0, 3), 0.15, 0.3, 0.08, (1.5, 4.5), (0.04, 0.2), 0.1),
}
DESCENT_SPEED = 0.1  # m/s along the face normal, slowing down near the face
PRESS_DEPTH = 0.005  # m: the operator aims this far into the face
LIFT_TOOL_HEIGHT = 0.35  # m, where the operator carries the item
LIFT_SPEED = 0.15  # m/s


class VacuumGraspDemonstrator:
    """
    Scripted "teleoperator" of ``VacuumGrasp-v0`` over privileged state: move above the item's face with the
    cup aligned to it, descend, switch the vacuum on near the face, lift once the pressure shows a seal, then
    hold. Its commands have a reaction delay, Gaussian noise, an aim error on the face, a tilt error and a
    varied approach waypoint and speed; if the item is lost it tries again.

    :param env: A ``VacuumGrasp-v0`` env (wrapped or not)
    :param quality: ``"ph"`` (proficient) or ``"mh"`` (noisier operators of mixed skill)
    :param seed: Seed of the operator's own noise
    """

    def __init__(self, env: gym.Env, quality: str = "ph", seed: int | None = None) -> None:
        if not isinstance(env.unwrapped, VacuumGraspEnv):
            raise ValueError(f"VacuumGraspDemonstrator needs a VacuumGraspEnv, got {type(env.unwrapped).__name__}")
        _check_choice("quality", quality, tuple(OPERATOR_SKILLS))
        self.env: VacuumGraspEnv = env.unwrapped
        self.skill = OPERATOR_SKILLS[quality]
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        """Draw this attempt's operator parameters; call after each ``env.reset``."""
        skill = self.skill
        self.delay = int(self.rng.integers(skill.delay[0], skill.delay[1] + 1))
        self.gain = self.rng.uniform(*skill.gain)
        self.aim = self.rng.normal(0.0, skill.aim_error, size=2)
        self.tilt = self.rng.normal(0.0, skill.tilt_error, size=3)
        self.approach_height = self.rng.uniform(*skill.approach_height)
        self.approach_offset = self.rng.uniform(-skill.approach_offset, skill.approach_offset, size=3)
        self.phase = "approach"
        self.target = 0
        self.pressed = 0
        self.pending: deque[np.ndarray] = deque(np.zeros(7, np.float32) for _ in range(self.delay))

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        action = self._intent(float(obs["vacuum"][0]))
        action[:6] += self.rng.normal(0.0, self.skill.velocity_noise, size=6)
        self.pending.append(np.clip(action, -1.0, 1.0).astype(np.float32))
        return self.pending.popleft()

    def _intent(self, pressure: float) -> np.ndarray:
        env = self.env
        tcp, tool = env.tool_pose()
        if self.phase in ("approach", "descend"):
            self.target = self._closest_item(tcp)
        face = env.item_face(self.target)
        aim = face.center + (self.aim * face.half) @ face.axes
        down = -face.normal + np.cross(self.tilt, -face.normal)
        vacuum = -1.0
        if self.phase == "approach":
            waypoint = aim + face.normal * self.approach_height + self.approach_offset * [1.0, 1.0, 0.3]
            linear = self.gain * (waypoint - tcp)
            if np.linalg.norm(waypoint - tcp) < 0.02:
                self.phase = "descend"
        elif self.phase == "descend":
            height = float(np.dot(tcp - aim, face.normal))
            off_axis = (aim - tcp) + height * face.normal
            linear = self.gain * off_axis - min(DESCENT_SPEED, self.gain * (height + PRESS_DEPTH)) * face.normal
            vacuum = 1.0 if height < 0.03 else -1.0
            self.pressed = self.pressed + 1 if height < 0.0 else 0
            if pressure > 0.6 or self.pressed > 3:
                self.phase = "lift"
        else:
            vacuum = 1.0
            linear = np.array([0.0, 0.0, min(LIFT_SPEED, self.gain * (LIFT_TOOL_HEIGHT - tcp[2]))])
            down = np.array([0.0, 0.0, -1.0])
            if pressure < 0.3 and tcp[2] < LIFT_TOOL_HEIGHT - 0.05:
                self.phase = "approach"  # lost it: try again
        angular = self.gain * np.cross(tool[:, 2], down / np.linalg.norm(down))
        return np.concatenate([linear / MAX_LINEAR_SPEED, angular / MAX_ANGULAR_SPEED, [vacuum]])

    def _closest_item(self, tcp: np.ndarray) -> int:
        """The item whose face is nearest to the tool, preferring the highest items (on top of a pile)."""
        centers = [self.env.item_face(i).center for i in range(self.env.n_items)]
        return int(np.argmin([np.linalg.norm(c[:2] - tcp[:2]) - 2.0 * c[2] for c in centers]))
