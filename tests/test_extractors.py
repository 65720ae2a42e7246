import copy

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.common import extractors
from sb3_simplified_q.common.extractors import (
    ImageDictExtractor,
    ImageEncoder,
    image_policy_kwargs,
    load_encoder,
    save_encoder,
)
from sb3_simplified_q.common.hilp import FrameIndex, hilbert_value, hilp_value_loss
from sb3_simplified_q.data.datasets import DemoDataset, Episode, write_robomimic_hdf5
from sb3_simplified_q.data.latent_cache import LatentCacheReplayBuffer
from sb3_simplified_q.simplified_q.policies import MixedPrecisionSequential
from scripts.pretrain_encoder import main as pretrain_main
from tests.conftest import DictImageEnv

SMALL_ENCODER = dict(channels=(8,), hidden_dim=16, latent_dim=8)
SPACE = spaces.Dict(
    {
        "image": spaces.Box(0, 255, (3, 64, 64), dtype=np.uint8),
        "proprio": spaces.Box(-np.inf, np.inf, (5,), dtype=np.float32),
    }
)


def small_model(encoder_mode: str, checkpoint=None, **kwargs) -> SimplifiedQ:
    # a frozen extractor takes its architecture from the checkpoint
    policy_kwargs = image_policy_kwargs(encoder_mode, checkpoint, actor_arch=(16,), critic_arch=(16, 16), **SMALL_ENCODER)
    return SimplifiedQ(
        "MultiInputPolicy",
        DictImageEnv(),
        batch_size=8,
        train_freq=1,
        gradient_steps=1,
        learning_starts=8,
        policy_kwargs=policy_kwargs,
        replay_buffer_class=None if encoder_mode == "e2e" else LatentCacheReplayBuffer,
        seed=0,
        **kwargs,
    )


@pytest.fixture
def checkpoint(tmp_path):
    th.manual_seed(1)
    path = tmp_path / "encoder.pt"
    save_encoder(path, ImageEncoder((3, 64, 64), **SMALL_ENCODER), {"objective": "test"})
    return path


def test_encoder_and_extractor_shapes():
    encoder = ImageEncoder((3, 64, 64))
    assert encoder(th.rand(2, 3, 64, 64)).shape == (2, 64)
    assert [m.stride for m in encoder.cnn if isinstance(m, th.nn.Conv2d)] == [(2, 2)] * 3  # 64 -> 32 -> 16 -> 8
    extractor = ImageDictExtractor(SPACE, **SMALL_ENCODER)
    assert extractor.features_dim == 8 + 5
    obs = {"image": th.randint(0, 256, (4, 3, 64, 64), dtype=th.uint8).float(), "proprio": th.randn(4, 5)}
    features = extractor(obs)
    assert features.shape == (4, 13)
    # the image is scaled by the extractor itself; the vector keys pass unchanged
    expected = extractor.encoders["image"](obs["image"] / 255.0)
    assert th.allclose(features[:, :8], expected, atol=1e-6)
    assert th.equal(features[:, 8:], obs["proprio"])
    # channel-last images give the same latents
    channel_last = spaces.Dict({"image": spaces.Box(0, 255, (64, 64, 3), np.uint8), "proprio": SPACE["proprio"]})
    extractor_cl = ImageDictExtractor(channel_last, **SMALL_ENCODER)
    extractor_cl.load_state_dict(extractor.state_dict())
    obs_cl = {"image": obs["image"].permute(0, 2, 3, 1), "proprio": obs["proprio"]}
    assert th.allclose(extractor_cl(obs_cl), features, atol=1e-6)


def test_paper_policy_widths_and_activations():
    model = SimplifiedQ(
        "MultiInputPolicy", DictImageEnv(), policy_kwargs=image_policy_kwargs("random", critic_arch=(32, 32), **SMALL_ENCODER)
    )
    actor_layers = list(model.actor.latent_pi)
    assert isinstance(model.actor.latent_pi, MixedPrecisionSequential)
    assert [m.out_features for m in actor_layers if isinstance(m, th.nn.Linear)] == [64, 64]
    assert all(isinstance(m, th.nn.Tanh) for m in actor_layers[1::2])
    assert any(isinstance(m, th.nn.ReLU) for m in model.critic.trunk) and not any(
        isinstance(m, th.nn.Tanh) for m in model.critic.trunk
    )
    assert model.critic.latent_dim == 32
    assert model.policy.normalize_images is False  # the extractor scales the images
    assert model.actor.features_extractor is model.critic.features_extractor  # fixed encoder: one, shared


@pytest.mark.parametrize("encoder_mode", ["e2e", "frozen", "random"])
def test_encoder_modes_train_save_load(encoder_mode, checkpoint, tmp_path):
    model = small_model(encoder_mode, checkpoint if encoder_mode == "frozen" else None)
    actor_encoder = model.actor.features_extractor.encoders["image"]
    critic_encoder = model.critic.features_extractor.encoders["image"]
    before = {name: p.clone() for name, p in model.policy.named_parameters() if "encoders" in name}
    model.learn(24)
    assert model._n_updates > 0
    changed = {name for name, p in model.policy.named_parameters() if "encoders" in name and not th.equal(p, before[name])}
    if encoder_mode == "e2e":
        assert actor_encoder is not critic_encoder  # each model has its own encoder
        assert any(name.startswith("actor.") for name in changed) and any(name.startswith("critic.") for name in changed)
        assert not isinstance(model.replay_buffer, LatentCacheReplayBuffer)
    else:
        assert actor_encoder is critic_encoder
        # the frozen encoder does not change in training (a target critic, kept without demos, holds a polyak-averaged
        # copy of it, equal up to rounding)
        assert {name for name in changed if not name.startswith("critic_target.")} == set()
        if model.critic_target is not None:
            target = dict(model.critic_target.features_extractor.encoders["image"].named_parameters())
            for name, param in critic_encoder.named_parameters():
                assert th.allclose(target[name], param, atol=1e-6), name
        assert not any(p.requires_grad for p in actor_encoder.parameters())
    if encoder_mode == "frozen":
        reference = load_encoder(checkpoint)
        assert all(th.equal(a, b) for a, b in zip(reference.state_dict().values(), actor_encoder.state_dict().values()))

    obs = model.get_env().reset()
    action = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "model")
    loaded = SimplifiedQ.load(tmp_path / "model", env=model.get_env())
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], action, atol=1e-6)
    assert loaded.actor.features_extractor.encoder_mode == encoder_mode
    loaded.learn(10, reset_num_timesteps=False)
    assert loaded._n_updates > model._n_updates


def test_random_encoder_is_reproducible():
    a = ImageDictExtractor(SPACE, encoder_mode="random", **SMALL_ENCODER)
    th.manual_seed(123)  # the global seed does not matter, encoder_seed does
    b = ImageDictExtractor(SPACE, encoder_mode="random", **SMALL_ENCODER)
    c = ImageDictExtractor(SPACE, encoder_mode="random", encoder_seed=1, **SMALL_ENCODER)
    assert all(th.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert not all(th.equal(x, y) for x, y in zip(a.state_dict().values(), c.state_dict().values()))


def test_extractor_bad_input(checkpoint, tmp_path):
    with pytest.raises(ValueError, match="encoder_checkpoint"):
        ImageDictExtractor(SPACE, encoder_mode="frozen")
    with pytest.raises(ValueError, match="encoder_mode"):
        ImageDictExtractor(SPACE, encoder_mode="finetune")
    with pytest.raises(FileNotFoundError, match=r"missing\.pt"):
        ImageDictExtractor(SPACE, encoder_mode="frozen", encoder_checkpoint=tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"bad\.pt"):
        ImageDictExtractor(SPACE, encoder_mode="frozen", encoder_checkpoint=tmp_path / "bad.pt")
    small = spaces.Dict({"image": spaces.Box(0, 255, (3, 32, 32), np.uint8)})
    with pytest.raises(ValueError, match=r"\(3, 64, 64\)"):
        ImageDictExtractor(small, encoder_mode="frozen", encoder_checkpoint=checkpoint)
    with pytest.raises(ValueError, match="image key"):
        ImageDictExtractor(spaces.Dict({"proprio": SPACE["proprio"]}))
    # an end-to-end encoder is never shared: the actor would train the critic's encoder
    kwargs = image_policy_kwargs("e2e", **SMALL_ENCODER)
    with pytest.raises(ValueError, match="share_features_extractor"):
        SimplifiedQ("MultiInputPolicy", DictImageEnv(), policy_kwargs={**kwargs, "share_features_extractor": True})
    # cached latents only for a fixed encoder
    with pytest.raises(ValueError, match="latent cache"):
        SimplifiedQ("MultiInputPolicy", DictImageEnv(), policy_kwargs=kwargs, replay_buffer_class=LatentCacheReplayBuffer)
    e2e = ImageDictExtractor(SPACE, **SMALL_ENCODER)
    with pytest.raises(ValueError, match="e2e"):
        e2e({"image": th.zeros(2, 8), "proprio": th.zeros(2, 5)})


def test_hilp_value_loss_by_hand():
    # E = 1 representation, B = 2, d = 2
    phi_s = th.tensor([[[0.0, 0.0], [1.0, 0.0]]], requires_grad=True)
    phi_g = th.tensor([[[3.0, 4.0], [1.0, 0.0]]])
    target_s = th.tensor([[[0.0, 0.0], [1.0, 0.0]]])
    target_next = th.tensor([[[0.0, 4.0], [2.0, 0.0]]])
    target_g = th.tensor([[[3.0, 4.0], [1.0, 0.0]]])
    successes = th.tensor([0.0, 1.0])
    gamma, expectile = 0.5, 0.9
    # sample 0: V(s, g) = -5, V_t(s', g) = -3, q = -1 + 0.5 * -3 = -2.5, adv = -2.5 - (-5) > 0 -> weight 0.9
    # sample 1: s == g: V = -sqrt(1e-6) = -1e-3, r = 0, mask = 0 -> q = 0, adv = 0 - (-1e-3) > 0 -> weight 0.9
    expected = (0.9 * (-2.5 + 5.0) ** 2 + 0.9 * (0.0 + 1e-3) ** 2) / 2
    loss = hilp_value_loss(phi_s, phi_g, target_s, target_next, target_g, successes, gamma, expectile)
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    loss.backward()
    assert phi_s.grad is not None and phi_s.grad.abs().sum() > 0
    # a negative advantage gets the weight 1 - expectile; the ensemble losses add up
    far_next = th.tensor([[[30.0, 40.0], [2.0, 0.0]]])
    low = hilp_value_loss(phi_s, phi_g, target_s, far_next, target_g, successes, gamma, expectile)
    q = -1 + 0.5 * hilbert_value(far_next[0, 0], target_g[0, 0]).item()
    assert low.item() == pytest.approx((0.1 * (q + 5.0) ** 2 + 0.9 * 1e-6) / 2, rel=1e-5)
    twice = hilp_value_loss(
        *(t.expand(2, -1, -1) for t in (phi_s, phi_g, target_s, target_next, target_g)), successes, gamma, expectile
    )
    assert twice.item() == pytest.approx(2 * expected, rel=1e-5)


def moving_square_dataset(n_episodes: int = 4, length: int = 12, size: int = 32) -> DemoDataset:
    """Channel-last images of a white square moving at a constant velocity (a different one per episode)."""
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(n_episodes):
        start, velocity = rng.integers(2, 8, size=2), rng.integers(1, 3, size=2)
        frames = np.zeros((length + 1, size, size, 3), dtype=np.uint8)
        for t in range(length + 1):
            y, x = np.clip(start + velocity * t, 0, size - 4)
            frames[t, y : y + 4, x : x + 4] = 255
        episodes.append(
            Episode(
                {"image": frames[:-1]},
                {"image": frames[1:]},
                np.zeros((length, 2), np.float32),
                np.zeros(length, np.float32),
                np.zeros(length, bool),
            )
        )
    return DemoDataset(episodes)


def test_hilp_goal_sampling():
    index = FrameIndex.from_dataset(moving_square_dataset(n_episodes=2, length=5), "image")
    assert index.frames.shape == (12, 3, 32, 32)  # channel-first, each episode's final frame included
    np.testing.assert_array_equal(index.starts, [0, 1, 2, 3, 4, 6, 7, 8, 9, 10])
    states, next_states, goals, successes = index.sample(2000, np.random.default_rng(0), 0.9, p_trajectory_goal=1.0)
    ends = np.where(states < 6, 5, 11)
    assert (goals > states).all() and (goals <= ends).all()  # future frames of the same episode
    np.testing.assert_array_equal(next_states, states + 1)
    assert successes.sum() == 0


def test_hilp_pretraining_lowers_its_loss(tmp_path):
    write_robomimic_hdf5(tmp_path / "demos.hdf5", moving_square_dataset())
    argv = ["--demos", str(tmp_path / "demos.hdf5"), "--out", str(tmp_path / "hilp.pt"), "--steps", "60"]
    argv += [
        "--batch-size",
        "32",
        "--gamma",
        "0.9",
        "--lr",
        "1e-3",
        "--channels",
        "8",
        "--hidden-dim",
        "32",
        "--latent-dim",
        "8",
    ]
    metadata = pretrain_main(argv)
    # measured: the mean loss of the first 6 steps is 5-10x that of the last 6 (3 seeds)
    assert metadata["final_loss"] < 0.5 * metadata["first_loss"]
    encoder = load_encoder(tmp_path / "hilp.pt", image_shape=(3, 32, 32))
    assert encoder.latent_dim == 8
    # the checkpoint is what a frozen extractor loads
    space = spaces.Dict({"image": spaces.Box(0, 255, (32, 32, 3), np.uint8)})
    extractor = ImageDictExtractor(space, encoder_mode="frozen", encoder_checkpoint=tmp_path / "hilp.pt")
    images = th.as_tensor(moving_square_dataset().episodes[0].observations["image"][:3]).float()
    assert th.allclose(extractor({"image": images}), encoder(images.permute(0, 3, 1, 2) / 255.0), atol=1e-6)


def test_encode_images_returns_float32_under_bf16_autocast():
    extractor = ImageDictExtractor(SPACE, encoder_mode="random", **SMALL_ENCODER)
    images = np.zeros((3, 3, 64, 64), np.uint8)
    with th.autocast("cpu", dtype=th.bfloat16):
        latents = extractor.encode_images("image", images)
    assert latents.dtype == np.float32 and latents.shape == (3, 8)
    np.testing.assert_allclose(latents, extractor.encode_images("image", images), rtol=0.05, atol=0.02)


@pytest.mark.parametrize("mixed_precision", [None, "bf16"])
def test_frozen_encoder_follows_mixed_precision(mixed_precision):
    """A frozen encoder (and so the latent cache's encoding) runs under the policy's autocast; a trained one does not."""
    policy_kwargs = image_policy_kwargs(
        "random", actor_arch=(16,), critic_arch=(16, 16), mixed_precision=mixed_precision, **SMALL_ENCODER
    )
    model = SimplifiedQ("MultiInputPolicy", DictImageEnv(), policy_kwargs=policy_kwargs, seed=0)
    extractor = model.policy.latent_encoder()
    expected = th.bfloat16 if mixed_precision else None
    assert extractor.autocast_dtype == model.actor.features_extractor.autocast_dtype == expected
    images = np.random.default_rng(0).integers(0, 256, (4, 3, 64, 64), dtype=np.uint8)
    latents = extractor.encode_images("image", images)
    extractor.autocast_dtype = None
    reference = extractor.encode_images("image", images)
    assert latents.dtype == np.float32
    if mixed_precision:  # bfloat16 arithmetic: close to float32, not equal
        np.testing.assert_allclose(latents, reference, rtol=0.05, atol=0.02)
        assert not np.array_equal(latents, reference)
    else:
        np.testing.assert_array_equal(latents, reference)
    e2e = image_policy_kwargs("e2e", actor_arch=(16,), critic_arch=(16, 16), mixed_precision=mixed_precision, **SMALL_ENCODER)
    trained = SimplifiedQ("MultiInputPolicy", DictImageEnv(), policy_kwargs=e2e, seed=0)
    assert trained.critic.features_extractor.autocast_dtype is None


def test_encoder_runs_channels_last_with_the_values_of_the_standard_layout():
    """The convolutions keep their weights channels-last (oneDNN's fast layout); outputs and state dict are unchanged."""
    th.manual_seed(0)
    encoder = ImageEncoder((3, 64, 64), **SMALL_ENCODER)
    assert encoder.cnn[0].weight.is_contiguous(memory_format=th.channels_last)
    standard = ImageEncoder((3, 64, 64), **SMALL_ENCODER).to(memory_format=th.contiguous_format)
    standard.load_state_dict(encoder.state_dict())
    assert standard.cnn[0].weight.is_contiguous() and not standard.cnn[0].weight.is_contiguous(memory_format=th.channels_last)
    images = th.rand(4, 3, 64, 64)
    with th.no_grad():
        reference = standard.mlp(standard.cnn(images))  # the standard layout end to end
        th.testing.assert_close(encoder(images), reference, rtol=1e-5, atol=1e-6)
        th.testing.assert_close(encoder(images.contiguous(memory_format=th.channels_last)), reference, rtol=1e-5, atol=1e-6)


def test_low_precision_encoder_is_autocast_without_weight_casts(monkeypatch):
    """
    The bf16 copy of a frozen encoder gives autocast's latents bit for bit (with the unfused convolutions: the fused
    ones round differently, see below) and follows changes of the weights.
    """
    monkeypatch.setattr(extractors, "_FUSED_CONVOLUTION_DTYPES", ())
    extractor = ImageDictExtractor(SPACE, encoder_mode="random", **SMALL_ENCODER)
    with pytest.raises(ValueError, match="low-precision"):
        extractor.low_precision_encoder("image")
    extractor.autocast_dtype = th.bfloat16
    images = th.as_tensor(np.random.default_rng(0).integers(0, 256, (5, 3, 64, 64), dtype=np.uint8))
    low = extractor.low_precision_encoder("image")
    assert all(p.dtype == th.bfloat16 for p in low.parameters())
    assert all(p.dtype == th.float32 for p in extractor.parameters())  # the extractor's own weights stay float32
    assert set(extractor.state_dict()) == set(ImageDictExtractor(SPACE, encoder_mode="random", **SMALL_ENCODER).state_dict())
    with th.no_grad(), th.autocast("cpu", dtype=th.bfloat16):
        expected = extractor.encoders["image"](images.float() / 255.0).float()
    th.testing.assert_close(extractor._encode("image", images), expected, rtol=0, atol=0)
    assert extractor.low_precision_encoder("image") is low  # cached while the weights stay as they are
    other = ImageDictExtractor(SPACE, encoder_mode="random", encoder_seed=1, **SMALL_ENCODER)
    extractor.load_state_dict(other.state_dict())  # e.g. SB3's load(): the copy follows the new weights
    with th.no_grad(), th.autocast("cpu", dtype=th.bfloat16):
        expected = extractor.encoders["image"](images.float() / 255.0).float()
    assert extractor.low_precision_encoder("image") is not low
    th.testing.assert_close(extractor._encode("image", images), expected, rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [th.float32, th.bfloat16])
def test_fused_convolutions_give_the_encoders_latents(dtype):
    """
    Without gradients on CPU the encoder runs oneDNN's fused convolutions (ReLU and residual add in the convolution's
    pass): float32 gives the unfused latents up to float rounding, bfloat16 within its rounding (a few 1e-3 here, where
    the latents are about 0.1); with gradients, under autocast, in another dtype or for a small batch it keeps the
    unfused modules.
    """
    if dtype not in extractors._FUSED_CONVOLUTION_DTYPES:
        pytest.skip(f"oneDNN's fused convolutions do not run {dtype} here")
    th.manual_seed(0)
    encoder = copy.deepcopy(ImageEncoder((3, 64, 64))).to(dtype)
    images = th.rand(extractors.FUSED_CONVOLUTION_MIN_BATCH, 3, 64, 64).to(dtype)
    with th.no_grad():
        assert extractors._fused_inference(images.contiguous(memory_format=th.channels_last), encoder.cnn[0].weight)
        fused = encoder(images).float()
        unfused = encoder.mlp(encoder.cnn(images.contiguous(memory_format=th.channels_last))).float()
        float_reference = copy.deepcopy(encoder).float()(images.float()) if dtype != th.float32 else unfused
    tolerance = dict(rtol=1e-5, atol=1e-6) if dtype == th.float32 else dict(rtol=0, atol=5e-3)
    th.testing.assert_close(fused, unfused, **tolerance)
    if dtype == th.bfloat16:  # (no further from float32 than the unfused bf16 latents)
        assert (fused - float_reference).abs().max() <= 1.5 * (unfused - float_reference).abs().max()
    weight = encoder.cnn[0].weight
    assert not extractors._fused_inference(images.contiguous(memory_format=th.channels_last), weight)  # gradients
    with th.no_grad():
        with th.autocast("cpu", dtype=th.bfloat16):
            assert not extractors._fused_inference(images, weight)
        other = th.float64 if dtype == th.float32 else th.float32
        assert not extractors._fused_inference(images.to(other), weight)
        assert not extractors._fused_inference(images[:-1].contiguous(memory_format=th.channels_last), weight)
    trained = encoder(images)  # the unfused modules, with a graph
    assert trained.requires_grad
    th.testing.assert_close(trained.detach().float(), unfused)


def test_hilp_pretraining_resumes_where_it_stopped(tmp_path, monkeypatch):
    """A run stopped after its first saved state and resumed gives the encoder of the uninterrupted run."""
    import scripts.pretrain_encoder as pretrain_script

    demos = tmp_path / "demos.hdf5"
    write_robomimic_hdf5(demos, moving_square_dataset())
    common = ["--demos", str(demos), "--steps", "6", "--batch-size", "8", "--checkpoint-every", "3", "--threads", "1"]
    common += ["--channels", "8", "--hidden-dim", "32", "--latent-dim", "8"]
    pretrain_main([*common, "--out", str(tmp_path / "whole.pt")])

    calls = {"n": 0}
    original = pretrain_script.HilpTrainer.train

    def stopping_train(self, steps):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # the run is killed after its state at step 3 was written
        return original(self, steps)

    monkeypatch.setattr(pretrain_script.HilpTrainer, "train", stopping_train)
    out = tmp_path / "resumed.pt"
    with pytest.raises(KeyboardInterrupt):
        pretrain_main([*common, "--out", str(out), "--snapshots", "3"])
    assert (tmp_path / "resumed.pt.state").exists() and not out.exists()
    assert th.load(tmp_path / "resumed_3.pt", weights_only=True)["metadata"]["steps"] == 3
    monkeypatch.setattr(pretrain_script.HilpTrainer, "train", original)
    with pytest.raises(ValueError, match="other settings"):
        pretrain_main([*common[:4], "--batch-size", "4", *common[6:], "--out", str(out), "--resume"])
    metadata = pretrain_main([*common, "--out", str(out), "--resume"])
    assert metadata["steps"] == 6 and (tmp_path / "resumed.pt.state").exists()  # kept: a longer run can continue
    whole = load_encoder(tmp_path / "whole.pt").state_dict()
    resumed = load_encoder(out).state_dict()
    assert all(th.equal(whole[key], resumed[key]) for key in whole)

    # a finished run continued to more steps is the run that went there at once
    longer = [*common[:2], "--steps", "9", *common[4:]]
    pretrain_main([*longer, "--out", str(tmp_path / "nine.pt")])
    assert pretrain_main([*longer, "--out", str(out), "--resume"])["steps"] == 9
    nine = load_encoder(tmp_path / "nine.pt").state_dict()
    extended = load_encoder(out).state_dict()
    assert all(th.equal(nine[key], extended[key]) for key in nine)


def test_encoder_manifest_checks_checksum_and_configuration(tmp_path):
    """A checkpoint with a manifest loads only as written: a changed byte or another configuration is a named error."""
    from sb3_simplified_q.common.extractors import manifest_path, save_encoder, write_manifest

    path = tmp_path / "enc.pt"
    save_encoder(path, ImageEncoder((3, 16, 16), channels=(4,), hidden_dim=8, latent_dim=4), {"steps": 0})
    manifest = write_manifest(path, command="python scripts/pretrain_encoder.py ...", demo_seed=0)
    assert manifest["config"]["channels"] == [4] and len(manifest["sha256"]) == 64
    assert load_encoder(path).latent_dim == 4
    text = manifest_path(path).read_text()
    manifest_path(path).write_text(text.replace('"latent_dim": 4', '"latent_dim": 5'))
    with pytest.raises(ValueError, match="configuration"):
        load_encoder(path)
    manifest_path(path).write_text(text)
    with open(path, "ab") as file:
        file.write(b"\0")
    with pytest.raises(ValueError, match="SHA-256"):
        load_encoder(path)
    with pytest.raises(FileNotFoundError, match="No shipped encoder 'missing'"):
        load_encoder("shipped:missing")


def test_shipped_encoders_load_and_match_their_manifests():
    """Every encoder the package ships loads by its name (checked against its manifest) and says how it was made."""
    import json

    from sb3_simplified_q import encoders

    names = encoders.shipped_encoders()
    assert encoders.VACUUM_GRASP in names
    for name in names:
        encoder = load_encoder(f"shipped:{name}")
        manifest = json.loads(encoders.shipped_encoder_path(name).with_suffix(".json").read_text())
        assert manifest["command"].startswith("python scripts/pretrain_encoder.py")
        assert manifest["config"]["latent_dim"] == encoder.latent_dim and "demo_seed" in manifest
