"""Numerical edge cases (documented in docs/numerics.md): identity and repeated knots,
a relative rotation of exactly π, extreme knot spacings, epoch-style times, and float32 bounds."""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
import torch

import torchspline as ts
from tests.conftest import KINDS, LIE_KINDS, make_spline, random_spline, random_walk_knots, single_threaded


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with single_threaded():
        yield


def identity_knots(kind, n, dtype=torch.float64):
    if kind == "rd":
        return (torch.zeros(n, 3, dtype=dtype),)
    eye3 = torch.eye(3, dtype=dtype).expand(n, 3, 3)
    if kind == "so3":
        return (eye3,)
    if kind == "se3":
        return (torch.eye(4, dtype=dtype).expand(n, 4, 4),)
    if kind == "se2":
        return (eye3,)
    if kind == "so2":
        return (torch.eye(2, dtype=dtype).expand(n, 2, 2),)
    return (eye3, torch.zeros(n, 3, dtype=dtype))


def identity_value(kind, m, dtype=torch.float64):
    size = {"rd": None, "so3": 3, "se2": 3, "so2": 2}.get(kind, 4)
    return torch.zeros(m, 3, dtype=dtype) if size is None else torch.eye(size, dtype=dtype).expand(m, size, size)


def check_finite_gradients(spline, t):
    """value..jerk and the analytic gradients w.r.t. the knots' tangents and the times are finite."""
    t = t.clone().requires_grad_()
    out = spline.evaluate(t, 3)
    loss = sum(x.sum() for x in (out.value, out.velocity, out.acceleration, out.jerk))
    parts = [spline.rotation, spline.position] if isinstance(spline, ts.SO3xR3Spline) else [spline]
    grads = torch.autograd.grad(loss, [p.delta for p in parts] + [t])
    for x in (out.value, out.velocity, out.acceleration, out.jerk, *grads):
        assert bool(torch.isfinite(x).all())
    return out


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("order", [2, 4, 7])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_identity_knots(kind, order, dtype):
    """All knots at the identity: the identity with zero derivatives, finite gradients (θ = 0 branches)."""
    spline = make_spline(kind, *identity_knots(kind, order + 3, dtype), order=order, dt=0.5, trainable=True)
    t = torch.linspace(spline.t0, spline.t_max, 23, dtype=dtype)
    out = check_finite_gradients(spline, t)
    assert torch.equal(out.value, identity_value(kind, 23, dtype))
    for x in (out.velocity, out.acceleration, out.jerk):
        assert torch.equal(x, torch.zeros_like(x))
    J = spline.jacobians(t, 2)
    assert all(bool(torch.isfinite(b).all()) for b in (J.value, J.velocity, J.acceleration))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("order", [3, 5])
def test_repeated_knots(kind, order):
    """Consecutive equal knots (d_j = 0): the curve rests there, matches the product rule, and the
    analytic gradients are finite."""
    knots = random_walk_knots(kind, 10, generator=torch.Generator().manual_seed(3))
    index = torch.tensor([0, 1, 2, 2, 2, 3, 4, 4, 5, 6])  # knots 2 and 4 repeated
    knots = tuple(k[index] for k in knots)
    spline = make_spline(kind, *knots, order=order, dt=0.4, trainable=True)
    t = torch.linspace(spline.t0, spline.t_max, 41, dtype=torch.float64)
    out = check_finite_gradients(spline, t)
    with torch.no_grad():
        product = spline.evaluate(t, 3, method="product")
    for a, b in zip((out.value, out.velocity, out.acceleration), (product.value, product.velocity, product.acceleration)):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    if order == 3:  # a segment whose k = 3 knots are all X_2: the curve stands still at X_2
        rest = torch.tensor([spline.t0 + 2.5 * spline.dt], dtype=torch.float64)
        at = spline.evaluate(rest, 1)
        torch.testing.assert_close(at.velocity, torch.zeros_like(at.velocity), atol=1e-15, rtol=0)


@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.48, -0.6, 0.64)])
def test_relative_rotation_of_exactly_pi(axis):
    """At a half turn between consecutive knots the sign of d_j is ambiguous: the spline takes the
    Log that so3.log returns (angle π, one of ±π·axis) and turns that way. The curve is a valid
    spline for that choice (it agrees with the product rule and reaches both knots' relation), its
    gradients are those of the chosen branch (finite), and a knot perturbed by ±1e-9 rad around
    the half turn can flip the direction of travel: the spline is discontinuous in its knots there."""
    a = torch.tensor(axis, dtype=torch.float64)
    half_turn = ts.so3.exp(math.pi * a)
    eye = torch.eye(3, dtype=torch.float64)
    knots = torch.stack([eye, eye, half_turn, half_turn, half_turn])
    d = ts.so3.log(knots[1].T @ knots[2])
    assert float(d.norm()) == pytest.approx(math.pi, abs=1e-12)
    assert float(d.abs().sub(math.pi * a.abs()).abs().max()) < 1e-12  # ±π·axis: either sign is a Log
    spline = ts.SO3Spline(knots, order=4, dt=1.0, trainable=True)
    t = torch.linspace(spline.t0, spline.t_max, 31, dtype=torch.float64)
    out = check_finite_gradients(spline, t)
    with torch.no_grad():
        product = spline.evaluate(t, 2, method="product")
    torch.testing.assert_close(out.velocity, product.velocity, atol=1e-12, rtol=0)
    # The body angular velocity stays along ±axis, in the direction of the chosen d.
    direction = out.velocity.detach() @ d / math.pi
    assert bool((direction >= -1e-12).all()) and float(direction.max()) > 1.0
    # Either side of π: the two nearby knots give curves turning in opposite directions.
    turns = []
    for eps in (-1e-9, 1e-9):
        near = knots.clone()
        near[2:] = ts.so3.exp((math.pi + eps) * a)
        mid = ts.SO3Spline(near, order=4, dt=1.0, trainable=False).evaluate(torch.tensor([1.5], dtype=torch.float64), 1)
        turns.append(float(mid.velocity[0] @ a))
    assert turns[0] * turns[1] < 0


@pytest.mark.parametrize("kind", ["so2", "se2"])
def test_planar_relative_rotation_of_exactly_pi(kind):
    """The planar half turn: so2.log returns +π for it (never -π), so the spline turns counter-clockwise
    through it (ω ≥ 0 and d = +π), agrees with the product rule, has finite gradients, and a knot
    perturbed by ±1e-9 rad around the half turn flips the direction of travel."""

    def knots_at(angle):
        R = ts.so2.exp(torch.tensor([[0.0], [0.0], [angle], [angle], [angle]], dtype=torch.float64))
        if kind == "so2":
            return R
        p = torch.tensor([[0.0, 0.0], [0.5, 0.0], [1.0, 1.0], [1.5, 1.0], [2.0, 1.0]], dtype=torch.float64)
        return ts.se2.from_rotation_translation(R, p)

    knots = knots_at(math.pi)
    rotations = knots[..., :2, :2]
    d = ts.so2.log(rotations[1].T @ rotations[2])
    assert float(d) == pytest.approx(math.pi, abs=1e-12)
    spline = make_spline(kind, knots, order=4, dt=1.0, trainable=True)
    t = torch.linspace(spline.t0, spline.t_max, 31, dtype=torch.float64)
    out = check_finite_gradients(spline, t)
    with torch.no_grad():
        product = spline.evaluate(t, 2, method="product")
    torch.testing.assert_close(out.velocity, product.velocity, atol=1e-12, rtol=0)
    omega = out.velocity.detach()[..., -1]
    assert bool((omega >= -1e-12).all()) and float(omega.max()) > 1.0
    turns = []
    for eps in (-1e-9, 1e-9):
        mid = make_spline(kind, knots_at(math.pi + eps), order=4, dt=1.0).evaluate(torch.tensor([1.5], dtype=torch.float64), 1)
        turns.append(float(mid.velocity[0, -1]))
    assert turns[0] * turns[1] < 0


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dt", [1e-6, 1e6])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_extreme_knot_spacing(kind, dt, dtype):
    """dt = 1e-6 s and 1e6 s: the same curve as dt = 1 at scaled times, derivatives scaled by dt⁻ʳ."""
    knots = random_walk_knots(kind, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    unit = make_spline(kind, *knots, order=4, dt=1.0)
    scaled = make_spline(kind, *(k.to(dtype) for k in knots), order=4, dt=dt)
    s = torch.linspace(0.0, unit.t_max, 37, dtype=torch.float64)
    ref = unit.evaluate(s, 3)
    out = scaled.evaluate((s * dt).to(dtype).clamp(max=scaled.t_max), 3)
    tol = 2e-5 if dtype == torch.float32 else 1e-12
    for r, (a, b) in enumerate(
        zip((out.value, out.velocity, out.acceleration, out.jerk), (ref.value, ref.velocity, ref.acceleration, ref.jerk))
    ):
        scale = 1.0 + b.abs().amax()
        error = float(((a.double() * dt**r - b).abs() / scale).max())
        assert error < (10**r) * tol, (r, error)
    J = scaled.jacobians((s * dt).to(dtype).clamp(max=scaled.t_max), 2)
    assert bool(torch.isfinite(J.acceleration).all())


def test_epoch_times_do_not_degrade_u():
    """t0 ≈ 1.7e9 s: u = (t − t0)/dt − i is computed to ≤ 1 ulp of (t − t0)/dt whatever |t0| (the
    subtraction is exact); what absolute float64 times lose is their own rounding, ½ ulp(t) ≈ 1.2e-7 s
    — avoided by ts.seconds_since on integer nanoseconds."""
    g = torch.Generator().manual_seed(0)
    knots = ts.so3.exp(0.3 * torch.randn(40, 3, generator=g, dtype=torch.float64))
    for t0 in (0.0, 1.7e9, 1.7e9 + 0.123456789):
        spline = ts.SO3Spline(knots, order=4, dt=0.01, t0=t0, trainable=False)
        t = spline.t0 + torch.rand(200, generator=g, dtype=torch.float64) * (spline.t_max - spline.t0)
        start, u = spline.locate(t)
        for ti, ui, si in zip(t.tolist(), u.tolist(), start.tolist()):
            exact = (Fraction(ti) - Fraction(spline.t0)) / Fraction(spline.dt) - si
            assert abs(Fraction(ui) - exact) <= Fraction(2.0**-50) * 40  # ≤ ulp of (t − t0)/dt < 40

    # Integer nanoseconds → seconds since the recording's start: the same curve as t0 = 0.
    origin = 1_700_000_000_123_456_789
    offsets_ns = torch.randint(0, 350_000_000, (500,), generator=g)  # within 0.35 s
    relative = ts.seconds_since(origin + offsets_ns, origin)
    torch.testing.assert_close(relative, offsets_ns.double() / 1e9, atol=0, rtol=0)
    spline = ts.SO3Spline(knots, order=4, dt=0.01, t0=0.0, trainable=False)
    assert spline.evaluate(relative, 1).velocity.isfinite().all()
    # Absolute float64 seconds at the epoch lose ~1e-7 s before any spline math (int → float64 rounds
    # to 256 ns, /1e9 to ulp(1.7e9) = 2.4e-7 s).
    absolute = (origin + offsets_ns).double() / 1e9
    lost = (absolute - origin / 1e9 - relative).abs().max()
    assert 1e-8 < float(lost) <= 4e-7


def test_seconds_since_errors():
    with pytest.raises(TypeError, match="integer nanoseconds"):
        ts.seconds_since(torch.tensor([1.5]), 0)
    with pytest.raises(TypeError, match="origin_ns must be an int"):
        ts.seconds_since(torch.tensor([1]), 0.5)
    with pytest.raises(ValueError, match="2\\^53"):
        ts.seconds_since(torch.tensor([2**62]), 0)
    assert ts.seconds_since([10, 20], 10, dtype=torch.float32).dtype == torch.float32


def test_float32_epoch_times_are_refused():
    knots = ts.so3.exp(0.3 * torch.randn(10, 3, dtype=torch.float32))
    spline = ts.SO3Spline(knots, order=4, dt=0.01, t0=1.7e9, trainable=False)
    with pytest.raises(ValueError, match="cannot resolve the segment position"):
        spline.evaluate(torch.tensor([1.7e9 + 0.01], dtype=torch.float32), 1)


# float32 against float64 (relative to 1 + max|x|) for knot steps of 0.6 rad ("moderate") and 3.0 rad
# ("near_pi"), worst over the cases below, stated in docs/numerics.md with a factor ~2 margin.
# Measured (k = 4, 6; 3 seeds; dt = 0.1 s): value 5.7e-7 (planar kinds: 7.9e-7, SO2 near π), velocity
# 9.6e-7, acceleration 1.5e-6.
FLOAT32_BOUNDS = {"moderate": (1.2e-6, 2e-6, 3e-6), "near_pi": (1.2e-6, 2e-6, 3e-6)}


@pytest.mark.parametrize("kind", LIE_KINDS + ("rd",))
@pytest.mark.parametrize("steps", ["moderate", "near_pi"])
@pytest.mark.parametrize("order", [4, 6])
def test_float32_accuracy_bounds(kind, steps, order):
    step = 0.6 if steps == "moderate" else 3.0
    errors = [0.0, 0.0, 0.0]
    for seed in range(3):
        s64 = random_spline(kind, order=order, num_knots=12, step=step, seed=seed, dt=0.1, t0=0.0)
        s32 = make_spline(kind, *(k.float() for k in s64.knot_tensors()), order=order, dt=0.1)
        t = torch.linspace(s64.t0, s64.t_max, 301, dtype=torch.float64)
        a, b = s32.evaluate(t.float(), 2), s64.evaluate(t, 2)
        for r, (x32, x64) in enumerate(zip((a.value, a.velocity, a.acceleration), (b.value, b.velocity, b.acceleration))):
            errors[r] = max(errors[r], float(((x32.double() - x64).abs() / (1 + x64.abs().amax())).max()))
    for r, (error, bound) in enumerate(zip(errors, FLOAT32_BOUNDS[steps])):
        assert error < bound, (r, error)
