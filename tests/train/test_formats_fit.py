"""The real-data fit through every format: the bundled BROAD excerpt converted by train.convert to
EuRoC, TUM and ROS 1 / ROS 2 bags, fitted again, gives the CSV fit's cost and estimates."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

import torchspline as ts
from train import convert, fit_imu

SECONDS = "2"
UNIX_EPOCH_NS = 1_700_000_000 * 10**9  # 2023-11-14 22:13:20 UTC: stamps as large as a real recording's
ESTIMATES = ("gyro_bias", "accel_bias", "gravity", "lever_arm_m", "time_offset_s")


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """The first 2 s of the excerpt in each format (stamps moved to a Unix clock, 1.7e18 ns)."""
    root = tmp_path_factory.mktemp("formats")
    out = {
        "euroc": root / "euroc",
        "tum": root / "poses.txt",
        "rosbag1": root / "run.bag",
        "rosbag2": root / "run_bag",
    }
    for target, path in out.items():
        extra = ["--pose-type", "TransformStamped"] if target == "rosbag2" else []
        convert.main(["--to", target, "--out", str(path), "--duration", SECONDS, "--epoch-ns", str(UNIX_EPOCH_NS), *extra])
    return out


def _fit(tmp_path, *argv):
    # A fixed knot spacing: these tests compare fits through the formats, not the automatic choice
    # (on this 2 s excerpt it picks 13.7 ms, and with the poses at half rate LM then needs more
    # than its 30 iterations).
    return fit_imu.main([*argv, "--dt", "0.025", "--out", str(tmp_path), "--quiet", "--no-plots"])


@pytest.fixture(scope="module")
def csv_fit(tmp_path_factory):
    return _fit(tmp_path_factory.mktemp("csv"), "--duration", SECONDS)


@pytest.mark.parametrize("target", ["euroc", "rosbag1", "rosbag2", "tum"])
def test_fit_through_each_format_agrees_with_the_csv(converted, csv_fit, tmp_path, target):
    if target == "tum":  # poses only: the IMU from the EuRoC copy, the reference poses from the TUM file
        summary = _fit(tmp_path, "--data", str(converted["euroc"]), "--poses", str(converted["tum"]))
    else:
        summary = _fit(tmp_path, "--data", str(converted[target]))
    assert summary["format"] == ("euroc" if target == "tum" else target)
    assert (summary["imu_samples"], summary["poses"]) == (csv_fit["imu_samples"], csv_fit["poses"])
    assert summary["iterations"] == csv_fit["iterations"]
    assert summary["final_cost"] == pytest.approx(csv_fit["final_cost"], rel=1e-9)
    for key in ESTIMATES:
        assert summary[key] == pytest.approx(csv_fit[key], rel=1e-9, abs=1e-15), key


def test_formats_of_the_converted_files(converted):
    assert {t: ts.io.detect_format(p) for t, p in converted.items()} == {t: t for t in converted}
    topics = ts.io.bag_topics(converted["rosbag2"])
    assert topics == {"/imu0": "sensor_msgs/msg/Imu", "/pose": "geometry_msgs/msg/TransformStamped"}
    rec = ts.io.load(converted["rosbag1"])
    assert int(rec.origin_ns) == UNIX_EPOCH_NS + 36_802_500_000  # the excerpt's first row, on the Unix clock


def test_a_converted_tum_file_and_an_exported_fit_share_their_stamps(csv_fit, tmp_path):
    """By default convert keeps the recording's clock, the one --export-tum writes: the TUM file of
    the recording and the exported fit of the same recording pair up stamp for stamp (as evo pairs
    them), and their APE is the summary's."""
    reference = convert.main(["--to", "tum", "--out", str(tmp_path / "poses.txt"), "--duration", SECONDS])
    summary = _fit(tmp_path, "--duration", SECONDS, "--export-tum", str(tmp_path / "fit.txt"))
    poses, fitted = ts.io.read_tum(reference).poses, ts.io.read_tum(tmp_path / "fit.txt").poses
    assert int(poses.stamps_ns[0]) == 36_802_500_000  # the excerpt's first row, t_s = 36.8025 s
    assert torch.equal(poses.stamps_ns, fitted.stamps_ns)
    error = ts.metrics.ape(poses.matrices(), fitted.matrices())
    assert error.rmse == pytest.approx(summary["ape"]["translation_m"]["rmse"], rel=1e-9)


def test_export_tum_at_the_pose_stamps_and_at_a_rate(converted, tmp_path):
    tum = tmp_path / "fit.txt"
    summary = _fit(tmp_path, "--data", str(converted["rosbag1"]), "--export-tum", str(tum))
    exported = ts.io.read_tum(tum)
    reference = ts.io.load(converted["rosbag1"])
    assert torch.equal(exported.poses.stamps_ns, reference.poses.stamps_ns) and summary["export"]["poses"] == len(reference.poses)
    # The exported trajectory against the poses it was fitted to: the APE in the summary (evo-style).
    error = ts.metrics.ape(reference.poses.matrices(), exported.poses.matrices())
    assert error.rmse == pytest.approx(summary["ape"]["translation_m"]["rmse"], rel=1e-9)
    assert error.rmse < 0.001  # the fit follows the motion capture to about its noise (0.1 mm here)
    rated = _fit(tmp_path, "--data", str(converted["euroc"]), "--export-tum", str(tmp_path / "r.txt"), "--export-rate", "50")
    stamps = ts.io.read_tum(tmp_path / "r.txt").poses.stamps_ns
    assert rated["export"]["poses"] == len(stamps) == 100  # 2 s at 50 Hz: 0, 20 ms, ..., 1.98 s
    assert set(stamps.diff().tolist()) == {20_000_000}


def test_poses_slower_than_the_imu(converted, tmp_path):
    """Reference poses at half the IMU rate (EuRoC's vicon0 is 100 Hz beside a 200 Hz IMU): the
    fit takes every IMU sample and every other pose."""
    poses = ts.io.load(converted["tum"]).poses
    half = ts.io.write_tum(tmp_path / "half.txt", poses.select(slice(0, None, 2)))
    summary = _fit(tmp_path, "--data", str(converted["euroc"]), "--poses", str(half))
    assert summary["poses"] == (len(poses) + 1) // 2 and summary["converged"]
    assert summary["imu_samples"] > 1.9 * summary["poses"]
    assert summary["ape"]["translation_m"]["rmse"] < 0.001


def test_an_imu_turned_far_from_the_pose_body(converted, tmp_path):
    """The IMU axes turned 110° from the pose body's (EuRoC's vicon0 marker frame is): --imu-rotation
    starts from the rotation rates and recovers the turn; the other estimates stay the CSV fit's."""
    rec = ts.io.load(converted["euroc"])
    axis = torch.nn.functional.normalize(torch.tensor([1.1, -1.3, 0.7], dtype=torch.float64), dim=0)
    Q = ts.so3.exp(math.radians(110) * axis)  # IMU → body, 110° about an oblique axis
    turned = dataclasses.replace(rec.imu, gyro=rec.imu.gyro @ Q, accel=rec.imu.accel @ Q)  # ω_imu = Qᵀ ω_body
    ts.io.write_euroc(dataclasses.replace(rec, imu=turned), tmp_path / "turned")
    plain = _fit(tmp_path / "a", "--data", str(converted["euroc"]), "--imu-rotation")
    rotated = _fit(tmp_path / "b", "--data", str(tmp_path / "turned"), "--imu-rotation")
    Q_plain, Q_turned = (torch.tensor(s["imu_rotation"], dtype=torch.float64) for s in (plain, rotated))
    # The same fit turned by Q, to where two fits from different starts stop (measured 2.7e-5 rad;
    # the rotation's std is 2.8–4.1 mrad, 100 times that).
    assert float(ts.so3.log(Q_turned @ (Q_plain @ Q).T).norm()) < 1e-4
    assert min(rotated["std"]["imu_rotation"]) > 1e-3
    assert rotated["final_cost"] == pytest.approx(plain["final_cost"], rel=1e-6)


def test_poses_on_another_clock_are_refused(converted, tmp_path):
    with pytest.raises(ValueError, match="do not overlap in time: are they stamped on one clock"):
        _fit(tmp_path, "--poses", str(converted["tum"]))  # BROAD's clock (36.8 s) against the converted 1.7e9 s


def test_convert_overwrites_only_its_own_output(tmp_path):
    folder = tmp_path / "notes"
    folder.mkdir()
    (folder / "thesis.tex").write_text("keep me")
    with pytest.raises(FileExistsError, match="not an earlier euroc output"):
        convert.main(["--to", "euroc", "--out", str(folder), "--duration", "0.2", "--overwrite"])
    assert (folder / "thesis.tex").exists()
    out = tmp_path / "seq"
    convert.main(["--to", "euroc", "--out", str(out), "--duration", "0.2"])
    convert.main(["--to", "euroc", "--out", str(out), "--duration", "0.3", "--overwrite"])
    assert len(ts.io.load(out).imu) == 86  # 0.3 s at 285.714 Hz


def test_a_position_only_sensor_is_refused(converted, tmp_path):
    leica = converted["euroc"] / "mav0" / "leica0"
    leica.mkdir(exist_ok=True)
    poses = ts.io.load(converted["euroc"]).poses
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m]"]
    lines += [f"{s},{p[0]!r},{p[1]!r},{p[2]!r}" for s, p in zip(poses.stamps_ns.tolist(), poses.position.tolist())]
    (leica / "data.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="positions only"):
        _fit(tmp_path, "--data", str(converted["euroc"]), "--pose-sensor", "leica0")
