"""bench_node's preset sweep (the default mode): for each case the node runs as its own process and
gets clouds closed loop, saturated (``--flood-rate``) and open loop at each ``--rate``; one result
row per case (see bench_node's docstring).

A helper of ``bench/bench_node.py`` (imported with bench/ on the path, as when the script runs).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from node_feed import NS, Feeder, bag_clouds, random_checkpoint
from node_report import machine, sweep_table

from bevdiffloc_ros.procs import executable, ros_env, start_process, stop_process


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


def main_sweep(args) -> int:
    """The preset sweep: each case in turn, its result row as it comes, then the table."""
    clouds = bag_clouds(Path(args.bag), args.frames)
    print(f"bench_node: {len(clouds)} clouds ({np.mean([len(c) for c in clouds]):.0f} points avg), "
          f"CPU cores {os.cpu_count()}, load {os.getloadavg()[0]:.1f}")
    for line in machine():
        print(line)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases = [(preset, None) for preset in args.presets]
        cases += [(Path(c).stem, Path(c)) for c in args.checkpoint]
        for n, (preset, ckpt) in enumerate(cases):
            if ckpt is None:
                ckpt = random_checkpoint(preset, tmp)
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
    print("\n".join(sweep_table(rows, args.rate)))
    return 0
