"""Map verification with the shipped model and its shipped map on real scans of a test drive
(``bags/sample_test``: 150 scans of test_00, never part of the map): registration back from metres
off, verified inside the map and not outside it, tracking through a kidnap, a wrong track caught,
ground truth never read, and the measured success rates on the sample bag.

Thresholds: the figures measured on the sample bag when the map was committed, minus 5 points.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT
from bevdiffloc_core.mapping import map_path_for

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "bags" / "sample_test"
SHIPPED_MAP = map_path_for(DEFAULT_CHECKPOINT)
# measured on the sample bag when the map was committed (docs/results/synth_small_map/report.md)
TRACKING_SR_MEASURED = 100.0
GLOBAL_SR_MEASURED = 100.0

pytestmark = pytest.mark.skipif(
    not (DEFAULT_CHECKPOINT.is_file() and SHIPPED_MAP.is_file() and SAMPLE.is_dir()),
    reason="shipped model, map or sample bag missing")


@pytest.fixture(scope="module")
def shipped():
    """(estimator, verifier) of the shipped model and map, built once for the module."""
    from bevdiffloc_core.localizer import load_estimator
    from bevdiffloc_core.mapping.loader import load_verifier
    from bevdiffloc_core.params import LocalizerParams

    params = LocalizerParams(threads=1, map_process=False)  # tests read the matcher's structures
    est = load_estimator(params)
    return est, load_verifier(params, est)


@pytest.fixture(scope="module")
def frames():
    from bevdiffloc_core.bags import BagReader

    with BagReader(SAMPLE) as reader:
        return list(reader)


def _localizer(shipped, **changes):
    from bevdiffloc_core.localizer import Localizer
    from bevdiffloc_core.params import LocalizerParams

    est, ver = shipped
    return Localizer(est, LocalizerParams(threads=1, **changes), ver)


def _err(result) -> tuple[float, float]:
    from bevdiffloc_core.geometry import angle_diff

    return (float(np.hypot(*(result.pose[:2] - result.gt[:2]))),
            abs(math.degrees(float(angle_diff(result.pose[2], result.gt[2])))))


def test_a_real_scan_3m_off_registers_back_to_10cm(shipped, frames):
    from bevdiffloc_core.geometry import se3_from_pose2d

    _, ver = shipped
    errors = []
    for frame in frames[::25]:
        T = np.asarray(frame.pose)
        side = T[:3, :3] @ [0.0, 1.0, 0.0]  # the sensor's left
        start = T.copy()
        start[:3, 3] += 3.0 * side
        start[:3, :3] = (se3_from_pose2d(0, 0, math.radians(3.0)) @ T)[:3, :3]
        reg = ver.matcher.register(ver.matcher.prepare(frame.points), start)
        errors.append(np.linalg.norm(reg.T[:2, 3] - T[:2, 3]))
        assert reg.inlier_ratio >= ver.config.accept_ratio
    # the scans are 0.4 m voxel centres and the map comes from other drives: a few cm of error remain
    assert np.median(errors) < 0.1 and max(errors) < 0.25, errors


def test_a_large_maps_registration_target_is_averaged_into_voxels_under_the_budget(shipped):
    from bevdiffloc_core.mapping.matcher import MatcherConfig

    _, ver = shipped
    m = ver.matcher
    voxel = m.target_voxel
    assert voxel == 2 * m.map.voxel and m.target_points <= MatcherConfig().target_points
    cells = np.unique(np.floor(m.map.points.astype(np.float64) / voxel).astype(np.int64), axis=0)
    assert m.target_points == len(cells) < len(m.map) / 3
    # the inlier test keeps the map's own points, and the occupied cells change none of its answers
    assert m._inlier_tree.n == len(m.map)


def test_the_inlier_ratio_is_the_share_within_the_distance_of_a_map_point(shipped, frames):
    from scipy.spatial import cKDTree

    m = shipped[1].matcher
    tree = cKDTree(m.map.points)
    assert m.wait_cells(timeout=60)
    cells = m._inlier_cells
    try:
        for frame in frames[::50]:
            scan = m.prepare(frame.points)
            for dx in (0.0, 0.6, 4.0):
                T = np.asarray(frame.pose).copy()
                T[0, 3] += dx
                p = scan.fine_points @ T[:3, :3].T + T[:3, 3]
                d, _ = tree.query(p, distance_upper_bound=m.config.inlier_distance * (1 + 1e-9))
                want = np.count_nonzero(np.isfinite(d)) / len(p)
                m._inlier_cells = cells
                assert m.inlier_ratio(scan, T) == want
                m._inlier_cells = None  # before the cells are sorted: the KdTree alone
                assert m.inlier_ratio(scan, T) == want
    finally:
        m._inlier_cells = cells


def test_a_tracking_step_registers_a_thinned_cloud_and_counts_every_voxel(shipped, frames):
    """The tracking step registers the scan's fine voxels thinned to ``track_points`` (its covariances
    estimated on those alone), counts the inlier test over all of them, scales its Hessian to them,
    and builds neither of the global step's clouds."""
    import small_gicp

    from bevdiffloc_core.mapping.matcher import MapMatcher

    m = shipped[1].matcher
    cfg = m.config
    full = MapMatcher(m.map, dataclasses.replace(cfg, track_points=0), build_threads=1)
    for frame in frames[10:150:35]:
        scan = m.prepare(frame.points, tracking=True)
        voxels = small_gicp.voxelgrid_sampling(frame.points.astype(np.float64), cfg.fine_source)
        n = voxels.size()
        assert cfg.fine_points > n > cfg.track_points  # a 32-beam scan: about 2,700 voxels
        np.testing.assert_array_equal(scan.track_points_all, np.asarray(voxels.points())[:, :3])
        kept = np.asarray(scan.track.points())[:, :3]
        assert len(kept) == cfg.track_points and len(np.unique(kept, axis=0)) == len(kept)
        assert {tuple(q) for q in kept} <= {tuple(q) for q in scan.track_points_all}
        assert scan.track_scale == n / scan.track.size()
        T = np.asarray(frame.pose).copy()
        T[:2, 3] += [0.3, -0.2]
        thin = m.register(scan, T, coarse=False)
        assert set(scan._built) == {"track"}  # no fine or coarse cloud for a tracking step
        p = scan.track_points_all @ thin.T[:3, :3].T + thin.T[:3, 3]
        d, _ = m._inlier_tree.query(p.astype(np.float32),
                                    distance_upper_bound=cfg.inlier_distance * (1 + 1e-6))
        assert thin.inlier_ratio == np.count_nonzero(np.isfinite(d)) / n
        # against the registration of every voxel: centimetres apart, and the same information
        whole = full.register(full.prepare(frame.points), T, coarse=False)
        assert np.linalg.norm(thin.T[:2, 3] - whole.T[:2, 3]) < 0.1
        assert np.linalg.norm(thin.T[:2, 3] - frame.pose[:2, 3]) < 0.15
        assert abs(thin.inlier_ratio - whole.inlier_ratio) < 0.02
        ratio = np.diag(thin.hessian)[3:5] / np.diag(whole.hessian)[3:5]
        assert np.all((ratio > 0.5) & (ratio < 1.5)), ratio  # unscaled: about half


def test_tracking_points_reaches_the_matcher_and_0_registers_every_voxel(shipped, frames):
    from bevdiffloc_core.mapping.loader import matcher_config
    from bevdiffloc_core.mapping.matcher import MapMatcher
    from bevdiffloc_core.params import LocalizerParams, ParamError

    assert matcher_config(LocalizerParams()).track_points == -1  # the map's choice
    assert matcher_config(LocalizerParams(tracking_points=0)).track_points == 0
    with pytest.raises(ParamError, match="tracking_points"):
        LocalizerParams(tracking_points=-2).validate()
    m = shipped[1].matcher
    assert "calibration" not in m.map.info and m.config.track_points == 1500  # the shipped map's
    every = MapMatcher(m.map, matcher_config(LocalizerParams(tracking_points=0)), build_threads=1)
    scan = every.prepare(frames[30].points, tracking=True)
    assert scan.track is scan.fine and scan.track_scale == 1.0
    np.testing.assert_array_equal(scan.track_points_all, scan.fine_points)


def test_a_tracking_cloud_does_not_depend_on_the_threads(shipped, frames):
    m = shipped[1].matcher
    for frame in frames[20:60:20]:
        one, two = m.prepare(frame.points, 1), m.prepare(frame.points, 2)
        np.testing.assert_array_equal(one.track_points_all, two.track_points_all)
        np.testing.assert_array_equal(np.asarray(one.track.points()), np.asarray(two.track.points()))
        np.testing.assert_allclose(np.asarray(one.track.covs()), np.asarray(two.track.covs()), atol=1e-12)


def _local_map(shipped, frame, half: float = 80.0):
    from bevdiffloc_core.mapping import PointMap

    pts = shipped[1].matcher.map.points
    near = np.all(np.abs(pts[:, :2] - frame.pose[:2, 3]) < half, axis=1)
    return PointMap(points=pts[near], voxel=shipped[1].matcher.map.voxel)


def test_a_small_map_registers_to_its_own_points(shipped, frames):
    from bevdiffloc_core.mapping.matcher import MapMatcher, MatcherConfig

    local = _local_map(shipped, frames[0])
    own = MapMatcher(local)
    assert own.target_points == len(local) < MatcherConfig().target_points
    assert own.target_voxel == local.voxel
    averaged = MapMatcher(local, MatcherConfig(target_points=len(local) // 2))
    assert averaged.target_voxel == 2 * local.voxel and averaged.target_points <= len(local) // 2
    assert MapMatcher(local, MatcherConfig(target_points=0)).target_points == len(local)
    T = np.asarray(frames[0].pose).copy()
    T[:2, 3] += [0.3, -0.2]
    for matcher in (own, averaged):
        reg = matcher.register(matcher.prepare(frames[0].points), T)
        assert np.linalg.norm(reg.T[:2, 3] - frames[0].pose[:2, 3]) < 0.15
        assert reg.inlier_ratio > 0.9


def test_the_maps_structures_do_not_depend_on_the_build_threads(shipped, frames):
    from bevdiffloc_core.mapping.matcher import MapMatcher, MatcherConfig

    local = _local_map(shipped, frames[0])
    cfg = MatcherConfig(target_points=len(local) // 2)
    one, two = MapMatcher(local, cfg, build_threads=1), MapMatcher(local, cfg, build_threads=2)
    assert one.target_points == two.target_points
    np.testing.assert_array_equal(np.asarray(one.cloud.covs()), np.asarray(two.cloud.covs()))
    np.testing.assert_array_equal(np.asarray(one.voxels.voxel_covs()), np.asarray(two.voxels.voxel_covs()))
    T = np.asarray(frames[0].pose).copy()
    T[:2, 3] += [1.5, 0.5]
    a = one.register(one.prepare(frames[0].points), T)
    b = two.register(two.prepare(frames[0].points), T)
    np.testing.assert_array_equal(a.T, b.T)
    assert a.inlier_ratio == b.inlier_ratio


def test_a_scan_prepared_and_registered_on_two_threads_differs_by_rounding_only(shipped, frames):
    """On two threads small_gicp's voxel grid gives the same voxels in another order, and a
    registration differs from one on one thread by rounding only (the threads' shares are summed in
    the order they finish)."""
    _, ver = shipped
    m = ver.matcher

    def rows(cloud):
        p = np.asarray(cloud.points())
        return p[np.lexsort(p.T[::-1])]

    for f in frames[20:60:10]:
        one, two = m.prepare(f.points, 1), m.prepare(f.points, 2)
        np.testing.assert_allclose(rows(one.fine), rows(two.fine), atol=1e-9)
        T = np.asarray(f.pose).copy()
        T[:2, 3] += [0.4, -0.3]
        a, b = m.register(one, T, coarse=False, threads=1), m.register(two, T, coarse=False, threads=2)
        assert np.abs(a.T[:3, 3] - b.T[:3, 3]).max() < 5e-3  # measured: 1.3 mm at most
        assert abs(a.inlier_ratio - b.inlier_ratio) < 0.01 and a.inlier_ratio > 0.9


def test_tracking_on_two_registration_threads_poses_the_sample_as_on_one(shipped, frames):
    """Two small_gicp threads for a tracking step (``registration_threads``) give the scans the modes
    of one, and their poses to about a centimetre (rounding moves where a registration stops, and the
    track carries it: 1.5 cm at most, 2 mm p95 over the sample bag)."""
    runs = []
    for threads in (1, 2):
        loc = _localizer(shipped, tracking=True, registration_threads=threads)
        assert loc.map.threads == threads
        runs.append([loc.feed(f) for f in frames[:80]])
        loc.close()
    one, two = runs
    assert [(r.mode, r.verified) for r in one] == [(r.mode, r.verified) for r in two]
    posed = [(a, b) for a, b in zip(one, two, strict=True) if a.ok]
    assert len(posed) > 70 and sum(a.mode == "tracking" for a, _ in posed) > 60
    moved = np.array([np.abs(a.pose[:2] - b.pose[:2]).max() for a, b in posed])
    assert moved.max() < 0.03 and np.median(moved) < 1e-3
    assert max(abs(a.pose[2] - b.pose[2]) for a, b in posed) < 2e-3


def test_inside_the_map_verified_outside_not(shipped, frames):
    from scenes import wall_scene

    from bevdiffloc_core.geometry import pose2d_of

    _, ver = shipped
    frame = frames[20]
    truth = pose2d_of(np.asarray(frame.pose))
    inside = ver.global_step(ver.matcher.prepare(frame.points), [(truth, "model")])
    assert inside.verified and inside.inlier_ratio > 0.95
    # a scan of another place (random walls, never seen by the training drives) at the same pose
    other = wall_scene(5, walls=40, extent=40, half_length=4, points=400, height=4).astype(np.float32)
    outside = ver.global_step(ver.matcher.prepare(other), [(truth, "model")])
    assert not outside.verified and outside.inlier_ratio < 0.6
    # the real scan where the map has nothing (800 m off the town)
    away = ver.global_step(ver.matcher.prepare(frame.points), [(truth + [800.0, 0.0, 0.0], "model")])
    assert not away.verified


def test_tracking_poses_the_sample_bag_verified(shipped, frames):
    loc = _localizer(shipped, tracking=True)
    rows = [r for r in (loc.feed(f) for f in frames) if r.ok]
    assert len(rows) == 146
    ok = [e_t < 2.0 and e_y < 5.0 for e_t, e_y in map(_err, rows)]
    sr = 100.0 * np.mean(ok)
    assert sr >= TRACKING_SR_MEASURED - 5.0, f"tracking SR {sr:.1f} %"
    assert np.median([_err(r)[0] for r in rows]) < 0.15
    modes = [r.mode for r in rows]
    assert modes.count("tracking") > 100 and modes.count("global") >= 1  # the model ran to start the track
    assert all(r.verified for r in rows if r.mode == "tracking")
    assert all(ok_ for ok_, r in zip(ok, rows, strict=True) if r.verified)  # verified ones are right


def test_global_mode_on_every_5th_tuple(shipped, frames):
    from bevdiffloc_core.localizer import READY

    loc = _localizer(shipped, tracking=False)
    rows = []
    for k, f in enumerate(frames):
        if k % 5:  # into the tuple buffer only
            loc.add(f, shipped[0].code(f.points))
            continue
        out = loc.prepare(f)  # in global mode prepare() runs the model too
        if out.kind == READY:
            assert out.model_estimate is not None and out.neighbours is not None
            rows.append(loc.finish(out))
    rows = [r for r in rows if r.ok]
    assert len(rows) == 29  # scans 5, 10, ..., 145
    ok = np.array([e_t < 2.0 and e_y < 5.0 for e_t, e_y in map(_err, rows)])
    verified = np.array([r.verified for r in rows])
    assert 100.0 * ok.mean() >= GLOBAL_SR_MEASURED - 5.0, f"global SR {100 * ok.mean():.1f} %"
    assert ok[verified].all()  # nothing verified is wrong
    assert all(r.hypotheses is not None and len(r.hypotheses) >= 1 for r in rows)
    assert all(r.model_pose is not None for r in rows)
    unverified = [r for r in rows if not r.verified]
    assert all(np.allclose(r.pose, r.model_pose) for r in unverified)  # the model's pose, marked


def test_tracking_recovers_after_a_kidnap(shipped, frames):
    """The recording jumps 70 scans (about 60 m) ahead without a gap in the stamps."""
    from dataclasses import replace

    before, after = frames[:30], frames[100:]
    stamps = [f.stamp_ns for f in frames]
    spliced = before + [replace(f, stamp_ns=stamps[30 + k], index=30 + k) for k, f in enumerate(after)]
    loc = _localizer(shipped, tracking=True)
    rows = [loc.feed(f) for f in spliced]
    assert rows[29].ok and rows[29].verified and _err(rows[29])[0] < 0.3
    recovered = next(k for k, r in enumerate(rows[30:]) if r.ok and r.verified and _err(r)[0] < 0.3)
    assert recovered <= 6, f"verified again only {recovered} scans after the kidnap"
    assert not any(r.ok and r.verified and _err(r)[0] > 2.0 for r in rows)  # no wrong pose marked verified


def test_a_wrong_track_one_lane_off_is_caught(shipped, frames):
    loc = _localizer(shipped, tracking=True, model_check_period=1.0)
    for f in frames[:20]:
        r = loc.feed(f)
    assert r.verified and r.mode == "tracking"
    T = loc.map.tracker.T.copy()
    T[:3, 3] += 3.5 * (T[:3, :3] @ [0.0, 1.0, 0.0])  # one lane to the left
    loc.map.tracker.T = T
    rows = [loc.feed(f) for f in frames[20:40]]
    caught = next(k for k, r in enumerate(rows) if r.ok and r.verified and _err(r)[0] < 0.3)
    assert caught <= 11, f"the wrong track survived {caught} scans"  # model check period 1 s = 10 scans
    assert not any(r.ok and r.verified and _err(r)[0] > 2.0 for r in rows)


class _GhostTrack:
    """The shipped verifier, with a ghost of the map moved by ``shift`` (a map-frame translation) that
    its tracking step also verifies, with a poor inlier ratio: a track on a wrong place, refined and
    self-consistent, that the map does not refuse. A tracking step that the real map pulls more than
    a metre is answered by the ghost, so the track stays wrong until the model check moves it (a
    fine registration from one lane off may or may not find the real place on its own). The global
    step sees the real map only."""

    def __init__(self, inner, shift) -> None:
        self.inner, self.ghosted = inner, 0
        self.shift = np.eye(4)
        self.shift[:3, 3] = shift

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def track(self, scan, T_pred, *args, **kwargs):
        from dataclasses import replace

        out = self.inner.track(scan, T_pred, *args, **kwargs)
        if out is not None and out.verified and np.linalg.norm(out.T[:3, 3] - T_pred[:3, 3]) < 1.0:
            return out
        ghost = self.inner.track(scan, np.linalg.inv(self.shift) @ T_pred, *args, **kwargs)
        if ghost is None or not ghost.verified:
            return out
        self.ghosted += 1
        return replace(ghost, T=self.shift @ ghost.T, inlier_ratio=0.5)


def _ghost_run(shipped, frames, delay: float, thread: bool) -> list:
    """The sample bag's scans 20-49 with the track moved one lane off onto a ghost of the map."""
    from bevdiffloc_core.localizer import Localizer
    from bevdiffloc_core.params import LocalizerParams

    est, ver = shipped
    loc = Localizer(est, LocalizerParams(threads=1, tracking=True, model_check_period=1.0,
                                         model_check_delay=delay), ver)
    loc.checks.thread = thread
    for f in frames[:20]:
        r = loc.feed(f)
    assert r.verified and r.mode == "tracking"
    T = loc.map.tracker.T
    lane = 3.5 * (T[:3, :3] @ [0.0, 1.0, 0.0])  # one lane to the left
    loc.map.verifier = ghosted = _GhostTrack(ver, lane)
    T[:3, 3] += lane
    rows = [loc.feed(f) for f in frames[20:50]]
    loc.close()
    assert ghosted.ghosted > 0 and rows[0].verified and _err(rows[0])[0] > 3.0  # the wrong track holds
    return rows


@pytest.mark.parametrize("delay", [0.0, 0.3])
def test_the_model_check_moves_a_wrong_verified_track(shipped, frames, delay):
    """A track one lane off, held there by a ghost of the map that its tracking step verifies, is moved
    back by the model check: on the checked scan (model_check_delay 0), or by the first scan 0.3 s after
    it (3 scans at 10 Hz), which reports the global step while the scans before it keep tracking; then
    the track stays right. The later-answered check gives the same poses on its thread or without it."""
    rows = _ghost_run(shipped, frames, delay, thread=True)
    caught = next(k for k, r in enumerate(rows) if r.ok and r.verified and _err(r)[0] < 0.3)
    assert rows[caught].mode == "global"
    # the check is due within the period (1 s = 10 scans) and answered 0.3 s later
    assert caught <= 10 + round(delay * 10), f"the wrong track survived {caught} scans"
    assert all(r.ok and r.verified and _err(r)[0] < 0.3 for r in rows[caught:])
    if delay > 0:
        assert all(r.mode == "tracking" for r in rows[:caught])  # the checked scan was not held up
        inline = _ghost_run(shipped, frames, delay, thread=False)
        np.testing.assert_array_equal(np.array([r.pose for r in rows]), np.array([r.pose for r in inline]))
        assert [r.mode for r in rows] == [r.mode for r in inline]


def test_poses_do_not_read_the_ground_truth(shipped, frames, tmp_path):
    """The same scans in a bag without the ground-truth topic give the same poses."""
    from bevdiffloc_core.bags import BagReader, BagWriter, Frame

    with BagWriter(tmp_path / "nogt", map_info={"map_frame": "map", "map_origin": [0.0, 0.0, 0.0]}) as w:
        for f in frames[:40]:
            w.write(Frame(stamp_ns=f.stamp_ns, points=f.points, pose=None, frame_id=f.frame_id))
    with BagReader(tmp_path / "nogt") as reader:
        assert len(reader.ground_truth_stamps) == 0
        loc = _localizer(shipped)
        blind = [loc.feed(f) for f in reader]
    loc = _localizer(shipped)
    seen = [loc.feed(f) for f in frames[:40]]
    assert [r.kind for r in blind] == [r.kind for r in seen]
    posed = [(a, b) for a, b in zip(blind, seen, strict=True) if a.ok]
    assert len(posed) == 36
    for a, b in posed:
        np.testing.assert_array_equal(a.pose, b.pose)
        assert a.verified == b.verified and a.inlier_ratio == b.inlier_ratio and a.gt is None


def test_turned_neighbours_find_a_heading_no_training_view_had(shipped, frames):
    """A real scan turned by 90 degrees (the vehicle facing a way no training drive faced there): the
    neighbours of the scan's turned images, their yaw turned back, hold its pose. The database's
    augmented entries are exact turns of the training frames, so the plain neighbours may find it too;
    the turned ones must do at least as well."""
    from bevdiffloc_core.estimator import FrameCode
    from bevdiffloc_core.geometry import angle_diff, pose2d_of
    from bevdiffloc_core.localizer import Localizer
    from bevdiffloc_core.params import LocalizerParams

    est, ver = shipped
    Localizer(est, LocalizerParams(threads=1), ver)  # keeps the map's 24 entries per turn in each code

    def near(poses, truth) -> bool:
        return any(np.hypot(*(p[:2] - truth[:2])) < 4.0 and abs(angle_diff(p[2], truth[2])) < math.radians(10)
                   for p in poses)

    found_plain = found_turned = 0
    for frame in frames[::30]:
        c, s = math.cos(-math.pi / 2), math.sin(-math.pi / 2)
        pts = frame.points @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float32).T
        truth = pose2d_of(np.asarray(frame.pose))
        truth[2] += math.pi / 2  # the sensor turned left by 90 degrees sees the world turned right
        bare = FrameCode(est.encode_batch([pts])[0])  # a feature alone: queried and turned here
        plain = est.hypotheses(bare, pts, 24, 0)
        turned = est.hypotheses(bare, pts, 24, 24)
        assert len(plain) == 24 and len(turned) == 96
        np.testing.assert_array_equal(turned[:24], plain)  # the plain neighbours come first
        # the scan's frame code (one query of its 4 turns, 24 kept per turn for the verifier) gives
        # the same hypotheses without a second encoding or query
        code = est.code(pts)
        assert est.query_k == 24 and code.turn_idx.shape == (4, 24)
        queries = []
        query = est.database.query
        def counted(f, k, *a, _log=queries, _q=query, **kw):
            _log.append(k)
            return _q(f, k, *a, **kw)

        est.database.query = counted
        try:
            again = est.hypotheses(code, pts, 24, 24)
        finally:
            est.database.query = query
        assert queries == []
        np.testing.assert_allclose(again, turned, atol=1e-6)
        found_plain += near(plain, truth)
        found_turned += near(turned, truth)
    assert found_turned >= 3 and found_turned >= found_plain, (found_plain, found_turned)


def test_tracker_predicts_with_the_last_motion_scaled_to_the_time_step():
    from bevdiffloc_core.geometry import se3_from_pose2d
    from bevdiffloc_core.mapping.verifier import Tracker

    tr = Tracker(check_period_s=1.0)
    assert tr.predict(0) is None and not tr.active and tr.check_due(0)
    tr.update(se3_from_pose2d(0.0, 0.0, 0.0), 0)
    np.testing.assert_allclose(tr.predict(100_000_000), se3_from_pose2d(0.0, 0.0, 0.0))  # no motion yet
    tr.update(se3_from_pose2d(1.0, 0.0, 0.1), 100_000_000)
    step = se3_from_pose2d(1.0, 0.0, 0.1)
    np.testing.assert_allclose(tr.predict(200_000_000), step @ step, atol=1e-12)
    half = tr.predict(150_000_000)  # half a step: half the translation, half the turn
    np.testing.assert_allclose(half, step @ se3_from_pose2d(0.5, 0.0, 0.05), atol=1e-12)
    tr.checked(100_000_000)
    assert not tr.check_due(900_000_000) and tr.check_due(1_100_000_000)
    tr.reset()
    assert not tr.active


def test_hypotheses_in_order_deduplicated():
    from types import SimpleNamespace

    from bevdiffloc_core.mapping.verifier import VerifierConfig, hypotheses_of

    samples = np.array([[0.0, 0.0, 0.0]] * 6 + [[50.0, 0.0, 1.0]] * 2)
    est = SimpleNamespace(pose=np.zeros(3), samples=samples)
    neighbours = np.array([[0.5, 0.5, 0.05], [100.0, 0.0, 0.0], [0.0, 0.0, math.pi]])
    hyps = hypotheses_of(est, neighbours, VerifierConfig(lateral_offsets=(3.0, -3.0)))
    sources = [s for _, s in hyps]
    assert sources == ["model", "lateral", "lateral", "cluster", "neighbour", "neighbour"]
    np.testing.assert_allclose(hyps[1][0], [0.0, 3.0, 0.0], atol=1e-12)  # left of a pose facing +x
    np.testing.assert_allclose(hyps[3][0], [50.0, 0.0, 1.0])  # the second cluster's centre
    assert [tuple(h) for h, s in hyps if s == "neighbour"] == [(100.0, 0.0, 0.0), (0.0, 0.0, math.pi)]
    assert hypotheses_of(None, None, VerifierConfig()) == []


def test_map_eval_tool_reports_fits_and_plots(tmp_path, capsys):
    import csv

    from tools import map_eval

    out = tmp_path / "eval"
    argv = [str(SAMPLE), "--mode", "tracking", "--fit", "--csv", str(out / "rows.csv"), "--plot", str(out),
            "--no-progress"]
    assert map_eval.main(argv) == 0
    text = capsys.readouterr().out
    assert "| sample_test | 146 |" in text and "| all | 146 |" in text
    assert "fitted registration_covariance_scale" in text
    assert (out / "trajectory_tracking_sample_test.png").stat().st_size > 10_000
    rows = list(csv.DictReader(open(out / "rows.csv")))
    assert len(rows) == 146 and {"verified", "ratio", "mode", "e_x", "gt_x"} <= set(rows[0])
    s = map_eval.summary([{**r, "verified": r["verified"] == "True"} for r in rows])
    assert s["verified"] > 90 and s["wrong_verified"] == 0


def test_map_eval_global_mode_buffers_frames_with_their_database_neighbours(shipped):
    """Between two evaluated tuples the tool only buffers frames; it must keep their whole frame codes
    (the node does), or the denoiser of the next tuple runs unguided by them."""
    from bevdiffloc_core.localizer import Localizer
    from bevdiffloc_core.params import LocalizerParams
    from tools import map_eval

    est, ver = shipped
    loc = Localizer(est, LocalizerParams(threads=1, tracking=False), ver)
    added = []
    add = loc.add
    loc.add = lambda frame, code, *a, **kw: (added.append(code), add(frame, code, *a, **kw))[1]
    rows = map_eval.run_bag(loc, SAMPLE, global_every=50, progress=False)
    assert len(rows) == 2 and len(added) >= 140
    assert all(getattr(c, "codes", None) is not None for c in added)


def test_the_warm_up_beside_the_maps_build_gives_the_poses_of_a_warm_up_before(shipped, frames):
    from bevdiffloc_core.localizer import load_localizer
    from bevdiffloc_core.params import LocalizerParams

    est, _ = shipped
    params = LocalizerParams(threads=1)
    beside = load_localizer(params, est, warmup=True)
    assert beside.warmup_seconds > 0
    before = load_localizer(params, est)
    assert before.warmup_seconds == 0.0
    before.warmup()
    for frame in frames[:8]:
        a, b = beside.feed(frame), before.feed(frame)
        assert a.kind == b.kind
        if a.pose is not None:
            np.testing.assert_array_equal(a.pose, b.pose)
            assert a.verified == b.verified


def test_a_missing_map_is_the_error_told_when_the_warm_up_runs_beside_it(shipped, tmp_path, monkeypatch):
    from bevdiffloc_core import localizer as core
    from bevdiffloc_core.mapping import MapError
    from bevdiffloc_core.params import LocalizerParams

    def broken(*args, **kwargs):
        raise RuntimeError("warm-up failed")

    monkeypatch.setattr(core, "warm_model", broken)
    missing = tmp_path / "nowhere.map.npz"
    with pytest.raises(MapError, match="nowhere.map.npz"):
        core.load_localizer(LocalizerParams(threads=1, map=str(missing)), shipped[0], warmup=True)
    with pytest.raises(RuntimeError, match="warm-up failed"):  # nothing else failed: the warm-up's error
        core.load_localizer(LocalizerParams(threads=1, map="none"), shipped[0], warmup=True)
    # with the map built in its own process, a failed start stops that process
    from bevdiffloc_core.mapping.remote import MapProcess

    stopped = []
    stop = MapProcess.stop
    monkeypatch.setattr(MapProcess, "stop", lambda self, *a, **k: (stopped.append(self), stop(self, *a, **k)))
    with pytest.raises(RuntimeError, match="warm-up failed"):
        core.load_localizer(LocalizerParams(threads=1, map_process=True), shipped[0], warmup=True)
    assert stopped and stopped[0].proc.poll() is not None


def test_novel_keeps_the_candidates_away_from_those_seen_and_from_each_other():
    from bevdiffloc_core.mapping.verifier import VerifierConfig, novel

    cfg = VerifierConfig()  # 2 m, 10 degrees
    seen = [(np.array([0.0, 0.0, 0.0]), "model")]
    cands = [(np.array(p), "heading") for p in ([1.0, 0.0, 0.0], [1.0, 0.0, 0.5], [10.0, 0.0, 0.0],
                                                  [11.0, 0.0, 0.05], [np.nan, 0.0, 0.0], [20.0, 0.0, 0.0])]
    kept = novel(cands, seen, cfg)
    assert [tuple(p) for p, _ in kept] == [(1.0, 0.0, 0.5), (10.0, 0.0, 0.0), (20.0, 0.0, 0.0)]
    assert novel(cands[:1], [], cfg)[0][1] == "heading"


def test_heading_probe_reads_a_global_run_s_misses_and_counts_entries_near_the_truth(tmp_path, capsys):
    import csv

    from tools import heading_probe

    poses = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.1], [0.5, 0.0, 0.5], [9.0, 0.0, 0.0]])
    assert heading_probe.near_counts(poses, np.zeros(3), 3.0) == 2  # 0.5 rad = 29° off, 9 m away
    rows = [{"bag": SAMPLE.name, "index": 60, "e_x": 12.0, "e_y": 0.0, "e_yaw": 0.0},  # a miss
            {"bag": SAMPLE.name, "index": 100, "e_x": 0.1, "e_y": 0.0, "e_yaw": 0.01},  # right, not sampled
            {"bag": SAMPLE.name, "index": 101, "e_x": 0.1, "e_y": 0.0, "e_yaw": 0.01}]  # the 2nd right one
    path = tmp_path / "global.csv"
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    assert heading_probe.main([str(SAMPLE), "--csv", str(path), "--angles", "0,30", "--sample", "2"]) == 0
    table = [line for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {SAMPLE.name} |")]
    assert [line.split(" | ")[1:3] for line in table] == [["60", "missed"], ["101", "right"]]
    for line in table:
        cells = line.strip(" |").split(" | ")
        assert cells[3].endswith(" m") and len(cells) == 8
        assert 0 <= int(cells[6]) <= 4 * 24 and 0 <= int(cells[7]) <= 4 * 24
    # a scan of the test drive as it is finds its place among its neighbours
    assert int(table[1].strip(" |").split(" | ")[6]) > 0
    # not map_eval's rows, or no file: the file and the fix named, exit 2
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    for bad in (tmp_path / "other.csv", tmp_path / "missing.csv"):
        assert heading_probe.main([str(SAMPLE), "--csv", str(bad)]) == 2
        err = capsys.readouterr().err
        assert str(bad) in err and "tools.map_eval" in err


def test_a_sensor_turned_30_degrees_is_placed_by_the_heading_round(shipped, frames):
    """Every cloud of the sample bag turned by -30° about z (the view of a sensor yawed by +30°, a
    heading the training drives never had there): global steps on their own find the place only
    through the heading round (the database asked with the scan turned back), at the turned pose."""
    from bevdiffloc_core.localizer import READY
    from bevdiffloc_core.train.augment import rotate_scan

    turned = []
    for f in frames[:60]:
        points, pose = rotate_scan(f.points, f.pose, math.radians(-30.0))
        turned.append(dataclasses.replace(f, points=points, pose=pose))

    def run(retry: float) -> list:
        loc = _localizer(shipped, tracking=False, heading_retry_deg=retry)
        out = []
        for k, f in enumerate(turned):
            if k % 20 != 19:
                if loc.check(f) is None:
                    loc.add(f, loc.encode_batch([f.points])[0])
                continue
            o = loc.prepare(f)
            assert o.kind == READY
            out.append(loc.finish(o))
        return out

    with_round, without = run(30.0), run(0.0)
    assert len(with_round) == 3
    for r in with_round:
        e_t, e_y = _err(r)
        assert r.verified and r.source == "heading" and e_t < 0.3 and e_y < 0.5
    assert sum(r.verified for r in without) == 0  # none of the first round's hypotheses fits
