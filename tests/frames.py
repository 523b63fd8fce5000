"""Frames, bags and a deterministic model for the batch scheduler's and bag_to_poses' tests.

``ArithmeticEstimator``: feature of a cloud = (mean x, mean y, n points), pose of a tuple = a fixed
function of its features, so the scheduling can be checked exactly; ``make_frames`` / ``write_bag``:
small streams with chosen broken scans.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from fakes import FakeModel

from bevdiffloc_core import writers
from bevdiffloc_core.bags import BagWriter, Frame
from bevdiffloc_core.batch import BatchOptions, localize_frames
from bevdiffloc_core.estimator import PoseEstimate
from bevdiffloc_core.geometry import se3_from_pose2d
from bevdiffloc_core.localizer import Localizer, Result
from bevdiffloc_core.params import LocalizerParams


class ArithmeticEstimator(FakeModel):
    """Feature of a cloud = (mean x, mean y, n points); pose of a tuple = a fixed function of its features.

    Records the batch sizes of every call, so the tests can check that batching happened.
    """

    def __init__(self) -> None:
        self.encode_sizes: list[int] = []
        self.localize_sizes: list[int] = []

    def features(self, clouds):
        return self.encode_batch(clouds)

    def poses(self, features, num_samples, steps, seed):
        return self.localize_batch(features, num_samples, steps, seed)

    def encode_batch(self, clouds):
        self.encode_sizes.append(len(clouds))
        rows = [[c[:, 0].mean(), c[:, 1].mean(), float(len(c))] for c in clouds]
        return torch.tensor(rows, dtype=torch.float64)

    @staticmethod
    def pose_of(feats: torch.Tensor) -> tuple[float, float, float]:
        """(x, y, yaw) from (T, 3) features: newest mean xy, yaw from oldest-to-newest n points."""
        f = feats.double()
        return float(f[-1, 0]), float(f[-1, 1]), math.atan2(float(f[0, 2] - f[-1, 2]), 100.0)

    def localize_batch(self, features, num_samples=8, steps=10, seed=None):
        self.localize_sizes.append(len(features))
        out = []
        for f in features:
            x, y, yaw = self.pose_of(f)
            cov = np.diag([0.1, 0.2, 0.01]) + 0.01
            out.append(PoseEstimate(x, y, yaw, cov, 0.75, np.zeros((num_samples, 3)), True))
        return out


def run(est, frames, options: BatchOptions | None = None, **params) -> list[Result]:
    """``localize_frames`` with a Localizer of ``params`` (exact tuples unless a fallback is asked for)."""
    params.setdefault("tuple_fallback_tolerance", 0.0)
    return list(localize_frames(Localizer(est, LocalizerParams(**params)), frames, options))


def cloud(n: int, centre: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)) + [centre, -centre, 0.0]).astype(np.float32)


def make_frames(n: int, *, broken: dict[int, str] | None = None, with_gt: bool = True) -> list[Frame]:
    """n frames 0.1 s apart; ``broken``: index -> 'decode' | 'empty' | 'few'."""
    broken = broken or {}
    frames = []
    for i in range(n):
        pts = cloud(200 + 7 * i, 0.5 * i, i)
        err = None
        kind = broken.get(i)
        if kind == "decode":
            pts, err = np.zeros((0, 3), np.float32), "cannot decode PointCloud2 on '/points': bad field"
        elif kind == "empty":
            pts = np.zeros((0, 3), np.float32)
        elif kind == "few":
            pts = pts[:10]
        pose = se3_from_pose2d(2.0 * i, 1.0, 0.1 * i) if with_gt else None
        frames.append(Frame(1_000_000_000 + i * 100_000_000 + 7, pts, pose, "velodyne", None, i, err))
    return frames


def write_bag(path: Path, frames: list[Frame], map_info: dict | None = None, storage: str = "mcap") -> Path:
    info = {"map_frame": "map", "dataset": "synth", "sequence": path.name} if map_info is None else map_info
    with BagWriter(path, map_info=info, storage=storage) as w:
        for f in frames:
            w.write(f)
    return path


def read_tum_like_evo(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """evo's ``file_interface.read_tum_trajectory_file``: space-separated, '#' comments, 8 columns."""
    rows = [line.split(" ") for line in path.read_text().splitlines() if line and not line.startswith("#")]
    mat = np.array(rows, dtype=float)
    if mat.ndim != 2 or mat.shape[1] != 8:
        raise ValueError("TUM trajectory files must have 8 entries per row")
    return mat[:, 0], mat[:, 1:4], np.roll(mat[:, 4:], 1, axis=1)  # evo keeps quaternions as wxyz


def check_pose_bag(path: Path, posed, map_info: dict | None = None) -> None:
    """The pose bag as rosbags and the mcap library read it equals the posed results."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([path], default_typestore=ts) as reader:
        conns = [c for c in reader.connections if c.topic == "/pose"]
        assert [c.msgtype for c in conns] == ["geometry_msgs/msg/PoseWithCovarianceStamped"]
        msgs = [(t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages(connections=conns)]
    if map_info is not None:
        meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        custom = meta["custom_data"]
        assert {k: json.loads(v) if v[:1] in "[{" else v for k, v in custom.items()} == {
                f"bevdiffloc.{k}": v for k, v in map_info.items()
            }
    assert len(msgs) == len(posed)
    for (t, m), r in zip(msgs, posed, strict=True):
        assert t == r.stamp_ns == m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        assert m.header.frame_id == "map"
        assert (m.pose.pose.position.x, m.pose.pose.position.y) == pytest.approx(tuple(r.pose[:2]))
        q = m.pose.pose.orientation
        assert 2 * math.atan2(q.z, q.w) == pytest.approx(r.pose[2], abs=1e-9)
        cov = np.asarray(m.pose.covariance).reshape(6, 6)
        np.testing.assert_allclose(cov, r.covariance, rtol=1e-12)
        np.testing.assert_array_equal(cov[2:5], np.eye(6)[2:5] * LocalizerParams().unknown_variance)
        np.testing.assert_array_equal(cov, cov.T)
    mcaps = sorted(path.glob("*.mcap"))
    assert len(mcaps) == 1
    with open(mcaps[0], "rb") as fh:
        seen = [(ch.topic, sc.name, sc.encoding, ch.message_encoding, msg.log_time, msg.data)
                for sc, ch, msg in make_reader(fh).iter_messages()]
    assert [s[4] for s in seen] == [r.stamp_ns for r in posed]
    assert {s[:4] for s in seen} == {("/pose", writers.POSE_COV_STAMPED, "ros2msg", "cdr")}
    m = ts.deserialize_cdr(seen[-1][5], "geometry_msgs/msg/PoseWithCovarianceStamped")
    assert m.pose.pose.position.x == pytest.approx(posed[-1].pose[0])


def tiny_checkpoint_at(path: Path) -> Path:
    """A random-init tiny model (about 1 M parameters, 64 x 64 BEV) saved as a real checkpoint."""
    from bevdiffloc_core.bev import BEVConfig
    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.model.network import BEVDiffLoc
    from bevdiffloc_core.model.posecode import PoseCodec
    from bevdiffloc_core.model.presets import get_preset

    torch.manual_seed(0)
    cfg = get_preset("small").replace(
        bev=BEVConfig(half_size=25.6, resolution=0.8, leaf=0.8, saturation=5), vit_depth=1, den_layers=1,
        num_rotations=4,
    )
    info = {"frame_id": "map", "origin": [0.0, 0.0, 0.0], "bounds": [-40.0, -40.0, 40.0, 40.0]}
    codec = PoseCodec([5.0, 1.0], [10.0, 10.0])
    return save_checkpoint(path, BEVDiffLoc(cfg), pose_stats=codec, map_info=info)
