"""Figures of an evaluation and a training run (PNG, matplotlib Agg): trajectories (paper Figs. 3-4),
error CDFs, covariance calibration, learning curves. Positions in metres, map frame."""

from __future__ import annotations

import csv
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .metrics import SR_POSITION_M, SR_YAW_DEG, _as_poses, success_mask

LEGEND_MARKER_SIZE = 30.0  # points^2 of every scatter marker in a trajectory legend

__all__ = ["map_axes", "plot_trajectory", "plot_cdf", "plot_calibration", "plot_learning_curve"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def map_axes(ax, *positions, pad: float = 0.05, min_span_m: float = 20.0, nbins: int = 5) -> None:
    """Frame top-down map axes around ``positions``: square limits, equal aspect, readable ticks.

    positions: arrays (N, >=2) of map-frame (x, y, ...) in metres (empty ones and non-finite rows
    ignored). The limits are a square centred on the positions' bounding box, its side the longer
    extent (at least ``min_span_m``) plus ``pad`` of it on each side, so a straight drive is drawn
    as a line across a square plot rather than a sliver. Ticks: at most ``nbins`` + 1 per axis,
    plain numbers without an offset (UTM eastings stay readable), x labels turned 30 degrees when
    they are longer than 5 characters so they cannot overlap.
    """
    from matplotlib.ticker import MaxNLocator

    rows = [np.asarray(p, dtype=np.float64).reshape(len(p), -1)[:, :2] for p in positions if len(p)]
    xy = np.concatenate(rows) if rows else np.zeros((0, 2))
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) == 0:
        return
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    centre = (lo + hi) / 2
    half = max(float((hi - lo).max()), float(min_span_m)) * (0.5 + pad)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal", adjustable="box")
    ax.xaxis.set_major_locator(MaxNLocator(nbins=nbins))
    ax.yaxis.set_major_locator(MaxNLocator(nbins=nbins))
    ax.ticklabel_format(axis="both", style="plain", useOffset=False)
    if max(len(f"{abs(v):.0f}") for v in (*ax.get_xlim(), *ax.get_ylim())) > 5:
        ax.tick_params(axis="x", labelrotation=30)


def draw_map_points(ax, points, most: int = 400_000, size: float = 0.05) -> None:
    """The map's points (N, >= 2) under a top-down plot, grey, rasterised: those above the ground (more
    than 1 m under the median height is dropped) and, when the axes' limits are set, inside them, thinned
    by an even stride to at most ``most``; the limits are kept."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.shape[1] > 2:
        pts = pts[pts[:, 2] - np.median(pts[:, 2]) > -1.0]
    limits = None if ax.get_autoscale_on() else (ax.get_xlim(), ax.get_ylim())
    if limits is not None:
        (x0, x1), (y0, y1) = limits
        pts = pts[(pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)]
    pts = pts[::max(1, -(-len(pts) // most))]
    ax.scatter(pts[:, 0], pts[:, 1], s=size, c="0.7", lw=0, rasterized=True, label="map points", zorder=0)
    if limits is not None:
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])


def plot_trajectory(
    path, gt, pred, e_t, e_y_deg, *, mode: str = "success", title: str = "", yaw_range_deg: float = 5.0,
    verified=None, map_points=None,
) -> Path:
    """Save a top-down trajectory figure as PNG.

    mode="success" (paper Fig. 3): predicted positions of successful frames red, failed ones black,
    ground truth as a grey line. mode="yaw" (Fig. 4): predicted positions coloured by e_y on a heat map
    clipped to [0, yaw_range_deg]. ``verified`` (N,) bool (with mode="success"): poses the map verified
    are drawn as filled dots (red right, black wrong), unverified ones as hollow orange circles, so the
    two kinds stand apart at a glance. The star marks the first frame. gt, pred: (N, 3) map-frame poses.
    ``map_points`` (M, 3): the point map, drawn under the trajectory in grey (:func:`draw_map_points`).
    Axes framed by :func:`map_axes` around both; the legend sits below the axes, off the data, with
    every marker drawn at one size.
    """
    if mode not in ("success", "yaw"):
        raise ValueError(f"plot_trajectory: mode must be 'success' or 'yaw', got {mode!r}")
    gt = _as_poses(gt, "plot_trajectory(gt)")
    pred = _as_poses(pred, "plot_trajectory(pred)")
    e_t = np.asarray(e_t)
    e_y = np.asarray(e_y_deg)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 6.0), dpi=110)
    if map_points is not None:
        map_axes(ax, gt, pred)
        ax.set_autoscale_on(False)
        draw_map_points(ax, map_points, size=0.6)
    ax.plot(gt[:, 0], gt[:, 1], color="0.75" if map_points is None else "0.45", lw=2.0, label="ground truth",
            zorder=1)
    if mode == "success" and verified is not None:
        ok = success_mask(e_t, e_y)
        v = np.asarray(verified, dtype=bool)
        if v.shape != ok.shape:
            raise ValueError(f"plot_trajectory: verified must be ({len(ok)},), got {v.shape}")
        ax.scatter(pred[v & ok, 0], pred[v & ok, 1], s=5, c="red",
                   label=f"verified, success ({(v & ok).sum()})", zorder=3)
        ax.scatter(pred[v & ~ok, 0], pred[v & ~ok, 1], s=12, c="black", marker="x",
                   label=f"verified, failed ({(v & ~ok).sum()})", zorder=4)
        ax.scatter(pred[~v, 0], pred[~v, 1], s=14, facecolors="none", edgecolors="darkorange", linewidths=0.8,
                   label=f"unverified ({(~v).sum()}, {(~v & ok).sum()} of them right)", zorder=2)
        caption = f"SR {100.0 * ok.mean():.1f} %, verified {100.0 * v.mean():.1f} %"
    elif mode == "success":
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
    ax.scatter(gt[:1, 0], gt[:1, 1], marker="*", s=90, c="gold", edgecolors="k", linewidths=0.6, zorder=4,
               label="start")
    map_axes(ax, gt, pred)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{title}  {caption}".strip())
    legend = ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2 if verified is not None else 4,
                       fontsize=8, frameon=False)
    for handle in legend.legend_handles:
        if hasattr(handle, "set_sizes"):  # scatter handles: one readable size, the star included
            handle.set_sizes([LEGEND_MARKER_SIZE])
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
