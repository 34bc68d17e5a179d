"""Shared machinery of all uniform splines: the time grid, query location and input checks.

Time convention (DESIGN.md): knots X_0 … X_{N-1} at spacing dt from t0. A query t has
s = (t - t0)/dt, segment i = floor(s) and u = s - i ∈ [0, 1); knots X_i … X_{i+k-1} contribute.
Valid times are [t0, t_max] with t_max = t0 + (N - k + 1)·dt, and t_max itself is evaluated in the
last segment with u = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .. import _validation as V

METHODS = ("recursive", "product")


@dataclass(frozen=True)
class SplineEvaluation:
    """Result of :meth:`UniformSpline.evaluate`; all derivatives are per second.

    Shapes, with *B the (broadcast) batch shape and M the number of query times:
    value — Rd (*B, M, d), SO3 (*B, M, 3, 3), SE3/SO3xR3 (*B, M, 4, 4);
    velocity, acceleration, jerk — Rd (*B, M, d), SO3 (*B, M, 3), SE3/SO3xR3 (*B, M, 6).
    A derivative that was not requested is None.
    """

    value: Tensor
    velocity: Tensor | None = None
    acceleration: Tensor | None = None
    jerk: Tensor | None = None


def gather_windows(x: Tensor, start: Tensor, width: int, feature_dims: int) -> Tensor:
    """Consecutive rows x[..., start + j, *F] for j < width.

    x: (*B, L, *F) with ``feature_dims`` = len(F); start: (M,) shared or (*Bs, M) per batch element,
    *Bs broadcastable with *B. Returns (*B', M, width, *F) with *B' the broadcast batch shape.
    """
    row_dim = x.ndim - 1 - feature_dims
    offsets = torch.arange(width, device=start.device)
    index = start.unsqueeze(-1) + offsets  # (..., M, width)
    if start.ndim == 1:
        return x.index_select(row_dim, index.reshape(-1)).unflatten(row_dim, index.shape)
    batch = torch.broadcast_shapes(x.shape[:row_dim], start.shape[:-1])
    num = index.shape[-2] * width
    x = x.expand(*batch, *x.shape[row_dim:])
    index = index.expand(*batch, *index.shape[-2:]).reshape(*batch, num)
    index = index.view(*batch, num, *([1] * feature_dims)).expand(*batch, num, *x.shape[len(batch) + 1:])
    return torch.gather(x, len(batch), index).unflatten(len(batch), (start.shape[-1], width))


class UniformSpline(nn.Module):
    """Base class: a batch of uniform B-splines of order k sharing dt and t0.

    Subclasses store their knots and implement :meth:`_evaluate_segments`, which returns the value
    and the derivatives w.r.t. u (not t) for given segment indices and normalized times.
    """

    def __init__(self, order: int, dt: float, t0: float) -> None:
        super().__init__()
        self._order = V.check_order(order)
        self._dt, self._t0 = V.check_time_parameters(dt, t0)

    # ---- properties -----------------------------------------------------------------------
    @property
    def order(self) -> int:
        """k: the number of knots that contribute at any time (degree k - 1)."""
        return self._order

    @property
    def dt(self) -> float:
        """Knot spacing in seconds."""
        return self._dt

    @property
    def t0(self) -> float:
        """Time of knot 0 (the start of the valid range)."""
        return self._t0

    @property
    def num_knots(self) -> int:
        """N, the number of knots per trajectory."""
        raise NotImplementedError

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """*B, the leading batch shape of the knots."""
        raise NotImplementedError

    @property
    def dtype(self) -> torch.dtype:
        raise NotImplementedError

    @property
    def device(self) -> torch.device:
        raise NotImplementedError

    @property
    def t_max(self) -> float:
        """End of the valid range, t0 + (N - k + 1)·dt."""
        return self._t0 + (self.num_knots - self._order + 1) * self._dt

    def extra_repr(self) -> str:
        return (
            f"order={self.order}, num_knots={self.num_knots}, dt={self.dt:g}, t0={self.t0:g}, "
            f"batch_shape={self.batch_shape}, dtype={self.dtype}"
        )

    # ---- evaluation -----------------------------------------------------------------------
    def locate(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """Segment indices and normalized times of query times t.

        t: (M,) shared by all trajectories, or (*Bt, M) with *Bt broadcastable against the batch
        shape. Returns ``start`` (long, same shape as t): the index of the first active knot, and
        ``u`` in [0, 1]. Raises for non-finite t, t outside [t0, t_max] (beyond a few ulps of
        rounding), and for a dtype or device that differs from the knots'.
        """
        if not isinstance(t, Tensor):
            t = torch.as_tensor(t, dtype=self.dtype, device=self.device)
        if not t.is_floating_point():
            raise TypeError(f"query times t must be a floating-point tensor, got {t.dtype}")
        V.check_placement(t, "query times t", self.dtype, self.device, "the knots")
        if t.ndim == 0:
            raise ValueError("query times t must have shape (M,) or (*B, M), got a 0-d tensor; use t.reshape(1)")
        if t.ndim > 1:
            V.broadcast_batch(self.batch_shape, tuple(t.shape[:-1]), "query times")
        if t.numel():
            V.check_finite(t, "query times t")
            t_min, t_max = float(t.min()), float(t.max())
            slack = 8 * torch.finfo(t.dtype).eps * max(abs(self.t0), abs(self.t_max), self.dt)
            if t_min < self.t0 - slack or t_max > self.t_max + slack:
                raise ValueError(
                    f"query times must lie in [t0, t_max] = [{self.t0!r}, {self.t_max!r}], "
                    f"got values in [{t_min!r}, {t_max!r}]"
                )
        s = (t - self.t0) / self.dt
        last = self.num_knots - self.order
        start = torch.floor(s).clamp(0, last)
        # The clamps only absorb rounding at t0 and t_max: the range was checked above.
        u = (s - start).clamp(0.0, 1.0)
        return start.long(), u

    def evaluate(self, t: Tensor, derivatives: int = 2, method: str = "recursive") -> SplineEvaluation:
        """Value and time derivatives at times t.

        Args:
            t: (M,) query times shared by all trajectories, or (*B, M) per trajectory.
            derivatives: 0..3, how many time derivatives to compute (3 = jerk).
            method: ``"recursive"`` — the O(k) recurrences of Sommer et al. (default);
                ``"product"`` — the classic product rule, kept as baseline and test oracle.
        Returns:
            :class:`SplineEvaluation` with derivatives per second (chain rule through u = (t-t0)/dt).
        """
        if isinstance(derivatives, bool) or not isinstance(derivatives, int) or not 0 <= derivatives <= 3:
            raise ValueError(f"derivatives must be an integer in 0..3, got {derivatives!r}")
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        start, u = self.locate(t)
        outputs = self._evaluate_segments(start, u, derivatives, method)
        scaled = [outputs[0]] + [x / self.dt**r for r, x in enumerate(outputs[1:], start=1)]
        scaled += [None] * (4 - len(scaled))
        return SplineEvaluation(*scaled)

    def forward(self, t: Tensor, derivatives: int = 2, method: str = "recursive") -> SplineEvaluation:
        """Same as :meth:`evaluate`, so a spline can be used as a layer."""
        return self.evaluate(t, derivatives, method)

    def _evaluate_segments(self, start: Tensor, u: Tensor, derivatives: int, method: str) -> list[Tensor]:
        """[value, d/du, …, d^r/du^r] for segments ``start`` at normalized times ``u``."""
        raise NotImplementedError

