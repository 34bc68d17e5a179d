"""Malformed inputs to the spline modules: the six constructors, ``evaluate``, ``jacobians``, the
analytic backward, ``retract_``, ``append_knots``, ``extend_to``, ``pop_front`` and
``ts.SplineLayer`` (part 3 of the Reliability issue; harness in ``fuzz.py``).

Contract (docs/numerics.md): bad input raises ``ValueError`` or ``TypeError`` — wrong
knot shapes, N < k, order < 2, dt ≤ 0 or non-finite, non-finite knots or times, times outside
[t0, t_max], knots off the manifold, reflections, a wrong SE(3) / SE(2) last row, knots and times with
different dtypes or devices, batch shapes that do not broadcast. Knots and times are float32 or
float64 tensors (times may also be Python sequences / numpy arrays, converted to the knots' dtype).
Valid-but-unusual inputs must work and give the same result as their contiguous equivalent:
non-contiguous and stride-0 expanded knots and times, M = 0 queries, an empty batch (*B = (0,)),
per-trajectory times (*B, M) equal to shared ones, query batch shapes with more dimensions than the
knots' (broadcasting, docs/usage.md), a requires-grad copy.

A lone meta tensor (all of a spline's knots on "meta") may build a shape-only spline or raise
ValueError/TypeError; meta times next to CPU knots must raise.
"""

from __future__ import annotations

import math

import pytest
import torch

import torchspline as ts

from ..conftest import KINDS, as_knots, random_walk_knots
from ..conftest import SPLINE_CLASSES as CLASSES
from . import fuzz as F

F64 = torch.float64
VALUE_SHAPE = {"rd": (3,), "so3": (3, 3), "se3": (4, 4), "so3xr3": (4, 4), "se2": (3, 3), "so2": (2, 2)}
TANGENT = {"rd": 3, "so3": 3, "se3": 6, "so3xr3": 6, "se2": 3, "so2": 1}
SLOTS = {
    "rd": ("knots",),
    "so3": ("knots",),
    "se3": ("knots",),
    "so3xr3": ("rotations", "positions"),
    "se2": ("knots",),
    "so2": ("knots",),
}
CORE = {"rd": 2, "so3": 3, "se3": 3, "rotations": 3, "positions": 2, "se2": 3, "so2": 3}  # (N, …) trailing dims per slot
N, K, DT, T0 = 7, 4, 0.5, 0.1
FRACTIONS = (0.0, 0.13, 0.5, 0.77, 1.0)


def knots_for(kind, batch=(5,), n=N, seed=0):
    g = torch.Generator().manual_seed(seed)
    return random_walk_knots(kind, n, batch, F64, g, step=0.6)


def spline_times(spline) -> torch.Tensor:
    f = torch.tensor(FRACTIONS, dtype=F64)
    return (spline.t0 + f * (spline.t_max - spline.t0)).clamp(spline.t0, spline.t_max).to(spline.dtype)


def batch_of(value, core: int) -> tuple[int, ...]:
    shape = F.shape_of(value)
    return shape[: len(shape) - core]


def check_evaluation(out, kind, batch, M, derivatives, dim=3):
    value_shape = (dim,) if kind == "rd" else VALUE_SHAPE[kind]
    D = dim if kind == "rd" else TANGENT[kind]
    F.expect_shape(out.value, (*batch, M, *value_shape), "value")
    for r, name in enumerate(("velocity", "acceleration", "jerk"), start=1):
        x = getattr(out, name)
        if r <= derivatives:
            F.expect_shape(x, (*batch, M, D), name)
        else:
            assert x is None, f"{name} should be None for derivatives={derivatives}"


def check_jacobians(J, kind, batch, M, derivatives, order=K, dim=3):
    D = dim if kind == "rd" else TANGENT[kind]
    F.expect_shape(J.start_index, (*batch, M), "start_index")
    assert J.start_index.dtype == torch.long
    for r, name in enumerate(("value", "velocity", "acceleration")):
        x = getattr(J, name)
        if r <= derivatives:
            F.expect_shape(x, (*batch, M, order, D, D), f"J.{name}")
        else:
            assert x is None, f"J.{name} should be None for derivatives={derivatives}"


# ---- constructors ----------------------------------------------------------------------------------
def _manifold_mutations(kind, slot, x, alone=True):
    """Knots on / near / off the manifold, and knot counts around N = k (for one part of an
    SO3xR3 spline a different N is a mismatch with the other part)."""
    n_dim = x.ndim - CORE[slot]  # index of the knot dimension
    return [
        F.bad(f"N = k - 1 = {K - 1}", x.narrow(n_dim, 0, K - 1)),
        F.bad("N = 0", x.narrow(n_dim, 0, 0)),
        (F.work if alone else F.bad)(f"N = k = {K}", x.narrow(n_dim, 0, K)),
    ] + _value_mutations(kind, slot, x)


def _value_mutations(kind, slot, x):
    """Knots on / near / off the manifold."""
    muts = []
    if slot in ("so3", "rotations", "se3"):
        scaled = x.clone()
        (scaled if slot != "se3" else scaled[..., :3, :3]).mul_(1.001)
        muts.append(F.bad("off SO(3) by 2e-3", scaled))
        reflected = x.clone()
        (reflected if slot != "se3" else reflected[..., :3, :3]).mul_(-1.0)
        muts.append(F.bad("reflection (det -1)", reflected))
        noisy = x.clone()
        (noisy if slot != "se3" else noisy[..., :3, :3]).add_(1e-9)
        muts.append(F.work("noise 1e-9 (within tolerance)", noisy))
        eye = torch.eye(x.shape[-1], dtype=F64).expand_as(x)
        muts.append(F.same("identity knots (expanded)", eye, eye.contiguous()))
        flip = x.clone()  # consecutive knots related by exactly a half turn about z
        half = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=F64))
        if slot == "se3":
            flip[..., 1, :3, :3] = flip[..., 0, :3, :3] @ half
        else:
            flip[..., 1, :, :] = flip[..., 0, :, :] @ half
        muts.append(F.work("relative rotation exactly pi", flip))
    if slot in ("so2", "se2"):

        def rot(y):  # the rotation block, a view
            return y if slot == "so2" else y[..., :2, :2]

        scaled = x.clone()
        rot(scaled).mul_(1.001)
        muts.append(F.bad("off SO(2) by 2e-3", scaled))
        reflected = x.clone()
        rot(reflected)[..., 0, :].mul_(-1.0)  # -R is a half turn in the plane (det +1): flip one row
        muts.append(F.bad("reflection (det -1)", reflected))
        noisy = x.clone()
        rot(noisy).add_(1e-9)
        muts.append(F.work("noise 1e-9 (within tolerance)", noisy))
        eye = torch.eye(x.shape[-1], dtype=F64).expand_as(x)
        muts.append(F.same("identity knots (expanded)", eye, eye.contiguous()))
        flip = x.clone()  # consecutive knots related by exactly a half turn
        rot(flip)[..., 1, :, :] = rot(flip)[..., 0, :, :] @ torch.diag(torch.tensor([-1.0, -1.0], dtype=F64))
        muts.append(F.work("relative rotation exactly pi", flip))
        if slot == "so2":
            muts.append(F.work("-R (every knot turned by pi, det +1)", -x))
    if slot == "se3":
        last_row = x.clone()
        last_row[..., 3, 0] = 0.1
        muts.append(F.bad("SE(3) last row [0.1, 0, 0, 1]", last_row))
        muts.append(
            F.work("translations 1e6", torch.cat((torch.cat((x[..., :3, :3], x[..., :3, 3:] * 1e6), -1), x[..., 3:, :]), -2))
        )
    if slot == "se2":
        last_row = x.clone()
        last_row[..., 2, 0] = 0.1
        muts.append(F.bad("SE(2) last row [0.1, 0, 1]", last_row))
        muts.append(
            F.work("translations 1e6", torch.cat((torch.cat((x[..., :2, :2], x[..., :2, 2:] * 1e6), -1), x[..., 2:, :]), -2))
        )
    if slot in ("rd", "positions"):
        muts.append(F.work("positions 1e6", x * 1e6))
        muts.append(F.work("repeated knots", x[..., :1, :].expand_as(x).contiguous()))
    return muts


def _constructor_cases(kind, trainable):
    names = SLOTS[kind]
    knots = knots_for(kind)
    base = {**dict(zip(names, knots)), "order": K, "dt": DT, "t0": T0, "trainable": trainable}
    cls = CLASSES[kind]
    entry = f"ts.{cls.__name__}(trainable={trainable})"

    def fn(order, dt, t0, trainable, **kn):
        spline = cls(*(kn[n] for n in names), order=order, dt=dt, t0=t0, trainable=trainable)
        if any(True for _ in spline.parameters()):
            with torch.no_grad():  # a pending step, so that evaluation goes through Exp(δ)·X̄
                for p in spline.parameters():
                    p.copy_(0.01 * torch.arange(p.numel(), dtype=p.dtype).reshape(p.shape).sin())
        t = spline_times(spline)
        return spline.evaluate(t, 3), spline.jacobians(t, 2)

    def check_for(args):
        def check(result):
            out, J = result
            slot = names[0]
            batch = batch_of(args[slot], CORE[kind if kind != "so3xr3" else slot])
            dim = F.shape_of(args["knots"])[-1] if kind == "rd" else 3
            order = args["order"] if isinstance(args["order"], int) else K
            check_evaluation(out, kind, batch, len(FRACTIONS), 3, dim)
            check_jacobians(J, kind, batch, len(FRACTIONS), 2, int(order), dim)

        return check

    alone = len(names) == 1
    mutations = {}
    for name, x in zip(names, knots):
        core = CORE[kind if alone else name]
        muts = F.tensor_mutations(
            x,
            core=core,
            nan=F.RAISE,
            f32=F.WORK if alone else F.RAISE,
            meta=F.EITHER if alone else F.RAISE,
            other_dtypes=F.RAISE,
            free_last=kind == "rd",
            grad=F.RAISE if trainable else F.SAME,
            lists=F.RAISE,
            empty_batch=F.WORK if alone else F.RAISE,
        )
        if kind == "rd":  # (5, 7, 3) → (5, 7): a valid (N = 5, d = 7) knot tensor
            F.override(muts, last_dim_dropped=F.WORK)
        mutations[name] = muts + _manifold_mutations(kind if alone else name, kind if alone else name, x, alone)
    mutations["order"] = F.int_mutations(K, low=2, high=N) + [F.work("2", 2), F.work(f"{N}", N)]
    mutations["dt"] = F.scalar_mutations(DT, positive=True) + [F.work("int 1", 1)]
    mutations["t0"] = F.scalar_mutations(T0) + [F.work("t0 = -1e6", -1e6), F.either("t0 = 1e300", 1e300)]
    mutations["trainable"] = [F.work(repr(v), v) for v in (None, False, True)] + [F.either("'yes'", "yes"), F.either("1", 1)]

    cases = F.single_slot_cases(entry, fn, base, mutations, check=lambda slot, m: check_for({**base, slot: m.value}))
    cases += F.combination_cases(entry, fn, base, mutations, count=16, seed=2)
    return cases


@pytest.mark.parametrize("trainable", [False, True], ids=["fixed", "trainable"])
@pytest.mark.parametrize("kind", KINDS)
def test_constructor_inputs(kind, trainable):
    report = F.run_cases(_constructor_cases(kind, trainable))
    F.assert_clean(report, f"{CLASSES[kind].__name__}(trainable={trainable})")


# ---- evaluate / jacobians ----------------------------------------------------------------------------
def _spline(kind, batch, trainable, seed=0):
    spline = CLASSES[kind](*knots_for(kind, batch, seed=seed), order=K, dt=DT, t0=T0, trainable=trainable)
    if trainable:
        with torch.no_grad():
            for p in spline.parameters():
                p.copy_(0.02 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1), dtype=p.dtype))
    return spline


def broadcasts(a, b) -> bool:
    try:
        torch.broadcast_shapes(tuple(a), tuple(b))
        return True
    except RuntimeError:
        return False


def _time_mutations(spline, t, batch):
    muts = F.tensor_mutations(
        t, core=1, nan=F.RAISE, f32=F.RAISE, meta=F.RAISE, other_dtypes=F.RAISE, free_last=True, lists=F.SAME, empty_batch=None
    )
    M = t.shape[-1]
    # (M,) → (M, 1): per-trajectory times for a query batch (M,): valid when it broadcasts with *B.
    F.override(muts, extra_trailing_dim=F.WORK if broadcasts(batch, (M,)) else F.RAISE)
    segments = spline.num_knots - spline.order + 1
    muts += [
        F.work("M = 0", t[:0]),
        F.work("M = 1", t[:1]),
        F.same(f"per-trajectory {(*batch, M)}", t.expand(*batch, M), t),
        F.same(f"per-trajectory {(*batch, M)} contiguous", t.expand(*batch, M).contiguous(), t),
        F.work(f"query batch {(2, *batch, M)} (more dims than the knots)", t.expand(2, *batch, M).contiguous()),
        F.work(f"query batch {(1, *batch, M)}", t.expand(1, *batch, M)),
        F.work("all at t0", torch.full_like(t, spline.t0)),
        F.work("all at t_max", torch.full_like(t, spline.t_max)),
        F.work(
            "t_max + 2 ulp",
            torch.full_like(t, spline.t_max)
            .nextafter(torch.tensor(math.inf, dtype=F64))
            .nextafter(torch.tensor(math.inf, dtype=F64)),
        ),
        F.bad("t_max + 1e-6", t + (spline.t_max + 1e-6 - float(t.max()))),
        F.bad("t0 - 1e-6", t - (float(t.min()) - spline.t0 + 1e-6)),
        F.bad("far outside (1e9)", t + 1e9),
        F.work("knot times exactly", spline.t0 + spline.dt * torch.arange(0, segments + 1, dtype=F64)),
        Mut_for(broadcasts(batch, (4,)), "(4, M) query batch", t.expand(4, M)),
        Mut_for(broadcasts(batch, (0,)), "(0, M) query batch", t.expand(0, M)),
        F.work("unsorted", t.flip(0)),
        F.work("duplicates", t[:1].repeat(4)),
    ]
    return muts


def Mut_for(valid: bool, label, value):
    return F.work(label, value) if valid else F.bad(label + " (does not broadcast)", value)


def _output_batch(spline_batch, t):
    shape = F.shape_of(t)
    return tuple(torch.broadcast_shapes(tuple(spline_batch), shape[:-1]))


BATCHES = [(), (2, 3), (0,)]


def _evaluate_cases(kind, batch, trainable, jacobians=False):
    spline = _spline(kind, batch, trainable)
    t = spline_times(spline)[1:4].clone()  # (3,): interior times
    t = torch.cat((t, spline_times(spline)[[0, 4]]))  # and both ends: M = 5
    highest = 2 if jacobians else 3
    entry = f"{CLASSES[kind].__name__}{batch}{'(trainable)' if trainable else ''}.{'jacobians' if jacobians else 'evaluate'}"

    if jacobians:

        def fn(t, derivatives):
            return spline.jacobians(t, derivatives)
    else:

        def fn(t, derivatives, method, backward):
            return spline.evaluate(t, derivatives, method, backward)

    base = (
        {"t": t, "derivatives": highest}
        if jacobians
        else {"t": t, "derivatives": 3, "method": "recursive", "backward": "analytic"}
    )

    def check_for(args):
        def check(result):
            d = (
                args["derivatives"]
                if isinstance(args["derivatives"], int) and not isinstance(args["derivatives"], bool)
                else int(args["derivatives"])
            )
            out_batch = _output_batch(batch, args["t"])
            M = F.shape_of(args["t"])[-1]
            if jacobians:
                check_jacobians(result, kind, out_batch, M, d)
            else:
                check_evaluation(result, kind, out_batch, M, d)

        return check

    mutations = {
        "t": _time_mutations(spline, t, batch),
        "derivatives": F.override(F.int_mutations(highest, low=0, high=highest), numpy_int64=F.EITHER)
        + [F.work(str(d), d) for d in range(highest)],
    }
    if not jacobians:
        mutations["method"] = [F.Mut("'product'", "product", F.SAME, "recursive", True)] + F.choice_mutations("recursive")
        mutations["backward"] = [F.Mut("'autograd'", "autograd", F.SAME, "analytic", True)] + F.choice_mutations("analytic")
    cases = F.single_slot_cases(
        entry,
        fn,
        base,
        mutations,
        check=lambda slot, m: check_for({**base, slot: m.value}),
        rtol_for=lambda slot: 1e-9 if slot in ("method", "backward") else None,
    )
    cases += F.combination_cases(
        entry, fn, base, {"t": mutations["t"], "derivatives": mutations["derivatives"]}, count=12, seed=3
    )
    return cases


def _alternating(flag_values=(False, True)):
    """(kind, batch, flag) for every kind and batch shape: both flag values for the batch (), one for
    the others, alternating over kinds and batches (each kind sees both values, each (batch, value)
    pair half of the kinds)."""
    return [
        (k, b, f)
        for i, k in enumerate(KINDS)
        for j, b in enumerate(BATCHES)
        for f in (flag_values if b == () else (flag_values[(i + j) % 2],))
    ]


EVAL_PARAMS = _alternating()


@pytest.mark.parametrize(
    "kind, batch, trainable", EVAL_PARAMS, ids=[f"{k}-{b}-{'tr' if t else 'fixed'}" for k, b, t in EVAL_PARAMS]
)
def test_evaluate_inputs(kind, batch, trainable):
    F.assert_clean(F.run_cases(_evaluate_cases(kind, batch, trainable)), f"{kind}{batch} evaluate")


@pytest.mark.parametrize("kind, batch", [(k, b) for k in KINDS for b in BATCHES])
def test_jacobians_inputs(kind, batch):
    F.assert_clean(F.run_cases(_evaluate_cases(kind, batch, False, jacobians=True)), f"{kind}{batch} jacobians")


# ---- the analytic backward ---------------------------------------------------------------------------
def _backward_cases(kind, batch, graph_knots):
    """Gradients w.r.t. the tangent parameters (trainable) or the knots themselves (knots that
    require grad, trainable=False) and w.r.t. the query times."""
    knots = knots_for(kind, batch, seed=4)
    entry = f"{CLASSES[kind].__name__}{batch}.backward({'knots with graph' if graph_knots else 'delta'})"

    def fn(t, derivatives):
        leaves = [k.detach().clone().requires_grad_(True) for k in knots] if graph_knots else list(knots)
        spline = CLASSES[kind](*leaves, order=K, dt=DT, t0=T0, trainable=not graph_knots)
        if not graph_knots:
            with torch.no_grad():
                for p in spline.parameters():
                    p.copy_(0.02 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1), dtype=p.dtype))
        params = leaves if graph_knots else list(spline.parameters())
        t = t.detach().clone().requires_grad_(True) if isinstance(t, torch.Tensor) else t
        out = spline.evaluate(t, derivatives)
        loss = sum(
            (x.sin() if x.numel() else x).sum() for x in (out.value, out.velocity, out.acceleration, out.jerk) if x is not None
        )
        inputs = params + ([t] if isinstance(t, torch.Tensor) else [])
        if not loss.requires_grad:  # M = 0 or an empty batch: nothing to differentiate, all gradients are zero
            return [torch.zeros_like(p) for p in inputs]
        return list(torch.autograd.grad(loss, inputs, allow_unused=True))

    spline = _spline(kind, batch, False)
    t = spline_times(spline)
    base = {"t": t, "derivatives": 3}
    M = t.shape[-1]
    mutations = {
        "t": [
            F.same("non-contiguous", F.noncontiguous(t), t),
            F.work("M = 0", t[:0]),
            F.work(f"per-trajectory {(*batch, M)}", t.expand(*batch, M).contiguous()),
            F.work(f"query batch {(2, *batch, M)}", t.expand(2, *batch, M).contiguous()),
            F.work("all at t_max", torch.full_like(t, spline.t_max)),
            F.work("all at t0", torch.full_like(t, spline.t0)),
            F.work("duplicates", t[:1].repeat(3)),
        ],
        "derivatives": [F.work(str(d), d) for d in range(4)],
    }
    return F.single_slot_cases(entry, fn, base, mutations)


BACKWARD_PARAMS = _alternating()


@pytest.mark.parametrize(
    "kind, batch, graph_knots", BACKWARD_PARAMS, ids=[f"{k}-{b}-{'graph-knots' if g else 'delta'}" for k, b, g in BACKWARD_PARAMS]
)
def test_backward_inputs(kind, batch, graph_knots):
    F.assert_clean(F.run_cases(_backward_cases(kind, batch, graph_knots)), f"{kind}{batch} backward")


# ---- retract_, append_knots, extend_to, pop_front ----------------------------------------------------------
ONLINE_BATCH = (5,)


def _fresh(kind):
    return _spline(kind, ONLINE_BATCH, True)


def _after(spline):
    """What the tests compare after an in-place operation: the curve at times in the valid range."""
    with torch.no_grad():
        t = spline_times(spline)
        return spline.evaluate(t, 3), spline.num_knots, spline.t0, spline.t_max


def _online_cases(kind):
    cls = CLASSES[kind].__name__
    cases = []

    # retract_ with a pending step of various sizes / values.
    def retract(delta_scale, value=None):
        spline = _fresh(kind)
        with torch.no_grad():
            for p in spline.parameters():
                p.mul_(delta_scale)
                if value is not None:
                    p.view(-1)[0] = value
        before = _after(spline)
        spline.retract_()
        assert all(float(p.abs().max()) == 0 for p in spline.parameters()), "delta is not zero after retract_()"
        return _after(spline), before

    def retract_check(result):
        (after, _, _, _), (before, _, _, _) = result
        for a, b in zip((after.value, after.velocity), (before.value, before.velocity)):
            assert float((a - b).abs().max()) < 1e-9 * (1 + float(b.abs().max())), "retract_() changed the curve"

    for label, kw, expect in [
        ("zero step", dict(delta_scale=0.0), F.WORK),
        ("small step", dict(delta_scale=1.0), F.WORK),
        ("step 10x", dict(delta_scale=10.0), F.WORK),
        ("NaN in delta", dict(delta_scale=1.0, value=math.nan), F.RAISE),
        ("Inf in delta", dict(delta_scale=1.0, value=math.inf), F.RAISE),
    ]:
        cases.append(
            F.Case(
                f"{cls}.retract_", label, lambda kw=kw: retract(**kw), expect, check=retract_check if expect == F.WORK else None
            )
        )
    # A step of 1e3 rad on Lie groups: the knots move a lot; the result must still be finite and on the manifold.
    cases.append(F.Case(f"{cls}.retract_", "step 1e3 (x5e4)", lambda: retract(5e4), F.WORK))

    # append_knots(new) — (rotations, positions) for SO3xR3.
    names = SLOTS[kind]
    new = knots_for(kind, ONLINE_BATCH, n=2, seed=9)  # two knots to append, per trajectory

    def append(**kn):
        spline = _fresh(kind)
        count = spline.append_knots(as_knots([kn[n] for n in names]))
        assert count == spline.num_knots - N, f"append_knots returned {count} for {spline.num_knots - N} new knots"
        return _after(spline)

    base = dict(zip(names, new))
    alone = len(names) == 1
    mutations = {}
    for name, x in zip(names, new):
        core = CORE[kind if alone else name]
        muts = F.tensor_mutations(
            x,
            core=core,
            nan=F.RAISE,
            f32=F.RAISE,
            meta=F.RAISE,
            other_dtypes=F.RAISE,
            free_last=False,
            grad=F.RAISE,
            lists=F.RAISE,
            empty_batch=F.RAISE,
        )
        n_dim = x.ndim - core
        muts.append(
            F.work("n = 0" if alone else "n = 0 (both)", x.narrow(n_dim, 0, 0))
            if alone
            else F.bad("n = 0 for this part only", x.narrow(n_dim, 0, 0))
        )
        muts.append(F.bad("batch (4,) instead of (5,)", x[:4]))
        if kind != "rd" and name != "positions":
            muts += [m for m in _value_mutations(kind if alone else name, kind if alone else name, x) if m.expect == F.RAISE]
        mutations[name] = muts
    cases += F.single_slot_cases(f"{cls}.append_knots", append, base, mutations)
    cases += F.combination_cases(f"{cls}.append_knots", append, base, mutations, count=8, seed=4)
    if not alone:  # n = 0 for both parts: a no-op
        cases.append(
            F.Case(
                f"{cls}.append_knots", "n = 0 (both)", lambda: append(rotations=new[0][:, :0], positions=new[1][:, :0]), F.WORK
            )
        )

    # extend_to(t, fill)
    t_max = _fresh(kind).t_max

    def extend(t, fill):
        spline = _fresh(kind)
        added = spline.extend_to(t, fill)
        assert isinstance(added, int) and added >= 0
        return _after(spline)

    ext = {
        "t": F.scalar_mutations(t_max + 0.7)
        + [
            F.work("t <= t_max (no-op)", t_max - 0.3),
            F.work("t before t0", -100.0),
            F.work("t = t_max", t_max),
            F.work("t = t_max + 1e-12", t_max + 1e-12),
            F.work("3 knots ahead", t_max + 2.5 * DT),
            F.bad("1e300 (would need ~1e300 knots)", 1e300),
        ],
        "fill": F.choice_mutations("last", ["extrapolate"]),
    }
    F.override(ext["t"], tiny=F.WORK, huge=F.RAISE)
    cases += F.single_slot_cases(f"{cls}.extend_to", extend, {"t": t_max + 0.7, "fill": "last"}, ext)

    # pop_front(count)
    def pop(count):
        spline = _fresh(kind)
        assert spline.pop_front(count) == int(count)
        return _after(spline)

    pops = {"count": F.int_mutations(1, low=0, high=N - K) + [F.work("0", 0), F.work(f"{N - K}", N - K)]}
    cases += F.single_slot_cases(f"{cls}.pop_front", pop, {"count": 1}, pops)
    return cases


@pytest.mark.parametrize("kind", KINDS)
def test_online_and_retract_inputs(kind):
    F.assert_clean(F.run_cases(_online_cases(kind)), f"{CLASSES[kind].__name__} retract_/append_knots/extend_to/pop_front")


# ---- SplineLayer ----------------------------------------------------------------------------------------
LAYER_N = 6


def _layer_cases(group):
    dim = 2 if group == "rd" else None
    D = {"so3": 3, "se3": 6, "so3xr3": 6, "rd": 2, "se2": 3, "so2": 1}[group]
    g = torch.Generator().manual_seed(5)
    tangents = 0.3 * torch.randn(5, LAYER_N, D, generator=g, dtype=F64)
    t_max = T0 + (LAYER_N - K + 1) * DT
    t = torch.linspace(T0, t_max, 5, dtype=F64)
    entry = f"ts.SplineLayer({group!r})"
    base = {
        "group": group,
        "num_knots": LAYER_N,
        "order": K,
        "dt": DT,
        "t0": T0,
        "dim": dim,
        "tangents": tangents,
        "t": t,
        "derivatives": 2,
    }

    def fn(group, num_knots, order, dt, t0, dim, tangents, t, derivatives):
        layer = ts.SplineLayer(group, num_knots, order, dt, t0, dim=dim)
        return layer(tangents, t, derivatives)

    def check_for(args):
        def check(out):
            kind = "rd" if group == "rd" else group
            batch = _output_batch(batch_of(args["tangents"], 2), args["t"])
            check_evaluation(out, kind, batch, F.shape_of(args["t"])[-1], args["derivatives"], dim=D)

        return check

    tan = F.tensor_mutations(tangents, core=2, nan=F.RAISE, f32=F.RAISE, meta=F.RAISE, other_dtypes=F.RAISE, lists=F.RAISE)
    tan += [
        F.work("large tangents (|phi| ~ 30)", tangents * 100),
        F.work("zero tangents", torch.zeros_like(tangents)),
        F.bad(f"{LAYER_N - 1} knots", tangents[:, :-1]),
        F.bad("wrong D", torch.cat((tangents, tangents[..., :1]), -1)),
    ]
    F.override(tan, last_dim__1=F.RAISE)
    mutations = {
        "tangents": tan,
        "t": _time_mutations(ts.SplineLayer(group, LAYER_N, K, DT, T0, dim=dim).spline(tangents), t, (5,)),
        "derivatives": F.override(F.int_mutations(2, low=0, high=3), numpy_int64=F.EITHER) + [F.work("0", 0), F.work("3", 3)],
        "group": F.choice_mutations(group)
        + [F.bad("a group with another tangent size", "se3" if group in ("so3", "rd", "se2", "so2") else "so3")],
        "num_knots": F.override(F.int_mutations(LAYER_N, low=K), numpy_int64=F.EITHER),
        "order": F.int_mutations(K, low=2, high=LAYER_N),
        "dt": F.scalar_mutations(DT, positive=True),
        "t0": F.scalar_mutations(T0),
    }
    F.override(mutations["t0"], numpy_float64=F.EITHER, _0_d_tensor=F.EITHER, _1_element_tensor=F.EITHER)
    F.override(
        mutations["dt"], numpy_float64=F.EITHER, _0_d_tensor=F.EITHER, _1_element_tensor=F.EITHER, tiny=F.RAISE, huge=F.RAISE
    )  # dt changes t_max: the base times fall outside (or cannot be resolved)
    if group == "rd":
        mutations["dim"] = [
            F.bad("None", None),
            F.bad("0", 0),
            F.bad("2.0", 2.0),
            F.bad("3 (tangents have 2)", 3),
            F.bad("'2'", "2"),
        ]
    cases = F.single_slot_cases(
        entry,
        fn,
        base,
        mutations,
        check=lambda slot, m: check_for({**base, slot: m.value}) if slot in ("tangents", "t", "derivatives") else None,
    )
    cases += F.combination_cases(entry, fn, base, {"tangents": tan, "t": mutations["t"]}, count=12, seed=5)

    def backward(batch):
        x = (
            tangents[: batch[0]].detach().clone().requires_grad_(True)
            if batch
            else tangents[0].detach().clone().requires_grad_(True)
        )
        out = ts.SplineLayer(group, LAYER_N, K, DT, T0, dim=dim)(x, t, 2)
        loss = out.value.sum() + out.velocity.square().sum() + out.acceleration.sum()
        if not loss.requires_grad:
            return torch.zeros_like(x)
        (grad,) = torch.autograd.grad(loss, x)
        assert grad.shape == x.shape
        return grad

    for b in ((5,), (), (0,)):
        cases.append(F.Case(entry, f"backward with tangents batch {b}", lambda b=b: backward(b), F.WORK))
    return cases


@pytest.mark.parametrize("group", KINDS)
def test_spline_layer_inputs(group):
    F.assert_clean(F.run_cases(_layer_cases(group)), f"SplineLayer({group!r})")
