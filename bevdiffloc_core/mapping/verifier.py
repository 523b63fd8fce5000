"""The model proposes, the map verifies: hypotheses registered against the map, and tracking.

**Global step** (:meth:`MapVerifier.global_step`): the pose hypotheses of one scan, in order,

1. the densest cluster of the model's diffusion samples (its pose);
2. that pose moved sideways across the road by ``lateral_offsets`` (the model's typical miss is a
   lane off);
3. the centres of the samples' other clusters;
4. the ``neighbours`` nearest entries of the model's feature database (:class:`FeatureDatabase`), and
   ``turn_neighbours`` of each exact 90° turn of the scan;

deduplicated (``dedup_distance``, ``dedup_yaw``), are ranked by their inlier ratio at the start pose
and registered in that order (coarse + fine stage, :class:`MapMatcher`); those whose ratio at the start
is below ``min_score`` are not registered (the best one always is): on the validation drives every
hypothesis that converged right started at 0.34 or more. The first whose inlier ratio reaches
``early_accept_ratio`` wins;
otherwise the best of at most ``max_hypotheses``. The winner is **verified** when its ratio reaches
``accept_ratio``. When none is, a **heading round** follows (``heading_retry_deg``,
``MapStage.global_of``): the database's neighbours of the scan turned by ± that angle, those away from
every hypothesis of the first round, ranked and registered the same way; the better of the two
rounds is the step's. A scan whose heading differs by more than about 15° from every training view
of its place does not find that place among its neighbours, turned by 30° it does. The search is
bounded by counts (hypotheses, iterations), never by time, so its result does not depend on the
host's speed.

**Tracking** (:meth:`MapVerifier.track`, :class:`Tracker`): the last verified pose moved by the last
motion, fine stage only, held to the same inlier test. When that fails, a **turn search** follows
before the track is given up: the prediction turned by ``track_search_deg`` (±5 ... ±30 degrees)
is scored cheaply and the ``track_search`` best starts are registered (coarse + fine), those that
fit the map better than the fine stage's end only: a turn that lags scores 0.85-0.97 on real KITTI
scans where the failed fine stage ended at 0.55-0.69, while after a jump (a lost track, a looped
bag) every turned start scores below it and the search costs no registration. The fine
stage's yaw basin is about ±5 degrees; in a sharp turn a constant-rate prediction lags by more (KITTI
key frames 3.5 m apart turn by up to 35 degrees from one scan to the next), and the global step's
hypotheses carry the yaw of training scans that were taken elsewhere in the turn. The **model
check** while a track holds is a
global step over the hypotheses away from the track (a hypothesis near it would only converge to it),
of at most ``check_hypotheses`` registrations, so that it stays short.

**Covariance** (:meth:`MapVerifier.covariance`): the inverse of the fine stage's Hessian (the Gauss-
Newton information small_gicp returns), marginalised to (x, y, yaw), turned into the map frame and
multiplied by ``cov_scale_xy`` / ``cov_scale_yaw``, fitted on validation drives so that the 95 %
ellipse holds about 95 % of the errors.

Poses: ``T_map_sensor`` 4 x 4; planar poses (3,) [x, y, yaw] of the sensor in the map frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bevdiffloc_core.geometry import pose2d_of, wrap_angle
from bevdiffloc_core.mapping.matcher import MapMatcher, Registration, Scan
from bevdiffloc_core.params import default_of

#: what a map without calibration (``build_map --calibrate``) is verified with: fitted on the simulated
#: town's validation drives (test_09..11, tracking; the scales refitted for the 0.8 m registration
#: target, whose covariances held fewer of its smaller errors: [30, 3.3] x [1.46, 0.94])
UNCALIBRATED_VERIFY_RATIO = 0.9
UNCALIBRATED_COVARIANCE_SCALE = (44.0, 3.1)

__all__ = ["VerifierConfig", "Verdict", "MapVerifier", "Tracker", "hypotheses_of", "novel", "SOURCES"]

#: Where a hypothesis came from (the CSV's ``source`` column).
SOURCES = ("model", "lateral", "cluster", "neighbour", "heading", "track")


@dataclass(frozen=True)
class VerifierConfig:
    """Decision settings of the verifier (ratios in [0, 1], metres, radians); see the module docstring.
    The ones that are node parameters default to the parameters' defaults (``params.PARAMS``)."""

    accept_ratio: float = UNCALIBRATED_VERIFY_RATIO
    early_accept_ratio: float = default_of("early_accept_ratio")
    max_hypotheses: int = default_of("max_hypotheses")
    neighbours: int = default_of("neighbour_hypotheses")
    turn_neighbours: int = default_of("turn_hypotheses")
    heading_retry_deg: float = default_of("heading_retry_deg")
    lateral_offsets: tuple[float, ...] = (3.0, -3.0, 6.0, -6.0)
    dedup_distance: float = 2.0
    dedup_yaw: float = math.radians(10.0)
    switch_margin: float = 0.02
    check_hypotheses: int = 2
    score_points: int = 256
    min_score: float = 0.3
    cov_scale_xy: float = UNCALIBRATED_COVARIANCE_SCALE[0]
    cov_scale_yaw: float = UNCALIBRATED_COVARIANCE_SCALE[1]
    cov_floor_xy: float = default_of("registration_covariance_floor")[0]
    cov_floor_yaw: float = default_of("registration_covariance_floor")[1]
    track_search: int = 2
    track_search_deg: tuple[float, ...] = (5.0, -5.0, 10.0, -10.0, 15.0, -15.0, 20.0, -20.0, 25.0, -25.0,
                                           30.0, -30.0)


@dataclass
class Verdict:
    """What the map says about a scan: the best registration (``T``, ``inlier_ratio``), ``verified``,
    ``source`` of the winning hypothesis, ``cov3`` (3 x 3, x y yaw, map frame, scaled), the initial
    ``hypotheses`` (H, 3) that were registered, ``tried`` (their number), ``seconds``."""

    T: np.ndarray
    inlier_ratio: float
    verified: bool
    source: str
    cov3: np.ndarray
    hypotheses: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tried: int = 0
    seconds: float = 0.0

    @property
    def pose(self) -> np.ndarray:
        """(3,) planar pose of the refined ``T``."""
        return pose2d_of(self.T)


def _lateral(pose: np.ndarray, offset: float) -> np.ndarray:
    x, y, yaw = pose
    return np.array([x - math.sin(yaw) * offset, y + math.cos(yaw) * offset, yaw])


def hypotheses_of(estimate, neighbours: np.ndarray | None, config: VerifierConfig,
                  r_xy: float = 2.0, r_yaw: float = math.radians(10.0)) -> list[tuple[np.ndarray, str]]:
    """The global step's hypotheses (pose (3,), source) in trial order, deduplicated (module docstring).

    ``estimate``: the model's ``PoseEstimate`` (pose and samples) or None; ``neighbours`` (K, 3): poses
    of the nearest database entries, best first, or None.
    """
    from bevdiffloc_core.estimator import cluster_pose

    out: list[tuple[np.ndarray, str]] = []
    if estimate is not None:
        pose = np.asarray(estimate.pose, dtype=np.float64)
        out.append((pose, "model"))
        out += [(_lateral(pose, d), "lateral") for d in config.lateral_offsets]
        rest = np.asarray(estimate.samples, dtype=np.float64).reshape(-1, 3)
        rest = rest[np.all(np.isfinite(rest), axis=1)]
        while len(rest):
            centre, members = cluster_pose(rest, r_xy, r_yaw)
            out.append((centre, "cluster"))
            rest = rest[~members]
    if neighbours is not None:
        out += [(np.asarray(p, dtype=np.float64), "neighbour") for p in neighbours]
    return novel(out, [], config)


def novel(candidates: list[tuple[np.ndarray, str]], seen: list[tuple[np.ndarray, str]],
          config: VerifierConfig) -> list[tuple[np.ndarray, str]]:
    """The finite ``candidates`` in order, each dropped when it lies within ``dedup_distance`` and
    ``dedup_yaw`` of one of ``seen`` or of a candidate kept before it. One array comparison a
    candidate (a heading round's 192 candidates against 60 seen: about 5 ms; pair by pair, 65 ms)."""
    ref = np.empty((len(seen) + len(candidates), 3))
    n = 0
    for pose, _ in seen:
        ref[n] = pose[:3]
        n += 1
    kept: list[tuple[np.ndarray, str]] = []
    for pose, source in candidates:
        p = np.asarray(pose, dtype=np.float64)
        if not np.all(np.isfinite(p)):
            continue
        r = ref[:n]
        if n and np.any((np.hypot(r[:, 0] - p[0], r[:, 1] - p[1]) < config.dedup_distance)
                        & (np.abs(wrap_angle(r[:, 2] - p[2])) < config.dedup_yaw)):
            continue
        ref[n] = p[:3]
        n += 1
        kept.append((pose, source))
    return kept


class MapVerifier:
    """Global step, tracking step and covariance against one map (see the module docstring).
    Stateless apart from its settings: the :class:`Tracker` holds the track."""

    def __init__(self, matcher: MapMatcher, config: VerifierConfig | None = None) -> None:
        from scipy.spatial import cKDTree

        self.matcher = matcher
        self.config = config or VerifierConfig()
        poses = matcher.map.poses
        self._heights = poses[:, 2].astype(np.float64) if len(poses) else np.zeros(1)
        self._pose_tree = cKDTree(poses[:, :2]) if len(poses) else None

    def initial_T(self, pose: np.ndarray) -> np.ndarray:
        """4 x 4 start of a planar hypothesis: its x, y, yaw, the height of the nearest training scan
        (the map's poses), roll = pitch = 0 (the coarse stage estimates all six degrees of freedom)."""
        x, y, yaw = (float(v) for v in pose)
        z = float(self._heights[self._pose_tree.query([x, y])[1]]) if self._pose_tree is not None else 0.0
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])

    def covariance(self, reg: Registration) -> np.ndarray:
        """3 x 3 covariance of (x, y, yaw) in the map frame from the fine stage's Hessian
        (module docstring)."""
        c = self.config
        H = np.asarray(reg.hessian, dtype=np.float64)
        try:
            full = np.linalg.inv(H + np.eye(6) * 1e-9)
        except np.linalg.LinAlgError:
            full = np.full((6, 6), np.nan)
        idx = [3, 4, 2]  # tx, ty, rz in small_gicp's (rx ry rz tx ty tz) order, sensor frame
        local = full[np.ix_(idx, idx)]
        yaw = math.atan2(reg.T[1, 0], reg.T[0, 0])
        J = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0],
                      [0.0, 0.0, 1.0]])
        cov = J @ local @ J.T
        if not np.all(np.isfinite(cov)):
            cov = np.diag([1.0, 1.0, math.radians(5.0) ** 2])
        s = np.sqrt([c.cov_scale_xy, c.cov_scale_xy, c.cov_scale_yaw])
        cov = cov * np.outer(s, s)
        return 0.5 * (cov + cov.T) + np.diag([c.cov_floor_xy ** 2, c.cov_floor_xy ** 2, c.cov_floor_yaw ** 2])

    def _verdict(self, reg: Registration, source: str, hyps: np.ndarray, tried: int,
                 seconds: float) -> Verdict:
        return Verdict(T=reg.T, inlier_ratio=reg.inlier_ratio,
                       verified=reg.inlier_ratio >= self.config.accept_ratio, source=source,
                       cov3=self.covariance(reg), hypotheses=hyps, tried=tried, seconds=seconds)

    def ranked(self, scan: Scan, hypotheses: list[tuple[np.ndarray, str]]
               ) -> tuple[list[tuple[np.ndarray, str]], list[float]]:
        """Hypotheses sorted by their inlier ratio before registration (on ``score_points`` scan points;
        ties keep the given order), and those ratios: the right one is then usually registered first."""
        scores = [self.matcher.inlier_ratio(scan, self.initial_T(p), max_points=self.config.score_points)
                  for p, _ in hypotheses]
        order = sorted(range(len(hypotheses)), key=lambda i: -scores[i])
        return [hypotheses[i] for i in order], [scores[i] for i in order]

    def global_step(self, scan: Scan, hypotheses: list[tuple[np.ndarray, str]], threads: int = 1,
                    limit: int | None = None) -> Verdict | None:
        """Rank the hypotheses (:meth:`ranked`), register them in that order (early accept, at most
        ``limit``, default ``max_hypotheses``); None when there are none. ``hypotheses`` of the
        verdict: all, ranked."""
        c = self.config
        best: tuple[Registration, str] | None = None
        tried, seconds = 0, 0.0
        hypotheses, scores = self.ranked(scan, hypotheses)
        n = c.max_hypotheses if limit is None else limit
        for (pose, source), score in zip(hypotheses[:n], scores[:n], strict=True):
            if score < c.min_score and best is not None:  # fits the map nowhere near: not worth registering
                break
            reg = self.matcher.register(scan, self.initial_T(pose), coarse=True, threads=threads)
            tried += 1
            seconds += reg.seconds
            if best is None or reg.inlier_ratio > best[0].inlier_ratio:
                best = (reg, source)
            if reg.inlier_ratio >= c.early_accept_ratio:
                break
        if best is None:
            return None
        hyps = np.array([p for p, _ in hypotheses], dtype=np.float64).reshape(-1, 3)
        return self._verdict(best[0], best[1], hyps, tried, seconds)

    def track(self, scan: Scan, T_pred: np.ndarray, threads: int = 1) -> Verdict:
        """Fine stage from the predicted pose; verified by the same inlier test; when it is not, the
        turn search of the module docstring (at most ``track_search`` more registrations)."""
        c = self.config
        reg = self.matcher.register(scan, T_pred, coarse=False, threads=threads)
        tried, seconds, starts = 1, reg.seconds, [np.asarray(T_pred, dtype=np.float64)]
        if reg.inlier_ratio < c.accept_ratio and c.track_search > 0:
            turned = []
            for deg in c.track_search_deg:
                a = math.radians(deg)
                R = np.eye(4)
                R[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
                turned.append(starts[0] @ R)
            scores = [self.matcher.inlier_ratio(scan, T, max_points=c.score_points, tracking=True)
                      for T in turned]
            fine_ratio = reg.inlier_ratio
            for k in sorted(range(len(turned)), key=lambda i: -scores[i])[:c.track_search]:
                if scores[k] <= fine_ratio:  # no turn fits better than where the fine stage ended
                    break
                r = self.matcher.register(scan, turned[k], coarse=True, threads=threads)
                tried, seconds = tried + 1, seconds + r.seconds
                starts.append(turned[k])
                if r.inlier_ratio > reg.inlier_ratio:
                    reg = r
                if reg.inlier_ratio >= c.accept_ratio:
                    break
        hyps = np.array([pose2d_of(T) for T in starts]).reshape(-1, 3)
        return self._verdict(reg, "track", hyps, tried, seconds)


class Tracker:
    """The track: the last verified poses and stamps, the constant-velocity prediction, the model-check clock.

    ``check_period_s``: while tracking, the model's global step also runs on a scan when this much
    time passed since the last one (0 = on every scan), so a wrong track cannot survive.
    """

    def __init__(self, check_period_s: float = 1.0) -> None:
        self.check_period_ns = int(round(check_period_s * 1e9))
        self.reset()

    def reset(self) -> None:
        """Lose the track (the next scan needs a global step)."""
        self.T: np.ndarray | None = None
        self.stamp = 0
        self.motion = np.eye(4)
        self.motion_dt = 0
        self.last_check = None

    @property
    def active(self) -> bool:
        return self.T is not None

    def predict(self, stamp_ns: int) -> np.ndarray | None:
        """T_map_sensor at ``stamp_ns``: the last pose moved by the last motion, scaled to the time step
        (translation and yaw linearly; None without a track)."""
        if self.T is None:
            return None
        if self.motion_dt <= 0:
            return self.T.copy()
        r = min(max((stamp_ns - self.stamp) / self.motion_dt, 0.0), 3.0)
        M = self.motion
        yaw = math.atan2(M[1, 0], M[0, 0]) * r
        step = np.eye(4)
        step[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        step[:3, 3] = M[:3, 3] * r
        return self.T @ step

    def update(self, T: np.ndarray, stamp_ns: int) -> None:
        """A new verified pose: the motion from the previous one becomes the prediction's."""
        T = np.asarray(T, dtype=np.float64)
        if self.T is not None and stamp_ns > self.stamp:
            self.motion = np.linalg.inv(self.T) @ T
            self.motion_dt = stamp_ns - self.stamp
        else:
            self.motion, self.motion_dt = np.eye(4), 0
        self.T, self.stamp = T, int(stamp_ns)

    def check_due(self, stamp_ns: int) -> bool:
        """Whether the model's global step should run on this scan while tracking."""
        return self.last_check is None or stamp_ns - self.last_check >= self.check_period_ns

    def checked(self, stamp_ns: int) -> None:
        self.last_check = int(stamp_ns)
