"""Training configuration: the typed :class:`TrainConfig`, its YAML loader and the step schedule.

``load_config(yaml, ["key=value", ...])`` reads a YAML mapping whose keys are the field names of
:class:`TrainConfig` (``augment:`` and ``model:`` nested), applies dotted overrides and validates;
every problem raises :class:`TrainError` naming the key or the file. A file may derive from another
(``base: train_small_cnn.yaml``, relative to its own folder): :func:`read_yaml_with_base` merges it over
its base, and every config reader goes through it. ``lr_factor`` is the
learning-rate multiplier per optimiser step (warm-up, then cosine), ``epoch_order`` the seeded data
order of one epoch (a function of (seed, epoch) only, so a resumed or split run draws the same).
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..model.presets import ModelConfig, get_preset
from .augment import AugmentConfig

__all__ = ["TrainConfig", "TrainError", "load_config", "read_config", "read_yaml_with_base", "merge_config",
           "strict_from_dict", "lr_factor", "epoch_order"]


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
            return cls(**coerce_numbers(cls, d, "train config"))
        except TrainError:
            raise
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


def _as_number(value, kind: type, key: str, what: str):
    """``value`` as ``kind`` (float or int). YAML reads ``7e-4`` (no dot) as a string and ``1`` as an
    int, so numeric strings and ints given for a float field are converted; anything else is refused
    with the key named."""
    if isinstance(value, bool):
        raise ValueError(f"{what}: {key} must be a number, got {value!r}")
    if kind is float and isinstance(value, int):
        return float(value)
    if isinstance(value, str):
        try:
            num = float(value)
        except ValueError:
            raise ValueError(f"{what}: {key} must be a number, got {value!r}") from None
        if kind is int:
            if not num.is_integer():
                raise ValueError(f"{what}: {key} must be a whole number, got {value!r}")
            return int(num)
        return num
    if kind is int and isinstance(value, float):
        raise ValueError(f"{what}: {key} must be a whole number, got {value!r}")
    if not isinstance(value, (int, float)):
        raise ValueError(f"{what}: {key} must be a number, got {value!r}")
    return value


def coerce_numbers(cls, d: dict, what: str) -> dict:
    """``d`` with the values of ``cls``'s float and int fields converted by :func:`_as_number`."""
    hints = typing.get_type_hints(cls)
    out = dict(d)
    for key, value in d.items():
        kind = hints.get(key)
        if kind in (float, int) and value is not None:
            out[key] = _as_number(value, kind, key, what)
    return out


def strict_from_dict(cls, d: dict | None, what: str):
    """``cls(**d)`` for a dataclass, refusing unknown keys by name (``what`` names the YAML section)
    and converting numbers given as YAML strings (``lr: 7e-4``) to the field's type."""
    d = dict(d or {})
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"{what}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    return cls(**coerce_numbers(cls, d, what))


def load_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """TrainConfig from a YAML file plus `key=value` overrides (dotted keys, YAML values: augment.tau=3)."""
    return TrainConfig.from_dict(read_config(path, overrides))


def read_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> dict:
    """The mapping of a YAML config file (merged over its ``base:``, see :func:`read_yaml_with_base`) with
    `key=value` overrides applied (dotted keys, YAML values)."""
    import yaml

    d: dict = read_yaml_with_base(path) if path is not None else {}
    for item in overrides or []:
        if "=" not in item:
            raise TrainError(
                f"override {item!r} must look like key=value (e.g. epochs=10, augment.enabled=false)"
            )
        k, v = item.split("=", 1)
        _set_dotted(d, k.strip(), yaml.safe_load(v))
    return d


def merge_config(base: dict, over: dict) -> dict:
    """``over`` merged over ``base``: mappings present in both are merged key by key (recursively); any
    other value of ``over`` (a list, a scalar, null) replaces the base's. Neither argument is changed."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_config(out[key], value)
        else:
            out[key] = value
    return out


def read_yaml_with_base(path: str | os.PathLike, _chain: tuple[Path, ...] = ()) -> dict:
    """The mapping of a YAML config file. A top-level ``base: FILE`` (relative to this file's folder) is
    read first, the same way (so bases chain), and this file's keys are merged over it by
    :func:`merge_config`; ``base`` itself is not in the result. A missing base, a base that is not a
    mapping, or a cycle of bases raises :class:`TrainError` naming the files."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise TrainError(f"config file {p} not found")
    try:
        d = yaml.safe_load(p.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as exc:
        raise TrainError(f"config file {p} is not valid YAML: {exc}") from exc
    if not isinstance(d, dict):
        raise TrainError(f"config file {p} must hold a mapping of train settings")
    if "base" not in d:
        return d
    ref = d.pop("base")
    if not isinstance(ref, str) or not ref:
        raise TrainError(f"config file {p}: base must be a file name (relative to {p.parent}), got {ref!r}")
    chain = (*_chain, p.resolve())
    base = p.parent / ref
    if base.resolve() in chain:
        names = " -> ".join(str(c) for c in (*chain, base.resolve()))
        raise TrainError(f"config file {p}: base {ref} makes a cycle of bases ({names})")
    if not base.is_file():
        raise TrainError(f"config file {p}: its base {ref} ({base}) not found")
    return merge_config(read_yaml_with_base(base, chain), d)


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
