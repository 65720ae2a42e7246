"""
Process-wide settings that make CPU training faster (each opt-in, called by the scripts, never on import), and what
this PyTorch build's oneDNN runs.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import inspect
import warnings
from collections.abc import Iterator
from typing import Any

import torch as th

#: glibc ``mallopt`` parameters
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


#: glibc's defaults of those parameters (its dynamic mmap threshold aside)
_DEFAULT_MMAP_MAX = 65536
_DEFAULT_TRIM_THRESHOLD = 128 * 1024


def keep_freed_memory(enabled: bool = True, trim_threshold: int = 2**30) -> bool:
    """
    Make glibc's ``malloc`` keep freed memory for reuse instead of returning it to the system (as jemalloc or
    tcmalloc would, which PyTorch recommends on CPU): no allocation is served by ``mmap`` and up to
    ``trim_threshold`` bytes of free memory stay mapped.

    By default each tensor of more than a few MiB is a fresh ``mmap``, so the training step page-faults every
    activation and gradient of a wide critic anew. Measured on the paper's block of 60 updates (twin 2048x2048
    critics, batch 512, bf16, one thread; ``scripts/bench_learner.py``, separate runs): 13.8 s with glibc's defaults,
    12.6 s with this. The resident memory then stays at its peak.

    :param enabled: ``False`` puts glibc's default parameters back (the memory kept so far stays with the process, so
        this does not reproduce a run under the defaults: compare separate runs)
    :param trim_threshold: Bytes of free memory at the top of the heap kept mapped
    :return: Whether the settings were applied (``False`` where the C library is not glibc)
    """
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mmap_max, trim = (0, int(trim_threshold)) if enabled else (_DEFAULT_MMAP_MAX, _DEFAULT_TRIM_THRESHOLD)
    return bool(mallopt(_M_MMAP_MAX, mmap_max)) and bool(mallopt(_M_TRIM_THRESHOLD, trim))


def native_bf16(device: th.device | str) -> bool:
    """
    Whether bfloat16 products run on hardware support on ``device``: a CUDA GPU with bf16 (Ampere and later), a CPU
    for which oneDNN has bf16 kernels (AVX-512, AVX512-BF16, AMX). Elsewhere (an AVX2-only CPU) PyTorch emulates bf16:
    a matrix product measured 0.6-1.2 GFLOP/s in bf16 against 15-29 in float32 on one thread of such a CPU.

    :param device: The device the model trains on
    """
    device = th.device(device)
    if device.type == "cuda":
        return th.cuda.is_available() and th.cuda.is_bf16_supported()
    if device.type != "cpu":
        return True  # (not ours to judge)
    try:
        return bool(th.backends.mkldnn.is_available() and th.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


#: The ``mixed_precision`` of a model that does not set one: the native precision of its device
DEFAULT_MIXED_PRECISION = "auto"


def auto_mixed_precision(device: th.device | str) -> str | None:
    """
    What ``mixed_precision="auto"`` picks: ``"bf16"`` where ``device`` runs bfloat16 natively (``native_bf16``: a CPU
    with AVX-512, AVX512-BF16 or AMX, an Ampere or later GPU), ``None`` (float32) elsewhere, where bf16 is emulated and
    an update runs many times slower.

    :param device: The device the model trains on
    """
    return "bf16" if native_bf16(device) else None


def resolve_mixed_precision(setting: str | None, device: th.device | str) -> str | None:
    """
    :param setting: A model's ``mixed_precision``: ``"auto"``, ``"bf16"`` or ``None``
    :param device: The device the model trains on
    :return: The precision its policy runs in (``"bf16"`` or ``None``)
    """
    return auto_mixed_precision(device) if setting == "auto" else setting


def _takes_mixed_precision(policy_class: type) -> bool:
    """Whether the policy class (or one it passes its keyword arguments to) has a ``mixed_precision`` argument."""
    return any("mixed_precision" in inspect.signature(cls.__init__).parameters for cls in policy_class.__mro__)


@contextlib.contextmanager
def mixed_precision_resolved(model: Any) -> Iterator[str | None]:
    """
    While the model's policy is built (``_setup_model``), its ``policy_kwargs["mixed_precision"]`` is the resolved
    precision (``resolve_mixed_precision``, default ``"auto"``); afterwards it is the setting again, so that a saved
    model re-resolves ``"auto"`` on the device it is loaded on. Prints the choice when ``"auto"`` made it and the model
    is verbose.

    :param model: An algorithm with ``policy_kwargs``, ``device`` and ``verbose``
    :return: (as the context's value) the resolved precision
    """
    if "mixed_precision" not in model.policy_kwargs and not _takes_mixed_precision(model.policy_class):
        yield None  # a policy of another library
        return
    setting = model.policy_kwargs.get("mixed_precision", DEFAULT_MIXED_PRECISION)
    resolved = resolve_mixed_precision(setting, model.device)
    if setting == "auto" and model.verbose >= 1:
        print(f"mixed_precision='auto' on {th.device(model.device)}: {resolved or 'float32'}")
    model.policy_kwargs = {**model.policy_kwargs, "mixed_precision": resolved}
    try:
        yield resolved
    finally:
        model.policy_kwargs = {**model.policy_kwargs, "mixed_precision": setting}


#: The warning when ``mixed_precision="bf16"`` trains on a device that only emulates bfloat16
EMULATED_BF16_WARNING = (
    "mixed_precision='bf16' on {device}, which has no native bfloat16 kernels (a CPU without AVX-512, AVX512-BF16 or "
    "AMX, or a GPU before Ampere): PyTorch emulates bf16 there, and an update runs many times slower than in float32 "
    "(measured on an AVX2 CPU: matrix products about 25x, the image agent's update 6-8x). Use mixed_precision=None on "
    "this machine."
)


def warn_if_emulated_bf16(policy: th.nn.Module, device: th.device | str) -> None:
    """
    Warn (``EMULATED_BF16_WARNING``) when ``policy`` asks for ``mixed_precision="bf16"`` on a device without native
    bf16 (``native_bf16``).

    :param policy: The model's policy (its ``mixed_precision`` attribute, where it has one)
    :param device: The device the model trains on
    """
    if getattr(policy, "mixed_precision", None) == "bf16" and not native_bf16(device):
        warnings.warn(EMULATED_BF16_WARNING.format(device=th.device(device)), stacklevel=3)


def onednn_runs(op: str, dtype: th.dtype) -> bool:
    """
    Whether oneDNN's fused operator ``th.ops.mkldnn.<op>`` is in this PyTorch build and runs ``dtype`` on this CPU.

    :param op: The operator's name (``"_linear_pointwise"``, ``"_convolution_pointwise_"``)
    :param dtype: ``torch.float32`` or ``torch.bfloat16``
    """
    try:
        in_build = th.backends.mkldnn.is_available() and hasattr(th.ops.mkldnn, op)
    except (AttributeError, RuntimeError):
        return False
    return bool(in_build and (dtype == th.float32 or native_bf16("cpu")))
