"""The released code's CQL form (``cql_mode="robomimic"``), its Lagrange multiplier, and the actor's BC term."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.data.datasets import DemoDataset, Episode


def make_model(**kwargs) -> SimplifiedQ:
    defaults = dict(batch_size=16, seed=0, cql_alpha=1.0, ntk_coef=0.0, n_steps=1, ent_coef=0.1)
    return SimplifiedQ("MlpPolicy", "Pendulum-v1", **{**defaults, **kwargs})


def state_dependent_demos(n_episodes: int = 4, length: int = 25, seed: int = 0) -> DemoDataset:
    """Demos on Pendulum's observation space whose action is a function of the observation: a = 2 * obs[0]."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        obs = rng.uniform(-1, 1, size=(length + 1, 3)).astype(np.float32)
        actions = (2.0 * obs[:-1, :1]).astype(np.float32)  # Pendulum's torque range is [-2, 2]
        episodes.append(
            Episode(
                observations={"obs": obs[:-1]},
                actions=actions,
                rewards=np.zeros(length, dtype=np.float32),
                next_observations={"obs": obs[1:]},
                dones=np.zeros(length, dtype=np.float32),
            )
        )
    return DemoDataset(episodes)


def test_policy_proposals_are_samples_of_the_actor_with_their_log_probs():
    model = make_model(cql_mode="robomimic", cql_n_actions=5)
    obs = th.rand(7, 3)
    next_obs = th.rand(7, 3)
    th.manual_seed(0)
    actions, log_probs = model._sample_policy(obs, next_obs)
    assert actions.shape == (10, 7, 1) and log_probs.shape == (10, 7)
    assert actions.abs().max() <= 1.0
    # each sample's log-probability is the actor's for that action at its state (s for the first 5, s' for the rest)
    for k, states in ((0, obs), (7, next_obs)):
        mean, log_std, _ = model.actor.get_action_dist_params(states)
        dist = model.actor.action_dist.proba_distribution(mean, log_std)
        expected = dist.log_prob(actions[k if k < 5 else 5 + (k - 7)])
        assert th.allclose(log_probs[k if k < 5 else 5 + (k - 7)], expected, atol=1e-4)
    # the samples differ between draws of one state (K independent samples, not one repeated)
    assert actions[:5, 0].std() > 0


@pytest.mark.parametrize("penalty, direction", [(10.0, 1.0), (1.0, -1.0)])
def test_lagrange_multiplier_moves_toward_the_gap(penalty, direction):
    model = make_model(cql_mode="robomimic", cql_target_gap=5.0, cql_weight_lr=1e-3, cql_alpha=1.0)
    before = model._update_cql_weight(th.tensor(penalty))
    assert before.item() == pytest.approx(1.0)  # starts at exp(0)
    # Adam's first step moves the log-multiplier by exactly lr, upward while alpha * penalty > gap
    assert model.log_cql_weight.item() == pytest.approx(direction * 1e-3, rel=1e-4)


def test_lagrange_multiplier_second_step_and_clip_by_hand():
    """Adam's second step depends on the ratio of the two gradients, d(loss)/d(log w) = -w (alpha * penalty - gap)."""
    lr, alpha, gap = 1e-2, 2.0, 5.0
    model = make_model(cql_mode="robomimic", cql_target_gap=gap, cql_weight_lr=lr, cql_alpha=alpha)
    penalties = (4.0, 3.0)  # alpha * penalty - gap = 3, then 1
    log_w, m, v = 0.0, 0.0, 0.0
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    for t, penalty in enumerate(penalties, start=1):
        returned = model._update_cql_weight(th.tensor(penalty))
        assert returned.item() == pytest.approx(np.exp(log_w), rel=1e-6)  # the multiplier before the step
        grad = -np.exp(log_w) * (alpha * penalty - gap)
        m, v = beta1 * m + (1 - beta1) * grad, beta2 * v + (1 - beta2) * grad**2
        log_w -= lr * (m / (1 - beta1**t)) / (np.sqrt(v / (1 - beta2**t)) + eps)
        assert model.log_cql_weight.item() == pytest.approx(log_w, rel=1e-5)
    # the returned multiplier is clipped to [0, 1e6]
    with th.no_grad():
        model.log_cql_weight.fill_(20.0)
    assert model._update_cql_weight(th.tensor(4.0)).item() == 1e6


def test_robomimic_mode_trains_and_logs_its_multiplier():
    model = make_model(cql_mode="robomimic", cql_n_actions=3, cql_target_gap=5.0, learning_starts=0)
    model.learn(200)
    stats = model.logger.name_to_value
    assert np.isfinite(stats["train/cql_loss"]) and stats["train/cql_weight"] != 1.0


def test_bad_cql_arguments():
    with pytest.raises(ValueError, match="cql_target_gap"):
        make_model(cql_alpha=0.0, cql_target_gap=5.0)
    with pytest.raises(ValueError, match="use_sde"):
        make_model(cql_mode="robomimic", use_sde=True)
    with pytest.raises(ValueError, match="non-negative"):
        make_model(actor_bc_coef=-1.0)


@pytest.mark.parametrize("scale", ["q", "grad"])
def test_actor_bc_term_learns_a_state_dependent_demo_action(scale):
    """
    Zero rewards and no CQL give the critic no reason to prefer the demos' a = 2 obs[0], so the actor learns it
    through the BC term. Demo-action MSE in [-1, 1] units after 400 offline steps, measured on seeds 0, 1, 2:
    0.037 / 0.26 / 0.34 without the term; with ``actor_bc_coef=1`` scaled by ``mean|Q|`` 0.0012 / 0.0033 / 0.0098
    (ratios 29-81), scaled by the critic's slope ``mean||dQ/da||`` 0.017 / 0.071 / 0.096 (ratios 2.2-3.7: this
    critic is nearly flat, so the slope-scaled term is weak against the entropy term). The test asks, on seed 0, for
    an error below 0.03 and at least 3 times lower than without the term (``"q"``), or at least 1.8 times lower
    (``"grad"``).
    """
    errors = {}
    for coef in (1.0, 0.0):
        model = make_model(
            demos=state_dependent_demos(), actor_bc_coef=coef, actor_bc_scale=scale, cql_alpha=0.0, learning_rate=3e-3
        )
        model.learn_offline(400)
        obs = th.rand(256, 3, generator=th.Generator().manual_seed(1)) * 2 - 1
        with th.no_grad():
            errors[coef] = ((model.actor(obs, deterministic=True) - obs[:, :1]) ** 2).mean().item()
    if scale == "q":
        assert errors[1.0] < 0.03 and errors[0.0] > 3 * errors[1.0], errors
    else:
        assert errors[0.0] > 1.8 * errors[1.0], errors


def test_actor_bc_term_needs_a_demo_store():
    from stable_baselines3.common.buffers import ReplayBuffer

    with pytest.raises(ValueError, match="demo store"):
        SimplifiedQ("MlpPolicy", gym.make("Pendulum-v1"), replay_buffer_class=ReplayBuffer, actor_bc_coef=1.0)
