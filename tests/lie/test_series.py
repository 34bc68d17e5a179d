"""The guarded scalar coefficients of torchspline.lie._series against mpmath at 50 digits.

Every function takes θ² and returns a coefficient c(θ) that multiplies a matrix of size θ^p in the
SO(3)/SE(3) maps (sinc: φ^, p = 1; one_minus_cos, theta_minus_sin, jr_inv_coefficient: φ^², p = 2;
se3_q2: Ω²V, p = 2; se3_q3: ΩVΩ², p = 3). The mpmath reference is evaluated at the exact value
of the θ² that the function receives (the float64/float32 number), so input rounding plays no part.

The switch θ_s is read from ``_series.small_angle_threshold(dtype)`` (0.3 in float64, 0.6 in
float32; seven Taylor terms, through θ¹²), and which branch a point took from ``is_small``.

Tolerances measured on this grid (log grid 1e-8..3.1, and thr·(1 ± 1e-9), thr·(1 ± 1e-6),
thr·(1 ± 1e-3), thr, 2·thr, 1, 3), asserted with 2-5× margin:

float64 (thr = 0.3)
  * |c - c_ref| · θ^p ≤ 7.6e-16 everywhere (worst: se3_q3 just above thr); asserted ≤ 2e-15.
  * Taylor branch (θ < thr), relative: ≤ 1.4e-16 for all six; asserted ≤ 5e-16.
  * Closed forms, relative: sinc and one_minus_cos ≤ 2.2e-16 for θ ≤ 3 (sinc near π is
    ill-conditioned: 2.6e-15 at 3.1); theta_minus_sin 5.3e-15, jr_inv_coefficient 3.2e-14,
    se3_q2 2.7e-14, se3_q3 3.4e-12, all just above thr (cancellation in the closed form, ~eps/θ^k,
    documented in the module docstring); for 1 ≤ θ ≤ 3 all are ≤ 1.0e-15 except se3_q3
    (1.7e-14 at θ = 1).
  * d c/d(θ²) vs mpmath: Taylor side ≤ 9.3e-16 relative; closed side ≤ 1.3e-9 relative just
    above thr (se3_q3 at θ = 1.05·thr), ≤ 2.2e-11 for 0.5 ≤ θ < 2, ≤ 7.3e-15 for θ ≥ 2;
    weighted by θ^(p+2), ≤ 1.6e-15.
float32 (thr = 0.6)
  * |c - c_ref| · θ^p ≤ 1.6e-7; asserted ≤ 5e-7 (≈ 4 ulp of 1).
  * Taylor branch relative ≤ 1.1e-7; asserted ≤ 2.5e-7.
  * Closed forms relative: sinc ≤ 1.3e-7 for θ ≤ 3 (1.0e-6 at 3.1, near π), one_minus_cos
    1.4e-7, and the cancelling ones just above thr: theta_minus_sin 5.7e-7, jr_inv_coefficient
    3.9e-6, se3_q2 4.2e-6, se3_q3 6.2e-5. For 1 ≤ θ ≤ 3: ≤ 7.3e-7, se3_q3 7.2e-6 (at θ = 1).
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


# The closed forms as sympy expressions (for the exact Taylor coefficients and the limits at 0).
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

# Relative tolerances of the closed forms over the whole grid (θ ≤ 3.1): measured × 2-3.
REL_CLOSED = {
    torch.float64: {
        "sinc": 6e-15,  # ill-conditioned near π only (2.6e-15 at 3.1)
        "one_minus_cos": 6e-16,  # 2.2e-16
        "theta_minus_sin": 1.5e-14,  # 5.3e-15 just above thr
        "jr_inv_coefficient": 1e-13,  # 3.2e-14
        "se3_q2": 8e-14,  # 2.7e-14
        "se3_q3": 1e-11,  # 3.4e-12
    },
    torch.float32: {
        "sinc": 2.5e-6,  # 1.0e-6 at 3.1
        "one_minus_cos": 4e-7,  # 1.4e-7
        "theta_minus_sin": 1.5e-6,  # 5.7e-7
        "jr_inv_coefficient": 1e-5,  # 3.9e-6
        "se3_q2": 1e-5,  # 4.2e-6
        "se3_q3": 1.5e-4,  # 6.2e-5
    },
}
# For 1 ≤ θ ≤ 3 (away from the cancellation): measured f64 ≤ 1.0e-15 (se3_q3 1.7e-14),
# f32 ≤ 7.3e-7 (se3_q3 7.2e-6).
REL_FAR = {torch.float64: (2.5e-15, 5e-14), torch.float32: (2e-6, 2e-5)}  # (others, se3_q3)
ABS_WEIGHTED = {torch.float64: 2e-15, torch.float32: 5e-7}
REL_TAYLOR = {torch.float64: 5e-16, torch.float32: 2.5e-7}


def _grid(dtype: torch.dtype) -> torch.Tensor:
    thr = _series.small_angle_threshold(dtype)
    theta = np.concatenate(
        [
            np.logspace(-8, math.log10(3.1), 120),
            [thr * (1 - 1e-9), thr * (1 + 1e-9), thr * (1 - 1e-6), thr * (1 + 1e-6), thr],
            [thr * (1 - 1e-3), thr * (1 + 1e-3), 2 * thr, 1.0, 3.0],
        ]
    )
    return torch.tensor(theta, dtype=torch.float64).square().to(dtype)


def _errors(name: str, dtype: torch.dtype, function=None):
    theta2 = _grid(dtype)
    got = (function or getattr(_series, name))(theta2)
    assert got.dtype == dtype and got.shape == theta2.shape
    theta2_exact = theta2.double().tolist()  # the value the function actually received
    ref = [_ref(name, x) for x in theta2_exact]
    err = [mpmath.mpf(g) - r for g, r in zip(got.double().tolist(), ref)]
    theta = np.sqrt(np.array(theta2_exact))
    abs_err = np.array([float(abs(e)) for e in err])
    rel_err = np.array([float(abs(e / r)) for e, r in zip(err, ref)])
    ref_f = np.array([float(r) for r in ref])
    small = _series.is_small(theta2).numpy()  # the branch the library actually took
    return theta, abs_err, rel_err, ref_f, small


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("name", NAMES)
def test_weighted_absolute_error(name, dtype):
    """|c - c_ref| · θ^p: the error the coefficient contributes to its matrix term."""
    theta, abs_err, _, _, _ = _errors(name, dtype)
    weighted = abs_err * theta ** POWER[name]
    worst = weighted.argmax()
    assert weighted.max() <= ABS_WEIGHTED[dtype], f"{name}: {weighted.max():.3g} at θ={theta[worst]!r}"


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("name", NAMES)
def test_taylor_branch_relative_error(name, dtype):
    """Below the switch the seven-term series must be exact to a few ulp (checks every coefficient)."""
    thr = _series.small_angle_threshold(dtype)
    theta, _, rel_err, _, small = _errors(name, dtype)
    assert small.sum() > 50
    assert (theta[small] < thr * (1 + 1e-6)).all() and (theta[~small] > thr * (1 - 1e-6)).all()
    # Both sides of the switch are on the grid, within 1e-6 relative of thr.
    assert (small & (theta > thr * (1 - 2e-6))).any() and (~small & (theta < thr * (1 + 2e-6))).any()
    assert rel_err[small].max() <= REL_TAYLOR[dtype], (
        f"{name}: {rel_err[small].max():.3g} at θ={theta[small][rel_err[small].argmax()]!r}"
    )


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("name", NAMES)
def test_closed_form_relative_error(name, dtype):
    theta, _, rel_err, ref, small = _errors(name, dtype)
    big = ~small & (np.abs(ref) > 1e-3)  # sinc(π) ≈ 0: relative error meaningless there
    assert rel_err[big].max() <= REL_CLOSED[dtype][name], (
        f"{name}: {rel_err[big].max():.3g} at θ={theta[big][rel_err[big].argmax()]!r}"
    )
    # Away from the cancellation region every closed form is accurate to a few ulp of O(1)
    # (se3_q3's numerator still cancels ~30× at θ = 1).
    far = big & (theta >= 1.0) & (theta <= 3.0)
    tol_far = REL_FAR[dtype][1 if name == "se3_q3" else 0]
    assert rel_err[far].max() <= tol_far, f"{name}: {rel_err[far].max():.3g}"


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
    thr = _series.small_angle_threshold(torch.float64)
    for theta in [1e-4, 0.03, 0.07, thr * (1 - 1e-6), thr * (1 + 1e-6), 1.05 * thr, 0.5, 2 * thr, 2.0, 3.0]:
        x = torch.tensor(theta**2, dtype=torch.float64, requires_grad=True)
        (g,) = torch.autograd.grad(f(x), x)
        ref = mpmath.diff(lambda s: _ref(name, s), mpmath.mpf(x.item()))
        err = abs(g.item() - float(ref))
        rel = err / abs(float(ref))
        # Weighted by θ^(p+2), the size of d(c θ^p)/d(θ²)·θ²: measured ≤ 1.6e-15 (se3_q3, 1.05·thr).
        assert err * theta ** (POWER[name] + 2) <= 5e-15, (theta, err)
        if _series.is_small(x.detach()):
            assert rel <= 3e-15, (theta, rel)  # Taylor side: measured ≤ 9.3e-16
        else:
            # Just above the switch the closed forms' derivatives cancel: measured ≤ 1.3e-9
            # (se3_q3 at θ = 1.05·thr), ≤ 2.2e-11 for 0.5 ≤ θ < 2, ≤ 7.3e-15 for θ ≥ 2.
            tol = 5e-9 if theta < 0.5 else (5e-11 if theta < 2.0 else 2e-14)
            assert rel <= tol, (theta, rel)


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


def test_thresholds_and_is_small():
    assert _series.small_angle_threshold(torch.float64) == 0.3
    assert _series.small_angle_threshold(torch.float32) == 0.6
    for dtype in (torch.float64, torch.float32):
        thr = _series.small_angle_threshold(dtype)
        theta = [0.0, 0.5 * thr, thr * (1 - 1e-5), thr * (1 + 1e-5), 2 * thr, 2.0]
        theta2 = torch.tensor(theta, dtype=torch.float64).square().to(dtype)
        assert _series.is_small(theta2).tolist() == [True, True, True, False, False, False]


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


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_skipped_branches_give_the_same_values(dtype):
    """On CPU a batch that is all-small or all-large evaluates one branch only: same bits as mixed."""
    theta2 = _grid(dtype)
    small = _series.is_small(theta2)
    assert small.any() and (~small).any()
    for name in NAMES + ["rotation_coefficients"]:
        f = getattr(_series, name)
        mixed, alone_small, alone_large = (f(theta2), f(theta2[small]), f(theta2[~small]))
        for m, a, b in zip(*(x if isinstance(x, tuple) else (x,) for x in (mixed, alone_small, alone_large))):
            assert torch.equal(m[small], a) and torch.equal(m[~small], b), name


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("index, name", list(enumerate(("sinc", "one_minus_cos", "theta_minus_sin"))))
def test_rotation_coefficients_against_mpmath(index, name, dtype):
    """The shared-sin/cos closed forms meet the same error budget as the single functions."""
    theta, abs_err, rel_err, ref, small = _errors(name, dtype, lambda x: _series.rotation_coefficients(x)[index])
    assert (abs_err * theta ** POWER[name]).max() <= ABS_WEIGHTED[dtype]
    assert rel_err[small].max() <= REL_TAYLOR[dtype]
    big = ~small & (np.abs(ref) > 1e-3)
    assert rel_err[big].max() <= REL_CLOSED[dtype][name]
