"""A simulated camera looking at an AprilGrid from varied poses, for the intrinsics tests."""

from __future__ import annotations

import math

import torch

import torchspline as ts

F64 = torch.float64
RESOLUTION = (752, 480)
TARGET = ts.targets.CalibrationTarget.aprilgrid(6, 6, 0.088, 0.3)
# Intrinsics like EuRoC's cam1 (a strong barrel distortion), and an equidistant lens.
TRUTH = {
    "pinhole-radtan": torch.tensor([460.0, 458.0, 372.0, 251.0, -0.28, 0.075, 2e-4, -3e-4], dtype=F64),
    "pinhole-equi": torch.tensor([390.0, 389.0, 380.0, 236.0, -0.02, 0.01, -0.004, 0.001], dtype=F64),
}


def _rotation(axis_angle: torch.Tensor) -> torch.Tensor:
    return ts.so3.exp(axis_angle)


def poses(frames: int, generator: torch.Generator) -> torch.Tensor:
    """T_CT (frames, 4, 4): the target 0.6–1.3 m in front of the camera, tilted up to ±45° about
    its x and y axes, rolled freely, its centre off the optical axis by up to ±0.25 of the depth."""
    u = torch.rand(frames, 6, generator=generator, dtype=F64)
    tilt_x, tilt_y = (u[:, 0] - 0.5) * math.radians(90), (u[:, 1] - 0.5) * math.radians(90)
    roll = (u[:, 2] - 0.5) * 2 * math.pi
    depth = 0.6 + 0.7 * u[:, 3]
    offset = (u[:, 4:6] - 0.5) * 0.5 * depth[:, None]
    zero = torch.zeros(frames, dtype=F64)
    R = (
        _rotation(torch.stack((zero, zero, roll), -1))
        @ _rotation(torch.stack((tilt_x, zero, zero), -1))
        @ _rotation(torch.stack((zero, tilt_y, zero), -1))
    )
    centre_C = torch.cat((offset, depth[:, None]), -1)
    t = centre_C - (R @ TARGET.center())
    return ts.se3.from_rotation_translation(R, t)


def observe(model: str, intrinsics: torch.Tensor, T_ct: torch.Tensor, sigma: float, generator: torch.Generator) -> torch.Tensor:
    """Pixels (F, N, 2) of the target's corners with Gaussian noise σ [px] per coordinate, NaN where
    a corner falls outside the image."""
    camera = ts.cameras.camera_model(model)
    points = TARGET.points.to(F64)
    X = points @ T_ct[:, :3, :3].transpose(-1, -2) + T_ct[:, None, :3, 3]  # (F, N, 3) in the camera frame
    uv = camera.project(X, intrinsics)
    uv = uv + sigma * torch.randn(uv.shape, generator=generator, dtype=F64)
    width, height = RESOLUTION
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= width - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= height - 1) & (X[..., 2] > 0)
    return torch.where(inside.unsqueeze(-1), uv, torch.full_like(uv, math.nan))


def simulate(model: str, frames: int = 30, seed: int = 0, sigma: float = 0.3) -> ts.targets.TargetObservations:
    """``frames`` views that each see at least 12 corners (drawn until there are enough)."""
    generator = torch.Generator().manual_seed(seed)
    kept = []
    while sum(len(p) for p in kept) < frames:
        T = poses(2 * frames, generator)
        pixels = observe(model, TRUTH[model], T, sigma, generator)
        kept.append(pixels[torch.isfinite(pixels).all(-1).sum(-1) >= 12])
    pixels = torch.cat(kept)[:frames]
    stamps = torch.arange(frames, dtype=torch.int64) * 50_000_000
    return ts.targets.TargetObservations(TARGET, stamps, pixels, source=f"simulated {model} seed {seed}")
