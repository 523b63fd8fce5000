"""Features of training views, encoded once by the frozen encoder: the feature cache the denoiser
stage trains on, and the entries of the :class:`~bevdiffloc_core.database.FeatureDatabase` the model
ships with (``staged.database``).

Every feature here comes from :func:`encode_views`, which runs the model's float32 inference copy,
the same function the localizer's ``Estimator`` runs on a scan; training features and inference
features are therefore equal by construction.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ...model.network import BEVDiffLoc
from ...progress import progress as progress_bar
from ..imageaug import augment_batch

__all__ = ["encode_views", "cached_features", "encode_augmented"]


@torch.no_grad()  # not inference_mode: the features feed a training graph later
def encode_views(model: BEVDiffLoc, dense, n: int, batch: int = 128, progress: bool = True,
                 desc: str = "encode") -> torch.Tensor:
    """F_P (n, D) float32 of views 0..n-1, ``dense(ks) -> (len(ks), H, W)`` images; the model's
    inference copy (BatchNorm folded) in batches."""
    net = model.inference_copy("float32")
    out = torch.empty((n, model.config.feature_dim), dtype=torch.float32)
    for a in progress_bar(range(0, n, batch), desc=desc, unit="batch", disable=not progress, leave=False):
        ks = np.arange(a, min(n, a + batch))
        x = torch.from_numpy(np.ascontiguousarray(dense(ks), dtype=np.float32)).unsqueeze(1)
        out[a:a + len(ks)] = net.encode(x).float()
    return out


def cached_features(path: Path, model: BEVDiffLoc, dense, n: int, progress: bool = True,
                    desc: str = "encode") -> torch.Tensor:
    """``encode_views`` stored in ``path`` (loaded when present and of the right shape)."""
    if path.is_file():
        f = torch.load(path, map_location="cpu", weights_only=True)
        if tuple(f.shape) == (n, model.config.feature_dim):
            return f
    f = encode_views(model, dense, n, progress=progress, desc=desc)
    tmp = path.with_suffix(".tmp")
    torch.save(f, tmp)
    tmp.replace(path)
    return f


@torch.no_grad()
def encode_augmented(model: BEVDiffLoc, dense, poses: np.ndarray, copies: int, max_shift: int, seed: int = 0,
                     batch: int = 128, progress: bool = True) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Encode ``copies`` augmented versions of each of the N views (``dense(ks)`` images, (N, 3)
    labels): an exact 90° turn U{0..3} and an integer shift U{-max_shift..max_shift} px per axis,
    labels moved to match (``imageaug.augment_batch``, no pixel dropout). Copy c of view i is row
    c N + i. -> (features (N copies, D), labels (N copies, 3), source view (N copies,)).
    Deterministic: batch j is drawn from (seed, j)."""
    n = len(poses)
    src = np.tile(np.arange(n), copies)
    labels = np.empty((len(src), 3))
    res = model.config.bev.resolution

    def images(rows: np.ndarray) -> np.ndarray:  # encode_views asks for batch j as rows j batch ...
        rng = np.random.default_rng(np.random.SeedSequence([seed, int(rows[0]) // batch, 17]))
        imgs, labels[rows] = augment_batch(np.asarray(dense(src[rows]), np.float32), poses[src[rows]], rng,
                                           res, max_shift, drop=0.0, rotate=True)
        return imgs

    out = encode_views(model, images, len(src), batch=batch, progress=progress, desc="encode augmented")
    return out, labels, src
