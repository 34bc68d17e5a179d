"""Camera–IMU calibration: the extrinsic, time offset (and line delay, intrinsics), IMU biases and
gravity of a rig of an IMU and cameras looking at a calibration target — from Kalibr's files.

    python -m train.fit_camera_imu --corners cam1_corners.csv.gz --imu imu0.csv --target target.yaml \\
        --camchain camchain.yaml [--imu-yaml imu.yaml] [--rolling-shutter] [--intrinsics] --out DIR
    python -m train.fit_camera_imu --simulate 0 --quick      # a simulated rolling-shutter rig, 12 s

Inputs: the target's corners per camera (``--corners``, once per camera of the camchain, in its
order; the layout of :mod:`torchspline.io.corners`) or the images to detect them in (``--images``,
likewise once per camera: a folder, a EuRoC camera folder, a bag — see ``python -m
train.detect_corners``; the corners are cached as DIR/corners_<camera>.csv and reused while newer
than the images and the target), the IMU samples (``--imu``: a EuRoC
``imu0/data.csv``, a EuRoC folder, a ROS bag — anything :func:`torchspline.io.load` reads — on the
cameras' clock), Kalibr's target YAML, Kalibr's camchain YAML (each camera's model, intrinsics and
resolution; a ``T_cam_imu`` there is taken as the first guess) and, optionally, Kalibr's imu.yaml
(the noise densities that weight the IMU residuals; else --gyro-sigma / --accel-sigma).

The start needs nothing else: the camera poses from the corners, the camera's rotation from the
rotation rates, gravity from the accelerometer (see torchspline.calibration.camera_imu). Then one
Levenberg–Marquardt over the IMU trajectory, the extrinsics, time offsets, biases and gravity.

Writes DIR/summary.json — ``T_cam_imu`` (4 × 4, p_cam = T_cam_imu · p_imu), ``timeshift_cam_imu_s``
(t_imu = t_cam + shift), ``line_delay_s`` (0 for a global shutter), ``intrinsics``,
``reprojection_rms_px`` (per coordinate: √(mean of Δu² and Δv²)), ``std`` of each, the biases and
gravity, of the first camera at the top level and of every camera under ``cameras``; the
``systematic`` range: how far the extrinsic moves when the intrinsics are estimated too and when
the knot spacing halves — DIR/camchain-imucam.yaml and DIR/imu.yaml (Kalibr's output files), and
the plots reprojection_<camera>.png and imu.png.

``--simulate SEED`` runs on a simulated recording (train.camera_simulation: IMU at 200 Hz,
a rolling-shutter camera at 20 Hz, 0.5 px noise, 1 % outliers) and compares with its truth:
``extrinsic_rotation_error_rad``, ``extrinsic_translation_error_m``, ``time_offset_error_s``,
``line_delay_error_s`` and the goals met or missed.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import torch

import torchspline as ts
from torchspline.calibration import Camera, Imu
from torchspline.calibration.camera_imu import CameraImuCalibration, CameraImuOptions, reprojection_residuals
from torchspline.calibration.camera_imu_plots import plot_files
from torchspline.calibration.report import finite_or_none, simulation_errors

from . import camera_simulation, cli, corner_detection
from .cli import remove_stale

F64 = torch.float64
# Goals of the simulated --quick run (the simulated pixel noise is 0.5 px per axis).
GOALS = {
    "extrinsic_rotation_error_rad": 1e-3,
    "extrinsic_translation_error_m": 2e-3,
    "time_offset_error_s": 2e-4,
    "line_delay_error_s": 1e-6,
}
SIMULATED_CAMERA = "camera"  # the simulated camera's name: its parameters are camera_rotation, ...


# -- inputs ------------------------------------------------------------------------------------
def load_rig(args) -> tuple[Imu, list[Camera], dict]:
    """The IMU and the cameras of a real recording from the command line's files, and what else
    the imu.yaml holds (its rostopic, …: written back beside the noise)."""
    target = ts.io.read_target_yaml(args.target)
    cameras = ts.io.read_camchain(args.camchain)
    if args.images:
        args.corners = detect_rig(args, cameras)
    if len(args.corners) != len(cameras):
        raise ValueError(
            f"{args.camchain} describes {len(cameras)} camera(s) ({', '.join(c.name for c in cameras)}) but "
            f"{len(args.corners)} corner file(s) were given: one --corners per camera, in the camchain's order"
        )
    noise, imu_extra = (None, {}) if args.imu_yaml is None else ts.io.read_imu_yaml(args.imu_yaml)
    recording = ts.io.load(args.imu)
    imu = Imu.from_recording(recording, noise)
    rigs = []
    for camera, corners in zip(cameras, args.corners):
        observations = ts.io.read_corners(corners, target)
        _check_in_image(observations, camera, corners)
        rolling = args.rolling_shutter or camera.rolling_shutter
        rigs.append(
            camera.with_observations(observations) if rolling == camera.rolling_shutter else _rolling(camera, observations)
        )
    return imu, rigs, imu_extra


def detect_rig(args, cameras: list[Camera]) -> list[Path]:
    """The corner files of ``--images`` (one per camera, in the camchain's order): detected, or
    reused from DIR/corners_<camera>.csv (see train.corner_detection.cached_corners)."""
    if len(args.images) != len(cameras):
        raise ValueError(
            f"{args.camchain} describes {len(cameras)} camera(s) ({', '.join(c.name for c in cameras)}) but "
            f"{len(args.images)} --images were given: one --images per camera, in the camchain's order"
        )
    topics = args.topic or [None] * len(cameras)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    return [
        corner_detection.cached_corners(
            [images],
            args.target,
            args.out,
            camera.name,
            topic=topic,
            rostopic=camera.rostopic,
            size=camera.resolution,
            where=f"{camera.name}'s resolution in {args.camchain}",
            jobs=args.jobs,
            redetect=args.redetect,
            progress=not args.quiet,
            say=say,
        )
        for camera, images, topic in zip(cameras, args.images, topics)
    ]


def _rolling(camera: Camera, observations) -> Camera:
    from dataclasses import replace

    return replace(camera, observations=observations, rolling_shutter=True)


def _check_in_image(observations, camera: Camera, path) -> None:
    """More than 1 % of the corners beyond the camchain's resolution (by 2 px or more): the corners
    are of another camera, or the resolution is wrong — an error before anything is fitted. (A
    few strays are a detector's outliers, which the robust loss takes.)"""
    width, height = camera.resolution
    uv = observations.pixels[observations.seen]
    if len(uv) == 0:
        raise ValueError(f"{path}: no corners")
    outside = (uv[:, 0] < -2) | (uv[:, 0] > width + 2) | (uv[:, 1] < -2) | (uv[:, 1] > height + 2)
    if float(outside.double().mean()) > 0.01:
        u_max, v_max = float(uv[:, 0].max()), float(uv[:, 1].max())
        raise ValueError(
            f"{path}: {int(outside.sum())} of {len(uv)} corners lie outside {camera.name}'s {width} × {height} image (up to "
            f"u = {u_max:.0f}, v = {v_max:.0f} px): corners of another camera, or the camchain's resolution is wrong"
        )


def simulated_rig(args):
    """The IMU and camera of a simulated recording, and the recording (its truth)."""
    truth = camera_simulation.CameraImuTruth(line_delay=0.0) if args.global_shutter else None
    rec = camera_simulation.simulate(args.seed, args.duration or (12.0 if args.quick else 60.0), truth=truth)
    imu = Imu(rec.imu_times, rec.gyro, rec.accel, name="imu0")
    stamps = torch.round(rec.frame_times * 1e9).to(torch.int64)
    observations = ts.targets.TargetObservations(rec.target, stamps, rec.pixels, source="simulation")
    intrinsics = initial_intrinsics(rec.truth.intrinsics) if args.intrinsics else rec.truth.intrinsics
    camera = Camera(
        intrinsics,
        (camera_simulation.WIDTH, camera_simulation.HEIGHT),
        observations,
        name=SIMULATED_CAMERA,
        rolling_shutter=not args.global_shutter,
    )
    return imu, [camera], rec


def initial_intrinsics(truth: torch.Tensor) -> torch.Tensor:
    """--simulate --intrinsics starts from the truth off by 1 % in the focal lengths, 3 px in the
    principal point and no distortion at all."""
    K = truth.clone()
    K[:2] *= 1.01
    K[2:4] += 3.0
    K[4:] = 0.0
    return K


def options_from(args) -> CameraImuOptions:
    return CameraImuOptions(
        order=args.order,
        dt=args.dt,
        estimate_intrinsics=args.intrinsics,
        pixel_sigma=args.pixel_sigma,
        gyro_sigma=args.gyro_sigma,
        accel_sigma=args.accel_sigma,
        robust=args.robust,
        robust_scale=args.robust_scale,
        max_iterations=args.max_iterations,
        bias_dt=args.bias_spline,
    )


def knot_spacing(rec, args) -> tuple[float, str]:
    """The knot spacing (s, before the whole-segment adjustment) and a line saying why: ``--dt
    auto`` from the bandwidth of all the recording's IMU samples, or the number given."""
    return cli.knot_spacing_option(args.dt, rec.imu_times, rec.gyro, rec.accel, args.order)


# -- the simulated run's comparison with its truth ---------------------------------------------
def calibration_errors(result, truth: camera_simulation.CameraImuTruth) -> dict[str, float]:
    p = result.parameters
    name = SIMULATED_CAMERA
    errors = {
        "extrinsic_rotation_error_rad": float(ts.so3.log(p[f"{name}_rotation"] @ truth.rotation.T).norm()),
        "extrinsic_translation_error_m": float((p[f"{name}_translation"] - truth.translation).norm()),
        "time_offset_error_s": abs(float(p[f"{name}_time_offset"]) - truth.time_offset),
        "line_delay_error_s": abs(float(p[f"{name}_line_delay"]) - truth.line_delay)
        if f"{name}_line_delay" in p
        else abs(truth.line_delay),
        "gyro_bias_error_rad_s": float((p["gyro_bias"] - truth.gyro_bias).norm()),
        "accel_bias_error_m_s2": float((p["accel_bias"] - truth.accel_bias).norm()),
        "gravity_direction_error_rad": float(
            torch.arccos((p["gravity"] @ truth.gravity / (p["gravity"].norm() * truth.gravity.norm())).clamp(-1, 1))
        ),
    }
    if f"{name}_intrinsics" in p:
        errors["intrinsics_error"] = (p[f"{name}_intrinsics"] - truth.intrinsics).abs().tolist()
    return errors


def simulation_summary(result, rec, args) -> dict:
    """The comparison with the simulation's truth, the goals, and the inlier RMS against the noise."""
    errors = calibration_errors(result, rec.truth)
    inlier = ~rec.outlier[torch.isfinite(rec.pixels).all(-1)]
    # The residual block keeps the observations in frame-major order of the frames used: the
    # simulation's outlier flags of those frames, in the same order.
    frames = result.session.initial.frames[0].residual_index
    seen = torch.isfinite(rec.pixels[frames]).all(-1)
    inlier = ~rec.outlier[frames][seen]
    after = reprojection_residuals(result.problem, SIMULATED_CAMERA)
    before = result.initial_residuals[SIMULATED_CAMERA]
    rms_after = float(after[inlier].square().mean().sqrt())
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
    truth = rec.truth.as_dict(SIMULATED_CAMERA)
    initial_rotation = result.session.initial.rotations[0]
    return {
        "seed": args.seed,
        "outliers": int(rec.outlier.sum()),
        "truth": {name: value.tolist() for name, value in truth.items() if name in result.problem.parameters},
        **errors,
        **{f"{name}_in_std": z for name, z in simulation_errors(result.problem, result.solver, truth)["z"].items()},
        "initial_extrinsic_rotation_error_rad": float(ts.so3.log(initial_rotation @ rec.truth.rotation.T).norm()),
        "inlier_reprojection_rms_px": {"initial": float(before[inlier].square().mean().sqrt()), "fitted": rms_after},
        "goals": goals,
    }


# -- the command line --------------------------------------------------------------------------
def parse_args(argv=None):
    p = cli.parser("train.fit_camera_imu", __doc__.split("\n\n")[0])
    real = p.add_argument_group("a real recording (Kalibr's files)")
    real.add_argument(
        "--corners",
        type=cli.existing_path,
        action="append",
        default=[],
        metavar="FILE",
        help="the target corners of one camera (once per camera, in the camchain's order); or --images",
    )
    corner_detection.add_image_options(real, per_camera=True)
    real.add_argument(
        "--imu", type=cli.existing_path, metavar="FILE", help="the IMU samples (EuRoC imu0.csv, a EuRoC folder, a bag)"
    )
    real.add_argument("--target", type=cli.existing_path, metavar="FILE", help="Kalibr's target YAML (aprilgrid, checkerboard)")
    real.add_argument(
        "--camchain", type=cli.existing_path, metavar="FILE", help="Kalibr's camchain YAML (models, intrinsics, resolution)"
    )
    real.add_argument(
        "--imu-yaml", type=cli.existing_path, metavar="FILE", help="Kalibr's imu.yaml (noise densities); else --gyro/accel-sigma"
    )
    real.add_argument("--rolling-shutter", action="store_true", help="estimate a line delay for every camera")
    real.add_argument(
        "--no-systematic",
        action="store_true",
        help="skip the refits that show how far the extrinsic moves with the intrinsics free and with half the knot spacing",
    )
    sim = p.add_argument_group("a simulated recording")
    sim.add_argument(
        "--simulate",
        "--seed",
        dest="seed",
        type=int,
        default=None,
        metavar="SEED",
        help="calibrate a simulated recording of this seed instead",
    )
    sim.add_argument("--quick", action="store_true", help="12 s of simulated data (under a minute)")
    sim.add_argument(
        "--duration", type=cli.positive_float, default=None, help="seconds of simulated data (default 60, --quick 12)"
    )
    sim.add_argument(
        "--global-shutter", action="store_true", help="simulate a global-shutter camera (d = 0) and fit no line delay"
    )
    p.add_argument("--out", type=Path, default=Path("out/fit_camera_imu"), help="output folder")
    p.add_argument("--intrinsics", action="store_true", help="also estimate the cameras' intrinsics")
    p.add_argument("--order", type=int, default=5, help="spline order k")
    p.add_argument(
        "--dt",
        type=cli.auto_or_positive_float,
        default="auto",
        metavar="auto|S",
        help="knot spacing [s] (adjusted so whole segments span the frames); auto: from the IMU's bandwidth "
        "(torchspline.fitting.suggest_imu_dt; the choice and its reason are printed and in summary.json)",
    )
    p.add_argument("--pixel-sigma", type=cli.positive_float, default=0.5, help="reprojection noise [px per coordinate]")
    p.add_argument(
        "--gyro-sigma",
        type=cli.positive_float,
        default=None,
        help="gyroscope noise [rad/s] (default: from --imu-yaml, else 0.005)",
    )
    p.add_argument(
        "--accel-sigma",
        type=cli.positive_float,
        default=None,
        help="accelerometer noise [m/s²] (default: from --imu-yaml, else 0.05)",
    )
    p.add_argument(
        "--robust", choices=("none", "huber", "cauchy"), default="huber", help="robust loss on the reprojection residuals"
    )
    p.add_argument(
        "--robust-scale", type=cli.positive_float, default=3.0, help="whitened residual norm where the robust loss bends"
    )
    p.add_argument(
        "--bias-spline",
        type=cli.positive_float,
        default=None,
        metavar="DT",
        help="biases that drift: a cubic bias spline with knots DT seconds apart and the random-walk prior of "
        "--imu-yaml's random walks (Kalibr's model); default: constant biases",
    )
    p.add_argument("--max-iterations", type=cli.nonnegative_int, default=30, help="the most Levenberg–Marquardt iterations")
    p.add_argument("--threads", type=cli.positive_int, default=None, help="torch intra-op threads (default: torch's choice)")
    p.add_argument("--no-plots", action="store_true", help="no plots (and remove this job's plots from an earlier run in --out)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    cli.add_debug(p)
    args = p.parse_args(argv)
    if args.corners and args.images:
        p.error("give the corners (--corners) or the images to detect them in (--images), not both")
    if args.topic and len(args.topic) != len(args.images):
        p.error(f"{len(args.topic)} --topic for {len(args.images)} --images: give one --topic per --images, or none")
    real_inputs = {
        "--corners": args.corners or args.images,
        "--imu": args.imu,
        "--target": args.target,
        "--camchain": args.camchain,
    }
    if args.seed is None:
        missing = [name for name, value in real_inputs.items() if not value]
        if missing and len(missing) < len(real_inputs):
            missing = [m if m != "--corners" else "--corners (or --images)" for m in missing]
            p.error(
                f"a real recording needs --corners (or --images), --imu, --target and --camchain; missing {', '.join(missing)}"
            )
        if missing:  # nothing given: the simulated quick calibration, as this job always did
            args.seed = 0
    elif any(real_inputs.values()):
        p.error("--simulate runs on a simulated recording: leave out --corners, --images, --imu, --target and --camchain")
    return args


def _print_result(summary: dict, say) -> None:
    for name, cam in summary["cameras"].items():
        sd = cam["std"]
        T = torch.tensor(cam["T_imu_cam"], dtype=F64)
        angle = [round(math.degrees(v), 3) for v in ts.so3.log(T[:3, :3]).tolist()]
        print(
            f"{name}: T_imu_cam rotation (axis·angle, °) {angle}, camera centre in the IMU frame "
            f"{[round(1e3 * v, 3) for v in T[:3, 3].tolist()]} mm"
        )
        if "rotation_rad" in sd:
            print(
                f"  std: rotation {[round(1e3 * v, 3) if v is not None else None for v in sd['rotation_rad']]} mrad, "
                f"translation {[round(1e3 * v, 3) if v is not None else None for v in sd['translation_m']]} mm"
            )
        shift = cam["timeshift_cam_imu_s"]
        print(
            f"  timeshift_cam_imu {1e3 * shift:+.4f} ms"
            + (f" ± {1e3 * sd['timeshift_s']:.4f}" if sd.get("timeshift_s") else "")
            + (f", line delay {1e6 * cam['line_delay_s']:.3f} µs/row" if cam["line_delay_s"] else "")
            + f"; reprojection RMS {cam['reprojection_rms_px']:.3f} px per coordinate (start {cam['initial_reprojection_rms_px']:.3g}), "
            f"{cam['frames_used']} frames"
        )
    print(
        f"gyro bias {[round(v, 6) for v in summary['gyro_bias']]} rad/s, accel bias {[round(v, 4) for v in summary['accel_bias']]} m/s²"
    )
    for variant, entry in summary.get("systematic", {}).items():
        for name, d in entry["difference"].items():
            print(
                f"  {variant:10s} {name}: the extrinsic moves {1e3 * d['rotation_rad']:.2f} mrad, {1e3 * d['translation_m']:.2f} mm"
                + (f", τ {1e3 * d['timeshift_s']:+.3f} ms" if "timeshift_s" in d else "")
            )


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    simulated = args.seed is not None
    tic = time.perf_counter()
    if simulated:
        imu, cameras, rec = simulated_rig(args)
        imu_extra = {}
        say(
            f"simulated {float(rec.imu_times[-1]):g} s: {len(imu)} IMU samples, {len(rec.frame_times)} frames, "
            f"{rec.observations} corner observations"
        )
    else:
        imu, cameras, imu_extra = load_rig(args)
        say(
            f"read {len(imu)} IMU samples and "
            + ", ".join(f"{c.name}: {len(c.observations)} frames, {c.observations.num_corners} corners" for c in cameras)
        )
    load_s = time.perf_counter() - tic
    session = CameraImuCalibration(imu, cameras, options_from(args))
    tic = time.perf_counter()
    dt, dt_reason = cli.knot_spacing_option(args.dt, imu.times, imu.gyro, imu.accel, args.order)
    initial = session.initialize(dt)
    initial.dt_reason = dt_reason
    session.build_problem()
    init_s = time.perf_counter() - tic
    spline = initial.spline
    # On stdout, where the results go: what the spacing was and why belongs with them.
    print(f"knot spacing: dt = {spline.dt:.5g} s, {spline.num_knots} knots; {dt_reason}")
    say(
        f"initialized in {init_s:.1f} s from "
        + ", ".join(f"{c.name}: {len(f.index)} frames" for c, f in zip(cameras, initial.frames))
    )
    log = (
        (lambda it: say(f"  iteration {it.iteration}: cost {it.cost:.6g}, damping {it.damping:.1e}")) if not args.quiet else None
    )
    result = session.solve(log)
    say(f"{result.solver.termination} after {result.solver.num_iterations} iterations, {result.seconds:.1f} s")
    systematic_s = 0.0
    if not simulated and not args.no_systematic:
        say("the systematic range: refits with the intrinsics free and with half the knot spacing")
        tic = time.perf_counter()
        result.systematic_range()
        systematic_s = time.perf_counter() - tic
    summary = result.summary()
    first = summary["cameras"][cameras[0].name]
    summary = {
        **{key: first[key] for key in ("T_cam_imu", "timeshift_cam_imu_s", "line_delay_s", "intrinsics", "reprojection_rms_px")},
        # The first camera's std and the IMU's: rotation_rad, translation_m, timeshift_s, …, gyro_bias, accel_bias, gravity.
        "std": {**first["std"], **summary["imu_std"]},
        **{key: value for key, value in summary.items() if key != "imu_std"},
        "dt_requested": args.dt,
        "estimate_intrinsics": args.intrinsics,
        "imu_samples": len(imu),
    }
    if simulated:
        summary.update(simulation_summary(result, rec, args))
        summary["global_shutter"] = args.global_shutter
        summary["estimates"] = {name: value.tolist() for name, value in result.parameters.items()}
        summary["std"] = {name: [finite_or_none(float(v)) for v in sd] for name, sd in result.solver.std.items()}
    else:
        summary["inputs"] = {
            "corners": [str(c) for c in args.corners],
            "images": [str(c) for c in args.images] or None,
            "imu": str(args.imu),
            "target": str(args.target),
            "camchain": str(args.camchain),
            "imu_yaml": str(args.imu_yaml) if args.imu_yaml else None,
        }
    args.out.mkdir(parents=True, exist_ok=True)
    tic = time.perf_counter()
    files = [
        str(
            ts.io.write_camchain(
                args.out / "camchain-imucam.yaml",
                result.cameras,
                comment="written by torchspline (python -m train.fit_camera_imu)",
            )
        )
    ]
    if imu.noise is not None:
        extra = dict(imu_extra)
        files.append(
            str(ts.io.write_imu_yaml(args.out / "imu.yaml", imu.noise, rostopic=extra.pop("rostopic", None), extra=extra))
        )
    if not args.no_plots:
        summary["plots"] = result.plot(args.out)
    else:
        remove_stale(args.out, plot_files(c.name for c in cameras))
    summary["seconds"] = {
        "load": load_s,
        "initialize": init_s,
        "solve": result.seconds,
        "systematic": systematic_s,
        "write": time.perf_counter() - tic,
    }
    summary["files"] = files
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    _print_result(summary, say)
    if simulated:
        for name, goal in summary["goals"].items():
            verdict = "met" if goal["met"] else "MISSED"
            if "rms_px" in goal:
                lo, hi = goal["range_px"]
                print(
                    f"  {'reprojection RMS per axis':36s} {goal['rms_px']:.3g} px, {100 * (goal['ratio'] - 1):+.1f}% from the simulated "
                    f"noise σ = {goal['noise_px']:g} px (goal: within 10%, {lo:.3g}–{hi:.3g} px): {verdict}"
                )
            else:
                print(f"  {name:36s} {goal['error']:.3g} (goal ≤ {goal['goal']:g}): {verdict}")
    print(f"wrote {args.out / 'summary.json'}, " + ", ".join(Path(f).name for f in files + summary.get("plots", [])))
    return summary


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "train.fit_camera_imu"))
