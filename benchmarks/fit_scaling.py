"""How the real-data fit scales with the length of the recording: time per iteration, whole-run
wall time and peak memory against duration.

    python -m benchmarks.fit_scaling                                  # 30 s, 3 min, 15 min, 60 min (~25 min)
    python -m benchmarks.fit_scaling --durations 30 180              # a quick look
    python -m benchmarks.fit_scaling --trial ../shared/data/broad/broad_10_slow_translation_A_full.csv.gz

Each duration is a recording simulated by ``train.simulate_imu`` (285.714 Hz, written once into
``--out`` and reused), fitted by ``python -m train.fit_imu`` in its own process with the default
options and ``--threads`` threads; ``--trial`` adds real BROAD files. Reported per run: the wall time
of the whole process (start-up, loading, fit, plots with ``--plots``), the solver's iterations and
seconds per iteration split into solve / cost / linearization (from summary.json), the peak
resident memory (the process's own ru_maxrss), and for simulated runs the largest |error| / std
over the estimated parameters. Writes ``results.json``, ``table.md`` and ``fit_scaling.png`` (time
and memory per iteration against duration) to ``--out``. A benchmark taken while other heavy work
runs on the machine is not a measurement: run it alone.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from torchspline import _cli as cli

DEFAULT_DURATIONS = (30.0, 180.0, 900.0, 3600.0)


def simulated_file(out: Path, duration: float, seed: int) -> Path:
    path = out / f"sim_{int(duration)}s_seed{seed}.csv"
    if not path.exists():
        command = [
            sys.executable,
            "-m",
            "train.simulate_imu",
            "--duration",
            str(duration),
            "--seed",
            str(seed),
            "--out",
            str(path),
        ]
        subprocess.run(command, check=True)
    return path


def fit(data: Path, out: Path, threads: int, plots: bool, truth: Path | None) -> dict:
    """One ``train.fit_imu`` process; returns its summary plus the wall time."""
    command = [
        sys.executable,
        "-m",
        "train.fit_imu",
        "--data",
        str(data),
        "--out",
        str(out),
        "--threads",
        str(threads),
        "--quiet",
    ]
    if not plots:
        command.append("--no-plots")
    if truth is not None:
        command += ["--truth", str(truth)]
    tic = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - tic
    summary = json.loads((out / "summary.json").read_text())
    log = summary["log"]
    accepted = [it for it in log if it["accepted"]]
    row = {
        "data": str(data),
        "duration_s": summary["duration_s"],
        "rows": summary["imu_samples"],
        "knots": summary["num_knots"],
        "wall_s": wall,
        "fit_s": summary["seconds"],
        "iterations": summary["iterations"],
        "iteration_s": statistics.median(it["seconds"] for it in accepted) if accepted else float("nan"),
        "solve_s": statistics.median(it["solve_seconds"] for it in accepted) if accepted else float("nan"),
        "cost_s": statistics.median(it["cost_seconds"] for it in accepted) if accepted else float("nan"),
        "linearize_s": statistics.median(it["linearize_seconds"] for it in accepted) if accepted else float("nan"),
        "peak_memory_mb": summary["peak_memory_mb"],
        "converged": summary["converged"],
    }
    if "simulation" in summary:
        row["max_abs_z"] = max(abs(v) for zs in summary["simulation"]["z"].values() for v in zs if v is not None)
    return row


def table(rows: list[dict]) -> str:
    lines = [
        "| data | duration | knots | iterations | s / iteration (solve / cost / linearize) | fit [s] | whole run [s] | peak memory [MB] | max \\|err\\|/std |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        z = f"{r['max_abs_z']:.2f}" if "max_abs_z" in r else "–"
        lines.append(
            f"| {Path(r['data']).name} | {r['duration_s']:.0f} s | {r['knots']} | {r['iterations']} | {r['iteration_s']:.3f} "
            f"({r['solve_s']:.3f} / {r['cost_s']:.3f} / {r['linearize_s']:.3f}) | {r['fit_s']:.1f} | {r['wall_s']:.1f} | "
            f"{r['peak_memory_mb']:.0f} | {z} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    from train.cli import pyplot, save_figure

    plt = pyplot()
    sim = sorted((r for r in rows if "max_abs_z" in r), key=lambda r: r["duration_s"])
    if not sim:
        return
    d = [r["duration_s"] / 60 for r in sim]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    axes[0].loglog(d, [r["iteration_s"] for r in sim], "o-", label="per iteration")
    axes[0].loglog(d, [r["linearize_s"] + r["cost_s"] for r in sim], "s--", label="linearize + cost")
    axes[0].loglog(d, [r["solve_s"] for r in sim], "^--", label="solve")
    axes[0].loglog(d, [sim[0]["iteration_s"] * x / d[0] for x in d], ":", color="0.5", label="linear in duration")
    axes[0].set_xlabel("recording [min]"), axes[0].set_ylabel("seconds"), axes[0].legend(fontsize=8)
    axes[0].set_title("time per LM iteration")
    axes[1].loglog(d, [r["peak_memory_mb"] for r in sim], "o-", label="peak RSS")
    axes[1].set_xlabel("recording [min]"), axes[1].set_ylabel("MB"), axes[1].set_title("peak memory of the fit process")
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None) -> list[dict]:
    p = cli.parser("benchmarks.fit_scaling", __doc__.split("\n\n")[0])
    p.add_argument("--durations", type=float, nargs="*", default=list(DEFAULT_DURATIONS), help="simulated recordings [s]")
    p.add_argument("--trial", type=Path, nargs="*", default=[], help="real BROAD files to fit as well")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads of each fit")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated recordings")
    p.add_argument("--plots", action="store_true", help="let fit_imu write its plots (part of the whole-run time)")
    p.add_argument("--out", type=Path, default=Path("out/fit_scaling"), help="output folder for the results and the plot")
    cli.add_debug(p)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for duration in args.durations:
        data = simulated_file(args.out, duration, args.seed)
        rows.append(
            fit(data, args.out / f"fit_{int(duration)}s", args.threads, args.plots, data.with_name(data.name + ".truth.json"))
        )
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    for trial in args.trial:
        rows.append(fit(trial, args.out / f"fit_{trial.name.split('.')[0]}", args.threads, args.plots, None))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    text = table(rows)
    (args.out / "table.md").write_text(text + "\n")
    (args.out / "results.json").write_text(json.dumps({"threads": args.threads, "rows": rows}, indent=2))
    plot(rows, args.out / "fit_scaling.png")
    print(text)
    return rows


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "benchmarks.fit_scaling"))
