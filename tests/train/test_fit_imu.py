"""The real-data fit (train.fit_imu) on short windows of the bundled BROAD excerpt."""

import json
import math

import numpy as np
import pytest

import torchspline as ts
from torchspline.calibration.initialization import initial_gravity
from train import broad, fit_imu

KEYS = (
    "gyro_rms",
    "accel_rms",
    "orientation_rms_rad",
    "position_rms_m",
    "time_offset_s",
    "gyro_bias",
    "accel_bias",
    "gravity",
    "iterations",
    "seconds",
)


def _window_csv(tmp_path, seconds: float, nan_rows=(), imu_nan_rows=()):
    """The first `seconds` of the bundled excerpt as a CSV, with chosen rows blanked (mocap / IMU)."""
    lines = fit_imu.DEFAULT_DATA.read_text().splitlines()
    header, rows = lines[0], lines[1:]
    names = header.split(",")
    t0 = float(rows[0].split(",")[0])
    rows = [r.split(",") for r in rows if float(r.split(",")[0]) < t0 + seconds]
    mocap = [names.index(c) for c in broad.COLUMNS["quaternion"] + broad.COLUMNS["position"]]
    imu = [names.index(c) for c in broad.COLUMNS["gyro"] + broad.COLUMNS["accel"]]
    for i in nan_rows:
        for c in mocap:
            rows[i][c] = "nan"
    for i in imu_nan_rows:
        for c in imu:
            rows[i][c] = "nan"
    path = tmp_path / "trial.csv"
    path.write_text("\n".join([header] + [",".join(r) for r in rows]) + "\n")
    return path


def test_fit_writes_summary_and_plots(tmp_path):
    out = tmp_path / "out"
    # At the 25 ms the figures below were measured at: on these 6 s of slow motion --dt auto takes
    # 26.5 ms, and the time offset, weakly determined here, moves to -2.0 ms.
    summary = fit_imu.main(["--duration", "6", "--dt", "0.025", "--out", str(out), "--quiet"])
    written = json.loads((out / "summary.json").read_text())
    for key in KEYS:
        assert key in written
    assert summary["converged"] and summary["final_cost"] < 0.05 * summary["initial_cost"]
    # The fit explains the data to about the sensor noise (measured on this window: gyro 0.02 rad/s,
    # accel 0.17 m/s², orientation 1.5 mrad, position 0.2 mm); a broken model is off by far more.
    assert summary["gyro_rms"] < 0.05 and summary["accel_rms"] < 0.4
    assert summary["orientation_rms_rad"] < 0.005 and summary["position_rms_m"] < 0.002
    # An independent check (numpy, no spline): the gyroscope agrees best with finite-difference
    # mocap body rates taken 3.5 ms earlier (RMS 0.080 rad/s at -3.5 ms vs 0.100 at -1.75 and 0.095
    # at -7 ms, on the whole excerpt); the fit on 6 s gave -3.48 ms.
    assert -0.0055 < summary["time_offset_s"] < -0.002
    assert summary["gravity_norm"] == pytest.approx(9.81)  # a direction of fixed magnitude by default
    # The lever arm is estimated (millimetres, along z mostly: an independent numpy fit on
    # mocap-differentiated data finds about 8 mm), with its std and the correlation matrix.
    assert summary["lever_arm_m"] is not None and abs(summary["lever_arm_m"][2]) < 0.03
    assert set(summary["std"]) == {"gyro_bias", "accel_bias", "gravity", "time_offset", "lever_arm"}
    assert len(summary["std"]["gravity"]) == 2 and all(v > 0 for v in summary["std"]["time_offset"])
    n = len(summary["correlation"]["variables"])
    assert n == 12 and len(summary["correlation"]["matrix"]) == n
    for name in ("trajectory", "gyroscope", "accelerometer", "residual_histograms", "convergence", "accelerometer_lever_arm"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_nan_rows_are_skipped(tmp_path):
    """Rows with NaN are dropped per stream by the reader (a mocap dropout keeps its IMU row) and counted."""
    path = _window_csv(tmp_path, 2.0, nan_rows=(3, 4, 100), imu_nan_rows=(50,))
    summary = fit_imu.main(["--data", str(path), "--out", str(tmp_path / "o"), "--quiet", "--no-plots"])
    rows = len(path.read_text().splitlines()) - 1
    assert summary["dropped_when_read"] == {"imu": 1, "poses": 3}
    assert summary["imu_samples"] == rows - 1 and summary["poses"] == rows - 3
    assert summary["rows_skipped"] == {"orientation": 0, "position": 0, "gyroscope": 0, "accelerometer": 0}
    assert all(math.isfinite(summary[k]) for k in ("gyro_rms", "accel_rms", "orientation_rms_rad", "position_rms_m"))
    assert summary["converged"]


def test_knot_spacing_is_chosen_from_the_imu_or_given(tmp_path, capsys):
    """--dt auto (the default) takes the spacing from the window's IMU spectrum and says why; --dt S keeps S."""
    common = ["--start", "2", "--duration", "3", "--max-iterations", "1", "--quiet", "--no-plots"]
    auto = fit_imu.main(common + ["--out", str(tmp_path / "auto")])
    log = capsys.readouterr().out
    written = json.loads((tmp_path / "auto" / "summary.json").read_text())
    assert written["dt_requested"] == "auto" and written["dt"] == auto["dt"]
    recording = fit_imu.load_recording(fit_imu.parse_args(common), [])
    t, margin = recording.imu_times, fit_imu.parse_args(common).max_time_offset  # margins the fit leaves out
    t_pose = recording.pose_times
    used = (t >= float(t_pose[0]) + margin) & (t <= float(t_pose[-1]) - margin)
    expected = ts.fitting.suggest_imu_dt(t[used], recording.imu.gyro[used], recording.imu.accel[used], order=5)
    assert expected.sensors["accelerometer"]["moving"] and 0.0125 < expected.dt < 0.04  # slow translation: tens of ms
    assert written["dt_reason"] == expected.reason and "bandwidth" in expected.reason
    assert auto["dt"] == pytest.approx(expected.dt, rel=0.02)  # whole segments over the 3 s
    assert f"knot spacing: {expected.reason}" in log
    fixed = fit_imu.main(common + ["--dt", "0.04", "--out", str(tmp_path / "fixed")])
    assert fixed["dt_requested"] == 0.04 and fixed["dt_reason"] == "--dt 0.04"
    assert fixed["dt"] == pytest.approx(0.04, rel=0.02) and fixed["num_knots"] < auto["num_knots"]


def test_se3_group_runs(tmp_path):
    summary = fit_imu.main(["--duration", "1.5", "--group", "se3", "--out", str(tmp_path), "--quiet", "--no-plots"])
    assert summary["group"] == "se3" and summary["converged"]
    assert summary["orientation_rms_rad"] < 0.005 and summary["position_rms_m"] < 0.002


def test_fixed_parameters_stay_put(tmp_path):
    summary = fit_imu.main(
        ["--duration", "1.5", "--fix", "gravity", "time_offset", "lever_arm", "--out", str(tmp_path), "--quiet", "--no-plots"]
    )
    recording = ts.io.load(fit_imu.DEFAULT_DATA).window(None, 1.5)
    assert summary["gravity"] == initial_gravity(recording, 9.81).tolist() and summary["time_offset_s"] == 0.0
    assert summary["lever_arm_m"] == [0.0, 0.0, 0.0]
    assert set(summary["std"]) == {"gyro_bias", "accel_bias"}  # fixed parameters have no uncertainty
    with pytest.raises(ValueError, match="does not have"):
        fit_imu.main(["--duration", "1", "--no-lever-arm", "--fix", "lever_arm", "--out", str(tmp_path), "--quiet", "--no-plots"])


def test_initial_gravity_is_the_mean_specific_force_in_the_world():
    """At rest ã = Rᵀ g: the first samples rotated by the mocap orientation give g's direction."""
    g = initial_gravity(ts.io.load(fit_imu.DEFAULT_DATA), 9.81)
    assert float(g.norm()) == pytest.approx(9.81)
    # ENU "up" up to the IMU's tilt errors and the (slow) motion: within 2 degrees of +z.
    assert float(g[2] / g.norm()) > math.cos(math.radians(2))


def test_loader_rejects_bad_files(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,gyr_x_rad_s\n0,1\n1,2\n")
    with pytest.raises(ValueError, match="lacks the BROAD columns"):
        broad.load_trial(bad)
    with pytest.raises(FileNotFoundError):
        broad.load_trial(tmp_path / "missing.csv")
    unsorted = _window_csv(tmp_path, 0.5)
    lines = unsorted.read_text().splitlines()
    unsorted.write_text("\n".join([lines[0], lines[2], lines[1]] + lines[3:]) + "\n")
    with pytest.raises(ValueError, match=r"\.csv:3: times go back at lines 2 and 3 .*strictly increasing"):
        broad.load_trial(unsorted)
    with pytest.raises(ts.io.FormatError, match="times go back"):
        ts.io.load(unsorted)


def test_loaded_columns_match_the_file():
    trial = broad.load_trial(fit_imu.DEFAULT_DATA)
    raw = np.genfromtxt(fit_imu.DEFAULT_DATA, delimiter=",", skip_header=1)
    assert len(trial) == raw.shape[0] == 8571
    assert int((~trial.mocap_valid).sum()) == 33  # documented in data/broad/README.md
    np.testing.assert_array_equal(trial.gyro.numpy(), raw[:, 1:4])
    np.testing.assert_array_equal(trial.quaternion.numpy(), raw[:, 10:14])


def test_compare_runs_the_three_optimizers_on_the_same_cost(tmp_path):
    summary = fit_imu.main(
        # 25 ms: on this 1 s of near rest --dt auto takes 13 ms, where Adam's 30 steps at the default rate climb.
        ["--duration", "1", "--dt", "0.025", "--compare", "--adam-steps", "30", "--out", str(tmp_path), "--quiet", "--no-plots"]
    )
    c = summary["comparison"]
    assert set(c) == {"lm_analytic", "lm_autograd", "adam"}
    # Same problem, same start: the two LM runs reach the same minimum; Adam (30 steps) is above it.
    assert c["lm_autograd"]["final_cost"] == pytest.approx(c["lm_analytic"]["final_cost"], rel=1e-6)
    assert c["adam"]["steps"] == 30 and math.isfinite(c["adam"]["final_cost"])
    assert c["adam"]["final_cost"] > c["lm_analytic"]["final_cost"]
    assert c["adam"]["cost_curve"][-1] < c["adam"]["cost_curve"][0]


TRIAL_09 = fit_imu.DEFAULT_DATA.parent / "broad_09_fast_rotation_with_breaks_B_full.csv.gz"


def test_lever_arm_in_fast_rotation(tmp_path):
    """6 s of fast rotation (|ω| ≈ 7 rad/s) from BROAD trial 09: the lever arm comes out at about
    8 mm along z (an independent numpy least-squares on mocap-differentiated data finds that too)
    and well determined. Measured: taking its terms out of the fitted model raises the accelerometer
    residual from 1.09 to 1.18 m/s² RMS. Without a lever arm
    the fit absorbs them in the trajectory instead: the accelerometer RMS is the same (1.09), but the
    spline leaves the motion capture (position RMS 0.56 mm instead of 0.24). The accelerometer
    residual left here is mostly the 25 ms knot spacing, too coarse for this motion (6.25 ms:
    0.39 m/s², with the same lever arm to 0.3 mm)."""
    common = ["--data", str(TRIAL_09), "--start", "38", "--duration", "6", "--out", str(tmp_path), "--quiet", "--no-plots"]
    with_arm = fit_imu.main(common)
    without = fit_imu.main(common + ["--no-lever-arm"])
    assert with_arm["converged"] and without["converged"]
    r = with_arm["lever_arm_m"]
    assert 0.004 < r[2] < 0.012 and abs(r[0]) < 0.004 and abs(r[1]) < 0.004
    assert max(with_arm["std"]["lever_arm"]) < 0.002 and not with_arm["poorly_determined"]
    assert with_arm["position_rms_m"] < 0.6 * without["position_rms_m"]
    assert with_arm["accel_rms_without_lever_terms"] > 1.05 * with_arm["accel_rms"]
    assert without["lever_arm_m"] is None and "lever_arm" not in without["std"]


def test_rows_outside_the_motion_capture_are_left_out(tmp_path):
    """A trial that starts and ends without optical poses (trial 09 ends with 2.1 s of dropout):
    the fit spans the motion capture only, so every knot is observed and the std are reported."""
    path = _window_csv(tmp_path, 2.0, nan_rows=(0, 1, 2, -1, -2))
    loaded = ts.io.load(path)
    trimmed = loaded.trim_to_poses()
    assert len(trimmed.imu) == len(loaded.imu) - 5 and len(trimmed.poses) == len(loaded.poses)
    assert trimmed.imu.stamps_ns[0] == trimmed.poses.stamps_ns[0] and trimmed.imu.stamps_ns[-1] == trimmed.poses.stamps_ns[-1]
    summary = fit_imu.main(["--data", str(path), "--out", str(tmp_path / "o"), "--quiet", "--no-plots"])
    assert summary["imu_samples"] == len(trimmed.imu) and summary["std"] and "uncertainty_unavailable" not in summary


def test_fast_linearization_keeps_the_results_of_the_plain_path(tmp_path, monkeypatch):
    """The fused native residual kernels (and the native accumulation in chunks) against whole
    blocks through the torch residual classes and accumulation: the same cost and estimates to
    1e-9 relative on 3 s of the bundled fit."""
    import torchspline.estimation as est

    argv = ["--duration", "3", "--out", str(tmp_path), "--quiet", "--no-plots"]
    fast = fit_imu.main(argv)
    monkeypatch.setattr(est.Problem, "LINEARIZE_CHUNK", None)
    monkeypatch.setattr(est.BandedNormalEquations, "_native", lambda self, J: False)
    monkeypatch.setattr(est.Problem, "_fused", lambda self, res: False)
    plain = fit_imu.main(argv)
    assert fast["iterations"] == plain["iterations"]
    assert fast["final_cost"] == pytest.approx(plain["final_cost"], rel=1e-9)
    for key in ("gyro_bias", "accel_bias", "gravity", "lever_arm_m"):
        assert fast[key] == pytest.approx(plain[key], rel=1e-9, abs=1e-12), key
    assert fast["time_offset_s"] == pytest.approx(plain["time_offset_s"], rel=1e-9)


def test_pose_prefit_and_the_progress_bar_split(tmp_path, capsys):
    """--init poses fits the spline to the motion capture first; the progress bar shows each
    iteration's solve and linearization times."""
    summary = fit_imu.main(["--duration", "1.5", "--init", "poses", "--out", str(tmp_path), "--no-plots"])
    assert summary["converged"] and summary["init"]["iterations"] >= 1 and summary["init"]["cost"] > 0
    err = capsys.readouterr().err
    assert "Levenberg–Marquardt (analytic)" in err and "solve=" in err and "linearize=" in err


def test_duration_beyond_the_recording_is_reported_and_recorded(tmp_path, capsys):
    """--duration longer than the data after --start (the bundled file ends at 30.0 s): a printed
    warning, and summary.json has what was asked (requested_duration_s), what was used (duration_s)
    and the warning; a duration the data hold gives none."""
    summary = fit_imu.main(["--start", "29", "--duration", "100", "--out", str(tmp_path), "--quiet", "--no-plots"])
    printed = capsys.readouterr().out
    assert "warning: --duration 100 s asked for, but the recording has only 1.0 s after --start 29 s" in printed
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["requested_duration_s"] == 100 and written["duration_s"] == pytest.approx(1.0, abs=0.01)
    assert written["warnings"] == summary["warnings"] and len(written["warnings"]) == 1
    assert "only 1.0 s after --start 29 s" in written["warnings"][0]
    recording = ts.io.load(fit_imu.DEFAULT_DATA)
    assert fit_imu.check_window(recording, None, 30) == [] and fit_imu.check_window(recording, 10, 5) == []


def test_start_after_the_end_is_a_clear_error(tmp_path):
    """--start beyond the recording: a ValueError that names both times (the CLI prints it as a one-line error)."""
    with pytest.raises(ValueError, match=r"--start 50 s is after the recording's end at 30\.0 s"):
        fit_imu.main(["--start", "50", "--out", str(tmp_path), "--quiet", "--no-plots"])
    assert not (tmp_path / "summary.json").exists()
