"""bench_node's in-process stage timing (``--stages``): with the node stopped, the core ``Localizer``
takes the node's messages through the node's steps, and :class:`_Timed` wrappers around the
estimator's, the database's and the map's methods split each scan's time into the stages of
:data:`STAGE_ROWS`.

A helper of ``bench/bench_node.py`` (imported with bench/ on the path, as when the script runs).
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np
from node_feed import NS, stamped


class _Timed:
    """Wraps methods of the in-process objects (instance attributes: the node process is untouched) and
    adds each call's seconds to ``acc[stage]`` and ``acc[f"{thread}:{stage}"]`` (``thread``: the node's
    worker the call belongs to). A wrapped call inside another (``localize`` -> ``localize_batch``)
    counts once, for the outer one."""

    def __init__(self) -> None:
        self.acc: dict[str, float] = {}
        self.thread = "1"
        self.main = threading.get_ident()
        self.side: dict[str, list[float]] = {}  # calls on other threads (the model check's), by stage
        self._local = threading.local()

    def wrap(self, obj, method: str, stage: str) -> None:
        if obj is None or not callable(getattr(obj, method, None)):
            return
        fn = getattr(obj, method)

        def timed(*a, **kw):
            depth = getattr(self._local, "depth", 0)
            if depth:
                return fn(*a, **kw)
            self._local.depth = 1
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                dt = time.perf_counter() - t0
                self._local.depth = 0
                if threading.get_ident() != self.main:  # not this scan's: the check's own thread
                    self.side.setdefault(stage, []).append(dt)
                else:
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
N_STAGES = [key for _, key, _ in STAGE_ROWS].index("other")  # the rows before "other": the timed stages


def stage_costs(feeder, params, templates, n, rate, base, paced: bool) -> tuple[list[dict], str]:
    """Per-scan stage seconds of the core Localizer on the node's messages, stamps and order."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the node (before torch loads)
    import gc

    import torch
    from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    from bevdiffloc_core.localizer import POSE, Result, load_localizer
    from bevdiffloc_ros.messages import hypotheses_message, pose_message

    # the registration's parts are timed where they run: in this process (map_process false), so each
    # stage's time is its own call's; the node's own figures (bench_node's table) use its parameters
    params = params.replace(map_process=False)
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
    from bevdiffloc_core.mapping import stage as stage_module

    hypotheses_of = stage_module.hypotheses_of
    timer.wrap(stage_module, "hypotheses_of", "reg_hyps")
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {k: feeder.node.create_publisher(t, f"/bench_stages/{k}", reliable)
            for k, t in (("pose", PoseWithCovarianceStamped), ("verified_pose", PoseWithCovarianceStamped),
                         ("hypotheses", PoseArray))}
    rows = []
    start = time.perf_counter() + 0.1
    try:
        for k in range(n):
            stamp = base + round(k * NS / rate)
            data = stamped(templates[k % len(templates)], stamp)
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
                pose = pose_message(res, params.map_frame)
                pubs["pose"].publish(pose)
                if res.verified:
                    pubs["verified_pose"].publish(pose)
                if res.hypotheses is not None:
                    pubs["hypotheses"].publish(hypotheses_message(res, params.map_frame))
            t5 = time.perf_counter()
            row = dict(timer.acc, deserialise=t1 - t0, read_xyz=t2 - t1, publish=t5 - t4, total=t5 - t0,
                       thread1=t3 - t0, thread2=t5 - t3, kind=res.kind, mode=res.mode)
            row.update({"1:deserialise": t1 - t0, "1:read_xyz": t2 - t1, "2:publish": t5 - t4})
            stages = [key for _, key, _ in STAGE_ROWS[:N_STAGES]]
            for pre, wall in (("1:", t3 - t0), ("2:", t5 - t3)):  # what no timer covers, per worker
                row[pre + "other"] = wall - sum(row.get(pre + key, 0.0) for key in stages)
            row["other"] = row["1:other"] + row["2:other"]
            row.update({f"core:{key}": v for key, v in res.timings.items()})
            rows.append(row)
    finally:
        stage_module.hypotheses_of = hypotheses_of
        for pub in pubs.values():
            feeder.node.destroy_publisher(pub)
    note = f"in-process torch threads {torch.get_num_threads()}, estimator threads {est.threads}"
    if timer.side:
        note += ("; on the model check's own thread (model_check_delay, not in the rows), per call p50: "
                 + ", ".join(f"{k} {1e3 * np.median(v):.1f} ms x {len(v)}" for k, v in timer.side.items()))
    return rows, note

