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
the start of the loop, a jump in place that the tracking re-localises). For each checkpoint x map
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
import os
import struct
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


# ---------------------------------------------------------------------------------------------- replay mode
def _machine() -> list[str]:
    """Header lines: the CPU model, the cores this process may use, the thread settings, the load."""
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:
        cpus = list(range(os.cpu_count() or 1))
    env = ", ".join(f"{k}={os.environ.get(k, '(unset)')}"
                    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OMP_WAIT_POLICY"))
    return [f"CPU: {model}, {os.cpu_count()} logical cores, this process (and the node it starts) may use "
            f"{len(cpus)}: {cpus}; load average {os.getloadavg()[0]:.2f}",
            f"threads: {env}"]


def _npz_clouds(path: Path) -> tuple[list[np.ndarray], str]:
    """The scans of an npz (``xyz`` (N, 3) metres, ``offsets``), x y z float32, and a one-line summary."""
    with np.load(path) as d:
        xyz, offsets = np.asarray(d["xyz"], dtype=np.float32), np.asarray(d["offsets"], dtype=np.int64)
        ids = d["keyframe"] if "keyframe" in d.files else np.arange(len(offsets) - 1)
    clouds = [np.ascontiguousarray(xyz[a:b]) for a, b in zip(offsets[:-1], offsets[1:], strict=True)]
    ids = np.asarray(ids)
    sizes = [len(c) for c in clouds]
    return clouds, (f"{len(clouds)} clouds from {path} (key frames {ids.min()}-{ids.max()}), "
                    f"{np.mean(sizes):,.0f} points avg ({min(sizes):,}-{max(sizes):,})")


def _xyz_cdr(points: np.ndarray) -> bytes:
    """CDR of a PointCloud2 with fields x, y, z float32 only (point_step 12), frame ``velodyne``, stamp 0."""
    from bevdiffloc_core.pointcloud import POINTCLOUD2_MSGTYPE, TYPESTORE, pointcloud_to_cdr

    t = TYPESTORE.types
    field_type = t["sensor_msgs/msg/PointField"]
    pts = np.ascontiguousarray(points, dtype="<f4")
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                      frame_id="velodyne")
    fields = [field_type(name=n, offset=4 * k, datatype=field_type.FLOAT32, count=1)
              for k, n in enumerate("xyz")]
    msg = t[POINTCLOUD2_MSGTYPE](header=header, height=1, width=len(pts), fields=fields, is_bigendian=False,
                                 point_step=12, row_step=12 * len(pts), data=pts.view(np.uint8).reshape(-1),
                                 is_dense=bool(np.isfinite(pts).all()))
    data = pointcloud_to_cdr(msg)
    if data[:2] != b"\x00\x01":  # CDR little endian: header.stamp (int32 sec, uint32 nanosec) at bytes 4-11
        raise RuntimeError(f"unexpected CDR encapsulation {data[:4]!r}")
    return data


def _stamped(template: bytes, stamp_ns: int) -> bytes:
    """The CDR message ``template`` with its header stamp set to ``stamp_ns``."""
    buf = bytearray(template)
    struct.pack_into("<iI", buf, 4, *divmod(int(stamp_ns), NS))
    return bytes(buf)


def _node_params(ckpt: Path, threads: int, precision: str, pipelined: bool, map_: str, tracking: bool,
                 extra: list[str]) -> list[str]:
    """The node's -p arguments of a replay case (the node's defaults for everything else)."""
    return [f"checkpoint:={ckpt}", f"threads:={threads}", f"precision:={precision}",
            f"pipelined:={'true' if pipelined else 'false'}", "diagnostics_period:=0.1",
            f"map:={map_ or chr(34) * 2}", f"tracking:={'true' if tracking else 'false'}", *extra]


def _params_of(node_params: list[str]):
    """LocalizerParams from ``NAME:=VALUE`` strings, parsed as ROS parses ``-p`` (YAML values)."""
    import yaml

    from bevdiffloc_core.params import LocalizerParams, ParamError, _check_type

    defaults, values = LocalizerParams(), {}
    for item in node_params:
        name, sep, text = item.partition(":=")
        if not sep or name not in LocalizerParams.names():
            raise ParamError(f"--param {item!r}: expected NAME:=VALUE with NAME one of the node's parameters")
        value = yaml.safe_load(text)
        values[name] = _check_type(name, "" if value is None else value, getattr(defaults, name), "--param")
    params = LocalizerParams(**values)
    params.validate()
    return params


def _pct(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def _replay_node(feeder, cmd, node_params, templates, n, rate, base, domain, log) -> dict:
    """Run the node on ``n`` scans at ``rate`` Hz (open loop); its counters and what arrived here."""
    loc = start_process(cmd + ["--ros-args"] + sum((["-p", p] for p in node_params), []), env=ros_env(domain),
                        log_path=log)
    try:
        if not feeder.spin_until(lambda: loc.poll() is not None or (
                feeder.pub.get_subscription_count() > 0 and feeder.node.count_publishers("/pose") > 0), 300):
            raise RuntimeError("localizer did not start")
        if loc.poll() is not None:
            raise RuntimeError(f"localizer exited ({loc.returncode})")
        feeder.spin_until(lambda: "processed" in feeder.diag, 10.0)
        feeder.spin_until(lambda: False, 1.0)  # discovery settles
        before = dict(feeder.diag)
        sent: dict[int, float] = {}
        lateness = []
        start = time.perf_counter() + 0.1
        for k in range(n):
            stamp = base + round(k * NS / rate)
            data = _stamped(templates[k % len(templates)], stamp)
            due = start + k / rate
            while (now := time.perf_counter()) < due:
                feeder.executor.spin_once(timeout_sec=min(0.005, due - now))
            sent[stamp] = time.perf_counter()
            feeder.pub.publish(data)
            lateness.append(sent[stamp] - due)
        end = time.perf_counter()

        def settled() -> bool:
            d = feeder.diag
            return (int(d.get("frames_in", 0)) - int(before.get("frames_in", 0)) >= n
                    and int(d.get("processed", 0)) + int(d.get("skipped", 0)) >= int(d.get("frames_in", 0))
                    and int(d.get("tuples_done", 0)) >= int(d.get("tuples_ready", 0)))

        feeder.spin_until(lambda: time.perf_counter() > end + 1.0 and settled(), 60.0)
        feeder.spin_until(lambda: False, 1.0)  # the last poses and a fresh diagnostics message
        if loc.poll() is not None:
            raise RuntimeError(f"localizer exited ({loc.returncode}) during the replay")
        after = dict(feeder.diag)
    finally:
        stop_process(loc)
    not_counts = ("latency_p50_ms", "latency_p95_ms", "last_confidence", "last_mode", "last_inlier_ratio")
    delta = {k: int(after.get(k, 0)) - int(before.get(k, 0)) for k in after if k not in not_counts}
    got = [s for s in sent if s in feeder.received]
    e2e = [feeder.received[s] - sent[s] for s in got]
    times = np.array(sorted(sent.values()))
    return {"diag": delta, "latency_p50_ms": float(after.get("latency_p50_ms", "nan")),
            "latency_p95_ms": float(after.get("latency_p95_ms", "nan")), "received": len(got),
            "e2e_ms": (1e3 * _pct(e2e, 50), 1e3 * _pct(e2e, 95), 1e3 * max(e2e, default=float("nan"))),
            "send_hz": (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else float("nan"),
            "late_ms": (1e3 * _pct(lateness, 95), 1e3 * max(lateness, default=float("nan")))}


class _Timed:
    """Wraps methods of the in-process objects (instance attributes: the node process is untouched) and
    adds each call's seconds to ``acc[stage]`` and ``acc[f"{thread}:{stage}"]`` (``thread``: the node's
    worker the call belongs to). A wrapped call inside another (``localize`` -> ``localize_batch``)
    counts once, for the outer one."""

    def __init__(self) -> None:
        self.acc: dict[str, float] = {}
        self.thread = "1"
        self._depth = 0

    def wrap(self, obj, method: str, stage: str) -> None:
        if obj is None or not callable(getattr(obj, method, None)):
            return
        fn = getattr(obj, method)

        def timed(*a, **kw):
            if self._depth:
                return fn(*a, **kw)
            self._depth += 1
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                dt = time.perf_counter() - t0
                self._depth -= 1
                for key in (stage, f"{self.thread}:{stage}"):
                    self.acc[key] = self.acc.get(key, 0.0) + dt

        setattr(obj, method, timed)


# (row label, key, how it was measured); in-process rows do not overlap, and sum to "total"
STAGE_ROWS = [
    ("decode: CDR -> PointCloud2 (rclpy deserialize_message)", "deserialise", "in-process, timer"),
    ("decode: PointCloud2 -> xyz (Localizer.decode)", "read_xyz", "in-process, timer"),
    ("BEV image (Estimator.bev)", "bev", "in-process, wrapped"),
    ("encode: CNN + ViT, 4 turns (Estimator.encode_images)", "encoder", "in-process, wrapped"),
    ("database lookup (FeatureDatabase query/merge/turns)", "database", "in-process, wrapped"),
    ("denoiser (Estimator.localize)", "denoiser", "in-process, wrapped"),
    ("registration: scan prep (MapMatcher.prepare)", "reg_prepare", "in-process, wrapped"),
    ("registration: hypotheses from model + database (hypotheses_of)", "reg_hyps", "in-process, wrapped"),
    ("registration: hypothesis ranking (MapVerifier.ranked)", "reg_rank", "in-process, wrapped"),
    ("registration: GICP (MapMatcher.register)", "reg_gicp", "in-process, wrapped"),
    ("publish: pose messages + rclpy publish", "publish", "in-process, timer"),
    ("other (checks, tuple buffer, choice, covariance)", "other", "in-process, total - the rows above"),
    ("total per scan", "total", "in-process, timer"),
    ("  node thread 1: decode + prepare (encoder worker)", "thread1", "in-process, timer"),
    ("  node thread 2: finish + publish (denoiser worker)", "thread2", "in-process, timer"),
    ("core Result.timings: check", "core:check", "in-process, Result.timings"),
    ("core Result.timings: encode (BEV + encoder + database + buffer)", "core:encode",
     "in-process, Result.timings"),
    ("core Result.timings: localize (model)", "core:localize", "in-process, Result.timings"),
    ("core Result.timings: neighbours (global mode)", "core:neighbours", "in-process, Result.timings"),
    ("core Result.timings: track (registration from the track)", "core:track", "in-process, Result.timings"),
    ("core Result.timings: verify (global step + choice)", "core:verify", "in-process, Result.timings"),
]
_N_STAGES = [key for _, key, _ in STAGE_ROWS].index("other")  # the rows before "other": the timed stages


def _stage_costs(feeder, params, templates, n, rate, base, paced: bool) -> tuple[list[dict], str]:
    """Per-scan stage seconds of the core Localizer on the node's messages, stamps and order."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the node (before torch loads)
    import gc
    from types import SimpleNamespace

    import torch
    from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    from bevdiffloc_core.localizer import POSE, Result, load_localizer
    from bevdiffloc_ros.localizer import LocalizerNode

    loc = load_localizer(params)
    if params.warmup:
        loc.warmup()
    gc.collect()
    gc.freeze()  # as the node, after its warm-up
    est = loc.estimator
    timer = _Timed()
    timer.wrap(est, "bev", "bev")
    timer.wrap(est, "encode_images", "encoder")
    timer.wrap(est, "localize", "denoiser")
    timer.wrap(est, "localize_batch", "denoiser")
    db = getattr(est, "database", None)
    for m in ("query", "merge_turns", "turn_poses", "neighbours"):
        timer.wrap(db, m, "database")
    if loc.verifier is not None:
        timer.wrap(loc.verifier.matcher, "prepare", "reg_prepare")
        timer.wrap(loc.verifier.matcher, "register", "reg_gicp")
        timer.wrap(loc.verifier, "ranked", "reg_rank")
    from bevdiffloc_core.mapping import verifier as verifier_module  # _map_pose imports it at each call

    hypotheses_of = verifier_module.hypotheses_of
    timer.wrap(verifier_module, "hypotheses_of", "reg_hyps")
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {k: feeder.node.create_publisher(t, f"/bench_stages/{k}", reliable)
            for k, t in (("pose", PoseWithCovarianceStamped), ("verified_pose", PoseWithCovarianceStamped),
                         ("hypotheses", PoseArray))}
    shim = SimpleNamespace(_pose_type=PoseWithCovarianceStamped, _pose_array_type=PoseArray, params=params)
    rows = []
    start = time.perf_counter() + 0.1
    try:
        for k in range(n):
            stamp = base + round(k * NS / rate)
            data = _stamped(templates[k % len(templates)], stamp)
            if paced:
                time.sleep(max(0.0, start + k / rate - time.perf_counter()))
            timer.acc.clear()
            timer.thread = "1"
            t0 = time.perf_counter()
            msg = deserialize_message(data, PointCloud2)
            t1 = time.perf_counter()
            frame = loc.decode(msg, k)
            t2 = time.perf_counter()
            out = frame if isinstance(frame, Result) else loc.prepare(frame)
            t3 = time.perf_counter()
            timer.thread = "2"
            res = loc.finish(out)
            t4 = time.perf_counter()
            if res.kind == POSE:
                pose = LocalizerNode._pose_message(shim, res)
                pubs["pose"].publish(pose)
                if res.verified:
                    pubs["verified_pose"].publish(pose)
                if res.hypotheses is not None:
                    pubs["hypotheses"].publish(LocalizerNode._hypotheses_message(shim, res))
            t5 = time.perf_counter()
            row = dict(timer.acc, deserialise=t1 - t0, read_xyz=t2 - t1, publish=t5 - t4, total=t5 - t0,
                       thread1=t3 - t0, thread2=t5 - t3, kind=res.kind, mode=res.mode)
            row.update({"1:deserialise": t1 - t0, "1:read_xyz": t2 - t1, "2:publish": t5 - t4})
            stages = [key for _, key, _ in STAGE_ROWS[:_N_STAGES]]
            for pre, wall in (("1:", t3 - t0), ("2:", t5 - t3)):  # what no timer covers, per worker
                row[pre + "other"] = wall - sum(row.get(pre + key, 0.0) for key in stages)
            row["other"] = row["1:other"] + row["2:other"]
            row.update({f"core:{key}": v for key, v in res.timings.items()})
            rows.append(row)
    finally:
        verifier_module.hypotheses_of = hypotheses_of
        for pub in pubs.values():
            feeder.node.destroy_publisher(pub)
    return rows, f"in-process torch threads {torch.get_num_threads()}, estimator threads {est.threads}"


def _stage_table(rows: list[dict], rate: float, pipelined: bool) -> list[str]:
    n = len(rows)
    out = ["| stage | measured | scans | p50 ms | p95 ms | max ms | mean ms/scan |",
           "|---|---|---|---|---|---|---|"]
    for label, key, how in STAGE_ROWS:
        vals = [r[key] for r in rows if key in r and (r[key] > 0.0 or key in ("other", "total"))]
        if not vals and key.startswith("core:"):
            continue
        ms = 1e3 * np.array(vals) if vals else np.zeros(0)
        mean = 1e3 * sum(r.get(key, 0.0) for r in rows) / max(n, 1)
        out.append(f"| {label} | {how} | {len(vals)} | {_pct(ms, 50):.1f} | {_pct(ms, 95):.1f} | "
                   f"{ms.max() if len(ms) else float('nan'):.1f} | {mean:.1f} |")
    budget = 1e3 / rate
    out.append("")
    for key in ("thread1", "thread2", "total"):
        over = sum(1e3 * r[key] > budget for r in rows)
        mean = 1e3 * sum(r[key] for r in rows) / max(n, 1)
        out.append(f"{key}: mean {mean:.1f} ms/scan, {over}/{n} scans over the {budget:.0f} ms budget of "
                   f"{rate:g} Hz")
    modes: dict[str, int] = {}
    for r in rows:
        m = r["mode"] or r["kind"]
        modes[m] = modes.get(m, 0) + 1
    out.append("in-process outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(modes.items())))
    # the bottleneck: the busiest of the node's workers (one worker when not pipelined), and its largest stage
    threads = ("thread1", "thread2") if pipelined else ("total",)
    busiest = max(threads, key=lambda key: sum(r[key] for r in rows))
    prefixes = {"thread1": ("1:",), "thread2": ("2:",), "total": ("1:", "2:")}[busiest]
    labels = {key: label for label, key, _ in STAGE_ROWS}
    stage_mean = {key: 1e3 * sum(r.get(pre + key, 0.0) for r in rows for pre in prefixes) / max(n, 1)
                  for _, key, _ in STAGE_ROWS[:_N_STAGES + 1]}
    top = sorted(stage_mean, key=stage_mean.get, reverse=True)[:3]
    mean = 1e3 * sum(r[busiest] for r in rows) / max(n, 1)
    out.append(f"bottleneck: {labels[busiest].strip()}, mean {mean:.1f} ms/scan vs {budget:.0f} ms "
               f"({'over' if mean > budget else 'within'} budget); its largest stages: "
               + ", ".join(f"{labels[k]} {stage_mean[k]:.1f} ms/scan" for k in top))
    return out


def _run_replay(label: str, ckpt: Path, precision: str, threads: int, pipelined: bool, map_: str,
                tracking: bool, rate: float, templates: list[bytes], args, domain: int,
                log: Path) -> list[str]:
    node_params = _node_params(ckpt, threads, precision, pipelined, map_, tracking, args.param)
    params = _params_of(node_params)  # fails early on a bad --param
    n = max(1, round(args.duration * rate))
    base = 10**18
    posable = max(0, n - round(2 * params.tuple_spacing * rate))
    cmd, where = executable("localizer")
    lines = [f"\n## {label}, {precision}, threads {threads}, pipelined {pipelined}, "
             f"map {map_ or '(checkpoint)'}, tracking {tracking}, {rate:g} Hz x {args.duration:g} s = "
             f"{n} scans"
             + (f", params {' '.join(args.param)}" if args.param else ""),
             f"node: {where}; node parameters: {' '.join(node_params)}"]
    feeder = Feeder(domain)
    try:
        try:
            r = _replay_node(feeder, cmd, node_params, templates, n, rate, base, domain, log)
        except RuntimeError as exc:
            tail = log.read_text(errors="replace")[-3000:] if log.is_file() else ""
            raise RuntimeError(f"{exc}; node log tail:\n{tail}") from exc
        d = r["diag"]
        rejected = {k[len("rejected_"):]: v for k, v in d.items() if k.startswith("rejected_") and v}
        lost = n - d.get("frames_in", 0)
        lines += ["",
                  "| measure | value | measured |", "|---|---|---|",
                  f"| scans sent | {n} ({r['send_hz']:.3f} Hz; late vs schedule p95 "
                  f"{r['late_ms'][0]:.1f} ms, max {r['late_ms'][1]:.1f} ms) | bench |",
                  f"| scans received by the node | {d.get('frames_in', 0)} (lost in transport {lost}) | "
                  f"node /diagnostics frames_in |",
                  f"| scans skipped by the node (queue full) | {d.get('skipped', 0)} | "
                  "node /diagnostics skipped |",
                  f"| scans processed | {d.get('processed', 0)} (buffering {d.get('buffering', 0)}, rejected "
                  f"{sum(rejected.values())}{' ' + str(rejected) if rejected else ''}) | node /diagnostics |",
                  f"| poses published | {d.get('frames_out', 0)} of {posable} with a full tuple (verified "
                  f"{d.get('verified', 0)}, unverified {d.get('unverified', 0)}, tracking "
                  f"{d.get('tracking', 0)}, global steps {d.get('global_steps', 0)}, substituted "
                  f"{d.get('substituted', 0)}) | "
                  f"node /diagnostics |",
                  f"| poses received | {r['received']} | bench |",
                  f"| arrival -> publish latency p50 / p95 | {r['latency_p50_ms']:.1f} / "
                  f"{r['latency_p95_ms']:.1f} ms | node /diagnostics |",
                  "| publish -> pose received p50 / p95 / max | "
                  + " / ".join(f"{v:.1f}" for v in r["e2e_ms"]) + " ms | bench |"]
        skipped = d.get("skipped", 0) + lost
        lines.append(f"\nverdict: {'NO scan skipped' if skipped == 0 else f'{skipped} scans SKIPPED'} "
                     f"({d.get('skipped', 0)} by the node, {lost} lost in transport)")
        if args.stages != "none":
            paced = args.stages == "paced"
            rows, threads_note = _stage_costs(feeder, params, templates, n, rate, base, paced)
            how = "paced at" if paced else "back to back, stamps of"
            lines += [f"\nstages (in-process, node stopped; {how} {rate:g} Hz; same messages, order and "
                      f"stamps, the node's parameters; {threads_note}):",
                      ""] + _stage_table(rows, rate, params.pipelined)
    finally:
        feeder.close()
    return lines


def _main_replay(args) -> int:
    clouds, summary = _npz_clouds(Path(args.clouds_npz))
    print(f"bench_node replay: {summary}, fields x y z float32, frame velodyne, looped")
    for line in _machine():
        print(line)
    templates = [_xyz_cdr(c) for c in clouds]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases = [(preset, None) for preset in args.presets]
        cases += [(Path(c).stem, Path(c)) for c in args.checkpoint]
        if not cases:
            print("bench_node: --clouds-npz needs --checkpoint (or --presets)", file=sys.stderr)
            return 2
        n = 0
        for label, ckpt in cases:
            if ckpt is None:
                ckpt = _checkpoint(label, tmp)
            elif not ckpt.is_file():
                print(f"bench_node: no checkpoint {ckpt}", file=sys.stderr)
                return 2
            precisions = ["float32"] + (["bfloat16"] if label in (args.bf16 or []) else [])
            combos = [(q, t, pipe, m, tr, rate) for q in precisions for t in args.threads
                      for pipe in args.pipelined for m in args.map
                      for tr in (args.tracking if m.lower() != "none" else ["true"]) for rate in args.rate]
            for precision, threads, pipe, map_, tracking, rate in combos:
                domain = 1 + (os.getpid() + 7 * n) % 100
                try:
                    lines = _run_replay(label, ckpt, precision, threads, pipe == "true", map_,
                                        tracking == "true", rate, templates, args, domain,
                                        tmp / f"replay_{n}.log")
                except (RuntimeError, ValueError) as exc:
                    print(f"{label}/{precision}/{threads}: {exc}", file=sys.stderr)
                    return 1
                n += 1
                print("\n".join(lines), flush=True)
    return 0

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
        return _main_replay(args)
    clouds = _clouds(Path(args.bag), args.frames)
    print(f"bench_node: {len(clouds)} clouds ({np.mean([len(c) for c in clouds]):.0f} points avg), "
          f"CPU cores {os.cpu_count()}, load {os.getloadavg()[0]:.1f}")
    for line in _machine():
        print(line)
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
