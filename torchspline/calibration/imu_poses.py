"""The IMU + poses calibration session: a continuous-time trajectory and the IMU's calibration
from IMU samples and a pose stream (motion capture) of the body the IMU is mounted on.

    imu = Imu.from_recording(recording, noise)            # or Imu(times, gyro, accel, noise)
    poses = PoseSource.from_recording(recording)          # or PoseSource(times, rotations, positions)
    result = ImuPoseCalibration(imu, poses, ImuPoseOptions(imu_rotation=True)).run()
    result.parameters["lever_arm"], result.std["lever_arm"], result.summary()

The trajectory is the body's (rotation body → world, position of its origin), an SO(3)×R³ or
SE(3) spline spanning the poses; the sensor model is

    gyroscope      ω̃ = T_g Qᵀ ω + b_g
    accelerometer  ã = T_a Qᵀ (Rᵀ (p̈ + g) + ω̇ × r + ω × (ω × r)) + b_a

with the biases b_g, b_a; gravity g (world, "up") as a direction of fixed magnitude or a free
3-vector, started from the first accelerometer samples; the time offset τ of the IMU against the
poses (an IMU sample stamped t belongs to trajectory time t + τ); optionally the lever arm r (the
IMU's origin in the body), the rotation Q of the IMU axes in the body (started from the rotation
rates) and the lower-triangular scale-and-misalignment matrices T_g, T_a. Levenberg–Marquardt
over four residual blocks (orientation, position, gyroscope, accelerometer) estimates them; the
result has the formal std (Gauss–Newton matrix, scaled by the a-posteriori variance factor), the
misfit-aware std over time segments, the correlations and the residual statistics of each block.
The formal std assume white noise; real residuals are correlated in time (the spline cannot
follow every vibration), so they are lower bounds of the actual uncertainty.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .. import estimation as est
from .. import fitting, metrics
from ..lie import se3, so3
from ..progress import progress as progress_bar
from ..splines import kind_by_name
from .initialization import gravity_from_poses, knot_times, knots_from_poses, rotation_from_rates
from .report import (
    ROBUST_LOSSES,
    lever_arm_residuals,
    residual_statistics,
    residual_table,
    rms,
    robust_loss,
    uncertainty_summary,
)
from .sensors import Imu, PoseSource

F64 = torch.float64
# The extra parameters a session may estimate (``fix`` holds any of them at its initial value).
PARAMETERS = (
    "gyro_bias",
    "accel_bias",
    "gravity",
    "time_offset",
    "lever_arm",
    "imu_rotation",
    "gyro_intrinsics",
    "accel_intrinsics",
)
# The residual blocks, each weighted with σ⁻² I.
BLOCKS = ("orientation", "position", "gyroscope", "accelerometer")
# A parameter whose std exceeds this is reported as poorly determined (its value is not to be trusted).
POORLY_DETERMINED = {"lever_arm": 0.01, "time_offset": 0.002, "imu_rotation": 0.02, "gravity": 0.02}
# σ of the IMU blocks without an option or a noise model: round numbers at or above the residuals
# of BROAD's IMU (0.021 rad/s, 0.17 m/s²).
DEFAULT_GYRO_SIGMA, DEFAULT_ACCEL_SIGMA = 0.02, 0.2


def _positive(name: str, value, allow_zero: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"ImuPoseOptions.{name} must be a {'non-negative' if allow_zero else 'positive'} number, got {value!r}")


def _choice(name: str, value, choices: Sequence) -> None:
    if value not in choices:
        raise ValueError(f"ImuPoseOptions.{name} must be one of {tuple(choices)}, got {value!r}")


@dataclass(frozen=True)
class ImuPoseOptions:
    """What to estimate and how (the options of ``python -m train.fit_imu``).

    Spline: ``group`` "so3xr3" or "se3", ``order`` k, knot spacing ``dt`` [s] or "auto" (from
    the IMU's bandwidth, :func:`torchspline.fitting.suggest_imu_dt`; either way adjusted so that
    whole segments span the poses). ``max_time_offset`` [s]: the largest |τ|; IMU samples this close
    to either end of the poses are left out, so that t + τ stays on the spline.

    Model: ``gravity`` "direction" (of ``gravity_magnitude`` m/s², 2 DoF) or "free" (a 3-vector);
    ``lever_arm``, ``imu_rotation``, ``intrinsics``: whether to estimate r, Q and T_g, T_a;
    ``fix``: names of :data:`PARAMETERS` held at their initial values (zero biases, offset and lever
    arm, identity intrinsics, Q from the rotation rates, g from the first accelerometer samples).

    Weights: σ of the orientation [rad], position [m], gyroscope [rad/s] and accelerometer [m/s²]
    blocks; ``gyro_sigma`` / ``accel_sigma`` None: from the IMU's noise model (density · √rate) if
    it has one, else 0.02 rad/s and 0.2 m/s². ``robust`` ("none", "huber", "cauchy") with
    ``robust_scale`` (whitened norm where it bends) on the IMU blocks.

    Solver: at most ``max_iterations`` LM iterations, stopping when the cost changes by less than
    ``function_tolerance`` (a fraction); ``estimate_noise``: estimate each block's σ from the data
    (variance-component estimation, at most ``noise_rounds`` fits; the σ above start it);
    ``init`` "nearest" (knots at the nearest poses) or "poses" (first fit the spline to the poses
    alone, at most ``init_iterations`` iterations).
    """

    group: str = "so3xr3"
    order: int = 5
    dt: float | str = "auto"
    max_time_offset: float = 0.01
    gravity: str = "direction"
    gravity_magnitude: float = 9.81
    lever_arm: bool = True
    imu_rotation: bool = False
    intrinsics: bool = False
    fix: tuple[str, ...] = ()
    orientation_sigma: float = 0.005
    position_sigma: float = 0.001
    gyro_sigma: float | None = None
    accel_sigma: float | None = None
    robust: str = "none"
    robust_scale: float = 3.0
    max_iterations: int = 30
    function_tolerance: float = 1e-7
    estimate_noise: bool = False
    noise_rounds: int = 6
    init: str = "nearest"
    init_iterations: int = 10

    def __post_init__(self):
        _choice("group", self.group, ("so3xr3", "se3"))
        if not isinstance(self.order, int) or isinstance(self.order, bool) or self.order < 2:
            raise ValueError(f"ImuPoseOptions.order must be a whole number ≥ 2, got {self.order!r}")
        if isinstance(self.dt, str):
            if self.dt.lower() != "auto":
                raise ValueError(f"ImuPoseOptions.dt must be 'auto' or a positive number of seconds, got {self.dt!r}")
            object.__setattr__(self, "dt", "auto")
        elif not (isinstance(self.dt, (int, float)) and not isinstance(self.dt, bool) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"ImuPoseOptions.dt must be 'auto' or a positive number of seconds, got {self.dt!r}")
        _positive("max_time_offset", self.max_time_offset, allow_zero=True)
        _choice("gravity", self.gravity, ("direction", "free"))
        _positive("gravity_magnitude", self.gravity_magnitude)
        fix = (self.fix,) if isinstance(self.fix, str) else tuple(self.fix)
        unknown = [name for name in fix if name not in PARAMETERS]
        if unknown:
            raise ValueError(f"ImuPoseOptions.fix: unknown parameters {unknown}: the parameters are {PARAMETERS}")
        object.__setattr__(self, "fix", fix)
        for name in ("orientation_sigma", "position_sigma", "robust_scale"):
            _positive(name, getattr(self, name))
        for name in ("gyro_sigma", "accel_sigma"):
            if getattr(self, name) is not None:
                _positive(name, getattr(self, name))
        _choice("robust", self.robust, ROBUST_LOSSES)
        _choice("init", self.init, ("nearest", "poses"))
        for name in ("max_iterations", "init_iterations", "noise_rounds"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < (1 if name == "noise_rounds" else 0):
                raise ValueError(
                    f"ImuPoseOptions.{name} must be a whole number ≥ {1 if name == 'noise_rounds' else 0}, got {value!r}"
                )
        _positive("function_tolerance", self.function_tolerance, allow_zero=True)


def make_spline(group: str, rotations, positions, order: int, dt: float, t0: float, trainable: bool = False):
    """A spline of kind ``group`` ("so3xr3" or "se3") through the poses [[R, p], [0, 1]] (knots
    from rotations (N, 3, 3) and positions (N, 3))."""
    poses = se3.from_rotation_translation(rotations, positions)
    return kind_by_name(group).make_spline(poses, order=order, dt=dt, t0=t0, trainable=trainable)


def _progress_callback(total: int, enabled: bool, label: str = "analytic"):
    """Solver iterations on stderr (cost and damping with each): a tqdm bar on a terminal, a plain
    line per iteration in a log (:func:`torchspline.progress.progress`); a no-op when disabled."""
    if not enabled:
        return None, lambda: None
    bar = progress_bar(total, f"Levenberg–Marquardt ({label})", unit="it", every=1)

    def update(log):
        bar.update(1)
        bar.set_postfix(
            cost=f"{log.cost:.6g}",
            damping=f"{log.damping:.1e}",
            solve=f"{log.solve_seconds:.2f}s",
            linearize=f"{log.linearize_seconds + log.cost_seconds:.2f}s",
        )

    return update, bar.close


class ImuPoseCalibration:
    """An IMU + poses calibration session (see the module docstring).

    imu: the IMU's samples (and noise model) on the session clock; poses: the pose stream of the
    body on the same clock, with orientations; options: :class:`ImuPoseOptions` (default: its
    defaults). :meth:`run` does everything; :meth:`knot_spacing`, :meth:`build_problem` and
    :meth:`solve` are its steps, for a caller that reports between them.
    """

    def __init__(self, imu: Imu, poses: PoseSource, options: ImuPoseOptions | None = None) -> None:
        if not isinstance(imu, Imu):
            raise TypeError(f"imu must be a torchspline.calibration.Imu, got {type(imu).__name__}")
        if not isinstance(poses, PoseSource):
            raise TypeError(f"poses must be a torchspline.calibration.PoseSource, got {type(poses).__name__}")
        if not poses.has_orientation:
            raise ValueError(f"{poses.name}: the pose source has positions only: the IMU + poses fit needs orientations")
        self.imu, self.poses = imu, poses
        self.options = options if options is not None else ImuPoseOptions()
        o = self.options
        # σ per block: the options, else the IMU's noise model (the discrete σ of one sample), else round defaults.
        gyro, accel = imu.sigmas(o.gyro_sigma, o.accel_sigma, (DEFAULT_GYRO_SIGMA, DEFAULT_ACCEL_SIGMA))
        self.sigmas = {
            "orientation": o.orientation_sigma,
            "position": o.position_sigma,
            "gyroscope": gyro,
            "accelerometer": accel,
        }

    def _rotations(self) -> torch.Tensor:
        """(P, 3, 3) the poses' rotations (the constructor refuses a position-only source)."""
        if self.poses.rotations is None:
            raise ValueError(f"{self.poses.name}: the pose source has positions only: the IMU + poses fit needs orientations")
        return self.poses.rotations

    def _used(self) -> torch.Tensor:
        """(S,) the IMU samples the fit uses: those more than max_time_offset inside the poses, so
        that t + τ stays inside the spline while τ is estimated."""
        t, margin = self.imu.times, self.options.max_time_offset
        return (t >= float(self.poses.times[0]) + margin) & (t <= float(self.poses.times[-1]) - margin)

    def spacing_samples(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The IMU samples the fit uses, which ``dt="auto"`` chooses the knot spacing from: times
        (M,) s, gyro (M, 3), accel (M, 3)."""
        used = self._used()
        return self.imu.times[used], self.imu.gyro[used], self.imu.accel[used]

    def knot_spacing(self) -> tuple[float, str]:
        """The knot spacing [s] (before :meth:`build_problem`'s whole-segment adjustment) and a line
        saying why: ``dt`` as given, or for "auto" :func:`torchspline.fitting.suggest_imu_dt` on
        :meth:`spacing_samples` (ValueError, saying so, when they do not allow a choice)."""
        dt = self.options.dt
        if dt != "auto":
            return float(dt), f"dt {dt:g} s, as given"
        try:
            s = fitting.suggest_imu_dt(*self.spacing_samples(), order=self.options.order)
        except ValueError as error:
            raise ValueError(f"dt 'auto': {error}; give the knot spacing in seconds") from None
        return s.dt, s.reason

    def initial_parameters(self) -> tuple[dict[str, torch.Tensor], dict[str, est.ParameterSpace | str]]:
        """Initial values and spaces of the parameters the options ask for: zero biases, offset and
        lever arm, identity intrinsics, the IMU rotation from the rotation rates
        (:func:`~.initialization.rotation_from_rates`), gravity from the first accelerometer
        samples (a direction of ``gravity_magnitude``, or a free 3-vector)."""
        o, imu, poses = self.options, self.imu, self.poses
        rotations = self._rotations()
        params = {
            "gyro_bias": torch.zeros(3, dtype=F64),
            "accel_bias": torch.zeros(3, dtype=F64),
            "gravity": gravity_from_poses(imu.times, imu.accel, poses.times, rotations, o.gravity_magnitude),
            "time_offset": torch.zeros(1, dtype=F64),
        }
        spaces: dict[str, est.ParameterSpace | str] = {"gravity": "sphere" if o.gravity == "direction" else "euclidean"}
        if o.lever_arm:
            params["lever_arm"] = torch.zeros(3, dtype=F64)
        if o.imu_rotation:
            # From the rates (ω_body = Q ω_imu): the IMU's axes may be turned far from the pose body's
            # (a mocap marker frame), beyond what the solver reaches from the identity.
            params["imu_rotation"] = rotation_from_rates(imu.times, imu.gyro, poses.times, rotations)
            spaces["imu_rotation"] = "rotation"
        if o.intrinsics:
            params["gyro_intrinsics"] = torch.tensor(est.IDENTITY_INTRINSICS, dtype=F64)
            params["accel_intrinsics"] = torch.tensor(est.IDENTITY_INTRINSICS, dtype=F64)
        return params, spaces

    def build_problem(self, dt: float | None = None) -> est.Problem:
        """The spline (initialized from the poses), the four residual blocks and the parameters.

        dt: the knot spacing before the whole-segment adjustment (default: :meth:`knot_spacing`)."""
        o, poses = self.options, self.poses
        k = o.order
        t_pose = poses.times
        t_first, t_last = float(t_pose[0]), float(t_pose[-1])
        pose_rotations = self._rotations()
        # The spline spans exactly the poses: its end knots are weakly observed already (their largest
        # weight is 1/(k-1)! at the very end), and knots beyond the data would not be observed at all.
        # dt is adjusted slightly so that a whole number of segments fits.
        if dt is None:
            dt = self.knot_spacing()[0]
        t0, dt, num_knots = fitting.grid_spanning(t_first, t_last, dt, k)
        rotations, positions = knots_from_poses(t_pose, pose_rotations, poses.positions, knot_times(t0, dt, num_knots, k))
        spline = make_spline(o.group, rotations, positions, k, dt, t0)
        loss = robust_loss(o.robust, o.robust_scale)
        used = self._used()
        t_imu, gyro, accel = self.imu.times[used], self.imu.gyro[used], self.imu.accel[used]
        params, spaces = self.initial_parameters()
        sensor = {"rotation": "imu_rotation" if o.imu_rotation else None}
        sigma = self.sigmas
        residuals = [
            est.OrientationResidual(t_pose, pose_rotations, information=sigma["orientation"] ** -2, name="orientation"),
            est.PositionResidual(t_pose, poses.positions, information=sigma["position"] ** -2, name="position"),
            est.GyroscopeResidual(
                t_imu,
                gyro,
                bias="gyro_bias",
                intrinsics="gyro_intrinsics" if o.intrinsics else None,
                time_offset="time_offset",
                information=sigma["gyroscope"] ** -2,
                loss=loss,
                name="gyroscope",
                **sensor,
            ),
            est.AccelerometerResidual(
                t_imu,
                accel,
                bias="accel_bias",
                gravity="gravity",
                lever_arm="lever_arm" if o.lever_arm else None,
                intrinsics="accel_intrinsics" if o.intrinsics else None,
                time_offset="time_offset",
                information=sigma["accelerometer"] ** -2,
                loss=loss,
                name="accelerometer",
                **sensor,
            ),
        ]
        unknown = set(o.fix) - set(params)
        if unknown:
            raise ValueError(
                f"fix names parameters this model does not have: {sorted(unknown)} (see lever_arm, imu_rotation, intrinsics)"
            )
        return est.Problem(spline, residuals, params, fixed=list(o.fix), spaces=spaces)

    def pose_prefit(self, problem: est.Problem) -> est.SolverResult:
        """The spline fitted to the poses alone (orientation and position blocks, no parameters),
        in place: the starting point of the full fit (``init="poses"``). The knots start at the
        nearest poses, so the first full iterations would otherwise spend themselves on the
        trajectory, and how many they need grows with the recording."""
        blocks = [res for res in problem.residuals if res.name in ("orientation", "position")]
        return est.solve(
            est.Problem(problem.spline, blocks),
            max_iterations=self.options.init_iterations,
            function_tolerance=1e-6,
            covariance=False,
        )

    def fit(self, problem: est.Problem, jacobians: str = "analytic", progress: bool = False) -> tuple[est.SolverResult, float]:
        """Levenberg–Marquardt on ``problem`` (in place) with the options' limits; progress: a bar
        on stderr. Returns the solver's result and the seconds it took (the uncertainty included)."""
        callback, close = _progress_callback(self.options.max_iterations, progress, jacobians)
        tic = time.perf_counter()
        result = est.solve(
            problem,
            jacobians=jacobians,
            max_iterations=self.options.max_iterations,
            callback=callback,
            function_tolerance=self.options.function_tolerance,
        )
        seconds = time.perf_counter() - tic
        close()
        return result, seconds

    def fit_with_noise_estimation(self, problem: est.Problem, progress: bool = False) -> tuple[est.NoiseEstimate, float]:
        """Variance-component estimation (:func:`~torchspline.estimation.estimate_noise`): fit,
        re-estimate each block's σ from its residuals and redundancy, reweight, refit; progress: a
        line per round on stderr."""

        def report(round_, scale):
            if progress:
                sigmas = ", ".join(f"{name} {self.sigmas[name] * scale[name]:.3g}" for name in BLOCKS)
                print(f"  noise round {round_}: σ = {sigmas}", file=sys.stderr)

        tic = time.perf_counter()
        noise = est.estimate_noise(
            problem,
            rounds=self.options.noise_rounds,
            callback=report,
            max_iterations=self.options.max_iterations,
            function_tolerance=self.options.function_tolerance,
        )
        return noise, time.perf_counter() - tic

    def solve(self, problem: est.Problem, progress: bool = False, dt_reason: str = "") -> ImuPoseResult:
        """The pre-fit (``init="poses"``), then the fit (with noise estimation if asked for) of a
        problem from :meth:`build_problem`, in place; dt_reason: why its knot spacing (for the
        summary)."""
        timing, init = {}, None
        if self.options.init == "poses":
            tic = time.perf_counter()
            prefit = self.pose_prefit(problem)
            init = {"iterations": prefit.num_iterations, "seconds": time.perf_counter() - tic, "cost": prefit.cost}
        noise = None
        if self.options.estimate_noise:
            noise, seconds = self.fit_with_noise_estimation(problem, progress)
            if noise.result is None:  # estimate_noise fits at least once
                raise ValueError("noise estimation returned no solver result")
            result = noise.result
        else:
            result, seconds = self.fit(problem, progress=progress)
        timing["fit"] = seconds - result.uncertainty_seconds
        timing["uncertainty"] = result.uncertainty_seconds
        return ImuPoseResult(self, problem, result, seconds, dt_reason, noise=noise, init=init, timing=timing)

    def run(self, progress: bool = False) -> ImuPoseResult:
        """Choose the knot spacing, build the problem and solve it; the result's ``timing`` has the
        seconds of each step (knot_spacing, build, fit, uncertainty)."""
        tic = time.perf_counter()
        dt, reason = self.knot_spacing()
        spacing_seconds = time.perf_counter() - tic
        tic = time.perf_counter()
        problem = self.build_problem(dt)
        build_seconds = time.perf_counter() - tic
        result = self.solve(problem, progress, reason)
        result.timing = {"knot_spacing": spacing_seconds, "build": build_seconds, **result.timing}
        return result


@dataclass
class ImuPoseResult:
    """What an :class:`ImuPoseCalibration` found: the solved ``problem`` (its spline is the
    trajectory, ``problem.parameters`` the estimates), the solver's ``solver`` result, the seconds of
    the fit (uncertainty included), why the knot spacing, the noise estimate (``estimate_noise``),
    the pre-fit (``init="poses"``: iterations, seconds, cost) and the seconds per step."""

    session: ImuPoseCalibration = field(repr=False)
    problem: est.Problem = field(repr=False)
    solver: est.SolverResult = field(repr=False)
    seconds: float
    dt_reason: str = ""
    noise: est.NoiseEstimate | None = field(default=None, repr=False)
    init: dict | None = None
    timing: dict[str, float] = field(default_factory=dict)

    @property
    def parameters(self) -> dict[str, torch.Tensor]:
        """name → estimate (gravity (3,) m/s², lever_arm (3,) m, time_offset (1,) s, imu_rotation (3, 3), …)."""
        return self.problem.parameters

    @property
    def spline(self):
        """The fitted trajectory T_world_body."""
        return self.problem.spline

    @property
    def std(self) -> dict[str, torch.Tensor]:
        """name → formal std of each free parameter's tangent coordinates ({} without uncertainty)."""
        return self.solver.std

    @property
    def misfit_std(self) -> dict[str, torch.Tensor]:
        """name → misfit-aware std over time segments, in the layout of :attr:`std`."""
        return self.solver.misfit_std

    @property
    def correlation(self) -> torch.Tensor | None:
        """The correlation matrix of the free extra variables (labels: :func:`~.report.variable_labels`)."""
        return self.solver.correlation

    @property
    def converged(self) -> bool:
        return self.solver.converged

    @property
    def sigmas(self) -> dict[str, float]:
        """σ per block: those the fit was weighted with, times the estimated scale with ``estimate_noise``."""
        prior = self.session.sigmas
        if self.noise is None:
            return dict(prior)
        return {name: prior[name] * self.noise.scale[name] for name in BLOCKS}

    def residuals(self) -> dict[str, torch.Tensor]:
        """Block name → its residuals (M, m) at the estimate."""
        return residual_table(self.problem)

    def residual_statistics(self) -> dict[str, dict]:
        """Per block: rows, rows skipped, RMS, RMS per axis, largest norm, cost (:func:`~.report.residual_statistics`)."""
        return residual_statistics(self.problem)

    def trajectory_errors(self) -> dict:
        """evo-style APE of the fitted trajectory against the poses it was fitted to (no alignment:
        the same world frame): translation [m] and rotation angle [deg] statistics."""
        poses = self.session.poses
        with torch.no_grad():
            fitted = metrics.spline_poses(self.problem.spline, poses.times)
        reference = poses.matrices()
        return {
            "translation_m": metrics.ape(reference, fitted).statistics.as_dict(),
            "rotation_deg": metrics.ape(reference, fitted, relation="rotation_angle_deg").statistics.as_dict(),
        }

    def summary(self) -> dict:
        """The result as a JSON-ready dict: the spline, the model, RMS residuals, estimates, std,
        std_misfit, correlation, the iteration log, σ, the APE against the poses — the keys of
        train.fit_imu's summary.json that do not describe the recording file (the full residual
        statistics per block: :meth:`residual_statistics`)."""
        session, problem, result = self.session, self.problem, self.solver
        o, imu, poses = session.options, session.imu, session.poses
        r = self.residuals()
        params = problem.parameters
        p = {name: value.tolist() for name, value in params.items()}
        prior = session.sigmas
        summary = {
            "group": o.group,
            "order": o.order,
            "dt": problem.spline.dt,
            "dt_requested": o.dt,  # "auto" or the spacing given; "dt" is the one used
            "dt_reason": self.dt_reason,
            "num_knots": problem.spline.num_knots,
            "duration_s": float(poses.times[-1] - poses.times[0]),
            "imu_samples": len(imu),
            "poses": len(poses),
            "rows_skipped": {res.name: res.num_dropped for res in problem.residuals},
            "model": {
                "gravity": o.gravity,
                "gravity_magnitude": o.gravity_magnitude if o.gravity == "direction" else None,
                "lever_arm": o.lever_arm,
                "imu_rotation": o.imu_rotation,
                "intrinsics": o.intrinsics,
                "fixed": list(o.fix),
            },
            "gyro_rms": rms(r["gyroscope"]),
            "accel_rms": rms(r["accelerometer"]),
            "orientation_rms_rad": rms(r["orientation"]),
            "position_rms_m": rms(r["position"]),
            "time_offset_s": p["time_offset"][0],
            "gyro_bias": p["gyro_bias"],
            "accel_bias": p["accel_bias"],
            "gravity": p["gravity"],
            "gravity_norm": float(params["gravity"].norm()),
            "lever_arm_m": p.get("lever_arm"),
            # The same fit with the lever-arm terms taken out of the accelerometer model (None without one).
            "accel_rms_without_lever_terms": rms(lever_arm_residuals(problem)[1]) if "lever_arm" in params else None,
            "iterations": result.num_iterations,
            "seconds": self.seconds,
            "initial_cost": result.initial_cost,
            "final_cost": result.cost,
            "termination": result.termination,
            "converged": result.converged,
            "cost_per_block": problem.residual_costs(),
            "sigmas": {
                "orientation_rad": prior["orientation"],
                "position_m": prior["position"],
                "gyro_rad_s": prior["gyroscope"],
                "accel_m_s2": prior["accelerometer"],
            },
            "robust_loss": o.robust,
            **uncertainty_summary(problem, result, POORLY_DETERMINED),
            "ape": self.trajectory_errors(),
            "log": [vars(it) for it in result.iterations],
        }
        if "imu_rotation" in params:
            summary["imu_rotation"] = p["imu_rotation"]
            summary["imu_rotation_vector_rad"] = so3.log(params["imu_rotation"]).tolist()
        if o.intrinsics:
            summary["gyro_intrinsics"] = est.triangular(params["gyro_intrinsics"]).tolist()
            summary["accel_intrinsics"] = est.triangular(params["accel_intrinsics"]).tolist()
        if self.noise is not None:
            noise = self.noise
            # σ̂ in the units of the σ options; redundancy: the degrees of freedom each block kept.
            summary["sigma"] = self.sigmas
            summary["sigma_estimation"] = {
                "converged": noise.converged,
                "rounds": len(noise.history),
                "redundancy": noise.redundancy,
                "observations": noise.observations,
                "history": [{name: prior[name] * h[name] for name in BLOCKS} for h in noise.history],
            }
        if self.init is not None:
            summary["init"] = dict(self.init)
        if self.timing:
            summary["timing_s"] = dict(self.timing)
        return summary

    def plot(self, out_dir: str | Path, adam_costs: Sequence[float] | None = None) -> list[str]:
        """Write the report figures to ``out_dir`` (created if missing; :func:`~.plots.plot_imu_poses`);
        returns their paths. Needs matplotlib (the ``plot`` extra)."""
        from .plots import plot_imu_poses

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        return plot_imu_poses(self.problem, self.session.poses, self.solver, out, adam_costs)
