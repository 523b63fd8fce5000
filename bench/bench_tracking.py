"""Benchmark: a tracking step's pieces, and how its cost and answer move with the voxels it registers.

Replays the sample bag (``bags/sample_test``, 150 scans of a test drive) through the core
``Localizer`` with the shipped model and map (in process, tracking), records each tracking step's
prediction and answer, then times, on those same steps, in process and on one small_gicp thread:

* the pieces of the step: range filter, voxel grid, the scan's covariances, VGICP, the inlier test;
* the step for ``track_points`` of 0 (every voxel) and a few caps: the scan's preparation, VGICP, the
  inlier test, the iterations, and how far the answer lies from the registration of every voxel;
* the whole step (``MapMatcher.prepare`` + ``register``) paced at ``--rate`` Hz, as the node runs it.

Each timing is a p50 over the steps (``--passes`` passes, the first dropped). It prints figures only;
targets live in docs/results/bench/tracking.md. Run: ``python bench/bench_tracking.py`` (about two
minutes).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _record(bag: Path):
    """(clouds, steps): each tracking step's (scan index, predicted T, answered T)."""
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.localizer import load_localizer
    from bevdiffloc_core.params import LocalizerParams

    loc = load_localizer(LocalizerParams(map_process=False, tracking=True, threads=1))
    matcher = loc.verifier.matcher
    steps, current = [], [0]
    register = matcher.register

    def recording(scan, T, coarse=True, threads=1):
        out = register(scan, T, coarse, threads)
        if not coarse:
            steps.append((current[0], np.array(T), out.T.copy()))
        return out

    matcher.register = recording
    clouds = []
    with BagReader(bag) as reader:
        for i, frame in enumerate(reader):
            current[0] = i
            clouds.append(np.asarray(frame.points))
            loc.feed(frame)
    matcher.register = register
    return loc, clouds, steps


def _p50(values) -> float:
    return float(np.median(values)) * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bag", type=Path, default=REPO / "bags" / "sample_test")
    ap.add_argument("--caps", default="0,2000,1500,1000", help="track_points to compare (0 = every voxel)")
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--rate", type=float, default=20.0, help="Hz of the paced run")
    args = ap.parse_args(argv)

    import small_gicp as sg

    from bevdiffloc_core.mapping.matcher import MapMatcher

    loc, clouds, steps = _record(args.bag)
    m = loc.verifier.matcher
    m.wait_cells()
    cfg = m.config
    policy = os.environ.get("OMP_WAIT_POLICY", "(unset)")
    print(f"bench_tracking: {len(steps)} tracking steps of {args.bag} ({len(clouds)} scans), the shipped "
          f"model and map; CPU: {_cpu()}, {os.cpu_count()} logical cores; OMP_WAIT_POLICY={policy}; one "
          f"small_gicp thread; p50 over {args.passes - 1} passes of the steps")

    pieces: dict[str, list[float]] = {k: [] for k in ("filter", "voxels", "covariances", "vgicp", "inlier")}
    sizes, iterations = [], []
    for p in range(args.passes):
        for i, T_pred, _ in steps:
            pts = clouds[i]
            t0 = time.perf_counter()
            r2 = np.einsum("ij,ij->i", pts, pts)
            p64 = np.asarray(pts[r2 <= cfg.max_range ** 2], dtype=np.float64)
            t1 = time.perf_counter()
            vox = sg.voxelgrid_sampling(p64, cfg.fine_source, num_threads=1)
            t2 = time.perf_counter()
            sg.estimate_covariances(vox, num_neighbors=cfg.neighbours, num_threads=1)
            t3 = time.perf_counter()
            r = sg.align(m.voxels, vox, init_T_target_source=T_pred,
                         max_correspondence_distance=cfg.fine_distance, num_threads=1,
                         max_iterations=cfg.fine_iterations)
            t4 = time.perf_counter()
            scan = m.prepare(pts, tracking=True, track_points=0)  # its clouds built here, not timed
            t5 = time.perf_counter()
            m.inlier_ratio(scan, np.asarray(r.T_target_source))
            t6 = time.perf_counter()
            if p:
                for k, dt in zip(pieces, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t6 - t5), strict=True):
                    pieces[k].append(dt)
                sizes.append(vox.size())
                iterations.append(r.iterations)
    print(f"\n## the pieces of a step on every voxel ({np.median(sizes):.0f} voxels p50, "
          f"{np.mean(iterations):.2f} iterations mean)\n")
    print("| piece | p50 ms |\n|---|---:|")
    for k, label in (("filter", "range filter, float64 copy"),
                     ("voxels", f"voxel grid at {cfg.fine_source} m"),
                     ("covariances", f"kd-tree and {cfg.neighbours}-nearest covariances"),
                     ("vgicp", "VGICP"), ("inlier", "inlier test")):
        print(f"| {label} | {_p50(pieces[k]):.2f} |")

    caps = [int(c) for c in args.caps.split(",")]
    print("\n## the step on fewer voxels (track_points)\n")
    print("| track_points | prepare ms | VGICP ms | inlier ms | iterations | from every voxel's answer "
          "p50 / p95 / max |\n|---:|---:|---:|---:|---:|---:|")
    reference = None
    for cap in caps:
        mc = MapMatcher.__new__(MapMatcher)  # the same map structures, another tracking cloud
        mc.__dict__.update(m.__dict__)
        mc.config = dataclasses.replace(cfg, track_points=cap)
        prep, reg, inl, its, answers = [], [], [], [], []
        for p in range(args.passes):
            for i, T_pred, _ in steps:
                t0 = time.perf_counter()
                scan = mc.prepare(clouds[i], tracking=True)
                t1 = time.perf_counter()
                r = sg.align(mc.voxels, scan.track, init_T_target_source=T_pred,
                             max_correspondence_distance=cfg.fine_distance, num_threads=1,
                             max_iterations=cfg.fine_iterations)
                t2 = time.perf_counter()
                mc.inlier_ratio(scan, np.asarray(r.T_target_source), tracking=True)
                t3 = time.perf_counter()
                if p:
                    prep.append(t1 - t0)
                    reg.append(t2 - t1)
                    inl.append(t3 - t2)
                    its.append(r.iterations)
                    answers.append(np.asarray(r.T_target_source)[:2, 3].copy())
        answers = np.array(answers)
        if reference is None:
            reference = answers
        d = np.hypot(*(answers - reference).T) * 100
        print(f"| {cap if cap else 'every voxel'} | {_p50(prep):.2f} | {_p50(reg):.2f} | {_p50(inl):.2f} | "
              f"{np.mean(its):.2f} | {np.median(d):.2f} / {np.percentile(d, 95):.2f} / {d.max():.2f} cm |")

    print(f"\n## the whole step (prepare + register), paced at {args.rate:g} Hz\n")
    print("| track_points | p50 ms | p95 ms |\n|---:|---:|---:|")
    period = 1.0 / args.rate
    for cap in (0, cfg.track_points):
        mc = MapMatcher.__new__(MapMatcher)
        mc.__dict__.update(m.__dict__)
        mc.config = dataclasses.replace(cfg, track_points=cap)
        times = []
        due = time.perf_counter()
        for p in range(args.passes):
            for i, T_pred, _ in steps:
                due += period
                while (wait := due - time.perf_counter()) > 0:
                    time.sleep(wait)
                t0 = time.perf_counter()
                mc.register(mc.prepare(clouds[i], tracking=True), T_pred, coarse=False)
                if p:
                    times.append(time.perf_counter() - t0)
        p95 = np.percentile(times, 95) * 1e3
        print(f"| {cap if cap else 'every voxel'} | {_p50(times):.2f} | {p95:.2f} |")
    loc.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
