"""SE(2) in component-major layout: twists [v_x; v_y; ω] (3, *b), transforms as their top rows
[R | p] (2, 3, *b) (the constant bottom row [0, 0, 1] is not stored; see the package docstring).

Formulas are those of :mod:`torchspline.lie.se2`; only the storage order differs. J = [[0, -1],
[1, 0]], J v = [-v_y, v_x], and a × b = a_x b_y - a_y b_x is the planar cross product.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _series
from . import so2
from .so2 import cross, dot, matvec, matvec_transpose, recorded

ELEMENT_SHAPE = (2, 3)  # leading dims of a group element
TANGENT_DIM = 3


def compose(A: Tensor, B: Tensor) -> Tensor:
    """A B = [R_A R_B | R_A p_B + p_A]: (2, 3, *b), (2, 3, *b) -> (2, 3, *b)."""
    rows = so2.compose(A[:, :2], B)  # a fresh tensor: [R_A R_B | R_A p_B]
    rows[:, 2] += A[:, 2]
    return rows


def exp(xi: Tensor) -> Tensor:
    """Exp([v; ω]) = [Exp(ω) | V(ω) v], V(ω) = (sin ω/ω) I + ((1 - cos ω)/ω) J: (3, *b) -> (2, 3, *b)."""
    vx, vy, w = xi.unbind(0)
    sinc, one_minus_cos, _ = _series.rotation_coefficients(w * w)
    b = w * one_minus_cos  # V(ω) = sinc I + b J
    if recorded(xi):
        c, s = torch.cos(w), torch.sin(w)
        px = torch.addcmul(sinc * vx, b, vy, value=-1)
        py = torch.addcmul(sinc * vy, b, vx)
        return torch.stack(torch.broadcast_tensors(c, -s, px, s, c, py)).unflatten(0, (2, 3))
    out = xi.new_empty((2, 3) + w.shape)
    torch.cos(w, out=out[0, 0])
    torch.sin(w, out=out[1, 0])
    torch.neg(out[1, 0], out=out[0, 1])
    out[1, 1].copy_(out[0, 0])
    torch.mul(sinc, vx, out=out[0, 2]).addcmul_(b, vy, value=-1)
    torch.mul(sinc, vy, out=out[1, 2]).addcmul_(b, vx)
    return out


def inverse_adjoint_apply(T: Tensor, xi: Tensor) -> Tensor:
    """Adj_{T⁻¹} [v; ω] = [Rᵀ(v + ω J p); ω]."""
    R, p = T[:, :2], T[:, 2]
    vx, vy, w = xi.unbind(0)
    u = torch.stack(torch.broadcast_tensors(torch.addcmul(vx, w, p[1], value=-1), torch.addcmul(vy, w, p[0])))
    top = matvec_transpose(R, u)  # already has the full batch shape
    return torch.cat((top, w.expand_as(top[0]).unsqueeze(0)))


def inverse_adjoint_transpose_apply(T: Tensor, g: Tensor) -> Tensor:
    """Adj_{T⁻¹}ᵀ g = [R g_v; p × (R g_v) + g_ω]."""
    R, p = T[:, :2], T[:, 2]
    gv = matvec(R, g[:2])
    return torch.cat((gv, (cross(p, gv) + g[2]).unsqueeze(0)))


def bracket(a: Tensor, b: Tensor) -> Tensor:
    """ad_a b = [ω_a J v_b - ω_b J v_a; 0]."""
    ax, ay, aw = a.unbind(0)
    bx, by, bw = b.unbind(0)
    x = torch.addcmul(bw * ay, aw, by, value=-1)
    y = torch.addcmul(aw * bx, bw, ax, value=-1)
    return torch.stack((x, y, torch.zeros_like(x)))


def ad_transpose_apply(xi: Tensor, g: Tensor) -> Tensor:
    """ad_ξᵀ g = [ω g_y; -ω g_x; g_v × v]."""
    w = xi[2]
    gx, gy = g[0], g[1]
    return torch.stack(torch.broadcast_tensors(w * gy, -w * gx, cross(g[:2], xi[:2])))


def right_jacobian_transpose_apply(xi: Tensor, y: Tensor) -> Tensor:
    """J_r(ξ)ᵀ y = [V(ω) y_v; y_ω + c₂ ω (v · y_v) + c₁ (v × y_v)].

    c₁ = (1 - cos ω)/ω², c₂ = (ω - sin ω)/ω³; from J_r(ξ) = J_l(-ξ) = [[V(ω)ᵀ, c₁ J v + c₂ ω v],
    [0, 1]] (see :mod:`torchspline.lie.se2`).
    """
    v, w = xi[:2], xi[2]
    yv, yw = y[:2], y[2]
    sinc, one_minus_cos, theta_minus_sin = _series.rotation_coefficients(w * w)
    b = w * one_minus_cos
    top_x = torch.addcmul(sinc * yv[0], b, yv[1], value=-1)
    top_y = torch.addcmul(sinc * yv[1], b, yv[0])
    last = torch.addcmul(torch.addcmul(yw, w * theta_minus_sin, dot(v, yv)), one_minus_cos, cross(v, yv))
    return torch.stack(torch.broadcast_tensors(top_x, top_y, last))


def right_tangent_gradient(T: Tensor, G: Tensor) -> Tensor:
    """Cotangent [Rᵀ G_p; M₁₀ - M₀₁] (M = Rᵀ G_R) of T Exp(ε) from G = dL/dT's top rows (2, 3, *b)."""
    R = T[:, :2]
    M = so2.compose(R.transpose(0, 1), G)  # (2, 3): [Rᵀ G_R | Rᵀ G_p]
    return torch.cat((M[:, 2], (M[1, 0] - M[0, 1]).unsqueeze(0)))


def from_matrices(T: Tensor) -> Tensor:
    """(..., 3, 3) homogeneous matrices -> their top rows (2, 3, ...) contiguous."""
    return T[..., :2, :].movedim((-2, -1), (0, 1)).contiguous()


def to_matrices(T: Tensor) -> Tensor:
    """(2, 3, *b) -> (*b, 3, 3) homogeneous matrices in the standard layout."""
    top = T.movedim((0, 1), (-2, -1))
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 2] = 1
    return torch.cat((top, bottom), dim=-2)
