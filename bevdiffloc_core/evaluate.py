"""Localisation metrics, tables and figures (paper Sec. IV, REFERENCE §6).

Errors are measured on the newest frame of each past-only tuple (frames i-2s, i-s, i):

- e_t: 2-D Euclidean position error in metres, ||(x, y)_pred - (x, y)_gt||.
- e_y: absolute yaw error on the circle, degrees in [0, 180].
- SR: share of frames with e_t < 2 m **and** e_y < 5 deg (the paper's success rate).
- Covariance calibration: share of frames whose (x, y) error lies inside the predicted 95 % ellipse of
  the (x, y) block of the estimate's covariance, i.e. d^2 = e^T S^-1 e <= chi2_2(0.95) = -2 ln 0.05.
  A calibrated estimator scores 95 %.

Shared by the `evaluate` executable, `bag_to_poses` and the live demo.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .geometry import angle_diff

__all__ = [
    "SR_POSITION_M",
    "SR_YAW_DEG",
    "Summary",
    "pose_errors",
    "success_mask",
    "inside_ellipse",
    "calibration_curve",
    "summarise",
    "markdown_table",
    "detail_table",
    "FRAME_CSV_FIELDS",
    "write_frame_csv",
    "read_frame_csv",
    "plot_trajectory",
    "plot_cdf",
    "plot_calibration",
    "plot_learning_curve",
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


def markdown_table(
    results: Mapping[str, Mapping[str, Summary]],
    sequences: Sequence[str] | None = None,
    *,
    overall: bool = True,
    median: bool = False,
) -> str:
    """Markdown table shaped like the paper's Tables I-II.

    results: method name -> (sequence name -> Summary); an entry "overall" (if present) is the pooled one.
    One row per method; for each sequence two columns: SR (%) and e_t (m) / e_y (deg) (means, or
    medians with median=True). The best SR and the lowest errors of each column are in bold.
    """
    if not results:
        raise ValueError("markdown_table: no results given")
    if sequences is None:
        first = next(iter(results.values()))
        sequences = [s for s in first if s != "overall"]
    cols = list(sequences) + (["overall"] if overall else [])
    for method, per_seq in results.items():
        missing = [c for c in cols if c not in per_seq]
        if missing:
            raise ValueError(f"markdown_table: method {method!r} has no result for {missing}")
    key_t, key_y = ("median_t", "median_y") if median else ("mean_t", "mean_y")
    best = {}
    for c in cols:
        best[c] = (
            max(r[c].sr for r in results.values()),
            min(getattr(r[c], key_t) for r in results.values()),
            min(getattr(r[c], key_y) for r in results.values()),
        )

    def bold(text: str, flag: bool) -> str:
        return f"**{text}**" if flag and len(results) > 1 else text

    stat = "median" if median else "mean"
    head = "| Method | " + " | ".join(f"{c} SR (%) | {c} e_t (m) / e_y (°)" for c in cols) + " |"
    rule = "|---|" + "---:|---:|" * len(cols)
    lines = [f"<!-- {stat} errors; SR at {SR_POSITION_M:g} m and {SR_YAW_DEG:g}° -->", head, rule]
    for method, per_seq in results.items():
        cells = []
        for c in cols:
            s = per_seq[c]
            b_sr, b_t, b_y = best[c]
            t, y = getattr(s, key_t), getattr(s, key_y)
            cells.append(bold(f"{s.sr:.1f}", s.sr == b_sr))
            cells.append(f"{bold(f'{t:.2f}', t == b_t)} / {bold(f'{y:.2f}', y == b_y)}")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def detail_table(per_seq: Mapping[str, Summary]) -> str:
    """Markdown table of every metric for one method: rows = sequences (and overall)."""
    lines = [
        "| Sequence | frames | SR (%) | mean e_t (m) | median e_t (m) | mean e_y (°) | median e_y (°) "
        "| inside 95 % ellipse (%) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, s in per_seq.items():
        calib = "–" if s.calib95 is None else f"{s.calib95:.1f}"
        lines.append(
            f"| {name} | {s.frames} | {s.sr:.1f} | {s.mean_t:.3f} | {s.median_t:.3f} | "
            f"{s.mean_y:.3f} | {s.median_y:.3f} | {calib} |"
        )
    return "\n".join(lines) + "\n"


FRAME_CSV_FIELDS = (
    "sequence",
    "index",
    "stamp_ns",
    "gt_x",
    "gt_y",
    "gt_yaw",
    "pred_x",
    "pred_y",
    "pred_yaw",
    "e_t",
    "e_y_deg",
    "success",
    "confidence",
    "cov_xx",
    "cov_xy",
    "cov_yy",
    "cov_yawyaw",
    "inside95",
)


def write_frame_csv(path, rows: Sequence[Mapping]) -> Path:
    """Write per-frame records (dicts with the keys of FRAME_CSV_FIELDS; missing keys left empty)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FRAME_CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k, "")) for k in FRAME_CSV_FIELDS})
    return path


def _fmt(v):
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.6g}"
    return v


def read_frame_csv(path) -> list[dict]:
    """Read a per-frame CSV written by `write_frame_csv` (numbers parsed; sequence kept as text)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"per-frame CSV {path} not found; write it with `evaluate --out DIR`")
    out = []
    with path.open() as f:
        for r in csv.DictReader(f):
            rec = {}
            for k, v in r.items():
                if k == "sequence" or v == "":
                    rec[k] = v
                elif k in ("index", "stamp_ns", "success", "inside95"):
                    rec[k] = int(v)
                else:
                    rec[k] = float(v)
            out.append(rec)
    return out


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectory(
    path, gt, pred, e_t, e_y_deg, *, mode: str = "success", title: str = "", yaw_range_deg: float = 5.0
) -> Path:
    """Save a top-down trajectory figure as PNG.

    mode="success" (paper Fig. 3): predicted positions of successful frames red, failed ones black,
    ground truth as a grey line. mode="yaw" (Fig. 4): predicted positions coloured by e_y on a heat map
    clipped to [0, yaw_range_deg]. The star marks the first frame. gt, pred: (N, 3) map-frame poses.
    """
    if mode not in ("success", "yaw"):
        raise ValueError(f"plot_trajectory: mode must be 'success' or 'yaw', got {mode!r}")
    gt = _as_poses(gt, "plot_trajectory(gt)")
    pred = _as_poses(pred, "plot_trajectory(pred)")
    e_t = np.asarray(e_t)
    e_y = np.asarray(e_y_deg)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 6.0), dpi=110)
    ax.plot(gt[:, 0], gt[:, 1], color="0.75", lw=2.0, label="ground truth", zorder=1)
    if mode == "success":
        ok = success_mask(e_t, e_y)
        ax.scatter(pred[~ok, 0], pred[~ok, 1], s=5, c="black", label=f"failed ({(~ok).sum()})", zorder=2)
        ax.scatter(pred[ok, 0], pred[ok, 1], s=5, c="red", label=f"success ({ok.sum()})", zorder=3)
        caption = f"SR {100.0 * ok.mean():.1f} %"
    else:
        sc = ax.scatter(
            pred[:, 0],
            pred[:, 1],
            s=5,
            c=np.clip(e_y, 0, yaw_range_deg),
            cmap="jet",
            vmin=0.0,
            vmax=yaw_range_deg,
            zorder=2,
        )
        fig.colorbar(sc, ax=ax, label="yaw error (°)", shrink=0.8)
        caption = f"e_t {e_t.mean():.2f} m / e_y {e_y.mean():.2f}°"
    ax.scatter(gt[:1, 0], gt[:1, 1], marker="*", s=220, c="gold", edgecolors="k", zorder=4, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{title}  {caption}".strip())
    ax.legend(loc="best", fontsize=8, markerscale=2)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_cdf(
    path,
    errors: Mapping[str, tuple[np.ndarray, np.ndarray]],
    *,
    title: str = "",
    t_max: float | None = None,
    y_max: float | None = None,
) -> Path:
    """Save the cumulative distribution of e_t (left) and e_y (right) for each named method/sequence.

    errors: name -> (e_t (N,) m, e_y (N,) deg). Vertical dashed lines mark the SR thresholds.
    """
    if not errors:
        raise ValueError("plot_cdf: no error series given")
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    for name, (e_t, e_y) in errors.items():
        for ax, e in zip(axes, (e_t, e_y), strict=True):
            e = np.sort(np.asarray(e, dtype=np.float64))
            ax.plot(e, np.arange(1, len(e) + 1) / len(e) * 100.0, label=name)
    for ax, thr, unit, lim in ((axes[0], SR_POSITION_M, "m", t_max), (axes[1], SR_YAW_DEG, "°", y_max)):
        ax.axvline(thr, ls="--", c="0.4", lw=1)
        ax.set_xscale("symlog", linthresh=thr)
        if lim is not None:
            ax.set_xlim(0, lim)
        ax.set_ylim(0, 100)
        ax.set_ylabel("frames (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
        ax.set_xlabel(f"{'position' if unit == 'm' else 'yaw'} error ({unit})")
    fig.suptitle(title or "Error CDF")
    return _save(fig, path)


def plot_calibration(path, curves: Mapping[str, tuple[np.ndarray, np.ndarray]], *, title: str = "") -> Path:
    """Save a reliability diagram: observed share inside the predicted ellipse vs the nominal level.

    curves: name -> (levels (L,), observed (L,)) from `calibration_curve`.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 5), dpi=110)
    ax.plot([0, 100], [0, 100], ls="--", c="0.5", label="ideal")
    for name, (lv, obs) in curves.items():
        ax.plot(100 * np.asarray(lv), 100 * np.asarray(obs), label=name)
    ax.axvline(95, ls=":", c="0.6")
    ax.set_xlabel("nominal level of the (x, y) ellipse (%)")
    ax.set_ylabel("frames inside (%)")
    ax.set_xlim(0, 100)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "Covariance calibration")
    return _save(fig, path)


def plot_learning_curve(log_csv, path, *, title: str = "") -> Path:
    """Save the training curve of a ``train_log.csv``: loss (and validation loss) per epoch, and the
    validation SR / mean e_t where the log has them (x axis: optimiser steps)."""
    log_csv = Path(log_csv)
    if not log_csv.is_file():
        raise FileNotFoundError(f"training log {log_csv} not found (written by `train` in its out_dir)")
    with log_csv.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"training log {log_csv} has no epochs yet")

    def col(name):
        return np.array([float(r[name]) if r.get(name) not in (None, "") else np.nan for r in rows])

    step = col("global_step")
    plt = _pyplot()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    a1.plot(step, col("loss"), "o-", ms=3, label="training loss")
    v = col("val_loss")
    if np.isfinite(v).any():
        ok = np.isfinite(v)
        a1.plot(step[ok], v[ok], "s--", ms=4, label="validation loss")
    a1.set_xlabel("step")
    a1.set_ylabel("loss")
    a1.grid(alpha=0.3)
    a1.legend(fontsize=8)
    sr, et = col("val_sr"), col("val_mean_t")
    ok = np.isfinite(sr)
    if ok.any():
        a2.plot(step[ok], sr[ok], "o-", c="tab:green", label="validation SR (%)")
        a2.set_ylabel("SR (%)")
        a2.set_ylim(0, 100)
        b = a2.twinx()
        b.plot(step[ok], et[ok], "s--", c="tab:red", label="validation mean e_t (m)")
        b.set_yscale("log")
        b.set_ylabel("mean e_t (m)")
        a2.legend(loc="upper left", fontsize=8)
        b.legend(loc="upper right", fontsize=8)
    else:
        a2.text(0.5, 0.5, "no validation yet", ha="center", va="center", transform=a2.transAxes)
    a2.set_xlabel("step")
    a2.grid(alpha=0.3)
    fig.suptitle(title or "Learning curve")
    return _save(fig, path)


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path
