"""A small malformed-input fuzzing harness (no test functions here; see test_fuzz_*.py).

A :class:`Case` is one call of a public entry point with one or more of its arguments mutated,
and an expectation:

- ``RAISE``  — the input is invalid: the call must raise one of the accepted (documented)
  exception types, within the time limit;
- ``WORK``   — the input is valid but unusual (M = 0, an empty batch): the call must return a
  valid result (finite where the inputs are finite, the right shapes, dtype and device);
- ``SAME``   — the input is a different layout of a valid input (non-contiguous, expanded with
  stride 0, a requires-grad copy, a Python list …): the call must work and match the result for
  the contiguous reference input (to a tight tolerance; bitwise mismatches are recorded as notes);
- ``EITHER`` — raise an accepted exception or return a valid result (and, when a reference is
  given, match it).

Whatever the expectation, the call must never raise another exception type (IndexError,
AttributeError, RuntimeError from torch internals, NotImplementedError …), hang (each call runs
under a SIGALRM timer), or return NaN/Inf from finite inputs.

Besides those hard failures the harness records *notes*: accepted exceptions that were not raised
by a ``raise`` statement in torchspline (an accidental ``ValueError: too many values to unpack``,
a ``TypeError`` from inside torch), and bitwise differences for layout changes that are within
tolerance. Set ``TORCHSPLINE_FUZZ_STRICT=1`` to make the first kind fail too.

Mutations are generated per argument slot (:func:`tensor_mutations` plus entry-specific lists),
one slot at a time exhaustively, and then in seeded random combinations: one mutation of one slot
together with layout mutations (``SAME``) of other slots — a layout change must not change the
outcome of any other mutation, errors included.
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import faulthandler
import math
import os
import random
import signal
import sys
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

import torchspline

RAISE, WORK, SAME, EITHER = "raise", "work", "same", "either"
ACCEPT = (ValueError, TypeError)
PACKAGE_DIR = Path(torchspline.__file__).resolve().parent
STRICT = os.environ.get("TORCHSPLINE_FUZZ_STRICT", "") not in ("", "0")
CALL_TIMEOUT_S = 10.0


class CallTimeout(BaseException):
    """Raised by the SIGALRM handler inside a call that ran past its time limit (a BaseException so
    that library code catching Exception cannot swallow it)."""


@contextlib.contextmanager
def time_limit(seconds: float):
    """Interrupt the block after ``seconds`` (SIGALRM; main thread only). A call stuck inside C code
    cannot be interrupted by a signal handler, so a faulthandler watchdog dumps all stacks and exits
    the process after 6× the limit rather than let the test run hang."""

    def handler(signum, frame):
        raise CallTimeout(f"call did not return within {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, handler)
    faulthandler.dump_traceback_later(6 * seconds, exit=True)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        faulthandler.cancel_dump_traceback_later()
        signal.signal(signal.SIGALRM, previous)


# ---- cases ---------------------------------------------------------------------------------------
@dataclass
class Mut:
    """One mutation of one argument slot: the value to pass, the expectation, and for SAME/EITHER
    the equivalent reference value (None: no reference comparison)."""

    label: str
    value: Any
    expect: str
    ref: Any = None
    has_ref: bool = False
    finite: bool = True  # the result must be finite (False for inputs outside the documented domain)


def same(label, value, ref) -> Mut:
    return Mut(label, value, SAME, ref, True)


def either(label, value, ref=None, has_ref=False, finite=True) -> Mut:
    return Mut(label, value, EITHER, ref, has_ref, finite)


def work(label, value, finite=True) -> Mut:
    return Mut(label, value, WORK, finite=finite)


def bad(label, value) -> Mut:
    return Mut(label, value, RAISE)


@dataclass
class Case:
    entry: str
    label: str
    call: Callable[[], Any]
    expect: str
    check: Callable[[Any], None] | None = None  # raises AssertionError for an invalid result
    reference: Callable[[], Any] | None = None
    accept: tuple[type[BaseException], ...] = ACCEPT
    finite: bool = True
    rtol: float | None = None  # None: by dtype (1e-12 float64, 1e-5 float32)


@dataclass
class Report:
    cases: int = 0
    failures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    outcomes: dict[str, int] = field(default_factory=dict)

    def merge(self, other: Report) -> None:
        self.cases += other.cases
        self.failures += other.failures
        self.notes += other.notes
        for k, v in other.outcomes.items():
            self.outcomes[k] = self.outcomes.get(k, 0) + v

    def summary(self, title: str) -> str:
        lines = [
            f"{title}: {self.cases} cases, {len(self.failures)} failures, {len(self.notes)} notes; "
            f"outcomes {dict(sorted(self.outcomes.items()))}"
        ]
        lines += ["  FAIL " + f for f in self.failures]
        lines += ["  note " + n for n in self.notes]
        return "\n".join(lines)


def build_case(
    entry: str,
    label: str,
    fn: Callable,
    slots: dict[str, Mut],
    *,
    check=None,
    accept=ACCEPT,
    rtol=None,
    base: dict[str, Any] | None = None,
) -> Case:
    """A case calling ``fn(**args)`` where args are ``base`` with the mutated slots replaced.

    The expectation combines the slots' expectations: any RAISE → RAISE; else any EITHER → EITHER;
    else any WORK → WORK; else SAME. A reference is built from the slots' reference values when
    every mutated slot has one.
    """
    base = dict(base or {})
    expects = {m.expect for m in slots.values()}
    expect = RAISE if RAISE in expects else EITHER if EITHER in expects else WORK if WORK in expects else SAME
    args = {**base, **{k: m.value for k, m in slots.items()}}
    reference = None
    if expect in (SAME, EITHER) and all(m.expect == SAME or m.has_ref for m in slots.values()):
        ref_args = {**base, **{k: m.ref for k, m in slots.items()}}
        reference = lambda: fn(**ref_args)  # noqa: E731
    return Case(entry, label, lambda: fn(**args), expect, check, reference, accept, all(m.finite for m in slots.values()), rtol)


def single_slot_cases(
    entry, fn, base: dict[str, Any], mutations: dict[str, Iterable[Mut]], *, check=None, rtol_for=None, **kw
) -> list[Case]:
    """One case per mutation of each slot (the other slots at their base values).

    ``check(slot, mutation)`` gives each case its result check (or None); ``rtol_for(slot)`` its
    reference tolerance (or None for the default).
    """
    cases = []
    for slot, muts in mutations.items():
        for m in muts:
            extra = dict(kw)
            if rtol_for is not None:
                extra["rtol"] = rtol_for(slot)
            case = build_case(entry, f"{slot}={m.label}", fn, {slot: m}, base=base, **extra)
            if check is not None:
                case.check = check(slot, m)
            cases.append(case)
    return cases


def combination_cases(entry, fn, base, mutations: dict[str, Sequence[Mut]], count: int, seed: int, **kw) -> list[Case]:
    """``count`` seeded random combinations: one mutation of one slot plus SAME (layout) mutations of
    one or two other slots."""
    rng = random.Random(f"{entry}-{seed}")
    slots = [s for s in mutations if mutations[s]]
    layout = {s: [m for m in mutations[s] if m.expect == SAME and isinstance(m.value, torch.Tensor)] for s in slots}
    others_available = [s for s in slots if layout[s]]
    cases = []
    for _ in range(count):
        first = rng.choice(slots)
        m = rng.choice(list(mutations[first]))
        partners = [s for s in others_available if s != first]
        if (not partners or rng.random() < 0.5) and isinstance(m.value, torch.Tensor) and m.value.ndim:
            # The same mutation, delivered in a non-contiguous tensor: the outcome must not change.
            m = dataclasses.replace(m, label=f"{m.label} (non-contiguous)", value=noncontiguous(m.value))
        chosen = {first: m}
        if partners:
            for s in rng.sample(partners, min(len(partners), rng.choice((1, 2)))):
                chosen[s] = rng.choice(layout[s])
        if len(chosen) == 1 and "non-contiguous)" not in m.label:
            continue
        label = " & ".join(f"{s}={m.label}" for s, m in chosen.items())
        cases.append(build_case(entry, label, fn, chosen, base=base, **kw))
    return cases


# ---- tensor mutations ----------------------------------------------------------------------------
def noncontiguous(x: torch.Tensor) -> torch.Tensor:
    """The same values in a non-contiguous tensor (every other element of a wider buffer)."""
    wide = torch.stack((x, torch.full_like(x, 7.0)), dim=-1)
    y = wide[..., 0]
    assert not y.is_contiguous() or x.numel() <= 1
    return y


def with_value(x: torch.Tensor, value: float) -> torch.Tensor:
    y = x.detach().clone()
    y.view(-1)[0] = value
    return y


def tensor_mutations(
    x: torch.Tensor,
    *,
    core: int,
    nan: str = RAISE,
    f32: str = WORK,
    meta: str = RAISE,
    other_dtypes: str = EITHER,
    free_last: bool = False,
    grad: str = SAME,
    lists: str = EITHER,
    zero_d: str = RAISE,
    empty_batch: str = WORK,
) -> list[Mut]:
    """Mutations of a floating tensor argument whose last ``core`` dimensions are its element shape
    (the leading ones are batch dimensions; ``x`` should have at least one, of size ≥ 2 and
    different from the element dimensions, so that dropping a dimension never gives a valid shape).

    nan: the expectation for one NaN/Inf entry (RAISE, or WORK for ops that propagate or drop them).
    f32: for float32 (WORK alone; RAISE when it must match another float64 argument).
    meta: for the meta device (RAISE when other arguments stay on the CPU).
    free_last: the last dimension may have any size (R^d knots): a different size is valid.
    """
    muts: list[Mut] = []
    has_batch = x.ndim > core and x.shape[0] >= 2
    muts.append(same("non-contiguous", noncontiguous(x), x))
    if has_batch:
        expanded = x[:1].expand_as(x)
        muts.append(same("expanded (stride 0)", expanded, expanded.contiguous()))
    if x.ndim >= 2:
        t = x.transpose(-1, -2).contiguous().transpose(-1, -2)
        muts.append(same("transposed-strides", t, x))
    if grad == SAME:
        muts.append(same("requires_grad", x.detach().clone().requires_grad_(True), x))
    else:
        muts.append(Mut("requires_grad", x.detach().clone().requires_grad_(True), grad))
    if lists:
        muts.append(Mut("python list", x.tolist(), lists, x, True))
        muts.append(Mut("numpy array", x.detach().numpy(), lists, x, True))
    if has_batch and empty_batch:
        muts.append(Mut("empty batch", x[:0], empty_batch))
    if x.dtype == torch.float64:
        muts.append(Mut("float32", x.float(), f32))
    for dtype in (torch.float16, torch.bfloat16, torch.int64, torch.bool, torch.complex64):
        value = (x > 0) if dtype == torch.bool else x.round().to(dtype) if dtype == torch.int64 else x.to(dtype)
        muts.append(Mut(str(dtype).replace("torch.", ""), value, other_dtypes, finite=False))
    for label, v in (("NaN entry", math.nan), ("+Inf entry", math.inf), ("-Inf entry", -math.inf)):
        muts.append(Mut(label, with_value(x, v), nan, finite=False))
    muts.append(Mut("meta device", x.to("meta"), meta, finite=False))
    muts.append(Mut("0-d tensor", torch.tensor(0.5, dtype=x.dtype), zero_d))
    muts.append(bad("last dim dropped", x[..., 0]))
    muts.append(bad("extra trailing dim", x[..., None]))
    wider = torch.cat((x, x[..., :1]), dim=-1)
    muts.append(work("last dim + 1", wider) if free_last else bad("last dim + 1", wider))
    muts.append(bad("python float", 0.5))
    muts.append(bad("None", None))
    muts.append(bad("str", "abc"))
    return muts


def scalar_mutations(valid: float, *, positive: bool = False, allow_tensor: bool = True) -> list[Mut]:
    """Mutations of a real-number argument (dt, t0, a time, a weight …) whose base value is valid."""
    muts = [
        same("numpy float64", np.float64(valid), valid),
        same("0-d tensor", torch.tensor(valid, dtype=torch.float64), valid),
        bad("NaN", math.nan),
        bad("+Inf", math.inf),
        bad("-Inf", -math.inf),
        bad("None", None),
        bad("str", "1.0"),
        bad("list", [valid]),
        bad("2-element tensor", torch.tensor([valid, valid], dtype=torch.float64)),
        either("bool", True),
        either("complex", complex(valid, 1.0)),
    ]
    if allow_tensor:
        muts.append(same("1-element tensor", torch.tensor([valid], dtype=torch.float64), valid))
    if positive:
        muts += [bad("zero", 0.0), bad("negative", -abs(valid)), either("tiny", 1e-300), either("huge", 1e300)]
    return muts


def override(muts: list[Mut], **expects: str) -> list[Mut]:
    """Change the expectation of mutations by label (spaces and dashes as underscores)."""
    for m in muts:
        key = m.label.replace(" ", "_").replace("-", "_")
        if key in expects:
            m.expect = expects[key]
            if m.expect == EITHER and m.ref is not None:
                m.has_ref = True
    return muts


def int_mutations(valid: int, *, low: int, high: int | None = None) -> list[Mut]:
    """Mutations of an integer argument with valid range [low, high]."""
    muts = [
        same("numpy int64", np.int64(valid), valid),
        either("0-d int tensor", torch.tensor(valid), torch.tensor(valid)),
        bad("float", float(valid) + 0.5),
        either("integral float", float(valid)),
        either("bool", True),
        bad("None", None),
        bad("str", str(valid)),
        bad("below range", low - 1),
        bad("negative", -5),
        bad("NaN", math.nan),
        bad("list", [valid]),
    ]
    if high is not None:
        muts.append(bad("above range", high + 1))
    return muts


def choice_mutations(valid: str, alternatives: Sequence[str] = ()) -> list[Mut]:
    """Mutations of a string-choice argument."""
    return [work(f"{a!r}", a) for a in alternatives] + [
        bad("unknown", valid + "_x"),
        bad("upper case", valid.upper()) if valid.upper() != valid else bad("unknown2", "??"),
        bad("None", None),
        bad("int", 1),
        bad("bytes", valid.encode()),
    ]


# ---- running -------------------------------------------------------------------------------------
_RAISE_LINES: dict[str, set[int]] = {}


def _raise_lines(filename: str) -> set[int]:
    if filename not in _RAISE_LINES:
        lines: set[int] = set()
        try:
            tree = ast.parse(Path(filename).read_text())
            for node in ast.walk(tree):
                if isinstance(node, ast.Raise):
                    lines.update(range(node.lineno, (node.end_lineno or node.lineno) + 1))
        except (OSError, SyntaxError):
            pass
        _RAISE_LINES[filename] = lines
    return _RAISE_LINES[filename]


def raised_deliberately(error: BaseException) -> bool:
    """Whether the innermost frame of the traceback is a ``raise`` statement in torchspline."""
    tb = error.__traceback__
    if tb is None:
        return False
    last = traceback.extract_tb(tb)[-1]
    path = Path(last.filename).resolve()
    return PACKAGE_DIR in path.parents and last.lineno in _raise_lines(str(path))


def _leaves(x, path="out"):
    """(path, value) for every tensor / float in a nested result."""
    if isinstance(x, torch.Tensor):
        yield path, x
    elif isinstance(x, (float, np.floating)):
        yield path, torch.tensor(float(x))
    elif isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            yield from _leaves(v, f"{path}[{i}]")
    elif isinstance(x, dict):
        for k, v in x.items():
            yield from _leaves(v, f"{path}[{k!r}]")
    elif dataclasses.is_dataclass(x) and not isinstance(x, type):
        for f in dataclasses.fields(x):
            yield from _leaves(getattr(x, f.name), f"{path}.{f.name}")


def check_finite(result) -> None:
    for path, t in _leaves(result):
        if t.device.type == "meta" or not (t.is_floating_point() or t.is_complex()):
            continue
        if t.numel() and not bool(torch.isfinite(t).all()):
            bad_count = int((~torch.isfinite(t)).sum())
            raise AssertionError(f"{path} has {bad_count} non-finite of {t.numel()} values from finite inputs")


def compare(result, reference, rtol: float | None) -> tuple[str | None, bool]:
    """(mismatch description or None, bit-identical)."""
    a, b = list(_leaves(result)), list(_leaves(reference))
    if [p for p, _ in a] != [p for p, _ in b]:
        return f"result structure {[p for p, _ in a]} differs from the reference's {[p for p, _ in b]}", False
    identical = True
    for (path, x), (_, y) in zip(a, b):
        if x.shape != y.shape or x.dtype != y.dtype or x.device != y.device:
            return f"{path}: {tuple(x.shape)} {x.dtype} {x.device} vs reference {tuple(y.shape)} {y.dtype} {y.device}", False
        if x.device.type == "meta":
            continue
        x, y = x.detach(), y.detach()
        if torch.equal(x, y) or (
            x.is_floating_point() and torch.equal(x.isnan(), y.isnan()) and torch.equal(x.nan_to_num(), y.nan_to_num())
        ):
            continue
        identical = False
        if not x.is_floating_point():
            return f"{path}: values differ from the reference", False
        tol = rtol if rtol is not None else (1e-12 if x.dtype == torch.float64 else 1e-5)
        diff = (x - y).abs().nan_to_num(math.inf)
        allowed = tol * (1 + y.abs())
        if bool((diff > allowed).any()):
            return f"{path}: max |difference| {float(diff.max()):.3g} from the reference (tolerance {tol:g})", False
    return None, identical


def run_case(case: Case, report: Report) -> None:
    report.cases += 1
    where = f"{case.entry}[{case.label}]"
    try:
        with warnings_ignored(), time_limit(CALL_TIMEOUT_S):
            result = case.call()
    except CallTimeout as error:
        report.outcomes["timeout"] = report.outcomes.get("timeout", 0) + 1
        report.failures.append(f"{where}: HANG — {error}")
        return
    except BaseException as error:
        if isinstance(error, (KeyboardInterrupt, SystemExit)):
            raise
        name = type(error).__name__
        message = f"{name}: {str(error).splitlines()[0][:200] if str(error) else ''}"
        if not isinstance(error, case.accept):
            report.outcomes["wrong exception"] = report.outcomes.get("wrong exception", 0) + 1
            origin = traceback.extract_tb(error.__traceback__)[-1]
            report.failures.append(
                f"{where}: expected {case.expect}, raised {message} (at {Path(origin.filename).name}:{origin.lineno})"
            )
            return
        if case.expect in (WORK, SAME):
            report.outcomes["raised on valid input"] = report.outcomes.get("raised on valid input", 0) + 1
            report.failures.append(f"{where}: valid input ({case.expect}) raised {message}")
            return
        report.outcomes["raised"] = report.outcomes.get("raised", 0) + 1
        if not raised_deliberately(error):
            note = f"{where}: accepted {name} not raised by torchspline itself — {message}"
            (report.failures if STRICT else report.notes).append(note)
        return
    if case.expect == RAISE:
        report.outcomes["returned on invalid input"] = report.outcomes.get("returned on invalid input", 0) + 1
        report.failures.append(f"{where}: invalid input returned a result instead of raising {case.accept}")
        return
    report.outcomes["returned"] = report.outcomes.get("returned", 0) + 1
    try:
        if case.finite:
            check_finite(result)
        if case.check is not None:
            case.check(result)
    except AssertionError as error:
        report.failures.append(f"{where}: invalid result — {error}")
        return
    if case.reference is not None:
        try:
            with warnings_ignored(), time_limit(CALL_TIMEOUT_S):
                expected = case.reference()
        except BaseException as error:
            if isinstance(error, (KeyboardInterrupt, SystemExit)):
                raise
            report.failures.append(f"{where}: the reference call raised {type(error).__name__}: {error}")
            return
        mismatch, identical = compare(result, expected, case.rtol)
        if mismatch:
            report.failures.append(f"{where}: differs from the contiguous reference — {mismatch}")
        elif not identical and case.rtol is None:
            report.notes.append(f"{where}: equal to the reference within tolerance but not bit-identical")


@contextlib.contextmanager
def warnings_ignored():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def run_cases(cases: Iterable[Case]) -> Report:
    report = Report()
    for case in cases:
        run_case(case, report)
    return report


TOTALS: dict[str, tuple[int, int, int]] = {}
"""title → (cases, failures, notes) of every fuzz test run in this session (printed by conftest)."""


def assert_clean(report: Report, title: str) -> None:
    TOTALS[title] = (report.cases, len(report.failures), len(report.notes))
    text = report.summary(title)
    print("\n" + text, file=sys.stderr if report.failures else sys.stdout)
    assert not report.failures, text


# ---- result checks -------------------------------------------------------------------------------
def shape_of(value) -> tuple[int, ...]:
    if isinstance(value, torch.Tensor):
        return tuple(value.shape)
    return tuple(np.shape(value))


def expect_shape(t, shape: tuple[int, ...], what: str = "output") -> None:
    assert isinstance(t, torch.Tensor), f"{what} is {type(t).__name__}, not a tensor"
    assert tuple(t.shape) == tuple(shape), f"{what} has shape {tuple(t.shape)}, expected {tuple(shape)}"
