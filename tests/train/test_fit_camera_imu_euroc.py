"""train.fit_camera_imu on a real recording: EuRoC's camera–IMU calibration sequence (cam1's
AprilGrid corners, the raw IMU, Kalibr's YAML files), against the two published calibrations of
that rig — EuRoC's T_BS (made with Kalibr) and basalt's (data/euroc_ds_calib.json), which differ
from each other by 4.7 mrad and 7.9 mm."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import torchspline as ts
from train import fit_camera_imu

F64 = torch.float64
SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "euroc_imu_april"
pytestmark = pytest.mark.skipif(not SHARED.is_dir(), reason=f"the shared EuRoC files are not at {SHARED}")

# EuRoC's cam1/sensor.yaml: T_BS, camera → body (= IMU).
EUROC_T_IMU_CAM = torch.tensor(
    [
        [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556],
        [0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024],
        [-0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038],
        [0.0, 0.0, 0.0, 1.0],
    ],
    dtype=F64,
)
# basalt's T_imu_cam of cam1: p and q (x, y, z, w).
BASALT_T_IMU_CAM = ts.se3.from_rotation_translation(
    ts.so3.from_quaternion(
        torch.tensor([0.7115930283929829, -0.0023360576185881625, 0.013000769689092388, 0.7024677108343111], dtype=F64)
    ),
    torch.tensor([-0.01507436282032619, 0.0412627204046637, 0.00316287258752953], dtype=F64),
)
BASALT_GYRO_BIAS = torch.tensor([-0.002186848441668376, 0.024427823167917037, 0.07668367023977922], dtype=F64)


def _distance(T: torch.Tensor, reference: torch.Tensor) -> tuple[float, float]:
    return float(ts.so3.log(reference[:3, :3].T @ T[:3, :3]).norm()), float((reference[:3, 3] - T[:3, 3]).norm())


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    out = tmp_path_factory.mktemp("euroc")
    argv = [
        "--corners", str(SHARED / "cam1_corners.csv.gz"),
        "--imu", str(SHARED / "imu0.csv"),
        "--target", str(SHARED / "target.yaml"),
        "--camchain", str(SHARED / "camchain-cam1.yaml"),
        "--imu-yaml", str(SHARED / "imu.yaml"),
        "--out", str(out), "--no-plots", "--no-systematic", "--quiet",
    ]  # fmt: skip
    return fit_camera_imu.main(argv), out


def test_cam1_agrees_with_the_published_calibrations(calibrated):
    """With the published intrinsics and every default: within 3 mrad / 4 mm of basalt's and 6 mrad /
    9 mm of EuRoC's (measured 2.10 mrad / 2.18 mm and 3.59 mrad / 7.67 mm), |timeshift| ≤ 0.5 ms
    (hardware-synchronized; measured 0.008 ms), the gyroscope bias within 5e-4 rad/s of basalt's
    (9e-5), the reprojection RMS ≤ 0.5 px per coordinate (0.417)."""
    summary, _ = calibrated
    T_imu_cam = ts.se3.inverse(torch.tensor(summary["T_cam_imu"], dtype=F64))
    rotation, translation = _distance(T_imu_cam, BASALT_T_IMU_CAM)
    assert rotation < 3e-3 and translation < 4e-3, (rotation, translation)
    rotation, translation = _distance(T_imu_cam, EUROC_T_IMU_CAM)
    assert rotation < 6e-3 and translation < 9e-3, (rotation, translation)
    assert abs(summary["timeshift_cam_imu_s"]) < 5e-4 and summary["line_delay_s"] == 0
    assert float((torch.tensor(summary["gyro_bias"], dtype=F64) - BASALT_GYRO_BIAS).abs().max()) < 5e-4
    assert summary["reprojection_rms_px"] < 0.5
    # The formal std: a fraction of a mrad and mm, every one finite (no undetermined knot).
    std = summary["std"]
    assert all(0 < v < 1e-3 for v in std["rotation_rad"] + std["translation_m"]) and 0 < std["timeshift_s"] < 1e-4
    cam = summary["cameras"]["cam0"]
    assert cam["frames_used"] == 1416 and cam["corners_used"] == 178_764


def test_the_written_camchain_reads_back_as_the_summary(calibrated):
    summary, out = calibrated
    written = json.loads((out / "summary.json").read_text())
    assert written["T_cam_imu"] == summary["T_cam_imu"]
    (camera,) = ts.io.read_camchain(out / "camchain-imucam.yaml")
    assert camera.model == "pinhole-radtan" and camera.resolution == (752, 480) and camera.rostopic == "/cam1/image_raw"
    torch.testing.assert_close(camera.T_cam_imu, torch.tensor(summary["T_cam_imu"], dtype=F64), atol=1e-15, rtol=0)
    assert camera.timeshift_cam_imu == summary["timeshift_cam_imu_s"]
    # Kalibr's imu.yaml back as it came in: the noise and the rostopic.
    assert ts.io.read_imu_yaml(out / "imu.yaml") == ts.io.read_imu_yaml(SHARED / "imu.yaml")
