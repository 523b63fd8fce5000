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
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bevdiffloc_ros.procs import REPO_ROOT, executable, ros_env, start_process, stop_process

NS = 1_000_000_000


def _checkpoint(preset: str, out: Path) -> Path:
    import torch

    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.model.network import BEVDiffLoc
    from bevdiffloc_core.model.posecode import PoseCodec
    from bevdiffloc_core.model.presets import get_preset

    torch.manual_seed(0)
    return save_checkpoint(out / f"random_{preset}.pt", BEVDiffLoc(get_preset(preset)),
                           pose_stats=PoseCodec([0.0, 0.0], [100.0, 100.0]),
                           map_info={"frame_id": "map", "bounds": [-1e4, -1e4, 1e4, 1e4]})


def _clouds(bag: Path, count: int) -> list[np.ndarray]:
    if bag.exists():
        from bevdiffloc_core.bags import BagReader

        with BagReader(bag) as reader:
            pts = [f.points for f in reader]
        return [pts[i % len(pts)] for i in range(count)]
    rng = np.random.default_rng(0)
    return [(rng.normal(size=(30000, 3)) * [20, 20, 2]).astype(np.float32) for _ in range(count)]


class Feeder:
    """Publishes CDR clouds on /points and records poses on /pose (own rclpy context)."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from sensor_msgs.msg import PointCloud2

        os.environ.update(ros_env(domain))
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("bench_feeder", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.pub = self.node.create_publisher(PointCloud2, "/points", qos_profile_sensor_data)
        self.received: dict[int, float] = {}
        self.diag: dict[str, str] = {}
        self.node.create_subscription(PoseWithCovarianceStamped, "/pose", self._on_pose,
                                      QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, QoSProfile(depth=10))

    def _on_pose(self, msg) -> None:
        self.received[msg.header.stamp.sec * NS + msg.header.stamp.nanosec] = time.perf_counter()

    def _on_diag(self, msg) -> None:
        for s in msg.status:
            if "localizer" in s.name:
                self.diag = {kv.key: kv.value for kv in s.values}

    def spin_until(self, pred, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.005)
        return True

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def _run_case(preset: str, precision: str, threads: int, ckpt: Path, clouds, args, domain: int,
              log: Path, pipelined: bool = True, map_: str = "", tracking: bool = True) -> dict:
    from bevdiffloc_core.pointcloud import make_pointcloud2, pointcloud_to_cdr

    feeder = Feeder(domain)
    cmd, _ = executable("localizer")
    params = [f"checkpoint:={ckpt}", f"threads:={threads}", f"precision:={precision}",
              f"pipelined:={'true' if pipelined else 'false'}",
              "diagnostics_period:=0.1", "confidence_threshold:=0.0", "log_period:=1000.0",
              f"map:={map_ or chr(34) * 2}", f"tracking:={'true' if tracking else 'false'}",
              *args.param]
    loc = start_process(cmd + ["--ros-args"] + sum((["-p", p] for p in params), []), env=ros_env(domain),
                        log_path=log)
    result = {"preset": preset, "precision": precision, "threads": threads, "pipelined": pipelined,
              "map": map_ or "(checkpoint's)", "tracking": tracking, "params": " ".join(args.param) or "-"}
    try:
        if not feeder.spin_until(lambda: loc.poll() is not None or (
                feeder.pub.get_subscription_count() > 0 and feeder.node.count_publishers("/pose") > 0), 180):
            raise RuntimeError(f"localizer did not start; see {log}")
        if loc.poll() is not None:
            raise RuntimeError(f"localizer exited ({loc.returncode}); see {log}")
        feeder.spin_until(lambda: "processed" in feeder.diag, 10.0)
        msgs = []
        t0 = 10**18
        for i, pts in enumerate(clouds):
            stamp = t0 + i * NS // 10
            msgs.append((stamp, pointcloud_to_cdr(make_pointcloud2(pts, stamp_ns=stamp))))
        # --- saturated, closed loop
        sent: dict[int, float] = {}
        for k, (stamp, data) in enumerate(msgs):
            if k == 5:
                start = time.perf_counter()
            sent[stamp] = time.perf_counter()
            done_before = int(feeder.diag.get("processed", 0))
            feeder.pub.publish(data)
            if k < 4:  # buffering scans publish nothing: wait for the node's processed count instead
                feeder.spin_until(lambda d=done_before: int(feeder.diag.get("processed", 0)) > d, 60.0)
            elif not feeder.spin_until(lambda s=stamp: s in feeder.received, 60.0):
                break
        done = [s for s, _ in msgs[5:] if s in feeder.received]

        elapsed = feeder.received[done[-1]] - start if done else float("nan")
        result["closed_loop_hz"] = len(done) / elapsed if done else float("nan")
        lat = [feeder.received[s] - sent[s] for s in done]
        result["e2e_p50_ms"] = 1e3 * float(np.percentile(lat, 50)) if lat else float("nan")
        feeder.spin_until(lambda: False, 1.0)
        result["node_p50_ms"] = float(feeder.diag.get("latency_p50_ms", "nan"))
        result["node_p95_ms"] = float(feeder.diag.get("latency_p95_ms", "nan"))
        # --- saturated: open loop above capacity (a fresh stamp range each: the node resets its buffer)
        got_before = len(feeder.received)
        base = t0 + 10**12 * 900
        period = 1.0 / args.flood_rate
        start = time.perf_counter()
        flood = []
        for k in range(max(1, round(args.flood_rate * args.flood_seconds))):
            pts = clouds[k % len(clouds)]
            stamp = base + round(k * NS / args.flood_rate)
            flood.append(stamp)
            feeder.pub.publish(pointcloud_to_cdr(make_pointcloud2(pts, stamp_ns=stamp)))
            due = start + (k + 1) * period
            feeder.spin_until(lambda due=due: time.perf_counter() >= due, 5.0)
        feeder.spin_until(lambda: False, 2.0)
        times = sorted(feeder.received[s] for s in flood if s in feeder.received)
        result["saturated_hz"] = ((len(times) - 1) / (times[-1] - times[0]) if len(times) > 2
                                  else float("nan"))
        result["saturated_out"] = f"{len(feeder.received) - got_before}/{len(flood)}"
        # --- open loop at sensor rates
        for rate in args.rate:
            before = dict(feeder.diag)
            base = t0 + 10**12 * (1 + int(rate))
            got_before = len(feeder.received)
            period = 1.0 / rate
            start = time.perf_counter()
            for k, pts in enumerate(clouds):
                stamp = base + round(k * NS / rate)
                feeder.pub.publish(pointcloud_to_cdr(make_pointcloud2(pts, stamp_ns=stamp)))
                due = start + (k + 1) * period
                feeder.spin_until(lambda due=due: time.perf_counter() >= due, 5.0)
            feeder.spin_until(lambda: False, 2.0)
            posable = len(clouds) - round(0.4 * rate)
            got = len(feeder.received) - got_before
            skipped = int(feeder.diag.get("skipped", 0)) - int(before.get("skipped", 0))
            frames_in = int(feeder.diag.get("frames_in", 0)) - int(before.get("frames_in", 0))
            verified = int(feeder.diag.get("verified", 0)) - int(before.get("verified", 0))
            result[f"open_{rate:g}hz"] = (f"in {frames_in}/{len(clouds)}, out {got}/{posable}, "
                                          f"skipped {skipped}, verified {verified}")
    finally:
        stop_process(loc)
        feeder.close()
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", nargs="*", default=["small", "paper"], choices=["small", "paper"])
    p.add_argument("--checkpoint", nargs="*", default=[],
                   help="trained checkpoints to time as well (labelled by file stem), e.g. the shipped model")
    p.add_argument("--bf16", nargs="*", default=["paper"],
                   help="presets (or checkpoint stems) also timed in bfloat16")
    p.add_argument("--frames", type=int, default=60, help="scans per measurement")
    p.add_argument("--threads", type=int, nargs="+", default=[0, 1],
                   help="the node's threads parameter (0 = all cores, light stages on one)")
    p.add_argument("--pipelined", nargs="+", default=["true", "false"], choices=["true", "false"],
                   help="the node's pipelined parameter (encode and denoise in two threads)")
    p.add_argument("--rate", type=float, nargs="*", default=[10.0, 20.0], help="open-loop input rates, Hz")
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
    args = p.parse_args(argv)
    clouds = _clouds(Path(args.bag), args.frames)
    print(f"bench_node: {len(clouds)} clouds ({np.mean([len(c) for c in clouds]):.0f} points avg), "
          f"CPU cores {os.cpu_count()}, load {os.getloadavg()[0]:.1f}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases = [(preset, None) for preset in args.presets]
        cases += [(Path(c).stem, Path(c)) for c in args.checkpoint]
        for n, (preset, ckpt) in enumerate(cases):
            if ckpt is None:
                ckpt = _checkpoint(preset, tmp)
            elif not ckpt.is_file():
                print(f"bench_node: no checkpoint {ckpt}", file=sys.stderr)
                return 2
            for precision in ["float32"] + (["bfloat16"] if preset in (args.bf16 or []) else []):
                combos = [(t, q == "true", m, tr == "true") for t in args.threads for q in args.pipelined
                          for m in args.map for tr in (args.tracking if m.lower() != "none" else ["true"])]
                for threads, pipe, map_, tracking in combos:
                    domain = 1 + (os.getpid() + 7 * n + len(rows)) % 100
                    try:
                        rows.append(_run_case(preset, precision, threads, ckpt, clouds, args, domain,
                                              tmp / f"{preset}_{precision}_{threads}_{pipe}_{len(rows)}.log",
                                              pipe, map_, tracking))
                    except RuntimeError as exc:
                        print(f"{preset}/{precision}/{threads}: {exc}", file=sys.stderr)
                        return 1
                    print(rows[-1], flush=True)
    keys = ["preset", "precision", "threads", "pipelined", "map", "tracking", "params", "saturated_hz",
            "saturated_out", "closed_loop_hz", "node_p50_ms", "node_p95_ms", "e2e_p50_ms"] + [
        f"open_{r:g}hz" for r in args.rate]
    print("\n| " + " | ".join(keys) + " |\n|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(f"{r[k]:.1f}" if isinstance(r.get(k), float) else str(r.get(k)) for k in keys)
              + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
