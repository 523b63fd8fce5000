"""The localizer node: diagnostics helpers and the running node (random model). The per-scan logic
is ``bevdiffloc_core.localizer``'s (test_core_localizer.py), the parameters ``bevdiffloc_core.params``'s.

The node runs in this process on an isolated domain (one node for the whole module); messages are
published as CDR bytes from a helper node, poses and diagnostics are collected there.
"""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from clouds import DT, PROBLEM, T0, bad_clouds, cloud
from ros_helpers import Collector, RosGraph, module_domain_id, start_process, stop_process

from bevdiffloc_core.params import LocalizerParams
from bevdiffloc_core.pointcloud import pointcloud_to_cdr
from bevdiffloc_ros.diagnostics import LatencyStats, RateLimiter

# --------------------------------------------------------------------------- diagnostics (no ROS)


def test_rate_limiter_and_latency_stats():
    now = [0.0]
    rl = RateLimiter(5.0, clock=lambda: now[0])
    assert rl.allow("a") == (True, 0)
    assert rl.allow("a") == (False, 0) and rl.allow("a") == (False, 0)
    assert rl.allow("b") == (True, 0)
    now[0] = 5.0
    assert rl.allow("a") == (True, 2)
    lat = LatencyStats(window=3)
    assert math.isnan(lat.percentile(50))
    for v in (0.01, 0.02, 0.03, 0.04):
        lat.add(v)
    assert len(lat) == 3 and lat.percentile(50) == pytest.approx(0.03)



# --------------------------------------------------------------------------- the running node


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.model.network import BEVDiffLoc
    from bevdiffloc_core.model.posecode import PoseCodec
    from bevdiffloc_core.model.presets import get_preset

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "random_small.pt"
    save_checkpoint(path, BEVDiffLoc(get_preset("small")), pose_stats=PoseCodec([0.0, 0.0], [30.0, 30.0]),
                    map_info={"frame_id": "map", "bounds": [-60.0, -60.0, 60.0, 60.0]})
    return path


@pytest.fixture(scope="module")
def running(checkpoint):
    """(graph, node, estimator): a LocalizerNode on its own executor thread, reliable input QoS."""
    from rclpy.parameter import Parameter

    from bevdiffloc_core.estimator import Estimator
    from bevdiffloc_ros.executor import make_executor
    from bevdiffloc_ros.localizer import LocalizerNode

    torch.set_num_threads(1)
    graph = RosGraph(module_domain_id(__name__), "localizer_test_helper")
    est = Estimator.from_checkpoint(checkpoint, threads=1)
    node = LocalizerNode(estimator=est, context=graph.context, parameter_overrides=[
        Parameter("checkpoint", value=str(checkpoint)), Parameter("qos", value="reliable"),
        Parameter("warn_period", value=0.01), Parameter("diagnostics_period", value=0.2),
        Parameter("relocalize_samples", value=16)])
    executor = make_executor(node, context=graph.context)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield graph, node, est
    executor.shutdown()
    node.destroy_node()
    graph.shutdown()


@pytest.fixture(scope="module")
def cloud_pub(running):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    graph, node, _ = running
    pub = graph.node.create_publisher(PointCloud2, "/points", QoSProfile(depth=10,
                                                                         reliability=ReliabilityPolicy.RELIABLE))
    assert graph.spin_until(lambda: pub.get_subscription_count() > 0, 15.0), "node did not subscribe"
    return pub


@pytest.fixture(scope="module")
def poses(running):
    from geometry_msgs.msg import PoseWithCovarianceStamped

    return Collector(running[0], PoseWithCovarianceStamped, "/pose")


class Feeder:
    """Publishes one message at a time and waits until the node has handled it (no skips)."""

    def __init__(self, graph, node, pub):
        self.graph, self.node, self.pub = graph, node, pub

    def send(self, msg) -> None:
        before = self.node.stats()
        data = msg if isinstance(msg, bytes) else pointcloud_to_cdr(msg)
        self.pub.publish(data)
        def handled() -> bool:  # taken from the queue (or skipped), and its tuple (if any) localised
            s = self.node.stats()
            return (s["processed"] + s["skipped"] > before["processed"] + before["skipped"]
                    and s["tuples_done"] == s["tuples_ready"])

        assert self.graph.spin_until(handled, 30.0), "the node did not handle the message"


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _features(est, clouds):
    from bevdiffloc_core.pointcloud import read_xyz

    return [est.encode(read_xyz(c)) for c in clouds]


def test_node_poses_match_the_estimator_on_the_same_tuples(running, cloud_pub, poses):
    graph, node, est = running
    feed = Feeder(graph, node, cloud_pub)
    base = T0
    clouds = [cloud(100 + i, base + i * DT) for i in range(7)]
    start = len(poses)
    for c in clouds:
        feed.send(c)
    graph.spin_until(lambda: len(poses) >= start + 3, 10.0)
    got = poses.messages[start:]
    assert [_stamp(m) for m in got] == [base + i * DT for i in (4, 5, 6)]
    feats = _features(est, clouds)
    for m, i in zip(got, (4, 5, 6), strict=True):
        tup = torch.stack([feats[i - 4], feats[i - 2], feats[i]])
        ref = est.localize(tup, num_samples=8, steps=LocalizerParams().steps, seed=0)
        assert m.header.frame_id == "map"
        assert m.pose.pose.position.x == pytest.approx(ref.x, abs=1e-3)
        assert m.pose.pose.position.y == pytest.approx(ref.y, abs=1e-3)
        q = m.pose.pose.orientation
        assert 2 * math.atan2(q.z, q.w) == pytest.approx(ref.yaw, abs=1e-4)
        cov = np.array(m.pose.covariance).reshape(6, 6)
        assert np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov) > 0)
        assert cov[2, 2] == cov[3, 3] == cov[4, 4] == 1e6


def test_node_survives_every_bad_input_then_localises_good_scans(running, cloud_pub, poses):
    graph, node, _ = running
    feed = Feeder(graph, node, cloud_pub)
    base = T0 + 100 * 10**9
    for i in range(3):
        feed.send(cloud(200 + i, base + i * DT))
    rejected_before = dict(node.stats()["rejected"])
    for k, (name, msg) in enumerate(bad_clouds(base + 3 * DT).items()):
        feed.send(msg)
        problem = PROBLEM[name]
        assert node.stats()["rejected"].get(problem, 0) > rejected_before.get(problem, 0), name
        rejected_before = dict(node.stats()["rejected"])
        assert k >= 0
    # Stamps going backwards: reset (warned), then the buffer fills again from there.
    resets = node.stats()["resets"]
    feed.send(cloud(300, base - 50 * DT))
    assert node.stats()["resets"] == resets + 1
    start = len(poses)
    good = [base + 10 * DT + i * DT for i in range(6)]
    for i, s in enumerate(good):
        feed.send(cloud(400 + i, s))
    graph.spin_until(lambda: len(poses) >= start + 2, 10.0)
    assert [_stamp(m) for m in poses.messages[start:]] == good[4:]


def test_skip_to_newest_never_queues_and_never_encodes_skipped_scans(running, cloud_pub):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    graph, node, est = running
    burst = graph.node.create_publisher(PointCloud2, "/points",
                                        QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    graph.spin_until(lambda: burst.get_subscription_count() > 0, 10.0)
    calls = []
    original = est.code_batch

    def counting(points_list):  # 20 ms a scan: slower than the 100 Hz input even for the pipelined node,
        calls.append(len(points_list))  # whose encoder stage is what takes scans from the input queue
        time.sleep(0.02)
        return original(points_list)

    est.code_batch = counting
    try:
        before = node.stats()
        base = T0 + 200 * 10**9
        for i in range(15):  # 100 Hz: far faster than the model
            burst.publish(pointcloud_to_cdr(cloud(500 + i, base + i * DT)))
            graph.spin_for(0.01)
        graph.spin_until(lambda: node.stats()["frames_in"] >= before["frames_in"] + 15, 10.0)
        graph.spin_until(lambda: node.stats()["processed"] + node.stats()["skipped"]
                         >= node.stats()["frames_in"] - before["frames_in"] + before["processed"]
                         + before["skipped"], 30.0)
        after = node.stats()
    finally:
        est.code_batch = original
        graph.node.destroy_publisher(burst)
    arrived = after["frames_in"] - before["frames_in"]
    processed = after["processed"] - before["processed"]
    skipped = after["skipped"] - before["skipped"]
    assert arrived == 15
    assert processed + skipped == arrived and skipped >= 1
    assert sum(calls) == processed  # each processed scan encoded once, skipped ones never


def test_pipelined_encoder_waits_for_a_slow_denoiser_and_skips_input_instead(running, poses):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    graph, node, est = running
    assert node.params.pipelined and node._denoiser is not None and node._denoiser.is_alive()
    burst = graph.node.create_publisher(PointCloud2, "/points",
                                        QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    graph.spin_until(lambda: burst.get_subscription_count() > 0, 10.0)
    original = est.localize

    def slow(*args, **kwargs):  # the denoiser stage takes 80 ms, the encoder stays fast
        time.sleep(0.08)
        return original(*args, **kwargs)

    for _ in range(30):  # let an earlier test's last tuple finish: no new pose for 0.3 s
        out_before = node.stats()["frames_out"]
        graph.spin_for(0.3)
        if node.stats()["frames_out"] == out_before:
            break
    est.localize = slow
    try:
        before = node.stats()
        start = len(poses)
        base = T0 + 300 * 10**9
        n = 40
        stamps = [base + i * DT // 5 for i in range(n)]  # a 50 Hz sensor: 0.8 s of scans
        for i, stamp in enumerate(stamps):
            burst.publish(pointcloud_to_cdr(cloud(600 + i, stamp)))
            graph.spin_for(0.02)
        graph.spin_until(lambda: (lambda s: s["processed"] + s["skipped"])(node.stats())
                         >= before["processed"] + before["skipped"] + n, 20.0)
        graph.spin_until(lambda: len(poses) > start and _stamp(poses.messages[-1]) == stamps[-1]
                         and (lambda s: s["tuples_done"] == s["tuples_ready"])(node.stats()), 20.0)
        after = node.stats()
    finally:
        est.localize = original
        graph.node.destroy_publisher(burst)
    got = [_stamp(m) for m in poses.messages[start:]]
    processed = after["processed"] - before["processed"]
    skipped = after["skipped"] - before["skipped"]
    assert processed + skipped == n  # every scan was taken or skipped, none is left queued
    # back-pressure: while a tuple waited for the 80 ms denoiser the encoder took no new scan, so the
    # input skipped scans instead of encoding tuples that would only have been replaced
    assert skipped >= 4
    ready = after["tuples_ready"] - before["tuples_ready"]
    assert after["tuples_done"] == after["tuples_ready"] and len(got) == ready  # each one posed
    assert got[-1] == stamps[-1]  # the newest scan is never the one dropped
    assert got == sorted(got) and set(got) <= set(stamps[18:]) and len(got) >= 3


SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample_test"
MOUNT = [0.9, -0.25, 1.7, 0.02, -0.01, 0.35]  # a LiDAR ahead of, beside and above base_link, turned


@pytest.mark.skipif(not SAMPLE.exists(), reason="bags/sample_test is not in this checkout")
def test_node_and_bag_to_poses_publish_the_same_poses_with_a_mount(running, cloud_pub, poses, checkpoint,
                                                                   tmp_path):
    """Issue 13: one Localizer, so the node's poses = bag_to_poses' output (1 mm), mount included."""
    from rclpy.parameter import Parameter

    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.cli import bag_to_poses
    from bevdiffloc_core.pointcloud import make_pointcloud2

    graph, node, _ = running
    params = tmp_path / "robot.yaml"  # the robot's parameter file, read by both
    params.write_text("/**:\n  ros__parameters:\n    base_to_sensor: [" + ", ".join(map(str, MOUNT)) + "]\n"
                      "    num_samples: 8\n    seed: 0\n")
    assert node.set_parameters([Parameter("base_to_sensor", value=MOUNT)])[0].successful
    try:
        with BagReader(SAMPLE) as reader:
            frames = [f for _, f in zip(range(40), reader, strict=False)]
        feed = Feeder(graph, node, cloud_pub)
        start = len(poses)
        for f in frames:
            feed.send(make_pointcloud2(f.points, f.intensity, frame_id=f.frame_id, stamp_ns=f.stamp_ns))
        assert graph.spin_until(lambda: len(poses) >= start + len(frames) - 4, 10.0)
        live = {_stamp(m): m for m in poses.messages[start:]}
    finally:
        node.set_parameters([Parameter("base_to_sensor", value=[0.0] * 6)])
    out = tmp_path / "out"
    rc = bag_to_poses.main([str(SAMPLE), "--out", str(out), "--params-file", str(params), "--checkpoint",
                            str(checkpoint), "--threads", "1", "--no-progress"])
    assert rc == 0
    import csv

    with open(out / "sample_test" / "poses.csv", newline="") as fh:
        offline = {int(r["stamp_ns"]): r for r in csv.DictReader(fh) if r["status"] == "pose"}
    assert len(live) == len(frames) - 4 and set(live) <= set(offline)
    for stamp, m in live.items():
        r = offline[stamp]
        p = m.pose.pose
        assert p.position.x == pytest.approx(float(r["x"]), abs=1e-3)
        assert p.position.y == pytest.approx(float(r["y"]), abs=1e-3)
        yaw = 2 * math.atan2(p.orientation.z, p.orientation.w)
        assert math.remainder(yaw - float(r["yaw"]), 2 * math.pi) == pytest.approx(0.0, abs=1e-4)
        cov = np.array(m.pose.covariance).reshape(6, 6)[np.ix_([0, 1, 5], [0, 1, 5])]
        np.testing.assert_allclose(cov.reshape(-1), [float(r[f"cov_{a}_{b}"]) for a in ("x", "y", "yaw")
                                                     for b in ("x", "y", "yaw")], rtol=1e-3, atol=1e-9)
    # the mount is applied: the CSV's ground truth is base_link's, |mount (x, y)| from the sensor's
    from bevdiffloc_core.geometry import pose2d_of

    with BagReader(SAMPLE) as reader:
        sensor_gt = pose2d_of(reader.pose_at(frames[10].stamp_ns))
    base_gt = [float(offline[frames[10].stamp_ns][k]) for k in ("gt_x", "gt_y")]
    assert math.hypot(base_gt[0] - sensor_gt[0], base_gt[1] - sensor_gt[1]) == pytest.approx(
        math.hypot(MOUNT[0], MOUNT[1]), abs=0.05)


def test_runtime_parameter_updates_are_validated(running):
    from rclpy.parameter import Parameter

    _, node, _ = running
    bad = node.set_parameters([Parameter("steps", value=0)])[0]
    assert not bad.successful and "steps" in bad.reason
    bad = node.set_parameters([Parameter("tuple_tolerance", value=0.5)])[0]
    assert not bad.successful and "tuple_tolerance" in bad.reason
    wrong_type = node.set_parameters([Parameter("num_samples", value="eight")])[0]
    assert not wrong_type.successful
    read_only = node.set_parameters([Parameter("device", value="cuda")])[0]
    assert not read_only.successful
    assert node.params.steps == LocalizerParams().steps and node.params.device == "cpu"
    ok = node.set_parameters([Parameter("steps", value=5)])[0]
    assert ok.successful and node.params.steps == 5 and node.localizer.params.steps == 5
    assert node.set_parameters([Parameter("steps", value=LocalizerParams().steps)])[0].successful


def test_relocalize_service_publishes_on_initialpose_with_more_samples(running, cloud_pub):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from std_srvs.srv import Trigger

    graph, node, _ = running
    initial = Collector(graph, PoseWithCovarianceStamped, "/initialpose")
    client = graph.node.create_client(Trigger, "relocalize")
    assert graph.spin_until(lambda: client.service_is_ready(), 10.0)
    base = T0 + 300 * 10**9
    feed = Feeder(graph, node, cloud_pub)
    for i in range(5):
        feed.send(cloud(600 + i, base + i * DT))
    future = client.call_async(Trigger.Request())
    graph.spin_for(0.2)
    feed.send(cloud(605, base + 5 * DT))
    assert graph.spin_until(future.done, 15.0)
    res = future.result()
    assert res.success, res.message
    assert "16 samples" in res.message
    assert graph.spin_until(lambda: len(initial) >= 1, 5.0)
    assert _stamp(initial.messages[-1]) == base + 5 * DT
    graph.node.destroy_subscription(initial.sub)


def test_publish_initialpose_mirrors_every_pose_when_enabled(running, cloud_pub, poses):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.parameter import Parameter

    graph, node, _ = running
    initial = Collector(graph, PoseWithCovarianceStamped, "/initialpose")
    assert node.set_parameters([Parameter("publish_initialpose", value=True)])[0].successful
    try:
        feed = Feeder(graph, node, cloud_pub)
        base = T0 + 400 * 10**9
        start = len(poses)
        for i in range(6):
            feed.send(cloud(700 + i, base + i * DT))
        graph.spin_until(lambda: len(initial) >= 2 and len(poses) >= start + 2, 5.0)
        assert [_stamp(m) for m in initial.messages] == [_stamp(m) for m in poses.messages[start:]]
        assert [_stamp(m) for m in initial.messages] == [base + 4 * DT, base + 5 * DT]
    finally:
        node.set_parameters([Parameter("publish_initialpose", value=False)])
        graph.node.destroy_subscription(initial.sub)


def test_diagnostics_report_counters(running):
    from diagnostic_msgs.msg import DiagnosticArray

    graph, node, _ = running
    diag = Collector(graph, DiagnosticArray, "/diagnostics")
    assert graph.spin_until(lambda: len(diag) >= 1, 5.0)
    values = {kv.key: kv.value for kv in diag.messages[-1].status[0].values}
    for key in ("frames_in", "frames_out", "skipped", "latency_p50_ms", "latency_p95_ms", "last_confidence"):
        assert key in values
    assert int(values["frames_out"]) >= 1 and int(values["frames_in"]) >= int(values["frames_out"])
    assert "frames in" in node.status_line() and "latency p50" in node.status_line()
    graph.node.destroy_subscription(diag.sub)


def test_executor_offloads_only_the_blocking_service_and_the_heap_is_frozen(running):
    import gc

    from rclpy.callback_groups import ReentrantCallbackGroup
    from rclpy.context import Context
    from std_srvs.srv import Trigger

    from bevdiffloc_ros.executor import LocalizerExecutor

    assert gc.get_freeze_count() > 0  # the running node froze its start-up heap
    graph = running[0]
    ctx = Context()
    import rclpy

    rclpy.init(context=ctx, domain_id=graph.domain_id)
    node = rclpy.create_node("executor_probe", context=ctx)
    ticks, threads, released = [], {}, threading.Event()

    def on_timer():  # must keep running while the service callback blocks
        threads["timer"] = threading.get_ident()
        ticks.append(time.monotonic())
        if len(ticks) >= 5:
            released.set()

    def on_trigger(request, response):  # blocks until the timer has ticked 5 more times
        threads["service"] = threading.get_ident()
        response.success = released.wait(5.0)
        return response

    node.create_timer(0.02, on_timer)
    srv = node.create_service(Trigger, "probe_trigger", on_trigger, callback_group=ReentrantCallbackGroup())
    executor = LocalizerExecutor([srv], logger=node.get_logger(), context=ctx)
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    try:
        client = graph.node.create_client(Trigger, "probe_trigger")
        assert graph.spin_until(client.service_is_ready, 10.0)
        ticks.clear()
        future = client.call_async(Trigger.Request())
        assert graph.spin_until(future.done, 10.0)
        assert future.result().success  # the timer ran on while the service waited
        assert threads["timer"] == spin.ident and threads["service"] != spin.ident
        graph.node.destroy_client(client)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)


# --------------------------------------------------------------------------- --params-file (subprocess)


def _read_log(path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


def test_params_file_is_read_and_bad_values_exit_2(tmp_path, checkpoint):
    from bevdiffloc_ros.procs import REPO_ROOT, ros_env

    env = ros_env(module_domain_id(__name__ + ".params"))
    good = tmp_path / "good.yaml"
    good.write_text(f"/**:\n  ros__parameters:\n    checkpoint: {checkpoint}\n    steps: 3\n"
                    "    map_frame: world\n    warmup: false\n    threads: 1\n"
                    "    base_to_sensor: [0.5, 0.0, 1.8, 0.0, 0.0, 3.14159]\n")
    log = tmp_path / "node.log"
    cmd = [sys.executable, "-m", "bevdiffloc_ros.localizer", "--ros-args",
           "--params-file", str(REPO_ROOT / "config" / "localizer.yaml"), "--params-file", str(good)]
    proc = start_process(cmd, env=env, log_path=log)
    try:
        deadline = time.monotonic() + 60
        while "listening on" not in _read_log(log) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        text = _read_log(log)
        assert "listening on /points" in text, text
    finally:
        rc = stop_process(proc)
    assert rc == 0, _read_log(log)
    assert "steps: 3" in text and "map_frame: 'world'" in text and f"checkpoint: {checkpoint}" in text
    assert "base_to_sensor: [0.5, 0.0, 1.8, 0.0, 0.0, 3.14159]" in text

    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    steps: 0\n")
    res = subprocess.run([sys.executable, "-m", "bevdiffloc_ros.localizer", "--ros-args", "--params-file",
                          str(bad)], env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "parameter steps" in res.stderr
    res = subprocess.run([sys.executable, "-m", "bevdiffloc_ros.localizer", "--ros-args", "-p",
                          "tuple_spacing:=1"], env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "tuple_spacing" in res.stderr
    res = subprocess.run([sys.executable, "-m", "bevdiffloc_ros.localizer", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0 and "tuple_spacing" in res.stdout
