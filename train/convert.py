"""Convert a recording (by default the bundled BROAD excerpt) to EuRoC, TUM or a ROS bag.

    python -m train.convert --to euroc   --out out/convert/broad10_euroc          # mav0/imu0, mav0/state_groundtruth_estimate0
    python -m train.convert --to tum     --out out/convert/broad10.txt            # the poses only
    python -m train.convert --to rosbag1 --out out/convert/broad10.bag --duration 5
    python -m train.convert --to rosbag2 --out out/convert/broad10_bag --pose-type TransformStamped
    python -m train.convert --data MH_01_easy --to rosbag2 --out mh01_bag         # any readable format in

The stamps stay on the recording's own clock (the BROAD excerpt's t_s column, 36.8 s at its first
row), the clock ``train.fit_imu --export-tum`` writes too, so that a converted TUM file and an
exported fit pair up in evo stamp for stamp. ``--epoch-ns N`` adds N ns to every stamp (e.g.
``--epoch-ns 1700000000000000000`` for 2023-11-14 22:13:20 UTC: a recording that looks as if it
came from a Unix clock); every reader here puts t = 0 at the first stamp, so a fit gives the same
times — and the same estimates — through every format, shifted or not. Values
are written with 17 significant digits (text) or as float64 (bags): nothing is lost.
Rows where a stream has no value (mocap dropouts) are left out of that stream.
"""

from __future__ import annotations

import shutil
import sys
from dataclasses import replace
from pathlib import Path

import torchspline as ts

from . import cli
from .broad import DEFAULT_DATA

TARGETS = ("euroc", "tum", "rosbag1", "rosbag2")


def shifted(recording: ts.io.Recording, offset_ns: int) -> ts.io.Recording:
    """The recording with every stamp moved by ``offset_ns`` (the times since the origin unchanged)."""
    streams = {}
    for name in ("imu", "poses"):
        s = getattr(recording, name)
        streams[name] = None if s is None else replace(s, stamps_ns=s.stamps_ns + offset_ns)
    return replace(recording, **streams, origin_ns=recording.origin_ns + offset_ns)


def convert(
    recording: ts.io.Recording,
    target: str,
    out: Path,
    pose_type: str = "PoseStamped",
    imu_topic: str = "/imu0",
    pose_topic: str = "/pose",
    overwrite: bool = False,
) -> Path:
    """Write ``recording`` as ``target`` (:data:`TARGETS`) at ``out``; returns what was written."""
    if target not in TARGETS:
        raise ValueError(f"--to must be one of {TARGETS}, got {target!r}")
    out = Path(out)
    if out.exists():
        if not overwrite:
            raise FileExistsError(f"{out} exists (--overwrite to replace it)")
        _remove_earlier_output(out, target)
    out.parent.mkdir(parents=True, exist_ok=True)
    if target == "euroc":
        ts.io.write_euroc(recording, out)
    elif target == "tum":
        if recording.poses is None:
            raise ValueError("a TUM file holds poses, and this recording has none")
        ts.io.write_tum(out, recording.poses)
    else:
        ts.io.write_bag(
            recording,
            out,
            version=1 if target == "rosbag1" else 2,
            imu_topic=imu_topic,
            pose_topic=pose_topic,
            pose_type=pose_type,
        )
    return out


def _remove_earlier_output(out: Path, target: str) -> None:
    """Delete ``out`` for --overwrite, but only if it is what this converter writes for ``target``
    (a mistyped --out must not take a folder of other files with it)."""
    if out.is_dir():
        entries = {p.name for p in out.iterdir()}
        looks_like = {
            "euroc": entries <= {"mav0"},
            "rosbag2": "metadata.yaml" in entries and all(n == "metadata.yaml" or n.endswith((".db3", ".mcap")) for n in entries),
        }.get(target, False)
        if not looks_like:
            raise FileExistsError(f"{out} is a folder that is not an earlier {target} output of train.convert: not deleting it")
        shutil.rmtree(out)
    else:
        if target in ("euroc", "rosbag2"):
            raise FileExistsError(f"{out} is a file, and a {target} output is a folder: not deleting it")
        out.unlink()


def parse_args(argv=None):
    p = cli.parser("train.convert", __doc__.split("\n\n")[0])
    p.add_argument(
        "--data",
        type=cli.existing_path,
        default=DEFAULT_DATA,
        metavar="PATH",
        help=f"the recording to convert, any format ts.io.load reads (default: the bundled excerpt, data/broad/{DEFAULT_DATA.name})",
    )
    p.add_argument("--format", default=None, help="the format of --data (default: detected)")
    p.add_argument("--to", required=True, choices=TARGETS, help="the format to write")
    p.add_argument("--out", type=Path, required=True, help="the file (TUM, ROS 1 bag) or folder (EuRoC, ROS 2 bag) to write")
    p.add_argument("--start", type=cli.nonnegative_float, default=None, help="first sample to keep [s since the first stamp]")
    p.add_argument("--duration", type=cli.positive_float, default=None, help="seconds to keep (default: all)")
    p.add_argument(
        "--epoch-ns",
        type=int,
        default=0,
        help="added to every stamp of a BROAD or simulated input, e.g. 1700000000000000000 for a Unix clock",
    )
    p.add_argument(
        "--pose-type",
        choices=("PoseStamped", "TransformStamped", "Odometry"),
        default="PoseStamped",
        help="the message type of the poses in a bag written",
    )
    p.add_argument("--imu-topic", default="/imu0", help="the IMU topic of a bag written")
    p.add_argument("--pose-topic", default="/pose", help="the pose topic of a bag written")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    cli.add_debug(p)
    return p.parse_args(argv)


def main(argv=None) -> Path:
    args = parse_args(argv)
    recording = ts.io.load(args.data, args.format).window(args.start, args.duration)
    if recording.format == "broad" and args.epoch_ns:
        recording = shifted(recording, args.epoch_ns)
    out = convert(recording, args.to, args.out, args.pose_type, args.imu_topic, args.pose_topic, args.overwrite)
    print(recording.describe())
    print(f"wrote {args.to} {out}")
    return out


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "train.convert"))
