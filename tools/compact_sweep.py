"""The lookup's SR with the feature database thinned by pose cell and its keys projected, one variant
at a time (the choice behind ``compact_checkpoint``'s defaults, docs/results/bench/compact.md).

Every ``--every``-th scan of the bags is coded once at its 4 exact turns; each variant is the
checkpoint's database through ``FeatureDatabase.thinned(cell, yaw)``, ``projected(dims)`` and
``with_key_bits(bits)``, stored and read back (as a checkpoint holds it), scored by
its lookup (the consensus of the 8 best over the turns). Prints a Markdown table. Run it on
validation drives only::

    python -m tools.compact_sweep data/synth_val/test_* --every 2 --variant 0:10:0 --variant 1.15:10:224:5
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

__all__ = ["main"]


def _variant(text: str) -> tuple[float, float, int, int]:
    cell, yaw, dims, *bits = text.split(":")
    return float(cell), float(yaw), int(dims), int(bits[0]) if bits else 8


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="compact_sweep", description=__doc__.split("\n")[0])
    p.add_argument("bags", nargs="+", type=Path, help="validation bags")
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--every", type=int, default=2, help="every N-th scan (default 2)")
    p.add_argument("--variant", action="append", type=_variant, required=True, metavar="CELL:YAW:DIMS[:BITS]",
                   help="cell metres : yaw degrees : axes (0 = keep) [: bits a key component, default 8]; "
                        "repeatable")
    args = p.parse_args(argv)
    from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint
    from bevdiffloc_core.database import FeatureDatabase
    from tools.lookup_ablation import encode_scans, score

    torch.set_num_threads(1)
    model, _ = load_checkpoint(Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT)
    full = model.database
    feats, gts, _ = encode_scans(model, args.bags, args.every)
    print(f"{len(gts)} scans of {', '.join(b.name for b in args.bags)} (every {args.every}th); {full}")
    print("| cell | axes | bits | entries | database stored | lookup SR | median e_t |\n"
          "|---|---:|---:|---:|---:|---:|---:|")
    for cell, yaw, dims, bits in args.variant:
        small = full.thinned(cell, yaw).projected(dims).with_key_bits(bits)
        db = FeatureDatabase.from_state(small.state())  # as a checkpoint stores it
        pred, _ = db.lookup(feats)
        s = score(pred, gts)
        where = f"{cell:g} m x {yaw:g}°" if cell else "none"
        print(f"| {where} | {db.key_dim} | {bits} | {len(db):,} | {small.nbytes() / 1e6:.1f} MB | "
              f"{s['sr']:.1f} % | {s['median']:.2f} m |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
