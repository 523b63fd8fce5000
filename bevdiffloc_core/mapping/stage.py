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
* with ``model_check_delay`` the model check of a verified track is answered a few scans later
  (``deferred.DeferredCheck``, run by the Localizer): :meth:`MapStage.global_of` on the checked scan;
  when it :meth:`MapStage.switches`, the scan that takes the answer also registers the track moved by
  it (:meth:`MapStage.retrack`), which wins by the same margin.

Poses here are the sensor's in the map frame; ``pose_output`` turns them into the published pose.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from bevdiffloc_core.mapping.loader import verifier_config
from bevdiffloc_core.mapping.verifier import MapVerifier, Tracker, Verdict, hypotheses_of, novel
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
        self.threads = int(params.registration_threads)  # a tracking step's small_gicp threads

    @property
    def hypothesis_k(self) -> int:
        """The most database entries per turn that the global step's hypotheses take."""
        cfg = self.verifier.config
        return max(int(cfg.neighbours), int(cfg.turn_neighbours))

    def wants_cloud(self, has_tuple: bool) -> bool:
        """Whether a scan's cloud is needed: for a global step (a tuple) or for the track."""
        return has_tuple or (self.tracking and self.tracker.active)

    def request_global(self) -> None:
        """The next scan with a tuple gets a global step, whatever the track says (``relocalize``; from
        any thread: a scan takes the request once, when the stage first looks at it, :meth:`forced`)."""
        self._force_global = True

    def forced(self, work: Pending) -> bool:
        """Whether ``work`` gets the requested global step: read once a scan, so that a request arriving
        between its tracking step and its decision waits for the next scan rather than meeting a scan
        whose model did not run (which lost the track)."""
        if work.forced is None:
            work.forced = self._force_global
        return work.forced

    def reset(self) -> None:
        """Lose the track (a new recording starts)."""
        self.tracker.reset()

    def prepare(self, work: Pending, threads: int = 1, tracking: bool = False) -> None:
        """The scan prepared for registration (once per scan, on the first caller's ``threads``;
        ``tracking``: with the tracking step's cloud built at once)."""
        if work.scan is None:
            work.scan = self.verifier.matcher.prepare(work.cloud, threads, tracking)

    def neighbours(self, work: Pending) -> np.ndarray | None:
        """The database's hypotheses of the newest scan (sensor poses (K, 3)), or None."""
        cfg = self.verifier.config
        return self.model.hypotheses(work.newest, work.cloud, cfg.neighbours, cfg.turn_neighbours)

    def track(self, work: Pending) -> Verdict | None:
        """The tracking step's verdict (None: no track to follow, or a global step was asked for)."""
        if not (self.tracking and self.tracker.active) or self.forced(work):
            return None
        t0 = time.perf_counter()
        self.prepare(work, self.threads, tracking=True)
        tracked = self.verifier.track(work.scan, self.tracker.predict(work.stamp_ns), threads=self.threads)
        work.timings["track"] = time.perf_counter() - t0
        return tracked

    def needs_model(self, tracked: Verdict | None, stamp_ns: int) -> bool:
        """Whether the model must run on this scan: no verified track, or the model check is due."""
        return tracked is None or not tracked.verified or self.tracker.check_due(stamp_ns)

    def defers_check(self, work: Pending, tracked: Verdict | None) -> bool:
        """Whether a scan that needs the model needs it only for the model check (a verified track, no
        global step requested), so that the check may be answered later (``model_check_delay``)."""
        return tracked is not None and tracked.verified and not self.forced(work)

    def global_of(self, work: Pending, est, track: Verdict | None = None) -> Verdict | None:
        """The global step on the model's hypotheses (``est`` a PoseEstimate; None or a ValueError: no
        step). ``track``: the verified track's verdict when this is the model check: only the hypotheses
        away from it, at most ``check_hypotheses``. Changes no state, so it may run on another thread."""
        if est is None or isinstance(est, ValueError):
            return None
        cfg = self.verifier.config
        threads = 1 if track is None else self.threads  # a global step: the model runs beside it
        self.prepare(work, threads)
        neighbours = work.neighbours if work.neighbours is not None else self.neighbours(work)
        hyps = hypotheses_of(est, neighbours, cfg)
        if track is not None:
            hyps = [(h, src) for h, src in hyps
                    if np.hypot(*(h[:2] - track.T[:2, 3])) > cfg.dedup_distance]
            return self.verifier.global_step(work.scan, hyps, threads=threads, limit=cfg.check_hypotheses)
        verdict = self.verifier.global_step(work.scan, hyps, threads=threads)
        if (verdict is None or not verdict.verified) and cfg.heading_retry_deg > 0:
            verdict = self.heading_round(work, hyps, verdict, threads)
        return verdict

    def heading_round(self, work: Pending, tried: list, first: Verdict | None, threads: int = 1
                      ) -> Verdict | None:
        """The global step's second round when its first (``tried``, the hypotheses it was given;
        ``first``, its verdict) verified nothing: the database's neighbours of the scan turned by
        ± ``heading_retry_deg`` (``turn_neighbours`` of each turn, else ``neighbours``), those away
        from every first-round hypothesis (:func:`novel`), ranked and registered as the first. The
        better verdict of the two rounds, with both rounds' hypotheses, counts and seconds; ``first``
        when the round has nothing new."""
        cfg = self.verifier.config
        a = float(cfg.heading_retry_deg)
        poses = self.model.headed_hypotheses(work.cloud, (a, -a), int(cfg.turn_neighbours or cfg.neighbours))
        if poses is None:
            return first
        new = novel([(np.asarray(p, dtype=np.float64), "heading") for p in poses], tried, cfg)
        second = self.verifier.global_step(work.scan, new, threads=threads) if new else None
        if second is None:
            return first
        if first is None:
            return second
        best = second if second.inlier_ratio > first.inlier_ratio else first
        return replace(best, hypotheses=np.concatenate([first.hypotheses, second.hypotheses]),
                       tried=first.tried + second.tried, seconds=first.seconds + second.seconds)

    def switches(self, glob: Verdict | None, tracked: Verdict) -> bool:
        """Whether the global step's pose replaces a verified track's: verified, elsewhere, and with a
        clearly higher inlier ratio (``switch_margin``)."""
        cfg = self.verifier.config
        return (glob is not None and glob.verified
                and glob.inlier_ratio > tracked.inlier_ratio + cfg.switch_margin
                and np.hypot(*(glob.T[:2, 3] - tracked.T[:2, 3])) > cfg.dedup_distance)

    def correct(self, glob: Verdict, tracked: Verdict) -> None:
        """Move the track by what a global step found: the pose ``tracked`` gave its scan becomes
        ``glob``'s, and the track since then moves with it (its motion is the sensor's own)."""
        if self.tracker.active:
            self.tracker.T = glob.T @ np.linalg.inv(tracked.T) @ self.tracker.T

    def retrack(self, work: Pending, glob: Verdict, then: Verdict, now: Verdict | None) -> Verdict | None:
        """A later-answered check that switches (``glob`` elsewhere than ``then``, its scan's track
        verdict), on this scan: the track's prediction moved by what the check found, registered. It
        replaces the track's own verdict ``now`` (and the track moves, :meth:`correct`) when it
        verifies with a clearly higher inlier ratio; else None (the track found its way meanwhile)."""
        if now is None:
            return None
        moved = glob.T @ np.linalg.inv(then.T) @ self.tracker.predict(work.stamp_ns)
        alt = self.verifier.track(work.scan, moved, threads=self.threads)
        if alt is None or not alt.verified or (
                now.verified and alt.inlier_ratio <= now.inlier_ratio + self.verifier.config.switch_margin):
            return None
        self.correct(glob, then)
        return alt

    def decide(self, work: Pending, est, tracked: Verdict | None,
               switched: Verdict | None = None) -> Decision:
        """The global step on the model's hypotheses (when the model ran: ``est`` a PoseEstimate), then
        the choice between it and the track (module docstring). ``switched``: a later-answered check's
        verdict that moved the track before this scan's tracking step (:meth:`correct`); the scan's
        pose is then reported as the global step's."""
        forced = self.forced(work)
        check = tracked is not None and tracked.verified and not forced
        glob = self.global_of(work, est, tracked if check else None)
        if est is not None and not isinstance(est, ValueError):
            self.tracker.checked(work.stamp_ns)
        if forced:
            self._force_global = False
        hyps_out = glob.hypotheses if glob is not None else None
        if check:
            switch = self.switches(glob, tracked)
            if switch:  # the track moves to the new place and keeps its motion (not the jump to it)
                self.correct(glob, tracked)
            chosen = glob if switch else tracked
            mode = "global" if switch or switched is not None else "tracking"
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
