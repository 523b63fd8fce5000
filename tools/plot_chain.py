"""Learning curve of a chain of training runs (a main run, then fine-tuning runs) on one step axis.

Reads the runs' CSV logs (``train_log.csv`` of each run directory) and writes one PNG: training loss,
the validation fit check (mean / median e_t) and the learning rate against the global step of the
chain. ``--run LABEL=CSV`` runs follow each other (each starts where the previous one ended);
``--control LABEL=CSV`` is a control arm drawn dashed from where the preceding run started. A log
that does not exist is skipped with a note on stderr. The shipped model's chain::

    python -m tools.plot_chain --out docs/results/synth_small_e2e/learning_curve_chain.png \\
        --run "main run (runs/small)=docs/results/synth_small_e2e/train_log.csv" \\
        --run "fine-tune 1, clutter drop-out=docs/results/synth_small_e2e/train_log_ft1_clutter.csv" \\
        --control "fine-tune 1, control=docs/results/synth_small_e2e/train_log_ft1_ctrl.csv" \\
        --run "fine-tune 2=docs/results/synth_small_e2e/train_log_ft2.csv"
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Curve", "read_log", "column", "chain_offsets", "plot_chain", "main"]


@dataclass
class Curve:
    """One run of the chain: label, rows of its train_log.csv, and whether it is a control arm."""

    label: str
    rows: list[dict]
    control: bool = False


def read_log(path: str | Path) -> list[dict]:
    """The rows of a train_log.csv (an empty list when the file does not exist)."""
    path = Path(path)
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def column(rows: list[dict], key: str, offset: int = 0) -> tuple[list[int], list[float]]:
    """(global_step + offset, value) of the rows where ``key`` has a value."""
    xs, ys = [], []
    for r in rows:
        if r.get(key) not in (None, ""):
            xs.append(int(r["global_step"]) + offset)
            ys.append(float(r[key]))
    return xs, ys


def chain_offsets(curves: list[Curve]) -> list[int]:
    """Step offset of each curve: a run starts where the previous run ended, a control arm where
    the preceding run started."""
    offsets, start, end = [], 0, 0
    for c in curves:
        last = int(c.rows[-1]["global_step"]) if c.rows else 0
        if c.control:
            offsets.append(start)
        else:
            start = end
            offsets.append(start)
            end = start + last
    return offsets


def plot_chain(curves: list[Curve], out: str | Path, *, title: str = "") -> Path:
    """Write the three-panel figure of the chain to ``out`` (PNG); curves without rows are left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for c, off in zip(curves, chain_offsets(curves), strict=True):
        if not c.rows:
            continue
        ls = "--" if c.control else "-"
        ax[0].plot(*column(c.rows, "loss", off), ls, label=c.label)
        ax[1].plot(*column(c.rows, "val_mean_t", off), ls + "o", ms=3, label=f"{c.label}: mean")
        ax[1].plot(*column(c.rows, "val_median_t", off), ls + "s", ms=3, alpha=0.6,
                   label=f"{c.label}: median")
        ax[2].plot(*column(c.rows, "lr", off), ls, label=c.label)
    ax[0].set_ylabel("training loss (Eq. 7 + aux)")
    ax[1].set_ylabel("validation e_t (m)")
    ax[1].set_yscale("log")
    ax[2].set_ylabel("learning rate")
    ax[2].set_xlabel("global step of the chain")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    ax[1].legend(fontsize=7, ncol=2)
    fig.suptitle(title or "training chain")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _labelled(kind: str):
    def parse(text: str) -> tuple[str, str, str]:
        label, sep, path = text.rpartition("=")
        if not sep or not label or not path:
            raise argparse.ArgumentTypeError(f"{text!r}: give LABEL=CSV, e.g. 'main=runs/a/train_log.csv'")
        return kind, label, path

    return parse


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tools.plot_chain", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--run", dest="curves", action="append", type=_labelled("run"), default=[],
                   metavar="LABEL=CSV", help="next run of the chain (repeatable, in order)")
    p.add_argument("--control", dest="curves", action="append", type=_labelled("control"),
                   metavar="LABEL=CSV", help="control arm of the preceding run, drawn dashed")
    p.add_argument("--title", default="", help="figure title")
    return p


def main(argv: list[str] | None = None) -> int:
    """Write the figure; 0 on success, 2 when no log could be read (message on stderr)."""
    args = build_parser().parse_args(argv)
    curves = []
    for kind, label, path in args.curves:
        rows = read_log(path)
        if not rows:
            print(f"plot_chain: {path} not found or empty; {label!r} left out", file=sys.stderr)
        curves.append(Curve(label, rows, control=kind == "control"))
    if not any(c.rows for c in curves):
        print("plot_chain: no training log to draw; give --run LABEL=CSV with a train_log.csv",
              file=sys.stderr)
        return 2
    print(plot_chain(curves, args.out, title=args.title))
    return 0


if __name__ == "__main__":
    sys.exit(main())
