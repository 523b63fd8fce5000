"""Where the lookup's points go: a model's feature-database lookup, one choice changed at a time.

On one encoder (a checkpoint's) and the same scans, each scan's pose is looked up in a
:class:`~bevdiffloc_core.database.FeatureDatabase` built from the training drives of a staged config
(its real frames, their augmented encodings, the bank views of the encoder split), with:

* **database**: which entries it holds (real frames, + the augmented encodings of each (15 when the
  config has none), + the wide augmented ones (``database.wide_copies``), + bank views);
* **turns**: the query at 1 turn (the scan as it is) or at its 4 exact 90° turns, merged by
  similarity (``FeatureDatabase.turned_neighbours``);
* **pose**: the top-1 entry, or the consensus of the top 8 (those within 4 m of the top 1: mean
  position, circular mean yaw; ``FeatureDatabase.lookup``);
* **standardisation**: cosine of the raw features, or of features standardised per dimension over the
  database.

Every feature comes from ``train.features`` (the function training and inference use). Prints a
Markdown table (SR at 2 m / 5°, median e_t, within 5 m, within 10°), split into frames on stretches
driven the same way as training and the opposite way when ``--benchmark`` gives the benchmark's
manifest. From the repository root::

    python -m tools.lookup_ablation data/synth/test_0? --config config/train_small_cnn.yaml \\
        --checkpoint runs/small_cnn/model.pt --every 5 --benchmark data/synth/benchmark.json

The encodings of the training views are cached in ``--cache`` (one folder per checkpoint; a staged
run folder reuses the run's ``features_*.pt``).
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path

import numpy as np
import torch

__all__ = ["main", "VARIANTS", "encode_scans", "score"]

#: the database parts' letters in VARIANTS: real frames, augmented encodings (shifts up to
#: ``database.max_shift``), wide augmented encodings (up to ``database.wide_shift``), bank views
PARTS = ("r", "a", "w", "b")
#: (name, database parts, turns, consensus of 8, standardised[, projected dimensions])
VARIANTS = (
    ("all: real + augmented + wide + bank, 4 turns, consensus, standardised", "rawb", 4, True, True),
    ("- wide augmented entries", "rab", 4, True, True),
    ("- augmented entries (both groups)", "rb", 4, True, True),
    ("- bank entries", "raw", 4, True, True),
    ("- augmented and bank (real frames only)", "r", 4, True, True),
    ("- 4 turns (1 turn)", "rawb", 1, True, True),
    ("- consensus (top-1)", "rawb", 4, False, True),
    ("- standardisation", "rawb", 4, True, False),
    ("real + bank, 1 turn, top-1, raw (the lookup the model was shipped with)", "rb", 1, False, False),
    ("all, keys projected to 128 dimensions", "rawb", 4, True, True, 128),
    ("all, keys projected to 64 dimensions", "rawb", 4, True, True, 64),
)


def encode_scans(model, bags, every: int, turns: int = 4):
    """Every ``every``-th scan with ground truth of each bag at its exact 90° turns -> (features
    (F, turns, D), ground truth (F, 3), (bag index, frame index) (F, 2))."""
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.bev import turned_images
    from bevdiffloc_core.geometry import pose2d_of
    from bevdiffloc_core.train.staged.features import encode_views

    bev = model.config.bev
    imgs, gts, idx = [], [], []
    for b, bag in enumerate(bags):
        with BagReader(bag) as reader:
            for k, frame in enumerate(reader):
                if k % every or frame.pose is None or len(frame.points) == 0:
                    continue
                img = bev.image(frame.points[:, :3])
                imgs.extend(turned_images(img[None], range(turns))[0])
                gts.append(pose2d_of(np.asarray(frame.pose)))
                idx.append((b, k))
    stack = np.stack(imgs)
    f = encode_views(model, lambda ks: stack[ks], len(stack), progress=False)
    return f.reshape(len(gts), turns, -1), np.array(gts), np.array(idx)


def score(pred: np.ndarray, gt: np.ndarray, mask=None) -> dict:
    """SR (2 m / 5°), median e_t, share within 5 m and within 10° (percent / metres)."""
    from bevdiffloc_core.evaluate import pose_errors

    t, y = pose_errors(pred, gt)
    if mask is not None:
        t, y = t[mask], y[mask]
    if len(t) == 0:
        return {"sr": float("nan"), "median": float("nan"), "in5": float("nan"), "in10": float("nan")}
    return {"sr": 100 * float(np.mean((t < 2) & (y < 5))), "median": float(np.median(t)),
            "in5": 100 * float(np.mean(t < 5)), "in10": 100 * float(np.mean(y < 10))}


def training_database(model, cfg, cache: Path, log=lambda *_: None):
    """The full database of every part (real frames, the config's augmented encodings of each, 15
    when it has none, its wide ones, all bank views of the encoder split; raw cosine), built by the
    staged recipe's own stages with ``cache`` as the run folder (its encodings are kept there and
    reused) -> (database, part letter of each entry (N,), seconds)."""
    import dataclasses

    from bevdiffloc_core.train.staged import database, prepare, run_cache

    dc = dataclasses.replace(cfg.database, copies=cfg.database.copies or 15, views=(0, 1, 2), dims=0,
                             standardise=False)
    cfg = dataclasses.replace(cfg, out_dir=str(cache), database=dc)
    cache.mkdir(parents=True, exist_ok=True)
    prep = prepare(cfg, log=log)
    t0 = time.perf_counter()
    feats = run_cache(cfg, prep, model, log=log)
    db = database(cfg, prep, model, feats, log=log)
    n = len(feats.real)  # layout of the stage: real, augmented, wide augmented, bank
    sizes = (n, dc.copies * n, dc.wide_copies * n, len(db) - n * (1 + dc.copies + dc.wide_copies))
    part = np.repeat(np.array(PARTS), sizes)
    return db, part, time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="lookup_ablation", description=__doc__.split("\n")[0])
    p.add_argument("bags", nargs="+", type=Path, help="test bags (never training or validation drives)")
    p.add_argument("--config", type=Path, required=True,
                   help="the staged train config (training drives, bank)")
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--every", type=int, default=5, help="every N-th scan (default 5)")
    p.add_argument("--benchmark", type=Path, default=None, help="benchmark.json: split same / opposite")
    p.add_argument("--cache", type=Path, default=None,
                   help="folder of the training views' encodings (default out/lookup_ablation/<checkpoint>-"
                        "<hash>); a staged run folder reuses the run's own (same encoder)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint
    from bevdiffloc_core.database import FeatureDatabase
    from bevdiffloc_core.train.config import read_config
    from bevdiffloc_core.train.staged import load_staged_config

    torch.set_num_threads(1)
    ckpt = Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT
    model, _ = load_checkpoint(ckpt)
    cfg = load_staged_config(read_config(args.config))
    cfg.progress = not args.no_progress
    tag = hashlib.sha1(ckpt.read_bytes()).hexdigest()[:12]
    cache = args.cache or Path("out/lookup_ablation") / f"{ckpt.stem}-{tag}"
    full, part, build_s = training_database(model, cfg, cache)
    t0 = time.perf_counter()
    feats, gts, idx = encode_scans(model, args.bags, args.every)
    per_scan = (time.perf_counter() - t0) / max(1, len(gts))
    opposite = None
    if args.benchmark:
        from tools.direction_split import protocol_flags

        flags = protocol_flags(args.benchmark)
        opposite = np.array([flags[Path(args.bags[b]).name][k] for b, k in idx], bool)
    print(f"{len(gts)} scans of {', '.join(b.name for b in args.bags)} (every {args.every}th); "
          f"checkpoint {ckpt}; "
          f"{full}")
    head = "| lookup | entries | SR (2 m / 5°) | median e_t | within 5 m | within 10° |"
    if opposite is not None:
        head += " SR same / opposite |"
    print(head + "\n|---|" + "---:|" * (head.count("|") - 2))
    for name, which, turns, cons, stdz, *proj in VARIANTS:
        dims = proj[0] if proj else 0
        if dims >= full.dim:
            continue
        if which == "rab" and not (part == "w").any():
            continue  # no wide group in this config: the row would repeat the first
        keep = np.isin(part, list(which))
        m = torch.as_tensor(keep)
        db = FeatureDatabase(full.keys[m], full.poses[keep], full.ids[keep], full.kinds[keep],
                             standardise=stdz, dims=dims)
        t1 = time.perf_counter()
        if cons:
            pred, _ = db.lookup(feats[:, :turns], k=8)
        else:
            pred = db.turned_neighbours(feats[:, :turns], 1)[0][:, 0]
        ms = 1000 * (time.perf_counter() - t1) / len(gts)
        s = score(pred, gts)
        line = (f"| {name} | {len(db):,} | {s['sr']:.1f} % | {s['median']:.2f} m | {s['in5']:.1f} % | "
                f"{s['in10']:.1f} % |")
        if opposite is not None:
            same, opp = score(pred, gts, ~opposite)["sr"], score(pred, gts, opposite)["sr"]
            line += f" {same:.1f} / {opp:.1f} % |"
        print(line + f" <!-- {ms:.1f} ms a scan -->", flush=True)
    print(f"\nencoding: {1000 * per_scan:.1f} ms a scan (4 turns); the training views in {build_s:.0f} s "
          f"(0 when cached in {cache})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
