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
from node_helpers import Feeder, features, matched, stamp_of
from ros_helpers import Collector, module_domain_id, start_process, stop_process

from bevdiffloc_core.params import LocalizerParams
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



@pytest.fixture(scope="module")
def cloud_pub(running):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    graph, node, _ = running
    pub = graph.node.create_publisher(PointCloud2, "/points", QoSProfile(depth=10,
                                                                         reliability=ReliabilityPolicy.RELIABLE))
    graph.wait_until(lambda: pub.get_subscription_count() > 0, 60.0, "the node to subscribe to /points")
    return pub


def test_node_poses_match_the_estimator_on_the_same_tuples(running, cloud_pub, poses):
    graph, node, est = running
    feed = Feeder(graph, node, cloud_pub)
    base = T0
    clouds = [cloud(100 + i, base + i * DT) for i in range(7)]
    start = len(poses)
    for c in clouds:
        feed.send(c)
    graph.wait_until(lambda: len(poses) >= start + 3, 60.0, "the 3 poses")
    got = poses.messages[start:]
    assert [stamp_of(m) for m in got] == [base + i * DT for i in (4, 5, 6)]
    feats = features(est, clouds)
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
    graph.wait_until(lambda: len(poses) >= start + 2, 60.0, "the 2 poses")
    assert [stamp_of(m) for m in poses.messages[start:]] == good[4:]


SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample_test"
MOUNT = [0.9, -0.25, 1.7, 0.02, -0.01, 0.35]  # a LiDAR ahead of, beside and above base_link, turned


@pytest.mark.skipif(not SAMPLE.exists(), reason="bags/sample_test is not in this checkout")
def test_node_and_bag_to_poses_publish_the_same_poses_with_a_mount(running, cloud_pub, poses, node_checkpoint,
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
        graph.wait_until(lambda: len(poses) >= start + len(frames) - 4, 60.0, "a pose for every full tuple")
        live = {stamp_of(m): m for m in poses.messages[start:]}
    finally:
        node.set_parameters([Parameter("base_to_sensor", value=[0.0] * 6)])
    out = tmp_path / "out"
    rc = bag_to_poses.main([str(SAMPLE), "--out", str(out), "--params-file", str(params), "--checkpoint",
                            str(node_checkpoint), "--threads", "1", "--no-progress"])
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
    """The service answers with the first scan localised after the request reached the node (with
    relocalize_samples), published on initialpose; scans are fed until it answers, so the test does not
    depend on when the request lands."""
    import re

    from geometry_msgs.msg import PoseWithCovarianceStamped
    from std_srvs.srv import Trigger

    graph, node, _ = running
    initial = matched(graph, Collector(graph, PoseWithCovarianceStamped, "/initialpose"))
    client = graph.node.create_client(Trigger, "relocalize")
    graph.wait_until(client.service_is_ready, 60.0, "the relocalize service")
    base = T0 + 300 * 10**9
    feed = Feeder(graph, node, cloud_pub)
    try:
        for i in range(5):  # a full tuple from the 5th scan on, published on /pose only
            feed.send(cloud(600 + i, base + i * DT))
        assert len(initial) == 0
        future = client.call_async(Trigger.Request())
        sent = []
        deadline = time.monotonic() + 120.0
        while not future.done():
            assert time.monotonic() < deadline, f"relocalize did not answer; {len(sent)} scans sent since"
            sent.append(base + (5 + len(sent)) * DT)
            feed.send(cloud(605 + len(sent), sent[-1]))
        res = future.result()
        assert res.success, res.message
        assert "16 samples" in res.message
        served = int(re.search(r"at stamp (\d+) ns", res.message).group(1))
        assert served in sent  # a scan that arrived after the call
        graph.wait_until(lambda: len(initial) >= 1, 60.0, "the relocalised pose on /initialpose")
        assert [stamp_of(m) for m in initial.messages] == [served]  # that scan's pose, and only it
    finally:
        graph.node.destroy_client(client)
        graph.node.destroy_subscription(initial.sub)


def test_publish_initialpose_mirrors_every_pose_when_enabled(running, cloud_pub, poses):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.parameter import Parameter

    graph, node, _ = running
    initial = matched(graph, Collector(graph, PoseWithCovarianceStamped, "/initialpose"))
    assert node.set_parameters([Parameter("publish_initialpose", value=True)])[0].successful
    try:
        feed = Feeder(graph, node, cloud_pub)
        base = T0 + 400 * 10**9
        start = len(poses)
        for i in range(6):
            feed.send(cloud(700 + i, base + i * DT))
        graph.wait_until(lambda: len(initial) >= 2 and len(poses) >= start + 2, 60.0,
                         "2 poses on both topics")
        assert [stamp_of(m) for m in initial.messages] == [stamp_of(m) for m in poses.messages[start:]]
        assert [stamp_of(m) for m in initial.messages] == [base + 4 * DT, base + 5 * DT]
    finally:
        node.set_parameters([Parameter("publish_initialpose", value=False)])
        graph.node.destroy_subscription(initial.sub)


def test_diagnostics_report_counters(running):
    from diagnostic_msgs.msg import DiagnosticArray

    graph, node, _ = running
    diag = matched(graph, Collector(graph, DiagnosticArray, "/diagnostics"))
    graph.wait_until(lambda: len(diag) >= 1, 60.0, "a /diagnostics message")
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
        graph.wait_until(client.service_is_ready, 60.0, "the probe service")
        ticks.clear()
        future = client.call_async(Trigger.Request())
        graph.wait_until(future.done, 60.0, "the probe service's answer")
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


def test_params_file_is_read_and_bad_values_exit_2(tmp_path, node_checkpoint):
    from bevdiffloc_ros.procs import REPO_ROOT, ros_env

    env = ros_env(module_domain_id(__name__ + ".params"))
    good = tmp_path / "good.yaml"
    good.write_text(f"/**:\n  ros__parameters:\n    checkpoint: {node_checkpoint}\n    steps: 3\n"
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
    assert "steps: 3" in text and "map_frame: 'world'" in text and f"checkpoint: {node_checkpoint}" in text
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
