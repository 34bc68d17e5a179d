"""The camera–IMU calibration job (train.fit_camera_imu) on its simulated recordings."""

from __future__ import annotations

import json
import math

import pytest
import torch

from train import camera_simulation, fit_camera_imu

FREE = ("camera_rotation", "camera_translation", "camera_time_offset", "line_delay", "gyro_bias", "accel_bias", "gravity")


def _run(tmp_path, *argv):
    return fit_camera_imu.main([*argv, "--out", str(tmp_path), "--quiet"])


def test_quick_run_meets_the_goals(tmp_path, capsys):
    """--quick (12 s): extrinsic rotation ≤ 1 mrad, translation ≤ 2 mm, τ ≤ 0.2 ms, d ≤ 1 µs/row and
    the fitted reprojection RMS within 10 % of the 0.5 px noise (measured: 0.37 mrad, 1.6 mm,
    3 µs, 0.7 ns/row, 0.498 px)."""
    summary = _run(tmp_path, "--quick")
    assert summary["converged"]
    failed = {name: goal for name, goal in summary["goals"].items() if not goal["met"]}
    assert not failed, failed
    written = json.loads((tmp_path / "summary.json").read_text())
    for key in ("extrinsic_rotation_error_rad", "extrinsic_translation_error_m", "time_offset_error_s", "line_delay_error_s"):
        assert key in written and written[key] == summary[key]
    assert set(written["std"]) == set(FREE)
    # The start is far from the answer: pixels off by several px RMS, R_BC by about a degree.
    assert summary["reprojection_rms_px"]["initial"] > 3 and summary["initial_extrinsic_rotation_error_rad"] > 0.01
    png = tmp_path / "reprojection.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    # The RMS is compared with the simulated noise (a ±10 % band), not with 0.5 px as a limit.
    reprojection = summary["goals"]["reprojection_rms_within_10_percent"]
    assert reprojection["range_px"] == pytest.approx([0.45, 0.55]) and reprojection["ratio"] == pytest.approx(
        reprojection["rms_px"] / 0.5
    )
    line = next(line for line in capsys.readouterr().out.splitlines() if "reprojection RMS" in line)
    assert "px" in line and "simulated noise σ = 0.5 px" in line and "within 10%" in line and line.endswith(": met")
    assert "goal 0.5)" not in line


@pytest.mark.parametrize("seed", [1, 2])
def test_every_parameter_within_a_few_std(tmp_path, seed):
    """5 s recordings: each estimate's error, in its tangent coordinates, over the reported std
    (measured |z| ≤ 2 on these seeds); a wrong Jacobian or a wrong std would show up here."""
    summary = _run(tmp_path, "--duration", "5", "--seed", str(seed), "--no-plots")
    for name in FREE:
        z = summary[f"{name}_in_std"]
        assert all(abs(v) < 4 for v in z), (name, z)
    assert summary["extrinsic_rotation_error_rad"] < 3e-3 and summary["extrinsic_translation_error_m"] < 6e-3


def test_global_shutter_and_intrinsics(tmp_path):
    """A global-shutter camera (d = 0, no line-delay parameter), and the intrinsics estimated from
    a start 1 % / 3 px off with no distortion."""
    glob = _run(tmp_path / "g", "--duration", "5", "--global-shutter", "--no-plots")
    assert "line_delay" not in glob["estimates"] and glob["global_shutter"]
    assert abs(glob["reprojection_rms_px"]["fitted"] / 0.5 - 1) < 0.1 and glob["time_offset_error_s"] < 1e-3
    full = _run(tmp_path / "i", "--duration", "5", "--intrinsics", "--no-plots")
    truth = camera_simulation.CameraImuTruth().intrinsics
    estimate = torch.tensor(full["estimates"]["intrinsics"])
    std = torch.tensor(full["std"]["intrinsics"])
    assert bool(((estimate - truth).abs() < 4 * std).all()), ((estimate - truth) / std).tolist()
    assert abs(estimate[0] / truth[0] - 1) < 2e-3  # fx from 1 % off to within 0.2 %
    assert full["extrinsic_rotation_error_rad"] < math.radians(0.2)
