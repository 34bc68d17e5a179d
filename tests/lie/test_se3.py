"""Functional SE(3) ops (torchspline.lie.se3) against independent oracles.

Oracles: torch.linalg.matrix_exp of the 4×4 twist (exp), the matrix-log series of a near-identity
transform (for finite differences of the Jacobians: no torchspline code in the oracle),
scipy.linalg.logm (log), T ξ^ T⁻¹ (adjoint), Adj_{Exp ξ} = matrix_exp(ad ξ) (ad), the series
J_l(ξ) = Σ (ad ξ)ⁿ/(n+1)! via a block matrix exponential, and torch.autograd.gradcheck.

Tangent order is [v, ω] (translation first). The angle lists probe both sides of the coefficient
switch θ_s = _series.small_angle_threshold (0.3 float64, 0.6 float32) and of so3.log's quaternion
series switch (|v| = sin(θ/2) = 1e-3, θ ≈ 2e-3). Measured tolerances (float64), asserted with
2-5× margin:
  * exp vs matrix_exp: ≤ 5.8e-15 (|v| ≲ 7, θ ≤ 5); Log(Exp(ξ)) - ξ: ≤ 1.3e-15 for θ ≤ π - 1e-6;
    Exp(Log(T)) - T: ≤ 2.7e-15, half-turns included; log vs scipy logm ≤ 1.3e-12 (logm's own
    error); d Log(Exp(δ) T̄)/dδ (autograd) vs J_l⁻¹: ≤ 2.6e-15.
  * J_l, J_r vs central finite differences (ε = 1e-6, |v| ≲ 7): ≤ 3.5e-9; vs the ad-series:
    ≤ 2.4e-15; J J⁻¹ = I: ≤ 7.8e-16.
  * float32 vs float64 on identical inputs (|v| ≲ 7): exp 5.9e-7, log 7.5e-7, J_l 6.9e-7,
    J_l⁻¹ 7.7e-7.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.spatial.transform import Rotation

from torchspline.lie import _series, se3, so3

from .oracles import block_series

F64 = torch.float64
PI = math.pi
THR64 = _series.small_angle_threshold(F64)  # Taylor switch of the coefficients (θ), 0.3
THR32 = _series.small_angle_threshold(torch.float32)  # 0.6
# so3.log_from_quaternion's series switch |v| = sin(θ/2) = 1e-3 (a literal in so3.py), θ ≈ 2e-3.
LOG_SWITCH64 = 2 * math.asin(1e-3)

# Both sides of every switch (the ω part decides all of them).
ANGLES = [
    0.0, 1e-7, 1e-4, LOG_SWITCH64 * (1 - 1e-9), LOG_SWITCH64 * (1 + 1e-9), 0.05,
    THR64 * (1 - 1e-9), THR64, THR64 * (1 + 1e-9), THR32, 1.0, 3.0, PI - 1e-6,
]  # fmt: skip
JAC_ANGLES = [0.0, 1e-7, 0.05, THR64 * (1 - 1e-6), THR64 * (1 + 1e-6), 1.0, 3.0, PI - 1e-6]
EDGE_ANGLES = [0.0, 1e-7, THR64 * (1 - 1e-9), THR64 * (1 + 1e-9), PI - 1e-6, PI]
# float32: coefficient switch at 0.6; the quaternion-log switch bracketed ±1% (float32 rounding
# of R moves |v| ≈ 1e-3 by ~1e-4 relative); the float64 switches for the float64 reference.
F32_ANGLES = [
    0.0, 1e-7, LOG_SWITCH64 * 0.99, LOG_SWITCH64 * 1.01, THR64 * (1 - 1e-5), THR64 * (1 + 1e-5),
    THR32 * (1 - 1e-5), THR32 * (1 + 1e-5), 1.0, 2.0, 3.0,
]  # fmt: skip
BATCH_SHAPES = [(), (1,), (3, 1, 2)]


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def unit_vectors(n: int, seed: int) -> torch.Tensor:
    d = torch.randn(n, 3, generator=gen(seed), dtype=F64)
    return d / d.norm(dim=-1, keepdim=True)


def twists(angles, n_dirs: int = 8, seed: int = 0, v_scale: float = 2.0) -> torch.Tensor:
    """(len(angles)·n_dirs, 6) twists [v, ω] with |ω| = angle and random v."""
    w = torch.tensor(angles, dtype=F64)[:, None, None] * unit_vectors(n_dirs, seed)[None]
    v = v_scale * torch.randn(len(angles), n_dirs, 3, generator=gen(seed + 1), dtype=F64)
    return torch.cat((v, w), dim=-1).reshape(-1, 6)


def random_transforms(n: int = 32, seed: int = 0, half_turns: bool = True) -> torch.Tensor:
    R = torch.tensor(Rotation.random(n, random_state=seed).as_matrix(), dtype=F64)
    if half_turns:
        axes = np.random.default_rng(seed).normal(size=(8, 3))
        axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
        H = [2 * np.outer(a, a) - np.eye(3) for a in axes] + [np.diag([1.0, -1, -1]), np.diag([-1.0, -1, 1])]
        R = torch.cat((R, torch.tensor(np.stack(H), dtype=F64), torch.eye(3, dtype=F64)[None]))
    p = 3 * torch.randn(R.shape[0], 3, generator=gen(seed + 7), dtype=F64)
    return se3.from_rotation_translation(R, p)


def assert_close(a, b, atol, rtol=0.0):
    torch.testing.assert_close(a, b, atol=atol, rtol=rtol)


def series_log_near_identity(M: torch.Tensor) -> torch.Tensor:
    """log(M) for M = I + X with |X| ≲ 1e-5: X - X²/2 + X³/3 - X⁴/4 (error ~|X|⁵)."""
    X = M - torch.eye(M.shape[-1], dtype=M.dtype)
    X2 = X @ X
    return X - X2 / 2 + X2 @ X / 3 - X2 @ X2 / 4


def mexp(xi: torch.Tensor) -> torch.Tensor:
    return torch.linalg.matrix_exp(se3.hat(xi))


def fd_jacobian(xi: torch.Tensor, side: str, eps: float = 1e-6) -> torch.Tensor:
    """Central FD of Log(Exp(ξ+εe_k) Exp(ξ)⁻¹) (left) or Log(Exp(ξ)⁻¹ Exp(ξ+εe_k)) (right).

    Exp is torch.linalg.matrix_exp and Log the near-identity matrix-log series: no torchspline code.
    """
    base = mexp(xi)
    base_inv = torch.linalg.inv(base)
    cols = []
    for k in range(6):
        e = torch.zeros(6, dtype=F64)
        e[k] = eps
        out = []
        for s in (1.0, -1.0):
            moved = mexp(xi + s * e)
            M = moved @ base_inv if side == "left" else base_inv @ moved
            out.append(se3.vee(series_log_near_identity(M)))
        cols.append((out[0] - out[1]) / (2 * eps))
    return torch.stack(cols, dim=-1)


# ----------------------------------------------------------------------------------------------
# hat / vee / tangent order


def test_hat_vee_and_tangent_order():
    xi = torch.randn(20, 6, generator=gen(1), dtype=F64)
    X = se3.hat(xi)
    assert X.shape == (20, 4, 4)
    assert_close(X[:, :3, :3], so3.hat(xi[:, 3:]), atol=0)  # ω last
    assert_close(X[:, :3, 3], xi[:, :3], atol=0)  # v first
    assert_close(X[:, 3], torch.zeros(20, 4, dtype=F64), atol=0)
    assert_close(se3.vee(X), xi, atol=0)


def test_exp_pure_translation_and_pure_rotation():
    v = torch.randn(10, 3, generator=gen(2), dtype=F64)
    zero = torch.zeros_like(v)
    T = se3.exp(torch.cat((v, zero), dim=-1))
    expected = torch.eye(4, dtype=F64).repeat(10, 1, 1)
    expected[:, :3, 3] = v
    assert_close(T, expected, atol=0)
    w = unit_vectors(10, 3) * 1.3
    T = se3.exp(torch.cat((zero, w), dim=-1))
    assert_close(T[:, :3, :3], so3.exp(w), atol=0)
    assert_close(T[:, :3, 3], zero, atol=0)
    # Log of a pure translation is [p, 0]; rotation/translation accessors.
    Tp = se3.from_rotation_translation(torch.eye(3, dtype=F64), v)
    assert_close(se3.log(Tp), torch.cat((v, zero), dim=-1), atol=0)
    assert_close(se3.rotation(T), so3.exp(w), atol=0)
    assert_close(se3.translation(Tp), v, atol=0)


# ----------------------------------------------------------------------------------------------
# exp / log


@pytest.mark.parametrize("angle", ANGLES + [PI, 5.0])
def test_exp_vs_matrix_exp(angle):
    xi = twists([angle], n_dirs=16, seed=10)
    T = se3.exp(xi)
    assert_close(T, mexp(xi), atol=1.5e-14)  # measured ≤ 5.8e-15
    assert_close(T[:, 3], torch.tensor([0, 0, 0, 1.0], dtype=F64).expand(16, 4), atol=0)
    assert_close(T[:, :3, :3], so3.exp(xi[:, 3:]), atol=0)
    assert_close(T[:, :3, 3], (so3.left_jacobian(xi[:, 3:]) @ xi[:, :3, None])[..., 0], atol=0)


@pytest.mark.parametrize("angle", ANGLES)
def test_log_exp_round_trip(angle):
    xi = twists([angle], n_dirs=32, seed=11)
    assert_close(se3.log(se3.exp(xi)), xi, atol=4e-15)  # measured ≤ 1.3e-15


def test_exp_log_round_trip_random_and_half_turns():
    T = random_transforms(64, seed=12)
    xi = se3.log(T)
    assert (xi[:, 3:].norm(dim=-1) <= PI * (1 + 1e-15)).all()
    assert_close(se3.exp(xi), T, atol=8e-15)  # measured ≤ 2.7e-15


def test_log_vs_scipy_logm():
    T = random_transforms(32, seed=13, half_turns=False)
    xi = se3.log(T)
    keep = xi[:, 3:].norm(dim=-1) < PI - 1e-3
    for i in torch.nonzero(keep)[:, 0].tolist():
        L = torch.tensor(np.real(scipy.linalg.logm(T[i].numpy())), dtype=F64)
        # scipy's logm is the less accurate side here (≤ 1.3e-12; Exp(Log(T)) - T is 1.9e-15).
        assert_close(xi[i], se3.vee(L), atol=5e-12)


def test_inverse():
    T = random_transforms(32, seed=14)
    Ti = se3.inverse(T)
    eye = torch.eye(4, dtype=F64).expand_as(T)
    assert_close(T @ Ti, eye, atol=1e-14)
    assert_close(Ti @ T, eye, atol=1e-14)
    assert_close(Ti, torch.linalg.inv(T), atol=1e-14)
    # Exp(-ξ) = Exp(ξ)⁻¹.
    xi = twists([0.0, 1.0, 3.0], seed=15)
    assert_close(se3.inverse(se3.exp(xi)), se3.exp(-xi), atol=1e-14)


# ----------------------------------------------------------------------------------------------
# adjoint, ad, bracket


def test_adjoint_identity():
    """T Exp(ξ) = Exp(Adj_T ξ) T, and Adj_T ξ = (T ξ^ T⁻¹)^∨."""
    T = random_transforms(32, seed=16)
    xi = 1.5 * torch.randn(T.shape[0], 6, generator=gen(17), dtype=F64)
    Adj = se3.adjoint(T)
    assert Adj.shape == (T.shape[0], 6, 6)
    moved = (Adj @ xi[..., None])[..., 0]
    assert_close(T @ se3.exp(xi), se3.exp(moved) @ T, atol=1e-13)
    assert_close(moved, se3.vee(T @ se3.hat(xi) @ torch.linalg.inv(T)), atol=1e-13)


def test_adjoint_group_homomorphism_and_inverse_apply():
    T1 = random_transforms(16, seed=18, half_turns=False)
    T2 = random_transforms(16, seed=19, half_turns=False)
    assert_close(se3.adjoint(T1 @ T2), se3.adjoint(T1) @ se3.adjoint(T2), atol=1e-13)
    eye6 = torch.eye(6, dtype=F64).expand(16, 6, 6)
    assert_close(se3.adjoint(T1) @ se3.adjoint(se3.inverse(T1)), eye6, atol=1e-13)
    xi = torch.randn(16, 6, generator=gen(20), dtype=F64)
    expected = (se3.adjoint(se3.inverse(T1)) @ xi[..., None])[..., 0]
    assert_close(se3.inverse_adjoint_apply(T1, xi), expected, atol=1e-13)
    assert_close(se3.inverse_adjoint_apply(T1, xi), torch.linalg.solve(se3.adjoint(T1), xi), atol=1e-13)


def test_bracket_and_ad():
    a = torch.randn(32, 6, generator=gen(21), dtype=F64)
    b = torch.randn(32, 6, generator=gen(22), dtype=F64)
    A, B = se3.hat(a), se3.hat(b)
    assert_close(se3.bracket(a, b), se3.vee(A @ B - B @ A), atol=1e-14)
    assert_close(se3.bracket(a, b), (se3.ad(a) @ b[..., None])[..., 0], atol=1e-14)
    assert_close(se3.bracket(a, b), -se3.bracket(b, a), atol=1e-15)


def test_ad_is_derivative_of_adjoint():
    """Adj_{Exp(ξ)} = matrix_exp(ad_ξ)."""
    xi = twists([0.0, 0.3, 1.0, 3.0], n_dirs=4, seed=23)
    assert_close(se3.adjoint(se3.exp(xi)), torch.linalg.matrix_exp(se3.ad(xi)), atol=1e-13)


# ----------------------------------------------------------------------------------------------
# Jacobians


@pytest.mark.parametrize("angle", JAC_ANGLES)
def test_jacobians_vs_finite_differences(angle):
    xi = twists([angle], n_dirs=4, seed=31)
    for i in range(xi.shape[0]):
        # Measured ≤ 3.5e-9 (FD rounding eps·|T|/ε and ε² truncation).
        assert_close(se3.left_jacobian(xi[i]), fd_jacobian(xi[i], "left"), atol=1e-8)
        assert_close(se3.right_jacobian(xi[i]), fd_jacobian(xi[i], "right"), atol=1e-8)


@pytest.mark.parametrize("angle", JAC_ANGLES + [PI, 4.0])
def test_jacobians_vs_ad_series(angle):
    """J_l(ξ) = Σ (ad ξ)ⁿ/(n+1)!, J_r(ξ) = Σ (-ad ξ)ⁿ/(n+1)! (Q is its upper-right block)."""
    xi = twists([angle], n_dirs=8, seed=32)
    ad = se3.ad(xi)
    Jl = block_series(ad)
    assert_close(se3.left_jacobian(xi), Jl, atol=1e-14)
    assert_close(se3.q_matrix(xi), Jl[:, :3, 3:], atol=1e-14)
    assert_close(se3.right_jacobian(xi), block_series(-ad), atol=1e-14)


@pytest.mark.parametrize("angle", JAC_ANGLES + [PI])
def test_jacobian_identities(angle):
    xi = twists([angle], n_dirs=8, seed=33)
    eye = torch.eye(6, dtype=F64).expand(xi.shape[0], 6, 6)
    Jl, Jr = se3.left_jacobian(xi), se3.right_jacobian(xi)
    Jl_inv, Jr_inv = se3.left_jacobian_inv(xi), se3.right_jacobian_inv(xi)
    for J, Ji in ((Jl, Jl_inv), (Jr, Jr_inv)):
        assert torch.isfinite(Ji).all()
        assert_close(J @ Ji, eye, atol=3e-15)  # measured ≤ 7.8e-16
        assert_close(Ji @ J, eye, atol=3e-15)
    assert_close(Jr, se3.left_jacobian(-xi), atol=0)
    assert_close(Jr_inv, se3.left_jacobian_inv(-xi), atol=0)
    assert_close(Jl, se3.adjoint(se3.exp(xi)) @ Jr, atol=1e-13)
    # J(ξ) ξ = ξ.
    assert_close((Jl @ xi[..., None])[..., 0], xi, atol=1e-14)


def test_log_derivative_is_left_jacobian_inverse():
    """d Log(Exp(δ) T̄)/dδ at δ = 0 equals J_l⁻¹(Log T̄)."""
    angles = [
        0.0, 1e-7, LOG_SWITCH64 * (1 - 1e-6), LOG_SWITCH64 * (1 + 1e-6), 0.05, THR64 * (1 - 1e-6),
        THR64 * (1 + 1e-6), 1.0, 3.0, PI - 1e-6,
    ]  # fmt: skip
    for xi_bar in twists(angles, n_dirs=2, seed=34):
        T_bar = se3.exp(xi_bar)
        J = torch.autograd.functional.jacobian(lambda d: se3.log(se3.exp(d) @ T_bar), torch.zeros(6, dtype=F64))
        assert_close(J, se3.left_jacobian_inv(se3.log(T_bar)), atol=8e-15)  # measured ≤ 2.6e-15


# ----------------------------------------------------------------------------------------------
# gradients


def _edge_T_bar(angle: float) -> torch.Tensor:
    if angle == PI:
        R = torch.stack(
            [torch.diag(torch.tensor(d, dtype=F64)) for d in ([1.0, -1, -1], [-1.0, 1, -1])]
            + [2 * torch.outer(a, a) - torch.eye(3, dtype=F64) for a in unit_vectors(2, 41)]
        )
        p = torch.randn(4, 3, generator=gen(42), dtype=F64)
        return se3.from_rotation_translation(R, p)
    return se3.exp(twists([angle], n_dirs=4, seed=43))


@pytest.mark.parametrize("angle", EDGE_ANGLES)
def test_gradients_finite_at_edges(angle):
    xi = twists([angle], n_dirs=4, seed=44).requires_grad_(True)
    for f in (
        se3.exp,
        se3.left_jacobian,
        se3.right_jacobian,
        se3.left_jacobian_inv,
        se3.right_jacobian_inv,
        se3.q_matrix,
    ):
        (g,) = torch.autograd.grad(f(xi).sum(), xi)
        assert torch.isfinite(g).all(), f.__name__
    T_bar = _edge_T_bar(angle)
    delta = torch.zeros(T_bar.shape[0], 6, dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(se3.log(se3.exp(delta) @ T_bar).sum(), delta)
    assert torch.isfinite(g).all()
    Tm = T_bar.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(se3.log(Tm).sum(), Tm)
    assert torch.isfinite(g).all()
    # float32 too.
    xi32 = xi.detach().float().requires_grad_(True)
    (g,) = torch.autograd.grad(se3.exp(xi32).sum() + se3.left_jacobian_inv(xi32).sum(), xi32)
    assert torch.isfinite(g).all()
    d32 = torch.zeros(T_bar.shape[0], 6, requires_grad=True)
    (g,) = torch.autograd.grad(se3.log(se3.exp(d32) @ T_bar.float()).sum(), d32)
    assert torch.isfinite(g).all()


@pytest.mark.parametrize("angle", [0.0, 1e-3, 0.2, 1.5, PI - 1e-3])
@pytest.mark.parametrize(
    "f",
    [se3.exp, se3.left_jacobian, se3.right_jacobian, se3.left_jacobian_inv, se3.right_jacobian_inv],
    ids=lambda f: f.__name__,
)
def test_gradcheck(f, angle):
    xi = twists([angle], n_dirs=1, seed=45).requires_grad_(True)
    assert torch.autograd.gradcheck(f, (xi,))


@pytest.mark.parametrize("angle", [0.0, 1e-3, 0.2, 1.5, PI - 1e-3])
def test_gradcheck_log_through_left_perturbation(angle):
    T_bar = se3.exp(twists([angle], n_dirs=2, seed=46))
    delta = torch.zeros(2, 6, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d: se3.log(se3.exp(d) @ T_bar), (delta,))


# ----------------------------------------------------------------------------------------------
# shapes and dtypes


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_batch_shapes(shape):
    xi = torch.randn(*shape, 6, generator=gen(51), dtype=F64)
    b = torch.randn(*shape, 6, generator=gen(52), dtype=F64)
    T = se3.exp(xi)
    assert T.shape == (*shape, 4, 4)
    assert se3.hat(xi).shape == (*shape, 4, 4)
    assert se3.vee(se3.hat(xi)).shape == (*shape, 6)
    assert se3.log(T).shape == (*shape, 6)
    assert se3.inverse(T).shape == (*shape, 4, 4)
    assert se3.adjoint(T).shape == (*shape, 6, 6)
    assert se3.inverse_adjoint_apply(T, b).shape == (*shape, 6)
    assert se3.ad(xi).shape == (*shape, 6, 6)
    assert se3.bracket(xi, b).shape == (*shape, 6)
    assert se3.q_matrix(xi).shape == (*shape, 3, 3)
    for f in (se3.left_jacobian, se3.right_jacobian, se3.left_jacobian_inv, se3.right_jacobian_inv):
        assert f(xi).shape == (*shape, 6, 6), f.__name__
    assert se3.rotation(T).shape == (*shape, 3, 3)
    assert se3.translation(T).shape == (*shape, 3)
    assert se3.from_rotation_translation(se3.rotation(T), se3.translation(T)).shape == (*shape, 4, 4)
    # Batched equals element-wise.
    flat_xi, flat_T = xi.reshape(-1, 6), T.reshape(-1, 4, 4)
    for i in range(flat_xi.shape[0]):
        assert_close(flat_T[i], se3.exp(flat_xi[i]), atol=1e-15)
        assert_close(se3.log(T).reshape(-1, 6)[i], se3.log(flat_T[i]), atol=1e-15)


def test_from_rotation_translation_broadcasts():
    R = so3.exp(torch.randn(5, 1, 3, generator=gen(53), dtype=F64))
    p = torch.randn(4, 3, generator=gen(54), dtype=F64)
    T = se3.from_rotation_translation(R, p)
    assert T.shape == (5, 4, 4, 4)
    assert_close(T[2, 3, :3, :3], R[2, 0], atol=0)
    assert_close(T[2, 3, :3, 3], p[3], atol=0)
    assert_close(T[2, 3, 3], torch.tensor([0, 0, 0, 1.0], dtype=F64), atol=0)


def test_float32_matches_float64():
    xi32 = twists(F32_ANGLES, n_dirs=16, seed=55).float()
    xi64 = xi32.double()
    T32 = se3.exp(xi32)
    # measured: exp 5.9e-7, log 7.5e-7, J_l 6.9e-7, J_l⁻¹ 7.7e-7 (|v| ≲ 7, so ~ |v|·eps).
    checks = {
        "exp": (T32, se3.exp(xi64), 1.5e-6),
        "log": (se3.log(T32), se3.log(T32.double()), 1.5e-6),
        "left_jacobian": (se3.left_jacobian(xi32), se3.left_jacobian(xi64), 2e-6),
        "left_jacobian_inv": (se3.left_jacobian_inv(xi32), se3.left_jacobian_inv(xi64), 2e-6),
    }
    for name, (a, b, tol) in checks.items():
        assert a.dtype == torch.float32, name
        err = (a.double() - b).abs().max().item()
        assert err <= tol, (name, err)


@pytest.mark.parametrize(
    "call, arg",
    [(se3.exp, torch.zeros(3)), (se3.hat, torch.zeros(2, 3)), (se3.log, torch.eye(3))],
)
def test_wrong_trailing_shapes_raise(call, arg):
    with pytest.raises(ValueError, match="se3.* input must have shape"):
        call(arg)
