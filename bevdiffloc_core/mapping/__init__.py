"""The point map that comes with a model: build it from training bags, store it, register scans to it.

* :mod:`.pointmap`: :class:`PointMap` (points in the map frame, voxel size, the map frame's
  metadata, the training poses), compact ``.map.npz`` files, the check against a checkpoint;
* :mod:`.build`: :func:`build_map` from bags with ground truth (moving objects left out);
* :mod:`.matcher`: :class:`MapMatcher`, scan-to-map registration with small_gicp and the inlier test;
* :mod:`.verifier`: hypotheses of the model checked and refined against the map; tracking.
"""

from bevdiffloc_core.mapping.pointmap import MAP_SUFFIX, MapError, PointMap, map_path_for

__all__ = ["MAP_SUFFIX", "MapError", "PointMap", "map_path_for"]
