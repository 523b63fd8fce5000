"""The project's bag layout: names, metadata encoding, the Frame record and message helpers.

Layout (docs/ARCHITECTURE.md, "bevdiffloc_core.bags"): a rosbag2 recording (MCAP by default,
sqlite3 also written and read; ROS 1 ``.bag`` files are read too) with

- ``/points``: sensor_msgs/msg/PointCloud2, fields x, y, z, intensity float32, z up, ``frame_id`` =
  the frame the points are expressed in;
- ``/ground_truth``: geometry_msgs/msg/PoseStamped in frame ``map`` (ENU, metres): the pose
  ``T_map_points`` of the points' frame at the scan's stamp. nav_msgs/msg/Odometry and
  geometry_msgs/msg/PoseWithCovarianceStamped are read as well.

Bag custom metadata (rosbag2 ``custom_data``): ``bevdiffloc.map_frame``, ``bevdiffloc.map_origin``
(JSON ``[x, y, z]`` of the map origin in the dataset's global frame), ``bevdiffloc.dataset``,
``bevdiffloc.sequence``, and any other ``map_info`` key under the same prefix
(:func:`encode_metadata` / :func:`decode_metadata_value`). Messages are (de)serialised with the
package's one typestore, ``pointcloud.TYPESTORE`` (ROS 2 Jazzy).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import numpy as np

from bevdiffloc_core.geometry import quat_to_matrix, se3
from bevdiffloc_core.pointcloud import TYPESTORE

__all__ = [
    "BagError",
    "Frame",
    "TYPESTORE",
    "POINTCLOUD2",
    "POSE_STAMPED",
    "ODOMETRY",
    "POSE_COV_STAMPED",
    "POSE_TYPES",
    "METADATA_PREFIX",
    "DEFAULT_POINTS_TOPIC",
    "DEFAULT_POSE_TOPIC",
    "encode_metadata",
    "decode_metadata_value",
]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_TYPES = (POSE_STAMPED, ODOMETRY, POSE_COV_STAMPED)
METADATA_PREFIX = "bevdiffloc."
DEFAULT_POINTS_TOPIC = "/points"
DEFAULT_POSE_TOPIC = "/ground_truth"
# Written by BagWriter when every frame came in non-decreasing stamp order with bag time = stamp,
# so the reader can stream without a first pass over the header stamps.
_ORDERED_KEY = METADATA_PREFIX + "stamp_ordered"


class BagError(ValueError):
    """A bag cannot be read or written in the project's layout; the message names file/topic and fix."""


@dataclass
class Frame:
    """One LiDAR scan.

    stamp_ns: scan stamp, int nanoseconds. points: (N, 3) float32 metres in ``frame_id``, z up.
    pose: (4, 4) float64 ``T_map_points`` (ENU) or None. intensity: (N,) float32 or None.
    index: position in the bag's stamp order (0-based). error: why the cloud could not be decoded
    (then ``points`` is empty), None otherwise.
    """

    stamp_ns: int
    points: np.ndarray
    pose: np.ndarray | None
    frame_id: str
    intensity: np.ndarray | None = None
    index: int = 0
    error: str | None = None


def encode_metadata(map_info: dict) -> dict[str, str]:
    """``map_info`` as bag custom metadata: key ``k`` -> ``bevdiffloc.k``, strings as they are,
    other values as JSON (what ``BagReader.map_info`` decodes back)."""
    return {METADATA_PREFIX + k: (v if isinstance(v, str) else json.dumps(v)) for k, v in map_info.items()}


def _header_stamp_ns(msg) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _raw_stamp_ns(raw: bytes, is_ros2: bool) -> int:
    """Header stamp from the first bytes of a serialized message with a std_msgs/Header first.

    CDR: 4-byte encapsulation header, then int32 sec, uint32 nanosec. ROS 1: uint32 seq, uint32
    secs, uint32 nsecs. Returns 0 when the buffer is too short (the caller then uses bag time).
    """
    if len(raw) < 12:
        return 0
    if is_ros2:
        little = raw[1] == 1  # CDR_LE = 0x0001, CDR_BE = 0x0000
        sec, nsec = struct.unpack_from("<iI" if little else ">iI", raw, 4)
    else:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    return sec * 1_000_000_000 + nsec


def _pose_matrix(pose) -> np.ndarray:
    """geometry_msgs/Pose -> (4, 4) float64."""
    p, q = pose.position, pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    norm = np.linalg.norm(quat)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"invalid orientation quaternion {quat.tolist()}")
    return se3(quat_to_matrix(quat / norm), [p.x, p.y, p.z])


def _message_pose(msg, msgtype: str) -> np.ndarray:
    if msgtype == POSE_STAMPED:
        return _pose_matrix(msg.pose)
    return _pose_matrix(msg.pose.pose)  # Odometry, PoseWithCovarianceStamped


def decode_metadata_value(value: str):
    """One custom-metadata value back: JSON-decoded when it starts with ``[`` or ``{`` (and parses),
    else the string itself."""
    if value[:1] in "[{":
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return value
