"""Functional SE(2) ops (torchspline.lie.se2) against independent oracles.

Oracles: torch.linalg.matrix_exp of the 3×3 twist (exp), the closed form V(ω) in Python floats,
the matrix-log series of a near-identity transform (finite differences of the Jacobians: no
torchspline code in the oracle), scipy.linalg.logm (log), T ξ^ T⁻¹ (adjoint), Adj_{Exp ξ} =
matrix_exp(ad ξ), the series J_l(ξ) = Σ (ad ξ)ⁿ/(n+1)! via a block matrix exponential, autograd
vector–Jacobian products through Exp/Log (the *_transpose_apply functions) and gradcheck.

Tangent order is [v_x, v_y, ω] (translation first). The angle lists probe both sides of the
coefficient switch θ_s = _series.small_angle_threshold (0.3 float64, 0.6 float32), the edges
0, 1e-7, π - 1e-6 and π, and negative angles (the planar angle is signed).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from torch.autograd import gradcheck

from torchspline.lie import _series, se2, se3, so2

from .oracles import block_series

F64, F32 = torch.float64, torch.float32
PI = math.pi
THR64 = _series.small_angle_threshold(F64)
THR32 = _series.small_angle_threshold(F32)
ANGLES = [0.0, 1e-7, 1e-4, THR64 * (1 - 1e-9), THR64 * (1 + 1e-9), THR32, 1.0, 3.0, PI - 1e-6]
SIGNED_ANGLES = ANGLES + [-a for a in ANGLES if a]
JAC_ANGLES = [0.0, 1e-7, -1e-7, 0.05, THR64 * (1 - 1e-6), THR64 * (1 + 1e-6), -1.0, 3.0, PI - 1e-6]
BATCH_SHAPES = [(), (1,), (3, 1, 2)]


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def twists(angles, n: int = 4, seed: int = 0, v_scale: float = 2.0) -> torch.Tensor:
    """(len(angles)·n, 3) twists [v, ω] with ω from ``angles`` and random v."""
    w = torch.tensor(angles, dtype=F64)[:, None, None].expand(len(angles), n, 1)
    v = v_scale * torch.randn(len(angles), n, 2, generator=gen(seed), dtype=F64)
    return torch.cat((v, w), dim=-1).reshape(-1, 3)


def random_transforms(n: int = 32, seed: int = 0) -> torch.Tensor:
    """Random transforms, the half-turn and the identity included."""
    w = torch.cat((4 * torch.rand(n, generator=gen(seed), dtype=F64) - 2, torch.tensor([PI, -PI, 0.0], dtype=F64)))
    p = 3 * torch.randn(n + 3, 2, generator=gen(seed + 1), dtype=F64)
    return se2.from_rotation_translation(so2.exp(w[:, None]), p)


def assert_close(a, b, atol, rtol=0.0):
    torch.testing.assert_close(a, b, atol=atol, rtol=rtol)


def matvec(M, v):
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def mexp(xi: torch.Tensor) -> torch.Tensor:
    return torch.linalg.matrix_exp(se2.hat(xi))


def series_log_near_identity(M: torch.Tensor) -> torch.Tensor:
    """log(M) for M = I + X with |X| ≲ 1e-5: X - X²/2 + X³/3 - X⁴/4 (error ~|X|⁵)."""
    X = M - torch.eye(M.shape[-1], dtype=M.dtype)
    X2 = X @ X
    return X - X2 / 2 + X2 @ X / 3 - X2 @ X2 / 4


def fd_jacobian(xi: torch.Tensor, side: str, eps: float = 1e-6) -> torch.Tensor:
    """Central FD of Log(Exp(ξ+εe_k) Exp(ξ)⁻¹) (left) or Log(Exp(ξ)⁻¹ Exp(ξ+εe_k)) (right), with
    matrix_exp and the near-identity log series (no torchspline code)."""
    base = mexp(xi)
    base_inv = torch.linalg.inv(base)
    cols = []
    for k in range(3):
        e = torch.zeros(3, dtype=F64)
        e[k] = eps
        out = []
        for s in (1.0, -1.0):
            moved = mexp(xi + s * e)
            M = moved @ base_inv if side == "left" else base_inv @ moved
            out.append(se2.vee(series_log_near_identity(M)))
        cols.append((out[0] - out[1]) / (2 * eps))
    return torch.stack(cols, dim=-1)


def vjp(fn, x, cotangent):
    return torch.autograd.functional.vjp(fn, x, cotangent)[1]


# ----------------------------------------------------------------------------------------------
# hat / vee / accessors


def test_hat_vee_and_tangent_order():
    xi = torch.randn(20, 3, generator=gen(1), dtype=F64)
    X = se2.hat(xi)
    assert X.shape == (20, 3, 3)
    assert_close(X[:, :2, :2], so2.hat(xi[:, 2:]), atol=0)  # ω last
    assert_close(X[:, :2, 2], xi[:, :2], atol=0)  # v first
    assert_close(X[:, 2], torch.zeros(20, 3, dtype=F64), atol=0)
    assert_close(se2.vee(X), xi, atol=0)


def test_accessors_and_pure_motions():
    v = torch.randn(10, 2, generator=gen(2), dtype=F64)
    zero = torch.zeros(10, 1, dtype=F64)
    T = se2.exp(torch.cat((v, zero), dim=-1))
    expected = torch.eye(3, dtype=F64).repeat(10, 1, 1)
    expected[:, :2, 2] = v
    assert_close(T, expected, atol=0)
    w = torch.full((10, 1), 1.3, dtype=F64)
    T = se2.exp(torch.cat((torch.zeros_like(v), w), dim=-1))
    assert_close(se2.rotation(T), so2.exp(w), atol=0)
    assert_close(se2.translation(T), torch.zeros_like(v), atol=0)
    Tp = se2.from_rotation_translation(torch.eye(2, dtype=F64), v)
    assert Tp.shape == (10, 3, 3)
    assert_close(se2.log(Tp), torch.cat((v, zero), dim=-1), atol=0)


def test_from_rotation_translation_broadcasts():
    R = so2.exp(torch.randn(5, 1, 1, generator=gen(3), dtype=F64))
    p = torch.randn(4, 2, generator=gen(4), dtype=F64)
    T = se2.from_rotation_translation(R, p)
    assert T.shape == (5, 4, 3, 3)
    assert_close(T[2, 3, :2, :2], R[2, 0], atol=0)
    assert_close(T[2, 3, :2, 2], p[3], atol=0)
    assert_close(T[2, 3, 2], torch.tensor([0, 0, 1.0], dtype=F64), atol=0)


# ----------------------------------------------------------------------------------------------
# exp / log


@pytest.mark.parametrize("angle", SIGNED_ANGLES + [PI, -PI, 5.0])
def test_exp_vs_matrix_exp_and_closed_form(angle):
    xi = twists([angle], n=8, seed=5)
    T = se2.exp(xi)
    assert_close(T, mexp(xi), atol=1e-14)
    assert_close(T[:, 2], torch.tensor([0, 0, 1.0], dtype=F64).expand(8, 3), atol=0)
    # V(ω) = [[sin ω/ω, -(1-cos ω)/ω], [(1-cos ω)/ω, sin ω/ω]] in Python floats (limit 1, 0 at
    # ω = 0), with 1 - cos ω = 2 sin²(ω/2) so that it does not cancel at small ω.
    a = math.sin(angle) / angle if angle else 1.0
    b = 2 * math.sin(angle / 2) ** 2 / angle if angle else 0.0
    V = torch.tensor([[a, -b], [b, a]], dtype=F64)
    assert_close(T[:, :2, 2], matvec(V, xi[:, :2]), atol=4e-15)


@pytest.mark.parametrize("angle", SIGNED_ANGLES)
def test_log_exp_round_trip(angle):
    xi = twists([angle], n=16, seed=6)
    assert_close(se2.log(se2.exp(xi)), xi, atol=4e-15)


def test_exp_log_round_trip_half_turns_and_range():
    T = random_transforms(64, seed=7)
    xi = se2.log(T)
    assert ((xi[:, 2] > -PI) & (xi[:, 2] <= PI)).all()
    assert_close(se2.exp(xi), T, atol=8e-15)
    # Both half-turns give ω = +π.
    assert_close(xi[-3:-1, 2], torch.full((2,), PI, dtype=F64), atol=0)


def test_log_vs_scipy_logm():
    T = random_transforms(8, seed=8)[:8]
    xi = se2.log(T)
    for i in range(T.shape[0]):
        L = torch.tensor(np.real(scipy.linalg.logm(T[i].numpy())), dtype=F64)
        assert_close(xi[i], se2.vee(L), atol=5e-12)


def test_inverse():
    T = random_transforms(32, seed=9)
    Ti = se2.inverse(T)
    eye = torch.eye(3, dtype=F64).expand_as(T)
    assert_close(T @ Ti, eye, atol=1e-14)
    assert_close(Ti, torch.linalg.inv(T), atol=1e-14)
    xi = twists([0.0, 1.0, -3.0], seed=10)
    assert_close(se2.inverse(se2.exp(xi)), se2.exp(-xi), atol=1e-14)


# ----------------------------------------------------------------------------------------------
# adjoint, ad, bracket


def test_adjoint():
    """Adj_T = [[R, [p_y, -p_x]ᵀ], [0, 1]], Adj_T ξ = (T ξ^ T⁻¹)^∨ and Exp(Adj_T ξ) = T Exp(ξ) T⁻¹."""
    T = random_transforms(32, seed=11)
    xi = 1.5 * torch.randn(T.shape[0], 3, generator=gen(12), dtype=F64)
    Adj = se2.adjoint(T)
    assert Adj.shape == (T.shape[0], 3, 3)
    assert_close(Adj[:, :2, :2], T[:, :2, :2], atol=0)
    assert_close(Adj[:, :2, 2], torch.stack((T[:, 1, 2], -T[:, 0, 2]), dim=-1), atol=0)
    assert_close(Adj[:, 2], torch.tensor([0, 0, 1.0], dtype=F64).expand(T.shape[0], 3), atol=0)
    moved = matvec(Adj, xi)
    assert_close(moved, se2.vee(T @ se2.hat(xi) @ torch.linalg.inv(T)), atol=1e-13)
    assert_close(se2.exp(moved), T @ se2.exp(xi) @ se2.inverse(T), atol=1e-13)


def test_adjoint_homomorphism_and_inverse_apply():
    T1, T2 = random_transforms(16, seed=13), random_transforms(16, seed=14)
    assert_close(se2.adjoint(T1 @ T2), se2.adjoint(T1) @ se2.adjoint(T2), atol=1e-13)
    xi = torch.randn(T1.shape[0], 3, generator=gen(15), dtype=F64)
    assert_close(se2.inverse_adjoint_apply(T1, xi), matvec(se2.adjoint(se2.inverse(T1)), xi), atol=1e-13)
    assert_close(se2.inverse_adjoint_apply(T1, xi), torch.linalg.solve(se2.adjoint(T1), xi), atol=1e-13)


def test_bracket_and_ad():
    a = torch.randn(32, 3, generator=gen(16), dtype=F64)
    b = torch.randn(32, 3, generator=gen(17), dtype=F64)
    A, B = se2.hat(a), se2.hat(b)
    assert_close(se2.bracket(a, b), se2.vee(A @ B - B @ A), atol=1e-14)
    assert_close(se2.bracket(a, b), matvec(se2.ad(a), b), atol=1e-14)
    assert_close(se2.bracket(a, b), -se2.bracket(b, a), atol=0)
    xi = twists([0.0, 0.3, -1.0, 3.0], seed=18)
    assert_close(se2.adjoint(se2.exp(xi)), torch.linalg.matrix_exp(se2.ad(xi)), atol=1e-13)


# ----------------------------------------------------------------------------------------------
# Jacobians


@pytest.mark.parametrize("angle", JAC_ANGLES)
def test_jacobians_vs_finite_differences(angle):
    xi = twists([angle], n=3, seed=19)
    for i in range(xi.shape[0]):
        assert_close(se2.left_jacobian(xi[i]), fd_jacobian(xi[i], "left"), atol=1e-8)
        assert_close(se2.right_jacobian(xi[i]), fd_jacobian(xi[i], "right"), atol=1e-8)


@pytest.mark.parametrize("angle", JAC_ANGLES + [PI, -PI, 4.0])
def test_jacobians_vs_ad_series_and_identities(angle):
    xi = twists([angle], n=8, seed=20)
    ad = se2.ad(xi)
    Jl, Jr = se2.left_jacobian(xi), se2.right_jacobian(xi)
    assert_close(Jl, block_series(ad), atol=1e-14)
    assert_close(Jr, block_series(-ad), atol=1e-14)
    assert_close(Jr, se2.left_jacobian(-xi), atol=0)
    assert_close(Jl, se2.adjoint(se2.exp(xi)) @ Jr, atol=1e-13)
    assert_close(matvec(Jl, xi), xi, atol=1e-14)
    eye = torch.eye(3, dtype=F64).expand(xi.shape[0], 3, 3)
    for J, Ji in ((Jl, se2.left_jacobian_inv(xi)), (Jr, se2.right_jacobian_inv(xi))):
        assert torch.isfinite(Ji).all()
        assert_close(J @ Ji, eye, atol=3e-15)
        assert_close(Ji @ J, eye, atol=3e-15)
    assert_close(se2.right_jacobian_inv(xi), se2.left_jacobian_inv(-xi), atol=0)


@pytest.mark.parametrize("angle", [0.0, 1e-7, 0.4, -2.0, PI - 1e-6])
def test_first_order_updates(angle):
    """Exp(ξ + ε) ≈ Exp(ξ) Exp(J_r(ξ) ε) ≈ Exp(J_l(ξ) ε) Exp(ξ) with an O(|ε|²) residual, and
    Log(Exp(ξ) Exp(δ)) ≈ ξ + J_r⁻¹(ξ) δ."""
    xi = twists([angle], n=4, seed=21)
    direction = torch.randn(4, 3, generator=gen(22), dtype=F64)
    errors = []
    for eps in (1e-3, 1e-4):
        e = eps * direction
        right = se2.exp(xi) @ se2.exp(matvec(se2.right_jacobian(xi), e))
        left = se2.exp(matvec(se2.left_jacobian(xi), e)) @ se2.exp(xi)
        target = se2.exp(xi + e)
        inv = se2.log(se2.exp(xi) @ se2.exp(e)) - (xi + matvec(se2.right_jacobian_inv(xi), e))
        errors.append([(right - target).abs().max().item(), (left - target).abs().max().item(), inv.abs().max().item()])
    for big, small in zip(*errors):  # measured 8e-7 … 2e-6 at ε = 1e-3, ratios 99.9 … 100.1
        assert big < 1e-5
        assert 80 < big / small < 120  # a tenfold smaller ε: a 100× smaller residual (second order)


def test_log_derivative_is_left_jacobian_inverse():
    for xi_bar in twists([0.0, 1e-7, THR64 * (1 + 1e-6), -1.0, 3.0, PI - 1e-6], n=2, seed=23):
        T_bar = se2.exp(xi_bar)
        J = torch.autograd.functional.jacobian(lambda d: se2.log(se2.exp(d) @ T_bar), torch.zeros(3, dtype=F64))
        assert_close(J, se2.left_jacobian_inv(se2.log(T_bar)), atol=8e-15)


# ----------------------------------------------------------------------------------------------
# cotangent operations of the analytic backward


@pytest.mark.parametrize("scale", [1e-7, 0.2, 1.0, 2.5])
def test_transpose_applications_match_the_matrices(scale):
    g = gen(24)
    x = scale * torch.randn(40, 3, generator=g, dtype=F64)
    torch.randn(40, 3, generator=g, dtype=F64)  # keeps the generator's stream (and so y) as it was
    y = torch.randn(40, 3, generator=g, dtype=F64)
    X = se2.exp(x)
    adj_inv = se2.adjoint(se2.inverse(X))
    assert_close(se2.inverse_adjoint_transpose_apply(X, y), matvec(adj_inv.mT, y), atol=1e-13)
    assert_close(se2.ad_transpose_apply(x, y), matvec(se2.ad(x).mT, y), atol=1e-14)
    assert_close(se2.right_jacobian_transpose_apply(x, y), matvec(se2.right_jacobian(x).mT, y), atol=1e-13)
    assert_close(se2.right_jacobian_inv_transpose_apply(x, y), matvec(se2.right_jacobian_inv(x).mT, y), atol=1e-12)


def test_transpose_applications_vs_autograd():
    """Each *_transpose_apply is the vector–Jacobian product of the map it transposes, with the
    maps written through Exp/Log (no Jacobian formulas), edge angles included."""
    xi = twists([0.0, 1e-7, -0.8, 2.0, PI - 1e-6], n=2, seed=25)
    T = se2.exp(twists([0.5, -2.5, PI - 1e-6], n=4, seed=26))[: xi.shape[0]]
    y = torch.randn(xi.shape[0], 3, generator=gen(27), dtype=F64)
    zero = torch.zeros_like(xi)
    ref = vjp(lambda v: se2.log(se2.inverse(T) @ se2.exp(v) @ T), zero, y)  # Adj_{T⁻¹} to first order
    assert_close(se2.inverse_adjoint_transpose_apply(T, y), ref, atol=1e-13)
    ref = vjp(lambda b: se2.vee(se2.hat(xi) @ se2.hat(b) - se2.hat(b) @ se2.hat(xi)), zero, y)
    assert_close(se2.ad_transpose_apply(xi, y), ref, atol=1e-14)
    ref = vjp(lambda e: se2.log(se2.inverse(se2.exp(xi)) @ se2.exp(xi + e)), zero, y)
    assert_close(se2.right_jacobian_transpose_apply(xi, y), ref, atol=1e-13)
    ref = vjp(lambda d: se2.log(se2.exp(xi) @ se2.exp(d)), zero, y)
    assert_close(se2.right_jacobian_inv_transpose_apply(xi, y), ref, atol=1e-12)


def test_tangent_gradients():
    """right/left_tangent_gradient: d/dε <M, T Exp(ε)> and d/dε <M, Exp(ε) T> (central differences);
    the tangential matrix gradient has the given left cotangent, lies in the tangent space, and
    chains exactly through T = Exp(ξ)."""
    xi = torch.randn(20, 3, generator=gen(28), dtype=F64) * 1.5
    T = se2.exp(xi)
    M = torch.randn(20, 3, 3, generator=gen(29), dtype=F64)
    h, eye = 1e-6, torch.eye(3, dtype=F64)
    for side, fn in (("right", se2.right_tangent_gradient), ("left", se2.left_tangent_gradient)):
        cols = []
        for a in range(3):
            steps = [se2.exp(s * h * eye[a]) for s in (1, -1)]
            moved = [(T @ E) if side == "right" else (E @ T) for E in steps]
            cols.append(((M * moved[0]).sum((-1, -2)) - (M * moved[1]).sum((-1, -2))) / (2 * h))
        assert_close(fn(T, M), torch.stack(cols, -1), atol=1e-8)
    g = torch.randn(20, 3, generator=gen(30), dtype=F64)
    G = se2.tangential_matrix_gradient(T, g)
    assert_close(se2.left_tangent_gradient(T, G), g, atol=1e-14)
    A = G @ se2.inverse(T)
    assert_close(A[..., :2, :2], -A[..., :2, :2].mT, atol=1e-14)
    assert torch.count_nonzero(G[..., 2, :]) == 0
    x = xi.clone().requires_grad_(True)
    Tx = se2.exp(x)
    Gt = se2.tangential_matrix_gradient(T, se2.left_tangent_gradient(T, M))
    (from_M,) = torch.autograd.grad(Tx, x, M, retain_graph=True)
    (from_Gt,) = torch.autograd.grad(Tx, x, Gt)
    assert_close(from_Gt, from_M, atol=1e-13)


# ----------------------------------------------------------------------------------------------
# normalize / check_transforms


def test_normalize_and_check_transforms():
    T = random_transforms(20, seed=31)
    drifted = T.clone()
    drifted[..., :2, :2] *= 1 + 1e-9
    drifted[..., 2, 0] = 1e-10
    clean = se2.normalize(drifted)
    R = clean[..., :2, :2]
    assert (R.mT @ R - torch.eye(2, dtype=F64)).abs().max() < 4e-16
    assert_close(clean, T, atol=1e-8)
    assert torch.equal(clean[..., 2, :], torch.tensor([0, 0, 1.0], dtype=F64).expand(T.shape[0], 3))
    for dtype in (F64, F32):
        se2.check_transforms(T.to(dtype), "knots")
        se2.check_transforms(T[:0].to(dtype), "knots")
        bad = T.to(dtype).clone()
        bad[4, 2, 1] = 1e-2
        with pytest.raises(ValueError, match=r"knots are not SE\(2\) matrices: last row"):
            se2.check_transforms(bad, "knots")
        bad = T.to(dtype).clone()
        bad[4, :2, :2] *= 1.01
        with pytest.raises(ValueError, match=r"knots rotation blocks are not rotation matrices"):
            se2.check_transforms(bad, "knots")
        bad = T.to(dtype).clone()
        bad[4, :2, 1] *= -1
        with pytest.raises(ValueError, match=r"reflections"):
            se2.check_transforms(bad, "knots")
        bad = T.to(dtype).clone()
        bad[1, 2, 2] = float("nan")
        with pytest.raises(ValueError, match=r"not SE\(2\) matrices"):
            se2.check_transforms(bad, "knots")


# ----------------------------------------------------------------------------------------------
# gradients


EDGE_ANGLES = [0.0, 1e-7, THR64 * (1 - 1e-9), THR64 * (1 + 1e-9), PI - 1e-6, PI]


@pytest.mark.parametrize("angle", EDGE_ANGLES)
def test_gradients_finite_at_edges(angle):
    fns = (se2.exp, se2.left_jacobian, se2.right_jacobian, se2.left_jacobian_inv, se2.right_jacobian_inv)
    for dtype in (F64, F32):
        xi = twists([angle, -angle], n=2, seed=32).to(dtype).requires_grad_(True)
        for f in fns:
            (g,) = torch.autograd.grad(f(xi).sum(), xi)
            assert torch.isfinite(g).all(), (f.__name__, dtype)
        T_bar = se2.exp(twists([angle], n=2, seed=33)).to(dtype)
        delta = torch.zeros(2, 3, dtype=dtype, requires_grad=True)
        (g,) = torch.autograd.grad(se2.log(se2.exp(delta) @ T_bar).sum(), delta)
        assert torch.isfinite(g).all()
        Tm = T_bar.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(se2.log(Tm).sum(), Tm)
        assert torch.isfinite(g).all()


@pytest.mark.parametrize("angle", [0.0, 0.2, -1.5, PI - 1e-3])
def test_gradcheck(angle):
    xi = twists([angle], n=1, seed=34).requires_grad_(True)
    y = torch.randn(1, 3, generator=gen(35), dtype=F64, requires_grad=True)
    for f in (se2.exp, se2.left_jacobian, se2.right_jacobian, se2.left_jacobian_inv, se2.right_jacobian_inv):
        assert gradcheck(f, (xi,)), f.__name__
    for f in (se2.right_jacobian_transpose_apply, se2.right_jacobian_inv_transpose_apply, se2.ad_transpose_apply, se2.bracket):
        assert gradcheck(f, (xi, y)), f.__name__
    T_bar = se2.exp(twists([angle], n=1, seed=36))
    assert gradcheck(lambda d: se2.log(se2.exp(d) @ T_bar), (torch.zeros(1, 3, dtype=F64, requires_grad=True),))
    T = T_bar.clone().requires_grad_(True)
    assert gradcheck(se2.inverse_adjoint_apply, (T, y))
    assert gradcheck(se2.inverse_adjoint_transpose_apply, (T, y))
    assert gradcheck(se2.tangential_matrix_gradient, (T, y))


# ----------------------------------------------------------------------------------------------
# shapes, dtypes, inputs


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_batch_shapes(shape):
    xi = torch.randn(*shape, 3, generator=gen(37), dtype=F64)
    b = torch.randn(*shape, 3, generator=gen(38), dtype=F64)
    M = torch.randn(*shape, 3, 3, generator=gen(39), dtype=F64)
    T = se2.exp(xi)
    assert T.shape == (*shape, 3, 3)
    assert se2.hat(xi).shape == (*shape, 3, 3) and se2.vee(se2.hat(xi)).shape == (*shape, 3)
    assert se2.log(T).shape == (*shape, 3)
    assert se2.inverse(T).shape == (*shape, 3, 3)
    assert se2.adjoint(T).shape == (*shape, 3, 3)
    assert se2.ad(xi).shape == (*shape, 3, 3)
    for f in (se2.left_jacobian, se2.right_jacobian, se2.left_jacobian_inv, se2.right_jacobian_inv):
        assert f(xi).shape == (*shape, 3, 3), f.__name__
    for f in (se2.bracket, se2.ad_transpose_apply, se2.right_jacobian_transpose_apply, se2.right_jacobian_inv_transpose_apply):
        assert f(xi, b).shape == (*shape, 3), f.__name__
    assert se2.inverse_adjoint_apply(T, b).shape == (*shape, 3)
    assert se2.inverse_adjoint_transpose_apply(T, b).shape == (*shape, 3)
    assert se2.right_tangent_gradient(T, M).shape == (*shape, 3)
    assert se2.left_tangent_gradient(T, M).shape == (*shape, 3)
    assert se2.tangential_matrix_gradient(T, b).shape == (*shape, 3, 3)
    assert se2.normalize(T).shape == (*shape, 3, 3)
    assert se2.rotation(T).shape == (*shape, 2, 2) and se2.translation(T).shape == (*shape, 2)
    flat_xi, flat_T = xi.reshape(-1, 3), T.reshape(-1, 3, 3)
    for i in range(flat_xi.shape[0]):
        assert_close(flat_T[i], se2.exp(flat_xi[i]), atol=0)
        assert_close(se2.log(T).reshape(-1, 3)[i], se2.log(flat_T[i]), atol=0)


def test_pairs_broadcast():
    T = se2.exp(torch.randn(4, 1, 3, generator=gen(40), dtype=F64))
    x = torch.randn(4, 1, 3, generator=gen(41), dtype=F64)
    y = torch.randn(5, 3, generator=gen(42), dtype=F64)
    Te, xe, ye = T.expand(4, 5, 3, 3), x.expand(4, 5, 3), y.expand(4, 5, 3)
    for f in (se2.inverse_adjoint_apply, se2.inverse_adjoint_transpose_apply, se2.tangential_matrix_gradient):
        assert_close(f(T, y), f(Te, ye), atol=0)
    for f in (se2.bracket, se2.ad_transpose_apply, se2.right_jacobian_transpose_apply, se2.right_jacobian_inv_transpose_apply):
        assert_close(f(x, y), f(xe, ye), atol=0)


def test_float32_matches_float64():
    xi32 = twists(SIGNED_ANGLES + [THR32 * (1 - 1e-5), THR32 * (1 + 1e-5)], n=8, seed=43).float()
    xi64 = xi32.double()
    T32 = se2.exp(xi32)
    checks = {
        "exp": (T32, se2.exp(xi64), 1.5e-6),
        "log": (se2.log(T32), se2.log(T32.double()), 2e-6),
        "left_jacobian": (se2.left_jacobian(xi32), se2.left_jacobian(xi64), 2e-6),
        "left_jacobian_inv": (se2.left_jacobian_inv(xi32), se2.left_jacobian_inv(xi64), 2e-6),
        "right_jacobian_transpose_apply": (
            se2.right_jacobian_transpose_apply(xi32, xi32),
            se2.right_jacobian_transpose_apply(xi64, xi64),
            4e-6,
        ),
    }
    for name, (a, b, tol) in checks.items():
        assert a.dtype == F32, name
        err = (a.double() - b).abs().max().item()
        assert err <= tol, (name, err)


def test_same_function_names_as_se3():
    """Every se3 function exists here, except Barfoot's Q-matrix (SE(2)'s J_l has no such block:
    its coupling column is written out in closed form)."""
    names = {n for n in dir(se3) if not n.startswith("_") and callable(getattr(se3, n))}
    names -= {"annotations", "Tensor", "cross", "q_matrix"}
    missing = {n for n in names if not callable(getattr(se2, n, None))}
    assert not missing
    assert callable(se2.check_transforms)


@pytest.mark.parametrize(
    "call, arg, match",
    [
        (se2.exp, torch.zeros(6), r"se2.exp input must have shape \(..., 3\), got \(6,\)"),
        (se2.hat, torch.zeros(2, 2), r"se2.hat input must have shape"),
        (se2.log, torch.eye(4), r"se2.log input must have shape \(..., 3, 3\), got \(4, 4\)"),
        (se2.adjoint, torch.eye(2), r"se2.adjoint input must have shape"),
    ],
)
def test_wrong_trailing_shapes_raise(call, arg, match):
    with pytest.raises(ValueError, match=match):
        call(arg)


def test_wrong_dtypes_and_pairs_raise():
    with pytest.raises(TypeError, match="float32 or float64"):
        se2.exp(torch.zeros(3, dtype=torch.float16))
    T = se2.exp(torch.zeros(2, 3, dtype=F64))
    with pytest.raises(TypeError, match="same dtype"):
        se2.inverse_adjoint_apply(T, torch.zeros(2, 3, dtype=F32))
    with pytest.raises(ValueError, match="batch shapes do not broadcast"):
        se2.bracket(torch.zeros(2, 3, dtype=F64), torch.zeros(3, 3, dtype=F64))
