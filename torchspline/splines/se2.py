"""Cumulative B-splines on SE(2), coupled planar rotation and translation (the SE(3) construction
of Sommer et al., CVPR 2020, §5, in the plane), for planar robots and vehicles: the kind and the
spline."""

from __future__ import annotations

from ..lie import component_major, se2, so2
from ._lie_group import LieGroupSpline, MatrixLieGroup, RigidMotionKind
from .kind import register_kind

__all__ = ["SE2Kind", "SE2", "SE2Spline"]

SE2_GROUP = MatrixLieGroup.from_modules(se2, component_major.se2, "SE2", matrix_size=3, tangent_dim=3, check=se2.check_transforms)


class SE2Kind(RigidMotionKind):
    """SE(2): [[R, p], [0, 1]] (3×3), velocity the body twist [v_x, v_y, ω] (ṗ = R v)."""

    name = "se2"
    group = SE2_GROUP

    def __init__(self) -> None:
        super().__init__(so2)

    def make_spline(self, knots, order=4, dt=1.0, t0=0.0, trainable=None):
        return SE2Spline(knots, order, dt, t0, trainable)


SE2 = SE2Kind()


def _se2_kind(dim: int | None = None) -> SE2Kind:
    """The registry's factory: one shared SE2 (``dim`` is ignored)."""
    return SE2


register_kind("se2", _se2_kind)


class SE2Spline(LieGroupSpline):
    """A batch of cumulative B-splines of order k on SE(2) (coupled: one spline in the group).

    T(u) = T_i Π_j Exp(λ_j(u) d_j), d_j ∈ R³ ordered [v_x, v_y, ω]. Velocity is the body twist
    ξ = [v_x, v_y, ω] with Ṫ = T ξ^ (per second), acceleration dξ/dt, jerk d²ξ/dt², each (*B, M, 3).

    Args:
        knots: (*B, N, 3, 3) planar transforms [[R, p], [0, 0, 1]], N ≥ order. May carry an
            autograd graph; gradients reach it as tangential matrices.
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
        trainable: (default: unless the knots require grad) add the tangent-space parameter
            ``delta`` (*B, N, 3) [v_x, v_y, ω], knots = Exp(δ)·T̄.
    """

    kind = SE2
