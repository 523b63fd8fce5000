"""Streaming writers of ``localizer.Result`` rows: a pose bag, a TUM trajectory and a per-scan CSV.

Every pose written is the one the node publishes for the scan: the base frame's (x, y, yaw) in the
map frame (``Result.pose``) and the published covariance (``Result.covariance``, flagged estimates
inflated). Scans without a pose have no pose message and no TUM line; they are CSV rows with their
reason (``localizer.REASONS``).
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from bevdiffloc_core.localizer import Result, yaw_quaternion

__all__ = ["PoseBagWriter", "TumWriter", "CsvWriter", "CSV_COLUMNS", "GT_COLUMNS", "tum_stamp",
           "pose_message"]

POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"


def tum_stamp(stamp_ns: int) -> str:
    """Stamp in seconds with nanosecond precision, exact (integer arithmetic): 12.000000345."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return f"{sec}.{nsec:09d}"


def pose_message(result: Result, frame_id: str):
    """The rosbags ``PoseWithCovarianceStamped`` of a posed result: the scan's stamp, ``frame_id``,
    position (x, y, 0), the yaw quaternion, the row-major 6 x 6 covariance."""
    from bevdiffloc_core.bags import TYPESTORE

    t = TYPESTORE.types
    sec, nsec = divmod(int(result.stamp_ns), 1_000_000_000)
    x, y, yaw = (float(v) for v in result.pose)
    qx, qy, qz, qw = yaw_quaternion(yaw)
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                      frame_id=frame_id)
    cov = np.asarray(result.covariance, dtype=np.float64).reshape(-1)
    return t[POSE_COV_STAMPED](header=header, pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose,
                                                                                            covariance=cov))


class PoseBagWriter:
    """rosbag2 bag (MCAP or sqlite3) of ``PoseWithCovarianceStamped`` on ``topic``, one per posed scan.

    ``map_info`` goes into the bag's custom metadata exactly as ``bags.BagWriter`` writes it
    (``bags.encode_metadata``: ``bevdiffloc.<key>``, JSON for non-strings). Context manager; an
    exception inside the block aborts the bag. Raises BagError for an unknown storage or a path
    that cannot be written.
    """

    def __init__(self, path: str | Path, *, frame_id: str = "map", topic: str = "/pose",
                 map_info: dict | None = None, storage: str = "mcap") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        from bevdiffloc_core.bags import BagError

        plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
        if storage not in plugins:
            raise BagError(f"PoseBagWriter {path}: storage must be one of {sorted(plugins)}, got {storage!r}")
        self.path = Path(path)
        self.frame_id = frame_id
        self.topic = topic
        self.count = 0
        self._writer = Writer(self.path, version=9, storage_plugin=plugins[storage])
        self._map_info = dict(map_info or {})
        self._conn = None

    def __enter__(self) -> PoseBagWriter:
        from rosbags.rosbag2 import WriterError

        from bevdiffloc_core.bags import TYPESTORE, BagError, encode_metadata

        try:
            for key, text in encode_metadata(self._map_info).items():
                self._writer.set_custom_data(key, text)
            self._writer.open()
            self._conn = self._writer.add_connection(self.topic, POSE_COV_STAMPED, typestore=TYPESTORE)
        except (WriterError, OSError) as exc:
            raise BagError(f"cannot create pose bag {self.path}: {exc}") from exc
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self._writer.close()
        else:
            self._writer.abort()

    def write(self, result: Result) -> None:
        """Write the pose of a posed result (the others are skipped)."""
        if not result.ok:
            return
        from bevdiffloc_core.bags import TYPESTORE

        data = TYPESTORE.serialize_cdr(pose_message(result, self.frame_id), POSE_COV_STAMPED)
        self._writer.write(self._conn, int(result.stamp_ns), data)
        self.count += 1


class TumWriter:
    """TUM trajectory file: ``stamp_s x y z qx qy qz qw`` per posed scan (evo's ``tum`` format).

    A ``#`` header line names the columns (evo skips comment lines). Stamps in seconds with all
    nine nanosecond digits, positions in metres to the micrometre, z = 0.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.count = 0
        self._fh = None

    def __enter__(self) -> TumWriter:
        self._fh = open(self.path, "w", encoding="utf-8")
        self._fh.write("# timestamp tx ty tz qx qy qz qw\n")
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self._fh.close()

    def write(self, result: Result) -> None:
        """One line for a posed result."""
        if not result.ok:
            return
        x, y, yaw = (float(v) for v in result.pose)
        q = yaw_quaternion(yaw)
        quat = " ".join(f"{v:.9f}" for v in q)
        self._fh.write(f"{tum_stamp(result.stamp_ns)} {x:.6f} {y:.6f} 0.0 {quat}\n")
        self.count += 1


_COV_NAMES = ("x", "y", "yaw")
CSV_COLUMNS = (
    ["index", "stamp_ns", "status", "reason", "detail", "x", "y", "yaw"]
    + [f"cov_{a}_{b}" for a in _COV_NAMES for b in _COV_NAMES]
    + ["confidence", "in_bounds", "flags", "tuple", "verified", "inlier_ratio", "mode", "model_x", "model_y",
       "model_yaw"]
)
GT_COLUMNS = ["gt_x", "gt_y", "gt_yaw", "e_t_m", "e_yaw_deg"]
_POSE_FIELDS = 3 + 9 + 3  # x y yaw, covariance, confidence in_bounds flags


def map_columns(result: Result) -> list[str]:
    """``verified`` (true / false, empty without a map), ``inlier_ratio``, ``mode`` and the model's own
    pose ``model_x, model_y, model_yaw`` (empty when the model did not run for the scan)."""
    verified = "" if result.verified is None or not result.ok else ("true" if result.verified else "false")
    ratio = "" if not result.ok or result.verified is None or np.isnan(result.inlier_ratio) else \
        repr(float(result.inlier_ratio))
    model = [""] * 3 if result.model_pose is None else [repr(float(v)) for v in result.model_pose]
    return [verified, ratio, result.mode if result.ok else ""] + model


class CsvWriter:
    """CSV with one row per input scan: stamp, status ("pose" or the kind) and reason, pose, covariance.

    Columns :data:`CSV_COLUMNS`: the base frame's pose in metres/radians in the map frame,
    ``cov_a_b`` the (a, b) term of the published (x, y, yaw) covariance, ``flags`` joined by ``;``,
    ``tuple`` the frame indices joined by ``;``, then the map's columns (:func:`map_columns`); plus
    :data:`GT_COLUMNS` when ``with_gt`` (ground
    truth of the base frame and the errors of ``evaluate.pose_errors``; empty where the scan has no
    pose or no ground truth). Rows without a pose leave the pose columns empty.
    """

    def __init__(self, path: str | Path, *, with_gt: bool = False) -> None:
        self.path = Path(path)
        self.with_gt = with_gt
        self.count = 0
        self._fh = None
        self._csv = None

    def __enter__(self) -> CsvWriter:
        self._fh = open(self.path, "w", encoding="utf-8", newline="")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(CSV_COLUMNS + (GT_COLUMNS if self.with_gt else []))
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self._fh.close()

    def write(self, result: Result) -> None:
        """One row for any result."""
        row: list[Any] = [result.index, result.stamp_ns, result.kind]
        row += [result.reason or "", result.detail or ""]
        if result.ok:
            cov = np.asarray(result.covariance)[np.ix_([0, 1, 5], [0, 1, 5])].reshape(-1)
            row += [repr(float(v)) for v in result.pose] + [repr(float(c)) for c in cov]
            row += [repr(float(result.estimate.confidence)), int(bool(result.estimate.in_bounds)),
                    ";".join(result.flags)]
        else:
            row += [""] * _POSE_FIELDS
        row.append("" if result.tuple is None else ";".join(str(j) for j in result.tuple))
        row += map_columns(result)
        if self.with_gt:
            row += self._gt_columns(result)
        self._csv.writerow(row)
        self.count += 1

    @staticmethod
    def _gt_columns(result: Result) -> list[str]:
        if result.gt is None:
            return [""] * 5
        out = [repr(float(v)) for v in result.gt]
        if not result.ok:
            return out + ["", ""]
        from bevdiffloc_core.evaluate import pose_errors

        e_t, e_y = pose_errors(np.asarray(result.pose, dtype=np.float64)[None, :], result.gt[None, :])
        return out + [repr(float(e_t[0])), repr(float(e_y[0]))]
