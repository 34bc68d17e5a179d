"""The per-call native operators (csrc/knot_ops.cpp) against their torch twins and independent oracles.

- ``lie_differences``: Log(X_m⁻¹ X_{m+1}) against the torch groups' log (quaternion based), with
  relative rotations near 0 and near π; and Exp(d_m) reproducing X_m⁻¹ X_{m+1}.
- ``lie_retract`` / :class:`NativeRetract`: Exp(δ)·X̄ against the torch retraction, its backward by
  ``gradcheck`` (finite differences) and the double backward by ``gradgradcheck``.
- ``lie_check`` and ``kind.check_knots``: each failure (non-finite, not orthonormal, reflection,
  SE(n) last row) detected, with the torch checks' messages.
- ``locate``: segment indices and unit times bit for bit equal to the torch ops'
  (TimeGrid.segment_start / normalized_time) in float64 and float32, boundaries included; the
  range and finiteness errors with the Python messages; ``ts.unchecked()`` clamps.
"""

from __future__ import annotations

import math

import pytest
import torch

import torchspline as ts
from torchspline.splines import _native
from torchspline.splines._lie_group import knot_differences

pytestmark = [
    pytest.mark.one_backend,
    pytest.mark.skipif(not ts.native_available(), reason="the native extension is not built"),
]
F64, F32 = torch.float64, torch.float32
GROUPS = ("so3", "se3", "so2", "se2")


def _ops():
    return torch.ops.torchspline


def _knots(kind, N=12, batch=2, dtype=F64, seed=0, scale=1.2):
    g = torch.Generator().manual_seed(seed)
    tangents = scale * torch.randn(batch, N, kind.tangent_dim, generator=g, dtype=F64)
    return kind.from_tangents(tangents).to(dtype).contiguous()


@pytest.mark.parametrize("name", GROUPS)
@pytest.mark.parametrize("dtype", (F64, F32))
def test_knot_differences_match_the_torch_log_near_zero_and_near_pi(name, dtype):
    kind = ts.kind_by_name(name)
    G = kind.group
    X = _knots(kind, dtype=F64)
    # Relative rotations of ~1e-6 rad, and of π − 1e-4 and exactly π about the first axis.
    tiny = 1e-6 * torch.ones(kind.tangent_dim, dtype=F64)
    X[0, 3] = X[0, 2] @ G.exp(tiny)
    w = torch.zeros(kind.tangent_dim, dtype=F64)
    w[-1 if name in ("so2", "se2") else (3 if name == "se3" else 0)] = math.pi - 1e-4
    X[0, 6] = X[0, 5] @ G.exp(w)
    X = X.to(dtype).contiguous()
    gid = _native.GROUP_IDS[G.name]
    got = _ops().lie_differences(gid, X)
    tol = 1e-12 if dtype == F64 else 2e-5
    torch.testing.assert_close(got, knot_differences(G, X), rtol=tol, atol=tol)
    # An independent check: Exp of each difference is the relative motion.
    relative = G.inverse(X[..., :-1, :, :]) @ X[..., 1:, :, :]
    torch.testing.assert_close(G.exp(got), relative, rtol=tol, atol=tol)


def test_the_half_turn_difference_has_angle_pi():
    R = torch.stack((torch.eye(3, dtype=F64), torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64))))[None].contiguous()
    d = _ops().lie_differences(0, R)
    torch.testing.assert_close(d.norm(dim=-1), torch.full((1, 1), math.pi, dtype=F64), rtol=1e-15, atol=1e-15)
    torch.testing.assert_close(ts.so3.exp(d), R[:, 1:], rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("name", GROUPS)
def test_retraction_and_its_backward(name):
    kind = ts.kind_by_name(name)
    gid = _native.GROUP_IDS[kind.group.name]
    base = _knots(kind, N=5)
    delta = 0.4 * torch.randn(2, 5, kind.tangent_dim, generator=torch.Generator().manual_seed(1), dtype=F64)
    torch.testing.assert_close(_ops().lie_retract(gid, delta, base), kind.retract(base, delta), rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(_ops().lie_retract(gid, delta, None), kind.group.exp(delta), rtol=1e-14, atol=1e-14)

    def native(d, b):
        return _native.NativeRetract.apply(kind.group.name, d, b, kind.retract)

    leaf = delta.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d: native(d, base), (leaf,), eps=1e-6, atol=1e-8)
    assert torch.autograd.gradgradcheck(lambda d: native(d, base), (leaf,), eps=1e-6, atol=1e-7)
    exp_only = _native.NativeRetract.apply
    assert torch.autograd.gradcheck(lambda d: exp_only(kind.group.name, d, None, lambda b, x: kind.group.exp(x)), (leaf,))


def test_a_trainable_spline_steps_through_the_native_retraction():
    spline = ts.SO3Spline(_knots(ts.kind_by_name("so3"), N=8, batch=1)[0], order=4, dt=0.5)
    with torch.no_grad():
        spline.delta.normal_(0, 0.2, generator=torch.Generator().manual_seed(2))
    knots = spline.knots
    assert type(knots.grad_fn).__name__ == "NativeRetractBackward"
    torch.testing.assert_close(knots, ts.so3.exp(spline.delta) @ spline.base_knots, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("name", GROUPS)
def test_knot_checks_find_each_failure_with_the_torch_messages(name):
    kind = ts.kind_by_name(name)
    gid = _native.GROUP_IDS[kind.group.name]
    X = _knots(kind, N=6)
    nonfinite, ortho, det, last_row = _ops().lie_check(gid, X).tolist()
    assert nonfinite == 0 and ortho < 1e-14 and abs(det - 1) < 1e-14 and last_row == 0
    kind.check_knots(X, "knots")  # no error
    r = 3 if name in ("so3", "se3") else 2

    bad = X.clone()
    bad[1, 2, 0, 0] = float("nan")
    assert _ops().lie_check(gid, bad)[0] == 1
    with pytest.raises(ValueError, match=r"knots contains non-finite values \(first at index \[1, 2, 0, 0\]\)"):
        kind.check_knots(bad, "knots")

    bad = X.clone()
    bad[0, 4, :r, :r] *= 1.01
    assert _ops().lie_check(gid, bad)[1] == pytest.approx(1.01**2 - 1, rel=1e-9)
    with pytest.raises(ValueError, match="not rotation matrices"):
        kind.check_knots(bad, "knots")

    bad = X.clone()
    bad[0, 1, 0, :r] *= -1  # a reflection: orthonormal, det -1
    assert _ops().lie_check(gid, bad)[2] == pytest.approx(-1.0, abs=1e-12)
    with pytest.raises(ValueError, match="reflections"):
        kind.check_knots(bad, "knots")

    if name in ("se3", "se2"):
        bad = X.clone()
        bad[1, 0, r, 0] = 1e-3
        assert _ops().lie_check(gid, bad)[3] == pytest.approx(1e-3)
        with pytest.raises(ValueError, match="last row differs"):
            kind.check_knots(bad, "knots")


def _grid(order=4, dt=0.1, t0=0.3, num_knots=20):
    return ts.splines.TimeGrid(order, dt, t0, num_knots)


@pytest.mark.parametrize("dtype", (F64, F32))
def test_locate_equals_the_torch_ops_bit_for_bit(dtype):
    grid = _grid()
    g = torch.Generator().manual_seed(3)
    t = (grid.t0 + torch.rand(3, 500, generator=g, dtype=F64) * (grid.t_max - grid.t0)).to(dtype)
    knot_times = grid.t0 + grid.dt * torch.arange(grid.num_knots - grid.order + 2, dtype=F64)
    t[0, : knot_times.numel()] = knot_times.to(dtype)  # every knot time: the floor's edge cases
    t[1, 0], t[1, 1] = grid.t0, grid.t_max
    start, u = _native.locate(grid, t, True)
    expected_start = grid.segment_start(t)
    assert torch.equal(start, expected_start)
    assert torch.equal(u, grid.normalized_time(t, expected_start))
    assert int(start.max()) == grid.num_knots - grid.order and float(u[1, 1]) == 1.0


def test_locate_raises_with_the_python_messages_and_clamps_when_unchecked():
    grid = _grid()
    t = torch.linspace(grid.t0, grid.t_max, 7, dtype=F64)
    inside_slack = t.clone()
    inside_slack[-1] = grid.t_max + 0.5 * grid.time_slack(F64)
    _native.locate(grid, inside_slack, True)  # rounding-size excess is accepted
    outside = t.clone()
    outside[3] = grid.t_max + 0.25
    expected = rf"query times must lie in \[t0, t_max\] = \[{grid.t0!r}, {grid.t_max!r}\], got values in"
    with pytest.raises(ValueError, match=expected):
        _native.locate(grid, outside, True)
    nan = t.clone()
    nan[2] = float("nan")
    with pytest.raises(ValueError, match=r"query times t contains non-finite values \(first at index \[2\]\)"):
        _native.locate(grid, nan, True)
    start, u = _native.locate(grid, outside, False)
    assert int(start[3]) == grid.num_knots - grid.order and float(u[3]) == 1.0
    spline = ts.SO3Spline(_knots(ts.kind_by_name("so3"), N=20, batch=1)[0], order=4, dt=0.1, t0=0.3, trainable=False)
    with ts.unchecked():
        clamped = spline.evaluate(outside, 0).value[3]
    torch.testing.assert_close(clamped, spline.evaluate(t[-1:], 0).value[0], rtol=1e-14, atol=1e-14)
