"""The averaged actor (``actor_ema_tau``): its update rule, what acts with it, save / load, BC, async publishing."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_simplified_q import BC, SimplifiedQ
from sb3_simplified_q.common.async_learning import AsyncRunner
from tests.conftest import ChainEnv, chain_demos
from tests.test_async import make as make_async

KWARGS = dict(
    learning_rate=1e-2,
    batch_size=8,
    learning_starts=0,
    train_freq=(1, "episode"),
    gradient_steps=4,
    policy_kwargs=dict(net_arch=[8]),
    seed=0,
    device="cpu",
)


def chain_model(algo=SimplifiedQ, **kwargs):
    env = ChainEnv(n_states=4, horizon=6)
    extra = {} if algo is BC else {"offline_gradient_steps": 10}
    bc_keys = ("learning_rate", "batch_size", "policy_kwargs", "seed", "device")
    base = {key: KWARGS[key] for key in bc_keys} if algo is BC else KWARGS
    return algo("MlpPolicy", env, demos=chain_demos(env, 3), **{**base, **extra, **kwargs})


def flat(module: th.nn.Module) -> th.Tensor:
    return th.cat([param.detach().flatten() for param in module.parameters()])


def test_update_moves_the_average_by_tau_towards_the_actor():
    """ema <- ema + tau (actor - ema): n updates towards a fixed actor leave (1 - tau)^n of the gap (by hand)."""
    policy = chain_model(actor_ema_tau=0.25).policy
    with th.no_grad():
        for param in policy.actor.parameters():
            param.fill_(1.0)
        for param in policy.ema_actor.parameters():
            param.fill_(-1.0)
    for _ in range(3):
        policy.update_ema_actor(0.25)
    # the gap 2 shrinks to 2 * 0.75^3 = 0.84375: ema = 1 - 0.84375
    assert th.allclose(flat(policy.ema_actor), th.full_like(flat(policy.ema_actor), 0.15625))
    assert th.equal(flat(policy.actor), th.ones_like(flat(policy.actor)))  # the trained actor untouched
    assert not any(param.requires_grad for param in policy.ema_actor.parameters())
    assert not hasattr(policy.ema_actor, "optimizer")


def test_frozen_parameters_are_not_averaged():
    policy = chain_model(actor_ema_tau=0.5).policy
    frozen_actor, frozen_ema = next(policy.actor.parameters()), next(policy.ema_actor.parameters())
    frozen_actor.requires_grad_(False)
    policy._ema_pairs = None  # (the pairs are collected at the first update)
    with th.no_grad():
        frozen_actor.add_(1.0)
    before = frozen_ema.detach().clone()
    policy.update_ema_actor(0.5)
    assert th.equal(frozen_ema, before)


@pytest.mark.parametrize("algo", [SimplifiedQ, BC])
def test_the_policy_acts_with_the_average_and_it_is_saved(algo, tmp_path):
    model = chain_model(algo, actor_ema_tau=0.1)
    assert th.equal(flat(model.policy.actor), flat(model.policy.ema_actor))  # a copy at the start
    model.learn(12)
    actor, average = model.policy.actor, model.policy.ema_actor
    assert not th.allclose(flat(actor), flat(average))  # a tenth of each step: it lags the trained actor
    obs = np.stack([model.env.envs[0].unwrapped.obs(i) for i in range(4)])
    with th.no_grad():
        expected = average(th.as_tensor(obs), deterministic=True).numpy()
        trained = actor(th.as_tensor(obs), deterministic=True).numpy()
    action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(action, expected, atol=1e-6)
    assert not np.allclose(action, trained)
    model.save(tmp_path / "model.zip")
    loaded = algo.load(tmp_path / "model.zip", device="cpu")
    assert loaded.actor_ema_tau == 0.1 and th.equal(flat(loaded.policy.ema_actor), flat(average))
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], action, atol=1e-6)


@pytest.mark.parametrize("algo", [SimplifiedQ, BC])
def test_rate_one_follows_the_actor_and_none_keeps_no_copy(algo):
    model = chain_model(algo, actor_ema_tau=1.0)
    model.learn(12)
    assert th.allclose(flat(model.policy.actor), flat(model.policy.ema_actor))
    off = chain_model(algo)
    assert off.actor_ema_tau is None and off.policy.ema_actor is None and off.policy.acting_actor is off.policy.actor


@pytest.mark.parametrize("algo", [SimplifiedQ, BC])
def test_set_actor_ema_on_a_loaded_model(algo, tmp_path):
    """A model trained without the average gets one later (a loaded offline checkpoint before its online phase): it
    starts as a copy of the actor, moves by the new rate, is saved, and turned off the policy acts with the actor."""
    model = chain_model(algo)
    model.learn(12)
    model.save(tmp_path / "offline.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = algo.load(tmp_path / "offline.zip", env=model.env, device="cpu")
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    assert loaded.policy.ema_actor is None
    loaded.set_actor_ema(0.1)
    assert loaded.actor_ema_tau == 0.1 and th.equal(flat(loaded.policy.ema_actor), flat(loaded.policy.actor))
    start = flat(loaded.policy.actor).clone()
    loaded.learn(12, reset_num_timesteps=False)
    actor, average = flat(loaded.policy.actor), flat(loaded.policy.ema_actor)
    assert not th.allclose(actor, start) and not th.allclose(average, actor)  # trained, and the average lags it
    loaded.set_actor_ema(0.5)  # a new rate keeps the average it has
    assert loaded.actor_ema_tau == 0.5 and th.equal(flat(loaded.policy.ema_actor), average)
    loaded.save(tmp_path / "online.zip")
    again = algo.load(tmp_path / "online.zip", device="cpu")
    assert again.actor_ema_tau == 0.5 and th.equal(flat(again.policy.ema_actor), average)
    again.set_actor_ema(None)
    assert again.actor_ema_tau is None and again.policy.acting_actor is again.policy.actor
    with pytest.raises(ValueError, match="actor_ema_tau"):
        again.set_actor_ema(0.0)


@pytest.mark.parametrize("tau", [0.0, -0.1, 1.5])
def test_rate_outside_zero_one_is_refused(tau):
    with pytest.raises(ValueError, match="actor_ema_tau"):
        chain_model(actor_ema_tau=tau)
    with pytest.raises(ValueError, match="actor_ema_tau"):
        chain_model(BC, actor_ema_tau=tau)


def test_actor_ema_in_policy_kwargs_is_refused():
    with pytest.raises(ValueError, match="actor_ema_tau"):
        chain_model(policy_kwargs={"net_arch": [8], "actor_ema": True})


def test_async_learning_publishes_the_average():
    """The acting copy of an asynchronous learn() gets the averaged actor, so it acts as predict() would."""
    model = make_async(actor_ema_tau=0.2)
    model.learn(40)  # an asynchronous run: the trained actor and its average now differ
    assert not th.allclose(flat(model.policy.actor), flat(model.policy.ema_actor))
    runner = AsyncRunner(model, utd=1.0, max_lag=None, publish_interval=5)
    with th.no_grad():
        for param in runner.acting_policy.parameters():
            param.zero_()
    runner.publish()
    assert th.equal(flat(runner.acting_policy.ema_actor), flat(model.policy.ema_actor))
    assert runner.acting_policy.acting_actor is runner.acting_policy.ema_actor


def test_image_agent_with_the_latent_cache_acts_with_the_average():
    """The frozen-encoder image agent: the average keeps the encoder as it is (not trained, not averaged) and predict()
    on raw images runs the averaged heads."""
    from sb3_simplified_q.common.extractors import image_policy_kwargs
    from sb3_simplified_q.data.datasets import DemoDataset
    from sb3_simplified_q.data.latent_cache import LatentCacheReplayBuffer
    from tests.conftest import DictImageEnv
    from tests.test_latent_cache import SMALL_ENCODER, episode

    model = SimplifiedQ(
        "MultiInputPolicy",
        DictImageEnv(),
        batch_size=8,
        gradient_steps=2,
        demos=DemoDataset([episode(10, 0, seed=1)]),
        offline_gradient_steps=6,
        policy_kwargs=image_policy_kwargs("random", actor_arch=(16,), critic_arch=(16,), **SMALL_ENCODER),
        replay_buffer_class=LatentCacheReplayBuffer,
        actor_ema_tau=0.3,
        seed=0,
        device="cpu",
    )
    model.learn(12)
    actor, average = model.policy.actor, model.policy.ema_actor
    encoder = {name: param for name, param in average.named_parameters() if name.startswith("features_extractor")}
    assert encoder and all(
        th.equal(param, dict(actor.named_parameters())[name]) for name, param in encoder.items()
    )  # the frozen encoder: the same weights in both
    assert not th.allclose(flat(average.latent_pi), flat(actor.latent_pi))
    obs = model.env.reset()
    with th.no_grad():
        expected = average(model.policy.obs_to_tensor(obs)[0], deterministic=True).numpy()
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], model.policy.unscale_action(expected), atol=1e-6)
