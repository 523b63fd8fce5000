"""The localizer node's counters, rate-limited warnings and ``/diagnostics`` status (no rclpy here).

:class:`Counters` is what the node counts (thread-safe): frames in / out, skips, rejections by
reason (``bevdiffloc_core.localizer.REASONS``), buffering, flags, stand-ins, tuple hand-overs, buffer
resets and the arrival -> publish latency. ``stats()`` is a dict (the diagnostics' key/values),
``status_line()`` the periodic log line, :func:`diagnostic_status` the level, message and values
of the ``DiagnosticStatus`` the node publishes.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

from bevdiffloc_core.localizer import BUFFERING, POSE, REJECTED

__all__ = ["RateLimiter", "LatencyStats", "Counters", "diagnostic_status", "buffer_warning", "flag_warning"]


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


class Counters:
    """The node's counters; every method takes the lock (the subscription, both workers and the
    timers update and read them)."""

    NAMES = ("frames_in", "frames_out", "processed", "skipped", "buffering", "flagged", "resets",
             "substituted", "tuples_ready", "tuples_done", "verified", "unverified", "tracking",
             "global_steps")

    def __init__(self) -> None:
        self.lock = threading.Lock()
        for name in self.NAMES:
            setattr(self, name, 0)
        self.rejected: dict[str, int] = {}
        self.latency = LatencyStats()
        self.last_confidence = float("nan")
        self.last_input: float | None = None  # time.monotonic() of the last scan that arrived
        self.last_mode = ""
        self.last_inlier_ratio = float("nan")

    def add(self, name: str, n: int = 1) -> None:
        with self.lock:
            setattr(self, name, getattr(self, name) + n)

    def reject(self, reason: str) -> None:
        with self.lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def published(self, latency_s: float, confidence: float, flagged: bool, substituted: bool,
                  result=None) -> None:
        """One published pose; ``result`` (a localizer Result) adds the map's counters: verified,
        unverified, tracking, global steps (a scan with hypotheses), the mode and inlier ratio."""
        with self.lock:
            self.frames_out += 1
            self.latency.add(latency_s)
            self.last_confidence = float(confidence)
            self.flagged += int(flagged)
            self.substituted += int(substituted)
            if result is not None and result.verified is not None:
                self.verified += int(bool(result.verified))
                self.unverified += int(not result.verified)
                self.tracking += int(result.mode == "tracking")
                self.global_steps += int(result.hypotheses is not None)
                self.last_mode, self.last_inlier_ratio = result.mode, float(result.inlier_ratio)

    def stats(self) -> dict:
        """Counters, rejections by reason and latency percentiles (ms) as a dict."""
        with self.lock:
            out = {name: getattr(self, name) for name in self.NAMES}
            out["rejected"] = dict(self.rejected)
            out["latency_p50_ms"] = 1e3 * self.latency.percentile(50)
            out["latency_p95_ms"] = 1e3 * self.latency.percentile(95)
            out["last_confidence"] = self.last_confidence
            out["last_mode"] = self.last_mode
            out["last_inlier_ratio"] = self.last_inlier_ratio
        return out

    def status_line(self) -> str:
        s = self.stats()
        rej = sum(s["rejected"].values())
        detail = f" ({', '.join(f'{k} {v}' for k, v in sorted(s['rejected'].items()))})" if rej else ""
        return (f"frames in {s['frames_in']}, out {s['frames_out']}, skipped {s['skipped']}, "
                f"buffering {s['buffering']}, rejected {rej}{detail}, flagged {s['flagged']}, "
                f"substituted {s['substituted']}, "
                f"latency p50 {s['latency_p50_ms']:.0f} ms p95 {s['latency_p95_ms']:.0f} ms, "
                f"last confidence {s['last_confidence']:.2f}"
                + (f", verified {s['verified']}, unverified {s['unverified']}, tracking {s['tracking']}, "
                   f"global steps {s['global_steps']}, last {s['last_mode']} (inlier ratio "
                   f"{s['last_inlier_ratio']:.2f})" if s["last_mode"] else ""))


def diagnostic_status(counters: Counters, last, topic: str, idle_s: float = 5.0) -> tuple[str, str, dict]:
    """("ok" | "warn", message, key -> value text) of the node's status.

    ``last``: the last ``localizer.Result`` (or None); no input for ``idle_s`` seconds warns.
    """
    s = counters.stats()
    idle = counters.last_input is None or time.monotonic() - counters.last_input > idle_s
    if idle:
        level, message = "warn", f"no scans on {topic}"
    elif last is not None and last.kind == REJECTED:
        level, message = "warn", f"last scan skipped: {last.reason}"
    elif last is not None and last.kind == POSE and last.flags:
        level, message = "warn", f"last pose flagged: {', '.join(last.flags)}"
    elif last is not None and last.kind == POSE and last.verified is False:
        level, message = "warn", (f"last pose unverified (inlier ratio {last.inlier_ratio:.2f}): the model's "
                                  "pose, not confirmed by the map")
    elif last is not None and last.kind == POSE and last.verified:
        level, message = "ok", f"{last.mode}: verified (inlier ratio {last.inlier_ratio:.2f})"
    elif last is not None and last.kind == BUFFERING:
        level, message = "ok", "filling the tuple buffer"
    else:
        level, message = "ok", "localising"
    values = {k: v for k, v in s.items() if k != "rejected"}
    values.update({f"rejected_{k}": v for k, v in s["rejected"].items()})
    return level, message, {k: f"{v:.3f}" if isinstance(v, float) else str(v) for k, v in values.items()}


def buffer_warning(result) -> tuple[str, str] | None:
    """(warning key, text) when the scan reset the tuple buffer (stamps back, or a gap), else None."""
    if result.buffer_event == "added":
        return None
    if result.buffer_event == "reset_backwards":
        return "stamp_backwards", (f"scan stamp {result.stamp_ns} ns is not after the previous scan's "
                                   "(bag loop or clock jump): tuple buffer reset")
    return "stamp_gap", (f"gap before scan {result.stamp_ns} ns is longer than the tuple span: "
                         "tuple buffer reset")


def flag_warning(result, bounds, params) -> str:
    """Why a published pose is flagged (``out_of_bounds``: outside ``bounds``, the checkpoint's trained
    area [xmin, ymin, xmax, ymax]; ``low_confidence``), for the rate-limited warning."""
    est = result.estimate
    why = []
    if "out_of_bounds" in result.flags:
        why.append(f"pose ({est.x:.1f}, {est.y:.1f}) is outside the trained area {bounds}")
    if "low_confidence" in result.flags:
        why.append(f"confidence {est.confidence:.2f} < {params.confidence_threshold}")
    return (f"scan at {result.stamp_ns} ns: {'; '.join(why)}; covariance inflated "
            f"x{params.flag_covariance_scale:g}")
