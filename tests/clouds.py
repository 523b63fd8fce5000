"""PointCloud2 test messages shared by the localizer tests (not a test module): good clouds and one
bad message per problem the localizer must survive, with the reason it must give."""

from __future__ import annotations

import numpy as np

from bevdiffloc_core.pointcloud import TYPESTORE, make_pointcloud2

T0 = 1_700_000_000 * 10**9
DT = 100_000_000  # 10 Hz


def cloud(seed: int, stamp_ns: int, n: int = 4000):
    rng = np.random.default_rng(seed)
    ang = rng.uniform(-np.pi, np.pi, n)
    rad = rng.uniform(2.0, 45.0, n)
    pts = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-1.0, 3.0, n)], 1).astype(np.float32)
    return make_pointcloud2(pts, stamp_ns=stamp_ns)


def custom_cloud(stamp_ns: int, fields: list[tuple[str, int]], point_step: int, n: int, data: bytes):
    t = TYPESTORE.types
    PF = t["sensor_msgs/msg/PointField"]
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
        frame_id="velodyne")
    pfields = [PF(name=k, offset=o, datatype=7, count=1) for k, o in fields]
    return t["sensor_msgs/msg/PointCloud2"](
        header=header, height=1, width=n, fields=pfields,
        is_bigendian=False, point_step=point_step, row_step=point_step * n,
        data=np.frombuffer(data, np.uint8).copy(), is_dense=False)


def bad_clouds(stamp_ns: int) -> dict[str, object]:
    """One bad message per problem the node must survive: name -> (rosbags message or raw bytes)."""
    rng = np.random.default_rng(7)
    xyz_only = [("x", 0), ("y", 4), ("z", 8)]
    return {
        "empty_cloud": make_pointcloud2(np.zeros((0, 3), np.float32), stamp_ns=stamp_ns),
        "all_non_finite": make_pointcloud2(np.full((500, 3), np.nan, np.float32), stamp_ns=stamp_ns),
        "missing_xyz": custom_cloud(stamp_ns, [("x", 0), ("y", 4), ("intensity", 8)], 12, 500,
                                     rng.normal(size=1500).astype(np.float32).tobytes()),
        "wrong_point_step": custom_cloud(stamp_ns, [*xyz_only, ("intensity", 12)], 12, 500,
                                          rng.normal(size=1500).astype(np.float32).tobytes()),
        "truncated_data": custom_cloud(stamp_ns, xyz_only, 12, 5000, rng.bytes(12 * 100)),
        "too_many_points": make_pointcloud2(rng.normal(size=(2_000_000, 3)).astype(np.float32),
                                            stamp_ns=stamp_ns),
        "random_bytes": rng.bytes(5000),
    }


PROBLEM = {"empty_cloud": "empty_cloud", "all_non_finite": "all_non_finite", "missing_xyz": "bad_cloud",
           "wrong_point_step": "bad_cloud", "truncated_data": "bad_cloud",
           "too_many_points": "too_many_points", "random_bytes": "bad_cloud"}
