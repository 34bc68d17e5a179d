"""torchspline.io.corners: the corner CSV of target detections.

The oracles: the counts and first values of the shared EuRoC cam1 detections, exact round trips
(the same int64 stamps and float64 pixels back), and the file line that each error must name."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import torchspline as ts
from torchspline.io import FormatError
from torchspline.targets import CalibrationTarget

F64 = torch.float64
SHARED = Path(__file__).resolve().parents[3] / "shared" / "data" / "euroc_imu_april"
GRID = CalibrationTarget.aprilgrid(6, 6, 0.088, 0.3)
HEADER = "timestamp_ns,tag_id,corner,u_px,v_px,x_m,y_m,z_m"


@pytest.fixture(scope="module")
def cam1() -> ts.targets.TargetObservations:
    """The shared cam1 detections, read once (about half a second)."""
    if not SHARED.is_dir():
        pytest.skip(f"the shared EuRoC files are not at {SHARED}")
    return ts.io.read_corners(SHARED / "cam1_corners.csv.gz", ts.io.read_target_yaml(SHARED / "target.yaml"))


def _raises_at(path: Path, line: int, match: str, target: CalibrationTarget = GRID):
    with pytest.raises(FormatError) as error:
        ts.io.read_corners(path, target)
    message = str(error.value)
    assert message.startswith(f"{path}:{line}: "), message
    assert match in message, message


def _row(stamp: int, tag: int, corner: int, u: float, v: float, target: CalibrationTarget = GRID) -> str:
    index = 4 * tag + corner if target.layout == "aprilgrid" else tag
    x, y, z = target.points[index].tolist()
    return f"{stamp},{tag},{corner},{u!r},{v!r},{x:.6f},{y:.6f},{z:.6f}"


def test_shared_cam1_corners(cam1):
    assert len(cam1) == 1416 and cam1.num_corners == 178_764 and cam1.pixels.shape == (1416, 144, 2)
    assert cam1.stamps_ns.dtype == torch.int64 and bool((cam1.stamps_ns.diff() > 0).all())
    # The file's first rows: frame 1404733405732800000, tag 0, corners 0 and 1.
    assert int(cam1.stamps_ns[0]) == 1_404_733_405_732_800_000
    assert cam1.pixels[0, 0].tolist() == [147.4561157227, 347.4590454102]
    assert cam1.pixels[0, 1].tolist() == [182.2534942627, 345.5842590332]
    assert cam1.images is None and cam1.source.endswith("cam1_corners.csv.gz")


@pytest.mark.parametrize("name", ["corners.csv", "corners.csv.gz"])
@pytest.mark.parametrize("images", [False, True])
def test_round_trip_is_exact(cam1, tmp_path, name, images):
    some = cam1.select(torch.arange(0, len(cam1), 40))  # 36 frames: the whole file takes a second to write
    if images:
        from dataclasses import replace

        some = replace(some, images=tuple(f"cam1/{int(s)}.png" for s in some.stamps_ns))
    back = ts.io.read_corners(ts.io.write_corners(tmp_path / name, some), GRID)
    assert torch.equal(back.stamps_ns, some.stamps_ns)
    assert torch.equal(back.seen, some.seen) and torch.equal(back.pixels[back.seen], some.pixels[some.seen])
    assert back.images == some.images


def test_rows_of_a_frame_need_not_be_adjacent_and_comments_count_as_lines(tmp_path):
    rows = [HEADER, _row(20, 3, 1, 10.5, 20.25), "# a comment", _row(10, 0, 0, 1.0, 2.0), "", _row(20, 0, 2, 3.0, 4.0)]
    path = tmp_path / "c.csv"
    path.write_text("\n".join(rows) + "\n")
    obs = ts.io.read_corners(path, GRID)
    assert obs.stamps_ns.tolist() == [10, 20] and obs.num_corners == 3
    assert obs.pixels[1, 13].tolist() == [10.5, 20.25] and obs.pixels[1, 2].tolist() == [3.0, 4.0]
    # A fault after the comment and the blank line is named by its file line (7), not its row (4).
    path.write_text("\n".join(rows + [_row(20, 3, 1, 11.0, 21.0)]) + "\n")
    _raises_at(path, 7, "tag 3, corner 1 of frame 20 ns again (first on line 2)")


def test_checkerboard_corner_file(tmp_path):
    board = CalibrationTarget.checkerboard(3, 4, 0.05, col_spacing=0.04)
    rows = [HEADER + ",image", _row(5, 0, 0, 100.0, 50.0, board) + ",a.png", _row(5, 11, 0, 160.0, 90.0, board) + ",a.png"]
    path = tmp_path / "board.csv"
    path.write_text("\n".join(rows) + "\n")
    obs = ts.io.read_corners(path, board)
    assert obs.pixels.shape == (1, 12, 2) and obs.num_corners == 2 and obs.images == ("a.png",)
    assert obs.pixels[0, 11].tolist() == [160.0, 90.0]
    back = ts.io.read_corners(ts.io.write_corners(tmp_path / "back.csv", obs), board)
    assert torch.equal(back.pixels.nan_to_num(-1.0), obs.pixels.nan_to_num(-1.0)) and back.images == obs.images
    # A checkerboard's corners are numbered by tag_id alone: corner 1 is not one of them.
    path.write_text("\n".join([HEADER, _row(5, 0, 0, 1.0, 2.0, board), "5,1,1,3.0,4.0,0.040000,0.000000,0.000000"]) + "\n")
    _raises_at(path, 3, "tag 1, corner 1 is not a corner of the target, a checkerboard of 3 × 4", board)


def _file(tmp_path: Path, *rows: str, header: str = HEADER) -> Path:
    path = tmp_path / "corners.csv"
    path.write_text("\n".join((header,) + rows) + "\n")
    return path


def test_errors_name_the_line(tmp_path):
    good = _row(10, 0, 0, 1.0, 2.0)
    # A tag beyond the 6 × 6 grid (ids 0–35).
    _raises_at(
        _file(tmp_path, good, "10,36,0,1.0,2.0,0.000000,0.000000,0.000000"), 3, "tag 36, corner 0 is not a corner of the target"
    )
    # Corners of another grid: tags of 0.080 m, not 0.088 m.
    _raises_at(
        _file(tmp_path, good, "10,0,1,1.0,2.0,0.080000,0.000000,0.000000"),
        3,
        "is at [0.08, 0.0, 0.0] m in the file but at [0.088, 0.0, 0.0] m",
    )
    # The same corner twice in one frame.
    _raises_at(
        _file(tmp_path, good, _row(11, 0, 0, 1.0, 2.0), _row(10, 0, 0, 5.0, 6.0)),
        4,
        "tag 0, corner 0 of frame 10 ns again (first on line 2)",
    )
    # A missing column.
    _raises_at(_file(tmp_path, good, header=HEADER.replace(",v_px", "")), 1, "the header lacks the columns ['v_px']")
    # A field that is not a number, a tag id that is not an integer, a short line.
    _raises_at(_file(tmp_path, good, "10,0,1,1.0,abc,0.088000,0.000000,0.000000"), 3, "column 5 (v_px) is not a number: 'abc'")
    _raises_at(
        _file(tmp_path, good, "10,0.5,1,1.0,2.0,0.088000,0.000000,0.000000"), 3, "column 2 (tag_id) must be an integer, got '0.5'"
    )
    _raises_at(_file(tmp_path, good, "10,0,1,1.0"), 3, "expected 8 comma-separated fields")
    _raises_at(_file(tmp_path), 1, "only a header, no corners")


def test_image_names_must_agree_within_a_frame(tmp_path):
    path = _file(tmp_path, _row(10, 0, 0, 1.0, 2.0) + ",a.png", _row(10, 0, 1, 1.0, 2.0) + ",b.png", header=HEADER + ",image")
    _raises_at(path, 3, "image 'b.png' for a frame whose other corners name 'a.png'")
    obs = ts.targets.TargetObservations(GRID, torch.tensor([1]), torch.zeros(1, 144, 2, dtype=F64), images=("a,b.png",))
    with pytest.raises(ValueError, match="a comma"):
        ts.io.write_corners(tmp_path / "x.csv", obs)


def test_corner_index_maps_tags_and_corners():
    index = ts.io.corners.corner_index(GRID, np.array([0, 5, 35, 36, -1]), np.array([3, 1, 2, 0, 0]))
    assert index.tolist() == [3, 21, 142, -1, -1]
