"""Camera–IMU calibration: one IMU and any number of cameras looking at a calibration target.

    target = ts.io.read_target_yaml("target.yaml")
    camera = ts.io.read_camchain("camchain.yaml")[0].with_observations(ts.io.read_corners("cam1_corners.csv.gz", target))
    imu = Imu.from_recording(ts.io.load("imu0.csv"), ts.io.read_imu_yaml("imu.yaml")[0])
    result = CameraImuCalibration(imu, [camera]).run()
    result.cameras[0].T_cam_imu, result.std[camera.name]["rotation_rad"]

What is estimated: the IMU's trajectory T_WB(t) (an SO(3)×R³ spline; the world is the target's
frame, the body frame is the IMU's), per camera its extrinsic (R_BC, p_BC: the camera's rotation
into the IMU frame and its centre in the IMU frame; Kalibr's T_cam_imu is the inverse), its time
offset τ (t_imu = t_cam + τ: Kalibr's ``timeshift_cam_imu``), its line delay for a rolling shutter
and, optionally, its intrinsics; the gyroscope and accelerometer biases (constant over the
recording) and gravity, a direction of fixed magnitude in the target frame.

The start, from the images and the IMU alone (no motion capture, no extrinsic guess):

1. each frame's camera pose T_WC = T_CT⁻¹ from its corners (:func:`torchspline.targets.target_pose`:
   a homography, then Gauss–Newton) where it has at least ``min_corners``; a frame whose pose fit
   is worse than ``max_pose_rms`` px per coordinate is a misdetection and left out (counted);
2. the reference camera's (the one with the most poses) rotation R_BC from the rotation rates: the
   gyroscope's ω_B against the camera's ω_C between frames (ω_B = R_BC ω_C, Kabsch), its centre at
   the IMU's origin — unless the camera gives a T_cam_imu to start from;
3. the body spline through those poses, on a grid that spans every frame of every camera plus
   ``margin`` seconds at both ends (so that the solver may shift the frames by τ without leaving the
   spline); the other cameras' extrinsics from their own poses against that spline;
4. gravity "up" in the target frame from the whole accelerometer record: over a recording that
   starts and ends near rest the mean of R·ã is g, since the mean of p̈ is the change of velocity
   over the duration;
5. Levenberg–Marquardt on the reprojection (Huber at ``robust_scale`` σ; every frame's corners,
   those without a pose of their own too), gyroscope and accelerometer residuals over all of it at
   once, with a weak acceleration prior on the spline's ends beyond the measurements (whose knots
   nothing else determines).

The IMU noise: σ = density · √rate from the IMU's :class:`~.sensors.ImuNoise` (Kalibr's imu.yaml),
else ``gyro_sigma`` / ``accel_sigma``. The reprojection noise: ``pixel_sigma`` per coordinate.
Every reprojection RMS here is per coordinate, √(mean of Δu² and Δv²), comparable with that σ.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from .. import estimation as est
from ..fitting import grid_spanning, suggest_imu_dt
from ..lie import se3, so3
from ..priors import bias_random_walk_prior, motion_prior
from ..splines import SO3xR3Spline
from ..targets import TargetObservations, target_pose
from .initialization import gravity_from_accelerometer, knot_times, knots_from_poses, rotation_from_rates
from .report import finite_or_none, residual_statistics, robust_loss
from .sensors import Camera, Imu

F64 = torch.float64
DEFAULT_GYRO_SIGMA = 0.005  # rad/s, without an IMU noise model
DEFAULT_ACCEL_SIGMA = 0.05  # m/s²


@dataclass(frozen=True)
class CameraImuOptions:
    """What a :class:`CameraImuCalibration` estimates and how.

    - order: the spline order k. dt: the knot spacing [s], or "auto" (from the IMU's bandwidth,
      :func:`torchspline.fitting.suggest_imu_dt`); adjusted so that whole segments span the grid.
    - margin: seconds of spline before the first and after the last frame (the largest |τ| the
      solver can reach beyond the data).
    - estimate_intrinsics: the cameras' intrinsics too. estimate_time_offset: τ per camera (else
      fixed at the camera's ``timeshift_cam_imu``).
    - pixel_sigma: the reprojection noise [px per coordinate]. gyro_sigma [rad/s], accel_sigma
      [m/s²]: the IMU's noise per sample; None takes it from the IMU's noise model (density ·
      √rate), else 0.005 rad/s and 0.05 m/s².
    - robust / robust_scale: the loss on the reprojection residuals ("huber", "cauchy", "none")
      and the whitened norm where it bends.
    - min_corners: a frame needs this many corners for a pose of its own (the start); frames with
      fewer still enter the fit.
    - max_pose_rms: frames whose single-frame pose fit is worse [px per coordinate] are left out —
      a misdetection, not noise: the bound is loose because a single-frame pose of a moving
      rolling-shutter camera fits its own frame only to a few px, and the robust loss handles
      single wrong corners.
    - gravity: its magnitude [m/s²]. max_iterations: of the solver.
    - end_prior_sigma: the std [m/s², rad/s², per √s] of a weak prior on the acceleration over the
      spline's ends beyond the measurements: the knots that act only there would otherwise be
      undetermined (and the solver would wander along them); a unit std is weaker than the IMU's
      information over the same time by five orders of magnitude.
    - bias_dt: None for constant biases; a spacing [s] for biases that drift — each a cubic bias
      spline with knots bias_dt apart and the random-walk prior ½∫|ḃ|²/σ_rw² dt (Kalibr's model,
      :mod:`torchspline.estimation.bias`), σ_rw from ``gyro_random_walk`` [rad/s²/√Hz] and
      ``accel_random_walk`` [m/s³/√Hz], by default the IMU noise model's random walks.
    """

    order: int = 5
    dt: float | str = "auto"
    margin: float = 0.03
    estimate_intrinsics: bool = False
    estimate_time_offset: bool = True
    pixel_sigma: float = 0.5
    gyro_sigma: float | None = None
    accel_sigma: float | None = None
    robust: str = "huber"
    robust_scale: float = 3.0
    min_corners: int = 12
    max_pose_rms: float = 10.0
    gravity: float = 9.81
    max_iterations: int = 30
    end_prior_sigma: float = 1.0
    bias_dt: float | None = None
    gyro_random_walk: float | None = None
    accel_random_walk: float | None = None

    def __post_init__(self):
        if not (isinstance(self.order, int) and self.order >= 2):
            raise ValueError(f"order must be an integer ≥ 2, got {self.order!r}")
        if self.dt != "auto" and not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be 'auto' or a positive number of seconds, got {self.dt!r}")
        for name in ("pixel_sigma", "robust_scale", "gravity", "max_pose_rms", "end_prior_sigma"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        for name in ("gyro_sigma", "accel_sigma"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number or None, got {value!r}")
        for name in ("bias_dt", "gyro_random_walk", "accel_random_walk"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number or None, got {value!r}")
        if not (math.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"margin must be ≥ 0 seconds, got {self.margin!r}")
        if self.robust not in ("huber", "cauchy", "none"):
            raise ValueError(f"robust must be 'huber', 'cauchy' or 'none', got {self.robust!r}")
        if self.min_corners < 4:
            raise ValueError(f"min_corners must be ≥ 4 (a pose needs 4 corners), got {self.min_corners}")


@dataclass
class FramePoses:
    """One camera's frames in the fit. ``index`` (F',): the frames with a pose of their own (at least
    ``min_corners`` corners and a pose fit within ``max_pose_rms``), with their times (F',) s on
    the IMU clock (before τ), camera poses T_WC (F', 4, 4) and single-frame pose RMS [px per
    coordinate] (F',): they start the fit. ``residual_index`` (F'',): every frame whose corners
    enter the fit — those, and the frames with fewer corners (which need no pose of their own), all
    within the IMU's time span. ``skipped``: reason → frames left out of the fit."""

    index: Tensor
    times: Tensor
    T_wc: Tensor
    rms: Tensor
    residual_index: Tensor
    residual_times: Tensor
    skipped: dict[str, int]


def frame_poses(camera: Camera, imu: Imu, options: CameraImuOptions) -> FramePoses:
    """The frames of one camera a calibration uses and the camera poses that start it (step 1 of
    the module docstring; see :class:`FramePoses`).

    Frames outside the IMU's time span (by more than the margin) and frames whose pose fit exceeds
    ``options.max_pose_rms`` are left out and counted. Raises ValueError, naming the camera and
    its file, when the clocks do not overlap or fewer than 3 frames have a pose."""
    obs = camera.observations
    where = f"{camera.name} ({obs.source})" if obs is not None and obs.source else camera.name
    if obs is None or len(obs) == 0:
        raise ValueError(f"{where}: no target observations")
    counts = obs.seen.sum(-1)
    times = obs.times(imu.origin_ns) + camera.timeshift_cam_imu
    t_lo, t_hi = float(imu.times[0]) - options.margin, float(imu.times[-1]) + options.margin
    inside = (times >= t_lo) & (times <= t_hi)
    if not bool(inside.any()):
        raise ValueError(
            f"{where}: the IMU and camera clocks do not overlap: the frames span {float(times[0]):.3f}–{float(times[-1]):.3f} s "
            f"and the IMU {float(imu.times[0]):.3f}–{float(imu.times[-1]):.3f} s on the IMU's clock (since its first stamp "
            f"{imu.origin_ns} ns); the stamps must be on one clock (or give timeshift_cam_imu)"
        )
    enough = counts >= options.min_corners
    skipped = {"no corners": int((counts == 0).sum()), "outside the IMU's time span": int(((counts > 0) & ~inside).sum())}
    index = torch.nonzero(enough & inside).flatten()
    if len(index) < 3:
        raise ValueError(
            f"{where}: only {len(index)} frames see at least {options.min_corners} corners of the target within the IMU's time "
            f"span (of {len(obs)} frames): too few to calibrate (at least 3; a useful calibration has hundreds)"
        )
    pose = _target_poses(camera, obs.pixels[index])
    rms = pose.rms
    good = torch.isfinite(rms) & (rms <= options.max_pose_rms)
    skipped[f"single-frame pose fit worse than {options.max_pose_rms:g} px"] = int((~good).sum())
    if int(good.sum()) < 3:
        raise ValueError(
            f"{where}: only {int(good.sum())} frames have a pose fit within {options.max_pose_rms:g} px: too few to calibrate"
        )
    used = (counts > 0) & inside
    used[index[~good]] = False
    residual_index = torch.nonzero(used).flatten()
    return FramePoses(
        index[good], times[index[good]], se3.inverse(pose.pose[good]), rms[good], residual_index, times[residual_index], skipped
    )


def _observations(camera: Camera) -> TargetObservations:
    """The camera's target observations (CameraImuCalibration refuses a camera without them)."""
    if camera.observations is None:
        raise ValueError(f"{camera.name}: no target observations")
    return camera.observations


def _target_poses(camera: Camera, pixels: Tensor):
    """target_pose of all frames at once; where one degenerate view fails the batch, frame by
    frame, a failed frame getting an infinite RMS (so that it is left out)."""
    target = _observations(camera).target
    try:
        return target_pose(target, pixels, camera.intrinsics, camera.model)
    except ValueError:
        poses, rms = [], []
        for frame in pixels:
            try:
                p = target_pose(target, frame, camera.intrinsics, camera.model)
                poses.append(p.pose)
                rms.append(p.rms)
            except ValueError:
                poses.append(torch.eye(4, dtype=F64))
                rms.append(torch.tensor(float("inf"), dtype=F64))
        from ..targets import TargetPose

        return TargetPose(torch.stack(poses), torch.stack(rms), 0)


def average_pose(T: Tensor) -> Tensor:
    """The mean of poses (M, 4, 4): the rotation nearest the mean rotation matrix (by SVD), the
    mean translation."""
    R = so3.project(T[:, :3, :3].mean(0))
    return se3.from_rotation_translation(R, T[:, :3, 3].mean(0))


@dataclass
class InitialState:
    """The start of the fit: the body spline, per camera R_BC (3, 3), p_BC (3,) and its frames, gravity (3,)."""

    spline: SO3xR3Spline
    rotations: list[Tensor]
    translations: list[Tensor]
    frames: list[FramePoses]
    gravity: Tensor
    dt_reason: str
    imu_rows: Tensor  # (S,) bool: the IMU samples inside the spline's time range


class CameraImuCalibration:
    """A camera–IMU calibration session (see the module docstring).

    Args:
        imu: the :class:`~.sensors.Imu` (its times define the session clock).
        cameras: one or more :class:`~.sensors.Camera` with target observations; names must differ.
        options: :class:`CameraImuOptions`.

    :meth:`run` = :meth:`initialize`, :meth:`build_problem`, :meth:`solve`.
    """

    def __init__(self, imu: Imu, cameras: Sequence[Camera] | Camera, options: CameraImuOptions | None = None):
        cameras = [cameras] if isinstance(cameras, Camera) else list(cameras)
        if not cameras:
            raise ValueError("a camera–IMU calibration needs at least one camera")
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must differ, got {names}")
        for c in cameras:
            if c.observations is None:
                raise ValueError(f"{c.name}: no target observations (Camera.with_observations, or read_corners)")
        self.imu, self.cameras = imu, cameras
        self.options = options or CameraImuOptions()
        self.initial: InitialState | None = None
        self.problem: est.Problem | None = None
        self.bias_grid: est.BiasSpline | None = None  # the biases' grid, when they drift (options.bias_dt)

    # -- the sigmas ----------------------------------------------------------------------------
    @property
    def gyro_sigma(self) -> float:
        return self._sigmas()[0]

    @property
    def accel_sigma(self) -> float:
        return self._sigmas()[1]

    def _sigmas(self) -> tuple[float, float]:
        return self.imu.sigmas(self.options.gyro_sigma, self.options.accel_sigma, (DEFAULT_GYRO_SIGMA, DEFAULT_ACCEL_SIGMA))

    def bias_spline(self, times: Tensor) -> est.BiasSpline | None:
        """The biases' time grid over the IMU samples ``times`` used (None: constant biases)."""
        if self.options.bias_dt is None:
            return None
        return est.bias_spline_for(times, self.options.bias_dt, order=4)

    def random_walks(self) -> tuple[float, float]:
        """σ_rw of the gyroscope [rad/s²/√Hz] and accelerometer [m/s³/√Hz] biases: the options', else
        the IMU noise model's; ValueError when neither gives them."""
        o, noise = self.options, self.imu.noise
        gyro = o.gyro_random_walk or (noise.gyroscope_random_walk if noise else None)
        accel = o.accel_random_walk or (noise.accelerometer_random_walk if noise else None)
        if not gyro or not accel:
            raise ValueError(
                "biases that drift (bias_dt) need the random walks of the biases: give an IMU noise model with "
                "gyroscope_random_walk and accelerometer_random_walk (Kalibr's imu.yaml), or gyro_random_walk and accel_random_walk"
            )
        return gyro, accel

    # -- the start -----------------------------------------------------------------------------
    def knot_spacing(self) -> tuple[float, str]:
        """The requested knot spacing [s] and a line saying why (before the whole-segment adjustment)."""
        if self.options.dt != "auto":
            return float(self.options.dt), f"dt {self.options.dt:g} s as given"
        s = suggest_imu_dt(self.imu.times, self.imu.gyro, self.imu.accel, order=self.options.order)
        return s.dt, s.reason

    def initialize(self, dt: float | None = None) -> InitialState:
        """Steps 1–4 of the module docstring. dt: the knot spacing (default :meth:`knot_spacing`)."""
        o, imu = self.options, self.imu
        frames = [frame_poses(c, imu, o) for c in self.cameras]
        reference = max(range(len(frames)), key=lambda i: len(frames[i].index))
        ref_cam, ref = self.cameras[reference], frames[reference]
        if ref_cam.T_cam_imu is not None:
            T_bc = se3.inverse(ref_cam.T_cam_imu)
        else:
            # The gyroscope's ω_B = R_BC ω_C: rotation_from_rates gives Q with ω_C ≈ Q ω_B, Q = R_BCᵀ.
            R_bc = rotation_from_rates(imu.times, imu.gyro, ref.times, ref.T_wc[:, :3, :3]).T
            T_bc = se3.from_rotation_translation(R_bc, torch.zeros(3, dtype=F64))
        T_wb = ref.T_wc @ se3.inverse(T_bc)
        reason = ""
        if dt is None:
            dt, reason = self.knot_spacing()
        t_begin = min(float(f.residual_times[0]) for f in frames) - o.margin
        t_end = max(float(f.residual_times[-1]) for f in frames) + o.margin
        k = o.order
        t0, dt, num_knots = grid_spanning(t_begin, t_end, dt, k)
        rotations, positions = knots_from_poses(ref.times, T_wb[:, :3, :3], T_wb[:, :3, 3], knot_times(t0, dt, num_knots, k))
        spline = SO3xR3Spline(rotations, positions, order=k, dt=dt, t0=t0, trainable=False)
        rows = (imu.times >= spline.t0) & (imu.times <= spline.t_max)
        with torch.no_grad():
            R = spline.evaluate(imu.times[rows], derivatives=0).value[:, :3, :3]
        gravity = gravity_from_accelerometer(R, imu.accel[rows], o.gravity)
        rots, trans = [], []
        for i, (camera, f) in enumerate(zip(self.cameras, frames)):
            if i == reference:
                T = T_bc
            elif camera.T_cam_imu is not None:
                T = se3.inverse(camera.T_cam_imu)
            else:
                # T_BC = T_WB(t)⁻¹ T_WC(t) per frame against the reference camera's spline, averaged.
                with torch.no_grad():
                    T_wb_f = spline.evaluate(f.times.clamp(spline.t0, spline.t_max), derivatives=0).value
                T = average_pose(se3.inverse(T_wb_f) @ f.T_wc)
            rots.append(T[:3, :3].clone())
            trans.append(T[:3, 3].clone())
        self.initial = InitialState(spline, rots, trans, frames, gravity, reason, rows)
        return self.initial

    # -- the problem ---------------------------------------------------------------------------
    def parameter_names(self, camera: Camera) -> dict[str, str]:
        """The solver's names of one camera's parameters: rotation, translation, time_offset,
        line_delay, intrinsics → "<camera name>_<role>"."""
        return {role: f"{camera.name}_{role}" for role in ("rotation", "translation", "time_offset", "line_delay", "intrinsics")}

    def build_problem(self, initial: InitialState | None = None, start: dict[str, Tensor] | None = None) -> est.Problem:
        """The estimation problem from a start (default: :meth:`initialize`'s); ``start``: values
        of parameters by name (:meth:`parameter_names`, "gyro_bias", …) that replace the start's,
        where the shapes agree (e.g. another fit's estimates, to start a refit there)."""
        o, imu = self.options, self.imu
        initial = initial or self.initial or self.initialize()
        loss = robust_loss(o.robust, o.robust_scale)
        residuals: list[est.Residual] = []
        params = {}
        spaces: dict = {"gravity": est.Sphere(o.gravity)}
        for camera, f, R_bc, p_bc in zip(self.cameras, initial.frames, initial.rotations, initial.translations):
            names = self.parameter_names(camera)
            sub = _observations(camera).select(f.residual_index)
            times, pixels, points, _ = sub.flat(imu.origin_ns)
            if o.estimate_time_offset:
                params[names["time_offset"]] = torch.tensor([camera.timeshift_cam_imu], dtype=F64)
                time_offset = names["time_offset"]
            else:
                times = times + camera.timeshift_cam_imu
                time_offset = None
            params[names["rotation"]] = R_bc
            params[names["translation"]] = p_bc
            spaces[names["rotation"]] = "rotation"
            if camera.rolling_shutter:
                params[names["line_delay"]] = torch.tensor([float(camera.extra.get("line_delay", 0.0))], dtype=F64)
            if o.estimate_intrinsics:
                params[names["intrinsics"]] = camera.intrinsics.clone()
            residuals.append(
                est.ReprojectionResidual(
                    times,
                    pixels,
                    points,
                    camera=camera.model,
                    intrinsics=names["intrinsics"] if o.estimate_intrinsics else camera.intrinsics,
                    rotation=names["rotation"],
                    translation=names["translation"],
                    time_offset=time_offset,
                    line_delay=names["line_delay"] if camera.rolling_shutter else None,
                    information=o.pixel_sigma**-2,
                    loss=loss,
                    name=f"reprojection {camera.name}",
                )
            )
        rows = initial.imu_rows
        t, gyro, accel = imu.times[rows], imu.gyro[rows], imu.accel[rows]
        bias = self.bias_grid = self.bias_spline(t)
        residuals.append(
            est.GyroscopeResidual(t, gyro, bias="gyro_bias", bias_spline=bias, information=self.gyro_sigma**-2, name="gyroscope")
        )
        residuals.append(
            est.AccelerometerResidual(
                t, accel, bias="accel_bias", bias_spline=bias, gravity="gravity", information=self.accel_sigma**-2,
                name="accelerometer",
            )
        )  # fmt: skip
        size = 3 if bias is None else bias.parameter_shape(3)[0]
        params.update(
            gyro_bias=torch.zeros(size, dtype=F64), accel_bias=torch.zeros(size, dtype=F64), gravity=initial.gravity.clone()
        )
        if bias is not None:
            gyro_walk, accel_walk = self.random_walks()
            residuals.append(bias_random_walk_prior("gyro_bias", bias, gyro_walk, prior_name="gyroscope bias random walk"))
            residuals.append(bias_random_walk_prior("accel_bias", bias, accel_walk, prior_name="accelerometer bias random walk"))
        residuals += end_priors(initial.spline, t, initial.frames, o.end_prior_sigma)
        for name, value in (start or {}).items():
            if name in params and params[name].shape == value.shape:
                params[name] = value.detach().clone()
        self.problem = est.Problem(initial.spline, residuals, params, spaces=spaces)
        return self.problem

    # -- the fit -------------------------------------------------------------------------------
    def solve(self, callback: Callable | None = None, function_tolerance: float = 1e-10) -> CameraImuResult:
        """Levenberg–Marquardt on :meth:`build_problem`'s problem (built first if needed)."""
        problem = self.problem or self.build_problem()
        before = {c.name: reprojection_residuals(problem, c.name) for c in self.cameras}
        tic = time.perf_counter()
        solver = est.solve(
            problem, max_iterations=self.options.max_iterations, function_tolerance=function_tolerance, callback=callback
        )
        return CameraImuResult(self, problem, solver, before, time.perf_counter() - tic)

    def run(self, callback: Callable | None = None) -> CameraImuResult:
        """Initialize, build and solve."""
        self.initialize()
        self.build_problem()
        return self.solve(callback)


def end_priors(spline: SO3xR3Spline, imu_times: Tensor, frames: Sequence[FramePoses], sigma: float) -> list:
    """Motion priors ½∫|ẍ|²/σ² dt on the spline's ends before the first and after the last
    measurement (IMU sample or frame): they fix the knots that only those ends feel, and do not
    touch the rest (see ``CameraImuOptions.end_prior_sigma``)."""
    first = min([float(imu_times[0])] + [float(f.residual_times[0]) for f in frames])
    last = max([float(imu_times[-1])] + [float(f.residual_times[-1]) for f in frames])
    priors = []
    for a, b, where in ((spline.t0, first, "start"), (last, spline.t_max, "end")):
        if b - a > 1e-9:
            priors.append(motion_prior(spline, order=2, weight=sigma**-2, t_start=a, t_end=b, name=f"end prior ({where})"))
    return priors


@torch.no_grad()
def reprojection_residuals(problem: est.Problem, camera_name: str) -> Tensor:
    """(M, 2) reprojection residuals [px] of one camera's observations at the problem's estimate."""
    block = next(res for res in problem.residuals if res.name == f"reprojection {camera_name}")
    return block.residuals(problem.spline, problem.parameters).detach()


def reprojection_rms(problem: est.Problem, camera_name: str) -> float:
    """√(mean of Δu² and Δv²) [px per coordinate] over one camera's observations (all, outliers included)."""
    return float(reprojection_residuals(problem, camera_name).square().mean().sqrt())


def _finite(values) -> list[float | None]:
    return [finite_or_none(float(v)) for v in torch.as_tensor(values).flatten()]


@dataclass
class CameraImuResult:
    """The outcome of a :class:`CameraImuCalibration`.

    ``cameras``: the calibrated :class:`~.sensors.Camera` objects (T_cam_imu, timeshift_cam_imu,
    intrinsics, and ``extra["line_delay"]`` for a rolling shutter), ready for
    :func:`torchspline.io.write_camchain`. ``std``: per camera and for the IMU, the formal std
    (the solver's covariance scaled by the a-posteriori variance factor) of every estimate:
    ``rotation_rad`` (3,) of R_BC about the IMU's axes (a left perturbation), ``translation_m``
    (3,) of the camera centre in the IMU frame, ``timeshift_s``, ``line_delay_s``, ``intrinsics``
    (8,); ``gyro_bias``, ``accel_bias``, ``gravity`` (the direction's two tangent angles, rad).
    ``systematic``: how the extrinsic moves under other modelling choices (:meth:`systematic_range`).
    """

    session: CameraImuCalibration
    problem: est.Problem
    solver: est.SolverResult
    initial_residuals: dict[str, Tensor]  # camera name → (M, 2) reprojection residuals [px] at the start
    seconds: float
    systematic: dict = field(default_factory=dict)

    @property
    def parameters(self) -> dict[str, Tensor]:
        """The solver's estimates by parameter name (:meth:`CameraImuCalibration.parameter_names`)."""
        return {k: v.detach() for k, v in self.problem.parameters.items()}

    def bias(self, name: str, times: Tensor) -> Tensor:
        """(M, 3) the bias ``name`` ("gyro_bias", "accel_bias") at the IMU times (M,): the constant,
        or the bias spline's values when the biases drift."""
        value, grid = self.parameters[name], self.session.bias_grid
        if grid is None:
            return value.expand(len(times), 3)
        return grid.values(value.view(-1, 3), times.clamp(grid.t0, grid.t_max))

    def T_bc(self, camera: Camera) -> Tensor:
        """(4, 4) the camera's pose in the IMU frame (Kalibr's T_imu_cam)."""
        names, p = self.session.parameter_names(camera), self.parameters
        return se3.from_rotation_translation(p[names["rotation"]], p[names["translation"]])

    @property
    def cameras(self) -> list[Camera]:
        """The session's cameras with the calibration in them: ``T_cam_imu`` (4, 4),
        ``timeshift_cam_imu`` [s], ``intrinsics`` (8,) and, for a rolling shutter,
        ``extra["line_delay"]`` [s per row] — what :func:`torchspline.io.write_camchain` writes."""
        out, p = [], self.parameters
        for camera in self.session.cameras:
            names = self.session.parameter_names(camera)
            extra = dict(camera.extra)
            if names["line_delay"] in p:
                extra["line_delay"] = float(p[names["line_delay"]])
            out.append(
                replace(
                    camera,
                    T_cam_imu=se3.inverse(self.T_bc(camera)),
                    timeshift_cam_imu=float(p[names["time_offset"]]) if names["time_offset"] in p else camera.timeshift_cam_imu,
                    intrinsics=p.get(names["intrinsics"], camera.intrinsics).clone(),
                    extra=extra,
                )
            )
        return out

    @property
    def std(self) -> dict[str, dict[str, list | float | None]]:
        """The formal std: per camera name ``rotation_rad`` (3,), ``translation_m`` (3,),
        ``timeshift_s``, ``line_delay_s``, ``intrinsics`` (8,) (those estimated), and under
        ``"imu"`` ``gyro_bias`` (3,), ``accel_bias`` (3,), ``gravity`` (2,); None where a value is
        not determined (see the class docstring for the frames)."""
        sd = self.solver.std
        out: dict = {}
        for camera in self.session.cameras:
            names = self.session.parameter_names(camera)
            entry = {}
            for role, key in (
                ("rotation", "rotation_rad"),
                ("translation", "translation_m"),
                ("time_offset", "timeshift_s"),
                ("line_delay", "line_delay_s"),
                ("intrinsics", "intrinsics"),
            ):
                if names[role] in sd:
                    values = _finite(sd[names[role]])
                    entry[key] = values[0] if role in ("time_offset", "line_delay") else values
            out[camera.name] = entry
        out["imu"] = {name: _finite(sd[name]) for name in ("gyro_bias", "accel_bias", "gravity") if name in sd}
        return out

    def reprojection_rms_px(self) -> dict[str, float]:
        """Per camera, the fitted reprojection RMS [px per coordinate], all observations."""
        return {c.name: reprojection_rms(self.problem, c.name) for c in self.session.cameras}

    def residual_statistics(self) -> dict[str, dict]:
        """Per residual block (:func:`.report.residual_statistics`): rows, RMS, the whitened RMS, cost."""
        return residual_statistics(self.problem)

    def summary(self) -> dict:
        """A JSON-ready dict: per camera T_cam_imu (4 × 4, p_cam = T_cam_imu · p_imu),
        timeshift_cam_imu_s (t_imu = t_cam + shift), line_delay_s (0 for a global shutter),
        intrinsics, reprojection_rms_px (per coordinate, before and after) and std; the biases,
        gravity and their std; the solver's log; the systematic range when computed."""
        p, std = self.parameters, self.std
        initial = self.session.initial
        if initial is None:  # the session's problem was built from it
            raise ValueError("the session has no initial state (CameraImuCalibration.initialize)")
        cams = {}
        rms = self.reprojection_rms_px()
        for camera, calibrated, f in zip(self.session.cameras, self.cameras, initial.frames):
            if calibrated.T_cam_imu is None:  # CameraImuResult.cameras sets it
                raise ValueError(f"{camera.name}: no calibrated T_cam_imu")
            cams[camera.name] = {
                "model": camera.model,
                "resolution": list(camera.resolution),
                "T_cam_imu": calibrated.T_cam_imu.tolist(),
                "T_imu_cam": self.T_bc(camera).tolist(),
                "timeshift_cam_imu_s": calibrated.timeshift_cam_imu,
                "line_delay_s": float(calibrated.extra.get("line_delay", 0.0)),
                "intrinsics": calibrated.intrinsics.tolist(),
                "reprojection_rms_px": rms[camera.name],
                "initial_reprojection_rms_px": float(self.initial_residuals[camera.name].square().mean().sqrt()),
                "frames_used": len(f.residual_index),
                "frames_with_a_pose": len(f.index),
                "frames_skipped": f.skipped,
                "corners_used": int(_observations(camera).select(f.residual_index).num_corners),
                "std": std[camera.name],
            }
        out: dict = {  # JSON values of many types
            "cameras": cams,
            # The biases (3,) each; for biases that drift, their mean over the IMU samples, and the
            # bias spline under "bias_spline".
            **{name: self.bias(name, self._imu_times()).mean(0).tolist() for name in ("gyro_bias", "accel_bias")},
            "gravity": p["gravity"].tolist(),
            "imu_std": std["imu"],
            "sigmas": {
                "pixel_px": self.session.options.pixel_sigma,
                "gyro_rad_s": self.session.gyro_sigma,
                "accel_m_s2": self.session.accel_sigma,
            },
            "variance_factor": self.solver.uncertainty.variance_factor if self.solver.uncertainty else None,
            "uncertainty_unavailable": self.solver.uncertainty_unavailable or None,
            "residuals": self.residual_statistics(),
            "knots": self.problem.spline.num_knots,
            "dt": self.problem.spline.dt,
            "dt_reason": initial.dt_reason,
            "spline_range_s": [self.problem.spline.t0, self.problem.spline.t_max],
            "iterations": self.solver.num_iterations,
            "termination": self.solver.termination,
            "converged": self.solver.converged,
            "initial_cost": self.solver.initial_cost,
            "final_cost": self.solver.cost,
            "solve_seconds": self.seconds,
        }
        grid = self.session.bias_grid
        if grid is not None:
            out["bias_spline"] = {
                "t0": grid.t0, "dt": grid.dt, "order": grid.order,
                "gyro_knots": p["gyro_bias"].view(-1, 3).tolist(), "accel_knots": p["accel_bias"].view(-1, 3).tolist(),
                "random_walks": list(self.session.random_walks()),
            }  # fmt: skip
        if self.systematic:
            out["systematic"] = self.systematic
        return out

    @torch.no_grad()
    def _trajectory_on(self, grid: SO3xR3Spline) -> SO3xR3Spline:
        """A spline on ``grid``'s knots started from this result's trajectory: the same knots where
        the grids agree, else the fitted pose at each knot's time (where it has its largest weight)."""
        fitted = self.problem.spline
        if not isinstance(fitted, SO3xR3Spline):
            raise TypeError(f"a camera–IMU result holds an SO3xR3Spline, got {type(fitted).__name__}")
        if (grid.num_knots, grid.dt, grid.t0, grid.order) == (fitted.num_knots, fitted.dt, fitted.t0, fitted.order):
            rotations, positions = fitted.rotations.detach().clone(), fitted.positions.detach().clone()
        else:
            t = knot_times(grid.t0, grid.dt, grid.num_knots, grid.order).clamp(fitted.t0, fitted.t_max)
            T = fitted.evaluate(t, derivatives=0).value
            rotations, positions = so3.project(T[:, :3, :3]), T[:, :3, 3].clone()
        return SO3xR3Spline(rotations, positions, order=grid.order, dt=grid.dt, t0=grid.t0, trainable=False)

    def _imu_times(self) -> Tensor:
        """(S,) the IMU sample times the fit used."""
        return next(res for res in self.problem.residuals if res.name == "gyroscope").times

    def plot(self, out) -> list[str]:
        """The report plots (:mod:`.camera_imu_plots`) into the folder ``out``; returns their paths."""
        from .camera_imu_plots import plot_camera_imu

        return plot_camera_imu(self, out)

    def extrinsic_difference(self, other: CameraImuResult) -> dict[str, dict[str, float]]:
        """Per camera, how far ``other``'s calibration is from this one: the rotation angle of
        R_BC,otherᵀ R_BC [rad], the camera centre's distance [m], the time offset's difference [s]."""
        out = {}
        mine, theirs = self.parameters, other.parameters
        for camera in self.session.cameras:
            names = self.session.parameter_names(camera)
            R, R2 = mine[names["rotation"]], theirs[names["rotation"]]
            entry = {
                "rotation_rad": float(so3.log(R2.T @ R).norm()),
                "translation_m": float((mine[names["translation"]] - theirs[names["translation"]]).norm()),
            }
            if names["time_offset"] in mine and names["time_offset"] in theirs:
                entry["timeshift_s"] = float(theirs[names["time_offset"]] - mine[names["time_offset"]])
            out[camera.name] = entry
        return out

    def systematic_range(
        self,
        variants: Sequence[str] = ("intrinsics", "half_dt"),
        callback: Callable | None = None,
        function_tolerance: float = 1e-8,
    ) -> dict:
        """How much the calibration moves under other modelling choices, beside the formal std:
        refits with the intrinsics estimated too (``"intrinsics"``) and with half the knot
        spacing (``"half_dt"``), each started from this result. Returns (and keeps in
        :attr:`systematic`) per variant the difference per camera (:meth:`extrinsic_difference`),
        the variant's reprojection RMS and, for ``"intrinsics"``, the intrinsics it found. The refits
        stop at a relative cost change of ``function_tolerance`` (1e-8: the last steps of a tighter
        one move the extrinsic by micro-radians, far below the differences they are to show)."""
        o = self.session.options
        out = {}
        for variant in variants:
            if variant == "intrinsics":
                options = replace(o, estimate_intrinsics=True)
                dt = self.problem.spline.dt
            elif variant == "half_dt":
                options, dt = o, self.problem.spline.dt / 2
            else:
                raise ValueError(f"unknown variant {variant!r}: 'intrinsics' or 'half_dt'")
            tic = time.perf_counter()
            # Started from this result: its extrinsics and time offsets as the cameras' first guesses.
            # Started from this result: its extrinsics and time offsets as the cameras' first guesses,
            # its trajectory (sampled at the new grid's knot times) and every other estimate.
            session = CameraImuCalibration(self.session.imu, self.cameras, replace(options, dt=dt))
            initial = session.initialize(dt)
            initial.spline = self._trajectory_on(initial.spline)
            session.build_problem(initial, start=self.parameters)
            result = session.solve(callback, function_tolerance=function_tolerance)
            entry = {
                "difference": self.extrinsic_difference(result),
                "reprojection_rms_px": result.reprojection_rms_px(),
                "dt": result.problem.spline.dt,
                "iterations": result.solver.num_iterations,
                "seconds": time.perf_counter() - tic,
            }
            if variant == "intrinsics":
                entry["intrinsics"] = {c.name: c.intrinsics.tolist() for c in result.cameras}
            out[variant] = entry
        self.systematic = out
        return out
