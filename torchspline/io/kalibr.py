"""Kalibr's calibration files: the target, the camera chain and the IMU description.

    target = ts.io.read_target_yaml("target.yaml")                # a CalibrationTarget (AprilGrid or checkerboard)
    cameras = ts.io.read_camchain("camchain-imucam.yaml")          # [Camera, ...]: cam0, cam1, ... in order
    noise, rest = ts.io.read_imu_yaml("imu.yaml")                  # ImuNoise, {"rostopic": "/imu0", ...}
    ts.io.write_camchain("out/camchain-imucam.yaml", cameras)      # Kalibr's layout, full precision
    ts.io.write_imu_yaml("out/imu.yaml", noise, rostopic="/imu0")

The conventions are Kalibr's, kept as they are (see its wiki page "YAML formats"):

- ``T_cam_imu`` (4 × 4) maps IMU coordinates to the camera's: p_cam = T_cam_imu · p_imu.
- ``T_cn_cnm1`` (4 × 4) maps camera n−1's coordinates to camera n's (cam1: T_c1_c0).
- ``timeshift_cam_imu`` [s]: a camera stamp t_cam is the IMU time t_imu = t_cam + timeshift_cam_imu.
- ``line_delay`` [s per image row]: the readout delay of a rolling-shutter camera, the key
  Kalibr's rolling-shutter camchains use; a global-shutter camera has none.
- ``intrinsics`` of a pinhole camera: [fu, fv, pu, pv] (focal lengths and principal point, px);
  ``distortion_coeffs``: [k1, k2, r1, r2] (``radtan``) or [k1, k2, k3, k4] (``equidistant``).

Errors follow the rule of :mod:`torchspline.io.recording`: a :class:`FormatError` that says
``PATH:LINE: message``, LINE the 1-based line of the file of the offending key or value (for a
missing key, the line of the entry that lacks it). The files are parsed with PyYAML, as Kalibr
parses them, so a number Kalibr reads as a string (YAML 1.1 takes ``1e-05`` for text, ``1.0e-05``
for a number) is still accepted here, and the writers put a decimal point in every float.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import Tensor

from ..calibration.sensors import Camera, ImuNoise
from ..cameras import Equidistant, PinholeRadtan, camera_model
from ..targets import CalibrationTarget
from .recording import FormatError, undecodable_line

F64 = torch.float64
# How far a 4 × 4 transform's rotation block may be from a rotation (|RᵀR − I|, entries):
# Kalibr prints its transforms to full precision; 8 printed digits are still well inside.
ROTATION_TOLERANCE = 1e-6

# Kalibr's (camera_model, distortion_model) → the torchspline model; "none" is the radial-
# tangential model with zero coefficients (it is written back as radtan).
_MODELS = {"radtan": "pinhole-radtan", "equidistant": "pinhole-equi", "none": "pinhole-radtan"}
_NOISE_KEYS = (
    "accelerometer_noise_density",
    "accelerometer_random_walk",
    "gyroscope_noise_density",
    "gyroscope_random_walk",
    "update_rate",
)


# ---------------------------------------------------------------------------------------------
# Reading: YAML nodes with their file lines


def _line(node: yaml.Node) -> int:
    """The 1-based file line where ``node`` starts."""
    return node.start_mark.line + 1


def _compose(path: Path, what: str) -> yaml.Node:
    """The YAML node tree of a file (FormatError for bytes that are not UTF-8, bad YAML, nothing)."""
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise (undecodable_line(path) or FormatError(f"{path}: not UTF-8 text")) from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark or error.context_mark
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise FormatError(f"{where}: not valid YAML: {error.problem or error.context}") from None
    except yaml.YAMLError as error:
        raise FormatError(f"{path}: not valid YAML: {error}") from None
    if node is None:
        raise FormatError(f"{path}:1: the file is empty; {what} is a YAML mapping of keys")
    return node


class _Entry:
    """A YAML mapping of a file with the lines of its keys: the typed look-ups raise FormatError
    naming the file line of the key (or, for a missing key, ``line``: the entry that lacks it)."""

    def __init__(self, path: Path, node: yaml.Node, what: str, line: int | None = None):
        if not isinstance(node, yaml.MappingNode):
            raise FormatError(f"{path}:{_line(node)}: {what} must be a mapping of keys, found {_kind(node)}")
        self.path, self.what = path, what
        self.line = _line(node) if line is None else line
        self.items: dict[str, tuple[yaml.Node, yaml.Node]] = {}
        for key, value in node.value:
            if not isinstance(key, yaml.ScalarNode):
                raise FormatError(f"{path}:{_line(key)}: a key of {what} that is not a name")
            if key.value in self.items:
                first = _line(self.items[key.value][0])
                raise FormatError(f"{path}:{_line(key)}: {key.value!r} again in {what} (first on line {first})")
            self.items[key.value] = (key, value)

    def __contains__(self, key: str) -> bool:
        return key in self.items

    def keys(self) -> list[str]:
        return list(self.items)

    def key_line(self, key: str) -> int:
        return _line(self.items[key][0])

    def where(self, key: str) -> str:
        return f"{self.path}:{self.key_line(key)}"

    def node(self, key: str) -> yaml.Node:
        if key not in self.items:
            raise FormatError(f"{self.path}:{self.line}: {self.what} lacks the key {key!r}")
        return self.items[key][1]

    def string(self, key: str) -> str:
        node = self.node(key)
        if not isinstance(node, yaml.ScalarNode) or not node.tag.endswith(":str") or not node.value:
            raise FormatError(f"{self.where(key)}: {key} must be a name, found {_kind(node)}")
        return node.value

    def number(self, key: str, at_least: float | None = None, positive: bool = False) -> float:
        value = _number(self.path, self.node(key), key)
        if positive and not value > 0:
            raise FormatError(f"{self.where(key)}: {key} must be positive, got {value!r}")
        if at_least is not None and not value >= at_least:
            raise FormatError(f"{self.where(key)}: {key} must be ≥ {at_least}, got {value!r}")
        return value

    def integer(self, key: str) -> int:
        return _integer(self.path, self.node(key), key)

    def numbers(self, key: str, length: int, layout: str) -> list[float]:
        values = [_number(self.path, item, key) for item in self._sequence(key)]
        if len(values) != length:
            raise FormatError(f"{self.where(key)}: {key} must be {length} numbers {layout}, got {len(values)}")
        return values

    def integers(self, key: str, length: int, layout: str) -> list[int]:
        values = [_integer(self.path, item, key) for item in self._sequence(key)]
        if len(values) != length:
            raise FormatError(f"{self.where(key)}: {key} must be {length} whole numbers {layout}, got {len(values)}")
        return values

    def transform(self, key: str) -> Tensor:
        """A 4 × 4 rigid transform (4 rows of 4 numbers, last row 0 0 0 1, a rotation block)."""
        rows = self._sequence(key)
        if len(rows) != 4:
            raise FormatError(f"{self.where(key)}: {key} must be a 4 × 4 matrix (4 rows of 4 numbers), found {len(rows)} rows")
        matrix = []
        for row in rows:
            if not isinstance(row, yaml.SequenceNode) or len(row.value) != 4:
                found = f"{len(row.value)} numbers" if isinstance(row, yaml.SequenceNode) else _kind(row)
                raise FormatError(f"{self.path}:{_line(row)}: a row of {key} must be 4 numbers, found {found}")
            matrix.append([_number(self.path, item, key) for item in row.value])
        T = torch.tensor(matrix, dtype=F64)
        if T[3].tolist() != [0.0, 0.0, 0.0, 1.0]:
            raise FormatError(f"{self.path}:{_line(rows[3])}: the last row of {key} must be [0, 0, 0, 1], got {T[3].tolist()}")
        R = T[:3, :3]
        off = float((R.T @ R - torch.eye(3, dtype=F64)).abs().max())
        if off > ROTATION_TOLERANCE or float(torch.linalg.det(R)) <= 0:
            raise FormatError(
                f"{self.where(key)}: the rotation block of {key} is not a rotation "
                f"(|RᵀR − I| = {off:.2g}, det R = {float(torch.linalg.det(R)):.6g}; a rotation has 0 and 1)"
            )
        return T

    def value(self, key: str) -> Any:
        """The plain Python value (lists, numbers, names) of a key this reader does not interpret."""
        return yaml.constructor.SafeConstructor().construct_object(self.node(key), deep=True)

    def mapping(self, key: str, what: str) -> _Entry:
        return _Entry(self.path, self.node(key), what, line=self.key_line(key))

    def _sequence(self, key: str) -> list[yaml.Node]:
        node = self.node(key)
        if not isinstance(node, yaml.SequenceNode):
            raise FormatError(f"{self.where(key)}: {key} must be a list, found {_kind(node)}")
        return node.value


def _kind(node: yaml.Node) -> str:
    if isinstance(node, yaml.MappingNode):
        return "a mapping"
    if isinstance(node, yaml.SequenceNode):
        return "a list"
    return f"{node.value!r}" if node.value else "nothing"


def _number(path: Path, node: yaml.Node, key: str) -> float:
    """A finite number from a scalar node: what YAML resolves as an int or a float, and a plain
    scalar that Python reads as one (``1e-05``, which YAML 1.1 leaves a string)."""
    value: float | None = None
    if isinstance(node, yaml.ScalarNode):
        if node.tag.endswith((":int", ":float")):
            value = float(yaml.constructor.SafeConstructor().construct_object(node))
        elif node.tag.endswith(":str") and node.style is None:
            try:
                value = float(node.value)
            except ValueError:
                value = None
    if value is None:
        raise FormatError(f"{path}:{_line(node)}: {key} must be a number, found {_kind(node)}")
    if not math.isfinite(value):
        raise FormatError(f"{path}:{_line(node)}: {key} must be finite, got {node.value!r}")
    return value


def _integer(path: Path, node: yaml.Node, key: str) -> int:
    if not (isinstance(node, yaml.ScalarNode) and node.tag.endswith(":int")):
        raise FormatError(f"{path}:{_line(node)}: {key} must be a whole number, found {_kind(node)}")
    return int(yaml.constructor.SafeConstructor().construct_object(node))


def _positive_integer(entry: _Entry, key: str) -> int:
    value = entry.integer(key)
    if value < 1:
        raise FormatError(f"{entry.where(key)}: {key} must be at least 1, got {value}")
    return value


# ---------------------------------------------------------------------------------------------
# The target


def read_target_yaml(path: str | Path) -> CalibrationTarget:
    """The calibration target of a Kalibr target description (``target.yaml``).

    ``target_type: 'aprilgrid'`` with ``tagRows``, ``tagCols`` (whole numbers), ``tagSize`` (the
    edge of one tag [m]) and ``tagSpacing`` (the gap between tags as a fraction of tagSize) →
    :meth:`CalibrationTarget.aprilgrid` (Kalibr's corner positions). ``'checkerboard'`` with
    ``targetRows``, ``targetCols`` (inner corners) and ``rowSpacingMeters``, ``colSpacingMeters``
    → :meth:`CalibrationTarget.checkerboard`: corner (i, j) at (j · colSpacing, i · rowSpacing, 0),
    x along the columns as for every torchspline target (Kalibr's own checkerboard frame has x
    along the rows, (i · rowSpacing, j · colSpacing, 0)). Kalibr's ``circlegrid`` is not read.
    Other keys are ignored.

    Raises FormatError (``PATH:LINE``) for an unsupported target type, a missing key, a count
    that is not a whole number ≥ 1, a size that is not positive.
    """
    path = Path(path)
    top = _Entry(path, _compose(path, "a Kalibr target description"), "the target description")
    kind = top.string("target_type")
    # A missing key is reported at the target_type line: the type is what asks for it.
    entry = top
    entry.line, entry.what = top.key_line("target_type"), f"a {kind} target description"
    try:
        if kind == "aprilgrid":
            rows, cols = _positive_integer(entry, "tagRows"), _positive_integer(entry, "tagCols")
            size = entry.number("tagSize", positive=True)
            spacing = entry.number("tagSpacing", at_least=0.0)
            return CalibrationTarget.aprilgrid(rows, cols, size, spacing)
        if kind == "checkerboard":
            rows, cols = _positive_integer(entry, "targetRows"), _positive_integer(entry, "targetCols")
            row_spacing = entry.number("rowSpacingMeters", positive=True)
            col_spacing = entry.number("colSpacingMeters", positive=True)
            return CalibrationTarget.checkerboard(rows, cols, row_spacing, col_spacing=col_spacing)
    except ValueError as error:
        if isinstance(error, FormatError):
            raise
        raise FormatError(f"{entry.where('target_type')}: {error}") from None
    raise FormatError(
        f"{entry.where('target_type')}: target_type {kind!r} is not supported; torchspline reads 'aprilgrid' and "
        "'checkerboard' targets"
    )


# ---------------------------------------------------------------------------------------------
# The camera chain

# The keys of a camera entry this reader interprets; any other (Kalibr's cam_overlaps, ...) is
# kept in Camera.extra as its plain value.
_CAMERA_KEYS = (
    "camera_model",
    "intrinsics",
    "distortion_model",
    "distortion_coeffs",
    "resolution",
    "rostopic",
    "T_cam_imu",
    "T_cn_cnm1",
    "timeshift_cam_imu",
    "line_delay",
)


def read_camchain(path: str | Path) -> list[Camera]:
    """The cameras of a Kalibr camera chain (``camchain.yaml``, ``camchain-imucam.yaml``), cam0,
    cam1, … in that order, as :class:`~torchspline.calibration.Camera` (named ``camN``, without
    observations).

    Each ``camN`` entry: ``camera_model: pinhole`` with ``distortion_model`` ``radtan`` (model
    "pinhole-radtan"), ``equidistant`` ("pinhole-equi") or ``none`` (radtan with zero coefficients);
    ``intrinsics`` [fu, fv, pu, pv] and ``distortion_coeffs`` (4) make the (8,) intrinsics;
    ``resolution`` [width, height] px; optionally ``rostopic``, ``T_cam_imu`` (4 × 4, p_cam =
    T_cam_imu · p_imu), ``timeshift_cam_imu`` [s] (t_imu = t_cam + shift; 0 when absent) and
    ``line_delay`` [s per row] (present: ``rolling_shutter=True``, the value in
    ``extra["line_delay"]``). ``T_cn_cnm1`` (4 × 4, camera n−1 → camera n) goes to
    ``extra["T_cn_cnm1"]`` as a (4, 4) float64 tensor, any other key to ``extra`` as its value.

    Raises FormatError (``PATH:LINE``) for a file without cameras, a top-level key that is not
    ``camN`` or a gap in the numbering, a missing key, a camera or distortion model other than
    those above (Kalibr's omni, ds, eucm, fov), lists of the wrong length, a transform that is
    not 4 × 4 or whose rotation block is not a rotation.
    """
    path = Path(path)
    top = _Entry(path, _compose(path, "a Kalibr camera chain"), "the camera chain")
    numbers = {}
    for key in top.keys():
        match = re.fullmatch(r"cam([0-9]+)", key)
        if match is None:
            raise FormatError(f"{top.where(key)}: {key!r} is not a camera; a camera chain holds cam0, cam1, … only")
        numbers[int(match.group(1))] = key
    if not numbers:
        raise FormatError(f"{path}:{top.line}: no cameras (cam0, cam1, …) in the camera chain")
    for expected, number in enumerate(sorted(numbers)):
        if number != expected:
            raise FormatError(
                f"{top.where(numbers[number])}: {numbers[number]} without cam{expected}; cameras are numbered from 0 on"
            )
    return [_camera(top, numbers[n]) for n in sorted(numbers)]


def _camera(top: _Entry, name: str) -> Camera:
    entry = top.mapping(name, f"camera {name}")
    model = entry.string("camera_model")
    if model != "pinhole":
        raise FormatError(
            f"{entry.where('camera_model')}: camera_model {model!r} is not supported; torchspline reads 'pinhole' "
            f"cameras (with distortion_model {', '.join(_MODELS)}), not Kalibr's omni, ds or eucm"
        )
    distortion = entry.string("distortion_model")
    if distortion not in _MODELS:
        raise FormatError(
            f"{entry.where('distortion_model')}: distortion_model {distortion!r} is not supported; "
            f"torchspline reads {', '.join(_MODELS)}"
        )
    intrinsics = entry.numbers("intrinsics", 4, "[fu, fv, pu, pv] for a pinhole camera")
    if distortion == "none":
        coefficients = [0.0] * 4
        if "distortion_coeffs" in entry:
            entry.numbers("distortion_coeffs", 0, "(none for distortion_model none)")
    else:
        layout = "[k1, k2, r1, r2]" if distortion == "radtan" else "[k1, k2, k3, k4]"
        coefficients = entry.numbers("distortion_coeffs", 4, f"{layout} for {distortion}")
    width, height = entry.integers("resolution", 2, "[width, height]")
    extra: dict[str, Any] = {}
    line_delay = None
    if "line_delay" in entry:
        line_delay = extra["line_delay"] = entry.number("line_delay", at_least=0.0)
    if "T_cn_cnm1" in entry:
        extra["T_cn_cnm1"] = entry.transform("T_cn_cnm1")
    for key in entry.keys():
        if key not in _CAMERA_KEYS:
            extra[key] = entry.value(key)
    try:
        return Camera(
            intrinsics=torch.tensor(intrinsics + coefficients, dtype=F64),
            resolution=(width, height),
            model=_MODELS[distortion],
            name=name,
            T_cam_imu=entry.transform("T_cam_imu") if "T_cam_imu" in entry else None,
            timeshift_cam_imu=entry.number("timeshift_cam_imu") if "timeshift_cam_imu" in entry else 0.0,
            rolling_shutter=line_delay is not None,
            rostopic=entry.string("rostopic") if "rostopic" in entry else None,
            extra=extra,
        )
    except FormatError:
        raise
    except ValueError as error:  # the Camera's own checks (focal lengths, resolution)
        raise FormatError(f"{top.where(name)}: {error}") from None


# ---------------------------------------------------------------------------------------------
# The IMU


def read_imu_yaml(path: str | Path, name: str = "imu0") -> tuple[ImuNoise, dict[str, Any]]:
    """The noise model of a Kalibr IMU description, and the file's other keys.

    Reads Kalibr's input ``imu.yaml`` (the keys at the top level) and its output layout (the same
    keys under ``imu0:``, ``imu1:``, …; ``name`` picks one): ``accelerometer_noise_density``
    [m/s²/√Hz], ``accelerometer_random_walk`` [m/s³/√Hz], ``gyroscope_noise_density``
    [rad/s/√Hz], ``gyroscope_random_walk`` [rad/s²/√Hz], ``update_rate`` [Hz]. The dict holds the
    rest as plain values (``rostopic``, Kalibr's ``time_offset``, ``model``, …), with ``T_i_b``
    (4 × 4) as a float64 tensor.

    Raises FormatError (``PATH:LINE``) for a missing key, a density or rate that is not a positive
    number, a random walk below 0, an output layout without ``name``.
    """
    path = Path(path)
    top = _Entry(path, _compose(path, "a Kalibr IMU description"), "the IMU description")
    entry = top
    imus = [key for key in top.keys() if re.fullmatch(r"imu[0-9]+", key)]
    if imus and not any(key in top for key in _NOISE_KEYS):  # Kalibr's output: one entry per IMU
        if name not in top:
            raise FormatError(f"{path}:{top.line}: no {name} in the IMU description (it holds {', '.join(imus)})")
        entry = top.mapping(name, f"IMU {name}")
    values = {
        key: entry.number(key, at_least=0.0 if key.endswith("random_walk") else None, positive=not key.endswith("random_walk"))
        for key in _NOISE_KEYS
    }
    rest: dict[str, Any] = {}
    for key in entry.keys():
        if key == "T_i_b":
            rest[key] = entry.transform(key)
        elif key not in _NOISE_KEYS:
            rest[key] = entry.value(key)
    return ImuNoise(**values), rest


# ---------------------------------------------------------------------------------------------
# Writing


def _float(value: float | np.floating) -> str:
    """``value`` to the last bit (the shortest repr that reads back the same float64), with a
    decimal point: YAML 1.1 (PyYAML, so Kalibr) reads ``1e-05`` as a string, ``1.0e-05`` as a number."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"cannot write {value} in a Kalibr file: the numbers must be finite")
    text = repr(value)
    if "e" in text and "." not in text:
        text = text.replace("e", ".0e")
    return text


def _name(text: str) -> str:
    """A string as a YAML scalar: plain where YAML reads it back as the same string (a ROS topic),
    else double-quoted (a JSON string is a YAML double-quoted scalar)."""
    if re.fullmatch(r"[A-Za-z0-9_/.\-]+", text) and yaml.safe_load(text) == text:
        return text
    return json.dumps(text)


def _flow(values) -> str:
    return "[" + ", ".join(_scalar(v) for v in values) + "]"


def _scalar(value) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return _float(value)
    if isinstance(value, str):
        return _name(value)
    if value is None:
        return "null"
    raise TypeError(f"cannot write a {type(value).__name__} as a YAML scalar")


def _key_lines(key: str, value, indent: str) -> list[str]:
    """``key: value`` as Kalibr writes it: a matrix (a 2-D tensor or array, a list of lists) as
    one row per line, a vector as a flow list, a scalar plain."""
    if isinstance(value, (Tensor, np.ndarray)):
        value = value.tolist()
    if isinstance(value, (list, tuple)) and value and all(isinstance(row, (list, tuple)) for row in value):
        return [f"{indent}{key}:"] + [f"{indent}- {_flow(row)}" for row in value]
    if isinstance(value, (list, tuple)):
        return [f"{indent}{key}: {_flow(value)}"]
    return [f"{indent}{key}: {_scalar(value)}"]


def _comment_lines(comment: str | None) -> list[str]:
    if not comment:
        return []
    return [("# " + line).rstrip() for line in comment.splitlines()]


def _rigid_inverse(T: Tensor) -> Tensor:
    """T⁻¹ of a 4 × 4 rigid transform: [Rᵀ, −Rᵀt] (exact for the rotation block, unlike a general inverse)."""
    R, t = T[:3, :3], T[:3, 3]
    inverse = torch.eye(4, dtype=F64)
    inverse[:3, :3] = R.T
    inverse[:3, 3] = -(R.T @ t)
    return inverse


def _kalibr_model(camera: Camera) -> tuple[str, str]:
    model = camera_model(camera.model)
    if isinstance(model, PinholeRadtan):
        return "pinhole", "radtan"
    if isinstance(model, Equidistant):
        return "pinhole", "equidistant"
    raise ValueError(f"{camera.name}: Kalibr has no name for the camera model {camera.model!r}")


def write_camchain(path: str | Path, cameras: Sequence[Camera], comment: str | None = None) -> Path:
    """Write ``cameras`` as Kalibr's ``camchain-imucam.yaml``: one entry ``camN`` per camera, in
    the order given (N from 0 on, whatever the cameras' names), with Kalibr's keys in its order:

    ``T_cam_imu`` (4 rows of 4, when the camera has one), ``T_cn_cnm1`` for N ≥ 1 (computed as
    T_cn_imu · T_cnm1_imu⁻¹ when both cameras have T_cam_imu, else ``extra["T_cn_cnm1"]`` when
    given), ``cam_overlaps`` (from ``extra``, when given), ``camera_model`` (pinhole),
    ``distortion_coeffs``, ``distortion_model`` (radtan for "pinhole-radtan", equidistant for
    "pinhole-equi"), ``intrinsics`` [fu, fv, pu, pv], ``line_delay`` [s per row] only for a
    rolling-shutter camera (``extra["line_delay"]``, the key of Kalibr's rolling-shutter
    camchains), ``resolution``, ``rostopic`` (when known) and ``timeshift_cam_imu`` [s].

    Floats are written to the last bit (:func:`read_camchain` reads back the same float64s), with
    ``comment`` (if any) as leading ``#`` lines. Returns the path. Raises ValueError for no
    cameras, a model Kalibr has no name for, a rolling-shutter camera without its line delay.
    """
    path = Path(path)
    if len(cameras) == 0:
        raise ValueError("write_camchain needs at least one camera")
    lines = _comment_lines(comment)
    for n, camera in enumerate(cameras):
        projection, distortion = _kalibr_model(camera)
        lines.append(f"cam{n}:")
        if camera.T_cam_imu is not None:
            lines += _key_lines("T_cam_imu", camera.T_cam_imu, "  ")
        if n >= 1:
            previous = cameras[n - 1].T_cam_imu
            if camera.T_cam_imu is not None and previous is not None:
                lines += _key_lines("T_cn_cnm1", camera.T_cam_imu @ _rigid_inverse(previous), "  ")
            elif camera.extra.get("T_cn_cnm1") is not None:
                lines += _key_lines("T_cn_cnm1", torch.as_tensor(camera.extra["T_cn_cnm1"], dtype=F64), "  ")
        if camera.extra.get("cam_overlaps") is not None:
            lines += _key_lines("cam_overlaps", list(camera.extra["cam_overlaps"]), "  ")
        lines.append(f"  camera_model: {projection}")
        lines += _key_lines("distortion_coeffs", camera.intrinsics[4:], "  ")
        lines.append(f"  distortion_model: {distortion}")
        lines += _key_lines("intrinsics", camera.intrinsics[:4], "  ")
        if camera.rolling_shutter:
            if camera.extra.get("line_delay") is None:
                raise ValueError(
                    f"{camera.name}: a rolling-shutter camera, but no line delay (extra['line_delay'], s per row) to write"
                )
            lines.append(f"  line_delay: {_float(camera.extra['line_delay'])}")
        lines += _key_lines("resolution", list(camera.resolution), "  ")
        if camera.rostopic is not None:
            lines.append(f"  rostopic: {_name(camera.rostopic)}")
        lines.append(f"  timeshift_cam_imu: {_float(camera.timeshift_cam_imu)}")
    path.write_text("\n".join(lines) + "\n")
    return path


def write_imu_yaml(path: str | Path, noise: ImuNoise, rostopic: str | None = None, extra: dict[str, Any] | None = None) -> Path:
    """Write Kalibr's input ``imu.yaml``: the noise densities and random walks of ``noise`` (units
    of :class:`~torchspline.calibration.ImuNoise`), ``update_rate`` [Hz], ``rostopic`` when given,
    then the keys of ``extra`` (numbers, names, lists; a 2-D tensor or list of rows as a matrix,
    e.g. Kalibr's ``T_i_b``). :func:`read_imu_yaml` reads it back exactly (its second value is
    such an ``extra``). Returns the path; ValueError for a key written twice."""
    path = Path(path)
    lines = [f"{key}: {_float(getattr(noise, key))}" for key in _NOISE_KEYS]
    written = set(_NOISE_KEYS)
    if rostopic is not None:
        lines.append(f"rostopic: {_name(rostopic)}")
        written.add("rostopic")
    for key, value in (extra or {}).items():
        if key in written:
            raise ValueError(f"write_imu_yaml: {key!r} is in extra and written already (a noise value, or the rostopic argument)")
        lines += _key_lines(key, value, "")
        written.add(key)
    path.write_text("\n".join(lines) + "\n")
    return path
