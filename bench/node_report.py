"""bench_node's report: the header naming the machine, the replay's table and verdict, the stage
table with each node worker against the 1 / rate budget and the bottleneck, and the preset sweep's
table.

A helper of ``bench/bench_node.py`` (imported with bench/ on the path, as when the script runs).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from node_stages import N_STAGES, STAGE_ROWS


def machine() -> list[str]:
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



def pct(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")



def replay_table(r: dict, n: int, posable: int) -> list[str]:
    """The replay's counts and latencies (``r``: what the replay of ``n`` scans measured, ``posable`` of
    them with a full tuple) and the verdict on skipped scans."""
    d = r["diag"]
    rejected = {k[len("rejected_"):]: v for k, v in d.items() if k.startswith("rejected_") and v}
    lost = n - d.get("frames_in", 0)
    lines = ["",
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
    return lines


def stages_report(rows: list[dict], rate: float, pipelined: bool, paced: bool,
                  threads_note: str) -> list[str]:
    """The in-process stage measurement's heading and table."""
    how = "paced at" if paced else "back to back, stamps of"
    return [f"\nstages (in-process, node stopped; {how} {rate:g} Hz; same messages, order and "
            f"stamps, the node's parameters; {threads_note}):",
            ""] + stage_table(rows, rate, pipelined)


def stage_table(rows: list[dict], rate: float, pipelined: bool) -> list[str]:
    """Each stage's p50 / p95 / max over the scans it ran for and mean over all scans, each node worker's
    mean against the 1 / ``rate`` budget, the outcomes, and the bottleneck with its largest stages."""
    n = len(rows)
    out = ["| stage | measured | scans | p50 ms | p95 ms | max ms | mean ms/scan |",
           "|---|---|---|---|---|---|---|"]
    for label, key, how in STAGE_ROWS:
        vals = [r[key] for r in rows if key in r and (r[key] > 0.0 or key in ("other", "total"))]
        if not vals and key.startswith("core:"):
            continue
        ms = 1e3 * np.array(vals) if vals else np.zeros(0)
        mean = 1e3 * sum(r.get(key, 0.0) for r in rows) / max(n, 1)
        out.append(f"| {label} | {how} | {len(vals)} | {pct(ms, 50):.1f} | {pct(ms, 95):.1f} | "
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
                  for _, key, _ in STAGE_ROWS[:N_STAGES + 1]}
    top = sorted(stage_mean, key=stage_mean.get, reverse=True)[:3]
    mean = 1e3 * sum(r[busiest] for r in rows) / max(n, 1)
    out.append(f"bottleneck: {labels[busiest].strip()}, mean {mean:.1f} ms/scan vs {budget:.0f} ms "
               f"({'over' if mean > budget else 'within'} budget); its largest stages: "
               + ", ".join(f"{labels[k]} {stage_mean[k]:.1f} ms/scan" for k in top))
    return out


def sweep_table(rows: list[dict], rates: list[float]) -> list[str]:
    """The preset sweep's results, one row per case (after a blank line)."""
    keys = ["preset", "precision", "threads", "pipelined", "map", "tracking", "params", "saturated_hz",
            "saturated_out", "closed_loop_hz", "node_p50_ms", "node_p95_ms", "e2e_p50_ms"] + [
        f"open_{r:g}hz" for r in rates]
    cells = [[f"{r[k]:.1f}" if isinstance(r.get(k), float) else str(r.get(k)) for k in keys] for r in rows]
    return ["", "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)] + [
        "| " + " | ".join(row) + " |" for row in cells]
