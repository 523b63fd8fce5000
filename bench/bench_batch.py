"""Benchmark: offline batch localisation (``batch.localize_frames``) versus the node's per-frame rate.

For each preset (random-init weights saved as a real checkpoint and loaded through
``Estimator.from_checkpoint``, so the timed path is the production one) and the same S and DDIM steps:

* **node-like**: what the live node does per scan at saturation: ``encode`` the new scan (its
  feature is cached) and ``localize`` the tuple of cached features ``(i-4, i-2, i)``, batch 1;
* **batch B** (and **batch B pipe**: with the denoiser in a second thread, the default of
  ``bag_to_poses``): ``localize_frames`` around the node's ``Localizer`` (default parameters but
  ``--samples`` / ``--steps``) with ``batch_size=B`` (``localize_batch`` of B tuples) and
  ``encode_batch_size=min(B, hint)`` (``encode_batch`` of that many scans; hint =
  ``Estimator.encode_batch_hint()``, 16 for the small preset, 1 for paper, or ``--encode-max``): the
  same tuples, the same feature cache. Both use the Estimator's default per-stage thread policy.

Frames/s = scans processed / wall time (the first 2s scans only get encoded, in both). Also printed:
the encoder alone and the denoiser alone per frame at each batch size, to show where batching
pays. Scans are synthetic: ``--points`` points over a street-like scene within the BEV range (the
cost of the BEV image grows with the points, that of the networks does not).

Each figure is the best of ``--repeats`` runs. ``--threads`` (default: all cores) is the most
threads a stage may use; the Estimator runs light stages on one (thread policy "auto"), and
OpenMP threads sleep at barriers (``OMP_WAIT_POLICY=PASSIVE`` unless set), as in the node.
Run: ``python bench/bench_batch.py [--presets small paper] [--batch-sizes 1 8 32] [--threads 2]
[--precision float32 bfloat16]``
(about 6 minutes on 2 cores).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bevdiffloc_core.bags import Frame
from bevdiffloc_core.batch import BatchOptions, localize_frames
from bevdiffloc_core.checkpoint import save_checkpoint
from bevdiffloc_core.estimator import Estimator
from bevdiffloc_core.localizer import Localizer
from bevdiffloc_core.model.network import BEVDiffLoc
from bevdiffloc_core.model.posecode import PoseCodec
from bevdiffloc_core.model.presets import get_preset
from bevdiffloc_core.params import LocalizerParams

SPACING = 2  # frames: the scans are 0.1 s apart, the tuple spacing is the node's 0.2 s


def synthetic_frames(n: int, points: int, seed: int = 0) -> list[Frame]:
    """``n`` scans 0.1 s apart, 1 m apart along x: ground ring, two facades and poles, (points, 3) f32."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        k = points // 3
        r = rng.uniform(2.0, 45.0, k)
        a = rng.uniform(-np.pi, np.pi, k)
        ground = np.stack([r * np.cos(a), r * np.sin(a), rng.normal(-1.8, 0.05, k)], 1)
        x = rng.uniform(-45.0, 45.0, k) - i
        y = rng.choice([-9.0, 9.0], k) + rng.normal(0, 0.05, k)
        facade = np.stack([x, y, rng.uniform(-1.8, 8.0, k)], 1)
        m = points - 2 * k
        pole = rng.integers(0, 12, m)
        poles = np.stack([pole * 8.0 - 44.0 - i + rng.normal(0, 0.1, m), 7.5 + rng.normal(0, 0.1, m),
                          rng.uniform(-1.8, 5.0, m)], 1)
        pts = np.concatenate([ground, facade, poles]).astype(np.float32)
        frames.append(Frame(1_000_000_000 + i * 100_000_000, pts, None, "velodyne", None, i, None))
    return frames


def make_estimator(preset: str, tmp: Path, threads: int, precision: str = "float32") -> Estimator:
    torch.manual_seed(0)
    model = BEVDiffLoc(get_preset(preset))
    path = save_checkpoint(tmp / f"{preset}.pt", model, pose_stats=PoseCodec([0.0, 0.0], [50.0, 50.0]),
                           map_info={"frame_id": "map", "origin": [0.0, 0.0, 0.0]})
    return Estimator.from_checkpoint(path, threads=threads, precision=precision)


def node_like(est: Estimator, frames: list[Frame], params: LocalizerParams) -> float:
    """Seconds for the node's per-scan work on every frame: encode one, localize one tuple (batch 1)."""
    cache: dict[int, torch.Tensor] = {}
    t0 = time.perf_counter()
    for i, f in enumerate(frames):
        cache[i] = est.encode(f.points)
        if i >= 2 * SPACING:
            members = (i - 2 * SPACING, i - SPACING, i)
            est.localize(torch.stack([cache[j] for j in members]), params.num_samples, params.steps,
                         seed=params.seed)
            cache.pop(members[0])
    return time.perf_counter() - t0


def batched(est: Estimator, frames: list[Frame], params: LocalizerParams, opt: BatchOptions) -> float:
    """Seconds for ``localize_frames`` over every frame (asserts one result per frame)."""
    t0 = time.perf_counter()
    rows = list(localize_frames(Localizer(est, params), frames, opt))
    dt = time.perf_counter() - t0
    if len(rows) != len(frames) or sum(r.ok for r in rows) != len(frames) - 2 * SPACING:
        raise RuntimeError("localize_frames lost or failed scans in the benchmark")
    return dt


def parts(est: Estimator, frames: list[Frame], params: LocalizerParams, opt: BatchOptions,
          eb: int) -> tuple[float, float]:
    """(encoder, denoiser) s/frame: one encode_batch of ``eb`` scans, one localize_batch of
    ``opt.batch_size`` tuples."""
    b = opt.batch_size
    t0 = time.perf_counter()
    feats = est.encode_batch([frames[k % len(frames)].points for k in range(eb)])
    t_enc = (time.perf_counter() - t0) / eb
    tuples = torch.stack([feats[[k % eb] * 3] for k in range(b)])
    t0 = time.perf_counter()
    est.localize_batch(tuples, params.num_samples, params.steps, seed=params.seed)
    return t_enc, (time.perf_counter() - t0) / b


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["small", "paper"], choices=["small", "paper"])
    p.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 8, 32])
    p.add_argument("--frames", type=int, default=68, help="scans per timed run, small preset")
    p.add_argument("--frames-paper", type=int, default=36, help="scans per timed run, paper preset")
    p.add_argument("--points", type=int, default=30000, help="points per synthetic scan")
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--threads", type=int, default=os.cpu_count(),
                   help="most torch threads per stage (default: all cores; light stages use one)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--encode-max", type=int, default=None,
                   help="largest encoder batch (default: Estimator.encode_batch_hint())")
    p.add_argument("--precision", nargs="+", default=["float32"], choices=["float32", "bfloat16"],
                   help="inference precisions to time (node-like and batched always use the same one)")
    args = p.parse_args(argv)

    print(f"CPU: {os.cpu_count()} cores visible, torch {torch.__version__}, {args.threads} threads, "
          f"S={args.samples}, steps={args.steps}, {args.points} points/scan")
    with tempfile.TemporaryDirectory() as tmp:
        for preset, precision in [(a, b) for a in args.presets for b in args.precision]:
            est = make_estimator(preset, Path(tmp), args.threads, precision)
            n = args.frames if preset == "small" else args.frames_paper
            frames = synthetic_frames(n, args.points)
            lp = LocalizerParams(num_samples=args.samples, steps=args.steps)
            opt = BatchOptions(batch_size=1, encode_batch_size=1)
            params = sum(q.numel() for q in est.model.parameters()) / 1e6
            size = est.config.bev.size
            print(f"\n== preset {preset} {precision} ({params:.1f} M parameters, BEV {size} px), "
                  f"{n} scans ==")
            batched(est, frames[:6], lp, opt)  # warm-up (allocator, kernels)
            base = min(node_like(est, frames, lp) for _ in range(args.repeats))
            print(f"{'mode':<14}{'frames/s':>10}{'x node':>8}{'enc ms/f':>10}{'den ms/f':>10}")
            enc1, den1 = np.min([parts(est, frames, lp, opt, 1) for _ in range(args.repeats)], axis=0)
            print(f"{'node-like':<14}{n / base:>10.2f}{1.0:>8.2f}{1e3 * enc1:>10.1f}{1e3 * den1:>10.1f}")
            for b, pipe in [(b, p) for b in args.batch_sizes for p in (False, True)]:
                eb = min(b, args.encode_max or est.encode_batch_hint())
                ob = BatchOptions(batch_size=b, encode_batch_size=eb, pipelined=pipe)
                dt = min(batched(est, frames, lp, ob) for _ in range(args.repeats))
                enc, den = np.min([parts(est, frames, lp, ob, eb) for _ in range(args.repeats)], axis=0)
                row = f"{n / dt:>10.2f}{base / dt:>8.2f}{1e3 * enc:>10.1f}{1e3 * den:>10.1f}"
                print(f"{f'batch {b}' + (' pipe' if pipe else ''):<14}{row}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
