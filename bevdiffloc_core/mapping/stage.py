"""The map stage of the scan path: the verifier, the track, and the policy between a track and a global step.

:class:`MapStage` owns one map's :class:`MapVerifier`, the :class:`Tracker` and the choice of what a
scan's pose is:

* with ``tracking`` and a verified track, the track's prediction is registered first (fine stage,
  :meth:`MapStage.track`); the model runs only when there is no verified track, when the model check is
  due (``model_check_period``) or when a global step was requested (:meth:`MapStage.request_global`);
* when the model ran, its hypotheses (its pose, the lateral offsets, its other clusters, the feature
  database's neighbours) are registered in the global step (:meth:`MapStage.decide`); while a track
  holds only those away from it, at most ``check_hypotheses`` of them;
* a verified track stays unless the global step verifies a pose elsewhere with a clearly higher
  inlier ratio (``switch_margin``); else a verified global pose; else none (the model's pose is then
  published unverified and the track is lost).

Poses here are the sensor's in the map frame; ``pose_output`` turns them into the published pose.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from bevdiffloc_core.mapping.loader import verifier_config
from bevdiffloc_core.mapping.verifier import MapVerifier, Tracker, Verdict, hypotheses_of
from bevdiffloc_core.protocols import PoseModel
from bevdiffloc_core.result import Pending

__all__ = ["MapStage", "Decision"]


@dataclass
class Decision:
    """The map's answer for one scan: the ``chosen`` verdict (None: nothing verified), the ``mode``
    ("global", "tracking" or "unverified"), ``best_ratio`` (the best registration's inlier ratio, for an
    unverified pose; NaN when nothing was registered) and the global step's ``hypotheses`` (H, 3), sensor
    poses, or None when it did not run."""

    chosen: Verdict | None
    mode: str
    best_ratio: float
    hypotheses: np.ndarray | None = None


class MapStage:
    """Verification, tracking and the track / global policy against one map (module docstring)."""

    def __init__(self, verifier: MapVerifier, model: PoseModel, params) -> None:
        self.verifier = verifier
        self.model = model
        self.tracker = Tracker(params.model_check_period)
        self._force_global = False
        self.configure(params)

    def configure(self, params) -> None:
        """Take new (validated) parameters: the verifier's settings, the check period, tracking on/off."""
        self.verifier.config = verifier_config(params, self.verifier.config, self.verifier.matcher.map)
        self.tracking = bool(params.tracking)
        self.tracker.check_period_ns = int(round(params.model_check_period * 1e9))
        if not self.tracking:
            self.tracker.reset()
        self.model.keep_neighbours(self.hypothesis_k)

    @property
    def hypothesis_k(self) -> int:
        """The most database entries per turn that the global step's hypotheses take."""
        cfg = self.verifier.config
        return max(int(cfg.neighbours), int(cfg.turn_neighbours))

    def wants_cloud(self, has_tuple: bool) -> bool:
        """Whether a scan's cloud is needed: for a global step (a tuple) or for the track."""
        return has_tuple or (self.tracking and self.tracker.active)

    def request_global(self) -> None:
        """The next scan with a tuple gets a global step, whatever the track says (``relocalize``)."""
        self._force_global = True

    def reset(self) -> None:
        """Lose the track (a new recording starts)."""
        self.tracker.reset()

    def prepare(self, work: Pending) -> None:
        """The scan prepared for registration (once per scan)."""
        if work.scan is None:
            work.scan = self.verifier.matcher.prepare(work.cloud)

    def neighbours(self, work: Pending) -> np.ndarray | None:
        """The database's hypotheses of the newest scan (sensor poses (K, 3)), or None."""
        cfg = self.verifier.config
        return self.model.hypotheses(work.newest, work.cloud, cfg.neighbours, cfg.turn_neighbours)

    def track(self, work: Pending) -> Verdict | None:
        """The tracking step's verdict (None: no track to follow, or a global step was asked for)."""
        if not (self.tracking and self.tracker.active) or self._force_global:
            return None
        t0 = time.perf_counter()
        self.prepare(work)
        tracked = self.verifier.track(work.scan, self.tracker.predict(work.stamp_ns))
        work.timings["track"] = time.perf_counter() - t0
        return tracked

    def needs_model(self, tracked: Verdict | None, stamp_ns: int) -> bool:
        """Whether the model must run on this scan: no verified track, or the model check is due."""
        return tracked is None or not tracked.verified or self.tracker.check_due(stamp_ns)

    def decide(self, work: Pending, est, tracked: Verdict | None) -> Decision:
        """The global step on the model's hypotheses (when the model ran: ``est`` a PoseEstimate), then
        the choice between it and the track (module docstring)."""
        cfg = self.verifier.config
        glob, hyps_out = None, None
        if est is not None and not isinstance(est, ValueError):
            self.prepare(work)
            neighbours = work.neighbours if work.neighbours is not None else self.neighbours(work)
            hyps = hypotheses_of(est, neighbours, cfg)
            limit = None
            if tracked is not None and tracked.verified and not self._force_global:  # the model check
                hyps = [(h, src) for h, src in hyps
                        if np.hypot(*(h[:2] - tracked.T[:2, 3])) > cfg.dedup_distance]
                limit = cfg.check_hypotheses
            glob = self.verifier.global_step(work.scan, hyps, limit=limit)
            self.tracker.checked(work.stamp_ns)
            if glob is not None:
                hyps_out = glob.hypotheses
        forced, self._force_global = self._force_global, False
        if tracked is not None and tracked.verified and not forced:
            switch = (glob is not None and glob.verified
                      and glob.inlier_ratio > tracked.inlier_ratio + cfg.switch_margin
                      and np.hypot(*(glob.T[:2, 3] - tracked.T[:2, 3])) > cfg.dedup_distance)
            chosen, mode = (glob, "global") if switch else (tracked, "tracking")
        elif glob is not None and glob.verified:
            chosen, mode = glob, "global"
        else:
            self.tracker.reset()
            best = max((r for r in (glob, tracked) if r is not None), key=lambda r: r.inlier_ratio,
                       default=None)
            return Decision(None, "unverified", np.nan if best is None else best.inlier_ratio, hyps_out)
        if self.tracking:
            self.tracker.update(chosen.T, work.stamp_ns)
        return Decision(chosen, mode, chosen.inlier_ratio, hyps_out)
