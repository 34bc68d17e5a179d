"""The long-recording simulator (train.simulate_imu): the BROAD format round trip, and fit_imu
recovering its truth (random-walk biases, a time offset, a lever arm, mocap noise and dropouts)."""

import json

import pytest

from train import broad, fit_imu, simulate_imu


def test_simulated_recording_is_a_broad_trial_and_fit_imu_recovers_its_truth(tmp_path):
    path = tmp_path / "sim.csv.gz"
    truth = simulate_imu.main(["--duration", "20", "--out", str(path), "--seed", "3"])
    trial = broad.load_trial(path)
    assert len(trial) == truth["rows"] == round(20 * simulate_imu.RATE)
    assert trial.time[1] - trial.time[0] == pytest.approx(1 / simulate_imu.RATE, rel=1e-6)
    assert truth["mocap_dropouts"] == int((~trial.mocap_valid).sum()) and 0.004 < truth["mocap_dropouts"] / len(trial) < 0.03
    assert bool(trial.mocap_valid[[0, -1]].all()) and bool(trial.imu_valid.all())
    written = json.loads(simulate_imu.truth_path(path).read_text())
    assert written["calibration"]["lever_arm"] == truth["calibration"]["lever_arm"]

    summary = fit_imu.main(
        [
            "--data",
            str(path),
            "--truth",
            str(simulate_imu.truth_path(path)),
            "--out",
            str(tmp_path / "fit"),
            "--quiet",
            "--no-plots",
        ]
    )
    assert summary["converged"]
    z = summary["simulation"]["z"]
    assert set(z) == {"gyro_bias", "accel_bias", "gravity", "time_offset", "lever_arm"}
    assert max(abs(v) for zs in z.values() for v in zs) < 4, z
    assert summary["position_rms_m"] < 1.5 * 3**0.5 * truth["noise"]["position"]  # the fit is at the noise level
