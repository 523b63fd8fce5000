"""robot_to_bag: a user's bag + TUM file / pose topic / TF -> the project's layout."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from bevdiffloc_core.bags import BagReader
from bevdiffloc_core.cli import robot_to_bag
from bevdiffloc_core.datasets import DatasetError
from bevdiffloc_core.datasets.robot import RobotRecording, read_tum
from bevdiffloc_core.geometry import yaw_of

TS2 = get_typestore(Stores.ROS2_JAZZY)
TS1 = get_typestore(Stores.ROS1_NOETIC)
S = 1_000_000_000
T0 = 1_700_000_000 * S
PTS = np.array([[10.0, 0.0, 0.0], [0.0, -2.0, 1.0]], np.float32)  # ahead; 2 m right, 1 m up


def _header(ts, ns, frame):
    t = ts.types
    extra = {"seq": 0} if ts is TS1 else {}
    return t["std_msgs/msg/Header"](
        **extra, stamp=t["builtin_interfaces/msg/Time"](sec=ns // S, nanosec=ns % S), frame_id=frame
    )


def _cloud(ts, ns, frame="lidar"):
    t = ts.types
    PF = t["sensor_msgs/msg/PointField"]
    rec = np.zeros(
        len(PTS),
        dtype=[
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("pad", "<f4"),
            ("intensity", "<f4"),
            ("ring", "<u2"),
            ("pad2", "<u2"),
        ],
    )
    rec["x"], rec["y"], rec["z"] = PTS.T
    rec["intensity"] = [5.0, 6.0]
    fields = [
        PF(name="x", offset=0, datatype=7, count=1),
        PF(name="y", offset=4, datatype=7, count=1),
        PF(name="z", offset=8, datatype=7, count=1),
        PF(name="intensity", offset=16, datatype=7, count=1),
        PF(name="ring", offset=20, datatype=4, count=1),
    ]
    return t["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, ns, frame),
        height=1,
        width=len(PTS),
        fields=fields,
        is_bigendian=False,
        point_step=24,
        row_step=24 * len(PTS),
        data=rec.view(np.uint8).reshape(-1),
        is_dense=True,
    )


def _quat(ts, yaw):
    return ts.types["geometry_msgs/msg/Quaternion"](
        x=0.0, y=0.0, z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2))
    )


def _odom(ns, x, y, yaw):
    t = TS2.types
    z3 = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=_quat(TS2, yaw)
    )
    return t["nav_msgs/msg/Odometry"](
        header=_header(TS2, ns, "odom"),
        child_frame_id="base_link",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=z3, angular=z3), covariance=np.zeros(36)
        ),
    )


def _tf(ns, parent, child, xyz, yaw):
    t = TS2.types
    tr = t["geometry_msgs/msg/TransformStamped"](
        header=_header(TS2, ns, parent),
        child_frame_id=child,
        transform=t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]), rotation=_quat(TS2, yaw)
        ),
    )
    return t["tf2_msgs/msg/TFMessage"](transforms=[tr])


def _write2(path, msgs):
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for topic, msgtype, ns, msg in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=TS2)
            w.write(conns[topic], ns, TS2.serialize_cdr(msg, msgtype))


PC = "sensor_msgs/msg/PointCloud2"
CLOUD_NS = [T0 + 100_000_000, T0 + 200_000_000, T0 + 350_000_000]


def test_tum_file_with_extrinsic_from_a_ros1_bag(tmp_path, capsys):
    bag = tmp_path / "run.bag"
    with Writer1(bag) as w:
        c = w.add_connection("/velodyne_points", PC, typestore=TS1)
        for ns in CLOUD_NS:
            w.write(c, ns, TS1.serialize_ros1(_cloud(TS1, ns, "/velodyne"), PC))
    # base drives along x at 1 m/s, heading +y (yaw 90 deg); TUM stamps in seconds with 9 decimals
    tum = tmp_path / "poses.txt"
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(5):
        ns = T0 + k * 100_000_000
        lines.append(f"{ns // S}.{ns % S:09d} {0.1 * k} 0 0 0 0 {np.sin(np.pi / 4)} {np.cos(np.pi / 4)}")
    tum.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    argv = [
        str(bag),
        str(out),
        "--tum",
        str(tum),
        "--extrinsic",
        "1",
        "0",
        "0.5",
        "0",
        "0",
        "180",
        "--degrees",
    ]
    assert robot_to_bag.main(argv) == 0
    printed = capsys.readouterr()
    assert "wrote 3 scans from /velodyne_points" in printed.out and "3/3" in printed.err  # progress bar
    assert robot_to_bag.main([argv[0], str(tmp_path / "quiet"), *argv[2:], "--no-progress"]) == 0
    assert capsys.readouterr().err == ""
    with BagReader(out) as r:
        frames = list(r)
        assert r.map_info["dataset"] == "robot" and r.map_info["pose_source"] == "tum"
    for f, ns in zip(frames, CLOUD_NS, strict=True):
        x = (ns - T0) / S  # base x at 1 m/s
        # sensor 1 m ahead of the base (= +y in the map), 0.5 m up, turned 180 deg: yaw -90 deg
        np.testing.assert_allclose(f.pose[:3, 3], [x, 1.0, 0.5], atol=1e-9)
        assert yaw_of(f.pose) == pytest.approx(-np.pi / 2, abs=1e-9)
        world = f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3]
        # 10 m ahead of the sensor = -y; 2 m to its right (-y in sensor) = -x in the map
        np.testing.assert_allclose(world, [[x, -9.0, 0.5], [x - 2.0, 1.0, 1.5]], atol=1e-4)
        assert f.frame_id == "/velodyne"
        np.testing.assert_array_equal(f.intensity, [5.0, 6.0])
    # the recording makes a map in its own map frame (build_map): the scans' world points
    from bevdiffloc_core.mapping.build import build_map

    m = build_map([out], voxel=0.4, min_hits=1, progress=False)
    xs = np.array([(ns - T0) / S for ns in CLOUD_NS])  # 0.1 .. 0.35 m: each point stays in one voxel
    means = np.array([[xs.mean() - 2.0, 1.0, 1.5], [xs.mean(), -9.0, 0.5]])
    assert m.info["dataset"] == "robot" and m.info["scans"] == 3
    np.testing.assert_allclose(m.points[np.argsort(m.points[:, 1])[::-1]], means, atol=1e-4)


def test_odometry_topic_interpolated(tmp_path):
    msgs = [("/points_raw", PC, ns, _cloud(TS2, ns)) for ns in CLOUD_NS]
    msgs += [
        (
            "/odom",
            "nav_msgs/msg/Odometry",
            T0 + k * 50_000_000,
            _odom(T0 + k * 50_000_000, 0.5 * k, 0.0, 0.1 * k),
        )
        for k in range(8)
    ]
    _write2(tmp_path / "in", msgs)
    rec = RobotRecording(tmp_path / "in", pose_topic="/odom")
    frames = list(rec)
    rec.close()
    assert [f.stamp_ns for f in frames] == CLOUD_NS
    f = frames[2]  # 350 ms: 7 odometry steps of 50 ms
    np.testing.assert_allclose(f.pose[:3, 3], [3.5, 0.0, 0.0], atol=1e-9)
    assert yaw_of(f.pose) == pytest.approx(0.7, abs=1e-9)
    assert rec.dropped == {}


def test_tf_chain_map_odom_base_lidar(tmp_path, capsys):
    msgs = [("/points", PC, ns, _cloud(TS2, ns)) for ns in CLOUD_NS]
    msgs.append(
        ("/tf_static", "tf2_msgs/msg/TFMessage", T0, _tf(T0, "base_link", "lidar", (0.5, 0.0, 1.0), np.pi))
    )
    for k in range(4):  # 10 Hz odometry: base at x = t (1 m/s); map -> odom offset 100 m in x
        ns = T0 + k * 100_000_000
        msgs.append(
            ("/tf", "tf2_msgs/msg/TFMessage", ns, _tf(ns, "odom", "base_link", (0.1 * k, 0.0, 0.0), 0.0))
        )
        msgs.append(("/tf", "tf2_msgs/msg/TFMessage", ns, _tf(ns, "map", "odom", (100.0, 0.0, 0.0), 0.0)))
    _write2(tmp_path / "in", msgs)
    out = tmp_path / "out"
    assert robot_to_bag.main([str(tmp_path / "in"), str(out), "--tf"]) == 0
    printed = capsys.readouterr().out
    assert "wrote 2 scans" in printed and "no pose at the scan stamp: 1" in printed  # 350 ms is past the TF
    with BagReader(out) as r:
        frames = list(r)
    for f, ns in zip(frames, CLOUD_NS[:2], strict=True):
        np.testing.assert_allclose(f.pose[:3, 3], [100.0 + (ns - T0) / S + 0.5, 0.0, 1.0], atol=1e-9)
        assert abs(abs(yaw_of(f.pose)) - np.pi) < 1e-9
    # base frame + extrinsic instead of the TF mounting
    out2 = tmp_path / "out2"
    argv = [
        str(tmp_path / "in"),
        str(out2),
        "--tf",
        "--base-frame",
        "base_link",
        "--extrinsic",
        "0",
        "0",
        "2",
        "0",
        "0",
        "0",
    ]
    assert robot_to_bag.main(argv) == 0
    with BagReader(out2) as r:
        np.testing.assert_allclose(next(iter(r)).pose[:3, 3], [100.1, 0.0, 2.0], atol=1e-9)
    assert (
        robot_to_bag.main([str(tmp_path / "in"), str(tmp_path / "o3"), "--tf", "--map-frame", "world"]) == 2
    )
    assert "frame 'world' is not in the TF" in capsys.readouterr().err


def test_errors(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("# c\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="bad.txt:3: 7 values, expected 8"):
        read_tum(bad)
    bad.write_text("2.0 0 0 0 0 0 0 1\n1.5 0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="bad.txt:2: stamp 1.5 is not after"):
        read_tum(bad)
    _write2(tmp_path / "in", [("/points", PC, ns, _cloud(TS2, ns)) for ns in CLOUD_NS])
    assert (
        robot_to_bag.main([str(tmp_path / "in"), str(tmp_path / "out"), "--tum", str(tmp_path / "none.txt")])
        == 2
    )
    assert "TUM trajectory file not found" in capsys.readouterr().err
    assert robot_to_bag.main([str(tmp_path / "in"), str(tmp_path / "out"), "--pose-topic", "/odom"]) == 2
    assert "no topic '/odom'" in capsys.readouterr().err
    assert robot_to_bag.main([str(tmp_path / "in"), str(tmp_path / "out"), "--tf"]) == 2
    assert "no tf2_msgs/msg/TFMessage" in capsys.readouterr().err
    far = tmp_path / "far.txt"
    far.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n")  # nowhere near the scans
    assert robot_to_bag.main([str(tmp_path / "in"), str(tmp_path / "out"), "--tum", str(far)]) == 2
    assert "no scan got a pose" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not any(p.name.startswith(".out") for p in tmp_path.iterdir())
    with pytest.raises(SystemExit) as exc:
        robot_to_bag.main(["--help"])
    assert exc.value.code == 0
