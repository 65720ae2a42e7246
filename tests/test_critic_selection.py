"""CriticSelectedPolicy: the best of the sampled actions (and the deterministic one) by the critics' minimum."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_simplified_q import BC, SimplifiedQ
from sb3_simplified_q.common.evaluation import CriticSelectedPolicy, evaluate_policy_success
from sb3_simplified_q.data.datasets import record_episodes


@pytest.fixture(scope="module")
def model() -> SimplifiedQ:
    env = gym.make("Pendulum-v1", max_episode_steps=20)
    demos, _ = record_episodes(env, lambda obs: np.array([0.5], dtype=np.float32), 2, only_success=False)
    model = SimplifiedQ("MlpPolicy", env, demos=demos, batch_size=16, policy_kwargs=dict(net_arch=[16]), seed=0)
    model.learn_offline(5)
    return model


def test_selects_the_highest_scored_candidate(model, monkeypatch):
    """With critics that prefer actions near 0.9 (in [-1, 1] units), the chosen action is the candidate closest to it,
    and the deterministic action is among the candidates."""
    target = 0.9

    def q_and_features(embedding: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        q = -((actions - target) ** 2).sum(dim=-1)
        return th.stack([q, q + 0.5]), th.stack([actions, actions])

    monkeypatch.setattr(model.critic, "q_and_features", q_and_features)
    selector = CriticSelectedPolicy(model, n_samples=16)
    obs = np.array([1.0, 0.0, 0.0], dtype=np.float32)
    th.manual_seed(0)
    actions, scores = selector.scored_candidates(obs)
    assert actions.shape == (17, 1) and scores.shape == (17,)
    mode = model.policy.actor(model.policy.obs_to_tensor(obs)[0], deterministic=True)
    assert th.allclose(actions[0], mode[0])  # the deterministic action first
    np.testing.assert_allclose(scores.numpy(), -((actions[:, 0] - target) ** 2).numpy(), rtol=1e-6)  # the minimum
    th.manual_seed(0)
    chosen = selector(obs)  # in the env's units: Pendulum's torque in [-2, 2]
    best = actions[(actions[:, 0] - target).abs().argmin(), 0].item()
    assert chosen.shape == (1,) and chosen[0] == pytest.approx(2.0 * best, rel=1e-5)
    assert len(set(actions[1:, 0].tolist())) > 1  # sampled, not 16 copies of one action


def test_rolls_out_and_checks_its_arguments(model):
    result = evaluate_policy_success(CriticSelectedPolicy(model, n_samples=4), gym.make("Pendulum-v1", max_episode_steps=5), 2)
    assert result["n_episodes"] == 2 and all(length == 5 for length in result["lengths"])
    with pytest.raises(ValueError, match="n_samples"):
        CriticSelectedPolicy(model, n_samples=0)
    env = gym.make("Pendulum-v1", max_episode_steps=20)
    demos, _ = record_episodes(env, lambda obs: np.array([0.5], dtype=np.float32), 1, only_success=False)
    with pytest.raises(ValueError, match="with a critic"):
        CriticSelectedPolicy(BC("MlpPolicy", env, demos=demos))
