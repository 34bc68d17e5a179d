"""The backward benchmark runs both methods, measures time and memory, reports the ratios and writes
its table, raw JSON and plot. Tiny sizes only; no speed or memory target is asserted."""

import json

from benchmarks import backward


def test_backward_benchmark_smoke(tmp_path):
    result = backward.run(
        groups=["SO3"], orders=[4], dtypes=["float64"], sizes=[64], repeats=1, warmup=1, min_sample_s=0.0, threads=None
    )
    (row,) = result["rows"]
    assert (row["group"], row["dtype"], row["order"], row["M"]) == ("SO3", "float64", 4, 64)
    assert row["skipped"] == {}
    for method in backward.METHODS:
        assert len(row["fwd_s"][method]) == len(row["fwdbwd_s"][method]) == 1
        assert 0 < row["fwd_s"][method][0] <= row["fwdbwd_s"][method][0]
        assert row["fwd_per_query_s"][method] > 0 and row["fwdbwd_per_query_s"][method] > 0
        assert row["peak_bytes"][method] >= 0
    assert row["speedup"] > 0 and row["bwd_over_fwd"]["analytic"] > 0 and "memory_ratio" in row
    assert row["grad_rel_diff"] < 1e-10  # analytic and autograd gradients agree (as left cotangents)
    assert result["targets"] == []  # M = 10⁵ was not measured
    assert result["machine"]["nproc"] >= 1 and result["machine"]["torch"]

    text = backward.markdown(result)
    assert "| SO3 | float64 | 4 | 64 |" in text and "was not measured" in text
    backward.write_outputs(result, tmp_path, text)
    raw = json.loads((tmp_path / "results.json").read_text())
    assert raw["rows"][0]["fwdbwd_per_query_s"]["analytic"] > 0
    assert (tmp_path / "table.md").read_text() == text
    assert (tmp_path / "backward.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_targets_verdicts():
    row = {
        "group": "SE3",
        "dtype": "float32",
        "order": 4,
        "M": backward.TARGET_M,
        "speedup": 3.5,
        "memory_ratio": 1.5,
        "bwd_over_fwd": {"analytic": None, "autograd": 2.0},
    }
    (t,) = backward.evaluate_targets([row, dict(row, M=10)])
    assert t["verdict"] == {"speedup": "PASS", "memory_ratio": "MISS", "bwd_over_fwd": "n/a"}
