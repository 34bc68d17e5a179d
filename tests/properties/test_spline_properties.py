"""Spline properties over every kind × order 2..7 × batch shape (), (1,), (3, 1, 2) × dtype (pytest
parameters), with knots whose steps mix uniform rotations, random tangents, near-identity (1e-7),
identity and near-π (π - 1e-6) relative motions (see strategies.py):

- the recursion (Sommer et al. Thm 5.2/5.3 + jerk) equals the product rule (eq. 30/32);
- invariance: left-multiplying the knots by a fixed A moves the curve to A·X(t) with the same body
  derivatives (SO3, SE3, SE2, SO2); right-multiplying by B gives X(t)·B with body derivatives
  Ad_{B⁻¹}(·) (SO2: unchanged, Ad = 1);
  for SO3xR3 the affine map (R, p) → (R_A R, R_A p + t_A), i.e. left-multiplication by the SE(3)
  element A = [[R_A, t_A], [0, 1]], gives A·X(t) with translational (world) derivatives R_A·(·) and
  unchanged rotational (body) ones, since the position spline is affine-invariant (its basis is a
  partition of unity); right-multiplying only the rotations by R_B gives R(t) R_B and R_Bᵀ ω, p(t)
  unchanged; for Rd any affine map p → L p + c gives L p(t) + c and L·(derivatives);
- a batched spline equals each trajectory's spline alone, for shared (M,) and per-trajectory
  (*B, M) query times, and for times (2, *B, M) with more batch dimensions than the knots, which
  broadcast against them (docs/usage.md).

Errors are relative, |a - b| / (1 + max|b| + S_r) per query point, with S_r = rate^r + (1 + P)/dt^r
the size of the terms the r-th derivative is computed from (rate = max|d_j|/dt, P the largest
translation; strategies.derivative_scale); the tolerances and the worst errors measured are at TOL.
"""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, target
from hypothesis import strategies as st

import torchspline as ts

from ..conftest import KINDS, ORDERS, PLANAR_KINDS
from .conftest import property_settings
from .strategies import (
    BATCHES,
    DTYPES,
    F64,
    derivative_scale,
    over,
    over_the_grid,
    relative_error,
    spline_cases,
    times_for,
    uniform_planar_rotations,
    uniform_rotations,
    value_trailing,
)

NAMES = ("value", "velocity", "acceleration", "jerk")

# Relative tolerances (see the module docstring), ~10x the worst errors measured with the thorough
# profile (10x the CI examples), in brackets [value, velocity, acceleration, jerk].
# With the error scale S_r every comparison holds to a few ulps, near-π steps in float32 included.
TOL = {
    "recursive_vs_product": {  # f64 [1.0e-15, 7.1e-16, 1.0e-15, 3.4e-15]  f32 [7.1e-7, 1.8e-7, 2.1e-7, 6.9e-7]
        F64: dict.fromkeys(NAMES, 3e-14),
        torch.float32: dict.fromkeys(NAMES, 1e-5),
    },
    "invariance": {  # f64 [3.5e-15, 8.7e-16, 6.0e-16, 5.4e-16]  f32 [2.0e-6, 1.8e-7, 1.8e-7, 2.7e-7]
        F64: dict.fromkeys(NAMES, 5e-14),
        torch.float32: dict.fromkeys(NAMES, 2e-5),
    },
    "batch": {  # f64 [6.6e-16, 1.2e-16, 1.3e-16, 2.7e-16]  f32 [5.4e-7, 7.5e-8, 5.1e-8, 4.4e-8]
        F64: dict.fromkeys(NAMES, 1e-14),
        torch.float32: dict.fromkeys(NAMES, 5e-6),
    },
}


def trailing(kind, name):
    return value_trailing(kind) if name == "value" else 1


def assert_within(errors, tol, label):
    """Report each error to hypothesis (``target``) and fail on any above its tolerance."""
    for name, error in errors.items():
        target(error, label=f"{label} {name}")
    bad = {n: e for n, e in errors.items() if not e <= tol[n]}
    assert not bad, f"{label}: errors {errors} exceed {tol}"


def compare(case, a, b, tol, label, names=NAMES):
    errors = {
        name: relative_error(getattr(a, name), getattr(b, name), trailing(case.kind, name), derivative_scale(case, name))
        for name in names
    }
    assert_within(errors, tol, label)


@over_the_grid
@property_settings(2)
@given(data=st.data())
def test_recursive_equals_product(kind, order, batch, dtype, data):
    """value, velocity, acceleration and jerk of method="recursive" and method="product" agree at the
    same t (so both use the same segment, also where jerk jumps at knots for k ≤ 4)."""
    case = data.draw(spline_cases(kind, order, dtype, batches=(batch,)), label="case")
    per_trajectory = data.draw(st.booleans(), label="per-trajectory times")
    t = data.draw(times_for(case, case.batch if per_trajectory else ()), label="t")
    spline = case.spline()
    a = spline.evaluate(t, 3, method="recursive")
    b = spline.evaluate(t, 3, method="product")
    compare(case, a, b, TOL["recursive_vs_product"][dtype], "recursive vs product")


# ---- invariance --------------------------------------------------------------------------------


def _moved(kind, knots, A, side):
    """Knots under the group action: left A·X_n, right X_n·B (see the module docstring)."""
    if kind == "rd":
        L, c = A
        return ((knots[0] @ L.transpose(-1, -2)) + c,)
    if kind == "so3xr3":
        R, p = knots
        if side == "left":
            RA, tA = A[:3, :3], A[:3, 3]
            return (RA @ R, p @ RA.T + tA)
        return (R @ A[:3, :3], p)
    return ((A @ knots[0]) if side == "left" else (knots[0] @ A),)


def _expected(kind, out, A, side):
    """The evaluation of the moved knots predicted from that of the original ones."""
    result = {}
    if kind == "rd":
        L, c = A
        result["value"] = out.value @ L.T + c
        for name in NAMES[1:]:
            result[name] = getattr(out, name) @ L.T
        return result
    if side == "left":
        result["value"] = A @ out.value
        for name in NAMES[1:]:
            x = getattr(out, name)
            if kind == "so3xr3":  # translational part in the world frame: rotated by R_A
                x = torch.cat((x[..., :3] @ A[:3, :3].T, x[..., 3:]), dim=-1)
            result[name] = x
        return result
    if kind == "so3xr3":
        RB = A[:3, :3]
        value = out.value.clone()
        value[..., :3, :3] = out.value[..., :3, :3] @ RB
        result["value"] = value
        for name in NAMES[1:]:
            x = getattr(out, name)
            result[name] = torch.cat((x[..., :3], x[..., 3:] @ RB), dim=-1)  # R_Bᵀ ω as a row vector
        return result
    result["value"] = out.value @ A
    G = getattr(ts, kind)  # the group of a single-group kind: so3, se3, se2, so2
    inverse_adjoint = G.adjoint(G.inverse(A))
    for name in NAMES[1:]:
        result[name] = getattr(out, name) @ inverse_adjoint.T
    return result


@st.composite
def group_actions(draw, case):
    """A fixed transform: a uniform or near-π rotation (with a Gaussian translation for SE3, SE2 and
    SO3xR3), or for Rd a random linear map (std 1) and offset (std 3)."""
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    if case.kind == "rd":
        d = case.dim
        return (
            torch.randn(d, d, generator=g, dtype=F64).to(case.dtype),
            (3 * torch.randn(d, generator=g, dtype=F64)).to(case.dtype),
        )
    if case.kind in PLANAR_KINDS:
        if draw(st.booleans()):
            R = uniform_planar_rotations(g, ())
        else:
            R = ts.so2.exp(torch.tensor([(torch.pi - 1e-6) * (1 if draw(st.booleans()) else -1)], dtype=F64))
        if case.kind == "so2":
            return R.to(case.dtype)
        return ts.se2.from_rotation_translation(R, 3 * torch.randn(2, generator=g, dtype=F64)).to(case.dtype)
    if draw(st.booleans()):
        R = uniform_rotations(g, ())
    else:
        axis = torch.nn.functional.normalize(torch.randn(3, generator=g, dtype=F64), dim=0)
        R = ts.so3.exp((torch.pi - 1e-6) * axis)
    if case.kind == "so3":
        return R.to(case.dtype)
    return ts.se3.from_rotation_translation(R, 3 * torch.randn(3, generator=g, dtype=F64)).to(case.dtype)


@over_the_grid
@property_settings(2)
@given(data=st.data())
def test_invariance_under_the_group_action(kind, order, batch, dtype, data):
    """Left (and, for the Lie kinds, right) multiplication of the knots by a fixed element moves the
    curve and its derivatives as stated in the module docstring (Rd: an affine map)."""
    case = data.draw(spline_cases(kind, order, dtype, batches=(batch,)), label="case")
    A = data.draw(group_actions(case), label="A")
    t = data.draw(times_for(case), label="t")
    out = case.spline().evaluate(t, 3)
    sides = ("left",) if kind == "rd" else ("left", "right")
    for side in sides:
        moved_knots = _moved(kind, case.knots, A, side)
        moved = case.spline(knots=moved_knots).evaluate(t, 3)
        expected = _expected(kind, out, A, side)
        errors = {}
        for name in NAMES:
            scale = derivative_scale(case, name, (case.knots, moved_knots))
            errors[name] = relative_error(getattr(moved, name), expected[name], trailing(kind, name), scale)
            target(errors[name], label=f"{side} invariance {name}")
        tol = TOL["invariance"][dtype]
        bad = {n: e for n, e in errors.items() if not e <= tol[n]}
        assert not bad, f"{side} invariance: errors {errors} exceed {tol}"


# ---- batch = loop --------------------------------------------------------------------------------


def _batch_vs_alone(case, t, out):
    """Compare out (the batched spline at times t, of batch shape broadcast(*B, *Bt)) with each
    trajectory's own spline at its own times; returns the worst errors per output."""
    spline_batch = case.batch
    out_batch = torch.broadcast_shapes(spline_batch, t.shape[:-1])
    errors = dict.fromkeys(NAMES, 0.0)
    for idx in np.ndindex(*out_batch):
        knot_idx = idx[len(out_batch) - len(spline_batch) :] if spline_batch else ()
        knot_idx = tuple(i if n > 1 else 0 for i, n in zip(knot_idx, spline_batch))
        t_idx = idx[len(out_batch) - (t.ndim - 1) :] if t.ndim > 1 else ()
        t_idx = tuple(i if n > 1 else 0 for i, n in zip(t_idx, t.shape[:-1]))
        alone = case.spline(knots=tuple(k[knot_idx] for k in case.knots)).evaluate(t[t_idx], 3)
        for name in NAMES:
            error = relative_error(
                getattr(out, name)[idx], getattr(alone, name), trailing(case.kind, name), derivative_scale(case, name)
            )
            errors[name] = max(errors[name], error)
    return errors


def _check_batch(case, t, tol, label):
    out = case.spline().evaluate(t, 3)
    assert_within(_batch_vs_alone(case, t, out), tol, label)


@over_the_grid
@property_settings(2)
@given(data=st.data())
def test_batch_equals_each_trajectory_alone(kind, order, batch, dtype, data):
    """A batched spline at shared (M,) times and at per-trajectory (*B, M) times equals each
    trajectory's own spline at its times."""
    case = data.draw(spline_cases(kind, order, dtype, batches=(batch,)), label="case")
    t_shared = data.draw(times_for(case), label="shared t")
    t_per = data.draw(times_for(case, case.batch), label="per-trajectory t")
    _check_batch(case, t_shared, TOL["batch"][dtype], "shared times")
    _check_batch(case, t_per, TOL["batch"][dtype], "per-trajectory times")


@over(kind=KINDS, batch=BATCHES, dtype=DTYPES)
@property_settings(1)
@given(data=st.data())
def test_time_batch_broadcasts_against_the_knot_batch(kind, batch, dtype, data):
    """Times (*Bt, M) whose batch shape has more dimensions than the knots' (here (2, *B, M) and,
    for B = (), (2, M)) broadcast as docs/usage.md states: output (2, *B, M), each row the
    trajectory's own spline at those times. (Order drawn: the batch layout is what matters here.)"""
    order = data.draw(st.sampled_from(ORDERS), label="order")
    case = data.draw(spline_cases(kind, order, dtype, batches=(batch,)), label="case")
    t = data.draw(times_for(case, (2, *case.batch)), label="t")
    _check_batch(case, t, TOL["batch"][dtype], "broadcast times")
