"""The BROAD CSV layout: one row per sample, IMU and optical pose side by side.

BROAD — the Berlin Robust Orientation Estimation Assessment Dataset (D. Laidig, M. Caruso,
A. Cereatti, T. Seel, *Data* 6(7):72, 2021) — stores each trial as one comma-separated table with
the header ``t_s, gyr_x_rad_s .. gyr_z_rad_s, acc_x_m_s2 .. acc_z_m_s2, q_w .. q_z, p_x_m .. p_z_m``
(more columns, such as the magnetometer and ``movement``, may follow). t_s is seconds; the
quaternion (w, x, y, z) rotates IMU → world (ENU), p is the marker body's origin in the world.
A row whose optical pose is NaN is a motion-capture dropout; the IMU values of that row still count.
A broken file is a :class:`FormatError` that names the file line (``data.csv:201: ...``).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from .recording import (
    NS_RANGE_TEXT,
    FormatError,
    ImuSamples,
    PoseSamples,
    Recording,
    broken_line,
    check_quaternions,
    damaged_gzip,
    data_line_numbers,
    finite_rows,
    open_text,
    undecodable_line,
)

COLUMNS = {
    "time": ["t_s"],
    "gyro": ["gyr_x_rad_s", "gyr_y_rad_s", "gyr_z_rad_s"],
    "accel": ["acc_x_m_s2", "acc_y_m_s2", "acc_z_m_s2"],
    "quaternion": ["q_w", "q_x", "q_y", "q_z"],
    "position": ["p_x_m", "p_y_m", "p_z_m"],
}


def _ns_out_of_range(t: np.ndarray) -> np.ndarray:
    """(M,) bool: the finite times (s) whose nanoseconds do not fit an int64 (and non-finite ones)."""
    with np.errstate(over="ignore", invalid="ignore"):
        ns = np.rint(t * 1e9)
    return ~((ns >= -(2.0**63)) & (ns < 2.0**63))  # 2^63 is a float64; NaN compares False


def seconds_to_ns(t) -> torch.Tensor:
    """Float seconds → int64 nanoseconds, rounded to the nearest ns (exact for the decimal stamps
    a CSV holds, up to 9 digits after the point and spans far below 2⁵³ ns). ValueError for a
    non-finite time or one beyond ±9.2e9 s (int64 nanoseconds would overflow)."""
    t = np.asarray(t, dtype=np.float64)
    bad = _ns_out_of_range(t)
    if bad.any():
        i = int(np.flatnonzero(bad.ravel())[0])
        raise ValueError(f"time {float(t.ravel()[i])!r} s (index {i}) is out of range: {NS_RANGE_TEXT}")
    return torch.as_tensor(np.rint(t * 1e9).astype(np.int64))


def read_broad_table(path: str | Path, required: tuple[str, ...] = ()) -> tuple[dict[str, int], np.ndarray]:
    """The header (name → column) and the float64 table (M, C) of a BROAD CSV (optionally .gz).

    Raises FileNotFoundError, or :class:`FormatError` naming the file line (``PATH:LINE: ...``,
    the header is line 1) for an empty file, missing columns, no data rows, a row without the
    header's number of fields, a field that is not a number, bytes that are not UTF-8 text,
    non-finite or non-increasing times, times beyond ±9.2e9 s (int64 nanoseconds), or a damaged
    ``.gz``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such data file: {path}")
    with damaged_gzip(path):
        return _read_broad_table(path, required)


def _read_broad_table(path: Path, required: tuple[str, ...]) -> tuple[dict[str, int], np.ndarray]:
    with open_text(path) as f:
        first = f.readline()
    if "\ufffd" in first and (bad := undecodable_line(path)):
        raise bad
    header = [c.strip() for c in first.strip().split(",")]
    needed = [c for cols in COLUMNS.values() for c in cols] + list(required)
    if not first.strip():
        found = "the file is empty" if not first else "the first line is blank"
        raise FormatError(f"{path}:1: {found}; a BROAD CSV starts with the header {','.join(needed)!r}")
    missing = [c for c in needed if c not in header]
    if missing:
        raise FormatError(f"{path}:1: the header lacks the BROAD columns {missing} (it has {header})")
    # np.loadtxt parses in C (an hour at 285.714 Hz, a million rows, in seconds); "nan" fields are
    # dropouts. Only when it fails is the text read again, to find the line at fault.
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "loadtxt: input contained no data": raised below
            table = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64, ndmin=2)
    except ValueError as error:  # a UnicodeDecodeError too
        raise broken_line(path, header, error, skip=1) from None
    if len(table) == 0:
        raise FormatError(f"{path}:1: only a header, no data rows")
    if table.shape[1] != len(header):  # every row has the same count, another than the header's
        raise broken_line(path, header, None, skip=1)
    index = {name: i for i, name in enumerate(header)}
    time = table[:, index["t_s"]]
    lines = lambda: data_line_numbers(path, skip=1)  # noqa: E731 (the file line of each row, on an error only)
    finite = np.isfinite(time)
    if not finite.all():
        i = int(np.flatnonzero(~finite)[0])
        raise FormatError(f"{path}:{lines()[i]}: the time t_s is {float(time[i])!r}; times must be finite")
    out = _ns_out_of_range(time)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise FormatError(f"{path}:{lines()[i]}: the time t_s = {float(time[i])!r} s is out of range: {NS_RANGE_TEXT}")
    step = np.diff(time)
    if (step <= 0).any():
        i = int(np.flatnonzero(step <= 0)[0])
        kind = "duplicate times" if step[i] == 0 else "times go back"
        a, b = lines()[i : i + 2]
        raise FormatError(
            f"{path}:{b}: {kind} at lines {a} and {b} ({float(time[i])!r} s then {float(time[i + 1])!r} s); "
            "times must be strictly increasing"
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
    check_quaternions(cols["quaternion"], str(path), lines=lambda: data_line_numbers(path, skip=1))
    return recording_from_rows(
        cols["time"][:, 0], cols["gyro"], cols["accel"], cols["quaternion"], cols["position"], source=str(path)
    )
