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

The pieces live beside this module: ``config`` (TrainConfig, YAML, schedule), ``distributed``
(process group, synchronised BatchNorm), ``state`` (the resumable state file, RNG states),
``objective`` (the loss and the auxiliary head), ``log`` (CSV / TensorBoard). Their public names are
importable from here as well.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ...checkpoint import load_checkpoint, plain, save_checkpoint
from ...model.network import BEVDiffLoc
from ...model.posecode import PoseCodec
from ...progress import progress as progress_bar
from ...progress import write as progress_write
from ..config import TrainConfig, TrainError, epoch_order, load_config, lr_factor
from ..dataset import TupleDataset, load_sequences, map_info_of, pose_stats
from .distributed import (
    DistSyncBatchNorm,
    barrier,
    convert_sync_batchnorm,
    init_distributed,
    mean_over_ranks,
    pick_device,
    wrap_for_ranks,
)
from .loader import rank_loader
from .log import LOG_FIELDS, LOG_FILE, TrainLog, epoch_message
from .objective import LossModule
from .state import (
    MODEL_FILE,
    STATE_FILE,
    STATE_FORMAT,
    read_state,
    resume_key,
    rng_states,
    seed_everything,
    set_rng_states,
    write_state,
)
from .validation import validate_tuples, validation_dataset

__all__ = [
    "TrainConfig",
    "Trainer",
    "TrainError",
    "lr_factor",
    "epoch_order",
    "DistSyncBatchNorm",
    "convert_sync_batchnorm",
    "load_config",
    "STATE_FILE",
    "MODEL_FILE",
    "LOG_FILE",
    "LOG_FIELDS",
]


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
        seed_everything(cfg.seed)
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
        loss_module = LossModule(self.model, cfg.aux_pose_weight).to(self.device)
        if loss_module.aux is not None and self._init_aux:
            loss_module.aux.load_state_dict(self._init_aux)
        self.loss_module: nn.Module = wrap_for_ranks(loss_module, self.device, self.world)
        inner = self.loss_module.module if self.world > 1 else self.loss_module
        self.model = inner.model  # with its synchronised BatchNorm layers under DDP
        self.aux_head = inner.aux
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
        self.log = TrainLog(self.out, tensorboard=cfg.tensorboard)

    # ---- setup helpers
    def _init_distributed(self) -> tuple[int, int]:
        return init_distributed(self.cfg.device)

    def _pick_device(self) -> torch.device:
        return pick_device(self.cfg.device, self.world, TrainError)

    def _barrier(self) -> None:
        barrier(self.world)

    def _make_val_dataset(self, bev, cache: Path) -> TupleDataset | None:
        return validation_dataset(self.cfg, self.sequences, bev, self.model_config.tuple_size, cache,
                                  progress=self.cfg.progress and self.rank == 0)

    def map_info(self) -> dict:
        """Map metadata shared by the training bags plus the trained area's bounds (+ 50 m)."""
        return map_info_of(self.sequences)

    def _init_from(self, path) -> None:
        """Start from a model checkpoint, or from a training state (``last_state.pt``: model and
        auxiliary head, for fine-tuning with another recipe); the optimiser and schedule start afresh."""
        try:
            raw = read_state(path)
        except TrainError:  # a model checkpoint, or unreadable: load_checkpoint below names which
            raw = None
        if raw is not None:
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
            "format": STATE_FORMAT,
            "config": self.cfg.to_dict(),
            "model": self.model.state_dict(),
            "aux_head": {} if self.aux_head is None else self.aux_head.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "rng": rng_states(),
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
        path = write_state(self.out / STATE_FILE, self.state_dict())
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
        s = read_state(path)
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
        set_rng_states(s["rng"])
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
        return resume_key(d)

    # ---- training
    def fit(self) -> list[dict]:
        """Train to cfg.epochs (resuming from out_dir when a state exists); returns the epoch log rows."""
        cfg = self.cfg
        state = self.out / STATE_FILE
        if cfg.resume and state.is_file():
            self.load_state(state)
            if self.rank == 0:
                progress_write(f"resuming {state}: epoch {self.epoch}, step {self.step_in_epoch}")
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.json").write_text(json.dumps(plain(cfg.to_dict()), indent=2))
            self.log.rewrite(self.history)
            self.log.open_tensorboard()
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
        self.log.close()
        return self.history

    def _loader(self, order: np.ndarray):
        return rank_loader(self.dataset, order, self.cfg.batch_size, self.rank, self.world,
                           skip_steps=self.step_in_epoch, num_workers=self.cfg.num_workers)

    def _train_epoch(self) -> dict:
        cfg = self.cfg
        self.dataset.set_epoch(self.epoch)
        order = epoch_order(len(self.dataset), self.epoch, cfg.seed, cfg.tuples_per_epoch, cfg.batch_size)
        if self.step_in_epoch == 0:
            self._acc = [0.0, 0.0, 0, 0.0]
        self.loss_module.train()
        acc = self._acc
        t_last = time.perf_counter()
        bar = progress_bar(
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
        loss, norm = mean_over_ranks([loss_sum / n, norm_sum / n], self.world)
        return loss, norm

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
        return validate_tuples(self.model, self.codec, self.val_dataset, self.device,
                               samples=cfg.val_samples, steps=cfg.val_steps, seed=cfg.seed)

    # ---- logging
    def _log_row(self, row: dict) -> None:
        if self.rank != 0:
            return
        self.log.append(row)
        if self.cfg.progress:
            progress_write(epoch_message(row))
