"""replay: schedule logic, options, and the player as a separate process feeding a subscriber here."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import Collector, RosGraph, module_domain_id, start_process, stop_process

from bevdiffloc_core.bags import BagWriter, Frame
from bevdiffloc_core.geometry import se3_from_pose2d
from bevdiffloc_core.pointcloud import read_xyz
from bevdiffloc_ros.replay import ReplayError, ReplayOptions, message_class, plan

T0 = 1_700_000_000 * 10**9
N_FRAMES = 10
N_POINTS = 120_000  # full-size cloud (1.9 MB) through the transport
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
# Best effort like sensor-data QoS (what the replayer offers for clouds), with a deep reader queue so a
# briefly starved test process does not drop what the transport delivered.
BEST_EFFORT = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "bag"
    rng = np.random.default_rng(3)
    frames = []
    with BagWriter(path, map_info={"dataset": "replay-test"}) as w:
        for i in range(N_FRAMES):
            pts = (rng.normal(size=(N_POINTS, 3)) * 20).astype(np.float32)
            f = Frame(T0 + i * 100_000_000, pts, se3_from_pose2d(i * 1.0, 2.0, 0.1 * i), "velodyne")
            w.write(f)
            frames.append(f)
    return path, frames


@pytest.fixture(scope="module")
def graph():
    g = RosGraph(module_domain_id(__name__), "replay_test_sink")
    yield g
    g.shutdown()


def _run(graph, args, timeout_s=40.0):
    proc = start_process([sys.executable, "-m", "bevdiffloc_ros.replay", *map(str, args), "--quiet"],
                         env=graph.env)
    try:
        graph.spin_until(lambda: proc.poll() is not None, timeout_s)
        graph.spin_for(0.3)  # deliver what is still in flight
    finally:
        stop_process(proc)
    return proc.returncode


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def test_plan_follows_bag_time_divided_by_rate():
    times = [0, 100_000_000, 250_000_000]
    assert [(round(o, 6), i, p) for o, i, p in plan(times, rate=2.0)] == [(0, 0, 0), (0.05, 1, 0),
                                                                          (0.125, 2, 0)]
    looped = list(plan(times, rate=1.0, loop=True, loops=2, gap_s=0.1))
    assert [i for _, i, _ in looped] == [0, 1, 2, 0, 1, 2]
    assert [p for _, _, p in looped] == [0, 0, 0, 1, 1, 1]
    assert looped[3][0] == pytest.approx(0.35)  # second pass starts gap_s after the last message
    assert list(plan([], rate=1.0)) == []


def test_message_class_and_options():
    from sensor_msgs.msg import PointCloud2

    assert message_class("sensor_msgs/msg/PointCloud2") is PointCloud2
    assert message_class("sensor_msgs/PointCloud2") is PointCloud2
    with pytest.raises(ReplayError, match="no_such_pkg"):
        message_class("no_such_pkg/msg/Thing")
    for kwargs, word in [({"rate": 0}, "--rate"), ({"start_offset_s": -1}, "--start"),
                         ({"qos": "fast"}, "--qos"), ({"loops": 0}, "--loops")]:
        with pytest.raises(ReplayError, match=word):
            ReplayOptions(**kwargs).validate()


def test_full_size_clouds_arrive_whole_with_clock_and_ground_truth(graph, bag):
    from geometry_msgs.msg import PoseStamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    path, frames = bag
    clouds = Collector(graph, PointCloud2, "/points", BEST_EFFORT)
    poses = Collector(graph, PoseStamped, "/ground_truth", RELIABLE)
    clock = Collector(graph, Clock, "/clock", QoSProfile(depth=1000))
    try:
        assert _run(graph, [path, "--wait-subscribers", "1"]) == 0
        # Best-effort 1.9 MB clouds across processes: all arrive over the shared-memory profile.
        assert [_stamp(m) for m in clouds.messages] == [f.stamp_ns for f in frames]
        for msg, f in zip(clouds.messages, frames, strict=True):
            assert msg.width == N_POINTS
            np.testing.assert_array_equal(read_xyz(msg), f.points)
        assert [_stamp(m) for m in poses.messages] == [f.stamp_ns for f in frames]
        assert poses.messages[3].pose.position.x == pytest.approx(3.0)
        ticks = [m.clock.sec * 10**9 + m.clock.nanosec for m in clock.messages]
        assert ticks == sorted(ticks)
        assert ticks[0] == frames[0].stamp_ns and ticks[-1] == frames[-1].stamp_ns
        assert len(ticks) > 2 * N_FRAMES  # ticks between messages too
    finally:
        for c in (clouds, poses, clock):
            graph.node.destroy_subscription(c.sub)


def test_topic_selection_start_offset_rate_and_no_clock(graph, bag):
    from geometry_msgs.msg import PoseStamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    path, frames = bag
    clouds = Collector(graph, PointCloud2, "/points", RELIABLE)
    poses = Collector(graph, PoseStamped, "/ground_truth", RELIABLE)
    clock = Collector(graph, Clock, "/clock", RELIABLE)
    try:
        args = [path, "--topics", "/points", "--start", "0.45", "--rate", "4", "--no-clock",
                "--qos", "reliable", "--wait-subscribers", "1"]
        assert _run(graph, args) == 0
        assert [_stamp(m) for m in clouds.messages] == [f.stamp_ns for f in frames[5:]]
        assert len(poses) == 0 and len(clock) == 0
    finally:
        for c in (clouds, poses, clock):
            graph.node.destroy_subscription(c.sub)


def test_loop_repeats_the_bag_so_stamps_jump_back(graph, bag):
    from sensor_msgs.msg import PointCloud2

    path, frames = bag
    clouds = Collector(graph, PointCloud2, "/points", RELIABLE)
    try:
        args = [path, "--topics", "/points", "--loop", "--loops", "2", "--rate", "5", "--qos", "reliable",
                "--start", "0.65", "--wait-subscribers", "1"]
        assert _run(graph, args) == 0
        want = [f.stamp_ns for f in frames[7:]]
        assert [_stamp(m) for m in clouds.messages] == want + want
    finally:
        graph.node.destroy_subscription(clouds.sub)


@pytest.mark.parametrize(
    "args, needle",
    [(["/nonexistent/bag"], "does not exist"), (["BAG", "--topics", "/nope"], "/points"),
     (["BAG", "--rate", "-1"], "--rate"), (["BAG", "--start", "99"], "past the end")],
)
def test_bad_arguments_exit_2_with_a_message(graph, bag, args, needle):
    args = [str(bag[0]) if a == "BAG" else a for a in args]
    proc = subprocess.run([sys.executable, "-m", "bevdiffloc_ros.replay", *args], env=graph.env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr


def test_unreadable_bags_exit_2_naming_the_bag(graph, bag, tmp_path):
    """Opened through the core's bag reader: a truncated file or a folder that is no bag is a clear
    error naming it, not a traceback."""
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(bag[0], broken)
    mcap_file = next(broken.glob("*.mcap"))
    mcap_file.write_bytes(mcap_file.read_bytes()[: mcap_file.stat().st_size // 3])
    empty = tmp_path / "not_a_bag"
    empty.mkdir()
    for path, needle in ((broken, "truncated or corrupt"), (empty, "metadata.yaml")):
        proc = subprocess.run([sys.executable, "-m", "bevdiffloc_ros.replay", str(path)], env=graph.env,
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        assert needle in proc.stderr and path.name in proc.stderr and "Traceback" not in proc.stderr


def test_help_exits_0():
    proc = subprocess.run([sys.executable, "-m", "bevdiffloc_ros.replay", "--help"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0 and "--rate" in proc.stdout
