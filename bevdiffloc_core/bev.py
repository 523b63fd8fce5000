"""Bird's-eye-view density image of a LiDAR scan (paper Eq. 1, REFERENCE §1).

Pipeline, all vectorised numpy:

1. crop: keep points with |x| < L, |y| < L, |z| < z_limit (sensor frame, metres, z up);
2. voxel filter with leaf g, the voxel grid aligned with the pixel grid: voxel index
   ``floor(p / g)`` on each axis, one point per occupied voxel, at the voxel centre ``(i + 0.5) g``
   (a voxel counts when its centre lies inside the crop);
3. count the voxels whose centre falls in each pixel (when the resolution r is a multiple of g the
   voxels nest in the pixels, so this is the number of occupied voxels in the pixel's column);
4. saturate at N_n, set counts <= 1 to 0, divide by the image maximum N_m (an all-zero image stays
   all-zero).

Image geometry: ``size = round(2 L / r)`` pixels a side, row = C - j(x), col = C - j(y), with
C = (size - 1) // 2, so x forward points up and y left points left. For an even size
j(v) = floor(v / r) and the sensor origin sits on the corner shared by the four centre pixels
(default: 250 x 250, row = 124 - floor(x / 0.4)); for an odd size j(v) = floor(v / r + 1/2) and the
origin is the centre of the middle pixel (r = 0.8: 125 x 125). Either way rotating the cloud by
+90 deg about z rotates the image by ``np.rot90`` exactly, whenever the voxel grid nests in the
pixel grid (r a multiple of g, and an even multiple for odd sizes).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["BEVConfig", "bev_image", "voxel_centres", "turned_images"]


@dataclass(frozen=True)
class BEVConfig:
    """Parameters of the BEV projection (REFERENCE §1); metres unless stated.

    half_size: L, the crop and image half-extent in x and y. resolution: r, pixel edge.
    leaf: g, voxel edge. saturation: N_n, the per-pixel count cap (>= 2, since counts <= 1 are
    zeroed). z_limit: the crop half-extent in z.
    """

    half_size: float = 50.0
    resolution: float = 0.4
    leaf: float = 0.4
    saturation: int = 10
    z_limit: float = 50.0

    def __post_init__(self) -> None:
        for name in ("half_size", "resolution", "leaf", "z_limit"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
                raise ValueError(f"BEVConfig.{name} must be a finite number > 0, got {value!r}")
        sat = self.saturation
        if isinstance(sat, bool) or not isinstance(sat, numbers.Real) or sat != int(sat) or sat < 2:
            raise ValueError(
                f"BEVConfig.saturation must be an integer >= 2 (counts <= 1 are zeroed), "
                f"got {self.saturation!r}"
            )
        if self.size < 1:
            raise ValueError(
                f"BEVConfig: half_size {self.half_size} at resolution {self.resolution} gives an "
                f"empty image; use a resolution <= 2 * half_size"
            )
        if self.half_size / self.leaf > 2**20 or self.z_limit / self.leaf > 2**20:
            raise ValueError(
                f"BEVConfig: leaf {self.leaf} is too small for half_size {self.half_size} / "
                f"z_limit {self.z_limit} (more than 2**20 voxels a side)"
            )

    @property
    def size(self) -> int:
        """Image side in pixels: round(2 L / r) (250 by default, 125 at r = 0.8)."""
        return int(round(2.0 * self.half_size / self.resolution))

    @property
    def nested(self) -> bool:
        """True when every voxel lies in one pixel (the BEV is then a per-column voxel count)."""
        grid = _voxel_grid(float(self.half_size), float(self.leaf), float(self.z_limit))
        return _pixel_gather(self.size, float(self.resolution), float(self.leaf), int(grid.lo[0]),
                             int(grid.dims[0])) is not None

    def image(self, points: np.ndarray) -> np.ndarray:
        """BEV image of ``points`` (N, 3) in the sensor frame -> (size, size) float32 in [0, 1]."""
        return _bev(points, self)


@dataclass(frozen=True)
class _VoxelGrid:
    """Integer voxel geometry of a crop (cached per parameters)."""

    lo: np.ndarray  # (3,) int64: smallest valid voxel index per axis (centre inside the crop)
    dims: np.ndarray  # (3,) int64: number of valid voxel indices per axis
    limits: np.ndarray  # (3,) float32: crop half-extents x, y, z
    range_check: bool  # False when every point inside the crop has a valid voxel index


@lru_cache(maxsize=32)
def _voxel_grid(half_size: float, leaf: float, z_limit: float) -> _VoxelGrid:
    lims = np.array((half_size, half_size, z_limit), dtype=np.float32)
    # valid voxel i: centre (i + 0.5) g strictly inside (-lim, lim)
    lo = np.array([math.floor(-float(lim) / leaf - 0.5) + 1 for lim in lims], dtype=np.int64)
    hi = np.array([math.ceil(float(lim) / leaf - 0.5) - 1 for lim in lims], dtype=np.int64)
    # float32 division by a positive constant and floor are monotone, so the extreme points of the
    # crop bound every cropped point's voxel index: when they are valid, all are.
    inner = np.nextafter(lims, np.float32(0))
    with np.errstate(all="ignore"):
        top = np.floor(inner / np.float32(leaf))
        bottom = np.floor(-inner / np.float32(leaf))
    range_check = bool(np.any(top > hi) or np.any(bottom < lo))
    return _VoxelGrid(lo=lo, dims=hi - lo + 1, limits=lims, range_check=range_check)


@lru_cache(maxsize=32)
def _pixel_gather(n: int, resolution: float, leaf: float, lo: int, dim: int) -> np.ndarray | None:
    """For nested grids: (m, n) voxel index (minus ``lo``) of the a-th voxel of pixel row r.

    -1 where that voxel lies outside the crop. None when the voxel grid does not nest in the
    pixel grid (resolution not a multiple m of leaf, or an odd m with an odd image size).
    """
    ratio = resolution / leaf
    m = int(round(ratio))
    if not (m >= 1 and abs(ratio - m) < 1e-9 * max(1.0, ratio) and (n % 2 == 0 or m % 2 == 0)):
        return None
    c = (n - 1) // 2
    s = 0 if n % 2 == 0 else m // 2
    # pixel row r holds voxel indices i with (i + s) // m == c - r, i.e. i = (c - r) m - s + a
    idx = (c - np.arange(n))[None, :] * m - s + np.arange(m)[:, None] - lo
    return np.where((idx >= 0) & (idx < dim), idx, -1)


def _as_points(points) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"BEV: points must have shape (N, 3) (or (N, >=3), x y z first), got {pts.shape}")
    return np.ascontiguousarray(pts[:, :3], dtype=np.float32)


def _voxel_keys(points: np.ndarray, grid: _VoxelGrid, leaf: float) -> np.ndarray:
    """Sorted unique linear voxel keys ((ix - lo_x) * ny + (iy - lo_y)) * nz + (iz - lo_z).

    Only points inside the crop and voxels whose centre lies inside it contribute. Integer dtype
    (int32 when the key fits). Built from flat and per-column passes: numpy operations that
    broadcast over or reduce a length-3 axis are several times slower.
    """
    pts = _as_points(points)
    if len(pts) == 0:
        return np.empty(0, dtype=np.int64)
    a = np.abs(pts)
    lx, ly, lz = grid.limits
    keep = (a[:, 0] < lx) & (a[:, 1] < ly) & (a[:, 2] < lz)  # NaN compares False: dropped
    lo = grid.lo
    base = int(lo.min())
    with np.errstate(invalid="ignore", over="ignore"):
        f = pts.reshape(-1) / np.float32(leaf)
        np.floor(f, out=f)
        f -= np.float32(base)  # exact: small integers in float32 (dropped points aside)
        v = f.astype(np.int32).reshape(-1, 3)
    kx, ky, kz = (v[:, k] if lo[k] == base else v[:, k] - np.int32(lo[k] - base) for k in range(3))
    nx, ny, nz = (int(d) for d in grid.dims)
    if grid.range_check:
        keep &= (kx.view(np.uint32) < nx) & (ky.view(np.uint32) < ny) & (kz.view(np.uint32) < nz)
    if nx * ny * nz >= 2**31:
        kx, ky, kz = (k.astype(np.int64) for k in (kx, ky, kz))
    key = (kx * ny + ky) * nz + kz
    if not keep.all():
        key = key[keep]
    key.sort()
    if len(key) > 1:
        first = np.empty(len(key), dtype=bool)
        first[0] = True
        np.not_equal(key[1:], key[:-1], out=first[1:])
        key = key[first]
    return key


def _bev(points: np.ndarray, cfg: BEVConfig) -> np.ndarray:
    grid = _voxel_grid(float(cfg.half_size), float(cfg.leaf), float(cfg.z_limit))
    n = cfg.size
    keys = _voxel_keys(points, grid, float(cfg.leaf))
    nx, ny, nz = (int(d) for d in grid.dims)
    gather = _pixel_gather(n, float(cfg.resolution), float(cfg.leaf), int(grid.lo[0]), nx)
    if gather is not None:
        # occupied voxels per voxel column, then columns summed into pixels (m x m per pixel)
        cols = np.bincount(keys // nz, minlength=nx * ny).reshape(nx, ny)
        first, last = int(gather[0, 0]), int(gather[0, -1])
        if len(gather) == 1 and first >= 0 and last >= 0:  # one voxel per pixel: a reversed slice
            rev = slice(first, last - 1 if last > 0 else None, -1)
            counts = cols[rev, rev]
        else:
            padded = np.zeros((nx + 1, ny + 1), dtype=cols.dtype)  # index -1 -> the zero row/col
            padded[:nx, :ny] = cols
            counts = np.zeros((n, n), dtype=cols.dtype)
            for ga in gather:
                for gb in gather:
                    counts += padded[np.ix_(ga, gb)]
    else:
        leaf = float(cfg.leaf)
        ix = keys // (ny * nz) + grid.lo[0]
        iy = (keys // nz) % ny + grid.lo[1]
        offset = 0.5 if n % 2 else 0.0
        c = (n - 1) // 2
        row = c - np.floor((ix + 0.5) * leaf / cfg.resolution + offset).astype(np.int64)
        col = c - np.floor((iy + 0.5) * leaf / cfg.resolution + offset).astype(np.int64)
        ok = (row >= 0) & (row < n) & (col >= 0) & (col < n)
        counts = np.bincount(row[ok] * n + col[ok], minlength=n * n).reshape(n, n)
    counts = np.minimum(counts, int(cfg.saturation))
    counts[counts <= 1] = 0
    peak = counts.max() if counts.size else 0
    if peak == 0:
        return np.zeros((n, n), dtype=np.float32)
    return counts.astype(np.float32) / np.float32(peak)


def bev_image(
    points: np.ndarray,
    *,
    half_size: float = 50.0,
    resolution: float = 0.4,
    leaf: float = 0.4,
    saturation: int = 10,
    z_limit: float = 50.0,
) -> np.ndarray:
    """BEV density image (paper Eq. 1, REFERENCE §1) of one scan.

    points: (N, 3) float32 metres in the sensor frame, z up (extra columns ignored; non-finite
    points dropped). Returns (H, W) float32 in [0, 1], H = W = round(2 half_size / resolution);
    pixel (row, col) = (C - j(x), C - j(y)) as in the module docstring, value = min(count, N_n),
    counts <= 1 -> 0, divided by the image maximum. An empty or fully-cropped cloud gives zeros.
    """
    cfg = BEVConfig(half_size=half_size, resolution=resolution, leaf=leaf, saturation=saturation,
                    z_limit=z_limit)
    return _bev(points, cfg)


def voxel_centres(
    points: np.ndarray, *, leaf: float = 0.4, half_size: float = 50.0, z_limit: float = 50.0
) -> np.ndarray:
    """One point per occupied voxel, at the voxel centre ((i + 0.5) leaf on each axis).

    points: (N, 3) metres, sensor frame. The grid is the BEV's (voxel index floor(p / leaf)) and
    the crop the BEV's (|x|, |y| < half_size, |z| < z_limit, voxel centre inside the crop), so
    ``bev_image(voxel_centres(p)) == bev_image(p)`` for the same leaf and crop at any resolution.
    Returns (M, 3) float32, sorted by voxel (x index, then y, then z).
    """
    BEVConfig(half_size=half_size, leaf=leaf, z_limit=z_limit, resolution=leaf)  # validates
    grid = _voxel_grid(float(half_size), float(leaf), float(z_limit))
    keys = _voxel_keys(points, grid, float(leaf))
    nx, ny, nz = (int(d) for d in grid.dims)
    idx = np.stack([keys // (ny * nz), (keys // nz) % ny, keys % nz], axis=1) + grid.lo
    return ((idx + 0.5) * float(leaf)).astype(np.float32)


def turned_images(images: np.ndarray, turns) -> np.ndarray:
    """BEV images (B, H, W) -> (B, R, H, W), turn r = the images turned by ``turns[r]`` x 90 degrees
    (``np.rot90``): the images of the clouds turned by as much about z (module docstring)."""
    return np.stack([np.rot90(images, int(t), axes=(1, 2)) for t in turns], 1)
