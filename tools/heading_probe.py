"""Why a global step missed: is its scan's place in the feature database, at its heading, and does
the scan turned between its 90° turns find it?

Reads the per-frame rows of ``tools.map_eval --mode global --csv`` and, for each scan that is not
right (2 m / 5°) and every ``--sample``-th right one, prints:

* the distance from the truth to the nearest database entry and to the nearest training frame;
* the least heading difference between the truth and the entries within ``--radius`` m (every
  entry's yaw, its 90° turns not counted): how far the scan's heading lies from every training view
  of its place;
* for each angle of ``--angles``: how many of the database's ``--k`` nearest entries of each exact
  90° turn of the scan turned by that angle (``Estimator.headed_hypotheses``; 0 = the scan as it is,
  ``Estimator.code_batch``) lie within ``--radius`` m and 15° of the truth.

From the repository root::

    python -m tools.map_eval data/synth_val/test_* --mode global --global-every 10 \\
        --set heading_retry_deg=0 --csv out/global_val.csv
    python -m tools.heading_probe data/synth_val/test_* --csv out/global_val.csv
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np

from bevdiffloc_core.geometry import wrap_angle

__all__ = ["main", "near_counts"]


def near_counts(poses: np.ndarray, gt: np.ndarray, radius: float, yaw_deg: float = 15.0) -> int:
    """How many of ``poses`` (K, 3) lie within ``radius`` m and ``yaw_deg`` of ``gt`` (3,)."""
    d = np.hypot(poses[:, 0] - gt[0], poses[:, 1] - gt[1])
    yaw = np.abs(wrap_angle(poses[:, 2] - gt[2]))
    return int(np.count_nonzero((d < radius) & (yaw < math.radians(yaw_deg))))


#: the columns of tools.map_eval's per-frame rows that the probe reads
COLUMNS = ("bag", "index", "e_x", "e_y", "e_yaw")


def _rows(path: Path) -> list[dict]:
    """The rows of ``path``; ValueError naming the file and the fix when it is not map_eval's CSV."""
    fix = "write it with python -m tools.map_eval BAGS --mode global --csv FILE"
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in COLUMNS if c not in (reader.fieldnames or ())]
            if missing:
                raise ValueError(f"{path} has no column {', '.join(missing)}: {fix}")
            return list(reader)
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read {path} ({exc}): {fix}") from exc


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="heading_probe", description=__doc__.split("\n")[0])
    p.add_argument("bags", nargs="+", type=Path)
    p.add_argument("--csv", type=Path, required=True, help="map_eval --mode global --csv rows of these bags")
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--angles", default="0,15,-15,30,-30,45,-45", help="degrees, comma-separated")
    p.add_argument("--k", type=int, default=24, help="database entries per turn")
    p.add_argument("--radius", type=float, default=3.0, help="metres")
    p.add_argument("--sample", type=int, default=20, help="every N-th right scan too (0 = none)")
    args = p.parse_args(argv)
    try:
        rows = _rows(args.csv)
    except ValueError as exc:
        print(f"heading_probe: {exc}", file=sys.stderr)
        return 2
    from scipy.spatial import cKDTree

    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.geometry import pose2d_of
    from bevdiffloc_core.localizer import load_estimator
    from bevdiffloc_core.params import LocalizerParams

    angles = [float(a) for a in args.angles.split(",") if a.strip()]
    params = LocalizerParams(checkpoint=args.checkpoint, pipelined=False, threads=1)
    params.validate()
    est = load_estimator(params)
    if est.database is None:
        print("heading_probe: the checkpoint has no feature database", file=sys.stderr)
        return 2
    est.keep_neighbours(args.k)
    db = est.database
    entries = cKDTree(db.poses[:, :2])
    frames = db.poses[db.kinds == 0]
    frame_tree = cKDTree(frames[:, :2]) if len(frames) else None
    want: dict[str, dict[int, bool]] = {}
    right_seen = 0
    for r in rows:
        ok = math.hypot(float(r["e_x"]), float(r["e_y"])) < 2.0 and abs(math.degrees(float(r["e_yaw"]))) < 5.0
        if ok:
            right_seen += 1
            if not args.sample or right_seen % args.sample:
                continue
        want.setdefault(r["bag"], {})[int(r["index"])] = ok
    print(f"checkpoint {est.name}; {len(db)} entries; {args.k} a turn; within {args.radius:g} m and 15°")
    print("| bag | scan | global step | nearest entry | nearest training frame | least heading difference "
          "within the radius | " + " | ".join(f"turned {a:+g}°" for a in angles) + " |")
    print("|---|---:|---|---:|---:|---:|" + "---:|" * len(angles))
    for bag in args.bags:
        picks = want.get(bag.name, {})
        if not picks:
            continue
        with BagReader(bag) as reader:
            for frame in reader:
                if frame.index not in picks or frame.pose is None:
                    continue
                gt = pose2d_of(np.asarray(frame.pose, dtype=np.float64))  # the cloud's frame in the map
                pts = np.asarray(frame.points, np.float32)
                counts = []
                for a in angles:
                    if a == 0:
                        code = est.code_batch([pts])[0]
                        poses = db.turn_poses(code.turn_idx[:, :args.k]).reshape(-1, 3)
                    else:
                        poses = est.headed_hypotheses(pts, (a,), args.k)
                    counts.append(near_counts(poses, gt, args.radius))
                d_entry = entries.query(gt[:2])[0]
                d_frame = frame_tree.query(gt[:2])[0] if frame_tree is not None else float("nan")
                close = entries.query_ball_point(gt[:2], args.radius)
                least = (f"{np.degrees(np.min(np.abs(wrap_angle(db.poses[close, 2] - gt[2])))):.0f}°" if close
                         else "none")
                print(f"| {bag.name} | {frame.index} | {'right' if picks[frame.index] else 'missed'} | "
                      f"{d_entry:.1f} m | {d_frame:.1f} m | {least} | " + " | ".join(str(c) for c in counts)
                      + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
