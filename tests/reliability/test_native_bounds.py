"""Bad input to the native operators raises a RuntimeError naming the argument — never a crash, a
hang, an out-of-bounds read or write, or uninitialized memory returned as a result.

Regressions of an adversarial run (each case failed before the fix):

1. ``lie_jacobians`` did not check the last two dimensions of ``pullback``: a heap read past it;
2. ``normal_add`` with tangent size D = 0 divided by zero (SIGFPE), also through the public
   ``BandedNormalEquations(knot_dim=0).add``;
3. ``normal_add`` with a start index near INT64_MAX passed the bounds test (``s + k`` overflowed)
   and wrote outside the band; the torch path raised an IndexError;
4. ``batch`` was not tied to the tensors when knots and times have one entry: the cotangent check
   ``batch·M·per`` wrapped around (SIGSEGV), or 2⁴⁰ queries ran (a hang);
5. a meta tensor mixed with CPU tensors ran the fake kernels, which returned CPU memory never
   written;

and ``normal_add`` with aliased outputs (an output overlapping another or an input), and the raw
operators called with tensors that require grad (None gradients, only torch's warning).

The risky calls run in a child process (tests/reliability/native_bounds_cases.py), all cases in one
child that reports each case as a JSON line: a crash or a hang ends the child, is charged to the
case that started and did not finish, and the child is started again for the cases after it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import torchspline as ts

from . import native_bounds_cases as cases

pytestmark = pytest.mark.skipif(not ts.native_available(), reason="the native extension is not built")

ROOT = Path(__file__).resolve().parents[2]  # the checkout whose tests (and torchspline) the child imports
CHILD_TIMEOUT_S = 120.0  # a backstop; each case has its own watchdog in the child (cases.CASE_TIMEOUT_S)


def _text(output) -> str:
    if output is None:
        return ""
    return output.decode(errors="replace") if isinstance(output, bytes) else output


def run_cases(names: list[str]) -> dict[str, dict]:
    """name → the child's report of the case, or {"outcome": "crashed", "detail": ...}."""
    results: dict[str, dict] = {}
    remaining = list(names)
    env = {name: value for name, value in os.environ.items() if name != "TORCHSPLINE_KERNELS"}
    while remaining:
        command = [sys.executable, "-m", "tests.reliability.native_bounds_cases", *remaining]
        try:
            done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=CHILD_TIMEOUT_S)
            stdout, stderr, status = done.stdout, done.stderr, f"exit status {done.returncode}"
        except subprocess.TimeoutExpired as error:
            stdout, stderr, status = _text(error.stdout), _text(error.stderr), f"no result after {CHILD_TIMEOUT_S:.0f} s"
        started = None
        for line in stdout.splitlines():
            if not line.startswith("{"):
                continue
            report = json.loads(line)
            if "start" in report:
                started = report["start"]
            else:
                results[report.pop("name")] = report
                started = None
        if started is None and all(name in results for name in remaining):
            break
        # The child ended inside `started` (or before any case): charge it, go on after it.
        culprit = started if started is not None else remaining[0]
        hung = "Timeout (" in stderr or "no result" in status
        results[culprit] = {"outcome": "hung" if hung else "crashed", "detail": f"{status}; stderr: {stderr[-3000:]}"}
        remaining = remaining[remaining.index(culprit) + 1 :]
    return results


@pytest.fixture(scope="module")
def outcomes() -> dict[str, dict]:
    return run_cases(list(cases.CASES))


@pytest.mark.parametrize("name", list(cases.CASES))
def test_bad_input_raises_naming_the_argument(outcomes, name):
    expected, got = cases.CASES[name], outcomes[name]
    if expected.raises is None:
        assert got["outcome"] == "returned", got
        return
    assert got["outcome"] == "raised", f"{name}: expected {expected.raises.__name__}, got {got}"
    assert got["type"] == expected.raises.__name__, f"{name}: {got['type']}: {got['message']}"
    missing = [word for word in expected.words if word not in got["message"]]
    assert not missing, f"{name}: the message lacks {missing}: {got['message']!r}"


# ---- in-process checks (no risk of a crash) --------------------------------------------------------
def test_raw_operators_refuse_inputs_that_require_grad():
    """The operators have no derivative of their own (the library differentiates them in its
    autograd.Function, with grad mode off): a raw call that autograd would record raises instead of
    returning outputs whose gradients silently come back as None."""
    X, d, start, u = cases.so3_inputs()
    empty = cases.EMPTY
    with pytest.raises(RuntimeError, match="torchspline::lie_forward: knots requires grad"):
        torch.ops.torchspline.lie_forward(0, X.requires_grad_(), d, start, u, cases.coefficients(), 2, 1, empty, empty)
    with torch.no_grad():  # not recorded: fine
        torch.ops.torchspline.lie_forward(0, X, d, start, u, cases.coefficients(), 2, 1, empty, empty)
    X = X.detach()
    g = torch.zeros(1, 3, 3, dtype=torch.float64, requires_grad=True)
    with pytest.raises(RuntimeError, match="torchspline::lie_backward: grad_velocity requires grad"):
        torch.ops.torchspline.lie_backward(
            0, X, d, start, u, cases.coefficients(), 1, None, g, None, None, True, True, 1, empty, empty
        )
    P = torch.zeros(1, 6, 3, dtype=torch.float64)
    blend = cases.coefficients(cumulative=False)
    with pytest.raises(RuntimeError, match="torchspline::rd_backward: grads requires grad"):
        torch.ops.torchspline.rd_backward(P, start, u, blend, 0, [g], True, True, 1, empty, empty)
    with pytest.raises(RuntimeError, match="torchspline::rd_forward: u requires grad"):
        torch.ops.torchspline.rd_forward(P, start, u.requires_grad_(), blend, 0, 1, empty, empty)
    args = cases.normal_inputs()
    args[6].requires_grad_()
    with pytest.raises(RuntimeError, match="torchspline::normal_add: J requires grad"):
        torch.ops.torchspline.normal_add(*args)


def test_the_library_still_differentiates_through_the_operators():
    """The spline's own autograd.Function calls the operators with grad mode off: gradients flow."""
    previous = ts.get_kernels()
    ts.set_kernels("native")
    try:
        X = ts.so3.exp(0.3 * torch.randn(7, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)))
        spline = ts.SO3Spline(X, order=4)
        t = torch.linspace(float(spline.t0) + 0.1, float(spline.t_max) - 0.1, 5, dtype=torch.float64).requires_grad_()
        spline.evaluate(t, 1).velocity.square().sum().backward()
    finally:
        ts.set_kernels(previous)
    assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_fake_kernels_still_shape_an_all_meta_call():
    X, d, start, u = (x.to("meta") for x in cases.so3_inputs(Bk=2, Bq=2, M=5))
    empty = cases.EMPTY.to("meta")
    value, velocity = torch.ops.torchspline.lie_forward(0, X, d, start, u, cases.coefficients().to("meta"), 1, 2, empty, empty)
    assert value.device.type == "meta" and value.shape == (2, 5, 3, 3) and velocity.shape == (2, 5, 3)
    K = torch.zeros(2, 5, 3, 3, dtype=torch.float64, device="meta")
    (blocks,) = torch.ops.torchspline.lie_jacobians(0, X, d, K, start, u, cases.coefficients().to("meta"), 0, 2, empty, empty)
    assert blocks.shape == (2, 5, 4, 3, 3)


def test_valid_batch_layouts_still_run():
    """batch tied to the tensors: shared knots, shared times, both maps (broadcast batches) all work
    through the spline (the wrapper computes batch and the maps)."""
    previous = ts.get_kernels()
    ts.set_kernels("native")
    try:
        g = torch.Generator().manual_seed(1)
        X = ts.so3.exp(0.3 * torch.randn(3, 1, 7, 3, dtype=torch.float64, generator=g))
        spline = ts.SO3Spline(X, order=4)
        lo, hi = float(spline.t0), float(spline.t_max)
        for shape in [(4,), (3, 1, 4), (1, 2, 4), (3, 2, 4)]:
            t = lo + (hi - lo) * torch.rand(shape, dtype=torch.float64, generator=g)
            native = spline.evaluate(t, 1).velocity
            ts.set_kernels("torch")
            reference = spline.evaluate(t, 1).velocity
            ts.set_kernels("native")
            torch.testing.assert_close(native, reference, rtol=1e-10, atol=1e-10)
    finally:
        ts.set_kernels(previous)
