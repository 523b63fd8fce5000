"""Everything the node publishes about a scan's pose: ``pose``, ``verified_pose``, ``initialpose_topic``,
``hypotheses``, TF (``tf_output.TfOutput``) and, once, the map (``map_cloud``)."""

from __future__ import annotations

from rclpy.qos import QoSProfile, ReliabilityPolicy

from bevdiffloc_ros.messages import hypotheses_message, pose_message
from bevdiffloc_ros.tf_output import TfOutput, publish_map_cloud

__all__ = ["NodeOutputs"]


def _reliable(depth: int) -> QoSProfile:
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


class NodeOutputs:
    """The node's publishers of poses. ``params()`` gives the node's current parameters; ``verifier``
    the map's MapVerifier or None; ``group`` and ``clock`` run the TF republish timer."""

    def __init__(self, node, params, verifier, group=None, clock=None) -> None:
        from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped

        p, self._params = params(), params
        self.pose_pub = node.create_publisher(PoseWithCovarianceStamped, p.output_topic, _reliable(10))
        self.initialpose_pub = node.create_publisher(PoseWithCovarianceStamped, p.initialpose_topic,
                                                     _reliable(1))
        self.verified_pub = node.create_publisher(PoseWithCovarianceStamped, "verified_pose", _reliable(10))
        self.hypotheses_pub = node.create_publisher(PoseArray, "hypotheses", QoSProfile(depth=5))
        self.tf: TfOutput | None = None
        if p.publish_tf:
            try:
                self.tf = TfOutput(node, params, group, clock)
            except ImportError as exc:  # tf2_msgs is built by make setup, or comes with a ROS install
                node.get_logger().warning(f"TF is off: {exc}; run make setup (it builds tf2_msgs into the "
                                          f"venv) or source a ROS 2 Jazzy install")
        self.map_cloud_pub = None
        if verifier is not None and p.map_cloud_points > 0:
            self.map_cloud_pub = publish_map_cloud(node, verifier.matcher.map, p.map_frame,
                                                   p.map_cloud_points)

    def publish(self, outcome, initialpose: bool = False) -> None:
        """A POSE result on its topics (and ``initialpose_topic`` when asked or ``publish_initialpose``)."""
        p = self._params()
        msg = pose_message(outcome, p.map_frame)
        self.pose_pub.publish(msg)
        if p.publish_initialpose or initialpose:
            self.initialpose_pub.publish(msg)
        if outcome.verified:
            self.verified_pub.publish(msg)
            if self.tf is not None:
                self.tf.verified(outcome)
        if outcome.hypotheses is not None:
            self.hypotheses_pub.publish(hypotheses_message(outcome, p.map_frame))
