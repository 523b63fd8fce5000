"""Training-time augmentation (paper Sec. III-A, REFERENCE §2).

Two kinds, both producing whole 3-frame tuples so the relative motion the denoiser sees stays real:

1. **Stitched-map views.** A local map is stitched from M scans spaced S frames apart (paper: M = 5,
   S = 20) around a tuple's newest frame: each scan is moved into the map frame with its ground-truth
   pose, the union is voxelised. One random planar rigid transform G is drawn: the newest frame's new
   position is the window's mean position plus a Gaussian offset (std tau per axis; default the
   window's own spread), its new yaw is uniform in [0, 2 pi). G is applied to all three poses of the
   tuple (T'_j = G T_j, so T'_i^-1 T'_j = T_i^-1 T_j), and each view is rendered from the map at its
   new pose: p_view = T'_j^-1 p_map, cropped and voxelised by the BEV. The label of each view is
   exactly its pose T'_j.
2. **Yaw rotation of real scans.** The cloud is turned by psi about the sensor's z axis,
   p' = Rz(psi) p. The new sensor frame S' satisfies p_S' = Rz(psi) p_S, so
   T_map_S' = T_map_S Rz(-psi): **yaw' = yaw - psi** (the reference labels it yaw + psi: a bug).
   All frames of a tuple turn by the same psi (a sensor mounted psi further clockwise).
3. **Clutter drop-out** (not in the paper; off by default). Parked cars, hedges and other low
   objects change from one drive to the next, and a street driven once in training shows one
   arrangement of them. A few car-sized boxes are drawn in the map frame around the tuple's newest
   position and every point inside a box and below ``clutter_height`` above the newest sensor is
   removed from all views of the tuple (the same boxes for the three frames, as a car that is gone is
   gone in every view). The labels do not change.

Poses are 4 x 4 T_map_sensor (float64); points (N, 3) float32 in the sensor frame, metres.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from ..geometry import pose2d_of

__all__ = [
    "AugmentConfig",
    "rot_z",
    "rotate_scan",
    "window_indices",
    "stitch_map",
    "view_points",
    "sample_tuple_transform",
    "stitched_tuple_poses",
    "sample_clutter_boxes",
    "clutter_keep_mask",
]


@dataclass(frozen=True)
class AugmentConfig:
    """Switches and parameters of the augmentation (all probabilities per training tuple).

    enabled: master switch (ablation "no augmentation" = False).
    stitch_prob: share of tuples replaced by stitched-map views.
    map_scans, map_stride: M and S of the local map.
    tau: std (m) of the Gaussian position offset; None = the window's per-axis position spread.
    tau_max: upper bound on tau in metres (None = no bound) so views stay near the mapped area.
    center: where the Gaussian is centred: "window" = mean of the window's positions (paper/reference),
        "anchor" = the tuple's newest real position (keeps views near driven roads for a small tau).
    yaw_uniform: stitched views get yaw ~ U[0, 2 pi) (paper); False keeps the real tuple's heading.
    rotate_prob, rotate_max_deg: real tuples turned by psi ~ U(-max, max) with this probability
        (reference: p = 0.5, 45 deg; with MFA's exact 90-degree equivariance this covers all headings).
    clutter_prob, clutter_boxes, clutter_radius, clutter_height: with probability clutter_prob a
        tuple loses the low points (up to clutter_height m above its newest sensor position) inside
        Poisson(clutter_boxes) boxes of 2-5 m x 4-10 m placed uniformly within clutter_radius m of its
        newest position (applies to real, rotated and stitched tuples; 0 = off, the paper's recipe).
    """

    enabled: bool = True
    stitch_prob: float = 0.5
    map_scans: int = 5
    map_stride: int = 20
    tau: float | None = None
    tau_max: float | None = None
    center: str = "window"
    yaw_uniform: bool = True
    rotate_prob: float = 0.5
    rotate_max_deg: float = 45.0
    clutter_prob: float = 0.0
    clutter_boxes: float = 6.0
    clutter_radius: float = 30.0
    clutter_height: float = 0.5

    def __post_init__(self) -> None:
        for name in ("stitch_prob", "rotate_prob", "clutter_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"augment.{name} must be in [0, 1], got {v}")
        if self.map_scans < 1 or self.map_stride < 1:
            raise ValueError(
                f"augment.map_scans ({self.map_scans}) and map_stride ({self.map_stride}) must be >= 1"
            )
        if self.tau is not None and self.tau < 0:
            raise ValueError(f"augment.tau must be >= 0 metres or null, got {self.tau}")
        if self.tau_max is not None and self.tau_max < 0:
            raise ValueError(f"augment.tau_max must be >= 0 metres or null, got {self.tau_max}")
        if self.center not in ("window", "anchor"):
            raise ValueError(f"augment.center must be 'window' or 'anchor', got {self.center!r}")
        if not 0.0 <= self.rotate_max_deg <= 180.0:
            raise ValueError(f"augment.rotate_max_deg must be in [0, 180], got {self.rotate_max_deg}")
        if self.clutter_boxes < 0 or self.clutter_radius <= 0 or not math.isfinite(self.clutter_height):
            raise ValueError(
                f"augment: need clutter_boxes >= 0, clutter_radius > 0 and a finite clutter_height "
                f"(got {self.clutter_boxes}, {self.clutter_radius}, {self.clutter_height})"
            )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> AugmentConfig:
        d = dict(d or {})
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(
                f"augment: unknown keys {sorted(unknown)}; known: {sorted(cls.__dataclass_fields__)}"
            )
        return cls(**d)


def rot_z(angle: float) -> np.ndarray:
    """4 x 4 rotation by `angle` radians about z."""
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
    return T


def rotate_scan(
    points: np.ndarray, pose: np.ndarray | None, angle: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """Turn a scan by `angle` (rad) about the sensor z axis and return (points', pose').

    points' = Rz(angle) points (N, 3) float32; pose' = pose Rz(-angle), i.e. yaw' = yaw - angle with
    the position unchanged, so pose' maps points' to the same map coordinates as pose maps points.
    """
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"rotate_scan: points must be (N, 3), got shape {pts.shape}")
    R = rot_z(angle)
    out = (pts.astype(np.float64) @ R[:3, :3].T).astype(np.float32)
    new_pose = None if pose is None else np.asarray(pose, dtype=np.float64) @ rot_z(-angle)
    return out, new_pose


def window_indices(center: int, valid: Sequence[bool] | np.ndarray, scans: int, stride: int) -> np.ndarray:
    """Frame indices of the local map around `center`: `scans` frames `stride` apart.

    The window is centred on `center` (offsets stride * (m - (scans - 1) // 2)) and shifted to stay
    inside [0, len(valid)); indices whose frame is not valid (no pose / no points) are left out.
    Always contains `center` when it is valid. Returns a sorted int array (possibly shorter than scans).
    """
    valid = np.asarray(valid, dtype=bool)
    n = len(valid)
    if not 0 <= center < n:
        raise ValueError(f"window_indices: center {center} outside [0, {n})")
    idx = center + stride * (np.arange(scans) - (scans - 1) // 2)
    # Shift by whole strides (the grid stays through the centre) to fit inside the bag, then clip.
    if idx[0] < 0:
        idx = idx + stride * (-(idx[0] // stride))
    if idx[-1] >= n:
        idx = idx - stride * (-((n - 1 - idx[-1]) // stride))
    idx = idx[(idx >= 0) & (idx < n)]
    idx = np.unique(np.concatenate([idx, [center]]))
    return idx[valid[idx]]


def stitch_map(scans: Sequence[np.ndarray], poses: Sequence[np.ndarray], leaf: float) -> np.ndarray:
    """Merge scans into one map-frame cloud and voxelise it (one point per occupied voxel).

    scans: sensor-frame clouds (N_k, 3); poses: their T_map_sensor (4, 4); leaf: voxel side (m).
    Voxel grid aligned with the map axes (index floor(p / leaf)); returns voxel centres (M, 3) float64
    (map coordinates can be large, float32 would cost centimetres).
    """
    if len(scans) != len(poses) or not scans:
        raise ValueError(f"stitch_map: need as many poses as scans (>= 1), got {len(scans)} and {len(poses)}")
    parts = []
    for pts, T in zip(scans, poses, strict=True):
        T = np.asarray(T, dtype=np.float64)
        parts.append(np.asarray(pts, dtype=np.float64) @ T[:3, :3].T + T[:3, 3])
    world = np.concatenate(parts)
    if len(world) == 0:
        return np.zeros((0, 3))
    keys = np.floor(world / leaf).astype(np.int64)
    # One int64 key per voxel (lexicographic order kept): 1-D unique is ~10x faster than axis=0.
    lo = keys.min(axis=0)
    span = keys.max(axis=0) - lo + 1
    k = keys - lo
    flat = np.unique((k[:, 0] * span[1] + k[:, 1]) * span[2] + k[:, 2])
    keys = np.stack([flat // (span[1] * span[2]), (flat // span[2]) % span[1], flat % span[2]], axis=1) + lo
    return (keys + 0.5) * leaf


def view_points(map_points: np.ndarray, pose: np.ndarray, half_size: float, z_limit: float) -> np.ndarray:
    """Points of a map-frame cloud seen from `pose` (T_map_view), cropped to the BEV window.

    Returns (K, 3) float32 in the view frame: p_view = R^T (p_map - t), |x|, |y| < half_size,
    |z| < z_limit. A coarse square pre-crop around the view position keeps this cheap.
    """
    T = np.asarray(pose, dtype=np.float64)
    t = T[:3, 3]
    r = half_size * math.sqrt(2.0) + 1e-6
    d = map_points - t
    near = (np.abs(d[:, 0]) < r) & (np.abs(d[:, 1]) < r)
    local = d[near] @ T[:3, :3]
    keep = (
        (np.abs(local[:, 0]) < half_size)
        & (np.abs(local[:, 1]) < half_size)
        & (np.abs(local[:, 2]) < z_limit)
    )
    return local[keep].astype(np.float32)


def sample_tuple_transform(
    window_poses: np.ndarray, anchor_pose: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig
) -> np.ndarray:
    """Draw the planar rigid transform G (4 x 4, map frame) of one stitched-map tuple.

    The anchor (the tuple's newest frame) goes to (x, y) = c + N(0, tau^2) per axis, c = the mean of
    the window positions (cfg.center "window") or the anchor's own position ("anchor"), with
    tau = cfg.tau or the window's per-axis std (capped at cfg.tau_max), and to yaw
    ~ U[0, 2 pi) (or its own yaw if cfg.yaw_uniform is False). z, roll and pitch are unchanged.
    """
    wp = np.asarray(window_poses, dtype=np.float64)[:, :2, 3]
    anchor_xy = np.asarray(anchor_pose, dtype=np.float64)[:2, 3]
    mean = wp.mean(axis=0) if cfg.center == "window" else anchor_xy
    tau = wp.std(axis=0) if cfg.tau is None else np.full(2, float(cfg.tau))
    if cfg.tau_max is not None:
        tau = np.minimum(tau, cfg.tau_max)
    target_xy = mean + rng.normal(size=2) * tau
    yaw_now = float(pose2d_of(anchor_pose)[2])
    yaw_new = rng.uniform(0.0, 2.0 * math.pi) if cfg.yaw_uniform else yaw_now
    G = rot_z(yaw_new - yaw_now)
    G[:2, 3] = target_xy - G[:2, :2] @ anchor_xy
    return G


def stitched_tuple_poses(G: np.ndarray, tuple_poses: Sequence[np.ndarray]) -> np.ndarray:
    """New poses T'_j = G T_j (T, 4, 4) of a tuple under the rigid transform G (relative motion kept)."""
    return np.stack([np.asarray(G) @ np.asarray(T, dtype=np.float64) for T in tuple_poses])


def sample_clutter_boxes(anchor_pose: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Boxes (K, 6) = (cx, cy, half_x, half_y, yaw, z_top) in the map frame for clutter drop-out.

    K ~ Poisson(cfg.clutter_boxes); centres uniform over the disc of radius cfg.clutter_radius around
    the anchor's position; full sizes U(2, 5) x U(4, 10) m; yaw U[0, pi); z_top = the anchor's z +
    cfg.clutter_height (points at or above it are kept: building walls and crowns stay).
    """
    T = np.asarray(anchor_pose, dtype=np.float64)
    k = int(rng.poisson(cfg.clutter_boxes))
    r = cfg.clutter_radius * np.sqrt(rng.random(k))
    a = rng.uniform(0.0, 2.0 * math.pi, k)
    boxes = np.empty((k, 6))
    boxes[:, 0] = T[0, 3] + r * np.cos(a)
    boxes[:, 1] = T[1, 3] + r * np.sin(a)
    boxes[:, 2] = rng.uniform(1.0, 2.5, k)
    boxes[:, 3] = rng.uniform(2.0, 5.0, k)
    boxes[:, 4] = rng.uniform(0.0, math.pi, k)
    boxes[:, 5] = T[2, 3] + cfg.clutter_height
    return boxes


def clutter_keep_mask(points: np.ndarray, pose: np.ndarray | None, boxes: np.ndarray) -> np.ndarray:
    """Boolean (N,) mask of the points outside every clutter box (see :func:`sample_clutter_boxes`).

    points (N, 3) in the sensor frame of `pose` (T_map_sensor), or already in the map frame when
    `pose` is None. A point is dropped when it lies inside a box's rectangle and below its z_top.
    """
    pts = np.asarray(points, dtype=np.float64)
    keep = np.ones(len(pts), dtype=bool)
    if len(boxes) == 0 or len(pts) == 0:
        return keep
    if pose is not None:
        T = np.asarray(pose, dtype=np.float64)
        pts = pts @ T[:3, :3].T + T[:3, 3]
    b = np.asarray(boxes, dtype=np.float64)
    dx = pts[:, None, 0] - b[None, :, 0]
    dy = pts[:, None, 1] - b[None, :, 1]
    c, s = np.cos(b[:, 4]), np.sin(b[:, 4])
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    inside = (np.abs(lx) < b[:, 2]) & (np.abs(ly) < b[:, 3]) & (pts[:, None, 2] < b[:, 5])
    keep &= ~inside.any(axis=1)
    return keep
