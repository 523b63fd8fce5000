"""The project's bag layout: a frame reader and a frame writer on rosbags (no rclpy).

Layout (docs/ARCHITECTURE.md, "bevdiffloc_core.bags"): a rosbag2 recording (MCAP by default,
sqlite3 also written and read; ROS 1 ``.bag`` files are read too) with

- ``/points``: sensor_msgs/msg/PointCloud2, fields x, y, z, intensity float32, z up, ``frame_id`` =
  the frame the points are expressed in;
- ``/ground_truth``: geometry_msgs/msg/PoseStamped in frame ``map`` (ENU, metres): the pose
  ``T_map_points`` of the points' frame at the scan's stamp. nav_msgs/msg/Odometry and
  geometry_msgs/msg/PoseWithCovarianceStamped are read as well.

Bag custom metadata (rosbag2 ``custom_data``): ``bevdiffloc.map_frame``, ``bevdiffloc.map_origin``
(JSON ``[x, y, z]`` of the map origin in the dataset's global frame), ``bevdiffloc.dataset``,
``bevdiffloc.sequence``, and any other ``map_info`` key under the same prefix.

The reader yields :class:`Frame` objects in header-stamp order (bag time where a header stamp is
zero). A cloud that cannot be decoded gives a frame with ``error`` set and no points; it is never
dropped. Ground truth is the pose with the same stamp, else the interpolation (linear position,
slerp rotation) between the bracketing poses when they are at most ``max_gap_s`` apart, else None.

Modules: ``layout`` (names, metadata, :class:`Frame`, :class:`BagError`), ``trajectory``
(:class:`Trajectory`), ``reader`` (:class:`BagReader`, ``open_reader``, ``list_topics``), ``writer``
(:class:`BagWriter`); every public name is importable from ``bevdiffloc_core.bags``.
"""

from .layout import (
    DEFAULT_POINTS_TOPIC,
    DEFAULT_POSE_TOPIC,
    METADATA_PREFIX,
    ODOMETRY,
    POINTCLOUD2,
    POSE_COV_STAMPED,
    POSE_STAMPED,
    POSE_TYPES,
    TYPESTORE,
    BagError,
    Frame,
    decode_metadata_value,
    encode_metadata,
)
from .reader import BagReader, list_topics, open_reader
from .trajectory import Trajectory
from .writer import BagWriter

__all__ = [
    "BagError",
    "BagReader",
    "BagWriter",
    "Frame",
    "POINTCLOUD2",
    "POSE_STAMPED",
    "ODOMETRY",
    "POSE_COV_STAMPED",
    "POSE_TYPES",
    "METADATA_PREFIX",
    "DEFAULT_POINTS_TOPIC",
    "DEFAULT_POSE_TOPIC",
    "TYPESTORE",
    "decode_metadata_value",
    "encode_metadata",
    "list_topics",
    "open_reader",
    "Trajectory",
]
