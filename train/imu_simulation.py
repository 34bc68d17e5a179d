"""Simulated IMU + motion-capture trials with a known calibration, in the BROAD trial format, so
that ``train.fit_imu`` can be checked against the truth (``python -m train.fit_imu --simulate SEED``).

Ground truth: an SO(3)×R³ spline of order 5 with knots every 0.25 s, a random walk (rotation steps
of ``rotation_step`` rad about random axes — about 2 rad/s by default — and position steps of
0.1 m), so that its derivatives are exact. The marker body's pose (R, p) is that spline; the IMU
sits at the lever arm r in the body, its axes rotated by Q (IMU → body), and it reads, at stamp t
(the trajectory at t + τ),

    gyroscope      ω̃ = T_g Qᵀ ω + b_g + n_g
    accelerometer  ã = T_a Qᵀ (Rᵀ (p̈ + g) + ω̇ × r + ω × (ω × r)) + b_a + n_a

(ω, ω̇ body angular velocity and acceleration, T lower-triangular intrinsics). Motion capture
reports the body pose with orientation noise Exp(n_R) R and position noise p + n_p, at the IMU's
stamps. Everything here is written out from the truth spline's outputs, independent of the
residual classes of :mod:`torchspline.estimation`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

import torchspline as ts

from .broad import Trial

F64 = torch.float64
IDENTITY = (1.0, 0.0, 1.0, 0.0, 0.0, 1.0)  # the 6 entries of T = I (row by row, lower triangle)


def _vector(*values: float) -> Tensor:
    return torch.tensor(values, dtype=F64)


@dataclass
class Calibration:
    """The true sensor model (the fit_imu parameter names; intrinsics as their 6 entries)."""

    gyro_bias: Tensor = field(default_factory=lambda: _vector(0.004, -0.003, 0.005))
    accel_bias: Tensor = field(default_factory=lambda: _vector(0.05, -0.08, 0.06))
    gravity: Tensor = field(default_factory=lambda: 9.81 * torch.nn.functional.normalize(_vector(0.02, -0.03, 1.0), dim=0))
    time_offset: Tensor = field(default_factory=lambda: _vector(-0.0035))
    lever_arm: Tensor = field(default_factory=lambda: _vector(0.006, -0.004, 0.012))
    imu_rotation: Tensor = field(default_factory=lambda: ts.so3.exp(_vector(0.01, -0.02, 0.015)))
    gyro_intrinsics: Tensor = field(default_factory=lambda: _vector(1.01, 0.004, 0.995, -0.003, 0.002, 1.005))
    accel_intrinsics: Tensor = field(default_factory=lambda: _vector(0.99, -0.005, 1.008, 0.004, 0.003, 1.003))

    def as_dict(self) -> dict[str, Tensor]:
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    def ideal(self, *, lever_arm: bool = False, rotation: bool = False, intrinsics: bool = False) -> Calibration:
        """This calibration with the chosen parts made ideal (no lever arm, Q = I, T = I): what a
        model that does not estimate them assumes."""
        if lever_arm:
            self.lever_arm = torch.zeros(3, dtype=F64)
        if rotation:
            self.imu_rotation = torch.eye(3, dtype=F64)
        if intrinsics:
            self.gyro_intrinsics = torch.tensor(IDENTITY, dtype=F64)
            self.accel_intrinsics = torch.tensor(IDENTITY, dtype=F64)
        return self


@dataclass
class NoiseLevels:
    """White-noise standard deviations of the simulated streams."""

    orientation: float = 0.003  # rad
    position: float = 0.0005  # m
    gyro: float = 0.01  # rad/s
    accel: float = 0.1  # m/s²

    def as_dict(self) -> dict[str, float]:
        return {"orientation": self.orientation, "position": self.position, "gyroscope": self.gyro, "accelerometer": self.accel}


def _triangular(entries: Tensor) -> Tensor:
    T = torch.zeros(3, 3, dtype=entries.dtype)
    T[(0, 1, 1, 2, 2, 2), (0, 0, 1, 0, 1, 2)] = entries
    return T


def truth_spline(seed: int, duration: float, rotation_step: float = 0.5, position_step: float = 0.1) -> ts.SO3xR3Spline:
    """The ground-truth body trajectory over at least [−0.1, duration + 0.1] s."""
    g = torch.Generator().manual_seed(seed)
    order, dt = 5, 0.25
    t0 = -0.1
    num_knots = math.ceil((duration + 0.2) / dt) + order
    steps = rotation_step * torch.nn.functional.normalize(torch.randn(num_knots, 3, generator=g, dtype=F64), dim=-1)
    rotations = [ts.so3.exp(torch.randn(3, generator=g, dtype=F64))]
    for n in range(1, num_knots):
        rotations.append(ts.so3.exp(steps[n]) @ rotations[-1])
    positions = (position_step * torch.randn(num_knots, 3, generator=g, dtype=F64)).cumsum(0)
    return ts.SO3xR3Spline(torch.stack(rotations), positions, order=order, dt=dt, t0=t0, trainable=False)


def simulate_trial(
    seed: int,
    duration: float = 10.0,
    rate: float = 100.0,
    calibration: Calibration | None = None,
    noise: NoiseLevels | None = None,
    rotation_step: float = 0.5,
    bias_walk: tuple[float, float] = (0.0, 0.0),
    dropouts: float = 0.0,
) -> tuple[Trial, Calibration, NoiseLevels]:
    """A simulated trial of ``duration`` s at ``rate`` Hz (see the module docstring).

    ``rotation_step=0`` gives a trajectory without rotation (the lever arm is then unobservable).
    bias_walk: random-walk densities of the gyroscope and accelerometer biases (rad/s/√s, m/s²/√s):
    the biases start at the calibration's and wander (the calibration then holds their mean).
    dropouts: the fraction of rows without motion capture, in gaps of 5–100 rows.
    Returns (trial, the true calibration, the noise levels used).
    """
    calibration = calibration or Calibration()
    noise = noise or NoiseLevels()
    truth = truth_spline(seed, duration, rotation_step)
    g = torch.Generator().manual_seed(10_000 + seed)
    t = torch.arange(0, round(duration * rate), dtype=F64) / rate
    M = len(t)

    def white(sigma: float) -> Tensor:
        return sigma * torch.randn(M, 3, generator=g, dtype=F64)

    pose = truth.evaluate(t, derivatives=0).value
    R_mocap = ts.so3.exp(white(noise.orientation)) @ pose[:, :3, :3]
    p_mocap = pose[:, :3, 3] + white(noise.position)

    c = calibration
    # (M, 3) each; drawn only when asked for, so that a trial without them is unchanged.
    walks = [white(density / math.sqrt(rate)).cumsum(0) if density else torch.zeros(M, 3, dtype=F64) for density in bias_walk]
    if bias_walk[0] or bias_walk[1]:
        c.gyro_bias = c.gyro_bias + walks[0].mean(0)  # the constant a fit estimates: the mean bias
        c.accel_bias = c.accel_bias + walks[1].mean(0)
        walks = [w - w.mean(0) for w in walks]
    out = truth.evaluate(t + float(c.time_offset), derivatives=2)
    R = out.value[:, :3, :3]
    w, w_dot, p_ddot = out.velocity[:, 3:], out.acceleration[:, 3:], out.acceleration[:, :3]
    r = c.lever_arm.expand(M, 3)
    f = (R.transpose(-1, -2) @ (p_ddot + c.gravity).unsqueeze(-1)).squeeze(-1)
    f = f + torch.linalg.cross(w_dot, r) + torch.linalg.cross(w, torch.linalg.cross(w, r))
    Qt = c.imu_rotation.transpose(0, 1)
    gyro = (_triangular(c.gyro_intrinsics) @ Qt @ w.unsqueeze(-1)).squeeze(-1) + c.gyro_bias + walks[0] + white(noise.gyro)
    accel = (_triangular(c.accel_intrinsics) @ Qt @ f.unsqueeze(-1)).squeeze(-1) + c.accel_bias + walks[1] + white(noise.accel)
    quaternion = ts.so3.to_quaternion(R_mocap)
    if dropouts > 0:
        lost = torch.zeros(M, dtype=torch.bool)
        while float(lost.float().mean()) < dropouts:
            first = int(torch.randint(0, M, (1,), generator=g))
            lost[first : first + int(torch.randint(5, 101, (1,), generator=g))] = True
        lost[[0, -1]] = False  # the fit spans the motion capture: keep both ends
        quaternion[lost] = float("nan")
        p_mocap[lost] = float("nan")
    trial = Trial(
        time=t,
        gyro=gyro,
        accel=accel,
        quaternion=quaternion,
        position=p_mocap,
        movement=torch.ones(M, dtype=torch.bool),
    )
    return trial, calibration, noise
