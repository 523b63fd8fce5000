"""The model alone (no map) on whole drives: the database lookup against the denoiser on top of it,
DDIM steps x samples, accuracy and time per scan.

Every scan with ground truth is coded once (``Estimator.code_batch``: F_P and the scan's nearest
feature-database entries over its exact 90° turns, as the node does); tuples are frames (i - 2s,
i - s, i) by index (``--spacing``, 2 = the node's 0.2 s at 10 Hz). Every pose is the node's: a
``Localizer`` with ``map: none`` and the node's parameters but ``model_pose``, ``steps`` and
``num_samples``, fed the same codes. Then:

* **lookup**: the consensus of each scan's 8 nearest entries (``model_pose: lookup``);
* **denoiser, steps x samples**: the guided diffusion model on the tuples (``model_pose: denoiser``);
* **fused**: the densest mode of the denoiser's samples (2 steps x 8) and the scan's 8 nearest
  entries (``model_pose: fused``, the default: ``Estimator.fuse``);
* **hypotheses**: whether any of the scan's 24 nearest entries over 4 turns is right (2 m / 5°), and
  whether any of the denoiser's 8 samples (10 steps) is right when none of those entries is: what
  the samples add to the map verifier's hypotheses beyond the neighbours.

* **covariance** (``--fit``): the node's parameters ``model_covariance_scale`` and
  ``model_covariance_floor`` fitted to the errors of the fused pose (the default), of the
  denoiser's own (2 steps x 8 samples) and of the lookup, so that the 25, 50 and 75 % regions of the
  predicted covariance hold about those shares of the errors, with the share inside the 95 % region
  the fit gives (fit on validation drives, report on others: ``--covariance SCALE_XY SCALE_YAW
  FLOOR_XY FLOOR_YAW`` scores given values).

Prints Markdown tables (SR at 2 m / 5°, same / opposite direction with ``--benchmark``, median e_t,
within 5 m, within 10°, ms per scan on this CPU, one torch thread). From the repository root::

    python -m tools.model_alone data/synth/test_0? --benchmark data/synth/benchmark.json \\
        --checkpoint runs/small_cnn/model.pt --grid
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bevdiffloc_core.train.dataset import tuple_offsets

__all__ = ["main", "code_drive", "tuples_of", "fit_covariance", "coverage", "GRID_STEPS", "GRID_SAMPLES"]

GRID_STEPS = (2, 4, 10)
GRID_SAMPLES = (1, 4, 8)
#: the regions the covariance fit matches (the gross errors of a wrong place lie beyond any of them)
FIT_LEVELS = (0.25, 0.5, 0.75)
#: the fit's grid: factors of the spread, floors (standard deviations, metres and radians)
FIT_SCALES = np.geomspace(0.1, 1e4, 61)
FIT_FLOORS_XY = np.geomspace(0.01, 20.0, 61)
FIT_FLOORS_YAW = np.geomspace(1e-4, 0.5, 61)


def _d2(spread: np.ndarray, err: np.ndarray, s_xy, s_yaw, f_xy, f_yaw) -> tuple[np.ndarray, np.ndarray]:
    """Squared Mahalanobis distances of the errors (N, 3) under spread (N, 3, 3) x scale + floor^2:
    x-y (N,) and yaw (N,)."""
    a = s_xy * spread[:, 0, 0] + f_xy ** 2
    b = s_xy * spread[:, 0, 1]
    d = s_xy * spread[:, 1, 1] + f_xy ** 2
    ex, ey = err[:, 0], err[:, 1]
    xy = (d * ex ** 2 - 2 * b * ex * ey + a * ey ** 2) / (a * d - b * b)
    yaw = err[:, 2] ** 2 / (s_yaw * spread[:, 2, 2] + f_yaw ** 2)
    return xy, yaw


def coverage(spread, err, params, level: float = 0.95) -> tuple[float, float]:
    """Shares of the errors inside the ``level`` region (x-y ellipse, yaw interval) of the covariance
    spread x scale + floor^2 with ``params`` = (scale xy, scale yaw, floor xy, floor yaw)."""
    from scipy.stats import chi2

    xy, yaw = _d2(spread, err, *params)
    return float(np.mean(xy < chi2.ppf(level, 2))), float(np.mean(yaw < chi2.ppf(level, 1)))


def _grid_fit(d2_of, floors: np.ndarray, dof: int) -> tuple[float, float]:
    """(scale, floor) of the grid whose regions best hold the FIT_LEVELS shares of the errors;
    ``d2_of(scale, floor)`` the squared Mahalanobis distances (N,) under them."""
    from scipy.stats import chi2

    levels = np.asarray(FIT_LEVELS)
    q = chi2.ppf(levels, dof)
    best = (np.inf, 0.0, 0.0)
    for s in FIT_SCALES:
        for f in floors:
            cov = (d2_of(s, f)[:, None] < q).mean(axis=0)
            loss = float(((cov - levels) ** 2).sum())
            if loss < best[0]:
                best = (loss, float(s), float(f))
    return best[1], best[2]


def fit_covariance(spread: np.ndarray, err: np.ndarray) -> tuple[float, float, float, float]:
    """(scale xy, scale yaw, floor xy (m), floor yaw (rad)) whose covariance puts about 25, 50 and
    75 % of the errors (N, 3: x, y, wrapped yaw) inside its 25, 50 and 75 % regions; spread (N, 3, 3)
    the poses' unscaled sample covariances. A grid search, x-y and yaw apart."""
    s_xy, f_xy = _grid_fit(lambda s, f: _d2(spread, err, s, 1.0, f, 1.0)[0], FIT_FLOORS_XY, 2)
    s_yaw, f_yaw = _grid_fit(lambda s, f: _d2(spread, err, 1.0, s, 1.0, f)[1], FIT_FLOORS_YAW, 1)
    return s_xy, s_yaw, f_xy, f_yaw


def code_drive(est, bag, batch: int = 16, progress: bool = True):
    """Every scan with ground truth of a bag -> (its frames, their codes, ground truth (F, 3), frame
    indices (F,), seconds spent coding). Each scan is coded once; every pose below reuses the codes."""
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.geometry import pose2d_of
    from bevdiffloc_core.progress import progress as progress_bar

    frames, codes, gts, pts = [], [], [], []
    t = 0.0
    with BagReader(bag) as reader:
        for frame in progress_bar(reader, total=len(reader), desc=f"code {Path(bag).name}", unit="scan",
                                  disable=not progress):
            if frame.pose is None or len(frame.points) == 0:
                continue
            frames.append(frame)
            pts.append(np.asarray(frame.points, np.float32))
            gts.append(pose2d_of(np.asarray(frame.pose)))
            if len(pts) == batch:
                t0 = time.perf_counter()
                codes.extend(est.code_batch(pts))
                t += time.perf_counter() - t0
                pts = []
    if pts:
        t0 = time.perf_counter()
        codes.extend(est.code_batch(pts))
        t += time.perf_counter() - t0
    return frames, codes, np.array(gts), np.array([f.index for f in frames]), t


def node_poses(est, drives, params, batch: int) -> tuple[list, float]:
    """The node's model-alone answers (``Localizer`` with ``params``, ``map: none``) of the wanted scans
    of each drive (frames, codes, wanted frame indices), in the order wanted, from the codes found once:
    each drive's scans enter a fresh Localizer's tuple buffer, the wanted tuples are estimated in
    batches and completed as the node completes them. Returns (Results, seconds a scan)."""
    from bevdiffloc_core.localizer import Localizer
    from bevdiffloc_core.result import Pending

    results, secs, n = [], 0.0, 0
    for frames, codes, wanted in drives:
        loc = Localizer(est, params)
        keep, chunk, got = set(int(i) for i in wanted), [], {}

        def flush(loc=loc, chunk=chunk, got=got):
            nonlocal secs
            t0 = time.perf_counter()
            for w, e in zip(chunk, loc.estimates(chunk), strict=True):
                got[w.index] = loc.complete(w, e)
            secs += time.perf_counter() - t0
            chunk.clear()

        for frame, code in zip(frames, codes, strict=True):
            work = loc.add(frame, code)
            if isinstance(work, Pending) and work.index in keep:
                chunk.append(work)
                if len(chunk) == batch:
                    flush()
        if chunk:
            flush()
        results += [got[int(i)] for i in wanted]
        n += len(wanted)
    return results, secs / max(1, n)


def tuples_of(idx: np.ndarray, spacing: int, size: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Rows (n, size) into ``idx`` of the tuples (i - (size-1) s, ..., i) whose frames all exist, and
    the row of each tuple's newest frame (n,)."""
    where = {int(f): r for r, f in enumerate(idx)}
    rows = []
    for f in idx:
        want = [int(f) - int(k) for k in tuple_offsets(spacing, size)]
        if all(w in where for w in want):
            rows.append([where[w] for w in want])
    rows = np.array(rows, np.int64).reshape(-1, size)
    return rows, rows[:, -1]


def _scores(pred, gt, opposite):
    from bevdiffloc_core.evaluate import pose_errors

    t, y = pose_errors(pred, gt)
    ok = (t < 2) & (y < 5)
    same = "-"
    if opposite is not None:
        same = f"{100 * ok[~opposite].mean():.1f} / {100 * ok[opposite].mean():.1f}"
    return (f"{100 * ok.mean():.1f} % | {same} | {np.median(t):.2f} m | {100 * np.mean(t < 5):.1f} % | "
            f"{100 * np.mean(y < 10):.1f} %")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="model_alone", description=__doc__.split("\n")[0])
    p.add_argument("bags", nargs="+", type=Path, help="test bags")
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--benchmark", type=Path, default=None, help="benchmark.json: split same / opposite")
    p.add_argument("--spacing", type=int, default=2, help="tuple spacing in frames (default 2)")
    p.add_argument("--grid", action="store_true", help="DDIM steps {2, 4, 10} x samples {1, 4, 8}")
    p.add_argument("--batch", type=int, default=32, help="tuples per denoiser call (default 32)")
    p.add_argument("--every", type=int, default=1, help="score every N-th tuple (default 1: all)")
    p.add_argument("--query-turns", type=int, default=4, choices=(1, 4), help="turns looked up (default 4)")
    p.add_argument("--fit", action="store_true",
                   help="fit model_covariance_scale / model_covariance_floor (validation drives only)")
    p.add_argument("--covariance", type=float, nargs=4,
                   metavar=("SCALE_XY", "SCALE_YAW", "FLOOR_XY", "FLOOR_YAW"),
                   help="score these covariance settings (default: the node's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar while coding the drives")
    args = p.parse_args(argv)
    from dataclasses import replace

    from bevdiffloc_core.estimator import LOOKUP_K, Estimator
    from bevdiffloc_core.params import LocalizerParams, checkpoint_path

    torch.set_num_threads(1)
    est = Estimator.from_checkpoint(checkpoint_path(args.checkpoint), threads=1, thread_policy="fixed",
                                    query_turns=args.query_turns)
    calib = args.fit or args.covariance is not None  # then every covariance is the raw spread
    if est.database is None:
        print(f"model_alone: {checkpoint_path(args.checkpoint)} has no feature database", file=sys.stderr)
        return 2
    flags = None
    if args.benchmark:
        from tools.direction_split import protocol_flags

        flags = protocol_flags(args.benchmark)
    codes, gts, opp, tups, newest, drives, t_code = [], [], [], [], [], [], 0.0
    for bag in args.bags:
        frames, c, g, idx, t = code_drive(est, bag, progress=not args.no_progress)
        rows, last = tuples_of(idx, args.spacing, est.tuple_size)
        rows, last = rows[::args.every], last[::args.every]
        base = len(codes)
        codes += c
        tups.append(rows + base)
        newest.append(last + base)
        drives.append((frames, c, idx[last]))
        gts.append(g)
        opp.append(flags[bag.name][idx] if flags is not None else np.zeros(len(idx), bool))
        t_code += t
    gts, opp = np.concatenate(gts), np.concatenate(opp)
    tups, newest = np.concatenate(tups), np.concatenate(newest)
    gt_t, opp_t = gts[newest], (opp[newest] if flags is not None else None)
    n = len(newest)
    print(f"{n} tuples of {', '.join(b.name for b in args.bags)}; database {est.database}; "
          f"host {platform.processor() or platform.machine()}, one torch thread")
    print(f"coding (BEV, encoder at {est.query_turns} turns, database query): "
          f"{1000 * t_code / len(codes):.1f} ms a scan\n")
    head = ("| model pose | SR (2 m / 5°) | SR same / opposite | median e_t | within 5 m | within 10° | "
            "ms a scan (+ coding) |")
    print(head + "\n|---|" + "---:|" * (head.count("|") - 2))
    cov = {} if not calib else {"model_covariance_scale": [1.0, 1.0], "model_covariance_floor": [1e-9, 1e-9]}
    base_params = LocalizerParams(map="none", seed=0, tuple_spacing_frames=args.spacing,
                                  query_turns=args.query_turns, **cov)

    def run(**changes):
        """The node's answers with these parameters: (poses (n, 3), estimates, ms a scan)."""
        res, sec = node_poses(est, drives, replace(base_params, **changes), args.batch)
        if not all(r.ok for r in res):
            bad = next(r for r in res if not r.ok)
            raise SystemExit(f"model_alone: scan {bad.index} got no pose: {bad.reason}: {bad.detail}")
        return np.array([r.pose for r in res]), [r.estimate for r in res], 1000 * sec

    look, look_est, ms = run(model_pose="lookup")
    spreads = {"lookup": (np.array([e.covariance for e in look_est]), look)}
    print(f"| lookup (consensus of {LOOKUP_K}) | {_scores(look, gt_t, opp_t)} | {ms:.1f} |", flush=True)
    top1 = np.array([codes[i].poses[0] for i in newest])
    print(f"| lookup, top-1 entry | {_scores(top1, gt_t, opp_t)} | - |", flush=True)
    grid = [(s, m) for s in GRID_STEPS for m in GRID_SAMPLES] if args.grid else [(10, 8)]
    if (2, 8) not in grid:  # the node's default, and the fused pose's samples
        grid.insert(0, (2, 8))
    samples_right = None
    for steps, samples in grid:
        poses, ests, ms = run(model_pose="denoiser", steps=steps, num_samples=samples)
        print(f"| denoiser, {steps} steps x {samples} samples | {_scores(poses, gt_t, opp_t)} | {ms:.1f} |",
              flush=True)
        if (steps, samples) == (10, 8):
            samples_right = [e.samples for e in ests]
        if (steps, samples) == (2, 8):
            spreads["denoiser"] = (np.array([e.covariance for e in ests]), poses)
            poses, fused, ms = run(model_pose="fused", steps=steps, num_samples=samples)
            print(f"| fused: denoiser {steps} x {samples} + {LOOKUP_K} nearest entries (default) | "
                  f"{_scores(poses, gt_t, opp_t)} | {ms:.1f} |", flush=True)
            spreads["fused"] = (np.array([e.covariance for e in fused]), poses)
    if samples_right is not None:
        from bevdiffloc_core.evaluate import pose_errors

        def any_right(cands, gt):
            t, y = pose_errors(cands, np.repeat(gt[None], len(cands), 0))
            return bool(np.any((t < 2) & (y < 5)))

        nb = np.array([any_right(est.database.turned_neighbours(codes[i].turns[None], 24)[0][0], gts[i])
                       for i in newest])
        smp = np.array([any_right(s, gts[i]) for s, i in zip(samples_right, newest, strict=True)])
        print(f"\nhypotheses: a right entry among the neighbours in {100 * nb.mean():.1f} % of scans; a "
              f"right sample (10 steps x 8) in {100 * smp.mean():.1f} %; a right sample where no neighbour "
              f"is right in {100 * (smp & ~nb).mean():.1f} % ({int((smp & ~nb).sum())} of {n})")
    if calib:
        _covariance_report(spreads, gt_t, args)
    return 0


def _covariance_report(spreads: dict, gt: np.ndarray, args) -> None:
    """Print the covariance fit (``--fit``) or the coverage of given settings (``--covariance``)."""
    from bevdiffloc_core.geometry import wrap_angle
    from bevdiffloc_core.params import LocalizerParams

    node = LocalizerParams()
    given = tuple(args.covariance) if args.covariance is not None else (
        *node.model_covariance_scale, *node.model_covariance_floor)
    print("\n| model pose | covariance (scale xy, scale yaw, floor xy m, floor yaw rad) | "
          "inside 25 / 50 / 75 / 95 % "
          "xy | inside 25 / 50 / 75 / 95 % yaw |\n|---|---|---:|---:|")
    for name, (spread, pred) in spreads.items():
        err = np.asarray(pred, float) - gt
        err[:, 2] = wrap_angle(err[:, 2])
        rows = [("given", given)]
        if args.fit:
            rows.append(("fitted", fit_covariance(spread, err)))
        for what, prm in rows:
            cov = [coverage(spread, err, prm, level) for level in (*FIT_LEVELS, 0.95)]
            xy = " / ".join(f"{100 * c[0]:.0f}" for c in cov)
            yaw = " / ".join(f"{100 * c[1]:.0f}" for c in cov)
            vals = ", ".join(f"{v:.4g}" for v in prm)
            print(f"| {name} ({what}) | [{vals}] | {xy} % | {yaw} % |")


if __name__ == "__main__":
    sys.exit(main())
