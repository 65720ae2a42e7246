"""The squashed Gaussian of SAC's actor as a small pure function: its log-probability from the sampled noise."""

from __future__ import annotations

import math

import torch as th

#: ``log sqrt(2 pi)``, the normal density's constant per dimension
HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def squashed_gaussian_log_prob(noise: th.Tensor, log_std: th.Tensor, actions: th.Tensor, epsilon: float = 1e-6) -> th.Tensor:
    """
    Log-probability of ``actions = tanh(mean + exp(log_std) * noise)`` under SB3's ``SquashedDiagGaussianDistribution``:
    the diagonal normal's ``sum(-noise**2 / 2 - log_std - log sqrt(2 pi))`` minus the squash correction
    ``sum(log(1 - actions**2 + epsilon))``.

    SB3 evaluates the normal's density at the sampled pre-squash action, ``-(u - mean)**2 / (2 std**2)``: the same value
    (``u - mean = std * noise``) and the same gradient (the paths through ``u`` and through ``mean`` cancel), from
    more operations.

    :param noise: Standard normal draws ``(..., action_dim)``
    :param log_std: Log standard deviations, broadcastable to ``noise``
    :param actions: The squashed actions ``(..., action_dim)``
    :param epsilon: SB3's ``epsilon`` of the squash correction
    :return: ``(...)``
    """
    gaussian = (noise.square() * -0.5 - log_std).sum(dim=-1) - HALF_LOG_2PI * noise.shape[-1]
    return gaussian - th.log(1 - actions**2 + epsilon).sum(dim=-1)
