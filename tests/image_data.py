"""Image inputs for the image-source and detection tests, made from the shared real EuRoC frame
of the AprilGrid: a folder of EuRoC-named copies (8-bit, 16-bit, colour, shifted, a blank one), a
EuRoC camera folder and ROS 1 / ROS 2 bags with ``sensor_msgs/Image`` and ``CompressedImage``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

DATA = Path("/work/shared/data/euroc_imu_april")
FRAME = DATA / "cam1_1403709395937837056.png"
TARGET = DATA / "target.yaml"
CAMCHAIN = DATA / "camchain-cam1.yaml"  # cam1, 752 × 480
T0 = 1403709395937837056
STEP = 50_000_000  # 20 Hz


def frame() -> np.ndarray:
    """The real frame, (480, 752) uint8."""
    import cv2

    image = cv2.imread(str(FRAME), cv2.IMREAD_UNCHANGED)
    assert image is not None and image.dtype == np.uint8 and image.ndim == 2
    return image


def variants() -> list[tuple[str, np.ndarray]]:
    """(kind, image) of each folder image, in time order: the frame, 16-bit, colour (BGR), the
    frame shifted 3 px right (its corners 3 px further in u), and a blank image (no target)."""
    image = frame()
    shifted = np.zeros_like(image)
    shifted[:, 3:] = image[:, :-3]
    return [
        ("gray8", image),
        ("gray16", image.astype(np.uint16) * 257),
        ("bgr", np.stack([image, image, image], -1)),
        ("shifted", shifted),
        ("blank", np.full_like(image, 128)),
    ]


def write_folder(folder: Path) -> list[tuple[int, str, np.ndarray]]:
    """The variants as ``<stamp>.png`` in ``folder``; returns (stamp, name, image) of each."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i, (_, image) in enumerate(variants()):
        stamp = T0 + i * STEP
        name = f"{stamp}.png"
        assert cv2.imwrite(str(folder / name), image)
        out.append((stamp, name, image))
    return out


def write_euroc_camera(camera: Path) -> list[tuple[int, str, np.ndarray]]:
    """A EuRoC camera folder (``data.csv`` + ``data/``) with the variants under other stamps than
    their names say (data.csv decides)."""
    written = write_folder(camera / "data")
    rows, out = [], []
    for i, (_, name, image) in enumerate(written):
        stamp = 1_000_000_000 + i * STEP
        rows.append(f"{stamp},{name}")
        out.append((stamp, name, image))
    (camera / "data.csv").write_text("#timestamp [ns],filename\n" + "\n".join(rows) + "\n")
    return out


def write_image_bag(path: Path, version: int, images: list[np.ndarray], stamps: list[int]) -> Path:
    """A bag with the mono8 ``images`` as ``sensor_msgs/Image`` on /cam0/image_raw and as PNG
    ``sensor_msgs/CompressedImage`` on /cam0/image_raw/compressed, header.stamp = ``stamps``
    (bag times a few ms later, as a driver's receive time), and one IMU message beside them."""
    import cv2
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if version == 1 else Stores.ROS2_HUMBLE)
    T = store.types

    def header(ns):
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        extra = {"seq": 0} if version == 1 else {}
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id="cam0", **extra)

    if version == 1:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        writer, serialize = Writer(path, version=9), store.serialize_cdr
    with writer:
        raw = writer.add_connection("/cam0/image_raw", "sensor_msgs/msg/Image", typestore=store)
        packed = writer.add_connection("/cam0/image_raw/compressed", "sensor_msgs/msg/CompressedImage", typestore=store)
        imu = writer.add_connection("/imu0", "sensor_msgs/msg/Imu", typestore=store)
        for image, ns in zip(images, stamps):
            h, w = image.shape
            msg = T["sensor_msgs/msg/Image"](
                header=header(ns), height=h, width=w, encoding="mono8", is_bigendian=0, step=w, data=image.reshape(-1).copy()
            )
            writer.write(raw, ns + 3_000_000, serialize(msg, msg.__msgtype__))
            ok, png = cv2.imencode(".png", image)
            assert ok
            msg = T["sensor_msgs/msg/CompressedImage"](header=header(ns), format="mono8; png compressed", data=png.reshape(-1))
            writer.write(packed, ns + 4_000_000, serialize(msg, msg.__msgtype__))
        vec = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        msg = T["sensor_msgs/msg/Imu"](
            header=header(stamps[0]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.zeros(9),
            angular_velocity=vec,
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=vec,
            linear_acceleration_covariance=np.zeros(9),
        )
        writer.write(imu, stamps[0], serialize(msg, msg.__msgtype__))
    return path
