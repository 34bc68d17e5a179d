"""torchspline.io: EuRoC, TUM, ROS 1 / ROS 2 bags and BROAD read into one Recording.

The oracles are the files' own text (values written by hand in each format's layout), exact round
trips (write, read back: the same int64 stamps and the same float64 bits), and the errors a
broken file must give."""

from __future__ import annotations

import gzip
import re

import numpy as np
import pytest
import torch

import torchspline as ts
from train.broad import DEFAULT_DATA

EPOCH = 1_403_636_579_763_555_584  # a EuRoC stamp (MH_01_easy), beyond float64's integer range


@pytest.fixture(scope="module")
def excerpt() -> ts.io.Recording:
    """The first second of the bundled BROAD excerpt (286 IMU samples, a few mocap dropouts)."""
    return ts.io.load(DEFAULT_DATA).window(None, 1.0)


def _same(a: ts.io.Recording, b: ts.io.Recording):
    for stream, fields in (("imu", ("gyro", "accel")), ("poses", ("position", "quaternion"))):
        x, y = getattr(a, stream), getattr(b, stream)
        assert (x is None) == (y is None)
        if x is None:
            continue
        assert torch.equal(x.stamps_ns, y.stamps_ns), stream
        for f in fields:
            assert torch.equal(getattr(x, f), getattr(y, f)), (stream, f)


def test_broad_reader_keeps_each_streams_finite_rows(excerpt):
    raw = np.genfromtxt(DEFAULT_DATA, delimiter=",", skip_header=1)
    full = ts.io.load(DEFAULT_DATA)
    assert ts.io.detect_format(DEFAULT_DATA) == "broad" and full.format == "broad"
    mocap_ok = np.isfinite(raw[:, 10:17]).all(1)
    assert len(full.imu) == len(raw) == 8571 and len(full.poses) == int(mocap_ok.sum()) == 8571 - 33
    assert full.poses.dropped == 33 and full.imu.dropped == 0
    np.testing.assert_array_equal(full.poses.quaternion.numpy(), raw[mocap_ok][:, 10:14])
    # t = 0 at the first row; the times are the file's to the nanosecond.
    assert full.origin_ns == 36_802_500_000
    np.testing.assert_allclose(full.imu_times.numpy(), raw[:, 0] - raw[0, 0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("target", ["euroc", "tum", "rosbag1", "rosbag2"])
def test_round_trip_is_exact(excerpt, tmp_path, target):
    """Written and read back: the same stamps and the same float64 values, bit for bit."""
    rec = excerpt
    if target == "euroc":
        path = tmp_path / "seq"
        ts.io.write_euroc(rec, path)
    elif target == "tum":
        path = ts.io.write_tum(tmp_path / "poses.txt", rec.poses)
        rec = ts.io.Recording.of(None, rec.poses)
    else:
        path = ts.io.write_bag(rec, tmp_path / ("run.bag" if target == "rosbag1" else "run"), version=int(target[-1]))
    assert ts.io.detect_format(path) == target
    back = ts.io.load(path)
    assert back.format == target
    _same(back, rec)
    assert torch.equal(back.pose_times, rec.pose_times - rec.pose_times[0] + (back.pose_times[0] if rec.imu is None else 0))


@pytest.mark.parametrize("pose_type", ["PoseStamped", "TransformStamped", "Odometry"])
def test_bag_pose_types(excerpt, tmp_path, pose_type):
    path = ts.io.write_bag(excerpt, tmp_path / "b", version=2, pose_type=pose_type, pose_topic="/body")
    assert ts.io.bag_topics(path)["/body"].endswith(pose_type)
    back = ts.io.read_bag(path, pose_topic="/body", progress=pose_type == "Odometry")  # a tqdm bar: the same data
    _same(back, excerpt)
    assert back.poses.frame == "world" and back.poses.child_frame == ("" if pose_type == "PoseStamped" else "body")


def test_large_stamps_keep_every_nanosecond(tmp_path):
    """Epoch stamps (1.4e18 ns) are not representable in float64 (spacing 256 ns): they stay int64,
    and the times since the first stamp are the differences rounded once."""
    offsets = torch.tensor([0, 1, 3_500_001, 7_000_003, 10_500_000], dtype=torch.int64)
    stamps = EPOCH + offsets
    imu = ts.io.ImuSamples(stamps, torch.zeros(5, 3), torch.ones(5, 3))
    rec = ts.io.Recording.of(imu, None)
    ts.io.write_euroc(rec, tmp_path / "seq")
    back = ts.io.read_euroc(tmp_path / "seq")
    assert back.imu.stamps_ns.tolist() == stamps.tolist()
    assert back.imu_times.tolist() == [o / 1e9 for o in offsets.tolist()]
    assert int(float(EPOCH + 1)) != EPOCH + 1  # what reading the stamps as floats would lose


def test_euroc_layout_as_the_dataset_writes_it(tmp_path):
    """Headers with spaces and units, ground truth with velocity and bias columns, a NaN row."""
    mav0 = tmp_path / "MH_01" / "mav0"
    (mav0 / "imu0").mkdir(parents=True)
    (mav0 / "state_groundtruth_estimate0").mkdir()
    (mav0 / "imu0" / "data.csv").write_text(
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
        "1403636579758555392,-0.099134701513277898,0.14730578886832138,0.02722713633111154,8.1476917083333333,-0.37592158333333331,-2.4026292499999999\n"
        "1403636579763555584,-0.099134701513277898,0.14032447186034408,0.029321531433504733,8.033280791666666,-0.40861041666666664,-2.4026292499999999\n"
        "1403636579768555520,nan,0.13404128655316549,0.03211405823669005,7.8861066666666662,-0.42495483333333334,-2.3535934166666663\n"
    )
    (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text(
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], "
        "v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
        "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n"
        "1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,-0.082152,-0.027876,0.033207,0.800006,"
        "-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593\n"
        "1403636580843555328,4.688177,-1.786770,0.787350,0.534640,-0.152990,-0.826976,-0.082863,-0.029272,0.033992,0.804771,"
        "-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593\n"
    )
    assert ts.io.detect_format(tmp_path / "MH_01") == "euroc" and ts.io.detect_format(mav0) == "euroc"
    rec = ts.io.load(tmp_path / "MH_01")
    assert rec.imu.stamps_ns.tolist() == [1403636579758555392, 1403636579763555584]
    assert rec.imu.dropped == 1
    assert rec.imu.accel[1].tolist() == [8.033280791666666, -0.40861041666666664, -2.4026292499999999]
    assert rec.poses.position[1].tolist() == [4.688177, -1.786770, 0.787350]
    assert rec.poses.quaternion[0].tolist() == [0.534108, -0.153029, -0.827383, -0.082152]  # q_RS (w, x, y, z) as given
    assert rec.origin_ns == 1403636579758555392 and float(rec.pose_times[0]) == 1.080000256


def test_euroc_pose_sensors(excerpt, tmp_path):
    """vicon0 is taken when there is no ground-truth estimate; leica0 (a laser tracker) has positions only."""
    ts.io.write_euroc(excerpt, tmp_path, pose_sensor="vicon0")
    assert ts.io.read_euroc(tmp_path).poses.stamps_ns.tolist() == excerpt.poses.stamps_ns.tolist()
    leica = tmp_path / "mav0" / "leica0"
    leica.mkdir()
    (leica / "data.csv").write_text("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m]\n10,1.0,2.0,3.0\n20,1.5,2.0,3.0\n")
    tracked = ts.io.read_euroc(tmp_path, pose_sensor="leica0")
    assert tracked.poses.quaternion is None and tracked.poses.position.tolist() == [[1.0, 2.0, 3.0], [1.5, 2.0, 3.0]]
    with pytest.raises(ValueError, match="positions only"):
        tracked.poses.rotations()
    with pytest.raises(FileNotFoundError, match=r"no pose sensor 'vicon1'.*\['imu0', 'leica0', 'vicon0'\]"):
        ts.io.read_euroc(tmp_path, pose_sensor="vicon1")


def test_tum_stamps_are_parsed_exactly(tmp_path):
    assert ts.io.tum.decimal_seconds_to_ns("1403636579.763555527") == 1403636579763555527
    assert ts.io.tum.decimal_seconds_to_ns("12.5") == 12_500_000_000
    assert ts.io.tum.decimal_seconds_to_ns("0.0000000015") == 2  # 1.5 ns rounds half up
    assert ts.io.tum.decimal_seconds_to_ns("1.2e3") == 1_200_000_000_000
    assert ts.io.tum.ns_to_decimal_seconds(1403636579763555527) == "1403636579.763555527"
    path = tmp_path / "t.txt"
    path.write_text(
        "# a comment\n\n1403636579.763555527 1 2 3 0 0 0 1\n1403636579.813555527 1 2 4 0 0 0.7071067811865476 0.7071067811865476\n"
    )
    rec = ts.io.read_tum(path)
    assert rec.poses.stamps_ns.tolist() == [1403636579763555527, 1403636579813555527]
    assert rec.pose_times.tolist() == [0.0, 0.05]
    assert rec.poses.quaternion[1].tolist() == [0.7071067811865476, 0.0, 0.0, 0.7071067811865476]  # (w, x, y, z)
    R = rec.poses.rotations()[1]
    assert torch.allclose(R @ torch.tensor([1.0, 0, 0], dtype=R.dtype), torch.tensor([0, 1.0, 0], dtype=R.dtype), atol=1e-15)


def test_evo_reads_what_write_tum_writes(excerpt, tmp_path):
    from evo.tools import file_interface

    path = ts.io.write_tum(tmp_path / "t.txt", excerpt.poses.matrices(), excerpt.poses.stamps_ns)
    traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_array_equal(traj.positions_xyz, excerpt.poses.position.numpy())
    # evo keeps the timestamps as float64 seconds: equal to ours to its own resolution.
    np.testing.assert_allclose(traj.timestamps, excerpt.poses.stamps_ns.numpy() / 1e9, rtol=0, atol=1e-6)
    q = excerpt.poses.quaternion / excerpt.poses.quaternion.norm(dim=-1, keepdim=True)
    np.testing.assert_allclose(np.abs((traj.orientations_quat_wxyz * q.numpy()).sum(1)), 1.0, atol=1e-12)


# ---------------------------------------------------------------- broken files


def _raises_at(path, line: int, message: str):
    """pytest.raises for a FormatError that starts ``PATH:LINE: `` (the file line an editor shows)
    followed by ``message`` (a regex)."""
    return pytest.raises(ts.io.FormatError, match=rf"^{re.escape(str(path))}:{line}: {message}")


def test_missing_columns(tmp_path):
    seq = tmp_path / "mav0" / "imu0"
    seq.mkdir(parents=True)
    (seq / "data.csv").write_text(
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2]\n1,0,0,0,0,0\n"
    )
    with _raises_at(seq / "data.csv", 1, r"the header lacks the columns \['a_RS_S_z'\]"):
        ts.io.load(tmp_path)
    bad = tmp_path / "broad.csv"
    bad.write_text("t_s,gyr_x_rad_s\n0,1\n")
    with _raises_at(bad, 1, r"the header lacks the BROAD columns \['gyr_y_rad_s', .*\] \(it has \['t_s', 'gyr_x_rad_s'\]\)"):
        ts.io.load(bad)
    tum = tmp_path / "short.txt"
    tum.write_text("1.0 1 2 3 0 0 0 1\n2.0 1 2 3 0 0 1\n")
    with pytest.raises(ts.io.FormatError, match=r"short.txt:2: a TUM line has 8 fields.*this one 7"):
        ts.io.read_tum(tum)


def test_stamps_out_of_order(tmp_path):
    seq = tmp_path / "mav0" / "imu0"
    seq.mkdir(parents=True)
    header = "#timestamp [ns],w_RS_S_x,w_RS_S_y,w_RS_S_z,a_RS_S_x,a_RS_S_y,a_RS_S_z\n"
    (seq / "data.csv").write_text(header + "100,0,0,0,0,0,9\n200,0,0,0,0,0,9\n200,0,0,0,0,0,9\n")
    # File lines as an editor numbers them: the header is line 1.
    with _raises_at(
        seq / "data.csv", 4, "duplicate stamp at lines 3 and 4: 200 ns then 200 ns; stamps must be strictly increasing"
    ):
        ts.io.load(tmp_path)
    (seq / "data.csv").write_text(header + "100,0,0,0,0,0,9\n300,0,0,0,0,0,9\n200,0,0,0,0,0,9\n")
    with _raises_at(seq / "data.csv", 4, "stamps go back in time at lines 3 and 4: 300 ns then 200 ns"):
        ts.io.load(tmp_path)
    (seq / "data.csv").write_text(header + "1.5e9,0,0,0,0,0,9\n")
    with _raises_at(seq / "data.csv", 2, "the timestamp '1.5e9' is not an integer; EuRoC stamps are integer nanoseconds"):
        ts.io.load(tmp_path)
    tum = tmp_path / "t.txt"
    tum.write_text("2.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n")
    with _raises_at(tum, 2, "stamps go back in time at lines 1 and 2: 2000000000 ns then 1000000000 ns"):
        ts.io.read_tum(tum)


BROAD_HEADER = "t_s,gyr_x_rad_s,gyr_y_rad_s,gyr_z_rad_s,acc_x_m_s2,acc_y_m_s2,acc_z_m_s2,q_w,q_x,q_y,q_z,p_x_m,p_y_m,p_z_m,mag_x,mag_y,mag_z,movement"


def _broad_row(t, gyro_y="0", quaternion="1,0,0,0") -> str:
    return f"{t},0,{gyro_y},0,0,0,9.81,{quaternion},1,2,3,0,0,0,1"


# (what is broken, the file's lines, the line to name, the message after "PATH:LINE: ")
BROKEN_BROAD = [
    (
        "a short line",
        [BROAD_HEADER, _broad_row(0.0), _broad_row(0.0035), "1.0,2,3", _broad_row(0.007)],
        4,
        r"expected 18 comma-separated fields \(the header's\), found 3: '1\.0,2,3'",
    ),
    (
        "a text field",
        [BROAD_HEADER, _broad_row(0.0), _broad_row(0.0035), _broad_row(0.007, gyro_y="abc")],
        4,
        r"column 3 \(gyr_y_rad_s\) is not a number: 'abc'",
    ),
    (
        "an empty field",
        [BROAD_HEADER, _broad_row(0.0), _broad_row(0.0035, gyro_y="")],
        3,
        r"column 3 \(gyr_y_rad_s\) is not a number: ''",
    ),
    (
        "every row short",
        [BROAD_HEADER, _broad_row(0.0)[:-2], _broad_row(0.0035)[:-2]],
        2,
        "expected 18 comma-separated fields.*found 17",
    ),
    ("an empty file", [], 1, "the file is empty; a BROAD CSV starts with the header 't_s,gyr_x_rad_s,"),
    ("a header only", [BROAD_HEADER], 1, "only a header, no data rows"),
    # Comment and blank lines count: the numbers are those an editor shows.
    (
        "a NaN time",
        [BROAD_HEADER, _broad_row(0.0), "# a comment", "", _broad_row("nan"), _broad_row(0.007)],
        5,
        "the time t_s is nan; times must be finite",
    ),
    (
        "times going back",
        [BROAD_HEADER, _broad_row(0.0), "", _broad_row(0.007), "# a comment", _broad_row(0.0035)],
        6,
        r"times go back at lines 4 and 6 \(0\.007 s then 0\.0035 s\); times must be strictly increasing",
    ),
    (
        "a repeated time",
        [BROAD_HEADER, _broad_row(0.0), _broad_row(0.0)],
        3,
        r"duplicate times at lines 2 and 3 \(0\.0 s then 0\.0 s\)",
    ),
    (
        "a zero quaternion",
        [BROAD_HEADER, _broad_row(0.0, quaternion="nan,nan,nan,nan"), _broad_row(0.0035, quaternion="0,0,0,0")],
        3,
        r"the quaternion is zero \(not a rotation\)",
    ),
    # int64 nanoseconds end at ±9.2e9 s: 1e10 s would overflow to the stamp -9223372036854775808.
    (
        "a time beyond int64 ns",
        [BROAD_HEADER, _broad_row(0.0), _broad_row(1e10)],
        3,
        r"the time t_s = 10000000000\.0 s is out of range: stamps are int64 nanoseconds, which hold \|t\| < 2\^63 ns",
    ),
    ("a time far below", [BROAD_HEADER, _broad_row(-1e300), _broad_row(0.0)], 2, r"the time t_s = -1e\+300 s is out of range"),
]


@pytest.mark.parametrize("suffix", [".csv", ".csv.gz"])
@pytest.mark.parametrize("broken", BROKEN_BROAD, ids=[b[0] for b in BROKEN_BROAD])
def test_broken_broad_files_name_the_line(tmp_path, broken, suffix):
    _, lines, line, message = broken
    path = tmp_path / ("data" + suffix)
    text = "".join(f"{x}\n" for x in lines)
    if suffix.endswith(".gz"):
        with gzip.open(path, "wt") as f:
            f.write(text)
    else:
        path.write_text(text)
    with _raises_at(path, line, message):
        ts.io.read_broad(path)
    if broken[0] != "a zero quaternion":  # the table reader of train/broad.py: the same errors
        with _raises_at(path, line, message):
            ts.io.broad.read_broad_table(path)


def test_broken_euroc_files_name_the_line(tmp_path):
    """The file line of the offending row, though comment and blank lines are skipped and NaN rows dropped."""
    imu = tmp_path / "mav0" / "imu0" / "data.csv"
    imu.parent.mkdir(parents=True)
    header = "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
    cases = [
        (
            "100,0,0,0,0,0,9\n# paused\n\n150,nan,0,0,0,0,9\n300,0,0,0,0,0,9\n200,0,0,0,0,0,9\n",
            7,
            "stamps go back in time at lines 6 and 7: 300 ns then 200 ns",
        ),
        ("100,0,0,0,0,0,9\n200,0,x,0,0,0,9\n", 3, r"column 3 \(w_RS_S_y\) is not a number: 'x'"),
        ("100,0,0,0,0,0,9\n\n200,0,0\n", 4, r"expected 7 comma-separated fields \(the header's\), found 3: '200,0,0'"),
        ("100,0,0,0,0,0,9\n# a comment\n200.5,0,0,0,0,0,9\n", 4, "the timestamp '200.5' is not an integer"),
        ("", 1, "only a header, no data rows"),
    ]
    for rows, line, message in cases:
        imu.write_text(header + rows)
        with _raises_at(imu, line, message):
            ts.io.read_euroc(tmp_path)
    imu.write_text(header + "100,0,0,0,0,0,9\n")
    truth = tmp_path / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    truth.parent.mkdir()
    truth.write_text(ts.io.euroc.POSE_HEADER + "\n10,1,2,3,nan,nan,nan,nan\n20,1,2,3,0,0,0,0\n")
    with _raises_at(truth, 3, r"the quaternion is zero \(not a rotation\)"):
        ts.io.read_euroc(tmp_path)


def test_broken_tum_files_name_the_line(tmp_path):
    path = tmp_path / "poses.txt"
    cases = [
        (
            "# timestamp tx ty tz qx qy qz qw\n\n2.0 0 0 0 0 0 0 1\n3.0 nan 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n",
            5,
            "stamps go back in time at lines 4 and 5: 3000000000 ns then 1000000000 ns",
        ),
        ("1.0 0 0 0 0 0 0 1\n# again\n1.0 0 0 0 0 0 0 1\n", 3, "duplicate stamp at lines 1 and 3"),
        ("1.0 1 2 3 0 0 0 1\n2.0 1 two 3 0 0 0 1\n", 2, r"column 3 \(ty\) is not a number: 'two'"),
        ("1.0 1 2 3 0 0 0 1\n\nnan 1 2 3 0 0 0 1\n", 3, "the timestamp 'nan' is not a finite number of seconds"),
        ("# c\n1.0 1 2 3 0 0 0 1\n2.0 nan 2 3 0 0 0 1\n3.0 1 2 3 0 0 0 0\n", 4, r"the quaternion is zero \(not a rotation\)"),
    ]
    for text, line, message in cases:
        path.write_text(text)
        with _raises_at(path, line, message):
            ts.io.read_tum(path)


def test_streams_in_memory_count_rows_from_0():
    """Without a file there are no lines: a stream built in memory names the index into its tensors."""
    with pytest.raises(ts.io.FormatError, match=r"^IMU stream: duplicate stamp at rows 1 and 2: 20 ns then 20 ns"):
        ts.io.ImuSamples(torch.tensor([10, 20, 20]), torch.zeros(3, 3), torch.zeros(3, 3))
    quaternion = torch.tensor([[1.0, 0, 0, 0], [0, 0, 0, 0]])
    with pytest.raises(ts.io.FormatError, match=r"^pose stream: the quaternion of row 1 is zero"):
        ts.io.PoseSamples(torch.tensor([10, 20]), torch.zeros(2, 3), quaternion)


def _bag_with(tmp_path, topics: dict[str, str], stamps=(10, 20, 30), bag_time_offset=0):
    """A ROS 2 bag with one message per stamp on each topic (std_msgs/String or sensor_msgs/Imu),
    header stamps ``stamps``, bag (receive) times shifted by ``bag_time_offset``."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    path = tmp_path / "custom"
    with Writer(path, version=9) as writer:
        for topic, msgtype in topics.items():
            conn = writer.add_connection(topic, msgtype, typestore=store)
            for i, ns in enumerate(stamps):
                if msgtype == "std_msgs/msg/String":
                    msg = T[msgtype](data="hello")
                else:
                    v = T["geometry_msgs/msg/Vector3"](x=float(i), y=0.0, z=9.81)
                    msg = T[msgtype](
                        header=T["std_msgs/msg/Header"](
                            stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id="imu"
                        ),
                        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                        orientation_covariance=np.zeros(9),
                        angular_velocity=v,
                        angular_velocity_covariance=np.zeros(9),
                        linear_acceleration=v,
                        linear_acceleration_covariance=np.zeros(9),
                    )
                writer.write(conn, 10**9 + i * 1000 + bag_time_offset, store.serialize_cdr(msg, msgtype))
    return path


def test_bag_topics_and_message_types(tmp_path):
    bag = _bag_with(tmp_path, {"/chatter": "std_msgs/msg/String"})
    with pytest.raises(ts.io.FormatError, match=r"no topic of a supported type.*/chatter \(std_msgs/msg/String\)"):
        ts.io.read_bag(bag)
    with pytest.raises(
        ts.io.FormatError, match=r"topic '/chatter' has message type std_msgs/msg/String, which is not a supported pose type"
    ):
        ts.io.read_bag(bag, pose_topic="/chatter")
    with pytest.raises(ts.io.FormatError, match=r"no topic '/imu'; the bag has: /chatter"):
        ts.io.read_bag(bag, imu_topic="/imu")


def test_bag_stamps_come_from_the_header(tmp_path):
    """Header stamps (the measurement time), not the bag's receive times; several IMU topics need a name."""
    bag = _bag_with(
        tmp_path, {"/imu_a": "sensor_msgs/msg/Imu", "/imu_b": "sensor_msgs/msg/Imu"}, stamps=(5, 1_000_000_007, 2_000_000_009)
    )
    with pytest.raises(ts.io.FormatError, match=r"several IMU topics \['/imu_a', '/imu_b'\]: name one \(--imu-topic\)"):
        ts.io.read_bag(bag)
    rec = ts.io.read_bag(bag, imu_topic="/imu_b")
    assert rec.imu.stamps_ns.tolist() == [5, 1_000_000_007, 2_000_000_009] and rec.poses is None
    assert rec.imu.gyro[:, 0].tolist() == [0.0, 1.0, 2.0]
    bag2 = _bag_with(tmp_path / "x", {"/imu": "sensor_msgs/msg/Imu"}, stamps=(30, 20, 40))
    # A bag counts the topic's messages from 1.
    with pytest.raises(
        ts.io.FormatError, match=r"topic /imu \(header.stamp\): stamps go back in time at messages 1 and 2: 30 ns then 20 ns"
    ):
        ts.io.read_bag(bag2)


def test_bag_errors_count_the_topics_messages_from_1(excerpt, tmp_path):
    poses = excerpt.poses.select(slice(0, 4))
    quaternion = poses.quaternion.clone()
    quaternion[2] = 0.0
    object.__setattr__(poses, "quaternion", quaternion)  # past PoseSamples' own check: as a broken bag has it
    bag = ts.io.write_bag(ts.io.Recording.of(None, poses), tmp_path / "zero", version=2, pose_topic="/body")
    with pytest.raises(ts.io.FormatError, match=r"^.*zero topic /body: the quaternion of message 3 is zero \(not a rotation\)"):
        ts.io.read_bag(bag)


def test_not_a_bag_and_unknown_formats(tmp_path):
    fake = tmp_path / "fake.bag"
    fake.write_bytes(b"not a bag at all")
    with pytest.raises(ts.io.FormatError, match="not a readable ROS bag"):
        ts.io.load(fake)
    odd = tmp_path / "odd.txt"
    odd.write_text("hello world\n")
    with pytest.raises(ts.io.FormatError, match="cannot tell its format"):
        ts.io.load(odd)
    with pytest.raises(FileNotFoundError):
        ts.io.load(tmp_path / "missing")
    with pytest.raises(ValueError, match="unknown format 'csv'"):
        ts.io.load(odd, format="csv")


def test_detection_of_tum_files_with_a_header_and_gzip(excerpt, tmp_path):
    text = ts.io.write_tum(tmp_path / "t.txt", excerpt.poses).read_text()
    named = tmp_path / "with_header.txt"
    named.write_text("#timestamp tx ty tz qx qy qz qw\n" + text)
    assert ts.io.detect_format(named) == "tum"
    packed = tmp_path / "t.txt.gz"
    with gzip.open(packed, "wt") as f:
        f.write(text)
    assert ts.io.detect_format(packed) == "tum"


def test_window_and_trim(excerpt):
    w = excerpt.window(0.2, 0.3)
    assert float(w.imu_times[0]) >= 0.2 and float(w.imu_times[-1]) < 0.5 and w.origin_ns == excerpt.origin_ns
    shifted = w.with_origin()
    assert float(shifted.imu_times[0]) == 0.0
    with pytest.raises(ValueError, match="no samples in the window"):
        excerpt.window(100.0, 1.0)
    poses = excerpt.poses.select(slice(10, -10))
    trimmed = excerpt.with_poses(poses).trim_to_poses()
    assert int(trimmed.imu.stamps_ns[0]) == int(poses.stamps_ns[0]) and int(trimmed.imu.stamps_ns[-1]) == int(poses.stamps_ns[-1])


# ---- every malformed file is a FormatError -------------------------------------------------------
def _euroc_imu(root, data: bytes):
    imu = root / "mav0" / "imu0" / "data.csv"
    imu.parent.mkdir(parents=True, exist_ok=True)
    imu.write_bytes(data)
    return imu


def test_stamps_beyond_int64_name_the_line(tmp_path):
    """EuRoC integer stamps and TUM decimal seconds that do not fit int64 nanoseconds."""
    header = ts.io.euroc.IMU_HEADER + "\n"
    for stamp, line in (("99999999999999999999", 3), ("-9223372036854775809", 3)):
        imu = _euroc_imu(tmp_path / stamp, (header + f"1,0,0,0,0,0,9.8\n{stamp},0,0,0,0,0,9.8\n").encode())
        with _raises_at(imu, line, rf"the timestamp {stamp} ns is out of range: stamps are int64 nanoseconds"):
            ts.io.read_euroc(tmp_path / stamp)
    edge = _euroc_imu(tmp_path / "edge", (header + "1,0,0,0,0,0,9.8\n9223372036854775807,0,0,0,0,0,9.8\n").encode())
    assert int(ts.io.read_euroc(edge.parents[2]).imu.stamps_ns[-1]) == 2**63 - 1  # the largest int64 is fine
    tum = tmp_path / "t.txt"
    for stamp in ("1e10", "99999999999", "-99999999999.5", "1e300"):
        tum.write_text(f"0 0 0 0 0 0 0 1\n{stamp} 0 0 0 0 0 0 1\n")
        if stamp.startswith("-"):
            tum.write_text(f"{stamp} 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n")
        with _raises_at(tum, 1 if stamp.startswith("-") else 2, rf"the timestamp {re.escape(stamp)} s is out of range"):
            ts.io.read_tum(tum)
    with pytest.raises(ValueError, match=r"time 10000000000\.0 s \(index 1\) is out of range"):
        ts.io.broad.seconds_to_ns([0.0, 1e10])


def test_stamps_far_apart_do_not_wrap_around():
    """Stamps 1.8e19 ns apart: increasing (no int64 overflow in the order check), and too far from
    one origin for float seconds (refused, not wrapped to a small offset)."""
    stamps = torch.tensor([-(2**63), 2**63 - 1])
    imu = ts.io.ImuSamples(stamps, torch.zeros(2, 3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="more than 2\\^53 ns"):
        _ = ts.io.Recording.of(imu).imu_times


def test_bytes_that_are_not_utf8_name_the_line(tmp_path):
    rows = [BROAD_HEADER, _broad_row(0.0), _broad_row(0.0035)]
    cases = {  # file bytes, the line, the column of the byte
        "a data field": ("\n".join(rows).encode() + b"\n0.007,0,\xff,0\n", 4, 9),
        "the header": (b"t_s,\xfe" + "\n".join(rows[1:]).encode() + b"\n", 1, 5),
        "a comment": ("\n".join(rows).encode() + b"\n# \xe9t\xe9\n", 4, 3),
    }
    for data, line, column in cases.values():
        path = tmp_path / "broad.csv"
        path.write_bytes(data)
        with _raises_at(path, line, rf"not UTF-8 text: byte 0x.. at column {column}"):
            ts.io.read_broad(path)
    imu = _euroc_imu(tmp_path, (ts.io.euroc.IMU_HEADER + "\n1,0,0,0,0,0,9.8\n").encode() + b"# \xff comment\n2,0,0,0,0,0,9.8\n")
    with _raises_at(imu, 3, "not UTF-8 text: byte 0xff at column 3"):
        ts.io.read_euroc(tmp_path)
    tum = tmp_path / "t.txt"
    tum.write_bytes(b"# caf\xe9: a comment is skipped\n1 0 0 0 0 0 0 1\n2 0 \xff 0 0 0 0 1\n")
    with _raises_at(tum, 3, "not UTF-8 text: byte 0xff at column 5"):
        ts.io.read_tum(tum)


def _damaged_gzips(text: str) -> dict[str, bytes]:
    whole = gzip.compress(text.encode())
    return {"truncated": whole[: len(whole) // 2], "not gzip": text.encode(), "garbage": b"\x1f\x8b\x08junk"}


def test_damaged_gzip_files(tmp_path):
    broad = "\n".join([BROAD_HEADER] + [_broad_row(0.0035 * i) for i in range(400)]) + "\n"
    tum = "".join(f"{i}.5 0 0 0 0 0 0 1\n" for i in range(400))
    for name, text, read in (("data.csv.gz", broad, ts.io.read_broad), ("t.txt.gz", tum, ts.io.read_tum)):
        for data in _damaged_gzips(text).values():
            path = tmp_path / name
            path.write_bytes(data)
            with pytest.raises(ts.io.FormatError, match=rf"^{re.escape(str(path))}: a damaged gzip file"):
                read(path)
            with pytest.raises(ts.io.FormatError, match=rf"^{re.escape(str(path))}: a damaged gzip file"):
                ts.io.load(path)  # (detect_format reads the first line; what it cannot read is the same error)


def test_empty_files(tmp_path):
    imu = _euroc_imu(tmp_path, b"")
    with _raises_at(imu, 1, "the first line must be the EuRoC header"):
        ts.io.read_euroc(tmp_path)
    tum = tmp_path / "t.txt"
    tum.write_bytes(b"")
    with pytest.raises(ts.io.FormatError, match="no poses in the file"):
        ts.io.read_tum(tum)


def test_damaged_bags(excerpt, tmp_path):
    """What the bag parser raises on a damaged bag (UnicodeDecodeError, its own errors) and a
    header stamp with nanoseconds ≥ 10⁹ are FormatErrors naming the bag (and topic and message)."""
    import shutil
    import sqlite3

    fake = tmp_path / "fake.bag"
    fake.write_bytes(b"\xff\xfe not even text")
    with pytest.raises(ts.io.FormatError, match=r"fake.bag: not a readable ROS bag \(UnicodeDecodeError"):
        ts.io.read_bag(fake)
    with pytest.raises(ts.io.FormatError, match="not a readable ROS bag"):
        ts.io.bag_topics(fake)
    few = ts.io.Recording.of(excerpt.imu.select(slice(0, 5)), None)
    good = ts.io.write_bag(few, tmp_path / "good", version=2)
    meta = tmp_path / "meta"
    shutil.copytree(good, meta)
    (meta / "metadata.yaml").write_bytes(b"\xff\xfe: [")
    with pytest.raises(ts.io.FormatError, match=r"meta: not a readable ROS bag \(UnicodeDecodeError"):
        ts.io.read_bag(meta)

    def patched(name, edit):
        bag = tmp_path / name
        shutil.copytree(good, bag)
        with sqlite3.connect(next(bag.glob("*.db3"))) as db:
            (first, data), *_ = db.execute("select id, data from messages order by timestamp").fetchall()
            db.execute("update messages set data = ? where id = ?", (edit(bytes(data)), first))
        return bag

    short = patched("short", lambda data: data[:10])
    with pytest.raises(ts.io.FormatError, match=r"short topic /imu0 message 1: cannot be decoded \(AnyReaderError"):
        ts.io.read_bag(short)
    # CDR: 4 bytes of encapsulation, then header.stamp.sec (int32) and .nanosec (uint32).
    nanosec = patched("nanosec", lambda data: data[:8] + (4_000_000_000).to_bytes(4, "little") + data[12:])
    with pytest.raises(
        ts.io.FormatError, match=r"nanosec topic /imu0 message 1: header.stamp.nanosec = 4000000000 is not in \[0, 10\^9\)"
    ):
        ts.io.read_bag(nanosec)
