"""One training step through the spline layer: an MLP predicts knot tangents, SplineLayer evaluates them.

    python -m benchmarks.learning_step --quick     # seconds: batches 1 and 4, 2 rounds (the smoke test's run)
    python -m benchmarks.learning_step --profile   # full (~3 min on 2 cores): batches 1, 32, 256, and a profile of one batch-32 se3 step
    python -m benchmarks.learning_step --compile   # also the batch-32 se3 / so3xr3 steps through torch.compile (inductor)
    bash run.sh bench-learning [--quick]           # the same through the project's entry point

The step (the library's first use, a differentiable layer in training): a feature vector per sample
(64 values) → an MLP (64 → 256 → 256 → N·D, ReLU, float64) → N = 20 knot tangents →
``ts.SplineLayer(group, num_knots=20, order=4, dt=0.1)`` evaluated at 200 query times per sample
(evenly spaced over the whole valid range, shared by the batch) → value, velocity and acceleration
→ a mean squared error against a fixed target (the layer's output for fixed random tangents) →
``backward()`` → an Adam step. Groups se3, so3xr3 and so3; batches 1, 32 and 256; float64;
2 threads (``--threads``).

Per case the table gives (medians over interleaved rounds, after warm-up steps):

- network: the same MLP step with a mean squared error on its output only (no spline);
- whole step: the step above; spline share = whole − network (the layer, its loss terms and their
  backward);
- operators: the self CPU time of the torchspline native operators (``torch.ops.torchspline.*``:
  ``lie_forward``, ``lie_backward``, ``rd_forward``, ``rd_backward``, ``locate``, ``lie_retract``,
  ``lie_retract_backward``, ``lie_differences``, ``lie_check``) per step, from torch.profiler
  (record_shapes off) over separate profiled steps; "outside the operators" = spline share − operators,
  the time the layer spends around its kernels.

PyPose comparison (se3, when ``pypose`` is importable; ``pip install -e .[bench]``): the same MLP
predicts 20 SE(3) knots as ``pp.se3(ξ).Exp()``; ``pp.bspline(knots, interval=1/12)`` gives the cubic
B-spline's poses at 12 points per segment plus the end pose, 17·12 + 1 = 205 poses per sample
(pypose evaluates poses only, at a fixed interval); the loss is a mean squared error of the poses'
7-vectors (translation, quaternion) against fixed targets. Ours is timed beside it with a value-only
loss at the same 205 times (``derivatives=0``, 4×4 matrices); both curves are the same cumulative
cubic B-spline on the same knots, which the run checks (largest difference of the poses).

``--compile [GROUP …]``: the batch-32 step of those groups (default se3 and so3xr3) once more with
its loss function — layer, evaluation and loss terms — through ``torch.compile(fullgraph=True)``
(inductor), timed beside the eager step; its warm-up time includes the compilation.

Outputs in ``--out`` (default out/benchmarks/learning_step): ``results.json`` and ``results.md``.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

import torchspline as ts
from benchmarks.machine import machine_info, torch_threads
from benchmarks.speed import _timed
from torchspline import _cli as cli

GROUPS = ("se3", "so3xr3", "so3")
BATCHES = (1, 32, 256)
QUICK_BATCHES = (1, 4)
NUM_KNOTS, ORDER, DT, QUERIES = 20, 4, 0.1, 200
FEATURES, HIDDEN = 64, 256
DTYPE = torch.float64
OPERATOR_PREFIX = "torchspline::"
PYPOSE_PER_SEGMENT = 12  # pp.bspline's interval = 1/12: 17 segments · 12 + the end pose = 205 poses
PROFILE_ROWS = 15


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _mlp(out_features: int, seed: int) -> nn.Module:
    with torch.random.fork_rng(devices=[]):  # seeded weights; the caller's random state is left as it was
        torch.manual_seed(seed)
        return nn.Sequential(
            nn.Linear(FEATURES, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, out_features)
        ).to(DTYPE)


def query_times(layer: ts.SplineLayer, M: int = QUERIES) -> torch.Tensor:
    """M evenly spaced times over the layer's whole valid range [t0, t_max]."""
    return torch.linspace(layer.t0, layer.t_max, M, dtype=DTYPE)


class Step:
    """One training step (zero_grad, forward, loss, backward, Adam step) of one case, callable."""

    def __init__(self, group: str, batch: int, what: str, seed: int = 0) -> None:
        self.group, self.batch, self.what = group, batch, what
        self.layer = ts.SplineLayer(group, num_knots=NUM_KNOTS, order=ORDER, dt=DT)
        D = self.layer.tangent_dim
        self.net = _mlp(NUM_KNOTS * D, seed)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=1e-3)
        g = torch.Generator().manual_seed(seed + 1)
        self.x = torch.randn(batch, FEATURES, generator=g, dtype=DTYPE)
        true_tangents = 0.3 * torch.randn(batch, NUM_KNOTS, D, generator=g, dtype=DTYPE)
        if what == "network":
            self.target = true_tangents.reshape(batch, -1)
            self.loss = self._network_loss
        elif what == "whole":
            self.t = query_times(self.layer)
            with torch.no_grad():
                out = self.layer(true_tangents, self.t, derivatives=2)
            self.target = (out.value, out.velocity, out.acceleration)
            self.loss = self._spline_loss
        elif what == "compiled":  # the whole step's loss through torch.compile(fullgraph=True), inductor
            self.t = query_times(self.layer)
            with torch.no_grad():
                out = self.layer(true_tangents, self.t, derivatives=2)
            self.target = (out.value, out.velocity, out.acceleration)
            self.loss = torch.compile(self._spline_loss, fullgraph=True)
        elif what == "value":  # ours beside pypose: value only, at pypose's times
            self.t = pypose_times()
            with torch.no_grad():
                self.target = self.layer(true_tangents, self.t, derivatives=0).value
            self.loss = self._value_loss
        elif what == "pypose":
            import pypose as pp

            self.pp = pp
            with torch.no_grad():
                self.target = pp.bspline(pp.se3(true_tangents).Exp(), interval=1 / PYPOSE_PER_SEGMENT).tensor()
            self.loss = self._pypose_loss
        else:
            raise ValueError(f"unknown step {what!r}")

    def tangents(self) -> torch.Tensor:
        return self.net(self.x).view(self.batch, NUM_KNOTS, self.layer.tangent_dim)

    def _network_loss(self) -> torch.Tensor:
        return ((self.net(self.x) - self.target) ** 2).mean()

    def _spline_loss(self) -> torch.Tensor:
        out = self.layer(self.tangents(), self.t, derivatives=2)
        return sum(((x - y) ** 2).mean() for x, y in zip((out.value, out.velocity, out.acceleration), self.target))

    def _value_loss(self) -> torch.Tensor:
        return ((self.layer(self.tangents(), self.t, derivatives=0).value - self.target) ** 2).mean()

    def _pypose_loss(self) -> torch.Tensor:
        knots = self.pp.se3(self.tangents()).Exp()
        poses = self.pp.bspline(knots, interval=1 / PYPOSE_PER_SEGMENT)
        return ((poses.tensor() - self.target) ** 2).mean()

    def __call__(self) -> None:
        self.opt.zero_grad(set_to_none=True)
        self.loss().backward()
        self.opt.step()


def pypose_times() -> torch.Tensor:
    """The times of pp.bspline's poses on our time axis (knot spacing DT, no extrapolation): u = 0, 1/12, …
    in each of the N − 3 segments, then the end of the last segment."""
    segments = NUM_KNOTS - ORDER + 1
    u = torch.arange(0, 1, 1 / PYPOSE_PER_SEGMENT, dtype=DTYPE)
    t = (torch.arange(segments, dtype=DTYPE)[:, None] + u).reshape(-1)
    return torch.cat([t, torch.tensor([float(segments)], dtype=DTYPE)]) * DT


def pypose_skipped() -> str | None:
    """Why the PyPose comparison cannot run (None: pypose imports). Its import-time deprecation
    warnings (torch.jit.script) are pypose's own and silenced."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            import pypose  # noqa: F401
    except ImportError:
        return "pypose is not importable (pip install -e .[bench])"
    except Exception as error:  # an installed pypose that fails on this torch
        return f"importing pypose failed: {type(error).__name__}: {error}"
    return None


def pypose_agreement(seed: int = 3) -> float:
    """Largest absolute difference between pp.bspline's poses (as 4×4 matrices) and our se3 layer's
    values at the same times, for the same random knots (two knot sets)."""
    import pypose as pp

    layer = ts.SplineLayer("se3", num_knots=NUM_KNOTS, order=ORDER, dt=DT)
    tangents = 0.3 * torch.randn(2, NUM_KNOTS, 6, generator=torch.Generator().manual_seed(seed), dtype=DTYPE)
    with torch.no_grad():
        theirs = pp.bspline(pp.se3(tangents).Exp(), interval=1 / PYPOSE_PER_SEGMENT).matrix()
        ours = layer(tangents, pypose_times(), derivatives=0).value
    if theirs.shape != ours.shape:
        raise RuntimeError(f"pp.bspline gave {tuple(theirs.shape)}, our layer {tuple(ours.shape)}")
    return float((theirs - ours).abs().max())


def _profiler():
    """torch.profiler on the CPU, record_shapes off. Kineto's two USDT log lines per profile
    (profiler_start / _stop on stderr) are turned off unless KINETO_LOG_LEVEL is set; it is read when
    profiling starts."""
    from torch.profiler import ProfilerActivity, profile

    os.environ.setdefault("KINETO_LOG_LEVEL", "6")
    return profile(activities=[ProfilerActivity.CPU], record_shapes=False)


def operator_time(fn: Callable[[], None], steps: int) -> tuple[float, float]:
    """(seconds, calls) per step of the torchspline native operators: the summed self CPU time of the
    profiler events named torchspline::… over ``steps`` profiled steps."""
    with _profiler() as prof:
        for _ in range(steps):
            fn()
    events = [e for e in prof.key_averages() if e.key.startswith(OPERATOR_PREFIX)]
    return sum(e.self_cpu_time_total for e in events) * 1e-6 / steps, sum(e.count for e in events) / steps


def profile_table(fn: Callable[[], None], rows: int = PROFILE_ROWS) -> str:
    """torch.profiler's table of one step, top ``rows`` ops by self CPU time (after one unprofiled step)."""
    fn()
    with _profiler() as prof:
        fn()
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def run(
    groups: tuple[str, ...] = GROUPS,
    batches: tuple[int, ...] = BATCHES,
    rounds: int = 15,
    warmup: int = 3,
    min_sample_s: float = 0.2,
    profile_rounds: int | None = None,
    threads: int = 2,
    with_pypose: bool | None = None,
    with_profile: bool = False,
    compile_groups: tuple[str, ...] = (),
    log: Callable[[str], None] = _log,
) -> dict:
    """Every case's step timed round-robin, then the operators' time in ``profile_rounds`` (default:
    ``rounds``) round-robin rounds of one profiled step per case; on ``threads`` intra-op threads (the
    caller's count is restored afterwards)."""
    profile_rounds = rounds if profile_rounds is None else profile_rounds
    with torch_threads(threads):
        skipped = pypose_skipped() if "se3" in groups else "no se3 case"
        with_pypose = skipped is None if with_pypose is None else with_pypose and skipped is None
        cases = []
        for group in groups:
            for batch in batches:
                for what in ("network", "whole"):
                    cases.append({"group": group, "batch": batch, "what": what, "step": Step(group, batch, what)})
        compile_batch = 32 if 32 in batches else max(batches)
        for group in compile_groups:  # the first (warm-up) step includes the compilation
            cases.append(
                {"group": group, "batch": compile_batch, "what": "compiled", "step": Step(group, compile_batch, "compiled")}
            )
        if with_pypose and "se3" in groups:
            for batch in batches:
                for what in ("value", "pypose"):
                    cases.append({"group": "se3", "batch": batch, "what": what, "step": Step("se3", batch, what)})
        for case in cases:
            case["samples"], case["op_s"], case["op_calls"] = [], [], []
            start = time.perf_counter()
            for _ in range(warmup):
                case["step"]()
            case["warmup_s"] = time.perf_counter() - start
        log(f"{len(cases)} cases warmed up ({warmup} steps each)")
        for r in range(rounds):
            for case in cases if r % 2 == 0 else reversed(cases):
                case["samples"].append(_timed(case["step"], min_sample_s))
            log(f"  round {r + 1}/{rounds}")
        native = ts.native_available() and ts.get_kernels() == "native"
        if native:
            for r in range(profile_rounds):
                for case in cases if r % 2 == 0 else reversed(cases):
                    if case["what"] in ("whole", "value"):  # the steps that call the operators
                        seconds, calls = operator_time(case["step"], 1)
                        case["op_s"].append(seconds)
                        case["op_calls"].append(calls)
            log(f"  operator times: {profile_rounds} profiled steps per case")
        result = {
            "date": time.strftime("%Y-%m-%d %H:%M"),
            "machine": machine_info(threads),
            "kernels": ts.get_kernels(),
            "config": {
                "num_knots": NUM_KNOTS,
                "order": ORDER,
                "dt": DT,
                "queries": QUERIES,
                "features": FEATURES,
                "hidden": HIDDEN,
                "dtype": str(DTYPE).removeprefix("torch."),
                "threads": threads,
                "rounds": rounds,
                "warmup": warmup,
                "min_sample_s": min_sample_s,
                "profile_rounds": profile_rounds if native else 0,
            },
            "cases": [
                {k: c[k] for k in ("group", "batch", "what", "warmup_s", "samples")}
                | {
                    "step_s": statistics.median(c["samples"]),
                    "operator_samples_s": c["op_s"],
                    "operators_s": statistics.median(c["op_s"]) if c["op_s"] else None,
                    "operator_calls": statistics.median(c["op_calls"]) if c["op_calls"] else None,
                }
                for c in cases
            ],
        }
        result["rows"] = _rows(result["cases"])
        result["compiled_rows"] = _compiled_rows(result["cases"])
        if not with_pypose:
            result["pypose"] = {"skipped": skipped or "not asked for"}
        else:
            import pypose

            result["pypose"] = {
                "version": pypose.__version__,
                "poses": int(pypose_times().numel()),
                "interval": f"1/{PYPOSE_PER_SEGMENT}",
                "max_abs_difference": pypose_agreement(),
                "rows": _pypose_rows(result["cases"]),
            }
        if with_profile:
            batch = 32 if 32 in batches else max(batches)
            group = "se3" if "se3" in groups else groups[0]
            step = next(c["step"] for c in cases if (c["group"], c["batch"], c["what"]) == (group, batch, "whole"))
            result["profile"] = {"group": group, "batch": batch, "table": profile_table(step)}
        return result


def _quartiles(samples: list[float]) -> tuple[float, float]:
    """The first and third quartile of the samples (the spread the median leaves out)."""
    if len(samples) < 2:
        return samples[0], samples[0]
    q1, _, q3 = statistics.quantiles(samples, n=4)
    return q1, q3


def _rows(cases: list[dict]) -> list[dict]:
    by = {(c["group"], c["batch"], c["what"]): c for c in cases}
    rows = []
    for (group, batch, what), c in by.items():
        if what != "whole":
            continue
        network = by[(group, batch, "network")]["step_s"]
        spline = c["step_s"] - network
        ops = c["operators_s"]
        rows.append(
            {
                "group": group,
                "batch": batch,
                "network_s": network,
                "whole_s": c["step_s"],
                "whole_quartiles_s": _quartiles(c["samples"]),
                "spline_s": spline,
                "operators_s": ops,
                "operator_calls": c["operator_calls"],
                "outside_operators_s": None if ops is None else spline - ops,
                "operators_share": None if ops is None or spline <= 0 else ops / spline,
                "spline_per_query_s": spline / (batch * QUERIES),
            }
        )
    return rows


def _compiled_rows(cases: list[dict]) -> list[dict]:
    by = {(c["group"], c["batch"], c["what"]): c for c in cases}
    return [
        {
            "group": group,
            "batch": batch,
            "first_step_s": c["warmup_s"],
            "eager_s": by[(group, batch, "whole")]["step_s"],
            "compiled_s": c["step_s"],
            "ratio": c["step_s"] / by[(group, batch, "whole")]["step_s"],
        }
        for (group, batch, what), c in by.items()
        if what == "compiled" and (group, batch, "whole") in by
    ]


def _pypose_rows(cases: list[dict]) -> list[dict]:
    by = {(c["group"], c["batch"], c["what"]): c for c in cases}
    rows = []
    for (group, batch, what), c in by.items():
        if what != "pypose":
            continue
        network = by[(group, batch, "network")]["step_s"]
        ours = by[(group, batch, "value")]
        rows.append(
            {
                "batch": batch,
                "network_s": network,
                "ours_s": ours["step_s"],
                "pypose_s": c["step_s"],
                "ours_operators_s": ours["operators_s"],
                "ratio_step": c["step_s"] / ours["step_s"],
                "ratio_spline": (c["step_s"] - network) / (ours["step_s"] - network) if ours["step_s"] > network else None,
            }
        )
    return rows


def _ms(seconds: float | None) -> str:
    return "–" if seconds is None else f"{seconds * 1e3:.2f}"


def markdown(result: dict) -> str:
    m, c = result["machine"], result["config"]
    lines = [
        f"Machine: {m['cpu_model']}, nproc {m['nproc']}, torch {m['torch']}, {c['threads']} threads, git {m['git']}, "
        f"{result['date']}, {result['kernels']} kernels. {c['dtype']}; MLP {c['features']} → {c['hidden']} → {c['hidden']} → "
        f"N·D; SplineLayer N = {c['num_knots']}, k = {c['order']}, dt = {c['dt']}, {c['queries']} query times per sample; "
        f"Adam. Medians over {c['rounds']} interleaved rounds ({c['warmup']} warm-up step(s) per case; each sample ≥ "
        f"{c['min_sample_s']} s of steps); operators: median of {c['profile_rounds']} profiled steps.",
        "",
        "### Training step: network alone, whole step, the spline's share and its native operators (ms per step)",
        "",
        "| group | batch | network | whole step (q1–q3) | spline share | operators (calls) | outside the operators "
        "| operators / spline share | spline share ns/query |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        calls = "" if r["operator_calls"] is None else f" ({r['operator_calls']:.0f})"
        share = "–" if r["operators_share"] is None else f"{100 * r['operators_share']:.0f}%"
        q1, q3 = r["whole_quartiles_s"]
        lines.append(
            f"| {r['group']} | {r['batch']} | {_ms(r['network_s'])} | {_ms(r['whole_s'])} ({_ms(q1)}–{_ms(q3)}) | "
            f"{_ms(r['spline_s'])} | "
            f"{_ms(r['operators_s'])}{calls} | {_ms(r['outside_operators_s'])} | {share} | {r['spline_per_query_s'] * 1e9:.0f} |"
        )
    pp = result["pypose"]
    lines += ["", "### PyPose pp.bspline (se3, value only)", ""]
    if "skipped" in pp:
        lines.append(f"Skipped: {pp['skipped']}.")
    else:
        lines += [
            f"pypose {pp['version']}: the MLP predicts 20 SE(3) knots (`pp.se3(ξ).Exp()`), `pp.bspline(knots, "
            f"interval={pp['interval']})` gives {pp['poses']} poses per sample (7-vectors), loss = MSE of the poses. "
            f"Ours: `SplineLayer('se3', …)(ξ, t, derivatives=0)` at the same {pp['poses']} times (4×4 matrices), "
            f"loss = MSE of the values. Same MLP, Adam step on both; largest difference of the two curves' poses "
            f"{pp['max_abs_difference']:.1e}.",
            "",
            "| batch | network ms | ours ms | of which operators ms | PyPose ms | PyPose / ours (step) | PyPose / ours (spline share) |",
            "|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in pp["rows"]:
            spline = "–" if r["ratio_spline"] is None else f"{r['ratio_spline']:.2f}×"
            lines.append(
                f"| {r['batch']} | {_ms(r['network_s'])} | {_ms(r['ours_s'])} | {_ms(r['ours_operators_s'])} | "
                f"{_ms(r['pypose_s'])} | {r['ratio_step']:.2f}× | {spline} |"
            )
    if result.get("compiled_rows"):
        lines += [
            "",
            "### torch.compile(fullgraph=True) of the whole step's loss (inductor)",
            "",
            "| group | batch | warm-up steps s (incl. compilation) | eager step ms | compiled step ms | compiled / eager |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for r in result["compiled_rows"]:
            lines.append(
                f"| {r['group']} | {r['batch']} | {r['first_step_s']:.1f} | {_ms(r['eager_s'])} | {_ms(r['compiled_s'])} | "
                f"{r['ratio']:.2f} |"
            )
    if "profile" in result:
        p = result["profile"]
        lines += [
            "",
            f"### Profile of one whole step ({p['group']}, batch {p['batch']}; torch.profiler, top {PROFILE_ROWS} by self CPU)",
            "",
            "```",
            "\n".join(line.rstrip() for line in p["table"].strip("\n").split("\n")),
            "```",
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = cli.parser("benchmarks.learning_step", __doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="batches 1 and 4, 1 warm-up step, 2 rounds (seconds)")
    parser.add_argument("--rounds", type=cli.positive_int, default=None, help="interleaved rounds (default: 15, 2 with --quick)")
    parser.add_argument("--threads", type=cli.positive_int, default=2, help="torch intra-op threads")
    parser.add_argument(
        "--profile",
        action="store_true",
        help="also print (and write into the results) a torch.profiler table of one batch-32 se3 step",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("out/benchmarks/learning_step"),
        help="output folder for results.json and results.md",
    )
    parser.add_argument(
        "--compile",
        nargs="*",
        default=None,
        metavar="GROUP",
        help="also time the batch-32 step with its loss through torch.compile(fullgraph=True) (inductor; "
        "tens of seconds of compilation each) for these groups (default with no names: se3 so3xr3)",
    )
    cli.add_debug(parser)
    args = parser.parse_args(argv)
    compile_groups = () if args.compile is None else tuple(args.compile or ("se3", "so3xr3"))
    for group in compile_groups:
        if group not in GROUPS:
            parser.error(f"argument --compile: unknown group {group!r} (choose from {', '.join(GROUPS)})")
    if args.quick:
        options = {"batches": QUICK_BATCHES, "rounds": args.rounds or 2, "warmup": 1, "min_sample_s": 0.0, "profile_rounds": 1}
    else:
        options = {"batches": BATCHES, "rounds": args.rounds or 15}
    result = run(threads=args.threads, with_profile=args.profile, compile_groups=compile_groups, **options)
    text = markdown(result)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.md").write_text(text)
    (args.out / "results.json").write_text(json.dumps(result, indent=1, default=str))
    for name in ("results.md", "results.json"):
        print(f"wrote {args.out / name}")
    return result


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "benchmarks.learning_step"))
