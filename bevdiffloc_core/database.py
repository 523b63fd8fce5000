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
int8 (x 127) next to the weights, in the checkpoint (``database`` entry), so adding a drive means
adding entries (:meth:`concat`), never a new model configuration.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["FeatureDatabase", "KINDS", "consensus"]

#: entry kinds (``FeatureDatabase.kinds`` holds their index)
KINDS = ("real", "augmented", "bank")
#: how many more entries than k a query with exclusion ranks before it skips the near-copies
EXCLUDE_ROOM = 256


def consensus(poses: np.ndarray, radius: float = 4.0) -> np.ndarray:
    """Mean of the poses (K, 3) within ``radius`` metres of the first; circular mean yaw."""
    poses = np.asarray(poses, dtype=np.float64)
    near = np.hypot(*(poses[:, :2] - poses[0, :2]).T) <= radius
    p = poses[near]
    yaw = math.atan2(np.sin(p[:, 2]).sum(), np.cos(p[:, 2]).sum())
    return np.array([p[:, 0].mean(), p[:, 1].mean(), yaw])


class FeatureDatabase:
    """Features of the training frames and their poses; read-only after construction, so one object
    may be shared by threads.

    features (N, D): raw F_P (any norm); poses (N, 3) x, y, yaw in the map frame; ids (N, 2) the
    (training sequence, frame) each entry comes from (a bank view: its anchor frame; -1 unknown);
    kinds (N,) indices into :data:`KINDS`; standardise: z-score each dimension over the database
    before the cosine (``mean`` / ``std`` given, or computed from ``features``). unit_keys: the
    features are already the keys (transformed and unit-norm, as :meth:`state` stores them).
    """

    def __init__(self, features: torch.Tensor, poses: np.ndarray, ids: np.ndarray | None = None,
                 kinds: np.ndarray | None = None, *, standardise: bool = False,
                 mean: torch.Tensor | None = None, std: torch.Tensor | None = None,
                 unit_keys: bool = False) -> None:
        f = torch.as_tensor(features).float()
        if f.dim() != 2 or len(f) == 0:
            raise ValueError(f"a feature database needs features (N, D) with N >= 1, got {tuple(f.shape)}")
        n, d = f.shape
        self.poses = np.asarray(poses, dtype=np.float64).reshape(n, 3)
        self.ids = (np.full((n, 2), -1, np.int64) if ids is None else np.asarray(ids, np.int64).reshape(n, 2))
        self.kinds = np.zeros(n, np.uint8) if kinds is None else np.asarray(kinds, np.uint8).reshape(n)
        self.standardise = bool(standardise)
        if self.standardise and not unit_keys:
            mean = f.mean(0) if mean is None else torch.as_tensor(mean).float()
            std = f.std(0).clamp_min(1e-6) if std is None else torch.as_tensor(std).float()
        self.mean = None if not self.standardise else torch.as_tensor(mean).float().reshape(d)
        self.std = None if not self.standardise else torch.as_tensor(std).float().reshape(d)
        self.keys = f if unit_keys else self.transform(f)
        self._codes: tuple | None = None

    # ---- shape -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.poses)

    @property
    def dim(self) -> int:
        """D, the feature width."""
        return int(self.keys.shape[1])

    def counts(self) -> dict[str, int]:
        """Entries of each kind."""
        return {k: int((self.kinds == i).sum()) for i, k in enumerate(KINDS)}

    def __repr__(self) -> str:
        kinds = ", ".join(f"{v} {k}" for k, v in self.counts().items() if v)
        return f"FeatureDatabase({len(self)} entries: {kinds}; D {self.dim}, standardised {self.standardise})"

    # ---- queries ---------------------------------------------------------------------------------
    def transform(self, features: torch.Tensor) -> torch.Tensor:
        """Features (..., D) -> the unit vectors compared with the keys (standardised first when the
        database is)."""
        f = torch.as_tensor(features).float()
        if self.standardise:
            f = (f - self.mean) / self.std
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
        q = self.transform(f.reshape(-1, self.dim).to(self.keys.device))
        qid = None
        if query_ids is not None and exclude >= 0:
            qid = torch.as_tensor(np.asarray(query_ids).reshape(-1, 2))
        # room for the skipped near-copies: a frame's augmented copies and its neighbours' (16 each) and
        # the bank views of nearby anchors can fill the first hundred places
        extra = min(EXCLUDE_ROOM, len(self) - k) if qid is not None else 0
        db_ids = torch.as_tensor(self.ids) if qid is not None else None
        sims = [torch.empty((0, k))]
        idx = [torch.empty((0, k), dtype=torch.long)]
        for a in range(0, len(q), chunk):
            # (N, D) @ (D, B) reads the keys once, row-major: about 4x faster than q @ keys.T
            s = (self.keys @ q[a:a + chunk].T).T
            v, i = s.topk(k + extra, dim=1)
            if extra:
                qi, di = qid[a:a + chunk], db_ids[i]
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
        b, r = f.shape[:2]
        k = int(min(max(1, k), len(self)))
        sims, idx = self.query(f, k)  # (B, R, k)
        sims, idx = sims.reshape(b, r * k), idx.reshape(b, r * k)
        order = sims.argsort(dim=1, descending=True, stable=True)[:, :k]
        best, turn = idx.gather(1, order).numpy(), (order // k).numpy()
        poses = self.poses[best].copy()
        poses[..., 2] = np.remainder(poses[..., 2] + turn * (math.pi / 2) + math.pi, 2 * math.pi) - math.pi
        return poses, sims.gather(1, order).numpy()

    def lookup(self, turn_features: torch.Tensor, k: int = 8,
               radius: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
        """The database's pose of each scan: (B, R, D) turn features -> (poses (B, 3), best similarity
        (B,)): the consensus (:func:`consensus`) of the k best entries over all turns."""
        poses, sims = self.turned_neighbours(turn_features, k)
        return np.stack([consensus(p, radius) for p in poses]), sims[:, 0]

    def codes(self, codec) -> torch.Tensor:
        """Pose codes (N, 4) of the entries under ``codec`` (the denoiser's guidance), computed once."""
        key = tuple(float(v) for v in (*codec.mean_xy, *codec.std_xy))
        if self._codes is None or self._codes[0] != key:
            self._codes = (key, torch.as_tensor(codec.encode(self.poses), dtype=torch.float32))
        return self._codes[1]

    # ---- building and storage -------------------------------------------------------------------
    def concat(self, *others: FeatureDatabase) -> FeatureDatabase:
        """This database with the entries of ``others`` added (same width; the keys are re-standardised
        over the union when this one is standardised)."""
        parts = (self, *others)
        if any(o.dim != self.dim for o in others):
            raise ValueError("databases of different feature widths cannot be joined")
        raw = [p.raw_features() for p in parts]
        return FeatureDatabase(torch.cat(raw), np.concatenate([p.poses for p in parts]),
                               np.concatenate([p.ids for p in parts]),
                               np.concatenate([p.kinds for p in parts]),
                               standardise=self.standardise)

    def raw_features(self) -> torch.Tensor:
        """The features as compared before normalisation (the unit keys, de-standardised when
        standardised: equal to the input features up to their norm)."""
        return self.keys * self.std + self.mean if self.standardise else self.keys

    def subset(self, mask: np.ndarray) -> FeatureDatabase:
        """The entries where ``mask`` (N,) is true (keys as they are, no re-standardisation)."""
        m = np.asarray(mask, bool)
        return FeatureDatabase(self.keys[torch.as_tensor(m)], self.poses[m], self.ids[m], self.kinds[m],
                               standardise=self.standardise, mean=self.mean, std=self.std, unit_keys=True)

    def state(self) -> dict:
        """Plain tensors for a checkpoint (``torch.load(weights_only=True)`` reads them back)."""
        d = {"keys": torch.round(self.keys * 127).clamp(-127, 127).to(torch.int8),
             "poses": torch.as_tensor(self.poses, dtype=torch.float64),
             "ids": torch.as_tensor(self.ids, dtype=torch.int32),
             "kinds": torch.as_tensor(self.kinds, dtype=torch.uint8),
             "standardise": self.standardise}
        if self.standardise:
            d["mean"], d["std"] = self.mean.clone(), self.std.clone()
        return d

    @classmethod
    def from_state(cls, d: dict, where: str = "database") -> FeatureDatabase:
        """Inverse of :meth:`state`; a malformed entry raises ValueError naming ``where``."""
        try:
            keys = F.normalize(d["keys"].float(), dim=1)
            n = len(keys)
            poses = d["poses"].double().numpy().reshape(n, 3)
            ids = d["ids"].long().numpy().reshape(n, 2)
            kinds = d["kinds"].numpy().reshape(n)
            std = bool(d.get("standardise", False))
            return cls(keys, poses, ids, kinds, standardise=std, mean=d.get("mean"), std=d.get("std"),
                       unit_keys=True)
        except (KeyError, AttributeError, RuntimeError, ValueError, TypeError) as e:
            raise ValueError(f"{where} is not a feature database ({type(e).__name__}: {e}); "
                             f"rebuild it with the staged recipe") from e
