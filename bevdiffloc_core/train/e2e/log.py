"""The training log of a run directory: ``train_log.csv``, TensorBoard events, the learning curve.

One CSV row per epoch (:data:`LOG_FIELDS`; validation columns empty where not run), floats with 6
significant digits. ``learning_curve.png`` is redrawn after every row. TensorBoard events go to
``tb/`` when tensorboard is installed and enabled. Only rank 0 writes.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from ...progress import write as progress_write

__all__ = ["LOG_FILE", "LOG_FIELDS", "TrainLog", "epoch_message"]

LOG_FILE = "train_log.csv"
LOG_FIELDS = (
    "epoch",
    "step",
    "global_step",
    "lr",
    "loss",
    "grad_norm",
    "tuples_per_s",
    "wall_s",
    "val_loss",
    "val_sr",
    "val_mean_t",
    "val_median_t",
    "val_mean_y",
    "val_median_y",
)


def _csv_row(row: dict) -> dict:
    return {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}


def epoch_message(row: dict) -> str:
    """One line for an epoch row: loss and rate, plus the validation figures where present."""
    msg = f"epoch {row['epoch']}: loss {row['loss']:.4f}, {row['tuples_per_s']:.1f} tuples/s"
    if "val_sr" in row:
        msg += (
            f", val loss {row['val_loss']:.4f}, SR {row['val_sr']:.1f} %, e_t {row['val_mean_t']:.2f} m, "
            f"e_y {row['val_mean_y']:.2f} deg"
        )
    return msg


class TrainLog:
    """The log files of run directory ``out`` (rank 0's).

    ``rewrite(history)`` makes the CSV hold exactly the rows of a (resumed) history; ``append(row)``
    adds one epoch (CSV, TensorBoard scalars at ``row["global_step"]``, learning curve).
    """

    def __init__(self, out: str | Path, *, tensorboard: bool = True) -> None:
        self.out = Path(out)
        self.path = self.out / LOG_FILE
        self._want_tb = tensorboard
        self._tb = None

    def open_tensorboard(self) -> None:
        """Start the TensorBoard writer (``out/tb``) when enabled and installed; else CSV only."""
        if not self._want_tb:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard not installed: CSV log only
            return
        self._tb = SummaryWriter(str(self.out / "tb"))

    def rewrite(self, history: list[dict]) -> None:
        """The CSV log holds exactly the epochs in ``history``: rows written after the last saved
        state by a killed run are dropped."""
        with self.path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction="ignore")
            w.writeheader()
            for row in history:
                w.writerow(_csv_row(row))

    def append(self, row: dict) -> None:
        """Add one epoch row to the CSV and TensorBoard, and redraw ``learning_curve.png``."""
        new = not self.path.is_file()
        with self.path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(_csv_row(row))
        if self._tb is not None:
            for k, v in row.items():
                if k not in ("epoch", "step") and isinstance(v, (int, float)) and math.isfinite(v):
                    self._tb.add_scalar(k, v, row["global_step"])
        try:
            from ...evaluate import plot_learning_curve

            plot_learning_curve(self.path, self.out / "learning_curve.png", title=f"{self.out.name}")
        except (OSError, ValueError) as exc:  # a figure must never stop training
            progress_write(f"learning curve not drawn: {exc}")

    def close(self) -> None:
        """Close the TensorBoard writer (idempotent)."""
        if self._tb is not None:
            self._tb.close()
            self._tb = None
