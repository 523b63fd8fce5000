"""Memory the process no longer needs, given back: :func:`release_free_heap` (no torch, so the map's
registration process uses it too)."""

from __future__ import annotations

import ctypes

__all__ = ["release_free_heap"]


def release_free_heap() -> None:
    """Give the heap the start-up freed (the checkpoint's file contents, the map's build arrays) back
    to the system, so it is not counted resident for the process's life: glibc's ``malloc_trim``
    (``bench/bench_memory.py``); elsewhere nothing."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
