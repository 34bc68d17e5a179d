"""The sliding-window estimator of train.sliding_window in quick mode (single-threaded, see conftest)."""

import json
import math

import pytest
import torch

import torchspline as ts
from train import sliding_window

KEYS = (
    "num_updates",
    "seconds",
    "update_ms_median",
    "update_ms_max",
    "iterations_mean",
    "converged_fraction",
    "newest_orientation_rms_deg",
    "newest_position_rms_mm",
    "window_orientation_rms_deg_max",
    "window_position_rms_mm_max",
    "final_window_orientation_rms_deg",
    "final_window_position_rms_mm",
    "final_t0",
    "final_num_knots",
    "final_error",
    "updates",
    "plot",
)


def test_quick_run_tracks_the_truth(tmp_path, capsys):
    out = tmp_path / "out"
    summary = sliding_window.main(["--quick", "--quiet", "--out", str(out)])
    written = json.loads((out / "summary.json").read_text())
    for key in KEYS:
        assert key in summary and key in written
    assert written["final_error"] == pytest.approx(summary["final_error"])
    log = capsys.readouterr().out
    assert log.strip().splitlines()[-1] == f"final_error={summary['final_error']:.6g}"

    # --dt auto (the default) on the simulation's slow sway (bandwidth about 1 Hz) asks for more than
    # 0.1 s and is clamped to it: the spacing the figures below were measured at.
    args = sliding_window.parse_args(["--quick"])
    measurements = sliding_window.simulate(args)
    expected = ts.fitting.suggest_imu_dt(
        measurements["gyroscope"][0], measurements["gyroscope"][1], measurements["accelerometer"][1], order=4
    )
    assert expected.dt == written["dt"] == written["knot_dt"] == 0.1 and "clamped" in expected.reason
    assert written["dt_requested"] == "auto" and written["dt_reason"] == f"{expected.reason}; from the first 4 s of the stream"
    assert f"knot spacing: {written['dt_reason']}" in log and "knots every 0.1 s" in log

    # Window bookkeeping: 4 s in updates of 0.25 s; t0 advances in whole knots and stays within one knot
    # spacing below (newest − window); the knot count is k + added − dropped.
    updates, dt, k = summary["updates"], summary["knot_dt"], summary["order"]
    assert summary["num_updates"] == len(updates) == 16
    for u in updates:
        start = max(0.0, u["time"] - summary["window"])
        assert start - dt - 1e-9 < u["t0"] <= start + 1e-9
        dropped = round(u["t0"] / dt)
        assert u["t0"] == pytest.approx(dropped * dt, abs=1e-12)
        assert u["t0"] + (u["num_knots"] - k + 1) * dt >= u["time"] - 1e-9  # t_max covers the newest data
    assert k + sum(u["knots_added"] for u in updates) - sum(u["knots_dropped"] for u in updates) == summary["final_num_knots"]
    assert summary["final_t0"] == pytest.approx(2.0) and summary["final_num_knots"] == 23
    assert summary["converged_fraction"] == 1.0

    # Errors (measured, seed 0): newest pose RMS 0.14 deg / 4.8 mm; window RMS at worst 0.30 deg / 6.9 mm
    # (the first update, 0.25 s of data); last window 0.09 deg / 1.8 mm. The pose noise is 0.5 deg / 5 mm.
    # An estimator that does not converge fails these: with one LM iteration per update the newest pose
    # is 0.39 deg / 17 mm RMS and the worst window 1.4 deg / 34 mm. (A t0 that does not follow the
    # popped knots puts measurements outside the spline: TimeOutOfRange.)
    assert summary["newest_orientation_rms_deg"] < 0.3 and summary["newest_position_rms_mm"] < 8
    assert summary["window_orientation_rms_deg_max"] < 0.5 and summary["window_position_rms_mm_max"] < 10
    assert summary["final_window_orientation_rms_deg"] < 0.25 and summary["final_window_position_rms_mm"] < 4
    png = out / "sliding_window.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_simulated_imu_matches_the_truth_by_finite_differences():
    """The simulator's gyroscope and accelerometer truth are the derivatives of its poses: ω against
    Log(R(t−h)ᵀ R(t+h))/2h, the specific force against Rᵀ(central second difference of p + g)."""
    t = torch.linspace(0.3, 7.9, 9, dtype=torch.float64)
    h = 1e-4
    truth, before, after = (sliding_window.true_state(x) for x in (t, t - h, t + h))
    omega = ts.so3.log(before["R"].transpose(-1, -2) @ after["R"]) / (2 * h)
    assert float((omega - truth["omega"]).abs().max()) < 1e-6
    p_ddot = (after["p"] - 2 * truth["p"] + before["p"]) / h**2
    g = torch.tensor(sliding_window.GRAVITY, dtype=torch.float64)
    force = (truth["R"].transpose(-1, -2) @ (p_ddot + g)[..., None])[..., 0]
    assert float((force - truth["force"]).abs().max()) < 1e-4
    assert float(truth["omega"].norm(dim=-1).max()) > 0.5  # a trajectory that actually moves


def test_stream_delivers_every_measurement_once():
    args = sliding_window.parse_args(["--quick"])
    measurements = sliding_window.simulate(args)
    batches = list(sliding_window.stream(measurements, 0.3, args.duration))
    assert batches[-1][0] == args.duration and len(batches) == math.ceil(args.duration / 0.3)
    for name, (t, _) in measurements.items():
        times = torch.cat([batch[name][0] for _, batch in batches])
        assert torch.equal(times, t), name


def test_help_and_bad_arguments(capsys):
    with pytest.raises(SystemExit) as exit_info:
        sliding_window.main(["--help"])
    assert exit_info.value.code == 0 and "--window" in capsys.readouterr().out
    # A spacing given explicitly is checked against the window at parse time, before any work.
    with pytest.raises(SystemExit):
        sliding_window.parse_args(["--window", "0.2", "--dt", "0.1"])
    assert "--window 0.2 s is shorter than the k = 4 knot spacings it must span: k·dt = 4 × 0.1 s = 0.4 s" in (
        capsys.readouterr().err
    )
    sliding_window.parse_args(["--window", "0.4", "--dt", "0.1"])  # exactly k spacings: enough


def test_dt_is_auto_by_default_a_positive_number_or_refused(capsys):
    assert sliding_window.parse_args([]).dt == "auto"
    assert sliding_window.parse_args(["--dt", "Auto"]).dt == "auto"
    assert sliding_window.parse_args(["--dt", "0.05"]).dt == 0.05
    assert sliding_window.parse_args(["--knot-dt", "0.05"]).dt == 0.05  # the option's earlier name
    for garbage in ("abc", "0", "-0.1"):
        with pytest.raises(SystemExit) as exit_info:
            sliding_window.parse_args(["--dt", garbage])
        assert exit_info.value.code == 2
        assert f"argument --dt/--knot-dt: must be 'auto' or a positive number, got '{garbage}'" in capsys.readouterr().err
    # The window is not checked at parse time under auto: the spacing is not known yet.
    assert sliding_window.parse_args(["--window", "0.2"]).window == 0.2


def test_an_automatic_spacing_too_coarse_for_the_window_is_refused_once_chosen(tmp_path, capsys):
    """The simulation gets 0.1 s (k·dt = 0.4 s): a 0.3 s window is refused, naming both figures,
    before any update runs; through the command line that is one error line and exit code 2."""
    argv = ["--quick", "--window", "0.3", "--quiet", "--no-plots", "--out", str(tmp_path)]
    with pytest.raises(ValueError, match=r"--window 0\.3 s is shorter .* k·dt = 4 × 0\.1 s = 0\.4 s") as error:
        sliding_window.main(argv)
    assert "--dt auto chose 0.1 s" in str(error.value) and not (tmp_path / "summary.json").exists()
    assert "updates in" not in capsys.readouterr().out
    assert sliding_window.cli.run_job(sliding_window.main, "train.sliding_window", argv) == 2
    assert "error: --window 0.3 s is shorter" in capsys.readouterr().err


def test_a_fixed_spacing_is_kept_and_written(tmp_path):
    summary = sliding_window.main(
        ["--quick", "--duration", "1", "--iterations", "1", "--dt", "0.05", "--quiet", "--no-plots", "--out", str(tmp_path)]
    )
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["dt"] == summary["dt"] == 0.05 and written["dt_requested"] == 0.05
    assert written["dt_reason"] == "--dt 0.05"
    assert all(u["t0"] == pytest.approx(round(u["t0"] / 0.05) * 0.05, abs=1e-12) for u in written["updates"])


def test_auto_spacing_looks_only_at_the_start_of_the_stream():
    """Slow motion for 12 s, then fast: an online estimator starting on this stream sees only the
    slow part (the first max(window, 10 s)), so --dt auto is the slow part's spacing, not the
    finer one the whole recording would give."""
    t = torch.arange(0, 20 * 200 + 1, dtype=torch.float64) / 200
    g = torch.Generator().manual_seed(0)
    fast = (t > 12).to(torch.float64)
    wave = torch.sin(2 * math.pi * 0.5 * t) + fast * torch.sin(2 * math.pi * 12 * t)
    gyro = wave[:, None].expand(-1, 3) + 0.005 * torch.randn(len(t), 3, generator=g, dtype=torch.float64)
    accel = 5 * wave[:, None].expand(-1, 3) + 0.05 * torch.randn(len(t), 3, generator=g, dtype=torch.float64)
    measurements = {"gyroscope": (t, gyro), "accelerometer": (t, accel)}
    args = sliding_window.parse_args(["--window", "2"])
    dt, reason = sliding_window.knot_spacing(measurements, args)
    first = t <= 10
    assert dt == ts.fitting.suggest_imu_dt(t[first], gyro[first], accel[first], order=4).dt == 0.1
    assert reason.endswith("from the first 10 s of the stream")
    assert ts.fitting.suggest_imu_dt(t, gyro, accel, order=4).dt < 0.03  # what looking ahead would have given
    # A window longer than 10 s is looked at whole.
    _, reason = sliding_window.knot_spacing(measurements, sliding_window.parse_args(["--window", "14"]))
    assert reason.endswith("from the first 14 s of the stream")


def _batch_difference(tmp_path, *extra):
    summary = sliding_window.main(["--quiet", "--no-plots", "--compare-batch", "--out", str(tmp_path), *extra])
    c = summary["batch_comparison"]
    assert c["batch_converged"]
    return c, summary


def test_marginalization_keeps_the_window_on_the_batch_solution(tmp_path):
    """Simulated biased IMU, 4 s: the last window against all data solved at once. Measured: with
    the prior 0.006 deg / 0.11 mm and biases within 0.1 batch std; without it (popped knots
    simply dropped) 0.18 deg / 1.3 mm and the gyroscope bias 5 std off."""
    with_prior, summary = _batch_difference(tmp_path, "--quick", "--biases")
    without, _ = _batch_difference(tmp_path, "--quick", "--biases", "--no-marginalize")
    assert summary["marginalize"] and set(summary["parameters"]) == {"gyro_bias", "accel_bias"}
    assert with_prior["orientation_rms_deg"] < 0.02 and with_prior["position_rms_mm"] < 0.3
    assert all(abs(z) < 0.5 for zs in with_prior["parameters_in_batch_std"].values() for z in zs)
    assert without["orientation_rms_deg"] > 10 * with_prior["orientation_rms_deg"]
    assert without["position_rms_mm"] > 5 * with_prior["position_rms_mm"]
    assert max(abs(z) for z in without["parameters_in_batch_std"]["gyro_bias"]) > 2


def test_real_data_window_with_marginalization_matches_the_batch(tmp_path):
    """3 s of BROAD trial 10 as a stream, biases and the gravity direction (a sphere parameter)
    estimated in the window and carried by the prior."""
    data = str(sliding_window.Path(__file__).resolve().parents[2] / "data" / "broad" / "broad_10_slow_translation_A_30s.csv")
    # At the 0.1 s the bounds below were measured at: on these 3 s --dt auto takes 15.5 ms (133
    # knots per window instead of 24), where the window's accelerometer bias is 0.58 batch std off.
    c, summary = _batch_difference(tmp_path, "--data", data, "--duration", "3", "--iterations", "10", "--dt", "0.1")
    assert set(summary["parameters"]) == {"gyro_bias", "accel_bias", "gravity"}
    assert abs(sum(v * v for v in summary["parameters"]["gravity"]) ** 0.5 - 9.81) < 1e-9
    assert c["orientation_rms_deg"] < 0.01 and c["position_rms_mm"] < 0.05
    assert all(abs(z) < 0.3 for zs in c["parameters_in_batch_std"].values() for z in zs)
