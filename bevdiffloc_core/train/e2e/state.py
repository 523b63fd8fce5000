"""Training state: the resumable ``last_state.pt`` file, the RNG states it carries, and its loader.

A training state is a ``torch.save`` dict (read with ``weights_only=True``)::

    {format: "bevdiffloc-train-state", config (TrainConfig.to_dict()), model (state_dict),
     aux_head (state_dict, {} without the head), optimizer, scheduler, scaler, rng {torch, cuda,
     numpy, python}, epoch, step_in_epoch, global_step, epoch_acc [loss sum, grad-norm sum, steps,
     seconds], history (JSON text of the epoch log rows)}

Written atomically (temporary file + rename) by the trainer on rank 0; resuming needs the same
config except for the keys in :data:`RESUME_IGNORED`. The RNG states are stored as tensors and
plain lists so that ``weights_only`` loading accepts them.
"""

from __future__ import annotations

import os
import pickle
import random
from pathlib import Path

import numpy as np
import torch

from ..config import TrainError

__all__ = [
    "STATE_FILE",
    "MODEL_FILE",
    "STATE_FORMAT",
    "RESUME_IGNORED",
    "rng_states",
    "set_rng_states",
    "seed_everything",
    "resume_key",
    "write_state",
    "read_state",
    "is_state",
]

STATE_FILE = "last_state.pt"
MODEL_FILE = "model.pt"
STATE_FORMAT = "bevdiffloc-train-state"
# Config keys that may differ between the run that wrote a state and the run resuming it.
RESUME_IGNORED = frozenset({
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
})


def rng_states() -> dict:
    """The process's torch, CUDA, numpy (legacy global) and python RNG states, weights_only-safe."""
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


def set_rng_states(s: dict) -> None:
    """Restore the states :func:`rng_states` returned (CUDA only where a GPU is present)."""
    torch.set_rng_state(s["torch"])
    if s.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])
    n = s["numpy"]
    np.random.set_state((str(n[0]), n[1].numpy().astype(np.uint32), int(n[2]), int(n[3]), float(n[4])))
    p = s["python"]
    random.setstate((int(p[0]), tuple(int(v) for v in p[1]), p[2]))


def seed_everything(seed: int) -> None:
    """Seed python's, numpy's global and torch's RNG with ``seed``."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def resume_key(config: dict) -> dict:
    """The part of a ``TrainConfig.to_dict()`` that must match for a state to be resumed."""
    d = {"cpu_bf16": False, **config}  # states written before the option existed trained in float32
    return {k: v for k, v in d.items() if k not in RESUME_IGNORED}


def write_state(path: str | os.PathLike, state: dict) -> Path:
    """``torch.save`` the state to ``path`` atomically (a ``.tmp`` sibling renamed into place)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def is_state(raw) -> bool:
    """Whether a loaded object is a training state (as opposed to a model checkpoint)."""
    return isinstance(raw, dict) and raw.get("format") == STATE_FORMAT


def read_state(path: str | os.PathLike) -> dict:
    """Load a training state on the CPU; TrainError names the file when it is unreadable or another
    kind of file (a model checkpoint, say)."""
    try:
        s = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, OSError, EOFError, pickle.UnpicklingError) as exc:
        raise TrainError(f"training state {path} is unreadable ({exc}); delete it to start afresh") from exc
    if not is_state(s):
        raise TrainError(f"{path} is not a bevdiffloc training state")
    return s

