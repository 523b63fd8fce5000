"""Odometry for the ``map -> odom`` transform: the robot's ``T_odom_base`` at a scan's stamp, and the
transform that puts the odometry frame where a verified pose says the robot is.

A localizer that sits beside odometry (nav2, amcl's place) publishes ``T_map_odom = T_map_base(t) @
inverse(T_odom_base(t))`` at each verified pose's stamp t, so that ``map -> odom -> base_link`` at t is
the verified pose and odometry carries the robot between verified poses. :class:`OdometryBuffer` holds the
recent odometry and gives ``T_odom_base(t)``: interpolated between the two messages around t
(translation linearly, rotation by slerp); past the newest message by at most ``max_extrapolation_s``
the newest is held (never extrapolated); further past it, None (the caller waits for odometry that
covers t).
"""

from __future__ import annotations

import bisect
from collections import deque

import numpy as np

__all__ = ["OdometryBuffer", "interpolate_se3", "map_to_odom", "se3_of_pose_msg"]


def interpolate_se3(T0: np.ndarray, T1: np.ndarray, a: float) -> np.ndarray:
    """The pose a of the way from T0 to T1 (a in [0, 1]): translation linear, rotation slerp."""
    from scipy.spatial.transform import Rotation, Slerp

    out = np.eye(4)
    out[:3, 3] = (1.0 - a) * T0[:3, 3] + a * T1[:3, 3]
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
    out[:3, :3] = slerp([a]).as_matrix()[0]
    return out


def se3_of_pose_msg(pose) -> np.ndarray:
    """4 x 4 of a geometry_msgs/Pose (position, orientation quaternion)."""
    from scipy.spatial.transform import Rotation

    q = pose.orientation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return T


def map_to_odom(T_map_base: np.ndarray, T_odom_base: np.ndarray) -> np.ndarray:
    """``T_map_odom`` such that ``T_map_odom @ T_odom_base == T_map_base``."""
    return np.asarray(T_map_base, dtype=np.float64) @ np.linalg.inv(np.asarray(T_odom_base, dtype=np.float64))


class OdometryBuffer:
    """The last ``size`` odometry poses ``T_odom_base`` by stamp (ns), oldest first (module docstring).
    A stamp at or before the newest empties the buffer first (a replay restarted, a clock jump)."""

    def __init__(self, max_extrapolation_s: float = 0.05, size: int = 2000) -> None:
        self.max_extrapolation_ns = int(round(max_extrapolation_s * 1e9))
        self._stamps: deque[int] = deque(maxlen=size)
        self._poses: deque[np.ndarray] = deque(maxlen=size)

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def newest_ns(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    def add(self, stamp_ns: int, T_odom_base: np.ndarray) -> None:
        stamp_ns = int(stamp_ns)
        if self._stamps and stamp_ns <= self._stamps[-1]:
            self._stamps.clear()
            self._poses.clear()
        self._stamps.append(stamp_ns)
        self._poses.append(np.asarray(T_odom_base, dtype=np.float64))

    def at(self, stamp_ns: int) -> np.ndarray | None:
        """``T_odom_base`` at ``stamp_ns``, or None: no odometry yet, the stamp is older than the buffer,
        or it lies more than ``max_extrapolation`` past the newest message (odometry has not caught up)."""
        if not self._stamps:
            return None
        t = int(stamp_ns)
        newest = self._stamps[-1]
        if t >= newest:
            return self._poses[-1].copy() if t - newest <= self.max_extrapolation_ns else None
        k = bisect.bisect_right(self._stamps, t)  # stamps[k - 1] <= t < stamps[k]
        if k == 0:
            return None
        t0, t1 = self._stamps[k - 1], self._stamps[k]
        return interpolate_se3(self._poses[k - 1], self._poses[k], (t - t0) / (t1 - t0))
