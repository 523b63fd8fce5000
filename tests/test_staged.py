"""Staged training: view bank, encoder stage, feature cache, guided denoiser, end to end and resumed."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import yaml
from scenes import TINY_MODEL, line_bags

from bevdiffloc_core.checkpoint import load_checkpoint
from bevdiffloc_core.estimator import Estimator
from bevdiffloc_core.geometry import pose2d_of, se3_from_pose2d
from bevdiffloc_core.model.network import BEVDiffLoc
from bevdiffloc_core.model.presets import get_preset
from bevdiffloc_core.train.staged import load_staged_config, run_all
from bevdiffloc_core.train.staged.bank import SparseImages, tuple_poses, visible_mask


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    return line_bags(tmp_path_factory.mktemp("stagedbags"), sequences=2, frames=14)


def _config(bags, tmp_path, **over) -> dict:
    d = {
        "recipe": "staged", "train_bags": bags, "out_dir": str(tmp_path / "run"),
        "cache_dir": str(tmp_path / "cache"), "model": TINY_MODEL, "progress": False,
        "bank": {"tuples_per_anchor": 2, "map_scans": 3, "map_stride": 3, "holdout": 0.5},
        "encoder": {"steps": 4, "batch_size": 8, "cells": 4, "heading_bins": 8, "warmup_steps": 1,
                    "checkpoint_every": 2},
        "denoiser": {"steps": 4, "batch_size": 4, "draws": 2, "guide_k": 3, "class_guidance": True,
                     "warmup_steps": 1, "checkpoint_every": 2},
    }
    d.update(over)
    return d


def test_visibility_keeps_the_first_surface_only():
    wall = np.stack([np.full(200, 10.0), np.linspace(-1, 1, 200), np.zeros(200)], 1)  # 0.06 deg apart
    behind = wall[::10] * 1.5  # the same directions, 5 m further
    beside = np.array([[0.0, 10.0, 0.0]])
    keep = visible_mask(np.concatenate([wall, behind, beside]), 0.5, 0.5)
    assert keep[:200].all() and not keep[200:220].any() and keep[220]


def test_opposite_tuple_drives_forwards_along_its_heading():
    poses = np.stack([se3_from_pose2d(1.0 * k, 0.0, 0.0) for k in range(10)])
    P = tuple_poses(poses, np.array([8, 6, 4]), reverse=True, lateral=2.0, longitudinal=0.0, yaw=0.0)
    p2 = pose2d_of(P)
    assert np.allclose(np.abs(p2[:, 2]), math.pi)
    fwd = np.array([math.cos(p2[-1, 2]), math.sin(p2[-1, 2])])
    assert np.all(np.diff(p2[:, :2], axis=0) @ fwd > 0)  # oldest -> newest moves forwards
    assert np.allclose(p2[:, 1], -2.0)  # 2 m to the left of a car heading -x
    same = pose2d_of(tuple_poses(poses, np.array([4, 6, 8]), False, 0.0, 0.0, 0.0))
    np.testing.assert_allclose(same, pose2d_of(poses[[4, 6, 8]]))


def test_sparse_images_are_exact():
    rng = np.random.default_rng(0)
    imgs = [np.floor(rng.random((8, 8)) * 6).clip(0, 5) / 5.0 for _ in range(3)]
    imgs = [np.where(i <= 0.2, 0.0, i).astype(np.float32) for i in imgs]
    sp = SparseImages.from_images(imgs, 8)
    np.testing.assert_array_equal(sp.dense([2, 0]), np.stack([imgs[2], imgs[0]]))


def test_guided_denoiser_database_round_trips_and_retrieves_itself(tmp_path):
    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.database import FeatureDatabase
    from bevdiffloc_core.model.posecode import PoseCodec

    cfg = get_preset("small", **{k: v for k, v in TINY_MODEL.items() if k != "bev"}).replace(
        bev=get_preset("small").bev.__class__(**TINY_MODEL["bev"]), guide_k=2)
    m = BEVDiffLoc(cfg)
    keys = torch.randn(5, cfg.feature_dim)
    poses = np.random.default_rng(0).uniform(-5, 5, (5, 3))
    codec = PoseCodec([0, 0], [1, 1])
    m.set_database(FeatureDatabase(keys, poses, kinds=[0, 0, 1, 1, 2]), codec)
    sims, idx = m.retrieve(keys)
    assert torch.equal(idx[:, 0], torch.arange(5)) and torch.all(sims[:, 0] > 0.99)
    path = save_checkpoint(tmp_path / "g.pt", m, pose_stats=codec, map_info={})
    m2, _ = load_checkpoint(path)
    assert torch.allclose(m2.database.keys, m.database.keys, atol=0.01) and m2.config.guide_k == 2
    np.testing.assert_allclose(m2.database.poses, poses)
    assert m2.database.counts() == {"real": 2, "augmented": 2, "bank": 1}
    assert m2.sample(torch.randn(2, 3, cfg.feature_dim), 3, 4).shape == (2, 3, 3, 4)
    # a database of another encoder's width is refused by name
    with pytest.raises(ValueError, match="another encoder"):
        m.set_database(FeatureDatabase(torch.randn(5, cfg.feature_dim + 1), poses), codec)


def test_run_all_writes_a_checkpoint_the_estimator_uses_and_resumes(bags, tmp_path, capsys):
    cfg = load_staged_config(_config(bags, tmp_path))
    path = run_all(cfg, log=print)
    model, meta = load_checkpoint(path)
    assert model.config.guide_k == 3 and model.config.guide_cells == 4
    counts = model.database.counts()  # real frames, 15 augmented copies of each, the bank's views
    assert counts["augmented"] == 15 * counts["real"] and counts["bank"] > 0
    assert meta["train_info"]["recipe"] == "staged" and meta["train_info"]["bank"]["views"] > 0
    est = Estimator(model, meta, threads=1)
    pts = np.random.default_rng(0).uniform(-10, 10, (500, 3)).astype(np.float32)
    f = est.encode_batch([pts, pts, pts])
    e = est.localize(f, num_samples=4, steps=3, seed=0)
    assert np.isfinite(e.pose).all()
    # the bank is reused and every stage resumes: a second run trains nothing again
    capsys.readouterr()
    run_all(load_staged_config(_config(bags, tmp_path)), log=print)
    out = capsys.readouterr().out
    assert "bank:" in out and "rendered" in out
    assert "resumed at step 4 of 4" in out
    # database.thin_cell: the stage keeps one entry per pose cell, as FeatureDatabase.thinned does
    import dataclasses

    from bevdiffloc_core.train.staged import database, prepare, run_cache

    quiet = lambda *_: None  # noqa: E731
    prep = prepare(cfg, log=quiet)
    feats = run_cache(cfg, prep, model, log=quiet)
    full = database(cfg, prep, model, feats, log=quiet)
    thin_cfg = dataclasses.replace(cfg, database=dataclasses.replace(cfg.database, thin_cell=2.0))
    thin = database(thin_cfg, prep, model, feats, log=quiet)
    assert len(thin) < len(full) and np.array_equal(thin.poses, full.thinned(2.0, 10.0).poses)
    with pytest.raises(ValueError, match="thin_yaw"):
        dataclasses.replace(cfg.database, thin_yaw=0.0)
    # encoder.steps 0: a model's encoder as it is, a new database and denoiser; no encoder state saved
    frozen = _config(bags, tmp_path, out_dir=str(tmp_path / "frozen"))
    frozen["encoder"] = {**frozen["encoder"], "steps": 0, "init_state": str(path)}
    frozen["database"] = {"thin_cell": 2.0}
    m2, _ = load_checkpoint(run_all(load_staged_config(frozen), log=quiet))
    enc = {k: v for k, v in model.state_dict().items() if k.startswith(("mfa.", "vit."))}
    assert enc and all(torch.equal(v, m2.state_dict()[k]) for k, v in enc.items())
    assert len(m2.database) == len(thin) and not (tmp_path / "frozen" / "encoder_state.pt").exists()
    with pytest.raises(ValueError, match="init_state"):
        load_staged_config({**frozen, "encoder": {**frozen["encoder"], "init_state": None}})


def test_cli_runs_the_staged_recipe_and_refuses_end_to_end_keys(bags, tmp_path, capsys):
    from bevdiffloc_core.cli.train import main

    cfg = tmp_path / "staged.yaml"
    cfg.write_text(yaml.safe_dump(_config(bags, tmp_path)))
    assert main(["--config", str(cfg), "--set", "encoder.steps=2", "--set", "denoiser.steps=2"]) == 0
    assert (tmp_path / "run" / "model.pt").is_file()
    assert main(["--config", str(cfg), "--set", "epochs=3"]) == 2
    assert "end-to-end recipe" in capsys.readouterr().err


def test_plot_staged_draws_a_run_folder_and_refuses_other_folders(bags, tmp_path):
    from tools.plot_staged import main, smooth

    assert smooth([1.0, 3.0, 5.0], 2) == [1.0, 2.0, 4.0]
    run_all(load_staged_config(_config(bags, tmp_path)), log=lambda *_: None)
    png = tmp_path / "curve.png"
    assert main([str(tmp_path / "run"), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert main([str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2


def test_numbers_written_as_yaml_strings_are_read_as_numbers_and_bad_ones_named():
    from pathlib import Path

    from bevdiffloc_core.train.config import TrainError, load_config, read_config
    from bevdiffloc_core.train.staged.denoiser import DenoiserStageConfig

    repo = Path(__file__).resolve().parents[1]
    # YAML reads 7e-4 (no dot) as the string "7e-4"; the optimiser would fail on it deep in the run
    d = read_config(repo / "config" / "train_small_cnn.yaml",
                    ["encoder.lr=7e-4", "seed=2", "denoiser.lr=3e-4", "bank.yaw_jitter=5"])
    cfg = load_staged_config(d)
    assert cfg.encoder.lr == 7e-4 and isinstance(cfg.encoder.lr, float)
    assert isinstance(cfg.bank.yaw_jitter, float) and cfg.seed == 2
    stage = {k: v for k, v in cfg.denoiser.items() if k not in ("guide_k", "class_guidance")}
    assert DenoiserStageConfig.from_dict(stage).lr == 3e-4
    with pytest.raises(ValueError, match="encoder stage: lr must be a number"):
        load_staged_config(read_config(repo / "config" / "train_small_cnn.yaml", ["encoder.lr=fast"]))
    with pytest.raises(ValueError, match="steps must be a whole number"):
        load_staged_config(read_config(repo / "config" / "train_small_cnn.yaml", ["encoder.steps=2.5"]))
    e2e = load_config(repo / "config" / "train_e2e_small.yaml", ["lr=1e-4"])
    assert e2e.lr == 1e-4
    with pytest.raises(TrainError, match="lr must be a number"):
        load_config(repo / "config" / "train_e2e_small.yaml", ["lr=[1]"])


def test_a_projected_feature_is_trained_fresh_on_an_encoder_without_one(tmp_path):
    from bevdiffloc_core.bev import BEVConfig
    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.model import ModelConfig, PoseCodec
    from bevdiffloc_core.model.presets import ConfigError
    from bevdiffloc_core.train.staged.encoder import _encoder_from_checkpoint

    base = ModelConfig(bev=BEVConfig(half_size=12.8, resolution=0.8, leaf=0.8, saturation=5), num_rotations=1,
                       cnn_stem=4, cnn_widths=(4, 8), cnn_blocks=(1, 1), pooling="mean", den_dim=16,
                       den_layers=1, den_heads=2, den_ff=32, den_time_dim=8, name="tiny")
    torch.manual_seed(0)
    plain = BEVDiffLoc(base).eval()
    proj_cfg = ModelConfig.from_dict({**base.to_dict(), "feature_proj": 5})
    projected = BEVDiffLoc(proj_cfg).eval()
    images = torch.rand(2, 1, base.bev.size, base.bev.size)
    assert proj_cfg.feature_dim == 5 and projected.encode(images).shape == (2, 5)
    assert plain.encode(images).shape == (2, 8) and base.to_dict()["feature_proj"] == 0
    for bad in ({"feature_proj": 8}, {"feature_proj": 4, "pooling": "vit"}):
        with pytest.raises(ConfigError, match="feature_proj"):
            ModelConfig.from_dict({**base.to_dict(), **bad})
    codec = PoseCodec([0.0, 0.0], [5.0, 5.0])
    path = save_checkpoint(tmp_path / "plain.pt", plain, pose_stats=codec, map_info={}, train_info={})
    fresh = projected.vit.proj.weight.detach().clone()
    _encoder_from_checkpoint(projected, path)  # the CNN copied, the projection left as it started
    assert all(torch.equal(a, b) for a, b in zip(projected.mfa.state_dict().values(),
                                                 plain.mfa.state_dict().values(), strict=True))
    assert torch.equal(projected.vit.proj.weight, fresh)
    with torch.no_grad():
        ref = projected.encode(images)
    # a checkpoint with the projection reads back with it; an encoder without one cannot take it
    path2 = save_checkpoint(tmp_path / "proj.pt", projected, pose_stats=codec, map_info={}, train_info={})
    back, _ = load_checkpoint(path2)
    with torch.no_grad():
        torch.testing.assert_close(back.eval().encode(images), ref)
    with pytest.raises(ValueError, match="feature_proj"):
        _encoder_from_checkpoint(BEVDiffLoc(base), path2)
