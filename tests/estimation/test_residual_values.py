"""Residual values against independent oracles: finite differences of the spline's value for the
IMU models, the time-offset sign convention, quaternion measurements, robust losses."""

import pytest
import torch

import torchspline as ts
import torchspline.estimation as est

from .helpers import (
    F64,
    GRAVITY,
    PLANAR,
    interior_times,
    make_residual,
    make_spline,
    random_knots,
    rotation_of,
    world_acceleration,
)


def _spline(kind, seed=1):
    return make_spline(kind, random_knots(kind, 9, seed=seed, rot_step=0.45, pos_step=0.6), order=4, dt=0.5, t0=0.2)


@pytest.mark.parametrize("kind", ["so3", "se3", "so3xr3", "se2", "so2"])
def test_gyroscope_residual_is_body_rate_minus_reading_plus_bias(kind):
    """ω from central differences of the rotation, Log(R(t−h)ᵀ R(t+h)) / 2h: r = ω − ω̃ + b_g
    (planar kinds: the yaw rate, (M, 1), and a (1,) bias)."""
    spline = _spline(kind)
    g = torch.Generator().manual_seed(0)
    t = interior_times(spline, 15, g)
    m = 1 if kind in PLANAR else 3
    measured = torch.randn(15, m, generator=g, dtype=F64)
    b = torch.tensor([0.1, -0.2, 0.3][:m], dtype=F64)
    res = est.GyroscopeResidual(t, measured, bias="b")
    h = 1e-5
    R = lambda tt: rotation_of(kind, spline.evaluate(tt, derivatives=0).value)  # noqa: E731
    log = ts.so2.log if kind in PLANAR else ts.so3.log
    omega = log(R(t - h).transpose(-1, -2) @ R(t + h)) / (2 * h)
    assert torch.allclose(res.residuals(spline, {"b": b}), omega - measured + b, atol=1e-7, rtol=0)


@pytest.mark.parametrize("kind", ["se3", "so3xr3"])  # the accelerometer kinds (3-D rigid motion)
def test_accelerometer_residual_is_specific_force_minus_reading_plus_bias(kind):
    """p̈ from second differences of the spline's position p(t): r = R(t)ᵀ (p̈ + g) − ã + b_a, with
    g pointing up (a resting IMU reads +g in the body frame)."""
    spline = _spline(kind)
    g = torch.Generator().manual_seed(1)
    t = interior_times(spline, 15, g)
    measured = torch.randn(15, 3, generator=g, dtype=F64)
    b = torch.tensor([0.1, -0.2, 0.3], dtype=F64)
    res = est.AccelerometerResidual(t, measured, bias="b", gravity="g")
    h = 1e-4
    value = lambda tt: spline.evaluate(tt, derivatives=0).value  # noqa: E731
    p = lambda tt: value(tt)[..., :3, 3]  # noqa: E731
    p_ddot = (p(t + h) - 2 * p(t) + p(t - h)) / h**2
    R = value(t)[..., :3, :3]
    expected = (R.transpose(-1, -2) @ (p_ddot + GRAVITY).unsqueeze(-1)).squeeze(-1) - measured + b
    assert torch.allclose(res.residuals(spline, {"b": b, "g": GRAVITY}), expected, atol=2e-6, rtol=0)
    # The helpers' generator of accelerometer data uses the same kinematics (checked here for SE3).
    assert torch.allclose(world_acceleration(kind, spline.evaluate(t, derivatives=2)), p_ddot, atol=2e-6, rtol=0)


def test_accelerometer_at_rest_reads_gravity_up():
    """A constant pose: the specific force is Rᵀ g (the accelerometer at rest measures +g up)."""
    R = ts.so3.exp(torch.tensor([0.3, -0.5, 0.2], dtype=F64)).expand(6, 3, 3)
    spline = ts.SO3xR3Spline(R, torch.ones(6, 3, dtype=F64), order=4, dt=0.5, trainable=False)
    t = torch.tensor([0.1, 0.7, 1.3], dtype=F64)
    res = est.AccelerometerResidual(t, torch.zeros(3, 3, dtype=F64), gravity=GRAVITY)
    expected = (R[0].T @ GRAVITY).expand(3, 3)
    assert torch.allclose(res.residuals(spline, {}), expected, atol=1e-12, rtol=0)


@pytest.mark.parametrize(
    "name,kind",
    [
        ("gyroscope", "so3"),
        ("accelerometer", "se3"),
        ("pose", "se3"),
        ("orientation", "so3xr3"),
        ("velocity", "rd"),
        ("acceleration", "so3xr3"),
        ("position", "se3"),
        ("gyroscope", "se2"),
        ("pose", "so2"),
        ("orientation", "se2"),
        ("position", "se2"),
        ("acceleration", "so2"),
    ],
)
def test_time_offset_compares_stamp_t_with_spline_at_t_plus_tau(name, kind):
    """A residual stamped t with offset τ equals the same residual without offset stamped t + τ."""
    spline = _spline(kind)
    res_tau, params = make_residual(name, kind, spline, torch.Generator().manual_seed(4), time_offset="tau", tau=0.03)
    shifted = type(res_tau)(
        res_tau.times + 0.03,
        res_tau.measured,
        **{key: getattr(res_tau, key) for key in ("bias", "gravity") if hasattr(res_tau, key)},
    )
    plain = {k: v for k, v in params.items() if k != "tau"}
    assert torch.allclose(res_tau.residuals(spline, params), shifted.residuals(spline, plain), atol=1e-12, rtol=0)
    # …and the offset is really used (the residuals change with τ).
    moved = {**params, "tau": torch.tensor([0.0], dtype=F64)}
    assert not torch.allclose(res_tau.residuals(spline, params), res_tau.residuals(spline, moved), atol=1e-4)


def test_orientation_residual_accepts_quaternions():  # quaternions: 3-D rotations only
    spline = _spline("so3")
    g = torch.Generator().manual_seed(2)
    t = interior_times(spline, 8, g)
    R = ts.so3.exp(torch.randn(8, 3, generator=g, dtype=F64))
    q = ts.so3.to_quaternion(R) * torch.linspace(0.5, 3.0, 8, dtype=F64)[:, None]  # not normalized
    a = est.OrientationResidual(t, R).residuals(spline, {})
    b = est.OrientationResidual(t, q).residuals(spline, {})
    assert torch.allclose(a, b, atol=1e-12, rtol=0)
    assert torch.allclose(a, ts.so3.log(spline.evaluate(t, 0).value @ R.transpose(-1, -2)), atol=1e-12, rtol=0)


@pytest.mark.parametrize("kind", ["so3", "se3", "so3xr3", "rd", "se2", "so2"])
def test_pose_residual_definition(kind):
    """SE3 (SE2) Log(T T̃⁻¹); SO3xR3 [p − p̃, Log(R R̃ᵀ)]; SO3 (SO2) Log(R R̃ᵀ); Rd p − p̃."""
    spline = _spline(kind)
    g = torch.Generator().manual_seed(3)
    t = interior_times(spline, 8, g)
    X = spline.evaluate(t, 0).value
    xi = 0.5 * torch.randn(8, 6, generator=g, dtype=F64)
    if kind == "se3":
        measured, expected = ts.se3.exp(-xi) @ X, xi
    elif kind == "so3xr3":
        measured = ts.se3.from_rotation_translation(ts.so3.exp(-xi[:, 3:]) @ X[..., :3, :3], X[..., :3, 3] - xi[:, :3])
        expected = xi
    elif kind == "so3":
        measured, expected = ts.so3.exp(-xi[:, 3:]) @ X, xi[:, 3:]
    elif kind == "se2":
        measured, expected = ts.se2.exp(-xi[:, 3:]) @ X, xi[:, 3:]
    elif kind == "so2":
        measured, expected = ts.so2.exp(-xi[:, 5:]) @ X, xi[:, 5:]
    else:
        measured, expected = X - xi[:, :3], xi[:, :3]
    assert torch.allclose(est.PoseResidual(t, measured).residuals(spline, {}), expected, atol=1e-12, rtol=0)


def test_cost_and_information():
    """cost = ½ Σ ρ(rᵀ W r) with W per measurement, shared, diagonal or scalar."""
    spline = _spline("so3")
    g = torch.Generator().manual_seed(5)
    t = interior_times(spline, 6, g)
    measured = torch.randn(6, 3, generator=g, dtype=F64)
    A = torch.randn(6, 3, 3, generator=g, dtype=F64)
    W = A @ A.transpose(-1, -2) + torch.eye(3, dtype=F64)
    r = est.GyroscopeResidual(t, measured).residuals(spline, {})
    for info, W_full in (
        (None, torch.eye(3, dtype=F64).expand(6, 3, 3)),
        (4.0, 4 * torch.eye(3, dtype=F64).expand(6, 3, 3)),
        (torch.tensor([1.0, 2.0, 3.0], dtype=F64), torch.diag(torch.tensor([1.0, 2.0, 3.0], dtype=F64)).expand(6, 3, 3)),
        (W[0], W[0].expand(6, 3, 3)),
        (W, W),
    ):
        res = est.GyroscopeResidual(t, measured, information=info)
        s = torch.einsum("mi,mij,mj->m", r, W_full, r)
        assert torch.allclose(res.squared_norms(r), s, atol=1e-12, rtol=0)
        assert float(res.cost(r)) == pytest.approx(0.5 * float(s.sum()), rel=1e-13)
        huber = est.GyroscopeResidual(t, measured, information=info, loss=est.HuberLoss(1.5))
        assert float(huber.cost(r)) == pytest.approx(0.5 * float(est.HuberLoss(1.5).rho(s).sum()), rel=1e-13)


# ---- robust losses -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "loss", [est.TrivialLoss(), est.HuberLoss(0.7), est.HuberLoss(2.0), est.CauchyLoss(0.5), est.CauchyLoss(3.0)], ids=repr
)
def test_robust_weight_is_the_derivative_of_rho(loss):
    s = torch.cat((torch.linspace(0.0, 20.0, 201, dtype=F64)[1:], torch.tensor([1e3, 1e6], dtype=F64)))
    s = s[(s - 0.49).abs() > 1e-3]  # Huber(0.7) kink at δ² = 0.49
    s = s[(s - 4.0).abs() > 1e-3]  # Huber(2) kink
    h = 1e-6 * s.clamp_min(1.0)
    fd = (loss.rho(s + h) - loss.rho(s - h)) / (2 * h)
    assert torch.allclose(loss.weight(s), fd, rtol=1e-6, atol=1e-9)
    assert torch.allclose(loss.rho(torch.zeros(1, dtype=F64)), torch.zeros(1, dtype=F64))
    assert torch.all(loss.weight(s) <= 1.0) and torch.all(loss.weight(s) > 0)
    # Small residuals: ρ(s) ≈ s (all losses agree with least squares near zero).
    tiny = torch.tensor([1e-8], dtype=F64)
    assert float(loss.rho(tiny)) == pytest.approx(1e-8, rel=1e-6)


def test_robust_loss_closed_forms():
    s = torch.tensor([0.25, 4.0, 9.0, 100.0], dtype=F64)
    assert torch.allclose(est.HuberLoss(2.0).rho(s), torch.tensor([0.25, 4.0, 2 * 2 * 3 - 4, 2 * 2 * 10 - 4], dtype=F64))
    assert torch.allclose(est.CauchyLoss(2.0).rho(s), 4 * torch.log1p(s / 4))
    assert torch.allclose(est.CauchyLoss(2.0).weight(s), 1 / (1 + s / 4))
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError):
            est.HuberLoss(bad)
        with pytest.raises(ValueError):
            est.CauchyLoss(bad)
