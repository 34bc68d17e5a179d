"""Camera–IMU calibration on a simulated recording: a rolling-shutter camera looking at an
AprilGrid, an IMU, and the extrinsic, time offset, line delay, biases and gravity estimated together.

    python -m train.fit_camera_imu --quick            # 12 s, under a minute
    python -m train.fit_camera_imu                    # 60 s
    python -m train.fit_camera_imu --intrinsics       # also the camera intrinsics (from a 1 % / 3 px error)
    python -m train.fit_camera_imu --seed 3 --out out/fit_camera_imu

The recording comes from :mod:`train.camera_simulation` (IMU at 200 Hz, camera at 20 Hz, 0.5 px
noise, 1 % outliers). The fit starts far from the answer, from the images and the IMU alone:

1. each frame's camera pose T_WC from its corners (:func:`torchspline.targets.target_pose`: a
   homography, then Gauss–Newton);
2. the camera's rotation in the body R_BC from the rotation rates: the gyroscope's ω_B against the
   camera's ω_C between frames (ω_B = R_BC ω_C; Kabsch), the camera centre at the body origin;
3. the body spline fitted to those poses (a pose-only pre-fit), gravity from the first 0.5 s of
   the accelerometer;
4. Levenberg–Marquardt on the reprojection (Huber), gyroscope and accelerometer residuals over the
   knots and R_BC, p_BC, the camera time offset τ, the line delay d, the IMU biases and gravity (a
   direction of 9.81 m/s²) — and the intrinsics with ``--intrinsics``.

The knot spacing: ``--dt auto`` (the default) takes it from the IMU's bandwidth
(:func:`torchspline.fitting.suggest_imu_dt`) on the gyroscope and accelerometer samples of the
whole recording (the simulated IMU here; a calibration is offline, so all of it may be looked at);
``--dt S`` fixes it. Either is adjusted so that whole segments span the IMU samples, and printed,
with ``dt``, ``dt_requested`` and ``dt_reason`` in summary.json.

Writes DIR/summary.json (every estimate with its std and its error against the truth, among them
``extrinsic_rotation_error_rad``, ``extrinsic_translation_error_m``, ``time_offset_error_s``,
``line_delay_error_s``; the reprojection RMS before and after; the goals met or missed) and
DIR/reprojection.png (the reprojection errors before and after).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import torch

import torchspline as ts
import torchspline.estimation as est

from . import camera_simulation, cli
from .cli import pyplot, remove_stale, save_figure
from torchspline.calibration.initialization import gravity_from_accelerometer, initial_knots, knot_times, rotation_from_rates

from .fit_imu import finite_or_none, robust_loss, simulation_errors

F64 = torch.float64
# Goals of the --quick run (the simulated pixel noise is 0.5 px per axis).
GOALS = {
    "extrinsic_rotation_error_rad": 1e-3,
    "extrinsic_translation_error_m": 2e-3,
    "time_offset_error_s": 2e-4,
    "line_delay_error_s": 1e-6,
}
PLOT_FILES = ("reprojection.png",)  # what plot() writes in --out (removed by a --no-plots run)


def observations(rec: camera_simulation.CameraImuRecording) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per observation (frame × corner, NaN pixels included; the residual drops them): frame stamp
    (M,), pixel (M, 2), the corner in the world (M, 3), and whether it is a simulated outlier."""
    F, N = rec.pixels.shape[:2]
    times = rec.frame_times[:, None].expand(F, N).reshape(-1)
    points = rec.target.points.expand(F, N, 3).reshape(-1, 3)
    return times, rec.pixels.reshape(-1, 2), points, rec.outlier.reshape(-1)


def frame_poses(rec, intrinsics: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """T_WC (F', 4, 4) of the frames that see at least 8 corners (their indices (F',)): the world
    is the target's frame, so T_WC = T_CT⁻¹ from :func:`~torchspline.targets.target_pose`, all
    frames in one batched call."""
    kept = torch.nonzero(torch.isfinite(rec.pixels).all(-1).sum(-1) >= 8).flatten()
    if len(kept) < 3:
        raise ValueError(f"only {len(kept)} frames see the target: too few to initialize")
    poses = ts.targets.target_pose(rec.target, rec.pixels[kept], intrinsics)
    return ts.se3.inverse(poses.pose), kept


def knot_spacing(rec: camera_simulation.CameraImuRecording, args) -> tuple[float, str]:
    """The knot spacing (s, before initial_state's whole-segment adjustment) and a line saying why.

    ``--dt auto``: :func:`torchspline.fitting.suggest_imu_dt` on all the recording's gyroscope and
    accelerometer samples (those the fit uses); a number: that spacing as given."""
    return cli.knot_spacing_option(args.dt, rec.imu_times, rec.gyro, rec.accel, args.order)


def initial_state(rec, args, intrinsics: torch.Tensor, dt: float | None = None) -> dict:
    """The start of the fit from the images and the IMU alone (steps 1–3 of the module docstring).

    dt: the knot spacing before the whole-segment adjustment (default: :func:`knot_spacing`)."""
    T_wc, kept = frame_poses(rec, intrinsics)
    frame_times = rec.frame_times[kept]
    # The gyroscope's ω_B = R_BC ω_C: the rotation from the camera's rates to the gyroscope's is R_BCᵀ.
    R_bc = rotation_from_rates(rec.imu_times, rec.gyro, frame_times, T_wc[:, :3, :3]).T
    T_wb = T_wc @ ts.se3.inverse(ts.se3.from_rotation_translation(R_bc, torch.zeros(3, dtype=F64)))
    # The body poses as a pose stream (stamps in ns on the spline's clock), for the knot initializer.
    stamps = torch.round(frame_times * 1e9).to(torch.int64)
    poses = ts.io.Recording.of(None, ts.io.PoseSamples.from_matrices(stamps, T_wb), origin_ns=0)
    k, t_end = args.order, float(rec.imu_times[-1])
    if dt is None:
        dt = knot_spacing(rec, args)[0]
    segments = max(1, round(t_end / dt))
    dt = t_end / segments
    rotations, positions = initial_knots(poses, knot_times(0.0, dt, segments + k - 1, k))
    spline = ts.SO3xR3Spline(rotations, positions, order=k, dt=dt, t0=0.0, trainable=False)
    # Gravity "up" from the first 0.5 s of the accelerometer (the rig moves slowly there: ã ≈ Rᵀ g).
    rows = rec.imu_times < 0.5
    with torch.no_grad():
        R = spline.evaluate(rec.imu_times[rows], derivatives=0).value[:, :3, :3]
    return {
        "spline": spline,
        "rotation": R_bc,
        "gravity": gravity_from_accelerometer(R, rec.accel[rows], 9.81),
        "frames_used": len(kept),
    }


def initial_intrinsics(truth: torch.Tensor) -> torch.Tensor:
    """--intrinsics starts from the truth off by 1 % in the focal lengths, 3 px in the principal
    point and no distortion at all."""
    K = truth.clone()
    K[:2] *= 1.01
    K[2:4] += 3.0
    K[4:] = 0.0
    return K


def build_problem(rec, start: dict, args, intrinsics: torch.Tensor) -> est.Problem:
    times, pixels, points, _ = observations(rec)
    loss = robust_loss(args)
    residuals = [
        est.ReprojectionResidual(
            times,
            pixels,
            points,
            intrinsics="intrinsics" if args.intrinsics else intrinsics,
            rotation="camera_rotation",
            translation="camera_translation",
            time_offset="camera_time_offset",
            line_delay=None if args.global_shutter else "line_delay",
            information=args.pixel_sigma**-2,
            loss=loss,
            name="reprojection",
        ),
        est.GyroscopeResidual(rec.imu_times, rec.gyro, bias="gyro_bias", information=args.gyro_sigma**-2, name="gyroscope"),
        est.AccelerometerResidual(
            rec.imu_times, rec.accel, bias="accel_bias", gravity="gravity", information=args.accel_sigma**-2, name="accelerometer"
        ),
    ]
    params = {
        "camera_rotation": start["rotation"],
        "camera_translation": torch.zeros(3, dtype=F64),
        "camera_time_offset": torch.zeros(1, dtype=F64),
        "gyro_bias": torch.zeros(3, dtype=F64),
        "accel_bias": torch.zeros(3, dtype=F64),
        "gravity": start["gravity"],
    }
    if not args.global_shutter:
        params["line_delay"] = torch.zeros(1, dtype=F64)
    if args.intrinsics:
        params["intrinsics"] = intrinsics
    spaces = {"camera_rotation": "rotation", "gravity": est.Sphere(9.81)}
    return est.Problem(start["spline"], residuals, params, spaces=spaces)


@torch.no_grad()
def reprojection_errors(problem: est.Problem) -> torch.Tensor:
    """(M, 2) reprojection residuals [px] of every kept observation at the current estimate."""
    block = next(res for res in problem.residuals if res.name == "reprojection")
    return block.residuals(problem.spline, problem.parameters)


def _inlier_mask(rec) -> torch.Tensor:
    _, pixels, _, outlier = observations(rec)
    return ~outlier[torch.isfinite(pixels).all(1)]


def rms_per_axis(r: torch.Tensor) -> float:
    """√(mean of u and v residuals²): comparable with the pixel noise σ per axis."""
    return float(r.square().mean().sqrt())


def calibration_errors(problem: est.Problem, truth: camera_simulation.CameraImuTruth) -> dict[str, float]:
    p = problem.parameters
    errors = {
        "extrinsic_rotation_error_rad": float(ts.so3.log(p["camera_rotation"] @ truth.rotation.T).norm()),
        "extrinsic_translation_error_m": float((p["camera_translation"] - truth.translation).norm()),
        "time_offset_error_s": abs(float(p["camera_time_offset"]) - truth.time_offset),
        "line_delay_error_s": abs(float(p["line_delay"]) - truth.line_delay) if "line_delay" in p else abs(truth.line_delay),
        "gyro_bias_error_rad_s": float((p["gyro_bias"] - truth.gyro_bias).norm()),
        "accel_bias_error_m_s2": float((p["accel_bias"] - truth.accel_bias).norm()),
        "gravity_direction_error_rad": float(
            torch.arccos((p["gravity"] @ truth.gravity / (p["gravity"].norm() * truth.gravity.norm())).clamp(-1, 1))
        ),
    }
    if "intrinsics" in p:
        errors["intrinsics_error"] = (p["intrinsics"] - truth.intrinsics).abs().tolist()
    return errors


def plot(rec, before: torch.Tensor, after: torch.Tensor, inlier: torch.Tensor, sigma: float, out: Path) -> str:
    """Reprojection errors before (the initialization) and after the fit: their distribution, the
    error vectors, and the RMS per frame over time."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    # Log bins from the smallest to the largest error there is (both fits), so the axis ends where
    # the data do; errors below 1e-4 px (if any) go into the first bin.
    norms = torch.cat((before.norm(dim=-1), after.norm(dim=-1)))
    norms = norms[torch.isfinite(norms)]
    lo = max(float(norms.min()), 1e-4) if len(norms) else 1e-2
    hi = max(float(norms.max()), 1.01 * lo) if len(norms) else 10.0
    bins = torch.logspace(math.log10(lo), math.log10(hi), 90, dtype=F64).numpy()
    bins[0], bins[-1] = bins[0] * (1 - 1e-9), bins[-1] * (1 + 1e-9)  # the extremes inside, despite rounding
    for r, label, color, digits in ((before, "initial", "C3", 2), (after, "fitted", "C0", 3)):
        axes[0].hist(
            r.norm(dim=-1).clamp(lo).numpy(),
            bins=bins,
            histtype="step",
            color=color,
            label=f"{label}: RMS/axis {rms_per_axis(r[inlier]):.{digits}f} px",
        )
    axes[0].axvline(sigma * math.sqrt(2), color="0.4", ls="--", lw=1, label=f"noise σ√2 = {sigma * math.sqrt(2):.2f} px")
    axes[0].set_xscale("log"), axes[0].set_yscale("log"), axes[0].set_xlim(bins[0] / 1.2, bins[-1] * 1.2)
    axes[0].set_xlabel("|reprojection error| [px]"), axes[0].set_ylabel("observations"), axes[0].legend(fontsize=8)
    axes[0].set_title("reprojection errors (inliers RMS in the legend)")
    a = after.numpy()
    axes[1].plot(a[inlier.numpy(), 0], a[inlier.numpy(), 1], ".", ms=1, alpha=0.3, color="C0", label="inliers")
    axes[1].plot(a[~inlier.numpy(), 0], a[~inlier.numpy(), 1], ".", ms=3, color="C3", label="simulated outliers")
    axes[1].set_xlim(-4, 4), axes[1].set_ylim(-4, 4), axes[1].set_aspect("equal")
    axes[1].set_xlabel("Δu [px]"), axes[1].set_ylabel("Δv [px]"), axes[1].legend(fontsize=8, loc="upper right")
    axes[1].set_title("fitted error vectors (outliers beyond the frame)")
    times, pixels, _, _ = observations(rec)
    t = times[torch.isfinite(pixels).all(1)]
    frames, index = torch.unique(t, return_inverse=True)
    for r, label, color in ((before, "initial", "C3"), (after, "fitted", "C0")):
        sq = torch.zeros(len(frames), dtype=F64).index_add_(0, index[inlier], r[inlier].square().sum(1))
        count = torch.zeros(len(frames), dtype=F64).index_add_(0, index[inlier], torch.ones(int(inlier.sum()), dtype=F64))
        axes[2].semilogy(frames.numpy(), (sq / (2 * count)).sqrt().numpy(), lw=1, color=color, label=label)
    axes[2].axhline(sigma, color="0.4", ls="--", lw=1, label=f"σ = {sigma} px")
    axes[2].set_xlabel("frame time [s]"), axes[2].set_ylabel("RMS per axis [px]"), axes[2].legend(fontsize=8)
    axes[2].set_title("per frame (inliers)")
    fig.tight_layout()
    return save_figure(fig, out / "reprojection.png")


def parse_args(argv=None):
    p = cli.parser("train.fit_camera_imu", __doc__.split("\n\n")[0])
    p.add_argument(
        "--simulate", "--seed", dest="seed", type=int, default=0, metavar="SEED", help="the simulated recording's seed"
    )
    p.add_argument("--quick", action="store_true", help="12 s of data (under a minute)")
    p.add_argument("--duration", type=cli.positive_float, default=None, help="seconds of data (default 60, --quick 12)")
    p.add_argument("--out", type=Path, default=Path("out/fit_camera_imu"), help="output folder for summary.json and plots")
    p.add_argument("--order", type=int, default=5, help="spline order k")
    p.add_argument(
        "--dt",
        type=cli.auto_or_positive_float,
        default="auto",
        metavar="auto|S",
        help="knot spacing [s] (adjusted so whole segments span the data); auto: from the IMU's bandwidth over the "
        "whole recording (torchspline.fitting.suggest_imu_dt; the choice and its reason are printed and in summary.json)",
    )
    p.add_argument(
        "--intrinsics", action="store_true", help="also estimate the camera intrinsics (fx, fy, cx, cy, k1, k2, p1, p2)"
    )
    p.add_argument(
        "--global-shutter", action="store_true", help="simulate a global-shutter camera (d = 0) and fit it without a line delay"
    )
    p.add_argument("--pixel-sigma", type=cli.positive_float, default=0.5, help="reprojection noise [px] (the simulation's)")
    p.add_argument("--gyro-sigma", type=cli.positive_float, default=0.005, help="gyroscope noise [rad/s]")
    p.add_argument("--accel-sigma", type=cli.positive_float, default=0.05, help="accelerometer noise [m/s²]")
    p.add_argument(
        "--robust", choices=("none", "huber", "cauchy"), default="huber", help="robust loss on the reprojection residuals"
    )
    p.add_argument(
        "--robust-scale", type=cli.positive_float, default=3.0, help="whitened residual norm where the robust loss bends"
    )
    p.add_argument("--max-iterations", type=cli.nonnegative_int, default=30, help="the most Levenberg–Marquardt iterations")
    p.add_argument("--threads", type=cli.positive_int, default=None, help="torch intra-op threads (default: torch's choice)")
    p.add_argument(
        "--no-plots",
        action="store_true",
        help="write summary.json only (and remove this job's plots from an earlier run in --out)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    cli.add_debug(p)
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    duration = args.duration or (12.0 if args.quick else 60.0)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    tic = time.perf_counter()
    truth = camera_simulation.CameraImuTruth(line_delay=0.0) if args.global_shutter else None
    rec = camera_simulation.simulate(args.seed, duration, truth=truth)
    simulate_s = time.perf_counter() - tic
    say(
        f"simulated {duration:g} s: {len(rec.imu_times)} IMU samples, {len(rec.frame_times)} frames, {rec.observations} corner observations ({simulate_s:.1f} s)"
    )
    intrinsics = initial_intrinsics(rec.truth.intrinsics) if args.intrinsics else rec.truth.intrinsics
    tic = time.perf_counter()
    dt, dt_reason = knot_spacing(rec, args)
    start = initial_state(rec, args, intrinsics, dt)
    init_s = time.perf_counter() - tic
    spline = start["spline"]
    # On stdout, where the results go: what the spacing was and why belongs with them.
    print(f"knot spacing: dt = {spline.dt:.5g} s, {spline.num_knots} knots; {dt_reason}")
    problem = build_problem(rec, start, args, intrinsics)
    initial_rotation_error = float(ts.so3.log(start["rotation"] @ rec.truth.rotation.T).norm())
    say(
        f"initialized from {start['frames_used']} frames in {init_s:.1f} s: R_BC off by {math.degrees(initial_rotation_error):.2f}°"
    )
    before = reprojection_errors(problem)
    log = (
        (lambda it: say(f"  iteration {it.iteration}: cost {it.cost:.6g}, damping {it.damping:.1e}")) if not args.quiet else None
    )
    tic = time.perf_counter()
    result = est.solve(problem, max_iterations=args.max_iterations, function_tolerance=1e-9, callback=log)
    solve_s = time.perf_counter() - tic
    after = reprojection_errors(problem)
    inlier = _inlier_mask(rec)
    truth_values = rec.truth.as_dict()
    errors = calibration_errors(problem, rec.truth)
    rms_after = rms_per_axis(after[inlier])
    goals = {name: {"error": errors[name], "goal": goal, "met": errors[name] <= goal} for name, goal in GOALS.items()}
    # Not a limit but a consistency check: the fitted RMS per axis (inliers) should match the
    # simulated pixel noise σ to within 10 %, neither above (a poor fit) nor below (overfitting).
    goals["reprojection_rms_within_10_percent"] = {
        "rms_px": rms_after,
        "noise_px": args.pixel_sigma,
        "ratio": rms_after / args.pixel_sigma,
        "range_px": [0.9 * args.pixel_sigma, 1.1 * args.pixel_sigma],
        "met": abs(rms_after / args.pixel_sigma - 1) <= 0.1,
    }
    std = result.std
    summary = {
        "seed": args.seed,
        "duration_s": duration,
        "imu_samples": len(rec.imu_times),
        "frames": len(rec.frame_times),
        "observations": rec.observations,
        "outliers": int(rec.outlier.sum()),
        "knots": problem.spline.num_knots,
        "dt": problem.spline.dt,  # the spacing used, after the whole-segment adjustment
        "dt_requested": args.dt,  # "auto" or the spacing given
        "dt_reason": dt_reason,
        "estimate_intrinsics": args.intrinsics,
        "global_shutter": args.global_shutter,
        "estimates": {name: value.tolist() for name, value in problem.parameters.items()},
        "truth": {name: value.tolist() for name, value in truth_values.items() if name in problem.parameters},
        "std": {name: [finite_or_none(float(v)) for v in sd] for name, sd in std.items()},
        **errors,
        **{f"{name}_in_std": z for name, z in simulation_errors(problem, result, truth_values)["z"].items()},
        "initial_extrinsic_rotation_error_rad": initial_rotation_error,
        "reprojection_rms_px": {
            "initial": rms_per_axis(before[inlier]),
            "fitted": rms_after,
            "fitted_with_outliers": rms_per_axis(after),
        },
        "goals": goals,
        "iterations": result.num_iterations,
        "termination": result.termination,
        "converged": result.converged,
        "initial_cost": result.initial_cost,
        "final_cost": result.cost,
        "seconds": {"simulate": simulate_s, "initialize": init_s, "solve": solve_s},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.no_plots:
        summary["plots"] = [plot(rec, before, after, inlier, args.pixel_sigma, args.out)]
    else:
        remove_stale(args.out, PLOT_FILES)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"{result.termination} after {result.num_iterations} iterations, {solve_s:.1f} s (initialization {init_s:.1f} s)")
    for name, goal in goals.items():
        verdict = "met" if goal["met"] else "MISSED"
        if "rms_px" in goal:
            lo, hi = goal["range_px"]
            print(
                f"  {'reprojection RMS per axis':36s} {goal['rms_px']:.3g} px, {100 * (goal['ratio'] - 1):+.1f}% from the simulated "
                f"noise σ = {goal['noise_px']:g} px (goal: within 10%, {lo:.3g}–{hi:.3g} px): {verdict}"
            )
        else:
            print(f"  {name:36s} {goal['error']:.3g} (goal ≤ {goal['goal']:g}): {verdict}")
    for name in ("camera_time_offset", "line_delay", "camera_translation"):
        if name not in summary["estimates"]:
            continue
        print(
            f"  {name:20s} {[round(v, 7) for v in summary['estimates'][name]]} ± {[float(f'{v:.2g}') for v in summary['std'].get(name, [])]}"
        )
    print(f"wrote {args.out / 'summary.json'}" + ("" if args.no_plots else " and reprojection.png"))
    return summary


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "train.fit_camera_imu"))
