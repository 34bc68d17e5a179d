"""torchspline.targets: target layouts, the homography, and the camera pose from one image."""

from __future__ import annotations

import pytest
import torch

import torchspline as ts

F64 = torch.float64
K_RADTAN = torch.tensor([460.0, 455.0, 367.0, 248.0, -0.28, 0.07, 2e-4, 1.8e-5], dtype=F64)
K_EQUI = torch.tensor([190.0, 190.5, 254.9, 256.9, 0.0034, 0.0007, -0.0021, 0.0002], dtype=F64)


def test_layouts():
    board = ts.targets.CalibrationTarget.checkerboard(3, 4, 0.05)
    assert (
        len(board) == 12
        and board.points[5].tolist() == [0.05, 0.05, 0.0]
        and board.points[-1].tolist() == pytest.approx([0.15, 0.1, 0.0])
    )
    grid = ts.targets.CalibrationTarget.aprilgrid(6, 6, 0.088, 0.3)  # Kalibr's default AprilGrid
    assert len(grid) == 144
    assert grid.points[4].tolist() == pytest.approx([0.088 * 1.3, 0.0, 0.0])  # the second tag's origin corner
    assert grid.points[2].tolist() == pytest.approx([0.088, 0.088, 0.0])  # the first tag's far corner
    assert grid.center().tolist() == pytest.approx([0.5 * (5 * 0.1144 + 0.088)] * 2 + [0.0])
    with pytest.raises(ValueError, match="size must be positive"):
        ts.targets.CalibrationTarget.checkerboard(3, 4, 0.0)
    with pytest.raises(ValueError, match="whole rows"):
        ts.targets.CalibrationTarget.aprilgrid(0, 4, 0.1)


def test_homography_is_recovered():
    H = torch.tensor([[1.2, 0.1, 3.0], [-0.2, 0.9, -1.0], [1e-3, 2e-3, 1.0]], dtype=F64)
    x = torch.rand(20, 2, generator=torch.Generator().manual_seed(0), dtype=F64) * 4
    y = torch.cat((x, torch.ones(20, 1, dtype=F64)), 1) @ H.T
    y = y[:, :2] / y[:, 2:]
    assert torch.allclose(ts.targets.homography(x, y), H, atol=1e-10)
    with pytest.raises(ValueError, match="N ≥ 4"):
        ts.targets.homography(x[:3], y[:3])
    line = torch.stack((torch.arange(4, dtype=F64), 2 * torch.arange(4, dtype=F64)), 1)  # 4 points on a line
    with pytest.raises(ValueError, match="do not determine a homography"):
        ts.targets.homography(line, y[:4])


def _view(camera, K, noise=0.0, seed=0):
    target = ts.targets.CalibrationTarget.aprilgrid(6, 6, 0.088)
    T_ct = ts.se3.from_rotation_translation(
        ts.so3.exp(torch.tensor([2.8, 0.3, -0.2], dtype=F64)), torch.tensor([-0.3, -0.25, 1.1], dtype=F64)
    )
    X_C = target.points @ T_ct[:3, :3].T + T_ct[:3, 3]
    pixels = ts.cameras.camera_model(camera).project(X_C, K)
    pixels = pixels + noise * torch.randn(pixels.shape, generator=torch.Generator().manual_seed(seed), dtype=F64)
    return target, T_ct, pixels


@pytest.mark.parametrize(("camera", "K"), [("pinhole-radtan", K_RADTAN), ("equidistant", K_EQUI)])
def test_pose_from_one_image(camera, K):
    target, T_ct, pixels = _view(camera, K)
    assert float(ts.cameras.camera_model(camera).project(target.points @ T_ct[:3, :3].T + T_ct[:3, 3], K)[:, 0].min()) > 0
    exact = ts.targets.target_pose(target, pixels, K, camera)
    assert exact.rms < 1e-8 and torch.allclose(exact.pose, T_ct, atol=1e-9)
    _, _, blurred = _view(camera, K, noise=0.5)
    noisy = ts.targets.target_pose(target, blurred, K, camera)
    # Per coordinate: the pixel noise σ = 0.5 px per axis, less the 6 fitted dof of 2·144 coordinates.
    assert 0.45 < noisy.rms < 0.53
    # The oracle: the returned pose's reprojection, √(mean of Δu² and Δv²) = per-corner RMS / √2.
    T = noisy.pose
    delta = ts.cameras.camera_model(camera).project(target.points @ T[:3, :3].T + T[:3, 3], K) - blurred
    assert float(noisy.rms) == pytest.approx(float(delta.square().mean().sqrt()), rel=1e-12)
    assert float(noisy.rms) == pytest.approx(float(delta.norm(dim=-1).square().mean().sqrt()) / 2**0.5, rel=1e-12)
    angle = float(ts.so3.log(noisy.pose[:3, :3] @ T_ct[:3, :3].T).norm())
    assert angle < 3e-3 and float((noisy.pose[:3, 3] - T_ct[:3, 3]).norm()) < 6e-3  # (the fisheye: 190 px focal length)


def test_pose_of_many_images_at_once():
    """Batched over images, each with its own corners missing: the same poses as one at a time."""
    target, T_ct, pixels = _view("pinhole-radtan", K_RADTAN, noise=0.3)
    views = torch.stack([pixels, pixels.clone(), pixels.clone()])
    views[1, :40] = float("nan")  # the second image sees only part of the grid
    views[2] = ts.cameras.PinholeRadtan().project(
        target.points @ T_ct[:3, :3].T + T_ct[:3, 3] + torch.tensor([0.05, 0, 0.1], dtype=F64), K_RADTAN
    )
    batched = ts.targets.target_pose(target, views, K_RADTAN)
    assert batched.pose.shape == (3, 4, 4) and batched.rms.shape == (3,)
    for i in range(3):
        single = ts.targets.target_pose(target, views[i], K_RADTAN)
        assert torch.allclose(batched.pose[i], single.pose, atol=1e-9), i
    assert float(batched.pose[2, 0, 3] - T_ct[0, 3]) == pytest.approx(0.05, abs=1e-9)


def test_pose_errors():
    target, _, pixels = _view("pinhole-radtan", K_RADTAN)
    with pytest.raises(ValueError, match="planar target"):
        ts.targets.target_pose(target.points + torch.tensor([0, 0, 0.1], dtype=F64), pixels, K_RADTAN)
    pixels[3:] = float("nan")
    with pytest.raises(ValueError, match=r"at least 4 observed corners per image, got 3 \(images \[0\]\)"):
        ts.targets.target_pose(target, pixels, K_RADTAN)
