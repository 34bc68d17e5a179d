"""python -m train.detect_corners on a folder, a EuRoC camera folder and ROS 1 / ROS 2 bags made
from the shared real EuRoC frame: the corner file reads back with its image column, the blank
image is skipped and counted, --jobs 2 writes the same file as --jobs 1, the errors say what is
wrong; the calibration jobs' --images detect once and reuse the cached corners."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import torchspline as ts
from tests import image_data
from train import calibrate_camera, detect_corners, fit_camera_imu

cv2 = pytest.importorskip("cv2")
pytestmark = pytest.mark.skipif(not image_data.FRAME.exists(), reason="the shared EuRoC frame is not here")
TARGET = image_data.TARGET


def run(*argv: str) -> int:
    return ts._cli.run_job(detect_corners.main, "train.detect_corners", list(argv))


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> tuple[Path, list]:
    path = tmp_path_factory.mktemp("images")
    return path, image_data.write_folder(path)


@pytest.fixture(scope="module")
def detected(folder, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("corners") / "cam1.csv"
    detect_corners.main(["--images", str(folder[0]), "--target", str(TARGET), "--out", str(out), "--quiet"])
    return out


def test_a_folder_gives_a_corner_file_with_the_image_column_and_skips_the_blank_image(folder, detected, capsys):
    _, written = folder
    target = ts.io.read_target_yaml(TARGET)
    observations = ts.io.read_corners(detected, target)
    names = [name for _, name, _ in written]
    # The blank image (the last) has no target: four frames, named and stamped by their files.
    assert observations.images == tuple(names[:4])
    assert observations.stamps_ns.tolist() == [stamp for stamp, _, _ in written[:4]]
    seen = observations.seen
    assert seen.sum(1).tolist() == [144, 144, 144, 144]  # all 36 tags of the 6 × 6 grid
    gray8, gray16, bgr, shifted = observations.pixels
    # 16-bit and colour copies of one frame: the same corners; the copy shifted 3 px right: +3 px in u.
    assert torch.allclose(gray16, gray8, atol=0.02) and torch.allclose(bgr, gray8, atol=0.02)
    assert torch.allclose(shifted, gray8 + torch.tensor([3.0, 0.0], dtype=torch.float64), atol=0.05)
    assert ((gray8[:, 0] > 0) & (gray8[:, 0] < 752) & (gray8[:, 1] > 0) & (gray8[:, 1] < 480)).all()


def test_the_counts_are_printed_and_two_workers_write_the_same_file(folder, detected, tmp_path, capsys):
    out = tmp_path / "jobs2.csv"
    assert run("--images", str(folder[0]), "--target", str(TARGET), "--out", str(out), "--jobs", "2") == 0
    captured = capsys.readouterr()
    assert "5 images, 4 with the target, 1 without (skipped), 576 corners" in captured.out
    assert f"no target in: {folder[1][4][1]}" in captured.err
    assert out.read_bytes() == detected.read_bytes()


def test_a_euroc_camera_folder_and_bags_give_their_stamps_and_names(tmp_path):
    target = ts.io.read_target_yaml(TARGET)
    camera = tmp_path / "mav0" / "cam1"
    euroc = image_data.write_euroc_camera(camera)
    out = tmp_path / "euroc.csv.gz"
    detect_corners.main(["--images", str(camera), "--target", str(TARGET), "--out", str(out), "--quiet"])
    observations = ts.io.read_corners(out, target)
    assert observations.stamps_ns.tolist() == [stamp for stamp, _, _ in euroc[:4]]
    assert observations.images == tuple(name for _, name, _ in euroc[:4])
    reference = observations.pixels[0]
    images = [image_data.frame(), np.full_like(image_data.frame(), 128)]  # the frame, and one without the target
    stamps = [image_data.T0, image_data.T0 + image_data.STEP]
    for version, topic in ((1, "/cam0/image_raw"), (2, "/cam0/image_raw/compressed")):
        bag = image_data.write_image_bag(tmp_path / f"run{version}{'.bag' if version == 1 else ''}", version, images, stamps)
        out = tmp_path / f"bag{version}.csv"
        detect_corners.main(["--images", str(bag), "--topic", topic, "--target", str(TARGET), "--out", str(out), "--quiet"])
        observations = ts.io.read_corners(out, target)
        assert observations.stamps_ns.tolist() == stamps[:1]
        assert observations.images == (f"{topic}:0",)
        assert torch.allclose(observations.pixels[0], reference, atol=1e-9, equal_nan=True)


def test_errors_name_the_image_the_topics_or_the_size(folder, tmp_path, capsys):
    broken = tmp_path / "broken"
    broken.mkdir()
    cv2.imwrite(str(broken / "100.png"), image_data.frame())
    (broken / "200.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    assert run("--images", str(broken), "--target", str(TARGET), "--out", str(tmp_path / "x.csv"), "--quiet") == 2
    assert "200.png: not a readable image" in capsys.readouterr().err
    bag = image_data.write_image_bag(tmp_path / "run.bag", 1, [image_data.frame()], [image_data.T0])
    assert run("--images", str(bag), "--topic", "/cam1", "--target", str(TARGET), "--out", str(tmp_path / "x.csv")) == 2
    err = capsys.readouterr().err
    assert "no topic '/cam1'; the bag's image topics: /cam0/image_raw (Image, 1 messages), /cam0/image_raw/compressed" in err
    small = tmp_path / "small"
    small.mkdir()
    cv2.imwrite(str(small / "100.png"), image_data.frame()[:, :640])
    argv = ["--images", str(small), "--target", str(TARGET), "--out", str(tmp_path / "x.csv")]
    assert run(*argv, "--camchain", str(image_data.CAMCHAIN), "--quiet") == 2
    err = capsys.readouterr().err
    assert "100.png: the image is 640 × 480 px but cam0's resolution in" in err and "is 752 × 480" in err
    assert not (tmp_path / "x.csv").exists()


def test_without_opencv_the_command_says_what_to_install(folder, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "cv2", None)  # import cv2 raises ImportError
    assert run("--images", str(folder[0]), "--target", str(TARGET), "--out", str(tmp_path / "x.csv"), "--quiet") == 2
    assert "pip install 'torchspline[vision]'" in capsys.readouterr().err


def test_calibrate_camera_detects_once_and_reuses_the_cache(folder, detected, tmp_path, capsys):
    argv = ["--images", str(folder[0]), "--target", str(TARGET), "--resolution", "752", "480", "--out", str(tmp_path)]
    argv += ["--camera-name", "cam1", "--no-plots", "--quiet"]
    first = calibrate_camera.main(argv)
    cache = tmp_path / "corners_cam1.csv"
    assert cache.read_bytes() == detected.read_bytes()
    assert "cam1: 5 images, 4 with the target" in capsys.readouterr().out
    mtime = cache.stat().st_mtime_ns
    second = calibrate_camera.main(argv)
    assert "cam1: reusing the detected corners in" in capsys.readouterr().out
    assert cache.stat().st_mtime_ns == mtime
    assert second["intrinsics"] == pytest.approx(first["intrinsics"], rel=1e-9)
    assert first["corners"] == str(cache) and first["images"] == [str(folder[0])]
    # A cache older than the target (or --redetect) is detected again.
    old = TARGET.stat().st_mtime_ns - 10**9
    os.utime(cache, ns=(old, old))
    calibrate_camera.main(argv)
    assert "4 with the target" in capsys.readouterr().out
    calibrate_camera.main(argv + ["--redetect"])
    assert "4 with the target" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        calibrate_camera.parse_args(argv + ["--corners", str(detected)])
    assert "one of the two" in capsys.readouterr().err


def test_fit_camera_imu_images_per_camera_detect_into_the_cache(folder, detected, tmp_path, capsys):
    base = ["--imu", str(image_data.DATA / "imu0.csv"), "--target", str(TARGET), "--camchain", str(image_data.CAMCHAIN)]
    args = fit_camera_imu.parse_args(base + ["--images", str(folder[0]), "--out", str(tmp_path), "--quiet"])
    cameras = ts.io.read_camchain(args.camchain)
    (cache,) = fit_camera_imu.detect_rig(args, cameras)
    assert cache == tmp_path / "corners_cam0.csv" and cache.read_bytes() == detected.read_bytes()
    assert "cam0: 5 images, 4 with the target" in capsys.readouterr().out
    assert fit_camera_imu.detect_rig(args, cameras) == [cache]
    assert "cam0: reusing the detected corners" in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"describes 1 camera\(s\) \(cam0\) but 2 --images were given"):
        fit_camera_imu.detect_rig(fit_camera_imu.parse_args(base + ["--images", str(folder[0])] * 2), cameras)
    for extra, message in (
        (["--images", str(folder[0]), "--corners", str(detected)], "not both"),
        (["--images", str(folder[0]), "--topic", "/a", "--topic", "/b"], "2 --topic for 1 --images"),
    ):
        with pytest.raises(SystemExit):
            fit_camera_imu.parse_args(base + extra)
        assert message in capsys.readouterr().err
