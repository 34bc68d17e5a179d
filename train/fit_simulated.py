"""Simulated trajectory fit of Sommer et al. (CVPR 2020, §6.1, Table 1): analytic vs autograd Jacobians.

    python -m train.fit_simulated                      # 12 cases (SO3/SE3 × k = 4, 5, 6 × vel/acc)
    python -m train.fit_simulated --threads 1          # single-threaded, as the paper ran
    python -m train.fit_simulated --quick              # k = 4 only, small problems, 1 repeat (seconds)
    python -m train.fit_simulated --groups SO3 --orders 4 6 --configs acc --repeats 5

The experiment (Sommer et al. (CVPR 2020) §6.1): a ground-truth spline of KNOTS + k knots 2 s apart (knots: a random
walk of tangent steps), 25 value measurements and 2020 velocity ("vel") or acceleration ("acc")
measurements evenly spread over the valid time range, generated from the ground truth plus Gaussian
noise (``--noise``, default 1e-3, so that the minimum cost is positive and comparable between the
solvers; 0 gives exact measurements). The spline to fit starts from perturbed ground-truth knots,
Exp(δ) X with δ ~ N(0, σ² I) (``--sigma``, default 0.3: 5 iterations, like the paper), and
Levenberg–Marquardt minimizes the sum of squared residuals (:class:`~torchspline.estimation.PoseResidual`
+ :class:`~torchspline.estimation.VelocityResidual` or :class:`~torchspline.estimation.AccelerationResidual`).
Each case is solved three ways from the same initial knots:

- ``analytic``            recursive derivatives and the O(k) analytic Jacobians;
- ``autograd-recursive``  forward-mode autograd through the recursive derivatives (the paper's "Ours",
  Ceres autodiff through the recursion);
- ``autograd-product``    forward-mode autograd through the product-rule derivatives (the paper's
  "Baseline").

The three must reach the same cost and knots with the same number of iterations (checked and
reported). Times are per complete solve (:func:`~torchspline.estimation.solve`), medians over
``--repeats`` rounds that alternate the methods (round-robin, rotating the order) so machine noise
hits them alike. Tiny untimed solves first pay torch's one-time costs; ``--warmup N`` adds N untimed
full solves per method and case (default 0; a default run took 4 min on 2 shared cores at load ≈ 1.5–2,
and 23 min with ``--warmup 1`` at load ≈ 3). The speedups product / recursive (autograd) are
comparable to the paper's Speedup column; product / analytic shows what the analytic Jacobians add.
The paper's absolute times (C++, Ceres, one thread on a Xeon E5-1620) are printed
beside for reference only.

Outputs in ``--out`` (default out/fit_simulated): ``table.md`` (the printed Markdown table) and
``results.json`` (settings, torch version and thread count, per-case timings, iterations, costs).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

import torchspline as ts
import torchspline.estimation as est

from . import cli

GROUPS = ("SO3", "SE3")
ORDERS = (4, 5, 6)
CONFIGS = ("acc", "vel")  # the paper's row order
METHODS = {  # name -> keyword arguments of est.solve
    "analytic": {"jacobians": "analytic", "derivatives": "recursive"},
    "autograd-recursive": {"jacobians": "autograd", "derivatives": "recursive"},
    "autograd-product": {"jacobians": "autograd", "derivatives": "product"},
}
DT = 2.0  # knot spacing (s)
STEP = 0.3  # std of each tangent component of the ground-truth random walk, per knot

# Paper 000, Table 1: (Ours [s], Baseline [s], Speedup), C++/Ceres autodiff, single thread.
PAPER_TABLE1 = {
    ("SO3", 4, "acc"): (0.057, 0.147, 2.57),
    ("SO3", 4, "vel"): (0.058, 0.088, 1.52),
    ("SO3", 5, "acc"): (0.081, 0.280, 3.45),
    ("SO3", 5, "vel"): (0.082, 0.141, 1.73),
    ("SO3", 6, "acc"): (0.117, 0.520, 4.43),
    ("SO3", 6, "vel"): (0.111, 0.217, 1.95),
    ("SE3", 4, "acc"): (0.277, 0.587, 2.12),
    ("SE3", 4, "vel"): (0.253, 0.334, 1.32),
    ("SE3", 5, "acc"): (0.445, 1.196, 2.69),
    ("SE3", 5, "vel"): (0.405, 0.581, 1.43),
    ("SE3", 6, "acc"): (0.644, 2.332, 3.62),
    ("SE3", 6, "vel"): (0.590, 0.936, 1.59),
}

FULL = {
    "knots": 100,
    "value_measurements": 25,
    "derivative_measurements": 2020,
    "repeats": 3,
    "warmup": 0,
    "orders": list(ORDERS),
}
QUICK = {"knots": 12, "value_measurements": 8, "derivative_measurements": 240, "repeats": 1, "warmup": 0, "orders": [4]}

# Agreement checks between the methods (the analytic solve is the reference).
COST_RTOL = 1e-8  # |Δ cost| ≤ COST_RTOL · cost + COST_ATOL · initial cost
COST_ATOL = 1e-12
KNOT_TOL = 1e-6  # max |Log(X_a X_b⁻¹)| over the knots (rad, m)


def _kind(group: str) -> ts.SplineKind:
    """The spline kind of a group label ("SO3", "SE3")."""
    return ts.kind_by_name(group.lower())


def knot_distance(group: str, A: torch.Tensor, B: torch.Tensor) -> float:
    """max over knots of |Log(A_n B_n⁻¹)| (the left error between two knot sets)."""
    return float(_kind(group).error(A, B).norm(dim=-1).max())


def make_case(
    group: str,
    order: int,
    config: str,
    *,
    knots: int,
    value_measurements: int,
    derivative_measurements: int,
    sigma: float,
    noise: float,
    seed: int,
) -> dict:
    """Ground truth, measurements (as residual blocks) and the perturbed initial spline of one case."""
    g = torch.Generator().manual_seed(seed)
    kind = _kind(group)
    lie, D = kind.group, kind.tangent_dim
    N = knots + order
    f64 = torch.float64
    steps = lie.exp(STEP * torch.randn(N, D, generator=g, dtype=f64))  # random walk of tangents
    X = [steps[0]]
    for n in range(1, N):
        X.append(X[-1] @ steps[n])
    X = torch.stack(X)
    truth = kind.make_spline(X, order=order, dt=DT, trainable=False)
    t_value = torch.linspace(truth.t0, truth.t_max, value_measurements, dtype=f64)
    t_deriv = torch.linspace(truth.t0, truth.t_max, derivative_measurements, dtype=f64)
    with torch.no_grad():
        values = truth.evaluate(t_value, derivatives=0).value
        out = truth.evaluate(t_deriv, derivatives=2)
    derivs = out.velocity if config == "vel" else out.acceleration
    if noise > 0:
        values = lie.exp(noise * torch.randn(value_measurements, D, generator=g, dtype=f64)) @ values
        derivs = derivs + noise * torch.randn(derivs.shape, generator=g, dtype=f64)
    derivative_residual = est.VelocityResidual if config == "vel" else est.AccelerationResidual
    residuals = [est.PoseResidual(t_value, values), derivative_residual(t_deriv, derivs)]
    initial = kind.make_spline(
        lie.exp(sigma * torch.randn(N, D, generator=g, dtype=f64)) @ X, order=order, dt=DT, trainable=False
    )
    return {"truth": X, "initial": initial, "residuals": residuals, "num_knots": N}


def solve_once(case: dict, method: str) -> tuple[float, est.SolverResult, torch.Tensor]:
    """One timed solve from a fresh copy of the initial spline: (seconds, result, final knots)."""
    spline = copy.deepcopy(case["initial"])
    problem = est.Problem(spline, case["residuals"])
    start = time.perf_counter()
    result = est.solve(problem, **METHODS[method])
    seconds = time.perf_counter() - start
    return seconds, result, spline.knots.detach().clone()


def warm_up(methods: list[str]) -> None:
    """One tiny solve per method and group: pays torch's one-time costs (forward-mode AD loads its
    decompositions on first use, ~1 s) before anything is timed, even without ``--warmup``."""
    for group in GROUPS:
        case = make_case(group, 4, "acc", knots=2, value_measurements=3, derivative_measurements=10, sigma=0.1, noise=0.0, seed=0)
        for m in methods:
            solve_once(case, m)


def _summary(result: est.SolverResult) -> dict:
    return {
        "iterations": result.num_iterations,
        "steps_tried": len(result.iterations),
        "initial_cost": result.initial_cost,
        "cost": result.cost,
        "termination": result.termination,
        "converged": result.converged,
    }


def run_case(group: str, order: int, config: str, settings: dict, methods: list[str]) -> dict:
    case = make_case(
        group,
        order,
        config,
        knots=settings["knots"],
        value_measurements=settings["value_measurements"],
        derivative_measurements=settings["derivative_measurements"],
        sigma=settings["sigma"],
        noise=settings["noise"],
        seed=settings["seed"],
    )
    outcome = {m: None for m in methods}
    knots = {}
    times: dict[str, list[float]] = {m: [] for m in methods}
    deterministic = True
    for _ in range(settings["warmup"]):
        for m in methods:
            _, result, X = solve_once(case, m)
            outcome[m], knots[m] = outcome[m] or _summary(result), knots.get(m, X)
    for r in range(settings["repeats"]):
        shift = r % len(methods)
        for m in methods[shift:] + methods[:shift]:  # round-robin, rotating who goes first
            seconds, result, X = solve_once(case, m)
            times[m].append(seconds)
            if outcome[m] is None:
                outcome[m], knots[m] = _summary(result), X
            elif result.cost != outcome[m]["cost"] or result.num_iterations != outcome[m]["iterations"]:
                deterministic = False
    row = {
        "group": group,
        "order": order,
        "config": config,
        "num_knots": case["num_knots"],
        "methods": {},
        "deterministic": deterministic,
    }
    for m in methods:
        row["methods"][m] = {
            **outcome[m],
            "seconds": statistics.median(times[m]),
            "samples": times[m],
            "max_error_vs_truth": knot_distance(group, knots[m], case["truth"]),
        }
    row["initial_error_vs_truth"] = knot_distance(group, case["initial"].knots, case["truth"])
    ref = methods[0]
    c_ref, c0 = outcome[ref]["cost"], outcome[ref]["initial_cost"]
    row["max_cost_difference"] = max(abs(outcome[m]["cost"] - c_ref) for m in methods)
    row["max_knot_difference"] = max(knot_distance(group, knots[m], knots[ref]) for m in methods)
    row["same_iterations"] = len({outcome[m]["iterations"] for m in methods}) == 1
    row["agree"] = (
        row["same_iterations"]
        and row["max_knot_difference"] <= KNOT_TOL
        and row["max_cost_difference"] <= COST_RTOL * abs(c_ref) + COST_ATOL * c0
        and all(outcome[m]["converged"] for m in methods)
    )
    seconds = {m: row["methods"][m]["seconds"] for m in methods}
    if "autograd-product" in seconds:
        for m, key in (
            ("autograd-recursive", "speedup_product_over_autograd_recursive"),
            ("analytic", "speedup_product_over_analytic"),
        ):
            if m in seconds:
                row[key] = seconds["autograd-product"] / seconds[m]
    paper = PAPER_TABLE1.get((group, order, config))
    if paper:
        row["paper"] = {"ours_s": paper[0], "baseline_s": paper[1], "speedup": paper[2]}
    return row


def _fmt(x, spec: str) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def markdown_table(rows: list[dict], methods: list[str]) -> str:
    head = (
        ["group", "k", "config", "iters"]
        + [f"{m} [s]" for m in methods]
        + ["prod/rec (autograd)", "prod/analytic", "final cost", "agree", "paper Ours [s]", "paper Baseline [s]", "paper Speedup"]
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for r in rows:
        its = sorted({r["methods"][m]["iterations"] for m in methods})
        paper = r.get("paper", {})
        cells = [r["group"], str(r["order"]), r["config"], "/".join(map(str, its))]
        cells += [_fmt(r["methods"][m]["seconds"], ".3f") for m in methods]
        cells += [
            _fmt(r.get("speedup_product_over_autograd_recursive"), ".2f"),
            _fmt(r.get("speedup_product_over_analytic"), ".2f"),
            _fmt(r["methods"][methods[0]]["cost"], ".6g"),
            "yes" if r["agree"] else "**NO**",
            _fmt(paper.get("ours_s"), ".3f"),
            _fmt(paper.get("baseline_s"), ".3f"),
            _fmt(paper.get("speedup"), ".2f"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def environment(threads: int) -> dict:
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        usable = os.cpu_count()
    return {
        "torch": torch.__version__,
        "torchspline": ts.__version__,
        "python": platform.python_version(),
        "threads": threads,
        "usable_cpus": usable,
        "cpu_model": model,
        "loadavg_start": os.getloadavg() if hasattr(os, "getloadavg") else None,
    }


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = cli.parser("train.fit_simulated", __doc__.splitlines()[0], epilog="\n".join(__doc__.splitlines()[2:7]))
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"reduced run for tests: k = 4, {QUICK['knots']}+k knots, {QUICK['value_measurements']} value "
        f"and {QUICK['derivative_measurements']} derivative measurements, 1 repeat, no warm-up "
        "(explicit options below still override)",
    )
    p.add_argument("--groups", nargs="+", choices=GROUPS, default=list(GROUPS), help="the spline kinds to fit")
    p.add_argument("--orders", nargs="+", type=int, default=None, help=f"spline orders k (default {list(ORDERS)})")
    p.add_argument(
        "--configs",
        nargs="+",
        choices=CONFIGS,
        default=list(CONFIGS),
        help="vel: velocity measurements, acc: acceleration measurements",
    )
    p.add_argument(
        "--methods",
        nargs="+",
        choices=list(METHODS),
        default=list(METHODS),
        metavar="METHOD",
        help=f"solvers to compare, of {', '.join(METHODS)} (default all; the first is the reference of the agreement check)",
    )
    p.add_argument("--knots", type=int, default=None, help=f"the spline has KNOTS + k knots (default {FULL['knots']})")
    p.add_argument("--value-measurements", type=int, default=None, help=f"default {FULL['value_measurements']}")
    p.add_argument(
        "--derivative-measurements",
        type=int,
        default=None,
        help=f"velocity or acceleration measurements (default {FULL['derivative_measurements']})",
    )
    p.add_argument(
        "--sigma",
        type=float,
        default=0.3,
        help="std of each component of the left perturbation Exp(δ) of the initial knots "
        "(default 0.3: 5 LM iterations in every case, as in the paper)",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=1e-3,
        help="std of the Gaussian measurement noise (value: left tangent; derivatives: additive); "
        "0 for exact measurements (default 1e-3)",
    )
    p.add_argument("--repeats", type=int, default=None, help=f"timed solves per method (median; default {FULL['repeats']})")
    p.add_argument(
        "--warmup", type=int, default=None, help=f"untimed solves per method and case first (default {FULL['warmup']})"
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch.set_num_threads (default: torch's default; the paper ran single-threaded: --threads 1)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the ground truth, noise and perturbation (default 0)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("out/fit_simulated"),
        help="output folder for table.md and results.json (default out/fit_simulated)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    cli.add_debug(p)
    args = p.parse_args(argv)
    base = QUICK if args.quick else FULL
    for name, value in base.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.repeats < 1 or args.warmup < 0:
        p.error("--repeats must be >= 1 and --warmup >= 0")
    counts = (args.knots, args.value_measurements, args.derivative_measurements)
    if any(k < 2 for k in args.orders) or min(counts) < 1:
        p.error("orders must be >= 2 and the knot and measurement counts >= 1")
    if args.threads is not None and args.threads < 1:
        p.error("--threads must be >= 1")
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    previous_threads = torch.get_num_threads()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        return _run(args)
    finally:
        torch.set_num_threads(previous_threads)


def _run(args: argparse.Namespace) -> dict:
    settings = {
        "knots": args.knots,
        "value_measurements": args.value_measurements,
        "derivative_measurements": args.derivative_measurements,
        "sigma": args.sigma,
        "noise": args.noise,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "seed": args.seed,
        "dt": DT,
        "step": STEP,
    }
    env = environment(torch.get_num_threads())
    cases = [(g, k, c) for g in args.groups for k in args.orders for c in args.configs]
    bar = cli.progress(len(cases), "cases", unit="case", enabled=not args.no_progress, every=1)
    started = time.perf_counter()
    warm_up(list(args.methods))
    rows = []
    for group, order, config in cases:
        bar.set_description(f"{group} k={order} {config}")
        rows.append(run_case(group, order, config, settings, list(args.methods)))
        bar.update()
    bar.close()
    wall = time.perf_counter() - started
    env["loadavg_end"] = os.getloadavg() if hasattr(os, "getloadavg") else None

    table = markdown_table(rows, list(args.methods))
    load = f", load average {env['loadavg_start'][0]:.2f} → {env['loadavg_end'][0]:.2f} (1 min)" if env["loadavg_start"] else ""
    header = (
        f"Simulated fit (Sommer et al. (CVPR 2020) §6.1): {args.knots}+k knots, dt = {DT:g} s, {args.value_measurements} value + "
        f"{args.derivative_measurements} derivative measurements, noise σ = {args.noise:g}, init perturbation σ = "
        f"{args.sigma:g}, float64, Levenberg–Marquardt.\n"
        f"Seconds per solve: median of {args.repeats} round-robin repeat(s) after {args.warmup} warm-up; "
        f"torch {env['torch']}, {env['threads']} thread(s), {env['usable_cpus']} usable CPU(s){load}."
    )
    notes = (
        "iters: accepted LM steps (one number when all methods agree). agree: same iterations, same cost "
        f"(rtol {COST_RTOL:g}), knots within {KNOT_TOL:g} of the reference, all converged. "
        "prod/rec = autograd-product / autograd-recursive (the paper's Speedup); paper times are C++/Ceres, "
        "single thread, for reference only."
    )
    text = f"{header}\n\n{table}\n\n{notes}\n"
    print(text)
    disagree = [f"{r['group']} k={r['order']} {r['config']}" for r in rows if not r["agree"]]
    if disagree:
        print("WARNING: the methods disagree in: " + ", ".join(disagree), file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text(text)
    results = {
        "settings": settings,
        "methods": {m: METHODS[m] for m in args.methods},
        "environment": env,
        "wall_seconds": wall,
        "quick": args.quick,
        "cases": rows,
        "tolerances": {"cost_rtol": COST_RTOL, "cost_atol_of_initial": COST_ATOL, "knots": KNOT_TOL},
    }
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "train.fit_simulated"))
