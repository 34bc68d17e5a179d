"""Camera images from a folder, a list of files, a EuRoC camera folder or a ROS bag, one at a time.

    source = ts.io.image_source("mav0/cam0")                       # EuRoC: stamps from data.csv
    source = ts.io.image_source("frames/")                         # a folder of images, sorted by name
    source = ts.io.image_source("run.bag", topic="/cam0/image_raw")  # ROS 1 bag; a ROS 2 bag is a folder
    for stamp_ns, name, image in source:                           # len(source) images
        ...

Every source yields ``(stamp_ns, name, image)``: the stamp (int, ns; strictly increasing), a name
for messages and for the ``image`` column of a corner file, and the image as a numpy array — (H, W)
for a grayscale image, (H, W, 3) or (H, W, 4) for colour in OpenCV's channel order (BGR, BGRA),
uint8 or uint16 as stored. Files are read with ``cv2.imread(..., IMREAD_UNCHANGED)`` (OpenCV, the
``vision`` extra: ``pip install 'torchspline[vision]'``); raw ``sensor_msgs/Image`` messages are
converted without it.

Stamps:

- a folder or a list of files: the file name's digits when every name is EuRoC's
  ``<stamp in ns>.png`` (``1403709395937837056.png``), else the image's index (0, 1, 2 … ns) in
  the sorted folder or the list as given;
- a EuRoC camera folder (``mav0/camN/`` holding ``data.csv`` and ``data/``): ``data.csv``'s
  ``#timestamp [ns],filename`` rows;
- a bag: each message's ``header.stamp`` (the exposure's time, not the bag's receive time); the
  name is ``topic:index`` (the index counts the topic's messages from 0).
"""

from __future__ import annotations

import abc
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .recording import FormatError, check_stamps

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".pnm", ".pbm", ".bmp", ".tif", ".tiff", ".webp", ".jp2")
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
# sensor_msgs/Image encodings → (numpy dtype, channels, conversion to OpenCV's channel order)
_ENCODINGS: dict[str, tuple[type, int, str | None]] = {
    "mono8": (np.uint8, 1, None),
    "8UC1": (np.uint8, 1, None),
    "mono16": (np.uint16, 1, None),
    "16UC1": (np.uint16, 1, None),
    "bgr8": (np.uint8, 3, None),
    "8UC3": (np.uint8, 3, None),
    "rgb8": (np.uint8, 3, "rgb"),
    "bgra8": (np.uint8, 4, None),
    "8UC4": (np.uint8, 4, None),
    "rgba8": (np.uint8, 4, "rgb"),
    "bgr16": (np.uint16, 3, None),
    "16UC3": (np.uint16, 3, None),
    "rgb16": (np.uint16, 3, "rgb"),
    "bgra16": (np.uint16, 4, None),
    "rgba16": (np.uint16, 4, "rgb"),
}


def _cv2():
    """OpenCV, or the error that says which package to install."""
    try:
        import cv2
    except ImportError as error:
        from ..detection import DetectorUnavailable

        raise DetectorUnavailable(
            f"reading images needs OpenCV ({error}): pip install 'torchspline[vision]' (opencv-python-headless)"
        ) from error
    return cv2


def read_image(path: str | Path) -> np.ndarray:
    """One image file as stored: (H, W) or (H, W, 3|4) (BGR, BGRA), uint8 or uint16.

    Raises FileNotFoundError for a missing file and :class:`FormatError` naming the file for one
    OpenCV cannot decode (a damaged or empty file, an unknown format)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such image: {path}")
    cv2 = _cv2()
    # imread(str) fails on non-ASCII paths on some platforms; decoding the bytes does not.
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if len(data) else None
    if image is None:
        raise FormatError(f"{path}: not a readable image (OpenCV cannot decode its {len(data)} bytes)")
    return image


class ImageSource(abc.ABC):
    """Images with stamps and names; iterate for ``(stamp_ns, name, image)``, ``len()`` for a
    progress bar. ``description``: what was opened, for messages."""

    description: str = ""

    @abc.abstractmethod
    def __len__(self) -> int: ...

    @abc.abstractmethod
    def __iter__(self) -> Iterator[tuple[int, str, np.ndarray]]: ...

    @abc.abstractmethod
    def inputs(self) -> list[Path]:
        """The files the images come from (for a cache: newer inputs mean stale detections)."""


class ImageFiles(ImageSource):
    """Image files with their stamps (ns, strictly increasing) and names; read one at a time."""

    def __init__(self, files: Sequence[Path], stamps_ns: Sequence[int], names: Sequence[str], description: str, extra=()):
        self.files = [Path(f) for f in files]
        self.stamps_ns = [int(s) for s in stamps_ns]
        self.names = list(names)
        self.description = description
        self._extra = [Path(p) for p in extra]  # a data.csv: its rows are inputs too

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self) -> Iterator[tuple[int, str, np.ndarray]]:
        for stamp, name, path in zip(self.stamps_ns, self.names, self.files):
            yield stamp, name, read_image(path)

    def inputs(self) -> list[Path]:
        return self.files + self._extra


def _stamped(files: list[Path], where: str, sort: bool) -> ImageFiles:
    """Files stamped by their EuRoC names (all digits: ns) or else by their index; with ``sort``
    (a folder) ordered by stamp or name."""
    if not files:
        raise FileNotFoundError(f"no images in {where} (looked for {', '.join(IMAGE_SUFFIXES)})")
    digits = all(f.stem.isdigit() for f in files)
    if sort:
        # Numerically, not as text, when the names are stamps: stamps of different lengths sort right.
        files = sorted(files, key=(lambda f: (int(f.stem), f.name)) if digits else (lambda f: f.name))
    stamps = [int(f.stem) for f in files] if digits else list(range(len(files)))
    for a, b, fa, fb in zip(stamps, stamps[1:], files, files[1:]):
        if b <= a:
            raise FormatError(
                f"{where}: the images {fa.name} and {fb.name} have the stamps {a} and {b} ns from their names; "
                "stamps must be strictly increasing (list the files in time order)"
            )
    return ImageFiles(files, stamps, [f.name for f in files], where)


def _folder(path: Path) -> ImageFiles:
    files = [f for f in path.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and not f.name.startswith(".") and f.is_file()]
    return _stamped(files, str(path), sort=True)


def _euroc_camera(path: Path) -> ImageFiles:
    """``mav0/camN/``: the images of ``data.csv`` (``#timestamp [ns],filename``) under ``data/``."""
    csv = path / "data.csv"
    stamps, files, names, lines = [], [], [], []
    with open(csv, encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f, 1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            fields = [x.strip() for x in text.split(",")]
            if len(fields) < 2 or not fields[0].isdigit() or not fields[1]:
                raise FormatError(f"{csv}:{number}: expected 'timestamp [ns],filename', got {text[:80]!r}")
            file = path / "data" / fields[1]
            if not file.is_file():
                raise FormatError(f"{csv}:{number}: the image {file} is not there")
            stamps.append(int(fields[0]))
            files.append(file)
            names.append(fields[1])
            lines.append(number)
    if not files:
        raise FormatError(f"{csv}: no images listed (only a header?)")
    check_stamps(torch.tensor(stamps, dtype=torch.int64), str(csv), lines=lambda: lines)
    return ImageFiles(files, stamps, names, str(path), extra=[csv])


def _euroc_sequence(path: Path, camera: str | None) -> ImageFiles:
    """A EuRoC sequence (the folder holding ``mav0/``, or ``mav0``): the camera named by ``camera``
    (``cam0``), or its only camera."""
    mav0 = path / "mav0" if (path / "mav0").is_dir() else path
    cameras = sorted(p.name for p in mav0.iterdir() if (p / "data.csv").is_file() and (p / "data").is_dir())
    if camera is None:
        if len(cameras) != 1:
            raise ValueError(
                f"{path}: a EuRoC sequence with the cameras {', '.join(cameras) or 'none'}: name one (topic / --topic cam0), "
                "or pass its folder (mav0/cam0)"
            )
        camera = cameras[0]
    if camera not in cameras:
        raise ValueError(f"{path}: no camera {camera!r} in {mav0}; it has {', '.join(cameras) or 'none'}")
    return _euroc_camera(mav0 / camera)


def _is_bag(path: Path) -> bool:
    return (path.is_file() and path.suffix in (".bag", ".db3", ".mcap")) or (path.is_dir() and (path / "metadata.yaml").is_file())


def image_source(path: str | Path | Sequence[str | Path], topic: str | None = None) -> ImageSource:
    """The images at ``path`` (see the module docstring for the stamps and names):

    - a list of image files (in time order);
    - a single image file;
    - a EuRoC camera folder (``mav0/cam0``: ``data.csv`` and ``data/``), or a EuRoC sequence with
      ``topic`` naming the camera folder (``cam0``; not needed where there is one camera);
    - a ROS 1 bag (``.bag``) or a ROS 2 bag (its folder, or its ``.db3`` / ``.mcap`` file) with
      ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage`` messages on ``topic`` (by default
      the bag's only image topic);
    - a folder of image files (png, jpg, pgm, tif, …), sorted by name.

    Raises FileNotFoundError for a path that is not there or a folder without images,
    :class:`FormatError` for a bag without the topic (the message lists the bag's image topics)
    or a broken ``data.csv``, ValueError for a ``topic`` where the source has none.
    """
    if not isinstance(path, (str, os.PathLike)):
        files = [Path(p) for p in path]
        for f in files:
            if not f.is_file():
                raise FileNotFoundError(f"no such image file: {f}" if not f.exists() else f"{f} is a folder, not an image file")
        if topic is not None:
            raise ValueError(f"a list of image files has no topics (got topic {topic!r})")
        return _stamped(files, f"{len(files)} image files" if len(files) > 1 else str(files[0]) if files else "[]", sort=False)
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such file or folder: {path}")
    if _is_bag(path):
        return BagImages(path.parent if path.is_file() and path.suffix in (".db3", ".mcap") else path, topic)
    if path.is_file():
        if topic is not None:
            raise ValueError(f"{path}: an image file has no topics (got topic {topic!r})")
        return _stamped([path], str(path), sort=False)
    if (path / "data.csv").is_file() and (path / "data").is_dir():
        if topic is not None:
            raise ValueError(f"{path}: a EuRoC camera folder has no topics (got topic {topic!r})")
        return _euroc_camera(path)
    if (path / "mav0").is_dir() or path.name == "mav0":
        return _euroc_sequence(path, topic)
    if topic is not None:
        raise ValueError(f"{path}: a folder of images has no topics (got topic {topic!r})")
    return _folder(path)


# -- ROS bags ---------------------------------------------------------------------------------
def image_message_array(msg: Any, msgtype: str) -> np.ndarray:
    """The image of a deserialized ``sensor_msgs/Image`` (the encodings of :data:`_ENCODINGS`,
    colour converted to BGR / BGRA) or ``sensor_msgs/CompressedImage`` (decoded by OpenCV)."""
    if msgtype.endswith("CompressedImage"):
        cv2 = _cv2()
        data = np.asarray(msg.data, dtype=np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if len(data) else None
        if image is None:
            raise ValueError(f"OpenCV cannot decode its {len(data)} bytes of format {msg.format!r}")
        return image
    encoding = str(msg.encoding)
    if encoding not in _ENCODINGS:
        raise ValueError(f"encoding {encoding!r} is not supported (supported: {', '.join(_ENCODINGS)})")
    dtype, channels, order = _ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < width * channels * item or len(data) < step * height:
        raise ValueError(f"{len(data)} bytes with step {step} do not hold a {width} × {height} {encoding} image")
    # Rows are ``step`` bytes apart and may be padded beyond width · channels · item.
    rows = data[: step * height].reshape(height, step)[:, : width * channels * item]
    stored = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    image = rows.copy().view(stored).astype(dtype, copy=False)  # native byte order
    image = image.reshape(height, width, channels) if channels > 1 else image.reshape(height, width)
    if order == "rgb":  # RGB(A) → BGR(A), OpenCV's order, as cv2.imread returns colour
        image = np.ascontiguousarray(image[..., [2, 1, 0, 3][:channels]])
    return image


class BagImages(ImageSource):
    """The images on one topic of a ROS 1 or ROS 2 bag, stamped by header.stamp and named
    ``topic:index``."""

    def __init__(self, path: Path, topic: str | None = None):
        from .rosbag import _open_bag

        self.path = Path(path)
        reader = _open_bag(self.path)
        try:
            topics = {c.topic: c.msgtype for c in reader.connections}
            counts: dict[str, int] = {}
            for c in reader.connections:
                counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        finally:
            reader.close()
        images = sorted(t for t, m in topics.items() if m in IMAGE_TYPES)
        listing = ", ".join(f"{t} ({topics[t].split('/')[-1]}, {counts[t]} messages)" for t in images) or "none"
        if topic is None:
            if len(images) != 1:
                raise FormatError(
                    f"{self.path}: {'several image topics' if images else 'no image topics'}: {listing}"
                    + ("; name one (--topic)" if images else f" (all its topics: {', '.join(sorted(topics)) or 'none'})")
                )
            topic = images[0]
        elif topic not in topics:
            raise FormatError(f"{self.path}: no topic {topic!r}; the bag's image topics: {listing}")
        elif topic not in images:
            raise FormatError(
                f"{self.path}: topic {topic!r} has message type {topics[topic]}, not an image ({', '.join(IMAGE_TYPES)}); "
                f"the bag's image topics: {listing}"
            )
        self.topic, self.msgtype, self.count = topic, topics[topic], counts[topic]
        self.description = f"{self.path} topic {topic}"

    def __len__(self) -> int:
        return self.count

    def inputs(self) -> list[Path]:
        return sorted(p for p in self.path.iterdir() if p.is_file()) if self.path.is_dir() else [self.path]

    def __iter__(self) -> Iterator[tuple[int, str, np.ndarray]]:
        from .rosbag import _open_bag, _stamp_ns

        reader = _open_bag(self.path)
        try:
            wanted = [c for c in reader.connections if c.topic == self.topic]
            previous = None
            for index, (connection, _, raw) in enumerate(reader.messages(connections=wanted)):
                name = f"{self.topic}:{index}"
                try:
                    msg = reader.deserialize(raw, connection.msgtype)
                    stamp = _stamp_ns(msg.header)
                    image = image_message_array(msg, connection.msgtype)
                except MemoryError:
                    raise
                except ImportError:
                    raise
                except Exception as error:  # bytes that do not deserialize, an unknown encoding, …
                    raise FormatError(f"{self.path}: image {name} cannot be decoded ({type(error).__name__}: {error})") from error
                if previous is not None and stamp <= previous[0]:
                    raise FormatError(
                        f"{self.path}: image {name} has header.stamp {stamp} ns, not after {previous[1]}'s {previous[0]} ns; "
                        "stamps must be strictly increasing"
                    )
                previous = (stamp, name)
                yield stamp, name, image
        finally:
            reader.close()
