"""The EuRoC / ASL dataset layout: one folder per sensor under ``mav0/``, one CSV per sensor.

    mav0/imu0/data.csv                          #timestamp [ns], w_RS_S_x .. w_RS_S_z [rad s^-1], a_RS_S_x .. a_RS_S_z [m s^-2]
    mav0/state_groundtruth_estimate0/data.csv   #timestamp, p_RS_R_x .. p_RS_R_z [m], q_RS_w .. q_RS_z [], (v, b_w, b_a ...)
    mav0/vicon0/data.csv                        #timestamp [ns], p_RS_R_x .. p_RS_R_z [m], q_RS_w .. q_RS_z []
    mav0/leica0/data.csv                        #timestamp [ns], p_RS_R_x .. p_RS_R_z [m]   (a laser tracker: no orientation)

(M. Burri et al., *The EuRoC micro aerial vehicle datasets*, IJRR 35(10), 2016.) The names say
the frames: ``p_RS_R`` is the position of the sensor frame S in the reference frame R, expressed
in R; ``q_RS`` (w, x, y, z) rotates S → R; ``w_RS_S`` / ``a_RS_S`` are the IMU's angular rate and
specific force in S. So a pose row is T_RS = T_world_body, the convention of this library. Each
sensor folder also has a ``sensor.yaml`` with its extrinsics ``T_BS`` in the body frame B; the
readers here return the poses as the file states them and do not apply ``T_BS`` (the calibration
fit estimates the IMU's lever arm and rotation in the pose sensor's body itself).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from .recording import (
    FormatError,
    ImuSamples,
    PoseSamples,
    Recording,
    broken_line,
    check_quaternions,
    check_stamps,
    data_line_numbers,
    finite_rows,
    open_text,
    undecodable_line,
)

IMU_COLUMNS = ("w_RS_S_x", "w_RS_S_y", "w_RS_S_z", "a_RS_S_x", "a_RS_S_y", "a_RS_S_z")
POSITION_COLUMNS = ("p_RS_R_x", "p_RS_R_y", "p_RS_R_z")
QUATERNION_COLUMNS = ("q_RS_w", "q_RS_x", "q_RS_y", "q_RS_z")
# The pose sensors looked for, in this order, when none is named.
POSE_SENSORS = ("state_groundtruth_estimate0", "vicon0", "leica0")
IMU_HEADER = "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
POSE_HEADER = "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"


def _column_names(header: str) -> list[str]:
    """'#timestamp [ns], p_RS_R_x [m], ...' → ['timestamp', 'p_RS_R_x', ...]."""
    return [c.strip().lstrip("#").split("[")[0].strip() for c in header.strip().split(",")]


def read_sensor_csv(path: Path, columns: tuple[str, ...]) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Stamps (M,) int64 [ns], the named float64 columns (M, C) and the number of rows dropped for
    a non-finite value, of one EuRoC sensor file. Raises :class:`FormatError` naming the file line
    (``PATH:LINE: ...``, the header is line 1) for a missing column, a row with too few fields, a
    value that is not a number, stamps that are not integers, beyond the int64 range or not
    strictly increasing, bytes that are not UTF-8 text, a zero quaternion."""
    if not path.exists():
        raise FileNotFoundError(f"no such EuRoC sensor file: {path}")
    with open_text(path) as f:
        header = f.readline()
    if "\ufffd" in header and (bad := undecodable_line(path)):
        raise bad
    names = _column_names(header)
    if not header.startswith("#") or names[0] != "timestamp":
        raise FormatError(f"{path}:1: the first line must be the EuRoC header '#timestamp [ns],...', got {header.strip()[:80]!r}")
    missing = [c for c in columns if c not in names]
    if missing:
        raise FormatError(f"{path}:1: the header lacks the columns {missing} (it names {names[1:]})")
    usecols = [names.index(c) for c in columns]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # an empty file: "loadtxt: input contained no data"
            # Stamps as int64 (a float64 holds 1.4e18 ns only to 256 ns), values as float64.
            stamps = np.loadtxt(path, delimiter=",", comments="#", usecols=0, dtype=np.int64, ndmin=1)
            values = np.loadtxt(path, delimiter=",", comments="#", usecols=usecols, dtype=np.float64, ndmin=2)
    except (ValueError, OverflowError) as error:  # a UnicodeDecodeError too; only then is the text read again
        raise broken_line(path, names, error, columns=usecols, stamp_first=True) from None
    if len(stamps) == 0:
        raise FormatError(f"{path}:1: only a header, no data rows")
    lines = lambda: data_line_numbers(path, comments="#")  # noqa: E731 (the file line of each row, on an error only)
    check_stamps(torch.as_tensor(stamps), str(path), lines=lines)
    if all(c in columns for c in QUATERNION_COLUMNS):
        check_quaternions(values[:, [columns.index(c) for c in QUATERNION_COLUMNS]], str(path), lines=lines)
    keep = finite_rows(values)
    return torch.as_tensor(stamps[keep]), torch.as_tensor(values[keep]), int((~keep).sum())


def _mav0(path: Path) -> Path:
    path = Path(path)
    if (path / "mav0").is_dir():
        return path / "mav0"
    if path.name == "mav0" and path.is_dir():
        return path
    raise FileNotFoundError(f"{path} is not a EuRoC sequence: no mav0/ folder in it")


def read_euroc(path: str | Path, pose_sensor: str | None = None, imu_sensor: str = "imu0") -> Recording:
    """An EuRoC / ASL sequence (the folder that holds ``mav0/``, or ``mav0`` itself).

    Args:
        path: the sequence folder.
        pose_sensor: the folder under mav0 to take the poses from; by default the first present of
            ``state_groundtruth_estimate0``, ``vicon0``, ``leica0`` (a position-only sensor gives
            ``quaternion=None``).
        imu_sensor: the IMU folder (``imu0``); a sequence without one gives ``imu=None``.
    Returns:
        A :class:`Recording` with origin at the earliest stamp.
    """
    mav0 = _mav0(Path(path))
    imu = None
    if (mav0 / imu_sensor / "data.csv").exists():
        stamps, values, dropped = read_sensor_csv(mav0 / imu_sensor / "data.csv", IMU_COLUMNS)
        imu = ImuSamples(stamps, values[:, :3], values[:, 3:], dropped=dropped)
    if pose_sensor is None:
        present = [s for s in POSE_SENSORS if (mav0 / s / "data.csv").exists()]
        if imu is None and not present:
            raise FileNotFoundError(
                f"{mav0} has neither {imu_sensor}/data.csv nor any of {[f'{s}/data.csv' for s in POSE_SENSORS]}"
            )
        pose_sensor = present[0] if present else None
    poses = None
    if pose_sensor is not None:
        file = mav0 / pose_sensor / "data.csv"
        if not file.exists():
            present = sorted(d.name for d in mav0.iterdir() if (d / "data.csv").exists())
            raise FileNotFoundError(f"no pose sensor {pose_sensor!r} in {mav0} (its sensors: {present})")
        with open_text(file) as f:
            names = _column_names(f.readline())
        has_orientation = all(c in names for c in QUATERNION_COLUMNS)
        columns = POSITION_COLUMNS + (QUATERNION_COLUMNS if has_orientation else ())
        stamps, values, dropped = read_sensor_csv(file, columns)
        poses = PoseSamples(
            stamps, values[:, :3], values[:, 3:7] if has_orientation else None, dropped=dropped, frame="R", child_frame="S"
        )
    return Recording.of(imu, poses, source=str(path), format="euroc")


def read_euroc_imu(path: str | Path) -> Recording:
    """One EuRoC IMU file (``mav0/imu0/data.csv`` on its own, e.g. beside a calibration's corner
    file): a :class:`Recording` of the IMU only, origin at its first stamp."""
    path = Path(path)
    stamps, values, dropped = read_sensor_csv(path, IMU_COLUMNS)
    return Recording.of(
        ImuSamples(stamps, values[:, :3], values[:, 3:], dropped=dropped), None, source=str(path), format="euroc-imu"
    )


def _sensor_yaml(kind: str, rate_hz: float, comment: str) -> str:
    identity = ", ".join(["1.0" if i % 5 == 0 else "0.0" for i in range(16)])
    return (
        f"# written by torchspline\nsensor_type: {kind}\ncomment: {comment}\n"
        f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{identity}]\nrate_hz: {rate_hz:.6g}\n"
    )


def _rate(stamps: torch.Tensor) -> float:
    return (len(stamps) - 1) / ((int(stamps[-1]) - int(stamps[0])) / 1e9) if len(stamps) > 1 else 0.0


def _write_csv(path: Path, header: str, stamps: torch.Tensor, values: np.ndarray) -> None:
    # Stamps as integers, values with 17 significant digits: a float64 reads back bit for bit.
    lines = [header] + [f"{s}," + ",".join(repr(float(v)) for v in row) for s, row in zip(stamps.tolist(), values)]
    path.write_text("\n".join(lines) + "\n")


def write_euroc(recording: Recording, path: str | Path, pose_sensor: str = "state_groundtruth_estimate0") -> Path:
    """Write ``recording`` as an EuRoC sequence: ``path/mav0/imu0/data.csv`` and
    ``path/mav0/<pose_sensor>/data.csv`` (timestamp, p_RS_R, q_RS), each with a ``sensor.yaml``
    (identity ``T_BS``, the mean rate). The ground-truth file holds the pose columns only (no
    velocity or biases). Returns the ``mav0`` folder."""
    mav0 = Path(path) / "mav0"
    if recording.imu is not None:
        (mav0 / "imu0").mkdir(parents=True, exist_ok=True)
        imu = recording.imu
        _write_csv(mav0 / "imu0" / "data.csv", IMU_HEADER, imu.stamps_ns, torch.cat((imu.gyro, imu.accel), 1).numpy())
        (mav0 / "imu0" / "sensor.yaml").write_text(_sensor_yaml("imu", _rate(imu.stamps_ns), "IMU, axes of the body frame"))
    if recording.poses is not None:
        poses = recording.poses
        if poses.quaternion is None:
            raise ValueError("write_euroc writes full poses; this pose stream has positions only")
        (mav0 / pose_sensor).mkdir(parents=True, exist_ok=True)
        values = torch.cat((poses.position, poses.quaternion), 1).numpy()
        _write_csv(mav0 / pose_sensor / "data.csv", POSE_HEADER, poses.stamps_ns, values)
        (mav0 / pose_sensor / "sensor.yaml").write_text(_sensor_yaml("pose", _rate(poses.stamps_ns), "pose T_RS of the body"))
    return mav0
