"""Dropped rows (sensor dropouts), argument checking and the errors of residuals and problems."""

import math

import pytest
import torch

import torchspline as ts
import torchspline.estimation as est

from .helpers import (
    F64,
    INITIAL,
    TRUTH,
    imu_pose_residuals,
    interior_times,
    knot_errors,
    make_spline,
    perturbed_copy,
    random_knots,
    synthetic_data,
    truth_spline,
)


def _spline(kind, seed=1, batch=None):
    knots = random_knots(kind, 8, seed=seed)
    if batch:
        knots = tuple(k.expand(batch, *k.shape).clone() for k in knots)
    return make_spline(kind, knots, order=4, dt=0.5, t0=0.2)


# ---- non-finite rows -----------------------------------------------------------------------------
def test_rows_with_nan_time_or_measurement_are_dropped():
    g = torch.Generator().manual_seed(0)
    M = 10
    t = torch.linspace(0.3, 2.0, M, dtype=F64)
    measured = torch.randn(M, 3, generator=g, dtype=F64)
    t[2] = math.nan
    measured[5, 1] = math.nan
    measured[7, 0] = math.inf
    A = torch.randn(M, 3, 3, generator=g, dtype=F64)
    W = A @ A.transpose(-1, -2) + torch.eye(3, dtype=F64) * torch.arange(1, M + 1, dtype=F64)[:, None, None]
    res = est.GyroscopeResidual(t, measured, information=W, bias="b")
    keep = torch.tensor([i not in (2, 5, 7) for i in range(M)])
    assert res.num_dropped == 3 and len(res) == 7
    assert torch.equal(res.times, t[keep]) and torch.equal(res.measured, measured[keep])
    assert torch.equal(res.information, W[keep])  # per-measurement W filtered with the same rows
    spline = _spline("so3")
    params = {"b": torch.zeros(3, dtype=F64)}
    r = res.residuals(spline, params)
    assert r.shape == (7, 3) and bool(torch.isfinite(r).all())
    lin = res.linearize(spline, params)
    assert torch.equal(lin.information, W[keep])
    expected = 0.5 * torch.einsum("mi,mij,mj->", r, W[keep], r)
    assert float(res.cost(r)) == pytest.approx(float(expected), rel=1e-13)
    # Shared information is not filtered (one matrix for all rows).
    assert est.GyroscopeResidual(t, measured, information=W[0]).information.shape == (1, 3, 3)


def test_nan_rows_in_pose_and_quaternion_measurements():
    spline = _spline("se3")
    t = torch.linspace(0.3, 2.0, 5, dtype=F64)
    T = spline.evaluate(t, 0).value.clone()
    T[1, 0, 3] = math.nan
    res = est.PoseResidual(t, T)
    assert res.num_dropped == 1 and torch.allclose(res.residuals(spline, {}), torch.zeros(4, 6, dtype=F64), atol=1e-10)
    q = ts.so3.to_quaternion(T[..., :3, :3].nan_to_num(0.0))
    q[3] = math.nan
    assert est.OrientationResidual(t, q).num_dropped == 1


def test_solver_with_dropped_rows_recovers_the_truth():
    """Noise-free IMU data with dropouts (NaN stamps and readings holding garbage in the other
    fields): the remaining rows still determine everything."""
    truth = truth_spline("so3xr3", num_knots=10)
    data = synthetic_data(truth, "so3xr3", imu_rate=100.0, pose_rate=10.0)
    g = torch.Generator().manual_seed(9)
    M = len(data["imu_t"])
    rows = torch.randperm(M, generator=g)[:12]
    data["imu_t"][rows[:4]] = math.nan
    data["gyro"][rows[4:8], 2] = math.nan
    data["gyro"][rows[:4]] = 1e6  # garbage next to a NaN stamp
    data["accel"][rows[8:], 0] = math.nan
    spline = perturbed_copy(truth, "so3xr3")
    residuals = imu_pose_residuals(data, "so3xr3")
    assert [r.num_dropped for r in residuals] == [8, 8, 0]
    problem = est.Problem(spline, residuals, parameters={k: v.clone() for k, v in INITIAL.items()})
    result = est.solve(problem)
    assert result.converged and result.cost < 1e-14
    assert max(knot_errors(spline, truth, "so3xr3")) < 1e-8
    assert max(float((problem.parameters[n] - TRUTH[n]).abs().max()) for n in TRUTH) < 1e-8


def test_solver_with_a_block_whose_rows_were_all_dropped():
    """A sensor that dropped out for the whole window leaves an empty residual block (0 rows after
    filtering); the problem must still linearize and solve with the other blocks.

    Fails at the time of writing: Problem.linearize → BandedNormalEquations.add raises
    RuntimeError at normal_equations.py line 59 (``.reshape(M, -1)`` with M = 0)."""
    truth = truth_spline("so3xr3", num_knots=10)
    data = synthetic_data(truth, "so3xr3", imu_rate=100.0, pose_rate=10.0)
    empty = est.GyroscopeResidual(
        torch.full((3,), math.nan, dtype=F64), torch.zeros(3, 3, dtype=F64), bias="b_g", name="dead gyro"
    )
    assert len(empty) == 0 and empty.num_dropped == 3
    params = {"b_g": torch.zeros(3, dtype=F64)}
    assert empty.residuals(truth, params).shape == (0, 3)
    assert empty.linearize(truth, params).knot_jacobian.shape == (0, 4, 3, 6)
    spline = perturbed_copy(truth, "so3xr3")
    with pytest.warns(est.EmptyResidualWarning, match=r"residuals\[3\] \(dead gyro\) has no usable measurements"):
        problem = est.Problem(
            spline, imu_pose_residuals(data, "so3xr3") + [empty], parameters={k: v.clone() for k, v in INITIAL.items()}
        )
    assert problem.residual_costs()["dead gyro"] == 0.0
    result = est.solve(problem)
    assert result.converged
    assert max(knot_errors(spline, truth, "so3xr3")) < 1e-8


def test_a_problem_whose_measurements_are_all_nan_warns_and_does_not_converge():
    """Nothing to fit: the problem warns (per empty block, and that none has a row), and solve()
    leaves the initial guess with converged = False instead of reporting a converged fit."""
    spline = _spline("se3")
    t = torch.linspace(0.3, 2.0, 5, dtype=F64)
    nan = torch.full((5, 4, 4), math.nan, dtype=F64)
    with pytest.warns(est.EmptyResidualWarning) as caught:
        problem = est.Problem(spline, [est.PoseResidual(t, nan, name="mocap")])
    messages = [str(w.message) for w in caught]
    assert messages == [
        "residuals[0] (mocap) has no usable measurements (all 5 of its measurements were dropped as non-finite): it "
        "constrains nothing",
        "no residual block has a usable measurement: solve() has nothing to fit and returns the initial guess (converged = False)",
    ]
    before = spline.knots.clone()
    result = est.solve(problem)
    assert not result.converged and result.termination.startswith("no measurements")
    assert torch.equal(spline.knots, before) and result.iterations == []


# ---- measured values: rotations, transforms ----------------------------------------------------------
def test_measured_rotations_must_be_rotations():
    """A pose or orientation measurement whose rotation is not one (scaled by 3, a reflection, a
    wrong last row, a zero quaternion) is an error naming the measurement, as a knot would be."""
    t = torch.linspace(0.3, 2.0, 5, dtype=F64)
    se3 = _spline("se3")
    T = se3.evaluate(t, 0).value.clone()
    scaled = T.clone()
    scaled[2, :3, :3] *= 3
    with pytest.raises(
        ValueError, match=r"^PoseResidual: the rotation block of measurement 2 is not a rotation: max \|RᵀR − I\| = 8 > 1e-06"
    ):
        est.PoseResidual(t, scaled)
    scaled[0] = math.nan  # a dropped row does not shift the index named
    with pytest.raises(ValueError, match="measurement 2 is not a rotation"):
        est.PoseResidual(t, scaled)
    flipped = T.clone()
    flipped[4, :3, 0] *= -1
    with pytest.raises(ValueError, match=r"the rotation block of measurement 4 is a reflection \(det = -1\)"):
        est.PoseResidual(t, flipped)
    bottom = T.clone()
    bottom[1, 3, 0] = 0.2
    with pytest.raises(
        ValueError, match=r"measurement 1 is not a rigid transform: its last row differs from \[0, 0, 0, 1\] by 0.2"
    ):
        est.PoseResidual(t, bottom)
    R = T[:, :3, :3].clone()
    R[3] *= 3
    with pytest.raises(ValueError, match=r"^attitude: measurement 3 is not a rotation"):
        est.OrientationResidual(t, R, name="attitude")
    q = ts.so3.to_quaternion(T[:, :3, :3])
    q[1] = 0.0
    with pytest.raises(ValueError, match="measurement 1 is the zero quaternion, not a rotation"):
        est.OrientationResidual(t, q)
    q[1] = math.nan  # a dropout
    assert est.OrientationResidual(t, 2 * q).num_dropped == 1  # (unnormalized quaternions are normalized)
    # A (3, 3) pose is an SO(3) rotation or an SE(2) transform: checked against the spline's kind.
    so3, se2 = _spline("so3"), _spline("se2")
    R = so3.evaluate(t, 0).value.clone()
    R[0] *= 3
    res = est.PoseResidual(t, R)
    with pytest.raises(ValueError, match="PoseResidual: measurement 0 is not a rotation"):
        est.Problem(so3, [res])
    with pytest.raises(ValueError, match="PoseResidual: measurement 0 is not a rotation"):
        res.residuals(so3, {})
    P = se2.evaluate(t, 0).value.clone()
    est.Problem(se2, [est.PoseResidual(t, P)])  # SE(2) values pass
    P[3, 2, 2] = 2.0
    with pytest.raises(ValueError, match=r"measurement 3 is not a rigid transform: its last row differs from \[0, 0, 1\]"):
        est.PoseResidual(t, P).linearize(se2, {})


def test_measurement_value_checks_follow_unchecked():
    """Under ts.unchecked() the rotation checks are skipped (the shapes still are not)."""
    t = torch.linspace(0.3, 2.0, 5, dtype=F64)
    T = _spline("se3").evaluate(t, 0).value.clone()
    T[2, :3, :3] *= 3
    with ts.unchecked():
        assert len(est.PoseResidual(t, T)) == 5
        with pytest.raises(ValueError, match="pose measurements must be"):
            est.PoseResidual(t, torch.zeros(5, dtype=F64))


# ---- measurement shapes and types ------------------------------------------------------------------
def test_measurement_shape_errors():
    t = torch.linspace(0.3, 2.0, 4, dtype=F64)
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        est.GyroscopeResidual(t, torch.zeros(4, 4, dtype=F64))
    with pytest.raises(ValueError):
        est.AccelerometerResidual(t, torch.zeros(4, 3, 1, dtype=F64))
    with pytest.raises(ValueError, match="4 times but 3"):
        est.GyroscopeResidual(t, torch.zeros(3, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"shape \(M,\)"):
        est.GyroscopeResidual(t.reshape(2, 2), torch.zeros(4, 3, dtype=F64))
    with pytest.raises(TypeError, match="floating"):
        est.GyroscopeResidual(torch.arange(4), torch.zeros(4, 3, dtype=F64))
    with pytest.raises(TypeError, match="floating"):
        est.GyroscopeResidual(t, torch.zeros(4, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="rotations or"):
        est.OrientationResidual(t, torch.zeros(4, 3, 4, dtype=F64))
    with pytest.raises(ValueError):
        est.VelocityResidual(t, torch.zeros(4, 3, 1, dtype=F64))
    with pytest.raises(ValueError):
        est.PoseResidual(t, torch.zeros(4, dtype=F64))
    with pytest.raises(ValueError, match="gravity"):
        est.AccelerometerResidual(t, torch.zeros(4, 3, dtype=F64), gravity=torch.zeros(4, dtype=F64))
    with pytest.raises(TypeError, match="RobustLoss"):
        est.GyroscopeResidual(t, torch.zeros(4, 3, dtype=F64), loss=lambda s: s)


def test_measurements_that_do_not_fit_the_spline_kind():
    t = torch.linspace(0.3, 2.0, 4, dtype=F64)
    se3, so3 = _spline("se3"), _spline("so3")
    with pytest.raises(ValueError, match="pose measurements"):
        est.PoseResidual(t, torch.eye(3, dtype=F64).expand(4, 3, 3)).residuals(se3, {})
    with pytest.raises(ValueError, match="pose measurements"):
        est.PoseResidual(t, torch.eye(4, dtype=F64).expand(4, 4, 4)).linearize(so3, {})
    with pytest.raises(ValueError, match="components"):
        est.VelocityResidual(t, torch.zeros(4, 3, dtype=F64)).residuals(se3, {})
    with pytest.raises(ValueError, match="components"):
        est.AccelerationResidual(t, torch.zeros(4, 6, dtype=F64)).linearize(so3, {})
    # The planar kinds: SE(2) and SO(3) values are both 3×3, the spline's kind decides.
    se2, so2 = _spline("se2"), _spline("so2")
    with pytest.raises(ValueError, match="pose measurements"):
        est.PoseResidual(t, torch.eye(3, dtype=F64).expand(4, 3, 3)).residuals(so2, {})
    with pytest.raises(ValueError, match="pose measurements"):
        est.PoseResidual(t, torch.eye(2, dtype=F64).expand(4, 2, 2)).linearize(so3, {})
    with pytest.raises(ValueError, match=r"\(M, 2, 2\)"):
        est.OrientationResidual(t, torch.eye(3, dtype=F64).expand(4, 3, 3)).residuals(se2, {})
    with pytest.raises(ValueError, match=r"\(M, 3, 3\)"):
        est.OrientationResidual(t, torch.eye(2, dtype=F64).expand(4, 2, 2)).residuals(so3, {})
    with pytest.raises(ValueError, match="angular velocity has 1 components"):
        est.GyroscopeResidual(t, torch.zeros(4, 3, dtype=F64)).residuals(so2, {})
    with pytest.raises(ValueError, match="angular velocity has 3 components"):
        est.GyroscopeResidual(t, torch.zeros(4, 1, dtype=F64)).linearize(se3, {})
    with pytest.raises(ValueError, match="2-D positions"):
        est.PositionResidual(t, torch.zeros(4, 3, dtype=F64)).residuals(se2, {})
    with pytest.raises(ValueError, match="components"):
        est.VelocityResidual(t, torch.zeros(4, 6, dtype=F64)).residuals(se2, {})


@pytest.mark.parametrize(
    "cls,kind",
    [
        (est.GyroscopeResidual, "rd"),
        (est.AccelerometerResidual, "so3"),
        (est.AccelerometerResidual, "rd"),
        (est.OrientationResidual, "rd"),
        (est.PositionResidual, "so3"),
        (est.AccelerometerResidual, "se2"),
        (est.AccelerometerResidual, "so2"),
        (est.PositionResidual, "so2"),
    ],
)
def test_unsupported_spline_kind_raises_type_error(cls, kind):
    t = torch.linspace(0.3, 2.0, 4, dtype=F64)
    measured = torch.eye(3, dtype=F64).expand(4, 3, 3) if cls is est.OrientationResidual else torch.zeros(4, 3, dtype=F64)
    res = cls(t, measured, **({"gravity": torch.zeros(3, dtype=F64)} if cls is est.AccelerometerResidual else {}))
    spline = _spline(kind)
    with pytest.raises(TypeError, match="defined for"):
        res.residuals(spline, {})
    with pytest.raises(TypeError, match="defined for"):
        res.linearize(spline, {})
    with pytest.raises(TypeError):
        est.Problem(spline, [res]).linearize()


# ---- information matrices --------------------------------------------------------------------------
def test_information_errors():
    t = torch.linspace(0.3, 2.0, 4, dtype=F64)
    m = torch.zeros(4, 3, dtype=F64)
    bad = torch.eye(3, dtype=F64)
    bad[0, 1] = 0.5
    with pytest.raises(ValueError, match="symmetric"):
        est.GyroscopeResidual(t, m, information=bad)
    per_row = torch.eye(3, dtype=F64).repeat(4, 1, 1)
    per_row[2, 1, 0] = 0.3
    with pytest.raises(ValueError, match="symmetric"):
        est.GyroscopeResidual(t, m, information=per_row)
    with pytest.raises(ValueError, match="semi-definite"):
        est.GyroscopeResidual(t, m, information=torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=F64)))
    with pytest.raises(ValueError, match="semi-definite"):
        est.GyroscopeResidual(t, m, information=-2.0)
    with pytest.raises(ValueError, match="non-finite"):
        est.GyroscopeResidual(t, m, information=torch.tensor([1.0, math.nan, 1.0], dtype=F64))
    for shape in ((2,), (3, 2), (5, 3, 3), (4, 3)):
        with pytest.raises(ValueError, match="information must be"):
            est.GyroscopeResidual(t, m, information=torch.ones(shape, dtype=F64))


# ---- time range ----------------------------------------------------------------------------------
def test_times_outside_the_spline_range():
    spline = _spline("so3")  # valid [0.2, 2.7]
    assert (spline.t0, spline.t_max) == (0.2, pytest.approx(2.7))
    m = torch.zeros(3, 3, dtype=F64)
    late = est.GyroscopeResidual(torch.tensor([0.5, 1.0, 2.9], dtype=F64), m)
    early = est.GyroscopeResidual(torch.tensor([0.1, 1.0, 2.0], dtype=F64), m)
    for res in (late, early):
        with pytest.raises(est.TimeOutOfRange, match="outside"):
            res.residuals(spline, {})
        with pytest.raises(est.TimeOutOfRange):
            res.linearize(spline, {})
        assert math.isinf(est.Problem(spline, [res]).cost())
        with pytest.raises(est.TimeOutOfRange):
            est.solve(est.Problem(spline, [res]))
    assert issubclass(est.TimeOutOfRange, ValueError)
    # In range on their own, pushed out by the time offset.
    shifted = est.GyroscopeResidual(torch.tensor([0.5, 1.0, 2.65], dtype=F64), m, time_offset="tau")
    assert shifted.residuals(spline, {"tau": torch.tensor([0.04], dtype=F64)}).shape == (3, 3)
    with pytest.raises(est.TimeOutOfRange):
        shifted.residuals(spline, {"tau": torch.tensor([0.06], dtype=F64)})
    problem = est.Problem(spline, [shifted], parameters={"tau": torch.tensor([0.06], dtype=F64)})
    assert math.isinf(problem.cost())
    # A finite but overflowing cost is refused by the solver up front.
    huge = est.GyroscopeResidual(torch.tensor([0.5, 1.0], dtype=F64), torch.full((2, 3), 1e200, dtype=F64))
    with pytest.raises(ValueError, match="initial cost"):
        est.solve(est.Problem(spline, [huge]))
    # The range ends are valid.
    est.GyroscopeResidual(torch.tensor([spline.t0, spline.t_max], dtype=F64), torch.zeros(2, 3, dtype=F64)).residuals(spline, {})


# ---- problems ------------------------------------------------------------------------------------
def test_problem_errors():
    spline = _spline("so3")
    t = interior_times(spline, 5, torch.Generator().manual_seed(0))
    gyro = est.GyroscopeResidual(t, torch.zeros(5, 3, dtype=F64), bias="b_g", time_offset="tau")
    with pytest.raises(ValueError, match=r"not given: \['b_g', 'tau'\]"):
        est.Problem(spline, [gyro])
    with pytest.raises(ValueError, match="not given"):
        est.Problem(spline, [gyro], parameters={"b_g": torch.zeros(3)})
    with pytest.raises(ValueError, match="batch shape"):
        est.Problem(_spline("so3", batch=2), [gyro], parameters={"b_g": torch.zeros(3), "tau": torch.zeros(1)})
    with pytest.raises(ValueError, match="at least one"):
        est.Problem(spline, [])
    with pytest.raises(ValueError, match="fixed"):
        est.Problem(spline, [gyro], parameters={"b_g": torch.zeros(3), "tau": torch.zeros(1)}, fixed=["gravity"])
    with pytest.raises(ValueError, match="non-finite"):
        est.Problem(spline, [gyro], parameters={"b_g": torch.tensor([0.0, math.nan, 0.0]), "tau": torch.zeros(1)})
    with pytest.raises(ValueError, match="jacobians"):
        est.Problem(spline, [gyro], parameters={"b_g": torch.zeros(3), "tau": torch.zeros(1)}).linearize("finite")


def test_problem_copies_parameters_and_folds_a_pending_step():
    """Parameters are copied (the caller's tensors are not modified), converted to the spline's
    dtype and flattened; a trainable spline's pending δ is folded into its knots first."""
    knots = random_knots("so3", 8, seed=4)
    spline = ts.SO3Spline(knots[0], order=4, dt=0.5, t0=0.2, trainable=True)
    with torch.no_grad():
        spline.delta.normal_(0.0, 0.1)
    before = spline.knots.detach().clone()
    t = interior_times(spline, 30, torch.Generator().manual_seed(0))
    omega = spline.evaluate(t, 1).velocity.detach()
    b = torch.zeros(3, dtype=torch.float32)
    problem = est.Problem(
        spline,
        [est.GyroscopeResidual(t, omega + 0.1, bias="b"), est.OrientationResidual(t, spline.evaluate(t, 0).value.detach())],
        parameters={"b": b},
    )
    assert torch.count_nonzero(spline.delta) == 0
    assert torch.allclose(spline.knots, before, atol=1e-12)
    assert problem.parameters["b"].dtype == F64
    result = est.solve(problem)
    assert result.converged
    assert torch.count_nonzero(b) == 0
    assert torch.allclose(problem.parameters["b"], torch.full((3,), 0.1, dtype=F64), atol=1e-8)  # ω̃ = ω + b
    assert torch.allclose(spline.knots, before, atol=1e-8)
