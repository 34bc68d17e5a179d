"""torchspline.io.image_source: a folder, a list of files, a EuRoC camera folder and ROS 1 / ROS 2
bags yield the right stamps, names and pixels; raw Image encodings convert to OpenCV's layout; the
errors name what is wrong."""

from __future__ import annotations

import numpy as np
import pytest

import torchspline as ts
from tests import image_data
from torchspline.io.images import image_message_array

cv2 = pytest.importorskip("cv2")
pytestmark = pytest.mark.skipif(not image_data.FRAME.exists(), reason="the shared EuRoC frame is not here")


def _same(got, expected):
    got = list(got)
    assert [(s, n) for s, n, _ in got] == [(s, n) for s, n, _ in expected]
    for (_, name, a), (_, _, b) in zip(got, expected):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), name


def test_a_folder_yields_its_images_in_time_order_stamped_by_their_euroc_names(tmp_path):
    expected = image_data.write_folder(tmp_path)
    (tmp_path / "notes.txt").write_text("not an image")
    source = ts.io.image_source(tmp_path)
    assert len(source) == 5
    got = list(source)
    _same(got, expected)
    kinds = [image.dtype.name + str(image.ndim) for _, _, image in got]
    assert kinds == ["uint82", "uint162", "uint83", "uint82", "uint82"]
    assert got[2][2].shape == (480, 752, 3)


def test_names_that_are_not_stamps_give_the_index_and_stamps_of_different_lengths_sort_numerically(tmp_path):
    image = image_data.frame()[:40, :60]
    for name in ("b.png", "a.png", "c.pgm"):
        cv2.imwrite(str(tmp_path / name), image)
    assert [(s, n) for s, n, _ in ts.io.image_source(tmp_path)] == [(0, "a.png"), (1, "b.png"), (2, "c.pgm")]
    numeric = tmp_path / "numeric"
    numeric.mkdir()
    for stamp in (900, 1000, 10):
        cv2.imwrite(str(numeric / f"{stamp}.png"), image)
    assert [s for s, _, _ in ts.io.image_source(numeric)] == [10, 900, 1000]


def test_a_list_of_files_keeps_its_order_and_must_go_forward_in_time(tmp_path):
    expected = image_data.write_folder(tmp_path)
    files = [tmp_path / name for _, name, _ in expected[:3]]
    _same(ts.io.image_source(files), expected[:3])
    with pytest.raises(ts.io.FormatError, match=r"stamps must be strictly increasing"):
        ts.io.image_source(files[::-1])
    single = ts.io.image_source(str(files[1]))
    assert [(s, n) for s, n, _ in single] == [(expected[1][0], expected[1][1])]


def test_a_euroc_camera_folder_takes_its_stamps_from_data_csv(tmp_path):
    camera = tmp_path / "mav0" / "cam1"
    expected = image_data.write_euroc_camera(camera)
    _same(ts.io.image_source(camera), expected)
    # The sequence folder with the camera named, or its only camera.
    _same(ts.io.image_source(tmp_path, topic="cam1"), expected)
    _same(ts.io.image_source(tmp_path), expected)
    with pytest.raises(ValueError, match=r"no camera 'cam0'.*it has cam1"):
        ts.io.image_source(tmp_path, topic="cam0")
    (camera / "data.csv").write_text("#timestamp [ns],filename\n5,missing.png\n")
    with pytest.raises(ts.io.FormatError, match=r"data.csv:2: the image .*missing.png is not there"):
        ts.io.image_source(camera)


@pytest.mark.parametrize("version", [1, 2])
def test_a_bag_yields_image_and_compressed_image_messages_by_header_stamp(tmp_path, version):
    images = [v for _, v in image_data.variants() if v.dtype == np.uint8 and v.ndim == 2][:3]
    stamps = [image_data.T0 + i * image_data.STEP for i in range(3)]
    bag = image_data.write_image_bag(tmp_path / ("run.bag" if version == 1 else "run"), version, images, stamps)
    for topic in ("/cam0/image_raw", "/cam0/image_raw/compressed"):
        source = ts.io.image_source(bag, topic=topic)
        assert len(source) == 3
        _same(source, [(s, f"{topic}:{i}", image) for i, (s, image) in enumerate(zip(stamps, images))])
    with pytest.raises(ts.io.FormatError, match=r"several image topics.*/cam0/image_raw \(Image, 3 messages\).*--topic"):
        ts.io.image_source(bag)
    with pytest.raises(ts.io.FormatError, match=r"no topic '/cam1/image_raw'; the bag's image topics: /cam0/image_raw \(Image"):
        ts.io.image_source(bag, topic="/cam1/image_raw")
    with pytest.raises(ts.io.FormatError, match=r"'/imu0' has message type sensor_msgs/msg/Imu, not an image"):
        ts.io.image_source(bag, topic="/imu0")


class _Msg:
    def __init__(self, encoding, array, bigendian=False, pad=0):
        self.encoding, self.height, self.width = encoding, array.shape[0], array.shape[1]
        data = array.astype(array.dtype.newbyteorder(">" if bigendian else "<")).tobytes()
        row = len(data) // self.height
        rows = [data[r * row : (r + 1) * row] + b"\0" * pad for r in range(self.height)]
        self.step, self.is_bigendian, self.data = row + pad, int(bigendian), np.frombuffer(b"".join(rows), np.uint8)


def test_raw_encodings_become_opencv_arrays():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (4, 5, 3), dtype=np.uint8)
    assert np.array_equal(image_message_array(_Msg("rgb8", rgb), "sensor_msgs/msg/Image"), rgb[..., ::-1])
    assert np.array_equal(image_message_array(_Msg("bgr8", rgb, pad=3), "sensor_msgs/msg/Image"), rgb)
    rgba = rng.integers(0, 255, (4, 5, 4), dtype=np.uint8)
    bgra = image_message_array(_Msg("rgba8", rgba), "sensor_msgs/msg/Image")
    assert np.array_equal(bgra, rgba[..., [2, 1, 0, 3]])
    mono16 = rng.integers(0, 65535, (4, 5), dtype=np.uint16)
    for bigendian in (False, True):
        got = image_message_array(_Msg("mono16", mono16, bigendian), "sensor_msgs/msg/Image")
        assert got.dtype == np.uint16 and np.array_equal(got, mono16)
    with pytest.raises(ValueError, match=r"encoding 'yuv422' is not supported"):
        image_message_array(_Msg("yuv422", rgb), "sensor_msgs/msg/Image")


def test_errors_name_the_image_or_the_place(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no images in .*empty"):
        (tmp_path / "empty").mkdir()
        ts.io.image_source(tmp_path / "empty")
    broken = tmp_path / "broken"
    broken.mkdir()
    cv2.imwrite(str(broken / "1.png"), image_data.frame()[:20, :20])
    (broken / "2.png").write_bytes(b"\x89PNG not really")
    source = ts.io.image_source(broken)
    with pytest.raises(ts.io.FormatError, match=r"2.png: not a readable image"):
        list(source)
    with pytest.raises(FileNotFoundError, match=r"no such image file: .*nothere.png"):
        ts.io.image_source([broken / "1.png", broken / "nothere.png"])
