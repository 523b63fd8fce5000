"""Trainer: schedule, config, DDP equivalence (gloo, 2 ranks) and exact resume after SIGKILL."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from scenes import TINY_MODEL, line_bags

from bevdiffloc_core.train.e2e.trainer import (
    STATE_FILE,
    TrainConfig,
    Trainer,
    TrainError,
    epoch_order,
    load_config,
    lr_factor,
)

REPO = Path(__file__).resolve().parents[1]

@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    return line_bags(tmp_path_factory.mktemp("trainbags"), sequences=2, frames=16)


def _cfg(bags, out, cache, **kw) -> dict:
    d = {
        "train_bags": bags,
        "out_dir": str(out),
        "cache_dir": str(cache),
        "model": TINY_MODEL,
        "epochs": 2,
        "batch_size": 4,
        "warmup_epochs": 1,
        "val_every": 0,
        "threads": 1,
        "num_workers": 0,
        "progress": False,
        "tensorboard": False,
        "augment": {"map_stride": 3, "tau": 1.0, "center": "anchor"},
    }
    d.update(kw)
    return d


def test_lr_schedule_warmup_then_cosine():
    assert lr_factor(0, 10, 110) == pytest.approx(0.1)
    assert lr_factor(9, 10, 110) == pytest.approx(1.0)
    assert lr_factor(10, 10, 110) == pytest.approx(1.0)
    assert lr_factor(60, 10, 110) == pytest.approx(0.5)
    assert lr_factor(110, 10, 110) == pytest.approx(0.0, abs=1e-12)
    assert lr_factor(110, 10, 110, min_ratio=0.1) == pytest.approx(0.1)
    f = [lr_factor(s, 10, 110) for s in range(10, 111)]
    assert all(a >= b for a, b in zip(f, f[1:], strict=False))


def test_epoch_order_is_a_seeded_permutation_of_whole_batches():
    a = epoch_order(50, 3, 0, None, 16)
    assert len(a) == 48 and len(set(a.tolist())) == 48 and a.max() < 50
    np.testing.assert_array_equal(a, epoch_order(50, 3, 0, None, 16))
    assert not np.array_equal(a, epoch_order(50, 4, 0, None, 16))
    assert len(epoch_order(50, 3, 0, 20, 8)) == 16


def test_load_config_yaml_and_overrides(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump({"train_bags": ["a"], "epochs": 7, "augment": {"tau": 2.0}}))
    cfg = load_config(f, ["epochs=3", "augment.enabled=false", "model.vit_depth=2", "mfa=false"])
    assert cfg.epochs == 3 and cfg.train_bags == ["a"]
    assert cfg.augment.tau == 2.0 and cfg.augment.enabled is False
    mc = cfg.model_config()
    assert mc.vit_depth == 2 and mc.num_rotations == 1  # mfa=false: plain CNN
    with pytest.raises(TrainError, match="unknown keys"):
        load_config(f, ["epoch=3"])
    with pytest.raises(TrainError, match="key=value"):
        load_config(f, ["epochs"])
    with pytest.raises(TrainError, match="not found"):
        load_config(tmp_path / "missing.yaml")


def test_cli_help_and_error_exit_codes(tmp_path, capsys):
    from bevdiffloc_core.cli import train

    with pytest.raises(SystemExit) as e:
        train.main(["--help"])
    assert e.value.code == 0
    assert train.main(["--train-bags", str(tmp_path / "nope"), "--out", str(tmp_path / "run")]) == 2
    assert "error" in capsys.readouterr().err


def test_training_lowers_the_loss_and_writes_a_loadable_checkpoint(bags, tmp_path):
    from bevdiffloc_core.estimator import Estimator

    cfg = TrainConfig.from_dict(
        _cfg(
            bags,
            tmp_path / "run",
            tmp_path / "cache",
            epochs=4,
            val_every=2,
            val_tuples=6,
            val_samples=2,
            val_steps=2,
        )
    )
    hist = Trainer(cfg).fit()
    assert [r["epoch"] for r in hist] == [1, 2, 3, 4]
    assert hist[-1]["loss"] < hist[0]["loss"]
    assert "val_sr" in hist[1] and "val_sr" not in hist[2] and "val_sr" in hist[3]  # every 2 epochs
    rows = (tmp_path / "run" / "train_log.csv").read_text().strip().splitlines()
    assert len(rows) == 5 and rows[0].startswith("epoch,step,global_step,lr,loss")
    est = Estimator.from_checkpoint(tmp_path / "run" / "model.pt")
    assert est.config.num_rotations == 4 and est.map_info["dataset"] == "unit"
    b = est.map_info["bounds"]
    assert b[0] < -5 and b[2] > 5 and "sequence" not in est.map_info


def test_auxiliary_head_stays_out_of_the_checkpoint_and_init_checkpoint_loads_weights(bags, tmp_path):
    cfg = _cfg(bags, tmp_path / "aux", tmp_path / "cache", epochs=1, aux_pose_weight=1.0)
    tr = Trainer(TrainConfig.from_dict(cfg))
    tr.fit()
    state = torch.load(tmp_path / "aux" / STATE_FILE, weights_only=True)
    assert set(state["aux_head"]) == {"0.weight", "0.bias", "2.weight", "2.bias"}
    ckpt = torch.load(tmp_path / "aux" / "model.pt", weights_only=True)
    assert set(ckpt["state_dict"]) == set(tr.model.state_dict())  # the model only
    # the optimiser updates the head too
    assert len(tr.optimizer.param_groups[0]["params"]) == len(list(tr.model.parameters())) + 4
    warm = Trainer(
        TrainConfig.from_dict(
            {**cfg, "out_dir": str(tmp_path / "warm"), "init_checkpoint": str(tmp_path / "aux" / "model.pt")}
        )
    )
    for k, v in warm.model.state_dict().items():
        assert torch.equal(v, ckpt["state_dict"][k].to(v.dtype)), k
    other = {
        **cfg,
        "out_dir": str(tmp_path / "x"),
        "init_checkpoint": str(tmp_path / "aux" / "model.pt"),
        "mfa": False,
    }
    with pytest.raises(TrainError, match="another model config"):
        Trainer(TrainConfig.from_dict(other))
    # a training state carries the auxiliary head as well: a fine-tune with another recipe starts
    # from both, with a fresh optimiser and schedule
    tuned = Trainer(
        TrainConfig.from_dict(
            {
                **cfg,
                "out_dir": str(tmp_path / "tuned"),
                "init_checkpoint": str(tmp_path / "aux" / STATE_FILE),
                "lr": 1e-4,
            }
        )
    )
    for k, v in tuned.model.state_dict().items():
        assert torch.equal(v, state["model"][k]), k
    for k, v in tuned.aux_head.state_dict().items():
        assert torch.equal(v, state["aux_head"][k]), k
    assert tuned.global_step == 0 and tuned.epoch == 0
    with pytest.raises(TrainError, match="another model config"):
        Trainer(TrainConfig.from_dict({**other, "init_checkpoint": str(tmp_path / "aux" / STATE_FILE)}))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, cfg: dict, port: int, out: str) -> None:
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
    )
    import torch.distributed as dist

    tr = Trainer(TrainConfig.from_dict(cfg))
    tr.fit()
    if rank == 0:
        torch.save(tr.model.state_dict(), out)
    dist.destroy_process_group()


def test_ddp_two_ranks_half_batch_equal_one_process_full_batch(bags, tmp_path):
    cache = tmp_path / "cache"
    single = Trainer(TrainConfig.from_dict(_cfg(bags, tmp_path / "one", cache, checkpoint_every=0)))
    single.fit()
    ref = single.model.state_dict()
    out = tmp_path / "ddp.pt"
    cfg = _cfg(bags, tmp_path / "two", cache, checkpoint_every=0)
    torch.multiprocessing.spawn(_ddp_worker, args=(2, cfg, _free_port(), str(out)), nprocs=2, join=True)
    got = torch.load(out, weights_only=True)
    assert set(got) == set(ref)
    for k, v in ref.items():
        if v.is_floating_point():
            torch.testing.assert_close(got[k], v, rtol=0, atol=1e-5, msg=k)
    init = Trainer(TrainConfig.from_dict(_cfg(bags, tmp_path / "zero", cache, epochs=1))).model.state_dict()
    moved = max(float((ref[k] - init[k]).abs().max()) for k in ref if ref[k].is_floating_point())
    assert moved > 1e-3  # the runs did train (equality is not trivial)


def test_sigkill_mid_epoch_then_resume_is_bitwise_equal(bags, tmp_path):
    cache = tmp_path / "cache"
    # 2 x 12 tuples / batch 4 = 6 steps an epoch; states at steps 3, 6 (epoch end), 9; killed before step 11
    cfg = _cfg(bags, tmp_path / "killed", cache, checkpoint_every_steps=3, fault_sigkill_at_step=10)
    f = tmp_path / "train.yaml"
    f.write_text(yaml.safe_dump(cfg))
    cmd = [sys.executable, "-m", "bevdiffloc_core.cli.train", "--config", str(f)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == -signal.SIGKILL, p.stderr[-2000:]
    state = torch.load(tmp_path / "killed" / STATE_FILE, weights_only=True)
    assert (state["epoch"], state["step_in_epoch"], state["global_step"]) == (1, 3, 9)  # mid-epoch
    p = subprocess.run(
        cmd + ["--set", "fault_sigkill_at_step=null"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    resumed = torch.load(tmp_path / "killed" / STATE_FILE, weights_only=True)
    assert resumed["global_step"] == 12
    straight = Trainer(
        TrainConfig.from_dict({**cfg, "out_dir": str(tmp_path / "straight"), "fault_sigkill_at_step": None})
    )
    straight.fit()
    for k, v in straight.model.state_dict().items():
        assert torch.equal(resumed["model"][k], v), k
    opt = straight.optimizer.state_dict()["state"]
    for i, s in opt.items():
        assert torch.equal(resumed["optimizer"]["state"][i]["exp_avg"], s["exp_avg"])
    log = (tmp_path / "killed" / "train_log.csv").read_text().strip().splitlines()
    assert len(log) == 3  # header + 2 epochs, the killed epoch not duplicated


def test_cpu_bf16_autocast_trains_in_bfloat16_and_old_states_still_resume(bags, tmp_path, monkeypatch):
    seen = []
    original = torch.nn.functional.linear

    def spy(x, *args, **kwargs):  # which dtype the matrix products run in
        seen.append(x.dtype)
        return original(x, *args, **kwargs)

    base = _cfg(bags, tmp_path / "run", tmp_path / "cache", epochs=1, val_every=0)
    monkeypatch.setattr(torch.nn.functional, "linear", spy)
    t16 = Trainer(TrainConfig.from_dict({**base, "cpu_bf16": True, "out_dir": str(tmp_path / "bf16")}))
    hist = t16.fit()
    assert torch.bfloat16 in seen and np.isfinite(hist[-1]["loss"])
    seen.clear()
    t32 = Trainer(TrainConfig.from_dict({**base, "out_dir": str(tmp_path / "fp32")}))
    t32.fit()
    assert torch.bfloat16 not in seen
    p16 = torch.cat([p.detach().flatten() for p in t16.model.parameters()])
    p32 = torch.cat([p.detach().flatten() for p in t32.model.parameters()])
    assert not torch.equal(p16, p32)  # the option changes the arithmetic...
    assert (p16 - p32).abs().max() < 0.05  # ...not the training
    # a state written before the option existed (no cpu_bf16 key) resumes as a float32 run
    state_path = tmp_path / "fp32" / "last_state.pt"
    state = torch.load(state_path, weights_only=True)
    del state["config"]["cpu_bf16"]
    torch.save(state, state_path)
    hist = Trainer(TrainConfig.from_dict({**base, "out_dir": str(tmp_path / "fp32"), "epochs": 2})).fit()
    assert [r["epoch"] for r in hist] == [1, 2]
    with pytest.raises(TrainError, match="cpu_bf16"):
        Trainer(TrainConfig.from_dict({**base, "out_dir": str(tmp_path / "fp32"), "epochs": 3,
                                       "cpu_bf16": True})).fit()
