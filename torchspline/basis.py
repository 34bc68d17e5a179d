"""Uniform B-spline blending matrices of any order k ≥ 2 (Sommer et al., CVPR 2020, eq. 17–21, after Qin 2000).

For a segment with normalized time u ∈ [0, 1] and monomials 𝐮 = [1, u, …, u^{k-1}]ᵀ:

    basis weights       b(u) = M^(k) 𝐮,   p(u) = Σ_j b_j(u) p_{i+j}                (eq. 17)
    cumulative weights  λ(u) = M̃^(k) 𝐮,  m̃_{j,n} = Σ_{s ≥ j} m_{s,n}, λ_0 ≡ 1     (eq. 19–21)

    m_{s,n} = C(k-1, n)/(k-1)! · Σ_{l=s}^{k-1} (-1)^{l-s} C(k, l-s) (k-1-l)^{k-1-n}  (eq. 18)

Derivatives w.r.t. u act on the monomials only: d𝐮/du = D 𝐮 with D[n, n-1] = n, so the r-th
derivative weights are (M D^r) 𝐮. The matrices are computed exactly in rational arithmetic and
cached per (k, kind, derivative order, dtype, device). One matrix costs about k⁴ or more (big-integer
sums of powers); the cumulative form and each further derivative are built from it in O(k²). That
cost is why orders are limited to k ≤ 32 (:data:`torchspline._validation.MAX_SPLINE_ORDER`).
"""

from __future__ import annotations

from fractions import Fraction
from math import comb, factorial

import torch
from torch import Tensor

from ._tracing import constant_cache
from ._validation import check_int, check_order


def _check_derivative(derivative: object) -> int:
    """The derivative order r as a Python int (numpy integers accepted); bools, floats and r < 0 are rejected."""
    return check_int(derivative, "derivative", low=0)


def _check_cumulative(cumulative: object) -> bool:
    if not isinstance(cumulative, bool):
        raise TypeError(f"cumulative must be a bool, got {type(cumulative).__name__} {cumulative!r}")
    return cumulative


def blending_fractions(order: int, cumulative: bool = False, derivative: int = 0) -> tuple[tuple[Fraction, ...], ...]:
    """Exact entries of M^(k) D^r (or M̃^(k) D^r) as nested tuples of Fractions, indexed ``[row j][power n]``."""
    # Validated before the cache: lru_cache would otherwise map 4.0 (== 4) or True (== 1) to cached entries.
    return _blending_fractions(check_order(order), _check_cumulative(cumulative), _check_derivative(derivative))


@constant_cache
def _blending_fractions(order: int, cumulative: bool, derivative: int) -> tuple[tuple[Fraction, ...], ...]:
    k = order
    if derivative >= k:  # D^r = 0 for r ≥ k: the weights are polynomials of degree k − 1
        return tuple(tuple(Fraction(0) for _ in range(k)) for _ in range(k))
    if derivative:
        # (M D)[j, n] = M[j, n+1] · (n+1): differentiating u^{n+1} gives (n+1) u^n. Built from the
        # cached r − 1 matrix, so a stack r = 0..R costs one matrix plus O(R k²).
        previous = _blending_fractions(order, cumulative, derivative - 1)
        return tuple(tuple(row[n + 1] * (n + 1) if n + 1 < k else Fraction(0) for n in range(k)) for row in previous)
    if cumulative:  # m̃_j = Σ_{s ≥ j} m_s, as suffix sums of the rows (O(k²))
        plain = _blending_fractions(order, False, 0)
        rows: list[tuple[Fraction, ...]] = []
        total = tuple(Fraction(0) for _ in range(k))
        for row in reversed(plain):
            total = tuple(a + b for a, b in zip(total, row))
            rows.append(total)
        return tuple(reversed(rows))
    return tuple(
        tuple(
            Fraction(comb(k - 1, n), factorial(k - 1))
            * sum((-1) ** (l - s) * comb(k, l - s) * (k - 1 - l) ** (k - 1 - n) for l in range(s, k))
            for n in range(k)
        )
        for s in range(k)
    )


@constant_cache
def _coefficient_stack(order: int, cumulative: bool, max_derivative: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    check_order(order)  # on a cache miss only: weights() takes the order unchecked
    rows = [_blending_fractions(order, cumulative, r) for r in range(max_derivative + 1)]
    values = [[[float(x) for x in row] for row in matrix] for matrix in rows]
    return torch.tensor(values, dtype=dtype, device=device)  # (R+1, k, k)


def coefficient_stack(order: int, max_derivative: int, *, cumulative: bool, dtype: torch.dtype, device: torch.device) -> Tensor:
    """The (R+1, k, k) stack of blending matrices M D^r for r = 0..R (cached, do not modify)."""
    return _coefficient_stack(order, cumulative, max_derivative, dtype, torch.device(device))


def blending_matrix(
    order: int,
    *,
    cumulative: bool = False,
    derivative: int = 0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Tensor:
    """M^(k) D^r (or the cumulative M̃^(k) D^r) as a (k, k) tensor; cached, do not modify in place.

    ``order`` (2 ≤ k ≤ 32, see :data:`torchspline._validation.MAX_SPLINE_ORDER`) and ``derivative``
    (r ≥ 0; zero for r ≥ k) must be integers (not bools or floats), ``dtype`` a floating-point
    torch.dtype (the entries are fractions), ``device`` a torch.device or string.
    """
    order = check_order(order)
    derivative = _check_derivative(derivative)
    cumulative = _check_cumulative(cumulative)
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating-point torch.dtype (the entries are fractions), got {dtype!r}")
    if device is None:
        device = torch.device("cpu")
    elif isinstance(device, str):
        try:
            device = torch.device(device)
        except RuntimeError as error:
            raise ValueError(f"device: invalid device string {device!r} ({error})") from None
    elif not isinstance(device, torch.device):
        raise TypeError(f"device must be a torch.device, a string or None, got {type(device).__name__} {device!r}")
    if derivative >= order:  # the weights are polynomials of degree k − 1 (no stack of r + 1 matrices)
        return torch.zeros(order, order, dtype=dtype, device=device)
    return _coefficient_stack(order, cumulative, derivative, dtype, device)[derivative]


def monomials(u: Tensor, order: int) -> Tensor:
    """[1, u, …, u^{k-1}]: (...) -> (..., k), by repeated products (finite gradient at u = 0)."""
    return torch.stack(_powers(u, order), dim=-1)


def _powers(u: Tensor, order: int) -> list[Tensor]:
    powers = [torch.ones_like(u), u]
    for _ in range(order - 2):
        powers.append(powers[-1] * u)
    return powers


def weights(u: Tensor, order: int, max_derivative: int, *, cumulative: bool) -> Tensor:
    """Blending weights and their u-derivatives at u: (...) -> (..., R+1, k) for r = 0..R.

    ``weights(...)[..., r, j]`` is d^r b_j / du^r (or d^r λ_j / du^r when ``cumulative``).
    """
    coeffs = _coefficient_stack(order, cumulative, max_derivative, u.dtype, u.device)  # (R+1, k, k)
    U = monomials(u, order)  # (..., k)
    return torch.einsum("...n,rjn->...rj", U, coeffs)


def weights_leading(u: Tensor, coefficients: Tensor) -> Tensor:
    """The same weights in component-major layout: (...) -> (R+1, k, ...), for the spline kernels.

    ``coefficients``: the (R+1, k, k) stack from :func:`coefficient_stack` (passed in, so that
    torch.compile does not trace the exact rational arithmetic). ``weights_leading(...)[r, j]`` is
    a contiguous (...) block, like ``weights(...)[..., r, j]``.
    """
    order = coefficients.shape[-1]
    U = torch.stack(_powers(u, order)).flatten(1)  # (k, numel)
    return (coefficients.flatten(0, 1) @ U).view(*coefficients.shape[:2], *u.shape)
