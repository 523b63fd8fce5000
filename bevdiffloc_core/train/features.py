"""Feature cache: every view encoded once by the frozen encoder, reused by the denoiser stage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..model.network import BEVDiffLoc

__all__ = ["encode_views", "cached_features"]


@torch.no_grad()  # not inference_mode: the features feed a training graph later
def encode_views(model: BEVDiffLoc, dense, n: int, batch: int = 128, progress: bool = True,
                 desc: str = "encode") -> torch.Tensor:
    """F_P (n, D) float32 of views 0..n-1, ``dense(ks) -> (len(ks), H, W)`` images; the model's
    inference copy (BatchNorm folded) in batches."""
    net = model.inference_copy("float32")
    out = torch.empty((n, model.config.feature_dim), dtype=torch.float32)
    for a in tqdm(range(0, n, batch), desc=desc, unit="batch", disable=not progress, leave=False):
        ks = np.arange(a, min(n, a + batch))
        x = torch.from_numpy(np.ascontiguousarray(dense(ks), dtype=np.float32)).unsqueeze(1)
        out[a:a + len(ks)] = net.vit(net.mfa(x)).float()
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
