"""A simulated camera–IMU recording with a known calibration, for ``train.fit_camera_imu``.

World = the frame of an AprilGrid (6 × 6 tags of 8.8 cm, Kalibr's layout) hanging on a wall: its
corners at z = 0, x along the columns, y along the rows (down), gravity "up" = −y. A rig moves in
front of it about 0.9 m away — positions sweeping ±25 cm, rotations of ±0.35 rad about each axis
at 0.3–0.5 Hz, so about 1 rad/s — with an IMU (the body frame B) and a rolling-shutter camera C
rigidly mounted at T_BC.

Ground truth: an SO(3)×R³ spline of order 5 with knots every 50 ms, the body pose T_WB(t); its
derivatives are exact, and everything below is written from its outputs (independent of the
residual classes of :mod:`torchspline.estimation`):

    gyroscope (IMU clock)   ω̃ = ω_B(t) + b_g + n_g
    accelerometer           ã = R(t)ᵀ (p̈(t) + g) + b_a + n_a
    camera frame stamped t  corner X (world) is seen in row v at time t_v = t + τ + d·v, at
                            pixel π(T_CB T_BW(t_v) X) + n_px, with v solved by fixed-point iteration

(π a pinhole-radtan camera with EuRoC-like intrinsics, 752 × 480 pixels). Corners outside the
image are not observed; a fraction of the observations are outliers (moved by 10–30 px).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

import torchspline as ts
from torchspline.calibration.initialization import knot_times

F64 = torch.float64
WIDTH, HEIGHT = 752, 480
INTRINSICS = (458.654, 457.296, 367.215, 248.375, -0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)  # EuRoC cam0


@dataclass
class CameraImuTruth:
    """The calibration to recover: the extrinsic T_BC (rotation camera → body, camera centre in
    the body), the camera time offset τ and line delay d, the IMU biases, gravity, intrinsics."""

    rotation: Tensor = field(
        default_factory=lambda: (
            ts.so3.exp(torch.tensor([1.2092, -1.2092, 1.2092], dtype=F64))
            @ ts.so3.exp(torch.tensor([0.02, -0.03, 0.015], dtype=F64))
        )
    )
    translation: Tensor = field(default_factory=lambda: torch.tensor([0.045, -0.065, 0.012], dtype=F64))
    time_offset: float = 0.0062
    line_delay: float = 3.0e-5  # s per row: 480 rows read out in 14.4 ms
    gyro_bias: Tensor = field(default_factory=lambda: torch.tensor([0.012, -0.021, 0.017], dtype=F64))
    accel_bias: Tensor = field(default_factory=lambda: torch.tensor([0.11, -0.06, 0.08], dtype=F64))
    gravity: Tensor = field(default_factory=lambda: torch.tensor([0.0, -9.81, 0.0], dtype=F64))
    intrinsics: Tensor = field(default_factory=lambda: torch.tensor(INTRINSICS, dtype=F64))

    def as_dict(self, camera: str = "camera") -> dict[str, Tensor]:
        """The truth under the names a camera–IMU session gives its parameters (camera ``camera``)."""
        return {
            f"{camera}_rotation": self.rotation,
            f"{camera}_translation": self.translation,
            f"{camera}_time_offset": torch.tensor([self.time_offset], dtype=F64),
            f"{camera}_line_delay": torch.tensor([self.line_delay], dtype=F64),
            f"{camera}_intrinsics": self.intrinsics,
            "gyro_bias": self.gyro_bias,
            "accel_bias": self.accel_bias,
            "gravity": self.gravity,
        }


@dataclass
class Noise:
    gyro: float = 0.005  # rad/s per sample
    accel: float = 0.05  # m/s² per sample
    pixel: float = 0.5  # px per axis
    outliers: float = 0.01  # fraction of observations moved by 10–30 px


@dataclass
class CameraImuRecording:
    """IMU samples (M,) on the spline's clock; camera frames (F,) on the camera clock with the
    pixels (F, N, 2) of the N target corners (NaN: not seen) and which are outliers (F, N)."""

    imu_times: Tensor
    gyro: Tensor
    accel: Tensor
    frame_times: Tensor
    pixels: Tensor
    outlier: Tensor
    target: ts.targets.CalibrationTarget
    truth: CameraImuTruth
    noise: Noise
    spline: ts.SO3xR3Spline  # the ground-truth body trajectory
    image_size: tuple[int, int] = (WIDTH, HEIGHT)

    @property
    def observations(self) -> int:
        return int(torch.isfinite(self.pixels).all(-1).sum())


def _camera_motion(t: Tensor, center: Tensor, phase: Tensor) -> Tensor:
    """T_WC (M, 4, 4) of the sweeping camera: looking along world +z at the wall."""
    amplitude_p = torch.tensor([0.25, 0.20, 0.12], dtype=F64)
    frequency_p = torch.tensor([0.23, 0.31, 0.19], dtype=F64)
    amplitude_r = torch.tensor([0.35, 0.35, 0.30], dtype=F64)
    frequency_r = torch.tensor([0.41, 0.53, 0.37], dtype=F64)
    arg_p = 2 * math.pi * frequency_p * t[:, None] + phase[:3]
    arg_r = 2 * math.pi * frequency_r * t[:, None] + phase[3:]
    position = center + torch.tensor([0.0, 0.0, -0.9], dtype=F64) + amplitude_p * torch.sin(arg_p)
    rotation = ts.so3.exp(amplitude_r * torch.sin(arg_r))
    return ts.se3.from_rotation_translation(rotation, position)


def simulate(
    seed: int = 0,
    duration: float = 12.0,
    imu_rate: float = 200.0,
    camera_rate: float = 20.0,
    truth: CameraImuTruth | None = None,
    noise: Noise | None = None,
    dt: float = 0.05,
) -> CameraImuRecording:
    """A recording of ``duration`` seconds (see the module docstring); ``seed`` draws the motion's
    phases and the noise."""
    truth = truth or CameraImuTruth()
    noise = noise or Noise()
    g = torch.Generator().manual_seed(seed)
    target = ts.targets.CalibrationTarget.aprilgrid(6, 6, 0.088, 0.3)
    phase = 2 * math.pi * torch.rand(6, generator=g, dtype=F64)
    order = 5
    # Each knot samples the camera motion where it has its largest weight: the spline spans
    # [0, duration] and follows the motion there.
    segments = round(duration / dt)
    T_wc = _camera_motion(knot_times(0.0, dt, segments + order - 1, order), target.center(), phase)
    T_bc = ts.se3.from_rotation_translation(truth.rotation, truth.translation)
    T_wb = T_wc @ ts.se3.inverse(T_bc)
    spline = ts.SO3xR3Spline(T_wb[:, :3, :3], T_wb[:, :3, 3], order=order, dt=dt, t0=0.0, trainable=False)

    def white(shape, sigma):
        return sigma * torch.randn(shape, generator=g, dtype=F64)

    imu_times = torch.arange(0, int(duration * imu_rate) + 1, dtype=F64) / imu_rate
    imu_times = imu_times[imu_times <= spline.t_max]
    with torch.no_grad():
        out = spline.evaluate(imu_times, derivatives=2)
    R = out.value[:, :3, :3]
    omega = out.velocity[:, 3:]
    specific = (R.transpose(-1, -2) @ (out.acceleration[:, :3] + truth.gravity).unsqueeze(-1)).squeeze(-1)
    gyro = omega + truth.gyro_bias + white(omega.shape, noise.gyro)
    accel = specific + truth.accel_bias + white(specific.shape, noise.accel)

    # Camera frames: stamped on the camera clock; every row must fall inside the spline.
    readout = truth.line_delay * HEIGHT
    first, last = 0.15 - truth.time_offset, spline.t_max - 0.15 - readout - truth.time_offset
    frame_times = first + torch.arange(0, int((last - first) * camera_rate) + 1, dtype=F64) / camera_rate
    measured, outlier = render(spline, frame_times, target, T_bc, truth.intrinsics, truth.time_offset, truth.line_delay, noise, g)
    return CameraImuRecording(imu_times, gyro, accel, frame_times, measured, outlier, target, truth, noise, spline)


def render(
    spline: ts.SO3xR3Spline,
    frame_times: Tensor,
    target: ts.targets.CalibrationTarget,
    T_bc: Tensor,
    intrinsics: Tensor,
    time_offset: float,
    line_delay: float,
    noise: Noise,
    g: torch.Generator,
) -> tuple[Tensor, Tensor]:
    """The pixels (F, N, 2) a camera at T_BC (4, 4) on the body sees of the target's corners in the
    frames stamped ``frame_times`` (F,) on its clock (NaN: outside the image or behind it), with
    the noise and outliers of ``noise``, and which are outliers (F, N). Corner X in row v is seen
    at t_v = t + τ + d·v (v by fixed-point iteration)."""
    model = ts.cameras.PinholeRadtan()
    F, N = len(frame_times), len(target)
    points = target.points

    def project_at(times: Tensor) -> tuple[Tensor, Tensor]:
        """Pixels and depths (F, N, ·) of every corner at per-observation times (F, N)."""
        with torch.no_grad():
            T = spline.evaluate(times.reshape(-1), derivatives=0).value.reshape(F, N, 4, 4) @ T_bc
        Rt = T[..., :3, :3].transpose(-1, -2)
        X_C = (Rt @ (points - T[..., :3, 3]).unsqueeze(-1)).squeeze(-1)
        return model.project(X_C, intrinsics), X_C[..., 2]

    t_obs = (frame_times + time_offset)[:, None].expand(F, N)
    for _ in range(6):  # the row depends on the time and the time on the row: converges in a few steps (d·dv/dt ≪ 1)
        pixels, depth = project_at(t_obs)
        row = pixels[..., 1].nan_to_num(0.0).clamp(0, HEIGHT)
        t_obs = frame_times[:, None] + time_offset + line_delay * row
    visible = (depth > 0.1) & (pixels[..., 0] >= 0) & (pixels[..., 0] < WIDTH) & (pixels[..., 1] >= 0) & (pixels[..., 1] < HEIGHT)
    measured = pixels + noise.pixel * torch.randn(pixels.shape, generator=g, dtype=F64)
    outlier = (torch.rand(F, N, generator=g, dtype=F64) < noise.outliers) & visible
    angle = 2 * math.pi * torch.rand(F, N, generator=g, dtype=F64)
    size = 10 + 20 * torch.rand(F, N, generator=g, dtype=F64)
    measured = measured + outlier[..., None] * size[..., None] * torch.stack((angle.cos(), angle.sin()), -1)
    measured[~visible] = float("nan")
    return measured, outlier
