r"""Cumulative B-splines on matrix Lie groups (SO(3), SE(3), SE(2), SO(2)): value and time derivatives.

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
any matrix group, here SO(3), SE(3), SE(2) and SO(2)). Perturbations of the output value are taken on the right,
X ← X Exp(ε), which the recursion propagates naturally; knots are perturbed on the left,
X_n ← Exp(δ_n) X_n. Three identities carry everything (A = Exp(λ d), v̄ = Adj_{A⁻¹} v):

    ∂(Adj_{A⁻¹} v)/∂d = λ ad_{v̄} J_r(λ d),    ∂(Adj_{A⁻¹} v)/∂λ = [v̄, d],    ∂[a, d]/∂a = -ad_d,

the first from Exp(λ(d + ε)) = A Exp(λ J_r(λd) ε) and Adj_{Exp(η)} v ≈ v + [η, v] (for SO(3) it
is Sommer et al. eq. 51 with J_l(λd) = A J_r(λd)); and for the value,
X(d_j + ε) = X Exp(Adj_{P_j} λ_j J_r(λ_j d_j) ε) with P_j = (A_{j+1} ⋯ A_{k-1})⁻¹ (eq. 62–64).
Walking j = k-1 … 1 with running cotangents ḡ_X (value, right tangent), ḡ_ω, ḡ_ω̇, ḡ_ω̈, each step
pulls the cotangents back through Adj_{A_j⁻¹}ᵀ (which also turns ḡ_X into Adj_{P_{j-1}}ᵀ ḡ_X) and
collects, with y_j = ḡ_X + ad_{ω̄_j}ᵀ ḡ_ω + ad_{ā_j}ᵀ ḡ_ā + ad_{b̄_j}ᵀ ḡ_ω̈,

    ∂L/∂d_j  = λ_j J_r(λ_j d_j)ᵀ y_j + (direct terms: λ̇ ḡ_ω + λ̈ ḡ_ω̇ + λ⃛ ḡ_ω̈ + bracket terms),
    ∂L/∂λ_j  = d_j · y_j,   ∂L/∂λ̇_j, ∂L/∂λ̈_j, ∂L/∂λ⃛_j from the explicit terms,

with a single J_r application per step, so value, velocity, acceleration and jerk together cost
O(k) per query. ∂L/∂u = Σ_j Σ_r ∂L/∂λ_j^(r) · λ_j^(r+1). The knot X_i enters explicitly with
∂L/∂δ_i = Adj_{X_i⁻¹}ᵀ (Adj_{P_0}ᵀ ḡ_X), and the differences through (Sommer et al. eq. 47, any group)

    ∂d_m/∂δ_{m+1} = J_r⁻¹(d_m) Adj_{X_{m+1}⁻¹} =: K_m,    ∂d_m/∂δ_m = -K_m,

applied once per knot difference after the per-query cotangents are summed (O(N)). The matrix
gradient returned for a knot is the tangential one with that left cotangent.

Storage: the per-query work (the recursions above and their reverse) runs in the component-major
layout of :mod:`torchspline.lie.component_major` — tangent vectors (D, *b), group elements
(n, n, *b) (SE(3): its top rows (3, 4, *b)) — on chunks of at most ``CHUNK_ELEMENTS`` queries ×
trajectories, so a chunk's intermediates stay in cache and nothing per call is larger than
O(M·k). Per-knot quantities (the knots in that layout and, per segment, X_i with d_i … d_{i+k-2})
are computed once per call, or reused from the previous call while the knots are unchanged. The
backward recomputes each chunk's forward intermediates instead of storing them (checkpointing), so
the memory an evaluation keeps for backward is O(M + N). The product rule keeps the public
component-last functions of ``torchspline.so3`` / ``se3`` and stays an independent oracle.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields
from math import factorial, prod
from typing import Any

import torch
from torch import Tensor

from .. import _validation as V
from .. import basis
from .._tracing import apply_function
from . import _compiled, _native
from ._native import highest_present
from .base import KnotTensorSpline, gather_windows, sum_to_batch
from .kernels import native_active
from .kind import SplineKind, apply

Op = Callable[..., Tensor]

#: Queries × trajectories per chunk of the per-query kernels: small enough that a chunk's
#: intermediates stay in the L2 cache, large enough to amortize the per-op overhead and to use
#: torch's intra-op threads (benchmarks/speed.py measures the choice).
CHUNK_ELEMENTS = 1 << 15
MIN_CHUNK_QUERIES = 16


@dataclass(frozen=True)
class KernelOps:
    """Per-query group operations in one storage layout, as used by the recursions.

    The splines use a module of :mod:`torchspline.lie.component_major` (:meth:`from_module`);
    the tests also run the recursions on the component-last functions of ``torchspline.so3``.
    """

    element_shape: tuple[int, ...]  # leading (component) dims of a group element
    exp: Op  # tangent (D, *b) -> element
    compose: Op  # (X, Y) -> X Y
    inverse_adjoint_apply: Op  # (X, v) -> Adj_{X⁻¹} v
    inverse_adjoint_transpose_apply: Op  # (X, g) -> Adj_{X⁻¹}ᵀ g
    bracket: Op  # (a, b) -> [a^, b^]^∨ = ad_a b
    ad_transpose_apply: Op  # (a, g) -> ad_aᵀ g
    right_jacobian_transpose_apply: Op  # (φ, y) -> J_r(φ)ᵀ y
    right_tangent_gradient: Op  # (X, G) -> cotangent of X Exp(ε) from a matrix gradient
    dot: Op  # (a, b) -> a · b over the components
    from_matrices: Op  # standard (..., n, n) -> element
    to_matrices: Op  # element -> standard (*b, n, n)

    @classmethod
    def from_module(cls, module) -> KernelOps:
        ops = {f.name: getattr(module, f.name) for f in fields(cls) if f.name != "element_shape"}
        return cls(element_shape=module.ELEMENT_SHAPE, **ops)

    @property
    def component_dims(self) -> int:
        return len(self.element_shape)


@dataclass(frozen=True)
class MatrixLieGroup:
    """What a cumulative spline needs from a matrix Lie group: the per-knot operations in the
    standard component-last layout (``torchspline.so3`` / ``se3``) and the per-query ``kernel``."""

    name: str
    matrix_size: int
    tangent_dim: int
    exp: Op
    log: Op
    inverse: Op
    hat: Op
    vee: Op
    adjoint: Op  # X -> Adj_X (D, D)
    inverse_adjoint_transpose_apply: Op  # (X, g) -> Adj_{X⁻¹}ᵀ g
    right_jacobian_inv_transpose_apply: Op  # (φ, y) -> J_r⁻¹(φ)ᵀ y
    left_jacobian_inv: Op  # φ -> J_l⁻¹(φ) (D, D)
    tangential_matrix_gradient: Op  # (X, g) -> tangential G with left cotangent g
    project: Op  # nearest group element (removes rounding drift)
    check: Callable[[Tensor, str], None]  # raises if not on the manifold
    kernel: KernelOps

    @classmethod
    def from_modules(cls, module, kernel_module, name: str, matrix_size: int, tangent_dim: int, check) -> MatrixLieGroup:
        """The group whose operations are the same-named functions of a functional module
        (``torchspline.lie.so3`` or ``se3``; ``project`` is its ``normalize``) and whose kernel
        is ``kernel_module`` (``torchspline.lie.component_major.so3`` or ``se3``)."""
        fixed = {"name", "matrix_size", "tangent_dim", "project", "check", "kernel"}
        ops = {f.name: getattr(module, f.name) for f in fields(cls) if f.name not in fixed}
        return cls(
            name=name,
            matrix_size=matrix_size,
            tangent_dim=tangent_dim,
            project=module.normalize,
            check=check,
            kernel=KernelOps.from_module(kernel_module),
            **ops,
        )


@functools.cache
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


def _add(a: Tensor | None, b: Tensor) -> Tensor:
    return b if a is None else a + b


def _fma(acc: Tensor | None, scale: Tensor, v: Tensor, value: float = 1.0) -> Tensor:
    """acc + value · scale · v (one fused op), or value · scale · v when acc is None."""
    if acc is None:
        return v * scale if value == 1.0 else v * (scale * value)
    return torch.addcmul(acc, scale, v, value=value)


def recursive_forward(
    ops: KernelOps, X0, A: Sequence[Tensor], d: Sequence[Tensor], lam: Sequence[Sequence[Tensor]], R: int, keep: bool
):
    """Theorems 5.2/5.3 and the jerk recursion, in the layout of ``ops``.

    X0: the first knot of each query's window; A[j], d[j] (j < k-1): the factors A_j and the
    differences d_j; lam[r][j] = d^r λ_{j+1}/du^r, broadcasting against a tangent vector. Returns
    [value, ω, ω̇, ω̈][:R+1] (u-derivatives) and, if ``keep``, the per-step intermediates the
    reverse recursion needs.
    """
    value = X0
    for Aj in A:
        value = ops.compose(value, Aj)
    state: Any = {"value": value, "omega": [], "omega_dot": [], "abar": [], "bbar": []} if keep else None
    if R == 0:
        return [value], state
    omega = omega_dot = omega_ddot = None
    for j, (Aj, dj) in enumerate(zip(A, d)):
        l1 = lam[1][j]
        # j = 0: ω^(1) = ω̇^(1) = ω̈^(1) = 0, so the adjoint and bracket terms vanish.
        omega = _fma(ops.inverse_adjoint_apply(Aj, omega) if j else None, l1, dj)
        if R >= 2:
            l2 = lam[2][j]
            abar = ops.inverse_adjoint_apply(Aj, omega_dot) if j else None
            new_omega_dot = _fma(_fma(abar, l1, ops.bracket(omega, dj)) if j else None, l2, dj)
            if R >= 3:
                l3 = lam[3][j]
                bbar = ops.inverse_adjoint_apply(Aj, omega_ddot) if j else None
                if j:
                    assert abar is not None  # computed above for every j > 0
                    jerk = _fma(_fma(bbar, l2, ops.bracket(omega, dj)), l1, ops.bracket(new_omega_dot + abar, dj))
                    omega_ddot = _fma(jerk, l3, dj)
                else:
                    omega_ddot = dj * l3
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
    ops: KernelOps,
    A: Sequence[Tensor],
    d: Sequence[Tensor],
    lam: Sequence[Sequence[Tensor]],
    state: dict,
    g_value,
    g_vel,
    g_acc,
    g_jerk,
    need_weights: bool = True,
):
    """Vector–Jacobian product of :func:`recursive_forward` (see the module docstring).

    g_value: cotangent of the right perturbation of the value (a tangent vector) or None; g_vel,
    g_acc, g_jerk: cotangents of the u-derivatives or None. Extra probe dimensions in the
    cotangents broadcast (used for Jacobian blocks). Returns (∂L/∂d_j as a list over j, ∂L/∂η for
    X_i Exp(η), ∂L/∂λ^(r)_j as lists [r][j] with None for zero). With ``need_weights=False`` (no
    gradient w.r.t. t wanted) the ∂L/∂λ terms are not computed.
    """
    steps = len(A)
    top = highest_present((g_value, g_vel, g_acc, g_jerk))
    gV, gw, gwd, gwdd = g_value, g_vel, g_acc, g_jerk
    g_d: list[Tensor | None] = [None] * steps
    g_lam: list[list[Tensor | None]] = [[None] * steps for _ in range(top + 1)]
    for j in reversed(range(steps)):
        Aj, dj = A[j], d[j]
        lj = [lam[r][j] for r in range(top + 1)]
        gd = y = None
        glam: list[Tensor | None] = [None] * (top + 1)
        if top >= 1:
            w1 = state["omega"][j]  # ω^(j+1)
        g_abar = None
        if gwdd is not None:  # ω̈ = b̄ + λ̈[ω, d] + λ̇[ω̇ + ā, d] + λ⃛ d
            wd1, abar, bbar = state["omega_dot"][j], state["abar"][j], state["bbar"][j]
            pulled = ops.ad_transpose_apply(dj, gwdd)  # VJP of [·, d_j] is -ad_{d_j}ᵀ
            gw = _fma(gw, lj[2], pulled, -1.0)
            gwd = _fma(gwd, lj[1], pulled, -1.0)
            g_abar = pulled * (-lj[1]) if j else None
            mixed = wd1 if abar is None else wd1 + abar
            gd = _fma(_fma(gwdd * lj[3], lj[2], ops.ad_transpose_apply(w1, gwdd)), lj[1], ops.ad_transpose_apply(mixed, gwdd))
            if need_weights:
                glam[3] = ops.dot(gwdd, dj)
                glam[2] = ops.dot(gwdd, ops.bracket(w1, dj))
                glam[1] = ops.dot(gwdd, ops.bracket(mixed, dj))
            if j:
                y = ops.ad_transpose_apply(bbar, gwdd)
                gwdd = ops.inverse_adjoint_transpose_apply(Aj, gwdd)
        if gwd is not None:  # ω̇ = λ̇[ω, d] + ā + λ̈ d
            pulled = ops.ad_transpose_apply(dj, gwd)
            gw = _fma(gw, lj[1], pulled, -1.0)
            gd = _fma(_fma(gd, lj[2], gwd), lj[1], ops.ad_transpose_apply(w1, gwd))
            if need_weights:
                glam[2] = _add(glam[2], ops.dot(gwd, dj))
                glam[1] = _add(glam[1], ops.dot(gwd, ops.bracket(w1, dj)))
            if j:
                g_abar = _add(g_abar, gwd)
                y = _add(y, ops.ad_transpose_apply(state["abar"][j], g_abar))
                gwd = ops.inverse_adjoint_transpose_apply(Aj, g_abar)
        if gw is not None:  # ω = ω̄ + λ̇ d
            gd = _fma(gd, lj[1], gw)
            if need_weights:
                glam[1] = _add(glam[1], ops.dot(gw, dj))
            if j:
                wbar = _fma(w1, lj[1], dj, -1.0)
                y = _add(y, ops.ad_transpose_apply(wbar, gw))
                gw = ops.inverse_adjoint_transpose_apply(Aj, gw)
        if gV is not None:
            y = _add(y, gV)
            gV = ops.inverse_adjoint_transpose_apply(Aj, gV)
        if y is not None:  # everything that reaches d_j and λ_j through A_j = Exp(λ_j d_j)
            gd = _fma(gd, lj[0], ops.right_jacobian_transpose_apply(dj * lj[0], y))
            if need_weights:
                glam[0] = ops.dot(y, dj)
        g_d[j] = gd
        for r in range(top + 1):
            g_lam[r][j] = glam[r]
    return g_d, gV, g_lam


def weights_gradient_to_u(g_lam: list, lam: list) -> Tensor | None:
    """∂L/∂u = Σ_r Σ_j ∂L/∂λ_j^(r) · λ_j^(r+1); lam must hold derivatives up to len(g_lam)."""
    total = None
    for r, column in enumerate(g_lam):
        for j, g in enumerate(column):
            if g is not None:
                total = _fma(total, g, lam[r + 1][j])
    return total


def _scatter_add(acc: Tensor, index: Tensor, values: Tensor) -> Tensor:
    """acc[..., index[..., q]] += values[..., q] along the last dim (in place unless grad mode is on).

    acc (C, *B', L); index (m,) shared or (*Bs, m); values broadcastable to (C, *B', m).
    """
    values = values.expand(*acc.shape[:-1], index.shape[-1])
    inplace = not torch.is_grad_enabled()
    if index.ndim == 1:
        return acc.index_add_(-1, index, values) if inplace else acc.index_add(-1, index, values)
    index = index.expand(values.shape)
    return acc.scatter_add_(-1, index, values) if inplace else acc.scatter_add(-1, index, values)


def _query_dim(r: int) -> int:
    """The query dimension M of output r in the standard layout: value (*B, M, n, n), derivatives (*B, M, D)."""
    return -3 if r == 0 else -2


def _with_size(shape: torch.Size, dim: int, size: int) -> list[int]:
    out = list(shape)
    out[dim] = size
    return out


def _take(table: Tensor, index: Tensor) -> Tensor:
    """table[..., index] along the last dim: (C, *B, L), (m,) or (*Bs, m) -> (C, *B', m).

    torch.gather with an expanded index: ~5× faster on CPU than index_select along the last dim.
    """
    batch = table.shape[1:-1] if index.ndim == 1 else torch.broadcast_shapes(table.shape[1:-1], index.shape[:-1])
    extra = len(batch) - (table.ndim - 2)
    if extra > 0:  # times with more batch dims than the knots: align the table's batch on the right
        table = table.reshape(table.shape[0], *((1,) * extra), *table.shape[1:])
    shape = (table.shape[0], *batch, index.shape[-1])
    return torch.gather(table.expand(*shape[:-1], table.shape[-1]), -1, index.expand(shape))


def window_inputs(table: Tensor, start: Tensor, u: Tensor, coefficients: Tensor) -> tuple[Tensor, Tensor]:
    """The windows of queries at segments ``start`` (rows of the segment table, (C + D(k-1), *B', m))
    and the cumulative weights λ_1 … λ_{k-1} with their u-derivatives 0..R at u (*Bt, m), aligned
    with the window's batch dims: (R+1, k-1, *Bt', m). ``coefficients``: the (R+1, k, k)
    cumulative blending stack (:func:`torchspline.basis.coefficient_stack`)."""
    window = _take(table, start)
    u = u.view((1,) * (window.ndim - 1 - u.ndim) + u.shape)
    return window, basis.weights_leading(u, coefficients)[:, 1:]


def window_forward(K: KernelOps, k: int, D: int, window: Tensor, lam: Tensor, R: int, keep: bool):
    """Component-major outputs [value, ω, …][:R+1] of queries with windows ``window`` (C + D(k-1),
    *B', m) (rows of the segment table) and weights ``lam`` (:func:`window_inputs`) and, if
    ``keep``, the intermediates of the reverse recursion (then lam holds one more derivative, for
    ∂/∂u). A pure function of tensors: the unit that :mod:`._compiled` may compile."""
    C = window.shape[0] - D * (k - 1)
    X0 = window[:C].unflatten(0, K.element_shape)
    d_steps = window[C:].unflatten(0, (k - 1, D)).movedim(1, 0)  # (D, k-1, *B', m)
    A = K.exp(lam[0] * d_steps).unbind(K.component_dims)
    d = d_steps.unbind(1)
    lam_rows = [row.unbind(0) for row in lam.unbind(0)]
    outputs, state = recursive_forward(K, X0, A, d, lam_rows, R, keep)
    if keep:
        state.update(X0=X0, A=A, d=d, d_steps=d_steps, lam=lam_rows)
    return outputs, state


def window_backward(
    K: KernelOps, k: int, D: int, window: Tensor, lam: Tensor, R: int, G_value, g_vel, g_acc, g_jerk, need_u: bool
):
    """Recompute :func:`window_forward`'s intermediates and pull the cotangents back.

    G_value: matrix cotangent of the value (element layout) or None; g_vel, g_acc, g_jerk:
    (D, *B', m) or None. Returns (∂L/∂d_j as a list over j, ∂L/∂δ of the first window knot as a
    left cotangent or None, ∂L/∂u or None).
    """
    _, st = window_forward(K, k, D, window, lam, R, True)
    g_value = None if G_value is None else K.right_tangent_gradient(st["value"], G_value)
    g_d, g_eta, g_lam = recursive_backward(K, st["A"], st["d"], st["lam"], st, g_value, g_vel, g_acc, g_jerk, need_weights=need_u)
    grad_u = weights_gradient_to_u(g_lam, st["lam"]) if need_u else None
    g_first = None if g_eta is None else K.inverse_adjoint_transpose_apply(st["X0"], g_eta)
    return g_d, g_first, grad_u


def chunk_forward(K: KernelOps, k: int, D: int, table: Tensor, start: Tensor, u: Tensor, coefficients: Tensor, R: int):
    """The outputs of one chunk of queries, from the segment table, segment indices and u: the
    unit that :mod:`._compiled` may compile (with the gather and the weights inside it)."""
    window, lam = window_inputs(table, start, u, coefficients)
    return window_forward(K, k, D, window, lam, R, False)[0]


def chunk_backward(
    K: KernelOps,
    k: int,
    D: int,
    table: Tensor,
    start: Tensor,
    u: Tensor,
    coefficients: Tensor,
    R: int,
    G_value,
    g_vel,
    g_acc,
    g_jerk,
    need_u: bool,
):
    """:func:`window_backward` of one chunk (coefficients with R + 2 rows, for ∂/∂u)."""
    window, lam = window_inputs(table, start, u, coefficients)
    return window_backward(K, k, D, window, lam, R, G_value, g_vel, g_acc, g_jerk, need_u)


class LieGroupKernel:
    """The per-query kernel of a cumulative spline on a matrix Lie group at one order
    (see the module docstring for the recursions and their reverse).

    Args:
        group: the :class:`MatrixLieGroup`. order: k. compiled: run each chunk through
            ``torch.compile`` when autograd is not recording (the ``"compiled"`` backend).
    """

    def __init__(self, group: MatrixLieGroup, order: int, compiled: bool = False) -> None:
        self.group, self.order, self.compiled = group, order, compiled

    # ---- per-knot tables -----------------------------------------------------------------------
    def prepare(self, knots):
        """What the kernel needs from the knots X (*B, N, n, n), once per call.

        ``X``: the knots; ``d_all`` (*B, N-1, D): the differences (standard layout, for the O(N)
        pullback); ``segments`` (C + D(k-1), *B, N-k+1): per segment i, the component-major X_i
        (C entries) followed by d_i … d_{i+k-2}, so one gather per chunk fetches a query's window.
        """
        (X,) = knots
        k, K = self.order, self.group.kernel
        d_all = knot_differences(self.group, X)
        d = d_all.movedim(-1, 0)  # (D, *B, N-1)
        count = X.shape[-3] - k + 1
        X_first = K.from_matrices(X[..., :count, :, :]).flatten(0, K.component_dims - 1)
        segments = torch.cat([X_first] + [d[..., j : j + count] for j in range(k - 1)], dim=0)
        return {"X": X, "d_all": d_all, "segments": segments}

    def differences(self, X: Tensor) -> Tensor:
        """d = Log(X_{n-1}⁻¹ X_n) (*B, N-1, D), as :func:`knot_differences`."""
        return knot_differences(self.group, X)

    # ---- chunking ------------------------------------------------------------------------------
    @staticmethod
    def _query_batch(X: Tensor, start: Tensor) -> tuple[int, ...]:
        """*B', the batch shape of the outputs for segment indices ``start``."""
        batch = tuple(X.shape[:-3])
        if start.ndim == 1:  # shared times (torch.broadcast_shapes costs ~10 µs a call)
            return batch
        return torch.broadcast_shapes(batch, start.shape[:-1])

    def _chunks(self, X: Tensor, start: Tensor) -> list[slice]:
        """Slices of the query dimension with at most ~CHUNK_ELEMENTS queries × trajectories each."""
        M = start.shape[-1]
        # At least MIN_CHUNK_QUERIES per chunk: with 10⁴ trajectories a cache-sized chunk would hold
        # 3 queries, and the per-chunk overhead (Python, dispatch, compiled-graph guards) dominates.
        size = max(MIN_CHUNK_QUERIES, CHUNK_ELEMENTS // max(1, prod(self._query_batch(X, start))))
        return [slice(i, min(i + size, M)) for i in range(0, M, size)] or [slice(0, 0)]

    def _map_chunks(self, run: Callable[[slice], Any], chunks: list[slice]):
        """run(chunk) for each chunk, in order. Several chunks without autograd recording run on a
        pool of torch.get_num_threads() Python threads with torch's intra-op parallelism off: each op
        then runs on one thread with no barrier, so a thread descheduled by another process on the
        machine delays its own chunk only (many small parallel regions, each waiting for every thread,
        are what made the eager kernels collapse under load). The ops release the GIL while they
        compute, so the threads overlap."""
        if torch.compiler.is_compiling():  # traced by torch.compile: one graph, no Python threads
            yield from map(run, chunks)
            return
        threads = torch.get_num_threads()
        if len(chunks) == 1 or threads == 1 or torch.is_grad_enabled() or _compiled.active(self.compiled):
            yield from map(run, chunks)
            return
        with _single_threaded_ops(), ThreadPoolExecutor(min(threads, len(chunks))) as pool:
            yield from pool.map(run, chunks)

    def _coefficients(self, R: int, u: Tensor) -> Tensor:
        return basis.coefficient_stack(self.order, R, cumulative=True, dtype=u.dtype, device=u.device)

    def chunk_forward(self, tables: dict, start: Tensor, u: Tensor, R: int, keep: bool):
        """:func:`window_forward` for one chunk of queries (eager)."""
        window, lam = window_inputs(tables["segments"], start, u, self._coefficients(R + keep, u))
        return window_forward(self.group.kernel, self.order, self.group.tangent_dim, window, lam, R, keep)

    def _chunk_inputs(self, s: slice, size: int, *tensors: Tensor | None) -> list[Tensor | None]:
        """tensors[..., s] along the last (query) dim; for compiled kernels the ragged last chunk
        is zero-padded to the chunk size, so that every chunk has the shape of the first graph."""
        pad = size - (s.stop - s.start) if _compiled.active(self.compiled) else 0
        out = []
        for x in tensors:
            if x is not None:
                x = x[..., s]
                if pad > 0:
                    x = torch.cat((x, x.new_zeros(*x.shape[:-1], pad)), dim=-1)
            out.append(x)
        return out

    def _standard_outputs(self, chunk_outputs: list[Tensor]) -> list[Tensor]:
        """One chunk's component-major outputs as views in the standard layout."""
        K = self.group.kernel
        return [K.to_matrices(x) if r == 0 else x.movedim(0, -1) for r, x in enumerate(chunk_outputs)]

    # ---- the kernel interface ------------------------------------------------------------------
    def forward(self, tables, start, u, derivatives, keep_state):
        X = tables["X"]
        K, k, D = self.group.kernel, self.order, self.group.tangent_dim
        coefficients = self._coefficients(derivatives, u)
        chunks = self._chunks(X, start)
        size = chunks[0].stop - chunks[0].start
        # The backward recomputes each chunk's intermediates from the tables (see the module docstring).
        state = {} if keep_state else None
        pieces, outputs = [], None

        def run(s: slice) -> list[Tensor]:
            start_c, u_c = self._chunk_inputs(s, size, start, u)
            chunk = _compiled.run(
                chunk_forward, self.compiled, K, k, D, tables["segments"], start_c, u_c, coefficients, derivatives
            )
            return [x[..., : s.stop - s.start] for x in chunk]  # drop the padding, if any

        for s, chunk in zip(chunks, self._map_chunks(run, chunks)):
            chunk = self._standard_outputs(chunk)
            if len(chunks) == 1:
                return [x.contiguous() for x in chunk], state
            if torch.is_grad_enabled():  # recorded by autograd: concatenate at the end
                pieces.append(chunk)
                continue
            if outputs is None:  # write each chunk into its slice while it is still in cache
                outputs = [x.new_empty(_with_size(x.shape, _query_dim(r), start.shape[-1])) for r, x in enumerate(chunk)]
            for r, (out, x) in enumerate(zip(outputs, chunk)):
                out.narrow(_query_dim(r), s.start, s.stop - s.start).copy_(x)
        if outputs is None:
            outputs = [torch.cat(parts, dim=_query_dim(r)) for r, parts in enumerate(zip(*pieces))]
        return outputs, state

    def backward(self, tables, start, u, state, grads, need_u, need_knots):
        X = tables["X"]
        G, K, k, D = self.group, self.group.kernel, self.order, self.group.tangent_dim
        top = highest_present(grads)
        if top < 0:
            return [None], None
        grads = list(grads) + [None] * (4 - len(grads))
        # Component-major cotangents: (C, *B', M) for the value, (D, *B', M) for the derivatives.
        G_value = None if grads[0] is None else K.from_matrices(grads[0])
        cot = [None if g is None else g.movedim(-1, 0) for g in grads[1:]]
        N = X.shape[-3]
        batch = self._query_batch(X, start)
        g_diff = X.new_zeros(D, *batch, N - 1) if need_knots[0] else None
        g_first = X.new_zeros(D, *batch, N) if need_knots[0] and grads[0] is not None else None
        grad_u = []
        coefficients = self._coefficients(top + 1, u)
        chunks = self._chunks(X, start)
        size = chunks[0].stop - chunks[0].start

        def run(s: slice):
            start_c, u_c, G_c, *cot_c = self._chunk_inputs(s, size, start, u, G_value, *cot)
            cot_c = [None if g is None else g.contiguous() for g in cot_c]
            result = _compiled.run(
                chunk_backward, self.compiled, K, k, D, tables["segments"], start_c, u_c, coefficients, top, G_c, *cot_c, need_u
            )
            return start_c, result

        for s, (start_c, (g_d, g_X0, g_u)) in zip(chunks, self._map_chunks(run, chunks)):
            if need_u:
                grad_u.append(g_u[..., : s.stop - s.start])
            if g_diff is not None:  # padded queries have zero cotangents: they add nothing
                for j, g in enumerate(g_d):
                    g_diff = _scatter_add(g_diff, start_c + j, g)
                if g_first is not None:
                    g_first = _scatter_add(g_first, start_c, g_X0)
        grad_u = (grad_u[0] if len(grad_u) == 1 else torch.cat(grad_u, dim=-1)) if need_u else None
        if g_diff is None:  # e.g. only a time offset is being estimated: skip the O(N) pullback
            return [None], grad_u
        # Summed over queries first: the pullback through d_m is linear (O(N), standard layout).
        knot_batch = tuple(X.shape[:-3])
        g_diff = sum_to_batch(g_diff.movedim(0, -1), knot_batch, 2)  # (*B, N-1, D)
        if g_first is not None:
            g_first = sum_to_batch(g_first.movedim(0, -1), knot_batch, 2)
        g_left = self._difference_cotangents_to_knots(X[..., 1:, :, :], tables["d_all"], g_diff, g_first)
        return [G.tangential_matrix_gradient(X, g_left)], grad_u

    def _difference_cotangents_to_knots(self, X_next, d, g_d, g_first):
        """Left cotangents of consecutive knots from cotangents of the differences between them.

        X_next, d, g_d: (…, L-1, ·) — the second knot of each difference, the difference, and its
        cotangent; g_first: extra cotangent (…, D) or (…, L, D) on the knots or None. Knot j gets
        +K_{j-1}ᵀ ḡ_{d_{j-1}} - K_jᵀ ḡ_{d_j} (Sommer et al. eq. 47–49), for the whole knot sequence
        (the backward, L = N) or for a query's window of k knots (Jacobian blocks, L = k).
        """
        z = self._difference_pullback(X_next, d, g_d)
        pad = torch.zeros_like(z[..., :1, :])
        g_knot = torch.cat((pad, z), dim=-2) - torch.cat((z, pad), dim=-2)
        return g_knot if g_first is None else g_knot + g_first

    def _difference_pullback(self, X_next: Tensor, d: Tensor, g: Tensor) -> Tensor:
        """K_mᵀ g = Adj_{X_{m+1}⁻¹}ᵀ J_r⁻¹(d_m)ᵀ g (Sommer et al. eq. 47, for any group)."""
        G = self.group
        return G.inverse_adjoint_transpose_apply(X_next, G.right_jacobian_inv_transpose_apply(d, g))

    def jacobians(self, tables, start, u, derivatives):
        X = tables["X"]
        G, K, D, k = self.group, self.group.kernel, self.group.tangent_dim, self.order
        _, st = self.chunk_forward(tables, start, u, derivatives, True)
        # A probe dimension P = D right after the components: vectors (D, P, *B', M).
        probe = {
            "A": [a.unsqueeze(K.component_dims) for a in st["A"]],
            "d": [x.unsqueeze(1) for x in st["d"]],
            **{key: [None if x is None else x.unsqueeze(1) for x in st[key]] for key in ("omega", "omega_dot", "abar", "bbar")},
        }
        value = st["value"]
        query_dims = value.ndim - K.component_dims  # (*B', M)
        # One probe per output component: row a of each block is the VJP with cotangent e_a.
        probes = torch.eye(D, dtype=X.dtype, device=X.device).view(D, D, *([1] * query_dims))
        # Value: left error Log(X' X⁻¹) = Adj_X (right error), so its rows are the cotangents Adj_X[a, :].
        adj_rows = G.adjoint(K.to_matrices(value)).movedim((-2, -1), (1, 0))  # [c, a] = Adj_X[a, c]
        Xw = gather_windows(X, start, k, 2)  # (*B', M, k, n, n) window knots
        d_window = st["d_steps"].movedim(0, -1).movedim(0, -2)  # (*B', M, k-1, D)
        X0 = st["X0"].unsqueeze(K.component_dims)
        blocks = []
        for r in range(derivatives + 1):
            cot = [None, None, None, None]
            cot[r] = adj_rows if r == 0 else probes
            g_d, g_eta, _ = recursive_backward(K, probe["A"], probe["d"], st["lam"], probe, *cot, need_weights=False)
            shape = torch.broadcast_shapes(*(g.shape for g in g_d))
            g_d = torch.stack([g.expand(shape) for g in g_d], dim=-1).movedim(0, -1)  # (P, *B', M, k-1, D)
            g_first = None
            if g_eta is not None:  # only the value depends on X_i explicitly
                g_X0 = K.inverse_adjoint_transpose_apply(X0, g_eta).movedim(0, -1)  # (P, *B', M, D)
                g_first = torch.cat((g_X0.unsqueeze(-2), torch.zeros_like(g_d)), dim=-2)
            J = self._difference_cotangents_to_knots(Xw[..., 1:, :, :], d_window, g_d, g_first)
            blocks.append(J.movedim(0, -2))  # (P, *B', M, k, D) -> (*B', M, k, D_out, D)
        return blocks

    def differentiable(self, knots, start, u, derivatives, method):
        if method == "recursive":  # the same kernel, recorded by autograd when grad mode is on
            eager = self if not self.compiled else LieGroupKernel(self.group, self.order)
            return eager.forward(eager.prepare(knots), start, u, derivatives, False)[0]
        (X,) = knots
        G, k = self.group, self.order
        d = gather_windows(knot_differences(G, X), start, k - 1, 1)  # (*B, M, k-1, D)
        X0 = gather_windows(X, start, 1, 2).squeeze(-3)  # (*B, M, n, n)
        lam = basis.weights(u, k, derivatives, cumulative=True)[..., 1:]  # (..., M, R+1, k-1)
        A = G.exp(lam[..., 0, :, None] * d)  # (*B, M, k-1, n, n)
        return self._product(X0, A, d, lam, derivatives)

    def _product(self, X0: Tensor, A: Tensor, d: Tensor, lam: Tensor, R: int) -> list[Tensor]:
        """The product rule (see the module docstring): O(k^{r+1}) matrix products."""
        G = self.group
        parts = self.order - 1
        D = G.hat(d)  # (*B, M, k-1, n, n)
        l1, l2, l3 = (lam[..., r, :, None, None] if r <= R else None for r in (1, 2, 3))
        # A_j^(r) for r = 0..R, each (*B, M, k-1, n, n).
        dA = [A]
        if R >= 1:
            assert l1 is not None  # l_r is None only for r > R
            dA.append(l1 * D @ A)
        if R >= 2:
            assert l1 is not None and l2 is not None
            D2 = D @ D
            dA.append((l2 * D + l1 * l1 * D2) @ A)
        if R >= 3:
            assert l1 is not None and l2 is not None and l3 is not None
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
            assert total is not None  # _compositions(r, parts) is never empty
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


@contextlib.contextmanager
def _single_threaded_ops():
    """torch's intra-op parallelism off (process-wide) while the chunk pool runs, restored after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _exp_of_tangents(group: MatrixLieGroup):
    """Exp(δ) as :class:`~._native.NativeRetract` calls its torch twin, (base None, δ) -> Exp(δ)."""
    return lambda base, delta: group.exp(delta)


def knot_differences(group: MatrixLieGroup, X: Tensor) -> Tensor:
    """d = Log(X_{n-1}⁻¹ X_n) for n = 1 … N-1: (*B, N-1, D). Depends on the knots only."""
    return group.log(group.inverse(X[..., :-1, :, :]) @ X[..., 1:, :, :])


class LieGroupKind(SplineKind):
    """A kind whose knots are elements of a matrix Lie group (SO(3), SE(3), SE(2), SO(2)).

    The group operations come from its :class:`MatrixLieGroup`; subclasses say where rotation and
    position sit (and, for 3-D rigid motion, the IMU kinematics).
    """

    group: MatrixLieGroup

    def __init__(self) -> None:
        n = self.group.matrix_size
        self.tangent_dim = self.group.tangent_dim
        self.value_shape = (n, n)

    def make_kernel(self, order, backend):
        if backend == "native":
            return _native.NativeLieKernel(LieGroupKernel(self.group, order))
        return LieGroupKernel(self.group, order, compiled=backend == "compiled")

    def from_tangents(self, tangents):
        return self.group.exp(tangents)

    def check_values(self, values, name):
        self.group.check(values, name)

    def project(self, values):
        return self.group.project(values)

    def retract(self, knots: Tensor, delta: Tensor) -> Tensor:
        return self.group.exp(delta) @ knots

    def retract_knots(self, knots, delta):
        if native_active() and _native.retract_applies(delta, knots):
            return apply_function(_native.NativeRetract, self.group.name, delta, knots, self.retract)
        return self.retract(knots, delta)

    def knots_from_tangents(self, tangents: Tensor) -> Tensor:
        """:meth:`from_tangents` (Exp) with one native call forward and one backward where the
        operators take the tangents."""
        if native_active() and _native.retract_applies(tangents, None):
            return apply_function(_native.NativeRetract, self.group.name, tangents, None, _exp_of_tangents(self.group))
        return self.from_tangents(tangents)

    def spline_from_tangents(self, tangents, order, dt, t0):
        return self.make_spline(self.knots_from_tangents(tangents), order=order, dt=dt, t0=t0, trainable=False)

    def check_knots(self, values, name):
        if not V.checks_apply(values):
            return
        errors = _native.knot_errors(self.group.name, values) if native_active() and values.numel() else None
        if errors is not None:
            nonfinite, ortho, smallest_det, last_row = errors
            tol = V.manifold_tolerance(values.dtype)
            if not nonfinite and ortho <= tol and smallest_det >= 0 and last_row <= tol:
                return  # else the torch checks below raise, with their messages
        super().check_knots(values, name)

    def extrapolate(self, previous: Tensor, last: Tensor, steps: Tensor) -> Tensor:
        # X_{N-1+j} = X_{N-1} Exp(j d), d = Log(X_{N-2}⁻¹ X_{N-1}): the last relative motion repeated
        # (right-multiplied, as the spline composes its d_j), Exp(j d) rather than a j-fold product so
        # rounding does not compound; projected like every stored knot.
        G = self.group
        d = G.log(G.inverse(previous) @ last)  # (*B, 1, D)
        return G.project(last @ G.exp(steps[:, None] * d))

    def error(self, value, reference):
        return self.group.log(value @ self.group.inverse(reference))

    def error_jacobian(self, error):
        return self.group.left_jacobian_inv(error)

    def left_velocity(self, value, velocity):
        return apply(self.group.adjoint(value), velocity)  # Ẋ X⁻¹ = (Adj_X ξ)^

    def finite_velocity(self, first, second, h):
        return self.group.log(self.group.inverse(first) @ second) / h[..., None]

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class RigidMotionKind(LieGroupKind):
    """SE(n): [[R, p], [0, 1]] with the body twist [v, ω] as velocity (ṗ = R v)."""

    def __init__(self, rotation_group) -> None:
        super().__init__()
        n = self.group.matrix_size - 1
        self.rotation_group = rotation_group
        self.position_dim = n
        self.position_slice = slice(0, n)
        self.rotation_slice = slice(n, self.tangent_dim)

    def rotation(self, value):
        n = self.position_dim
        return value[..., :n, :n]

    def position(self, value):
        n = self.position_dim
        return value[..., :n, n]

    def position_rate(self, value, velocity):
        return apply(self.rotation(value), velocity[..., self.position_slice])

    def position_jacobian(self, value, value_blocks):
        # A left step Exp(ε) moves p by ε_v + ε_ω^ p: ∂p/∂ε = [I, ∂(ω^ p)/∂ω].
        p = self.position(value)
        n = self.position_dim
        rot = self.rotation_group
        k = self.tangent_dim - n
        basis_w = torch.eye(k, dtype=p.dtype, device=p.device)  # ω^ p is linear in ω: one column per e_i
        columns = torch.stack([apply(rot.hat(basis_w[i]).expand(*p.shape[:-1], n, n), p) for i in range(k)], dim=-1)
        dp = torch.cat((torch.eye(n, dtype=p.dtype, device=p.device).expand(*p.shape[:-1], n, n), columns), dim=-1)
        return dp.unsqueeze(-3) @ value_blocks


class LieGroupSpline(KnotTensorSpline):
    """Cumulative B-spline of order k on a matrix Lie group; subclasses fix ``kind``.

    Knots: (*B, N, n, n). Derivatives are body-frame: velocity ω with Ẋ = X ω^ (per second),
    acceleration dω/dt, jerk d²ω/dt². Trainable parameters: ``delta`` (*B, N, D), knots =
    Exp(δ)·base_knots (see :class:`~.base.KnotTensorSpline`).
    """

    kind: LieGroupKind

    def __init__(
        self,
        knots: Tensor,
        order: int = 4,
        dt: float = 1.0,
        t0: float = 0.0,
        trainable: bool | None = None,
        grid=None,
    ) -> None:
        super().__init__(type(self).kind, knots, order, dt, t0, trainable, grid)

    @property
    def group(self) -> MatrixLieGroup:
        """The matrix Lie group of the knots."""
        return self.kind.group

    def knot_differences(self, knots: Tensor | None = None) -> Tensor:
        """d = Log(X_{n-1}⁻¹ X_n) for n = 1 … N-1: (*B, N-1, D). Depends on the knots only."""
        return knot_differences(self.group, self.knots if knots is None else knots)
