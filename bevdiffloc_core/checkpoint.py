"""Checkpoints that carry everything needed to run: weights, model + BEV config, pose statistics, map.

File layout (a ``torch.save`` dict readable with ``torch.load(weights_only=True)``):
  format: "bevdiffloc", format_version: int, config: ModelConfig.to_dict(),
  pose_stats: {"mean_xy": [mx, my], "std_xy": [sx, sy]} (metres, map frame),
  map_info: {"frame_id": str, "origin": [x, y, z] (map origin in the dataset's global frame),
             "bounds": [xmin, ymin, xmax, ymax] (trained area + margin, metres, map frame), ...},
  train_info: free-form plain data (dataset, epochs, losses, ...), state_dict,
  database: the feature database of a retrieval-guided model (``FeatureDatabase.state()``: int8 unit
  keys, poses, source ids, kinds, standardisation), or None.
Only version 2 is read; a version-1 file is refused with a :class:`CheckpointError` that says to retrain
or convert it.
"""

from __future__ import annotations

import math
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import torch

from bevdiffloc_core.database import FeatureDatabase
from bevdiffloc_core.model.network import BEVDiffLoc
from bevdiffloc_core.model.posecode import PoseCodec
from bevdiffloc_core.model.presets import ConfigError, ModelConfig

__all__ = ["CheckpointError", "DEFAULT_CHECKPOINT", "FORMAT_VERSION", "INT8_FORMAT_VERSION", "WEIGHT_FORMATS",
           "save_checkpoint", "load_checkpoint", "plain"]

FORMAT_VERSION = 2
#: the version of a checkpoint with int8 weights (a reader of version 2 only refuses it, rather than
#: loading int8 numbers as weights)
INT8_FORMAT_VERSION = 3
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "models" / "bevdiffloc_small_synth.pt"


class CheckpointError(ValueError):
    """A checkpoint that cannot be written or loaded; the message names the file and the problem."""


def plain(obj, where: str = "value"):
    """Convert numpy scalars/arrays, tuples and paths to plain Python (weights_only-safe) data."""
    if isinstance(obj, dict):
        return {str(k): plain(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v, where) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, torch.Tensor) and obj.numel() == 1:
        return obj.item()
    raise CheckpointError(f"{where} of type {type(obj).__name__} cannot be stored in a checkpoint; "
                          f"use numbers, strings, lists or dicts")


def _check_map_info(map_info: dict, where: str) -> dict:
    if not isinstance(map_info, dict):
        raise CheckpointError(f"{where}: map_info must be a dict, got {type(map_info).__name__}")
    info = plain(map_info, "map_info")
    b = info.get("bounds")
    if b is not None:
        ok = isinstance(b, list) and len(b) == 4 and all(isinstance(v, (int, float)) and math.isfinite(v)
                                                            for v in b)
        if not ok or b[0] > b[2] or b[1] > b[3]:
            raise CheckpointError(f"{where}: map_info['bounds'] must be [xmin, ymin, xmax, ymax] with "
                                  f"xmin <= xmax and ymin <= ymax, got {b!r}")
    return info


#: how a checkpoint may store its floating weights (``save_checkpoint(weights=...)``)
WEIGHT_FORMATS = ("float32", "float16", "int8")
#: int8 storage applies to weight tensors of at least this many elements (the rest: float16)
INT8_MIN_ELEMENTS = 4096


def _int8_rows(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric int8 of each output row (dim 0) of ``w`` -> (int8 tensor, float32 scale per row)."""
    rows = w.detach().float().reshape(w.shape[0], -1)
    scale = rows.abs().amax(dim=1).clamp_min(1e-12) / 127.0
    q = torch.round(rows / scale[:, None]).clamp_(-127, 127).to(torch.int8)
    return q.reshape(w.shape), scale


def _stored_weights(model: BEVDiffLoc, weights: str) -> tuple[dict, dict]:
    """The state dict as stored (``weights`` of :data:`WEIGHT_FORMATS`) and the int8 tensors' scales."""
    if weights not in WEIGHT_FORMATS:
        raise CheckpointError(f"weights {weights!r}: choose one of {', '.join(WEIGHT_FORMATS)}")
    out, scales = {}, {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        if not v.is_floating_point():
            out[k] = v
        elif weights == "int8" and v.dim() >= 2 and v.numel() >= INT8_MIN_ELEMENTS:
            out[k], scales[k] = _int8_rows(v)
        else:
            out[k] = v.to(torch.float32 if weights == "float32" else torch.float16)
    return out, scales


def _read_weights(state: dict, scales: dict, where: str) -> dict:
    """The stored state dict with its int8 tensors back in float32 (each row times its scale)."""
    state = dict(state)
    for k, scale in scales.items():
        q = state.get(k)
        if q is None or q.dtype != torch.int8 or scale.shape != (q.shape[0],):
            raise CheckpointError(f"{where}: the int8 weight {k!r} does not match its scales; the file is "
                                  f"damaged: write it again (compact_checkpoint)")
        state[k] = (q.float().reshape(q.shape[0], -1) * scale.float()[:, None]).reshape(q.shape)
    return state


def save_checkpoint(path, model: BEVDiffLoc, *, pose_stats, map_info: dict,
                    train_info: dict | None = None, weights: str = "float32") -> Path:
    """Write ``model`` with its config, ``pose_stats`` (PoseCodec or dict), ``map_info`` and ``train_info``.

    weights: how the floating weights are stored, one of :data:`WEIGHT_FORMATS`; :func:`load_checkpoint`
    reads them into the model's float32 parameters. float16 halves the file (the shipped encoder's
    features then differ from the float32 weights' by a cosine of 1 - 3e-6 at worst); int8 quarters
    it: each weight tensor of at least :data:`INT8_MIN_ELEMENTS` elements as int8 rows with one float32
    scale a row (symmetric, round to nearest), the smaller ones (biases, norms) as float16.

    Written to a temporary file and renamed, so an interrupted save never leaves a truncated file.
    Returns the path.
    """
    path = Path(path)
    state, scales = _stored_weights(model, weights)
    stats = pose_stats.to_dict() if isinstance(pose_stats, PoseCodec) else pose_stats
    try:
        stats = PoseCodec.from_dict(plain(stats, "pose_stats")).to_dict()
    except ValueError as e:
        raise CheckpointError(f"{path}: {e}") from e
    payload = {
        "format": "bevdiffloc",
        "format_version": INT8_FORMAT_VERSION if scales else FORMAT_VERSION,
        "config": model.config.to_dict(),
        "pose_stats": stats,
        "map_info": _check_map_info(map_info, str(path)),
        "train_info": plain(train_info or {}, "train_info"),
        "state_dict": state,
        "int8_scales": scales,
        "database": model.database.state() if model.database is not None else None,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path, device: str | torch.device = "cpu") -> tuple[BEVDiffLoc, dict]:
    """Load a checkpoint -> (model in eval mode on ``device``, meta).

    meta: {"path", "format_version", "config" (dict), "pose_stats" (dict), "codec" (PoseCodec),
    "map_info", "train_info"}. Raises :class:`CheckpointError` naming the file for a missing, corrupt
    or truncated file, another format version, config keys that do not match, or weights that do not
    fit the config (strict state_dict load).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist; train one (bevdiffloc_core.cli.train) "
                              f"or pass the path of an existing .pt file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError,
            AttributeError, ImportError) as e:
        raise CheckpointError(f"checkpoint {path} could not be read (corrupt, truncated or not a "
                              f"bevdiffloc checkpoint): {e}") from e
    if not isinstance(obj, dict) or obj.get("format") != "bevdiffloc":
        raise CheckpointError(f"checkpoint {path} is not a bevdiffloc checkpoint (no 'format': 'bevdiffloc')")
    version = obj.get("format_version")
    if version == 1:
        raise CheckpointError(f"checkpoint {path} has format_version 1, which this code no longer reads "
                              f"(it kept the feature database in the weights): retrain the model, or "
                              f"convert the file by loading it with a bevdiffloc release that reads "
                              f"version 1 and saving it again (save_checkpoint writes version "
                              f"{FORMAT_VERSION})")
    if version not in (FORMAT_VERSION, INT8_FORMAT_VERSION):
        raise CheckpointError(f"checkpoint {path} has format_version {version!r}; this code reads "
                              f"versions {FORMAT_VERSION} and {INT8_FORMAT_VERSION} (int8 weights): "
                              f"re-export or retrain it with this version")
    for key in ("config", "pose_stats", "map_info", "state_dict"):
        if key not in obj:
            raise CheckpointError(f"checkpoint {path} lacks the '{key}' entry")
    try:
        config = ModelConfig.from_dict(obj["config"])
    except ConfigError as e:
        raise CheckpointError(f"checkpoint {path}: {e}") from e
    try:
        codec = PoseCodec.from_dict(obj["pose_stats"])
    except ValueError as e:
        raise CheckpointError(f"checkpoint {path}: {e}") from e
    model = BEVDiffLoc(config)
    try:
        database = (None if obj.get("database") is None
                    else FeatureDatabase.from_state(obj["database"], "its 'database' entry"))
    except ValueError as e:
        raise CheckpointError(f"checkpoint {path}: {e}") from e
    scales = obj.get("int8_scales") or {}
    if not isinstance(scales, dict):
        raise CheckpointError(f"checkpoint {path}: its 'int8_scales' entry is not a mapping; the file is "
                              f"damaged: write it again")
    try:
        model.load_state_dict(_read_weights(obj["state_dict"], scales, f"checkpoint {path}"), strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path}: weights do not match its config "
                              f"(preset {config.name!r}): {e}") from e
    if config.guide_k and database is None:
        raise CheckpointError(f"checkpoint {path}: the model is retrieval-guided (guide_k {config.guide_k}) "
                              f"but holds no feature database; retrain it with the staged recipe")
    try:
        model.set_database(database, codec)
    except ValueError as e:
        raise CheckpointError(f"checkpoint {path}: {e}") from e
    model.to(device).eval()
    meta = {
        "path": str(path),
        "format_version": version,
        "config": obj["config"],
        "pose_stats": codec.to_dict(),
        "codec": codec,
        "map_info": _check_map_info(obj["map_info"], str(path)),
        "train_info": obj.get("train_info") or {},
    }
    return model, meta

