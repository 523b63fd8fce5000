"""Rigid-body helpers: SE(3)/SE(2), quaternions, yaw on the circle, NED <-> ENU.

Conventions (REP 103): right-handed, metres, radians. Quaternions are (x, y, z, w) like ROS
messages and scipy. A pose is a 4 x 4 homogeneous matrix T_map_frame that maps points from the
frame into the map: p_map = R @ p_frame + t. Rotation math uses scipy's Rotation/Slerp.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

__all__ = [
    "wrap_angle",
    "angle_diff",
    "circular_mean",
    "euler_to_matrix",
    "se3",
    "inv_se3",
    "quat_to_matrix",
    "matrix_to_quat",
    "yaw_of",
    "pose2d_of",
    "se3_from_pose2d",
    "interpolate_poses",
    "NED_TO_ENU",
    "ned_pose_to_enu",
    "FRD_TO_FLU",
]

# Position change of basis NED -> ENU: (n, e, d) -> (e, n, -d).
NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# Body forward-right-down -> forward-left-up: (x, y, z) -> (x, -y, -z).
FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])


def wrap_angle(a):
    """Wrap angle(s) in radians to (-pi, pi], the project's yaw convention (docs/ARCHITECTURE.md)."""
    return np.pi - (np.pi - np.asarray(a)) % (2.0 * np.pi)


def angle_diff(a, b):
    """Signed smallest difference a - b on the circle, radians in (-pi, pi]."""
    return wrap_angle(np.asarray(a) - np.asarray(b))


def circular_mean(angles, axis=None, weights=None):
    """Mean direction of angles (radians) via the mean of unit vectors."""
    angles = np.asarray(angles)
    w = np.ones_like(angles) if weights is None else np.asarray(weights)
    return np.arctan2((w * np.sin(angles)).sum(axis=axis), (w * np.cos(angles)).sum(axis=axis))


def euler_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (3 x 3), the convention of both datasets' SDKs."""
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


def se3(R: np.ndarray, t) -> np.ndarray:
    """4 x 4 homogeneous transform from rotation (3 x 3) and translation (3,). Batched over leading dims."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inv_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of (batched) 4 x 4 rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    return se3(R, -(R @ T[..., :3, 3:4])[..., 0])


def quat_to_matrix(q) -> np.ndarray:
    """(x, y, z, w) quaternion(s) -> rotation matrix/matrices."""
    return Rotation.from_quat(np.asarray(q, dtype=np.float64)).as_matrix()


def matrix_to_quat(R) -> np.ndarray:
    """Rotation matrix/matrices -> (x, y, z, w) quaternion(s), w >= 0."""
    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return np.where(q[..., 3:4] < 0, -q, q)


def yaw_of(R) -> np.ndarray:
    """Heading of the x axis in the x-y plane, radians (works for 3 x 3 or 4 x 4, batched)."""
    R = np.asarray(R)
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def pose2d_of(T) -> np.ndarray:
    """(x, y, yaw) of (batched) 4 x 4 poses -> (..., 3)."""
    T = np.asarray(T)
    return np.stack([T[..., 0, 3], T[..., 1, 3], yaw_of(T)], axis=-1)


def se3_from_pose2d(x, y, yaw, z=0.0) -> np.ndarray:
    """4 x 4 pose from planar (x, y, yaw) (batched over array inputs)."""
    x, y, yaw, z = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, yaw, z)))
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.zeros(x.shape + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1] = c, -s, s, c
    T[..., 2, 2] = T[..., 3, 3] = 1.0
    T[..., 0, 3], T[..., 1, 3], T[..., 2, 3] = x, y, z
    return T


def interpolate_poses(src_stamps, positions, quats, query_stamps):
    """Interpolate poses at query stamps: linear in position, slerp in rotation.

    src_stamps (M,) strictly increasing; positions (M, 3); quats (M, 4) xyzw; query_stamps (Q,)
    inside [src_stamps[0], src_stamps[-1]] (raises ValueError otherwise). Returns (Q, 4, 4).
    """
    src = np.asarray(src_stamps, dtype=np.float64)
    q = np.asarray(query_stamps, dtype=np.float64)
    if src.ndim != 1 or len(src) < 2:
        raise ValueError("interpolate_poses needs at least two source poses")
    if np.any(np.diff(src) <= 0):
        raise ValueError("interpolate_poses: source stamps must be strictly increasing")
    if q.size and (q.min() < src[0] or q.max() > src[-1]):
        raise ValueError("interpolate_poses: query stamps outside the source time range")
    pos = np.stack([np.interp(q, src, np.asarray(positions)[:, k]) for k in range(3)], axis=-1)
    rot = Slerp(src, Rotation.from_quat(np.asarray(quats, dtype=np.float64)))(q)
    return se3(rot.as_matrix(), pos)


def ned_pose_to_enu(T_ned: np.ndarray) -> np.ndarray:
    """Pose of a forward-right-down body in a NED world -> pose of the same body as FLU in ENU.

    R_ENU = P @ R_NED @ diag(1, -1, -1), t_ENU = P @ t_NED with P = NED_TO_ENU, so
    yaw_ENU = pi/2 - yaw_NED (REFERENCE §9). Batched over leading dims.
    """
    T_ned = np.asarray(T_ned, dtype=np.float64)
    R = NED_TO_ENU @ T_ned[..., :3, :3] @ FRD_TO_FLU
    t = (NED_TO_ENU @ T_ned[..., :3, 3:4])[..., 0]
    return se3(R, t)
