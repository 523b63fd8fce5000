"""Map verification measured on bags: tracking mode and global mode, side by side with the model alone.

Runs the one ``Localizer`` (the node's path, scan by scan) with a map over bags with ground truth and
prints, per bag and over all of them: SR (2 m / 5 deg), median e_t / e_y, the share verified, the
share of verified poses that are right, the frames inside their 95 % (x, y) ellipse and yaw
interval, and the time per scan of each stage (median / p95, ms). ``--global-every N`` localises
every N-th tuple on its own (tracking off, the model's pose alone in the next column); ``--fit``
fits the registration covariance scales ([xy, yaw]) so that 95 % of the errors lie inside the 95 %
region, to be used as ``registration_covariance_scale`` (fit them on drives never reported).
Per-frame rows go to ``--csv``. From the repository root::

    python -m tools.map_eval data/synth/test_0? --mode tracking --csv out/tracking.csv
    python -m tools.map_eval data/synth_val/test_* --mode global --global-every 5 --fit
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from bevdiffloc_core.evaluate import inside_ellipse, inside_yaw_interval

__all__ = ["main", "run_bag", "summary", "fit_scales", "plot_bag"]

CHI2_2D_95, CHI2_1D_95 = 5.991464547, 3.841458821


def run_bag(localizer, bag, global_every: int = 0, progress: bool = True) -> list[dict]:
    """Per-frame rows of one bag (posed scans with ground truth); ``global_every`` > 0: every N-th tuple
    on its own (the others are only encoded into the tuple buffer)."""
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.geometry import angle_diff
    from bevdiffloc_core.localizer import READY
    from bevdiffloc_core.progress import progress as progress_bar

    rows = []
    localizer.reset()
    with BagReader(bag) as reader:
        bar = progress_bar(reader, total=len(reader), desc=Path(bag).name, unit="scan", disable=not progress)
        for k, frame in enumerate(bar):
            if global_every and k % global_every:  # only into the tuple buffer
                # its frame code, neighbours included, as the node keeps it
                if localizer.check(frame) is None:
                    localizer.add(frame, localizer.encode_batch([np.asarray(frame.points, np.float32)])[0])
                continue
            if global_every:
                out = localizer.prepare(frame)
                if out.kind != READY:
                    continue
                res = localizer.finish(out)
            else:
                res = localizer.feed(frame)
            if not res.ok or res.gt is None:
                continue
            e = res.pose - res.gt
            e[2] = float(angle_diff(res.pose[2], res.gt[2]))
            m = res.model_pose
            row = {"bag": Path(bag).name, "index": res.index, "x": res.pose[0], "y": res.pose[1],
                   "yaw": res.pose[2], "gt_x": res.gt[0], "gt_y": res.gt[1], "gt_yaw": res.gt[2],
                   "e_x": e[0], "e_y": e[1], "e_yaw": e[2],
                   "cov_xx": res.cov3[0, 0], "cov_xy": res.cov3[0, 1], "cov_yy": res.cov3[1, 1],
                   "cov_yawyaw": res.cov3[2, 2], "verified": bool(res.verified), "ratio": res.inlier_ratio,
                   "mode": res.mode,
                   "model_e_t": np.nan if m is None else float(np.hypot(*(m[:2] - res.gt[:2]))),
                   "model_e_yaw": np.nan if m is None else float(angle_diff(m[2], res.gt[2])),
                   "ms": 1e3 * sum(v for k2, v in res.timings.items() if k2 != "check")}
            rows.append(row)
    return rows


def _cols(rows, *names):
    return [np.array([r[n] for r in rows], dtype=float) for n in names]


def _d2(rows) -> tuple[np.ndarray, np.ndarray]:
    ex, ey, eyaw, a, b, d, vyaw = _cols(rows, "e_x", "e_y", "e_yaw", "cov_xx", "cov_xy", "cov_yy",
                                        "cov_yawyaw")
    det = a * d - b * b
    return (d * ex ** 2 - 2 * b * ex * ey + a * ey ** 2) / det, eyaw ** 2 / vyaw


def plot_bag(rows, path: Path, title: str) -> Path:
    """Trajectory figure of one bag's rows (``evaluate.plot_trajectory`` with the verified marking)."""
    from bevdiffloc_core.evaluate import plot_trajectory, pose_errors

    pred = np.stack(_cols(rows, "x", "y", "yaw"), 1)
    gt = np.stack(_cols(rows, "gt_x", "gt_y", "gt_yaw"), 1)
    e_t, e_y = pose_errors(pred, gt)
    path.parent.mkdir(parents=True, exist_ok=True)
    return plot_trajectory(path, gt, pred, e_t, e_y, mode="success", title=title,
                           verified=np.array([r["verified"] for r in rows]))


def fit_scales(rows) -> tuple[float, float]:
    """Factors [xy, yaw] that put 95 % of the verified frames' errors inside the 95 % region."""
    ver = [r for r in rows if r["verified"]]
    d2, y2 = _d2(ver)
    return float(np.percentile(d2, 95) / CHI2_2D_95), float(np.percentile(y2, 95) / CHI2_1D_95)


def summary(rows) -> dict:
    """SR, medians, verification, ellipse coverage and time of a set of rows."""
    ex, ey, eyaw, ms, mt, my = _cols(rows, "e_x", "e_y", "e_yaw", "ms", "model_e_t", "model_e_yaw")
    e_t, e_y = np.hypot(ex, ey), np.degrees(np.abs(eyaw))
    ok = (e_t < 2.0) & (e_y < 5.0)
    ver = np.array([r["verified"] for r in rows])
    pred = np.stack(_cols(rows, "x", "y", "yaw"), 1)
    gt = np.stack(_cols(rows, "gt_x", "gt_y", "gt_yaw"), 1)
    cov = np.zeros((len(rows), 3, 3))
    a, b, d, vyaw = _cols(rows, "cov_xx", "cov_xy", "cov_yy", "cov_yawyaw")
    cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 0], cov[:, 1, 1], cov[:, 2, 2] = a, b, b, d, vyaw
    model = np.isfinite(mt)
    mok = (mt[model] < 2.0) & (np.degrees(np.abs(my[model])) < 5.0)
    return {"frames": len(rows), "sr": 100 * ok.mean(), "median_t": float(np.median(e_t)),
            "median_y": float(np.median(e_y)), "verified": 100 * ver.mean(),
            "right_verified": 100 * ok[ver].mean() if ver.any() else float("nan"),
            "wrong_verified": int((ver & ~ok).sum()),
            "inside_xy": 100 * float(np.mean(inside_ellipse(pred, gt, cov))),
            "inside_yaw": 100 * float(np.mean(inside_yaw_interval(pred, gt, cov))),
            "model_sr": 100 * mok.mean() if model.any() else float("nan"),
            "tracking": 100 * float(np.mean([r["mode"] == "tracking" for r in rows])),
            "ms_p50": float(np.median(ms)), "ms_p95": float(np.percentile(ms, 95))}


HEADER = ("| bag | frames | SR | median e_t | median e_y | verified | right when verified | wrong verified "
          "| inside 95 % xy / yaw | tracking | model alone SR | ms p50 / p95 |\n"
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")


def table_row(name: str, s: dict) -> str:
    return (f"| {name} | {s['frames']} | {s['sr']:.1f} % | {s['median_t']:.3f} m | {s['median_y']:.2f}° | "
            f"{s['verified']:.1f} % | {s['right_verified']:.2f} % | {s['wrong_verified']} | "
            f"{s['inside_xy']:.1f} / {s['inside_yaw']:.1f} % | {s['tracking']:.1f} % | "
            f"{s['model_sr']:.1f} % | "
            f"{s['ms_p50']:.0f} / {s['ms_p95']:.0f} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="map_eval", description=__doc__.split("\n")[0])
    p.add_argument("bags", nargs="+", type=Path)
    p.add_argument("--mode", choices=("tracking", "global"), default="tracking")
    p.add_argument("--global-every", type=int, default=1, help="global mode: every N-th tuple (default 1)")
    p.add_argument("--map", default="", help="map file ('' = the checkpoint's)")
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="a localizer parameter, e.g. --set max_hypotheses=12 (repeatable)")
    p.add_argument("--fit", action="store_true", help="fit registration_covariance_scale on these bags")
    p.add_argument("--csv", type=Path, default=None, help="per-frame rows")
    p.add_argument("--plot", type=Path, default=None,
                   help="folder for one trajectory figure per bag (verified poses filled, unverified hollow)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    import yaml

    from bevdiffloc_core.localizer import load_localizer
    from bevdiffloc_core.params import LocalizerParams

    changes = {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in args.set)}
    params = LocalizerParams(checkpoint=args.checkpoint, map=args.map, tracking=args.mode == "tracking",
                             pipelined=False, threads=1, **changes)
    params.validate()
    loc = load_localizer(params)
    if loc.verifier is None:
        print("map_eval: no map (map: none, or the checkpoint has none)", file=sys.stderr)
        return 2
    every = args.global_every if args.mode == "global" else 0
    rows = []
    print(f"mode {args.mode}" + (f", every {every}-th tuple on its own" if every else "") + f"; map "
          f"{loc.verifier.matcher.map.path}; "
          f"{', '.join(f'{k}={v}' for k, v in changes.items()) or 'defaults'}")
    print(HEADER)
    for bag in args.bags:
        part = run_bag(loc, bag, every, progress=not args.no_progress)
        rows += part
        print(table_row(Path(bag).name, summary(part)), flush=True)
        if args.plot:
            plot_bag(part, args.plot / f"trajectory_{args.mode}_{Path(bag).name}.png",
                     f"{Path(bag).name}, {args.mode}")
    print(table_row("all", summary(rows)))
    if args.mode == "tracking" and loc.params.model_check_delay > 0:
        print("model alone SR: over the scans the model placed itself (a global step; the model checks "
              "answered later, model_check_delay, are not counted)")
    if args.fit:
        s_xy, s_yaw = fit_scales(rows)
        print(f"fitted registration_covariance_scale (with the current "
              f"[{params.registration_covariance_scale[0]:g}, "
              f"{params.registration_covariance_scale[1]:g}]): multiply by [{s_xy:.4g}, {s_yaw:.4g}]")
    if args.csv:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        with open(args.csv, "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
