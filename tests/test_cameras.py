"""torchspline.cameras: projections against closed forms, Jacobians against finite differences,
unprojection as the inverse of projection."""

from __future__ import annotations

import math

import pytest
import torch

import torchspline as ts

F64 = torch.float64
INTRINSICS = {
    "pinhole-radtan": torch.tensor([460.0, 455.0, 367.0, 248.0, -0.28, 0.07, 2e-4, 1.8e-5], dtype=F64),  # EuRoC cam0-like
    "equidistant": torch.tensor([190.0, 190.5, 254.9, 256.9, 0.0034, 0.0007, -0.0021, 0.0002], dtype=F64),  # TUM-VI-like
}


def _points(count, seed=0, spread=0.6):
    g = torch.Generator().manual_seed(seed)
    z = 0.5 + 3 * torch.rand(count, generator=g, dtype=F64)
    xy = spread * (2 * torch.rand(count, 2, generator=g, dtype=F64) - 1) * z[:, None]
    return torch.cat((xy, z[:, None]), 1)


def test_closed_forms_without_distortion():
    K = torch.tensor([500.0, 400.0, 320.0, 240.0, 0, 0, 0, 0], dtype=F64)
    X = torch.tensor([[0.2, -0.1, 2.0], [1.0, 0.0, 1.0]], dtype=F64)
    pin = ts.cameras.PinholeRadtan().project(X, K)
    assert pin.tolist() == [[320 + 500 * 0.1, 240 - 400 * 0.05], [820.0, 240.0]]
    # Equidistant without distortion: the image radius is f·θ (45° off the axis: f·π/4).
    equi = ts.cameras.Equidistant().project(X, K)
    assert equi[1].tolist() == pytest.approx([320 + 500 * math.pi / 4, 240.0], rel=1e-15)
    # Beyond 90° (behind the image plane) the fisheye still projects; the pinhole gives NaN.
    back = torch.tensor([[1.0, 0.0, -1.0]], dtype=F64)
    assert ts.cameras.Equidistant().project(back, K)[0, 0] == pytest.approx(320 + 500 * 3 * math.pi / 4)
    assert bool(ts.cameras.PinholeRadtan().project(back, K).isnan().all())


def test_radtan_distortion_by_hand():
    K = torch.tensor([1.0, 1.0, 0.0, 0.0, 0.1, 0.01, 0.001, 0.002], dtype=F64)
    a, b = 0.3, -0.2
    r2 = a * a + b * b
    radial = 1 + 0.1 * r2 + 0.01 * r2 * r2
    expected = [
        radial * a + 2 * 0.001 * a * b + 0.002 * (r2 + 2 * a * a),
        radial * b + 0.001 * (r2 + 2 * b * b) + 2 * 0.002 * a * b,
    ]
    got = ts.cameras.PinholeRadtan().project(torch.tensor([a * 2, b * 2, 2.0], dtype=F64), K)
    assert got.tolist() == pytest.approx(expected, rel=1e-14)


def test_equidistant_distortion_by_hand():
    K = torch.tensor([300.0, 310.0, 10.0, 20.0, 0.01, -0.002, 0.0003, -0.00004], dtype=F64)
    X = torch.tensor([0.4, 0.7, 0.5], dtype=F64)
    rho = math.hypot(0.4, 0.7)
    th = math.atan2(rho, 0.5)
    td = th * (1 + 0.01 * th**2 - 0.002 * th**4 + 0.0003 * th**6 - 0.00004 * th**8)
    expected = [300 * td * 0.4 / rho + 10, 310 * td * 0.7 / rho + 20]
    assert ts.cameras.Equidistant().project(X, K).tolist() == pytest.approx(expected, rel=1e-14)


@pytest.mark.parametrize("name", ["pinhole-radtan", "equidistant"])
def test_jacobians_match_finite_differences(name):
    model, K = ts.cameras.camera_model(name), INTRINSICS[name]
    X = _points(50, seed=1)
    X[0, :2] = 0.0  # on the optical axis: the equidistant model's series branch
    X[1, :2] = 1e-9
    uv, J_point, J_int = model.project(X, K, jacobians=True)
    assert uv.shape == (50, 2) and J_point.shape == (50, 2, 3) and J_int.shape == (50, 2, 8)
    assert torch.equal(uv, model.project(X, K))
    h = 1e-6
    for i in range(3):
        e = torch.zeros(3, dtype=F64)
        e[i] = h
        fd = (model.project(X + e, K) - model.project(X - e, K)) / (2 * h)
        assert torch.allclose(J_point[..., i], fd, atol=1e-6, rtol=1e-6), (name, i, float((J_point[..., i] - fd).abs().max()))
    for i in range(8):
        e = torch.zeros(8, dtype=F64)
        e[i] = h * max(1.0, float(K[i].abs()))
        fd = (model.project(X, K + e) - model.project(X, K - e)) / (2 * float(e[i]))
        assert torch.allclose(J_int[..., i], fd, atol=1e-5, rtol=1e-6), (name, i, float((J_int[..., i] - fd).abs().max()))


@pytest.mark.parametrize("name", ["pinhole-radtan", "equidistant"])
def test_unproject_inverts_project(name):
    model, K = ts.cameras.camera_model(name), INTRINSICS[name]
    X = _points(200, seed=2, spread=0.5)
    rays = model.unproject(model.project(X, K), K)
    expected = X / X.norm(dim=-1, keepdim=True)
    assert torch.allclose(rays, expected, atol=1e-10, rtol=0), float((rays - expected).abs().max())
    assert torch.allclose(rays.norm(dim=-1), torch.ones(200, dtype=F64))
    # Batched intrinsics: one set per point.
    assert torch.allclose(model.project(X, K.expand(200, 8)), model.project(X, K))


def test_model_errors():
    with pytest.raises(ValueError, match="unknown camera model 'kb8'"):
        ts.cameras.camera_model("kb8")
    with pytest.raises(ValueError, match=r"points must be a tensor \(\.\.\., 3\)"):
        ts.cameras.PinholeRadtan().project(torch.zeros(4, 2, dtype=F64), INTRINSICS["pinhole-radtan"])
    with pytest.raises(ValueError, match=r"intrinsics must be a tensor \(\.\.\., 8\)"):
        ts.cameras.PinholeRadtan().project(torch.ones(4, 3, dtype=F64), torch.ones(4, dtype=F64))
