"""Detect a calibration target's corners in camera images and write them as a corner file.

    python -m train.detect_corners --images mav0/cam0 --target target.yaml --out cam0_corners.csv
    python -m train.detect_corners --images run.bag --topic /cam0/image_raw --target target.yaml \\
        --out cam0_corners.csv --jobs 4 --camchain camchain.yaml --camera cam0

--images: a folder of images (sorted by name; EuRoC's ``<stamp ns>.png`` names give the stamps,
else the index), image files, a EuRoC camera folder (``mav0/cam0``: stamps from data.csv), a ROS 1
bag or a ROS 2 bag folder (``sensor_msgs/Image`` or ``CompressedImage`` on --topic: the bag's only
image topic, or the camchain camera's rostopic, by default); see
:func:`torchspline.io.image_source`. Every image goes to
:func:`torchspline.detection.detect_target` (OpenCV: ``pip install 'torchspline[vision]'``);
images without the target are skipped and counted. Writes the corner file of
:mod:`torchspline.io.corners` with the ``image`` column (``.gz`` compresses); ``--jobs N`` detects
in N worker processes, with the same result as one. With --camchain, an image whose size is not
the camera's resolution is an error (corners of another camera would calibrate the wrong one).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torchspline as ts

from . import cli
from .corner_detection import Detections, camchain_camera, detect, open_source, report


# -- the command line ---------------------------------------------------------------------------
def parse_args(argv=None):
    p = cli.parser("train.detect_corners", __doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--images", type=cli.existing_path, nargs="+", required=True, metavar="PATH", help="the images (see below)")
    p.add_argument("--target", type=cli.existing_path, required=True, help="the target, Kalibr's target.yaml")
    p.add_argument("--out", type=Path, required=True, help="the corner file to write (.csv, or .csv.gz compressed)")
    p.add_argument(
        "--topic",
        default=None,
        help="the image topic of a bag (default: the camchain camera's rostopic if the bag has it, else its only image topic)",
    )
    p.add_argument("--jobs", type=cli.positive_int, default=1, help="worker processes for the detection")
    p.add_argument("--camchain", type=cli.existing_path, default=None, help="Kalibr's camchain: check the images' size")
    p.add_argument("--camera", default=None, help="the camchain's camera (default: its only one)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    cli.add_debug(p)
    args = p.parse_args(argv)
    if args.camera is not None and args.camchain is None:
        p.error("--camera names a camera of --camchain: give --camchain too")
    return args


def main(argv=None) -> Detections:
    args = parse_args(argv)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    target = ts.io.read_target_yaml(args.target)
    size, where, rostopic = None, "", None
    if args.camchain is not None:
        camera = camchain_camera(args.camchain, args.camera)
        size, where, rostopic = camera.resolution, f"{camera.name}'s resolution in {args.camchain}", camera.rostopic
    source = open_source(args.images, args.topic, rostopic)
    say(f"detecting {target.layout} {target.rows} × {target.cols} in {len(source)} images of {source.description}")
    detections = detect(source, target, jobs=args.jobs, size=size, where=where, progress=not args.quiet)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    ts.io.write_corners(args.out, detections.observations)
    report(detections, args.out, say)
    return detections


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "train.detect_corners"))
