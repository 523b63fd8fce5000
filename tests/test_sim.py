"""Synthetic benchmark: ray geometry, simulated HDL-32E, town/drive determinism, protocol, make_benchmark."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from bevdiffloc_core.bags import BagReader
from bevdiffloc_core.cli import make_benchmark
from bevdiffloc_core.geometry import angle_diff, euler_to_matrix, se3, yaw_of
from bevdiffloc_core.sim import (
    BenchmarkConfig,
    LidarConfig,
    LidarSimulator,
    Obstacles,
    SequenceSimulator,
    TownConfig,
    build_town,
    make_protocol,
)
from bevdiffloc_core.sim.benchmark import opposite_mask, read_manifest, write_manifest
from bevdiffloc_core.sim.lidar import HDL32E_ELEVATIONS_DEG
from bevdiffloc_core.sim.primitives import (
    make_boxes,
    make_cylinders,
    make_ellipsoids,
    ray_boxes,
    ray_cylinders,
    ray_ellipsoids,
    ray_ground,
)

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "bags" / "sample_test"
EMPTY = np.zeros((0, 7), np.float32)


def _ray(prims, fn, origin, d):
    d = np.asarray(d, np.float32) / np.linalg.norm(d)
    col = lambda k: np.full((len(prims), 1), d[k], np.float32)  # noqa: E731
    return fn(np.asarray(origin, np.float64), col(0), col(1), col(2), prims)[:, 0]


# ---------------------------------------------------------------- ray geometry
def test_ray_hits_axis_aligned_and_rotated_box_at_the_right_range():
    boxes = make_boxes([10.0, 10.0], [0.0, 0.0], 0.0, 5.0, [1.0, 1.0], [5.0, 1.0], [0.0, np.pi / 4])
    t = _ray(boxes, ray_boxes, (0, 0, 1.8), (1, 0, 0))
    assert t[0] == pytest.approx(9.0, abs=1e-5)
    assert t[1] == pytest.approx(10.0 - np.sqrt(2.0), abs=1e-5)  # a corner points at the sensor
    # slanted ray onto the face x = 9: t = 9 / cos(el)
    el = np.deg2rad(-10.0)
    t = _ray(boxes[:1], ray_boxes, (0, 0, 1.8), (np.cos(el), 0, np.sin(el)))
    assert t[0] == pytest.approx(9.0 / np.cos(el), abs=1e-4)


def test_ray_box_top_face_miss_and_inside():
    car = make_boxes(0.0, 0.0, 0.25, 1.5, 2.0, 1.0, 0.3)
    assert _ray(car, ray_boxes, (0, 0, 5.0), (0, 0, -1))[0] == pytest.approx(3.5, abs=1e-5)
    assert np.isinf(_ray(car, ray_boxes, (0, 0, 5.0), (1, 0, 0))[0])  # passes above
    assert np.isinf(_ray(car, ray_boxes, (0, 0, 1.0), (1, 0, 0))[0])  # starts inside
    assert np.isinf(_ray(car, ray_boxes, (0, 5, 1.0), (0, 1, 0))[0])  # points away


def test_ray_cylinder_side_cap_and_ellipsoid():
    cyl = make_cylinders(5.0, 0.0, 0.5, 0.0, 3.0)
    assert _ray(cyl, ray_cylinders, (0, 0, 1.0), (1, 0, 0))[0] == pytest.approx(4.5, abs=1e-5)
    assert _ray(cyl, ray_cylinders, (5.2, 0, 5.0), (0, 0, -1))[0] == pytest.approx(2.0, abs=1e-5)
    assert np.isinf(_ray(cyl, ray_cylinders, (0, 0, 4.0), (1, 0, 0))[0])
    # grazing line at distance 0.3 from the axis: chord entry at 5 - sqrt(0.25 - 0.09)
    assert _ray(cyl, ray_cylinders, (0, 0.3, 1.0), (1, 0, 0))[0] == pytest.approx(5 - 0.4, abs=1e-4)
    ell = make_ellipsoids(0.0, 10.0, 3.0, 2.0, 1.0)
    assert _ray(ell, ray_ellipsoids, (0, 0, 3.0), (0, 1, 0))[0] == pytest.approx(8.0, abs=1e-4)
    assert _ray(ell, ray_ellipsoids, (0, 10, 10.0), (0, 0, -1))[0] == pytest.approx(6.0, abs=1e-4)


def test_ray_ground():
    el = np.deg2rad(np.array([[-30.0, -5.0, 0.0, 10.0]], np.float32))
    t = ray_ground(np.array([0.0, 0.0, 1.8]), np.sin(el))
    assert t[0, 0] == pytest.approx(1.8 / np.sin(np.deg2rad(30.0)), rel=1e-5)
    assert t[0, 1] == pytest.approx(1.8 / np.sin(np.deg2rad(5.0)), rel=1e-5)
    assert np.isinf(t[0, 2]) and np.isinf(t[0, 3])


# ---------------------------------------------------------------- simulated sensor
def _exact_lidar():
    return LidarSimulator(LidarConfig(range_noise=0.0, dropout=0.0, far_dropout=0.0))


def test_hdl32e_elevation_table():
    assert len(HDL32E_ELEVATIONS_DEG) == 32
    assert HDL32E_ELEVATIONS_DEG[0] == pytest.approx(-30.67)
    assert HDL32E_ELEVATIONS_DEG[-1] == pytest.approx(10.67)
    assert np.diff(HDL32E_ELEVATIONS_DEG) == pytest.approx(np.full(31, 4.0 / 3.0), abs=1e-3)


def test_scan_of_a_wall_lands_where_the_pose_says_even_when_tilted():
    wall = make_boxes(20.0, 0.0, 0.0, 6.0, 0.5, 30.0, 0.0)  # face at map x = 19.5
    pole = make_cylinders(0.0, 8.0, 0.3, 0.0, 5.0)
    pose = se3(euler_to_matrix(np.deg2rad(0.8), np.deg2rad(-0.5), np.deg2rad(30.0)), [2.0, 1.0, 1.8])
    scan = _exact_lidar().scan(Obstacles(wall, pole, EMPTY), pose, np.random.default_rng(0))
    world = scan.points @ pose[:3, :3].T + pose[:3, 3]
    assert np.abs(world[scan.hit == 0, 2]).max() < 2e-3  # ground z = 0 (mm rounding)
    w = world[scan.hit == 1]
    assert len(w) > 500 and np.abs(w[:, 0] - 19.5).max() < 3e-3
    p = world[scan.hit == 2]
    assert len(p) > 20 and np.abs(np.hypot(p[:, 0], p[:, 1] - 8.0) - 0.3).max() < 3e-3
    rng_ = np.linalg.norm(scan.points, axis=1)
    assert rng_.min() >= 0.5 and rng_.max() <= 100.0


def test_occlusion_nearest_hit_wins():
    near = make_boxes(5.0, 0.0, 0.0, 10.0, 0.5, 3.0, 0.0)
    far = make_boxes(15.0, 0.0, 0.0, 10.0, 0.5, 20.0, 0.0)
    obs = Obstacles(np.concatenate([far, near]), EMPTY, EMPTY)
    scan = _exact_lidar().scan(obs, se3(np.eye(3), [0, 0, 1.8]), np.random.default_rng(0))
    ahead = (scan.hit == 1) & (np.abs(scan.points[:, 1]) < 0.5 * scan.points[:, 0] / 5.0)
    assert np.abs(scan.points[ahead, 0] - 4.5).max() < 2e-3


def test_town_scan_has_hdl32e_like_point_count_and_noise_is_seeded():
    town = build_town(TownConfig(seed=0))
    day = town.day(0)
    g = town.graph
    a, b = g.edges[0]
    p = 0.5 * (g.nodes[a] + g.nodes[b])
    pose = se3(euler_to_matrix(0.0, 0.0, 0.3), [p[0], p[1], 1.8])
    lidar = LidarSimulator()
    obs = Obstacles(day.boxes, day.cylinders, day.ellipsoids)
    s1 = lidar.scan(obs, pose, np.random.default_rng(5))
    s2 = lidar.scan(obs, pose, np.random.default_rng(5))
    s3 = lidar.scan(obs, pose, np.random.default_rng(6))
    assert 40_000 <= len(s1.points) <= 70_000
    np.testing.assert_array_equal(s1.points, s2.points)
    assert len(s1.points) != len(s3.points) or not np.array_equal(s1.points, s3.points)
    assert set(np.unique(s1.hit)) >= {0, 1, 2, 3}  # ground, boxes, trunks/poles, crowns


# ---------------------------------------------------------------- town and drives
def test_town_is_deterministic_by_seed_and_varied():
    t1, t2 = build_town(TownConfig(seed=3)), build_town(TownConfig(seed=3))
    t3 = build_town(TownConfig(seed=4, size=250.0))
    assert not np.array_equal(t3.boxes[:5], build_town(TownConfig(seed=5, size=250.0)).boxes[:5])
    np.testing.assert_array_equal(t1.boxes, t2.boxes)
    np.testing.assert_array_equal(t1.cylinders, t2.cylinders)
    np.testing.assert_array_equal(t1.graph.nodes, t2.graph.nodes)
    assert t1.boxes.shape != t3.boxes.shape or not np.array_equal(t1.boxes, t3.boxes)
    b = t1.boxes
    assert np.ptp(b[:, 0]) > 400 and np.ptp(b[:, 1]) > 400  # about 500 x 500 m
    tall = b[b[:, 3] > 3.0]
    yaw = np.mod(tall[:, 6], np.pi / 2)
    assert np.mean(np.minimum(yaw, np.pi / 2 - yaw) > np.deg2rad(3)) > 0.1  # not only axis-aligned
    assert tall[:, 3].max() > 25 and tall[:, 3].min() < 8
    d = t1.graph.nodes[t1.graph.edges[:, 1]] - t1.graph.nodes[t1.graph.edges[:, 0]]
    ang = np.mod(np.arctan2(d[:, 1], d[:, 0]), np.pi / 2)
    assert np.any(np.minimum(ang, np.pi / 2 - ang) > np.deg2rad(15))  # diagonal streets
    d0, d1 = t1.day(0), t1.day(1)
    assert len(d0.boxes) != len(d1.boxes) or not np.array_equal(d0.boxes, d1.boxes)  # parked cars moved
    assert not np.array_equal(d0.ellipsoids[:, 3][:10], d1.ellipsoids[:, 3][:10])  # vegetation varies
    np.testing.assert_array_equal(d0.boxes, t2.day(0).boxes)


@pytest.fixture(scope="module")
def protocol():
    return make_protocol(BenchmarkConfig(seed=0))


def test_drives_are_10hz_along_streets_in_both_directions(protocol):
    town, seqs = protocol
    g = town.graph
    for s in seqs:
        d = s.drive
        assert np.all(np.diff(d.stamps_ns) == 100_000_000)
        step = np.hypot(*np.diff(d.poses[:, :2, 3], axis=0).T)
        assert step.max() < 1.4  # <= 14 m/s
        assert np.degrees(np.abs(angle_diff(yaw_of(d.poses[1:]), yaw_of(d.poses[:-1])))).max() < 8.0
        assert np.all(np.abs(d.poses[:, 2, 3] - 1.8) < 0.05)
        # on the street: lateral distance to the frame's street centre line within its half width
        a, b = g.nodes[g.edges[d.edge, 0]], g.nodes[g.edges[d.edge, 1]]
        u = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
        rel = d.poses[:, :2, 3] - a
        lateral = np.abs(rel[:, 0] * u[:, 1] - rel[:, 1] * u[:, 0])
        assert np.median(lateral) < 3.5 and np.percentile(lateral, 95) < g.width[d.edge].max() / 2
        assert 0.85 * 1000 < d.s[-1] <= 1001
        assert d.speed.max() > 8.0 and d.speed.min() < 6.0  # speed changes
    assert {s.split for s in seqs} == {"train", "test"}
    assert sum(s.split == "train" for s in seqs) == 4 and sum(s.split == "test" for s in seqs) == 3


def test_test_protocol_opposite_direction_unseen_lanes_and_coverage(protocol):
    town, seqs = protocol
    train = [s for s in seqs if s.split == "train"]
    test = [s for s in seqs if s.split == "test"]
    train_dirs = {(int(e), int(d)) for s in train
                  for e, d in zip(s.drive.edge, s.drive.direction, strict=True)}
    tr_xy = np.concatenate([s.drive.poses[:, :2, 3] for s in train])
    tr_yaw = np.concatenate([yaw_of(s.drive.poses) for s in train])
    tr_off = np.concatenate([s.drive.offset for s in train])
    tree = cKDTree(tr_xy)
    for s in test:
        np.testing.assert_array_equal(s.opposite, opposite_mask(s.drive, train_dirs))
        assert s.opposite.mean() >= 0.2
        xy = s.drive.poses[:, :2, 3]
        dist, idx = tree.query(xy, k=64, distance_upper_bound=8.0)
        assert tree.query(xy)[0].max() < 20.0  # inside the area covered by training
        # geometric check of the flags: on flagged frames the training frames within 8 m face away
        # (crossing streets at junctions: > 80 degrees)
        yaw = yaw_of(s.drive.poses)
        near = np.isfinite(dist)
        dyaw = np.abs(angle_diff(yaw[:, None], tr_yaw[np.minimum(idx, len(tr_yaw) - 1)]))
        faced = np.where(near, dyaw, np.pi).min(axis=1)
        flagged = s.opposite & near.any(axis=1)
        assert flagged.sum() > 0.15 * len(yaw)
        assert np.mean(faced[flagged] > np.deg2rad(80)) > 0.95
        assert np.mean(faced[~s.opposite & near.any(axis=1)] < np.deg2rad(30)) > 0.5
        off = s.drive.offset
        assert np.min(np.abs(off[:, None] - np.array([tr_off.min(), tr_off.max()]))) > 0.3
        assert np.all((off < tr_off.min()) | (off > tr_off.max()))  # lane offsets unseen in training


def test_protocol_and_scans_are_deterministic():
    cfg = BenchmarkConfig(seed=1, town=TownConfig(size=200.0), length_m=150.0, n_train=1, n_test=1,
                          min_opposite=0.0, n_vehicles=2, max_frames=30)
    (t1, s1), (t2, s2) = make_protocol(cfg), make_protocol(cfg)
    for a, b in zip(s1, s2, strict=True):
        np.testing.assert_array_equal(a.drive.poses, b.drive.poses)
        np.testing.assert_array_equal(a.drive.stamps_ns, b.drive.stamps_ns)
    sim1, sim2 = SequenceSimulator(t1, s1[1], cfg), SequenceSimulator(t2, s2[1], cfg)
    np.testing.assert_array_equal(sim1.scan(7).points, sim2.scan(7).points)
    assert not np.array_equal(sim1.scan(7).points, sim1.scan(8).points)


# ---------------------------------------------------------------- make_benchmark
TINY = ["--town-size", "200", "--length", "150", "--max-frames", "4", "--n-train", "1", "--n-test", "1",
        "--vehicles", "1", "--min-opposite", "0", "--no-progress"]


def test_read_manifest_round_trips_and_names_a_bad_file(tmp_path):
    cfg = BenchmarkConfig(seed=3, town=TownConfig(size=200.0), length_m=150.0, max_frames=4)
    write_manifest(tmp_path / "benchmark.json", cfg, [{"name": "train_00", "frames": 4}])
    back, seqs = read_manifest(tmp_path / "benchmark.json")
    assert back == cfg and seqs == [{"name": "train_00", "frames": 4}]
    with pytest.raises(ValueError, match="not found"):
        read_manifest(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_manifest(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a benchmark manifest"):
        read_manifest(tmp_path / "other.json")


def test_make_benchmark_tiny_writes_readable_bags_and_resumes(tmp_path, capsys):
    out = tmp_path / "synth"
    assert make_benchmark.main(["--out", str(out)] + TINY) == 0
    manifest = json.loads((out / "benchmark.json").read_text())
    assert [s["name"] for s in manifest["sequences"]] == ["train_00", "test_00"]
    args = make_benchmark.build_parser().parse_args(["--out", "x"] + TINY)
    # the manifest's config rebuilds the protocol exactly (nested configs, JSON lists -> tuples)
    assert BenchmarkConfig.from_dict(manifest["config"]) == make_benchmark._config(args)
    with pytest.raises(ValueError, match="unknown keys.*'seeds'"):
        BenchmarkConfig.from_dict({**manifest["config"], "seeds": 1})
    _, seqs = make_protocol(make_benchmark._config(args))
    for seq in seqs:
        with BagReader(out / seq.name) as r:
            frames = list(r)
            assert len(frames) == 4 and r.map_info["dataset"] == "bevdiffloc-synth"
            assert r.map_info["map_frame"] == "map" and r.map_info["split"] == seq.split
        for k, f in enumerate(frames):
            assert f.frame_id == "velodyne" and f.stamp_ns == seq.drive.stamps_ns[k]
            np.testing.assert_allclose(f.pose, seq.drive.poses[k], atol=1e-9)
            # voxel centres of the 0.4 m grid aligned with the BEV: coordinates = (i + 0.5) * 0.4
            frac = np.mod(f.points / 0.4, 1.0)
            assert len(f.points) > 1000 and np.allclose(frac, 0.5, atol=1e-3)
    mtime = (out / "train_00" / "metadata.yaml").stat().st_mtime_ns
    capsys.readouterr()
    assert make_benchmark.main(["--out", str(out)] + TINY) == 0
    assert "complete bag exists, skipped" in capsys.readouterr().out
    assert (out / "train_00" / "metadata.yaml").stat().st_mtime_ns == mtime
    # the sample bag is exactly a stretch of the test sequence
    assert make_benchmark.main(["--out", str(tmp_path), "--sample-only", "--sample-frames", "3"] + TINY) == 0
    with BagReader(tmp_path / "sample_test") as r:
        k0 = int(r.map_info["first_frame"])
        sample = list(r)
    assert len(sample) == 3
    for j, f in enumerate(sample):
        np.testing.assert_array_equal(f.points, frames[k0 + j].points)
    assert make_benchmark.main(["--out", str(tmp_path), "--sample-only"] + TINY) == 2  # exists, no --force


def test_sample_window_prefers_a_mixed_stretch():
    opp = np.zeros(100, bool)
    opp[60:90] = True
    k0 = make_benchmark.sample_window(opp, 20)
    seg = opp[k0:k0 + 20]
    assert seg.sum() == 10
    assert make_benchmark.sample_window(opp[:10], 20) == 0


def test_make_benchmark_help_and_bad_arguments(capsys):
    with pytest.raises(SystemExit) as exc:
        make_benchmark.main(["--help"])
    assert exc.value.code == 0
    assert make_benchmark.main(["--out", "/tmp/x", "--length", "-5"]) == 2


# ---------------------------------------------------------------- the committed sample bag
def test_committed_sample_bag():
    assert SAMPLE.is_dir(), "regenerate with: make_benchmark --sample-only --out bags/"
    size = sum(p.stat().st_size for p in SAMPLE.rglob("*") if p.is_file())
    assert size <= 20e6
    with BagReader(SAMPLE) as r:
        assert len(r) >= 150 and r.map_info["split"] == "test"
        stamps = r.ground_truth_stamps
        first = next(iter(r))
    assert np.all(np.diff(stamps) == 100_000_000)  # consecutive 10 Hz frames, not thinned
    assert first.pose is not None and len(first.points) > 1000
