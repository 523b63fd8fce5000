"""The node's ROS messages of a ``Result``: the pose, the hypotheses and the diagnostics."""

from __future__ import annotations

from bevdiffloc_core.pose_output import yaw_quaternion

__all__ = ["pose_message", "hypotheses_message", "diagnostics_message"]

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
