"""SO(2): planar rotation matrices, body → world.

Storage: (..., 2, 2) rotation matrices [[cos θ, -sin θ], [sin θ, cos θ]]; tangent vectors are
(..., 1), the angle θ (counter-clockwise). Every function is batched over arbitrary leading
dimensions, works in float32 and float64 on any device, and is differentiable everywhere on the
group (the maps below need no series: Exp is cos/sin, Log is atan2).

SO(2) is abelian, so the maps that carry the non-commutativity of SO(3) are trivial here:

    θ^       = θ J,  J = [[0, -1], [1, 0]]       (the skew generator, J² = -I)
    Exp(θ)   = cos θ I + sin θ J
    Log(R)   = atan2(R₁₀ - R₀₁, R₀₀ + R₁₁) ∈ (-π, π]
    Adj_R    = 1,  ad_θ = 0,  [a, b] = 0,  J_l(θ) = J_r(θ) = J_l⁻¹(θ) = J_r⁻¹(θ) = 1

(the 1×1 identity; cf. Sola, Deray and Atchuthan, *A micro Lie theory for state estimation in
robotics*, arXiv:1812.01537, 2018, Appendix A). The functions keep the names of :mod:`torchspline.lie.so3`, so that a spline on
SO(2) is built from the same operations as one on SO(3).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .. import _validation as _V


def _identity_1x1(theta: Tensor) -> Tensor:
    """The 1×1 identity (..., 1, 1) for angles (..., 1)."""
    return torch.ones_like(theta).unsqueeze(-1)


def hat(theta: Tensor) -> Tensor:
    """θ^: (..., 1) -> (..., 2, 2) skew-symmetric matrix [[0, -θ], [θ, 0]]."""
    _V.check_lie_tensor(theta, "so2.hat input", (1,))
    return _hat(theta)


def _hat(theta: Tensor) -> Tensor:
    t = theta[..., 0]
    zero = torch.zeros_like(t)
    return torch.stack((zero, -t, t, zero), dim=-1).unflatten(-1, (2, 2))


def vee(W: Tensor) -> Tensor:
    """W^∨: (..., 2, 2) -> (..., 1), the inverse of :func:`hat` (reads the lower off-diagonal entry)."""
    _V.check_lie_tensor(W, "so2.vee input", (2, 2))
    return _vee(W)


def _vee(W: Tensor) -> Tensor:
    return W[..., 1, 0:1].clone()


def _rotation(c: Tensor, s: Tensor) -> Tensor:
    """[[c, -s], [s, c]] (..., 2, 2) from (...)-shaped cosines and sines."""
    return torch.stack((c, -s, s, c), dim=-1).unflatten(-1, (2, 2))


def exp(theta: Tensor) -> Tensor:
    """Exp(θ): (..., 1) -> (..., 2, 2) = [[cos θ, -sin θ], [sin θ, cos θ]]."""
    _V.check_lie_tensor(theta, "so2.exp input", (1,))
    return _exp(theta)


def _exp(theta: Tensor) -> Tensor:
    t = theta[..., 0]
    return _rotation(torch.cos(t), torch.sin(t))


def log(R: Tensor) -> Tensor:
    """Log(R): (..., 2, 2) -> (..., 1), the angle in (-π, π].

    θ = atan2(R₁₀ - R₀₁, R₀₀ + R₁₁) reads both columns, so it is the angle of the nearest rotation
    (see :func:`project`) and is accurate to rounding at every angle (no acos of a trace). The
    half-turn, where atan2 may return -π (a -0.0 or a rounding-size negative sine), is returned as
    +π; Log is discontinuous there and its derivative is the same on both sides.
    """
    _V.check_lie_tensor(R, "so2.log input", (2, 2))
    return _log(R)


def _log(R: Tensor) -> Tensor:
    theta = torch.atan2(R[..., 1, 0] - R[..., 0, 1], R[..., 0, 0] + R[..., 1, 1])
    # atan2 ∈ [-π, π]; only -π itself (rounded in the tensor's dtype) is moved, by 2π (exact).
    theta = torch.where(theta <= -math.pi, theta + 2.0 * math.pi, theta)
    return theta.unsqueeze(-1)


def inverse(R: Tensor) -> Tensor:
    """R⁻¹ = Rᵀ: (..., 2, 2) -> (..., 2, 2)."""
    _V.check_lie_tensor(R, "so2.inverse input", (2, 2))
    return R.transpose(-1, -2)


def adjoint(R: Tensor) -> Tensor:
    """Adj_R = 1: (..., 2, 2) -> (..., 1, 1), so that R Exp(θ) = Exp(θ) R (SO(2) is abelian)."""
    _V.check_lie_tensor(R, "so2.adjoint input", (2, 2))
    return torch.ones_like(R[..., :1, :1])


def inverse_adjoint_apply(R: Tensor, v: Tensor) -> Tensor:
    """Adj_{R⁻¹} v = v: (..., 2, 2), (..., 1) -> (..., 1) (a copy, broadcast over the batch)."""
    batch = _V.check_lie_pair(R, "so2.inverse_adjoint_apply R", (2, 2), v, "so2.inverse_adjoint_apply v", (1,))
    return v.expand(*batch, 1).clone()


def bracket(a: Tensor, b: Tensor) -> Tensor:
    """Lie bracket [a^, b^]^∨ = 0: (..., 1), (..., 1) -> (..., 1) (SO(2) is abelian)."""
    batch = _V.check_lie_pair(a, "so2.bracket a", (1,), b, "so2.bracket b", (1,))
    return a.new_zeros(*batch, 1)


def left_jacobian(theta: Tensor) -> Tensor:
    """J_l(θ) = 1: (..., 1) -> (..., 1, 1); Exp(θ + δ) = Exp(δ) Exp(θ) exactly."""
    _V.check_lie_tensor(theta, "so2.left_jacobian input", (1,))
    return _identity_1x1(theta)


def right_jacobian(theta: Tensor) -> Tensor:
    """J_r(θ) = 1: (..., 1) -> (..., 1, 1); Exp(θ + δ) = Exp(θ) Exp(δ) exactly."""
    _V.check_lie_tensor(theta, "so2.right_jacobian input", (1,))
    return _identity_1x1(theta)


def left_jacobian_inv(theta: Tensor) -> Tensor:
    """J_l⁻¹(θ) = 1: (..., 1) -> (..., 1, 1)."""
    _V.check_lie_tensor(theta, "so2.left_jacobian_inv input", (1,))
    return _identity_1x1(theta)


def right_jacobian_inv(theta: Tensor) -> Tensor:
    """J_r⁻¹(θ) = 1: (..., 1) -> (..., 1, 1); Log(Exp(θ) Exp(δ)) = θ + δ (up to the wrap at ±π)."""
    _V.check_lie_tensor(theta, "so2.right_jacobian_inv input", (1,))
    return _identity_1x1(theta)


def project(M: Tensor) -> Tensor:
    """Nearest rotation (Frobenius) to each (..., 2, 2) matrix, in closed form; use it to clean noisy data.

    ‖M - R‖² = const - 2 (a cos θ + b sin θ) with a = M₀₀ + M₁₁, b = M₁₀ - M₀₁, so R is the
    rotation with (cos θ, sin θ) = (a, b)/‖(a, b)‖. Where a = b = 0 (e.g. a reflection) every
    rotation is equally near and the identity is returned. A matrix with a NaN/Inf entry gives an
    all-NaN result (the other matrices are unaffected).
    """
    _V.check_lie_tensor(M, "so2.project input", (2, 2))
    return _project(M)


def _project(M: Tensor) -> Tensor:
    a = M[..., 0, 0] + M[..., 1, 1]
    b = M[..., 1, 0] - M[..., 0, 1]
    n2 = a * a + b * b
    degenerate = n2 == 0
    # Safe values (a, b) = (1, 0) where the direction is undefined: finite values and gradients.
    a = torch.where(degenerate, torch.ones_like(a), a)
    b = torch.where(degenerate, torch.zeros_like(b), b)
    inv_n = torch.rsqrt(torch.where(degenerate, torch.ones_like(n2), n2))
    R = _rotation(a * inv_n, b * inv_n)
    finite = torch.isfinite(M).flatten(-2).all(-1)[..., None, None]
    return torch.where(finite, R, torch.full_like(R, float("nan")))


def check_rotations(R: Tensor, name: str) -> None:
    """R (..., 2, 2) must be orthonormal with det +1 within :func:`~torchspline.manifold_tolerance`.

    Reads the data (one host sync; skipped inside ``ts.unchecked()``); raises ValueError naming ``name``.
    """
    _V.check_rotations(R, name)


# ---- operations for analytic backward passes (left-perturbation convention) -----------------


def inverse_adjoint_transpose_apply(R: Tensor, g: Tensor) -> Tensor:
    """Adj_{R⁻¹}ᵀ g = g: (..., 2, 2), (..., 1) -> (..., 1) (a copy, broadcast over the batch)."""
    batch = _V.check_lie_pair(
        R, "so2.inverse_adjoint_transpose_apply R", (2, 2), g, "so2.inverse_adjoint_transpose_apply g", (1,)
    )
    return g.expand(*batch, 1).clone()


def ad_transpose_apply(v: Tensor, g: Tensor) -> Tensor:
    """ad_vᵀ g = 0: (..., 1), (..., 1) -> (..., 1)."""
    batch = _V.check_lie_pair(v, "so2.ad_transpose_apply v", (1,), g, "so2.ad_transpose_apply g", (1,))
    return g.new_zeros(*batch, 1)


def right_jacobian_transpose_apply(theta: Tensor, y: Tensor) -> Tensor:
    """J_r(θ)ᵀ y = y: (..., 1), (..., 1) -> (..., 1) (a copy, broadcast over the batch)."""
    batch = _V.check_lie_pair(
        theta, "so2.right_jacobian_transpose_apply theta", (1,), y, "so2.right_jacobian_transpose_apply y", (1,)
    )
    return y.expand(*batch, 1).clone()


def right_jacobian_inv_transpose_apply(theta: Tensor, y: Tensor) -> Tensor:
    """J_r⁻¹(θ)ᵀ y = y: (..., 1), (..., 1) -> (..., 1) (a copy, broadcast over the batch)."""
    batch = _V.check_lie_pair(
        theta, "so2.right_jacobian_inv_transpose_apply theta", (1,), y, "so2.right_jacobian_inv_transpose_apply y", (1,)
    )
    return y.expand(*batch, 1).clone()


def _skew_part(M: Tensor) -> Tensor:
    """(M - Mᵀ)^∨ = M₁₀ - M₀₁: (..., 2, 2) -> (..., 1)."""
    return (M[..., 1, 0] - M[..., 0, 1]).unsqueeze(-1)


def right_tangent_gradient(R: Tensor, G: Tensor) -> Tensor:
    """Cotangent g (..., 1) of a right perturbation R Exp(ε), from a matrix gradient G = dL/dR (..., 2, 2).

    g = <G, R J> = <RᵀG, J>, i.e. g = (M - Mᵀ)^∨ = M₁₀ - M₀₁ with M = RᵀG.
    """
    _V.check_lie_pair(R, "so2.right_tangent_gradient R", (2, 2), G, "so2.right_tangent_gradient G", (2, 2))
    return _skew_part(R.transpose(-1, -2) @ G)


def left_tangent_gradient(R: Tensor, G: Tensor) -> Tensor:
    """Cotangent g (..., 1) of a left perturbation Exp(δ) R: g = (M - Mᵀ)^∨ with M = G Rᵀ.

    Equal to :func:`right_tangent_gradient` (Exp(δ) R = R Exp(δ) in SO(2)); computed as its own
    formula so that either serves as a check of the other.
    """
    _V.check_lie_pair(R, "so2.left_tangent_gradient R", (2, 2), G, "so2.left_tangent_gradient G", (2, 2))
    return _skew_part(G @ R.transpose(-1, -2))


def tangential_matrix_gradient(R: Tensor, g: Tensor) -> Tensor:
    """The tangential matrix gradient ½ g^ R (..., 2, 2) whose left-tangent cotangent is g (..., 1).

    Tangent vectors at R are a J R; since <J R, J R> = 2, G = ½ g J R is the unique one with
    <G, J R> = g, so chaining it through any on-manifold parameterization of R (e.g.
    R = Exp(δ) R̄) gives the exact gradient.
    """
    _V.check_lie_pair(R, "so2.tangential_matrix_gradient R", (2, 2), g, "so2.tangential_matrix_gradient g", (1,))
    return 0.5 * _hat(g) @ R


def normalize(R: Tensor) -> Tensor:
    """Re-orthonormalize nearly-rotation matrices (..., 2, 2): the nearest rotation, as :func:`project`.

    Exact to rounding for inputs that are rotations up to rounding drift (e.g. after many
    compositions). In SO(2) the nearest rotation has a closed form, so unlike SO(3) there is no
    cheaper drift-only variant.
    """
    _V.check_lie_tensor(R, "so2.normalize input", (2, 2))
    return _project(R)
