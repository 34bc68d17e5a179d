"""Functional SO(2) ops (torchspline.lie.so2) against independent oracles.

Oracles: the closed form [[cos θ, -sin θ], [sin θ, cos θ]] and math.atan2 evaluated in Python
floats, torch.linalg.matrix_exp of θ^, numpy's SVD (nearest rotation), central finite differences
(Jacobians, tangent gradients), autograd through Exp/Log (the *_transpose_apply functions as
vector–Jacobian products) and torch.autograd.gradcheck in float64.

SO(2) is abelian: Adj = J_l = J_r = J⁻¹ = 1 and the bracket vanishes. The tests check these
against their definitions (R Exp(v) R⁻¹, Exp(θ + ε) vs Exp(θ) Exp(J_r ε), d Log(Exp(δ) R)/dδ)
rather than trusting the constants. Edge angles: 0, 1e-7, π - 1e-6, π and -π (Log returns +π).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck, gradgradcheck

from torchspline._validation import manifold_tolerance
from torchspline.lie import so2, so3

F64, F32 = torch.float64, torch.float32
PI = math.pi
EDGE_ANGLES = [0.0, 1e-7, -1e-7, 0.3, -2.0, PI - 1e-6, -(PI - 1e-6), PI]
BATCH_SHAPES = [(), (1,), (3, 1, 2)]


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def angles(values, dtype=F64) -> torch.Tensor:
    return torch.tensor(values, dtype=F64)[:, None].to(dtype)


def closed_form(theta: float) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s], [s, c]], dtype=F64)


def wrap(theta: float) -> float:
    """θ mapped to (-π, π], in Python floats."""
    out = math.remainder(theta, 2 * PI)
    return PI if out <= -PI else out


def random_angles(n: int, seed: int, scale: float = 2.0) -> torch.Tensor:
    return scale * torch.randn(n, 1, generator=gen(seed), dtype=F64)


def assert_close(a, b, atol, rtol=0.0):
    torch.testing.assert_close(a, b, atol=atol, rtol=rtol)


def matvec(M, v):
    return (M @ v.unsqueeze(-1)).squeeze(-1)


# ----------------------------------------------------------------------------------------------
# hat / vee, exp / log


def test_hat_vee():
    t = random_angles(20, 1)
    W = so2.hat(t)
    assert W.shape == (20, 2, 2)
    assert_close(W, -W.mT, atol=0)
    assert_close(W[:, 1, 0:1], t, atol=0)
    assert_close(so2.vee(W), t, atol=0)
    # θ^ b = θ J b, J the rotation by +π/2.
    b = torch.randn(20, 2, generator=gen(2), dtype=F64)
    assert_close(matvec(W, b), t * torch.stack((-b[:, 1], b[:, 0]), dim=-1), atol=0)


@pytest.mark.parametrize("theta", EDGE_ANGLES + [-PI, 4.0, -7.0])
def test_exp_vs_closed_form_and_matrix_exp(theta):
    for dtype in (F64, F32):
        R = so2.exp(angles([theta], dtype))[0]
        assert R.dtype == dtype
        tol = 2e-16 if dtype == F64 else 1e-7
        assert_close(R.double(), closed_form(float(np.float32(theta)) if dtype == F32 else theta), atol=tol)
    # matrix_exp is the less accurate side (1.2e-15 at θ = π, growing with |θ|).
    t = angles([theta])
    assert_close(so2.exp(t), torch.linalg.matrix_exp(so2.hat(t)), atol=4e-15 * max(1.0, abs(theta)))


def test_exp_is_a_homomorphism_and_inverse():
    a, b = random_angles(30, 3), random_angles(30, 4)
    assert_close(so2.exp(a) @ so2.exp(b), so2.exp(a + b), atol=1e-15)
    R = so2.exp(a)
    assert_close(so2.inverse(R), torch.linalg.inv(R), atol=1e-15)
    assert_close(so2.inverse(R), so2.exp(-a), atol=0)
    assert_close(R @ so2.inverse(R), torch.eye(2, dtype=F64).expand(30, 2, 2), atol=1e-15)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_log_vs_atan2_and_range(dtype):
    values = EDGE_ANGLES + [-PI, 3 * PI, -3 * PI, 4.0, -4.0, 2 * PI - 1e-6, 100.0]
    t = angles(values, dtype)
    out = so2.log(so2.exp(t))
    assert out.shape == t.shape and out.dtype == dtype
    expected = torch.tensor([wrap(float(v)) for v in t.double()[:, 0]], dtype=F64)[:, None]
    # Half-turns: exp rounds sin(±π) to ±eps, so Log may land on either side of ±π; the range
    # (-π, π] maps both to +π. Everything else: within rounding of the wrapped angle.
    tol = 4e-15 if dtype == F64 else 2e-6
    diff = (out.double() - expected).abs()
    diff = torch.minimum(diff, (diff - 2 * PI).abs())  # ±π are the same rotation
    assert diff.max().item() <= tol
    assert ((out > -PI) & (out <= (PI if dtype == F64 else float(np.float32(PI))))).all()
    # The exact half-turn is +π, also when its sine entries are ±0.0 (atan2(-0.0, -2) = -π).
    R = torch.tensor([[[-1.0, 0.0], [0.0, -1.0]], [[-1.0, 0.0], [-0.0, -1.0]], [[-1.0, -0.0], [0.0, -1.0]]], dtype=dtype)
    assert torch.equal(so2.log(R), torch.full((3, 1), PI, dtype=dtype))
    if dtype == F64:
        # Exp(±π) has sine entries ±1.2e-16, where atan2 rounds to ±π: both give +π (the
        # half-open range). (In float32, float32(π) > π: its Log is -π + 8.7e-8, correctly.)
        half = so2.log(so2.exp(angles([PI, -PI], dtype)))
        assert torch.equal(half, torch.full((2, 1), PI, dtype=dtype))


def test_log_exp_round_trip_and_exp_log():
    t = torch.cat((random_angles(200, 5, scale=1.0).clamp(-PI + 1e-6, PI - 1e-6), angles(EDGE_ANGLES)))
    assert_close(so2.log(so2.exp(t)), t, atol=4e-16)
    R = so2.exp(random_angles(100, 6, scale=10.0))
    assert_close(so2.exp(so2.log(R)), R, atol=4e-16)


def test_log_derivative_is_left_jacobian_inverse():
    """d Log(Exp(δ) R̄)/dδ = J_l⁻¹ = 1 (left perturbation), also at the edges."""
    for theta in EDGE_ANGLES:
        R_bar = so2.exp(angles([theta]))[0]
        J = torch.autograd.functional.jacobian(lambda d: so2.log(so2.exp(d) @ R_bar), torch.zeros(1, dtype=F64))
        assert_close(J, so2.left_jacobian_inv(so2.log(R_bar)), atol=1e-15)


# ----------------------------------------------------------------------------------------------
# adjoint, bracket, Jacobians


def test_adjoint_and_bracket():
    R = so2.exp(random_angles(20, 7))
    v = random_angles(20, 8)
    Adj = so2.adjoint(R)
    assert Adj.shape == (20, 1, 1)
    # Adj_R v = (R v^ R⁻¹)^∨ and Exp(Adj_R v) = R Exp(v) R⁻¹.
    assert_close(matvec(Adj, v), so2.vee(R @ so2.hat(v) @ R.mT), atol=1e-15)
    assert_close(so2.exp(matvec(Adj, v)), R @ so2.exp(v) @ so2.inverse(R), atol=1e-15)
    assert_close(so2.inverse_adjoint_apply(R, v), matvec(so2.adjoint(so2.inverse(R)), v), atol=0)
    A, B = so2.hat(v), so2.hat(random_angles(20, 9))
    assert_close(so2.bracket(v, so2.vee(B)), so2.vee(A @ B - B @ A), atol=0)


@pytest.mark.parametrize("theta", EDGE_ANGLES)
def test_jacobians_vs_finite_differences(theta):
    """Exp(θ + ε) = Exp(θ) Exp(J_r ε) = Exp(J_l ε) Exp(θ), read off by central differences with
    matrix_exp and the closed-form Log (atan2 of a near-identity rotation)."""
    t = angles([theta])
    eps = 1e-6
    base = torch.linalg.matrix_exp(so2.hat(t))
    moved = [torch.linalg.matrix_exp(so2.hat(t + s * eps)) for s in (1.0, -1.0)]

    def angle(M):
        return torch.atan2(M[..., 1, 0], M[..., 0, 0])[..., None, None]

    right = (angle(base.mT @ moved[0]) - angle(base.mT @ moved[1])) / (2 * eps)
    left = (angle(moved[0] @ base.mT) - angle(moved[1] @ base.mT)) / (2 * eps)
    assert_close(so2.right_jacobian(t), right, atol=1e-9)
    assert_close(so2.left_jacobian(t), left, atol=1e-9)
    one = torch.ones(1, 1, 1, dtype=F64)
    for f in (so2.left_jacobian, so2.right_jacobian, so2.left_jacobian_inv, so2.right_jacobian_inv):
        assert_close(f(t), one, atol=0)
    # The second-order residual of Exp(θ + ε) ≈ Exp(θ) Exp(J_r ε) vanishes (exact in SO(2)).
    e = torch.tensor([[0.3]], dtype=F64)
    assert_close(so2.exp(t + e), so2.exp(t) @ so2.exp(matvec(so2.right_jacobian(t), e)), atol=1e-15)


# ----------------------------------------------------------------------------------------------
# cotangent operations of the analytic backward


def vjp(fn, x, cotangent):
    """cotangentᵀ d fn/dx at x (autograd)."""
    return torch.autograd.functional.vjp(fn, x, cotangent)[1]


def test_transpose_applications_vs_autograd():
    """Each *_transpose_apply is the vector–Jacobian product of the map it transposes."""
    theta = torch.cat((random_angles(6, 10), angles([0.0, PI - 1e-6])))
    R = so2.exp(theta)
    y = random_angles(8, 11)
    zero = torch.zeros_like(theta)
    # Adj_{R⁻¹}ᵀ: v ↦ Log(R⁻¹ Exp(v) R) (= Adj_{R⁻¹} v to first order).
    ref = vjp(lambda v: so2.log(so2.inverse(R) @ so2.exp(v) @ R), zero, y)
    assert_close(so2.inverse_adjoint_transpose_apply(R, y), ref, atol=1e-15)
    # ad_vᵀ: b ↦ [v, b] (the matrix commutator).
    ref = vjp(lambda b: so2.vee(so2.hat(theta) @ so2.hat(b) - so2.hat(b) @ so2.hat(theta)), zero, y)
    assert_close(so2.ad_transpose_apply(theta, y), ref, atol=0)
    # J_rᵀ: ε ↦ Log(Exp(θ)⁻¹ Exp(θ + ε)); J_r⁻¹ᵀ: δ ↦ Log(Exp(θ) Exp(δ)) - θ.
    ref = vjp(lambda e: so2.log(so2.inverse(so2.exp(theta)) @ so2.exp(theta + e)), zero, y)
    assert_close(so2.right_jacobian_transpose_apply(theta, y), ref, atol=1e-15)
    ref = vjp(lambda d: so2.log(so2.exp(theta) @ so2.exp(d)), zero, y)
    assert_close(so2.right_jacobian_inv_transpose_apply(theta, y), ref, atol=1e-15)


def test_tangent_gradients_vs_finite_differences():
    theta = random_angles(20, 12)
    R = so2.exp(theta)
    M = torch.randn(20, 2, 2, generator=gen(13), dtype=F64)
    h = 1e-6

    def fd(side):
        moved = [(R @ so2.exp(angles([s * h]))) if side == "right" else (so2.exp(angles([s * h])) @ R) for s in (1, -1)]
        return (((M * moved[0]).sum((-1, -2)) - (M * moved[1]).sum((-1, -2))) / (2 * h))[:, None]

    assert_close(so2.right_tangent_gradient(R, M), fd("right"), atol=1e-9)
    assert_close(so2.left_tangent_gradient(R, M), fd("left"), atol=1e-9)


def test_tangential_matrix_gradient():
    """The tangential gradient has left cotangent g, lies in the tangent space at R, and gives the
    exact gradient through an on-manifold parameterization R = Exp(θ)."""
    theta = random_angles(20, 14).requires_grad_(True)
    R = so2.exp(theta)
    g = random_angles(20, 15)
    T = so2.tangential_matrix_gradient(R.detach(), g)
    assert_close(so2.left_tangent_gradient(R.detach(), T), g, atol=1e-15)
    A = T @ R.detach().mT
    assert_close(A, -A.mT, atol=1e-15)  # T R⁻¹ is skew
    # A Euclidean gradient G and its tangential projection give the same gradient for θ.
    G = torch.randn(20, 2, 2, generator=gen(16), dtype=F64)
    T = so2.tangential_matrix_gradient(R.detach(), so2.left_tangent_gradient(R.detach(), G))
    (from_G,) = torch.autograd.grad(R, theta, G, retain_graph=True)
    (from_T,) = torch.autograd.grad(R, theta, T)
    assert_close(from_T, from_G, atol=1e-14)


# ----------------------------------------------------------------------------------------------
# normalize / project / check_rotations


def test_project_and_normalize():
    R = so2.exp(random_angles(16, 17))
    assert_close(so2.project(R), R, atol=4e-16)
    drifted = R * (1 + 1e-9)
    drifted[:, 0, 1] += 1e-10
    clean = so2.normalize(drifted)
    assert (clean.mT @ clean - torch.eye(2, dtype=F64)).abs().max() < 4e-16
    assert_close(clean, R, atol=1e-8)
    # Far from SO(2): the Frobenius-nearest rotation, against numpy's SVD (Procrustes).
    noisy = R + 0.3 * torch.randn(16, 2, 2, generator=gen(18), dtype=F64)
    P = so2.project(noisy)
    for Mi, Pi in zip(noisy.numpy(), P.numpy()):
        U, _, Vt = np.linalg.svd(Mi)
        D = np.diag([1.0, np.linalg.det(U @ Vt)])
        np.testing.assert_allclose(Pi, U @ D @ Vt, atol=1e-14)
    # Degenerate (every rotation equally near) -> identity; NaN / Inf give NaN, per element.
    inf = R[1].clone()
    inf[0, 1] = float("inf")
    reflection = torch.diag(torch.tensor([1.0, -1.0], dtype=F64))
    bad = torch.stack((reflection, torch.full((2, 2), float("nan"), dtype=F64), R[0], inf))
    out = so2.project(bad)
    assert_close(out[0], torch.eye(2, dtype=F64), atol=0)
    assert torch.isnan(out[1]).all() and torch.isnan(out[3]).all()
    assert_close(out[2], R[0], atol=4e-16)
    # Gradients are finite at the degenerate input too.
    x = bad[[0, 2]].clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(so2.project(x).sum(), x)
    assert torch.isfinite(grad).all()


def test_check_rotations():
    for dtype in (F64, F32):
        R = so2.exp(random_angles(10, 19)).to(dtype)
        so2.check_rotations(R, "knots")
        so2.check_rotations(R[:0], "knots")  # empty is fine
        so2.check_rotations(R * (1 + 0.2 * manifold_tolerance(dtype)), "knots")
        with pytest.raises(ValueError, match=r"knots are not rotation matrices: max \|RᵀR - I\|.*so2.project"):
            so2.check_rotations(R * (1 + 10 * manifold_tolerance(dtype)), "knots")
        reflection = R.clone()
        reflection[3, :, 1] *= -1
        with pytest.raises(ValueError, match=r"knots contain reflections"):
            so2.check_rotations(reflection, "knots")
        nan = R.clone()
        nan[2, 0, 0] = float("nan")
        with pytest.raises(ValueError, match="not rotation matrices"):
            so2.check_rotations(nan, "knots")


# ----------------------------------------------------------------------------------------------
# gradients


@pytest.mark.parametrize("theta", EDGE_ANGLES)
def test_gradients_finite_and_gradcheck_at_edges(theta):
    for dtype in (F64, F32):
        t = angles([theta, -theta], dtype).requires_grad_(True)
        (g,) = torch.autograd.grad(so2.exp(t).sum() + so2.log(so2.exp(t)).sum(), t)
        assert torch.isfinite(g).all()
    t = angles([theta]).requires_grad_(True)
    assert gradcheck(so2.exp, (t,))
    assert gradgradcheck(so2.exp, (t,))
    if abs(theta) < PI - 1e-5:  # Log jumps at ±π: the numerical derivative (step 1e-6) would straddle it
        R_bar = so2.exp(angles([theta])).detach()
        assert gradcheck(lambda d: so2.log(so2.exp(d) @ R_bar), (torch.zeros(1, 1, dtype=F64, requires_grad=True),))


def test_gradcheck_matrix_functions():
    R = so2.exp(angles([0.0, 1.0, -2.5])) + 0.01 * torch.randn(3, 2, 2, generator=gen(20), dtype=F64)
    R.requires_grad_(True)
    G = torch.randn(3, 2, 2, generator=gen(21), dtype=F64, requires_grad=True)
    g = random_angles(3, 22).requires_grad_(True)
    assert gradcheck(so2.log, (R,))
    assert gradcheck(so2.project, (R,))
    assert gradcheck(so2.right_tangent_gradient, (R, G))
    assert gradcheck(so2.left_tangent_gradient, (R, G))
    assert gradcheck(so2.tangential_matrix_gradient, (R, g))


# ----------------------------------------------------------------------------------------------
# shapes, dtypes, inputs


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_batch_shapes(shape):
    t = torch.randn(*shape, 1, generator=gen(23), dtype=F64)
    y = torch.randn(*shape, 1, generator=gen(24), dtype=F64)
    R = so2.exp(t)
    M = torch.randn(*shape, 2, 2, generator=gen(25), dtype=F64)
    assert R.shape == (*shape, 2, 2)
    assert so2.hat(t).shape == (*shape, 2, 2) and so2.vee(so2.hat(t)).shape == (*shape, 1)
    assert so2.log(R).shape == (*shape, 1)
    assert so2.inverse(R).shape == (*shape, 2, 2)
    assert so2.adjoint(R).shape == (*shape, 1, 1)
    for f in (so2.left_jacobian, so2.right_jacobian, so2.left_jacobian_inv, so2.right_jacobian_inv):
        assert f(t).shape == (*shape, 1, 1), f.__name__
    for f in (so2.inverse_adjoint_apply, so2.inverse_adjoint_transpose_apply, so2.tangential_matrix_gradient):
        assert f(R, y).shape == ((*shape, 2, 2) if f is so2.tangential_matrix_gradient else (*shape, 1)), f.__name__
    for f in (so2.bracket, so2.ad_transpose_apply, so2.right_jacobian_transpose_apply, so2.right_jacobian_inv_transpose_apply):
        assert f(t, y).shape == (*shape, 1), f.__name__
    assert so2.right_tangent_gradient(R, M).shape == (*shape, 1)
    assert so2.left_tangent_gradient(R, M).shape == (*shape, 1)
    assert so2.project(M).shape == (*shape, 2, 2) and so2.normalize(R).shape == (*shape, 2, 2)
    # Batched equals element-wise.
    flat = t.reshape(-1, 1)
    for i in range(flat.shape[0]):
        assert_close(R.reshape(-1, 2, 2)[i], so2.exp(flat[i]), atol=0)
        assert_close(so2.log(R).reshape(-1, 1)[i], so2.log(R.reshape(-1, 2, 2)[i]), atol=0)


def test_pairs_broadcast_and_return_fresh_tensors():
    R = so2.exp(torch.randn(4, 1, 1, generator=gen(26), dtype=F64))
    y = torch.randn(5, 1, generator=gen(27), dtype=F64)
    for f in (so2.inverse_adjoint_apply, so2.inverse_adjoint_transpose_apply):
        out = f(R, y)
        assert out.shape == (4, 5, 1)
        assert_close(out, y.expand(4, 5, 1), atol=0)
    t = torch.randn(4, 1, 1, generator=gen(28), dtype=F64)
    for f in (so2.right_jacobian_transpose_apply, so2.right_jacobian_inv_transpose_apply):
        assert f(t, y).shape == (4, 5, 1)
    assert torch.count_nonzero(so2.bracket(t, y)) == 0 and so2.bracket(t, y).shape == (4, 5, 1)
    # The identity maps copy: writing into the result leaves the input alone.
    out = so2.inverse_adjoint_apply(so2.exp(y), y)
    out += 1
    assert not torch.equal(out, y)


def test_float32_matches_float64():
    t32 = torch.cat((random_angles(256, 29, scale=3.0), angles(EDGE_ANGLES))).float()
    t64 = t32.double()
    R32 = so2.exp(t32)
    assert R32.dtype == F32
    assert (R32.double() - so2.exp(t64)).abs().max().item() <= 2e-7
    assert (so2.log(R32).double() - so2.log(R32.double())).abs().max().item() <= 5e-7
    assert (so2.project(R32).double() - so2.project(R32.double())).abs().max().item() <= 2e-7


def test_same_function_names_as_so3():
    """Every so3 function that applies to SO(2) (not the quaternion ones) exists here."""
    quaternion_only = {"from_quaternion", "to_quaternion", "log_from_quaternion", "check_trailing", "cross"}
    names = {n for n in dir(so3) if not n.startswith("_") and callable(getattr(so3, n)) and n not in quaternion_only}
    names -= {"annotations", "Tensor"}
    missing = {n for n in names if not callable(getattr(so2, n, None))}
    assert not missing
    assert callable(so2.check_rotations)


@pytest.mark.parametrize(
    "call, arg, match",
    [
        (so2.exp, torch.zeros(2, 3), r"so2.exp input must have shape \(..., 1\), got \(2, 3\)"),
        (so2.hat, torch.zeros(2), r"so2.hat input must have shape \(..., 1\)"),
        (so2.log, torch.eye(3), r"so2.log input must have shape \(..., 2, 2\), got \(3, 3\)"),
        (so2.vee, torch.zeros(3, 3), r"so2.vee input must have shape"),
        (so2.left_jacobian, torch.zeros(3), r"so2.left_jacobian input must have shape"),
    ],
)
def test_wrong_inputs_raise(call, arg, match):
    with pytest.raises(ValueError, match=match):
        call(arg)


def test_wrong_dtypes_and_pairs_raise():
    with pytest.raises(TypeError, match="so2.exp input must be float32 or float64"):
        so2.exp(torch.zeros(3, 1, dtype=torch.int64))
    with pytest.raises(TypeError, match="must be a torch.Tensor"):
        so2.exp([0.0])
    R = so2.exp(torch.zeros(3, 1, dtype=F64))
    with pytest.raises(TypeError, match="same dtype"):
        so2.inverse_adjoint_apply(R, torch.zeros(3, 1, dtype=F32))
    with pytest.raises(ValueError, match="batch shapes do not broadcast"):
        so2.inverse_adjoint_apply(R, torch.zeros(4, 1, dtype=F64))
