"""The report figures of calibration sessions (PNG files; matplotlib, an optional extra, is
imported when a figure is drawn).

:func:`plot_imu_poses`: the trajectory on the poses, the gyroscope and accelerometer measured vs
predicted, residual histograms, the accelerometer residual with and without the lever-arm terms,
and the convergence of the solver.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from .. import estimation as est
from .._plotting import envelope, pyplot, remove_stale, save_figure, thin
from ..lie import so3
from .report import lever_arm_residuals, residual_table, rms
from .sensors import PoseSource

# The figures' layout: matplotlib's constrained layout, computed once while drawing (tight_layout
# measured every text a second time: ~1 s of the six plots of a 185 s trial).
LAYOUT = "constrained"

# Every file plot_imu_poses() may write (accelerometer_lever_arm.png with a lever arm only); a run
# without a lever arm removes that of an earlier run, a job's --no-plots all of them.
PLOT_FILES = (
    "trajectory.png",
    "gyroscope.png",
    "accelerometer.png",
    "residual_histograms.png",
    "accelerometer_lever_arm.png",
    "convergence.png",
)


def plot_imu_poses(
    problem: est.Problem, poses: PoseSource, result: est.SolverResult, out: Path, adam_costs: Sequence[float] | None = None
) -> list[str]:
    """The report figures of an IMU + poses fit, written to the folder ``out`` (which must exist):
    PLOT_FILES, accelerometer_lever_arm.png only with a lever arm (an earlier run's is removed
    otherwise). adam_costs: the cost per step of Adam from the same start, drawn on a second x axis
    of convergence.png. Returns the paths written."""
    if poses.rotations is None:  # ImuPoseCalibration refuses such a source: the fit needs orientations
        raise ValueError(f"{poses.name}: the pose source has positions only: the figures need orientations")
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    spline, params = problem.spline, problem.parameters
    t = poses.times
    position = poses.positions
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
    position_rms_mm, orientation_rms_mrad = 1e3 * rms(residuals["position"]), 1e3 * rms(residuals["orientation"])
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
    mocap_rv = so3.log(poses.rotations)
    spline_rv = so3.log(dense[:, :3, :3])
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
    if adam_costs:
        curve = list(adam_costs)
        ax2 = ax.twiny()
        ax2.semilogy(range(1, len(curve) + 1), curve, color="C1", lw=1, label="Adam (top axis: steps)")
        ax2.set_xlabel("Adam step")
        ax2.legend(loc="upper right")
    ax.legend(loc="center right")
    files.append(save_figure(fig, out / "convergence.png"))
    return files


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
        axes[0].plot(*envelope(t, norm), lw=0.5, color=color, alpha=0.8, label=f"{label}: RMS {rms(r):.3f} m/s²")
        axes[1].hist(norm, bins=100, histtype="step", color=color, label=label)
    axes[0].set_xlabel("t − t₀ [s]"), axes[0].set_ylabel("|accelerometer residual| [m/s²]")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("accelerometer residual: what the IMU's lever arm (ω̇ × r + ω × (ω × r)) explains")
    axes[1].set_xlabel("|residual| [m/s²]"), axes[1].set_yscale("log"), axes[1].legend(fontsize=8)
    return save_figure(fig, out / "accelerometer_lever_arm.png")
