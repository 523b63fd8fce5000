"""Oxford Radar RobotCar sequence folder -> frames (REFERENCE §7, §9).

Input layout (one sequence, e.g. ``2019-01-11-14-02-26-radar-oxford-10k/``)::

    velodyne_left.timestamps        lines "<utime_us> <int>"
    velodyne_left/<utime_us>.bin    float32 LE planar (4, N): x..., y..., z..., intensity...
    velodyne_left/<utime_us>.png    106 x C uint8 raw packets (see decode_velodyne_png)
    velodyne_right[.timestamps]     same, optional (merged into the left cloud)
    gps/ins.csv                     header + 15 columns (northing, easting, down, roll, pitch, yaw, ...)

Output frames: points of ``velodyne_left`` (right sweep merged in when asked) in the
``velodyne_left`` frame turned z up (x, -y, -z); pose ``T_map_velodyne_left`` in ENU metres,
``map = UTM(E, N, up) - origin``. Sensor pose = INS(t) · inv(T_ins) · T_vel (extrinsics in the
stereo-camera frame, R = Rz·Ry·Rx), INS interpolated to the scan stamp (linear position, slerp),
then NED → ENU with ``geometry.ned_pose_to_enu`` (yaw_ENU = π/2 − yaw_NED).

Map origin: every sequence of the dataset shares one map frame. The default origin is the fixed
UTM zone 30U point ``DEFAULT_ORIGIN`` = (E 620000, N 5735000, up 0) m in central Oxford, a few
hundred metres from the routes; ``origin="first"`` uses this sequence's first INS row instead (then
sequences no longer share a frame). The origin is recorded in the bag as ``bevdiffloc.map_origin``
[E, N, up].
"""

from __future__ import annotations

import csv
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from bevdiffloc_core.bags import Frame, Trajectory
from bevdiffloc_core.datasets import DatasetError
from bevdiffloc_core.geometry import euler_to_matrix, inv_se3, matrix_to_quat, ned_pose_to_enu, se3

__all__ = [
    "OXFORD_EXTRINSICS",
    "HDL32E_ELEVATIONS",
    "DEFAULT_ORIGIN",
    "OxfordSequence",
    "extrinsic_matrix",
    "load_velodyne_bin",
    "load_velodyne_png",
    "decode_velodyne_png",
    "read_timestamps",
    "read_ins",
]

#: x y z roll pitch yaw (m, rad) in the stereo-camera frame (SDK extrinsics/*.txt).
OXFORD_EXTRINSICS: dict[str, tuple[float, ...]] = {
    "ins": (-1.7132, 0.1181, 1.1948, -0.0125, 0.0400, 0.0050),
    "velodyne_left": (-0.60072, -0.34077, -0.26837, -0.0053948, -0.041998, -3.1337),
    "velodyne_right": (-0.61153, 0.55676, -0.27023, 0.0027052, -0.041999, -3.1357),
}
#: HDL-32E laser elevations (rad) in the Oxford SDK's z-down sensor convention, laser k = row k.
HDL32E_ELEVATIONS = np.array(
    [
        -0.1862,
        -0.1628,
        -0.1396,
        -0.1164,
        -0.0930,
        -0.0698,
        -0.0466,
        -0.0232,
        0.0,
        0.0232,
        0.0466,
        0.0698,
        0.0930,
        0.1164,
        0.1396,
        0.1628,
        0.1862,
        0.2094,
        0.2327,
        0.2560,
        0.2793,
        0.3025,
        0.3259,
        0.3491,
        0.3723,
        0.3957,
        0.4189,
        0.4421,
        0.4655,
        0.4887,
        0.5119,
        0.5353,
    ]
)
HDL32E_BASE_TO_FIRE_HEIGHT = 0.090805  # m
HDL32E_RANGE_RESOLUTION = 0.002  # m per count
HDL32E_MIN_RANGE = 1.0  # m
#: Map origin shared by all Oxford sequences: UTM 30U (easting, northing, up), metres.
DEFAULT_ORIGIN = (620000.0, 5735000.0, 0.0)
INS_COLUMNS = ("timestamp", "northing", "easting", "down", "roll", "pitch", "yaw")


def extrinsic_matrix(xyzrpy) -> np.ndarray:
    """(4, 4) transform from ``x y z roll pitch yaw`` (m, rad), R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    x, y, z, roll, pitch, yaw = (float(v) for v in xyzrpy)
    return se3(euler_to_matrix(roll, pitch, yaw), [x, y, z])


# --------------------------------------------------------------------------- scans


def load_velodyne_bin(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Planar float32 ``.bin`` -> (xyz (N, 3) float32 in the z-down sensor frame, intensity (N,))."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) % 16:
        raise DatasetError(
            f"{path}: {len(data)} bytes is not a multiple of 16 (4 float32 rows x N points): truncated file?"
        )
    planar = np.frombuffer(data, dtype="<f4").reshape(4, -1)
    xyz = np.ascontiguousarray(planar[:3].T, dtype=np.float32)
    return xyz, planar[3].astype(np.float32)


def decode_velodyne_png(img: np.ndarray, where: str = "png") -> tuple[np.ndarray, np.ndarray]:
    """Raw HDL-32E packet image (106, C) uint8 -> (xyz (N, 3) float32 z-down sensor frame, intensity).

    Rows 0-31 intensity; rows 32-95 range uint16 LE (laser k: low byte row 32+2k, high byte 33+2k)
    x 0.002 m; rows 96-97 azimuth uint16 LE in 1/100 degree; rows 98-105 int64 µs stamps (unused).
    Points with range <= 1 m are dropped; the rest come in firing order (column, then laser).
    x = sin(az)·r·cos(el), y = -cos(az)·r·cos(el), z = r·sin(el) - 0.090805 (REFERENCE §7).
    """
    img = np.asarray(img)
    if img.ndim != 2 or img.shape[0] != 106 or img.dtype != np.uint8:
        raise DatasetError(
            f"{where}: expected a 106-row 8-bit grayscale image, got shape {img.shape} dtype {img.dtype}"
        )
    intensity = img[:32].astype(np.float32)
    ranges = (
        img[32:96:2].astype(np.uint16) | (img[33:96:2].astype(np.uint16) << 8)
    ) * HDL32E_RANGE_RESOLUTION
    azimuth = (img[96].astype(np.uint16) | (img[97].astype(np.uint16) << 8)) * (np.pi / 18000.0)
    el = HDL32E_ELEVATIONS[:, None]
    xy = np.cos(el) * ranges
    x = np.sin(azimuth)[None, :] * xy
    y = -np.cos(azimuth)[None, :] * xy
    z = np.sin(el) * ranges - HDL32E_BASE_TO_FIRE_HEIGHT
    valid = (ranges > HDL32E_MIN_RANGE).T  # points in firing order: column by column, laser 0..31
    xyz = np.stack([x.T[valid], y.T[valid], z.T[valid]], axis=-1).astype(np.float32)
    return xyz, intensity.T[valid]


def load_velodyne_png(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a raw ``.png`` packet image and decode it (see decode_velodyne_png)."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as im:
            if im.mode != "L":
                raise DatasetError(f"{path}: PNG mode {im.mode!r}, expected 8-bit grayscale ('L')")
            img = np.asarray(im, dtype=np.uint8)
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise DatasetError(f"{path}: not a readable PNG ({exc}); truncated download?") from exc
    return decode_velodyne_png(img, str(path))


def read_timestamps(path: str | os.PathLike) -> np.ndarray:
    """``<sensor>.timestamps`` (lines ``<utime_us> <int>``) -> (M,) int64 µs, strictly increasing."""
    path = Path(path)
    stamps = []
    with path.open() as fh:
        for lineno, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            try:
                stamps.append(int(parts[0]))
            except ValueError:
                raise DatasetError(
                    f"{path}:{lineno}: expected '<utime_us> <int>', got {line.strip()!r}"
                ) from None
            if len(stamps) > 1 and stamps[-1] <= stamps[-2]:
                raise DatasetError(
                    f"{path}:{lineno}: timestamp {stamps[-1]} is not after {stamps[-2]}; stamps must increase"
                )
    if not stamps:
        raise DatasetError(f"{path}: no timestamps")
    return np.asarray(stamps, dtype=np.int64)


def read_ins(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``gps/ins.csv`` -> (stamps (M,) int64 µs, T_ned_ins (M, 4, 4) float64, UTM northing/easting/down).

    Columns found by header name (timestamp, northing, easting, down, roll, pitch, yaw); string
    columns (ins_status, utm_zone) are ignored. Errors name the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: INS file not found (expected <sequence>/gps/ins.csv)")
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise DatasetError(f"{path}: empty file, expected a header line and INS rows")
        names = [h.strip() for h in header]
        missing = [c for c in INS_COLUMNS if c not in names]
        if missing:
            raise DatasetError(
                f"{path}:1: missing column(s) {', '.join(missing)} (header: {', '.join(names)})"
            )
        idx = [names.index(c) for c in INS_COLUMNS]
        rows = []
        for lineno, row in enumerate(reader, 2):
            if not row or not "".join(row).strip():
                continue
            if len(row) != len(names):
                raise DatasetError(f"{path}:{lineno}: {len(row)} columns, the header has {len(names)}")
            try:
                rows.append([float(row[i]) for i in idx])
            except ValueError as exc:
                raise DatasetError(f"{path}:{lineno}: {exc}") from None
    if len(rows) < 2:
        raise DatasetError(f"{path}: {len(rows)} INS row(s); at least two are needed to interpolate")
    a = np.asarray(rows)
    stamps = a[:, 0].astype(np.int64)
    bad = np.nonzero(np.diff(stamps) <= 0)[0]
    if len(bad):
        k = int(bad[0]) + 1
        raise DatasetError(
            f"{path}:{k + 2}: timestamp {stamps[k]} is not after {stamps[k - 1]}; INS stamps must increase"
        )
    if not np.all(np.isfinite(a)):
        k = int(np.nonzero(~np.isfinite(a).all(axis=1))[0][0])
        raise DatasetError(f"{path}:{k + 2}: non-finite value in an INS row")
    R = np.stack([euler_to_matrix(r, p, y) for r, p, y in a[:, 4:7]])
    return stamps, se3(R, a[:, 1:4])


# --------------------------------------------------------------------------- sequence


def _scan_stamps(root: Path, sensor: str) -> np.ndarray:
    ts_file = root / f"{sensor}.timestamps"
    if ts_file.is_file():
        return read_timestamps(ts_file)
    folder = root / sensor
    if not folder.is_dir():
        raise DatasetError(
            f"{root}: neither {ts_file.name} nor {sensor}/ found; is this an Oxford sequence folder?"
        )
    stamps = sorted(
        int(p.stem) for p in folder.iterdir() if p.suffix in (".bin", ".png") and p.stem.isdigit()
    )
    if not stamps:
        raise DatasetError(f"{folder}: no <utime>.bin or <utime>.png scans")
    return np.asarray(stamps, dtype=np.int64)


class OxfordSequence:
    """Iterator of :class:`Frame` for one Oxford Radar RobotCar sequence (see the module docstring).

    root: the sequence folder. merge_right: also read velodyne_right and merge each right sweep
    paired by nearest stamp (within ``pair_tol_s``) into the left frame. extrinsics: overrides of
    ``OXFORD_EXTRINSICS`` by name ("ins", "velodyne_left", "velodyne_right"). origin: (E, N, up)
    metres or "first". fmt: "auto" (per scan, .bin else .png), "bin" or "png". max_gap_s: largest
    INS gap interpolated across. Scans outside the INS time range (or across a gap), and scans
    whose file is missing, are dropped and counted in ``dropped``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        merge_right: bool = False,
        extrinsics: dict | None = None,
        origin=DEFAULT_ORIGIN,
        fmt: str = "auto",
        max_gap_s: float = 0.5,
        pair_tol_s: float = 0.025,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: sequence folder not found")
        if fmt not in ("auto", "bin", "png"):
            raise DatasetError(f"unknown scan format {fmt!r}; use auto, bin or png")
        self.fmt = fmt
        ext = dict(OXFORD_EXTRINSICS)
        for key, value in (extrinsics or {}).items():
            if key not in ext:
                raise DatasetError(f"unknown extrinsic {key!r}; known: {', '.join(ext)}")
            ext[key] = tuple(float(v) for v in value)
        self.extrinsics = ext
        T_ins = extrinsic_matrix(ext["ins"])
        self._T_ins_left = inv_se3(T_ins) @ extrinsic_matrix(ext["velodyne_left"])
        self._T_left_right = inv_se3(extrinsic_matrix(ext["velodyne_left"])) @ extrinsic_matrix(
            ext["velodyne_right"]
        )

        self.stamps_us = _scan_stamps(self.root, "velodyne_left")
        ins_stamps, T_ned = read_ins(self.root / "gps" / "ins.csv")
        if isinstance(origin, str):
            if origin != "first":
                raise DatasetError(f"origin {origin!r}: give 'first' or three numbers E N up")
            n0, e0, d0 = T_ned[0, :3, 3]
            origin = (e0, n0, -d0)
        self.origin = tuple(float(v) for v in origin)
        e0, n0, u0 = self.origin
        T_ned = T_ned.copy()
        T_ned[:, :3, 3] -= [n0, e0, -u0]  # NED relative to the origin
        self._ins = Trajectory(
            ins_stamps * 1000, T_ned[:, :3, 3], matrix_to_quat(T_ned[:, :3, :3]), int(round(max_gap_s * 1e9))
        )
        self.merge_right = merge_right
        self._right_stamps = _scan_stamps(self.root, "velodyne_right") if merge_right else None
        self.pair_tol_us = int(round(pair_tol_s * 1e6))
        self.dropped: dict[str, int] = {}
        self.unpaired = 0
        self.map_info = {
            "map_frame": "map",
            "map_origin": list(self.origin),
            "dataset": "oxford",
            "sequence": self.root.name.removesuffix("-radar-oxford-10k") or self.root.name,
            "points_frame": "velodyne_left",
            "origin_frame": "UTM zone 30U, ENU (easting, northing, up)",
        }

    def __len__(self) -> int:
        return len(self.stamps_us)

    def _scan_file(self, sensor: str, stamp_us: int) -> Path | None:
        folder = self.root / sensor
        for suffix in (".bin", ".png") if self.fmt == "auto" else (f".{self.fmt}",):
            p = folder / f"{stamp_us}{suffix}"
            if p.is_file():
                return p
        return None

    @staticmethod
    def load_scan(path: Path) -> tuple[np.ndarray, np.ndarray]:
        """Either format -> (xyz z-down sensor frame, intensity)."""
        return load_velodyne_bin(path) if path.suffix == ".bin" else load_velodyne_png(path)

    def sensor_pose(self, stamp_us: int) -> np.ndarray | None:
        """T_map_velodyne_left (ENU, z-up sensor axes) at ``stamp_us``, or None outside the INS."""
        T_ned_ins = self._ins.at(int(stamp_us) * 1000)
        if T_ned_ins is None:
            return None
        return ned_pose_to_enu(T_ned_ins @ self._T_ins_left)

    def _drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def _right_partner(self, stamp_us: int) -> Path | None:
        rs = self._right_stamps
        i = int(np.searchsorted(rs, stamp_us))
        best = min((j for j in (i - 1, i) if 0 <= j < len(rs)), key=lambda j: abs(int(rs[j]) - stamp_us))
        if abs(int(rs[best]) - stamp_us) > self.pair_tol_us:
            return None
        return self._scan_file("velodyne_right", int(rs[best]))

    def __iter__(self) -> Iterator[Frame]:
        self.dropped, self.unpaired = {}, 0
        index = 0
        for stamp_us in self.stamps_us.tolist():
            pose = self.sensor_pose(stamp_us)
            if pose is None:
                self._drop("outside the INS time range or in an INS gap")
                continue
            path = self._scan_file("velodyne_left", stamp_us)
            if path is None:
                self._drop("scan file missing")
                continue
            xyz, inten = self.load_scan(path)
            if self.merge_right:
                rpath = self._right_partner(stamp_us)
                if rpath is None:
                    self.unpaired += 1
                else:
                    rxyz, rint = self.load_scan(rpath)
                    R, t = self._T_left_right[:3, :3], self._T_left_right[:3, 3]
                    xyz = np.concatenate([xyz, (rxyz.astype(np.float64) @ R.T + t).astype(np.float32)])
                    inten = np.concatenate([inten, rint])
            pts = xyz * np.array([1.0, -1.0, -1.0], np.float32)  # z-down -> z-up (x, -y, -z)
            yield Frame(stamp_us * 1000, pts, pose, "velodyne_left", inten, index)
            index += 1
        if index == 0:
            raise DatasetError(
                f"{self.root}: no scan could be converted (dropped: {self.dropped}); check that "
                "the INS covers the scan stamps"
            )
