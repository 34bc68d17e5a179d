"""Cumulative B-splines on SE(3), coupled rotation and translation (paper 000 §5, eq. 34 and 41)."""

from __future__ import annotations

from torch import Tensor

from .. import _validation as V
from ..lie import se3
from ._lie_group import LieGroupSpline, MatrixLieGroup

SE3_GROUP = MatrixLieGroup(
    name="SE3",
    matrix_size=4,
    tangent_dim=6,
    exp=se3.exp,
    log=se3.log,
    inverse=se3.inverse,
    hat=se3.hat,
    vee=se3.vee,
    inverse_adjoint_apply=se3.inverse_adjoint_apply,
    bracket=se3.bracket,  # ad_a b
    check=V.check_transforms,
)


class SE3Spline(LieGroupSpline):
    """A batch of cumulative B-splines of order k on SE(3) (coupled: one spline in the group).

    T(u) = T_i Π_j Exp(λ_j(u) d_j), d_j ∈ R⁶ ordered [v, ω]. Velocity is the body twist
    ξ = [v, ω] with Ṫ = T ξ^ (per second), acceleration dξ/dt, jerk d²ξ/dt².

    Args:
        knots: (*B, N, 4, 4) homogeneous transforms [[R, p], [0, 1]], N ≥ order.
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
    """

    group = SE3_GROUP

    def __init__(self, knots: Tensor, order: int = 4, dt: float = 1.0, t0: float = 0.0) -> None:
        super().__init__(knots, order, dt, t0)
