"""The component-major group operations (``torchspline.lie.component_major``) against the
component-last functions and matrix definitions of ``torchspline.so3`` / ``se3`` / ``so2`` / ``se2``.

Layout: vectors (D, *b), SO(3) elements (3, 3, *b), SE(3) elements their top rows (3, 4, *b), SO(2)
elements (2, 2, *b), SE(2) elements their top rows (2, 3, *b). The
references are written in the standard layout (..., D), (..., n, n) from matrix definitions
(X @ Y, Adj_{X⁻¹} v, J_r(φ)ᵀ y, ad_ξᵀ g, torch.linalg.matrix_exp of ξ^) and converted with plain
movedim, so from_matrices / to_matrices are tested separately instead of being trusted. Float32
results are compared with float64 references computed from the same (rounded) inputs.
"""

import math

import pytest
import torch
from torch.autograd import gradcheck, gradgradcheck

import torchspline as ts
from torchspline.lie import component_major as cm
from torchspline.lie import se2, so2

F32, F64 = torch.float32, torch.float64
BATCH = (4, 5)  # *b: two batch dims
REGIMES = ("generic", "small", "zero", "near_pi", "pi", "mixed")
GROUPS = ("so3", "se3", "so2", "se2")
MODULES = {"so3": (cm.so3, ts.so3), "se3": (cm.se3, ts.se3), "so2": (cm.so2, so2), "se2": (cm.se2, se2)}
DIM = {"so3": 3, "se3": 6, "so2": 1, "se2": 3}
ROTATION_DIM = {"so3": 3, "se3": 3, "so2": 1, "se2": 1}  # the rotation part: the last entries of a tangent
MATRIX_SIZE = {"so3": 3, "se3": 4, "so2": 2, "se2": 3}  # n of the standard (..., n, n) elements
ELEMENT = {"so3": (3, 3), "se3": (3, 4), "so2": (2, 2), "se2": (2, 3)}  # component-major elements (top rows)


# ---- layout conversions (deliberately not the module's from_matrices / to_matrices) -----------------


def vec_cm(x):
    """(..., D) -> (D, ...)."""
    return x.movedim(-1, 0).contiguous()


def vec_cl(x):
    """(D, ...) -> (..., D)."""
    return x.movedim(0, -1)


def elem_cm(group, X):
    """(..., n, n) -> (3, 3, ...) for SO(3), top rows (3, 4, ...) for SE(3); (2, 2, ...) / (2, 3, ...) in the plane."""
    top = X[..., : ELEMENT[group][0], :]
    return top.movedim((-2, -1), (0, 1)).contiguous()


def elem_cl_top(X):
    """(r, c, ...) -> (..., r, c)."""
    return X.movedim((0, 1), (-2, -1))


def matvec(M, v):
    return (M @ v.unsqueeze(-1)).squeeze(-1)


# ---- test data ------------------------------------------------------------------------------------


def rotation_vectors(regime, batch, generator, dim=3):
    """(*batch, dim) float64 rotation vectors with angles from ``regime`` (dim = 1: signed planar angles)."""
    axis = torch.nn.functional.normalize(torch.randn(*batch, dim, generator=generator, dtype=F64), dim=-1)
    if regime == "generic":
        return torch.randn(*batch, dim, generator=generator, dtype=F64)
    if regime == "mixed":  # every regime side by side in one batch (per-element branch selection)
        angles = torch.tensor([0.0, 1e-7, 1e-4, 0.3, 0.6, 1.3, math.pi - 1e-6, math.pi, 2.9, 1e-2], dtype=F64)
        theta = angles[torch.arange(math.prod(batch)) % len(angles)].view(*batch, 1)
        return theta * axis
    theta = {"small": 1e-4, "zero": 0.0, "near_pi": math.pi - 1e-6, "pi": math.pi}[regime]
    return theta * axis


def tangents(group, regime, batch, generator):
    """(*batch, D) tangent vectors; SE(3) and SE(2) get a random translation part [v, ω]."""
    w = rotation_vectors(regime, batch, generator, ROTATION_DIM[group])
    translation_dim = DIM[group] - ROTATION_DIM[group]
    if translation_dim == 0:
        return w
    return torch.cat((torch.randn(*batch, translation_dim, generator=generator, dtype=F64), w), dim=-1)


def elements(group, regime, batch, generator):
    """Standard-layout group elements (*batch, n, n) whose rotation angles come from ``regime``."""
    return MODULES[group][1].exp(tangents(group, regime, batch, generator))


def hat(group, x):
    return MODULES[group][1].hat(x)


def vee(group, X):
    return MODULES[group][1].vee(X)


def ad_matrix(group, x):
    """ad_x as a matrix: x^ on SO(3), ad on SE(3) / SE(2), the 1×1 zero on SO(2) (abelian)."""
    if group == "so2":
        return torch.zeros(*x.shape, 1, dtype=x.dtype)
    return ts.so3.hat(x) if group == "so3" else MODULES[group][1].ad(x)


def tol(dtype, scale=1.0):
    return dict(rtol=2e-5, atol=2e-5 * scale) if dtype == F32 else dict(rtol=1e-12, atol=1e-12 * scale)


def check(actual, expected, dtype, scale=1.0):
    """actual: the component-major result in ``dtype``; expected: the float64 reference."""
    assert actual.dtype == dtype
    assert actual.shape == expected.shape
    torch.testing.assert_close(actual.to(F64), expected, **tol(dtype, scale))


# ---- values against the matrix definitions -----------------------------------------------------------


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("regime", REGIMES)
@pytest.mark.parametrize("group", GROUPS)
def test_unary_and_binary_ops_match_component_last(group, regime, dtype):
    K, L = MODULES[group]
    D = DIM[group]
    g = torch.Generator().manual_seed(10 * GROUPS.index(group) + REGIMES.index(regime))
    # Inputs are drawn in float64 and rounded to dtype once; the references see the rounded values.
    x = tangents(group, regime, BATCH, g).to(dtype).to(F64)
    X = elements(group, regime, BATCH, g).to(dtype).to(F64)
    Y = elements(group, "generic", BATCH, g).to(dtype).to(F64)
    v = torch.randn(*BATCH, D, generator=g, dtype=F64).to(dtype).to(F64)
    y = torch.randn(*BATCH, D, generator=g, dtype=F64).to(dtype).to(F64)
    Xc, Yc, xc, vc, yc = (t.to(dtype) for t in (elem_cm(group, X), elem_cm(group, Y), vec_cm(x), vec_cm(v), vec_cm(y)))
    top = slice(0, ELEMENT[group][0])

    check(K.dot(xc, vc), (x * v).sum(-1), dtype, scale=10)
    # exp: the closed form of the component-last module and the matrix exponential of ξ^.
    expx = K.exp(xc)
    check(elem_cl_top(expx), L.exp(x)[..., top, :], dtype)
    check(elem_cl_top(expx), torch.linalg.matrix_exp(hat(group, x))[..., top, :], dtype, scale=10)
    check(elem_cl_top(K.compose(Xc, Yc)), (X @ Y)[..., top, :], dtype, scale=10)
    adj_inv = L.adjoint(L.inverse(X))
    check(vec_cl(K.inverse_adjoint_apply(Xc, vc)), matvec(adj_inv, v), dtype, scale=10)
    check(vec_cl(K.inverse_adjoint_transpose_apply(Xc, vc)), matvec(adj_inv.mT, v), dtype, scale=10)
    hx, hv = hat(group, x), hat(group, v)
    check(vec_cl(K.bracket(xc, vc)), vee(group, hx @ hv - hv @ hx), dtype, scale=10)
    check(vec_cl(K.bracket(xc, vc)), L.bracket(x, v), dtype, scale=10)
    check(vec_cl(K.ad_transpose_apply(xc, vc)), matvec(ad_matrix(group, x).mT, v), dtype, scale=10)
    check(vec_cl(K.right_jacobian_transpose_apply(xc, yc)), matvec(L.right_jacobian(x).mT, y), dtype, scale=10)
    check(vec_cl(K.right_jacobian_transpose_apply(xc, yc)), L.right_jacobian_transpose_apply(x, y), dtype, scale=10)


# The rotation groups' vector helpers, and the rigid-motion group that reuses them.
VECTOR_OPS = {"so3": "se3", "so2": "se2"}


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("regime", ["generic", "small", "zero", "near_pi"])
@pytest.mark.parametrize("group", sorted(VECTOR_OPS))
def test_rotation_vector_ops(group, regime, dtype):
    """cross / matvec / matvec_transpose / dot of the rotation groups (3D cross product on SO(3),
    the planar scalar a × b = a_x b_y - a_y b_x on SO(2))."""
    K, L = MODULES[group]
    n = MATRIX_SIZE[group]
    g = torch.Generator().manual_seed(7)
    a = rotation_vectors(regime, BATCH, g, n).to(dtype).to(F64)
    b = torch.randn(*BATCH, n, generator=g, dtype=F64).to(dtype).to(F64)
    R = L.exp(rotation_vectors(regime, BATCH, g, ROTATION_DIM[group])).to(dtype).to(F64)
    ac, bc, Rc = vec_cm(a).to(dtype), vec_cm(b).to(dtype), elem_cm(group, R).to(dtype)
    if group == "so3":
        check(vec_cl(K.cross(ac, bc)), torch.linalg.cross(a, b, dim=-1), dtype, scale=10)
    else:
        check(K.cross(ac, bc), a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], dtype, scale=10)
    check(vec_cl(K.matvec(Rc, bc)), matvec(R, b), dtype, scale=10)
    check(vec_cl(K.matvec_transpose(Rc, bc)), matvec(R.mT, b), dtype, scale=10)
    # se3 / se2 reuse these (no cross / matvec of their own); dot works for any D.
    rigid = getattr(cm, VECTOR_OPS[group])
    assert rigid.cross is K.cross and rigid.matvec is K.matvec and rigid.dot is cm.so3.dot
    check(K.dot(ac, bc), (a * b).sum(-1), dtype, scale=10)


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("regime", ["generic", "small", "zero", "pi"])
@pytest.mark.parametrize("group", GROUPS)
def test_right_tangent_gradient(group, regime, dtype):
    """Against the component-last function and against d/dε <G, X Exp(ε)> by central differences.

    SE(3), SE(2): the component-major function sees only the top rows of G (the bottom row of X is
    constant), so a random bottom row in the standard G must not matter."""
    K, L = MODULES[group]
    D, n = DIM[group], MATRIX_SIZE[group]
    g = torch.Generator().manual_seed(11)
    X = elements(group, regime, BATCH, g).to(dtype).to(F64)
    G = torch.randn(*BATCH, n, n, generator=g, dtype=F64).to(dtype).to(F64)
    Gc = elem_cm(group, G).to(dtype)  # top rows only for SE(3), SE(2)
    out = vec_cl(K.right_tangent_gradient(elem_cm(group, X).to(dtype), Gc))
    check(out, L.right_tangent_gradient(X, G), dtype, scale=10)
    h, eye = 1e-6, torch.eye(D, dtype=F64)
    fd = torch.stack(
        [
            ((G * (X @ L.exp(h * eye[a]))).sum((-1, -2)) - (G * (X @ L.exp(-h * eye[a]))).sum((-1, -2))) / (2 * h)
            for a in range(D)
        ],
        dim=-1,
    )
    torch.testing.assert_close(out.to(F64), fd, rtol=1e-5 if dtype == F32 else 1e-7, atol=1e-4 if dtype == F32 else 1e-7)


# ---- layout conversions -------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("group", GROUPS)
def test_from_to_matrices(group, dtype):
    K, L = MODULES[group]
    X = elements(group, "generic", BATCH, torch.Generator().manual_seed(3)).to(dtype)
    Xc = K.from_matrices(X)
    assert Xc.shape == (*ELEMENT[group], *BATCH) and Xc.is_contiguous() and Xc.dtype == dtype
    for i in range(Xc.shape[0]):
        for j in range(Xc.shape[1]):
            assert torch.equal(Xc[i, j], X[..., i, j])
    back = K.to_matrices(Xc)
    assert back.shape == X.shape and back.dtype == dtype
    assert torch.equal(back, X)  # SE(3) / SE(2): the bottom row [0, …, 0, 1] is rebuilt exactly
    # Non-contiguous input (a transposed batch) converts the same way.
    Xt = X.transpose(0, 1)
    assert torch.equal(K.from_matrices(Xt), Xc.transpose(2, 3))
    # exp in component-major layout, back in the standard layout, is the public exp (bottom row included).
    x = tangents(group, "mixed", BATCH, torch.Generator().manual_seed(4)).to(dtype)
    torch.testing.assert_close(K.to_matrices(K.exp(vec_cm(x))), L.exp(x), **tol(dtype))
    # Element shapes are what KernelOps reads.
    assert K.ELEMENT_SHAPE == Xc.shape[:2] and K.TANGENT_DIM == DIM[group]


# ---- broadcasting of the batch dims --------------------------------------------------------------------

BINARY = {
    # name: (kind of the first argument, kind of the second): "e" element, "v" vector
    "compose": ("e", "e"),
    "inverse_adjoint_apply": ("e", "v"),
    "inverse_adjoint_transpose_apply": ("e", "v"),
    "bracket": ("v", "v"),
    "ad_transpose_apply": ("v", "v"),
    "right_jacobian_transpose_apply": ("v", "v"),
    "right_tangent_gradient": ("e", "m"),
    "dot": ("v", "v"),
}


# Batch dims must have the same number of dims on both sides: with the components leading, torch's
# right-aligned broadcasting would otherwise pair a batch dim with a component dim.
@pytest.mark.parametrize("shapes", [((1, 6), (5, 6)), ((5, 6), (1, 6)), ((5, 1), (1, 6)), ((1, 1), (5, 6))])
@pytest.mark.parametrize("name", sorted(BINARY))
@pytest.mark.parametrize("group", GROUPS)
def test_binary_ops_broadcast_batch_dims(group, name, shapes):
    """E.g. a (D, 1, m) vector against a (3, 3, 5, m) element, as the Jacobian probes and the
    per-query weights use them: the result equals the op on explicitly expanded inputs and the
    standard-layout reference."""
    K, L = MODULES[group]
    g = torch.Generator().manual_seed(21)
    b1, b2 = shapes
    full = torch.broadcast_shapes(b1, b2)

    def make(kind, batch):
        if kind == "e":
            return elements(group, "mixed", batch, g)
        if kind == "m":
            return torch.randn(*batch, MATRIX_SIZE[group], MATRIX_SIZE[group], generator=g, dtype=F64)
        return tangents(group, "mixed", batch, g)

    k1, k2 = BINARY[name]
    a, b = make(k1, b1), make(k2, b2)
    to_cm = {"e": lambda t: elem_cm(group, t), "m": lambda t: elem_cm(group, t), "v": vec_cm}
    ac, bc = to_cm[k1](a), to_cm[k2](b)
    out = getattr(K, name)(ac, bc)
    # The same op on explicitly expanded (materialized) inputs.
    ae = a.expand(*full, *a.shape[len(b1) :]).contiguous()
    be = b.expand(*full, *b.shape[len(b2) :]).contiguous()
    expanded = getattr(K, name)(to_cm[k1](ae), to_cm[k2](be))
    assert out.shape == expanded.shape
    torch.testing.assert_close(out, expanded, rtol=1e-14, atol=1e-14)
    # And the standard-layout reference.
    if name == "compose":
        ref = (ae @ be)[..., : ELEMENT[group][0], :]
        torch.testing.assert_close(elem_cl_top(out), ref, rtol=1e-12, atol=1e-12)
        return
    if name == "dot":
        torch.testing.assert_close(out, (ae * be).sum(-1), rtol=1e-12, atol=1e-12)
        return
    ref = {
        "inverse_adjoint_apply": lambda: matvec(L.adjoint(L.inverse(ae)), be),
        "inverse_adjoint_transpose_apply": lambda: matvec(L.adjoint(L.inverse(ae)).mT, be),
        "bracket": lambda: L.bracket(ae, be),
        "ad_transpose_apply": lambda: matvec(ad_matrix(group, ae).mT, be),
        "right_jacobian_transpose_apply": lambda: matvec(L.right_jacobian(ae).mT, be),
        "right_tangent_gradient": lambda: L.right_tangent_gradient(ae, be),
    }[name]()
    torch.testing.assert_close(vec_cl(out), ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("group", GROUPS)
def test_broadcast_probe_layout(group):
    """The Jacobian-probe pattern of the kernels: elements (n, n, 1, *b) against vectors (D, P, *b)."""
    K, L = MODULES[group]
    D = DIM[group]
    g = torch.Generator().manual_seed(5)
    X = elements(group, "mixed", (2, 7), g)
    P = torch.randn(D, 2, 7, D, generator=g, dtype=F64)  # P = D probes
    Xc = elem_cm(group, X).unsqueeze(len(K.ELEMENT_SHAPE))  # (n, n, 1, 2, 7)
    Pc = P.movedim(-1, 0)  # (D, P, 2, 7)
    out = K.inverse_adjoint_transpose_apply(Xc, Pc)
    assert out.shape == (D, D, 2, 7)
    ref = matvec(L.adjoint(L.inverse(X)).mT, P)  # (P, 2, 7, D)
    torch.testing.assert_close(out.movedim(0, -1), ref, rtol=1e-12, atol=1e-12)
    phi = vec_cm(tangents(group, "mixed", (2, 7), g)).unsqueeze(1)  # (D, 1, 2, 7)
    out = K.right_jacobian_transpose_apply(phi, Pc)
    ref = matvec(L.right_jacobian(vec_cl(phi)).mT, P)
    torch.testing.assert_close(out.movedim(0, -1), ref, rtol=1e-12, atol=1e-12)


# ---- gradients at small angles and exactly 0 ------------------------------------------------------------


def _small_tangents(group, requires_grad=True):
    """(D, 4) component-major tangents: angles 0, 1e-4, 1e-7 and 0.5 (translations random for SE(3), SE(2))."""
    g = torch.Generator().manual_seed(9)
    axis = torch.nn.functional.normalize(torch.randn(4, ROTATION_DIM[group], generator=g, dtype=F64), dim=-1)
    w = axis * torch.tensor([0.0, 1e-4, 1e-7, 0.5], dtype=F64)[:, None]
    translation_dim = DIM[group] - ROTATION_DIM[group]
    x = w if translation_dim == 0 else torch.cat((torch.randn(4, translation_dim, generator=g, dtype=F64), w), dim=-1)
    return vec_cm(x).requires_grad_(requires_grad)


def grad_or_zero(output, x):
    """d output / dx, zero where output does not depend on x (SO(2): J_r(x)ᵀ y = y for every x)."""
    if not output.requires_grad:
        return torch.zeros_like(x)
    (grad,) = torch.autograd.grad(output, x, allow_unused=True, materialize_grads=True)
    return grad


@pytest.mark.parametrize("group", GROUPS)
def test_gradcheck_exp_and_right_jacobian_at_small_angles(group):
    K, _ = MODULES[group]
    x = _small_tangents(group)
    y = torch.randn(DIM[group], 4, dtype=F64, generator=torch.Generator().manual_seed(1), requires_grad=True)
    assert gradcheck(K.exp, (x,), atol=1e-7)
    assert gradcheck(K.right_jacobian_transpose_apply, (x, y), atol=1e-7)
    assert gradgradcheck(K.exp, (x,), atol=1e-6)


@pytest.mark.parametrize("group", GROUPS)
def test_gradients_at_exactly_zero(group):
    """Finite and equal to the known first-order terms: d/dx <G, Exp(x)> at 0 is <G, ê_a>, and
    J_r(x)ᵀ y = y - ½ ad_xᵀ y + O(x²) gives d/dx <g, J_r(x)ᵀ y> = ½ ad_gᵀ y at 0."""
    K, L = MODULES[group]
    D = DIM[group]
    gen = torch.Generator().manual_seed(2)
    x = torch.zeros(D, 3, dtype=F64, requires_grad=True)
    rows, cols = K.ELEMENT_SHAPE
    Gtop = torch.randn(rows, cols, 3, generator=gen, dtype=F64)
    (grad,) = torch.autograd.grad((K.exp(x) * Gtop).sum(), x)
    assert torch.isfinite(grad).all()
    basis = hat(group, torch.eye(D, dtype=F64))[:, :rows, :]  # ê_a, top rows: (D, rows, cols)
    expected = torch.einsum("aij,ijb->ab", basis, Gtop)
    torch.testing.assert_close(grad, expected, rtol=1e-12, atol=1e-12)

    y = torch.randn(D, 3, generator=gen, dtype=F64)
    cot = torch.randn(D, 3, generator=gen, dtype=F64)
    x = torch.zeros(D, 3, dtype=F64, requires_grad=True)
    grad = grad_or_zero((K.right_jacobian_transpose_apply(x, y) * cot).sum(), x)
    assert torch.isfinite(grad).all()
    expected = 0.5 * matvec(ad_matrix(group, vec_cl(cot)).mT, vec_cl(y))
    torch.testing.assert_close(vec_cl(grad), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [F32, F64])
@pytest.mark.parametrize("group", GROUPS)
def test_gradients_match_component_last_autograd(group, dtype):
    """Autograd through the component-major exp / J_rᵀ y equals autograd through the
    component-last functions (mixed angles, 0 and π included)."""
    K, L = MODULES[group]
    D = DIM[group]
    g = torch.Generator().manual_seed(31)
    x = tangents(group, "mixed", (10,), g).to(dtype)
    y = torch.randn(10, D, generator=g, dtype=F64).to(dtype)
    G = torch.randn(10, *K.ELEMENT_SHAPE, generator=g, dtype=F64).to(dtype)
    c = torch.randn(10, D, generator=g, dtype=F64).to(dtype)

    def loss_cm(x, y):
        return (elem_cl_top(K.exp(vec_cm(x))) * G).sum() + (
            vec_cl(K.right_jacobian_transpose_apply(vec_cm(x), vec_cm(y))) * c
        ).sum()

    def loss_cl(x, y):
        return (L.exp(x)[..., : K.ELEMENT_SHAPE[0], :] * G).sum() + (L.right_jacobian_transpose_apply(x, y) * c).sum()

    grads = []
    for fn in (loss_cm, loss_cl):
        xr, yr = x.clone().requires_grad_(True), y.clone().requires_grad_(True)
        grads.append(torch.autograd.grad(fn(xr, yr), (xr, yr)))
    for a, b in zip(*grads):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, **(dict(rtol=1e-4, atol=1e-4) if dtype == F32 else dict(rtol=1e-11, atol=1e-11)))
