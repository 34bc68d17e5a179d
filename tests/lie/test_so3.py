"""Functional SO(3) ops (torchspline.lie.so3) against independent oracles.

Oracles: scipy.spatial.transform.Rotation (exp, log, quaternions, and the finite-difference
Jacobians), torch.linalg.matrix_exp, pytorch_kinematics (quaternions), numpy Rodrigues /
2aaᵀ - I for exact half-turns, the series J_l(φ) = Σ (φ^)ⁿ/(n+1)! (via a block matrix
exponential), mpmath (the quaternion-log factor) and torch.autograd.gradcheck.

Switches probed on both sides: the coefficient Taylor switch θ_s = _series.small_angle_threshold
(0.3 in float64, 0.6 in float32), the quaternion-log series switch |v| = sin(θ/2) = 1e-3
(θ ≈ 2.0e-3) and, as a regression probe, the old one at |v| = 0.05 (θ ≈ 0.1000417).

Measured tolerances (float64 unless stated), asserted with 2-5× margin:
  * exp vs scipy: ≤ 1.0e-15 (θ ≤ 2π); vs matrix_exp(hat φ): ≤ 3.2e-15 (θ up to 6); log vs scipy:
    ≤ 8.9e-16 (θ ≤ π - 1e-6).
  * Log(Exp(φ)) - φ: ≤ 8.9e-16 absolute, ≤ 4.4e-16 relative, both sides of every switch included
    (before the atan series was restricted to |v| < 1e-3 it was 9.3e-15 just below |v| = 0.05).
    Exp(Log(R)) - R: ≤ 7.8e-16 for all test rotations, exact half-turns included (≤ 5.6e-16);
    R → q → R: ≤ 8.9e-16. log_from_quaternion vs mpmath: ≤ 2.5e-16 relative.
  * Jacobians vs central finite differences (ε = 1e-6, scipy): ≤ 3.1e-10, J_r⁻¹ ≤ 4.2e-10
    (asserted 1e-9); J_r⁻¹ vs FD of eq. 9 with ε shrunk near π: ≤ 8.7e-9; algebraic identities
    ≤ 6.7e-16; d Log(Exp(δ) R̄)/dδ (autograd) vs J_l⁻¹: ≤ 5.6e-16.
  * Hessians of log / to_quaternion at R̄ = I are exact; at axis-aligned R̄ they match central
    differences of the gradient to ≤ 1.5e-10.
  * float32 vs float64 on identical inputs (|φ| ≤ 3 and edge angles): exp 2.9e-7, J_l/J_r 1.5e-7,
    J⁻¹ 2.1e-7, log 2.8e-7, to_quaternion 1.2e-7; float32 Log(Exp(φ)) - φ ≤ 2.4e-7,
    Exp(Log(R)) - R ≤ 4.3e-7.
"""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest
import pytorch_kinematics as pk
import torch
from scipy.spatial.transform import Rotation

from torchspline.lie import _series, so3

from .oracles import block_series

F64 = torch.float64
F32 = torch.float32
PI = math.pi
THR64 = _series.small_angle_threshold(F64)  # Taylor switch of the coefficients (θ), 0.3
THR32 = _series.small_angle_threshold(F32)  # 0.6
# log_from_quaternion uses the atan series for |v|² < 1e-6, i.e. |v| = sin(θ/2) < 1e-3 (a
# literal in so3.py, not exposed), θ ≈ 2.0e-3; it used to switch at |v| = 0.05 (θ ≈ 0.1000417),
# where the 5-term series was 9e-15 off: that old switch stays in the lists as a regression probe.
LOG_SWITCH_V = 1e-3
LOG_SWITCH64 = 2 * math.asin(LOG_SWITCH_V)
OLD_LOG_SWITCH_V = 0.05
OLD_LOG_SWITCH64 = 2 * math.asin(OLD_LOG_SWITCH_V)

# Angles at which Log(Exp(φ)) must reproduce φ (all < π): both sides of every switch.
ROUNDTRIP_ANGLES = [
    0.0,
    1e-12,
    1e-7,
    1e-4,
    LOG_SWITCH64 * (1 - 1e-9),
    LOG_SWITCH64 * (1 + 1e-9),
    0.05,
    OLD_LOG_SWITCH64 * (1 - 1e-9),
    OLD_LOG_SWITCH64 * (1 + 1e-9),
    THR64 * (1 - 1e-9),
    THR64,
    THR64 * (1 + 1e-9),
    THR32,
    1.0,
    3.0,
    PI - 1e-6,
    PI - 1e-9,
]
EDGE_ANGLES = [
    0.0,
    1e-7,
    LOG_SWITCH64 * (1 - 1e-6),
    LOG_SWITCH64 * (1 + 1e-6),
    THR64 * (1 - 1e-9),
    THR64 * (1 + 1e-9),
    PI - 1e-6,
    PI,
]
JAC_ANGLES = [0.0, 1e-7, 1e-4, 0.05, THR64 * (1 - 1e-6), THR64 * (1 + 1e-6), 1.0, 3.0, PI - 1e-6, PI]
# float32: the coefficients switch at θ = 0.6; float32 rounding of R (~6e-8) moves |v| ≈ 1e-3 by
# ~1e-4 relative, so the quaternion-log switch is bracketed ±1% there. The float64 switches are
# kept too (the float64 reference goes through them).
F32_ANGLES = [
    0.0, 1e-7, 1e-4, LOG_SWITCH64 * 0.99, LOG_SWITCH64 * 1.01, THR64 * (1 - 1e-5), THR64 * (1 + 1e-5),
    THR32 * (1 - 1e-5), THR32 * (1 + 1e-5),
]  # fmt: skip
F32_ROUNDTRIP_ANGLES = [
    0.0, 1e-7, 1e-4, LOG_SWITCH64 * 0.99, LOG_SWITCH64 * 1.01, OLD_LOG_SWITCH64, THR32 * (1 - 1e-5),
    THR32 * (1 + 1e-5), 1.0, 3.0, 3.14159,
]  # fmt: skip
BATCH_SHAPES = [(), (1,), (3, 1, 2)]


# ----------------------------------------------------------------------------------------------
# helpers


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def unit_vectors(n: int, seed: int = 0, dtype=F64) -> torch.Tensor:
    d = torch.randn(n, 3, generator=gen(seed), dtype=F64)
    return (d / d.norm(dim=-1, keepdim=True)).to(dtype)


def random_phi(n: int, seed: int = 0, max_angle: float = 3.0) -> torch.Tensor:
    angles = torch.rand(n, 1, generator=gen(seed + 1000), dtype=F64) * max_angle
    return unit_vectors(n, seed) * angles


def skew_np(a: np.ndarray) -> np.ndarray:
    x, y, z = a
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rodrigues_np(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = skew_np(a)
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def half_turn_np(axis: np.ndarray) -> np.ndarray:
    """Rotation by exactly π about axis: 2 a aᵀ - I (Rodrigues with sin π = 0, 1 - cos π = 2)."""
    a = axis / np.linalg.norm(axis)
    return 2.0 * np.outer(a, a) - np.eye(3)


def half_turns() -> torch.Tensor:
    """Exact half-turns: the three diagonal ones, a few special axes and random axes."""
    mats = [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    axes = [np.array(a, dtype=float) for a in ([1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1], [1, -2, 3])]
    rng = np.random.default_rng(1)
    axes += list(rng.normal(size=(16, 3)))
    mats += [half_turn_np(a) for a in axes]
    mats += [rodrigues_np(a, PI) for a in axes]  # sin(π) = 1.2e-16: "π up to rounding"
    return torch.tensor(np.stack(mats), dtype=F64)


def near_half_turns() -> torch.Tensor:
    rng = np.random.default_rng(2)
    mats = []
    for a in rng.normal(size=(8, 3)):
        for gap in (1e-3, 1e-6, 1e-9, 1e-12):
            mats.append(rodrigues_np(a, PI - gap))
    return torch.tensor(np.stack(mats), dtype=F64)


def random_rotations(n: int = 64, seed: int = 3) -> torch.Tensor:
    return torch.tensor(Rotation.random(n, random_state=seed).as_matrix(), dtype=F64)


SMALL_ROTATION_ANGLES = [
    0.0, 1e-12, 1e-7, 1e-4, LOG_SWITCH64 * (1 - 1e-6), LOG_SWITCH64 * (1 + 1e-6), 0.05,
    OLD_LOG_SWITCH64, THR64 * (1 - 1e-6), THR64 * (1 + 1e-6), THR32, 1.0,
]  # fmt: skip


def all_rotations() -> torch.Tensor:
    angles = torch.tensor(SMALL_ROTATION_ANGLES, dtype=F64)[:, None]
    small = so3.exp(unit_vectors(len(SMALL_ROTATION_ANGLES), 5) * angles)
    return torch.cat((half_turns(), near_half_turns(), random_rotations(), small))


def assert_log_branch_side(R: torch.Tensor, angle: float) -> None:
    """Near the quaternion-log switch, check that every R took the side that angle is on."""
    if abs(angle / LOG_SWITCH64 - 1) < 0.05:
        q = so3.to_quaternion(R)
        series = (q[..., 1:] * q[..., 1:]).sum(-1) < LOG_SWITCH_V**2  # the test in log_from_quaternion
        assert (series == (angle < LOG_SWITCH64)).all(), angle


def angle_batch(angles, n_dirs: int = 16, seed: int = 0) -> torch.Tensor:
    """(len(angles) * n_dirs, 3): each angle along n_dirs random directions."""
    d = unit_vectors(n_dirs, seed)
    a = torch.tensor(angles, dtype=F64)
    return (a[:, None, None] * d[None]).reshape(-1, 3)


def assert_close(a, b, atol, rtol=0.0):
    torch.testing.assert_close(a, b, atol=atol, rtol=rtol)


# ----------------------------------------------------------------------------------------------
# hat / vee


def test_hat_vee_round_trip_and_cross_product():
    a = torch.randn(50, 3, generator=gen(1), dtype=F64)
    b = torch.randn(50, 3, generator=gen(2), dtype=F64)
    A = so3.hat(a)
    assert A.shape == (50, 3, 3)
    assert_close(A, -A.transpose(-1, -2), atol=0)
    assert_close(so3.vee(A), a, atol=0)
    assert_close((A @ b[..., None])[..., 0], torch.linalg.cross(a, b), atol=1e-15)
    # Against an explicit numpy skew matrix.
    assert_close(A[7], torch.tensor(skew_np(a[7].numpy())), atol=0)
    # vee reads the lower off-diagonal entries of a skew matrix: hat(vee(W)) = W for skew W.
    W = torch.randn(50, 3, 3, generator=gen(3), dtype=F64)
    W = W - W.transpose(-1, -2)
    assert_close(so3.hat(so3.vee(W)), W, atol=0)


# ----------------------------------------------------------------------------------------------
# exp / log


@pytest.mark.parametrize("angle", ROUNDTRIP_ANGLES + [PI, 4.0, 6.0])
def test_exp_vs_scipy_and_matrix_exp(angle):
    phi = angle_batch([angle], n_dirs=32, seed=11)
    R = so3.exp(phi)
    ref = torch.tensor(Rotation.from_rotvec(phi.numpy()).as_matrix())
    assert_close(R, ref, atol=2e-15)
    assert_close(R, torch.linalg.matrix_exp(so3.hat(phi)), atol=8e-15)  # 3.2e-15 at θ = 6
    # Proper rotation.
    assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=F64).expand_as(R), atol=2e-15)
    assert_close(torch.linalg.det(R), torch.ones(R.shape[0], dtype=F64), atol=2e-15)


def test_exp_random_vs_scipy():
    phi = random_phi(256, seed=4, max_angle=2 * PI)
    ref = torch.tensor(Rotation.from_rotvec(phi.numpy()).as_matrix())
    assert_close(so3.exp(phi), ref, atol=2e-15)


@pytest.mark.parametrize("angle", [a for a in ROUNDTRIP_ANGLES if a <= PI - 1e-6])
def test_log_vs_scipy(angle):
    phi = angle_batch([angle], n_dirs=32, seed=12)
    R = torch.tensor(Rotation.from_rotvec(phi.numpy()).as_matrix())
    ref = torch.tensor(Rotation.from_matrix(R.numpy()).as_rotvec())
    assert_close(so3.log(R), ref, atol=4e-15)


def test_log_random_rotations_vs_scipy():
    R = random_rotations(256, seed=8)
    ref = torch.tensor(Rotation.from_matrix(R.numpy()).as_rotvec())
    keep = ref.norm(dim=-1) < PI - 1e-6
    assert_close(so3.log(R)[keep], ref[keep], atol=4e-15)


@pytest.mark.parametrize("angle", ROUNDTRIP_ANGLES)
def test_log_exp_round_trip_f64(angle):
    phi = angle_batch([angle], n_dirs=64, seed=13)
    assert_log_branch_side(so3.exp(phi), angle)
    out = so3.log(so3.exp(phi))
    assert_close(out, phi, atol=3e-15)  # measured ≤ 8.9e-16 (at π - 1e-9)
    # Relative accuracy too, so that tiny angles are not trivially within the absolute bound:
    # measured ≤ 4.4e-16 on both sides of every switch (it was 9.3e-15 just below the old
    # quaternion-log switch at |v| = 0.05, θ ≈ 0.1000417, before the atan series was restricted).
    if angle > 0:
        rel = ((out - phi).norm(dim=-1) / angle).max().item()
        assert rel <= 1.5e-15


@pytest.mark.parametrize("angle", [4.0, 5.0, 2 * PI - 1e-3])
def test_log_wraps_angles_above_pi(angle):
    """For π < θ < 2π, Log(Exp(φ)) = φ (1 - 2π/θ): same rotation, angle 2π - θ ∈ [0, π]."""
    phi = angle_batch([angle], n_dirs=16, seed=14)
    assert_close(so3.log(so3.exp(phi)), phi * (1 - 2 * PI / angle), atol=1e-12)


def test_exp_log_round_trip_all_rotations_and_angle_range():
    R = all_rotations()
    phi = so3.log(R)
    assert_close(so3.exp(phi), R, atol=2.5e-15)  # measured ≤ 7.8e-16
    theta = phi.norm(dim=-1)
    assert (theta >= 0).all()
    assert (theta <= PI * (1 + 4 * torch.finfo(F64).eps)).all(), theta.max().item() - PI


def test_exp_log_round_trip_half_turns_tight():
    R = half_turns()
    phi = so3.log(R)
    # Measured ≤ 5.6e-16 for exact half-turns; the angle is π to 4.4e-16, Rφ - φ ≤ 2.2e-15.
    assert_close(so3.exp(phi), R, atol=2e-15)
    assert_close(phi.norm(dim=-1), torch.full((R.shape[0],), PI, dtype=F64), atol=1e-15)
    # Log(R) is ±π·axis: it must be parallel to the rotation axis (the +1 eigenvector).
    Rphi = (R @ phi[..., None])[..., 0]
    assert_close(Rphi, phi, atol=4e-15)


def test_log_angle_matches_trace_formula():
    """θ = |Log R| agrees with acos((tr R - 1)/2) where that formula is well conditioned."""
    R = random_rotations(256, seed=21)
    theta = so3.log(R).norm(dim=-1)
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    ok = cos.abs() < 0.99
    assert_close(theta[ok], torch.acos(cos[ok]), atol=1e-14)


def _log_from_quaternion_rel_error(q: torch.Tensor) -> float:
    """Max relative error of so3.log_from_quaternion(q) per component vs mpmath at 50 digits."""
    mpmath.mp.dps = 50
    phi = so3.log_from_quaternion(q)
    w = mpmath.mpf(q[0].item())
    vn = mpmath.sqrt(sum(mpmath.mpf(x) ** 2 for x in q[1:].tolist()))
    ref_factor = 2 * mpmath.atan2(vn, w) / vn
    worst = 0.0
    for k in range(3):
        ref = ref_factor * mpmath.mpf(q[1 + k].item())
        worst = max(worst, abs(float((mpmath.mpf(phi[k].item()) - ref) / ref)))
    return worst


# |v| of the test quaternions: both sides of the series/closed-form switch at |v| = 1e-3 (new) and
# of the old one at 0.05, tiny |v|, generic |v| and the half-turn |v| = 1 (w = 0).
QUAT_LOG_NORMS = [
    1e-8,
    1e-4,
    LOG_SWITCH_V * (1 - 1e-6),
    LOG_SWITCH_V * (1 - 1e-9),
    LOG_SWITCH_V * (1 + 1e-9),
    LOG_SWITCH_V * (1 + 1e-6),
    0.01,
    0.045,
    OLD_LOG_SWITCH_V * (1 - 1e-7),
    OLD_LOG_SWITCH_V * (1 - 1e-9),
    OLD_LOG_SWITCH_V * (1 + 1e-9),
    0.1,
    0.5,
    0.9,
    1.0,
]


@pytest.mark.parametrize("n", QUAT_LOG_NORMS)
def test_log_from_quaternion_vs_mpmath(n):
    """Log of a unit quaternion, 2·atan2(|v|, w)·v/|v|, vs mpmath: relative ≤ 1e-15 (measured ≤ 2.5e-16).

    Both sides of the switch at |v| = 1e-3 are taken (checked on the |v|² the function computes),
    and the old switch at |v| = 0.05, where the series used to be 9.1e-15 off, is now exact too.
    """
    for seed in (31, 32, 33, 34):
        axis = unit_vectors(1, seed=seed)[0]
        q = torch.cat((torch.tensor([math.sqrt(max(0.0, 1 - n * n))], dtype=F64), n * axis))
        n2 = (q[1:] * q[1:]).sum().item()
        assert (n2 < LOG_SWITCH_V**2) == (n < LOG_SWITCH_V)  # the intended branch
        assert _log_from_quaternion_rel_error(q) <= 1e-15, seed


def test_log_from_quaternion_negative_w():
    """q and -q give the same Log."""
    q = torch.tensor(Rotation.random(64, random_state=9).as_quat(), dtype=F64)[:, [3, 0, 1, 2]]
    assert_close(so3.log_from_quaternion(q), so3.log_from_quaternion(-q), atol=1e-15)


# ----------------------------------------------------------------------------------------------
# Jacobians


def fd_jacobian(phi: torch.Tensor, side: str, eps: float = 1e-6) -> torch.Tensor:
    """Central differences via scipy: right, columns of Log(Exp(φ)⁻¹ Exp(φ ± ε e_k))/2ε (eq. 8);
    left, columns of Log(Exp(φ ± ε e_k) Exp(φ)⁻¹)/2ε."""
    p = phi.numpy()
    base_inv = Rotation.from_rotvec(p).inv()
    cols = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        moved = [Rotation.from_rotvec(p + s * e) for s in (1.0, -1.0)]
        plus, minus = ((base_inv * m if side == "right" else m * base_inv).as_rotvec() for m in moved)
        cols.append((plus - minus) / (2 * eps))
    return torch.tensor(np.stack(cols, axis=-1))


def fd_right_jacobian_inv(phi: torch.Tensor, eps: float) -> torch.Tensor:
    """Columns of (Log(Exp(φ) Exp(ε e_k)) - Log(Exp(φ) Exp(-ε e_k)))/2ε (eq. 9), via scipy."""
    p = phi.numpy()
    base = Rotation.from_rotvec(p)
    cols = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        plus = (base * Rotation.from_rotvec(e)).as_rotvec()
        minus = (base * Rotation.from_rotvec(-e)).as_rotvec()
        cols.append((plus - minus) / (2 * eps))
    return torch.tensor(np.stack(cols, axis=-1))


@pytest.mark.parametrize("angle", JAC_ANGLES)
def test_jacobians_vs_finite_differences(angle):
    phi = angle_batch([angle], n_dirs=8, seed=41)
    for i in range(phi.shape[0]):
        # Measured ≤ 3.1e-10 (rounding eps/ε plus ε² truncation), J_r⁻¹ ≤ 4.2e-10.
        assert_close(so3.right_jacobian(phi[i]), fd_jacobian(phi[i], "right"), atol=1e-9)
        assert_close(so3.left_jacobian(phi[i]), fd_jacobian(phi[i], "left"), atol=1e-9)
        if angle < PI - 1e-7 or angle == PI - 1e-6:
            # Keep Exp(φ) Exp(±ε e_k) below the cut of Log at π.
            eps = min(1e-6, (PI - angle) / 20)
            tol = 1e-9 if eps == 1e-6 else 3e-8  # shrunk ε (θ = π - 1e-6): measured 8.7e-9
            assert_close(so3.right_jacobian_inv(phi[i]), fd_right_jacobian_inv(phi[i], eps), atol=tol)


@pytest.mark.parametrize("angle", JAC_ANGLES + [4.0])
def test_left_jacobian_vs_series(angle):
    """J_l(φ) = Σ (φ^)ⁿ/(n+1)!, J_r(φ) = Σ (-φ^)ⁿ/(n+1)!."""
    phi = angle_batch([angle], n_dirs=8, seed=42)
    A = so3.hat(phi)
    assert_close(so3.left_jacobian(phi), block_series(A), atol=2e-15)
    assert_close(so3.right_jacobian(phi), block_series(-A), atol=2e-15)


@pytest.mark.parametrize("angle", JAC_ANGLES)
def test_jacobian_identities(angle):
    phi = angle_batch([angle], n_dirs=16, seed=43)
    eye = torch.eye(3, dtype=F64).expand(phi.shape[0], 3, 3)
    Jr, Jl = so3.right_jacobian(phi), so3.left_jacobian(phi)
    Jr_inv, Jl_inv = so3.right_jacobian_inv(phi), so3.left_jacobian_inv(phi)
    # Measured: J J⁻¹ = I ≤ 4.4e-16, J⁻¹ = inv(J) ≤ 6.7e-16, the others ≤ 4.4e-16.
    assert_close(Jr @ Jr_inv, eye, atol=2e-15)
    assert_close(Jr_inv @ Jr, eye, atol=2e-15)
    assert_close(Jl @ Jl_inv, eye, atol=2e-15)
    assert_close(Jl_inv @ Jl, eye, atol=2e-15)
    assert_close(Jr, so3.left_jacobian(-phi), atol=0)
    assert_close(Jr_inv, so3.left_jacobian_inv(-phi), atol=0)
    assert_close(Jl, so3.exp(phi) @ Jr, atol=2e-15)
    assert_close(Jr, Jl.transpose(-1, -2), atol=2e-15)
    # Inverses finite and equal to the matrix inverse (including θ = π).
    assert torch.isfinite(Jr_inv).all() and torch.isfinite(Jl_inv).all()
    assert_close(Jr_inv, torch.linalg.inv(Jr), atol=2e-15)
    assert_close(Jl_inv, torch.linalg.inv(Jl), atol=2e-15)
    # J_r(φ) φ = φ (the rotation axis is fixed).
    assert_close((Jr @ phi[..., None])[..., 0], phi, atol=2e-15)


def test_right_jacobian_inv_at_pi_closed_form():
    """At θ = π: J_r⁻¹(φ) = I + ½ φ^ + (1/π²) φ^² exactly (cot(π/2) = 0)."""
    phi = unit_vectors(16, seed=44) * PI
    A = so3.hat(phi)
    expected = torch.eye(3, dtype=F64) + 0.5 * A + (A @ A) / PI**2
    assert_close(so3.right_jacobian_inv(phi), expected, atol=1e-15)


def test_log_derivative_is_left_jacobian_inverse():
    """d Log(Exp(δ) R̄)/dδ at δ = 0 equals J_l⁻¹(Log R̄) (autograd through the quaternion log)."""
    angles = [
        0.0, 1e-7, 1e-4, LOG_SWITCH64 * (1 - 1e-6), LOG_SWITCH64 * (1 + 1e-6), 0.05,
        OLD_LOG_SWITCH64 * (1 - 1e-6), OLD_LOG_SWITCH64 * (1 + 1e-6), THR64 * (1 - 1e-6),
        THR64 * (1 + 1e-6), 1.0, 3.0, PI - 1e-6,
    ]  # fmt: skip
    for phi_bar in angle_batch(angles, n_dirs=4, seed=45):
        R_bar = so3.exp(phi_bar)
        J = torch.autograd.functional.jacobian(lambda d: so3.log(so3.exp(d) @ R_bar), torch.zeros(3, dtype=F64))
        assert_close(J, so3.left_jacobian_inv(so3.log(R_bar)), atol=2e-15)  # measured ≤ 5.6e-16


def test_exp_derivative_at_identity_is_hat():
    """d Exp(φ)/dφ_k at φ = 0 is e_k^ exactly (no NaN from the unused closed form)."""
    J = torch.autograd.functional.jacobian(so3.exp, torch.zeros(3, dtype=F64))  # (3, 3, 3)
    for k in range(3):
        e = torch.zeros(3, dtype=F64)
        e[k] = 1.0
        assert_close(J[..., k], so3.hat(e), atol=0)


# ----------------------------------------------------------------------------------------------
# adjoint, bracket


def test_adjoint_identity():
    """R Exp(v) = Exp(Adj_R v) R (paper eq. 4), with Adj_R = R."""
    R = torch.cat((random_rotations(32, seed=51), half_turns()[:4]))
    v = random_phi(R.shape[0], seed=52, max_angle=3.0)
    Adj = so3.adjoint(R)
    lhs = R @ so3.exp(v)
    rhs = so3.exp((Adj @ v[..., None])[..., 0]) @ R
    assert_close(lhs, rhs, atol=2e-15)
    assert_close(Adj, R, atol=0)
    # adjoint returns a copy, not a view of the input.
    Adj[0, 0, 0] = 123.0
    assert R[0, 0, 0] != 123.0


def test_inverse_and_inverse_adjoint_apply():
    R = random_rotations(32, seed=53)
    v = torch.randn(32, 3, generator=gen(54), dtype=F64)
    assert_close(so3.inverse(R), torch.linalg.inv(R), atol=1e-15)
    assert_close(so3.inverse_adjoint_apply(R, v), (R.transpose(-1, -2) @ v[..., None])[..., 0], atol=0)
    assert_close(so3.inverse_adjoint_apply(R, v), (so3.adjoint(so3.inverse(R)) @ v[..., None])[..., 0], atol=1e-15)
    # Exp(Adj_{R⁻¹} v) = R⁻¹ Exp(v) R.
    lhs = so3.exp(so3.inverse_adjoint_apply(R, v))
    assert_close(lhs, R.transpose(-1, -2) @ so3.exp(v) @ R, atol=2e-15)


def test_bracket():
    a = torch.randn(32, 3, generator=gen(55), dtype=F64)
    b = torch.randn(32, 3, generator=gen(56), dtype=F64)
    A, B = so3.hat(a), so3.hat(b)
    assert_close(so3.bracket(a, b), so3.vee(A @ B - B @ A), atol=1e-14)
    assert_close(so3.bracket(a, b), -so3.bracket(b, a), atol=1e-15)


# ----------------------------------------------------------------------------------------------
# quaternions (w, x, y, z)


def random_quaternions(n: int = 128, seed: int = 61) -> torch.Tensor:
    return torch.tensor(Rotation.random(n, random_state=seed).as_quat(), dtype=F64)[:, [3, 0, 1, 2]]


def test_from_quaternion_vs_scipy_and_pytorch_kinematics():
    q = random_quaternions()
    R = so3.from_quaternion(q)
    ref = torch.tensor(Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix())  # scalar-last
    assert_close(R, ref, atol=2e-15)
    assert_close(R, pk.quaternion_to_matrix(q), atol=2e-15)
    # Non-unit quaternions are normalized first.
    scale = torch.rand(q.shape[0], 1, generator=gen(62), dtype=F64) * 5 + 0.1
    assert_close(so3.from_quaternion(q * scale), R, atol=4e-15)
    # Specific: (cos θ/2, sin θ/2 · z) is a rotation about z by θ.
    t = 0.7
    qz = torch.tensor([math.cos(t / 2), 0, 0, math.sin(t / 2)], dtype=F64)
    Rz = torch.tensor([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]], dtype=F64)
    assert_close(so3.from_quaternion(qz), Rz, atol=1e-15)


def test_q_and_minus_q_same_matrix():
    q = random_quaternions(seed=63)
    assert_close(so3.from_quaternion(q), so3.from_quaternion(-q), atol=0)


def test_to_quaternion_round_trip_and_canonical():
    R = all_rotations()
    q = so3.to_quaternion(R)
    assert q.shape == (R.shape[0], 4)
    assert (q[:, 0] >= 0).all()
    assert_close(q.norm(dim=-1), torch.ones(R.shape[0], dtype=F64), atol=2e-16)
    assert_close(so3.from_quaternion(q), R, atol=2e-15)


def test_to_quaternion_vs_scipy_and_pytorch_kinematics_up_to_sign():
    R = all_rotations()
    q = so3.to_quaternion(R)
    q_sp = torch.tensor(Rotation.from_matrix(R.numpy()).as_quat(), dtype=F64)[:, [3, 0, 1, 2]]
    q_pk = pk.matrix_to_quaternion(R)
    for ref in (q_sp, q_pk):
        err = torch.minimum((q - ref).abs().amax(-1), (q + ref).abs().amax(-1))
        assert err.max() <= 2e-15, err.max()


def test_to_quaternion_from_quaternion_round_trip():
    q = random_quaternions(seed=64)
    q = torch.where(q[:, :1] < 0, -q, q)
    assert_close(so3.to_quaternion(so3.from_quaternion(q)), q, atol=2e-15)
    # Half-turn quaternions (w = 0): recovered up to sign.
    v = unit_vectors(16, seed=65)
    qh = torch.cat((torch.zeros(16, 1, dtype=F64), v), dim=-1)
    out = so3.to_quaternion(so3.from_quaternion(qh))
    err = torch.minimum((out - qh).abs().amax(-1), (out + qh).abs().amax(-1))
    assert err.max() <= 2e-15


# ----------------------------------------------------------------------------------------------
# gradients


def _edge_phi(angle: float) -> torch.Tensor:
    return angle_batch([angle], n_dirs=4, seed=71)


def _edge_R_bar(angle: float) -> torch.Tensor:
    if angle == PI:  # exact half-turns, not exp(π·a) (which is π up to rounding)
        return half_turns()[:8]
    return so3.exp(_edge_phi(angle))


@pytest.mark.parametrize("angle", EDGE_ANGLES)
def test_gradients_finite_at_edges(angle):
    phi = _edge_phi(angle).requires_grad_(True)
    for f in (so3.exp, so3.right_jacobian, so3.left_jacobian, so3.right_jacobian_inv, so3.left_jacobian_inv):
        (g,) = torch.autograd.grad(f(phi).sum(), phi)
        assert torch.isfinite(g).all(), f.__name__
    R_bar = _edge_R_bar(angle)
    delta = torch.zeros(R_bar.shape[0], 3, dtype=F64, requires_grad=True)
    R = so3.exp(delta) @ R_bar
    (g,) = torch.autograd.grad(so3.log(R).sum(), delta)
    assert torch.isfinite(g).all()
    (g,) = torch.autograd.grad(so3.to_quaternion(so3.exp(delta) @ R_bar).sum(), delta)
    assert torch.isfinite(g).all()
    # Direct gradient w.r.t. the matrix entries too.
    Rm = R_bar.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(so3.log(Rm).sum(), Rm)
    assert torch.isfinite(g).all()


@pytest.mark.parametrize("angle", EDGE_ANGLES)
def test_gradients_finite_at_edges_float32(angle):
    phi = _edge_phi(angle).float().requires_grad_(True)
    for f in (so3.exp, so3.right_jacobian, so3.right_jacobian_inv):
        (g,) = torch.autograd.grad(f(phi).sum(), phi)
        assert torch.isfinite(g).all(), f.__name__
    R_bar = _edge_R_bar(angle).float()
    delta = torch.zeros(R_bar.shape[0], 3, requires_grad=True)
    (g,) = torch.autograd.grad(so3.log(so3.exp(delta) @ R_bar).sum(), delta)
    assert torch.isfinite(g).all()


@pytest.mark.parametrize("angle", [0.0, 1e-7, LOG_SWITCH64 * (1 + 1e-6), THR64 * (1 + 1e-9), 1.0, PI - 1e-6])
def test_second_derivatives_finite(angle):
    """Double backward of exp and the Jacobians, and of log / to_quaternion through Exp(δ) R̄.

    θ = 0 is included: there R̄ = Exp(0) = I exactly, where three Shepperd candidates are 0.
    """
    phi = _edge_phi(angle).requires_grad_(True)
    for f in (so3.exp, so3.right_jacobian, so3.right_jacobian_inv):
        (g,) = torch.autograd.grad(f(phi).square().sum(), phi, create_graph=True)
        (h,) = torch.autograd.grad(g.sum(), phi)
        assert torch.isfinite(h).all(), f.__name__
    R_bar = _edge_R_bar(angle)
    if angle == 0.0:
        assert torch.equal(R_bar, torch.eye(3, dtype=F64).expand_as(R_bar))
    for f in (so3.log, so3.to_quaternion):
        delta = torch.zeros(R_bar.shape[0], 3, dtype=F64, requires_grad=True)
        out = f(so3.exp(delta) @ R_bar).square().sum()
        (g,) = torch.autograd.grad(out, delta, create_graph=True)
        (h,) = torch.autograd.grad(g.sum(), delta)
        assert torch.isfinite(h).all(), f.__name__


# R̄ where some of the four Shepperd arguments are exactly 0: the identity, rotations about a
# coordinate axis (two zero candidates), and exact half-turns (three zero candidates besides one).
AXIS_ALIGNED = {
    "identity": torch.eye(3, dtype=F64),
    "z-axis-1rad": so3.exp(torch.tensor([0.0, 0.0, 1.0], dtype=F64)),
    "y-axis-3rad": so3.exp(torch.tensor([0.0, 3.0, 0.0], dtype=F64)),
    "x-half-turn": torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64)),
    "z-half-turn": torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=F64)),
}
_C3 = torch.tensor([0.3, -0.7, 1.1], dtype=F64)
_C4 = torch.tensor([0.9, 0.3, -0.7, 1.1], dtype=F64)


def _hessian_fd(f, h: float = 1e-5) -> torch.Tensor:
    """Central differences of the autograd gradient of f: R³ -> R at 0."""

    def grad(d):
        d = d.clone().requires_grad_(True)
        return torch.autograd.grad(f(d), d)[0]

    cols = []
    for k in range(3):
        e = torch.zeros(3, dtype=F64)
        e[k] = h
        cols.append((grad(e) - grad(-e)) / (2 * h))
    return torch.stack(cols, dim=-1)


@pytest.mark.parametrize("name", list(AXIS_ALIGNED))
def test_second_derivatives_log_axis_aligned(name):
    """Hessians w.r.t. δ in Exp(δ) R̄ of log and to_quaternion are finite and correct.

    (Regression: the unused Shepperd candidates used to be clamped to `tiny`, and the second
    derivative of 0.25/root overflowed, giving NaN Hessians at exactly these R̄.)
    At R̄ = I the Hessians are known exactly: Log(Exp(δ)) = δ, so Hess(c·Log) = 0 and
    Hess(|Log|²) = 2I; q(Exp(δ)) = (cos(|δ|/2), sin(|δ|/2) δ/|δ|), so Hess(c·q) = -c_w/4 I.
    Elsewhere (not at half-turns, where Log and q are discontinuous) they match central
    differences of the autograd gradient (step 1e-5): measured ≤ 1.5e-10, symmetric to 2.3e-16.
    """
    R_bar = AXIS_ALIGNED[name]
    funcs = {
        "c·log": lambda d: (_C3 * so3.log(so3.exp(d) @ R_bar)).sum(),
        "|log|²": lambda d: so3.log(so3.exp(d) @ R_bar).square().sum(),
        "c·q": lambda d: (_C4 * so3.to_quaternion(so3.exp(d) @ R_bar)).sum(),
        "|q|²": lambda d: so3.to_quaternion(so3.exp(d) @ R_bar).square().sum(),
    }
    eye = torch.eye(3, dtype=F64)
    exact = {"c·log": 0 * eye, "|log|²": 2 * eye, "c·q": -_C4[0] / 4 * eye, "|q|²": 0 * eye}
    for key, f in funcs.items():
        H = torch.autograd.functional.hessian(f, torch.zeros(3, dtype=F64))
        assert torch.isfinite(H).all(), key
        if name == "identity":
            assert_close(H, exact[key], atol=1e-15)  # measured: exact (0)
        elif "half-turn" not in name:
            assert_close(H, _hessian_fd(f), atol=5e-10)
            assert_close(H, H.T, atol=1e-15)


@pytest.mark.parametrize("angle", [0.0, 0.2, 1.5, PI - 1e-3])
def test_gradgradcheck_exp_and_jacobians(angle):
    phi = angle_batch([angle], n_dirs=1, seed=86).requires_grad_(True)
    for f in (so3.exp, so3.right_jacobian, so3.right_jacobian_inv):
        assert torch.autograd.gradgradcheck(f, (phi,)), f.__name__


@pytest.mark.parametrize("angle", [1e-3, 0.2, 1.5])
def test_gradgradcheck_log_generic_axis(angle):
    R_bar = so3.exp(angle_batch([angle], n_dirs=1, seed=87))
    delta = (1e-3 * torch.randn(1, 3, generator=gen(88), dtype=F64)).requires_grad_(True)
    assert torch.autograd.gradgradcheck(lambda d: so3.log(so3.exp(d) @ R_bar), (delta,))


@pytest.mark.parametrize("name", ["identity", "z-axis-1rad", "y-axis-3rad"])
def test_gradcheck_log_axis_aligned(name):
    """First and second derivatives are fine where some Shepperd candidates are exactly zero."""
    R_bar = AXIS_ALIGNED[name]
    delta = torch.zeros(1, 3, dtype=F64, requires_grad=True)
    for f in (so3.log, so3.to_quaternion):
        assert torch.autograd.gradcheck(lambda d: f(so3.exp(d) @ R_bar), (delta,)), f.__name__
        assert torch.autograd.gradgradcheck(lambda d: f(so3.exp(d) @ R_bar), (delta,)), f.__name__
    J = torch.autograd.functional.jacobian(lambda d: so3.log(so3.exp(d) @ R_bar), torch.zeros(3, dtype=F64))
    assert_close(J, so3.left_jacobian_inv(so3.log(R_bar)), atol=2e-15)  # measured ≤ 4.4e-16


GRADCHECK_ANGLES = [1e-3, 0.2, 1.5, PI - 1e-3]


@pytest.mark.parametrize("angle", GRADCHECK_ANGLES + [0.0, PI - 1e-6])
@pytest.mark.parametrize(
    "f",
    [so3.exp, so3.right_jacobian, so3.right_jacobian_inv, so3.left_jacobian, so3.left_jacobian_inv],
    ids=lambda f: f.__name__,
)
def test_gradcheck_exp_and_jacobians(f, angle):
    phi = angle_batch([angle], n_dirs=2, seed=81).requires_grad_(True)
    assert torch.autograd.gradcheck(f, (phi,))


@pytest.mark.parametrize("angle", [0.0] + GRADCHECK_ANGLES)
def test_gradcheck_log_through_left_perturbation(angle):
    R_bar = so3.exp(angle_batch([angle], n_dirs=2, seed=82))
    delta = torch.zeros(2, 3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d: so3.log(so3.exp(d) @ R_bar), (delta,))
    # Also away from δ = 0 (a generic point of the chart).
    delta2 = (1e-2 * torch.randn(2, 3, generator=gen(83), dtype=F64)).requires_grad_(True)
    if angle < PI - 0.1:
        assert torch.autograd.gradcheck(lambda d: so3.log(so3.exp(d) @ R_bar), (delta2,))


@pytest.mark.parametrize("angle", [0.0] + GRADCHECK_ANGLES)
def test_gradcheck_quaternions(angle):
    R_bar = so3.exp(angle_batch([angle], n_dirs=2, seed=84))
    delta = torch.zeros(2, 3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d: so3.to_quaternion(so3.exp(d) @ R_bar), (delta,))
    q = (random_quaternions(2, seed=85) * 1.3).requires_grad_(True)
    assert torch.autograd.gradcheck(so3.from_quaternion, (q,))


# ----------------------------------------------------------------------------------------------
# shapes and dtypes


def _vec(shape, seed=91, dtype=F64):
    return (torch.randn(*shape, 3, generator=gen(seed), dtype=F64)).to(dtype)


@pytest.mark.parametrize("shape", BATCH_SHAPES, ids=str)
def test_batch_shapes(shape):
    phi = _vec(shape)
    b = _vec(shape, seed=92)
    R = so3.exp(phi)
    q = so3.to_quaternion(R)
    assert so3.hat(phi).shape == (*shape, 3, 3)
    assert so3.vee(so3.hat(phi)).shape == (*shape, 3)
    assert R.shape == (*shape, 3, 3)
    assert so3.log(R).shape == (*shape, 3)
    for f in (so3.right_jacobian, so3.right_jacobian_inv, so3.left_jacobian, so3.left_jacobian_inv):
        assert f(phi).shape == (*shape, 3, 3), f.__name__
    assert q.shape == (*shape, 4)
    assert so3.from_quaternion(q).shape == (*shape, 3, 3)
    assert so3.log_from_quaternion(q).shape == (*shape, 3)
    assert so3.inverse(R).shape == (*shape, 3, 3)
    assert so3.adjoint(R).shape == (*shape, 3, 3)
    assert so3.inverse_adjoint_apply(R, b).shape == (*shape, 3)
    assert so3.bracket(phi, b).shape == (*shape, 3)
    assert so3.project(R).shape == (*shape, 3, 3)
    # Batched results equal element-wise results.
    flat = phi.reshape(-1, 3)
    for i in range(flat.shape[0]):
        assert_close(so3.exp(phi).reshape(-1, 3, 3)[i], so3.exp(flat[i]), atol=1e-15)
        assert_close(so3.log(R).reshape(-1, 3)[i], so3.log(R.reshape(-1, 3, 3)[i]), atol=1e-15)
        assert_close(so3.right_jacobian_inv(phi).reshape(-1, 3, 3)[i], so3.right_jacobian_inv(flat[i]), atol=1e-15)


def test_zero_size_batch():
    phi = torch.zeros(0, 3, dtype=F64)
    assert so3.exp(phi).shape == (0, 3, 3)
    assert so3.log(so3.exp(phi)).shape == (0, 3)
    assert so3.to_quaternion(so3.exp(phi)).shape == (0, 4)


def test_float32_matches_float64():
    """Same inputs in float32 and float64 (|φ| ≤ 3 plus the edge angles)."""
    phi64 = torch.cat((random_phi(512, seed=93, max_angle=3.0), angle_batch(F32_ANGLES, 4)))
    phi32 = phi64.float()
    phi64 = phi32.double()  # identical inputs
    checks = {
        # op: (float32 result, float64 result, tolerance); measured: exp 2.9e-7, log 2.8e-7,
        # Jacobians 1.5e-7, inverses 2.1e-7, to_quaternion 1.2e-7 (float32 eps = 1.2e-7).
        "exp": (so3.exp(phi32), so3.exp(phi64), 6e-7),
        "right_jacobian": (so3.right_jacobian(phi32), so3.right_jacobian(phi64), 5e-7),
        "left_jacobian": (so3.left_jacobian(phi32), so3.left_jacobian(phi64), 5e-7),
        "right_jacobian_inv": (so3.right_jacobian_inv(phi32), so3.right_jacobian_inv(phi64), 6e-7),
        "left_jacobian_inv": (so3.left_jacobian_inv(phi32), so3.left_jacobian_inv(phi64), 6e-7),
    }
    R32 = so3.exp(phi32)
    checks["log"] = (so3.log(R32), so3.log(R32.double()), 1e-6)
    checks["to_quaternion"] = (so3.to_quaternion(R32), so3.to_quaternion(R32.double()), 5e-7)
    for name, (a, b, tol) in checks.items():
        assert a.dtype == torch.float32, name
        err = (a.double() - b).abs().max().item()
        assert err <= tol, (name, err)


@pytest.mark.parametrize("angle", F32_ROUNDTRIP_ANGLES)
def test_log_exp_round_trip_f32(angle):
    """float32 (Taylor switch THR32 = 0.6): Log(Exp(φ)) = φ to 1e-6 absolute (measured ≤ 2.4e-7).

    Exp(Log(R)) = R: measured ≤ 4.3e-7 (asserted 1e-6).
    """
    phi = angle_batch([angle], n_dirs=64, seed=94).float()
    assert_log_branch_side(so3.exp(phi), angle)
    out = so3.log(so3.exp(phi))
    assert out.dtype == torch.float32
    assert (out - phi).abs().max().item() <= 1e-6
    R = so3.exp(phi)
    assert (so3.exp(out) - R).abs().max().item() <= 1e-6
    assert (out.norm(dim=-1) <= PI + 5e-7).all()


def test_float32_half_turns():
    R = half_turns().float()
    phi = so3.log(R)
    assert (so3.exp(phi) - R).abs().max().item() <= 2e-6
    assert (phi.norm(dim=-1) - PI).abs().max().item() <= 1e-6
    q = so3.to_quaternion(R)
    assert (q[:, 0] >= 0).all()
    assert (so3.from_quaternion(q) - R).abs().max().item() <= 2e-6


# ----------------------------------------------------------------------------------------------
# project


def test_project():
    R = random_rotations(16, seed=95)
    assert_close(so3.project(R), R, atol=1e-14)
    noisy = R + 1e-3 * torch.randn(16, 3, 3, generator=gen(96), dtype=F64)
    P = so3.project(noisy)
    assert_close(P @ P.transpose(-1, -2), torch.eye(3, dtype=F64).expand(16, 3, 3), atol=1e-14)
    assert_close(torch.linalg.det(P), torch.ones(16, dtype=F64), atol=1e-14)
    # Against scipy's orthogonal Procrustes solution via SVD with det correction, done in numpy.
    for M, Pm in zip(noisy.numpy(), P.numpy()):
        U, _, Vt = np.linalg.svd(M)
        D = np.diag([1, 1, np.linalg.det(U @ Vt)])
        np.testing.assert_allclose(Pm, U @ D @ Vt, atol=1e-14)
    # A reflection is mapped to a proper rotation.
    assert torch.linalg.det(so3.project(torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64)))) > 0


@pytest.mark.parametrize(
    "call, arg, match",
    [
        (so3.exp, torch.zeros(2, 4), r"so3.exp input must have shape \(..., 3\), got \(2, 4\)"),
        (so3.hat, torch.zeros(4), r"so3.hat input must have shape"),
        (so3.log, torch.eye(4), r"so3.log input must have shape \(..., 3, 3\), got \(4, 4\)"),
        (so3.from_quaternion, torch.zeros(3), r"from_quaternion input must have shape \(..., 4\)"),
        (so3.to_quaternion, torch.zeros(3, 4), r"to_quaternion input must have shape"),
    ],
)
def test_wrong_trailing_shapes_raise(call, arg, match):
    with pytest.raises(ValueError, match=match):
        call(arg)
