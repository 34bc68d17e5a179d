"""The fused native residual kernels (torchspline.estimation.fused) against the torch path.

The oracle is the torch linearization — the residual classes' analytic Jacobians, checked against
finite differences in test_residual_jacobians.py, accumulated by BandedNormalEquations.add — of the
same problem: every entry of the normal equations and the cost must agree to 1e-12 (relative to the
largest entry), for every residual type the kernels take, both rigid-body kinds, free and fixed
parameters of every role (bias, gravity as a direction or a vector, lever arm, IMU rotation,
intrinsics, time offset), each robust loss, and shared and per-measurement information.
"""

from __future__ import annotations

import math

import pytest
import torch

import torchspline as ts
import torchspline.estimation as est
from torchspline.estimation import fused

from .helpers import F64, GRAVITY, interior_times, make_spline, offset_measurement, random_knots

pytestmark = pytest.mark.skipif(not ts.native_available(), reason="the native kernels are not built")

KINDS = ("so3xr3", "se3")
LOSSES = {"none": None, "huber": est.HuberLoss(1.5), "cauchy": est.CauchyLoss(2.0)}


def _problem(
    kind, *, order=5, loss=None, per_row_information=False, full_model=True, fixed=(), gravity="sphere", seed=0, count=40,
    shuffled=True,
):  # fmt: skip
    """A problem with one block of each fused residual type on a random spline, measurements offset
    from the truth (large residuals) and every parameter away from its neutral value; ``count``
    measurements per block, in random order or (``shuffled=False``) sorted in time."""
    g = torch.Generator().manual_seed(seed)
    spline = make_spline(kind, random_knots(kind, 14, seed=seed), order=order, dt=0.2, t0=0.1)

    def times():
        t = interior_times(spline, count, g, margin=0.1)
        return t if shuffled else t.sort().values

    def information(m):
        if not per_row_information:
            return torch.tensor([4.0, 9.0, 1.0, 2.0, 3.0, 5.0][:m], dtype=F64)
        A = torch.randn(count, m, m, generator=g, dtype=F64)
        return A @ A.transpose(-1, -2) + m * torch.eye(m, dtype=F64)

    tau = 0.004
    params = {
        "tau": torch.tensor([tau], dtype=F64),
        "b_g": torch.tensor([0.03, -0.02, 0.05], dtype=F64),
        "b_a": torch.tensor([0.3, -0.2, 0.1], dtype=F64),
        "gravity": GRAVITY.clone(),
    }
    spaces = {"gravity": gravity}
    sensor = {}
    if full_model:
        params["lever"] = torch.tensor([0.05, -0.03, 0.08], dtype=F64)
        params["Q"] = ts.so3.exp(torch.tensor([0.1, -0.2, 0.15], dtype=F64))
        params["T_g"] = torch.tensor([1.02, 0.01, 0.98, -0.02, 0.015, 1.01], dtype=F64)
        params["T_a"] = torch.tensor([0.99, -0.01, 1.03, 0.02, 0.01, 0.97], dtype=F64)
        spaces["Q"] = "rotation"
        sensor = {"rotation": "Q"}
    blocks = []
    for name in ("orientation", "position", "pose"):
        t = times()
        measured = offset_measurement(name, kind, spline, t, g)
        cls = {"orientation": est.OrientationResidual, "position": est.PositionResidual, "pose": est.PoseResidual}[name]
        m = 6 if name == "pose" else 3
        blocks.append(cls(t - tau, measured, information=information(m), time_offset="tau", name=name))
    t = times()
    gyro = offset_measurement("gyroscope", kind, spline, t, g)
    blocks.append(
        est.GyroscopeResidual(
            t - tau,
            gyro,
            bias="b_g",
            time_offset="tau",
            information=information(3),
            loss=loss,
            intrinsics="T_g" if full_model else None,
            name="gyroscope",
            **sensor,
        )  # fmt: skip
    )
    t = times()
    accel = offset_measurement("accelerometer", kind, spline, t, g)
    blocks.append(
        est.AccelerometerResidual(
            t - tau,
            accel,
            bias="b_a",
            gravity="gravity",
            time_offset="tau",
            information=information(3),
            loss=loss,
            lever_arm="lever" if full_model else None,
            intrinsics="T_a" if full_model else None,
            name="accelerometer",
            **sensor,
        )  # fmt: skip
    )
    return est.Problem(spline, blocks, params, fixed=fixed, spaces=spaces)


def _torch_path(problem):
    """The same problem linearized by the torch residual classes (the fused kernels switched off)."""
    problem._fused = lambda res: False
    try:
        return problem.linearize(), problem.cost()
    finally:
        del problem._fused


def _assert_same(problem):
    assert all(problem._fused(res) for res in problem.residuals), "every block should take the fused kernels"
    (cost, normal), trial = problem.linearize(), problem.cost()
    (cost_t, normal_t), trial_t = _torch_path(problem)
    assert cost == pytest.approx(cost_t, rel=1e-12)
    assert trial == pytest.approx(trial_t, rel=1e-12)
    for name in ("band", "B", "C", "g_knots", "g_extra"):
        a, b = getattr(normal, name), getattr(normal_t, name)
        if b.numel():
            assert float((a - b).abs().max()) <= 1e-12 * float(b.abs().max()), name


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("loss", LOSSES)
def test_every_residual_type_and_role_matches_the_torch_path(kind, loss):
    _assert_same(_problem(kind, loss=LOSSES[loss]))


@pytest.mark.parametrize("kind", KINDS)
def test_per_measurement_information_order_4_and_a_free_gravity_vector(kind):
    _assert_same(_problem(kind, order=4, per_row_information=True, gravity="euclidean", seed=3))


@pytest.mark.parametrize("kind", KINDS)
def test_fixed_parameters_and_the_plain_model(kind):
    # Fixed parameters enter with their values but no columns; without lever arm, Q and T the
    # sensor is the body frame.
    _assert_same(_problem(kind, fixed=("tau", "b_a", "gravity", "Q"), seed=5))
    _assert_same(_problem(kind, full_model=False, seed=6))


@pytest.mark.parametrize("shuffled", [False, True])
def test_two_threads_sorted_and_unsorted_measurements(shuffled):
    # Blocks of 5000 measurements are split between two threads (each with its own share of knots
    # and a private window for the knots the shares have in common).
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        _assert_same(_problem("so3xr3", count=5000, shuffled=shuffled, seed=8))
    finally:
        torch.set_num_threads(previous)


def test_the_solver_reaches_the_same_estimate_on_both_paths():
    fused_problem = _problem("so3xr3", seed=2)
    torch_problem = _problem("so3xr3", seed=2)
    torch_problem._fused = lambda res: False
    a = est.solve(fused_problem, max_iterations=8)
    b = est.solve(torch_problem, max_iterations=8)
    assert a.cost == pytest.approx(b.cost, rel=1e-9)
    for name, value in fused_problem.parameters.items():
        torch.testing.assert_close(value, torch_problem.parameters[name], rtol=0, atol=1e-8)


def test_other_blocks_and_settings_take_the_torch_path():
    problem = _problem("so3xr3", full_model=False)
    assert all(problem._fused(res) for res in problem.residuals)
    velocity = est.VelocityResidual(problem.residuals[0].times, torch.zeros(len(problem.residuals[0]), 6, dtype=F64))
    assert not fused.applies(problem, velocity)  # not a fused type

    class OwnLoss(est.TrivialLoss):  # a user's loss: the kernels know only the library's three
        pass

    problem.residuals[3].loss = OwnLoss()
    assert not fused.applies(problem, problem.residuals[3])
    ts.set_kernels("torch")
    assert not any(problem._fused(res) for res in problem.residuals)
    ts.set_kernels("native")
    so3 = make_spline("so3", random_knots("so3", 10), order=4, dt=0.2, t0=0.1)
    gyro = est.GyroscopeResidual(interior_times(so3, 5, torch.Generator()), torch.zeros(5, 3, dtype=F64))
    assert not fused.applies(est.Problem(so3, [gyro]), gyro)  # an SO(3) spline: not a rigid-body kind


def test_a_time_offset_past_the_spline_gives_an_infinite_cost():
    problem = _problem("se3", full_model=False)
    problem.parameters["tau"].fill_(10.0)
    assert math.isinf(problem.cost())
    with pytest.raises(est.TimeOutOfRange):
        problem.linearize()


def _operator_arguments(problem, res):
    spline = problem.spline
    t = res.spline_times(spline, problem.parameters)
    start, u = spline.grid.locate(t)
    knots, d, K, points, coefficients, point_coefficients = fused._spline_tables(spline)
    values, slots, maps = fused._parameters(problem, res)
    normal = est.BandedNormalEquations(spline.num_knots, spline.tangent_dim, spline.order, problem.num_extra)
    return dict(
        band=normal.band, B=normal.B, C=normal.C, g_knots=normal.g_knots, g_extra=normal.g_extra, kind=0, residual=4,
        knots=knots, differences=d, pullback=K, points=points, coefficients=coefficients,
        point_coefficients=point_coefficients, start=start, u=u.contiguous(), measured=res.measured.contiguous(),
        W=res.information.contiguous(), params=values, slots=slots, maps=maps, loss=0, loss_scale=1.0, linearize=True,
        residuals=torch.empty(0, 0, dtype=F64),
    )  # fmt: skip


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda a: a.update(start=a["start"] + 100), "outside 0"),
        (lambda a: a.update(measured=a["measured"][:, :2].contiguous()), "measured must be"),
        (lambda a: a.update(u=a["u"][:-1].contiguous()), "u must be"),
        (lambda a: a["slots"].__setitem__((0, 0), 1000), "inside the E"),
        (lambda a: a.update(W=a["W"].expand(3, 3, 3).contiguous()), "W must be"),
        (lambda a: a.update(points=a["points"][:-1].contiguous()), "points must be"),
        (lambda a: a.update(band=a["band"][:, :-6].contiguous()), "band must be"),
        (lambda a: a.update(residual=7), "residual must be"),
        (lambda a: a.update(params=a["params"].float()), "params must be"),
        (lambda a: a.update(loss=1, loss_scale=-1.0), "loss_scale"),
        (lambda a: a.update(residuals=torch.zeros(5, 3, dtype=F64)), "residuals must be"),
    ],
)
def test_the_operator_rejects_bad_arguments_before_writing(change, message):
    problem = _problem("so3xr3", full_model=False)
    args = _operator_arguments(problem, problem.residuals[4])
    change(args)
    before = args["band"].clone()
    with pytest.raises(RuntimeError, match=message):
        torch.ops.torchspline.rigid_residual_add(**args)
    assert torch.equal(args["band"], before)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("loss", ["none", "huber"])
def test_the_misfit_aware_covariance_matches_the_torch_path(kind, loss):
    # Both passes (the probes' gradient, the segment scores) natively, chunk by chunk with the same
    # probes as the torch path: the same covariance and calibration.
    from torchspline.estimation.solver import misfit_uncertainty

    problem = _problem(kind, count=300, loss=LOSSES[loss], seed=4)
    est.solve(problem, max_iterations=3, covariance=False)
    native = misfit_uncertainty(problem, problem.linearize()[1], chunk=100)
    problem._fused = lambda res: False
    reference = misfit_uncertainty(problem, problem.linearize()[1], chunk=100)
    del problem._fused
    assert native.segments == reference.segments == 20
    scale = float(reference.covariance.abs().max())
    assert float((native.covariance - reference.covariance).abs().max()) <= 1e-9 * scale
    torch.testing.assert_close(native.kept, reference.kept, rtol=1e-9, atol=0)


@pytest.mark.parametrize("kind", KINDS)
def test_residual_values_and_block_costs_match_the_residual_classes(kind):
    problem = _problem(kind, loss=LOSSES["huber"], seed=9)
    costs = problem.residual_costs()
    for res in problem.residuals:
        r = problem.residual_values(res)
        torch.testing.assert_close(r, res.residuals(problem.spline, problem.parameters), rtol=0, atol=1e-12)
        assert costs[res.name] == pytest.approx(float(res.cost(res.residuals(problem.spline, problem.parameters))), rel=1e-12)
    accel = problem.residuals[-1]
    zero_arm = {**problem.parameters, "lever": torch.zeros(3, dtype=F64)}  # other values than the problem's
    torch.testing.assert_close(
        problem.residual_values(accel, zero_arm), accel.residuals(problem.spline, zero_arm), rtol=0, atol=1e-12
    )


def test_the_misfit_passes_with_two_threads():
    # Blocks of 5000 measurements: each thread sums its share's slice of the gradient and scores.
    from torchspline.estimation.solver import misfit_uncertainty

    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        problem = _problem("so3xr3", count=5000, shuffled=False, seed=10)
        est.solve(problem, max_iterations=2, covariance=False)
        native = misfit_uncertainty(problem, problem.linearize()[1], probes=4)
        problem._fused = lambda res: False
        reference = misfit_uncertainty(problem, problem.linearize()[1], probes=4)
    finally:
        torch.set_num_threads(previous)
    scale = float(reference.covariance.abs().max())
    assert float((native.covariance - reference.covariance).abs().max()) <= 1e-9 * scale
