"""The corner detector (torchspline.detection) on rendered AprilGrids (tests/vision/render.py),
where the true corners are known: its accuracy, no wrong tag ids, and a rolling-shutter
camera–IMU calibration from rendered frames end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchspline as ts
from torchspline.calibration import Camera, CameraImuCalibration, CameraImuOptions, Imu
from train import camera_simulation

from . import render

cv2 = pytest.importorskip("cv2")

TARGET = ts.targets.CalibrationTarget.aprilgrid(6, 6, 0.088, 0.3)  # Kalibr's grid of the EuRoC recordings
INTRINSICS = np.array(camera_simulation.INTRINSICS)  # EuRoC cam0, 752 × 480
SIZE = (camera_simulation.WIDTH, camera_simulation.HEIGHT)
# The same lens at half the resolution (376 × 240): pixel centres at integers, so u' = (u + ½)/2 − ½.
HALF = np.concatenate((INTRINSICS[:2] / 2, (INTRINSICS[2:4] + 0.5) / 2 - 0.5, INTRINSICS[4:]))
HALF_SIZE = (SIZE[0] // 2, SIZE[1] // 2)


def _front_view(rng: np.random.Generator, distance=(0.5, 1.1), tilt=0.5, roll=math.pi, offset=0.1) -> np.ndarray:
    """T_CT (4, 4): a camera on the printed (+z) side of the grid, ``distance`` [m] from a point
    up to ``offset`` [m] from its centre that it looks at, tilted by up to ``tilt`` [rad] about
    its x and y axes and turned by up to ``roll`` [rad] about its optical axis."""
    # Looking along −z at the print, upright: camera x along target x, camera y along −y.
    facing = np.diag([1.0, -1.0, -1.0])
    turn = ts.so3.exp(torch.tensor([rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-roll, roll)]))
    R_tc = facing @ turn.double().numpy()
    aim = TARGET.center().numpy() + np.r_[rng.uniform(-offset, offset, 2), 0.0]
    T_tc = np.eye(4)
    T_tc[:3, :3], T_tc[:3, 3] = R_tc, aim - rng.uniform(*distance) * R_tc[:, 2]
    return np.linalg.inv(T_tc)


def _visible_corners(truth: np.ndarray, size, margin: float = 5.0) -> np.ndarray:
    """(N,) bool: the corners of the tags that lie wholly in the image, ``margin`` px inside."""
    u, v = truth[:, 0], truth[:, 1]
    inside = (u >= margin) & (u <= size[0] - 1 - margin) & (v >= margin) & (v <= size[1] - 1 - margin)
    return np.repeat(inside.reshape(-1, 4).all(1), 4)


def test_corners_are_accurate_on_rendered_grids():
    """Ten global-shutter views (0.5–1.1 m, tilted up to 0.5 rad, any roll), blur σ = 0.5 px,
    noise 2 grey levels: every detected corner within 0.1 px RMS per coordinate of the truth
    (measured 0.05 px), and at least 90 % of the corners of the tags wholly in view detected."""
    rng = np.random.default_rng(11)
    errors, visible, found = [], 0, 0
    for _ in range(10):
        pose = _front_view(rng)
        image = render.render(TARGET, pose, INTRINSICS, SIZE, blur_px=0.5, noise=2.0, rng=rng)
        truth = render.true_corners(TARGET, pose, INTRINSICS, SIZE)
        detected = ts.detection.detect_target(image, TARGET).numpy()
        seen = np.isfinite(detected).all(1)
        assert np.isfinite(truth[seen]).all(), "a corner reported outside the image"
        errors.append(detected[seen] - truth[seen])
        inside = _visible_corners(truth, SIZE)
        visible, found = visible + int(inside.sum()), found + int((inside & seen).sum())
    errors = np.concatenate(errors)
    rms = float(np.sqrt(np.mean(errors**2)))
    assert visible > 500  # the views see most of the grid: the figures below mean something
    assert rms <= 0.1, f"corner RMS {rms:.3f} px per coordinate over {len(errors)} corners, worst {np.abs(errors).max():.2f} px"
    assert found >= 0.9 * visible, f"{found} of {visible} visible corners detected"


def _clutter(rng: np.random.Generator, size) -> np.ndarray:
    """A uint8 image (H, W) of random black and white rectangles of tag-like sizes on grey: edges,
    corners and dark quadrilaterals everywhere, but no tag."""
    width, height = size
    image = np.full((height, width), 128.0)
    for _ in range(60):
        w, h = rng.integers(4, 40, 2)
        x, y = rng.integers(0, width - w), rng.integers(0, height - h)
        image[y : y + h, x : x + w] = rng.choice([20.0, 230.0])
    image = cv2.GaussianBlur(image, (0, 0), 0.7) + rng.normal(0, 2.0, image.shape)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def test_no_false_tag_ids_in_a_hundred_images():
    """60 views of the grid from near, far, oblique and partly out of view (376 × 240, blur σ
    0.5–1.5 px): every corner reported lies within 2 px of its true position — a wrong id would
    put it a tag pitch (a tenth of the image) away. 40 images without the grid (noise, a blank
    wall, clutter of dark rectangles, the grid in a mirror — its tags mirrored, which no tag36h11
    code is): no corner at all."""
    rng = np.random.default_rng(12)
    reported = 0
    for k in range(60):
        pose = _front_view(rng, distance=(0.4, 2.5), tilt=1.0, offset=0.4)
        image = render.render(TARGET, pose, HALF, HALF_SIZE, blur_px=rng.uniform(0.5, 1.5), noise=2.0, supersample=2, rng=rng)
        truth = render.true_corners(TARGET, pose, HALF, HALF_SIZE)
        detected = ts.detection.detect_target(image, TARGET).numpy()
        seen = np.isfinite(detected).all(1)
        error = np.linalg.norm(detected[seen] - truth[seen], axis=1)
        assert np.all(error <= 2.0), (
            f"view {k}: corners {np.flatnonzero(seen)[~(error <= 2.0)].tolist()} are not where their ids belong"
        )
        reported += int(seen.sum())
    assert reported > 500  # 685 measured: the views are detectable at all: the check above is not vacuous
    width, height = HALF_SIZE
    negatives = []
    for _ in range(10):
        negatives.append(rng.integers(0, 256, (height, width)).astype(np.uint8))  # noise
        wall = 90 + 60 * np.linspace(0, 1, width)[None, :] + rng.normal(0, 2.0, (height, width))
        negatives.append(np.clip(wall, 0, 255).astype(np.uint8))  # a blank wall, lit unevenly
        negatives.append(_clutter(rng, HALF_SIZE))
        # The grid in a mirror: x → 2·c_x − x about its centre column (a "pose" of determinant −1).
        mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
        mirror[0, 3] = 2 * float(TARGET.center()[0])
        mirrored = _front_view(rng, distance=(0.5, 1.2)) @ mirror
        negatives.append(render.render(TARGET, mirrored, HALF, HALF_SIZE, supersample=2, rng=rng))
    for k, image in enumerate(negatives):
        detected = ts.detection.detect_target(image, TARGET)
        assert not bool(torch.isfinite(detected).any()), (
            f"negative image {k}: {int(torch.isfinite(detected).all(1).sum())} corners"
        )


def test_a_rolling_shutter_calibration_from_rendered_frames():
    """train/camera_simulation's rig (its motion, IMU, extrinsic, τ = 6.2 ms, line delay 30 µs
    per row) for 8 s; each 10 Hz frame rendered row by row, row v from the pose at t + τ + d·v
    (752 × 480, blur σ 0.5 px, noise 2 grey levels), its corners detected, the camera–IMU
    calibration run with a rolling shutter and the true intrinsics: the truth within 2 mrad, 3 mm,
    0.2 ms and 2 µs/row (measured 0.99 mrad, 0.92 mm, 0.035 ms, 0.021 µs/row; the corners 0.053 px
    RMS)."""
    rec = camera_simulation.simulate(0, duration=8.0, camera_rate=10.0)
    truth = rec.truth
    # The simulation's camera looks along its world's +z at the wall, but a printed grid is read
    # from its +z side: the grid's frame T is the simulation's target frame turned by π about x
    # (about the grid's centre row), so that the same corners face the camera: T_WT below.
    T_wt = np.diag([1.0, -1.0, -1.0, 1.0])
    T_wt[1, 3] = 2 * float(rec.target.center()[1])
    T_bc = ts.se3.from_rotation_translation(truth.rotation, truth.translation).numpy()
    K = truth.intrinsics.numpy()

    def pose_of_row(stamp: float):
        def pose(rows: np.ndarray) -> np.ndarray:
            times = torch.from_numpy(stamp + truth.time_offset + truth.line_delay * rows)
            with torch.no_grad():
                T_wb = rec.spline.evaluate(times, derivatives=0).value.numpy()
            return np.linalg.inv(T_wb @ T_bc) @ T_wt  # T_CT = (T_WB T_BC)⁻¹ T_WT

        return pose

    rng = np.random.default_rng(13)
    pixels, errors = [], []
    for stamp in rec.frame_times.tolist():
        image = render.render(TARGET, pose_of_row(stamp), K, SIZE, blur_px=0.5, noise=2.0, supersample=2, rng=rng)
        detected = ts.detection.detect_target(image, TARGET)
        seen = torch.isfinite(detected).all(1).numpy()
        errors.append(detected.numpy()[seen] - render.true_corners(TARGET, pose_of_row(stamp), K, SIZE)[seen])
        pixels.append(detected)
    errors = np.concatenate(errors)
    assert len(errors) > 5000 and float(np.sqrt(np.mean(errors**2))) < 0.1
    stamps = torch.round(rec.frame_times * 1e9).to(torch.int64)
    observations = ts.targets.TargetObservations(TARGET, stamps, torch.stack(pixels))
    camera = Camera(truth.intrinsics, SIZE, observations, name="cam0", rolling_shutter=True)
    result = CameraImuCalibration(Imu(rec.imu_times, rec.gyro, rec.accel), [camera], CameraImuOptions(dt=0.1)).run()
    assert result.solver.converged
    p = result.parameters
    rotation = float(ts.so3.log(p["cam0_rotation"].T @ truth.rotation).norm())
    translation = float((p["cam0_translation"] - truth.translation).norm())
    time_offset = abs(float(p["cam0_time_offset"]) - truth.time_offset)
    line_delay = abs(float(p["cam0_line_delay"]) - truth.line_delay)
    figures = f"{rotation * 1e3:.2f} mrad, {translation * 1e3:.2f} mm, {time_offset * 1e3:.3f} ms, {line_delay * 1e6:.3f} µs/row"
    assert rotation < 2e-3 and translation < 3e-3, figures
    assert time_offset < 2e-4 and line_delay < 2e-6, figures
