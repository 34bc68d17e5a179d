"""IMU biases that drift: a bias spline in time with a random-walk prior (Kalibr's model).

A constant bias (``bias="b_g"``, a (3,) parameter) is right for short recordings; over minutes a
gyroscope's or accelerometer's bias wanders. Kalibr (Furgale et al., IROS 2013; Rehder et al.,
ICRA 2016) models each bias as a uniform B-spline in time,

    b(t) = Σ_j w_j(t) b_j          b_j (d,): the bias knots, w_j(t) the B-spline basis weights,

and ties it down with the continuous-time random-walk prior of a bias whose derivative is white
noise of density σ_rw (imu.yaml's ``gyroscope_random_walk`` [rad/s²/√Hz],
``accelerometer_random_walk`` [m/s³/√Hz]):

    ½ ∫ |ḃ(t)|² / σ_rw² dt   over the bias spline's range.

:class:`BiasSpline` is the spline's time grid (no values: the knots are a solver parameter, held
flat, knot-major — entries j·d … j·d + d − 1 are knot j's xyz); an IMU residual takes it as
``bias_spline=`` next to ``bias="name"`` (:class:`~.residuals.GyroscopeResidual`,
:class:`~.residuals.AccelerometerResidual`). :func:`torchspline.priors.bias_random_walk_prior` is the prior as a
:class:`~.marginalization.MarginalPrior` on that parameter; :func:`bias_spline_for` a grid of
whole segments over given times.

The prior is exact, not a quadrature: ∫ |ḃ|² is a quadratic form in the knots whose matrix is
:func:`torchspline.priors.quadratic_integral_matrix` of an R^d spline on the same grid (r = 1).
That matrix is singular along the constants (a constant bias has ḃ = 0): the prior leaves the mean
bias to the measurements, as a random walk from an unknown start does.

Size: the solver's extra parameters form a dense border of the normal equations (B (N·D × E),
C (E × E)), so the bias knots cost memory and time like any E extra variables; spacings of
seconds (biases drift over minutes) keep E in the hundreds for recordings of tens of minutes.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .. import _validation as V
from .. import basis
from ..splines.grid import TimeGrid, grid_spanning


class BiasSpline:
    """The time grid of a bias spline: uniform knots t0 + j·dt, j = 0 … num_knots − 1, order k.

    Valid on [t0, t_max] with t_max = t0 + (num_knots − k + 1)·dt (the project's
    :class:`~torchspline.splines.grid.TimeGrid`); at time t the k knots start … start + k − 1 of
    the segment holding t contribute, with the uniform B-spline basis weights
    (:func:`torchspline.basis.weights`).

    Args:
        t0: time of knot 0 [s], on the sensor's clock (the measurement stamps').
        dt: knot spacing [s], > 0.
        num_knots: N ≥ order.
        order: k ≥ 2 (4: cubic, Kalibr's choice).

    The bias values live in a solver parameter of shape (N·d,), knot-major: ``b.view(N, d)[j]`` is
    knot j.
    """

    def __init__(self, t0: float, dt: float, num_knots: int, order: int = 4) -> None:
        num_knots = V.check_int(num_knots, "num_knots", 2)
        order = V.check_order(order)
        if num_knots < order:
            raise ValueError(f"a bias spline of order {order} needs at least {order} knots, got num_knots = {num_knots}")
        self.grid = TimeGrid(order, dt, t0, num_knots)

    @property
    def t0(self) -> float:
        """Start of the valid range [s] (time of knot 0)."""
        return self.grid.t0

    @property
    def dt(self) -> float:
        """Knot spacing [s]."""
        return self.grid.dt

    @property
    def t_max(self) -> float:
        """End of the valid range [s]."""
        return self.grid.t_max

    @property
    def order(self) -> int:
        """k: the number of knots that contribute at any time."""
        return self.grid.order

    @property
    def num_knots(self) -> int:
        """N: the number of bias knots."""
        return self.grid.num_knots

    def parameter_shape(self, dim: int = 3) -> tuple[int]:
        """(N·d,): the shape of the parameter holding the knots of a d-axis bias."""
        return (self.num_knots * dim,)

    def __repr__(self) -> str:
        return f"BiasSpline(t0={self.t0:g}, dt={self.dt:g}, num_knots={self.num_knots}, order={self.order})"

    # ---- weights ----------------------------------------------------------------------------
    def locate(self, times: Tensor, what: str = "times") -> tuple[Tensor, Tensor]:
        """The first active knot (M,) (long) and the k basis weights (M, k) at ``times`` (M,) [s].

        ``weights[m, j]`` multiplies knot ``start[m] + j``; the weights are ≥ 0 and sum to 1. They
        are in the times' dtype and carry no graph (the bias grid is fixed). Raises TypeError for
        times that are not a floating-point tensor, ValueError for a shape other than (M,), for
        non-finite times and for times outside [t0, t_max] (beyond rounding), naming ``what``.
        """
        if not isinstance(times, Tensor) or not times.is_floating_point():
            raise TypeError(f"{what} must be a floating-point tensor, got {type(times).__name__}")
        V.reject_meta(times, what)
        if times.ndim != 1:
            raise ValueError(f"{what} must have shape (M,), got {tuple(times.shape)}")
        t = times.detach()
        if len(t):
            lo, hi = (float(x) for x in torch.aminmax(t))
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"{what} contain non-finite values")
            slack = self.grid.time_slack(t.dtype)
            if lo < self.t0 - slack or hi > self.t_max + slack:
                outside = int(((t < self.t0 - slack) | (t > self.t_max + slack)).sum())
                raise ValueError(
                    f"{what} span [{lo:.6g}, {hi:.6g}] s, outside the bias spline's range [{self.t0:.6g}, {self.t_max:.6g}] s "
                    f"({outside} of {len(t)} times outside; bias_spline_for(times, dt) builds a bias spline that spans them)"
                )
        start = self.grid.segment_start(t)
        u = self.grid.normalized_time(t, start)  # clamped to [0, 1]: only rounding is beyond the range
        return start, basis.weights(u, self.order, 0, cumulative=False)[..., 0, :]

    def weights(self, times: Tensor) -> Tensor:
        """The basis weights of every knot at ``times`` (M,) [s]: (M, N), row m sums to 1 and has
        at most k non-zeros (knots start … start + k − 1). b(t_m) = weights[m] @ knots (N, d)."""
        start, w = self.locate(times)
        index = start[:, None] + torch.arange(self.order, device=start.device)
        return w.new_zeros(len(w), self.num_knots).scatter_(1, index, w)

    def values(self, knots: Tensor, times: Tensor) -> Tensor:
        """The bias b(t) (M, d) at ``times`` (M,) [s] from knots (N·d,) (the parameter's layout) or
        (N, d); differentiable w.r.t. the knots."""
        start, w = self.locate(times)
        return blend(self._knot_rows(knots), start, w)

    def as_spline(self, knots: Tensor):
        """The bias as an :class:`~torchspline.RdSpline` on this grid (for its derivatives and
        plots): knots (N·d,) or (N, d)."""
        from ..splines import RdSpline

        return RdSpline(self._knot_rows(knots).detach(), order=self.order, dt=self.dt, t0=self.t0, trainable=False)

    def _knot_rows(self, knots: Tensor) -> Tensor:
        """Knots as (N, d) from (N·d,) (knot-major) or (N, d)."""
        if not isinstance(knots, Tensor):
            raise TypeError(f"knots must be a tensor, got {type(knots).__name__}")
        N = self.num_knots
        if knots.ndim == 1 and knots.numel() % N == 0 and knots.numel():
            return knots.view(N, -1)
        if knots.ndim == 2 and knots.shape[0] == N:
            return knots
        raise ValueError(f"bias knots must be (N·d,) or (N, d) with N = {N}, got {tuple(knots.shape)}")


def blend(knots: Tensor, start: Tensor, w: Tensor) -> Tensor:
    """Σ_j w[m, j] knots[start[m] + j] (M, d) for knots (N, d), start (M,), weights (M, k)."""
    index = start[:, None] + torch.arange(w.shape[1], device=start.device)  # (M, k)
    return (w.to(knots.dtype)[..., None] * knots[index]).sum(1)


def blend_jacobian(start: Tensor, w: Tensor, num_knots: int, dim: int, dtype: torch.dtype) -> Tensor:
    """∂b(t_m)/∂(knots, flat knot-major) (M, d, N·d): w_j(t_m) I_d in the columns of knot
    start[m] + j, zero elsewhere (dense: the solver's extra-parameter Jacobians are)."""
    M, k = w.shape
    index = start[:, None] + torch.arange(k, device=w.device)
    dense = w.new_zeros(M, num_knots, dtype=dtype).scatter_(1, index, w.to(dtype))  # (M, N)
    eye = torch.eye(dim, dtype=dtype, device=w.device)
    return (dense[:, None, :, None] * eye[None, :, None, :]).reshape(M, dim, num_knots * dim)


def bias_spline_for(times, dt: float, order: int = 4) -> BiasSpline:
    """A bias spline of whole segments over [min(times), max(times)]: t0 = the first time and the
    spacing ``dt`` adjusted (by at most half a segment over the span) so that the last segment ends
    at the last time (:func:`torchspline.splines.grid.grid_spanning`, also ``ts.fitting.grid_spanning``).

    Args:
        times: the measurement stamps [s] (sensor clock), a tensor or a sequence; they need not be
            sorted. dt: the wanted knot spacing [s] (biases drift over tens of seconds to minutes:
            seconds, not the trajectory's milliseconds). order: k ≥ 2.
    Raises ValueError for times that are empty, not finite or all equal.
    """
    t = torch.as_tensor(times, dtype=torch.float64) if not isinstance(times, Tensor) else times.detach()
    if not t.is_floating_point() or t.ndim != 1 or not len(t):
        raise ValueError(f"times must be a non-empty (M,) floating-point tensor, got {tuple(t.shape)} {t.dtype}")
    lo, hi = (float(x) for x in torch.aminmax(t))
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError("times contain non-finite values")
    if not hi > lo:
        raise ValueError(f"a bias spline needs times spanning a positive interval, got all times = {lo:g} s")
    t0, spacing, num_knots = grid_spanning(lo, hi, dt, order)
    return BiasSpline(t0, spacing, num_knots, order)
