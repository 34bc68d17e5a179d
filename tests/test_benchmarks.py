"""The derivative benchmark runs and measures both methods for every case (timings are not asserted)."""

import torch

from benchmarks import derivatives


def test_benchmark_smoke(capsys):
    rows = derivatives.run(queries=64, repeats=1, orders=[4], dtype=torch.float64)
    assert [(r["group"], r["derivatives"]) for r in rows] == [("SO3", 1), ("SO3", 2), ("SE3", 1), ("SE3", 2)]
    assert all(r["recursive_ns"] > 0 and r["product_ns"] > 0 for r in rows)
    derivatives.main(["--queries", "32", "--repeats", "1", "--orders", "4"])
    assert "| SE3 | 4 | vel. + acc. |" in capsys.readouterr().out


def test_check_overhead_benchmark_measures_both_modes():
    from benchmarks import checks

    rows = [checks.measure(kind, rounds=1, min_seconds=0.0, queries=8) for kind in ("so3", "rd")]
    assert all(r[k] > 0 for r in rows for k in ("eval_checked", "eval_unchecked", "build_checked", "build_unchecked"))
    assert "| so3 |" in checks.table(rows) and "| rd |" in checks.table(rows)
    import torchspline as ts

    assert ts.checks_enabled()  # the benchmark leaves the checks on


def test_load_benchmark_runs_idle_and_loaded_and_ends_its_competitor():
    """Tiny sizes: both backends, both calls, one round; the competing process is gone afterwards."""
    from benchmarks import load

    with load.Competitor(limit_s=30.0) as competitor:
        assert competitor.process.poll() is None  # spinning
    assert competitor.process.poll() is not None  # killed by pid and reaped
    from tests.conftest import KERNEL_BACKENDS

    rows = load.run(queries=256, rounds=1, backends=list(KERNEL_BACKENDS), threads=2, log=lambda msg: None, sample_s=0.01)
    assert [(r["backend"], r["what"]) for r in rows] == [(b, w) for b in KERNEL_BACKENDS for w in ("fwd", "fwd+bwd")]
    assert all(r["idle_ms"] > 0 and r["loaded_ms"] > 0 and r["ratio_median"] > 0 for r in rows)
    assert f"| {KERNEL_BACKENDS[0]} | fwd+bwd |" in load.markdown(rows)


def test_fit_scaling_benchmark_smoke(tmp_path):
    """One short simulated recording through the whole benchmark: simulate, fit in a subprocess,
    read its summary (iterations, time split, peak memory, error against the truth), write the table."""
    from benchmarks import fit_scaling

    rows = fit_scaling.main(["--durations", "4", "--out", str(tmp_path)])
    (row,) = rows
    # 4 s at the automatic spacing (at most 0.1 s: the simulation's slow sway) is at least 40 segments.
    assert row["converged"] and row["iterations"] >= 1 and row["knots"] >= 40 + 4
    parts = (row["linearize_s"], row["solve_s"], row["cost_s"])  # medians over the iterations, each
    assert all(0 < x <= row["iteration_s"] * 1.01 for x in parts)
    assert row["wall_s"] >= row["fit_s"] > 0 and row["peak_memory_mb"] > 50
    assert row["max_abs_z"] < 5
    assert "| sim_4s_seed0.csv | 4 s |" in (tmp_path / "table.md").read_text()


def test_learning_step_benchmark_quick(tmp_path):
    """--quick through main: every group × batch case (network alone, whole step, spline share, the
    native operators' time where they run), the PyPose comparison or its skip note, the profile, and
    both output files. Timings are not asserted."""
    import json

    import pytest

    import torchspline as ts
    from benchmarks import learning_step

    threads = torch.get_num_threads()
    result = learning_step.main(["--quick", "--profile", "--out", str(tmp_path)])
    assert torch.get_num_threads() == threads  # the benchmark's thread count is restored
    assert [(r["group"], r["batch"]) for r in result["rows"]] == [
        (g, b) for g in learning_step.GROUPS for b in learning_step.QUICK_BATCHES
    ]
    assert all(r["network_s"] > 0 and r["whole_s"] > 0 for r in result["rows"])
    native = ts.native_available() and ts.get_kernels() == "native"
    for r in result["rows"]:
        # Exp of the tangents, the knot check, the differences, locate, forward, backward, Exp's backward;
        # so3xr3: its R³ part's forward and backward too, and the rotations checked by it and its SO(3) part.
        calls = 10 if r["group"] == "so3xr3" else 7
        assert (r["operators_s"] is not None and r["operators_s"] > 0 and r["operator_calls"] == calls) == native
    assert "Self CPU time total" in result["profile"]["table"]  # (the operators may rank below its top 15 at batch 4)
    assert learning_step.pypose_times().shape == (205,) and float(learning_step.pypose_times()[-1]) == pytest.approx(1.7)
    pp = result["pypose"]
    if "skipped" in pp:
        assert learning_step.pypose_skipped() is not None
    else:
        assert [r["batch"] for r in pp["rows"]] == list(learning_step.QUICK_BATCHES)
        assert all(r["ratio_step"] > 0 for r in pp["rows"]) and pp["poses"] == 205
        assert pp["max_abs_difference"] < 1e-9  # pp.bspline and our se3 layer give the same curve
    text = (tmp_path / "results.md").read_text()
    assert "| se3 | 1 |" in text and "| so3 | 4 |" in text and "### Profile of one whole step" in text
    assert json.loads((tmp_path / "results.json").read_text())["config"]["dtype"] == "float64"
