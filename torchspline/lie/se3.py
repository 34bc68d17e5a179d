"""SE(3): rigid transforms as 4×4 homogeneous matrices [[R, p], [0, 1]] (body → world).

Tangent vectors are ordered ξ = [v, ω] (translation first, as in Sophus), shape (..., 6):

    ξ^      = [[ω^, v], [0, 0]]
    Exp(ξ)  = [[Exp(ω), J_l(ω) v], [0, 1]]
    Adj_T   = [[R, p^ R], [0, R]]                    (T Exp(ξ) = Exp(Adj_T ξ) T)
    ad_ξ    = [[ω^, v^], [0, ω^]]                    ([ξ₁^, ξ₂^]^∨ = ad_{ξ₁} ξ₂)
    J_l(ξ)  = [[J_l(ω), Q(v, ω)], [0, J_l(ω)]],      J_r(ξ) = J_l(-ξ)

with Barfoot's Q-matrix (State Estimation for Robotics, eq. 7.86). All functions are batched over
leading dimensions and differentiable with finite gradients at ω = 0 and |ω| = π.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _validation as _V
from . import _series, so3
from .so3 import cross


def _split(xi: Tensor) -> tuple[Tensor, Tensor]:
    return xi[..., :3], xi[..., 3:]


def _assemble(R: Tensor, p: Tensor) -> Tensor:
    """[[R, p], [0, 1]] from (..., 3, 3) and (..., 3)."""
    top = torch.cat((R, p.unsqueeze(-1)), dim=-1)
    bottom = torch.zeros(*top.shape[:-2], 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1
    return torch.cat((top, bottom), dim=-2)


def from_rotation_translation(R: Tensor, p: Tensor) -> Tensor:
    """Homogeneous matrices (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    batch = _V.check_lie_pair(R, "se3.from_rotation_translation R", (3, 3), p, "se3.from_rotation_translation p", (3,))
    return _assemble(R.expand(*batch, 3, 3), p.expand(*batch, 3))


def rotation(T: Tensor) -> Tensor:
    """R block (..., 3, 3) of (..., 4, 4)."""
    _V.check_lie_tensor(T, "se3.rotation input", (4, 4))
    return T[..., :3, :3]


def translation(T: Tensor) -> Tensor:
    """p column (..., 3) of (..., 4, 4)."""
    _V.check_lie_tensor(T, "se3.translation input", (4, 4))
    return T[..., :3, 3]


def hat(xi: Tensor) -> Tensor:
    """ξ^: (..., 6) [v, ω] -> (..., 4, 4) = [[ω^, v], [0, 0]]."""
    _V.check_lie_tensor(xi, "se3.hat input", (6,))
    return _hat(xi)


def _hat(xi: Tensor) -> Tensor:
    v, w = _split(xi)
    top = torch.cat((so3._hat(w), v.unsqueeze(-1)), dim=-1)
    return torch.cat((top, torch.zeros_like(top[..., :1, :])), dim=-2)


def vee(X: Tensor) -> Tensor:
    """X^∨: (..., 4, 4) -> (..., 6) [v, ω], the inverse of :func:`hat`."""
    _V.check_lie_tensor(X, "se3.vee input", (4, 4))
    return _vee(X)


def _vee(X: Tensor) -> Tensor:
    return torch.cat((X[..., :3, 3], so3._vee(X[..., :3, :3])), dim=-1)


def exp(xi: Tensor) -> Tensor:
    """Exp(ξ): (..., 6) [v, ω] -> (..., 4, 4) = [[Exp(ω), J_l(ω) v], [0, 1]]."""
    _V.check_lie_tensor(xi, "se3.exp input", (6,))
    return _exp(xi)


def _exp(xi: Tensor) -> Tensor:
    v, w = _split(xi)
    p = (so3._left_jacobian(w) @ v.unsqueeze(-1)).squeeze(-1)
    return _assemble(so3._exp(w), p)


def log(T: Tensor) -> Tensor:
    """Log(T): (..., 4, 4) -> (..., 6) [v, ω] with ω = Log(R) (angle in [0, π]) and v = J_l⁻¹(ω) p."""
    _V.check_lie_tensor(T, "se3.log input", (4, 4))
    return _log(T)


def _log(T: Tensor) -> Tensor:
    w = so3._log(T[..., :3, :3])
    v = (so3._left_jacobian_inv(w) @ T[..., :3, 3:]).squeeze(-1)
    return torch.cat((v, w), dim=-1)


def inverse(T: Tensor) -> Tensor:
    """T⁻¹ = [[Rᵀ, -Rᵀ p], [0, 1]]: (..., 4, 4) -> (..., 4, 4)."""
    _V.check_lie_tensor(T, "se3.inverse input", (4, 4))
    Rt = T[..., :3, :3].transpose(-1, -2)
    return _assemble(Rt, -(Rt @ T[..., :3, 3:]).squeeze(-1))


def adjoint(T: Tensor) -> Tensor:
    """Adj_T = [[R, p^ R], [0, R]]: (..., 4, 4) -> (..., 6, 6), so that T Exp(ξ) = Exp(Adj_T ξ) T."""
    _V.check_lie_tensor(T, "se3.adjoint input", (4, 4))
    R = T[..., :3, :3]
    top = torch.cat((R, so3._hat(T[..., :3, 3]) @ R), dim=-1)
    bottom = torch.cat((torch.zeros_like(R), R), dim=-1)
    return torch.cat((top, bottom), dim=-2)


def inverse_adjoint_apply(T: Tensor, xi: Tensor) -> Tensor:
    """Adj_{T⁻¹} ξ = [Rᵀ(v - p × ω), Rᵀ ω]: (..., 4, 4), (..., 6) -> (..., 6), without forming 6×6."""
    _V.check_lie_pair(T, "se3.inverse_adjoint_apply T", (4, 4), xi, "se3.inverse_adjoint_apply xi", (6,))
    v, w = _split(xi)
    R, p = T[..., :3, :3], T[..., :3, 3]
    Rt = R.transpose(-1, -2)
    v_out = (Rt @ (v - cross(p, w, dim=-1)).unsqueeze(-1)).squeeze(-1)
    w_out = (Rt @ w.unsqueeze(-1)).squeeze(-1)
    return torch.cat((v_out, w_out), dim=-1)


def ad(xi: Tensor) -> Tensor:
    """ad_ξ = [[ω^, v^], [0, ω^]]: (..., 6) -> (..., 6, 6)."""
    _V.check_lie_tensor(xi, "se3.ad input", (6,))
    v, w = _split(xi)
    W = so3._hat(w)
    top = torch.cat((W, so3._hat(v)), dim=-1)
    bottom = torch.cat((torch.zeros_like(W), W), dim=-1)
    return torch.cat((top, bottom), dim=-2)


def bracket(a: Tensor, b: Tensor) -> Tensor:
    """[a^, b^]^∨ = ad_a b = [ω_a × v_b + v_a × ω_b, ω_a × ω_b]: (..., 6), (..., 6) -> (..., 6)."""
    _V.check_lie_pair(a, "se3.bracket a", (6,), b, "se3.bracket b", (6,))
    va, wa = _split(a)
    vb, wb = _split(b)
    return torch.cat((cross(wa, vb, dim=-1) + cross(va, wb, dim=-1), cross(wa, wb, dim=-1)), dim=-1)


def q_matrix(xi: Tensor) -> Tensor:
    """Barfoot's Q(v, ω) (..., 3, 3): the upper-right block of J_l(ξ).

    Q = ½ V + c1 (ΩV + VΩ + ΩVΩ) + c2 (Ω²V + VΩ² - 3ΩVΩ) + c3 (ΩVΩ² + Ω²VΩ),
    V = v^, Ω = ω^, c1 = (θ - sin θ)/θ³, c2 = (θ² + 2cos θ - 2)/(2θ⁴), c3 = (2θ - 3sin θ + θcos θ)/(2θ⁵).
    """
    _V.check_lie_tensor(xi, "se3.q_matrix input", (6,))
    return _q_matrix(xi)


def _q_matrix(xi: Tensor) -> Tensor:
    v, w = _split(xi)
    theta2 = (w * w).sum(-1)
    V, W = so3._hat(v), so3._hat(w)
    WV, VW = W @ V, V @ W
    WVW = WV @ W
    c1 = _series.theta_minus_sin(theta2)[..., None, None]
    c2 = _series.se3_q2(theta2)[..., None, None]
    c3 = _series.se3_q3(theta2)[..., None, None]
    return 0.5 * V + c1 * (WV + VW + WVW) + c2 * (W @ WV + VW @ W - 3.0 * WVW) + c3 * (WVW @ W + W @ WVW)


def _block_upper(A: Tensor, B: Tensor) -> Tensor:
    """[[A, B], [0, A]] (..., 6, 6) from 3×3 blocks."""
    top = torch.cat((A, B), dim=-1)
    bottom = torch.cat((torch.zeros_like(A), A), dim=-1)
    return torch.cat((top, bottom), dim=-2)


def left_jacobian(xi: Tensor) -> Tensor:
    """J_l(ξ): (..., 6) -> (..., 6, 6); Exp(ξ + δ) ≈ Exp(J_l(ξ) δ) Exp(ξ)."""
    _V.check_lie_tensor(xi, "se3.left_jacobian input", (6,))
    return _left_jacobian(xi)


def _left_jacobian(xi: Tensor) -> Tensor:
    return _block_upper(so3._left_jacobian(xi[..., 3:]), _q_matrix(xi))


def right_jacobian(xi: Tensor) -> Tensor:
    """J_r(ξ) = J_l(-ξ): (..., 6) -> (..., 6, 6); Exp(ξ + δ) ≈ Exp(ξ) Exp(J_r(ξ) δ)."""
    _V.check_lie_tensor(xi, "se3.right_jacobian input", (6,))
    return _left_jacobian(-xi)


def left_jacobian_inv(xi: Tensor) -> Tensor:
    """J_l⁻¹(ξ) = [[J⁻¹, -J⁻¹ Q J⁻¹], [0, J⁻¹]] with J = J_l(ω): (..., 6) -> (..., 6, 6)."""
    _V.check_lie_tensor(xi, "se3.left_jacobian_inv input", (6,))
    return _left_jacobian_inv(xi)


def _left_jacobian_inv(xi: Tensor) -> Tensor:
    J_inv = so3._left_jacobian_inv(xi[..., 3:])
    return _block_upper(J_inv, -J_inv @ _q_matrix(xi) @ J_inv)


def right_jacobian_inv(xi: Tensor) -> Tensor:
    """J_r⁻¹(ξ) = J_l⁻¹(-ξ): (..., 6) -> (..., 6, 6)."""
    _V.check_lie_tensor(xi, "se3.right_jacobian_inv input", (6,))
    return _left_jacobian_inv(-xi)


# ---- operations for analytic backward passes (left-perturbation convention) -----------------


def inverse_adjoint_transpose_apply(T: Tensor, g: Tensor) -> Tensor:
    """Adj_{T⁻¹}ᵀ g = [R g_v, p × (R g_v) + R g_ω]: (..., 4, 4), (..., 6) -> (..., 6)."""
    _V.check_lie_pair(T, "se3.inverse_adjoint_transpose_apply T", (4, 4), g, "se3.inverse_adjoint_transpose_apply g", (6,))
    R, p = T[..., :3, :3], T[..., :3, 3]
    gv = (R @ g[..., :3].unsqueeze(-1)).squeeze(-1)
    gw = (R @ g[..., 3:].unsqueeze(-1)).squeeze(-1)
    return torch.cat((gv, cross(p, gv, dim=-1) + gw), dim=-1)


def ad_transpose_apply(xi: Tensor, g: Tensor) -> Tensor:
    """ad_ξᵀ g = [g_v × ω, g_v × v + g_ω × ω]: (..., 6), (..., 6) -> (..., 6)."""
    _V.check_lie_pair(xi, "se3.ad_transpose_apply xi", (6,), g, "se3.ad_transpose_apply g", (6,))
    v, w = _split(xi)
    gv, gw = _split(g)
    return torch.cat((cross(gv, w, dim=-1), cross(gv, v, dim=-1) + cross(gw, w, dim=-1)), dim=-1)


def _matvec(M: Tensor, y: Tensor) -> Tensor:
    return (M @ y.unsqueeze(-1)).squeeze(-1)


def right_jacobian_transpose_apply(xi: Tensor, y: Tensor) -> Tensor:
    """J_r(ξ)ᵀ y = [J_r(ω)ᵀ y_v, Q(-ξ)ᵀ y_v + J_r(ω)ᵀ y_ω]: (..., 6), (..., 6) -> (..., 6).

    Blockwise from J_r(ξ) = J_l(-ξ) = [[J_r(ω), Q(-ξ)], [0, J_r(ω)]], without forming the 6×6 matrix.
    """
    _V.check_lie_pair(xi, "se3.right_jacobian_transpose_apply xi", (6,), y, "se3.right_jacobian_transpose_apply y", (6,))
    yv, yw = _split(y)
    w = xi[..., 3:]
    top = so3._right_jacobian_transpose_apply(w, yv)
    bottom = _matvec(_q_matrix(-xi).transpose(-1, -2), yv) + so3._right_jacobian_transpose_apply(w, yw)
    return torch.cat(torch.broadcast_tensors(top, bottom), dim=-1)


def right_jacobian_inv_transpose_apply(xi: Tensor, y: Tensor) -> Tensor:
    """J_r⁻¹(ξ)ᵀ y = [J⁻ᵀ y_v, J⁻ᵀ (y_ω - Qᵀ J⁻ᵀ y_v)] with J = J_r(ω), Q = Q(-ξ): (..., 6), (..., 6) -> (..., 6).

    Blockwise from J_r⁻¹(ξ) = [[J⁻¹, -J⁻¹ Q J⁻¹], [0, J⁻¹]], without forming the 6×6 matrix.
    """
    _V.check_lie_pair(xi, "se3.right_jacobian_inv_transpose_apply xi", (6,), y, "se3.right_jacobian_inv_transpose_apply y", (6,))
    yv, yw = _split(y)
    w = xi[..., 3:]
    top = so3._right_jacobian_inv_transpose_apply(w, yv)
    bottom = so3._right_jacobian_inv_transpose_apply(w, yw - _matvec(_q_matrix(-xi).transpose(-1, -2), top))
    return torch.cat(torch.broadcast_tensors(top, bottom), dim=-1)


def right_tangent_gradient(T: Tensor, G: Tensor) -> Tensor:
    """Cotangent g = [Rᵀ G_p, (M - Mᵀ)^∨] (M = Rᵀ G_R) of a right perturbation T Exp(ε), from G = dL/dT."""
    _V.check_lie_pair(T, "se3.right_tangent_gradient T", (4, 4), G, "se3.right_tangent_gradient G", (4, 4))
    R = T[..., :3, :3]
    Rt = R.transpose(-1, -2)
    M = Rt @ G[..., :3, :3]
    gv = (Rt @ G[..., :3, 3:]).squeeze(-1)
    return torch.cat((gv, so3._vee(M - M.transpose(-1, -2))), dim=-1)


def left_tangent_gradient(T: Tensor, G: Tensor) -> Tensor:
    """Cotangent g = [G_p, (M - Mᵀ)^∨ + p × G_p] (M = G_R Rᵀ) of a left perturbation Exp(δ) T."""
    _V.check_lie_pair(T, "se3.left_tangent_gradient T", (4, 4), G, "se3.left_tangent_gradient G", (4, 4))
    R, p = T[..., :3, :3], T[..., :3, 3]
    M = G[..., :3, :3] @ R.transpose(-1, -2)
    gv = G[..., :3, 3]
    return torch.cat((gv, so3._vee(M - M.transpose(-1, -2)) + cross(p, gv, dim=-1)), dim=-1)


def tangential_matrix_gradient(T: Tensor, g: Tensor) -> Tensor:
    """The tangential matrix gradient [[½ (g_ω - p × g_v)^ R, g_v], [0, 0]] whose left cotangent is g.

    Tangent vectors at T are [[W R, q], [0, 0]] (W skew); this is the one with <G, ξ^ T> = g·ξ for
    all ξ, so the chain rule through any on-manifold parameterization of T is exact.
    """
    _V.check_lie_pair(T, "se3.tangential_matrix_gradient T", (4, 4), g, "se3.tangential_matrix_gradient g", (6,))
    R, p = T[..., :3, :3], T[..., :3, 3]
    gv, gw = _split(g)
    w = 0.5 * (gw - cross(p, gv, dim=-1))
    top = torch.cat((so3._hat(w) @ R, gv.unsqueeze(-1)), dim=-1)
    return torch.cat((top, torch.zeros_like(top[..., :1, :])), dim=-2)


def normalize(T: Tensor) -> Tensor:
    """Re-orthonormalize the rotation block and reset the last row to [0, 0, 0, 1] exactly."""
    _V.check_lie_tensor(T, "se3.normalize input", (4, 4))
    return _assemble(so3._normalize(T[..., :3, :3]), T[..., :3, 3])
