"""train.fit_camera_imu from files, as a Kalibr user runs it: a simulated stereo rig written as
corner files, an IMU file, Kalibr's target / camchain / imu YAML — and the errors for files that do
not go together."""

from __future__ import annotations

import pytest
import torch

import torchspline as ts
from torchspline.calibration import Camera, ImuNoise
from train import camera_simulation, fit_camera_imu

F64 = torch.float64
ORIGIN_NS = 1_403_709_000_000_000_000  # an epoch stamp, as a real recording has
T_C0_C1 = ts.se3.from_rotation_translation(
    ts.so3.exp(torch.tensor([0.003, 0.005, -0.002], dtype=F64)), torch.tensor([0.110, -0.0005, 0.001], dtype=F64)
)
TARGET_YAML = "target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\ntagSpacing: 0.3\n"


@pytest.fixture(scope="module")
def rig_files(tmp_path_factory):
    """A 5 s global-shutter stereo rig on disk; returns (folder, the recording's truth)."""
    folder = tmp_path_factory.mktemp("rig")
    truth = camera_simulation.CameraImuTruth(line_delay=0.0)
    rec = camera_simulation.simulate(4, 5.0, truth=truth)
    imu_stamps = ORIGIN_NS + torch.round(rec.imu_times * 1e9).to(torch.int64)
    imu = ts.io.ImuSamples(imu_stamps, rec.gyro, rec.accel)
    ts.io.write_euroc(ts.io.Recording.of(imu, None), folder / "seq")
    frame_stamps = ORIGIN_NS + torch.round(rec.frame_times * 1e9).to(torch.int64)
    T_bc0 = ts.se3.from_rotation_translation(truth.rotation, truth.translation)
    pixels1, _ = camera_simulation.render(
        rec.spline, rec.frame_times, rec.target, T_bc0 @ T_C0_C1, truth.intrinsics, truth.time_offset, 0.0, rec.noise,
        torch.Generator().manual_seed(7),
    )  # fmt: skip
    for name, pixels in (("cam0", rec.pixels), ("cam1", pixels1)):
        ts.io.write_corners(folder / f"{name}.csv", ts.targets.TargetObservations(rec.target, frame_stamps, pixels))
    size = (camera_simulation.WIDTH, camera_simulation.HEIGHT)
    cameras = [Camera(truth.intrinsics, size, name=n, rostopic=f"/{n}/image_raw") for n in ("cam0", "cam1")]
    ts.io.write_camchain(folder / "camchain.yaml", cameras)
    # The simulation's per-sample σ (0.005 rad/s, 0.05 m/s²) as densities at 200 Hz.
    ts.io.write_imu_yaml(folder / "imu.yaml", ImuNoise(0.005 / 200**0.5, 0.05 / 200**0.5, 1e-5, 1e-4, 200.0))
    (folder / "target.yaml").write_text(TARGET_YAML)
    return folder, truth


def _argv(folder, out, *corners):
    files = [str(folder / c) for c in corners] or [str(folder / "cam0.csv"), str(folder / "cam1.csv")]
    return [
        *(a for f in files for a in ("--corners", f)),
        "--imu", str(folder / "seq"), "--target", str(folder / "target.yaml"),
        "--camchain", str(folder / "camchain.yaml"), "--imu-yaml", str(folder / "imu.yaml"),
        "--out", str(out), "--no-plots", "--quiet", "--dt", "0.1",
    ]  # fmt: skip


def test_a_stereo_rig_from_files(rig_files, tmp_path):
    """Both cameras in one run: each T_cam_imu near the truth, cam0 → cam1 within 2 mrad / 2 mm
    (the goal for a stereo pair), τ recovered; the camchain-imucam.yaml written holds both cameras
    with T_cn_cnm1, and the short run (no systematic refits with --no-systematic) in seconds."""
    folder, truth = rig_files
    summary = fit_camera_imu.main(_argv(folder, tmp_path) + ["--no-systematic"])
    assert set(summary["cameras"]) == {"cam0", "cam1"}
    T_imu_c0 = torch.tensor(summary["cameras"]["cam0"]["T_imu_cam"], dtype=F64)
    T_imu_c1 = torch.tensor(summary["cameras"]["cam1"]["T_imu_cam"], dtype=F64)
    T_c0_c1 = ts.se3.inverse(T_imu_c0) @ T_imu_c1
    assert float(ts.so3.log(T_C0_C1[:3, :3].T @ T_c0_c1[:3, :3]).norm()) < 2e-3
    assert float((T_C0_C1[:3, 3] - T_c0_c1[:3, 3]).norm()) < 2e-3
    assert float(ts.so3.log(truth.rotation.T @ T_imu_c0[:3, :3]).norm()) < 3e-3
    for name in ("cam0", "cam1"):
        assert abs(summary["cameras"][name]["timeshift_cam_imu_s"] - truth.time_offset) < 3e-4
    # The IMU noise came from imu.yaml: σ = density · √rate.
    assert summary["sigmas"]["gyro_rad_s"] == pytest.approx(0.005) and summary["sigmas"]["accel_m_s2"] == pytest.approx(0.05)
    back = ts.io.read_camchain(tmp_path / "camchain-imucam.yaml")
    assert [c.rostopic for c in back] == ["/cam0/image_raw", "/cam1/image_raw"]
    torch.testing.assert_close(back[1].extra["T_cn_cnm1"], ts.se3.inverse(T_c0_c1), atol=1e-9, rtol=0)


def test_files_that_do_not_go_together_are_refused(rig_files, tmp_path, capsys):
    folder, _ = rig_files
    with pytest.raises(ValueError, match=r"describes 2 camera\(s\) \(cam0, cam1\) but 1 corner file\(s\) were given"):
        fit_camera_imu.main(_argv(folder, tmp_path, "cam0.csv"))
    # Corners of a 6 × 6 grid against a 5 × 5 one: the file and line of the first corner it lacks.
    (folder / "small.yaml").write_text(TARGET_YAML.replace("6", "5"))
    argv = _argv(folder, tmp_path)
    argv[argv.index(str(folder / "target.yaml"))] = str(folder / "small.yaml")
    with pytest.raises(ts.io.FormatError, match=r"cam0.csv:\d+: tag \d+, corner \d is not a corner of the target"):
        fit_camera_imu.main(argv)
    # A camchain whose resolution is not the corners' camera's (width and height swapped).
    swapped = [Camera(c.intrinsics, (480, 752), name=c.name) for c in ts.io.read_camchain(folder / "camchain.yaml")]
    ts.io.write_camchain(folder / "swapped.yaml", swapped)
    argv = _argv(folder, tmp_path)
    argv[argv.index(str(folder / "camchain.yaml"))] = str(folder / "swapped.yaml")
    with pytest.raises(ValueError, match=r"cam0.csv: \d+ of \d+ corners lie outside cam0's 480 × 752 image"):
        fit_camera_imu.main(argv)
    # Half a real recording's options: the job says what is missing.
    with pytest.raises(SystemExit):
        fit_camera_imu.parse_args(["--corners", str(folder / "cam0.csv")])
    assert "missing --imu, --target, --camchain" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        fit_camera_imu.parse_args(["--simulate", "1", "--corners", str(folder / "cam0.csv")])
    assert "--simulate runs on a simulated recording" in capsys.readouterr().err
