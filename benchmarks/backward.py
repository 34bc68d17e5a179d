"""Analytic (O(k) custom autograd.Function) vs autograd backward, measured round-robin in one process.

    python -m benchmarks.backward --quick        # M = 10³, 10⁴, 10⁵, k = 4 (< 1 min on 2 idle cores)
    python -m benchmarks.backward                # M = 10³ … 10⁶, k = 4 and 6 (many minutes)
    python -m benchmarks.backward --sizes 1000 100000 --orders 6 --groups SE3 --dtypes float64

For each group (SO3, SE3), order k, dtype and number M of random query times on 100 knots, one
*step* evaluates value, velocity and acceleration (derivatives=2) of a ``trainable=False`` spline
built from a leaf knots tensor that requires grad, forms the random weighted loss
L = Σ w_v·value + w_ω·velocity + w_a·acceleration and calls ``torch.autograd.grad(L, knots)``.
``analytic`` is ``spline.evaluate(t, 2)`` (the custom Function with the analytic backward),
``autograd`` is ``spline.evaluate(t, 2, backward="autograd")``.

Two passes, in this order:

1. Memory (one step per case and method, ascending M): process peak RSS of the step above the RSS
   just before it, after ``del`` + ``gc.collect()`` + ``malloc_trim(0)``. The kernel's high-water
   mark is reset through ``/proc/self/clear_refs`` ("5") and read as ``VmHWM`` after the step; where
   that reset does not work, each memory case runs in a subprocess and reports ``ru_maxrss``. This
   pass also checks that both methods give the same gradient (compared as left cotangents: the
   analytic backward returns the *tangential* matrix gradient, autograd the ambient one), and it
   skips a case whose peak, extrapolated from the previous M, would not fit in the available RAM.
2. Timing: one untimed warm-up step per case and method, then rounds in which every case runs
   each method once (method order alternating between rounds), so machine noise hits all alike.
   The forward time is the part of each step up to and including the loss (exactly what a
   forward-only call does); fwd+bwd is the whole step; bwd = fwd+bwd − fwd of the same step. Small
   M repeat the step in an inner loop so that one sample lasts at least ``--min-sample-s``.

The report gives medians per query, the same-run ratios autograd / analytic (fwd+bwd time, peak
memory) and analytic bwd / fwd, next to the project's targets at M = 10⁵ (≥ 3× faster, ≥ 3× less
memory, backward ≤ 2× forward). Output: ``table.md``, ``results.json`` (raw samples) and
``backward.png`` in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

import torchspline as ts
from benchmarks.machine import (  # machine and memory probes, shared with benchmarks/speed.py
    git_state,
    hwm_reset_works,
    machine_info,
)
from benchmarks.machine import mem_available_bytes as _mem_available_bytes
from benchmarks.machine import proc_status_bytes as _proc_status_bytes
from benchmarks.machine import release_memory as _release_memory
from benchmarks.machine import reset_hwm as _reset_hwm
from torchspline import _cli as cli

METHODS = ("analytic", "autograd")
GROUPS = ("SO3", "SE3")
DTYPES = {"float32": torch.float32, "float64": torch.float64}
TARGET_M = 100_000
TARGETS = {"speedup": 3.0, "memory_ratio": 3.0, "bwd_over_fwd": 2.0}  # ≥, ≥, ≤
NUM_KNOTS = 100


# ---- cases ----------------------------------------------------------------------------------------
def _make_case(group: str, order: int, dtype_name: str, M: int, seed: int = 0) -> dict:
    """Spline (trainable=False) on a leaf knots tensor requiring grad, M random times, loss weights."""
    dtype = DTYPES[dtype_name]
    g = torch.Generator().manual_seed(seed)
    kind = ts.kind_by_name(group.lower())
    tangent = torch.randn(NUM_KNOTS, kind.tangent_dim, generator=g, dtype=torch.float64)
    knots = kind.from_tangents(tangent).to(dtype).requires_grad_()
    spline = kind.make_spline(knots, order=order, dt=1.0, trainable=False)
    t = (torch.rand(M, generator=g, dtype=torch.float64) * spline.t_max).to(dtype)
    D = kind.tangent_dim
    weights = tuple(
        torch.randn(shape, generator=g, dtype=torch.float64).to(dtype) for shape in ((M, *kind.value_shape), (M, D), (M, D))
    )
    return {
        "group": group,
        "order": order,
        "dtype": dtype_name,
        "M": M,
        "knots": knots,
        "spline": spline,
        "t": t,
        "weights": weights,
        "lie": getattr(ts, group.lower()),
    }  # ts.so3 / ts.se3


def _loss(case: dict, method: str) -> torch.Tensor:
    out = case["spline"].evaluate(case["t"], 2, backward=method)
    w_v, w_w, w_a = case["weights"]
    return (w_v * out.value).sum() + (w_w * out.velocity).sum() + (w_a * out.acceleration).sum()


def _step(case: dict, method: str) -> tuple[float, float, torch.Tensor]:
    """One forward + backward; returns (forward seconds, forward+backward seconds, knot gradient)."""
    start = time.perf_counter()
    loss = _loss(case, method)
    mid = time.perf_counter()
    (grad,) = torch.autograd.grad(loss, case["knots"])
    end = time.perf_counter()
    return mid - start, end - start, grad


def _cotangent(case: dict, grad: torch.Tensor) -> torch.Tensor:
    return case["lie"].left_tangent_gradient(case["knots"].detach(), grad)


def _measure_peak_hwm(case: dict, method: str) -> tuple[int, float, torch.Tensor, dict]:
    """Peak RSS of one step above the RSS before it; also the forward's own peak, the memory still
    held after the forward (outputs + what backward needs) and the backward's peak, all above the
    same baseline (the high-water mark is reset again between forward and backward)."""
    _release_memory()
    base = _proc_status_bytes("VmRSS")
    _reset_hwm()
    start = time.perf_counter()
    loss = _loss(case, method)
    mid = time.perf_counter()
    fwd_peak = _proc_status_bytes("VmHWM") - base
    retained = _proc_status_bytes("VmRSS") - base
    _reset_hwm()
    resumed = time.perf_counter()
    (grad,) = torch.autograd.grad(loss, case["knots"])
    end = time.perf_counter()
    bwd_peak = _proc_status_bytes("VmHWM") - base
    del loss
    breakdown = {"forward_peak": fwd_peak, "retained_after_forward": retained, "backward_peak": bwd_peak}
    return max(fwd_peak, bwd_peak), (mid - start) + (end - resumed), grad.detach(), breakdown


def _memory_child(spec: dict) -> None:
    """Subprocess fallback: build one case, run one step, print its peak RSS above the pre-step RSS."""
    torch.set_num_threads(spec["threads"])
    warm = _make_case(spec["group"], spec["order"], spec["dtype"], min(spec["M"], 4096))
    _step(warm, spec["method"])  # one-time initialization off the books
    del warm
    case = _make_case(spec["group"], spec["order"], spec["dtype"], spec["M"])
    _release_memory()
    with open("/proc/self/statm") as f:
        base = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    _, total, grad = _step(case, spec["method"])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base
    print(json.dumps({"peak": peak, "total": total, "cotangent": _cotangent(case, grad).double().tolist()}))


def _measure_peak_subprocess(case: dict, method: str, threads: int) -> tuple[int, float, torch.Tensor]:
    spec = {k: case[k] for k in ("group", "order", "dtype", "M")} | {"method": method, "threads": threads}
    out = subprocess.run(
        [sys.executable, "-m", "benchmarks.backward", "--_memory-child", json.dumps(spec)],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    return result["peak"], result["total"], torch.tensor(result["cotangent"], dtype=torch.float64)


# ---- the benchmark ---------------------------------------------------------------------------------
def _participates(round_index: int, rounds: int, repeats: int) -> bool:
    """Spread a case's `repeats` samples evenly over `rounds` rounds (all rounds when equal)."""
    if repeats >= rounds:
        return True
    if repeats <= 1:
        return round_index == 0
    chosen = {round(j * (rounds - 1) / (repeats - 1)) for j in range(repeats)}
    return round_index in chosen


def run(
    groups=GROUPS,
    orders=(4, 6),
    dtypes=("float32", "float64"),
    sizes=(1_000, 10_000, 100_000),
    repeats: int = 5,
    large_repeats: int | None = None,
    large_from: int = 1_000_000,
    warmup: int = 1,
    min_sample_s: float = 0.05,
    threads: int | None = 2,
    memory_mode: str = "auto",
    mem_fraction: float = 0.75,
    max_step_s: float = 600.0,
    log=None,
) -> dict:
    """Run both passes; returns {"machine", "config", "rows", "targets"} (see module docstring).

    Each row is one (group, dtype, order, M) with per-method medians (seconds per query) of forward,
    fwd+bwd and bwd, the peak memory of one step (bytes), the raw samples, the ratios and the gradient
    check; ``skipped`` maps a method to why it was not run. ``large_repeats`` applies to M ≥ large_from.
    """
    log = log or (lambda msg: None)
    if isinstance(dtypes, (str, torch.dtype)):
        dtypes = [dtypes]
    dtypes = [d if isinstance(d, str) else str(d).removeprefix("torch.") for d in dtypes]
    previous_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    threads = torch.get_num_threads()
    if memory_mode == "auto":
        memory_mode = "hwm" if hwm_reset_works() else "subprocess"
    large_repeats = repeats if large_repeats is None else large_repeats
    info = machine_info(threads)
    config = {
        "groups": list(groups),
        "orders": list(orders),
        "dtypes": list(dtypes),
        "sizes": sorted(sizes),
        "num_knots": NUM_KNOTS,
        "derivatives": 2,
        "repeats": repeats,
        "large_repeats": large_repeats,
        "large_from": large_from,
        "warmup": warmup,
        "min_sample_s": min_sample_s,
        "memory_mode": memory_mode,
        "mem_fraction": mem_fraction,
        "max_step_s": max_step_s,
    }
    started = time.perf_counter()
    try:
        rows = _run(
            groups,
            orders,
            dtypes,
            sorted(sizes),
            repeats,
            large_repeats,
            large_from,
            warmup,
            min_sample_s,
            threads,
            memory_mode,
            mem_fraction,
            max_step_s,
            log,
            started,
        )
    finally:
        torch.set_num_threads(previous_threads)
    info["loadavg_end"] = os.getloadavg()
    info["git_end"] = git_state()
    info["duration_s"] = time.perf_counter() - started
    return {"machine": info, "config": config, "rows": rows, "targets": evaluate_targets(rows)}


def _run(
    groups,
    orders,
    dtypes,
    sizes,
    repeats,
    large_repeats,
    large_from,
    warmup,
    min_sample_s,
    threads,
    memory_mode,
    mem_fraction,
    max_step_s,
    log,
    started,
):
    combos = [(g, d, k) for g in groups for d in dtypes for k in orders]
    rows: dict[tuple, dict] = {}
    cases: dict[tuple, dict] = {}
    for M in sizes:
        for group, dtype, order in combos:
            key = (group, dtype, order, M)
            rows[key] = {
                "group": group,
                "dtype": dtype,
                "order": order,
                "M": M,
                "skipped": {},
                "peak_bytes": {},
                "memory_breakdown": {},
                "memory_step_s": {},
                "number": {},
                **{f"{what}_s": {m: [] for m in METHODS} for what in ("fwd", "fwdbwd", "bwd")},
            }

    def elapsed():
        return f"[{time.perf_counter() - started:6.1f}s]"

    # ---- one-time initialization (lazy kernels, thread pool, basis caches) off the books -------
    warm_M = min(max(sizes), 4096)
    for group, dtype, order in combos:
        case = _make_case(group, order, dtype, warm_M)
        for method in METHODS:
            _step(case, method)
    del case
    _release_memory()
    log(f"{elapsed()} initialized every group/dtype/order/method at M={warm_M}")

    # ---- pass 1: memory (ascending M, so larger cases can be predicted from smaller ones) -------
    log(f"{elapsed()} memory pass ({memory_mode})")
    for M in sizes:
        for group, dtype, order in combos:
            key = (group, dtype, order, M)
            row = rows[key]
            case = _make_case(group, order, dtype, M)
            cotangents = {}
            for method in METHODS:
                reason = _predict_skip(rows, key, method, sizes, mem_fraction, max_step_s)
                if reason:
                    row["skipped"][method] = reason
                    log(f"{elapsed()} skip {group} {dtype} k={order} M={M} {method}: {reason}")
                    continue
                try:
                    if memory_mode == "hwm":
                        peak, total, grad, row["memory_breakdown"][method] = _measure_peak_hwm(case, method)
                        cotangents[method] = _cotangent(case, grad).double()
                        del grad
                    else:
                        peak, total, cotangents[method] = _measure_peak_subprocess(case, method, threads)
                except (RuntimeError, MemoryError, subprocess.CalledProcessError) as err:
                    row["skipped"][method] = f"failed: {type(err).__name__}: {str(err).splitlines()[0][:120]}"
                    log(f"{elapsed()} {group} {dtype} k={order} M={M} {method}: {row['skipped'][method]}")
                    _release_memory()
                    continue
                row["peak_bytes"][method] = peak
                row["memory_step_s"][method] = total
                log(
                    f"{elapsed()} mem {group} {dtype} k={order} M={M:>8} {method:8s} "
                    f"peak {peak / 2**20:9.1f} MiB ({peak / M:7.0f} B/query), step {total:.3f} s"
                )
                _release_memory()
            if len(cotangents) == 2:
                a, b = cotangents["analytic"], cotangents["autograd"]
                row["grad_rel_diff"] = float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))
            del cotangents
            if row["skipped"].keys() >= set(METHODS):
                del case
            else:
                cases[key] = case
            _release_memory()

    # ---- pass 2: timing (warm-up, then round-robin rounds) --------------------------------------
    def count(M):
        return large_repeats if M >= large_from else repeats

    todo = [(key, m) for key in cases for m in METHODS if m not in rows[key]["skipped"]]
    log(
        f"{elapsed()} timing pass: {len(todo)} case×method, warm-up {warmup}, "
        f"{repeats} rounds" + (f" ({large_repeats} for M ≥ {large_from})" if any(k[3] >= large_from for k, _ in todo) else "")
    )
    for key, method in todo:
        case = cases[key]
        best = rows[key]["memory_step_s"].get(method, float("inf"))
        for _ in range(warmup):
            _, total, grad = _step(case, method)
            del grad
            best = min(best, total)
        rows[key]["number"][method] = max(1, int(min_sample_s / max(best, 1e-9)) + 1) if best < min_sample_s else 1
    rounds = max([count(key[3]) for key, _ in todo], default=0)
    for r in range(rounds):
        for key, case in cases.items():
            if not _participates(r, rounds, count(key[3])):
                continue
            for method in METHODS if r % 2 == 0 else METHODS[::-1]:
                if method in rows[key]["skipped"]:
                    continue
                number = rows[key]["number"][method]
                fwd = fb = 0.0
                for _ in range(number):
                    f, t, grad = _step(case, method)
                    del grad
                    fwd, fb = fwd + f, fb + t
                row = rows[key]
                row["fwd_s"][method].append(fwd / number)
                row["fwdbwd_s"][method].append(fb / number)
                row["bwd_s"][method].append((fb - fwd) / number)
        log(f"{elapsed()} round {r + 1}/{rounds} done")
    cases.clear()
    _release_memory()
    return [
        _summarize(rows[key])
        for key in sorted(rows, key=lambda k: (GROUPS.index(k[0]) if k[0] in GROUPS else 9, k[1], k[2], k[3]))
    ]


def _predict_skip(rows, key, method, sizes, mem_fraction, max_step_s) -> str | None:
    """Skip if the step, extrapolated linearly from the next smaller M, would not fit in RAM or time."""
    group, dtype, order, M = key
    smaller = [m for m in sizes if m < M and method in rows[(group, dtype, order, m)]["peak_bytes"]]
    if not smaller:
        earlier = [m for m in sizes if m < M and method in rows[(group, dtype, order, m)]["skipped"]]
        return f"skipped at M={earlier[-1]}" if earlier else None
    prev = rows[(group, dtype, order, smaller[-1])]
    scale = M / smaller[-1]
    need = 1.15 * prev["peak_bytes"][method] * scale
    avail = _mem_available_bytes()
    if avail is not None and need > mem_fraction * avail:
        return f"predicted peak {need / 2**30:.1f} GiB > {mem_fraction:.0%} of available {avail / 2**30:.1f} GiB"
    seconds = prev["memory_step_s"][method] * scale
    if seconds > max_step_s:
        return f"predicted step {seconds:.0f} s > --max-step-s {max_step_s:.0f} s"
    return None


def _median(values):
    return statistics.median(values) if values else None


def _ratio(a, b):
    return a / b if a is not None and b else None


def _summarize(row: dict) -> dict:
    M = row["M"]
    for what in ("fwd", "fwdbwd", "bwd"):
        row[f"{what}_per_query_s"] = {m: (_median(v) / M if v else None) for m, v in row[f"{what}_s"].items()}
    fb, fwd, bwd = row["fwdbwd_per_query_s"], row["fwd_per_query_s"], row["bwd_per_query_s"]
    peak = row["peak_bytes"]
    row["speedup"] = _ratio(fb["autograd"], fb["analytic"])
    row["memory_ratio"] = _ratio(peak.get("autograd"), peak.get("analytic"))
    row["bwd_over_fwd"] = {m: _ratio(bwd[m], fwd[m]) for m in METHODS}
    row.setdefault("grad_rel_diff", None)
    return row


def evaluate_targets(rows: list[dict], M: int = TARGET_M) -> list[dict]:
    """PASS/MISS of the project's targets for every row at M (speedup ≥ 3, memory ≥ 3, bwd/fwd ≤ 2)."""
    out = []
    for r in rows:
        if r["M"] != M:
            continue
        values = {"speedup": r["speedup"], "memory_ratio": r["memory_ratio"], "bwd_over_fwd": r["bwd_over_fwd"]["analytic"]}
        verdict = {}
        for name, v in values.items():
            if v is None:
                verdict[name] = "n/a"
            elif name == "bwd_over_fwd":
                verdict[name] = "PASS" if v <= TARGETS[name] else "MISS"
            else:
                verdict[name] = "PASS" if v >= TARGETS[name] else "MISS"
        out.append({"group": r["group"], "dtype": r["dtype"], "order": r["order"], "M": M, "values": values, "verdict": verdict})
    return out


# ---- report ----------------------------------------------------------------------------------------
def _fmt(x, spec, scale=1.0, none="–"):
    return none if x is None else format(x * scale, spec)


def _fmt_m(M: int) -> str:
    exp = len(str(M)) - 1
    return f"10^{exp}" if M == 10**exp else f"{M:,}"


def markdown(result: dict) -> str:
    m, c = result["machine"], result["config"]
    lines = [
        f"Machine: {m['nproc']} CPUs ({m['cpu_model']}), torch {m['torch']}, {m['threads']} threads, "
        f"Python {m['python']}, torchspline at {m.get('git')}; load average {m['loadavg_start'][0]:.2f} at start, "
        f"{m.get('loadavg_end', (float('nan'),))[0]:.2f} at end; {m.get('duration_s', 0):.0f} s in all.",
        f"{c['num_knots']} knots, derivatives=2, loss Σ w·(value, velocity, acceleration), grad w.r.t. the knots "
        f"tensor. Medians of {c['repeats']} round-robin rounds"
        + (f" ({c['large_repeats']} for M ≥ {_fmt_m(c['large_from'])})" if any(s >= c["large_from"] for s in c["sizes"]) else "")
        + f" after {c['warmup']} warm-up step; times in ns/query; peak memory of one fwd+bwd step above "
        f"the RSS before it ({c['memory_mode']}).",
        "",
        "| group | dtype | k | M | fwd analytic | fwd autograd | fwd+bwd analytic | fwd+bwd autograd "
        "| time autograd / analytic | analytic bwd / fwd | peak MiB analytic | peak MiB autograd "
        "| memory autograd / analytic | grad Δ (rel.) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        fwd, fb, peak = r["fwd_per_query_s"], r["fwdbwd_per_query_s"], r["peak_bytes"]

        def cell(d, method, spec, scale, r=r):
            if method in r["skipped"]:
                return "skipped"
            return _fmt(d.get(method), spec, scale)

        lines.append(
            f"| {r['group']} | {r['dtype']} | {r['order']} | {_fmt_m(r['M'])} "
            f"| {cell(fwd, 'analytic', '.0f', 1e9)} | {cell(fwd, 'autograd', '.0f', 1e9)} "
            f"| {cell(fb, 'analytic', '.0f', 1e9)} | {cell(fb, 'autograd', '.0f', 1e9)} "
            f"| {_fmt(r['speedup'], '.2f')} | {_fmt(r['bwd_over_fwd']['analytic'], '.2f')} "
            f"| {cell(peak, 'analytic', '.1f', 2**-20)} | {cell(peak, 'autograd', '.1f', 2**-20)} "
            f"| {_fmt(r['memory_ratio'], '.2f')} | {_fmt(r['grad_rel_diff'], '.1e')} |"
        )
    skipped = [(r, m, why) for r in result["rows"] for m, why in r["skipped"].items()]
    if skipped:
        lines += ["", "Skipped:"] + [
            f"- {r['group']} {r['dtype']} k={r['order']} M={_fmt_m(r['M'])} {m}: {why}" for r, m, why in skipped
        ]
    with_breakdown = [r for r in result["rows"] if r["memory_breakdown"]]
    if with_breakdown:
        sizes = sorted({r["M"] for r in with_breakdown})
        M_b = TARGET_M if TARGET_M in sizes else sizes[-1]
        lines += [
            "",
            f"Memory breakdown at M = {_fmt_m(M_b)} (MiB above the pre-step RSS: peak during the "
            "forward / still held after it / peak during the backward):",
            "",
            "| group | dtype | k | analytic fwd peak / held / bwd peak | autograd fwd peak / held / bwd peak |",
            "|---|---|---|---|---|",
        ]
        for r in with_breakdown:
            if r["M"] != M_b:
                continue
            cells = []
            for method in METHODS:
                b = r["memory_breakdown"].get(method)
                cells.append(
                    "–"
                    if b is None
                    else " / ".join(f"{b[n] / 2**20:.1f}" for n in ("forward_peak", "retained_after_forward", "backward_peak"))
                )
            lines.append(f"| {r['group']} | {r['dtype']} | {r['order']} | {cells[0]} | {cells[1]} |")
    targets = result["targets"]
    lines += ["", f"Targets at M = {_fmt_m(TARGET_M)} (same-run ratios):", ""]
    if not targets:
        lines.append(f"(M = {_fmt_m(TARGET_M)} was not measured in this run)")
    else:
        lines += [
            "| group | dtype | k | fwd+bwd autograd / analytic ≥ 3 | peak memory autograd / analytic ≥ 3 "
            "| analytic bwd / fwd ≤ 2 |",
            "|---|---|---|---|---|---|",
        ]
        for t in targets:
            v, s = t["values"], t["verdict"]
            cells = " ".join(f"| {_fmt(v[n], '.2f')} {s[n]}" for n in ("speedup", "memory_ratio", "bwd_over_fwd"))
            lines.append(f"| {t['group']} | {t['dtype']} | {t['order']} {cells} |")
        counts = {n: sum(t["verdict"][n] == "PASS" for t in targets) for n in TARGETS}
        lines += ["", "Met: " + ", ".join(f"{n} {counts[n]}/{len(targets)}" for n in TARGETS)]
    return "\n".join(lines) + "\n"


def plot(result: dict, path: Path) -> bool:
    """Log-log time per query (fwd+bwd solid, forward dotted) and memory per query vs M."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    rows = result["rows"]
    panels = sorted({(r["group"], r["dtype"]) for r in rows}, key=lambda p: (GROUPS.index(p[0]), p[1]))
    orders = sorted({r["order"] for r in rows})
    fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 7.5), squeeze=False)
    colors = {"analytic": "tab:blue", "autograd": "tab:red"}
    markers = ["o", "s", "^", "D", "v"]
    for col, (group, dtype) in enumerate(panels):
        ax_t, ax_m = axes[0, col], axes[1, col]
        for i, k in enumerate(orders):
            sel = sorted((r for r in rows if (r["group"], r["dtype"], r["order"]) == (group, dtype, k)), key=lambda r: r["M"])
            for method in METHODS:
                pts = [(r["M"], r["fwdbwd_per_query_s"][method]) for r in sel if r["fwdbwd_per_query_s"][method]]
                fw = [(r["M"], r["fwd_per_query_s"][method]) for r in sel if r["fwd_per_query_s"][method]]
                mem = [(r["M"], r["peak_bytes"][method] / r["M"]) for r in sel if method in r["peak_bytes"]]
                style = dict(color=colors[method], marker=markers[i % len(markers)], ms=4)
                if pts:
                    ax_t.plot(*zip(*[(M, 1e9 * s) for M, s in pts]), "-", label=f"{method} k={k} fwd+bwd", **style)
                if fw:
                    ax_t.plot(*zip(*[(M, 1e9 * s) for M, s in fw]), ":", alpha=0.6, **style)
                if mem:
                    ax_m.plot(*zip(*mem), "-", label=f"{method} k={k}", **style)
        ax_t.set(
            xscale="log",
            yscale="log",
            title=f"{group} {dtype}: time",
            xlabel="M queries",
            ylabel="ns / query (solid fwd+bwd, dotted fwd)",
        )
        ax_m.set(xscale="log", yscale="log", title=f"{group} {dtype}: peak memory", xlabel="M queries", ylabel="bytes / query")
        for ax in (ax_t, ax_m):
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
    m = result["machine"]
    fig.suptitle(
        f"analytic vs autograd backward, derivatives=2 — {m['nproc']}× {m['cpu_model']}, "
        f"torch {m['torch']}, {m['threads']} threads",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_outputs(result: dict, out: Path, text: str) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(text)
    raw = json.loads(json.dumps(result, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))
    (out / "results.json").write_text(json.dumps(raw, indent=1))
    written = [out / "table.md", out / "results.json"]
    if plot(result, out / "backward.png"):
        written.append(out / "backward.png")
    return written


def main(argv: list[str] | None = None) -> dict | None:
    parser = cli.parser("benchmarks.backward", __doc__.splitlines()[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="M = 10³, 10⁴, 10⁵, k = 4, 5 rounds (full: 7), shorter samples (< 1 min on 2 idle cores)",
    )
    parser.add_argument("--sizes", type=int, nargs="+", help="numbers of query times M (default full: 10³…10⁶)")
    parser.add_argument("--orders", type=int, nargs="+", help="spline orders (default full: 4 6)")
    parser.add_argument("--groups", nargs="+", choices=GROUPS, default=list(GROUPS), help="the spline kinds")
    parser.add_argument(
        "--dtypes", nargs="+", choices=sorted(DTYPES), default=["float32", "float64"], help="floating-point types"
    )
    parser.add_argument("--repeats", type=int, help="round-robin rounds (default full 7, quick 5)")
    parser.add_argument("--large-repeats", type=int, help="rounds for M ≥ 10⁶ (default full 3)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps per case before the rounds")
    parser.add_argument("--min-sample-s", type=float, help="inner-loop small M to this (default 0.05, quick 0.02)")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument(
        "--memory-mode",
        choices=("auto", "hwm", "subprocess"),
        default="auto",
        help="how peak memory is measured: the process's high-water mark (hwm), a subprocess per case, or whichever works here (auto)",
    )
    parser.add_argument(
        "--mem-fraction",
        type=float,
        default=0.75,
        help="skip a case whose extrapolated peak exceeds this fraction of MemAvailable",
    )
    parser.add_argument(
        "--max-step-s", type=float, default=600.0, help="skip a case whose extrapolated single step exceeds this many seconds"
    )
    parser.add_argument("--out", type=Path, default=Path("out/benchmarks/backward"), help="output folder for the results")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    parser.add_argument("--_memory-child", dest="memory_child", help=argparse.SUPPRESS)
    cli.add_debug(parser)
    args = parser.parse_args(argv)
    if args.memory_child:
        _memory_child(json.loads(args.memory_child))
        return None
    sizes = args.sizes or ([1_000, 10_000, 100_000] if args.quick else [1_000, 10_000, 100_000, 1_000_000])
    orders = args.orders or ([4] if args.quick else [4, 6])
    repeats = args.repeats or (5 if args.quick else 7)
    large_repeats = args.large_repeats or (repeats if args.quick else min(3, repeats))
    min_sample_s = args.min_sample_s if args.min_sample_s is not None else (0.02 if args.quick else 0.05)
    log = None if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    torch.set_num_threads(args.threads)
    m = machine_info(args.threads)
    print(
        f"machine: nproc {m['nproc']} (os.cpu_count {m['cpu_count']}), CPU {m['cpu_model']}, "
        f"torch {m['torch']}, threads {args.threads}, load average {m['loadavg_start'][0]:.2f}",
        flush=True,
    )
    result = run(
        args.groups,
        orders,
        args.dtypes,
        sizes,
        repeats,
        large_repeats,
        warmup=args.warmup,
        min_sample_s=min_sample_s,
        threads=args.threads,
        memory_mode=args.memory_mode,
        mem_fraction=args.mem_fraction,
        max_step_s=args.max_step_s,
        log=log,
    )
    result["config"]["mode"] = "quick" if args.quick else "full"
    text = markdown(result)
    print()
    print(text)
    for path in write_outputs(result, args.out, text):
        print(f"wrote {path}")
    return result


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "benchmarks.backward"))
