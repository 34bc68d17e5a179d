"""TUM trajectory files: one pose per line, ``timestamp tx ty tz qx qy qz qw``.

The format of the TUM RGB-D benchmark (J. Sturm et al., *A benchmark for the evaluation of RGB-D
SLAM systems*, IROS 2012), read by evo and most SLAM evaluation tools: space-separated, lines
starting with ``#`` are comments, the timestamp is seconds (often since the Unix epoch), t is the
position of the body in the world and q = (qx, qy, qz, qw) — scalar last — rotates body → world.
So a line is T_world_body, as here. Timestamps are parsed from their decimal text to integer
nanoseconds (a float64 keeps an epoch time only to ~0.1 µs) and written back the same way.
Errors name the file line (``poses.txt:12: ...``, comment and blank lines counted).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .recording import (
    NS_RANGE_TEXT,
    FormatError,
    PoseSamples,
    Recording,
    check_quaternions,
    check_stamps,
    damaged_gzip,
    finite_rows,
    is_number,
    open_text,
    stamp_in_range,
    undecodable_line,
)

FIELDS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


def decimal_seconds_to_ns(text: str) -> int:
    """'1403636579.763555527' → 1403636579763555527, exactly (more than 9 decimals: rounded half up
    at the nanosecond); other notations (1.4e9) through a float."""
    s = text.strip()
    sign, body = (-1, s[1:]) if s.startswith("-") else (1, s.lstrip("+"))
    whole, _, frac = body.partition(".")
    if (whole + frac).isdigit():
        ns = int(whole or "0") * 10**9 + int(frac[:9].ljust(9, "0"))
        return sign * (ns + (len(frac) > 9 and frac[9] >= "5"))
    value = float(s)
    if not math.isfinite(value):
        raise ValueError(f"non-finite timestamp {text!r}")
    scaled = value * 1e9
    return round(scaled) if math.isfinite(scaled) else int(value) * 10**9  # (beyond any int64 either way)


def ns_to_decimal_seconds(ns: int) -> str:
    """1403636579763555527 → '1403636579.763555527' (exact)."""
    sign = "-" if ns < 0 else ""
    whole, frac = divmod(abs(int(ns)), 10**9)
    return f"{sign}{whole}.{frac:09d}"


def read_tum(path: str | Path, origin_ns: int | None = None) -> Recording:
    """A TUM trajectory file as a :class:`Recording` with poses only (origin: the first stamp,
    unless given). Raises :class:`FormatError` naming the file line (``PATH:LINE: ...``) for a
    line without 8 numbers, bytes that are not UTF-8 text (outside comments), stamps beyond
    ±9.2e9 s (int64 nanoseconds) or out of order, a zero quaternion, a file without poses, or a
    damaged ``.gz``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such TUM file: {path}")
    with damaged_gzip(path):
        return _read_tum(path, origin_ns)


def _read_tum(path: Path, origin_ns: int | None) -> Recording:
    stamps, rows, lines = [], [], []
    with open_text(path) as f:
        for number, line in enumerate(f, 1):
            fields = line.replace(",", " ").split()
            if not fields or fields[0].startswith("#"):
                continue
            if "\ufffd" in line and (bad := undecodable_line(path, start=number)):  # (a U+FFFD written as UTF-8 is no fault)
                raise bad
            if len(fields) != 8:
                raise FormatError(
                    f"{path}:{number}: a TUM line has 8 fields 'timestamp tx ty tz qx qy qz qw', this one {len(fields)}: {line.strip()[:80]!r}"
                )
            try:
                stamp = decimal_seconds_to_ns(fields[0])
            except ValueError:
                raise FormatError(
                    f"{path}:{number}: the timestamp {fields[0][:40]!r} is not a finite number of seconds"
                ) from None
            if not stamp_in_range(stamp):
                raise FormatError(f"{path}:{number}: the timestamp {fields[0][:40]} s is out of range: {NS_RANGE_TEXT}")
            stamps.append(stamp)
            try:
                rows.append([float(v) for v in fields[1:]])
            except ValueError:
                column = next(j for j in range(1, 8) if not is_number(fields[j]))
                raise FormatError(
                    f"{path}:{number}: column {column + 1} ({FIELDS[column]}) is not a number: {fields[column][:40]!r}"
                ) from None
            lines.append(number)
    stamps_t = torch.tensor(stamps, dtype=torch.int64)
    check_stamps(stamps_t, str(path), lines=lines)
    values = np.array(rows, dtype=np.float64).reshape(len(rows), 7)
    check_quaternions(values[:, [6, 3, 4, 5]], str(path), lines=lines)
    keep = torch.as_tensor(finite_rows(values))
    values_t = torch.as_tensor(values)[keep]
    poses = PoseSamples(stamps_t[keep], values_t[:, :3], values_t[:, [6, 3, 4, 5]], dropped=int((~keep).sum()))
    if len(poses) == 0:
        raise FormatError(f"{path}: no poses in the file")
    return Recording.of(None, poses, origin_ns=origin_ns, source=str(path), format="tum")


def write_tum(path: str | Path, poses: PoseSamples | Tensor, stamps_ns: Tensor | None = None) -> Path:
    """Write a TUM file: a pose stream (with orientation) as it is, or poses T_world_body
    (M, 4, 4) at ``stamps_ns`` (M,) int64. Stamps go out in seconds with 9 decimals and values
    with 17 significant digits, so both read back exactly."""
    if not isinstance(poses, PoseSamples):
        if stamps_ns is None or poses.dim() != 3 or poses.shape[-2:] != (4, 4) or len(poses) != len(stamps_ns):
            shape = None if stamps_ns is None else tuple(stamps_ns.shape)
            raise ValueError(f"write_tum needs stamps_ns (M,) with poses (M, 4, 4), got {shape} and {tuple(poses.shape)}")
        poses = PoseSamples.from_matrices(stamps_ns, poses.detach().to(torch.float64))
    if poses.quaternion is None:
        raise ValueError("a TUM file holds full poses; this pose stream has positions only")
    q = poses.quaternion[:, [1, 2, 3, 0]]  # (w, x, y, z) → TUM's (x, y, z, w)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for s, p, qq in zip(poses.stamps_ns.tolist(), poses.position.tolist(), q.tolist()):
        lines.append(" ".join([ns_to_decimal_seconds(s)] + [repr(v) for v in p + qq]))
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path
