"""Cumulative B-splines on SO(3) (paper 000 §5, SO(3) forms eq. 38 and 46; Jacobians eq. 47–61)."""

from __future__ import annotations

from .. import _validation as V
from ..lie import component_major, so3
from ._lie_group import LieGroupSpline, MatrixLieGroup

SO3_GROUP = MatrixLieGroup.from_modules(
    so3, component_major.so3, "SO3", matrix_size=3, tangent_dim=3, check=V.check_rotations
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
