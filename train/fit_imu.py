"""Fit a continuous-time trajectory and the IMU's calibration to IMU + motion-capture data.

    python -m train.fit_imu --data data/broad/broad_10_slow_translation_A_30s.csv --out out/fit_imu
    python -m train.fit_imu --data data/broad/broad_09_fast_rotation_with_breaks_B_full.csv.gz
    python -m train.fit_imu --group se3 ...          # a coupled SE(3) spline instead of SO(3)×R³
    python -m train.fit_imu --imu-rotation --intrinsics --estimate-noise ...   # the full model, σ from the data
    python -m train.fit_imu --simulate 0 ...         # a simulated trial with a known calibration
    python -m train.fit_imu --data sim.csv --truth sim.csv.truth.json   # a train.simulate_imu recording
    python -m train.fit_imu --compare ...            # also LM with autograd Jacobians, and Adam
    python -m train.fit_imu --data MH_01_easy        # a EuRoC / ASL folder; --data run.bag --imu-topic /imu0 --pose-topic /pose
    python -m train.fit_imu --data MH_01_easy --poses traj.txt --export-tum fit.txt   # TUM poses in, the fit out

--data is read by torchspline.io (BROAD CSV, EuRoC, ROS 1 / ROS 2 bag; detected from the path,
--format to force); the fit uses the IMU samples between the first and the last pose.

Estimates the trajectory of the marker body (rotation body → ENU world, position of its origin),
and the sensor model

    gyroscope      ω̃ = T_g Qᵀ ω + b_g
    accelerometer  ã = T_a Qᵀ (Rᵀ (p̈ + g) + ω̇ × r + ω × (ω × r)) + b_a

by Levenberg–Marquardt over four residual blocks (mocap orientation and position, gyroscope,
accelerometer): the biases b_g, b_a; gravity g (world, "up") as a direction of fixed magnitude
(``--gravity-magnitude``, 9.81 m/s²; ``--gravity free`` for a 3-vector), initialized from the first
accelerometer samples; the time offset τ of the IMU against motion capture (an IMU sample stamped t
belongs to trajectory time t + τ); the lever arm r, the IMU's origin in the body frame (on by
default, ``--no-lever-arm``); optionally the rotation Q of the IMU axes in the body
(``--imu-rotation``; BROAD's orientations are already those of the IMU axes, so Q ≈ I there) and the
lower-triangular scale-and-misalignment matrices T_g, T_a (``--intrinsics``). Every estimated
parameter gets a standard deviation from the Gauss–Newton matrix at the solution, scaled by the
a-posteriori variance factor, and the correlation matrix; parameters whose std exceeds
``POORLY_DETERMINED`` are reported (e.g. a lever arm without rotation). ``--estimate-noise``
replaces the σ options by estimates from the data (variance-component estimation). Rows with NaN
(mocap dropouts) are dropped per stream when read.

Writes DIR/summary.json (with the evo-style APE of the fit against the poses) and PNG plots (trajectory, gyroscope, accelerometer, the accelerometer
residual with and without the lever-arm terms, residual histograms, convergence). The std assume
white measurement noise; real residuals are correlated in time (the spline cannot follow every
vibration), so they are lower bounds of the actual uncertainty.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from pathlib import Path

import torch

import torchspline as ts
import torchspline.estimation as est

from torchspline.calibration.initialization import (
    gravity_from_accelerometer,
    initial_gravity,
    initial_knots,
    knot_times,
    rotation_from_rates,
)

from . import STARTED, cli, imu_simulation
from .cli import envelope, pyplot, remove_stale, save_figure, thin

DEFAULT_DATA = Path(__file__).resolve().parents[1] / "data" / "broad" / "broad_10_slow_translation_A_30s.csv"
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
# Residual blocks and the command-line σ each is weighted with (information = σ⁻² I).
SIGMA_ARGUMENTS = {
    "orientation": "orientation_sigma",
    "position": "position_sigma",
    "gyroscope": "gyro_sigma",
    "accelerometer": "accel_sigma",
}
# A parameter whose std exceeds this is reported as poorly determined (its value is not to be trusted).
POORLY_DETERMINED = {"lever_arm": 0.01, "time_offset": 0.002, "imu_rotation": 0.02, "gravity": 0.02}


def make_spline(group: str, rotations, positions, order: int, dt: float, t0: float, trainable: bool = False):
    """A spline of kind ``group`` ("so3xr3" or "se3") through the poses [[R, p], [0, 1]]."""
    poses = ts.se3.from_rotation_translation(rotations, positions)
    return ts.kind_by_name(group).make_spline(poses, order=order, dt=dt, t0=t0, trainable=trainable)


def robust_loss(args) -> est.RobustLoss | None:
    """The ``--robust`` / ``--robust-scale`` options as a loss (None: least squares)."""
    return {"none": None, "huber": est.HuberLoss(args.robust_scale), "cauchy": est.CauchyLoss(args.robust_scale)}[args.robust]


def initial_parameters(recording: ts.io.Recording, args) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Initial values and spaces of the parameters the options ask for: zero biases, offset and lever
    arm, identity intrinsics, the IMU rotation from the rotation rates (:func:`rotation_from_rates`),
    gravity from the first accelerometer samples (a direction of ``--gravity-magnitude``, or
    ``--gravity free``: a 3-vector)."""
    dtype = torch.float64
    params = {
        "gyro_bias": torch.zeros(3, dtype=dtype),
        "accel_bias": torch.zeros(3, dtype=dtype),
        "gravity": initial_gravity(recording, args.gravity_magnitude),
        "time_offset": torch.zeros(1, dtype=dtype),
    }
    spaces = {"gravity": "sphere" if args.gravity == "direction" else "euclidean"}
    if args.lever_arm:
        params["lever_arm"] = torch.zeros(3, dtype=dtype)
    if args.imu_rotation:
        # From the rates (ω_body = Q ω_imu): the IMU's axes may be turned far from the pose body's
        # (a mocap marker frame), beyond what the solver reaches from the identity.
        t_pose, t_imu = recording.pose_times, recording.imu_times
        params["imu_rotation"] = rotation_from_rates(t_imu, recording.imu.gyro, t_pose, recording.poses.rotations())
        spaces["imu_rotation"] = "rotation"
    if args.intrinsics:
        params["gyro_intrinsics"] = torch.tensor(est.IDENTITY_INTRINSICS, dtype=dtype)
        params["accel_intrinsics"] = torch.tensor(est.IDENTITY_INTRINSICS, dtype=dtype)
    return params, spaces


def _require_imu(recording: ts.io.Recording) -> None:
    if recording.imu is None or len(recording.imu) == 0:
        raise ValueError(f"{recording.source}: no IMU samples to fit (for a bag, name the topic with --imu-topic)")


def knot_spacing(recording: ts.io.Recording, args) -> tuple[float, str]:
    """The knot spacing (s, before build_problem's whole-segment adjustment) and a line saying why.

    ``--dt auto`` (the default): :func:`torchspline.fitting.suggest_imu_dt` on the gyroscope and
    accelerometer samples the fit uses (the window, less the --max-time-offset margins); a number:
    that spacing as given."""
    if args.dt != "auto":
        return cli.knot_spacing_option(args.dt, None, None, None, args.order)
    _require_imu(recording)
    t, margin = recording.imu_times, args.max_time_offset
    if recording.poses is not None and len(recording.poses) >= 2:
        t_pose = recording.pose_times
        used = (t >= float(t_pose[0]) + margin) & (t <= float(t_pose[-1]) - margin)
    else:
        used = torch.ones_like(t, dtype=torch.bool)  # build_problem reports the missing poses
    return cli.knot_spacing_option(args.dt, t[used], recording.imu.gyro[used], recording.imu.accel[used], args.order)


def build_problem(recording: ts.io.Recording, args, dt: float | None = None) -> est.Problem:
    """The spline (initialized from the poses), the four residual blocks and the parameters.

    dt: the knot spacing before the whole-segment adjustment (default: :func:`knot_spacing`)."""
    _require_imu(recording)
    if recording.poses is None or len(recording.poses) < 2:
        raise ValueError(f"{recording.source}: fewer than two poses to fit (for a bag, --pose-topic; for EuRoC, --pose-sensor)")
    if not recording.poses.has_orientation:
        raise ValueError(
            f"{recording.source}: the pose stream has positions only (a laser tracker?): the fit needs orientations "
            "(EuRoC: --pose-sensor state_groundtruth_estimate0 or vicon0)"
        )
    k, margin = args.order, args.max_time_offset
    t_pose, t_imu_all = recording.pose_times, recording.imu_times
    t_first, t_last = float(t_pose[0]), float(t_pose[-1])
    # The spline spans exactly the poses: its end knots are weakly observed already (their largest
    # weight is 1/(k-1)! at the very end), and knots beyond the data would not be observed at all.
    # dt is adjusted slightly so that a whole number of segments fits.
    if dt is None:
        dt = knot_spacing(recording, args)[0]
    segments = max(1, round((t_last - t_first) / dt))
    t0, dt = t_first, (t_last - t_first) / segments
    num_knots = segments + k - 1
    rotations, positions = initial_knots(recording, knot_times(t0, dt, num_knots, k))
    spline = make_spline(args.group, rotations, positions, k, dt, t0)
    loss = robust_loss(args)
    # IMU samples within the largest allowed |τ| of either end are left out, so that t + τ stays
    # inside the spline while τ is estimated; the poses cover the whole range.
    imu = (t_imu_all >= t_first + margin) & (t_imu_all <= t_last - margin)
    t_imu = t_imu_all[imu]
    gyro, accel = recording.imu.gyro[imu], recording.imu.accel[imu]
    params, spaces = initial_parameters(recording, args)
    sensor = {"rotation": "imu_rotation" if args.imu_rotation else None}
    residuals = [
        est.OrientationResidual(t_pose, recording.poses.quaternion, information=args.orientation_sigma**-2, name="orientation"),
        est.PositionResidual(t_pose, recording.poses.position, information=args.position_sigma**-2, name="position"),
        est.GyroscopeResidual(
            t_imu,
            gyro,
            bias="gyro_bias",
            intrinsics="gyro_intrinsics" if args.intrinsics else None,
            time_offset="time_offset",
            information=args.gyro_sigma**-2,
            loss=loss,
            name="gyroscope",
            **sensor,
        ),
        est.AccelerometerResidual(
            t_imu,
            accel,
            bias="accel_bias",
            gravity="gravity",
            lever_arm="lever_arm" if args.lever_arm else None,
            intrinsics="accel_intrinsics" if args.intrinsics else None,
            time_offset="time_offset",
            information=args.accel_sigma**-2,
            loss=loss,
            name="accelerometer",
            **sensor,
        ),
    ]
    unknown = set(args.fix) - set(params)
    if unknown:
        raise ValueError(
            f"--fix names parameters this model does not have: {sorted(unknown)} (see --lever-arm, --imu-rotation, --intrinsics)"
        )
    return est.Problem(spline, residuals, params, fixed=args.fix, spaces=spaces)


def peak_memory_mb() -> float:
    """The process's peak resident memory so far [MB] (Linux reports ru_maxrss in kB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _rms(x: torch.Tensor) -> float:
    """sqrt(mean ‖r‖²) over the rows of x (M, m)."""
    return float(x.pow(2).sum(-1).mean().sqrt())


def residual_table(problem: est.Problem) -> dict[str, torch.Tensor]:
    """Block name → its residuals (M, m) at the current estimate."""
    return {res.name: problem.residual_values(res) for res in problem.residuals}


def _variable_labels(problem: est.Problem) -> list[str]:
    """A label per extra variable in tangent order (e.g. "gravity[0]", "lever_arm[2]")."""
    labels = [""] * problem.num_extra
    for name, sl in problem.parameter_slices().items():
        for i in range(sl.stop - sl.start):
            labels[sl.start + i] = f"{name}[{i}]"
    return labels


def finite_or_none(x: float) -> float | None:
    """JSON has no inf / NaN: undetermined values are written as null."""
    return x if math.isfinite(x) else None


def uncertainty_summary(problem: est.Problem, result: est.SolverResult) -> dict:
    """std per parameter (tangent coordinates: vectors in their units, gravity direction and IMU
    rotation in rad), the correlation matrix with its variable labels, the variance factor, and
    the parameters whose std exceeds POORLY_DETERMINED; std_misfit in the same layout, the
    misfit-aware std over time segments (est.misfit_uncertainty), with what it is."""
    u = result.uncertainty
    if u is None:
        unavailable = result.uncertainty_unavailable or "no free extra parameters"
        return {
            "std": {},
            "std_misfit": {},
            "std_misfit_about": unavailable,
            "correlation": None,
            "variance_factor": None,
            "poorly_determined": [],
            "uncertainty_unavailable": unavailable,
        }
    std = {name: [finite_or_none(float(v)) for v in sd] for name, sd in u.std.items()}
    poorly = []
    for name, sd in u.std.items():
        limit = POORLY_DETERMINED.get(name)
        if name in u.unobservable() or (limit is not None and float(sd.max()) > limit):
            poorly.append(
                f"{name}: std {float(sd.max()):.3g} (above {limit:g})" if limit else f"{name}: not determined by the data"
            )
    correlation = [[finite_or_none(float(v)) for v in row] for row in u.correlation]
    std_misfit = {name: [finite_or_none(float(v)) for v in sd] for name, sd in u.misfit_std.items()}
    m = u.misfit
    if m is None or m.covariance is None:
        about = f"unavailable: {m.unavailable if m is not None else 'not computed'}"
    else:
        about = (
            f"sandwich over {m.segments} segments of {m.segment_seconds:.3g} s (knots eliminated, calibrated for what "
            "the fit absorbs): covers residuals correlated within a segment and model errors that vary between "
            "segments, not an error common to all of them; the formal std assume white noise"
        )
    return {
        "std": std,
        "std_misfit": std_misfit,
        "std_misfit_about": about,
        "correlation": {"variables": _variable_labels(problem), "matrix": correlation},
        "variance_factor": u.variance_factor,
        "poorly_determined": poorly,
    }


def summarize(
    problem: est.Problem, result: est.SolverResult, recording: ts.io.Recording, args, seconds: float, noise=None
) -> dict:
    r = residual_table(problem)
    params = problem.parameters
    p = {name: value.tolist() for name, value in params.items()}
    blocks = {res.name: res for res in problem.residuals}
    prior = {name: getattr(args, attr) for name, attr in SIGMA_ARGUMENTS.items()}
    summary = {
        "data": str(args.data),
        "group": args.group,
        "order": args.order,
        "dt": problem.spline.dt,
        "num_knots": problem.spline.num_knots,
        "format": recording.format,
        "duration_s": float(recording.pose_times[-1] - recording.pose_times[0]),
        "requested_duration_s": args.duration,  # --duration (None: all); duration_s is what the data had
        "imu_samples": len(recording.imu),
        "poses": len(recording.poses),
        # Rows with non-finite values the reader left out (in the whole file), and rows the blocks skipped.
        "dropped_when_read": {"imu": recording.imu.dropped, "poses": recording.poses.dropped},
        "rows_skipped": {name: res.num_dropped for name, res in blocks.items()},
        "model": {
            "gravity": args.gravity,
            "gravity_magnitude": args.gravity_magnitude if args.gravity == "direction" else None,
            "lever_arm": args.lever_arm,
            "imu_rotation": args.imu_rotation,
            "intrinsics": args.intrinsics,
            "fixed": list(args.fix),
        },
        "gyro_rms": _rms(r["gyroscope"]),
        "accel_rms": _rms(r["accelerometer"]),
        "orientation_rms_rad": _rms(r["orientation"]),
        "position_rms_m": _rms(r["position"]),
        "time_offset_s": p["time_offset"][0],
        "gyro_bias": p["gyro_bias"],
        "accel_bias": p["accel_bias"],
        "gravity": p["gravity"],
        "gravity_norm": float(params["gravity"].norm()),
        "lever_arm_m": p.get("lever_arm"),
        # The same fit with the lever-arm terms taken out of the accelerometer model (None without one).
        "accel_rms_without_lever_terms": _rms(lever_arm_residuals(problem)[1]) if "lever_arm" in params else None,
        "iterations": result.num_iterations,
        "seconds": seconds,
        "initial_cost": result.initial_cost,
        "final_cost": result.cost,
        "termination": result.termination,
        "converged": result.converged,
        "cost_per_block": problem.residual_costs(),
        "sigmas": {
            "orientation_rad": args.orientation_sigma,
            "position_m": args.position_sigma,
            "gyro_rad_s": args.gyro_sigma,
            "accel_m_s2": args.accel_sigma,
        },
        "robust_loss": args.robust,
        **uncertainty_summary(problem, result),
        "log": [vars(it) for it in result.iterations],
    }
    if "imu_rotation" in params:
        summary["imu_rotation"] = p["imu_rotation"]
        summary["imu_rotation_vector_rad"] = ts.so3.log(params["imu_rotation"]).tolist()
    if args.intrinsics:
        summary["gyro_intrinsics"] = est.triangular(params["gyro_intrinsics"]).tolist()
        summary["accel_intrinsics"] = est.triangular(params["accel_intrinsics"]).tolist()
    if noise is not None:
        # σ̂ in the units of the σ options; redundancy: the degrees of freedom each block kept.
        summary["sigma"] = {name: prior[name] * noise.scale[name] for name in SIGMA_ARGUMENTS}
        summary["sigma_estimation"] = {
            "converged": noise.converged,
            "rounds": len(noise.history),
            "redundancy": noise.redundancy,
            "observations": noise.observations,
            "history": [{name: prior[name] * h[name] for name in SIGMA_ARGUMENTS} for h in noise.history],
        }
    return summary


def progress_callback(total: int, enabled: bool, label: str = "analytic"):
    """Solver iterations on stderr (cost and damping with each): a tqdm bar on a terminal, a plain
    line per iteration in a log (:func:`torchspline.progress.progress`); a no-op when disabled."""
    if not enabled:
        return None, lambda: None
    bar = cli.progress(total, f"Levenberg–Marquardt ({label})", unit="it", every=1)

    def update(log):
        bar.update(1)
        bar.set_postfix(
            cost=f"{log.cost:.6g}",
            damping=f"{log.damping:.1e}",
            solve=f"{log.solve_seconds:.2f}s",
            linearize=f"{log.linearize_seconds + log.cost_seconds:.2f}s",
        )

    return update, bar.close


def fit(problem: est.Problem, args, jacobians: str = "analytic", progress: bool = True) -> tuple[est.SolverResult, float]:
    callback, close = progress_callback(args.max_iterations, progress, jacobians)
    tic = time.perf_counter()
    result = est.solve(
        problem,
        jacobians=jacobians,
        max_iterations=args.max_iterations,
        callback=callback,
        function_tolerance=args.function_tolerance,
    )
    seconds = time.perf_counter() - tic
    close()
    return result, seconds


def pose_prefit(problem: est.Problem, args) -> est.SolverResult:
    """The spline fitted to the motion capture alone (orientation and position blocks, no
    parameters), in place: the starting point of the full fit (``--init poses``). The knots start at
    the nearest mocap samples, so the first full iterations would otherwise spend themselves on the
    trajectory, and how many they need grows with the recording."""
    poses = [res for res in problem.residuals if res.name in ("orientation", "position")]
    return est.solve(
        est.Problem(problem.spline, poses), max_iterations=args.init_iterations, function_tolerance=1e-6, covariance=False
    )


def fit_with_noise_estimation(problem: est.Problem, args, progress: bool = True) -> tuple[est.NoiseEstimate, float]:
    """Variance-component estimation (:func:`~torchspline.estimation.estimate_noise`): fit,
    re-estimate each block's σ from its residuals and redundancy, reweight, refit."""

    def report(round_, scale):
        if progress:
            sigmas = ", ".join(f"{name} {getattr(args, attr) * scale[name]:.3g}" for name, attr in SIGMA_ARGUMENTS.items())
            print(f"  noise round {round_}: σ = {sigmas}", file=sys.stderr)

    tic = time.perf_counter()
    noise = est.estimate_noise(
        problem,
        rounds=args.noise_rounds,
        callback=report,
        max_iterations=args.max_iterations,
        function_tolerance=args.function_tolerance,
    )
    return noise, time.perf_counter() - tic


def adam_fit(initial: est.Problem, args, progress: bool = False) -> dict:
    """Adam on the same cost from the same start: a trainable copy of the spline, and each free
    parameter as its space's retraction of a leaf tangent step (so gravity stays on its sphere).

    The learning rates are per group (knot tangents, biases, lever arm, intrinsics, rotations
    ``--adam-lr``, a free gravity vector 10×, the time offset 0.1×), since Adam's steps are about lr
    in every coordinate whatever its scale."""
    s0 = initial.spline
    spline = s0.kind.make_spline(s0.knots, order=s0.order, dt=s0.dt, t0=s0.t0, trainable=True)
    knot_params = list(spline.parameters())
    start, spaces = initial.parameters, initial.spaces
    steps = {n: start[n].new_zeros(spaces[n].tangent_dim(start[n])).requires_grad_(True) for n in initial.free}

    def current() -> dict[str, torch.Tensor]:
        return {n: spaces[n].retract(v, steps[n]) if n in steps else v for n, v in start.items()}

    def rate(name: str) -> float:
        if name == "time_offset":
            return 0.1 * args.adam_lr
        if name == "gravity" and spaces[name].name == "euclidean":
            return 10 * args.adam_lr
        return args.adam_lr

    optimizer = torch.optim.Adam(
        [{"params": knot_params, "lr": args.adam_lr}] + [{"params": [h], "lr": rate(n)} for n, h in steps.items()]
    )
    bar = cli.progress(args.adam_steps, "Adam", unit="step", enabled=progress)
    costs, stopped, tic = [], "", time.perf_counter()
    for step in range(args.adam_steps):
        optimizer.zero_grad()
        params = current()
        try:
            cost = sum(res.cost(res.residuals(spline, params)) for res in initial.residuals)
        except est.TimeOutOfRange as error:
            stopped = str(error)
            break
        cost.backward()
        optimizer.step()
        costs.append(float(cost.detach()))
        bar.update(1)
        bar.set_postfix(cost=f"{costs[-1]:.6g}")
        if step % 50 == 49:
            spline.retract_()
    bar.close()
    seconds = time.perf_counter() - tic
    with torch.no_grad():
        params = current()
        final = float(sum(res.cost(res.residuals(spline, params)) for res in initial.residuals))
    return {
        "steps": len(costs),
        "seconds": seconds,
        "final_cost": final,
        "cost_curve": costs,
        "stopped_early": stopped,
        "time_offset_s": float(params["time_offset"]),
        "gyro_bias": params["gyro_bias"].tolist(),
    }


def compare(initial: est.Problem, analytic: est.SolverResult, analytic_seconds: float, args) -> dict:
    """LM with analytic Jacobians (done), LM with jacfwd Jacobians, and Adam — same data, same start."""
    problem = copy.deepcopy(initial)
    result, seconds = fit(problem, args, jacobians="autograd", progress=not args.quiet)
    adam = adam_fit(initial, args, progress=not args.quiet)
    return {
        "lm_analytic": {"seconds": analytic_seconds, "final_cost": analytic.cost, "iterations": analytic.num_iterations},
        "lm_autograd": {
            "seconds": seconds,
            "final_cost": result.cost,
            "iterations": result.num_iterations,
            "time_offset_s": float(problem.parameters["time_offset"]),
        },
        "adam": adam,
    }


# The figures' layout: matplotlib's constrained layout, computed once while drawing (tight_layout
# measured every text a second time: ~1 s of the six plots of a 185 s trial).
LAYOUT = "constrained"

# Every file plot() may write in --out (accelerometer_lever_arm.png with a lever arm only); a run
# without it removes those of an earlier run (--no-plots: all of them).
PLOT_FILES = (
    "trajectory.png",
    "gyroscope.png",
    "accelerometer.png",
    "residual_histograms.png",
    "accelerometer_lever_arm.png",
    "convergence.png",
)


def plot(
    problem: est.Problem, recording: ts.io.Recording, result: est.SolverResult, out: Path, comparison: dict | None = None
) -> list[str]:
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    spline, params = problem.spline, problem.parameters
    t = recording.pose_times
    position, quaternion = recording.poses.position, recording.poses.quaternion
    tau = float(params["time_offset"])
    rel = (t - t[0]).numpy()
    with torch.no_grad():
        dense_t = torch.linspace(float(t[0]), float(t[-1]), 4000, dtype=t.dtype)
        dense = spline.evaluate(dense_t, derivatives=0).value
        blocks = {res.name: res for res in problem.residuals}
        residuals = residual_table(problem)
        imu = {}  # name -> (times, measured, predicted measurement = measured + residual)
        for name in ("gyroscope", "accelerometer"):
            res = blocks[name]
            imu[name] = ((res.times - t[0]).numpy(), res.measured, res.measured + residuals[name])
    files = []
    dense_rel = (dense_t - t[0]).numpy()

    # The fit follows the mocap to a fraction of a line width, so the mocap samples are drawn as
    # wide light-grey dots underneath and the spline as a thin line on top: the grey shows on both
    # sides of every curve (the fit's RMS, too small to see here, is in the legend).
    mocap_style = {"marker": "o", "ls": "none", "ms": 3.5, "mew": 0, "color": "0.72", "zorder": 1}
    spline_lw = 0.8
    position_rms_mm, orientation_rms_mrad = 1e3 * _rms(residuals["position"]), 1e3 * _rms(residuals["orientation"])
    fig = plt.figure(figsize=(14, 5))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    ax.plot(*thin(*position.T.numpy()), **{**mocap_style, "ms": 2.5}, label="motion capture (grey dots)")
    ax.plot(*dense[:, :3, 3].T.numpy(), lw=spline_lw, color="C3", zorder=2, label="spline (thin red line)")
    ax.set_xlabel("x [m]", labelpad=6), ax.set_ylabel("y [m]", labelpad=6), ax.set_zlabel("z [m]", labelpad=2)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(nbins=4))  # the 3-D axes are short: fewer labels, none overlapping
    ax.tick_params(labelsize=8)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("position (ENU)")
    ax = fig.add_subplot(1, 3, 2)
    for i, c in enumerate("xyz"):
        ax.plot(*thin(rel, position[:, i].numpy()), **mocap_style)
        ax.plot(dense_rel, dense[:, i, 3].numpy(), lw=spline_lw, zorder=2, label=f"spline {c}")
    ax.plot([], [], **mocap_style, label=f"motion capture\n(fit RMS {position_rms_mm:.2f} mm)")
    ax.set_xlabel("t − t₀ [s]"), ax.set_ylabel("position [m]"), ax.legend(fontsize=8)
    ax.set_title("position: spline (lines) on mocap (grey)")
    ax = fig.add_subplot(1, 3, 3)
    mocap_rv = ts.so3.log(ts.so3.from_quaternion(quaternion / quaternion.norm(dim=-1, keepdim=True)))
    spline_rv = ts.so3.log(dense[:, :3, :3])
    for i, c in enumerate("xyz"):
        ax.plot(*thin(rel, mocap_rv[:, i].numpy()), **mocap_style)
        ax.plot(dense_rel, spline_rv[:, i].numpy(), lw=spline_lw, zorder=2, label=f"spline log(R)_{c}")
    ax.plot([], [], **mocap_style, label=f"motion capture\n(fit RMS {orientation_rms_mrad:.2f} mrad)")
    ax.set_xlabel("t − t₀ [s]"), ax.set_ylabel("rad"), ax.legend(fontsize=8)
    ax.set_title("orientation (rotation vector): spline on mocap")
    fig.tight_layout()
    fig.subplots_adjust(wspace=0.3)  # tight_layout does not see the 3-D panel's z label: room beside it
    files.append(save_figure(fig, out / "trajectory.png"))

    for name, unit in (("gyroscope", "rad/s"), ("accelerometer", "m/s²")):
        times, measured, predicted = imu[name]
        # Left: the whole window; right: 2 s from its middle, where the two curves can be told apart.
        fig, axes = plt.subplots(3, 2, layout=LAYOUT, figsize=(14, 7), sharex="col", gridspec_kw={"width_ratios": (2, 1)})
        middle = 0.5 * float(times[-1])
        zoom = (times >= middle - 1) & (times <= middle + 1)
        for i, c in enumerate("xyz"):
            for ax, rows in ((axes[i, 0], slice(None)), (axes[i, 1], zoom)):
                ax.plot(*envelope(times[rows], measured[rows, i].numpy()), lw=0.6, color="0.5", label="measured")
                ax.plot(*envelope(times[rows], predicted[rows, i].numpy()), lw=1.0, color="C0", label="predicted (spline + bias)")
            axes[i, 0].set_ylabel(f"{c} [{unit}]")
        axes[0, 1].legend(loc="upper right", fontsize=8)
        axes[0, 0].set_title(f"{name}: measured vs predicted (τ = {1e3 * tau:.2f} ms)")
        axes[0, 1].set_title("2 s zoom")
        axes[-1, 0].set_xlabel("t − t₀ [s]"), axes[-1, 1].set_xlabel("t − t₀ [s]")
        files.append(save_figure(fig, out / f"{name}.png"))

    fig, axes = plt.subplots(1, 4, layout=LAYOUT, figsize=(15, 3.6))
    # Small residuals in mrad and mm (in rad and m their tick labels, e.g. −0.0004, run into each
    # other); at most 6 ticks a panel.
    units = {"gyroscope": ("rad/s", 1), "accelerometer": ("m/s²", 1), "orientation": ("mrad", 1e3), "position": ("mm", 1e3)}
    for ax, name in zip(axes, ("gyroscope", "accelerometer", "orientation", "position")):
        r = residuals[name]
        unit, scale = units[name]
        for i, c in enumerate("xyz"):
            ax.hist(scale * r[:, i].numpy(), bins=80, histtype="step", label=c)
        ax.xaxis.set_major_locator(MaxNLocator(nbins=5))
        ax.set_title(f"{name} residual"), ax.set_xlabel(unit), ax.legend(fontsize=8)
    files.append(save_figure(fig, out / "residual_histograms.png"))

    if "lever_arm" in params:
        files.append(plot_lever_arm(problem, float(t[0]), out))
    else:
        remove_stale(out, ["accelerometer_lever_arm.png"])  # of an earlier run with a lever arm

    fig, ax = plt.subplots(layout=LAYOUT, figsize=(7, 4))
    ax.semilogy(
        [0] + [it.iteration for it in result.iterations],
        [result.initial_cost] + [it.cost for it in result.iterations],
        "o-",
        label="LM (analytic)",
    )
    ax.set_xlabel("iteration"), ax.set_ylabel("cost ½Σρ(rᵀWr)"), ax.set_title("convergence")
    if comparison:
        curve = comparison["adam"]["cost_curve"]
        ax2 = ax.twiny()
        ax2.semilogy(range(1, len(curve) + 1), curve, color="C1", lw=1, label="Adam (top axis: steps)")
        ax2.set_xlabel("Adam step")
        ax2.legend(loc="upper right")
    ax.legend(loc="center right")
    files.append(save_figure(fig, out / "convergence.png"))
    return files


def simulated_recording(args) -> tuple[ts.io.Recording, dict[str, torch.Tensor], dict[str, float]]:
    """``--simulate SEED``: a trial with a known calibration (:mod:`train.imu_simulation`); what the
    model does not estimate is ideal in the simulation (no lever arm, Q = I, T = I)."""
    calibration = imu_simulation.Calibration().ideal(
        lever_arm=not args.lever_arm, rotation=not args.imu_rotation, intrinsics=not args.intrinsics
    )
    calibration.gravity = calibration.gravity * (args.gravity_magnitude / calibration.gravity.norm())
    trial, calibration, noise = imu_simulation.simulate_trial(
        args.simulate,
        duration=args.duration or 10.0,
        rate=args.simulate_rate,
        calibration=calibration,
        rotation_step=0.0 if args.simulate_motion == "translation" else 0.5,
    )
    return trial.recording("simulated"), calibration.as_dict(), noise.as_dict()


def simulation_errors(problem: est.Problem, result: est.SolverResult, truth: dict[str, torch.Tensor]) -> dict:
    """Per free parameter: the error in its tangent coordinates (the step from the estimate to the
    truth) and z = error / std (|z| of a few at most when the reported std is right)."""
    errors, z = {}, {}
    std = result.std
    for name in problem.free:
        space, estimate = problem.spaces[name], problem.parameters[name]
        error = space.local(truth[name].to(estimate.dtype), estimate)
        errors[name] = error.tolist()
        if name in std:
            z[name] = [finite_or_none(float(e / s)) for e, s in zip(error, std[name])]
    return {"error": errors, "z": z}


@torch.no_grad()
def lever_arm_residuals(problem: est.Problem) -> tuple[torch.Tensor, torch.Tensor]:
    """The accelerometer residual (M, 3) with the estimated lever arm, and with its terms removed
    (r = 0, everything else as fitted): what the centripetal and tangential terms explain."""
    accel = next(res for res in problem.residuals if res.name == "accelerometer")
    params = problem.parameters
    with_arm = problem.residual_values(accel)
    without = problem.residual_values(accel, {**params, "lever_arm": torch.zeros_like(params["lever_arm"])})
    return with_arm, without


def plot_lever_arm(problem: est.Problem, t0: float, out: Path) -> str:
    """The accelerometer residual with the estimated lever arm and with its terms removed."""
    plt = pyplot()
    accel = next(res for res in problem.residuals if res.name == "accelerometer")
    params = problem.parameters
    with_arm, without = lever_arm_residuals(problem)
    t = (accel.times - t0).numpy()
    lever_mm = [round(1e3 * float(v), 1) for v in params["lever_arm"]]
    fig, axes = plt.subplots(2, 1, layout=LAYOUT, figsize=(12, 6), gridspec_kw={"height_ratios": (2, 1)})
    for r, label, color in (
        (without, "without the lever-arm terms", "C3"),
        (with_arm, f"with lever arm r = {lever_mm} mm", "C0"),
    ):
        norm = r.norm(dim=-1).numpy()
        axes[0].plot(*envelope(t, norm), lw=0.5, color=color, alpha=0.8, label=f"{label}: RMS {_rms(r):.3f} m/s²")
        axes[1].hist(norm, bins=100, histtype="step", color=color, label=label)
    axes[0].set_xlabel("t − t₀ [s]"), axes[0].set_ylabel("|accelerometer residual| [m/s²]")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("accelerometer residual: what the IMU's lever arm (ω̇ × r + ω × (ω × r)) explains")
    axes[1].set_xlabel("|residual| [m/s²]"), axes[1].set_yscale("log"), axes[1].legend(fontsize=8)
    return save_figure(fig, out / "accelerometer_lever_arm.png")


def check_window(recording: ts.io.Recording, start: float | None, duration: float | None) -> list[str]:
    """Warnings about ``--start`` / ``--duration`` (seconds since the recording's first stamp)
    against what the recording holds: a ``--duration`` longer than the poses after ``--start`` is
    reported (the fit then uses what there is); a ``--start`` at or after the end, or after the last
    pose (the fit spans the poses), raises ValueError."""
    streams = [s for s in (recording.imu, recording.poses) if s is not None and len(s)]
    if not streams or (start is None and duration is None):
        return []
    first = min(float(ts.seconds_since(s.stamps_ns[:1], recording.origin_ns)) for s in streams)
    end = max(float(ts.seconds_since(s.stamps_ns[-1:], recording.origin_ns)) for s in streams)
    clock = f"--start counts from the recording's first stamp, {recording.origin_ns / 1e9:.6g} s on its clock"
    if start is not None and start >= end:
        raise ValueError(
            f"--start {start:g} s is {'after' if start > end else 'at'} the recording's end at {end:.1f} s ({clock})"
        )
    if recording.poses is None or len(recording.poses) == 0:
        return []  # build_problem reports the missing poses
    pose_times = recording.pose_times
    pose_end = float(pose_times[-1])
    if start is not None and start >= pose_end:
        raise ValueError(
            f"--start {start:g} s is after the recording's last pose at {pose_end:.1f} s: the fit spans the poses ({clock})"
        )
    lo = max(first if start is None else start, float(pose_times[0]))
    available = pose_end - lo
    # The last pose stands for one more sample interval: a 30 s file at 100 Hz spans 29.99 s of stamps.
    step = float(pose_times.diff().median()) if len(pose_times) > 1 else 0.0
    if duration is None or duration <= available + 1.5 * step:
        return []
    after = "its start" if start is None else f"--start {start:g} s"
    return [
        f"--duration {duration:g} s asked for, but the recording has only {available:.1f} s after {after}: "
        f"using those {available:.1f} s"
    ]


def load_recording(args, warnings: list[str] | None = None) -> ts.io.Recording:
    """``--data`` in its format (``--format``, detected by default), with the poses of ``--poses``
    instead of its own if given, cut to ``--start`` / ``--duration`` and to the span of the poses.
    What :func:`check_window` reports about the window is printed and appended to ``warnings``."""
    recording = ts.io.load(
        args.data,
        None if args.format == "auto" else args.format,
        imu_topic=args.imu_topic,
        pose_topic=args.pose_topic,
        pose_sensor=args.pose_sensor,
        progress=not args.quiet,
    )
    if args.poses is not None:
        reference = ts.io.load(args.poses, pose_topic=args.pose_topic, pose_sensor=args.pose_sensor, progress=not args.quiet)
        if reference.poses is None:
            raise ValueError(f"{args.poses} holds no poses")
        if recording.imu is not None and len(recording.imu) and len(reference.poses):
            imu, poses = recording.imu.stamps_ns, reference.poses.stamps_ns
            if int(poses[0]) > int(imu[-1]) or int(poses[-1]) < int(imu[0]):
                raise ValueError(
                    f"the poses of {args.poses} ({int(poses[0])}–{int(poses[-1])} ns) and the IMU samples of {args.data} "
                    f"({int(imu[0])}–{int(imu[-1])} ns) do not overlap in time: are they stamped on one clock?"
                )
        recording = recording.with_poses(reference.poses, f"{recording.source} + poses {args.poses}").with_origin()
    print(recording.describe())
    for warning in check_window(recording, args.start, args.duration):
        print(f"warning: {warning}")
        if warnings is not None:
            warnings.append(warning)
    loaded = recording.window(args.start, args.duration)
    recording = loaded.trim_to_poses()
    left_out = len(loaded.imu) - len(recording.imu) if loaded.imu is not None else 0
    if left_out:
        print(f"left out {left_out} IMU samples before the first / after the last pose")
    return recording


def trajectory_errors(problem: est.Problem, recording: ts.io.Recording) -> dict:
    """evo-style APE of the fitted trajectory against the poses it was fitted to (no alignment:
    the same world frame): translation [m] and rotation angle [deg] statistics."""
    reference = recording.poses.matrices()
    with torch.no_grad():
        fitted = ts.metrics.spline_poses(problem.spline, recording.pose_times)
    return {
        "translation_m": ts.metrics.ape(reference, fitted).statistics.as_dict(),
        "rotation_deg": ts.metrics.ape(reference, fitted, relation="rotation_angle_deg").statistics.as_dict(),
    }


def export_tum(problem: est.Problem, recording: ts.io.Recording, path: Path, rate: float | None = None) -> dict:
    """Write the fitted trajectory T_world_body as a TUM file: at the pose stamps, or every 1/rate s
    (rounded to whole nanoseconds) from the first to the last pose, on the pose clock."""
    stamps = recording.poses.stamps_ns
    if rate is not None:
        if rate <= 0:
            raise ValueError(f"--export-rate must be positive, got {rate}")
        step = round(1e9 / rate)
        stamps = torch.arange(int(stamps[0]), int(stamps[-1]) + 1, step, dtype=torch.int64)
    times = ts.seconds_since(stamps, recording.origin_ns)
    with torch.no_grad():
        poses = problem.spline.evaluate(times, derivatives=0).value
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    ts.io.write_tum(path, poses, stamps)
    return {"file": str(path), "poses": len(stamps), "rate_hz": rate}


def parse_args(argv=None):
    p = cli.parser("train.fit_imu", __doc__.split("\n\n")[0])
    p.add_argument(
        "--data",
        type=cli.existing_path,
        default=DEFAULT_DATA,
        metavar="PATH",
        help="the recording: a BROAD trial CSV (or .csv.gz), a EuRoC / ASL folder, a ROS 1 bag (.bag) or a ROS 2 bag (folder) "
        f"(default: the bundled 30 s excerpt, data/broad/{DEFAULT_DATA.name})",
    )
    p.add_argument(
        "--format",
        choices=("auto",) + ts.io.FORMATS + ("bag",),
        default="auto",
        help="the format of --data (auto: from the path and the first line)",
    )
    p.add_argument("--imu-topic", default=None, help="the sensor_msgs/Imu topic of a bag (default: its only one)")
    p.add_argument(
        "--pose-topic", default=None, help="the PoseStamped / TransformStamped / Odometry topic of a bag (default: its only one)"
    )
    p.add_argument(
        "--pose-sensor",
        default=None,
        help="the EuRoC pose folder under mav0 (default: state_groundtruth_estimate0, else vicon0)",
    )
    p.add_argument(
        "--poses",
        type=cli.existing_path,
        metavar="FILE",
        default=None,
        help="take the poses from this file (e.g. a TUM trajectory, stamped on the IMU's clock) instead of from --data",
    )
    p.add_argument("--export-tum", type=Path, default=None, metavar="FILE", help="write the fitted trajectory as a TUM file")
    p.add_argument(
        "--export-rate",
        type=cli.positive_float,
        default=None,
        metavar="HZ",
        help="--export-tum at this rate instead of at the pose stamps",
    )
    p.add_argument("--out", type=Path, default=Path("out/fit_imu"), help="output folder for summary.json and plots")
    p.add_argument("--group", choices=("so3xr3", "se3"), default="so3xr3", help="split SO(3)×R³ or coupled SE(3) spline")
    p.add_argument("--order", type=int, default=5, help="spline order k")
    p.add_argument(
        "--dt",
        type=cli.auto_or_positive_float,
        default="auto",
        metavar="auto|S",
        help="knot spacing [s] (adjusted so whole segments span the data); auto: from the IMU's bandwidth "
        "(torchspline.fitting.suggest_imu_dt; the choice and its reason are printed and in summary.json)",
    )
    p.add_argument(
        "--start",
        type=cli.nonnegative_float,
        default=None,
        help="first sample time to use [s since the recording's first stamp] (default: all)",
    )
    p.add_argument("--duration", type=cli.positive_float, default=None, help="seconds of data to use (default: all)")
    p.add_argument(
        "--max-time-offset",
        type=cli.nonnegative_float,
        default=0.01,
        help="the largest |τ| allowed [s]: IMU samples this close to either end are not used",
    )
    p.add_argument(
        "--gravity",
        choices=("direction", "free"),
        default="direction",
        help="gravity as a direction of fixed magnitude (2 DoF) or a free 3-vector (trades off against the accelerometer bias)",
    )
    p.add_argument("--gravity-magnitude", type=cli.positive_float, default=9.81, help="|g| [m/s²] when --gravity direction")
    p.add_argument(
        "--lever-arm",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="estimate the IMU's position in the marker body (the accelerometer's centripetal and tangential terms)",
    )
    p.add_argument("--imu-rotation", action="store_true", help="also estimate the rotation of the IMU axes in the marker body")
    p.add_argument(
        "--intrinsics",
        action="store_true",
        help="also estimate scale and misalignment (a lower-triangular 3×3 matrix) of the gyroscope and the accelerometer",
    )
    p.add_argument(
        "--estimate-noise",
        action="store_true",
        help="estimate each block's σ from the data (variance-component estimation, several refits); the σ options start it",
    )
    p.add_argument("--noise-rounds", type=cli.positive_int, default=6, help="the most refits of --estimate-noise")
    p.add_argument(
        "--init",
        choices=("nearest", "poses"),
        default="nearest",
        help="start the knots at the nearest mocap samples, or first fit the spline to the motion capture alone "
        "(measured: no fewer full iterations on BROAD, see train/RESULTS.md)",
    )
    p.add_argument("--init-iterations", type=cli.nonnegative_int, default=10, help="the most LM iterations of --init poses")
    p.add_argument(
        "--simulate",
        type=int,
        default=None,
        metavar="SEED",
        help="fit a simulated trial with a known calibration instead of --data (train/imu_simulation.py); "
        "summary.json then has the truth and each parameter's error in std",
    )
    p.add_argument(
        "--truth",
        type=cli.existing_path,
        metavar="FILE",
        default=None,
        help="the ground truth of a simulated --data file (train.simulate_imu writes FILE.truth.json): "
        "summary.json then has each parameter's error in std",
    )
    p.add_argument("--simulate-rate", type=cli.positive_float, default=100.0, help="sample rate of --simulate [Hz]")
    p.add_argument(
        "--simulate-motion",
        choices=("full", "translation"),
        default="full",
        help="--simulate with rotation (about 2 rad/s), or translation only (the lever arm is then unobservable)",
    )
    p.add_argument("--orientation-sigma", type=cli.positive_float, default=0.005, help="mocap orientation noise [rad]")
    p.add_argument("--position-sigma", type=cli.positive_float, default=0.001, help="mocap position noise [m]")
    p.add_argument("--gyro-sigma", type=cli.positive_float, default=0.02, help="gyroscope noise [rad/s]")
    p.add_argument("--accel-sigma", type=cli.positive_float, default=0.2, help="accelerometer noise [m/s²]")
    p.add_argument("--robust", choices=("none", "huber", "cauchy"), default="none", help="robust loss on the IMU residuals")
    p.add_argument(
        "--robust-scale", type=cli.positive_float, default=3.0, help="whitened residual norm where the robust loss bends"
    )
    p.add_argument("--max-iterations", type=cli.nonnegative_int, default=30, help="the most Levenberg–Marquardt iterations")
    p.add_argument(
        "--function-tolerance",
        type=cli.nonnegative_float,
        default=1e-7,
        help="stop when the cost changes by less than this fraction",
    )
    p.add_argument(
        "--fix",
        nargs="*",
        default=[],
        choices=PARAMETERS,
        metavar="NAME",
        help=f"hold parameters at their initial values (zero biases, offset and lever arm, identity intrinsics, the IMU "
        f"rotation from the rotation rates, g from the first accelerometer samples): any of {PARAMETERS}",
    )
    p.add_argument("--compare", action="store_true", help="also run LM with autograd Jacobians and Adam (slow)")
    p.add_argument("--adam-steps", type=cli.positive_int, default=1000, help="Adam steps of --compare")
    p.add_argument("--adam-lr", type=cli.positive_float, default=1e-3, help="Adam learning rate of --compare")
    p.add_argument("--threads", type=cli.positive_int, default=None, help="torch intra-op threads (default: torch's choice)")
    p.add_argument(
        "--no-plots",
        action="store_true",
        help="write summary.json only (and remove this job's plots from an earlier run in --out)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    cli.add_debug(p)
    return p.parse_args(argv)


def main(argv=None) -> dict:
    started = time.perf_counter()
    timing = {"imports": started - STARTED}  # seconds per stage, in summary.json
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    truth, noise_truth, warnings = None, None, []
    if args.simulate is not None:
        recording, truth, noise_truth = simulated_recording(args)
        args.data = f"simulated (seed {args.simulate}, {args.simulate_motion} motion)"
    else:
        if args.truth is not None:
            recorded = json.loads(args.truth.read_text())
            truth = {name: torch.tensor(value, dtype=torch.float64) for name, value in recorded["calibration"].items()}
            noise_truth = recorded["noise"]
        recording = load_recording(args, warnings)
    timing["load"] = time.perf_counter() - started
    tic = time.perf_counter()
    dt, dt_reason = knot_spacing(recording, args)
    timing["knot_spacing"] = time.perf_counter() - tic
    tic = time.perf_counter()
    problem = build_problem(recording, args, dt)
    timing["build"] = time.perf_counter() - tic
    initial = copy.deepcopy(problem) if args.compare else None
    span = float(recording.pose_times[-1] - recording.pose_times[0])
    print(
        f"{len(recording.imu)} IMU samples, {len(recording.poses)} poses, {span:.2f} s; "
        f"{args.group} spline k={args.order}, dt={problem.spline.dt:.5g} s, {problem.spline.num_knots} knots, "
        f"{problem.num_variables} variables\n  knot spacing: {dt_reason}"
    )
    noise, init = None, None
    if args.init == "poses":
        tic = time.perf_counter()
        init = pose_prefit(problem, args)
        init_seconds = time.perf_counter() - tic
        print(f"motion-capture pre-fit: {init.num_iterations} iterations, {init_seconds:.2f} s")
    if args.estimate_noise:
        noise, seconds = fit_with_noise_estimation(problem, args, progress=not args.quiet)
        result = noise.result
    else:
        result, seconds = fit(problem, args, progress=not args.quiet)
    timing["fit"] = seconds - result.uncertainty_seconds
    timing["uncertainty"] = result.uncertainty_seconds
    tic = time.perf_counter()
    summary = summarize(problem, result, recording, args, seconds, noise)
    summary["dt_requested"] = args.dt  # "auto" or the spacing given; "dt" is the one used
    summary["dt_reason"] = dt_reason
    summary["warnings"] = warnings  # about the data window (e.g. a --duration longer than the recording)
    summary["ape"] = trajectory_errors(problem, recording)
    if args.export_tum is not None:
        summary["export"] = export_tum(problem, recording, args.export_tum, args.export_rate)
    summary["peak_memory_mb"] = peak_memory_mb()
    if init is not None:
        summary["init"] = {"iterations": init.num_iterations, "seconds": init_seconds, "cost": init.cost}
    if truth is not None:
        summary["simulation"] = {
            "truth": {name: value.tolist() for name, value in truth.items() if name in problem.parameters},
            "noise": noise_truth,
            **simulation_errors(problem, result, truth),
        }
    if args.compare:
        summary["comparison"] = compare(initial, result, seconds, args)
    args.out.mkdir(parents=True, exist_ok=True)
    timing["summary"] = time.perf_counter() - tic
    tic = time.perf_counter()
    if not args.no_plots:
        summary["plots"] = plot(problem, recording, result, args.out, summary.get("comparison"))
    else:
        removed = remove_stale(args.out, PLOT_FILES)
        if removed:
            print(f"--no-plots: removed {len(removed)} plots of an earlier run from {args.out}")
    timing["plots"] = time.perf_counter() - tic
    timing["total"] = time.perf_counter() - STARTED
    summary["timing_s"] = timing  # imports, load, knot_spacing, build, fit, uncertainty, summary, plots, total
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(result.table())
    print(f"{result.termination} after {result.num_iterations} iterations, {seconds:.2f} s")
    print("  time [s]             " + ", ".join(f"{name} {value:.2f}" for name, value in timing.items()))
    keys = (
        "gyro_rms",
        "accel_rms",
        "orientation_rms_rad",
        "position_rms_m",
        "time_offset_s",
        "gyro_bias",
        "accel_bias",
        "gravity",
        "gravity_norm",
        "lever_arm_m",
        "iterations",
        "seconds",
    )
    for key in keys:
        value = summary[key]
        if value is not None:
            print(f"  {key:20s} {[round(v, 5) for v in value] if isinstance(value, list) else round(value, 6)}")
    ape = summary["ape"]
    print(
        f"  APE (vs the poses)   translation RMSE {1e3 * ape['translation_m']['rmse']:.3f} mm, rotation RMSE {ape['rotation_deg']['rmse']:.4f}°"
    )
    for name, sd in summary["std"].items():
        print(f"  std {name:16s} {[None if v is None else float(f'{v:.3g}') for v in sd]}")
    for name, sd in summary["std_misfit"].items():
        print(f"  std_misfit {name:9s} {[None if v is None else float(f'{v:.3g}') for v in sd]}")
    if summary["std"]:
        print(f"  std_misfit: {summary['std_misfit_about']}")
    if "sigma" in summary:
        print("  estimated σ          " + ", ".join(f"{n} {v:.4g}" for n, v in summary["sigma"].items()))
    if summary.get("uncertainty_unavailable"):
        print(f"  warning: no standard deviations: {summary['uncertainty_unavailable']}")
    for warning in summary["warnings"]:
        print(f"  warning: {warning}")
    for warning in summary["poorly_determined"]:
        print(f"  warning: poorly determined by this data: {warning}")
    if truth is not None:
        for name, z in summary["simulation"]["z"].items():
            print(f"  error/std {name:14s} {[None if v is None else round(v, 2) for v in z]}")
    if args.compare:
        for name, c in summary["comparison"].items():
            print(f"  {name:12s} final cost {c['final_cost']:.6g}  {c['seconds']:.2f} s")
    if "export" in summary:
        print(f"wrote {summary['export']['poses']} poses of the fitted trajectory to {summary['export']['file']} (TUM)")
    print(f"wrote {args.out / 'summary.json'}" + ("" if args.no_plots else " and plots"))
    return summary


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "train.fit_imu"))
