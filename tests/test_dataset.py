"""Training data: past-only tuples, the on-disk scan cache keyed by bag and voxel config, pose stats."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from scenes import wall_scene

from bevdiffloc_core.bags import BagError, BagWriter, Frame
from bevdiffloc_core.bev import BEVConfig, voxel_centres
from bevdiffloc_core.geometry import pose2d_of, se3_from_pose2d
from bevdiffloc_core.train.augment import AugmentConfig
from bevdiffloc_core.train.dataset import (
    KIND_REAL,
    KIND_STITCHED,
    SequenceCache,
    TupleDataset,
    cache_path,
    item_rng,
    load_sequences,
    pose_stats,
    tuple_indices,
)

BEV = BEVConfig(half_size=20.0, resolution=0.8, leaf=0.8, saturation=5)


def scene(seed: int = 0) -> np.ndarray:
    return wall_scene(seed, walls=30, extent=50, half_length=3, points=400, height=5)


def scan(world: np.ndarray, T: np.ndarray) -> np.ndarray:
    p = (world - T[:3, 3]) @ T[:3, :3]
    return p[np.abs(p[:, :2]).max(1) < 25].astype(np.float32)


def write_bag(path, poses, world, skip_pose=(), empty=(), name="seq") -> None:
    with BagWriter(path, map_info={"map_frame": "map", "sequence": name, "dataset": "unit"}) as w:
        for k, T in enumerate(poses):
            pts = np.zeros((0, 3), np.float32) if k in empty else scan(world, T)
            pose = None if k in skip_pose else T
            w.write(Frame(stamp_ns=10**9 + k * 10**8, points=pts, pose=pose, frame_id="lidar"))


@pytest.fixture(scope="module")
def world():
    return scene()


@pytest.fixture(scope="module")
def bag(tmp_path_factory, world):
    path = tmp_path_factory.mktemp("bags") / "seq_a"
    poses = [se3_from_pose2d(0.8 * k, 0.2 * k, 0.03 * k, 1.0) for k in range(14)]
    write_bag(path, poses, world, empty={9}, name="seq_a")
    return path, poses


@pytest.fixture(scope="module")
def seq(tmp_path_factory, bag):
    return SequenceCache.build(bag[0], BEV, tmp_path_factory.mktemp("cache"), progress=False)


def test_tuple_indices_past_only_and_all_valid():
    valid = np.ones(12, bool)
    assert tuple_indices(valid, 2, 3).tolist() == list(range(4, 12))
    valid[6] = False
    # i is kept only if i - 4, i - 2 and i are all valid
    assert tuple_indices(valid, 2, 3).tolist() == [4, 5, 7, 9, 11]
    assert tuple_indices(valid, 1, 2).tolist() == [1, 2, 3, 4, 5, 8, 9, 10, 11]
    assert tuple_indices(np.ones(4, bool), 2, 3).size == 0
    with pytest.raises(ValueError, match="spacing"):
        tuple_indices(valid, 0, 3)


def test_sequence_cache_holds_voxel_centres_and_poses(tmp_path, bag, world):
    path, poses = bag
    seq = SequenceCache.build(path, BEV, tmp_path, progress=False)
    assert len(seq) == 14 and seq.name == "seq_a"
    assert seq.valid.tolist() == [k != 9 for k in range(14)]
    for k in (0, 5, 13):
        ref = voxel_centres(scan(world, poses[k]), leaf=BEV.leaf, half_size=BEV.half_size)
        got = seq.points(k)
        assert got.dtype == np.float32

        def keys(pts):
            return np.unique(np.round(pts / BEV.leaf - 0.5).astype(np.int64), axis=0)

        np.testing.assert_array_equal(keys(got), keys(ref))  # the same voxels ...
        np.testing.assert_allclose(
            np.sort(got, axis=0), np.sort(ref, axis=0), atol=1e-5
        )  # ... at the centres
        np.testing.assert_allclose(seq.poses[k], poses[k], atol=1e-9)
        # the BEV of the cached voxels is the BEV of the raw scan
        np.testing.assert_array_equal(BEV.image(got), BEV.image(scan(world, poses[k])))
    assert seq.map_info["dataset"] == "unit"


def test_cache_is_reused_and_keyed_by_voxel_config_and_bag(tmp_path, bag, world):
    path, poses = bag
    a = SequenceCache.build(path, BEV, tmp_path, progress=False)
    f = cache_path(path, BEV, tmp_path)
    assert f.is_file()
    stamp = f.stat().st_mtime_ns
    b = SequenceCache.build(path, BEV, tmp_path, progress=False)  # loaded, not rebuilt
    assert f.stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(a.voxels, b.voxels)
    np.testing.assert_array_equal(a.offsets, b.offsets)
    # another voxel size is another file with other content
    bev2 = BEVConfig(half_size=20.0, resolution=0.8, leaf=0.4, saturation=5)
    f2 = cache_path(path, bev2, tmp_path)
    assert f2 != f
    c = SequenceCache.build(path, bev2, tmp_path, progress=False)
    assert c.leaf == 0.4 and len(c.voxels) > len(a.voxels)
    # a rewritten bag (new files) never reuses the old cache
    other = tmp_path / "seq_b"
    write_bag(other, poses[:6], world)
    assert cache_path(other, BEV, tmp_path) != f
    os.utime(next(p for p in path.iterdir() if p.suffix == ".mcap"), ns=(stamp, stamp + 10**9))
    assert cache_path(path, BEV, tmp_path) != f


def test_bag_without_ground_truth_is_rejected(tmp_path, world):
    path = tmp_path / "nogt"
    poses = [se3_from_pose2d(k, 0, 0) for k in range(4)]
    write_bag(path, poses, world, skip_pose=set(range(4)))
    with pytest.raises(BagError, match="ground-truth"):
        SequenceCache.from_bag(path, BEV, progress=False)
    with pytest.raises(ValueError, match="no bags"):
        load_sequences([], BEV, tmp_path)


def test_tuple_dataset_items_are_past_only_real_frames(seq, bag):
    _, poses = bag
    ds = TupleDataset([seq], BEV, spacing=2, size=3, cache_images=True)
    assert [int(i) for i in ds.items[:, 1]] == [4, 5, 6, 7, 8, 10, 12]  # 9 empty: 9, 11, 13 dropped
    it = ds[2]
    assert it["images"].shape == (3, 1, BEV.size, BEV.size) and it["images"].dtype == torch.float32
    assert it["kind"] == KIND_REAL and it["index"] == 6
    np.testing.assert_allclose(
        it["poses"].numpy(), pose2d_of(np.stack([poses[2], poses[4], poses[6]])), atol=1e-5
    )
    for j, f in enumerate([2, 4, 6]):
        np.testing.assert_array_equal(it["images"][j, 0].numpy(), BEV.image(seq.points(f)))


def test_items_are_deterministic_per_seed_epoch_and_index(seq, bag):
    aug = AugmentConfig(stitch_prob=1.0, map_stride=3, tau=1.0, center="anchor")
    ds1 = TupleDataset([seq], BEV, augment=aug, seed=5)
    ds2 = TupleDataset([seq], BEV, augment=aug, seed=5)
    a, b = ds1[3], ds2[3]
    assert a["kind"] == KIND_STITCHED
    assert torch.equal(a["poses"], b["poses"]) and torch.equal(a["images"], b["images"])
    assert a["seed"] == b["seed"]
    ds2.set_epoch(1)
    c = ds2[3]
    assert not torch.equal(a["poses"], c["poses"]) and a["seed"] != c["seed"]
    # the generator depends on (seed, epoch, index) only
    assert item_rng(5, 0, 3).random() == item_rng(5, 0, 3).random() != item_rng(5, 0, 4).random()


def test_pose_stats_from_training_positions(seq, bag):
    _, poses = bag
    codec = pose_stats([seq])
    xy = np.stack([p[:2, 3] for k, p in enumerate(poses) if k != 9])
    np.testing.assert_allclose(codec.mean_xy, xy.mean(0), atol=1e-9)
    np.testing.assert_allclose(codec.std_xy, np.maximum(xy.std(0), 1.0), atol=1e-9)
