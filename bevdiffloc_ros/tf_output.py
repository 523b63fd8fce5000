"""The node's TF and its map for RViz: what nav2 and RViz expect of a localizer beside them.

**TF** (``publish_tf``): ``tf2_msgs/TFMessage`` on ``/tf`` with ``tf2_ros.TransformBroadcaster``'s QoS
(reliable, keep last 100), from verified poses only (an unverified model pose moves nothing):

* with ``odom_topic`` (nav_msgs/Odometry of ``odom_frame -> base_frame``): ``map -> odom`` =
  ``T_map_base(t) @ inverse(T_odom_base(t))`` at the verified scan's stamp t, the odometry interpolated
  between the two messages around t (``bevdiffloc_core.odometry``; held at most ``odom_max_extrapolation``
  past the newest, else the pose waits for the odometry that covers t). It is stamped t +
  ``transform_tolerance`` (future-dated, as amcl does) and republished at ``tf_rate``, restamped now +
  ``transform_tolerance``, until the next verified pose: the odometry carries the robot meanwhile;
* without odometry: ``map -> base_frame`` at each verified pose, stamped with the scan's stamp, and
  never republished (a stale pose would show a moving robot standing still).

Before the first verified pose nothing is published on ``/tf``.

**The map** (``map_cloud_points`` > 0, with a map): the point map as ``sensor_msgs/PointCloud2`` in
``map_frame`` on ``map_cloud``, sent once with transient-local durability (a late RViz still gets it;
its display must ask for Transient Local), thinned by an even stride to at most ``map_cloud_points``.
"""

from __future__ import annotations

import math
import threading

import numpy as np
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from bevdiffloc_core.geometry import se3_from_pose2d
from bevdiffloc_core.odometry import OdometryBuffer, map_to_odom, se3_of_pose_msg
from bevdiffloc_ros.messages import cloud_message, transform_stamped

__all__ = ["TfOutput", "publish_map_cloud", "thinned", "TF_QOS", "MAP_CLOUD_QOS"]

TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
MAP_CLOUD_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)


def thinned(points: np.ndarray, most: int) -> np.ndarray:
    """Every k-th point, k the least stride that leaves at most ``most``."""
    step = max(1, math.ceil(len(points) / max(1, most)))
    return points[::step]


def publish_map_cloud(node, point_map, frame_id: str, most: int):
    """Send the map once on ``map_cloud`` (transient local); returns the publisher (keep it alive)."""
    from sensor_msgs.msg import PointCloud2

    pub = node.create_publisher(PointCloud2, "map_cloud", MAP_CLOUD_QOS)
    pub.publish(cloud_message(thinned(point_map.points, most), frame_id, node.get_clock().now().nanoseconds))
    return pub


class TfOutput:
    """``/tf`` of the verified poses (module docstring). ``params()`` gives the node's current parameters;
    :meth:`verified` is called with each verified POSE result, from any thread."""

    def __init__(self, node, params, callback_group=None, clock=None) -> None:
        from tf2_msgs.msg import TFMessage

        self._node, self._params, self._type = node, params, TFMessage
        self._lock = threading.Lock()
        self.pub = node.create_publisher(TFMessage, "/tf", TF_QOS)
        self.odometry: OdometryBuffer | None = None
        self._last: np.ndarray | None = None  # T_map_odom
        self._pending: tuple[int, np.ndarray] | None = None  # (stamp, T_map_base) waiting for odometry
        self.sent = 0
        self._warned_child = False
        p = params()
        if p.odom_topic:
            from nav_msgs.msg import Odometry

            self.odometry = OdometryBuffer(p.odom_max_extrapolation)
            self.subscription = node.create_subscription(Odometry, p.odom_topic, self._on_odometry,
                                                         QoSProfile(depth=50), callback_group=callback_group)
            self.timer = node.create_timer(1.0 / p.tf_rate, self._republish, callback_group=callback_group,
                                           clock=clock)

    def verified(self, result) -> None:
        T_map_base = se3_from_pose2d(*(float(v) for v in result.pose))
        p = self._params()
        if self.odometry is None:
            self._send(T_map_base, p.map_frame, p.base_frame, result.stamp_ns)
            return
        with self._lock:
            T_odom_base = self.odometry.at(result.stamp_ns)
            if T_odom_base is None:
                self._pending = (int(result.stamp_ns), T_map_base)
                return
            self._pending = None
            self._update(map_to_odom(T_map_base, T_odom_base), result.stamp_ns)

    def _on_odometry(self, msg) -> None:
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        base = self._params().base_frame
        if msg.child_frame_id not in ("", base) and not self._warned_child:
            self._warned_child = True
            self._node.get_logger().warning(
                f"odometry on {self.subscription.topic_name} is of frame {msg.child_frame_id!r}, not "
                f"base_frame {base!r}: map -> odom assumes it moves base_frame; set base_frame or remap")
        with self._lock:
            self.odometry.add(stamp, se3_of_pose_msg(msg.pose.pose))
            if self._pending is not None:
                t, T_map_base = self._pending
                T_odom_base = self.odometry.at(t)
                if T_odom_base is not None:
                    self._pending = None
                    self._update(map_to_odom(T_map_base, T_odom_base), t)

    def _update(self, T_map_odom: np.ndarray, stamp_ns: int) -> None:
        p = self._params()
        self._last = T_map_odom
        self._send(T_map_odom, p.map_frame, p.odom_frame, int(stamp_ns) + round(p.transform_tolerance * 1e9))

    def _republish(self) -> None:
        with self._lock:
            if self._last is None:
                return
            p = self._params()
            now = self._node.get_clock().now().nanoseconds
            self._send(self._last, p.map_frame, p.odom_frame, now + round(p.transform_tolerance * 1e9))

    def _send(self, T: np.ndarray, parent: str, child: str, stamp_ns: int) -> None:
        self.pub.publish(self._type(transforms=[transform_stamped(T, parent, child, stamp_ns)]))
        self.sent += 1
