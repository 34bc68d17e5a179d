"""ReprojectionResidual: values against an independent prediction, Jacobians (knots, time offset,
line delay, extrinsic, intrinsics, landmarks) against central finite differences, the global
shutter as the d = 0 case, dropped rows and bad input."""

from __future__ import annotations

import pytest
import torch

import torchspline as ts
import torchspline.estimation as est

from .helpers import F64, dense_knot_jacobian, fd_knot_jacobian, interior_times, make_spline, random_knots

INTRINSICS = {
    "pinhole-radtan": torch.tensor([460.0, 455.0, 367.0, 248.0, -0.28, 0.07, 2e-4, 1.8e-5], dtype=F64),
    "equidistant": torch.tensor([190.0, 190.5, 254.9, 256.9, 0.0034, 0.0007, -0.0021, 0.0002], dtype=F64),
}
TAU, LINE_DELAY = 0.003, 2e-5


def _scene(kind, camera="pinhole-radtan", count=12, seed=0, order=4):
    """A spline, a camera extrinsic, world points in front of the camera, and pixels that are the
    projections plus a few pixels of error (so the residuals are not zero)."""
    knots = random_knots(kind, order + 4, seed=seed, rot_step=0.45, pos_step=0.6)
    spline_kwargs = dict(order=order, dt=0.5, t0=0.2)
    spline = make_spline(kind, knots, **spline_kwargs)
    g = torch.Generator().manual_seed(50 + seed)
    t = interior_times(spline, count, g, margin=0.15)
    R_bc = ts.so3.exp(torch.tensor([0.3, -1.2, 0.5], dtype=F64))
    p_bc = torch.tensor([0.05, -0.02, 0.1], dtype=F64)
    z = 1 + 2 * torch.rand(count, generator=g, dtype=F64)
    X_C = torch.cat((0.4 * (2 * torch.rand(count, 2, generator=g, dtype=F64) - 1) * z[:, None], z[:, None]), 1)
    T = spline.evaluate(t, derivatives=0).value
    X_W = (T[:, :3, :3] @ (X_C @ R_bc.T + p_bc).unsqueeze(-1)).squeeze(-1) + T[:, :3, 3]
    K = INTRINSICS[camera]
    pixels = ts.cameras.camera_model(camera).project(X_C, K) + 4 * torch.randn(count, 2, generator=g, dtype=F64)
    params = {
        "intrinsics": K.clone(),
        "R_bc": R_bc,
        "p_bc": p_bc.clone(),
        "tau": torch.tensor([TAU], dtype=F64),
        "d": torch.tensor([LINE_DELAY], dtype=F64),
        "landmarks": X_W.reshape(-1).clone(),
    }
    return knots, spline_kwargs, spline, t, pixels, X_W, params


def _residual(t, pixels, X_W, camera="pinhole-radtan", landmarks=False, **kwargs):
    options = dict(camera=camera, intrinsics="intrinsics", rotation="R_bc", translation="p_bc", line_delay="d", time_offset="tau")
    options.update(kwargs)
    if landmarks:
        return est.ReprojectionResidual(t, pixels, landmarks="landmarks", landmark_index=torch.arange(len(t)), **options)
    return est.ReprojectionResidual(t, pixels, X_W, **options)


@pytest.mark.parametrize("kind", ["se3", "so3xr3"])
def test_value_is_the_projection_at_the_row_time(kind):
    """An independent prediction: evaluate the spline at t + τ + d·v, compose T_WB·T_BC by
    matrices, invert, project."""
    _, _, spline, t, pixels, X_W, params = _scene(kind)
    r = _residual(t, pixels, X_W).residuals(spline, params)
    T_wb = spline.evaluate(t + TAU + LINE_DELAY * pixels[:, 1], derivatives=0).value
    T_bc = ts.se3.from_rotation_translation(params["R_bc"], params["p_bc"])
    T_cw = ts.se3.inverse(T_wb @ T_bc)
    X_C = (T_cw[:, :3, :3] @ X_W.unsqueeze(-1)).squeeze(-1) + T_cw[:, :3, 3]
    expected = ts.cameras.PinholeRadtan().project(X_C, params["intrinsics"]) - pixels
    assert torch.allclose(r, expected, atol=1e-9, rtol=0)
    assert float(r.abs().max()) > 1.0  # the pixels were moved off the projections


@pytest.mark.parametrize("camera", ["pinhole-radtan", "equidistant"])
@pytest.mark.parametrize("kind", ["se3", "so3xr3"])
def test_knot_jacobian_matches_finite_differences(kind, camera):
    knots, spline_kwargs, spline, t, pixels, X_W, params = _scene(kind, camera, seed=1)
    residual = _residual(t, pixels, X_W, camera)
    lin = residual.linearize(spline, params)
    assert lin.knot_jacobian.shape == (len(t), 4, 2, 6)
    assert torch.equal(lin.start_index, spline.segment_start(t + TAU + LINE_DELAY * pixels[:, 1]))
    fd = fd_knot_jacobian(residual, kind, knots, spline_kwargs, params)
    analytic = dense_knot_jacobian(lin, spline.num_knots)
    scale = max(1.0, float(fd.abs().max()))
    assert torch.allclose(analytic, fd, atol=2e-8 * scale, rtol=1e-7), float((analytic - fd).abs().max())


def _fd_parameter(residual, spline, params, name, h=1e-7):
    """Central differences in the parameter's differential coordinates (a left step for R_bc);
    the line delay's step is per row (× v ≈ 500 rows), so it is 1000 times smaller."""
    value = params[name]
    if name == "d":
        h = h / 1000
    n = 3 if name == "R_bc" else value.numel()
    columns = []
    for i in range(n):
        out = []
        for sign in (1.0, -1.0):
            p = dict(params)
            if name == "R_bc":
                e = torch.zeros(3, dtype=F64)
                e[i] = sign * h
                p[name] = ts.so3.exp(e) @ value
            else:
                step = h * max(1.0, float(value.abs().max()) if name == "intrinsics" else 1.0)
                p[name] = value.clone()
                p[name][i] += sign * step
            out.append(residual.residuals(spline, p))
        denominator = 2 * (h if name == "R_bc" else h * max(1.0, float(value.abs().max()) if name == "intrinsics" else 1.0))
        columns.append((out[0] - out[1]) / denominator)
    return torch.stack(columns, -1)


@pytest.mark.parametrize("camera", ["pinhole-radtan", "equidistant"])
@pytest.mark.parametrize("kind", ["se3", "so3xr3"])
def test_parameter_jacobians_match_finite_differences(kind, camera):
    _, _, spline, t, pixels, X_W, params = _scene(kind, camera, seed=2)
    residual = _residual(t, pixels, X_W, camera, landmarks=True)
    lin = residual.linearize(spline, params)
    assert (
        set(lin.parameter_jacobians) == {"intrinsics", "R_bc", "p_bc", "tau", "d", "landmarks"} == set(residual.parameter_names())
    )
    for name, J in lin.parameter_jacobians.items():
        fd = _fd_parameter(residual, spline, params, name, h=1e-6)
        assert J.shape == fd.shape, name
        scale = max(1.0, float(fd.abs().max()))
        assert torch.allclose(J, fd, atol=2e-7 * scale, rtol=1e-6), (name, float((J - fd).abs().max()))
    # Each observation sees one landmark: its Jacobian is zero outside that landmark's 3 columns.
    J = lin.parameter_jacobians["landmarks"].reshape(len(t), 2, len(t), 3)
    off = J.clone()
    off[torch.arange(len(t)), :, torch.arange(len(t))] = 0
    assert float(off.abs().max()) == 0.0 and float(J.abs().max()) > 0


def test_global_shutter_is_the_zero_line_delay():
    """d = 0 gives the residual and Jacobians of a residual without a line delay (a global
    shutter), except for the line-delay column itself, which is v · ∂r/∂τ."""
    _, _, spline, t, pixels, X_W, params = _scene("se3", seed=3)
    zero = {**params, "d": torch.zeros(1, dtype=F64)}
    rolling = _residual(t, pixels, X_W).linearize(spline, zero)
    global_ = _residual(t, pixels, X_W, line_delay=None).linearize(spline, zero)
    assert torch.equal(rolling.residual, global_.residual)
    assert torch.allclose(rolling.knot_jacobian, global_.knot_jacobian, atol=1e-12, rtol=0)
    for name in ("intrinsics", "R_bc", "p_bc", "tau"):
        assert torch.allclose(rolling.parameter_jacobians[name], global_.parameter_jacobians[name], atol=1e-12, rtol=0)
    expected = rolling.parameter_jacobians["tau"] * pixels[:, 1, None, None]
    assert torch.allclose(rolling.parameter_jacobians["d"], expected, atol=1e-12, rtol=0)
    # With d ≠ 0 the rows are read later: the residual changes.
    assert not torch.allclose(_residual(t, pixels, X_W).residuals(spline, params), rolling.residual)


def test_fixed_calibration_and_autograd_agree():
    """Fixed intrinsics / extrinsic tensors; the analytic linearization against forward-mode autograd."""
    _, _, spline, t, pixels, X_W, params = _scene("so3xr3", seed=4)
    residual = est.ReprojectionResidual(
        t,
        pixels,
        X_W,
        intrinsics=params["intrinsics"],
        rotation=params["R_bc"],
        translation="p_bc",
        time_offset="tau",
        line_delay="d",
    )
    assert residual.parameter_names() == ["tau", "p_bc", "d"]
    lin = residual.linearize(spline, params)
    from torchspline.estimation import autodiff

    auto = autodiff.linearize(residual, spline, params)
    assert torch.allclose(lin.knot_jacobian, auto.knot_jacobian, atol=1e-9, rtol=1e-9)
    for name in ("tau", "p_bc", "d"):
        assert torch.allclose(lin.parameter_jacobians[name], auto.parameter_jacobians[name], atol=1e-8, rtol=1e-8), name


def test_dropped_rows_and_chunks():
    _, _, spline, t, pixels, X_W, params = _scene("se3", seed=5)
    bad_pixels, bad_points = pixels.clone(), X_W.clone()
    bad_pixels[2, 0] = float("nan")
    bad_points[5, 1] = float("inf")
    residual = _residual(t, bad_pixels, bad_points)
    assert residual.num_dropped == 2 and len(residual) == len(t) - 2
    keep = torch.ones(len(t), dtype=torch.bool)
    keep[[2, 5]] = False
    clean = _residual(t[keep], pixels[keep], X_W[keep])
    assert torch.equal(residual.residuals(spline, params), clean.residuals(spline, params))
    part = residual.rows(slice(3, 7))
    assert torch.equal(part.residuals(spline, params), clean.residuals(spline, params)[3:7])


def test_per_observation_information_follows_the_dropped_rows():
    _, _, spline, t, pixels, X_W, params = _scene("se3", seed=6)
    W = torch.diag_embed(torch.linspace(1, 4, len(t), dtype=F64)[:, None].expand(-1, 2).contiguous())  # (M, 2, 2)
    bad = pixels.clone()
    bad[3] = float("nan")
    residual = _residual(t, bad, X_W, information=W)
    keep = torch.arange(len(t)) != 3
    assert torch.equal(residual.information, W[keep])


def test_a_point_behind_the_camera_is_named_in_the_error():
    _, _, spline, t, pixels, X_W, params = _scene("se3", seed=7)
    T = spline.evaluate(t, derivatives=0).value
    behind = X_W.clone()
    behind[0] = T[0, :3, 3] - 2 * (T[0, :3, :3] @ params["R_bc"])[:, 2]  # 2 m behind the camera's optical axis
    problem = est.Problem(spline, [_residual(t, pixels, behind, name="reprojection")], params, spaces={"R_bc": "rotation"})
    with pytest.raises(ValueError, match=r"not finite.*\['reprojection'\].*behind the camera"):
        est.solve(problem, max_iterations=1)


def test_bad_input():
    _, _, spline, t, pixels, X_W, params = _scene("se3")
    with pytest.raises(ValueError, match="give either points"):
        est.ReprojectionResidual(t, pixels)
    with pytest.raises(TypeError, match="intrinsics must be a parameter name or a fixed"):
        est.ReprojectionResidual(t, pixels, X_W, intrinsics=None)
    with pytest.raises(ValueError, match=r"points must have shape \(12, 3\)"):
        est.ReprojectionResidual(t, pixels, X_W[:5])
    with pytest.raises(ValueError, match=r"pixels must have shape \(M, 2\)"):
        est.ReprojectionResidual(t, X_W, X_W)
    with pytest.raises(ValueError, match="beyond num_landmarks"):
        est.ReprojectionResidual(t, pixels, landmarks="L", landmark_index=torch.arange(12), num_landmarks=3)
    with pytest.raises(ValueError, match="a fixed rotation must be a rotation"):
        est.ReprojectionResidual(t, pixels, X_W, rotation=2 * torch.eye(3, dtype=F64))
    with pytest.raises(TypeError, match="not defined for so3 splines"):
        so3 = ts.SO3Spline(ts.so3.exp(torch.zeros(8, 3, dtype=F64)), order=4, dt=0.5, t0=0.2)
        _residual(t, pixels, X_W).residuals(so3, params)
    with pytest.raises(KeyError, match="uses parameter 'd'"):
        _residual(t, pixels, X_W).residuals(spline, {k: v for k, v in params.items() if k != "d"})
