"""Where the lookup's points go: the model's feature-database lookup, one choice changed at a time.

On the same encoder (a checkpoint's) and the same frames, each scan's pose is looked up in the
checkpoint's feature database (``FeatureDatabase``: the training frames and the bank views) with:

* **turns**: the query at 1 turn (the scan as it is) or at its 4 exact 90° turns, the neighbours of
  turn k with k·90° added to their yaw, all merged by similarity;
* **pose**: the top-1 neighbour, or the consensus of the top 8 (those within 4 m of the top 1: mean
  position, circular mean yaw);
* **standardisation**: cosine of the raw features, or of features standardised per dimension over the
  database (z-scores).

Prints a Markdown table (SR at 2 m / 5°, median e_t, within 5 m, within 10°), split into frames on
stretches driven the same way as training and the opposite way when ``--benchmark`` gives the
benchmark's manifest. From the repository root::

    python -m tools.lookup_ablation data/synth/test_0? --every 5 --benchmark data/synth/benchmark.json

The feature layer (the pooled CNN against F_P) and the augmented database need the database views
encoded again, which this tool does not do.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

__all__ = ["main", "encode_frames", "lookup", "consensus", "VARIANTS"]

#: (name, turns, consensus of 8, standardised)
VARIANTS = (
    ("top-1, 1 turn (the model's own lookup)", 1, False, False),
    ("top-1, 4 turns", 4, False, False),
    ("consensus of 8, 1 turn", 1, True, False),
    ("consensus of 8, 4 turns", 4, True, False),
    ("consensus of 8, 4 turns, standardised", 4, True, True),
    ("top-1, 1 turn, standardised", 1, False, True),
)


def encode_frames(estimator, bag, every: int):
    """(features (F, 4, D) of each kept scan's 4 turns, ground truth (F, 3), frame indices (F,))."""
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.geometry import pose2d_of

    feats, gts, idx = [], [], []
    with BagReader(bag) as reader:
        for k, frame in enumerate(reader):
            if k % every or frame.pose is None or len(frame.points) == 0:
                continue
            img = estimator.bev(frame.points)
            feats.append(estimator.encode_images(np.stack([np.rot90(img, t).copy() for t in range(4)])))
            gts.append(pose2d_of(np.asarray(frame.pose)))
            idx.append(k)
    return torch.stack(feats), np.array(gts), np.array(idx)


def consensus(poses: np.ndarray, radius: float = 4.0) -> np.ndarray:
    """Mean of the poses (K, 3) within ``radius`` of the first; circular mean yaw."""
    near = np.hypot(*(poses[:, :2] - poses[0, :2]).T) <= radius
    p = poses[near]
    yaw = np.arctan2(np.sin(p[:, 2]).sum(), np.cos(p[:, 2]).sum())
    return np.array([p[:, 0].mean(), p[:, 1].mean(), yaw])


def lookup(keys: torch.Tensor, poses: np.ndarray, feats: torch.Tensor, turns: int, use_consensus: bool,
           k: int = 8) -> np.ndarray:
    """Poses (F, 3) of the frames' features (F, 4, D) against unit keys (N, D) (see the module docstring)."""
    q = torch.nn.functional.normalize(feats[:, :turns].reshape(-1, feats.shape[-1]), dim=1)
    sims, ids = (q @ keys.T).topk(k, dim=1)
    sims, ids = sims.reshape(len(feats), turns * k), ids.reshape(len(feats), turns * k).numpy()
    out = np.zeros((len(feats), 3))
    turn_of = np.repeat(np.arange(turns), k)
    for f in range(len(feats)):
        order = np.argsort(-sims[f].numpy(), kind="stable")[:k]
        cand = poses[ids[f, order]].copy()
        cand[:, 2] += turn_of[order] * np.pi / 2
        out[f] = consensus(cand) if use_consensus else cand[0]
    out[:, 2] = np.arctan2(np.sin(out[:, 2]), np.cos(out[:, 2]))
    return out


def _row(name, pred, gt, mask=None) -> str:
    from bevdiffloc_core.evaluate import pose_errors

    e_t, e_y = pose_errors(pred, gt)
    parts = [e_t, e_y] if mask is None else [e_t[mask], e_y[mask]]
    t, y = parts
    sr = 100 * np.mean((t < 2) & (y < 5))
    return f"{sr:.1f} % | {np.median(t):.2f} m | {100 * np.mean(t < 5):.1f} % | {100 * np.mean(y < 10):.1f} %"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="lookup_ablation", description=__doc__.split("\n")[0])
    p.add_argument("bags", nargs="+", type=Path)
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--every", type=int, default=5, help="every N-th scan (default 5)")
    p.add_argument("--benchmark", type=Path, default=None, help="benchmark.json: split same / opposite")
    args = p.parse_args(argv)
    from bevdiffloc_core.database import FeatureDatabase
    from bevdiffloc_core.localizer import load_estimator
    from bevdiffloc_core.params import LocalizerParams

    est = load_estimator(LocalizerParams(checkpoint=args.checkpoint, pipelined=False, threads=1))
    db = FeatureDatabase(est.net, est.codec)
    normalize = torch.nn.functional.normalize
    unit_keys = normalize(est.net.db_keys.float(), dim=1)  # stored unit-norm x 127 as int8
    mean, std = unit_keys.mean(0), unit_keys.std(0).clamp_min(1e-6)
    keys = {False: unit_keys, True: normalize((unit_keys - mean) / std, dim=1)}
    flags = None
    if args.benchmark:
        from tools.direction_split import protocol_flags

        flags = protocol_flags(args.benchmark)
    feats, gts, opposite = [], [], []
    for bag in args.bags:
        f, g, idx = encode_frames(est, bag, args.every)
        feats.append(f)
        gts.append(g)
        if flags is not None:
            opposite.append(flags[Path(bag).name][idx])
    feats, gts = torch.cat(feats), np.concatenate(gts)
    print(f"{len(gts)} scans of {', '.join(b.name for b in args.bags)}; database {len(db)} entries")
    split = np.concatenate(opposite) if opposite else None
    head = "| lookup | SR | median e_t | within 5 m | within 10° |"
    if split is not None:
        head += " SR same / opposite |"
    print(head + "\n|" + "---|" * (head.count("|") - 1))
    unit = torch.nn.functional.normalize(feats, dim=-1)  # the keys were stored unit-norm
    for name, turns, cons, stdz in VARIANTS:
        f = (unit - mean) / std if stdz else unit
        pred = lookup(keys[stdz], db.poses, f, turns, cons)
        line = f"| {name} | {_row(name, pred, gts)} |"
        if split is not None:
            same = _row(name, pred, gts, ~split).split(" | ")[0]
            opp = _row(name, pred, gts, split).split(" | ")[0]
            line += f" {same} / {opp} |"
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
