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

Analytic backward (reverse mode through the recursion; generalizes Theorems 5.4–5.6 from SO(3) to
any matrix group, here SO(3) and SE(3)). Perturbations of the output value are taken on the right,
X ← X Exp(ε), which the recursion propagates naturally; knots are perturbed on the left,
X_n ← Exp(δ_n) X_n. Three identities carry everything (A = Exp(λ d), v̄ = Adj_{A⁻¹} v):

    ∂(Adj_{A⁻¹} v)/∂d = λ ad_{v̄} J_r(λ d),    ∂(Adj_{A⁻¹} v)/∂λ = [v̄, d],    ∂[a, d]/∂a = -ad_d,

the first from Exp(λ(d + ε)) = A Exp(λ J_r(λd) ε) and Adj_{Exp(η)} v ≈ v + [η, v] (for SO(3) it
is paper eq. 51 with J_l(λd) = A J_r(λd)); and for the value,
X(d_j + ε) = X Exp(Adj_{P_j} λ_j J_r(λ_j d_j) ε) with P_j = (A_{j+1} ⋯ A_{k-1})⁻¹ (eq. 62–64).
Walking j = k-1 … 1 with running cotangents ḡ_X (value, right tangent), ḡ_ω, ḡ_ω̇, ḡ_ω̈, each step
pulls the cotangents back through Adj_{A_j⁻¹}ᵀ (which also turns ḡ_X into Adj_{P_{j-1}}ᵀ ḡ_X) and
collects, with y_j = ḡ_X + ad_{ω̄_j}ᵀ ḡ_ω + ad_{ā_j}ᵀ ḡ_ā + ad_{b̄_j}ᵀ ḡ_ω̈,

    ∂L/∂d_j  = λ_j J_r(λ_j d_j)ᵀ y_j + (direct terms: λ̇ ḡ_ω + λ̈ ḡ_ω̇ + λ⃛ ḡ_ω̈ + bracket terms),
    ∂L/∂λ_j  = d_j · y_j,   ∂L/∂λ̇_j, ∂L/∂λ̈_j, ∂L/∂λ⃛_j from the explicit terms,

with a single J_r application per step, so value, velocity, acceleration and jerk together cost
O(k) per query. ∂L/∂u = Σ_j Σ_r ∂L/∂λ_j^(r) · λ_j^(r+1). The knot X_i enters explicitly with
∂L/∂δ_i = Adj_{X_i⁻¹}ᵀ (Adj_{P_0}ᵀ ḡ_X), and the differences through (paper eq. 47, any group)

    ∂d_m/∂δ_{m+1} = J_r⁻¹(d_m) Adj_{X_{m+1}⁻¹} =: K_m,    ∂d_m/∂δ_m = -K_m,

applied once per knot difference after the per-query cotangents are summed (O(N)). The matrix
gradient returned for a knot is the tangential one with that left cotangent (DESIGN.md).
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass, fields
from math import factorial
from typing import Callable

import torch
from torch import Tensor

from .. import _validation as V
from .. import basis
from .base import UniformSpline, gather_windows, scatter_windows, sum_to_batch

Op = Callable[..., Tensor]


@dataclass(frozen=True)
class MatrixLieGroup:
    """The operations a cumulative spline and its analytic backward need from a matrix Lie group."""

    name: str
    matrix_size: int
    tangent_dim: int
    exp: Op
    log: Op
    inverse: Op
    hat: Op
    vee: Op
    adjoint: Op  # X -> Adj_X (D, D)
    inverse_adjoint_apply: Op  # (X, v) -> Adj_{X⁻¹} v
    inverse_adjoint_transpose_apply: Op  # (X, g) -> Adj_{X⁻¹}ᵀ g
    bracket: Op  # (a, b) -> [a^, b^]^∨ = ad_a b
    ad_transpose_apply: Op  # (a, g) -> ad_aᵀ g
    right_jacobian_transpose_apply: Op  # (φ, y) -> J_r(φ)ᵀ y
    right_jacobian_inv_transpose_apply: Op  # (φ, y) -> J_r⁻¹(φ)ᵀ y
    right_tangent_gradient: Op  # (X, G) -> cotangent of X Exp(ε)
    tangential_matrix_gradient: Op  # (X, g) -> tangential G with left cotangent g
    project: Op  # nearest group element (removes rounding drift)
    check: Callable[[Tensor, str], None]  # raises if not on the manifold

    @classmethod
    def from_module(cls, module, name: str, matrix_size: int, tangent_dim: int, check) -> "MatrixLieGroup":
        """The group whose operations are the same-named functions of a functional module
        (``torchspline.lie.so3`` or ``se3``); ``project`` is the module's ``normalize``."""
        fixed = {"name", "matrix_size", "tangent_dim", "project", "check"}
        ops = {f.name: getattr(module, f.name) for f in fields(cls) if f.name not in fixed}
        return cls(name=name, matrix_size=matrix_size, tangent_dim=tangent_dim, project=module.normalize,
                   check=check, **ops)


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


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1)


def _add(a: Tensor | None, b: Tensor) -> Tensor:
    return b if a is None else a + b


def recursive_forward(G: MatrixLieGroup, X0: Tensor, A: Tensor, d: Tensor, lam: Tensor, R: int, keep: bool):
    """Theorems 5.2/5.3 and the jerk recursion.

    X0 (*B, M, n, n), A (*B, M, k-1, n, n), d (*B, M, k-1, D), lam (…, M, ≥R+1, k-1) with
    lam[..., r, j] = d^r λ_{j+1}/du^r. Returns [value, ω, ω̇, ω̈][:R+1] (u-derivatives) and, if
    ``keep``, the per-step intermediates the reverse recursion needs.
    """
    steps = A.shape[-3]
    value = X0
    for j in range(steps):
        value = value @ A[..., j, :, :]
    state = {"value": value, "omega": [], "omega_dot": [], "abar": [], "bbar": []} if keep else None
    if R == 0:
        return [value], state
    coeff = [lam[..., r, :, None] for r in range(R + 1)]  # (..., M, k-1, 1)
    omega = omega_dot = omega_ddot = None
    for j in range(steps):
        Aj, dj = A[..., j, :, :], d[..., j, :]
        l1 = coeff[1][..., j, :]
        # j = 0: ω^(1) = ω̇^(1) = ω̈^(1) = 0, so the adjoint and bracket terms vanish.
        wbar = G.inverse_adjoint_apply(Aj, omega) if j else None
        omega = _add(wbar, l1 * dj)
        if R >= 2:
            l2 = coeff[2][..., j, :]
            abar = G.inverse_adjoint_apply(Aj, omega_dot) if j else None
            new_omega_dot = (l2 * dj) if not j else l1 * G.bracket(omega, dj) + abar + l2 * dj
            if R >= 3:
                l3 = coeff[3][..., j, :]
                bbar = G.inverse_adjoint_apply(Aj, omega_ddot) if j else None
                omega_ddot = (
                    l3 * dj
                    if not j
                    else bbar + l2 * G.bracket(omega, dj) + l1 * G.bracket(new_omega_dot + abar, dj) + l3 * dj
                )
                if keep:
                    state["bbar"].append(bbar)
            omega_dot = new_omega_dot
            if keep:
                state["abar"].append(abar)
                state["omega_dot"].append(omega_dot)
        if keep:
            state["omega"].append(omega)
    return [value, omega, omega_dot, omega_ddot][: R + 1], state


def recursive_backward(
    G: MatrixLieGroup, A: Tensor, d: Tensor, lam: Tensor, state: dict, g_value, g_vel, g_acc, g_jerk,
    need_weights: bool = True,
):
    """Vector–Jacobian product of :func:`recursive_forward` (see the module docstring).

    g_value: cotangent of the right perturbation of the value (…, M, D) or None; g_vel, g_acc,
    g_jerk: cotangents of the u-derivatives (…, M, D) or None. Leading probe dimensions in front
    of the cotangents broadcast (used for Jacobian blocks). Returns (∂L/∂d (…, M, k-1, D),
    ∂L/∂η (…, M, D) for X_i Exp(η), ∂L/∂λ^(r) as a list over r of (…, M, k-1) or None). With
    ``need_weights=False`` (no gradient w.r.t. t wanted) the ∂L/∂λ terms are not computed.
    """
    steps = A.shape[-3]
    top = max((r for r, g in enumerate((g_vel, g_acc, g_jerk), start=1) if g is not None), default=0)
    gV, gw, gwd, gwdd = g_value, g_vel, g_acc, g_jerk
    g_d = [None] * steps
    g_lam = [[None] * steps for _ in range(top + 1)]
    for j in reversed(range(steps)):
        Aj, dj = A[..., j, :, :], d[..., j, :]
        lj = [lam[..., r, j, None] for r in range(top + 1)]
        gd = y = None
        glam = [None] * (top + 1)
        if top >= 1:
            w1 = state["omega"][j]  # ω^(j+1)
        g_abar = None
        if gwdd is not None:  # ω̈ = b̄ + λ̈[ω, d] + λ̇[ω̇ + ā, d] + λ⃛ d
            wd1, abar, bbar = state["omega_dot"][j], state["abar"][j], state["bbar"][j]
            pulled = G.ad_transpose_apply(dj, gwdd)  # VJP of [·, d_j] is -ad_{d_j}ᵀ
            gw = _add(gw, -lj[2] * pulled)
            gwd = _add(gwd, -lj[1] * pulled)
            g_abar = -lj[1] * pulled if j else None
            mixed = wd1 if abar is None else wd1 + abar
            gd = lj[3] * gwdd + lj[2] * G.ad_transpose_apply(w1, gwdd) + lj[1] * G.ad_transpose_apply(mixed, gwdd)
            if need_weights:
                glam[3] = _dot(gwdd, dj)
                glam[2] = _dot(gwdd, G.bracket(w1, dj))
                glam[1] = _dot(gwdd, G.bracket(mixed, dj))
            if j:
                y = G.ad_transpose_apply(bbar, gwdd)
                gwdd = G.inverse_adjoint_transpose_apply(Aj, gwdd)
        if gwd is not None:  # ω̇ = λ̇[ω, d] + ā + λ̈ d
            pulled = G.ad_transpose_apply(dj, gwd)
            gw = _add(gw, -lj[1] * pulled)
            gd = _add(gd, lj[2] * gwd + lj[1] * G.ad_transpose_apply(w1, gwd))
            if need_weights:
                glam[2] = _add(glam[2], _dot(gwd, dj))
                glam[1] = _add(glam[1], _dot(gwd, G.bracket(w1, dj)))
            if j:
                g_abar = _add(g_abar, gwd)
                y = _add(y, G.ad_transpose_apply(state["abar"][j], g_abar))
                gwd = G.inverse_adjoint_transpose_apply(Aj, g_abar)
        if gw is not None:  # ω = ω̄ + λ̇ d
            gd = _add(gd, lj[1] * gw)
            if need_weights:
                glam[1] = _add(glam[1], _dot(gw, dj))
            if j:
                wbar = w1 - lj[1] * dj
                y = _add(y, G.ad_transpose_apply(wbar, gw))
                gw = G.inverse_adjoint_transpose_apply(Aj, gw)
        if gV is not None:
            y = _add(y, gV)
            gV = G.inverse_adjoint_transpose_apply(Aj, gV)
        if y is not None:  # everything that reaches d_j and λ_j through A_j = Exp(λ_j d_j)
            gd = _add(gd, lj[0] * G.right_jacobian_transpose_apply(lj[0] * dj, y))
            if need_weights:
                glam[0] = _dot(y, dj)
        g_d[j] = gd
        for r in range(top + 1):
            g_lam[r][j] = glam[r]
    shape = torch.broadcast_shapes(*(g.shape for g in g_d if g is not None))
    g_d = torch.stack([g.expand(shape) for g in g_d], dim=-2)
    return g_d, gV, [_stack_or_none(col, shape[:-1]) for col in g_lam]


def _stack_or_none(values: list, shape: torch.Size) -> Tensor | None:
    """Stack per-step values (None = 0) along a new last dim, or None if all are None."""
    present = [v for v in values if v is not None]
    if not present:
        return None
    zeros = present[0].new_zeros(())
    return torch.stack([(zeros if v is None else v).expand(shape) for v in values], dim=-1)


def weights_gradient_to_u(g_lam: list, lam: Tensor) -> Tensor:
    """∂L/∂u = Σ_r Σ_j ∂L/∂λ_j^(r) · λ_j^(r+1); lam must hold derivatives up to len(g_lam)."""
    total = None
    for r, g in enumerate(g_lam):
        if g is not None:
            total = _add(total, (g * lam[..., r + 1, :]).sum(-1))
    return total


class LieGroupSpline(UniformSpline):
    """Cumulative B-spline of order k on a matrix Lie group; subclasses fix ``group``.

    Knots: (*B, N, n, n). Derivatives are body-frame: velocity ω with Ẋ = X ω^ (per second),
    acceleration dω/dt, jerk d²ω/dt². Trainable parameters: ``delta`` (*B, N, D), knots =
    Exp(δ)·base_knots (see :class:`UniformSpline`).
    """

    group: MatrixLieGroup
    knot_trailing_ndim = 2

    def __init__(
        self, knots: Tensor, order: int = 4, dt: float = 1.0, t0: float = 0.0, trainable: bool | None = None
    ) -> None:
        super().__init__(order, dt, t0)
        n = self.group.matrix_size
        knots = V.check_tensor(knots, "knots")
        V.check_knot_shape(knots, "knots", (n, n), self.order)
        V.check_finite(knots.detach(), "knots")
        self.group.check(knots.detach(), "knots")
        self._init_knot_storage(knots, trainable)

    @property
    def tangent_dim(self) -> int:
        return self.group.tangent_dim

    def _retract(self, base: Tensor, delta: Tensor) -> Tensor:
        return self.group.exp(delta) @ base

    def _project(self, knots: Tensor) -> Tensor:
        return self.group.project(knots)

    def knot_differences(self, knots: Tensor | None = None) -> Tensor:
        """d = Log(X_{n-1}⁻¹ X_n) for n = 1 … N-1: (*B, N-1, D). Depends on the knots only."""
        G = self.group
        X = self.knots if knots is None else knots
        return G.log(G.inverse(X[..., :-1, :, :]) @ X[..., 1:, :, :])

    # ---- kernels -----------------------------------------------------------------------------
    def _prepare(self, X: Tensor, start: Tensor, u: Tensor, max_weight_derivative: int):
        k = self.order
        d_all = self.knot_differences(X)  # once per call, for all knots (not per query)
        d = gather_windows(d_all, start, k - 1, 1)  # (*B, M, k-1, D)
        X0 = gather_windows(X, start, 1, 2).squeeze(-3)  # (*B, M, n, n)
        lam = basis.weights(u, k, max_weight_derivative, cumulative=True)[..., 1:]  # (..., M, R+1, k-1)
        A = self.group.exp(lam[..., 0, :, None] * d)  # (*B, M, k-1, n, n)
        return d_all, d, X0, lam, A

    def _evaluate_segments(self, knots, start, u, derivatives, method):
        (X,) = knots
        _, d, X0, lam, A = self._prepare(X, start, u, derivatives)
        if method == "recursive":
            return recursive_forward(self.group, X0, A, d, lam, derivatives, False)[0]
        return self._product(X0, A, d, lam, derivatives)

    def _kernel_forward(self, knots, start, u, derivatives, keep_state):
        (X,) = knots
        # One more weight derivative than outputs: the backward's ∂/∂u needs λ^(R+1).
        d_all, d, X0, lam, A = self._prepare(X, start, u, derivatives + (1 if keep_state else 0))
        outputs, state = recursive_forward(self.group, X0, A, d, lam, derivatives, keep_state)
        if keep_state:
            state.update(d_all=d_all, d=d, X0=X0, lam=lam, A=A)
        return outputs, state

    def _kernel_backward(self, knots, start, u, state, grads, need_u, need_knots):
        (X,) = knots
        G = self.group
        grads = list(grads) + [None] * (4 - len(grads))
        g_value = None if grads[0] is None else G.right_tangent_gradient(state["value"], grads[0])
        if all(g is None for g in [g_value] + grads[1:]):
            return [None], None
        g_d, g_eta, g_lam = recursive_backward(
            G, state["A"], state["d"], state["lam"], state, g_value, *grads[1:], need_weights=need_u
        )
        grad_u = weights_gradient_to_u(g_lam, state["lam"]) if need_u else None
        if not need_knots[0]:  # e.g. only a time offset is being estimated: skip the O(N) pullback
            return [None], grad_u
        g_X0 = None if g_eta is None else G.inverse_adjoint_transpose_apply(state["X0"], g_eta)
        N = self.num_knots
        # Sum over queries (and broadcast batch dims) first: the pullback through d_m is linear.
        g_diff = sum_to_batch(scatter_windows(g_d, start, N - 1, 1), self.batch_shape, 2)  # (*B, N-1, D)
        g_first = None if g_X0 is None else sum_to_batch(scatter_windows(g_X0.unsqueeze(-2), start, N, 1), self.batch_shape, 2)
        g_left = self._difference_cotangents_to_knots(X[..., 1:, :, :], state["d_all"], g_diff, g_first)
        return [G.tangential_matrix_gradient(X, g_left)], grad_u

    def _difference_cotangents_to_knots(self, X_next, d, g_d, g_first):
        """Left cotangents of consecutive knots from cotangents of the differences between them.

        X_next, d, g_d: (…, L-1, ·) — the second knot of each difference, the difference, and its
        cotangent; g_first: extra cotangent (…, D) or (…, L, D) on the knots or None. Knot j gets
        +K_{j-1}ᵀ ḡ_{d_{j-1}} - K_jᵀ ḡ_{d_j} (paper eq. 47–49), for the whole knot sequence (the
        backward, L = N) or for a query's window of k knots (Jacobian blocks, L = k).
        """
        z = self._difference_pullback(X_next, d, g_d)
        pad = torch.zeros_like(z[..., :1, :])
        g_knot = torch.cat((pad, z), dim=-2) - torch.cat((z, pad), dim=-2)
        return g_knot if g_first is None else g_knot + g_first

    def _difference_pullback(self, X_next: Tensor, d: Tensor, g: Tensor) -> Tensor:
        """K_mᵀ g = Adj_{X_{m+1}⁻¹}ᵀ J_r⁻¹(d_m)ᵀ g (paper eq. 47 for any group)."""
        G = self.group
        return G.inverse_adjoint_transpose_apply(X_next, G.right_jacobian_inv_transpose_apply(d, g))

    def _kernel_jacobians(self, knots, start, u, derivatives):
        (X,) = knots
        G, D, k = self.group, self.tangent_dim, self.order
        outputs, state = self._kernel_forward(knots, start, u, derivatives, True)
        query_dims = state["value"].ndim - 2  # (*B, M)
        # One probe per output component: row a of each block is the VJP with cotangent e_a.
        probes = torch.eye(D, dtype=X.dtype, device=X.device).view(D, *([1] * query_dims), D)
        # Value: left error Log(X' X⁻¹) = Adj_X (right error), so its rows are the cotangents Adj_X[a, :].
        adj_rows = G.adjoint(state["value"]).movedim(-2, 0)  # (D, *B, M, D)
        Xw = gather_windows(X, start, k, 2)  # (*B, M, k, n, n) window knots
        blocks = []
        for r in range(derivatives + 1):
            cot = [None, None, None, None]
            cot[r] = adj_rows if r == 0 else probes
            g_d, g_eta, _ = recursive_backward(G, state["A"], state["d"], state["lam"], state, *cot, need_weights=False)
            g_first = None
            if g_eta is not None:  # only the value depends on X_i explicitly
                g_X0 = G.inverse_adjoint_transpose_apply(state["X0"], g_eta)
                g_first = torch.cat((g_X0.unsqueeze(-2), torch.zeros_like(g_d[..., :1, :]).expand_as(g_d)), dim=-2)
            J = self._difference_cotangents_to_knots(Xw[..., 1:, :, :], state["d"], g_d, g_first)
            blocks.append(J.movedim(0, -2))  # (D_out, *B, M, k, D) -> (*B, M, k, D_out, D)
        return blocks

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
