"""evaluate: localise test bags with a checkpoint and report the paper's metrics, tables and figures.

For every bag, each scan goes through the same ``Localizer`` as in the node and ``bag_to_poses``
(past-only tuples t - 2s, t - s, t); the newest frame's pose is compared with the ground truth.
The localizer's parameters come from the node's parameter file (``--params-file``, default: the
node's defaults) and the flags of the same names (``--num-samples``, ``--tuple-spacing``,
``--tuple-spacing-frames``...). With a non-zero ``base_to_sensor`` the model's poses and the ground
truth are compared in the base frame (the retrieval baseline stays in the points' frame). Output
directory:

- ``evaluation.md``: Table I/II-shaped markdown (SR, mean e_t / e_y per sequence and overall), the
  detail table (mean and median errors, share inside the predicted 95 % ellipse) and, with
  ``--retrieval-bags``, the nearest-training-frame baseline on the same frames;
- ``frames.csv``: one row per evaluated frame (``frames_retrieval.csv`` for the baseline);
- ``trajectory_success_<seq>.png`` (Fig. 3), ``trajectory_yaw_<seq>.png`` (Fig. 4), ``error_cdf.png``,
  ``calibration.png``; ``summary.json`` with every number.

Example::

    evaluate --params-file config/localizer.yaml --checkpoint runs/small/model.pt \\
        --bags data/synth/test_* --retrieval-bags data/synth/train_* --out docs/results/synth_small
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["main", "build_parser", "evaluate_bags", "retrieval_baseline"]


def build_parser() -> argparse.ArgumentParser:
    from ..param_files import add_param_flags

    p = argparse.ArgumentParser(
        prog="evaluate",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    p.add_argument("--bags", nargs="+", required=True, help="test bags with ground truth")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--batch-size", type=int, default=None,
                   help="tuples per denoiser call (default: BatchOptions' default, 32)")
    p.add_argument("--every", type=int, default=1, help="evaluate every k-th frame (all frames are encoded)")
    p.add_argument(
        "--retrieval-bags",
        nargs="*",
        default=[],
        help="training bags: also run the nearest-training-frame BEV-descriptor baseline",
    )
    p.add_argument("--cache-dir", default="data/cache", help="scan cache of the retrieval database bags")
    p.add_argument("--method-name", default="BEVDiffLoc", help="row name of the model in the tables")
    p.add_argument("--no-progress", action="store_true")
    add_param_flags(p)
    return p


def _seq_name(bag: str, info: dict) -> str:
    return str(info.get("sequence") or Path(bag).name)


def evaluate_bags(localizer, bags, *, options=None, every=1, progress=True, keep_images=False):
    """Localise every bag -> {seq: dict(pred (N,3), gt (N,3), cov (N,3,3), conf, index, stamp[, images])}.

    ``localizer``: a ``localizer.Localizer`` (its parameters decide the tuples, samples, seed and
    ``base_to_sensor``: pred and gt are the base frame's); ``options``: ``batch.BatchOptions``.
    ``cov`` is the model's covariance moved to the base frame (not inflated for flagged poses).
    Frames without a pose, ground truth or a complete tuple are left out (their count is kept).
    """
    from ..bags import BagReader
    from ..batch import localize_frames
    from ..progress import progress as progress_bar

    estimator = localizer.estimator
    out = {}
    for bag in bags:
        with BagReader(bag) as reader:
            name = _seq_name(bag, reader.map_info)
            images: dict[int, np.ndarray] = {}

            def frames(r=reader, imgs=images):
                for k, fr in enumerate(r):
                    if keep_images and k % every == 0 and fr.error is None and len(fr.points):
                        imgs[k] = estimator.bev(fr.points)
                    yield fr

            rows = []
            bar = progress_bar(
                total=len(reader), desc=f"evaluate {name}", unit="scan", disable=not progress, leave=False
            )
            localizer.reset()  # every bag starts with an empty tuple buffer
            for res in localize_frames(localizer, frames(), options):
                bar.update(1)
                if res.ok and res.gt is not None and res.index % every == 0:
                    rows.append(res)
            bar.close()
        if not rows:
            raise ValueError(
                f"bag {bag}: no scan could be evaluated (needs ground truth and complete tuples: check "
                "tuple_spacing / tuple_spacing_frames against the bag's scan rate)"
            )
        rec = {
            "pred": np.stack([r.pose for r in rows]).astype(np.float64),
            "gt": np.stack([r.gt for r in rows]),
            "cov": np.stack([r.cov3 for r in rows]),
            "conf": np.array([r.estimate.confidence for r in rows]),
            "index": np.array([r.index for r in rows]),
            "stamp": np.array([r.stamp_ns for r in rows], dtype=np.int64),
            "skipped": (len(reader) + every - 1) // every - len(rows),
            # with a map: verified or not, the inlier ratio, the mode; the model's own pose (NaN where
            # the model did not run for the scan, e.g. while tracking)
            "verified": (np.array([bool(r.verified) for r in rows]) if localizer.verifier is not None
                         else None),
            "ratio": np.array([r.inlier_ratio for r in rows]),
            "mode": [r.mode for r in rows],
            "model": np.stack([r.model_pose if r.model_pose is not None else np.full(3, np.nan)
                               for r in rows]),
        }
        if keep_images:
            rec["images"] = [images[int(i)] for i in rec["index"]]
        out[name] = rec
    return out


def retrieval_baseline(db_bags, queries: dict, bev, cache_dir, progress=True):
    """Nearest-training-frame poses for each sequence's evaluated frames -> {seq: pred (N, 3)}."""
    from ..geometry import pose2d_of
    from ..progress import progress as progress_bar
    from ..retrieval import RetrievalConfig, RetrievalIndex, polar_descriptor
    from ..train.dataset import load_sequences

    cfg = RetrievalConfig()
    descs, poses = [], []
    for seq in load_sequences(db_bags, bev, cache_dir, progress=progress):
        ids = np.flatnonzero(seq.valid)
        for j in progress_bar(ids, desc=f"retrieval db {seq.name}", unit="scan", disable=not progress,
                              leave=False):
            descs.append(polar_descriptor(bev.image(seq.points(int(j))), cfg))
        poses.append(pose2d_of(seq.poses[ids]))
    index = RetrievalIndex(np.stack(descs), np.concatenate(poses), cfg)
    out = {}
    for name, rec in queries.items():
        q = np.stack([polar_descriptor(img, cfg) for img in rec["images"]])
        out[name] = index.query_batch(q)[0]
    return out


def _map_stats(res: dict) -> dict:
    """Per sequence and overall: share verified, share of verified poses that are right (SR's 2 m / 5 deg),
    share tracked, and the share of frames inside their 95 % (x, y) ellipse and yaw interval."""
    from .. import evaluate as ev

    out, pooled = {}, {k: [] for k in ("ver", "ok", "track", "in_xy", "in_yaw")}
    for name, rec in res.items():
        e_t, e_y = ev.pose_errors(rec["pred"], rec["gt"])
        ok = ev.success_mask(e_t, e_y)
        in_xy = ev.inside_ellipse(rec["pred"], rec["gt"], rec["cov"])
        in_yaw = ev.inside_yaw_interval(rec["pred"], rec["gt"], rec["cov"])
        parts = {"ver": rec["verified"], "ok": ok, "track": np.array([m == "tracking" for m in rec["mode"]]),
                 "in_xy": in_xy, "in_yaw": in_yaw}
        for k, v in parts.items():
            pooled[k].append(v)
        out[name] = _map_row(**parts)
    out["overall"] = _map_row(**{k: np.concatenate(v) for k, v in pooled.items()})
    return out


def _map_row(ver, ok, track, in_xy, in_yaw) -> dict:
    return {"frames": int(len(ok)), "verified": float(100 * ver.mean()),
            "right_when_verified": float(100 * ok[ver].mean()) if ver.any() else float("nan"),
            "wrong_verified": int((ver & ~ok).sum()), "tracking": float(100 * track.mean()),
            "inside95_xy": float(100 * in_xy.mean()), "inside95_yaw": float(100 * in_yaw.mean())}


def _map_section(res: dict, params, verify_ratio: float) -> list[str]:
    rows = _map_stats(res)
    lines = ["## Verification against the map", "",
             f"map {params.map or '(the checkpoint’s)'}, tracking {'on' if params.tracking else 'off'}, "
             f"verified at inlier ratio >= {verify_ratio:g}", "",
             "| sequence | frames | verified | right when verified | wrong verified | tracking "
             "| inside 95 % (x, y) | inside 95 % (yaw) |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['frames']} | {r['verified']:.1f} % | {r['right_when_verified']:.2f} % | "
                     f"{r['wrong_verified']} | {r['tracking']:.1f} % | {r['inside95_xy']:.1f} % | "
                     f"{r['inside95_yaw']:.1f} % |")
    return lines + [""]


def _spacing_text(params) -> str:
    if params.tuple_spacing_frames:
        return f"{params.tuple_spacing_frames} frames"
    return f"{params.tuple_spacing:g} s"


def _frame_rows(name, rec, pred, e_t, e_y, inside):
    from ..evaluate import success_mask

    ok = success_mask(e_t, e_y)
    rows = []
    for k in range(len(pred)):
        row = {
            "sequence": name,
            "index": int(rec["index"][k]),
            "stamp_ns": int(rec["stamp"][k]),
            "gt_x": rec["gt"][k, 0],
            "gt_y": rec["gt"][k, 1],
            "gt_yaw": rec["gt"][k, 2],
            "pred_x": pred[k, 0],
            "pred_y": pred[k, 1],
            "pred_yaw": pred[k, 2],
            "e_t": e_t[k],
            "e_y_deg": e_y[k],
            "success": bool(ok[k]),
        }
        if inside is not None:
            c = rec["cov"][k]
            row.update(
                {
                    "confidence": rec["conf"][k],
                    "cov_xx": c[0, 0],
                    "cov_xy": c[0, 1],
                    "cov_yy": c[1, 1],
                    "cov_yawyaw": c[2, 2],
                    "inside95": bool(inside[k]),
                }
            )
        rows.append(row)
    return rows


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from ..bags import BagError
    from ..checkpoint import CheckpointError

    try:
        return _run(args)
    except (BagError, CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"evaluate: error: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:
    from .. import evaluate as ev
    from ..batch import BatchOptions
    from ..localizer import load_localizer
    from ..param_files import params_from_args
    from ..params import OFFLINE_PARAMS, checkpoint_path

    progress = not args.no_progress
    params = params_from_args(args)
    options = BatchOptions() if args.batch_size is None else BatchOptions(batch_size=args.batch_size)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    localizer = load_localizer(params)
    est = localizer.estimator
    res = evaluate_bags(localizer, args.bags, options=options, every=args.every, progress=progress,
                        keep_images=bool(args.retrieval_bags))
    t_model = time.perf_counter() - t0
    methods = {args.method_name: {}}
    preds = {args.method_name: {n: r["pred"] for n, r in res.items()}}
    with_map = localizer.verifier is not None
    model_name = "the model's pose alone (same run)"
    if with_map and all(np.isfinite(r["model"]).all() for r in res.values()):
        preds[model_name] = {n: r["model"] for n, r in res.items()}  # global mode: the model ran every scan
    if args.retrieval_bags:
        preds["Retrieval (nearest training frame)"] = retrieval_baseline(
            args.retrieval_bags, res, est.config.bev, args.cache_dir, progress
        )
    summary: dict = {
        "checkpoint": str(checkpoint_path(params.checkpoint)),
        "bags": [str(b) for b in args.bags],
        "params": {k: v for k, v in params.to_dict().items() if k in OFFLINE_PARAMS},
        "model_seconds": t_model,
        "methods": {},
    }
    cdf, curves, frame_rows = {}, {}, {}
    for method, per in preds.items():
        methods[method] = {}
        all_t, all_y, all_in = [], [], []
        is_model = method == args.method_name
        frame_rows[method] = []
        for name, rec in res.items():
            pred = per[name]
            e_t, e_y = ev.pose_errors(pred, rec["gt"])
            inside = ev.inside_ellipse(pred, rec["gt"], rec["cov"]) if is_model else None
            methods[method][name] = ev.summarise(e_t, e_y, inside95=inside)
            all_t.append(e_t)
            all_y.append(e_y)
            if inside is not None:
                all_in.append(inside)
            frame_rows[method] += _frame_rows(name, rec, pred, e_t, e_y, inside)
            if is_model:
                ev.plot_trajectory(
                    out / f"trajectory_success_{name}.png",
                    rec["gt"],
                    pred,
                    e_t,
                    e_y,
                    mode="success",
                    title=name,
                )
                ev.plot_trajectory(
                    out / f"trajectory_yaw_{name}.png", rec["gt"], pred, e_t, e_y, mode="yaw", title=name
                )
                cdf[name] = (e_t, e_y)
                curves[name] = ev.calibration_curve(pred, rec["gt"], rec["cov"])
        methods[method]["overall"] = ev.summarise(
            np.concatenate(all_t), np.concatenate(all_y), inside95=np.concatenate(all_in) if all_in else None
        )
        cdf[f"{method} (all)" if not is_model else "all"] = (np.concatenate(all_t), np.concatenate(all_y))
        summary["methods"][method] = {n: s.to_dict() for n, s in methods[method].items()}
    ev.plot_cdf(out / "error_cdf.png", cdf, title="Error CDF on the test sequences")
    ev.plot_calibration(out / "calibration.png", curves, title="Covariance calibration (x, y)")
    ev.write_frame_csv(out / "frames.csv", frame_rows[args.method_name])
    for method, rows in frame_rows.items():
        if method != args.method_name:
            ev.write_frame_csv(out / "frames_retrieval.csv", rows)
    seqs = list(res)
    text = [
        "## Results (paper Table I/II layout: SR and mean e_t / e_y)",
        "",
        ev.markdown_table(methods, seqs),
        "## Median errors",
        "",
        ev.markdown_table(methods, seqs, median=True),
    ]
    for method, per in methods.items():
        text += [f"## {method}: all metrics", "", ev.detail_table(per)]
    if with_map:
        text += _map_section(res, params, localizer.verifier.config.accept_ratio)
        summary["map"] = _map_stats(res)
    skipped = {n: int(r["skipped"]) for n, r in res.items()}
    text.append(
        f"Evaluated frames: {', '.join(f'{n} {methods[args.method_name][n].frames}' for n in seqs)}; "
        f"left out (no complete tuple / ground truth, or --every): {skipped}. "
        f"{params.num_samples} samples, {params.steps} DDIM steps, tuple spacing "
        f"{_spacing_text(params)}, {params.precision}.\n"
    )
    (out / "evaluation.md").write_text("\n".join(text), encoding="utf-8")
    (out / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    sys.exit(main())
