"""Estimator: the one code path from points to pose (node, batch tool and evaluation all use it).

points (N, 3) sensor frame -> BEV image -> F_P (cache it per frame) -> tuple of T features
(oldest -> newest) -> S DDIM samples in one batch -> pose of the newest frame from the densest
cluster of samples, with covariance, confidence and the samples themselves.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from bevdiffloc_core.bev import turned_images
from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT, CheckpointError, load_checkpoint
from bevdiffloc_core.database import LOOKUP_K, LOOKUP_RADIUS, consensus
from bevdiffloc_core.estimates import FrameCode, PoseEstimate, cluster_pose
from bevdiffloc_core.geometry import wrap_angle as _wrap
from bevdiffloc_core.model.network import BEVDiffLoc
from bevdiffloc_core.model.posecode import PoseCodec
from bevdiffloc_core.params import DATABASE_SEARCH_CHOICES, PRECISION_CHOICES, QUERY_TURNS_CHOICES, default_of
from bevdiffloc_core.train.augment import rotate_scan

__all__ = ["Estimator", "PoseEstimate", "FrameCode", "cluster_pose", "PRECISIONS", "THREAD_POLICIES",
           "HEAVY_OP_MACS", "LOOKUP_K", "LOOKUP_RADIUS", "DATABASE_SEARCHES", "FUSE_SAMPLE_WEIGHT",
           "FUSE_R_XY", "FUSE_R_YAW"]

#: the fused pose (``Estimator.fuse``): the densest mode of the denoiser's samples, each weighing
#: FUSE_SAMPLE_WEIGHT, and the scan's LOOKUP_K nearest entries, each weighing 1, with modes FUSE_R_XY
#: metres and FUSE_R_YAW radians wide (validation drives: SR +2.2 points over the samples' own mode,
#: flat from 5 to 7 m, 10 to 30 degrees and weights 0.25 to 0.5)
FUSE_SAMPLE_WEIGHT = 0.5
FUSE_R_XY = 6.0
FUSE_R_YAW = float(np.deg2rad(20.0))

PRECISIONS = PRECISION_CHOICES
#: how the database is searched at inference (``FeatureDatabase.use_coarse``): the coarse pass ranks
#: by COARSE_DIMS principal components, the exact pass the COARSE_CANDIDATES best of those
DATABASE_SEARCHES = DATABASE_SEARCH_CHOICES
COARSE_DIMS = 64
COARSE_CANDIDATES = 512
THREAD_POLICIES = ("auto", "fixed")
#: the model pose's covariance model unless set (the node's model_covariance_* defaults)
_COV_SCALE = default_of("model_covariance_scale")
_COV_FLOOR = default_of("model_covariance_floor")
# A stage whose typical operation (one conv of the first CNN layer, one transformer projection)
# has fewer multiply-accumulates than this runs on one thread under the "auto" policy. Measured on
# a 2-core AVX512/AMX CPU (OMP_WAIT_POLICY=PASSIVE): a second thread costs more in fork/join and
# wake-ups than it saves below about 2e8 (the small preset's whole per-frame path, the ViT and the
# denoiser of either preset at batch 1: 1 thread is 1.2-3.7x faster) and pays above it (the paper
# preset's CNN: 1.8x faster on 2 threads).
HEAVY_OP_MACS = 2.0e8


def _set_threads(n: int | None) -> None:
    """``torch.set_num_threads(n)`` unless n is None or already the count (changing it costs ~50 us)."""
    if n is not None and n != torch.get_num_threads():
        torch.set_num_threads(n)


class Estimator:
    """Points -> per-frame features -> pose with covariance.

    Threads: two threads may share one estimator (the pipelined node) under the "fixed" policy
    (:meth:`share`); under "auto" each stage sets torch's process-wide count: use it from one thread.

    Args:
        model: a trained :class:`BEVDiffLoc`; meta: the checkpoint meta (``codec``, ``map_info``).
        device: torch device. threads: the most CPU threads a stage may use (None: torch's default).
            thread_policy "auto": each stage (CNN, ViT, denoiser) runs on ``threads`` threads if its
            typical operation has at least ``HEAVY_OP_MACS`` multiply-accumulates, else on one, and
            leaves torch's count there; "fixed": every stage on ``threads``, set once.
        precision: "float32" or "bfloat16" (bfloat16 weights for the CNN trunk and the denoiser, see
            :meth:`BEVDiffLoc.inference_copy`; the DDIM arithmetic and the returned features stay
            float32). denoiser_precision: override for the denoiser alone (None = ``precision``).
        Inference runs on ``self.net``, an inference copy of ``model`` (BatchNorm folded,
        channels-last); ``self.model`` stays the loaded model until :meth:`drop_loaded_model`.
        r_xy, r_yaw: cluster radii (metres, radians). The covariance of a pose is the spread of the
            samples (or entries) it stands for, times cov_scale_xy / cov_scale_yaw (the x-y block /
            the yaw variance, cross terms by the geometric mean), plus cov_floor_xy / cov_floor_yaw
            squared on the diagonal (standard deviations, metres / radians):
            :meth:`set_covariance`, fitted by ``tools/model_alone.py --fit``.
        query_turns: the exact 90° turns of each scan whose features are looked up in the feature
            database (:meth:`code`): 1 (the scan as it is) or 4 (every heading of the same place).
        database_search: "coarse" (two passes, ``FeatureDatabase.use_coarse``: about half the time of
            a full pass over the shipped database), "exact", or "ivf" (an inverted file,
            ``FeatureDatabase.use_index``, for databases of millions of entries).
    """

    def __init__(self, model: BEVDiffLoc, meta: dict, device: str | torch.device = "cpu",
                 threads: int | None = None, precision: str = default_of("precision"), r_xy: float = 2.0,
                 r_yaw: float = float(np.deg2rad(10.0)), cov_floor_xy: float = _COV_FLOOR[0],
                 cov_floor_yaw: float = _COV_FLOOR[1], seed: int = 0,
                 denoiser_precision: str | None = None, thread_policy: str = "auto",
                 query_turns: int = default_of("query_turns"), cov_scale_xy: float = _COV_SCALE[0],
                 cov_scale_yaw: float = _COV_SCALE[1],
                 database_search: str = default_of("database_search")) -> None:
        for p in (precision, denoiser_precision or precision):
            if p not in PRECISIONS:
                raise ValueError(f"precision must be one of {PRECISIONS}, got {p!r}")
        if thread_policy not in THREAD_POLICIES:
            raise ValueError(f"thread_policy must be one of {THREAD_POLICIES}, got {thread_policy!r}")
        if threads is not None:
            if int(threads) < 1:
                raise ValueError(f"threads must be >= 1, got {threads}")
            if thread_policy == "fixed":
                torch.set_num_threads(int(threads))
        self.threads = int(threads) if threads is not None else torch.get_num_threads()
        self.thread_policy = thread_policy
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.net = self.model.inference_copy(precision, denoiser_precision)
        self._config = self.model.config
        self._unit_macs = self.stage_unit_macs(self._config)  # per call: one multiply each
        self.meta = meta
        self.codec: PoseCodec = meta["codec"] if "codec" in meta else PoseCodec.from_dict(meta["pose_stats"])
        self.precision = precision
        self.r_xy, self.r_yaw = float(r_xy), float(r_yaw)
        self.set_covariance(cov_scale_xy, cov_scale_yaw, cov_floor_xy, cov_floor_yaw)
        self._generator = torch.Generator(device=self.device).manual_seed(seed)
        self.clip_range = self._clip_range()
        if int(query_turns) not in QUERY_TURNS_CHOICES:
            raise ValueError(f"query_turns must be one of {QUERY_TURNS_CHOICES}, got {query_turns!r}")
        self.query_turns = int(query_turns)
        self.database = self.net.database
        if database_search not in DATABASE_SEARCHES:
            raise ValueError(f"database_search must be one of {DATABASE_SEARCHES}, got {database_search!r}")
        if self.database is not None and database_search == "ivf":
            self.database.use_index().quantised(False)
        elif self.database is not None:
            self.database.use_coarse(COARSE_DIMS if database_search == "coarse" else 0, COARSE_CANDIDATES)
            # the second pass reads only its candidates' rows; the exact search reads every float key
            self.database.quantised(database_search == "coarse")
        # neighbours a frame keeps: the denoiser's guidance and the lookup's consensus
        self.neighbours_k = max(int(self.config.guide_k), LOOKUP_K) if self.database is not None else 0
        #: nearest entries kept per turn (>= neighbours_k; the localizer raises it to what its map
        #: verifier's hypotheses need, so one query per scan serves both)
        self.query_k = self.neighbours_k

    def set_covariance(self, scale_xy: float, scale_yaw: float, floor_xy: float, floor_yaw: float) -> None:
        """The covariance model of every later pose: spread x scale (x-y block, yaw) + floor^2."""
        vals = (scale_xy, scale_yaw, floor_xy, floor_yaw)
        if not all(np.isfinite(v) and v > 0 for v in vals):
            raise ValueError(f"covariance scales and floors must be finite and > 0, got {vals}")
        root = np.sqrt([scale_xy, scale_xy, scale_yaw])
        self.cov_scale = np.outer(root, root)
        self.cov_floor = np.diag([floor_xy ** 2, floor_xy ** 2, floor_yaw ** 2])

    def share(self) -> None:
        """Make the estimator safe to use from two threads at once: every stage on one torch thread,
        set now and never changed again (each thread then computes on a core of its own)."""
        self.thread_policy, self.threads = "fixed", 1
        torch.set_num_threads(1)

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, device: str | torch.device = "cpu",
                        threads: int | None = None, **kwargs) -> Estimator:
        """Load a checkpoint (``DEFAULT_CHECKPOINT`` when path is None); kwargs go to the constructor."""
        if path is None:
            path = DEFAULT_CHECKPOINT
            if not Path(path).is_file():
                raise CheckpointError(f"default checkpoint {path} is missing; train it first "
                                      f"(bevdiffloc_core.cli.train) or pass a checkpoint path")
        model, meta = load_checkpoint(path, device=device)
        return cls(model, meta, device=device, threads=threads, **kwargs)

    def drop_loaded_model(self) -> None:
        """Let the loaded model's weights go (``self.model`` becomes None; 19 MiB with the shipped model):
        inference reads only the copy. For a process that only localizes (the node, the tools):
        an Estimator of another precision or search is then built from the checkpoint again."""
        self.model = None

    @property
    def config(self):
        """The model's :class:`ModelConfig` (``.bev`` is the BEV config to project scans with)."""
        return self._config

    @property
    def map_info(self) -> dict:
        return self.meta.get("map_info", {})

    @property
    def tuple_size(self) -> int:
        """Frames per tuple (T)."""
        return int(self.config.tuple_size)

    @property
    def has_database(self) -> bool:
        """Whether the checkpoint has a feature database (``model_pose: lookup`` and the map's
        neighbour hypotheses need one)."""
        return self.database is not None

    @property
    def name(self) -> str:
        """The checkpoint's file, for messages."""
        return str(self.meta.get("path", "the checkpoint"))

    def keep_neighbours(self, k: int) -> None:
        """Keep at least ``k`` nearest entries per turn in each scan's one query (:meth:`code_batch`):
        the map verifier's hypotheses, so that they need no second query."""
        if self.database is not None:
            self.query_k = max(int(self.neighbours_k), int(k))

    # ---- features ------------------------------------------------------------------------------
    def bev(self, points: np.ndarray) -> np.ndarray:
        """points (N, 3) float32, metres, sensor frame -> BEV image (H, W) float32 in [0, 1]."""
        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"points must be (N, 3), got shape {pts.shape}")
        return self.config.bev.image(pts[:, :3])

    def encode_images(self, images) -> torch.Tensor:
        """BEV images (B, H, W) (numpy or torch) -> features (B, D) float32 on the device."""
        x = torch.as_tensor(np.asarray(images, dtype=np.float32) if not isinstance(images, torch.Tensor)
                            else images, dtype=torch.float32)
        if x.dim() == 2:
            x = x.unsqueeze(0)
        x = x.unsqueeze(1).to(self.device)
        with torch.inference_mode():
            f = self.net.encode(x, before=lambda stage: _set_threads(self.stage_threads(stage, x.shape[0])))
        return f.float()

    ENCODE_BATCH_BYTES = 32 * 2 ** 20

    def encode_batch_hint(self, max_batch: int = 16) -> int:
        """Scans per ``encode_batch`` call for offline work: as many as keep the first CNN layer's
        float32 activations (scans x N_R rotations x stem channels x (size / 2)^2) within 32 MiB,
        between 1 and ``max_batch``: 16 for the small preset, 1 for the paper preset (whose batched
        encoder was slower per scan than one scan at a time, measured)."""
        c = self.config
        per_scan = c.num_rotations * c.cnn_stem * (c.bev.size / 2.0) ** 2 * 4
        return int(max(1, min(max_batch, self.ENCODE_BATCH_BYTES // per_scan)))

    @staticmethod
    def stage_unit_macs(config) -> dict[str, float]:
        """Multiply-accumulates of each stage's typical operation per frame (CNN, ViT) or per tuple
        sample (denoiser) of a model config: what :meth:`stage_threads` compares with HEAVY_OP_MACS."""
        c = config
        side = c.bev.size / 4.0  # the first residual layer's resolution (stem conv /2, max-pool /2)
        return {
            "cnn": c.num_rotations * side * side * c.cnn_widths[0] ** 2 * 9,
            "vit": c.vit_grid ** 2 * c.vit_dim * 3 * c.vit_dim if c.pooling == "vit" else 0.0,
            "denoiser": c.tuple_size * c.den_dim * 3 * c.den_dim,
        }

    def stage_threads(self, stage: str, batch: int, num_samples: int = 1) -> int | None:
        """Threads for one network stage ("cnn", "vit", "denoiser") of a call on ``batch`` frames or
        tuples (x ``num_samples`` for the denoiser) under the thread policy; None = leave as is
        ("fixed" policy, or not on the CPU)."""
        if stage not in self._unit_macs:
            raise ValueError(f"unknown stage {stage!r}; one of cnn, vit, denoiser")
        if self.thread_policy == "fixed" or self.device.type != "cpu":
            return None
        macs = self._unit_macs[stage] * batch * (num_samples if stage == "denoiser" else 1)
        return self.threads if macs >= HEAVY_OP_MACS else 1

    def encode(self, points: np.ndarray) -> torch.Tensor:
        """One scan (N, 3) -> feature F_P (D,) float32."""
        return self.encode_images(self.bev(points)[None])[0]

    def encode_batch(self, points_list) -> torch.Tensor:
        """Scans [(N_i, 3)] -> features (B, D), one batched network call."""
        if len(points_list) == 0:
            raise ValueError("encode_batch needs at least one scan")
        return self.encode_images(np.stack([self.bev(p) for p in points_list]))

    def code_batch(self, points_list) -> list[FrameCode]:
        """Scans [(N_i, 3)] -> one :class:`FrameCode` each: F_P, and the scan's nearest database
        entries over its ``query_turns`` exact turns (one batched encoder call, one query)."""
        if len(points_list) == 0:
            raise ValueError("code_batch needs at least one scan")
        images = np.stack([self.bev(p) for p in points_list])
        r = self.query_turns if self.database is not None else 1
        if r > 1:  # scan b, turn t: row b r + t
            images = turned_images(images, range(r)).reshape(-1, *images.shape[1:])
        f = self.encode_images(np.ascontiguousarray(images)).view(len(points_list), r, -1)
        if self.database is None:
            return [FrameCode(f[b, 0]) for b in range(len(f))]
        db = self.database
        q_sims, q_idx = db.query(f.cpu(), max(self.query_k, self.neighbours_k))  # (B, R, Q)
        poses, sims = db.merge_turns(q_sims, q_idx, self.neighbours_k)
        codes = self.codec.encode(poses.reshape(-1, 3)).reshape(*poses.shape[:-1], -1)
        q_idx = q_idx.numpy()
        return [FrameCode(f[b, 0], poses[b], sims[b], f[b], codes[b], q_idx[b]) for b in range(len(f))]

    def code(self, points: np.ndarray) -> FrameCode:
        """One scan (N, 3) -> its :class:`FrameCode`."""
        return self.code_batch([points])[0]

    def lookup(self, code: FrameCode) -> PoseEstimate:
        """The database's pose of a scan (no denoiser): the consensus of its ``LOOKUP_K`` best
        entries that lie within ``LOOKUP_RADIUS`` m of the best (mean position, circular mean yaw).
        covariance: the spread of those entries plus the floor; confidence: their share of the K."""
        if code.poses is None:
            raise ValueError("this checkpoint has no feature database, so there is no lookup pose; use "
                             "the denoiser (model_pose: denoiser) or a staged checkpoint")
        cand = np.asarray(code.poses[:LOOKUP_K], dtype=np.float64)
        return self._pose_of(*consensus(cand, LOOKUP_RADIUS), cand)

    def fuse(self, estimate: PoseEstimate, code: FrameCode) -> PoseEstimate:
        """The denoiser's estimate of a scan fused with the scan's own database neighbours: the
        densest mode (:func:`cluster_pose`, FUSE_R_XY / FUSE_R_YAW wide) of the samples, each weighing
        FUSE_SAMPLE_WEIGHT, and the LOOKUP_K nearest entries, each weighing 1. The samples of one
        scan lie close together, and their mode alone is often one lane or a few metres off; the
        entries around them average that out, and the samples pick between the entries' places.
        covariance: the weighted spread of the mode's members (scaled, plus the floor); confidence:
        their share of the weight; samples: the denoiser's own."""
        if code.poses is None:
            raise ValueError("this checkpoint has no feature database, so there is no fused pose; use "
                             "the denoiser (model_pose: denoiser) or a staged checkpoint")
        samples = np.asarray(estimate.samples, dtype=np.float64).reshape(-1, 3)
        cand = np.concatenate([samples, np.asarray(code.poses[:LOOKUP_K], dtype=np.float64)])
        w = np.concatenate([np.full(len(samples), FUSE_SAMPLE_WEIGHT), np.ones(len(cand) - len(samples))])
        return self._pose_of(*cluster_pose(cand, FUSE_R_XY, FUSE_R_YAW, weights=w), cand, w,
                             shown=estimate.samples)

    def estimate(self, tuples: Sequence[Sequence[FrameCode]], num_samples: int, steps: int,
                 seed: int | None = None, model_pose: str = "fused") -> list:
        """The model's own pose of each tuple of frame codes (oldest -> newest), one call for the batch:
        ``model_pose`` "lookup" = the database lookup of the newest scan (:meth:`lookup`; a scan it
        cannot place gets its ValueError in its place), "denoiser" = the DDIM samples' densest mode
        (:meth:`localize_batch`, guided by the frames' neighbours), "fused" = those samples fused with
        the newest scan's nearest entries (:meth:`fuse`; a scan without entries keeps the denoiser's
        pose). The denoiser raises ValueError for the whole batch (e.g. every sample non-finite)."""
        if model_pose == "lookup":
            out = []
            for codes in tuples:
                try:
                    out.append(self.lookup(codes[-1]))
                except ValueError as exc:
                    out.append(exc)
            return out
        features = torch.stack([torch.stack([c.feature for c in codes]) for codes in tuples])
        ests = self.localize_batch(features, num_samples, steps, seed, self.guide_of(tuples))
        if model_pose == "fused":
            ests = [self.fuse(e, codes[-1]) if codes[-1].poses is not None else e
                    for e, codes in zip(ests, tuples, strict=True)]
        return ests

    def hypotheses(self, code: FrameCode, points, k: int, turn_k: int) -> np.ndarray | None:
        """The database's pose hypotheses of a scan (``FeatureDatabase.hypotheses``): its ``k`` nearest
        entries and ``turn_k`` of each exact 90° turn; None without a database (or k = 0). The turns'
        features come from the scan's code, else its points are encoded turned (``query_turns`` 1)."""
        if self.database is None or code is None or not k:
            return None

        def turns():
            if code.turns is not None and len(code.turns) == 4:
                return code.turns[1:4]
            if points is None:
                return None
            images = turned_images(self.bev(points)[None], (1, 2, 3))[0]
            return self.encode_images(np.ascontiguousarray(images))

        return self.database.hypotheses(code.feature, k, turn_k, code.turn_idx, turns)

    def headed_hypotheses(self, points, degrees: Sequence[float], k: int) -> np.ndarray | None:
        """More database hypotheses (K, 3) of a scan, for headings between its exact 90° turns: the
        cloud turned about z by each angle of ``degrees`` (exactly, before its BEV image), each of those
        with its ``query_turns`` exact turns, encoded in one batch, and the ``k`` nearest entries of
        each, with the turn and the angle added back to their yaw. A scan whose heading no training view
        at its place had within about 15° finds none of that place's entries among its own
        neighbours (the town's validation drives: the global step's misses in turns and lane changes,
        7-35° from the nearest training heading); turned by 30° it finds them (docs/results/bench/
        headings.md). None without a database, points, angles or ``k``."""
        if self.database is None or points is None or not k or not len(degrees):
            return None
        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] < 3 or not len(pts):
            return None
        images = [self.bev(rotate_scan(pts[:, :3], None, np.deg2rad(float(deg)))[0]) for deg in degrees]
        r = self.query_turns
        stack = turned_images(np.stack(images), range(r)).reshape(-1, *images[0].shape)
        f = self.encode_images(np.ascontiguousarray(stack)).view(len(degrees), r, -1)
        idx = self.database.query(f.cpu(), int(k))[1].numpy()  # (A, R, k)
        out = []
        for a_i, deg in enumerate(degrees):
            poses = self.database.turn_poses(idx[a_i]).reshape(-1, 3)  # the turns' r x 90° added
            poses[:, 2] = _wrap(poses[:, 2] + np.deg2rad(float(deg)))
            out.append(poses)
        return np.concatenate(out)

    def guide_of(self, codes: Sequence[Sequence[FrameCode]]) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The denoiser's guidance inputs of tuples of frame codes (B tuples of T): (similarities
        (B, T, K), pose codes (B, T, K, 4)); None when the frames carry no neighbours."""
        if not codes or any(c.codes is None for t in codes for c in t):
            return None
        sims = np.stack([[c.sims for c in t] for t in codes])
        pc = np.stack([[c.codes for c in t] for t in codes])
        return torch.as_tensor(sims, dtype=torch.float32), torch.as_tensor(pc, dtype=torch.float32)

    # ---- poses ---------------------------------------------------------------------------------
    def localize(self, features, num_samples: int = 8, steps: int = 10,
                 seed: int | None = None, neighbours=None) -> PoseEstimate:
        """Features (T, D) of a tuple, oldest -> newest -> :class:`PoseEstimate` of the newest frame.
        neighbours: the tuple's guidance inputs (similarities (T, K), pose codes (T, K, 4)), else
        looked up."""
        f = torch.as_tensor(features)
        if f.dim() != 2:
            raise ValueError(f"localize expects features (T, D), got shape {tuple(f.shape)}; "
                             f"use localize_batch for (B, T, D)")
        nb = None if neighbours is None else tuple(torch.as_tensor(g).unsqueeze(0) for g in neighbours)
        return self.localize_batch(f.unsqueeze(0), num_samples, steps, seed, nb)[0]

    def sample_codes(self, features, num_samples: int = 8, steps: int = 10,
                     seed: int | Sequence[int] | None = None, neighbours=None) -> torch.Tensor:
        """Raw DDIM samples: features (B, T, D) -> pose codes (B, S, T, 4) float32 (CPU).
        neighbours: (similarities (B, T, K), pose codes (B, T, K, 4)) found once per frame
        (:meth:`guide_of`); None: the model looks the frames up itself."""
        f = torch.as_tensor(features, dtype=torch.float32).to(self.device)
        t, d = self.config.tuple_size, self.config.feature_dim
        if f.dim() != 3 or f.shape[1:] != (t, d):
            raise ValueError(f"features must be (B, {t}, {d}) for this checkpoint, got {tuple(f.shape)}")
        noise = None
        if seed is not None:
            # one generator per tuple: a tuple's samples do not depend on which tuples share its batch,
            # so localize_batch(F, seed=s)[b] == localize(F[b], seed=s) (node, batch tool, evaluation)
            seeds = [int(seed)] * f.shape[0] if np.ndim(seed) == 0 else [int(v) for v in seed]
            if len(seeds) != f.shape[0]:
                raise ValueError(f"seed must be an int or one int per tuple ({f.shape[0]}), got {len(seeds)}")
            shape = (int(num_samples), t, self.config.pose_dim)
            noise = torch.stack([torch.randn(shape, generator=torch.Generator().manual_seed(v))
                                 for v in seeds])
        _set_threads(self.stage_threads("denoiser", f.shape[0], int(num_samples)))
        with torch.inference_mode():
            codes = self.net.sample(f, num_samples, steps, generator=self._generator,
                                    clip_range=self.clip_range, noise=noise, neighbours=neighbours)
        return codes.float().cpu()

    def localize_batch(self, features, num_samples: int = 8, steps: int = 10,
                       seed: int | Sequence[int] | None = None, neighbours=None) -> list[PoseEstimate]:
        """Features (B, T, D) -> B estimates; B x S chains share one denoiser pass per DDIM step.

        seed None: draw from the estimator's own generator (seeded at construction, so a run is
        reproducible); an int: every tuple's starting noise from a fresh generator with that seed (same
        tuple -> same output, whatever else is in the batch); a sequence: one seed per tuple.
        """
        codes = self.sample_codes(features, num_samples, steps, seed, neighbours)
        poses = self.codec.decode(codes[:, :, -1].double().numpy())  # newest frame, (B, S, 3)
        return [self._estimate(p) for p in poses]

    def _estimate(self, samples: np.ndarray) -> PoseEstimate:
        return self._pose_of(*cluster_pose(samples, self.r_xy, self.r_yaw), samples)

    def _pose_of(self, pose: np.ndarray, members: np.ndarray, samples: np.ndarray,
                 weights: np.ndarray | None = None, shown: np.ndarray | None = None) -> PoseEstimate:
        """PoseEstimate of ``pose`` whose covariance is the (``weights``-weighted) spread of
        ``samples[members]`` (scaled, plus the floor: :meth:`set_covariance`) and whose confidence is
        their share of the samples (of the weight); ``shown``: the estimate's ``samples`` when they
        are not ``samples``."""
        w = np.ones(len(samples)) if weights is None else weights
        dev = samples[members] - pose
        dev[:, 2] = _wrap(dev[:, 2])
        wm = w[members] / w[members].sum()
        cov = ((dev.T * wm) @ dev) * self.cov_scale + self.cov_floor
        x, y, yaw = (float(v) for v in pose)
        return PoseEstimate(x=x, y=y, yaw=float(_wrap(yaw)), covariance=cov,
                            confidence=float(w[members].sum() / w.sum()),
                            samples=samples if shown is None else shown, in_bounds=self.in_bounds(x, y))

    def _clip_range(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(lo, hi) of the pose code inside the trained area (``map_info['bounds']``), cos/sin in
        [-1, 1]: DDIM's x0 estimates are clamped to it (None when the checkpoint has no bounds).
        Computed once at construction (``self.clip_range``), not per call."""
        b = self.map_info.get("bounds")
        if not b:
            return None
        m, s = self.codec.mean_xy, self.codec.std_xy
        lo = torch.tensor([(b[0] - m[0]) / s[0], (b[1] - m[1]) / s[1], -1.0, -1.0], dtype=torch.float32)
        hi = torch.tensor([(b[2] - m[0]) / s[0], (b[3] - m[1]) / s[1], 1.0, 1.0], dtype=torch.float32)
        return lo.to(self.device), hi.to(self.device)

    def in_bounds(self, x: float, y: float) -> bool:
        """Whether (x, y) lies inside ``map_info['bounds']`` = [xmin, ymin, xmax, ymax] (True if unknown)."""
        b = self.map_info.get("bounds")
        if not b:
            return True
        return bool(b[0] <= x <= b[2] and b[1] <= y <= b[3])
