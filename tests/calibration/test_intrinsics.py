"""Camera intrinsics from target observations (torchspline.calibration.intrinsics): simulated
cameras of both models with known intrinsics, the Schur-complement step against a dense solve, the
skipped frames, the first guess, and EuRoC's cam1 against its published calibration."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import pytest
import torch

import torchspline as ts
from tests.calibration.simulation import RESOLUTION, TARGET, TRUTH, observe, poses, simulate
from tests.conftest import single_threaded
from torchspline.calibration import calibrate_intrinsics, initial_intrinsics, reprojection_step

F64 = torch.float64
MODELS = tuple(TRUTH)
SEEDS = range(4)
DATA = Path("/work/shared/data/euroc_imu_april")
# EuRoC's published cam1 calibration (its cam1/sensor.yaml; camchain-cam1.yaml in DATA).
EUROC_CAM1 = torch.tensor([457.587, 456.134, 379.999, 255.238, -0.28368365, 0.07451284, -0.00010473, -3.55590700e-05], dtype=F64)


@pytest.fixture(scope="module", autouse=True)
def _single_thread():
    with single_threaded():
        yield


@functools.cache
def fit(model: str, seed: int):
    observations = simulate(model, frames=30, seed=seed, sigma=0.3)
    return observations, calibrate_intrinsics(observations, model, RESOLUTION)


@pytest.mark.parametrize("model", MODELS)
def test_simulated_intrinsics_are_recovered_within_their_std(model):
    _, result = fit(model, 0)
    assert result.converged, result.termination
    z = (result.intrinsics - TRUTH[model]) / result.std
    assert bool((z.abs() < 4).all()), z.tolist()
    # The fit explains the data down to the simulated noise, 0.3 px per coordinate.
    assert result.reprojection_rms_px == pytest.approx(0.3, rel=0.05)
    assert result.sigma2 == pytest.approx(0.09, rel=0.1)
    assert result.frames_used == 30 and result.frames_skipped == 0
    assert result.residuals.shape == (len(result.residual_frames), 2) == result.pixels.shape
    assert float(result.residuals.square().mean().sqrt()) == pytest.approx(result.reprojection_rms_px)
    assert torch.allclose(result.correlation.diagonal(), torch.ones(8, dtype=F64))
    assert result.frame_rms().shape == (30,)


@pytest.mark.parametrize("model", MODELS)
def test_the_std_is_consistent_with_the_errors_across_seeds(model):
    # 4 seeds × 8 intrinsics: the errors in std units should have an RMS near 1 (a χ² with 32
    # degrees of freedom: 0.75–1.23 at 95 %); a std off by 2× in either direction fails.
    z = torch.stack([(fit(model, s)[1].intrinsics - TRUTH[model]) / fit(model, s)[1].std for s in SEEDS])
    assert 0.6 < float(z.square().mean().sqrt()) < 1.5, z


@pytest.mark.parametrize("model", MODELS)
def test_the_schur_step_equals_a_dense_solve_of_the_same_normal_equations(model):
    # A tiny problem: 3 frames, 10 corners each, intrinsics and poses off the truth, IRLS-like
    # weights, damping. The oracle: the full Jacobian by autograd of the residuals in the
    # parameters [δ_1 … δ_F, δθ] (poses perturbed on the left, T ← Exp(δ) T), dense JᵀWJ, solved.
    generator = torch.Generator().manual_seed(5)
    T = poses(8, generator)
    pixels = observe(model, TRUTH[model], T, 0.3, generator)
    keep = torch.isfinite(pixels).all(-1).sum(-1) >= 10
    T, pixels = T[keep][:3], pixels[keep][:3]
    seen = torch.isfinite(pixels).all(-1)
    for f in range(3):  # 10 corners per frame
        beyond = torch.nonzero(seen[f]).flatten()[10:]
        pixels[f, beyond] = math.nan
    K = TRUTH[model] * (1 + 0.01 * torch.randn(8, generator=generator, dtype=F64))
    T = ts.se3.exp(0.01 * torch.randn(3, 6, generator=generator, dtype=F64)) @ T
    weights = 0.5 + torch.rand(3, len(TARGET), generator=generator, dtype=F64)
    damping = 0.03
    camera = ts.cameras.camera_model(model)
    frame, corner = torch.nonzero(torch.isfinite(pixels).all(-1), as_tuple=True)
    points = TARGET.points.to(F64)

    def residuals(x):
        poses_ = ts.se3.exp(x[:18].reshape(3, 6)) @ T
        X = (poses_[frame, :3, :3] @ points[corner].unsqueeze(-1)).squeeze(-1) + poses_[frame, :3, 3]
        return (camera.project(X, K + x[18:]) - pixels[frame, corner]).reshape(-1)

    x0 = torch.zeros(26, dtype=F64)
    J = torch.autograd.functional.jacobian(residuals, x0)
    w = weights[frame, corner].repeat_interleave(2)
    A = J.T @ (w[:, None] * J)
    g = J.T @ (w * residuals(x0))
    dense = torch.linalg.solve(A + damping * torch.diag(A.diagonal()), -g)
    d_pose, d_K = reprojection_step(points, pixels, K, T, model, damping=damping, weights=weights)
    assert torch.allclose(d_pose.reshape(-1), dense[:18], rtol=1e-7, atol=1e-12)
    assert torch.allclose(d_K, dense[18:], rtol=1e-7, atol=1e-12 * float(dense[18:].abs().max()))


def test_frames_with_too_few_corners_or_no_pose_are_skipped_and_counted():
    observations = simulate("pinhole-radtan", frames=20, seed=7)
    pixels = observations.pixels.clone()
    seen = observations.seen
    few = pixels[3].clone()
    few[torch.nonzero(seen[3]).flatten()[5:]] = math.nan  # 5 corners: below min_corners = 12
    empty = torch.full_like(pixels[0], math.nan)
    # 12 collinear corners (the bottom edge of the first row of tags) with a perfect 0.3 px fit:
    # no homography, so target_pose refuses the view.
    generator = torch.Generator().manual_seed(0)
    T = poses(200, generator)
    full = observe("pinhole-radtan", TRUTH["pinhole-radtan"], T, 0.0, generator)
    row = (TARGET.points[:, 1] == 0).nonzero().flatten()
    whole_row = torch.isfinite(full[:, row]).all(-1).all(-1).nonzero().flatten()[0]
    line = torch.full_like(pixels[0], math.nan)
    line[row] = full[whole_row, row]
    assert len(row) == 12
    extra = torch.stack((few, empty, line))
    stamps = torch.arange(23, dtype=torch.int64) * 50_000_000
    # Frames 0–19 the good ones, 20 with 5 corners, 21 with none, 22 the collinear one.
    observations = ts.targets.TargetObservations(TARGET, stamps, torch.cat((pixels, extra)))
    result = calibrate_intrinsics(observations, "pinhole-radtan", RESOLUTION)
    assert result.skipped == {"too_few_corners": (20, 21), "pose_failed": (22,)}
    assert result.frames_skipped == 3 and result.frames_used == 20
    assert result.frames.tolist() == list(range(20))
    assert set(result.residual_frames.tolist()) == set(range(20))
    z = (result.intrinsics - TRUTH["pinhole-radtan"]) / result.std
    assert bool((z.abs() < 4).all()), z.tolist()


def test_too_few_frames_is_an_error_that_says_how_many():
    observations = simulate("pinhole-radtan", frames=4, seed=1)
    pixels = observations.pixels.clone()
    pixels[1:3] = math.nan
    thin = ts.targets.TargetObservations(TARGET, observations.stamps_ns, pixels)
    with pytest.raises(ValueError, match=r"only 2 of 4 frames see at least 12 corners.*at least 3 frames"):
        calibrate_intrinsics(thin, "pinhole-radtan", RESOLUTION)
    with pytest.raises(ValueError, match="resolution"):
        calibrate_intrinsics(observations, "pinhole-radtan")
    with pytest.raises(ValueError, match="initial must be 8"):
        calibrate_intrinsics(observations, "pinhole-radtan", RESOLUTION, initial=torch.ones(4))
    with pytest.raises(ValueError, match="unknown camera model"):
        calibrate_intrinsics(observations, "pinhole-fisheye", RESOLUTION)


@pytest.mark.parametrize("model", MODELS)
def test_the_initialization_lands_near_the_truth(model):
    # Zhang's closed form on the central corners of distorted pixels: within 4 % in f and 15 px
    # in the principal point (measured: ≤ 2.5 % and ≤ 8 px over these seeds) — close enough for
    # the fit, which starts from it in every test here.
    truth = TRUTH[model]
    for seed in SEEDS:
        K = initial_intrinsics(fit(model, seed)[0], model, RESOLUTION)
        assert bool((K[4:] == 0).all())
        assert bool(((K[:2] - truth[:2]).abs() < 0.04 * truth[:2]).all()), (seed, K[:4].tolist())
        assert bool(((K[2:4] - truth[2:4]).abs() < 15).all()), (seed, K[:4].tolist())


def test_the_initialization_falls_back_to_the_image_centre_when_the_closed_form_is_ill_conditioned():
    # All views with one orientation (only translated): their homographies repeat the same two
    # constraints, so Zhang's five unknowns are not determined, but fx, fy with the principal
    # point fixed (here truly at the image centre, no distortion, no noise) are.
    width, height = RESOLUTION
    truth = torch.tensor([450.0, 440.0, width / 2, height / 2, 0, 0, 0, 0], dtype=F64)
    R = ts.so3.exp(torch.tensor([0.4, -0.3, 0.2], dtype=F64)).expand(6, 3, 3)
    shifts = torch.tensor(
        [[0.0, 0, 1.0], [0.1, 0, 1.1], [-0.1, 0.05, 0.9], [0, -0.1, 1.2], [0.05, 0.1, 1.0], [-0.05, -0.05, 1.3]], dtype=F64
    )
    T = ts.se3.from_rotation_translation(R, shifts - R @ TARGET.center())
    pixels = observe("pinhole-radtan", truth, T, 0.0, torch.Generator().manual_seed(0))
    observations = ts.targets.TargetObservations(TARGET, torch.arange(6, dtype=torch.int64), pixels)
    K = initial_intrinsics(observations, "pinhole-radtan", RESOLUTION)
    assert K.tolist() == pytest.approx(truth.tolist(), rel=1e-6)


def test_a_robust_loss_keeps_outliers_from_biasing_the_fit():
    # 2 % of the corners moved by (+6, +4) px (a one-sided error, as a misdetection pattern):
    # least squares follows them, the Huber loss (scale 1 px) does not.
    observations = simulate("pinhole-radtan", frames=30, seed=2)
    generator = torch.Generator().manual_seed(3)
    pixels = observations.pixels.clone()
    outlier = observations.seen & (torch.rand(observations.seen.shape, generator=generator) < 0.02)
    pixels[outlier] += torch.tensor([6.0, 4.0], dtype=F64)
    bad = ts.targets.TargetObservations(TARGET, observations.stamps_ns, pixels)
    plain = calibrate_intrinsics(bad, "pinhole-radtan", RESOLUTION)
    robust = calibrate_intrinsics(bad, "pinhole-radtan", RESOLUTION, loss=1.0, max_iterations=50)
    assert robust.converged, robust.termination
    z_robust = (robust.intrinsics - TRUTH["pinhole-radtan"]) / robust.std
    z_plain = (plain.intrinsics - TRUTH["pinhole-radtan"]) / robust.std
    assert bool((z_robust.abs() < 4).all()), z_robust.tolist()
    assert float(z_plain.abs().max()) > 2 * float(z_robust.abs().max()), (z_plain.tolist(), z_robust.tolist())


def test_the_result_makes_a_camera():
    observations, result = fit("pinhole-equi", 0)
    camera = result.camera(name="cam1", rostopic="/cam1/image_raw")
    assert camera.model == "pinhole-equi" and camera.name == "cam1" and camera.rostopic == "/cam1/image_raw"
    assert camera.resolution == RESOLUTION and torch.equal(camera.intrinsics, result.intrinsics)
    assert len(camera.observations) == result.frames_used
    assert calibrate_intrinsics(observations, "equidistant", RESOLUTION, max_iterations=1).model == "pinhole-equi"


@pytest.mark.skipif(not (DATA / "cam1_corners.csv.gz").exists(), reason="the EuRoC cam1 corners are not here")
def test_euroc_cam1_matches_the_published_calibration():
    # Every 5th of the 1416 frames (284 frames, 36k corners): 1–2 s.
    target = ts.targets.CalibrationTarget.aprilgrid(6, 6, 0.088, 0.3)
    observations = ts.io.read_corners(DATA / "cam1_corners.csv.gz", target)
    observations = observations.select(torch.arange(0, len(observations), 5))
    result = calibrate_intrinsics(observations, "pinhole-radtan", (752, 480))
    assert result.converged, result.termination
    error = result.intrinsics - EUROC_CAM1
    # Measured: fx +2.7, fy +3.9, cx −7.4, cy −4.3 px (the full recording: +2.8, +3.9, −6.2, −4.7).
    assert bool((error[:2].abs() < 5).all()) and bool((error[2:4].abs() < 8).all()), error[:4].tolist()
    assert abs(float(error[4])) < 0.02  # k1 −0.292 against −0.284
    assert result.reprojection_rms_px <= 0.4  # measured 0.364 (EuRoC's intrinsics with the poses refit: 0.385)
    assert bool((result.std > 0).all()) and bool(torch.isfinite(result.std).all())
