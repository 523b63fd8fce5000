"""Benchmark: PointCloud2 -> numpy and the BEV projection on a 120k-point HDL-32E-like scan.

Builds one synthetic Velodyne HDL-32E sweep (32 beams from -30.67 deg to +10.67 deg, 3750
azimuths = 120,000 returns) ray-cast into a simple street (ground, building facades, poles, parked
cars), wraps it in a PointCloud2 with ``make_pointcloud2`` and prints the median and 95th percentile
of ``read_xyz``, ``bev_image`` (0.4 m and 0.8 m pixels) and ``voxel_centres``. numpy runs these on
one core (no threading inside numpy's elementwise kernels); torch is not involved. The minimum is
the figure for an idle core; median and 95th percentile show what a shared machine gives.

Run: ``python bench/bench_bev.py [--repeats 200]`` (about 10 s).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from bevdiffloc_core.bev import bev_image, voxel_centres
from bevdiffloc_core.pointcloud import make_pointcloud2, read_xyz

SENSOR_HEIGHT = 1.8  # m above the ground
STREET_HALF_WIDTH = 9.0  # m, facades at y = +-9
BLOCK_END = 70.0  # m, cross facades at x = +-70


def _ray_box(o: np.ndarray, d: np.ndarray, lo, hi) -> np.ndarray:
    """Entry distance of rays o + t d (d (R, 3)) into an axis-aligned box, inf on a miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0 = (np.asarray(lo) - o) * inv
        t1 = (np.asarray(hi) - o) * inv
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    return np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)


def _ray_cylinder(d: np.ndarray, cx: float, cy: float, radius: float) -> np.ndarray:
    """Distance along rays from the origin to a vertical cylinder, inf on a miss."""
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = -2.0 * (d[:, 0] * cx + d[:, 1] * cy)
    c = cx * cx + cy * cy - radius * radius
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / (2.0 * a)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _ray_sphere(d: np.ndarray, centre, radius: float) -> np.ndarray:
    """Distance along unit rays from the origin to a sphere, inf on a miss."""
    c = np.asarray(centre, dtype=np.float64)
    b = d @ c
    disc = b * b - (c @ c - radius * radius)
    with np.errstate(invalid="ignore"):
        t = b - np.sqrt(disc)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def hdl32e_scan(seed: int = 0, azimuths: int = 3750) -> np.ndarray:
    """(32 * azimuths, 3) float32 points of one HDL-32E-like sweep in a synthetic street.

    Every beam hits something (ground, facades, poles, tree crowns, cars), so the cloud has exactly
    32 * azimuths points; 2 cm Gaussian range noise.
    """
    rng = np.random.default_rng(seed)
    el = np.deg2rad(np.linspace(-30.67, 10.67, 32))
    az = np.linspace(0.0, 2.0 * np.pi, azimuths, endpoint=False)
    e, a = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    with np.errstate(divide="ignore"):
        t = np.where(d[:, 2] < 0, -SENSOR_HEIGHT / d[:, 2], np.inf)  # ground z = -1.8
        t = np.minimum(t, STREET_HALF_WIDTH / np.abs(d[:, 1]))  # facades
        t = np.minimum(t, BLOCK_END / np.abs(d[:, 0]))  # cross streets' facades
    origin = np.zeros(3)
    for _ in range(12):  # parked cars along both kerbs
        x0 = rng.uniform(-60, 60)
        side = rng.choice([-1.0, 1.0])
        lo = [x0, side * 6.5 - 0.9, -SENSOR_HEIGHT]
        hi = [x0 + 4.5, side * 6.5 + 0.9, -SENSOR_HEIGHT + 1.5]
        t = np.minimum(t, _ray_box(origin, d, lo, hi))
    for x0 in np.arange(-60.0, 61.0, 15.0):  # poles / tree trunks
        for side in (-1.0, 1.0):
            x1 = x0 + rng.uniform(-2, 2)
            t = np.minimum(t, _ray_cylinder(d, x1, side * 7.8, 0.25))
            crown = [x1, side * 7.8, -SENSOR_HEIGHT + rng.uniform(4.0, 6.0)]
            t = np.minimum(t, _ray_sphere(d, crown, rng.uniform(1.5, 2.5)))
    t = t + rng.normal(0.0, 0.02, t.shape)
    return (d * t[:, None]).astype(np.float32)


def _timeit(fn, repeats: int) -> tuple[float, float, float]:
    """(min, median, p95) wall time of ``fn()`` in milliseconds."""
    fn()  # warm caches
    times = np.empty(repeats)
    for k in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[k] = time.perf_counter() - t0
    ms = times * 1e3
    return float(ms.min()), float(np.median(ms)), float(np.percentile(ms, 95))


def main(argv=None) -> int:
    """Print timing figures; ``--help`` for options."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=200, help="timed calls per figure (default 200)")
    parser.add_argument("--azimuths", type=int, default=3750, help="azimuth steps (3750: 120k points)")
    args = parser.parse_args(argv)

    points = hdl32e_scan(azimuths=args.azimuths)
    msg = make_pointcloud2(points, np.zeros(len(points), np.float32))
    xyz = read_xyz(msg)
    img = bev_image(xyz)
    print(f"cloud: {len(points)} points, {msg.data.nbytes / 1e6:.2f} MB PointCloud2; "
          f"BEV {img.shape[0]}x{img.shape[1]}, {int((img > 0).sum())} non-zero pixels; "
          f"{len(voxel_centres(xyz))} occupied 0.4 m voxels")
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"numpy {np.__version__}, single-threaded (elementwise numpy does not use threads); "
          f"{os.cpu_count()} CPUs, load average {load}; no torch involved")
    print(f"{'operation':<34}{'min ms':>9}{'median ms':>11}{'p95 ms':>9}")
    figures = [
        ("read_xyz(PointCloud2)", lambda: read_xyz(msg)),
        ("bev_image (0.4 m, 250x250)", lambda: bev_image(xyz)),
        ("bev_image (0.8 m, 125x125)", lambda: bev_image(xyz, resolution=0.8)),
        ("read_xyz + bev_image (0.4 m)", lambda: bev_image(read_xyz(msg))),
        ("voxel_centres (leaf 0.4 m)", lambda: voxel_centres(xyz, leaf=0.4)),
        ("voxel_centres (leaf 0.8 m)", lambda: voxel_centres(xyz, leaf=0.8)),
    ]
    for name, fn in figures:
        low, med, p95 = _timeit(fn, args.repeats)
        print(f"{name:<34}{low:>9.2f}{med:>11.2f}{p95:>9.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
