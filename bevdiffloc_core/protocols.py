"""The interfaces between the scan path's stages: what :class:`~bevdiffloc_core.localizer.Localizer`
needs of a model (:class:`PoseModel`, implemented by ``estimator.Estimator``) and of a map
(:class:`MapPolicy`, implemented by ``mapping.stage.MapStage``). Test doubles implement the same
methods; the Localizer calls nothing else.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from bevdiffloc_core.estimates import FrameCode

__all__ = ["PoseModel", "MapPolicy"]


@runtime_checkable
class PoseModel(Protocol):
    """A model that places scans: one code per scan, one pose per tuple of codes."""

    @property
    def tuple_size(self) -> int:
        """Frames per tuple."""

    @property
    def map_info(self) -> dict:
        """The trained area's metadata (``bounds``, the map frame's origin); {} when unknown."""

    @property
    def has_database(self) -> bool:
        """Whether the model has a feature database (lookup pose, neighbour hypotheses)."""

    @property
    def name(self) -> str:
        """Where the model came from, for messages."""

    def code_batch(self, points_list: Sequence[np.ndarray]) -> list[FrameCode]:
        """Scans [(N_i, 3)] -> their frame codes, computed once per scan."""

    def estimate(self, tuples: Sequence[Sequence[FrameCode]], num_samples: int, steps: int,
                 seed: int | None = None, model_pose: str = "fused") -> list:
        """The model's PoseEstimate of each tuple (oldest -> newest); a tuple it cannot place may get
        its ValueError in its place, or the call raises ValueError."""

    def hypotheses(self, code: FrameCode, points, k: int, turn_k: int) -> np.ndarray | None:
        """Pose hypotheses (K, 3) of a scan from the model's database, or None."""

    def headed_hypotheses(self, points, degrees: Sequence[float], k: int) -> np.ndarray | None:
        """More hypotheses (K, 3): the database's ``k`` nearest entries of the scan turned by each of
        ``degrees`` (and its 90° turns), the turn added back to their yaw; or None."""

    def keep_neighbours(self, k: int) -> None:
        """Keep at least ``k`` database entries per turn in each scan's code."""

    def set_covariance(self, scale_xy: float, scale_yaw: float, floor_xy: float, floor_yaw: float) -> None:
        """The covariance model of the model's own poses."""

    def in_bounds(self, x: float, y: float) -> bool:
        """Whether (x, y) lies inside the trained area."""

    def encode_batch_hint(self) -> int:
        """Scans per ``code_batch`` call for offline work."""

    def share(self) -> None:
        """Make the model safe to use from two threads at once."""


@runtime_checkable
class MapPolicy(Protocol):
    """A map that verifies and tracks (``mapping.stage``)."""

    tracking: bool

    def configure(self, params) -> None:
        """Take new parameters."""

    def wants_cloud(self, has_tuple: bool) -> bool:
        """Whether a scan's cloud is needed."""

    def request_global(self) -> None:
        """Force a global step on the next scan with a tuple."""

    def reset(self) -> None:
        """Lose the track."""

    def prepare(self, work) -> None:
        """Prepare the scan of a ``result.Pending`` for registration."""

    def neighbours(self, work) -> np.ndarray | None:
        """The database hypotheses of a Pending's newest scan."""

    def track(self, work):
        """The tracking step's ``Verdict``, or None."""

    def needs_model(self, tracked, stamp_ns: int) -> bool:
        """Whether the model must run on this scan."""

    def decide(self, work, est, tracked):
        """The ``mapping.stage.Decision`` for a scan."""
