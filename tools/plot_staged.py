"""Learning curves of a staged run: the encoder stage (losses, cell and heading accuracy) and the
denoiser stage (Eq. 7 loss), from the run folder's ``encoder_log.csv`` and ``denoiser_log.csv``::

    python -m tools.plot_staged runs/small --out docs/results/synth_small/learning_curve.png
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

__all__ = ["read_rows", "smooth", "plot_staged", "main"]


def read_rows(path: Path) -> list[dict]:
    """Rows of a CSV log ([] when the file does not exist)."""
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def smooth(values: list[float], window: int) -> list[float]:
    """Trailing moving average over ``window`` values (the first ones over what exists)."""
    out, acc = [], 0.0
    for i, v in enumerate(values):
        acc += v
        if i >= window:
            acc -= values[i - window]
        out.append(acc / min(i + 1, window))
    return out


def plot_staged(run: Path, out: Path, window: int = 50) -> Path:
    """Write the 3-panel figure of ``run``'s stage logs to ``out`` (PNG). Raises FileNotFoundError
    when the run has neither log."""
    enc, den = read_rows(run / "encoder_log.csv"), read_rows(run / "denoiser_log.csv")
    if not enc and not den:
        raise FileNotFoundError(f"{run} holds no encoder_log.csv or denoiser_log.csv: "
                                f"is it a staged run folder (train's out_dir)?")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(8, 9))
    if enc:
        step = [int(r["step"]) for r in enc]
        losses = (("cell_loss", "cell CE"), ("heading_loss", "heading CE"), ("pose_loss", "pose L1"))
        for key, label in losses:
            ax[0].plot(step, smooth([float(r[key]) for r in enc], window), label=label)
        for key, label in (("cell_acc", "place cell"), ("heading_acc", "heading bin")):
            ax[1].plot(step, smooth([float(r[key]) for r in enc], window), label=label)
    ax[0].set_ylabel("encoder losses")
    ax[1].set_ylabel("training accuracy")
    ax[1].set_xlabel("encoder step (64 views)")
    if den:
        ax[2].plot([int(r["step"]) for r in den], smooth([float(r["loss"]) for r in den], window))
    ax[2].set_ylabel("denoiser loss (Eq. 7)")
    ax[2].set_xlabel("denoiser step")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    ax[1].legend(fontsize=8)
    fig.suptitle(f"staged training: {run.name} (moving average over {window} steps)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.plot_staged", description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, help="staged run folder (out_dir)")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--window", type=int, default=50, help="moving-average window in steps")
    args = p.parse_args(argv)
    try:
        print(plot_staged(args.run, args.out, args.window))
    except FileNotFoundError as exc:
        print(f"plot_staged: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
