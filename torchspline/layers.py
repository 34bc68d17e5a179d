"""A spline as a differentiable layer: knot tangents predicted by a network → continuous motion.

A network outputs one tangent vector per knot; :class:`SplineLayer` maps them onto the manifold
(Exp on SO(3)/SE(3), the rotation part of SO(3)×R³; identity on R^d) and evaluates the spline at
arbitrary query times. The spline is built with ``trainable=False`` around the mapped knots, so the
layer holds no parameters of its own, and gradients flow from the evaluated poses and velocities
through the spline's analytic backward (one ``SplineEvaluate`` node) and through Exp (one native
node on CPU, :meth:`~torchspline.splines.SplineKind.spline_from_tangents`) back to the network.

    layer = ts.SplineLayer("so3xr3", num_knots=8, order=4, dt=0.2)
    tangents = net(x).view(B, 8, layer.tangent_dim)      # (B, N, D)
    out = layer(tangents, t, derivatives=1)              # t: (M,) or (B, M)
    out.value, out.velocity                              # (B, M, 4, 4), (B, M, 6)
"""

from __future__ import annotations

from torch import Tensor, nn

from . import _validation as V
from .splines import SplineEvaluation, SplineKind, TimeGrid, UniformSpline, kind_by_name, kind_names
from .splines.grid import OnTimeGrid


class SplineLayer(OnTimeGrid, nn.Module):
    """Knot tangents (*B, N, D) → a uniform B-spline of order k evaluated at query times.

    Tangent layout per group (D), from the kind's ``from_tangents``:

    - ``"so3"`` (3): φ_n, knot R_n = Exp(φ_n); ``"so2"`` (1): θ_n, knot Exp(θ_n).
    - ``"se3"`` (6): ξ_n = [v, ω], knot T_n = Exp(ξ_n) (coupled SE(3) spline); ``"se2"`` (3):
      [v_x, v_y, ω], knot Exp(ξ_n).
    - ``"so3xr3"`` (6): [p_n, φ_n], knots R_n = Exp(φ_n), positions p_n (translation first, the
      tangent order of :class:`~torchspline.SO3xR3Spline`).
    - ``"rd"`` (d, given by ``dim``): the knots themselves.

    Exp covers rotations up to π from the identity, so predict motion relative to a nearby
    reference frame (e.g. the pose at the start of a window), where knots stay well inside that.

    Args:
        group: a registered kind name (``"rd"``, ``"so3"``, ``"se3"``, ``"so3xr3"``, ``"se2"``,
            ``"so2"``) or a :class:`~torchspline.splines.SplineKind`.
        num_knots: N ≥ order, the number of knots the network predicts.
        order: k ≥ 2. dt: knot spacing (s). t0: time of knot 0 (s).
        dim: d for ``"rd"`` (ignored otherwise).

    The valid query times are [t0, t_max] with ``t_max = t0 + (N - k + 1)·dt``.
    """

    def __init__(
        self, group: str, num_knots: int, order: int = 4, dt: float = 1.0, t0: float = 0.0, dim: int | None = None
    ) -> None:
        super().__init__()
        if not isinstance(group, SplineKind) and (not isinstance(group, str) or group not in kind_names()):
            raise ValueError(f"group must be one of {kind_names()} (or a SplineKind), got {group!r}")
        try:
            self.kind: SplineKind = kind_by_name(group, dim)
        except ValueError as error:  # R^d without a valid d
            raise ValueError(f"group {group!r} needs dim = d ≥ 1: {error}") from None
        self.group = self.kind.name
        order = V.check_order(order)
        if isinstance(num_knots, bool) or not isinstance(num_knots, int) or num_knots < order:
            raise ValueError(f"num_knots must be an int ≥ order = {order}, got {num_knots!r}")
        self.grid = TimeGrid(order, dt, t0, num_knots)
        self.tangent_dim = self.kind.tangent_dim

    def extra_repr(self) -> str:
        return (
            f"group={self.group!r}, num_knots={self.num_knots}, order={self.order}, dt={self.dt}, "
            f"t0={self.t0}, tangent_dim={self.tangent_dim}"
        )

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
        return self.kind.spline_from_tangents(tangents, self.order, self.dt, self.t0)

    def forward(self, tangents: Tensor, t: Tensor, derivatives: int = 1) -> SplineEvaluation:
        """Evaluate at times t: (M,) shared, or (*B, M) per trajectory; see ``UniformSpline.evaluate``."""
        return self.spline(tangents).evaluate(t, derivatives)
