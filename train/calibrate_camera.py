"""Camera intrinsics from detected target corners: a camera-only calibration.

    python -m train.calibrate_camera --corners cam1_corners.csv.gz --target target.yaml \\
        --model pinhole-radtan --resolution 752 480 --out out/cam1
    python -m train.calibrate_camera --images mav0/cam1 --target target.yaml --resolution 752 480 --out out/cam1

The corners (:func:`torchspline.io.read_corners`: one row per detected corner) and the target
(Kalibr's target.yaml, :func:`torchspline.io.read_target_yaml`) go to
:func:`torchspline.calibration.calibrate_intrinsics`: a first guess by Zhang's closed form from
the frames' homographies, each frame's target pose, then Levenberg–Marquardt over the 8
intrinsics and all the poses (the per-frame pose blocks eliminated by a Schur complement).
Frames with fewer than --min-corners corners, or whose pose cannot be found, are skipped and
counted. With ``--images`` (a folder, image files, a EuRoC camera folder, a bag: see
``python -m train.detect_corners``) the corners are detected first, into DIR/corners_<camera>.csv,
and reused by the next run while that file is newer than the images and the target.

Writes DIR/camchain.yaml (Kalibr's camchain layout, one camera), DIR/summary.json (the
intrinsics with their formal std, the reprojection RMS per coordinate, frames used and skipped,
iterations, seconds) and, unless --no-plots, DIR/reprojection.png (the residuals over the image
area — where the model fits worse — and the RMS of each frame over time).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import torch

import torchspline as ts
from torchspline.calibration import IntrinsicsResult, calibrate_intrinsics
from torchspline.cameras import camera_model

from . import cli, corner_detection
from .cli import pyplot, remove_stale, save_figure

F64 = torch.float64
MODELS = ("pinhole-radtan", "pinhole-equi")
PLOT_FILES = ("reprojection.png",)  # what plot() writes in --out (removed by a --no-plots run)
# How far (px) a detection may lie outside --resolution before the resolution counts as wrong
# (corner refinement can put a corner on the image border a fraction of a pixel beyond it).
OUTSIDE_TOLERANCE_PX = 2.0


def check_resolution(observations: ts.targets.TargetObservations, width: int, height: int) -> None:
    """A wrong --resolution (another camera's, or width and height swapped) would put the first
    guess's principal point in the wrong place; detections beyond the image say so."""
    pixels = observations.pixels[observations.seen]
    u_max, v_max = float(pixels[:, 0].max()), float(pixels[:, 1].max())
    u_min, v_min = float(pixels[:, 0].min()), float(pixels[:, 1].min())
    t = OUTSIDE_TOLERANCE_PX
    if u_max > width + t or v_max > height + t or u_min < -t or v_min < -t:
        raise ValueError(
            f"{observations.source}: corners lie at u {u_min:.1f}–{u_max:.1f}, v {v_min:.1f}–{v_max:.1f} px, outside the "
            f"{width} × {height} image of --resolution: is the resolution (width, height) right?"
        )


def summarize(result: IntrinsicsResult, observations, args, seconds: dict) -> dict:
    names = camera_model(result.model).intrinsic_names
    return {
        "corners": str(args.corners),
        "images": None if args.images is None else [str(p) for p in args.images],
        "target": str(args.target),
        "model": result.model,
        "resolution": list(result.resolution),
        "intrinsics": dict(zip(names, result.intrinsics.tolist())),
        "std": dict(zip(names, result.std.tolist())),
        "initial_intrinsics": dict(zip(names, result.initial.tolist())),
        "correlation": result.correlation.tolist(),
        "reprojection_rms_px": result.reprojection_rms_px,
        "reprojection_rms_px_initial": result.initial_rms_px,
        "reprojection_rms_px_note": "per coordinate: sqrt(mean of the u and v residuals squared)",
        "residual_sigma_px": math.sqrt(result.sigma2),
        "huber_scale_px": args.huber,
        "frames": {
            "total": len(observations),
            "used": result.frames_used,
            "skipped": result.frames_skipped,
            "skipped_by_reason": {reason: len(frames) for reason, frames in result.skipped.items()},
        },
        "frames_used": result.frames_used,
        "frames_skipped": result.frames_skipped,
        "corners_used": len(result.residuals),
        "min_corners": args.min_corners,
        "iterations": result.iterations,
        "termination": result.termination,
        "converged": result.converged,
        "seconds": seconds,
    }


def plot(result: IntrinsicsResult, observations, out: Path) -> str:
    """The residuals over the image area (RMS per coordinate in cells of about 32 px, with the
    mean residual vector of each cell) and the RMS per frame over time."""
    import numpy as np

    plt = pyplot()
    width, height = result.resolution
    fig, axes = plt.subplots(1, 2, figsize=(15, 4.8), gridspec_kw={"width_ratios": [1.25, 1]})
    cols, rows = max(1, round(width / 32)), max(1, round(height / 32))
    uv = result.pixels.numpy()
    r = result.residuals.numpy()
    col = np.clip((uv[:, 0] / width * cols).astype(int), 0, cols - 1)
    row = np.clip((uv[:, 1] / height * rows).astype(int), 0, rows - 1)
    cell = row * cols + col
    count = np.bincount(cell, minlength=rows * cols).astype(float)
    sq = np.bincount(cell, weights=(r**2).sum(1), minlength=rows * cols)
    mean_u = np.bincount(cell, weights=r[:, 0], minlength=rows * cols)
    mean_v = np.bincount(cell, weights=r[:, 1], minlength=rows * cols)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(sq / (2 * count)).reshape(rows, cols)
        mean_u, mean_v = (mean_u / count).reshape(rows, cols), (mean_v / count).reshape(rows, cols)
    ax = axes[0]
    image = ax.imshow(rms, extent=(0, width, height, 0), cmap="viridis", interpolation="nearest")
    fig.colorbar(image, ax=ax, label="RMS per coordinate [px]")
    centres_u = (np.arange(cols) + 0.5) * width / cols
    centres_v = (np.arange(rows) + 0.5) * height / rows
    U, V = np.meshgrid(centres_u, centres_v)
    enough = count.reshape(rows, cols) >= 5
    # Arrows 40× the mean residual (a 0.4 px bias draws 16 px long), drawn where 5+ corners fell.
    ax.quiver(
        U[enough], V[enough], mean_u[enough], mean_v[enough], color="w", angles="xy", scale_units="xy", scale=1 / 40, width=0.003
    )
    ax.set_xlim(0, width), ax.set_ylim(height, 0), ax.set_aspect("equal")
    ax.set_xlabel("u [px]"), ax.set_ylabel("v [px]")
    ax.set_title(f"residuals over the image ({len(r)} corners; arrows: mean residual × 40)")
    ax = axes[1]
    stamps = observations.stamps_ns[result.frames]
    t = ts.seconds_since(stamps, int(observations.stamps_ns[0])).numpy()
    ax.plot(t, result.frame_rms().numpy(), ".-", ms=3, lw=0.6, color="C0", label="RMS per coordinate of each frame")
    ax.axhline(result.reprojection_rms_px, color="0.4", ls="--", lw=1, label=f"all frames: {result.reprojection_rms_px:.3f} px")
    ax.set_xlabel("frame time [s] since the first frame"), ax.set_ylabel("RMS per coordinate [px]")
    ax.set_title(f"per frame ({result.frames_used} used, {result.frames_skipped} skipped)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out / "reprojection.png")


def parse_args(argv=None):
    p = cli.parser("train.calibrate_camera", __doc__.split("\n\n")[0])
    p.add_argument(
        "--corners",
        type=cli.existing_path,
        default=None,
        help="the detected corners (torchspline.io.read_corners' CSV, .gz allowed); or --images",
    )
    corner_detection.add_image_options(p, per_camera=False)
    p.add_argument("--target", type=cli.existing_path, required=True, help="the target, Kalibr's target.yaml")
    p.add_argument("--model", choices=MODELS, default="pinhole-radtan", help="the camera model (Kalibr's names)")
    p.add_argument(
        "--resolution", type=cli.positive_int, nargs=2, metavar=("W", "H"), required=True, help="image width and height [px]"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("out/calibrate_camera"),
        help="output folder for camchain.yaml, summary.json and the plot",
    )
    p.add_argument("--max-iterations", type=cli.nonnegative_int, default=30, help="the most Levenberg–Marquardt iterations")
    p.add_argument("--min-corners", type=cli.positive_int, default=12, help="frames with fewer detected corners are skipped")
    p.add_argument(
        "--huber",
        type=cli.positive_float,
        default=None,
        metavar="PX",
        help="a Huber loss on each corner's residual norm, bending at PX pixels (default: plain least squares)",
    )
    p.add_argument(
        "--camera-name", default="cam0", help="the camera's name in messages (camchain.yaml numbers its one camera cam0)"
    )
    p.add_argument("--rostopic", default=None, help="the camera's rostopic, written to camchain.yaml")
    p.add_argument("--threads", type=cli.positive_int, default=None, help="torch intra-op threads (default: torch's choice)")
    p.add_argument(
        "--no-plots", action="store_true", help="no reprojection.png (and remove this job's plot from an earlier run in --out)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    cli.add_debug(p)
    args = p.parse_args(argv)
    if (args.corners is None) == (args.images is None):
        p.error("give the corners (--corners FILE) or the images to detect them in (--images PATH), one of the two")
    if args.images is None and args.topic is not None:
        p.error("--topic picks the images of a bag given with --images")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    start = time.perf_counter()
    width, height = args.resolution
    seconds = {}
    if args.images is not None:
        args.corners = corner_detection.cached_corners(
            args.images,
            args.target,
            args.out,
            args.camera_name,
            topic=args.topic,
            rostopic=args.rostopic,
            size=(width, height),
            where="--resolution",
            jobs=args.jobs,
            redetect=args.redetect,
            progress=not args.quiet,
            say=say,
        )
        seconds["detect"] = time.perf_counter() - start
    tic = time.perf_counter()
    target = ts.io.read_target_yaml(args.target)
    observations = ts.io.read_corners(args.corners, target)
    check_resolution(observations, width, height)
    read_s = time.perf_counter() - tic
    say(
        f"read {len(observations)} frames, {observations.num_corners} corners of {target.layout} {target.rows} × {target.cols} ({read_s:.1f} s)"
    )
    tic = time.perf_counter()
    result = calibrate_intrinsics(
        observations,
        args.model,
        (width, height),
        min_corners=args.min_corners,
        max_iterations=args.max_iterations,
        loss=args.huber,
        progress=not args.quiet,
    )
    calibrate_s = time.perf_counter() - tic
    args.out.mkdir(parents=True, exist_ok=True)
    camchain = ts.io.write_camchain(
        args.out / "camchain.yaml",
        [result.camera(name=args.camera_name, rostopic=args.rostopic)],
        comment=f"intrinsics of {args.corners.name} by train.calibrate_camera ({result.model}, RMS {result.reprojection_rms_px:.3f} px per coordinate)",
    )
    seconds.update(read=read_s, calibrate=calibrate_s)
    if not args.no_plots:
        tic = time.perf_counter()
        plots = [plot(result, observations, args.out)]
        seconds["plot"] = time.perf_counter() - tic
    else:
        plots = []
        remove_stale(args.out, PLOT_FILES)
    seconds["total"] = time.perf_counter() - start
    summary = summarize(result, observations, args, seconds)
    summary["camchain"] = str(camchain)
    if plots:
        summary["plots"] = plots
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    skipped = ", ".join(f"{len(v)} {k.replace('_', ' ')}" for k, v in result.skipped.items() if v) or "none"
    print(
        f"{result.termination} after {result.iterations} iterations, {calibrate_s:.1f} s; "
        f"{result.frames_used} frames used, skipped: {skipped}"
    )
    for name, value, std in zip(summary["intrinsics"], result.intrinsics.tolist(), result.std.tolist()):
        print(f"  {name:3s} {value:14.8g} ± {std:.2g}")
    print(f"  reprojection RMS {result.reprojection_rms_px:.4f} px per coordinate ({len(result.residuals)} corners)")
    print(f"wrote {camchain}, {args.out / 'summary.json'}" + ("" if args.no_plots else " and reprojection.png"))
    return summary


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "train.calibrate_camera"))
