"""SE(2): planar rigid transforms as 3×3 homogeneous matrices [[R, p], [0, 0, 1]] (body → world).

Tangent vectors are ordered ξ = [v, ω] = [v_x, v_y, ω] (translation first, like SE(3)), shape
(..., 3). With J = [[0, -1], [1, 0]] (so ω^ = ω J in so(2)), Jv = [-v_y, v_x] and the planar
cross product a × b = a_x b_y - a_y b_x:

    ξ^      = [[ω J, v], [0, 0]]
    Exp(ξ)  = [[Exp(ω), V(ω) v], [0, 1]],   V(ω) = (sin ω/ω) I + ((1 - cos ω)/ω) J
    Adj_T   = [[R, -J p], [0, 1]] = [[R, [p_y, -p_x]ᵀ], [0, 1]]   (T Exp(ξ) = Exp(Adj_T ξ) T)
    ad_ξ    = [[ω J, -J v], [0, 0]]                               ([ξ₁^, ξ₂^]^∨ = ad_{ξ₁} ξ₂)
    J_l(ξ)  = [[V(ω), c₁ (-J v) + c₂ ω v], [0, 1]],               J_r(ξ) = J_l(-ξ)
    J_l⁻¹(ξ) = [[α I - (ω/2) J, ½ J v + c ω v], [0, 1]],          J_r⁻¹(ξ) = J_l⁻¹(-ξ)

with c₁ = (1 - cos ω)/ω², c₂ = (ω - sin ω)/ω³, c = 1/ω² - cot(ω/2)/(2ω) and
α = (ω/2) cot(ω/2) = 1 - c ω² (so V(ω)⁻¹ = α I - (ω/2) J). These are the series
J_l = Σ (ad ξ)ⁿ/(n+1)! and J_l⁻¹ = Σ Bₙ (ad ξ)ⁿ/n! summed in closed form (ad ξ has the single
nonzero eigenvalue pair ±iω; cf. Sola, Deray and Atchuthan, *A micro Lie theory for state
estimation in robotics*, arXiv:1812.01537, 2018, Appendix C). Every coefficient is a guarded
function of ω² from :mod:`._series` (Taylor branch near 0 with the safe-value trick), so all
functions are batched over leading dimensions and differentiable with finite gradients at ω = 0
and |ω| = π.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _validation as _V
from . import _series, so2


def _stack(*components: Tensor) -> Tensor:
    """Stack (...)-shaped components along a new last dim, broadcasting them first."""
    return torch.stack(torch.broadcast_tensors(*components), dim=-1)


def _assemble(R: Tensor, p: Tensor) -> Tensor:
    """[[R, p], [0, 0, 1]] from (..., 2, 2) and (..., 2)."""
    top = torch.cat((R, p.unsqueeze(-1)), dim=-1)
    bottom = torch.zeros(*top.shape[:-2], 1, 3, dtype=R.dtype, device=R.device)
    bottom[..., 0, 2] = 1
    return torch.cat((top, bottom), dim=-2)


def _rows(entries: tuple[Tensor, ...], n_cols: int) -> Tensor:
    """A (..., r, n_cols) matrix from its r·n_cols (...)-shaped entries in row-major order."""
    return _stack(*entries).unflatten(-1, (len(entries) // n_cols, n_cols))


def from_rotation_translation(R: Tensor, p: Tensor) -> Tensor:
    """Homogeneous matrices (..., 3, 3) from rotations (..., 2, 2) and translations (..., 2)."""
    batch = _V.check_lie_pair(R, "se2.from_rotation_translation R", (2, 2), p, "se2.from_rotation_translation p", (2,))
    return _assemble(R.expand(*batch, 2, 2), p.expand(*batch, 2))


def rotation(T: Tensor) -> Tensor:
    """R block (..., 2, 2) of (..., 3, 3)."""
    _V.check_lie_tensor(T, "se2.rotation input", (3, 3))
    return T[..., :2, :2]


def translation(T: Tensor) -> Tensor:
    """p column (..., 2) of (..., 3, 3)."""
    _V.check_lie_tensor(T, "se2.translation input", (3, 3))
    return T[..., :2, 2]


def hat(xi: Tensor) -> Tensor:
    """ξ^: (..., 3) [v_x, v_y, ω] -> (..., 3, 3) = [[0, -ω, v_x], [ω, 0, v_y], [0, 0, 0]]."""
    _V.check_lie_tensor(xi, "se2.hat input", (3,))
    return _hat(xi)


def _hat(xi: Tensor) -> Tensor:
    vx, vy, w = xi.unbind(-1)
    zero = torch.zeros_like(w)
    return _rows((zero, -w, vx, w, zero, vy, zero, zero, zero), 3)


def vee(X: Tensor) -> Tensor:
    """X^∨: (..., 3, 3) -> (..., 3) [v_x, v_y, ω], the inverse of :func:`hat`."""
    _V.check_lie_tensor(X, "se2.vee input", (3, 3))
    return _vee(X)


def _vee(X: Tensor) -> Tensor:
    return torch.stack((X[..., 0, 2], X[..., 1, 2], X[..., 1, 0]), dim=-1)


def exp(xi: Tensor) -> Tensor:
    """Exp(ξ): (..., 3) [v, ω] -> (..., 3, 3) = [[Exp(ω), V(ω) v], [0, 1]]."""
    _V.check_lie_tensor(xi, "se2.exp input", (3,))
    return _exp(xi)


def _exp(xi: Tensor) -> Tensor:
    vx, vy, w = xi.unbind(-1)
    sinc, one_minus_cos, _ = _series.rotation_coefficients(w * w)
    a, b = sinc, w * one_minus_cos  # V(ω) = a I + b J
    c, s = torch.cos(w), torch.sin(w)
    zero = torch.zeros_like(w)
    one = torch.ones_like(w)
    return _rows((c, -s, a * vx - b * vy, s, c, b * vx + a * vy, zero, zero, one), 3)


def log(T: Tensor) -> Tensor:
    """Log(T): (..., 3, 3) -> (..., 3) [v, ω] with ω = Log(R) ∈ (-π, π] and v = V(ω)⁻¹ p.

    V(ω)⁻¹ = α I - (ω/2) J with α = (ω/2) cot(ω/2) = 1 - c ω² (regular for |ω| < 2π, α = 0 at
    |ω| = π). The angle comes from :func:`torchspline.lie.so2.log` (atan2 of both columns).
    """
    _V.check_lie_tensor(T, "se2.log input", (3, 3))
    return _log(T)


def _alpha(w: Tensor, c: Tensor) -> Tensor:
    """α = (ω/2) cot(ω/2) = 1 - c ω², the diagonal of V(ω)⁻¹ and of the J_l⁻¹ rotation block."""
    return 1.0 - c * (w * w)


def _log(T: Tensor) -> Tensor:
    w = so2._log(T[..., :2, :2])[..., 0]
    px, py = T[..., 0, 2], T[..., 1, 2]
    c = _series.jr_inv_coefficient(w * w)
    alpha, half = _alpha(w, c), 0.5 * w
    return _stack(alpha * px + half * py, alpha * py - half * px, w)


def inverse(T: Tensor) -> Tensor:
    """T⁻¹ = [[Rᵀ, -Rᵀ p], [0, 1]]: (..., 3, 3) -> (..., 3, 3)."""
    _V.check_lie_tensor(T, "se2.inverse input", (3, 3))
    Rt = T[..., :2, :2].transpose(-1, -2)
    return _assemble(Rt, -(Rt @ T[..., :2, 2:]).squeeze(-1))


def adjoint(T: Tensor) -> Tensor:
    """Adj_T = [[R, [p_y, -p_x]ᵀ], [0, 1]]: (..., 3, 3) -> (..., 3, 3), so that T Exp(ξ) = Exp(Adj_T ξ) T.

    From T ξ^ T⁻¹ = [[ω J, R v - ω J p], [0, 0]] (R J Rᵀ = J in the plane).
    """
    _V.check_lie_tensor(T, "se2.adjoint input", (3, 3))
    r00, r01, r10, r11 = T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1]
    px, py = T[..., 0, 2], T[..., 1, 2]
    zero, one = torch.zeros_like(px), torch.ones_like(px)
    return _rows((r00, r01, py, r10, r11, -px, zero, zero, one), 3)


def inverse_adjoint_apply(T: Tensor, xi: Tensor) -> Tensor:
    """Adj_{T⁻¹} ξ = [Rᵀ(v + ω J p), ω]: (..., 3, 3), (..., 3) -> (..., 3), without forming 3×3."""
    _V.check_lie_pair(T, "se2.inverse_adjoint_apply T", (3, 3), xi, "se2.inverse_adjoint_apply xi", (3,))
    vx, vy, w = xi.unbind(-1)
    r00, r01, r10, r11 = T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1]
    px, py = T[..., 0, 2], T[..., 1, 2]
    ux, uy = vx - w * py, vy + w * px
    return _stack(r00 * ux + r10 * uy, r01 * ux + r11 * uy, w)


def ad(xi: Tensor) -> Tensor:
    """ad_ξ = [[ω J, -J v], [0, 0]] = [[0, -ω, v_y], [ω, 0, -v_x], [0, 0, 0]]: (..., 3) -> (..., 3, 3)."""
    _V.check_lie_tensor(xi, "se2.ad input", (3,))
    vx, vy, w = xi.unbind(-1)
    zero = torch.zeros_like(w)
    return _rows((zero, -w, vy, w, zero, -vx, zero, zero, zero), 3)


def bracket(a: Tensor, b: Tensor) -> Tensor:
    """[a^, b^]^∨ = ad_a b = [ω_a J v_b - ω_b J v_a, 0]: (..., 3), (..., 3) -> (..., 3)."""
    _V.check_lie_pair(a, "se2.bracket a", (3,), b, "se2.bracket b", (3,))
    ax, ay, aw = a.unbind(-1)
    bx, by, bw = b.unbind(-1)
    x = bw * ay - aw * by
    y = aw * bx - bw * ax
    return _stack(x, y, torch.zeros_like(x))


def _left_jacobian_entries(xi: Tensor) -> tuple[Tensor, ...]:
    """The six nonconstant entries of J_l(ξ)'s top rows: V = a I + b J and the column c₁(-Jv) + c₂ ω v."""
    vx, vy, w = xi.unbind(-1)
    sinc, one_minus_cos, theta_minus_sin = _series.rotation_coefficients(w * w)
    a, b, c2w = sinc, w * one_minus_cos, w * theta_minus_sin
    return a, -b, one_minus_cos * vy + c2w * vx, b, a, c2w * vy - one_minus_cos * vx


def _bottom_row(x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    zero = torch.zeros_like(x)
    return zero, zero, torch.ones_like(x)


def left_jacobian(xi: Tensor) -> Tensor:
    """J_l(ξ): (..., 3) -> (..., 3, 3); Exp(ξ + δ) ≈ Exp(J_l(ξ) δ) Exp(ξ).

    J_l(ξ) = [[V(ω), c₁ (-J v) + c₂ ω v], [0, 1]], c₁ = (1 - cos ω)/ω², c₂ = (ω - sin ω)/ω³.
    """
    _V.check_lie_tensor(xi, "se2.left_jacobian input", (3,))
    return _left_jacobian(xi)


def _left_jacobian(xi: Tensor) -> Tensor:
    entries = _left_jacobian_entries(xi)
    return _rows(entries + _bottom_row(entries[0]), 3)


def right_jacobian(xi: Tensor) -> Tensor:
    """J_r(ξ) = J_l(-ξ): (..., 3) -> (..., 3, 3); Exp(ξ + δ) ≈ Exp(ξ) Exp(J_r(ξ) δ)."""
    _V.check_lie_tensor(xi, "se2.right_jacobian input", (3,))
    return _left_jacobian(-xi)


def _left_jacobian_inv_entries(xi: Tensor) -> tuple[Tensor, ...]:
    """The six nonconstant entries of J_l⁻¹(ξ)'s top rows: α I - (ω/2) J and ½ J v + c ω v."""
    vx, vy, w = xi.unbind(-1)
    c = _series.jr_inv_coefficient(w * w)
    alpha, half, cw = _alpha(w, c), 0.5 * w, c * w
    return alpha, half, cw * vx - 0.5 * vy, -half, alpha, cw * vy + 0.5 * vx


def left_jacobian_inv(xi: Tensor) -> Tensor:
    """J_l⁻¹(ξ) = [[α I - (ω/2) J, ½ J v + c ω v], [0, 1]]: (..., 3) -> (..., 3, 3); regular for |ω| < 2π.

    α = (ω/2) cot(ω/2), c = 1/ω² - cot(ω/2)/(2ω) (the SO(3) J_r⁻¹ coefficient, exactly 1/π² at π).
    """
    _V.check_lie_tensor(xi, "se2.left_jacobian_inv input", (3,))
    return _left_jacobian_inv(xi)


def _left_jacobian_inv(xi: Tensor) -> Tensor:
    entries = _left_jacobian_inv_entries(xi)
    return _rows(entries + _bottom_row(entries[0]), 3)


def right_jacobian_inv(xi: Tensor) -> Tensor:
    """J_r⁻¹(ξ) = J_l⁻¹(-ξ): (..., 3) -> (..., 3, 3); Log(Exp(ξ) Exp(δ)) ≈ ξ + J_r⁻¹(ξ) δ."""
    _V.check_lie_tensor(xi, "se2.right_jacobian_inv input", (3,))
    return _left_jacobian_inv(-xi)


def normalize(T: Tensor) -> Tensor:
    """Re-orthonormalize the rotation block (nearest rotation) and reset the last row to [0, 0, 1] exactly."""
    _V.check_lie_tensor(T, "se2.normalize input", (3, 3))
    return _assemble(so2._project(T[..., :2, :2]), T[..., :2, 2])


def check_transforms(T: Tensor, name: str) -> None:
    """T (..., 3, 3) must be [[R, p], [0, 0, 1]] with R a rotation, within
    :func:`~torchspline.manifold_tolerance`. Reads the data (skipped inside ``ts.unchecked()``);
    raises ValueError naming ``name``."""
    _V.check_transforms(T, name)


# ---- operations for analytic backward passes (left-perturbation convention) -----------------


def inverse_adjoint_transpose_apply(T: Tensor, g: Tensor) -> Tensor:
    """Adj_{T⁻¹}ᵀ g = [R g_v, p × (R g_v) + g_ω]: (..., 3, 3), (..., 3) -> (..., 3)."""
    _V.check_lie_pair(T, "se2.inverse_adjoint_transpose_apply T", (3, 3), g, "se2.inverse_adjoint_transpose_apply g", (3,))
    gx, gy, gw = g.unbind(-1)
    r00, r01, r10, r11 = T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1]
    px, py = T[..., 0, 2], T[..., 1, 2]
    hx, hy = r00 * gx + r01 * gy, r10 * gx + r11 * gy
    return _stack(hx, hy, px * hy - py * hx + gw)


def ad_transpose_apply(xi: Tensor, g: Tensor) -> Tensor:
    """ad_ξᵀ g = [ω g_y, -ω g_x, g_v × v]: (..., 3), (..., 3) -> (..., 3)."""
    _V.check_lie_pair(xi, "se2.ad_transpose_apply xi", (3,), g, "se2.ad_transpose_apply g", (3,))
    vx, vy, w = xi.unbind(-1)
    gx, gy, _ = g.unbind(-1)
    return _stack(w * gy, -w * gx, gx * vy - gy * vx)


def right_jacobian_transpose_apply(xi: Tensor, y: Tensor) -> Tensor:
    """J_r(ξ)ᵀ y = [V(ω) y_v, (c₁ J v + c₂ ω v) · y_v + y_ω]: (..., 3), (..., 3) -> (..., 3).

    From J_r(ξ) = J_l(-ξ) = [[V(ω)ᵀ, c₁ J v + c₂ ω v], [0, 1]], without forming the 3×3 matrix.
    """
    _V.check_lie_pair(xi, "se2.right_jacobian_transpose_apply xi", (3,), y, "se2.right_jacobian_transpose_apply y", (3,))
    vx, vy, w = xi.unbind(-1)
    yx, yy, yw = y.unbind(-1)
    sinc, one_minus_cos, theta_minus_sin = _series.rotation_coefficients(w * w)
    a, b, c2w = sinc, w * one_minus_cos, w * theta_minus_sin
    col_x, col_y = c2w * vx - one_minus_cos * vy, c2w * vy + one_minus_cos * vx
    return _stack(a * yx - b * yy, b * yx + a * yy, col_x * yx + col_y * yy + yw)


def right_jacobian_inv_transpose_apply(xi: Tensor, y: Tensor) -> Tensor:
    """J_r⁻¹(ξ)ᵀ y = [(α I - (ω/2) J) y_v, (c ω v - ½ J v) · y_v + y_ω]: (..., 3), (..., 3) -> (..., 3).

    From J_r⁻¹(ξ) = J_l⁻¹(-ξ) = [[α I + (ω/2) J, c ω v - ½ J v], [0, 1]], without forming 3×3.
    """
    _V.check_lie_pair(xi, "se2.right_jacobian_inv_transpose_apply xi", (3,), y, "se2.right_jacobian_inv_transpose_apply y", (3,))
    vx, vy, w = xi.unbind(-1)
    yx, yy, yw = y.unbind(-1)
    c = _series.jr_inv_coefficient(w * w)
    alpha, half, cw = _alpha(w, c), 0.5 * w, c * w
    col_x, col_y = cw * vx + 0.5 * vy, cw * vy - 0.5 * vx
    return _stack(alpha * yx + half * yy, alpha * yy - half * yx, col_x * yx + col_y * yy + yw)


def right_tangent_gradient(T: Tensor, G: Tensor) -> Tensor:
    """Cotangent g = [Rᵀ G_p, M₁₀ - M₀₁] (M = Rᵀ G_R) (..., 3) of a right perturbation T Exp(ε),
    from a matrix gradient G = dL/dT (..., 3, 3). The last row of G does not matter (T's is constant).
    """
    _V.check_lie_pair(T, "se2.right_tangent_gradient T", (3, 3), G, "se2.right_tangent_gradient G", (3, 3))
    Rt = T[..., :2, :2].transpose(-1, -2)
    M = Rt @ G[..., :2, :]  # [Rᵀ G_R | Rᵀ G_p]
    return torch.cat((M[..., :, 2], so2._skew_part(M[..., :, :2])), dim=-1)


def left_tangent_gradient(T: Tensor, G: Tensor) -> Tensor:
    """Cotangent g = [G_p, M₁₀ - M₀₁ + p × G_p] (M = G_R Rᵀ) of a left perturbation Exp(δ) T."""
    _V.check_lie_pair(T, "se2.left_tangent_gradient T", (3, 3), G, "se2.left_tangent_gradient G", (3, 3))
    R = T[..., :2, :2]
    px, py = T[..., 0, 2], T[..., 1, 2]
    gx, gy = G[..., 0, 2], G[..., 1, 2]
    M = G[..., :2, :2] @ R.transpose(-1, -2)
    return _stack(gx, gy, M[..., 1, 0] - M[..., 0, 1] + px * gy - py * gx)


def tangential_matrix_gradient(T: Tensor, g: Tensor) -> Tensor:
    """The tangential matrix gradient [[½ (g_ω - p × g_v) J R, g_v], [0, 0]] (..., 3, 3) whose left
    cotangent is g (..., 3).

    Tangent vectors at T are [[a J R, q], [0, 0]]; with <ξ^ T, [[a J R, q], [0, 0]]> =
    ω (2a + q · J p) + v · q this is the one with <G, ξ^ T> = g · ξ for all ξ, so the chain rule
    through any on-manifold parameterization of T is exact.
    """
    _V.check_lie_pair(T, "se2.tangential_matrix_gradient T", (3, 3), g, "se2.tangential_matrix_gradient g", (3,))
    gx, gy, gw = g.unbind(-1)
    r00, r01, r10, r11 = T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1]
    px, py = T[..., 0, 2], T[..., 1, 2]
    a = 0.5 * (gw - (px * gy - py * gx))
    zero = torch.zeros_like(a)
    # a J R = a [[-r10, -r11], [r00, r01]]
    return _rows((-a * r10, -a * r11, gx, a * r00, a * r01, gy, zero, zero, zero), 3)
