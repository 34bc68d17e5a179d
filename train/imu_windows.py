"""Datasets of IMU windows with ground-truth motion, for learning a spline layer (train.learn_layer).

Each sample is a window of duration W seconds that starts at a frame F0 (the IMU pose at the
window's first sample). Inputs are the IMU samples of the window and the initial state; targets
are the motion relative to F0 at query times inside [0, W]:

    imu       (n, S, 6)     gyroscope ω̃ (rad/s) and accelerometer ã (m/s²), body frame
    state     (n, 6)        initial velocity R0ᵀṗ(0) and gravity R0ᵀg (g = [0, 0, 9.81] m/s², up), in F0
    times     (n, Q)        query times (s from the window start)
    rotation  (n, Q, 3, 3)  R0ᵀ R(t)
    position  (n, Q, 3)     R0ᵀ (p(t) − p0)
    angular_velocity (n, Q, 3)  body ω(t) (unchanged by the change of reference frame)
    velocity  (n, Q, 3)     R0ᵀ ṗ(t)
    start_time (n,)         when the window starts (s; the trial's clock, 0 for simulated windows)

Relative rotation and angular velocity are observable from the gyroscope alone; relative position
and velocity also need the initial velocity and the gravity direction, which is why they are
inputs (a learned inertial-odometry model gets them from the previous window's estimate).

Two sources: :func:`simulated_windows` (random ground-truth splines, simulated IMU) and
:func:`broad_windows` (windows of a BROAD trial, targets from motion capture).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

import torchspline as ts

from .broad import Trial

GRAVITY = 9.81  # m/s², along +z (up) of the world frame; the accelerometer measures Rᵀ(p̈ + g)


@dataclass
class MotionWindows:
    """A batch of windows (shapes in the module docstring); ``duration`` W is shared."""

    imu: Tensor
    state: Tensor
    times: Tensor
    rotation: Tensor
    position: Tensor
    angular_velocity: Tensor
    velocity: Tensor
    start_time: Tensor
    duration: float

    def __len__(self) -> int:
        return self.imu.shape[0]

    @property
    def tensors(self) -> dict[str, Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "duration"}

    def subset(self, index: Tensor | slice) -> MotionWindows:
        """The windows at ``index`` (a long tensor or a slice)."""
        return MotionWindows(**{k: v[index] for k, v in self.tensors.items()}, duration=self.duration)

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> MotionWindows:
        """A copy with floating tensors cast to ``dtype`` and everything moved to ``device``."""
        return MotionWindows(**{k: v.to(device=device, dtype=dtype) for k, v in self.tensors.items()}, duration=self.duration)


def _relative(R0: Tensor, p0: Tensor, R: Tensor, p: Tensor, pdot: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rotation, position and velocity relative to the frame (R0, p0): (..., 3, 3) and (..., 3) each."""
    R0t = R0.transpose(-1, -2).unsqueeze(-3)  # broadcast over the Q query times
    rotation = R0t @ R
    position = (R0t @ (p - p0.unsqueeze(-2)).unsqueeze(-1)).squeeze(-1)
    velocity = (R0t @ pdot.unsqueeze(-1)).squeeze(-1)
    return rotation, position, velocity


def simulated_windows(
    n: int,
    *,
    duration: float = 1.0,
    rate: float = 100.0,
    queries: int = 32,
    knot_spacing: float = 0.2,
    rotation_step: float = 0.25,
    speed: float = 0.5,
    velocity_step: float = 0.1,
    gyro_noise: float = 0.005,
    accel_noise: float = 0.05,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
) -> MotionWindows:
    """n windows, each from its own random ground-truth SO(3)×R³ spline of order 4.

    The ground truth has knots every ``knot_spacing`` s covering exactly [0, W]: a uniformly random
    first orientation, then random-walk steps of ``rotation_step`` rad per knot; positions move with
    a velocity that starts at ``speed`` m/s and takes random-walk steps of ``velocity_step`` m/s per
    knot (stds per axis), so the motion is smooth, like a carried sensor's. The IMU samples at ``rate`` Hz are ω + noise and Rᵀ(p̈ + g) + noise (white,
    std ``gyro_noise`` rad/s and ``accel_noise`` m/s²). Query times are uniform in [0, W].
    Deterministic in ``seed``.
    """
    segments = round(duration / knot_spacing)
    if segments < 1 or abs(segments * knot_spacing - duration) > 1e-9:
        raise ValueError(f"duration {duration} must be a whole number of knot spacings {knot_spacing}")
    g = torch.Generator().manual_seed(seed)
    num_knots = segments + 3
    first = ts.so3.exp(torch.randn(n, 1, 3, generator=g, dtype=dtype) * torch.pi / 1.7)  # ~uniform
    steps = ts.so3.exp(rotation_step * torch.randn(n, num_knots - 1, 3, generator=g, dtype=dtype))
    rotations = [first[:, 0]]
    for j in range(num_knots - 1):  # a random walk on SO(3) (loop over the few knots only)
        rotations.append(rotations[-1] @ steps[:, j])
    rotations = ts.so3.project(torch.stack(rotations, 1))
    velocities = speed * torch.randn(n, 1, 3, generator=g, dtype=dtype) + (
        velocity_step * torch.randn(n, num_knots, 3, generator=g, dtype=dtype)
    ).cumsum(1)
    positions = (velocities * knot_spacing).cumsum(1)
    truth = ts.SO3xR3Spline(rotations, positions, order=4, dt=knot_spacing, trainable=False)

    samples = round(duration * rate)
    imu_times = torch.arange(samples, dtype=dtype) / rate
    imu = truth.evaluate(imu_times, derivatives=2)
    R, pddot, omega = imu.value[..., :3, :3], imu.acceleration[..., :3], imu.velocity[..., 3:]
    gravity = torch.tensor([0.0, 0.0, GRAVITY], dtype=dtype)
    specific_force = (R.transpose(-1, -2) @ (pddot + gravity).unsqueeze(-1)).squeeze(-1)
    gyro = omega + gyro_noise * torch.randn(omega.shape, generator=g, dtype=dtype)
    accel = specific_force + accel_noise * torch.randn(specific_force.shape, generator=g, dtype=dtype)

    times = duration * torch.rand(n, queries, generator=g, dtype=dtype)
    start = truth.evaluate(torch.zeros(1, dtype=dtype), derivatives=1)
    R0, p0, v0 = start.value[:, 0, :3, :3], start.value[:, 0, :3, 3], start.velocity[:, 0, :3]
    at = truth.evaluate(times, derivatives=1)
    rotation, position, velocity = _relative(R0, p0, at.value[..., :3, :3], at.value[..., :3, 3], at.velocity[..., :3])
    state = torch.cat([(R0.transpose(-1, -2) @ v0.unsqueeze(-1)).squeeze(-1), R0[..., 2, :] * GRAVITY], -1)
    return MotionWindows(
        torch.cat([gyro, accel], -1),
        state,
        times,
        rotation,
        position,
        at.velocity[..., 3:],
        velocity,
        torch.zeros(n, dtype=dtype),
        duration,
    )


def broad_windows(
    trial: Trial,
    *,
    duration: float = 1.0,
    stride: float = 0.1,
    queries: int = 32,
    decimate: int = 3,
    difference_rows: int = 5,
    seed: int = 0,
) -> MotionWindows:
    """Windows of a BROAD trial (float64), starting every ``stride`` s.

    IMU inputs are every ``decimate``-th row (286 Hz → 95 Hz by default). Targets come from the
    optical poses at ``queries`` randomly chosen rows of the window; their velocities are central
    differences over ±``difference_rows`` rows (±17 ms at 286 Hz), angular ones as
    Log(R_{i−h}ᵀ R_{i+h}) / 2h. A window is used only if its IMU rows are finite, its first row has
    a pose and enough rows have a pose and both difference neighbours. The window's frame F0 is the
    optical pose of its first row (the IMU-to-mocap time offset of a few ms is left to the network).
    """
    time, h = trial.time, difference_rows
    rows = len(trial)
    period = float(time.diff().mean())
    span = round(duration / period)  # rows per window
    R = ts.so3.from_quaternion(torch.nan_to_num(trial.quaternion, nan=1.0))
    p = trial.position
    valid = trial.mocap_valid
    # Velocity targets at row i from rows i ± h; valid only where all three rows have a pose.
    idx = torch.arange(rows)
    lo, hi = (idx - h).clamp(0, rows - 1), (idx + h).clamp(0, rows - 1)
    dt2 = time[hi] - time[lo]
    omega = ts.so3.log(R[lo].transpose(-1, -2) @ R[hi]) / dt2.unsqueeze(-1)
    pdot = (p[hi] - p[lo]) / dt2.unsqueeze(-1)
    target_ok = valid & valid[lo] & valid[hi] & (idx >= h) & (idx < rows - h)
    imu_ok = trial.imu_valid

    g = torch.Generator().manual_seed(seed)
    starts = torch.arange(0, rows - span, max(1, round(stride / period)))
    kept = []
    for s in starts.tolist():  # a few hundred windows; selection only, no per-sample math
        window_rows = torch.arange(s, s + span)
        candidates = window_rows[target_ok[window_rows]]
        if not (bool(imu_ok[window_rows].all()) and bool(target_ok[s]) and len(candidates) >= queries):
            continue
        chosen = candidates[torch.randperm(len(candidates), generator=g)[:queries]].sort().values
        kept.append((s, chosen))
    if not kept:
        raise ValueError(f"no usable {duration} s windows in the trial ({rows} rows)")
    first = torch.tensor([s for s, _ in kept])
    chosen = torch.stack([c for _, c in kept])
    imu_rows = first.unsqueeze(-1) + torch.arange(0, span, decimate)
    imu = torch.cat([trial.gyro[imu_rows], trial.accel[imu_rows]], -1)
    R0, p0 = R[first], p[first]
    rotation, position, velocity = _relative(R0, p0, R[chosen], p[chosen], pdot[chosen])
    state = torch.cat([(R0.transpose(-1, -2) @ pdot[first].unsqueeze(-1)).squeeze(-1), R0[..., 2, :] * GRAVITY], -1)
    times = time[chosen] - time[first].unsqueeze(-1)
    return MotionWindows(imu, state, times, rotation, position, omega[chosen], velocity, time[first], span * period)


def predicted_motion(group: str, out: ts.SplineEvaluation) -> dict[str, Tensor]:
    """Rotation, angular velocity (body) and, for kinds with a position, position and velocity
    (window frame; the world velocity ṗ, whatever the kind's velocity convention)."""
    kind = ts.kind_by_name(group)
    motion = {"rotation": kind.rotation(out.value), "angular_velocity": kind.angular(out.velocity)}
    if kind.position_dim is not None:
        motion["position"] = kind.position(out.value)
        motion["velocity"] = kind.position_rate(out.value, out.velocity)
    return motion
