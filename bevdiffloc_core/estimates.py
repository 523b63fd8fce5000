"""The model's answers about scans: :class:`FrameCode` (one scan as the model sees it), :class:`PoseEstimate`
(a pose with its covariance and samples) and :func:`cluster_pose` (the densest mode of pose samples).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bevdiffloc_core.geometry import wrap_angle as _wrap

__all__ = ["FrameCode", "PoseEstimate", "cluster_pose", "mean_pose"]

@dataclass
class FrameCode:
    """One scan as the model sees it, computed once and kept in the tuple buffer: its feature F_P
    (D,), and, when the model has a feature database, its ``neighbours`` nearest entries over the
    scan's exact 90° turns (``FeatureDatabase.turned_neighbours``): their poses (K, 3) in the map
    frame with the turn added, and similarities (K,), best first; ``turns`` the features of those
    turns (R, D), turn r = the image turned r x 90° (row 0 is ``feature``); ``codes`` the poses as
    the denoiser's pose codes (K, 4), computed once with the scan rather than for every tuple;
    ``turn_idx`` the database indices of each turn's own nearest entries (R, Q), best first, from the
    same query (``Estimator.query_k`` of them: the map verifier's hypotheses when it needs more than K)."""

    feature: torch.Tensor
    poses: np.ndarray | None = None
    sims: np.ndarray | None = None
    turns: torch.Tensor | None = None
    codes: np.ndarray | None = None
    turn_idx: np.ndarray | None = None


@dataclass
class PoseEstimate:
    """Pose of the newest frame of a tuple in the map frame.

    x, y (metres), yaw (radians, wrapped like ``geometry.wrap_angle``); covariance (3, 3) of (x, y, yaw)
    over the cluster's samples (yaw deviations on the circle), floored so it is positive definite;
    confidence in [0, 1] = share of samples in the densest cluster; samples (S, 3) all sampled poses;
    in_bounds = the pose lies inside the checkpoint's trained area (``map_info['bounds']``; True when
    unknown).
    """

    x: float
    y: float
    yaw: float
    covariance: np.ndarray
    confidence: float
    samples: np.ndarray
    in_bounds: bool

    @property
    def pose(self) -> np.ndarray:
        """(3,) [x, y, yaw]."""
        return np.array([self.x, self.y, self.yaw])


def cluster_pose(samples: np.ndarray, r_xy: float = 2.0, r_yaw: float = np.deg2rad(10.0),
                 iterations: int = 3, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Densest cluster of pose samples (S, 3) [x, y, yaw] -> (pose (3,), member mask (S,)).

    Each sample counts the samples within r_xy metres and r_yaw radians (yaw on the circle); the
    densest one seeds the cluster (ties: the one with the smallest summed distance to its members);
    then a few flat-kernel mean-shift iterations: members = samples within the radii of the cluster
    pose, pose = their mean (circular mean for yaw). Multi-modal samples thus give one mode's pose,
    never the midpoint. Non-finite samples are never members; all non-finite raises ValueError.
    weights (S,) > 0: each sample counts, and weighs in the means, this much (None: 1 each).
    """
    s = np.asarray(samples, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3 or len(s) == 0:
        raise ValueError(f"cluster_pose expects samples (S, 3), got shape {s.shape}")
    w = np.ones(len(s)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(len(s))
    finite = np.all(np.isfinite(s), axis=1)
    if not finite.any():
        raise ValueError("all pose samples are non-finite (NaN/inf): the model or its input is broken")
    dxy = np.linalg.norm(s[:, None, :2] - s[None, :, :2], axis=-1)
    dyaw = np.abs(_wrap(s[:, None, 2] - s[None, :, 2]))
    nb = (dxy <= r_xy) & (dyaw <= r_yaw) & finite[None, :] & finite[:, None]
    counts = nb @ w
    spread = np.where(nb, dxy / r_xy + dyaw / r_yaw, 0.0).sum(1)
    cand = np.flatnonzero(counts == counts.max())
    seed = cand[np.argmin(spread[cand])]
    members = nb[seed]
    pose = mean_pose(s[members], w[members])
    for _ in range(iterations):
        m = finite & (np.linalg.norm(s[:, :2] - pose[:2], axis=1) <= r_xy) & \
            (np.abs(_wrap(s[:, 2] - pose[2])) <= r_yaw)
        if not m.any() or np.array_equal(m, members):
            break
        members, pose = m, mean_pose(s[m], w[m])
    return pose, members


def mean_pose(s: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Weighted mean pose of poses (N, 3): mean x, y and the circular mean yaw."""
    w = np.ones(len(s)) if w is None else w
    yaw = np.arctan2(np.sin(s[:, 2]) @ w, np.cos(s[:, 2]) @ w)
    return np.array([s[:, 0] @ w / w.sum(), s[:, 1] @ w / w.sum(), yaw])
