"""Trajectory.at at the ends of the range: a stamp within ``end_tolerance_ns`` (1 ms) outside it takes the
end pose, so a TUM file written with float seconds still gives a pose for its first and last scan."""

from __future__ import annotations

import numpy as np
import pytest

from bevdiffloc_core.bags.trajectory import Trajectory

S = 1_000_000_000


def _line(end_tolerance_ns: int | None = None) -> Trajectory:
    """Three poses 1 s apart along x (0, 1, 2 m), turning 0.1 rad a second."""
    yaw = np.array([0.0, 0.1, 0.2])
    quats = np.column_stack([np.zeros(3), np.zeros(3), np.sin(yaw / 2), np.cos(yaw / 2)])
    pos = np.column_stack([[0.0, 1.0, 2.0], np.zeros(3), np.zeros(3)])
    return Trajectory([S, 2 * S, 3 * S], pos, quats, end_tolerance_ns=end_tolerance_ns)


def _x(T) -> float:
    return float(T[0, 3])


def test_a_stamp_just_after_the_last_pose_gets_the_last_pose():
    traj = _line()
    last = traj.at(3 * S)
    T = traj.at(3 * S + 500)
    assert T is not None
    np.testing.assert_array_equal(T, last)
    assert _x(T) == pytest.approx(2.0)
    assert traj.at(3 * S + 1_000_000) is not None  # the tolerance itself is inside
    assert traj.at(3 * S + 2_000_000) is None
    assert traj.at(3 * S + 1_000_001) is None


def test_a_stamp_just_before_the_first_pose_gets_the_first_pose():
    traj = _line()
    T = traj.at(S - 500)
    assert T is not None
    np.testing.assert_array_equal(T, traj.at(S))
    assert _x(T) == pytest.approx(0.0)
    assert traj.at(S - 2_000_000) is None
    assert traj.at(0) is None


def test_inside_the_range_it_still_interpolates():
    traj = _line()
    assert _x(traj.at(S + S // 2)) == pytest.approx(0.5)
    assert _x(traj.at(3 * S - 500)) == pytest.approx(2.0 - 500e-9)
    yaw = np.arctan2(traj.at(2 * S + S // 4)[1, 0], traj.at(2 * S + S // 4)[0, 0])
    assert yaw == pytest.approx(0.125)


def test_zero_tolerance_is_strict():
    traj = _line(end_tolerance_ns=0)
    assert traj.end_tolerance_ns == 0
    assert traj.at(3 * S + 500) is None and traj.at(S - 500) is None
    assert traj.at(3 * S) is not None and traj.at(S) is not None  # exact stamps still match
    wide = _line(end_tolerance_ns=5_000_000)
    assert wide.at(3 * S + 2_000_000) is not None and wide.at(3 * S + 6_000_000) is None
    assert _line().end_tolerance_ns == Trajectory.END_TOLERANCE_NS == 1_000_000


def test_a_tum_file_of_float_seconds_gives_a_pose_for_every_scan(tmp_path):
    """Stamps of a 10 Hz stream on 2011-10-03 written as "%.9f" of float seconds (np.savetxt, as many
    tools do): a float64 holds them to about 100 ns, so the file's first pose lies after its scan
    and the last one before it."""
    from bevdiffloc_core.datasets.robot import read_tum

    t0 = 1317646800 * S
    stamps = [t0 + k * 100_000_000 for k in range(4, 12)]  # the last one an exact multiple of 0.1 s
    xs = 0.2 * np.arange(len(stamps))
    rows = [[ns / 1e9, x, 1.0, 0.5, 0.0, 0.0, 0.0, 1.0] for ns, x in zip(stamps, xs, strict=True)]
    path = tmp_path / "poses.tum"
    np.savetxt(path, np.array(rows), fmt="%.9f")
    traj = read_tum(path)
    assert len(traj) == len(stamps)
    # what the test is about: the file's ends miss the scans' stamps by a few tens of nanoseconds
    assert traj.stamps[0] > stamps[0] and traj.stamps[-1] < stamps[-1]
    assert traj.stamps[-1] > stamps[-1] - 1000 and traj.stamps[0] < stamps[0] + 1000
    for ns, x in zip(stamps, xs, strict=True):
        T = traj.at(ns)
        assert T is not None, ns
        assert T[0, 3] == pytest.approx(x, abs=1e-5) and T[1, 3] == pytest.approx(1.0)
    strict = Trajectory(traj.stamps, traj.positions, traj.quats, end_tolerance_ns=0)
    assert strict.at(stamps[0]) is None and strict.at(stamps[-1]) is None
