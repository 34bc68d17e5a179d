"""SO3Spline, SE3Spline, SO3xR3Spline, SE2Spline and SO2Spline: recursive vs product rule, finite differences, continuity,
identity knots, left invariance and batch semantics, for orders 2..7.

The max |recursive - product| per kind and order is printed with ``pytest -s -k recursive_equals``.
"""

import numpy as np
import pytest
import torch

import torchspline as ts

from ..conftest import KINDS, LIE_KINDS, ORDERS, interior_times, random_spline, tangent_difference

DERIVS = ("velocity", "acceleration", "jerk")


@pytest.mark.parametrize("kind", LIE_KINDS)
@pytest.mark.parametrize("k", ORDERS)
@pytest.mark.parametrize("step", [0.6, 3.0])
def test_recursive_equals_product(kind, k, step, generator):
    """Theorems 5.2/5.3 and the jerk recursion agree with the product rule (eq. 30/32) to 1e-10.

    step = 3.0 draws relative rotations of up to ~π between consecutive knots."""
    spline = random_spline(kind, order=k, num_knots=k + 4, batch=(2,), seed=k, step=step)
    t = torch.linspace(spline.t0, spline.t_max, 101, dtype=torch.float64)
    a = spline.evaluate(t, derivatives=3, method="recursive")
    b = spline.evaluate(t, derivatives=3, method="product")
    errors = {name: float((getattr(a, name) - getattr(b, name)).abs().max()) for name in ("value",) + DERIVS}
    print(f"{kind} k={k} step={step}: max|recursive - product| = {errors}")
    assert max(errors.values()) < 1e-10, errors


@pytest.mark.parametrize("kind", LIE_KINDS)
@pytest.mark.parametrize("k", ORDERS)
def test_derivatives_match_central_differences(kind, k, generator):
    """velocity ≈ tangent(X(t-h), X(t+h))/2h; acceleration and jerk ≈ central differences of the
    lower derivative, all inside a segment (order-4 jerk jumps at knots)."""
    spline = random_spline(kind, order=k, num_knots=k + 3, batch=(2,), seed=10 + k)
    t = interior_times(spline, 40, generator)
    h = 1e-5 * spline.dt
    out = spline.evaluate(t, derivatives=3)
    lo, hi = spline.evaluate(t - h, derivatives=3), spline.evaluate(t + h, derivatives=3)
    fd_velocity = tangent_difference(kind, lo.value, hi.value) / (2 * h)
    assert torch.allclose(out.velocity, fd_velocity, atol=1e-7, rtol=1e-6)
    assert torch.allclose(out.acceleration, (hi.velocity - lo.velocity) / (2 * h), atol=1e-6, rtol=1e-6)
    assert torch.allclose(out.jerk, (hi.acceleration - lo.acceleration) / (2 * h), atol=1e-5, rtol=1e-6)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k", ORDERS)
def test_continuous_across_knot_boundaries(kind, k):
    """Value and derivatives up to order k-2 agree at u = 1 of segment i and u = 0 of segment i+1;
    derivative k-1 (a C^{k-2} spline's first discontinuous one) does jump."""
    spline = random_spline(kind, order=k, num_knots=k + 4, seed=20 + k)
    segments = spline.num_knots - k + 1
    i = torch.arange(segments - 1)
    R = min(3, k - 1)
    knots = spline.knot_tensors()
    fields = ("value", "velocity", "acceleration", "jerk")
    left = spline.evaluate_segments(knots, i, torch.ones(segments - 1, dtype=torch.float64), R, "recursive")
    right = spline.evaluate_segments(knots, i + 1, torch.zeros(segments - 1, dtype=torch.float64), R, "recursive")
    for r in range(R + 1):
        gap = (getattr(left, fields[r]) - getattr(right, fields[r])).abs().max()
        if r <= k - 2:
            assert gap < 1e-11, (r, float(gap))
        else:
            assert gap > 1e-3, (r, float(gap))


@pytest.mark.parametrize("kind", LIE_KINDS)
@pytest.mark.parametrize("k", [2, 4, 7])
@pytest.mark.parametrize("method", ["recursive", "product"])
def test_identity_knots(kind, k, method):
    spline = random_spline(kind, order=k, num_knots=k + 2)
    n = spline.knots.shape[-1]
    eye = torch.eye(n, dtype=torch.float64).expand(k + 2, n, n)
    if kind == "so3xr3":
        spline = ts.SO3xR3Spline(eye[..., :3, :3], torch.zeros(k + 2, 3, dtype=torch.float64), order=k)
    else:
        spline = type(spline)(eye.clone(), order=k)
    out = spline.evaluate(torch.linspace(0, spline.t_max, 13, dtype=torch.float64), derivatives=3, method=method)
    assert torch.equal(out.value, torch.eye(out.value.shape[-1], dtype=torch.float64).expand_as(out.value))
    for name in DERIVS:
        assert torch.count_nonzero(getattr(out, name)) == 0


@pytest.mark.parametrize("kind", ["so3", "se3", "se2", "so2"])
@pytest.mark.parametrize("k", [2, 4, 6])
def test_left_invariance(kind, k, generator):
    """The spline of (A·X_n) is A·(spline of X_n), with the same body velocity, acceleration, jerk."""
    spline = random_spline(kind, order=k, seed=30 + k)
    if kind in ("se2", "so2"):
        A = ts.so2.exp(torch.tensor([2.4], dtype=torch.float64))
        if kind == "se2":
            A = ts.se2.from_rotation_translation(A, torch.tensor([1.0, -2.0], dtype=torch.float64))
    else:
        A = ts.so3.exp(torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64))
    if kind == "se3":
        A = ts.se3.from_rotation_translation(A, torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    moved = type(spline)(A @ spline.knots, order=k, dt=spline.dt, t0=spline.t0)
    t = interior_times(spline, 20, generator)
    a, b = spline.evaluate(t, derivatives=3), moved.evaluate(t, derivatives=3)
    assert torch.allclose(A @ a.value, b.value, atol=1e-12)
    for name in DERIVS:
        assert torch.allclose(getattr(a, name), getattr(b, name), atol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("batch", [(1,), (3, 1, 2)])
def test_batch_equals_each_trajectory_alone(kind, batch, generator):
    spline = random_spline(kind, order=5, batch=batch, seed=40)
    t_shared = interior_times(spline, 7, generator)
    t_per = torch.stack([interior_times(spline, 7, generator) for _ in range(int(np.prod(batch)))]).reshape(*batch, 7)
    shared, per = spline.evaluate(t_shared, derivatives=3), spline.evaluate(t_per, derivatives=3)
    repeated = spline.evaluate(t_shared.expand(*batch, 7), derivatives=3)
    for name in ("value",) + DERIVS:
        assert getattr(shared, name).shape[: len(batch) + 1] == (*batch, 7)
        assert torch.allclose(getattr(shared, name), getattr(repeated, name), atol=1e-13, rtol=0)
    for idx in np.ndindex(*batch):
        knots = [k[idx] for k in _knot_tensors(spline)]
        alone = type(spline)(*knots, order=5, dt=spline.dt, t0=spline.t0)
        a, b = alone.evaluate(t_shared, derivatives=3), alone.evaluate(t_per[idx], derivatives=3)
        for name in ("value",) + DERIVS:
            assert torch.allclose(getattr(shared, name)[idx], getattr(a, name), atol=1e-13, rtol=0)
            assert torch.allclose(getattr(per, name)[idx], getattr(b, name), atol=1e-13, rtol=0)


def test_per_trajectory_times_broadcast_against_the_batch(generator):
    spline = random_spline("so3", batch=(3, 1), seed=41)
    t = interior_times(spline, 8, generator).reshape(2, 4)  # (*Bt = (2,), M = 4) against *B = (3, 1)
    out = spline.evaluate(t)
    assert out.value.shape == (3, 2, 4, 3, 3) and out.velocity.shape == (3, 2, 4, 3)
    alone = spline.evaluate(t[1])
    assert alone.value.shape == (3, 1, 4, 3, 3)
    assert torch.allclose(out.value[:, 1], alone.value[:, 0], atol=1e-14)


def _knot_tensors(spline):
    return (spline.rotations, spline.positions) if isinstance(spline, ts.SO3xR3Spline) else (spline.knots,)


@pytest.mark.parametrize("kind", KINDS)
def test_float32_agrees_with_float64(kind, generator):
    """float32 agreement relative to 1 + |x| (dt = 0.7, knot steps ~0.6 rad). Measured over the six
    kinds: value ≤ 6.2e-7, velocity ≤ 9.6e-7, acceleration ≤ 2.7e-6, jerk ≤ 7.9e-6 (value and jerk:
    SE2); asserted with ~2.5-5x margin."""
    spline64 = random_spline(kind, order=5, batch=(2,), seed=50)
    spline32 = type(spline64)(*(k.float() for k in _knot_tensors(spline64)), order=5, dt=spline64.dt, t0=spline64.t0)
    t = torch.linspace(spline64.t0, spline64.t_max, 200, dtype=torch.float64)
    a, b = spline64.evaluate(t, derivatives=3), spline32.evaluate(t.float(), derivatives=3)
    bounds = {"value": 1.5e-6, "velocity": 3e-6, "acceleration": 1e-5, "jerk": 3e-5}
    for name, bound in bounds.items():
        x64, x32 = getattr(a, name), getattr(b, name)
        assert x32.dtype == torch.float32
        err = ((x32.double() - x64).abs() / (1 + x64.abs())).max()
        assert err < bound, (name, float(err))


@pytest.mark.parametrize("kind", KINDS)
def test_output_shapes_and_missing_derivatives(kind):
    spline = random_spline(kind, batch=(2,))
    t = torch.linspace(spline.t0, spline.t_max, 5, dtype=torch.float64)
    out = spline.evaluate(t, derivatives=0)
    assert out.velocity is None and out.acceleration is None and out.jerk is None
    out = spline.evaluate(t, derivatives=2)
    assert out.jerk is None
    value_shape = {"rd": (3,), "so3": (3, 3), "se3": (4, 4), "so3xr3": (4, 4), "se2": (3, 3), "so2": (2, 2)}[kind]
    tangent = {"rd": 3, "so3": 3, "se3": 6, "so3xr3": 6, "se2": 3, "so2": 1}[kind]
    assert out.value.shape == (2, 5, *value_shape)
    assert out.velocity.shape == out.acceleration.shape == (2, 5, tangent)
    empty = spline.evaluate(t[:0], derivatives=3)
    assert empty.value.shape == (2, 0, *value_shape) and empty.jerk.shape == (2, 0, tangent)


def test_so3xr3_parts_are_the_so3_and_rd_splines(generator):
    spline = random_spline("so3xr3", order=5, seed=60)
    t = interior_times(spline, 10, generator)
    out = spline.evaluate(t, derivatives=3)
    # Non-trainable like the split spline, so both take the same (no-graph) kernel path: the
    # analytic Function computes the basis weights with one more row, which rounds differently.
    rot = ts.SO3Spline(spline.rotations, order=5, dt=spline.dt, t0=spline.t0, trainable=False).evaluate(t, derivatives=3)
    pos = ts.RdSpline(spline.positions, order=5, dt=spline.dt, t0=spline.t0, trainable=False).evaluate(t, derivatives=3)
    assert torch.equal(out.value[..., :3, :3], rot.value) and torch.equal(out.value[..., :3, 3], pos.value)
    assert torch.equal(out.value[..., 3, :], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(10, 4))
    for name in DERIVS:
        assert torch.equal(getattr(out, name), torch.cat((getattr(pos, name), getattr(rot, name)), dim=-1))


def test_se3_velocity_is_the_body_twist(generator):
    """Ṫ = T ξ^ with ξ = [v, ω]: compare with a finite difference of the matrix itself."""
    spline = random_spline("se3", seed=70)
    t = interior_times(spline, 10, generator)
    h = 1e-6
    out = spline.evaluate(t, derivatives=1)
    T_dot = (spline.evaluate(t + h, 0).value - spline.evaluate(t - h, 0).value) / (2 * h)
    assert torch.allclose(out.value @ ts.se3.hat(out.velocity), T_dot, atol=1e-7)
    # and the translational velocity in the world frame is R v
    R = out.value[..., :3, :3]
    assert torch.allclose((R @ out.velocity[..., :3, None])[..., 0], T_dot[..., :3, 3], atol=1e-7)


def test_queries_at_t0_and_t_max(generator):
    spline = random_spline("so3", order=4, num_knots=7, seed=80)
    out = spline.evaluate(torch.tensor([spline.t0, spline.t_max], dtype=torch.float64), derivatives=2)
    # At t0 (u = 0 of segment 0) and t_max (u = 1 of the last segment) the spline is the closed form
    # R_i Exp(λ_1 d_1) Exp(λ_2 d_2) … with λ(0) = (5/6, 1/6, 0) and λ(1) = (1, 5/6, 1/6) for k = 4.
    K = spline.knots
    d = ts.so3.log(K[:-1].transpose(-1, -2) @ K[1:])
    expected_start = K[0] @ ts.so3.exp(5 / 6 * d[0]) @ ts.so3.exp(1 / 6 * d[1])
    expected_end = K[3] @ ts.so3.exp(d[3]) @ ts.so3.exp(5 / 6 * d[4]) @ ts.so3.exp(1 / 6 * d[5])
    assert torch.allclose(out.value[0], expected_start, atol=1e-14)
    assert torch.allclose(out.value[1], expected_end, atol=1e-14)
