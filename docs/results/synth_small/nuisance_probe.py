"""Which change of view breaks the features? Re-simulate training views with one factor changed.

For every 8th training tuple of ``train_00`` (frames i-4, i-2, i) the simulator renders the three
scans again (same ray casting, same voxel storage as the benchmark bags) under one condition:

* ``as trained``: the training day, the recorded poses (a sanity check: should match the training
  frames' scores);
* ``new day``: the same poses on another day's parked cars, vegetation and moving vehicles;
* ``no vehicles``: the training day without its moving vehicles;
* ``lane +1 m`` / ``lane -1 m``: poses moved 1 m to the left or the right (sensor y axis);
* ``turned 180``: the same positions with the heading reversed (what a drive the other way sees,
  without its lane change).

Each condition is scored with the auxiliary head (pose from one frame's feature; median e_t of the
newest frame) and the diffusion model (8 samples, 10 steps, seed 0; median e_t / e_y, SR), with
ground truth = the condition's own poses. Uses ``diagnose_features.load_with_aux_head`` (same
folder). Run from the repository root (a few minutes on one core):
    python docs/results/synth_small/nuisance_probe.py --state runs/ft2/last_state.pt \
        --checkpoint runs/ft2/model.pt
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import numpy as np
import torch
from diagnose_features import load_with_aux_head

from bevdiffloc_core.bev import voxel_centres
from bevdiffloc_core.estimator import Estimator
from bevdiffloc_core.evaluate import pose_errors
from bevdiffloc_core.geometry import pose2d_of
from bevdiffloc_core.sim.benchmark import BenchmarkConfig, SequenceSimulator, make_protocol
from bevdiffloc_core.sim.lidar import Obstacles
from bevdiffloc_core.sim.town import build_town


def shifted(T: np.ndarray, dy: float = 0.0, turn: bool = False) -> np.ndarray:
    out = T.copy()
    out[:3, 3] = T[:3, 3] + T[:3, 1] * dy
    if turn:
        out[:3, :2] = -T[:3, :2]  # heading reversed: x and y axes flip, z stays
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--state", default="runs/small/last_state.pt")
    ap.add_argument("--checkpoint", default="runs/small/model.pt")
    ap.add_argument("--benchmark", default="data/synth/benchmark.json")
    ap.add_argument("--sequence", default="train_00")
    ap.add_argument("--every", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, meta, aux, state = load_with_aux_head(args.checkpoint, args.state)
    est = Estimator(model, meta, threads=1)

    cfg = BenchmarkConfig.from_dict(json.load(open(args.benchmark))["config"])
    town = build_town(replace(cfg.town, seed=cfg.seed))
    _, seqs = make_protocol(cfg)
    seq = next(s for s in seqs if s.name == args.sequence)
    sim = SequenceSimulator(town, seq, cfg)
    other = town.day(97, n_frames=len(seq.drive), n_vehicles=cfg.n_vehicles, hz=cfg.drive.hz)
    newest = np.arange(4, len(seq.drive), args.every)

    def obstacles(k, day, vehicles=True):
        boxes = np.concatenate([day.boxes, day.vehicles_at(k)]) if vehicles else day.boxes
        return Obstacles(boxes, day.cylinders, day.ellipsoids)

    conditions = {
        "as trained": lambda k: (obstacles(k, sim.day), seq.drive.poses[k]),
        "new day": lambda k: (obstacles(k, other), seq.drive.poses[k]),
        "no vehicles": lambda k: (obstacles(k, sim.day, vehicles=False), seq.drive.poses[k]),
        "lane +1 m": lambda k: (obstacles(k, sim.day), shifted(seq.drive.poses[k], dy=1.0)),
        "lane -1 m": lambda k: (obstacles(k, sim.day), shifted(seq.drive.poses[k], dy=-1.0)),
        "turned 180": lambda k: (obstacles(k, sim.day), shifted(seq.drive.poses[k], turn=True)),
    }
    print(f"{args.sequence}: {len(newest)} tuples, state after epoch {state['epoch']}")
    print("| condition | aux head median e_t (m) | diffusion median e_t (m) | median e_y (deg) | SR (%) |")
    print("|---|---:|---:|---:|---:|")
    for name, make in conditions.items():
        t0 = time.time()
        feats, gts = [], []
        for i in newest:
            f_t, g_t = [], []
            for k in (i - 4, i - 2, i):
                obs, T = make(int(k))
                rng = np.random.default_rng([cfg.seed, 300, seq.day, int(k)])
                scan = sim.lidar.scan(obs, T, rng)
                f_t.append(est.encode(voxel_centres(scan.points, leaf=0.4, half_size=50.0)))
                g_t.append(pose2d_of(T))
            feats.append(torch.stack(f_t))
            gts.append(np.stack(g_t))
        feats, gts = torch.stack(feats), np.stack(gts)
        with torch.no_grad():
            pred_aux = est.codec.decode(aux(feats[:, -1]).double().numpy())
        e_aux = pose_errors(pred_aux, gts[:, -1])[0]
        res = est.localize_batch(feats, 8, 10, seed=0)
        et, ey = pose_errors(np.array([[r.x, r.y, r.yaw] for r in res]), gts[:, -1])
        sr = np.mean((et < 2) & (ey < 5)) * 100
        print(f"| {name} | {np.median(e_aux):.1f} | {np.median(et):.1f} | {np.median(ey):.1f} | {sr:.1f} |"
              f"  <!-- {time.time() - t0:.0f} s -->", flush=True)


if __name__ == "__main__":
    main()
