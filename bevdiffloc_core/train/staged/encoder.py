"""Stage 2 of the staged recipe: train the BEV encoder (MFA + ViT -> F_P) with objectives that
converge fast on a CPU (REFERENCE §11-12).

Objectives on F_P of single views (real training scans and encoder-split bank views):
- place-cell classification: k-means cells over the training positions, cross-entropy with label
  smoothing;
- heading-bin classification (``heading_bins`` bins over the circle), label smoothing;
- L1 regression of the pose code [(x - mu) / s, (y - mu) / s, cos, sin] (the auxiliary head of the
  end-to-end recipe);
- L1 regression of the position's offset from its cell centre in units of ``offset_scale`` metres
  (``w_offset``): a metre is 0.1 units here against about 0.007 in the pose code, so the features
  learn where in the street they are, and the pixel-shift augmentation's moved labels matter.
Cheap image-space augmentation on every view (``imageaug``): exact 90-degree turns, integer-pixel
shifts with the label moved by the same metres, dropout of occupied pixels.

The heads stay outside the model (``EncoderHeads``); the model's denoiser is untouched here.
Every step's data comes from (seed, step), so a resumed run continues exactly.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...model.network import BEVDiffLoc
from ...model.posecode import PoseCodec
from ..config import strict_from_dict
from ..imageaug import augment_batch
from ..loop import StepLoop, run_steps

#: the encoder stage's CSV columns besides step, lr, loss and wall_s
LOG_COLUMNS = ("cell_loss", "heading_loss", "pose_loss", "offset_loss", "cell_acc", "heading_acc")

__all__ = ["EncoderStageConfig", "EncoderHeads", "kmeans", "ViewSet", "train_encoder", "heading_bin"]


@dataclass(frozen=True)
class EncoderStageConfig:
    """Encoder-stage settings. steps x batch_size views are drawn (real_share of them real scans)."""

    steps: int = 2000
    batch_size: int = 64
    lr: float = 1.0e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    grad_clip: float = 1.0
    cells: int = 64
    heading_bins: int = 16
    label_smoothing: float = 0.1
    w_cell: float = 1.0
    w_heading: float = 1.0
    w_pose: float = 1.0
    w_offset: float = 0.0
    offset_scale: float = 10.0
    init_state: str | None = None
    real_share: float = 0.3
    rotate: bool = True
    max_shift: int = 4
    drop: float = 0.1
    checkpoint_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps < 0 or self.batch_size < 1 or self.cells < 1 or self.heading_bins < 1:
            raise ValueError("encoder stage: batch_size, cells and heading_bins must be >= 1 and steps >= 0")
        if self.steps == 0 and not self.init_state:
            raise ValueError("encoder stage: steps 0 keeps the encoder of init_state as it is; give "
                             "encoder.init_state (a model checkpoint, an encoder_state.pt or 'shipped')")
        if not 0.0 <= self.real_share <= 1.0 or not 0.0 <= self.drop < 1.0:
            raise ValueError("encoder stage: real_share must be in [0, 1] and drop in [0, 1)")

    @classmethod
    def from_dict(cls, d: dict | None) -> EncoderStageConfig:
        return strict_from_dict(cls, d, "encoder stage")


def kmeans(xy: np.ndarray, k: int, seed: int = 0, iters: int = 30) -> np.ndarray:
    """k-means++ centres (k, 2) of positions xy (N, 2), metres (Lloyd iterations, deterministic)."""
    rng = np.random.default_rng(seed)
    xy = np.asarray(xy, dtype=np.float64)
    k = min(k, len(xy))
    centres = [xy[rng.integers(len(xy))]]
    d2 = ((xy - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        centres.append(xy[rng.choice(len(xy), p=d2 / d2.sum())])
        d2 = np.minimum(d2, ((xy - centres[-1]) ** 2).sum(1))
    c = np.stack(centres)
    for _ in range(iters):
        lab = ((xy[:, None] - c[None]) ** 2).sum(-1).argmin(1)
        for j in range(k):
            if np.any(lab == j):
                c[j] = xy[lab == j].mean(0)
    return c


def heading_bin(yaw, bins: int) -> np.ndarray:
    """Bin (0..bins-1) of yaw (radians); bin 0 is centred on yaw 0."""
    return (np.floor((np.asarray(yaw) / (2 * math.pi)) * bins + 0.5).astype(np.int64)) % bins


class EncoderHeads(nn.Module):
    """Heads on F_P (B, D): cell logits (B, C), heading logits (B, H), pose code (B, 4), offset from
    the cell centre (B, 2)."""

    def __init__(self, dim: int, cells: int, heading_bins: int) -> None:
        super().__init__()
        self.cell = nn.Linear(dim, cells)
        self.heading = nn.Linear(dim, heading_bins)
        self.pose = nn.Sequential(nn.Linear(dim, 256), nn.ReLU(inplace=True), nn.Linear(256, 4))
        self.offset = nn.Sequential(nn.Linear(dim, 256), nn.ReLU(inplace=True), nn.Linear(256, 2))

    def forward(self, f: torch.Tensor):
        return self.cell(f), self.heading(f), self.pose(f), self.offset(f)


@dataclass
class ViewSet:
    """Single views to train on: ``dense(ks) -> (len, H, W)`` images and (x, y, yaw) poses (N, 3)."""

    dense: object
    poses: np.ndarray

    def __len__(self) -> int:
        return len(self.poses)


def _draw(step: int, real: ViewSet, bank: ViewSet, cfg: EncoderStageConfig, resolution: float):
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, step, 11]))
    n_real = int(rng.binomial(cfg.batch_size, cfg.real_share)) if len(bank) else cfg.batch_size
    ki = rng.integers(0, len(real), n_real)
    kb = rng.integers(0, len(bank), cfg.batch_size - n_real) if len(bank) else np.zeros(0, np.int64)
    imgs = np.concatenate([real.dense(ki), bank.dense(kb)]) if len(kb) else real.dense(ki)
    poses = np.concatenate([real.poses[ki], bank.poses[kb]]) if len(kb) else real.poses[ki]
    return augment_batch(imgs, poses, rng, resolution, cfg.max_shift, cfg.drop, cfg.rotate)


def _same_config(saved: dict, cfg: EncoderStageConfig) -> bool:
    """Whether a state's config is ``cfg``; fields added since it was written must be at their
    defaults (so runs from before them still resume)."""
    now, default = asdict(cfg), asdict(EncoderStageConfig())
    return all(saved.get(k, default[k]) == v for k, v in now.items()) and set(saved) <= set(now)


def _init_path(init_state: str) -> Path:
    """``init_state`` as a file: ``shipped`` names the package's shipped model."""
    if init_state == "shipped":
        from ...checkpoint import DEFAULT_CHECKPOINT

        return Path(DEFAULT_CHECKPOINT)
    return Path(init_state)


def _encoder_from_checkpoint(model: BEVDiffLoc, path: Path) -> None:
    """Copy the encoder (``mfa`` + ``vit``) of the model checkpoint ``path`` into ``model``; ValueError
    naming the file when its encoder is another architecture (the place heads are always fresh: they
    belong to the area a model was trained for)."""
    from ...checkpoint import load_checkpoint

    src, _ = load_checkpoint(path)
    try:
        model.mfa.load_state_dict(src.mfa.state_dict())
        # a projection (model.feature_proj) that the source has not starts fresh; nothing else may be
        # missing
        missing, unexpected = model.vit.load_state_dict(src.vit.state_dict(), strict=False)
        if unexpected or any(not k.startswith("proj.") for k in missing):
            raise RuntimeError(f"missing keys {missing}, unexpected keys {unexpected}")
    except RuntimeError as exc:
        raise ValueError(f"encoder.init_state {path}: its encoder does not fit this run's model settings "
                         f"(model.*: rotations, CNN widths and blocks, pooling, feature_proj must match): "
                         f"{exc}") from exc


def train_encoder(model: BEVDiffLoc, codec: PoseCodec, centres: np.ndarray, real: ViewSet, bank: ViewSet,
                  cfg: EncoderStageConfig, out: Path, *, progress: bool = True, log=print) -> EncoderHeads:
    """Train ``model.mfa`` + ``model.vit`` (+ heads) in place; state in ``out/encoder_state.pt``
    (resumed when present). Returns the heads. A CSV log goes to ``out/encoder_log.csv``."""
    out.mkdir(parents=True, exist_ok=True)
    heads = EncoderHeads(model.config.feature_dim, len(centres), cfg.heading_bins)
    params = list(model.mfa.parameters()) + list(model.vit.parameters()) + list(heads.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    loop = StepLoop("encoder stage", out / "encoder_state.pt", out / "encoder_log.csv",
                    {"model": model, "heads": heads}, params, opt, asdict(cfg), cfg.steps, cfg.lr,
                    cfg.warmup_steps, cfg.grad_clip, cfg.checkpoint_every, columns=LOG_COLUMNS,
                    same_config=lambda saved: _same_config(saved, cfg),
                    partial=frozenset({"heads"}))  # a state from before the offset head
    start = None
    # steps 0: init_state's encoder as it is (a saved state of another run there is neither read nor
    # touched); nothing is trained or saved and the heads stay fresh
    if (cfg.steps == 0 or not loop.state_path.is_file()) and cfg.init_state:
        init = _init_path(cfg.init_state)
        if not init.is_file():
            raise ValueError(f"encoder.init_state {init} does not exist; give an encoder_state.pt of a "
                             f"finished encoder stage, a model checkpoint (.pt) or 'shipped'")
        st = torch.load(init, map_location="cpu", weights_only=True)
        if isinstance(st, dict) and st.get("format") == "bevdiffloc":  # a whole model: its encoder only
            _encoder_from_checkpoint(model, init)
            log(f"encoder stage: encoder weights from the model {init}, fresh heads, optimiser and schedule")
        else:
            model.load_state_dict(st["model"])
            heads.load_state_dict(st["heads"], strict=False)  # heads added since then start afresh
            log(f"encoder stage: weights from {init} (step {st['step']}), fresh optimiser and schedule")
        start = 0
    cen = torch.as_tensor(centres, dtype=torch.float32)
    res = model.config.bev.resolution
    model.train()
    heads.train()

    def step_fn(step: int):
        imgs, labels = _draw(step, real, bank, cfg, res)
        lab = torch.as_tensor(labels, dtype=torch.float32)
        cell = torch.cdist(lab[:, :2], cen).argmin(1)
        head = torch.as_tensor(heading_bin(labels[:, 2], cfg.heading_bins))
        code = torch.as_tensor(codec.encode(labels), dtype=torch.float32)
        lc, lh, lp, lo = heads(model.encode(torch.from_numpy(imgs).unsqueeze(1)))
        parts = {"cell_loss": F.cross_entropy(lc, cell, label_smoothing=cfg.label_smoothing),
                 "heading_loss": F.cross_entropy(lh, head, label_smoothing=cfg.label_smoothing),
                 "pose_loss": F.l1_loss(lp, code),
                 "offset_loss": F.l1_loss(lo, (lab[:, :2] - cen[cell]) / cfg.offset_scale)}
        loss = (cfg.w_cell * parts["cell_loss"] + cfg.w_heading * parts["heading_loss"]
                + cfg.w_pose * parts["pose_loss"] + cfg.w_offset * parts["offset_loss"])
        extra = {k: v.item() for k, v in parts.items()}
        extra["cell_acc"] = (lc.argmax(1) == cell).float().mean().item()
        extra["heading_acc"] = (lh.argmax(1) == head).float().mean().item()
        return loss, extra

    if cfg.steps:
        run_steps(loop, step_fn, start=start, progress=progress, log=log)
    model.eval()
    heads.eval()
    return heads
