"""Training loop: the paper's recipe (Sec. IV-A, REFERENCE §5) on CPU, one GPU or several (torchrun/DDP).

Recipe: AdamW (peak lr 5e-4, weight decay 0.01), linear warm-up for 5 epochs then cosine to
``min_lr``, batch 16 tuples, gradient-norm clip 1.0, fp16 autocast + loss scaling on CUDA, 150 epochs.
The schedule is stepped per optimiser step.

Determinism and exact resume: every random choice is a function of the config seed and a position,
never of a stream that depends on how the work was split:

- the data order of epoch e is a permutation drawn from (seed, e);
- item k of epoch e (augmentation draws, the diffusion step k and noise eps of its loss) comes
  from (seed, e, k) (``dataset.item_rng``), whatever worker or rank computes it.

So a run resumed from a checkpoint (model, optimiser, scheduler, scaler, the torch/numpy/python RNG
states, epoch and step position) continues exactly where it stopped and ends bitwise equal to an
uninterrupted run; and W ranks with batch b/W on disjoint slices of each global batch compute the
same update as one process with batch b (gradients are averaged by DDP; BatchNorm statistics are
synchronised across ranks, with a gloo-capable implementation on CPU).

Launch several processes with ``torchrun --nproc_per_node=N -m bevdiffloc_core.cli.train ...``
(gloo on CPU, nccl on CUDA); the environment variables RANK / WORLD_SIZE / LOCAL_RANK select the role.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from ..checkpoint import plain, save_checkpoint
from ..estimator import Estimator
from ..evaluate import pose_errors, summarise
from ..model.network import BEVDiffLoc
from ..model.posecode import PoseCodec
from ..model.presets import ModelConfig, get_preset
from .augment import AugmentConfig
from .dataset import TupleDataset, load_sequences, pose_stats

__all__ = [
    "TrainConfig",
    "Trainer",
    "TrainError",
    "lr_factor",
    "epoch_order",
    "DistSyncBatchNorm",
    "convert_sync_batchnorm",
    "load_config",
]

STATE_FILE = "last_state.pt"
MODEL_FILE = "model.pt"
LOG_FILE = "train_log.csv"
LOG_FIELDS = (
    "epoch",
    "step",
    "global_step",
    "lr",
    "loss",
    "grad_norm",
    "tuples_per_s",
    "wall_s",
    "val_loss",
    "val_sr",
    "val_mean_t",
    "val_median_t",
    "val_mean_y",
    "val_median_y",
)


class TrainError(ValueError):
    """A training configuration or state that cannot be used; the message names the field or file."""


@dataclass
class TrainConfig:
    """Training run settings (YAML keys of the same names; `augment` and `model` are nested mappings).

    train_bags / val_bags: bag paths (project layout). val_bags empty: validation on a fixed subset
    of the training tuples without augmentation (a fit check, not a held-out score).
    preset + model: ModelConfig preset and field overrides; mfa False = plain CNN (num_rotations 1).
    tuples_per_epoch: draw this many tuples per epoch (all when None); epochs, batch_size, lr,
    weight_decay, warmup_epochs, min_lr, grad_clip: the optimisation recipe.
    checkpoint_every (epochs) / checkpoint_every_steps (0 = off): resumable state in out_dir.
    val_every (epochs, 0 = off), val_tuples, val_samples, val_steps: validation size and sampler.
    aux_pose_weight: weight of an auxiliary L1 regression of each frame's pose code from F_P (a head
    outside the model; 0 = the paper's Eq. 7 loss alone). init_checkpoint: start from these model
    weights (same ModelConfig) instead of a random initialisation.
    cpu_bf16: bfloat16 autocast of the forward pass when training on the CPU (``amp`` is CUDA's fp16
    autocast and is ignored on the CPU). Off by default: faster on CPUs with AVX512-BF16/AMX (a
    small-preset step with MFA N_R = 8: 1.09 s instead of 1.48 s, measured), but a run with it has not
    been compared for accuracy with a float32 run.
    fault_sigkill_at_step: test hook, the process SIGKILLs itself before that global step.
    """

    train_bags: list[str] = field(default_factory=list)
    val_bags: list[str] = field(default_factory=list)
    out_dir: str = "runs/train"
    cache_dir: str | None = None
    preset: str = "small"
    model: dict = field(default_factory=dict)
    mfa: bool = True
    spacing: int = 2
    epochs: int = 150
    batch_size: int = 16
    tuples_per_epoch: int | None = None
    lr: float = 5e-4
    weight_decay: float = 0.01
    warmup_epochs: float = 5.0
    min_lr: float = 0.0
    grad_clip: float = 1.0
    amp: bool = True
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    num_workers: int = 0
    checkpoint_every: int = 1
    checkpoint_every_steps: int = 0
    val_every: int = 5
    val_tuples: int = 256
    val_samples: int = 8
    val_steps: int = 10
    resume: bool = True
    cache_images: bool = True
    progress: bool = True
    tensorboard: bool = True
    aux_pose_weight: float = 0.0
    init_checkpoint: str | None = None
    cpu_bf16: bool = False
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    fault_sigkill_at_step: int | None = None

    def __post_init__(self) -> None:
        if isinstance(self.augment, dict):
            self.augment = AugmentConfig.from_dict(self.augment)
        self.train_bags = [str(b) for b in self.train_bags]
        self.val_bags = [str(b) for b in self.val_bags]
        for name in ("epochs", "batch_size", "spacing"):
            if int(getattr(self, name)) < 1:
                raise TrainError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.weight_decay < 0 or self.warmup_epochs < 0 or self.min_lr < 0:
            raise TrainError(
                f"train: need lr > 0, weight_decay >= 0, warmup_epochs >= 0, min_lr >= 0 "
                f"(got {self.lr}, {self.weight_decay}, {self.warmup_epochs}, {self.min_lr})"
            )
        if self.tuples_per_epoch is not None and self.tuples_per_epoch < self.batch_size:
            raise TrainError(
                f"train.tuples_per_epoch ({self.tuples_per_epoch}) must be >= batch_size ({self.batch_size})"
            )

    def model_config(self) -> ModelConfig:
        """The ModelConfig of this run (preset + overrides + the MFA ablation switch)."""
        over = dict(self.model)
        if "bev" in over and isinstance(over["bev"], dict):
            from ..bev import BEVConfig

            over["bev"] = BEVConfig(**{**dataclasses.asdict(get_preset(self.preset).bev), **over["bev"]})
        cfg = get_preset(self.preset, **over)
        return cfg.replace(num_rotations=1) if not self.mfa else cfg

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["augment"] = self.augment.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise TrainError(
                f"train config: unknown keys {sorted(unknown)}; known: "
                f"{sorted(f.name for f in dataclasses.fields(cls))}"
            )
        try:
            return cls(**d)
        except (TypeError, ValueError) as exc:
            raise TrainError(f"train config: {exc}") from exc


def _set_dotted(d: dict, key: str, value) -> None:
    parts = key.split(".")
    cur = d
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
        if not isinstance(cur, dict):
            raise TrainError(f"override {key}: {p} is not a mapping")
    cur[parts[-1]] = value


def load_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """TrainConfig from a YAML file plus `key=value` overrides (dotted keys, YAML values: augment.tau=3)."""
    import yaml

    d: dict = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise TrainError(f"config file {p} not found")
        try:
            d = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            raise TrainError(f"config file {p} is not valid YAML: {exc}") from exc
        if not isinstance(d, dict):
            raise TrainError(f"config file {p} must hold a mapping of train settings")
    for item in overrides or []:
        if "=" not in item:
            raise TrainError(
                f"override {item!r} must look like key=value (e.g. epochs=10, augment.enabled=false)"
            )
        k, v = item.split("=", 1)
        _set_dotted(d, k.strip(), yaml.safe_load(v))
    return TrainConfig.from_dict(d)


def lr_factor(step: int, warmup_steps: int, total_steps: int, min_ratio: float = 0.0) -> float:
    """Learning-rate multiplier: linear warm-up (step+1)/warmup, then cosine from 1 to min_ratio."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(total_steps - warmup_steps, 1)
    t = min(max(step - warmup_steps, 0) / span, 1.0)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def epoch_order(n_items: int, epoch: int, seed: int, take: int | None, batch_size: int) -> np.ndarray:
    """Item order of one epoch: a permutation from (seed, epoch), cut to whole batches (`take` items max)."""
    perm = np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch), 7919])).permutation(n_items)
    if take is not None:
        perm = perm[: min(int(take), n_items)]
    return perm[: (len(perm) // batch_size) * batch_size]


# ------------------------------------------------------------------------------------ BatchNorm sync


class _AllReduceSum(torch.autograd.Function):
    """Sum over ranks whose backward is again the sum over ranks (gradient of a global statistic)."""

    @staticmethod
    def forward(ctx, x):
        y = x.clone()
        dist.all_reduce(y)
        return y

    @staticmethod
    def backward(ctx, g):
        g = g.clone()
        dist.all_reduce(g)
        return g


class DistSyncBatchNorm(nn.BatchNorm2d):
    """BatchNorm2d with batch statistics over all ranks; works with gloo on CPU (torch's needs a GPU).

    Training: mean and biased variance from the all-reduced per-channel count, sum and sum of
    squares; running statistics updated with the unbiased variance like nn.BatchNorm2d. Evaluation
    and a single process: plain BatchNorm2d.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (
            self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1
        ):
            return super().forward(x)
        c = x.shape[1]
        xd = x.double()
        n_local = torch.tensor([x.numel() / c], dtype=torch.float64, device=x.device)
        stats = torch.cat([xd.sum(dim=(0, 2, 3)), (xd * xd).sum(dim=(0, 2, 3)), n_local])
        stats = _AllReduceSum.apply(stats)
        n = stats[-1]
        mean = stats[:c] / n
        var = (stats[c : 2 * c] / n - mean * mean).clamp_min(0.0)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                unbiased = var * n / (n - 1).clamp_min(1.0)
                self.running_mean.mul_(1 - m).add_(m * mean.to(self.running_mean.dtype))
                self.running_var.mul_(1 - m).add_(m * unbiased.to(self.running_var.dtype))
        inv = torch.rsqrt(var + self.eps)
        y = (xd - mean.view(1, c, 1, 1)) * inv.view(1, c, 1, 1)
        y = y.to(x.dtype)
        if self.affine:
            y = y * self.weight.view(1, c, 1, 1) + self.bias.view(1, c, 1, 1)
        return y


def convert_sync_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every nn.BatchNorm2d by DistSyncBatchNorm (same parameters and buffers)."""
    out = module
    if isinstance(module, nn.BatchNorm2d) and not isinstance(module, DistSyncBatchNorm):
        out = DistSyncBatchNorm(
            module.num_features, module.eps, module.momentum, module.affine, module.track_running_stats
        )
        out.load_state_dict(module.state_dict())
    for name, child in module.named_children():
        out.add_module(name, convert_sync_batchnorm(child))
    return out


class _LossModule(nn.Module):
    """model + per-sample loss: what DDP wraps (its forward is the whole training objective).

    aux_weight > 0 adds an auxiliary head (not part of the model or its checkpoint) that regresses
    each frame's pose code from its feature F_P with an L1 loss: a direct training signal for the
    encoder, which the Eq. 7 loss reaches only through the denoiser.
    """

    def __init__(self, model: BEVDiffLoc, aux_weight: float = 0.0) -> None:
        super().__init__()
        self.model = model
        self.aux_weight = float(aux_weight)
        d, p = model.config.feature_dim, model.config.pose_dim
        self.aux = nn.Sequential(nn.Linear(d, 256), nn.ReLU(), nn.Linear(256, p)) if aux_weight > 0 else None

    def forward(self, images: torch.Tensor, x0: torch.Tensor, seeds: list[int]) -> torch.Tensor:
        """images (b, T, 1, H, W), x0 (b, T, 4) pose codes -> mean of the per-sample losses (Eq. 7).

        Sample i draws its diffusion step and noise from a generator seeded with seeds[i], so the
        loss of a sample does not depend on the rest of its batch (DDP split, resume).
        """
        b, t = images.shape[:2]
        feats = self.model.encode(images.flatten(0, 1)).view(b, t, -1)
        gens = [torch.Generator(device=images.device).manual_seed(int(s)) for s in seeds]
        losses = [
            self.model.loss(feats[i : i + 1], x0[i : i + 1].to(feats.dtype), generator=g)
            for i, g in enumerate(gens)
        ]
        loss = torch.stack(losses).float().mean()
        if self.aux is not None:
            loss = loss + self.aux_weight * F.l1_loss(self.aux(feats).float(), x0.float())
        return loss


# ------------------------------------------------------------------------------------ trainer


def _collate(items: list[dict]) -> dict:
    return {
        "images": torch.stack([it["images"] for it in items]),
        "poses": torch.stack([it["poses"] for it in items]),
        "kind": torch.tensor([it["kind"] for it in items]),
        "seed": [it["seed"] for it in items],
        "seq": torch.tensor([it["seq"] for it in items]),
        "index": torch.tensor([it["index"] for it in items]),
    }


class _ListSampler(torch.utils.data.Sampler):
    def __init__(self, indices) -> None:
        self.indices = [int(i) for i in indices]

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def _rng_states() -> dict:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": [
            np_state[0],
            torch.from_numpy(np.asarray(np_state[1]).astype(np.int64)),
            int(np_state[2]),
            int(np_state[3]),
            float(np_state[4]),
        ],
        "python": _py_state_plain(random.getstate()),
    }


def _py_state_plain(state):
    version, internal, gauss = state
    return [int(version), list(internal), gauss]


def _set_rng_states(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    if s.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])
    n = s["numpy"]
    np.random.set_state((str(n[0]), n[1].numpy().astype(np.uint32), int(n[2]), int(n[3]), float(n[4])))
    p = s["python"]
    random.setstate((int(p[0]), tuple(int(v) for v in p[1]), p[2]))


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class Trainer:
    """One training run (this process's share of it under torchrun).

    Files in ``out_dir``: ``last_state.pt`` (resumable state), ``model.pt`` (a checkpoint for the
    Estimator after each save: weights, config, pose statistics, map bounds), ``train_log.csv`` (one
    row per epoch, validation columns where run), ``config.json`` (the config used), and TensorBoard
    events in ``tb/`` when tensorboard is installed.
    """

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.rank, self.world = self._init_distributed()
        self.device = self._pick_device()
        if cfg.threads:
            torch.set_num_threads(int(cfg.threads))
        _seed_everything(cfg.seed)
        if not cfg.train_bags:
            raise TrainError("train.train_bags is empty: give the training bags (--train-bags or the config)")
        if cfg.batch_size % self.world:
            raise TrainError(
                f"batch_size {cfg.batch_size} must be divisible by the number of ranks {self.world}"
            )
        self.out = Path(cfg.out_dir)
        self.model_config = cfg.model_config()
        bev = self.model_config.bev
        cache = Path(cfg.cache_dir) if cfg.cache_dir else self.out / "cache"
        if self.rank == 0:  # rank 0 builds the scan caches, the others wait and read them
            self.sequences = load_sequences(cfg.train_bags, bev, cache, progress=cfg.progress)
        self._barrier()
        if self.rank != 0:
            self.sequences = load_sequences(cfg.train_bags, bev, cache, progress=False)
        self.codec: PoseCodec = pose_stats(self.sequences)
        self.dataset = TupleDataset(
            self.sequences,
            bev,
            spacing=cfg.spacing,
            size=self.model_config.tuple_size,
            augment=cfg.augment if cfg.augment.enabled else None,
            seed=cfg.seed,
            cache_images=cfg.cache_images,
            progress=cfg.progress and self.rank == 0,
        )
        self.val_dataset = self._make_val_dataset(bev, cache)
        torch.manual_seed(cfg.seed)
        self.model = BEVDiffLoc(self.model_config).to(self.device)
        self._init_aux: dict | None = None
        if cfg.init_checkpoint:
            self._init_from(cfg.init_checkpoint)
        self.loss_module: nn.Module = _LossModule(self.model, cfg.aux_pose_weight).to(self.device)
        self.aux_head = self.loss_module.aux
        if self.aux_head is not None and self._init_aux:
            self.aux_head.load_state_dict(self._init_aux)
        if self.world > 1:
            self.loss_module = (
                convert_sync_batchnorm(self.loss_module)
                if self.device.type == "cpu"
                else nn.SyncBatchNorm.convert_sync_batchnorm(self.loss_module)
            )
            self.model = self.loss_module.model
            self.aux_head = self.loss_module.aux
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.loss_module = nn.parallel.DistributedDataParallel(
                self.loss_module, device_ids=ids, broadcast_buffers=False
            )
        params = list(self.model.parameters()) + (
            [] if self.aux_head is None else list(self.aux_head.parameters())
        )
        self.optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        n_take = (
            len(self.dataset)
            if cfg.tuples_per_epoch is None
            else min(cfg.tuples_per_epoch, len(self.dataset))
        )
        self.steps_per_epoch = n_take // cfg.batch_size
        if self.steps_per_epoch < 1:
            raise TrainError(
                f"{len(self.dataset)} training tuples are fewer than one batch of {cfg.batch_size}"
            )
        self.total_steps = self.steps_per_epoch * cfg.epochs
        warm = int(round(cfg.warmup_epochs * self.steps_per_epoch))
        ratio = cfg.min_lr / cfg.lr
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(s, warm, self.total_steps, ratio)
        )
        self.use_amp = bool(cfg.amp and self.device.type == "cuda")
        self.use_cpu_bf16 = bool(cfg.cpu_bf16 and self.device.type == "cpu")
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.epoch, self.step_in_epoch, self.global_step = 0, 0, 0
        self._acc = [0.0, 0.0, 0, 0.0]  # this epoch so far: loss sum, grad-norm sum, steps, seconds
        self.history: list[dict] = []
        self._tb = None

    # ---- setup helpers
    def _init_distributed(self) -> tuple[int, int]:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return 0, 1
        if not dist.is_initialized():
            backend = "nccl" if torch.cuda.is_available() and self.cfg.device != "cpu" else "gloo"
            dist.init_process_group(backend=backend)
        return dist.get_rank(), dist.get_world_size()

    def _pick_device(self) -> torch.device:
        want = self.cfg.device
        if want == "auto":
            want = "cuda" if torch.cuda.is_available() else "cpu"
        if want.startswith("cuda"):
            if not torch.cuda.is_available():
                raise TrainError("train.device is cuda but no CUDA device is available; use device=cpu")
            if self.world > 1:
                local = int(os.environ.get("LOCAL_RANK", "0"))
                torch.cuda.set_device(local)
                return torch.device("cuda", local)
        return torch.device(want)

    def _barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def _make_val_dataset(self, bev, cache: Path) -> TupleDataset | None:
        cfg = self.cfg
        if cfg.val_every <= 0 or cfg.val_tuples <= 0:
            return None
        if cfg.val_bags:
            seqs = load_sequences(cfg.val_bags, bev, cache, progress=cfg.progress and self.rank == 0)
            ds = TupleDataset(
                seqs, bev, spacing=cfg.spacing, size=self.model_config.tuple_size, seed=cfg.seed + 1
            )
        else:
            ds = TupleDataset(
                self.sequences, bev, spacing=cfg.spacing, size=self.model_config.tuple_size, seed=cfg.seed + 1
            )
        n = len(ds)
        pick = np.linspace(0, n - 1, min(cfg.val_tuples, n)).round().astype(np.int64)
        return TupleDataset(
            ds.sequences,
            bev,
            spacing=cfg.spacing,
            size=self.model_config.tuple_size,
            seed=cfg.seed + 1,
            items=ds.items[np.unique(pick)],
            cache_images=cfg.cache_images,
        )

    def map_info(self) -> dict:
        """Map metadata shared by the training bags (per-sequence keys dropped) plus the trained
        area's bounds [xmin, ymin, xmax, ymax] (training positions + 50 m margin)."""
        per_sequence = {"sequence", "split"}
        info = {
            k: v
            for k, v in self.sequences[0].map_info.items()
            if k not in per_sequence and all(s.map_info.get(k) == v for s in self.sequences)
        }
        xy = np.concatenate([s.poses[s.valid][:, :2, 3] for s in self.sequences])
        margin = 50.0
        info["bounds"] = [
            float(xy[:, 0].min() - margin),
            float(xy[:, 1].min() - margin),
            float(xy[:, 0].max() + margin),
            float(xy[:, 1].max() + margin),
        ]
        info.setdefault("frame_id", str(info.get("map_frame", "map")))
        return info

    def _init_from(self, path) -> None:
        """Start from a model checkpoint, or from a training state (``last_state.pt``: model and
        auxiliary head, for fine-tuning with another recipe); the optimiser and schedule start afresh."""
        from ..checkpoint import load_checkpoint

        try:
            raw = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:  # noqa: BLE001 - load_checkpoint below names what is wrong with the file
            raw = None
        if isinstance(raw, dict) and raw.get("format") == "bevdiffloc-train-state":
            theirs = TrainConfig.from_dict(raw["config"]).model_config().to_dict()
            if theirs != self.model_config.to_dict():
                raise TrainError(
                    f"init_checkpoint {path} has another model config than this run; "
                    f"use a training state of the same preset and overrides"
                )
            self.model.load_state_dict(raw["model"])
            self._init_aux = raw.get("aux_head") or None
            return
        model, meta = load_checkpoint(path)
        if meta["config"] != self.model_config.to_dict():
            raise TrainError(
                f"init_checkpoint {path} has another model config than this run; "
                f"use a checkpoint of the same preset and overrides"
            )
        self.model.load_state_dict(model.state_dict())

    # ---- state
    def state_dict(self) -> dict:
        return {
            "format": "bevdiffloc-train-state",
            "config": self.cfg.to_dict(),
            "model": self.model.state_dict(),
            "aux_head": {} if self.aux_head is None else self.aux_head.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "rng": _rng_states(),
            "epoch": self.epoch,
            "step_in_epoch": self.step_in_epoch,
            "global_step": self.global_step,
            "epoch_acc": [float(self._acc[0]), float(self._acc[1]), int(self._acc[2]), float(self._acc[3])],
            "history": json.dumps(plain(self.history)),
        }

    def save_state(self) -> Path | None:
        """Write the resumable state (atomic) and a model checkpoint; rank 0 only."""
        if self.rank != 0:
            return None
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / STATE_FILE
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)
        self.save_model(self.out / MODEL_FILE)
        return path

    def save_model(self, path) -> Path:
        """Checkpoint for the Estimator (weights + config + pose stats + map info + training summary)."""
        last = self.history[-1] if self.history else {}
        info = {
            "epochs_done": self.epoch,
            "global_step": self.global_step,
            "steps_per_epoch": self.steps_per_epoch,
            "train_bags": [Path(b).name for b in self.cfg.train_bags],
            "seed": self.cfg.seed,
            "augment": self.cfg.augment.to_dict() if self.cfg.augment.enabled else None,
            "mfa": self.cfg.mfa,
            "last": last,
        }
        return save_checkpoint(
            path, self.model, pose_stats=self.codec, map_info=self.map_info(), train_info=info
        )

    def load_state(self, path) -> None:
        """Resume from a state file written by :meth:`save_state` (same config required)."""
        try:
            s = torch.load(path, map_location="cpu", weights_only=True)
        except (RuntimeError, OSError, EOFError) as exc:
            raise TrainError(
                f"training state {path} is unreadable ({exc}); delete it to start afresh"
            ) from exc
        if s.get("format") != "bevdiffloc-train-state":
            raise TrainError(f"{path} is not a bevdiffloc training state")
        mine, theirs = self._resume_key(self.cfg.to_dict()), self._resume_key(s["config"])
        if mine != theirs:
            diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise TrainError(
                f"training state {path} was written with a different config ({diff}); "
                f"use another out_dir or resume=false"
            )
        self.model.load_state_dict(s["model"])
        if self.aux_head is not None:
            self.aux_head.load_state_dict(s["aux_head"])
        self.optimizer.load_state_dict(s["optimizer"])
        self.scheduler.load_state_dict(s["scheduler"])
        self.scaler.load_state_dict(s["scaler"])
        _set_rng_states(s["rng"])
        self.epoch, self.step_in_epoch, self.global_step = (
            int(s["epoch"]),
            int(s["step_in_epoch"]),
            int(s["global_step"]),
        )
        self.history = json.loads(s["history"])
        acc = s.get("epoch_acc", [0.0, 0.0, 0, 0.0])
        self._acc = [float(acc[0]), float(acc[1]), int(acc[2]), float(acc[3])]

    @staticmethod
    def _resume_key(d: dict) -> dict:
        skip = {
            "out_dir",
            "cache_dir",
            "progress",
            "resume",
            "tensorboard",
            "num_workers",
            "threads",
            "fault_sigkill_at_step",
            "checkpoint_every",
            "checkpoint_every_steps",
            "val_every",
            "epochs",
            "device",
        }
        d = {"cpu_bf16": False, **d}  # states written before the option existed trained in float32
        return {k: v for k, v in d.items() if k not in skip}

    # ---- training
    def fit(self) -> list[dict]:
        """Train to cfg.epochs (resuming from out_dir when a state exists); returns the epoch log rows."""
        cfg = self.cfg
        state = self.out / STATE_FILE
        if cfg.resume and state.is_file():
            self.load_state(state)
            if self.rank == 0:
                tqdm.write(f"resuming {state}: epoch {self.epoch}, step {self.step_in_epoch}")
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.json").write_text(json.dumps(plain(cfg.to_dict()), indent=2))
            self._rewrite_log()
            self._open_tensorboard()
        while self.epoch < cfg.epochs:
            row = self._train_epoch()
            self.epoch += 1
            self.step_in_epoch = 0
            if (
                self.val_dataset is not None
                and cfg.val_every > 0
                and (self.epoch % cfg.val_every == 0 or self.epoch == cfg.epochs)
            ):
                row.update(self.validate())
            self.history.append(row)
            self._log_row(row)
            if cfg.checkpoint_every > 0 and (
                self.epoch % cfg.checkpoint_every == 0 or self.epoch == cfg.epochs
            ):
                self.save_state()
            self._barrier()
        if self._tb is not None:
            self._tb.close()
        return self.history

    def _loader(self, order: np.ndarray):
        lb = self.cfg.batch_size // self.world
        b = self.cfg.batch_size
        local = (
            np.concatenate(
                [order[j * b + self.rank * lb : j * b + (self.rank + 1) * lb] for j in range(len(order) // b)]
            )
            if len(order)
            else order
        )
        local = local[self.step_in_epoch * lb :]
        return torch.utils.data.DataLoader(
            self.dataset,
            batch_size=lb,
            sampler=_ListSampler(local),
            num_workers=self.cfg.num_workers,
            collate_fn=_collate,
            persistent_workers=False,
            drop_last=True,
        )

    def _train_epoch(self) -> dict:
        cfg = self.cfg
        self.dataset.set_epoch(self.epoch)
        order = epoch_order(len(self.dataset), self.epoch, cfg.seed, cfg.tuples_per_epoch, cfg.batch_size)
        if self.step_in_epoch == 0:
            self._acc = [0.0, 0.0, 0, 0.0]
        self.loss_module.train()
        acc = self._acc
        t_last = time.perf_counter()
        bar = tqdm(
            self._loader(order),
            total=self.steps_per_epoch - self.step_in_epoch,
            desc=f"epoch {self.epoch + 1}/{cfg.epochs}",
            unit="step",
            disable=not (cfg.progress and self.rank == 0),
            leave=False,
        )
        for batch in bar:
            if cfg.fault_sigkill_at_step is not None and self.global_step == cfg.fault_sigkill_at_step:
                os.kill(os.getpid(), signal.SIGKILL)
            loss, gnorm = self._train_step(batch)
            now = time.perf_counter()
            acc[0] += loss
            acc[1] += gnorm
            acc[2] += 1
            acc[3] += now - t_last
            t_last = now
            self.step_in_epoch += 1
            self.global_step += 1
            rate = acc[2] * cfg.batch_size / max(acc[3], 1e-9)
            bar.set_postfix(
                loss=f"{loss:.4f}", tup_s=f"{rate:.1f}", lr=f"{self.scheduler.get_last_lr()[0]:.2e}"
            )
            if (
                cfg.checkpoint_every_steps > 0
                and self.global_step % cfg.checkpoint_every_steps == 0
                and self.step_in_epoch < self.steps_per_epoch
            ):
                self.save_state()
        bar.close()
        loss_mean, norm_mean = self._mean_over_ranks(acc[0], acc[1], acc[2])
        return {
            "epoch": self.epoch + 1,
            "step": self.steps_per_epoch,
            "global_step": self.global_step,
            "lr": self.scheduler.get_last_lr()[0],
            "loss": loss_mean,
            "grad_norm": norm_mean,
            "tuples_per_s": acc[2] * cfg.batch_size / max(acc[3], 1e-9),
            "wall_s": acc[3],
        }

    def _mean_over_ranks(self, loss_sum: float, norm_sum: float, n: int) -> tuple[float, float]:
        if n == 0:
            return float("nan"), float("nan")
        # the loss of one step is the rank-local mean; the global mean is the mean over ranks
        t = torch.tensor([loss_sum / n, norm_sum / n], dtype=torch.float64)
        if self.world > 1:
            dist.all_reduce(t)
            t /= self.world
        return float(t[0]), float(t[1])

    def _train_step(self, batch: dict) -> tuple[float, float]:
        cfg = self.cfg
        images = batch["images"].to(self.device, non_blocking=True)
        x0 = self.codec.encode(batch["poses"].double()).float().to(self.device)
        self.optimizer.zero_grad(set_to_none=True)
        dtype = torch.bfloat16 if self.use_cpu_bf16 else torch.float16
        autocast = self.use_amp or self.use_cpu_bf16
        with torch.autocast(device_type=self.device.type, dtype=dtype, enabled=autocast):
            loss = self.loss_module(images, x0, batch["seed"])
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)
        gnorm = torch.nn.utils.clip_grad_norm_(
            [p for g in self.optimizer.param_groups for p in g["params"]],
            cfg.grad_clip if cfg.grad_clip > 0 else float("inf"),
        )
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        return float(loss.detach()), float(gnorm)

    # ---- validation
    @torch.no_grad()
    def validate(self) -> dict:
        """Loss and localisation metrics (newest frame, Estimator path) on the validation tuples (rank 0)."""
        out: dict = {}
        if self.rank == 0 and self.val_dataset is not None:
            out = self._validate_local()
        self._barrier()
        return out

    def _validate_local(self) -> dict:
        cfg = self.cfg
        ds = self.val_dataset
        est = Estimator(self.model, {"codec": self.codec, "map_info": {}}, device=self.device, seed=cfg.seed,
                        thread_policy="fixed")  # leaves the training's thread count alone
        losses, preds, gts = [], [], []
        for start in range(0, len(ds), 32):
            items = [ds[k] for k in range(start, min(start + 32, len(ds)))]
            batch = _collate(items)
            images = batch["images"].to(self.device)
            b, t = images.shape[:2]
            feats = est.encode_images(images.flatten(0, 1)[:, 0]).view(b, t, -1)
            x0 = self.codec.encode(batch["poses"].double()).float().to(self.device)
            gens = [torch.Generator(device=self.device).manual_seed(int(s)) for s in batch["seed"]]
            losses += [
                float(self.model.loss(feats[i : i + 1], x0[i : i + 1], generator=g))
                for i, g in enumerate(gens)
            ]
            for e in est.localize_batch(feats, cfg.val_samples, cfg.val_steps, seed=cfg.seed + start):
                preds.append(e.pose)
            gts.append(batch["poses"][:, -1].double().numpy())
        self.model.train()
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

    # ---- logging
    def _open_tensorboard(self) -> None:
        if not self.cfg.tensorboard:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard not installed: CSV log only
            return
        self._tb = SummaryWriter(str(self.out / "tb"))

    def _rewrite_log(self) -> None:
        """The CSV log holds exactly the epochs in the (resumed) history: rows written after the
        last saved state by a killed run are dropped."""
        path = self.out / LOG_FILE
        with path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction="ignore")
            w.writeheader()
            for row in self.history:
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})

    def _log_row(self, row: dict) -> None:
        if self.rank != 0:
            return
        path = self.out / LOG_FILE
        new = not path.is_file()
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        if self._tb is not None:
            for k, v in row.items():
                if k not in ("epoch", "step") and isinstance(v, (int, float)) and math.isfinite(v):
                    self._tb.add_scalar(k, v, row["global_step"])
        try:
            from ..evaluate import plot_learning_curve

            plot_learning_curve(path, self.out / "learning_curve.png", title=f"{self.out.name}")
        except (OSError, ValueError) as exc:  # a figure must never stop training
            tqdm.write(f"learning curve not drawn: {exc}")
        msg = f"epoch {row['epoch']}: loss {row['loss']:.4f}, {row['tuples_per_s']:.1f} tuples/s"
        if "val_sr" in row:
            msg += (
                f", val loss {row['val_loss']:.4f}, SR {row['val_sr']:.1f} %, e_t {row['val_mean_t']:.2f} m, "
                f"e_y {row['val_mean_y']:.2f} deg"
            )
        if self.cfg.progress:
            tqdm.write(msg)
