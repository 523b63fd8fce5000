"""A user's robot recording -> frames in the project's layout (for training on your own robot).

Input: a bag (rosbag2 or ROS 1) with a sensor_msgs/msg/PointCloud2 topic, plus poses from one of

- a TUM trajectory file (``stamp_s tx ty tz qx qy qz qw`` per line, ``#`` comments);
- a pose topic in the bag (nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped or
  PoseWithCovarianceStamped);
- the bag's ``/tf`` and ``/tf_static`` (tf2_msgs/msg/TFMessage): the chain from the map frame to
  the cloud's frame (or to ``base_frame``) is looked up at each scan stamp.

Poses from a TUM file or a topic are those of the robot's base; ``T_base_sensor`` (the sensor
extrinsic, identity by default) is appended: pose = T_map_base(t) · T_base_sensor. With /tf the
chain to the cloud's own frame already includes the extrinsic (give ``base_frame`` and an extrinsic
to override it). Poses are interpolated to the scan stamps (linear position, slerp) within
``max_gap_s``; scans without a pose, and clouds that cannot be decoded, are dropped and counted.
Points are copied as they are (ROS clouds are z up already) in the cloud's frame.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from bevdiffloc_core.bags import BagError, BagReader, Frame, Trajectory, open_reader
from bevdiffloc_core.datasets import DatasetError
from bevdiffloc_core.geometry import inv_se3, quat_to_matrix, se3

__all__ = ["read_tum", "TfTree", "RobotRecording", "TF_TYPE"]

TF_TYPE = "tf2_msgs/msg/TFMessage"


def _parse_stamp_ns(text: str) -> int:
    """Decimal seconds -> int nanoseconds without float rounding."""
    sign = -1 if text.startswith("-") else 1
    whole, _, frac = text.lstrip("+-").partition(".")
    if not (whole or frac) or not (whole or "0").isdigit() or (frac and not frac.isdigit()):
        raise ValueError(f"invalid stamp {text!r}")
    frac = (frac + "000000000")[:9]
    return sign * (int(whole or "0") * 1_000_000_000 + int(frac))


def read_tum(path: str | os.PathLike, max_gap_s: float | None = 0.5) -> Trajectory:
    """TUM trajectory file -> :class:`Trajectory` (errors name the file and line)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: TUM trajectory file not found")
    stamps, pos, quat = [], [], []
    with path.open() as fh:
        for lineno, line in enumerate(fh, 1):
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            if len(parts) != 8:
                raise DatasetError(
                    f"{path}:{lineno}: {len(parts)} values, expected 8 (stamp tx ty tz qx qy qz qw)"
                )
            try:
                stamp = _parse_stamp_ns(parts[0])
                vals = [float(v) for v in parts[1:]]
            except ValueError as exc:
                raise DatasetError(f"{path}:{lineno}: {exc}") from None
            q = np.asarray(vals[3:])
            norm = np.linalg.norm(q)
            if not np.all(np.isfinite(vals)) or norm < 1e-9:
                raise DatasetError(f"{path}:{lineno}: non-finite value or zero quaternion")
            if stamps and stamp <= stamps[-1]:
                raise DatasetError(
                    f"{path}:{lineno}: stamp {parts[0]} is not after the previous one; stamps must increase"
                )
            stamps.append(stamp)
            pos.append(vals[:3])
            quat.append(q / norm)
    if not stamps:
        raise DatasetError(f"{path}: no poses")
    gap = None if max_gap_s is None else int(round(max_gap_s * 1e9))
    return Trajectory(stamps, pos, quat, gap)


def _frame(name: str) -> str:
    return str(name).lstrip("/")


class TfTree:
    """Transforms of a bag's /tf and /tf_static, looked up along the frame tree at any stamp.

    Dynamic edges are interpolated (linear, slerp) within ``max_gap_s``; static edges hold for all
    stamps. ``lookup(target, source, stamp_ns)`` returns T_target_source (4, 4) or None when a
    dynamic edge on the chain has no pose at that stamp; unknown or unconnected frames raise
    BagError naming the frames the bag has.
    """

    def __init__(
        self, path: str | os.PathLike, *, topics=("/tf", "/tf_static"), max_gap_s: float = 0.5
    ) -> None:
        self.path = Path(path)
        reader = open_reader(self.path)
        raw: dict[tuple[str, str], list] = {}
        static: dict[tuple[str, str], np.ndarray] = {}
        try:
            conns = [c for c in reader.connections if c.topic in topics and c.msgtype == TF_TYPE]
            for conn, _bag_ns, data in reader.messages(connections=conns) if conns else ():
                msg = reader.deserialize(data, conn.msgtype)
                for tr in msg.transforms:
                    key = (_frame(tr.header.frame_id), _frame(tr.child_frame_id))
                    t, q = tr.transform.translation, tr.transform.rotation
                    T = se3(quat_to_matrix([q.x, q.y, q.z, q.w]), [t.x, t.y, t.z])
                    if conn.topic.endswith("tf_static"):
                        static[key] = T
                    else:
                        st = tr.header.stamp
                        raw.setdefault(key, []).append((int(st.sec) * 1_000_000_000 + int(st.nanosec), T))
        except (ValueError, KeyError, AttributeError) as exc:
            raise BagError(f"cannot read TF from bag {str(self.path)!r}: {exc}") from exc
        finally:
            reader.close()
        if not raw and not static:
            raise BagError(f"bag {str(self.path)!r} has no tf2_msgs/msg/TFMessage on {', '.join(topics)}")
        gap = int(round(max_gap_s * 1e9))
        self.static = static
        self.dynamic: dict[tuple[str, str], Trajectory] = {}
        for key, items in raw.items():
            items.sort(key=lambda it: it[0])
            stamps = np.array([s for s, _ in items], dtype=np.int64)
            keep = np.concatenate([[True], np.diff(stamps) > 0])
            Ts = np.stack([T for _, T in items])[keep]
            self.dynamic[key] = Trajectory.from_matrices(stamps[keep], Ts, gap)
        self.parent: dict[str, str] = {}
        for parent, child in list(static) + list(self.dynamic):
            self.parent[child] = parent

    @property
    def frames(self) -> list[str]:
        """All frame names of the tree."""
        return sorted(set(self.parent) | set(self.parent.values()))

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.parent and len(chain) < 1000:
            chain.append(self.parent[chain[-1]])
        return chain

    def _to_ancestor(self, chain: list[str], ancestor: str, stamp_ns: int) -> np.ndarray | None:
        T = np.eye(4)
        for child in chain[: chain.index(ancestor)]:
            key = (self.parent[child], child)
            edge = self.static.get(key) if key in self.static else self.dynamic[key].at(stamp_ns)
            if edge is None:
                return None
            T = edge @ T
        return T

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray | None:
        """T_target_source at ``stamp_ns`` (see the class docstring)."""
        target, source = _frame(target), _frame(source)
        known = self.frames
        for name in (target, source):
            if name not in known:
                raise BagError(
                    f"frame {name!r} is not in the TF of bag {str(self.path)!r} (frames: {', '.join(known)})"
                )
        ct, cs = self._chain(target), self._chain(source)
        common = next((f for f in cs if f in ct), None)
        if common is None:
            raise BagError(
                f"frames {target!r} and {source!r} are not connected in the TF of bag "
                f"{str(self.path)!r} (roots {ct[-1]!r} and {cs[-1]!r})"
            )
        T_c_s = self._to_ancestor(cs, common, stamp_ns)
        T_c_t = self._to_ancestor(ct, common, stamp_ns)
        if T_c_s is None or T_c_t is None:
            return None
        return inv_se3(T_c_t) @ T_c_s


class RobotRecording:
    """Iterator of :class:`Frame` built from a user's bag and a pose source (module docstring).

    bag: input bag. points_topic: the cloud topic (None: the only PointCloud2 topic). Exactly one
    pose source: ``tum`` (file), ``pose_topic`` (topic in the bag) or ``use_tf``. map_frame: TF
    frame of the map (``use_tf``). base_frame: TF frame the extrinsic is relative to (``use_tf``;
    None: look up the cloud's own frame). extrinsic: (4, 4) T_base_sensor or None (identity).
    sensor_frame: frame_id written for the points (None: the cloud's own).
    """

    def __init__(
        self,
        bag: str | os.PathLike,
        *,
        points_topic: str | None = None,
        tum: str | os.PathLike | None = None,
        pose_topic: str | None = None,
        use_tf: bool = False,
        map_frame: str = "map",
        base_frame: str | None = None,
        extrinsic: np.ndarray | None = None,
        sensor_frame: str | None = None,
        max_gap_s: float = 0.5,
    ) -> None:
        sources = [s for s in (tum is not None, pose_topic is not None, use_tf) if s]
        if len(sources) != 1:
            raise DatasetError(
                "give exactly one pose source: a TUM file (--tum), a pose topic (--pose-topic) "
                "or the bag's TF (--tf)"
            )
        if use_tf and extrinsic is not None and base_frame is None:
            raise DatasetError(
                "with --tf an extrinsic needs --base-frame (the TF chain to the cloud's own frame "
                "already includes the sensor's mounting)"
            )
        self.bag = Path(bag)
        self._reader = BagReader(
            self.bag, points_topic, pose_topic if pose_topic is not None else "", max_gap_s=max_gap_s
        )
        self.points_topic = self._reader.points_topic
        self.extrinsic = np.eye(4) if extrinsic is None else np.asarray(extrinsic, dtype=np.float64)
        self.map_frame, self.base_frame, self.sensor_frame = map_frame, base_frame, sensor_frame
        self._tum = read_tum(tum, max_gap_s) if tum is not None else None
        self._tf = TfTree(self.bag, max_gap_s=max_gap_s) if use_tf else None
        self.source = "tum" if tum is not None else "tf" if use_tf else f"topic {pose_topic}"
        self.dropped: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self._reader)

    def pose_at(self, stamp_ns: int, cloud_frame: str) -> np.ndarray | None:
        """T_map_sensor at ``stamp_ns`` from the chosen source, or None."""
        if self._tf is not None:
            if self.base_frame is None:
                return self._tf.lookup(self.map_frame, cloud_frame, stamp_ns)
            T = self._tf.lookup(self.map_frame, self.base_frame, stamp_ns)
        elif self._tum is not None:
            T = self._tum.at(stamp_ns)
        else:
            T = self._reader.pose_at(stamp_ns)
        return None if T is None else T @ self.extrinsic

    def _drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def __iter__(self) -> Iterator[Frame]:
        self.dropped = {}
        index = 0
        for f in self._reader:
            if f.error is not None:
                self._drop("cloud could not be decoded")
                continue
            pose = self.pose_at(f.stamp_ns, f.frame_id)
            if pose is None:
                self._drop("no pose at the scan stamp")
                continue
            yield Frame(f.stamp_ns, f.points, pose, self.sensor_frame or f.frame_id, f.intensity, index)
            index += 1
        if index == 0:
            raise DatasetError(
                f"{self.bag}: no scan got a pose (dropped: {self.dropped}); check the pose "
                "source covers the recording and the frame names"
            )

    def close(self) -> None:
        """Close the input bag."""
        self._reader.close()
