"""The project's bag layout: a frame reader and a frame writer on rosbags (no rclpy).

The layout itself (topics, frames, custom metadata) is described in :mod:`.layout`.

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
