"""Cumulative B-splines on SO(3) (paper 000 §5, SO(3) forms eq. 38 and 46)."""

from __future__ import annotations

from torch import Tensor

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
    inverse_adjoint_apply=so3.inverse_adjoint_apply,  # Adj_{A⁻¹} ω = Aᵀ ω
    bracket=so3.bracket,  # [a, b] = a × b
    check=V.check_rotations,
)


class SO3Spline(LieGroupSpline):
    """A batch of cumulative B-splines of order k on SO(3).

    R(u) = R_i Π_j Exp(λ_j(u) d_j). Velocity is the body angular velocity ω (Ṙ = R ω^, rad/s),
    acceleration dω/dt and jerk d²ω/dt², all in the body frame.

    Args:
        knots: (*B, N, 3, 3) rotation matrices (body → world), N ≥ order; checked to be
            orthonormal with det +1 within ``manifold_tolerance(dtype)``.
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
    """

    group = SO3_GROUP

    def __init__(self, knots: Tensor, order: int = 4, dt: float = 1.0, t0: float = 0.0) -> None:
        super().__init__(knots, order, dt, t0)
