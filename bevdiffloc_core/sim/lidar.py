"""A simulated Velodyne HDL-32E: per-beam 3-D ray casting against the town's primitives.

The sensor fires 32 lasers at the HDL-32E's elevations (−30.67° … +10.67° in 4/3° steps) at
``n_azimuth`` azimuths per revolution. Each beam is intersected analytically with every nearby
primitive (boxes by the slab method in their own frame, cylinders and ellipsoids by their
quadratics, the ground plane) and the nearest hit within [min_range, max_range] is returned,
with Gaussian range noise, random dropout (plus extra on vegetation and at long range) and a
reflectivity-based intensity. The scan is instantaneous (no motion distortion).

Speed: a primitive can only be hit by the azimuth columns that its footprint subtends from the
sensor, so the scan builds (primitive, column) pairs from each footprint's angular interval and
tests only those pairs against the 32 beams of the column — all in numpy, float32.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .primitives import box_corners, ray_boxes, ray_cylinders, ray_ellipsoids, ray_ground

__all__ = ["HDL32E_ELEVATIONS_DEG", "LidarConfig", "Scan", "LidarSimulator", "Obstacles"]

HDL32E_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
_KEY_SHIFT = np.int64(22)  # key = round(t_mm) << 22 | primitive id
_GROUND_ID = (1 << 22) - 1
_MISS_MM = 1_000_000


@dataclass(frozen=True)
class LidarConfig:
    """HDL-32E model. Angles in degrees, distances in metres."""

    elevations_deg: tuple = tuple(float(e) for e in HDL32E_ELEVATIONS_DEG)
    n_azimuth: int = 1800
    min_range: float = 0.5
    max_range: float = 100.0
    range_noise: float = 0.02  # metres, 1 sigma (HDL-32E datasheet accuracy ±2 cm)
    dropout: float = 0.02  # base probability a return is lost
    far_dropout: float = 0.10  # extra dropout at max_range, growing with (range / max_range)^2
    azimuth_margin: int = 4  # extra columns either side of a footprint's interval (sensor tilt)

    def __post_init__(self):
        if len(self.elevations_deg) < 1 or self.n_azimuth < 8:
            raise ValueError("LidarConfig: need at least one elevation and 8 azimuth steps")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError("LidarConfig: need 0 <= min_range < max_range")


@dataclass
class Obstacles:
    """Primitives of one instant in the map frame: boxes (N, 9), cylinders (M, 7), ellipsoids (K, 7)."""

    boxes: np.ndarray
    cylinders: np.ndarray
    ellipsoids: np.ndarray
    _box_corners: np.ndarray | None = field(default=None, repr=False)

    def corners(self) -> np.ndarray:
        if self._box_corners is None or len(self._box_corners) != len(self.boxes):
            self._box_corners = box_corners(self.boxes)
        return self._box_corners


@dataclass
class Scan:
    """One simulated sweep. points (N, 3) float32 in the sensor frame; intensity (N,) float32;
    ring (N,) laser index 0 = lowest; column (N,) azimuth step; hit (N,) kind: 0 ground, 1 box,
    2 cylinder, 3 ellipsoid."""

    points: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    column: np.ndarray
    hit: np.ndarray


class LidarSimulator:
    """Ray-casting HDL-32E. ``scan(obstacles, pose, rng)`` returns a ``Scan`` in the sensor frame."""

    def __init__(self, config: LidarConfig | None = None):
        self.config = config or LidarConfig()
        cfg = self.config
        el = np.deg2rad(np.asarray(cfg.elevations_deg, dtype=np.float64))
        az = np.arange(cfg.n_azimuth) * (2.0 * np.pi / cfg.n_azimuth)
        # directions in the sensor frame, (n_azimuth, n_elev, 3), x forward, y left, z up
        d = np.stack(
            [
                np.cos(el)[None, :] * np.cos(az)[:, None],
                np.cos(el)[None, :] * np.sin(az)[:, None],
                np.broadcast_to(np.sin(el)[None, :], (len(az), len(el))),
            ],
            axis=-1,
        )
        self.directions = d.astype(np.float32)
        self._dalpha = 2.0 * np.pi / cfg.n_azimuth

    # -- column intervals -------------------------------------------------------------------
    def _intervals(self, centre_xy, half_span, origin, yaw):
        """First column and count for angular intervals [a_c - half_span, a_c + half_span]."""
        cfg = self.config
        rel = centre_xy - origin[:2]
        a_c = np.arctan2(rel[:, 1], rel[:, 0]) - yaw
        lo = np.floor((a_c - half_span) / self._dalpha).astype(np.int64) - cfg.azimuth_margin
        hi = np.ceil((a_c + half_span) / self._dalpha).astype(np.int64) + cfg.azimuth_margin
        count = np.minimum(hi - lo + 1, cfg.n_azimuth)
        return lo, count

    def _circle_intervals(self, cxy, radius, origin, yaw):
        d = np.hypot(cxy[:, 0] - origin[0], cxy[:, 1] - origin[1])
        with np.errstate(invalid="ignore", divide="ignore"):
            half = np.where(d > radius, np.arcsin(np.clip(radius / d, 0.0, 1.0)), np.pi)
        return self._intervals(cxy, half, origin, yaw)

    def _box_intervals(self, boxes, corners, origin, yaw):
        rel = corners - origin[:2].astype(np.float32)
        ang = np.arctan2(rel[..., 1], rel[..., 0])
        rc = boxes[:, :2] - origin[:2]
        a_c = np.arctan2(rc[:, 1], rc[:, 0])
        diff = (ang - a_c[:, None] + np.pi) % (2.0 * np.pi) - np.pi
        lo, hi = diff.min(axis=1), diff.max(axis=1)
        # origin inside the footprint: the corner angles wrap all the way round
        c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        lx = c * (origin[0] - boxes[:, 0]) + s * (origin[1] - boxes[:, 1])
        ly = -s * (origin[0] - boxes[:, 0]) + c * (origin[1] - boxes[:, 1])
        inside = (np.abs(lx) <= boxes[:, 4]) & (np.abs(ly) <= boxes[:, 5])
        centre = (lo + hi) / 2.0
        half = np.where(inside, np.pi, (hi - lo) / 2.0)
        cxy = np.stack([origin[0] + np.cos(a_c + centre), origin[1] + np.sin(a_c + centre)], axis=1)
        return self._intervals(cxy, half, origin, yaw)

    @staticmethod
    def _pairs(lo, count, n_az):
        total = int(count.sum())
        prim = np.repeat(np.arange(len(count)), count)
        start = np.repeat(np.cumsum(count) - count, count)
        cols = (np.repeat(lo, count) + (np.arange(total) - start)) % n_az
        return prim, cols

    # -- scan -------------------------------------------------------------------------------
    def scan(self, obstacles: Obstacles, pose: np.ndarray, rng: np.random.Generator) -> Scan:
        """Cast all beams from sensor pose ``pose`` (4 x 4 T_map_sensor) and return the sweep."""
        cfg = self.config
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"LidarSimulator.scan: pose must be 4 x 4, got {pose.shape}")
        R = pose[:3, :3]
        origin = pose[:3, 3]
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        n_az, n_el = self.directions.shape[:2]
        dirs = self.directions @ R.T.astype(np.float32)  # (n_az, n_el, 3) map frame
        reach = cfg.max_range

        key = np.full((n_az, n_el), np.int64(_MISS_MM) << _KEY_SHIFT, dtype=np.int64)
        tg = ray_ground(origin, dirs[..., 2])
        gmm = np.where(np.isfinite(tg), np.round(tg * 1000.0), _MISS_MM).astype(np.int64)
        key = np.minimum(key, (np.minimum(gmm, _MISS_MM) << _KEY_SHIFT) | _GROUND_ID)

        sets = []
        b = obstacles.boxes
        if len(b):
            corners = obstacles.corners()
            rad = np.hypot(b[:, 4], b[:, 5])
            near = np.hypot(b[:, 0] - origin[0], b[:, 1] - origin[1]) - rad < reach
            idx = np.flatnonzero(near)
            lo, cnt = self._box_intervals(b[idx], corners[idx], origin, yaw)
            sets.append((ray_boxes, b, idx, lo, cnt, 1))
        for arr, fn, rcol, kind in (
            (obstacles.cylinders, ray_cylinders, 2, 2),
            (obstacles.ellipsoids, ray_ellipsoids, 3, 3),
        ):
            if len(arr):
                near = np.hypot(arr[:, 0] - origin[0], arr[:, 1] - origin[1]) - arr[:, rcol] < reach
                idx = np.flatnonzero(near)
                lo, cnt = self._circle_intervals(arr[idx, :2], arr[idx, rcol], origin, yaw)
                sets.append((fn, arr, idx, lo, cnt, kind))

        offset = 0
        owners = []  # (offset, kind, array) to decode primitive ids
        all_keys, all_cols = [], []
        for fn, arr, idx, lo, cnt, kind in sets:
            if len(idx) == 0:
                continue
            p, cols = self._pairs(lo, cnt, n_az)
            prim = arr[idx[p]]
            d = dirs[cols]  # (P, n_el, 3)
            t = fn(origin, d[..., 0], d[..., 1], d[..., 2], prim)
            mm = np.where(t <= reach, np.round(t * 1000.0), _MISS_MM).astype(np.int64)
            gid = (idx[p] + offset).astype(np.int64)[:, None]
            all_keys.append((mm << _KEY_SHIFT) | gid)
            all_cols.append(cols)
            owners.append((offset, kind, arr))
            offset += len(arr)
        if all_keys:
            keys = np.concatenate(all_keys)
            cols = np.concatenate(all_cols)
            order = np.argsort(cols, kind="stable")
            cols = cols[order]
            starts = np.flatnonzero(np.r_[True, cols[1:] != cols[:-1]])
            red = np.minimum.reduceat(keys[order], starts, axis=0)
            ucols = cols[starts]
            key[ucols] = np.minimum(key[ucols], red)

        t_mm = key >> _KEY_SHIFT
        gid = key & _GROUND_ID
        t = t_mm.astype(np.float32) / 1000.0
        valid = (t >= cfg.min_range) & (t <= cfg.max_range)
        col_idx, ring_idx = np.nonzero(valid)
        t = t[valid]
        gid = gid[valid]

        refl = np.full(len(t), 45.0, dtype=np.float32)  # asphalt
        drop = np.zeros(len(t), dtype=np.float32)
        kind = np.zeros(len(t), dtype=np.uint8)
        for off, knd, arr in owners:
            m = (gid >= off) & (gid < off + len(arr)) & (gid != _GROUND_ID)
            rows = arr[gid[m] - off]
            refl[m] = rows[:, -2]
            drop[m] = rows[:, -1]
            kind[m] = knd
        p_drop = cfg.dropout + drop + cfg.far_dropout * (t / cfg.max_range) ** 2
        keep = rng.random(len(t)) >= p_drop
        t = t[keep] + rng.normal(0.0, cfg.range_noise, keep.sum()).astype(np.float32)
        col_idx, ring_idx, refl, kind = col_idx[keep], ring_idx[keep], refl[keep], kind[keep]
        t = np.maximum(t, np.float32(cfg.min_range))
        pts = self.directions[col_idx, ring_idx] * t[:, None]
        # intensity: reflectivity, weaker with range, speckle
        inten = refl * (1.0 - 0.35 * t / cfg.max_range) * rng.uniform(0.8, 1.2, len(t)).astype(np.float32)
        return Scan(
            points=pts.astype(np.float32),
            intensity=np.clip(inten, 0.0, 255.0).astype(np.float32),
            ring=ring_idx.astype(np.uint8),
            column=col_idx.astype(np.int32),
            hit=kind,
        )
