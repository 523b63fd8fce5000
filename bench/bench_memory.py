"""Where the localizer's memory goes: resident memory (RSS) after each part the node loads, with the
sizes of the big arrays it holds. A benchmark: it prints a table and asserts nothing.

    python bench/bench_memory.py                      # the shipped model and its map
    python bench/bench_memory.py --checkpoint runs/x/model.pt --map runs/x/model.map.npz

The parts, in the node's order: Python with torch and rclpy imported; the checkpoint (the network and
its feature database); the Estimator (the inference copy of the network, the database's coarse keys);
the point map file; the map's search structures (small_gicp's cloud with covariances, its KdTree and
Gaussian voxel map, pykdtree's KdTree for the inlier test); one warm-up pass of the model. With
``map_process`` (the node's default) the search structures live in the map's registration process,
whose resident memory is a row of its own and part of the total. RSS is read from /proc/PID/status
(Linux); the array sizes are counted from the objects themselves.
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import sys
from pathlib import Path

from node_report import machine

MB = 1024 ** 2


def rss_mb(pid: int | str = "self") -> float:
    """Resident set size of this process (or of ``pid``), MiB (``VmRSS``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status (this benchmark reads Linux's)")


def tensor_mb(*tensors) -> float:
    return sum(t.numel() * t.element_size() for t in tensors if t is not None) / MB


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench_memory", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--map", default="", help="point map ('' = beside the checkpoint)")
    p.add_argument("--map-process", choices=("true", "false"), default="true",
                   help="the map_process parameter (default true, as the node)")
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    rows: list[tuple[str, float, str]] = []
    last = 0.0  # the first row is the interpreter itself

    def step(name: str, detail: str = "") -> None:
        nonlocal last
        gc.collect()
        now = rss_mb()
        rows.append((name, now - last, detail))
        last = now

    step("Python interpreter")
    import numpy as np
    import rclpy  # noqa: F401  (the node holds it)
    import torch

    torch.set_num_threads(1)
    step("torch, numpy, rclpy imported")
    from bevdiffloc_core.checkpoint import load_checkpoint
    from bevdiffloc_core.params import LocalizerParams, checkpoint_path

    params = LocalizerParams(checkpoint=args.checkpoint, map=args.map, threads=1,
                             map_process=args.map_process == "true")
    path = checkpoint_path(params.checkpoint)
    model, meta = load_checkpoint(path)
    weights = sum(t.numel() * t.element_size() for t in model.state_dict().values()) / MB
    db = model.database
    db_detail = f"network weights {weights:.1f} MiB"
    if db is not None:
        db_detail += (f"; database {len(db):,} entries: keys {tensor_mb(db.keys):.1f} MiB ({db.keys.dtype}) "
                      f"and as stored {tensor_mb(db._q8):.1f} MiB (int8), "
                      f"poses {db.poses.nbytes / MB:.1f} MiB, ids {db.ids.nbytes / MB:.1f} MiB")
    step(f"checkpoint {path.name} ({path.stat().st_size / MB:.1f} MiB on disk)", db_detail)
    from bevdiffloc_core.estimator import Estimator

    est = Estimator(model, meta, threads=1, query_turns=params.query_turns,
                    database_search=params.database_search)
    est.drop_loaded_model()  # as load_estimator does: inference reads the copy
    del model
    coarse = est.database._coarse if est.database is not None else None
    held = ("" if est.database is None or est.database._keys is not None
            else "; float32 keys let go (int8 held)") + "; the loaded weights let go"
    step("Estimator (inference copy, coarse search keys)",
         (f"coarse keys {tensor_mb(coarse[2]):.1f} MiB" if coarse else "") + held)
    from bevdiffloc_core.mapping.loader import map_file
    from bevdiffloc_core.mapping.matcher import MapMatcher
    from bevdiffloc_core.mapping.pointmap import PointMap

    remote, mpath = None, map_file(params)
    if mpath is not None and mpath.is_file():
        point_map = PointMap.load(mpath)
        step(f"point map {mpath.name} ({mpath.stat().st_size / MB:.1f} MiB on disk)",
             f"{len(point_map):,} points, {point_map.points.nbytes / MB:.1f} MiB")
        what = ("small_gicp target + covariances, KdTree, voxel map; pykdtree KdTree and occupied cells")
        if params.map_process:
            from bevdiffloc_core.mapping.matcher import MatcherConfig
            from bevdiffloc_core.mapping.remote import RemoteVerifier
            from bevdiffloc_core.mapping.verifier import VerifierConfig

            remote = RemoteVerifier(mpath, point_map, MatcherConfig(), VerifierConfig())
            remote.wait_ready()
            remote.matcher.wait_cells()
            n = remote.matcher.target_points
            step(f"map search structures: in the map's process ({what}; its row below)",
                 f"target {n:,} points at {remote.matcher.target_voxel:.1f} m, built there in "
                 f"{remote.matcher.build_seconds:.1f} s")
        else:
            matcher = MapMatcher(point_map)
            matcher.wait_cells()
            n = matcher.target_points
            step(f"map search structures ({what})",
                 f"target {n:,} points at {matcher.target_voxel:.1f} m: points + covariances alone "
                 f"{n * (4 + 16) * 8 / MB:.0f} MiB (float64); built in {matcher.build_seconds:.1f} s")
    from bevdiffloc_core.localizer import Localizer, release_free_heap

    release_free_heap()  # as load_localizer does once the node's parts are built
    step("start-up's freed heap given back (malloc_trim)")
    loc = Localizer(est, params)  # the model half (the map above stays held, as in the node)
    secs = loc.warmup(repeats=1)  # as the node: one pass
    step("warm-up (one model pass, its activations)", f"{secs:.2f} s")
    print(f"bench_memory: Python {platform.python_version()}, torch {torch.__version__}, numpy "
          f"{np.__version__}; " + "; ".join(machine()) + "\n")
    print("| part | RSS added (MiB) | what it holds |\n|---|---:|---|")
    for name, mb, detail in rows:
        print(f"| {name} | {mb:.0f} | {detail} |")
    total = last
    if remote is not None:
        child = rss_mb(remote.pid)
        total += child
        print(f"| the node's process | {last:.0f} | |")
        print(f"| the map's registration process (Python, numpy, scipy, pykdtree, small_gicp, the map and "
              f"its search structures) | {child:.0f} | process {remote.pid} |")
        remote.close()
    print(f"| **total resident** | **{total:.0f}** | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
