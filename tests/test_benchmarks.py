"""The derivative benchmark runs and measures both methods for every case (timings are not asserted)."""

import torch

from benchmarks import derivatives


def test_benchmark_smoke(capsys):
    rows = derivatives.run(queries=64, repeats=1, orders=[4], dtype=torch.float64)
    assert [(r["group"], r["derivatives"]) for r in rows] == [("SO3", 1), ("SO3", 2), ("SE3", 1), ("SE3", 2)]
    assert all(r["recursive_ns"] > 0 and r["product_ns"] > 0 for r in rows)
    derivatives.main(["--queries", "32", "--repeats", "1", "--orders", "4"])
    assert "| SE3 | 4 | vel. + acc. |" in capsys.readouterr().out
