r"""Cumulative B-splines on matrix Lie groups (SO(3), SE(3)): value and time derivatives.

    X(u) = X_i · Π_{j=1}^{k-1} A_j(u),  A_j = Exp(λ_j(u) d_j),  d_j = Log(X_{i+j-1}⁻¹ X_{i+j})  (eq. 23–26)

Recursive method (Sommer et al., Theorems 5.2 and 5.3), for j = 1 … k-1 with ω^(1) = ω̇^(1) = 0:

    ω^(j+1) = Adj_{A_j⁻¹} ω^(j) + λ̇_j d_j                                    (eq. 34; SO(3): eq. 38)
    ω̇^(j+1) = λ̇_j [ω^(j+1), d_j] + Adj_{A_j⁻¹} ω̇^(j) + λ̈_j d_j               (eq. 41; SO(3): eq. 46)

and Ẋ = X ω^, Ẍ = X(ω^² + ω̇^) with ω = ω^(k) (derivatives w.r.t. u; [a, b] = (a^ b^ - b^ a^)^∨).

Jerk (third derivative), derived by differentiating eq. 41 once more. Write ā_j = Adj_{A_j⁻¹} ω̇^(j).
Because A_j = Exp(λ_j d_j), d/du Adj_{A_j⁻¹} = -λ̇_j ad_{d_j} Adj_{A_j⁻¹}, hence for any v(u)

    d/du (Adj_{A_j⁻¹} v) = Adj_{A_j⁻¹} v̇ - λ̇_j [d_j, Adj_{A_j⁻¹} v] = Adj_{A_j⁻¹} v̇ + λ̇_j [Adj_{A_j⁻¹} v, d_j].

Differentiating the three terms of eq. 41 (d_j is constant in u):

    ω̈^(j+1) = λ̈_j [ω^(j+1), d_j] + λ̇_j [ω̇^(j+1), d_j]           (first term)
             + Adj_{A_j⁻¹} ω̈^(j) + λ̇_j [ā_j, d_j]                  (second term, by the rule above)
             + λ⃛_j d_j                                              (third term)
           = Adj_{A_j⁻¹} ω̈^(j) + λ̈_j [ω^(j+1), d_j] + λ̇_j [ω̇^(j+1) + ā_j, d_j] + λ⃛_j d_j,

with ω̈^(1) = 0, so jerk costs one more adjoint action and two brackets per step. The tests check it
against central differences of the acceleration inside a segment (where it is smooth) and against
the product rule below.

Product-rule method (eq. 30/32, the classic baseline): each derivative of the product is expanded,

    X^(r) = X_i Σ_{|α| = r} r!/(α_1!…α_{k-1}!) Π_j A_j^(α_j),
    A_j' = λ̇ D A,  A_j'' = (λ̈ D + λ̇² D²) A,  A_j''' = (λ⃛ D + 3λ̇λ̈ D² + λ̇³ D³) A,  D = d_j^,

and the body derivatives are read off X⁻¹X^(r) with Ω = ω^, Ω̇ = ω̇^:

    ω = (X⁻¹Ẋ)^∨,  ω̇ = (X⁻¹Ẍ - Ω²)^∨,  ω̈ = (X⁻¹X⃛ - Ω³ - 2ΩΩ̇ - Ω̇Ω)^∨.

It costs O(k^{r+1}) matrix products and serves as an independent oracle and benchmark baseline.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass
from math import factorial
from typing import Callable

import torch
from torch import Tensor

from .. import _validation as V
from .. import basis
from .base import UniformSpline, gather_windows


@dataclass(frozen=True)
class MatrixLieGroup:
    """The operations a cumulative spline needs from a matrix Lie group."""

    name: str
    matrix_size: int
    tangent_dim: int
    exp: Callable[[Tensor], Tensor]
    log: Callable[[Tensor], Tensor]
    inverse: Callable[[Tensor], Tensor]
    hat: Callable[[Tensor], Tensor]
    vee: Callable[[Tensor], Tensor]
    inverse_adjoint_apply: Callable[[Tensor, Tensor], Tensor]  # (X, v) -> Adj_{X⁻¹} v
    bracket: Callable[[Tensor, Tensor], Tensor]  # (a, b) -> [a^, b^]^∨
    check: Callable[[Tensor, str], None]  # raises if not on the manifold


@functools.lru_cache(maxsize=None)
def _compositions(total: int, parts: int) -> tuple[tuple[tuple[int, ...], int], ...]:
    """All (α, multinomial coefficient) with α ∈ ℕ^parts and Σα = total."""
    out = []
    for alpha in itertools.product(range(total + 1), repeat=parts):
        if sum(alpha) == total:
            coeff = factorial(total)
            for a in alpha:
                coeff //= factorial(a)
            out.append((alpha, coeff))
    return tuple(out)


class LieGroupSpline(UniformSpline):
    """Cumulative B-spline of order k on a matrix Lie group; subclasses fix ``group``.

    Knots: (*B, N, n, n). Derivatives are body-frame: velocity ω with Ẋ = X ω^ (per second),
    acceleration dω/dt, jerk d²ω/dt².
    """

    group: MatrixLieGroup

    def __init__(self, knots: Tensor, order: int = 4, dt: float = 1.0, t0: float = 0.0) -> None:
        super().__init__(order, dt, t0)
        n = self.group.matrix_size
        knots = V.check_tensor(knots, "knots")
        V.check_knot_shape(knots, "knots", (n, n), self.order)
        V.check_finite(knots, "knots")
        self.group.check(knots, "knots")
        self.register_buffer("_knots", knots)

    @property
    def knots(self) -> Tensor:
        """(*B, N, n, n) knots on the group."""
        return self._knots

    @property
    def num_knots(self) -> int:
        return self._knots.shape[-3]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self._knots.shape[:-3])

    @property
    def dtype(self) -> torch.dtype:
        return self._knots.dtype

    @property
    def device(self) -> torch.device:
        return self._knots.device

    def knot_differences(self) -> Tensor:
        """d = Log(X_{n-1}⁻¹ X_n) for n = 1 … N-1: (*B, N-1, D). Depends on the knots only."""
        G = self.group
        return G.log(G.inverse(self._knots[..., :-1, :, :]) @ self._knots[..., 1:, :, :])

    def _evaluate_segments(self, start: Tensor, u: Tensor, derivatives: int, method: str) -> list[Tensor]:
        k = self.order
        # d_j once per call for all knots (not per query), then the k-1 per query.
        d = gather_windows(self.knot_differences(), start, k - 1, 1)  # (*B, M, k-1, D)
        X0 = gather_windows(self._knots, start, 1, 2).squeeze(-3)  # (*B, M, n, n)
        lam = basis.weights(u, k, derivatives, cumulative=True)[..., 1:]  # (..., M, R+1, k-1)
        A = self.group.exp(lam[..., 0, :, None] * d)  # (*B, M, k-1, n, n)
        if method == "recursive":
            return self._recursive(X0, A, d, lam, derivatives)
        return self._product(X0, A, d, lam, derivatives)

    def _recursive(self, X0: Tensor, A: Tensor, d: Tensor, lam: Tensor, R: int) -> list[Tensor]:
        G = self.group
        value = X0
        for j in range(self.order - 1):
            value = value @ A[..., j, :, :]
        if R == 0:
            return [value]
        # j = 1 (index 0): ω^(1) = ω̇^(1) = ω̈^(1) = 0, so ω^(2) = λ̇ d, ω̇^(2) = λ̈ d, ω̈^(2) = λ⃛ d.
        coeff = [lam[..., r, :, None] for r in range(R + 1)]  # (..., M, k-1, 1) each
        d0 = d[..., 0, :]
        omega = coeff[1][..., 0, :] * d0
        omega_dot = coeff[2][..., 0, :] * d0 if R >= 2 else None
        omega_ddot = coeff[3][..., 0, :] * d0 if R >= 3 else None
        for j in range(1, self.order - 1):
            Aj, dj = A[..., j, :, :], d[..., j, :]
            l1 = coeff[1][..., j, :]
            omega = G.inverse_adjoint_apply(Aj, omega) + l1 * dj
            if R >= 2:
                l2 = coeff[2][..., j, :]
                a_bar = G.inverse_adjoint_apply(Aj, omega_dot)
                new_omega_dot = l1 * G.bracket(omega, dj) + a_bar + l2 * dj
                if R >= 3:
                    l3 = coeff[3][..., j, :]
                    omega_ddot = (
                        G.inverse_adjoint_apply(Aj, omega_ddot)
                        + l2 * G.bracket(omega, dj)
                        + l1 * G.bracket(new_omega_dot + a_bar, dj)
                        + l3 * dj
                    )
                omega_dot = new_omega_dot
        return [value, omega, omega_dot, omega_ddot][: R + 1]

    def _product(self, X0: Tensor, A: Tensor, d: Tensor, lam: Tensor, R: int) -> list[Tensor]:
        G = self.group
        parts = self.order - 1
        D = G.hat(d)  # (*B, M, k-1, n, n)
        l1, l2, l3 = (lam[..., r, :, None, None] if r <= R else None for r in (1, 2, 3))
        # A_j^(r) for r = 0..R, each (*B, M, k-1, n, n).
        dA = [A]
        if R >= 1:
            dA.append(l1 * D @ A)
        if R >= 2:
            D2 = D @ D
            dA.append((l2 * D + l1 * l1 * D2) @ A)
        if R >= 3:
            dA.append((l3 * D + 3 * l1 * l2 * D2 + l1**3 * (D2 @ D)) @ A)
        X_derivs = []
        for r in range(R + 1):
            total = None
            for alpha, coeff in _compositions(r, parts):
                term = X0
                for j, a in enumerate(alpha):
                    term = term @ dA[a][..., j, :, :]
                term = term * coeff if coeff != 1 else term
                total = term if total is None else total + term
            X_derivs.append(total)
        value = X_derivs[0]
        out = [value]
        if R >= 1:
            X_inv = G.inverse(value)
            omega = G.vee(X_inv @ X_derivs[1])
            W = G.hat(omega)
            out.append(omega)
        if R >= 2:
            omega_dot = G.vee(X_inv @ X_derivs[2] - W @ W)
            Wd = G.hat(omega_dot)
            out.append(omega_dot)
        if R >= 3:
            out.append(G.vee(X_inv @ X_derivs[3] - W @ W @ W - 2 * W @ Wd - Wd @ W))
        return out
