"""The analytic backward (one autograd.Function per evaluation): gradcheck, gradgradcheck, the
graph, equality with autograd through the recursive forward, and gradients through a network."""

import pytest
import torch
from torch.autograd import gradcheck, gradgradcheck

import torchspline as ts

from ..conftest import KINDS, LIE_KINDS, SPLINE_CLASSES, autograd_nodes, random_walk_knots
from .gradient_helpers import TANGENT, knot_configuration, perturbed_knots, spline_from, tangent_cotangent

F64 = torch.float64
NAMES = ("value", "velocity", "acceleration", "jerk")


def _outputs(out, derivatives):
    return tuple(getattr(out, n) for n in NAMES[: derivatives + 1])


def _times(spline, where):
    """Query times at u = 0 (segment starts, incl. t0), u → 1 (1e-6 before segment ends, incl. ~t_max)
    or strictly inside segments."""
    segments = spline.num_knots - spline.order + 1
    i = torch.arange(segments, dtype=F64)
    u = {"u0": 0.0, "u1": 1 - 1e-6, "inside": 0.37}[where]
    return spline.t0 + (i + u) * spline.dt


CONFIGS = ("random", "identity", "near_pi")


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k", [2, 3, 4, 5, 6])
@pytest.mark.parametrize("config", CONFIGS)
def test_gradcheck_wrt_knots(kind, k, config):
    """value, velocity, acceleration w.r.t. knots parameterized as Exp(δ) X̄, at u = 0 and u → 1.

    Full Jacobian comparison for k = 4 in one configuration per kind (cycling through the three over
    the kinds, so each configuration gets full comparisons); fast mode (a random projection vᵀJu,
    which any wrong gradient fails with probability 1) for the rest to keep the suite quick."""
    full = k == 4 and config == CONFIGS[KINDS.index(kind) % len(CONFIGS)]
    base = knot_configuration(kind, k + 1, config, seed=k)
    spline = spline_from(kind, base, k)
    t = torch.cat((_times(spline, "u0"), _times(spline, "u1")))
    delta = torch.zeros(k + 1, TANGENT[kind], dtype=F64, requires_grad=True)

    def f(delta):
        return _outputs(spline_from(kind, perturbed_knots(kind, base, delta), k).evaluate(t, 2), 2)

    assert gradcheck(f, (delta,), atol=1e-6, fast_mode=not full)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k", [2, 3, 4, 5, 6])
def test_gradcheck_wrt_times(kind, k):
    """value .. jerk w.r.t. t inside segments (dX/dt = X ξ^ and its derivatives)."""
    spline = spline_from(kind, knot_configuration(kind, k + 2, "random", seed=10 + k), k)
    t = _times(spline, "inside").requires_grad_(True)
    assert gradcheck(lambda t: _outputs(spline.evaluate(t, 3), 3), (t,), atol=1e-6, fast_mode=k != 4)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k", [2, 4, 6])
def test_gradcheck_jerk_wrt_knots_and_times(kind, k):
    base = knot_configuration(kind, k + 1, "random", seed=20 + k)
    spline = spline_from(kind, base, k)
    t = _times(spline, "inside").requires_grad_(True)
    delta = (0.1 * torch.randn(k + 1, TANGENT[kind], generator=torch.Generator().manual_seed(k), dtype=F64)).requires_grad_(True)

    def f(delta, t):
        return _outputs(spline_from(kind, perturbed_knots(kind, base, delta), k).evaluate(t, 3), 3)

    assert gradcheck(f, (delta, t), atol=1e-6, fast_mode=k != 4)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k", [2, 4])
def test_gradgradcheck(kind, k):
    """Double backward: the backward is built from differentiable ops on recomputed intermediates."""
    base = knot_configuration(kind, k + 1, "random", seed=30 + k)
    spline = spline_from(kind, base, k)
    t = _times(spline, "inside")[:2].requires_grad_(True)
    delta = (0.1 * torch.randn(k + 1, TANGENT[kind], generator=torch.Generator().manual_seed(k), dtype=F64)).requires_grad_(True)

    def f(delta, t):
        return _outputs(spline_from(kind, perturbed_knots(kind, base, delta), k).evaluate(t, 3), 3)

    assert gradgradcheck(f, (delta, t), atol=1e-6, fast_mode=(kind, k) != ("so3", 4))


@pytest.mark.parametrize("kind", ["so3", "se3", "se2", "so2"])
def test_gradcheck_through_a_network(kind):
    """A small MLP maps a feature vector to knot tangents, Exp maps them onto the group, and the
    spline turns them into poses; gradients w.r.t. the network weights are exact."""
    g = torch.Generator().manual_seed(7)
    N, D, k = 5, TANGENT[kind], 4
    z = torch.randn(3, dtype=F64, generator=g)
    W1 = (0.5 * torch.randn(3, 4, dtype=F64, generator=g)).requires_grad_(True)
    W2 = (0.5 * torch.randn(4, N * D, dtype=F64, generator=g)).requires_grad_(True)
    exp = {"so3": ts.so3.exp, "se3": ts.se3.exp, "se2": ts.se2.exp, "so2": ts.so2.exp}[kind]
    t = torch.tensor([0.31, 1.05, 1.63], dtype=F64)

    def f(W1, W2):
        knots = exp((torch.tanh(z @ W1) @ W2).reshape(N, D))
        return _outputs(SPLINE_CLASSES[kind](knots, order=k, dt=0.7, t0=0.3, trainable=False).evaluate(t, 2), 2)

    assert gradcheck(f, (W1, W2), atol=1e-6)


def _grads(kind, knots, t, derivatives, backward, order):
    """Gradients of a random linear loss of value..derivatives w.r.t. t and the knots; returns
    ([∂t, left-tangent cotangents of the knots], raw knot gradients, the knot leaves)."""
    knots = [x.detach().clone().requires_grad_(True) for x in knots]
    t = t.detach().clone().requires_grad_(True)
    spline = SPLINE_CLASSES[kind](*knots, order=order, dt=0.7, t0=0.3, trainable=False)
    out = _outputs(spline.evaluate(t, derivatives, backward=backward), derivatives)
    g = torch.Generator().manual_seed(0)
    loss = sum((torch.randn(o.shape, generator=g, dtype=F64).to(o.dtype) * o).sum() for o in out)
    grads = torch.autograd.grad(loss, [t, *knots])
    return [grads[0]] + [tangent_cotangent(kind, X.detach(), G) for X, G in zip(knots, grads[1:])], grads[1:], knots


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("k", [2, 3, 4, 5, 6])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_analytic_backward_equals_autograd(kind, k, dtype):
    """Analytic VJP == autograd through the recursive forward, for knots and t, value..jerk, with a
    batch of 2 and per-trajectory times; float32 to 2e-5 relative, float64 to 1e-12."""
    knots = [x.to(dtype) for x in random_walk_knots(kind, k + 3, (2,), step=1.0)]
    spline = SPLINE_CLASSES[kind](*knots, order=k, dt=0.7, t0=0.3, trainable=False)
    t = spline.t0 + torch.rand(2, 11, generator=torch.Generator().manual_seed(k), dtype=F64).to(dtype) * (
        spline.t_max - spline.t0
    )
    analytic, raw, _ = _grads(kind, knots, t, 3, "analytic", k)
    reference, _, _ = _grads(kind, knots, t, 3, "autograd", k)
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    for a, b in zip(analytic, reference):
        assert a.dtype == dtype
        scale = 1 + b.abs().max()
        assert (a - b).abs().max() <= tol * scale, (float((a - b).abs().max()), float(scale))


@pytest.mark.parametrize("kind", LIE_KINDS)
def test_knot_gradient_is_tangential(kind):
    """The matrix gradient is the tangential one: G = ½ g^ R (SO3), [[½(g_ω - p×g_v)^ R, g_v], [0, 0]] (SE3),
    and the planar analogues of ts.se2 / ts.so2."""
    knots = random_walk_knots(kind, 7, (), step=1.0)
    t = torch.linspace(0.3, 0.3 + 4 * 0.7, 9, dtype=F64)
    cot, raw, leaves = _grads(kind, knots, t, 2, "analytic", 4)
    for X, G, g in zip(leaves, raw, cot[1:]):
        X = X.detach()
        if kind in ("se2", "so2"):
            expected = getattr(ts, kind).tangential_matrix_gradient(X, g)
        elif X.shape[-1] == 3 and X.shape[-2] == 3:
            expected = ts.so3.tangential_matrix_gradient(X, g)
        elif X.shape[-1] == 4:
            expected = ts.se3.tangential_matrix_gradient(X, g)
        else:
            expected = G
        assert torch.allclose(G, expected, atol=1e-14)
    if kind != "so3xr3":
        # and it differs from autograd's raw matrix gradient (which has normal components)
        _, raw_autograd, _ = _grads(kind, knots, t, 2, "autograd", 4)
        assert (raw_autograd[0] - raw[0]).abs().max() > 1e-3


@pytest.mark.parametrize("kind", KINDS)
def test_graph_is_one_function_node(kind):
    """With leaf knots and times, the graph of every output is SplineEvaluate + AccumulateGrad nodes."""
    knots = [x.clone().requires_grad_(True) for x in random_walk_knots(kind, 7, (2,))]
    spline = SPLINE_CLASSES[kind](*knots, order=4, dt=0.5, trainable=False)
    t = torch.linspace(0.0, spline.t_max, 13, dtype=F64, requires_grad=True)
    out = spline.evaluate(t, 3)
    nodes = autograd_nodes(out.value.grad_fn)
    names = sorted(type(n).__name__ for n in nodes)
    assert names == ["AccumulateGrad"] * (len(knots) + 1) + ["SplineEvaluateBackward"], names
    assert out.velocity.grad_fn is out.value.grad_fn and out.jerk.grad_fn is out.value.grad_fn
    # the autograd baseline records every op of the recursion instead
    reference = spline.evaluate(t, 3, backward="autograd")
    assert len(autograd_nodes(reference.value.grad_fn) | autograd_nodes(reference.acceleration.grad_fn)) > 20


def test_trainable_spline_graph_has_the_function_on_the_path():
    spline = ts.SO3Spline(random_walk_knots("so3", 7)[0], order=4, dt=0.5)
    out = spline.evaluate(torch.linspace(0.0, spline.t_max, 5, dtype=F64), 2)
    assert type(out.velocity.grad_fn).__name__ == "SplineEvaluateBackward"
    out.velocity.square().sum().backward()
    assert spline.delta.grad is not None and spline.delta.grad.abs().max() > 0


def test_no_graph_without_grad():
    spline = ts.SE3Spline(random_walk_knots("se3", 7)[0], order=4)
    t = torch.linspace(0.0, spline.t_max, 5, dtype=F64)
    with torch.no_grad():
        out = spline.evaluate(t, 2)
    assert out.value.grad_fn is None
    assert torch.equal(out.velocity, spline.evaluate(t, 2).velocity.detach())


def test_unused_outputs_cost_nothing_and_are_none_safe():
    """Only some outputs in the loss: the other cotangents are None inside backward."""
    knots = random_walk_knots("so3", 7)[0].requires_grad_(True)
    spline = ts.SO3Spline(knots, order=5, dt=0.5, trainable=False)
    t = torch.linspace(0.1, spline.t_max - 0.1, 7, dtype=F64)
    (g_analytic,) = torch.autograd.grad(spline.evaluate(t, 3).acceleration.sum(), knots)
    (g_autograd,) = torch.autograd.grad(spline.evaluate(t, 3, backward="autograd").acceleration.sum(), knots)
    assert torch.allclose(
        ts.so3.left_tangent_gradient(knots.detach(), g_analytic),
        ts.so3.left_tangent_gradient(knots.detach(), g_autograd),
        atol=1e-12,
    )
