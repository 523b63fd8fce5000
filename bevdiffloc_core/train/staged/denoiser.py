"""Stage 5 of the staged recipe: the diffusion denoiser trained with Eq. 7 on cached features.

The encoder is frozen; every view was encoded once (``features.py``). Training tuples are the
bank's held-out split: views the encoder never fitted, so their features err the way a new drive's
do. Per step: ``batch_size`` tuples, each with ``draws`` noise draws (k, eps) of Eq. 7 (the
denoiser is cheap next to the encoder, so more draws per tuple are almost free).

Guidance (REFERENCE §11), noised in training:
- retrieval: each frame's ``guide_k`` nearest entries of the feature database (real training scans
  and the encoder split of the bank), their pose codes and similarities. Database entries rendered
  from the query's own stitched map (same sequence, anchors within ``exclude_frames``) are left out,
  as a new drive has no such near-copy. Neighbour poses get Gaussian jitter ``guide_jitter_m``.
- classification: the encoder stage's cell and heading probabilities (Gaussian noise
  ``prob_noise``, then renormalised).
Features get Gaussian noise (``feature_noise`` x their RMS) and drop-out (``feature_drop``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ...model.denoiser import Guidance
from ...model.network import BEVDiffLoc
from ..config import strict_from_dict
from ..loop import StepLoop, run_steps

__all__ = ["DenoiserStageConfig", "GuideTable", "train_denoiser", "neighbour_table"]


@dataclass(frozen=True)
class DenoiserStageConfig:
    steps: int = 1500
    batch_size: int = 128
    draws: int = 4
    lr: float = 1.0e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    grad_clip: float = 1.0
    guide_jitter_m: float = 0.3
    prob_noise: float = 0.1
    feature_noise: float = 0.1
    feature_drop: float = 0.1
    exclude_frames: int = 2
    checkpoint_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.draws < 1:
            raise ValueError("denoiser stage: steps, batch_size and draws must be >= 1")

    @classmethod
    def from_dict(cls, d: dict | None) -> DenoiserStageConfig:
        return strict_from_dict(cls, d, "denoiser stage")


@dataclass
class GuideTable:
    """Precomputed neighbours of every view: sims (V, K), idx (V, K) into the database."""

    sims: torch.Tensor
    idx: torch.Tensor


@torch.no_grad()
def neighbour_table(database, feats: torch.Tensor, k: int, query_ids: np.ndarray | None = None,
                    exclude: int = -1) -> GuideTable:
    """The k nearest entries of each view feature (V, D) in ``database`` (a FeatureDatabase), entries
    from the same sequence within ``exclude`` frames of the view's (sequence, frame) skipped."""
    sims, idx = database.query(feats, k, query_ids, exclude)
    return GuideTable(sims, idx)


def train_denoiser(model: BEVDiffLoc, feats: torch.Tensor, tuples: np.ndarray, codes: torch.Tensor,
                   table: GuideTable | None, probs: torch.Tensor | None, cfg: DenoiserStageConfig, out: Path,
                   std_xy: np.ndarray, *, progress: bool = True, log=print) -> None:
    """Train ``model.denoiser`` in place on cached features.

    feats (V, D) view features; tuples (n, T) view indices oldest -> newest; codes (V, P) each view's
    pose code; table: neighbours of every view (retrieval guidance) or None; probs (V, C + H) or None;
    std_xy: the codec's position scales (metres per code unit), for the guidance jitter.
    State in ``out/denoiser_state.pt`` (resumed), log in ``out/denoiser_log.csv``.
    """
    out.mkdir(parents=True, exist_ok=True)
    params = list(model.denoiser.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    loop = StepLoop("denoiser stage", out / "denoiser_state.pt", out / "denoiser_log.csv",
                    {"denoiser": model.denoiser}, params, opt, asdict(cfg), cfg.steps, cfg.lr,
                    cfg.warmup_steps, cfg.grad_clip, cfg.checkpoint_every)
    rms = feats.pow(2).mean().sqrt().item()
    jit = torch.as_tensor([cfg.guide_jitter_m / std_xy[0], cfg.guide_jitter_m / std_xy[1], 0.0, 0.0],
                          dtype=torch.float32)
    tuples_t = torch.as_tensor(tuples, dtype=torch.long)
    model.denoiser.train()

    def step_fn(step: int):
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        pick = tuples_t[torch.randint(0, len(tuples_t), (cfg.batch_size,), generator=g)]
        pick = pick.repeat_interleave(cfg.draws, dim=0)  # (B', T) view ids
        f = feats[pick]
        f = f + cfg.feature_noise * rms * torch.randn(f.shape, generator=g)
        f = f * (torch.rand(f.shape, generator=g) >= cfg.feature_drop) / (1.0 - cfg.feature_drop)
        guide = None
        if table is not None or probs is not None:
            guide = Guidance()
            if table is not None:
                guide.sims = table.sims[pick]
                guide.codes = model.db_codes[table.idx[pick]] + jit * torch.randn(
                    (*pick.shape, table.idx.shape[1], codes.shape[1]), generator=g)
            if probs is not None:
                p = probs[pick] + cfg.prob_noise * torch.randn((*pick.shape, probs.shape[1]), generator=g)
                guide.probs = p.clamp_min(0.0)
        return model.loss(f, codes[pick], generator=g, guide=guide), {}

    run_steps(loop, step_fn, progress=progress, log=log)
    model.denoiser.eval()
