"""fit_imu's summary carries the misfit-aware std beside the formal ones, in the same layout."""

from train import fit_imu


def test_summary_has_the_misfit_std_in_the_layout_of_the_std(tmp_path, capsys):
    summary = fit_imu.main(["--duration", "3", "--out", str(tmp_path), "--quiet", "--no-plots"])
    assert set(summary["std_misfit"]) == set(summary["std"])
    for name, sd in summary["std"].items():
        assert len(summary["std_misfit"][name]) == len(sd) and all(v > 0 for v in summary["std_misfit"][name])
    assert "20 segments" in summary["std_misfit_about"]  # 3 s: the span / 20, shorter than 1 s
    assert "std_misfit lever_arm" in capsys.readouterr().out
