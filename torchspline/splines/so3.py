"""Cumulative B-splines on SO(3) (Sommer et al., CVPR 2020, §5: SO(3) forms eq. 38 and 46;
Jacobians eq. 47–61): the kind and the spline."""

from __future__ import annotations

from .. import _validation as V
from ..lie import component_major, so3
from ._lie_group import LieGroupKind, LieGroupSpline, MatrixLieGroup
from .kind import register_kind

SO3_GROUP = MatrixLieGroup.from_modules(so3, component_major.so3, "SO3", matrix_size=3, tangent_dim=3, check=V.check_rotations)


class SO3Kind(LieGroupKind):
    """SO(3): rotation matrices (body → world), velocity the body angular velocity ω."""

    name = "so3"
    group = SO3_GROUP
    rotation_group = so3
    rotation_slice = slice(0, 3)

    def make_spline(self, knots, order=4, dt=1.0, t0=0.0, trainable=None):
        return SO3Spline(knots, order, dt, t0, trainable)

    def rotation(self, value):
        return value


SO3 = SO3Kind()


def _so3_kind(dim: int | None = None) -> SO3Kind:
    """The registry's factory: one shared SO3 (``dim`` is ignored)."""
    return SO3


register_kind("so3", _so3_kind)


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
        trainable: (default: unless the knots require grad) add the tangent-space parameter
            ``delta`` (*B, N, 3), knots = Exp(δ)·R̄.
    """

    kind = SO3
