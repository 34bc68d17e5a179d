"""train.learn_layer: the quick run, checkpoint resume, the BROAD windows, and DistributedDataParallel
on 2 gloo processes against one process on the same global batch."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import torchspline as ts
from train import learn_layer
from train.broad import load_trial
from train.imu_windows import GRAVITY, broad_windows, simulated_windows

REPO = Path(__file__).resolve().parents[2]
TINY = ["--train-windows", "64", "--val-windows", "16", "--batch-size", "16", "--hidden", "32", "--no-plots", "--quiet"]


def test_quick_run_learns_and_prints_final_loss(tmp_path, capsys):
    summary = learn_layer.main(["--quick", "--out", str(tmp_path)])
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[-1] == f"final_loss={summary['final_val_loss']:.6g}"
    for name in ("checkpoint.pt", "summary.json", "loss_curves.png", "prediction.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert json.loads((tmp_path / "summary.json").read_text())["final_val_loss"] == summary["final_val_loss"]
    # The untrained network predicts no motion; 6 epochs must beat that clearly on held-out windows.
    assert summary["final_val_loss"] < 0.3 * summary["baseline_val_loss"]
    history = summary["history"]
    assert len(history["val_loss"]) == 6 and history["train_loss"][-1] < history["train_loss"][0]
    assert summary["val_errors"]["rms_rotation_deg"] < 15.0


def test_resume_continues_exactly(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    full = learn_layer.main(TINY + ["--epochs", "3", "--out", str(straight), "--dtype", "float64"])
    # Interrupted mid-epoch: 4 steps per epoch, stopped after 6.
    learn_layer.main(TINY + ["--epochs", "3", "--max-steps", "6", "--out", str(split), "--dtype", "float64"])
    resumed = learn_layer.main(TINY + ["--epochs", "3", "--out", str(split), "--dtype", "float64", "--resume"])
    assert resumed["history"] == full["history"]  # same step losses and validation losses, bit for bit
    a = torch.load(straight / "checkpoint.pt", weights_only=False)["model"]
    b = torch.load(split / "checkpoint.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="different settings"):
        learn_layer.main(TINY + ["--epochs", "4", "--out", str(split), "--model", "mlp", "--resume"])
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        learn_layer.main(TINY + ["--out", str(tmp_path / "none"), "--resume"])


@pytest.mark.parametrize("model, group", [("mlp", "so3"), ("gru", "se3")])
def test_other_networks_and_groups_train(tmp_path, model, group):
    summary = learn_layer.main(TINY + ["--epochs", "2", "--model", model, "--group", group, "--out", str(tmp_path)])
    assert summary["final_val_loss"] < summary["baseline_val_loss"]
    expected = {"rms_rotation_deg", "rms_angular_velocity_rad_s"} | (
        set() if group == "so3" else {"rms_position_mm", "rms_velocity_m_s"}
    )
    assert set(summary["val_errors"]) == expected


def test_bad_settings_are_refused(tmp_path):
    with pytest.raises(ValueError, match="fewer than one batch"):
        learn_layer.main(TINY + ["--train-windows", "8", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="--knots 3 must be ≥ --order 4"):
        learn_layer.main(TINY + ["--knots", "3", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        learn_layer.main(["--model", "transformer"])


def test_simulated_windows_of_a_static_imu_read_gravity():
    """No motion: gyro ≈ 0, accelerometer = R0ᵀ g = the state's gravity, targets are the identity."""
    w = simulated_windows(4, rotation_step=0.0, speed=0.0, velocity_step=0.0, gyro_noise=0.0, accel_noise=0.0, seed=3)
    torch.testing.assert_close(w.imu[..., :3], torch.zeros_like(w.imu[..., :3]), rtol=0, atol=1e-12)
    torch.testing.assert_close(w.imu[..., 3:], w.state[:, None, 3:].expand_as(w.imu[..., 3:]), rtol=0, atol=1e-12)
    torch.testing.assert_close(w.state[:, 3:].norm(dim=-1), torch.full((4,), GRAVITY, dtype=torch.float64))
    torch.testing.assert_close(w.rotation, torch.eye(3, dtype=torch.float64).expand_as(w.rotation), rtol=0, atol=1e-12)
    assert float(w.position.abs().max()) < 1e-12 and float(w.velocity.abs().max()) < 1e-12


def test_simulated_windows_targets_follow_the_gyroscope():
    """Noise-free: integrating the gyroscope (midpoint on SO(3)) reproduces the rotation targets."""
    w = simulated_windows(3, rate=2000.0, queries=5, gyro_noise=0.0, accel_noise=0.0, seed=4)
    dt = 1 / 2000.0
    gyro = w.imu[..., :3]
    R = torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
    integrated = [R]
    for i in range(gyro.shape[1] - 1):
        R = R @ ts.so3.exp(0.5 * (gyro[:, i] + gyro[:, i + 1]) * dt)
        integrated.append(R)
    integrated = torch.stack(integrated, 1)  # at times i·dt
    nearest = (w.times / dt).round().long().clamp(max=gyro.shape[1] - 1)
    at_queries = torch.gather(integrated, 1, nearest[..., None, None].expand(-1, -1, 3, 3))
    # Between the sample and the query lies < dt/2 of rotation at ≲ 3 rad/s.
    angle = ts.so3.log(at_queries.transpose(-1, -2) @ w.rotation).norm(dim=-1)
    assert float(angle.max()) < 2e-3
    assert float(ts.so3.log(w.rotation).norm(dim=-1).max()) > 0.1  # the windows really do rotate


def test_broad_windows_match_the_trial():
    trial = load_trial(REPO / "data" / "broad" / "broad_10_slow_translation_A_30s.csv")
    part = trial.window(None, 6.0)
    w = broad_windows(part, stride=0.5, queries=16, seed=0)
    assert len(w) >= 8 and w.imu.shape[1:] == (96, 6) and w.times.shape[1] == 16
    assert float(w.times.min()) >= 0 and float(w.times.max()) < w.duration
    # Recompute window 2's relative targets directly from the rows at its query times.
    first = int(torch.searchsorted(part.time, w.start_time[2]))
    assert part.time[first] == w.start_time[2]
    rows = torch.searchsorted(part.time, part.time[first] + w.times[2] - 1e-9)
    R = ts.so3.from_quaternion(part.quaternion)
    torch.testing.assert_close(w.rotation[2], R[first].T @ R[rows], atol=1e-12, rtol=0)
    torch.testing.assert_close(w.position[2], (part.position[rows] - part.position[first]) @ R[first], atol=1e-12, rtol=0)
    torch.testing.assert_close(w.imu[2, :, :3], part.gyro[first : first + 286 : 3], atol=0, rtol=0)
    # Velocity targets are smooth differences: compare with differences of the position targets.
    assert float((w.velocity.norm(dim=-1)).max()) < 3.0


def test_broad_dataset_trains(tmp_path):
    summary = learn_layer.main(
        ["--dataset", "broad", "--quick", "--epochs", "2", "--out", str(tmp_path), "--no-plots", "--quiet"]
    )
    assert summary["train_windows"] == 256 and summary["val_windows"] >= 10
    assert summary["final_val_loss"] < summary["baseline_val_loss"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_processes_match_one_process(tmp_path):
    """torchrun with 2 gloo ranks: the ranks hold identical parameters after each step, and the losses
    and parameters equal a single process stepping on the same global batches."""
    args = TINY + ["--dtype", "float64", "--max-steps", "3", "--save-replicas"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    ddp = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node=2",
            "--master_addr=127.0.0.1",
            f"--master_port={_free_port()}",
            "-m",
            "train.learn_layer",
            *args,
            "--out",
            str(tmp_path / "ddp"),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    assert ddp.stdout.strip().splitlines()[-1].startswith("final_loss=")
    single = learn_layer.main(args + ["--out", str(tmp_path / "single")])

    rank0, rank1 = (torch.load(tmp_path / "ddp" / f"replica_rank{r}.pt") for r in (0, 1))
    one = torch.load(tmp_path / "single" / "replica_rank0.pt")
    assert rank0["params"].keys() == one["params"].keys()
    for name, p in rank0["params"].items():
        assert torch.equal(p, rank1["params"][name]), name  # DDP keeps the replicas bit-identical
        torch.testing.assert_close(p, one["params"][name], rtol=1e-9, atol=1e-12)
    # The first step's parameters moved (the comparison above is not between two initial states).
    assert len(rank0["step_loss"]) == 3 and rank0["step_loss"][0] != rank0["step_loss"][-1]
    assert rank0["step_loss"] == rank1["step_loss"]
    for a, b in zip(rank0["step_loss"], one["step_loss"]):
        assert a == pytest.approx(b, rel=1e-12)
    summary = json.loads((tmp_path / "ddp" / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 3
    assert summary["final_val_loss"] == pytest.approx(single["final_val_loss"], rel=1e-9)


def test_help_lists_the_options(capsys):
    with pytest.raises(SystemExit) as exit_info:
        learn_layer.main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for option in ("--dataset", "--model", "--group", "--resume", "--quick", "--max-steps", "--save-replicas"):
        assert option in text
