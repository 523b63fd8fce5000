"""Timed poses with lookup at any stamp (the ground truth of a bag, a TUM file, a TF chain)."""

from __future__ import annotations

import numpy as np

from bevdiffloc_core.geometry import interpolate_poses, matrix_to_quat, quat_to_matrix, se3

__all__ = ["Trajectory"]


class Trajectory:
    """Timed poses with lookup at any stamp: exact, else interpolated, else None.

    stamps_ns (M,) int nanoseconds, strictly increasing; positions (M, 3) metres; quats (M, 4)
    xyzw. ``at(t)`` returns the pose with stamp t, else the interpolation (linear position, slerp
    rotation, ``geometry.interpolate_poses``) between the two bracketing poses when they are at most
    ``max_gap_ns`` apart (None: any gap), else None (outside the range or across a gap). A stamp at
    most ``end_tolerance_ns`` (default 1 ms) before the first or after the last pose gets that pose:
    trajectory files written with float seconds (``%.9f`` of a float64, microsecond precision) put
    the last pose a few hundred nanoseconds before the scan it belongs to.
    """

    #: stamps this close outside the range take the end pose (1 ms: 2 cm at 20 m/s)
    END_TOLERANCE_NS = 1_000_000

    def __init__(self, stamps_ns, positions, quats, max_gap_ns: int | None = None,
                 end_tolerance_ns: int | None = None) -> None:
        self.stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        self.positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        self.quats = np.asarray(quats, dtype=np.float64).reshape(-1, 4)
        if not len(self.stamps) == len(self.positions) == len(self.quats):
            raise ValueError(f"Trajectory: {len(self.stamps)} stamps, {len(self.positions)} positions and "
                             f"{len(self.quats)} quaternions; they must match")
        if np.any(np.diff(self.stamps) <= 0):
            raise ValueError("Trajectory: stamps must be strictly increasing")
        self.max_gap_ns = max_gap_ns
        self.end_tolerance_ns = self.END_TOLERANCE_NS if end_tolerance_ns is None else int(end_tolerance_ns)

    @classmethod
    def from_matrices(cls, stamps_ns, T, max_gap_ns: int | None = None) -> Trajectory:
        """From (M, 4, 4) poses."""
        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        return cls(stamps_ns, T[:, :3, 3], matrix_to_quat(T[:, :3, :3]), max_gap_ns)

    def __len__(self) -> int:
        return len(self.stamps)

    def at(self, stamp_ns: int) -> np.ndarray | None:
        """(4, 4) pose at ``stamp_ns`` or None (see the class docstring)."""
        st = self.stamps
        if len(st) == 0:
            return None
        i = int(np.searchsorted(st, stamp_ns))
        if i < len(st) and st[i] == stamp_ns:
            return se3(quat_to_matrix(self.quats[i]), self.positions[i])
        if i == 0 or i == len(st):
            j = 0 if i == 0 else len(st) - 1
            if abs(int(st[j]) - int(stamp_ns)) <= self.end_tolerance_ns:
                return se3(quat_to_matrix(self.quats[j]), self.positions[j])
            return None
        if self.max_gap_ns is not None and st[i] - st[i - 1] > self.max_gap_ns:
            return None
        # Relative to the left stamp so float64 keeps nanosecond precision.
        src = np.array([0.0, float(st[i] - st[i - 1])])
        return interpolate_poses(src, self.positions[i - 1:i + 1], self.quats[i - 1:i + 1],
                                 [float(stamp_ns - st[i - 1])])[0]
