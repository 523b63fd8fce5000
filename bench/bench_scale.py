"""How the feature database's search and the point map scale: 1x, 4x, 16x and 64x the shipped sizes.
A benchmark: it prints Markdown tables and asserts nothing.

    python bench/bench_scale.py --queries data/synth/test_00 data/synth/test_01 data/synth/test_02
    python bench/bench_scale.py --queries ... --sizes 1 4 --map-sizes 1 4 --no-map

**Database rows.** The 1x database is the checkpoint's own (real encodings of the training drives).
A larger one adds copies of it, each entry **jittered within the spread of its place** (Gaussian noise
with the RMS distance of the place's entries from their mean; a place is a training frame: the frame,
its augmented encodings and the bank views anchored on it) and moved to a town of its own (its poses
offset by a multiple of the map's extent, its ids a new sequence), so every copy is a set of distinct
places. These rows are labelled "jittered". The queries are real scans of held-out drives (every
``--every``-th scan, at its 4 exact turns, as the node queries), coded by the checkpoint's encoder.

Each row: entries; the inverted file (``FeatureDatabase.use_index``, the same settings at every size:
cells of 512 entries, 8 cells read a query): its build time, the time of one scan's query (4 turns,
one thread: p50 and p95), the recall of the exact
24 nearest (entries, and places: the distinct training frames among them), its memory (the keys and the
index); the exact search's time per scan for comparison.

**Map rows.** The shipped map tiled 1x, 4x, 16x (copies side by side, each the town's area): the time
to build the registration's structures from the file's points (the node's start-up), the resident
memory they add, and a tracking step (a scan of the first query bag registered at its ground-truth
pose's neighbourhood, fine stage only, as tracking does).
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
from pathlib import Path

import numpy as np
from bench_memory import rss_mb
from node_report import machine

K = 24
MB = 1024 ** 2


def place_spread(keys, ids) -> np.ndarray:
    """Per entry: the RMS distance of its place's entries (same ids) from their mean key."""
    _, inverse, counts = np.unique(ids, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    k = keys.numpy().astype(np.float64)
    sums = np.zeros((len(counts), k.shape[1]))
    np.add.at(sums, inverse, k)
    means = sums / counts[:, None]
    d2 = ((k - means[inverse]) ** 2).sum(1)
    rms = np.sqrt(np.bincount(inverse, d2) / counts)
    return rms[inverse]


def scaled(db, factor: int, extent: float, rng):
    """The database with ``factor - 1`` jittered copies, each a town of its own (see the docstring)."""
    import torch
    import torch.nn.functional as F

    if factor == 1:
        return db
    spread = torch.as_tensor(place_spread(db.keys, db.ids) / math.sqrt(db.key_dim), dtype=torch.float32)
    keys, poses, ids = [db.keys], [db.poses], [db.ids]
    seqs = int(db.ids[:, 0].max()) + 1
    for c in range(1, factor):
        noise = torch.as_tensor(rng.standard_normal(db.keys.shape, dtype=np.float32))
        keys.append(F.normalize(db.keys + spread[:, None] * noise, dim=1))
        p = db.poses.copy()
        p[:, 0] += c * extent
        poses.append(p)
        i = db.ids.copy()
        i[:, 0] += c * seqs
        ids.append(i)
    return db.like(torch.cat(keys), np.concatenate(poses), np.concatenate(ids), np.tile(db.kinds, factor))


def grown(db, factor: int, extent: float, rng, real_dir: Path | None):
    """(the database of ``factor`` x ``db``'s entries, what its extra entries are): real encodings of a
    larger town's drives (``scale_database.py``) when ``real_dir`` holds enough, else jittered copies."""
    if factor == 1:
        return db, "the checkpoint's (real encodings)"
    if real_dir is not None:
        from scale_database import scale_entries

        try:
            extra, drives = scale_entries(db, real_dir, factor)
        except ValueError as exc:
            print(f"  {factor}x: {exc}; jittered copies instead", file=sys.stderr, flush=True)
        else:
            import torch

            both = db.like(torch.cat([db.keys, extra.keys]), np.concatenate([db.poses, extra.poses]),
                           np.concatenate([db.ids, extra.ids]), np.concatenate([db.kinds, extra.kinds]))
            return both, f"{factor}x (real encodings: + {drives} drives of a larger town)"
    return scaled(db, factor, extent, rng), f"{factor}x (jittered copies)"


def stored_as(bits: int) -> str:
    """How the checkpoint stores the keys, for the table's header."""
    return "int8" if bits == 8 else f"keys packed in {bits} bits"


def exact_topk(keys, q, k=K, chunk=256):
    import torch

    out = []
    for a in range(0, len(q), chunk):
        out.append((keys @ q[a:a + chunk].T).T.topk(k, dim=1)[1])
    return torch.cat(out).numpy()


def recall(found, truth, ids) -> tuple[float, float]:
    place = ids[:, 0].astype(np.int64) * (1 << 32) + ids[:, 1]
    e = np.mean([len(set(a) & set(b)) / len(b) for a, b in zip(found, truth, strict=True)])
    p = np.mean([len(set(place[a]) & set(place[b])) / len(set(place[b]))
                 for a, b in zip(found, truth, strict=True)])
    return float(e), float(p)


def database_rows(db, feats, sizes, extent, seed, exact_scans, threads=1, real_dir=None):

    rng = np.random.default_rng(seed)
    q = db.transform(feats)  # (S, 4, d) unit keys of the scans' turns
    flat = q.reshape(-1, q.shape[-1])
    rows = []
    for factor in sizes:
        big, what = grown(db, factor, extent, rng, real_dir)
        gc.collect()
        rss0 = rss_mb()
        t0 = time.perf_counter()
        big.use_index(threads=threads)
        build = time.perf_counter() - t0
        for s in range(min(5, len(q))):  # warm-up: the first searches fault the index's pages in
            big.query(feats[s], K)
        index_mb = rss_mb() - rss0
        times = []
        found = []
        for s in range(len(q)):
            t1 = time.perf_counter()
            _, idx = big.query(feats[s], K)
            times.append(time.perf_counter() - t1)
            found.append(idx.numpy())
        found = np.concatenate(found)
        truth = exact_topk(big.keys, flat)
        rec_e, rec_p = recall(found, truth, big.ids)
        big.use_index(0)
        ex = []
        for s in range(min(exact_scans, len(q))):
            t1 = time.perf_counter()
            big.query(feats[s], K)
            ex.append(time.perf_counter() - t1)
        rows.append({"factor": factor, "what": what, "entries": len(big), "build_s": build,
                     "p50_ms": 1e3 * float(np.median(times)), "p95_ms": 1e3 * float(np.percentile(times, 95)),
                     "recall": rec_e, "recall_places": rec_p,
                     "keys_mb": big.keys.numel() * 4 / MB, "index_mb": index_mb,
                     "stored_mb": big.nbytes() / 1e6, "exact_ms": 1e3 * float(np.median(ex))})
        print(f"  {factor}x: {len(big):,} entries, index built in {build:.1f} s, "
              f"p50 {rows[-1]['p50_ms']:.2f} ms, "
              f"recall {rec_e:.4f} / places {rec_p:.4f}", file=sys.stderr, flush=True)
        del big
        gc.collect()
    return rows


def map_rows(point_map, sizes, scan, pose, repeats=8):
    """Tiled copies of the map: start-up, memory and a tracking step (``pose``: the scan's T_map_sensor)."""
    from bevdiffloc_core.geometry import se3_from_pose2d
    from bevdiffloc_core.mapping.matcher import MapMatcher
    from bevdiffloc_core.mapping.pointmap import PointMap

    pts = point_map.points
    lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
    w = float((hi - lo).max()) + 50.0
    side = {1: 1, 4: 2, 16: 4, 64: 8}
    rows = []
    for factor in sizes:
        n = side[factor]
        tiles = [pts + np.array([i * w, j * w, 0.0], pts.dtype) for i in range(n) for j in range(n)]
        big = PointMap(points=np.concatenate(tiles), voxel=point_map.voxel,
                       poses=np.tile(point_map.poses, (factor, 1)), info=dict(point_map.info))
        del tiles
        gc.collect()
        rss0 = rss_mb()
        t0 = time.perf_counter()
        matcher = MapMatcher(big, threads=1)
        build = time.perf_counter() - t0
        matcher.wait_cells()  # sorted on a thread after the start-up: counted in memory, not in start-up
        mem = rss_mb() - rss0
        T = pose @ se3_from_pose2d(0.3, -0.2, 0.01, 0.0)  # where tracking's prediction would put it
        steps = []
        for _ in range(repeats):
            t1 = time.perf_counter()
            prepared = matcher.prepare(scan)
            matcher.register(prepared, T, coarse=False)
            steps.append(time.perf_counter() - t1)
        area = factor * float(np.prod(hi - lo)) / 1e6
        rows.append({"factor": factor, "points": len(big), "area_km2": area, "build_s": build, "mem_mb": mem,
                     "target": f"{matcher.target_points:,} at {matcher.target_voxel:.1f} m",
                     "mb_per_km2": mem / area, "step_ms": 1e3 * float(np.median(steps[2:]))})  # 2 warm-ups
        print(f"  map {factor}x: {len(big):,} points, built in {build:.1f} s, {mem:.0f} MiB", file=sys.stderr,
              flush=True)
        del matcher, big
        gc.collect()
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench_scale", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--map", default="", help="point map ('' = beside the checkpoint)")
    p.add_argument("--queries", nargs="+", type=Path, required=True, help="held-out bags whose scans query")
    p.add_argument("--every", type=int, default=10, help="every N-th scan of the query bags (default 10)")
    p.add_argument("--sizes", nargs="+", type=int, default=[1, 4, 16, 64],
                   help="database sizes (x the checkpoint's), measured in this order")
    p.add_argument("--map-sizes", nargs="+", type=int, default=[1, 4, 16], choices=[1, 4, 16, 64],
                   help="map areas (x shipped)")
    p.add_argument("--no-map", action="store_true", help="database rows only")
    p.add_argument("--exact-scans", type=int, default=20,
                   help="scans timed with the exact search (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--real-dir", type=Path, default=None,
                   help="drives encoded by scale_database.py: the 4x and 16x rows from their real encodings "
                   "(the sizes they cannot fill: jittered copies)")
    p.add_argument("--build-threads", type=int, default=1,
                   help="threads that build each index (default 1, as the node; queries use one)")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint
    from bevdiffloc_core.mapping.pointmap import PointMap, map_path_for
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tools.lookup_ablation import encode_scans

    ckpt = Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT
    model, _ = load_checkpoint(ckpt)
    db = model.database
    point_map = PointMap.load(args.map or map_path_for(ckpt))
    lo, hi = point_map.points[:, :2].min(0), point_map.points[:, :2].max(0)
    extent = float((hi - lo).max()) + 50.0
    feats, gts, _ = encode_scans(model, args.queries, args.every)
    print("\n".join(machine()))
    print(f"checkpoint {ckpt}: {db}; queries: {len(gts)} scans of {', '.join(b.name for b in args.queries)} "
          f"(every {args.every}th) at 4 turns; k = {K}\n")
    rows = database_rows(db, feats, args.sizes, extent, args.seed, args.exact_scans, args.build_threads,
                          args.real_dir)
    base = next((r["p50_ms"] for r in rows if r["factor"] == 1), rows[0]["p50_ms"])
    print("| database | entries | index build | query p50 / p95 (a scan, 4 turns) | vs 1x | "
          "recall@24 entries / "
          f"places | keys + index in memory | stored ({stored_as(db.key_bits)}) | exact search, a scan |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in sorted(rows, key=lambda r: r["factor"]):
        print(f"| {r['what']} | {r['entries']:,} | {r['build_s']:.1f} s | "
              f"{r['p50_ms']:.2f} / {r['p95_ms']:.2f} ms | "
              f"{r['p50_ms'] / base:.2f}x | {r['recall']:.4f} / {r['recall_places']:.4f} | "
              f"{r['keys_mb'] + r['index_mb']:.0f} MiB | {r['stored_mb']:.1f} MB | {r['exact_ms']:.1f} ms |")
    if not args.no_map:
        from bevdiffloc_core.bags import BagReader

        with BagReader(args.queries[0]) as reader:
            frame = next(f for f in reader if f.pose is not None and len(f.points))
        mrows = map_rows(point_map, args.map_sizes, frame.points[:, :3], np.asarray(frame.pose, np.float64))
        print("\n| map | points | registration target | area | start-up (structures built) | memory | "
              "per km² | tracking step (fine registration, p50) |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        for r in mrows:
            what = "the shipped map" if r["factor"] == 1 else f"{r['factor']}x (tiled copies)"
            print(f"| {what} | {r['points']:,} | {r['target']} | {r['area_km2']:.2f} km² | "
                  f"{r['build_s']:.1f} s | "
                  f"{r['mem_mb']:.0f} MiB | {r['mb_per_km2']:.0f} MiB | {r['step_ms']:.1f} ms |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
