"""What became of one scan: the published :class:`Result`, and the :class:`Pending` work item between
the scan path's two halves.

A scan ends as one of three kinds: ``POSE``, ``BUFFERING`` (accepted, no full tuple yet) or ``REJECTED``
(``reason`` says why, from the one vocabulary :data:`REASONS` that the node's counters, its diagnostics
and the tools' CSV share). Between ``Localizer.prepare`` and ``Localizer.finish`` a scan that has a
tuple (or a track to follow) is a :class:`Pending` (kind ``READY``): the tuple's frame codes, the cloud
and what the first half computed for the second; the published :class:`Result` never carries them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bevdiffloc_core.tuples import ADDED, NO_TUPLE_YET, TUPLE_FRAME_INVALID

__all__ = [
    "POSE", "READY", "BUFFERING", "REJECTED", "REASONS", "INPUT_REASONS",
    "BAD_CLOUD", "TOO_MANY_POINTS", "EMPTY_CLOUD", "ALL_NON_FINITE", "TOO_FEW_POINTS", "NO_TUPLE_YET",
    "TUPLE_FRAME_INVALID", "ESTIMATOR_ERROR", "NON_FINITE_POSE", "INTERNAL_ERROR", "Result", "Pending",
]

POSE, READY, BUFFERING, REJECTED = "pose", "ready", "buffering", "rejected"

BAD_CLOUD = "bad_cloud"
TOO_MANY_POINTS = "too_many_points"
EMPTY_CLOUD = "empty_cloud"
ALL_NON_FINITE = "all_non_finite"
TOO_FEW_POINTS = "too_few_points"
ESTIMATOR_ERROR = "estimator_error"
NON_FINITE_POSE = "non_finite_pose"
INTERNAL_ERROR = "internal_error"  # the node only: an unexpected exception while handling a scan
INPUT_REASONS = (BAD_CLOUD, TOO_MANY_POINTS, EMPTY_CLOUD, ALL_NON_FINITE, TOO_FEW_POINTS)
#: Why a scan got no pose: the one vocabulary of the node's counters, diagnostics and the tools' CSV.
REASONS = INPUT_REASONS + (NO_TUPLE_YET, TUPLE_FRAME_INVALID, ESTIMATOR_ERROR, NON_FINITE_POSE,
                           INTERNAL_ERROR)


@dataclass
class Result:
    """The answer for one scan.

    ``kind``: POSE, BUFFERING or REJECTED; ``reason`` one of :data:`REASONS` for every kind but POSE,
    ``detail`` the words behind it. For POSE: ``estimate`` (the ``PoseEstimate`` of the sensor that was
    published: the model's, or the registration's), ``pose`` (3,) = base-frame (x, y, yaw) in the map
    frame (m, rad), ``cov3`` (3, 3) its covariance (not inflated), ``covariance`` (6, 6) the published one
    (ROS order, flagged ones inflated), ``flags``. ``gt``: ground truth of the base frame (x, y, yaw) when
    the frame has a pose. ``tuple``: frame indices of the tuple, oldest -> newest. With a map:
    ``verified``, ``inlier_ratio`` (of the published or best registration), ``mode`` ("model" without a
    map, "global", "tracking" or "unverified"), ``source`` (the hypothesis that won), ``hypotheses``
    (H, 3) base-frame starts that were registered, ``model_pose`` the model's own pose when it ran.
    """

    index: int
    stamp_ns: int
    kind: str
    reason: str | None = None
    detail: str = ""
    points: int = 0
    buffer_event: str = ADDED
    estimate: Any = None
    pose: np.ndarray | None = None
    cov3: np.ndarray | None = None
    covariance: np.ndarray | None = None
    flags: tuple[str, ...] = ()
    gt: np.ndarray | None = None
    tuple: tuple[int, ...] | None = None
    exact_tuple: bool = True
    num_samples: int = 0
    timings: dict = field(default_factory=dict)
    verified: bool | None = None
    inlier_ratio: float = math.nan
    mode: str = ""
    source: str = ""
    hypotheses: np.ndarray | None = None
    model_pose: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        """True when the scan got a pose."""
        return self.kind == POSE


@dataclass
class Pending:
    """A scan between the two halves of the scan path (kind READY): its ``result`` so far, the tuple's
    frame ``codes`` (``estimator.FrameCode``, oldest -> newest; None when only a track can place it),
    the newest scan's ``cloud`` (N, 3) and ``scan`` (prepared for registration) when a map needs them,
    and, in global mode, the model's estimate and the database's hypotheses found by the first half;
    ``checked``: the verdict of a later-answered model check that this scan took (``deferred``);
    ``forced``: whether a global step had been asked for when the map stage first looked (None: not
    yet; ``MapStage.forced``), so a request that arrives meanwhile waits for the next scan."""

    result: Result
    codes: tuple | None = None
    num_samples: int = 0
    cloud: Any = None
    scan: Any = None
    model_estimate: Any = None
    neighbours: Any = None
    checked: Any = None
    forced: bool | None = None

    kind = READY

    @property
    def index(self) -> int:
        return self.result.index

    @property
    def stamp_ns(self) -> int:
        return self.result.stamp_ns

    @property
    def buffer_event(self) -> str:
        return self.result.buffer_event

    @property
    def timings(self) -> dict:
        return self.result.timings

    @property
    def newest(self):
        """The newest scan's frame code, or None."""
        return self.codes[-1] if self.codes else None
