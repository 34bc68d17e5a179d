"""The cotangent operations behind the analytic backward, against their matrix definitions and
finite differences, for SO(3) and SE(3)."""

import pytest
import torch

from torchspline.lie import se3, so3

F64 = torch.float64
GROUPS = [(so3, 3, 3), (se3, 4, 6)]


def _matvec(M, v):
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _data(dim, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return [scale * torch.randn(40, dim, generator=g, dtype=F64) for _ in range(3)]


@pytest.mark.parametrize("G, n, dim", GROUPS)
@pytest.mark.parametrize("scale", [1e-7, 0.2, 1.0, 2.5])
def test_transpose_applications_match_the_matrices(G, n, dim, scale):
    x, v, g = _data(dim, 1, scale)
    v, g = v / scale, g / scale
    X = G.exp(x)
    adj_inv = G.adjoint(G.inverse(X))
    assert torch.allclose(G.inverse_adjoint_apply(X, v), _matvec(adj_inv, v), atol=1e-13)
    assert torch.allclose(G.inverse_adjoint_transpose_apply(X, g), _matvec(adj_inv.mT, g), atol=1e-13)
    ad = so3.hat(x) if G is so3 else se3.ad(x)
    assert torch.allclose(G.bracket(x, v), _matvec(ad, v), atol=1e-14)
    assert torch.allclose(G.ad_transpose_apply(x, g), _matvec(ad.mT, g), atol=1e-14)
    assert torch.allclose(G.right_jacobian_transpose_apply(x, g), _matvec(G.right_jacobian(x).mT, g), atol=1e-13)
    assert torch.allclose(G.right_jacobian_inv_transpose_apply(x, g), _matvec(G.right_jacobian_inv(x).mT, g), atol=1e-12)


@pytest.mark.parametrize("G, n, dim", GROUPS)
def test_transpose_applications_broadcast(G, n, dim):
    x = torch.randn(4, 1, dim, dtype=F64)
    y = torch.randn(3, 1, 4, 5, dim, dtype=F64)
    for op in (G.right_jacobian_transpose_apply, G.right_jacobian_inv_transpose_apply, G.ad_transpose_apply):
        assert op(x, y).shape == (3, 1, 4, 5, dim)


@pytest.mark.parametrize("G, n, dim", GROUPS)
def test_tangent_gradients_match_finite_differences(G, n, dim):
    """right/left_tangent_gradient: d/dε <M, X Exp(ε)> and d/dε <M, Exp(ε) X>; the tangential matrix
    gradient has the given left cotangent and lies in the tangent space."""
    x, _, g = _data(dim, 2)
    X = G.exp(x)
    M = torch.randn(40, n, n, generator=torch.Generator().manual_seed(3), dtype=F64)
    h, eye = 1e-6, torch.eye(dim, dtype=F64)
    for side, fn in (("right", G.right_tangent_gradient), ("left", G.left_tangent_gradient)):
        cols = []
        for a in range(dim):
            moved = [(X @ G.exp(s * h * eye[a])) if side == "right" else (G.exp(s * h * eye[a]) @ X) for s in (1, -1)]
            cols.append(((M * moved[0]).sum((-1, -2)) - (M * moved[1]).sum((-1, -2))) / (2 * h))
        assert torch.allclose(fn(X, M), torch.stack(cols, -1), atol=1e-8)
    T = G.tangential_matrix_gradient(X, g)
    assert torch.allclose(G.left_tangent_gradient(X, T), g, atol=1e-14)
    # tangential: T X⁻¹ lies in the Lie algebra (skew rotation block, zero last row for SE(3))
    A = T @ G.inverse(X)
    assert torch.allclose(A[..., :3, :3], -A[..., :3, :3].mT, atol=1e-14)
    if G is se3:
        assert torch.count_nonzero(T[..., 3, :]) == 0


@pytest.mark.parametrize("G", [so3, se3])
def test_normalize_removes_drift(G):
    x = torch.randn(20, 3 if G is so3 else 6, generator=torch.Generator().manual_seed(4), dtype=F64)
    X = G.exp(x)
    drifted = X.clone()
    drifted[..., :3, :3] *= 1 + 1e-9
    if G is se3:
        drifted[..., 3, 0] = 1e-10
    clean = G.normalize(drifted)
    R = clean[..., :3, :3]
    assert (R.mT @ R - torch.eye(3, dtype=F64)).abs().max() < 4e-15  # a few ulps (drift was 2e-9)
    assert torch.allclose(clean, X, atol=1e-8)
    if G is se3:
        assert torch.equal(clean[..., 3, :], torch.tensor([0, 0, 0, 1.0], dtype=F64).expand(20, 4))
