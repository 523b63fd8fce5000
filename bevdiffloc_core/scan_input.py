"""Scan input: a PointCloud2 (or a ``bags.Frame``) decoded and checked, each refusal with its reason.

``decode(msg, index, max_points)`` turns an rclpy or rosbags PointCloud2 into a ``bags.Frame`` (points
(N, 3) float32, finite only); ``check(frame, params)`` says whether a frame can be used by itself.
A refusal is a :class:`Rejection` with one reason of ``result.INPUT_REASONS``:

* ``bad_cloud``: the cloud could not be decoded (``Frame.error``, a missing x/y/z, a field past
  ``point_step``, data shorter than the header says);
* ``too_many_points``: more than ``max_points`` (refused before decoding);
* ``empty_cloud``; ``all_non_finite`` (only NaN/inf points); ``too_few_points`` (< ``min_points``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bevdiffloc_core.result import ALL_NON_FINITE, BAD_CLOUD, EMPTY_CLOUD, TOO_FEW_POINTS, TOO_MANY_POINTS

__all__ = ["Rejection", "decode", "check", "stamp_ns_of"]

_NS = 1_000_000_000


class Rejection(NamedTuple):
    """Why a scan cannot be used: ``reason`` (``result.INPUT_REASONS``), ``detail``, the points it had."""

    reason: str
    detail: str
    points: int = 0


def stamp_ns_of(msg) -> int:
    """Header stamp of a message in integer nanoseconds."""
    return int(msg.header.stamp.sec) * _NS + int(msg.header.stamp.nanosec)


def _too_many(n: int, max_points: int) -> Rejection:
    return Rejection(TOO_MANY_POINTS, f"cloud has {n} points > max_points={max_points}; downsample it "
                     f"upstream or raise max_points", n)


def decode(msg, index: int, max_points: int):
    """A PointCloud2 -> (``bags.Frame``, None), or (the frame so far, :class:`Rejection`): ``too_many_points``
    before decoding, ``bad_cloud``, ``all_non_finite``. ``index``: the scan's position in the stream."""
    from bevdiffloc_core.bags import Frame
    from bevdiffloc_core.pointcloud import PointCloudError, cloud_dtype, read_xyz

    frame = Frame(stamp_ns_of(msg), np.zeros((0, 3), np.float32), None, str(msg.header.frame_id), None,
                  int(index))
    try:
        declared = int(msg.height) * int(msg.width)
    except (AttributeError, TypeError, ValueError) as exc:
        return frame, Rejection(BAD_CLOUD, f"unreadable height/width: {exc}")
    if declared > max_points:  # refused before any decoding work
        return frame, _too_many(declared, max_points)
    try:
        cloud_dtype(msg)  # every field must fit in point_step, not only x, y, z
        frame.points = read_xyz(msg)
    except PointCloudError as exc:
        return frame, Rejection(BAD_CLOUD, str(exc), declared)
    except (ValueError, TypeError, OverflowError) as exc:  # numpy on inconsistent buffers
        return frame, Rejection(BAD_CLOUD, f"cannot decode the cloud: {exc}", declared)
    if len(frame.points) == 0 and declared > 0:
        return frame, Rejection(ALL_NON_FINITE, f"all {declared} points have NaN/inf coordinates", declared)
    return frame, None


def check(frame, min_points: int, max_points: int) -> Rejection | None:
    """Why a decoded frame cannot be used by itself, or None."""
    if frame.error is not None:
        return Rejection(BAD_CLOUD, str(frame.error))
    n = 0 if frame.points is None else len(frame.points)
    if n > max_points:
        return _too_many(n, max_points)
    if n == 0:
        return Rejection(EMPTY_CLOUD, "cloud has no points")
    if n < min_points:
        return Rejection(TOO_FEW_POINTS, f"{n} finite points < min_points={min_points}", n)
    return None
