"""Offline batching around the one :class:`~bevdiffloc_core.localizer.Localizer`: the same poses, fewer calls.

``localize_frames(localizer, frames, BatchOptions())`` gives exactly one ``localizer.Result`` per
input frame, in input order, equal to ``[localizer.feed(f) for f in frames]`` (the node's answer for
the same scans and parameters): the Localizer checks every frame, keeps the tuple buffer and turns
estimates into poses; this module only schedules the network calls. Accepted clouds are encoded
``encode_batch_size`` at a time (``Estimator.encode_batch``), each frame is then added to the
buffer in input order, and the ready tuples are denoised ``batch_size`` at a time
(``Estimator.localize_batch``, the same seed for every tuple: a tuple's samples do not depend on
its batch), which is where batching pays (at batch 1 the denoiser is bound by weight traffic).
With ``pipelined`` the denoiser runs in a second thread while the next scans are read and encoded.
A batch whose ``localize_batch`` raises ValueError is retried tuple by tuple, so only the tuple at
fault gets ``estimator_error``. While tracking against a map (``Localizer.sequential``) a scan's pose
depends on the previous scan's: every scan is then encoded alone and finished in order, the node's
computation exactly (a tracking scan needs no denoiser, so there is little to batch).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from bevdiffloc_core.result import Pending, Result

if TYPE_CHECKING:
    from bevdiffloc_core.bags import Frame
    from bevdiffloc_core.localizer import Localizer

__all__ = ["BatchOptions", "BatchError", "localize_frames"]


class BatchError(ValueError):
    """A batch run cannot go on (bad options, output conflict, model/bag mismatch); says what to fix."""


@dataclass(frozen=True)
class BatchOptions:
    """How the offline tools schedule the network calls (never what a pose is: that is LocalizerParams).

    Args:
        batch_size: tuples per ``localize_batch`` call, >= 1 (the denoiser: where batching pays).
        encode_batch_size: frames per ``encode_batch`` call, >= 1, or None (default): the estimator's
            ``encode_batch_hint()`` (16 for the small preset, 1 for the paper preset). The encoder
            gains less from batching on a CPU than the denoiser, and its activations grow with the
            batch times the MFA rotations: with the paper preset (about 60 MB per scan) a batch of
            16 was 1.2-1.6x slower per scan than one scan at a time (measured).
        pipelined: run the denoiser in a second thread, so the next scans are read and encoded while
            a batch of tuples is denoised (at most two batches in flight). Poses are the same.
    """

    batch_size: int = 32
    encode_batch_size: int | None = None
    pipelined: bool = True

    def __post_init__(self) -> None:
        for name in ("batch_size", "encode_batch_size"):
            value = getattr(self, name)
            if value is None and name == "encode_batch_size":
                continue
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise BatchError(f"BatchOptions.{name} must be an integer >= 1, got {value!r}")


class _Slot:
    """One input frame's place in the output order; ``result`` is final once ``done``."""

    __slots__ = ("result", "done")

    def __init__(self) -> None:
        self.result: Result | None = None
        self.done = False


class _Scheduler:
    """The state of one ``localize_frames`` run (see the module docstring)."""

    def __init__(self, localizer: Localizer, options: BatchOptions, on_batch) -> None:
        self.loc, self.opt, self.on_batch = localizer, options, on_batch
        model = localizer.model
        self.encode_size = options.encode_batch_size or int(model.encode_batch_hint())
        if localizer.sequential:  # tracking: one scan at a time, exactly the node's computation
            self.encode_size = 1
        self.pending: list[tuple[_Slot, Frame, Result | None]] = []  # read, not yet in the buffer
        self.accepted = 0  # pending frames that passed the checks (to encode)
        self.waiting: list[_Slot] = []  # READY, not yet denoised
        self.rows: deque[_Slot] = deque()  # every slot not yet yielded, in input order
        self.pool = (ThreadPoolExecutor(max_workers=1, thread_name_prefix="denoiser") if options.pipelined
                     else None)
        if self.pool is not None:
            model.share()  # two threads use the estimator: one torch thread each, never changed again
        self.jobs: deque[tuple[list[_Slot], Future]] = deque()  # submitted batches, oldest first

    def read(self, frame: Frame) -> None:
        slot = _Slot()
        self.rows.append(slot)
        rejected = self.loc.check(frame)
        self.pending.append((slot, frame, rejected))
        self.accepted += rejected is None
        # a full encoder batch, or (a run of rejected scans) enough waiting rows
        if self.accepted >= self.encode_size or len(self.pending) >= 4 * self.encode_size:
            self.encode()
            self.localize(all_ready=False)
        self.collect(block=False)

    def encode(self) -> None:
        """Encode the pending accepted frames in one call, then add every pending frame in input order."""
        good = [np.asarray(f.points, dtype=np.float32) for _, f, rej in self.pending if rej is None]
        feats = self.loc.encode_batch(good) if good else []
        k = 0
        for slot, frame, rej in self.pending:
            if rej is not None:
                slot.result, slot.done = self.loc.reject(rej), True
                continue
            slot.result = self.loc.add(frame, feats[k])
            k += 1
            if isinstance(slot.result, Pending) and self.loc.sequential:  # tracking: in order, as the node
                slot.result = self.loc.finish(slot.result)
                slot.done = True
            elif isinstance(slot.result, Pending):
                self.waiting.append(slot)
            else:
                slot.done = True
        self.pending.clear()
        self.accepted = 0

    def localize(self, all_ready: bool) -> None:
        while self.waiting and (len(self.waiting) >= self.opt.batch_size or all_ready):
            chunk, self.waiting = self.waiting[: self.opt.batch_size], self.waiting[self.opt.batch_size :]
            results = [s.result for s in chunk]
            if self.pool is None:
                self.finish(chunk, self.denoise(results))
                continue
            self.jobs.append((chunk, self.pool.submit(self.denoise, results)))
            while len(self.jobs) > 2:  # bounded: wait for the oldest batch
                self.collect(block=True, keep=2)

    def denoise(self, results: list[Result]) -> list:
        """The model's estimates of a batch of READY results (``Localizer.estimates``, one denoiser
        call); a ValueError (e.g. all samples non-finite) is narrowed down to its tuple(s) and
        returned in their place, the others keep their poses."""
        try:
            return self.loc.estimates(results)
        except ValueError:
            out = []
            for r in results:
                try:
                    out.extend(self.loc.estimates([r]))
                except ValueError as exc:
                    out.append(exc)
            return out

    def collect(self, block: bool, keep: int = 0) -> None:
        while len(self.jobs) > keep and (block or self.jobs[0][1].done()):
            chunk, fut = self.jobs.popleft()
            self.finish(chunk, fut.result())

    def finish(self, chunk: list[_Slot], estimates: list) -> None:
        for slot, est in zip(chunk, estimates, strict=True):
            slot.result, slot.done = self.loc.complete(slot.result, est), True
        if self.on_batch is not None:
            self.on_batch(len(chunk))

    def drain(self) -> Iterator[Result]:
        while self.rows and self.rows[0].done:
            yield self.rows.popleft().result

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


def localize_frames(
    localizer: Localizer,
    frames: Iterable[Frame],
    options: BatchOptions | None = None,
    on_batch: Callable[[int], None] | None = None,
) -> Iterator[Result]:
    """Localise every frame; yield exactly one ``Result`` per frame, in input order.

    Args:
        localizer: the Localizer (its estimator's ``encode_batch`` and ``localize_batch`` are used).
        frames: ``bags.Frame`` objects in stamp order (e.g. a ``BagReader``): ``stamp_ns``, ``index``,
            ``points`` ((N, 3) float32, sensor frame), ``pose`` ((4, 4) ``T_map_sensor`` or None), ``error``.
        options: scheduling (defaults: :class:`BatchOptions`).
        on_batch: called with the number of tuples after every ``localize_batch`` call (progress).

    Memory stays bounded: clouds are held only until encoded (at most ``encode_batch_size``),
    features only in the Localizer's buffer and the READY results, results only until every earlier
    scan is done (at most about ``2 batch_size + encode_batch_size`` tuples wait for the denoiser).
    """
    run = _Scheduler(localizer, options or BatchOptions(), on_batch)
    try:
        for frame in frames:
            run.read(frame)
            yield from run.drain()
        run.encode()
        run.localize(all_ready=True)
        run.collect(block=True)
        yield from run.drain()
        if run.rows:  # every row is final once all tuples are denoised
            raise RuntimeError(f"localize_frames: {len(run.rows)} results left undone (internal error)")
    finally:
        run.close()
