"""Localisation metrics, tables and figures (paper Sec. IV, REFERENCE §6).

Errors are measured on the newest frame of each past-only tuple (frames i-2s, i-s, i):

- e_t: 2-D Euclidean position error in metres, ||(x, y)_pred - (x, y)_gt||.
- e_y: absolute yaw error on the circle, degrees in [0, 180].
- SR: share of frames with e_t < 2 m **and** e_y < 5 deg (the paper's success rate).
- Covariance calibration: share of frames whose (x, y) error lies inside the predicted 95 % ellipse of
  the (x, y) block of the estimate's covariance, i.e. d^2 = e^T S^-1 e <= chi2_2(0.95) = -2 ln 0.05.
  A calibrated estimator scores 95 %.

Shared by the `evaluate` executable, `bag_to_poses` and the live demo.

Modules: ``metrics`` (errors, SR, calibration, :class:`Summary`), ``tables`` (Markdown tables, the
per-frame CSV), ``plots`` (figures); every name is importable from ``bevdiffloc_core.evaluate``.
"""

from .metrics import (
    SR_POSITION_M,
    SR_YAW_DEG,
    Summary,
    calibration_curve,
    inside_ellipse,
    inside_yaw_interval,
    pose_errors,
    success_mask,
    summarise,
)
from .plots import map_axes, plot_calibration, plot_cdf, plot_learning_curve, plot_trajectory
from .tables import FRAME_CSV_FIELDS, detail_table, markdown_table, read_frame_csv, write_frame_csv

__all__ = [
    "SR_POSITION_M",
    "SR_YAW_DEG",
    "Summary",
    "pose_errors",
    "success_mask",
    "inside_ellipse",
    "inside_yaw_interval",
    "calibration_curve",
    "summarise",
    "markdown_table",
    "detail_table",
    "FRAME_CSV_FIELDS",
    "write_frame_csv",
    "read_frame_csv",
    "map_axes",
    "plot_trajectory",
    "plot_cdf",
    "plot_calibration",
    "plot_learning_curve",
]
