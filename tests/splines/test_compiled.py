"""The opt-in torch.compile kernels (ts.compile_kernels) against the eager kernels.

One spline kind and order only: each graph compiles for ~10 s on 2 cores. The eager kernels are
themselves checked against the product rule, finite differences and gradcheck elsewhere.
"""

from __future__ import annotations

import shutil

import pytest
import torch

import torchspline as ts
from torchspline.splines import _compiled, _lie_group


@pytest.fixture
def compiled():
    ts.compile_kernels(True)
    yield
    ts.compile_kernels(False)


def _spline_and_times():
    g = torch.Generator().manual_seed(0)
    knots = ts.so3.exp(torch.randn(2, 12, 3, generator=g, dtype=torch.float64))
    spline = ts.SO3Spline(knots, order=4, dt=0.5)
    with torch.no_grad():
        spline.delta.normal_(0, 0.1, generator=g)
    t = spline.t0 + torch.rand(2, 45, generator=g, dtype=torch.float64) * (spline.t_max - spline.t0)
    cot = [torch.randn(2, 45, 3, 3, generator=g, dtype=torch.float64)] + [
        torch.randn(2, 45, 3, generator=g, dtype=torch.float64) for _ in range(2)
    ]
    return spline, t, cot


def _run(spline, t, cot):
    t = t.clone().requires_grad_(True)
    spline.zero_grad()
    out = spline.evaluate(t, 2)
    values = [out.value, out.velocity, out.acceleration]
    sum((v * c).sum() for v, c in zip(values, cot)).backward()
    return [v.detach() for v in values] + [spline.delta.grad.clone(), t.grad]


@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None, reason="inductor needs a C++ compiler")
def test_compiled_kernels_equal_eager(compiled, monkeypatch):
    spline, t, cot = _spline_and_times()
    ts.compile_kernels(False)
    expected = _run(spline, t, cot)
    ts.compile_kernels(True)
    # 2 trajectories × 8 queries per chunk: 6 chunks, the last one zero-padded to the same shape.
    monkeypatch.setattr(_lie_group, "CHUNK_ELEMENTS", 16)
    monkeypatch.setattr(_lie_group, "MIN_CHUNK_QUERIES", 1)
    calls = []
    original = _compiled._compiled
    monkeypatch.setattr(_compiled, "_compiled", lambda fn: calls.append(fn.__name__) or original(fn))
    with _no_warning():  # a failed compilation would warn and fall back silently otherwise
        got = _run(spline, t, cot)
    assert {"chunk_forward", "chunk_backward"} <= set(calls)  # both kernels went through torch.compile
    for x, y in zip(got, expected):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)


class _no_warning:
    def __enter__(self):
        import warnings

        self._catch = warnings.catch_warnings()
        self._catch.__enter__()
        warnings.simplefilter("error", RuntimeWarning)

    def __exit__(self, *exc):
        self._catch.__exit__(*exc)


def test_failed_compilation_falls_back_to_eager(compiled, monkeypatch):
    spline, t, cot = _spline_and_times()
    ts.set_kernels("torch")  # the failed call finishes on the eager torch functions
    expected = _run(spline, t, cot)
    ts.compile_kernels(True)

    def broken(fn):
        def fail(*args):
            raise RuntimeError("no C++ compiler (simulated)")

        return fail

    monkeypatch.setattr(_compiled, "_compiled", broken)
    with pytest.warns(RuntimeWarning, match="on the eager torch kernels"):
        got = _run(spline, t, cot)
    assert not ts.kernels_compiled()
    for x, y in zip(got, expected):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


def test_compiled_kernels_are_off_by_default_and_skip_recorded_evaluations(compiled):
    spline, _, _ = _spline_and_times()
    ts.compile_kernels(False)
    assert ts.get_kernels() == ("native" if ts.native_available() else "torch")
    assert not getattr(spline.kernel, "compiled", False)
    with torch.no_grad():
        assert not ts.kernels_compiled()
    ts.compile_kernels(True)
    assert ts.get_kernels() == "compiled" and spline.kernel.compiled  # the spline follows the backend
    with torch.no_grad():  # evaluate under no_grad, and inside the analytic Function
        assert _compiled.active(spline.kernel.compiled)
    with torch.enable_grad():  # backward="autograd" / create_graph=True record the eager ops
        assert not _compiled.active(spline.kernel.compiled)


def test_set_kernels_selects_the_backend_and_rejects_unknown_names():
    assert ts.get_kernels() == ("native" if ts.native_available() else "torch")  # the default
    with pytest.raises(ValueError, match="kernels must be one of"):
        ts.set_kernels("fortran")
    ts.set_kernels("compiled")
    try:
        assert ts.kernels_compiled()
    finally:
        ts.set_kernels("torch")
    assert not ts.kernels_compiled()
