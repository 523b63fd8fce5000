"""The lookup's SR with the feature database thinned by pose cell and its keys projected, one variant
at a time (the choice behind ``compact_checkpoint``'s defaults, docs/results/bench/compact.md).

Every ``--every``-th scan of the bags is coded once at its 4 exact turns; each variant is the
checkpoint's database through ``FeatureDatabase.thinned(cell, yaw)`` and ``projected(dims)``, stored
and read back (int8 keys, as a checkpoint holds them), scored by
its lookup (the consensus of the 8 best over the turns). Prints a Markdown table. Run it on
validation drives only::

    python -m tools.compact_sweep data/synth_val/test_* --every 2 --variant 0:10:0 --variant 1.75:10:128
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

__all__ = ["main"]


def _variant(text: str) -> tuple[float, float, int]:
    cell, yaw, dims = text.split(":")
    return float(cell), float(yaw), int(dims)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="compact_sweep", description=__doc__.split("\n")[0])
    p.add_argument("bags", nargs="+", type=Path, help="validation bags")
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--every", type=int, default=2, help="every N-th scan (default 2)")
    p.add_argument("--variant", action="append", type=_variant, required=True, metavar="CELL:YAW:DIMS",
                   help="cell metres : yaw degrees : axes (0 = keep); repeatable")
    args = p.parse_args(argv)
    from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint
    from bevdiffloc_core.database import FeatureDatabase
    from tools.lookup_ablation import encode_scans, score

    torch.set_num_threads(1)
    model, _ = load_checkpoint(Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT)
    full = model.database
    feats, gts, _ = encode_scans(model, args.bags, args.every)
    print(f"{len(gts)} scans of {', '.join(b.name for b in args.bags)} (every {args.every}th); {full}")
    print("| cell | axes | entries | keys (int8) | lookup SR | median e_t |\n|---|---:|---:|---:|---:|---:|")
    for cell, yaw, dims in args.variant:
        db = FeatureDatabase.from_state(full.thinned(cell, yaw).projected(dims).state())  # as stored: int8
        pred, _ = db.lookup(feats)
        s = score(pred, gts)
        where = f"{cell:g} m x {yaw:g}°" if cell else "none"
        print(f"| {where} | {db.key_dim} | {len(db):,} | {len(db) * db.key_dim / 1e6:.1f} MB | "
              f"{s['sr']:.1f} % | {s['median']:.2f} m |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
