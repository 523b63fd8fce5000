"""The localizer's executor: single-threaded dispatch, with the one blocking callback in a pool thread.

rclpy's MultiThreadedExecutor delayed the delivery of scans by up to 0.9 s while the model ran
(measured with ``bench/bench_node.py``: p95 197 ms, 7 of 100 scans lost at 20 Hz input); with the
subscription in the spinning thread delivery takes about 1 ms. rclpy's EventsExecutor did not
come up under the benchmark and ignored SIGINT; its coroutine services busy-poll in a
single-threaded executor.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

from rclpy.executors import (
    ExternalShutdownException,
    ShutdownException,
    SingleThreadedExecutor,
    TimeoutException,
)

__all__ = ["LocalizerExecutor", "make_executor"]


class LocalizerExecutor(SingleThreadedExecutor):
    """Single-threaded dispatch, except for the entities in ``offload``, which run in a thread pool.

    The localizer's callbacks are short (the subscription only queues raw bytes; the model runs in the
    node's own worker threads), so one spinning thread serves them with the least delay. A callback
    that blocks, the ``relocalize`` service waiting for the next scan's pose, is handed to a pool
    thread (``offload_threads``) so the scans it waits for keep arriving. Give offloaded entities a
    ReentrantCallbackGroup. An exception raised by an offloaded callback is logged through
    ``logger`` and does not stop the executor.
    """

    def __init__(self, offload=(), *, offload_threads: int = 1, logger=None, context=None) -> None:
        super().__init__(context=context)
        self._offload = list(offload)
        self._pool = ThreadPoolExecutor(max_workers=offload_threads, thread_name_prefix="localizer-srv")
        self._logger = logger

    def spin_once(self, timeout_sec: float | None = None) -> None:
        try:
            handler, entity, _node = self.wait_for_ready_callbacks(timeout_sec)
        except (ShutdownException, TimeoutException, ExternalShutdownException):
            return
        if any(entity is e for e in self._offload):
            self._pool.submit(self._run_offloaded, handler)
            return
        handler()
        if handler.exception() is not None:
            raise handler.exception()

    def _run_offloaded(self, handler) -> None:
        handler()
        exc = handler.exception()
        if exc is not None and self._logger is not None:
            self._logger.error(f"callback failed: {exc!r}")

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        done = super().shutdown(timeout_sec)
        self._pool.shutdown(wait=False, cancel_futures=True)
        return done


def make_executor(node, context=None) -> LocalizerExecutor:
    """The executor the ``localizer`` executable spins ``node`` (a LocalizerNode) with: its
    ``relocalize`` service offloaded (see :class:`LocalizerExecutor`)."""
    executor = LocalizerExecutor([node.service], logger=node.get_logger(), context=context)
    executor.add_node(node)
    return executor
