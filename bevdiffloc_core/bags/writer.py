"""Writing a bag in the project's layout: :class:`BagWriter` (atomic: temporary folder + rename)."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

from bevdiffloc_core.geometry import matrix_to_quat
from bevdiffloc_core.pointcloud import make_pointcloud2

from .layout import (
    _ORDERED_KEY,
    DEFAULT_POINTS_TOPIC,
    DEFAULT_POSE_TOPIC,
    POINTCLOUD2,
    POSE_STAMPED,
    TYPESTORE,
    BagError,
    Frame,
    encode_metadata,
)

__all__ = ["BagWriter"]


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
            for key, text in encode_metadata(self.map_info).items():
                self._writer.set_custom_data(key, text)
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
