import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env

import sb3_simplified_q.envs  # noqa: F401
from sb3_simplified_q.data.datasets import load_robomimic_hdf5
from sb3_simplified_q.envs import collect_demos, make_demonstrator
from sb3_simplified_q.envs.vacuum_grasp import LIFT_HEIGHT, MAX_LINEAR_SPEED, VacuumGraspDemonstrator, VacuumGraspEnv


@pytest.fixture
def state_env():
    env = gym.make("VacuumGrasp-v0", obs_mode="state")
    yield env
    env.close()


def _move_to(env: gym.Env, target: np.ndarray, vacuum: float, steps: int) -> tuple[dict, dict]:
    """Drive the tool toward ``target`` with the cup pointing down, for ``steps`` steps."""
    for _ in range(steps):
        tcp, tool = env.unwrapped.tool_pose()
        linear = np.clip(4.0 * (target - tcp) / MAX_LINEAR_SPEED, -1, 1)
        angular = np.clip(3.0 * np.cross(tool[:, 2], [0.0, 0.0, -1.0]), -1, 1)
        obs, _, terminated, _, info = env.step(np.r_[linear, angular, vacuum].astype(np.float32))
        assert not terminated, info
    return obs, info


@pytest.mark.parametrize("obs_mode", ["image", "state"])
def test_env_checkers(obs_mode):
    env = gym.make("VacuumGrasp-v0", obs_mode=obs_mode, render_mode="rgb_array").unwrapped
    check_env(env)
    gym_check_env(env, skip_render_check=False)
    obs, _ = env.reset(seed=0)
    assert set(obs) == ({"image", "proprio", "vacuum"} if obs_mode == "image" else {"state", "proprio", "vacuum"})
    assert env.render().shape == (240, 320, 3)
    if obs_mode == "image":
        image = obs["image"]
        assert image.shape == (64, 64, 3) and image.dtype == np.uint8 and image.std() > 10
    env.close()


@pytest.mark.parametrize("obs_mode", ["image", "state"])
def test_determinism(obs_mode):
    rollouts = []
    for _ in range(2):
        env = gym.make("VacuumGrasp-v0", obs_mode=obs_mode)
        env.action_space.seed(3)
        observations = [env.reset(seed=7)[0]]
        for _ in range(15):
            observations.append(env.step(env.action_space.sample())[0])
        rollouts.append(observations)
        env.close()
    for first, second in zip(*rollouts):
        for key in first:
            np.testing.assert_array_equal(first[key], second[key])
    env = gym.make("VacuumGrasp-v0", obs_mode=obs_mode)
    other = env.reset(seed=8)[0]
    env.close()
    assert not np.array_equal(other["proprio"], rollouts[0][0]["proprio"])


def test_p_stop_on_bin_wall(state_env):
    obs, _ = state_env.reset(seed=0)
    for _ in range(40):
        high = obs["proprio"][2] > 0.09  # go down into the bin, then sideways into its wall
        action = np.array([0, 0 if high else -1, -1 if high else 0, 0, 0, 0, -1], np.float32)
        obs, reward, terminated, truncated, info = state_env.step(action)
        if terminated:
            break
    assert terminated and not truncated and reward == 0.0
    assert info["p_stop"] and info["p_stop_reason"] == "contact_force" and info["contact_force"] > 100


@pytest.mark.parametrize(
    "direction, reasons",
    [([1, 0, 1], ("singularity", "joint_limit")), ([-1, 0, 0], ("workspace",)), ([0, 1, 0.3], ("workspace",))],
)
def test_p_stop_when_leaving(state_env, direction, reasons):
    state_env.reset(seed=0)
    for _ in range(60):
        _, _, terminated, _, info = state_env.step(np.array([*direction, 0, 0, 0, -1], np.float32))
        if terminated:
            break
    assert terminated and info["p_stop_reason"] in reasons


def test_suction_holds_when_sealed_and_drops_when_released(state_env):
    env = state_env.unwrapped
    state_env.reset(seed=2)
    assert env.item_face().normal[2] > 0.999  # lying flat
    _move_to(state_env, env.item_face().center + np.array([0, 0, 0.04]), -1.0, 12)
    assert env.seal() == 0.0  # too far above the face
    obs, info = _move_to(state_env, env.item_face().center - np.array([0, 0, 0.003]), -1.0, 10)
    assert info["seal"] > 0.9 and obs["vacuum"][0] == 0.0  # sealed but the vacuum is off
    obs, _ = _move_to(state_env, env.item_face().center - np.array([0, 0, 0.003]), 1.0, 3)
    assert obs["vacuum"][0] > 0.8
    tcp = env.tool_pose()[0]
    rewards = []
    for _ in range(16):
        _, reward, _, _, info = state_env.step(np.array([0, 0, 0.6, 0, 0, 0, 1], np.float32))
        rewards.append(reward)
    assert env.item_pose()[0][2] > LIFT_HEIGHT and env.tool_pose()[0][2] > tcp[2] + 0.15
    assert rewards[-1] == 1.0 and info["is_success"]
    obs, reward, _, _, info = state_env.step(np.array([0, 0, 0, 0, 0, 0, -1], np.float32))
    for _ in range(4):
        obs, reward, _, _, info = state_env.step(np.zeros(7, np.float32))
    assert env.item_pose()[0][2] < 0.1 and reward == 0.0 and not info["is_success"] and obs["vacuum"][0] < 0.05


def test_partial_seal_when_misaligned(state_env):
    env = state_env.unwrapped
    state_env.reset(seed=2)
    _move_to(state_env, env.item_face().center - np.array([0, 0, 0.002]), -1.0, 22)
    aligned = env.seal()
    for _ in range(3):  # tilt the cup by about 15 degrees
        state_env.step(np.array([0, 0, 0, 0.9, 0, 0, -1], np.float32))
    partial = env.seal()
    assert aligned > 0.9 and 0.0 < partial < 0.9


def test_reset_item_stay_and_random():
    env = gym.make("VacuumGrasp-v0", obs_mode="state", reset_item="stay")
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(7, np.float32))
    pose = env.unwrapped.item_pose()[0]
    env.reset()
    np.testing.assert_allclose(env.unwrapped.item_pose()[0], pose, atol=2e-3)
    env.close()
    env = gym.make("VacuumGrasp-v0", obs_mode="state")
    env.reset(seed=0)
    pose = env.unwrapped.item_pose()[0]
    env.reset()
    assert np.linalg.norm(env.unwrapped.item_pose()[0][:2] - pose[:2]) > 1e-3
    env.close()


def test_items_lie_flat_or_tilted_on_the_pad(state_env):
    tilts = []
    for seed in range(8):
        state_env.reset(seed=seed)
        tilts.append(np.degrees(np.arccos(state_env.unwrapped.item_face().normal[2])))
        assert state_env.unwrapped._in_bin(state_env.unwrapped.item_pose()[0])
    assert min(tilts) < 1.0 and 15.0 < max(tilts) < 35.0


def test_demonstrator_succeeds(state_env):
    demonstrator = make_demonstrator(state_env, seed=0)
    assert isinstance(demonstrator, VacuumGraspDemonstrator)
    successes = 0
    for seed in range(6):
        obs, _ = state_env.reset(seed=seed)
        demonstrator.reset()
        total = 0.0
        for _ in range(60):
            action = demonstrator(obs)
            assert state_env.action_space.contains(action)
            obs, reward, terminated, truncated, info = state_env.step(action)
            total += reward
            if terminated or truncated:
                break
        successes += info["is_success"]
        assert truncated or info["p_stop"]
        assert total > 0 or not info["is_success"]
    assert successes >= 4  # 4 of these 6 attempts (it succeeds in about 75% of attempts)


@pytest.mark.parametrize(
    "kwargs", [{"item_type": "can"}, {"n_items": 3}, {"item_color": "blue", "lighting": "dim"}, {"lighting": "bright"}]
)
def test_variants(kwargs):
    env = gym.make("VacuumGrasp-v0", **kwargs)
    obs, _ = env.reset(seed=0)
    default = gym.make("VacuumGrasp-v0")
    default_obs, _ = default.reset(seed=0)
    assert env.observation_space == default.observation_space
    assert not np.array_equal(obs["image"], default_obs["image"])
    env.step(env.action_space.sample())
    env.close()
    default.close()


def test_hdf5_roundtrip(tmp_path):
    path = tmp_path / "vg.hdf5"
    dataset, stats = collect_demos("VacuumGrasp-v0", 1, out=str(path), seed=0)
    assert stats["kept"] == 1 and 0 < stats["success_rate"] <= 1
    loaded = load_robomimic_hdf5(path)
    assert loaded.env_args["env_name"] == "VacuumGrasp-v0"
    for written, read in zip(dataset.episodes, loaded.episodes):
        np.testing.assert_array_equal(written.actions, read.actions)
        for key in ("image", "proprio", "vacuum"):
            np.testing.assert_array_equal(written.observations[key], read.observations[key])
            np.testing.assert_array_equal(written.next_observations[key], read.next_observations[key])
        assert read.success and read.rewards.sum() > 0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"obs_mode": "pixels"}, "obs_mode"),
        ({"item_type": "box"}, "item_type"),
        ({"item_color": "mauve"}, "item_color"),
        ({"item_color": (1.0, 2.0, 0.0)}, "item_color"),
        ({"n_items": 4}, "n_items"),
        ({"lighting": "disco"}, "lighting"),
        ({"reset_item": "never"}, "reset_item"),
        ({"render_mode": "human"}, "render_mode"),
        ({"image_size": 8}, "image_size"),
        ({"seal_tolerance": 0.0}, "seal_tolerance"),
    ],
)
def test_bad_kwargs(kwargs, message):
    with pytest.raises(ValueError, match=message):
        VacuumGraspEnv(**kwargs)


def test_demonstrator_bad_quality(state_env):
    with pytest.raises(ValueError, match="quality"):
        VacuumGraspDemonstrator(state_env, quality="expert")


BAD_ACTIONS = [
    (np.full(7, np.nan), "non-finite"),
    (np.full(7, np.inf), "non-finite"),
    (np.array([0, 0, 0, 0, 0, 0, -np.inf]), r"non-finite entries \(NaN or inf\) at indices \[6\]"),
    (np.zeros(6), r"shape \(6,\), the action space expects \(7,\)"),
    (np.zeros((1, 7)), r"shape \(1, 7\)"),
    (np.zeros(8), "shape"),
    (["a"] * 7, "not an array of numbers"),
]


@pytest.mark.parametrize("action, message", BAD_ACTIONS)
def test_bad_actions_are_refused_and_change_nothing(state_env, action, message):
    state_env.reset(seed=0)
    sim = state_env.unwrapped
    before = (sim.data.qpos.copy(), sim.data.qvel.copy(), sim.data.time, sim.data.ctrl.copy())
    with pytest.raises(ValueError, match=message):
        state_env.step(action)
    after = (sim.data.qpos, sim.data.qvel, sim.data.time, sim.data.ctrl)
    assert all(np.array_equal(a, b) for a, b in zip(before, after))
    obs, *_ = state_env.step(np.zeros(7))  # the env goes on after a refused command
    assert np.all(np.isfinite(obs["proprio"]))


HEADLESS_SCRIPT = """
import os, sys
import gymnasium as gym
import sb3_simplified_q.envs
env = gym.make("VacuumGrasp-v0")
obs, _ = env.reset(seed=0)
print(os.environ.get("MUJOCO_GL"), obs["image"].shape, int(obs["image"].std() > 0))
"""


def _run_without_display(script, **env_vars):
    import os
    import subprocess
    import sys

    env = {key: value for key, value in os.environ.items() if key not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    env.pop("WAYLAND_DISPLAY", None)
    env.update(env_vars)
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)


def test_headless_backend_chosen_without_display():
    """With neither MUJOCO_GL nor a display, the env picks a headless backend and renders its image."""
    result = _run_without_display(HEADLESS_SCRIPT)
    assert result.returncode == 0, result.stderr
    backend, image = result.stdout.strip().split("\n")[-1].split(" ", 1)
    assert backend in ("egl", "osmesa") and image == "(64, 64, 3) 1"  # a rendered, non-blank wrist image


def test_user_gl_setting_wins_and_a_failure_names_the_variable():
    # glfw cannot open a context without a display: the error says what to set instead
    result = _run_without_display(HEADLESS_SCRIPT, MUJOCO_GL="glfw")
    assert result.returncode != 0
    assert "RuntimeError: MuJoCo could not create an OpenGL context (MUJOCO_GL=glfw)" in result.stderr
    assert "set MUJOCO_GL=egl" in result.stderr and "MUJOCO_GL=osmesa" in result.stderr


def test_no_headless_library_leaves_the_setting_alone(monkeypatch):
    import os
    import sys

    from sb3_simplified_q.envs import headless

    for name in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delitem(sys.modules, "mujoco", raising=False)  # as before MuJoCo is imported
    monkeypatch.setattr(headless.ctypes.util, "find_library", lambda name: "libOSMesa.so" if name == "OSMesa" else None)
    assert headless.configure_headless_rendering() == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setattr(headless.ctypes.util, "find_library", lambda name: None)
    assert headless.configure_headless_rendering() is None and "MUJOCO_GL" not in os.environ
    monkeypatch.setenv("MUJOCO_GL", "glx")
    assert headless.configure_headless_rendering() == "glx"  # the user's setting is kept
