"""torchspline.io.kalibr: Kalibr's target, camera-chain and IMU files.

The oracles: the numbers printed in the shared EuRoC files, Kalibr's AprilGrid geometry worked out
by hand, a camera-IMU output camchain written by hand in Kalibr's documented layout
(fixtures/camchain-imucam.yaml), exact round trips (the same float64 bits back), and the file line
that each error must name."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import yaml

import torchspline as ts
from torchspline.calibration import Camera, ImuNoise
from torchspline.io import FormatError

F64 = torch.float64
SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "euroc_imu_april"
FIXTURE = Path(__file__).with_name("fixtures") / "camchain-imucam.yaml"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason=f"the shared EuRoC files are not at {SHARED}")


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _raises_at(path: Path, line: int, match: str, read, *args):
    """``read(path)`` raises FormatError with the message ``PATH:LINE: ...`` that contains ``match``."""
    with pytest.raises(FormatError) as error:
        read(path, *args)
    message = str(error.value)
    assert message.startswith(f"{path}:{line}: "), message
    assert match in message, message


# ---------------------------------------------------------------------------------------------
# The shared EuRoC files


@needs_shared
def test_shared_target_is_kalibrs_aprilgrid():
    target = ts.io.read_target_yaml(SHARED / "target.yaml")
    assert target.layout == "aprilgrid" and (target.rows, target.cols) == (6, 6) and len(target) == 144
    # Kalibr's geometry by hand: tags 0.088 m, pitch 0.088 · 1.3 = 0.1144 m; tag k at row k // 6,
    # column k % 6, its corners counter-clockwise from the tag's origin.
    p = target.points
    assert p[0].tolist() == [0.0, 0.0, 0.0]
    assert p[4 * 5 + 1].tolist() == pytest.approx([5 * 0.1144 + 0.088, 0.0, 0.0], abs=1e-15)  # tag 5, corner 1
    assert p[4 * 6 + 3].tolist() == pytest.approx([0.0, 0.1144 + 0.088, 0.0], abs=1e-15)  # tag 6, corner 3
    assert p[4 * 7 + 2].tolist() == pytest.approx([0.2024, 0.2024, 0.0], abs=1e-15)  # tag 7, corner 2
    assert p[4 * 35 + 2].tolist() == pytest.approx([0.66, 0.66, 0.0], abs=1e-15)  # the far corner of the grid
    # Kalibr's own formula over its 12 × 12 corner grid (GridCalibrationTargetAprilgrid): grid
    # point (r, c) at (c // 2 · pitch + c % 2 · size, r // 2 · pitch + r % 2 · size); tag (i, j)'s
    # corners 0–3 are the grid points (2i, 2j), (2i, 2j + 1), (2i + 1, 2j + 1), (2i + 1, 2j).
    size, pitch = 0.088, 0.088 * 1.3
    for tag in range(36):
        i, j = divmod(tag, 6)
        for corner, (r, c) in enumerate(((2 * i, 2 * j), (2 * i, 2 * j + 1), (2 * i + 1, 2 * j + 1), (2 * i + 1, 2 * j))):
            kalibr = [c // 2 * pitch + c % 2 * size, r // 2 * pitch + r % 2 * size, 0.0]
            assert p[4 * tag + corner].tolist() == pytest.approx(kalibr, abs=1e-15), (tag, corner)


@needs_shared
def test_shared_camchain_is_cam1_pinhole_radtan():
    (camera,) = ts.io.read_camchain(SHARED / "camchain-cam1.yaml")
    assert camera.model == "pinhole-radtan" and camera.name == "cam0"
    expected = [457.587, 456.134, 379.999, 255.238, -0.28368365, 0.07451284, -0.00010473, -3.55590700e-05]
    assert camera.intrinsics.dtype == F64 and camera.intrinsics.tolist() == expected
    assert camera.resolution == (752, 480) and camera.rostopic == "/cam1/image_raw"
    assert camera.T_cam_imu is None and camera.timeshift_cam_imu == 0.0 and not camera.rolling_shutter
    assert camera.extra == {}


@needs_shared
def test_shared_imu_noise():
    noise, rest = ts.io.read_imu_yaml(SHARED / "imu.yaml")
    assert noise == ImuNoise(
        gyroscope_noise_density=1.6968e-04,
        accelerometer_noise_density=2.0e-3,
        gyroscope_random_walk=1.9393e-05,
        accelerometer_random_walk=3.0e-3,
        update_rate=200.0,
    )
    assert rest == {"rostopic": "/imu0"}
    assert noise.gyroscope_sigma == pytest.approx(1.6968e-04 * math.sqrt(200.0), rel=1e-15)
    assert noise.accelerometer_sigma == pytest.approx(2.0e-3 * math.sqrt(200.0), rel=1e-15)


# ---------------------------------------------------------------------------------------------
# Targets


def test_checkerboard_target_with_two_spacings(tmp_path):
    path = _write(
        tmp_path,
        "checkerboard.yaml",
        "target_type: 'checkerboard'\ntargetCols: 4\ntargetRows: 3\nrowSpacingMeters: 0.05\ncolSpacingMeters: 0.04\n",
    )
    board = ts.io.read_target_yaml(path)
    assert board.layout == "checkerboard" and (board.rows, board.cols) == (3, 4) and len(board) == 12
    # Row-major, x along the columns (colSpacing), y along the rows (rowSpacing).
    assert board.points[1].tolist() == [0.04, 0.0, 0.0]
    assert board.points[4].tolist() == [0.0, 0.05, 0.0]
    assert board.points[-1].tolist() == pytest.approx([0.12, 0.1, 0.0], abs=1e-15)
    # The old call (one spacing, dtype positional) is the same board with equal spacings.
    square = ts.targets.CalibrationTarget.checkerboard(3, 4, 0.05, F64)
    assert torch.equal(square.points, ts.targets.CalibrationTarget.checkerboard(3, 4, 0.05, col_spacing=0.05).points)
    with pytest.raises(ValueError, match="col_spacing must be positive"):
        ts.targets.CalibrationTarget.checkerboard(3, 4, 0.05, col_spacing=0.0)


# ---------------------------------------------------------------------------------------------
# A Kalibr camera-IMU output: reading, writing, round trip

# The fixture's numbers, as printed there.
T_C0_IMU = [
    [0.0148655429818, 0.999557249008, -0.0257744366974, 0.06522290953550845],
    [-0.999880929698, 0.0149672133247, 0.00375618835797, -0.020706385492708257],
    [0.00414029679422, 0.025715529948, 0.999660727178, -0.008054602460028365],
    [0.0, 0.0, 0.0, 1.0],
]
T_C1_IMU = [
    [0.0125552670891, 0.999598781151, -0.0253898008918, -0.04490198068248875],
    [-0.999755099723, 0.0130119051815, 0.0179005838253, -0.020569771258913138],
    [0.0182237714554, 0.0251588363115, 0.999517347078, -0.008638135126030141],
    [0.0, 0.0, 0.0, 1.0],
]
T_C1_C0 = [
    [0.9999972564774497, 0.0023120671924201593, 0.00037600810235099286, -0.11007380812711662],
    [-0.0023171357232846185, 0.9998980485065276, 0.01408983584669731, 0.0003991215470032193],
    [-0.000343393120588828, -0.014090668452670353, 0.9999006626381794, -0.0008537025033523221],
    [0.0, 0.0, 0.0, 1.0],
]


def test_kalibr_output_camchain_reads():
    cam0, cam1 = ts.io.read_camchain(FIXTURE)
    assert (cam0.name, cam0.model, cam1.name, cam1.model) == ("cam0", "pinhole-radtan", "cam1", "pinhole-equi")
    assert cam0.intrinsics.tolist() == [458.654, 457.296, 367.215, 248.375, -0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    assert cam1.intrinsics.tolist() == [457.587, 456.134, 379.999, 255.238, -0.0131, 0.0512, -0.0489, 0.0131]
    assert cam0.T_cam_imu.tolist() == T_C0_IMU and cam1.T_cam_imu.tolist() == T_C1_IMU
    assert cam1.extra["T_cn_cnm1"].dtype == F64 and cam1.extra["T_cn_cnm1"].tolist() == T_C1_C0
    assert "T_cn_cnm1" not in cam0.extra
    assert (cam0.timeshift_cam_imu, cam1.timeshift_cam_imu) == (-8.121e-05, -7.9e-05)
    assert (cam0.rostopic, cam1.rostopic) == ("/cam0/image_raw", "/cam1/image_raw")
    assert cam0.resolution == cam1.resolution == (752, 480)
    assert not cam0.rolling_shutter and not cam1.rolling_shutter
    assert cam0.extra["cam_overlaps"] == [1] and cam1.extra["cam_overlaps"] == [0]
    # Kalibr's convention: T_cn_cnm1 = T_c1_imu · T_c0_imu⁻¹ takes cam0 coordinates to cam1's.
    p_imu = torch.tensor([0.3, -0.2, 1.5, 1.0], dtype=F64)
    assert torch.allclose(cam1.extra["T_cn_cnm1"] @ (cam0.T_cam_imu @ p_imu), cam1.T_cam_imu @ p_imu, rtol=0, atol=1e-12)


def test_camchain_round_trip_is_exact(tmp_path):
    cameras = ts.io.read_camchain(FIXTURE)
    path = ts.io.write_camchain(tmp_path / "camchain-imucam.yaml", cameras, comment="written by torchspline")
    text = path.read_text()
    assert text.startswith("# written by torchspline\ncam0:\n")
    back = ts.io.read_camchain(path)
    assert len(back) == 2
    for a, b in zip(cameras, back):
        assert (a.name, a.model, a.resolution, a.rostopic, a.rolling_shutter) == (
            b.name,
            b.model,
            b.resolution,
            b.rostopic,
            b.rolling_shutter,
        )
        assert torch.equal(a.intrinsics, b.intrinsics) and torch.equal(a.T_cam_imu, b.T_cam_imu)
        assert a.timeshift_cam_imu == b.timeshift_cam_imu
        assert a.extra["cam_overlaps"] == b.extra["cam_overlaps"]
    # T_cn_cnm1 was computed from the two T_cam_imu; the hand-written one agrees.
    assert "T_cn_cnm1" not in back[0].extra
    assert torch.allclose(back[1].extra["T_cn_cnm1"], torch.tensor(T_C1_C0, dtype=F64), rtol=0, atol=1e-12)
    # Kalibr's own parser (PyYAML) reads the written file into numbers, in its layout.
    plain = yaml.safe_load(text)
    assert list(plain) == ["cam0", "cam1"] and plain["cam1"]["distortion_model"] == "equidistant"
    assert plain["cam0"]["T_cam_imu"] == T_C0_IMU and plain["cam0"]["intrinsics"] == [458.654, 457.296, 367.215, 248.375]
    assert "line_delay" not in text and "T_cn_cnm1" not in plain["cam0"]


def test_written_floats_are_yaml_numbers(tmp_path):
    """YAML 1.1 reads ``1e-05`` as a string: every float must be written with a decimal point."""
    camera = Camera(
        torch.tensor([500.0, 500.0, 320.0, 240.0, 1e-05, -3e-20, 0.0, 1e16], dtype=F64),
        (640, 480),
        name="front",
        timeshift_cam_imu=1e-05,
        rostopic="camera image",  # a name YAML must quote
    )
    path = ts.io.write_camchain(tmp_path / "one.yaml", [camera])
    plain = yaml.safe_load(path.read_text())["cam0"]
    assert plain["timeshift_cam_imu"] == 1e-05 and plain["distortion_coeffs"] == [1e-05, -3e-20, 0.0, 1e16]
    assert plain["rostopic"] == "camera image" and "T_cam_imu" not in plain
    (back,) = ts.io.read_camchain(path)
    assert torch.equal(back.intrinsics, camera.intrinsics) and back.timeshift_cam_imu == 1e-05 and back.T_cam_imu is None


def test_rolling_shutter_line_delay(tmp_path):
    text = FIXTURE.read_text().replace(
        "  timeshift_cam_imu: -7.9e-05\n", "  timeshift_cam_imu: -7.9e-05\n  line_delay: 3.0e-05\n"
    )
    cam0, cam1 = ts.io.read_camchain(_write(tmp_path, "rs.yaml", text))
    assert not cam0.rolling_shutter and cam1.rolling_shutter and cam1.extra["line_delay"] == 3.0e-05
    written = ts.io.write_camchain(tmp_path / "back.yaml", [cam0, cam1])
    plain = yaml.safe_load(written.read_text())
    assert "line_delay" not in plain["cam0"] and plain["cam1"]["line_delay"] == 3.0e-05
    assert ts.io.read_camchain(written)[1].extra["line_delay"] == 3.0e-05
    unknown = Camera(cam1.intrinsics, cam1.resolution, model=cam1.model, rolling_shutter=True)
    with pytest.raises(ValueError, match="no line delay"):
        ts.io.write_camchain(tmp_path / "x.yaml", [unknown])


def test_T_cn_cnm1_without_extrinsics_comes_from_extra(tmp_path):
    cam0, cam1 = ts.io.read_camchain(FIXTURE)
    from dataclasses import replace

    chain = [replace(cam0, T_cam_imu=None), replace(cam1, T_cam_imu=None)]
    back = ts.io.read_camchain(ts.io.write_camchain(tmp_path / "camchain.yaml", chain))
    assert back[1].extra["T_cn_cnm1"].tolist() == T_C1_C0 and back[0].T_cam_imu is None and back[1].T_cam_imu is None


# ---------------------------------------------------------------------------------------------
# The IMU description


def test_imu_yaml_round_trip(tmp_path):
    noise = ImuNoise(1.6968e-04, 2.0e-3, 1.9393e-05, 3.0e-3, 200.0)
    T_i_b = torch.eye(4, dtype=F64)
    T_i_b[:3, 3] = torch.tensor([0.1, -1e-05, 1 / 3], dtype=F64)
    path = ts.io.write_imu_yaml(tmp_path / "imu.yaml", noise, rostopic="/imu0", extra={"T_i_b": T_i_b, "time_offset": 1e-05})
    back, rest = ts.io.read_imu_yaml(path)
    assert back == noise and rest["rostopic"] == "/imu0" and rest["time_offset"] == 1e-05
    assert torch.equal(rest["T_i_b"], T_i_b)
    # The second value is an extra to write again.
    again = ts.io.write_imu_yaml(tmp_path / "again.yaml", back, extra=rest)
    assert again.read_text() == path.read_text()
    assert yaml.safe_load(path.read_text())["gyroscope_noise_density"] == 1.6968e-04  # what Kalibr reads
    with pytest.raises(ValueError, match="written already"):
        ts.io.write_imu_yaml(tmp_path / "x.yaml", noise, rostopic="/imu0", extra={"rostopic": "/imu1"})


def test_imu_yaml_output_layout(tmp_path):
    # Kalibr's imu-*.yaml after a camera-IMU calibration: one entry per IMU.
    text = """imu0:
  T_i_b:
  - [1.0, 0.0, 0.0, 0.0]
  - [0.0, 1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
  accelerometer_noise_density: 0.002
  accelerometer_random_walk: 0.003
  gyroscope_noise_density: 0.00016968
  gyroscope_random_walk: 1.9393e-05
  model: calibrated
  rostopic: /imu0
  time_offset: 0.0
  update_rate: 200.0
imu1:
  accelerometer_noise_density: 0.01
  accelerometer_random_walk: 0.0002
  gyroscope_noise_density: 0.005
  gyroscope_random_walk: 4.0e-06
  rostopic: /imu1
  update_rate: 400.0
"""
    path = _write(tmp_path, "imu-output.yaml", text)
    noise, rest = ts.io.read_imu_yaml(path)
    assert noise == ImuNoise(0.00016968, 0.002, 1.9393e-05, 0.003, 200.0)
    assert torch.equal(rest["T_i_b"], torch.eye(4, dtype=F64))
    assert {k: v for k, v in rest.items() if k != "T_i_b"} == {"model": "calibrated", "rostopic": "/imu0", "time_offset": 0.0}
    second, rest = ts.io.read_imu_yaml(path, name="imu1")
    assert second.update_rate == 400.0 and second.gyroscope_random_walk == 4.0e-06 and rest == {"rostopic": "/imu1"}
    _raises_at(path, 1, "no imu2", lambda p: ts.io.read_imu_yaml(p, name="imu2"))


# ---------------------------------------------------------------------------------------------
# Errors: each names the file and the line


TARGET_ERRORS = [
    (
        "# a Kalibr target\ntarget_type: 'circlegrid'\ntargetRows: 5\n",
        2,
        "'circlegrid' is not supported; torchspline reads 'aprilgrid' and 'checkerboard'",
    ),
    (
        "target_type: 'checkerboard'\ntargetRows: 5\ntargetCols: 6\nrowSpacingMeters: 0.05\n",
        1,
        "lacks the key 'colSpacingMeters'",
    ),
    ("target_type: aprilgrid\ntagCols: 6\ntagRows: 6.5\ntagSize: 0.088\ntagSpacing: 0.3\n", 3, "tagRows must be a whole number"),
    ("target_type: aprilgrid\ntagCols: 6\ntagRows: 6\ntagSize: -0.088\ntagSpacing: 0.3\n", 4, "tagSize must be positive"),
    ("target_type: aprilgrid\ntagCols: 0\ntagRows: 6\ntagSize: 0.088\ntagSpacing: 0.3\n", 2, "tagCols must be at least 1"),
    ("target_type: aprilgrid\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\ntagSize: 0.3\n", 5, "'tagSize' again"),
    ("target_type: [aprilgrid\n", 2, "not valid YAML"),
    ("", 1, "the file is empty"),
]


@pytest.mark.parametrize(("text", "line", "match"), TARGET_ERRORS)
def test_target_errors(tmp_path, text, line, match):
    _raises_at(_write(tmp_path, "target.yaml", text), line, match, ts.io.read_target_yaml)


def _fixture_with(old: str, new: str) -> str:
    text = FIXTURE.read_text()
    assert old in text
    return text.replace(old, new, 1)


def _fixture_line(text: str, start: str, after: int = 0) -> int:
    """The 1-based line of the first line that starts with ``start`` (from line ``after`` on)."""
    return next(n for n, line in enumerate(text.splitlines(), 1) if n > after and line.startswith(start))


CAM1 = "cam1:\n"


def _camchain_error_cases():
    no_intrinsics = _fixture_with("  intrinsics: [457.587, 456.134, 379.999, 255.238]\n", "")
    fov = _fixture_with("  distortion_model: equidistant\n", "  distortion_model: fov\n")
    omni = _fixture_with("  camera_model: pinhole\n", "  camera_model: omni\n")
    # cam1's T_cam_imu with its first two rows' rotation entries swapped is not orthonormal.
    bent = _fixture_with("  - [0.0125552670891, 0.999598781151,", "  - [0.999598781151, 0.0125552670891,")
    three_rows = _fixture_with("  - [0.0, 0.0, 0.0, 1.0]\n  cam_overlaps: [1]\n", "  cam_overlaps: [1]\n")
    five = _fixture_with("[458.654, 457.296, 367.215, 248.375]", "[458.654, 457.296, 367.215, 248.375, 1.0]")
    cam1 = _fixture_line(FIXTURE.read_text(), "cam1:")
    return [
        (no_intrinsics, cam1, "camera cam1 lacks the key 'intrinsics'"),
        (
            fov,
            _fixture_line(fov, "  distortion_model: fov"),
            "distortion_model 'fov' is not supported; torchspline reads radtan, equidistant, none",
        ),
        (omni, _fixture_line(omni, "  camera_model: omni"), "camera_model 'omni' is not supported"),
        (bent, _fixture_line(bent, "  T_cam_imu:", after=cam1), "the rotation block of T_cam_imu is not a rotation"),
        (
            three_rows,
            _fixture_line(three_rows, "  T_cam_imu:"),
            "T_cam_imu must be a 4 × 4 matrix (4 rows of 4 numbers), found 3 rows",
        ),
        (five, _fixture_line(five, "  intrinsics:"), "intrinsics must be 4 numbers [fu, fv, pu, pv] for a pinhole camera, got 5"),
        (FIXTURE.read_text().replace(CAM1, "cam2:\n"), cam1, "cam2 without cam1"),
        ("imu0:\n  rostopic: /imu0\n", 1, "'imu0' is not a camera"),
        ("{}\n", 1, "no cameras"),
    ]


@pytest.mark.parametrize(("text", "line", "match"), _camchain_error_cases())
def test_camchain_errors(tmp_path, text, line, match):
    _raises_at(_write(tmp_path, "camchain.yaml", text), line, match, ts.io.read_camchain)


IMU = "# IMU\nrostopic: /imu0\nupdate_rate: 200.0\naccelerometer_noise_density: 2.0e-3\naccelerometer_random_walk: 3.0e-3\n"


@pytest.mark.parametrize(
    ("text", "line", "match"),
    [
        (IMU + "gyroscope_random_walk: 1.9e-05\n", 2, "lacks the key 'gyroscope_noise_density'"),
        (IMU + "gyroscope_random_walk: 1.9e-05\ngyroscope_noise_density: 0.0\n", 7, "gyroscope_noise_density must be positive"),
        (IMU + "gyroscope_random_walk: -1.0e-05\ngyroscope_noise_density: 1.0e-4\n", 6, "gyroscope_random_walk must be ≥ 0.0"),
        (IMU + "gyroscope_random_walk: fast\ngyroscope_noise_density: 1.0e-4\n", 6, "gyroscope_random_walk must be a number"),
        ("imu0:\n  rostopic: /imu0\n  update_rate: 200.0\n", 1, "IMU imu0 lacks the key 'accelerometer_noise_density'"),
    ],
)
def test_imu_errors(tmp_path, text, line, match):
    _raises_at(_write(tmp_path, "imu.yaml", text), line, match, ts.io.read_imu_yaml)
