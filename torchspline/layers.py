"""A spline as a differentiable layer: knot tangents predicted by a network → continuous motion.

A network outputs one tangent vector per knot; :class:`SplineLayer` maps them onto the manifold
(Exp on SO(3)/SE(3), the rotation part of SO(3)×R³; identity on R^d) and evaluates the spline at
arbitrary query times. The spline is built with ``trainable=False`` around the mapped knots, so the
layer holds no parameters of its own, and gradients flow from the evaluated poses and velocities
through the spline's analytic backward (one ``SplineEvaluate`` node) and through Exp back to the
network.

    layer = ts.SplineLayer("so3xr3", num_knots=8, order=4, dt=0.2)
    tangents = net(x).view(B, 8, layer.tangent_dim)      # (B, N, D)
    out = layer(tangents, t, derivatives=1)              # t: (M,) or (B, M)
    out.value, out.velocity                              # (B, M, 4, 4), (B, M, 6)
"""

from __future__ import annotations

from torch import Tensor, nn

from . import _validation as V
from .lie import se3, so3
from .splines import RdSpline, SE3Spline, SO3Spline, SO3xR3Spline, SplineEvaluation, UniformSpline

GROUPS = ("rd", "so3", "se3", "so3xr3")


class SplineLayer(nn.Module):
    """Knot tangents (*B, N, D) → a uniform B-spline of order k evaluated at query times.

    Tangent layout per group (D):

    - ``"so3"`` (3): φ_n, knot R_n = Exp(φ_n).
    - ``"se3"`` (6): ξ_n = [v, ω], knot T_n = Exp(ξ_n) (coupled SE(3) spline).
    - ``"so3xr3"`` (6): [p_n, φ_n], knots R_n = Exp(φ_n), positions p_n (translation first, the
      tangent order of :class:`~torchspline.SO3xR3Spline`).
    - ``"rd"`` (d, given by ``dim``): the knots themselves.

    Exp covers rotations up to π from the identity, so predict motion relative to a nearby
    reference frame (e.g. the pose at the start of a window), where knots stay well inside that.

    Args:
        group: one of ``"rd"``, ``"so3"``, ``"se3"``, ``"so3xr3"``.
        num_knots: N ≥ order, the number of knots the network predicts.
        order: k ≥ 2. dt: knot spacing (s). t0: time of knot 0 (s).
        dim: d for ``"rd"`` (ignored otherwise).

    The valid query times are [t0, t_max] with ``t_max = t0 + (N - k + 1)·dt``.
    """

    def __init__(self, group: str, num_knots: int, order: int = 4, dt: float = 1.0, t0: float = 0.0,
                 dim: int | None = None) -> None:
        super().__init__()
        if group not in GROUPS:
            raise ValueError(f"group must be one of {GROUPS}, got {group!r}")
        if group == "rd" and (not isinstance(dim, int) or dim < 1):
            raise ValueError(f"group 'rd' needs dim = d ≥ 1, got {dim!r}")
        self.group = group
        self.order = V.check_order(order)
        self.dt, self.t0 = V.check_time_parameters(dt, t0)
        if not isinstance(num_knots, int) or num_knots < self.order:
            raise ValueError(f"num_knots must be an int ≥ order = {self.order}, got {num_knots!r}")
        self.num_knots = num_knots
        self.tangent_dim = {"so3": 3, "se3": 6, "so3xr3": 6}.get(group, dim)

    @property
    def t_max(self) -> float:
        """The end of the valid time range (s)."""
        return self.t0 + (self.num_knots - self.order + 1) * self.dt

    def extra_repr(self) -> str:
        return (f"group={self.group!r}, num_knots={self.num_knots}, order={self.order}, dt={self.dt}, "
                f"t0={self.t0}, tangent_dim={self.tangent_dim}")

    def spline(self, tangents: Tensor) -> UniformSpline:
        """The spline whose knots are the tangents (*B, N, D) mapped onto the manifold."""
        tangents = V.check_tensor(tangents, "tangents")
        expected = (self.num_knots, self.tangent_dim)
        if tangents.ndim < 2 or tuple(tangents.shape[-2:]) != expected:
            raise ValueError(
                f"tangents must have shape (*B, {expected[0]}, {expected[1]}) for group {self.group!r} "
                f"with num_knots={self.num_knots}, got {tuple(tangents.shape)}"
            )
        V.check_finite(tangents.detach(), "tangents")
        args = dict(order=self.order, dt=self.dt, t0=self.t0, trainable=False)
        if self.group == "rd":
            return RdSpline(tangents, **args)
        if self.group == "so3":
            return SO3Spline(so3.exp(tangents), **args)
        if self.group == "se3":
            return SE3Spline(se3.exp(tangents), **args)
        return SO3xR3Spline(so3.exp(tangents[..., 3:]), tangents[..., :3], **args)

    def forward(self, tangents: Tensor, t: Tensor, derivatives: int = 1) -> SplineEvaluation:
        """Evaluate at times t: (M,) shared, or (*B, M) per trajectory; see ``UniformSpline.evaluate``."""
        return self.spline(tangents).evaluate(t, derivatives)
