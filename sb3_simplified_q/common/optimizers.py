"""Adam that also writes a bfloat16 copy of some parameters, in the pass of its own step (the CPU bf16 path's casts)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch as th
from torch import nn

from sb3_simplified_q.common.compiled import CompiledFunction

#: Parameters smaller than this take Adam's fused step and a cast instead of the compiled pass: a call of the compiled
#: code costs about 0.2-0.3 ms of its own (measured: the critic's step at width 256, 0.77 against 0.39 ms with Adam's)
COMPILED_STEP_MIN_NUMEL = 2**20


def adam_step_with_copy(
    param: th.Tensor, grad: th.Tensor, exp_avg: th.Tensor, exp_avg_sq: th.Tensor, copy: th.Tensor, scalars: th.Tensor
) -> None:
    """
    One Adam step of a parameter (PyTorch's ``Adam`` without weight decay and amsgrad), then ``copy <- param`` in
    ``copy``'s dtype; compiled, one pass over the five tensors.

    :param param: The parameter (float32), updated in place
    :param grad: Its gradient
    :param exp_avg: First moment, updated in place
    :param exp_avg_sq: Second moment, updated in place
    :param copy: The copy (bfloat16), written in place
    :param scalars: ``[lr / (1 - beta1^t), 1 - beta1, beta2, 1 - beta2, eps, sqrt(1 - beta2^t)]``, each computed in
        float64 and then rounded (``1 - beta2`` of a float32 ``beta2`` is off by 1e-5), as a float32 tensor: a new step
        or learning rate reuses the compiled code
    """
    step_size, one_minus_beta1, beta2, one_minus_beta2, eps, bias_correction2_sqrt = scalars.unbind()
    grad = grad.float()
    exp_avg.lerp_(grad, one_minus_beta1)
    exp_avg_sq.mul_(beta2).add_(grad * grad * one_minus_beta2)
    param.sub_(exp_avg / (exp_avg_sq.sqrt() / bias_correction2_sqrt + eps) * step_size)
    copy.copy_(param)


#: The compiled step (it changes its inputs: where it fails, ``Bf16CopyAdam`` takes Adam's step and a cast instead)
ADAM_STEP_WITH_COPY = CompiledFunction(adam_step_with_copy, "Bf16CopyAdam's fused step")


class Bf16CopyAdam(th.optim.Adam):
    """
    ``torch.optim.Adam`` that keeps a bfloat16 copy of the parameters in ``copied`` (on CPU), written by its step in
    the same compiled pass as the update (parameters of at least ``COMPILED_STEP_MIN_NUMEL`` elements; smaller ones take
    Adam's step and a cast). The CPU bf16 path of ``EnsembleLinear`` uses the copy as its weight: no cast
    of the weights per update, no float32 copy of their gradients (measured on the paper's critic, twin 2048x2048, one
    thread, by profile: fused Adam and the two casts about 26 ms of an update, the pass and the gradient's copy about
    12 ms; the block of 60 updates gains 0-6%, ``scripts/bench_learner.py [d]``). The other parameters, and all of
    them off CPU or with options the pass does not cover (``amsgrad``, ``weight_decay``, ``maximize``, ``capturable``,
    ``differentiable``), take Adam's own step; the copies are then cast after it. Where the pass cannot be compiled, it
    warns once and does the same.
    The state dict is Adam's.

    A copy is stored on its parameter as ``param.bf16_copy``: ``(stamp, tensor)``, the stamp the parameter's
    ``(_version, data_ptr())`` right after the step, so that a reader can tell that the parameter changed since
    (``load_state_dict``, new storage). A change that leaves the version counter as it is (through ``.data``) goes
    unseen: the reader must not be given such a parameter.

    :param params: Parameters or parameter groups, as ``Adam``'s
    :param copied: The parameters to keep a copy of (they must be in ``params``)
    :param kwargs: ``Adam``'s keyword arguments
    """

    def __init__(self, params: Iterable[Any], copied: Iterable[nn.Parameter] = (), **kwargs: Any):
        super().__init__(params, **kwargs)
        self.copied = list(copied)
        known = {id(p) for group in self.param_groups for p in group["params"]}
        if any(id(p) not in known for p in self.copied):
            raise ValueError("Bf16CopyAdam: every parameter in copied must be one of the optimiser's")
        for p in self.copied:  # the pass reads bfloat16 gradients as they are (see EnsembleLinear's CPU bf16 backward)
            if p.numel() >= COMPILED_STEP_MIN_NUMEL:
                p.grad_dtype = None

    def _covered(self, group: dict[str, Any]) -> bool:
        """Whether the pass implements the group's options."""
        flags = ("amsgrad", "maximize", "capturable", "differentiable")
        return group["weight_decay"] == 0 and not any(group.get(f, False) for f in flags) and not th.is_tensor(group["lr"])

    @th.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        loss = None
        if closure is not None:
            with th.enable_grad():
                loss = closure()
        group_of = {id(p): group for group in self.param_groups for p in group["params"]}
        copied = [p for p in self.copied if p.grad is not None and p.device.type == "cpu"]
        eligible = [
            p
            for p in copied
            if p.numel() >= COMPILED_STEP_MIN_NUMEL and self._covered(group_of[id(p)]) and not p.grad.is_sparse
        ]
        fused = ADAM_STEP_WITH_COPY.compiled if eligible else None
        passed = eligible if fused is not None else []
        through_pass = {id(p) for p in passed}
        self._adam_steps(
            [p for group in self.param_groups for p in group["params"] if p.grad is not None and id(p) not in through_pass]
        )
        for index, p in enumerate(passed):
            try:
                self._step_with_copy(p, group_of[id(p)], fused)  # type: ignore[arg-type]
            except Exception as error:  # compilation failed (the first call compiles): Adam's step and a cast from now on
                ADAM_STEP_WITH_COPY.disable(error, instead="using Adam's step and a cast")
                self._adam_steps(passed[index:])
                through_pass = {id(p) for p in passed[:index]}
                break
        for p in copied:
            if id(p) not in through_pass:
                self._store_copy(p, p.detach().to(th.bfloat16))
        return loss

    def _adam_steps(self, params: list[nn.Parameter]) -> None:
        """
        Adam's own step of ``params`` alone, with float32 gradients (a copied parameter may hold a bfloat16 one: see
        ``EnsembleLinear``); the other parameters' gradients are held back meanwhile.
        """
        for p in params:
            if p.grad is not None and p.grad.dtype != p.dtype:
                p.grad = p.grad.to(p.dtype)
        wanted = {id(p) for p in params}
        held = [(p, p.grad) for group in self.param_groups for p in group["params"] if id(p) not in wanted]
        for p, _ in held:
            p.grad = None
        try:
            super().step()
        finally:
            for p, grad in held:
                p.grad = grad

    def _step_with_copy(self, param: nn.Parameter, group: dict[str, Any], fused: Callable[..., None]) -> None:
        state = self.state[param]
        if len(state) == 0:  # as Adam initialises it (fused: the step count on the parameter's device)
            state["step"] = th.zeros((), dtype=th.float32, device=param.device)
            state["exp_avg"] = th.zeros_like(param, memory_format=th.preserve_format)
            state["exp_avg_sq"] = th.zeros_like(param, memory_format=th.preserve_format)
        step = float(state["step"]) + 1
        beta1, beta2 = group["betas"]
        lr = float(group["lr"])
        scalars = [lr / (1 - beta1**step), 1 - beta1, beta2, 1 - beta2, group["eps"], (1 - beta2**step) ** 0.5]
        scalars = th.tensor(scalars, dtype=th.float64).float()
        # (a new tensor each step: a graph that saved the previous copy keeps it as it was)
        copy = th.empty_like(param, dtype=th.bfloat16, memory_format=th.contiguous_format)
        # (the parameter detached: dynamo refuses a tensor whose gradient has another dtype; the storage is the same)
        fused(param.detach(), param.grad, state["exp_avg"], state["exp_avg_sq"], copy, scalars)
        state["step"] += 1  # (after the pass: a compilation that fails leaves the count to Adam's step)
        self._store_copy(param, copy)

    @staticmethod
    def _store_copy(param: nn.Parameter, copy: th.Tensor) -> None:
        param.bf16_copy = (weight_stamp(param), copy)  # type: ignore[attr-defined]


def weight_stamp(param: th.Tensor) -> tuple[int, int]:
    """What tells a parameter's later changes apart (``load_state_dict``, new storage): its version and storage."""
    return param._version, param.data_ptr()


def fresh_bf16_copy(param: th.Tensor) -> th.Tensor | None:
    """
    :param param: A parameter
    :return: The bfloat16 copy ``Bf16CopyAdam`` wrote with its last step, while the parameter is as that step left it
        (else ``None``)
    """
    copy = getattr(param, "bf16_copy", None)
    return copy[1] if copy is not None and copy[0] == weight_stamp(param) else None
