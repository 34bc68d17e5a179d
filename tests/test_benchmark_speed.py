"""The speed benchmark measures every section and writes its report (tiny sizes; no timing is asserted)."""

import time

from benchmarks import speed
from benchmarks.machine import machine_info
from tests.conftest import KERNEL_BACKENDS


def test_speed_benchmark_sections_and_report(tmp_path):
    result = {
        "mode": "test",
        "date": time.strftime("%Y-%m-%d"),
        "machine": machine_info(1),
        "goals": speed.goals(64, 1, list(KERNEL_BACKENDS), ["float64", "float32"], log=lambda msg: None),
        "small": speed.small_call(1, list(KERNEL_BACKENDS)),
        "threads": speed.thread_scaling(256, 1),
        "table1": speed.table1(32, 1),
        "scaling": speed.scaling([10, 100], [1, 2], 1, 0.0, [KERNEL_BACKENDS[0]]),
        "memory": speed.memory(2000),
    }
    cases = {(r["group"], r["order"], r["dtype"], r["backend"], r["what"]) for r in result["goals"]}
    assert len(cases) == len(speed.GOAL_CASES) * 2 * 2 * len(KERNEL_BACKENDS) and all(
        r["ns_per_query"] > 0 for r in result["goals"]
    )
    assert [(r["backend"], r["what"]) for r in result["small"]] == [(b, w) for b in KERNEL_BACKENDS for w in speed.SMALL_CALLS]
    native = "native" in KERNEL_BACKENDS  # thread scaling measures the native kernels (empty without them)
    assert [r["what"] for r in result["threads"]] == (["fwd", "fwd+bwd"] if native else [])
    assert all(r["speedup"] > 0 for r in result["threads"])
    assert {(r["group"], r["order"], r["derivatives"]) for r in result["table1"]} == {
        (g, k, d) for g in ("SO3", "SE3") for k in (4, 5, 6) for d in (1, 2)
    }
    assert all(r["paper"] == speed.PAPER_TABLE1[(r["group"], r["derivatives"])][r["order"] - 4] for r in result["table1"])
    assert [(r["sweep"], r["B"], r["M"]) for r in result["scaling"]["rows"]] == [
        ("queries", 1, 10),
        ("queries", 1, 100),
        ("trajectories", 1, 100),
        ("trajectories", 2, 100),
    ]
    text = speed.markdown(result)
    assert "| fwd | ≤ 80 ns |" in text and "| SE3 k=4 fwd+bwd | ≤ 400 ns |" in text and "| SE3 | 6 | vel. + acc. |" in text
    assert f"| RD3 | 4 | float32 | {KERNEL_BACKENDS[0]} |" in text and f"| {KERNEL_BACKENDS[0]} | fwd+bwd |" in text
    assert ("Thread scaling" in text) == native
    if result["memory"]:  # Linux with a resettable VmHWM
        assert [r["what"] for r in result["memory"]] == ["fwd", "fwd+bwd"] and "### 4." in text
    written = speed.plot(result, tmp_path)
    assert all(p.exists() and p.stat().st_size > 1000 for p in written)
