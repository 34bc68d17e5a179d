"""train.calibrate_camera end to end on a subsample of EuRoC's cam1 corners: camchain.yaml that
reads back with the published resolution and model, summary.json, the plot (or its removal under
--no-plots), and a one-line error for a wrong --resolution."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import torchspline as ts
from torchspline import _cli
from train import calibrate_camera

DATA = Path("/work/shared/data/euroc_imu_april")
pytestmark = pytest.mark.skipif(not (DATA / "cam1_corners.csv.gz").exists(), reason="the EuRoC cam1 corners are not here")
# EuRoC's published cam1 intrinsics (camchain-cam1.yaml in DATA).
PUBLISHED = [457.587, 456.134, 379.999, 255.238]


@pytest.fixture(scope="module")
def corners(tmp_path_factory) -> Path:
    """Every 20th frame of cam1 (71 frames, ~9,000 corners), as a corner file."""
    target = ts.io.read_target_yaml(DATA / "target.yaml")
    observations = ts.io.read_corners(DATA / "cam1_corners.csv.gz", target)
    path = tmp_path_factory.mktemp("corners") / "cam1_every20.csv"
    return ts.io.write_corners(path, observations.select(torch.arange(0, len(observations), 20)))


def argv(corners: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--corners", str(corners), "--target", str(DATA / "target.yaml"), "--model", "pinhole-radtan",
        "--resolution", "752", "480", "--out", str(out), "--quiet", "--rostopic", "/cam1/image_raw", *extra,
    ]  # fmt: skip


def test_the_job_writes_a_camchain_that_reads_back_with_the_published_resolution_and_model(corners, tmp_path):
    summary = calibrate_camera.main(argv(corners, tmp_path))
    (camera,) = ts.io.read_camchain(tmp_path / "camchain.yaml")
    (published,) = ts.io.read_camchain(DATA / "camchain-cam1.yaml")
    assert camera.resolution == published.resolution == (752, 480)
    assert camera.model == published.model == "pinhole-radtan"
    assert camera.rostopic == "/cam1/image_raw"
    assert torch.allclose(
        camera.intrinsics, torch.tensor(list(summary["intrinsics"].values()), dtype=torch.float64), rtol=0, atol=0
    )
    assert (camera.intrinsics[:4] - published.intrinsics[:4]).abs().max() < 10
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["intrinsics"] == summary["intrinsics"]
    assert on_disk["frames_used"] + on_disk["frames_skipped"] == on_disk["frames"]["total"] == 71
    assert set(on_disk["std"]) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"}
    assert 0.2 < on_disk["reprojection_rms_px"] <= 0.4 and on_disk["converged"]
    assert on_disk["iterations"] >= 1 and on_disk["seconds"]["total"] > 0
    assert (tmp_path / "reprojection.png").stat().st_size > 10_000


def test_no_plots_removes_an_earlier_plot_only(corners, tmp_path):
    (tmp_path / "reprojection.png").write_bytes(b"an earlier run's plot")
    (tmp_path / "notes.txt").write_text("keep me")
    calibrate_camera.main(argv(corners, tmp_path, "--no-plots", "--max-iterations", "3"))
    assert not (tmp_path / "reprojection.png").exists()
    assert (tmp_path / "notes.txt").read_text() == "keep me"
    assert json.loads((tmp_path / "summary.json").read_text())["iterations"] <= 3


def test_a_wrong_resolution_is_a_one_line_error(corners, tmp_path, capsys):
    args = argv(corners, tmp_path)
    args[args.index("752") : args.index("752") + 2] = ["480", "752"]  # width and height swapped
    code = _cli.run_job(calibrate_camera.main, "train.calibrate_camera", args)
    err = capsys.readouterr().err
    assert code == 2 and "outside the 480 × 752 image of --resolution" in err and "Traceback" not in err
    assert not (tmp_path / "camchain.yaml").exists()
