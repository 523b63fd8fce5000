"""Raw dataset readers (Oxford Radar RobotCar, NCLT, a user's robot bag) -> ``bags.Frame``.

Every reader is an iterator of frames in the project's conventions (points z up in the frame named
by ``frame_id``, pose ``T_map_points`` in ENU metres relative to the dataset's fixed map origin),
with ``map_info`` (recorded as bag metadata), ``dropped`` (reason -> count of scans left out) and
``len()`` (number of candidate scans). :func:`write_bag` runs one into a bag with a progress bar.
"""

from __future__ import annotations

import os
from collections.abc import Iterable

from bevdiffloc_core.bags import BagWriter, Frame
from bevdiffloc_core.progress import progress as progress_bar

__all__ = ["DatasetError", "write_bag", "parse_xyzrpy"]


class DatasetError(ValueError):
    """Raw dataset input is missing or malformed; the message names the file (and line) and the fix."""


def parse_xyzrpy(values, what: str) -> tuple[float, ...]:
    """Six numbers ``x y z roll pitch yaw`` (metres, radians) from a sequence of strings/numbers."""
    vals = list(values)
    if len(vals) != 6:
        raise DatasetError(f"{what}: expected 6 values 'x y z roll pitch yaw', got {len(vals)}")
    try:
        return tuple(float(v) for v in vals)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{what}: {exc}") from exc


def write_bag(
    frames: Iterable[Frame],
    out: str | os.PathLike,
    *,
    map_info: dict,
    total: int | None = None,
    storage: str = "mcap",
    overwrite: bool = False,
    desc: str = "frames",
    progress: bool = True,
) -> int:
    """Write ``frames`` into a bag at ``out`` (atomically: nothing complete-looking on error).

    Returns the number of frames written. Shows a progress bar over ``total`` candidates
    (``bevdiffloc_core.progress``: plain lines when stderr is not a terminal; ``progress`` False: none).
    """
    with BagWriter(out, map_info=map_info, storage=storage, overwrite=overwrite) as writer:
        bar = progress_bar(frames, total=total, desc=desc, unit="scan", dynamic_ncols=True,
                           disable=not progress)
        for frame in bar:
            writer.write(frame)
        return writer.count
