"""Speed of the spline kernels against the project's speed goals, measured round-robin in one process.

    python -m benchmarks.speed --quick     # ~2 min on 2 cores: 10⁵ queries, native and torch kernels
    python -m benchmarks.speed             # full: 10⁶ queries (add --compile for the compiled kernels)
    bash run.sh bench [--quick]            # the same through the project's entry point

Sections (each a Markdown table; all timings are medians over interleaved rounds, so machine
noise hits the cases alike, and every ratio is taken within the same run):

1. Goals: SO(3) k=4 / k=6, SE(3) k=4 and R³ k=4, float64 and float32, M random queries on 100
   knots: value + velocity + acceleration without autograd (``torch.no_grad``), and forward +
   analytic backward w.r.t. the knots (a trainable spline, loss = random weights · outputs,
   ``backward()``), for each kernel backend ("native", "torch", and with ``--compile`` "compiled",
   whose first call per case compiles and is reported separately). Also the thread scaling of the
   native kernels (2 threads / 1 thread) and the small call (1 trajectory, 100 queries).
2. Table 1 of Sommer et al. as same-run ratios product rule / recursion (:mod:`benchmarks.derivatives`)
   next to the paper's speedups.
3. Scaling: throughput against the number of queries (one trajectory) and of trajectories (100
   queries each), and the latency of one small call (one trajectory, 100 queries).
4. Memory: peak resident memory per query of one call above the memory before it (Linux VmHWM).

Outputs in ``--out`` (default out/benchmarks/speed): ``speed.md``, ``speed.json``, ``throughput.png``
and ``table1.png``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

import torchspline as ts
from benchmarks import derivatives
from benchmarks.machine import hwm_reset_works, machine_info, proc_status_bytes, release_memory, reset_hwm
from torchspline import _cli as cli

NUM_KNOTS = 100
DTYPES = {"float64": torch.float64, "float32": torch.float32}
GOAL_CASES = (("SO3", 4), ("SO3", 6), ("SE3", 4), ("RD3", 4))
GOALS_NS = {"fwd": 80.0, "fwd+bwd": 250.0}  # SO(3) k = 4 float64 (the project's goal)
SE3_GOAL_NS = {"fwd+bwd": 400.0}  # SE(3) k = 4 float64
MOONSHOT_NS = {"fwd": 50.0, "fwd+bwd": 150.0}
BASALT_NS = {("SO3", 4): {"fwd": 894.0, "fwd+bwd": 1664.0}, ("SO3", 6): {"fwd": 1486.0, "fwd+bwd": 2817.0}}
SMALL_CALL_GOAL_US = {"fwd": 30.0, "fwd+bwd": 80.0, "fwd+bwd built": 100.0, "build": 40.0}
THREAD_SCALING_GOAL = 1.7  # 2 threads / 1 thread throughput at M queries
# Paper Table 1 (speedup of the recursion over the product rule, optimization time), k = 4, 5, 6.
PAPER_TABLE1 = {
    ("SO3", 1): (1.52, 1.73, 1.95),
    ("SO3", 2): (2.57, 3.45, 4.43),
    ("SE3", 1): (1.32, 1.43, 1.59),
    ("SE3", 2): (2.12, 2.69, 3.62),
}


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def make_spline(group: str, order: int, dtype: torch.dtype, batch: tuple[int, ...] = (), seed: int = 0):
    """A trainable spline on random knots (relative rotations ~1 rad), 100 knots per trajectory."""
    g = torch.Generator().manual_seed(seed)
    if group == "RD3":  # a random walk in R³
        knots = torch.randn(*batch, NUM_KNOTS, 3, generator=g, dtype=torch.float64).cumsum(-2)
        return ts.kind_by_name("rd", 3).make_spline(knots.to(dtype), order=order, dt=1.0)
    kind = ts.kind_by_name(group.lower())
    knots = kind.from_tangents(torch.randn(*batch, NUM_KNOTS, kind.tangent_dim, generator=g, dtype=torch.float64))
    return kind.make_spline(knots.to(dtype), order=order, dt=1.0)


def random_times(spline, M: int, batch: tuple[int, ...] = (), seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(*batch, M, generator=g, dtype=torch.float64) * spline.t_max).to(spline.dtype)


def _forward(spline, t):
    with torch.no_grad():
        spline.evaluate(t, 2)


def _forward_backward(spline, t, weights):
    spline.delta.grad = None
    out = spline.evaluate(t, 2)
    sum((w * x).sum() for w, x in zip(weights, (out.value, out.velocity, out.acceleration))).backward()


def _timed(fn, min_sample_s: float = 0.0) -> float:
    """Seconds per call of fn, repeating it until one sample lasts min_sample_s."""
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_sample_s:
            return elapsed / calls


def _with_backend(backend: str, fn):
    def run():
        default = ts.get_kernels()
        ts.set_kernels(backend)
        try:
            fn()
        finally:
            ts.set_kernels(default)

    return run


# ---- 1. goals ------------------------------------------------------------------------------------
def goals(M: int, rounds: int, backends: list[str], dtypes: list[str], log=_log) -> list[dict]:
    cases = []
    for group, order in GOAL_CASES:
        for dtype_name in dtypes:
            spline = make_spline(group, order, DTYPES[dtype_name])
            t = random_times(spline, M)
            g = torch.Generator().manual_seed(2)
            shape, D = spline.kind.value_shape, spline.kind.tangent_dim
            weights = [
                torch.randn(shape, generator=g, dtype=torch.float64).to(spline.dtype) for shape in ((M, *shape), (M, D), (M, D))
            ]
            for backend in backends:
                for what, fn in (
                    ("fwd", lambda s=spline, t=t: _forward(s, t)),
                    ("fwd+bwd", lambda s=spline, t=t, w=weights: _forward_backward(s, t, w)),
                ):
                    cases.append(
                        {
                            "group": group,
                            "order": order,
                            "dtype": dtype_name,
                            "backend": backend,
                            "what": what,
                            "run": _with_backend(backend, fn),
                            "samples": [],
                        }
                    )
    for case in cases:  # first calls: compiles the compiled kernels (reported), warms up the rest
        start = time.perf_counter()
        case["run"]()
        case["first_s"] = time.perf_counter() - start
        log(
            f"  first call {case['group']} k={case['order']} {case['dtype']} {case['backend']} {case['what']}: "
            f"{case['first_s']:.1f} s"
        )
    for r in range(rounds):
        for case in cases if r % 2 == 0 else reversed(cases):
            case["samples"].append(_timed(case["run"]))
        log(f"  goals round {r + 1}/{rounds}")
    rows = []
    for case in cases:
        median = statistics.median(case["samples"])
        rows.append(
            {k: case[k] for k in ("group", "order", "dtype", "backend", "what", "first_s")}
            | {"ns_per_query": median / M * 1e9, "samples_s": case["samples"], "M": M}
        )
    return rows


SMALL_CALLS = ("fwd", "fwd+bwd", "fwd+bwd built", "build")


def small_call(rounds: int, backends: list[str]) -> list[dict]:
    """µs per call for 1 trajectory × 100 queries, SO(3) k = 4 float64: forward (no grad) and forward +
    backward of a trainable module; forward + backward of a spline built in the call from a knot
    tensor that requires grad (a model's forward); and building a spline from 20 knots, checks on."""
    spline = make_spline("SO3", 4, torch.float64)
    t = random_times(spline, 100)
    weights = [torch.randn(shape, dtype=torch.float64) for shape in ((100, 3, 3), (100, 3), (100, 3))]
    upstream = spline.knots.detach().clone().requires_grad_(True)  # e.g. a network's output
    twenty = spline.knots.detach()[:20].clone()

    def built():
        upstream.grad = None
        out = ts.SO3Spline(upstream, order=4, dt=spline.dt, trainable=False).evaluate(t, 2)
        sum((w * x).sum() for w, x in zip(weights, (out.value, out.velocity, out.acceleration))).backward()

    calls = {
        "fwd": lambda: _forward(spline, t),
        "fwd+bwd": lambda: _forward_backward(spline, t, weights),
        "fwd+bwd built": built,
        "build": lambda: ts.SO3Spline(twenty, order=4, dt=spline.dt, trainable=False),
    }
    cases = [{"backend": b, "what": w, "run": _with_backend(b, calls[w]), "samples": []} for b in backends for w in SMALL_CALLS]
    for case in cases:
        case["run"]()
    for r in range(rounds):
        for case in cases if r % 2 == 0 else reversed(cases):
            case["samples"].append(_timed(case["run"], 0.2))
    return [{"backend": c["backend"], "what": c["what"], "call_us": statistics.median(c["samples"]) * 1e6} for c in cases]


def thread_scaling(M: int, rounds: int) -> list[dict]:
    """Native SO(3) k=4 float64 at M queries on 1 and 2 threads (interleaved)."""
    if not ts.native_available():
        return []
    spline = make_spline("SO3", 4, torch.float64)
    t = random_times(spline, M)
    weights = [torch.randn(shape, dtype=torch.float64) for shape in ((M, 3, 3), (M, 3), (M, 3))]
    threads_before = torch.get_num_threads()
    rows = []
    for what, fn in (("fwd", lambda: _forward(spline, t)), ("fwd+bwd", lambda: _forward_backward(spline, t, weights))):
        samples = {1: [], 2: []}
        run = _with_backend("native", fn)
        run()
        for r in range(rounds):
            for threads in (1, 2) if r % 2 == 0 else (2, 1):
                torch.set_num_threads(threads)
                samples[threads].append(_timed(run))
        one, two = statistics.median(samples[1]), statistics.median(samples[2])
        rows.append({"what": what, "M": M, "one_thread_ns": one / M * 1e9, "two_threads_ns": two / M * 1e9, "speedup": one / two})
    torch.set_num_threads(threads_before)
    return rows


# ---- 2. Table 1 ----------------------------------------------------------------------------------
def table1(queries: int, rounds: int) -> list[dict]:
    rows = derivatives.run(queries, rounds, [4, 5, 6], torch.float64)
    for row in rows:
        row["paper"] = PAPER_TABLE1[(row["group"], row["derivatives"])][row["order"] - 4]
    return rows


# ---- 3. scaling ----------------------------------------------------------------------------------
def scaling(query_sizes: list[int], batch_sizes: list[int], rounds: int, min_sample_s: float, backends: list[str]) -> dict:
    cases = []
    for backend in backends:
        for M in query_sizes:
            spline = make_spline("SO3", 4, torch.float64)
            t = random_times(spline, M)
            cases.append(
                {
                    "sweep": "queries",
                    "backend": backend,
                    "B": 1,
                    "M": M,
                    "run": _with_backend(backend, lambda s=spline, t=t: _forward(s, t)),
                }
            )
        for B in batch_sizes:
            spline = make_spline("SO3", 4, torch.float64, batch=(B,))
            t = random_times(spline, 100, batch=(B,))
            cases.append(
                {
                    "sweep": "trajectories",
                    "backend": backend,
                    "B": B,
                    "M": 100,
                    "run": _with_backend(backend, lambda s=spline, t=t: _forward(s, t)),
                }
            )
    for case in cases:
        case["run"]()
        case["samples"] = []
    for r in range(rounds):
        for case in cases if r % 2 == 0 else reversed(cases):
            case["samples"].append(_timed(case["run"], min_sample_s))
    rows = []
    for case in cases:
        call_s = statistics.median(case["samples"])
        queries = case["B"] * case["M"]
        rows.append(
            {k: case[k] for k in ("sweep", "backend", "B", "M")}
            | {"call_us": call_s * 1e6, "ns_per_query": call_s / queries * 1e9, "queries_per_s": queries / call_s}
        )
    return {"rows": rows}


# ---- 4. memory -----------------------------------------------------------------------------------
def memory(M: int) -> list[dict]:
    """Peak RSS of one call above the RSS just before it, per query (SO(3) k = 4, float64, default kernels)."""
    if not hwm_reset_works():
        return []
    spline = make_spline("SO3", 4, torch.float64)
    t = random_times(spline, M)
    g = torch.Generator().manual_seed(2)
    weights = [torch.randn(shape, generator=g, dtype=torch.float64) for shape in ((M, 3, 3), (M, 3), (M, 3))]
    output_bytes = M * (9 + 3 + 3) * 8
    rows = []
    for what, fn in (("fwd", lambda: _forward(spline, t)), ("fwd+bwd", lambda: _forward_backward(spline, t, weights))):
        fn()  # warm-up: per-knot tables and allocator pools exist before the measurement
        spline.delta.grad = None
        release_memory()
        before = proc_status_bytes("VmRSS")
        reset_hwm()
        fn()
        peak = proc_status_bytes("VmHWM") - before
        rows.append({"what": what, "M": M, "peak_bytes_per_query": peak / M, "output_bytes_per_query": output_bytes / M})
    return rows


# ---- report --------------------------------------------------------------------------------------
def _verdict(value: float, goal: float) -> str:
    return "met" if value <= goal else "missed"


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        f"Machine: {m['cpu_model']}, nproc {m['nproc']}, torch {m['torch']}, {m['threads']} threads, "
        f"git {m['git']}, {result['date']}, mode {result['mode']}.",
        "",
    ]
    goal_rows = result["goals"]
    M = goal_rows[0]["M"] if goal_rows else 0
    lines += [
        f"### 1. Per-query time, {M:,} random queries on 100 knots (value + velocity + acceleration)",
        "",
        "| group | k | dtype | kernels | fwd ns/query | fwd+bwd ns/query | first call s (fwd / fwd+bwd) |",
        "|---|---|---|---|---|---|---|",
    ]
    by_key = {(r["group"], r["order"], r["dtype"], r["backend"], r["what"]): r for r in goal_rows}
    for (group, order, dtype, backend, what), r in by_key.items():
        if what != "fwd":
            continue
        fb = by_key[(group, order, dtype, backend, "fwd+bwd")]
        lines.append(
            f"| {group} | {order} | {dtype} | {backend} | {r['ns_per_query']:.0f} | {fb['ns_per_query']:.0f} | "
            f"{r['first_s']:.1f} / {fb['first_s']:.1f} |"
        )
    lines += [
        "",
        "| goal (SO3 k=4 float64) | target | " + " | ".join(sorted({r["backend"] for r in goal_rows})) + " |",
        "|---|---|" + "---|" * len({r["backend"] for r in goal_rows}),
    ]
    goal_tables = [("SO3", "", GOALS_NS), ("SE3", "SE3 k=4 ", SE3_GOAL_NS)]
    for group, label, goals_ns in goal_tables:
        for what, target in goals_ns.items():
            cells = []
            for backend in sorted({r["backend"] for r in goal_rows}):
                r = by_key.get((group, 4, "float64", backend, what))
                cells.append("–" if r is None else f"{r['ns_per_query']:.0f} ns ({_verdict(r['ns_per_query'], target)})")
            lines.append(f"| {label}{what} | ≤ {target:.0f} ns | " + " | ".join(cells) + " |")
    for backend in sorted({r["backend"] for r in goal_rows}):
        ratios = []
        for group, order in GOAL_CASES:
            for what in GOALS_NS:
                r64, r32 = (
                    by_key.get((group, order, "float64", backend, what)),
                    by_key.get((group, order, "float32", backend, what)),
                )
                if r64 and r32:
                    ratios.append(f"{group} k={order} {what} {r32['ns_per_query'] / r64['ns_per_query']:.2f}")
        if ratios:
            lines.append(f"\nfloat32 / float64 time ({backend}): " + ", ".join(ratios))
    for what, target in MOONSHOT_NS.items():
        r = by_key.get(("SO3", 4, "float64", "native", what))
        if r is not None:
            lines.append(
                f"\nmoonshot {what} ≤ {target:.0f} ns: native {r['ns_per_query']:.0f} ns ({_verdict(r['ns_per_query'], target)})"
            )
    basalt = [
        f"{g} k={k} {w}: {BASALT_NS[(g, k)][w] / by_key[(g, k, 'float64', 'native', w)]['ns_per_query']:.2f}×"
        for (g, k) in BASALT_NS
        for w in GOALS_NS
        if (g, k, "float64", "native", w) in by_key
    ]
    if basalt:
        lines.append(
            "\nbasalt-headers (C++, 1 thread; reference figures: value+vel+acc, and with knot Jacobians) "
            "/ our native float64 time (2 threads): " + ", ".join(basalt)
        )
    if result.get("threads"):
        lines += ["", "Thread scaling (native, SO3 k=4 float64): 2 threads / 1 thread throughput", ""]
        lines += ["| call | M | 1 thread ns/query | 2 threads ns/query | speedup | goal ≥ 1.7 |", "|---|---|---|---|---|---|"]
        for r in result["threads"]:
            verdict = "met" if r["speedup"] >= THREAD_SCALING_GOAL else "missed"
            lines.append(
                f"| {r['what']} | {r['M']:,} | {r['one_thread_ns']:.0f} | {r['two_threads_ns']:.0f} | {r['speedup']:.2f}× | {verdict} |"
            )
    if result.get("small"):
        lines += ["", "Small call (1 trajectory, 100 queries, SO3 k=4 float64; build: 20 knots, checks on)", ""]
        lines += ["| kernels | call | µs per call | goal |", "|---|---|---|---|"]
        for r in result["small"]:
            goal = SMALL_CALL_GOAL_US[r["what"]]
            lines.append(
                f"| {r['backend']} | {r['what']} | {r['call_us']:.0f} | ≤ {goal:.0f} µs ({_verdict(r['call_us'], goal)}) |"
            )

    lines += [
        "",
        "### 2. Table 1: product rule / recursion (evaluation time, float64, same run)",
        "",
        "| group | k | derivatives | recursive ns/query | product ns/query | ours | paper | |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["table1"]:
        what = "vel." if r["derivatives"] == 1 else "vel. + acc."
        ok = "≥ paper" if r["speedup"] >= r["paper"] else "below paper"
        lines.append(
            f"| {r['group']} | {r['order']} | {what} | {r['recursive_ns']:.0f} | {r['product_ns']:.0f} | "
            f"{r['speedup']:.2f} | {r['paper']:.2f} | {ok} |"
        )

    lines += [
        "",
        "### 3. Scaling (SO3 k=4 float64, value + velocity + acceleration, no autograd)",
        "",
        "| sweep | kernels | trajectories B | queries each M | µs per call | ns/query | queries/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["scaling"]["rows"]:
        lines.append(
            f"| {r['sweep']} | {r['backend']} | {r['B']} | {r['M']} | {r['call_us']:.1f} | "
            f"{r['ns_per_query']:.0f} | {r['queries_per_s']:.3g} |"
        )

    if result["memory"]:
        lines += [
            "",
            f"### 4. Peak memory per query (SO3 k=4 float64, {ts.get_kernels()} kernels, peak RSS above the RSS before the call)",
            "",
            "| call | M | peak bytes/query | of which outputs (value+vel+acc) |",
            "|---|---|---|---|",
        ]
        for r in result["memory"]:
            lines.append(f"| {r['what']} | {r['M']:,} | {r['peak_bytes_per_query']:.0f} | {r['output_bytes_per_query']:.0f} |")
    return "\n".join(lines) + "\n"


def plot(result: dict, out: Path) -> list[Path]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    written = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, sweep, xkey, xlabel in (
        (axes[0], "queries", "M", "queries per call (1 trajectory)"),
        (axes[1], "trajectories", "B", "trajectories per call (100 queries each)"),
    ):
        for backend in sorted({r["backend"] for r in result["scaling"]["rows"]}):
            rows = [r for r in result["scaling"]["rows"] if r["sweep"] == sweep and r["backend"] == backend]
            ax.loglog([r[xkey] for r in rows], [r["queries_per_s"] for r in rows], "o-", label=backend)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("queries / s")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle("SO(3) k=4 float64: throughput vs batch size (flat left part: per-call overhead dominates)")
    written.append(_save(plt, fig, out / "throughput.png"))

    fig, ax = plt.subplots(figsize=(9, 4))
    rows = result["table1"]
    labels = [f"{r['group']} k={r['order']}\n{'vel' if r['derivatives'] == 1 else 'vel+acc'}" for r in rows]
    x = range(len(rows))
    ax.bar([i - 0.2 for i in x], [r["speedup"] for r in rows], 0.4, label="torchspline (same run)")
    ax.bar([i + 0.2 for i in x], [r["paper"] for r in rows], 0.4, label="paper Table 1")
    ax.set_xticks(list(x), labels, fontsize=7)
    ax.set_ylabel("product rule / recursion")
    ax.legend()
    ax.set_title("Speedup of the O(k) recursion over the product rule")
    written.append(_save(plt, fig, out / "table1.png"))
    return written


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run(quick: bool, compile_kernels: bool | None, threads: int, log=_log) -> dict:
    torch.set_num_threads(threads)
    backends = (["native"] if ts.native_available() else []) + ["torch"] + (["compiled"] if compile_kernels else [])
    M = 100_000 if quick else 1_000_000
    rounds = 3 if quick else 5
    result = {"mode": "quick" if quick else "full", "date": time.strftime("%Y-%m-%d"), "machine": machine_info(threads)}
    log("goals …")
    result["goals"] = goals(M, rounds, backends, list(DTYPES), log)
    log("small call and thread scaling …")
    result["small"] = small_call(rounds, backends)
    result["threads"] = thread_scaling(M, rounds)
    log("Table 1 …")
    result["table1"] = table1(10_000 if quick else 100_000, rounds)
    log("scaling …")
    query_sizes = [10, 100, 1_000, 10_000, 100_000] + ([] if quick else [1_000_000])
    batch_sizes = [1, 10, 100, 1_000] + ([] if quick else [10_000])
    result["scaling"] = scaling(query_sizes, batch_sizes, rounds, 0.02 if quick else 0.1, backends)
    log("memory …")
    result["memory"] = memory(M)
    return result


def main(argv: list[str] | None = None) -> dict:
    parser = cli.parser("benchmarks.speed", __doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10⁵ queries, 3 rounds (~2 min)")
    parser.add_argument(
        "--compile",
        dest="compile_kernels",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also measure the compiled kernels (minutes of compilation per case)",
    )
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument(
        "--out", type=Path, default=Path("out/benchmarks/speed"), help="output folder for results.json and results.md"
    )
    cli.add_debug(parser)
    args = parser.parse_args(argv)
    result = run(args.quick, args.compile_kernels, args.threads)
    text = markdown(result)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "speed.md").write_text(text)
    (args.out / "speed.json").write_text(json.dumps(result, indent=1, default=str))
    for path in [args.out / "speed.md", args.out / "speed.json"] + plot(result, args.out):
        print(f"wrote {path}")
    return result


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "benchmarks.speed"))
