"""Augmentation (paper Sec. III-A): yaw-rotation labels with the correct sign, stitched-map tuples.

The scene is a set of box walls in the map frame; a scan "from pose T" is the scene in T's frame
(p_sensor = T^-1 p_map), so every image can be checked against a projection of the known scene.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevdiffloc_core.bags import BagWriter, Frame
from bevdiffloc_core.bev import BEVConfig
from bevdiffloc_core.geometry import inv_se3, pose2d_of, se3_from_pose2d, wrap_angle
from bevdiffloc_core.train.augment import (
    AugmentConfig,
    clutter_keep_mask,
    rot_z,
    rotate_scan,
    sample_clutter_boxes,
    sample_tuple_transform,
    stitch_map,
    stitched_tuple_poses,
    view_points,
    window_indices,
)
from bevdiffloc_core.train.dataset import (
    KIND_REAL,
    KIND_ROTATED,
    KIND_STITCHED,
    SequenceCache,
    TupleDataset,
    item_rng,
)

BEV = BEVConfig(half_size=20.0, resolution=0.8, leaf=0.8, saturation=5)


def make_scene(seed: int = 0, n_boxes: int = 40, extent: float = 60.0) -> np.ndarray:
    """Walls of random boxes (surfaces sampled densely), (N, 3) map frame, no ground."""
    rng = np.random.default_rng(seed)
    pts = []
    for _ in range(n_boxes):
        cx, cy = rng.uniform(-extent, extent, 2)
        w, d = rng.uniform(2, 8, 2)
        h = rng.uniform(2, 8)
        a = rng.uniform(0, np.pi)
        n = int(60 * (w + d) * h / 4)
        u = rng.uniform(-0.5, 0.5, (n, 3)) * [w, d, 0]
        side = rng.integers(0, 4, n)
        u[side == 0, 0], u[side == 1, 0] = -w / 2, w / 2
        u[side == 2, 1], u[side == 3, 1] = -d / 2, d / 2
        u[:, 2] = rng.uniform(0, h, n)
        c, s = np.cos(a), np.sin(a)
        xy = u[:, :2] @ np.array([[c, s], [-s, c]]) + [cx, cy]
        pts.append(np.column_stack([xy, u[:, 2]]))
    return np.concatenate(pts)


def scan_from(world: np.ndarray, T: np.ndarray, r: float = 30.0) -> np.ndarray:
    p = (world - T[:3, 3]) @ T[:3, :3]
    return p[(np.abs(p[:, 0]) < r) & (np.abs(p[:, 1]) < r)].astype(np.float32)


def overlap(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of the non-zero pixels of two BEV images."""
    ma, mb = a > 0, b > 0
    return float((ma & mb).sum() / max((ma | mb).sum(), 1))


def scene_sequence(tmp_path, scene, frames: int):
    """(poses, SequenceCache) of a bag of `frames` scans of `scene` along a gentle curve at 1.5 m."""
    poses = [se3_from_pose2d(1.0 * k - 10, 0.3 * k, 0.05 * k, 1.5) for k in range(frames)]
    bag = tmp_path / "seq"
    with BagWriter(bag, map_info={"map_frame": "map", "sequence": "seq"}) as w:
        for k, T in enumerate(poses):
            w.write(Frame(stamp_ns=10**9 + k * 10**8, points=scan_from(scene, T), pose=T, frame_id="lidar"))
    return poses, SequenceCache.build(bag, BEV, tmp_path / "cache", progress=False)


@pytest.fixture(scope="module")
def scene():
    return make_scene()


def test_rotate_scan_label_sign_matches_projection(scene):
    T = se3_from_pose2d(3.0, -2.0, 0.7, 1.5)
    psi = math.radians(30.0)
    pts, T_new = rotate_scan(scan_from(scene, T), T, psi)
    # The label is yaw - psi at the same position.
    x, y, yaw = pose2d_of(T_new)
    assert (x, y) == pytest.approx((3.0, -2.0))
    assert wrap_angle(yaw - (0.7 - psi)) == pytest.approx(0.0, abs=1e-12)
    # The rotated scan is the scene seen from the labelled pose (identical BEV) ...
    img = BEV.image(pts)
    expected = BEV.image(scan_from(scene, T_new))
    assert np.mean(img == expected) > 0.999
    # ... and not from the pose the reference labels it with (yaw + psi).
    wrong = BEV.image(scan_from(scene, T @ rot_z(psi)))
    assert overlap(img, wrong) < 0.5 * overlap(img, expected)
    # Points map to the same place in the map frame under the new pose.
    p_old = scan_from(scene, T)
    np.testing.assert_allclose(
        pts @ T_new[:3, :3].T + T_new[:3, 3], p_old @ T[:3, :3].T + T[:3, 3], atol=1e-4
    )


def test_rotate_scan_rejects_bad_shape():
    with pytest.raises(ValueError, match="rotate_scan"):
        rotate_scan(np.zeros((4, 2), np.float32), np.eye(4), 0.1)


def test_window_indices_centred_shifted_and_valid_only():
    valid = np.ones(200, bool)
    assert window_indices(100, valid, 5, 20).tolist() == [60, 80, 100, 120, 140]
    # near the start the window slides by whole strides and still holds the centre
    assert window_indices(10, valid, 5, 20).tolist() == [10, 30, 50, 70, 90]
    assert window_indices(195, valid, 5, 20).tolist() == [115, 135, 155, 175, 195]
    valid[80] = False
    assert window_indices(100, valid, 5, 20).tolist() == [60, 100, 120, 140]
    # a bag shorter than the window: whatever fits
    assert window_indices(3, np.ones(30, bool), 5, 20).tolist() == [3, 23]


def test_stitch_map_merges_in_map_frame_and_dedupes(scene):
    poses = [se3_from_pose2d(x, 0.0, 0.3 * k, 1.0) for k, x in enumerate([0.0, 5.0, 10.0])]
    scans = [scan_from(scene, T) for T in poses]
    world = stitch_map(scans, poses, leaf=0.8)
    keys = np.floor(world / 0.8).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(world)  # one point per voxel
    np.testing.assert_allclose((keys + 0.5) * 0.8, world, atol=1e-9)  # voxel centres
    # every input point lies in an occupied voxel of the map
    occupied = {tuple(k) for k in keys}
    for pts, T in zip(scans, poses, strict=True):
        pw = pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        sample = np.floor(pw[::50] / 0.8).astype(np.int64)
        assert all(tuple(k) in occupied for k in sample)


def test_stitched_tuple_keeps_relative_motion_and_labels_are_the_view_poses(scene):
    tup = [se3_from_pose2d(2.0 * k, 0.5 * k, 0.1 * k, 1.5) for k in range(3)]
    win = np.stack([se3_from_pose2d(x, 0.0, 0.0, 1.5) for x in np.linspace(-20, 20, 5)])
    cfg = AugmentConfig(tau=2.0, center="anchor")
    rng = np.random.default_rng(3)
    G = sample_tuple_transform(win, tup[-1], rng, cfg)
    new = stitched_tuple_poses(G, tup)
    for j in range(3):
        np.testing.assert_allclose(inv_se3(new[-1]) @ new[j], inv_se3(tup[-1]) @ tup[j], atol=1e-9)
        assert new[j][2, 3] == pytest.approx(tup[j][2, 3])  # planar transform: z unchanged
    # the view rendered from a map of the whole scene at a label pose is the scene seen from there
    world = stitch_map([scene.astype(np.float32)], [np.eye(4)], leaf=0.8)
    for T in new:
        img = BEV.image(view_points(world, T, BEV.half_size, BEV.z_limit))
        ref = BEV.image(scan_from(scene, T))
        off = BEV.image(scan_from(scene, T @ se3_from_pose2d(0.0, 0.0, math.radians(5.0))))
        assert overlap(img, ref) > 0.5  # map voxels re-voxelised in the view frame: not pixel-exact
        assert overlap(img, off) < overlap(img, ref) - 0.25


def test_stitched_pose_distribution_gaussian_offset_uniform_yaw():
    win = np.stack([se3_from_pose2d(x, 10.0, 0.0) for x in np.linspace(-40, 40, 5)])
    anchor = se3_from_pose2d(0.0, 10.0, 0.4)
    rng = np.random.default_rng(0)
    for cfg, centre, tau in (
        (AugmentConfig(tau=3.0, center="anchor"), (0.0, 10.0), (3.0, 3.0)),
        (AugmentConfig(), (0.0, 10.0), (np.std(np.linspace(-40, 40, 5)), 0.0)),
    ):
        draws = np.array(
            [pose2d_of(sample_tuple_transform(win, anchor, rng, cfg) @ anchor) for _ in range(3000)]
        )
        np.testing.assert_allclose(draws[:, :2].mean(0), centre, atol=0.1 * max(tau) + 0.05)
        np.testing.assert_allclose(draws[:, :2].std(0), tau, rtol=0.08, atol=1e-9)
        # yaw uniform on the circle: mean resultant length ~ 1/sqrt(n), every quadrant ~ 1/4
        assert abs(np.mean(np.exp(1j * draws[:, 2]))) < 0.06
        q = np.histogram(np.mod(draws[:, 2], 2 * np.pi), bins=4, range=(0, 2 * np.pi))[0] / len(draws)
        assert np.all(np.abs(q - 0.25) < 0.04)


def test_augment_config_validation():
    with pytest.raises(ValueError, match="stitch_prob"):
        AugmentConfig(stitch_prob=1.5)
    with pytest.raises(ValueError, match="center"):
        AugmentConfig(center="middle")
    with pytest.raises(ValueError, match="unknown keys"):
        AugmentConfig.from_dict({"taus": 1.0})
    with pytest.raises(ValueError, match="clutter_prob"):
        AugmentConfig(clutter_prob=-0.1)
    with pytest.raises(ValueError, match="clutter_radius"):
        AugmentConfig(clutter_radius=0.0)


def test_clutter_mask_drops_low_points_inside_boxes_in_either_frame():
    # a 4 x 2 m box (halves 2 and 1) at (10, 5), turned 90 degrees: it spans x 9..11, y 3..7 in the map
    boxes = np.array([[10.0, 5.0, 2.0, 1.0, math.pi / 2, 2.0]])
    world = np.array(
        [
            [10.0, 5.0, 1.0],  # inside, low: dropped
            [10.5, 6.5, 0.0],  # inside (the long side runs along map y after the turn), low: dropped
            [11.5, 5.0, 1.0],  # beyond the short side
            [10.0, 5.0, 2.5],  # inside the rectangle but above z_top: a wall or crown, kept
            [30.0, 5.0, 1.0],  # far away
        ]
    )
    keep = clutter_keep_mask(world, None, boxes)
    assert keep.tolist() == [False, False, True, True, True]
    T = se3_from_pose2d(4.0, -3.0, 0.7, 1.5)
    sensor = (world - T[:3, 3]) @ T[:3, :3]
    assert clutter_keep_mask(sensor, T, boxes).tolist() == keep.tolist()
    assert clutter_keep_mask(world, None, boxes[:0]).all()


def test_clutter_boxes_lie_around_the_anchor_below_its_sensor_height():
    cfg = AugmentConfig(clutter_prob=1.0, clutter_boxes=5.0, clutter_radius=20.0, clutter_height=0.5)
    T = se3_from_pose2d(100.0, -40.0, 0.3, 1.8)
    rng = np.random.default_rng(3)
    boxes = np.concatenate([sample_clutter_boxes(T, rng, cfg) for _ in range(200)])
    assert 800 < len(boxes) < 1200  # Poisson(5) per draw
    assert np.hypot(boxes[:, 0] - 100.0, boxes[:, 1] + 40.0).max() <= 20.0
    np.testing.assert_allclose(boxes[:, 5], 2.3)
    assert boxes[:, 2].min() >= 1.0 and boxes[:, 3].max() <= 5.0


def test_dataset_items_match_scene_projected_from_their_labels(tmp_path, scene):
    poses, seq = scene_sequence(tmp_path, scene, 22)
    aug = AugmentConfig(
        stitch_prob=0.4, rotate_prob=0.6, rotate_max_deg=60.0, map_stride=5, tau=1.5, center="anchor"
    )
    ds = TupleDataset([seq], BEV, augment=aug, seed=1)
    seen = set()
    for k in range(len(ds)):
        it = ds[k]
        seen.add(it["kind"])
        for j in range(3):
            x, y, yaw = (float(v) for v in it["poses"][j])
            ref = BEV.image(scan_from(scene, se3_from_pose2d(x, y, yaw, 1.5)))
            img = it["images"][j, 0].numpy()
            score = overlap(img, ref)
            # real frames: the cached voxels give the bag's image; rotated/stitched views re-voxelise
            # voxel centres in the new frame, so compare with nearby wrong poses instead of exactness
            assert score > (0.9 if it["kind"] == KIND_REAL else 0.3), (k, j, it["kind"], score)
            turned = BEV.image(scan_from(scene, se3_from_pose2d(x, y, yaw + math.radians(5.0), 1.5)))
            assert overlap(img, turned) < score - 0.1, (k, j, it["kind"])
            if it["kind"] == KIND_ROTATED:  # the reference's label (ours + 2 psi) is far off
                psi = wrap_angle(float(pose2d_of(poses[it["index"] - 2 * (2 - j)])[2]) - yaw)
                if abs(psi) > math.radians(15):
                    bad = BEV.image(scan_from(scene, se3_from_pose2d(x, y, yaw + 2 * psi, 1.5)))
                    assert overlap(img, bad) < score - 0.2
    assert seen == {KIND_REAL, KIND_ROTATED, KIND_STITCHED}


def test_clutter_dropout_removes_the_same_map_points_from_every_view_and_keeps_labels(tmp_path, scene):
    # walls here start at z = 0 and the sensor is at 1.5 m, so points below 2.0 m inside boxes go
    _, seq = scene_sequence(tmp_path, scene, 12)
    plain = TupleDataset([seq], BEV, augment=AugmentConfig(stitch_prob=0.0, rotate_prob=0.0), seed=2)
    aug = AugmentConfig(
        stitch_prob=0.0, rotate_prob=0.0, clutter_prob=1.0, clutter_boxes=8.0, clutter_radius=15.0
    )
    ds = TupleDataset([seq], BEV, augment=aug, seed=2)
    fewer = 0
    for k in range(len(ds)):
        a, b = ds[k], plain[k]
        assert a["kind"] == b["kind"] == KIND_REAL
        assert torch.equal(a["poses"], b["poses"])  # labels unchanged
        # density only ever goes down (saturated pixels may stay at the cap)
        assert (a["images"] <= b["images"] + 1e-6).all()
        fewer += int((a["images"] < b["images"] - 1e-6).any())
        # the views agree on what is gone: rebuild the boxes from the item's generator and check
        # that each view equals its scan without exactly the points in them
        rng = item_rng(2, 0, k)
        rng.random(), rng.random(), rng.random()
        frames = ds.frames_of(k)
        boxes = sample_clutter_boxes(seq.poses[int(frames[-1])], rng, aug)
        for j, f in enumerate(frames):
            pts = seq.points(int(f))
            kept = pts[clutter_keep_mask(pts, seq.poses[int(f)], boxes)]
            np.testing.assert_array_equal(a["images"][j, 0].numpy(), BEV.image(kept))
    assert fewer >= len(ds) // 2
