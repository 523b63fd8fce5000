"""Test errors split by direction: frames on stretches driven in training only the other way vs the rest.

Rebuilds the benchmark's protocol (``make_protocol`` with the config in ``data/synth/benchmark.json``:
routes only, no ray casting) for the per-frame ``opposite`` flags and joins them with the per-frame
CSVs of ``evaluate`` (the model's and the retrieval baseline's). Run from the repository root:
    python docs/results/synth_small/direction_split.py [frames.csv ...]
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np

from bevdiffloc_core.sim.benchmark import BenchmarkConfig, make_protocol

HERE = Path(__file__).resolve().parent


def protocol_flags(path: str = "data/synth/benchmark.json") -> dict[str, np.ndarray]:
    _, seqs = make_protocol(BenchmarkConfig.from_dict(json.load(open(path))["config"]))
    return {s.name: np.asarray(s.opposite, dtype=bool) for s in seqs if s.split == "test"}


def main(argv: list[str]) -> None:
    flags = protocol_flags()
    files = argv or [str(HERE / "frames.csv"), str(HERE / "frames_retrieval.csv")]
    print("| per-frame file | frames | share opposite | SR same / opposite (%) "
          "| median e_t same / opposite (m) | median e_y same / opposite (deg) |")
    print("|---|---:|---:|---:|---:|---:|")
    for f in files:
        rows = list(csv.DictReader(open(f)))
        opp = np.array([flags[r["sequence"]][int(r["index"])] for r in rows])
        et = np.array([float(r["e_t"]) for r in rows])
        ey = np.array([float(r["e_y_deg"]) for r in rows])
        ok = (et < 2) & (ey < 5)
        same = ~opp
        print(f"| {Path(f).name} | {len(rows)} | {opp.mean() * 100:.1f} % | {ok[same].mean() * 100:.1f} / "
              f"{ok[opp].mean() * 100:.1f} | {np.median(et[same]):.1f} / {np.median(et[opp]):.1f} | "
              f"{np.median(ey[same]):.1f} / {np.median(ey[opp]):.1f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
