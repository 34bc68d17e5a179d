"""Corner detection over a whole image source, shared by the jobs that take ``--images``
(train.detect_corners, train.calibrate_camera, train.fit_camera_imu): worker processes, the
image-size check against a camchain, the cache of detected corners beside a job's output, and
the command-line options. One image at a time is :func:`torchspline.detection.detect_target`;
the image sources are :func:`torchspline.io.image_source`.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import time
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

import numpy as np
import torch

import torchspline as ts
from torchspline.io.images import BagImages, ImageFiles, ImageSource

from . import cli

# Images a worker process is handed at a time, per worker: enough to keep it busy, few enough that
# decoded bag images (which travel to the workers as arrays) do not pile up in memory.
IMAGES_PER_WORKER = 4


@dataclass
class Detections:
    """What a detection run found: the frames with the target (their image names in ``images``),
    the images without it, the counts and the time."""

    observations: ts.targets.TargetObservations
    images: int
    skipped: list[str]
    seconds: float
    jobs: int = 1

    @property
    def corners(self) -> int:
        return self.observations.num_corners

    def line(self) -> str:
        """The counts, for stdout."""
        per_image = 1e3 * self.seconds / max(self.images, 1)
        return (
            f"{self.images} images, {len(self.observations)} with the target, {len(self.skipped)} without (skipped), "
            f"{self.corners} corners; {per_image:.1f} ms per image"
            + (f" ({self.jobs} workers, their start included)" if self.jobs > 1 else "")
        )


# -- sources ------------------------------------------------------------------------------------
def open_source(images: list[Path], topic: str | None = None, rostopic: str | None = None) -> ImageSource:
    """The images of ``--images``: one path (a folder, a EuRoC camera, a bag, an image) or several
    image files. ``rostopic``: the camchain's topic of the camera, read from a bag when no ``topic``
    is given and the bag has it."""
    if len(images) > 1:
        return ts.io.image_source(images, topic)
    path = Path(images[0])
    if topic is None and rostopic and (path.suffix in (".bag", ".db3", ".mcap") or (path / "metadata.yaml").is_file()):
        if rostopic in ts.io.bag_topics(path.parent if path.suffix in (".db3", ".mcap") else path):
            topic = rostopic
    return ts.io.image_source(path, topic)


def camchain_camera(camchain: Path, name: str | None):
    """The camera ``name`` of a camchain (its only camera when no name is given)."""
    cameras = ts.io.read_camchain(camchain)
    names = [c.name for c in cameras]
    if name is None:
        if len(cameras) != 1:
            raise ValueError(f"{camchain} has the cameras {', '.join(names)}: name one with --camera")
        return cameras[0]
    if name not in names:
        raise ValueError(f"{camchain} has no camera {name!r}; it has {', '.join(names)}")
    return cameras[names.index(name)]


# -- detection ----------------------------------------------------------------------------------
_worker: dict = {}  # a worker process's target and expected size (set by _init_worker)


def _init_worker(target, size, where) -> None:
    # One thread per worker: N workers of torch's and OpenCV's default thread pools would
    # oversubscribe the cores.
    torch.set_num_threads(1)
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # detect_target raises DetectorUnavailable with what to install
        pass
    _worker.update(target=target, size=size, where=where)


def _detect_one(name: str, payload, target, size, where) -> np.ndarray:
    """(N, 2) pixels of one image (a path to read, or the decoded array), after the size check."""
    image = ts.io.read_image(payload) if isinstance(payload, Path) else payload
    if size is not None and (image.shape[1], image.shape[0]) != tuple(size):
        raise ValueError(
            f"{name}: the image is {image.shape[1]} × {image.shape[0]} px but {where} is {size[0]} × {size[1]}: "
            "images of another camera, or the wrong camchain camera"
        )
    from torchspline.detection import detect_target

    return detect_target(image, target, channels="bgr").numpy()  # the sources give OpenCV's order


def _work(task) -> np.ndarray:
    name, payload = task
    return _detect_one(name, payload, _worker["target"], _worker["size"], _worker["where"])


def _tasks(source: ImageSource):
    """(stamp, name, payload): image files go to the workers as paths (read there, in parallel),
    bag images as the arrays decoded here (a bag is one file read in sequence)."""
    if isinstance(source, ImageFiles):
        yield from zip(source.stamps_ns, source.names, source.files)
    else:
        yield from source


def _context():
    """A 'forkserver' context where there is one (a fork of a server that has imported torch
    once), else 'spawn' — never 'fork', which copies the parent's threads' locks."""
    methods = multiprocessing.get_all_start_methods()
    if "forkserver" in methods:
        context = multiprocessing.get_context("forkserver")
        # torch and OpenCV imported once in the server, not in every worker; not this module, which
        # under ``python -m`` is also __main__ (runpy warns of a module imported twice).
        context.set_forkserver_preload(["torchspline.detection", "cv2"])
        return context
    return multiprocessing.get_context("spawn")


def detect(
    source: ImageSource,
    target: ts.targets.CalibrationTarget,
    *,
    jobs: int = 1,
    size: tuple[int, int] | None = None,
    where: str = "the expected size",
    progress: bool = True,
) -> Detections:
    """Detect ``target`` in every image of ``source`` (in order, with ``jobs`` worker processes
    when > 1). ``size``: (width, height) [px] every image must have (``where`` names it in the
    error). Raises ValueError when no image shows the target."""
    tic = time.perf_counter()
    stamps: list[int] = []
    names: list[str] = []
    pixels: list[np.ndarray] = []
    skipped: list[str] = []
    total = 0
    bar = cli.progress(len(source), "detecting", unit="image", enabled=progress, leave=False)

    def take(stamp, name, found):
        nonlocal total
        total += 1
        if np.isfinite(found).all(-1).any():
            stamps.append(stamp), names.append(name), pixels.append(found)
        else:
            skipped.append(name)
        bar.update(1)

    try:
        if jobs <= 1:
            for stamp, name, payload in _tasks(source):
                take(stamp, name, _detect_one(name, payload, target, size, where))
        else:
            # The worker functions live in this module, never __main__, so a spawned worker finds them.
            with _context().Pool(jobs, initializer=_init_worker, initargs=(target, size, where)) as pool:
                tasks = _tasks(source)
                while batch := list(islice(tasks, IMAGES_PER_WORKER * jobs)):
                    for (stamp, name, _), found in zip(batch, pool.imap(_work, [(n, p) for _, n, p in batch])):
                        take(stamp, name, found)
    finally:
        bar.close()
    if not stamps:
        raise ValueError(f"{source.description}: the target was not detected in any of its {total} images")
    observations = ts.targets.TargetObservations(
        target,
        torch.tensor(stamps, dtype=torch.int64),
        torch.from_numpy(np.stack(pixels)),
        images=tuple(names),
        source=source.description,
    )
    return Detections(observations, total, skipped, time.perf_counter() - tic, jobs)


def report(detections: Detections, out: Path, say) -> None:
    """The counts on stdout; the skipped images' names (the first 10) on stderr unless quiet."""
    print(f"{detections.line()}; wrote {out}")
    if detections.skipped:
        more = f" and {len(detections.skipped) - 10} more" if len(detections.skipped) > 10 else ""
        say(f"no target in: {', '.join(detections.skipped[:10])}{more}")


# -- the detection cache of the calibration jobs ----------------------------------------------
def _cache_key(source: ImageSource, images: list[Path], target: Path) -> dict:
    key = {
        "images": [str(Path(p).resolve()) for p in images],
        "topic": source.topic if isinstance(source, BagImages) else None,
        "target": str(Path(target).resolve()),
        "count": len(source),
    }
    if isinstance(source, ImageFiles):  # images added, removed or renamed: detect again
        key["names_sha1"] = hashlib.sha1("\n".join(source.names).encode()).hexdigest()
    return key


def cached_corners(
    images: list[Path],
    target_path: Path,
    out: Path,
    camera: str,
    *,
    topic: str | None = None,
    rostopic: str | None = None,
    size: tuple[int, int] | None = None,
    where: str = "the expected size",
    jobs: int = 1,
    redetect: bool = False,
    progress: bool = True,
    say=lambda *a: None,
) -> Path:
    """The corner file of ``camera``'s ``images``: ``out/corners_<camera>.csv``, reused when it is
    there, newer than the images and the target, and from the same images, topic and target (its
    ``.json`` beside it says which); else (or with ``redetect``) detected and written."""
    cache = out / f"corners_{camera}.csv"
    record = out / f"corners_{camera}.json"
    source = open_source(images, topic, rostopic)
    key = _cache_key(source, images, target_path)
    if not redetect and cache.is_file() and record.is_file():
        try:
            recorded = json.loads(record.read_text())
        except ValueError:
            recorded = None
        newest = max(p.stat().st_mtime for p in [*source.inputs(), Path(target_path)])
        if recorded == key and cache.stat().st_mtime > newest:
            print(
                f"{camera}: reusing the detected corners in {cache} (newer than the images and the target; --redetect to detect again)"
            )
            return cache
    target = ts.io.read_target_yaml(target_path)
    say(f"{camera}: detecting the target in {len(source)} images of {source.description}")
    detections = detect(source, target, jobs=jobs, size=size, where=where, progress=progress)
    out.mkdir(parents=True, exist_ok=True)
    record.unlink(missing_ok=True)  # a run stopped between the two writes must not look complete
    ts.io.write_corners(cache, detections.observations)
    record.write_text(json.dumps(key, indent=2))
    print(f"{camera}: {detections.line()}; wrote {cache}")
    if detections.skipped:
        say(f"{camera}: no target in {', '.join(detections.skipped[:10])}" + (" …" if len(detections.skipped) > 10 else ""))
    return cache


def add_image_options(p, per_camera: bool) -> None:
    """--images, --topic, --redetect and --jobs of a calibration job (``per_camera``: once per
    camera of the camchain, like --corners)."""
    p.add_argument(
        "--images",
        type=cli.existing_path,
        action="append" if per_camera else "store",
        nargs=None if per_camera else "+",
        default=[] if per_camera else None,
        metavar="PATH",
        help=(
            "detect the corners in images instead of reading --corners"
            + (" (once per camera, in the camchain's order)" if per_camera else "")
            + ": a folder, image files, a EuRoC camera folder (mav0/cam0) or a bag (see python -m train.detect_corners). "
            "The corners are cached as OUT/corners_<camera>.csv and reused while that file is newer than the images "
            "and the target (and from the same images); --redetect detects again"
        ),
    )
    p.add_argument(
        "--topic",
        action="append" if per_camera else "store",
        default=[] if per_camera else None,
        metavar="TOPIC",
        help="the image topic of a bag"
        + (" (once per --images, in order)" if per_camera else "")
        + "; default: the camchain's rostopic if the bag has it, else the bag's only image topic",
    )
    p.add_argument("--redetect", action="store_true", help="detect the corners again even where the cache is up to date")
    p.add_argument("--jobs", type=cli.positive_int, default=1, help="worker processes for the detection")
