"""A procedural town (about 500 × 500 m, map frame ``map``, ENU, origin at the town centre).

Deterministic by seed. The street network is a jittered grid closed by a ring road, with a few
interior links removed (T-junctions) and diagonal avenues crossing it at non-right angles. Along
every street side: a curb, parking slots, trees (trunk + crown), street-light poles, sometimes
a wall or a hedge, and buildings facing the street (boxes, L-shapes, stacked towers; aligned with
the street or slightly rotated). Block interiors get free-standing buildings at arbitrary yaw and
park trees. A 1 m occupancy raster keeps everything off the streets and from overlapping.

``Town.day(index)`` gives the primitives of one "day" (a sequence): the static town plus parked
cars drawn anew, vegetation varied (crown sizes, hedge heights, a few crowns missing) and moving
vehicles driving the streets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .drive import vehicle_tracks
from .primitives import make_boxes, make_cylinders, make_ellipsoids
from .streets import StreetGraph, build_street_graph

__all__ = ["TownConfig", "StreetGraph", "Town", "Day", "build_town"]


@dataclass(frozen=True)
class TownConfig:
    """Town generation parameters (metres)."""

    size: float = 500.0
    seed: int = 0
    block: float = 95.0  # nominal spacing of grid streets
    n_diagonals: int = 2
    n_removed_links: int = 3
    street_width: float = 12.0
    avenue_width: float = 14.0
    sidewalk: float = 3.5

    def __post_init__(self):
        if self.size < 120 or self.block < 40 or self.street_width < 12.0:
            raise ValueError("TownConfig: need size >= 120 m, block >= 40 m and street_width >= 12 m")


@dataclass
class Day:
    """Primitives of one sequence's day: static arrays plus moving-vehicle tracks.

    tracks (V, F, 3): (x, y, yaw) of each moving vehicle at each frame; dims (V, 4): hx, hy, z0, z1."""

    boxes: np.ndarray
    cylinders: np.ndarray
    ellipsoids: np.ndarray
    tracks: np.ndarray | None = None
    dims: np.ndarray | None = None

    def vehicles_at(self, frame: int) -> np.ndarray:
        """Boxes (V, 9) of the moving vehicles at frame index ``frame``."""
        if self.tracks is None or len(self.tracks) == 0:
            return np.zeros((0, 9), dtype=np.float32)
        f = min(frame, self.tracks.shape[1] - 1)
        x, y, yaw = self.tracks[:, f].T
        d = self.dims
        return make_boxes(x, y, d[:, 2], d[:, 3], d[:, 0], d[:, 1], yaw, refl=90.0)


class _Raster:
    """1 m occupancy raster over the town square for placement tests."""

    def __init__(self, half: float, res: float = 1.0):
        self.half = half
        self.res = res
        n = int(np.ceil(2 * half / res))
        self.grid = np.zeros((n, n), dtype=bool)
        c = (np.arange(n) + 0.5) * res - half
        self.centres = c

    def _cells(self, cx, cy, hx, hy, yaw, buf):
        r = np.hypot(hx, hy) + buf
        i0 = max(int((cx - r + self.half) / self.res), 0)
        i1 = min(int((cx + r + self.half) / self.res) + 1, len(self.centres))
        j0 = max(int((cy - r + self.half) / self.res), 0)
        j1 = min(int((cy + r + self.half) / self.res) + 1, len(self.centres))
        if i0 >= i1 or j0 >= j1:
            return None
        X, Y = np.meshgrid(self.centres[i0:i1], self.centres[j0:j1], indexing="ij")
        c, s = np.cos(yaw), np.sin(yaw)
        lx = c * (X - cx) + s * (Y - cy)
        ly = -s * (X - cx) + c * (Y - cy)
        m = (np.abs(lx) <= hx + buf) & (np.abs(ly) <= hy + buf)
        return (slice(i0, i1), slice(j0, j1)), m

    def free(self, cx, cy, hx, hy, yaw, buf=0.0) -> bool:
        if abs(cx) + hx > self.half or abs(cy) + hy > self.half:
            return False
        got = self._cells(cx, cy, hx, hy, yaw, buf)
        if got is None:
            return False
        sl, m = got
        return not np.any(self.grid[sl][m])

    def mark(self, cx, cy, hx, hy, yaw, buf=0.0):
        got = self._cells(cx, cy, hx, hy, yaw, buf)
        if got is not None:
            sl, m = got
            self.grid[sl] |= m


@dataclass
class Town:
    """The static town. Arrays in the map frame; see ``primitives`` for the column layouts.

    parking (S, 4): slot centre x, y, street yaw, edge; trees (T, 5): x, y, trunk radius, trunk
    height, crown radius; hedges (H, 9) boxes whose height varies by day."""

    config: TownConfig
    graph: StreetGraph
    boxes: np.ndarray
    cylinders: np.ndarray
    trees: np.ndarray
    hedges: np.ndarray
    parking: np.ndarray

    def day(self, index: int, n_frames: int = 0, n_vehicles: int = 16, hz: float = 10.0) -> Day:
        """Primitives of day ``index`` (deterministic): parked cars, vegetation, moving vehicles
        with tracks for ``n_frames`` frames at ``hz``."""
        rng = np.random.default_rng([self.config.seed, 7919, index])
        # parked cars: each slot occupied with p = 0.5, jittered along and across the kerb
        occ = rng.random(len(self.parking)) < 0.5
        p = self.parking[occ]
        m = len(p)
        van = rng.random(m) < 0.15
        hx = np.where(van, rng.uniform(2.6, 3.0, m), rng.uniform(2.1, 2.4, m))
        hy = np.where(van, rng.uniform(0.95, 1.05, m), rng.uniform(0.85, 0.95, m))
        z1 = np.where(van, rng.uniform(2.1, 2.5, m), rng.uniform(1.4, 1.65, m))
        along = rng.uniform(-0.6, 0.6, m)
        yaw = p[:, 2] + rng.normal(0, np.deg2rad(2.0), m)
        cx = p[:, 0] + along * np.cos(p[:, 2])
        cy = p[:, 1] + along * np.sin(p[:, 2])
        cars = make_boxes(cx, cy, 0.25, z1, hx, hy, yaw, refl=rng.uniform(40, 160, m))
        # vegetation: seasonal crown scale, per-tree variation, a few crowns missing
        t = self.trees
        season = rng.uniform(0.8, 1.1)
        scale = season * rng.uniform(0.9, 1.1, len(t))
        has_crown = rng.random(len(t)) > 0.05
        tc = t[has_crown]
        rc = tc[:, 4] * scale[has_crown]
        crowns = make_ellipsoids(
            tc[:, 0], tc[:, 1], tc[:, 3] + 0.7 * rc, rc, 0.85 * rc, refl=30.0, drop=0.25
        )
        hed = self.hedges.copy()
        if len(hed):
            grow = rng.uniform(0.75, 1.25, len(hed)).astype(np.float32)
            hed[:, 3] = hed[:, 2] + (hed[:, 3] - hed[:, 2]) * grow
        boxes = np.concatenate([self.boxes, cars, hed])
        tracks, dims = (None, None)
        if n_frames > 0 and n_vehicles > 0:
            tracks, dims = vehicle_tracks(self.graph, rng, n_vehicles, n_frames, hz)
        return Day(boxes=boxes, cylinders=self.cylinders, ellipsoids=crowns, tracks=tracks, dims=dims)


def _street_furniture(g: StreetGraph, cfg: TownConfig, rng, raster: _Raster):
    """Curbs, parking slots, trees, poles, walls, hedges and street-facing buildings."""
    boxes, cyl, trees, hedges, parking, buildings = [], [], [], [], [], []
    deg_clear = np.zeros(len(g.nodes))
    for n, adj in enumerate(g.adjacency):
        deg_clear[n] = max(g.width[e] for e, _ in adj) / 2 + cfg.sidewalk + 1.0
    for e, (a, b) in enumerate(g.edges):
        pa, pb = g.nodes[a], g.nodes[b]
        L = g.length(e)
        u = (pb - pa) / L
        nrm = np.array([-u[1], u[0]])  # left of a -> b
        yaw = float(np.arctan2(u[1], u[0]))
        w2 = g.width[e] / 2
        s0, s1 = deg_clear[a], L - deg_clear[b]
        if s1 - s0 < 5:
            continue
        for side in (-1.0, 1.0):
            def at(s, off, side=side, pa=pa, u=u, nrm=nrm):
                return pa + s * u + side * off * nrm

            mid = at((s0 + s1) / 2, w2 + 0.1)
            boxes.append(make_boxes(mid[0], mid[1], 0.0, 0.15, (s1 - s0) / 2, 0.1, yaw, refl=70.0))
            # parking slots every 6 m
            for s in np.arange(s0 + 4.0, s1 - 3.0, 6.0):
                c = at(s, w2 - 1.2)
                parking.append((c[0], c[1], yaw, e))
            # trees
            if rng.random() < 0.75:
                s = s0 + rng.uniform(1, 6)
                while s < s1 - 1:
                    if rng.random() < 0.85:
                        c = at(s, w2 + 1.6)
                        trees.append((c[0], c[1], rng.uniform(0.15, 0.3), rng.uniform(2.2, 3.5),
                                      rng.uniform(1.8, 3.2)))
                    s += rng.uniform(7.0, 14.0)
            # street lights
            s = s0 + rng.uniform(2, 12)
            while s < s1 - 1:
                c = at(s, w2 + 0.5)
                cyl.append(make_cylinders(c[0], c[1], rng.uniform(0.1, 0.16), 0.0, rng.uniform(5.5, 8.0),
                                          refl=120.0))
                s += rng.uniform(22.0, 35.0)
            # walls and hedges at the back of the sidewalk
            r = rng.random()
            back = w2 + cfg.sidewalk + 0.4
            if r < 0.45:
                s = s0
                while s < s1 - 4:
                    ln = min(rng.uniform(8, 35), s1 - s)
                    c = at(s + ln / 2, back)
                    if r < 0.25:
                        hgt = rng.uniform(1.0, 2.6)
                        boxes.append(make_boxes(c[0], c[1], 0.0, hgt, ln / 2, 0.15, yaw, refl=80.0))
                    else:
                        hedges.append(make_boxes(c[0], c[1], 0.0, rng.uniform(0.9, 1.8), ln / 2, 0.5, yaw,
                                                 refl=30.0, drop=0.15))
                    raster.mark(c[0], c[1], ln / 2, 0.6, yaw)
                    s += ln + rng.uniform(3, 15)
            # buildings facing the street
            s = s0 + rng.uniform(0, 5)
            while s < s1 - 6:
                ln = rng.uniform(9.0, 32.0)
                depth = rng.uniform(8.0, 22.0)
                setback = rng.uniform(1.0, 5.0)
                r = rng.random()
                lo_hi = (4, 10) if r < 0.55 else (10, 22) if r < 0.9 else (22, 45)
                hgt = rng.uniform(*lo_hi)
                byaw = yaw + (rng.normal(0, np.deg2rad(8)) if rng.random() < 0.25 else 0.0)
                c = at(s + ln / 2, back + setback + depth / 2)
                parts = [(c[0], c[1], 0.0, hgt, ln / 2, depth / 2, byaw)]
                shape = rng.random()
                if shape < 0.25:  # L-shape: a wing behind one end
                    wl, wd = rng.uniform(6, 12), rng.uniform(8, 18)
                    end = rng.choice([-1.0, 1.0])
                    off = np.array([np.cos(byaw), np.sin(byaw)]) * end * (ln / 2 - wl / 2)
                    back_dir = -side * np.array([-np.sin(byaw), np.cos(byaw)])
                    wc = c + off - back_dir * (depth / 2 + wd / 2)
                    parts.append((wc[0], wc[1], 0.0, hgt * rng.uniform(0.6, 1.0), wl / 2, wd / 2, byaw))
                elif shape < 0.4 and hgt > 8:  # stacked: a narrower upper block
                    parts.append((c[0], c[1], hgt, hgt + rng.uniform(4, 18), ln / 2 * rng.uniform(0.4, 0.8),
                                  depth / 2 * rng.uniform(0.4, 0.8), byaw + rng.normal(0, 0.1)))
                if all(raster.free(p[0], p[1], p[4], p[5], p[6], 0.5) for p in parts if p[2] == 0.0):
                    for p in parts:
                        if p[2] == 0.0:
                            raster.mark(p[0], p[1], p[4], p[5], p[6])
                        buildings.append(make_boxes(*p, refl=rng.uniform(50, 140)))
                gap = 0.0 if rng.random() < 0.35 else rng.uniform(1.5, 8.0)
                s += ln + gap
    return boxes, cyl, trees, hedges, parking, buildings


def build_town(config: TownConfig | None = None) -> Town:
    """Generate the town for ``config`` (deterministic by ``config.seed``)."""
    cfg = config or TownConfig()
    rng = np.random.default_rng([cfg.seed, 1])
    g = build_street_graph(cfg, rng)
    half = cfg.size / 2
    raster = _Raster(half)
    for e, (a, b) in enumerate(g.edges):
        pa, pb = g.nodes[a], g.nodes[b]
        c = (pa + pb) / 2
        d = pb - pa
        raster.mark(c[0], c[1], np.hypot(*d) / 2 + g.width[e] / 2, g.width[e] / 2 + cfg.sidewalk,
                    np.arctan2(d[1], d[0]))
    boxes, cyl, trees, hedges, parking, buildings = _street_furniture(g, cfg, rng, raster)
    # free-standing buildings inside blocks, at any yaw
    for _ in range(2500):
        cx, cy = rng.uniform(-half + 10, half - 10, 2)
        hx, hy = rng.uniform(3, 14), rng.uniform(3, 10)
        yaw = rng.uniform(0, np.pi)
        if raster.free(cx, cy, hx, hy, yaw, 2.0):
            raster.mark(cx, cy, hx, hy, yaw)
            buildings.append(make_boxes(cx, cy, 0.0, rng.uniform(3.5, 18.0), hx, hy, yaw,
                                        refl=rng.uniform(50, 140)))
    # park trees in what is left
    for _ in range(500):
        cx, cy = rng.uniform(-half + 5, half - 5, 2)
        if raster.free(cx, cy, 2.5, 2.5, 0.0, 0.0):
            raster.mark(cx, cy, 2.0, 2.0, 0.0)
            trees.append((cx, cy, rng.uniform(0.2, 0.4), rng.uniform(2.5, 4.5), rng.uniform(2.0, 4.0)))
    trees_a = np.array(trees, dtype=np.float32).reshape(-1, 5)
    trunks = make_cylinders(trees_a[:, 0], trees_a[:, 1], trees_a[:, 2], 0.0, trees_a[:, 3] + 1.0, refl=35.0)
    return Town(
        config=cfg,
        graph=g,
        boxes=np.concatenate(boxes + buildings).astype(np.float32),
        cylinders=np.concatenate(cyl + [trunks]).astype(np.float32),
        trees=trees_a,
        hedges=np.concatenate(hedges).astype(np.float32) if hedges else np.zeros((0, 9), np.float32),
        parking=np.array(parking, dtype=np.float64).reshape(-1, 4),
    )
