import json

import gymnasium as gym
import h5py
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

import sb3_simplified_q.envs
from sb3_simplified_q.common.evaluation import evaluate_policy_success
from sb3_simplified_q.data.buffers import DictDemoReplayBuffer
from sb3_simplified_q.data.datasets import load_robomimic_hdf5
from sb3_simplified_q.envs.robomimic_tasks import MH_OPERATORS, OBS_KEYS, RobomimicDemonstrator

TASKS = ("Lift", "Can", "Square")
#: robomimic's low-dim shapes of each task
OBJECT_DIMS = {"Lift": 10, "Can": 14, "Square": 14}
#: robomimic's env_name of each task
ENV_NAMES = {"Lift": "Lift", "Can": "PickPlaceCan", "Square": "NutAssemblySquare"}


def make(task, **kwargs):
    return gym.make(f"Robomimic{task}-v0", **kwargs)


def run_episode(env, policy, seed):
    obs, _ = env.reset(seed=seed)
    policy.reset()
    length, done = 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        length += 1
        done = terminated or truncated
    return info["is_success"], length, reward, terminated


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("obs_format", ["dict", "box"])
def test_check_env(task, obs_format):
    env = make(task, obs_format=obs_format)
    check_env(env.unwrapped, warn=False)
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_observations_are_robomimic_low_dim(task):
    env = make(task)
    obs, info = env.reset(seed=0)
    shapes = {"robot0_eef_pos": (3,), "robot0_eef_quat": (4,), "robot0_gripper_qpos": (2,), "object": (OBJECT_DIMS[task],)}
    assert {key: value.shape for key, value in obs.items()} == shapes
    assert {key: space.shape for key, space in env.observation_space.spaces.items()} == shapes
    assert info == {"is_success": False}
    # "object" is robosuite's object-state, and its object-to-gripper part is filled from the first step
    raw = env.unwrapped.robosuite_env._get_observations(force_update=True)
    np.testing.assert_allclose(obs["object"], raw["object-state"])
    np.testing.assert_allclose(
        obs["robot0_eef_pos"], env.unwrapped.sim.data.site_xpos[env.unwrapped.robosuite_env.robots[0].eef_site_id["right"]]
    )
    if task != "Lift":  # Can and Square start with the object-to-eef position, not left at robosuite's zero placeholder
        assert np.linalg.norm(obs["object"][:3]) > 0.01
    box_env = make(task, obs_format="box")
    box_obs, _ = box_env.reset(seed=0)
    assert box_obs.shape == (9 + OBJECT_DIMS[task],)
    np.testing.assert_allclose(box_obs, np.concatenate([obs[key] for key in OBS_KEYS]))
    env.close()
    box_env.close()


def test_seeding_reproduces_episodes():
    first, second = make("Can"), make("Can")
    actions = np.random.default_rng(0).uniform(-1, 1, (15, 7))
    trajectories = []
    for env in (first, second):
        obs, _ = env.reset(seed=11)
        trajectories.append([obs["object"]] + [env.step(action)[0]["object"] for action in actions])
    np.testing.assert_array_equal(np.array(trajectories[0]), np.array(trajectories[1]))
    other, _ = first.reset(seed=12)
    assert not np.allclose(other["object"], trajectories[0][0])
    first.close()
    second.close()


def test_horizons_and_sparse_reward():
    assert make("Lift").unwrapped.horizon == 400
    assert make("Lift", horizon="mh").unwrapped.horizon == 500
    env = make("Lift", horizon=5)
    env.reset(seed=0)
    for step in range(5):
        _, reward, terminated, truncated, info = env.step(np.zeros(7, dtype=np.float32))
        assert reward == 0.0 and not terminated and not info["is_success"]
        assert truncated == (step == 4)
    with pytest.raises(ValueError, match="horizon"):
        make("Lift", horizon="long")
    with pytest.raises(ValueError, match="task"):
        gym.make("RobomimicLift-v0", task="Stack")


@pytest.mark.parametrize("task", TASKS)
def test_ph_demonstrator_succeeds(task):
    env = make(task)
    demonstrator = sb3_simplified_q.envs.make_demonstrator(env, quality="ph", seed=0)
    assert isinstance(demonstrator, RobomimicDemonstrator)
    for seed in range(2):
        success, length, reward, terminated = run_episode(env, demonstrator, seed)
        assert success and terminated and reward == 1.0, (task, seed, length)
        assert length < 250
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_mh_demonstrator_succeeds(task):
    env = make(task, horizon="mh", obs_format="box")  # the demonstrator reads the simulator, not the observation
    demonstrator = RobomimicDemonstrator(env, quality="mh", seed=1)
    results = [run_episode(env, demonstrator, seed) for seed in range(2)]
    assert all(success for success, *_ in results), results
    env.close()


def test_mh_draws_operators_of_different_skill():
    env = make("Lift")
    mh = RobomimicDemonstrator(env, quality="mh", seed=0)
    names = set()
    for _ in range(30):
        mh.reset()
        names.add(mh.operator.name)
    assert names == {operator.name for operator in MH_OPERATORS}
    ph = RobomimicDemonstrator(env, quality="ph", seed=0)
    ph.reset()
    assert ph.operator.name == "proficient"
    with pytest.raises(ValueError, match="quality"):
        RobomimicDemonstrator(env, quality="expert")
    env.close()


@pytest.fixture(scope="module")
def lift_demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "lift_ph.hdf5"
    dataset, stats = sb3_simplified_q.envs.collect_demos("RobomimicLift-v0", n=2, out=str(path), quality="ph", seed=0)
    return path, dataset, stats


def test_recorded_hdf5_has_robomimic_layout_and_reloads(lift_demos):
    path, dataset, stats = lift_demos
    assert stats["kept"] == 2 and stats["success_rate"] == 1.0
    with h5py.File(path, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        assert {"env_name", "type", "env_kwargs"} <= set(env_args)
        demo = f["data/demo_0"]
        length = int(demo.attrs["num_samples"])
        for group in ("obs", "next_obs"):
            assert set(demo[group]) == set(OBS_KEYS)
            assert demo[f"{group}/object"].shape == (length, 10)
        assert demo["actions"].shape == (length, 7)
        assert demo["dones"][-1] == 1 and demo["rewards"][-1] == 1.0
        states = demo["states"][()]
        obs = {key: demo[f"obs/{key}"][()] for key in OBS_KEYS}
    # states[t] is the simulator state at obs[t]: restoring it gives the same observation (exactly after the reset;
    # robosuite reads a step's observation one physics substep before its final state, hence 2 mm later on)
    env = make("Lift")
    env.reset(seed=0)
    assert states.shape == (length, env.unwrapped.get_state().size)
    for t, atol in ((0, 1e-9), (length // 2, 2e-3), (length - 1, 2e-3)):
        env.unwrapped.sim.set_state_from_flattened(states[t])
        env.unwrapped.sim.forward()
        raw = env.unwrapped.robosuite_env._get_observations(force_update=True)
        np.testing.assert_allclose(raw["object-state"], obs["object"][t], atol=atol)
        np.testing.assert_allclose(raw["robot0_eef_pos"], obs["robot0_eef_pos"][t], atol=atol)
    loaded = load_robomimic_hdf5(path)
    buffer = DictDemoReplayBuffer(1000, env.observation_space, env.action_space, device="cpu")
    assert buffer.add_demos(loaded, source=str(path)) == len(dataset) == sum(len(episode) for episode in loaded.episodes)
    assert buffer.demo_size() > 0
    env.close()


def test_recorded_hdf5_has_robosuite_env_meta(lift_demos):
    path, _, _ = lift_demos
    with h5py.File(path, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        assert env_args["env_name"] == "Lift" and env_args["type"] == 1
        assert env_args["env_kwargs"]["robots"] == ["Panda"] and env_args["env_kwargs"]["control_freq"] == 20
        assert f["data/demo_0"].attrs["model_file"].startswith("<mujoco")


def test_env_args_are_robomimic_env_meta():
    env = make("Square")
    env_args = env.unwrapped.env_args
    assert env_args["env_name"] == "NutAssemblySquare" and env_args["type"] == env_args["env_type"] == 1
    kwargs = env_args["env_kwargs"]
    assert kwargs["robots"] == ["Panda"] and kwargs["control_freq"] == 20 and kwargs["use_object_obs"]
    assert not kwargs["has_renderer"] and not kwargs["has_offscreen_renderer"] and not kwargs["use_camera_obs"]
    assert kwargs["controller_configs"]["body_parts"]["right"]["type"] == "OSC_POSE"
    json.dumps(env_args)  # serialisable, as the HDF5 attribute needs
    assert env.unwrapped.get_model_xml().startswith("<mujoco")
    env.close()


def test_hand_made_robomimic_file_loads(tmp_path):
    """A file in the layout of robomimic's low_dim.hdf5 (extra obs keys, float64, masks), written with h5py only."""
    env = make("Lift")
    rng = np.random.default_rng(0)
    extra_keys = {"robot0_joint_pos": 7, "robot0_joint_vel": 7, "robot0_eef_vel_lin": 3}
    path = tmp_path / "low_dim.hdf5"
    lengths = [6, 9, 4]
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(env.unwrapped.env_args)
        data.attrs["total"] = sum(lengths)
        for k, length in enumerate(lengths):
            obs, _ = env.reset(seed=k)
            frames, states = [obs], [env.unwrapped.get_state()]
            actions = rng.uniform(-1, 1, (length, 7))
            for action in actions:
                frames.append(env.step(action)[0])
                states.append(env.unwrapped.get_state())
            demo = data.create_group(f"demo_{k}")
            demo.attrs["num_samples"] = length
            demo.attrs["model_file"] = env.unwrapped.get_model_xml()
            for key in OBS_KEYS:
                series = np.stack([frame[key] for frame in frames])
                demo.create_dataset(f"obs/{key}", data=series[:-1])
                demo.create_dataset(f"next_obs/{key}", data=series[1:])
            for key, dim in extra_keys.items():
                series = rng.standard_normal((length + 1, dim))
                demo.create_dataset(f"obs/{key}", data=series[:-1])
                demo.create_dataset(f"next_obs/{key}", data=series[1:])
            demo.create_dataset("actions", data=actions)
            demo.create_dataset("rewards", data=np.zeros(length))
            demo.create_dataset("dones", data=np.zeros(length, dtype=np.int64))
            demo.create_dataset("states", data=np.stack(states[:-1]))
        f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_2"]))
        f.create_dataset("mask/valid", data=np.array([b"demo_1"]))
    loaded = load_robomimic_hdf5(path, filter_key="train")
    assert [len(episode) for episode in loaded.episodes] == [6, 4]
    assert loaded.env_args["env_name"] == "Lift" and loaded.model_files[0].startswith("<mujoco")
    buffer = DictDemoReplayBuffer(1000, env.observation_space, env.action_space, device="cpu")
    added = buffer.add_demos(loaded, key_map=dict.fromkeys(extra_keys), source=str(path))
    assert added == 10
    np.testing.assert_allclose(loaded.episodes[1].observations["object"][0], env.reset(seed=2)[0]["object"])
    env.close()


class _EveryOtherEpisode:
    """The PH demonstrator on even episodes, a still arm on odd ones."""

    def __init__(self, env):
        self.demonstrator = RobomimicDemonstrator(env, quality="ph", seed=0)
        self.episodes = 0

    def reset(self):
        self.demonstrator.reset()
        self.episodes += 1

    def __call__(self, obs):
        action = self.demonstrator(obs)
        return action if self.episodes % 2 == 1 else np.zeros_like(action)


def test_evaluate_policy_success():
    env = make("Lift", horizon=60)
    results = evaluate_policy_success(_EveryOtherEpisode(env), env, n_episodes=4, seed=0)
    assert results["success_rate"] == 0.5 and results["successes"] == [True, False, True, False]
    assert results["returns"] == [1.0, 0.0, 1.0, 0.0] and results["mean_return"] == 0.5
    assert results["lengths"][1] == results["lengths"][3] == 60 and max(results["lengths"][::2]) < 60
    assert results["p_stop_rate"] == 0.0 and results["n_episodes"] == 4

    class StillModel:
        def predict(self, obs, deterministic=False):
            assert deterministic
            return np.zeros(7, dtype=np.float32), None

    still = evaluate_policy_success(StillModel(), make("Can", horizon=3), n_episodes=2)
    assert still["success_rate"] == 0.0 and still["lengths"] == [3, 3]
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate_policy_success(StillModel(), env, n_episodes=0)
    env.close()


def test_evaluate_script(tmp_path):
    from importlib.util import module_from_spec, spec_from_file_location
    from pathlib import Path

    from sb3_simplified_q import SimplifiedQ

    model = SimplifiedQ("MultiInputPolicy", make("Lift"), policy_kwargs={"net_arch": [8]}, seed=0, device="cpu")
    model.save(tmp_path / "model.zip")
    script = Path(__file__).resolve().parents[1] / "scripts" / "evaluate.py"
    spec = spec_from_file_location("evaluate_script", script)
    module = module_from_spec(spec)
    spec.loader.exec_module(module)
    argv = ["--algo", "simplified_q", "--model", str(tmp_path / "model.zip"), "--env", "RobomimicLift-v0", "--n", "2"]
    results = module.main([*argv, "--env-kwargs", "horizon=4"])
    assert results["success_rate"] == 0.0 and results["lengths"] == [4, 4]


@pytest.mark.parametrize(
    "action, message",
    [
        (np.full(7, np.nan), "non-finite"),
        (np.array([0, 0, np.inf, 0, 0, 0, 0]), r"non-finite entries \(NaN or inf\) at indices \[2\]"),
        (np.zeros(6), r"RobomimicLift-v0.step: the action has shape \(6,\), the action space expects \(7,\)"),
        (None, "not an array of numbers|shape"),
    ],
)
def test_bad_actions_are_refused_and_change_nothing(action, message):
    env = make("Lift")
    env.reset(seed=0)
    sim = env.unwrapped.sim
    before = (sim.data.qpos.copy(), sim.data.qvel.copy(), sim.data.time, env.unwrapped._steps)
    with pytest.raises(ValueError, match=message):
        env.step(action)
    after = (sim.data.qpos, sim.data.qvel, sim.data.time, env.unwrapped._steps)
    assert all(np.array_equal(a, b) for a, b in zip(before, after))
    env.close()
