import json

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.envs import SimpleMultiObsEnv

from sb3_simplified_q.data.buffers import DictDemoReplayBuffer
from sb3_simplified_q.data.datasets import (
    DemoDataError,
    DemoDataset,
    Episode,
    RecordEpisodes,
    load_robomimic_hdf5,
    record_episodes,
    validate_dataset,
    write_robomimic_hdf5,
)
from sb3_simplified_q.data.sources import load_demos


def assert_same_episodes(found: DemoDataset, expected: DemoDataset) -> None:
    assert found.num_episodes == expected.num_episodes and len(found) == len(expected)
    for a, b in zip(found.episodes, expected.episodes):
        for group in ("observations", "next_observations"):
            assert getattr(a, group).keys() == getattr(b, group).keys()
            for key in getattr(a, group):
                np.testing.assert_array_equal(getattr(a, group)[key], getattr(b, group)[key])
        for name in ("actions", "rewards", "dones"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.success == b.success and a.info == b.info


def test_pendulum_round_trip(tmp_path):
    env = RecordEpisodes(gym.make("Pendulum-v1"))
    env.action_space.seed(0)
    for seed in range(2):
        env.reset(seed=seed)
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done = terminated or truncated
    dataset = env.dataset
    assert dataset.num_episodes == 2 and len(dataset) == 400
    episode = dataset.episodes[0]
    assert episode.observations["obs"].shape == (200, 3) and episode.actions.shape == (200, 1)
    assert not episode.dones.any()  # time limit: truncated, never terminated
    np.testing.assert_array_equal(episode.next_observations["obs"][:-1], episode.observations["obs"][1:])
    path = tmp_path / "sub" / "pendulum.hdf5"
    write_robomimic_hdf5(path, dataset, filter_keys={"train": ["demo_0"], "valid": ["demo_1"]})
    assert list(path.parent.iterdir()) == [path]  # no temporary file left
    loaded = load_robomimic_hdf5(str(path))
    assert_same_episodes(loaded, dataset)
    assert loaded.env_args == {"env_name": "Pendulum-v1", "type": 2, "env_kwargs": {}}
    with h5py.File(path, "r") as f:  # robomimic's attributes
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "Pendulum-v1"
        assert f["data"].attrs["total"] == 400
        assert f["data/demo_1"].attrs["num_samples"] == 200
    valid = load_robomimic_hdf5(path, filter_key="valid")
    assert_same_episodes(valid, DemoDataset(episodes=dataset.episodes[1:]))
    both = load_robomimic_hdf5([path, path], filter_key="train")
    assert both.num_episodes == 2 and len(both) == 400
    validated = validate_dataset(loaded, env.observation_space, env.action_space)
    assert validated.episodes[0].observations["obs"].dtype == np.float32


def test_dict_round_trip_with_states_and_model_files(tmp_path):
    env = SimpleMultiObsEnv(random_start=False, discrete_actions=False)
    env.action_space.seed(0)
    dataset, stats = record_episodes(env, lambda obs: env.action_space.sample(), 2, only_success=False)
    assert stats["attempts"] == stats["kept"] == 2 and stats["success_rate"] == 0.0 and stats["p_stop_rate"] == 0.0
    assert stats["mean_length"] == len(dataset) / 2
    dataset.episodes[0].states = np.arange(len(dataset.episodes[0]) * 2, dtype=np.float64).reshape(-1, 2)
    dataset.episodes[0].info = {"p_stop": False, "score": 1.5}
    dataset.model_files = ["<mujoco>a</mujoco>", "<mujoco>b</mujoco>"]
    path = tmp_path / "multi.hdf5"
    write_robomimic_hdf5(path, dataset)
    loaded = load_robomimic_hdf5(path)
    assert_same_episodes(loaded, dataset)
    assert loaded.episodes[0].observations["img"].dtype == np.uint8
    np.testing.assert_array_equal(loaded.episodes[0].states, dataset.episodes[0].states)
    assert loaded.episodes[1].states is None
    assert loaded.model_files == dataset.model_files
    buffer = DictDemoReplayBuffer(1000, env.observation_space, env.action_space, device="cpu")
    assert buffer.add_demos(loaded, source=str(path)) == len(dataset)


class CountingPolicy:
    """Succeeds on odd attempts: the env below reports success when the first action is positive."""

    def __init__(self):
        self.attempt, self.resets = 0, 0

    def reset(self):
        self.resets += 1
        self.attempt += 1

    def __call__(self, obs):
        return np.array([1.0 if self.attempt % 2 else -1.0], dtype=np.float32)


class SignEnv(gym.Env):
    observation_space = spaces.Box(-1, 1, (1,), np.float32)
    action_space = spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, (1,)).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        done = self.t == 3
        info = {"is_success": bool(action[0] > 0), "p_stop": bool(action[0] < 0)} if done else {}
        return np.zeros(1, np.float32), 1.0, done, False, info


def test_record_episodes_keeps_successes_and_seeds():
    policy = CountingPolicy()
    dataset, stats = record_episodes(SignEnv(), policy, n_episodes=3, seed=10)
    assert stats == {"attempts": 5, "kept": 3, "success_rate": 3 / 5, "mean_length": 3.0, "p_stop_rate": 2 / 5}
    assert policy.resets == 5 and all(episode.success for episode in dataset.episodes)
    assert all(episode.dones.tolist() == [False, False, True] for episode in dataset.episodes)
    # attempt k is reset with seed + k: the kept attempts are 0, 2, 4
    env = SignEnv()
    expected = [env.reset(seed=10 + k)[0] for k in (0, 2, 4)]
    np.testing.assert_array_equal([episode.observations["obs"][0] for episode in dataset.episodes], expected)
    with pytest.warns(UserWarning, match="kept 0 of 2"):
        _, stats = record_episodes(SignEnv(), lambda obs: np.array([-1.0], np.float32), n_episodes=2, max_attempts=3)
    assert stats["attempts"] == 3 and stats["kept"] == 0


OBS_SPACE = spaces.Dict({"img": spaces.Box(0, 255, (3, 8, 8), np.uint8), "vec": spaces.Box(-1, 1, (4,), np.float32)})
ACTION_SPACE = spaces.Box(-1, 1, (2,), np.float32)


def make_dataset(n_episodes: int = 2, length: int = 5) -> DemoDataset:
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(n_episodes):
        frames = {
            "img": rng.integers(0, 256, (length + 1, 3, 8, 8), dtype=np.uint8),
            "vec": rng.uniform(-1, 1, (length + 1, 4)).astype(np.float32),
        }
        episodes.append(
            Episode(
                observations={key: value[:-1].copy() for key, value in frames.items()},
                next_observations={key: value[1:].copy() for key, value in frames.items()},
                actions=rng.uniform(-1, 1, (length, 2)).astype(np.float32),
                rewards=rng.normal(size=length).astype(np.float32),
                dones=np.eye(length, dtype=bool)[-1],
                success=True,
            )
        )
    return DemoDataset(episodes=episodes, env_args={"env_name": "Test-v0", "type": 2, "env_kwargs": {}})


def test_valid_dataset_and_channel_last_images():
    dataset = make_dataset()
    for episode in dataset.episodes:
        for group in (episode.observations, episode.next_observations):
            group["img"] = group["img"].transpose(0, 2, 3, 1)  # as the env renders them, before VecTransposeImage
    validated = validate_dataset(dataset, OBS_SPACE, ACTION_SPACE)
    assert validated.episodes[0].observations["img"].shape == (5, 3, 8, 8)
    np.testing.assert_array_equal(
        validated.episodes[0].observations["img"], dataset.episodes[0].observations["img"].transpose(0, 3, 1, 2)
    )
    renamed = make_dataset()
    for episode in renamed.episodes:
        for group in (episode.observations, episode.next_observations):
            group["agentview_image"] = group.pop("img")
            group["object"] = group["vec"][:, :1]
    validated = validate_dataset(renamed, OBS_SPACE, ACTION_SPACE, key_map={"agentview_image": "img", "object": None})
    assert set(validated.episodes[0].observations) == {"img", "vec"}


def corrupt(mutate):
    def apply():
        dataset = make_dataset()
        mutate(dataset.episodes[1])
        return dataset

    return apply


def set_obs(key, value):
    def mutate(episode):
        episode.observations[key] = value

    return mutate


def nan_in(name, value=np.nan):
    def mutate(episode):
        getattr(episode, name).flat[3] = value

    return mutate


def nan_in_obs(episode):
    episode.observations["vec"][2, 1] = np.inf


def extra_key(episode):
    episode.observations["depth"] = episode.observations["vec"]


def missing_key(episode):
    del episode.observations["vec"]


def outside(episode):
    episode.actions[2, 1] = 1.5


def wrong_next_obs(episode):
    episode.next_observations["vec"][1] += 0.5


def empty_episode(episode):
    episode.observations = {key: value[:0] for key, value in episode.observations.items()}
    episode.next_observations = {key: value[:0] for key, value in episode.next_observations.items()}
    episode.actions, episode.rewards, episode.dones = episode.actions[:0], episode.rewards[:0], episode.dones[:0]


BAD_DATASETS = {
    "unknown key": (
        corrupt(extra_key),
        r"observation key 'depth' is not in the env's observation space \(available: \['img', 'vec'\]\)",
    ),
    "missing key": (corrupt(missing_key), r"observation keys \['vec'\] are missing \(dataset keys: \['img'\]\)"),
    "shape": (
        corrupt(set_obs("vec", np.zeros((5, 3), np.float32))),
        r"obs/vec: shape mismatch, expected \(4,\).*found \(3,\)",
    ),
    "action dim": (
        corrupt(lambda e: setattr(e, "actions", np.zeros((5, 3), np.float32))),
        r"action dimension mismatch, expected 2",
    ),
    "action range": (
        corrupt(outside),
        r"actions outside the action space of the env, actions\[2\]\[1\] = 1.5 not in \[-1.0, 1.0\].*Nothing is clipped.*"
        r"action_range=",
    ),
    "nan actions": (corrupt(nan_in("actions")), r"actions: NaN or inf"),
    "inf rewards": (corrupt(nan_in("rewards", np.inf)), r"rewards: NaN or inf"),
    "nan obs": (corrupt(nan_in_obs), r"obs/vec: NaN or inf"),
    "image shape": (
        corrupt(set_obs("img", np.zeros((5, 3, 8, 6), np.uint8))),
        r"obs/img: shape mismatch, expected \(3, 8, 8\).*found \(3, 8, 6\)",
    ),
    "next obs": (corrupt(wrong_next_obs), r"next_obs/vec\[t\] differs from obs/vec\[t \+ 1\]"),
    "empty episode": (corrupt(empty_episode), r"episode 1: empty episode"),
    "empty dataset": (lambda: DemoDataset(episodes=[]), r"empty dataset"),
}


def _box(value: np.ndarray, low: float = -np.inf, high: float = np.inf) -> spaces.Box:
    if value.dtype == np.uint8:
        return spaces.Box(0, 255, value.shape[1:], np.uint8)
    return spaces.Box(low, high, value.shape[1:], value.dtype)


def write_raw_minari(dataset: DemoDataset, dataset_id: str, action_bounds: tuple[float, float] = (-np.inf, np.inf)) -> str:
    """Write a dataset, bad or not, with minari's own writer (spaces taken from the data) and return its source."""
    from minari.data_collector import EpisodeBuffer

    buffers = []
    for k, episode in enumerate(dataset.episodes):
        frames = {}
        for key, value in episode.observations.items():
            following = episode.next_observations.get(key)
            if following is not None and len(following) and following.shape[1:] == value.shape[1:]:
                last = following[-1:]
            else:
                last = value[-1:] if len(value) else np.zeros((1, *value.shape[1:]), value.dtype)
            frames[key] = np.concatenate([value, last])
        length = len(episode.rewards)
        buffers.append(
            EpisodeBuffer(
                id=k,
                observations=frames,
                actions=episode.actions,
                rewards=episode.rewards,
                terminations=episode.dones,
                truncations=np.zeros(length, dtype=bool),
                infos={"is_success": np.eye(length + 1, dtype=bool)[-1] & episode.success},
            )
        )
    first = dataset.episodes[0] if dataset.episodes else make_dataset().episodes[0]
    observation_space = spaces.Dict({key: _box(value) for key, value in first.observations.items()})
    action_space = spaces.Box(*action_bounds, first.actions.shape[1:], np.float32)
    minari.create_dataset_from_buffers(
        dataset_id,
        buffers,
        observation_space=observation_space,
        action_space=action_space,
        algorithm_name="test",
        author="test",
        author_email="test",
        code_permalink="test",
        description="test",
        data_format="hdf5",
    )
    return f"minari:{dataset_id}"


def write_source(fmt: str, dataset: DemoDataset, tmp_path) -> str:
    if fmt == "hdf5":
        path = tmp_path / "bad.hdf5"
        write_robomimic_hdf5(path, dataset)
        return str(path)
    return write_raw_minari(DemoDataset(episodes=dataset.episodes[1:]), "test/bad-v0")  # a dataset of the bad episode


#: Not representable in Minari: one observation sequence (T + 1 frames), so next observations cannot disagree with
#: it; minari's writer cannot store an episode of zero steps (test_minari_source_errors covers a dataset of none)
CASES = [("hdf5", case) for case in sorted(BAD_DATASETS)] + [
    ("minari", case) for case in sorted(BAD_DATASETS) if case not in ("next obs", "empty episode", "empty dataset")
]


@pytest.mark.parametrize("fmt, case", CASES)
def test_bad_datasets_are_rejected_before_loading(fmt, case, tmp_path, minari_store):
    make, message = BAD_DATASETS[case]
    source = write_source(fmt, make(), tmp_path)
    buffer = DictDemoReplayBuffer(100, OBS_SPACE, ACTION_SPACE, device="cpu")
    with pytest.raises(DemoDataError, match=message) as error:
        buffer.add_demos(load_demos(source), source=source)
    assert source in str(error.value)
    assert buffer.demo_size() == 0  # nothing half-loaded
    with pytest.raises(DemoDataError, match=message):  # the same check when load_demos knows the spaces
        load_demos(source, observation_space=OBS_SPACE, action_space=ACTION_SPACE)


def test_minari_source_errors(tmp_path, minari_store):
    with pytest.raises(DemoDataError, match=r"minari:test/none-v0: no dataset 'test/none-v0' in Minari's local store"):
        load_demos("minari:test/none-v0")
    (tmp_path / "folder").mkdir()
    with pytest.raises(DemoDataError, match=r"not a Minari dataset folder \(expected data/metadata.json"):
        load_demos(str(tmp_path / "folder"))
    write_raw_minari(DemoDataset(episodes=[]), "test/empty-v0")
    with pytest.raises(DemoDataError, match=r"minari:test/empty-v0: the Minari dataset has no episodes"):
        load_demos("minari:test/empty-v0")


def test_actions_in_other_units_are_rescaled_on_request(minari_store):
    dataset = make_dataset()
    for episode in dataset.episodes:
        episode.actions = episode.actions * 2.0  # in [-2, 2]
    source = write_raw_minari(dataset, "test/wide-v0", action_bounds=(-2.0, 2.0))
    with pytest.raises(
        DemoDataError,
        match=r"the dataset declares its actions in \[\[-2. -2.\], \[2. 2.\]\].*"
        r"action_range=\(low, high\)",
    ):
        load_demos(source, observation_space=OBS_SPACE, action_space=ACTION_SPACE)
    rescaled = load_demos(source, observation_space=OBS_SPACE, action_space=ACTION_SPACE, action_range=(-2.0, 2.0))
    for found, expected in zip(rescaled.episodes, make_dataset().episodes):
        np.testing.assert_allclose(found.actions, expected.actions, atol=1e-6)
    # from a folder as well as from the store, and the success flags come from the dataset's infos
    folder = load_demos(str(minari_store / "test" / "wide-v0"), action_range=(-2.0, 2.0))
    assert [episode.success for episode in folder.episodes] == [True, True]


def test_bad_files(tmp_path):
    good = tmp_path / "good.hdf5"
    write_robomimic_hdf5(good, make_dataset(), filter_keys={"train": ["demo_0"]})
    missing = tmp_path / "missing.hdf5"
    with pytest.raises(DemoDataError, match=f"{missing}: file not found"):
        load_robomimic_hdf5(missing)
    text = tmp_path / "notes.hdf5"
    text.write_text("not an hdf5 file")
    with pytest.raises(DemoDataError, match=f"{text}: not an HDF5 file"):
        load_robomimic_hdf5([good, text])
    truncated = tmp_path / "truncated.hdf5"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(DemoDataError, match=f"{truncated}: cannot read the HDF5 file"):
        load_robomimic_hdf5(truncated)
    no_data = tmp_path / "no_data.hdf5"
    with h5py.File(no_data, "w") as f:
        f.create_group("demos")
    with pytest.raises(DemoDataError, match=f"{no_data}: no 'data' group"):
        load_robomimic_hdf5(no_data)
    with pytest.raises(DemoDataError, match=rf"{good}: unknown filter key 'valid'; available filter keys: \['train'\]"):
        load_robomimic_hdf5(good, filter_key="valid")
    with pytest.raises(DemoDataError, match="no demonstration file"):
        load_robomimic_hdf5([])
    with pytest.raises(DemoDataError, match="names demos that are not written"):
        write_robomimic_hdf5(tmp_path / "split.hdf5", make_dataset(), filter_keys={"train": ["demo_7"]})
    assert not (tmp_path / "split.hdf5").exists()


def test_write_is_atomic(tmp_path):
    path = tmp_path / "demos.hdf5"
    write_robomimic_hdf5(path, make_dataset(n_episodes=1))
    broken = make_dataset()
    broken.episodes[1].observations["img"] = np.array([object()] * 5)  # fails while writing
    with pytest.raises(TypeError):
        write_robomimic_hdf5(path, broken)
    assert load_robomimic_hdf5(path).num_episodes == 1  # the previous file is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.hdf5"]
