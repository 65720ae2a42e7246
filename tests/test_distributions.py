"""The squashed Gaussian's log-probability from its noise, against SB3's distribution and by hand."""

import math

import pytest
import torch as th
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.sac.policies import Actor

from sb3_simplified_q import SimplifiedQ
from sb3_simplified_q.common.distributions import squashed_gaussian_log_prob
from sb3_simplified_q.simplified_q.policies import SquashedGaussianActor
from tests.conftest import ChainEnv


def test_log_prob_by_hand():
    """One dimension: log N(u; m, s) - log(1 - tanh(u)**2 + eps), written out."""
    noise, log_std, mean = th.tensor([[0.3]]), th.tensor([[-0.5]]), th.tensor([[0.2]])
    std = math.exp(-0.5)
    u = 0.2 + std * 0.3
    expected = -0.5 * 0.3**2 - math.log(std) - 0.5 * math.log(2 * math.pi) - math.log(1 - math.tanh(u) ** 2 + 1e-6)
    found = squashed_gaussian_log_prob(noise, log_std, th.tanh(mean + log_std.exp() * noise))
    assert found.shape == (1,)
    assert found.item() == pytest.approx(expected, rel=1e-6)


def test_log_prob_and_its_gradient_equal_sb3s():
    """The same value as SB3's ``log_prob`` at the same sample, and the same gradients of mean and log-std."""
    th.manual_seed(0)
    mean = th.randn(64, 3, dtype=th.float64, requires_grad=True)
    log_std = (th.rand(64, 3, dtype=th.float64) * 3 - 2).requires_grad_()
    noise = th.randn(64, 3, dtype=th.float64)
    dist = SquashedDiagGaussianDistribution(3).proba_distribution(mean, log_std)
    gaussian = mean + log_std.exp() * noise
    actions = th.tanh(gaussian)
    sb3 = dist.log_prob(actions, gaussian)
    ours = squashed_gaussian_log_prob(noise, log_std, actions)
    th.testing.assert_close(ours, sb3)
    weights = th.randn(64, dtype=th.float64)
    sb3_grads = th.autograd.grad((sb3 * weights).sum(), (mean, log_std), retain_graph=True)
    for a, b in zip(sb3_grads, th.autograd.grad((ours * weights).sum(), (mean, log_std))):
        th.testing.assert_close(a, b)


def test_actor_gives_sb3s_actions_and_log_probs():
    """``SquashedGaussianActor.action_log_prob`` against SB3's ``Actor`` with the same weights and seed, and the mode."""
    model = SimplifiedQ("MlpPolicy", ChainEnv(n_states=4, action_dim=2), policy_kwargs=dict(net_arch=[16, 16]), seed=0)
    actor = model.actor
    assert isinstance(actor, SquashedGaussianActor)
    obs = th.rand(32, 4)
    th.manual_seed(1)
    actions, log_prob = actor.action_log_prob(obs)
    mode = actor.action_dist.get_actions(deterministic=True)
    th.manual_seed(1)
    sb3_actions, sb3_log_prob = Actor.action_log_prob(actor, obs)
    th.testing.assert_close(actions, sb3_actions, rtol=0, atol=0)
    th.testing.assert_close(log_prob, sb3_log_prob, rtol=1e-5, atol=1e-5)
    th.testing.assert_close(mode, actor.action_dist.get_actions(deterministic=True))
    th.testing.assert_close(mode, actor(obs, deterministic=True))
    params = [p for p in actor.parameters() if p.requires_grad]
    grads = th.autograd.grad((log_prob + actions.sum(-1)).sum(), params)
    sb3_grads = th.autograd.grad((sb3_log_prob + sb3_actions.sum(-1)).sum(), params)
    for a, b in zip(grads, sb3_grads):
        th.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_actor_with_gsde_takes_sb3s_path():
    model = SimplifiedQ(
        "MlpPolicy", ChainEnv(n_states=4, action_dim=2), policy_kwargs=dict(net_arch=[16, 16]), use_sde=True, seed=0
    )
    obs = th.rand(8, 4)
    th.manual_seed(2)
    actions, log_prob = model.actor.action_log_prob(obs)
    th.manual_seed(2)
    sb3_actions, sb3_log_prob = Actor.action_log_prob(model.actor, obs)
    th.testing.assert_close(actions, sb3_actions)
    th.testing.assert_close(log_prob, sb3_log_prob)
