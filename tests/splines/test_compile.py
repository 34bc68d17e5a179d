"""torch.compile(fullgraph=True) through models that contain splines, against eager (float64, 1e-12).

Every kind inside a :class:`~torchspline.SplineLayer` after a small network (one model, one
compilation), and trainable spline modules: the loss and every parameter's gradient. The graphs are traced with the ``aot_eager``
backend — dynamo and AOTAutograd trace forward and backward through the operators' fake
implementations, exactly the graphs inductor would compile — without inductor's C++ code generation
(tens of seconds per graph on 2 cores; ``bash run.sh bench-learning --compile`` times inductor).
On the native backend only: there the operators enter the graphs; on the torch backend the kernels
trace as plain torch ops (checked by hand, ~14 s more per graph; not worth the suite's time).
"""

from __future__ import annotations

import pytest
import torch

import torchspline as ts

F64 = torch.float64
KINDS = ("so3", "se3", "so3xr3", "rd", "se2", "so2")


@pytest.fixture(autouse=True)
def _fresh_dynamo():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


class _Model(torch.nn.Module):
    """A network → knot tangents → one SplineLayer per kind (all in one graph, one compilation)."""

    def __init__(self, kinds=KINDS, num_knots: int = 8) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.layers = torch.nn.ModuleList(ts.SplineLayer(k, num_knots=num_knots, order=4, dt=0.2, t0=-0.1, dim=3) for k in kinds)
        self.widths = [layer.tangent_dim for layer in self.layers]
        self.net = torch.nn.Linear(5, num_knots * sum(self.widths), dtype=F64)
        self.num_knots = num_knots

    @property
    def grid(self):
        return self.layers[0]

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        tangents = 0.3 * self.net(x).view(x.shape[0], self.num_knots, sum(self.widths))
        loss = x.new_zeros(())
        for layer, part in zip(self.layers, tangents.split(self.widths, dim=-1)):
            out = layer(part, t, derivatives=2)
            loss = loss + out.value.square().sum() + (out.velocity * out.acceleration).sum() + out.acceleration.square().sum()
        return loss


def _loss_and_grads(model, *inputs):
    for p in model.parameters():
        p.grad = None
    loss = model(*inputs)
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in model.parameters()]


def _assert_compiled_equals_eager(model, *inputs, calls=1):
    expected_loss, expected_grads = _loss_and_grads(model, *inputs)
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    for _ in range(calls):  # a second call runs the cached graphs
        loss, grads = _loss_and_grads(compiled, *inputs)
        torch.testing.assert_close(loss, expected_loss, rtol=1e-12, atol=1e-12)
        for got, want in zip(grads, expected_grads):
            torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def _times(grid, shape, seed):
    g = torch.Generator().manual_seed(seed)
    return grid.t0 + torch.rand(shape, generator=g, dtype=F64) * (grid.t_max - grid.t0)


@pytest.mark.one_backend
def test_a_model_with_spline_layers_of_every_kind_compiles_with_fullgraph():
    model = _Model()
    x = torch.randn(3, 5, generator=torch.Generator().manual_seed(1), dtype=F64)
    _assert_compiled_equals_eager(model, x, _times(model.grid, (3, 7), 2), calls=2)


@pytest.mark.one_backend
def test_trainable_spline_modules_compile_with_fullgraph():
    from tests.conftest import random_spline

    splines = [random_spline(kind, order=4, num_knots=8, trainable=True, seed=4 + i) for i, kind in enumerate(("se3", "so3xr3"))]
    with torch.no_grad():  # a pending step, so that the retraction is part of the graph
        for p in (p for s in splines for p in s.parameters()):
            p.normal_(0.0, 0.05, generator=torch.Generator().manual_seed(6))
    t = torch.linspace(splines[0].t0, min(s.t_max for s in splines), 11, dtype=F64)

    class Both(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.splines = torch.nn.ModuleList(splines)

        def forward(self, tt):
            loss = tt.new_zeros(())
            for spline in self.splines:
                out = spline(tt, 2)
                loss = loss + out.value.sum() + out.velocity.square().sum() + (out.acceleration * out.velocity).sum()
            return loss

    _assert_compiled_equals_eager(Both(), t)


@pytest.mark.one_backend
@pytest.mark.skipif(not ts.native_available(), reason="the time check in compiled code is the native locate operator's")
def test_compiled_code_still_rejects_times_outside_the_range():
    """The knot and tangent value checks are skipped while torch.compile traces (data-dependent
    control flow); the time check is part of the native locate operator, so it runs in compiled
    code too (on the torch backend compiled code skips it, as under ts.unchecked())."""
    model = _Model(("so3",))
    x = torch.randn(1, 5, dtype=F64)
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    compiled(x, torch.full((1, 3), model.grid.t_max, dtype=F64))
    outside = torch.full((1, 3), model.grid.t_max + 1.0, dtype=F64)
    for fn in (model, compiled):
        with pytest.raises(ValueError, match=r"query times must lie in \[t0, t_max\]"):
            fn(x, outside)
