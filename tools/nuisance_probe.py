"""Which change of view breaks the features? Re-simulate training views with one factor changed.

For every ``--every``-th training tuple of one benchmark sequence (frames i-4, i-2, i) the simulator
renders the three scans again (same ray casting, same voxel storage as the benchmark bags) under
one condition:

* ``as trained``: the training day, the recorded poses (a sanity check: should match the training
  frames' scores);
* ``new day``: the same poses on another day's parked cars, vegetation and moving vehicles;
* ``no vehicles``: the training day without its moving vehicles;
* ``lane +1 m`` / ``lane -1 m``: poses moved 1 m to the left or the right (sensor y axis);
* ``turned 180``: the same positions with the heading reversed (what a drive the other way sees,
  without its lane change).

Each condition is scored with the auxiliary head (pose from one frame's feature; median e_t of the
newest frame) and the diffusion model (8 samples, 10 steps, seed 0; median e_t / e_y, SR), with
ground truth = the condition's own poses; a Markdown table on stdout. The scoring helpers are
``tools.diagnose_features``'. From the repository root (a few minutes on one core)::

    python -m tools.nuisance_probe --state runs/ft2/last_state.pt --checkpoint runs/ft2/model.pt \\
        --benchmark data/synth/benchmark.json
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np
import torch

from bevdiffloc_core.bev import voxel_centres
from bevdiffloc_core.estimator import Estimator
from bevdiffloc_core.evaluate import pose_errors
from bevdiffloc_core.geometry import pose2d_of
from bevdiffloc_core.sim.benchmark import SequenceSimulator, make_protocol, read_manifest
from bevdiffloc_core.sim.lidar import Obstacles
from bevdiffloc_core.sim.town import build_town
from bevdiffloc_core.train.e2e.state import load_with_aux_head
from tools.diagnose_features import aux_predict, localise_errors

__all__ = ["shifted", "conditions", "main"]

OFFSETS = (4, 2, 0)  # the tuple's frames: i - 4, i - 2, i


def shifted(T: np.ndarray, dy: float = 0.0, turn: bool = False) -> np.ndarray:
    """Pose (4, 4) moved ``dy`` metres along its own y axis (left), heading reversed if ``turn``."""
    out = T.copy()
    out[:3, 3] = T[:3, 3] + T[:3, 1] * dy
    if turn:
        out[:3, :2] = -T[:3, :2]  # heading reversed: x and y axes flip, z stays
    return out


def conditions(sim: SequenceSimulator, other_day) -> dict:
    """Condition name -> (frame k -> (Obstacles, T_map_sensor (4, 4))) for one sequence."""
    seq = sim.seq

    def obstacles(k, day, vehicles=True):
        boxes = np.concatenate([day.boxes, day.vehicles_at(k)]) if vehicles else day.boxes
        return Obstacles(boxes, day.cylinders, day.ellipsoids)

    return {
        "as trained": lambda k: (obstacles(k, sim.day), seq.drive.poses[k]),
        "new day": lambda k: (obstacles(k, other_day), seq.drive.poses[k]),
        "no vehicles": lambda k: (obstacles(k, sim.day, vehicles=False), seq.drive.poses[k]),
        "lane +1 m": lambda k: (obstacles(k, sim.day), shifted(seq.drive.poses[k], dy=1.0)),
        "lane -1 m": lambda k: (obstacles(k, sim.day), shifted(seq.drive.poses[k], dy=-1.0)),
        "turned 180": lambda k: (obstacles(k, sim.day), shifted(seq.drive.poses[k], turn=True)),
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tools.nuisance_probe", description=__doc__.split("\n")[0])
    p.add_argument("--state", required=True, help="the run's last_state.pt (with the auxiliary head)")
    p.add_argument("--checkpoint", required=True, help="the same run's model.pt")
    p.add_argument("--benchmark", required=True, help="benchmark.json of the synthetic benchmark")
    p.add_argument("--sequence", default="train_00", help="sequence to re-simulate (default train_00)")
    p.add_argument("--every", type=int, default=8, help="every Nth tuple (default 8)")
    p.add_argument("--other-day", type=int, default=97, help="day index of the 'new day' condition (97)")
    p.add_argument("--leaf", type=float, default=0.4, help="voxel storage leaf of the bags, m (0.4)")
    p.add_argument("--half-size", type=float, default=50.0, help="voxel storage crop of the bags, m (50)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Print the table to stdout; 0 on success, 2 on bad input (message on stderr)."""
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    try:
        model, meta, aux, state = load_with_aux_head(args.checkpoint, args.state)
        cfg, _ = read_manifest(args.benchmark)
    except ValueError as exc:  # TrainError, CheckpointError, a bad manifest
        print(f"nuisance_probe: {exc}", file=sys.stderr)
        return 2
    est = Estimator(model, meta, threads=1)
    town = build_town(replace(cfg.town, seed=cfg.seed))
    _, seqs = make_protocol(cfg)
    seq = next((s for s in seqs if s.name == args.sequence), None)
    if seq is None:
        print(f"nuisance_probe: no sequence {args.sequence!r} in {args.benchmark} "
              f"(has {', '.join(s.name for s in seqs)}); fix --sequence", file=sys.stderr)
        return 2
    sim = SequenceSimulator(town, seq, cfg)
    other = town.day(args.other_day, n_frames=len(seq.drive), n_vehicles=cfg.n_vehicles, hz=cfg.drive.hz)
    newest = np.arange(max(OFFSETS), len(seq.drive), args.every)
    print(f"{args.sequence}: {len(newest)} tuples, state after epoch {state['epoch']}")
    print("| condition | aux head median e_t (m) | diffusion median e_t (m) | median e_y (deg) | SR (%) |")
    print("|---|---:|---:|---:|---:|")
    for name, make in conditions(sim, other).items():
        t0 = time.time()
        feats, gts = [], []
        for i in newest:
            f_t, g_t = [], []
            for k in (int(i) - d for d in OFFSETS):
                obs, T = make(k)
                rng = np.random.default_rng([cfg.seed, 300, seq.day, k])
                scan = sim.lidar.scan(obs, T, rng)
                f_t.append(est.encode(voxel_centres(scan.points, leaf=args.leaf, half_size=args.half_size)))
                g_t.append(pose2d_of(T))
            feats.append(torch.stack(f_t))
            gts.append(np.stack(g_t))
        feats, gts = torch.stack(feats), np.stack(gts)
        e_aux = pose_errors(aux_predict(aux, est.codec, feats[:, -1]), gts[:, -1])[0]
        et, ey = localise_errors(est, feats, gts[:, -1])
        sr = np.mean((et < 2) & (ey < 5)) * 100
        print(f"| {name} | {np.median(e_aux):.1f} | {np.median(et):.1f} | {np.median(ey):.1f} | {sr:.1f} |"
              f"  <!-- {time.time() - t0:.0f} s -->", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
