"""bench_node's replay mode (``--clouds-npz``): the clouds of an npz sent to the node, in order and
looped, at exactly ``--rate`` Hz for ``--duration`` s; the node's counters and latencies, then (with
``--stages``) the per-stage cost of the same messages in-process (see bench_node's docstring).

A helper of ``bench/bench_node.py`` (imported with bench/ on the path, as when the script runs).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from node_feed import NS, Feeder, npz_clouds, random_checkpoint, stamped, xyz_cdr
from node_report import machine, pct, replay_table, stages_report
from node_stages import stage_costs

from bevdiffloc_ros.procs import executable, ros_env, start_process, stop_process


def _node_params(ckpt: Path, threads: int, precision: str, pipelined: bool, map_: str, tracking: bool,
                 extra: list[str]) -> list[str]:
    """The node's -p arguments of a replay case (the node's defaults for everything else)."""
    return [f"checkpoint:={ckpt}", f"threads:={threads}", f"precision:={precision}",
            f"pipelined:={'true' if pipelined else 'false'}", "diagnostics_period:=0.1",
            f"map:={map_ or chr(34) * 2}", f"tracking:={'true' if tracking else 'false'}", *extra]



def _params_of(node_params: list[str]):
    """LocalizerParams from ``NAME:=VALUE`` strings, parsed as ROS parses ``-p`` (YAML values)."""
    import yaml

    from bevdiffloc_core.param_files import check_type
    from bevdiffloc_core.params import LocalizerParams, ParamError

    defaults, values = LocalizerParams(), {}
    for item in node_params:
        name, sep, text = item.partition(":=")
        if not sep or name not in LocalizerParams.names():
            raise ParamError(f"--param {item!r}: expected NAME:=VALUE with NAME one of the node's parameters")
        value = yaml.safe_load(text)
        values[name] = check_type(name, "" if value is None else value, getattr(defaults, name), "--param")
    params = LocalizerParams(**values)
    params.validate()
    return params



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
            data = stamped(templates[k % len(templates)], stamp)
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
            "e2e_ms": (1e3 * pct(e2e, 50), 1e3 * pct(e2e, 95), 1e3 * max(e2e, default=float("nan"))),
            "send_hz": (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else float("nan"),
            "late_ms": (1e3 * pct(lateness, 95), 1e3 * max(lateness, default=float("nan")))}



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
        lines += replay_table(r, n, posable)
        if args.stages != "none":
            paced = args.stages == "paced"
            rows, threads_note = stage_costs(feeder, params, templates, n, rate, base, paced)
            lines += stages_report(rows, rate, params.pipelined, paced, threads_note)
    finally:
        feeder.close()
    return lines


def main_replay(args) -> int:
    clouds, summary = npz_clouds(Path(args.clouds_npz))
    how = "looped"
    if args.ping_pong:  # forward, then back, again and again: a continuous path, as bench/soak.py plays it
        clouds, how = clouds + clouds[-2:0:-1], "forward then back, looped (no jump at the wraps)"
    print(f"bench_node replay: {summary}, fields x y z float32, frame velodyne, {how}")
    for line in machine():
        print(line)
    templates = [xyz_cdr(c) for c in clouds]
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
                ckpt = random_checkpoint(label, tmp)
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
