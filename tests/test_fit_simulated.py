"""The simulated-fit experiment (Sommer et al., CVPR 2020, §6.1) runs in quick mode and its three solvers agree."""

import json

import pytest

from train import fit_simulated

METHODS = ("analytic", "autograd-recursive", "autograd-product")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit_simulated")
    # one thread: tiny problems gain nothing from more, and it keeps the test steady on a loaded machine
    results = fit_simulated.main(["--quick", "--threads", "1", "--no-progress", "--out", str(out)])
    return out, results


def test_quick_run_writes_table_and_json(quick_run, capsys):
    out, results = quick_run
    table = (out / "table.md").read_text()
    assert "| group | k | config | iters |" in table and "paper Speedup" in table
    saved = json.loads((out / "results.json").read_text())
    assert saved["quick"] is True
    assert saved["environment"]["threads"] >= 1 and saved["environment"]["torch"]
    cases = {(c["group"], c["order"], c["config"]) for c in saved["cases"]}
    assert cases == {(g, 4, c) for g in ("SO3", "SE3") for c in ("vel", "acc")}
    assert len(table.strip().splitlines()) >= 2 + 2 + len(cases)  # header, table head, one row per case
    assert saved["cases"] == json.loads(json.dumps(results["cases"]))


def test_quick_run_methods_agree_and_converge(quick_run):
    _, results = quick_run
    for case in results["cases"]:
        name = f"{case['group']} k={case['order']} {case['config']}"
        runs = case["methods"]
        assert set(runs) == set(METHODS), name
        ref = runs["analytic"]
        assert ref["converged"] and 1 <= ref["iterations"] <= 10, (name, ref)
        assert ref["cost"] < 1e-3 * ref["initial_cost"], (name, ref)
        for method in METHODS:
            run = runs[method]
            assert run["converged"], (name, method, run["termination"])
            assert run["iterations"] == ref["iterations"], (name, method)
            assert run["initial_cost"] == pytest.approx(ref["initial_cost"], rel=1e-10), (name, method)
            assert run["cost"] == pytest.approx(ref["cost"], rel=1e-8), (name, method)
            assert run["seconds"] > 0
        assert case["max_knot_difference"] < 1e-6, name
        assert case["agree"], name
        # the fit moved the knots toward the ground truth
        assert ref["max_error_vs_truth"] < case["initial_error_vs_truth"], name
