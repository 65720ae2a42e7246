from dataclasses import replace

import numpy as np
import pytest
import torch as th

from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.common.augment import random_shift
from sb3_simplified_q.common.extractors import ImageDictExtractor, image_policy_kwargs
from sb3_simplified_q.data.buffers import DictDemoReplayBuffer
from sb3_simplified_q.data.datasets import DemoDataset, Episode
from sb3_simplified_q.data.latent_cache import LatentCacheReplayBuffer
from tests.conftest import DictImageEnv

SMALL_ENCODER = dict(channels=(8,), hidden_dim=16, latent_dim=8)
ENV = DictImageEnv()
SPACE = ENV.observation_space  # channel-last images, as the env gives them


def episode(length: int, first_id: int, seed: int) -> Episode:
    """An episode whose ``proprio[0]`` is the id of each frame (to find the image of a sampled latent)."""
    rng = np.random.default_rng(seed)
    frames = {
        "image": rng.integers(0, 256, (length + 1, 64, 64, 3), dtype=np.uint8),
        "proprio": np.zeros((length + 1, 5), np.float32),
        "vacuum": np.zeros((length + 1, 1), np.float32),
    }
    frames["proprio"][:, 0] = first_id + np.arange(length + 1)
    return Episode(
        observations={k: v[:-1] for k, v in frames.items()},
        next_observations={k: v[1:] for k, v in frames.items()},
        actions=rng.uniform(-1, 1, (length, 3)).astype(np.float32),
        rewards=rng.standard_normal(length).astype(np.float32),
        dones=np.zeros(length, bool),
    )


def images_by_id(*episodes: Episode) -> dict[int, np.ndarray]:
    return {
        int(proprio[0]): image
        for ep in episodes
        for key in ("observations", "next_observations")
        for image, proprio in zip(getattr(ep, key)["image"], getattr(ep, key)["proprio"])
    }


def add_online(buffer, ep: Episode) -> None:
    """Feed an episode step by step through ``add`` as SB3 does (one env)."""
    for t in range(len(ep)):
        obs = {k: v[t : t + 1] for k, v in ep.observations.items()}
        next_obs = {k: v[t : t + 1] for k, v in ep.next_observations.items()}
        done = np.array([t == len(ep) - 1])
        buffer.add(obs, next_obs, ep.actions[t : t + 1], ep.rewards[t : t + 1], done, [{"TimeLimit.truncated": bool(done[0])}])


def make_buffer(extractor: ImageDictExtractor, **kwargs) -> LatentCacheReplayBuffer:
    buffer = LatentCacheReplayBuffer(1000, SPACE, ENV.action_space, device="cpu", **kwargs)
    buffer.attach_encoder(extractor)
    return buffer


@pytest.fixture
def extractor():
    return ImageDictExtractor(SPACE, encoder_mode="random", **SMALL_ENCODER)


@pytest.mark.parametrize("offline", [True, False])
def test_cached_latents_equal_the_encoder_output(extractor, offline):
    buffer = make_buffer(extractor, augment_offline=False)
    demo, online = episode(12, 0, seed=1), episode(15, 1000, seed=2)
    buffer.add_demos(DemoDataset([demo]))
    add_online(buffer, online)
    assert buffer.n_copies == 1 and buffer.demo_size() == 12 and buffer.online_size() == 15
    images = images_by_id(demo, online)
    batch = buffer.sample(64, offline=offline)
    for obs in (batch.observations, batch.next_observations):
        assert obs["image"].shape == (64, 8) and obs["image"].dtype == th.float32
        ids = obs["proprio"][:, 0].long().tolist()
        stored = np.stack([images[i] for i in ids])
        expected = extractor({"image": th.as_tensor(stored).float(), "proprio": obs["proprio"], "vacuum": obs["vacuum"]})
        assert th.allclose(obs["image"], expected[:, :8], atol=1e-5)
    # a model's extractor passes the latents through
    features = extractor(batch.observations)
    assert th.equal(features[:, :8], batch.observations["image"])


def test_same_transitions_as_the_image_buffer(extractor):
    """Only the images change: n-step returns, dones, discounts, actions and episode boundaries are those of the images."""
    cached = make_buffer(extractor, augment_offline=False, n_steps=3)
    plain = DictDemoReplayBuffer(1000, SPACE, ENV.action_space, device="cpu", augment_offline=False, n_steps=3)
    demo, online = episode(10, 0, seed=1), episode(9, 1000, seed=2)
    for buffer in (cached, plain):
        buffer.add_demos(DemoDataset([demo]))
        add_online(buffer, online)
        add_online(buffer, episode(7, 2000, seed=3))
    assert cached.online_size() == plain.online_size() == 16
    np.random.seed(0)
    a = cached.sample(128)
    np.random.seed(0)
    b = plain.sample(128)
    for name in ("actions", "rewards", "dones", "discounts"):
        assert th.equal(getattr(a, name), getattr(b, name)), name
    assert th.equal(a.observations["proprio"], b.observations["proprio"])
    assert th.equal(a.next_observations["proprio"], b.next_observations["proprio"])
    assert (a.discounts < 0.99**2).any()  # 3-step returns within episodes


def test_return_floor_is_the_image_buffers(extractor):
    """``return_floor`` reaches the cache's stores: the same returns to go as the image buffer, batch for batch."""
    cached = make_buffer(extractor, augment_offline=False, n_steps=3, return_floor=True)
    plain = DictDemoReplayBuffer(
        1000, SPACE, ENV.action_space, device="cpu", augment_offline=False, n_steps=3, return_floor=True
    )
    demo = episode(10, 0, seed=1)
    demo = replace(demo, dones=np.eye(10, dtype=bool)[-1])  # it ends in a termination
    for buffer in (cached, plain):
        buffer.add_demos(DemoDataset([demo]))
        add_online(buffer, episode(9, 1000, seed=2))  # a truncated episode: no return known
    np.random.seed(0)
    cached.sample(128)
    np.random.seed(0)
    plain.sample(128)
    np.testing.assert_array_equal(cached.last_return_floor, plain.last_return_floor)
    assert np.isfinite(cached.last_return_floor).any() and np.isinf(cached.last_return_floor).any()


def test_augmentation_uses_cached_shifted_copies(extractor):
    np.random.seed(0)
    buffer = make_buffer(extractor, augment_offline=True, augmented_copies=3)
    demo = episode(6, 0, seed=1)
    buffer.add_demos(DemoDataset([demo]))
    stored = buffer.demo.frames["image"][:7, 0]  # (frames, 1 + copies, latent)
    assert stored.shape == (7, 4, 8)
    images = np.stack([images_by_id(demo)[i] for i in range(7)])
    # copy 0 is the latent of the image, the others are latents of random shifts of it
    np.testing.assert_allclose(stored[:, 0], extractor.encode_images("image", images), atol=1e-5)
    np.random.seed(0)
    shifted = [random_shift(images, channels_first=False) for _ in range(3)]
    for copy in range(3):
        np.testing.assert_allclose(stored[:, 1 + copy], extractor.encode_images("image", shifted[copy]), atol=1e-5)
    assert not np.allclose(stored[:, 0], stored[:, 1])
    augmented = buffer.sample(200, offline=True).observations["image"].numpy()
    frame = augmented[:, None, :]
    distances = np.abs(stored[None, :, :, :].reshape(1, -1, 8) - frame).max(axis=-1)
    matches = np.unravel_index(distances.argmin(axis=1), (7, 4))[1]
    assert (distances.min(axis=1) < 1e-6).all() and (matches >= 1).all()  # always one of the shifted copies
    plain = buffer.sample(50, offline=False).observations["image"].numpy()  # online batches are not augmented here
    assert (np.abs(stored[:, 0][None] - plain[:, None]).max(axis=-1).min(axis=1) < 1e-6).all()


def test_cache_errors(extractor):
    with pytest.raises(ValueError, match="augmented_copies"):
        LatentCacheReplayBuffer(100, SPACE, ENV.action_space, augmented_copies=0)  # augment_offline is on by default
    buffer = LatentCacheReplayBuffer(100, SPACE, ENV.action_space, augmented_copies=0, augment_offline=False)
    with pytest.raises(ValueError, match="No encoder attached"):
        buffer.add_demos(DemoDataset([episode(5, 0, seed=1)]))
    buffer.attach_encoder(extractor)
    buffer.add_demos(DemoDataset([episode(5, 0, seed=1)]))
    with pytest.raises(ValueError, match="empty buffer"):
        buffer.attach_encoder(extractor)
    with pytest.raises(ValueError, match="frozen"):
        LatentCacheReplayBuffer(100, SPACE, ENV.action_space).attach_encoder(ImageDictExtractor(SPACE, **SMALL_ENCODER))


def test_model_with_cache_demos_and_reload(tmp_path):
    demos = DemoDataset([episode(10, 0, seed=1), episode(10, 100, seed=2)])
    model = SimplifiedQ(
        "MultiInputPolicy",
        DictImageEnv(),
        batch_size=8,
        gradient_steps=2,
        demos=demos,
        offline_gradient_steps=3,
        policy_kwargs=image_policy_kwargs("random", actor_arch=(16,), critic_arch=(16,), **SMALL_ENCODER),
        replay_buffer_class=LatentCacheReplayBuffer,
        seed=0,
    )
    assert model.replay_buffer.demo_size() == 20
    model.learn(25)
    assert model._offline_steps_done == 3 and model.replay_buffer.online_size() == model.num_timesteps >= 25
    model.save(tmp_path / "model")
    loaded = SimplifiedQ.load(tmp_path / "model", env=model.get_env())
    assert isinstance(loaded.replay_buffer, LatentCacheReplayBuffer) and loaded.replay_buffer.encoder is not None
    loaded.replay_buffer.add_demos(demos)
    # the demo latents of the fresh buffer come from the loaded encoder, the same network as before
    assert all(
        th.equal(a, b)
        for a, b in zip(
            model.policy.latent_encoder().state_dict().values(), loaded.policy.latent_encoder().state_dict().values()
        )
    )
    images = np.stack([images_by_id(demos.episodes[0])[i] for i in range(11)])
    cached = loaded.replay_buffer.demo.frames["image"][:11, 0, 0]
    np.testing.assert_allclose(
        cached, loaded.policy.latent_encoder().encode_images("image", images.transpose(0, 3, 1, 2)), atol=1e-5
    )
    loaded.learn(10)


def test_async_learning_with_the_cache():
    """The actor encodes new images with the frozen encoder while the learner trains on cached latents."""
    demos = DemoDataset([episode(10, 0, seed=1), episode(10, 100, seed=2)])
    model = SimplifiedQ(
        "MultiInputPolicy",
        DictImageEnv(),
        batch_size=8,
        demos=demos,
        policy_kwargs=image_policy_kwargs("random", actor_arch=(16,), critic_arch=(16,), **SMALL_ENCODER),
        replay_buffer_class=LatentCacheReplayBuffer,
        async_learning=True,
        async_max_lag=0,
        seed=0,
    )
    model.learn(60)
    assert model.replay_buffer.online_size() == model.num_timesteps == 60
    assert model._n_updates == 60  # one per env step, as the serial schedule
    # batches sampled afterwards hold cached latents (not images)
    obs = model.replay_buffer.sample(4).observations
    assert obs["image"].shape == (4, SMALL_ENCODER["latent_dim"]) and th.isfinite(obs["image"]).all()


def two_env_steps(n_steps: int, seed: int) -> list[tuple]:
    """Steps of two envs: lane 0 ends an episode at step 4 (a success), lane 1 starts anew at step 6 without a done."""
    rng = np.random.default_rng(seed)

    def frame() -> dict[str, np.ndarray]:
        return {
            "image": rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8),
            "proprio": rng.standard_normal((2, 5)).astype(np.float32),
            "vacuum": rng.standard_normal((2, 1)).astype(np.float32),
        }

    steps, obs = [], frame()
    for t in range(n_steps):
        next_obs = frame()
        done = np.array([t == 4, False])
        infos = [{"is_success": t == 4, "TimeLimit.truncated": False}, {}]
        steps.append((obs, next_obs, rng.uniform(-1, 1, (2, 3)).astype(np.float32), rng.standard_normal(2), done, infos))
        obs = {key: value.copy() for key, value in next_obs.items()}
        if t == 4:  # lane 0 resets
            obs = {key: np.concatenate([frame()[key][:1], value[1:]]) for key, value in obs.items()}
        if t == 5:  # lane 1 jumps to another episode (its previous one counts as truncated)
            obs = {key: np.concatenate([value[:1], frame()[key][1:]]) for key, value in obs.items()}
    return steps


@pytest.mark.parametrize("insert_batch_size", [3, 64])
def test_queued_insertion_stores_what_step_by_step_insertion_stores(extractor, insert_batch_size):
    """Batched encoding changes when the images are encoded, not what is stored: frames, episode ends, self-imitation."""
    buffers = {
        size: LatentCacheReplayBuffer(
            100, SPACE, ENV.action_space, device="cpu", n_envs=2, augment_offline=False, insert_batch_size=size
        )
        for size in (1, insert_batch_size)
    }
    encoded = dict.fromkeys(buffers, 0)
    for size, buffer in buffers.items():
        buffer.attach_encoder(extractor)
        encode = buffer.latents

        def counted(key, images, size=size, encode=encode):
            encoded[size] += len(images)
            return encode(key, images)

        buffer.latents = counted
        for step in two_env_steps(11, seed=0):
            buffer.add(*step)
    eager, queued = buffers[1], buffers[insert_batch_size]
    assert len(eager._queue) == 0 and len(queued._queue) == 11 % insert_batch_size
    assert queued.n_self_imitated == eager.n_self_imitated == 1 and len(queued._queue) == 0  # a read stores the queue
    assert queued.online_size() == eager.online_size() == 22 and queued.demo_size() == eager.demo_size() == 5
    for name in ("actions", "rewards", "terminals", "stops", "valid", "pos", "running"):
        np.testing.assert_array_equal(getattr(queued.online, name), getattr(eager.online, name), err_msg=name)
    for store in ("online", "demo"):
        for key, frames in getattr(eager, store).frames.items():
            np.testing.assert_allclose(getattr(queued, store).frames[key], frames, atol=1e-5, err_msg=f"{store} {key}")
    # each image is encoded once: 11 next observations per env, and the first observations of the 4 episodes
    assert encoded[insert_batch_size] == encoded[1] == 2 * 11 + 4


def test_queued_steps_survive_errors_and_pickling(extractor, monkeypatch):
    import pickle

    buffer = make_buffer(extractor, augment_offline=False, insert_batch_size=8)
    steps = [
        (
            {key: value[:1] for key, value in obs.items()},
            {key: value[:1] for key, value in next_obs.items()},
            action[:1],
            reward[:1],
            done[:1],
            infos[:1],
        )
        for obs, next_obs, action, reward, done, infos in two_env_steps(5, seed=1)
    ]
    for step in steps[:3]:
        buffer.add(*step)
    bad = ({**steps[3][0], "image": steps[3][0]["image"][:, :32]}, *steps[3][1:])
    with pytest.raises(ValueError):  # a wrong shape is refused at add, not when the queue is stored
        buffer.add(*bad)
    with pytest.raises(ValueError, match="keys"):
        buffer.add({"image": steps[3][0]["image"]}, *steps[3][1:])
    assert len(buffer._queue) == 3

    def failing(*args, **kwargs):
        raise RuntimeError("encoder failure")

    with monkeypatch.context() as patch:  # (its own context: conftest's float32 fixture stays in place)
        patch.setattr(buffer, "latents", failing)
        with pytest.raises(RuntimeError, match="encoder failure"):
            buffer.online_size()
    assert len(buffer._queue) == 3  # nothing lost
    buffer.add(*steps[3])
    restored = pickle.loads(pickle.dumps(buffer))  # the pickle holds the stored steps, no queue
    assert len(restored._queue) == 0 and restored.online_size() == buffer.online_size() == 4
    np.testing.assert_array_equal(restored.online.frames["image"], buffer.online.frames["image"])
    restored.add(*steps[4])
    assert restored.sample(4).observations["image"].shape == (4, 8) and restored.online_size() == 5


def test_a_buffer_pickled_before_the_queue_loads(extractor):
    """A pickle of the buffer from before the batched insertion (stores under their public names, no queue) loads."""
    import pickle

    buffer = make_buffer(extractor, augment_offline=False)
    add_online(buffer, episode(6, 0, seed=1))
    state = buffer.__getstate__()
    old = {key.lstrip("_") if key in ("_online", "_demo", "_n_self_imitated") else key: value for key, value in state.items()}
    del old["_queue"], old["insert_batch_size"]
    restored = LatentCacheReplayBuffer.__new__(LatentCacheReplayBuffer)
    restored.__setstate__(pickle.loads(pickle.dumps(old)))
    assert restored.online_size() == 6 and restored.insert_batch_size == 1 and restored.n_self_imitated == 0
    add_online(restored, episode(4, 100, seed=2))
    assert restored.online_size() == 10 and restored.sample(4).observations["image"].shape == (4, 8)
