"""Localizer node throughput and latency, for each model preset (random-init checkpoints: timing only).

For every (preset, precision) the node runs as a separate process (the colcon install's, else the
venv's), with the shared-memory transport on an isolated domain, and this script feeds it clouds from
``bags/sample_test`` (or synthetic 30k-point clouds), stamped at the rate they are sent (10 Hz stamps
in the closed loop):

* closed loop: the next scan is published as soon as the previous one's pose arrives, so the node
  never idles and never skips, and never has a second scan to work on: frames/s = 1 / round trip
  (``closed_loop_hz``), the rate of a node that cannot overlap scans;
* saturated (open loop above capacity): scans arrive at ``--flood-rate`` Hz (default 50) for
  ``--flood-seconds`` (default 8), faster than the node can localise them, so it always has work
  and skips the rest; ``saturated_hz`` = poses published per second between the first and the last
  pose. A pipelined node encodes one scan while it denoises the previous one, so this is its
  maximum sustained rate;
* open loop at the sensor rate (``--rate`` Hz, default 10 and 20): frames in/out, skips (scans
  dropped before processing) and the share of localisable scans that got a pose.

Latency is the node's own arrival -> publish time (p50/p95 from /diagnostics) and, measured here,
publish -> pose received. Results are printed as a table (nothing is asserted).

    python bench/bench_node.py                       # small and paper, float32 (+ paper bfloat16)
    python bench/bench_node.py --presets small --frames 100 --threads 2
    python bench/bench_node.py --presets --checkpoint bevdiffloc_core/models/bevdiffloc_small_synth.pt

Replay of recorded clouds at the sensor rate (``--clouds-npz``): the clouds of an npz with ``xyz``
(N, 3) float32 metres and ``offsets`` (scan i = ``xyz[offsets[i]:offsets[i + 1]]``), e.g.
``../shared/real/kitti00_full12.npz`` (12 full-resolution HDL-64E sweeps, read where it lies, never
copied), are sent in order, looped, as PointCloud2 with fields x, y, z float32 only (frame
``velodyne``) at exactly ``--rate`` Hz (default 10) for ``--duration`` s (default 60), stamped
t0 + k / rate (stamps keep increasing through the loop wraps; the tuple at a wrap mixes the end and
the start of the loop, a jump in place that the tracking re-localises; ``--ping-pong`` plays them
forward, then back, so there is none). For each checkpoint x map
(x threads x pipelined x tracking) it reports, from the node's ``/diagnostics``: scans in, skipped
(dropped from its queue), rejected, poses out, the arrival -> publish latency p50/p95; measured here:
scans lost in transport, poses received, publish -> pose received, the send rate and jitter. The
node does not publish a per-stage breakdown, so the stages are then measured in-process, with the
node stopped: the core ``Localizer`` (``load_localizer`` with the node's parameters) takes the same
CDR messages in the same order at the same stamps, paced at the same rate, through the node's
steps (rclpy deserialise, ``decode``, ``prepare``, ``finish``, the node's pose messages published on
an rclpy publisher); timers wrapped around the estimator's, the database's and the map's methods
split it into decode, BEV, encoder, database, denoiser, registration (scan preparation, hypotheses,
ranking, GICP) and publish (per scan: p50, p95, max over the scans a stage ran for, mean over all
scans), next to the core's own ``Result.timings``, with each node worker's sum against the 1 / rate
budget and the bottleneck named. The header names the CPU model, the CPU affinity (run it under
``taskset`` to time fewer cores) and the thread settings.

    python bench/bench_node.py --clouds-npz ../shared/real/kitti00_full12.npz \\
        --checkpoint ../data/kitti/runs/q0_a/model.pt --map ../data/kitti/maps/q0c.map.npz \\
        --duration 60 --rate 10          # a kitti00_a model and map; --param NAME:=VALUE for more
"""

from __future__ import annotations

import argparse
import sys

from node_replay import main_replay
from node_sweep import main_sweep

from bevdiffloc_ros.procs import REPO_ROOT


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", nargs="*", default=None, choices=["small", "paper"],
                   help="random-init presets to time (default small and paper; none with --clouds-npz)")
    p.add_argument("--checkpoint", nargs="*", default=[],
                   help="trained checkpoints to time as well (labelled by file stem), e.g. the shipped model")
    p.add_argument("--bf16", nargs="*", default=["paper"],
                   help="presets (or checkpoint stems) also timed in bfloat16")
    p.add_argument("--frames", type=int, default=60, help="scans per measurement")
    p.add_argument("--threads", type=int, nargs="+", default=None,
                   help="the node's threads parameter (0 = all cores, light stages on one; default 0 1, "
                        "0 with --clouds-npz)")
    p.add_argument("--pipelined", nargs="+", default=None, choices=["true", "false"],
                   help="the node's pipelined parameter (encode and denoise in two threads; default true "
                        "false, true with --clouds-npz)")
    p.add_argument("--rate", type=float, nargs="*", default=None,
                   help="open-loop input rates, Hz (default 10 20; 10 with --clouds-npz)")
    p.add_argument("--flood-rate", type=float, default=50.0,
                   help="input rate of the saturated measurement, Hz (above what the node can take)")
    p.add_argument("--flood-seconds", type=float, default=8.0, help="length of the saturated measurement, s")
    p.add_argument("--bag", default=str(REPO_ROOT / "bags" / "sample_test"))
    p.add_argument("--map", nargs="+", default=[""],
                   help="the node's map parameter(s): '' = the checkpoint's map, none = the model alone")
    p.add_argument("--tracking", nargs="+", default=["true"], choices=["true", "false"],
                   help="the node's tracking parameter(s), with a map")
    p.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                   help="another node parameter for every case, e.g. --param model_pose:=lookup; repeatable")
    p.add_argument("--clouds-npz", default=None, metavar="PATH",
                   help="replay mode: the clouds of this npz (xyz, offsets), in order, looped, at --rate for "
                        "--duration s, with the per-stage cost per scan (see the module docstring)")
    p.add_argument("--ping-pong", action="store_true",
                   help="replay mode: the clouds forward, then back, looped (a continuous path, no jump in "
                        "place at the wraps; as bench/soak.py plays them)")
    p.add_argument("--duration", type=float, default=60.0, help="replay mode: seconds of input per case")
    p.add_argument("--stages", default="paced", choices=["paced", "fast", "none"],
                   help="replay mode: the in-process stage measurement: paced at --rate, back to back "
                        "(fast), or none")
    args = p.parse_args(argv)
    replay = args.clouds_npz is not None
    defaults = (("presets", ["small", "paper"], []), ("threads", [0, 1], [0]),
                ("pipelined", ["true", "false"], ["true"]), ("rate", [10.0, 20.0], [10.0]))
    for name, normal, in_replay in defaults:
        if getattr(args, name) is None:
            setattr(args, name, in_replay if replay else normal)
    if replay:
        return main_replay(args)
    return main_sweep(args)


if __name__ == "__main__":
    sys.exit(main())
