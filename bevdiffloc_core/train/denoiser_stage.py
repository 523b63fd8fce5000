"""Stage 3 of the staged recipe: the diffusion denoiser trained with Eq. 7 on cached features.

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

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ..model.denoiser import Guidance
from ..model.network import BEVDiffLoc
from .config import lr_factor, strict_from_dict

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
def neighbour_table(model: BEVDiffLoc, feats: torch.Tensor, k: int, query_ids: np.ndarray | None = None,
                    db_ids: np.ndarray | None = None, exclude: int = 0, chunk: int = 2048) -> GuideTable:
    """The k nearest database entries of each feature (V, D), with the model's stored database.

    query_ids (V, 2) / db_ids (N, 2): (sequence, frame) of each query / entry (-1 = never excluded);
    entries with the same sequence and |frame difference| <= exclude are skipped.
    """
    keys = model._keys()
    extra = 64 if exclude and query_ids is not None else 0
    sims, idx = [], []
    for a in range(0, len(feats), chunk):
        q = F.normalize(feats[a:a + chunk].float(), dim=1)
        s = q @ keys.T
        if extra:
            v, i = s.topk(k + extra, dim=1)
            qi = torch.as_tensor(query_ids[a:a + chunk])
            di = torch.as_tensor(db_ids)[i]
            bad = (di[..., 0] == qi[:, None, 0]) & ((di[..., 1] - qi[:, None, 1]).abs() <= exclude) & \
                  (qi[:, None, 0] >= 0)
            v = v.masked_fill(bad, -2.0)
            order = v.argsort(dim=1, descending=True)[:, :k]
            sims.append(v.gather(1, order))
            idx.append(i.gather(1, order))
        else:
            v, i = s.topk(k, dim=1)
            sims.append(v)
            idx.append(i)
    return GuideTable(torch.cat(sims), torch.cat(idx))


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
    state_path, log_path = out / "denoiser_state.pt", out / "denoiser_log.csv"
    start = 0
    if state_path.is_file():
        st = torch.load(state_path, map_location="cpu", weights_only=True)
        if st.get("config") != asdict(cfg):
            raise ValueError(f"{state_path} was written by another denoiser-stage config; delete it or "
                             f"restore that config")
        model.denoiser.load_state_dict(st["denoiser"])
        opt.load_state_dict(st["optimizer"])
        start = int(st["step"])
        log(f"denoiser stage: resumed at step {start} of {cfg.steps}")
    if start >= cfg.steps:
        return
    if start == 0:
        log_path.write_text("step,lr,loss,wall_s\n")
    model.denoiser.train()
    rms = feats.pow(2).mean().sqrt().item()
    jit = torch.as_tensor([cfg.guide_jitter_m / std_xy[0], cfg.guide_jitter_m / std_xy[1], 0.0, 0.0],
                          dtype=torch.float32)
    tuples_t = torch.as_tensor(tuples, dtype=torch.long)
    bar = tqdm(range(start, cfg.steps), desc="denoiser stage", unit="step", disable=not progress,
               initial=start, total=cfg.steps)
    t0 = time.perf_counter()
    for step in bar:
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
        for grp in opt.param_groups:
            grp["lr"] = cfg.lr * lr_factor(step, cfg.warmup_steps, cfg.steps)
        loss = model.loss(f, codes[pick], generator=g, guide=guide)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        bar.set_postfix(loss=f"{loss.item():.3f}")
        with open(log_path, "a") as fh:
            fh.write(f"{step + 1},{opt.param_groups[0]['lr']:.3e},{loss.item():.4f},"
                     f"{time.perf_counter() - t0:.1f}\n")
        if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps:
            tmp = state_path.with_suffix(".tmp")
            torch.save({"config": asdict(cfg), "step": step + 1, "denoiser": model.denoiser.state_dict(),
                        "optimizer": opt.state_dict()}, tmp)
            tmp.replace(state_path)
    model.denoiser.eval()
