"""Group axioms, Exp/Log round trips, the adjoint identity and hat/vee for ts.so3 and ts.se3.

Elements are drawn as Exp(θ · axis) with θ of one of these types (per element, mixed in a batch):
exactly 0; tiny (1e-12 .. 1e-3); around the series switches (2e-3 for Log's |v| < 1e-3, θ_s = 0.3
and 0.6); uniform in (0, π - 1e-6); π - 1e-6; exactly π (the dtype's π, which in float32 is
8.7e-8 *above* π); beyond π (wrapped, θ in (π + 1e-3, 2π - 1e-3)); or Haar-uniform random
rotations. SE(3) translations are Gaussian of std 0, 1e-7, 1 or 10.

Errors are |a - b| / (1 + max|b| + S) per element (strategies.relative_error), where S is the size
of the terms a product sums when that exceeds the result (X X⁻¹ = I from entries of size |p|:
S = max|X|·max|X⁻¹|; likewise for associativity and the adjoint identities). Tolerances and the
worst errors measured over 10x the CI examples (``TORCHSPLINE_HYPOTHESIS_PROFILE=thorough``) are
at TOL below; each test reports its error to ``hypothesis.target``, so
``pytest --hypothesis-show-statistics`` prints the worst case of a run.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import event, given, target
from hypothesis import strategies as st

import torchspline as ts

from .conftest import property_settings
from .strategies import BATCHES, DTYPES, F64, dtype_id, relative_error, uniform_rotations, unit_vectors

GROUPS = ("so3", "se3")
ANGLES = ("zero", "tiny", "switch", "random", "near_pi", "pi", "wrapped", "uniform")
#: Types for which Log(Exp(φ)) = φ must hold exactly (up to rounding): |φ| ≤ π - 1e-6.
STRICT = ("zero", "tiny", "switch", "random", "near_pi")

# Tolerances (relative, see the module docstring), ~5-10x the worst errors measured with the
# thorough profile (2 x 1600 examples per test, batches of up to 6 elements), in brackets:
#   product    X X⁻¹ = I, associativity, closure (RᵀR = I, det 1),  [f64 1.8e-15, f32 1.0e-6]
#              hat(φ) a = φ × a, the bracket
#   roundtrip  Exp(Log(X)) = X                                     [f64 4.6e-16, f32 3.0e-7]
#   log_exp    Log(Exp(φ)) = φ for |φ| ≤ π - 1e-6 (π - 1e-6 itself  [f64 9.9e-16, f32 8.6e-7]
#              holds strictly in both dtypes: no sign flip even in float32)
#   adjoint    Exp(Ad_X ξ) = X Exp(ξ) X⁻¹ and the Ad identities      [f64 9.3e-16, f32 4.6e-7]
TOL = {
    F64: dict(product=2e-14, roundtrip=5e-15, log_exp=1e-14, adjoint=1e-14),
    torch.float32: dict(product=6e-6, roundtrip=3e-6, log_exp=5e-6, adjoint=5e-6),
}


@st.composite
def elements(draw, group, dtype):
    """(X, φ or ξ, angle types): a batch of group elements with their generating tangents.

    For "uniform" elements the tangent is Log(X) computed in float64."""
    batch = draw(st.sampled_from(BATCHES))
    n = int(np.prod(batch, dtype=np.int64))
    types = draw(st.lists(st.sampled_from(ANGLES), min_size=n, max_size=n))
    v_scale = draw(st.sampled_from((1.0, 0.0, 1e-7, 10.0)))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    for name in set(types):
        event(f"angle {name}")
    event(f"batch={batch}")
    return make_elements(group, dtype, batch, types, v_scale, g)


def make_elements(group, dtype, batch, types, v_scale, g):
    n = len(types)
    axis = unit_vectors(g, (n,))
    r = torch.rand(n, generator=g, dtype=F64)
    angle_of = {
        "zero": lambda r: 0.0,
        "tiny": lambda r: 10 ** (-12 + 9 * r),
        "switch": lambda r: [2e-3, 0.3, 0.6][int(3 * r) % 3] * (1 + 1e-4 * (2 * r - 1)),
        "random": lambda r: (math.pi - 1e-6) * r,
        "near_pi": lambda r: math.pi - 1e-6,
        "pi": lambda r: None,  # the dtype's π, set below
        "wrapped": lambda r: math.pi + 1e-3 + (math.pi - 2e-3) * r,
        "uniform": lambda r: 0.0,  # replaced below
    }
    theta = torch.tensor([angle_of[t](float(x)) or 0.0 for t, x in zip(types, r)], dtype=F64)
    phi = (theta[:, None] * axis).to(dtype)
    is_pi = torch.tensor([t == "pi" for t in types])
    # exactly the dtype's π: scale a unit axis in that dtype
    axis_d = torch.nn.functional.normalize(axis.to(dtype), dim=-1)
    phi = torch.where(is_pi[:, None], torch.pi * axis_d, phi)
    uniform = uniform_rotations(g, (n,))
    is_uniform = torch.tensor([t == "uniform" for t in types])
    phi = torch.where(is_uniform[:, None], ts.so3.log(uniform).to(dtype), phi)
    R = ts.so3.exp(phi)
    R = torch.where(is_uniform[:, None, None], uniform.to(dtype), R)
    phi, R = phi.reshape(*batch, 3), R.reshape(*batch, 3, 3)
    if group == "so3":
        return R, phi, types
    v = (v_scale * torch.randn(n, 3, generator=g, dtype=F64)).to(dtype).reshape(*batch, 3)
    xi = torch.cat((v, phi), dim=-1)
    T = ts.se3.exp(xi)
    # uniform rotations keep their exact matrix; their translation is J_l(ω) v as for the others
    T = ts.se3.from_rotation_translation(R, T[..., :3, 3])
    return T, xi, types


def ops(group):
    return ts.so3 if group == "so3" else ts.se3


def identity(group, dtype, batch=()):
    n = 3 if group == "so3" else 4
    return torch.eye(n, dtype=dtype).expand(*batch, n, n)


def size(M):
    """max |entry| per matrix (*batch): the size of the terms a product with M sums."""
    return M.double().abs().flatten(-2).amax(-1)


def log_angle(group, tangent):
    return tangent[..., -3:].norm(dim=-1)


parametrize_group_dtype = pytest.mark.parametrize(
    "group,dtype", [(g, d) for g in GROUPS for d in DTYPES], ids=[f"{g}-{dtype_id(d)}" for g in GROUPS for d in DTYPES]
)


@parametrize_group_dtype
@property_settings(40)
@given(data=st.data())
def test_identity(group, dtype, data):
    """Exp(0) = I and Log(I) = 0 exactly; X·I = I·X = X exactly; I⁻¹ = I."""
    X, _, _ = data.draw(elements(group, dtype))
    G = ops(group)
    size = 3 if group == "so3" else 6
    eye = identity(group, dtype, X.shape[:-2])
    assert torch.equal(G.exp(torch.zeros(*X.shape[:-2], size, dtype=dtype)), eye)
    assert torch.equal(G.log(eye), torch.zeros(*X.shape[:-2], size, dtype=dtype))
    assert torch.equal(X @ eye, X) and torch.equal(eye @ X, X)
    assert torch.equal(G.inverse(eye), eye)


@parametrize_group_dtype
@property_settings(40)
@given(data=st.data())
def test_inverse(group, dtype, data):
    """X X⁻¹ = X⁻¹ X = I, (X⁻¹)⁻¹ = X, Exp(-φ) = Exp(φ)⁻¹."""
    X, tangent, _ = data.draw(elements(group, dtype))
    G = ops(group)
    eye = identity(group, dtype, X.shape[:-2])
    Xi = G.inverse(X)
    terms = size(X) * size(Xi)  # the products' entries sum terms of this size (SE3: |p|, not 1)
    err = max(
        relative_error(X @ Xi, eye, 2, terms),
        relative_error(Xi @ X, eye, 2, terms),
        relative_error(G.inverse(Xi), X, 2),
        relative_error(G.exp(-tangent), G.inverse(G.exp(tangent)), 2),
    )
    target(err, label="inverse error")
    assert err <= TOL[dtype]["product"], err


@parametrize_group_dtype
@property_settings(40)
@given(data=st.data())
def test_associativity_and_closure(group, dtype, data):
    """(XY)Z = X(YZ); XY is on the manifold (orthonormal, det +1, last row [0, 0, 0, 1])."""
    X, _, _ = data.draw(elements(group, dtype))
    Y, _, _ = data.draw(elements(group, dtype))
    Z, _, _ = data.draw(elements(group, dtype))
    XY = X @ Y
    err = relative_error((XY) @ Z, X @ (Y @ Z), 2, size(X) * size(Y) * size(Z))
    R = XY[..., :3, :3]
    ortho = float((R.transpose(-1, -2) @ R - torch.eye(3, dtype=dtype)).abs().max()) if R.numel() else 0.0
    det = float((torch.linalg.det(R.double()) - 1).abs().max()) if R.numel() else 0.0
    target(err, label="associativity error")
    target(ortho, label="orthonormality error")
    assert err <= TOL[dtype]["product"], err
    assert max(ortho, det) <= TOL[dtype]["product"], (ortho, det)
    if group == "se3":
        assert torch.equal(XY[..., 3, :], torch.tensor([0, 0, 0, 1], dtype=dtype).expand_as(XY[..., 3, :]))


@parametrize_group_dtype
@property_settings(40)
@given(data=st.data())
def test_exp_of_log(group, dtype, data):
    """Exp(Log(X)) = X for every element (half-turns included), and Log's angle is in [0, π]."""
    X, _, _ = data.draw(elements(group, dtype))
    G = ops(group)
    L = G.log(X)
    err = relative_error(G.exp(L), X, 2)
    target(err, label="Exp(Log(X)) error")
    assert err <= TOL[dtype]["roundtrip"], err
    angle = log_angle(group, L)
    assert bool((angle <= math.pi * (1 + 4 * torch.finfo(dtype).eps)).all()), float(angle.max())


@pytest.mark.parametrize("dtype", DTYPES, ids=dtype_id)
def test_exp_of_log_of_exact_half_turns(dtype):
    """Half-turns given exactly (diagonal ±1 matrices and 2aaᵀ - I): Log has angle π, Exp(Log) = X."""
    a = torch.nn.functional.normalize(torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]], dtype=F64), dim=-1)
    X = (2 * a[:, :, None] * a[:, None, :] - torch.eye(3, dtype=F64)).to(dtype)
    L = ts.so3.log(X)
    assert torch.allclose(L.norm(dim=-1).double(), torch.full((5,), math.pi, dtype=F64), atol=4 * torch.finfo(dtype).eps)
    assert relative_error(ts.so3.exp(L), X, 2) <= TOL[dtype]["roundtrip"]
    # either sign of the axis: L = ±π a
    assert torch.allclose(L.double().abs(), math.pi * a.abs(), atol=1e-5 if dtype == torch.float32 else 1e-12)


@parametrize_group_dtype
@property_settings(40)
@given(data=st.data())
def test_log_of_exp(group, dtype, data):
    """Log(Exp(φ)) = φ for |φ| ≤ π - 1e-6; at |φ| = π (the dtype's π) the antipode φ - 2π φ/|φ| is
    also correct; beyond π the wrapped tangent φ (1 - 2π/|φ|). SE(3): the rotation part as SO(3),
    and the translation part v = J_l⁻¹(ω) p of whichever ω is returned."""
    X, tangent, types = data.draw(elements(group, dtype))
    G = ops(group)
    L = G.log(G.exp(tangent))
    flat_L, flat_t = L.reshape(-1, L.shape[-1]), tangent.reshape(-1, tangent.shape[-1])
    worst = 0.0
    for name, l, t in zip(types, flat_L, flat_t):
        if name == "uniform":
            continue  # the tangent is Log(X) itself; covered by test_exp_of_log
        w = t[-3:].double()
        theta = float(w.norm())
        candidates = [t]
        if name == "wrapped":
            candidates = [_other_branch(group, t, 1 - 2 * math.pi / theta)]
        elif name == "pi":
            candidates = [t, _other_branch(group, t, 1 - 2 * math.pi / theta)]
        else:
            assert name in STRICT
        err = min(relative_error(l, c, 1) for c in candidates)
        worst = max(worst, err)
        event(f"log_exp {name}")
    target(worst, label="Log(Exp(phi)) error")
    assert worst <= TOL[dtype]["log_exp"], worst


def _other_branch(group, t, factor):
    """The tangent of the same element with ω → factor·ω (the other branch of Log)."""
    t = t.double()
    w = factor * t[-3:]
    if group == "so3":
        return w
    p = ts.se3.exp(t[None])[0, :3, 3]
    v = ts.so3.left_jacobian_inv(w) @ p
    return torch.cat((v, w))


@parametrize_group_dtype
@property_settings(40)
@given(data=st.data())
def test_adjoint(group, dtype, data):
    """Exp(Ad_X ξ) = X Exp(ξ) X⁻¹; Ad_{XY} = Ad_X Ad_Y; Ad_{X⁻¹} = Ad_X⁻¹; inverse_adjoint_apply = Ad_{X⁻¹}·."""
    X, _, _ = data.draw(elements(group, dtype))
    Y, xi, _ = data.draw(elements(group, dtype))
    X = X.expand(torch.broadcast_shapes(X.shape, Y.shape))
    G = ops(group)
    Ad = G.adjoint(X)
    Ad_inv = G.adjoint(G.inverse(X))
    lhs = G.exp((Ad @ xi.unsqueeze(-1)).squeeze(-1))
    rhs = X @ G.exp(xi) @ G.inverse(X)
    err = relative_error(lhs, rhs, 2, size(X) ** 2 * size(G.exp(xi)))
    hom = relative_error(G.adjoint(X @ Y), Ad @ G.adjoint(Y), 2, size(Ad) * size(G.adjoint(Y)))
    inv = relative_error(Ad_inv @ Ad, torch.eye(Ad.shape[-1], dtype=dtype).expand_as(Ad), 2, size(Ad_inv) * size(Ad))
    xi_size = xi.double().abs().amax(-1)
    apply = relative_error(G.inverse_adjoint_apply(X, xi), (Ad_inv @ xi.unsqueeze(-1)).squeeze(-1), 1, size(Ad_inv) * xi_size)
    target(err, label="Exp(Ad xi) error")
    assert err <= TOL[dtype]["adjoint"], err
    assert max(hom, inv, apply) <= TOL[dtype]["adjoint"], (hom, inv, apply)


@parametrize_group_dtype
@property_settings(40)
@given(data=st.data())
def test_hat_vee(group, dtype, data):
    """vee(hat(φ)) = φ and hat(vee(W)) = W exactly; hat(φ) is skew with hat(φ) a = φ × a; the
    bracket is vee(hat(a) hat(b) - hat(b) hat(a))."""
    _, a, _ = data.draw(elements(group, dtype))
    _, b, _ = data.draw(elements(group, dtype))
    a, b = torch.broadcast_tensors(a, b)
    G = ops(group)
    A = G.hat(a)
    assert torch.equal(G.vee(A), a)
    assert torch.equal(G.hat(G.vee(A)), A)
    W = A[..., :3, :3]
    assert torch.equal(W.transpose(-1, -2), -W)
    c = (W @ b[..., -3:].unsqueeze(-1)).squeeze(-1)
    assert relative_error(c, torch.linalg.cross(a[..., -3:], b[..., -3:]), 0) <= TOL[dtype]["product"]
    B = G.hat(b)
    scale = 1 + float(a.abs().amax()) * float(b.abs().amax())
    err = float((G.bracket(a, b) - G.vee(A @ B - B @ A)).abs().max()) / scale
    assert err <= TOL[dtype]["product"], err
