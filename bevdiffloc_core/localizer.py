"""The one path from a scan to a pose: :class:`Localizer`, for the node, ``bag_to_poses`` and ``evaluate``.

``Localizer(estimator, params).feed(frame) -> Result`` takes one scan (a ``bags.Frame``: points
(N, 3) float32 in the sensor frame, stamp, optional ground truth) at a time, in stamp order, and
owns everything between the points and the published pose:

* **input checks**, each with one reason of :data:`REASONS` (``REJECTED``, the scan is not cached):
  ``bad_cloud`` (the cloud could not be decoded: ``Frame.error``, a missing x/y/z, a field past
  ``point_step``, data shorter than the header says), ``too_many_points`` (> ``max_points``;
  refused before decoding), ``empty_cloud``, ``all_non_finite`` (only NaN/inf points),
  ``too_few_points`` (< ``min_points``);
* **the tuple buffer** (``tuples.TupleBuffer``): every accepted scan is encoded once and cached; the
  pose of scan ``t`` comes from the past-only tuple ``t - 2s, t - s, t``, by stamp
  (``tuple_spacing`` s, each within ``tuple_tolerance``; a skipped scan may be stood in for by
  its neighbour within ``tuple_fallback_tolerance``) or, with ``tuple_spacing_frames`` N, by frame
  index (``i - 2N, i - N, i``, exact). No pose before a full tuple exists: ``BUFFERING`` with
  ``no_tuple_yet``, or ``tuple_frame_invalid`` when the tuple wants a scan that was rejected
  (``detail`` names it). A stamp at or before the previous one, or a gap longer than the tuple
  span, resets the buffer (``buffer_event``) and the scan starts the new one;
* **the pose**: the estimator's (x, y, yaw) of the sensor, refused when not finite
  (``non_finite_pose``, or ``estimator_error`` when the estimator raised ValueError), moved to the
  base frame through ``base_to_sensor`` with its covariance (:func:`sensor_to_base`), flagged
  ``out_of_bounds`` / ``low_confidence`` (flagged covariances times ``flag_covariance_scale``),
  expanded to the ROS 6 x 6 covariance (:func:`covariance6`).

``feed`` = :meth:`Localizer.finish` (:meth:`Localizer.prepare` (frame)): ``prepare`` checks,
encodes and updates the buffer (``READY`` with the tuple's ``features`` (T, D) when one exists),
``finish`` samples and builds the pose; the node runs them in two threads. The batch scheduler
(``batch.localize_frames``) calls the same pieces with batched network calls: :meth:`Localizer.check`,
:meth:`Localizer.add` with a feature from ``encode_batch``, :meth:`Localizer.complete` with an
estimate from ``localize_batch``. So node and offline tools agree by construction.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bevdiffloc_core.geometry import euler_to_matrix, inv_se3, pose2d_of, se3, se3_from_pose2d, wrap_angle
from bevdiffloc_core.mapping.loader import load_verifier, verifier_config
from bevdiffloc_core.mapping.verifier import Tracker
from bevdiffloc_core.params import LocalizerParams, ParamError, checkpoint_path
from bevdiffloc_core.tuples import ADDED, TupleBuffer

__all__ = [
    "POSE", "READY", "BUFFERING", "REJECTED", "REASONS", "INPUT_REASONS",
    "BAD_CLOUD", "TOO_MANY_POINTS", "EMPTY_CLOUD", "ALL_NON_FINITE", "TOO_FEW_POINTS", "NO_TUPLE_YET",
    "TUPLE_FRAME_INVALID", "ESTIMATOR_ERROR", "NON_FINITE_POSE", "INTERNAL_ERROR",
    "Result", "Localizer", "load_estimator", "load_localizer",
    "covariance6", "sensor_to_base", "yaw_quaternion", "stamp_ns_of",
]

POSE, READY, BUFFERING, REJECTED = "pose", "ready", "buffering", "rejected"

BAD_CLOUD = "bad_cloud"
TOO_MANY_POINTS = "too_many_points"
EMPTY_CLOUD = "empty_cloud"
ALL_NON_FINITE = "all_non_finite"
TOO_FEW_POINTS = "too_few_points"
NO_TUPLE_YET = "no_tuple_yet"
TUPLE_FRAME_INVALID = "tuple_frame_invalid"
ESTIMATOR_ERROR = "estimator_error"
NON_FINITE_POSE = "non_finite_pose"
INTERNAL_ERROR = "internal_error"  # the node only: an unexpected exception while handling a scan
INPUT_REASONS = (BAD_CLOUD, TOO_MANY_POINTS, EMPTY_CLOUD, ALL_NON_FINITE, TOO_FEW_POINTS)
#: Why a scan got no pose: the one vocabulary of the node's counters, diagnostics and the tools' CSV.
REASONS = INPUT_REASONS + (NO_TUPLE_YET, TUPLE_FRAME_INVALID, ESTIMATOR_ERROR, NON_FINITE_POSE,
                           INTERNAL_ERROR)

_NS = 1_000_000_000


def stamp_ns_of(msg) -> int:
    """Header stamp of a message in integer nanoseconds."""
    return int(msg.header.stamp.sec) * _NS + int(msg.header.stamp.nanosec)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` radians about z (w >= 0 for yaw in (-pi, pi])."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def covariance6(cov3: np.ndarray, unknown_variance: float = 1.0e6) -> np.ndarray:
    """3 x 3 covariance of (x, y, yaw) -> 6 x 6 of (x, y, z, roll, pitch, yaw) (ROS order).

    Rows/columns 0, 1, 5 take the symmetrised (x, y, yaw) block with its cross terms; z, roll and
    pitch are not estimated and get ``unknown_variance`` on the diagonal (the ROS convention for
    "unknown"), so the result is positive definite whenever ``cov3`` is.
    """
    c = np.asarray(cov3, dtype=np.float64).reshape(3, 3)
    out = np.zeros((6, 6))
    idx = np.array([0, 1, 5])
    out[np.ix_(idx, idx)] = 0.5 * (c + c.T)
    for k in (2, 3, 4):
        out[k, k] = unknown_variance
    return out


def sensor_to_base(x: float, y: float, yaw: float, cov3: np.ndarray, T_sensor_base: np.ndarray,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Planar pose (m, m, rad) + 3 x 3 covariance of the sensor -> those of the base frame (map frame).

    T_map_base = T_map_sensor @ T_sensor_base, with T_map_sensor the planar pose (x, y, yaw);
    the result is projected to (x, y, yaw). The covariance is propagated to first order:
    J = d(x_b, y_b, yaw_b)/d(x, y, yaw) = [[1, 0, -s dx - c dy], [0, 1, c dx - s dy], [0, 0, 1]]
    with (dx, dy) the base origin in the sensor frame and c, s = cos, sin(yaw).
    """
    pose = pose2d_of(se3_from_pose2d(x, y, yaw) @ T_sensor_base)
    dx, dy = float(T_sensor_base[0, 3]), float(T_sensor_base[1, 3])
    c, s = math.cos(yaw), math.sin(yaw)
    J = np.array([[1.0, 0.0, -s * dx - c * dy], [0.0, 1.0, c * dx - s * dy], [0.0, 0.0, 1.0]])
    pose[2] = float(wrap_angle(pose[2]))
    return pose, J @ np.asarray(cov3, dtype=np.float64) @ J.T


def load_estimator(params: LocalizerParams):
    """The Estimator for ``params`` (checkpoint "" = the shipped model, device, threads 0 = all, precision).

    Threads: with ``pipelined`` (the node's encoder and denoiser threads, or the batch tools' two
    stages, share one Estimator) every stage runs on one torch thread, set once here and never changed
    afterwards (``Estimator.share``): each pipeline thread then has a core of its own, and no
    thread changes the process-wide count while the other computes. Without ``pipelined`` the
    "auto" policy gives heavy stages up to ``threads``. ``Estimator.share`` is the one switch (the node
    and the batch scheduler call it too whenever two threads use the estimator).

    Raises CheckpointError (missing or unreadable checkpoint), ValueError/RuntimeError (bad device).
    """
    from bevdiffloc_core.estimator import Estimator

    est = Estimator.from_checkpoint(checkpoint_path(params.checkpoint), device=params.device,
                                    threads=params.threads or None, precision=params.precision,
                                    query_turns=params.query_turns,
                                    database_search=params.database_search)
    if params.pipelined:
        est.share()
    return est


def load_localizer(params: LocalizerParams) -> Localizer:
    """The Localizer of ``params``: its estimator (:func:`load_estimator`) and its map
    (:func:`load_verifier`). Raises CheckpointError / MapError naming the file and the fix."""
    est = load_estimator(params)
    name = f"checkpoint {checkpoint_path(params.checkpoint)}"
    return Localizer(est, params, load_verifier(params, est, name))


@dataclass
class Result:
    """What became of one scan (see the module docstring).

    ``kind``: POSE, BUFFERING, REJECTED (or READY between ``prepare`` and ``finish``); ``reason``
    one of :data:`REASONS` for every kind but POSE. For POSE: ``estimate`` (the estimator's
    ``PoseEstimate`` of the sensor), ``pose`` (3,) = base-frame (x, y, yaw) in the map frame (m, rad),
    ``cov3`` (3, 3) its covariance (not inflated), ``covariance`` (6, 6) the published one (ROS
    order, flagged ones inflated), ``flags``. ``gt``: ground truth of the base frame (x, y, yaw)
    when the frame has a pose. ``tuple``: frame indices of the tuple, oldest -> newest.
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
    features: Any = None  # READY: the tuple's features (T, D), oldest -> newest (None: tracking only)
    codes: Any = None  # READY: the tuple's frame codes (estimator.FrameCode), oldest -> newest
    verified: bool | None = None  # with a map: the pose passed the inlier test (None: no map)
    inlier_ratio: float = math.nan  # with a map: the published (or best) registration's inlier ratio
    mode: str = ""  # "model" (no map), "global", "tracking" or "unverified"
    source: str = ""  # with a map: the hypothesis that won (verifier.SOURCES)
    hypotheses: np.ndarray | None = None  # base-frame (x, y, yaw) of the hypotheses registered, (H, 3)
    model_pose: np.ndarray | None = None  # base-frame (x, y, yaw) of the model's own pose when it ran
    cloud: Any = None  # READY with a map: the newest scan's points (N, 3), until finished
    scan: Any = None  # READY with a map: the scan prepared for registration, until finished
    model_estimate: Any = None  # READY in global mode: the model's estimate, run by prepare()
    neighbours: Any = None  # READY in global mode: the database neighbours (K, 3), found by prepare()

    @property
    def ok(self) -> bool:
        """True when the scan got a pose."""
        return self.kind == POSE


class Localizer:
    """Scans in stamp order -> :class:`Result` (one object per stream; not thread-safe, except that
    :meth:`finish` of one scan may run while :meth:`prepare` handles the next).

    ``estimator`` needs ``encode(points) -> (D,)``, ``localize(features (T, D), num_samples, steps,
    seed) -> PoseEstimate`` and ``config.tuple_size`` (the batch scheduler also uses ``encode_batch``
    and ``localize_batch``). ``params``: LocalizerParams (validated here).
    """

    def __init__(self, estimator, params: LocalizerParams | None = None, verifier=None) -> None:
        self.estimator = estimator
        self.tuple_size = int(getattr(getattr(estimator, "config", None), "tuple_size", 3))
        self.params = params or LocalizerParams()
        self.params.validate()
        self._check_model_pose(self.params)
        self._set_covariance(self.params)
        self.buffer = self._make_buffer(self.params)
        self._T_sensor_base = self._extrinsic(self.params)
        self._rejected: deque[tuple[int, int, str]] = deque()  # (buffer key, index, reason), recent
        self.verifier = verifier  # mapping.MapVerifier, or None: the model alone
        self.tracker = Tracker(self.params.model_check_period)
        self._force_global = False
        # the model's FeatureDatabase: its neighbours are hypotheses for the map verifier
        self._database = getattr(getattr(estimator, "net", None), "database", None) if verifier else None
        self._set_query_k()

    @property
    def sequential(self) -> bool:
        """Whether each scan's pose depends on the previous scan's (tracking against a map): the batch
        scheduler then finishes scans one by one, in order, exactly as the node does."""
        return self.verifier is not None and self.params.tracking

    def request_global(self) -> None:
        """The next scan with a tuple gets a global step, whatever the track says (``relocalize``)."""
        self._force_global = True

    # ------------------------------------------------------------------ settings
    @staticmethod
    def _extrinsic(p: LocalizerParams) -> np.ndarray:
        x, y, z, roll, pitch, yaw = (float(v) for v in p.base_to_sensor)
        return inv_se3(se3(euler_to_matrix(roll, pitch, yaw), [x, y, z]))

    def _make_buffer(self, p: LocalizerParams) -> TupleBuffer:
        if p.tuple_spacing_frames:  # by index: key = index seconds, exact picks only
            return TupleBuffer(spacing_s=float(p.tuple_spacing_frames), size=self.tuple_size, tolerance_s=0.5)
        return TupleBuffer(spacing_s=p.tuple_spacing, size=self.tuple_size, tolerance_s=p.tuple_tolerance,
                           fallback_tolerance_s=p.tuple_fallback_tolerance)

    def _check_model_pose(self, params: LocalizerParams) -> None:
        """``model_pose: lookup`` needs a checkpoint with a feature database: refuse it up front (one
        clear error) instead of rejecting every scan."""
        if params.model_pose == "lookup" and getattr(self.estimator, "database", False) is None:
            path = getattr(self.estimator, "meta", {}).get("path", "the checkpoint")
            raise ParamError(f"parameter model_pose = 'lookup' needs a feature database, and {path} has "
                             f"none: set model_pose to denoiser, or use a staged checkpoint (train "
                             f"--config config/train_small_cnn.yaml)")

    def set_params(self, params: LocalizerParams) -> None:
        """Apply new (validated) parameters; a new tuple spacing/tolerance empties the buffer."""
        params.validate()
        self._check_model_pose(params)
        self._set_covariance(params)
        old, self.params = self.params, params
        keys = ("tuple_spacing", "tuple_spacing_frames", "tuple_tolerance", "tuple_fallback_tolerance")
        if any(getattr(old, k) != getattr(params, k) for k in keys):
            self.buffer = self._make_buffer(params)
            self._rejected.clear()
        self._T_sensor_base = self._extrinsic(params)
        self.tracker.check_period_ns = int(round(params.model_check_period * 1e9))
        if not params.tracking:
            self.tracker.reset()
        if self.verifier is not None:
            self.verifier.config = verifier_config(params, self.verifier.config, self.verifier.matcher.map)
            self._set_query_k()

    def _set_covariance(self, params: LocalizerParams) -> None:
        """The estimator's covariance model of the model's own pose (``model_covariance_*``)."""
        set_cov = getattr(self.estimator, "set_covariance", None)
        if set_cov is not None:
            set_cov(*params.model_covariance_scale, *params.model_covariance_floor)

    def reset(self) -> None:
        """Forget every cached scan and the track (a new recording starts)."""
        self.buffer.reset()
        self._rejected.clear()
        self.tracker.reset()

    def _key(self, frame) -> int:
        """The frame's position for the tuple buffer, ns: its stamp, or its index in seconds."""
        return int(frame.index) * _NS if self.params.tuple_spacing_frames else int(frame.stamp_ns)

    # ------------------------------------------------------------------ one scan, whole
    def feed(self, frame, num_samples: int | None = None) -> Result:
        """Check, encode, cache and (when a tuple exists) localise one frame."""
        return self.finish(self.prepare(frame, num_samples))

    def prepare(self, frame, num_samples: int | None = None) -> Result:
        """Check, encode and cache one frame: REJECTED, BUFFERING, or READY with the tuple's
        ``features`` and ``num_samples`` set for :meth:`finish` (only this step touches the buffer)."""
        t0 = time.perf_counter()
        rejected = self.check(frame)
        if rejected is not None:
            return self.reject(rejected)
        t1 = time.perf_counter()
        code = self.encode_batch([np.asarray(frame.points, dtype=np.float32)])[0]
        out = self.add(frame, code, num_samples)
        out.timings.update(check=t1 - t0, encode=time.perf_counter() - t1)
        if out.kind == READY and self.verifier is not None and not self.sequential:
            self._run_model(out)  # global mode: the model's half of the global step, in this thread
        return out

    def _run_model(self, out: Result) -> None:
        """The model's pose and the database neighbours of a READY result (``model_estimate``,
        ``neighbours``). In global mode :meth:`prepare` does this, so the node's first thread carries
        the model while the second registers the previous scan's hypotheses."""
        t0 = time.perf_counter()
        out.model_estimate = self._localize(out)
        t1 = time.perf_counter()
        out.neighbours = self._neighbours(out.features[-1], out.cloud, self.verifier.config,
                                          self._code_of(out))
        out.timings.update(localize=t1 - t0, neighbours=time.perf_counter() - t1)

    def encode_batch(self, points_list) -> list:
        """Scans [(N_i, 3)] -> their frame codes (``estimator.FrameCode``: F_P and, with a feature
        database, the nearest entries), found once per scan and kept in the tuple buffer."""
        from bevdiffloc_core.estimator import FrameCode

        est = self.estimator
        if callable(getattr(est, "code_batch", None)):
            return est.code_batch(points_list)
        if callable(getattr(est, "encode_batch", None)):
            return [FrameCode(f) for f in est.encode_batch(points_list)]
        return [FrameCode(est.encode(p)) for p in points_list]

    @property
    def lookup_pose(self) -> bool:
        """Whether the model's pose is the database lookup (``model_pose: lookup``), not the denoiser."""
        return self.params.model_pose == "lookup"

    def estimates(self, results: list[Result]) -> list:
        """The model's PoseEstimates of READY results (one call for the batch), or the ValueError
        they raised: the database lookup of each newest scan, or the denoiser on the tuples (fused
        with the newest scan's nearest entries under ``model_pose: fused``)."""
        if self.lookup_pose:
            out = []
            for r in results:
                try:
                    out.append(self.estimator.lookup(r.codes[-1]))
                except ValueError as exc:
                    out.append(exc)
            return out
        import torch

        guide = self._guide([r.codes for r in results])
        kw = {"num_samples": results[0].num_samples, "steps": self.steps, "seed": self.seed}
        if guide is not None:
            kw["neighbours"] = guide
        if len(results) == 1:  # the node's one-tuple call
            if guide is not None:
                kw["neighbours"] = tuple(g[0] for g in guide)
            ests = [self.estimator.localize(results[0].features, **kw)]
        else:
            ests = self.estimator.localize_batch(torch.stack([r.features for r in results]), **kw)
        if self.params.model_pose == "fused" and callable(getattr(self.estimator, "fuse", None)):
            # the samples with the newest scan's nearest entries (none: the denoiser's pose as it is)
            ests = [self.estimator.fuse(e, r.codes[-1]) if r.codes and r.codes[-1].poses is not None else e
                    for e, r in zip(ests, results, strict=True)]
        return ests

    def _guide(self, codes):
        guide_of = getattr(self.estimator, "guide_of", None)
        return guide_of(codes) if callable(guide_of) and codes and codes[0] is not None else None

    def _localize(self, out: Result):
        """The estimator's PoseEstimate of a READY tuple, or the ValueError it raised."""
        try:
            return self.estimates([out])[0]
        except ValueError as exc:  # e.g. every sample non-finite
            return exc

    def finish(self, out: Result) -> Result:
        """Localise a READY result (any other is returned as it is); safe in another thread than prepare.

        With a map and ``tracking``: the track's prediction is registered first (fine stage); the model
        runs only when there is no verified track, when the model check is due (``model_check_period``)
        or when a global step was requested."""
        if out.kind != READY:
            return out
        if out.model_estimate is not None:  # global mode: prepare() ran the model
            return self.complete(out, out.model_estimate)
        tracked = None
        if self.sequential and self.tracker.active and not self._force_global:
            t0 = time.perf_counter()
            out.scan = self.verifier.matcher.prepare(out.cloud)
            tracked = self.verifier.track(out.scan, self.tracker.predict(out.stamp_ns))
            out.timings["track"] = time.perf_counter() - t0
            if tracked.verified and not self.tracker.check_due(out.stamp_ns):
                return self.complete(out, None, tracked)
        if out.features is None:  # tracking only (no tuple yet) and the track failed
            out.kind, out.reason, out.detail = BUFFERING, NO_TUPLE_YET, "track lost and no full tuple yet"
            out.cloud = out.scan = None
            self.tracker.reset()
            return out
        t0 = time.perf_counter()
        est = self._localize(out)
        out.timings["localize"] = time.perf_counter() - t0
        return self.complete(out, est, tracked)

    @property
    def steps(self) -> int:
        """DDIM steps per sample: ``hypothesis_steps`` with a map (the model's samples are hypotheses the
        map checks), else ``steps``."""
        return self.params.hypothesis_steps if self.verifier is not None else self.params.steps

    @property
    def seed(self) -> int | None:
        """The sampler seed passed with every tuple (None = the estimator's running generator)."""
        return None if self.params.seed < 0 else self.params.seed

    def decode(self, msg, index: int = 0):
        """A PointCloud2 (rclpy or rosbags message) -> ``bags.Frame`` (points (N, 3) float32, finite
        only), or the REJECTED result (``too_many_points`` before decoding, ``bad_cloud``,
        ``all_non_finite``); ``index``: the scan's position in the stream (frames-mode tuples)."""
        from bevdiffloc_core.bags import Frame
        from bevdiffloc_core.pointcloud import PointCloudError, cloud_dtype, read_xyz

        stamp = stamp_ns_of(msg)
        frame = Frame(stamp, np.zeros((0, 3), np.float32), None, str(msg.header.frame_id), None, int(index))
        try:
            declared = int(msg.height) * int(msg.width)
        except (AttributeError, TypeError, ValueError) as exc:
            return self.reject(self._fail(frame, REJECTED, BAD_CLOUD, f"unreadable height/width: {exc}"))
        if declared > self.params.max_points:  # refused before any decoding work
            return self.reject(self._too_many(frame, declared))
        try:
            cloud_dtype(msg)  # every field must fit in point_step, not only x, y, z
            frame.points = read_xyz(msg)
        except PointCloudError as exc:
            return self.reject(self._fail(frame, REJECTED, BAD_CLOUD, str(exc), declared))
        except (ValueError, TypeError, OverflowError) as exc:  # numpy on inconsistent buffers
            text = f"cannot decode the cloud: {exc}"
            return self.reject(self._fail(frame, REJECTED, BAD_CLOUD, text, declared))
        if len(frame.points) == 0 and declared > 0:
            return self.reject(self._fail(frame, REJECTED, ALL_NON_FINITE,
                                          f"all {declared} points have NaN/inf coordinates", declared))
        return frame

    def prepare_cloud(self, msg, index: int = 0, num_samples: int | None = None) -> Result:
        """:meth:`decode` then :meth:`prepare` (the node's first stage)."""
        frame = self.decode(msg, index)
        return frame if isinstance(frame, Result) else self.prepare(frame, num_samples)

    # ------------------------------------------------------------------ the pieces
    def _fail(self, frame, kind: str, reason: str, detail: str, points: int = 0) -> Result:
        return Result(index=int(frame.index), stamp_ns=int(frame.stamp_ns), kind=kind, reason=reason,
                      detail=detail, points=points, gt=self._gt(frame))

    def _too_many(self, frame, n: int) -> Result:
        return self._fail(frame, REJECTED, TOO_MANY_POINTS, f"cloud has {n} points > max_points="
                          f"{self.params.max_points}; downsample it upstream or raise max_points", n)

    def check(self, frame) -> Result | None:
        """The REJECTED result for a frame that cannot be used by itself, else None (changes nothing)."""
        p = self.params
        if getattr(frame, "error", None) is not None:
            return self._fail(frame, REJECTED, BAD_CLOUD, str(frame.error))
        n = 0 if frame.points is None else len(frame.points)
        if n > p.max_points:
            return self._too_many(frame, n)
        if n == 0:
            return self._fail(frame, REJECTED, EMPTY_CLOUD, "cloud has no points")
        if n < p.min_points:
            text = f"{n} finite points < min_points={p.min_points}"
            return self._fail(frame, REJECTED, TOO_FEW_POINTS, text, n)
        return None

    def reject(self, result: Result) -> Result:
        """Record a rejected scan (a later tuple that wants it says so: ``tuple_frame_invalid``)."""
        key = result.index * _NS if self.params.tuple_spacing_frames else result.stamp_ns
        self._rejected.append((key, result.index, result.reason))
        return result

    def add(self, frame, code, num_samples: int | None = None) -> Result:
        """Cache an accepted frame's code (``estimator.FrameCode``, or a bare feature (D,)): BUFFERING,
        or READY with the tuple's features (T, D) and codes."""
        import torch

        from bevdiffloc_core.estimator import FrameCode

        if not isinstance(code, FrameCode):
            code = FrameCode(code)
        key = self._key(frame)
        event = self.buffer.add(key, (int(frame.index), code))
        if event != ADDED:
            self._rejected.clear()
        out = Result(index=int(frame.index), stamp_ns=int(frame.stamp_ns), kind=BUFFERING,
                     points=len(frame.points), buffer_event=event, gt=self._gt(frame))
        horizon = key - self.buffer.span_ns - self.buffer.tolerance_ns
        while self._rejected and self._rejected[0][0] < horizon:
            self._rejected.popleft()
        selected = self.buffer.select()
        if self.verifier is not None and (selected is not None or (self.sequential and self.tracker.active)):
            out.cloud = frame.points  # registered in finish(); a track needs no tuple
        if selected is None:
            out.reason, out.detail = self._why_no_tuple(key)
            if out.cloud is not None:
                out.kind = READY
            return out
        out.kind, out.exact_tuple = READY, self.buffer.last_exact
        out.tuple = tuple(e.feature[0] for e in selected)
        out.codes = tuple(e.feature[1] for e in selected)
        out.features = torch.stack([c.feature for c in out.codes])
        out.num_samples = int(num_samples or self.params.num_samples)
        return out

    def _why_no_tuple(self, key: int) -> tuple[str, str]:
        wanted = self.buffer.wanted_stamps(key)[:-1]
        tol = self.buffer.tolerance_ns
        bad = [(i, r) for k, i, r in self._rejected if any(abs(k - w) < tol for w in wanted)]
        if bad:
            return TUPLE_FRAME_INVALID, "; ".join(f"scan {i}: {r}" for i, r in bad)
        return NO_TUPLE_YET, "no full past tuple yet (buffer filling, or reset)"

    def complete(self, out: Result, est, tracked=None) -> Result:
        """A READY result with the estimator's ``PoseEstimate`` (or the ValueError it raised, or None when
        the model did not run) -> POSE or REJECTED (``estimator_error``, ``non_finite_pose``). With a
        map, the pose is the verifier's (see :meth:`_map_pose`); ``tracked``: the tracking step's verdict."""
        if self.verifier is None:
            out = self._from_model(out, est)
            if out.ok:
                out.mode, out.model_pose = "model", out.pose.copy()
            return out
        t0 = time.perf_counter()
        try:
            return self._map_pose(out, est, tracked)
        finally:
            out.cloud = out.scan = out.model_estimate = out.neighbours = out.codes = None
            out.timings["verify"] = time.perf_counter() - t0

    def _map_pose(self, out: Result, est, tracked) -> Result:
        """Global step on the model's hypotheses (when the model ran), then the choice between it and the
        track: a verified track stays unless the global step verifies a pose elsewhere with a clearly
        higher inlier ratio; else a verified global pose; else the model's pose, unverified."""
        from bevdiffloc_core.mapping.verifier import hypotheses_of

        v, cfg = self.verifier, self.verifier.config
        feature = None if out.features is None else out.features[-1]
        glob = None
        if est is not None and not isinstance(est, ValueError):
            if out.scan is None:
                out.scan = v.matcher.prepare(out.cloud)
            scan = out.scan
            neighbours = out.neighbours
            if neighbours is None:
                neighbours = self._neighbours(feature, out.cloud, cfg, self._code_of(out))
            hyps = hypotheses_of(est, neighbours, cfg)
            limit = None
            if tracked is not None and tracked.verified and not self._force_global:  # the model check
                hyps = [(h, src) for h, src in hyps
                        if np.hypot(*(h[:2] - tracked.T[:2, 3])) > cfg.dedup_distance]
                limit = cfg.check_hypotheses
            glob = v.global_step(scan, hyps, limit=limit)
            self.tracker.checked(out.stamp_ns)
            if glob is not None:
                out.hypotheses = np.array([self._to_base(h)[0] for h in glob.hypotheses]).reshape(-1, 3)
        forced, self._force_global = self._force_global, False
        if tracked is not None and tracked.verified and not forced:
            switch = (glob is not None and glob.verified
                      and glob.inlier_ratio > tracked.inlier_ratio + cfg.switch_margin
                      and np.hypot(*(glob.T[:2, 3] - tracked.T[:2, 3])) > cfg.dedup_distance)
            chosen, mode = (glob, "global") if switch else (tracked, "tracking")
        elif glob is not None and glob.verified:
            chosen, mode = glob, "global"
        else:
            chosen, mode = None, "unverified"
        if chosen is None:  # the model's pose and covariance, marked unverified
            self.tracker.reset()
            best = max((r for r in (glob, tracked) if r is not None), key=lambda r: r.inlier_ratio,
                       default=None)
            out = self._from_model(out, est)  # est is never None here: the model runs when a track fails
            if out.ok:
                out.verified, out.mode = False, mode
                out.inlier_ratio = math.nan if best is None else best.inlier_ratio
                out.model_pose = out.pose.copy()
            return out
        if isinstance(est, ValueError) or est is None:
            out.model_pose = None
        else:
            out.model_pose = self._to_base(est.pose)[0]
        if self.params.tracking:
            self.tracker.update(chosen.T, out.stamp_ns)
        from bevdiffloc_core.estimator import PoseEstimate

        x, y, yaw = (float(a) for a in chosen.pose)
        in_bounds = bool(self.estimator.in_bounds(x, y)) if hasattr(self.estimator, "in_bounds") else True
        reg_est = PoseEstimate(x=x, y=y, yaw=yaw, covariance=chosen.cov3,
                               confidence=float(chosen.inlier_ratio), samples=np.zeros((0, 3)),
                               in_bounds=in_bounds)
        pose, cov_b = sensor_to_base(x, y, yaw, chosen.cov3, self._T_sensor_base)
        flags = () if in_bounds else ("out_of_bounds",)
        scale = self.params.flag_covariance_scale if flags else 1.0
        cov6 = covariance6(cov_b * scale, self.params.unknown_variance)
        out.features = out.codes = None
        out.kind, out.reason, out.estimate = POSE, None, reg_est
        out.pose, out.cov3, out.covariance, out.flags = pose, cov_b, cov6, flags
        out.verified, out.inlier_ratio = True, float(chosen.inlier_ratio)
        out.mode, out.source = mode, chosen.source
        return out

    @staticmethod
    def _code_of(out: Result):
        """The newest scan's frame code, or None."""
        return out.codes[-1] if out.codes else None

    def _set_query_k(self) -> None:
        """Let the estimator's one query per scan keep as many entries per turn as the map
        verifier's hypotheses take (``neighbour_hypotheses``, ``turn_hypotheses``)."""
        est = self.estimator
        if self.verifier is not None and hasattr(est, "query_k") and self._database is not None:
            cfg = self.verifier.config
            est.query_k = max(int(est.neighbours_k), int(cfg.neighbours), int(cfg.turn_neighbours))

    def _neighbours(self, feature, points, cfg, code=None) -> np.ndarray | None:
        """Database neighbours of the newest scan as sensor poses (K, 3): the ``cfg.neighbours`` nearest
        to its feature, then, for each exact 90-degree turn k = 1..3 of its BEV image (``cfg.turn_neighbours``
        > 0), the nearest entries of the turned image's feature with k * 90 degrees added to their yaw: a
        heading that no training view had is then found from the views of the same place at another one.
        ``code``: the scan's frame code: its per-turn entries (``turn_idx``, from the scan's one query)
        are used when it holds enough of them (no second query), else its turn features (``turns``, no
        second encoding)."""
        db = self._database
        if db is None or feature is None or not cfg.neighbours:
            return None
        idx = getattr(code, "turn_idx", None)
        if idx is not None and idx.shape[1] >= max(cfg.neighbours, cfg.turn_neighbours) and \
                (idx.shape[0] == 4 or not cfg.turn_neighbours):
            turned = db.turn_poses(idx)
            poses = [turned[0, :cfg.neighbours]]
            if cfg.turn_neighbours:
                poses += [turned[k, :cfg.turn_neighbours] for k in (1, 2, 3)]
            return np.concatenate(poses)
        poses = [db.neighbours(feature, cfg.neighbours)[0]]
        turns = getattr(code, "turns", None)
        turned = turns[1:4] if turns is not None and len(turns) == 4 else None
        if turned is None and cfg.turn_neighbours and points is not None and \
                hasattr(self.estimator, "encode_images"):
            image = self.estimator.bev(points)
            turned = self.estimator.encode_images(np.stack([np.rot90(image, k).copy() for k in (1, 2, 3)]))
        if cfg.turn_neighbours and turned is not None:
            idx = db.query(turned, cfg.turn_neighbours)[1].numpy()
            for k in (1, 2, 3):
                p = db.poses[idx[k - 1]].copy()
                p[:, 2] = wrap_angle(p[:, 2] + k * math.pi / 2)
                poses.append(p)
        return np.concatenate(poses)

    def _to_base(self, pose3) -> tuple[np.ndarray, np.ndarray]:
        x, y, yaw = (float(v) for v in pose3)
        return sensor_to_base(x, y, yaw, np.zeros((3, 3)), self._T_sensor_base)

    def _from_model(self, out: Result, est) -> Result:
        """The model's estimate -> POSE (base frame, flags, covariance) or REJECTED."""
        p = self.params
        out.features = out.codes = None
        if est is None:
            out.kind, out.reason, out.detail = REJECTED, ESTIMATOR_ERROR, "the model did not run"
            return out
        if isinstance(est, ValueError):
            out.kind, out.reason, out.detail = REJECTED, ESTIMATOR_ERROR, str(est)
            return out
        cov3 = np.asarray(est.covariance, dtype=np.float64)
        vals = np.array([est.x, est.y, est.yaw], dtype=np.float64)
        if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(cov3))):
            out.kind, out.reason = REJECTED, NON_FINITE_POSE
            out.detail = (f"the model returned x={est.x} y={est.y} yaw={est.yaw}, covariance finite: "
                          f"{bool(np.all(np.isfinite(cov3)))}; nothing published")
            return out
        pose, cov_b = sensor_to_base(est.x, est.y, est.yaw, cov3, self._T_sensor_base)
        flags = []
        if not est.in_bounds:
            flags.append("out_of_bounds")
        if est.confidence < p.confidence_threshold:
            flags.append("low_confidence")
        cov6 = covariance6(cov_b * p.flag_covariance_scale if flags else cov_b, p.unknown_variance)
        if not np.all(np.isfinite(cov6)):
            out.kind, out.reason, out.detail = REJECTED, NON_FINITE_POSE, "the covariance overflowed"
            return out
        out.kind, out.reason, out.estimate = POSE, None, est
        out.pose, out.cov3, out.covariance = pose, cov_b, cov6
        out.flags = tuple(flags)
        return out

    def _gt(self, frame) -> np.ndarray | None:
        """Ground truth of the base frame (x, y, yaw) from the frame's ``T_map_sensor``, or None."""
        if getattr(frame, "pose", None) is None:
            return None
        return pose2d_of(np.asarray(frame.pose, dtype=np.float64) @ self._T_sensor_base)

    def warmup(self, repeats: int = 2) -> float:
        """Run encode + localize on a synthetic cloud (the buffer is untouched); returns seconds taken."""
        import torch

        rng = np.random.default_rng(0)
        ang, rad = rng.uniform(-np.pi, np.pi, 20000), rng.uniform(3.0, 40.0, 20000)
        pts = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-1.5, 3.0, 20000)], 1)
        t0 = time.perf_counter()
        for _ in range(repeats):
            code = self.encode_batch([pts.astype(np.float32)])[0]
            fake = Result(index=0, stamp_ns=0, kind=READY, codes=(code,) * self.tuple_size,
                          features=torch.stack([code.feature] * self.tuple_size),
                          num_samples=self.params.num_samples)
            self.estimates([fake])
        return time.perf_counter() - t0
