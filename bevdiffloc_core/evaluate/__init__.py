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

# each module's __all__ is the one list of its public names; the package re-exports them all
from . import metrics, plots, tables
from .metrics import *  # noqa: F403
from .plots import *  # noqa: F403
from .tables import *  # noqa: F403

__all__ = [*metrics.__all__, *tables.__all__, *plots.__all__]
