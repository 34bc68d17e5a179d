"""The report plots of a camera–IMU calibration (:class:`~.camera_imu.CameraImuResult.plot`).

- ``reprojection_<camera>.png``: the reprojection errors over time (RMS per frame and coordinate,
  at the start and fitted), where in the image they are (the mean error over a grid of image
  cells: a lens model that does not fit shows at the edges), and their distribution;
- ``imu.png``: the gyroscope and accelerometer residuals over time, and the biases — the 1-second
  means of (bias − residual), i.e. the bias each second of data alone would give, against the
  constant estimate and its std: a drift there says the recording wants a time-varying bias.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from .._plotting import envelope, pyplot, save_figure

AXES = ("x", "y", "z")


def _per_frame_rms(times: torch.Tensor, r: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    frames, index = torch.unique(times, return_inverse=True)
    sq = torch.zeros(len(frames), dtype=r.dtype).index_add_(0, index, r.square().sum(1))
    count = torch.zeros(len(frames), dtype=r.dtype).index_add_(0, index, torch.ones(len(r), dtype=r.dtype))
    return frames.numpy(), (sq / (2 * count)).sqrt().numpy()


def _moving_mean(t: np.ndarray, y: np.ndarray, window: float) -> tuple[np.ndarray, np.ndarray]:
    """Means of y over consecutive windows of ``window`` seconds (their centres, their means)."""
    bins = np.floor((t - t[0]) / window).astype(np.int64)
    count = np.bincount(bins)
    keep = count > 0
    centres = (np.arange(len(count)) + 0.5) * window + t[0]
    sums = np.stack([np.bincount(bins, weights=y[:, i]) for i in range(y.shape[1])], 1)
    return centres[keep], sums[keep] / count[keep, None]


def plot_reprojection(result, camera, out: Path) -> str:
    """reprojection_<camera>.png (see the module docstring)."""
    plt = pyplot()
    problem = result.problem
    block = next(res for res in problem.residuals if res.name == f"reprojection {camera.name}")
    after = problem.residual_values(block).detach()
    before = result.initial_residuals[camera.name]
    times = block.times
    pixels = block.measured.numpy()
    fig, axes = plt.subplots(1, 3, figsize=(17, 4.8), layout="constrained")
    for r, label, color in ((before, "start", "C3"), (after, "fitted", "C0")):
        t, rms = _per_frame_rms(times, r)
        axes[0].semilogy(t, rms, lw=0.8, color=color, label=f"{label}: {float(r.square().mean().sqrt()):.3f} px")
    sigma = result.session.options.pixel_sigma
    axes[0].axhline(sigma, color="0.4", ls="--", lw=1, label=f"σ assumed = {sigma:g} px")
    axes[0].set_xlabel("frame time [s, IMU clock]"), axes[0].set_ylabel("RMS per coordinate [px]")
    axes[0].set_title(f"{camera.name}: reprojection error per frame"), axes[0].legend(fontsize=8)
    width, height = camera.resolution
    norms = after.norm(dim=-1).numpy()
    image = axes[1].hexbin(
        pixels[:, 0],
        pixels[:, 1],
        C=norms,
        reduce_C_function=np.mean,
        gridsize=(24, 16),
        extent=(0, width, 0, height),
        cmap="viridis",
        mincnt=5,
    )
    axes[1].set_xlim(0, width), axes[1].set_ylim(height, 0), axes[1].set_aspect("equal")
    axes[1].set_xlabel("u [px]"), axes[1].set_ylabel("v [px]")
    axes[1].set_title("mean |error| [px] over the image (fitted)")
    fig.colorbar(image, ax=axes[1], shrink=0.8)
    positive = np.concatenate((before.norm(dim=-1).numpy(), norms))
    positive = positive[np.isfinite(positive) & (positive > 0)]
    lo, hi = (max(float(positive.min()), 1e-4), float(positive.max())) if len(positive) else (1e-2, 10.0)
    bins = np.logspace(math.log10(lo), math.log10(max(hi, 1.01 * lo)), 80)
    for r, label, color in ((before, "start", "C3"), (after, "fitted", "C0")):
        axes[2].hist(np.clip(r.norm(dim=-1).numpy(), lo, None), bins=bins, histtype="step", color=color, label=label)
    axes[2].set_xscale("log"), axes[2].set_yscale("log")
    axes[2].set_xlabel("|reprojection error| [px]"), axes[2].set_ylabel("corners"), axes[2].legend(fontsize=8)
    axes[2].set_title(f"{len(norms)} corners")
    return save_figure(fig, Path(out) / f"reprojection_{camera.name}.png")


def plot_imu(result, out: Path) -> str:
    """imu.png (see the module docstring)."""
    plt = pyplot()
    problem, std = result.problem, result.solver.std
    blocks = {res.name: res for res in problem.residuals}
    fig, axes = plt.subplots(2, 2, figsize=(17, 8), layout="constrained", sharex=True)
    for row, (name, bias, unit) in enumerate((("gyroscope", "gyro_bias", "rad/s"), ("accelerometer", "accel_bias", "m/s²"))):
        block = blocks[name]
        r = problem.residual_values(block).detach()
        t = block.times.numpy()
        for i, axis in enumerate(AXES):
            tt, yy = envelope(t, r[:, i].numpy())
            axes[row, 0].plot(tt, yy, lw=0.5, color=f"C{i}", label=axis, alpha=0.8)
        axes[row, 0].set_ylabel(f"{name} residual [{unit}]")
        axes[row, 0].set_title(f"{name}: model − measurement (RMS {float(r.square().mean().sqrt()):.3g} {unit})")
        axes[row, 0].legend(fontsize=8, loc="upper right")
        # The bias each second alone would give: the residual r = model − measured = (ω + b) − ω̃
        # moves with the bias the data want, b_local = b − r.
        b_t = result.bias(bias, block.times).numpy()  # (M, 3): constant, or the bias spline
        centres, local = _moving_mean(t, b_t - r.numpy(), 1.0)
        _, b_centres = _moving_mean(t, b_t, 1.0)
        mean = b_t.mean(0)
        drifts = result.session.bias_grid is not None
        # Deviations from the (mean) estimate, so that the three axes share one scale around 0.
        for i, axis in enumerate(AXES):
            axes[row, 1].plot(centres, local[:, i] - mean[i], ".", ms=3, color=f"C{i}", label=f"{axis}: mean {mean[i]:.4g}")
            if drifts:
                axes[row, 1].plot(centres, b_centres[:, i] - mean[i], "-", lw=1.5, color=f"C{i}")
        sd = std.get(bias)
        if not drifts and sd is not None and all(math.isfinite(float(v)) for v in sd):
            band = float(max(sd))
            axes[row, 1].axhspan(-band, band, color="0.5", alpha=0.2, label=f"±{band:.2g}: the largest std")
        axes[row, 1].axhline(0.0, color="0.3", lw=1)
        axes[row, 1].set_ylabel(f"bias − its mean [{unit}]")
        model = "the bias spline (lines)" if drifts else "the constant estimate (0)"
        axes[row, 1].set_title(f"{bias.replace('_', ' ')}: what each second alone says (dots), {model}")
        axes[row, 1].legend(fontsize=7, ncols=4, loc="upper right")
    for ax in axes[1]:
        ax.set_xlabel("time [s, IMU clock]")
    return save_figure(fig, Path(out) / "imu.png")


def plot_camera_imu(result, out: Path) -> list[str]:
    """Every report plot of a camera–IMU result into the folder ``out``; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return [plot_reprojection(result, camera, out) for camera in result.session.cameras] + [plot_imu(result, out)]


def plot_files(camera_names) -> tuple[str, ...]:
    """The file names :func:`plot_camera_imu` writes for these cameras."""
    return tuple(f"reprojection_{name}.png" for name in camera_names) + ("imu.png",)
