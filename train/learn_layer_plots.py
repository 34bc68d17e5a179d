"""Figures for train.learn_layer: loss curves and one validation window, predicted vs true."""

from __future__ import annotations

from pathlib import Path

import torch

import torchspline as ts

from .cli import pyplot, save_figure
from .imu_windows import MotionWindows, predicted_motion


def loss_curves(history: dict, baseline: float, path: Path) -> None:
    """Training loss per step (and per-epoch mean) and validation loss per epoch, log scale."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    steps = range(1, len(history["step_loss"]) + 1)
    ax.plot(steps, history["step_loss"], color="C0", alpha=0.3, lw=0.8, label="training (per step)")
    if history["epoch"]:
        per_epoch = len(history["step_loss"]) / history["epoch"][-1]
        epoch_steps = [e * per_epoch for e in history["epoch"]]
        ax.plot(epoch_steps, history["train_loss"], "o-", color="C0", label="training (epoch mean)")
        ax.plot(epoch_steps, history["val_loss"], "s-", color="C1", label="validation")
    ax.axhline(baseline, color="gray", ls="--", label="no-motion baseline (validation)")
    ax.set_yscale("log")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("loss (scaled squared errors)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path, dpi=120)


@torch.no_grad()
def prediction(module, group: str, windows: MotionWindows, normalizer, path: Path, index: int = 0) -> None:
    """The predicted continuous motion of one validation window against its ground-truth samples."""
    plt = pyplot()
    window = windows.subset(slice(index, index + 1))
    t_max = module.layer.t_max
    dense = torch.linspace(0.0, t_max, 300, dtype=window.times.dtype, device=window.times.device).unsqueeze(0)
    imu, state = normalizer(window)
    predicted = predicted_motion(group, module(imu, state, dense))
    panels = [("rotation", "relative rotation Log(R₀ᵀR) (rad)"), ("angular_velocity", "angular velocity ω (rad/s)")]
    if "position" in predicted:  # kinds with a position
        panels += [("position", "relative position (m)"), ("velocity", "velocity in the first frame (m/s)")]
    fig, axes = plt.subplots(len(panels) // 2, 2, figsize=(11, 3.2 * len(panels) // 2), squeeze=False)
    t_true = window.times[0].cpu()
    for ax, (name, title) in zip(axes.flat, panels):
        p, y = predicted[name][0], getattr(window, name)[0]
        if name == "rotation":
            p, y = ts.so3.log(p), ts.so3.log(y)
        for c, axis in enumerate("xyz"):
            ax.plot(dense[0].cpu(), p[:, c].cpu(), color=f"C{c}", label=f"{axis} predicted")
            ax.plot(t_true, y[:, c].cpu(), "o", color=f"C{c}", ms=3, label=f"{axis} true")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("time in window (s)")
        ax.grid(True, alpha=0.3)
    axes.flat[0].legend(fontsize=7, ncol=3)
    fig.suptitle(f"validation window {index}: spline from the network (lines) vs ground truth (dots)")
    fig.tight_layout()
    save_figure(fig, path)
