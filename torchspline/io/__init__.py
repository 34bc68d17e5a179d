"""Reading and writing recordings in the formats the field shares.

    rec = ts.io.load("MH_01_easy")                       # EuRoC / ASL folder (mav0/imu0, state_groundtruth_estimate0)
    rec = ts.io.load("run.bag", imu_topic="/imu0", pose_topic="/vicon/body")   # ROS 1 bag; a ROS 2 bag is a folder
    rec = ts.io.load("trajectory.txt")                   # TUM: timestamp tx ty tz qx qy qz qw (poses only)
    rec = ts.io.load("broad_10.csv")                     # BROAD trial CSV (IMU and mocap side by side)
    t_imu, t_pose = rec.imu_times, rec.pose_times        # float64 seconds since rec.origin_ns (exact from int64 ns)
    ts.io.write_tum("fit.txt", spline_poses, stamps_ns)  # hand a trajectory to evo and friends
    cameras = ts.io.read_camchain("camchain.yaml")       # Kalibr's camera chain, target and IMU files
    for stamp_ns, name, image in ts.io.image_source("mav0/cam0"):   # images: folders, EuRoC, bags

Every reader returns a :class:`Recording` (see :mod:`torchspline.io.recording`): int64-nanosecond
stamps, rows with non-finite values dropped and counted, :class:`FormatError` for a file that
breaks its format. The frame conventions of each format are in its module's docstring and in
docs/formats.md.
"""

from __future__ import annotations

from pathlib import Path

from .broad import read_broad
from .corners import read_corners, write_corners
from .euroc import read_euroc, read_euroc_imu, write_euroc
from .images import BagImages, ImageFiles, ImageSource, image_source, read_image
from .kalibr import read_camchain, read_imu_yaml, read_target_yaml, write_camchain, write_imu_yaml
from .recording import FormatError, ImuSamples, PoseSamples, Recording, damaged_gzip, open_text
from .rosbag import bag_topics, read_bag, write_bag
from .tum import read_tum, write_tum

FORMATS = ("broad", "euroc", "euroc-imu", "tum", "rosbag1", "rosbag2")


def _first_line(path: Path, skip_comments: bool = False) -> str:
    with damaged_gzip(path), open_text(path) as f:
        for line in f:
            if line.strip() and not (skip_comments and line.startswith("#")):
                return line.strip()
    return ""


def detect_format(path: str | Path) -> str:
    """The format of ``path``, one of :data:`FORMATS`, from what is there: a folder with ``mav0/``
    (EuRoC) or ``metadata.yaml`` (ROS 2 bag), a ``.bag`` file (ROS 1), a CSV whose header starts
    with ``t_s`` (BROAD), one EuRoC IMU file (``#timestamp [ns],w_RS_S_x …``: euroc-imu), a text
    file of 8-number lines (TUM)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such file or folder: {path}")
    if path.is_dir():
        if (path / "mav0").is_dir() or (path.name == "mav0"):
            return "euroc"
        if (path / "metadata.yaml").exists():
            return "rosbag2"
        raise FormatError(f"{path}: a folder, but neither a EuRoC sequence (no mav0/) nor a ROS 2 bag (no metadata.yaml)")
    if path.suffix == ".bag":
        return "rosbag1"
    if path.suffix in (".db3", ".mcap"):
        return "rosbag2"
    first = _first_line(path)
    if first.split(",")[0].strip() == "t_s":
        return "broad"
    if first.startswith("#timestamp") and "," in first:
        if "w_RS_S_x" in first and "a_RS_S_x" in first:
            return "euroc-imu"
        raise FormatError(f"{path} is one EuRoC sensor file: pass the sequence folder (the one holding mav0/)")
    body = first
    if first.startswith("#"):
        body = _first_line(path, skip_comments=True)
    fields = body.replace(",", " ").split()
    try:
        if len(fields) == 8:
            [float(v) for v in fields]
            return "tum"
    except ValueError:
        pass
    raise FormatError(
        f"{path}: cannot tell its format from the name or the first line ({first[:60]!r}); "
        f"name one of {FORMATS} (fit_imu --format)"
    )


def load(
    path: str | Path,
    format: str | None = None,
    *,
    imu_topic: str | None = None,
    pose_topic: str | None = None,
    pose_sensor: str | None = None,
    progress: bool = False,
) -> Recording:
    """Read a recording in any of :data:`FORMATS` (detected from the path unless ``format`` is
    given; ``"bag"`` takes either ROS version). ``imu_topic`` / ``pose_topic`` choose the bag
    topics, ``pose_sensor`` the EuRoC pose folder (``vicon0``, ``leica0``, ...); ``progress``
    shows a bar while a bag's messages are decoded (the text formats read in C, in seconds)."""
    path = Path(path)
    if format in (None, "auto"):
        format = detect_format(path)
    if format in ("rosbag2", "bag") and path.is_file() and path.suffix in (".db3", ".mcap"):
        path = path.parent  # a ROS 2 bag's storage file: the bag is its folder
    readers = {
        "broad": lambda: read_broad(path),
        "euroc": lambda: read_euroc(path, pose_sensor=pose_sensor),
        "euroc-imu": lambda: read_euroc_imu(path),
        "tum": lambda: read_tum(path),
        "rosbag1": lambda: read_bag(path, imu_topic, pose_topic, progress),
        "rosbag2": lambda: read_bag(path, imu_topic, pose_topic, progress),
        "bag": lambda: read_bag(path, imu_topic, pose_topic, progress),
    }
    if format not in readers:
        raise ValueError(f"unknown format {format!r}: one of {FORMATS} or 'bag'")
    return readers[format]()


__all__ = [
    "FORMATS",
    "BagImages",
    "FormatError",
    "ImageFiles",
    "ImageSource",
    "ImuSamples",
    "PoseSamples",
    "Recording",
    "bag_topics",
    "detect_format",
    "image_source",
    "load",
    "read_bag",
    "read_broad",
    "read_camchain",
    "read_corners",
    "read_euroc",
    "read_euroc_imu",
    "read_image",
    "read_imu_yaml",
    "read_target_yaml",
    "read_tum",
    "write_bag",
    "write_camchain",
    "write_corners",
    "write_euroc",
    "write_imu_yaml",
    "write_tum",
]
