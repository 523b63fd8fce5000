"""bevdiffloc_core.localizer: the one scan -> pose path (checks, tuple buffer, reasons, base frame,
covariance).

A fake estimator (a scan's feature is its mean point; the "pose" is the newest feature's mean) makes
every step checkable exactly and fast; the node and batch tests run the same object with real models.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from clouds import DT, PROBLEM, T0, bad_clouds, cloud
from fakes import FakeModel

from bevdiffloc_core.bags import Frame
from bevdiffloc_core.estimator import PoseEstimate
from bevdiffloc_core.localizer import (
    BUFFERING,
    POSE,
    REASONS,
    REJECTED,
    Localizer,
    covariance6,
    sensor_to_base,
    yaw_quaternion,
)
from bevdiffloc_core.params import LocalizerParams
from bevdiffloc_core.pointcloud import make_pointcloud2
from bevdiffloc_core.tuples import RESET_BACKWARDS


def process(loc: Localizer, msg, index: int = 0):
    """What the node does with one message: decode + prepare, then finish."""
    return loc.finish(loc.prepare_cloud(msg, index))


def test_covariance6_layout_and_positive_definite():
    c3 = np.array([[0.5, 0.1, 0.02], [0.1, 0.4, -0.01], [0.02, -0.01, 0.03]])
    c6 = covariance6(c3, unknown_variance=1e6)
    idx = [0, 1, 5]
    np.testing.assert_allclose(c6[np.ix_(idx, idx)], c3)
    assert c6[2, 2] == c6[3, 3] == c6[4, 4] == 1e6
    assert c6[0, 2] == c6[2, 5] == 0.0
    assert np.all(np.linalg.eigvalsh(c6) > 0)


def test_sensor_to_base_pose_and_first_order_covariance():
    from bevdiffloc_core.geometry import euler_to_matrix, inv_se3, se3

    T_base_sensor = se3(euler_to_matrix(0.0, 0.0, 0.5), [1.2, -0.3, 1.8])
    T_sensor_base = inv_se3(T_base_sensor)
    x, y, yaw = 10.0, -4.0, 2.0
    cov = np.diag([0.2, 0.1, 0.01])
    pose, cov_b = sensor_to_base(x, y, yaw, cov, T_sensor_base)
    # Sensor pose = base pose composed with the mounting: going back reproduces (x, y, yaw).
    from bevdiffloc_core.geometry import pose2d_of, se3_from_pose2d

    back = pose2d_of(se3_from_pose2d(*pose) @ T_base_sensor)
    np.testing.assert_allclose(back, [x, y, yaw], atol=1e-9)
    # Covariance: compare with a numerical Jacobian.
    eps = 1e-6
    J = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        J[:, k] = (sensor_to_base(*(np.array([x, y, yaw]) + d), cov, T_sensor_base)[0] - pose) / eps
    np.testing.assert_allclose(cov_b, J @ cov @ J.T, atol=1e-6)


class FakeEstimator(FakeModel):
    """Encodes a scan to its mean point; 'localises' to the newest feature's mean (x, y), yaw 0.1."""

    def __init__(self, confidence=1.0, bounds=(-100.0, -100.0, 100.0, 100.0), nan=False):
        self.encoded = 0
        self.calls = []
        self.confidence, self.nan = confidence, nan
        self.map_info = {"bounds": list(bounds)}

    def features(self, clouds):
        self.encoded += len(clouds)
        return torch.stack([torch.as_tensor(p.mean(0), dtype=torch.float32) for p in clouds])

    def poses(self, features, num_samples, steps, seed):
        return [self.localize(f, num_samples, steps, seed) for f in features]

    def localize(self, features, num_samples=8, steps=10, seed=None):
        self.calls.append((tuple(features.shape), num_samples, steps, seed))
        x, y = (float(v) for v in features[-1, :2])
        if self.nan:
            x = math.nan
        return PoseEstimate(x=x, y=y, yaw=0.1, covariance=np.diag([0.04, 0.09, 0.01]),
                            confidence=self.confidence, samples=np.zeros((num_samples, 3)),
                            in_bounds=self.in_bounds(x, y))


def test_localizer_buffers_until_tuple_then_poses_each_scan_encoded_once():
    fake = FakeEstimator()
    proc = Localizer(fake, LocalizerParams(seed=3))
    kinds = [process(proc, cloud(i, T0 + i * DT)).kind for i in range(8)]
    assert kinds == [BUFFERING] * 4 + [POSE] * 4
    assert fake.encoded == 8  # once per scan, never again for later tuples
    assert fake.calls[0] == ((3, 3), 8, 2, 3)
    out = process(proc, cloud(8, T0 + 8 * DT))
    assert out.stamp_ns == T0 + 8 * DT and out.flags == ()
    assert out.pose[2] == pytest.approx(0.1)
    assert out.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(out.covariance) > 0)


def test_localizer_rejects_each_bad_cloud_without_touching_the_buffer():
    fake = FakeEstimator()
    proc = Localizer(fake, LocalizerParams())
    for i in range(3):
        process(proc, cloud(i, T0 + i * DT))
    for name, msg in bad_clouds(T0 + 3 * DT).items():
        if isinstance(msg, bytes):
            continue  # raw bytes are the node's business (deserialisation)
        out = process(proc, msg)
        assert out.kind == REJECTED and out.reason == PROBLEM[name], (name, out)
        assert out.detail
    few = make_pointcloud2(np.ones((10, 3), np.float32), stamp_ns=T0 + 3 * DT)
    assert process(proc, few).reason == "too_few_points"
    assert fake.encoded == 3 and len(proc.tuples.buffer) == 3
    assert process(proc, cloud(3, T0 + 3 * DT)).kind == BUFFERING
    assert process(proc, cloud(4, T0 + 4 * DT)).kind == POSE


def test_localizer_resets_on_stamps_going_back_and_on_gaps():
    proc = Localizer(FakeEstimator(), LocalizerParams())
    for i in range(6):
        process(proc, cloud(i, T0 + i * DT))
    back = process(proc, cloud(9, T0 + 2 * DT))
    assert back.kind == BUFFERING and back.buffer_event == RESET_BACKWARDS
    kinds = [process(proc, cloud(i, T0 + i * DT)).kind for i in range(3, 7)]
    assert kinds == [BUFFERING, BUFFERING, BUFFERING, POSE]
    gap = process(proc, cloud(1, T0 + 20 * DT))
    assert gap.buffer_event == "reset_gap" and gap.kind == BUFFERING


def test_localizer_substitutes_a_skipped_scan_only_with_fallback():
    stamps = [0, 1, 2, 3, 4, 5, 7, 8]  # scan 6 skipped by the node
    with_fb = Localizer(FakeEstimator(), LocalizerParams())
    exact = Localizer(FakeEstimator(), LocalizerParams(tuple_fallback_tolerance=0.0))
    outs = {name: [process(p, cloud(i, T0 + i * DT)) for i in stamps] for name, p in
            (("fb", with_fb), ("exact", exact))}
    assert [o.kind for o in outs["exact"]] == [BUFFERING] * 4 + [POSE, POSE, POSE, BUFFERING]
    assert [o.kind for o in outs["fb"]] == [BUFFERING] * 4 + [POSE] * 4
    assert [o.exact_tuple for o in outs["fb"][4:]] == [True, True, True, False]


def test_localizer_flags_low_confidence_and_out_of_bounds_and_never_returns_nan():
    low = Localizer(FakeEstimator(confidence=0.25), LocalizerParams(flag_covariance_scale=50.0))
    far = Localizer(FakeEstimator(bounds=(100.0, 100.0, 200.0, 200.0)), LocalizerParams())
    nan = Localizer(FakeEstimator(nan=True), LocalizerParams())
    outs = {}
    for name, proc in (("low", low), ("far", far), ("nan", nan)):
        for i in range(5):
            outs[name] = process(proc, cloud(i, T0 + i * DT))
    assert outs["low"].flags == ("low_confidence",)
    assert outs["low"].covariance[0, 0] == pytest.approx(0.04 * 50.0)
    assert outs["far"].flags == ("out_of_bounds",)
    assert outs["nan"].kind == REJECTED and outs["nan"].reason == "non_finite_pose"


def test_localizer_publishes_base_link_pose_through_the_extrinsic():
    params = LocalizerParams(base_to_sensor=[1.0, 0.0, 1.5, 0.0, 0.0, 0.0])
    proc = Localizer(FakeEstimator(), params)
    for i in range(5):
        out = process(proc, cloud(i, T0 + i * DT))
    est = out.estimate
    # The sensor sits 1 m ahead of base_link: base_link is 1 m behind the sensor along its yaw.
    assert out.pose[0] == pytest.approx(est.x - math.cos(0.1))
    assert out.pose[1] == pytest.approx(est.y - math.sin(0.1))


def frame(i: int, n: int = 300, stamp_ns: int | None = None, pose=None, error=None) -> Frame:
    rng = np.random.default_rng(i)
    pts = (rng.normal(size=(n, 3)) + [i, -i, 0.0]).astype(np.float32)
    return Frame(T0 + i * DT if stamp_ns is None else stamp_ns, pts, pose, "velodyne", None, i, error)


def test_every_reason_comes_from_the_one_vocabulary():
    loc = Localizer(FakeEstimator(), LocalizerParams(min_points=50, tuple_fallback_tolerance=0.0))
    outs = [loc.feed(frame(i)) for i in range(4)]
    outs.append(loc.feed(frame(4, error="cannot decode PointCloud2: bad field")))
    outs.append(loc.feed(frame(5, n=10)))
    outs += [loc.feed(frame(i)) for i in range(6, 9)]
    reasons = [o.reason for o in outs]
    assert reasons[:4] == ["no_tuple_yet"] * 4 and reasons[4:6] == ["bad_cloud", "too_few_points"]
    # 6 wants 2, 4 (rejected), 6; 7 wants 3, 5 (rejected), 7; 8 wants 4 (rejected), 6, 8
    assert reasons[6:] == ["tuple_frame_invalid"] * 3
    assert outs[6].detail == "scan 4: bad_cloud" and outs[8].detail == "scan 4: bad_cloud"
    assert outs[6].kind == BUFFERING and outs[4].kind == REJECTED
    assert set(reasons) <= set(REASONS)
    nine = loc.feed(frame(9))  # wants 5 (rejected), 7, 9
    assert nine.reason == "tuple_frame_invalid" and nine.detail == "scan 5: too_few_points"
    assert loc.feed(frame(10)).ok and loc.feed(frame(11)).ok  # (6, 8, 10), (7, 9, 11)


def test_frame_spacing_picks_by_index_whatever_the_stamps():
    est = FakeEstimator()
    loc = Localizer(est, LocalizerParams(tuple_spacing_frames=3))
    stamps = [T0 + round(i * DT * (1.0 + 0.3 * (i % 2))) for i in range(8)]  # jittery stamps
    outs = [loc.feed(frame(i, stamp_ns=stamps[i])) for i in range(8)]
    assert [o.kind for o in outs] == [BUFFERING] * 6 + [POSE] * 2
    assert outs[6].tuple == (0, 3, 6) and outs[7].tuple == (1, 4, 7)
    by_stamp = Localizer(FakeEstimator(), LocalizerParams())
    assert by_stamp.feed(frame(0)).tuple is None
    assert [by_stamp.feed(frame(i)).tuple for i in range(1, 6)][-2:] == [(0, 2, 4), (1, 3, 5)]


def test_base_frame_ground_truth_and_pose_agree_in_one_frame():
    mount = [0.8, -0.2, 1.7, 0.0, 0.0, 0.3]
    loc = Localizer(FakeEstimator(), LocalizerParams(base_to_sensor=mount))
    from bevdiffloc_core.geometry import euler_to_matrix, pose2d_of, se3, se3_from_pose2d

    T_base_sensor = se3(euler_to_matrix(*mount[3:]), mount[:3])
    T_map_base = se3_from_pose2d(4.0, 5.0, 1.0)
    out = loc.feed(frame(0, pose=T_map_base @ T_base_sensor))
    np.testing.assert_allclose(out.gt, pose2d_of(T_map_base), atol=1e-9)


def test_estimator_value_error_is_a_rejection_with_its_message():
    class Raising(FakeEstimator):
        def localize(self, features, num_samples=8, steps=10, seed=None):
            raise ValueError("all pose samples are non-finite")

    loc = Localizer(Raising(), LocalizerParams())
    outs = [loc.feed(frame(i)) for i in range(5)]
    assert outs[-1].kind == REJECTED and outs[-1].reason == "estimator_error"
    assert "non-finite" in outs[-1].detail


def test_yaw_quaternion_is_a_unit_rotation_about_z():
    for yaw in (-3.0, -0.5, 0.0, 1.2, math.pi):
        q = np.array(yaw_quaternion(yaw))
        assert np.linalg.norm(q) == pytest.approx(1.0) and q[0] == q[1] == 0.0
        assert 2 * math.atan2(q[2], q[3]) == pytest.approx(yaw)


def test_model_covariance_parameters_reach_the_estimator_and_are_validated():
    model = FakeEstimator()
    loc = Localizer(model, LocalizerParams(model_covariance_scale=[50.0, 20.0],
                                           model_covariance_floor=[1.8, 0.01]))
    assert model.covariance_model == (50.0, 20.0, 1.8, 0.01)
    loc.set_params(LocalizerParams(model_covariance_floor=[2.5, 0.02]))
    assert model.covariance_model == (*LocalizerParams().model_covariance_scale, 2.5, 0.02)  # the default
    for bad in ([1.0], [1.0, 0.0], [float("inf"), 1.0]):
        with pytest.raises(ValueError, match="model_covariance_floor"):
            LocalizerParams(model_covariance_floor=bad).validate()
