"""BEV projection (REFERENCE §1): known pixels, rotation equivariance, voxel centres, edge cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bevdiffloc_core.bev import BEVConfig, bev_image, voxel_centres

ROT90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)


def _column(x, y, nz, z0=-2.0, leaf=0.4):
    """Points filling nz consecutive voxels of one column, two points per voxel."""
    z = z0 + leaf * np.arange(nz)
    pts = [(x, y, zz + 0.05) for zz in z] + [(x + 0.03, y - 0.03, zz + 0.2) for zz in z]
    return np.array(pts, dtype=np.float32)


def _random_cloud(n=20000, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-55, 55, (n, 3))
    pts[:, 2] = rng.uniform(-2, 3, n)
    # vertical structure so that many columns exceed one voxel
    walls = rng.uniform(-50, 50, (n // 2, 3))
    walls[:, 1] = np.round(walls[:, 1] / 7) * 7 + rng.normal(0, 0.1, n // 2)
    walls[:, 2] = rng.uniform(-2, 8, n // 2)
    return np.concatenate([pts, walls]).astype(np.float32)


def _reference(points, half_size=50.0, resolution=0.4, leaf=0.4, saturation=10, z_limit=50.0):
    """Slow, loop-based statement of REFERENCE §1 for comparison."""
    n = int(round(2 * half_size / resolution))
    c = (n - 1) // 2
    off = 0.5 if n % 2 else 0.0
    p = np.asarray(points, dtype=np.float32)
    inside = ((np.abs(p[:, 0]) < np.float32(half_size)) & (np.abs(p[:, 1]) < np.float32(half_size))
              & (np.abs(p[:, 2]) < np.float32(z_limit)))
    voxels = {tuple(v) for v in np.floor(p[inside] / np.float32(leaf)).astype(int)}
    counts = np.zeros((n, n))
    for ix, iy, iz in voxels:
        cx, cy, cz = ((ix + 0.5) * leaf, (iy + 0.5) * leaf, (iz + 0.5) * leaf)
        if not (abs(cx) < half_size and abs(cy) < half_size and abs(cz) < z_limit):
            continue
        row = c - int(np.floor(cx / resolution + off))
        col = c - int(np.floor(cy / resolution + off))
        if 0 <= row < n and 0 <= col < n:
            counts[row, col] += 1
    counts = np.minimum(counts, saturation)
    counts[counts <= 1] = 0
    return counts / counts.max() if counts.max() > 0 else counts


def test_hand_built_cloud_known_pixels():
    pts = np.concatenate([
        _column(0.1, 0.1, 5),        # row 124 - 0 = 124, col 124 - 0 = 124: 5 voxels
        _column(-0.2, 0.3, 3),       # floor(-0.5) = -1 -> row 125, col 124: 3 voxels
        _column(10.1, -20.1, 15),    # row 124 - 25 = 99, col 124 + 51 = 175: 15 -> saturated at 10
        _column(-49.9, 49.9, 4),     # row 124 + 125 = 249, col 124 - 124 = 0: 4 voxels (corner)
        _column(30.1, 30.1, 1),      # one voxel -> 0
        np.array([[50.0, 0, 0], [-50.0, 0, 0], [0, 50.0, 0], [1, 1, 50.0], [60, 60, 0]], np.float32),
    ])
    img = bev_image(pts)
    assert img.shape == (250, 250) and img.dtype == np.float32
    expected = np.zeros((250, 250), np.float32)
    expected[124, 124] = 0.5
    expected[125, 124] = 0.3
    expected[99, 175] = 1.0
    expected[249, 0] = 0.4
    np.testing.assert_array_equal(img, expected)


def test_hand_built_cloud_coarse_resolution():
    """0.8 m pixels: 125 x 125, the origin at the centre of pixel (62, 62); 2 x 2 voxel columns add up."""
    pts = np.concatenate([
        _column(0.1, 0.1, 3),        # voxel (0, 0)   -> pixel (62, 62)
        _column(-0.3, -0.3, 2),      # voxel (-1, -1) -> floor(-0.375 + 0.5) = 0: pixel (62, 62)
        _column(0.5, 0.1, 4),        # x voxel 1 -> floor(1.5 * 0.5 + 0.5) = 1: pixel (61, 62)
        _column(49.7, 0.1, 6),       # x voxel 124 -> j = 62: row 0
    ])
    img = bev_image(pts, resolution=0.8)
    assert img.shape == (125, 125)
    expected = np.zeros((125, 125), np.float32)
    expected[62, 62] = 5 / 6
    expected[61, 62] = 4 / 6
    expected[0, 62] = 1.0
    np.testing.assert_allclose(img, expected, rtol=1e-6)


def test_orientation_x_up_y_left():
    pts = np.concatenate([_column(20.1, 0.1, 4), _column(0.1, 20.1, 2)])
    img = bev_image(pts)
    assert img[124 - 50, 124] == 1.0  # forward (+x) is up
    assert img[124, 124 - 50] == 0.5  # left (+y) is left


def test_duplicates_and_density_do_not_change_the_image():
    pts = _column(3.3, -7.7, 6)
    dense = np.repeat(pts, 20, axis=0) + np.random.default_rng(0).uniform(0, 0.01, (len(pts) * 20, 3))
    np.testing.assert_array_equal(bev_image(dense.astype(np.float32)), bev_image(pts))


@pytest.mark.parametrize("kw", [
    {},
    {"resolution": 0.8},
    {"resolution": 0.6},
    {"half_size": 20.0, "resolution": 0.5, "leaf": 0.25, "z_limit": 2.5},
    {"half_size": 30.1, "resolution": 0.9, "leaf": 0.3, "saturation": 4},
])
def test_matches_loop_reference(kw):
    pts = _random_cloud(6000, seed=1)
    np.testing.assert_allclose(bev_image(pts, **kw), _reference(pts, **kw), rtol=1e-6, atol=0)


@pytest.mark.parametrize("resolution", [0.4, 0.8])
def test_rotation_by_90_degrees_is_rot90(resolution):
    pts = _random_cloud(seed=2)
    img = bev_image(pts, resolution=resolution)
    assert np.count_nonzero(img) > 500
    rotated = pts
    for k in range(1, 4):
        rotated = rotated @ ROT90.T
        np.testing.assert_array_equal(bev_image(rotated, resolution=resolution), np.rot90(img, k))


def test_rotation_keeps_boundary_points_consistent():
    """Points exactly on voxel boundaries and on the crop edge rotate like the image."""
    g = np.arange(-50.0, 50.01, 0.4, dtype=np.float32)
    xs, ys = np.meshgrid(g[::7], g[::5])
    pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size, np.float32)], axis=1)
    pts = np.concatenate([pts, pts + [0, 0, 0.4], pts + [0, 0, 0.8]]).astype(np.float32)
    img = bev_image(pts)
    assert np.count_nonzero(img) > 100
    np.testing.assert_array_equal(bev_image(pts @ ROT90.T), np.rot90(img))


@pytest.mark.parametrize("kw", [{}, {"resolution": 0.8}, {"resolution": 0.6},
                                {"half_size": 30.1, "leaf": 0.3, "resolution": 0.9, "z_limit": 1.0}])
def test_voxel_centres_are_lossless_for_the_bev(kw):
    pts = _random_cloud(seed=3)
    vkw = {k: v for k, v in kw.items() if k in ("half_size", "leaf", "z_limit")}
    centres = voxel_centres(pts, **vkw)
    np.testing.assert_array_equal(bev_image(centres, **kw), bev_image(pts, **kw))


def test_voxel_centres_values():
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.2, 0.05], [-0.1, 0.5, -1.3], [55.0, 0, 0]], np.float32)
    centres = voxel_centres(pts)
    np.testing.assert_allclose(centres, [[-0.2, 0.6, -1.4], [0.2, 0.2, 0.2]], atol=1e-6)
    assert centres.dtype == np.float32
    np.testing.assert_allclose(voxel_centres(pts, leaf=0.8), [[-0.4, 0.4, -1.2], [0.4, 0.4, 0.4]],
                               atol=1e-6)
    assert voxel_centres(np.zeros((0, 3))).shape == (0, 3)


def test_voxel_centres_count_unique_voxels():
    pts = _random_cloud(4000, seed=4)
    inside = (np.abs(pts[:, :2]) < 50).all(axis=1)
    expected = len({tuple(v) for v in np.floor(pts[inside] / np.float32(0.4)).astype(int)})
    assert len(voxel_centres(pts)) == expected


def test_empty_cropped_and_sparse_clouds_give_zeros():
    for pts in (np.zeros((0, 3), np.float32),
                np.array([[80, 0, 0], [0, -70, 0], [0, 0, 60], [np.nan, 1, 1]], np.float32),
                _random_cloud(50, seed=5) * [1, 1, 0]):  # flat: every column holds one voxel
        img = bev_image(pts)
        assert img.shape == (250, 250) and img.dtype == np.float32
        assert not img.any()


def test_non_finite_points_are_ignored_and_inputs_are_flexible():
    pts = _column(1.1, 2.1, 5)
    noisy = np.concatenate([pts, [[np.nan, 0, 0], [np.inf, 1, 1], [0, -np.inf, 0]]]).astype(np.float32)
    base = bev_image(pts)
    np.testing.assert_array_equal(bev_image(noisy), base)
    np.testing.assert_array_equal(bev_image(pts.astype(np.float64)), base)
    with_intensity = np.concatenate([pts, np.ones((len(pts), 1), np.float32)], axis=1)
    np.testing.assert_array_equal(bev_image(with_intensity), base)
    np.testing.assert_array_equal(bev_image(np.asfortranarray(pts)), base)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        bev_image(np.zeros((4, 2)))


def test_config():
    cfg = BEVConfig()
    assert (cfg.size, BEVConfig(resolution=0.8).size, BEVConfig(half_size=25.0).size) == (250, 125, 125)
    assert cfg.nested and BEVConfig(resolution=0.8).nested and not BEVConfig(resolution=0.6).nested
    pts = _random_cloud(3000, seed=6)
    np.testing.assert_array_equal(cfg.image(pts), bev_image(pts))
    np.testing.assert_array_equal(BEVConfig(resolution=0.8, saturation=5).image(pts),
                                  bev_image(pts, resolution=0.8, saturation=5))
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.leaf = 0.2
    for bad, match in [({"leaf": 0.0}, "leaf"), ({"resolution": -1.0}, "resolution"),
                       ({"half_size": float("nan")}, "half_size"), ({"saturation": 1}, "saturation"),
                       ({"saturation": 2.5}, "saturation"), ({"resolution": 200.0}, "empty image")]:
        with pytest.raises(ValueError, match=match):
            BEVConfig(**bad)


def test_saturation_and_normalisation():
    pts = np.concatenate([_column(0.1, 0.1, 30), _column(5.1, 5.1, 2), _column(9.1, 9.1, 7)])
    img = bev_image(pts, saturation=4)
    assert img[124, 124] == 1.0 and img[124 - 12, 124 - 12] == 0.5 and img[124 - 22, 124 - 22] == 1.0
    img10 = bev_image(pts)
    assert img10[124, 124] == 1.0 and img10[124 - 12, 124 - 12] == 0.2
    assert img10[124 - 22, 124 - 22] == pytest.approx(0.7)
