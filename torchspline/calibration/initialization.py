"""Starting points of a calibration: knots from poses, gravity from the accelerometer, a sensor's
rotation from its rotation rates.

None of these is an estimate: each gives the solver a start close enough to converge from (see
docs/calibration.md). They are shared by every calibration session (IMU + poses, camera + IMU) and
the sliding-window estimator.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from ..lie import so3

if TYPE_CHECKING:
    from .. import io

GRAVITY_INIT_SECONDS = 0.5  # the accelerometer samples that initialize the gravity direction


def knot_times(t0: float, dt: float, num_knots: int, order: int) -> torch.Tensor:
    """(N,) the time near which each knot has its largest weight: t0 + (n + 1 − k/2)·dt, the
    middle of its support (where a knot initialized from a sample at that time belongs)."""
    return t0 + (torch.arange(num_knots, dtype=torch.float64) + 1 - order / 2) * dt


def _nearest(t: torch.Tensor, times: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For sorted sample times t (S,) and query times (M,): the bracketing right index (M,) in
    [1, S−1] and the index of the nearer sample (ties to the earlier one)."""
    right = torch.searchsorted(t, times).clamp(1, len(t) - 1)
    left_closer = (times - t[right - 1]).abs() <= (t[right] - times).abs()
    return right, torch.where(left_closer, right - 1, right)


def knots_from_poses(
    pose_times: torch.Tensor, rotations: torch.Tensor, positions: torch.Tensor, knot_times: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation (N, 3, 3) and position (N, 3) knots from poses (times (P,) s, rotations (P, 3, 3),
    positions (P, 3)) nearest the knot times (N,).

    A starting point for the solver, not an estimate: each knot takes the rotation of the pose
    closest in time; positions are linearly interpolated between poses.
    """
    if len(pose_times) < 2:
        raise ValueError("fewer than two poses to start the knots from")
    t = pose_times
    tk = knot_times.clamp(float(t[0]), float(t[-1]))
    right, idx = _nearest(t, tk)
    w = ((tk - t[right - 1]) / (t[right] - t[right - 1])).unsqueeze(-1)
    positions = (1 - w) * positions[right - 1] + w * positions[right]
    return so3.project(rotations[idx]), positions


def initial_knots(recording: io.Recording, knot_times: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`knots_from_poses` on the poses of a recording (which must have orientations)."""
    poses = recording.poses
    if poses is None or len(poses) < 2:
        raise ValueError("the recording has fewer than two poses")
    return knots_from_poses(recording.pose_times, poses.rotations(), poses.position, knot_times)


def nearest_rows(pose_times: torch.Tensor, times: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For each time (M,): the index of the nearest pose (pose_times (P,), sorted), and whether
    that pose lies within half the median pose interval (a pose of "the same instant"; BROAD stamps
    the IMU and the mocap alike)."""
    t = pose_times
    _, idx = _nearest(t, times)
    tolerance = 0.5 * float(t.diff().median()) if len(t) > 1 else 0.0
    return idx, (t[idx] - times).abs() <= tolerance


def nearest_pose_rows(recording: io.Recording, times: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`nearest_rows` on the pose times of a recording."""
    return nearest_rows(recording.pose_times, times)


def gravity_from_accelerometer(R: torch.Tensor, accel: torch.Tensor, magnitude: float) -> torch.Tensor:
    """g (3,) "up" in the world from accelerometer samples (M, 3) and the body rotations (M, 3, 3)
    at their times: near rest ã ≈ Rᵀ g, so g ≈ mean(R ã), scaled to ``magnitude``."""
    g = (R @ accel.unsqueeze(-1)).squeeze(-1).mean(0)
    return g * (magnitude / g.norm())


def rotation_from_rates(imu_times, gyro, pose_times, rotations, spacing: float = 0.05) -> torch.Tensor:
    """Q (3, 3) with ω_pose ≈ Q ω_gyro: the rotation from the gyroscope's axes to the pose body's.

    ω_pose from pairs of poses about ``spacing`` seconds apart (Log(R_iᵀ R_j)/Δt, body frame; a
    longer baseline than consecutive mocap samples, whose noise would dominate), ω_gyro the mean
    of the gyroscope between them; Q minimizes Σ‖ω_pose − Q ω_gyro‖² (Kabsch, by SVD). Raises
    ValueError when the rates do not determine it (fewer than two independent directions)."""
    dt = pose_times.diff()
    step = max(1, round(spacing / float(dt.median()))) if len(dt) else 1
    i = torch.arange(0, len(pose_times) - step, step)
    j = i + step
    span = pose_times[j] - pose_times[i]
    close = span < 1.5 * step * float(dt.median())  # no dropout between the pair
    w_pose = so3.log(rotations[i].transpose(-1, -2) @ rotations[j]) / span[:, None]
    cumulative = torch.cat((torch.zeros(1, 3, dtype=gyro.dtype), gyro.cumsum(0)))
    lo, hi = torch.searchsorted(imu_times, pose_times[i]), torch.searchsorted(imu_times, pose_times[j], right=True)
    count = (hi - lo).clamp_min(1)
    w_gyro = (cumulative[hi] - cumulative[lo]) / count[:, None]
    ok = close & (hi > lo)
    H = w_pose[ok].T @ w_gyro[ok]
    U, sv, Vh = torch.linalg.svd(H)
    if int(ok.sum()) < 2 or not float(sv[1]) > 1e-6 * float(sv[0]):
        raise ValueError("the rotation rates do not determine the sensor rotation (too little rotation about two axes)")
    S = torch.diag(torch.tensor([1.0, 1.0, float(torch.linalg.det(U @ Vh))], dtype=U.dtype))
    return U @ S @ Vh


def gravity_from_poses(
    imu_times: torch.Tensor,
    accel: torch.Tensor,
    pose_times: torch.Tensor,
    rotations: torch.Tensor,
    magnitude: float,
    seconds: float = GRAVITY_INIT_SECONDS,
) -> torch.Tensor:
    """g (3,) "up" in the world frame from the first ``seconds`` of accelerometer samples (times
    (S,) s, accel (S, 3) m/s²): with the IMU near rest ã ≈ Rᵀ g, so g ≈ mean(R ã) (R (P, 3, 3) from
    the pose at the same instant, pose_times (P,)), scaled to ``magnitude``. Without a pose at the
    same instant as any sample: g = (0, 0, magnitude)."""
    idx, matched = nearest_rows(pose_times, imu_times)
    rows = matched & (imu_times < float(pose_times[0]) + seconds)
    if int(rows.sum()) == 0:
        rows = matched
    if int(rows.sum()) == 0:
        return torch.tensor([0.0, 0.0, magnitude], dtype=imu_times.dtype)
    # Indexing the rotations, not selecting poses: with poses slower than the IMU an index repeats.
    return gravity_from_accelerometer(rotations[idx[rows]], accel[rows], magnitude)


def initial_gravity(recording: io.Recording, magnitude: float, seconds: float = GRAVITY_INIT_SECONDS) -> torch.Tensor:
    """:func:`gravity_from_poses` on the IMU and pose streams of a recording."""
    if recording.imu is None or recording.poses is None:  # the message of Recording.imu_times / pose_times
        what = "IMU samples" if recording.imu is None else "poses"
        raise ValueError(f"{recording.source or 'the recording'} has no {what}")
    return gravity_from_poses(
        recording.imu_times, recording.imu.accel, recording.pose_times, recording.poses.rotations(), magnitude, seconds
    )
