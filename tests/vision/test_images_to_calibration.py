"""From images to a calibration with the project's commands alone: rendered frames of a simulated
rig written as a EuRoC camera folder, its IMU as a EuRoC IMU file, Kalibr's YAML files —
``train.fit_camera_imu --images`` detects the corners (cached beside the output) and calibrates."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import torchspline as ts
from torchspline.calibration import Camera, ImuNoise
from train import camera_simulation, fit_camera_imu

from . import render

cv2 = pytest.importorskip("cv2")

F64 = torch.float64
ORIGIN_NS = 1_403_715_000_000_000_000
TARGET = ts.targets.CalibrationTarget.aprilgrid(6, 6, 0.088, 0.3)  # Kalibr's grid of the EuRoC recordings
TARGET_YAML = "target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\ntagSpacing: 0.3\n"


def test_images_of_a_simulated_rig_calibrate_through_the_command_line(tmp_path, capsys):
    """6 s of the simulated rig (global shutter) at 10 Hz, each frame rendered (752 × 480, blur
    0.5 px): the job detects the corners of every frame, writes them beside the output, and
    recovers the extrinsic within 3 mrad / 5 mm and τ within 0.5 ms (measured 0.31 mrad, 0.97 mm,
    0.04 ms, reprojection 0.057 px); a second run reuses the detected corners."""
    truth = camera_simulation.CameraImuTruth(line_delay=0.0)
    rec = camera_simulation.simulate(5, 6.0, truth=truth, camera_rate=10.0)
    # The printed grid is read from its +z side: the grid's frame is the simulation's target frame
    # turned by π about x around its centre row (as in test_rendered's end-to-end test).
    T_wt = np.diag([1.0, -1.0, -1.0, 1.0])
    T_wt[1, 3] = 2 * float(rec.target.center()[1])
    T_bc = ts.se3.from_rotation_translation(truth.rotation, truth.translation).numpy()
    K = truth.intrinsics.numpy()
    folder = tmp_path / "seq" / "mav0"
    (folder / "cam0" / "data").mkdir(parents=True)
    rng = np.random.default_rng(21)
    stamps = ORIGIN_NS + torch.round(rec.frame_times * 1e9).to(torch.int64)
    with torch.no_grad():
        T_wb = rec.spline.evaluate(rec.frame_times + truth.time_offset, derivatives=0).value.numpy()
    lines = ["#timestamp [ns],filename"]
    for stamp, T in zip(stamps.tolist(), T_wb):
        pose = np.linalg.inv(T @ T_bc) @ T_wt
        image = render.render(TARGET, pose, K, (752, 480), blur_px=0.5, noise=2.0, supersample=2, rng=rng)
        cv2.imwrite(str(folder / "cam0" / "data" / f"{stamp}.png"), image)
        lines.append(f"{stamp},{stamp}.png")
    (folder / "cam0" / "data.csv").write_text("\n".join(lines) + "\n")
    imu = ts.io.ImuSamples(ORIGIN_NS + torch.round(rec.imu_times * 1e9).to(torch.int64), rec.gyro, rec.accel)
    ts.io.write_euroc(ts.io.Recording.of(imu, None), tmp_path / "seq")
    ts.io.write_camchain(tmp_path / "camchain.yaml", [Camera(truth.intrinsics, (752, 480), name="cam0")])
    ts.io.write_imu_yaml(tmp_path / "imu.yaml", ImuNoise(0.005 / 200**0.5, 0.05 / 200**0.5, 1e-5, 1e-4, 200.0))
    (tmp_path / "target.yaml").write_text(TARGET_YAML)
    out = tmp_path / "out"
    argv = [
        "--images", str(folder / "cam0"), "--imu", str(tmp_path / "seq"), "--target", str(tmp_path / "target.yaml"),
        "--camchain", str(tmp_path / "camchain.yaml"), "--imu-yaml", str(tmp_path / "imu.yaml"),
        "--out", str(out), "--no-plots", "--no-systematic", "--quiet", "--dt", "0.1",
    ]  # fmt: skip
    summary = fit_camera_imu.main(argv)
    corners = out / "corners_cam0.csv"
    observations = ts.io.read_corners(corners, ts.io.read_target_yaml(tmp_path / "target.yaml"))
    assert len(observations) == len(rec.frame_times) and observations.images is not None
    T_imu_cam = ts.se3.inverse(torch.tensor(summary["T_cam_imu"], dtype=F64))
    assert float(ts.so3.log(truth.rotation.T @ T_imu_cam[:3, :3]).norm()) < 3e-3
    assert float((T_imu_cam[:3, 3] - truth.translation).norm()) < 5e-3
    assert abs(summary["timeshift_cam_imu_s"] - truth.time_offset) < 5e-4
    assert json.loads((out / "summary.json").read_text())["reprojection_rms_px"] < 1.0
    capsys.readouterr()
    fit_camera_imu.main([a for a in argv if a != "--quiet"])  # the same run again, not quiet: it says it reuses
    printed = capsys.readouterr()
    assert "reusing the detected corners" in printed.out + printed.err
