"""The model check while tracking, answered a few scans later: :class:`DeferredCheck`.

While a verified track holds, the model checks it every ``model_check_period``: the encoder, the
database and the denoiser on the scan's tuple (about 140 ms with the shipped model on one core), then
a short global step on the hypotheses away from the track. Run on the checked scan itself, that work
delays it and the scans queued behind it (at 20 Hz, three to six of them a second). With
``model_check_delay`` > 0 the check runs beside the tracking instead, on a thread of its own, and its
answer is applied to the first scan stamped ``model_check_delay`` or more after the checked one. If
it is not ready by then, that scan waits for it. So the answer, and every pose after it, does not
depend on how fast the check ran: the node, ``bag_to_poses`` and the evaluation tools give the same
poses, with the thread or without it (``thread=False`` runs the check at once, in the caller).

One check is in flight at a time (``model_check_delay`` < ``model_check_period``, a parameter rule).
Its answer is dropped when the model must run on a scan anyway (the track failed, a global step was
requested), when the stream starts again (``Localizer.reset``), or when the stamps go backwards. The
caller waits for the dropped check first, so the model is never used by two threads at once.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

__all__ = ["DeferredCheck"]


class _Check:
    __slots__ = ("stamp_ns", "due_ns", "tracked", "future")

    def __init__(self, stamp_ns: int, due_ns: int, tracked, future: Future) -> None:
        self.stamp_ns, self.due_ns, self.tracked, self.future = stamp_ns, due_ns, tracked, future


class DeferredCheck:
    """At most one model check in flight, and when its answer is due (module docstring).

    ``thread``: run each check on a thread of its own (``localizer-check``, started with the first
    check); False runs it in :meth:`start`'s caller. The answers are the same either way. The slot is
    guarded by a lock, so a parameter change (:meth:`drop` from the node's parameter callback) may
    come while the scan path takes or starts a check; the waiting is done outside it."""

    def __init__(self, thread: bool = True) -> None:
        self.thread = bool(thread)
        self._pool: ThreadPoolExecutor | None = None
        self._check: _Check | None = None
        self._lock = threading.Lock()

    @property
    def pending(self) -> bool:
        """Whether a check was started and its answer not yet taken or dropped."""
        return self._check is not None

    def start(self, stamp_ns: int, due_ns: int, tracked, job: Callable[[], object]) -> None:
        """Run ``job`` (the check of the scan stamped ``stamp_ns``, whose track verdict was
        ``tracked``); its answer is due at the first scan stamped ``due_ns`` or later."""
        with self._lock:
            if self._check is not None:
                raise RuntimeError("a model check is already in flight; take its answer or drop it first")
            if self.thread:
                if self._pool is None:
                    self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="localizer-check")
                future = self._pool.submit(job)
            else:
                future = Future()
                try:
                    future.set_result(job())
                except BaseException as exc:  # raised where the answer is taken, as the thread's would be
                    future.set_exception(exc)
            self._check = _Check(int(stamp_ns), int(due_ns), tracked, future)

    def due(self, stamp_ns: int):
        """``(answer, tracked)`` of the check in flight when a scan stamped ``stamp_ns`` is due to take
        it (waiting for it if it is still running; its error is raised here), else None. A stamp before
        the checked scan's (the stream went back) drops it."""
        with self._lock:
            check = self._check
            if check is None or check.stamp_ns <= stamp_ns < check.due_ns:
                return None
            self._check = None
        if stamp_ns < check.stamp_ns:  # the stream went back: dropped
            check.future.exception()
            return None
        return check.future.result(), check.tracked

    def drop(self) -> None:
        """Forget the check in flight, once it has finished (its answer and any error are discarded)."""
        with self._lock:
            check, self._check = self._check, None
        if check is not None:
            check.future.exception()  # waits; the model is free afterwards

    def close(self) -> None:
        """Drop the check in flight and stop the thread (idempotent)."""
        self.drop()
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)
