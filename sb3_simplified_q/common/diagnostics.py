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
        q_values, features = critic.q_and_features(critic.embed(observations), actions)
    return q_values, features.float()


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


def policy_diagnostics(model: Any, observations: Any, actions: th.Tensor, n_uniform: int = 1, seed: int = 0) -> dict[str, Any]:
    """
    Why a policy fails to imitate or improve on the data, on fixed (demo) state-action pairs:

    - ``action_error``: per action dimension, the mean squared error of the deterministic policy action ``pi(s)``
      against the data action (in [-1, 1] units);
    - ``grad_alignment``: per action dimension, the fraction of states where the critic's action gradient
      ``dQ/da`` at ``pi(s)`` (ensemble minimum, as the actor's loss) points toward the data action, i.e. has the
      sign of ``a - pi(s)`` (states where the two agree to 1e-3 are left out; NaN where none is left);
    - ``grad_magnitude``: per dimension, the mean ``|dQ/da|`` at ``pi(s)``;
    - ``grad_mean``: per dimension, the signed mean ``dQ/da`` at ``pi(s)``: ``grad_mean = -grad_magnitude`` (or
      ``+``) says the slope has one sign in every state, whatever the data action there;
    - ``bc_grad_magnitude`` (models with ``actor_bc_coef > 0``): per dimension, the mean magnitude of the BC term's
      gradient on the action, ``actor_bc_coef * mean|Q(s, pi(s))| * 2 |pi(s) - a|`` (``mean||dQ/da||`` in place of
      ``mean|Q|`` with ``actor_bc_scale="grad"``), the force it sets against ``dQ/da`` in the actor's loss;
    - ``sign_agreement``: per dimension, the fraction of states where ``pi(s)`` and the data action have the same
      sign (for a binary command such as a gripper: how often the policy gives the demo's command);
    - ``q_data``, ``q_pi``, ``q_uniform``: mean ensemble-minimum Q of the data actions, of ``pi(s)`` and of
      ``n_uniform`` uniform actions per state;
    - ``action_std`` (actors with a squashed Gaussian, ``get_action_dist_params``, without gSDE): per dimension, the
      mean standard deviation of the pre-tanh Gaussian, how far the sampled actions (exploration, the training
      attempts) spread around the deterministic ``pi(s)`` that the evaluations use;
    - ``ent_coef``: the current entropy coefficient (when the model has one);
    - ``cql_weight``: the CQL Lagrange multiplier (models with ``cql_target_gap``).

    :param model: A model of the package with ``actor`` (or ``policy.actor``) and, for the critic entries, ``critic``
    :param observations: Observations as the replay buffer gives them
    :param actions: Data actions in [-1, 1], shape ``(B, action_dim)``
    :param n_uniform: Uniform actions per state for ``q_uniform``
    :param seed: Seed of the uniform actions
    :return: Per-dimension arrays ``(action_dim,)`` and scalars
    """
    actor = model.policy.actor
    with _eval_mode(actor):
        policy_actions = actor(observations, deterministic=True)
    result: dict[str, Any] = {
        "action_error": ((policy_actions - actions) ** 2).mean(dim=0).cpu().numpy(),
        "sign_agreement": (th.sign(policy_actions) == th.sign(actions)).float().mean(dim=0).cpu().numpy(),
    }
    if hasattr(actor, "get_action_dist_params") and not getattr(actor, "use_sde", False):
        with _eval_mode(actor), th.no_grad():
            log_std = actor.get_action_dist_params(observations)[1]
        result["action_std"] = log_std.float().exp().mean(dim=0).cpu().numpy()
    critic = getattr(model, "critic", None)
    if critic is not None:
        training = critic.training
        critic.train(False)
        try:
            embedding = critic.embed(observations).detach()
            probe_actions = policy_actions.detach().clone().requires_grad_(True)
            q_pi = critic.q_and_features(embedding, probe_actions)[0].min(dim=0).values
            (grad,) = th.autograd.grad(q_pi.sum(), probe_actions)
            with th.no_grad():
                q_data = critic.q_and_features(embedding, actions)[0].min(dim=0).values
                generator = th.Generator(device="cpu").manual_seed(seed)
                uniform = th.rand((n_uniform, *actions.shape), generator=generator).to(actions.device) * 2 - 1
                q_uniform = th.stack([critic.q_and_features(embedding, u)[0].min(dim=0).values for u in uniform])
        finally:
            critic.train(training)
        direction = actions - policy_actions.detach()
        counted = direction.abs() > 1e-3
        agrees = (th.sign(grad) == th.sign(direction)) & counted
        with np.errstate(invalid="ignore", divide="ignore"):
            alignment = agrees.sum(dim=0).cpu().numpy() / counted.sum(dim=0).cpu().numpy()
        bc_coef = float(getattr(model, "actor_bc_coef", 0.0))
        if bc_coef > 0:
            scale = grad.norm(dim=-1).mean() if getattr(model, "actor_bc_scale", "q") == "grad" else q_pi.detach().abs().mean()
            bc_grad = bc_coef * scale * 2 * direction.abs()
            result["bc_grad_magnitude"] = bc_grad.mean(dim=0).cpu().numpy()
        result.update(
            grad_alignment=alignment,
            grad_magnitude=grad.abs().mean(dim=0).cpu().numpy(),
            grad_mean=grad.mean(dim=0).cpu().numpy(),
            q_data=q_data.mean().item(),
            q_pi=q_pi.mean().item(),
            q_uniform=q_uniform.mean().item(),
        )
    log_ent_coef = getattr(model, "log_ent_coef", None)
    if log_ent_coef is not None:
        result["ent_coef"] = float(th.exp(log_ent_coef.detach()).item())
    elif getattr(model, "ent_coef_tensor", None) is not None:
        result["ent_coef"] = float(model.ent_coef_tensor.item())
    log_cql_weight = getattr(model, "log_cql_weight", None)
    if log_cql_weight is not None:
        result["cql_weight"] = float(th.exp(log_cql_weight.detach()).clamp(max=1e6).mean().item())
    return result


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
