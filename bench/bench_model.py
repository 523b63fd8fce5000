"""Latency of the BEVDiffLoc model on this CPU, per stage and per new frame; prints figures.

Stages at batch 1: BEV projection, MFA (CNN over N_R rotations), ViT + gated pooling, denoiser x
steps with S samples (one batched DDIM run). "unfolded" = the model as trained (BatchNorm unfolded)
and, per tuple, all 3 frames recomputed. "after" = the Estimator's path: BatchNorm folded,
channels-last, features cached per frame (one new frame per tuple). Both use MFA's exact rot90
rotations (one 45-degree resampling) in one batched CNN call. bfloat16 = the same with bfloat16
weights for the CNN trunk and the denoiser. Each stage is timed on 1 thread and on ``--threads``;
the per-frame figure with the Estimator's thread policies: "fixed" (every stage on that many
threads) and "auto" (light stages on one thread).

Also: bfloat16-vs-float32 agreement of the poses (trained checkpoint with --checkpoint, else
random weights) and the training step (forward + backward + AdamW, 16 tuples = 48 images).

The machine is shared: wall-clock figures include waiting for other processes, so each figure is
the minimum and the median of several runs, with the CPU time of this process next to it and the
load average printed. Usage: python bench/bench_model.py [--presets small paper] [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

# Threads that sleep instead of spinning at OpenMP barriers: on a machine with more runnable
# processes than cores, spinning 2-thread regions are 10x slower than 1 thread (measured); must be
# set before torch loads the OpenMP runtime.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bevdiffloc_core.estimator import Estimator  # noqa: E402
from bevdiffloc_core.model import BEVDiffLoc, PoseCodec, count_parameters, get_preset  # noqa: E402


def synthetic_scan(seed: int = 0, n: int = 60000) -> np.ndarray:
    """A street-like cloud: ground ring, two building fronts, poles; (N, 3) float32, sensor frame."""
    rng = np.random.default_rng(seed)
    k = n // 4
    r = rng.uniform(2, 60, k)
    a = rng.uniform(-np.pi, np.pi, k)
    ground = np.c_[r * np.cos(a), r * np.sin(a), rng.normal(-1.8, 0.03, k)]
    walls = [np.c_[rng.uniform(-60, 60, k), side + rng.normal(0, 0.05, k), rng.uniform(-1.8, 8, k)]
             for side in (-9.0, 11.0)]
    px, py = rng.uniform(-40, 40, (2, 30))
    m = k // 30 * 30
    poles = np.c_[np.repeat(px, k // 30) + rng.normal(0, 0.1, m),
                  np.repeat(py, k // 30) + rng.normal(0, 0.1, m), rng.uniform(-1.8, 5, m)]
    return np.concatenate([ground, *walls, poles]).astype(np.float32)


def timeit(fn, repeats: int) -> dict:
    """Run fn once to warm up, then ``repeats`` times: wall min/median and CPU (this process) min, ms."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return {"min": 1e3 * min(wall), "med": 1e3 * statistics.median(wall), "cpu": 1e3 * min(cpu)}


def fmt(r: dict) -> str:
    return f"{r['min']:8.1f} {r['med']:8.1f} {r['cpu']:8.1f}"


def load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def bench_preset(name: str, repeats: int, samples: int, steps: int, threads: int) -> None:
    cfg = get_preset(name)
    torch.manual_seed(0)
    model = BEVDiffLoc(cfg).eval()
    n = count_parameters(model)
    parts = {k: count_parameters(getattr(model, k)) / 1e6 for k in ("mfa", "vit", "denoiser")}
    print(f"\n== preset {name}: {n / 1e6:.2f} M parameters (MFA CNN {parts['mfa']:.2f} M, "
          f"ViT {parts['vit']:.2f} M, denoiser {parts['denoiser']:.2f} M; reference implementation: 41.2 M), "
          f"BEV {cfg.bev.size}^2, N_R {cfg.num_rotations}, S {samples}, {steps} steps")
    meta = {"codec": PoseCodec([0.0, 0.0], [50.0, 50.0]), "map_info": {}}
    est = {p: Estimator(model, meta, precision=p, threads=threads, thread_policy="fixed")
           for p in ("float32", "bfloat16")}
    scans = [synthetic_scan(i) for i in range(3)]
    imgs = torch.as_tensor(np.stack([est["float32"].bev(p) for p in scans])).unsqueeze(1)
    img1 = imgs[:1]
    feats = est["float32"].encode_batch(scans)[None]  # (1, 3, D)
    ref = model  # the unfolded path runs on the unmodified model
    counts = sorted({1, threads})
    rows: list[tuple[str, dict]] = []

    def at(label: str, fn, n_threads: int) -> None:
        torch.set_num_threads(n_threads)
        rows.append((f"{label}, {n_threads} thr", timeit(fn, repeats)))

    with torch.inference_mode():
        rows.append(("BEV projection (1 scan)", timeit(lambda: est["float32"].bev(scans[0]), repeats)))
        at("MFA exact rot90, unfolded", lambda: ref.mfa(img1), threads)
        for p in ("float32", "bfloat16"):
            net = est[p].net
            for c in counts:
                at(f"MFA after {p}", lambda net=net: net.mfa(img1), c)
        fmap = model.mfa(img1)
        for p in ("float32", "bfloat16"):
            net = est[p].net
            for c in counts:
                at(f"ViT + gated pooling {p}", lambda net=net: net.vit(fmap), c)
        for p in ("float32", "bfloat16"):
            net = est[p].net
            for c in counts:
                at(f"denoiser x{steps} steps, S={samples}, {p}",
                   lambda net=net: net.sample(feats, samples, steps), c)

        def unfolded():
            f = torch.stack([ref.encode(torch.as_tensor(est["float32"].bev(p))[None, None])[0]
                             for p in scans])
            return ref.sample(f[None], samples, steps)

        at("per tuple unfolded: 3 frames recomputed, fp32", unfolded, threads)
        for p in ("float32", "bfloat16"):
            for policy, c in [("fixed", c) for c in counts] + [("auto", threads)]:
                torch.set_num_threads(threads)
                e = Estimator(model, meta, precision=p, threads=c, thread_policy=policy)

                def after(e=e):
                    f_new = e.encode(scans[2])  # the other two frames are cached
                    return e.localize(torch.stack([feats[0, 0], feats[0, 1], f_new]), samples, steps)

                rows.append((f"per new frame AFTER (cached features), {p}, {policy} {c} thr",
                             timeit(after, repeats)))
    torch.set_num_threads(threads)
    print(f"{'stage':66s} {'min ms':>8s} {'med ms':>8s} {'cpu ms':>8s}")
    for label, r in rows:
        print(f"{label:66s} {fmt(r)}")
    print(f"load average now: {load()}")


def bag_scans(bag: str, count: int, stride: int = 10) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
    """``count`` scans (every ``stride``-th frame) and their (x, y, yaw) ground truth from a bag."""
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.geometry import pose2d_of

    scans, gt = [], []
    with BagReader(bag) as reader:
        for i, fr in enumerate(reader):
            if i % stride or fr.error:
                continue
            scans.append(fr.points)
            gt.append(None if fr.pose is None else pose2d_of(fr.pose))
            if len(scans) == count:
                break
    return scans, gt


def bf16_agreement(checkpoint: str | None, samples: int, steps: int, tuples: int, bag: str | None) -> None:
    """Pose differences bfloat16 vs float32 on the same tuples and noise (and errors vs ground truth)."""
    if checkpoint:
        e32 = Estimator.from_checkpoint(checkpoint)
        e16 = Estimator(e32.model, e32.meta, precision="bfloat16")
        what = f"checkpoint {checkpoint}"
    else:
        torch.manual_seed(0)
        model = BEVDiffLoc(get_preset("small")).eval()
        meta = {"codec": PoseCodec([0.0, 0.0], [50.0, 50.0]), "map_info": {}}
        e32, e16 = Estimator(model, meta), Estimator(model, meta, precision="bfloat16")
        what = "random weights, small preset (no checkpoint given: only a numerical check)"
    if bag:
        scans, gt = bag_scans(bag, tuples + 2)
        tuples = len(scans) - 2
        what += f", scans of {bag}"
    else:
        scans, gt = [synthetic_scan(100 + i) for i in range(tuples + 2)], [None] * (tuples + 2)
    f32 = e32.encode_batch(scans)
    f16 = e16.encode_batch(scans)
    cos = torch.nn.functional.cosine_similarity(f32, f16, dim=1)
    dt, dy, err = [], [], {"float32": [], "bfloat16": []}
    for i in range(tuples):
        a = e32.localize(f32[i:i + 3], samples, steps, seed=i)
        b = e16.localize(f16[i:i + 3], samples, steps, seed=i)
        dt.append(np.hypot(a.x - b.x, a.y - b.y))
        dy.append(abs(np.rad2deg(np.angle(np.exp(1j * (a.yaw - b.yaw))))))
        g = gt[i + 2]
        if g is not None:
            for name, e in (("float32", a), ("bfloat16", b)):
                err[name].append(np.hypot(e.x - g[0], e.y - g[1]))
    print(f"\n== bfloat16 vs float32 ({what}), {tuples} tuples: feature cosine min {cos.min():.6f}; "
          f"pose difference median {np.median(dt):.3f} m / {np.median(dy):.3f} deg, "
          f"max {np.max(dt):.3f} m / {np.max(dy):.3f} deg")
    if err["float32"]:
        print("   error vs ground truth, median e_t: " +
              ", ".join(f"{k} {np.median(v):.2f} m" for k, v in err.items()))


def train_step(name: str, repeats: int) -> None:
    """Forward + backward + AdamW step, batch 16 tuples x 3 frames = 48 images."""
    cfg = get_preset(name)
    torch.manual_seed(0)
    model = BEVDiffLoc(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=0.01)
    est = Estimator(model, {"codec": PoseCodec([0, 0], [1, 1]), "map_info": {}})
    imgs = torch.as_tensor(np.stack([est.bev(synthetic_scan(i % 6)) for i in range(48)])).unsqueeze(1)
    x0 = torch.randn(16, 3, 4)
    model.train()
    print(f"\n== training step, preset {name}, 16 tuples = 48 images of {cfg.bev.size}^2, "
          f"x{cfg.num_rotations} rotations")
    for amp in (False, True):
        def step(amp=amp):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
                f = model.encode(imgs).view(16, 3, -1)
                loss = model.loss(f.float(), x0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        r = timeit(step, repeats)
        label = "bfloat16 autocast" if amp else "float32"
        print(f"{label:20s} min {r['min']:.0f} ms, median {r['med']:.0f} ms, cpu {r['cpu']:.0f} ms")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="*", default=["small", "paper"], choices=["small", "paper"],
                    help="presets to time (none: skip)")
    ap.add_argument("--repeats", type=int, default=7, help="timed runs per figure (after one warm-up)")
    ap.add_argument("--threads", type=int, default=2,
                    help="most torch threads (2-core target machine); stages are timed at 1 and at this")
    ap.add_argument("--samples", type=int, default=8, help="S, DDIM samples per tuple")
    ap.add_argument("--steps", type=int, default=10, help="DDIM steps")
    ap.add_argument("--checkpoint", default=None, help="trained checkpoint for the bfloat16 accuracy check")
    ap.add_argument("--tuples", type=int, default=20, help="tuples for the bfloat16 accuracy check")
    ap.add_argument("--bag", default=None, help="bag whose scans feed the bfloat16 accuracy check")
    ap.add_argument("--train-step", nargs="*", default=["small"], choices=["small", "paper"],
                    help="presets whose training step to time (none: skip)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, {os.cpu_count()} CPUs, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, load average {load()} "
          f"(other jobs share this machine: wall figures include their load)")
    for name in args.presets:
        bench_preset(name, args.repeats, args.samples, args.steps, args.threads)
    bf16_agreement(args.checkpoint, args.samples, args.steps, args.tuples, args.bag)
    for name in args.train_step:
        train_step(name, max(3, args.repeats // 2))
    print(f"\nload average at the end: {load()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
