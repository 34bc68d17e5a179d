"""Marginalization priors against the batch solution: exact for a linear problem, and a fixed point
of the window problem when marginalized at the batch optimum of a nonlinear one."""

import pytest
import torch

import torchspline as ts
import torchspline.estimation as est

from .helpers import F64, make_spline, random_knots


def _split(residual_factory, t, measured, t_split):
    """The measurements before t_split (dropped with the popped knots) and from t_split on."""
    early = t < t_split
    return residual_factory(t[early], measured[early]), residual_factory(t[~early], measured[~early])


def _rd_case():
    g = torch.Generator().manual_seed(0)
    truth = make_spline("rd", random_knots("rd", 14, seed=2), order=4, dt=0.3, t0=0.0)
    t = torch.linspace(truth.t0, truth.t_max, 90, dtype=F64)
    out = truth.evaluate(t, derivatives=1)
    position = out.value + 0.05 * torch.randn(out.value.shape, generator=g, dtype=F64)
    velocity = out.velocity + 0.1 * torch.randn(out.velocity.shape, generator=g, dtype=F64)
    start = truth.knots + torch.randn(truth.knots.shape, generator=g, dtype=F64)
    return truth, t, position, velocity, start


def test_marginalizing_a_linear_problem_reproduces_the_batch_solution():
    """R^d splines with position and velocity measurements: the cost is quadratic in the knots, so
    the window with the prior has exactly the batch solution on its knots; without it, not."""
    truth, t, position, velocity, start = _rd_case()
    k, dt, c = truth.order, truth.dt, 4
    batch = make_spline("rd", (start.clone(),), order=k, dt=dt, t0=0.0)
    make_position = lambda tt, x: est.PositionResidual(tt, x, information=400.0)  # noqa: E731
    make_velocity = lambda tt, x: est.VelocityResidual(tt, x, information=100.0)  # noqa: E731
    est.solve(est.Problem(batch, [make_position(t, position), make_velocity(t, velocity)]))

    t_split = truth.t0 + c * dt  # the popped knots' last segment ends here
    p_old, p_new = _split(make_position, t, position, t_split)
    v_old, v_new = _split(make_velocity, t, velocity, t_split)
    window = make_spline("rd", (start.clone(),), order=k, dt=dt, t0=0.0)
    prior = est.marginalize(est.Problem(window, [p_old, v_old]), c)
    assert prior.count == k - 1 and prior.first == 0
    window.pop_front(c)
    with_prior = make_spline("rd", (window.knots.clone(),), order=k, dt=dt, t0=window.t0)
    without = make_spline("rd", (window.knots.clone(),), order=k, dt=dt, t0=window.t0)
    est.solve(est.Problem(with_prior, [p_new, v_new, prior]))
    est.solve(est.Problem(without, [p_new, v_new]))
    assert torch.allclose(with_prior.knots, batch.knots[c:], atol=1e-9, rtol=0)
    assert float((without.knots - batch.knots[c:]).abs().max()) > 1e-3


def test_a_prior_taken_at_the_batch_optimum_keeps_it_for_knots_and_manifold_parameters():
    """SO(3)×R³ with a gyroscope bias, an accelerometer with a gravity direction (sphere) and an
    IMU rotation: marginalized at the batch optimum, the window problem is stationary there, so
    a solve from a perturbed start returns to the batch knots and parameters."""
    truth = make_spline("so3xr3", random_knots("so3xr3", 12, seed=4, rot_step=0.3, pos_step=0.2), order=4, dt=0.25, t0=0.0)
    g = torch.Generator().manual_seed(1)
    t = torch.linspace(truth.t0, truth.t_max, 160, dtype=F64)
    out = truth.evaluate(t, derivatives=2)
    gyro = out.velocity[:, 3:] + 0.02 + 0.01 * torch.randn(len(t), 3, generator=g, dtype=F64)
    R = out.value[:, :3, :3]
    force = (R.transpose(-1, -2) @ (out.acceleration[:, :3] + torch.tensor([0.0, 0.0, 9.81], dtype=F64)).unsqueeze(-1)).squeeze(
        -1
    )
    accel = force + 0.05 * torch.randn(len(t), 3, generator=g, dtype=F64)
    poses = truth.evaluate(t[::4], derivatives=0).value
    factories = [
        (lambda tt, x: est.GyroscopeResidual(tt, x, bias="b", rotation="Q", information=1e4), t, gyro),
        (lambda tt, x: est.AccelerometerResidual(tt, x, gravity="g", rotation="Q", information=400.0), t, accel),
        (lambda tt, x: est.PoseResidual(tt, x, information=1e4), t[::4], poses),
    ]
    params = {"b": torch.zeros(3, dtype=F64), "g": torch.tensor([0.1, 0.0, 9.81], dtype=F64), "Q": torch.eye(3, dtype=F64)}
    spaces = {"g": est.Sphere(9.81), "Q": "rotation"}
    batch_residuals = [f(tt, x) for f, tt, x in factories]
    batch = est.Problem(truth, batch_residuals, params, spaces=spaces)  # starts at the truth
    assert est.solve(batch, max_iterations=50, function_tolerance=1e-14).converged

    c = 3
    t_split = truth.t0 + c * truth.dt
    old, new = zip(*(_split(f, tt, x, t_split) for f, tt, x in factories))
    window = make_spline("so3xr3", (truth.rotations.clone(), truth.positions.clone()), order=4, dt=0.25, t0=0.0)
    prior = est.marginalize(est.Problem(window, list(old), batch.parameters, spaces=spaces), c)
    assert set(prior.parameter_names()) == {"b", "g", "Q"}
    window.pop_front(c)
    # Start the window away from the optimum: knots moved, parameters moved.
    delta = 0.01 * torch.randn(window.num_knots, 6, generator=g, dtype=F64)
    moved = ts.SO3xR3Spline(
        ts.so3.exp(delta[:, 3:]) @ window.rotations,
        window.positions + delta[:, :3],
        order=4,
        dt=0.25,
        t0=window.t0,
        trainable=False,
    )
    start = {
        "b": batch.parameters["b"] + 0.01,
        "g": est.Sphere(9.81).retract(batch.parameters["g"], torch.tensor([0.01, -0.01], dtype=F64)),
    }
    start["Q"] = ts.so3.exp(torch.tensor([0.01, 0.0, -0.01], dtype=F64)) @ batch.parameters["Q"]
    problem = est.Problem(moved, list(new) + [prior], start, spaces=spaces)
    result = est.solve(problem, max_iterations=50, function_tolerance=1e-15)
    assert result.converged
    assert torch.allclose(moved.positions, truth.positions[c:], atol=1e-7, rtol=0)
    assert float(ts.so3.log(moved.rotations @ truth.rotations[c:].transpose(-1, -2)).norm(dim=-1).max()) < 1e-7
    for name in ("b", "g", "Q"):
        assert torch.allclose(problem.parameters[name], batch.parameters[name], atol=1e-7, rtol=0), name
    # The prior's residual is differentiated exactly (its H*, g* are the first estimates):
    # its Jacobian matches central differences in the knots and in each parameter's tangent.
    lin = prior.linearize(moved, problem.parameters)
    h = 1e-6
    knots = (moved.rotations.clone(), moved.positions.clone())
    for j in range(prior.count):
        for i in range(6):
            e = torch.zeros(6, dtype=F64)
            e[i] = h
            r = [prior.residuals(_moved_knot(knots, j, sign * e, moved), problem.parameters)[0] for sign in (1, -1)]
            assert torch.allclose(lin.knot_jacobian[0, j, :, i], (r[0] - r[1]) / (2 * h), atol=1e-5, rtol=1e-6)
    for name, J in lin.parameter_jacobians.items():
        space = spaces.get(name, est.Euclidean())
        space = est.parameters.SPACES[space]() if isinstance(space, str) else space
        for i in range(J.shape[-1]):
            step = torch.zeros(J.shape[-1], dtype=F64)
            step[i] = h
            r = [
                prior.residuals(moved, {**problem.parameters, name: space.retract(problem.parameters[name], sign * step)})[0]
                for sign in (1, -1)
            ]
            assert torch.allclose(J[0, :, i], (r[0] - r[1]) / (2 * h), atol=1e-5, rtol=1e-6), name
    _, analytic = problem.linearize("analytic")
    _, autograd = problem.linearize("autograd")  # the prior takes its own linearization in both modes
    assert torch.allclose(analytic.dense(), autograd.dense(), rtol=1e-8, atol=1e-6 * float(analytic.dense().abs().max()))


def _moved_knot(knots, j, delta, like):
    """The spline with knot j moved on the left by delta = [δp, δφ]."""
    R, p = knots[0].clone(), knots[1].clone()
    R[j] = ts.so3.exp(delta[3:]) @ R[j]
    p[j] = p[j] + delta[:3]
    return ts.SO3xR3Spline(R, p, order=like.order, dt=like.dt, t0=like.t0, trainable=False)


def test_sphere_local_coordinates_follow_a_switch_of_the_tangent_basis():
    """Near |x_x| = |x_y| the helper axis of the sphere's tangent basis switches and the basis
    turns by 90°: local_jacobian carries a step at the current point into the reference's
    coordinates, so the prior still pulls the right way."""
    space = est.Sphere(9.81)
    reference = torch.tensor([0.011, 0.010, 9.81], dtype=F64)  # helper axis y
    value = torch.tensor([0.010, 0.011, 9.81], dtype=F64)  # helper axis x
    B_ref, B_val = est.parameters.tangent_basis(reference), est.parameters.tangent_basis(value)
    assert float((B_ref.T @ B_val - torch.eye(2, dtype=F64)).abs().max()) > 0.5  # the bases disagree
    J = space.local_jacobian(value, reference)
    assert torch.allclose(J, B_ref.T @ B_val, atol=1e-3)  # ≈ the change of basis (the points are close)
    h = torch.tensor([1e-6, 0.0], dtype=F64)
    fd = (space.local(space.retract(value, h), reference) - space.local(space.retract(value, -h), reference)) / 2e-6
    assert torch.allclose(J[:, 0], fd, atol=1e-7)


def test_marginalize_checks_what_it_is_given():
    truth, t, position, velocity, start = _rd_case()
    spline = make_spline("rd", (start.clone(),), order=4, dt=0.3, t0=0.0)
    everything = est.Problem(spline, [est.PositionResidual(t, position)])
    with pytest.raises(ValueError, match="reaches knot"):
        est.marginalize(everything, 2)
    with pytest.raises(ValueError, match="must keep k"):
        est.marginalize(everything, spline.num_knots)
    early = est.Problem(spline, [est.PositionResidual(t[t < 0.6], position[t < 0.6])])
    prior = est.marginalize(early, 2)
    short = make_spline("rd", (start[:2].clone(),), order=2, dt=0.3, t0=0.0)
    with pytest.raises(ValueError, match="needs a spline of at least"):
        prior.residuals(short, {})
