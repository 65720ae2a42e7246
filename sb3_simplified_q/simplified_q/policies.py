"""Policies of Simplified Q: SAC's tanh-Gaussian actor and critics that expose their penultimate features."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import torch as th
from gymnasium import spaces
from sb3_contrib.common.torch_layers import BatchRenorm1d
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    NatureCNN,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import Actor, SACPolicy
from torch import nn
from torch.distributions import Normal

from sb3_simplified_q.common.compiled import CompiledFunction
from sb3_simplified_q.common.distributions import squashed_gaussian_log_prob
from sb3_simplified_q.common.extractors import ImageDictExtractor
from sb3_simplified_q.common.optimizers import Bf16CopyAdam, fresh_bf16_copy, weight_stamp
from sb3_simplified_q.common.performance import onednn_runs
from sb3_simplified_q.common.regularizers import (
    add_off_diagonal_gram_gradient,
    off_diagonal_gram_product,
    off_diagonal_gram_sums,
)

CRITIC_NORMS = (None, "layer", "batch")
#: Optimizers that get ``fused=True`` by default (one kernel per step instead of one per operation and parameter)
FUSED_OPTIMIZERS = (th.optim.Adam, th.optim.AdamW)

#: ``mixed_precision`` option -> autocast dtype
MIXED_PRECISION = {None: None, "bf16": th.bfloat16}


class MixedPrecisionSequential(nn.Sequential):
    """
    ``nn.Sequential`` run under ``torch.autocast`` to ``autocast_dtype`` (``None``: in full precision): the matrix
    products run in bfloat16 while parameters, gradients and optimiser state stay float32. The state dict is that of
    ``nn.Sequential``.

    :param layers: The layers
    :param autocast_dtype: Autocast dtype (``torch.bfloat16``) or ``None``
    :param float_output: Return float32 (else the output keeps the dtype of the last layer, bfloat16 under autocast)
    """

    def __init__(self, *layers: nn.Module, autocast_dtype: th.dtype | None = None, float_output: bool = True):
        super().__init__(*layers)
        self.autocast_dtype = autocast_dtype
        self.float_output = float_output

    def forward(self, x: th.Tensor, mask_last_relu: bool = True) -> th.Tensor:
        """
        :param x: Input
        :param mask_last_relu: ``False``: the caller applies the mask of the last ReLU to the output's gradient itself,
            and a last ``EnsembleLinear`` + ``nn.ReLU`` may leave it out of its backward (``EnsembleLinear``'s
            ``mask_grad``)
        """
        if self.autocast_dtype is None:
            return super().forward(x)
        layers, index = list(self), 0
        with th.autocast(x.device.type, dtype=self.autocast_dtype):
            while index < len(layers):
                layer, following = layers[index], layers[index + 1] if index + 1 < len(layers) else None
                if isinstance(layer, EnsembleLinear) and type(following) is nn.ReLU:  # the ReLU in the product's pass
                    x, index = layer(x, relu=True, mask_grad=mask_last_relu or index + 2 < len(layers)), index + 2
                    continue
                cpu_bf16 = x.device.type == "cpu" and x.dtype == th.bfloat16
                x, index = (_CpuBf16Tanh.apply(x) if cpu_bf16 and type(layer) is nn.Tanh else layer(x)), index + 1
        return x.float() if self.float_output else x


class _CpuBf16Tanh(th.autograd.Function):
    """
    ``tanh`` of a CPU bfloat16 tensor through float32: the same values and gradient bit for bit as PyTorch's bfloat16
    kernel, which is slower than the two casts and the float32 kernel together (measured 119 against 43 us at
    256x256, one thread).
    """

    @staticmethod
    def forward(ctx: Any, x: th.Tensor) -> th.Tensor:
        out = x.float().tanh().to(x.dtype)
        ctx.save_for_backward(out)
        return out

    @staticmethod
    def backward(ctx: Any, grad_output: th.Tensor) -> th.Tensor:
        (out,) = ctx.saved_tensors
        return th.ops.aten.tanh_backward(grad_output, out)


class EnsembleLinear(nn.Module):
    """
    ``n_members`` independent linear layers applied as one batched matrix product.

    Each member is initialised as ``nn.Linear`` (uniform in ``+-1/sqrt(in_features)``).

    :param n_members: Number of members
    :param in_features: Input size
    :param out_features: Output size
    """

    def __init__(self, n_members: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(th.empty(n_members, 1, out_features).uniform_(-bound, bound))
        #: Inside ``cached_weight_casts``: the bfloat16 weight of the CPU path, keyed on the weight's version and storage
        self._weight_cast: tuple[tuple[int, int], th.Tensor] | None = None
        self._cache_casts = False

    def _bf16_weight(self) -> th.Tensor:
        """
        The weight in bfloat16: the copy ``Bf16CopyAdam`` wrote with its last step while the weight is as that step left
        it; else cast anew, or inside ``cached_weight_casts`` once until the scope invalidates it.
        """
        copy = fresh_bf16_copy(self.weight)
        if copy is not None:
            return copy
        if not self._cache_casts:
            return self.weight.detach().to(th.bfloat16)
        key = weight_stamp(self.weight)
        if self._weight_cast is None or self._weight_cast[0] != key:
            self._weight_cast = (key, self.weight.detach().to(th.bfloat16))
        return self._weight_cast[1]

    def forward(self, x: th.Tensor, relu: bool = False, mask_grad: bool = True) -> th.Tensor:
        """
        :param x: Input shared by every member ``(B, in_features)`` or one per member ``(n_members, B, in_features)``
        :param relu: Apply a ReLU to the output (on the CPU bf16 path in the product's own pass: see
            ``MixedPrecisionSequential``, which passes it for an ``nn.ReLU`` that follows the layer)
        :param mask_grad: ``False``: the caller applies the ReLU's mask to the output's gradient itself, and the CPU
            bf16 backward leaves it out (one pass over the output fewer); the other paths apply it anyway
        :return: ``(n_members, B, out_features)``
        """
        if x.device.type == "cpu" and th.is_autocast_enabled("cpu") and th.get_autocast_dtype("cpu") == th.bfloat16:
            return _CpuBf16EnsembleLinear.apply(x, self.weight, self.bias, self._bf16_weight(), relu, mask_grad)
        if x.dim() == 2:
            x = x.expand(self.weight.shape[0], -1, -1)
        out = th.baddbmm(self.bias, x, self.weight)
        return th.relu(out) if relu else out


#: Input widths from which the CPU bf16 weight gradient reads its input through a padded copy (see ``_with_ones``)
PADDED_WEIGHT_GRAD_MIN_WIDTH = 1024


def _with_ones(x: th.Tensor, first: tuple[bool, ...] | None = None) -> th.Tensor:
    """
    ``[x, 1]`` (``(n_members, n, d + 1)``): ``[x, 1]^T g`` is the weight gradient with the bias gradient as its last row,
    in one product. From ``d = PADDED_WEIGHT_GRAD_MIN_WIDTH`` it is a view of a buffer 16 columns wider: on CPU,
    bfloat16 ``bmm(x.mT, g)`` with a contiguous ``x`` takes a path about half as fast as with a strided one, which
    ``bmm`` copies, transposed, into a contiguous operand (measured at ``d = 2048``, 1536 rows, one thread: 460 against
    850 GFLOP/s with both copies counted, the buffer's about 1-2 ms and the transposed one about 5 ms; a transposed copy
    of ``x`` of our own took twice as long as ``bmm``'s in the update); at ``d = 256`` the strided path is the slower one.

    :param x: Inputs ``(n_members, n, d)``
    :param first: Per member, whether its column of ones comes first (``[1, x]``) instead of last (``None``: last)
    """
    dim = x.shape[-1]
    buffer = x.new_empty((*x.shape[:-1], dim + (16 if dim >= PADDED_WEIGHT_GRAD_MIN_WIDTH else 1)))
    if first is None:  # (one copy for all the members)
        buffer[..., :dim] = x
        buffer[..., dim] = 1
        return buffer[..., : dim + 1]
    for member, ones_first in enumerate(first):
        buffer[member, :, int(ones_first) : int(ones_first) + dim] = x[member]
        buffer[member, :, 0 if ones_first else dim] = 1
    return buffer[..., : dim + 1]


def _weight_and_bias_products(members: th.Tensor, grad: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """
    The weight and bias gradients ``x^T g`` and ``1^T g`` of an ensemble layer, in one product ``[x, 1]^T g``
    (``_with_ones``).

    Twin members with inputs at least ``PADDED_WEIGHT_GRAD_MIN_WIDTH`` wide take ``[1, x_0]`` and ``[x_1, 1]``: the
    product's rows are then ``[b_0; W_0; W_1; b_1]``, and the weights' gradient is one contiguous block, which the
    parameter's ``.grad`` takes as it is (a bfloat16 gradient of ``Bf16CopyAdam``'s; else autograd copies it, some 3 ms
    of the paper's update on one thread).

    :param members: Inputs ``(n, B, d)``
    :param grad: Gradients of the outputs ``(n, B, out)``
    :return: The weights' ``(n, d, out)`` and the biases' ``(n, 1, out)`` gradients, in the product's dtype
    """
    n_members, dim = members.shape[0], members.shape[-1]
    if n_members != 2 or dim < PADDED_WEIGHT_GRAD_MIN_WIDTH:
        product = th.bmm(_with_ones(members).mT, grad)  # (n, d + 1, out)
        return product[:, :-1], product[:, -1:]
    rows = th.bmm(_with_ones(members, first=(True, False)).mT, grad).view(2 * (dim + 1), -1)  # [b_0; W_0; W_1; b_1]
    return rows[1 : 1 + 2 * dim].view(2, dim, -1), th.stack([rows[:1], rows[-1:]])


@contextmanager
def cached_weight_casts(module: nn.Module) -> Iterator[Callable[[], None]]:
    """
    Within the scope, the ``EnsembleLinear`` layers of ``module`` cast their weight to bfloat16 (CPU bf16 path) once and
    reuse it until the function the scope yields is called, which the caller must do after every change of the
    weights that bypasses their version counter (fused Adam's step does: it leaves ``_version`` as it was; an
    in-place change through ``.data`` does too). ``load_state_dict`` and new storage are detected. On exit the casts
    are dropped.

    :param module: The module whose layers cache (the trained critic, not a polyak-averaged target)
    :return: The function that invalidates the casts
    """
    layers = [layer for layer in module.modules() if isinstance(layer, EnsembleLinear)]

    def invalidate() -> None:
        for layer in layers:
            layer._weight_cast = None

    for layer in layers:
        layer._cache_casts = True
    try:
        yield invalidate
    finally:
        for layer in layers:
            layer._cache_casts = False
        invalidate()


class _CpuBf16EnsembleLinear(th.autograd.Function):
    """
    ``EnsembleLinear`` under CPU bfloat16 autocast, with autocast's arithmetic (bfloat16 products, float32
    parameters and gradients) and its own backward, in which the weight and bias gradients are one product
    (``_with_ones``).
    """

    @staticmethod
    def forward(
        ctx: Any, x: th.Tensor, weight: th.Tensor, bias: th.Tensor, weight_bf16: th.Tensor, relu: bool, mask_grad: bool
    ) -> th.Tensor:
        """
        ``weight_bf16``: ``weight`` cast to bfloat16 (``EnsembleLinear._bf16_weight``); ``relu``: ReLU of the output;
        ``mask_grad``: apply the ReLU's mask in the backward (``False``: the caller does).
        """
        n_members = weight.shape[0]
        compute = x.to(th.bfloat16)
        if relu and _fused_linear_relu(compute, weight):
            # oneDNN's product with the bias and the ReLU in its epilogue, per member: no pass for the bias, none for
            # the ReLU (the same values as baddbmm then relu, bit for bit)
            bias_bf16 = bias.to(th.bfloat16)
            out = th.stack(
                [
                    th.ops.mkldnn._linear_pointwise(
                        compute if compute.dim() == 2 else compute[i], weight_bf16[i].T, bias_bf16[i, 0], "relu", [], ""
                    )
                    for i in range(n_members)
                ]
            )
        else:
            members = compute.expand(n_members, -1, -1) if compute.dim() == 2 else compute
            out = th.baddbmm(bias.to(th.bfloat16), members, weight_bf16)
            if relu:
                out = out.relu_()
        ctx.save_for_backward(compute, weight_bf16, out if relu and mask_grad else None)
        ctx.x_dtype = x.dtype
        # a weight that takes a gradient of any dtype (``grad_dtype`` None: ``Bf16CopyAdam``'s) gets it in bfloat16
        ctx.weight_grad_dtype = th.bfloat16 if getattr(weight, "grad_dtype", weight.dtype) is None else weight.dtype
        return out

    @staticmethod
    def backward(ctx: Any, grad_output: th.Tensor) -> tuple[th.Tensor | None, ...]:
        compute, weight_bf16, out = ctx.saved_tensors
        grad = grad_output.to(th.bfloat16)
        if out is not None:  # through the ReLU
            grad = th.ops.aten.threshold_backward(grad, out, 0)
        grad_x = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            grad_x = th.bmm(grad, weight_bf16.mT)
            if compute.dim() == 2:  # the input shared by the members gets the sum of their gradients
                grad_x = grad_x.sum(dim=0, dtype=th.float32)
            grad_x = grad_x.to(ctx.x_dtype)
        if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
            members = compute.expand(weight_bf16.shape[0], -1, -1) if compute.dim() == 2 else compute
            product_weight, product_bias = _weight_and_bias_products(members, grad)
            # (each cast to a contiguous float32 tensor, which the parameter's .grad takes without another copy, or kept
            # bfloat16 for Bf16CopyAdam)
            grad_weight = product_weight.to(ctx.weight_grad_dtype) if ctx.needs_input_grad[1] else None
            grad_bias = product_bias.float() if ctx.needs_input_grad[2] else None
        return grad_x, grad_weight, grad_bias, None, None, None


#: Output widths from which a CPU bf16 ``EnsembleLinear`` with a ReLU on a per-member input uses oneDNN's fused product
#: (measured at 2048: 30.0 against 33.6 ms for baddbmm then relu, 1536 rows, one thread; at 256 the stack of the
#: members' outputs costs more than the fusion saves). A shared input takes it at every width.
FUSED_RELU_MIN_WIDTH = 1024


def _fused_linear_relu(x: th.Tensor, weight: th.Tensor) -> bool:
    """Whether the CPU bf16 product with a ReLU takes oneDNN's fused kernel (where this PyTorch build and CPU have it)."""
    return _HAS_FUSED_LINEAR and (x.dim() == 2 or weight.shape[-1] >= FUSED_RELU_MIN_WIDTH)


#: Whether oneDNN's fused linear is in this PyTorch build and runs bfloat16 on this CPU
_HAS_FUSED_LINEAR = onednn_runs("_linear_pointwise", th.bfloat16)


#: Features of at least this many elements per member on CPU in a low-precision dtype take the heads' compiled
#: kernels (``_EnsembleHeads``): 256 rows at width 256 and up (measured there, one thread: an update of the image agent
#: 12.8-13.0 against 13.5-13.8 ms, of the low-dim agent 12.1-12.9 against 12.9-13.5 ms); the call of compiled code costs
#: some tens of microseconds of its own
COMPILED_HEADS_MIN_NUMEL = 2**16


def _heads_q(phis: th.Tensor, weight: th.Tensor, bias: th.Tensor) -> th.Tensor:
    """``q_i = w_i^T phi_i + b_i`` in float32: compiled, one pass over the features in their own dtype."""
    return (phis.float() * weight).sum(dim=-1) + bias.squeeze(-1)


def _heads_features_grad(
    phis: th.Tensor,
    weight: th.Tensor,
    grad_q: th.Tensor,
    grad_phis: th.Tensor | None,
    gram_product: th.Tensor | None,
    gram_scale: th.Tensor | None,
    relu_mask: bool,
) -> th.Tensor:
    """
    The features' gradient in the heads' backward, compiled, in one pass: ``g w^T``, plus ``gram_scale`` times the
    Gram sums' ``gram_product`` in the last rows, plus the gradient ``grad_phis`` of the features themselves; through
    the ReLU that made them with ``relu_mask``; in the features' dtype.
    """
    grad = grad_q.unsqueeze(-1) * weight  # (n, B, d)
    if grad_phis is not None:
        grad = grad + grad_phis.float()
    if gram_product is not None:
        assert gram_scale is not None
        start = phis.shape[1] - gram_product.shape[1]  # (a padded operand: a cat of the rows compiles 3x slower)
        grad = grad + gram_scale.view(-1, 1, 1) * th.nn.functional.pad(gram_product, (0, 0, start, 0)).float()
    if relu_mask:
        grad = th.where(phis > 0, grad, 0)
    return grad.to(phis.dtype)


def _heads_param_grads(phis: th.Tensor, grad_q: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """The heads' own gradients ``g^T phi`` and ``sum g``, compiled (one kernel of these and the features' is slower)."""
    grad = grad_q.unsqueeze(-1)
    return (grad * phis.float()).sum(dim=1, keepdim=True), grad.sum(dim=1, keepdim=True)


HEADS_Q = CompiledFunction(_heads_q, "The critic heads' forward kernel")
HEADS_FEATURES_GRAD = CompiledFunction(_heads_features_grad, "The critic heads' backward kernel")
HEADS_PARAM_GRADS = CompiledFunction(_heads_param_grads, "The critic heads' parameter gradient kernel")


def compiled_heads(n_rows: int, width: int, device: th.device, dtype: th.dtype) -> bool:
    """
    Whether the heads on ``(n_members, n_rows, width)`` features take the compiled kernels: on CPU, in a low-precision
    dtype, from ``COMPILED_HEADS_MIN_NUMEL`` elements per member, while they compile.
    """
    large = n_rows * width >= COMPILED_HEADS_MIN_NUMEL
    return device.type == "cpu" and dtype != th.float32 and large and HEADS_Q.available


class _EnsembleHeads(th.autograd.Function):
    """
    The critics' linear heads ``q_i = w_i^T phi_i + b_i`` as one batched product in float32, for features in any
    dtype. The backward computes the features' gradient in their dtype, and takes the weights' gradient as
    ``g^T phi`` (a loop over ``nn.Linear`` heads would stack their gradients back together, and autograd's
    ``phi^T g`` reads ``phi`` transposed, a slow path on CPU).

    With ``gram_start``, it also returns the off-diagonal Gram sums of the features' rows from ``gram_start`` on
    (``off_diagonal_gram_sums``: the NTK penalty's), and the backward adds their gradient to the heads' one.
    Features used by two functions would get two full-size gradients (one of them a zero-padded copy of the rows'),
    then their sum: three passes over the largest tensor of the update.

    It returns the features too, as a view: their gradient from elsewhere (DR3, say) joins the heads' in its backward.
    With ``relu_mask`` (the features are the output of a ReLU whose layer leaves its mask to the caller:
    ``EnsembleLinear``'s ``mask_grad=False``) the backward applies the ReLU's mask to that sum, in the same pass.

    On CPU, for low-precision features of at least ``COMPILED_HEADS_MIN_NUMEL`` elements per member, the forward and
    the backward run compiled kernels (``HEADS_Q``, ``HEADS_FEATURES_GRAD``, ``HEADS_PARAM_GRADS``) that read the
    features in their dtype (measured on the paper's critic, 2 x 1536 x 2048 in bf16, one thread, in isolation: 0.7
    against 4.6 ms for the forward pass, 3.3 against 9.0 ms for the backward with the ReLU's mask); else the product
    runs on a float32 copy of the features.
    """

    @staticmethod
    def forward(
        ctx: Any, phis: th.Tensor, weight: th.Tensor, bias: th.Tensor, gram_start: int | None, relu_mask: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        :param phis: Features ``(n, B, d)``
        :param weight: Head weights ``(n, 1, d)``
        :param bias: Head biases ``(n, 1, 1)``
        :param gram_start: First row of the Gram sums (``None``: no sums)
        :param relu_mask: Apply the mask of the ReLU that made ``phis`` to their gradient
        :return: Q-values ``(n, B)``, float32, the Gram sums ``(n,)`` (zeros without ``gram_start``), and ``phis``
        """
        ctx.set_materialize_grads(False)
        if gram_start is None:
            sums, saved = weight.new_zeros(phis.shape[0]), ()
            ctx.mark_non_differentiable(sums)
        else:
            sums, saved = off_diagonal_gram_sums(phis[:, gram_start:])
        ctx.phis_dtype, ctx.relu_mask, ctx.q_shape = phis.dtype, relu_mask, phis.shape[:2]
        ctx.compiled = compiled_heads(phis.shape[1], phis.shape[2], phis.device, phis.dtype)
        if ctx.compiled:
            ctx.save_for_backward(phis, weight, *saved)
            return HEADS_Q(phis, weight, bias), sums, phis
        wide = phis.float()
        ctx.save_for_backward(phis if relu_mask else None, wide, weight, *saved)
        return th.baddbmm(bias, wide, weight.mT).squeeze(-1), sums, phis

    @staticmethod
    def backward(
        ctx: Any, grad_q: th.Tensor | None, grad_sums: th.Tensor | None, grad_phis: th.Tensor | None
    ) -> tuple[th.Tensor | None, ...]:
        if ctx.compiled:
            phis, weight, *gram_saved = ctx.saved_tensors
        else:
            phis, wide, weight, *gram_saved = ctx.saved_tensors
        if grad_q is None:
            grad_q = weight.new_zeros(ctx.q_shape)
        if not gram_saved or grad_sums is None:
            gram_saved = []
        if ctx.compiled:
            gram_product = off_diagonal_gram_product(tuple(gram_saved)) if gram_saved else None
            scale = 4 * grad_sums if gram_saved else None  # type: ignore[operator]
            grad_features = grad_weight = grad_bias = None
            if ctx.needs_input_grad[0]:
                grad_features = HEADS_FEATURES_GRAD(phis, weight, grad_q, grad_phis, gram_product, scale, ctx.relu_mask)
            if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
                grad_weight, grad_bias = HEADS_PARAM_GRADS(phis, grad_q)
            return grad_features, grad_weight, grad_bias, None, None
        grad = grad_q.unsqueeze(-1)  # (n, B, 1)
        grad_features = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:  # the outer product g w^T, computed in the features' dtype
            grad_features = th.bmm(grad.to(ctx.phis_dtype), weight.to(ctx.phis_dtype))
            if gram_saved:
                start = grad_features.shape[1] - gram_saved[0].shape[-2]
                add_off_diagonal_gram_gradient(tuple(gram_saved), grad_sums, out=grad_features[:, start:])  # type: ignore[arg-type]
            if grad_phis is not None:
                grad_features.add_(grad_phis.to(ctx.phis_dtype))
            if ctx.relu_mask:
                grad_features = th.ops.aten.threshold_backward(grad_features, phis, 0)
        if ctx.needs_input_grad[1]:
            grad_weight = th.bmm(grad.mT, wide)
        if ctx.needs_input_grad[2]:
            grad_bias = grad.sum(dim=1, keepdim=True)
        return grad_features, grad_weight, grad_bias, None, None


class EnsembleLayerNorm(nn.LayerNorm):
    """LayerNorm over the last dimension with one affine transform per member, computed in float32."""

    def __init__(self, n_members: int, width: int, eps: float = 1e-5):
        super().__init__(width, eps=eps, elementwise_affine=False)
        self.weight = nn.Parameter(th.ones(n_members, 1, width))
        self.bias = nn.Parameter(th.zeros(n_members, 1, width))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return th.nn.functional.layer_norm(x.float(), self.normalized_shape, eps=self.eps) * self.weight + self.bias


class EnsembleBatchRenorm(nn.Module):
    """
    Batch renormalisation (CrossQ's ``BatchRenorm1d``) of each member over the batch, computed in float32: the members'
    features side by side form the features of one ``BatchRenorm1d``, so each has its own statistics.
    """

    def __init__(self, n_members: int, width: int, batch_norm_kwargs: dict[str, Any] | None = None):
        super().__init__()
        self.norm = BatchRenorm1d(n_members * width, **(batch_norm_kwargs or {}))

    def forward(self, x: th.Tensor) -> th.Tensor:
        n_members, batch, width = x.shape
        flat = x.float().transpose(0, 1).reshape(batch, n_members * width)
        return self.norm(flat).reshape(batch, n_members, width).transpose(0, 1)


def make_feature_trunk(
    n_critics: int,
    input_dim: int,
    net_arch: list[int],
    activation_fn: type[nn.Module],
    norm: str | None = None,
    batch_norm_kwargs: dict[str, Any] | None = None,
    autocast_dtype: th.dtype | None = None,
) -> MixedPrecisionSequential:
    """
    Hidden layers of all critics at once: ``EnsembleLinear -> [LayerNorm | BatchRenorm] -> activation`` per width.
    Its output ``(n_critics, B, net_arch[-1])`` is the penultimate feature ``Phi_i(s, a)`` the regularisers act on.

    :param n_critics: Number of critics
    :param input_dim: Size of the (features, action) input
    :param net_arch: Hidden widths (at least one)
    :param activation_fn: Activation after each hidden layer
    :param norm: ``None``, ``"layer"`` (SAC+LN) or ``"batch"`` (CrossQ's batch renormalisation)
    :param batch_norm_kwargs: Keyword arguments of ``BatchRenorm1d``
    :param autocast_dtype: Run the trunk under autocast to this dtype (``None``: full precision); the features it
        returns are then in that dtype
    :return: The trunk
    """
    if norm not in CRITIC_NORMS:
        raise ValueError(f"Unknown critic norm {norm!r}, expected one of {CRITIC_NORMS}")
    if len(net_arch) == 0:
        raise ValueError("The critic needs at least one hidden layer: its output is the feature the regulariser uses")
    layers: list[nn.Module] = []
    last_dim = input_dim
    for width in net_arch:
        layers.append(EnsembleLinear(n_critics, last_dim, width))
        if norm == "layer":
            layers.append(EnsembleLayerNorm(n_critics, width))
        elif norm == "batch":
            layers.append(EnsembleBatchRenorm(n_critics, width, batch_norm_kwargs))
        layers.append(activation_fn())
        last_dim = width
    return MixedPrecisionSequential(*layers, autocast_dtype=autocast_dtype, float_output=False)


class FeatureCritic(BaseModel):
    """
    Ensemble of ``n_critics`` Q-networks ``Q_i(s, a) = w_i^T Phi_i(s, a) + b_i`` that expose their
    penultimate features ``Phi_i``. The hidden layers of all critics run as one batched matrix product per layer
    (``EnsembleLinear``); the linear heads ``heads[i]`` run in float32.

    :param observation_space: Observation space
    :param action_space: Action space
    :param net_arch: Hidden widths of each Q-network
    :param features_extractor: Network to extract features (a CNN for images, a Flatten otherwise)
    :param features_dim: Number of features
    :param activation_fn: Activation function
    :param normalize_images: Whether to divide images by 255
    :param n_critics: Number of Q-networks
    :param share_features_extractor: Whether the features extractor is shared with the actor
        (then it is not trained by the critic loss, as in SB3's SAC)
    :param norm: Normalisation in the hidden layers: ``None``, ``"layer"`` or ``"batch"``
    :param batch_norm_kwargs: Keyword arguments of ``BatchRenorm1d`` (``norm="batch"``)
    :param autocast_dtype: Run the hidden layers under autocast to this dtype (``None``: full precision)
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = True,
        norm: str | None = None,
        batch_norm_kwargs: dict[str, Any] | None = None,
        autocast_dtype: th.dtype | None = None,
    ):
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        if n_critics < 1:
            raise ValueError(f"n_critics must be at least 1, got {n_critics}")
        action_dim = get_action_dim(self.action_space)
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        self.norm = norm
        self.trunk = make_feature_trunk(
            n_critics, features_dim + action_dim, net_arch, activation_fn, norm, batch_norm_kwargs, autocast_dtype
        )
        self.heads = nn.ModuleList(nn.Linear(net_arch[-1], 1) for _ in range(n_critics))
        self.latent_dim = net_arch[-1]

    def embed(self, obs: PyTorchObs) -> th.Tensor:
        """
        Observation features, computed once per batch and reused for several actions.

        :param obs: Observations
        :return: Features of shape ``(B, features_dim)``
        """
        with th.set_grad_enabled(not self.share_features_extractor and th.is_grad_enabled()):
            return self.extract_features(obs, self.features_extractor)

    def q_and_features(self, embedding: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Q-values and penultimate features of every critic.

        :param embedding: Observation features from ``embed``, shape ``(B, features_dim)``
        :param actions: Actions in ``[-1, 1]``, shape ``(B, action_dim)``
        :return: Q-values ``(n_critics, B)``, float32, and features ``(n_critics, B, latent_dim)`` in the trunk's
            dtype: bfloat16 under ``mixed_precision="bf16"`` (the regularisers' products run in bfloat16 there anyway)
        """
        q_values, phis, _ = self.q_features_and_gram(embedding, actions, None)
        return q_values, phis

    def q_features_and_gram(
        self, embedding: th.Tensor, actions: th.Tensor, gram_start: int | None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        ``q_and_features`` and, in the same autograd node, the off-diagonal Gram sums of each critic's features from
        row ``gram_start`` on (``off_diagonal_gram_sums``; ``ntk_gram_penalty`` is their mean over the ``n**2``
        entries): the features' two gradients are computed into one tensor.

        :param embedding: Observation features from ``embed``, shape ``(B, features_dim)``
        :param actions: Actions in ``[-1, 1]``, shape ``(B, action_dim)``
        :param gram_start: First row of the Gram sums (``None``: zeros, no gradient)
        :return: Q-values ``(n_critics, B)``, features ``(n_critics, B, latent_dim)``, Gram sums ``(n_critics,)``
        """
        inputs = th.cat([embedding, actions], dim=1)
        # the heads' compiled backward applies the last ReLU's mask in its own pass: the layer leaves it out
        heads_mask = self._last_relu_fused and compiled_heads(len(inputs), self.latent_dim, inputs.device, th.bfloat16)
        phis = self.trunk(inputs, mask_last_relu=not heads_mask)
        weight = th.stack([head.weight for head in self.heads])  # (n_critics, 1, latent_dim)
        bias = th.stack([head.bias for head in self.heads]).unsqueeze(-1)  # (n_critics, 1, 1)
        q_values, sums, phis = _EnsembleHeads.apply(phis, weight, bias, gram_start, heads_mask)
        return q_values, phis, sums

    @property
    def _last_relu_fused(self) -> bool:
        """Whether the trunk ends in ``EnsembleLinear`` + ``nn.ReLU`` under bf16 autocast (the layer's CPU bf16 path)."""
        layers = list(self.trunk)
        return (
            self.trunk.autocast_dtype == th.bfloat16
            and len(layers) >= 2
            and isinstance(layers[-2], EnsembleLinear)
            and type(layers[-1]) is nn.ReLU
        )

    def features(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """
        Penultimate features ``Phi_i(s, a)`` of every critic (for regularisers and diagnostics).

        :param obs: Observations
        :param actions: Actions in ``[-1, 1]``
        :return: Features of shape ``(n_critics, B, latent_dim)``
        """
        return self.q_and_features(self.embed(obs), actions)[1]

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        q_values = self.q_and_features(self.embed(obs), actions)[0]
        return tuple(q.unsqueeze(-1) for q in q_values)


class SquashedGaussianActor(Actor):
    """
    SB3's SAC actor whose ``action_log_prob`` samples the squashed Gaussian and takes its log-probability from the noise
    (``squashed_gaussian_log_prob``): the same actions from the same random draws and the same log-probabilities,
    in fewer operations (measured: the image agent's update at width 256, one thread, 2-3% faster). The action
    distribution is left as SB3's ``log_prob_from_params`` leaves it (``distribution``, ``gaussian_actions``), so that
    ``action_dist.get_actions(deterministic=True)`` gives the mode of the same pass. gSDE takes SB3's own path.
    Parameters as SB3's ``Actor``.
    """

    def action_log_prob(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        mean_actions, log_std, kwargs = self.get_action_dist_params(obs)
        if self.use_sde:
            return self.action_dist.log_prob_from_params(mean_actions, log_std, **kwargs)
        action_dist = self.action_dist
        assert isinstance(action_dist, SquashedDiagGaussianDistribution)
        std = log_std.exp()
        action_dist.distribution = Normal(mean_actions, std)  # (as SB3's: its arguments are checked for NaNs)
        noise = th.randn_like(mean_actions)  # (the draws of Normal.rsample)
        action_dist.gaussian_actions = mean_actions + std * noise
        actions = th.tanh(action_dist.gaussian_actions)
        return actions, squashed_gaussian_log_prob(noise, log_std, actions, action_dist.epsilon)


class SimplifiedQPolicy(SACPolicy):
    """
    Policy of Simplified Q and of its baselines: SAC's tanh-Gaussian actor and a ``FeatureCritic``.

    Simplified Q holds no target critic (``use_target_network=False``): half of SAC's critic
    parameters. The baselines switch the target critic on (CQL, DR3, SAC+LN) or use batch
    renormalisation in the critic (CrossQ).

    :param observation_space: Observation space
    :param action_space: Action space
    :param lr_schedule: Learning rate schedule (could be constant)
    :param net_arch: The specification of the policy and value networks (list or dict with ``pi`` and ``qf``)
    :param activation_fn: Activation function of the actor (and of the critic unless ``critic_activation_fn``)
    :param use_sde: Whether to use State Dependent Exploration or not
    :param log_std_init: Initial value for the log standard deviation
    :param use_expln: Use ``expln()`` instead of ``exp()`` for gSDE's standard deviation
    :param clip_mean: Clip the mean output when using gSDE to avoid numerical instability.
    :param features_extractor_class: Features extractor to use.
    :param features_extractor_kwargs: Keyword arguments to pass to the features extractor.
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` by default
    :param optimizer_kwargs: Additional keyword arguments, excluding the learning rate, to pass to the optimizer.
        Adam and AdamW get ``fused=True`` unless ``fused`` or ``foreach`` is given (measured 1.16x faster on the
        paper's update on CPU)
    :param n_critics: Number of critic networks to create.
    :param share_features_extractor: Whether to share or not the features extractor between the actor and the critic
    :param use_target_network: Whether to keep a (polyak-averaged) target critic
    :param critic_norm: Normalisation in the critic's hidden layers: ``None``, ``"layer"`` or ``"batch"``
    :param critic_activation_fn: Activation of the critic's hidden layers (default: ``activation_fn``)
    :param batch_norm_kwargs: Keyword arguments of ``BatchRenorm1d`` (``critic_norm="batch"``)
    :param mixed_precision: ``"bf16"`` runs the MLPs of the actor and of the critics, and a frozen image encoder (so
        also the latent cache's encoding), under bfloat16 autocast (AMX on recent Intel CPUs, tensor cores on GPUs);
        parameters, optimiser state, trained features extractors, Q-value heads and losses stay float32; the critic's
        penultimate features are bfloat16. ``None`` (default): float32 throughout.
    :param actor_ema: Keep ``ema_actor``, an exponential moving average of the actor's trained weights (the algorithm's
        ``actor_ema_tau`` sets it and updates it after every actor step): the policy acts (``predict``) with it, the
        losses train ``actor``. ``False`` (default): ``predict`` uses ``actor``

    With ``ImageDictExtractor`` (the paper's image encoder) the extractor scales the images itself (SB3's
    ``normalize_images`` is turned off), and an end-to-end (``"e2e"``) encoder cannot be shared: the actor and the critic
    get one each, so that the actor never backpropagates into the critic's encoder.
    """

    critic: FeatureCritic
    critic_target: FeatureCritic | None

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        use_target_network: bool = False,
        critic_norm: str | None = None,
        critic_activation_fn: type[nn.Module] | None = None,
        batch_norm_kwargs: dict[str, Any] | None = None,
        mixed_precision: str | None = None,
        actor_ema: bool = False,
    ):
        if critic_norm not in CRITIC_NORMS:
            raise ValueError(f"Unknown critic_norm {critic_norm!r}, expected one of {CRITIC_NORMS}")
        if mixed_precision not in MIXED_PRECISION:
            raise ValueError(f"Unknown mixed_precision {mixed_precision!r}, expected one of {tuple(MIXED_PRECISION)}")
        if getattr(features_extractor_class, "scales_images", False):
            normalize_images = False
        if optimizer_class in FUSED_OPTIMIZERS and not {"fused", "foreach"} & set(optimizer_kwargs or {}):
            optimizer_kwargs = {**(optimizer_kwargs or {}), "fused": True}  # the same update in one kernel per step
        # Read by ``_build``, which ``SACPolicy.__init__`` calls
        self.use_target_network = use_target_network
        self.critic_norm = critic_norm
        self.critic_activation_fn = critic_activation_fn
        self.batch_norm_kwargs = batch_norm_kwargs
        self.mixed_precision = mixed_precision
        self.actor_ema = actor_ema
        self.ema_actor: Actor | None = None
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            use_sde=use_sde,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        self.critic_kwargs.update(
            norm=self.critic_norm,
            batch_norm_kwargs=self.batch_norm_kwargs,
            activation_fn=self.critic_activation_fn or self.activation_fn,
            autocast_dtype=MIXED_PRECISION[self.mixed_precision],
        )
        super()._build(lr_schedule)
        if not self.use_target_network:
            self.critic_target = None
        if self.mixed_precision == "bf16" and self.optimizer_class is th.optim.Adam:
            # the critic's bf16 weights (CPU path) written by the optimiser's step, in its own pass: no cast per update
            layers = [module for module in self.critic.modules() if isinstance(module, EnsembleLinear)]
            self.critic.optimizer = Bf16CopyAdam(
                self.critic.optimizer.param_groups[0]["params"],
                copied=[layer.weight for layer in layers],
                lr=lr_schedule(1),  # type: ignore[call-arg]
                **self.optimizer_kwargs,
            )
        for module in self.modules():  # frozen image encoders (and so the latent cache's encoding) follow mixed_precision
            if isinstance(module, ImageDictExtractor) and module.frozen:
                module.autocast_dtype = MIXED_PRECISION[self.mixed_precision]
        self._build_ema_actor()

    def _build_ema_actor(self) -> None:
        """``ema_actor``: a copy of the actor without its optimiser and gradients, when ``actor_ema`` is on."""
        self.ema_actor = None
        self._ema_pairs: tuple[list[th.Tensor], list[th.Tensor]] | None = None
        if not self.actor_ema:
            return
        optimizer, self.actor.optimizer = self.actor.optimizer, None
        try:
            ema_actor = copy.deepcopy(self.actor)
        finally:
            self.actor.optimizer = optimizer
        del ema_actor.optimizer
        ema_actor.requires_grad_(False)
        self.ema_actor = ema_actor

    @property
    def acting_actor(self) -> Actor:
        """The actor ``predict`` uses: ``ema_actor`` when ``actor_ema`` is on, else ``actor``."""
        return self.actor if self.ema_actor is None else self.ema_actor

    @th.no_grad()
    def update_ema_actor(self, tau: float) -> None:
        """
        Move ``ema_actor``'s weights towards the actor's: ``ema <- ema + tau * (actor - ema)`` for every trained
        parameter (a frozen encoder's stay as they are).

        :param tau: The averaging rate, in (0, 1]
        """
        if self.ema_actor is None:
            raise ValueError("update_ema_actor needs a policy built with actor_ema=True")
        if self._ema_pairs is None:
            pairs = [(p, e) for p, e in zip(self.actor.parameters(), self.ema_actor.parameters()) if p.requires_grad]
            self._ema_pairs = ([p for p, _ in pairs], [e for _, e in pairs])
        trained, averaged = self._ema_pairs
        th._foreach_lerp_(averaged, trained, tau)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.acting_actor(observation, deterministic)

    def set_training_mode(self, mode: bool) -> None:
        self.actor.set_training_mode(mode)
        if self.critic is not None:  # (BC's policy has none)
            self.critic.set_training_mode(mode)
        if self.ema_actor is not None:
            self.ema_actor.set_training_mode(False)  # (it is never trained)
        self.training = mode

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> Actor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        actor = SquashedGaussianActor(**actor_kwargs).to(self.device)
        extractor = actor.features_extractor
        if self.share_features_extractor and isinstance(extractor, ImageDictExtractor) and not extractor.frozen:
            raise ValueError(
                "encoder_mode='e2e' gives the actor and the critic their own encoder: "
                "use share_features_extractor=False (or a frozen encoder)"
            )
        actor.latent_pi = MixedPrecisionSequential(*actor.latent_pi, autocast_dtype=MIXED_PRECISION[self.mixed_precision])
        return actor

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> FeatureCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return FeatureCritic(**critic_kwargs).to(self.device)

    def latent_encoder(self) -> ImageDictExtractor:
        """
        The frozen image extractor whose latents a ``LatentCacheReplayBuffer`` caches: the critic's, which is the actor's
        (shared) or an identical copy (the same checkpoint or the same ``encoder_seed``).

        :return: The extractor
        :raises ValueError: If the encoder is not a frozen ``ImageDictExtractor`` or the actor's differs
        """
        extractor = self.critic.features_extractor
        if not isinstance(extractor, ImageDictExtractor) or not extractor.frozen:
            raise ValueError(
                "A latent cache needs features_extractor_class=ImageDictExtractor with encoder_mode 'frozen' or 'random', "
                f"got {type(extractor).__name__}"
                + (f" ({extractor.encoder_mode})" if isinstance(extractor, ImageDictExtractor) else "")
            )
        actor_state, critic_state = self.actor.features_extractor.state_dict(), extractor.state_dict()
        if actor_state.keys() != critic_state.keys() or not all(
            th.equal(actor_state[k], critic_state[k]) for k in actor_state
        ):
            raise ValueError("The actor's and the critic's frozen encoders differ: the cached latents would fit only one")
        return extractor

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            share_features_extractor=self.share_features_extractor,
            use_target_network=self.use_target_network,
            critic_norm=self.critic_norm,
            critic_activation_fn=self.critic_activation_fn,
            batch_norm_kwargs=self.batch_norm_kwargs,
            mixed_precision=self.mixed_precision,
            actor_ema=self.actor_ema,
        )
        return data


MlpPolicy = SimplifiedQPolicy


class CnnPolicy(SimplifiedQPolicy):
    """Simplified Q policy with SB3's NatureCNN features extractor (see ``SimplifiedQPolicy`` for the parameters)."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs: Any):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class MultiInputPolicy(SimplifiedQPolicy):
    """Simplified Q policy for Dict observations with SB3's CombinedExtractor (see ``SimplifiedQPolicy``)."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor, **kwargs: Any):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)
