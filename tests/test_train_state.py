"""Training state: RNG round trip, resume key, atomic write and the reader's errors."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from bevdiffloc_core.train.config import TrainConfig, TrainError
from bevdiffloc_core.train.e2e.state import (
    STATE_FORMAT,
    read_state,
    resume_key,
    rng_states,
    seed_everything,
    set_rng_states,
    write_state,
)


def _draws() -> tuple:
    return (torch.rand(3).tolist(), np.random.rand(3).tolist(), [random.random() for _ in range(3)])


def test_rng_states_survive_a_weights_only_round_trip(tmp_path):
    seed_everything(5)
    _draws()
    path = write_state(tmp_path / "s.pt", {"format": STATE_FORMAT, "rng": rng_states()})
    expected = _draws()
    seed_everything(99)  # disturb every generator
    set_rng_states(read_state(path)["rng"])  # read with weights_only=True
    assert _draws() == expected
    assert not (tmp_path / "s.pt.tmp").exists()


def test_resume_key_ignores_run_bookkeeping_and_old_states_default_to_float32():
    a = TrainConfig(train_bags=["x"], out_dir="runs/a", epochs=10).to_dict()
    b = TrainConfig(train_bags=["x"], out_dir="runs/b", epochs=20, progress=False).to_dict()
    assert resume_key(a) == resume_key(b)
    assert resume_key(a) != resume_key({**a, "lr": 1e-3})
    old = {k: v for k, v in a.items() if k != "cpu_bf16"}
    assert resume_key(old) == resume_key(a)
    assert resume_key(old) != resume_key({**a, "cpu_bf16": True})


def test_read_state_names_unreadable_files_and_other_formats(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(TrainError, match="(?s)junk.pt is unreadable.*start afresh"):
        read_state(tmp_path / "junk.pt")
    with pytest.raises(TrainError, match="unreadable"):
        read_state(tmp_path / "missing.pt")
    torch.save({"format": "bevdiffloc", "state_dict": {}}, tmp_path / "model.pt")
    with pytest.raises(TrainError, match="not a bevdiffloc training state"):
        read_state(tmp_path / "model.pt")
