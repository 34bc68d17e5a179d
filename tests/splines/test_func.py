"""torch.func through spline.evaluate (the analytic Function), on both kernel backends.

Oracle: plain autograd through the product rule (``method="product"``), which shares no code with
the recursion, its analytic backward or the Function's vmap rules.
"""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call, grad, jacrev, vmap

import torchspline as ts
from tests.conftest import random_spline

F64 = torch.float64
KINDS = ("so3", "se3", "so3xr3", "rd", "se2")


def _times(spline, shape, seed):
    g = torch.Generator().manual_seed(seed)
    return spline.t0 + torch.rand(shape, generator=g, dtype=F64) * (spline.t_max - spline.t0)


def _params(spline):
    return {name: p.detach().clone() for name, p in spline.named_parameters()}


def _loss(spline, params, t, method="recursive"):
    out = functional_call(spline, params, (t, 2), {"method": method})
    return (out.velocity**2).sum() + (out.acceleration * out.velocity).sum() + out.value.sum()


@pytest.mark.parametrize("kind", KINDS)
def test_grad_and_per_sample_gradients(kind):
    spline = random_spline(kind, order=4, num_knots=8, trainable=True, seed=1)
    params = _params(spline)
    t = _times(spline, (12,), 2)
    got = grad(lambda p: _loss(spline, p, t))(params)
    expected = torch.autograd.grad(_loss(spline, dict(spline.named_parameters()), t, "product"), list(spline.parameters()))
    for name, e in zip(params, expected):
        torch.testing.assert_close(got[name], e, rtol=1e-10, atol=1e-10)
    # Per-sample gradients: one sample = one batch of query times.
    samples = _times(spline, (4, 12), 3)
    per_sample = vmap(grad(lambda p, tt: _loss(spline, p, tt)), in_dims=(None, 0))(params, samples)
    for i in range(samples.shape[0]):
        loss = _loss(spline, dict(spline.named_parameters()), samples[i], "product")
        for name, e in zip(params, torch.autograd.grad(loss, list(spline.parameters()))):
            torch.testing.assert_close(per_sample[name][i], e, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("kind", KINDS)
def test_jacrev_in_the_times(kind):
    spline = random_spline(kind, order=4, num_knots=8, seed=4)
    t = _times(spline, (5,), 5)
    got = jacrev(lambda tt: spline.evaluate(tt, 2).acceleration)(t)
    expected = torch.autograd.functional.jacobian(lambda tt: spline.evaluate(tt, 2, method="product").acceleration, t)
    torch.testing.assert_close(got, expected, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_vmap_over_knot_steps_and_over_times(kind):
    spline = random_spline(kind, order=4, num_knots=8, trainable=True, seed=6)
    params = _params(spline)
    t = _times(spline, (9,), 7)
    g = torch.Generator().manual_seed(8)
    steps = {name: 0.05 * torch.randn(3, *p.shape, generator=g, dtype=F64) for name, p in params.items()}

    def velocity(p, tt):
        return functional_call(spline, p, (tt, 2)).velocity

    got = vmap(velocity, in_dims=(0, None))(steps, t)
    for i in range(3):
        expected = functional_call(spline, {n: s[i] for n, s in steps.items()}, (t, 2), {"method": "product"}).velocity
        torch.testing.assert_close(got[i], expected.detach(), rtol=1e-10, atol=1e-10)
    batched_times = _times(spline, (3, 9), 9)
    got = vmap(velocity, in_dims=(None, 0))(params, batched_times)
    for i in range(3):
        expected = functional_call(spline, params, (batched_times[i], 2), {"method": "product"}).velocity
        torch.testing.assert_close(got[i], expected.detach(), rtol=1e-10, atol=1e-10)


def test_forward_mode_raises_a_clear_error_and_works_through_autograd_ops():
    spline = random_spline("so3", order=4, num_knots=8, seed=10)
    t = _times(spline, (4,), 11)
    tangent = torch.ones_like(t)
    with pytest.raises(NotImplementedError, match="backward='autograd'"):
        torch.func.jvp(lambda tt: spline.evaluate(tt, 1).velocity, (t,), (tangent,))
    _, jvp = torch.func.jvp(lambda tt: spline.evaluate(tt, 1, backward="autograd").velocity, (t,), (tangent,))
    expected = torch.autograd.functional.jvp(lambda tt: spline.evaluate(tt, 1, method="product").velocity, t, tangent)[1]
    torch.testing.assert_close(jvp, expected, rtol=1e-9, atol=1e-9)


def test_out_of_range_times_raise_inside_transforms():
    spline = random_spline("so3", order=4, num_knots=8, seed=12)
    bad = torch.stack([_times(spline, (4,), 13), torch.full((4,), spline.t_max + 5.0, dtype=F64)])
    with pytest.raises(ValueError, match="query times must lie in"):
        vmap(lambda tt: spline.evaluate(tt, 1).velocity)(bad)


def _knots_from_tangents(kind, x):
    """Knots made from unconstrained tangents x (N, D) through the group's exponential, the way a
    network's output becomes knots (value checks on: the splines are built inside the transform)."""
    import torchspline as ts

    if kind == "rd":
        return (x,)
    if kind == "so3xr3":
        return ts.so3.exp(x[..., 3:]), x[..., :3]
    return ({"so3": ts.so3.exp, "se3": ts.se3.exp, "se2": ts.se2.exp}[kind](x),)


@pytest.mark.parametrize("kind", KINDS)
def test_per_sample_gradients_through_a_spline_built_in_the_function(kind):
    """vmap(grad(f)) where f builds the spline from its input, as a per-sample-gradient loop is
    written: the knots' value checks do not run on the vmapped tensors (they would be data-dependent
    control flow); each sample's gradient is the product rule's through plain autograd."""
    from tests.conftest import make_spline

    width = {"rd": 3, "so3": 3, "se3": 6, "so3xr3": 6, "se2": 3}[kind]
    g = torch.Generator().manual_seed(14)
    tangents = 0.3 * torch.randn(4, 8, width, generator=g, dtype=F64)
    t = torch.linspace(0.0, 0.9, 11, dtype=F64)

    def loss(x, method="recursive"):
        spline = make_spline(kind, *_knots_from_tangents(kind, x), order=4, dt=0.18)
        out = spline.evaluate(t, 2, method=method)
        return (out.velocity**2).sum() + (out.acceleration * out.velocity).sum()

    per_sample = vmap(grad(loss))(tangents)
    for i in range(tangents.shape[0]):
        x = tangents[i].clone().requires_grad_(True)
        (expected,) = torch.autograd.grad(loss(x, "product"), x)
        torch.testing.assert_close(per_sample[i], expected, rtol=1e-9, atol=1e-9)


LAYER_KINDS = KINDS + ("so2",)


def _layer_and_oracle(kind):
    """A SplineLayer and the same curve from plain autograd ops (Exp, then the product rule)."""
    layer = ts.SplineLayer(kind, num_knots=8, order=4, dt=0.18, t0=-0.05, dim=3)
    t = torch.linspace(layer.t0, layer.t_max, 11, dtype=F64)

    def oracle(x):
        spline = layer.kind.make_spline(layer.kind.from_tangents(x), order=4, dt=layer.dt, t0=layer.t0, trainable=False)
        return spline.evaluate(t, 2, method="product")

    return layer, t, oracle


def _layer_loss(out):
    return (out.velocity**2).sum() + (out.acceleration * out.velocity).sum() + out.value.sum()


@pytest.mark.parametrize("kind", LAYER_KINDS)
def test_grad_vjp_jacrev_and_vmap_through_a_spline_layer(kind):
    """The transforms through SplineLayer (Exp of the tangents, then the analytic Function), for
    every kind, against plain autograd through Exp and the product rule."""
    from torch.func import vjp

    layer, t, oracle = _layer_and_oracle(kind)
    g = torch.Generator().manual_seed(21)
    x = 0.3 * torch.randn(3, 8, layer.tangent_dim, generator=g, dtype=F64)
    leaf = x.clone().requires_grad_(True)
    (expected,) = torch.autograd.grad(_layer_loss(oracle(leaf)), leaf)
    torch.testing.assert_close(grad(lambda y: _layer_loss(layer(y, t, 2)))(x), expected, rtol=1e-9, atol=1e-9)

    cotangent = torch.randn(3, t.shape[0], layer.tangent_dim, generator=g, dtype=F64)
    _, pullback = vjp(lambda y: layer(y, t, 2).acceleration, x)
    (expected,) = torch.autograd.grad(oracle(leaf).acceleration, leaf, cotangent)
    torch.testing.assert_close(pullback(cotangent)[0], expected, rtol=1e-9, atol=1e-9)

    jacobian = jacrev(lambda y: layer(y, t, 1).velocity)(x[:1])
    expected = torch.autograd.functional.jacobian(lambda y: oracle(y).velocity, x[:1])
    torch.testing.assert_close(jacobian, expected, rtol=1e-9, atol=1e-9)

    per_sample = vmap(grad(lambda y: _layer_loss(layer(y[None], t, 2))))(x)
    for i in range(x.shape[0]):
        sample = x[i : i + 1].clone().requires_grad_(True)
        (expected,) = torch.autograd.grad(_layer_loss(oracle(sample)), sample)
        torch.testing.assert_close(per_sample[i], expected[0], rtol=1e-9, atol=1e-9)
