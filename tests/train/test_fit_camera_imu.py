"""The camera–IMU calibration job (train.fit_camera_imu) on its simulated recordings."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import pytest
import torch

import torchspline as ts
from train import camera_simulation, fit_camera_imu

FREE = (
    "camera_rotation",
    "camera_translation",
    "camera_time_offset",
    "camera_line_delay",
    "gyro_bias",
    "accel_bias",
    "gravity",
)


def _run(tmp_path, *argv):
    return fit_camera_imu.main([*argv, "--out", str(tmp_path), "--quiet"])


def test_quick_run_meets_the_goals(tmp_path, capsys):
    """--quick (12 s): extrinsic rotation ≤ 1 mrad, translation ≤ 2 mm, τ ≤ 0.2 ms, d ≤ 1 µs/row and
    the fitted reprojection RMS within 10 % of the 0.5 px noise (measured at the automatic 0.1 s:
    0.37 mrad, 1.6 mm, 1.5 µs, 0.8 ns/row, 0.498 px)."""
    summary = _run(tmp_path, "--quick")
    assert summary["converged"]
    # --dt auto (the default): the simulated sway (bandwidth about 0.7 Hz) asks for more than the
    # 0.1 s upper bound, and gets it; the frames' span plus the margins in whole segments of it.
    rec = camera_simulation.simulate(0, 12.0)
    expected = ts.fitting.suggest_imu_dt(rec.imu_times, rec.gyro, rec.accel, order=5)
    assert expected.dt == 0.1 and "clamped" in expected.reason
    assert summary["dt_requested"] == "auto" and summary["dt_reason"] == expected.reason
    t0, t_max = summary["spline_range_s"]
    segments = round((t_max - t0) / 0.1)
    assert summary["dt"] == pytest.approx((t_max - t0) / segments) and summary["knots"] == segments + 5 - 1
    assert abs(summary["dt"] - 0.1) < 1e-3
    failed = {name: goal for name, goal in summary["goals"].items() if not goal["met"]}
    assert not failed, failed
    written = json.loads((tmp_path / "summary.json").read_text())
    for key in (
        "extrinsic_rotation_error_rad",
        "extrinsic_translation_error_m",
        "time_offset_error_s",
        "line_delay_error_s",
        "dt",
        "dt_requested",
        "dt_reason",
    ):
        assert key in written and written[key] == summary[key]
    assert set(written["std"]) == set(FREE)
    # The start is far from the answer: pixels off by several px RMS, R_BC by about a degree.
    assert summary["inlier_reprojection_rms_px"]["initial"] > 3 and summary["initial_extrinsic_rotation_error_rad"] > 0.01
    png = tmp_path / "reprojection_camera.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    # The RMS is compared with the simulated noise (a ±10 % band), not with 0.5 px as a limit.
    reprojection = summary["goals"]["reprojection_rms_within_10_percent"]
    assert reprojection["range_px"] == pytest.approx([0.45, 0.55]) and reprojection["ratio"] == pytest.approx(
        reprojection["rms_px"] / 0.5
    )
    out = capsys.readouterr().out
    assert f"knot spacing: dt = {summary['dt']:.5g} s, {summary['knots']} knots; {expected.reason}" in out
    line = next(line for line in out.splitlines() if "reprojection RMS per axis" in line)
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
    assert "camera_line_delay" not in glob["estimates"] and glob["global_shutter"] and glob["line_delay_s"] == 0
    assert abs(glob["inlier_reprojection_rms_px"]["fitted"] / 0.5 - 1) < 0.1 and glob["time_offset_error_s"] < 1e-3
    full = _run(tmp_path / "i", "--duration", "5", "--intrinsics", "--no-plots")
    truth = camera_simulation.CameraImuTruth().intrinsics
    estimate = torch.tensor(full["estimates"]["camera_intrinsics"])
    std = torch.tensor(full["std"]["camera_intrinsics"])
    assert bool(((estimate - truth).abs() < 4 * std).all()), ((estimate - truth) / std).tolist()
    assert abs(estimate[0] / truth[0] - 1) < 2e-3  # fx from 1 % off to within 0.2 %
    assert full["extrinsic_rotation_error_rad"] < math.radians(0.2)


def test_dt_is_auto_by_default_a_positive_number_or_refused(capsys):
    assert fit_camera_imu.parse_args([]).dt == "auto"
    assert fit_camera_imu.parse_args(["--dt", "AUTO"]).dt == "auto"
    assert fit_camera_imu.parse_args(["--dt", "0.05"]).dt == 0.05
    for garbage in ("fine", "0", "-1"):
        with pytest.raises(SystemExit) as exit_info:
            fit_camera_imu.parse_args(["--dt", garbage])
        assert exit_info.value.code == 2
        assert f"argument --dt: must be 'auto' or a positive number, got '{garbage}'" in capsys.readouterr().err


def test_a_fixed_spacing_is_kept_and_written(tmp_path, capsys):
    """--dt 0.03 over 2 s: the frames and the margins in whole segments of about 0.03 s (the span is
    1.71 s here: 57 of exactly 0.03 s)."""
    summary = _run(tmp_path, "--duration", "2", "--max-iterations", "1", "--dt", "0.03", "--no-plots")
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["dt_requested"] == 0.03 and written["dt_reason"] == "--dt 0.03"
    t0, t_max = written["spline_range_s"]
    segments = round((t_max - t0) / 0.03)
    assert written["dt"] == summary["dt"] == pytest.approx((t_max - t0) / segments) and written["knots"] == segments + 5 - 1
    assert f"knot spacing: dt = {written['dt']:.5g} s, {segments + 4} knots; --dt 0.03" in capsys.readouterr().out


def test_auto_spacing_says_what_it_needs():
    """Too few IMU samples for a spectrum: one clear error that names the way out."""
    t = torch.arange(40, dtype=torch.float64) / 200
    rec = SimpleNamespace(
        imu_times=t, gyro=torch.zeros(40, 3, dtype=torch.float64), accel=torch.zeros(40, 3, dtype=torch.float64)
    )
    args = fit_camera_imu.parse_args([])
    with pytest.raises(ValueError, match=r"^--dt auto: suggest_imu_dt needs at least 64 samples, got 40; give the knot spacing"):
        fit_camera_imu.knot_spacing(rec, args)
    assert fit_camera_imu.knot_spacing(rec, fit_camera_imu.parse_args(["--dt", "0.05"])) == (0.05, "--dt 0.05")
