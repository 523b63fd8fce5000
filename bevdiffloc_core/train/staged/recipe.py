"""The staged recipe a CPU can afford: view bank -> encoder -> feature cache -> database -> denoiser.

``train --config config/train_small.yaml`` runs every stage in order; each stage keeps its state in
the run folder (the bank in the cache folder, keyed by its config), so the same command resumes
after a stop. See docs/results/synth_small/report.md for the measurements behind each choice.

1. bank (``bank.py``): stitched-map view tuples with a first-surface visibility test, rendered once.
2. encoder (``encoder.py``): MFA + pooling (ViT or mean) trained on single views (real + encoder-split
   bank) with cell / heading classification, offset and pose regression, image-space augmentation.
3. cache (``features.py``): every real training frame and every bank view encoded once.
4. database (:func:`database`): the model's FeatureDatabase, every real training frame,
   ``database.copies`` augmented encodings of each (exact turns and pixel shifts, labels moved) and the
   encoder split's bank views; shipped in the checkpoint.
5. denoiser (``denoiser.py``): the paper's Eq. 7 on cached features of tuples the encoder never
   fitted (the bank's held-out split), with retrieval guidance from the feature database.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ...bev import BEVConfig
from ...checkpoint import save_checkpoint
from ...database import THIN_YAW_DEG, FeatureDatabase
from ...model.network import BEVDiffLoc
from ...model.presets import get_preset
from ..config import coerce_numbers, strict_from_dict
from ..dataset import SequenceCache, load_sequences, map_info_of, pose_stats
from .bank import TUPLE, BankConfig, SparseImages, ViewBank, build_bank
from .denoiser import DenoiserStageConfig, neighbour_table, train_denoiser
from .encoder import EncoderStageConfig, ViewSet, kmeans, train_encoder
from .features import cached_features, encode_augmented

__all__ = ["StagedConfig", "DatabaseConfig", "Prepared", "FeatureCache", "prepare", "real_views",
           "bank_views", "run_encoder", "run_cache", "database", "guided_model",
           "run_denoiser", "map_info_of", "run_all", "load_staged_config"]


@dataclass(frozen=True)
class DatabaseConfig:
    """What the model's feature database holds: every real training frame, ``copies`` augmented
    encodings of each (exact 90° turns, shifts of up to ``max_shift`` px), ``wide_copies`` more with
    shifts of up to ``wide_shift`` px (far enough to reach the other lanes of the street, where drives
    the opposite way run), the bank views ``views`` (0 oldest .. 2 newest) of the encoder split's
    tuples; ``standardise``: z-score each dimension before the cosine; ``dims`` > 0: keys projected
    onto the database's ``dims`` principal axes (less memory read per query); ``thin_cell`` > 0: one
    entry kept per pose cell of ``thin_cell`` metres x ``thin_yaw`` degrees
    (``FeatureDatabase.thinned``), so the denoiser trains with the database the node will search."""

    copies: int = 15
    max_shift: int = 4
    wide_copies: int = 0
    wide_shift: int = 8
    views: tuple[int, ...] = (0, 1, 2)
    standardise: bool = False
    dims: int = 0
    thin_cell: float = 0.0
    thin_yaw: float = THIN_YAW_DEG

    def __post_init__(self) -> None:
        object.__setattr__(self, "views", tuple(int(v) for v in self.views))
        sizes = (self.copies, self.max_shift, self.wide_copies, self.wide_shift, self.dims, self.thin_cell)
        if min(sizes) < 0 or not self.thin_yaw > 0 or any(v not in (0, 1, 2) for v in self.views):
            raise ValueError("database: copies, max_shift, wide_copies, wide_shift, dims and thin_cell must "
                             "be >= 0, thin_yaw > 0 and views a subset of [0, 1, 2]")

    @classmethod
    def from_dict(cls, d: dict | None) -> DatabaseConfig:
        return strict_from_dict(cls, d, "database")


@dataclass
class StagedConfig:
    """Settings of a staged run (YAML keys of the same names; bank / encoder / denoiser nested)."""

    train_bags: list[str] = field(default_factory=list)
    out_dir: str = "runs/staged"
    cache_dir: str = ""
    preset: str = "small"
    model: dict = field(default_factory=dict)
    spacing: int = 2
    seed: int = 0
    threads: int = 1
    progress: bool = True
    bank: BankConfig = field(default_factory=BankConfig)
    encoder: EncoderStageConfig = field(default_factory=EncoderStageConfig)
    database: DatabaseConfig = field(default_factory=DatabaseConfig)
    denoiser: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.database, dict):
            self.database = DatabaseConfig.from_dict(self.database)
        if isinstance(self.bank, dict):
            self.bank = BankConfig.from_dict(self.bank)
        if isinstance(self.encoder, dict):
            self.encoder = EncoderStageConfig.from_dict(self.encoder)
        self.train_bags = [str(b) for b in self.train_bags]
        if not self.cache_dir:  # a run needs nothing but its bags: the caches go under its folder
            self.cache_dir = str(Path(self.out_dir) / "cache")
        if not self.train_bags:
            raise ValueError("staged training needs train_bags (the training drives' bags)")

    def model_config(self):
        """The ModelConfig of this run: the preset with the ``model`` overrides (``bev`` a mapping)."""
        over = dict(self.model)
        if isinstance(over.get("bev"), dict):
            over["bev"] = BEVConfig(**{**dataclasses.asdict(get_preset(self.preset).bev), **over["bev"]})
        return get_preset(self.preset, **over)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return d


@dataclass
class Prepared:
    """Everything the stages share: sequences (preset voxels), codec, cell centres, bank."""

    sequences: list[SequenceCache]
    codec: object
    centres: np.ndarray
    bank: ViewBank
    bank_path: Path


def prepare(cfg: StagedConfig, log=print) -> Prepared:
    """Stage 1: load the training scans, pose statistics, k-means cells and the view bank (rendered if
    missing, one resumable part per sequence)."""
    mc = cfg.model_config()
    seqs = load_sequences(cfg.train_bags, mc.bev, cfg.cache_dir, progress=cfg.progress)
    src = BEVConfig(half_size=mc.bev.half_size, resolution=cfg.bank.map_leaf, leaf=cfg.bank.map_leaf,
                    saturation=mc.bev.saturation, z_limit=mc.bev.z_limit)
    fine = load_sequences(cfg.train_bags, src, cfg.cache_dir, progress=cfg.progress)
    codec = pose_stats(seqs)
    xy = np.concatenate([s.poses[s.valid][:, :2, 3] for s in seqs])
    centres = kmeans(xy, cfg.encoder.cells, seed=cfg.seed)
    t0 = time.perf_counter()
    bank, path = build_bank(fine, mc.bev, cfg.bank, cfg.cache_dir, spacing=cfg.spacing,
                            progress=cfg.progress, log=log)
    log(f"bank: {bank.info['views']} views ({bank.info['views'] / bank.info['real_scans']:.1f}x the "
        f"{bank.info['real_scans']} real scans), rendered in {bank.info['seconds']:.0f} s, "
        f"{path.stat().st_size / 1e6:.0f} MB, loaded in {time.perf_counter() - t0:.1f} s")
    return Prepared(seqs, codec, centres, bank, path)


def real_views(seqs: list[SequenceCache], bev: BEVConfig) -> tuple[ViewSet, np.ndarray]:
    """Every valid real training frame as a ViewSet, and its (seq, frame) index (N, 2)."""
    imgs, poses, ids = [], [], []
    for q, s in enumerate(seqs):
        p2 = s.pose2d
        for i in np.flatnonzero(s.valid):
            imgs.append(bev.image(s.points(int(i))))
            poses.append(p2[i])
            ids.append((q, int(i)))
    sp = SparseImages.from_images(imgs, bev.size)
    return ViewSet(sp.dense, np.asarray(poses)), np.asarray(ids, np.int64)


def bank_views(bank: ViewBank, holdout: bool | None) -> tuple[ViewSet, np.ndarray]:
    """The bank's views of the encoder split (holdout False), the held-out split (True) or all
    (None) as a ViewSet, and their view indices into ``bank.images``."""
    sel = np.ones(len(bank), bool) if holdout is None else (bank.holdout == holdout)
    tup = np.flatnonzero(sel)
    views = (tup[:, None] * TUPLE + np.arange(TUPLE)).reshape(-1)
    poses = bank.poses[tup].reshape(-1, 3)
    return ViewSet(lambda ks: bank.images.dense(views[np.asarray(ks)]), poses), views


def run_encoder(cfg: StagedConfig, prep: Prepared, log=print) -> tuple[BEVDiffLoc, object]:
    """Stage 2: the encoder (bank and real views), trained (or resumed) in ``out_dir``."""
    torch.manual_seed(cfg.seed)
    model = BEVDiffLoc(cfg.model_config())
    real, _ = real_views(prep.sequences, model.config.bev)
    bank, _ = bank_views(prep.bank, holdout=False)
    log(f"encoder stage: {len(real)} real views + {len(bank)} bank views, N_R = "
        f"{model.config.num_rotations}, {cfg.encoder.steps} steps of {cfg.encoder.batch_size}")
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "staged_config.json").write_text(json.dumps(cfg.to_dict(), indent=1, default=str))
    heads = train_encoder(model, prep.codec, prep.centres, real, bank, cfg.encoder, out,
                          progress=cfg.progress, log=log)
    return model, heads


@dataclass
class FeatureCache:
    """Cached features of every real training frame and every bank view, with poses and ids."""

    real: torch.Tensor
    real_poses: np.ndarray
    real_ids: np.ndarray
    bank: torch.Tensor


def run_cache(cfg: StagedConfig, prep: Prepared, model: BEVDiffLoc, log=print) -> FeatureCache:
    """Stage 3: every real training frame and every bank view encoded once by the frozen encoder."""
    out = Path(cfg.out_dir)
    real, ids = real_views(prep.sequences, model.config.bev)
    t0 = time.perf_counter()
    f_real = cached_features(out / "features_real.pt", model, real.dense, len(real), cfg.progress,
                             "encode real")
    n = len(prep.bank.images)
    f_bank = cached_features(out / "features_bank.pt", model, prep.bank.images.dense, n, cfg.progress,
                             "encode bank")
    log(f"feature cache: {len(real)} real + {n} bank views in {time.perf_counter() - t0:.0f} s")
    return FeatureCache(f_real, real.poses, ids, f_bank)


def database(cfg: StagedConfig, prep: Prepared, model: BEVDiffLoc, cache: FeatureCache,
             log=print) -> FeatureDatabase:
    """Stage 4: the model's feature database (:class:`DatabaseConfig`), from the cached real and bank
    features and the augmented encodings (cached in ``out_dir/features_augmented.pt`` and, for the
    wide group, ``features_augmented_wide.pt``)."""
    dc = cfg.database
    t0 = time.perf_counter()
    feats, poses, ids, kinds = [cache.real], [cache.real_poses], [cache.real_ids], [0]
    # (file, copies, shift, seed): each group of augmented encodings is cached on its own
    groups = (("features_augmented.pt", dc.copies, dc.max_shift, cfg.seed),
              ("features_augmented_wide.pt", dc.wide_copies, dc.wide_shift, cfg.seed + 1))
    for name, copies, shift, seed in groups:
        if not copies:
            continue
        path = Path(cfg.out_dir) / name
        saved = torch.load(path, map_location="cpu", weights_only=True) if path.is_file() else None
        want = {"copies": copies, "max_shift": shift, "seed": seed}
        stale = saved is None or saved.get("settings") != want
        if stale or len(saved["features"]) != copies * len(cache.real):
            real, _ = real_views(prep.sequences, model.config.bev)
            f, lab, src = encode_augmented(model, real.dense, real.poses, copies, shift, seed,
                                           progress=cfg.progress)
            saved = {"settings": want, "features": f, "poses": torch.as_tensor(lab),
                     "source": torch.as_tensor(src)}
            tmp = path.with_suffix(".tmp")
            torch.save(saved, tmp)
            tmp.replace(path)
        feats.append(saved["features"])
        poses.append(saved["poses"].numpy())
        ids.append(cache.real_ids[saved["source"].numpy()])
        kinds.append(1)
    tup = np.flatnonzero(~prep.bank.holdout)
    vi = (tup[:, None] * TUPLE + np.asarray(dc.views, np.int64)[None]).reshape(-1)
    if len(vi):
        feats.append(cache.bank[vi])
        poses.append(prep.bank.poses.reshape(-1, 3)[vi])
        ids.append(np.stack([prep.bank.seq, prep.bank.anchor], 1)[vi // TUPLE])
        kinds.append(2)
    kind = np.concatenate([np.full(len(p), k, np.uint8) for p, k in zip(poses, kinds, strict=True)])
    db = FeatureDatabase(torch.cat(feats), np.concatenate(poses), np.concatenate(ids), kind,
                         standardise=dc.standardise, dims=dc.dims).thinned(dc.thin_cell, dc.thin_yaw)
    log(f"database: {db} in {time.perf_counter() - t0:.0f} s")
    return db


def guided_model(encoder: BEVDiffLoc, heads, db: FeatureDatabase, codec, guide_k: int, probs: bool,
                 seed: int = 0) -> BEVDiffLoc:
    """A model with the trained encoder, a fresh guided denoiser, the feature database (retrieval
    guidance when guide_k > 0) and the encoder stage's classification heads (when ``probs``)."""
    c = encoder.config
    cfg = c.replace(guide_k=int(guide_k), guide_cells=heads.cell.out_features if probs else 0,
                    guide_headings=heads.heading.out_features if probs else 0)
    torch.manual_seed(seed)
    model = BEVDiffLoc(cfg)
    enc = {k: v for k, v in encoder.state_dict().items() if k.startswith(("mfa.", "vit."))}
    missing = model.load_state_dict(enc, strict=False)
    if missing.unexpected_keys:
        raise ValueError(f"encoder weights do not fit the guided model: {missing.unexpected_keys}")
    model.set_database(db, codec)
    if probs:
        model.cell_head.load_state_dict(heads.cell.state_dict())
        model.heading_head.load_state_dict(heads.heading.state_dict())
    return model.eval()


def run_denoiser(cfg: StagedConfig, prep: Prepared, encoder: BEVDiffLoc, heads, cache: FeatureCache,
                 db: FeatureDatabase, log=print) -> BEVDiffLoc:
    """Stage 5: the guided denoiser on cached features of the bank's held-out tuples (every one of
    them), guided by ``db``."""
    d = dict(cfg.denoiser)
    guide_k = int(d.pop("guide_k", 8))
    probs = bool(d.pop("class_guidance", False))
    for gone, why in (("database_views", "moved to database.views"),
                      ("val_share", "is gone: the denoiser trains on every held-out tuple")):
        if gone in d:
            raise ValueError(f"denoiser.{gone} {why}; remove it from the config")
    dcfg = DenoiserStageConfig.from_dict(d)
    if encoder.config.tuple_size != TUPLE:
        raise ValueError(f"the view bank holds tuples of {TUPLE} views; model.tuple_size is "
                         f"{encoder.config.tuple_size}")
    model = guided_model(encoder, heads, db, prep.codec, guide_k, probs, cfg.seed)
    train_t = np.flatnonzero(prep.bank.holdout)[:, None] * TUPLE + np.arange(TUPLE)
    view_codes = torch.as_tensor(prep.codec.encode(prep.bank.poses.reshape(-1, 3)), dtype=torch.float32)
    qids = np.repeat(np.stack([prep.bank.seq, prep.bank.anchor], 1), TUPLE, axis=0)
    table = neighbour_table(db, cache.bank, guide_k, qids, dcfg.exclude_frames) if guide_k else None
    p = model.class_probs(cache.bank).detach() if probs else None
    log(f"denoiser stage: {len(train_t)} held-out bank tuples, database {len(db)} entries, "
        f"guide_k {guide_k}, class guidance {probs}")
    train_denoiser(model, cache.bank, train_t, view_codes, table, p, dcfg, Path(cfg.out_dir),
                   prep.codec.std_xy, progress=cfg.progress, log=log)
    return model


def run_all(cfg: StagedConfig, log=print) -> Path:
    """Every stage in order (each resumes from its state in ``out_dir``); writes ``out_dir/model.pt``,
    a checkpoint the node, ``bag_to_poses`` and ``evaluate`` load. Returns its path."""
    torch.set_num_threads(max(1, int(cfg.threads)))
    t0 = time.perf_counter()
    prep = prepare(cfg, log)
    encoder, heads = run_encoder(cfg, prep, log)
    cache = run_cache(cfg, prep, encoder, log)
    db = database(cfg, prep, encoder, cache, log)
    model = run_denoiser(cfg, prep, encoder, heads, cache, db, log)
    info = {"recipe": "staged", "bank": {k: v for k, v in prep.bank.info.items() if k != "sequences"},
            "encoder": dataclasses.asdict(cfg.encoder), "database": dataclasses.asdict(cfg.database),
            "denoiser": dict(cfg.denoiser),
            "train_bags": list(cfg.train_bags), "cells": prep.centres.tolist(),
            "wall_s": time.perf_counter() - t0}
    path = save_checkpoint(Path(cfg.out_dir) / "model.pt", model, pose_stats=prep.codec,
                           map_info=map_info_of(prep.sequences), train_info=info)
    log(f"staged training done: {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return path


def load_staged_config(d: dict) -> StagedConfig:
    """StagedConfig from a config mapping (``recipe: staged`` and the keys of :class:`StagedConfig`)."""
    d = {k: v for k, v in d.items() if k != "recipe"}
    unknown = set(d) - {f.name for f in dataclasses.fields(StagedConfig)}
    if unknown:
        raise ValueError(f"staged train config: unknown keys {sorted(unknown)}; known: "
                         f"{sorted(f.name for f in dataclasses.fields(StagedConfig))}")
    return StagedConfig(**coerce_numbers(StagedConfig, d, "staged train config"))
