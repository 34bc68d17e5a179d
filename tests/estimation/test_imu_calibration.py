"""The calibrated IMU model (lever arm, IMU-to-body rotation, intrinsics) and parameters on
manifolds (sphere, rotation): values against independent oracles, Jacobians against finite
differences, and the solver's analytic tangent Jacobians against forward-mode autograd."""

import math

import pytest
import torch

import torchspline as ts
import torchspline.estimation as est

from .helpers import (
    F64,
    GRAVITY,
    dense_knot_jacobian,
    fd_knot_jacobian,
    fd_parameter_jacobian,
    interior_times,
    make_spline,
    random_knots,
    rotation_of,
    specific_force,
)

LEVER = torch.tensor([0.05, -0.03, 0.08], dtype=F64)
Q = ts.so3.exp(torch.tensor([0.2, -0.4, 0.3], dtype=F64))
INTRINSICS = torch.tensor([1.02, 0.01, 0.97, -0.02, 0.015, 1.05], dtype=F64)


def _case(kind, seed=0, order=4, count=10):
    knots = random_knots(kind, order + 4, seed=seed, rot_step=0.45, pos_step=0.6)
    spline_kwargs = dict(order=order, dt=0.5, t0=0.2)
    spline = make_spline(kind, knots, **spline_kwargs)
    g = torch.Generator().manual_seed(50 + seed)
    t = interior_times(spline, count, g)
    return knots, spline_kwargs, spline, t, g


def _params(tau=0.003):
    return {
        "b": torch.tensor([0.1, -0.2, 0.05], dtype=F64),
        "gravity": GRAVITY.clone(),
        "lever": LEVER.clone(),
        "Q": Q.clone(),
        "T": INTRINSICS.clone(),
        "tau": torch.tensor([tau], dtype=F64),
    }


def _accelerometer(t, measured, tau=0.003, **names):
    kwargs = dict(bias="b", gravity="gravity", lever_arm="lever", rotation="Q", intrinsics="T")
    kwargs.update(names)
    return est.AccelerometerResidual(t - tau, measured, time_offset="tau", **kwargs)


def _fd_rotation_jacobian(residual, spline, params, name, h=1e-6):
    """Central differences w.r.t. a LEFT step of the rotation parameter: Q ← Exp(h e_i) Q."""
    columns = []
    for i in range(3):
        e = torch.zeros(3, dtype=F64)
        e[i] = h
        r = [residual.residuals(spline, {**params, name: ts.so3.exp(s * e) @ params[name]}) for s in (1.0, -1.0)]
        columns.append((r[0] - r[1]) / (2 * h))
    return torch.stack(columns, dim=-1)


def test_triangular_layout():
    T = est.triangular(torch.arange(1.0, 7.0, dtype=F64))
    assert torch.equal(T, torch.tensor([[1.0, 0, 0], [2, 3, 0], [4, 5, 6]], dtype=F64))
    assert torch.equal(est.triangular(torch.tensor(est.IDENTITY_INTRINSICS, dtype=F64)), torch.eye(3, dtype=F64))


@pytest.mark.parametrize("kind", ["so3xr3", "se3"])
def test_specific_force_at_the_imu_point_matches_differentiated_positions(kind):
    """Oracle without the lever-arm formula: the IMU point's world position p + R r, differentiated
    twice by central differences in time, gives f = Rᵀ (p̈_I + g); the reading is T Qᵀ f + b."""
    _, _, spline, t, _ = _case(kind, seed=1)
    p = _params(tau=0.0)
    residual = _accelerometer(t, torch.zeros(len(t), 3, dtype=F64), tau=0.0)
    predicted = residual.residuals(spline, p)  # measured = 0: the residual is the predicted reading
    h = 1e-4

    def imu_point(times):
        value = spline.evaluate(times, derivatives=0).value
        return value[:, :3, 3] + (value[:, :3, :3] @ LEVER)

    acc = (imu_point(t + h) - 2 * imu_point(t) + imu_point(t - h)) / h**2
    R = spline.evaluate(t, derivatives=0).value[:, :3, :3]
    f = (R.transpose(-1, -2) @ (acc + GRAVITY).unsqueeze(-1)).squeeze(-1)
    expected = (est.triangular(INTRINSICS) @ Q.T @ f.unsqueeze(-1)).squeeze(-1) + p["b"]
    assert torch.allclose(predicted, expected, atol=2e-5, rtol=0), float((predicted - expected).abs().max())
    # Without the lever arm the point is the body origin: the old model.
    plain = est.AccelerometerResidual(t, torch.zeros(len(t), 3, dtype=F64), gravity="gravity").residuals(spline, p)
    assert torch.allclose(plain, specific_force(kind, spline.evaluate(t, derivatives=2), GRAVITY), atol=1e-12, rtol=0)
    assert float((predicted - plain).abs().max()) > 0.05  # the calibration changes the reading


def test_rotated_gyroscope_reads_the_imu_frame_rate():
    """T Qᵀ ω + b, with ω the body rate: the IMU frame R Q rotates at Qᵀ ω."""
    _, _, spline, t, _ = _case("so3xr3", seed=2)
    p = _params(tau=0.0)
    gyro = est.GyroscopeResidual(t, torch.zeros(len(t), 3, dtype=F64), bias="b", rotation="Q", intrinsics="T")
    h = 1e-5
    R_imu = lambda times: rotation_of("so3xr3", spline.evaluate(times, derivatives=0).value) @ Q  # noqa: E731
    rate = ts.so3.log(R_imu(t - h).transpose(-1, -2) @ R_imu(t + h)) / (2 * h)  # body rate of the IMU frame
    expected = (est.triangular(INTRINSICS) @ rate.unsqueeze(-1)).squeeze(-1) + p["b"]
    assert torch.allclose(gyro.residuals(spline, p), expected, atol=1e-8, rtol=0)


def _measured(residual_factory, spline, t, params, g, noise=1.0):
    """Readings off the prediction by ``noise`` (1: far, so that residual-dependent Jacobian terms show)."""
    predicted = residual_factory(t, torch.zeros(len(t), 3, dtype=F64)).residuals(spline, params)
    return predicted + noise * torch.randn(predicted.shape, generator=g, dtype=F64)


CALIBRATIONS = {
    "all": {},
    "lever only": dict(rotation=None, intrinsics=None),
    "rotation and intrinsics": dict(lever_arm=None),
}


@pytest.mark.parametrize("calibration", list(CALIBRATIONS))
@pytest.mark.parametrize("kind", ["so3xr3", "se3"])
def test_accelerometer_jacobians_match_finite_differences(kind, calibration):
    knots, spline_kwargs, spline, t, g = _case(kind, seed=3, order=5)
    params = _params()
    names = CALIBRATIONS[calibration]
    factory = lambda times, measured: _accelerometer(times + 0.003, measured, **names)  # noqa: E731
    residual = _accelerometer(t, _measured(factory, spline, t, params, g), **names)
    lin = residual.linearize(spline, params)
    fd = fd_knot_jacobian(residual, kind, knots, spline_kwargs, params)
    analytic = dense_knot_jacobian(lin, spline.num_knots)
    scale = max(1.0, float(fd.abs().max()))
    assert torch.allclose(analytic, fd, atol=2e-8 * scale, rtol=1e-7), float((analytic - fd).abs().max())
    assert set(lin.parameter_jacobians) == set(residual.parameter_names())
    for name, J in lin.parameter_jacobians.items():
        if name == "Q":
            expected = _fd_rotation_jacobian(residual, spline, params, name)
        else:
            expected = fd_parameter_jacobian(residual, spline, params, name)
        scale = max(1.0, float(expected.abs().max()))
        assert torch.allclose(J, expected, atol=1e-7 * scale, rtol=1e-6), (name, float((J - expected).abs().max()))


@pytest.mark.parametrize("kind", ["so3xr3", "se3"])
def test_gyroscope_jacobians_match_finite_differences(kind):
    knots, spline_kwargs, spline, t, g = _case(kind, seed=4)
    params = _params()
    kwargs = dict(bias="b", rotation="Q", intrinsics="T", time_offset="tau")
    factory = lambda times, measured: est.GyroscopeResidual(times, measured, **kwargs)  # noqa: E731
    residual = est.GyroscopeResidual(t - 0.003, _measured(factory, spline, t - 0.003, params, g), **kwargs)
    lin = residual.linearize(spline, params)
    fd = fd_knot_jacobian(residual, kind, knots, spline_kwargs, params)
    assert torch.allclose(dense_knot_jacobian(lin, spline.num_knots), fd, atol=2e-8 * max(1.0, float(fd.abs().max())))
    for name, J in lin.parameter_jacobians.items():
        expected = (_fd_rotation_jacobian if name == "Q" else fd_parameter_jacobian)(residual, spline, params, name)
        assert torch.allclose(J, expected, atol=1e-7 * max(1.0, float(expected.abs().max())), rtol=1e-6), name


def test_calibration_needs_a_three_axis_gyroscope():
    spline = make_spline("so2", random_knots("so2", 6))
    t = torch.tensor([1.0], dtype=F64)
    with pytest.raises(ValueError, match="3-axis"):
        est.Problem(
            spline, [est.GyroscopeResidual(t, torch.zeros(1, 1, dtype=F64), rotation="Q")], {"Q": torch.eye(3, dtype=F64)}
        )
    with pytest.raises(TypeError, match="parameter name"):
        est.AccelerometerResidual(t, torch.zeros(1, 3, dtype=F64), lever_arm=torch.zeros(3))


# ---- parameter spaces ---------------------------------------------------------------------------
@pytest.mark.parametrize("x", [[0.3, -0.2, 9.7], [1.0, 0.0, 0.0], [0.0, -2.0, 0.1]])
def test_sphere_retraction_local_coordinates_and_tangent_jacobian(x):
    x = torch.tensor(x, dtype=F64)
    space = est.Sphere()
    B = est.parameters.tangent_basis(x)
    assert torch.allclose(B.T @ B, torch.eye(2, dtype=F64), atol=1e-14) and float((x @ B).abs().max()) < 1e-12
    h = torch.tensor([0.3, -0.2], dtype=F64)
    y = space.retract(x, h)
    assert float(y.norm()) == pytest.approx(float(x.norm()), rel=1e-14)
    assert torch.allclose(space.local(y, x), h, atol=1e-12)  # the inverse of the retraction
    # The tangent Jacobian of r(x) = x (identity differential coordinates) is d retract / dh at 0.
    fd = torch.stack([(space.retract(x, e * 1e-6) - space.retract(x, -e * 1e-6)) / 2e-6 for e in torch.eye(2, dtype=F64)], -1)
    assert torch.allclose(space.tangent_jacobian(x, torch.eye(3, dtype=F64)), fd, atol=1e-9)


def test_sphere_local_coordinates_of_opposite_and_nearly_opposite_vectors():
    """local(v, r) is h with Exp(B(r) h) r = v and |h| = the angle between r and v (closed form
    θ = atan2(|r × v|, r·v)): π for v = −c·r, where the axis is B(r)'s first; nearly opposite
    vectors give |h| → π continuously, finite, with retract(r, h) = v."""
    space = est.Sphere()
    r = torch.tensor([0.3, -1.2, 9.7], dtype=F64)
    B = est.parameters.tangent_basis(r)
    for c in (1.0, 0.5, 3.0):
        h = space.local(-c * r, r)
        assert torch.allclose(h, torch.tensor([math.pi, 0.0], dtype=F64), atol=1e-15)
        assert torch.allclose(space.retract(r, h), -r, atol=1e-13)
    axis = B @ torch.tensor([0.6, 0.8], dtype=F64)  # a unit vector ⊥ r
    for eps in (1e-3, 1e-6, 1e-9, 1e-11, 1e-12, 1e-13, 1e-15):
        theta = math.pi - eps
        v = ts.so3.exp(axis * theta) @ r
        h = space.local(v, r)
        assert bool(torch.isfinite(h).all())
        assert float(h.norm()) == pytest.approx(theta, abs=2e-12)  # continuous in |h| up to the antipode
        assert torch.allclose(space.retract(r, h), v, atol=1e-10)
        if eps >= 1e-11:  # away from the cut locus the axis is the closed form's
            assert torch.allclose(h, theta * torch.tensor([0.6, 0.8], dtype=F64), atol=1e-4)
    assert bool(torch.isfinite(space.local_jacobian(-r, r)).all())  # finite (forward-mode AD) at the antipode


def test_rotation_space_round_trip_and_checks():
    space = est.Rotation()
    h = torch.tensor([0.1, 0.5, -0.3], dtype=F64)
    assert torch.allclose(space.local(space.retract(Q, h), Q), h, atol=1e-12)
    with pytest.raises(ValueError, match="rotation"):
        space.standardize(2 * torch.eye(3, dtype=F64), "Q")
    with pytest.raises(ValueError, match="zero vector"):
        est.Sphere().standardize(torch.zeros(3, dtype=F64), "g")
    assert torch.allclose(
        est.Sphere(9.81).standardize(torch.tensor([0.0, 0.0, 2.0], dtype=F64), "g")[2], torch.tensor(9.81, dtype=F64)
    )


def _calibration_problem(kind="so3xr3", seed=5, noise=1.0):
    """Every calibration parameter in one problem: readings generated at ``_params`` (plus noise),
    the gyroscope with its own bias and intrinsics; poses pin the trajectory."""
    knots, _, spline, t, g = _case(kind, seed=seed, count=80)
    params = _params()
    params.update(bg=torch.tensor([0.01, 0.02, -0.01], dtype=F64), Tg=INTRINSICS.flip(0).clone())
    factory = lambda times, measured: _accelerometer(times + 0.003, measured)  # noqa: E731
    accel = _accelerometer(t, _measured(factory, spline, t, params, g, noise))
    gyro_kwargs = dict(bias="bg", rotation="Q", intrinsics="Tg", time_offset="tau")
    gyro_factory = lambda times, measured: est.GyroscopeResidual(times, measured, **gyro_kwargs)  # noqa: E731
    gyro = est.GyroscopeResidual(t - 0.003, _measured(gyro_factory, spline, t - 0.003, params, g, noise), **gyro_kwargs)
    pose_t = torch.linspace(spline.t0, spline.t_max, 15, dtype=F64)
    pose = est.PoseResidual(pose_t, spline.evaluate(pose_t, derivatives=0).value)
    spaces = {"gravity": est.Sphere(), "Q": "rotation"}
    return spline, [accel, gyro, pose], params, spaces


def test_problem_tangent_sizes_and_normal_equations_match_autograd():
    spline, residuals, params, spaces = _calibration_problem()
    problem = est.Problem(spline, residuals, params, spaces=spaces)
    sizes = {n: sl.stop - sl.start for n, sl in problem.parameter_slices().items()}
    assert sizes == {"b": 3, "gravity": 2, "lever": 3, "Q": 3, "T": 6, "tau": 1, "bg": 3, "Tg": 6}
    assert problem.num_extra == 27
    _, analytic = problem.linearize("analytic")
    _, autograd = problem.linearize("autograd")
    Ha, Hb = analytic.dense(), autograd.dense()
    assert torch.allclose(Ha, Hb, atol=1e-9 * float(Ha.abs().max()), rtol=0)
    assert torch.allclose(analytic.gradient, autograd.gradient, atol=1e-9 * float(analytic.gradient.abs().max()), rtol=0)


def test_solver_steps_stay_on_the_manifolds_and_reach_the_minimum():
    spline, residuals, params, spaces = _calibration_problem(seed=6, noise=0.01)
    truth = {n: v.clone() for n, v in params.items()}  # recovery within the reported std: test_calibration_fit.py
    up = torch.tensor([0.0, 0.0, float(GRAVITY.norm())], dtype=F64)  # the true magnitude, another direction
    start = {**params, "gravity": up, "Q": torch.eye(3, dtype=F64)}
    start.update(lever=torch.zeros(3, dtype=F64), T=torch.tensor(est.IDENTITY_INTRINSICS, dtype=F64))
    problem = est.Problem(spline, residuals, start, spaces=spaces)
    result = est.solve(problem, max_iterations=40)
    assert result.converged and result.cost < 1e-3 * result.initial_cost
    assert float(problem.parameters["gravity"].norm()) == pytest.approx(float(GRAVITY.norm()), rel=1e-12)
    Qe = problem.parameters["Q"]
    assert torch.allclose(Qe.T @ Qe, torch.eye(3, dtype=F64), atol=1e-12) and float(torch.linalg.det(Qe)) > 0
    assert float(ts.so3.log(Qe @ truth["Q"].T).norm()) < 0.05  # from 0.54 rad at the start
    # At the minimum the tangent gradient vanishes: no step along the sphere or the rotation helps.
    _, normal = problem.linearize()
    assert float(normal.gradient.abs().max()) < 1e-6 * max(1.0, result.cost)


def test_spaces_are_checked():
    spline, residuals, params, _ = _calibration_problem()
    with pytest.raises(ValueError, match="unknown parameters"):
        est.Problem(spline, residuals, params, spaces={"nope": "sphere"})
    with pytest.raises(ValueError, match="unknown space"):
        est.Problem(spline, residuals, params, spaces={"gravity": "torus"})
    with pytest.raises(ValueError, match="rotation"):
        est.Problem(spline, residuals, {**params, "Q": torch.ones(3, 3, dtype=F64)}, spaces={"Q": "rotation"})
