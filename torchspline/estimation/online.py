"""Sliding-window estimation on a measurement stream: an SO(3)×R³ spline over the last seconds of
pose + IMU data that grows at the front with ``extend_to`` and forgets at the back with
``pop_front``, the knots that leave the window marginalized into a prior on those that stay.

Every :meth:`SlidingWindowEstimator.update` takes the measurements that arrived, extends the spline
to the newest (knots initialized by continuing the last relative motion), pops the knots that only
shape times before the window and the measurements older than the new t0 (with marginalization,
after they became a :class:`~.marginalization.MarginalPrior`), and runs a few Levenberg–Marquardt
iterations on the window warm-started from the previous one. The problem is rebuilt each update
because its variables (the knots) change size; the spline is not trainable, so no optimizer has to
be re-created. See docs/online.md; ``python -m train.sliding_window`` replays a simulated or
recorded stream through it.

It lives in :mod:`torchspline.estimation` rather than :mod:`torchspline.calibration`: it estimates
a trajectory (and sensor biases) online from the estimation primitives (residual blocks,
:class:`~.solver.Problem`, :func:`~.solver.solve`, :func:`~.marginalization.marginalize`) and
needs no calibration session, sensor objects or reports; a calibration may build on it, not the
other way round.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..splines import SO3xR3Spline
from .marginalization import MarginalPrior, marginalize
from .parameters import ParameterSpace
from .residuals import AccelerometerResidual, GyroscopeResidual, PoseResidual, Residual
from .solver import Problem, SolverResult, solve

F64 = torch.float64
SENSORS = ("pose", "gyroscope", "accelerometer")  # the measurement streams, by name


@dataclass
class UpdateLog:
    """One update as a replay logs it: the newest time and the window (t0 [s], knots, knots added and
    dropped, measurements), the solve (iterations, convergence, cost, seconds of the whole update
    and of the solve), and the errors against a reference: of the newest pose and RMS over the
    window, orientation in degrees, position in mm."""

    time: float
    t0: float
    num_knots: int
    knots_added: int
    knots_dropped: int
    measurements: int
    iterations: int
    converged: bool
    cost: float
    update_seconds: float
    solve_seconds: float
    newest_orientation_deg: float
    newest_position_mm: float
    window_orientation_rms_deg: float
    window_position_rms_mm: float


@dataclass
class SensorModel:
    """The residual blocks built from a window's measurements, and the extra parameters they use.

    information: sensor name ("pose", "gyroscope", "accelerometer") → information of its block (pose:
    (6,) for [translation, rotation] or a scalar); gravity: a fixed (3,) tensor (m/s², world "up") or
    the name of the gravity parameter; parameters / spaces: initial values and spaces of the extra
    parameters (biases "gyro_bias" / "accel_bias" when ``biases``).
    """

    information: dict
    gravity: Tensor | str
    biases: bool = False
    parameters: dict[str, Tensor] = field(default_factory=dict)
    spaces: dict[str, str | ParameterSpace] = field(default_factory=dict)

    def residuals(self, data: dict[str, tuple[Tensor, Tensor]]) -> list[Residual]:
        """Pose, gyroscope and accelerometer blocks of the sensors that have measurements."""
        info = self.information
        blocks: list[Residual] = []
        bias = (lambda name: name) if self.biases else (lambda name: None)
        if len(data["pose"][0]):
            blocks.append(PoseResidual(*data["pose"], information=info["pose"], name="pose"))
        if len(data["gyroscope"][0]):
            blocks.append(
                GyroscopeResidual(*data["gyroscope"], bias=bias("gyro_bias"), information=info["gyroscope"], name="gyroscope")
            )
        if len(data["accelerometer"][0]):
            blocks.append(
                AccelerometerResidual(
                    *data["accelerometer"],
                    bias=bias("accel_bias"),
                    gravity=self.gravity,
                    information=info["accelerometer"],
                    name="accelerometer",
                )
            )
        return blocks


class SlidingWindowEstimator:
    """An SO(3)×R³ spline of order ``order`` over the last ``window`` seconds of pose + IMU data
    (see the module docstring), with knots every ``dt`` seconds, started with k knots at
    ``first_pose`` (4, 4) at time ``t_first`` [s].

    Each :meth:`update` runs at most ``iterations`` Levenberg–Marquardt iterations, stopping when a
    step lowers the cost by less than the fraction ``function_tolerance``. With ``marginalize`` the
    knots and measurements that leave the window become a
    :class:`~torchspline.estimation.MarginalPrior` on the knots that stay and on the extra
    parameters (:func:`~torchspline.estimation.marginalize`); without, they are dropped.
    """

    def __init__(
        self,
        first_pose: Tensor,
        t_first: float,
        model: SensorModel,
        dt: float,
        *,
        order: int = 4,
        window: float = 2.0,
        iterations: int = 5,
        function_tolerance: float = 1e-6,
        marginalize: bool = True,
    ) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"the knot spacing must be a positive number of seconds, got {dt!r}")
        if window < order * dt - 1e-12:  # a window of exactly k·dt is fine
            raise ValueError(f"the window ({window:g} s) must span the k = {order} knot spacings: k·dt = {order * dt:.4g} s")
        if iterations < 1:
            raise ValueError(f"iterations must be at least 1, got {iterations}")
        k = order
        R = first_pose[:3, :3].expand(k, 3, 3)
        p = first_pose[:3, 3].expand(k, 3)
        self.spline = SO3xR3Spline(R, p, order=k, dt=dt, t0=t_first, trainable=False)
        self.t_first = t_first
        self.model = model
        self.window, self.iterations, self.function_tolerance = window, iterations, function_tolerance
        self.marginalize = marginalize
        self.parameters = {n: v.clone() for n, v in model.parameters.items()}
        # Per sensor: a list of (times, values) batches.
        self.buffer: dict[str, list[tuple[Tensor, Tensor]]] = {name: [] for name in SENSORS}
        self.prior: MarginalPrior | None = None
        self.popped: list[Tensor] = []  # the estimate of every knot when it left the window

    def _window_data(self, name: str, before: float | None = None) -> tuple[Tensor, Tensor]:
        """The buffered measurements of one sensor (only those stamped before ``before``, if given)."""
        times = torch.cat([t for t, _ in self.buffer[name]]) if self.buffer[name] else torch.zeros(0, dtype=F64)
        values = torch.cat([x for _, x in self.buffer[name]]) if self.buffer[name] else None
        if values is None:
            return times, torch.zeros(0, *((4, 4) if name == "pose" else (3,)), dtype=F64)
        if before is not None:
            keep = times < before
            return times[keep], values[keep]
        return times, values

    def _forget(self) -> None:
        """Drop buffered measurements before t0 (the knots they constrained are gone)."""
        t0 = self.spline.t0
        for name, batches in self.buffer.items():
            kept = [(t[t >= t0], x[t >= t0]) for t, x in batches]
            self.buffer[name] = [(t, x) for t, x in kept if len(t)]

    def _pop(self, count: int) -> None:
        """Drop the first ``count`` knots; with marginalization, keep what their measurements said."""
        s = self.spline
        if self.marginalize:
            before = s.t0 + count * s.dt  # the measurements of the popped knots' segments
            old = self.model.residuals({name: self._window_data(name, before) for name in SENSORS})
            blocks = old + ([self.prior] if self.prior is not None else [])
            if blocks:
                problem = Problem(s, blocks, self.parameters, spaces=self.model.spaces)
                self.prior = marginalize(problem, count)
        self.popped.append(s.knots[:count].clone())
        s.pop_front(count)

    def residuals(self) -> list[Residual]:
        blocks = self.model.residuals({name: self._window_data(name) for name in SENSORS})
        return blocks + ([self.prior] if self.prior is not None else [])

    def update(self, t_now: float, batch: dict[str, tuple[Tensor, Tensor]]) -> tuple[SolverResult, dict]:
        """Take the new measurements (sensor → (times (M,) s, values: poses (M, 4, 4), rates and
        specific forces (M, 3))), move the window to end at the newest one, and re-solve. Returns
        the solver's result and {"t_newest", "added", "dropped", "measurements"}: the newest time,
        the knots added and popped, and the measurements in the window."""
        s = self.spline
        for name, (t, x) in batch.items():
            if len(t):
                self.buffer[name].append((t, x))
        t_newest = max(float(t[-1]) for batches in self.buffer.values() for t, _ in batches)
        added = s.extend_to(t_newest, fill="extrapolate")
        # Knot 0 shapes only [t0, t0 + dt): pop while that lies wholly before the window start,
        # keeping t0 ≤ t_newest − window (and at least k knots).
        stale = math.floor((t_newest - self.window - s.t0) / s.dt + 1e-9)
        dropped = max(0, min(stale, s.num_knots - s.order))
        if dropped:
            self._pop(dropped)
        self._forget()
        residuals = self.residuals()
        problem = Problem(s, residuals, self.parameters, spaces=self.model.spaces)
        result = solve(problem, max_iterations=self.iterations, function_tolerance=self.function_tolerance, covariance=False)
        self.parameters = problem.parameters
        measurements = sum(len(r) for r in residuals if not isinstance(r, MarginalPrior))
        info = {"t_newest": t_newest, "added": added, "dropped": dropped, "measurements": measurements}
        return result, info

    def trajectory_knots(self) -> Tensor:
        """Every knot since the start: the popped ones as they left the window, then the window's."""
        return torch.cat(self.popped + [self.spline.knots])
