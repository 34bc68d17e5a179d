"""torch.compile and TorchScript (part 4 of the Reliability issue).

- ``torch.compile`` of a user function around ``spline.evaluate`` works (fullgraph models:
  tests/splines/test_compile.py). Results agree with eager to ~2e-16 (inductor reorders
  floating-point ops, so not bit for bit). The value checks are skipped while dynamo traces; on the
  native backend the time range is still checked at run time, inside the locate operator.
  The supported fast path for the kernels themselves is ``ts.compile_kernels`` (docs/benchmarks.md
  "Performance"; tested in tests/splines/test_compiled.py). One compile here, skipped without
  inductor / a C++ compiler.
- TorchScript is not supported: ``torch.jit.script`` of a spline fails at compile time
  (``UnsupportedNodeError``: lambdas, autograd.Function, dataclasses); ``torch.jit.trace`` of
  ``evaluate`` fails too — on the native backend its sanity check (re-running the trace) fails
  (``TracingCheckError``), on the torch backend a spurious ValueError from the range check or a
  torch-internal RuntimeError (alias analysis has no schema for the ``scatter_`` in
  ``so3.to_quaternion``). The tests pin that tracing fails loudly rather than produce a trace that
  silently mis-evaluates other inputs (the native path calls the operators through torch.ops
  under tracing, so that they are recorded).
"""

from __future__ import annotations

import shutil
import time
import warnings

import pytest
import torch

import torchspline as ts

from ..conftest import random_walk_knots

F64 = torch.float64


def _spline():
    knots = random_walk_knots("so3", 10, (2,), F64, torch.Generator().manual_seed(0), step=0.6)
    return ts.SO3Spline(*knots, order=4, dt=0.3, t0=0.2, trainable=False)


def _inductor_available() -> bool:
    if shutil.which("c++") is None and shutil.which("g++") is None:
        return False
    try:
        import torch._inductor  # noqa: F401  (importable: inductor is usable)
    except Exception:
        return False
    return True


@pytest.mark.skipif(not _inductor_available(), reason="torch.compile (inductor) needs a C++ compiler on CPU")
def test_torch_compile_of_evaluate_matches_eager():
    spline = _spline()
    t1 = torch.linspace(spline.t0, spline.t_max, 40, dtype=F64)
    t2 = spline.t0 + torch.rand(40, generator=torch.Generator().manual_seed(1), dtype=F64) * (spline.t_max - spline.t0)
    torch._dynamo.reset()
    try:
        compiled = torch.compile(lambda t: spline.evaluate(t, 2).velocity)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            start = time.perf_counter()
            first = compiled(t1)
            seconds = time.perf_counter() - start
            second = compiled(t2)  # same shapes, new values: no recompilation needed, still right
            for got, t in ((first, t1), (second, t2)):
                torch.testing.assert_close(got, spline.evaluate(t, 2).velocity, rtol=1e-12, atol=1e-12)
            if ts.get_kernels() == "native":
                with pytest.raises(ValueError, match=r"\[t0, t_max\]"):
                    compiled(t1 + 100.0)  # the range check is part of the locate operator, compiled too
            else:  # the torch path skips it while dynamo traces (as under ts.unchecked()): clamped
                torch.testing.assert_close(compiled(t1 + 100.0), compiled(torch.full_like(t1, spline.t_max)))
        print(
            f"\ntorch.compile(evaluate): first call {seconds:.1f} s; max |compiled - eager| "
            f"{float((first - spline.evaluate(t1, 2).velocity).abs().max()):.2g}"
        )
    finally:
        torch._dynamo.reset()


def test_torchscript_script_is_unsupported():
    with pytest.raises(Exception) as info:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.jit.script(_spline())
    print(f"\ntorch.jit.script(SO3Spline): {type(info.value).__name__}: {str(info.value).splitlines()[0]}")


def test_torchscript_trace_fails_or_is_exact():
    """torch.jit.trace either refuses (today: ValueError) or, if it ever succeeds, must evaluate
    new times exactly like eager and still reject times outside [t0, t_max]."""
    spline = _spline()
    t = torch.linspace(spline.t0, spline.t_max, 30, dtype=F64)
    t_new = (t * 0.7 + 0.3 * spline.t0).flip(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            with torch.no_grad():
                traced = torch.jit.trace(lambda x: spline.evaluate(x, 2).velocity, (t,))
        except Exception as error:
            print(f"\ntorch.jit.trace(evaluate): {type(error).__name__}: {str(error).splitlines()[0][:200]}")
            return
        with torch.no_grad():
            assert torch.equal(traced(t_new), spline.evaluate(t_new, 2).velocity), "the trace mis-evaluates new times"
            with pytest.raises(Exception):
                traced(t + 100.0)
