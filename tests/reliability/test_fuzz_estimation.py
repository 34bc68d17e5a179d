"""Malformed inputs to ``ts.priors``, ``ts.fitting`` and ``ts.estimation`` (part 3 of the
Reliability issue; harness in ``fuzz.py``).

Accepted exceptions per entry point:

- priors (integral, quadratic_integral, quadratic_integral_matrix, motion_prior), fitting.fit,
  fitting.suggest_dt, the robust losses: ``ValueError``, ``TypeError``;
- residual constructors and ``Residual.residuals`` / ``linearize``: ``ValueError``, ``TypeError``
  (``estimation.TimeOutOfRange`` is a ValueError), and ``KeyError`` for a parameter name that is
  missing from the ``params`` dict passed to these low-level methods (``Problem`` checks names);
- ``Problem`` and ``solve``: ``ValueError``, ``TypeError``, ``estimation.NotPositiveDefinite``.

Residuals drop rows whose time or measurement is NaN/Inf (documented: ``num_dropped``), so such
inputs must *work*; everywhere else a non-finite input must raise. Every returned result must be
finite and have the documented shape.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchspline as ts
import torchspline.estimation as est

from ..conftest import KINDS, SPLINE_CLASSES, random_walk_knots
from . import fuzz as F

F64 = torch.float64
RESIDUAL_ACCEPT = (ValueError, TypeError, KeyError)
SOLVE_ACCEPT = (ValueError, TypeError, est.NotPositiveDefinite)


def _spline(kind, batch=(), n=8, seed=0, dt=0.5, t0=0.0):
    g = torch.Generator().manual_seed(seed)
    cls = SPLINE_CLASSES[kind]
    return cls(*random_walk_knots(kind, n, batch, F64, g, step=0.5), order=4, dt=dt, t0=t0, trainable=False)


# ---- priors -------------------------------------------------------------------------------------------
def _interval_mutations(spline, valid, other_end_is_scalar=True):
    lo, hi = spline.t0, spline.t_max
    return [
        F.same("numpy float64", np.float64(valid), valid),
        F.same("0-d tensor", torch.tensor(valid, dtype=F64), valid),
        F.work("None (range end)", None),
        F.work("t0", lo),
        F.work("t_max", hi),
        F.bad("NaN", math.nan),
        F.bad("+Inf", math.inf),
        F.bad("-Inf", -math.inf),
        F.bad("str", "abc"),
        F.either("numeric str '0.5'", "0.5"),
        F.bad("far outside", hi + 100.0),
        F.bad("just outside (1e-6)", lo - 1e-6),
        F.either("bool", True),
        F.either("complex", complex(valid, 1)),
        F.bad("meta 0-d tensor", torch.tensor(valid, dtype=F64, device="meta")),
        F.either("float32 0-d tensor", torch.tensor(valid, dtype=torch.float32)),
    ]


def _integral_cases():
    spline = _spline("rd", (2,))
    entry = "ts.priors.integral"
    a, b = 0.3, 2.1
    base = {"spline": spline, "t_start": a, "t_end": b}

    def fn(spline, t_start, t_end):
        return ts.priors.integral(spline, t_start, t_end)

    def check_for(args):
        def check(out):
            ends = [np.shape(x) if not isinstance(x, torch.Tensor) else tuple(x.shape) for x in (args["t_start"], args["t_end"])]
            scalar = all(len(e) == 0 for e in ends)
            M = max((e[0] for e in ends if len(e)), default=None)
            sb = args["spline"].batch_shape
            F.expect_shape(out, (*sb, 3) if scalar else (*sb, M, 3))

        return check

    vec = torch.tensor([0.3, 0.9, 1.7], dtype=F64)
    end_vec = torch.tensor([2.1, 2.2, 2.5], dtype=F64)
    muts = {
        "t_start": _interval_mutations(spline, a)
        + [
            F.work("(M,) tensor", vec),
            F.same("python list (M,)", vec.tolist(), vec),
            F.same("non-contiguous (M,)", F.noncontiguous(vec), vec),
            F.work("(0,) tensor", vec[:0]),
            F.bad("(2, 2) tensor", vec[:2].expand(2, 2)),
            F.work("reversed (t_start > t_end)", 2.4),
        ],
        "t_end": _interval_mutations(spline, b) + [F.work("(M,) tensor", end_vec), F.bad("meta (M,) tensor", end_vec.to("meta"))],
        "spline": [
            F.bad("SO3Spline", _spline("so3")),
            F.bad("None", None),
            F.bad("str", "rd"),
            F.work("batch (0,)", _spline("rd", (0,))),
            F.work("batch (2, 3)", _spline("rd", (2, 3))),
            F.work("float32", ts.RdSpline(spline.knots.float(), order=4, dt=0.5)),
        ],
    }
    cases = F.single_slot_cases(entry, fn, base, muts, check=lambda slot, m: check_for({**base, slot: m.value}))
    cases.append(F.Case(entry, "t_start (2,) against t_end (3,)", lambda: fn(spline, vec[:2], end_vec), F.RAISE))
    # t_end = (3,) with t_start = (M,) tensors
    cases.append(
        F.Case(
            entry,
            "both (M,) tensors",
            lambda: fn(spline, vec, end_vec),
            F.WORK,
            check=check_for({"spline": spline, "t_start": vec, "t_end": end_vec}),
        )
    )
    return cases


def _weight_mutations(D):
    eye = torch.eye(D, dtype=F64)
    nonsym = eye.clone()
    if D > 1:  # (SO2: D = 1, every 1×1 weight is symmetric)
        nonsym[0, 1] = 0.5
    return (
        [
            F.work("None", None),
            F.work("float 2.0", 2.0),
            F.work("int 2", 2),
            F.work(f"({D},) diagonal", torch.arange(1.0, D + 1, dtype=F64)),
            F.same(f"({D}, {D}) identity", eye, None),
            F.same("python list diagonal", [1.0] * D, None),
            F.either("negative -1.0", -1.0),
            F.bad("NaN", math.nan),
            F.bad("Inf", math.inf),
        ]
        + ([F.bad("not symmetric", nonsym)] if D > 1 else [])
        + [
            F.bad(f"({D + 1},)", torch.ones(D + 1, dtype=F64)),
            F.bad("(2, D, D)", eye.expand(2, D, D)),
            F.bad("str", "identity"),
            F.bad("meta", eye.to("meta")),
            F.either("complex", eye.to(torch.complex64)),
            F.either("int64 diagonal", torch.ones(D, dtype=torch.long)),
            F.either("float32", eye.float(), None, True),
            F.either("bool", True),
            F.work("zero", 0.0),
        ]
    )


def _quadratic_cases(kind):
    spline = _spline(kind, (2,) if kind == "rd" else ())
    D = spline.tangent_dim
    entry = f"ts.priors.quadratic_integral({kind})"
    lie = kind != "rd"
    base = {"spline": spline, "order": 2, "weight": None, "t_start": None, "t_end": None, "nodes": None}

    def fn(spline, order, weight, t_start, t_end, nodes):
        return ts.priors.quadratic_integral(spline, order, weight, t_start, t_end, nodes)

    def check(out):
        F.expect_shape(out, tuple(spline.batch_shape))

    muts = {
        "order": F.int_mutations(2, low=1 if lie else 0, high=3) + [F.work(str(r), r) for r in ((1, 3) if lie else (0, 1, 3))],
        "weight": _weight_mutations(D),
        "t_start": _interval_mutations(spline, 0.4) + [F.bad("(2,) tensor", torch.tensor([0.4, 0.5], dtype=F64))],
        "t_end": [
            F.work("2.0", 2.0),
            F.bad("t0 - 1 (outside)", spline.t0 - 1.0),
            F.bad("NaN", math.nan),
            F.same("0-d tensor", torch.tensor(2.0, dtype=F64), 2.0),
            F.bad("str", "two"),
            F.either("numeric str", "2"),
        ],
        "nodes": (
            [
                F.work("1", 1),
                F.work("12", 12),
                F.bad("0", 0),
                F.bad("-1", -1),
                F.bad("2.0", 2.0),
                F.bad("'2'", "2"),
                F.either("True", True),
                F.either("numpy int64", np.int64(3)),
            ]
            if lie
            else [F.bad("3 (R^d is exact)", 3), F.work("None", None)]
        ),
        "spline": [F.bad("None", None), F.bad("str", "rd")],
    }
    F.override(muts["order"], numpy_int64=F.EITHER)
    cases = [
        F.Case(entry, "t_start > t_end", lambda: fn(spline, 2, None, 2.0, 1.0, None), F.RAISE),
        F.Case(entry, "t_start = t_end (empty interval)", lambda: fn(spline, 2, None, 1.0, 1.0, None), F.WORK, check=check),
    ]
    cases += F.single_slot_cases(entry, fn, base, muts, check=lambda slot, m: check if slot != "spline" else None)
    cases += F.combination_cases(entry, fn, base, {"order": muts["order"], "weight": muts["weight"]}, count=6, seed=6)
    return cases


def _matrix_cases():
    spline = _spline("rd", (2,))
    entry = "ts.priors.quadratic_integral_matrix"
    base = {"spline": spline, "order": 2, "weight": None, "t_start": None, "t_end": None}

    def fn(spline, order, weight, t_start, t_end):
        Q = ts.priors.quadratic_integral_matrix(spline, order, weight, t_start, t_end)
        direct = ts.priors.quadratic_integral(spline, order, weight, t_start, t_end)
        return Q.blocks, Q.value(spline.knots), direct

    def check(out):
        blocks, value, direct = out
        S = spline.num_knots - spline.order + 1
        F.expect_shape(blocks, (S, 4, 4, 3, 3), "blocks")
        assert torch.allclose(value, direct, rtol=1e-10, atol=1e-10), "Q.value(knots) != quadratic_integral"

    muts = {
        "order": F.override(F.int_mutations(2, low=0, high=3), numpy_int64=F.EITHER) + [F.work("0", 0), F.work("3", 3)],
        "weight": _weight_mutations(3),
        "t_start": _interval_mutations(spline, 0.4),
        "spline": [F.bad("SO3Spline", _spline("so3")), F.bad("None", None)],
    }
    return F.single_slot_cases(entry, fn, base, muts, check=lambda slot, m: check if slot != "spline" else None)


def _motion_prior_cases(kind):
    spline = _spline(kind)
    D = spline.tangent_dim
    entry = f"ts.priors.motion_prior({kind})"
    base = {"spline": spline, "order": 2, "weight": None, "t_start": None, "t_end": None, "nodes": None, "name": None}

    def fn(spline, order, weight, t_start, t_end, nodes, name):
        res = ts.priors.motion_prior(spline, order, weight, t_start, t_end, nodes, name)
        assert isinstance(res, est.Residual)
        r = res.residuals(spline, {})
        lin = res.linearize(spline, {})
        return r, lin.knot_jacobian, lin.information

    def check(out):
        r, J, W = out
        assert r.ndim == 2 and r.shape[1] == D, f"residuals {tuple(r.shape)}"
        F.expect_shape(J, (r.shape[0], 4, D, D), "knot jacobian")

    muts = {
        "order": [
            F.work("1", 1),
            F.bad("3", 3),
            F.bad("-1", -1),
            F.bad("2.0", 2.0),
            F.bad("None", None),
            F.bad("'2'", "2"),
            F.either("True", True),
            F.either("numpy int64", np.int64(2)),
        ]
        + ([F.work("0", 0)] if kind == "rd" else [F.bad("0", 0)]),
        "weight": [m for m in _weight_mutations(D) if m.label != "negative -1.0"] + [F.bad("negative -1.0 (not PSD)", -1.0)],
        "t_start": _interval_mutations(spline, 0.4),
        "nodes": [F.work("1", 1), F.bad("0", 0), F.bad("'2'", "2")],
        "name": [F.work("'prior'", "prior"), F.either("int", 5)],
        "spline": [F.bad("None", None), F.either("batched spline (2,)", _spline(kind, (2,)))],
    }
    F.override(muts["weight"], zero=F.WORK)
    return F.single_slot_cases(
        entry, fn, base, muts, accept=RESIDUAL_ACCEPT, check=lambda slot, m: check if slot != "spline" else None
    )


def test_integral_inputs():
    F.assert_clean(F.run_cases(_integral_cases()), "ts.priors.integral")


@pytest.mark.parametrize("kind", KINDS)
def test_quadratic_integral_inputs(kind):
    F.assert_clean(F.run_cases(_quadratic_cases(kind)), f"ts.priors.quadratic_integral({kind})")


def test_quadratic_integral_matrix_inputs():
    F.assert_clean(F.run_cases(_matrix_cases()), "ts.priors.quadratic_integral_matrix")


@pytest.mark.parametrize("kind", ["rd", "so3xr3", "se2"])
def test_motion_prior_inputs(kind):
    F.assert_clean(F.run_cases(_motion_prior_cases(kind)), f"ts.priors.motion_prior({kind})")


# ---- fitting ------------------------------------------------------------------------------------------
def _samples(kind, M=24):
    truth = _spline(kind, n=7)
    t = torch.linspace(truth.t0, truth.t_max, M, dtype=F64)
    value = truth.evaluate(t, 0).value
    return t, value


def _fit_cases(kind):
    t, values = _samples(kind)
    entry = f"ts.fitting.fit({kind})"
    lie = kind != "rd"
    base = {
        "times": t,
        "values": values,
        "kind": kind,
        "order": 4,
        "dt": 0.5,
        "t0": None,
        "smoothness": 1e-6,
        "smoothness_order": 2,
        "weights": None,
        "max_iterations": 10,
    }

    def fn(times, values, kind, order, dt, t0, smoothness, smoothness_order, weights, max_iterations):
        result = ts.fitting.fit(
            times,
            values,
            kind,
            order,
            dt,
            t0=t0,
            smoothness=smoothness,
            smoothness_order=smoothness_order,
            weights=weights,
            max_iterations=max_iterations,
        )
        return result.spline.evaluate(result.spline.t0 + torch.zeros(1, dtype=result.spline.dtype), 1), result.rms

    core = 1 if kind == "rd" else 2
    bad_shape = dict(last_dim__1=F.RAISE, extra_trailing_dim=F.RAISE)
    times_m = F.tensor_mutations(
        t, core=1, nan=F.RAISE, f32=F.RAISE, meta=F.RAISE, other_dtypes=F.RAISE, lists=F.RAISE, empty_batch=None, free_last=False
    )
    F.override(times_m, **bad_shape)
    values_m = F.tensor_mutations(
        values,
        core=core,
        nan=F.RAISE,
        f32=F.RAISE,
        meta=F.RAISE,
        other_dtypes=F.RAISE,
        lists=F.RAISE,
        empty_batch=F.RAISE,
        free_last=kind == "rd",
    )
    if kind == "rd":
        F.override(values_m, last_dim_dropped=F.RAISE)
    if lie:
        scaled = values.clone()
        n = 2 if kind == "se2" else 3  # the rotation block
        scaled[..., :n, :n] *= 2
        values_m.append(F.bad("not rotations (2R)", scaled))
    muts = {
        "times": times_m + [F.work("unsorted", t.flip(0)), F.bad("one time more", torch.cat((t, t[-1:] + 0.1)))],
        "values": values_m,
        "kind": F.choice_mutations(kind) + ([F.bad("'rd' for poses", "rd")] if lie else [F.bad("'so3' for R^d", "so3")]),
        "order": F.int_mutations(4, low=2) + [F.either("2 (< smoothness_order + 1 on R^d)", 2), F.work("5", 5)],
        "dt": [
            F.work("0.25", 0.25),
            F.work("2.0 (one segment)", 2.0),
            F.bad("0", 0.0),
            F.bad("-0.5", -0.5),
            F.bad("NaN", math.nan),
            F.bad("Inf", math.inf),
            F.bad("'0.5'", "0.5"),
            F.bad("None", None),
            F.bad("1e-300 (~1e300 knots)", 1e-300),
            F.bad("1e-12 (~1e12 knots)", 1e-12),
            F.same("0-d tensor", torch.tensor(0.5, dtype=F64), 0.5),
            F.either("1e300", 1e300),
        ],
        "t0": [
            F.work("first sample", float(t[0])),
            F.work("before the first sample", float(t[0]) - 0.3),
            F.bad("after the first sample", float(t[0]) + 0.3),
            F.bad("NaN", math.nan),
            F.bad("Inf", math.inf),
            F.either("'0' (a str)", "0"),
            F.same("0-d tensor", torch.tensor(float(t[0]), dtype=F64), float(t[0])),
        ],
        "smoothness": [
            F.work("0", 0.0),
            F.work("1e-3", 1e-3),
            F.work("int 1", 1),
            F.bad("-1", -1.0),
            F.bad("NaN", math.nan),
            F.bad("Inf", math.inf),
            F.either("0-d tensor", torch.tensor(1e-6)),
            F.same("numpy float64", np.float64(1e-6), 1e-6),
            F.bad("None", None),
            F.bad("str", "1e-6"),
        ],
        "smoothness_order": [F.work("1", 1), F.bad("5", 5), F.bad("None", None), F.bad("'2'", "2"), F.either("2.0", 2.0)]
        + ([F.bad("0", 0), F.bad("3", 3)] if lie else [F.work("0", 0), F.work("3", 3)]),
        "weights": [
            F.same("ones", torch.ones_like(t), None),
            F.work("one zero weight", torch.ones_like(t).index_fill(0, torch.tensor([3]), 0.0)),
            F.bad("all zero", torch.zeros_like(t)),
            F.bad("negative", -torch.ones_like(t)),
            F.bad("NaN", torch.full_like(t, math.nan)),
            F.either("float32", torch.ones(len(t))),
            F.bad("one short", torch.ones(len(t) - 1, dtype=F64)),
            F.bad("list", [1.0] * len(t)),
            F.bad("meta", torch.ones_like(t, device="meta")),
            F.bad("int64", torch.ones(len(t), dtype=torch.long)),
            F.bad("(M, 1)", torch.ones(len(t), 1, dtype=F64)),
            F.same("non-contiguous ones", F.noncontiguous(torch.ones_like(t)), None),
        ],
        "max_iterations": [F.work("0", 0), F.work("3", 3)]
        + (
            [F.bad("-1", -1), F.bad("'3'", "3"), F.bad("None", None), F.either("2.5", 2.5)]
            if lie
            else [F.either("-1", -1), F.either("'3'", "3"), F.either("None", None)]
        ),
    }
    if kind == "rd":  # a constant sample sequence is fine; values (M, 0) have d = 0
        muts["values"].append(F.either("d = 0", values[:, :0]))
    cases = F.single_slot_cases(entry, fn, base, muts, rtol=1e-7)
    cases.append(F.Case(entry, "M = 0 (no samples)", lambda: fn(**{**base, "times": t[:0], "values": values[:0]}), F.RAISE))
    cases.append(F.Case(entry, "M = 1", lambda: fn(**{**base, "times": t[:1], "values": values[:1]}), F.EITHER))
    cases.append(F.Case(entry, "all times equal", lambda: fn(**{**base, "times": torch.zeros_like(t)}), F.EITHER))
    cases.append(
        F.Case(
            entry, "times and values both float32", lambda: fn(**{**base, "times": t.float(), "values": values.float()}), F.WORK
        )
    )
    cases.append(
        F.Case(
            entry,
            "times and values both on meta",
            lambda: fn(**{**base, "times": t.to("meta"), "values": values.to("meta")}),
            F.RAISE,
        )
    )
    cases += F.combination_cases(
        entry,
        fn,
        base,
        {"times": muts["times"], "values": muts["values"], "weights": muts["weights"]},
        count=10,
        seed=7,
        rtol=1e-7,
    )
    return cases


def _suggest_cases(kind):
    t, values = _samples(kind, M=32)
    entry = f"ts.fitting.suggest_dt({kind})"
    base = {
        "times": t,
        "values": values,
        "kind": kind,
        "order": 4,
        "method": "spectrum",
        "energy": 0.99,
        "candidates": [0.5, 1.0],
        "tolerance": 0.05,
        "smoothness": 0.0,
    }

    def fn(times, values, kind, order, method, energy, candidates, tolerance, smoothness):
        s = ts.fitting.suggest_dt(
            times,
            values,
            kind,
            order,
            method=method,
            energy=energy,
            candidates=candidates,
            tolerance=tolerance,
            smoothness=smoothness,
        )
        assert isinstance(s.dt, float) and s.dt > 0 and math.isfinite(s.dt), f"dt = {s.dt!r}"
        return s.dt

    muts = {
        "times": [
            F.bad("NaN", F.with_value(t, math.nan)),
            F.bad("7 samples", t[:7]),
            F.bad("duplicate times", torch.zeros_like(t)),
            F.same("non-contiguous", F.noncontiguous(t), t),
            F.bad("f32", t.float()),
            F.bad("list", t.tolist()),
        ],
        "method": [F.work("'validation'", "validation")] + F.choice_mutations("spectrum"),
        "energy": [
            F.work("0.5", 0.5),
            F.bad("0", 0.0),
            F.bad("1", 1.0),
            F.bad("NaN", math.nan),
            F.bad("'x'", "x"),
            F.bad("None", None),
        ],
        # The spectrum rule does not use candidates or the order: anything may be accepted there.
        "candidates": [
            F.work("one", [0.5]),
            F.work("tensor", torch.tensor([0.5, 1.0])),
            F.work("tuple", (0.5, 1.0)),
            F.either("empty", []),
        ],
        "order": [F.work("5", 5), F.either("1", 1), F.either("None", None)],
    }
    cases = F.single_slot_cases(entry, fn, base, muts)
    validation = {**base, "method": "validation"}
    vmuts = {
        "candidates": [
            F.bad("empty", []),
            F.bad("negative", [-1.0, 0.5]),
            F.bad("NaN", [math.nan]),
            F.bad("str", "a"),
            F.bad("zero", [0.0]),
        ],
        "tolerance": [F.work("0", 0.0), F.bad("negative", -1.0), F.bad("NaN", math.nan), F.bad("None", None)],
        "smoothness": [F.work("1e-6", 1e-6), F.bad("negative", -1.0), F.bad("NaN", math.nan)],
        "order": [F.bad("1", 1), F.bad("0", 0), F.bad("2.5", 2.5)],
        "times": [F.bad("duplicate times", torch.zeros_like(t))],
    }
    cases += F.single_slot_cases(entry + "[validation]", fn, validation, vmuts)
    cases.append(
        F.Case(
            entry, "samples that do not move (spectrum)", lambda: fn(**{**base, "values": values[:1].expand_as(values)}), F.RAISE
        )
    )
    return cases


@pytest.mark.parametrize("kind", ["rd", "so3xr3", "so3", "se2"])
def test_fit_inputs(kind):
    F.assert_clean(F.run_cases(_fit_cases(kind)), f"ts.fitting.fit({kind})")


@pytest.mark.parametrize("kind", ["rd", "so3xr3"])
def test_suggest_dt_inputs(kind):
    F.assert_clean(F.run_cases(_suggest_cases(kind)), f"ts.fitting.suggest_dt({kind})")


# ---- estimation: residuals ----------------------------------------------------------------------------
SPLINE = _spline("so3xr3", n=8)
TIMES = torch.linspace(0.2, 2.3, 12, dtype=F64)


def _measurements():
    with torch.no_grad():
        out = SPLINE.evaluate(TIMES, 2)
    T = out.value
    return {
        "OrientationResidual": T[..., :3, :3].clone(),
        "PositionResidual": T[..., :3, 3].clone(),
        "PoseResidual": T.clone(),
        "VelocityResidual": out.velocity.clone() + 0.01,
        "AccelerationResidual": out.acceleration.clone() + 0.01,
        "GyroscopeResidual": out.velocity[..., 3:].clone() + 0.01,
        "AccelerometerResidual": torch.randn(12, 3, generator=torch.Generator().manual_seed(3), dtype=F64),
    }


MEASURED = _measurements()
PARAMS = {
    "b": torch.full((3,), 0.01, dtype=F64),
    "gravity": torch.tensor([0.0, 0.0, 9.81], dtype=F64),
    "tau": torch.tensor([0.01], dtype=F64),
}


def _residual_cases(name):
    cls = getattr(est, name)
    measured = MEASURED[name]
    m = {
        "OrientationResidual": 3,
        "PositionResidual": 3,
        "PoseResidual": 6,
        "VelocityResidual": 6,
        "AccelerationResidual": 6,
        "GyroscopeResidual": 3,
        "AccelerometerResidual": 3,
    }[name]
    extra = {}
    if name == "GyroscopeResidual":
        extra = {"bias": "b"}
    if name == "AccelerometerResidual":
        extra = {"bias": "b", "gravity": "gravity"}
    entry = f"est.{name}"
    base = {
        "times": TIMES,
        "measured": measured,
        "information": None,
        "loss": None,
        "time_offset": None,
        "params": PARAMS,
        **extra,
    }

    def fn(times, measured, information, loss, time_offset, params, **kw):
        res = cls(times, measured, information=information, loss=loss, time_offset=time_offset, **kw)
        r = res.residuals(SPLINE, params)
        lin = res.linearize(SPLINE, params)
        cost = res.cost(r)
        return r, lin.residual, lin.knot_jacobian, lin.start_index, lin.information, cost, lin.parameter_jacobians

    def check(out):
        r, r2, J, start, W, cost, pj = out
        assert r.ndim == 2 and r.shape[1] == m, f"residual shape {tuple(r.shape)}, expected (M, {m})"
        F.expect_shape(J, (r.shape[0], 4, m, 6), "knot_jacobian")
        F.expect_shape(start, (r.shape[0],), "start_index")
        assert torch.allclose(r, r2), "residuals() and linearize().residual differ"
        assert W.shape[-2:] == (m, m)

    core = {3: 1, 6: 1}[m] if measured.ndim == 2 else 2
    times_m = F.tensor_mutations(
        TIMES, core=1, nan=F.WORK, f32=F.WORK, meta=F.RAISE, other_dtypes=F.EITHER, lists=F.EITHER, empty_batch=None
    )
    F.override(times_m, last_dim__1=F.RAISE)
    times_m += [
        F.bad("before t0 (TimeOutOfRange)", TIMES - 1.0),
        F.bad("after t_max", TIMES + 5.0),
        F.work("unsorted", TIMES.flip(0)),
        F.bad("(M, 1)", TIMES[:, None]),
    ]
    measured_m = F.tensor_mutations(
        measured, core=core, nan=F.WORK, f32=F.WORK, meta=F.RAISE, other_dtypes=F.EITHER, lists=F.EITHER, empty_batch=F.RAISE
    )
    if name == "OrientationResidual":
        measured_m += [
            F.work("quaternions (M, 4)", ts.so3.to_quaternion(measured)),
            F.either("zero quaternions (dropped?)", torch.zeros(12, 4, dtype=F64)),
            F.either("not rotations (2R)", 2 * measured),
        ]
    if name == "PoseResidual":
        measured_m += [F.bad("(M, 3, 3) for an SO3xR3 spline", measured[..., :3, :3]), F.either("not SE(3) (2T)", 2 * measured)]
    if name == "PositionResidual":
        measured_m += [
            F.bad("(M, 4) for a 3-D position", torch.cat((measured, measured[:, :1]), -1)),
            F.bad("(M, 2)", measured[:, :2]),
        ]
    eye = torch.eye(m, dtype=F64)
    nonsym = eye.clone()
    nonsym[0, 1] = 0.3
    info_m = [
        F.work("float", 4.0),
        F.work("int", 2),
        F.work("(m,)", torch.arange(1.0, m + 1, dtype=F64)),
        F.same("(m, m) identity", eye, None),
        F.work("(M, m, m)", eye.expand(12, m, m) * 2),
        F.work("(M, m, m) expanded identity", eye.expand(12, m, m)),
        F.bad("NaN", math.nan),
        F.bad("Inf", math.inf),
        F.bad("negative", -1.0),
        F.bad("not symmetric", nonsym),
        F.bad("(m + 1,)", torch.ones(m + 1, dtype=F64)),
        F.bad("(M - 1, m, m)", eye.expand(11, m, m)),
        F.bad("0-d tensor", torch.tensor(2.0)),
        F.bad("str", "eye"),
        F.bad("meta", eye.to("meta")),
        F.either("complex", eye.to(torch.complex64)),
        F.either("list", [1.0] * m),
        F.same("float32", eye.float(), None),
        F.either("bool", True),
        F.work("zero", 0.0),
        F.either("int64 (m,)", torch.ones(m, dtype=torch.long)),
    ]
    muts = {
        "times": times_m,
        "measured": measured_m,
        "information": info_m,
        "loss": [
            F.work("Huber", est.HuberLoss(1.0)),
            F.work("Cauchy", est.CauchyLoss(0.5)),
            F.bad("str", "huber"),
            F.bad("class", est.HuberLoss),
            F.bad("function", lambda s: s),
        ],
        "time_offset": [F.work("'tau'", "tau"), F.bad("'missing'", "missing"), F.either("''", ""), F.either("5", 5)],
        # Parameters the residual uses must have their shape; unused ones are ignored.
        "params": [
            (F.bad if extra else F.work)("bias (4,)", {**PARAMS, "b": torch.zeros(4, dtype=F64)}),
            (F.bad if extra else F.work)("bias (1,)", {**PARAMS, "b": torch.zeros(1, dtype=F64)}),
            (F.bad if extra else F.work)("NaN bias", {**PARAMS, "b": torch.full((3,), math.nan, dtype=F64)}),
            (F.bad if name == "AccelerometerResidual" else F.work)(
                "gravity (2,)", {**PARAMS, "gravity": torch.zeros(2, dtype=F64)}
            ),
            F.either("float32 values", {k: v.float() for k, v in PARAMS.items()}),
            F.work("unused extra", {**PARAMS, "unused": torch.zeros(2)}),
        ],
    }
    if extra:
        muts["bias"] = [F.work("None", None), F.bad("'missing'", "missing"), F.either("5", 5)]
    if name == "AccelerometerResidual":
        muts["gravity"] = [
            F.work("(3,) tensor", PARAMS["gravity"]),
            F.work("list", [0.0, 0.0, 9.81]),
            F.work("float32", PARAMS["gravity"].float()),
            F.bad("NaN tensor", torch.full((3,), math.nan, dtype=F64)),
            F.bad("Inf tensor", torch.tensor([0.0, 0.0, math.inf], dtype=F64)),
            F.bad("(4,)", torch.zeros(4, dtype=F64)),
            F.bad("meta", PARAMS["gravity"].to("meta")),
            F.bad("None", None),
            F.bad("int", 5),
            F.bad("'missing'", "missing"),
        ]
    cases = F.single_slot_cases(entry, fn, base, muts, accept=RESIDUAL_ACCEPT, check=lambda slot, m: check)
    cases.append(
        F.Case(
            entry,
            "time offset tau of shape (2,)",
            lambda: fn(**{**base, "time_offset": "tau", "params": {**PARAMS, "tau": torch.zeros(2, dtype=F64)}}),
            F.RAISE,
            accept=RESIDUAL_ACCEPT,
        )
    )
    # a time offset that pushes the last measurement past t_max: TimeOutOfRange (a ValueError)
    cases.append(
        F.Case(
            entry,
            "time offset out of range",
            lambda: fn(**{**base, "time_offset": "tau", "params": {**PARAMS, "tau": torch.tensor([5.0], dtype=F64)}}),
            F.RAISE,
            accept=RESIDUAL_ACCEPT,
        )
    )
    cases.append(
        F.Case(
            entry,
            "all rows NaN (M = 0 after dropping)",
            lambda: fn(**{**base, "times": torch.full_like(TIMES, math.nan)}),
            F.WORK,
            check=check,
            accept=RESIDUAL_ACCEPT,
        )
    )
    cases.append(
        F.Case(
            entry,
            "M = 0",
            lambda: fn(**{**base, "times": TIMES[:0], "measured": measured[:0]}),
            F.WORK,
            check=check,
            accept=RESIDUAL_ACCEPT,
        )
    )
    cases += F.combination_cases(
        entry,
        fn,
        base,
        {"times": times_m, "measured": measured_m, "information": info_m},
        count=10,
        seed=8,
        accept=RESIDUAL_ACCEPT,
    )
    return cases


RESIDUALS = [
    "OrientationResidual",
    "PositionResidual",
    "PoseResidual",
    "VelocityResidual",
    "AccelerationResidual",
    "GyroscopeResidual",
    "AccelerometerResidual",
]


@pytest.mark.parametrize("name", RESIDUALS)
def test_residual_inputs(name):
    F.assert_clean(F.run_cases(_residual_cases(name)), f"est.{name}")


def _loss_cases():
    cases = []
    for cls in (est.HuberLoss, est.CauchyLoss):

        def fn(scale, cls=cls):
            loss = cls(scale)
            s = torch.tensor([0.0, 0.5, 4.0, 1e6], dtype=F64)
            return loss.rho(s), loss.weight(s)

        muts = [m for m in F.scalar_mutations(1.0, positive=True) if m.label not in ("+Inf", "tiny", "huge")]
        muts += [F.either("+Inf (no robustness)", math.inf), F.work("1e-3", 1e-3), F.work("1e3", 1e3)]
        cases += F.single_slot_cases(f"est.{cls.__name__}", fn, {"scale": 1.0}, {"scale": muts})
    return cases


def test_robust_loss_inputs():
    F.assert_clean(F.run_cases(_loss_cases()), "robust losses")


# ---- estimation: Problem and solve ------------------------------------------------------------------------
def _problem_parts(seed=0):
    truth = _spline("so3", n=8, seed=seed)
    t = torch.linspace(truth.t0, truth.t_max, 20, dtype=F64)
    with torch.no_grad():
        out = truth.evaluate(t, 1)
    start = ts.SO3Spline(
        ts.so3.exp(0.05 * torch.randn(8, 3, generator=torch.Generator().manual_seed(1), dtype=F64)) @ truth.knots,
        order=4,
        dt=0.5,
        t0=0.0,
        trainable=False,
    )
    residuals = [est.OrientationResidual(t, out.value), est.GyroscopeResidual(t[2:-2], out.velocity[2:-2] + 0.01, bias="b")]
    return start, residuals, {"b": torch.zeros(3, dtype=F64)}


def _problem_cases():
    entry = "est.Problem + est.solve"
    start, residuals, params = _problem_parts()

    def fn(
        spline,
        residuals,
        parameters,
        fixed,
        method,
        jacobians,
        derivatives,
        max_iterations,
        initial_damping,
        function_tolerance,
        callback,
    ):
        spline = (
            ts.SO3Spline(spline.knots.clone(), order=4, dt=0.5, t0=0.0, trainable=False)
            if isinstance(spline, ts.SO3Spline) and spline.batch_shape == ()
            else spline
        )
        problem = est.Problem(spline, residuals, parameters, fixed)
        result = est.solve(
            problem,
            method,
            jacobians=jacobians,
            derivatives=derivatives,
            max_iterations=max_iterations,
            initial_damping=initial_damping,
            function_tolerance=function_tolerance,
            callback=callback,
        )
        assert math.isfinite(result.cost) and math.isfinite(result.initial_cost)
        return spline.knots, result.cost, problem.parameters

    base = {
        "spline": start,
        "residuals": residuals,
        "parameters": params,
        "fixed": (),
        "method": "levenberg-marquardt",
        "jacobians": "analytic",
        "derivatives": "recursive",
        "max_iterations": 4,
        "initial_damping": 1e-4,
        "function_tolerance": 1e-10,
        "callback": None,
    }
    gyro_only = [residuals[1]]
    muts = {
        "spline": [
            F.bad("None", None),
            F.bad("batched (2,)", _spline("so3", (2,))),
            F.bad("str", "so3"),
            F.bad("RdSpline (wrong kind for the residuals)", _spline("rd")),
            F.bad("nn.Linear", torch.nn.Linear(2, 2)),
        ],
        "residuals": [
            F.bad("empty", []),
            F.bad("None", None),
            F.bad("[1, 2]", [1, 2]),
            F.bad("str", "abc"),
            F.same("tuple", tuple(residuals), residuals),
            F.same("generator", (r for r in residuals), residuals),
            F.work("gyroscope only (bias + orientation from 4 iterations)", gyro_only),
            F.work("plus an empty block", residuals + [est.GyroscopeResidual(TIMES[:0], torch.zeros(0, 3, dtype=F64))]),
        ],
        "parameters": [
            F.bad("missing b", {}),
            F.bad("None", None),
            F.bad("list", [torch.zeros(3)]),
            F.bad("NaN", {"b": torch.full((3,), math.nan)}),
            F.bad("str value", {"b": "zero"}),
            F.bad("(4,)", {"b": torch.zeros(4, dtype=F64)}),
            F.bad("meta", {"b": torch.zeros(3, device="meta")}),
            F.same("float32", {"b": torch.zeros(3)}, params),
            F.same("int64", {"b": torch.zeros(3, dtype=torch.long)}, params),
            F.same("list value", {"b": [0.0, 0.0, 0.0]}, params),
            F.same("(1, 3)", {"b": torch.zeros(1, 3, dtype=F64)}, params),
            F.either("complex", {"b": torch.zeros(3, dtype=torch.complex64)}),
            F.work("extra unused", {**params, "x": torch.ones(2)}),
        ],
        "fixed": [
            F.work("['b']", ["b"]),
            F.bad("['nope']", ["nope"]),
            F.either("'bb' (a str, iterated as {'b'})", "bb"),
            F.bad("'gravity' (a str, iterated as letters)", "gravity"),
            F.bad("None", None),
            F.bad("5", 5),
        ],
        "method": [F.work("'gauss-newton'", "gauss-newton")] + F.choice_mutations("levenberg-marquardt"),
        "jacobians": [F.work("'autograd'", "autograd")] + F.choice_mutations("analytic"),
        "derivatives": [F.bad("'product' with analytic Jacobians", "product")] + F.choice_mutations("recursive"),
        "max_iterations": [
            F.work("0", 0),
            F.work("1", 1),
            F.bad("-1", -1),
            F.bad("2.5", 2.5),
            F.bad("'4'", "4"),
            F.bad("None", None),
            F.same("numpy int64", np.int64(4), 4),
            F.either("True", True),
        ],
        "initial_damping": [
            F.work("0", 0.0),
            F.work("1e6", 1e6),
            F.bad("-1", -1.0),
            F.bad("NaN", math.nan),
            F.bad("Inf", math.inf),
            F.bad("str", "1e-4"),
            F.bad("None", None),
        ],
        "function_tolerance": [F.work("0", 0.0), F.either("NaN", math.nan), F.either("-1", -1.0), F.bad("str", "x")],
        "callback": [F.work("a function", lambda log: None), F.bad("int", 5), F.bad("str", "print")],
    }
    cases = F.single_slot_cases(entry, fn, base, muts, accept=SOLVE_ACCEPT, rtol=1e-9)
    cases.append(
        F.Case(
            entry,
            "Gauss-Newton on an unobservable problem (no measurements)",
            lambda: fn(
                **{
                    **base,
                    "residuals": [est.GyroscopeResidual(TIMES[:0], torch.zeros(0, 3, dtype=F64))],
                    "parameters": {},
                    "method": "gauss-newton",
                }
            ),
            F.EITHER,
            accept=SOLVE_ACCEPT,
        )
    )
    cases.append(F.Case(entry, "solve(None)", lambda: est.solve(None), F.RAISE, accept=SOLVE_ACCEPT))
    cases.append(F.Case(entry, "solve('problem')", lambda: est.solve("problem"), F.RAISE, accept=SOLVE_ACCEPT))
    return cases


def test_problem_and_solve_inputs():
    F.assert_clean(F.run_cases(_problem_cases()), "est.Problem + est.solve")
