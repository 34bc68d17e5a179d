"""The sensors of a rig, as a calibration session takes them.

Each sensor holds its measurements on the session's clock (float64 seconds since one origin, from
int64 nanosecond stamps) and what is known about it beforehand (an IMU's noise densities, a
camera's model and intrinsics, a first guess of an extrinsic). A session turns them into residual
blocks and starting values; the sensors themselves hold no estimation state.

Frames: an IMU measures in its own frame, which is the body frame of the estimated trajectory
(T_WB: body → world). A camera's extrinsic is given Kalibr's way, T_cam_imu (p_cam = T_cam_imu ·
p_imu), and its clock's offset as Kalibr's ``timeshift_cam_imu`` (t_imu = t_cam + shift).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..cameras import INTRINSICS, camera_model
from ..lie import se3
from ..targets import TargetObservations

F64 = torch.float64


@dataclass(frozen=True)
class ImuNoise:
    """An IMU's noise model in continuous time (Kalibr's ``imu.yaml``).

    Densities of the white noise: gyroscope [rad/s/√Hz], accelerometer [m/s²/√Hz]; random walks of
    the biases: gyroscope [rad/s²/√Hz], accelerometer [m/s³/√Hz]; ``update_rate`` [Hz]. The
    discrete std of one sample is density · √rate (:meth:`gyroscope_sigma`, :meth:`accelerometer_sigma`).
    """

    gyroscope_noise_density: float
    accelerometer_noise_density: float
    gyroscope_random_walk: float
    accelerometer_random_walk: float
    update_rate: float

    def __post_init__(self):
        for name in ("gyroscope_noise_density", "accelerometer_noise_density", "update_rate"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"ImuNoise.{name} must be a positive number, got {value!r}")
        for name in ("gyroscope_random_walk", "accelerometer_random_walk"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"ImuNoise.{name} must be a number ≥ 0, got {value!r}")

    @property
    def gyroscope_sigma(self) -> float:
        """The std of one gyroscope sample [rad/s]: density · √rate."""
        return self.gyroscope_noise_density * math.sqrt(self.update_rate)

    @property
    def accelerometer_sigma(self) -> float:
        """The std of one accelerometer sample [m/s²]: density · √rate."""
        return self.accelerometer_noise_density * math.sqrt(self.update_rate)


@dataclass(frozen=True)
class Imu:
    """An IMU's samples: times (S,) float64 s on the session clock, gyro (S, 3) rad/s, accel (S, 3)
    m/s² (specific force f = Rᵀ(p̈ + g), g pointing up), in the IMU frame; ``noise`` its model if known.
    ``origin_ns``: the int64 stamp that is t = 0 of ``times`` (where the other sensors' stamps are
    put on the same clock)."""

    times: Tensor
    gyro: Tensor
    accel: Tensor
    noise: ImuNoise | None = None
    name: str = "imu0"
    origin_ns: int = 0

    def __post_init__(self):
        times = torch.as_tensor(self.times, dtype=F64)
        S = len(times)
        if times.ndim != 1 or S < 2:
            raise ValueError(f"an IMU needs at least 2 samples with times (S,), got {tuple(times.shape)}")
        if not bool(torch.isfinite(times).all()) or not bool((times.diff() > 0).all()):
            raise ValueError(f"{self.name}: sample times must be finite and strictly increasing")
        for what in ("gyro", "accel"):
            value = torch.as_tensor(getattr(self, what), dtype=F64)
            if value.shape != (S, 3):
                raise ValueError(f"{self.name}: {what} must have shape ({S}, 3) like the times, got {tuple(value.shape)}")
            object.__setattr__(self, what, value)
        object.__setattr__(self, "times", times)

    def __len__(self) -> int:
        return len(self.times)

    @staticmethod
    def from_recording(recording, noise: ImuNoise | None = None, name: str = "imu0") -> Imu:
        """The IMU stream of a :class:`torchspline.io.Recording` (times since its origin)."""
        if recording.imu is None or len(recording.imu) == 0:
            raise ValueError(f"{recording.source or 'the recording'}: no IMU samples")
        return Imu(recording.imu_times, recording.imu.gyro, recording.imu.accel, noise, name, recording.origin_ns)

    def select(self, keep: Tensor) -> Imu:
        return Imu(self.times[keep], self.gyro[keep], self.accel[keep], self.noise, self.name, self.origin_ns)

    def sigmas(self, gyro: float | None, accel: float | None, defaults: tuple[float, float]) -> tuple[float, float]:
        """The σ of one gyroscope [rad/s] and accelerometer [m/s²] sample a fit weighs them with:
        ``gyro`` / ``accel`` where given, else the noise model's (density · √rate), else ``defaults``."""
        noise = self.noise
        sigma_g = gyro if gyro is not None else (noise.gyroscope_sigma if noise is not None else defaults[0])
        sigma_a = accel if accel is not None else (noise.accelerometer_sigma if noise is not None else defaults[1])
        return sigma_g, sigma_a


@dataclass(frozen=True)
class Camera:
    """A camera: its model (a :mod:`torchspline.cameras` name: "pinhole-radtan", "pinhole-equi"),
    intrinsics (8,) (fx, fy, cx, cy and four distortion coefficients), resolution (width, height)
    in pixels, and its target observations.

    ``T_cam_imu`` (4, 4): a known or first-guess extrinsic (p_cam = T_cam_imu · p_imu), None when
    a session is to find it from the rotation rates. ``timeshift_cam_imu`` [s]: t_imu = t_cam +
    shift (a first guess). ``rolling_shutter``: whether the rows are exposed one after another (a
    line delay is then estimated). ``rostopic``: kept for the camchain written back.
    """

    intrinsics: Tensor
    resolution: tuple[int, int]
    observations: TargetObservations | None = None
    model: str = "pinhole-radtan"
    name: str = "cam0"
    T_cam_imu: Tensor | None = None
    timeshift_cam_imu: float = 0.0
    rolling_shutter: bool = False
    rostopic: str | None = None
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        camera_model(self.model)  # an unknown name is an error here, not in the solver
        intrinsics = torch.as_tensor(self.intrinsics, dtype=F64)
        if intrinsics.shape != (INTRINSICS,) or not bool(torch.isfinite(intrinsics).all()):
            raise ValueError(
                f"{self.name}: intrinsics must be {INTRINSICS} finite numbers (fx, fy, cx, cy, 4 distortion), got {tuple(intrinsics.shape)}"
            )
        if not (float(intrinsics[0]) > 0 and float(intrinsics[1]) > 0):
            raise ValueError(
                f"{self.name}: the focal lengths must be positive, got fx = {float(intrinsics[0])}, fy = {float(intrinsics[1])}"
            )
        width, height = (int(v) for v in self.resolution)
        if width < 1 or height < 1 or (width, height) != tuple(self.resolution):
            raise ValueError(
                f"{self.name}: resolution must be two whole numbers of pixels (width, height), got {self.resolution}"
            )
        object.__setattr__(self, "intrinsics", intrinsics)
        object.__setattr__(self, "resolution", (width, height))
        if self.T_cam_imu is not None:
            T = torch.as_tensor(self.T_cam_imu, dtype=F64)
            if T.shape != (4, 4) or not bool(torch.isfinite(T).all()):
                raise ValueError(f"{self.name}: T_cam_imu must be a finite 4 × 4 matrix, got {tuple(T.shape)}")
            R = T[:3, :3]
            if float((R.T @ R - torch.eye(3, dtype=F64)).abs().max()) > 1e-6 or float(torch.linalg.det(R)) < 0:
                raise ValueError(f"{self.name}: T_cam_imu's rotation block is not a rotation")
            object.__setattr__(self, "T_cam_imu", T)
        if not math.isfinite(self.timeshift_cam_imu):
            raise ValueError(f"{self.name}: timeshift_cam_imu must be finite, got {self.timeshift_cam_imu}")

    def with_observations(self, observations: TargetObservations) -> Camera:
        from dataclasses import replace

        return replace(self, observations=observations)


@dataclass(frozen=True)
class PoseSource:
    """A pose stream (motion capture, a laser tracker, a reference trajectory) of the body the
    IMU is mounted on: times (P,) float64 s on the session clock, strictly increasing; rotations
    (P, 3, 3) body → world, or None for a position-only tracker; positions (P, 3) m, the body
    origin in the world."""

    times: Tensor
    rotations: Tensor | None
    positions: Tensor
    name: str = "poses"

    def __post_init__(self):
        times = torch.as_tensor(self.times, dtype=F64)
        P = len(times)
        if times.ndim != 1 or P < 2:
            raise ValueError(f"a pose source needs at least 2 poses with times (P,), got {tuple(times.shape)}")
        if not bool(torch.isfinite(times).all()) or not bool((times.diff() > 0).all()):
            raise ValueError(f"{self.name}: pose times must be finite and strictly increasing")
        positions = torch.as_tensor(self.positions, dtype=F64)
        if positions.shape != (P, 3):
            raise ValueError(f"{self.name}: positions must have shape ({P}, 3) like the times, got {tuple(positions.shape)}")
        if self.rotations is not None:
            rotations = torch.as_tensor(self.rotations, dtype=F64)
            if rotations.shape != (P, 3, 3):
                raise ValueError(
                    f"{self.name}: rotations must have shape ({P}, 3, 3) like the times, got {tuple(rotations.shape)}"
                )
            object.__setattr__(self, "rotations", rotations)
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "positions", positions)

    def __len__(self) -> int:
        return len(self.times)

    @property
    def has_orientation(self) -> bool:
        return self.rotations is not None

    def matrices(self) -> Tensor:
        """(P, 4, 4) homogeneous poses T_world_body (raises ValueError without rotations)."""
        if self.rotations is None:
            raise ValueError(f"{self.name}: the pose source has positions only (no orientation)")
        return se3.from_rotation_translation(self.rotations, self.positions)

    @staticmethod
    def from_recording(recording, name: str = "poses") -> PoseSource:
        """The pose stream of a :class:`torchspline.io.Recording` (times since its origin;
        rotations None when the stream has positions only)."""
        poses = recording.poses
        if poses is None or len(poses) == 0:
            raise ValueError(f"{recording.source or 'the recording'}: no poses")
        rotations = poses.rotations() if poses.has_orientation else None
        return PoseSource(recording.pose_times, rotations, poses.position, name)
