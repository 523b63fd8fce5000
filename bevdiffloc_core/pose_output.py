"""Pose output: the sensor's (x, y, yaw) as the published pose of the base frame, with its flags and its
ROS covariance. One copy of the rule for the model's pose and for a verified registration.

The estimator and the map give the sensor's pose in the map frame; :class:`PoseOutput` moves it to the
base frame through ``base_to_sensor`` with its covariance (:func:`sensor_to_base`), flags it
``out_of_bounds`` / ``low_confidence`` (flagged covariances times ``flag_covariance_scale``) and
expands it to the ROS 6 x 6 covariance (:func:`covariance6`). A pose that is not finite is refused
(``non_finite_pose``), as is a model that did not run or raised (``estimator_error``).
"""

from __future__ import annotations

import math

import numpy as np

from bevdiffloc_core.estimates import PoseEstimate
from bevdiffloc_core.geometry import euler_to_matrix, inv_se3, pose2d_of, se3, se3_from_pose2d, wrap_angle
from bevdiffloc_core.result import ESTIMATOR_ERROR, NON_FINITE_POSE, POSE, REJECTED, Result

__all__ = ["PoseOutput", "covariance6", "sensor_to_base", "yaw_quaternion", "extrinsic"]


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` radians about z (w >= 0 for yaw in (-pi, pi])."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def covariance6(cov3: np.ndarray, unknown_variance: float = 1.0e6) -> np.ndarray:
    """3 x 3 covariance of (x, y, yaw) -> 6 x 6 of (x, y, z, roll, pitch, yaw) (ROS order).

    Rows/columns 0, 1, 5 take the symmetrised (x, y, yaw) block with its cross terms; z, roll and
    pitch are not estimated and get ``unknown_variance`` on the diagonal (the ROS convention for
    "unknown"), so the result is positive definite whenever ``cov3`` is.
    """
    c = np.asarray(cov3, dtype=np.float64).reshape(3, 3)
    out = np.zeros((6, 6))
    idx = np.array([0, 1, 5])
    out[np.ix_(idx, idx)] = 0.5 * (c + c.T)
    for k in (2, 3, 4):
        out[k, k] = unknown_variance
    return out


def sensor_to_base(x: float, y: float, yaw: float, cov3: np.ndarray, T_sensor_base: np.ndarray,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Planar pose (m, m, rad) + 3 x 3 covariance of the sensor -> those of the base frame (map frame).

    T_map_base = T_map_sensor @ T_sensor_base, with T_map_sensor the planar pose (x, y, yaw);
    the result is projected to (x, y, yaw). The covariance is propagated to first order:
    J = d(x_b, y_b, yaw_b)/d(x, y, yaw) = [[1, 0, -s dx - c dy], [0, 1, c dx - s dy], [0, 0, 1]]
    with (dx, dy) the base origin in the sensor frame and c, s = cos, sin(yaw).
    """
    pose = pose2d_of(se3_from_pose2d(x, y, yaw) @ T_sensor_base)
    dx, dy = float(T_sensor_base[0, 3]), float(T_sensor_base[1, 3])
    c, s = math.cos(yaw), math.sin(yaw)
    J = np.array([[1.0, 0.0, -s * dx - c * dy], [0.0, 1.0, c * dx - s * dy], [0.0, 0.0, 1.0]])
    pose[2] = float(wrap_angle(pose[2]))
    return pose, J @ np.asarray(cov3, dtype=np.float64) @ J.T


def extrinsic(base_to_sensor) -> np.ndarray:
    """``T_sensor_base`` (4 x 4) of the ``base_to_sensor`` parameter [x, y, z, roll, pitch, yaw]."""
    x, y, z, roll, pitch, yaw = (float(v) for v in base_to_sensor)
    return inv_se3(se3(euler_to_matrix(roll, pitch, yaw), [x, y, z]))


class PoseOutput:
    """The published pose of a scan from the sensor's pose (module docstring)."""

    def __init__(self, params) -> None:
        self.configure(params)

    def configure(self, params) -> None:
        self.params = params
        self.T_sensor_base = extrinsic(params.base_to_sensor)

    def to_base(self, pose3) -> np.ndarray:
        """Sensor (x, y, yaw) -> base-frame (x, y, yaw)."""
        x, y, yaw = (float(v) for v in pose3)
        return sensor_to_base(x, y, yaw, np.zeros((3, 3)), self.T_sensor_base)[0]

    def ground_truth(self, frame) -> np.ndarray | None:
        """Base-frame (x, y, yaw) of a frame's ``T_map_sensor`` (``frame.pose``), or None."""
        if frame.pose is None:
            return None
        return pose2d_of(np.asarray(frame.pose, dtype=np.float64) @ self.T_sensor_base)

    def model(self, out: Result, est) -> Result:
        """The model's PoseEstimate (or the ValueError it raised, or None when it did not run) -> POSE
        (base frame, flags, covariance) or REJECTED."""
        p = self.params
        if est is None:
            out.kind, out.reason, out.detail = REJECTED, ESTIMATOR_ERROR, "the model did not run"
            return out
        if isinstance(est, ValueError):
            out.kind, out.reason, out.detail = REJECTED, ESTIMATOR_ERROR, str(est)
            return out
        cov3 = np.asarray(est.covariance, dtype=np.float64)
        vals = np.array([est.x, est.y, est.yaw], dtype=np.float64)
        if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(cov3))):
            out.kind, out.reason = REJECTED, NON_FINITE_POSE
            out.detail = (f"the model returned x={est.x} y={est.y} yaw={est.yaw}, covariance finite: "
                          f"{bool(np.all(np.isfinite(cov3)))}; nothing published")
            return out
        flags = []
        if not est.in_bounds:
            flags.append("out_of_bounds")
        if est.confidence < p.confidence_threshold:
            flags.append("low_confidence")
        if not self._publish(out, est, cov3, tuple(flags)):
            out.kind, out.reason, out.detail = REJECTED, NON_FINITE_POSE, "the covariance overflowed"
        return out

    def verified(self, out: Result, verdict, in_bounds: bool) -> Result:
        """A verified registration (``mapping.Verdict``) -> POSE; ``in_bounds``: inside the trained area."""
        x, y, yaw = (float(a) for a in verdict.pose)
        est = PoseEstimate(x=x, y=y, yaw=yaw, covariance=verdict.cov3, confidence=float(verdict.inlier_ratio),
                           samples=np.zeros((0, 3)), in_bounds=in_bounds)
        if not self._publish(out, est, verdict.cov3, () if in_bounds else ("out_of_bounds",)):
            out.kind, out.reason, out.detail = REJECTED, NON_FINITE_POSE, "the covariance overflowed"
            return out
        out.verified, out.inlier_ratio, out.source = True, float(verdict.inlier_ratio), verdict.source
        return out

    def _publish(self, out: Result, est, cov3: np.ndarray, flags: tuple[str, ...]) -> bool:
        p = self.params
        pose, cov_b = sensor_to_base(est.x, est.y, est.yaw, cov3, self.T_sensor_base)
        cov6 = covariance6(cov_b * p.flag_covariance_scale if flags else cov_b, p.unknown_variance)
        if not np.all(np.isfinite(cov6)):
            return False
        out.kind, out.reason, out.estimate = POSE, None, est
        out.pose, out.cov3, out.covariance, out.flags = pose, cov_b, cov6, flags
        return True
