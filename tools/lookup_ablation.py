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

``--train-bags`` adds the feature-layer ablation: the same lookups against a database of those bags'
real frames only (one entry a frame), once with F_P and once with the CNN's pooled feature (the layer
before the ViT). The augmented database (16 encodings a frame) is not built here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

__all__ = ["main", "encode_frames", "encode_layers", "lookup", "consensus", "VARIANTS"]

#: (name, turns, consensus of 8, standardised)
VARIANTS = (
    ("top-1, 1 turn (the model's own lookup)", 1, False, False),
    ("top-1, 4 turns", 4, False, False),
    ("consensus of 8, 1 turn", 1, True, False),
    ("consensus of 8, 4 turns", 4, True, False),
    ("consensus of 8, 4 turns, standardised", 4, True, True),
    ("top-1, 1 turn, standardised", 1, False, True),
)


def encode_layers(estimator, images: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """BEV images (B, H, W) -> (F_P (B, D) after the ViT, the CNN's pooled feature (B, C): the mean over
    locations of the MFA map, the layer before the ViT)."""
    x = torch.as_tensor(np.asarray(images, dtype=np.float32)).unsqueeze(1)
    with torch.inference_mode():
        m = estimator.net.mfa(x)
        return estimator.net.vit(m).float(), m.float().mean((2, 3))


def encode_frames(estimator, bag, every: int, turns: int = 4):
    """(F_P (F, turns, D), pooled CNN features (F, turns, C) of each kept scan's turns, ground truth
    (F, 3), frame indices (F,))."""
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.geometry import pose2d_of

    fp, pooled, gts, idx = [], [], [], []
    with BagReader(bag) as reader:
        for k, frame in enumerate(reader):
            if k % every or frame.pose is None or len(frame.points) == 0:
                continue
            img = estimator.bev(frame.points)
            f, c = encode_layers(estimator, np.stack([np.rot90(img, t).copy() for t in range(turns)]))
            fp.append(f)
            pooled.append(c)
            gts.append(pose2d_of(np.asarray(frame.pose)))
            idx.append(k)
    return torch.stack(fp), torch.stack(pooled), np.array(gts), np.array(idx)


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
    p.add_argument("--train-bags", nargs="*", type=Path, default=[],
                   help="also a database of these bags' real frames only, for F_P and the pooled CNN feature")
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
    feats, pooled, gts, opposite = [], [], [], []
    for bag in args.bags:
        f, c, g, idx = encode_frames(est, bag, args.every)
        feats.append(f)
        pooled.append(c)
        gts.append(g)
        if flags is not None:
            opposite.append(flags[Path(bag).name][idx])
    feats, pooled, gts = torch.cat(feats), torch.cat(pooled), np.concatenate(gts)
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
    if args.train_bags:
        _real_only(est, args.train_bags, feats, pooled, gts, split)
    return 0


def _real_only(est, train_bags, feats, pooled, gts, split) -> None:
    """The same lookups against a database of the training bags' real frames only (one entry each),
    for F_P and for the pooled CNN feature."""
    normalize = torch.nn.functional.normalize
    db_fp, db_cnn, db_pose = [], [], []
    for bag in train_bags:
        f, c, g, _ = encode_frames(est, bag, 1, turns=1)
        db_fp.append(f[:, 0])
        db_cnn.append(c[:, 0])
        db_pose.append(g)
    poses = np.concatenate(db_pose)
    print(f"\nreal frames only: {len(poses)} entries of {', '.join(b.name for b in train_bags)}")
    extra = split is not None
    head = "| feature | lookup | SR | median e_t | within 5 m | within 10° |"
    print(head + (" SR same / opposite |" * extra))
    print("|---|---|---|---|---|---|" + ("---|" * extra))
    layers = (("F_P (after the ViT)", torch.cat(db_fp), feats), ("pooled CNN", torch.cat(db_cnn), pooled))
    for layer, db, q in layers:
        unit_db, unit_q = normalize(db, dim=1), normalize(q, dim=-1)
        mean, std = unit_db.mean(0), unit_db.std(0).clamp_min(1e-6)
        for name, turns, cons, stdz in (VARIANTS[0], VARIANTS[3], VARIANTS[4]):
            keys = normalize((unit_db - mean) / std, dim=1) if stdz else unit_db
            pred = lookup(keys, poses, (unit_q - mean) / std if stdz else unit_q, turns, cons)
            line = f"| {layer} | {name} | {_row(name, pred, gts)} |"
            if extra:
                same, opp = (_row(name, pred, gts, m).split(" | ")[0] for m in (~split, split))
                line += f" {same} / {opp} |"
            print(line, flush=True)


if __name__ == "__main__":
    sys.exit(main())
