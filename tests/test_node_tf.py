"""TF from the localizer node with odometry (shipped model and map, sample bag, isolated domain): with
odometry that drifts away from the map, published at 50 Hz and 7 ms out of phase with the scans, the
chain map -> odom -> base_link at each scan's stamp is the verified pose (1 mm), map -> odom is
future-dated by transform_tolerance and republished between verified poses, and nothing reaches /tf
before the first verified pose. A second node (the test's) receives it all."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from node_helpers import node_running
from ros_helpers import Collector, RosGraph, module_domain_id

from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT
from bevdiffloc_core.geometry import pose2d_of, se3_from_pose2d, wrap_angle
from bevdiffloc_core.mapping import map_path_for
from bevdiffloc_core.odometry import interpolate_se3
from bevdiffloc_core.pointcloud import make_pointcloud2, pointcloud_to_cdr

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample_test"
MS = 1_000_000
TOLERANCE_S = 0.1
pytestmark = [
    pytest.mark.skipif(not (DEFAULT_CHECKPOINT.is_file() and map_path_for(DEFAULT_CHECKPOINT).is_file()
                            and SAMPLE.is_dir()), reason="shipped model, map or sample bag missing"),
    pytest.mark.skipif(__import__("importlib").util.find_spec("tf2_msgs") is None,
                       reason="tf2_msgs is not installed: make setup builds it into .venv"),
]


def _at(stamps: list[int], poses: list[np.ndarray], t: int) -> np.ndarray:
    """A TF listener's view: the pose at t interpolated between the samples around it."""
    k = int(np.searchsorted(stamps, t, side="right"))
    a = (t - stamps[k - 1]) / (stamps[k] - stamps[k - 1])
    return interpolate_se3(poses[k - 1], poses[k], a)


@pytest.fixture(scope="module")
def running():
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.localizer import load_estimator
    from bevdiffloc_core.params import LocalizerParams

    graph = RosGraph(module_domain_id(__name__), "tf_test_helper")
    with BagReader(SAMPLE) as reader:
        frames = [f for _, f in zip(range(24), reader, strict=False)]
    with node_running(graph, load_estimator(LocalizerParams()), {
            "qos": "reliable", "warmup": False, "odom_topic": "odom",
            "transform_tolerance": TOLERANCE_S}) as node:
        yield graph, node, frames
    graph.shutdown()


def test_map_to_odom_chains_to_the_verified_pose_with_drifting_odometry(running):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from scipy.spatial.transform import Rotation
    from sensor_msgs.msg import PointCloud2
    from tf2_msgs.msg import TFMessage

    from bevdiffloc_ros.tf_output import TF_QOS

    graph, node, frames = running
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    tf = Collector(graph, TFMessage, "/tf", TF_QOS)
    verified = Collector(graph, PoseWithCovarianceStamped, "/verified_pose", reliable)
    clouds = graph.node.create_publisher(PointCloud2, "/points", reliable)
    odom_pub = graph.node.create_publisher(Odometry, "/odom", QoSProfile(depth=50))
    graph.wait_until(lambda: clouds.get_subscription_count() > 0 and odom_pub.get_subscription_count() > 0
                     and node.outputs.tf.pub.get_subscription_count() > 0
                     and node.outputs.verified_pub.get_subscription_count() > 0, 15.0, "the connections")
    # the robot's true path (the bag's poses, interpolated between scans) and an odometry that drifts
    t0 = frames[0].stamp_ns
    scan_stamps = [f.stamp_ns for f in frames]
    truth = [np.asarray(f.pose, dtype=np.float64) for f in frames]

    def odometry_at(t: int) -> np.ndarray:
        tau = (t - t0) / 1e9
        T_map_odom = se3_from_pose2d(0.5 + 0.3 * tau, -0.2 + 0.1 * tau, 0.05 + 0.02 * tau)
        return np.linalg.inv(T_map_odom) @ _at(scan_stamps, truth, t)

    odom_stamps, odom_poses = [], []
    next_odom = t0 + 7 * MS

    def publish_odometry_until(t_end: int) -> None:
        nonlocal next_odom
        while next_odom <= t_end:
            T = odometry_at(next_odom)
            msg = Odometry()
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(next_odom, 1_000_000_000)
            msg.header.frame_id, msg.child_frame_id = "odom", "base_link"
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            p.x, p.y, p.z = (float(v) for v in T[:3, 3])
            q.x, q.y, q.z, q.w = (float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat())
            odom_pub.publish(msg)
            odom_stamps.append(next_odom)
            odom_poses.append(T)
            next_odom += 20 * MS
        newest = odom_stamps[-1]
        graph.wait_until(lambda: node.outputs.tf.odometry.newest_ns == newest, 30.0, "the odometry")

    def send(frame) -> None:
        before = node.stats()["processed"]
        clouds.publish(pointcloud_to_cdr(make_pointcloud2(frame.points, stamp_ns=frame.stamp_ns)))
        graph.wait_until(lambda: node.stats()["processed"] > before and node.stats()["tuples_done"]
                         == node.stats()["tuples_ready"], 60.0, "the scan")

    for k, f in enumerate(frames[:-1]):  # the last frame only bounds the odometry
        publish_odometry_until(frames[k + 1].stamp_ns - 10 * MS)
        send(f)
        if node.stats()["verified"] == 0:
            assert node.outputs.tf.sent == 0  # nothing on /tf before the first verified pose
    n = node.stats()["verified"]
    assert n >= 15
    graph.wait_until(lambda: len(verified) == n, 10.0, "the verified poses")
    tol = round(TOLERANCE_S * 1e9)

    def stamps_on_tf() -> set[int]:
        return {m.transforms[0].header.stamp.sec * 1_000_000_000 + m.transforms[0].header.stamp.nanosec - tol
                for m in list(tf.messages)}

    wanted = {m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in verified.messages}
    graph.wait_until(lambda: wanted <= stamps_on_tf(), 30.0,
                     lambda: f"map -> odom of each verified pose (missing {sorted(wanted - stamps_on_tf())})")
    tied = {}
    for m in tf.messages:
        (tr,) = m.transforms
        assert (tr.header.frame_id, tr.child_frame_id) == ("map", "odom")
        stamp = tr.header.stamp.sec * 1_000_000_000 + tr.header.stamp.nanosec
        q, p = tr.transform.rotation, tr.transform.translation
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        T[:3, 3] = [p.x, p.y, p.z]
        tied.setdefault(stamp - tol, T)
    for m in verified.messages:
        t = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        assert t in tied, "every verified pose has its map -> odom, stamped t + transform_tolerance"
        chain = pose2d_of(tied[t] @ _at(odom_stamps, odom_poses, t))
        q = m.pose.pose.orientation
        pose = [m.pose.pose.position.x, m.pose.pose.position.y, 2 * np.arctan2(q.z, q.w)]
        assert np.hypot(*(chain[:2] - pose[:2])) < 1e-3
        assert abs(wrap_angle(chain[2] - pose[2])) < 1e-4
    # between verified poses the last map -> odom is republished, restamped with the node's clock
    graph.wait_until(lambda: len(tf) >= len(verified.messages) + 2, 10.0,
                     "the republished map -> odom")
    now = node.get_clock().now().nanoseconds
    restamped = [m for m in tf.messages
                 if m.transforms[0].header.stamp.sec * 1_000_000_000 + m.transforms[0].header.stamp.nanosec
                 - tol not in {int(s) for s in scan_stamps}]
    assert restamped and all(abs(m.transforms[0].header.stamp.sec - now / 1e9) < 60 for m in restamped)
