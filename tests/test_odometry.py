"""``odometry``: T_odom_base at a stamp between odometry messages, held a little past the newest, never
further; and the map -> odom transform whose chain gives the verified pose back."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevdiffloc_core.geometry import pose2d_of, se3_from_pose2d
from bevdiffloc_core.odometry import OdometryBuffer, interpolate_se3, map_to_odom

MS = 1_000_000


def test_interpolates_between_the_two_messages_around_the_stamp():
    buf = OdometryBuffer(max_extrapolation_s=0.05)
    for k in range(5):  # 50 Hz, x = 1 m/s, yaw = 0.5 rad/s
        buf.add(1000 * MS + 20 * MS * k, se3_from_pose2d(0.02 * k, 0.0, 0.01 * k))
    T = buf.at(1000 * MS + 27 * MS)  # 7 ms past the second message
    np.testing.assert_allclose(pose2d_of(T), [0.027, 0.0, 0.0135], atol=1e-12)
    np.testing.assert_allclose(buf.at(1000 * MS + 40 * MS), se3_from_pose2d(0.04, 0.0, 0.02), atol=1e-12)


def test_held_at_most_max_extrapolation_past_the_newest_and_none_before_the_oldest():
    buf = OdometryBuffer(max_extrapolation_s=0.05)
    assert buf.at(0) is None  # no odometry yet
    buf.add(1000 * MS, se3_from_pose2d(1.0, 2.0, 0.3))
    buf.add(1020 * MS, se3_from_pose2d(1.2, 2.0, 0.3))
    np.testing.assert_allclose(buf.at(1070 * MS), se3_from_pose2d(1.2, 2.0, 0.3))  # held, not extrapolated
    assert buf.at(1071 * MS) is None  # the odometry has not caught up: wait for it
    assert buf.at(999 * MS) is None
    buf.add(500 * MS, np.eye(4))  # a stamp going back: a new stream
    assert len(buf) == 1 and buf.newest_ns == 500 * MS


def test_slerp_keeps_a_rotation_and_map_to_odom_chains_back():
    a = se3_from_pose2d(0.0, 0.0, 3.0)
    b = se3_from_pose2d(1.0, 0.0, -3.0)  # across +-pi: the short way round
    mid = interpolate_se3(a, b, 0.5)
    np.testing.assert_allclose(mid[:3, :3] @ mid[:3, :3].T, np.eye(3), atol=1e-12)
    assert abs(abs(pose2d_of(mid)[2]) - math.pi) < 1e-9
    T_map_base, T_odom_base = se3_from_pose2d(10.0, -4.0, 1.1), se3_from_pose2d(9.5, -3.0, 0.9)
    np.testing.assert_allclose(map_to_odom(T_map_base, T_odom_base) @ T_odom_base, T_map_base, atol=1e-12)
    with pytest.raises(np.linalg.LinAlgError):
        map_to_odom(T_map_base, np.zeros((4, 4)))
