"""Cumulative B-splines on SE(3), coupled rotation and translation (Sommer et al., CVPR 2020, §5,
eq. 34 and 41): the kind and the spline."""

from __future__ import annotations

from .. import _validation as V
from ..lie import component_major, se3, so3
from . import _rigid_knots
from ._lie_group import LieGroupSpline, MatrixLieGroup, RigidMotionKind
from .kind import register_kind

SE3_GROUP = MatrixLieGroup.from_modules(se3, component_major.se3, "SE3", matrix_size=4, tangent_dim=6, check=V.check_transforms)


class SE3Kind(RigidMotionKind):
    """SE(3): [[R, p], [0, 1]], velocity the body twist [v, ω] (ṗ = R v).

    IMU kinematics: with ṗ = R v, p̈ = R (ω × v + v̇), so Rᵀ p̈ = ω × v + v̇ (Sommer et al. eq. 40);
    its knot Jacobian is ω^ J1_v − v^ J1_ω + J2_v and its rate ω̇ × v + ω × v̇ + v̈.
    """

    name = "se3"
    group = SE3_GROUP
    supports_accelerometer = True

    def __init__(self) -> None:
        super().__init__(so3)

    def make_spline(self, knots, order=4, dt=1.0, t0=0.0, trainable=None):
        return SE3Spline(knots, order=order, dt=dt, t0=t0, trainable=trainable)

    def body_acceleration(self, out):
        v, w = out.velocity[..., :3], out.velocity[..., 3:]
        return so3.cross(w, v) + out.acceleration[..., :3]

    def body_acceleration_jacobian(self, out, blocks):
        v, w = out.velocity[..., :3], out.velocity[..., 3:]
        J1 = blocks.velocity
        return (
            so3.hat(w).unsqueeze(-3) @ J1[..., :3, :]
            - so3.hat(v).unsqueeze(-3) @ J1[..., 3:, :]
            + blocks.acceleration[..., :3, :]
        )

    def body_acceleration_rate(self, out):
        v, w = out.velocity[..., :3], out.velocity[..., 3:]
        v_dot, w_dot = out.acceleration[..., :3], out.acceleration[..., 3:]
        return so3.cross(w_dot, v) + so3.cross(w, v_dot) + out.jerk[..., :3]


SE3 = SE3Kind()


def _se3_kind(dim: int | None = None) -> SE3Kind:
    """The registry's factory: one shared SE3 (``dim`` is ignored)."""
    return SE3


register_kind("se3", _se3_kind)


class SE3Spline(LieGroupSpline):
    """A batch of cumulative B-splines of order k on SE(3) (coupled: one spline in the group).

    T(u) = T_i Π_j Exp(λ_j(u) d_j), d_j ∈ R⁶ ordered [v, ω]. Velocity is the body twist
    ξ = [v, ω] with Ṫ = T ξ^ (per second), acceleration dξ/dt, jerk d²ξ/dt².

    Args (the same knot forms as :class:`~torchspline.SO3xR3Spline`'s):
        knots: (*B, N, 4, 4) homogeneous transforms [[R, p], [0, 1]], N ≥ order; or rotations
            (*B, N, 3, 3) with ``positions`` (*B, N, 3) as the second argument; or a
            (rotations, positions) pair. May carry an autograd graph; gradients reach it as
            tangential matrices (through R and p for the split forms).
        positions: (*B, N, 3) with rotation ``knots``, else None. (A number as the second
            positional argument is the order: ``SE3Spline(poses, 4, 0.1)``.)
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0.
        trainable: (default: unless the knots require grad) add the tangent-space parameter
            ``delta`` (*B, N, 6) [v, ω], knots = Exp(δ)·T̄.

    Raises ValueError for knots of none of the three forms (the message lists them), TypeError
    for arguments the constructor does not take.
    """

    kind = SE3

    def __init__(self, *args, **kwargs) -> None:
        knots, positions, order, dt, t0, trainable = _rigid_knots.parse("SE3Spline", "knots", args, kwargs)
        super().__init__(_rigid_knots.poses("SE3Spline", knots, positions), order, dt, t0, trainable)

    # Set through the function's __dict__ (where attribute assignment puts it): typeshed declares no
    # __signature__ on functions, and inspect.signature reads it from there.
    __init__.__dict__["__signature__"] = _rigid_knots.init_signature("knots")
