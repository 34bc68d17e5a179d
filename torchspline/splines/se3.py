"""Cumulative B-splines on SE(3), coupled rotation and translation (paper 000 §5, eq. 34 and 41)."""

from __future__ import annotations

from .. import _validation as V
from ..lie import component_major, se3
from ._lie_group import LieGroupSpline, MatrixLieGroup

SE3_GROUP = MatrixLieGroup.from_modules(
    se3, component_major.se3, "SE3", matrix_size=4, tangent_dim=6, check=V.check_transforms
)


class SE3Spline(LieGroupSpline):
    """A batch of cumulative B-splines of order k on SE(3) (coupled: one spline in the group).

    T(u) = T_i Π_j Exp(λ_j(u) d_j), d_j ∈ R⁶ ordered [v, ω]. Velocity is the body twist
    ξ = [v, ω] with Ṫ = T ξ^ (per second), acceleration dξ/dt, jerk d²ξ/dt².

    Args:
        knots: (*B, N, 4, 4) homogeneous transforms [[R, p], [0, 1]], N ≥ order. May carry an
            autograd graph; gradients reach it as tangential matrices.
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
        trainable: (default: unless the knots require grad) add the tangent-space parameter ``delta`` (*B, N, 6) [v, ω], knots = Exp(δ)·T̄.
    """

    group = SE3_GROUP
