"""Guarded closed forms for the scalar coefficients of SO(3)/SE(3) maps.

Every coefficient used by Exp, Log and the Jacobians is a function of θ² that is analytic at 0 but
whose closed form is 0/0 (or loses all digits to cancellation) there. Each one is evaluated as

    where(θ² < θ_s², Taylor(θ²), closed_form(θ_safe))

with the "safe value" trick: the closed form only ever sees θ_safe = 1 inside the Taylor region, so
the unused branch never produces inf/NaN, and neither does its gradient (the failure mode of
kornia#4404 at the identity).

Thresholds θ_s depend on the dtype: 0.3 in float64, 0.6 in float32. Seven Taylor terms (through
θ¹²) are kept, so the truncation error at θ_s is below θ_s¹⁴/15! (≈ 4e-20 in float64, ≈ 6e-16 in
float32), while the closed forms just above θ_s lose few digits to cancellation (the worst, c3 of
the SE(3) Q-matrix, ~250·eps/θ⁴ relative: 3e-12 measured in float64, 6e-5 in float32 — below
eps once multiplied by its θ⁴-sized matrix; the others far less). The series were generated with sympy and are checked against mpmath in tests/lie/test_series.py.

On CPU, :func:`guarded` counts the Taylor entries first (one cheap reduction) and skips a branch
that no entry takes, which gives the same values at a fraction of the ops for the usual all-large
or all-small batches; elsewhere (GPU, torch.compile) both branches are evaluated.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from .._tracing import functorch_wrapped

#: Taylor coefficients in powers of θ² (c0 + c1 θ² + … + c6 θ¹²), generated with sympy.
SINC = (1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800, 1 / 6227020800)  # sin θ / θ
ONE_MINUS_COS = (1 / 2, -1 / 24, 1 / 720, -1 / 40320, 1 / 3628800, -1 / 479001600, 1 / 87178291200)  # (1 - cos θ)/θ²
THETA_MINUS_SIN = (1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800, -1 / 6227020800, 1 / 1307674368000)  # (θ - sin θ)/θ³
JR_INV = (1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160, 691 / 1307674368000, 1 / 74724249600)  # 1/θ² - cot(θ/2)/(2θ)
SE3_Q2 = (
    1 / 24,
    -1 / 720,
    1 / 40320,
    -1 / 3628800,
    1 / 479001600,
    -1 / 87178291200,
    1 / 20922789888000,
)  # (θ² + 2cos θ - 2)/(2θ⁴)
SE3_Q3 = (
    1 / 120,
    -1 / 2520,
    1 / 120960,
    -1 / 9979200,
    1 / 1245404160,
    -1 / 217945728000,
    1 / 50812489728000,
)  # (2θ - 3sin θ + θcos θ)/(2θ⁵)
ATAN = (1.0, -1 / 3, 1 / 5, -1 / 7, 1 / 9)  # atan(x) / x, in powers of x² (used only for x < 1e-3)


def small_angle_threshold(dtype: torch.dtype) -> float:
    """θ_s below which the Taylor branch is used (see the module docstring for the error budget)."""
    return 0.3 if dtype == torch.float64 else 0.6


def horner(x: Tensor, coefficients: tuple[float, ...]) -> Tensor:
    """Σ_n coefficients[n] · xⁿ by Horner's rule."""
    result = torch.full_like(x, coefficients[-1])
    for c in reversed(coefficients[:-1]):
        result = result * x + c
    return result


def is_small(theta2: Tensor) -> Tensor:
    """The entries that take the Taylor branch: θ² < θ_s²."""
    return theta2 < small_angle_threshold(theta2.dtype) ** 2


def traced(*tensors: Tensor) -> bool:
    """Whether these tensors are being traced rather than computed: torch.compile, or a torch.func
    transform (vmap, jvp, jacfwd/jacrev wrap their inputs). Traced code must avoid data-dependent
    control flow and out= ops."""
    return torch.compiler.is_compiling() or functorch_wrapped(*tensors)


def _small_count(theta2: Tensor, small: Tensor) -> int | None:
    """How many entries take the Taylor branch, where asking is cheap (CPU, eager); else None."""
    if theta2.device.type != "cpu" or traced(theta2):
        return None  # a device sync (or a graph break) costs more than evaluating both branches
    return int(small.sum())


def guarded(
    theta2: Tensor, taylor: tuple[tuple[float, ...], ...], closed: Callable[[Tensor, Tensor], tuple[Tensor, ...]]
) -> tuple[Tensor, ...]:
    """Coefficients where(θ² < θ_s², Taylor series, closed form at θ_safe), one per entry of ``taylor``.

    ``closed(θ², θ)`` returns all closed forms at once, so they can share sin/cos. On CPU a
    branch that no entry takes is skipped, and in a mixed batch the series are evaluated on the
    small entries only (masked_select / masked_scatter, both differentiable); the values are the
    same as with ``where``. The safe-value trick is only needed when both branches are in use.
    """
    small = is_small(theta2)
    count = _small_count(theta2, small)
    if count == 0:
        return closed(theta2, torch.sqrt(theta2))
    if count is not None and count == small.numel():
        return tuple(horner(theta2, c) for c in taylor)
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    closed_forms = closed(theta2_safe, torch.sqrt(theta2_safe))
    if count is None:
        return tuple(torch.where(small, horner(theta2, c), f) for c, f in zip(taylor, closed_forms))
    theta2_small = theta2.masked_select(small)
    return tuple(f.masked_scatter(small, horner(theta2_small, c)) for c, f in zip(taylor, closed_forms))


def rotation_coefficients(theta2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(sin θ/θ, (1 - cos θ)/θ², (θ - sin θ)/θ³) together, sharing one sin/cos pair of θ/2."""

    def closed(t2: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        s, c = torch.sin(0.5 * t), torch.cos(0.5 * t)
        sin = 2.0 * s * c
        return sin / t, 2.0 * s * s / t2, (t - sin) / (t2 * t)

    a, b, c = guarded(theta2, (SINC, ONE_MINUS_COS, THETA_MINUS_SIN), closed)
    return a, b, c


def sinc(theta2: Tensor) -> Tensor:
    """sin θ / θ as a function of θ²."""
    return guarded(theta2, (SINC,), lambda t2, t: (torch.sin(t) / t,))[0]


def one_minus_cos(theta2: Tensor) -> Tensor:
    """(1 - cos θ) / θ², written as 2 sin²(θ/2)/θ² to avoid cancellation."""
    return guarded(theta2, (ONE_MINUS_COS,), lambda t2, t: (2.0 * torch.sin(0.5 * t) ** 2 / t2,))[0]


def theta_minus_sin(theta2: Tensor) -> Tensor:
    """(θ - sin θ) / θ³."""
    return guarded(theta2, (THETA_MINUS_SIN,), lambda t2, t: ((t - torch.sin(t)) / (t2 * t),))[0]


def jr_inv_coefficient(theta2: Tensor) -> Tensor:
    """1/θ² - cot(θ/2)/(2θ), the φ^² coefficient of J_r⁻¹(φ).

    The textbook form 1/θ² - (1 + cos θ)/(2θ sin θ) is 0/0 at θ = π; with cot(θ/2) =
    cos(θ/2)/sin(θ/2) it is regular on (0, 2π) and exactly 1/π² at θ = π.
    """

    def closed(t2: Tensor, t: Tensor) -> tuple[Tensor]:
        half = 0.5 * t
        return (1.0 / t2 - torch.cos(half) / (2.0 * t * torch.sin(half)),)

    return guarded(theta2, (JR_INV,), closed)[0]


def se3_q2(theta2: Tensor) -> Tensor:
    """(θ² + 2cos θ - 2) / (2θ⁴), second coefficient of the SE(3) Q-matrix."""
    return guarded(theta2, (SE3_Q2,), lambda t2, t: ((t2 - 4.0 * torch.sin(0.5 * t) ** 2) / (2.0 * t2**2),))[0]


def se3_q3(theta2: Tensor) -> Tensor:
    """(2θ - 3 sin θ + θ cos θ) / (2θ⁵), third coefficient of the SE(3) Q-matrix."""

    def closed(t2: Tensor, t: Tensor) -> tuple[Tensor]:
        return ((2.0 * t - 3.0 * torch.sin(t) + t * torch.cos(t)) / (2.0 * t2**2 * t),)

    return guarded(theta2, (SE3_Q3,), closed)[0]
