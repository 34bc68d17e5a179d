"""Loading BROAD IMU + motion-capture trials (the format documented in data/broad/README.md).

BROAD — the Berlin Robust Orientation Estimation Assessment Dataset (D. Laidig, M. Caruso,
A. Cereatti, T. Seel, Data 6(7):72, 2021), CC BY 4.0.
"""

from __future__ import annotations

import gzip
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

import torchspline as ts

COLUMNS = {
    "time": ["t_s"],
    "gyro": ["gyr_x_rad_s", "gyr_y_rad_s", "gyr_z_rad_s"],
    "accel": ["acc_x_m_s2", "acc_y_m_s2", "acc_z_m_s2"],
    "quaternion": ["q_w", "q_x", "q_y", "q_z"],
    "position": ["p_x_m", "p_y_m", "p_z_m"],
}


@dataclass
class Trial:
    """One trial, rows in time order (NaN where a stream dropped out).

    time (M,) s; gyro (M, 3) rad/s and accel (M, 3) m/s², IMU (body) frame; quaternion (M, 4)
    (w, x, y, z) IMU → ENU world; position (M, 3) m, ENU; movement (M,) bool.
    """

    time: Tensor
    gyro: Tensor
    accel: Tensor
    quaternion: Tensor
    position: Tensor
    movement: Tensor

    def __len__(self) -> int:
        return self.time.shape[0]

    @property
    def mocap_valid(self) -> Tensor:
        """(M,) rows where the optical pose is present (finite)."""
        return torch.isfinite(self.quaternion).all(-1) & torch.isfinite(self.position).all(-1)

    @property
    def imu_valid(self) -> Tensor:
        return torch.isfinite(self.gyro).all(-1) & torch.isfinite(self.accel).all(-1)

    def window(self, start: float | None = None, duration: float | None = None) -> Trial:
        """Rows with start ≤ time < start + duration (None: from the first row / to the end)."""
        t = self.time
        keep = torch.ones_like(t, dtype=torch.bool)
        if start is not None:
            keep &= t >= start
        if duration is not None:
            keep &= t < (start if start is not None else float(t[0])) + duration
        if not bool(keep.any()):
            raise ValueError(
                f"no rows in the window start={start}, duration={duration} (data spans {float(t[0]):.3f}–{float(t[-1]):.3f} s)"
            )
        return Trial(*(getattr(self, f)[keep] for f in ("time", "gyro", "accel", "quaternion", "position", "movement")))


def write_trial(trial: Trial, path: str | Path) -> None:
    """Write a trial in the BROAD CSV format (the columns of :data:`COLUMNS` and ``movement``;
    gzip-compressed if the name ends in .gz). NaN rows stay "nan"."""
    names = [c for cols in COLUMNS.values() for c in cols] + ["movement"]
    data = torch.cat(
        (
            trial.time[:, None],
            trial.gyro,
            trial.accel,
            trial.quaternion,
            trial.position,
            trial.movement[:, None].to(trial.time.dtype),
        ),
        dim=1,
    ).numpy()
    np.savetxt(path, data, fmt="%.10g", delimiter=",", header=",".join(names), comments="")


def trim_to_mocap(trial: Trial) -> Trial:
    """The rows from the first to the last valid motion-capture row: at the ends of a trial where
    the optical pose is missing (BROAD trial 09 ends with 2.1 s of dropout) nothing but the IMU
    observes the trajectory, and the last knots of a fine spline would not be determined at all."""
    valid = torch.nonzero(trial.mocap_valid).flatten()
    if len(valid) == 0:
        raise ValueError("the trial has no valid motion-capture rows")
    keep = slice(int(valid[0]), int(valid[-1]) + 1)
    return Trial(*(getattr(trial, f)[keep] for f in ("time", "gyro", "accel", "quaternion", "position", "movement")))


def load_trial(path: str | Path, dtype: torch.dtype = torch.float64) -> Trial:
    """Read a BROAD CSV (optionally .gz). Raises ValueError for missing columns or unsorted times."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such data file: {path}")
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        header = f.readline().strip().split(",")
    needed = [c for cols in COLUMNS.values() for c in cols] + ["movement"]
    missing = [c for c in needed if c not in header]
    if missing:
        raise ValueError(f"{path} lacks the BROAD columns {missing}")
    # np.loadtxt parses in C (an hour at 285.714 Hz, a million rows, in seconds); "nan" fields are dropouts.
    table = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64, ndmin=2)
    index = {name: i for i, name in enumerate(header)}
    column = lambda cols: torch.as_tensor(table[:, [index[c] for c in cols]], dtype=dtype)  # noqa: E731
    time = column(COLUMNS["time"])[:, 0]
    if not bool(torch.isfinite(time).all()):
        raise ValueError(f"{path}: the time column t_s has non-finite entries")
    if bool((time.diff() <= 0).any()):
        raise ValueError(f"{path}: times are not strictly increasing")
    movement = torch.as_tensor(np.nan_to_num(table[:, index["movement"]]) > 0.5)
    return Trial(
        time,
        column(COLUMNS["gyro"]),
        column(COLUMNS["accel"]),
        column(COLUMNS["quaternion"]),
        column(COLUMNS["position"]),
        movement,
    )


def initial_knots(trial: Trial, knot_times: Tensor) -> tuple[Tensor, Tensor]:
    """Rotation (N, 3, 3) and position (N, 3) knots from the optical poses nearest the knot times.

    A starting point for the solver, not an estimate: each knot takes the valid mocap sample
    closest in time (rotations), positions are linearly interpolated between valid samples.
    """
    valid = trial.mocap_valid
    if int(valid.sum()) < 2:
        raise ValueError("the trial has fewer than two valid motion-capture rows")
    t = trial.time[valid]
    q = trial.quaternion[valid]
    p = trial.position[valid]
    tk = knot_times.clamp(float(t[0]), float(t[-1]))
    nearest = torch.searchsorted(t, tk).clamp(1, len(t) - 1)
    left_closer = (tk - t[nearest - 1]) < (t[nearest] - tk)
    idx = torch.where(left_closer, nearest - 1, nearest)
    rotations = ts.so3.from_quaternion(q[idx] / q[idx].norm(dim=-1, keepdim=True))
    w = ((tk - t[nearest - 1]) / (t[nearest] - t[nearest - 1])).unsqueeze(-1)
    positions = (1 - w) * p[nearest - 1] + w * p[nearest]
    return ts.so3.project(rotations), positions
