"""Soak: the localizer node for a long run at sensor rate, tracking, with a forced global step every
minute; its memory, threads, skipped scans and latency over time, as a table and a plot. A benchmark:
it reports and asserts nothing.

    python bench/soak.py                                  # 30 min at 20 Hz, the shipped model and map
    python bench/soak.py --minutes 2 --out out/soak_short

The input is the sample bag's scans played forward then backward, again and again (a continuous path
the track can follow, no jump), stamped at exactly ``--rate`` Hz; every ``--global-every`` s the
``relocalize`` service forces a global step. Every ``--window`` s it records the resident memory
(VmRSS) and thread count (/proc) of the node's process and of the processes it started (the map's
registration process, ``map_process``), each and summed, the scans the node skipped (its /diagnostics
counter), those within ``--after-global`` s of a forced global step counted apart, and the latency
from publishing a scan to receiving its pose here (p50, p95). Writes ``soak.csv``, ``soak.png`` and
``soak.md`` (the summary against the targets: RSS growth after the first minute <= 5 %, no growth in
threads, no skipped scan in tracking, a flat latency) to ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

import numpy as np
from node_feed import NS, Feeder, bag_clouds, stamped, xyz_cdr
from node_report import machine, pct

from bevdiffloc_ros.procs import REPO_ROOT, executable, ros_env, start_process, stop_process

SAMPLE = REPO_ROOT / "bags" / "sample_test"


def proc_status(pid: int) -> tuple[float, int]:
    """(VmRSS MiB, Threads) of a process."""
    rss, threads = float("nan"), -1
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1]) / 1024
        elif line.startswith("Threads:"):
            threads = int(line.split()[1])
    return rss, threads


def children_of(pid: int) -> list[int]:
    """Every process below ``pid`` (its children, theirs...), from /proc/*/stat."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:  # gone meanwhile
                continue
            parent[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def tree_status(pid: int) -> tuple[float, int, float, int]:
    """(RSS MiB, threads) of ``pid`` and its descendants together, then of ``pid`` alone."""
    rss, threads = proc_status(pid)
    total_rss, total_threads = rss, threads
    for c in children_of(pid):
        try:
            r, t = proc_status(c)
        except OSError:
            continue
        total_rss, total_threads = total_rss + r, total_threads + t
    return total_rss, total_threads, rss, threads


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="soak", description=__doc__.split("\n")[0])
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--rate", type=float, default=20.0, help="input rate, Hz")
    p.add_argument("--checkpoint", default="", help="model ('' = the shipped one)")
    p.add_argument("--map", default="", help="the node's map parameter ('' = beside the checkpoint)")
    p.add_argument("--global-every", type=float, default=60.0, help="s between forced global steps")
    p.add_argument("--after-global", type=float, default=1.0,
                   help="s after a forced global step whose skipped scans are counted apart")
    p.add_argument("--window", type=float, default=10.0, help="s per row of the table")
    p.add_argument("--out", type=Path, default=REPO_ROOT / "out" / "soak")
    args = p.parse_args(argv)
    from std_srvs.srv import Trigger

    from bevdiffloc_core.params import checkpoint_path

    args.out.mkdir(parents=True, exist_ok=True)
    clouds = bag_clouds(SAMPLE, 150)  # the sample bag: 150 scans
    templates = [xyz_cdr(c) for c in clouds + clouds[-2:0:-1]]  # forward, then back: no jump
    domain = 60 + os.getpid() % 40
    feeder = Feeder(domain)
    client = feeder.node.create_client(Trigger, "relocalize")
    cmd, where = executable("localizer")
    params = [f"checkpoint:={checkpoint_path(args.checkpoint)}", "tracking:=true", "diagnostics_period:=0.1"]
    params += [f"map:={args.map}"] if args.map else []
    node = start_process(cmd + ["--ros-args"] + sum((["-p", q] for q in params), []), env=ros_env(domain),
                         log_path=args.out / "node.log")
    rows, sent, globals_at, skip_samples = [], {}, [], []
    try:
        def started() -> bool:
            return node.poll() is not None or (feeder.pub.get_subscription_count() > 0
                                               and client.service_is_ready() and "processed" in feeder.diag)

        ready = feeder.spin_until(started, 600)
        if not ready or node.poll() is not None:
            raise RuntimeError(f"localizer did not start (see {args.out / 'node.log'})")
        n = round(args.minutes * 60 * args.rate)
        start = time.perf_counter() + 0.1
        next_global, window_end, window_stamps = args.global_every, args.window, []
        for k in range(n):
            stamp = 10**18 + round(k * NS / args.rate)
            due = start + k / args.rate
            while (now := time.perf_counter()) < due:
                feeder.executor.spin_once(timeout_sec=min(0.005, due - now))
            sent[stamp] = time.perf_counter()
            feeder.pub.publish(stamped(templates[k % len(templates)], stamp))
            window_stamps.append(stamp)
            t = sent[stamp] - start
            skip_samples.append((t, int(feeder.diag.get("skipped", 0))))
            if t >= next_global:
                client.call_async(Trigger.Request())
                globals_at.append(t)
                next_global += args.global_every
            if t >= window_end or k == n - 1:
                rss, threads, node_rss, node_threads = tree_status(node.pid)
                lat = [feeder.received[s] - sent[s] for s in window_stamps if s in feeder.received]
                rows.append({"t_s": round(t, 1), "rss_mib": round(rss, 1), "threads": threads,
                             "node_rss_mib": round(node_rss, 1), "node_threads": node_threads,
                             "skipped_total": int(feeder.diag.get("skipped", 0)),
                             "poses": len(lat), "scans": len(window_stamps),
                             "latency_p50_ms": round(1e3 * pct(lat, 50), 1),
                             "latency_p95_ms": round(1e3 * pct(lat, 95), 1)})
                print(f"soak {t / 60:5.1f} min: RSS {rss:.0f} MiB, {threads} threads, skipped "
                      f"{rows[-1]['skipped_total']}, latency p50 {rows[-1]['latency_p50_ms']} ms",
                      file=sys.stderr, flush=True)
                window_stamps, window_end = [], window_end + args.window
        feeder.spin_until(lambda: False, 2.0)
    finally:
        stop_process(node)
        feeder.close()
    # skipped scans: those within after_global s of a forced global step apart from the others
    after, tracking = 0, 0
    for (_t0, s0), (t1, s1) in zip(skip_samples, skip_samples[1:], strict=False):
        if s1 > s0:
            near = any(0.0 <= t1 - g <= args.after_global for g in globals_at)
            after, tracking = after + near * (s1 - s0), tracking + (not near) * (s1 - s0)
    with (args.out / "soak.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    _plot(rows, globals_at, args.out / "soak.png")
    first = next((r for r in rows if r["t_s"] >= 60.0), rows[0])
    growth = 100.0 * (rows[-1]["rss_mib"] - first["rss_mib"]) / first["rss_mib"]
    half = len(rows) // 2
    text = [f"soak: {where}, {args.minutes:g} min at {args.rate:g} Hz, tracking, a forced global step "
            f"every {args.global_every:g} s; {'; '.join(machine())}",
            "",
            "| measure | value | target |",
            "|---|---|---|",
            f"| RSS after the first minute -> at the end (the node and the processes it started) | "
            f"{first['rss_mib']:.0f} -> {rows[-1]['rss_mib']:.0f} MiB ({growth:+.1f} %) | <= +5 % |",
            f"| of which the node's process | {first['node_rss_mib']:.0f} -> {rows[-1]['node_rss_mib']:.0f} "
            "MiB | |",
            f"| threads at start -> at the end | {rows[0]['threads']} -> {rows[-1]['threads']} | no growth |",
            f"| scans skipped while tracking | {tracking} of {n} | 0 |",
            f"| scans skipped within {args.after_global:g} s of a forced global step | {after} "
            f"({len(globals_at)} global steps) | counted apart |",
            f"| latency p50 first half -> second half | "
            f"{np.median([r['latency_p50_ms'] for r in rows[:max(1, half)]]):.1f} -> "
            f"{np.median([r['latency_p50_ms'] for r in rows[half:]]):.1f} ms | flat |",
            f"| latency p95 (median of the windows) | "
            f"{np.median([r['latency_p95_ms'] for r in rows]):.1f} ms | flat |"]
    (args.out / "soak.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))
    return 0


def _plot(rows: list[dict], globals_at: list[float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r["t_s"] for r in rows]) / 60.0
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True, dpi=110)
    axes[0].plot(t, [r["rss_mib"] for r in rows])
    axes[0].set_ylabel("RSS (MiB)")
    axes[1].plot(t, [r["threads"] for r in rows])
    axes[1].set_ylabel("threads")
    axes[2].plot(t, [r["skipped_total"] for r in rows])
    axes[2].set_ylabel("skipped (total)")
    axes[3].plot(t, [r["latency_p50_ms"] for r in rows], label="p50")
    axes[3].plot(t, [r["latency_p95_ms"] for r in rows], label="p95")
    axes[3].set_ylabel("scan -> pose (ms)")
    axes[3].legend(frameon=False)
    for ax in axes:
        for g in globals_at:
            ax.axvline(g / 60.0, color="0.85", lw=0.8, zorder=0)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("minutes (grey lines: forced global steps)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
