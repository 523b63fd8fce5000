"""Cheap image-space augmentation of BEV images with exactly matching labels.

BEV pixel (row, col) = (C - floor(x / r), C - floor(y / r)) in the sensor frame (``bev.py``), so:

- ``np.rot90(img, k)`` is the image of the cloud turned by +k 90 degrees about z (exact for an even
  size with nested voxels). Turning the cloud by psi gives the sensor yaw' = yaw - psi
  (``augment.rotate_scan``), so the label becomes **yaw - k pi / 2**, position unchanged.
- Moving the content by (dr, dc) pixels (down, right) is the image of the cloud at
  x - dr r, y - dc r: the sensor moved forward dr r and left dc r in its own frame, so the label
  position moves by R(yaw) (dr r, dc r) in the map frame. Pixels moved in from outside are empty.
- Dropping a share of the occupied pixels mimics missing returns and removed clutter; labels stay.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["rotate90", "shift_image", "augment_batch"]


def rotate90(img: np.ndarray, pose: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) image and (3,) (x, y, yaw) label -> the image turned by k x 90 degrees and its label."""
    out = np.rot90(img, k)
    p = np.array(pose, dtype=np.float64)
    p[2] = math.remainder(p[2] - k * math.pi / 2, 2 * math.pi)
    return out, p


def shift_image(img: np.ndarray, pose: np.ndarray, dr: int, dc: int, resolution: float,
                out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Move the image content dr rows down and dc columns right (zeros enter); the label moves by
    R(yaw) (dr, dc) * resolution metres in the map frame."""
    h, w = img.shape
    res = np.zeros_like(img) if out is None else out
    if out is not None:
        res[:] = 0
    if abs(dr) < h and abs(dc) < w:
        res[max(dr, 0):h + min(dr, 0), max(dc, 0):w + min(dc, 0)] = \
            img[max(-dr, 0):h + min(-dr, 0), max(-dc, 0):w + min(-dc, 0)]
    p = np.array(pose, dtype=np.float64)
    c, s = math.cos(p[2]), math.sin(p[2])
    fx, fy = dr * resolution, dc * resolution
    p[0] += c * fx - s * fy
    p[1] += s * fx + c * fy
    return res, p


def augment_batch(images: np.ndarray, poses: np.ndarray, rng: np.random.Generator, resolution: float,
                  max_shift: int = 4, drop: float = 0.1,
                  rotate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Augment a batch (B, H, W) float32 with labels (B, 3) -> new arrays (labels float64).

    Per image: k ~ U{0..3} turns (if ``rotate``), a shift of U{-max_shift..max_shift} pixels per axis,
    then each occupied pixel is dropped with probability ``drop``.
    """
    out = np.empty_like(images)
    labels = np.empty((len(images), 3))
    for b in range(len(images)):
        img, p = images[b], poses[b]
        if rotate:
            img, p = rotate90(img, p, int(rng.integers(4)))
        if max_shift > 0:
            dr, dc = (int(v) for v in rng.integers(-max_shift, max_shift + 1, size=2))
            img, p = shift_image(np.ascontiguousarray(img), p, dr, dc, resolution, out=out[b])
        else:
            out[b] = img
        labels[b] = p
    if drop > 0:
        out[(out > 0) & (rng.random(out.shape, dtype=np.float32) < drop)] = 0.0
    return out, labels
