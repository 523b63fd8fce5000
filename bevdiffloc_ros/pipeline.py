"""What the localizer does with one scan, without ROS: decode, check, encode once, tuple, localise, flag.

:class:`ScanProcessor` turns a PointCloud2 (any object with the PointCloud2 attributes, e.g. an
rclpy message) into an :class:`Outcome`:

* ``REJECTED`` with a ``problem`` key when the scan is unusable — ``too_many_points`` (more than
  ``max_points``; refused before decoding), ``bad_cloud`` (missing x/y/z, a field past
  ``point_step``, data shorter than the header says, unsupported types), ``empty_cloud``,
  ``all_non_finite`` (only NaN/inf points), ``too_few_points`` (< ``min_points``),
  ``non_finite_estimate`` (the model returned NaN; never published). Rejected scans are not
  added to the tuple buffer.
* ``BUFFERING`` when the scan was encoded and cached but no complete tuple exists yet: **no pose
  is published until three scans at the wanted offsets exist** (t, t - spacing, t - 2 spacing,
  each within ``tuple_tolerance``): with 0.2 s spacing the 5th scan at 10 Hz, the 9th at 20 Hz.
  A stamp at or before the previous scan's (a looping bag, a restarted driver) resets the buffer
  (``buffer_event`` = ``reset_backwards``, warned); so does a gap longer than the tuple span
  (``reset_gap``). The scan then starts the new buffer.
* when the node had to skip a scan that a later tuple wants, the nearest cached scan at most
  ``tuple_fallback_tolerance`` away stands in for it (``exact_tuple`` False; never while the buffer
  is filling), so one skip does not cost the two later poses as well;
* ``POSE`` with the pose of the base frame (x, y, yaw in the map frame) and its 6 x 6 covariance
  (x, y, z, roll, pitch, yaw; the (x, y, yaw) block from the samples, z/roll/pitch
  ``unknown_variance``). ``flags`` holds ``out_of_bounds`` (outside the checkpoint's trained
  area) and/or ``low_confidence`` (< ``confidence_threshold``); flagged covariances are multiplied
  by ``flag_covariance_scale``.

Each processed scan is encoded exactly once; its feature is cached in the tuple buffer.

:meth:`ScanProcessor.process` is :meth:`~ScanProcessor.prepare` (decode, encode, tuple: ``READY``
with the tuple's features when one exists) followed by :meth:`~ScanProcessor.finish` (the DDIM
samples, the pose, its covariance and flags); the node runs the two in separate threads so that
one scan is encoded while the previous one is denoised.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from bevdiffloc_core.geometry import euler_to_matrix, inv_se3, pose2d_of, se3, se3_from_pose2d, wrap_angle
from bevdiffloc_core.pointcloud import PointCloudError, cloud_dtype, read_xyz
from bevdiffloc_core.tuples import ADDED, TupleBuffer
from bevdiffloc_ros.params import LocalizerParams

__all__ = [
    "POSE",
    "READY",
    "BUFFERING",
    "REJECTED",
    "Outcome",
    "ScanProcessor",
    "RateLimiter",
    "LatencyStats",
    "covariance6",
    "sensor_to_base",
    "stamp_ns_of",
    "yaw_quaternion",
]

POSE = "pose"
READY = "ready"  # a tuple's features are ready for the denoiser (prepare -> finish)
BUFFERING = "buffering"
REJECTED = "rejected"


def stamp_ns_of(msg) -> int:
    """Header stamp of a message in integer nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` radians about z."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def covariance6(cov3: np.ndarray, unknown_variance: float = 1.0e6) -> np.ndarray:
    """3 x 3 covariance of (x, y, yaw) -> 6 x 6 of (x, y, z, roll, pitch, yaw) (ROS order).

    Rows/columns 0, 1, 5 take the (x, y, yaw) block with its cross terms; z, roll and pitch are not
    estimated and get ``unknown_variance`` on the diagonal (the ROS convention for "unknown"), so
    the result is positive definite whenever ``cov3`` is.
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
    """Planar pose + covariance of the sensor -> those of the base frame.

    T_map_base = T_map_sensor @ T_sensor_base, with T_map_sensor the planar pose (x, y, yaw);
    the result is projected to (x, y, yaw). The covariance is propagated to first order:
    J = d(x_b, y_b, yaw_b)/d(x, y, yaw) = [[1, 0, -s dx - c dy], [0, 1, c dx - s dy], [0, 0, 1]]
    with (dx, dy) the base origin in the sensor frame and c, s = cos, sin(yaw).
    """
    T = se3_from_pose2d(x, y, yaw) @ T_sensor_base
    pose = pose2d_of(T)
    dx, dy = float(T_sensor_base[0, 3]), float(T_sensor_base[1, 3])
    c, s = math.cos(yaw), math.sin(yaw)
    J = np.array([[1.0, 0.0, -s * dx - c * dy], [0.0, 1.0, c * dx - s * dy], [0.0, 0.0, 1.0]])
    cov = J @ np.asarray(cov3, dtype=np.float64) @ J.T
    pose[2] = float(wrap_angle(pose[2]))
    return pose, cov


@dataclass
class Outcome:
    """Result of one scan (see the module docstring). ``pose`` (3,) and ``covariance`` (6, 6) for POSE."""

    stamp_ns: int
    kind: str
    problem: str | None = None
    detail: str = ""
    points: int = 0
    buffer_event: str = ADDED
    estimate: object | None = None
    pose: np.ndarray | None = None
    covariance: np.ndarray | None = None
    flags: tuple[str, ...] = ()
    num_samples: int = 0
    exact_tuple: bool = True
    timings: dict = field(default_factory=dict)
    features: object | None = None  # READY: the tuple's features (T, D), oldest -> newest


class RateLimiter:
    """At most one message per key every ``period_s`` seconds; counts what it holds back."""

    def __init__(self, period_s: float = 5.0, clock=time.monotonic) -> None:
        self.period_s = float(period_s)
        self._clock = clock
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def allow(self, key: str) -> tuple[bool, int]:
        """(print now?, how many of this key were held back since the last one printed)."""
        now = self._clock()
        last = self._last.get(key)
        if last is None or now - last >= self.period_s:
            self._last[key] = now
            return True, self._held.pop(key, 0)
        self._held[key] = self._held.get(key, 0) + 1
        return False, 0


class LatencyStats:
    """Rolling window of latencies (seconds) with percentiles."""

    def __init__(self, window: int = 1000) -> None:
        self._values: deque[float] = deque(maxlen=window)

    def add(self, seconds: float) -> None:
        self._values.append(float(seconds))

    def __len__(self) -> int:
        return len(self._values)

    def percentile(self, q: float) -> float:
        """q-th percentile in seconds (NaN when empty)."""
        return float(np.percentile(np.fromiter(self._values, float), q)) if self._values else float("nan")


class ScanProcessor:
    """One scan at a time through an :class:`~bevdiffloc_core.estimator.Estimator` (not thread-safe).

    ``estimator`` needs ``encode(points) -> (D,)``, ``localize(features (T, D), num_samples, steps,
    seed) -> PoseEstimate`` and ``config.tuple_size``. ``params`` is a validated LocalizerParams;
    change it with ``set_params`` (the tuple buffer is rebuilt when its settings change).
    """

    def __init__(self, estimator, params: LocalizerParams) -> None:
        self.estimator = estimator
        self.tuple_size = int(getattr(getattr(estimator, "config", None), "tuple_size", 3))
        self.params = params
        self.buffer = self._make_buffer(params)
        self._T_sensor_base = self._extrinsic(params)

    @staticmethod
    def _extrinsic(p: LocalizerParams) -> np.ndarray:
        x, y, z, roll, pitch, yaw = (float(v) for v in p.base_to_sensor)
        return inv_se3(se3(euler_to_matrix(roll, pitch, yaw), [x, y, z]))

    def _make_buffer(self, p: LocalizerParams) -> TupleBuffer:
        return TupleBuffer(spacing_s=p.tuple_spacing, size=self.tuple_size, tolerance_s=p.tuple_tolerance,
                           fallback_tolerance_s=p.tuple_fallback_tolerance)

    def set_params(self, params: LocalizerParams) -> None:
        """Apply new (validated) parameters; a new tuple spacing/tolerance empties the buffer."""
        old = self.params
        self.params = params
        keys = ("tuple_spacing", "tuple_tolerance", "tuple_fallback_tolerance")
        if any(getattr(old, k) != getattr(params, k) for k in keys):
            self.buffer = self._make_buffer(params)
        self._T_sensor_base = self._extrinsic(params)

    def warmup(self, repeats: int = 2) -> float:
        """Run encode + localize on a synthetic cloud (the buffer is untouched); returns seconds taken."""
        import torch

        rng = np.random.default_rng(0)
        ang = rng.uniform(-np.pi, np.pi, 20000)
        rad = rng.uniform(3.0, 40.0, 20000)
        z = rng.uniform(-1.5, 3.0, 20000)
        pts = np.stack([rad * np.cos(ang), rad * np.sin(ang), z], 1).astype(np.float32)
        t0 = time.perf_counter()
        for _ in range(repeats):
            f = self.estimator.encode(pts)
            self.estimator.localize(torch.stack([f] * self.tuple_size), num_samples=self.params.num_samples,
                                    steps=self.params.steps, seed=0)
        return time.perf_counter() - t0

    def _reject(self, stamp: int, problem: str, detail: str, points: int = 0) -> Outcome:
        return Outcome(stamp_ns=stamp, kind=REJECTED, problem=problem, detail=detail, points=points)

    def decode(self, msg) -> tuple[np.ndarray | None, Outcome | None]:
        """(points (N, 3) float32, None) or (None, REJECTED outcome) for one PointCloud2."""
        p = self.params
        stamp = stamp_ns_of(msg)
        try:
            declared = int(msg.height) * int(msg.width)
        except (AttributeError, TypeError, ValueError) as exc:
            return None, self._reject(stamp, "bad_cloud", f"unreadable height/width: {exc}")
        if declared > p.max_points:
            return None, self._reject(stamp, "too_many_points",
                                      f"cloud has {declared} points > max_points={p.max_points}; "
                                      "downsample it upstream or raise max_points", declared)
        try:
            cloud_dtype(msg)  # every field must fit in point_step, not only x, y, z
            pts = read_xyz(msg)
        except PointCloudError as exc:
            return None, self._reject(stamp, "bad_cloud", str(exc), declared)
        except (ValueError, TypeError, OverflowError) as exc:  # numpy on inconsistent buffers
            return None, self._reject(stamp, "bad_cloud", f"cannot decode the cloud: {exc}", declared)
        if len(pts) == 0:
            if declared == 0:
                return None, self._reject(stamp, "empty_cloud", "cloud has no points")
            return None, self._reject(stamp, "all_non_finite",
                                      f"all {declared} points have NaN/inf coordinates", declared)
        if len(pts) < p.min_points:
            return None, self._reject(stamp, "too_few_points",
                                      f"{len(pts)} finite points < min_points={p.min_points}", len(pts))
        return pts, None

    def process(self, msg, num_samples: int | None = None) -> Outcome:
        """Decode, check, encode, cache, and localise when a tuple exists (see the module docstring)."""
        return self.finish(self.prepare(msg, num_samples))

    def prepare(self, msg, num_samples: int | None = None) -> Outcome:
        """Decode, check, encode and cache one scan: REJECTED, BUFFERING, or READY with the tuple's
        ``features`` and ``num_samples`` set for :meth:`finish` (only this step touches the buffer)."""
        import torch

        p = self.params
        t0 = time.perf_counter()
        pts, rejected = self.decode(msg)
        if rejected is not None:
            return rejected
        stamp = stamp_ns_of(msg)
        t1 = time.perf_counter()
        feature = self.estimator.encode(pts)
        t2 = time.perf_counter()
        event = self.buffer.add(stamp, feature)
        out = Outcome(stamp_ns=stamp, kind=BUFFERING, points=len(pts), buffer_event=event,
                      timings={"decode": t1 - t0, "encode": t2 - t1})
        feats = self.buffer.features()
        if feats is None:
            return out
        out.kind, out.features = READY, torch.stack(list(feats))
        out.exact_tuple = self.buffer.last_exact
        out.num_samples = int(num_samples or p.num_samples)
        return out

    def finish(self, out: Outcome) -> Outcome:
        """Localise a READY outcome (any other is returned as it is): POSE, or REJECTED when the
        model's pose or covariance is not finite. Safe to run in another thread than prepare."""
        if out.kind != READY:
            return out
        p = self.params
        t2 = time.perf_counter()
        feats, out.features = out.features, None
        est = self.estimator.localize(feats, num_samples=out.num_samples, steps=p.steps,
                                      seed=None if p.seed < 0 else p.seed)
        out.timings["localize"] = time.perf_counter() - t2
        cov3 = np.asarray(est.covariance, dtype=np.float64)
        vals = np.array([est.x, est.y, est.yaw], dtype=np.float64)
        if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(cov3))):
            out.kind, out.problem = REJECTED, "non_finite_estimate"
            out.detail = "the model returned a non-finite pose or covariance; nothing published"
            return out
        pose, cov_b = sensor_to_base(est.x, est.y, est.yaw, cov3, self._T_sensor_base)
        flags = []
        if not est.in_bounds:
            flags.append("out_of_bounds")
        if est.confidence < p.confidence_threshold:
            flags.append("low_confidence")
        if flags:
            cov_b = cov_b * p.flag_covariance_scale
        cov6 = covariance6(cov_b, p.unknown_variance)
        if not np.all(np.isfinite(cov6)):
            out.kind, out.problem = REJECTED, "non_finite_estimate"
            out.detail = "the covariance overflowed; nothing published"
            return out
        out.kind, out.estimate, out.pose, out.covariance = POSE, est, pose, cov6
        out.flags = tuple(flags)
        return out
