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
"""

from __future__ import annotations

import heapq
import json
import os
import shutil
import sqlite3
import struct
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Rosbag1ReaderError
from rosbags.rosbag2 import ReaderError as Rosbag2ReaderError
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

from bevdiffloc_core.geometry import interpolate_poses, matrix_to_quat, quat_to_matrix, se3
from bevdiffloc_core.pointcloud import PointCloudError, make_pointcloud2, read_fields

__all__ = [
    "BagError",
    "BagReader",
    "BagWriter",
    "Frame",
    "POINTCLOUD2",
    "POSE_TYPES",
    "METADATA_PREFIX",
    "TYPESTORE",
    "list_topics",
    "open_reader",
    "Trajectory",
]

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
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


# --------------------------------------------------------------------------- helpers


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


def _decode_custom(value: str):
    if value[:1] in "[{":
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return value


class Trajectory:
    """Timed poses with lookup at any stamp: exact, else interpolated, else None.

    stamps_ns (M,) int nanoseconds, strictly increasing; positions (M, 3) metres; quats (M, 4)
    xyzw. ``at(t)`` returns the pose with stamp t, else the interpolation (linear position, slerp
    rotation, ``geometry.interpolate_poses``) between the two bracketing poses when they are at most
    ``max_gap_ns`` apart (None: any gap), else None (outside the range or across a gap).
    """

    def __init__(self, stamps_ns, positions, quats, max_gap_ns: int | None = None) -> None:
        self.stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        self.positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        self.quats = np.asarray(quats, dtype=np.float64).reshape(-1, 4)
        if not len(self.stamps) == len(self.positions) == len(self.quats):
            raise ValueError(f"Trajectory: {len(self.stamps)} stamps, {len(self.positions)} positions and "
                             f"{len(self.quats)} quaternions; they must match")
        if np.any(np.diff(self.stamps) <= 0):
            raise ValueError("Trajectory: stamps must be strictly increasing")
        self.max_gap_ns = max_gap_ns

    @classmethod
    def from_matrices(cls, stamps_ns, T, max_gap_ns: int | None = None) -> Trajectory:
        """From (M, 4, 4) poses."""
        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        return cls(stamps_ns, T[:, :3, 3], matrix_to_quat(T[:, :3, :3]), max_gap_ns)

    def __len__(self) -> int:
        return len(self.stamps)

    def at(self, stamp_ns: int) -> np.ndarray | None:
        """(4, 4) pose at ``stamp_ns`` or None (see the class docstring)."""
        st = self.stamps
        if len(st) == 0:
            return None
        i = int(np.searchsorted(st, stamp_ns))
        if i < len(st) and st[i] == stamp_ns:
            return se3(quat_to_matrix(self.quats[i]), self.positions[i])
        if i == 0 or i == len(st):
            return None
        if self.max_gap_ns is not None and st[i] - st[i - 1] > self.max_gap_ns:
            return None
        # Relative to the left stamp so float64 keeps nanosecond precision.
        src = np.array([0.0, float(st[i] - st[i - 1])])
        return interpolate_poses(src, self.positions[i - 1:i + 1], self.quats[i - 1:i + 1],
                                 [float(stamp_ns - st[i - 1])])[0]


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


# --------------------------------------------------------------------------- reader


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
                    info[key[len(METADATA_PREFIX):]] = _decode_custom(str(value))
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


# --------------------------------------------------------------------------- writer


class BagWriter:
    """Write frames in the project's layout (see the module docstring).

    path: output rosbag2 folder (must not exist unless ``overwrite``). map_info: dict recorded as
    ``bevdiffloc.<key>`` custom metadata (strings as they are, other values as JSON), e.g.
    ``{"map_frame": "map", "map_origin": [x, y, z], "dataset": "oxford", "sequence": "..."}``.
    storage: "mcap" or "sqlite3". The bag is written under a temporary sibling folder and moved
    into place on a successful ``close()``; ``abort()`` (or an exception inside ``with``) removes it.
    """

    def __init__(self, path: str | os.PathLike, *, map_info: dict | None = None, storage: str = "mcap",
                 points_topic: str = DEFAULT_POINTS_TOPIC, pose_topic: str = DEFAULT_POSE_TOPIC,
                 overwrite: bool = False) -> None:
        self.path = Path(path)
        plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
        if storage not in plugins:
            raise BagError(f"unknown bag storage {storage!r} for {str(self.path)!r}; use 'mcap' or 'sqlite3'")
        if self.path.exists() and not overwrite:
            raise BagError(f"{str(self.path)!r} exists already; remove it or choose another output path")
        self.map_info = dict(map_info or {})
        self.map_frame = str(self.map_info.setdefault("map_frame", "map"))
        self.overwrite = overwrite
        self.count = 0
        self._last_stamp = -1
        self._ordered = True
        parent = self.path.parent if str(self.path.parent) else Path(".")
        parent.mkdir(parents=True, exist_ok=True)
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-", dir=parent))
        self._writer = Writer(self._tmpdir / self.path.name, version=9, storage_plugin=plugins[storage])
        try:
            for key, value in self.map_info.items():
                self._writer.set_custom_data(
                    METADATA_PREFIX + key, value if isinstance(value, str) else json.dumps(value))
            self._writer.open()
            self._points = self._writer.add_connection(points_topic, POINTCLOUD2, typestore=TYPESTORE)
            self._pose = self._writer.add_connection(pose_topic, POSE_STAMPED, typestore=TYPESTORE)
        except (WriterError, OSError) as exc:
            self.abort()
            raise BagError(f"cannot create bag {str(self.path)!r}: {exc}") from exc
        self._open = True

    def write(self, frame: Frame) -> None:
        """Append one frame: its cloud on the points topic and, if ``frame.pose`` is set, its pose."""
        if not self._open:
            raise BagError(f"bag {str(self.path)!r} is closed; cannot write more frames")
        stamp = int(frame.stamp_ns)
        if stamp <= 0:
            raise BagError(
                f"frame {frame.index} for {str(self.path)!r} has stamp {stamp} ns; stamps must be > 0")
        if stamp < self._last_stamp:
            self._ordered = False
        self._last_stamp = max(self._last_stamp, stamp)
        cloud = make_pointcloud2(frame.points, frame.intensity, frame_id=frame.frame_id or "velodyne",
                                 stamp_ns=stamp)
        self._writer.write(self._points, stamp, TYPESTORE.serialize_cdr(cloud, POINTCLOUD2))
        if frame.pose is not None:
            self._writer.write(self._pose, stamp, TYPESTORE.serialize_cdr(
                self.pose_message(frame.pose, stamp, self.map_frame), POSE_STAMPED))
        self.count += 1

    @staticmethod
    def pose_message(T: np.ndarray, stamp_ns: int, frame_id: str = "map"):
        """geometry_msgs/msg/PoseStamped (Jazzy typestore) of a (4, 4) pose."""
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise BagError(f"pose at stamp {stamp_ns} ns must be a finite 4 x 4 matrix, got shape {T.shape}")
        ts = TYPESTORE.types
        q = matrix_to_quat(T[:3, :3])
        header = ts["std_msgs/msg/Header"](
            stamp=ts["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000),
                                                    nanosec=int(stamp_ns % 1_000_000_000)),
            frame_id=frame_id)
        pose = ts["geometry_msgs/msg/Pose"](
            position=ts["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=ts["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                           w=float(q[3])))
        return ts[POSE_STAMPED](header=header, pose=pose)

    def close(self) -> None:
        """Finish the bag and move it to ``path`` (idempotent)."""
        if not self._open:
            return
        self._open = False
        try:
            # custom data goes into metadata.yaml at close
            self._writer.set_custom_data(_ORDERED_KEY, "true" if self._ordered else "false")
            self._writer.close()
            if self.path.exists():
                shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
            os.replace(self._tmpdir / self.path.name, self.path)
        except (WriterError, OSError) as exc:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            raise BagError(f"cannot finish bag {str(self.path)!r}: {exc}") from exc
        shutil.rmtree(self._tmpdir, ignore_errors=True)

    def abort(self) -> None:
        """Drop everything written so far; nothing is left at ``path`` or beside it."""
        self._open = False
        writer = getattr(self, "_writer", None)
        if writer is not None:
            try:
                writer.abort()
            except (WriterError, OSError, ValueError):
                pass  # the partial bag is removed below either way
        shutil.rmtree(self._tmpdir, ignore_errors=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
