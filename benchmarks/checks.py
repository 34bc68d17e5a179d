"""What the input value checks cost on a small call, with and without ``ts.unchecked()``.

    python -m benchmarks.checks            # ~20 s: 1 trajectory × 100 queries, every kind
    python -m benchmarks.checks --quick    # ~3 s

The value checks (finite knots and times, times inside [t0, t_max]) read the data, so each costs a
host synchronization; on a small call that is a visible share of the time. Each case is timed
round-robin (checked, unchecked, checked, …) in one process, and the medians are reported with
their difference per call. Measured: evaluation of value + velocity + acceleration without autograd
(``torch.no_grad``), and construction + evaluation (the constructor checks the knots: finite and on
the manifold).
"""

from __future__ import annotations

import statistics
import sys

import torch

import torchspline as ts
from benchmarks.speed import _timed as _time_per_call
from torchspline import _cli as cli

KINDS = ts.splines.kind_names()


def _knots(kind: ts.SplineKind, num_knots: int, generator: torch.Generator) -> torch.Tensor:
    tangents = 0.3 * torch.randn(num_knots, kind.tangent_dim, generator=generator, dtype=torch.float64)
    return kind.from_tangents(tangents.cumsum(0))


def measure(kind_name: str, rounds: int, min_seconds: float, queries: int = 100) -> dict:
    kind = ts.kind_by_name(kind_name, 3)
    g = torch.Generator().manual_seed(0)
    knots = _knots(kind, 20, g)
    spline = kind.make_spline(knots, order=4, dt=0.1, trainable=False)
    t = torch.linspace(spline.t0, spline.t_max, queries, dtype=torch.float64)

    def evaluate():
        with torch.no_grad():
            spline.evaluate(t, 2)

    def build_and_evaluate():
        with torch.no_grad():
            kind.make_spline(knots, order=4, dt=0.1, trainable=False).evaluate(t, 2)

    samples: dict[str, list[float]] = {
        name: [] for name in ("eval_checked", "eval_unchecked", "build_checked", "build_unchecked")
    }
    for fn in (evaluate, build_and_evaluate):  # warm-up (allocator, per-knot tables)
        fn()
    for _ in range(rounds):
        samples["eval_checked"].append(_time_per_call(evaluate, min_seconds))
        with ts.unchecked():
            samples["eval_unchecked"].append(_time_per_call(evaluate, min_seconds))
        samples["build_checked"].append(_time_per_call(build_and_evaluate, min_seconds))
        with ts.unchecked():
            samples["build_unchecked"].append(_time_per_call(build_and_evaluate, min_seconds))
    us = {name: 1e6 * statistics.median(values) for name, values in samples.items()}
    return {"kind": kind_name, **us}


def run(quick: bool) -> list[dict]:
    rounds, min_seconds = (3, 0.1) if quick else (7, 0.3)
    return [measure(kind, rounds, min_seconds) for kind in KINDS]


def table(rows: list[dict]) -> str:
    lines = [
        "| kind | evaluate, checked µs | unchecked µs | checks cost | build + evaluate, checked µs | unchecked µs | checks cost |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e = r["eval_checked"] - r["eval_unchecked"]
        b = r["build_checked"] - r["build_unchecked"]
        lines.append(
            f"| {r['kind']} | {r['eval_checked']:.1f} | {r['eval_unchecked']:.1f} | {e:.1f} µs "
            f"({100 * e / r['eval_checked']:.0f}%) | {r['build_checked']:.1f} | {r['build_unchecked']:.1f} | "
            f"{b:.1f} µs ({100 * b / r['build_checked']:.0f}%) |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = cli.parser("benchmarks.checks", __doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer, shorter rounds (~3 s)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1: a small call)")
    cli.add_debug(parser)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(
        f"Input-check overhead, 1 trajectory × 100 queries, order 4, float64, {args.threads} thread(s), "
        "median of round-robin rounds:\n"
    )
    print(table(run(args.quick)))


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "benchmarks.checks"))
