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
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"final_error={summary['final_error']:.6g}"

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
    with pytest.raises(SystemExit):
        sliding_window.parse_args(["--window", "0.2"])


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
    c, summary = _batch_difference(tmp_path, "--data", data, "--duration", "3", "--iterations", "10")
    assert set(summary["parameters"]) == {"gyro_bias", "accel_bias", "gravity"}
    assert abs(sum(v * v for v in summary["parameters"]["gravity"]) ** 0.5 - 9.81) < 1e-9
    assert c["orientation_rms_deg"] < 0.01 and c["position_rms_mm"] < 0.05
    assert all(abs(z) < 0.3 for zs in c["parameters_in_batch_std"].values() for z in zs)
