"""The BROAD CSV layout: one row per sample, IMU and optical pose side by side.

BROAD — the Berlin Robust Orientation Estimation Assessment Dataset (D. Laidig, M. Caruso,
A. Cereatti, T. Seel, *Data* 6(7):72, 2021) — stores each trial as one comma-separated table with
the header ``t_s, gyr_x_rad_s .. gyr_z_rad_s, acc_x_m_s2 .. acc_z_m_s2, q_w .. q_z, p_x_m .. p_z_m``
(more columns, such as the magnetometer and ``movement``, may follow). t_s is seconds; the
quaternion (w, x, y, z) rotates IMU → world (ENU), p is the marker body's origin in the world.
A row whose optical pose is NaN is a motion-capture dropout; the IMU values of that row still count.
"""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import torch

from .recording import FormatError, ImuSamples, PoseSamples, Recording, finite_rows

COLUMNS = {
    "time": ["t_s"],
    "gyro": ["gyr_x_rad_s", "gyr_y_rad_s", "gyr_z_rad_s"],
    "accel": ["acc_x_m_s2", "acc_y_m_s2", "acc_z_m_s2"],
    "quaternion": ["q_w", "q_x", "q_y", "q_z"],
    "position": ["p_x_m", "p_y_m", "p_z_m"],
}


def seconds_to_ns(t) -> torch.Tensor:
    """Float seconds → int64 nanoseconds, rounded to the nearest ns (exact for the decimal stamps
    a CSV holds, up to 9 digits after the point and spans far below 2⁵³ ns)."""
    return torch.as_tensor(np.rint(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64))


def read_broad_table(path: str | Path, required: tuple[str, ...] = ()) -> tuple[dict[str, int], np.ndarray]:
    """The header (name → column) and the float64 table (M, C) of a BROAD CSV (optionally .gz).

    Raises FileNotFoundError, or :class:`FormatError` for missing columns, non-finite or
    non-increasing times."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such data file: {path}")
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        header = [c.strip() for c in f.readline().strip().split(",")]
    needed = [c for cols in COLUMNS.values() for c in cols] + list(required)
    missing = [c for c in needed if c not in header]
    if missing:
        raise FormatError(f"{path} lacks the BROAD columns {missing} (its header: {header})")
    # np.loadtxt parses in C (an hour at 285.714 Hz, a million rows, in seconds); "nan" fields are dropouts.
    table = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64, ndmin=2)
    index = {name: i for i, name in enumerate(header)}
    time = table[:, index["t_s"]]
    if not np.isfinite(time).all():
        raise FormatError(f"{path}: the time column t_s has non-finite entries")
    step = np.diff(time)
    if (step <= 0).any():
        i = int(np.flatnonzero(step <= 0)[0])
        kind = "duplicate times" if step[i] == 0 else "times go back"
        raise FormatError(
            f"{path}: {kind} at data rows {i} and {i + 1} ({time[i]!r} s, {time[i + 1]!r} s): times are not strictly increasing"
        )
    return index, table


def recording_from_rows(time_s, gyro, accel, quaternion, position, source: str = "", format: str = "broad") -> Recording:
    """A :class:`Recording` from row-aligned arrays (M,), (M, 3), (M, 3), (M, 4), (M, 3) as BROAD
    stores them: each stream keeps its finite rows (the others are counted as dropped)."""
    stamps = seconds_to_ns(time_s)
    imu_rows = finite_rows(gyro, accel)
    pose_rows = finite_rows(quaternion, position)
    imu_keep, pose_keep = torch.as_tensor(imu_rows), torch.as_tensor(pose_rows)
    as64 = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
    imu = ImuSamples(stamps[imu_keep], as64(gyro)[imu_keep], as64(accel)[imu_keep], dropped=int((~imu_keep).sum()))
    poses = PoseSamples(
        stamps[pose_keep], as64(position)[pose_keep], as64(quaternion)[pose_keep], dropped=int((~pose_keep).sum())
    )
    origin = int(stamps[0]) if len(stamps) else None  # the first row, whichever stream it holds
    return Recording.of(imu, poses, origin_ns=origin, source=source, format=format)


def read_broad(path: str | Path) -> Recording:
    """A BROAD trial CSV (optionally .gz) as a :class:`Recording` (origin: the first row)."""
    index, table = read_broad_table(path)
    cols = {name: table[:, [index[c] for c in names]] for name, names in COLUMNS.items()}
    return recording_from_rows(
        cols["time"][:, 0], cols["gyro"], cols["accel"], cols["quaternion"], cols["position"], source=str(path)
    )
