"""Start-up: from the node's start, and from the model loaded, to the first verified pose, as the node
does it. A benchmark: it prints a table and asserts nothing.

    python bench/bench_startup.py                          # the shipped model, its map, the sample bag
    python bench/bench_startup.py --checkpoint runs/x/model.pt --bag bags/x --repeats 5
    python bench/bench_startup.py --map-process true false # one table for each

Each repeat starts as the node does (``load_localizer`` with no model): with ``map_process`` the map's
registration process starts first and builds the map while the model loads; then the map file is
read and checked, the registration's structures are waited for (or built, without ``map_process``)
with the model's warm-up beside them (parameter ``warmup``), and the bag's scans, read into memory
beforehand, are fed until a pose is verified. The model's load is timed apart (the checkpoint is in
the page cache after the first start).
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


def startup_once(params, frames) -> dict:
    """One start: the model, the map, the warm-up and the scans up to the first verified pose (seconds)."""
    from bevdiffloc_core.localizer import POSE, load_estimator, load_localizer
    from bevdiffloc_core.mapping.loader import start_map_process

    t_start = time.perf_counter()
    process = start_map_process(params)  # what load_localizer does first
    model = load_estimator(params)
    t0 = time.perf_counter()
    loc = load_localizer(params, model, warmup=params.warmup, process=process)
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
            out = {"model": t0 - t_start, "structures": built, "warmup": warm, "load": t_loaded - t0,
                   "scans": k + 1, "first_pose": t_end - t_warm, "total": t_end - t0,
                   "from_start": t_end - t_start, "target_points": loc.verifier.matcher.target_points,
                   "map_points": len(loc.verifier.matcher.map)}
            loc.close()
            return out
    raise SystemExit(f"bench_startup: no verified pose in the bag's {len(frames)} scans")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench_startup", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--map", default="", help="point map ('' = beside the checkpoint)")
    p.add_argument("--bag", type=Path, default=REPO / "bags" / "sample_test", help="scans to feed")
    p.add_argument("--scans", type=int, default=60, help="scans read from the bag (default 60)")
    p.add_argument("--repeats", type=int, default=3, help="starts measured (default 3)")
    p.add_argument("--map-process", nargs="+", choices=("true", "false"), default=["true"],
                   help="the map_process parameter(s): one table each (default true)")
    args = p.parse_args(argv)

    from bevdiffloc_core.bags.reader import BagReader
    from bevdiffloc_core.params import LocalizerParams

    with BagReader(args.bag) as reader:
        frames = []
        for f in reader:
            frames.append(f)
            if len(frames) >= args.scans:
                break
    print("\n".join(machine()))
    for mp in args.map_process:
        params = LocalizerParams(checkpoint=args.checkpoint, map=args.map, pipelined=True,
                                 map_process=mp == "true")
        rows = []
        for i in range(args.repeats):
            gc.collect()
            rows.append(startup_once(params, frames))
            print(f"  map_process {mp}, start {i + 1}/{args.repeats}: first verified pose "
                  f"{rows[-1]['total']:.2f} s after the model was loaded, {rows[-1]['from_start']:.2f} s "
                  "after the start", file=sys.stderr, flush=True)
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
        lo, hi = min(r["total"] for r in rows), max(r["total"] for r in rows)
        where = ("in the map's process, started before the model's load" if params.map_process
                 else "in this process, after the model's load")
        print(f"\nbench_startup: map_process {mp}; {args.bag} ({len(frames)} scans in memory), model "
              f"{params.checkpoint or 'shipped'}; map {med['map_points']:,.0f} points, registration target "
              f"{med['target_points']:,.0f}; median of {args.repeats} starts")
        print("\n| part | seconds |\n|---|---:|")
        print(f"| the model loaded (load_estimator) | {med['model']:.2f} |")
        print(f"| registration structures built ({where}) | {med['structures']:.2f} |")
        print(f"| model warm-up (parameter warmup), on a thread beside the map's build | "
              f"({med['warmup']:.2f}) |")
        print(f"| load_localizer after the model: the map read and checked, its build waited for "
              f"or done, the warm-up | {med['load']:.2f} |")
        print(f"| scans fed up to the first verified pose ({med['scans']:.0f}; the first tuple spans "
              f"{2 * params.tuple_spacing:.1f} s of sensor time) | {med['first_pose']:.2f} |")
        print(f"| **model loaded -> first verified pose** (range {lo:.2f}-{hi:.2f}) | "
              f"**{med['total']:.2f}** |")
        print(f"| start -> first verified pose | {med['from_start']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
