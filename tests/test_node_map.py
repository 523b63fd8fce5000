"""The localizer node with the shipped model and its map (in this process, isolated domain): verified
poses on ``pose`` and ``verified_pose``, the hypotheses as a PoseArray, diagnostics that say verified /
tracking with the inlier ratio, and ``relocalize`` forcing a global step while a track is held."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from node_helpers import node_running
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
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.localizer import load_estimator
    from bevdiffloc_core.params import LocalizerParams

    graph = RosGraph(module_domain_id(__name__), "map_test_helper")
    with BagReader(SAMPLE) as reader:
        frames = [f for _, f in zip(range(40), reader, strict=False)]
    with node_running(graph, load_estimator(LocalizerParams()),
                      {"qos": "reliable", "diagnostics_period": 0.2, "warmup": False}) as node:
        yield graph, node, frames
    graph.shutdown()


def test_verified_poses_hypotheses_diagnostics_and_relocalize(running):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_srvs.srv import Trigger

    graph, node, frames = running
    # the shipped map (1.96 M points, a target of 527 k) is built in the map's process; the node let its
    # own copy of the points go once it had published them
    assert node.verifier is not None and node.verifier.matcher.target_points > 500_000
    assert node.params.map_process and len(node.verifier.matcher.map) == 0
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

    have_tf = importlib.util.find_spec("tf2_msgs") is not None
    if have_tf:
        from tf2_msgs.msg import TFMessage

        from bevdiffloc_ros.tf_output import TF_QOS

        tf = Collector(graph, TFMessage, "/tf", TF_QOS)
        graph.wait_until(lambda: node.outputs.tf.pub.get_subscription_count() > 0, 15.0, "the /tf subscriber")
    for f in frames[:25]:
        send(f)
        if have_tf and node.stats()["verified"] == 0:
            assert node.outputs.tf.sent == 0  # nothing on /tf before the first verified pose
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
    if have_tf:  # no odometry: map -> base_link at each verified pose, its stamp, never republished
        assert graph.spin_until(lambda: len(tf) == len(verified), 30.0), (len(tf), len(verified))
        for m, t in zip(verified.messages, tf.messages, strict=True):
            (tr,) = t.transforms
            assert (tr.header.frame_id, tr.child_frame_id) == ("map", "base_link")
            assert tr.header.stamp == m.header.stamp
            assert (tr.transform.translation.x, tr.transform.translation.y) == pytest.approx(
                (m.pose.pose.position.x, m.pose.pose.position.y), abs=1e-9)
            q, r = tr.transform.rotation, m.pose.pose.orientation  # q and -q are one rotation
            assert abs(q.x * r.x + q.y * r.y + q.z * r.z + q.w * r.w) == pytest.approx(1.0, abs=1e-9)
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


def test_the_map_arrives_once_to_a_late_subscriber(running):
    """map_cloud: the shipped map at the default size, transient local, so an RViz started later gets it."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from bevdiffloc_core.params import LocalizerParams
    from bevdiffloc_core.pointcloud import read_xyz
    from bevdiffloc_ros.tf_output import thinned

    graph, node, _ = running
    late = Collector(graph, PointCloud2, "/map_cloud", QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    graph.wait_until(lambda: len(late) == 1, 30.0, "the map cloud")
    msg = late.messages[0]
    most = LocalizerParams().map_cloud_points
    from bevdiffloc_core.mapping import PointMap

    expected = thinned(PointMap.load(node.verifier.path).points, most)  # the node let its copy go
    assert msg.header.frame_id == "map" and 0.5 * most < msg.width * msg.height <= most
    np.testing.assert_array_equal(read_xyz(msg), expected)
    graph.spin_for(0.5)  # nothing more comes: it is sent once
    assert len(late) == 1
