"""Calibration workflows: sensors, their starting points and the sessions that estimate them.

A session gathers sensor objects (an IMU with its noise model, a pose source such as motion
capture, cameras with their target observations), builds the estimation problem from them, solves
it and returns a result with the estimates, their std and correlations, residual statistics and
report plots. See docs/calibration.md ("Calibrate your rig").
"""

from __future__ import annotations

from . import initialization, intrinsics
from .intrinsics import IntrinsicsResult, calibrate_intrinsics, initial_intrinsics, reprojection_step
from .sensors import Camera, Imu, ImuNoise

__all__ = [
    "Camera",
    "Imu",
    "ImuNoise",
    "IntrinsicsResult",
    "calibrate_intrinsics",
    "initial_intrinsics",
    "initialization",
    "intrinsics",
    "reprojection_step",
]
