"""--no-plots: a job removes the plots it would write itself from --out (left there by an earlier
run), so that a new summary.json never sits beside old plots; nothing else in --out is touched."""

from __future__ import annotations

import pytest

from train import cli, fit_camera_imu, fit_imu, learn_layer, robot_reach, sliding_window

# Each job with a cheap setting (well under 2 s) and the plot files a plotting run writes.
JOBS = {
    "fit_imu": (
        fit_imu,
        ["--duration", "1", "--quiet"],
        (
            "trajectory.png",
            "gyroscope.png",
            "accelerometer.png",
            "residual_histograms.png",
            "accelerometer_lever_arm.png",
            "convergence.png",
        ),
    ),
    "fit_camera_imu": (
        fit_camera_imu,
        ["--duration", "2", "--max-iterations", "2", "--quiet"],
        ("reprojection_camera.png", "imu.png"),
    ),
    "sliding_window": (
        sliding_window,
        ["--quick", "--duration", "2.5", "--iterations", "1", "--quiet"],
        ("sliding_window.png",),
    ),
    "robot_reach": (
        robot_reach,
        ["--quick", "--steps", "5", "--lbfgs-steps", "1", "--quiet"],
        ("robot_reach.png", "convergence.png"),
    ),
    "learn_layer": (
        learn_layer,
        ["--train-windows", "16", "--val-windows", "16", "--batch-size", "16", "--hidden", "8", "--epochs", "1", "--quiet"],
        ("loss_curves.png", "prediction.png"),
    ),
}


@pytest.mark.parametrize("name", JOBS)
def test_no_plots_removes_the_jobs_own_stale_plots_only(tmp_path, name):
    module, argv, plots = JOBS[name]
    for plot in plots:
        (tmp_path / plot).write_bytes(b"a plot of an earlier run")
    # Not this job's: other files, another job's plot name, a plot name in a subfolder.
    unrelated = ["notes.txt", "other_job.png", "trajectory_old.png", "sub/" + plots[0]]
    for rel in unrelated:
        (tmp_path / rel).parent.mkdir(exist_ok=True)
        (tmp_path / rel).write_text("keep me")
    module.main([*argv, "--no-plots", "--out", str(tmp_path)])
    assert (tmp_path / "summary.json").stat().st_size > 0
    assert [plot for plot in plots if (tmp_path / plot).exists()] == []
    assert all((tmp_path / rel).read_text() == "keep me" for rel in unrelated)


def test_remove_stale_takes_plain_names_and_skips_what_is_missing(tmp_path):
    (tmp_path / "a.png").write_bytes(b"x")
    (tmp_path / "folder.png").mkdir()  # a folder of that name is not a plot file: left alone
    assert cli.remove_stale(tmp_path, ["a.png", "missing.png", "folder.png"]) == [str(tmp_path / "a.png")]
    assert not (tmp_path / "a.png").exists() and (tmp_path / "folder.png").is_dir()
    assert cli.remove_stale(tmp_path / "no_such_folder", ["a.png"]) == []
    for bad in ("../a.png", "sub/a.png", "", "..", "."):
        with pytest.raises(ValueError, match="plain file names"):
            cli.remove_stale(tmp_path, [bad])
