"""Gradient properties of trainable splines over every kind × order 2..7 × batch shape (), (1,),
(3, 1, 2) × dtype (pytest parameters), on the knots of strategies.py (uniform, random tangent,
near-identity 1e-7, identity and near-π π - 1e-6 steps) at query times that include t0, t_max,
knot times (u = 0) and u = 1 - 1e-6:

- every output (value .. jerk) is finite, and the analytic backward of a random linear functional
  of them gives finite gradients w.r.t. the trainable ``delta`` parameters and the query times;
- the analytic backward (default ``backward="analytic"``, one autograd.Function) equals autograd
  through the product rule (``method="product"``), for value, velocity and acceleration, w.r.t.
  ``delta`` and t (away from t_max; there see the last item), also for query times (2, *B, M)
  that broadcast against the knots' batch shape;
- d<W, X(t)>/dt is the one-sided derivative <W, dX/dt> at t0 and t_max (and one ulp outside, which
  the range check accepts as rounding) for all three gradient routes (analytic, backward="autograd",
  method="product").

The parameters ``delta`` are 0 (the knots are exactly the drawn ones) except in a drawn share of the
cases without near-π steps, where they are 0.01-sized: Exp(δ)·X̄ would move a π - 1e-6 step across
π, where Log (and so the spline) jumps.
"""

from __future__ import annotations

import torch
from hypothesis import given, target
from hypothesis import strategies as st

import torchspline as ts

from ..conftest import KINDS, ORDERS
from .conftest import property_settings
from .strategies import BATCHES, DTYPES, F64, derivative_scale, over, over_the_grid, spline_cases, times_for

NAMES = ("value", "velocity", "acceleration", "jerk")


@st.composite
def trainable_setups(draw, kind, order, batch, dtype, include_t_max=True, extra_time_batch=False):
    """(case, trainable spline, query times that require grad, the loss weights' seed). Times are
    shared (M,) or per trajectory (*B, M) (drawn), or (2, *B, M) with ``extra_time_batch``."""
    case = draw(spline_cases(kind, order, dtype, batches=(batch,)))
    if extra_time_batch:
        time_batch = (2, *case.batch)
    else:
        time_batch = case.batch if draw(st.booleans()) else ()
    t = draw(times_for(case, time_batch, include_t_max=include_t_max))
    spline = case.spline(trainable=True)
    perturb = draw(st.booleans()) and case.max_step_angle() < 3.0
    if perturb:
        g = torch.Generator().manual_seed(case.seed + 1)
        with torch.no_grad():
            for p in spline.parameters():
                p.copy_(0.01 * torch.randn(p.shape, generator=g, dtype=F64))
    return case, spline, t.clone().requires_grad_(True), draw(st.integers(0, 2**31 - 1))


def linear_loss(outputs, seed):
    """Σ_r <W_r, output_r> with Gaussian W_r (a random linear functional of the outputs)."""
    g = torch.Generator().manual_seed(seed)
    return sum((torch.randn(o.shape, generator=g, dtype=F64).to(o.dtype) * o).sum() for o in outputs)


def gradients(spline, t, derivatives, seed, **evaluate_kwargs):
    out = spline.evaluate(t, derivatives, **evaluate_kwargs)
    outputs = [getattr(out, n) for n in NAMES[: derivatives + 1]]
    params = list(spline.parameters())
    grads = torch.autograd.grad(linear_loss(outputs, seed), [t, *params])
    return outputs, grads


@over_the_grid
@property_settings(2)
@given(data=st.data())
def test_outputs_and_gradients_are_finite(kind, order, batch, dtype, data):
    """value .. jerk are finite for both methods, and the analytic backward of value .. jerk gives
    finite gradients w.r.t. delta and t (also at identity, 1e-7 and π - 1e-6 steps, t0, t_max, u = 0)."""
    case, spline, t, seed = data.draw(trainable_setups(kind, order, batch, dtype))
    outputs, grads = gradients(spline, t, 3, seed)
    for name, x in zip(NAMES, outputs):
        assert x.dtype == dtype and bool(torch.isfinite(x).all()), f"non-finite {name}"
    names = ["t"] + [n for n, _ in spline.named_parameters()]
    for name, g in zip(names, grads):
        assert g.dtype == dtype and bool(torch.isfinite(g).all()), f"non-finite gradient w.r.t. {name}"
    with torch.no_grad():
        product = spline.evaluate(t, 3, method="product")
    for name in NAMES:
        assert bool(torch.isfinite(getattr(product, name)).all()), f"non-finite product-rule {name}"


# Tolerances: |analytic - product| / (1 + max|product| + count·S) over each gradient tensor, >10x
# the worst measured with the thorough profile (10x the CI examples), in brackets. S is the error
# scale (strategies.derivative_scale) of the highest time derivative the gradient involves: the
# jerk for t (d acceleration/dt), the acceleration for delta; count is how many terms of that size
# a gradient entry sums: the batch size for shared times, M queries for delta.
# Measured: f64 t 3.1e-15, delta 2.0e-15; f32 t 7.7e-7, delta 4.2e-7.
TOL = {F64: 1e-12, torch.float32: 1e-5}


def gradient_error(case, name, a, b, t):
    if name == "t":
        count = int(torch.Size(case.batch).numel()) if t.ndim == 1 else 1
        scale = derivative_scale(case, "jerk")
    elif t.ndim > len(case.batch) + 1:  # times (2, *B, M): each knot sees 2·M queries
        count, scale = 2 * t.shape[-1], derivative_scale(case, "acceleration")
    else:
        count, scale = t.shape[-1], derivative_scale(case, "acceleration")
    a, b = a.double(), b.double()
    return float((a - b).abs().max() / (1 + b.abs().max() + count * scale))


@over_the_grid
@property_settings(2)
@given(data=st.data())
def test_analytic_backward_equals_autograd_through_the_product_rule(kind, order, batch, dtype, data):
    """Gradients of a random linear functional of (value, velocity, acceleration) w.r.t. delta and
    t: the analytic backward of the recursion vs autograd through method="product". (t_max itself
    is left to test_time_gradient_at_the_ends_of_the_range.)"""
    case, spline, t, seed = data.draw(trainable_setups(kind, order, batch, dtype, include_t_max=False))
    _check_analytic_against_product(case, spline, t, seed, dtype)


def _check_analytic_against_product(case, spline, t, seed, dtype):
    _, analytic = gradients(spline, t, 2, seed)
    _, reference = gradients(spline, t, 2, seed, method="product")
    names = ["t"] + [n for n, _ in spline.named_parameters()]
    errors = {}
    for name, a, b in zip(names, analytic, reference):
        assert a.dtype == b.dtype == dtype
        errors[name] = gradient_error(case, name, a, b, t)
        target(errors[name], label=f"gradient w.r.t. {name}")
    bad = {n: e for n, e in errors.items() if not e <= TOL[dtype]}
    assert not bad, f"analytic vs product-rule gradients: errors {errors} exceed {TOL[dtype]}"


@over(kind=KINDS, batch=BATCHES, dtype=DTYPES)
@property_settings(1)
@given(data=st.data())
def test_analytic_backward_with_times_that_broadcast_against_the_knots(kind, batch, dtype, data):
    """As above for times (2, *B, M) with more batch dimensions than the knots (docs/usage.md: *B'
    broadcasts against *B): gradients w.r.t. t (2, *B, M) and delta (summed over the extra dim)."""
    order = data.draw(st.sampled_from(ORDERS), label="order")
    case, spline, t, seed = data.draw(trainable_setups(kind, order, batch, dtype, include_t_max=False, extra_time_batch=True))
    _check_analytic_against_product(case, spline, t, seed, dtype)


def _value_time_derivative(kind, out):
    """d value/dt from the value and velocity outputs: Rd ṗ; SO3 (SO2) R ω^; SE3 (SE2) T ξ^;
    SO3xR3 [[R ω^, ṗ], [0, 0]]."""
    if kind == "rd":
        return out.velocity
    if kind in ("so3", "se3", "se2", "so2"):
        return out.value @ getattr(ts, kind).hat(out.velocity)
    d = torch.zeros_like(out.value)
    d[..., :3, :3] = out.value[..., :3, :3] @ ts.so3.hat(out.velocity[..., 3:])
    d[..., :3, 3] = out.velocity[..., :3]
    return d


@over(kind=KINDS, order=ORDERS, dtype=DTYPES)
@property_settings(1)
@given(data=st.data())
def test_time_gradient_at_the_ends_of_the_range(kind, order, dtype, data):
    """d<W, X(t)>/dt = <W, dX/dt> (dX/dt from the velocity output: X ξ^, ṗ) at t0, t_max and one
    ulp outside them (accepted as rounding, evaluated at u = 0 / u = 1), for the analytic backward,
    backward="autograd" and method="product": the one-sided derivative, not 0."""
    case = data.draw(spline_cases(kind, order, dtype), label="case")
    spline = case.spline()
    ends = torch.tensor([case.t0, case.t_max], dtype=dtype)
    outside = torch.nextafter(ends, torch.tensor([-torch.inf, torch.inf], dtype=dtype))
    t = torch.cat((ends, outside))
    with torch.no_grad():
        expected_rate = _value_time_derivative(kind, spline.evaluate(t, 1))
    W = torch.randn(expected_rate.shape, generator=torch.Generator().manual_seed(case.seed), dtype=F64).to(dtype)
    trailing = tuple(range(t.ndim + len(case.batch), expected_rate.ndim))
    expected = (W * expected_rate).sum(trailing).reshape(-1, t.shape[-1]).sum(0)
    errors = {}
    for label, kwargs in (("analytic", {}), ("autograd", dict(backward="autograd")), ("product", dict(method="product"))):
        tt = t.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad((W * spline.evaluate(tt, 0, **kwargs).value).sum(), tt)
        errors[label] = float((grad.double() - expected.double()).abs().max() / (1 + expected.double().abs().max()))
    tol = TOL[dtype]
    bad = {n: e for n, e in errors.items() if not e <= tol}
    assert not bad, f"d value/dt at t = {t.tolist()} (t0, t_max, and one ulp outside): errors {errors} exceed {tol}"
