"""Rigid-body helpers: angles on the circle, quaternions, SE(3), interpolation, NED -> ENU."""

from __future__ import annotations

import numpy as np
import pytest

from bevdiffloc_core.geometry import (
    FRD_TO_FLU,
    NED_TO_ENU,
    angle_diff,
    circular_mean,
    euler_to_matrix,
    interpolate_poses,
    inv_se3,
    matrix_to_quat,
    ned_pose_to_enu,
    pose2d_of,
    quat_to_matrix,
    se3,
    se3_from_pose2d,
    wrap_angle,
    yaw_of,
)

PI = np.pi


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def test_wrap_angle_range_is_minus_pi_exclusive_to_pi_inclusive():
    a = np.array([0.0, PI, -PI, 3 * PI, -3 * PI, 1.5 * PI, -1.5 * PI, 2 * PI, 7.0, -7.0])
    expected = np.array([0.0, PI, PI, PI, PI, -0.5 * PI, 0.5 * PI, 0.0, 7.0 - 2 * PI, -7.0 + 2 * PI])
    np.testing.assert_allclose(wrap_angle(a), expected, atol=1e-12)
    w = wrap_angle(np.linspace(-20, 20, 1001))
    assert np.all(w > -PI) and np.all(w <= PI)
    assert float(wrap_angle(0.25)) == 0.25


def test_angle_diff_on_the_circle():
    assert angle_diff(np.deg2rad(179.0), np.deg2rad(-179.0)) == pytest.approx(np.deg2rad(-2.0))
    assert angle_diff(np.deg2rad(-179.0), np.deg2rad(179.0)) == pytest.approx(np.deg2rad(2.0))
    assert angle_diff(0.3, 0.1) == pytest.approx(0.2)
    np.testing.assert_allclose(angle_diff([0.0, 6.0], [2 * PI, -0.2831853]), [0.0, 0.0], atol=1e-6)


def test_circular_mean():
    assert abs(circular_mean(np.deg2rad([179.0, -179.0]))) == pytest.approx(PI)
    assert circular_mean(np.deg2rad([350.0, 10.0, 20.0])) == pytest.approx(np.deg2rad(20 / 3), abs=1e-3)
    assert circular_mean([0.0, PI / 2], weights=[3.0, 1.0]) == pytest.approx(np.arctan2(1, 3))
    np.testing.assert_allclose(circular_mean(np.array([[0.1, 0.3], [-3.0, 3.0]]), axis=1),
                               [0.2, PI], atol=1e-3)


def test_euler_to_matrix_is_rz_ry_rx():
    roll, pitch, yaw = 0.1, -0.4, 2.5
    np.testing.assert_allclose(euler_to_matrix(roll, pitch, yaw), _rz(yaw) @ _ry(pitch) @ _rx(roll),
                               atol=1e-12)
    assert yaw_of(euler_to_matrix(0.0, 0.0, 2.5)) == pytest.approx(2.5)


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quat_to_matrix(q)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    back = matrix_to_quat(R)
    assert np.all(back[:, 3] >= 0)
    np.testing.assert_allclose(back, np.where(q[:, 3:4] < 0, -q, q), atol=1e-10)
    np.testing.assert_allclose(quat_to_matrix(-q), R, atol=1e-12)
    # yaw of 90 deg about z: (0, 0, sin 45, cos 45)
    np.testing.assert_allclose(quat_to_matrix([0, 0, np.sqrt(0.5), np.sqrt(0.5)]), _rz(PI / 2), atol=1e-12)


def test_se3_and_inverse():
    rng = np.random.default_rng(1)
    R = quat_to_matrix(rng.normal(size=(5, 4)))
    t = rng.normal(size=(5, 3))
    T = se3(R, t)
    assert T.shape == (5, 4, 4)
    np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (5, 1)))
    np.testing.assert_allclose(T @ inv_se3(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    p = np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose((T[0] @ np.append(p, 1))[:3], R[0] @ p + t[0])
    np.testing.assert_allclose((inv_se3(T[0]) @ T[0] @ np.append(p, 1))[:3], p, atol=1e-12)


def test_pose2d_round_trip():
    x, y, yaw = np.array([1.0, -3.0]), np.array([2.0, 4.0]), np.array([0.5, -3.0])
    T = se3_from_pose2d(x, y, yaw, z=1.5)
    assert T.shape == (2, 4, 4) and np.all(T[:, 2, 3] == 1.5)
    np.testing.assert_allclose(pose2d_of(T), np.stack([x, y, yaw], axis=1), atol=1e-12)
    np.testing.assert_allclose(T[0, :3, :3], _rz(0.5), atol=1e-12)


def test_interpolate_poses():
    stamps = np.array([0.0, 10.0, 20.0])
    pos = np.array([[0.0, 0, 0], [10.0, 0, 0], [10.0, 20.0, 2.0]])
    yaws = [0.0, PI / 2, PI / 2]
    quats = matrix_to_quat(np.stack([_rz(a) for a in yaws]))
    T = interpolate_poses(stamps, pos, quats, [0.0, 5.0, 10.0, 15.0, 20.0])
    np.testing.assert_allclose(T[:, :3, 3], [[0, 0, 0], [5, 0, 0], [10, 0, 0], [10, 10, 1], [10, 20, 2]],
                               atol=1e-12)
    np.testing.assert_allclose(yaw_of(T), [0.0, PI / 4, PI / 2, PI / 2, PI / 2], atol=1e-12)
    # slerp goes the short way across +-pi
    q2 = matrix_to_quat(np.stack([_rz(np.deg2rad(170.0)), _rz(np.deg2rad(-170.0))]))
    mid = interpolate_poses([0.0, 1.0], np.zeros((2, 3)), q2, [0.5])
    assert abs(yaw_of(mid[0])) == pytest.approx(PI)


def test_interpolate_poses_rejects_bad_input():
    q = np.tile([0, 0, 0, 1.0], (2, 1))
    with pytest.raises(ValueError, match="outside"):
        interpolate_poses([0.0, 1.0], np.zeros((2, 3)), q, [1.5])
    with pytest.raises(ValueError, match="strictly increasing"):
        interpolate_poses([1.0, 1.0], np.zeros((2, 3)), q, [1.0])
    with pytest.raises(ValueError, match="at least two"):
        interpolate_poses([1.0], np.zeros((1, 3)), q[:1], [1.0])


def test_ned_heading_north_is_enu_yaw_plus_90():
    T_ned = se3(np.eye(3), [10.0, 5.0, -2.0])  # north 10, east 5, 2 m up; nose north
    T_enu = ned_pose_to_enu(T_ned)
    np.testing.assert_allclose(T_enu[:3, 3], [5.0, 10.0, 2.0])
    assert yaw_of(T_enu) == pytest.approx(PI / 2)
    np.testing.assert_allclose(T_enu[:3, 2], [0, 0, 1.0], atol=1e-12)  # body z up
    east = ned_pose_to_enu(se3(_rz(PI / 2), [0, 0, 0]))  # NED yaw 90 deg = heading east
    assert yaw_of(east) == pytest.approx(0.0, abs=1e-12)


def test_ned_to_enu_maps_points_consistently():
    rng = np.random.default_rng(2)
    for roll, pitch, yaw in rng.uniform(-1, 1, (5, 3)) * [0.3, 0.3, PI]:
        T_ned = se3(euler_to_matrix(roll, pitch, yaw), rng.normal(size=3) * 10)
        T_enu = ned_pose_to_enu(T_ned)
        p_frd = rng.normal(size=3)
        world_ned = T_ned[:3, :3] @ p_frd + T_ned[:3, 3]
        np.testing.assert_allclose(T_enu[:3, :3] @ (FRD_TO_FLU @ p_frd) + T_enu[:3, 3],
                                   NED_TO_ENU @ world_ned, atol=1e-12)
        assert np.linalg.det(T_enu[:3, :3]) == pytest.approx(1.0)
        assert angle_diff(yaw_of(T_enu), PI / 2 - yaw) == pytest.approx(0.0, abs=1e-9)
    batched = ned_pose_to_enu(np.stack([se3(np.eye(3), [1, 2, 3])] * 3))
    assert batched.shape == (3, 4, 4)
