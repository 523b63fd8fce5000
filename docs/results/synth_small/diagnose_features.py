"""Where does the trained model lose the pose: in the encoder's features or in the denoiser?

Produces the "Diagnosis" figures of report.md. From a training state (``runs/small/last_state.pt``,
which also holds the auxiliary pose head) and its checkpoint it

1. encodes every frame of the training and test bags once (frozen features);
2. scores the auxiliary head (a 2-layer regression of the pose from one frame's feature) on the
   training frames and on the test frames: how much position the features carry, and how much of
   it survives on the test drives;
3. scores the diffusion model (8 samples, 10 DDIM steps, seed 0) on the same tuples;
4. trains a copy of the denoiser alone on the frozen training features (real tuples, AdamW 3e-4,
   batch 64) and scores it again every 1,000 steps.

Run from the repository root (about 5 minutes on one core):
    python docs/results/synth_small/diagnose_features.py --steps 3000
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch

from bevdiffloc_core.checkpoint import load_checkpoint
from bevdiffloc_core.estimator import Estimator
from bevdiffloc_core.evaluate import pose_errors
from bevdiffloc_core.train.dataset import load_sequences, tuple_indices


def load_with_aux_head(checkpoint: str, state_path: str):
    """(model, meta, aux head, state): the checkpoint's model with the training state's weights,
    and the state's auxiliary pose head (2-layer MLP, F_P -> pose code)."""
    model, meta = load_checkpoint(checkpoint)
    state = torch.load(state_path, weights_only=True, map_location="cpu")
    model.load_state_dict(state["model"])
    d, p = model.config.feature_dim, model.config.pose_dim
    aux = torch.nn.Sequential(torch.nn.Linear(d, 256), torch.nn.ReLU(), torch.nn.Linear(256, p))
    aux.load_state_dict(state["aux_head"])
    return model, meta, aux, state


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--state", default="runs/small/last_state.pt")
    ap.add_argument("--checkpoint", default="runs/small/model.pt")
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--cache-dir", default="data/cache")
    ap.add_argument("--steps", type=int, default=3000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, meta, aux, state = load_with_aux_head(args.checkpoint, args.state)
    d = model.config.feature_dim
    print(f"state after epoch {state['epoch']}")
    est = Estimator(model, meta, threads=1)
    codec, bev = est.codec, model.config.bev

    def features(names):
        out = []
        for seq in load_sequences([f"{args.data}/{n}" for n in names], bev, args.cache_dir, progress=False):
            ids = np.flatnonzero(seq.valid)
            feats = torch.zeros(len(seq), d)
            for k in range(0, len(ids), 64):
                j = ids[k:k + 64]
                feats[j] = est.encode_images(np.stack([bev.image(seq.points(int(i))) for i in j]))
            out.append((seq, feats))
        return out

    t0 = time.time()
    train = features([f"train_0{i}" for i in range(4)])
    test = features([f"test_0{i}" for i in range(3)])
    print(f"encoded {sum(len(s) for s, _ in train + test)} frames in {time.time() - t0:.0f} s")

    def aux_scores(sets):
        e = []
        for seq, feats in sets:
            ids = np.flatnonzero(seq.valid)
            with torch.no_grad():
                pred = codec.decode(aux(feats[ids]).double().numpy())
            e.append(pose_errors(pred, seq.pose2d[ids])[0])
        e = np.concatenate(e)
        within = np.mean(e < 2) * 100
        return f"median {np.median(e):.1f} m, mean {np.mean(e):.1f} m, within 2 m {within:.1f} %"

    print("auxiliary head, training frames:", aux_scores(train))
    print("auxiliary head, test frames:    ", aux_scores(test))

    def tuples(sets):
        feats, gts = [], []
        for seq, f in sets:
            for i in tuple_indices(seq.valid, 2, 3):
                m = [i - 4, i - 2, i]
                feats.append(f[m])
                gts.append(seq.pose2d[m])
        gts = np.stack(gts)
        return torch.stack(feats), torch.as_tensor(codec.encode(gts), dtype=torch.float32), gts

    f_tr, x_tr, g_tr = tuples(train)
    f_te, _, g_te = tuples(test)

    def diffusion_scores(m, feats, gts, every):
        e = Estimator(m, meta, threads=1)
        sel = np.arange(0, len(feats), every)
        res = e.localize_batch(feats[sel], 8, 10, seed=0)
        et, ey = pose_errors(np.array([[r.x, r.y, r.yaw] for r in res]), gts[sel, -1])
        return (f"median e_t {np.median(et):.1f} m, mean {np.mean(et):.1f} m, "
                f"SR {np.mean((et < 2) & (ey < 5)) * 100:.1f} %, median e_y {np.median(ey):.1f} deg")

    print("diffusion, training tuples (every 10th):", diffusion_scores(model, f_tr, g_tr, 10))
    print("diffusion, test tuples (every 5th):     ", diffusion_scores(model, f_te, g_te, 5))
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
        if step % 1000 == 0:
            tuned.eval()
            print(f"denoiser alone, step {step} ({time.time() - t0:.0f} s, loss {loss.item():.3f}): "
                  f"training {diffusion_scores(tuned, f_tr, g_tr, 10)}; "
                  f"test {diffusion_scores(tuned, f_te, g_te, 5)}", flush=True)
            tuned.train()


if __name__ == "__main__":
    main()
