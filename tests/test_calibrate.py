"""bevdiffloc_core.mapping.calibrate: the threshold rule, the covariance-scale fit, the exact
leave-one-out map, ``auto_min_hits``, a calibrated ``build_map`` (deterministic, stored with the map)
and how the localizer's parameters take the map's calibration."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scenes import line_bags

from bevdiffloc_core.mapping import PointMap
from bevdiffloc_core.mapping.build import _Accumulator, auto_min_hits, build_map, voxel_keys
from bevdiffloc_core.mapping.calibrate import (
    CHI2_1D_95,
    CHI2_2D_95,
    HeldScan,
    _left_out,
    fit_scale,
    threshold_of,
)
from bevdiffloc_core.mapping.loader import calibrated, verifier_config
from bevdiffloc_core.params import LocalizerParams, ParamError

# ---------------------------------------------------------------------------------------- threshold_of


def test_threshold_is_worst_wrong_plus_margin_when_the_gap_is_small():
    right = np.linspace(0.93, 0.99, 50)  # p5 0.933
    wrong = np.array([0.5, 0.7, 0.9])
    # the midpoint (0.9 + 0.933) / 2 = 0.9165 is below the worst wrong ratio plus the margin
    assert threshold_of(right, wrong, 0.05) == pytest.approx(0.95)
    assert threshold_of(right, wrong, 0.02) == pytest.approx(0.92)


def test_threshold_is_the_midpoint_when_that_is_higher():
    right = np.linspace(0.9, 1.0, 101)
    wrong = np.array([0.1, 0.3, 0.4])
    p5 = float(np.percentile(right, 5))
    assert p5 == pytest.approx(0.905)
    assert threshold_of(right, wrong, 0.05) == pytest.approx(0.5 * (0.4 + p5))
    # without right ratios only the margin is left
    assert threshold_of(np.zeros(0), wrong, 0.05) == pytest.approx(0.45)


def test_threshold_without_wrong_candidates_is_0_9_and_never_above_0_99():
    assert threshold_of(np.array([0.6, 0.99, 1.0]), np.zeros(0), 0.05) == 0.9
    assert threshold_of(np.zeros(0), np.zeros(0), 0.05) == 0.9
    assert threshold_of(np.full(20, 1.0), np.array([0.97]), 0.05) == pytest.approx(0.99)
    assert threshold_of(np.full(20, 1.0), np.array([1.0]), 0.0) == pytest.approx(0.99)


# ------------------------------------------------------------------------------------------- fit_scale


def _random_covariances(rng, n: int) -> np.ndarray:
    """n random 2 x 2 covariances, axes 0.02-0.2 m, random orientation."""
    a = rng.uniform(0, math.pi, n)
    R = np.stack([np.stack([np.cos(a), -np.sin(a)], 1), np.stack([np.sin(a), np.cos(a)], 1)], 1)
    D = np.zeros((n, 2, 2))
    D[:, 0, 0], D[:, 1, 1] = rng.uniform(0.02, 0.2, n) ** 2, rng.uniform(0.02, 0.2, n) ** 2
    return R @ D @ R.transpose(0, 2, 1)


@pytest.mark.parametrize("true_scale", [0.25, 4.0, 50.0])
def test_fit_scale_puts_95_percent_of_gaussian_errors_inside(true_scale):
    rng = np.random.default_rng(7)
    n = 4000
    C = _random_covariances(rng, n)
    err = np.einsum("nij,nj->ni", np.linalg.cholesky(true_scale * C), rng.normal(size=(n, 2)))
    Cinv = np.linalg.inv(C)

    def d2_of(s: float) -> np.ndarray:
        return np.einsum("ni,nij,nj->n", err, Cinv / s, err)

    s = fit_scale(d2_of, CHI2_2D_95)
    assert s == pytest.approx(true_scale, rel=0.2)
    assert np.mean(d2_of(s) <= CHI2_2D_95) == pytest.approx(0.95, abs=0.005)
    # the smallest such scale: a little less and more than 5 % lie outside
    assert np.mean(d2_of(0.97 * s) <= CHI2_2D_95) < 0.95


def test_fit_scale_in_one_dimension_and_at_the_lower_bound():
    rng = np.random.default_rng(8)
    var = rng.uniform(1e-6, 1e-4, 3000)
    err = rng.normal(size=3000) * np.sqrt(4.0 * var)
    s = fit_scale(lambda k: err ** 2 / (k * var), CHI2_1D_95)
    assert s == pytest.approx(4.0, rel=0.2)
    # errors of zero fit inside at any scale: the search's lower bound
    assert fit_scale(lambda k: np.zeros(10) / k, CHI2_1D_95) == pytest.approx(1e-3)


# ------------------------------------------------------------------------------------------ _left_out


def _tiny_scans(n: int = 5) -> list[np.ndarray]:
    """n small clouds (map frame) overlapping in a 2 m cube: voxels hit by one to n scans."""
    rng = np.random.default_rng(11)
    return [rng.uniform([0.0, 0.0, 0.0], [2.0 + 0.4 * k, 2.0, 1.2], (60, 3)) for k in range(n)]


def _map_of(scans: list[np.ndarray], voxel: float, min_hits: int) -> np.ndarray:
    acc = _Accumulator()
    for pts in scans:
        acc.add_scan(voxel_keys(pts, voxel), pts)
    acc.merge()
    _, sums, counts, hits = acc.parts[0]
    keep = hits >= min_hits
    return sums[keep] / counts[keep, None]


def _sorted(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort(points.T[::-1])]


@pytest.mark.parametrize("min_hits", [1, 2])
def test_left_out_gives_exactly_the_map_accumulated_without_the_scan(min_hits):
    voxel = 0.4
    scans = _tiny_scans()
    acc = _Accumulator()
    contributions = [acc.add_scan(voxel_keys(p, voxel), p) for p in scans]
    acc.merge()
    keys, sums, counts, hits = acc.parts[0]
    assert hits.max() >= 3 and (hits == 1).any()  # a mix of shared voxels and voxels of one scan
    full = _map_of(scans, voxel, min_hits)
    for i, pts in enumerate(scans):
        held = HeldScan(pts.astype(np.float32), np.eye(4), i, *contributions[i])
        got = _left_out(keys, sums, counts, hits, held, min_hits, np.zeros(2), 1e6)
        want = _map_of(scans[:i] + scans[i + 1:], voxel, min_hits)
        assert len(got) == len(want)
        np.testing.assert_allclose(_sorted(got), _sorted(want), rtol=0, atol=1e-9)
        assert len(got) != len(full) or not np.allclose(_sorted(got), _sorted(full))  # it did take it out


# -------------------------------------------------------------------------------------- auto_min_hits


def test_auto_min_hits_from_the_scan_spacing():
    assert auto_min_hits(np.full(20, 0.76)) == 3
    assert auto_min_hits(np.full(20, 1.5)) == 2
    assert auto_min_hits(np.full(20, 3.5)) == 1
    assert auto_min_hits(np.array([0.5, 3.5, 3.5])) == 1  # the median step decides
    assert auto_min_hits(np.zeros(0)) == 3  # a single scan


# ------------------------------------------------------------------------------- calibrated build_map


@pytest.fixture(scope="module")
def sim_bags(tmp_path_factory):
    return line_bags(tmp_path_factory.mktemp("calib"), sequences=2, frames=16)


@pytest.fixture(scope="module")
def sim_map(sim_bags):
    return build_map(sim_bags, voxel=0.4, calibrate=8, seed=0, progress=False)


def _without_seconds(cal: dict) -> dict:
    return {k: v for k, v in cal.items() if k != "seconds"}


def test_build_map_calibrates_the_map_on_its_training_scans(sim_map):
    info = sim_map.info
    assert info["min_hits"] == 3 and info["min_hits_chosen"] == "auto"  # 0.7 m steps
    cal = info["calibration"]
    assert cal["scans"] == 8 and cal["seed"] == 0
    r, w = cal["right"], cal["wrong"]
    assert r["n"] >= 8 and w["n"] >= 8
    assert 0 < cal["verify_ratio"] < 1
    # the simulated scans separate right from wrong poses cleanly; the threshold lies between them
    assert w["max"] < cal["verify_ratio"] < r["p5"]
    assert cal["verify_ratio"] == pytest.approx(threshold_of(np.array([r["p5"]] * 20), np.array([w["max"]]),
                                                             cal["margin"]), abs=1e-4)
    assert cal["right_verified"] == 1.0 and cal["right_lost"] == 0
    scale = cal["registration_covariance_scale"]
    assert len(scale) == 2 and all(s > 0 for s in scale)
    assert cal["errors"]["n"] >= 10 and cal["errors"]["median_m"] < 0.05


def test_calibration_chooses_the_tracking_cloud_by_the_tracking_covariance_it_gives(sim_map):
    from bevdiffloc_core.mapping.calibrate import THINNING_TOLERANCE
    from bevdiffloc_core.mapping.matcher import TRACKING_POINTS, tracking_points_of

    cal = sim_map.info["calibration"]
    semi = cal["tracking_semi_major_m"]
    assert set(semi) == {str(TRACKING_POINTS), "0"} and all(v > 0 for v in semi.values())
    thin = semi[str(TRACKING_POINTS)] <= THINNING_TOLERANCE * semi["0"]
    assert cal["tracking_points"] == (TRACKING_POINTS if thin else 0)
    assert tracking_points_of(sim_map) == cal["tracking_points"]


def test_a_maps_tracking_points_without_a_choice():
    from bevdiffloc_core.mapping.matcher import TRACKING_POINTS, tracking_points_of

    assert tracking_points_of(_map(None)) == TRACKING_POINTS  # no calibration: the town's choice
    assert tracking_points_of(_map({"verify_ratio": 0.8})) == 0  # calibrated on every voxel before
    assert tracking_points_of(_map({"verify_ratio": 0.8, "tracking_points": 1500})) == 1500


def test_calibration_is_deterministic_for_a_seed(sim_bags, sim_map):
    again = build_map(sim_bags, voxel=0.4, calibrate=8, seed=0, progress=False)
    assert _without_seconds(again.info["calibration"]) == _without_seconds(sim_map.info["calibration"])
    np.testing.assert_array_equal(again.points, sim_map.points)


def test_build_map_without_calibration_has_none(sim_bags):
    m = build_map(sim_bags, voxel=0.4, progress=False)
    assert "calibration" not in m.info
    assert calibrated(LocalizerParams(), m) == (0.9, [44.0, 3.1])


def test_calibration_survives_save_and_load(sim_map, tmp_path):
    back = PointMap.load(sim_map.save(tmp_path / "sim"))
    assert back.info["calibration"] == sim_map.info["calibration"]
    assert calibrated(LocalizerParams(), back) == calibrated(LocalizerParams(), sim_map)
    assert calibrated(LocalizerParams(), back)[0] == sim_map.info["calibration"]["verify_ratio"]


# ----------------------------------------------------------------------------- loader and parameters


def _map(calibration: dict | None) -> PointMap:
    rng = np.random.default_rng(0)
    info = {"map_origin": [0.0, 0.0, 0.0]}
    if calibration is not None:
        info["calibration"] = calibration
    return PointMap(points=rng.uniform(-20, 20, (500, 3)), voxel=0.4, info=info)


CAL = {"verify_ratio": 0.83, "registration_covariance_scale": [12.0, 40.0]}


def test_zero_parameters_take_the_maps_calibration():
    m = _map(CAL)
    assert calibrated(LocalizerParams(), m) == (0.83, [12.0, 40.0])
    cfg = verifier_config(LocalizerParams(), point_map=m)
    assert cfg.accept_ratio == 0.83 and (cfg.cov_scale_xy, cfg.cov_scale_yaw) == (12.0, 40.0)
    assert cfg.early_accept_ratio == max(LocalizerParams().early_accept_ratio, 0.83)


def test_explicit_parameters_win_per_component():
    m = _map(CAL)
    assert calibrated(LocalizerParams(verify_ratio=0.8), m) == (0.8, [12.0, 40.0])
    assert calibrated(LocalizerParams(registration_covariance_scale=[5.0, 0.0]), m) == (0.83, [5.0, 40.0])
    assert calibrated(LocalizerParams(registration_covariance_scale=[0.0, 2.0]), m) == (0.83, [12.0, 2.0])
    assert calibrated(LocalizerParams(verify_ratio=0.7, registration_covariance_scale=[1.0, 2.0]), m) == (
        0.7, [1.0, 2.0])
    cfg = verifier_config(LocalizerParams(verify_ratio=0.97), point_map=m)
    assert cfg.accept_ratio == 0.97 and cfg.early_accept_ratio >= 0.97


def test_uncalibrated_maps_use_0_9_and_30_3_3():
    assert calibrated(LocalizerParams(), _map(None)) == (0.9, [44.0, 3.1])
    assert calibrated(LocalizerParams(), None) == (0.9, [44.0, 3.1])
    cfg = verifier_config(LocalizerParams())
    assert cfg.accept_ratio == 0.9 and (cfg.cov_scale_xy, cfg.cov_scale_yaw) == (44.0, 3.1)
    # a calibration that fitted no covariance scale (too few right registrations) keeps the defaults
    assert calibrated(LocalizerParams(), _map({"verify_ratio": 0.8})) == (0.8, [44.0, 3.1])
    assert calibrated(LocalizerParams(registration_covariance_scale=[0.0, 9.0]), _map(None)) == (
        0.9, [44.0, 9.0])


def test_zero_is_a_valid_parameter_and_negatives_are_not():
    LocalizerParams(verify_ratio=0.0).validate()
    LocalizerParams(registration_covariance_scale=[0.0, 0.0]).validate()
    LocalizerParams(registration_covariance_scale=[0.0, 3.3]).validate()
    LocalizerParams().validate()
    with pytest.raises(ParamError, match="verify_ratio"):
        LocalizerParams(verify_ratio=-0.1).validate()
    with pytest.raises(ParamError, match="registration_covariance_scale"):
        LocalizerParams(registration_covariance_scale=[-1.0, 1.0]).validate()
    with pytest.raises(ParamError, match="registration_covariance_scale"):
        LocalizerParams(registration_covariance_scale=[1.0, float("nan")]).validate()
