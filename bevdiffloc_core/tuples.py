"""Stamp-based 3-frame tuple buffer for the live node, and the scan path's tuple stage (pure logic: no
ROS, no torch).

The model localises the newest frame of a tuple of past frames, oldest -> newest, spaced by
``spacing_s`` seconds (ARCHITECTURE "Tuples": frames ``i - 2s, i - s, i``). Offline tools pick frames
by index; a live node sees scans at 10 or 20 Hz (and skips some when inference is slower than the
input), so this buffer picks them by stamp:

* every processed scan is added once with its cached feature (``add``);
* ``select()`` returns the tuple ending at the newest scan: for each wanted stamp
  ``t - k * spacing`` (k = size-1 .. 1) the cached scan nearest to it, less than ``tolerance_s``
  away (ties go to the older scan), strictly older than the next slot's pick. ``None`` while no such
  scans exist: **before the buffer is full no pose is produced** (at 10 Hz with the default 0.2 s
  spacing the first pose comes with the 5th scan, at 20 Hz with the 9th);
* a stamp at or before the newest cached one (a looping bag, a restarted driver, a clock jump
  back) **resets** the buffer: the old scans are dropped and the new scan starts a fresh buffer;
* a gap longer than ``max_gap_s`` between consecutive processed scans also resets (the robot may
  have moved arbitrarily, so older scans would give a wrong tuple);
* optionally (``fallback_tolerance_s``), when a wanted scan is missing because it was skipped (the node
  could not keep up) although the buffer reaches back over the whole tuple span, the nearest scan
  at most ``fallback_tolerance_s`` away stands in for it (``last_exact`` is then False). It never
  applies while the buffer is filling, so the first tuple comes exactly when the offline one does;
* scans older than the tuple span (plus tolerance) are pruned, so memory stays bounded.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

__all__ = ["TupleBuffer", "TupleEntry", "TupleStage", "Selection", "ADDED", "RESET_BACKWARDS", "RESET_GAP"]

ADDED = "added"
RESET_BACKWARDS = "reset_backwards"
RESET_GAP = "reset_gap"
#: why an accepted scan has no tuple (``result.REASONS``)
NO_TUPLE_YET = "no_tuple_yet"
TUPLE_FRAME_INVALID = "tuple_frame_invalid"

_NS = 1_000_000_000


@dataclass(frozen=True)
class TupleEntry:
    """One processed scan: its stamp (ns) and cached feature (any object, e.g. a (D,) tensor)."""

    stamp_ns: int
    feature: Any


class TupleBuffer:
    """Past-only frame selection by stamp for a ``size``-frame tuple.

    Args:
        spacing_s: wanted time between consecutive tuple frames, seconds (> 0).
        size: frames per tuple (>= 1); the newest is the scan being localised.
        tolerance_s: a cached scan must lie less than this (seconds) from a wanted stamp; default
            ``spacing_s / 4`` (0.05 s: stamp jitter is absorbed, but at 10 Hz the neighbour of a
            skipped scan, 0.1 s off, does not stand in for it, so tuples match the offline ones).
        max_gap_s: a gap between consecutive added scans longer than this resets the buffer;
            default ``(size - 1) * spacing_s + tolerance_s`` (the tuple span), ``None`` keeps the default.
        fallback_tolerance_s: None or 0 = exact tuples only; else a stand-in scan may be up to this
            far (inclusive, seconds; >= tolerance_s and < spacing_s) from a wanted stamp when no scan is
            within ``tolerance_s`` and the buffer spans the whole tuple (see the module docstring).

    Raises:
        ValueError: for a non-positive spacing, ``size < 1``, a non-positive tolerance, a tolerance of
            ``spacing_s`` or more (two slots could pick the same scan) or a non-positive gap.
    """

    def __init__(
        self,
        spacing_s: float = 0.2,
        size: int = 3,
        tolerance_s: float | None = None,
        max_gap_s: float | None = None,
        fallback_tolerance_s: float | None = None,
    ) -> None:
        if not spacing_s > 0:
            raise ValueError(f"TupleBuffer: spacing_s must be > 0 seconds, got {spacing_s!r}")
        if int(size) != size or size < 1:
            raise ValueError(f"TupleBuffer: size must be an integer >= 1, got {size!r}")
        tol = spacing_s / 4 if tolerance_s is None else tolerance_s
        if not 0 < tol < spacing_s:
            raise ValueError(
                f"TupleBuffer: tolerance_s must be in (0, spacing_s={spacing_s}) seconds, got {tol!r}"
            )
        span = (size - 1) * spacing_s + tol
        gap = span if max_gap_s is None else max_gap_s
        if not gap > 0:
            raise ValueError(f"TupleBuffer: max_gap_s must be > 0 seconds, got {max_gap_s!r}")
        fb = float(fallback_tolerance_s or 0.0)
        if fb and not tol <= fb < spacing_s:
            raise ValueError(
                f"TupleBuffer: fallback_tolerance_s must be 0 (off) or in [tolerance_s={tol}, "
                f"spacing_s={spacing_s}) seconds, got {fallback_tolerance_s!r}"
            )
        self.spacing_s = float(spacing_s)
        self.size = int(size)
        self.tolerance_s = float(tol)
        self.max_gap_s = float(gap)
        self.fallback_tolerance_s = fb
        self._spacing_ns = round(spacing_s * _NS)
        self._tol_ns = round(tol * _NS)
        self._fb_ns = round(fb * _NS)
        self._gap_ns = round(gap * _NS)
        self._span_ns = (self.size - 1) * self._spacing_ns + max(self._tol_ns, self._fb_ns)
        self._entries: list[TupleEntry] = []
        self.resets = 0
        #: Whether the last ``select()`` that returned a tuple found every scan within ``tolerance_s``.
        self.last_exact = True

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def span_ns(self) -> int:
        """How far back (ns) from the newest scan a tuple can reach: the cached window."""
        return self._span_ns

    @property
    def tolerance_ns(self) -> int:
        """``tolerance_s`` in integer nanoseconds."""
        return self._tol_ns

    @property
    def newest_stamp_ns(self) -> int | None:
        """Stamp of the newest cached scan, or None when empty."""
        return self._entries[-1].stamp_ns if self._entries else None

    def entries(self) -> list[TupleEntry]:
        """The cached scans, oldest -> newest (a copy)."""
        return list(self._entries)

    def reset(self) -> None:
        """Drop every cached scan."""
        self._entries.clear()

    def check(self, stamp_ns: int) -> str:
        """What ``add(stamp_ns, ...)`` would do, without changing anything.

        Returns ``ADDED``, ``RESET_BACKWARDS`` (stamp <= newest cached) or ``RESET_GAP``.
        """
        newest = self.newest_stamp_ns
        if newest is None:
            return ADDED
        if stamp_ns <= newest:
            return RESET_BACKWARDS
        if stamp_ns - newest > self._gap_ns:
            return RESET_GAP
        return ADDED

    def add(self, stamp_ns: int, feature: Any) -> str:
        """Cache a processed scan's feature; reset first on a jump back or a long gap.

        Returns the event: ``ADDED``, ``RESET_BACKWARDS`` or ``RESET_GAP`` (in both reset cases the
        scan is kept as the first of the fresh buffer).
        """
        stamp_ns = int(stamp_ns)
        event = self.check(stamp_ns)
        if event != ADDED:
            self._entries.clear()
            self.resets += 1
        self._entries.append(TupleEntry(stamp_ns, feature))
        cutoff = stamp_ns - self._span_ns
        while self._entries and self._entries[0].stamp_ns < cutoff:
            self._entries.pop(0)
        return event

    def wanted_stamps(self, stamp_ns: int) -> list[int]:
        """The stamps (ns) a tuple ending at ``stamp_ns`` wants, oldest -> newest."""
        return [int(stamp_ns) - k * self._spacing_ns for k in range(self.size - 1, -1, -1)]

    def select(self) -> list[TupleEntry] | None:
        """The tuple ending at the newest cached scan, oldest -> newest, or None if incomplete.

        Exact first (every scan less than ``tolerance_s`` from its wanted stamp); else, with a fallback
        tolerance and a buffer reaching back to the oldest wanted stamp, the stand-in tuple
        (``last_exact`` False).
        """
        if not self._entries:
            return None
        sel = self._pick(self._tol_ns, inclusive=False)
        if sel is not None:
            self.last_exact = True
            return sel
        oldest_wanted = self.wanted_stamps(self._entries[-1].stamp_ns)[0]
        if self._fb_ns and self._entries[0].stamp_ns < oldest_wanted + self._tol_ns:
            sel = self._pick(self._fb_ns, inclusive=True)
            if sel is not None:
                self.last_exact = False
        return sel

    def _pick(self, tol_ns: int, inclusive: bool) -> list[TupleEntry] | None:
        picked = [self._entries[-1]]
        candidates = self._entries[:-1]
        for want in self.wanted_stamps(picked[0].stamp_ns)[-2::-1]:
            best = None
            best_d = None
            for e in candidates:
                if e.stamp_ns >= picked[-1].stamp_ns:
                    break
                d = abs(e.stamp_ns - want)
                near = d <= tol_ns if inclusive else d < tol_ns
                if near and (best_d is None or d < best_d):
                    best, best_d = e, d
            if best is None:
                return None
            picked.append(best)
        return picked[::-1]

    def features(self) -> list[Any] | None:
        """Features of ``select()``'s tuple, oldest -> newest, or None if incomplete."""
        sel = self.select()
        return None if sel is None else [e.feature for e in sel]


#: the tuple parameters (``LocalizerParams``): a change of any empties the buffer
TUPLE_PARAMS = ("tuple_spacing", "tuple_spacing_frames", "tuple_tolerance", "tuple_fallback_tolerance")


@dataclass(frozen=True)
class Selection:
    """What adding a scan gave: the buffer ``event``, the tuple's cached items oldest -> newest
    (``items``, None without a full tuple), whether every pick was exact, and, without a tuple, why
    (``reason``: ``no_tuple_yet`` or ``tuple_frame_invalid``, with ``detail``)."""

    event: str
    items: tuple | None
    exact: bool = True
    reason: str = ""
    detail: str = ""


class TupleStage:
    """The tuple buffer of one stream with its rejected-scan bookkeeping.

    The pose of scan ``t`` comes from the past-only tuple ``t - 2s, t - s, t``, by stamp
    (``tuple_spacing`` s, each within ``tuple_tolerance``; a skipped scan may be stood in for by its
    neighbour within ``tuple_fallback_tolerance``) or, with ``tuple_spacing_frames`` N, by frame index
    (``i - 2N, i - N, i``, exact). A stamp at or before the previous one, or a gap longer than the tuple
    span, resets the buffer. Rejected scans are remembered over the tuple span, so that a tuple that
    wants one says so (``tuple_frame_invalid``, naming the scan) instead of ``no_tuple_yet``.
    """

    def __init__(self, params, size: int) -> None:
        self.size = int(size)
        self._rejected: deque[tuple[int, int, str]] = deque()  # (key, index, reason), recent
        self._values: tuple | None = None
        self.configure(params)

    def configure(self, params) -> None:
        """Take the tuple parameters; new ones empty the buffer."""
        values = tuple(getattr(params, k) for k in TUPLE_PARAMS)
        if self._values == values:
            return
        self._values = values
        self.by_frames = bool(params.tuple_spacing_frames)
        if self.by_frames:  # by index: key = index seconds, exact picks only
            self.buffer = TupleBuffer(spacing_s=float(params.tuple_spacing_frames), size=self.size,
                                      tolerance_s=0.5)
        else:
            self.buffer = TupleBuffer(spacing_s=params.tuple_spacing, size=self.size,
                                      tolerance_s=params.tuple_tolerance,
                                      fallback_tolerance_s=params.tuple_fallback_tolerance)
        self._rejected.clear()

    def reset(self) -> None:
        """Forget every cached and rejected scan."""
        self.buffer.reset()
        self._rejected.clear()

    def key(self, index: int, stamp_ns: int) -> int:
        """A scan's position for the buffer, ns: its stamp, or its index in seconds."""
        return int(index) * _NS if self.by_frames else int(stamp_ns)

    def reject(self, index: int, stamp_ns: int, reason: str) -> None:
        """Remember a rejected scan (a later tuple that wants it says so)."""
        self._rejected.append((self.key(index, stamp_ns), int(index), reason))

    def add(self, index: int, stamp_ns: int, item: Any) -> Selection:
        """Cache an accepted scan's ``item`` (its frame code) and select the tuple that ends at it."""
        key = self.key(index, stamp_ns)
        event = self.buffer.add(key, (int(index), item))
        if event != ADDED:
            self._rejected.clear()
        horizon = key - self.buffer.span_ns - self.buffer.tolerance_ns
        while self._rejected and self._rejected[0][0] < horizon:
            self._rejected.popleft()
        selected = self.buffer.select()
        if selected is None:
            return Selection(event, None, True, *self._why_no_tuple(key))
        return Selection(event, tuple(e.feature for e in selected), self.buffer.last_exact)

    def _why_no_tuple(self, key: int) -> tuple[str, str]:
        wanted = self.buffer.wanted_stamps(key)[:-1]
        tol = self.buffer.tolerance_ns
        bad = [(i, r) for k, i, r in self._rejected if any(abs(k - w) < tol for w in wanted)]
        if bad:
            return TUPLE_FRAME_INVALID, "; ".join(f"scan {i}: {r}" for i, r in bad)
        return NO_TUPLE_YET, "no full past tuple yet (buffer filling, or reset)"
