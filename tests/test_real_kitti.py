"""The map verification on real scans: KITTI odometry sequence 00 (``../shared/real/kitti00_a``, an
HDL-64E, 228 key frames about 1.75 m apart with GNSS/INS poses; see its README).

Protocol of that data: the map is built (and calibrated, each calibration scan left out of the map)
from the EVEN key frames only; the ODD key frames are the test scans, never part of the map, and
never used to fit anything. A test scan started 3 m sideways and 3 degrees off registers back to its
INS pose and is verified at the map's calibrated threshold; placed in the wrong street (a training
pose 50 m or more away) it is not verified.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

REAL = Path(__file__).resolve().parents[2] / "shared" / "real"
SCANS = REAL / "kitti00_a" / "scans.npz"
if not SCANS.is_file():
    pytest.skip("../shared/real (real KITTI scans, not in the repository: licence) is absent",
                allow_module_level=True)

#: odd key frames checked one by one, at about a quarter, a half and three quarters of the drive
TEST_KEYFRAMES = (57, 115, 171)
#: share of every other odd key frame registered back from 3 m / 3 degrees and verified
#: (measured when the test was written: 49 of 57, 86 %; the misses lie in two stretches, key frames
#: 9-13 and 137-157, where the coarse stage stops metres short)
MIN_SHARE = 0.75


class Kitti:
    """The key frames of kitti00_a: points (sensor frame, metres) and INS poses (4 x 4)."""

    def __init__(self, path: Path) -> None:
        from bevdiffloc_core.geometry import quat_to_matrix, se3

        with np.load(path) as z:
            self.xyz_cm, self.offsets, self.keyframe = z["xyz_cm"], z["offsets"], z["keyframe"]
            pq = z["pose_xyz_quat"]
        self.T = np.stack([se3(quat_to_matrix(q[3:]), q[:3]) for q in pq])

    def points(self, i: int) -> np.ndarray:
        return self.xyz_cm[self.offsets[i]:self.offsets[i + 1]].astype(np.float32) / 100.0

    def index(self, keyframe: int) -> int:
        return int(np.flatnonzero(self.keyframe == keyframe)[0])

    @property
    def even(self) -> np.ndarray:
        return np.flatnonzero(self.keyframe % 2 == 0)

    @property
    def odd(self) -> np.ndarray:
        return np.flatnonzero(self.keyframe % 2 == 1)


@pytest.fixture(scope="module")
def kitti() -> Kitti:
    return Kitti(SCANS)


@pytest.fixture(scope="module")
def kitti_map(kitti, tmp_path_factory):
    """The map of the even key frames (a bag written to a temporary folder), calibrated on 20 of them."""
    from bevdiffloc_core.bags import BagWriter, Frame
    from bevdiffloc_core.mapping.build import build_map

    bag = tmp_path_factory.mktemp("kitti") / "kitti00_even"
    with BagWriter(bag, map_info={"map_frame": "map", "dataset": "kitti00"}) as w:
        for k, i in enumerate(kitti.even):
            w.write(Frame(stamp_ns=10**9 + k * 10**8, points=kitti.points(i), pose=kitti.T[i],
                          frame_id="velodyne"))
    return build_map([bag], voxel=0.4, calibrate=20, seed=0, progress=False)


@pytest.fixture(scope="module")
def verifier(kitti_map):
    from bevdiffloc_core.mapping.loader import verifier_config
    from bevdiffloc_core.mapping.matcher import MapMatcher
    from bevdiffloc_core.mapping.verifier import MapVerifier
    from bevdiffloc_core.params import LocalizerParams

    return MapVerifier(MapMatcher(kitti_map), verifier_config(LocalizerParams(), point_map=kitti_map))


def _error(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    from bevdiffloc_core.geometry import pose2d_of, wrap_angle

    p, g = pose2d_of(T), pose2d_of(truth)
    return float(np.hypot(*(p[:2] - g[:2]))), abs(math.degrees(float(wrap_angle(p[2] - g[2]))))


def _register_from(verifier, scan, pose: np.ndarray):
    """Global-step registration (coarse + fine) from a planar start pose."""
    return verifier.matcher.register(scan, verifier.initial_T(pose), coarse=True)


def _sideways(T: np.ndarray, metres: float, degrees: float) -> np.ndarray:
    from bevdiffloc_core.geometry import pose2d_of

    x, y, yaw = pose2d_of(T)
    return np.array([x - math.sin(yaw) * metres, y + math.cos(yaw) * metres, yaw + math.radians(degrees)])


def test_the_map_is_built_and_calibrated_from_the_even_key_frames(kitti, kitti_map, verifier):
    info = kitti_map.info
    assert info["scans"] == len(kitti.even) == 114
    # key frames 3.4 m apart hit a far wall's voxels once or twice: every voxel stays
    assert info["scan_step"] == pytest.approx(3.4, abs=0.2) and info["min_hits"] == 1
    cal = info["calibration"]
    assert cal["scans"] == 19  # every 6th of the 114 training scans
    assert 0.5 < cal["verify_ratio"] < 0.95
    assert cal["wrong"]["max"] < cal["verify_ratio"] < cal["right"]["p50"]
    assert cal["right_verified"] >= 0.8
    assert verifier.config.accept_ratio == cal["verify_ratio"]
    scale = [verifier.config.cov_scale_xy, verifier.config.cov_scale_yaw]
    assert scale == cal["registration_covariance_scale"]
    # the map holds the training poses only: no test scan's pose is in it
    d = np.hypot(*(kitti_map.poses[:, None, :2] - kitti.T[kitti.odd][None, :, :2, 3]).transpose(2, 0, 1))
    assert d.min() > 1.0


@pytest.mark.parametrize("keyframe", TEST_KEYFRAMES)
def test_a_test_scan_3m_and_3deg_off_registers_back_and_is_verified(kitti, verifier, keyframe):
    i = kitti.index(keyframe)
    assert keyframe % 2 == 1
    truth = kitti.T[i]
    scan = verifier.matcher.prepare(kitti.points(i))
    reg = _register_from(verifier, scan, _sideways(truth, 3.0, 3.0))
    e_t, e_y = _error(reg.T, truth)
    assert e_t < 0.3 and e_y < 1.0, (e_t, e_y)
    assert reg.inlier_ratio >= verifier.config.accept_ratio, reg.inlier_ratio


@pytest.mark.parametrize("keyframe", TEST_KEYFRAMES)
def test_a_test_scan_in_the_wrong_street_is_not_verified(kitti, kitti_map, verifier, keyframe):
    from bevdiffloc_core.geometry import pose2d_of

    i = kitti.index(keyframe)
    truth = kitti.T[i]
    scan = verifier.matcher.prepare(kitti.points(i))
    poses = kitti_map.poses.astype(np.float64)
    d = np.hypot(*(poses[:, :2] - truth[:2, 3]).T)
    far = np.flatnonzero(d >= 50.0)
    # the nearest training pose 50 m or more away (the same road further on), one in the middle, the farthest
    picks = [far[np.argmin(d[far])], far[len(far) // 2], far[np.argmax(d[far])]]
    for k in picks:
        start = poses[k, [0, 1, 5]]  # x, y and yaw of that training pose
        reg = _register_from(verifier, scan, start)
        assert _error(reg.T, truth)[0] > 2.0  # it stayed in the wrong street
        assert reg.inlier_ratio < verifier.config.accept_ratio, (k, reg.inlier_ratio, pose2d_of(reg.T))


def test_most_test_scans_come_back_and_no_wrong_pose_is_verified(kitti, verifier):
    ok, wrong_verified = [], []
    for i in kitti.odd[::2]:
        truth = kitti.T[i]
        reg = _register_from(verifier, verifier.matcher.prepare(kitti.points(i)), _sideways(truth, 3.0, 3.0))
        e_t, e_y = _error(reg.T, truth)
        verified = reg.inlier_ratio >= verifier.config.accept_ratio
        ok.append(verified and e_t < 0.3 and e_y < 1.0)
        if verified and (e_t > 2.0 or e_y > 5.0):
            wrong_verified.append((int(kitti.keyframe[i]), e_t, e_y, reg.inlier_ratio))
    assert len(ok) == 57
    assert np.mean(ok) >= MIN_SHARE, f"{sum(ok)} of {len(ok)} registered back and verified"
    assert not wrong_verified  # the SR criterion: a verified pose is within 2 m and 5 degrees


def test_a_track_that_lags_in_a_sharp_turn_is_recovered_by_the_turn_search(kitti, kitti_map, verifier):
    """Key frame 75 lies in a turn of 18 degrees between test scans: a constant-rate prediction lags
    by about 12 degrees there, outside the fine stage's basin. The turn search finds it again; without
    it the track is lost."""
    from dataclasses import replace

    from bevdiffloc_core.mapping.verifier import MapVerifier

    i = kitti.index(75)
    scan = verifier.matcher.prepare(kitti.points(i))
    a = math.radians(12.0)
    turn = np.eye(4)
    turn[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    predicted = kitti.T[i] @ turn
    found = verifier.track(scan, predicted)
    e_t, e_y = _error(found.T, kitti.T[i])
    assert found.verified and e_t < 0.3 and e_y < 1.0, (e_t, e_y, found.inlier_ratio)
    assert found.tried >= 2
    plain = MapVerifier(verifier.matcher, replace(verifier.config, track_search=0)).track(scan, predicted)
    assert not plain.verified and plain.tried == 1
