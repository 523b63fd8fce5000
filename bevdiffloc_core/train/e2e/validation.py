"""Validation during training: a fixed set of tuples scored by the loss and the Estimator path.

The tuples: ``val_tuples`` evenly spaced tuples of the validation bags, or, without validation
bags, of the training bags without augmentation (a fit check, not a held-out score). The score:
the mean per-sample Eq. 7 loss (each tuple's own seed) and the localisation metrics of the
newest frame through :class:`~bevdiffloc_core.estimator.Estimator` (``val_samples`` samples,
``val_steps`` DDIM steps), as the node and the offline tools would localise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ...estimator import Estimator
from ...evaluate import pose_errors, summarise
from ...model.posecode import PoseCodec
from ..config import TrainConfig
from ..dataset import TupleDataset, load_sequences
from .loader import collate

__all__ = ["validation_dataset", "validate_tuples"]


def validation_dataset(cfg: TrainConfig, sequences: list, bev, tuple_size: int, cache: Path, *,
                       progress: bool = False) -> TupleDataset | None:
    """The fixed validation tuples of a run (None when validation is off: val_every or val_tuples 0).

    sequences: the training ``SequenceCache`` list (used without val_bags); bev: the model's
    BEVConfig; cache: the scan cache folder for the validation bags.
    """
    if cfg.val_every <= 0 or cfg.val_tuples <= 0:
        return None
    seqs = load_sequences(cfg.val_bags, bev, cache, progress=progress) if cfg.val_bags else sequences
    ds = TupleDataset(seqs, bev, spacing=cfg.spacing, size=tuple_size, seed=cfg.seed + 1)
    n = len(ds)
    pick = np.linspace(0, n - 1, min(cfg.val_tuples, n)).round().astype(np.int64)
    return TupleDataset(
        ds.sequences,
        bev,
        spacing=cfg.spacing,
        size=tuple_size,
        seed=cfg.seed + 1,
        items=ds.items[np.unique(pick)],
        cache_images=cfg.cache_images,
    )


@torch.no_grad()
def validate_tuples(model, codec: PoseCodec, dataset: TupleDataset, device: torch.device, *,
                    samples: int, steps: int, seed: int, batch: int = 32) -> dict:
    """Score ``model`` on ``dataset``: ``{val_loss, val_sr (%), val_mean_t, val_median_t (m),
    val_mean_y, val_median_y (deg)}`` of the newest frame of each tuple.

    Chunk k (of ``batch`` tuples) samples with seed ``seed + k·batch``. The model is put back in
    training mode afterwards; the estimator leaves the thread count alone (``thread_policy="fixed"``).
    """
    est = Estimator(model, {"codec": codec, "map_info": {}}, device=device, seed=seed, thread_policy="fixed")
    losses, preds, gts = [], [], []
    for start in range(0, len(dataset), batch):
        b_items = collate([dataset[k] for k in range(start, min(start + batch, len(dataset)))])
        images = b_items["images"].to(device)
        b, t = images.shape[:2]
        feats = est.encode_images(images.flatten(0, 1)[:, 0]).view(b, t, -1)
        x0 = codec.encode(b_items["poses"].double()).float().to(device)
        gens = [torch.Generator(device=device).manual_seed(int(s)) for s in b_items["seed"]]
        losses += [float(model.loss(feats[i : i + 1], x0[i : i + 1], generator=g))
                   for i, g in enumerate(gens)]
        preds += [e.pose for e in est.localize_batch(feats, samples, steps, seed=seed + start)]
        gts.append(b_items["poses"][:, -1].double().numpy())
    model.train()
    e_t, e_y = pose_errors(np.stack(preds), np.concatenate(gts))
    s = summarise(e_t, e_y)
    return {
        "val_loss": float(np.mean(losses)),
        "val_sr": s.sr,
        "val_mean_t": s.mean_t,
        "val_median_t": s.median_t,
        "val_mean_y": s.mean_y,
        "val_median_y": s.median_y,
    }
