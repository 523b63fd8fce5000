"""compact_checkpoint: a trained model's checkpoint made small enough to ship and to grow.

A staged training run keeps every entry of its feature database: each training frame, its augmented
encodings and the bank views (45 entries a frame for the shipped recipe), 256 int8 numbers each. The
database then grows with every metre driven, and so do the file, the memory and each query. This tool
writes a checkpoint with

* the database **thinned** to one entry per pose cell of ``--cell`` metres x ``--yaw`` degrees (the
  first in the database's order: a recorded frame where one falls in the cell);
* its keys **projected** onto their ``--dims`` principal axes (queries are projected the same way) and
  **packed** in ``--key-bits`` bits a component (each dimension scaled by its spread;
  ``bevdiffloc_core.keycodec``);
* the weights stored as **int8** rows with a float32 scale a row (``--weights``: or float16; both are
  read back into float32 parameters).

The model, its pose statistics, its map frame and its map are the same. The defaults made the shipped
model (``docs/results/bench/compact.md``): the town model's database from 219,585 entries and 83.5 MB
to 117,828 entries (1.15 m x 10° cells, 224 axes at 5 bits) and 24.3 MB, with the model-alone pose
0.1 to 0.9 points of SR below the whole database's on the validation, test and check drives. Check
the result on your own held-out drives (``tools/model_alone``, ``tools/map_eval``) before you use it.

The map beside the input (``MODEL.map.npz``) is copied beside the output when the output has none,
so that ``map: ""`` still finds it.

Examples:
  compact_checkpoint runs/small_cnn_long2/model.pt bevdiffloc_core/models/bevdiffloc_small_synth.pt
  compact_checkpoint runs/even/model.pt runs/even/model_compact.pt --cell 1.0 --dims 128 --key-bits 8

Exit codes: 0 written, 2 bad arguments or an unreadable checkpoint, a checkpoint without a database.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

__all__ = ["main", "build_parser", "compact", "CELL", "DIMS", "KEY_BITS_DEFAULT"]

#: the compaction of the shipped model, measured in docs/results/bench/compact.md (module docstring)
CELL, DIMS, KEY_BITS_DEFAULT = 1.15, 224, 5


def build_parser() -> argparse.ArgumentParser:
    from bevdiffloc_core.checkpoint import WEIGHT_FORMATS
    from bevdiffloc_core.database import THIN_YAW_DEG
    from bevdiffloc_core.keycodec import KEY_BITS

    p = argparse.ArgumentParser(prog="compact_checkpoint", description="Thin a checkpoint's feature "
                                "database by pose, project and pack its keys and store the weights as int8.")
    p.add_argument("checkpoint", type=Path, help="the trained model (.pt)")
    p.add_argument("out", type=Path, help="the compact checkpoint to write (.pt); may be the input")
    p.add_argument("--cell", type=float, default=CELL,
                   help=f"side of a pose cell in metres, one entry kept per cell (default {CELL}; "
                        "0 = keep all)")
    p.add_argument("--yaw", type=float, default=THIN_YAW_DEG,
                   help=f"yaw side of a pose cell in degrees (default {THIN_YAW_DEG:g})")
    p.add_argument("--dims", type=int, default=DIMS,
                   help=f"principal axes the keys are projected onto (default {DIMS}; "
                        "0 = keep the full width)")
    p.add_argument("--weights", choices=WEIGHT_FORMATS, default="int8",
                   help="how the weights are stored (default int8: each weight matrix as int8 rows with a "
                        "float32 scale a row, a quarter of float32; float16: half)")
    p.add_argument("--key-bits", type=int, choices=KEY_BITS, default=KEY_BITS_DEFAULT,
                   help=f"bits a key component is stored in (default {KEY_BITS_DEFAULT}: packed, each "
                        "dimension scaled by its spread, bevdiffloc_core.keycodec; 8: int8 x 127)")
    p.add_argument("--full-weights", action="store_true", help="keep the weights as float32 (= --weights "
                   "float32)")
    return p


def compact(src: Path, dst: Path, cell: float, yaw_deg: float, dims: int, weights: str = "int8",
            key_bits: int = KEY_BITS_DEFAULT) -> dict:
    """Write the compact checkpoint ``dst`` of ``src`` -> a summary (entries and bytes before and after).
    ``weights``: how its weights are stored, one of ``checkpoint.WEIGHT_FORMATS``; ``key_bits``: how
    its keys are (``FeatureDatabase.with_key_bits``)."""
    from bevdiffloc_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from bevdiffloc_core.mapping.pointmap import map_path_for

    model, meta = load_checkpoint(src)
    db = model.database
    if db is None:
        raise CheckpointError(f"checkpoint {src} has no feature database: nothing to compact")
    if dims >= db.key_dim:
        raise ValueError(f"--dims {dims}: the keys of checkpoint {src} have {db.key_dim} dimensions; give "
                         f"fewer, or 0 to keep them")
    small = db.thinned(cell, yaw_deg).projected(dims).with_key_bits(key_bits)
    model.set_database(small, meta["codec"])
    info = dict(meta["train_info"])
    info["compact"] = {"cell_m": float(cell), "yaw_deg": float(yaw_deg), "dims": int(small.key_dim),
                       "entries_before": len(db), "entries": len(small), "weights": weights,
                       "key_bits": int(key_bits)}
    size_before = Path(src).stat().st_size
    save_checkpoint(dst, model, pose_stats=meta["pose_stats"], map_info=meta["map_info"], train_info=info,
                    weights=weights)
    src_map, dst_map = map_path_for(src), map_path_for(dst)
    copied = src_map.is_file() and not dst_map.exists()
    if copied:
        shutil.copyfile(src_map, dst_map)
    return {"entries_before": len(db), "entries": len(small), "key_dim": small.key_dim,
            "bytes_before": size_before, "bytes": Path(dst).stat().st_size, "map_copied": copied,
            "counts": small.counts()}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from bevdiffloc_core.checkpoint import CheckpointError

    if args.cell < 0 or args.yaw <= 0 or args.dims < 0:
        print("compact_checkpoint: --cell and --dims must be >= 0 and --yaw > 0", file=sys.stderr)
        return 2
    try:
        s = compact(args.checkpoint, args.out, args.cell, args.yaw, args.dims,
                    weights="float32" if args.full_weights else args.weights, key_bits=args.key_bits)
    except (CheckpointError, ValueError) as e:
        print(f"compact_checkpoint: {e}", file=sys.stderr)
        return 2
    kinds = ", ".join(f"{v:,} {k}" for k, v in s["counts"].items() if v)
    print(f"{args.out}: {s['entries_before']:,} -> {s['entries']:,} entries ({kinds}), keys of "
          f"{s['key_dim']} in {args.key_bits} bits; {s['bytes_before'] / 1e6:.1f} -> "
          f"{s['bytes'] / 1e6:.1f} MB"
          + ("; its map copied beside it" if s["map_copied"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
