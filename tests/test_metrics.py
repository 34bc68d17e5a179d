"""torchspline.metrics against evo's own APE / RPE on the same poses, and against closed forms."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from evo.core import metrics as evo_metrics  # a test dependency (pyproject [test]): the reference numbers
from evo.core import trajectory as evo_trajectory

import torchspline as ts

RELATIONS = {
    "translation": evo_metrics.PoseRelation.translation_part,
    "rotation_angle": evo_metrics.PoseRelation.rotation_angle_rad,
    "rotation_angle_deg": evo_metrics.PoseRelation.rotation_angle_deg,
    "rotation_part": evo_metrics.PoseRelation.rotation_part,
    "full": evo_metrics.PoseRelation.full_transformation,
    "point_distance": evo_metrics.PoseRelation.point_distance,
}
F64 = torch.float64


def _trajectories(M=150, seed=0):
    """A reference random walk and an estimate = (a rigid motion) · reference · (small noise), its
    positions scaled by 1.7: every alignment has something to correct."""
    g = torch.Generator().manual_seed(seed)
    reference = ts.se3.exp(torch.cumsum(0.1 * torch.randn(M, 6, generator=g, dtype=F64), 0))
    noise = ts.se3.exp(0.01 * torch.randn(M, 6, generator=g, dtype=F64))
    T = ts.se3.exp(torch.tensor([0.3, -0.2, 0.5, 0.4, 0.1, -0.3], dtype=F64))
    estimate = T @ reference @ noise
    estimate[:, :3, 3] *= 1.7
    return reference, estimate


def _evo_aligned(reference, estimate, alignment):
    ref = evo_trajectory.PosePath3D(poses_se3=[p.numpy() for p in reference])
    est = evo_trajectory.PosePath3D(poses_se3=[p.numpy() for p in estimate])
    if alignment == "se3":
        est.align(ref)
    elif alignment == "sim3":
        est.align(ref, correct_scale=True)
    elif alignment == "scale":
        est.align(ref, correct_only_scale=True)
    elif alignment == "origin":
        est.align_origin(ref)
    return ref, est


def _assert_statistics_agree(ours: ts.metrics.PoseError, theirs, what):
    stats = theirs.get_all_statistics()
    assert set(stats) == set(ours.statistics.as_dict())
    for key, value in ours.statistics.as_dict().items():
        # ≤ 1e-9 relative; an error that is zero in exact arithmetic (the first pose after an
        # origin alignment) is ~1e-16 in both, so it is compared absolutely.
        assert value == pytest.approx(stats[key], rel=1e-9, abs=1e-13), (what, key, value, stats[key])
    np.testing.assert_allclose(ours.errors.numpy(), theirs.error, rtol=1e-9, atol=1e-13)


@pytest.mark.parametrize("alignment", [None, "se3", "sim3", "scale", "origin"])
@pytest.mark.parametrize("relation", [r for r in RELATIONS if r != "point_distance"])
def test_ape_agrees_with_evo(alignment, relation):
    reference, estimate = _trajectories()
    ref, est = _evo_aligned(reference, estimate, alignment)
    theirs = evo_metrics.APE(RELATIONS[relation])
    theirs.process_data((ref, est))
    ours = ts.metrics.ape(reference, estimate, relation=relation, alignment=alignment)
    _assert_statistics_agree(ours, theirs, (alignment, relation))


@pytest.mark.parametrize("alignment", [None, "sim3"])
@pytest.mark.parametrize("relation", ["translation", "rotation_angle", "full", "point_distance"])
@pytest.mark.parametrize(
    ("delta", "unit", "all_pairs"),
    [(1, "frames", False), (5, "frames", False), (5, "frames", True), (0.5, "meters", False), (0.5, "meters", True)],
)
def test_rpe_agrees_with_evo(alignment, relation, delta, unit, all_pairs):
    reference, estimate = _trajectories()
    ref, est = _evo_aligned(reference, estimate, alignment)
    evo_unit = evo_metrics.Unit.frames if unit == "frames" else evo_metrics.Unit.meters
    theirs = evo_metrics.RPE(RELATIONS[relation], delta=delta, delta_unit=evo_unit, all_pairs=all_pairs)
    theirs.process_data((ref, copy.deepcopy(est)))
    ours = ts.metrics.rpe(
        reference, estimate, delta=delta, unit=unit, relation=relation, all_pairs=all_pairs, alignment=alignment
    )
    assert [int(j) for j in ours.pairs[:, 1]] == theirs.delta_ids
    _assert_statistics_agree(ours, theirs, (alignment, relation, delta, unit, all_pairs))


def test_umeyama_recovers_a_known_similarity():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(40, 3, generator=g, dtype=F64)
    R = ts.so3.exp(torch.tensor([0.4, -1.1, 0.7], dtype=F64))
    t = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    y = 2.5 * x @ R.T + t
    a = ts.metrics.umeyama(x, y, with_scale=True)
    assert torch.allclose(a.rotation, R, atol=1e-12) and torch.allclose(a.translation, t, atol=1e-12)
    assert a.scale == pytest.approx(2.5, rel=1e-12)
    rigid = ts.metrics.umeyama(x, x @ R.T + t)
    assert rigid.scale == 1.0 and torch.allclose(rigid.rotation, R, atol=1e-12)
    # A reflection is not a rotation: the mirrored set gets the best proper rotation.
    assert float(torch.linalg.det(ts.metrics.umeyama(x, -x).rotation)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="degenerate"):
        ts.metrics.umeyama(x[:, :1] * torch.ones(1, 3, dtype=F64), y)


def test_statistics_closed_form_and_errors():
    s = ts.metrics.ErrorStatistics.of(torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=F64))
    assert (s.rmse, s.mean, s.median, s.min, s.max, s.sse) == (math.sqrt(7.5), 2.5, 2.5, 1.0, 4.0, 30.0)
    assert s.std == pytest.approx(math.sqrt(1.25))  # population std, as numpy and evo
    reference, estimate = _trajectories(M=10)
    with pytest.raises(ValueError, match="same number of poses"):
        ts.metrics.ape(reference, estimate[:5])
    with pytest.raises(ValueError, match=r"poses \(M, 4, 4\)"):
        ts.metrics.ape(reference[:, :3], estimate[:, :3])
    with pytest.raises(ValueError, match="relation must be one of"):
        ts.metrics.ape(reference, estimate, relation="angle")
    with pytest.raises(ValueError, match="gives no pose pairs"):
        ts.metrics.rpe(reference, estimate, delta=50)
    with pytest.raises(ValueError, match="alignment must be one of"):
        ts.metrics.ape(reference, estimate, alignment="sim2")


def test_rotation_angle_is_accurate_at_small_and_large_angles():
    for angle in (1e-9, 1e-4, 1.0, math.pi - 1e-7):
        R = ts.so3.exp(torch.tensor([angle, 0.0, 0.0], dtype=F64))
        assert float(ts.metrics.rotation_angle(R)) == pytest.approx(angle, rel=1e-12)


def test_spline_errors_against_its_own_samples_and_a_shift():
    knots = ts.se3.exp(torch.cumsum(0.3 * torch.randn(12, 6, generator=torch.Generator().manual_seed(1), dtype=F64), 0))
    spline = ts.SE3Spline(knots, order=4, dt=0.1, trainable=False)
    t = torch.linspace(spline.t0, spline.t_max, 60, dtype=F64)
    reference = spline.evaluate(t, derivatives=0).value
    assert ts.metrics.spline_ape(spline, t, reference).rmse < 1e-14
    moved = reference.clone()
    moved[:, 2, 3] += 0.05  # the reference 5 cm higher: APE 5 cm without alignment, 0 with SE(3)
    assert ts.metrics.spline_ape(spline, t, moved).rmse == pytest.approx(0.05, rel=1e-12)
    assert ts.metrics.spline_ape(spline, t, moved, alignment="se3").rmse < 1e-12
    assert ts.metrics.spline_rpe(spline, t, moved).rmse < 1e-12  # relative motion unchanged
