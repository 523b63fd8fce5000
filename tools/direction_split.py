"""Test errors split by direction: frames on stretches driven in training only the other way vs the rest.

Rebuilds the benchmark's protocol (``make_protocol`` with the config of its ``benchmark.json``:
routes only, no ray casting) for the per-frame ``opposite`` flags and joins them with per-frame CSVs
of ``evaluate`` (the model's ``frames.csv``, the retrieval baseline's ``frames_retrieval.csv``); a
Markdown table on stdout. From the repository root::

    python -m tools.direction_split --benchmark data/synth/benchmark.json \\
        docs/results/synth_small/frames.csv docs/results/synth_small/frames_retrieval.csv
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from bevdiffloc_core.evaluate import read_frame_csv, success_mask
from bevdiffloc_core.sim.benchmark import make_protocol, read_manifest

__all__ = ["protocol_flags", "split_rows", "main"]

HEADER = (
    "| per-frame file | frames | share opposite | SR same / opposite (%) "
    "| median e_t same / opposite (m) | median e_y same / opposite (deg) "
    "| within 5 m same / opposite (%) | within 10° same / opposite (%) |\n"
    "|---|---:|---:|---:|---:|---:|---:|---:|"
)


def protocol_flags(benchmark_json: str | Path) -> dict[str, np.ndarray]:
    """Test sequence name -> (F,) bool: frame on a stretch that training drove only the other way."""
    cfg, _ = read_manifest(benchmark_json)
    _, seqs = make_protocol(cfg)
    return {s.name: np.asarray(s.opposite, dtype=bool) for s in seqs if s.split == "test"}


def _pct(mask: np.ndarray) -> str:
    return f"{mask.mean() * 100:.1f}" if len(mask) else "-"


def _median(v: np.ndarray) -> str:
    return f"{np.median(v):.1f}" if len(v) else "-"


def split_rows(path: str | Path, flags: dict[str, np.ndarray]) -> str:
    """The table row of one per-frame CSV (columns ``sequence, index, e_t, e_y_deg``).

    ValueError names the file when a row's sequence or frame index is not in the protocol.
    """
    rows = [r for r in read_frame_csv(path) if r.get("e_t") not in (None, "")]
    try:
        opp = np.array([flags[r["sequence"]][int(r["index"])] for r in rows], dtype=bool)
    except (KeyError, IndexError) as exc:
        raise ValueError(f"{path}: frame {exc} is not a test frame of this benchmark; give the "
                         f"benchmark.json the evaluation ran on") from exc
    et = np.array([float(r["e_t"]) for r in rows])
    ey = np.array([float(r["e_y_deg"]) for r in rows])
    ok = success_mask(et, ey)
    same = ~opp
    return (f"| {Path(path).name} | {len(rows)} | {_pct(opp)} % | {_pct(ok[same])} / {_pct(ok[opp])} | "
            f"{_median(et[same])} / {_median(et[opp])} | {_median(ey[same])} / {_median(ey[opp])} | "
            f"{_pct(et[same] < 5)} / {_pct(et[opp] < 5)} | {_pct(ey[same] < 10)} / {_pct(ey[opp] < 10)} |")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tools.direction_split", description=__doc__.split("\n")[0])
    p.add_argument("--benchmark", required=True, help="benchmark.json of the synthetic benchmark")
    p.add_argument("frames", nargs="+", help="per-frame CSVs written by evaluate (frames*.csv)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Print the table to stdout; 0 on success, 2 on bad input (message on stderr)."""
    args = build_parser().parse_args(argv)
    try:
        flags = protocol_flags(args.benchmark)
        rows = [split_rows(f, flags) for f in args.frames]
    except (ValueError, FileNotFoundError) as exc:
        print(f"direction_split: {exc}", file=sys.stderr)
        return 2
    print(HEADER)
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
