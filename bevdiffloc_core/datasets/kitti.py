"""KITTI odometry sequence -> frames (the official ``data_odometry_*`` layout).

Input (one sequence, e.g. ``dataset/sequences/00``)::

    velodyne/NNNNNN.bin   little-endian float32 records x, y, z, reflectance (16 bytes a point)
    times.txt             one line per scan: seconds since the sequence start (e.g. 1.036594e-01)
    calib.txt             ``P0: 12 numbers`` ... ``P3:``, ``Tr: 12 numbers`` (3 x 4 row-major,
                          Velodyne -> left camera cam0: p_cam0 = Tr · p_velo)
    ../../poses/NN.txt    (sequences 00-10 only) one line per scan: 12 numbers, the 3 x 4 row-major
                          pose P_i of cam0 at scan i in the cam0 frame of scan 0

Frames: points as they are (the Velodyne frame is already x forward, y left, z up), reflectance as
``intensity``, frame ``velodyne``. Stamp = ``t0`` + the times.txt value, in integer nanoseconds
computed with decimal arithmetic (no float rounding of the ~1.3e9 s epoch). ``t0`` defaults to
``DEFAULT_T0`` (2011-10-03 13:00 UTC, the recording day of sequence 00): KITTI's times start at 0,
and a bag's stamps must be > 0.

Pose: the Velodyne pose in the map frame, ``T_i = Tr⁻¹ · P_i · Tr`` (Tr homogenised to 4 x 4). The
map frame is the Velodyne frame of the poses' reference, i.e. the first scan's (z up, origin 0 0 0;
T_0 is the identity when P_0 is). Each KITTI sequence has its own map frame: poses of different
sequences are not in one frame. A sequence without a poses file (11-21) gives frames without a pose.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from bevdiffloc_core.bags import Frame
from bevdiffloc_core.datasets import DatasetError

__all__ = [
    "DEFAULT_T0",
    "POINT",
    "KITTISequence",
    "load_velodyne_bin",
    "read_times",
    "read_calib_tr",
    "read_poses",
    "stamp_ns",
    "velodyne_poses",
]

#: Default stamp of times.txt's 0 s: 2011-10-03 13:00:00 UTC (recording day of sequence 00).
DEFAULT_T0 = "1317646800.0"
POINT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "<f4")])  # 16 bytes
_ROTATION_TOL = 1e-2  # largest |R·Rᵀ - I| entry accepted for a pose / Tr rotation


def _decimal(value, what: str) -> Decimal:
    try:
        d = Decimal(str(value).strip())
    except InvalidOperation:
        raise DatasetError(f"{what}: {value!r} is not a number") from None
    if not d.is_finite():
        raise DatasetError(f"{what}: {value!r} is not a finite number")
    return d


def stamp_ns(t0, seconds) -> int:
    """``t0 + seconds`` (numbers or decimal strings) as integer nanoseconds, rounded half to even.

    Decimal arithmetic: ``stamp_ns("1317646800.0", "1.036594e-01") == 1317646800103659400`` exactly.
    Floats are taken by their shortest repr (0.1 -> "0.1").
    """
    total = _decimal(t0, "t0") + _decimal(seconds, "seconds")
    return int(total.scaleb(9).to_integral_value(rounding=ROUND_HALF_EVEN))


def _lines(path: Path, what: str) -> list[tuple[int, str]]:
    """(line number, stripped text) of every line up to the last non-empty one; an empty line
    before it is an error (it would shift the scan numbering)."""
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not a text file ({exc}); is it the {what}?") from None
    lines = text.rstrip().splitlines()
    out = []
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            raise DatasetError(
                f"{path}:{lineno}: empty line; the {what} has one line per scan. Fix: remove the line"
            )
        out.append((lineno, line.strip()))
    return out


def read_times(path: str | os.PathLike) -> list[Decimal]:
    """``times.txt`` -> seconds (Decimal) per scan; one number a line, strictly increasing."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(
            f"{path}: file not found; a KITTI odometry sequence folder (sequences/NN) holds times.txt "
            "and velodyne/. Fix: give the sequence folder"
        )
    times: list[Decimal] = []
    for lineno, line in _lines(path, "times.txt"):
        parts = line.split()
        if len(parts) != 1:
            raise DatasetError(f"{path}:{lineno}: {len(parts)} values, expected one number (seconds)")
        t = _decimal(parts[0], f"{path}:{lineno}")
        if times and t <= times[-1]:
            raise DatasetError(
                f"{path}:{lineno}: {parts[0]} s is not after the previous line's {times[-1]} s; "
                "times must increase"
            )
        times.append(t)
    if not times:
        raise DatasetError(f"{path}: empty; expected one line (seconds) per scan in velodyne/")
    return times


def _matrix34(parts: list[str], where: str, what: str) -> np.ndarray:
    """12 strings -> (4, 4) float64 homogenised, with a check that the 3 x 3 part is a rotation."""
    if len(parts) != 12:
        raise DatasetError(
            f"{where}: {what} has {len(parts)} numbers, expected 12 (a 3 x 4 row-major matrix)"
        )
    try:
        vals = [float(v) for v in parts]
    except ValueError as exc:
        raise DatasetError(f"{where}: {what}: {exc}") from None
    T = np.eye(4)
    T[:3, :] = np.asarray(vals, dtype=np.float64).reshape(3, 4)
    if not np.all(np.isfinite(T)):
        raise DatasetError(f"{where}: {what} has a non-finite number")
    R = T[:3, :3]
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > _ROTATION_TOL or np.linalg.det(R) <= 0:
        raise DatasetError(
            f"{where}: {what}: the left 3 x 3 block is not a rotation (|R·Rᵀ - I| = {err:.3g}, "
            f"det {np.linalg.det(R):.3g}); is the file in KITTI's 3 x 4 row-major format?"
        )
    return T


def read_calib_tr(path: str | os.PathLike) -> np.ndarray:
    """``calib.txt`` -> (4, 4) Tr, Velodyne -> cam0 (``p_cam0 = Tr · p_velo``)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(
            f"{path}: file not found; the LiDAR poses need Tr (Velodyne -> cam0) from the sequence's "
            "calib.txt. Fix: give it with --calib"
        )
    for lineno, line in _lines_any(path):
        key, sep, rest = line.partition(":")
        if sep and key.strip() == "Tr":
            return _matrix34(rest.split(), f"{path}:{lineno}", "Tr")
    raise DatasetError(
        f"{path}: no 'Tr:' line (the 3 x 4 Velodyne -> cam0 transform); is it the odometry calib.txt "
        "(the raw-data calib_velo_to_cam.txt has another format)? Fix: give the sequence's calib.txt "
        "with --calib"
    )


def _lines_any(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not a text file ({exc})") from None
    return [(n, line.strip()) for n, line in enumerate(text.splitlines(), 1) if line.strip()]


def read_poses(path: str | os.PathLike, expected: int | None = None) -> np.ndarray:
    """``poses/NN.txt`` -> (N, 4, 4) cam0 poses P_i; ``expected``: the number of scans it must hold."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(
            f"{path}: poses file not found. Fix: give the sequence's poses/NN.txt with --poses"
        )
    poses = [
        _matrix34(line.split(), f"{path}:{lineno}", "pose") for lineno, line in _lines(path, "poses file")
    ]
    if expected is not None and len(poses) != expected:
        raise DatasetError(
            f"{path}: {len(poses)} poses but the sequence has {expected} scans (times.txt lines); the "
            "poses file has one line per scan. Is it another sequence's? Fix: give the right one with --poses"
        )
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def velodyne_poses(P: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """(N, 4, 4) Velodyne poses ``Tr⁻¹ · P_i · Tr`` from cam0 poses P (N, 4, 4) and Tr (4, 4)."""
    return np.linalg.inv(Tr) @ np.asarray(P, dtype=np.float64) @ Tr


def load_velodyne_bin(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``velodyne/NNNNNN.bin`` -> (xyz (N, 3) float32, reflectance (N,) float32)."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) % POINT.itemsize:
        raise DatasetError(_size_message(path, len(data)))
    rec = np.frombuffer(data, dtype=POINT)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=-1).astype(np.float32)
    return xyz, rec["r"].astype(np.float32)


def _size_message(path: Path, size: int) -> str:
    return (
        f"{path}: {size} bytes is not a multiple of the 16-byte point record (float32 x, y, z, "
        "reflectance): truncated file or not a KITTI velodyne scan? Fix: extract it again from "
        "data_odometry_velodyne.zip"
    )


class KITTISequence:
    """Iterator of :class:`Frame` for one KITTI odometry sequence (see the module docstring).

    root: ``sequences/NN`` (velodyne/, times.txt, calib.txt). poses: the poses file (default
    ``root/../../poses/NN.txt``; without one, and without ``poses``, frames have no pose and
    ``has_poses`` is False). calib: calib.txt with ``Tr`` (default ``root/calib.txt``; needed only
    with poses). t0: seconds (number or decimal string) added to times.txt. Every input is checked
    here, before the first frame: scan files against times.txt, their sizes, the poses' count.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        poses: str | os.PathLike | None = None,
        calib: str | os.PathLike | None = None,
        t0=DEFAULT_T0,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: sequence folder not found (expected dataset/sequences/NN)")
        self.name = Path(os.path.abspath(self.root)).name
        velodyne = self.root / "velodyne"
        if not velodyne.is_dir():
            raise DatasetError(
                f"{velodyne}: folder not found; a KITTI odometry sequence folder (sequences/NN) holds "
                "velodyne/NNNNNN.bin scans (data_odometry_velodyne.zip). Fix: give the sequence folder"
            )
        self.times_path = self.root / "times.txt"
        self.times = read_times(self.times_path)
        self.t0 = _decimal(t0, "t0")
        self.stamps_ns = [stamp_ns(self.t0, t) for t in self.times]
        if self.stamps_ns[0] <= 0:
            raise DatasetError(
                f"{self.times_path}:1: stamp t0 + {self.times[0]} s = {self.stamps_ns[0]} ns; bag stamps "
                "must be > 0. Fix: a larger --t0"
            )
        self.files = self._scan_files(velodyne)
        self.dropped: dict[str, int] = {}

        default_poses = Path(os.path.abspath(self.root)).parent.parent / "poses" / f"{self.name}.txt"
        self.poses_path: Path | None = Path(poses) if poses is not None else (
            default_poses if default_poses.is_file() else None
        )
        self.default_poses_path = default_poses
        self.calib_path = Path(calib) if calib is not None else self.root / "calib.txt"
        self.Tr: np.ndarray | None = None
        if self.poses_path is not None or self.calib_path.is_file() or calib is not None:
            self.Tr = read_calib_tr(self.calib_path)
        self.poses: np.ndarray | None = None
        if self.poses_path is not None:
            P = read_poses(self.poses_path, expected=len(self.times))
            self.poses = velodyne_poses(P, self.Tr)
        self.map_info = {
            "map_frame": "map",
            "map_origin": [0.0, 0.0, 0.0],
            "dataset": "kitti",
            "sequence": self.name,
            "points_frame": "velodyne",
            "origin_frame": f"Velodyne frame of KITTI sequence {self.name}'s first scan (x forward, "
            "y left, z up); each sequence has its own",
            "t0": str(self.t0),  # seconds added to times.txt, exact (numbers come back as strings)
            "ground_truth": "poses" if self.poses is not None else "none",
        }
        if self.Tr is not None:
            self.map_info["velodyne_to_cam0"] = [float(v) for v in self.Tr[:3, :].ravel()]

    @property
    def has_poses(self) -> bool:
        return self.poses is not None

    def _scan_files(self, folder: Path) -> list[Path]:
        found: dict[int, Path] = {}
        for p in folder.iterdir():
            if p.suffix != ".bin":
                continue
            if not p.stem.isdigit():
                raise DatasetError(f"{p}: scan files must be named NNNNNN.bin (the scan number)")
            k = int(p.stem)
            if k in found:
                raise DatasetError(f"{p}: scan {k} is also {found[k]}; remove one of them")
            found[k] = p
        files = []
        for k, t in enumerate(self.times):
            path = found.get(k)
            if path is None:  # times.txt has no empty lines (read_times), so line k + 1 is scan k
                raise DatasetError(
                    f"{folder / f'{k:06d}.bin'}: missing; {self.times_path}:{k + 1} ({t} s) is scan {k}. "
                    "times.txt has one line per velodyne/NNNNNN.bin. Fix: restore the scan (extract "
                    "data_odometry_velodyne.zip again) or give the matching times.txt"
                )
            size = path.stat().st_size
            if size % POINT.itemsize:
                raise DatasetError(_size_message(path, size))
            files.append(path)
        if len(found) != len(files):
            extra = sorted(set(found) - set(range(len(files))))
            raise DatasetError(
                f"{self.times_path}: {len(self.times)} lines but {folder} has {len(found)} .bin scans "
                f"({found[extra[0]].name} and {len(extra) - 1} more have no times.txt line); times.txt "
                "has one line per scan. Fix: give the sequence's own times.txt"
            )
        return files

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self) -> Iterator[Frame]:
        self.dropped = {}
        for index, (path, stamp) in enumerate(zip(self.files, self.stamps_ns, strict=True)):
            xyz, refl = load_velodyne_bin(path)
            pose = None if self.poses is None else self.poses[index]
            yield Frame(stamp, xyz, pose, "velodyne", refl, index)
