"""``live_demo``: the main job. Localise a bag live through the ROS graph, score it against its ground truth.

What it does (it sets nothing up itself: ``make demo`` builds the venv and the colcon install first):

1. starts the colcon-installed ``localizer`` (``install/bevdiffloc_ros/lib/bevdiffloc_ros/localizer``;
   the venv's console script when there is no install) as a separate process;
2. starts the ``replay`` executable on the bag's cloud topic at the recorded rate, in another process,
   once the localizer subscribes;
3. records every published pose here (a subscriber on ``/pose``) and the node's ``/diagnostics``;
4. prints SR (e_t < 2 m and e_y < 5 deg), mean/median e_t and e_y of the live poses against the bag's
   ground truth (``bevdiffloc_core.evaluate``), writes ``trajectory.png``, ``poses.csv`` and
   ``summary.json`` to ``--out`` (default ``out/demo/``);
5. runs the offline tool's path on the same bag (``bevdiffloc_core.batch.localize_frames`` around the
   node's own ``Localizer``: the same checkpoint, parameters, seed and tuples) and prints its figures
   beside the live ones, with the largest pose difference between the two on the scans both localised.

All processes share an isolated ROS domain (``--domain-id``), discovery limited to this machine and
the Fast DDS shared-memory profile ``config/fastdds_shm.xml`` (large clouds in one piece).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bevdiffloc_ros.procs import REPO_ROOT, executable, ros_env, start_process, stop_process

__all__ = ["DemoError", "LiveRun", "record_live", "offline_poses", "score", "main"]


class DemoError(RuntimeError):
    """The live run could not complete (the message says which process failed and where its log is)."""


@dataclass
class LiveRun:
    """What one live run produced.

    poses: stamp_ns -> (x, y, yaw, covariance (6, 6)) as published (map frame, base frame).
    diagnostics: the node's last /diagnostics key/values. scans: stamps of the bag's clouds.
    localizer: how the localizer was started. wall_s: replay duration.
    """

    poses: dict[int, tuple[float, float, float, np.ndarray]] = field(default_factory=dict)
    verified: set[int] = field(default_factory=set)  # stamps of the poses also on /verified_pose
    diagnostics: dict[str, str] = field(default_factory=dict)
    scans: list[int] = field(default_factory=list)
    localizer: str = ""
    wall_s: float = 0.0
    logs: dict[str, Path] = field(default_factory=dict)


def _tail(path: Path, n: int = 25) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def _bag_scan_stamps(bag: Path) -> tuple[list[int], str]:
    from bevdiffloc_core.bags import BagReader

    with BagReader(bag) as reader:
        return [int(f.stamp_ns) for f in reader], reader.points_topic


def record_live(bag: str | Path, *, checkpoint: str | Path | None, domain_id: int, log_dir: str | Path,
                rate: float = 1.0, threads: int = 0, extra_params: dict | None = None,
                startup_timeout_s: float = 120.0, drain_s: float = 2.0,
                prefer_install: bool = True) -> LiveRun:
    """Replay ``bag`` into a separately started localizer and record its poses (see the module docstring).

    Raises DemoError when a process exits early or the localizer does not come up in time.
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    bag = Path(bag)
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    run = LiveRun()
    run.scans, points_topic = _bag_scan_stamps(bag)
    env = ros_env(domain_id)
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    node = rclpy.create_node("live_demo_recorder", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    last_pose = [time.monotonic()]

    def on_pose(msg) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        q = msg.pose.pose.orientation
        yaw = 2.0 * math.atan2(q.z, q.w)
        yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
        run.poses[stamp] = (msg.pose.pose.position.x, msg.pose.pose.position.y, yaw,
                            np.array(msg.pose.covariance, dtype=np.float64).reshape(6, 6))
        last_pose[0] = time.monotonic()

    def on_verified(msg) -> None:
        run.verified.add(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)

    def on_diag(msg) -> None:
        for status in msg.status:
            if "localizer" in status.name:
                run.diagnostics = {kv.key: kv.value for kv in status.values}

    node.create_subscription(PoseWithCovarianceStamped, "/pose", on_pose,
                             QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(PoseWithCovarianceStamped, "/verified_pose", on_verified,
                             QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, QoSProfile(depth=10))

    def spin_until(pred, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                return False
            executor.spin_once(timeout_sec=0.02)
        return True

    loc_cmd, run.localizer = executable("localizer", prefer_install=prefer_install)
    params = {"checkpoint": str(checkpoint) if checkpoint else "", "threads": int(threads),
              "input_topic": points_topic, "output_topic": "/pose", **(extra_params or {})}
    ros_args = ["--ros-args"]
    for k, v in params.items():
        ros_args += ["-p", f"{k}:={_ros_value(v)}"]
    run.logs = {"localizer": log_dir / "localizer.log", "replay": log_dir / "replay.log"}
    loc = start_process(loc_cmd + ros_args, env=env, log_path=run.logs["localizer"])
    rep = None
    try:
        up = spin_until(lambda: loc.poll() is not None or (node.count_subscribers(points_topic) > 0
                                                           and node.count_publishers("/pose") > 0),
                        startup_timeout_s)
        if loc.poll() is not None or not up:
            what = f"exited with code {loc.returncode}" if loc.poll() is not None else "did not start"
            raise DemoError(f"the localizer ({run.localizer}) {what}; log {run.logs['localizer']}:\n"
                            f"{_tail(run.logs['localizer'])}")
        spin_until(lambda: False, 0.5)  # let both sides finish matching
        rep_cmd, _ = executable("replay", prefer_install=prefer_install)
        rep = start_process(rep_cmd + [str(bag), "--topics", points_topic, "--rate", str(rate), "--quiet",
                                       "--wait-subscribers", "1", "--no-clock"],
                            env=env, log_path=run.logs["replay"])
        t0 = time.monotonic()
        duration = (len(run.scans) / 10.0) / rate + 60.0
        spin_until(lambda: rep.poll() is not None or loc.poll() is not None, duration)
        run.wall_s = time.monotonic() - t0
        if rep.poll() is None or rep.returncode != 0:
            raise DemoError(f"replay failed (code {rep.poll()}); log {run.logs['replay']}:\n"
                            f"{_tail(run.logs['replay'])}")
        if loc.poll() is not None:
            raise DemoError(f"the localizer exited during the run (code {loc.returncode}); log "
                            f"{run.logs['localizer']}:\n{_tail(run.logs['localizer'])}")
        # The last scans are still being processed: wait until no pose came for drain_s.
        last_pose[0] = time.monotonic()
        spin_until(lambda: time.monotonic() - last_pose[0] > drain_s, 30.0)
        spin_until(lambda: False, 1.2)  # one more /diagnostics
    finally:
        if rep is not None:
            stop_process(rep)
        stop_process(loc)
        executor.shutdown()
        node.destroy_node()
        if ctx.ok():
            rclpy.shutdown(context=ctx)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return run


def _ros_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_ros_value(x) for x in v) + "]"
    if isinstance(v, str) and v == "":
        return "''"
    return str(v)


def offline_poses(bag: str | Path, checkpoint: str | Path | None, *, threads: int = 0,
                  extra_params: dict | None = None, progress: bool = True,
                  ) -> dict[int, tuple[float, float, float, np.ndarray, bool]]:
    """What ``bag_to_poses`` gives for ``bag``: stamp_ns -> (x, y, yaw, covariance (6, 6), verified) as
    the node publishes them (base frame in the map frame), with the node's parameters (``extra_params`` as
    given to :func:`record_live`). The same ``Localizer`` as the node, batch size 1.
    """
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.batch import BatchOptions, localize_frames
    from bevdiffloc_core.localizer import load_localizer
    from bevdiffloc_core.params import OFFLINE_PARAMS, LocalizerParams
    from bevdiffloc_core.progress import progress as progress_bar

    given = {k: v for k, v in (extra_params or {}).items() if k in OFFLINE_PARAMS}
    params = LocalizerParams(**{**given, "checkpoint": str(checkpoint or ""), "threads": int(threads)})
    localizer = load_localizer(params)
    out = {}
    with BagReader(bag) as reader:
        frames = progress_bar(reader, total=len(reader), desc="offline", unit="scan", disable=not progress)
        for r in localize_frames(localizer, frames, BatchOptions(batch_size=1)):
            if r.ok:
                out[r.stamp_ns] = (float(r.pose[0]), float(r.pose[1]), float(r.pose[2]), r.covariance,
                                   bool(r.verified))
    return out


def score(bag: str | Path, poses: dict[int, tuple]) -> tuple[dict, np.ndarray, np.ndarray, list[int]]:
    """Errors of ``poses`` (stamp -> (x, y, yaw, ...)) against the bag's ground truth.

    Returns (summary dict of ``evaluate.summarise`` plus ``posed``/``scans``, pred (N, 3), gt (N, 3),
    stamps) over the posed scans that have ground truth.
    """
    from bevdiffloc_core import evaluate
    from bevdiffloc_core.bags import BagReader
    from bevdiffloc_core.geometry import pose2d_of

    pred, gt, stamps = [], [], []
    with BagReader(bag) as reader:
        n = len(reader)
        for stamp in sorted(poses):
            T = reader.pose_at(stamp)
            if T is None:
                continue
            pred.append(poses[stamp][:3])
            gt.append(pose2d_of(T))
            stamps.append(stamp)
    if not pred:
        return {"posed": len(poses), "scans": n}, np.zeros((0, 3)), np.zeros((0, 3)), []
    pred_a, gt_a = np.array(pred, dtype=np.float64), np.array(gt, dtype=np.float64)
    e_t, e_y = evaluate.pose_errors(pred_a, gt_a)
    summary = evaluate.summarise(e_t, e_y).to_dict()
    summary.update(posed=len(poses), scans=n)
    return summary, pred_a, gt_a, stamps


def _fmt_summary(name: str, s: dict) -> str:
    if "sr" not in s:
        return f"{name:8s} {s['posed']:4d}/{s['scans']:<4d}  (no ground truth for the posed scans)"
    return (f"{name:8s} {s['posed']:4d}/{s['scans']:<4d} {s['sr']:7.1f} {s['mean_t']:9.2f} "
            f"{s['median_t']:9.2f} {s['mean_y']:9.2f} {s['median_y']:9.2f}")


def _map_points(checkpoint: Path):
    """The points of the map the localizer verified against (beside the checkpoint), or None."""
    from bevdiffloc_core.mapping.pointmap import PointMap, map_path_for

    path = map_path_for(checkpoint)
    return PointMap.load(path).points if path.is_file() else None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="live_demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--bag", default=str(REPO_ROOT / "bags" / "sample_test"), help="bag to replay")
    p.add_argument("--checkpoint", default=None, help="model checkpoint (default: the shipped model)")
    p.add_argument("--out", default=str(REPO_ROOT / "out" / "demo"), help="output folder")
    p.add_argument("--rate", type=float, default=1.0, help="replay speed factor (1 = recorded rate)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads for the node and the offline run (default 1: robust when the CPU is "
                        "shared with other processes; 0 = torch's default, all cores)")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: from the process id)")
    p.add_argument("--no-offline", action="store_true", help="skip the offline comparison")
    p.add_argument("--no-progress", action="store_true", help="no progress bar for the offline comparison")
    p.add_argument("--venv-localizer", action="store_true",
                   help="run the venv's localizer even when the colcon install exists")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``live_demo``: 0 on success, 2 for a missing bag/checkpoint or a failed process."""
    args = build_parser().parse_args(argv)
    from bevdiffloc_core import evaluate
    from bevdiffloc_core.params import checkpoint_path

    bag = Path(args.bag)
    ckpt = checkpoint_path(args.checkpoint)
    if not bag.exists():
        print(f"live_demo: bag {bag} does not exist (the sample is bags/sample_test; "
              "regenerate it with `make_benchmark --sample-only --out bags/`)", file=sys.stderr)
        return 2
    if not ckpt.is_file():
        print(f"live_demo: checkpoint {ckpt} does not exist; pass --checkpoint or train the shipped model",
              file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    domain = args.domain_id if args.domain_id is not None else 1 + os.getpid() % 100
    print(f"live_demo: replaying {bag} at rate {args.rate} into the localizer (checkpoint {ckpt}), "
          f"ROS_DOMAIN_ID={domain}, shared-memory transport")
    try:
        run = record_live(bag, checkpoint=ckpt, domain_id=domain, log_dir=out, rate=args.rate,
                          threads=args.threads, prefer_install=not args.venv_localizer)
    except DemoError as exc:
        print(f"live_demo: {exc}", file=sys.stderr)
        return 2
    live, pred, gt, stamps = score(bag, run.poses)
    d = run.diagnostics
    print(f"localizer: {run.localizer}")
    print(f"replayed {len(run.scans)} scans in {run.wall_s:.1f} s; node: frames in "
          f"{d.get('frames_in', '?')}, out {d.get('frames_out', '?')}, skipped {d.get('skipped', '?')}, "
          f"substituted {d.get('substituted', '?')}, "
          f"latency p50 {d.get('latency_p50_ms', '?')} ms "
          f"p95 {d.get('latency_p95_ms', '?')} ms")
    header = (f"{'':8s} {'posed':>9s} {'SR %':>7s} {'e_t mean':>9s} {'e_t med':>9s} {'e_y mean':>9s} "
              f"{'e_y med':>9s}")
    lines = [header, _fmt_summary("live", live)]
    result = {"bag": str(bag), "checkpoint": str(ckpt), "live": live, "diagnostics": d,
              "localizer": run.localizer}
    if len(pred):
        e_t, e_y = evaluate.pose_errors(pred, gt)
        verified = np.array([s in run.verified for s in stamps])
        ok = evaluate.success_mask(e_t, e_y)
        live.update(verified=float(100 * verified.mean()),
                    right_when_verified=float(100 * ok[verified].mean()) if verified.any() else float("nan"))
        png = evaluate.plot_trajectory(out / "trajectory.png", gt, pred, e_t, e_y, mode="success",
                                       title=f"live: {bag.name}", verified=verified if run.verified else None,
                                       map_points=_map_points(ckpt))
        result["trajectory_png"] = str(png)
        with open(out / "poses.csv", "w", encoding="utf-8") as f:
            f.write("stamp_ns,x,y,yaw,gt_x,gt_y,gt_yaw,e_t,e_y_deg,verified\n")
            for k, s in enumerate(stamps):
                row = [*pred[k], *gt[k], e_t[k], e_y[k]]
                f.write(f"{s}," + ",".join(f"{v:.5f}" for v in row) + f",{str(bool(verified[k])).lower()}\n")
    if not args.no_offline:
        off = offline_poses(bag, ckpt, threads=args.threads, progress=not args.no_progress)
        offline, _, _, _ = score(bag, off)
        lines.append(_fmt_summary("offline", offline))
        common = sorted(set(off) & set(run.poses))
        diff = max((math.hypot(off[s][0] - run.poses[s][0], off[s][1] - run.poses[s][1]) for s in common),
                   default=float("nan"))
        result.update(offline=offline, common=len(common), max_pose_difference_m=diff)
        lines.append(f"live vs offline: {len(common)} scans localised by both, largest position difference "
                     f"{diff:.4f} m")
        if "verified" in live:
            off_ver = sum(1 for v in off.values() if v[4])
            lines.append(f"verified by the map: live {live['verified']:.1f} % of the posed scans "
                         f"({live['right_when_verified']:.1f} % of them right), "
                         f"offline {100 * off_ver / max(1, len(off)):.1f} %")
    print("\n".join(lines))
    if "trajectory_png" in result:
        print(f"trajectory: {result['trajectory_png']}")
    (out / "summary.json").write_text(json.dumps(result, indent=2, default=float) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
