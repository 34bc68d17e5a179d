"""Recorded sensor streams: IMU samples and poses, stamped in integer nanoseconds.

Every reader in :mod:`torchspline.io` returns a :class:`Recording`: an optional IMU stream, an
optional pose stream and the origin of its time axis. Stamps stay int64 nanoseconds as the files
give them (ROS ``header.stamp``, EuRoC's ``#timestamp [ns]``), and seconds for a spline are formed
once, exactly, by :func:`torchspline.seconds_since` (``Recording.imu_times``, ``pose_times``):
an epoch stamp of 1.7e18 ns does not fit in a float64 to the nanosecond, the difference to the
origin does.

Rows with a non-finite value are dropped when a file is read, and counted (``dropped``): a
dropout of the motion capture or a sensor glitch, not an error. Stamps must be strictly
increasing within a stream; a duplicate or a step back is an error (:class:`FormatError`), since a
trajectory fit would silently weigh the doubled sample twice or sort the stream differently
from the file.

Errors name where the problem is, by one rule: a text file's reader says ``PATH:LINE: message``
with LINE the 1-based line of the file as an editor shows it (the header is line 1; comment and
blank lines count), a bag's reader says ``message N`` (1-based) of the topic, and a stream built
in memory says ``row i`` (0-based, an index into its tensors). Every malformed file is a
:class:`FormatError` — bytes that are not UTF-8 text, a damaged ``.gz``, an empty file, stamps
outside the int64 nanoseconds (|t| < 2⁶³ ns ≈ 9.2·10⁹ s, 292 years) — never a parser's own
exception.
"""

from __future__ import annotations

import contextlib
import gzip
import re
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO

import numpy as np
import torch
from torch import Tensor

from ..lie import se3, so3
from ..times import seconds_since


class FormatError(ValueError):
    """A file that does not follow its format: missing columns, stamps out of order, unknown types."""


# int64 nanoseconds: the stamps a recording can hold.
NS_MIN, NS_MAX = -(2**63), 2**63 - 1
NS_RANGE_TEXT = "stamps are int64 nanoseconds, which hold |t| < 2^63 ns = 9.2e9 s (292 years)"


def stamp_in_range(ns: int) -> bool:
    """Whether an integer stamp (ns) fits in an int64."""
    return NS_MIN <= ns <= NS_MAX


# The 1-based file line of each row of a stream, or a function that gives them (called only when
# there is an error to report: a reader need not scan a million good rows to number them).
LineNumbers = Sequence[int] | np.ndarray | Tensor | Callable[[], Sequence[int] | np.ndarray]


def _located(where: str, rows: list[int], lines: LineNumbers | None, item: str, first: int) -> tuple[str, str]:
    """The message's start and the rows' names: ``('data.csv:5', 'lines 4 and 5')`` with file
    lines (the start names the last of the rows), else ``('IMU stream', 'rows 0 and 1')``."""
    if lines is not None:
        numbers = lines() if callable(lines) else lines
        at = [int(numbers[r]) for r in rows]
        return f"{where}:{at[-1]}", ("line " if len(at) == 1 else "lines ") + " and ".join(map(str, at))
    return where, (f"{item} " if len(rows) == 1 else f"{item}s ") + " and ".join(str(r + first) for r in rows)


def check_stamps(stamps_ns: Tensor, where: str, lines: LineNumbers | None = None, item: str = "row", first: int = 0) -> None:
    """Raise :class:`FormatError` unless ``stamps_ns`` (M,) int64 is strictly increasing, naming
    the first offending pair of rows and their stamps.

    The rows are named ``rows i and i + 1`` counted from ``first`` (0: indices into the stream;
    a bag's reader passes ``item="message", first=1``). A file's reader passes ``lines``, the
    1-based file line of each row (see :data:`LineNumbers`): the message then reads
    ``WHERE:LINE: ... at lines A and LINE``."""
    if stamps_ns.dtype != torch.int64 or stamps_ns.dim() != 1:
        raise TypeError(
            f"{where}: stamps must be a 1-D int64 tensor of nanoseconds, got {stamps_ns.dtype} {tuple(stamps_ns.shape)}"
        )
    if len(stamps_ns) < 2:
        return
    # A comparison, not diff(): the difference of two stamps far apart overflows int64.
    bad = torch.nonzero(stamps_ns[1:] <= stamps_ns[:-1]).flatten()
    if len(bad):
        i = int(bad[0])
        a, b = int(stamps_ns[i]), int(stamps_ns[i + 1])
        kind = "duplicate stamp" if a == b else "stamps go back in time"
        more = f" ({len(bad)} such steps in all)" if len(bad) > 1 else ""
        start, rows = _located(where, [i, i + 1], lines, item, first)
        raise FormatError(f"{start}: {kind} at {rows}: {a} ns then {b} ns{more}; stamps must be strictly increasing")


def check_quaternions(
    quaternion: np.ndarray | Tensor, where: str, lines: LineNumbers | None = None, item: str = "row", first: int = 0
) -> None:
    """Raise :class:`FormatError` at the first zero quaternion of (M, 4) (NaN rows pass: they
    are dropouts), its row named as by :func:`check_stamps`."""
    q = torch.as_tensor(quaternion, dtype=torch.float64)
    if len(q) == 0:
        return
    zero = q.norm(dim=-1) < 1e-6
    if bool(zero.any()):
        start, row = _located(where, [int(torch.nonzero(zero)[0])], lines, item, first)
        what = "the quaternion" if lines is not None else f"the quaternion of {row}"
        raise FormatError(f"{start}: {what} is zero (not a rotation)")


def open_text(path: str | Path) -> IO[str]:
    """A text file, or a gzip-compressed one (``.gz``), for reading; undecodable bytes become
    U+FFFD, so that a scan for a broken line reads on to it."""
    path = Path(path)
    if path.suffix == ".gz":
        return gzip.open(path, "rt", errors="replace")
    return open(path, errors="replace")


@contextlib.contextmanager
def damaged_gzip(path: str | Path) -> Iterator[None]:
    """Turn the errors of reading a damaged gzip file (truncated, not gzip at all) into a
    :class:`FormatError` naming the file."""
    try:
        yield
    except (EOFError, gzip.BadGzipFile, zlib.error) as error:
        raise FormatError(f"{path}: a damaged gzip file ({error})") from None


def undecodable_line(path: str | Path, start: int = 1) -> FormatError | None:
    """The error for the first line (from line ``start`` on) of a file that is not UTF-8 text
    (read again as bytes), or None if every such line decodes."""
    path = Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    with damaged_gzip(path), opener(path, "rb") as f:
        for number, raw in enumerate(f, 1):
            if number < start:
                continue
            try:
                raw.decode("utf-8")
            except UnicodeDecodeError as bad:
                return FormatError(
                    f"{path}:{number}: not UTF-8 text: byte {raw[bad.start]:#04x} at column {bad.start + 1} ({bad.reason})"
                )
    return None


def data_lines(path: str | Path, skip: int = 0, comments: str | None = "#") -> Iterator[tuple[int, str]]:
    """(1-based line number, text) of each data row of a text table as ``np.loadtxt(path,
    skiprows=skip, comments=comments)`` takes them: after the first ``skip`` lines, every line
    that is not empty once a comment is cut off (a line of spaces is a row)."""
    with open_text(path) as f:
        for number, line in enumerate(f, 1):
            if number <= skip:
                continue
            text = line.rstrip("\r\n")
            if comments is not None:
                text = text.split(comments, 1)[0]
            if text:
                yield number, text


def data_line_numbers(path: str | Path, skip: int = 0, comments: str | None = "#") -> np.ndarray:
    """(M,) int64: the 1-based file line of each data row (see :func:`data_lines`)."""
    return np.fromiter((number for number, _ in data_lines(path, skip, comments)), dtype=np.int64)


_INTEGER = re.compile(r"\s*[+-]?[0-9]+\s*")


def is_number(text: str, integer: bool = False) -> bool:
    """Whether np.loadtxt reads ``text`` as a float64 (or, ``integer``, an int64): a decimal or
    exponent notation, ``nan``, ``inf``, spaces around it."""
    if integer:
        return bool(_INTEGER.fullmatch(text)) and stamp_in_range(int(text))
    if "_" in text:  # float() takes 1_000, np.loadtxt does not
        return False
    try:
        float(text)
    except ValueError:
        return False
    return True


def integer_out_of_range(text: str) -> bool:
    """Whether ``text`` is an integer (as :func:`is_number` takes one) beyond the int64 range."""
    return bool(_INTEGER.fullmatch(text)) and not stamp_in_range(int(text))


def broken_line(
    path: Path,
    names: Sequence[str],
    error: Exception | None,
    *,
    skip: int = 0,
    columns: Sequence[int] | None = None,
    stamp_first: bool = False,
) -> FormatError:
    """The error for the first data line of a comma-separated table that np.loadtxt cannot take,
    found by reading the text again (a reader calls it only when loadtxt failed): bytes that are
    not UTF-8, a field count other than the header's (``names``; with ``columns``, too few fields
    for them), an integer-nanosecond stamp in the first field that is out of range or not an
    integer (``stamp_first``), a field of ``columns`` (default: all) that is not a number.
    numpy's own message (``error``) where no line is at fault."""
    exact = columns is None
    columns = range(len(names)) if columns is None else columns
    for number, text in data_lines(path, skip=skip):
        if "\ufffd" in text and (bad := undecodable_line(path)):  # (a U+FFFD written as UTF-8 is no fault)
            return bad
        fields = text.split(",")
        if (len(fields) != len(names)) if exact else (len(fields) <= max(columns)):
            return FormatError(
                f"{path}:{number}: expected {len(names)} comma-separated fields (the header's), "
                f"found {len(fields)}: {text.strip()[:80]!r}"
            )
        if stamp_first:
            if integer_out_of_range(fields[0]):
                return FormatError(f"{path}:{number}: the timestamp {fields[0].strip()[:40]} ns is out of range: {NS_RANGE_TEXT}")
            if not is_number(fields[0], integer=True):
                return FormatError(
                    f"{path}:{number}: the timestamp {fields[0].strip()[:40]!r} is not an integer; "
                    "EuRoC stamps are integer nanoseconds"
                )
        if "_" not in text:  # (float() takes 1_000, np.loadtxt does not)
            try:
                [float(fields[c]) for c in columns]  # the whole line at once, the fields one by one only at fault
                continue
            except ValueError:
                pass
        column = next(c for c in columns if not is_number(fields[c]))
        return FormatError(
            f"{path}:{number}: column {column + 1} ({names[column]}) is not a number: {fields[column].strip()[:40]!r}"
        )
    if isinstance(error, UnicodeDecodeError):  # in a line that is not a data row (a comment)
        return undecodable_line(path) or FormatError(f"{path}: not UTF-8 text ({error})")
    return FormatError(f"{path}: {error or 'no data rows'}")


def finite_rows(*columns: np.ndarray | Tensor) -> np.ndarray:
    """(M,) bool: the rows where every given column (M,) or (M, n) is finite."""
    keep = None
    for c in columns:
        c = np.asarray(c, dtype=np.float64)
        ok = np.isfinite(c).all(axis=tuple(range(1, c.ndim)))  # (no reshape: it cannot infer -1 for 0 rows)
        keep = ok if keep is None else keep & ok
    if keep is None:
        raise ValueError("finite_rows needs at least one column")
    return keep


def _float_rows(x, name: str, width: int, rows: int, where: str) -> Tensor:
    t = torch.as_tensor(x, dtype=torch.float64)
    if t.shape != (rows, width):
        raise ValueError(f"{where}: {name} must have shape ({rows}, {width}), got {tuple(t.shape)}")
    return t


@dataclass(frozen=True)
class ImuSamples:
    """An IMU stream: stamps_ns (M,) int64; gyro (M, 3) rad/s and accel (M, 3) m/s² (specific
    force, gravity included) in the IMU frame; ``dropped``: rows with non-finite values left out
    when the file was read."""

    stamps_ns: Tensor
    gyro: Tensor
    accel: Tensor
    dropped: int = 0

    def __post_init__(self):
        stamps = torch.as_tensor(self.stamps_ns)
        check_stamps(stamps, "IMU stream")
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "gyro", _float_rows(self.gyro, "gyro", 3, len(stamps), "IMU stream"))
        object.__setattr__(self, "accel", _float_rows(self.accel, "accel", 3, len(stamps), "IMU stream"))

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def select(self, keep: Tensor) -> ImuSamples:
        return replace(self, stamps_ns=self.stamps_ns[keep], gyro=self.gyro[keep], accel=self.accel[keep])


@dataclass(frozen=True)
class PoseSamples:
    """A pose stream: stamps_ns (M,) int64; position (M, 3) m of the body (child) frame's origin in
    the world (parent) frame; quaternion (M, 4) (w, x, y, z) of the rotation body → world, or None
    for a position-only sensor (a laser tracker such as EuRoC's ``leica0``). ``frame`` and
    ``child_frame`` name the two frames where the file does (ROS ``header.frame_id`` /
    ``child_frame_id``). Quaternions are kept as the file gives them (rotations() normalizes), so
    that a stream written back is the same bit for bit."""

    stamps_ns: Tensor
    position: Tensor
    quaternion: Tensor | None = None
    dropped: int = 0
    frame: str = ""
    child_frame: str = ""

    def __post_init__(self):
        stamps = torch.as_tensor(self.stamps_ns)
        check_stamps(stamps, "pose stream")
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "position", _float_rows(self.position, "position", 3, len(stamps), "pose stream"))
        if self.quaternion is not None:
            q = _float_rows(self.quaternion, "quaternion", 4, len(stamps), "pose stream")
            check_quaternions(q, "pose stream")
            object.__setattr__(self, "quaternion", q)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def has_orientation(self) -> bool:
        return self.quaternion is not None

    def rotations(self) -> Tensor:
        """(M, 3, 3) rotations body → world."""
        if self.quaternion is None:
            raise ValueError("this pose stream has positions only (no orientation)")
        return so3.from_quaternion(self.quaternion)

    def matrices(self) -> Tensor:
        """(M, 4, 4) homogeneous poses T_world_body."""
        return se3.from_rotation_translation(self.rotations(), self.position)

    def select(self, keep: Tensor) -> PoseSamples:
        q = None if self.quaternion is None else self.quaternion[keep]
        return replace(self, stamps_ns=self.stamps_ns[keep], position=self.position[keep], quaternion=q)

    @staticmethod
    def from_matrices(stamps_ns: Tensor, poses: Tensor, **metadata) -> PoseSamples:
        """A pose stream from homogeneous poses (M, 4, 4) T_world_body."""
        return PoseSamples(torch.as_tensor(stamps_ns), poses[:, :3, 3], so3.to_quaternion(poses[:, :3, :3]), **metadata)


@dataclass(frozen=True)
class Recording:
    """An IMU stream and a pose stream (either may be None) on one time axis.

    ``origin_ns``: the stamp that is t = 0 s of :attr:`imu_times` / :attr:`pose_times` (by
    default the first stamp of either stream: :meth:`of`). ``source``: where it was read from.
    """

    imu: ImuSamples | None
    poses: PoseSamples | None
    origin_ns: int
    source: str = ""
    format: str = ""

    @staticmethod
    def of(
        imu: ImuSamples | None = None,
        poses: PoseSamples | None = None,
        origin_ns: int | None = None,
        source: str = "",
        format: str = "",
    ) -> Recording:
        """A recording whose origin is ``origin_ns`` or, by default, the earliest stamp."""
        if origin_ns is None:
            firsts = [int(s.stamps_ns[0]) for s in (imu, poses) if s is not None and len(s)]
            if not firsts:
                raise FormatError(f"{source or 'recording'}: no IMU samples and no poses")
            origin_ns = min(firsts)
        return Recording(imu, poses, int(origin_ns), source, format)

    @property
    def imu_times(self) -> Tensor:
        """(M,) float64 seconds since the origin of the IMU samples."""
        return seconds_since(self._require("imu").stamps_ns, self.origin_ns)

    @property
    def pose_times(self) -> Tensor:
        """(M,) float64 seconds since the origin of the poses."""
        return seconds_since(self._require("poses").stamps_ns, self.origin_ns)

    def _require(self, stream: str):
        s = getattr(self, stream)
        if s is None:
            what = "IMU samples" if stream == "imu" else "poses"
            raise ValueError(f"{self.source or 'the recording'} has no {what}")
        return s

    def with_origin(self, origin_ns: int | None = None) -> Recording:
        """The same samples with t = 0 at ``origin_ns`` (None: at the earliest stamp)."""
        return Recording.of(self.imu, self.poses, origin_ns, self.source, self.format)

    def with_poses(self, poses: PoseSamples, source: str | None = None) -> Recording:
        """The same IMU stream with another pose stream (e.g. reference poses from a TUM file)."""
        return replace(self, poses=poses, source=self.source if source is None else source)

    def _select(self, imu_keep, pose_keep) -> Recording:
        imu = None if self.imu is None else self.imu.select(imu_keep(self.imu_times))
        poses = None if self.poses is None else self.poses.select(pose_keep(self.pose_times))
        return replace(self, imu=imu, poses=poses)

    def window(self, start: float | None = None, duration: float | None = None) -> Recording:
        """Samples with start ≤ t < start + duration, t in seconds since the origin (None: from the
        first sample / to the end). The origin is kept."""
        if start is None and duration is None:
            return self
        first = min(float(s[0]) for s in self._times() if len(s))
        lo = first if start is None else start
        hi = float("inf") if duration is None else lo + duration
        out = self._select(lambda t: (t >= lo) & (t < hi), lambda t: (t >= lo) & (t < hi))
        if sum(len(s) for s in (out.imu, out.poses) if s is not None) == 0:
            last = max(float(s[-1]) for s in self._times() if len(s))
            raise ValueError(f"no samples in the window start={start}, duration={duration} (data spans {first:.3f}–{last:.3f} s)")
        return out

    def trim_to_poses(self) -> Recording:
        """IMU samples from the first to the last pose only: outside the poses nothing but the IMU
        observes the trajectory (a recording that starts before the motion capture, or trial 09 of
        BROAD, which ends with 2.1 s of optical dropout)."""
        poses = self._require("poses")
        if len(poses) == 0:
            raise ValueError(f"{self.source or 'the recording'} has no valid poses")
        lo, hi = int(poses.stamps_ns[0]), int(poses.stamps_ns[-1])
        if self.imu is None:
            return self
        keep = (self.imu.stamps_ns >= lo) & (self.imu.stamps_ns <= hi)
        return replace(self, imu=self.imu.select(keep))

    def _times(self) -> list[Tensor]:
        return [seconds_since(s.stamps_ns, self.origin_ns) for s in (self.imu, self.poses) if s is not None]

    def describe(self) -> str:
        """One line: the streams, their sizes, rates and dropped rows."""
        parts = []
        for name, s in (("IMU", self.imu), ("pose", self.poses)):
            if s is None:
                continue
            rate = ""
            if len(s) > 1:
                span = (int(s.stamps_ns[-1]) - int(s.stamps_ns[0])) / 1e9
                rate = f" at {(len(s) - 1) / span:.1f} Hz"
            dropped = f" ({s.dropped} non-finite rows dropped)" if s.dropped else ""
            parts.append(f"{len(s)} {name} samples{rate}{dropped}")
        return f"{self.format or 'recording'} {self.source}: " + ", ".join(parts)
