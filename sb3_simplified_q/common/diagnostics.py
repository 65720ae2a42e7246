"""
The paper's diagnostics of a trained critic, as small functions on tensors and arrays:

- ``feature_dot_matrix``: ``min(Phi(s, a)^T Phi(s', a'), 1e4)`` over pairs of state-action pairs (the heat maps);
- ``critic_diagnostics``: Q-value and feature-dot statistics of a batch, against the maximum realisable return
  ``1 / (1 - gamma)`` of a reward in [0, 1];
- ``action_histograms``: the frequency of actions per action dimension.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch as th

from sb3_simplified_q.common.regularizers import feature_dot_abs_mean

#: The heat maps clip dot products at this value (the paper's figures)
DOT_CLIP = 1e4


def max_realisable_return(gamma: float, max_reward: float = 1.0) -> float:
    """
    The largest discounted return of rewards in ``[0, max_reward]``: ``max_reward / (1 - gamma)``.

    :param gamma: Discount factor in [0, 1)
    :param max_reward: Largest reward of one step
    :return: The bound that a calibrated Q-value never exceeds
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    return max_reward / (1.0 - gamma)


def feature_dot_matrix(phi_a: th.Tensor, phi_b: th.Tensor, clip: float = DOT_CLIP) -> th.Tensor:
    """
    Dot products of every pair of features, clipped from above: ``min(Phi_a[i]^T Phi_b[j], clip)``.

    :param phi_a: Features of shape ``(..., B, d)``
    :param phi_b: Features of shape ``(..., C, d)``
    :param clip: Upper bound of the entries
    :return: Matrix of shape ``(..., B, C)``
    """
    return (phi_a @ phi_b.transpose(-1, -2)).clamp(max=clip)


@contextlib.contextmanager
def _seeded_numpy(seed: int | None) -> Iterator[None]:
    """Run a block with NumPy's global generator seeded (the replay buffers sample with it), then restore it."""
    if seed is None:
        yield
        return
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def sample_state_actions(
    replay_buffer: Any, n: int = 512, seed: int | None = 0, offline: bool = False
) -> tuple[Any, th.Tensor]:
    """
    Draw ``n`` stored state-action pairs (without image augmentation) from a replay buffer.

    :param replay_buffer: An SB3 replay buffer, or a ``DemoReplayBuffer`` / ``DictDemoReplayBuffer``
    :param n: Number of pairs
    :param seed: Seed of the draw (``None``: NumPy's global generator as it is)
    :param offline: Draw from the demo store only (a demo buffer)
    :return: Observations (tensor or dict of tensors) and actions in [-1, 1], shape ``(n, action_dim)``
    """
    if replay_buffer.size() == 0:
        raise ValueError("The replay buffer is empty: no state-action pairs to draw")
    with _seeded_numpy(seed):
        if hasattr(replay_buffer, "add_demos"):
            flags = replay_buffer.augment_offline, replay_buffer.augment_online
            replay_buffer.augment_offline = replay_buffer.augment_online = False
            try:
                data = replay_buffer.sample(n, offline=offline)
            finally:
                replay_buffer.augment_offline, replay_buffer.augment_online = flags
        else:
            data = replay_buffer.sample(n)
    return data.observations, data.actions


@contextlib.contextmanager
def _eval_mode(module: th.nn.Module) -> Iterator[None]:
    """Evaluate a critic with its running statistics (batch renormalisation), then restore its mode."""
    training = module.training
    module.train(False)
    try:
        with th.no_grad():
            yield
    finally:
        module.train(training)


def critic_outputs(critic: Any, observations: Any, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """
    Q-values and penultimate features of every critic of a ``FeatureCritic``, in evaluation mode, without gradient.

    :param critic: The critic (``model.critic``)
    :param observations: Observations as the replay buffer gives them
    :param actions: Actions in [-1, 1]
    :return: Q-values ``(n_critics, B)`` and features ``(n_critics, B, d)``
    """
    with _eval_mode(critic):
        return critic.q_and_features(critic.embed(observations), actions)


def critic_diagnostics(critic: Any, observations: Any, actions: th.Tensor, gamma: float) -> dict[str, float]:
    """
    Statistics of a critic on a batch of state-action pairs: Q-values (of the first critic and the ensemble
    minimum) against the maximum realisable return, and the dot products of the first critic's features.

    :param critic: The critic (``model.critic``)
    :param observations: Observations as the replay buffer gives them
    :param actions: Actions in [-1, 1]
    :param gamma: Discount factor (gives the maximum realisable return ``1 / (1 - gamma)``)
    :return: ``q_mean``, ``q_min``, ``q_max``, ``max_return``, ``q_over_max_return`` (fraction of pairs whose
        ensemble-minimum Q exceeds it), ``feature_norm_mean``, ``feature_dot_mean`` (off-diagonal, absolute),
        ``feature_dot_max`` and ``feature_dot_clipped`` (fraction of off-diagonal entries at the clip)
    """
    q_values, phi = critic_outputs(critic, observations, actions)
    q_min = q_values.min(dim=0).values
    bound = max_realisable_return(gamma)
    phi0 = phi[0]
    dots = feature_dot_matrix(phi0, phi0)
    off_diagonal = ~th.eye(dots.shape[-1], dtype=th.bool, device=dots.device)
    return {
        "q_mean": q_min.mean().item(),
        "q_min": q_min.min().item(),
        "q_max": q_min.max().item(),
        "max_return": bound,
        "q_over_max_return": (q_min > bound).float().mean().item(),
        "feature_norm_mean": phi0.norm(dim=-1).mean().item(),
        "feature_dot_mean": feature_dot_abs_mean(phi0, phi0).item(),
        "feature_dot_max": dots[off_diagonal].max().item(),
        "feature_dot_clipped": (dots[off_diagonal] >= DOT_CLIP).float().mean().item(),
    }


def action_histograms(
    actions: np.ndarray, bins: int = 21, low: float = -1.0, high: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """
    Frequency of actions per action dimension (values outside ``[low, high]`` go to the edge bins).

    :param actions: Actions of shape ``(N, action_dim)``
    :param bins: Number of bins over ``[low, high]``
    :param low: Lower edge
    :param high: Upper edge
    :return: Frequencies ``(action_dim, bins)`` (each row sums to 1) and the bin edges ``(bins + 1,)``
    """
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or len(actions) == 0:
        raise ValueError(f"actions must have shape (N, action_dim) with N > 0, got {actions.shape}")
    edges = np.linspace(low, high, bins + 1)
    clipped = np.clip(actions, low, high)
    counts = np.stack([np.histogram(column, bins=edges)[0] for column in clipped.T]).astype(np.float64)
    return counts / len(actions), edges


def probe(model: Any, observations: Any, actions: th.Tensor) -> dict[str, np.ndarray]:
    """
    The arrays behind the paper's figures, on fixed state-action pairs: the clipped feature dot matrix of the first
    critic, the ensemble-minimum Q-values, and the deterministic actions of the policy (a model without critic,
    such as BC, gives the policy actions only).

    :param model: A model of the package (``critic`` and ``actor``, or ``policy.actor``)
    :param observations: Observations as the replay buffer gives them
    :param actions: Actions in [-1, 1]
    :return: ``feature_dots`` ``(B, B)``, ``q_values`` ``(B,)``, ``policy_actions`` and ``data_actions`` ``(B, action_dim)``
    """
    actor = model.policy.actor
    with _eval_mode(actor):
        policy_actions = actor(observations, deterministic=True)
    arrays = {"policy_actions": policy_actions.cpu().numpy(), "data_actions": actions.cpu().numpy()}
    critic = getattr(model, "critic", None)
    if critic is not None:
        q_values, phi = critic_outputs(critic, observations, actions)
        arrays["feature_dots"] = feature_dot_matrix(phi[0], phi[0]).cpu().numpy()
        arrays["q_values"] = q_values.min(dim=0).values.cpu().numpy()
    return arrays
