"""Malformed inputs to every public function of ``ts.so3`` and ``ts.se3``, and to
``ts.basis.blending_matrix`` (part 3 of the Reliability issue; harness in ``fuzz.py``).

Contract checked, per function, for each argument mutated alone and in seeded combinations with
layout changes of the other argument:

- accepted exceptions: ``ValueError`` and ``TypeError`` only;
- wrong shapes (last dimension dropped / added / resized, 0-d), Python scalars, None and strings
  must raise;
- non-contiguous, stride-0 expanded, transposed-stride and requires-grad inputs must give the
  contiguous result; an empty batch must work; Python lists and numpy arrays may raise TypeError
  or must give the tensor result;
- float32 inputs work; float16 / bfloat16 / int / bool / complex inputs may raise TypeError or
  must return a finite result of the right shape;
- NaN/Inf entries propagate (these are unchecked elementwise ops) but must not contaminate the
  other batch rows;
- a lone meta tensor may work (shape only) or raise; a meta tensor next to a CPU tensor must raise.

Documented exceptions to "finite in, finite out": ``so3.from_quaternion`` of a zero quaternion
(the docstring requires q ≠ 0) — allowed to return NaN here.
"""

from __future__ import annotations

import math

import pytest
import torch

import torchspline as ts

from . import fuzz as F

F64 = torch.float64
G = torch.Generator().manual_seed(20240611)


def _tangents(n, dim):
    """Tangents with angles in (0.1, 2.5) rad (inside every function's regular domain)."""
    w = torch.randn(n, 3, generator=G, dtype=F64)
    w = w / w.norm(dim=-1, keepdim=True) * torch.linspace(0.1, 2.5, n, dtype=F64)[:, None]
    if dim == 3:
        return w
    return torch.cat((torch.randn(n, 3, generator=G, dtype=F64), w), dim=-1)


VEC3 = _tangents(5, 3)
VEC6 = _tangents(5, 6)
ROT = ts.so3.exp(VEC3)
MAT33 = torch.randn(5, 3, 3, generator=G, dtype=F64)
SE3 = ts.se3.exp(VEC6)
QUAT = torch.randn(5, 4, generator=G, dtype=F64)
POS = torch.randn(5, 3, generator=G, dtype=F64)

# name, input slots [(slot, base value, core ndim, extra mutations)], output core shape
SO3_OPS = {
    "exp": ([("phi", VEC3)], (3, 3)),
    "log": ([("R", ROT)], (3,)),
    "hat": ([("phi", VEC3)], (3, 3)),
    "vee": ([("W", ts.so3.hat(VEC3))], (3,)),
    "inverse": ([("R", ROT)], (3, 3)),
    "adjoint": ([("R", ROT)], (3, 3)),
    "bracket": ([("a", VEC3), ("b", VEC3.flip(0))], (3,)),
    "left_jacobian": ([("phi", VEC3)], (3, 3)),
    "left_jacobian_inv": ([("phi", VEC3)], (3, 3)),
    "right_jacobian": ([("phi", VEC3)], (3, 3)),
    "right_jacobian_inv": ([("phi", VEC3)], (3, 3)),
    "from_quaternion": ([("q", QUAT)], (3, 3)),
    "to_quaternion": ([("R", ROT)], (4,)),
    "project": ([("M", MAT33)], (3, 3)),
}
SE3_OPS = {
    "exp": ([("xi", VEC6)], (4, 4)),
    "log": ([("T", SE3)], (6,)),
    "hat": ([("xi", VEC6)], (4, 4)),
    "vee": ([("X", ts.se3.hat(VEC6))], (6,)),
    "inverse": ([("T", SE3)], (4, 4)),
    "adjoint": ([("T", SE3)], (6, 6)),
    "ad": ([("xi", VEC6)], (6, 6)),
    "bracket": ([("a", VEC6), ("b", VEC6.flip(0))], (6,)),
    "left_jacobian": ([("xi", VEC6)], (6, 6)),
    "left_jacobian_inv": ([("xi", VEC6)], (6, 6)),
    "right_jacobian": ([("xi", VEC6)], (6, 6)),
    "right_jacobian_inv": ([("xi", VEC6)], (6, 6)),
    "q_matrix": ([("xi", VEC6)], (3, 3)),
    "from_rotation_translation": ([("R", ROT), ("p", POS)], (4, 4)),
}
MATRIX_SLOTS = {"R", "T", "W", "X", "M"}  # (.., n, n) inputs; the others are vectors


def _domain_mutations(module, name, slot, x):
    """Inputs outside the functions' intended domain that are still well-formed."""
    muts = []
    if slot in ("R", "T") and name != "from_rotation_translation":
        scaled = x.clone()
        scaled[..., :3, :3] *= 2.0
        muts.append(F.either("not a rotation (2R)", scaled))
        muts.append(F.either("random matrix", torch.randn(x.shape, generator=G, dtype=F64)))
    if slot == "q":
        muts.append(F.either("zero quaternion (documented: must be nonzero)", torch.zeros_like(x), finite=False))
        muts.append(F.same("unnormalized", x * 3.0, x))
    if slot in ("phi", "xi") and "jacobian_inv" not in name:
        muts.append(F.work("zero tangent", torch.zeros_like(x)))
        muts.append(F.work("angle pi", x / x[..., -3:].norm(dim=-1, keepdim=True) * math.pi))
    return muts


def _cases(module_name: str, name: str):
    module = getattr(ts, module_name)
    slots, out_core = (SO3_OPS if module_name == "so3" else SE3_OPS)[name]
    fn_raw = getattr(module, name)
    base = {slot: x for slot, x in slots}
    names = [slot for slot, _ in slots]
    entry = f"ts.{module_name}.{name}"

    def fn(**kw):
        return fn_raw(*(kw[n] for n in names))

    def check(result, args):
        batches = [F.shape_of(args[n])[: len(F.shape_of(args[n])) - (2 if n in MATRIX_SLOTS else 1)] for n in names]
        F.expect_shape(result, torch.broadcast_shapes(*batches) + out_core)

    clean = fn(**base)
    mutations = {}
    for slot, x in slots:
        core = 2 if slot in MATRIX_SLOTS else 1
        alone = len(slots) == 1
        # With two arguments, an empty batch (0,) against the other's (4,) does not broadcast.
        muts = F.tensor_mutations(
            x,
            core=core,
            nan=F.WORK,
            meta=F.EITHER if alone else F.RAISE,
            f32=F.WORK if alone else F.EITHER,
            empty_batch=F.WORK if alone else F.RAISE,
        )
        for m in muts:
            if m.label.endswith("entry"):  # NaN/Inf: propagate, but only into the row that holds it
                m.check_rows = True
        mutations[slot] = muts + _domain_mutations(module, name, slot, x)

    def make_check(m_args, rows_only):
        def _check(result):
            check(result, m_args)
            if rows_only:
                assert isinstance(result, torch.Tensor) and torch.equal(result[1:], clean[1:]), (
                    "a NaN/Inf in row 0 changed the other rows"
                )

        return _check

    cases = F.single_slot_cases(
        entry, fn, base, mutations, check=lambda slot, m: make_check({**base, slot: m.value}, getattr(m, "check_rows", False))
    )
    for case in F.combination_cases(entry, fn, base, mutations, count=8, seed=1):
        cases.append(case)  # checks: finiteness and reference only (shapes follow from the reference)
    return cases


OPS = [("so3", n) for n in SO3_OPS] + [("se3", n) for n in SE3_OPS]


@pytest.mark.parametrize("module_name, name", OPS, ids=[f"{m}.{n}" for m, n in OPS])
def test_lie_function_inputs(module_name, name):
    report = F.run_cases(_cases(module_name, name))
    F.assert_clean(report, f"ts.{module_name}.{name}")


# ---- ts.basis.blending_matrix ------------------------------------------------------------------------
def _basis_cases():
    entry = "ts.basis.blending_matrix"

    def fn(order, cumulative, derivative, dtype, device):
        return ts.basis.blending_matrix(order, cumulative=cumulative, derivative=derivative, dtype=dtype, device=device)

    def check_for(args):
        def check(out):
            k = int(args["order"])
            F.expect_shape(out, (k, k))
            assert out.is_floating_point(), f"dtype {out.dtype}: the fractional entries were truncated"

        return check

    base = {"order": 4, "cumulative": False, "derivative": 1, "dtype": F64, "device": None}
    muts = {
        "order": F.override(F.int_mutations(4, low=2), numpy_int64=F.EITHER) + [F.work("2", 2), F.work("9", 9)],
        "derivative": F.override(F.int_mutations(1, low=0), numpy_int64=F.EITHER)
        + [F.work("0", 0), F.work("3", 3), F.either("k (all zero)", 4)],
        "cumulative": [F.work("True", True), F.either("1", 1), F.either("'yes'", "yes")],
        "dtype": [
            F.work("float32", torch.float32),
            F.either("float16", torch.float16),
            F.either("int64 (entries truncated?)", torch.int64),
            F.bad("'float64' (a str)", "float64"),
            F.either("None", None),
        ],
        "device": [F.work("'cpu'", "cpu"), F.either("'meta'", "meta"), F.bad("'nodevice'", "nodevice"), F.bad("5.5", 5.5)],
    }
    return F.single_slot_cases(
        entry,
        fn,
        base,
        muts,
        check=lambda slot, m: check_for({**base, slot: m.value}) if slot != "order" or isinstance(m.value, int) else None,
    )


def test_basis_inputs():
    F.assert_clean(F.run_cases(_basis_cases()), "ts.basis.blending_matrix")
