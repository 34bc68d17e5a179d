"""ts.detection.detect_target on EuRoC's real frames of Kalibr's AprilGrid, and on a rendered
checkerboard whose corners are known exactly.

The oracles are independent of the detector: the published intrinsics of each camera (a fit of
a rigid plane through them must leave sub-pixel residuals), the corner file of the recording
(detected by Kalibr: its tags' corner winding), and the homography that rendered the board."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

cv2 = pytest.importorskip("cv2")

import torchspline as ts  # noqa: E402

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "euroc_imu_april"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason=f"the shared EuRoC files are not at {SHARED}")

STAMP = "1403709395937837056"
# EuRoC's published intrinsics (pinhole fx fy cx cy, radtan k1 k2 p1 p2).
INTRINSICS = {
    "cam0": [458.654, 457.296, 367.215, 248.375, -0.28340811, 0.07395907, 0.00019359, 1.76187114e-05],
    "cam1": [457.587, 456.134, 379.999, 255.238, -0.28368365, 0.07451284, -0.00010473, -3.55590700e-05],
}


@pytest.fixture(scope="module")
def target():
    if not SHARED.is_dir():
        pytest.skip(f"the shared EuRoC files are not at {SHARED}")
    return ts.io.read_target_yaml(SHARED / "target.yaml")


@pytest.fixture(scope="module")
def frames(target):
    images = {cam: cv2.imread(str(SHARED / f"{cam}_{STAMP}.png"), cv2.IMREAD_UNCHANGED) for cam in INTRINSICS}
    return {cam: (image, ts.detection.detect_target(image, target)) for cam, image in images.items()}


def _pose(target, pixels, cam):
    return ts.targets.target_pose(target, pixels, torch.tensor(INTRINSICS[cam], dtype=torch.float64))


@needs_shared
@pytest.mark.parametrize("cam", sorted(INTRINSICS))
def test_all_tags_and_a_rigid_plane_fits_them(target, frames, cam):
    image, pixels = frames[cam]
    assert image.shape == (480, 752) and image.dtype == np.uint8
    assert pixels.shape == (144, 2) and pixels.dtype == torch.float64
    seen = torch.isfinite(pixels).all(-1)
    assert int(seen.reshape(36, 4).any(-1).sum()) == 36
    assert int(seen.sum()) >= 140
    fit = _pose(target, pixels, cam)
    # Kalibr's detections of the same rig fit at ~0.32 px per coordinate.
    assert float(fit.rms) <= 0.3
    # The target in front of the camera, and tag 0's corner 0 at the target's origin: the pose
    # maps the origin onto the detected corner 0 (to the fit's residual).
    assert float(fit.pose[2, 3]) > 0.5
    model = ts.cameras.camera_model("pinhole-radtan")
    origin = model.project(fit.pose[:3, 3], torch.tensor(INTRINSICS[cam], dtype=torch.float64))
    assert float((origin - pixels[0]).norm()) < 1.0


@needs_shared
@pytest.mark.parametrize("cam", sorted(INTRINSICS))
def test_a_wrong_ordering_would_not_fit(target, frames, cam):
    _, pixels = frames[cam]
    tags = pixels.reshape(36, 4, 2)
    wrong = {
        "reversed winding": tags[:, [0, 3, 2, 1]],
        "rotated by a corner": tags[:, [1, 2, 3, 0]],
        # Kalibr's own numbering: row-major over the 12 × 12 corner grid.
        "Kalibr's corner-grid numbering": _kalibr_corner_grid_order(tags),
    }
    for name, order in wrong.items():
        fit = _pose(target, order.reshape(-1, 2), cam)
        assert float(fit.rms) > 5.0, name


def _kalibr_corner_grid_order(tags):
    """The same corners numbered row-major over the 2·rows × 2·cols corner grid (Kalibr's ids)."""
    grid = torch.empty(12, 12, 2, dtype=tags.dtype)
    for tag in range(36):
        r, c = divmod(tag, 6)
        grid[2 * r, 2 * c], grid[2 * r, 2 * c + 1] = tags[tag, 0], tags[tag, 1]
        grid[2 * r + 1, 2 * c + 1], grid[2 * r + 1, 2 * c] = tags[tag, 2], tags[tag, 3]
    return grid.reshape(36, 4, 2)


@needs_shared
@pytest.mark.parametrize("cam", sorted(INTRINSICS))
def test_corner_winding_agrees_with_the_corner_file(target, frames, cam):
    # The corner file (Kalibr's detections of another stretch of the recording): in every tag,
    # corner 0 → 1 → 3 turn one way in the image; the detector's tags must turn the same way.
    seen = ts.io.read_corners(SHARED / "cam1_corners.csv.gz", target).pixels.reshape(-1, 36, 4, 2)
    a, b = seen[:, :, 1] - seen[:, :, 0], seen[:, :, 3] - seen[:, :, 0]
    turn = (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]).flatten()
    turn = turn[torch.isfinite(turn)]
    assert len(turn) > 10_000
    signs = [float(torch.sign(turn).unique().item())]  # one winding over the whole recording
    _, pixels = frames[cam]
    uv = pixels.reshape(36, 4, 2).numpy()
    a, b = uv[:, 1] - uv[:, 0], uv[:, 3] - uv[:, 0]
    assert set(np.sign(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])) == {signs[0]}


@needs_shared
def test_no_target_gives_nothing(target, frames):
    image, _ = frames["cam0"]
    # The wall and the floor left of the board (which starts beyond u = 210), and noise.
    assert torch.isnan(ts.detection.detect_target(image[:, :200].copy(), target)).all()
    rng = np.random.default_rng(1)
    for blur in (1.0, 2.0, 3.0):
        noise = cv2.GaussianBlur((rng.random((480, 752)) * 255).astype(np.uint8), (0, 0), blur)
        assert torch.isnan(ts.detection.detect_target(cv2.equalizeHist(noise), target)).all()


@needs_shared
def test_sixteen_bit_and_colour_give_the_same_corners(target, frames):
    image, pixels = frames["cam1"]
    wide = image.astype(np.uint16) * 257
    colour = np.repeat(image[:, :, None], 3, axis=2)
    rgba = np.concatenate((colour, np.full_like(image[:, :, None], 255)), axis=2)
    for other in (wide, colour, rgba, torch.from_numpy(colour)):
        again = ts.detection.detect_target(other, target)
        assert torch.equal(torch.isnan(again), torch.isnan(pixels))
        assert float((again - pixels).nan_to_num(0.0).abs().max()) < 0.01
    # The colour order matters once the channels differ: the frame in the red channel alone is the
    # same grey frame scaled by the luma weight of red (0.299) read as RGB, of blue (0.114) as BGR.
    red = np.zeros_like(colour)
    red[:, :, 0] = image
    weights = {}
    for channels in ("rgb", "bgr"):
        gray8, _ = ts.detection._grayscale(cv2, red, channels)
        weights[channels] = float(gray8.astype(np.float64).sum() / image.astype(np.float64).sum())
    assert abs(weights["rgb"] - 0.299) < 0.01 and abs(weights["bgr"] - 0.114) < 0.01, weights
    with pytest.raises(ValueError, match="channels must be 'rgb' or 'bgr'"):
        ts.detection.detect_target(colour, target, channels="hsv")


def _render_checkerboard(rows, cols, angle_deg):
    """A checkerboard of rows × cols inner corners warped into a 752 × 480 image, and the pixels
    (rows·cols, 2) of its inner corners in the target's order (x right, y up on the printed
    board; the square between corners (0, 0) and (1, 1) black). Rendered 4× larger and averaged
    down, so that the edges are anti-aliased."""
    scale, square, margin = 4, 40, 60
    width, height = (cols + 1) * square + 2 * margin, (rows + 1) * square + 2 * margin
    u0, v0 = margin + square, height - margin - square  # inner corner (0, 0), y up
    # Pixel areas (corner-origin coordinates: pixel k spans [k, k + 1]).
    u = (np.arange(width * scale) + 0.5) / scale
    v = (np.arange(height * scale) + 0.5) / scale
    a = np.floor((u[None, :] - u0) / square)
    b = np.floor((v0 - v[:, None]) / square)
    board = (a >= -1) & (a <= cols - 1) & (b >= -1) & (b <= rows - 1)
    black = board & ((a + b) % 2 == 0)
    flat = np.where(black, 20.0, 230.0).astype(np.float32)
    i, j = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    corners = np.stack((u0 + j * square, v0 - i * square), -1).reshape(-1, 2).astype(np.float64)
    # A perspective view: rotate about the board's centre in the image, tilt, place.
    t = np.radians(angle_deg)
    R = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    tilt = np.array([[1.0, 0.05, 0], [0.02, 0.95, 0], [2e-4, 1e-4, 1]])
    centre = np.array([[1, 0, -width / 2], [0, 1, -height / 2], [0, 0, 1]])
    place = np.array([[0.9, 0, 376], [0, 0.9, 240], [0, 0, 1]])
    H = place @ tilt @ R @ centre  # board (corner-origin px) → image (corner-origin px)
    # warpPerspective maps pixel indices (centre origin): index k of the 4× image is at the
    # corner-origin coordinate (k + ½) / 4.
    to_index = np.array([[scale, 0, -0.5], [0, scale, -0.5], [0, 0, 1]])
    warped = cv2.warpPerspective(
        flat, to_index @ H @ np.linalg.inv(to_index), (752 * scale, 480 * scale), flags=cv2.INTER_LINEAR, borderValue=200.0
    )
    image = cv2.resize(warped, (752, 480), interpolation=cv2.INTER_AREA)
    projected = np.c_[corners, np.ones(len(corners))] @ H.T
    truth = projected[:, :2] / projected[:, 2:] - 0.5  # torchspline's pixel centres
    return image.round().astype(np.uint8), torch.from_numpy(truth)


@pytest.mark.parametrize("angle", [0.0, 10.0, 90.0, 170.0, 180.0, -100.0])
def test_checkerboard_corners_in_order(angle):
    rows, cols = 6, 9  # rows + cols odd: the colours tell the board's two ends apart
    image, truth = _render_checkerboard(rows, cols, angle)
    target = ts.targets.CalibrationTarget.checkerboard(rows, cols, 0.04)
    pixels = ts.detection.detect_target(image, target)
    assert torch.isfinite(pixels).all()
    assert float((pixels - truth).norm(dim=-1).max()) < 0.15


def test_errors():
    target = ts.targets.CalibrationTarget.checkerboard(3, 4, 0.04)
    with pytest.raises(ValueError, match="float32"):
        ts.detection.detect_target(np.zeros((480, 752), np.float32), target)
    with pytest.raises(ValueError, match="layout 'circlegrid'"):
        ts.detection.detect_target(
            np.zeros((480, 752), np.uint8), ts.targets.CalibrationTarget(target.points, "circlegrid", 3, 4)
        )
    assert issubclass(ts.detection.DetectorUnavailable, ImportError)
