"""ROS 1 and ROS 2 bags, read and written through the ``rosbags`` package (pure Python, no ROS).

Messages understood (the ROS 2 names; ROS 1 bags use the same types without ``msg/``):

- ``sensor_msgs/msg/Imu``: ``angular_velocity`` [rad/s] and ``linear_acceleration`` [m/s²] in
  the IMU frame ``header.frame_id``; the optional ``orientation`` is not read.
- ``geometry_msgs/msg/PoseStamped``: ``pose`` of the body in ``header.frame_id``.
- ``geometry_msgs/msg/TransformStamped``: ``transform`` — by tf's convention the pose of
  ``child_frame_id`` in ``header.frame_id``, i.e. T_parent_child = T_world_body.
- ``nav_msgs/msg/Odometry``: ``pose.pose`` of ``child_frame_id`` in ``header.frame_id`` (the twist
  is not read).

Every sample is stamped with its ``header.stamp`` (sec, nanosec → integer ns), the time of the
measurement, not with the bag's receive time (which includes transport delays). Quaternions are
ROS's (x, y, z, w) and become (w, x, y, z) here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..progress import progress
from .recording import FormatError, ImuSamples, PoseSamples, Recording, check_quaternions, check_stamps, finite_rows

IMU_TYPE = "sensor_msgs/msg/Imu"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TransformStamped", "nav_msgs/msg/Odometry")


def _rosbags():
    try:
        import rosbags  # noqa: F401
    except ImportError as error:  # pragma: no cover - rosbags is a dependency; a clear message if it was left out
        raise ImportError("reading and writing ROS bags needs the rosbags package: pip install rosbags") from error


def _stamp_ns(header) -> int:
    """header.stamp as integer ns; ValueError for nanoseconds that are not in [0, 10⁹)."""
    nanosec = int(header.stamp.nanosec)
    if not 0 <= nanosec < 10**9:
        raise ValueError(f"header.stamp.nanosec = {nanosec} is not in [0, 10^9)")
    return int(header.stamp.sec) * 10**9 + nanosec


def _pose_of(msg, msgtype: str) -> tuple[list[float], list[float]]:
    """(position, quaternion (w, x, y, z)) of a pose-carrying message."""
    if msgtype.endswith("TransformStamped"):
        t, q = msg.transform.translation, msg.transform.rotation
    elif msgtype.endswith("Odometry"):
        t, q = msg.pose.pose.position, msg.pose.pose.orientation
    else:
        t, q = msg.pose.position, msg.pose.orientation
    return [t.x, t.y, t.z], [q.w, q.x, q.y, q.z]


def _open_bag(path: Path):
    """An open rosbags AnyReader; FileNotFoundError, or FormatError for a bag it cannot open."""
    _rosbags()
    from rosbags.highlevel import AnyReader

    if not path.exists():
        raise FileNotFoundError(f"no such bag: {path}")
    try:
        reader = AnyReader([path], default_typestore=_typestore(2))
        reader.open()
    except MemoryError:
        raise
    except Exception as error:  # AnyReaderError, and on damaged bytes UnicodeDecodeError, KeyError, OSError, …
        raise FormatError(f"{path}: not a readable ROS bag ({type(error).__name__}: {error})") from error
    return reader


def bag_topics(path: str | Path) -> dict[str, str]:
    """topic → message type of every topic in a ROS 1 (.bag) or ROS 2 (folder) bag
    (FormatError for a bag that cannot be opened)."""
    reader = _open_bag(Path(path))
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()


def _pick_topic(topics: dict[str, str], wanted: str | None, types: tuple[str, ...], role: str, path) -> str | None:
    """The topic to read for ``role`` (IMU / poses): the one named, or the only one of a fitting type."""
    listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
    if wanted is not None:
        if wanted not in topics:
            raise FormatError(f"{path}: no topic {wanted!r}; the bag has: {listing}")
        if topics[wanted] not in types:
            raise FormatError(
                f"{path}: topic {wanted!r} has message type {topics[wanted]}, which is not a supported {role} type "
                f"({', '.join(types)})"
            )
        return wanted
    fitting = [t for t, m in topics.items() if m in types]
    if len(fitting) > 1:
        raise FormatError(
            f"{path}: several {role} topics {sorted(fitting)}: name one ({'--imu-topic' if role == 'IMU' else '--pose-topic'})"
        )
    return fitting[0] if fitting else None


def _with_progress(messages, total: int, enabled: bool, label: str):
    """``messages``, reported on stderr as they are decoded when enabled (:func:`torchspline.progress.progress`:
    a tqdm bar on a terminal, a line per tenth in a log)."""
    bar = progress(total, f"reading {label}", unit="msg", enabled=enabled, leave=False, unit_scale=True)
    try:
        for message in messages:
            yield message
            bar.update(1)
    finally:
        bar.close()


def read_bag(path: str | Path, imu_topic: str | None = None, pose_topic: str | None = None, progress: bool = False) -> Recording:
    """IMU samples and poses from a ROS 1 bag (a ``.bag`` file) or a ROS 2 bag (its folder).

    Args:
        path: the bag.
        imu_topic: the ``sensor_msgs/Imu`` topic; by default the bag's only one (none: ``imu=None``).
        pose_topic: a ``PoseStamped``, ``TransformStamped`` or ``Odometry`` topic; by default the
            bag's only one.
        progress: a progress bar over the messages (about 15 µs each: a minute for 4 million).
    Raises:
        FormatError for an unknown topic, a topic of an unsupported message type, a bag with
        several candidate topics and none named, no topic at all, stamps out of order or with
        nanoseconds outside [0, 10⁹), and for a damaged bag: whatever the bag parser (rosbags)
        raises on it — an unreadable index or metadata, a message that does not deserialize —
        becomes a FormatError that names the bag (and the topic and message), with the parser's
        message and its exception as the cause.
    """
    path = Path(path)
    reader = _open_bag(path)
    try:
        return _read_messages(reader, path, imu_topic, pose_topic, progress)
    finally:
        reader.close()


def _read_messages(reader, path: Path, imu_topic: str | None, pose_topic: str | None, progress: bool) -> Recording:
    """The body of :func:`read_bag`, with the bag open."""
    topics = {c.topic: c.msgtype for c in reader.connections}
    imu_name = _pick_topic(topics, imu_topic, (IMU_TYPE,), "IMU", path)
    pose_name = _pick_topic(topics, pose_topic, POSE_TYPES, "pose", path)
    if imu_name is None and pose_name is None:
        listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
        raise FormatError(f"{path}: no topic of a supported type ({IMU_TYPE}, {', '.join(POSE_TYPES)}); the bag has: {listing}")
    stamps: dict[str, list[int]] = {"imu": [], "pose": []}
    values: dict[str, list[list[float]]] = {"imu": [], "pose": []}
    frames = ["", ""]
    wanted = [c for c in reader.connections if c.topic in (imu_name, pose_name)]
    total = sum(c.msgcount for c in wanted)
    messages = iter(_with_progress(reader.messages(connections=wanted), total, progress, path.name))
    while True:
        try:
            item = next(messages, None)
        except MemoryError:
            raise
        except Exception as error:  # a damaged chunk or index: rosbags' ReaderError, KeyError, OSError, …
            raise FormatError(f"{path}: a damaged bag: reading its messages failed ({type(error).__name__}: {error})") from error
        if item is None:
            break
        connection, _, raw = item
        role = "imu" if connection.topic == imu_name else "pose"
        where = f"{path} topic {connection.topic} message {len(stamps[role]) + 1}"  # (numbered as check_stamps does)
        try:
            msg: Any = reader.deserialize(raw, connection.msgtype)
            header = msg.header
            if role == "imu":
                w, a = msg.angular_velocity, msg.linear_acceleration
                row = [float(x) for x in (w.x, w.y, w.z, a.x, a.y, a.z)]
            else:
                p, q = _pose_of(msg, connection.msgtype)
                row = [float(x) for x in p + q]
                frames = [header.frame_id, getattr(msg, "child_frame_id", "")]
        except MemoryError:
            raise
        except Exception as error:  # AnyReaderError (bytes that do not deserialize), UnicodeDecodeError, …
            raise FormatError(f"{where}: cannot be decoded ({type(error).__name__}: {error})") from error
        try:
            stamps[role].append(_stamp_ns(header))
        except ValueError as error:
            raise FormatError(f"{where}: {error}") from None
        values[role].append(row)

    def stream(role: str, topic: str | None, width: int):
        if topic is None:
            return None, None, 0
        s = torch.tensor(stamps[role], dtype=torch.int64)
        # Messages come in receive-time order; header stamps must still increase. Errors count the
        # topic's messages from 1.
        check_stamps(s, f"{path} topic {topic} (header.stamp)", item="message", first=1)
        v = np.array(values[role], dtype=np.float64).reshape(len(values[role]), width)  # (also for no messages)
        if role == "pose":
            check_quaternions(v[:, 3:], f"{path} topic {topic}", item="message", first=1)
        keep = torch.as_tensor(finite_rows(v))
        return s[keep], torch.as_tensor(v)[keep], int((~keep).sum())

    imu = poses = None
    s, v, dropped = stream("imu", imu_name, 6)
    if s is not None:
        imu = ImuSamples(s, v[:, :3], v[:, 3:], dropped=dropped)
    s, v, dropped = stream("pose", pose_name, 7)
    if s is not None:
        poses = PoseSamples(s, v[:, :3], v[:, 3:], dropped=dropped, frame=frames[0], child_frame=frames[1])
    version = "rosbag1" if path.is_file() else "rosbag2"
    return Recording.of(imu, poses, source=str(path), format=version)


def _typestore(version: int):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if version == 1 else Stores.ROS2_HUMBLE)


def write_bag(
    recording: Recording,
    path: str | Path,
    version: int = 2,
    imu_topic: str = "/imu0",
    pose_topic: str = "/pose",
    pose_type: str = "PoseStamped",
    frame: str = "world",
    child_frame: str = "body",
) -> Path:
    """Write a recording as a ROS 1 bag (``version=1``, a file) or a ROS 2 bag (``version=2``, a
    folder, sqlite3 storage): ``sensor_msgs/Imu`` on ``imu_topic`` (orientation marked unknown,
    covariance[0] = −1) and the poses as ``pose_type`` (PoseStamped, TransformStamped or Odometry)
    on ``pose_topic``, each message with header.stamp = bag time = the sample's stamp."""
    _rosbags()
    if version not in (1, 2):
        raise ValueError(f"version must be 1 or 2, got {version}")
    msgtype = next((t for t in POSE_TYPES if t.endswith("/" + pose_type)), None)
    if msgtype is None:
        raise ValueError(f"pose_type must be one of {[t.split('/')[-1] for t in POSE_TYPES]}, got {pose_type!r}")
    store = _typestore(version)
    T = store.types
    Time, Vector3, Quaternion = (
        T["builtin_interfaces/msg/Time"],
        T["geometry_msgs/msg/Vector3"],
        T["geometry_msgs/msg/Quaternion"],
    )

    def header(ns: int, frame_id: str):
        stamp = Time(sec=ns // 10**9, nanosec=ns % 10**9)
        return (
            T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
            if version == 1
            else T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)
        )

    def imu_message(ns, w, a):
        unknown = np.zeros(9)
        unknown[0] = -1.0  # REP 145: orientation not provided
        return T[IMU_TYPE](
            header=header(ns, child_frame),
            orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=unknown,
            angular_velocity=Vector3(x=w[0], y=w[1], z=w[2]),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=Vector3(x=a[0], y=a[1], z=a[2]),
            linear_acceleration_covariance=np.zeros(9),
        )

    def pose_message(ns, p, q):
        h = header(ns, frame)
        rotation = Quaternion(x=q[1], y=q[2], z=q[3], w=q[0])
        if pose_type == "TransformStamped":
            transform = T["geometry_msgs/msg/Transform"](translation=Vector3(x=p[0], y=p[1], z=p[2]), rotation=rotation)
            return T[msgtype](header=h, child_frame_id=child_frame, transform=transform)
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]), orientation=rotation)
        if pose_type == "PoseStamped":
            return T[msgtype](header=h, pose=pose)
        twist = T["geometry_msgs/msg/Twist"](linear=Vector3(x=0.0, y=0.0, z=0.0), angular=Vector3(x=0.0, y=0.0, z=0.0))
        return T[msgtype](
            header=h,
            child_frame_id=child_frame,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
        )

    messages = []  # (stamp, topic, message)
    topics = {}
    if recording.imu is not None:
        imu = recording.imu
        topics[imu_topic] = IMU_TYPE
        for ns, w, a in zip(imu.stamps_ns.tolist(), imu.gyro.tolist(), imu.accel.tolist()):
            messages.append((ns, imu_topic, imu_message(ns, w, a)))
    if recording.poses is not None:
        poses = recording.poses
        if poses.quaternion is None:
            raise ValueError("write_bag writes full poses; this pose stream has positions only")
        topics[pose_topic] = msgtype
        for ns, p, q in zip(poses.stamps_ns.tolist(), poses.position.tolist(), poses.quaternion.tolist()):
            messages.append((ns, pose_topic, pose_message(ns, p, q)))
    messages.sort(key=lambda m: (m[0], m[1] != imu_topic))  # bag time order, the IMU first at equal stamps
    path = Path(path)
    writer: Any
    if version == 1:
        from rosbags.rosbag1 import Writer as Writer1

        writer, serialize = Writer1(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer as Writer2

        writer, serialize = Writer2(path, version=9), store.serialize_cdr
    with writer:
        connections = {topic: writer.add_connection(topic, kind, typestore=store) for topic, kind in topics.items()}
        for ns, topic, msg in messages:
            writer.write(connections[topic], ns, serialize(msg, msg.__msgtype__))
    return path
