"""make_benchmark: generate the synthetic benchmark (town + simulated HDL-32E drives) as bags.

Writes one rosbag2 bag per sequence (``train_00`` … ``test_02`` by default) under ``--out``, in the
project's bag layout (``/points`` in frame ``velodyne``, ``/ground_truth`` in frame ``map``), and
``benchmark.json`` with the protocol and per-sequence statistics. Resumable: a sequence whose bag
is complete is skipped (bags are written under a temporary name and renamed when complete).

``--sample-only`` writes only the sample bag: ``--sample-frames`` consecutive frames of ``test_00``
(exactly those frames of the full sequence, chosen to contain an opposite-direction stretch).

Examples:
  make_benchmark --out data/synth
  make_benchmark --sample-only --out bags/

Exit codes: 0 done, 2 bad arguments or an output that cannot be written.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

__all__ = ["main", "build_parser", "sample_window"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(
        prog="make_benchmark",
        description="Generate the synthetic BEVDiffLoc benchmark: a procedural town, a simulated "
        "Velodyne HDL-32E and training/test drives, written as rosbag2 bags.",
    )
    p.add_argument("--out", required=True, type=Path, help="output directory (one bag per sequence)")
    p.add_argument("--seed", type=int, default=0, help="town and protocol seed (default 0)")
    p.add_argument("--n-train", type=int, default=4, help="training sequences (default 4)")
    p.add_argument("--n-test", type=int, default=3, help="test sequences (default 3)")
    p.add_argument("--length", type=float, default=1000.0, help="metres per sequence (default 1000)")
    p.add_argument("--town-size", type=float, default=500.0, help="town side in metres (default 500)")
    p.add_argument("--vehicles", type=int, default=16, help="moving vehicles per sequence (default 16)")
    p.add_argument("--min-opposite", type=float, default=0.25,
                   help="least share of test frames on stretches driven opposite to training (default 0.25)")
    p.add_argument("--max-frames", type=int, default=None, help="cut every sequence to N frames (tests)")
    p.add_argument("--storage", choices=("voxel", "raw"), default="voxel",
                   help="clouds as 0.4 m voxel centres (lossless for the BEV, default) or raw returns")
    p.add_argument("--leaf", type=float, default=0.4, help="voxel leaf in metres (default 0.4)")
    p.add_argument("--half-size", type=float, default=50.0,
                   help="voxel crop half size in metres (default 50)")
    p.add_argument("--bag-storage", choices=("mcap", "sqlite3"), default="mcap", help="rosbag2 storage")
    p.add_argument("--only", default=None, help="comma-separated sequence names to write (default all)")
    p.add_argument("--force", action="store_true", help="rewrite bags that exist already")
    p.add_argument("--sample-only", action="store_true", help="write only the sample bag of test_00")
    p.add_argument("--sample-frames", type=int, default=150, help="frames in the sample bag (default 150)")
    p.add_argument("--sample-name", default="sample_test", help="sample bag name (default sample_test)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def sample_window(opposite: np.ndarray, n: int) -> int:
    """First frame of the n-frame window with the most even mix of opposite/same-direction frames
    (ties: earliest)."""
    if len(opposite) <= n:
        return 0
    c = np.concatenate([[0], np.cumsum(opposite.astype(np.int64))])
    opp = c[n:] - c[:-n]
    return int(np.argmax(np.minimum(opp, n - opp)))


def _config(args):
    from bevdiffloc_core.sim import BenchmarkConfig, TownConfig

    return BenchmarkConfig(
        seed=args.seed, town=TownConfig(size=args.town_size, seed=args.seed), n_train=args.n_train,
        n_test=args.n_test, length_m=args.length, n_vehicles=args.vehicles, min_opposite=args.min_opposite,
        max_frames=args.max_frames)


def _clean_partials(out: Path, name: str) -> None:
    for p in out.glob(f".{name}.partial-*"):
        shutil.rmtree(p, ignore_errors=True)


def _complete(bag: Path) -> bool:
    return (bag / "metadata.yaml").is_file()


def _print_stats(st: dict) -> None:
    print(f"{st['name']}: {st['frames']} frames, {st['length_m']:.0f} m, "
          f"opposite {st['opposite_fraction']:.0%}, "
          f"{st['points_per_scan_raw']:.0f} points/scan raw -> {st['points_per_scan_stored']:.0f} stored, "
          f"BEV occupied px raw {st['bev_occupied_px_raw']:.0f} / stored {st['bev_occupied_px_stored']:.0f}, "
          f"{st['sim_scans_per_s']:.1f} scans/s simulated, {st['total_scans_per_s']:.1f} scans/s written, "
          f"{st['bag_bytes'] / 1e6:.0f} MB", flush=True)


def main(argv: list[str] | None = None) -> int:
    """Run the tool; returns 0 on success, 2 on bad input (message on stderr)."""
    args = build_parser().parse_args(argv)
    from bevdiffloc_core.bags import BagError
    from bevdiffloc_core.sim import make_protocol, write_sequence
    from bevdiffloc_core.sim.benchmark import write_manifest

    try:
        cfg = _config(args)
        if args.sample_only and args.n_test < 1:
            raise ValueError("--sample-only needs at least one test sequence (--n-test >= 1)")
        t0 = time.perf_counter()
        town, seqs = make_protocol(cfg)
        print(f"town: {len(town.graph.edges)} street segments, {len(town.boxes)} boxes, "
              f"{len(town.cylinders)} cylinders, {len(town.trees)} trees, {len(town.parking)} parking slots; "
              f"protocol in {time.perf_counter() - t0:.1f} s", flush=True)
        args.out.mkdir(parents=True, exist_ok=True)
        kw = dict(storage=args.storage, leaf=args.leaf, half_size=args.half_size,
                  bag_storage=args.bag_storage, progress=not args.no_progress)
        if args.sample_only:
            seq = next(s for s in seqs if s.split == "test")
            k0 = sample_window(seq.opposite, args.sample_frames)
            frames = range(k0, min(k0 + args.sample_frames, len(seq.drive)))
            bag = args.out / args.sample_name
            _clean_partials(args.out, args.sample_name)
            if bag.exists():
                if not args.force:
                    raise ValueError(f"{bag} exists already; pass --force to regenerate it")
                shutil.rmtree(bag)
            st = write_sequence(town, seq, cfg, bag, frames=frames, extra_info={
                "sample_of": seq.name, "first_frame": k0, "frames_in_sequence": len(seq.drive)}, **kw)
            _print_stats(st)
            return 0
        wanted = None if args.only is None else set(args.only.split(","))
        manifest_path = args.out / "benchmark.json"
        old = {}
        if manifest_path.is_file():
            old = {s["name"]: s for s in json.loads(manifest_path.read_text()).get("sequences", [])}
        stats = []
        for seq in seqs:
            bag = args.out / seq.name
            if wanted is not None and seq.name not in wanted:
                if seq.name in old:
                    stats.append(old[seq.name])
                continue
            _clean_partials(args.out, seq.name)
            if _complete(bag) and not args.force:
                print(f"{seq.name}: complete bag exists, skipped", flush=True)
                stats.append(old.get(seq.name, {"name": seq.name, "split": seq.split,
                                                "frames": len(seq.drive), "bag": str(bag)}))
                continue
            if bag.exists():
                shutil.rmtree(bag)
            st = write_sequence(town, seq, replace(cfg), bag, **kw)
            _print_stats(st)
            stats.append(st)
            write_manifest(manifest_path, cfg, stats)
        write_manifest(manifest_path, cfg, stats)
        print(f"benchmark written to {args.out} in {time.perf_counter() - t0:.0f} s", flush=True)
        return 0
    except (ValueError, BagError, OSError) as exc:
        print(f"make_benchmark: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
