"""Retrieval baseline: the nearest training frame by a BEV descriptor, its pose as the answer.

Shows how hard a benchmark is for plain place recognition (no learning, a database of every
training frame). The descriptor is a polar grid over the BEV image, Scan-Context style:

- D[r, s] = mean BEV value of the pixels whose centre lies in ring r (radius r * L / R .. (r+1) * L / R)
  and sector s (azimuth s * 2 pi / S .. (s + 1) * 2 pi / S, counter-clockwise from the sensor's +x).
- Key (rotation invariant): |FFT over sectors| of each ring, harmonics 0 .. K-1, L2-normalised.
  A rotation of the scan is a circular shift of the sectors, which leaves the magnitudes unchanged.
- The `candidates` nearest keys are aligned with the query by the circular sector shift that
  maximises the correlation of the (ring-normalised) descriptors, refined to sub-sector precision
  by a parabola through the peak; the best-correlated candidate wins.

Pose of the answer: the candidate's (x, y) and yaw_c - psi, where psi is the query's rotation
relative to the candidate (query = candidate turned by psi about z: yaw_q = yaw_c - psi, the same
sign as ``train.augment.rotate_scan``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .geometry import wrap_angle

__all__ = ["RetrievalConfig", "polar_descriptor", "descriptor_key", "RetrievalIndex"]


@dataclass(frozen=True)
class RetrievalConfig:
    """rings R, sectors S, key harmonics K, candidates re-ranked by alignment."""

    rings: int = 20
    sectors: int = 120
    key_harmonics: int = 16
    candidates: int = 25

    def __post_init__(self) -> None:
        if self.rings < 1 or self.sectors < 4 or self.candidates < 1:
            raise ValueError(f"RetrievalConfig needs rings >= 1, sectors >= 4, candidates >= 1, got {self}")
        if not 1 <= self.key_harmonics <= self.sectors // 2 + 1:
            raise ValueError(f"RetrievalConfig.key_harmonics must be in [1, {self.sectors // 2 + 1}]")


@lru_cache(maxsize=8)
def _bins(size: int, rings: int, sectors: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat bin index (ring * S + sector, -1 outside the disc) of every pixel, and the bin sizes."""
    c = (size - 1) // 2
    k = np.arange(size)
    # pixel centre in units of pixels (sensor frame): x = c - row + 0.5 (even size), y = c - col + 0.5
    off = 0.5 if size % 2 == 0 else 0.0
    x = (c - k + off)[:, None] * np.ones((1, size))
    y = (c - k + off)[None, :] * np.ones((size, 1))
    r = np.hypot(x, y) / (size / 2.0)
    th = np.mod(np.arctan2(y, x), 2 * math.pi)
    ring = np.floor(r * rings).astype(np.int64)
    sector = np.minimum(np.floor(th / (2 * math.pi) * sectors).astype(np.int64), sectors - 1)
    idx = np.where(ring < rings, ring * sectors + sector, -1).ravel()
    counts = np.bincount(idx[idx >= 0], minlength=rings * sectors).astype(np.float64)
    return idx, np.maximum(counts, 1.0)


def polar_descriptor(image: np.ndarray, cfg: RetrievalConfig = RetrievalConfig()) -> np.ndarray:
    """BEV image (H, H) in [0, 1] -> descriptor (R, S) float32 (mean value per ring x sector bin)."""
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or img.shape[0] != img.shape[1]:
        raise ValueError(f"polar_descriptor expects a square BEV image (H, H), got shape {img.shape}")
    idx, counts = _bins(img.shape[0], cfg.rings, cfg.sectors)
    keep = idx >= 0
    sums = np.bincount(idx[keep], weights=img.ravel()[keep], minlength=cfg.rings * cfg.sectors)
    return (sums / counts).reshape(cfg.rings, cfg.sectors).astype(np.float32)


def descriptor_key(desc: np.ndarray, harmonics: int) -> np.ndarray:
    """Rotation-invariant key (..., R*K) of descriptors (..., R, S): |FFT_S|, harmonics < K, L2-normed."""
    d = np.asarray(desc, dtype=np.float64)
    mag = np.abs(np.fft.rfft(d, axis=-1))[..., :harmonics]
    key = mag.reshape(*d.shape[:-2], -1)
    return key / np.maximum(np.linalg.norm(key, axis=-1, keepdims=True), 1e-12)


def _normalise_rings(desc: np.ndarray) -> np.ndarray:
    d = desc - desc.mean(axis=-1, keepdims=True)
    n = np.sqrt((d * d).sum(axis=(-2, -1), keepdims=True))
    return d / np.maximum(n, 1e-12)


class RetrievalIndex:
    """Database of training descriptors and poses; `query` returns the nearest frame's pose.

    descriptors: (N, R, S) from :func:`polar_descriptor`; poses: (N, 3) (x, y, yaw) map frame.
    """

    def __init__(self, descriptors: np.ndarray, poses: np.ndarray, cfg: RetrievalConfig = RetrievalConfig()):
        d = np.asarray(descriptors, dtype=np.float32)
        p = np.asarray(poses, dtype=np.float64)
        if d.ndim != 3 or d.shape[1:] != (cfg.rings, cfg.sectors) or len(d) == 0:
            raise ValueError(
                f"RetrievalIndex: descriptors must be (N>0, {cfg.rings}, {cfg.sectors}), got {d.shape}"
            )
        if p.shape != (len(d), 3):
            raise ValueError(f"RetrievalIndex: poses must be ({len(d)}, 3), got {p.shape}")
        self.cfg = cfg
        self.poses = p
        self.keys = descriptor_key(d, cfg.key_harmonics).astype(np.float32)
        self._spec = np.conj(np.fft.rfft(_normalise_rings(d.astype(np.float64)), axis=-1))  # (N, R, S/2+1)

    def __len__(self) -> int:
        return len(self.poses)

    def query(self, desc: np.ndarray) -> tuple[np.ndarray, int, float]:
        """Descriptor (R, S) -> (pose (3,), index of the matched training frame, correlation in [-1, 1])."""
        poses, idx, score = self.query_batch(np.asarray(desc)[None])
        return poses[0], int(idx[0]), float(score[0])

    def query_batch(self, descs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Descriptors (M, R, S) -> poses (M, 3), matched indices (M,), correlations (M,)."""
        q = np.asarray(descs, dtype=np.float64)
        if q.ndim != 3 or q.shape[1:] != (self.cfg.rings, self.cfg.sectors):
            raise ValueError(
                f"query descriptors must be (M, {self.cfg.rings}, {self.cfg.sectors}), got {q.shape}"
            )
        keys = descriptor_key(q, self.cfg.key_harmonics).astype(np.float32)
        k = min(self.cfg.candidates, len(self))
        sim = keys @ self.keys.T  # (M, N) cosine similarity of keys
        cand = (
            np.argpartition(-sim, k - 1, axis=1)[:, :k]
            if k < len(self)
            else np.tile(np.arange(k), (len(q), 1))
        )
        qspec = np.fft.rfft(_normalise_rings(q), axis=-1)  # (M, R, F)
        S = self.cfg.sectors
        out_pose = np.zeros((len(q), 3))
        out_idx = np.zeros(len(q), np.int64)
        out_score = np.zeros(len(q))
        for m in range(len(q)):
            # circular cross-correlation over sectors, summed over rings: corr[c, s] = <roll(cand, s), query>
            corr = np.fft.irfft((qspec[m][None] * self._spec[cand[m]]).sum(axis=1), n=S, axis=-1)
            best = corr.argmax(axis=1)
            peak = corr[np.arange(k), best]
            c = int(np.argmax(peak))
            s0 = int(best[c])
            y0, y1, y2 = corr[c, (s0 - 1) % S], corr[c, s0], corr[c, (s0 + 1) % S]
            den = y0 - 2 * y1 + y2
            frac = 0.5 * (y0 - y2) / den if den < 0 else 0.0
            psi = (s0 + frac) * 2 * math.pi / S
            j = int(cand[m, c])
            out_pose[m] = [self.poses[j, 0], self.poses[j, 1], float(wrap_angle(self.poses[j, 2] - psi))]
            out_idx[m] = j
            out_score[m] = float(peak[c])
        return out_pose, out_idx, out_score
