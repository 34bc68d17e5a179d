"""Cumulative B-splines on SO(3) (paper 000 §5, SO(3) forms eq. 38 and 46; Jacobians eq. 47–61)."""

from __future__ import annotations

from .. import _validation as V
from ..lie import so3
from ._lie_group import LieGroupSpline, MatrixLieGroup

SO3_GROUP = MatrixLieGroup(
    name="SO3",
    matrix_size=3,
    tangent_dim=3,
    exp=so3.exp,
    log=so3.log,
    inverse=so3.inverse,
    hat=so3.hat,
    vee=so3.vee,
    adjoint=so3.adjoint,
    inverse_adjoint_apply=so3.inverse_adjoint_apply,  # Adj_{A⁻¹} ω = Aᵀ ω
    inverse_adjoint_transpose_apply=so3.inverse_adjoint_transpose_apply,  # A g
    bracket=so3.bracket,  # [a, b] = a × b
    ad_transpose_apply=so3.ad_transpose_apply,
    right_jacobian_transpose_apply=so3.right_jacobian_transpose_apply,
    right_jacobian_inv_transpose_apply=so3.right_jacobian_inv_transpose_apply,
    right_tangent_gradient=so3.right_tangent_gradient,
    tangential_matrix_gradient=so3.tangential_matrix_gradient,
    project=so3.normalize,
    check=V.check_rotations,
)


class SO3Spline(LieGroupSpline):
    """A batch of cumulative B-splines of order k on SO(3).

    R(u) = R_i Π_j Exp(λ_j(u) d_j). Velocity is the body angular velocity ω (Ṙ = R ω^, rad/s),
    acceleration dω/dt and jerk d²ω/dt², all in the body frame.

    Args:
        knots: (*B, N, 3, 3) rotation matrices (body → world), N ≥ order; checked to be
            orthonormal with det +1 within ``manifold_tolerance(dtype)``. May carry an autograd
            graph (e.g. ``so3.exp`` of a network's output); gradients reach it as tangential
            matrices ½ g^ R.
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
        trainable: (default: unless the knots require grad) add the tangent-space parameter ``delta`` (*B, N, 3), knots = Exp(δ)·R̄.
    """

    group = SO3_GROUP
