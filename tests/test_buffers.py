import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.envs import SimpleMultiObsEnv
from stable_baselines3.common.utils import set_random_seed

from sb3_simplified_q.common.augment import random_shift
from sb3_simplified_q.data.buffers import DemoReplayBuffer, DictDemoReplayBuffer, EpisodeStore, discounted_returns_to_go
from sb3_simplified_q.data.datasets import DemoDataError, DemoDataset, Episode

IMG_SHAPE = (3, 8, 8)
ACTION_SPACE = spaces.Box(-2.0, 2.0, (2,), np.float32)


def make_space(dict_obs: bool) -> spaces.Space:
    vec = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    if not dict_obs:
        return vec
    return spaces.Dict({"img": spaces.Box(0, 255, IMG_SHAPE, np.uint8), "vec": vec})


def make_obs(ids: np.ndarray, dict_obs: bool, source: float = 0.0):
    """Observations whose ``vec[0]`` is a unique id, ``vec[1]`` the source (0 online, 1 demo) and image = id % 256."""
    ids = np.asarray(ids, dtype=np.float32)
    vec = np.stack([ids, np.full_like(ids, source)], axis=-1)
    if not dict_obs:
        return vec
    img = (ids.astype(np.int64) % 256).astype(np.uint8)[..., None, None, None] * np.ones(IMG_SHAPE, np.uint8)
    return {"img": img, "vec": vec}


def obs_ids(obs) -> np.ndarray:
    vec = obs["vec"] if isinstance(obs, dict) else obs
    return vec[:, 0].cpu().numpy().astype(np.int64)


class Recorder:
    """Feeds random episodes (terminations, timeouts, resets without done) to a buffer and remembers every transition."""

    def __init__(self, buffer, n_envs: int, dict_obs: bool, rng: np.random.Generator, success_prob: float = 0.0):
        self.buffer, self.n_envs, self.dict_obs, self.rng, self.success_prob = buffer, n_envs, dict_obs, rng, success_prob
        # without handle_timeout_termination a timeout is a termination, as in SB3
        self.timeouts_terminate = not buffer.handle_timeout_termination
        self.next_id = 1
        self.current = self._new_ids(n_envs)
        self.transitions = {}  # obs id -> (reward, terminated, episode_end, next id, env)
        self.newest = {}  # env -> id of its newest transition
        self.episodes = [[] for _ in range(n_envs)]
        self.successful = []  # ids of the transitions of successful episodes

    def _new_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self.next_id, self.next_id + n)
        self.next_id += n
        return ids

    def step(self) -> None:
        rewards = self.rng.normal(size=self.n_envs).astype(np.float32)
        terminated = self.rng.random(self.n_envs) < 0.08
        timeout = ~terminated & (self.rng.random(self.n_envs) < 0.08)
        dones = terminated | timeout
        next_ids = self._new_ids(self.n_envs)
        infos = []
        for env in range(self.n_envs):
            info = {"TimeLimit.truncated": bool(timeout[env])}
            if dones[env] and self.rng.random() < self.success_prob:
                info["is_success"] = True
            infos.append(info)
        actions = self.rng.uniform(-1, 1, size=(self.n_envs, 2)).astype(np.float32)
        self.buffer.add(
            make_obs(self.current, self.dict_obs), make_obs(next_ids, self.dict_obs), actions, rewards, dones, infos
        )
        for env in range(self.n_envs):
            obs_id = int(self.current[env])
            terminal = bool(terminated[env] or (self.timeouts_terminate and timeout[env]))
            self.transitions[obs_id] = (float(rewards[env]), terminal, bool(dones[env]), int(next_ids[env]), env)
            self.newest[env] = obs_id
            self.episodes[env].append(obs_id)
            if dones[env]:
                if infos[env].get("is_success"):
                    self.successful.extend(self.episodes[env])
                self.episodes[env] = []
        # after an episode end the env restarts from a new observation (the final one is never an obs)
        self.current = np.where(dones, self._new_ids(self.n_envs), next_ids)
        # sometimes an env restarts without done (e.g. a new learn() call): the buffer must cut the episode there
        restart = ~dones & (self.rng.random(self.n_envs) < 0.02)
        for env in np.flatnonzero(restart):
            previous = self.newest[env]
            reward, term, _, next_id, _ = self.transitions[previous]
            self.transitions[previous] = (reward, term, True, next_id, env)
            self.episodes[env] = []
            self.current[env] = self._new_ids(1)[0]


def brute_force(transitions: dict, newest: set, obs_id: int, n_steps: int, gamma: float):
    """Reference n-step return by a loop: (return, done, discount, next id)."""
    ret, k, current = 0.0, 0, obs_id
    while True:
        reward, terminated, end, next_id, _ = transitions[current]
        ret += gamma**k * reward
        k += 1
        if terminated or end or k == n_steps or current in newest:
            return ret, float(terminated), gamma**k, next_id
        current = next_id


def check_batch(batch, transitions: dict, newest: set, n_steps: int, gamma: float, dict_obs: bool) -> None:
    ids, next_ids = obs_ids(batch.observations), obs_ids(batch.next_observations)
    for i, obs_id in enumerate(ids):
        ret, done, discount, next_id = brute_force(transitions, newest, int(obs_id), n_steps, gamma)
        assert batch.rewards[i, 0].item() == pytest.approx(ret, abs=1e-4)
        assert batch.dones[i, 0].item() == done
        assert batch.discounts[i, 0].item() == pytest.approx(discount, rel=1e-5)
        assert next_ids[i] == next_id
    if dict_obs:
        for obs, expected in ((batch.observations, ids), (batch.next_observations, next_ids)):
            assert obs["img"].dtype.is_floating_point is False
            np.testing.assert_array_equal(obs["img"][:, 0, 0, 0].numpy(), expected % 256)


def make_buffer(dict_obs: bool, buffer_size: int, n_envs: int = 1, **kwargs):
    cls = DictDemoReplayBuffer if dict_obs else DemoReplayBuffer
    return cls(buffer_size, make_space(dict_obs), ACTION_SPACE, device="cpu", n_envs=n_envs, **kwargs)


@pytest.mark.parametrize("dict_obs", [False, True])
@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("n_steps, gamma", [(1, 0.99), (3, 0.9), (5, 0.5)])
def test_online_n_step_matches_brute_force(dict_obs, n_envs, n_steps, gamma):
    rng = np.random.default_rng(n_steps * 10 + n_envs)
    np.random.seed(0)
    # 600 steps per env in 200 slots per env: the ring wraps three times
    buffer = make_buffer(dict_obs, 200 * n_envs, n_envs=n_envs, n_steps=n_steps, gamma=gamma, demo_ratio=0.0)
    recorder = Recorder(buffer, n_envs, dict_obs, rng)
    for step in range(600):
        recorder.step()
        if step in (5, 150, 599):  # sample before the first episode ends, then across the wraps
            batch = buffer.sample(256)
            check_batch(batch, recorder.transitions, set(recorder.newest.values()), n_steps, gamma, dict_obs)
            # only transitions still in the ring (the newest 200 steps of each env) are sampled
            oldest = recorder.next_id - 2 * n_envs * 200 * 1.2
            assert obs_ids(batch.observations).min() > oldest


def make_demo_dataset(rng: np.random.Generator, n_episodes: int, dict_obs: bool, first_id: int = 10**6) -> tuple:
    episodes, transitions, next_id = [], {}, first_id
    for _ in range(n_episodes):
        length = int(rng.integers(1, 12))
        ids = np.arange(next_id, next_id + length + 1)
        next_id += length + 1
        dones = np.zeros(length, dtype=bool)
        dones[-1] = rng.random() < 0.5  # else truncated
        dones[: length - 1] |= rng.random(length - 1) < 0.1  # robomimic may mark dones inside an episode
        rewards = rng.normal(size=length).astype(np.float32)
        obs, next_obs = make_obs(ids[:-1], dict_obs, 1.0), make_obs(ids[1:], dict_obs, 1.0)
        to_dict = (lambda o: o) if dict_obs else (lambda o: {"obs": o})
        episodes.append(
            Episode(
                observations=to_dict(obs),
                next_observations=to_dict(next_obs),
                actions=rng.uniform(-2, 2, size=(length, 2)).astype(np.float32),
                rewards=rewards,
                dones=dones,
                success=True,
            )
        )
        for t in range(length):
            transitions[int(ids[t])] = (float(rewards[t]), bool(dones[t]), t == length - 1, int(ids[t + 1]), 0)
    return DemoDataset(episodes=episodes), transitions


@pytest.mark.parametrize("dict_obs", [False, True])
@pytest.mark.parametrize("n_steps, gamma", [(2, 0.99), (4, 0.8)])
def test_demo_n_step_and_action_scaling(dict_obs, n_steps, gamma):
    rng = np.random.default_rng(1)
    dataset, transitions = make_demo_dataset(rng, 30, dict_obs)
    buffer = make_buffer(dict_obs, 100, n_steps=n_steps, gamma=gamma, demo_buffer_size=1000)
    assert buffer.add_demos(dataset) == len(dataset) == buffer.demo_size()
    batch = buffer.sample(256, offline=True)
    check_batch(batch, transitions, set(), n_steps, gamma, dict_obs)
    assert np.all(obs_ids(batch.observations) >= 10**6)
    # actions are scaled from [-2, 2] to [-1, 1]
    by_id = {}
    for episode in dataset.episodes:
        vec = episode.observations["vec" if dict_obs else "obs"]
        by_id.update({int(i): a / 2.0 for i, a in zip(vec[:, 0], episode.actions)})
    for obs_id, action in zip(obs_ids(batch.observations), batch.actions.numpy()):
        np.testing.assert_allclose(action, by_id[obs_id], atol=1e-6)


def test_timeouts_terminate_without_handle_timeout_termination():
    rng = np.random.default_rng(12)
    buffer = make_buffer(True, 300, n_steps=3, gamma=0.9, handle_timeout_termination=False)
    recorder = Recorder(buffer, 1, True, rng)
    for _ in range(200):
        recorder.step()
    batch = buffer.sample(256)
    check_batch(batch, recorder.transitions, set(recorder.newest.values()), 3, 0.9, True)
    assert batch.dones.sum() > 0


def test_demo_store_wraps_when_full():
    rng = np.random.default_rng(2)
    dataset, transitions = make_demo_dataset(rng, 40, dict_obs=True)
    buffer = make_buffer(True, 100, demo_buffer_size=60, n_steps=3, gamma=0.9)
    buffer.add_demos(dataset)
    assert buffer.demo_size() < 60 < len(dataset)
    batch = buffer.sample(512, offline=True)
    check_batch(batch, transitions, set(), 3, 0.9, True)
    # the oldest demos are gone, the newest are kept
    assert obs_ids(batch.observations).max() == max(transitions)


@pytest.mark.parametrize("demo_ratio", [0.0, 0.3, 0.5, 1.0])
def test_symmetric_sampling_ratio(demo_ratio):
    rng = np.random.default_rng(3)
    np.random.seed(3)
    buffer = make_buffer(True, 500, demo_ratio=demo_ratio)
    with pytest.raises(ValueError, match="empty"):
        buffer.sample(4)
    buffer.add_demos(make_demo_dataset(rng, 20, True)[0])
    # only demos so far: everything comes from them, whatever the ratio
    assert np.all(buffer.sample(64).observations["vec"][:, 1].numpy() == 1.0)
    recorder = Recorder(buffer, 1, True, rng)
    for _ in range(300):
        recorder.step()
    batch_size, n_batches = 256, 50
    counts = np.array([buffer.sample(batch_size).observations["vec"][:, 1].sum().item() for _ in range(n_batches)])
    expected = batch_size * demo_ratio
    # every batch has floor or ceil of the expected count, and the mean is within binomial bounds
    assert np.all((counts >= np.floor(expected)) & (counts <= np.ceil(expected)))
    sigma = np.sqrt(batch_size * n_batches * demo_ratio * (1 - demo_ratio))
    assert abs(counts.sum() - expected * n_batches) <= 4 * sigma + 1e-9
    # offline batches come from the demo store only
    assert np.all(buffer.sample(128, offline=True).observations["vec"][:, 1].numpy() == 1.0)


def test_proportional_sampling_is_uniform_over_both_stores():
    rng = np.random.default_rng(13)
    np.random.seed(13)
    buffer = make_buffer(True, 500, demo_ratio="proportional", self_imitation=False)
    buffer.add_demos(make_demo_dataset(rng, 20, True)[0])
    recorder = Recorder(buffer, 1, True, rng)
    for _ in range(300):
        recorder.step()
    n_demo, n_online = buffer.demo_size(), buffer.online_size()
    assert n_demo > 0 and n_online > 0
    fraction = n_demo / (n_demo + n_online)
    batch_size, n_batches = 256, 50
    counts = np.array([buffer.sample(batch_size).observations["vec"][:, 1].sum().item() for _ in range(n_batches)])
    # the demo share follows the stores' sizes (here far from the symmetric 0.5)
    assert abs(fraction - 0.5) > 0.2
    assert np.all((counts >= np.floor(batch_size * fraction)) & (counts <= np.ceil(batch_size * fraction)))
    with pytest.raises(ValueError, match="proportional"):
        make_buffer(True, 500, demo_ratio="uniform")


def test_only_online_when_demo_store_empty():
    rng = np.random.default_rng(4)
    buffer = make_buffer(True, 500, demo_ratio=0.5)
    recorder = Recorder(buffer, 1, True, rng)
    for _ in range(50):
        recorder.step()
    assert np.all(buffer.sample(64).observations["vec"][:, 1].numpy() == 0.0)
    with pytest.raises(ValueError, match="demo store is empty"):
        buffer.sample(4, offline=True)


@pytest.mark.parametrize("self_imitation", [True, False])
def test_self_imitation_only_on_success(self_imitation):
    rng = np.random.default_rng(5)
    buffer = make_buffer(True, 2000, n_envs=2, self_imitation=self_imitation, n_steps=3, gamma=0.9)
    recorder = Recorder(buffer, 2, True, rng, success_prob=0.3)
    for _ in range(400):
        recorder.step()
    successful = set(recorder.successful)
    assert 0 < len(successful) < len(recorder.transitions)
    if not self_imitation:
        assert buffer.demo_size() == buffer.n_self_imitated == 0
        return
    assert buffer.demo_size() == len(successful)
    batch = buffer.sample(512, offline=True)
    sampled = set(obs_ids(batch.observations).tolist())
    assert sampled <= successful
    check_batch(batch, recorder.transitions, set(), 3, 0.9, True)


def test_self_imitation_skips_episodes_already_overwritten():
    buffer = make_buffer(False, 10, n_steps=2, gamma=0.9)
    next_id = 1
    for length in (15, 5):  # the first episode no longer fits in the 10 online slots
        for t in range(length):
            done = np.array([t == length - 1])
            infos = [{"is_success": bool(done[0])}]
            buffer.add(make_obs([next_id], False), make_obs([next_id + 1], False), np.zeros((1, 2)), np.ones(1), done, infos)
            next_id += 1
        next_id += 1
    assert buffer.n_self_imitated == 1 and buffer.demo_size() == 5


def test_pickle_round_trip_keeps_both_stores(tmp_path):
    rng = np.random.default_rng(6)
    buffer = make_buffer(True, 300, n_envs=2, n_steps=3, gamma=0.9)
    dataset, demo_transitions = make_demo_dataset(rng, 10, True)
    buffer.add_demos(dataset)
    recorder = Recorder(buffer, 2, True, rng, success_prob=0.5)
    for _ in range(100):
        recorder.step()
    assert buffer.n_self_imitated > 0
    loaded = pickle.loads(pickle.dumps(buffer))
    assert (loaded.demo_size(), loaded.online_size(), loaded.n_self_imitated) == (
        buffer.demo_size(),
        buffer.online_size(),
        buffer.n_self_imitated,
    )
    for offline in (False, True):
        set_random_seed(7)
        expected = buffer.sample(64, offline=offline)
        set_random_seed(7)
        found = loaded.sample(64, offline=offline)
        for name in ("actions", "rewards", "dones", "discounts"):
            np.testing.assert_array_equal(getattr(found, name).numpy(), getattr(expected, name).numpy())
        np.testing.assert_array_equal(found.next_observations["img"].numpy(), expected.next_observations["img"].numpy())
    # the running episodes continue after loading
    recorder.buffer = loaded
    for _ in range(100):
        recorder.step()
    transitions = {**recorder.transitions, **demo_transitions}
    check_batch(loaded.sample(256), transitions, set(recorder.newest.values()), 3, 0.9, True)


def test_memory_per_transition():
    obs_space = spaces.Dict({"img": spaces.Box(0, 255, (64, 64, 3), np.uint8)})
    buffer = DictDemoReplayBuffer(2000, obs_space, ACTION_SPACE, device="cpu")
    img = np.zeros((1, 64, 64, 3), np.uint8)
    for t in range(3000):  # episodes of 50 steps
        buffer.add(
            {"img": img + t % 7}, {"img": img + (t + 1) % 7}, np.zeros((1, 2)), np.zeros(1), np.array([t % 50 == 49]), [{}]
        )
    obs_bytes = 64 * 64 * 3
    assert buffer.online_size() > 1900
    assert buffer.nbytes / buffer.online_size() <= 1.1 * obs_bytes


@pytest.mark.parametrize("channels_first", [True, False])
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_random_shift(channels_first, dtype):
    np.random.seed(8)
    size = 16
    rows, cols = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    image = np.stack([rows, cols, np.zeros_like(rows)]).astype(dtype)
    batch = np.repeat(image[None], 500, axis=0)
    if not channels_first:
        batch = batch.transpose(0, 2, 3, 1).copy()
    shifted = random_shift(batch, pad=4, channels_first=channels_first)
    assert shifted.shape == batch.shape and shifted.dtype == batch.dtype
    if not channels_first:
        shifted = shifted.transpose(0, 3, 1, 2)
    for b in range(len(shifted)):
        sy, sx = shifted[b, 0, size // 2, 0] - size // 2, shifted[b, 1, 0, size // 2] - size // 2
        assert -4 <= sy <= 4 and -4 <= sx <= 4
        # one shift for the whole image, with the edges replicated
        np.testing.assert_array_equal(shifted[b, 0], np.clip(rows + sy, 0, size - 1))
        np.testing.assert_array_equal(shifted[b, 1], np.clip(cols + sx, 0, size - 1))
    shifts = shifted[:, 0, size // 2, 0].astype(int) - size // 2
    assert set(shifts.tolist()) == set(range(-4, 5))


def test_augmentation_at_sample_time():
    rng = np.random.default_rng(9)
    np.random.seed(9)
    space = spaces.Dict({"img": spaces.Box(0, 255, (3, 16, 16), np.uint8), "vec": spaces.Box(-1, 1, (2,), np.float32)})
    ramp = np.broadcast_to(np.arange(16, dtype=np.uint8) * 10, (3, 16, 16))
    buffer = DictDemoReplayBuffer(100, space, ACTION_SPACE, device="cpu", augment_offline=True, augment_online=False)
    episode = Episode(
        observations={"img": np.repeat(ramp[None], 5, 0), "vec": rng.uniform(-1, 1, (5, 2)).astype(np.float32)},
        next_observations={"img": np.repeat(ramp[None], 5, 0), "vec": np.zeros((5, 2), np.float32)},
        actions=np.zeros((5, 2), np.float32),
        rewards=np.zeros(5, np.float32),
        dones=np.zeros(5, bool),
    )
    episode.next_observations["vec"][:-1] = episode.observations["vec"][1:]
    buffer.add_demos(DemoDataset(episodes=[episode]))
    offline = buffer.sample(256, offline=True).observations["img"].numpy()
    online = buffer.sample(256, offline=False).observations["img"].numpy()
    assert offline.dtype == np.uint8 and offline.shape == (256, 3, 16, 16)
    assert np.all(online == ramp)
    assert not np.all(offline == ramp)
    # every augmented image is the ramp shifted by at most 4 columns
    shifts = offline[:, 0, 0, 8].astype(int) // 10 - 8
    assert np.all(np.abs(shifts) <= 4) and len(set(shifts.tolist())) > 5


def test_add_demos_validates_everything_first():
    rng = np.random.default_rng(10)
    dataset, _ = make_demo_dataset(rng, 5, True)
    dataset.episodes[3].actions[0, 0] = 5.0  # outside [-2, 2]
    buffer = make_buffer(True, 100)
    with pytest.raises(DemoDataError, match="outside the action space"):
        buffer.add_demos(dataset, source="demos.hdf5")
    assert buffer.demo_size() == 0


def test_inside_sac():
    env = SimpleMultiObsEnv(random_start=False, discrete_actions=False)
    model = SAC(
        "MultiInputPolicy",
        env,
        replay_buffer_class=DictDemoReplayBuffer,
        replay_buffer_kwargs={"n_steps": 3, "demo_ratio": 0.5},
        learning_starts=5,  # shorter than an episode: transitions are sampled before their episode ends
        buffer_size=1000,
        batch_size=16,
        gradient_steps=1,
        train_freq=1,
        policy_kwargs={"net_arch": [16], "features_extractor_kwargs": {"cnn_output_dim": 8}},
        seed=0,
    )
    # a constant demo episode (next obs = obs) in the env's spaces
    obs = {key: np.repeat(space.sample()[None], 4, 0) for key, space in env.observation_space.spaces.items()}
    actions = np.zeros((4, *env.action_space.shape), np.float32)
    episode = Episode(obs, obs, actions, rewards=np.ones(4, np.float32), dones=np.zeros(4, bool))
    dataset = DemoDataset(episodes=[episode])
    model.replay_buffer.add_demos(dataset)
    model.learn(200)
    assert model.replay_buffer.online_size() == 200
    assert model.replay_buffer.demo_size() == 4
    assert model._n_updates == 200 - 5


@pytest.mark.parametrize("dict_obs", [False, True])
def test_smallest_buffer_holds_one_transition(dict_obs):
    """buffer_size=1 works as in SB3: the online store keeps the newest transition."""
    buffer = make_buffer(dict_obs, 1)
    for step in range(3):
        buffer.add(make_obs([step], dict_obs), make_obs([step + 1], dict_obs), np.zeros((1, 2)), np.ones(1), [False], [{}])
        assert buffer.online_size() == 1
        assert obs_ids(buffer.sample(4).observations).tolist() == [step] * 4


@pytest.mark.parametrize("dict_obs", [False, True])
def test_sb3_arrays_of_the_online_store(dict_obs):
    """``observations``, ``next_observations``, ``actions``, ``rewards``, ``dones`` and ``timeouts`` as SB3 lays them out."""
    buffer = make_buffer(dict_obs, 20, n_envs=2)
    for step in range(4):
        ids = np.array([10 * step, 10 * step + 1])
        dones = np.array([step == 1, False])
        infos = [{"TimeLimit.truncated": step == 1}, {}]
        buffer.add(make_obs(ids, dict_obs), make_obs(ids + 10, dict_obs), np.full((2, 2), step / 4), ids, dones, infos)
    observations, next_observations = buffer.observations, buffer.next_observations
    vec = observations["vec"] if dict_obs else observations
    next_vec = next_observations["vec"] if dict_obs else next_observations
    # env 0 ended (truncated) at step 1: its slot 2 holds the final frame, its next episode starts at slot 3
    assert vec[:4, 0, 0].tolist() == [0, 10, 20, 20]
    assert buffer.valid[:4, 0].tolist() == [True, True, False, True]
    assert vec[:4, 1, 0].tolist() == [1, 11, 21, 31] and next_vec[:4, 1, 0].tolist() == [11, 21, 31, 41]
    assert buffer.actions.shape[1:] == (2, 2) and buffer.actions[3, 1].tolist() == [0.75, 0.75]
    assert buffer.rewards[:4, 1].tolist() == [1, 11, 21, 31]
    assert buffer.dones[:4, 0].tolist() == [0, 1, 0, 0] and buffer.timeouts[:4, 0].tolist() == [0, 1, 0, 0]
    assert buffer.dones[:, 1].sum() == 0


def test_vec_normalize_with_box_observations():
    """A VecNormalize env normalizes sampled Box observations and rewards (SB3 passes it to ``sample``)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    env = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    env.obs_rms.mean, env.obs_rms.var = np.array([1.0, 2.0, 3.0]), np.array([4.0, 4.0, 4.0])
    buffer = DemoReplayBuffer(10, env.observation_space, env.action_space, device="cpu", n_steps=1)
    obs = np.array([[3.0, 2.0, 1.0]], np.float32)
    buffer.add(obs, obs, np.zeros((1, 1)), np.ones(1), [False], [{}])
    batch = buffer.sample(2, env=env)
    expected = (obs - env.obs_rms.mean) / np.sqrt(env.obs_rms.var + env.epsilon)
    assert np.allclose(batch.observations.numpy(), expected, atol=1e-5)
    assert np.allclose(batch.rewards.numpy(), env.normalize_reward(np.ones(1)), atol=1e-5)


class DictBoxEnv(gym.Env):
    """A Dict-observation env with an image and a vector key and Box actions (for VecNormalize)."""

    observation_space = spaces.Dict(
        {"img": spaces.Box(0, 255, IMG_SHAPE, np.uint8), "vec": spaces.Box(-np.inf, np.inf, (2,), np.float32)}
    )
    action_space = ACTION_SPACE

    def reset(self, *, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_vec_normalize_with_dict_observations():
    """``DictDemoReplayBuffer.sample`` passes its VecNormalize env on: the vector key is normalized, the image is not."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    env = VecNormalize(DummyVecEnv([DictBoxEnv]), norm_obs_keys=["vec"])
    env.obs_rms["vec"].mean, env.obs_rms["vec"].var = np.array([1.0, -1.0]), np.array([4.0, 9.0])
    env.ret_rms.var = np.array(4.0)  # rewards are divided by 2
    buffer = DictDemoReplayBuffer(10, env.observation_space, env.action_space, device="cpu", n_steps=1)
    obs = {"vec": np.array([[3.0, 2.0]], np.float32), "img": np.full((1, *IMG_SHAPE), 7, np.uint8)}
    buffer.add(obs, obs, np.zeros((1, 2)), np.ones(1), [False], [{}])
    batch = buffer.sample(2, env=env)
    expected = (obs["vec"] - env.obs_rms["vec"].mean) / np.sqrt(env.obs_rms["vec"].var + env.epsilon)
    for observations in (batch.observations, batch.next_observations):
        assert np.allclose(observations["vec"].numpy(), expected, atol=1e-5)
        assert (observations["img"].numpy() == 7).all()
    assert np.allclose(batch.rewards.numpy(), 0.5, atol=1e-4)


def test_sampling_an_empty_store_names_it():
    """Sampling with nothing to sample says which store is empty."""
    buffer = make_buffer(False, 10)
    with pytest.raises(ValueError, match=r"^Cannot sample: the demo store is empty$"):
        buffer.sample(4, offline=True)
    with pytest.raises(ValueError, match=r"^Cannot sample: the buffer is empty$"):
        buffer.sample(4)


def test_dict_buffer_defaults_and_errors():
    """The documented defaults of ``DictDemoReplayBuffer`` (the same as ``DemoReplayBuffer``'s) and its space check."""
    from stable_baselines3.common.utils import get_device

    space = make_space(True)
    buffer = DictDemoReplayBuffer(7, space, ACTION_SPACE)
    box = DemoReplayBuffer(7, make_space(False), ACTION_SPACE)
    for b in (buffer, box):
        assert (b.n_steps, b.gamma, b.demo_ratio) == (3, 0.99, 0.5)
        assert b.self_imitation is True and b.augment_offline is True and b.augment_online is False
        assert b.handle_timeout_termination is True and b.optimize_memory_usage is False
        assert b.buffer_size == 7 and b.demo_buffer_size == 7 and b.n_envs == 1
        assert b.device == get_device("auto")
    assert DictDemoReplayBuffer(8, space, ACTION_SPACE, n_envs=2).buffer_size == 4
    with pytest.raises(ValueError, match="DictDemoReplayBuffer needs a Dict observation space"):
        DictDemoReplayBuffer(7, make_space(False), ACTION_SPACE)
    with pytest.raises(ValueError, match=r"DemoReplayBuffer needs a Box observation space \(use DictDemoReplayBuffer\)"):
        DemoReplayBuffer(7, space, ACTION_SPACE)
    # the device argument reaches the buffer (a device that "auto" never picks)
    assert DictDemoReplayBuffer(7, space, ACTION_SPACE, device="meta").device.type == "meta"
    assert DemoReplayBuffer(7, make_space(False), ACTION_SPACE, device="meta").device.type == "meta"


@pytest.mark.parametrize("n_envs", [1, 2])
def test_add_keeps_each_action_component_and_float32_rewards(n_envs):
    """Every component of each env's action is stored (not broadcast from the first); rewards are stored as float32."""
    buffer = make_buffer(False, 10, n_envs=n_envs, n_steps=1)
    actions = np.array([[0.25, -0.75], [-0.5, 0.125]][:n_envs], dtype=np.float32)
    rewards = np.array([0.1, 0.2][:n_envs], dtype=np.float64)
    buffer.add(
        make_obs(np.arange(n_envs), False),
        make_obs(np.arange(n_envs) + 10, False),
        actions,
        rewards,
        np.zeros(n_envs, bool),
        [{}] * n_envs,
    )
    np.testing.assert_array_equal(buffer.actions[0], actions)
    assert buffer.rewards.dtype == np.float32
    np.testing.assert_array_equal(buffer.rewards[0], rewards.astype(np.float32))
    batch = buffer.sample(16)
    for i, obs_id in enumerate(obs_ids(batch.observations)):
        np.testing.assert_array_equal(batch.actions[i].numpy(), actions[obs_id])


def test_episode_end_without_infos_is_a_termination():
    """An episode end with no info (empty ``infos``, or no ``TimeLimit.truncated`` key) is a true termination."""
    for infos in ([], [{}]):
        buffer = make_buffer(False, 10, n_steps=3, gamma=0.9)
        buffer.add(make_obs([1], False), make_obs([2], False), np.zeros((1, 2)), np.ones(1), np.array([False]), infos)
        buffer.add(make_obs([2], False), make_obs([3], False), np.zeros((1, 2)), np.ones(1), np.array([True]), infos)
        assert buffer.dones[:2, 0].tolist() == [0, 1] and buffer.timeouts[:2, 0].tolist() == [0, 0]
        batch = buffer.sample(32)
        for i, obs_id in enumerate(obs_ids(batch.observations)):
            assert batch.dones[i, 0].item() == 1.0  # both transitions' returns end at the termination
            assert batch.rewards[i, 0].item() == pytest.approx(1.0 if obs_id == 2 else 1.9)


def store(capacity: int, n_lanes: int = 1, preallocate: bool = False) -> EpisodeStore:
    """An episode store of scalar frames ``x`` and 1-d actions."""
    return EpisodeStore(capacity, n_lanes, {"x": (1,)}, {"x": np.dtype(np.float32)}, action_dim=1, preallocate=preallocate)


def write(episode_store, ids, end: bool, lane: int = 0) -> None:
    """Append ``len(ids) - 1`` transitions whose frames are ``ids`` (reward 1, no termination) to a lane."""
    k = len(ids) - 1
    frames = {"x": np.asarray(ids, np.float32).reshape(-1, 1)}
    episode_store.write(lane, frames, np.zeros((k, 1)), np.ones(k), np.zeros(k, bool), end=end)


def sampled_frames(episode_store, n: int = 400) -> set:
    np.random.seed(0)
    slots, lanes = episode_store.sample_indices(n)
    return set(episode_store.frames["x"][slots, lanes, 0].tolist())


def test_truncate_in_the_last_slot_wraps_the_store():
    """Truncating an episode whose pending frame is in the last slot wraps the lane: every transition stays sampleable."""
    s = store(4)
    write(s, [1, 2, 3, 4], end=False)  # slots 0-2 hold transitions, slot 3 the pending frame
    assert not s.wrapped and s.pos[0] == 3
    s.truncate(0)
    assert s.wrapped and s.pos[0] == 0 and not s.running[0]
    assert sampled_frames(s) == {1, 2, 3}
    s = store(4)
    write(s, [1, 2, 3], end=False)  # pending frame in slot 2: the truncation ends it there, the lane has not wrapped
    s.truncate(0)
    assert not s.wrapped and s.pos[0] == 3 and sampled_frames(s) == {1, 2}


def test_truncate_keeps_the_store_wrapped():
    """A truncation early in a lane after it wrapped keeps sampling the older transitions above the write position."""
    s = store(6)
    write(s, [1, 2, 3, 4, 5, 6], end=True)  # 5 transitions in slots 0-4, the final frame in slot 5: wrapped
    assert s.wrapped and s.pos[0] == 0
    write(s, [10, 11], end=False)  # overwrites slots 0-1 (the pending frame in 1)
    s.truncate(0)
    assert s.wrapped and s.pos[0] == 2
    assert sampled_frames(s) == {10, 3, 4, 5}


def test_last_episode_at_the_capacity_boundary():
    """An episode of ``capacity - 1`` steps (``capacity`` frames) is returned whole; one step longer is not."""
    s = store(5)
    write(s, [1, 2, 3, 4, 5], end=True)
    frames, actions, rewards, terminals = s.last_episode(0)
    assert frames["x"][:, 0].tolist() == [1, 2, 3, 4, 5] and len(actions) == len(rewards) == len(terminals) == 4
    s = store(5)
    write(s, [1, 2, 3], end=False)
    write(s, [3, 4, 5, 6], end=True)  # 5 steps: its first frame was overwritten by its final one
    assert s.episode_length[0] == 5 and s.last_episode(0) is None
    s = store(5)
    write(s, [1, 2, 3, 4], end=False)
    write(s, [4, 5, 6, 7], end=True)  # 6 steps
    assert s.last_episode(0) is None


@pytest.mark.parametrize("length, imitated", [(5, True), (6, False)])
def test_self_imitation_at_the_demo_store_capacity(length, imitated):
    """A successful episode is imitated if its ``length + 1`` frames fit in the demo store, and skipped otherwise."""
    buffer = make_buffer(False, 50, n_steps=1, demo_buffer_size=6)
    for t in range(length):
        done = np.array([t == length - 1])
        buffer.add(
            make_obs([t], False), make_obs([t + 1], False), np.zeros((1, 2)), np.ones(1), done, [{"is_success": bool(done[0])}]
        )
    assert buffer.n_self_imitated == int(imitated) and buffer.demo_size() == (length if imitated else 0)


def demo_episode(length: int, dict_obs: bool = True, keys: tuple[str, str] = ("img", "vec")) -> Episode:
    obs = make_obs(np.arange(length), dict_obs, 1.0)
    next_obs = make_obs(np.arange(1, length + 1), dict_obs, 1.0)
    if dict_obs:
        obs, next_obs = ({keys[0]: o["img"], keys[1]: o["vec"]} for o in (obs, next_obs))
    else:
        obs, next_obs = {"obs": obs}, {"obs": next_obs}
    return Episode(obs, next_obs, np.zeros((length, 2), np.float32), np.ones(length, np.float32), np.zeros(length, bool))


def test_add_demos_renames_keys_and_names_its_source():
    """``add_demos`` applies ``key_map`` and names ``source`` (default ``<memory>``) in its errors."""
    buffer = make_buffer(True, 50, n_steps=1)
    renamed = DemoDataset([demo_episode(4, keys=("camera", "state"))])
    assert buffer.add_demos(renamed, key_map={"camera": "img", "state": "vec"}) == 4
    assert buffer.demo_size() == 4
    with pytest.raises(DemoDataError, match=r"^demos\.hdf5: .*camera"):
        buffer.add_demos(renamed, source="demos.hdf5")
    with pytest.raises(DemoDataError, match=r"^<memory>: .*camera"):
        buffer.add_demos(renamed)


@pytest.mark.parametrize("length, fits", [(5, True), (6, False)])
def test_add_demos_at_the_demo_store_capacity(length, fits):
    """An episode of ``length`` steps needs ``length + 1`` slots; one that does not fit is refused with the sizes."""
    buffer = make_buffer(True, 50, n_steps=1, demo_buffer_size=6)
    dataset = DemoDataset([demo_episode(length)])
    if fits:
        assert buffer.add_demos(dataset, source="d.hdf5") == length and buffer.demo_size() == length
    else:
        with pytest.raises(DemoDataError, match=r"^d\.hdf5: an episode of 6 steps does not fit in a demo store of 6$"):
            buffer.add_demos(dataset, source="d.hdf5")
        assert buffer.demo_size() == 0


def test_sample_indices_are_uniform_over_the_valid_slots():
    """Rejection sampling redraws every rejected slot and lane independently, over all slots: uniform over the valid ones."""
    s = store(100, n_lanes=2, preallocate=True)
    write(s, np.arange(51), end=True)  # lane 0: slots 0-49
    write(s, np.arange(11) + 100, end=True, lane=1)  # lane 1: slots 0-9
    np.random.seed(3)
    slots, lanes = s.sample_indices(24_000)
    assert s.valid[slots, lanes].all()
    counts = np.zeros((100, 2), np.int64)
    np.add.at(counts, (slots, lanes), 1)
    valid_counts = counts[s.valid[:100]]
    # 60 valid transitions, 400 draws each expected (binomial sd about 20)
    assert len(valid_counts) == 60 and valid_counts.min() > 300 and valid_counts.max() < 500


def test_store_and_setup_errors_name_the_problem():
    """The checks of the store and of the buffers' arguments say what is wrong."""
    with pytest.raises(ValueError, match="An episode store needs at least 2 slots per lane, got 1"):
        store(1)
    s = store(4)
    with pytest.raises(ValueError, match="4 transitions do not fit in a store of 4 slots per lane"):
        write(s, [1, 2, 3, 4, 5], end=True)
    write(s, [1, 2, 3, 4], end=True)  # 3 transitions, 4 frames: fits
    with pytest.raises(ValueError, match="Demo replay buffers need a Box action space, got Discrete"):
        DemoReplayBuffer(10, make_space(False), spaces.Discrete(3))
    for ratio in (1.5, -0.1):
        with pytest.raises(ValueError, match=rf"demo_ratio must be in \[0, 1\], got {ratio}"):
            make_buffer(False, 10, demo_ratio=ratio)
    with pytest.raises(ValueError, match="n_steps must be at least 1, got 0"):
        make_buffer(False, 10, n_steps=0)


def test_fresh_buffer_allocates_nothing_and_stores_float32_actions():
    """A new buffer holds no array rows (they grow with the data), one demo lane, float32 actions, no demo count yet."""
    buffer = make_buffer(True, 10**6, n_envs=2, demo_buffer_size=2)
    assert buffer.nbytes == 0 and buffer.demo_buffer_size == 2
    assert buffer.last_demo_count == 0 and buffer.n_self_imitated == 0
    buffer.add(make_obs([1, 2], True), make_obs([3, 4], True), np.ones((2, 2)), np.ones(2), np.zeros(2, bool), [{}, {}])
    assert buffer.actions.dtype == np.float32 and buffer.actions.shape[1:] == (2, 2)
    buffer.add_demos(DemoDataset([demo_episode(1)]))
    assert buffer.demo.frames["img"].shape[1] == 1 and buffer.demo_size() == 1


def test_sampled_tensors_are_float32_on_the_buffer_device():
    """Every sampled tensor but the images is float32, on the buffer's device, also with one row from a store."""
    buffer = make_buffer(True, 10, n_steps=2)
    buffer.add(make_obs([1], True), make_obs([2], True), np.ones((1, 2)), np.ones(1), np.array([True]), [{}])
    buffer.add_demos(DemoDataset([demo_episode(3)]))
    batch = buffer.sample(2)  # demo_ratio 0.5: exactly one demo row and one online row
    assert buffer.last_demo_count == 1
    assert obs_ids(batch.observations).tolist()[1] == 1 and batch.observations["vec"][:, 1].tolist() == [1.0, 0.0]
    for tensor in (batch.actions, batch.rewards, batch.dones, batch.discounts, batch.observations["vec"]):
        assert tensor.dtype == th.float32
    meta = DictDemoReplayBuffer(10, make_space(True), ACTION_SPACE, device="meta", n_steps=1)
    meta.add(make_obs([1], True), make_obs([2], True), np.ones((1, 2)), np.ones(1), np.array([True]), [{}])
    assert meta.sample(2).rewards.device.type == "meta"


@pytest.mark.parametrize("channels_first", [False, True])
def test_augmentation_shifts_images_spatially(channels_first):
    """Demo augmentation shifts images along height and width, never across channels, in either layout."""
    shape = (3, 8, 8) if channels_first else (8, 8, 3)
    space = spaces.Dict({"img": spaces.Box(0, 255, shape, np.uint8), "vec": spaces.Box(-np.inf, np.inf, (2,), np.float32)})
    buffer = DictDemoReplayBuffer(10, space, ACTION_SPACE, device="cpu", n_steps=1, augment_offline=True)
    # channel c holds 10 + 40 c plus the row index: rows differ, channels keep a fixed difference of 40
    ramp = np.arange(8, dtype=np.uint8)[:, None, None] + np.array([10, 50, 90], np.uint8) * np.ones((8, 8, 3), np.uint8)
    image = ramp.transpose(2, 0, 1) if channels_first else ramp
    frames = np.stack([image] * 5)
    obs = {"img": frames[:-1], "vec": np.zeros((4, 2), np.float32)}
    next_obs = {"img": frames[1:], "vec": np.zeros((4, 2), np.float32)}
    episode = Episode(obs, next_obs, np.zeros((4, 2), np.float32), np.zeros(4, np.float32), np.zeros(4, bool))
    buffer.add_demos(DemoDataset([episode]))
    set_random_seed(0)
    batch = buffer.sample(64, offline=True)
    for images in (batch.observations["img"], batch.next_observations["img"]):
        images = images.numpy().astype(np.int64)
        images = images.transpose(0, 2, 3, 1) if channels_first else images  # (B, H, W, C)
        np.testing.assert_array_equal(images[..., 1] - images[..., 0], 40)
        np.testing.assert_array_equal(images[..., 2] - images[..., 1], 40)
        assert (images[:, :, 0, 0] != ramp[None, :, 0, 0]).any()  # some rows moved


@pytest.mark.parametrize("dict_obs", [False, True])
def test_truncate_last_trajectory_ends_every_lane(dict_obs):
    """SB3's ``truncate_last_trajectory`` ends the running episode of each env at its newest transition."""
    buffer = make_buffer(dict_obs, 20, n_envs=2)
    ids = np.array([1, 2])
    for _ in range(3):
        buffer.add(make_obs(ids, dict_obs), make_obs(ids + 10, dict_obs), np.zeros((2, 2)), np.zeros(2), np.zeros(2), [{}, {}])
        ids = ids + 10
    assert buffer.dones.sum() == 0
    buffer.truncate_last_trajectory()
    np.testing.assert_array_equal(buffer.dones[:3], [[0, 0], [0, 0], [1, 1]])
    assert not buffer.online.running.any()


def test_size_counts_both_stores():
    rng = np.random.default_rng(0)
    buffer = make_buffer(False, 20)
    dataset, _ = make_demo_dataset(rng, 2, False)
    buffer.add_demos(dataset)
    ids = np.array([1])
    for _ in range(3):
        buffer.add(make_obs(ids, False), make_obs(ids + 1, False), np.zeros((1, 2)), np.zeros(1), np.zeros(1), [{}])
        ids = ids + 1
    assert buffer.online_size() == 3 and buffer.demo_size() > 0
    assert buffer.size() == buffer.demo_size() + 3


def _fill_with_self_imitation(original_demo_ratio, seed: int = 21, demo_buffer_size: int | None = None):
    """A buffer with 20 original demos, then online episodes of which about half succeed (and join the demo store)."""
    rng = np.random.default_rng(seed)
    np.random.seed(seed)
    buffer = make_buffer(
        True, 3000, original_demo_ratio=original_demo_ratio, demo_buffer_size=demo_buffer_size, n_steps=3, gamma=0.9
    )
    dataset, transitions = make_demo_dataset(rng, 20, True)
    buffer.add_demos(dataset)
    recorder = Recorder(buffer, 1, True, rng, success_prob=0.5)
    for _ in range(1500):
        recorder.step()
    return buffer, {**transitions, **recorder.transitions}, len(dataset)


@pytest.mark.parametrize("ratio", [0.0, 0.25, 0.5, 1.0])
def test_original_demo_ratio_bounds_the_self_imitated_share(ratio):
    buffer, transitions, n_original = _fill_with_self_imitation(ratio)
    # the self-imitated episodes outnumber the original demos several times over
    assert buffer.n_self_imitated > 0 and buffer.demo_size() - n_original > 3 * n_original
    batch_size, n_batches = 200, 20
    expected = batch_size * ratio
    for _ in range(n_batches):
        batch = buffer.sample(batch_size, offline=True)  # the demo store only
        originals = int(batch.observations["vec"][:, 1].sum().item())  # vec[1] is 1 for the original demos
        assert np.floor(expected) <= originals <= np.ceil(expected)
        check_batch(batch, transitions, set(), 3, 0.9, True)  # the n-step returns stay those of each episode
    # online batches: the demo half follows the same split
    online = buffer.sample(400)
    demo_part = online.observations["vec"][: buffer.last_demo_count, 1].numpy()
    assert abs(demo_part.mean() - ratio) <= 1.0 / buffer.last_demo_count + 1e-9


def test_without_original_demo_ratio_the_demo_store_is_sampled_uniformly():
    buffer, _, n_original = _fill_with_self_imitation(None)
    share = n_original / buffer.demo_size()
    originals = np.concatenate([buffer.sample(500, offline=True).observations["vec"][:, 1].numpy() for _ in range(20)])
    assert share < 0.25
    assert abs(originals.mean() - share) < 4 * np.sqrt(share * (1 - share) / len(originals))


def test_original_demo_ratio_before_any_self_imitation_samples_the_demos():
    rng = np.random.default_rng(22)
    buffer = make_buffer(True, 500, original_demo_ratio=0.0)
    buffer.add_demos(make_demo_dataset(rng, 10, True)[0])
    assert buffer.original_demo_slots > 0
    assert np.all(buffer.sample(64, offline=True).observations["vec"][:, 1].numpy() == 1.0)


def test_original_demo_ratio_keeps_the_demos_when_the_store_is_full():
    with pytest.warns(UserWarning, match="demo store is full"):
        buffer, _, n_original = _fill_with_self_imitation(0.5, demo_buffer_size=300)
    assert not buffer.demo.wrapped and buffer.demo_size() <= 300
    # every original demo is still there
    stored = buffer.demo.frames["vec"][: buffer.original_demo_slots, 0]
    assert int(stored[buffer.demo.valid[: buffer.original_demo_slots, 0], 1].sum()) == n_original


def test_original_demo_ratio_errors_and_old_pickles(tmp_path):
    with pytest.raises(ValueError, match="original_demo_ratio must be None or in"):
        make_buffer(True, 100, original_demo_ratio=1.5)
    buffer, _, _ = _fill_with_self_imitation(0.5)
    with pytest.raises(ValueError, match=r"demos added after .* self-imitated episodes"):
        buffer.add_demos(make_demo_dataset(np.random.default_rng(0), 2, True)[0])
    loaded = pickle.loads(pickle.dumps(buffer))
    assert (loaded.original_demo_ratio, loaded.original_demo_slots) == (0.5, buffer.original_demo_slots)
    # a buffer pickled before the option existed has neither attribute: it samples its demo store uniformly
    for name in ("original_demo_ratio", "original_demo_slots"):
        del loaded.__dict__[name]
    assert loaded.original_demo_ratio is None
    assert loaded.sample(64, offline=True).observations["vec"].shape == (64, 2)


# --- Monte Carlo returns to go (return_floor) ---


def test_discounted_returns_to_go_by_hand():
    rewards = np.array([1.0, 2.0, 3.0], np.float32)
    # G_2 = 3, G_1 = 2 + 0.5 * 3, G_0 = 1 + 0.5 * 3.5
    np.testing.assert_allclose(discounted_returns_to_go(rewards, np.array([0, 0, 1], bool), 0.5), [2.75, 3.5, 3.0])
    # a termination inside the episode cuts the return; after it only a truncation follows: unknown
    out = discounted_returns_to_go(rewards, np.array([0, 1, 0], bool), 0.5)
    np.testing.assert_allclose(out[:2], [2.0, 2.0])
    assert np.isnan(out[2])
    assert np.isnan(discounted_returns_to_go(rewards, np.zeros(3, bool), 0.5)).all()  # truncated: nothing known


def brute_force_return_to_go(transitions: dict, newest: set, obs_id: int, gamma: float) -> float:
    """Reference Monte Carlo return to go by a loop: -inf unless a termination follows in an episode that has ended."""
    ret, k, current = 0.0, 0, obs_id
    while True:
        reward, terminated, end, next_id, _ = transitions[current]
        ret += gamma**k * reward
        k += 1
        if terminated:
            return ret
        if end or current in newest:
            return -np.inf
        current = next_id


@pytest.mark.parametrize("dict_obs", [False, True])
@pytest.mark.parametrize("n_envs", [1, 2])
def test_return_floor_matches_brute_force(dict_obs, n_envs):
    """Online episodes (terminations, timeouts, restarts without done, wraps) and their self-imitated copies."""
    gamma = 0.9
    rng = np.random.default_rng(5 + n_envs)
    np.random.seed(1)
    buffer = make_buffer(dict_obs, 150 * n_envs, n_envs=n_envs, n_steps=3, gamma=gamma, return_floor=True)
    recorder = Recorder(buffer, n_envs, dict_obs, rng, success_prob=0.5)
    for step in range(450):
        recorder.step()
        if step in (3, 200, 449):
            batch = buffer.sample(256)
            newest = set(recorder.newest.values())
            floor = buffer.last_return_floor
            assert floor.shape == (256,) and floor.dtype == np.float32
            expected = [
                brute_force_return_to_go(recorder.transitions, newest, int(i), gamma) for i in obs_ids(batch.observations)
            ]
            np.testing.assert_allclose(floor, np.array(expected, np.float32), rtol=1e-5, atol=1e-5)
    assert np.isfinite(floor).any() and np.isinf(floor).any()  # both kinds were sampled
    assert buffer.n_self_imitated > 0


@pytest.mark.parametrize("dict_obs", [False, True])
def test_return_floor_of_demos_with_inner_dones_and_truncations(dict_obs):
    gamma = 0.8
    dataset, transitions = make_demo_dataset(np.random.default_rng(3), 30, dict_obs)
    buffer = make_buffer(dict_obs, 100, n_steps=2, gamma=gamma, demo_buffer_size=1000, return_floor=True)
    buffer.add_demos(dataset)
    batch = buffer.sample(256, offline=True)
    expected = [brute_force_return_to_go(transitions, set(), int(i), gamma) for i in obs_ids(batch.observations)]
    np.testing.assert_allclose(buffer.last_return_floor, np.array(expected, np.float32), rtol=1e-5, atol=1e-5)
    assert np.isfinite(buffer.last_return_floor).any() and np.isinf(buffer.last_return_floor).any()


def test_return_floor_off_keeps_no_returns_and_old_stores_load(tmp_path):
    buffer = make_buffer(False, 50)
    assert buffer.demo.returns_to_go is None and buffer.online.returns_to_go is None
    recorder = Recorder(buffer, 1, False, np.random.default_rng(0))
    for _ in range(30):
        recorder.step()
    buffer.sample(8)
    assert buffer.last_return_floor is None
    # a store pickled before the option existed (no returns_to_go attribute) still grows and samples
    old = make_buffer(False, 50)
    del old.online.__dict__["returns_to_go"], old.online.__dict__["return_gamma"]
    loaded = pickle.loads(pickle.dumps(old))
    recorder = Recorder(loaded, 1, False, np.random.default_rng(0))
    for _ in range(30):
        recorder.step()
    assert loaded.sample(8).rewards.shape == (8, 1)


def test_return_floor_survives_a_pickle_and_refuses_normalised_rewards():
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    buffer = make_buffer(False, 60, gamma=0.9, return_floor=True)
    recorder = Recorder(buffer, 1, False, np.random.default_rng(2))
    for _ in range(60):
        recorder.step()
    loaded = pickle.loads(pickle.dumps(buffer))
    np.testing.assert_array_equal(loaded.online.returns_to_go, buffer.online.returns_to_go)
    env = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_obs=False, norm_reward=True)
    with pytest.raises(ValueError, match="return_floor with a VecNormalize env that normalises rewards"):
        loaded.sample(8, env=env)
    env.norm_reward = False
    assert loaded.sample(8, env=env).rewards.shape == (8, 1)
