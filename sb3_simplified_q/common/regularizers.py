"""
The math of Simplified Q's critic regularisers as small pure functions on tensors.

Feature tensors have shape ``(..., batch, dim)``: a leading ensemble dimension (one entry per
critic) is allowed and every function sums the penalty over it, so that ``penalty(phi)`` of a
stacked ensemble equals the sum of the per-critic penalties (the critic loss is summed over
critics).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th

from sb3_simplified_q.common.compiled import CompiledFunction

NTK_MODES = ("gram", "cross")
CQL_MODES = ("weighted", "margin", "logsumexp", "robomimic")


def ntk_penalty(phi_a: th.Tensor, phi_b: th.Tensor, mode: str = "gram") -> th.Tensor:
    """
    NTK-inspired decorrelation penalty of Simplified Q on penultimate critic features.

    - ``"gram"`` (the released reference code): ``Z = [phi_a; phi_b]`` of shape ``(2B, d)``,
      ``G = (Z Z^T)**2`` elementwise with its diagonal set to 0, penalty = mean of ``G`` over all
      ``(2B)**2`` entries. The usual call is ``phi_a = Phi(s', a'_pi)`` and ``phi_b = Phi(s, a_u)``.
    - ``"cross"`` (the paper's equation): ``E_{s, s'}[(Phi(s, a_u)^T Phi(s', a'_pi))**2]`` with ``s`` and
      ``s'`` independent: the mean of ``(phi_a phi_b^T)**2`` over the ``B (B - 1)`` off-diagonal pairs
      (row ``i`` of both comes from the same transition, so the diagonal pairs are not independent).

    :param phi_a: Features of shape ``(..., B, d)``
    :param phi_b: Features of shape ``(..., B, d)``
    :param mode: ``"gram"`` or ``"cross"``
    :return: Scalar penalty (summed over leading ensemble dimensions)
    """
    if mode not in NTK_MODES:
        raise ValueError(f"Unknown ntk_mode {mode!r}, expected one of {NTK_MODES}")
    if phi_a.shape != phi_b.shape:
        raise ValueError(f"phi_a and phi_b must have the same shape, got {tuple(phi_a.shape)} and {tuple(phi_b.shape)}")
    if mode == "gram":
        return ntk_gram_penalty(th.cat([phi_a, phi_b], dim=-2))
    batch = phi_a.shape[-2]
    if batch < 2:
        raise ValueError("ntk_penalty(mode='cross') needs a batch of at least 2 transitions")
    return (_off_diagonal_squared_sum(phi_a, phi_b) / (batch * (batch - 1))).sum()


def ntk_gram_penalty(z: th.Tensor) -> th.Tensor:
    """
    The ``"gram"`` NTK penalty of stacked features ``z = [phi_a; phi_b]``: the mean over all ``n**2`` entries of the
    squared Gram matrix ``(z z^T)**2`` without its diagonal. It depends on the set of rows, not on their order, so a
    caller whose features already lie side by side passes a view of them (no concatenation).

    :param z: Features of shape ``(..., n, d)``
    :return: Scalar penalty (summed over leading ensemble dimensions)
    """
    n_rows = z.shape[-2]
    return (_SymmetricOffDiagonalSquaredSum.apply(z) / n_rows**2).sum()


def off_diagonal_gram_sums(z: th.Tensor) -> tuple[th.Tensor, tuple[th.Tensor, ...]]:
    """
    ``sum_{i != j} (z_i^T z_j)**2`` per leading index, with what ``add_off_diagonal_gram_gradient`` needs. Computed in
    the space that is smaller: ``G = z z^T`` (``n x n``) with its diagonal zeroed, or ``M = z^T z`` (``d x d``). The
    products run in ``z``'s dtype or the one autocast gives them (bfloat16 under ``mixed_precision="bf16"``), the
    sums in at least float32. No autograd: ``ntk_gram_penalty`` and the critic's heads wrap it.

    :param z: Features of shape ``(..., n, d)``
    :return: The sums ``(...)`` and the saved tensors
    """
    n_rows, dim = z.shape[-2], z.shape[-1]
    wide = th.promote_types(z.dtype, th.float32)  # the sums' dtype: at least float32
    # rows of the critics' features (as the heads pass them): one product per member on its own contiguous block, no
    # copy of the whole view; any other strided view makes the CPU products copy it again, transposed, each time: one
    # copy here instead
    per_member = _rows_of_a_larger_block(z)
    if not per_member:
        z = z.contiguous()
    if dim >= n_rows:
        gram = _products(z, z.transpose(-1, -2), per_member)  # (..., n, n)
        gram.diagonal(dim1=-2, dim2=-1).zero_()  # the off-diagonal entries alone: no difference of large sums
        return _squared_sums(gram, wide), (z.to(gram.dtype), gram)
    gram = _products(z.transpose(-1, -2), z, per_member)  # (..., d, d)
    compute = z.to(gram.dtype)  # the product's dtype: bfloat16 under autocast
    # (one pass in the sums' dtype: no float32 copy of the rows, no pass for the squares)
    squared_norms = th.linalg.vector_norm(compute, dim=-1, dtype=wide).square()  # (..., n)
    return _squared_sum_of(gram, wide) - (squared_norms**2).sum(dim=-1), (compute, gram, squared_norms)


def _squared_sum_of(gram: th.Tensor, wide: th.dtype) -> th.Tensor:
    """The sum of the squares over the last two dimensions, in ``wide``."""
    return (gram.to(wide) ** 2).sum(dim=(-1, -2))


#: ``_squared_sum_of`` compiled: one pass over a low-precision Gram matrix on CPU (measured at 2 x 1024 x 1024 in bf16,
#: one thread, in the paper's update: the float32 square and its sum take about 1.9 ms)
SQUARED_SUMS = CompiledFunction(_squared_sum_of, "The Gram matrix's squared sums")
#: Gram matrices of at least this many elements on CPU take ``SQUARED_SUMS`` (below, its call costs more than it saves)
COMPILED_SUMS_MIN_NUMEL = 2**16


def _squared_sums(gram: th.Tensor, wide: th.dtype) -> th.Tensor:
    """``_squared_sum_of``, compiled for a large low-precision matrix on CPU."""
    large = gram.device.type == "cpu" and gram.dtype != wide and gram.numel() >= COMPILED_SUMS_MIN_NUMEL
    return SQUARED_SUMS(gram, wide) if large else _squared_sum_of(gram, wide)


def _products(a: th.Tensor, b: th.Tensor, per_member: bool) -> th.Tensor:
    """``a @ b``; with ``per_member``, one product per leading index (``_member_products``)."""
    return _member_products([(a[i], b[i]) for i in range(a.shape[0])]) if per_member else a @ b


def _member_products(pairs: list[tuple[th.Tensor, th.Tensor]]) -> th.Tensor:
    """
    ``stack([a @ b for a, b in pairs])``, each product written into its place in one tensor (no copy for the stack),
    where autocast does not choose their dtype.
    """
    a, b = pairs[0]
    if th.is_autocast_enabled(a.device.type) or any(x.dtype != a.dtype for pair in pairs for x in pair):
        return th.stack([x @ y for x, y in pairs])
    out = a.new_empty((len(pairs), a.shape[0], b.shape[1]))
    for index, (x, y) in enumerate(pairs):
        th.mm(x, y, out=out[index])
    return out


def _rows_of_a_larger_block(z: th.Tensor) -> bool:
    """Whether ``z`` is ``(members, n, d)`` whose every member is a contiguous block of rows, but not ``z`` as a whole."""
    return z.dim() == 3 and not z.is_contiguous() and z.stride(-1) == 1 and z.stride(-2) == z.shape[-1]


def off_diagonal_gram_product(saved: tuple[th.Tensor, ...]) -> th.Tensor:
    """
    The gradient of ``off_diagonal_gram_sums`` over 4, per leading index: ``(G - diag(G)) z``, or ``z M - |z_i|^2 z_i``
    in the ``d x d`` space; one matrix product, in the products' dtype (its own rounding is of the same size).

    :param saved: The saved tensors of ``off_diagonal_gram_sums``
    :return: A tensor of ``z``'s shape
    """
    compute, gram, *rest = saved
    per_member = _rows_of_a_larger_block(compute)  # (no copy of the rows)
    product = _products(compute, gram, per_member) if rest else _products(gram, compute, per_member)
    if not rest:  # (G - diag G) z
        return product
    return product.addcmul_(compute, rest[0].unsqueeze(-1).to(compute.dtype), value=-1)


def add_off_diagonal_gram_gradient(
    saved: tuple[th.Tensor, ...], grad_sums: th.Tensor, out: th.Tensor | None = None
) -> th.Tensor:
    """
    The gradient of ``off_diagonal_gram_sums`` times ``grad_sums``: ``4 (G - diag(G)) z`` per leading index, one
    matrix product (``4 (z M - |z_i|^2 z_i)`` in the ``d x d`` space), in the products' dtype.

    :param saved: The saved tensors of ``off_diagonal_gram_sums``
    :param grad_sums: Gradient of the sums, shape ``(...)``
    :param out: Tensor of ``z``'s shape and the products' dtype to add the gradient to in place (``None``: a new one)
    :return: The gradient (``out`` when given)
    """
    compute, gram, *rest = saved
    scale = 4 * grad_sums
    if compute.device.type != "cpu":
        return _scaled_gram_gradient(saved, scale, out)
    if out is None:
        product = off_diagonal_gram_product(saved)
        # (on CPU by Python scalars: a float32 tensor would make the bfloat16 product go through a float32 copy)
        for index, value in np.ndenumerate(scale.numpy()):
            product[index].mul_(float(value))
        return product
    for index, value in np.ndenumerate(scale.numpy()):  # CPU, into out: the product accumulates in place
        alpha = float(value)
        if not rest:
            out[index].addmm_(gram[index], compute[index], alpha=alpha)
        else:
            norms = rest[0][index].unsqueeze(-1).to(compute.dtype)
            out[index].addmm_(compute[index], gram[index], alpha=alpha).addcmul_(compute[index], norms, value=-alpha)
    return out


def _scaled_gram_gradient(saved: tuple[th.Tensor, ...], scale: th.Tensor, out: th.Tensor | None) -> th.Tensor:
    """
    ``add_off_diagonal_gram_gradient`` off the CPU: the product scaled by a tensor, with no host sync (the CPU path
    reads the scales as Python numbers and accumulates into ``out`` in the product itself).

    :param saved: The saved tensors of ``off_diagonal_gram_sums``
    :param scale: ``4 * grad_sums``
    :param out: Tensor to add the gradient to in place (``None``: a new one)
    :return: The gradient (``out`` when given)
    """
    product = off_diagonal_gram_product(saved).mul_(scale[..., None, None])
    return product if out is None else out.add_(product)


class _SymmetricOffDiagonalSquaredSum(th.autograd.Function):
    """
    ``off_diagonal_gram_sums`` with its gradient ``add_off_diagonal_gram_gradient`` (one matrix product; autograd of
    ``_off_diagonal_squared_sum(z, z)`` would take two and sum them); the gradient has ``z``'s dtype.
    """

    @staticmethod
    def forward(ctx: Any, z: th.Tensor) -> th.Tensor:
        sums, saved = off_diagonal_gram_sums(z)
        ctx.save_for_backward(*saved)
        return sums

    @staticmethod
    def backward(ctx: Any, grad_output: th.Tensor) -> th.Tensor:
        return add_off_diagonal_gram_gradient(ctx.saved_tensors, grad_output)


def _off_diagonal_squared_sum(x: th.Tensor, y: th.Tensor) -> th.Tensor:
    """
    ``sum_{i != j} (x_i^T y_j)**2`` over rows of ``x`` and ``y`` (shape ``(..., n, d)``), per leading index.

    Computed in whichever space is smaller: ``||x y^T||_F^2 = <x^T x, y^T y>_F`` costs ``n d^2`` instead of
    ``n^2 d``, so wide batches of narrow features never build the ``n x n`` matrix.
    """
    n_rows, dim = x.shape[-2], x.shape[-1]
    diagonal = ((x * y).sum(dim=-1) ** 2).sum(dim=-1)
    wide = th.promote_types(x.dtype, th.float32)  # (under autocast the products may run in bfloat16, the sums do not)
    if dim < n_rows:
        gram_x = (x.transpose(-1, -2) @ x).to(wide)
        gram_y = y.transpose(-1, -2) @ y  # (widened in the product with gram_x)
        full = (gram_x * gram_y).sum(dim=(-1, -2))
    else:
        full = ((x @ y.transpose(-1, -2)).to(wide) ** 2).sum(dim=(-1, -2))
    return full - diagonal  # (promoted to the sums' dtype)


def dr3_penalty(phi: th.Tensor, phi_next: th.Tensor) -> th.Tensor:
    """
    DR3's implicit-regularisation term (Kumar et al., 2021): the batch mean of the unsquared dot
    products of consecutive features ``Phi(s, a)^T Phi(s', a')``.

    :param phi: Features of ``(s, a)``, shape ``(..., B, d)``
    :param phi_next: Features of ``(s', a')``, shape ``(..., B, d)``
    :return: Scalar penalty (summed over leading ensemble dimensions)
    """
    if phi.shape != phi_next.shape:
        raise ValueError(f"phi and phi_next must have the same shape, got {tuple(phi.shape)} and {tuple(phi_next.shape)}")
    return ((phi * phi_next).sum(dim=-1).mean(dim=-1)).sum()


def uniform_log_density(action_dim: int) -> float:
    """Log density of the uniform distribution on ``[-1, 1]^action_dim``."""
    return -action_dim * math.log(2.0)


def cql_penalty(
    q_sampled: th.Tensor,
    sampled_actions: th.Tensor,
    q_data: th.Tensor,
    data_actions: th.Tensor,
    mode: str = "weighted",
    log_density: float | th.Tensor = 0.0,
    margin: float | th.Tensor = 0.0,
) -> th.Tensor:
    """
    Conservative Q-learning penalty with actions ``a'`` sampled from a proposal ``mu`` (uniform in
    Simplified Q), without the coefficient alpha.

    - ``"weighted"`` (Simplified Q's appendix): ``mean[(1 - exp(-||a - a'||**2)) * Q(s, a')]``. It pushes
      down out-of-distribution actions in proportion to their distance from the data action and does
      not push in-distribution Q-values up.
    - ``"logsumexp"`` (CQL(H)): ``mean[log (1/K) sum_k exp(Q(s, a'_k) - log mu(a'_k)) - Q(s, a)]``, the
      importance-sampled estimate of ``log integral exp Q(s, a) da`` minus the data Q-value.
    - ``"robomimic"`` (the authors' released code): ``mean[log sum_k exp(Q(s, a'_k) - log mu_k(a'_k)) - Q(s, a)]``,
      without the ``-log K``; its ``K`` samples mix proposals (uniform, ``pi(s)``, ``pi(s')``), each with its own
      ``log mu_k`` (pass a tensor of shape ``(K, B)``, detached).

    :param q_sampled: Q-values of the sampled actions, shape ``(..., K, B)``
    :param sampled_actions: The sampled actions, shape ``(K, B, action_dim)``
    :param q_data: Q-values of the data actions, shape ``(..., B)``
    :param data_actions: The data actions, shape ``(B, action_dim)``
    :param mode: ``"weighted"``, ``"margin"``, ``"logsumexp"`` or ``"robomimic"``
    :param log_density: ``log mu(a')`` of the sampled actions (a scalar for the uniform proposal, or
        a tensor broadcastable to ``(K, B)``); used by ``"logsumexp"`` and ``"robomimic"`` only
    :param margin: The margin of ``"margin"`` in Q units (a scalar or a tensor broadcastable to ``(..., K, B)``,
        no gradient)
    :return: Scalar penalty (summed over leading ensemble dimensions)
    """
    if mode not in CQL_MODES:
        raise ValueError(f"Unknown cql_mode {mode!r}, expected one of {CQL_MODES}")
    if mode in ("weighted", "margin"):
        weights = 1.0 - th.exp(-((data_actions.unsqueeze(0) - sampled_actions) ** 2).sum(dim=-1))
        if mode == "weighted":
            return ((weights * q_sampled).mean(dim=(-1, -2))).sum()
        excess = q_sampled - q_data.detach().unsqueeze(-2) + margin * weights
        return th.relu(excess).mean(dim=(-1, -2)).sum()
    # "logsumexp" averages the importance weights (-log K); the released robomimic code sums them
    log_n = math.log(q_sampled.shape[-2]) if mode == "logsumexp" else 0.0
    log_integral = th.logsumexp(q_sampled - log_density, dim=-2) - log_n
    return ((log_integral - q_data).mean(dim=-1)).sum()


def feature_dot_abs_mean(phi_a: th.Tensor, phi_b: th.Tensor) -> th.Tensor:
    """
    Diagnostic: mean absolute dot product ``|Phi(s_i, a_i)^T Phi(s'_j, a'_j)|`` over all pairs ``i != j``,
    averaged over leading ensemble dimensions.

    :param phi_a: Features of shape ``(..., B, d)``
    :param phi_b: Features of shape ``(..., B, d)``
    :return: Scalar statistic
    """
    batch = phi_a.shape[-2]
    dots = (phi_a @ phi_b.transpose(-1, -2)).abs()
    off_diagonal = 1.0 - th.eye(batch, dtype=dots.dtype, device=dots.device)
    return ((dots * off_diagonal).sum(dim=(-1, -2)) / max(batch * (batch - 1), 1)).mean()


def check_target_clip(target_clip: float, name: str = "target_clip") -> None:
    """
    Check a bound of behaviour-cloning targets (``behaviour_cloning_loss``).

    :param target_clip: The bound, which must lie in ``(0, 1]``
    :param name: The argument's name in the error
    """
    if not 0.0 < target_clip <= 1.0:
        raise ValueError(f"{name} must be in (0, 1], got {target_clip}")


def behaviour_cloning_loss(predicted: th.Tensor, actions: th.Tensor, target_clip: float = 1.0) -> th.Tensor:
    """
    The behaviour-cloning loss ``mean_i ||pi(s_i) - clip(a_i)||**2`` of squashed actions.

    A target at the bound of ``[-1, 1]`` (a binary gripper command is always one) is reached by a tanh-squashed
    action only as its pre-tanh mean goes to infinity: the loss's slope there vanishes while Adam keeps its steps
    at the learning rate's size, so the mean grows without bound and a state whose sign is wrong can no longer be
    corrected. Clipping the targets to ``[-target_clip, target_clip]`` gives the loss a finite minimum at
    ``atanh(target_clip)``.

    :param predicted: The deterministic, squashed actions ``pi(s)``, shape (batch, action_dim)
    :param actions: The dataset actions, scaled to ``[-1, 1]``, same shape
    :param target_clip: Bound of the targets, in ``(0, 1]`` (1: the actions as they are)
    :return: The loss, a scalar (0 for an empty batch)
    """
    check_target_clip(target_clip)
    if predicted.shape != actions.shape:
        raise ValueError(f"predicted actions have shape {tuple(predicted.shape)}, dataset actions {tuple(actions.shape)}")
    if predicted.shape[0] == 0:
        return predicted.sum() * 0.0
    targets = actions.clamp(-target_clip, target_clip) if target_clip < 1.0 else actions
    return ((predicted - targets) ** 2).sum(dim=-1).mean()
