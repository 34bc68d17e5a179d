"""Uncertainty of the extra parameters at the solution: the Schur-complement covariance against the
dense inverse, a Monte-Carlo coverage check of the reported standard deviations, and parameters
the data cannot determine."""

import math

import pytest
import torch

import torchspline as ts
import torchspline.estimation as est

from .helpers import F64, make_spline, random_knots
from .test_imu_calibration import _calibration_problem


def test_covariance_is_the_extra_block_of_the_dense_inverse():
    spline, residuals, params, spaces = _calibration_problem(seed=7, noise=0.05)
    problem = est.Problem(spline, residuals, params, spaces=spaces)
    result = est.solve(problem, max_iterations=30)
    u = result.uncertainty
    _, normal = problem.linearize()
    E = problem.num_extra
    dense = torch.linalg.inv(normal.dense())[-E:, -E:]
    assert u.variance_factor == pytest.approx(2 * result.cost / (problem.num_observations - problem.num_variables))
    assert torch.allclose(u.covariance, u.variance_factor * dense, rtol=1e-6, atol=0)
    assert bool(u.observable.all()) and u.unobservable() == []
    assert set(u.std) == set(problem.free) and u.std["gravity"].shape == (2,) and u.std["Q"].shape == (3,)
    C = u.correlation
    assert torch.allclose(C.diagonal(), torch.ones(E, dtype=F64)) and float(C.abs().max()) <= 1 + 1e-12
    assert torch.allclose(C, C.T)
    assert result.std.keys() == u.std.keys()


def _gyro_bias_problem(seed, sigma=0.01, bias=(0.02, -0.01, 0.03)):
    """SO(3) spline through noisy orientations and a biased noisy gyroscope, σ known exactly."""
    g = torch.Generator().manual_seed(seed)
    truth = make_spline("so3", random_knots("so3", 10, seed=1, rot_step=0.3), order=4, dt=0.2, t0=0.0)
    t = torch.linspace(truth.t0, truth.t_max, 120, dtype=F64)
    out = truth.evaluate(t, derivatives=1)
    gyro = out.velocity + torch.tensor(bias, dtype=F64) + sigma * torch.randn(len(t), 3, generator=g, dtype=F64)
    R = ts.so3.exp(-0.02 * torch.randn(len(t), 3, generator=g, dtype=F64)) @ out.value
    residuals = [
        est.GyroscopeResidual(t, gyro, bias="b", information=sigma**-2),
        est.OrientationResidual(t, R, information=0.02**-2),
    ]
    spline = make_spline("so3", (truth.knots.clone(),), order=4, dt=0.2, t0=0.0)
    return est.Problem(spline, residuals, {"b": torch.zeros(3, dtype=F64)}), torch.tensor(bias, dtype=F64)


def test_reported_std_covers_the_error_over_many_noise_draws():
    """z = (estimate − truth) / std over 40 independent noise draws: E[z²] ≈ 1 (0.7–1.4 for 120
    samples of χ²₁), and no |z| beyond 4."""
    z = []
    for seed in range(40):
        problem, truth = _gyro_bias_problem(seed)
        result = est.solve(problem, max_iterations=20)
        assert result.converged
        z.append((problem.parameters["b"] - truth) / result.std["b"])
    z = torch.cat(z)
    assert 0.7 < float(z.square().mean()) < 1.4, float(z.square().mean())
    assert float(z.abs().max()) < 4.0
    # Were the variance factor not applied, a 2× too small σ would shrink the std by 2; it is
    # estimated from the residuals, so the coverage holds with a wrong prior σ too.
    problem, _ = _gyro_bias_problem(0)
    result = est.solve(problem)
    assert result.uncertainty.variance_factor == pytest.approx(1.0, abs=0.15)


def test_lever_arm_without_rotation_has_a_large_std():
    """On a trajectory without rotation the lever arm enters only through the tiny ω the gyroscope
    noise leaves: its std is metres, not millimetres, while the bias stays well determined."""
    N = 10
    positions = (0.3 * torch.randn(N, 3, generator=torch.Generator().manual_seed(2), dtype=F64)).cumsum(0)
    spline = ts.SO3xR3Spline(torch.eye(3, dtype=F64).expand(N, 3, 3), positions, order=4, dt=0.2, t0=0.0, trainable=False)
    t = torch.linspace(spline.t0, spline.t_max, 200, dtype=F64)
    g = torch.Generator().manual_seed(3)
    up = torch.tensor([0.0, 0.0, 9.81], dtype=F64)
    accel = spline.evaluate(t, derivatives=2).acceleration[:, :3] + up + 0.05 * torch.randn(len(t), 3, generator=g, dtype=F64)
    residuals = [
        est.AccelerometerResidual(t, accel, bias="b", gravity=up, lever_arm="r", information=0.05**-2),
        est.GyroscopeResidual(t, 0.005 * torch.randn(len(t), 3, generator=g, dtype=F64), information=0.005**-2),
        est.PoseResidual(t[::5], spline.evaluate(t[::5], derivatives=0).value, information=torch.tensor([1e6] * 3 + [1e4] * 3)),
    ]
    problem = est.Problem(spline, residuals, {"b": torch.zeros(3, dtype=F64), "r": torch.zeros(3, dtype=F64)})
    result = est.solve(problem)
    assert float(result.std["r"].min()) > 1.0  # metres
    assert float(result.std["b"].max()) < 0.03
    assert float((problem.parameters["r"] / result.std["r"]).abs().max()) < 4  # the truth (0) is inside


def test_a_direction_without_information_is_reported_undetermined():
    """An extra variable no residual depends on: inf in its row and column, the rest finite and
    equal to the inverse of the determined block."""
    normal = est.BandedNormalEquations(num_knots=5, knot_dim=2, order=3, num_extra=2)
    g = torch.Generator().manual_seed(0)
    J = torch.randn(20, 3, 2, 2, generator=g, dtype=F64)
    extra = torch.zeros(20, 2, 2, dtype=F64)
    extra[:, :, 0] = torch.randn(20, 2, generator=g, dtype=F64)  # variable 1 is never touched
    start = torch.randint(0, 3, (20,), generator=g)
    normal.add(start, J, torch.randn(20, 2, generator=g, dtype=F64), torch.eye(2, dtype=F64)[None], extra)
    cov, observable = normal.extra_covariance()
    assert observable.tolist() == [True, False]
    assert math.isinf(float(cov[1, 1])) and math.isinf(float(cov[0, 1]))
    H = normal.dense()
    expected = torch.linalg.inv(H[:-1, :-1])[-1, -1]
    assert float(cov[0, 0]) == pytest.approx(float(expected), rel=1e-9)


def _truncated_gyro_problem(spline, problem):
    """``problem``'s gyroscope and orientations on the first 40 % of the spline only."""
    t = problem.residuals[0].times
    half = t < spline.t0 + 0.4 * (spline.t_max - spline.t0)
    return [
        est.GyroscopeResidual(t[half], problem.residuals[0].measured[half], bias="b", information=1e4),
        est.OrientationResidual(t[half], problem.residuals[1].measured[half], information=2500.0),
    ]


def test_knots_without_measurements_are_held_fixed_and_reported(kernels):
    """Measurements on the first 40 % only: LM (damped) converges, the knots past the data are
    reported and held fixed, and the std (formal and misfit-aware) equal those of the problem
    whose spline ends where the data do (its knots and the estimate copied from the solution)."""
    problem, _ = _gyro_bias_problem(0)
    spline = problem.spline
    big = est.Problem(spline, _truncated_gyro_problem(spline, problem), {"b": torch.zeros(3, dtype=F64)})
    with pytest.warns(est.UndeterminedKnotsWarning, match=r"knots \[6, 7, 8, 9\] at t = \[1\.2, 1\.4, 1\.6, 1\.8\]"):
        result = est.solve(big)
    assert result.converged and result.uncertainty is not None
    assert result.undetermined_knots == (6, 7, 8, 9)
    assert result.uncertainty.undetermined.any(dim=1).nonzero().flatten().tolist() == [6, 7, 8, 9]
    assert bool(result.uncertainty.undetermined[6:].all())
    # The oracle: the spline of knots 0 … 5 (valid to t0 + 3·dt, past the last measurement).
    short = make_spline("so3", (spline.knots[:6].clone(),), order=4, dt=0.2, t0=0.0)
    small = est.Problem(short, _truncated_gyro_problem(spline, problem), {"b": big.parameters["b"].clone()})
    cost, normal = small.linearize()
    assert cost == pytest.approx(result.cost, rel=1e-12)
    assert not bool(normal.undetermined().any())
    expected = est.parameter_uncertainty(small, normal, cost)
    assert expected.undetermined_knots == () and expected.undetermined is None
    assert result.uncertainty.variance_factor == pytest.approx(expected.variance_factor, rel=1e-12)
    assert torch.allclose(result.std["b"], expected.std["b"], rtol=1e-9, atol=0)
    assert torch.allclose(result.misfit_std["b"], expected.misfit_std["b"], rtol=1e-9, atol=0)
    assert bool(torch.isfinite(result.std["b"]).all())


def _imu_pose_problem(num_knots, knots=None, parameters=None, sigma=(1e-3, 0.01, 0.05)):
    """An SO(3)×R³ trajectory of 12 knots (k = 4, dt = 0.1 s: valid on [0, 0.9] s) seen by a pose
    stream, a biased gyroscope and a biased accelerometer until t = 0.78 s, before the last
    segment: knot 11 has no measurement. ``num_knots`` 11: the same problem without it."""
    g = torch.Generator().manual_seed(4)
    rotations = ts.so3.exp(0.3 * torch.randn(12, 3, generator=g, dtype=F64).cumsum(0))
    positions = (0.2 * torch.randn(12, 3, generator=g, dtype=F64)).cumsum(0)
    truth = ts.SO3xR3Spline(rotations, positions, order=4, dt=0.1, t0=0.0, trainable=False)
    t = torch.linspace(0.0, 0.78, 157, dtype=F64)
    out = truth.evaluate(t, derivatives=2)
    up = torch.tensor([0.0, 0.0, 9.81], dtype=F64)
    R = out.value[:, :3, :3]
    s_pose, s_gyro, s_accel = sigma
    gyro = out.velocity[:, 3:] + torch.tensor([0.01, -0.02, 0.005], dtype=F64)
    accel = (R.transpose(-1, -2) @ (out.acceleration[:, :3] + up).unsqueeze(-1)).squeeze(-1) + 0.1
    noisy = lambda x, s: x + s * torch.randn(x.shape, generator=g, dtype=F64)  # noqa: E731
    poses = ts.se3.from_rotation_translation(
        ts.so3.exp(noisy(torch.zeros(len(t), 3, dtype=F64), s_pose)) @ R, noisy(out.value[:, :3, 3], s_pose)
    )
    residuals = [
        est.PoseResidual(t[::4], poses[::4], information=s_pose**-2),
        est.GyroscopeResidual(t, noisy(gyro, s_gyro), bias="bg", information=s_gyro**-2),
        est.AccelerometerResidual(t, noisy(accel, s_accel), bias="ba", gravity=up, information=s_accel**-2),
    ]
    if knots is None:
        knots = (truth.rotations.clone(), truth.positions.clone())
    spline = ts.SO3xR3Spline(knots[0][:num_knots], knots[1][:num_knots], order=4, dt=0.1, t0=0.0, trainable=False)
    if parameters is None:
        parameters = {"bg": torch.zeros(3, dtype=F64), "ba": torch.zeros(3, dtype=F64)}
    return est.Problem(spline, residuals, parameters)


def test_a_last_knot_without_measurements_leaves_the_std_of_the_problem_without_it(kernels):
    """A pose stream and an IMU that end before the grid's last segment: the std of the biases
    are finite and equal (1e-9) those of the same problem on a spline without the last knot."""
    problem = _imu_pose_problem(12)
    with pytest.warns(
        est.UndeterminedKnotsWarning,
        match=r"1 of the 12 knots .*\(6 tangent directions\): knots \[11\] at t = \[1\.1\] s .*acting on t in \[0\.8, 0\.9\] s",
    ):
        result = est.solve(problem)
    assert result.converged and result.undetermined_knots == (11,)
    s = problem.spline
    oracle = _imu_pose_problem(
        11, (s.rotations.clone(), s.positions.clone()), {n: v.clone() for n, v in problem.parameters.items()}
    )
    cost, normal = oracle.linearize()
    assert cost == pytest.approx(result.cost, rel=1e-12)
    expected = est.parameter_uncertainty(oracle, normal, cost)
    for name in ("bg", "ba"):
        assert bool(torch.isfinite(result.std[name]).all())
        assert torch.allclose(result.std[name], expected.std[name], rtol=1e-9, atol=0), name
        assert torch.allclose(result.misfit_std[name], expected.misfit_std[name], rtol=1e-9, atol=0), name
