"""Image-space augmentation: a turned or shifted BEV image with its new label must equal the BEV
of the cloud seen from the new label's pose, pixel for pixel."""

import math

import numpy as np
import pytest

from bevdiffloc_core.bev import BEVConfig
from bevdiffloc_core.geometry import se3_from_pose2d
from bevdiffloc_core.train.imageaug import augment_batch, rotate90, shift_image

BEV = BEVConfig(half_size=50.4, resolution=0.8, leaf=0.8, saturation=5)


def _world(rng):
    """Map-frame cloud: random boxes of points (columns of several voxels, so pixels survive)."""
    parts = []
    for _ in range(60):
        c = rng.uniform(-40, 40, 2)
        g = np.stack(np.meshgrid(np.arange(3) * 0.8, np.arange(2) * 0.8, np.arange(5) * 0.8), -1)
        g = g.reshape(-1, 3)
        parts.append(g + np.array([c[0], c[1], -1.5]))
    return np.concatenate(parts)


def _view(world, pose):
    T = se3_from_pose2d(*pose)
    local = (world - T[:3, 3]) @ T[:3, :3]
    return BEV.image(local.astype(np.float32))


@pytest.mark.parametrize("k", [1, 2, 3])
def test_rot90_label_matches_turned_cloud(k):
    rng = np.random.default_rng(k)
    world = _world(rng)
    # sensor positions on the voxel grid keep the comparison exact
    pose = np.array([0.8 * 3, -0.8 * 5, 0.3])
    img = _view(world, pose)
    img2, pose2 = rotate90(img, pose, k)
    assert math.isclose(pose2[2], math.remainder(pose[2] - k * math.pi / 2, 2 * math.pi))
    ref = _view(world, pose2)
    assert ref.sum() > 0
    np.testing.assert_array_equal(img2, ref)


@pytest.mark.parametrize("dr,dc", [(3, 0), (0, -2), (-4, 4)])
def test_shift_label_matches_moved_sensor(dr, dc):
    rng = np.random.default_rng(10 + dr)
    world = _world(rng)
    pose = np.array([0.0, 0.0, 0.0])  # axis-aligned: moved sensor stays on the voxel grid
    img = _view(world, pose)
    img2, pose2 = shift_image(img, pose, dr, dc, BEV.resolution)
    ref = _view(world, pose2)
    h = BEV.size
    inner = (slice(4, h - 4), slice(4, h - 4))  # content entering from outside the crop is unknown
    assert ref[inner].sum() > 0
    np.testing.assert_allclose(img2[inner] > 0, ref[inner] > 0)
    # the label moved forward dr and left dc pixels in the sensor frame
    np.testing.assert_allclose(pose2[:2], [dr * 0.8, dc * 0.8])


def test_shift_label_follows_heading():
    _, p = shift_image(np.zeros((4, 4), np.float32), np.array([1.0, 2.0, math.pi / 2]), 2, 0, 0.5)
    np.testing.assert_allclose(p[:2], [1.0, 3.0], atol=1e-12)  # forward = +y at yaw 90 degrees


def test_augment_batch_drops_only_occupied_pixels_and_is_seeded():
    rng = np.random.default_rng(0)
    imgs = (rng.random((4, 16, 16)) > 0.7).astype(np.float32)
    poses = rng.normal(size=(4, 3))
    a, la = augment_batch(imgs, poses, np.random.default_rng(1), 0.8, max_shift=0, drop=0.5, rotate=False)
    b, lb = augment_batch(imgs, poses, np.random.default_rng(1), 0.8, max_shift=0, drop=0.5, rotate=False)
    np.testing.assert_array_equal(a, b)
    assert np.all(a <= imgs) and 0.3 < (a > 0).sum() / (imgs > 0).sum() < 0.7
    np.testing.assert_allclose(la, poses)
