"""Determinism (part 5 of the Reliability issue): the same inputs give bit-identical outputs across
repeated runs in one process — evaluate (value..jerk), the analytic backward (gradients w.r.t. the
tangent parameters, the knots and the query times), the Jacobian blocks, ``estimation.solve`` and
``fitting.fit`` — and across ``torch.set_num_threads(1)`` vs ``2``.

Threads: the sizes are chosen so that torch actually splits the work (the kernels run on chunks of
2^15 queries × trajectories, above torch's 32768-element grain size). Measured on this machine
(torch 2.13 CPU): every output of the library is bit-identical with 1 and 2 threads; only a
*user-side* ``.sum()`` over the outputs differs (torch's parallel reduction; ~1e-16 relative), which
is why the cotangents here are applied with ``grad_outputs`` instead of summing a loss. Should a
future torch or kernel change make 1 vs 2 threads differ, the tests fall back to the tolerance
``THREADS_RTOL`` (relative to 1 + max |x|) and print the measured difference; repeated runs with
the same thread count must stay bit-identical regardless.
"""

from __future__ import annotations

import pytest
import torch

import torchspline as ts
import torchspline.estimation as est
from benchmarks.machine import torch_threads

from ..conftest import KINDS, random_walk_knots
from ..conftest import SPLINE_CLASSES as CLASSES

F64 = torch.float64
THREADS_RTOL = 1e-12


def compare_runs(a: dict, b: dict, *, exact: bool, what: str) -> dict[str, float]:
    """Assert equal keys; bit-identical if ``exact`` else within THREADS_RTOL. Returns max relative diffs."""
    assert a.keys() == b.keys()
    diffs = {}
    for name in a:
        x, y = a[name], b[name]
        assert x.shape == y.shape and x.dtype == y.dtype, f"{what}: {name} shape/dtype differs"
        if torch.equal(x, y):
            diffs[name] = 0.0
            continue
        rel = float((x - y).abs().max()) / (1 + float(y.abs().max())) if x.is_floating_point() else float("inf")
        diffs[name] = rel
        assert not exact, f"{what}: {name} is not bit-identical (max relative difference {rel:.3g})"
        assert rel <= THREADS_RTOL, f"{what}: {name} differs by {rel:.3g} > {THREADS_RTOL:g}"
    return diffs


def _spline_and_queries(kind, graph_knots=False):
    g = torch.Generator().manual_seed(11)
    knots = random_walk_knots(kind, 24, (2, 3), F64, g, step=0.6)
    if graph_knots:
        knots = tuple(k.clone().requires_grad_(True) for k in knots)
    spline = CLASSES[kind](*knots, order=4, dt=0.1, t0=0.0, trainable=not graph_knots)
    if not graph_knots:
        with torch.no_grad():
            for p in spline.parameters():
                p.normal_(0.0, 0.05, generator=g)
    M = 5600  # 6 trajectories × 5600 queries = 33600 > 2^15: two chunks, the first above the grain size
    t = spline.t0 + torch.rand(2, 3, M, generator=g, dtype=F64) * (spline.t_max - spline.t0)
    return spline, t, knots


def _evaluate_everything(kind, graph_knots=False) -> dict[str, torch.Tensor]:
    spline, t, knots = _spline_and_queries(kind, graph_knots)
    t = t.clone().requires_grad_(True)
    out = spline.evaluate(t, 3)
    outputs = [out.value, out.velocity, out.acceleration, out.jerk]
    g = torch.Generator().manual_seed(5)
    cotangents = [torch.randn(x.shape, generator=g, dtype=x.dtype) for x in outputs]
    leaves = [t] + (list(knots) if graph_knots else list(spline.parameters()))
    grads = torch.autograd.grad(outputs, leaves, grad_outputs=cotangents)
    with torch.no_grad():
        J = spline.jacobians(t, 2)
        plain = spline.evaluate(t, 3)  # the no-grad path (cached knots, no autograd Function)
    result = {f"evaluate.{n}": x.detach() for n, x in zip(("value", "velocity", "acceleration", "jerk"), outputs)}
    result |= {f"no_grad.{n}": getattr(plain, n) for n in ("value", "velocity", "acceleration", "jerk")}
    result |= {"grad.t": grads[0]} | {f"grad.{'knots' if graph_knots else 'param'}{i}": gr for i, gr in enumerate(grads[1:])}
    result |= {f"jacobians.{n}": getattr(J, n) for n in ("start_index", "value", "velocity", "acceleration")}
    return result


@pytest.mark.parametrize("graph_knots", [False, True], ids=["delta", "graph-knots"])
@pytest.mark.parametrize("kind", KINDS)
def test_evaluate_backward_jacobians(kind, graph_knots):
    with torch_threads(1):
        one = _evaluate_everything(kind, graph_knots)
        again = _evaluate_everything(kind, graph_knots)
    compare_runs(one, again, exact=True, what=f"{kind}, 1 thread, repeated")
    with torch_threads(2):
        two = _evaluate_everything(kind, graph_knots)
    diffs = compare_runs(one, two, exact=False, what=f"{kind}, 1 vs 2 threads")
    worst = max(diffs.values())
    print(
        f"\n{kind} ({'graph knots' if graph_knots else 'delta'}): 1 vs 2 threads "
        f"{'bit-identical' if worst == 0 else f'max relative difference {worst:.3g}'} over {len(diffs)} outputs"
    )


def test_evaluate_is_bit_identical_across_chunk_boundaries():
    """The same query evaluated in a small batch and inside a multi-chunk batch gives the same bits
    (chunking and padding must not change the arithmetic). Evaluated alone it agrees to a few ulps:
    torch's elementwise kernels run a lone element through their scalar path, whose sin/cos may
    round differently from the vectorized one (seen: 9e-17 in the value, 2e-13 of |jerk| ~ 1e3)."""
    spline, t, _ = _spline_and_queries("so3")
    with torch.no_grad():
        full = spline.evaluate(t, 3)
        part = spline.evaluate(t[..., 5590:5600], 3)
        single = spline.evaluate(t[..., 5599:5600], 3)
    for name in ("value", "velocity", "acceleration", "jerk"):
        x = getattr(full, name)[:, :, 5590:5600]
        assert torch.equal(x, getattr(part, name)), f"{name}: chunked vs small batch"
        torch.testing.assert_close(
            x[:, :, -1:], getattr(single, name), rtol=4 * 2.0**-52, atol=4 * 2.0**-52, msg=f"{name}: chunked vs single query"
        )


# ---- solver and fitting --------------------------------------------------------------------------
def _solve_once() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    R = ts.so3.exp(0.2 * torch.randn(30, 3, generator=g, dtype=F64).cumsum(0))
    p = torch.randn(30, 3, generator=g, dtype=F64).cumsum(0)
    truth = ts.SO3xR3Spline(R, p, order=4, dt=0.1, trainable=False)
    t_pose = torch.linspace(truth.t0, truth.t_max, 60, dtype=F64)
    t_imu = torch.linspace(truth.t0 + 0.05, truth.t_max - 0.05, 1200, dtype=F64)
    with torch.no_grad():
        poses = truth.evaluate(t_pose, 0).value
        imu = truth.evaluate(t_imu - 0.004, 2)
    gyro = (
        imu.velocity[:, 3:] + torch.tensor([0.01, -0.02, 0.03], dtype=F64) + 1e-3 * torch.randn(1200, 3, generator=g, dtype=F64)
    )
    start = ts.SO3xR3Spline(
        ts.so3.exp(0.05 * torch.randn(30, 3, generator=g, dtype=F64)) @ R,
        p + 0.05 * torch.randn(30, 3, generator=g, dtype=F64),
        order=4,
        dt=0.1,
        trainable=False,
    )
    problem = est.Problem(
        start,
        [
            est.PoseResidual(t_pose, poses, information=1e4),
            est.GyroscopeResidual(t_imu, gyro, bias="b_g", time_offset="tau", information=1e2, loss=est.HuberLoss(3.0)),
            ts.priors.motion_prior(start, order=2, weight=1e-6),
        ],
        parameters={"b_g": torch.zeros(3), "tau": torch.zeros(1)},
    )
    result = est.solve(problem, max_iterations=8)
    return {
        "rotations": start.rotations,
        "positions": start.positions,
        "b_g": problem.parameters["b_g"],
        "tau": problem.parameters["tau"],
        "cost": torch.tensor(result.cost, dtype=F64),
        "iteration costs": torch.tensor([it.cost for it in result.iterations], dtype=F64),
        "damping": torch.tensor([it.damping for it in result.iterations], dtype=F64),
    }


def _fit_once(kind) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(2)
    t = torch.sort(torch.rand(400, generator=g, dtype=F64) * 4.0).values
    R = ts.so3.exp(torch.stack([torch.sin(t), 0.5 * torch.cos(2 * t), 0.2 * t], -1))
    p = torch.stack([t, torch.sin(t), t**2 / 10], -1)
    if kind == "rd":
        values = p + 1e-3 * torch.randn(400, 3, generator=g, dtype=F64)
    else:
        values = ts.se3.from_rotation_translation(ts.so3.exp(1e-3 * torch.randn(400, 3, generator=g, dtype=F64)) @ R, p)
    fit = ts.fitting.fit(t, values, kind, order=4, dt=0.2, smoothness=1e-6)
    knots = fit.spline.knots
    return {"knots": knots, "rms": torch.tensor(fit.rms, dtype=F64)}


@pytest.mark.parametrize("target", ["solve", "fit-rd", "fit-so3xr3"])
def test_solver_and_fit(target):
    run = _solve_once if target == "solve" else (lambda: _fit_once(target.split("-")[1]))
    with torch_threads(1):
        one, again = run(), run()
    compare_runs(one, again, exact=True, what=f"{target}, 1 thread, repeated")
    with torch_threads(2):
        two, two_again = run(), run()
    compare_runs(two, two_again, exact=True, what=f"{target}, 2 threads, repeated")
    diffs = compare_runs(one, two, exact=False, what=f"{target}, 1 vs 2 threads")
    worst = max(diffs.values())
    print(f"\n{target}: 1 vs 2 threads {'bit-identical' if worst == 0 else f'max relative difference {worst:.3g}'}")
