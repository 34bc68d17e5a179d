"""Detected target corners as a CSV table, one row per corner.

    timestamp_ns,tag_id,corner,u_px,v_px,x_m,y_m,z_m[,image]
    1404733405732800000,0,0,147.4561157227,347.4590454102,0.000000,0.000000,0.000000

``timestamp_ns``: the frame's stamp (int64 ns, camera clock); ``tag_id`` and ``corner``: which
corner of the target — for an AprilGrid the tag (row-major over the grid) and its corner 0–3
counter-clockwise from the tag's origin, for a checkerboard the inner corner's row-major index and
0; ``u_px, v_px``: the detection (u along the image rows, v the row); ``x_m, y_m, z_m``: where
that corner is on the target (z = 0), checked against the target description so that a file from
another target is an error, not a calibration against the wrong geometry; ``image`` (optional):
the image the frame came from. Rows of one frame need not be adjacent; frames come out sorted by
stamp. ``#`` starts a comment and blank lines are skipped; an error names the file line, counting
them. Pixels are written to the last bit (``repr``), so that a round trip is exact. :func:`read_corners` returns a :class:`~torchspline.targets.TargetObservations`;
:func:`write_corners` writes one back.
"""

from __future__ import annotations

import gzip
import warnings
from pathlib import Path

import numpy as np
import torch

from ..targets import CalibrationTarget, TargetObservations
from .recording import (
    NS_RANGE_TEXT,
    FormatError,
    broken_line,
    damaged_gzip,
    data_line_numbers,
    data_lines,
    integer_out_of_range,
    is_number,
    open_text,
    undecodable_line,
)

COLUMNS = ("timestamp_ns", "tag_id", "corner", "u_px", "v_px", "x_m", "y_m", "z_m")
# How far (m) a corner's coordinates in the file may be from the target description's: the
# files print micrometres.
POINT_TOLERANCE = 1e-5


def corner_index(target: CalibrationTarget, tag_id: np.ndarray, corner: np.ndarray) -> np.ndarray:
    """The index into ``target.points`` of each (tag_id, corner) pair, -1 where the target has
    no such corner."""
    if target.layout == "aprilgrid":
        ok = (tag_id >= 0) & (tag_id < target.rows * target.cols) & (corner >= 0) & (corner < 4)
        return np.where(ok, 4 * tag_id + corner, -1)
    ok = (tag_id >= 0) & (tag_id < len(target)) & (corner == 0)
    return np.where(ok, tag_id, -1)


def _describe(target: CalibrationTarget) -> str:
    if target.layout == "aprilgrid":
        return f"an AprilGrid of {target.rows} × {target.cols} tags (ids 0–{target.rows * target.cols - 1}, corners 0–3)"
    return f"a checkerboard of {target.rows} × {target.cols} inner corners (tag_id 0–{len(target) - 1}, corner 0)"


def read_corners(path: str | Path, target: CalibrationTarget) -> TargetObservations:
    """The detections in a corner file (the layout of the module docstring) of ``target``.

    Raises :class:`FormatError` naming ``PATH:LINE`` for a header without the columns, a field that
    is not a number, a corner the target does not have (a tag id beyond the grid), a corner whose
    coordinates differ from the target's, the same corner twice in one frame, or no rows at all.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such corner file: {path}")
    with damaged_gzip(path), open_text(path) as f:
        header = f.readline()
    if "\ufffd" in header and (bad := undecodable_line(path)):
        raise bad
    names = [c.strip().lstrip("#").strip() for c in header.strip().split(",")]
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise FormatError(
            f"{path}:1: the header lacks the columns {missing} (expected {','.join(COLUMNS)}[,image], got {header.strip()[:100]!r})"
        )
    use = [names.index(c) for c in COLUMNS]
    try:
        with warnings.catch_warnings(), damaged_gzip(path):
            warnings.simplefilter("ignore", UserWarning)  # an empty table: "loadtxt: input contained no data"
            ints = np.loadtxt(path, delimiter=",", skiprows=1, usecols=use[:3], dtype=np.int64, ndmin=2)
            floats = np.loadtxt(path, delimiter=",", skiprows=1, usecols=use[3:], dtype=np.float64, ndmin=2)
    except (ValueError, OverflowError) as error:
        raise _broken_integer(path, names, use[:3]) or broken_line(path, names, error, skip=1, columns=use) from None
    if len(ints) == 0:
        raise FormatError(f"{path}:1: only a header, no corners")
    # The file line of each row, counted as np.loadtxt takes rows (its default comments="#", blank
    # lines skipped); on an error only.
    lines = lambda: data_line_numbers(path, skip=1)  # noqa: E731
    stamps, tag_id, corner = ints[:, 0], ints[:, 1], ints[:, 2]
    index = corner_index(target, tag_id, corner)
    if (index < 0).any():
        row = int(np.flatnonzero(index < 0)[0])
        raise FormatError(
            f"{path}:{lines()[row]}: tag {tag_id[row]}, corner {corner[row]} is not a corner of the target, {_describe(target)}"
        )
    expected = target.points.to(torch.float64).numpy()[index]
    off = np.abs(floats[:, 2:] - expected).max(1) > POINT_TOLERANCE
    if off.any():
        row = int(np.flatnonzero(off)[0])
        raise FormatError(
            f"{path}:{lines()[row]}: tag {tag_id[row]}, corner {corner[row]} is at {floats[row, 2:].tolist()} m in the file but at "
            f"{[round(float(v), 6) for v in expected[row]]} m on the target ({_describe(target)}): corners of another target?"
        )
    frame_stamps, frame = np.unique(stamps, return_inverse=True)
    F, N = len(frame_stamps), len(target)
    flat = frame * N + index
    order = np.argsort(flat, kind="stable")
    twice = np.flatnonzero(np.diff(flat[order]) == 0)
    if len(twice):
        a, b = sorted(order[twice[0] : twice[0] + 2])
        numbers = lines()
        raise FormatError(
            f"{path}:{numbers[b]}: tag {tag_id[b]}, corner {corner[b]} of frame {stamps[b]} ns again (first on line {numbers[a]})"
        )
    pixels = np.full((F * N, 2), np.nan)
    pixels[flat] = floats[:, :2]
    images = _frame_images(path, names, frame, F) if "image" in names else None
    return TargetObservations(target, torch.as_tensor(frame_stamps), torch.as_tensor(pixels.reshape(F, N, 2)), images, str(path))


def _broken_integer(path: Path, names: list[str], columns: list[int]) -> FormatError | None:
    """The error for the first row whose timestamp_ns, tag_id or corner (``columns``) is not an
    integer np.loadtxt takes as an int64; None if the first broken row is broken otherwise (too few
    fields, a float column that is not a number: :func:`broken_line` names it)."""
    for number, text in data_lines(path, skip=1):
        fields = text.split(",")
        if len(fields) != len(names) or not all(is_number(f) for i, f in enumerate(fields) if names[i] != "image"):
            return None
        for c in columns:
            if not is_number(fields[c], integer=True):
                if c == columns[0] and integer_out_of_range(fields[c]):
                    return FormatError(
                        f"{path}:{number}: the timestamp {fields[c].strip()[:40]} ns is out of range: {NS_RANGE_TEXT}"
                    )
                return FormatError(
                    f"{path}:{number}: column {c + 1} ({names[c]}) must be an integer, got {fields[c].strip()[:40]!r}"
                )
    return None


def _frame_images(path: Path, names: list[str], frame: np.ndarray, frames: int) -> tuple[str, ...]:
    """The ``image`` column per frame (the same on every row of a frame, else an error)."""
    column = names.index("image")
    images: list[str | None] = [None] * frames
    # The rows as np.loadtxt took them (comments and blank lines skipped), so that they pair with ``frame``.
    for (number, text), i in zip(data_lines(path, skip=1), frame):
        row = text.split(",")
        name = row[column].strip() if len(row) > column else ""
        if images[i] is None:
            images[i] = name
        elif images[i] != name:
            raise FormatError(f"{path}:{number}: image {name!r} for a frame whose other corners name {images[i]!r}")
    return tuple(name or "" for name in images)


def write_corners(path: str | Path, observations: TargetObservations) -> Path:
    """Write ``observations`` in the layout of the module docstring (with the ``image`` column
    when they have image names); ``.gz`` compresses. Returns the path."""
    path = Path(path)
    target = observations.target
    seen = observations.seen.numpy()
    frame, index = np.nonzero(seen)
    if target.layout == "aprilgrid":
        tag_id, corner = index // 4, index % 4
    else:
        tag_id, corner = index, np.zeros_like(index)
    uv = observations.pixels.numpy()[frame, index]
    xyz = target.points.to(torch.float64).numpy()[index]
    stamps = observations.stamps_ns.numpy()[frame]
    for name in observations.images or ():
        if any(c in name for c in ",#\n\r"):
            raise ValueError(f"cannot write the image name {name!r} in a corner file: a comma, '#' or line break in it")
    header = ",".join(COLUMNS) + (",image" if observations.images is not None else "")
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "wt", newline="") as f:
        f.write(header + "\n")
        for r in range(len(frame)):
            # repr: the shortest text that reads back the same float64, so that a round trip is exact.
            line = (
                f"{stamps[r]},{tag_id[r]},{corner[r]},{float(uv[r, 0])!r},{float(uv[r, 1])!r},"
                f"{xyz[r, 0]:.6f},{xyz[r, 1]:.6f},{xyz[r, 2]:.6f}"
            )
            if observations.images is not None:
                line += "," + observations.images[frame[r]]
            f.write(line + "\n")
    return path
