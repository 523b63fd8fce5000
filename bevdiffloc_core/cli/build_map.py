"""build_map: the point map a model's poses are verified against, from its training bags.

Every scan of the bags (``--every`` N: every N-th) is moved into the map frame by its ground truth
and voxelised (``--voxel`` m); voxels hit by fewer than ``--min-hits`` scans (cars driving by) are
left out. Writes ``OUT.map.npz`` (points, the training poses, the map frame's metadata) and prints
its size, point count and build time. By default the map is then calibrated on its own training
scans (``--calibrate``): the verification threshold and the registration covariance's scales the
localizer uses with this map (``verify_ratio: 0.0``, the default, reads them from the map).
Give the map to the localizer with ``map:=OUT.map.npz``, or
name it ``MODEL.map.npz`` beside ``MODEL.pt`` so that ``map: ""`` finds it; ``--checkpoint`` checks
that the map is in that model's map frame.

Examples:
  build_map data/synth/train_00 data/synth/train_01 data/synth/train_02 data/synth/train_03 \\
      --out bevdiffloc_core/models/bevdiffloc_small_synth \\
      --checkpoint bevdiffloc_core/models/bevdiffloc_small_synth.pt
  build_map bags/oxford/2019-01-11-14-02-26 bags/oxford/2019-01-14-12-05-52 --out maps/oxford

Exit codes: 0 done, 2 bad arguments, unreadable bags, a bag without ground truth, bags of different
map frames, or a map that does not belong to ``--checkpoint``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="build_map", description="Build the point map that poses are verified "
                                "against from bags with ground truth (a model's training drives).")
    p.add_argument("bags", nargs="+", type=Path, help="bags with ground truth, all in one map frame")
    p.add_argument("--out", required=True, type=Path, help="output file (.map.npz is appended)")
    p.add_argument("--voxel", type=float, default=0.4, help="map voxel size in metres (default 0.4)")
    p.add_argument("--every", type=int, default=1, help="use every N-th scan (default 1)")
    p.add_argument("--min-hits", type=int, default=None,
                   help="least number of scans that hit a voxel for it to stay (1 keeps all; default: from "
                        "the scans' spacing, 3 for scans up to 1 m apart, 2 up to 2 m, else 1)")
    p.add_argument("--calibrate", type=int, default=100, metavar="N",
                   help="measure the verification threshold and registration covariance on up to N "
                        "training scans, each left out of the map (default 100; 0 = none: the localizer "
                        "then uses its built-in 0.9)")
    p.add_argument("--seed", type=int, default=0, help="seed of the calibration's random starts")
    p.add_argument("--max-range", type=float, default=60.0,
                   help="points farther from the sensor are left out (m)")
    p.add_argument("--points-topic", default=None, help="PointCloud2 topic (default: auto-detect)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="check the map against this model's map frame")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from bevdiffloc_core.bags import BagError
    from bevdiffloc_core.mapping import MapError
    from bevdiffloc_core.mapping.build import build_map

    try:
        point_map = build_map(args.bags, voxel=args.voxel, every=args.every, min_hits=args.min_hits,
                              max_range=args.max_range, points_topic=args.points_topic,
                              progress=not args.no_progress, calibrate=args.calibrate, seed=args.seed)
        if args.checkpoint is not None:
            from bevdiffloc_core.checkpoint import CheckpointError, load_checkpoint

            try:
                _, meta = load_checkpoint(args.checkpoint)
            except CheckpointError as exc:
                print(f"build_map: {exc}", file=sys.stderr)
                return 2
            point_map.check_against(meta.get("map_info"), f"checkpoint {args.checkpoint}")
        path = point_map.save(args.out)
    except (MapError, BagError) as exc:
        print(f"build_map: {exc}", file=sys.stderr)
        return 2
    info = point_map.info
    print(f"map {path}: {len(point_map):,} points at {point_map.voxel:g} m from {info['scans']} scans of "
          f"{', '.join(info['sources'])} ({info['voxels_seen']:,} voxels seen, those hit by fewer than "
          f"{info['min_hits']} scans left out); {path.stat().st_size / 1e6:.1f} MB; "
          f"built in {info['seconds']:.1f} s")
    from bevdiffloc_core.mapping.matcher import TRACKING_POINTS

    cal = info.get("calibration")
    if cal:
        r, w, nan = cal["right"], cal["wrong"], float("nan")
        print(f"calibration on {cal['scans']} training scans, each left out of the map "
              f"({cal['seconds']:.0f} s): right registrations' inlier ratio p5 {r.get('p5', nan):.3f} / "
              f"median {r.get('p50', nan):.3f} (n = {r['n']}), wrong candidates' max "
              f"{w.get('max', nan):.3f} (n = {w['n']}) -> verify_ratio {cal['verify_ratio']:.3f} "
              f"({100 * cal['right_verified']:.1f} % of the right ones pass); registration covariance "
              f"scale {cal.get('registration_covariance_scale', 'not fitted (too few right registrations)')}")
        semi = cal.get("tracking_semi_major_m", {})
        tp = cal.get("tracking_points", 0)
        print(f"tracking registers {f'{tp} of the scan voxels' if tp else 'every scan voxel'} (tracking "
              f"covariance's median 95 % semi-major: {semi.get(str(TRACKING_POINTS))} m on "
              f"{TRACKING_POINTS} voxels, {semi.get('0')} m on every one)")
        if r["n"] and cal["right_verified"] < 0.8:
            print(f"build_map: warning: only {100 * cal['right_verified']:.0f} % of the right registrations "
                  "reach the calibrated threshold: the map separates right from wrong poses poorly here "
                  "(too few or too far apart training scans, or poses that disagree); add scans of the area",
                  file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
