"""Recursive (O(k)) vs product-rule time derivatives, measured round-robin in one process.

    python -m benchmarks.derivatives [--queries 20000] [--repeats 7] [--orders 4 5 6]

For each group (SO3, SE3), order k and derivative count (1 = velocity, 2 = + acceleration), the
cases are run in interleaved rounds so machine noise hits all of them alike; the table reports the
median ns/query of each method and their same-run ratio (product / recursive).
"""

from __future__ import annotations

import statistics
import sys
import time

import torch

import torchspline as ts
from torchspline import _cli as cli


def _spline(group: str, order: int, num_knots: int, dtype: torch.dtype) -> ts.splines.UniformSpline:
    g = torch.Generator().manual_seed(0)
    kind = ts.kind_by_name(group.lower())
    knots = kind.from_tangents(torch.randn(num_knots, kind.tangent_dim, generator=g, dtype=torch.float64))
    return kind.make_spline(knots.to(dtype), order=order, dt=1.0, trainable=False)


def run(queries: int, repeats: int, orders: list[int], dtype: torch.dtype) -> list[dict]:
    cases = []
    for group in ("SO3", "SE3"):
        for order in orders:
            spline = _spline(group, order, 100, dtype)
            t = torch.rand(queries, generator=torch.Generator().manual_seed(1), dtype=dtype) * spline.t_max
            for derivatives in (1, 2):
                cases.append(
                    {
                        "group": group,
                        "order": order,
                        "derivatives": derivatives,
                        "spline": spline,
                        "t": t,
                        "times": {"recursive": [], "product": []},
                    }
                )
    for _ in range(repeats):  # round-robin: every case once per round
        for case in cases:
            for method in ("recursive", "product"):
                start = time.perf_counter()
                case["spline"].evaluate(case["t"], case["derivatives"], method)
                case["times"][method].append(time.perf_counter() - start)
    rows = []
    for case in cases:
        rec = statistics.median(case["times"]["recursive"]) / queries * 1e9
        prod = statistics.median(case["times"]["product"]) / queries * 1e9
        rows.append(
            {
                "group": case["group"],
                "order": case["order"],
                "derivatives": case["derivatives"],
                "recursive_ns": rec,
                "product_ns": prod,
                "speedup": prod / rec,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = cli.parser("benchmarks.derivatives", __doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=20_000, help="queries per timed call")
    parser.add_argument("--repeats", type=int, default=7, help="timed rounds (median)")
    parser.add_argument("--orders", type=int, nargs="+", default=[4, 5, 6], help="spline orders k")
    parser.add_argument("--float32", action="store_true", help="time float32 instead of float64")
    cli.add_debug(parser)
    args = parser.parse_args(argv)
    dtype = torch.float32 if args.float32 else torch.float64
    rows = run(args.queries, args.repeats, args.orders, dtype)
    print(
        f"{args.queries} random queries on 100 knots, {dtype}, {torch.get_num_threads()} threads, "
        f"median of {args.repeats} round-robin rounds\n"
    )
    print("| group | k | derivatives | recursive ns/query | product ns/query | product / recursive |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        what = "vel." if r["derivatives"] == 1 else "vel. + acc."
        print(f"| {r['group']} | {r['order']} | {what} | {r['recursive_ns']:.0f} | {r['product_ns']:.0f} | {r['speedup']:.2f} |")


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "benchmarks.derivatives"))
