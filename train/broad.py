"""BROAD IMU + motion-capture trials as row-aligned tables (the format documented in data/broad/README.md).

:mod:`torchspline.io` reads the same files as a :class:`~torchspline.io.Recording` (separate IMU
and pose streams, what the fits use); a :class:`Trial` keeps the rows side by side with NaN where a
stream dropped out, as the simulations write them.

BROAD — the Berlin Robust Orientation Estimation Assessment Dataset (D. Laidig, M. Caruso,
A. Cereatti, T. Seel, Data 6(7):72, 2021), CC BY 4.0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

import torchspline as ts

COLUMNS = ts.io.broad.COLUMNS
# The bundled 30 s excerpt of BROAD trial 10: the default recording of the jobs that read one.
DEFAULT_DATA = Path(__file__).resolve().parents[1] / "data" / "broad" / "broad_10_slow_translation_A_30s.csv"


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

    def recording(self, source: str = "") -> ts.io.Recording:
        """The trial as a :class:`~torchspline.io.Recording` (each stream's finite rows; origin: the first row)."""
        return ts.io.broad.recording_from_rows(self.time, self.gyro, self.accel, self.quaternion, self.position, source)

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


def load_trial(path: str | Path, dtype: torch.dtype = torch.float64) -> Trial:
    """Read a BROAD CSV (optionally .gz). Raises FileNotFoundError, or ts.io.FormatError (a
    ValueError) for missing columns or unsorted times."""
    index, table = ts.io.broad.read_broad_table(path, required=("movement",))
    column = lambda cols: torch.as_tensor(table[:, [index[c] for c in cols]], dtype=dtype)  # noqa: E731
    movement = torch.as_tensor(np.nan_to_num(table[:, index["movement"]]) > 0.5)
    return Trial(
        column(COLUMNS["time"])[:, 0],
        column(COLUMNS["gyro"]),
        column(COLUMNS["accel"]),
        column(COLUMNS["quaternion"]),
        column(COLUMNS["position"]),
        movement,
    )
