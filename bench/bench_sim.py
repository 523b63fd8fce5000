"""Benchmark: simulated HDL-32E scans per second in the synthetic town (one process, one core).

Builds the default town and protocol, then times ``SequenceSimulator.scan`` on frames spread
through ``test_00`` (ray casting only, then ray casting + voxel centres + PointCloud2 encoding).
Prints scans/s (from the median, the minimum and the 95th percentile of the per-scan time), points
per scan, voxel centres per scan and BEV occupancy of the raw and the voxelised cloud (equal: the
voxel centres are lossless for the BEV), next to the HDL-32E datasheet's ~695,000 points/s in
single-return mode, i.e. ~69,500 points per 10 Hz sweep at 2,170 azimuths: the simulated sensor
fires 1,800 azimuths, so 57,600 beams, less the sky and dropouts.

Run: ``python bench/bench_sim.py [--scans 60]`` (about 10 s on an idle core).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from bevdiffloc_core.bev import voxel_centres
from bevdiffloc_core.pointcloud import make_pointcloud2
from bevdiffloc_core.sim import BenchmarkConfig, SequenceSimulator, make_protocol
from bevdiffloc_core.sim.benchmark import bev_occupancy


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the figures."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scans", type=int, default=60, help="scans to time (default 60)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    cfg = BenchmarkConfig(seed=args.seed)
    t0 = time.perf_counter()
    town, seqs = make_protocol(cfg)
    seq = next(s for s in seqs if s.split == "test")
    sim = SequenceSimulator(town, seq, cfg)
    print(f"town + protocol + day: {time.perf_counter() - t0:.2f} s; {len(town.boxes)} static boxes, "
          f"{len(sim.day.boxes)} boxes with parked cars, {len(sim.day.cylinders)} cylinders, "
          f"{len(sim.day.ellipsoids)} crowns, {len(sim.day.tracks)} moving vehicles")
    frames = np.linspace(0, len(seq.drive) - 1, args.scans).astype(int)
    t_scan, t_all, n_pts, n_vox, occ_raw, occ_vox = [], [], [], [], [], []
    for k in frames:
        t = time.perf_counter()
        sc = sim.scan(int(k))
        t_scan.append(time.perf_counter() - t)
        vox = voxel_centres(sc.points)
        make_pointcloud2(vox)
        t_all.append(time.perf_counter() - t)
        n_pts.append(len(sc.points))
        n_vox.append(len(vox))
        occ_raw.append(bev_occupancy(sc.points))
        occ_vox.append(bev_occupancy(vox))
    for name, ts in (("ray casting", t_scan), ("ray casting + voxel centres + PointCloud2", t_all)):
        ts = np.asarray(ts)
        print(f"{name}: {1 / np.median(ts):.1f} scans/s at the median ({np.median(ts) * 1e3:.1f} ms), "
              f"{1 / ts.min():.1f} at the minimum ({ts.min() * 1e3:.1f} ms), "
              f"p95 {np.percentile(ts, 95) * 1e3:.1f} ms")
    print(f"points per scan: mean {np.mean(n_pts):.0f} (min {min(n_pts)}, max {max(n_pts)}); "
          f"HDL-32E datasheet: ~69,500 per 10 Hz sweep (single return)")
    print(f"voxel centres per scan: mean {np.mean(n_vox):.0f} "
          f"({np.mean(n_vox) * 16 / 1e3:.0f} kB as PointCloud2)")
    print(f"BEV occupied pixels (of 62,500): raw {np.mean(occ_raw):.0f}, "
          f"voxel centres {np.mean(occ_vox):.0f}")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average (1 min): {load:.2f} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
