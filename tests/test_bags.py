"""Tests of the bag layout: writer/reader round trips, user bag layouts, ground-truth matching, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from bevdiffloc_core.bags import BagError, BagReader, BagWriter, Frame, list_topics
from bevdiffloc_core.geometry import euler_to_matrix, se3, se3_from_pose2d, yaw_of
from bevdiffloc_core.pointcloud import make_pointcloud2

TS2 = get_typestore(Stores.ROS2_JAZZY)
TS1 = get_typestore(Stores.ROS1_NOETIC)
S = 1_000_000_000


def _frames(n=4, npts=50, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        pts = rng.uniform(-40, 40, size=(npts, 3)).astype(np.float32)
        inten = rng.uniform(0, 255, size=npts).astype(np.float32)
        T = se3(euler_to_matrix(0.01 * i, -0.02, 0.3 * i), [10.0 + i, -5.0 + 2 * i, 0.5])
        out.append(Frame(5 * S + i * S // 10, pts, T, "velodyne", inten, i))
    return out


# ------------------------------------------------------------------ helpers building "user" bags

def _header(ts, stamp_ns, frame_id):
    t = ts.types
    return t["std_msgs/msg/Header"](
        **({"seq": 0} if ts is TS1 else {}),
        stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // S, nanosec=stamp_ns % S), frame_id=frame_id)


def _pose(ts, x, y, z, yaw):
    t = ts.types
    return t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=x, y=y, z=z),
        orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=np.sin(yaw / 2), w=np.cos(yaw / 2)))


def _odometry(ts, stamp_ns, x, y, yaw):
    t = ts.types
    cov = np.zeros(36)
    return t["nav_msgs/msg/Odometry"](
        header=_header(ts, stamp_ns, "map"), child_frame_id="base_link",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(ts, x, y, 0.0, yaw), covariance=cov),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                               angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
            covariance=cov))


def _xyzil_cloud(ts, stamp_ns, xyz, inten, frame_id="velodyne"):
    """Community NCLT converter layout: x, y, z, i, l float32, point_step 20."""
    t = ts.types
    PF = t["sensor_msgs/msg/PointField"]
    rec = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4"), ("l", "<f4")])
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["i"], rec["l"] = inten, 7.0
    fields = [PF(name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate("xyzil")]
    return t["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, stamp_ns, frame_id), height=1, width=len(xyz), fields=fields, is_bigendian=False,
        point_step=20, row_step=20 * len(xyz), data=rec.view(np.uint8).reshape(-1), is_dense=True)


def _write_ros2(path, messages, storage=StoragePlugin.MCAP):
    """messages: list of (topic, msgtype, bag_time_ns, msg)."""
    with Writer(path, version=9, storage_plugin=storage) as w:
        conns = {}
        for topic, msgtype, t_ns, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=TS2)
            w.write(conns[topic], t_ns, TS2.serialize_cdr(msg, msgtype))


def _nclt_community_messages(ts, n=5):
    rng = np.random.default_rng(3)
    msgs, expect = [], []
    for i in range(n):
        stamp = 7 * S + i * S // 10
        xyz = rng.uniform(-20, 20, size=(30, 3)).astype(np.float32)
        inten = rng.uniform(0, 100, size=30).astype(np.float32)
        cloud = _xyzil_cloud(ts, stamp, xyz, inten)
        msgs.append(("/velodyne_points", "sensor_msgs/msg/PointCloud2", stamp, cloud))
        expect.append((stamp, xyz, inten))
    # ground truth at 20 Hz, x = t - 7 s (m), yaw = 0.1 * (t - 7 s)
    for k in range(2 * n + 1):
        stamp = 7 * S - S // 20 + k * S // 20
        tt = (stamp - 7 * S) / S
        odom = _odometry(ts, stamp, tt, 0.0, 0.1 * tt)
        msgs.append(("/ground_truth", "nav_msgs/msg/Odometry", stamp, odom))
    return msgs, expect


def _check_community(reader, expect):
    assert reader.points_topic == "/velodyne_points" and reader.pose_topic == "/ground_truth"
    frames = list(reader)
    assert len(frames) == len(expect) == len(reader)
    for f, (stamp, xyz, inten) in zip(frames, expect, strict=True):
        assert f.stamp_ns == stamp and f.error is None
        np.testing.assert_array_equal(f.points, xyz)
        np.testing.assert_array_equal(f.intensity, inten)
        tt = (stamp - 7 * S) / S
        np.testing.assert_allclose(f.pose[:3, 3], [tt, 0.0, 0.0], atol=1e-9)
        assert yaw_of(f.pose) == pytest.approx(0.1 * tt, abs=1e-9)


# ------------------------------------------------------------------ round trips

@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip(tmp_path, storage):
    frames = _frames()
    info = {"dataset": "oxford", "sequence": "2019-01-11-14-02-26",
            "map_origin": [619000.5, 5735000.25, -110.0]}
    with BagWriter(tmp_path / "seq", map_info=info, storage=storage) as w:
        for f in frames:
            w.write(f)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]  # no temporary left behind
    with BagReader(tmp_path / "seq") as r:
        assert len(r) == 4
        assert r.map_info == {**info, "map_frame": "map"}
        got = list(r)
    for a, b in zip(frames, got, strict=True):
        assert (b.stamp_ns, b.frame_id, b.index, b.error) == (a.stamp_ns, "velodyne", a.index, None)
        np.testing.assert_array_equal(b.points, a.points)
        np.testing.assert_array_equal(b.intensity, a.intensity)
        np.testing.assert_allclose(b.pose, a.pose, atol=1e-12)


def test_single_mcap_file_and_list_topics(tmp_path):
    with BagWriter(tmp_path / "b") as w:
        for f in _frames(2):
            w.write(f)
    mcap = tmp_path / "b" / "b.mcap"
    assert list_topics(mcap) == {"/points": "sensor_msgs/msg/PointCloud2",
                                 "/ground_truth": "geometry_msgs/msg/PoseStamped"}
    with BagReader(mcap) as r:
        assert [f.stamp_ns for f in r] == [5 * S, 5 * S + S // 10]


def test_writer_is_atomic(tmp_path):
    out = tmp_path / "bag"
    with pytest.raises(RuntimeError, match="boom"), BagWriter(out) as w:
        w.write(_frames(1)[0])
        assert not out.exists()  # still under the temporary name
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with BagWriter(out) as w:
        w.write(_frames(1)[0])
    with pytest.raises(BagError, match="exists already"):
        BagWriter(out)
    with BagWriter(out, overwrite=True) as w:
        for f in _frames(3):
            w.write(f)
    with BagReader(out) as r:
        assert len(r) == 3
    with pytest.raises(BagError, match="storage"):
        BagWriter(tmp_path / "x", storage="zip")


def test_frame_without_pose_and_empty_cloud(tmp_path):
    f0 = Frame(2 * S, np.zeros((0, 3), np.float32), None, "lidar")
    f1 = Frame(3 * S, np.ones((2, 3), np.float32), se3_from_pose2d(1.0, 2.0, 0.5), "lidar")
    with BagWriter(tmp_path / "b") as w:
        w.write(f0)
        w.write(f1)
    with BagReader(tmp_path / "b") as r:
        a, b = list(r)
    assert a.points.shape == (0, 3) and a.error is None and a.frame_id == "lidar"
    # the first scan has no pose at its stamp and the next pose is 1 s later (> 0.5 s gap): None
    assert a.pose is None
    np.testing.assert_allclose(b.pose, f1.pose, atol=1e-12)
    np.testing.assert_array_equal(a.intensity, np.zeros(0, np.float32))


# ------------------------------------------------------------------ bags users already have

def test_nclt_community_layout_odometry(tmp_path):
    msgs, expect = _nclt_community_messages(TS2)
    _write_ros2(tmp_path / "nclt", msgs)
    with BagReader(tmp_path / "nclt") as r:
        _check_community(r, expect)


def test_ros1_bag_and_rosbags_convert(tmp_path):
    from rosbags.convert import convert

    msgs, expect = _nclt_community_messages(TS1)
    bag1 = tmp_path / "nclt.bag"
    with Writer1(bag1) as w:
        conns = {}
        for topic, msgtype, t_ns, msg in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=TS1)
            w.write(conns[topic], t_ns, TS1.serialize_ros1(msg, msgtype))
    with BagReader(bag1) as r:
        _check_community(r, expect)
    dst = tmp_path / "nclt_ros2"
    convert([bag1], dst, "mcap", 9, None, "file", None, None, [], [], [], [])
    with BagReader(dst) as r:
        _check_community(r, expect)


def test_ground_truth_interpolation_and_gaps(tmp_path):
    t = TS2.types
    msgs = []
    # poses at 1.0, 1.2 s and then 2.0 s (gap 0.8 s); PoseStamped in map
    for stamp, x, yaw in [(1.0, 0.0, 0.0), (1.2, 2.0, 0.4), (2.0, 10.0, 0.4)]:
        ns = int(round(stamp * S))
        msgs.append(("/gt", "geometry_msgs/msg/PoseStamped", ns, t["geometry_msgs/msg/PoseStamped"](
            header=_header(TS2, ns, "map"), pose=_pose(TS2, x, 0.0, 0.0, yaw))))
    for stamp in [0.9, 1.0, 1.05, 1.6, 2.5]:
        ns = int(round(stamp * S))
        msgs.append(("/cloud", "sensor_msgs/msg/PointCloud2", ns,
                     make_pointcloud2(np.zeros((3, 3), np.float32), stamp_ns=ns)))
    _write_ros2(tmp_path / "b", msgs)
    with BagReader(tmp_path / "b") as r:
        poses = [f.pose for f in r]
    assert poses[0] is None and poses[3] is None and poses[4] is None  # before, gap, after
    np.testing.assert_allclose(poses[1][:3, 3], [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(poses[2][:3, 3], [0.5, 0.0, 0.0], atol=1e-9)  # a quarter of the way
    assert yaw_of(poses[2]) == pytest.approx(0.1, abs=1e-9)  # slerp about z is linear in yaw
    with BagReader(tmp_path / "b", max_gap_s=1.0) as r:
        f = [f for f in r][3]
    np.testing.assert_allclose(f.pose[:3, 3], [6.0, 0.0, 0.0], atol=1e-9)


def test_stamp_order_zero_header_and_decode_error(tmp_path):
    t = TS2.types
    good = make_pointcloud2(np.full((4, 3), 1.5, np.float32), stamp_ns=3 * S)
    early = make_pointcloud2(np.full((2, 3), 2.5, np.float32), stamp_ns=2 * S)
    zero = make_pointcloud2(np.full((1, 3), 3.5, np.float32), stamp_ns=0)  # header stamp 0: bag time
    broken = make_pointcloud2(np.full((5, 3), 4.5, np.float32), stamp_ns=int(2.5 * S))
    broken = t["sensor_msgs/msg/PointCloud2"](
        header=broken.header, height=1, width=5, fields=broken.fields, is_bigendian=False, point_step=16,
        row_step=80, data=broken.data[:40], is_dense=True)  # data shorter than width * point_step
    pc = "sensor_msgs/msg/PointCloud2"
    _write_ros2(tmp_path / "b", [("/c", pc, 10 * S, good), ("/c", pc, 11 * S, early),
                                 ("/c", pc, 4 * S, zero), ("/c", pc, 12 * S, broken)])
    with BagReader(tmp_path / "b") as r:
        assert r.pose_topic is None and len(r) == 4
        frames = list(r)
    assert [f.stamp_ns for f in frames] == [2 * S, int(2.5 * S), 3 * S, 4 * S]
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert frames[1].error is not None and "truncated" in frames[1].error and frames[1].points.shape == (0, 3)
    assert [len(f.points) for f in frames] == [2, 0, 4, 1]
    assert all(f.pose is None for f in frames)
    assert frames[3].points[0, 0] == pytest.approx(3.5)


# ------------------------------------------------------------------ errors

def test_errors_name_the_file_and_fix(tmp_path):
    with pytest.raises(BagError, match="does not exist"):
        BagReader(tmp_path / "missing")
    (tmp_path / "folder").mkdir()
    with pytest.raises(BagError, match="not a bag.*metadata.yaml"):
        BagReader(tmp_path / "folder")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(BagError, match="notes.txt.*not a bag"):
        BagReader(tmp_path / "notes.txt")

    with BagWriter(tmp_path / "good") as w:
        for f in _frames(6, npts=2000):
            w.write(f)
    data = (tmp_path / "good" / "good.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match="cut.mcap.*truncated or corrupt"):
        with BagReader(tmp_path / "cut.mcap") as r:
            list(r)
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 4)
    with pytest.raises(BagError, match="junk.mcap"):
        with BagReader(tmp_path / "junk.mcap") as r:
            list(r)

    t = TS2.types
    pose = t["geometry_msgs/msg/PoseStamped"](header=_header(TS2, S, "map"), pose=_pose(TS2, 0, 0, 0, 0))
    _write_ros2(tmp_path / "nocloud", [("/gt", "geometry_msgs/msg/PoseStamped", S, pose)])
    with pytest.raises(BagError, match="no sensor_msgs/msg/PointCloud2 topic.*/gt"):
        BagReader(tmp_path / "nocloud")

    cloud = make_pointcloud2(np.zeros((1, 3), np.float32), stamp_ns=S)
    pc = "sensor_msgs/msg/PointCloud2"
    _write_ros2(tmp_path / "two", [("/front", pc, S, cloud), ("/rear", pc, S, cloud)])
    with pytest.raises(BagError, match="several.*/front, /rear.*points_topic"):
        BagReader(tmp_path / "two")
    with BagReader(tmp_path / "two", points_topic="/rear") as r:
        assert r.points_topic == "/rear" and len(r) == 1
    with pytest.raises(BagError, match="no topic '/side'.*points_topic"):
        BagReader(tmp_path / "two", points_topic="/side")


def test_layout_names_win_over_other_candidates(tmp_path):
    pc, ps = "sensor_msgs/msg/PointCloud2", "geometry_msgs/msg/PoseStamped"
    cloud = make_pointcloud2(np.zeros((1, 3), np.float32), stamp_ns=S)
    t = TS2.types
    gt = t[ps](header=_header(TS2, S, "map"), pose=_pose(TS2, 1.0, 0, 0, 0))
    odom = _odometry(TS2, S, 5.0, 0.0, 0.0)
    _write_ros2(tmp_path / "b", [("/points", pc, S, cloud), ("/raw", pc, S, cloud),
                                 ("/ground_truth", ps, S, gt), ("/odom", "nav_msgs/msg/Odometry", S, odom)])
    with BagReader(tmp_path / "b") as r:
        assert (r.points_topic, r.pose_topic) == ("/points", "/ground_truth")
        assert next(iter(r)).pose[0, 3] == 1.0
    with BagReader(tmp_path / "b", pose_topic="/odom") as r:
        assert next(iter(r)).pose[0, 3] == 5.0
    with pytest.raises(BagError, match="'/raw' .*PointCloud2.*pose_topic"):
        BagReader(tmp_path / "b", pose_topic="/raw")


def test_paths_accept_str(tmp_path):
    with BagWriter(str(tmp_path / "s")) as w:
        w.write(_frames(1)[0])
    with BagReader(str(tmp_path / "s")) as r:
        assert isinstance(r.path, Path) and len(list(r)) == 1


def test_no_ground_truth_option_and_trajectory(tmp_path):
    from bevdiffloc_core.bags import Trajectory

    with BagWriter(tmp_path / "b") as w:
        for f in _frames(2):
            w.write(f)
    with BagReader(tmp_path / "b", pose_topic="") as r:
        assert r.pose_topic is None and all(f.pose is None for f in r)
    T = np.stack([se3_from_pose2d(0.0, 0.0, 0.0), se3_from_pose2d(4.0, -2.0, np.pi / 2)])
    traj = Trajectory.from_matrices([10 * S, 11 * S], T, max_gap_ns=2 * S)
    mid = traj.at(10 * S + S // 4)
    np.testing.assert_allclose(mid[:3, 3], [1.0, -0.5, 0.0], atol=1e-12)
    assert yaw_of(mid) == pytest.approx(np.pi / 8, abs=1e-12)
    assert traj.at(9 * S) is None and traj.at(12 * S) is None
    assert Trajectory.from_matrices([10 * S, 11 * S], T, max_gap_ns=S // 2).at(10 * S + 1) is None
    with pytest.raises(ValueError, match="strictly increasing"):
        Trajectory.from_matrices([11 * S, 10 * S], T)
