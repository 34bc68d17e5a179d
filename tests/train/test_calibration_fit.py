"""The calibration model of train.fit_imu against simulated trials with a known truth
(train.imu_simulation): parameter recovery within the reported std over several trajectories,
noise levels from the data, and an unobservable lever arm that is reported as such."""

import math

import pytest
import torch

from train import fit_imu, imu_simulation

FULL_MODEL = ["--imu-rotation", "--intrinsics"]


def _fit(tmp_path, seed, *extra):
    return fit_imu.main(["--simulate", str(seed), "--out", str(tmp_path), "--quiet", "--no-plots", *extra])


def test_every_parameter_is_recovered_within_its_reported_std(tmp_path):
    """A coverage check, not one lucky seed: over 4 random trajectories every estimated parameter
    (biases, gravity direction, τ, lever arm, IMU rotation, both intrinsics: 27 variables) lies
    within 4 std of the truth, and the mean z² is near 1 (a std off by 2× would give 4 or 0.25)."""
    z = []
    for seed in range(4):
        summary = _fit(tmp_path, seed, *FULL_MODEL)
        assert summary["converged"]
        assert set(summary["simulation"]["z"]) == set(fit_imu.PARAMETERS)
        values = [v for zs in summary["simulation"]["z"].values() for v in zs]
        assert len(values) == 27 and all(v is not None for v in values)
        z += values
    z = torch.tensor(z)
    assert float(z.abs().max()) < 4.0, float(z.abs().max())
    assert 0.5 < float(z.square().mean()) < 2.0, float(z.square().mean())


def test_noise_levels_are_estimated_within_ten_percent(tmp_path):
    """Started from the real-data defaults (σ 1.7–2× the truth for every block), variance-component
    estimation finds each block's σ within 10%."""
    summary = _fit(tmp_path, 7, "--estimate-noise")
    truth = imu_simulation.NoiseLevels().as_dict()
    assert summary["sigma_estimation"]["converged"]
    for name, sigma in summary["sigma"].items():
        assert sigma == pytest.approx(truth[name], rel=0.10), (name, sigma, truth[name])
    start = summary["sigma_estimation"]["history"][0]
    assert all(abs(summary["sigmas"][key] / truth[name] - 1) > 0.5 for key, name in zip(summary["sigmas"], truth))
    assert start.keys() == truth.keys()
    # The redundancy is what distinguishes this from r²/n: the fit absorbs part of every block.
    red, n = summary["sigma_estimation"]["redundancy"], summary["sigma_estimation"]["observations"]
    assert all(0 < red[b] < n[b] for b in n)


def test_lever_arm_on_a_trajectory_without_rotation_is_reported_poorly_determined(tmp_path):
    summary = _fit(tmp_path, 3, "--simulate-motion", "translation")
    std = summary["std"]["lever_arm"]
    assert all(v is None or v > 0.05 for v in std)  # decimetres or more: no information
    assert any(w.startswith("lever_arm") for w in summary["poorly_determined"])
    # With rotation the same trajectory generator determines it to about a millimetre.
    rotating = _fit(tmp_path, 3)
    assert max(rotating["std"]["lever_arm"]) < 0.002
    assert not any(w.startswith("lever_arm") for w in rotating["poorly_determined"])
    assert all(abs(v) < 4 for v in rotating["simulation"]["z"]["lever_arm"])


def test_free_gravity_has_three_variables_and_the_direction_two(tmp_path):
    direction = _fit(tmp_path, 1, "--duration", "4")
    free = _fit(tmp_path, 1, "--duration", "4", "--gravity", "free")
    assert len(direction["std"]["gravity"]) == 2 and direction["gravity_norm"] == pytest.approx(9.81)
    assert len(free["std"]["gravity"]) == 3
    # The free magnitude is less well determined than the fixed one (it trades off against the bias).
    assert max(free["std"]["accel_bias"]) > max(direction["std"]["accel_bias"])
    assert math.isfinite(free["gravity_norm"])


def test_the_simulation_writes_ideal_parts_like_the_model():
    """The simulator's identity intrinsics are the model's (written out separately on purpose)."""
    import torchspline.estimation as est

    assert imu_simulation.IDENTITY == est.IDENTITY_INTRINSICS
    c = imu_simulation.Calibration().ideal(lever_arm=True, rotation=True, intrinsics=True)
    assert c.lever_arm.abs().max() == 0 and torch.equal(c.imu_rotation, torch.eye(3, dtype=torch.float64))
    assert torch.equal(est.triangular(c.accel_intrinsics), torch.eye(3, dtype=torch.float64))
