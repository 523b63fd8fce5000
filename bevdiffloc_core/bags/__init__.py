"""The project's bag layout: a frame reader and a frame writer on rosbags (no rclpy).

The layout itself (topics, frames, custom metadata) is described in :mod:`.layout`.

The reader yields :class:`Frame` objects in header-stamp order (bag time where a header stamp is
zero). A cloud that cannot be decoded gives a frame with ``error`` set and no points; it is never
dropped. Ground truth is the pose with the same stamp, else the interpolation (linear position,
slerp rotation) between the bracketing poses when they are at most ``max_gap_s`` apart, else None.

Modules: ``layout`` (names, metadata, :class:`Frame`, :class:`BagError`), ``trajectory``
(:class:`Trajectory`), ``reader`` (:class:`BagReader`, ``open_reader``, ``list_topics``), ``writer``
(:class:`BagWriter`); every public name is importable from ``bevdiffloc_core.bags``.
"""

# each module's __all__ is the one list of its public names; the package re-exports them all
from . import layout, reader, trajectory, writer
from .layout import *  # noqa: F403
from .reader import *  # noqa: F403
from .trajectory import *  # noqa: F403
from .writer import *  # noqa: F403

__all__ = [*layout.__all__, *reader.__all__, *trajectory.__all__, *writer.__all__]
