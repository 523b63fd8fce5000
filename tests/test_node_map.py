"""The localizer node with the shipped model and its map (in this process, isolated domain): verified
poses on ``pose`` and ``verified_pose``, the hypotheses as a PoseArray, diagnostics that say verified /
tracking with the inlier ratio, and ``relocalize`` forcing a global step while a track is held."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from ros_helpers import Collector, RosGraph, module_domain_id

from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT
from bevdiffloc_core.mapping import map_path_for
from bevdiffloc_core.pointcloud import make_pointcloud2, pointcloud_to_cdr

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample_test"
pytestmark = pytest.mark.skipif(not (DEFAULT_CHECKPOINT.is_file()
                                     and map_path_for(DEFAULT_CHECKPOINT).is_file()
                                     and SAMPLE.is_dir()), reason="shipped model, map or sample bag missing")


@pytest.fixture(scope="module")
def running():
    from rclpy.parameter import Parameter

    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.localizer import load_estimator
    from bevdiffloc_core.params import LocalizerParams
    from bevdiffloc_ros.executor import make_executor
    from bevdiffloc_ros.localizer import LocalizerNode

    torch.set_num_threads(1)
    graph = RosGraph(module_domain_id(__name__), "map_test_helper")
    est = load_estimator(LocalizerParams())
    node = LocalizerNode(estimator=est, context=graph.context, parameter_overrides=[
        Parameter("qos", value="reliable"), Parameter("diagnostics_period", value=0.2),
        Parameter("warmup", value=False)])
    executor = make_executor(node, context=graph.context)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    with BagReader(SAMPLE) as reader:
        frames = [f for _, f in zip(range(40), reader, strict=False)]
    yield graph, node, frames
    executor.shutdown()
    node.destroy_node()
    graph.shutdown()


def test_verified_poses_hypotheses_diagnostics_and_relocalize(running):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_srvs.srv import Trigger

    graph, node, frames = running
    assert node.verifier is not None and len(node.verifier.matcher.map) > 1_000_000
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    poses = Collector(graph, PoseWithCovarianceStamped, "/pose", reliable)
    verified = Collector(graph, PoseWithCovarianceStamped, "/verified_pose", reliable)
    hyps = Collector(graph, PoseArray, "/hypotheses")
    diag = Collector(graph, DiagnosticArray, "/diagnostics")
    pub = graph.node.create_publisher(PointCloud2, "/points", reliable)
    assert graph.spin_until(lambda: pub.get_subscription_count() > 0, 15.0)

    def send(frame) -> None:
        before = node.stats()
        pub.publish(pointcloud_to_cdr(make_pointcloud2(frame.points, stamp_ns=frame.stamp_ns)))
        assert graph.spin_until(lambda: node.stats()["processed"] > before["processed"]
                                and node.stats()["tuples_done"] == node.stats()["tuples_ready"], 60.0)

    for f in frames[:25]:
        send(f)
    assert graph.spin_until(lambda: len(poses) >= 21 and len(verified) >= 19, 10.0), (len(poses),
                                                                                      len(verified))
    truth = {f.stamp_ns: f.pose for f in frames}
    for m in verified.messages:
        stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        T = truth[stamp]
        assert np.hypot(m.pose.pose.position.x - T[0, 3], m.pose.pose.position.y - T[1, 3]) < 0.5
        cov = np.array(m.pose.covariance).reshape(6, 6)
        assert 0 < cov[0, 0] < 0.25 and np.all(np.linalg.eigvalsh(cov) > 0)  # a registration's few cm
    assert len(hyps) >= 1 and len(hyps.messages[0].poses) >= 1  # the global step that started the track
    assert graph.spin_until(lambda: len(verified) == node.stats()["verified"], 5.0)  # one message each
    s = node.stats()
    assert s["tracking"] >= 15 and s["global_steps"] >= 1
    assert graph.spin_until(lambda: any("verified" in st.message for m in diag.messages for st in m.status),
                            5.0)
    keys = {kv.key for m in diag.messages for st in m.status for kv in st.values}
    assert {"verified", "unverified", "tracking", "last_inlier_ratio", "last_mode"} <= keys

    # relocalize: the next scan gets a global step although the track is fine
    client = graph.node.create_client(Trigger, "relocalize")
    assert graph.spin_until(lambda: client.service_is_ready(), 10.0)
    steps = node.stats()["global_steps"]
    future = client.call_async(Trigger.Request())
    assert graph.spin_until(lambda: node._request is not None, 10.0)  # the service holds the request
    send(frames[25])
    assert graph.spin_until(future.done, 30.0)
    assert future.result().success and "verified by the map" in future.result().message
    assert node.stats()["global_steps"] == steps + 1
