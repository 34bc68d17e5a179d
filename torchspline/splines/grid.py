"""The uniform time grid every spline kind shares: knot times, segment lookup and the valid range.

Knot n sits at t0 + n·dt. A spline of order k with N knots is valid on [t0, t_max] with
t_max = t0 + (N − k + 1)·dt. A query t has s = (t − t0)/dt, segment i = floor(s) (clamped to the
last segment, so that t_max is evaluated with u = 1) and u = s − i ∈ [0, 1]; the knots
i … i + k − 1 contribute.

The grid is part of a spline's saved state (``state_dict`` via ``get_extra_state``), so that a
spline that dropped knots at the front (t0 moved) or grew at the end loads back exactly.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .. import _validation as V
from .._tracing import functorch_wrapped
from . import _native
from .kernels import native_active


class TimeGrid:
    """Knot times of a uniform spline: order k, spacing dt, start t0 and the number of knots N.

    t0 is kept as the start at construction plus a whole number of dropped knots times dt
    (recomputed, never accumulated), so any sequence of :meth:`shift_start` calls totalling c knots
    gives the same t0 with one rounding.

    Args:
        order: k ≥ 2. dt: knot spacing (> 0, seconds). t0: time of knot 0 (seconds).
        num_knots: N ≥ k.
    """

    def __init__(self, order: int, dt: float, t0: float, num_knots: int) -> None:
        self._order = V.check_order(order)
        self._dt, self._origin = V.check_time_parameters(dt, t0)
        self._dropped = 0
        self.num_knots = num_knots

    # ---- the grid ---------------------------------------------------------------------------
    @property
    def order(self) -> int:
        """k: the number of knots that contribute at any time (degree k − 1)."""
        return self._order

    @property
    def dt(self) -> float:
        """Knot spacing in seconds."""
        return self._dt

    @property
    def t0(self) -> float:
        """Time of knot 0, the start of the valid range."""
        return self._origin + self._dropped * self._dt if self._dropped else self._origin

    @property
    def num_knots(self) -> int:
        """N, the number of knots."""
        return self._num_knots

    @num_knots.setter
    def num_knots(self, value: int) -> None:
        if isinstance(value, bool) or not isinstance(value, int) or value < self._order:
            raise ValueError(f"a spline of order {self._order} needs at least {self._order} knots, got {value!r}")
        self._num_knots = value

    @property
    def num_segments(self) -> int:
        """N − k + 1, the number of segments (one per valid start knot)."""
        return self._num_knots - self._order + 1

    @property
    def t_max(self) -> float:
        """End of the valid range, t0 + (N − k + 1)·dt."""
        return self.t0 + self.num_segments * self._dt

    def time_slack(self, dtype: torch.dtype) -> float:
        """How far (s) beyond [t0, t_max] a query may fall as rounding: 8 ulps of the largest |t|."""
        return 8 * torch.finfo(dtype).eps * max(abs(self.t0), abs(self.t_max), self._dt)

    def shift_start(self, count: int) -> None:
        """``count`` knots were dropped at the front: t0 advances by count·dt (N is set by whoever
        stores the knots, through :attr:`num_knots`)."""
        self._dropped += count

    def knots_needed(self, t: float, dtype: torch.dtype) -> int:
        """The fewest knots to append for t ≤ t_max, up to the rounding that queries absorb."""
        excess = t - self.t_max - 8 * torch.finfo(dtype).eps * max(abs(self.t0), abs(t), self._dt)
        return max(0, math.ceil(excess / self._dt))

    # ---- queries ----------------------------------------------------------------------------
    def check_times(
        self, t: object, dtype: torch.dtype, device: torch.device, batch_shape: tuple[int, ...], values: bool = True
    ) -> Tensor:
        """Validated query times (M,) or (*Bt, M) with *Bt broadcastable against ``batch_shape``.

        Raises TypeError for non-floating times, ValueError for a 0-d tensor, a dtype or device other
        than the knots', and, with ``values`` (else :meth:`locate` checks them), non-finite times,
        times outside [t0, t_max] beyond :meth:`time_slack`, and float32 times too coarse to resolve
        a segment.
        """
        if not isinstance(t, Tensor):
            t = torch.as_tensor(t, dtype=dtype, device=device)
        if not t.is_floating_point():
            raise TypeError(f"query times t must be a floating-point tensor, got {t.dtype}")
        V.check_placement(t, "query times t", dtype, device, "the knots")
        if t.ndim == 0:
            raise ValueError("query times t must have shape (M,) or (*B, M), got a 0-d tensor; use t.reshape(1)")
        if t.ndim > 1:
            V.broadcast_batch(batch_shape, tuple(t.shape[:-1]), "query times")
        if values and not functorch_wrapped(t):  # else: inside the transform (SplineEvaluate)
            self.check_time_values(t)
        return t

    def locate(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """Segment indices (long) and unit times u (no graph) of shape-checked times t, with the value
        checks of :meth:`check_time_values` (skipped for torch.func-wrapped times, which are checked
        inside the transform, and while torch.compile traces).

        On the native backend, CPU times take one native pass (:func:`._native.locate`) that also
        checks them; compiled code keeps that check at run time (it is part of the operator), so a
        time outside [t0, t_max] raises there too, with or without ``ts.unchecked()``.
        """
        if native_active() and _native.operators_take(t):
            compiling = torch.compiler.is_compiling()
            check = compiling or V.checks_enabled()
            if check and not compiling:
                self._check_resolution(t.dtype)
            return _native.locate(self, t, check)
        if not functorch_wrapped(t):
            self.check_time_values(t)
        start = self.segment_start(t)
        return start, self.normalized_time(t.detach(), start)

    def _check_resolution(self, dtype: torch.dtype) -> None:
        slack = self.time_slack(dtype)
        if slack > 0.1 * self._dt:  # 8 ulps of |t| exceed a tenth of a segment: u is meaningless
            raise ValueError(
                f"{dtype} times cannot resolve the segment position: |t| up to "
                f"{max(abs(self.t0), abs(self.t_max)):g} s with dt = {self._dt:g} s; use float64 "
                "or times relative to a nearby t0"
            )

    def check_time_values(self, t: Tensor) -> None:
        """The value checks of :meth:`check_times` (finite, in range, resolvable), with one host sync."""
        if t.numel() and V.checks_enabled():
            # One host sync: NaN propagates through min/max, so finite extremes mean finite times.
            t_min, t_max = torch.stack(torch.aminmax(t.detach())).tolist()
            if not (math.isfinite(t_min) and math.isfinite(t_max)):
                V.check_finite(t.detach(), "query times t")
            self._check_resolution(t.dtype)
            slack = self.time_slack(t.dtype)
            if t_min < self.t0 - slack or t_max > self.t_max + slack:
                raise ValueError(
                    f"query times must lie in [t0, t_max] = [{self.t0!r}, {self.t_max!r}], got values in [{t_min!r}, {t_max!r}]"
                )

    def segment_start(self, t: Tensor) -> Tensor:
        """Index of the first active knot (long, same shape as t) for validated times t."""
        s = (t.detach() - self.t0) / self._dt
        return torch.floor(s).clamp(0, self._num_knots - self._order).long()

    def normalized_time(self, t: Tensor, start: Tensor) -> Tensor:
        """u = (t − t0)/dt − start ∈ [0, 1], differentiable in t (du/dt = 1/dt).

        The clamp only absorbs rounding at t0 and t_max: validate the range first (:meth:`check_times`).
        """
        raw = (t - self.t0) / self._dt - start
        # Clamp the value but keep du/dt = 1/dt: a plain clamp would zero the time gradient of the
        # autograd and product-rule paths at t_max (where rounding can put raw a hair above 1).
        return raw + (raw.detach().clamp(0.0, 1.0) - raw.detach())

    def per_second(self, outputs: list[Tensor]) -> list[Tensor]:
        """Chain rule through u = (t − t0)/dt: the r-th u-derivative divided by dt^r."""
        return [outputs[0]] + [x / self._dt**r for r, x in enumerate(outputs[1:], start=1)]

    # ---- saved state ------------------------------------------------------------------------
    def state(self) -> dict:
        """The grid as plain numbers (what ``state_dict`` stores)."""
        return {
            "order": self._order,
            "dt": self._dt,
            "t0_origin": self._origin,
            "knots_dropped": self._dropped,
            "num_knots": self._num_knots,
        }

    def load_state(self, state: dict) -> None:
        """Set the grid from :meth:`state` (in place: splines sharing this grid see the change)."""
        if not isinstance(state, dict) or not {"order", "dt", "t0_origin", "knots_dropped", "num_knots"} <= set(state):
            raise ValueError(f"not a saved time grid: {state!r}")
        order = V.check_order(state["order"])
        dt, origin = V.check_time_parameters(state["dt"], state["t0_origin"])
        dropped = V.check_int(state["knots_dropped"], "knots_dropped", 0)
        self._order, self._dt, self._origin, self._dropped = order, dt, origin, dropped
        self.num_knots = V.check_int(state["num_knots"], "num_knots", order)

    @classmethod
    def from_state(cls, state: dict) -> TimeGrid:
        """A new grid from :meth:`state`, validated as :meth:`load_state` does."""
        grid = cls.__new__(cls)
        grid.load_state(state)
        return grid

    def __repr__(self) -> str:
        return f"TimeGrid(order={self._order}, dt={self._dt:g}, t0={self.t0:g}, num_knots={self._num_knots})"


class OnTimeGrid:
    """The time-grid properties of an object with a ``grid`` attribute (splines, the spline layer)."""

    grid: TimeGrid

    @property
    def order(self) -> int:
        """k: the number of knots that contribute at any time (degree k - 1)."""
        return self.grid.order

    @property
    def dt(self) -> float:
        """Knot spacing in seconds."""
        return self.grid.dt

    @property
    def t0(self) -> float:
        """Time of knot 0 (the start of the valid range)."""
        return self.grid.t0

    @property
    def t_max(self) -> float:
        """End of the valid range, t0 + (N - k + 1)·dt."""
        return self.grid.t_max

    @property
    def num_knots(self) -> int:
        """N, the number of knots per trajectory."""
        return self.grid.num_knots


# The most knots grid_spanning makes (and a fit may have): a spacing far too fine for its span is a
# mistake, not a grid.
MAX_GRID_KNOTS = 10_000_000


def grid_spanning(t_begin: float, t_end: float, dt: float, order: int) -> tuple[float, float, int]:
    """The uniform grid of whole segments over [t_begin, t_end]: (t0, dt', num_knots).

    segments = max(1, round((t_end − t_begin) / dt)), dt' = (t_end − t_begin) / segments (the
    requested spacing adjusted, by at most half a segment over the span, so that whole segments
    end exactly at t_end), t0 = t_begin and num_knots = segments + order − 1: a spline built as
    ``kind.make_spline(knots (num_knots, …), order=order, dt=dt', t0=t0)`` is valid on exactly
    [t_begin, t_end] (t_max = t0 + segments·dt').

    Args:
        t_begin, t_end: the span in seconds, finite, t_end > t_begin (e.g. the first frame time
            minus the largest time offset to allow, and the last plus it).
        dt: the requested knot spacing (> 0, seconds). order: k ≥ 2.
    Raises ValueError for a span that is empty or not finite, or a dt that is not positive, or
    one that makes more than ``MAX_GRID_KNOTS`` knots.
    """
    order = V.check_order(order)
    t_begin, t_end = V.check_real(t_begin, "t_begin"), V.check_real(t_end, "t_end")
    dt, _ = V.check_time_parameters(dt, 0.0)
    if not (math.isfinite(t_begin) and math.isfinite(t_end) and t_end > t_begin):
        raise ValueError(f"grid_spanning needs a finite span with t_end > t_begin, got [{t_begin!r}, {t_end!r}]")
    span = t_end - t_begin
    segments_f = span / dt
    if not math.isfinite(segments_f) or segments_f + order - 1 > MAX_GRID_KNOTS:
        raise ValueError(
            f"dt = {dt:g} s over a span of {span:g} s needs ~{segments_f:.3g} segments, more than {MAX_GRID_KNOTS:.0e} knots"
        )
    segments = max(1, round(segments_f))
    return t_begin, span / segments, segments + order - 1
