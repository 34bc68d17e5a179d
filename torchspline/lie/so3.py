"""SO(3): rotation matrices, body → world.

Storage: (..., 3, 3) rotation matrices; tangent vectors φ are (..., 3) axis-angle with θ = |φ|.
Quaternions are Hamilton, ordered (w, x, y, z) like pytorch-kinematics. Every function is batched
over arbitrary leading dimensions, works in float32 and float64 on any device, and is
differentiable with finite gradients at θ = 0 and θ = π (see ``_series`` for the branching).

Formulas (Barfoot, *State Estimation for Robotics*, §7.1; Sola et al. 2018):

    Exp(φ)   = I + (sin θ/θ) φ^ + ((1 - cos θ)/θ²) φ^²
    J_l(φ)   = I + ((1 - cos θ)/θ²) φ^ + ((θ - sin θ)/θ³) φ^²,   J_r(φ) = J_l(-φ)
    J_l⁻¹(φ) = I - ½ φ^ + (1/θ² - cot(θ/2)/(2θ)) φ^²,           J_r⁻¹(φ) = J_l⁻¹(-φ)
    Adj_R    = R
"""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _validation as _V
from . import _series


def check_trailing(x: Tensor, shape: tuple[int, ...], what: str) -> None:
    """Raise ValueError unless x has the trailing shape ``shape`` (cheap: no data is read)."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{what} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < len(shape) or tuple(x.shape[x.ndim - len(shape) :]) != shape:
        expected = "(..., " + ", ".join(map(str, shape)) + ")"
        raise ValueError(f"{what} must have shape {expected}, got {tuple(x.shape)}")


def cross(a: Tensor, b: Tensor, dim: int = -1) -> Tensor:
    """a × b over the last dimension, broadcasting leading dimensions (torch.linalg.cross needs equal ndim)."""
    a, b = torch.broadcast_tensors(a, b)
    return torch.linalg.cross(a, b, dim=dim)


def hat(phi: Tensor) -> Tensor:
    """φ^: (..., 3) -> (..., 3, 3) skew-symmetric matrix with φ^ a = φ × a."""
    _V.check_lie_tensor(phi, "so3.hat input", (3,))
    return _hat(phi)


def _hat(phi: Tensor) -> Tensor:
    x, y, z = phi.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), dim=-1).unflatten(-1, (3, 3))


def vee(W: Tensor) -> Tensor:
    """W^∨: (..., 3, 3) -> (..., 3), the inverse of :func:`hat` (reads the lower off-diagonal entries)."""
    _V.check_lie_tensor(W, "so3.vee input", (3, 3))
    return _vee(W)


def _vee(W: Tensor) -> Tensor:
    return torch.stack((W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]), dim=-1)


def _compose(a: Tensor, b: Tensor, phi: Tensor, theta2: Tensor) -> Tensor:
    """I + a φ^ + b (φ^)² for per-element scalars a, b of shape (...), entry by entry.

    With (φ^)² = φφᵀ - θ² I the nine entries are c δ_ij + b φ_i φ_j ± a φ_k (c = 1 - b θ²), which
    costs a few ops on (...)-shaped tensors instead of several broadcasts over (..., 3, 3).
    """
    # Contiguous components: elementwise ops on the stride-3 views of phi[..., i] are several times slower.
    x, y, z = phi.movedim(-1, 0).contiguous().unbind(0)
    c = 1 - b * theta2
    bx, by, bz = b * x, b * y, b * z
    bxy, bxz, byz = bx * y, bx * z, by * z
    ax, ay, az = a * x, a * y, a * z
    entries = (
        c + bx * x, bxy - az, bxz + ay,
        bxy + az, c + by * y, byz - ax,
        bxz - ay, byz + ax, c + bz * z,
    )  # fmt: skip
    return torch.stack(entries, dim=-1).unflatten(-1, (3, 3))


def exp(phi: Tensor) -> Tensor:
    """Exp(φ): (..., 3) -> (..., 3, 3), Rodrigues' formula."""
    _V.check_lie_tensor(phi, "so3.exp input", (3,))
    return _exp(phi)


def _exp(phi: Tensor) -> Tensor:
    theta2 = (phi * phi).sum(-1)
    return _compose(_series.sinc(theta2), _series.one_minus_cos(theta2), phi, theta2)


def log(R: Tensor) -> Tensor:
    """Log(R): (..., 3, 3) -> (..., 3), with the angle θ in [0, π].

    Computed through the unit quaternion (Shepperd's method picks the best-conditioned of four
    extractions), then φ = 2 atan2(|v|, w) · v/|v| with w ≥ 0. Unlike the trace formula
    θ = acos((tr R - 1)/2), this keeps full precision near θ = 0 and θ = π (the pytorch3d
    ``so3_log_map`` failure, pytorch3d#188/#262). At exactly θ = π the sign of φ is that of the
    extracted quaternion's vector part: Log is discontinuous there and both signs are correct.
    """
    _V.check_lie_tensor(R, "so3.log input", (3, 3))
    return _log(R)


def _log(R: Tensor) -> Tensor:
    return _log_from_quaternion(_to_quaternion(R))


def log_from_quaternion(q: Tensor) -> Tensor:
    """Log of the rotation of a unit quaternion (..., 4) (w, x, y, z) -> (..., 3), θ in [0, π]."""
    _V.check_lie_tensor(q, "so3.log_from_quaternion input", (4,))
    return _log_from_quaternion(q)


def _log_from_quaternion(q: Tensor) -> Tensor:
    w = q[..., 0]
    v = q[..., 1:]
    # q and -q are the same rotation; w ≥ 0 selects θ = 2 atan2(|v|, w) ∈ [0, π].
    sign = torch.where(w < 0, -torch.ones_like(w), torch.ones_like(w))
    w = w * sign
    v = v * sign[..., None]
    n2 = (v * v).sum(-1)
    # atan2(|v|, w)/|v| is accurate for any |v| > 0; only |v| → 0 (0/0) needs the series
    # 2 atan(x)/(x w) with x = |v|/w, whose 5 terms are exact to x¹⁰/11 < 1e-30 for x < 1e-3.
    small = n2 < 1e-6
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    w_safe = torch.where(small, w, torch.ones_like(w))
    series = 2.0 / w_safe * _series.horner(n2 / (w_safe * w_safe), _series.ATAN)
    closed = 2.0 * torch.atan2(n, w) / n
    factor = torch.where(small, series, closed)
    return factor[..., None] * v


def inverse(R: Tensor) -> Tensor:
    """R⁻¹ = Rᵀ: (..., 3, 3) -> (..., 3, 3)."""
    _V.check_lie_tensor(R, "so3.inverse input", (3, 3))
    return R.transpose(-1, -2)


def adjoint(R: Tensor) -> Tensor:
    """Adj_R = R: (..., 3, 3) -> (..., 3, 3), so that R Exp(v) = Exp(R v) R."""
    _V.check_lie_tensor(R, "so3.adjoint input", (3, 3))
    return R.clone()


def inverse_adjoint_apply(R: Tensor, v: Tensor) -> Tensor:
    """Adj_{R⁻¹} v = Rᵀ v: (..., 3, 3), (..., 3) -> (..., 3)."""
    _V.check_lie_pair(R, "so3.inverse_adjoint_apply R", (3, 3), v, "so3.inverse_adjoint_apply v", (3,))
    return (R.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1)


def bracket(a: Tensor, b: Tensor) -> Tensor:
    """Lie bracket [a^, b^]^∨ = a × b: (..., 3), (..., 3) -> (..., 3) (Sommer et al., CVPR 2020, eq. 7)."""
    _V.check_lie_pair(a, "so3.bracket a", (3,), b, "so3.bracket b", (3,))
    return cross(a, b, dim=-1)


def left_jacobian(phi: Tensor) -> Tensor:
    """J_l(φ): (..., 3) -> (..., 3, 3); Exp(φ + δ) ≈ Exp(J_l(φ) δ) Exp(φ)."""
    _V.check_lie_tensor(phi, "so3.left_jacobian input", (3,))
    return _left_jacobian(phi)


def _left_jacobian(phi: Tensor) -> Tensor:
    theta2 = (phi * phi).sum(-1)
    return _compose(_series.one_minus_cos(theta2), _series.theta_minus_sin(theta2), phi, theta2)


def right_jacobian(phi: Tensor) -> Tensor:
    """J_r(φ) = J_l(-φ): (..., 3) -> (..., 3, 3); Exp(φ + δ) ≈ Exp(φ) Exp(J_r(φ) δ) (Sommer et al., CVPR 2020, eq. 10)."""
    _V.check_lie_tensor(phi, "so3.right_jacobian input", (3,))
    return _left_jacobian(-phi)


def left_jacobian_inv(phi: Tensor) -> Tensor:
    """J_l⁻¹(φ): (..., 3) -> (..., 3, 3); regular for θ < 2π, including θ = π."""
    _V.check_lie_tensor(phi, "so3.left_jacobian_inv input", (3,))
    return _left_jacobian_inv(phi)


def _left_jacobian_inv(phi: Tensor) -> Tensor:
    theta2 = (phi * phi).sum(-1)
    half = torch.full_like(theta2, -0.5)
    return _compose(half, _series.jr_inv_coefficient(theta2), phi, theta2)


def right_jacobian_inv(phi: Tensor) -> Tensor:
    """J_r⁻¹(φ) = J_l⁻¹(-φ): (..., 3) -> (..., 3, 3); Log(Exp(φ) Exp(δ)) ≈ φ + J_r⁻¹(φ) δ (eq. 9)."""
    _V.check_lie_tensor(phi, "so3.right_jacobian_inv input", (3,))
    return _left_jacobian_inv(-phi)


def from_quaternion(q: Tensor) -> Tensor:
    """Rotation matrix of a quaternion (..., 4) (w, x, y, z) -> (..., 3, 3); q is normalized first
    (so it must be nonzero)."""
    _V.check_lie_tensor(q, "so3.from_quaternion input", (4,))
    return _from_quaternion(q)


def _from_quaternion(q: Tensor) -> Tensor:
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    entries = (
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    )  # fmt: skip
    return torch.stack(entries, dim=-1).unflatten(-1, (3, 3))


def to_quaternion(R: Tensor) -> Tensor:
    """Unit quaternion (..., 4) (w, x, y, z) with w ≥ 0 of rotation matrices (..., 3, 3).

    Shepperd's method: of the four algebraically equivalent extractions, use the one whose
    square root has the largest argument (that argument is always ≥ 1, so the division is
    well conditioned). The unused candidates see the safe argument 1 and stay finite, so their
    first and second derivatives are exactly zero rather than NaN.
    """
    _V.check_lie_tensor(R, "so3.to_quaternion input", (3, 3))
    return _to_quaternion(R)


def _to_quaternion(R: Tensor) -> Tensor:
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    r01, r02, r10 = R[..., 0, 1], R[..., 0, 2], R[..., 1, 0]
    r12, r20, r21 = R[..., 1, 2], R[..., 2, 0], R[..., 2, 1]
    # 4·(w², x², y², z²) up to the common factor; their sum is 4.
    args = torch.stack((1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22), dim=-1)
    best = args.argmax(dim=-1, keepdim=True)  # (..., 1)
    # Safe value 1 for the three unused candidates: their arguments may be 0, and even a clamp to
    # a tiny positive number would make the second derivative of 1/root overflow (NaN Hessians).
    chosen = torch.zeros_like(args, dtype=torch.bool).scatter_(-1, best, True)
    roots = torch.sqrt(torch.where(chosen, args, torch.ones_like(args))) * 0.5  # (..., 4)
    inv4 = 0.25 / roots
    s_x, s_y, s_z = r21 - r12, r02 - r20, r10 - r01  # 4w·(x, y, z)
    a_xy, a_xz, a_yz = r01 + r10, r02 + r20, r12 + r21  # 4·(xy, xz, yz)
    rw, rx, ry, rz = roots.unbind(-1)
    iw, ix, iy, iz = inv4.unbind(-1)
    candidates = torch.stack(
        (
            torch.stack((rw, s_x * iw, s_y * iw, s_z * iw), dim=-1),
            torch.stack((s_x * ix, rx, a_xy * ix, a_xz * ix), dim=-1),
            torch.stack((s_y * iy, a_xy * iy, ry, a_yz * iy), dim=-1),
            torch.stack((s_z * iz, a_xz * iz, a_yz * iz, rz), dim=-1),
        ),
        dim=-2,
    )  # (..., 4 candidates, 4 components)
    q = torch.take_along_dim(candidates, best[..., None].expand(*best.shape, 4), dim=-2).squeeze(-2)
    q = torch.where(q[..., :1] < 0, -q, q)
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


def project(M: Tensor) -> Tensor:
    """Nearest rotation (Frobenius) to each (..., 3, 3) matrix, via SVD; use it to clean noisy data.

    A matrix with a NaN/Inf entry gives an all-NaN result (the other matrices are unaffected)."""
    _V.check_lie_tensor(M, "so3.project input", (3, 3))
    # LAPACK refuses non-finite input for the whole batch: decompose I in their place (no host sync).
    finite = torch.isfinite(M).flatten(-2).all(-1)[..., None, None]
    eye = torch.eye(3, dtype=M.dtype, device=M.device)
    U, _, Vh = torch.linalg.svd(torch.where(finite, M, eye))
    det = torch.linalg.det(U @ Vh)
    ones = torch.ones_like(det)
    S = torch.diag_embed(torch.stack((ones, ones, det), dim=-1))
    return torch.where(finite, U @ S @ Vh, torch.full_like(eye, float("nan")))


# ---- operations for analytic backward passes (left-perturbation convention) -----------------


def inverse_adjoint_transpose_apply(R: Tensor, g: Tensor) -> Tensor:
    """Adj_{R⁻¹}ᵀ g = R g: (..., 3, 3), (..., 3) -> (..., 3) (pulls a cotangent back through Adj_{R⁻¹})."""
    _V.check_lie_pair(R, "so3.inverse_adjoint_transpose_apply R", (3, 3), g, "so3.inverse_adjoint_transpose_apply g", (3,))
    return (R @ g.unsqueeze(-1)).squeeze(-1)


def ad_transpose_apply(v: Tensor, g: Tensor) -> Tensor:
    """ad_vᵀ g = (v^)ᵀ g = g × v: (..., 3), (..., 3) -> (..., 3)."""
    _V.check_lie_pair(v, "so3.ad_transpose_apply v", (3,), g, "so3.ad_transpose_apply g", (3,))
    return cross(g, v, dim=-1)


def _compose_apply(a: Tensor, b: Tensor, phi: Tensor, y: Tensor) -> Tensor:
    """(I + a φ^ + b φ^²) y without forming the matrix."""
    phi_y = cross(phi, y, dim=-1)
    return y + a.unsqueeze(-1) * phi_y + b.unsqueeze(-1) * cross(phi, phi_y, dim=-1)


def right_jacobian_transpose_apply(phi: Tensor, y: Tensor) -> Tensor:
    """J_r(φ)ᵀ y = J_l(φ) y: (..., 3), (..., 3) -> (..., 3)."""
    _V.check_lie_pair(phi, "so3.right_jacobian_transpose_apply phi", (3,), y, "so3.right_jacobian_transpose_apply y", (3,))
    return _right_jacobian_transpose_apply(phi, y)


def _right_jacobian_transpose_apply(phi: Tensor, y: Tensor) -> Tensor:
    theta2 = (phi * phi).sum(-1)
    return _compose_apply(_series.one_minus_cos(theta2), _series.theta_minus_sin(theta2), phi, y)


def right_jacobian_inv_transpose_apply(phi: Tensor, y: Tensor) -> Tensor:
    """J_r⁻¹(φ)ᵀ y = J_l⁻¹(φ) y: (..., 3), (..., 3) -> (..., 3)."""
    _V.check_lie_pair(
        phi, "so3.right_jacobian_inv_transpose_apply phi", (3,), y, "so3.right_jacobian_inv_transpose_apply y", (3,)
    )
    return _right_jacobian_inv_transpose_apply(phi, y)


def _right_jacobian_inv_transpose_apply(phi: Tensor, y: Tensor) -> Tensor:
    theta2 = (phi * phi).sum(-1)
    return _compose_apply(torch.full_like(theta2, -0.5), _series.jr_inv_coefficient(theta2), phi, y)


def right_tangent_gradient(R: Tensor, G: Tensor) -> Tensor:
    """Cotangent g (..., 3) of a right perturbation R Exp(ε), from a matrix gradient G = dL/dR (..., 3, 3).

    g_a = <G, R ê_a> = <RᵀG, ê_a>, i.e. g = (M - Mᵀ)^∨ with M = RᵀG.
    """
    _V.check_lie_pair(R, "so3.right_tangent_gradient R", (3, 3), G, "so3.right_tangent_gradient G", (3, 3))
    M = R.transpose(-1, -2) @ G
    return _vee(M - M.transpose(-1, -2))


def left_tangent_gradient(R: Tensor, G: Tensor) -> Tensor:
    """Cotangent g (..., 3) of a left perturbation Exp(δ) R: g = (M - Mᵀ)^∨ with M = G Rᵀ."""
    _V.check_lie_pair(R, "so3.left_tangent_gradient R", (3, 3), G, "so3.left_tangent_gradient G", (3, 3))
    M = G @ R.transpose(-1, -2)
    return _vee(M - M.transpose(-1, -2))


def tangential_matrix_gradient(R: Tensor, g: Tensor) -> Tensor:
    """The tangential matrix gradient ½ g^ R (..., 3, 3) whose left-tangent cotangent is g (..., 3).

    It is the unique G in the tangent space at R with <G, ê_a R> = g_a, so chaining it through any
    on-manifold parameterization of R (e.g. R = Exp(δ) R̄) gives the exact gradient.
    """
    _V.check_lie_pair(R, "so3.tangential_matrix_gradient R", (3, 3), g, "so3.tangential_matrix_gradient g", (3,))
    return 0.5 * _hat(g) @ R


def normalize(R: Tensor) -> Tensor:
    """Re-orthonormalize nearly-rotation matrices (..., 3, 3) through the unit quaternion.

    Exact to rounding for inputs that are rotations up to rounding drift (e.g. after many
    compositions); use :func:`project` for matrices that are far from SO(3).
    """
    _V.check_lie_tensor(R, "so3.normalize input", (3, 3))
    return _normalize(R)


def _normalize(R: Tensor) -> Tensor:
    return _from_quaternion(_to_quaternion(R))
