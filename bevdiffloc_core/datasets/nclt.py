"""NCLT session -> frames (REFERENCE §8, §9).

Input (one session, e.g. ``2012-01-22``)::

    velodyne_sync/<utime_us>.bin   records <HHHBB: x, y, z uint16, intensity, laser id; m = raw*0.005 - 100
    velodyne_hits.bin              packets: 4 x uint16 magic 44444, uint32 n, uint64 utime, 4 pad, n records
    groundtruth_<date>.csv         no header: utime, x, y, z, roll, pitch, yaw (rad), NED; NaN rows

Frames: points turned z up (x, -y, -z); pose = the ground truth interpolated to the scan stamp
(linear position, slerp rotation; NaN rows skipped), NED -> ENU with ``geometry.ned_pose_to_enu``.

Frames of reference. ``velodyne_sync`` points are in the body frame (forward-right-down), so by
default the cloud's frame is ``body`` and the pose written is the body's ground truth, no extrinsic.
``velodyne_hits.bin`` points are read the same way (the sync files are made from them). With
``velodyne_extrinsic=True`` the points are taken to be in the Velodyne frame instead: the pose
becomes ``T_body · T_body_velodyne`` (default ``NCLT_BODY_TO_VELODYNE``, x y z m, roll pitch yaw
degrees) and the frame ``velodyne``.

Hits are cut into sweeps where the packets' azimuth wraps (the circular-mean azimuth of a
packet's hits jumps by more than π); a sweep is stamped with its first packet's utime; the partial
sweeps at the start and end of the file are dropped and counted.

Map origin: NCLT's ground truth is already in one local frame shared by all sessions; the default
origin (0, 0, 0) keeps it (in ENU order: east = NCLT y, north = NCLT x, up = -z).
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from bevdiffloc_core.bags import Frame, Trajectory
from bevdiffloc_core.datasets import DatasetError
from bevdiffloc_core.geometry import euler_to_matrix, matrix_to_quat, ned_pose_to_enu, se3

__all__ = [
    "NCLT_BODY_TO_VELODYNE",
    "DEFAULT_ORIGIN",
    "NCLTSequence",
    "body_to_velodyne_matrix",
    "decode_records",
    "load_sync_bin",
    "read_hits_packets",
    "hits_sweeps",
    "read_groundtruth",
]

#: body -> velodyne, x y z (m) roll pitch yaw (degrees), from the NCLT devkit.
NCLT_BODY_TO_VELODYNE = (0.002, -0.004, -0.957, 0.807, 0.166, -90.703)
DEFAULT_ORIGIN = (0.0, 0.0, 0.0)
HITS_MAGIC = 44444
RECORD = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])  # <HHHBB
_PACKET_HEADER = struct.Struct("<4HIQ4x")  # magic x4, num_hits, utime, pad: 24 bytes


def body_to_velodyne_matrix(xyzrpy_deg=NCLT_BODY_TO_VELODYNE) -> np.ndarray:
    """(4, 4) T_body_velodyne from x y z (m) roll pitch yaw (degrees), R = Rz·Ry·Rx."""
    x, y, z, r, p, yw = (float(v) for v in xyzrpy_deg)
    return se3(euler_to_matrix(np.radians(r), np.radians(p), np.radians(yw)), [x, y, z])


def decode_records(rec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``RECORD`` array -> (xyz (N, 3) float32 metres = raw·0.005 − 100, intensity (N,) float32)."""
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=-1).astype(np.float32) * np.float32(0.005)
    xyz -= np.float32(100.0)
    return xyz, rec["i"].astype(np.float32)


def load_sync_bin(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``velodyne_sync/<utime>.bin`` -> (xyz z-down body frame, intensity)."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) % RECORD.itemsize:
        raise DatasetError(
            f"{path}: {len(data)} bytes is not a multiple of the 8-byte <HHHBB record: "
            "truncated file or not a velodyne_sync scan?"
        )
    return decode_records(np.frombuffer(data, dtype=RECORD))


def read_hits_packets(path: str | os.PathLike) -> Iterator[tuple[int, np.ndarray]]:
    """Stream ``velodyne_hits.bin`` packets as (utime_us, RECORD array)."""
    path = Path(path)
    with path.open("rb") as fh:
        offset = 0
        while True:
            head = fh.read(_PACKET_HEADER.size)
            if not head:
                return
            if len(head) < _PACKET_HEADER.size:
                raise DatasetError(f"{path}: truncated packet header at byte {offset}")
            *magic, n, utime = _PACKET_HEADER.unpack(head)
            if any(m != HITS_MAGIC for m in magic):
                raise DatasetError(
                    f"{path}: bad packet magic {magic} at byte {offset} (expected 44444 x 4): "
                    "not a velodyne_hits.bin file or corrupt"
                )
            body = fh.read(n * RECORD.itemsize)
            if len(body) < n * RECORD.itemsize:
                raise DatasetError(
                    f"{path}: packet at byte {offset} declares {n} hits but the file ends "
                    f"after {len(body) // RECORD.itemsize}: truncated file"
                )
            yield utime, np.frombuffer(body, dtype=RECORD)
            offset += _PACKET_HEADER.size + len(body)


def hits_sweeps(
    path: str | os.PathLike, counts: dict | None = None
) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Cut hits packets into full sweeps at the azimuth wrap: yields (utime_us, xyz, intensity).

    ``counts`` (optional dict) receives "partial sweep" drops (the first and last sweep).
    """
    current: list[np.ndarray] = []
    start_utime = None
    last_az = None
    complete = False  # a wrap has been seen: the current sweep started at a wrap
    for utime, rec in read_hits_packets(path):
        if len(rec) == 0:
            continue
        xyz, _ = decode_records(rec)
        az = float(
            np.arctan2(
                np.sin(np.arctan2(xyz[:, 1], xyz[:, 0])).mean(),
                np.cos(np.arctan2(xyz[:, 1], xyz[:, 0])).mean(),
            )
        )
        if last_az is not None and abs(az - last_az) > np.pi:
            if current:
                if complete:
                    allrec = np.concatenate(current)
                    yield (start_utime, *decode_records(allrec))
                elif counts is not None:
                    counts["partial sweep"] = counts.get("partial sweep", 0) + 1
            current, start_utime, complete = [], None, True
        if start_utime is None:
            start_utime = utime
        current.append(rec)
        last_az = az
    if current and counts is not None:
        counts["partial sweep"] = counts.get("partial sweep", 0) + 1


def read_groundtruth(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, int]:
    """``groundtruth_<date>.csv`` -> (stamps µs (M,) int64, T_ned_body (M, 4, 4), number of NaN rows skipped).

    Seven comma-separated columns per line; rows with a NaN are skipped; stamps must increase.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: ground-truth file not found (groundtruth_<date>.csv)")
    rows, lines = [], []
    with path.open() as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            parts = line.split(",")
            if len(parts) != 7:
                raise DatasetError(
                    f"{path}:{lineno}: {len(parts)} columns, expected 7 (utime, x, y, z, roll, pitch, yaw)"
                )
            try:
                rows.append([float(v) for v in parts])
            except ValueError as exc:
                raise DatasetError(f"{path}:{lineno}: {exc}") from None
            lines.append(lineno)
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    ok = ~np.isnan(a).any(axis=1)
    skipped = int((~ok).sum())
    a, lines_a = a[ok], np.asarray(lines)[ok]
    if len(a) < 2:
        raise DatasetError(f"{path}: {len(a)} valid ground-truth row(s); at least two are needed")
    if not np.all(np.isfinite(a)):
        k = int(np.nonzero(~np.isfinite(a).all(axis=1))[0][0])
        raise DatasetError(f"{path}:{lines_a[k]}: infinite value")
    stamps = a[:, 0].astype(np.int64)
    bad = np.nonzero(np.diff(stamps) <= 0)[0]
    if len(bad):
        k = int(bad[0]) + 1
        raise DatasetError(
            f"{path}:{lines_a[k]}: utime {stamps[k]} is not after {stamps[k - 1]}; stamps must increase"
        )
    R = np.stack([euler_to_matrix(r, p, y) for r, p, y in a[:, 4:7]])
    return stamps, se3(R, a[:, 1:4]), skipped


def _find_groundtruth(root: Path) -> Path:
    date = root.name
    for folder in (root, root.parent, root.parent.parent):
        exact = folder / f"groundtruth_{date}.csv"
        if exact.is_file():
            return exact
    found = sorted(root.glob("groundtruth_*.csv"))
    if len(found) == 1:
        return found[0]
    raise DatasetError(
        f"{root}: no groundtruth_{date}.csv found in the session folder or its parents; "
        "give it with --groundtruth"
    )


class NCLTSequence:
    """Iterator of :class:`Frame` for one NCLT session (see the module docstring).

    root: the session folder holding ``velodyne_sync/`` (or ``velodyne_hits.bin``). source: "sync",
    "hits" or "auto" (sync if present). groundtruth: the csv (default: ``groundtruth_<folder name>.csv``
    in the folder or its parents). velodyne_extrinsic: False (points and pose of the body) or True
    (points in the Velodyne frame, pose T_body·T_body_velodyne); extrinsic: x y z roll pitch yaw (m,
    degrees). origin: (E, N, up) metres subtracted from the ENU positions. max_gap_s: largest
    ground-truth gap interpolated across; scans outside the ground truth are dropped and counted.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        source: str = "auto",
        groundtruth: str | os.PathLike | None = None,
        velodyne_extrinsic: bool = False,
        extrinsic=NCLT_BODY_TO_VELODYNE,
        origin=DEFAULT_ORIGIN,
        max_gap_s: float = 0.5,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: session folder not found")
        sync, hits = self.root / "velodyne_sync", self.root / "velodyne_hits.bin"
        if source == "auto":
            source = "sync" if sync.is_dir() else "hits" if hits.is_file() else ""
            if not source:
                raise DatasetError(
                    f"{self.root}: neither velodyne_sync/ nor velodyne_hits.bin found; "
                    "is this an NCLT session folder?"
                )
        if source not in ("sync", "hits"):
            raise DatasetError(f"unknown source {source!r}; use sync, hits or auto")
        self.source = source
        if source == "sync":
            if not sync.is_dir():
                raise DatasetError(f"{sync}: folder not found")
            self.files = self._sync_files(sync)
        elif not hits.is_file():
            raise DatasetError(f"{hits}: file not found")
        self.gt_path = Path(groundtruth) if groundtruth else _find_groundtruth(self.root)
        stamps, T_ned, self.nan_rows = read_groundtruth(self.gt_path)
        self.origin = tuple(float(v) for v in origin)
        e0, n0, u0 = self.origin
        T_ned = T_ned.copy()
        T_ned[:, :3, 3] -= [n0, e0, -u0]
        self._gt = Trajectory(
            stamps * 1000, T_ned[:, :3, 3], matrix_to_quat(T_ned[:, :3, :3]), int(round(max_gap_s * 1e9))
        )
        self.velodyne_extrinsic = bool(velodyne_extrinsic)
        self._T_body_points = body_to_velodyne_matrix(extrinsic) if velodyne_extrinsic else np.eye(4)
        self.frame_id = "velodyne" if velodyne_extrinsic else "body"
        self.dropped: dict[str, int] = {}
        self.map_info = {
            "map_frame": "map",
            "map_origin": list(self.origin),
            "dataset": "nclt",
            "sequence": self.root.name,
            "points_frame": self.frame_id,
            "origin_frame": "NCLT ground-truth frame in ENU order (y, x, -z)",
        }
        if velodyne_extrinsic:
            self.map_info["body_to_velodyne"] = [float(v) for v in extrinsic]

    @staticmethod
    def _sync_files(folder: Path) -> list[tuple[int, Path]]:
        files = []
        for p in folder.iterdir():
            if p.suffix != ".bin":
                continue
            if not p.stem.isdigit():
                raise DatasetError(f"{p}: scan files must be named <utime_us>.bin")
            files.append((int(p.stem), p))
        if not files:
            raise DatasetError(f"{folder}: no <utime>.bin scans")
        return sorted(files)

    def __len__(self) -> int:
        if self.source == "sync":
            return len(self.files)
        return 0  # hits: the number of sweeps is known only after reading the file

    def sensor_pose(self, stamp_us: int) -> np.ndarray | None:
        """T_map_points (ENU, z-up axes) at ``stamp_us`` or None outside the ground truth."""
        T = self._gt.at(int(stamp_us) * 1000)
        return None if T is None else ned_pose_to_enu(T @ self._T_body_points)

    def _scans(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        if self.source == "sync":
            for utime, path in self.files:
                yield (utime, *load_sync_bin(path))
        else:
            yield from hits_sweeps(self.root / "velodyne_hits.bin", self.dropped)

    def __iter__(self) -> Iterator[Frame]:
        self.dropped = {}
        index = 0
        for utime, xyz, inten in self._scans():
            pose = self.sensor_pose(utime)
            if pose is None:
                self.dropped["outside the ground truth or in a gap"] = (
                    self.dropped.get("outside the ground truth or in a gap", 0) + 1
                )
                continue
            yield Frame(
                int(utime) * 1000,
                xyz * np.array([1.0, -1.0, -1.0], np.float32),
                pose,
                self.frame_id,
                inten,
                index,
            )
            index += 1
        if index == 0:
            raise DatasetError(
                f"{self.root}: no scan could be converted (dropped: {self.dropped}); check that "
                f"{self.gt_path.name} covers the scan stamps"
            )
