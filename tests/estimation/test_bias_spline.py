"""IMU biases that drift (torchspline.estimation.bias): the bias spline's weights against scipy's
B-spline basis, the IMU residuals' bias-knot Jacobians against finite differences and autograd,
the random-walk prior against a quadrature of scipy's derivative, a simulated drifting gyroscope
bias recovered by the bias spline (and missed by a constant bias), and the native kernels left to
the blocks without a bias spline."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.interpolate import BSpline

import torchspline as ts
import torchspline.estimation as est
from torchspline.estimation import fused

from .helpers import (
    F64,
    GRAVITY,
    fd_parameter_jacobian,
    interior_times,
    make_spline,
    offset_measurement,
    random_knots,
    truth_spline,
)


def _scipy_basis(bias: est.BiasSpline) -> np.ndarray:
    """scipy's knot vector of the uniform spline: knot j's basis function starts at t0 + (j − k + 1)·dt."""
    k, N = bias.order, bias.num_knots
    return bias.t0 + bias.dt * (np.arange(N + k) - (k - 1))


# ---- the bias spline's grid and weights -----------------------------------------------------------
@pytest.mark.parametrize("order", [2, 4, 5])
def test_weights_equal_scipy_basis(order):
    bias = est.BiasSpline(t0=-1.3, dt=0.7, num_knots=order + 6, order=order)
    g = torch.Generator().manual_seed(0)
    t = torch.cat(
        (
            bias.t0 + (bias.t_max - bias.t0) * torch.rand(200, generator=g, dtype=F64),
            torch.tensor([bias.t0, bias.t_max, bias.t0 + 2 * bias.dt], dtype=F64),  # the ends and a knot time
        )
    )
    W = bias.weights(t)
    assert W.shape == (len(t), bias.num_knots)
    oracle = BSpline.design_matrix(t.numpy(), _scipy_basis(bias), order - 1).toarray()
    torch.testing.assert_close(W, torch.from_numpy(oracle), rtol=0, atol=1e-13)
    torch.testing.assert_close(W.sum(1), torch.ones(len(t), dtype=F64), rtol=0, atol=1e-13)
    assert int((W != 0).sum(1).max()) <= order
    # The same weights as an RdSpline with unit knots evaluates (the project's own spline code).
    unit = ts.RdSpline(torch.eye(bias.num_knots, dtype=F64), order=order, dt=bias.dt, t0=bias.t0, trainable=False)
    torch.testing.assert_close(W, unit.evaluate(t).value, rtol=0, atol=1e-13)
    # values(): Σ_j w_j b_j for flat knot-major knots
    knots = torch.randn(bias.num_knots, 3, generator=g, dtype=F64)
    torch.testing.assert_close(bias.values(knots.reshape(-1), t), W @ knots)


def test_grid_and_validation():
    bias = est.BiasSpline(0.5, 2.0, 10, order=4)
    assert (bias.t0, bias.dt, bias.num_knots, bias.order) == (0.5, 2.0, 10, 4)
    assert bias.t_max == pytest.approx(0.5 + 7 * 2.0)
    assert bias.parameter_shape(3) == (30,)
    with pytest.raises(ValueError, match=r"outside the bias spline's range \[0\.5, 14\.5\] s \(1 of 3 times"):
        bias.weights(torch.tensor([1.0, 2.0, 14.6], dtype=F64))
    with pytest.raises(ValueError, match="non-finite"):
        bias.weights(torch.tensor([1.0, math.nan], dtype=F64))
    with pytest.raises(ValueError, match=r"shape \(M,\)"):
        bias.weights(torch.ones(2, 2, dtype=F64))
    with pytest.raises(TypeError, match="floating-point"):
        bias.weights(torch.tensor([1, 2]))
    with pytest.raises(ValueError, match="at least 4 knots"):
        est.BiasSpline(0.0, 1.0, 3, order=4)
    with pytest.raises(ValueError, match="dt must be > 0"):
        est.BiasSpline(0.0, -1.0, 8)
    with pytest.raises(ValueError, match=r"\(N·d,\) or \(N, d\) with N = 10"):
        bias.values(torch.zeros(7, dtype=F64), torch.tensor([1.0], dtype=F64))


def test_bias_spline_for_spans_the_times_in_whole_segments():
    t = torch.tensor([3.0, 61.7, 10.0, 20.0], dtype=F64)
    bias = est.bias_spline_for(t, dt=5.0, order=4)
    assert bias.t0 == 3.0
    assert bias.t_max == pytest.approx(61.7, abs=1e-12)
    assert bias.dt == pytest.approx(58.7 / 12)  # 11.74 segments of 5 s → 12 of 4.89 s
    assert bias.num_knots == 12 + 3
    bias.weights(t)  # every time inside
    with pytest.raises(ValueError, match="positive interval"):
        est.bias_spline_for(torch.tensor([1.0, 1.0], dtype=F64), 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        est.bias_spline_for(torch.tensor([1.0, math.inf], dtype=F64), 1.0)


# ---- the residuals --------------------------------------------------------------------------------
def _imu_case(sensor, seed=0, tau=0.003):
    kind = "so3xr3"
    spline = make_spline(kind, random_knots(kind, 12, seed=seed, rot_step=0.45, pos_step=0.6), order=4, dt=0.5, t0=0.2)
    g = torch.Generator().manual_seed(40 + seed)
    t = interior_times(spline, 25, g)
    measured = offset_measurement(sensor, kind, spline, t, g)
    bias = est.bias_spline_for(t - tau, dt=0.8, order=4)  # on the sensor's clock
    params = {
        "b": 0.1 * torch.randn(bias.num_knots * 3, generator=g, dtype=F64),
        "tau": torch.tensor([tau], dtype=F64),
        "T": torch.tensor([1.02, 0.01, 0.97, -0.02, 0.015, 1.05], dtype=F64),
        "gravity": GRAVITY.clone(),
    }
    common = dict(bias="b", bias_spline=bias, time_offset="tau", intrinsics="T", information=torch.tensor([2.0, 3.0, 5.0]))
    if sensor == "gyroscope":
        res = est.GyroscopeResidual(t - tau, measured, **common)
    else:
        res = est.AccelerometerResidual(t - tau, measured, gravity="gravity", **common)
    return spline, res, params, bias, t - tau


@pytest.mark.parametrize("sensor", ["gyroscope", "accelerometer"])
def test_bias_knot_jacobian_matches_finite_differences_and_autograd(sensor):
    spline, res, params, bias, stamps = _imu_case(sensor)
    assert res.parameter_shapes()["b"] == (bias.num_knots * 3,)
    lin = res.linearize(spline, params)
    J = lin.parameter_jacobians["b"]
    assert J.shape == (len(stamps), 3, bias.num_knots * 3)
    torch.testing.assert_close(J, fd_parameter_jacobian(res, spline, params, "b"), rtol=0, atol=1e-8)
    b = params["b"].clone().requires_grad_(True)
    auto = torch.autograd.functional.jacobian(lambda x: res.residuals(spline, {**params, "b": x}), b)
    torch.testing.assert_close(J, auto, rtol=0, atol=1e-12)
    # ∂r/∂b_j = w_j(t) I at the sensor's own stamps: the time offset does not move the bias.
    W = bias.weights(stamps)
    torch.testing.assert_close(J, (W[:, None, :, None] * torch.eye(3, dtype=F64)[None, :, None, :]).reshape_as(J))
    # ... so the time-offset Jacobian is still the trajectory's rate alone (finite differences).
    torch.testing.assert_close(
        lin.parameter_jacobians["tau"], fd_parameter_jacobian(res, spline, params, "tau"), rtol=0, atol=1e-7
    )
    # The residual is the constant-bias residual with b(t) per row.
    constant = type(res)(
        res.times,
        res.measured,
        bias="c",
        time_offset="tau",
        intrinsics="T",
        **({"gravity": "gravity"} if sensor != "gyroscope" else {}),
    )
    r_const = constant.residuals(spline, {**params, "c": torch.zeros(3, dtype=F64)})
    torch.testing.assert_close(lin.residual, r_const + bias.values(params["b"], stamps), rtol=0, atol=1e-12)


def test_rows_slice_the_weights_chunked_linearization_is_the_same():
    spline, res, params, bias, _ = _imu_case("gyroscope", seed=2)
    part = res.rows(slice(5, 12))
    torch.testing.assert_close(part.residuals(spline, params), res.residuals(spline, params)[5:12], rtol=0, atol=0)
    problem = est.Problem(spline, [res], params, fixed=["T"])
    _, whole = problem.linearize()
    problem.LINEARIZE_CHUNK = 4  # blocks of 25 rows in 7 chunks
    _, chunked = problem.linearize()
    for a, b in ((whole.band, chunked.band), (whole.B, chunked.B), (whole.C, chunked.C), (whole.gradient, chunked.gradient)):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13)


def test_analytic_normal_equations_equal_autograd_with_the_prior():
    spline, res, params, bias, _ = _imu_case("accelerometer", seed=3)
    prior = ts.priors.bias_random_walk_prior("b", bias, sigma=0.05)
    problem = est.Problem(spline, [res, prior], params, spaces={"gravity": "sphere"})
    cost_a, analytic = problem.linearize("analytic")
    cost_f, forward = problem.linearize("autograd")
    assert cost_a == pytest.approx(cost_f, rel=1e-12)
    for a, b in ((analytic.band, forward.band), (analytic.B, forward.B), (analytic.C, forward.C)):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9 * float(a.abs().max()))


def test_residual_validation():
    t = torch.linspace(0.0, 1.0, 5, dtype=F64)
    gyro = torch.zeros(5, 3, dtype=F64)
    bias = est.BiasSpline(0.0, 0.5, 5)
    with pytest.raises(ValueError, match="needs bias="):
        est.GyroscopeResidual(t, gyro, bias_spline=bias)
    with pytest.raises(TypeError, match="bias_spline must be a BiasSpline"):
        est.GyroscopeResidual(t, gyro, bias="b", bias_spline=(0.0, 0.5, 5))
    with pytest.raises(ValueError, match=r"gyro: measurement times span \[0, 1\] s, outside the bias spline's range \[0\.2"):
        est.GyroscopeResidual(t, gyro, bias="b", bias_spline=est.BiasSpline(0.2, 0.5, 5), name="gyro")
    res = est.GyroscopeResidual(t, gyro, bias="b", bias_spline=bias)
    spline = make_spline("so3", random_knots("so3", 6), order=4, dt=0.5, t0=0.0)
    with pytest.raises(ValueError, match=r"needs parameter 'b' of shape \(15,\), got \(3,\)"):
        est.Problem(spline, [res], {"b": torch.zeros(3, dtype=F64)})
    # A planar gyroscope: (N,) knots.
    planar = est.GyroscopeResidual(t, torch.zeros(5, 1, dtype=F64), bias="b", bias_spline=bias)
    assert planar.parameter_shapes() == {"b": (5,)}


# ---- the random-walk prior ------------------------------------------------------------------------
@pytest.mark.parametrize("order", [3, 4])
def test_prior_cost_is_the_integral_of_the_squared_rate(order):
    bias = est.BiasSpline(t0=2.0, dt=1.5, num_knots=11, order=order)
    sigma = torch.tensor([0.01, 0.02, 0.005], dtype=F64)
    prior = ts.priors.bias_random_walk_prior("b", bias, sigma)
    g = torch.Generator().manual_seed(1)
    knots = torch.randn(bias.num_knots, 3, generator=g, dtype=F64) * 0.1
    spline = make_spline("so3", random_knots("so3", 6), order=4, dt=0.5, t0=0.0)  # the trajectory: unused
    r = prior.residuals(spline, {"b": knots.reshape(-1)})
    cost = 0.5 * float((r**2).sum())
    # Oracle: scipy's derivative of the bias spline, Gauss–Legendre with 10 nodes per segment
    # (exact for its piecewise polynomials of degree 2(k − 2)).
    derivative = BSpline(_scipy_basis(bias), knots.numpy(), order - 1).derivative()
    x, w = np.polynomial.legendre.leggauss(10)
    edges = bias.t0 + bias.dt * np.arange(bias.num_knots - order + 2)
    integral = 0.0
    for a, b in zip(edges[:-1], edges[1:]):
        tq = 0.5 * (b - a) * x + 0.5 * (a + b)
        integral += 0.5 * (b - a) * float(((derivative(tq) / sigma.numpy()) ** 2).sum(1) @ w)
    assert cost == pytest.approx(0.5 * integral, rel=1e-12)
    # The mean bias is free: adding a constant changes neither the residual nor the cost.
    shifted = prior.residuals(spline, {"b": (knots + torch.tensor([1.0, -2.0, 0.5], dtype=F64)).reshape(-1)})
    torch.testing.assert_close(shifted, r, rtol=0, atol=1e-12)
    assert prior.jacobian.shape == ((bias.num_knots - 1) * 3, bias.num_knots * 3)
    # JᵀJ is the information ½∫ḃᵀ diag(σ⁻²) ḃ of quadratic_integral_matrix.
    unit = ts.RdSpline(torch.zeros(bias.num_knots, 3, dtype=F64), order=order, dt=bias.dt, t0=bias.t0, trainable=False)
    H = ts.priors.quadratic_integral_matrix(unit, order=1, weight=sigma**-2).dense()
    torch.testing.assert_close(prior.jacobian.T @ prior.jacobian, H, rtol=0, atol=1e-10 * float(H.abs().max()))


def test_prior_validation():
    bias = est.BiasSpline(0.0, 1.0, 6)
    with pytest.raises(ValueError, match="finite and > 0"):
        ts.priors.bias_random_walk_prior("b", bias, 0.0)
    with pytest.raises(ValueError, match=r"\(3,\) per axis"):
        ts.priors.bias_random_walk_prior("b", bias, [0.1, 0.2])
    with pytest.raises(TypeError, match="BiasSpline"):
        ts.priors.bias_random_walk_prior("b", (0.0, 1.0, 6), 0.1)
    assert ts.priors.bias_random_walk_prior("b", bias, 0.1, dim=1).jacobian.shape == (5, 6)


# ---- a simulated drifting gyroscope bias ----------------------------------------------------------
DURATION, GYRO_RATE, POSE_RATE = 60.0, 50.0, 10.0
SIGMA_GYRO, SIGMA_ROT, SIGMA_POS = 0.003, 0.004, 0.003
PHASES = torch.tensor([0.0, 2.0, 4.0], dtype=F64)


def _drift(t):
    """The true gyroscope bias [rad/s]: a constant plus a 0.01 rad/s sinusoid of period 60 s per axis."""
    return torch.tensor([0.02, -0.01, 0.015], dtype=F64) + 0.01 * torch.sin(2 * math.pi * t[:, None] / 60.0 + PHASES)


@pytest.fixture(scope="module")
def drifting():
    num_knots = int(DURATION / 0.25) + 3
    truth = truth_spline("so3xr3", num_knots=num_knots, order=4, dt=0.25, seed=7)
    g = torch.Generator().manual_seed(8)
    t_g = torch.arange(truth.t0, truth.t_max, 1 / GYRO_RATE, dtype=F64)
    gyro = truth.evaluate(t_g, derivatives=1).velocity[:, 3:] + _drift(t_g)
    gyro = gyro + SIGMA_GYRO * torch.randn(gyro.shape, generator=g, dtype=F64)
    t_p = torch.arange(truth.t0, truth.t_max, 1 / POSE_RATE, dtype=F64)
    pose = truth.evaluate(t_p).value
    R = ts.so3.exp(-SIGMA_ROT * torch.randn(len(t_p), 3, generator=g, dtype=F64)) @ pose[:, :3, :3]
    p = pose[:, :3, 3] - SIGMA_POS * torch.randn(len(t_p), 3, generator=g, dtype=F64)
    pose = ts.se3.from_rotation_translation(R, p)
    return truth, t_g, gyro, t_p, pose


def _fit(drifting, bias_spline):
    truth, t_g, gyro, t_p, pose = drifting
    spline = ts.SO3xR3Spline(truth.rotations.clone(), truth.positions.clone(), order=4, dt=truth.dt, t0=truth.t0, trainable=False)
    pose_info = torch.tensor([SIGMA_POS**-2] * 3 + [SIGMA_ROT**-2] * 3, dtype=F64)
    blocks = [
        est.PoseResidual(t_p, pose, information=pose_info, name="pose"),
        est.GyroscopeResidual(t_g, gyro, bias="b_g", bias_spline=bias_spline, information=SIGMA_GYRO**-2, name="gyro"),
    ]
    if bias_spline is None:
        b0 = torch.zeros(3, dtype=F64)
    else:
        b0 = torch.zeros(bias_spline.num_knots * 3, dtype=F64)
        # σ_rw: the drift's rate is ≤ 0.01·2π/60 ≈ 1e-3 rad/s²; a density of that size per √Hz
        # keeps the prior's cost (≈ 45) well below the data's and still smooths the knots.
        blocks.append(ts.priors.bias_random_walk_prior("b_g", bias_spline, sigma=1e-3))
    problem = est.Problem(spline, blocks, {"b_g": b0})
    result = est.solve(problem, max_iterations=10, covariance=False)
    estimate = problem.parameters["b_g"]
    fitted = estimate.expand(len(t_g), 3) if bias_spline is None else bias_spline.values(estimate, t_g)
    rms = float((fitted - _drift(t_g)).pow(2).mean().sqrt())
    return result, rms


def test_a_drifting_gyroscope_bias_is_recovered_by_the_bias_spline(drifting):
    _, t_g, _, _, _ = drifting
    result_c, rms_constant = _fit(drifting, None)
    result_s, rms_spline = _fit(drifting, est.bias_spline_for(t_g, dt=5.0))
    assert result_c.converged and result_s.converged
    # The constant bias misses the sinusoid (its RMS over the axes is 0.01/√2 ≈ 0.0071 rad/s).
    assert rms_constant > 0.006
    assert rms_spline < 0.1 * rms_constant, (rms_spline, rms_constant)
    assert result_s.cost < result_c.cost


# ---- the native kernels ---------------------------------------------------------------------------
def _mixed_problem(with_spline: bool, value: torch.Tensor):
    """Pose, accelerometer (constant b_a) and gyroscope (b_g a bias spline or constant) blocks on a
    random SO3xR3 spline; with the spline, every bias knot equals the constant ``value``."""
    kind = "so3xr3"
    spline = make_spline(kind, random_knots(kind, 14, seed=4), order=5, dt=0.2, t0=0.1)
    g = torch.Generator().manual_seed(9)
    t = [interior_times(spline, 40, g) for _ in range(3)]
    bias = est.bias_spline_for(t[1] - 0.004, dt=0.6)
    params = {
        "tau": torch.tensor([0.004], dtype=F64),
        "b_a": torch.tensor([0.3, -0.2, 0.1], dtype=F64),
        "gravity": GRAVITY.clone(),
        "b_g": value.repeat(bias.num_knots) if with_spline else value.clone(),
    }
    blocks = [
        est.PoseResidual(t[0], offset_measurement("pose", kind, spline, t[0], g), name="pose"),
        est.GyroscopeResidual(
            t[1] - 0.004,
            offset_measurement("gyroscope", kind, spline, t[1], g),
            bias="b_g",
            bias_spline=bias if with_spline else None,
            time_offset="tau",
            loss=est.HuberLoss(1.5),
            name="gyroscope",
        ),
        est.AccelerometerResidual(
            t[2] - 0.004, offset_measurement("accelerometer", kind, spline, t[2], g), bias="b_a", time_offset="tau", name="accel"
        ),
    ]
    problem = est.Problem(spline, blocks, params, spaces={"gravity": "sphere"})
    return problem, bias


@pytest.mark.skipif(not ts.native_available() or ts.get_kernels() != "native", reason="the native kernels are not in use")
def test_native_kernels_skip_the_bias_spline_and_nothing_else_changes():
    value = torch.tensor([0.03, -0.02, 0.05], dtype=F64)
    problem, bias = _mixed_problem(True, value)
    constant, _ = _mixed_problem(False, value)
    pose, gyro, accel = problem.residuals
    assert fused.applies(problem, pose) and fused.applies(problem, accel)
    assert problem._fused(pose) and problem._fused(accel)  # the native operator does run for them
    assert not fused.applies(problem, gyro)
    assert fused.applies(constant, constant.residuals[1])  # the same block with a constant bias
    cost, normal = problem.linearize()
    problem._fused = lambda res: False  # every block through the torch path
    cost_torch, normal_torch = problem.linearize()
    del problem._fused
    cost_c, normal_c = constant.linearize()
    # Native on and off: the same normal equations.
    scale = float(normal.band.abs().max())
    assert cost == pytest.approx(cost_torch, rel=1e-12)
    for a, b in ((normal.band, normal_torch.band), (normal.B, normal_torch.B), (normal.C, normal_torch.C)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12 * scale)
    torch.testing.assert_close(normal.gradient, normal_torch.gradient, rtol=0, atol=1e-12 * scale)
    # Against the constant-bias problem: knots all equal to the constant give the same residuals
    # (Σ_j w_j = 1), and the bias-knot columns summed over the knots, T = 1_N ⊗ I₃, are the
    # constant bias's columns: nothing else changed.
    assert cost == pytest.approx(cost_c, rel=1e-12)
    torch.testing.assert_close(normal.band, normal_c.band, rtol=0, atol=1e-12 * scale)
    torch.testing.assert_close(normal.g_knots, normal_c.g_knots, rtol=0, atol=1e-12 * scale)
    s, c = problem.parameter_slices(), constant.parameter_slices()
    E, E_c = problem.num_extra, constant.num_extra
    T = torch.zeros(E, E_c, dtype=F64)
    for name in ("tau", "b_a", "gravity"):
        T[s[name], c[name]] = torch.eye(c[name].stop - c[name].start, dtype=F64)
    T[s["b_g"], c["b_g"]] = torch.eye(3, dtype=F64).repeat(bias.num_knots, 1)
    torch.testing.assert_close(normal.B @ T, normal_c.B, rtol=0, atol=1e-12 * scale)
    torch.testing.assert_close(T.T @ normal.C @ T, normal_c.C, rtol=0, atol=1e-12 * scale)
    torch.testing.assert_close(T.T @ normal.g_extra, normal_c.g_extra, rtol=0, atol=1e-12 * scale)
