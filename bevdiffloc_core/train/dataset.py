"""Training data over bags in the project's layout: cached voxelised scans and 3-frame tuples.

- :class:`SequenceCache`: the voxelised scans (one point per occupied voxel, BEV-aligned grid) and
  ground-truth poses of one bag, cached on disk. The cache file name holds a hash of the bag's
  identity (resolved path, file sizes and modification times) and of the voxel configuration
  (leaf, half size, z limit), so a changed bag or BEV configuration never reuses stale data.
  Points are stored as int16 voxel indices (6 bytes a point); augmentation needs points, not images.
- :class:`TupleDataset`: past-only tuples (frames i - 2s, i - s, i; s = 2 by default, docs/ARCHITECTURE.md)
  whose frames all have points and a pose. Item k of epoch e is a deterministic function of
  (seed, e, k): real, yaw-rotated real, or stitched-map views (``augment.py``), so data workers,
  several ranks and a resumed run all see the same samples.
- :func:`pose_stats`: the PoseCodec (mean/std of x, y) of the training bags.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ..bags import BagError, BagReader
from ..bev import BEVConfig, voxel_centres
from ..geometry import pose2d_of
from ..model.posecode import PoseCodec
from ..progress import progress as progress_bar
from .augment import (
    AugmentConfig,
    clutter_keep_mask,
    rotate_scan,
    sample_clutter_boxes,
    sample_tuple_transform,
    stitch_map,
    stitched_tuple_poses,
    view_points,
)
from .augment import window_indices as _window_indices

__all__ = [
    "CACHE_VERSION",
    "SequenceCache",
    "TupleDataset",
    "KIND_REAL",
    "KIND_ROTATED",
    "KIND_STITCHED",
    "tuple_indices",
    "pose_stats",
    "load_sequences",
    "item_rng",
    "map_info_of",
]

CACHE_VERSION = 1
KIND_REAL, KIND_ROTATED, KIND_STITCHED = 0, 1, 2


def _drop(points: np.ndarray, pose, boxes) -> np.ndarray:
    """points without those in the clutter boxes (all of them when boxes is None)."""
    return points if boxes is None else points[clutter_keep_mask(points, pose, boxes)]


def _bag_identity(path: Path) -> list:
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return [str(path.resolve())] + [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files]


def _voxel_key(bev: BEVConfig) -> dict:
    return {
        "leaf": float(bev.leaf),
        "half_size": float(bev.half_size),
        "z_limit": float(bev.z_limit),
        "version": CACHE_VERSION,
    }


def cache_path(bag: str | os.PathLike, bev: BEVConfig, cache_dir: str | os.PathLike) -> Path:
    """Cache file of `bag` under `cache_dir` for this voxel configuration (the name holds both hashes)."""
    bag = Path(bag)
    digest = hashlib.sha1(json.dumps([_bag_identity(bag), _voxel_key(bev)]).encode()).hexdigest()[:16]
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", bag.name.removesuffix(".mcap").removesuffix(".db3")) or "bag"
    return Path(cache_dir) / f"{stem}-{digest}.npz"


@dataclass
class SequenceCache:
    """Voxelised scans and poses of one bag (N frames in stamp order).

    stamps (N,) int64 ns; poses (N, 4, 4) float64 T_map_sensor (NaN where the bag has none);
    valid (N,) bool (points and pose present); offsets (N + 1,) int64 into voxels (P, 3) int16 voxel
    indices of the BEV-aligned grid, centre = (index + 0.5) * leaf in the sensor frame.
    """

    name: str
    bag: str
    stamps: np.ndarray
    poses: np.ndarray
    valid: np.ndarray
    offsets: np.ndarray
    voxels: np.ndarray
    leaf: float
    map_info: dict

    def __len__(self) -> int:
        return len(self.stamps)

    def points(self, i: int) -> np.ndarray:
        """Voxel centres of frame i, (n, 3) float32 metres in the sensor frame."""
        a, b = self.offsets[i], self.offsets[i + 1]
        return ((self.voxels[a:b].astype(np.float32) + 0.5) * np.float32(self.leaf)).astype(np.float32)

    @property
    def pose2d(self) -> np.ndarray:
        """(N, 3) (x, y, yaw) of every frame (NaN where there is no pose)."""
        return pose2d_of(self.poses)

    @classmethod
    def build(
        cls, bag: str | os.PathLike, bev: BEVConfig, cache_dir: str | os.PathLike, *, progress: bool = True
    ) -> SequenceCache:
        """Load the cache of `bag` for `bev`'s voxel configuration, building it first if missing."""
        path = cache_path(bag, bev, cache_dir)
        if path.is_file():
            return cls.load(path)
        seq = cls.from_bag(bag, bev, progress=progress)
        seq.save(path)
        return seq

    @classmethod
    def from_bag(cls, bag: str | os.PathLike, bev: BEVConfig, *, progress: bool = True) -> SequenceCache:
        """Read and voxelise every scan of `bag` (BagError if it cannot be read or holds no ground truth)."""
        stamps, poses, valid, counts, chunks = [], [], [], [], []
        leaf = float(bev.leaf)
        with BagReader(bag) as reader:
            if reader.pose_topic is None:
                raise BagError(
                    f"bag {str(bag)!r} has no ground-truth pose topic; training needs poses "
                    "(/ground_truth PoseStamped, see docs/ARCHITECTURE.md)"
                )
            info = dict(reader.map_info)
            it = progress_bar(
                reader,
                total=len(reader),
                desc=f"voxelise {Path(bag).name}",
                unit="scan",
                disable=not progress,
                leave=False,
            )
            for fr in it:
                stamps.append(int(fr.stamp_ns))
                ok = fr.error is None and fr.pose is not None and len(fr.points) > 0
                pts = np.zeros((0, 3), np.float32)
                if ok:
                    p = np.asarray(fr.points, dtype=np.float32)
                    p = p[np.abs(p[:, 2]) < bev.z_limit]
                    pts = voxel_centres(p, leaf=leaf, half_size=bev.half_size)
                    ok = len(pts) > 0
                poses.append(
                    np.asarray(fr.pose, dtype=np.float64) if fr.pose is not None else np.full((4, 4), np.nan)
                )
                idx = np.floor(pts / leaf).astype(np.int64)
                if idx.size and np.abs(idx).max() > np.iinfo(np.int16).max:
                    raise ValueError(
                        f"bag {bag}: voxel index beyond int16 (half_size {bev.half_size} m too large)"
                    )
                chunks.append(idx.astype(np.int16))
                counts.append(len(idx))
                valid.append(ok)
        if not stamps:
            raise BagError(f"bag {str(bag)!r} holds no point clouds on its points topic")
        if not any(np.isfinite(T[0, 0]) for T in poses):
            raise BagError(f"bag {str(bag)!r} has no ground-truth pose for any scan; training needs poses "
                           "(/ground_truth PoseStamped at the scans' stamps, see docs/ARCHITECTURE.md)")
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        name = str(info.get("sequence") or Path(bag).name)
        return cls(
            name,
            str(bag),
            np.asarray(stamps, np.int64),
            np.stack(poses),
            np.asarray(valid, bool),
            offsets,
            np.concatenate(chunks) if chunks else np.zeros((0, 3), np.int16),
            leaf,
            info,
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write the cache atomically (temporary file, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
        meta = json.dumps({"name": self.name, "bag": self.bag, "leaf": self.leaf, "map_info": self.map_info})
        np.savez(
            tmp,
            stamps=self.stamps,
            poses=self.poses,
            valid=self.valid,
            offsets=self.offsets,
            voxels=self.voxels,
            meta=np.array(meta),
        )
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> SequenceCache:
        """Read a cache file written by :meth:`save`."""
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                return cls(
                    meta["name"],
                    meta["bag"],
                    z["stamps"],
                    z["poses"],
                    z["valid"],
                    z["offsets"],
                    z["voxels"],
                    float(meta["leaf"]),
                    meta.get("map_info", {}),
                )
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"scan cache {path} is unreadable ({exc}); delete it to rebuild") from exc


def load_sequences(
    bags: Sequence[str | os.PathLike], bev: BEVConfig, cache_dir: str | os.PathLike, *, progress: bool = True
) -> list[SequenceCache]:
    """SequenceCache of every bag (built on first use)."""
    if not bags:
        raise ValueError("no bags given (train.train_bags / --train-bags is empty)")
    return [SequenceCache.build(b, bev, cache_dir, progress=progress) for b in bags]


def tuple_offsets(spacing: int, size: int = 3) -> np.ndarray:
    """How far back (frames) each member of a past-only tuple lies from its newest frame, oldest first:
    ((size-1) s, ..., s, 0). Tuple of frame i = i - tuple_offsets(s, size) (the one tuple rule of
    training, the bank and the tools; the node's stamp rule is ``tuples.TupleBuffer``)."""
    return int(spacing) * np.arange(int(size) - 1, -1, -1)


def tuple_indices(valid: np.ndarray, spacing: int = 2, size: int = 3) -> np.ndarray:
    """Newest-frame indices i whose past-only tuple (i - (size-1) s, ..., i - s, i) is all valid."""
    valid = np.asarray(valid, dtype=bool)
    if spacing < 1 or size < 1:
        raise ValueError(f"tuple spacing ({spacing}) and size ({size}) must be >= 1")
    span = spacing * (size - 1)
    if len(valid) <= span:
        return np.zeros(0, np.int64)
    ok = np.ones(len(valid) - span, bool)
    for j in range(size):
        ok &= valid[j * spacing : len(valid) - span + j * spacing]
    return np.nonzero(ok)[0].astype(np.int64) + span


def pose_stats(sequences: Sequence[SequenceCache]) -> PoseCodec:
    """PoseCodec from the positions of every valid frame of the training sequences."""
    xy = np.concatenate([s.poses[s.valid][:, :2, 3] for s in sequences])
    if len(xy) == 0:
        raise ValueError("pose_stats: the training bags hold no frame with both points and a pose")
    return PoseCodec.from_poses(xy)


def map_info_of(sequences: list[SequenceCache], margin: float = 50.0) -> dict:
    """Map metadata shared by the training bags (per-sequence keys dropped) plus the trained area's
    bounds [xmin, ymin, xmax, ymax] (training positions + ``margin`` metres)."""
    per_sequence = {"sequence", "split"}
    info = {k: v for k, v in sequences[0].map_info.items()
            if k not in per_sequence and all(s.map_info.get(k) == v for s in sequences)}
    xy = np.concatenate([s.poses[s.valid][:, :2, 3] for s in sequences])
    info["bounds"] = [float(xy[:, 0].min() - margin), float(xy[:, 1].min() - margin),
                      float(xy[:, 0].max() + margin), float(xy[:, 1].max() + margin)]
    info.setdefault("frame_id", str(info.get("map_frame", "map")))
    return info


def item_rng(seed: int, epoch: int, index: int, salt: int = 0) -> np.random.Generator:
    """The generator of item `index` in `epoch` (independent of worker, rank and batch layout)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch), int(index), int(salt)]))


class TupleDataset(Dataset):
    """Past-only tuples of several sequences as tensors for the model.

    Item: dict with ``images`` (T, 1, H, W) float32 BEV images oldest -> newest, ``poses`` (T, 3)
    float32 (x, y, yaw) labels in the map frame (metres, radians), ``kind`` (0 real, 1 yaw-rotated,
    2 stitched-map views), ``seq`` and ``index`` (sequence number and newest-frame index) and
    ``seed`` (int64 derived from (seed, epoch, item) for per-sample noise).
    """

    def __init__(
        self,
        sequences: Sequence[SequenceCache],
        bev: BEVConfig,
        *,
        spacing: int = 2,
        size: int = 3,
        augment: AugmentConfig | None = None,
        seed: int = 0,
        items: np.ndarray | None = None,
        cache_images: bool = False,
        progress: bool = False,
    ) -> None:
        if not sequences:
            raise ValueError("TupleDataset needs at least one sequence")
        self.sequences = list(sequences)
        self.bev = bev
        self.spacing = int(spacing)
        self.size = int(size)
        self.augment = augment if augment is not None else AugmentConfig(enabled=False)
        self.seed = int(seed)
        self.epoch = 0
        if items is None:
            items = np.concatenate(
                [
                    np.stack([np.full(len(ix), k), ix], axis=1)
                    for k, s in enumerate(self.sequences)
                    for ix in [tuple_indices(s.valid, self.spacing, self.size)]
                ]
            ).astype(np.int64)
        self.items = np.asarray(items, dtype=np.int64).reshape(-1, 2)
        if len(self.items) == 0:
            raise ValueError(f"no valid {self.size}-frame tuples (spacing {self.spacing}) in the given bags")
        self._images: dict[tuple[int, int], np.ndarray] = {}
        if cache_images:
            self.cache_images(progress=progress)

    def cache_images(self, progress: bool = False) -> None:
        """Precompute the BEV image of every real frame the items use (float32, kept in memory).

        Data-loader workers forked afterwards share them; rotated and stitched views are still rendered.
        """
        need: set[tuple[int, int]] = set()
        for k in range(len(self.items)):
            need.update((int(self.items[k, 0]), int(j)) for j in self.frames_of(k))
        need = sorted(need)
        for q, j in progress_bar(need, desc="BEV cache", unit="frame", disable=not progress, leave=False):
            if (q, j) not in self._images:
                self._images[(q, j)] = self.bev.image(self.sequences[q].points(j))

    def _real_image(self, q: int, j: int) -> np.ndarray:
        img = self._images.get((q, j))
        return img if img is not None else self.bev.image(self.sequences[q].points(j))

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose augmentation draws __getitem__ returns."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def frames_of(self, k: int) -> np.ndarray:
        """Frame indices (T,) of item k, oldest -> newest."""
        i = int(self.items[k, 1])
        return i - tuple_offsets(self.spacing, self.size)

    def __getitem__(self, k: int) -> dict:
        seq = self.sequences[int(self.items[k, 0])]
        frames = self.frames_of(k)
        rng = item_rng(self.seed, self.epoch, k)
        a = self.augment
        u_stitch, u_rot = rng.random(), rng.random()
        boxes = None
        if a.enabled and a.clutter_prob > 0 and rng.random() < a.clutter_prob:
            boxes = sample_clutter_boxes(seq.poses[int(frames[-1])], rng, a)
        if a.enabled and u_stitch < a.stitch_prob:
            images, poses = self._stitched(seq, frames, rng, boxes)
            kind = KIND_STITCHED
        elif a.enabled and u_rot < a.rotate_prob and a.rotate_max_deg > 0:
            psi = math.radians(rng.uniform(-a.rotate_max_deg, a.rotate_max_deg))
            pairs = [rotate_scan(seq.points(j), seq.poses[j], psi) for j in frames]
            images = [self.bev.image(_drop(p, T, boxes)) for p, T in pairs]
            poses = [T for _, T in pairs]
            kind = KIND_ROTATED
        else:
            q = int(self.items[k, 0])
            if boxes is None:
                images = [self._real_image(q, int(j)) for j in frames]
            else:
                images = [self.bev.image(_drop(seq.points(j), seq.poses[j], boxes)) for j in frames]
            poses = [seq.poses[j] for j in frames]
            kind = KIND_REAL
        return {
            "images": torch.from_numpy(np.stack(images).astype(np.float32)[:, None]),
            "poses": torch.from_numpy(pose2d_of(np.stack(poses)).astype(np.float32)),
            "kind": kind,
            "seq": int(self.items[k, 0]),
            "index": int(self.items[k, 1]),
            "seed": int(rng.integers(0, 2**62)),
        }

    def _stitched(self, seq: SequenceCache, frames: np.ndarray, rng: np.random.Generator, boxes=None):
        a = self.augment
        newest = int(frames[-1])
        win = _window_indices(newest, seq.valid, a.map_scans, a.map_stride)
        world = stitch_map([seq.points(j) for j in win], [seq.poses[j] for j in win], seq.leaf)
        world = _drop(world, None, boxes)
        G = sample_tuple_transform(seq.poses[win], seq.poses[newest], rng, a)
        poses = stitched_tuple_poses(G, [seq.poses[j] for j in frames])
        images = [self.bev.image(view_points(world, T, self.bev.half_size, self.bev.z_limit)) for T in poses]
        return images, list(poses)
