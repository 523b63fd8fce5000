"""bevdiffloc_core.mapping: map build (moving objects out), file round trip, metadata checks, the
build_map tool, and which map a ``map`` parameter names."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import line_bags, wall_scene

from bevdiffloc_core.mapping import MapError, PointMap, map_path_for
from bevdiffloc_core.mapping.build import build_map


def _moving_car_bag(path, frames: int = 12):
    """A sensor standing still in a wall scene while a car (a 2 m box of points) drives past it,
    2.5 m a scan: the walls are hit by every scan, each voxel of the car's path by one or two.
    Returns (path, walls, cars): the wall points and each scan's car points as the map sees them
    (map frame, after the bag's float32 sensor-frame storage)."""
    from bevdiffloc_core.bags import BagWriter, Frame
    from bevdiffloc_core.geometry import se3_from_pose2d

    world = wall_scene(1, walls=10, extent=12, half_length=3, points=400, height=3)
    rng = np.random.default_rng(0)
    box = rng.uniform([-1, -0.8, 0], [1, 0.8, 1.5], (300, 3))
    T = se3_from_pose2d(0.0, 0.0, 0.0, 1.0)
    cars = []
    with BagWriter(path, map_info={"map_frame": "map", "dataset": "unit",
                                   "map_origin": [5.0, 6.0, 0.0]}) as w:
        for k in range(frames):
            car = box + [k * 2.5 - 15.0, 20.0, 0.0]  # the car's lane, far from the walls (|y| <= 15)
            pts = (np.concatenate([world, car]) - T[:3, 3]).astype(np.float32)
            w.write(Frame(stamp_ns=10**9 + k * 10**8, points=pts, pose=T, frame_id="lidar"))
            cars.append(pts[len(world):].astype(np.float64) + T[:3, 3])
    walls = pts[:len(world)].astype(np.float64) + T[:3, 3]  # the same in every scan
    return path, walls, cars


def _voxel_means(points: np.ndarray, voxel: float) -> np.ndarray:
    """Mean of the points of each voxel (floor(p / voxel)), in voxel order."""
    _, inv, counts = np.unique(np.floor(points / voxel), axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    return np.stack([np.bincount(inv, weights=points[:, k]) for k in range(3)], 1) / counts[:, None]


def _sorted(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort(points.T[::-1])]


def _hit_voxels(bags, voxel: float, min_hits: int) -> int:
    """How many voxels at least ``min_hits`` scans of ``bags`` hit (the map frame by each scan's
    ground truth, the points as the bags store them): what a map of those bags must hold."""
    from bevdiffloc_core.bags import BagReader

    per_scan = []
    for bag in bags:
        with BagReader(bag) as reader:
            for f in reader:
                pts = np.asarray(f.points, dtype=np.float64)
                world = pts @ f.pose[:3, :3].T + f.pose[:3, 3]
                per_scan.append(np.unique(np.floor(world / voxel), axis=0))
    _, hits = np.unique(np.concatenate(per_scan), axis=0, return_counts=True)
    return int((hits >= min_hits).sum())


def test_moving_objects_are_left_out_and_static_structure_kept(tmp_path):
    bag, walls, cars = _moving_car_bag(tmp_path / "car")
    m = build_map([bag], voxel=0.4, min_hits=3, progress=False)
    on_car_lane = np.abs(m.points[:, 1] - 20.0) < 1.0
    assert not on_car_lane.any()  # every car voxel was hit by fewer than 3 scans
    # the walls stay, every voxel of them and nothing else, each at the mean of its wall points
    expected = _voxel_means(walls, 0.4)
    assert len(m) == len(expected)
    np.testing.assert_allclose(_sorted(m.points), _sorted(expected), atol=1e-9)
    everything = build_map([bag], voxel=0.4, min_hits=1, progress=False)
    car_voxels = len(np.unique(np.floor(np.concatenate(cars) / 0.4), axis=0))
    assert (np.abs(everything.points[:, 1] - 20.0) < 1.0).sum() == car_voxels  # with min_hits 1
    assert len(everything) == len(expected) + car_voxels
    assert m.info["map_origin"] == [5.0, 6.0, 0.0] and m.info["dataset"] == "unit"
    assert m.info["scans"] == 12 and m.info["sources"] == ["car"]
    assert m.poses.shape == (12, 6)


def test_map_points_are_in_the_map_frame(tmp_path):
    bags = line_bags(tmp_path, sequences=2, frames=10)
    m = build_map(bags, voxel=0.4, min_hits=2, progress=False)
    world = wall_scene(0, walls=25, extent=30, half_length=3, points=300, height=5)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(world).query(m.points.astype(np.float64))
    assert np.percentile(d, 95) < 0.4  # each map point is the mean of world points in its voxel
    assert m.info["sources"] == ["seq0", "seq1"]


def test_save_load_round_trip_is_compact_and_exact_to_2mm(tmp_path):
    rng = np.random.default_rng(3)
    pts = rng.uniform([-300, -200, -5], [300, 200, 20], (20000, 3)).astype(np.float32)
    m = PointMap(points=pts, voxel=0.4, poses=np.zeros((3, 6)), info={"map_origin": [1.0, 2.0, 0.0]})
    path = m.save(tmp_path / "town")
    assert path.name == "town.map.npz"
    back = PointMap.load(path)
    a = pts[np.lexsort(np.floor(pts / 0.4).T[::-1])]  # the file stores points in voxel order
    assert np.abs(back.points - a).max() < 0.4 / 255 + 1e-4
    assert back.info["map_origin"] == [1.0, 2.0, 0.0] and back.voxel == pytest.approx(0.4)
    assert path.stat().st_size < 12 * len(pts)  # below float32 coordinates even for random points


def test_load_errors_name_the_file_and_the_fix(tmp_path):
    with pytest.raises(MapError, match="does not exist.*build_map"):
        PointMap.load(tmp_path / "missing.map.npz")
    bad = tmp_path / "bad.map.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(MapError, match="bad.map.npz.*not a readable"):
        PointMap.load(bad)
    other = tmp_path / "other.map.npz"
    np.savez_compressed(other, cells=np.zeros((1, 3), np.int32), offsets=np.zeros((1, 3), np.uint8),
                        poses=np.zeros((0, 6), np.float32), info=np.frombuffer(b'{"format": "x"}', np.uint8))
    with pytest.raises(MapError, match="format 'x'"):
        PointMap.load(other)


def test_check_against_the_checkpoints_map_frame():
    m = PointMap(points=np.zeros((20, 3)), voxel=0.4,
                 info={"map_origin": [0.0, 0.0, 0.0], "dataset": "bevdiffloc-synth", "map_frame": "map"})
    m.check_against({"map_origin": [0.5, 0.0, 0.0], "dataset": "bevdiffloc-synth"}, "model")
    m.check_against({}, "a model without map info")
    with pytest.raises(MapError, match="map_origin.*does not belong|does not belong.*map_origin"):
        m.check_against({"origin": [620000.0, 5735000.0, 0.0]}, "checkpoint oxford.pt")
    with pytest.raises(MapError, match="dataset 'bevdiffloc-synth' \\(map\\) vs 'oxford'"):
        m.check_against({"dataset": "oxford"}, "checkpoint oxford.pt")


def test_bags_of_different_map_frames_are_refused(tmp_path):
    from bevdiffloc_core.bags import BagWriter, Frame
    from bevdiffloc_core.geometry import se3_from_pose2d

    paths = []
    for name, origin in (("a", [0.0, 0.0, 0.0]), ("b", [100.0, 0.0, 0.0])):
        with BagWriter(tmp_path / name, map_info={"map_frame": "map", "map_origin": origin}) as w:
            w.write(Frame(stamp_ns=10**9, points=np.ones((10, 3), np.float32), pose=se3_from_pose2d(0, 0, 0),
                          frame_id="lidar"))
        paths.append(tmp_path / name)
    with pytest.raises(MapError, match="map_origin"):
        build_map(paths, progress=False)


def test_a_bag_without_ground_truth_is_refused(tmp_path):
    from bevdiffloc_core.bags import BagWriter, Frame

    with BagWriter(tmp_path / "nogt", map_info={"map_frame": "map"}) as w:
        w.write(Frame(stamp_ns=10**9, points=np.ones((10, 3), np.float32), pose=None, frame_id="lidar"))
    with pytest.raises(MapError, match="no ground truth"):
        build_map([tmp_path / "nogt"], progress=False)


def test_build_map_tool_writes_the_map_and_reports_it(tmp_path, capsys):
    from bevdiffloc_core.cli.build_map import main

    bags = line_bags(tmp_path, sequences=2, frames=8)
    assert main([*bags, "--out", str(tmp_path / "unit"), "--min-hits", "2", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "unit.map.npz" in text and "points" in text and "MB" in text and "built in" in text
    assert len(PointMap.load(tmp_path / "unit.map.npz")) == _hit_voxels(bags, 0.4, 2)
    assert main([str(tmp_path / "missing"), "--out", str(tmp_path / "x"), "--no-progress"]) == 2


def test_the_map_parameter_names_a_file():
    from bevdiffloc_core.mapping.loader import map_file
    from bevdiffloc_core.params import LocalizerParams, ParamError

    assert map_file(LocalizerParams(map="none")) is None
    assert map_file(LocalizerParams(map="NONE")) is None
    assert map_file(LocalizerParams(map="/maps/town.map.npz")).as_posix() == "/maps/town.map.npz"
    assert map_file(LocalizerParams(map="", checkpoint="/m/model.pt")).as_posix() == "/m/model.map.npz"
    assert map_path_for("runs/small/model.pt").as_posix() == "runs/small/model.map.npz"
    with pytest.raises(ParamError, match="model_check_period"):
        LocalizerParams(model_check_period=-1.0).validate()
    with pytest.raises(ParamError, match="verify_ratio"):
        LocalizerParams(verify_ratio=1.5).validate()


def test_load_verifier_default_named_and_none(tmp_path):
    from types import SimpleNamespace

    from bevdiffloc_core.mapping.loader import load_verifier
    from bevdiffloc_core.params import LocalizerParams

    est = SimpleNamespace(map_info={"map_origin": [0.0, 0.0, 0.0]})
    ckpt = tmp_path / "model.pt"
    # a checkpoint without a map beside it: the model alone
    assert load_verifier(LocalizerParams(checkpoint=str(ckpt)), est) is None
    assert load_verifier(LocalizerParams(map="none"), est) is None
    with pytest.raises(MapError, match="does not exist"):
        load_verifier(LocalizerParams(map=str(tmp_path / "named.map.npz")), est)
    rng = np.random.default_rng(0)
    PointMap(points=rng.uniform(-20, 20, (2000, 3)), voxel=0.4, info={"map_origin": [0.0, 0.0, 0.0]}).save(
        map_path_for(ckpt))
    v = load_verifier(LocalizerParams(checkpoint=str(ckpt), map_process=False), est)
    assert v is not None and len(v.matcher.map) == 2000
    with pytest.raises(MapError, match="does not belong"):
        load_verifier(LocalizerParams(checkpoint=str(ckpt)),
                      SimpleNamespace(map_info={"map_origin": [900.0, 0, 0]}))


def _static_points_in_world(bag) -> np.ndarray:
    from bevdiffloc_core.bags import BagReader

    with BagReader(bag) as r:
        return np.concatenate([f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3] for f in r])


def test_maps_of_converted_oxford_and_nclt_bags(tmp_path):
    """The converters' bags (their map frames, z-up sensor frames and ground truth) make maps whose
    points are the world points the scans saw, with the converters' map origin."""
    from scipy.spatial import cKDTree
    from test_nclt import U0, _gt_line, _records, _session
    from test_oxford import HEADER, ZERO, _ins_row, _write_bin

    from bevdiffloc_core.cli import convert_nclt, convert_oxford

    rng = np.random.default_rng(4)
    wall = np.column_stack([np.full(300, 12.0), rng.uniform(-8, 8, 300), rng.uniform(-3, 1, 300)])  # FRD
    # Oxford: 4 scans 0.2 m apart while driving north, the wall ahead
    root = tmp_path / "2019-01-11-14-02-26-radar-oxford-10k"
    (root / "velodyne_left").mkdir(parents=True)
    (root / "gps").mkdir()
    t0 = 1547215346000000
    stamps = [t0 + 100_000 * k for k in range(1, 5)]
    for k, t in enumerate(stamps):
        _write_bin(root / "velodyne_left" / f"{t}.bin", wall - [0.2 * (k + 1), 0, 0], np.zeros(300))
    (root / "velodyne_left.timestamps").write_text("".join(f"{t} 1\n" for t in stamps))
    rows = [_ins_row(t0 + 20_000 * k, 0.04 * k, 0.0, 0.0, 0, 0, 0.0) for k in range(40)]
    (root / "gps" / "ins.csv").write_text(HEADER + "".join(rows))
    argv = [str(root), str(tmp_path / "oxford"), "--origin", "619990", "5735000", "0"]
    for name in ("ins", "velodyne_left"):
        argv += ["--extrinsic", name, *ZERO]
    assert convert_oxford.main(argv) == 0
    # NCLT: 3 scans of the same wall, standing still
    gt = [_gt_line(U0, 5.0, 5.0, 0.0, 0, 0, 0), _gt_line(U0 + 400_000, 5.0, 5.0, 0.0, 0, 0, 0)]
    records = _records([tuple(p) for p in wall])
    session = _session(tmp_path, {U0 + 1000 * k: records for k in range(1, 4)}, gt)
    assert convert_nclt.main([str(session), str(tmp_path / "nclt")]) == 0
    cases = ((tmp_path / "oxford", [619990.0, 5735000.0, 0.0]), (tmp_path / "nclt", [0.0, 0.0, 0.0]))
    for bag, origin in cases:
        m = build_map([bag], voxel=0.4, min_hits=2, progress=False)
        assert m.info["map_origin"] == origin and len(m) == _hit_voxels([bag], 0.4, 2)
        d, _ = cKDTree(_static_points_in_world(bag)).query(m.points.astype(np.float64))
        assert d.max() < 0.4  # every map point is a mean of world points of its voxel


def test_occupied_cells_settle_the_inlier_test_exactly():
    from scipy.spatial import cKDTree

    from bevdiffloc_core.mapping import MapError
    from bevdiffloc_core.mapping.matcher import OccupiedCells

    rng = np.random.default_rng(3)
    pts = rng.uniform(-20, 20, (5000, 3)) * [1, 1, 0.2]
    cells = OccupiedCells(pts, 1.0 / np.sqrt(3.0) * (1 - 1e-9))
    q = np.concatenate([pts + rng.normal(0, 0.3, pts.shape), rng.uniform(-40, 40, (2000, 3))])
    near = cells.contains(q)
    assert 0 < near.sum() < len(q) and not near[-1000:][np.abs(q[-1000:]).max(1) > 25].any()
    d, _ = cKDTree(pts).query(q)
    assert (d[near] <= 1.0).all()  # a point in an occupied cell is within the inlier distance
    same = {tuple(k) for k in np.floor(pts / cells.cell).astype(int)}
    assert near.tolist() == [tuple(k) in same for k in np.floor(q / cells.cell).astype(int)]
    # the sorted keys (a sparse map of a large box) give the same answers and the same count
    assert cells.bits is not None and len(cells) == len(same)
    keyed = OccupiedCells(pts, cells.cell, bitmap=False)
    assert keyed.bits is None and len(keyed) == len(same)
    np.testing.assert_array_equal(keyed.contains(q), near)
    with pytest.raises(MapError, match="cell > 0"):
        OccupiedCells(pts, 0.0)
    with pytest.raises(MapError, match="tiles"):
        OccupiedCells(np.array([[0.0, 0.0, 0.0], [1e18, 1e18, 1e3]]), 0.5)
