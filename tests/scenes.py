"""Synthetic test scenes shared by the tests (not a test module)."""

from __future__ import annotations

import numpy as np


def wall_scene(seed: int, walls: int, extent: float, half_length: float, points: int,
               height: float) -> np.ndarray:
    """``walls`` random vertical walls: centres uniform in [-extent, extent]^2, random directions,
    ``points`` points each along +-half_length, z uniform in [0, height]. (walls x points, 3) float64."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(walls):
        c = rng.uniform(-extent, extent, 2)
        d = rng.normal(size=2)
        t = rng.uniform(-half_length, half_length, points)
        z = rng.uniform(0, height, points)
        out.append(np.column_stack([c + np.outer(t, d / np.linalg.norm(d)), z]))
    return np.concatenate(out)
