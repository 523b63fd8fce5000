"""Build a :class:`PointMap` from bags with ground truth (the training drives of a model).

Every ``every``-th scan is moved into the map frame by its ground-truth pose and voxelised
(``voxel`` metres, grid aligned with the map frame's origin). A voxel keeps the mean of the points
that fell into it. Moving objects are left out by how many scans saw a voxel: a wall or a parked car
is hit by every scan that passes it (tens of scans), a car driving by occupies one voxel for a scan
or two, so voxels hit by fewer than ``min_hits`` scans are dropped. Counting drives instead would
drop most of the town, which only one training drive passes. How many hits a static surface gets
depends on how densely the scans sample the drive: at 10 Hz (under 1 m apart) a wall is hit by tens of
scans, but key frames 3.5 m apart hit a far wall's 0.4 m voxels once or twice each, and ``min_hits``
3 would drop two thirds of a real KITTI map. ``min_hits=None`` (the default) therefore chooses it
from the median step between consecutive scans: 3 up to 1 m, 2 up to 2 m, else 1 (see
:func:`auto_min_hits`).

``calibrate`` > 0: the map's verification threshold and registration covariance scales are then
measured on up to that many of its training scans, each left out of the map it is registered to
(:mod:`bevdiffloc_core.mapping.calibrate`), and stored in ``info["calibration"]``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bevdiffloc_core.mapping.pointmap import MapError, PointMap, check_map_info

__all__ = ["build_map", "voxel_keys", "auto_min_hits"]

_BITS = 21
_HALF = 1 << (_BITS - 1)


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """int64 key of each point's voxel (floor(p / voxel) per axis, 21 bits each, about ±420 km at 0.4 m)."""
    idx = np.floor(np.asarray(points, dtype=np.float64) / voxel).astype(np.int64) + _HALF
    if idx.size and (idx.min() < 0 or idx.max() >= (1 << _BITS)):
        raise MapError(f"points lie too far from the map origin for {voxel} m voxels; use a map origin "
                       "near the data (the converters' --origin)")
    return (idx[:, 0] << (2 * _BITS)) | (idx[:, 1] << _BITS) | idx[:, 2]


class _Accumulator:
    """Per-voxel sums of points, point counts and scan hits, merged in chunks to bound memory."""

    def __init__(self) -> None:
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.rows = 0

    def add_scan(self, keys: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Add one scan's points (map frame) with their voxel keys; returns its (keys, sums, counts)."""
        u, inv = np.unique(keys, return_inverse=True)
        sums = np.stack([np.bincount(inv, weights=points[:, k], minlength=len(u)) for k in range(3)], 1)
        counts = np.bincount(inv, minlength=len(u)).astype(np.int64)
        self.parts.append((u, sums, counts, np.ones(len(u), np.int64)))
        self.rows += len(u)
        if self.rows > 4_000_000:
            self.merge()
        return u, sums, counts

    def merge(self) -> None:
        if len(self.parts) <= 1:
            return
        keys = np.concatenate([p[0] for p in self.parts])
        u, inv = np.unique(keys, return_inverse=True)
        sums = np.stack([np.bincount(inv, weights=np.concatenate([p[1][:, k] for p in self.parts]),
                                     minlength=len(u)) for k in range(3)], 1)
        counts = np.bincount(inv, weights=np.concatenate([p[2] for p in self.parts]), minlength=len(u))
        hits = np.bincount(inv, weights=np.concatenate([p[3] for p in self.parts]), minlength=len(u))
        self.parts = [(u, sums, counts.astype(np.int64), hits.astype(np.int64))]
        self.rows = len(u)


def auto_min_hits(steps: np.ndarray) -> int:
    """``min_hits`` for scans whose consecutive steps are ``steps`` metres (module docstring)."""
    step = float(np.median(steps)) if len(steps) else 0.0
    return 3 if step <= 1.0 else 2 if step <= 2.0 else 1


def build_map(bags: Sequence[str | Path], *, voxel: float = 0.4, every: int = 1, min_hits: int | None = None,
              max_range: float = 60.0, points_topic: str | None = None, progress: bool = True,
              calibrate: int = 0, seed: int = 0) -> PointMap:
    """Map of the static structure seen by ``bags`` (each with ground truth), see the module docstring.

    Args:
        bags: bags in the project's layout, all in one map frame (the same ``map_origin``).
        voxel: map voxel size, metres. every: use every N-th scan. min_hits: least number of scans that
            must hit a voxel for it to stay (1 keeps everything; None: from the scans' spacing, see
            :func:`auto_min_hits`). max_range: points farther from the sensor are left out (metres).
        calibrate: calibrate the verification on up to this many training scans (0: no calibration).
        seed: the calibration's random starts.
    Raises MapError for no bags, a bag without ground truth, bags in different map frames or an
    empty result; BagError for unreadable bags.
    """
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.geometry import yaw_of
    from bevdiffloc_core.progress import progress as progress_bar

    if not bags:
        raise MapError("build_map needs at least one bag with ground truth")
    if voxel <= 0 or every < 1 or (min_hits is not None and min_hits < 1) or max_range <= 0 or calibrate < 0:
        raise MapError(f"build_map: voxel > 0, every >= 1, min_hits >= 1, max_range > 0 needed; got "
                       f"voxel={voxel}, every={every}, min_hits={min_hits}, max_range={max_range}, "
                       f"calibrate={calibrate} (>= 0)")
    t0 = time.perf_counter()
    acc, poses, info, sources, scans, steps, held = _Accumulator(), [], {}, [], 0, [], []
    hold_every = 0
    if calibrate:
        from bevdiffloc_core.mapping.calibrate import HeldScan

        total = 0
        for bag in bags:
            with BagReader(bag, points_topic=points_topic) as reader:
                total += -(-len(reader) // every)
        hold_every = max(1, -(-total // calibrate))
    for bag in bags:
        last = None
        with BagReader(bag, points_topic=points_topic) as reader:
            if len(reader.ground_truth_stamps) == 0:
                raise MapError(f"bag {bag} has no ground truth; a map needs the pose of every scan. Fix: "
                               "convert it with its ground truth, or leave it out")
            bag_info = {k: reader.map_info.get(k) for k in ("map_frame", "map_origin", "dataset")
                        if reader.map_info.get(k) is not None}
            if info:
                check_map_info(info, bag_info, f"built from {sources[0]}", f"bag {bag}")
            else:
                info = bag_info
            sources.append(Path(bag).name)
            bar = progress_bar(reader, total=len(reader), desc=f"map {Path(bag).name}", unit="scan",
                               disable=not progress)
            for frame in bar:
                if (frame.index % every or frame.pose is None or frame.error is not None
                        or len(frame.points) == 0):
                    continue
                pts = np.asarray(frame.points, dtype=np.float64)
                pts = pts[np.einsum("ij,ij->i", pts, pts) <= max_range ** 2]
                T = np.asarray(frame.pose, dtype=np.float64)
                world = pts @ T[:3, :3].T + T[:3, 3]
                contribution = acc.add_scan(voxel_keys(world, voxel), world)
                if hold_every and scans % hold_every == 0:
                    held.append(HeldScan(np.asarray(frame.points, np.float32), T, scans, *contribution))
                if last is not None:
                    steps.append(float(np.hypot(*(T[:2, 3] - last))))
                last = T[:2, 3].copy()
                R = T[:3, :3]
                roll, pitch = np.arctan2(R[2, 1], R[2, 2]), -np.arcsin(np.clip(R[2, 0], -1, 1))
                poses.append([T[0, 3], T[1, 3], T[2, 3], roll, pitch, float(yaw_of(T))])
                scans += 1
    acc.merge()
    if not acc.parts:
        raise MapError(f"no scan with a pose in {', '.join(map(str, bags))}: the map would be empty")
    keys, sums, counts, hits = acc.parts[0]
    chosen = "given" if min_hits is not None else "auto"
    min_hits = auto_min_hits(np.asarray(steps)) if min_hits is None else min_hits
    keep = hits >= min_hits
    if not keep.any():
        raise MapError(f"no voxel was hit by {min_hits} scans; lower min_hits (now {min_hits})")
    points = sums[keep] / counts[keep, None]
    info = dict(info, sources=sources, scans=scans, every=every, min_hits=min_hits, min_hits_chosen=chosen,
                scan_step=round(float(np.median(steps)), 3) if steps else None, max_range=max_range,
                voxels_seen=int(len(hits)))
    if held:
        from bevdiffloc_core.mapping.calibrate import calibrate as run_calibration

        info["calibration"] = run_calibration(keys, sums, counts, hits, np.asarray(poses), held, voxel=voxel,
                                              min_hits=min_hits, max_range=max_range, seed=seed,
                                              progress=progress)
    info["seconds"] = round(time.perf_counter() - t0, 1)
    return PointMap(points=points, voxel=voxel, poses=np.asarray(poses), info=info)
