"""The node's ROS messages: the pose, the hypotheses, the diagnostics, TF transforms and the map cloud."""

from __future__ import annotations

from bevdiffloc_core.pose_output import yaw_quaternion

__all__ = ["pose_message", "hypotheses_message", "diagnostics_message", "transform_stamped", "cloud_message"]

_NS = 1_000_000_000


def _header(msg, stamp_ns: int, frame_id: str) -> None:
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), _NS)
    msg.header.frame_id = frame_id


def _set_pose(pose, x: float, y: float, yaw: float) -> None:
    pose.position.x, pose.position.y, pose.position.z = float(x), float(y), 0.0
    o = pose.orientation
    o.x, o.y, o.z, o.w = yaw_quaternion(float(yaw))


def pose_message(outcome, frame_id: str):
    """geometry_msgs/PoseWithCovarianceStamped of a POSE result, stamped with the scan's stamp."""
    from geometry_msgs.msg import PoseWithCovarianceStamped

    msg = PoseWithCovarianceStamped()
    _header(msg, outcome.stamp_ns, frame_id)
    _set_pose(msg.pose.pose, *outcome.pose)
    msg.pose.covariance = [float(v) for v in outcome.covariance.reshape(-1)]
    return msg


def hypotheses_message(outcome, frame_id: str):
    """geometry_msgs/PoseArray of the hypotheses the global step registered (base frame, ranked)."""
    from geometry_msgs.msg import Pose, PoseArray

    msg = PoseArray()
    _header(msg, outcome.stamp_ns, frame_id)
    poses = []
    for x, y, yaw in outcome.hypotheses:
        p = Pose()
        _set_pose(p, x, y, yaw)
        poses.append(p)
    msg.poses = poses
    return msg


def diagnostics_message(name: str, hardware_id: str, level: str, message: str, values: dict, stamp):
    """diagnostic_msgs/DiagnosticArray with one status (``level`` "ok" or a warning)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus(name=name, hardware_id=hardware_id, message=message)
    status.level = DiagnosticStatus.OK if level == "ok" else DiagnosticStatus.WARN
    status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = stamp
    return msg


def transform_stamped(T, parent: str, child: str, stamp_ns: int):
    """geometry_msgs/TransformStamped of the 4 x 4 ``T`` (child pose in parent)."""
    from geometry_msgs.msg import TransformStamped
    from scipy.spatial.transform import Rotation

    msg = TransformStamped()
    _header(msg, stamp_ns, parent)
    msg.child_frame_id = child
    t = msg.transform.translation
    t.x, t.y, t.z = (float(v) for v in T[:3, 3])
    q = msg.transform.rotation
    q.x, q.y, q.z, q.w = (float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat())
    return msg


def cloud_message(points, frame_id: str, stamp_ns: int):
    """sensor_msgs/PointCloud2 of points (N, 3) float32: fields x, y, z, dense, little-endian."""
    import numpy as np
    from sensor_msgs.msg import PointCloud2, PointField

    pts = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 3)
    msg = PointCloud2()
    _header(msg, stamp_ns, frame_id)
    msg.height, msg.width = 1, len(pts)
    msg.fields = [PointField(name=n, offset=4 * k, datatype=PointField.FLOAT32, count=1)
                  for k, n in enumerate("xyz")]
    msg.is_bigendian, msg.point_step, msg.row_step, msg.is_dense = False, 12, 12 * len(pts), True
    msg.data = pts.tobytes()
    return msg
