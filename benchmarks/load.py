"""Speed under load: the same evaluation idle and beside a competing CPU-bound process, per kernel backend.

    python -m benchmarks.load            # ~2 min: SO(3) k = 4 float64, 2·10⁵ queries, 2 threads
    python -m benchmarks.load --rounds 9 --queries 1000000
    python -m benchmarks.load --fit 2    # also the real-data fit (train.fit_imu), 2 idle + 2 loaded runs
    python -m benchmarks.load --fit 2 --fit-data ../shared/data/broad/broad_09_fast_rotation_with_breaks_B_full.csv.gz

A machine is rarely idle: on 2 cores another process (a build, a test run, a data loader) takes one
core for a while. Kernels made of thousands of small parallel regions then stall at every barrier
waiting for the descheduled thread (measured before the native kernels: 7.9× slower, up to 16×).
This benchmark times forward (no grad) and forward + analytic backward, alternating idle samples and
samples with a competitor running — a Python busy loop in a subprocess, started before and ended by
its pid right after each loaded sample (and bounded by its own timeout, so it can never outlive the
run) — and reports the median loaded / idle ratio for each backend. Ratios are taken within one run.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

import torchspline as ts
from benchmarks.speed import make_spline, random_times
from torchspline import _cli as cli

COMPETITOR = "import time\nend = time.time() + {limit}\nwhile time.time() < end:\n    pass\n"


class Competitor:
    """One CPU-bound process for the duration of a ``with`` block (killed by pid on exit)."""

    def __init__(self, limit_s: float = 120.0) -> None:
        self.limit_s = limit_s

    def __enter__(self) -> Competitor:
        self.process = subprocess.Popen([sys.executable, "-c", COMPETITOR.format(limit=self.limit_s)])
        time.sleep(0.2)  # let it start spinning
        return self

    def __exit__(self, *exc) -> None:
        self.process.kill()
        self.process.wait()


def _sample(fn, repeats: int) -> float:
    fn()  # warm-up (and the allocator's caches)
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def run(queries: int, rounds: int, backends: list[str], threads: int, log=print, sample_s: float = 0.3) -> list[dict]:
    torch.set_num_threads(threads)
    spline = make_spline("SO3", 4, torch.float64)
    t = random_times(spline, queries)
    weights = [torch.randn(shape, dtype=torch.float64) for shape in ((queries, 3, 3), (queries, 3), (queries, 3))]

    def forward():
        with torch.no_grad():
            spline.evaluate(t, 2)

    def forward_backward():
        spline.delta.grad = None
        out = spline.evaluate(t, 2)
        sum((w * x).sum() for w, x in zip(weights, (out.value, out.velocity, out.acceleration))).backward()

    rows = []
    for backend in backends:
        ts.set_kernels(backend)
        for what, fn in (("fwd", forward), ("fwd+bwd", forward_backward)):
            repeats = max(1, round(sample_s / max(_sample(fn, 1), 1e-4)))  # ~sample_s per sample
            idle, loaded = [], []
            for r in range(rounds):
                idle.append(_sample(fn, repeats))
                with Competitor():
                    loaded.append(_sample(fn, repeats))
                log(f"  {backend} {what} round {r + 1}/{rounds}: idle {idle[-1] * 1e3:.1f} ms, loaded {loaded[-1] * 1e3:.1f} ms")
            ratios = [b / a for a, b in zip(idle, loaded)]
            rows.append(
                {
                    "backend": backend,
                    "what": what,
                    "idle_ms": statistics.median(idle) * 1e3,
                    "loaded_ms": statistics.median(loaded) * 1e3,
                    "ratio_median": statistics.median(ratios),
                    "ratio_max": max(ratios),
                    "queries": queries,
                    "threads": threads,
                }
            )
    return rows


def fit_under_load(rounds: int, threads: int, backend: str, log=print, data: Path | None = None) -> dict:
    """Wall time of the real-data fit (``python -m train.fit_imu``, a subprocess, on ``data`` or its
    default recording, with its plots) idle and loaded."""
    env = {**os.environ, "TORCHSPLINE_KERNELS": backend}
    times: dict[str, list[float]] = {"idle": [], "loaded": []}
    with tempfile.TemporaryDirectory() as out:
        command = [sys.executable, "-m", "train.fit_imu", "--out", out, "--threads", str(threads)]
        if data is not None:
            command += ["--data", str(data)]
        for r in range(rounds):
            for state in ("idle", "loaded"):
                start = time.perf_counter()
                if state == "idle":
                    subprocess.run(command, check=True, capture_output=True, env=env)
                else:
                    with Competitor(limit_s=600.0):
                        subprocess.run(command, check=True, capture_output=True, env=env)
                times[state].append(time.perf_counter() - start)
                log(f"  fit ({backend}) round {r + 1}/{rounds} {state}: {times[state][-1]:.1f} s")
    idle, loaded = statistics.median(times["idle"]), statistics.median(times["loaded"])
    return {
        "backend": backend, "idle_s": idle, "loaded_s": loaded, "ratio": loaded / idle, "runs": rounds, "threads": threads,
        "data": str(data) if data is not None else "the bundled 30 s excerpt",
    }  # fmt: skip


def markdown(rows: list[dict], fits: list[dict] | None = None) -> str:
    lines = [
        f"SO(3) k=4 float64, {rows[0]['queries']:,} queries, {rows[0]['threads']} threads, one competing CPU-bound process",
        "",
        "| backend | what | idle (ms) | loaded (ms) | loaded / idle (median) | worst round |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['backend']} | {r['what']} | {r['idle_ms']:.1f} | {r['loaded_ms']:.1f} | {r['ratio_median']:.2f}× | {r['ratio_max']:.2f}× |"
        )
    if fits:
        lines += ["", f"Real-data fit (`python -m train.fit_imu` on {fits[0]['data']}, whole process, wall time, medians)", ""]
        lines += ["| backend | threads | idle (s) | loaded (s) | loaded / idle |", "|---|---|---:|---:|---:|"]
        for f in fits:
            lines.append(f"| {f['backend']} | {f['threads']} | {f['idle_s']:.1f} | {f['loaded_s']:.1f} | {f['ratio']:.2f}× |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    parser = cli.parser("benchmarks.load", __doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=200_000, help="queries per timed call")
    parser.add_argument("--rounds", type=int, default=5, help="round-robin rounds (median)")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument(
        "--backends", nargs="+", default=["native", "torch"] if ts.native_available() else ["torch"], help="the kernels to time"
    )
    parser.add_argument("--fit", type=int, default=0, metavar="RUNS", help="also time the real-data fit, RUNS idle and loaded")
    parser.add_argument(
        "--fit-data", type=cli.existing_path, default=None, metavar="PATH", help="the recording of --fit (default: fit_imu's)"
    )
    parser.add_argument("--out", type=Path, default=Path("out/benchmarks/load"), help="output folder for the results")
    cli.add_debug(parser)
    args = parser.parse_args(argv)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    rows = run(args.queries, args.rounds, args.backends, args.threads, log=log)
    fits = [fit_under_load(args.fit, args.threads, b, log, args.fit_data) for b in args.backends] if args.fit else []
    text = markdown(rows, fits)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "load.md").write_text(text + "\n")
    (args.out / "load.json").write_text(json.dumps({"evaluation": rows, "fit": fits}, indent=1))
    return rows


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "benchmarks.load"))
