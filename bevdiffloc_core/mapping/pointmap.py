""":class:`PointMap`: the map a model is verified against, and its compact file format.

A map holds the static structure seen by the training drives, in the map frame of their bags:

* ``points`` (M, 3) float32, metres, map frame (ENU): one point per occupied voxel, the mean of the
  scan points that fell into it;
* ``voxel``: the voxel size the map was built with (metres);
* ``poses`` (K, 6) float32: ``x y z roll pitch yaw`` of the training scans' sensor (map frame), used
  for the height, roll and pitch of a planar hypothesis (the model gives only x, y, yaw);
* ``info``: the map frame's metadata as the bags state it (``map_frame``, ``map_origin``,
  ``dataset``) plus how the map was built (``sources``, ``scans``, ``min_hits``, ``seconds``).

File (``*.map.npz``, ``numpy.savez_compressed``, no pickles): ``cells`` int32 (M, 3) = voxel index
floor(p / voxel), sorted; ``offsets`` uint8 (M, 3) = the position inside the voxel in 1/255 steps
(0.4 m voxels: 1.6 mm); ``poses`` float32; ``info`` the JSON metadata as bytes. About 6 bytes a
point after compression, against 12 for float32 coordinates.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["PointMap", "MapError", "MAP_SUFFIX", "FORMAT", "map_path_for", "check_map_info"]

MAP_SUFFIX = ".map.npz"
FORMAT = "bevdiffloc-map-1"


class MapError(ValueError):
    """A map that cannot be built, read or used with this model; the message names the file and the fix."""


def map_path_for(checkpoint: str | Path) -> Path:
    """The map that belongs to a checkpoint: ``model.pt`` -> ``model.map.npz`` beside it."""
    p = Path(checkpoint)
    return p.with_name(p.stem + MAP_SUFFIX)


def _origin(value):
    if value is None:
        return None
    if isinstance(value, str):
        value = json.loads(value)
    return np.asarray(value, dtype=np.float64).reshape(-1)


def check_map_info(map_info: dict, other: dict | None, where: str, other_name: str) -> None:
    """Raise :class:`MapError` when two map-frame descriptions disagree where both state them:
    ``dataset``, ``map_frame`` and ``map_origin`` (x, y within 1 m; a checkpoint may call it
    ``origin``). ``where`` names the map file, ``other_name`` the model or bag it is checked against."""
    other = other or {}
    problems = []
    for key in ("dataset", "map_frame"):
        a, b = map_info.get(key), other.get(key)
        if a and b and str(a) != str(b):
            problems.append(f"{key} {a!r} (map) vs {b!r} ({other_name})")
    mo = _origin(map_info.get("map_origin"))
    oo = _origin(other.get("map_origin", other.get("origin")))
    if mo is not None and oo is not None and (len(mo) < 2 or len(oo) < 2 or
                                              np.linalg.norm(mo[:2] - oo[:2]) > 1.0):
        problems.append(f"map_origin {mo.tolist()} (map) vs {oo.tolist()} ({other_name})")
    if problems:
        raise MapError(f"map {where} does not belong to {other_name}: {'; '.join(problems)}. Fix: build the "
                       "map from that model's training bags (build_map BAGS --out FILE) and pass it with "
                       "map:=FILE, or map:=none for the model alone.")


@dataclass
class PointMap:
    """Points of the static map (see the module docstring)."""

    points: np.ndarray
    voxel: float
    poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 6), np.float32))
    info: dict = field(default_factory=dict)
    path: str = ""

    def __post_init__(self) -> None:
        self.points = np.ascontiguousarray(self.points, dtype=np.float32).reshape(-1, 3)
        self.poses = np.ascontiguousarray(self.poses, dtype=np.float32).reshape(-1, 6)
        if not (math.isfinite(self.voxel) and self.voxel > 0):
            raise MapError(f"map {self.path or '(in memory)'}: voxel must be > 0, got {self.voxel}")

    def __len__(self) -> int:
        return len(self.points)

    @property
    def bounds(self) -> np.ndarray:
        """[xmin, ymin, xmax, ymax] of the map points (metres, map frame)."""
        if len(self.points) == 0:
            return np.zeros(4)
        lo, hi = self.points[:, :2].min(0), self.points[:, :2].max(0)
        return np.concatenate([lo, hi]).astype(np.float64)

    # ------------------------------------------------------------------ file
    def save(self, path: str | Path) -> Path:
        """Write ``path`` (``.map.npz`` is appended when missing); returns the path written."""
        path = Path(path)
        if not str(path).endswith(MAP_SUFFIX):
            path = Path(str(path) + MAP_SUFFIX)
        scaled = self.points.astype(np.float64) / self.voxel
        cells = np.floor(scaled)
        offsets = np.clip(np.round((scaled - cells) * 255.0), 0, 255).astype(np.uint8)
        cells = cells.astype(np.int32)
        order = np.lexsort((cells[:, 2], cells[:, 1], cells[:, 0]))
        info = dict(self.info, format=FORMAT, voxel=float(self.voxel), points=int(len(self.points)))
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".partial.npz")
        try:
            np.savez_compressed(tmp, cells=cells[order], offsets=offsets[order], poses=self.poses,
                                info=np.frombuffer(json.dumps(info).encode(), dtype=np.uint8))
            tmp.replace(path)
        except OSError as exc:
            raise MapError(f"cannot write map {path}: {exc}. Fix: choose a writable --out") from exc
        return path

    @classmethod
    def load(cls, path: str | Path) -> PointMap:
        """Read a ``.map.npz`` written by :meth:`save`; MapError names the file and the fix."""
        path = Path(path)
        fix = "Fix: rebuild it with build_map BAGS --out FILE, or pass map:=none for the model alone."
        if not path.is_file():
            raise MapError(f"map file {path} does not exist. {fix}")
        try:
            with np.load(path, allow_pickle=False) as z:
                cells, offsets, poses = z["cells"], z["offsets"], z["poses"]
                info = json.loads(bytes(z["info"]).decode())
        except (OSError, ValueError, KeyError, EOFError) as exc:
            raise MapError(f"map file {path} is not a readable bevdiffloc map ({exc}). {fix}") from exc
        if info.get("format") != FORMAT:
            raise MapError(f"map file {path} has format {info.get('format')!r}, expected {FORMAT!r}. {fix}")
        if cells.ndim != 2 or cells.shape[1] != 3 or offsets.shape != cells.shape or len(cells) == 0:
            raise MapError(f"map file {path} holds no points or inconsistent arrays "
                           f"(cells {cells.shape}, offsets {offsets.shape}). {fix}")
        voxel = float(info.get("voxel", 0.0))
        points = (cells.astype(np.float64) + offsets.astype(np.float64) / 255.0) * voxel
        meta = {k: v for k, v in info.items() if k not in ("format", "voxel", "points")}
        return cls(points=points.astype(np.float32), voxel=voxel, poses=poses, info=meta, path=str(path))

    def check_against(self, model_map_info: dict | None, model_name: str) -> None:
        """Raise MapError unless this map is in the map frame of ``model_map_info`` (a checkpoint's)."""
        check_map_info(self.info, model_map_info, self.path or "(in memory)", model_name)
