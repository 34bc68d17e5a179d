"""The per-query kernels of the Lie-group splines: chunking of the query dimension, the
component-major layout against a reference layout built from the public component-last
functions, and invalidation of the per-knot caches when the knots change.

a. Chunking: ``CHUNK_ELEMENTS`` (and ``MIN_CHUNK_QUERIES``) are patched down so that the queries are split into many chunks
   (ragged last chunk; one query per chunk when the value is below the batch size); outputs,
   gradients w.r.t. ``delta`` and t, and Jacobian blocks must equal the unchunked run.
b. Reference layout: :func:`recursive_forward` / :func:`recursive_backward` are layout-agnostic, so
   they run here on :class:`KernelOps` made of ``torchspline.so3`` / ``se3`` / ``se2`` / ``so2`` (vectors (..., D),
   elements (..., n, n)) on inputs prepared independently from the knots (knot_differences,
   gather_windows, basis.weights). The reference path is itself checked against autograd, and the
   spline's fast path (component-major, analytic backward) against it.
c. Caches: per-knot tables and the retracted knots are reused while the knots are unchanged; every
   way of changing them (copy_, load_state_dict, optimizer steps, retract_, .to(dtype)) must show.
"""

import math

import pytest
import torch

import torchspline as ts
from torchspline import basis
from torchspline.splines import _lie_group
from torchspline.splines._lie_group import KernelOps, recursive_backward, recursive_forward, weights_gradient_to_u
from torchspline.splines.base import gather_windows

from ..conftest import LIE_KINDS, SPLINE_CLASSES, random_walk_knots

F32, F64 = torch.float32, torch.float64
NAMES = ("value", "velocity", "acceleration", "jerk")
KINDS = LIE_KINDS  # the Lie-group kernels (R^d has none)
EXACT = dict(rtol=1e-12, atol=1e-12)
# The functional module of each single-group kind, its matrix size and tangent size (the reference
# layout below is built from these, not from the library's kind objects).
GROUPS = {"so3": (ts.so3, 3, 3), "se3": (ts.se3, 4, 6), "se2": (ts.se2, 3, 3), "so2": (ts.so2, 2, 1)}


def make(kind, batch=(), num_knots=8, order=4, seed=0, dt=0.8, t0=-0.4, trainable=False, dtype=F64, step=0.8):
    g = torch.Generator().manual_seed(seed)
    knots = random_walk_knots(kind, num_knots, batch, dtype, g, step)
    return SPLINE_CLASSES[kind](*knots, order=order, dt=dt, t0=t0, trainable=trainable)


def set_random_delta(spline, seed, scale=0.2):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in spline.parameters():
            p.copy_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))


def query_times(spline, batch, count, seed):
    """(*batch, count) times in [t0, t_max]: random, plus t0, t_max and a knot time."""
    g = torch.Generator().manual_seed(seed)
    span = spline.t_max - spline.t0
    t = spline.t0 + span * torch.rand(*batch, count, generator=g, dtype=F64)
    t[..., 0] = spline.t0
    t[..., 1] = spline.t_max
    t[..., 2] = spline.t0 + spline.dt
    return t.to(spline.dtype)


def outputs(out, derivatives=3):
    return [getattr(out, n) for n in NAMES[: derivatives + 1]]


def cotangents(outs, seed):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(o.shape, generator=g, dtype=o.dtype) for o in outs]


def forward_and_grads(spline, t, cots=None, t_grad=True, backward="analytic", derivatives=3):
    """Outputs of evaluate(t) and the gradients of Σ <cot_r, out_r> w.r.t. the parameters and t."""
    for p in spline.parameters():
        p.grad = None
    t = t.detach().clone().requires_grad_(t_grad)
    outs = outputs(spline.evaluate(t, derivatives, backward=backward), derivatives)
    cots = cotangents(outs, 99) if cots is None else cots
    loss = sum((o * c).sum() for o, c in zip(outs, cots))
    loss.backward()
    grads = [p.grad.clone() for p in spline.parameters()] + ([t.grad.clone()] if t_grad else [])
    return [o.detach() for o in outs], grads, cots


def assert_all_close(a, b, **tol):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.shape == y.shape
        torch.testing.assert_close(x, y, **(tol or EXACT))


@pytest.fixture(autouse=True)
def _torch_kernels():
    """This module tests the torch kernels' layout and chunking (the native kernels have neither)."""
    ts.set_kernels("torch")


class ChunkCounter:
    """Counts calls of the per-chunk forward kernel (so a test knows the queries were split)."""

    def __init__(self, monkeypatch):
        self.calls = 0
        original = _lie_group.window_forward

        def counted(*args, **kwargs):
            self.calls += 1
            return original(*args, **kwargs)

        monkeypatch.setattr(_lie_group, "window_forward", counted)


# ---- a. chunking ---------------------------------------------------------------------------------------

# (knot batch *B, time batch: None for shared times (M,), else *Bt of per-trajectory times (*Bt, M))
LAYOUTS = {
    "single": ((), None),
    "shared": ((2,), None),
    "per_trajectory": ((2,), (2,)),
    "broadcast": ((2, 1), (1, 3)),
}


# CHUNK_ELEMENTS = 7: chunks of 7 queries (single), 3 (batch of 2), 1 (query batch (2, 3), below
# the batch size); = 1 with a batch of 2: one query per chunk. M = 19 leaves a ragged last chunk.
# Every kind runs every layout, at order 2 or 4 alternately (so each kind sees both orders and each
# (layout, order) pair occurs for half of the kinds), and the one-query-per-chunk case.
CHUNK_CASES = [(kind, (2, 4)[(i + j) % 2], layout, 7) for i, kind in enumerate(KINDS) for j, layout in enumerate(sorted(LAYOUTS))]
CHUNK_CASES += [(kind, 4, "shared", 1) for kind in KINDS]
M = 19


@pytest.mark.parametrize("kind, order, layout, chunk", CHUNK_CASES)
def test_chunked_equals_unchunked(kind, order, layout, chunk, monkeypatch):
    batch, t_batch = LAYOUTS[layout]
    spline = make(kind, batch, order=order, seed=order, trainable=True)
    set_random_delta(spline, seed=3)
    t = query_times(spline, () if t_batch is None else t_batch, M, seed=4)
    query_batch = torch.broadcast_shapes(batch, () if t_batch is None else t_batch)

    with torch.no_grad():
        plain = outputs(spline.evaluate(t, 3))
        jac = spline.jacobians(t, 2)
    ref_outs, ref_grads, cots = forward_and_grads(spline, t)
    _, ref_grads_no_t, _ = forward_and_grads(spline, t, cots, t_grad=False)

    monkeypatch.setattr(_lie_group, "CHUNK_ELEMENTS", chunk)
    monkeypatch.setattr(_lie_group, "MIN_CHUNK_QUERIES", 1)
    counter = ChunkCounter(monkeypatch)
    with torch.no_grad():
        chunked_plain = outputs(spline.evaluate(t, 3))
    per_chunk = max(1, chunk // math.prod(query_batch))
    assert counter.calls == math.ceil(M / per_chunk)  # the queries really were split (ragged last chunk)
    assert_all_close(chunked_plain, plain)

    outs, grads, _ = forward_and_grads(spline, t, cots)
    assert_all_close(outs, ref_outs)
    assert_all_close(outs, plain)
    assert_all_close(grads, ref_grads)
    # Only knot gradients wanted (the ∂/∂u terms are skipped): the same knot gradients.
    _, grads_no_t, _ = forward_and_grads(spline, t, cots, t_grad=False)
    assert_all_close(grads_no_t, ref_grads_no_t)
    assert_all_close(grads_no_t, ref_grads[:-1])
    # The autograd route through the chunked forward (torch.cat of chunks) agrees with the analytic backward.
    outs_ag, grads_ag, _ = forward_and_grads(spline, t, cots, backward="autograd")
    assert_all_close(outs_ag, ref_outs)
    assert_all_close(grads_ag, ref_grads, rtol=1e-9, atol=1e-9)

    chunked_jac = spline.jacobians(t, 2)
    assert torch.equal(chunked_jac.start_index, jac.start_index)
    assert_all_close(
        [chunked_jac.value, chunked_jac.velocity, chunked_jac.acceleration], [jac.value, jac.velocity, jac.acceleration]
    )


@pytest.mark.parametrize("kind", list(GROUPS))
def test_chunked_gradient_for_knots_with_a_graph(kind, monkeypatch):
    """Knots that require grad (a network's output): the tangential knot gradient is chunk-independent."""
    base = random_walk_knots(kind, 7, (2,), F64, torch.Generator().manual_seed(5))[0]
    group, _, D = GROUPS[kind]
    phi = 0.1 * torch.randn(2, 7, D, generator=torch.Generator().manual_seed(6), dtype=F64)
    t = query_times(make(kind, (2,), num_knots=7), (2,), 17, seed=7)

    def grads():
        p = phi.clone().requires_grad_(True)
        spline = SPLINE_CLASSES[kind](group.exp(p) @ base, order=4, dt=0.8, t0=-0.4)
        outs = outputs(spline.evaluate(t, 3))
        loss = sum((o * c).sum() for o, c in zip(outs, cotangents(outs, 8)))
        return [o.detach() for o in outs] + list(torch.autograd.grad(loss, p))

    reference = grads()
    monkeypatch.setattr(_lie_group, "CHUNK_ELEMENTS", 3)
    monkeypatch.setattr(_lie_group, "MIN_CHUNK_QUERIES", 1)
    assert_all_close(grads(), reference)


# ---- b. the recursions in a reference (component-last) layout ----------------------------------------------


def reference_ops(kind):
    """KernelOps from the public component-last functions: vectors (..., D), elements (..., n, n).

    dot keeps its (size-1) component dim so that ∂L/∂λ (..., 1) broadcasts like the weights λ (..., 1)."""
    L, n, _ = GROUPS[kind]
    return KernelOps(
        element_shape=(n, n),
        exp=L.exp,
        compose=torch.matmul,
        inverse_adjoint_apply=L.inverse_adjoint_apply,
        inverse_adjoint_transpose_apply=L.inverse_adjoint_transpose_apply,
        bracket=L.bracket,
        ad_transpose_apply=L.ad_transpose_apply,
        right_jacobian_transpose_apply=L.right_jacobian_transpose_apply,
        right_tangent_gradient=L.right_tangent_gradient,
        dot=lambda a, b: (a * b).sum(-1, keepdim=True),
        from_matrices=lambda X: X,
        to_matrices=lambda X: X,
    )


def reference_inputs(kind, spline, knots, t, R):
    """X0, A_j, d_j, λ^(r)_j in the standard layout, from the knots and the times only.

    λ^(r)_j = d^r λ_{j+1}/du^r as (..., M, 1); up to R derivatives."""
    k = spline.order
    L = GROUPS[kind][0]
    start = spline.segment_start(t)
    u = spline.normalized_time(t, start)
    d_all = spline.knot_differences(knots)  # (*B, N-1, D)
    windows = gather_windows(d_all, start, k - 1, 1)  # (*B', M, k-1, D)
    X0 = gather_windows(knots, start, 1, 2).squeeze(-3)  # (*B', M, n, n)
    w = basis.weights(u, k, R, cumulative=True)[..., 1:]  # (*Bt, M, R+1, k-1)
    lam = [[w[..., r, j, None] for j in range(k - 1)] for r in range(R + 1)]
    d = [windows[..., j, :] for j in range(k - 1)]
    A = [L.exp(lam[0][j] * d[j]) for j in range(k - 1)]
    return X0, A, d, lam


REF_CASES = [
    ("so3", 2),
    ("so3", 4),
    ("so3", 5),
    ("se3", 2),
    ("se3", 4),
    ("se3", 5),
    ("se2", 2),
    ("se2", 4),
    ("se2", 5),
    ("so2", 2),
    ("so2", 4),
    ("so2", 5),
]


@pytest.mark.parametrize("per_trajectory", [False, True])
@pytest.mark.parametrize("kind, order", REF_CASES)
def test_reference_layout_forward_matches_evaluate(kind, order, per_trajectory):
    spline = make(kind, (2,), order=order, seed=20 + order, dt=0.8)
    t = query_times(spline, (2,) if per_trajectory else (), 13, seed=21)
    X0, A, d, lam = reference_inputs(kind, spline, spline.knots, t, 3)
    ref, _ = recursive_forward(reference_ops(kind), X0, A, d, lam, 3, keep=False)
    out = outputs(spline.evaluate(t, 3))
    assert_all_close(out, [x / spline.dt**r for r, x in enumerate(ref)], rtol=1e-11, atol=1e-11)
    # And the product rule (an independent route) agrees with the reference layout too.
    product = outputs(spline.evaluate(t, 3, method="product"))
    assert_all_close(product, [x / spline.dt**r for r, x in enumerate(ref)], rtol=1e-9, atol=1e-9)


def _reference_vjp_by_autograd(kind, spline, t, cots):
    """∂L/∂d_j, ∂L/∂η (X_i Exp(η)), ∂L/∂λ^(r)_j by autograd through the reference forward, with
    L = <G, value> + Σ_r <g_r, r-th u-derivative>."""
    L, _, D = GROUPS[kind]
    X0, A, d, lam = reference_inputs(kind, spline, spline.knots, t, 3)
    d = [x.detach().clone().requires_grad_(True) for x in d]
    lam = [[x.detach().clone().requires_grad_(True) for x in row] for row in lam]
    eta = torch.zeros(*X0.shape[:-2], D, dtype=F64, requires_grad=True)
    A = [L.exp(lam[0][j] * d[j]) for j in range(len(d))]
    outs, _ = recursive_forward(reference_ops(kind), X0 @ L.exp(eta), A, d, lam, 3, keep=False)
    loss = sum((o * c).sum() for o, c in zip(outs, cots))
    flat_lam = [x for row in lam for x in row]
    grads = torch.autograd.grad(loss, d + [eta] + flat_lam, allow_unused=True)
    k1 = len(d)
    g_lam = [list(grads[k1 + 1 + r * k1 : k1 + 1 + (r + 1) * k1]) for r in range(4)]
    return list(grads[:k1]), grads[k1], g_lam


@pytest.mark.parametrize("per_trajectory", [False, True])
@pytest.mark.parametrize("kind, order", REF_CASES)
def test_reference_layout_backward(kind, order, per_trajectory):
    """recursive_backward in the reference layout equals autograd through the reference forward, and
    the component-major kernel's recursive_backward equals it step by step (g_d, g_η, g_λ)."""
    L = GROUPS[kind][0]
    spline = make(kind, (2,), order=order, seed=30 + order, dt=0.8)
    t = query_times(spline, (2,) if per_trajectory else (), 11, seed=31)
    ops = reference_ops(kind)
    X0, A, d, lam = reference_inputs(kind, spline, spline.knots, t, 4)  # λ up to λ⁗ for ∂/∂u
    outs, state = recursive_forward(ops, X0, A, d, lam, 3, keep=True)
    cots = cotangents(outs, 32)  # G (value, a matrix), then cotangents of ω, ω̇, ω̈
    g_value = L.right_tangent_gradient(outs[0], cots[0])
    g_d, g_eta, g_lam = recursive_backward(ops, A, d, lam, state, g_value, *cots[1:], need_weights=True)

    # (i) the reference layout against autograd (so the reference is not trusted blindly).
    ag_d, ag_eta, ag_lam = _reference_vjp_by_autograd(kind, spline, t, cots)
    assert_all_close(g_d, ag_d, rtol=1e-11, atol=1e-11)
    torch.testing.assert_close(g_eta, ag_eta, rtol=1e-11, atol=1e-11)
    for r in range(4):
        for j in range(order - 1):
            expected = ag_lam[r][j]
            got = g_lam[r][j]
            if got is None:
                assert expected is None or expected.abs().max() == 0
            else:
                # autograd sums over the broadcast batch dim of shared weights; sum the same way.
                torch.testing.assert_close(got.sum_to_size(expected.shape), expected, rtol=1e-11, atol=1e-11)

    # (ii) the spline's component-major kernel, fed the same cotangents in its layout.
    K = spline.group.kernel
    start = spline.segment_start(t)
    u = spline.normalized_time(t, start)
    _, st = spline.kernel.chunk_forward(spline.knot_tables(), start, u, 3, True)
    assert_all_close([K.to_matrices(st["value"])], [outs[0]], rtol=1e-12, atol=1e-12)
    g_value_cm = K.right_tangent_gradient(st["value"], K.from_matrices(cots[0]))
    cm_d, cm_eta, cm_lam = recursive_backward(
        K, st["A"], st["d"], st["lam"], st, g_value_cm, *(c.movedim(-1, 0) for c in cots[1:]), need_weights=True
    )
    assert_all_close([x.movedim(0, -1) for x in cm_d], g_d)
    torch.testing.assert_close(cm_eta.movedim(0, -1), g_eta, **EXACT)
    for r in range(4):
        for j in range(order - 1):
            assert (cm_lam[r][j] is None) == (g_lam[r][j] is None)
            if cm_lam[r][j] is not None:
                torch.testing.assert_close(cm_lam[r][j], g_lam[r][j].squeeze(-1), **EXACT)
    ref_u = weights_gradient_to_u(g_lam, lam)
    torch.testing.assert_close(weights_gradient_to_u(cm_lam, st["lam"]), ref_u.squeeze(-1), **EXACT)


@pytest.mark.parametrize("per_trajectory", [False, True])
@pytest.mark.parametrize("kind, order", REF_CASES)
def test_spline_gradients_match_reference_layout_autograd(kind, order, per_trajectory):
    """End to end: the spline's analytic gradients w.r.t. delta and t equal autograd through the
    reference-layout recursion built from Exp(δ)·X̄ and the times."""
    spline = make(kind, (2,), order=order, seed=40 + order, dt=0.8, trainable=True)
    set_random_delta(spline, seed=41)
    t = query_times(spline, (2,) if per_trajectory else (), 12, seed=42)
    outs, grads, cots = forward_and_grads(spline, t)

    spline.delta.grad = None
    t_ref = t.detach().clone().requires_grad_(True)
    X0, A, d, lam = reference_inputs(kind, spline, spline.knots, t_ref, 3)  # spline.knots records Exp(δ)·X̄
    ref, _ = recursive_forward(reference_ops(kind), X0, A, d, lam, 3, keep=False)
    ref = [x / spline.dt**r for r, x in enumerate(ref)]
    assert_all_close(outs, [x.detach() for x in ref], rtol=1e-11, atol=1e-11)
    loss = sum((o * c).sum() for o, c in zip(ref, cots))
    g_delta, g_t = torch.autograd.grad(loss, (spline.delta, t_ref))
    assert_all_close(grads, [g_delta, g_t], rtol=1e-9, atol=1e-9)


# ---- c. cache invalidation ------------------------------------------------------------------------------


def knot_tensors(spline):
    """The constructor arguments that rebuild the spline's current knots."""
    if isinstance(spline, ts.SO3xR3Spline):
        return (spline.rotations.detach().clone(), spline.positions.detach().clone())
    return (spline.knots.detach().clone(),)


def manual_knots(kind, spline):
    """Exp(δ)·X̄ (+ δ for positions) computed here, not through the spline's knots cache."""
    if kind == "so3xr3":
        R = ts.so3.exp(spline.rotation.delta.detach()) @ spline.rotation.base_knots
        return (R, spline.position.base_knots + spline.position.delta.detach())
    L = GROUPS[kind][0]
    return (L.exp(spline.delta.detach()) @ spline.base_knots,)


def fresh(kind, knots, like, dtype=None):
    spline = SPLINE_CLASSES[kind](
        *(k.to(dtype) if dtype else k for k in knots), order=like.order, dt=like.dt, t0=like.t0, trainable=False
    )
    return spline


def evaluate_no_grad(spline, t, derivatives=3):
    with torch.no_grad():
        return outputs(spline.evaluate(t, derivatives), derivatives)


def assert_differs(a, b):
    assert not torch.allclose(a[0], b[0]), "the new knots should give different values"


def base_buffers(spline):
    return [b for name, b in spline.named_buffers() if name.endswith("base_knots")]


@pytest.mark.parametrize("kind", KINDS)
def test_non_trainable_cache_sees_in_place_copy(kind):
    spline = make(kind, (2,), seed=50)
    other = random_walk_knots(kind, 8, (2,), F64, torch.Generator().manual_seed(51), 0.8)
    t = query_times(spline, (), 15, seed=52)
    before = evaluate_no_grad(spline, t)
    evaluate_no_grad(spline, t)  # a second call (cache hit) changes nothing
    assert_all_close(evaluate_no_grad(spline, t), before, rtol=0, atol=0)
    for buffer, new in zip(base_buffers(spline), other):
        buffer.copy_(new)
    after = evaluate_no_grad(spline, t)
    assert_differs(after, before)
    assert_all_close(after, evaluate_no_grad(fresh(kind, other, spline), t))
    # Grad mode on but nothing requires grad takes the same cached path.
    assert_all_close(outputs(spline.evaluate(t, 3)), after)
    # A partial in-place edit (one knot of one trajectory) shows too.
    buffer = base_buffers(spline)[0]
    with torch.no_grad():
        if kind == "se3":
            buffer[1, 3] = ts.se3.exp(torch.tensor([0.3, -0.2, 0.1, 0.4, 0.2, -0.3], dtype=F64)) @ buffer[1, 3]
        elif kind == "se2":
            buffer[1, 3] = ts.se2.exp(torch.tensor([0.3, -0.2, 0.4], dtype=F64)) @ buffer[1, 3]
        elif kind == "so2":
            buffer[1, 3] = ts.so2.exp(torch.tensor([0.4], dtype=F64)) @ buffer[1, 3]
        else:  # SO3, and the rotations of SO3xR3
            buffer[1, 3] = ts.so3.exp(torch.tensor([0.4, 0.2, -0.3], dtype=F64)) @ buffer[1, 3]
    edited = evaluate_no_grad(spline, t)
    assert_differs(edited, after)
    assert_all_close(edited, evaluate_no_grad(fresh(kind, knot_tensors(spline), spline), t))


@pytest.mark.parametrize("kind", KINDS)
def test_non_trainable_cache_sees_load_state_dict(kind):
    spline = make(kind, (2,), seed=60)
    source = make(kind, (2,), seed=61)
    t = query_times(spline, (2,), 15, seed=62)
    before = evaluate_no_grad(spline, t)
    spline.load_state_dict(source.state_dict())
    after = evaluate_no_grad(spline, t)
    assert_differs(after, before)
    assert_all_close(after, evaluate_no_grad(source, t))
    assert_all_close(after, evaluate_no_grad(fresh(kind, knot_tensors(source), spline), t))


@pytest.mark.parametrize("kind", KINDS)
def test_trainable_cache_sees_optimizer_steps_and_retract(kind):
    spline = make(kind, (2,), seed=70, trainable=True)
    t = query_times(spline, (), 15, seed=71)
    opt = torch.optim.SGD(spline.parameters(), lr=0.05)
    previous = evaluate_no_grad(spline, t)
    for _ in range(3):
        evaluate_no_grad(spline, t)  # fills the knots / tables caches
        opt.zero_grad()
        out = spline.evaluate(t, 2)
        loss = out.velocity.square().sum() + out.acceleration.square().sum() + out.value[..., 0, 0].sum()
        loss.backward()
        opt.step()
        knots = manual_knots(kind, spline)
        with torch.no_grad():
            for got, want in zip(knot_tensors(spline), knots):
                torch.testing.assert_close(got, want, **EXACT)  # the knots cache saw the step
        now = evaluate_no_grad(spline, t)
        assert_differs(now, previous)
        assert_all_close(now, evaluate_no_grad(fresh(kind, knots, spline), t))
        previous = now
    # retract_ folds δ into the base knots (δ ← 0): the evaluation is unchanged up to rounding and
    # equals a fresh spline on the retracted knots.
    knots = manual_knots(kind, spline)
    spline.retract_()
    assert all(p.abs().max() == 0 for p in spline.parameters())
    after = evaluate_no_grad(spline, t)
    assert_all_close(after, previous, rtol=1e-11, atol=1e-11)
    assert_all_close(after, evaluate_no_grad(fresh(kind, knot_tensors(spline), spline), t))
    assert_all_close(after, evaluate_no_grad(fresh(kind, knots, spline), t), rtol=1e-11, atol=1e-11)
    # A step after retract_ shows as well.
    opt.zero_grad()
    spline.evaluate(t, 1).velocity.square().sum().backward()
    opt.step()
    moved = evaluate_no_grad(spline, t)
    assert_differs(moved, after)
    assert_all_close(moved, evaluate_no_grad(fresh(kind, manual_knots(kind, spline), spline), t))


@pytest.mark.parametrize("kind", KINDS)
def test_trainable_cache_sees_load_state_dict(kind):
    spline = make(kind, (2,), seed=80, trainable=True)
    source = make(kind, (2,), seed=81, trainable=True)
    set_random_delta(source, seed=82)
    t = query_times(spline, (2,), 15, seed=83)
    before = evaluate_no_grad(spline, t)
    spline.load_state_dict(source.state_dict())
    after = evaluate_no_grad(spline, t)
    assert_differs(after, before)
    assert_all_close(after, evaluate_no_grad(fresh(kind, manual_knots(kind, source), spline), t))
    # Only δ changes (in place, as an optimizer would): still seen.
    set_random_delta(spline, seed=84)
    again = evaluate_no_grad(spline, t)
    assert_differs(again, after)
    assert_all_close(again, evaluate_no_grad(fresh(kind, manual_knots(kind, spline), spline), t))


@pytest.mark.parametrize("trainable", [False, True])
@pytest.mark.parametrize("kind", KINDS)
def test_to_float32_after_float64_evaluation(kind, trainable):
    spline = make(kind, (2,), seed=90, trainable=trainable)
    if trainable:
        set_random_delta(spline, seed=91)
    t = query_times(spline, (), 15, seed=92)
    evaluate_no_grad(spline, t)  # fill the float64 caches
    knots64 = manual_knots(kind, spline) if trainable else knot_tensors(spline)
    spline.to(torch.float32)
    assert spline.dtype == F32
    t32 = t.to(F32)
    out = evaluate_no_grad(spline, t32)
    assert all(o.dtype == F32 for o in out)
    # A fresh float32 spline on the same knots (rounded the same way, up to the retraction in float32).
    expected = evaluate_no_grad(fresh(kind, knots64, spline, dtype=F32), t32)
    assert_all_close(out, expected, rtol=2e-4, atol=2e-4)
    # And the float64 result, to float32 accuracy.
    expected64 = evaluate_no_grad(fresh(kind, knots64, spline), t)
    assert_all_close([o.double() for o in out], expected64, rtol=1e-3, atol=1e-3)
    # Back to float64: the float64 result again (the caches do not hand back stale float32 tables).
    spline.to(torch.float64)
    out64 = evaluate_no_grad(spline, t)
    assert all(o.dtype == F64 for o in out64)
    assert_all_close(out64, expected64, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", list(GROUPS))
def test_inference_mode(kind):
    """torch.inference_mode() works like no_grad: for a trainable spline (whose retracted knots are
    inference tensors) and for a spline built inside inference mode."""
    spline = make(kind, (2,), seed=100, trainable=True)
    set_random_delta(spline, seed=101)
    t = query_times(spline, (), 9, seed=102)
    twin = make(kind, (2,), seed=100, trainable=True)  # the same spline, evaluated outside inference mode
    set_random_delta(twin, seed=101)
    with torch.inference_mode():  # first evaluation of ``spline``: nothing cached from outside
        got = outputs(spline.evaluate(t, 3))
    assert_all_close(got, evaluate_no_grad(twin, t))
    with torch.inference_mode():
        got = outputs(make(kind, (2,), seed=103).evaluate(t, 3))
    assert_all_close(got, evaluate_no_grad(make(kind, (2,), seed=103), t))
