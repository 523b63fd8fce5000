"""Start-up: from the model loaded to the first verified pose, as the node does it. A benchmark: it
prints a table and asserts nothing.

    python bench/bench_startup.py                          # the shipped model, its map, the sample bag
    python bench/bench_startup.py --checkpoint runs/x/model.pt --bag bags/x --repeats 5

Each repeat builds a new Localizer on the loaded model, in the node's order (``load_localizer``: the
map file read, the registration's structures built, and beside them the model's warm-up when the
``warmup`` parameter is on), and feeds the bag's scans, read into memory beforehand, until a pose is verified.
The scans are given at once: the figure is the processing, not the sensor time the first tuple spans
(``tuple_spacing`` x 2, printed beside it). The median of the repeats is reported, with the CPU.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import sys
import time
from pathlib import Path

from node_report import machine

REPO = Path(__file__).resolve().parents[1]


def startup_once(model, params, frames) -> dict:
    """One start: the map, the warm-up and the scans up to the first verified pose (seconds)."""
    from bevdiffloc_core.localizer import POSE, load_localizer

    t0 = time.perf_counter()
    loc = load_localizer(params, model, warmup=params.warmup)
    t_loaded = time.perf_counter()
    if loc.verifier is None:
        raise SystemExit("bench_startup: the model has no map (map: none, or no model.map.npz beside "
                         "the checkpoint); the first verified pose needs one")
    built = loc.verifier.matcher.build_seconds
    warm, t_warm = loc.warmup_seconds, t_loaded
    for k, frame in enumerate(frames):
        r = loc.feed(frame)
        if r.kind == POSE and r.verified:
            t_end = time.perf_counter()
            return {"structures": built, "warmup": warm, "load": t_loaded - t0,
                    "scans": k + 1, "first_pose": t_end - t_warm, "total": t_end - t0,
                    "target_points": loc.verifier.matcher.target_points,
                    "map_points": len(loc.verifier.matcher.map)}
    raise SystemExit(f"bench_startup: no verified pose in the bag's {len(frames)} scans")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench_startup", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--map", default="", help="point map ('' = beside the checkpoint)")
    p.add_argument("--bag", type=Path, default=REPO / "bags" / "sample_test", help="scans to feed")
    p.add_argument("--scans", type=int, default=60, help="scans read from the bag (default 60)")
    p.add_argument("--repeats", type=int, default=3, help="starts measured (default 3)")
    args = p.parse_args(argv)

    from bevdiffloc_core.bags.reader import BagReader
    from bevdiffloc_core.localizer import load_estimator
    from bevdiffloc_core.params import LocalizerParams

    params = LocalizerParams(checkpoint=args.checkpoint, map=args.map, pipelined=True)
    with BagReader(args.bag) as reader:
        frames = []
        for f in reader:
            frames.append(f)
            if len(frames) >= args.scans:
                break
    t0 = time.perf_counter()
    model = load_estimator(params)
    model_s = time.perf_counter() - t0
    rows = []
    for i in range(args.repeats):
        gc.collect()
        rows.append(startup_once(model, params, frames))
        print(f"  start {i + 1}/{args.repeats}: first verified pose {rows[-1]['total']:.2f} s after the "
              "model was loaded", file=sys.stderr, flush=True)
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    print(f"bench_startup: {args.bag} ({len(frames)} scans in memory), model "
          f"{params.checkpoint or 'shipped'} loaded in {model_s:.2f} s (not counted); map "
          f"{med['map_points']:,.0f} points, registration target {med['target_points']:,.0f}; "
          f"median of {args.repeats} starts")
    print("\n".join(machine()))
    print("\n| part | seconds |\n|---|---:|")
    print(f"| registration structures built | {med['structures']:.2f} |")
    print(f"| model warm-up (parameter warmup), on a thread beside the two rows above | "
          f"({med['warmup']:.2f}) |")
    print(f"| load_localizer: the map file read and checked, the two rows above | {med['load']:.2f} |")
    print(f"| scans fed up to the first verified pose ({med['scans']:.0f}; the first tuple spans "
          f"{2 * params.tuple_spacing:.1f} s of sensor time) | {med['first_pose']:.2f} |")
    print(f"| **model loaded -> first verified pose** | **{med['total']:.2f}** |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
