"""Result tables (paper Tables I-II layout, Markdown) and the per-frame CSV of an evaluation."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .metrics import SR_POSITION_M, SR_YAW_DEG, Summary

__all__ = ["markdown_table", "detail_table", "FRAME_CSV_FIELDS", "write_frame_csv", "read_frame_csv"]


def markdown_table(
    results: Mapping[str, Mapping[str, Summary]],
    sequences: Sequence[str] | None = None,
    *,
    overall: bool = True,
    median: bool = False,
) -> str:
    """Markdown table shaped like the paper's Tables I-II.

    results: method name -> (sequence name -> Summary); an entry "overall" (if present) is the pooled one.
    One row per method; for each sequence two columns: SR (%) and e_t (m) / e_y (deg) (means, or
    medians with median=True). The best SR and the lowest errors of each column are in bold.
    """
    if not results:
        raise ValueError("markdown_table: no results given")
    if sequences is None:
        first = next(iter(results.values()))
        sequences = [s for s in first if s != "overall"]
    cols = list(sequences) + (["overall"] if overall else [])
    for method, per_seq in results.items():
        missing = [c for c in cols if c not in per_seq]
        if missing:
            raise ValueError(f"markdown_table: method {method!r} has no result for {missing}")
    key_t, key_y = ("median_t", "median_y") if median else ("mean_t", "mean_y")
    best = {}
    for c in cols:
        best[c] = (
            max(r[c].sr for r in results.values()),
            min(getattr(r[c], key_t) for r in results.values()),
            min(getattr(r[c], key_y) for r in results.values()),
        )

    def bold(text: str, flag: bool) -> str:
        return f"**{text}**" if flag and len(results) > 1 else text

    stat = "median" if median else "mean"
    head = "| Method | " + " | ".join(f"{c} SR (%) | {c} e_t (m) / e_y (°)" for c in cols) + " |"
    rule = "|---|" + "---:|---:|" * len(cols)
    lines = [f"<!-- {stat} errors; SR at {SR_POSITION_M:g} m and {SR_YAW_DEG:g}° -->", head, rule]
    for method, per_seq in results.items():
        cells = []
        for c in cols:
            s = per_seq[c]
            b_sr, b_t, b_y = best[c]
            t, y = getattr(s, key_t), getattr(s, key_y)
            cells.append(bold(f"{s.sr:.1f}", s.sr == b_sr))
            cells.append(f"{bold(f'{t:.2f}', t == b_t)} / {bold(f'{y:.2f}', y == b_y)}")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def detail_table(per_seq: Mapping[str, Summary]) -> str:
    """Markdown table of every metric for one method: rows = sequences (and overall)."""
    lines = [
        "| Sequence | frames | SR (%) | mean e_t (m) | median e_t (m) | mean e_y (°) | median e_y (°) "
        "| inside 95 % ellipse (%) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, s in per_seq.items():
        calib = "–" if s.calib95 is None else f"{s.calib95:.1f}"
        lines.append(
            f"| {name} | {s.frames} | {s.sr:.1f} | {s.mean_t:.3f} | {s.median_t:.3f} | "
            f"{s.mean_y:.3f} | {s.median_y:.3f} | {calib} |"
        )
    return "\n".join(lines) + "\n"


FRAME_CSV_FIELDS = (
    "sequence",
    "index",
    "stamp_ns",
    "gt_x",
    "gt_y",
    "gt_yaw",
    "pred_x",
    "pred_y",
    "pred_yaw",
    "e_t",
    "e_y_deg",
    "success",
    "confidence",
    "cov_xx",
    "cov_xy",
    "cov_yy",
    "cov_yawyaw",
    "inside95",
)


def write_frame_csv(path, rows: Sequence[Mapping]) -> Path:
    """Write per-frame records (dicts with the keys of FRAME_CSV_FIELDS; missing keys left empty)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FRAME_CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k, "")) for k in FRAME_CSV_FIELDS})
    return path


def _fmt(v):
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.6g}"
    return v


def read_frame_csv(path) -> list[dict]:
    """Read a per-frame CSV written by `write_frame_csv` (numbers parsed; sequence kept as text)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"per-frame CSV {path} not found; write it with `evaluate --out DIR`")
    out = []
    with path.open() as f:
        for r in csv.DictReader(f):
            rec = {}
            for k, v in r.items():
                if k == "sequence" or v == "":
                    rec[k] = v
                elif k in ("index", "stamp_ns", "success", "inside95"):
                    rec[k] = int(v)
                else:
                    rec[k] = float(v)
            out.append(rec)
    return out
