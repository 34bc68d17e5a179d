"""Calibration workflows: sensors, their starting points and the sessions that estimate them.

A session gathers sensor objects (an IMU with its noise model, a pose source such as motion
capture, cameras with their target observations), builds the estimation problem from them, solves
it and returns a result with the estimates, their std and correlations, residual statistics and
report plots. See docs/calibration.md ("Calibrate your rig").

    from torchspline.calibration import Imu, PoseSource, ImuPoseCalibration, ImuPoseOptions
    result = ImuPoseCalibration(Imu.from_recording(rec), PoseSource.from_recording(rec)).run()
"""

from __future__ import annotations

from . import initialization, intrinsics, report
from .camera_imu import CameraImuCalibration, CameraImuOptions, CameraImuResult
from .imu_poses import ImuPoseCalibration, ImuPoseOptions, ImuPoseResult
from .intrinsics import IntrinsicsResult, calibrate_intrinsics, initial_intrinsics, reprojection_step
from .sensors import Camera, Imu, ImuNoise, PoseSource

__all__ = [
    "Camera",
    "CameraImuCalibration",
    "CameraImuOptions",
    "CameraImuResult",
    "Imu",
    "ImuNoise",
    "ImuPoseCalibration",
    "ImuPoseOptions",
    "ImuPoseResult",
    "IntrinsicsResult",
    "PoseSource",
    "calibrate_intrinsics",
    "initial_intrinsics",
    "initialization",
    "intrinsics",
    "report",
    "reprojection_step",
]
