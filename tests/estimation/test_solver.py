"""Solver recovery on synthetic IMU + pose data generated from a ground-truth spline: exact
recovery without noise (LM and Gauss–Newton), statistically consistent estimates with noise,
robust losses against gross outliers, and the solver's bookkeeping (log, callback, table)."""

import math

import pytest
import torch

import torchspline.estimation as est

from .helpers import (
    F64,
    INITIAL,
    TRUTH,
    imu_pose_residuals,
    knot_errors,
    perturbed_copy,
    synthetic_data,
    truth_spline,
)

SIGMA = {"gyro": 0.01, "accel": 0.05, "pos": 0.01, "rot": 0.005}
# The problems here fuse gyroscope, accelerometer and pose residuals: only the kinds of 3-D rigid
# motion (SO3xR3, SE3) have an accelerometer model, so the planar kinds are not in these lists.


def initial_parameters():
    return {k: v.clone() for k, v in INITIAL.items()}


def build(kind, sigma=None, gyro_loss=None, data=None, num_knots=16, **data_kwargs):
    """Truth, initial guess and problem; 16 knots (1.3 s at dt = 0.1) and 200 Hz IMU by default."""
    truth = truth_spline(kind, num_knots=num_knots)
    if data is None:
        data = synthetic_data(truth, kind, sigma=sigma, **data_kwargs)
    spline = perturbed_copy(truth, kind)
    problem = est.Problem(spline, imu_pose_residuals(data, kind, sigma, gyro_loss), parameters=initial_parameters())
    return truth, spline, problem


def parameter_errors(problem):
    return {name: float((problem.parameters[name] - TRUTH[name]).abs().max()) for name in TRUTH}


def test_synthetic_data_matches_the_truth_through_the_residuals():
    """Sanity of the generator and of the sign conventions: at the truth every residual is zero."""
    for kind in ("so3xr3", "se3"):
        truth = truth_spline(kind)
        data = synthetic_data(truth, kind)
        assert float(data["imu_t"].min()) + float(TRUTH["tau"]) > truth.t0
        assert float(data["imu_t"].max()) + float(TRUTH["tau"]) < truth.t_max
        problem = est.Problem(truth, imu_pose_residuals(data, kind), parameters={k: v.clone() for k, v in TRUTH.items()})
        assert problem.cost() < 1e-24
        # …and τ matters: without it the IMU residuals are far from zero.
        problem.parameters["tau"].zero_()
        assert problem.cost() > 1e-2


@pytest.mark.parametrize("kind", ["so3xr3", "se3"])
def test_noise_free_recovery_levenberg_marquardt(kind):
    truth, spline, problem = build(kind, num_knots=12, imu_rate=150.0)
    initial_angle, initial_position = knot_errors(spline, truth, kind)
    assert initial_angle > 0.05 and initial_position > 0.05
    result = est.solve(problem)
    assert result.converged, result.termination
    assert result.cost < 1e-14 < result.initial_cost
    angle, position = knot_errors(spline, truth, kind)
    assert angle < 1e-8 and position < 1e-8, (angle, position)
    errors = parameter_errors(problem)
    assert max(errors.values()) < 1e-8, errors
    assert errors["tau"] < 1e-10  # 4 ms recovered to well below a nanosecond


@pytest.mark.parametrize("kind", ["so3xr3", "se3"])
def test_noise_free_recovery_gauss_newton(kind):
    truth, spline, problem = build(kind, num_knots=12, imu_rate=150.0)
    result = est.solve(problem, "gauss-newton")
    assert result.converged, result.termination
    assert all(it.accepted and it.damping == 0.0 for it in result.iterations)
    angle, position = knot_errors(spline, truth, kind)
    assert angle < 1e-8 and position < 1e-8, (angle, position)
    assert max(parameter_errors(problem).values()) < 1e-8, parameter_errors(problem)


_NOISY = {}


def solved_noisy(kind):
    """The noisy problem of a kind, solved once per test session (shared by several tests)."""
    if kind not in _NOISY:
        truth, spline, problem = build(kind, sigma=SIGMA)
        _NOISY[kind] = truth, spline, problem, est.solve(problem)
    return _NOISY[kind]


@pytest.fixture(scope="module")
def noisy_so3xr3():
    return solved_noisy("so3xr3")


@pytest.mark.parametrize("kind", ["so3xr3", "se3"])
def test_noisy_estimates_are_within_their_standard_errors(kind):
    """Errors within 4 standard errors, the standard errors taken from the inverse Gauss–Newton
    matrix (the Cramér–Rao covariance with information = 1/σ²) at the solution."""
    truth, spline, problem, result = solved_noisy(kind)
    assert result.converged, result.termination
    _, normal = problem.linearize()
    covariance = torch.linalg.inv(normal.dense())
    n_knots = spline.num_knots * problem.knot_dim
    for name, offset in problem.offsets.items():
        size = problem.parameters[name].numel()
        sd = covariance.diagonal()[n_knots + offset : n_knots + offset + size].sqrt()
        z = (problem.parameters[name] - TRUTH[name]) / sd
        assert float(z.abs().max()) < 4.0, (name, z.tolist(), sd.tolist())
    # The standard errors are small enough for this to mean something.
    tau = n_knots + problem.offsets["tau"]
    assert float(covariance[tau, tau].sqrt()) < 1e-4  # τ to ≪ its 4 ms value
    angle, position = knot_errors(spline, truth, kind)
    assert angle < 0.02 and position < 0.05, (angle, position)


@pytest.mark.parametrize("kind", ["so3xr3", "se3"])
def test_noisy_final_cost_is_half_the_degrees_of_freedom(kind):
    """E[½ χ²] = (n − p)/2 at the least-squares optimum (n residual scalars, p parameters)."""
    _, _, problem, result = solved_noisy(kind)
    n = sum(len(r) * r.dim for r in problem.residuals)
    p = problem.num_variables
    assert p == problem.spline.num_knots * 6 + 10
    expected = (n - p) / 2
    assert abs(result.cost - expected) < 0.15 * expected, (result.cost, expected)
    assert result.cost == pytest.approx(problem.cost(), rel=1e-12)


@pytest.fixture(scope="module")
def outlier_data():
    """The noisy data of `noisy_so3xr3` with 5 % gross gyroscope outliers (a consistent ~1 rad/s
    glitch), and the plain least-squares solution on it."""
    truth = truth_spline("so3xr3")
    data = synthetic_data(truth, "so3xr3", sigma=SIGMA)
    g = torch.Generator().manual_seed(77)
    M = len(data["imu_t"])
    rows = torch.randperm(M, generator=g)[: M // 20]
    data["gyro"][rows] += torch.tensor([0.8, -0.6, 0.5], dtype=F64) + 0.3 * torch.randn(len(rows), 3, generator=g, dtype=F64)
    _, _, plain = build("so3xr3", sigma=SIGMA, data=data)
    assert est.solve(plain).converged
    return data, plain


@pytest.mark.parametrize("loss", [est.HuberLoss(3.0), est.CauchyLoss(3.0)], ids=repr)
def test_robust_loss_resists_gyroscope_outliers(noisy_so3xr3, outlier_data, loss):
    """The plain loss drags the gyro bias off by ~0.05 rad/s; Huber / Cauchy on the gyroscope
    residual stay near the outlier-free estimate."""
    _, _, clean_problem, _ = noisy_so3xr3
    data, plain = outlier_data
    _, _, robust = build("so3xr3", sigma=SIGMA, data=data, gyro_loss=loss)
    result = est.solve(robust)
    assert result.converged, result.termination
    plain_error = float((plain.parameters["b_g"] - TRUTH["b_g"]).norm())
    robust_error = float((robust.parameters["b_g"] - TRUTH["b_g"]).norm())
    assert plain_error > 0.03
    assert robust_error < 0.15 * plain_error, (robust_error, plain_error)
    # Close to what the same noise without outliers gives (its standard error is ≈ 0.002 per axis).
    assert float((robust.parameters["b_g"] - clean_problem.parameters["b_g"]).norm()) < 0.004
    # The reported cost is the robust one.
    assert result.cost == pytest.approx(robust.cost(), rel=1e-12)


# ---- small problems: alternatives and bookkeeping --------------------------------------------------
def small_problem(kind="so3xr3", gyro_loss=None, num_knots=10, imu_rate=100.0, **kwargs):
    truth = truth_spline(kind, num_knots=num_knots)
    data = synthetic_data(truth, kind, imu_rate=imu_rate, pose_rate=10.0)
    spline = perturbed_copy(truth, kind)
    problem = est.Problem(spline, imu_pose_residuals(data, kind, None, gyro_loss), parameters=initial_parameters(), **kwargs)
    return truth, spline, problem


@pytest.mark.parametrize("derivatives", ["recursive", "product"])
def test_autograd_jacobians_give_the_same_solution(derivatives):
    _, spline_a, analytic = small_problem(num_knots=8, imu_rate=60.0)
    result_a = est.solve(analytic, max_iterations=3)
    _, spline_b, autograd = small_problem(num_knots=8, imu_rate=60.0)
    result_b = est.solve(autograd, max_iterations=3, jacobians="autograd", derivatives=derivatives)
    assert [it.cost for it in result_a.iterations] == pytest.approx([it.cost for it in result_b.iterations], rel=1e-8, abs=1e-14)
    for name in TRUTH:
        assert torch.allclose(analytic.parameters[name], autograd.parameters[name], atol=1e-9, rtol=0)
    assert torch.allclose(spline_a.rotations, spline_b.rotations, atol=1e-9, rtol=0)


def test_fixed_parameters_are_held():
    truth, spline, problem = small_problem(fixed=["gravity"])
    problem.parameters["gravity"].copy_(TRUTH["gravity"])
    assert problem.num_extra == 7 and "gravity" not in problem.offsets
    result = est.solve(problem)
    assert result.converged
    assert torch.equal(problem.parameters["gravity"], TRUTH["gravity"])
    assert max(parameter_errors(problem).values()) < 1e-8
    assert max(knot_errors(spline, truth, "so3xr3")) < 1e-8


@pytest.mark.parametrize("loss", [None, est.HuberLoss(0.5), est.CauchyLoss(0.5)], ids=repr)
@pytest.mark.parametrize("kind", ["so3xr3", "se3"])
def test_gradient_is_the_derivative_of_the_cost(kind, loss):
    """g = Σ ρ'(s) Jᵀ W r equals central differences of Problem.cost along each variable, with the
    knots moved by Problem.apply_step (left steps) — robust weights and extras included."""
    _, _, problem = small_problem(kind, gyro_loss=loss, num_knots=8, imu_rate=60.0)
    problem.parameters["tau"].fill_(0.002)
    cost, normal = problem.linearize()
    assert cost == pytest.approx(problem.cost(), rel=1e-12)
    g = normal.gradient
    n = problem.num_variables
    assert g.shape == (n,)
    rng = torch.Generator().manual_seed(0)
    columns = torch.cat((torch.randperm(n - problem.num_extra, generator=rng)[:12], torch.arange(n - problem.num_extra, n)))
    h = 1e-6
    for i in columns.tolist():
        values = []
        for sign in (1.0, -1.0):
            saved = problem.state()
            step = torch.zeros(n, dtype=F64)
            step[i] = sign * h
            problem.apply_step(step)
            values.append(problem.cost())
            problem.restore(saved)
        fd = (values[0] - values[1]) / (2 * h)
        assert fd == pytest.approx(float(g[i]), rel=1e-5, abs=1e-5 * max(1.0, float(g.abs().max()))), i
    assert problem.cost() == pytest.approx(cost, rel=1e-14)  # restore() really restored


def test_iteration_log_and_callback():
    _, _, problem = small_problem()
    calls = []
    result = est.solve(problem, callback=calls.append, max_iterations=50)
    assert result.converged
    assert calls == result.iterations and len(calls) >= 3
    assert [it.iteration for it in result.iterations] == list(range(1, len(calls) + 1))
    previous = result.initial_cost
    for it in result.iterations:
        assert it.seconds >= 0 and math.isfinite(it.gradient_max) and it.damping > 0
        if it.accepted:
            assert it.cost < previous and it.cost_change == pytest.approx(previous - it.cost, rel=1e-9, abs=1e-300)
            assert math.isfinite(it.step_norm) and it.step_norm > 0
            previous = it.cost
    assert result.cost == previous
    assert result.num_iterations == sum(it.accepted for it in result.iterations)
    assert result.seconds >= sum(it.seconds for it in result.iterations) * 0.99
    table = result.table().splitlines()
    assert len(table) == 1 + len(result.iterations)
    assert table[0].split() == ["iter", "cost", "change", "|step|", "|grad|max", "damping", "ok", "s", "solve", "cost", "lin."]
    for it in result.iterations:  # the split is of the iteration's own time
        parts = (it.solve_seconds, it.cost_seconds, it.linearize_seconds)
        assert all(x >= 0 for x in parts) and sum(parts) <= it.seconds * (1 + 1e-9) + 1e-9
        assert (it.linearize_seconds > 0) == it.accepted  # the normal equations at an accepted step
    assert table[1].split()[0] == "1" and table[1].split()[6] in ("y", "n")


def test_max_iterations_stops_unconverged():
    _, _, problem = small_problem()
    calls = []
    result = est.solve(problem, max_iterations=2, callback=calls.append)
    assert not result.converged and "max_iterations" in result.termination
    assert len(result.iterations) == 2 == len(calls)
    assert result.cost < result.initial_cost
    result = est.solve(problem, max_iterations=0)
    assert not result.converged and result.iterations == [] and result.cost == result.initial_cost


def test_verbose_prints(capsys):
    _, _, problem = small_problem()
    est.solve(problem, max_iterations=2, verbose=True)
    out = capsys.readouterr().out
    assert "initial cost" in out and out.count("iter ") == 2


def test_unobservable_parameter():
    """A parameter no residual uses: Gauss–Newton meets a singular system; Levenberg–Marquardt's
    clamped diagonal damping keeps it solvable and leaves the parameter where it was."""
    truth, _, problem = small_problem()
    problem = est.Problem(
        problem.spline, problem.residuals, parameters={**initial_parameters(), "unused": torch.ones(2, dtype=F64)}
    )
    with pytest.raises(est.NotPositiveDefinite):
        est.solve(problem, "gauss-newton")
    result = est.solve(problem)
    assert result.converged
    assert torch.equal(problem.parameters["unused"], torch.ones(2, dtype=F64))
    assert max(parameter_errors(problem).values()) < 1e-8


def test_solver_argument_errors():
    _, _, problem = small_problem()
    with pytest.raises(ValueError, match="method"):
        est.solve(problem, "newton")
    with pytest.raises(ValueError, match="jacobians"):
        est.solve(problem, jacobians="numeric")
    with pytest.raises(ValueError, match="product"):
        est.solve(problem, derivatives="product")  # analytic Jacobians are the recursive ones
    with pytest.raises(ValueError, match="max_iterations"):
        est.solve(problem, max_iterations=-1)


def test_rejected_steps_restore_the_state_and_raise_the_damping():
    """Orientation-only problem started 2 rad away with almost no damping: Levenberg–Marquardt
    rejects some steps (the model overshoots on SO(3)); a rejected step leaves the variables and
    the cost as they were and increases λ; it still converges to the truth."""
    import torchspline as ts

    from .helpers import make_spline, random_knots, random_rotvecs

    truth = make_spline("so3", random_knots("so3", 8, seed=1, rot_step=0.4), order=4, dt=0.5, t0=0.0)
    t = torch.linspace(truth.t0, truth.t_max, 40, dtype=F64)
    g = torch.Generator().manual_seed(1)
    spline = make_spline("so3", (ts.so3.exp(random_rotvecs(8, g, 2.0, 2.0)) @ truth.knots,), order=4, dt=0.5, t0=0.0)
    problem = est.Problem(spline, [est.OrientationResidual(t, truth.evaluate(t, 0).value)])
    seen = []
    result = est.solve(problem, initial_damping=1e-9, max_iterations=100, callback=lambda it: seen.append((it, problem.cost())))
    assert result.converged, result.termination
    rejected = [i for i, (it, _) in enumerate(seen) if not it.accepted]
    assert rejected, "the test needs at least one rejected step"
    previous_cost, previous_damping = result.initial_cost, 1e-9
    for it, cost_now in seen:
        assert cost_now == pytest.approx(it.cost, rel=1e-12)  # the variables match the logged cost
        if not it.accepted:
            assert it.cost == previous_cost and it.damping > previous_damping
            assert it.cost_change < 0
        previous_cost, previous_damping = it.cost, it.damping
    error = float(ts.so3.log(spline.knots @ truth.knots.transpose(-1, -2)).norm(dim=-1).max())
    assert error < 1e-7


def test_residual_costs_by_name():
    _, _, problem = small_problem()
    problem.residuals.append(
        est.PoseResidual(problem.residuals[2].times, problem.residuals[2].measured, name="GyroscopeResidual")
    )
    costs = problem.residual_costs()
    assert set(costs) == {"GyroscopeResidual", "AccelerometerResidual", "PoseResidual"}
    assert sum(costs.values()) == pytest.approx(problem.cost(), rel=1e-12)
    assert costs["GyroscopeResidual"] == pytest.approx(
        float(problem.residuals[0].cost(problem.residuals[0].residuals(problem.spline, problem.parameters)))
        + costs["PoseResidual"],
        rel=1e-12,
    )


def test_chunked_linearization_equals_one_chunk(monkeypatch):
    """Linearizing in chunks of 7 measurements (several per segment, chunks across segments) gives
    the same normal equations and cost as whole blocks."""
    _, _, problem = small_problem()
    monkeypatch.setattr(est.Problem, "LINEARIZE_CHUNK", None)
    cost, whole = problem.linearize()
    monkeypatch.setattr(est.Problem, "LINEARIZE_CHUNK", 7)
    cost_chunked, chunked = problem.linearize()
    assert cost_chunked == pytest.approx(cost, rel=1e-13)
    for name in ("band", "B", "C", "g_knots", "g_extra"):
        a, b = getattr(chunked, name), getattr(whole, name)
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12 * float(b.abs().max())), name
