"""The trajectory optimization of train.robot_reach in quick mode (single-threaded, see conftest)."""

import json

import pytest
import torch

from train import robot_reach

KEYS = (
    "initial_loss",
    "final_loss",
    "initial_loss_terms",
    "final_loss_terms",
    "target_error_mm",
    "target_error_max_mm",
    "target_error_mean_mm",
    "initial_target_error_max_mm",
    "max_velocity_violation",
    "max_acceleration_violation",
    "max_position_violation",
    "seconds",
    "log",
    "plots",
)


def test_quick_run_reaches_the_targets(tmp_path, capsys):
    out = tmp_path / "out"
    summary = robot_reach.main(["--quick", "--quiet", "--out", str(out)])
    written = json.loads((out / "summary.json").read_text())
    for key in KEYS:
        assert key in summary and key in written
    assert written["final_loss"] == pytest.approx(summary["final_loss"])
    assert len(summary["target_error_mm"]) == summary["targets"] == 3
    # Measured (seed 0): max 0.011 mm, mean 0.006 mm, from 514 mm standing at home; seeds 0-5 all
    # end below 0.3 mm. Doing nothing (or a wrong gradient) leaves errors of hundreds of mm.
    assert summary["initial_target_error_max_mm"] > 300
    assert summary["target_error_max_mm"] < 2.0
    assert summary["target_error_max_mm"] < 0.01 * summary["initial_target_error_max_mm"]
    assert summary["final_loss"] < 1e-3 * summary["initial_loss"]
    # The limits hold up to the softness of the squared-hinge penalties (measured: 0 here).
    assert summary["max_velocity_violation"] < 0.05 and summary["max_acceleration_violation"] < 0.1
    assert summary["max_position_violation"] < 0.01
    assert [entry["stage"] for entry in summary["log"]].count("lbfgs") == summary["lbfgs_steps"]
    for name in ("robot_reach", "convergence"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"final_loss={summary['final_loss']:.6g}"


def test_quick_run_with_orientations(tmp_path):
    summary = robot_reach.main(["--quick", "--quiet", "--no-plots", "--orientations", "--out", str(tmp_path)])
    assert "orientation" in summary["final_loss_terms"]
    # Measured (seed 0): 0.44 mm and 0.13 deg, from 514 mm at home.
    assert summary["initial_loss_terms"]["orientation"] > 100  # 5167: an RMS angle of 41 deg
    assert summary["target_error_max_mm"] < 5.0 and summary["orientation_error_max_deg"] < 1.0


def test_end_knots_stay_at_home_and_the_arm_rests():
    args = robot_reach.parse_args(["--quick", "--quiet", "--no-plots", "--steps", "20", "--lbfgs-steps", "2"])
    problem = robot_reach.ReachProblem(args, robot_reach.kinematics.load_arm6())
    robot_reach.optimize(problem, args)
    spline, k = problem.spline, args.order
    delta = spline.delta.detach()
    assert delta[k - 1 : spline.num_knots - (k - 1)].abs().max() > 1e-3  # the free knots moved
    assert torch.equal(delta[: k - 1], torch.zeros_like(delta[: k - 1]))
    assert torch.equal(delta[spline.num_knots - (k - 1) :], torch.zeros_like(delta[: k - 1]))
    with torch.no_grad():
        ends = spline.evaluate(torch.tensor([spline.t0, spline.t_max], dtype=torch.float64), derivatives=2)
    home = torch.tensor(robot_reach.HOME, dtype=torch.float64)
    torch.testing.assert_close(ends.value, home.expand(2, 6), atol=1e-12, rtol=0)
    assert float(ends.velocity.abs().max()) < 1e-12 and float(ends.acceleration.abs().max()) < 1e-12


def test_help_and_argument_errors(capsys):
    with pytest.raises(SystemExit) as exit_info:
        robot_reach.parse_args(["--help"])
    assert exit_info.value.code == 0 and "--orientations" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        robot_reach.parse_args(["--order", "2"])
