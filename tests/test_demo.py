"""The README's main job runs end to end and reports consistent numbers."""

import json

from torchspline import demo


def test_demo_writes_plot_and_summary(tmp_path, capsys):
    demo.main(["--queries", "2000", "--knots", "12", "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert "2,000 times" in printed
    png = tmp_path / "trajectory.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["queries"] == 2000 and summary["num_knots"] == 12
    assert summary["duration_s"] == (12 - 4 + 1) * 0.25
    assert 0 < summary["max_speed_m_s"] and 0 < summary["max_angular_speed_rad_s"]
    assert max(summary["max_abs_recursive_minus_product"].values()) < 1e-10
