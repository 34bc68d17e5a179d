"""The camera–IMU session (torchspline.calibration.camera_imu) on simulated rigs: one camera and a
stereo pair, the start from the corners alone, the ends of the grid, bad input."""

from __future__ import annotations

import math

import pytest
import torch

import torchspline as ts
from torchspline.calibration import Camera, CameraImuCalibration, CameraImuOptions, Imu
from train import camera_simulation

F64 = torch.float64
# cam1 of a stereo pair, seen from cam0: 11 cm to the right, turned by a few mrad (EuRoC-like).
T_C0_C1 = ts.se3.from_rotation_translation(
    ts.so3.exp(torch.tensor([0.004, -0.006, 0.003], dtype=F64)), torch.tensor([0.110, 0.0004, -0.0008], dtype=F64)
)


def _rig(seed: int = 0, duration: float = 6.0, stereo: bool = False):
    """A simulated global-shutter rig (and the recording); with ``stereo`` a second camera at
    T_C0_C1 from the first, rendered from the same trajectory with its own noise."""
    truth = camera_simulation.CameraImuTruth(line_delay=0.0)
    rec = camera_simulation.simulate(seed, duration, truth=truth)
    imu = Imu(rec.imu_times, rec.gyro, rec.accel)
    stamps = torch.round(rec.frame_times * 1e9).to(torch.int64)
    size = (camera_simulation.WIDTH, camera_simulation.HEIGHT)
    cameras = [Camera(truth.intrinsics, size, ts.targets.TargetObservations(rec.target, stamps, rec.pixels), name="cam0")]
    if stereo:
        T_bc0 = ts.se3.from_rotation_translation(truth.rotation, truth.translation)
        g = torch.Generator().manual_seed(100 + seed)
        pixels, _ = camera_simulation.render(
            rec.spline, rec.frame_times, rec.target, T_bc0 @ T_C0_C1, truth.intrinsics, truth.time_offset, 0.0, rec.noise, g
        )
        cameras.append(Camera(truth.intrinsics, size, ts.targets.TargetObservations(rec.target, stamps, pixels), name="cam1"))
    return imu, cameras, rec


def _angle(R: torch.Tensor) -> float:
    return float(ts.so3.log(R).norm())


def test_a_stereo_pair_from_the_corners_alone(tmp_path):
    """Two cameras, no extrinsic guess: cam0 → cam1 within 2 mrad and 2 mm (measured 0.09 mrad,
    0.09 mm on this 6 s rig), each camera's extrinsic and τ near the truth, and the camchain written
    says the same (T_cn_cnm1 = the estimated cam0 → cam1)."""
    imu, cameras, rec = _rig(stereo=True)
    result = CameraImuCalibration(imu, cameras, CameraImuOptions(dt=0.1)).run()
    assert result.solver.converged
    T_bc0, T_bc1 = (result.T_bc(c) for c in cameras)
    T_c0_c1 = ts.se3.inverse(T_bc0) @ T_bc1
    assert _angle(T_c0_c1[:3, :3].T @ T_C0_C1[:3, :3]) < 2e-3
    assert float((T_c0_c1[:3, 3] - T_C0_C1[:3, 3]).norm()) < 2e-3
    truth, std = rec.truth, result.std["cam0"]
    # Each camera's own extrinsic is known less well than the pair (6 s of data): within 4 std.
    assert _angle(T_bc0[:3, :3].T @ truth.rotation) < 4 * math.hypot(*std["rotation_rad"])
    assert float((T_bc0[:3, 3] - truth.translation).norm()) < 4 * math.hypot(*std["translation_m"])
    for camera in result.cameras:
        assert abs(camera.timeshift_cam_imu - truth.time_offset) < 2e-4
    assert set(result.std) == {"cam0", "cam1", "imu"} and all(
        s is not None and 0 < s < 1e-2 for s in result.std["cam1"]["rotation_rad"]
    )
    path = ts.io.write_camchain(tmp_path / "camchain-imucam.yaml", result.cameras)
    back = ts.io.read_camchain(path)
    assert [c.name for c in back] == ["cam0", "cam1"]
    # Kalibr's T_cn_cnm1 maps cam0 coordinates into cam1: T_c1_c0 = T_c0_c1⁻¹.
    torch.testing.assert_close(back[1].extra["T_cn_cnm1"], ts.se3.inverse(T_c0_c1), atol=1e-9, rtol=0)
    for written, estimated in zip(back, result.cameras):
        torch.testing.assert_close(written.T_cam_imu, estimated.T_cam_imu, atol=1e-12, rtol=0)


def test_the_start_is_far_and_the_fit_finds_the_truth():
    """From the corners and the IMU alone: R_BC from the rates within a few degrees, p_BC zero
    (the truth is 8 cm away), gravity from the accelerometer's mean; the fit ends within a few std."""
    imu, cameras, rec = _rig(seed=3)
    session = CameraImuCalibration(imu, cameras, CameraImuOptions(dt=0.1))
    initial = session.initialize()
    start_error = _angle(initial.rotations[0].T @ rec.truth.rotation)
    assert 1e-3 < start_error < math.radians(5)
    assert float(initial.translations[0].norm()) == 0
    g = initial.gravity
    assert float(torch.arccos(g @ rec.truth.gravity / (g.norm() * rec.truth.gravity.norm()))) < 0.1
    session.build_problem()
    result = session.solve()
    truth, p, std = rec.truth.as_dict("cam0"), result.parameters, result.solver.std
    for name in ("cam0_rotation", "cam0_translation", "cam0_time_offset", "gyro_bias", "accel_bias"):
        error = result.problem.spaces[name].local(truth[name], p[name])
        assert bool((error.abs() < 5 * std[name]).all()), (name, (error / std[name]).tolist())


def test_the_grid_spans_every_frame_with_a_margin_and_its_ends_are_determined():
    """The spline covers the first and last frames ± the margin (a τ step cannot leave it); the
    knots that only the margins feel are held by the end prior, so no knot is undetermined and
    every std is finite; without it the solver reports them."""
    imu, cameras, _ = _rig(duration=4.0)
    options = CameraImuOptions(dt=0.1, margin=0.05)
    result = CameraImuCalibration(imu, cameras, options).run()
    spline, frames = result.problem.spline, result.session.initial.frames[0]
    assert spline.t0 == pytest.approx(float(frames.residual_times[0]) - 0.05)
    assert spline.t_max == pytest.approx(float(frames.residual_times[-1]) + 0.05)
    assert not result.solver.undetermined_knots
    assert all(math.isfinite(float(v)) for sd in result.solver.std.values() for v in sd)
    names = [res.name for res in result.problem.residuals]
    assert "end prior (start)" in names and "end prior (end)" in names


def test_a_camera_with_a_given_extrinsic_starts_there():
    imu, cameras, rec = _rig(duration=4.0)
    T_cam_imu = ts.se3.inverse(ts.se3.from_rotation_translation(rec.truth.rotation, rec.truth.translation))
    from dataclasses import replace

    session = CameraImuCalibration(imu, [replace(cameras[0], T_cam_imu=T_cam_imu)], CameraImuOptions(dt=0.1))
    initial = session.initialize()
    torch.testing.assert_close(initial.rotations[0], rec.truth.rotation)
    torch.testing.assert_close(initial.translations[0], rec.truth.translation)


def test_bad_rigs_are_refused_with_what_is_wrong():
    imu, cameras, _ = _rig(duration=3.0)
    late = ts.targets.TargetObservations(
        cameras[0].observations.target,
        cameras[0].observations.stamps_ns + 10**12,
        cameras[0].observations.pixels,
        source="late.csv",
    )
    with pytest.raises(ValueError, match=r"cam0 \(late.csv\): the IMU and camera clocks do not overlap: the frames span 1000"):
        CameraImuCalibration(imu, [cameras[0].with_observations(late)]).initialize()
    few = cameras[0].observations.select(torch.arange(2))
    with pytest.raises(ValueError, match=r"only 2 frames see at least 12 corners .* too few to calibrate"):
        CameraImuCalibration(imu, [cameras[0].with_observations(few)]).initialize()
    with pytest.raises(ValueError, match="camera names must differ"):
        CameraImuCalibration(imu, [cameras[0], cameras[0]])
    with pytest.raises(ValueError, match="no target observations"):
        CameraImuCalibration(imu, [Camera(cameras[0].intrinsics, (752, 480))])
    with pytest.raises(ValueError, match="dt must be 'auto' or a positive number"):
        CameraImuOptions(dt=-1.0)
    with pytest.raises(ValueError, match="robust must be"):
        CameraImuOptions(robust="l1")


def test_biases_that_drift_follow_a_bias_spline():
    """A gyroscope bias that drifts by ±5 mrad/s over 8 s: constant biases leave it in the
    residuals; a bias spline (1 s knots) with the random-walk prior follows it (its error a third
    of the drift's) and the extrinsic improves. Without random walks the option says what it needs."""
    imu, cameras, rec = _rig(seed=2, duration=8.0)
    drift = 0.005 * torch.stack([torch.sin(2 * math.pi * rec.imu_times / 8 + phase) for phase in (0.0, 1.0, 2.0)], 1)
    drifting = Imu(imu.times, imu.gyro + drift, imu.accel)
    errors = {}
    for label, options in (
        ("constant", CameraImuOptions(dt=0.1)),
        ("spline", CameraImuOptions(dt=0.1, bias_dt=1.0, gyro_random_walk=1e-2, accel_random_walk=1e-1)),
    ):
        result = CameraImuCalibration(drifting, cameras, options).run()
        true_bias = rec.truth.gyro_bias + drift
        bias_error = result.bias("gyro_bias", imu.times) - true_bias
        errors[label] = (
            float(bias_error.square().mean().sqrt()),
            float((result.parameters["cam0_translation"] - rec.truth.translation).norm()),
        )
    # Measured: bias RMS error 3.6 mrad/s constant (the drift's own RMS), 1.1 mrad/s with the spline;
    # camera translation error 2.8 mm and 1.5 mm.
    assert errors["spline"][0] < 0.4 * errors["constant"][0], errors
    assert errors["spline"][1] < errors["constant"][1], errors
    summary = result.summary()
    assert len(summary["bias_spline"]["gyro_knots"]) == result.session.bias_grid.num_knots
    assert len(summary["gyro_bias"]) == 3
    with pytest.raises(ValueError, match="need the random walks of the biases"):
        CameraImuCalibration(drifting, cameras, CameraImuOptions(dt=0.1, bias_dt=1.0)).run()


def test_the_systematic_range_refits_from_the_result():
    """systematic_range: the intrinsics freed and half the knot spacing, each refit started from the
    result. On a simulated rig whose model is right both move the extrinsic little (measured: the
    intrinsics 0.36 mrad / 1.1 mm, half the spacing 0.008 mrad / 0.03 mm) and the freed intrinsics
    land near the truth (within 0.5 px here)."""
    imu, cameras, rec = _rig(seed=1, duration=5.0)
    result = CameraImuCalibration(imu, cameras, CameraImuOptions(dt=0.1)).run()
    out = result.systematic_range()
    assert set(out) == {"intrinsics", "half_dt"} and result.systematic is out
    assert out["half_dt"]["dt"] == pytest.approx(result.problem.spline.dt / 2)
    for entry in out.values():
        d = entry["difference"]["cam0"]
        assert 0 < d["rotation_rad"] < 2e-3 and 0 < d["translation_m"] < 3e-3 and abs(d["timeshift_s"]) < 2e-4
    intrinsics = torch.tensor(out["intrinsics"]["intrinsics"]["cam0"], dtype=F64)
    assert float((intrinsics[:4] - rec.truth.intrinsics[:4]).abs().max()) < 3.0  # px
    assert "systematic" in result.summary()
    with pytest.raises(ValueError, match="unknown variant"):
        result.systematic_range(("quarter_dt",))
