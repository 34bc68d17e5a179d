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
``torchspline.calibration.imu_poses.POORLY_DETERMINED`` are reported (e.g. a lever arm without rotation). ``--estimate-noise``
replaces the σ options by estimates from the data (variance-component estimation). Rows with NaN
(mocap dropouts) are dropped per stream when read.

Writes DIR/summary.json (with the evo-style APE of the fit against the poses) and PNG plots (trajectory, gyroscope, accelerometer, the accelerometer
residual with and without the lever-arm terms, residual histograms, convergence). The std assume
white measurement noise; real residuals are correlated in time (the spline cannot follow every
vibration), so they are lower bounds of the actual uncertainty.

The workflow is the library's (:class:`torchspline.calibration.ImuPoseCalibration`, from an
:class:`~torchspline.calibration.Imu` and a :class:`~torchspline.calibration.PoseSource`); this
module reads the recording, turns the options into :class:`~torchspline.calibration.ImuPoseOptions`,
and writes summary.json, the plots and the TUM file.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import torch

import torchspline as ts
import torchspline.estimation as est
from torchspline.calibration import Imu, PoseSource
from torchspline.calibration.imu_poses import PARAMETERS, ImuPoseCalibration, ImuPoseOptions
from torchspline.calibration.plots import PLOT_FILES
from torchspline.calibration.report import simulation_errors

from . import STARTED, cli, imu_comparison, imu_simulation
from .broad import DEFAULT_DATA
from .cli import remove_stale


def options(args) -> ImuPoseOptions:
    """The session's options from the command line's."""
    return ImuPoseOptions(
        group=args.group,
        order=args.order,
        dt=args.dt,
        max_time_offset=args.max_time_offset,
        gravity=args.gravity,
        gravity_magnitude=args.gravity_magnitude,
        lever_arm=args.lever_arm,
        imu_rotation=args.imu_rotation,
        intrinsics=args.intrinsics,
        fix=tuple(args.fix),
        orientation_sigma=args.orientation_sigma,
        position_sigma=args.position_sigma,
        gyro_sigma=args.gyro_sigma,
        accel_sigma=args.accel_sigma,
        robust=args.robust,
        robust_scale=args.robust_scale,
        max_iterations=args.max_iterations,
        function_tolerance=args.function_tolerance,
        estimate_noise=args.estimate_noise,
        noise_rounds=args.noise_rounds,
        init=args.init,
        init_iterations=args.init_iterations,
    )


def sensors(recording: ts.io.Recording) -> tuple[Imu, PoseSource]:
    """The IMU and the pose stream of a recording, with what to change when one is missing."""
    if recording.imu is None or len(recording.imu) == 0:
        raise ValueError(f"{recording.source}: no IMU samples to fit (for a bag, name the topic with --imu-topic)")
    if recording.poses is None or len(recording.poses) < 2:
        raise ValueError(f"{recording.source}: fewer than two poses to fit (for a bag, --pose-topic; for EuRoC, --pose-sensor)")
    if not recording.poses.has_orientation:
        raise ValueError(
            f"{recording.source}: the pose stream has positions only (a laser tracker?): the fit needs orientations "
            "(EuRoC: --pose-sensor state_groundtruth_estimate0 or vicon0)"
        )
    return Imu.from_recording(recording), PoseSource.from_recording(recording)


def knot_spacing(session: ImuPoseCalibration, args) -> tuple[float, str]:
    """``--dt`` as (spacing [s] before the whole-segment adjustment, a line saying why): ``auto``
    (the default) from the IMU samples the fit uses (:meth:`ImuPoseCalibration.spacing_samples`:
    the window, less the --max-time-offset margins); a number as given."""
    if args.dt != "auto":
        return cli.knot_spacing_option(args.dt, None, None, None, args.order)
    return cli.knot_spacing_option(args.dt, *session.spacing_samples(), args.order)


def peak_memory_mb() -> float:
    """The process's peak resident memory so far [MB] (Linux reports ru_maxrss in kB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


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
    imu, poses = sensors(recording)
    session = ImuPoseCalibration(imu, poses, options(args))
    timing["load"] = time.perf_counter() - started
    tic = time.perf_counter()
    dt, dt_reason = knot_spacing(session, args)
    timing["knot_spacing"] = time.perf_counter() - tic
    tic = time.perf_counter()
    problem = session.build_problem(dt)
    timing["build"] = time.perf_counter() - tic
    initial = copy.deepcopy(problem) if args.compare else None
    span = float(poses.times[-1] - poses.times[0])
    print(
        f"{len(imu)} IMU samples, {len(poses)} poses, {span:.2f} s; "
        f"{args.group} spline k={args.order}, dt={problem.spline.dt:.5g} s, {problem.spline.num_knots} knots, "
        f"{problem.num_variables} variables\n  knot spacing: {dt_reason}"
    )
    fitted = session.solve(problem, progress=not args.quiet, dt_reason=dt_reason)
    result, seconds = fitted.solver, fitted.seconds
    if fitted.init is not None:
        print(f"motion-capture pre-fit: {fitted.init['iterations']} iterations, {fitted.init['seconds']:.2f} s")
    timing.update(fitted.timing)  # fit, uncertainty
    tic = time.perf_counter()
    summary = {
        "data": str(args.data),
        "format": recording.format,
        "requested_duration_s": args.duration,  # --duration (None: all); duration_s is what the data had
        # Rows with non-finite values the reader left out (in the whole file); rows_skipped: those the blocks skipped.
        "dropped_when_read": {"imu": recording.imu.dropped, "poses": recording.poses.dropped},
        **fitted.summary(),
        "warnings": warnings,  # about the data window (e.g. a --duration longer than the recording)
    }
    if args.export_tum is not None:
        summary["export"] = export_tum(problem, recording, args.export_tum, args.export_rate)
    summary["peak_memory_mb"] = peak_memory_mb()
    if truth is not None:
        summary["simulation"] = {
            "truth": {name: value.tolist() for name, value in truth.items() if name in problem.parameters},
            "noise": noise_truth,
            **simulation_errors(problem, result, truth),
        }
    if args.compare:
        summary["comparison"] = imu_comparison.compare(session, initial, result, seconds, args)
    args.out.mkdir(parents=True, exist_ok=True)
    timing["summary"] = time.perf_counter() - tic
    tic = time.perf_counter()
    if not args.no_plots:
        adam = summary["comparison"]["adam"]["cost_curve"] if args.compare else None
        summary["plots"] = fitted.plot(args.out, adam)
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
