"""Progress reports that suit both a terminal and a log file.

:func:`progress` gives a tqdm bar when the stream (``sys.stderr`` by default) is a terminal, and a
:class:`LineProgress` otherwise: the same small part of tqdm's interface, writing one plain line at
most every ``period_s`` seconds and one final line, e.g.::

    bag_to_poses test_00: 800/1642 scans (48 %), 41 s, 19.5 scans/s

instead of a carriage return for every update, so a log of a long run stays small and readable.
``disable=True`` writes nothing either way. :func:`write` prints a message without breaking a bar.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

__all__ = ["progress", "write", "LineProgress", "PERIOD_S"]

#: seconds between two lines when the stream is not a terminal
PERIOD_S = 5.0


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed file
        return False


def progress(iterable: Iterable | None = None, *, total: float | None = None, desc: str = "",
             unit: str = "it", disable: bool = False, leave: bool = True, initial: float = 0, stream=None,
             period_s: float = PERIOD_S, clock: Callable[[], float] = time.monotonic, **tqdm_kwargs: Any):
    """A progress bar over ``iterable`` (or updated by hand with ``update(n)``).

    ``total`` defaults to ``len(iterable)`` when it has one. ``leave``: a terminal bar stays after
    ``close()`` (tqdm's meaning); without a terminal, a bar with ``leave=False`` writes its final line
    only if it already wrote one (a short inner bar stays silent). ``initial``: the count to start
    from (a resumed run); the rate counts only what came after. ``stream``: where the bar goes
    (default ``sys.stderr`` at the time of the call). ``period_s`` and ``clock``: the least seconds
    between two plain lines and the clock they are measured with. ``tqdm_kwargs`` (e.g.
    ``dynamic_ncols``) go to tqdm only.
    """
    stream = sys.stderr if stream is None else stream
    if not disable and _is_tty(stream):
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, leave=leave, initial=initial, file=stream,
                    **tqdm_kwargs)
    return LineProgress(iterable, total=total, desc=desc, unit=unit, disable=disable, leave=leave,
                        initial=initial, stream=stream, period_s=period_s, clock=clock)


def write(message: str, file=None) -> None:
    """Print ``message`` (to ``file``, default stdout) without breaking a terminal progress bar."""
    from tqdm import tqdm

    tqdm.write(message, file=file)


def _plural(unit: str) -> str:
    if unit in ("", "it", "B") or unit.endswith("s"):
        return unit
    if unit.endswith(("x", "ch", "sh")):
        return unit + "es"
    return unit + "s"


def _num(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def _count(n: float) -> str:
    return str(int(n)) if float(n).is_integer() else f"{n:.1f}"


class LineProgress:
    """tqdm's interface as the project uses it, writing plain lines (see :func:`progress`).

    Iteration, ``update(n)``, ``close()``, ``set_postfix(**values)``, ``set_postfix_str(s)``,
    ``set_description(desc)``, ``with``, ``n``, ``total``, ``desc``, ``disable``. Iterating to the end
    (or leaving the loop) closes it, as with tqdm.
    """

    def __init__(self, iterable: Iterable | None = None, *, total: float | None = None, desc: str = "",
                 unit: str = "it", disable: bool = False, leave: bool = True, initial: float = 0,
                 stream=None, period_s: float = PERIOD_S, clock: Callable[[], float] = time.monotonic):
        if total is None and iterable is not None:
            try:
                total = len(iterable)  # type: ignore[arg-type]
            except (TypeError, AttributeError):
                total = None
        self.iterable = iterable
        self.total = total
        self.desc = desc
        self.unit = unit
        self.disable = disable
        self.leave = leave
        self.initial = initial
        self.n = initial
        self.postfix = ""
        self.stream = sys.stderr if stream is None else stream
        self.period_s = float(period_s)
        self._clock = clock
        self.start_t = clock()
        self._last_t = self.start_t
        self.lines = 0  # lines written so far
        self._last_n = None  # the count the last line showed
        self.closed = False

    # ---- iteration and counting
    def __iter__(self) -> Iterator:
        if self.iterable is None:
            raise TypeError("progress: nothing to iterate (made without an iterable)")
        try:
            for obj in self.iterable:
                yield obj
                self.update(1)
        finally:
            self.close()

    def __len__(self) -> int:
        if self.total is not None:
            return int(self.total)
        return len(self.iterable)  # type: ignore[arg-type]

    def update(self, n: float = 1) -> None:
        """Count ``n`` more; write a line when ``period_s`` passed since the last one (or the start)."""
        self.n += n
        if self.disable or self.closed:
            return
        now = self._clock()
        if now - self._last_t >= self.period_s:
            self._last_t = now
            self._emit(now)

    def close(self) -> None:
        """Write the final line once: if anything was counted since the last line (see ``leave``)."""
        if self.closed:
            return
        self.closed = True
        if self.disable or self.n <= self.initial or (not self.leave and self.lines == 0):
            return
        if self.lines and self._last_n == self.n:  # the last line already says it
            return
        self._emit(self._clock())

    # ---- labels
    def set_postfix(self, ordered_dict=None, refresh: bool = True, **kwargs) -> None:
        """Values shown after the rate (``name=value``, floats to 3 significant digits)."""
        values = dict(ordered_dict or {}, **kwargs)
        self.postfix = ", ".join(f"{k}={_num(v)}" for k, v in values.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = str(s)

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def refresh(self) -> None:
        """Nothing to redraw (tqdm's interface)."""

    # ---- context manager
    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- the line
    def format_line(self, now: float | None = None) -> str:
        """``desc: n/total units (pct %), elapsed s, rate units/s[, postfix]``."""
        now = self._clock() if now is None else now
        elapsed = max(0.0, now - self.start_t)
        units = _plural(self.unit)
        if self.total:
            count = f"{_count(self.n)}/{_count(self.total)} {units} ({100.0 * self.n / self.total:.0f} %)"
        else:
            count = f"{_count(self.n)} {units}"
        rate = (self.n - self.initial) / elapsed if elapsed > 0 else 0.0
        parts = [count, f"{elapsed:.0f} s", f"{rate:.1f} {units}/s" if rate >= 1 or rate == 0
                 else f"{rate:.3f} {units}/s"]
        if self.postfix:
            parts.append(self.postfix)
        line = ", ".join(parts)
        return f"{self.desc}: {line}" if self.desc else line

    def _emit(self, now: float) -> None:
        self.stream.write(self.format_line(now) + "\n")
        self.lines += 1
        self._last_n = self.n
        try:
            self.stream.flush()
        except (AttributeError, ValueError, OSError):
            pass

    def __repr__(self) -> str:
        return f"LineProgress({self.format_line()!r})"
