"""View bank: stitched-map view tuples rendered once from the training drives, stored compactly.

Paper Sec. III-A builds new views from a local map stitched from M scans; here they are generated
once, before training, and reused by every epoch and every later run (keyed by their config).

Rendering (REFERENCE §12c): a local map is stitched from ``map_scans`` training scans
``map_stride`` frames apart around an anchor frame (ground-truth poses, map frame). A view at pose T
keeps the map points a real sensor at T would see: points are binned by direction (``azimuth_bin``
degrees of azimuth x the nearest of the sensor's beam elevations) and only those within
``visible_margin`` metres of the nearest point of their bin survive (first-surface visibility).
Without it a stitched view holds every surface of five scans and looks unlike any real scan.

Poses: each anchor gets ``tuples_per_anchor`` whole tuples (past only, oldest -> newest), half
driving the training direction and half the other way. A same-direction tuple uses the frames
(i - 2s, i - s, i); an opposite tuple follows the trajectory in reverse frame order (i + 2s, i + s,
i), each pose turned by 180 degrees, so it moves forwards along its new heading as a test drive in
the other direction does (a real tuple turned by 180 degrees would drive backwards). The whole tuple
is then moved by one rigid transform: a lateral offset U[lateral_min, lateral_max] metres along the
anchor's left axis (the whole street width: the opposite lanes too), a longitudinal offset
U[-longitudinal, longitudinal] and a turn U[-yaw_jitter, yaw_jitter] degrees about the anchor. The
relative motion between the three views stays the real one.

Storage: every view as a sparse BEV image (flat pixel index uint16, value x 60 as uint8: BEV values
are k / m with k, m <= saturation <= 5, so 60 makes them exact integers), with its (x, y, yaw)
label. ``split`` marks the tuples held out from the encoder stage (``holdout`` share), so the
denoiser stage can be trained on features the encoder never fitted.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ...bev import BEVConfig
from ...geometry import pose2d_of
from ...progress import progress as progress_bar
from ...sim.lidar import HDL32E_ELEVATIONS_DEG
from ..augment import rot_z, stitch_map, window_indices
from ..config import strict_from_dict
from ..dataset import SequenceCache, tuple_indices, tuple_offsets

__all__ = ["BankConfig", "ViewBank", "SparseImages", "visible_mask", "render_view", "build_bank",
           "tuple_poses", "BANK_VERSION", "VALUE_SCALE", "TUPLE"]

BANK_VERSION = 1
#: views per bank tuple (oldest -> newest): the small and paper models' tuple size T
TUPLE = 3
VALUE_SCALE = 60  # lcm(1..5): BEV values k / m (k, m <= 5) times 60 are integers


@dataclass(frozen=True)
class BankConfig:
    """How the bank is rendered. Lengths in metres, angles in degrees."""

    tuples_per_anchor: int = 4
    anchor_every: int = 1
    map_scans: int = 5
    map_stride: int = 20
    map_leaf: float = 0.4
    lateral_min: float = -4.0
    lateral_max: float = 8.0
    longitudinal: float = 1.0
    yaw_jitter: float = 10.0
    azimuth_bin: float = 0.5
    visible_margin: float = 0.5
    holdout: float = 0.25
    seed: int = 0

    def __post_init__(self) -> None:
        if min(self.tuples_per_anchor, self.anchor_every, self.map_scans, self.map_stride) < 1:
            raise ValueError("bank: tuples_per_anchor, anchor_every, map_scans and map_stride must be >= 1")
        if not self.lateral_min <= self.lateral_max:
            raise ValueError(f"bank: lateral_min {self.lateral_min} must be <= "
                             f"lateral_max {self.lateral_max}")
        if self.azimuth_bin <= 0 or self.visible_margin < 0 or self.map_leaf <= 0:
            raise ValueError("bank: azimuth_bin and map_leaf must be > 0, visible_margin >= 0")
        if not 0.0 <= self.holdout < 1.0:
            raise ValueError(f"bank: holdout must be in [0, 1), got {self.holdout}")

    @classmethod
    def from_dict(cls, d: dict | None) -> BankConfig:
        return strict_from_dict(cls, d, "bank")


_ELEV = np.deg2rad(np.asarray(HDL32E_ELEVATIONS_DEG, dtype=np.float64))


def visible_mask(points: np.ndarray, azimuth_bin_deg: float = 0.5, margin: float = 0.5,
                 elevations: np.ndarray = _ELEV, voxel: float = 0.0) -> np.ndarray:
    """First-surface visibility of points (N, 3) in the sensor frame (metres) -> bool (N,).

    A point is visible when it lies within half a beam spacing of one of the ``elevations``
    (radians) and within ``margin`` metres of the nearest point of its (azimuth bin, beam) cell.
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, bool)
    rxy = np.hypot(p[:, 0], p[:, 1])
    r = np.sqrt(rxy * rxy + p[:, 2] * p[:, 2])
    el = np.arctan2(p[:, 2], rxy)
    e = np.sort(np.asarray(elevations, dtype=np.float64))
    half = np.diff(e).max() / 2 if len(e) > 1 else np.deg2rad(1.0)
    beam = np.clip(np.searchsorted(e, el), 1, len(e) - 1)
    beam = np.where(np.abs(el - e[beam - 1]) < np.abs(el - e[beam]), beam - 1, beam)
    # a beam hits a voxel of side ``voxel`` when it passes within half a diagonal of its centre
    tol = np.minimum(half, np.arctan2(voxel * 0.75, np.maximum(r, 1e-6))) if voxel > 0 else half
    ok = np.abs(el - e[beam]) <= tol
    n_az = int(round(360.0 / azimuth_bin_deg))
    az = ((np.arctan2(p[:, 1], p[:, 0]) + math.pi) / (2 * math.pi) * n_az).astype(np.int64) % n_az
    cell = az * len(e) + beam
    nearest = np.full(n_az * len(e), np.inf)
    np.minimum.at(nearest, cell[ok], r[ok])
    return ok & (r <= nearest[cell] + margin)


def render_view(world: np.ndarray, pose: np.ndarray, bev: BEVConfig, cfg: BankConfig) -> np.ndarray:
    """BEV image (H, W) float32 of the map cloud ``world`` (M, 3, map frame) seen from ``pose``
    (4 x 4 T_map_sensor), with the first-surface visibility test."""
    T = np.asarray(pose, dtype=np.float64)
    d = world - T[:3, 3]
    r = bev.half_size * math.sqrt(2.0) + 1.0
    near = (np.abs(d[:, 0]) < r) & (np.abs(d[:, 1]) < r)
    local = d[near] @ T[:3, :3]
    local = local[visible_mask(local, cfg.azimuth_bin, cfg.visible_margin, voxel=cfg.map_leaf)]
    return bev.image(local.astype(np.float32))


def tuple_poses(poses: np.ndarray, frames: np.ndarray, reverse: bool, lateral: float, longitudinal: float,
                yaw: float) -> np.ndarray:
    """Poses (3, 4, 4) of one bank tuple (oldest -> newest) from training poses (N, 4, 4).

    frames: the tuple's frame indices, oldest -> newest (for ``reverse`` the caller passes
    (i + 2s, i + s, i)); reverse turns every pose by 180 degrees about its own z axis. Then one rigid
    transform about the newest (anchor) pose: shift ``longitudinal`` metres forward and ``lateral``
    metres left along the anchor's (turned) axes, and a turn of ``yaw`` radians.
    """
    P = np.stack([np.asarray(poses[j], dtype=np.float64) for j in frames])
    if reverse:
        P = P @ rot_z(math.pi)
    a = P[-1]
    fwd, left = a[:3, 0].copy(), a[:3, 1].copy()
    fwd[2] = left[2] = 0.0
    fwd /= max(np.linalg.norm(fwd), 1e-9)
    left /= max(np.linalg.norm(left), 1e-9)
    target = a[:3, 3] + longitudinal * fwd + lateral * left
    G = rot_z(yaw)
    G[:3, 3] = target - G[:3, :3] @ a[:3, 3]
    return G @ P


@dataclass
class SparseImages:
    """BEV images stored sparsely: image k has pixels ``index[offsets[k]:offsets[k+1]]`` (flat
    uint16) with values ``value[...] / VALUE_SCALE``."""

    size: int
    offsets: np.ndarray
    index: np.ndarray
    value: np.ndarray

    @classmethod
    def from_images(cls, images: list[np.ndarray], size: int) -> SparseImages:
        idx, val, counts = [], [], []
        for img in images:
            flat = img.reshape(-1)
            nz = np.flatnonzero(flat)
            idx.append(nz.astype(np.uint16))
            val.append(np.rint(flat[nz] * VALUE_SCALE).astype(np.uint8))
            counts.append(len(nz))
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        def cat(xs, dt):
            return np.concatenate(xs) if xs else np.zeros(0, dt)

        return cls(size, offsets, cat(idx, np.uint16), cat(val, np.uint8))

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def dense(self, ks, out: np.ndarray | None = None) -> np.ndarray:
        """Images of indices ``ks`` -> (len(ks), H, W) float32."""
        ks = np.asarray(ks, dtype=np.int64).reshape(-1)
        n = self.size * self.size
        if out is None:
            out = np.zeros((len(ks), n), np.float32)
        else:
            out = out.reshape(len(ks), n)
            out[:] = 0.0
        for r, k in enumerate(ks):
            a, b = self.offsets[k], self.offsets[k + 1]
            out[r, self.index[a:b]] = self.value[a:b] / np.float32(VALUE_SCALE)  # k / m, correctly rounded
        return out.reshape(len(ks), self.size, self.size)

    @staticmethod
    def concat(parts: list[SparseImages]) -> SparseImages:
        size = parts[0].size
        offs, base = [np.zeros(1, np.int64)], 0
        for p in parts:
            offs.append(p.offsets[1:] + base)
            base += int(p.offsets[-1])
        return SparseImages(size, np.concatenate(offs), np.concatenate([p.index for p in parts]),
                            np.concatenate([p.value for p in parts]))


@dataclass
class ViewBank:
    """Tuples of rendered views. images: V = T n views (T = ``TUPLE``; tuple t = views T t .. T t + T - 1,
    oldest -> newest); poses (n, T, 3) (x, y, yaw) labels, map frame; seq, anchor (n,) training sequence and
    anchor frame; reverse (n,) bool; holdout (n,) bool (kept out of the encoder stage)."""

    images: SparseImages
    poses: np.ndarray
    seq: np.ndarray
    anchor: np.ndarray
    reverse: np.ndarray
    holdout: np.ndarray
    info: dict

    def __len__(self) -> int:
        return len(self.poses)

    def save(self, path: Path) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
        np.savez(tmp, offsets=self.images.offsets, index=self.images.index, value=self.images.value,
                 size=np.array(self.images.size), poses=self.poses, seq=self.seq, anchor=self.anchor,
                 reverse=self.reverse, holdout=self.holdout, info=np.array(json.dumps(self.info)))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: Path) -> ViewBank:
        try:
            with np.load(path, allow_pickle=False) as z:
                imgs = SparseImages(int(z["size"]), z["offsets"], z["index"], z["value"])
                return cls(imgs, z["poses"], z["seq"], z["anchor"], z["reverse"], z["holdout"],
                           json.loads(str(z["info"])))
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"view bank {path} is unreadable ({exc}); delete it to rebuild") from exc

    @staticmethod
    def concat(parts: list[ViewBank], info: dict) -> ViewBank:
        return ViewBank(SparseImages.concat([p.images for p in parts]),
                        np.concatenate([p.poses for p in parts]), np.concatenate([p.seq for p in parts]),
                        np.concatenate([p.anchor for p in parts]), np.concatenate([p.reverse for p in parts]),
                        np.concatenate([p.holdout for p in parts]), info)


def bank_key(cfg: BankConfig, bev: BEVConfig, sequences: list[SequenceCache], spacing: int) -> str:
    """Hash of everything a bank depends on: its config, the BEV, the tuple spacing and the scans."""
    ident = [asdict(cfg), asdict(bev), spacing, BANK_VERSION,
             [[s.name, len(s), int(s.offsets[-1]), float(np.nansum(s.poses[:, :3, 3]))] for s in sequences]]
    return hashlib.sha1(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


def _sequence_part(q: int, seq: SequenceCache, bev: BEVConfig, cfg: BankConfig, spacing: int,
                   progress: bool) -> ViewBank:
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, q]))
    n = len(seq)
    fwd_ok = np.zeros(n, bool)
    fwd_ok[tuple_indices(seq.valid, spacing, TUPLE)] = True
    span = (TUPLE - 1) * spacing
    rev_ok = np.zeros(n, bool)
    rev_ok[: n - span] = fwd_ok[span:]  # frames i, i + s, ..., i + (T - 1) s all valid
    anchors = np.flatnonzero(fwd_ok | rev_ok)[:: cfg.anchor_every]
    images, poses, seqs, anc, rev, hold = [], [], [], [], [], []
    for i in progress_bar(anchors, desc=f"bank {seq.name}", unit="anchor", disable=not progress, leave=False):
        win = window_indices(int(i), seq.valid, cfg.map_scans, cfg.map_stride)
        world = stitch_map([seq.points(j) for j in win], [seq.poses[j] for j in win], cfg.map_leaf)
        for t in range(cfg.tuples_per_anchor):
            reverse = bool(t % 2) if (fwd_ok[i] and rev_ok[i]) else bool(rev_ok[i])
            back = tuple_offsets(spacing, TUPLE)
            frames = (i + back) if reverse else (i - back)
            P = tuple_poses(seq.poses, frames, reverse, rng.uniform(cfg.lateral_min, cfg.lateral_max),
                            rng.uniform(-cfg.longitudinal, cfg.longitudinal),
                            math.radians(rng.uniform(-cfg.yaw_jitter, cfg.yaw_jitter)))
            images.extend(render_view(world, T, bev, cfg) for T in P)
            poses.append(pose2d_of(P))
            seqs.append(q)
            anc.append(int(i))
            rev.append(reverse)
            hold.append(bool(rng.random() < cfg.holdout))
    return ViewBank(SparseImages.from_images(images, bev.size),
                    np.asarray(poses, np.float64).reshape(-1, TUPLE, 3),
                    np.asarray(seqs, np.int64), np.asarray(anc, np.int64), np.asarray(rev, bool),
                    np.asarray(hold, bool), {})


def build_bank(sequences: list[SequenceCache], bev: BEVConfig, cfg: BankConfig, cache_dir: str | os.PathLike,
               *, spacing: int = 2, progress: bool = True, log=print) -> tuple[ViewBank, Path]:
    """Load the bank for this config, or render it (one part file per sequence: resumable).

    sequences: the training scans at ``cfg.map_leaf`` voxels. Returns (bank, path). The bank's info
    holds the generation time (``seconds``) and the view count.
    """
    key = bank_key(cfg, bev, sequences, spacing)
    root = Path(cache_dir) / f"bank-{key}"
    final = root / "bank.npz"
    if final.is_file():
        return ViewBank.load(final), final
    parts, seconds = [], 0.0
    for q, seq in enumerate(sequences):
        part = root / f"part-{q:02d}.npz"
        if part.is_file():
            vb = ViewBank.load(part)
        else:
            t0 = time.perf_counter()
            vb = _sequence_part(q, seq, bev, cfg, spacing, progress)
            vb.info = {"seconds": time.perf_counter() - t0}
            vb.save(part)
            log(f"bank: {seq.name}: {len(vb)} tuples ({TUPLE * len(vb)} views) in {vb.info['seconds']:.0f} s")
        seconds += float(vb.info.get("seconds", 0.0))
        parts.append(vb)
    real = sum(int(s.valid.sum()) for s in sequences)
    info = {"key": key, "config": asdict(cfg), "seconds": seconds, "tuples": sum(len(p) for p in parts),
            "views": TUPLE * sum(len(p) for p in parts), "real_scans": real,
            "sequences": [s.name for s in sequences]}
    bank = ViewBank.concat(parts, info)
    bank.save(final)
    for q in range(len(sequences)):
        (root / f"part-{q:02d}.npz").unlink(missing_ok=True)
    (root / "info.json").write_text(json.dumps(info, indent=1))
    return bank, final
