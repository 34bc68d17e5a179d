"""Bad-input cases of the native operators, run in a child process (see test_native_bounds.py).

Every case is a function that calls a native operator (or the public class above one) with one
malformed argument; before the fixes these crashed the process (SIGSEGV, SIGFPE), hung (2⁴⁰
queries), or returned uninitialized or out-of-bounds memory. Each case is listed with the exception
type it must raise and the words its message must contain (the argument's name).

``python -m tests.reliability.native_bounds_cases NAME ...`` runs the named cases in order and
prints one JSON line per case: ``{"start": name}`` before the call and ``{"name": ..., "outcome":
...}`` after it, so that the parent can attribute a crash to the case that started and did not
finish. A per-case watchdog (faulthandler, a C-level thread: it fires even while a C++ loop runs)
ends the process with exit code 1 if one case runs longer than ``CASE_TIMEOUT_S``.
"""

from __future__ import annotations

import faulthandler
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass

import torch

CASE_TIMEOUT_S = 20.0
F64, F32, LONG = torch.float64, torch.float32, torch.long
EMPTY = torch.empty(0, dtype=LONG)
INT64_MAX = 2**63 - 1


@dataclass(frozen=True)
class Case:
    fn: Callable[[], object]
    raises: type[BaseException] | None  # None: the call must return normally
    words: tuple[str, ...] = ()  # substrings of the message


CASES: dict[str, Case] = {}


def case(raises: type[BaseException] | None, *words: str):
    def register(fn):
        CASES[fn.__name__] = Case(fn, raises, words)
        return fn

    return register


def ops():
    import torchspline  # noqa: F401  (loads the extension, registers the fake kernels)

    return torch.ops.torchspline


def coefficients(order=4, rows=3, cumulative=True, dtype=F64):
    from torchspline import basis

    return basis.coefficient_stack(order, rows - 1, cumulative=cumulative, dtype=dtype, device="cpu")


def so3_inputs(Bk=1, N=6, Bq=1, M=3, dtype=F64):
    """SO(3) knots (group id 0), knot differences, start (all segment 0) and u."""
    X = torch.eye(3, dtype=dtype).expand(Bk, N, 3, 3).contiguous()
    d = torch.zeros(Bk, N - 1, 3, dtype=dtype)
    start = torch.zeros(Bq, M, dtype=LONG)
    u = torch.full((Bq, M), 0.5, dtype=dtype)
    return X, d, start, u


def normal_inputs(N=8, D=3, k=4, m=2, M=3, E=0):
    """normal_add's arguments for a system of N knots of tangent size D, order k, E extras."""
    n = N * D
    band, B, C = torch.zeros(k * D, n, dtype=F64), torch.zeros(n, E, dtype=F64), torch.zeros(E, E, dtype=F64)
    g, ge = torch.zeros(n, dtype=F64), torch.zeros(E, dtype=F64)
    start = torch.arange(M, dtype=LONG) % (N - k + 1)
    J = torch.randn(M, k, m, D, dtype=F64)
    Je = torch.randn(M, m, E, dtype=F64) if E else torch.zeros(0, dtype=F64)
    r, W = torch.randn(M, m, dtype=F64), torch.eye(m, dtype=F64).expand(1, m, m).contiguous()
    return [band, B, C, g, ge, start, J, Je, r, W, EMPTY]


# Wraps batch·M·per around 2⁶⁴ to 2 for M = 1, per = 3: the cotangent check passed with a 2-entry
# cotangent and the loop then read 6·10¹⁸ queries of it (SIGSEGV).
WRAPPING_BATCH = (2**64 + 2) // 3


# ---- 1. lie_jacobians: the pullback's last two dimensions ------------------------------------------
@case(RuntimeError, "pullback must be contiguous (Bk, N-1, D, D) = (1, 5, 3, 3)")
def jacobians_pullback_1x1():
    X, d, start, u = so3_inputs()
    K = torch.zeros(1, 5, 1, 1, dtype=F64)  # must be (1, 5, 3, 3): read 9 entries per window of 1
    return ops().lie_jacobians(0, X, d, K, start, u, coefficients(), 2, 1, EMPTY, EMPTY)


@case(RuntimeError, "pullback must be contiguous (Bk, N-1, D, D) = (1, 5, 3, 3)")
def jacobians_pullback_3x1():
    X, d, start, u = so3_inputs()
    return ops().lie_jacobians(0, X, d, torch.zeros(1, 5, 3, 1, dtype=F64), start, u, coefficients(), 0, 1, EMPTY, EMPTY)


# ---- 2. normal_add: tangent size D = 0 (and k = 0) ------------------------------------------------
@case(RuntimeError, "J must be (M, k, m, D)", "D = 0")
def normal_add_tangent_size_0():
    args = normal_inputs(N=10, D=0)  # band (0, 0); n % D, n / D divided by zero (SIGFPE)
    args[0] = torch.zeros(0, 10, dtype=F64)
    ops().normal_add(*args)


@case(RuntimeError, "J must be (M, k, m, D)", "k = 0")
def normal_add_order_0():
    args = normal_inputs(N=10, D=3, k=0)
    ops().normal_add(*args)


@case(RuntimeError, "J", "k·D")
def normal_add_order_times_tangent_size_overflows():
    # J (0, 2³², 0, 2³²): no entries, but k·D = 2⁶⁴ wrapped to 0 = band.size(0); the column scan
    # looped k·D = 2⁶⁴ times (a hang).
    args = normal_inputs(N=10, D=3, M=0)
    args[0], args[1], args[3] = torch.zeros(0, 0, dtype=F64), torch.zeros(0, 0, dtype=F64), torch.zeros(0, dtype=F64)
    args[6] = torch.empty_strided((0, 2**32, 0, 2**32), (1, 1, 1, 1), dtype=F64)  # no entries: contiguous
    args[8], args[9] = torch.zeros(0, 0, dtype=F64), torch.zeros(1, 0, 0, dtype=F64)
    ops().normal_add(*args)


def _add_one_block(normal, tangent_size: int) -> None:
    """One residual (2 rows, order 4) at knot 0 whose knot Jacobian has ``tangent_size`` columns."""
    normal.add(
        torch.zeros(1, dtype=LONG),
        torch.zeros(1, 4, 2, tangent_size, dtype=F64),
        torch.zeros(1, 2, dtype=F64),
        torch.eye(2, dtype=F64)[None],
    )


@case(ValueError, "knot_dim", "0")
def public_normal_equations_knot_dim_0():
    import torchspline.estimation as est

    _add_one_block(est.BandedNormalEquations(num_knots=10, knot_dim=0, order=4, num_extra=0), tangent_size=0)


@case(ValueError, "order", "0")
def public_normal_equations_order_0():
    import torchspline.estimation as est

    est.BandedNormalEquations(num_knots=10, knot_dim=3, order=0, num_extra=0)


@case(ValueError, "num_extra", "-1")
def public_normal_equations_negative_extra():
    import torchspline.estimation as est

    est.BandedNormalEquations(num_knots=10, knot_dim=3, order=4, num_extra=-1)


@case(ValueError, "num_knots", "-5")
def public_normal_equations_negative_knots():
    import torchspline.estimation as est

    est.BandedNormalEquations(num_knots=-5, knot_dim=3, order=4, num_extra=0)


@case(ValueError, "knot_jacobian", "D = 3")
def public_add_wrong_tangent_size():
    import torchspline as ts
    import torchspline.estimation as est

    ts.set_kernels("native")
    _add_one_block(est.BandedNormalEquations(num_knots=10, knot_dim=3, order=4, num_extra=0), tangent_size=6)


# ---- 3. normal_add: a start index near INT64_MAX (s + k overflowed past the bounds test) ----------
@case(RuntimeError, "residual 0 starts at knot 9223372036854775806", "outside 0 … 4")
def normal_add_start_near_int64_max():
    args = normal_inputs(N=8, D=3, k=4, M=1)
    args[5] = torch.tensor([INT64_MAX - 1])
    ops().normal_add(*args)


def _public_add_start(kernels: str):
    import torchspline as ts
    import torchspline.estimation as est

    ts.set_kernels(kernels)
    normal = est.BandedNormalEquations(num_knots=8, knot_dim=3, order=4, num_extra=0)
    _, _, _, _, _, _, J, _, r, W, _ = normal_inputs(N=8, D=3, k=4, M=2)
    normal.add(torch.tensor([0, INT64_MAX - 1]), J, r, W)


@case(RuntimeError, "residual 1 starts at knot 9223372036854775806", "outside 0 … 4")
def public_add_start_near_int64_max_native():
    _public_add_start("native")


@case(RuntimeError, "residual 1 starts at knot 9223372036854775806", "outside 0 … 4")
def public_add_start_near_int64_max_torch():
    _public_add_start("torch")  # was an IndexError from index_add_


@case(RuntimeError, "residual 0 starts at knot -1", "outside 0 … 4")
def public_add_negative_start_torch():
    import torchspline as ts
    import torchspline.estimation as est

    ts.set_kernels("torch")
    normal = est.BandedNormalEquations(num_knots=8, knot_dim=3, order=4, num_extra=0)
    _, _, _, _, _, _, J, _, r, W, _ = normal_inputs(N=8, D=3, k=4, M=1)
    normal.add(torch.tensor([-1]), J, r, W)  # was accepted: index_add_ at a negative offset wraps


# ---- 4. batch not tied to the tensors --------------------------------------------------------------
@case(RuntimeError, "batch 1099511627776", "knot batch 1", "time batch 1")
def lie_forward_batch_unbacked():
    X, d, start, u = so3_inputs(M=1)
    return ops().lie_forward(0, X, d, start, u, coefficients(), 0, 2**40, EMPTY, EMPTY)  # 2⁴⁰ queries


@case(RuntimeError, "batch", "knot batch 1", "time batch 1")
def lie_backward_batch_wraps_the_cotangent_check():
    X, d, start, u = so3_inputs(M=1)
    g_velocity = torch.zeros(2, dtype=F64)
    return ops().lie_backward(0, X, d, start, u, coefficients(rows=3), 1, None, g_velocity, None, None, False, True,
                              WRAPPING_BATCH, EMPTY, EMPTY)  # fmt: skip


@case(RuntimeError, "batch 1099511627776", "knot batch 1")
def lie_jacobians_batch_unbacked():
    X, d, start, u = so3_inputs(M=1)
    K = torch.zeros(1, 5, 3, 3, dtype=F64)
    return ops().lie_jacobians(0, X, d, K, start, u, coefficients(rows=1), 0, 2**40, EMPTY, EMPTY)


@case(RuntimeError, "batch 1099511627776", "knot batch 1")
def rd_forward_batch_unbacked():
    _, _, start, u = so3_inputs(M=1)
    P = torch.zeros(1, 6, 0, dtype=F64)  # no output entries: the 2⁴⁰ queries only ran the loop (a hang)
    return ops().rd_forward(P, start, u, coefficients(rows=1, cumulative=False), 0, 2**40, EMPTY, EMPTY)


@case(RuntimeError, "batch", "knot batch 1")
def rd_backward_batch_wraps_the_cotangent_check():
    _, _, start, u = so3_inputs(M=1)
    P = torch.zeros(1, 6, 3, dtype=F64)
    grads = [torch.zeros(2, dtype=F64)]
    return ops().rd_backward(P, start, u, coefficients(rows=2, cumulative=False), 0, grads, False, True, WRAPPING_BATCH,
                             EMPTY, EMPTY)  # fmt: skip


@case(RuntimeError, "batch", "knot_batch map")
def lie_forward_batch_with_a_map_of_another_length():
    X, d, start, u = so3_inputs(Bk=2, M=1)
    return ops().lie_forward(0, X, d, start, u, coefficients(), 0, 3, torch.tensor([0, 1]), EMPTY)


@case(None)
def rd_forward_empty_points_of_a_huge_batch():
    """Valid: 2⁶⁰ trajectories of R⁰ (no memory): empty outputs at once, not 2⁶⁰ loop iterations."""
    _, _, start, u = so3_inputs(M=1)
    P = torch.zeros(2**60, 6, 0, dtype=F64)
    (value,) = ops().rd_forward(P, start, u, coefficients(rows=1, cumulative=False), 0, 2**60, EMPTY, EMPTY)
    assert value.shape == (2**60, 1, 0), value.shape
    g_points, _ = ops().rd_backward(P, start, u, coefficients(rows=2, cumulative=False), 0,
                                    [torch.zeros(2**60, 1, 0, dtype=F64)], False, True, 2**60, EMPTY, EMPTY)  # fmt: skip
    assert g_points.shape == P.shape


@case(RuntimeError, "segment indices outside")
def rd_forward_empty_points_still_checks_the_segments():
    _, _, start, u = so3_inputs(M=1)
    P = torch.zeros(2**60, 6, 0, dtype=F64)
    ops().rd_forward(P, start + 7, u, coefficients(rows=1, cumulative=False), 0, 2**60, EMPTY, EMPTY)


# ---- 5. meta tensors mixed with CPU tensors (the fake kernels ran and returned CPU garbage) -------
def _meta(x):
    return x.to("meta")


@case(RuntimeError, "start", "meta", "cpu")
def lie_forward_meta_start():
    X, d, start, u = so3_inputs()
    return ops().lie_forward(0, X, d, _meta(start), u, coefficients(), 2, 1, EMPTY, EMPTY)


@case(RuntimeError, "differences", "meta", "cpu")
def lie_forward_meta_knots():
    X, d, start, u = so3_inputs()
    return ops().lie_forward(0, _meta(X), d, start, u, coefficients(), 2, 1, EMPTY, EMPTY)


@case(RuntimeError, "knot_batch", "meta")
def lie_forward_meta_knot_map():
    X, d, start, u = so3_inputs(Bk=2)
    return ops().lie_forward(0, X, d, start, u, coefficients(), 0, 2, _meta(torch.tensor([0, 1])), EMPTY)


@case(RuntimeError, "grad_velocity", "meta")
def lie_backward_meta_cotangent():
    X, d, start, u = so3_inputs()
    return ops().lie_backward(0, X, d, start, u, coefficients(rows=3), 1, None, _meta(torch.zeros(1, 3, 3, dtype=F64)),
                              None, None, True, True, 1, EMPTY, EMPTY)  # fmt: skip


@case(RuntimeError, "pullback", "meta")
def lie_jacobians_meta_pullback():
    X, d, start, u = so3_inputs()
    K = _meta(torch.zeros(1, 5, 3, 3, dtype=F64))
    return ops().lie_jacobians(0, X, d, K, start, u, coefficients(), 2, 1, EMPTY, EMPTY)


@case(RuntimeError, "u", "meta")
def rd_forward_meta_u():
    _, _, start, u = so3_inputs()
    P = torch.zeros(1, 6, 3, dtype=F64)
    return ops().rd_forward(P, start, _meta(u), coefficients(cumulative=False), 2, 1, EMPTY, EMPTY)


@case(RuntimeError, "grads", "meta")
def rd_backward_meta_cotangent():
    _, _, start, u = so3_inputs()
    P = torch.zeros(1, 6, 3, dtype=F64)
    grads = [torch.zeros(1, 3, 3, dtype=F64), _meta(torch.zeros(1, 3, 3, dtype=F64))]
    return ops().rd_backward(P, start, u, coefficients(rows=3, cumulative=False), 1, grads, True, True, 1, EMPTY, EMPTY)


@case(RuntimeError, "u", "float32", "float64")
def lie_forward_meta_dtype():
    X, d, start, u = (_meta(x) for x in so3_inputs())
    return ops().lie_forward(0, X, d, start, u.float(), _meta(coefficients()), 2, 1, _meta(EMPTY), _meta(EMPTY))


@case(RuntimeError, "start", "long")
def rd_forward_meta_start_dtype():
    _, _, start, u = (_meta(x) for x in so3_inputs())
    P = _meta(torch.zeros(1, 6, 3, dtype=F64))
    return ops().rd_forward(P, start.int(), u, _meta(coefficients(cumulative=False)), 2, 1, _meta(EMPTY), _meta(EMPTY))


# ---- normal_add: aliased outputs -------------------------------------------------------------------
@case(RuntimeError, "band", "g_knots", "overlap")
def normal_add_gradient_is_a_row_of_the_band():
    args = normal_inputs()
    args[3] = args[0][0]  # g_knots = band[0]: the same memory
    ops().normal_add(*args)


@case(RuntimeError, "B", "C", "overlap")
def normal_add_B_is_C():
    args = normal_inputs(N=2, D=2, k=2, E=4)  # n = E = 4
    args[2] = args[1]
    ops().normal_add(*args)


@case(RuntimeError, "g_knots", "r", "overlap")
def normal_add_output_aliases_an_input():
    args = normal_inputs(N=8, D=3, M=3, m=2)  # n = 24
    args[8] = args[3][:6].view(3, 2)  # r is the start of g_knots
    ops().normal_add(*args)


# ---- the per-call operators of knot_ops.cpp ------------------------------------------------------
@case(RuntimeError, "base", "does not match")
def lie_retract_base_of_other_knots():
    return ops().lie_retract(0, torch.zeros(1, 6, 3, dtype=F64), torch.eye(3, dtype=F64).expand(1, 5, 3, 3).contiguous())


@case(RuntimeError, "delta", "(Bk, N, 3)")
def lie_retract_wrong_tangent_size():
    return ops().lie_retract(0, torch.zeros(1, 6, 6, dtype=F64), None)


@case(RuntimeError, "base", "must be Double")
def lie_retract_base_of_another_dtype():
    return ops().lie_retract(0, torch.zeros(1, 6, 3, dtype=F64), torch.eye(3, dtype=F32).expand(1, 6, 3, 3).contiguous())


@case(RuntimeError, "grad", "shaped like knots")
def lie_retract_backward_grad_of_another_shape():
    X = torch.eye(4, dtype=F64).expand(2, 6, 4, 4).contiguous()
    return ops().lie_retract_backward(1, torch.zeros(2, 6, 6, dtype=F64), X, torch.zeros(2, 5, 4, 4, dtype=F64))


@case(RuntimeError, "delta", "(Bk, N, D) = (2, 6, 6)")
def lie_retract_backward_delta_of_other_knots():
    X = torch.eye(4, dtype=F64).expand(2, 6, 4, 4).contiguous()
    return ops().lie_retract_backward(1, torch.zeros(1, 6, 6, dtype=F64), X, torch.zeros(2, 6, 4, 4, dtype=F64))


@case(RuntimeError, "knots", "contiguous (Bk, N, 3, 3)")
def lie_differences_knots_of_another_group():
    return ops().lie_differences(0, torch.eye(4, dtype=F64).expand(1, 6, 4, 4).contiguous())


@case(RuntimeError, "no knots")
def lie_differences_without_knots():
    return ops().lie_differences(0, torch.zeros(1, 0, 3, 3, dtype=F64))


@case(RuntimeError, "knots", "not contiguous")
def lie_check_non_contiguous_knots():
    return ops().lie_check(0, torch.eye(3, dtype=F64).expand(1, 6, 3, 3))


@case(RuntimeError, "unknown group id")
def lie_check_unknown_group():
    return ops().lie_check(7, torch.eye(3, dtype=F64).expand(1, 6, 3, 3).contiguous())


@case(RuntimeError, "3 knots, order 4")
def locate_fewer_knots_than_the_order():
    return ops().locate(torch.zeros(5, dtype=F64), 0.0, 0.1, 3, 4, 0.0, 0.0, True)


@case(RuntimeError, "float32 or float64")
def locate_integer_times():
    return ops().locate(torch.zeros(5, dtype=LONG), 0.0, 0.1, 8, 4, 0.5, 0.0, True)


@case(RuntimeError, "dt must be positive")
def locate_zero_spacing():
    return ops().locate(torch.zeros(5, dtype=F64), 0.0, 0.0, 8, 4, 0.5, 0.0, True)


@case(ValueError, "non-finite")
def locate_nan_times_even_unchecked():
    return ops().locate(torch.tensor([0.1, float("nan")], dtype=F64), 0.0, 0.1, 8, 4, 0.5, 0.0, False)


@case(None)
def locate_huge_times_unchecked_are_clamped():
    start, u = ops().locate(torch.tensor([-1e300, 1e300], dtype=F64), 0.0, 0.1, 8, 4, 0.5, 0.0, False)
    assert start.tolist() == [0, 4] and u.tolist() == [0.0, 1.0], (start, u)


@case(RuntimeError, "base", "meta")
def lie_retract_meta_base():
    return ops().lie_retract(0, torch.zeros(1, 6, 3, dtype=F64), _meta(torch.eye(3, dtype=F64).expand(1, 6, 3, 3)))


def run(names: list[str]) -> None:
    torch.set_num_threads(1)
    for name in names:
        print(json.dumps({"start": name}), flush=True)
        expected = CASES[name]
        faulthandler.dump_traceback_later(CASE_TIMEOUT_S, exit=True)
        try:
            expected.fn()
        except BaseException as error:  # reported to the parent, which judges it
            result = {"outcome": "raised", "type": type(error).__name__, "message": str(error)}
        else:
            result = {"outcome": "returned"}
        finally:
            faulthandler.cancel_dump_traceback_later()
        print(json.dumps({"name": name, **result}), flush=True)


if __name__ == "__main__":
    run(sys.argv[1:] or list(CASES))
