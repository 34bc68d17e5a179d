"""The native C++ kernels (ts.set_kernels("native")) against the torch kernels and independent oracles.

The other spline suites run on both backends through the ``kernels`` fixture (tests/conftest.py);
this module checks what is particular to the native operators: agreement with the torch kernels to
rounding for every kind, order 2–7, derivative count and batch layout (including the two ways the
backward accumulates the knot gradients), float32 to its stated accuracy, gradcheck, the operators'
own schema / fake-tensor checks (torch.library.opcheck), torch.compile tracing, bad input raising
instead of crashing, and what happens when the extension is missing.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch

import torchspline as ts
from tests.conftest import KINDS, ORDERS, make_spline, random_spline
from torchspline.splines import _native

pytestmark = pytest.mark.skipif(not ts.native_available(), reason="the native extension is not built")

F32, F64 = torch.float32, torch.float64
FLOAT32_BOUNDS = (1.5e-6, 3e-6, 1e-5, 3e-5)  # value, velocity, acceleration, jerk (docs/numerics.md)


def _outputs(out, R):
    return [out.value, out.velocity, out.acceleration, out.jerk][: R + 1]


def _evaluate_with_grads(spline, t, R, seed=7):
    """Outputs, ∂L/∂(parameters), ∂L/∂t and the Jacobian blocks for a random linear loss L."""
    t = t.detach().clone().requires_grad_(True)
    outs = _outputs(spline.evaluate(t, R), R)
    g = torch.Generator().manual_seed(seed)
    loss = sum((torch.randn(o.shape, generator=g, dtype=F64).to(o.dtype) * o).sum() for o in outs)
    grads = torch.autograd.grad(loss, [*spline.parameters(), t])
    jac = spline.jacobians(t.detach(), min(R, 2))
    blocks = [jac.value, jac.velocity, jac.acceleration][: min(R, 2) + 1]
    return [o.detach() for o in outs], list(grads), blocks


def _on(backend, fn, *args):
    previous = ts.get_kernels()
    ts.set_kernels(backend)
    try:
        return fn(*args)
    finally:
        ts.set_kernels(previous)


def _relative(a, b):
    return float((a - b).abs().max() / (1.0 + b.abs().max()))


def _times(spline, shape, seed=3):
    g = torch.Generator().manual_seed(seed)
    return (spline.t0 + torch.rand(shape, generator=g, dtype=F64) * (spline.t_max - spline.t0)).to(spline.dtype)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("order", ORDERS)
def test_native_equals_torch_for_every_kind_order_and_derivative(kind, order):
    """Values, gradients (knots and times) and Jacobian blocks agree to 1e-12 relative in float64."""
    for R in range(4):
        spline = random_spline(kind, order=order, num_knots=order + 4, batch=(2,), trainable=True, seed=order)
        t = _times(spline, (40,))
        native = _on("native", _evaluate_with_grads, spline, t, R)
        reference = _on("torch", _evaluate_with_grads, spline, t, R)
        for part_native, part_reference in zip(native, reference):
            for a, b in zip(part_native, part_reference):
                assert a.shape == b.shape
                assert _relative(a, b) <= 1e-12, (kind, order, R)


@pytest.mark.parametrize(
    "knot_batch, time_shape",
    [
        ((), (30,)),  # one trajectory
        ((3,), (30,)),  # shared times
        ((3,), (3, 30)),  # per-trajectory times
        ((3, 1), (1, 4, 30)),  # broadcast between the knots' and the times' batch
        ((), (2, 30)),  # times batched, knots shared
        ((40,), (40, 8)),  # many trajectories: the backward accumulates per trajectory
        ((2,), (3000,)),  # many queries on few trajectories: one accumulator per thread
    ],
)
@pytest.mark.parametrize("kind", ["so3", "se3", "rd", "so3xr3"])
def test_native_batch_layouts(kind, knot_batch, time_shape):
    spline = random_spline(kind, order=4, num_knots=12, batch=knot_batch, trainable=True, seed=5)
    t = _times(spline, time_shape)
    native = _on("native", _evaluate_with_grads, spline, t, 2)
    reference = _on("torch", _evaluate_with_grads, spline, t, 2)
    for part_native, part_reference in zip(native, reference):
        for a, b in zip(part_native, part_reference):
            assert a.shape == b.shape
            assert _relative(a, b) <= 1e-12


@pytest.mark.parametrize("kind", KINDS)
def test_native_float32_within_the_stated_bounds(kind):
    """float32 native outputs against the float64 evaluation: within the library's float32 bounds."""
    spline64 = random_spline(kind, order=4, num_knots=10, batch=(2,), seed=2)
    spline32 = random_spline(kind, order=4, num_knots=10, batch=(2,), seed=2, dtype=F32)
    t = _times(spline64, (200,))

    def outs(spline, tt):
        with torch.no_grad():
            return _outputs(spline.evaluate(tt, 3), 3)

    exact = _on("torch", outs, spline64, t)
    native = _on("native", outs, spline32, t.float())
    for r, (a, b, bound) in enumerate(zip(native, exact, FLOAT32_BOUNDS)):
        error = float(((a.double() - b).abs() / (1 + b.abs())).max())
        assert error <= bound, (kind, r, error)


@pytest.mark.parametrize("kind", KINDS)
def test_native_gradcheck(kind):
    """Analytic backward of the native kernels against finite differences, w.r.t. knot perturbations
    (X <- Exp(δ) X on groups, p + δ in R^d) and the query times."""
    base = random_spline(kind, order=4, num_knots=7, seed=4)
    knots0 = base.knot_tensors()

    def perturb(x, delta):
        if x.shape[-1] != x.shape[-2] or kind == "rd":
            return x + delta
        return (ts.so3.exp(delta) if kind == "so3xr3" else base.kind.from_tangents(delta)) @ x

    def fn(*inputs):
        *deltas, times = inputs
        knots = [perturb(x, d) for x, d in zip(knots0, deltas)]
        spline = make_spline(kind, *knots, order=4, dt=base.dt, t0=base.t0)
        return tuple(_outputs(spline.evaluate(times, 3), 3))

    g = torch.Generator().manual_seed(0)
    if kind == "so3xr3":  # (rotation tangents, position steps)
        deltas = [0.1 * torch.randn(7, 3, generator=g, dtype=F64) for _ in range(2)]
    else:
        deltas = [0.1 * torch.randn(7, base.tangent_dim, generator=g, dtype=F64)]
    inputs = [d.requires_grad_(True) for d in deltas] + [_times(base, (6,)).requires_grad_(True)]
    assert _on("native", torch.autograd.gradcheck, fn, tuple(inputs))


def _op_inputs(dtype=F64, order=4, R=2):
    spline = random_spline("se3", order=order, num_knots=9, batch=(2,), dtype=dtype, seed=1)
    tables = _on("native", spline.kernel.prepare, spline.knot_tensors())
    kernel = _on("native", lambda: spline.kernel)
    t = _times(spline, (2, 11))
    start = spline.segment_start(t)
    u = spline.normalized_time(t, start)
    coefficients = ts.basis.coefficient_stack(order, R + 1, cumulative=True, dtype=dtype, device="cpu")
    K = kernel._pullback(tables)
    return spline, tables, start.contiguous(), u.contiguous(), coefficients, K


def test_opcheck_of_the_operators():
    """Schema, fake (meta) implementations and dispatch of every operator (torch.library.opcheck)."""
    _, tables, start, u, coefficients, K = _op_inputs()
    empty = torch.empty(0, dtype=torch.long)
    group, X, d = 1, tables["flat"], tables["d"]
    g_value = torch.randn(2, 11, 4, 4, dtype=F64)
    g_vel = torch.randn(2, 11, 6, dtype=F64)
    torch.library.opcheck(torch.ops.torchspline.lie_forward, (group, X, d, start, u, coefficients, 2, 2, empty, empty))
    torch.library.opcheck(
        torch.ops.torchspline.lie_backward,
        (group, X, d, start, u, coefficients, 1, g_value, g_vel, None, None, True, True, 2, empty, empty),
    )
    torch.library.opcheck(torch.ops.torchspline.lie_jacobians, (group, X, d, K, start, u, coefficients, 2, 2, empty, empty))
    P = torch.randn(2, 9, 3, dtype=F64)
    blend = ts.basis.coefficient_stack(4, 3, cumulative=False, dtype=F64, device="cpu")
    torch.library.opcheck(torch.ops.torchspline.rd_forward, (P, start, u, blend, 2, 2, empty, empty))
    grads = [torch.randn(2, 11, 3, dtype=F64), None, torch.randn(2, 11, 3, dtype=F64)]
    torch.library.opcheck(torch.ops.torchspline.rd_backward, (P, start, u, blend, 2, grads, True, True, 2, empty, empty))


def test_torch_compile_traces_the_operator_without_graph_breaks():
    _, tables, start, u, coefficients, _ = _op_inputs()
    empty = torch.empty(0, dtype=torch.long)

    def f(X, d, start, u):
        value, velocity, acceleration = torch.ops.torchspline.lie_forward(1, X, d, start, u, coefficients, 2, 2, empty, empty)
        return value.sum() + (velocity * acceleration).sum()

    compiled = torch.compile(f, fullgraph=True, backend="eager")  # graph capture only: no C++ build
    expected = f(tables["flat"], tables["d"], start, u)
    torch.testing.assert_close(compiled(tables["flat"], tables["d"], start, u), expected, rtol=1e-12, atol=1e-12)


def test_bad_operator_input_raises_instead_of_crashing():
    _, tables, start, u, coefficients, K = _op_inputs()
    empty = torch.empty(0, dtype=torch.long)
    X, d = tables["flat"], tables["d"]
    forward = torch.ops.torchspline.lie_forward
    with pytest.raises(RuntimeError, match="segment indices outside"):
        forward(1, X, d, start + 100, u, coefficients, 2, 2, empty, empty)
    with pytest.raises(RuntimeError, match="segment indices outside"):
        forward(1, X, d, start - 100, u, coefficients, 2, 2, empty, empty)
    with pytest.raises(RuntimeError, match="knots must be contiguous"):
        forward(0, X, d, start, u, coefficients, 2, 2, empty, empty)  # SE(3) knots given as SO(3)
    with pytest.raises(RuntimeError, match="must be"):
        forward(1, X.float(), d, start, u, coefficients, 2, 2, empty, empty)
    with pytest.raises(RuntimeError, match="does not match the output batch"):
        forward(1, X, d, start, u, coefficients, 2, 5, empty, empty)
    with pytest.raises(RuntimeError, match="map entry out of range"):
        forward(1, X, d, start, u, coefficients, 2, 2, torch.tensor([0, 7]), empty)
    with pytest.raises(RuntimeError, match="unknown group"):
        forward(9, X, d, start, u, coefficients, 2, 2, empty, empty)
    with pytest.raises(RuntimeError, match="order"):
        forward(1, X, d, start, u, torch.zeros(3, 20, 20, dtype=F64), 2, 2, empty, empty)
    with pytest.raises(RuntimeError, match="cotangent"):
        torch.ops.torchspline.lie_backward(
            1, X, d, start, u, coefficients, 1, None, torch.zeros(3, dtype=F64), None, None, True, True, 2, empty, empty
        )


def test_native_backward_is_bit_identical_from_run_to_run():
    """Few trajectories, many queries: the knot cotangents are summed per thread in fixed shares, so
    repeated backward passes (2 threads) give the same bits."""
    spline = random_spline("se3", order=4, num_knots=20, batch=(2,), trainable=True, seed=9)
    t = _times(spline, (6000,))
    weights = torch.randn(2, 6000, 6, dtype=F64)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        grads = []
        for _ in range(3):
            spline.delta.grad = None
            (spline.evaluate(t, 1).velocity * weights).sum().backward()
            grads.append(spline.delta.grad.clone())
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(grads[0], g) for g in grads[1:])


def test_orders_above_the_native_limit_use_the_torch_kernels():
    spline = random_spline("so3", order=_native.MAX_ORDER + 1, num_knots=_native.MAX_ORDER + 3, seed=0)
    t = _times(spline, (5,))
    native = _on("native", lambda: spline.evaluate(t, 2).acceleration)
    reference = _on("torch", lambda: spline.evaluate(t, 2).acceleration)
    assert _relative(native, reference) <= 1e-12
    assert "native" not in _on("native", spline.kernel.prepare, spline.knot_tensors())


def test_double_backward_goes_through_the_torch_kernels():
    """create_graph=True under the native backend: exact second derivatives (gradgradcheck)."""
    spline = random_spline("so3", order=4, num_knots=6, seed=1)
    t = _times(spline, (4,)).requires_grad_(True)

    def fn(times):
        out = spline.evaluate(times, 2)
        return out.velocity, out.acceleration

    assert _on("native", torch.autograd.gradgradcheck, fn, (t,))


def _run_python(code: str, **env) -> subprocess.CompletedProcess:
    environment = {name: value for name, value in os.environ.items() if name != "TORCHSPLINE_KERNELS"} | env
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=environment, timeout=300
    )


def test_without_the_extension_the_library_warns_once_and_runs_on_torch():
    """Importing with the extension missing: one RuntimeWarning that says why and how to build it,
    the torch backend, the same values; asking for "native" raises with the reason."""
    result = _run_python(
        """
        import sys, warnings
        sys.modules["torchspline._native_ops"] = None  # as if the build had failed
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            import torch, torchspline as ts
        messages = [str(w.message) for w in caught if "torchspline" in str(w.message)]
        assert len(messages) == 1, messages
        assert "not built" in messages[0] and "--no-build-isolation" in messages[0], messages[0]
        assert ts.get_kernels() == "torch" and not ts.native_available()
        spline = ts.SO3Spline(ts.so3.exp(torch.randn(6, 3, dtype=torch.float64)), order=4)
        print(float(spline.evaluate(torch.tensor([1.5], dtype=torch.float64), 2).acceleration.abs().sum()))
        try:
            ts.set_kernels("native")
        except RuntimeError as error:
            assert "not built" in str(error)
        else:
            raise AssertionError("set_kernels('native') did not raise")
        """
    )
    assert result.returncode == 0, result.stderr
    assert float(result.stdout.strip()) > 0


def test_environment_variable_selects_the_backend():
    result = _run_python("import torchspline as ts; print(ts.get_kernels())", TORCHSPLINE_KERNELS="torch")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "torch"
    result = _run_python("import torchspline as ts; print(ts.get_kernels())")
    assert result.stdout.strip() == "native"
