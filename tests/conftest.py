"""Shared fixtures and factories: random knots for every spline kind, and the oracles that compare
values on each kind's manifold."""

from __future__ import annotations

import contextlib

import pytest
import torch

import torchspline as ts

KINDS = ("rd", "so3", "se3", "so3xr3", "se2", "so2")
LIE_KINDS = ("so3", "se3", "so3xr3", "se2", "so2")
PLANAR_KINDS = ("se2", "so2")  # the kinds of planar motion (2×2 rotations, 1 rotational component)
ORDERS = tuple(range(2, 8))


def random_walk_knots(kind, num_knots, batch=(), dtype=torch.float64, generator=None, step=0.6, dim=3):
    """Knots whose consecutive relative motions have size ~ ``step`` (so d_j stay well below π).

    Returns the positional arguments of the spline constructor as a tuple.
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)

    def randn(*shape):
        return torch.randn(*batch, *shape, generator=g, dtype=torch.float64)

    if kind == "rd":
        return (randn(num_knots, dim).cumsum(-2).to(dtype),)
    if kind in PLANAR_KINDS:  # planar: angle steps ~ step, positions (SE2) a 2-D random walk
        start = ts.so2.exp(randn(1) * 2.0)
        steps = ts.so2.exp(randn(num_knots - 1, 1) * step)
        rotations = [start]
        for n in range(num_knots - 1):
            rotations.append(rotations[-1] @ steps[..., n, :, :])
        R = torch.stack(rotations, dim=-3)
        if kind == "so2":
            return (R.to(dtype),)
        p = randn(num_knots, 2).cumsum(-2)
        return (ts.se2.from_rotation_translation(R, p).to(dtype),)
    start = ts.so3.exp(randn(3) * 2.0)
    steps = ts.so3.exp(randn(num_knots - 1, 3) * step / 3**0.5)
    rotations = [start]
    for n in range(num_knots - 1):
        rotations.append(rotations[-1] @ steps[..., n, :, :])
    R = torch.stack(rotations, dim=-3)
    if kind == "so3":
        return (R.to(dtype),)
    p = randn(num_knots, 3).cumsum(-2)
    if kind == "se3":
        return (ts.se3.from_rotation_translation(R, p).to(dtype),)
    return (R.to(dtype), p.to(dtype))


def as_knots(parts):
    """The argument of ``append_knots`` from constructor-style knot tensors: the tensor itself, or
    the (rotations, positions) pair of SO3xR3."""
    parts = tuple(parts)
    return parts[0] if len(parts) == 1 else parts


SPLINE_CLASSES = {
    "rd": ts.RdSpline,
    "so3": ts.SO3Spline,
    "se3": ts.SE3Spline,
    "so3xr3": ts.SO3xR3Spline,
    "se2": ts.SE2Spline,
    "so2": ts.SO2Spline,
}


def make_spline(kind, *knots, order=4, dt=1.0, t0=0.0, trainable=False):
    return SPLINE_CLASSES[kind](*knots, order=order, dt=dt, t0=t0, trainable=trainable)


def random_spline(kind, order=4, num_knots=9, batch=(), dtype=torch.float64, seed=0, dt=0.7, t0=-1.3, step=0.6, trainable=False):
    """A spline of random-walk knots; not trainable by default (the value tests need no graph)."""
    g = torch.Generator().manual_seed(seed)
    knots = random_walk_knots(kind, num_knots, batch, dtype, g, step)
    return make_spline(kind, *knots, order=order, dt=dt, t0=t0, trainable=trainable)


def tangent_difference(kind, a, b):
    """The tangent from value a to value b (per unit), the oracle for finite differences:
    Rd: b - a; SO3: Log(aᵀb); SE3: Log(a⁻¹b); SO3xR3: [p_b - p_a, Log(R_aᵀR_b)]; SE2: Log(a⁻¹b);
    SO2: Log(aᵀb) (the functional Lie modules, not the library's kind objects)."""
    if kind == "rd":
        return b - a
    if kind == "so3":
        return ts.so3.log(a.transpose(-1, -2) @ b)
    if kind == "se3":
        return ts.se3.log(ts.se3.inverse(a) @ b)
    if kind == "se2":
        return ts.se2.log(ts.se2.inverse(a) @ b)
    if kind == "so2":
        return ts.so2.log(a.transpose(-1, -2) @ b)
    rot = ts.so3.log(a[..., :3, :3].transpose(-1, -2) @ b[..., :3, :3])
    return torch.cat((b[..., :3, 3] - a[..., :3, 3], rot), dim=-1)


def autograd_nodes(root):
    """Every autograd node reachable from ``root`` (a grad_fn), for checks on the graph's shape."""
    seen, stack = set(), [root]
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        stack.extend(next_fn for next_fn, _ in node.next_functions)
    return seen


def interior_times(spline, count, generator, margin=0.05):
    """Times strictly inside segments (u in [margin, 1 - margin]), as float64 Python-side values."""
    segments = spline.num_knots - spline.order + 1
    i = torch.randint(0, segments, (count,), generator=generator)
    u = margin + (1 - 2 * margin) * torch.rand(count, generator=generator, dtype=torch.float64)
    return (spline.t0 + (i + u) * spline.dt).to(spline.dtype)


@pytest.fixture(autouse=True)
def _kernel_backend(request):
    """Every test starts on its kernel backend — the ``kernels`` parameter that pytest_generate_tests
    gives the spline-evaluating suites, else the default one — whatever the previous test switched to."""
    default = ts.splines.kernels.default_backend()
    callspec = getattr(request.node, "callspec", None)
    ts.set_kernels(callspec.params.get("kernels", default) if callspec is not None else default)
    yield
    ts.set_kernels(default)


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(1234)


@contextlib.contextmanager
def single_threaded():
    """torch on one intra-op thread, restored afterwards. For the estimation and fitting tests:
    they run many small ops, where a second thread only adds synchronization, and on a loaded
    2-core machine OpenMP contention made small ops up to ~100x slower (measured: a 45k-element
    polynomial took 280 ms to differentiate with 2 threads under load, 2.3 ms with 1)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


#: The kernel backends every spline-evaluating suite runs on (the "native" one where it is built).
KERNEL_BACKENDS = ("native", "torch") if ts.native_available() else ("torch",)


#: The suites whose subject is the kernels' results: each of their tests runs once per backend (see
#: pytest_generate_tests), except tests marked ``one_backend``. The other suites that evaluate splines
#: run on the default backend (the native one where it is built), to keep the suite's time:
#: - the property suites (tests/properties): their 2300 random cases check the splines' invariants; the
#:   torch kernels, the oracle, are checked against the native ones to 1e-12 over every kind, order 2–7,
#:   derivative count and batch layout in tests/splines/test_native.py;
#: - optimization, online knots and the layer (test_optimization, test_online_knots, test_layer): their
#:   subject is code above the kernel interface (optimizer steps and retract_, knot storage, SplineLayer);
#: - the fuzz suite (tests/reliability): its subject is that bad input raises the library's errors and
#:   never crashes the process, which matters for the native operators.
BOTH_BACKEND_SUITES = (
    "tests/splines/",
    "tests/reliability/test_determinism.py",
    "tests/estimation/test_residual_jacobians.py",
    "tests/estimation/test_residual_values.py",
    "tests/estimation/test_normal_equations.py",  # native: the C++ accumulation (normal_add)
)
ONE_BACKEND_MODULES = (
    "tests/splines/test_native.py",  # native against torch in every test
    "tests/splines/test_compiled.py",  # the compiled backend against the torch one
    "tests/splines/test_kernel_layout.py",  # the torch kernels' chunked component-major layout
    "tests/splines/test_basis.py",  # no evaluation
    "tests/splines/test_optimization.py",
    "tests/splines/test_online_knots.py",
    "tests/splines/test_layer.py",
)


def pytest_configure(config):
    config.addinivalue_line("markers", "one_backend: run on the default kernel backend only (not parametrized over backends)")


def pytest_generate_tests(metafunc):
    """Parametrize every test of the spline-evaluating suites over the kernel backends."""
    path = metafunc.definition.path.relative_to(metafunc.config.rootpath).as_posix()
    if not path.startswith(BOTH_BACKEND_SUITES) or path.startswith(ONE_BACKEND_MODULES):
        return
    if metafunc.definition.get_closest_marker("one_backend") or "kernels" in metafunc.fixturenames:
        return
    metafunc.fixturenames.append("kernels")
    metafunc.parametrize("kernels", KERNEL_BACKENDS)  # read by the autouse _kernel_backend fixture


@pytest.fixture(params=KERNEL_BACKENDS)
def kernels(request):
    """Runs the test once per kernel backend (ts.set_kernels), restoring the previous one after;
    added to every test of BOTH_BACKEND_SUITES, and usable by any test."""
    previous = ts.get_kernels()
    ts.set_kernels(request.param)
    try:
        yield request.param
    finally:
        ts.set_kernels(previous)
