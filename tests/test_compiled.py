import shutil

import pytest
import torch as th

from sb3_simplified_q.common import compiled
from sb3_simplified_q.common.compiled import CompiledFunction


def scaled_sum(x: th.Tensor, scale: th.Tensor) -> th.Tensor:
    if x.dim() != 2:
        raise ValueError(f"x must be 2-d, got {x.dim()}")
    return (x * scale).sum(dim=-1)


@pytest.mark.skipif(not any(map(shutil.which, ("g++", "c++"))), reason="torch.compile's CPU code needs a C++ compiler")
def test_compiled_function_computes_what_the_function_does():
    kernel = CompiledFunction(scaled_sum, "scaled_sum")
    for rows in (3, 7):  # (one compilation for both shapes: dynamic)
        x, scale = th.randn(rows, 5), th.randn(5)
        th.testing.assert_close(kernel(x, scale), scaled_sum(x, scale))
    assert kernel.available


def test_compiled_function_falls_back_once_compilation_fails(monkeypatch):
    calls = []

    def failing_compile(fn, **kwargs):
        def run(*args):
            calls.append(args)
            raise RuntimeError("no C++ compiler")

        return run

    monkeypatch.setattr(compiled.th, "compile", failing_compile)
    kernel = CompiledFunction(scaled_sum, "scaled_sum")
    x, scale = th.randn(3, 5), th.randn(5)
    with pytest.warns(UserWarning, match="scaled_sum could not be compiled \\(no C\\+\\+ compiler\\); running it uncompiled"):
        th.testing.assert_close(kernel(x, scale), scaled_sum(x, scale))
    assert not kernel.available and kernel.compiled is None
    th.testing.assert_close(kernel(x, 2 * scale), scaled_sum(x, 2 * scale))  # no second try, no second warning
    assert len(calls) == 1


def test_compiled_function_raises_the_inputs_own_error(monkeypatch):
    def compile_as_is(fn, **kwargs):
        return fn

    monkeypatch.setattr(compiled.th, "compile", compile_as_is)
    kernel = CompiledFunction(scaled_sum, "scaled_sum")
    with pytest.raises(ValueError, match="x must be 2-d"):
        kernel(th.randn(5), th.randn(5))
    assert kernel.available  # (an error of the inputs does not switch compilation off)
