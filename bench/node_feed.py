"""What bench_node feeds the localizer node: a random-init checkpoint, the clouds (a bag's, synthetic
or an npz's), their CDR messages, and the :class:`Feeder` that publishes them on /points and records
the poses and /diagnostics that come back.

A helper of ``bench/bench_node.py`` (imported with bench/ on the path, as when the script runs).
"""

from __future__ import annotations

import os
import struct
import time
from pathlib import Path

import numpy as np

from bevdiffloc_ros.procs import ros_env

NS = 1_000_000_000


def random_checkpoint(preset: str, out: Path) -> Path:
    """A random-init checkpoint of ``preset`` (seed 0) in ``out``: for timing only."""
    import torch

    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.model.network import BEVDiffLoc
    from bevdiffloc_core.model.posecode import PoseCodec
    from bevdiffloc_core.model.presets import get_preset

    torch.manual_seed(0)
    return save_checkpoint(out / f"random_{preset}.pt", BEVDiffLoc(get_preset(preset)),
                           pose_stats=PoseCodec([0.0, 0.0], [100.0, 100.0]),
                           map_info={"frame_id": "map", "bounds": [-1e4, -1e4, 1e4, 1e4]})



def bag_clouds(bag: Path, count: int) -> list[np.ndarray]:
    """``count`` clouds of the bag, looped (synthetic 30k-point clouds where there is no bag)."""
    if bag.exists():
        from bevdiffloc_core.bags import BagReader

        with BagReader(bag) as reader:
            pts = [f.points for f in reader]
        return [pts[i % len(pts)] for i in range(count)]
    rng = np.random.default_rng(0)
    return [(rng.normal(size=(30000, 3)) * [20, 20, 2]).astype(np.float32) for _ in range(count)]



def npz_clouds(path: Path) -> tuple[list[np.ndarray], str]:
    """The scans of an npz (``xyz`` (N, 3) metres, ``offsets``), x y z float32, and a one-line summary."""
    with np.load(path) as d:
        xyz, offsets = np.asarray(d["xyz"], dtype=np.float32), np.asarray(d["offsets"], dtype=np.int64)
        ids = d["keyframe"] if "keyframe" in d.files else np.arange(len(offsets) - 1)
    clouds = [np.ascontiguousarray(xyz[a:b]) for a, b in zip(offsets[:-1], offsets[1:], strict=True)]
    ids = np.asarray(ids)
    sizes = [len(c) for c in clouds]
    return clouds, (f"{len(clouds)} clouds from {path} (key frames {ids.min()}-{ids.max()}), "
                    f"{np.mean(sizes):,.0f} points avg ({min(sizes):,}-{max(sizes):,})")



def xyz_cdr(points: np.ndarray) -> bytes:
    """CDR of a PointCloud2 with fields x, y, z float32 only (point_step 12), frame ``velodyne``, stamp 0."""
    from bevdiffloc_core.pointcloud import POINTCLOUD2_MSGTYPE, TYPESTORE, pointcloud_to_cdr

    t = TYPESTORE.types
    field_type = t["sensor_msgs/msg/PointField"]
    pts = np.ascontiguousarray(points, dtype="<f4")
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                      frame_id="velodyne")
    fields = [field_type(name=n, offset=4 * k, datatype=field_type.FLOAT32, count=1)
              for k, n in enumerate("xyz")]
    msg = t[POINTCLOUD2_MSGTYPE](header=header, height=1, width=len(pts), fields=fields, is_bigendian=False,
                                 point_step=12, row_step=12 * len(pts), data=pts.view(np.uint8).reshape(-1),
                                 is_dense=bool(np.isfinite(pts).all()))
    data = pointcloud_to_cdr(msg)
    if data[:2] != b"\x00\x01":  # CDR little endian: header.stamp (int32 sec, uint32 nanosec) at bytes 4-11
        raise RuntimeError(f"unexpected CDR encapsulation {data[:4]!r}")
    return data



def stamped(template: bytes, stamp_ns: int) -> bytes:
    """The CDR message ``template`` with its header stamp set to ``stamp_ns``."""
    buf = bytearray(template)
    struct.pack_into("<iI", buf, 4, *divmod(int(stamp_ns), NS))
    return bytes(buf)



class Feeder:
    """Publishes CDR clouds on /points and records poses on /pose (own rclpy context)."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from sensor_msgs.msg import PointCloud2

        os.environ.update(ros_env(domain))
        self.ctx = Context()
        # not this script's argv: rcl would read its --param NAME:=VALUE as remap rules (and warn)
        rclpy.init(args=["bench_feeder"], context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("bench_feeder", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.pub = self.node.create_publisher(PointCloud2, "/points", qos_profile_sensor_data)
        self.received: dict[int, float] = {}
        self.diag: dict[str, str] = {}
        self.node.create_subscription(PoseWithCovarianceStamped, "/pose", self._on_pose,
                                      QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, QoSProfile(depth=10))

    def _on_pose(self, msg) -> None:
        self.received[msg.header.stamp.sec * NS + msg.header.stamp.nanosec] = time.perf_counter()

    def _on_diag(self, msg) -> None:
        for s in msg.status:
            if "localizer" in s.name:
                self.diag = {kv.key: kv.value for kv in s.values}

    def spin_until(self, pred, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.005)
        return True

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)

