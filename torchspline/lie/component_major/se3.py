"""SE(3) in component-major layout: twists [v; ω] (6, *b), transforms as their top rows
[R | p] (3, 4, *b) (the constant bottom row [0, 0, 0, 1] is not stored; see the package docstring).

Formulas are those of :mod:`torchspline.lie.se3`; only the storage order differs.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _series
from . import so3
from .so3 import cross, dot, matvec, matvec_transpose

ELEMENT_SHAPE = (3, 4)  # leading dims of a group element
TANGENT_DIM = 6


def compose(A: Tensor, B: Tensor) -> Tensor:
    """A B = [R_A R_B | R_A p_B + p_A]: (3, 4, *b), (3, 4, *b) -> (3, 4, *b)."""
    rows = so3.compose(A[:, :3], B)
    return torch.cat((rows[:, :3], (rows[:, 3] + A[:, 3]).unsqueeze(1)), dim=1)


def exp(xi: Tensor) -> Tensor:
    """Exp([v; ω]) = [Exp(ω) | J_l(ω) v]: (6, *b) -> (3, 4, *b)."""
    v, w = xi[:3], xi[3:]
    theta2 = dot(w, w)
    sinc, one_minus_cos, theta_minus_sin = _series.rotation_coefficients(theta2)
    R = so3._rodrigues(sinc, one_minus_cos, w, theta2)
    w_v = cross(w, v)
    p = torch.addcmul(torch.addcmul(v, one_minus_cos, w_v), theta_minus_sin, cross(w, w_v))
    return torch.cat((R, p.unsqueeze(1)), dim=1)


def inverse_adjoint_apply(T: Tensor, xi: Tensor) -> Tensor:
    """Adj_{T⁻¹} [v; ω] = [Rᵀ(v - p × ω); Rᵀ ω]."""
    R, p = T[:, :3], T[:, 3]
    v, w = xi[:3], xi[3:]
    return torch.cat((matvec_transpose(R, v - cross(p, w)), matvec_transpose(R, w)))


def inverse_adjoint_transpose_apply(T: Tensor, g: Tensor) -> Tensor:
    """Adj_{T⁻¹}ᵀ g = [R g_v; p × (R g_v) + R g_ω]."""
    R, p = T[:, :3], T[:, 3]
    gv = matvec(R, g[:3])
    return torch.cat((gv, cross(p, gv) + matvec(R, g[3:])))


def bracket(a: Tensor, b: Tensor) -> Tensor:
    """ad_a b = [ω_a × v_b + v_a × ω_b; ω_a × ω_b]."""
    va, wa = a[:3], a[3:]
    vb, wb = b[:3], b[3:]
    return torch.cat((cross(wa, vb) + cross(va, wb), cross(wa, wb)))


def ad_transpose_apply(xi: Tensor, g: Tensor) -> Tensor:
    """ad_ξᵀ g = [g_v × ω; g_v × v + g_ω × ω]."""
    v, w = xi[:3], xi[3:]
    gv, gw = g[:3], g[3:]
    return torch.cat((cross(gv, w), cross(gv, v) + cross(gw, w)))


def _q_apply(xi: Tensor, y: Tensor, theta2: Tensor) -> Tensor:
    """Q(v, ω) y (Barfoot's Q-matrix, see :func:`torchspline.lie.se3.q_matrix`) by cross products.

    Q = ½V + c1(ΩV + VΩ + ΩVΩ) + c2(Ω²V + VΩ² - 3ΩVΩ) + c3(ΩVΩ² + Ω²VΩ), V = v^, Ω = ω^.
    """
    v, w = xi[:3], xi[3:]
    vy, wy = cross(v, y), cross(w, y)
    wvy, vwy, wwy = cross(w, vy), cross(v, wy), cross(w, wy)
    wvwy = cross(w, vwy)
    first = vwy + wvy + wvwy
    second = torch.add(cross(w, wvy) + cross(v, wwy), wvwy, alpha=-3.0)
    third = cross(w, cross(v, wwy)) + cross(w, wvwy)
    c1, c2, c3 = _series.theta_minus_sin(theta2), _series.se3_q2(theta2), _series.se3_q3(theta2)
    return torch.addcmul(torch.addcmul(torch.addcmul(0.5 * vy, c1, first), c2, second), c3, third)


def right_jacobian_transpose_apply(xi: Tensor, y: Tensor) -> Tensor:
    """J_r(ξ)ᵀ y = [J_r(ω)ᵀ y_v; Q(-ξ)ᵀ y_v + J_r(ω)ᵀ y_ω].

    Q(-ξ)ᵀ = Q(ξ): transposing a product of n hats reverses it and gives (-1)ⁿ, negating ξ gives
    (-1)ⁿ again, and Q's terms are closed under reversal with equal coefficients.
    """
    w = xi[3:]
    yv, yw = y[:3], y[3:]
    theta2 = dot(w, w)
    top = so3.right_jacobian_transpose_apply(w, yv)
    bottom = _q_apply(xi, yv, theta2) + so3.right_jacobian_transpose_apply(w, yw)
    return torch.cat(torch.broadcast_tensors(top, bottom))


def right_tangent_gradient(T: Tensor, G: Tensor) -> Tensor:
    """Cotangent [Rᵀ G_p; (M - Mᵀ)^∨] (M = Rᵀ G_R) of T Exp(ε) from G = dL/dT's top rows (3, 4, *b)."""
    R = T[:, :3]
    M = so3.compose(R.transpose(0, 1), G)  # (3, 4): [Rᵀ G_R | Rᵀ G_p]
    return torch.cat((M[:, 3], torch.stack((M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]))))


def from_matrices(T: Tensor) -> Tensor:
    """(..., 4, 4) homogeneous matrices -> their top rows (3, 4, ...) contiguous."""
    return T[..., :3, :].movedim((-2, -1), (0, 1)).contiguous()


def to_matrices(T: Tensor) -> Tensor:
    """(3, 4, *b) -> (*b, 4, 4) homogeneous matrices in the standard layout."""
    top = T.movedim((0, 1), (-2, -1))
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1
    return torch.cat((top, bottom), dim=-2)
