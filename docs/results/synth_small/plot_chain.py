"""Learning curve of the shipped model's whole training chain (main run, then two fine-tuning runs).

Reads the runs' CSV logs (``train_log.csv``, ``train_log_ft1_clutter.csv``, ``train_log_ft2.csv``
here; the first-stage control arm ``train_log_ft1_ctrl.csv`` is drawn dashed) and writes
``learning_curve_chain.png``: training loss and the validation fit check (mean / median e_t on 64
fixed training tuples) against the global step of the chain, plus the learning rate.
    python docs/results/synth_small/plot_chain.py
"""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent


def read(name: str) -> list[dict]:
    path = HERE / name
    return list(csv.DictReader(open(path))) if path.is_file() else []


def col(rows, key, offset=0):
    xs, ys = [], []
    for r in rows:
        if r.get(key) not in (None, ""):
            xs.append(int(r["global_step"]) + offset)
            ys.append(float(r[key]))
    return xs, ys


def main() -> None:
    main_run = read("train_log.csv")
    end = int(main_run[-1]["global_step"]) if main_run else 0
    ft1 = read("train_log_ft1_clutter.csv")
    ctrl = read("train_log_ft1_ctrl.csv")
    end1 = end + (int(ft1[-1]["global_step"]) if ft1 else 0)
    ft2 = read("train_log_ft2.csv")
    runs = [("main run (runs/small)", main_run, 0, "-"), ("fine-tune 1, clutter drop-out", ft1, end, "-"),
            ("fine-tune 1, control", ctrl, end, "--"), ("fine-tune 2", ft2, end1, "-")]
    fig, ax = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for label, rows, off, ls in runs:
        if not rows:
            continue
        ax[0].plot(*col(rows, "loss", off), ls, label=label)
        x, y = col(rows, "val_mean_t", off)
        ax[1].plot(x, y, ls + "o", ms=3, label=f"{label}: mean")
        x, y = col(rows, "val_median_t", off)
        ax[1].plot(x, y, ls + "s", ms=3, alpha=0.6, label=f"{label}: median")
        ax[2].plot(*col(rows, "lr", off), ls, label=label)
    ax[0].set_ylabel("training loss (Eq. 7 + aux)")
    ax[1].set_ylabel("validation e_t (m)\n64 training tuples")
    ax[1].set_yscale("log")
    ax[2].set_ylabel("learning rate")
    ax[2].set_xlabel("global step of the chain (batch 16 tuples)")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    ax[1].legend(fontsize=7, ncol=2)
    fig.suptitle("small preset, synthetic benchmark: training chain of the shipped model")
    fig.tight_layout()
    fig.savefig(HERE / "learning_curve_chain.png", dpi=110)


if __name__ == "__main__":
    main()
