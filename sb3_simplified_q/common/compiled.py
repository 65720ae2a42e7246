"""Functions compiled once per process with ``torch.compile``, run as they are where compilation fails."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch as th


class CompiledFunction:
    """
    ``fn`` compiled on its first call (``torch.compile(fn, dynamic=True, fullgraph=True)``: one compilation for all
    shapes, cached on disk by Inductor). Where compilation fails (no C++ compiler, say) it warns once and runs ``fn``
    itself from then on.

    ``fn`` must not change its inputs when the caller relies on ``__call__``'s retry: a call whose compiled code fails
    runs ``fn`` on the same inputs (the first call compiles, before any of the code runs). A function that changes
    its inputs takes ``compiled`` and ``disable`` instead, and falls back as it sees fit.

    :param fn: The function (tensors in, tensors out, no Python side effects)
    :param name: Its name in the warning
    """

    def __init__(self, fn: Callable[..., Any], name: str):
        self.fn = fn
        self.name = name
        self._compiled: Any = None  # None: not built yet; False: compilation failed

    @property
    def compiled(self) -> Callable[..., Any] | None:
        """The compiled function (``None`` once compilation failed)."""
        if self._compiled is None:
            self._compiled = th.compile(self.fn, dynamic=True, fullgraph=True)
        return self._compiled or None

    @property
    def available(self) -> bool:
        """Whether compilation has not failed (yet): the compiled code runs."""
        return self._compiled is not False

    def disable(self, error: BaseException, instead: str = "running it uncompiled") -> None:
        """
        Run ``fn`` itself from now on, and say why.

        :param error: What compilation raised
        :param instead: What runs instead, for the warning
        """
        self._compiled = False
        warnings.warn(f"{self.name} could not be compiled ({error}); {instead}", stacklevel=3)

    def __call__(self, *args: Any) -> Any:
        compiled = self.compiled
        if compiled is None:
            return self.fn(*args)
        try:
            return compiled(*args)
        except Exception as error:
            result = self.fn(*args)  # (an error of the inputs' own is raised here again, uncompiled)
            self.disable(error)
            return result
