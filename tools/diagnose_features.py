"""Where does the trained model lose the pose: in the encoder's features or in the denoiser?

Produces the "Diagnosis" figures of ``docs/results/synth_small_e2e/report.md``. From a run's training
state (``last_state.pt``, which also holds the auxiliary pose head) and its checkpoint it

1. encodes every frame of the training and test bags once (frozen features);
2. scores the auxiliary head (a 2-layer regression of the pose from one frame's feature) on the
   training frames and on the test frames: how much position the features carry, and how much of
   it survives on the test drives;
3. scores the diffusion model (8 samples, 10 DDIM steps, seed 0) on the same tuples;
4. trains a copy of the denoiser alone on the frozen training features (real tuples, AdamW 3e-4,
   batch 64) and scores it again every ``--report-every`` steps.

From the repository root (about 5 minutes on one core for the synthetic benchmark)::

    python -m tools.diagnose_features --state runs/small/last_state.pt --checkpoint runs/small/model.pt \\
        --train-bags data/synth/train_0{0,1,2,3} --test-bags data/synth/test_0{0,1,2} \\
        --cache-dir data/cache --steps 3000
"""

from __future__ import annotations

import argparse
import copy
import sys
import time

import numpy as np
import torch

from bevdiffloc_core.estimator import Estimator
from bevdiffloc_core.evaluate import pose_errors
from bevdiffloc_core.train.dataset import load_sequences, tuple_indices
from bevdiffloc_core.train.e2e.state import load_with_aux_head

__all__ = ["encode_sequences", "aux_predict", "localise_errors", "tuples", "describe", "main"]


def encode_sequences(est: Estimator, bags: list[str], cache_dir: str, batch: int = 64) -> list:
    """[(SequenceCache, features (len(seq), D) float32)] for each bag: every valid frame encoded
    once through the estimator (rows of invalid frames stay zero)."""
    bev = est.model.config.bev
    out = []
    for seq in load_sequences(bags, bev, cache_dir, progress=False):
        ids = np.flatnonzero(seq.valid)
        feats = torch.zeros(len(seq), est.model.config.feature_dim)
        for k in range(0, len(ids), batch):
            j = ids[k : k + batch]
            feats[j] = est.encode_images(np.stack([bev.image(seq.points(int(i))) for i in j])).float()
        out.append((seq, feats))
    return out


@torch.no_grad()
def aux_predict(aux: torch.nn.Module, codec, feats: torch.Tensor) -> np.ndarray:
    """Poses (N, 3) (x, y, yaw; map frame) regressed by the auxiliary head from features (N, D)."""
    return codec.decode(aux(feats).double().numpy())


def localise_errors(est: Estimator, feats: torch.Tensor, gts: np.ndarray, *, samples: int = 8,
                    steps: int = 10, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(e_t (M,) m, e_y (M,) deg) of the diffusion model on tuples: feats (M, T, D), gts (M, 3)
    the newest frame's ground truth (x, y, yaw)."""
    res = est.localize_batch(feats, samples, steps, seed=seed)
    return pose_errors(np.array([[r.x, r.y, r.yaw] for r in res]), gts)


def tuples(sets: list, codec, spacing: int = 2, size: int = 3):
    """Past-only tuples (frames i - (size-1)·spacing, …, i) of encoded sequences: features
    (M, T, D), pose codes (M, T, 4) float32 and poses (M, T, 3)."""
    feats, gts = [], []
    for seq, f in sets:
        for i in tuple_indices(seq.valid, spacing, size):
            m = [i - spacing * k for k in range(size - 1, -1, -1)]
            feats.append(f[m])
            gts.append(seq.pose2d[m])
    if not feats:
        raise ValueError(f"no tuple of {size} frames {spacing} apart in the given bags; give longer bags")
    gts = np.stack(gts)
    return torch.stack(feats), torch.as_tensor(codec.encode(gts), dtype=torch.float32), gts


def describe(e_t: np.ndarray, e_y: np.ndarray | None = None) -> str:
    """One line of statistics: median / mean e_t, and SR + median e_y when yaw errors are given,
    else the share within 2 m."""
    text = f"median {np.median(e_t):.1f} m, mean {np.mean(e_t):.1f} m"
    if e_y is None:
        return text + f", within 2 m {np.mean(e_t < 2) * 100:.1f} %"
    sr = np.mean((e_t < 2) & (e_y < 5)) * 100
    return (f"median e_t {np.median(e_t):.1f} m, mean {np.mean(e_t):.1f} m, SR {sr:.1f} %, "
            f"median e_y {np.median(e_y):.1f} deg")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tools.diagnose_features", description=__doc__.split("\n")[0])
    p.add_argument("--state", required=True, help="the run's last_state.pt (with the auxiliary head)")
    p.add_argument("--checkpoint", required=True, help="the same run's model.pt")
    p.add_argument("--train-bags", nargs="+", required=True, help="training bags")
    p.add_argument("--test-bags", nargs="+", required=True, help="test bags")
    p.add_argument("--cache-dir", required=True, help="scan cache folder (as in training)")
    p.add_argument("--steps", type=int, default=3000, help="denoiser-alone training steps (default 3000)")
    p.add_argument("--report-every", type=int, default=1000, help="score the denoiser every N steps")
    p.add_argument("--train-every", type=int, default=10, help="score every Nth training tuple (10)")
    p.add_argument("--test-every", type=int, default=5, help="score every Nth test tuple (5)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Print the diagnosis to stdout; 0 on success, 2 on bad input (message on stderr)."""
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    try:
        model, meta, aux, state = load_with_aux_head(args.checkpoint, args.state)
    except ValueError as exc:  # TrainError, CheckpointError
        print(f"diagnose_features: {exc}", file=sys.stderr)
        return 2
    print(f"state after epoch {state['epoch']}")
    est = Estimator(model, meta, threads=1)
    t0 = time.time()
    train = encode_sequences(est, args.train_bags, args.cache_dir)
    test = encode_sequences(est, args.test_bags, args.cache_dir)
    print(f"encoded {sum(len(s) for s, _ in train + test)} frames in {time.time() - t0:.0f} s")
    for name, sets in (("training frames: ", train), ("test frames:     ", test)):
        e = [pose_errors(aux_predict(aux, est.codec, f[np.flatnonzero(s.valid)]), s.pose2d[s.valid])[0]
             for s, f in sets]
        print(f"auxiliary head, {name}", describe(np.concatenate(e)))
    f_tr, x_tr, g_tr = tuples(train, est.codec)
    f_te, _, g_te = tuples(test, est.codec)
    sel_tr, sel_te = np.arange(0, len(f_tr), args.train_every), np.arange(0, len(f_te), args.test_every)

    def scores(m) -> tuple[str, str]:
        e = Estimator(m, meta, threads=1)
        return (describe(*localise_errors(e, f_tr[sel_tr], g_tr[sel_tr, -1])),
                describe(*localise_errors(e, f_te[sel_te], g_te[sel_te, -1])))

    s_tr, s_te = scores(model)
    print(f"diffusion, training tuples (every {args.train_every}th):", s_tr)
    print(f"diffusion, test tuples (every {args.test_every}th):     ", s_te)
    tuned = copy.deepcopy(model).train()
    opt = torch.optim.AdamW(tuned.denoiser.parameters(), lr=3e-4, weight_decay=0.01)
    gen = torch.Generator().manual_seed(0)
    t0 = time.time()
    for step in range(1, args.steps + 1):
        b = torch.randint(0, len(f_tr), (64,), generator=gen)
        loss = tuned.loss(f_tr[b], x_tr[b], generator=gen)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(tuned.denoiser.parameters(), 1.0)
        opt.step()
        if step % args.report_every == 0:
            tuned.eval()
            s_tr, s_te = scores(tuned)
            print(f"denoiser alone, step {step} ({time.time() - t0:.0f} s, loss {loss.item():.3f}): "
                  f"training {s_tr}; test {s_te}", flush=True)
            tuned.train()
    return 0


if __name__ == "__main__":
    sys.exit(main())
