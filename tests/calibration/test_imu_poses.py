"""The IMU + poses calibration session from Python (torchspline.calibration.imu_poses), on a
short simulated recording with a known calibration (train.imu_simulation)."""

import json
import math

import pytest
import torch

import torchspline as ts
from torchspline.calibration import Imu, ImuNoise, ImuPoseCalibration, ImuPoseOptions, PoseSource
from train import imu_simulation

RATE = 100.0  # Hz
NOISE = imu_simulation.NoiseLevels()


@pytest.fixture(scope="module")
def simulated():
    """4 s of IMU and motion capture with biases, a time offset and a lever arm (no IMU rotation,
    no intrinsics: the options below do not estimate them). The IMU's noise model gives the
    simulated white noise: σ = density · √rate."""
    calibration = imu_simulation.Calibration().ideal(rotation=True, intrinsics=True)
    trial, truth, _ = imu_simulation.simulate_trial(3, duration=4.0, rate=RATE, calibration=calibration)
    noise = ImuNoise(NOISE.gyro / math.sqrt(RATE), NOISE.accel / math.sqrt(RATE), 0.0, 0.0, RATE)
    imu = Imu(trial.time, trial.gyro, trial.accel, noise)
    poses = PoseSource(trial.time, ts.so3.from_quaternion(trial.quaternion), trial.position, name="mocap")
    return imu, poses, truth.as_dict()


@pytest.fixture(scope="module")
def result(simulated):
    imu, poses, _ = simulated
    options = ImuPoseOptions(dt=0.05, orientation_sigma=NOISE.orientation, position_sigma=NOISE.position)
    return ImuPoseCalibration(imu, poses, options).run()


def test_the_session_recovers_the_calibration_within_its_std(simulated, result):
    _, _, truth = simulated
    assert result.converged
    assert set(result.std) == {"gyro_bias", "accel_bias", "gravity", "time_offset", "lever_arm"}
    for name in ("gyro_bias", "accel_bias", "time_offset", "lever_arm"):
        z = (result.parameters[name] - truth[name]) / result.std[name]
        assert float(z.abs().max()) < 4.0, (name, z.tolist())
    # The lever arm (12 mm along z) is resolved, not just bounded by a large std.
    assert float(result.std["lever_arm"].max()) < 0.003
    assert float(result.parameters["time_offset"]) == pytest.approx(-0.0035, abs=5e-4)


def test_the_noise_model_weights_the_imu_blocks(simulated, result):
    assert result.session.sigmas["gyroscope"] == pytest.approx(NOISE.gyro)
    assert result.session.sigmas["accelerometer"] == pytest.approx(NOISE.accel)
    # Weighted with the true σ, each block's RMS per axis is about its σ (the fit absorbs a little).
    stats = result.residual_statistics()
    assert set(stats) == {"orientation", "position", "gyroscope", "accelerometer"}
    gyro = torch.tensor(stats["gyroscope"]["rms_per_axis"])
    assert bool(((gyro > 0.8 * NOISE.gyro) & (gyro < 1.2 * NOISE.gyro)).all()), gyro
    assert stats["accelerometer"]["rows"] == len(result.problem.residuals[3])


def test_summary_is_json_ready(result, tmp_path):
    summary = result.summary()
    text = json.dumps(summary, allow_nan=False)  # no tensors, no NaN
    back = json.loads(text)
    assert back["lever_arm_m"] == result.parameters["lever_arm"].tolist()
    assert set(back["std"]) == set(result.std) and back["dt_requested"] == 0.05
    assert back["correlation"]["variables"][0].startswith("gyro_bias")
    assert {"knot_spacing", "build", "fit", "uncertainty"} <= set(back["timing_s"])


def test_options_are_validated_with_clear_errors():
    with pytest.raises(ValueError, match=r"dt must be 'auto' or a positive number of seconds, got -0\.1"):
        ImuPoseOptions(dt=-0.1)
    with pytest.raises(ValueError, match="dt must be 'auto'"):
        ImuPoseOptions(dt="fast")
    assert ImuPoseOptions(dt="AUTO").dt == "auto"
    with pytest.raises(ValueError, match=r"fix: unknown parameters \['gyro_scale'\]: the parameters are"):
        ImuPoseOptions(fix=("gyro_bias", "gyro_scale"))
    with pytest.raises(ValueError, match="robust must be one of"):
        ImuPoseOptions(robust="tukey")
    with pytest.raises(ValueError, match="gyro_sigma must be a positive number"):
        ImuPoseOptions(gyro_sigma=0.0)


def test_the_session_refuses_what_it_cannot_fit(simulated):
    imu, poses, _ = simulated
    with pytest.raises(ValueError, match="positions only"):
        ImuPoseCalibration(imu, PoseSource(poses.times, None, poses.positions))
    with pytest.raises(TypeError, match="PoseSource"):
        ImuPoseCalibration(imu, (poses.times, poses.rotations, poses.positions))
    with pytest.raises(ValueError, match="does not have"):  # a lever arm held that the model leaves out
        ImuPoseCalibration(imu, poses, ImuPoseOptions(dt=0.05, lever_arm=False, fix=("lever_arm",))).build_problem()
    with pytest.raises(ValueError, match="strictly increasing"):
        PoseSource(poses.times.flip(0), poses.rotations, poses.positions)
