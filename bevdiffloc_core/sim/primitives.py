"""3-D primitives of the synthetic town and their analytic ray intersections.

All primitives stand upright (z up, map frame, metres):

- boxes: rotated about z only (buildings, walls, curbs, cars, hedges), rows of ``BOX_COLS``;
- cylinders: vertical (tree trunks, poles), rows of ``CYL_COLS``;
- ellipsoids: axis-aligned with a vertical axis (tree crowns), rows of ``ELL_COLS``;
- the ground plane z = 0.

Each primitive also carries a reflectivity (0-255, the HDL-32E intensity scale) and an extra
dropout probability (vegetation lets some beams through). The intersection functions are
vectorised over (pairs P, rays K): primitive parameters broadcast as (P, 1), ray directions are
(P, K) arrays; they return the ray parameter t (metres along a unit direction) of the first
entry point, ``inf`` where the ray misses or starts inside the primitive.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "BOX_COLS",
    "CYL_COLS",
    "ELL_COLS",
    "make_boxes",
    "make_cylinders",
    "make_ellipsoids",
    "ray_boxes",
    "ray_cylinders",
    "ray_ellipsoids",
    "ray_ground",
    "box_corners",
]

# column layouts
BOX_COLS = ("cx", "cy", "z0", "z1", "hx", "hy", "yaw", "refl", "drop")
CYL_COLS = ("cx", "cy", "r", "z0", "z1", "refl", "drop")
ELL_COLS = ("cx", "cy", "cz", "rxy", "rz", "refl", "drop")


def _stack(cols, n_expected: int, name: str) -> np.ndarray:
    arrays = np.broadcast_arrays(*(np.asarray(c, dtype=np.float32) for c in cols))
    out = np.stack([a.reshape(-1) for a in arrays], axis=1).astype(np.float32)
    if out.shape[1] != n_expected:
        raise ValueError(f"{name}: expected {n_expected} columns, got {out.shape[1]}")
    return out


def make_boxes(cx, cy, z0, z1, hx, hy, yaw, refl=60.0, drop=0.0) -> np.ndarray:
    """Boxes (N, 9) float32: centre (cx, cy), z range [z0, z1], half extents (hx, hy) along the
    box's own x/y axes, yaw (rad, about z), reflectivity, extra dropout probability."""
    b = _stack((cx, cy, z0, z1, hx, hy, yaw, refl, drop), len(BOX_COLS), "make_boxes")
    if np.any(b[:, 3] <= b[:, 2]) or np.any(b[:, 4:6] <= 0):
        raise ValueError("make_boxes: need z1 > z0 and positive half extents")
    return b


def make_cylinders(cx, cy, r, z0, z1, refl=60.0, drop=0.0) -> np.ndarray:
    """Vertical cylinders (N, 7) float32: axis (cx, cy), radius r, z range [z0, z1]."""
    c = _stack((cx, cy, r, z0, z1, refl, drop), len(CYL_COLS), "make_cylinders")
    if np.any(c[:, 4] <= c[:, 3]) or np.any(c[:, 2] <= 0):
        raise ValueError("make_cylinders: need z1 > z0 and a positive radius")
    return c


def make_ellipsoids(cx, cy, cz, rxy, rz, refl=60.0, drop=0.0) -> np.ndarray:
    """Ellipsoids (N, 7) float32 with a vertical axis: centre, horizontal radius rxy, vertical rz."""
    e = _stack((cx, cy, cz, rxy, rz, refl, drop), len(ELL_COLS), "make_ellipsoids")
    if np.any(e[:, 3:5] <= 0):
        raise ValueError("make_ellipsoids: radii must be positive")
    return e


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Footprint corners (N, 4, 2) of boxes (N, 9), counter-clockwise."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    sx = np.array([1.0, -1.0, -1.0, 1.0], dtype=np.float32)
    sy = np.array([1.0, 1.0, -1.0, -1.0], dtype=np.float32)
    lx = boxes[:, 4:5] * sx
    ly = boxes[:, 5:6] * sy
    x = boxes[:, 0:1] + c[:, None] * lx - s[:, None] * ly
    y = boxes[:, 1:2] + s[:, None] * lx + c[:, None] * ly
    return np.stack([x, y], axis=-1)


def ray_boxes(origin, dx, dy, dz, boxes: np.ndarray) -> np.ndarray:
    """Slab test in each box's local frame (Kay & Kajiya 1986).

    origin (3,) map frame; dx, dy, dz (P, K) unit ray directions; boxes (P, 9), one per row of the
    directions. Returns t (P, K) float32: entry distance, inf for a miss or an origin inside.
    """
    ox = boxes[:, 0:1] - np.float32(origin[0])  # box centre relative to the ray origin
    oy = boxes[:, 1:2] - np.float32(origin[1])
    c = np.cos(boxes[:, 6:7])
    s = np.sin(boxes[:, 6:7])
    # origin in the box frame is -R^T (centre - origin); directions rotated by R^T
    olx = -(c * ox + s * oy)
    oly = -(-s * ox + c * oy)
    dlx = c * dx + s * dy
    dly = -s * dx + c * dy
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dlx
        t1 = (-boxes[:, 4:5] - olx) * inv
        t2 = (boxes[:, 4:5] - olx) * inv
        tn = np.minimum(t1, t2)
        tf = np.maximum(t1, t2)
        inv = 1.0 / dly
        t1 = (-boxes[:, 5:6] - oly) * inv
        t2 = (boxes[:, 5:6] - oly) * inv
        np.maximum(tn, np.minimum(t1, t2), out=tn)
        np.minimum(tf, np.maximum(t1, t2), out=tf)
        inv = 1.0 / dz
        oz = np.float32(origin[2])
        t1 = (boxes[:, 2:3] - oz) * inv
        t2 = (boxes[:, 3:4] - oz) * inv
        np.maximum(tn, np.minimum(t1, t2), out=tn)
        np.minimum(tf, np.maximum(t1, t2), out=tf)
    hit = (tf >= tn) & (tn > 0)
    return np.where(hit, tn, np.float32(np.inf)).astype(np.float32, copy=False)


def ray_cylinders(origin, dx, dy, dz, cyl: np.ndarray) -> np.ndarray:
    """Vertical finite cylinders (side and top cap). Shapes as in ``ray_boxes``; cyl (P, 7)."""
    ox = np.float32(origin[0]) - cyl[:, 0:1]  # origin relative to the axis
    oy = np.float32(origin[1]) - cyl[:, 1:2]
    oz = np.float32(origin[2])
    r = cyl[:, 2:3]
    z0, z1 = cyl[:, 3:4], cyl[:, 4:5]
    inf = np.float32(np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        cc = ox * ox + oy * oy - r * r
        disc = b * b - a * cc
        t_side = (-b - np.sqrt(disc)) / a
        z = oz + t_side * dz
        side_ok = (disc >= 0) & (t_side > 0) & (z >= z0) & (z <= z1) & (cc > 0)
        t = np.where(side_ok, t_side, inf)
        # top cap (seen from above) and bottom cap (seen from below)
        for zc, facing in ((z1, dz < 0), (z0, dz > 0)):
            tc = (zc - oz) / dz
            px = ox + tc * dx
            py = oy + tc * dy
            cap_ok = facing & (tc > 0) & (px * px + py * py <= r * r)
            t = np.where(cap_ok & (tc < t), tc, t)
    return t.astype(np.float32, copy=False)


def ray_ellipsoids(origin, dx, dy, dz, ell: np.ndarray) -> np.ndarray:
    """Ellipsoids with a vertical axis: scale to the unit sphere and solve the quadratic."""
    ix = 1.0 / ell[:, 3:4]
    iz = 1.0 / ell[:, 4:5]
    ox = (np.float32(origin[0]) - ell[:, 0:1]) * ix
    oy = (np.float32(origin[1]) - ell[:, 1:2]) * ix
    oz = (np.float32(origin[2]) - ell[:, 2:3]) * iz
    ex, ey, ez = dx * ix, dy * ix, dz * iz
    a = ex * ex + ey * ey + ez * ez
    b = ox * ex + oy * ey + oz * ez
    cc = ox * ox + oy * oy + oz * oz - 1.0
    disc = b * b - a * cc
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    ok = (disc >= 0) & (t > 0) & (cc > 0)
    return np.where(ok, t, np.float32(np.inf)).astype(np.float32, copy=False)


def ray_ground(origin, dz) -> np.ndarray:
    """Ground plane z = 0: t = -z_o / d_z for downward rays, inf otherwise."""
    oz = np.float32(origin[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -oz / dz
    return np.where((dz < 0) & (oz > 0), t, np.float32(np.inf)).astype(np.float32, copy=False)
