"""ts.SplineLayer: knot tangents from a network → on-manifold knots → evaluated spline, with
gradients to the network through the analytic backward (checked against the product rule under
autograd, gradcheck and finite differences)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import torchspline as ts
from tests.conftest import KINDS, autograd_nodes, tangent_difference

DIMS = {"rd": 2, "so3": 3, "se3": 6, "so3xr3": 6, "se2": 3, "so2": 1}


def make_layer(kind, num_knots=7, order=4):
    return ts.SplineLayer(kind, num_knots, order=order, dt=0.3, t0=0.5, dim=DIMS[kind] if kind == "rd" else None)


def query_times(layer, m=11, seed=0):
    g = torch.Generator().manual_seed(seed)
    return layer.t0 + (layer.t_max - layer.t0) * torch.rand(m, generator=g, dtype=torch.float64)


def graph_node_names(tensor):
    """Names of every autograd node reachable from tensor.grad_fn."""
    return {type(n).__name__ for n in autograd_nodes(tensor.grad_fn)}


@pytest.mark.parametrize("kind", KINDS)
def test_knots_are_the_mapped_tangents(kind):
    layer = make_layer(kind)
    x = 0.4 * torch.randn(2, layer.num_knots, layer.tangent_dim, dtype=torch.float64)
    spline = layer.spline(x)
    expected = {
        "rd": lambda: x,
        "so3": lambda: ts.so3.exp(x),
        "se3": lambda: ts.se3.exp(x),
        "so3xr3": lambda: ts.se3.from_rotation_translation(ts.so3.exp(x[..., 3:]), x[..., :3]),
        "se2": lambda: ts.se2.exp(x),
        "so2": lambda: ts.so2.exp(x),
    }[kind]()
    torch.testing.assert_close(spline.knots, expected, rtol=0, atol=1e-14)
    assert (spline.order, spline.dt, spline.t0, spline.t_max) == (layer.order, layer.dt, layer.t0, layer.t_max)
    assert spline.delta is None if kind != "so3xr3" else spline.rotation.delta is None


@pytest.mark.parametrize("kind", KINDS)
def test_velocity_matches_finite_difference_of_value(kind):
    """The layer's velocity is the time derivative of its value (central differences on the manifold)."""
    layer = make_layer(kind)
    x = 0.4 * torch.randn(layer.num_knots, layer.tangent_dim, dtype=torch.float64)
    t = query_times(layer).clamp(layer.t0 + 1e-3, layer.t_max - 1e-3)
    h = 1e-5
    out = layer(x, t, derivatives=1)
    fd = tangent_difference(kind, layer(x, t - h, 0).value, layer(x, t + h, 0).value) / (2 * h)
    torch.testing.assert_close(out.velocity, fd, rtol=0, atol=1e-7)


@pytest.mark.parametrize("kind", KINDS)
def test_gradcheck_through_the_layer(kind):
    """gradcheck of value and velocity w.r.t. the tangents (Exp composed with the analytic Function)."""
    layer = make_layer(kind, num_knots=5)
    x = (0.4 * torch.randn(2, 5, layer.tangent_dim, dtype=torch.float64)).requires_grad_()
    t = query_times(layer, m=4)

    def outputs(tangents):
        out = layer(tangents, t, derivatives=1)
        return out.value, out.velocity

    assert torch.autograd.gradcheck(outputs, (x,), eps=1e-6, atol=1e-6)


class TinyNet(nn.Module):
    def __init__(self, inputs, layer):
        super().__init__()
        self.shape = (layer.num_knots, layer.tangent_dim)
        self.net = nn.Sequential(nn.Linear(inputs, 16), nn.Tanh(), nn.Linear(16, self.shape[0] * self.shape[1]))

    def forward(self, x):
        return 0.5 * self.net(x).unflatten(-1, self.shape)


def pose_velocity_loss(kind, out, target_value, target_velocity):
    """A loss on poses and velocities at the query times, like train.learn_layer's."""
    return tangent_difference(kind, out.value, target_value).square().mean() + (out.velocity - target_velocity).square().mean()


@pytest.mark.parametrize("kind", KINDS)
def test_gradient_flows_to_the_network_through_the_analytic_function(kind):
    torch.manual_seed(1)
    layer = make_layer(kind)
    net = TinyNet(5, layer).double()
    inputs = torch.randn(3, 5, dtype=torch.float64)
    t = torch.stack([query_times(layer, seed=s) for s in range(3)])  # per-trajectory times (B, M)
    with torch.no_grad():  # targets: another spline's motion
        target = layer(0.3 * torch.randn(3, layer.num_knots, layer.tangent_dim, dtype=torch.float64), t)
    out = layer(net(inputs), t, derivatives=1)
    assert "SplineEvaluateBackward" in graph_node_names(out.velocity)
    loss = pose_velocity_loss(kind, out, target.value, target.velocity)
    analytic = torch.autograd.grad(loss, list(net.parameters()))
    assert all(float(g.abs().max()) > 0 for g in analytic)

    # Oracle 1: the product rule under plain autograd (an independent route to the same outputs).
    spline = layer.spline(net(inputs))
    product = spline.evaluate(t.clamp(layer.t0, layer.t_max), 1, method="product")
    assert "SplineEvaluateBackward" not in graph_node_names(product.velocity)
    reference = torch.autograd.grad(pose_velocity_loss(kind, product, target.value, target.velocity), list(net.parameters()))
    for a, r in zip(analytic, reference):
        torch.testing.assert_close(a, r, rtol=1e-9, atol=1e-12)

    # Oracle 2: a central finite difference along a random direction in parameter space.
    params = list(net.parameters())
    direction = [torch.randn_like(p) for p in params]

    def loss_at(scale):
        with torch.no_grad():
            for p, d in zip(params, direction):
                p.add_(scale * d)
            value = pose_velocity_loss(kind, layer(net(inputs), t, 1), target.value, target.velocity)
            for p, d in zip(params, direction):
                p.sub_(scale * d)
        return float(value)

    h = 1e-6
    fd = (loss_at(h) - loss_at(-h)) / (2 * h)
    directional = sum(float((g * d).sum()) for g, d in zip(analytic, direction))
    assert abs(fd - directional) <= 1e-6 * max(1.0, abs(directional))


def test_float32_training_step_reduces_the_loss():
    """A few Adam steps in float32 through the layer (the dtype a network trains in)."""
    torch.manual_seed(0)
    layer = make_layer("so3xr3")
    net = TinyNet(5, layer)
    inputs = torch.randn(16, 5)
    t = query_times(layer).float()
    with torch.no_grad():
        target = layer(0.3 * torch.randn(16, layer.num_knots, 6), t)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(30):
        out = layer(net(inputs), t)
        assert out.value.dtype == torch.float32
        loss = pose_velocity_loss("so3xr3", out, target.value, target.velocity)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0]


@pytest.mark.parametrize(
    "args, kwargs, error, match",
    [
        (("sim3", 6), {}, ValueError, "group must be one of"),
        (("rd", 6), {}, ValueError, "needs dim"),
        (("so3", 3), {"order": 4}, ValueError, "num_knots must be an int ≥ order"),
        (("so3", 6), {"order": 1}, ValueError, "order"),
        (("so3", 6), {"dt": 0.0}, ValueError, "dt"),
    ],
)
def test_construction_errors(args, kwargs, error, match):
    with pytest.raises(error, match=match):
        ts.SplineLayer(*args, **kwargs)


def test_input_errors():
    layer = ts.SplineLayer("se3", 6, order=4, dt=0.5)
    t = torch.tensor([0.1, 0.2])
    with pytest.raises(ValueError, match=r"tangents must have shape \(\*B, 6, 6\)"):
        layer(torch.zeros(2, 6, 3), t)
    with pytest.raises(ValueError, match=r"tangents must have shape"):
        layer(torch.zeros(6), t)
    with pytest.raises(TypeError, match="float32 or float64"):
        layer(torch.zeros(6, 6, dtype=torch.long), t)
    bad = torch.zeros(6, 6)
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        layer(bad, t)
    with pytest.raises(ValueError, match=r"query times must lie in \[t0, t_max\]"):
        layer(torch.zeros(6, 6), torch.tensor([layer.t_max + 1.0]))
