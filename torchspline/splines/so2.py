"""Cumulative B-splines on SO(2), planar rotations (the SO(3) construction of Sommer et al.,
CVPR 2020, on the abelian group of 2×2 rotations): the kind and the spline.

SO(2) is commutative, so Adj = 1 and all brackets vanish: the recursions reduce to the angle
θ(u) = θ_i + Σ_j λ_j(u) d_j blended like an R¹ spline of the unwrapped angle (the tests check this).
"""

from __future__ import annotations

from ..lie import component_major, so2
from ._lie_group import LieGroupKind, LieGroupSpline, MatrixLieGroup
from .kind import register_kind

__all__ = ["SO2Kind", "SO2", "SO2Spline"]

SO2_GROUP = MatrixLieGroup.from_modules(so2, component_major.so2, "SO2", matrix_size=2, tangent_dim=1, check=so2.check_rotations)


class SO2Kind(LieGroupKind):
    """SO(2): 2×2 rotation matrices (body → world), velocity the rate dθ/dt (…, 1)."""

    name = "so2"
    group = SO2_GROUP
    rotation_group = so2
    rotation_slice = slice(0, 1)

    def make_spline(self, knots, order=4, dt=1.0, t0=0.0, trainable=None):
        return SO2Spline(knots, order, dt, t0, trainable)

    def rotation(self, value):
        return value


SO2 = SO2Kind()


def _so2_kind(dim: int | None = None) -> SO2Kind:
    """The registry's factory: one shared SO2 (``dim`` is ignored)."""
    return SO2


register_kind("so2", _so2_kind)


class SO2Spline(LieGroupSpline):
    """A batch of cumulative B-splines of order k on SO(2).

    R(u) = R_i Π_j Exp(λ_j(u) d_j) with d_j = Log(R_{i+j-1}ᵀ R_{i+j}) ∈ (−π, π]. Velocity is the
    rotation rate ω = dθ/dt (*B, M, 1) (Ṙ = R ω^), acceleration and jerk its derivatives.

    Args:
        knots: (*B, N, 2, 2) rotation matrices, N ≥ order (orthonormal with det +1 within
            ``manifold_tolerance(dtype)``). May carry an autograd graph.
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
        trainable: (default: unless the knots require grad) add the tangent-space parameter
            ``delta`` (*B, N, 1), knots = Exp(δ)·R̄.
    """

    kind = SO2
