"""Localisation metrics (paper Sec. IV, REFERENCE §6): errors, success, covariance calibration.

Errors are measured on the newest frame of each past-only tuple (frames i-2s, i-s, i):

- e_t: 2-D Euclidean position error in metres, ||(x, y)_pred - (x, y)_gt||.
- e_y: absolute yaw error on the circle, degrees in [0, 180].
- SR: share of frames with e_t < 2 m **and** e_y < 5 deg (the paper's success rate).
- Covariance calibration: share of frames whose (x, y) error lies inside the predicted 95 % ellipse of
  the (x, y) block of the estimate's covariance, i.e. d^2 = e^T S^-1 e <= chi2_2(0.95) = -2 ln 0.05.
  A calibrated estimator scores 95 %.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..geometry import angle_diff

__all__ = [
    "SR_POSITION_M",
    "SR_YAW_DEG",
    "Summary",
    "pose_errors",
    "success_mask",
    "inside_ellipse",
    "inside_yaw_interval",
    "calibration_curve",
    "summarise",
]

SR_POSITION_M = 2.0
SR_YAW_DEG = 5.0


@dataclass(frozen=True)
class Summary:
    """Metrics of one sequence (or of all frames pooled). Errors in metres / degrees, rates in percent."""

    frames: int
    mean_t: float
    median_t: float
    mean_y: float
    median_y: float
    sr: float
    calib95: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def _as_poses(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of (x, y, yaw) poses, got shape {a.shape}")
    return a


def pose_errors(pred, gt) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame errors of planar poses.

    pred, gt: (N, 3) arrays of (x [m], y [m], yaw [rad]) in the map frame.
    Returns (e_t (N,) metres, e_y_deg (N,) degrees in [0, 180]); yaw measured on the circle.
    """
    pred = _as_poses(pred, "pose_errors(pred)")
    gt = _as_poses(gt, "pose_errors(gt)")
    if pred.shape != gt.shape:
        raise ValueError(f"pose_errors: pred {pred.shape} and gt {gt.shape} must have the same shape")
    e_t = np.hypot(pred[:, 0] - gt[:, 0], pred[:, 1] - gt[:, 1])
    e_y = np.degrees(np.abs(angle_diff(pred[:, 2], gt[:, 2])))
    return e_t, np.minimum(e_y, 180.0)


def success_mask(
    e_t, e_y_deg, *, t_thresh: float = SR_POSITION_M, y_thresh: float = SR_YAW_DEG
) -> np.ndarray:
    """Boolean (N,) mask of successful frames: e_t < t_thresh (m) and e_y < y_thresh (deg)."""
    return (np.asarray(e_t) < t_thresh) & (np.asarray(e_y_deg) < y_thresh)


def inside_ellipse(pred, gt, cov, level: float = 0.95) -> np.ndarray:
    """Whether each frame's (x, y) error lies inside the predicted `level` confidence ellipse.

    pred, gt: (N, 3) poses; cov: (N, 3, 3) covariance of (x, y, yaw) or (N, 2, 2) of (x, y), m^2.
    Uses the (x, y) block S: inside iff e^T S^-1 e <= -2 ln(1 - level) (chi-square, 2 d.o.f.).
    A singular or non-finite S counts as outside unless the error is exactly zero.
    """
    pred = _as_poses(pred, "inside_ellipse(pred)")
    gt = _as_poses(gt, "inside_ellipse(gt)")
    cov = np.asarray(cov, dtype=np.float64)
    if cov.ndim != 3 or cov.shape[0] != len(pred) or cov.shape[1:] not in ((3, 3), (2, 2)):
        raise ValueError(
            f"inside_ellipse: cov must be (N, 3, 3) or (N, 2, 2) with N={len(pred)}, got {cov.shape}"
        )
    if not 0.0 < level < 1.0:
        raise ValueError(f"inside_ellipse: level must be in (0, 1), got {level}")
    return _mahalanobis2(pred, gt, cov) <= -2.0 * math.log(1.0 - level)


def inside_yaw_interval(pred, gt, cov, level: float = 0.95) -> np.ndarray:
    """Whether each frame's yaw error lies inside the predicted ``level`` interval of the yaw variance
    ``cov[:, 2, 2]`` (rad², (N, 3, 3) covariance of (x, y, yaw)): e² / var <= the chi-square quantile
    with 1 d.o.f. (1.96² at 95 %), the error measured on the circle."""
    from scipy.stats import chi2

    pred = _as_poses(pred, "inside_yaw_interval(pred)")
    gt = _as_poses(gt, "inside_yaw_interval(gt)")
    cov = np.asarray(cov, dtype=np.float64)
    if cov.ndim != 3 or cov.shape != (len(pred), 3, 3):
        raise ValueError(f"inside_yaw_interval: cov must be (N, 3, 3) with N={len(pred)}, got {cov.shape}")
    e = np.asarray(angle_diff(pred[:, 2], gt[:, 2]), dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return e ** 2 / cov[:, 2, 2] <= chi2.ppf(level, 1)


def _mahalanobis2(pred: np.ndarray, gt: np.ndarray, cov: np.ndarray) -> np.ndarray:
    e = pred[:, :2] - gt[:, :2]
    S = cov[:, :2, :2]
    a, b, d = S[:, 0, 0], 0.5 * (S[:, 0, 1] + S[:, 1, 0]), S[:, 1, 1]
    det = a * d - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        m2 = (d * e[:, 0] ** 2 - 2.0 * b * e[:, 0] * e[:, 1] + a * e[:, 1] ** 2) / det
    bad = ~np.isfinite(m2) | (det <= 0)
    zero = np.all(e == 0.0, axis=1)
    return np.where(bad, np.where(zero, 0.0, np.inf), m2)


def calibration_curve(pred, gt, cov, levels=None) -> tuple[np.ndarray, np.ndarray]:
    """Observed share of frames inside the predicted ellipse for each nominal level.

    Returns (levels (L,), observed (L,)) both in [0, 1]; a calibrated estimator lies on the diagonal.
    """
    levels = np.linspace(0.05, 0.99, 48) if levels is None else np.asarray(levels, dtype=np.float64)
    m2 = _mahalanobis2(_as_poses(pred, "pred"), _as_poses(gt, "gt"), np.asarray(cov, dtype=np.float64))
    thresholds = -2.0 * np.log(1.0 - levels)
    return levels, (m2[None, :] <= thresholds[:, None]).mean(axis=1)


def summarise(
    e_t, e_y_deg, *, inside95=None, t_thresh: float = SR_POSITION_M, y_thresh: float = SR_YAW_DEG
) -> Summary:
    """Mean/median e_t (m), mean/median e_y (deg), SR (%) and, if given, calibration (% inside 95 %).

    e_t, e_y_deg: (N,) errors from `pose_errors`; inside95: optional (N,) bool from `inside_ellipse`.
    """
    e_t = np.asarray(e_t, dtype=np.float64)
    e_y = np.asarray(e_y_deg, dtype=np.float64)
    if e_t.shape != e_y.shape or e_t.ndim != 1:
        raise ValueError(f"summarise: e_t {e_t.shape} and e_y {e_y.shape} must be equal 1-D shapes")
    if len(e_t) == 0:
        raise ValueError("summarise: no frames to summarise (empty error arrays)")
    calib = None if inside95 is None else 100.0 * float(np.mean(np.asarray(inside95, dtype=bool)))
    return Summary(
        frames=int(len(e_t)),
        mean_t=float(e_t.mean()),
        median_t=float(np.median(e_t)),
        mean_y=float(e_y.mean()),
        median_y=float(np.median(e_y)),
        sr=100.0 * float(success_mask(e_t, e_y, t_thresh=t_thresh, y_thresh=y_thresh).mean()),
        calib95=calib,
    )
