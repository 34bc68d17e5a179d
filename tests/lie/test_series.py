"""The guarded scalar coefficients of torchspline.lie._series against mpmath at 50 digits.

Every function takes θ² and returns a coefficient c(θ) that multiplies a matrix of size θ^p in the
SO(3)/SE(3) maps (sinc: φ^, p = 1; one_minus_cos, theta_minus_sin, jr_inv_coefficient: φ^², p = 2;
se3_q2: Ω²V, p = 2; se3_q3: ΩVΩ², p = 3). The mpmath reference is evaluated at the exact value
of the θ² that the function receives (the float64/float32 number), so input rounding plays no part.

Tolerances measured on this grid (log grid 1e-8..3.1, π, and thr·(1 ± 1e-9), thr·(1 ± 1e-6)):

float64 (thr = 0.05)
  * |c - c_ref| · θ^p ≤ 3.1e-15 everywhere (worst: se3_q3 just above thr); asserted ≤ 1e-14.
  * Taylor branch (θ < thr), relative: ≤ 1.4e-16 for all six; asserted ≤ 5e-16.
  * Closed forms, relative: sinc and one_minus_cos ≤ 3e-16 for θ ≤ 3 (sinc near π is
    ill-conditioned: 2.6e-15 at 3.1); theta_minus_sin 1.4e-13, jr_inv_coefficient 3.7e-13,
    se3_q2 5.2e-13, se3_q3 3.0e-9, all just above thr (cancellation in the closed form, ~eps/θ^k,
    documented in the module docstring); above θ = 1 all are ≤ 1.2e-14.
float32 (thr = 0.3)
  * |c - c_ref| · θ^p ≤ 1.9e-7; asserted ≤ 5e-7 (≈ 4 ulp of 1).
  * Taylor branch relative ≤ 1.1e-7; asserted ≤ 2.5e-7.
  * Closed forms relative: ≤ 1.1e-6 except the cancelling ones just above thr
    (theta_minus_sin 1.5e-6, jr_inv_coefficient 6.2e-6, se3_q2 1.8e-5, se3_q3 1.1e-3; se3_q3
    is still 1.1e-5 near θ = 3).
"""

from __future__ import annotations

import math
from fractions import Fraction

import mpmath
import numpy as np
import pytest
import sympy
import torch

from torchspline.lie import _series

mpmath.mp.dps = 50


# name -> (reference c(θ) in mpmath, power p of the matrix it multiplies, sympy expression)
def _sympy_exprs():
    t = sympy.Symbol("t", positive=True)
    return t, {
        "sinc": sympy.sin(t) / t,
        "one_minus_cos": (1 - sympy.cos(t)) / t**2,
        "theta_minus_sin": (t - sympy.sin(t)) / t**3,
        "jr_inv_coefficient": 1 / t**2 - sympy.cot(t / 2) / (2 * t),
        "se3_q2": (t**2 + 2 * sympy.cos(t) - 2) / (2 * t**4),
        "se3_q3": (2 * t - 3 * sympy.sin(t) + t * sympy.cos(t)) / (2 * t**5),
    }


def _ref(name: str, theta2: float) -> mpmath.mpf:
    t = mpmath.sqrt(mpmath.mpf(theta2))
    if name == "sinc":
        return mpmath.sin(t) / t
    if name == "one_minus_cos":
        return (1 - mpmath.cos(t)) / t**2
    if name == "theta_minus_sin":
        return (t - mpmath.sin(t)) / t**3
    if name == "jr_inv_coefficient":
        return 1 / t**2 - mpmath.cot(t / 2) / (2 * t)
    if name == "se3_q2":
        return (t**2 + 2 * mpmath.cos(t) - 2) / (2 * t**4)
    if name == "se3_q3":
        return (2 * t - 3 * mpmath.sin(t) + t * mpmath.cos(t)) / (2 * t**5)
    raise KeyError(name)


POWER = {
    "sinc": 1,
    "one_minus_cos": 2,
    "theta_minus_sin": 2,
    "jr_inv_coefficient": 2,
    "se3_q2": 2,
    "se3_q3": 3,
}
NAMES = list(POWER)

# Relative tolerances of the closed forms over the whole grid (θ ≤ 3.1), measured values × ~2.
REL_CLOSED = {
    torch.float64: {
        "sinc": 6e-15,  # ill-conditioned near π only (2.6e-15 at 3.1)
        "one_minus_cos": 1e-15,
        "theta_minus_sin": 3e-13,
        "jr_inv_coefficient": 1e-12,
        "se3_q2": 1e-12,
        "se3_q3": 6e-9,
    },
    torch.float32: {
        "sinc": 2.5e-6,
        "one_minus_cos": 5e-7,
        "theta_minus_sin": 3e-6,
        "jr_inv_coefficient": 1.2e-5,
        "se3_q2": 3.5e-5,
        "se3_q3": 2.5e-3,
    },
}
ABS_WEIGHTED = {torch.float64: 1e-14, torch.float32: 5e-7}
REL_TAYLOR = {torch.float64: 5e-16, torch.float32: 2.5e-7}


def _grid(dtype: torch.dtype) -> torch.Tensor:
    thr = _series.small_angle_threshold(dtype)
    theta = np.concatenate(
        [
            np.logspace(-8, math.log10(3.1), 120),
            [thr * (1 - 1e-9), thr * (1 + 1e-9), thr * (1 - 1e-6), thr * (1 + 1e-6), thr],
            [thr * 0.999, thr * 1.001, 2 * thr, 1.0, 3.0],
        ]
    )
    return torch.tensor(theta, dtype=torch.float64).square().to(dtype)


def _errors(name: str, dtype: torch.dtype):
    theta2 = _grid(dtype)
    got = getattr(_series, name)(theta2)
    assert got.dtype == dtype and got.shape == theta2.shape
    theta2_exact = theta2.double().tolist()  # the value the function actually received
    ref = [_ref(name, x) for x in theta2_exact]
    err = [mpmath.mpf(g) - r for g, r in zip(got.double().tolist(), ref)]
    theta = np.sqrt(np.array(theta2_exact))
    abs_err = np.array([float(abs(e)) for e in err])
    rel_err = np.array([float(abs(e / r)) for e, r in zip(err, ref)])
    ref_f = np.array([float(r) for r in ref])
    return theta, abs_err, rel_err, ref_f


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("name", NAMES)
def test_weighted_absolute_error(name, dtype):
    """|c - c_ref| · θ^p: the error the coefficient contributes to its matrix term."""
    theta, abs_err, _, _ = _errors(name, dtype)
    weighted = abs_err * theta ** POWER[name]
    worst = weighted.argmax()
    assert weighted.max() <= ABS_WEIGHTED[dtype], (
        f"{name}: {weighted.max():.3g} at θ={theta[worst]!r}"
    )


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("name", NAMES)
def test_taylor_branch_relative_error(name, dtype):
    """Below the switch the five-term series must be exact to a few ulp (checks every coefficient)."""
    thr = _series.small_angle_threshold(dtype)
    theta, _, rel_err, _ = _errors(name, dtype)
    small = theta < thr
    assert small.sum() > 50
    assert rel_err[small].max() <= REL_TAYLOR[dtype], (
        f"{name}: {rel_err[small].max():.3g} at θ={theta[small][rel_err[small].argmax()]!r}"
    )


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("name", NAMES)
def test_closed_form_relative_error(name, dtype):
    theta, _, rel_err, ref = _errors(name, dtype)
    thr = _series.small_angle_threshold(dtype)
    big = (theta >= thr) & (np.abs(ref) > 1e-3)  # sinc(π) ≈ 0: relative error meaningless there
    assert rel_err[big].max() <= REL_CLOSED[dtype][name], (
        f"{name}: {rel_err[big].max():.3g} at θ={theta[big][rel_err[big].argmax()]!r}"
    )
    # Away from the cancellation region every closed form is accurate to a few ulp of O(1).
    far = big & (theta >= 1.0) & (theta <= 3.0)
    # float32: se3_q3 reaches 1.1e-5 near θ = 3 (its numerator still cancels ~30×), others ≤ 1.2e-6.
    tol_far = 2e-14 if dtype == torch.float64 else (2.5e-5 if name == "se3_q3" else 2.5e-6)
    assert rel_err[far].max() <= tol_far


@pytest.mark.parametrize("name", NAMES)
def test_value_at_zero(name):
    """θ = 0 exactly gives the leading Taylor coefficient, finite, with finite gradient."""
    t, exprs = _sympy_exprs()
    c0 = float(sympy.limit(exprs[name], t, 0))
    for dtype in (torch.float64, torch.float32):
        x = torch.zeros((), dtype=dtype, requires_grad=True)
        y = getattr(_series, name)(x)
        (g,) = torch.autograd.grad(y, x)
        assert y.item() == pytest.approx(c0, rel=1e-7 if dtype == torch.float32 else 1e-15)
        assert torch.isfinite(g)


@pytest.mark.parametrize("name", NAMES)
def test_gradient_matches_mpmath(name):
    """d c / d(θ²) from autograd (both branches) against mpmath's numerical derivative."""
    f = getattr(_series, name)
    for theta in [1e-4, 0.03, 0.07, 0.5, 2.0, 3.0]:
        x = torch.tensor(theta**2, dtype=torch.float64, requires_grad=True)
        (g,) = torch.autograd.grad(f(x), x)
        ref = mpmath.diff(lambda s: _ref(name, s), mpmath.mpf(theta**2))
        # Just above the switch the closed forms' derivatives cancel (se3_q3 at θ = 0.07: 2.9e-6
        # relative), so weight by θ^(p+2), the size of d(c θ^p)/d(θ²)·θ²: measured ≤ 2e-15.
        err = abs(g.item() - float(ref))
        assert err * theta ** (POWER[name] + 2) <= 1e-14
        if theta < _series.small_angle_threshold(torch.float64) or theta >= 0.5:
            assert err <= 1e-10 * abs(float(ref))


@pytest.mark.parametrize("name", NAMES)
def test_taylor_coefficients_exact(name):
    """The stored Taylor tuples equal the sympy series of the closed form, term by term."""
    table = {
        "sinc": _series.SINC,
        "one_minus_cos": _series.ONE_MINUS_COS,
        "theta_minus_sin": _series.THETA_MINUS_SIN,
        "jr_inv_coefficient": _series.JR_INV,
        "se3_q2": _series.SE3_Q2,
        "se3_q3": _series.SE3_Q3,
    }[name]
    t, exprs = _sympy_exprs()
    series = sympy.series(exprs[name], t, 0, 2 * len(table)).removeO()
    for n, c in enumerate(table):
        exact = Fraction(str(sympy.nsimplify(series.coeff(t, 2 * n))))
        assert c == pytest.approx(float(exact), rel=1e-15), (n, c, exact)
        assert series.coeff(t, 2 * n + 1) == 0


def test_atan_coefficients_exact():
    for n, c in enumerate(_series.ATAN):
        assert c == pytest.approx((-1) ** n / (2 * n + 1), rel=1e-15)


def test_thresholds_and_split_small():
    assert _series.small_angle_threshold(torch.float64) == 0.05
    assert _series.small_angle_threshold(torch.float32) == 0.3
    for dtype in (torch.float64, torch.float32):
        thr = _series.small_angle_threshold(dtype)
        theta2 = torch.tensor([0.0, (0.5 * thr) ** 2, (2 * thr) ** 2, 4.0], dtype=dtype)
        small, theta2_safe, theta_safe = _series.split_small(theta2)
        assert small.tolist() == [True, True, False, False]
        torch.testing.assert_close(theta2_safe, torch.tensor([1, 1, theta2[2], 4.0], dtype=dtype))
        torch.testing.assert_close(theta_safe, theta2_safe.sqrt())


def test_horner():
    x = torch.tensor([0.0, 0.5, -2.0], dtype=torch.float64)
    coeffs = (1.0, -2.0, 3.0, 0.25)
    expected = sum(c * x**n for n, c in enumerate(coeffs))
    torch.testing.assert_close(_series.horner(x, coeffs), expected, rtol=1e-15, atol=0)


@pytest.mark.parametrize("name", NAMES)
def test_batch_shapes_and_no_nan_gradients(name):
    f = getattr(_series, name)
    for shape in [(), (1,), (3, 1, 2)]:
        for dtype in (torch.float64, torch.float32):
            thr = _series.small_angle_threshold(dtype)
            theta = torch.linspace(0, math.pi, max(1, math.prod(shape)), dtype=dtype)
            theta[0] = 0.0
            if theta.numel() > 2:
                theta[1] = thr
            x = theta.reshape(shape).square().requires_grad_(True)
            y = f(x)
            assert y.shape == shape and y.dtype == dtype
            (g,) = torch.autograd.grad(y.sum(), x)
            assert torch.isfinite(y).all() and torch.isfinite(g).all()
