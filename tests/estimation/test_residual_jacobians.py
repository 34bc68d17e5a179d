"""Analytic residual Jacobians (knots and parameters) against central finite differences of
``residual.residuals`` with knots perturbed on the LEFT (X_n ← Exp(δ) X_n)."""

import pytest
import torch

import torchspline as ts
import torchspline.estimation as est

from .helpers import (
    CASES,
    F64,
    RESIDUAL_CLASSES,
    SUPPORTED,
    TANGENT,
    dense_knot_jacobian,
    fd_knot_jacobian,
    fd_parameter_jacobian,
    interior_times,
    make_residual,
    make_spline,
    random_knots,
)


def test_supported_kinds_are_what_the_classes_declare():
    for name, cls in RESIDUAL_CLASSES.items():
        declared = {kind for kind in ts.splines.kind_names() if cls.supports(ts.kind_by_name(kind, 3))}
        assert declared == set(SUPPORTED[name]), name


def _setup(name, kind, order, seed, time_offset=None, tau=0.0):
    N = order + 4
    knots = random_knots(kind, N, seed=seed, rot_step=0.45, pos_step=0.6)
    spline_kwargs = dict(order=order, dt=0.5, t0=0.2)
    spline = make_spline(kind, knots, **spline_kwargs)
    g = torch.Generator().manual_seed(100 + seed)
    residual, params = make_residual(name, kind, spline, g, count=10, time_offset=time_offset, tau=tau)
    return knots, spline_kwargs, spline, residual, params


@pytest.mark.parametrize("order", [4, 5])
@pytest.mark.parametrize("name,kind", CASES)
def test_knot_jacobian_matches_finite_differences(name, kind, order):
    knots, spline_kwargs, spline, residual, params = _setup(name, kind, order, seed=order)
    r = residual.residuals(spline, params)
    assert r.abs().max() > 0.3  # measurements are far from the truth
    lin = residual.linearize(spline, params)
    M, m = r.shape
    D = knots[0].shape[-1] if kind == "rd" else TANGENT[kind]
    assert lin.knot_jacobian.shape == (M, order, m, D)
    assert torch.equal(lin.start_index, spline.segment_start(residual.times))
    assert torch.allclose(lin.residual, r, atol=1e-12, rtol=0)
    fd = fd_knot_jacobian(residual, kind, knots, spline_kwargs, params)
    analytic = dense_knot_jacobian(lin, spline.num_knots)
    scale = max(1.0, float(fd.abs().max()))
    # Out-of-window columns are exactly zero in `analytic`; FD must agree there too.
    assert torch.allclose(analytic, fd, atol=2e-8 * scale, rtol=1e-7), float((analytic - fd).abs().max())


@pytest.mark.parametrize("name,kind", CASES)
def test_knot_jacobian_with_time_offset_matches_finite_differences(name, kind):
    """Blocks at the shifted times t + τ (and the start index of the shifted time)."""
    knots, spline_kwargs, spline, residual, params = _setup(name, kind, 4, seed=7, time_offset="tau", tau=0.003)
    lin = residual.linearize(spline, params)
    assert torch.equal(lin.start_index, spline.segment_start(residual.times + 0.003))
    fd = fd_knot_jacobian(residual, kind, knots, spline_kwargs, params)
    analytic = dense_knot_jacobian(lin, spline.num_knots)
    scale = max(1.0, float(fd.abs().max()))
    assert torch.allclose(analytic, fd, atol=2e-8 * scale, rtol=1e-7), float((analytic - fd).abs().max())


@pytest.mark.parametrize("order", [4, 5])
@pytest.mark.parametrize("name,kind", CASES)
def test_parameter_jacobians_match_finite_differences(name, kind, order):
    """Biases, gravity and the time offset τ (dr/dτ uses one more time derivative: the jerk for
    the accelerometer and the acceleration residual)."""
    _, _, spline, residual, params = _setup(name, kind, order, seed=20 + order, time_offset="tau", tau=0.003)
    lin = residual.linearize(spline, params)
    expected = {
        "orientation": set(),
        "position": set(),
        "pose": set(),
        "velocity": set(),
        "acceleration": set(),
        "gyroscope": {"b_g"},
        "accelerometer": {"b_a", "gravity"},
    }[name] | {"tau"}
    assert set(lin.parameter_jacobians) == expected == set(residual.parameter_names())
    M, m = lin.residual.shape
    for pname, J in lin.parameter_jacobians.items():
        assert J.shape == (M, m, params[pname].numel()), pname
        fd = fd_parameter_jacobian(residual, spline, params, pname, h=1e-6)
        scale = max(1.0, float(fd.abs().max()))
        assert torch.allclose(J, fd, atol=1e-7 * scale, rtol=1e-6), (pname, float((J - fd).abs().max()))


@pytest.mark.parametrize("kind", ["se3", "so3xr3"])  # the accelerometer kinds (3-D rigid motion)
def test_accelerometer_with_fixed_gravity_tensor(kind):
    """gravity given as a fixed (3,) tensor: no gravity parameter, same residual and knot Jacobian."""
    _, _, spline, named, params = _setup("accelerometer", kind, 4, seed=3)
    fixed = est.AccelerometerResidual(named.times, named.measured, bias="b_a", gravity=params["gravity"])
    assert fixed.parameter_names() == ["b_a"]
    a, b = named.linearize(spline, params), fixed.linearize(spline, {"b_a": params["b_a"]})
    assert set(b.parameter_jacobians) == {"b_a"}
    assert torch.allclose(a.residual, b.residual, atol=1e-13, rtol=0)
    assert torch.allclose(a.knot_jacobian, b.knot_jacobian, atol=1e-12, rtol=0)


# ---- why J_l⁻¹(r): large orientation / pose residuals --------------------------------------------
def _large_residual_case(kind, seed):
    knots = random_knots(kind, 8, seed=seed, rot_step=0.45, pos_step=0.6)
    spline_kwargs = dict(order=4, dt=0.5, t0=0.2)
    spline = make_spline(kind, knots, **spline_kwargs)
    g = torch.Generator().manual_seed(seed)
    t = interior_times(spline, 10, g)
    value = spline.evaluate(t, derivatives=0).value
    axis = torch.nn.functional.normalize(torch.randn(10, 3, generator=g, dtype=F64), dim=-1)
    angle = torch.linspace(0.3, 2.0, 10, dtype=F64)[:, None]  # residual angles 0.3 … 2 rad
    if kind == "se2":  # the planar rotation axis is ±z
        r_true = torch.cat((torch.randn(10, 2, generator=g, dtype=F64), axis[:, 2:].sign() * angle), dim=-1)
        measured = ts.se2.exp(-r_true) @ value  # Log(T T̃⁻¹) = r_true
        residual = est.PoseResidual(t, measured)
    elif kind == "so3":
        r_true = axis * angle
        measured = ts.so3.exp(-r_true) @ value  # Log(R R̃ᵀ) = r_true
        residual = est.OrientationResidual(t, measured)
    else:
        r_true = torch.cat((torch.randn(10, 3, generator=g, dtype=F64), axis * angle), dim=-1)
        measured = ts.se3.exp(-r_true) @ value  # Log(T T̃⁻¹) = r_true
        residual = est.PoseResidual(t, measured)
    return knots, spline_kwargs, spline, residual, r_true


# SO(2) is abelian (J_l = J_l⁻¹ = 1): there is nothing to tell apart.
@pytest.mark.parametrize("kind", ["so3", "se3", "se2"])
def test_inverse_left_jacobian_is_needed_at_large_residuals(kind):
    """∂r/∂δ = J_l⁻¹(r) J0 matches FD to ~1e-7 at |r_ω| ∈ [0.3, 2] rad; the J_l(r) J0 of basalt's
    C++ code is off by O(|r|) there (it is only right to first order in r)."""
    knots, spline_kwargs, spline, residual, r_true = _large_residual_case(kind, seed=9)
    lin = residual.linearize(spline, {})
    assert torch.allclose(lin.residual, r_true, atol=1e-10, rtol=0)
    fd = fd_knot_jacobian(residual, kind, knots, spline_kwargs, {})
    analytic = dense_knot_jacobian(lin, spline.num_knots)
    assert float((analytic - fd).abs().max()) < 1e-6
    # The value blocks J0: undo the analytic J_l⁻¹(r), apply J_l(r) instead (what basalt does).
    group = getattr(ts, kind)
    J0 = torch.linalg.solve(group.left_jacobian_inv(r_true).unsqueeze(1), lin.knot_jacobian)
    J0_direct = spline.jacobians(residual.times, derivatives=0).value
    assert torch.allclose(J0, J0_direct, atol=1e-10, rtol=0)
    basalt = dense_knot_jacobian(
        est.Linearization(lin.residual, lin.start_index, group.left_jacobian(r_true).unsqueeze(1) @ J0, {}, lin.information),
        spline.num_knots,
    )
    for row in range(len(r_true)):
        fd_norm = float(fd[row].norm())
        basalt_error = float((basalt[row] - fd[row]).norm()) / fd_norm
        analytic_error = float((analytic[row] - fd[row]).norm()) / fd_norm
        angle = float(r_true[row, -1:].norm() if kind == "se2" else r_true[row, -3:].norm())
        assert analytic_error < 1e-7, (row, analytic_error)
        # Relative error of J_l instead of J_l⁻¹ grows ~ linearly with the angle: > 0.2·|r| here.
        assert basalt_error > 0.2 * angle, (row, angle, basalt_error)
