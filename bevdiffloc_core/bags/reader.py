"""Reading a bag in the project's layout: :class:`BagReader` (frames in stamp order) and openers.

The reader yields :class:`~bevdiffloc_core.bags.layout.Frame` objects in header-stamp order (bag
time where a header stamp is zero). A cloud that cannot be decoded gives a frame with ``error`` set
and no points; it is never dropped. Ground truth is the pose with the same stamp, else the
interpolation (linear position, slerp rotation) between the bracketing poses when they are at most
``max_gap_s`` apart, else None. Any storage or decoding failure of rosbags becomes a
:class:`~bevdiffloc_core.bags.layout.BagError` naming the bag and the topic.
"""

from __future__ import annotations

import heapq
import os
import sqlite3
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Rosbag1ReaderError
from rosbags.rosbag2 import ReaderError as Rosbag2ReaderError
from rosbags.serde import SerdeError

from bevdiffloc_core.geometry import matrix_to_quat
from bevdiffloc_core.pointcloud import PointCloudError, read_fields

from .layout import (
    _ORDERED_KEY,
    DEFAULT_POINTS_TOPIC,
    DEFAULT_POSE_TOPIC,
    METADATA_PREFIX,
    POINTCLOUD2,
    POSE_TYPES,
    TYPESTORE,
    BagError,
    Frame,
    _header_stamp_ns,
    _message_pose,
    _raw_stamp_ns,
    decode_metadata_value,
)
from .trajectory import Trajectory

__all__ = ["BagReader", "open_reader", "list_topics"]

_INTENSITY_NAMES = ("intensity", "i", "reflectivity", "remission")

# Exceptions that rosbags (and the storage libraries under it) raise on unreadable input.
_READ_ERRORS = (
    AnyReaderError,
    Rosbag1ReaderError,
    Rosbag2ReaderError,
    SerdeError,
    sqlite3.Error,
    struct.error,
    EOFError,
    OSError,
    KeyError,
    IndexError,
    ValueError,
    TypeError,
    RuntimeError,
)


def _check_bag_path(path: Path) -> None:
    if not path.exists():
        raise BagError(f"bag {str(path)!r} does not exist; check the path")
    if path.is_dir():
        if not (path / "metadata.yaml").exists():
            raise BagError(
                f"{str(path)!r} is not a bag: a rosbag2 folder holds metadata.yaml (give the bag "
                "folder, a .mcap/.db3 file or a ROS 1 .bag file)"
            )
    elif path.suffix not in (".bag", ".mcap", ".db3"):
        raise BagError(
            f"{str(path)!r} is not a bag: expected a rosbag2 folder, a .mcap/.db3 file or a ROS 1 .bag file"
        )


def open_reader(path: str | os.PathLike) -> AnyReader:
    """An opened rosbags AnyReader on a bag (close it with ``.close()``); BagError when unreadable."""
    return BagReader._open_any(Path(path))


def list_topics(path: str | os.PathLike) -> dict[str, str]:
    """Topic name -> message type of a bag (raises BagError when it cannot be read)."""
    reader = BagReader._open_any(Path(path))
    try:
        return {topic: info.msgtype or "" for topic, info in reader.topics.items()}
    finally:
        reader.close()


def _pick_topic(path: Path, topics: dict[str, str], types: tuple[str, ...], wanted: str | None,
                default: str, what: str, option: str, required: bool) -> str | None:
    candidates = sorted(t for t, ty in topics.items() if ty in types)
    listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(topics.items())) or "none"
    if wanted is not None:
        if wanted not in topics:
            raise BagError(f"bag {str(path)!r} has no topic {wanted!r} (topics: {listing}); fix {option}")
        if topics[wanted] not in types:
            raise BagError(
                f"topic {wanted!r} in bag {str(path)!r} is {topics[wanted]}, expected one of "
                f"{', '.join(types)}; fix {option}"
            )
        return wanted
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        if required:
            raise BagError(f"bag {str(path)!r} has no {what} topic ({' or '.join(types)}); topics: {listing}")
        return None
    if default in candidates:
        return default
    raise BagError(
        f"bag {str(path)!r} has several {what} topics: {', '.join(candidates)}; pick one with {option}"
    )


class BagReader:
    """Iterate a bag as :class:`Frame` objects in stamp order (see the module docstring).

    path: rosbag2 folder, .mcap/.db3 file or ROS 1 .bag. points_topic / pose_topic: topic names
    (None: auto-detect; a bag with several candidates raises BagError naming them, except that the
    layout's own names ``/points`` and ``/ground_truth`` win; pose_topic "" reads no ground truth).
    A bag without a pose topic yields frames with ``pose`` None. max_gap_s: largest gap between two bracketing
    ground-truth poses that is interpolated.
    """

    def __init__(self, path: str | os.PathLike, points_topic: str | None = None,
                 pose_topic: str | None = None, *, max_gap_s: float = 0.5) -> None:
        self.path = Path(path)
        self.max_gap_ns = int(round(max_gap_s * 1e9))
        self._reader = self._open_any(self.path)
        try:
            topics = {t: info.msgtype or "" for t, info in self._reader.topics.items()}
            self.points_topic: str = _pick_topic(
                self.path, topics, (POINTCLOUD2,), points_topic, DEFAULT_POINTS_TOPIC,
                "sensor_msgs/msg/PointCloud2", "points_topic (--points-topic)", required=True)
            self.pose_topic: str | None = None if pose_topic == "" else _pick_topic(
                self.path, topics, POSE_TYPES, pose_topic, DEFAULT_POSE_TOPIC,
                "pose", "pose_topic (--pose-topic)", required=False)
            self._cloud_conns = [c for c in self._reader.connections if c.topic == self.points_topic]
            self._count = sum(c.msgcount for c in self._cloud_conns)
            self.map_info: dict = self._read_map_info()
            self.ground_truth: Trajectory = Trajectory(*self._load_ground_truth(), self.max_gap_ns)
        except BaseException:
            self.close()
            raise
        self._order: list[tuple[int, int]] | None = None  # (stamp, bag position) in stamp order

    # -- opening and metadata
    @staticmethod
    def _open_any(path: Path) -> AnyReader:
        _check_bag_path(path)
        try:
            reader = AnyReader([path], default_typestore=TYPESTORE)
            reader.open()
        except _READ_ERRORS as exc:
            raise BagError(f"cannot read bag {str(path)!r} (truncated or corrupt?): {exc}") from exc
        return reader

    def _read_map_info(self) -> dict:
        info: dict = {}
        for sub in getattr(self._reader, "readers", []):
            storage = getattr(sub, "storage", None)
            custom = getattr(getattr(storage, "metadata", None), "custom", None) or {}
            for key, value in custom.items():
                if key.startswith(METADATA_PREFIX) and key != _ORDERED_KEY:
                    info[key[len(METADATA_PREFIX):]] = decode_metadata_value(str(value))
        return info

    def _stream_is_ordered(self) -> bool:
        for sub in getattr(self._reader, "readers", []):
            custom = getattr(getattr(getattr(sub, "storage", None), "metadata", None), "custom", None) or {}
            if custom.get(_ORDERED_KEY) == "true":
                return True
        return False

    def _load_ground_truth(self):
        if self.pose_topic is None:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4))
        conns = [c for c in self._reader.connections if c.topic == self.pose_topic]
        stamps, poses = [], []
        try:
            for conn, bag_ns, raw in self._reader.messages(connections=conns):
                msg = self._reader.deserialize(raw, conn.msgtype)
                stamp = _header_stamp_ns(msg) or bag_ns
                try:
                    poses.append(_message_pose(msg, conn.msgtype))
                except ValueError as exc:
                    raise BagError(
                        f"bag {str(self.path)!r}, topic {self.pose_topic!r}, stamp {stamp} ns: {exc}"
                    ) from exc
                stamps.append(stamp)
        except _READ_ERRORS as exc:
            if isinstance(exc, BagError):
                raise
            raise BagError(
                f"cannot read topic {self.pose_topic!r} of bag {str(self.path)!r} "
                f"(truncated or corrupt?): {exc}"
            ) from exc
        if not stamps:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4))
        stamps_a = np.asarray(stamps, dtype=np.int64)
        order = np.argsort(stamps_a, kind="stable")
        stamps_a = stamps_a[order]
        T = np.stack(poses)[order]
        keep = np.concatenate([[True], np.diff(stamps_a) > 0])  # first pose of equal stamps wins
        T = T[keep]
        return stamps_a[keep], T[:, :3, 3].copy(), matrix_to_quat(T[:, :3, :3])

    # -- ground truth
    @property
    def ground_truth_stamps(self) -> np.ndarray:
        """(M,) int64 stamps (ns) of the ground-truth poses, increasing."""
        return self.ground_truth.stamps

    def pose_at(self, stamp_ns: int) -> np.ndarray | None:
        """T_map_points (4, 4) at ``stamp_ns``: exact, else interpolated within max_gap_s, else None."""
        return self.ground_truth.at(stamp_ns)

    # -- frames
    def __len__(self) -> int:
        return self._count

    def _scan_order(self) -> list[tuple[int, int]]:
        """(stamp, bag position) of every cloud, sorted by stamp: one pass over the raw headers."""
        if self._order is None:
            entries = []
            try:
                messages = self._reader.messages(connections=self._cloud_conns)
                for pos, (_conn, bag_ns, raw) in enumerate(messages):
                    entries.append((_raw_stamp_ns(raw, self._reader.is2) or bag_ns, pos))
            except _READ_ERRORS as exc:
                raise BagError(
                    f"cannot read topic {self.points_topic!r} of bag {str(self.path)!r} "
                    f"(truncated or corrupt?): {exc}"
                ) from exc
            self._order = sorted(entries)
        return self._order

    def _decode(self, conn, bag_ns: int, raw: bytes, index: int, fallback_stamp: int) -> Frame:
        try:
            msg = self._reader.deserialize(raw, conn.msgtype)
        except _READ_ERRORS as exc:
            stamp = fallback_stamp
            return Frame(stamp, np.zeros((0, 3), np.float32), self.pose_at(stamp), "", None, index,
                         f"cannot deserialize {conn.msgtype} on {self.points_topic!r}: {exc}")
        stamp = _header_stamp_ns(msg) or bag_ns
        frame_id = str(msg.header.frame_id)
        pose = self.pose_at(stamp)
        try:
            names = [f.name for f in msg.fields]
            inten = next((n for n in _INTENSITY_NAMES if n in names), None)
            arr = read_fields(msg, ["x", "y", "z"] + ([inten] if inten else []))
            xyz = np.empty((len(arr), 3), np.float32)
            xyz[:, 0], xyz[:, 1], xyz[:, 2] = arr["x"], arr["y"], arr["z"]
            intensity = np.asarray(arr[inten], dtype=np.float32) if inten else None
        except (PointCloudError, ValueError, KeyError, TypeError) as exc:
            return Frame(stamp, np.zeros((0, 3), np.float32), pose, frame_id, None, index,
                         f"cannot decode PointCloud2 on {self.points_topic!r} at {stamp} ns: {exc}")
        return Frame(stamp, xyz, pose, frame_id, intensity, index, None)

    def __iter__(self) -> Iterator[Frame]:
        ordered = self._stream_is_ordered()
        order = None if ordered else self._scan_order()
        if order is not None and all(order[k][1] == k for k in range(len(order))):
            order = None  # bag order is already stamp order: stream
        try:
            if order is None:
                for index, (conn, bag_ns, raw) in enumerate(
                        self._reader.messages(connections=self._cloud_conns)):
                    yield self._decode(conn, bag_ns, raw, index, bag_ns)
                return
            # Stream in bag order, holding back messages that arrive before their turn.
            rank = {pos: k for k, (_, pos) in enumerate(order)}
            pending: list[tuple[int, int, object, int, bytes]] = []
            nxt = 0
            for pos, (conn, bag_ns, raw) in enumerate(self._reader.messages(connections=self._cloud_conns)):
                heapq.heappush(pending, (rank[pos], pos, conn, bag_ns, raw))
                while pending and pending[0][0] == nxt:
                    k, _, c, b, r = heapq.heappop(pending)
                    yield self._decode(c, b, r, k, order[k][0])
                    nxt += 1
        except _READ_ERRORS as exc:
            raise BagError(
                f"cannot read topic {self.points_topic!r} of bag {str(self.path)!r} "
                f"(truncated or corrupt?): {exc}"
            ) from exc

    def frames(self) -> Iterator[Frame]:
        """Same as ``iter(reader)``."""
        return iter(self)

    # -- context manager
    def close(self) -> None:
        """Close the underlying bag (idempotent)."""
        reader = getattr(self, "_reader", None)
        if reader is not None and getattr(reader, "stack", None) is not None:
            reader.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
