""":class:`FeatureDatabase`: the model's feature database, one object that builds, stores and queries it.

The database holds features F_P of the training drives' frames, each with the pose it shows in the
map frame:

* ``real``: every valid training frame, as recorded;
* ``augmented``: the same frames under exact image-space augmentation (90° turns with the yaw label
  turned, integer pixel shifts with the position label moved by the same metres; ``imageaug``), which
  fill the space between the recorded poses (REFERENCE §12b);
* ``bank``: views rendered from stitched local maps of the training drives at offset poses (the
  other lanes, the other direction; ``train.bank``).

Nothing else enters it: no test drive and no drive generated for checking.

One lookup serves everyone: the denoiser's retrieval guidance (training and inference), the
model-alone pose (:meth:`lookup`: the consensus of the nearest entries of the scan's 4 exact turns),
and the map verifier's hypotheses (:meth:`neighbours`). Features are compared by cosine, optionally
after standardising each dimension over the database (``standardise``). Keys are stored unit-norm as
int8 (x 127), or packed in fewer bits (:meth:`with_key_bits`), next to the weights, in the checkpoint
(``database`` entry), so adding a drive means adding entries (:meth:`extend`), never a new model
configuration.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from bevdiffloc_core.geometry import wrap_angle
from bevdiffloc_core.ivf import INDEX_CELL, INDEX_PROBES, inverted_file
from bevdiffloc_core.keycodec import check_bits, read_keys, stored_keys

__all__ = ["FeatureDatabase", "KINDS", "consensus", "principal_axes", "LOOKUP_K", "LOOKUP_RADIUS",
           "THIN_YAW_DEG"]

#: entry kinds (``FeatureDatabase.kinds`` holds their index)
KINDS = ("real", "augmented", "bank")
#: the lookup's pose: the consensus of the LOOKUP_K best entries within LOOKUP_RADIUS metres of the
#: best (REFERENCE §12b)
LOOKUP_K = 8
LOOKUP_RADIUS = 4.0
#: the yaw side of a pose cell of :meth:`FeatureDatabase.thinned` (degrees)
THIN_YAW_DEG = 10.0
#: how many more entries than k a query with exclusion ranks before it skips the near-copies
EXCLUDE_ROOM = 256


def principal_axes(x: torch.Tensor, dims: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows x (N, D) -> (their mean (D,), the ``dims`` principal axes (D, dims)): the top right
    singular vectors of (at most 50,000 evenly spaced) centred rows."""
    sub = x[:: max(1, len(x) // 50000)]
    centre = sub.mean(0)
    _, _, v = torch.linalg.svd(sub - centre, full_matrices=False)
    return centre, v[:dims].T.contiguous()


def consensus(poses: np.ndarray, radius: float = LOOKUP_RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """The poses (K, 3) within ``radius`` metres of the first -> (their mean pose (3,) with a circular
    mean yaw, the member mask (K,))."""
    poses = np.asarray(poses, dtype=np.float64)
    near = np.hypot(*(poses[:, :2] - poses[0, :2]).T) <= radius
    p = poses[near]
    yaw = math.atan2(np.sin(p[:, 2]).sum(), np.cos(p[:, 2]).sum())
    return np.array([p[:, 0].mean(), p[:, 1].mean(), yaw]), near


class FeatureDatabase:
    """Features of the training frames and their poses; read-only after construction, so one object
    may be shared by threads.

    features (N, D): raw F_P (any norm); poses (N, 3) x, y, yaw in the map frame; ids (N, 2) the
    (training sequence, frame) each entry comes from (a bank view: its anchor frame; -1 unknown);
    kinds (N,) indices into :data:`KINDS`.

    The comparison (:meth:`transform`): optionally z-score each dimension over the database
    (``standardise``), optionally project onto the ``dims`` principal axes of the database (``dims``
    > 0: a smaller key, so a query reads less memory), then the cosine. The statistics (``mean``,
    ``std``, ``centre``, ``basis``) are computed from ``features`` unless given. unit_keys: the
    features are already the keys (transformed and unit-norm, as :meth:`state` stores them); the
    statistics must then be given.
    """

    def __init__(self, features: torch.Tensor, poses: np.ndarray, ids: np.ndarray | None = None,
                 kinds: np.ndarray | None = None, *, standardise: bool = False, dims: int = 0,
                 mean: torch.Tensor | None = None, std: torch.Tensor | None = None,
                 centre: torch.Tensor | None = None, basis: torch.Tensor | None = None,
                 unit_keys: bool = False) -> None:
        f = torch.as_tensor(features).float()
        if f.dim() != 2 or len(f) == 0:
            raise ValueError(f"a feature database needs features (N, D) with N >= 1, got {tuple(f.shape)}")
        n = len(f)
        self.poses = np.asarray(poses, dtype=np.float64).reshape(n, 3)
        self.ids = (np.full((n, 2), -1, np.int64) if ids is None else np.asarray(ids, np.int64).reshape(n, 2))
        self.kinds = np.zeros(n, np.uint8) if kinds is None else np.asarray(kinds, np.uint8).reshape(n)
        self.standardise = bool(standardise)
        self.mean, self.std, self.centre, self.basis = (None if v is None else torch.as_tensor(v).float()
                                                        for v in (mean, std, centre, basis))
        if not unit_keys:
            z = f
            if self.standardise:
                if self.mean is None:
                    self.mean, self.std = f.mean(0), f.std(0).clamp_min(1e-6)
                z = (f - self.mean) / self.std
            if dims and self.basis is None:
                if not 0 < dims < f.shape[1]:
                    raise ValueError(f"dims must be in (0, {f.shape[1]}), got {dims}")
                self.centre, self.basis = principal_axes(F.normalize(z, dim=1), dims)
        if self.standardise and (self.mean is None or self.std is None):
            raise ValueError("a standardised database needs its mean and std")
        self.feature_dim = int(self.mean.shape[0]) if self.mean is not None else (
            int(self.basis.shape[0]) if self.basis is not None else int(f.shape[1]))
        self._keys = f if unit_keys else self.transform(f)
        self._q8: torch.Tensor | None = None  # the stored int8 keys and each row's norm: from_state
        self._norms: torch.Tensor | None = None
        self._scale: torch.Tensor | None = None  # packed keys: each dimension's scale (keycodec)
        self._codes: tuple | None = None
        self._coarse: tuple | None = None  # (centre, basis, coarse keys, candidates): use_coarse
        self._index = None  # a faiss inverted file of the keys: use_index
        self.key_bits = 8  # how state() stores the keys: with_key_bits

    @property
    def keys(self) -> torch.Tensor:
        """The unit keys (N, key_dim) float32; made again from the int8 ones (the same values) when
        :meth:`quantised` let them go."""
        if self._keys is None:
            self._keys = self._dequantised(self._q8)
        return self._keys

    @property
    def _stored(self) -> torch.Tensor:
        return self._keys if self._keys is not None else self._q8

    def quantised(self, on: bool = True) -> FeatureDatabase:
        """Hold the keys as the checkpoint stores them (int8, each row's norm): a quarter of the memory
        (the shipped model: 214 -> 55 MiB). The second pass makes its candidates' rows float, to the
        values :meth:`from_state` gave, so every answer is the same; a search that reads every key makes
        them all float again. A database not read from a checkpoint keeps its float keys. ``on`` False:
        keep the float keys only (for a search that reads them all) and let the int8 ones go."""
        if not on:
            self.keys  # noqa: B018 - made float first, when they were let go
            self._q8 = self._norms = self._scale = None
        elif self._q8 is not None:
            self._keys = None
        return self

    def _rows(self, idx: torch.Tensor) -> torch.Tensor:
        """Keys of the entries ``idx`` (any shape) -> (..., key_dim) float32."""
        if self._keys is not None:
            return self._keys[idx]
        return self._dequantised(self._q8[idx], self._norms[idx])

    def _dequantised(self, q8: torch.Tensor, norms: torch.Tensor | None = None) -> torch.Tensor:
        """Stored int8 rows (or packed keys' levels) -> their unit keys, the same values whatever rows."""
        x = q8.float() if self._scale is None else q8.float() * self._scale
        return x / (self._norms if norms is None else norms)

    def use_coarse(self, dims: int = 64, candidates: int = 512) -> FeatureDatabase:
        """Search in two passes from now on: rank every entry by its key's ``dims`` principal
        components (a quarter of the memory a full pass reads), then the ``candidates`` best by their
        exact cosine. The k best of those are the exact k best unless one lies beyond the candidates
        in the coarse ranking (recall of the 24 best: 0.9994 on the shipped database). Queries with
        near-copy exclusion (training) stay exact. ``dims`` 0 switches back to exact search. It sets
        the search of this object, so of every estimator and model that shares it."""
        self._index = None
        if not dims or dims >= self.key_dim or candidates >= len(self):
            self._coarse = None
            return self
        centre, basis = principal_axes(self.keys, dims)
        self._coarse = (centre, basis, ((self.keys - centre) @ basis).contiguous(), int(candidates))
        return self

    def use_index(self, cell_size: int = INDEX_CELL, probes: int = INDEX_PROBES,
                  threads: int = 1) -> FeatureDatabase:
        """Search an inverted file of the keys from now on (:func:`bevdiffloc_core.ivf.inverted_file`:
        faiss's IVF, a query reads its ``probes`` nearest cells of about ``cell_size`` entries), built
        here on ``threads`` threads. Queries with near-copy exclusion stay exact. ``cell_size`` 0
        switches back. It sets the search of this object, as :meth:`use_coarse` does."""
        self._index = inverted_file(self.keys.numpy(), cell_size, probes, threads) if cell_size else None
        if self._index is not None:
            self._coarse = None
        return self

    @property
    def indexed(self) -> bool:
        """Whether queries search the inverted file (:meth:`use_index`)."""
        return self._index is not None

    @property
    def coarse(self) -> bool:
        """Whether queries search in two passes (:meth:`use_coarse`)."""
        return self._coarse is not None

    # ---- shape -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.poses)

    @property
    def dim(self) -> int:
        """D, the width of the features it compares (F_P)."""
        return self.feature_dim

    @property
    def key_dim(self) -> int:
        """The width of the stored keys (``dims`` when projected, else D)."""
        return int(self._stored.shape[1])

    def counts(self) -> dict[str, int]:
        """Entries of each kind."""
        return {k: int((self.kinds == i).sum()) for i, k in enumerate(KINDS)}

    def __repr__(self) -> str:
        kinds = ", ".join(f"{v} {k}" for k, v in self.counts().items() if v)
        return (f"FeatureDatabase({len(self)} entries: {kinds}; D {self.dim}, keys {self.key_dim}, "
                f"standardised {self.standardise})")

    # ---- queries ---------------------------------------------------------------------------------
    def transform(self, features: torch.Tensor) -> torch.Tensor:
        """Features (..., D) -> the unit vectors compared with the keys (standardised first when the
        database is)."""
        f = torch.as_tensor(features).float()
        if self.standardise:
            f = (f - self.mean) / self.std
        if self.basis is not None:  # the unit vector's principal components
            f = (F.normalize(f, dim=-1) - self.centre) @ self.basis
        return F.normalize(f, dim=-1)

    def query(self, features: torch.Tensor, k: int, query_ids: np.ndarray | None = None, exclude: int = -1,
              chunk: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
        """The k most similar entries of features (..., D) -> (cosine similarities (..., k), indices
        (..., k)), best first.

        query_ids (..., 2): the (sequence, frame) of each query, for training queries: entries of the
        same sequence within ``exclude`` frames (a near-copy of the query itself) are skipped.
        """
        f = torch.as_tensor(features)
        if f.shape[-1] != self.dim:
            raise ValueError(f"features of width {f.shape[-1]} queried against a database of width "
                             f"{self.dim}")
        lead, device = f.shape[:-1], f.device
        k = int(min(max(1, k), len(self)))
        q = self.transform(f.reshape(-1, self.dim).to(self._stored.device))
        qid = None
        if query_ids is not None and exclude >= 0:
            qid = torch.as_tensor(np.asarray(query_ids).reshape(-1, 2))
        # room for the skipped near-copies: a frame's augmented copies and its neighbours' (16 each) and
        # the bank views of nearby anchors can fill the first hundred places
        extra = min(EXCLUDE_ROOM, len(self) - k) if qid is not None else 0
        db_ids = torch.as_tensor(self.ids) if qid is not None else None
        sims = [torch.empty((0, k))]
        idx = [torch.empty((0, k), dtype=torch.long)]
        if self._index is not None and qid is None:
            found_s, found_i = self._index.search(np.ascontiguousarray(q.numpy()), k)
            if (found_i >= 0).all():  # else the cells read held fewer than k entries: search exactly
                return (torch.from_numpy(found_s).reshape(*lead, k).to(device),
                        torch.from_numpy(found_i).long().reshape(*lead, k).to(device))
        # two passes only for plain queries (no exclusion) that want no more than the candidates
        coarse = self._coarse if qid is None and self._coarse and k <= self._coarse[3] else None
        step = min(chunk, 64) if coarse is not None else chunk  # the candidates' keys: 64 x C x D floats
        for a in range(0, len(q), step):
            qa = q[a:a + step]
            if coarse is not None:
                _, basis, ckeys, cand = coarse
                # the constant centre . q term is the same for every entry, so ranking needs none
                near = (ckeys @ (qa @ basis).T).T.topk(cand, dim=1)[1]
                exact = torch.einsum("qd,qrd->qr", qa, self._rows(near))
                v, j = exact.topk(k, dim=1)
                sims.append(v)
                idx.append(near.gather(1, j))
                continue
            # (N, D) @ (D, B) reads the keys once, row-major: about 4x faster than q @ keys.T
            s = (self.keys @ qa.T).T
            v, i = s.topk(k + extra, dim=1)
            if extra:
                qi, di = qid[a:a + step], db_ids[i]
                bad = (di[..., 0] == qi[:, None, 0]) & ((di[..., 1] - qi[:, None, 1]).abs() <= exclude) & \
                      (qi[:, None, 0] >= 0)
                v = v.masked_fill(bad, -2.0)
                order = v.argsort(dim=1, descending=True, stable=True)[:, :k]
                v, i = v.gather(1, order), i.gather(1, order)
            sims.append(v)
            idx.append(i)
        return torch.cat(sims).reshape(*lead, k).to(device), torch.cat(idx).reshape(*lead, k).to(device)

    def neighbours(self, feature: torch.Tensor, k: int) -> tuple[np.ndarray, np.ndarray]:
        """One feature (D,) -> (poses (k, 3) [x, y, yaw] in the map frame, similarities (k,)), best first."""
        sims, idx = self.query(torch.as_tensor(feature).reshape(1, -1), k)
        return self.poses[idx[0].numpy()], sims[0].numpy()

    def turned_neighbours(self, turn_features: torch.Tensor, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Features of a scan's exact 90° turns (B, R, D) (turn r = the image turned r x 90°) ->
        the k best entries over all turns, merged by similarity: (poses (B, k, 3), similarities (B, k)).

        An entry found for turn r shows the scan turned by r x 90°, so the scan's own yaw is the
        entry's plus r x 90°.
        """
        f = torch.as_tensor(turn_features)
        k = int(min(max(1, k), len(self)))
        return self.merge_turns(*self.query(f, k), k)

    def merge_turns(self, sims: torch.Tensor, idx: torch.Tensor, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Per-turn query results (B, R, K) (``query`` of (B, R, D) turn features, K >= k) -> the k
        best over all turns as :meth:`turned_neighbours` returns them (its top k lie in each turn's
        top k, so a query with a larger K merges to the same result)."""
        sims, idx = torch.as_tensor(sims), torch.as_tensor(idx)
        b, r, kk = sims.shape
        k = int(min(max(1, k), kk))
        sims, idx = sims[..., :k].reshape(b, r * k), idx[..., :k].reshape(b, r * k)
        order = sims.argsort(dim=1, descending=True, stable=True)[:, :k]
        best, turn = idx.gather(1, order).numpy(), (order // k).numpy()
        return self._turned(best, turn), sims.gather(1, order).numpy()

    def _turned(self, idx: np.ndarray, turn: np.ndarray) -> np.ndarray:
        """Poses of entries ``idx`` with ``turn`` x 90° added to the yaw (wrapped), same shapes."""
        poses = self.poses[idx].copy()
        poses[..., 2] = np.remainder(poses[..., 2] + turn * (math.pi / 2) + math.pi, 2 * math.pi) - math.pi
        return poses

    def turn_poses(self, idx: np.ndarray) -> np.ndarray:
        """Entry indices per turn (R, K) -> their poses (R, K, 3) with turn r's r x 90° added to the
        yaw: the scan's own pose as each entry of each turn says it is."""
        idx = np.asarray(idx)
        return self._turned(idx, np.arange(idx.shape[0])[:, None])

    def hypotheses(self, feature: torch.Tensor, k: int, turn_k: int, turn_idx: np.ndarray | None = None,
                   turn_features=None) -> np.ndarray:
        """A scan's pose hypotheses (K, 3), each an entry's pose as the scan's own: the ``k`` nearest
        entries of its feature, then, for each exact turn r = 1..3 of its BEV image (``turn_k`` > 0),
        the ``turn_k`` nearest entries of the turned image's feature with r x 90° added to their yaw
        (a heading that no training view had is then found from the views of the same place at
        another one). ``turn_idx`` (R, Q): the scan's per-turn nearest entries from its one query, used
        when they hold enough (no second query); else the feature is queried, and ``turn_features()``
        gives the turns' features (3, D) (or None: no turn hypotheses)."""
        idx = turn_idx
        if idx is not None and idx.shape[1] >= max(k, turn_k) and (idx.shape[0] == 4 or not turn_k):
            turned = self.turn_poses(idx)
            poses = [turned[0, :k]]
            if turn_k:
                poses += [turned[r, :turn_k] for r in (1, 2, 3)]
            return np.concatenate(poses)
        poses = [self.neighbours(feature, k)[0]]
        turned = turn_features() if turn_k and turn_features is not None else None
        if turned is not None:
            idx = self.query(turned, turn_k)[1].numpy()
            for r in (1, 2, 3):
                p = self.poses[idx[r - 1]].copy()
                p[:, 2] = wrap_angle(p[:, 2] + r * math.pi / 2)
                poses.append(p)
        return np.concatenate(poses)

    def lookup(self, turn_features: torch.Tensor, k: int = LOOKUP_K,
               radius: float = LOOKUP_RADIUS) -> tuple[np.ndarray, np.ndarray]:
        """The database's pose of each scan: (B, R, D) turn features -> (poses (B, 3), best similarity
        (B,)): the consensus (:func:`consensus`) of the k best entries over all turns."""
        poses, sims = self.turned_neighbours(turn_features, k)
        return np.stack([consensus(p, radius)[0] for p in poses]), sims[:, 0]

    def codes(self, codec) -> torch.Tensor:
        """Pose codes (N, 4) of the entries under ``codec`` (the denoiser's guidance), computed once."""
        key = tuple(float(v) for v in (*codec.mean_xy, *codec.std_xy))
        if self._codes is None or self._codes[0] != key:
            self._codes = (key, torch.as_tensor(codec.encode(self.poses), dtype=torch.float32))
        return self._codes[1]

    # ---- building and storage -------------------------------------------------------------------
    def extend(self, features: torch.Tensor, poses: np.ndarray, ids: np.ndarray | None = None,
               kinds: np.ndarray | None = None) -> FeatureDatabase:
        """This database with more entries (e.g. a new drive's frames), compared the same way (this
        database's statistics; nothing is refitted, no new model configuration)."""
        f = torch.as_tensor(features).float()
        if f.dim() != 2 or f.shape[1] != self.dim:
            raise ValueError(f"features of width {f.shape[-1]} cannot join a database of width {self.dim}")
        n = len(f)
        ids = np.full((n, 2), -1, np.int64) if ids is None else np.asarray(ids, np.int64).reshape(n, 2)
        kinds = np.zeros(n, np.uint8) if kinds is None else np.asarray(kinds, np.uint8).reshape(n)
        return self.like(torch.cat([self.keys, self.transform(f)]), np.concatenate([self.poses, poses]),
                          np.concatenate([self.ids, ids]), np.concatenate([self.kinds, kinds]))

    def thinned(self, cell: float, yaw_deg: float = THIN_YAW_DEG) -> FeatureDatabase:
        """This database with one entry per pose cell of ``cell`` metres x ``cell`` metres x
        ``yaw_deg`` degrees: the first entry in the database's order (real frames come before their
        augmented encodings and the bank views, so a recorded frame is kept where one falls). The
        lookup and the hypotheses read poses, and entries of one cell show nearly the same view
        (docs/results/bench/compact.md: on the town's validation drives 1.75 m x 10° keeps 36 % of the
        entries, 1 m x 10° 60 %). ``cell`` 0 returns this database."""
        if cell <= 0:
            return self
        if yaw_deg <= 0:
            raise ValueError(f"the yaw cell must be > 0 degrees, got {yaw_deg}")
        cells = np.stack([np.floor(self.poses[:, 0] / cell), np.floor(self.poses[:, 1] / cell),
                          np.floor((wrap_angle(self.poses[:, 2]) + math.pi) / math.radians(yaw_deg))], 1)
        _, first = np.unique(cells.astype(np.int64), axis=0, return_index=True)
        keep = np.sort(first)
        return self.like(self.keys[torch.as_tensor(keep)], self.poses[keep], self.ids[keep],
                          self.kinds[keep])

    def projected(self, dims: int) -> FeatureDatabase:
        """This database with its keys projected onto their ``dims`` principal axes (and queries the
        same way: :meth:`transform`); a projected database is returned as it is (``dims`` 0 too)."""
        if not dims or self.basis is not None:
            return self
        if not 0 < dims < self.key_dim:
            raise ValueError(f"dims must be in (0, {self.key_dim}), got {dims}")
        centre, basis = principal_axes(self.keys, dims)
        keys = F.normalize((self.keys - centre) @ basis, dim=1)
        return FeatureDatabase(keys, self.poses, self.ids, self.kinds, standardise=self.standardise,
                               mean=self.mean, std=self.std, centre=centre, basis=basis, unit_keys=True)

    def nbytes(self) -> int:
        """Bytes of the stored form (:meth:`state`): the keys (int8, or ``key_bits`` a component),
        float32 poses, int32 ids, kinds."""
        key = self.key_dim if self.key_bits == 8 else -(-self.key_dim // 8) * self.key_bits
        return len(self) * (key + 3 * 4 + 2 * 4 + 1)

    def with_key_bits(self, bits: int) -> FeatureDatabase:
        """This database, stored by :meth:`state` with ``bits`` a key component (8: int8 rows; fewer:
        :func:`bevdiffloc_core.keycodec.pack_keys`). Its answers stay those of its float keys until it
        is stored and read back."""
        if check_bits(bits) == self.key_bits:  # refused here, not at the save
            return self
        db = self.like(self.keys, self.poses, self.ids, self.kinds)
        db.key_bits = int(bits)
        return db

    def like(self, keys, poses, ids, kinds) -> FeatureDatabase:
        """A database of the unit ``keys`` (N, key_dim), already made this database's way
        (:meth:`transform`), with their poses, ids and kinds, compared and stored as this one is."""
        db = FeatureDatabase(keys, poses, ids, kinds, standardise=self.standardise, mean=self.mean,
                             std=self.std, centre=self.centre, basis=self.basis, unit_keys=True)
        db.key_bits = self.key_bits
        return db

    def state(self) -> dict:
        """Plain tensors for a checkpoint (``torch.load(weights_only=True)`` reads them back); keys read
        from one are written back as read."""
        # rows held as read from a checkpoint (int8, or packed keys' levels) are written back as read; a
        # database made from another (like, with_key_bits) holds none and is stored from its float keys
        held = self._q8 is not None
        d = {**stored_keys(None if held else self.keys, self.key_bits, self._q8, self._scale),
             "poses": torch.as_tensor(self.poses, dtype=torch.float32),  # 0.1 mm at 1 km
             "ids": torch.as_tensor(self.ids, dtype=torch.int32),
             "kinds": torch.as_tensor(self.kinds, dtype=torch.uint8),
             "standardise": self.standardise}
        for name in ("mean", "std", "centre", "basis"):
            if getattr(self, name) is not None:
                d[name] = getattr(self, name).clone()
        return d

    @classmethod
    def from_state(cls, d: dict, where: str = "database") -> FeatureDatabase:
        """Inverse of :meth:`state`; a malformed entry raises ValueError naming ``where``."""
        try:
            k = read_keys(d)
            n = len(k["keys"])
            poses = d["poses"].double().numpy().reshape(n, 3)
            ids = d["ids"].long().numpy().reshape(n, 2)
            kinds = d["kinds"].numpy().reshape(n)
            db = cls(k["keys"], poses, ids, kinds, standardise=bool(d.get("standardise", False)),
                     mean=d.get("mean"), std=d.get("std"), centre=d.get("centre"), basis=d.get("basis"),
                     unit_keys=True)
            db.key_bits, db._scale, db._q8, db._norms = k["bits"], k["scale"], k["q8"], k["norms"]
            return db
        except (KeyError, AttributeError, RuntimeError, ValueError, TypeError) as e:
            raise ValueError(f"{where} is not a feature database ({type(e).__name__}: {e}); "
                             f"rebuild it with the staged recipe") from e
