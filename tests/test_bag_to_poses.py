"""bag_to_poses and its modules: ``batch`` (the scheduler), ``writers``, ``outputs`` (resumable folder).

Two kinds of estimator: a deterministic arithmetic stand-in (``ArithmeticEstimator``) to check the
scheduling exactly (which frames make each tuple, that batch size changes nothing, that the batched
results are ``Localizer.feed``'s, that every scan gets one row), and the real Estimator from a
random-init tiny checkpoint (or the shipped model on the sample bag) for the round trip and the
checkpoint errors.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from bevdiffloc_core import batch, outputs, writers
from bevdiffloc_core.bags import BagReader, BagWriter, Frame
from bevdiffloc_core.batch import BatchOptions, localize_frames
from bevdiffloc_core.estimator import PoseEstimate
from bevdiffloc_core.geometry import se3_from_pose2d
from bevdiffloc_core.localizer import Localizer, Result
from bevdiffloc_core.params import LocalizerParams

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- fixtures and helpers


class ArithmeticEstimator:
    """Feature of a cloud = (mean x, mean y, n points); pose of a tuple = a fixed function of its features.

    Records the batch sizes of every call, so the tests can check that batching happened.
    """

    map_info: dict = {}

    def __init__(self) -> None:
        self.encode_sizes: list[int] = []
        self.localize_sizes: list[int] = []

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

    def encode(self, points):  # the node's one-scan calls, for Localizer.feed
        return self.encode_batch([points])[0]

    def localize(self, features, num_samples=8, steps=10, seed=None):
        return self.localize_batch(features[None], num_samples, steps, seed)[0]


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


# --------------------------------------------------------------------------- localize_frames


def test_one_row_per_scan_with_explicit_failures():
    frames = make_frames(14, broken={5: "decode", 7: "empty", 10: "few"})
    est = ArithmeticEstimator()
    rows = run(est, frames, BatchOptions(batch_size=4), min_points=50)
    assert [r.index for r in rows] == list(range(14))
    assert [r.stamp_ns for r in rows] == [f.stamp_ns for f in frames]
    reasons = {r.index: r.reason for r in rows if not r.ok}
    assert reasons == {
        0: "no_tuple_yet", 1: "no_tuple_yet", 2: "no_tuple_yet", 3: "no_tuple_yet",
        5: "bad_cloud", 7: "empty_cloud", 10: "too_few_points",
        # tuples that need a failed past scan: 9 = (5, 7, 9), 11 = (7, 9, 11), 12 = (8, 10, 12)
        9: "tuple_frame_invalid", 11: "tuple_frame_invalid", 12: "tuple_frame_invalid",
    }
    assert "bad field" in rows[5].detail and rows[10].detail.startswith("10 finite points")
    assert rows[9].detail == "scan 5: bad_cloud; scan 7: empty_cloud"
    # posed scans: the pose of exactly the tuple (i-4, i-2, i)
    for i in (4, 6, 8, 13):
        r = rows[i]
        assert r.ok and r.tuple == (i - 4, i - 2, i)
        feats = est.encode_batch([np.asarray(frames[j].points) for j in r.tuple])
        assert (r.estimate.x, r.estimate.y, r.estimate.yaw) == pytest.approx(est.pose_of(feats))
        assert tuple(r.pose) == pytest.approx(est.pose_of(feats))  # no mounting: base = sensor
        np.testing.assert_allclose(r.gt, [2.0 * i, 1.0, 0.1 * i], atol=1e-12)


@pytest.mark.parametrize("params", [{}, {"tuple_fallback_tolerance": 0.1}, {"tuple_spacing_frames": 3},
                                    {"base_to_sensor": [0.7, -0.2, 1.6, 0.0, 0.05, 0.4], "min_points": 50}])
def test_batched_results_are_the_localizers_feed_results(params):
    """The scheduler changes when the networks run, never what a scan becomes (node = offline)."""
    frames = make_frames(19, broken={5: "decode", 9: "few", 10: "empty"})
    for bs, ebs, pipe in ((1, 1, False), (4, 3, True), (32, 16, True)):
        est = ArithmeticEstimator()
        opt = BatchOptions(batch_size=bs, encode_batch_size=ebs, pipelined=pipe)
        batched = run(est, frames, opt, **params)
        loc = Localizer(ArithmeticEstimator(), LocalizerParams(**{"tuple_fallback_tolerance": 0.0, **params}))
        one_by_one = [loc.feed(f) for f in frames]
        for a, b in zip(batched, one_by_one, strict=True):
            assert (a.index, a.kind, a.reason, a.detail, a.tuple, a.exact_tuple, a.flags) == (
                b.index, b.kind, b.reason, b.detail, b.tuple, b.exact_tuple, b.flags)
            if a.ok:
                np.testing.assert_allclose(a.pose, b.pose, atol=1e-12)
                np.testing.assert_allclose(a.covariance, b.covariance, atol=1e-12)
                np.testing.assert_allclose(a.gt, b.gt, atol=1e-12)
        assert sum(r.ok for r in batched) >= 5  # the comparison covers poses, not only failures


def test_batch_size_changes_nothing_and_batches_are_used():
    frames = make_frames(23, broken={6: "empty"})
    results = {}
    for bs, ebs, pipe in ((1, 1, True), (3, 5, False), (8, 2, True), (64, 64, False), (2, 3, True)):
        est = ArithmeticEstimator()
        opt = BatchOptions(batch_size=bs, encode_batch_size=ebs, pipelined=pipe)
        rows = run(est, frames, opt)
        results[bs] = [(r.index, r.reason, None if r.estimate is None else r.estimate.x) for r in rows]
        assert max(est.encode_sizes) == min(ebs, 22) and max(est.localize_sizes) == min(bs, 16)
        assert sum(est.encode_sizes) == 22  # every valid frame encoded exactly once (feature cache)
        assert sum(est.localize_sizes) == sum(r.ok for r in rows)
    assert results[1] == results[3] == results[8] == results[64] == results[2]  # pipelined or not
    # encode_batch_size None: the estimator's hint (16 when it has none)
    est = ArithmeticEstimator()
    run(est, frames, BatchOptions(batch_size=8))
    assert max(est.encode_sizes) == 16
    est = ArithmeticEstimator()
    est.encode_batch_hint = lambda: 4
    rows = run(est, frames, BatchOptions(batch_size=8))
    assert max(est.encode_sizes) == 4
    assert [(r.index, r.reason, None if r.estimate is None else r.estimate.x) for r in rows] == results[1]


def test_stream_order_and_bounded_memory():
    """Rows come out in order while the input is still being read (the generator does not hoard)."""
    frames = make_frames(40)
    seen = []

    def reading():
        for f in frames:
            seen.append(f.index)
            yield f

    opt = BatchOptions(batch_size=4, encode_batch_size=4)
    gen = localize_frames(Localizer(ArithmeticEstimator()), reading(), opt)
    first = next(gen)
    assert first.index == 0 and len(seen) <= 4
    rest = list(gen)
    assert [r.index for r in rest] == list(range(1, 40))


class FlakyEstimator(ArithmeticEstimator):
    """Raises ValueError for any batch holding the tuple of scan 6; returns a NaN pose for scan 9."""

    def localize_batch(self, features, num_samples=8, steps=10, seed=None):
        n_newest = [float(f[-1, 2]) for f in features]
        if 200 + 7 * 6 in n_newest:
            raise ValueError("all pose samples are non-finite (NaN/inf)")
        out = super().localize_batch(features, num_samples, steps, seed)
        for k, n in enumerate(n_newest):
            if n == 200 + 7 * 9:
                out[k].x = float("nan")
        return out


def test_estimator_failures_become_rows_and_spare_the_batch():
    rows = run(FlakyEstimator(), make_frames(12), BatchOptions(batch_size=4))
    assert len(rows) == 12
    assert rows[6].reason == "estimator_error" and rows[6].detail.startswith("all pose samples")
    assert rows[9].reason == "non_finite_pose" and rows[9].estimate is None
    assert [r.index for r in rows if r.ok] == [4, 5, 7, 8, 10, 11]  # the rest of the batch still posed


def test_options_are_validated():
    with pytest.raises(batch.BatchError, match="encode_batch_size"):
        BatchOptions(encode_batch_size=0)
    with pytest.raises(batch.BatchError, match="batch_size"):
        BatchOptions(batch_size=2.5)


# --------------------------------------------------------------------------- writers


def _posed_rows(n: int = 9):
    frames = make_frames(n)
    return run(ArithmeticEstimator(), frames, BatchOptions(batch_size=4))


def read_tum_like_evo(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """evo's ``file_interface.read_tum_trajectory_file``: space-separated, '#' comments, 8 columns."""
    rows = [line.split(" ") for line in path.read_text().splitlines() if line and not line.startswith("#")]
    mat = np.array(rows, dtype=float)
    if mat.ndim != 2 or mat.shape[1] != 8:
        raise ValueError("TUM trajectory files must have 8 entries per row")
    return mat[:, 0], mat[:, 1:4], np.roll(mat[:, 4:], 1, axis=1)  # evo keeps quaternions as wxyz


def test_tum_file(tmp_path):
    rows = _posed_rows()
    with writers.TumWriter(tmp_path / "p.tum") as w:
        for r in rows:
            w.write(r)
    stamps, xyz, wxyz = read_tum_like_evo(tmp_path / "p.tum")
    posed = [r for r in rows if r.ok]
    assert w.count == len(posed) == 5
    text = (tmp_path / "p.tum").read_text().splitlines()[1].split()[0]
    assert text == writers.tum_stamp(posed[0].stamp_ns) == "1.400000007"  # exact ns, not float-rounded
    np.testing.assert_allclose(stamps, [r.stamp_ns * 1e-9 for r in posed])
    np.testing.assert_allclose(xyz[:, :2], [r.pose[:2] for r in posed], rtol=0, atol=5e-7)
    yaw = 2 * np.arctan2(wxyz[:, 3], wxyz[:, 0])
    np.testing.assert_allclose(yaw, [r.pose[2] for r in posed], atol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(wxyz, axis=1), 1.0)


def test_csv_has_one_row_per_scan_with_gt_errors(tmp_path):
    rows = _posed_rows()
    with writers.CsvWriter(tmp_path / "p.csv", with_gt=True) as w:
        for r in rows:
            w.write(r)
    with open(tmp_path / "p.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == len(rows) == 9
    assert list(table[0]) == writers.CSV_COLUMNS + writers.GT_COLUMNS
    assert [t["status"] for t in table] == ["buffering"] * 4 + ["pose"] * 5
    assert table[0]["reason"] == "no_tuple_yet" and table[0]["x"] == "" and table[0]["gt_x"] == "0.0"
    r, t = rows[6], table[6]
    assert float(t["x"]) == r.estimate.x and float(t["cov_x_yaw"]) == pytest.approx(0.01)
    assert float(t["cov_yaw_yaw"]) == pytest.approx(0.02) and t["tuple"] == "2;4;6" and t["in_bounds"] == "1"
    assert t["flags"] == ""  # confidence 0.75 >= the default threshold 0.5
    e_t = math.hypot(r.estimate.x - r.gt[0], r.estimate.y - r.gt[1])
    assert float(t["e_t_m"]) == pytest.approx(e_t)
    dyaw = math.degrees(abs((r.estimate.yaw - r.gt[2] + math.pi) % (2 * math.pi) - math.pi))
    assert float(t["e_yaw_deg"]) == pytest.approx(dyaw)


def test_pose_bag_readable_by_rosbags_and_mcap(tmp_path):
    rows = _posed_rows()
    posed = [r for r in rows if r.ok]
    info = {"dataset": "synth", "o": [1, 2]}
    with writers.PoseBagWriter(tmp_path / "poses", frame_id="map", map_info=info) as w:
        for r in rows:
            w.write(r)
    assert w.count == len(posed)
    check_pose_bag(tmp_path / "poses", posed, {"dataset": "synth", "o": [1, 2]})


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


# --------------------------------------------------------------------------- process_bag: atomic outputs


def test_process_bag_outputs_and_interrupted_rerun(tmp_path, monkeypatch):
    bag = write_bag(tmp_path / "seq", make_frames(12, broken={8: "few"}))
    out = tmp_path / "out"
    est = ArithmeticEstimator()
    calls = {"n": 0}
    real = est.localize_batch

    def failing(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # as if the user pressed Ctrl-C mid-bag
        return real(*a, **k)

    monkeypatch.setattr(est, "localize_batch", failing)
    opts = BatchOptions(batch_size=3)
    loc = Localizer(est, LocalizerParams(min_points=50, tuple_fallback_tolerance=0.0))
    with pytest.raises(KeyboardInterrupt):
        outputs.process_bag(loc, bag, out, opts, checkpoint="ckpt", progress=False)
    assert list(out.iterdir()) == []  # nothing that looks complete, nothing left half-written

    (out / ".seq.partial").mkdir()  # and a stale partial from a killed run is cleaned up
    (out / ".seq.partial" / "poses.csv").write_text("junk")
    monkeypatch.setattr(est, "localize_batch", real)
    loc.reset()
    s = outputs.process_bag(loc, bag, out, opts, checkpoint="ckpt", progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["seq"]
    names = sorted(p.name for p in (out / "seq").iterdir())
    assert names == ["error_cdf.png", "evaluation.md", "poses", "poses.csv", "poses.tum", "summary.json",
                     "trajectory_success.png", "trajectory_yaw_error.png"]
    assert (s.scans, s.posed, s.failed) == (12, 6, {"no_tuple_yet": 4, "too_few_points": 1,
                                                     "tuple_frame_invalid": 1})
    summary = json.loads((out / "seq" / "summary.json").read_text())
    assert summary["scans"] == 12 and summary["metrics"]["frames"] == 6
    assert "| BEVDiffLoc |" in (out / "seq" / "evaluation.md").read_text()
    with open(out / "seq" / "poses.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 12

    again = outputs.process_bag(loc, bag, out, BatchOptions(batch_size=7), checkpoint="ckpt", progress=False)
    assert again.skipped and again.scans == 12  # the batch size is not a setting: the same poses
    reseeded = Localizer(est, loc.params.replace(seed=5))
    with pytest.raises(batch.BatchError, match="--overwrite"):
        outputs.process_bag(reseeded, bag, out, opts, checkpoint="ckpt", progress=False)
    redo = outputs.process_bag(loc, bag, out, opts, checkpoint="other", overwrite=True, progress=False)
    assert not redo.skipped and sorted(p.name for p in out.iterdir()) == ["seq"]


def test_bag_without_ground_truth_has_no_evaluation(tmp_path):
    bag = write_bag(tmp_path / "nogt", make_frames(7, with_gt=False))
    s = outputs.process_bag(Localizer(ArithmeticEstimator()), bag, tmp_path / "out", progress=False)
    assert (s.scans, s.posed, s.with_gt, s.metrics) == (7, 3, False, None)
    names = sorted(p.name for p in (tmp_path / "out" / "nogt").iterdir())
    assert names == ["poses", "poses.csv", "poses.tum", "summary.json"]
    with open(tmp_path / "out" / "nogt" / "poses.csv", newline="") as fh:
        assert "gt_x" not in next(csv.reader(fh))


def test_map_mismatch_is_refused(tmp_path):
    bag = write_bag(tmp_path / "b", make_frames(5), map_info={"dataset": "oxford", "map_origin": [5.0, 0, 0]})
    est = ArithmeticEstimator()
    est.map_info = {"dataset": "oxford", "map_origin": [600.0, 0.0, 0.0]}
    with pytest.raises(batch.BatchError, match=r"map origin.*--checkpoint"):
        outputs.process_bag(Localizer(est), bag, tmp_path / "out", checkpoint="m.pt", progress=False)
    assert not (tmp_path / "out" / "b").exists()
    est.map_info = {"dataset": "synth"}
    with pytest.raises(batch.BatchError, match="dataset 'synth'"):
        outputs.process_bag(Localizer(est), bag, tmp_path / "out", checkpoint="m.pt", progress=False)


# --------------------------------------------------------------------------- the CLI with the real Estimator


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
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
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    info = {"frame_id": "map", "origin": [0.0, 0.0, 0.0], "bounds": [-40.0, -40.0, 40.0, 40.0]}
    codec = PoseCodec([5.0, 1.0], [10.0, 10.0])
    return save_checkpoint(path, BEVDiffLoc(cfg), pose_stats=codec, map_info=info)


def run_cli(argv, capsys) -> tuple[int, str, str]:
    from bevdiffloc_core.cli import bag_to_poses

    rc = bag_to_poses.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_cli_help_exits_0(capsys):
    from bevdiffloc_core.cli import bag_to_poses

    with pytest.raises(SystemExit) as exc:
        bag_to_poses.main(["--help"])
    assert exc.value.code == 0 and "--points-topic" in capsys.readouterr().out


def test_cli_two_bags_real_estimator(tmp_path, tiny_checkpoint, capsys):
    from bevdiffloc_core.estimator import Estimator

    a = write_bag(tmp_path / "a", make_frames(11, broken={7: "empty"}))
    b = write_bag(tmp_path / "b", make_frames(6, with_gt=False), storage="sqlite3")
    out = tmp_path / "out"
    argv = [a, b, "--out", out, "--checkpoint", tiny_checkpoint, "--batch-size", 3, "--threads", 1,
            "--seed", 4, "--no-progress"]
    rc, text, _ = run_cli(argv, capsys)
    assert rc == 0
    # the node's defaults: scan 7 is empty, so tuples that want it take a neighbour (fallback 0.1 s)
    assert "a: 11 scans, 6 poses, 5 without [empty_cloud 1, no_tuple_yet 4]" in text
    assert "b: 6 scans, 2 poses, 4 without [no_tuple_yet 4]" in text
    assert "total: 2 bags, 17 scans, 8 poses, 9 without a pose" in text
    assert "SR " in text and "over 6 scans" in text  # the metrics of bag a
    rows = read_csv(out / "a" / "poses.csv")
    assert [int(r["index"]) for r in rows] == list(range(11))
    # batched, every pose is Estimator.localize on its tuple (i-4, i-2, i, or a stand-in) with the seed
    est = Estimator.from_checkpoint(tiny_checkpoint)
    frames = make_frames(11)
    feats = est.encode_batch([f.points for f in frames])
    assert [r["tuple"] for r in rows if r["index"] in ("8", "9")] == ["4;6;8", "5;6;9"]
    for r in rows:
        if r["status"] == "pose":
            i = int(r["index"])
            members = [int(j) for j in r["tuple"].split(";")]
            ref = est.localize(feats[members], num_samples=8, steps=LocalizerParams().steps, seed=4)
            assert (float(r["x"]), float(r["y"]), float(r["yaw"])) == pytest.approx((ref.x, ref.y, ref.yaw),
                                                                                       abs=1e-5)
            assert float(r["confidence"]) == ref.confidence
            assert float(r["gt_x"]) == pytest.approx(2.0 * i)
    names = [c for c in writers.CSV_COLUMNS if c.startswith("cov_")]

    def result(r: dict) -> Result:
        from bevdiffloc_core.localizer import POSE, covariance6

        cov = covariance6(np.array([float(r[n]) for n in names]).reshape(3, 3))
        pose = np.array([float(r["x"]), float(r["y"]), float(r["yaw"])])
        return Result(int(r["index"]), int(r["stamp_ns"]), POSE, pose=pose, covariance=cov)

    posed = [result(r) for r in rows if r["status"] == "pose"]
    check_pose_bag(out / "a" / "poses", posed)
    stamps, _, _ = read_tum_like_evo(out / "a" / "poses.tum")
    np.testing.assert_allclose(stamps, [p.stamp_ns * 1e-9 for p in posed])
    assert len(read_csv(out / "b" / "poses.csv")) == 6 and not (out / "b" / "evaluation.md").exists()


def _bag_with_undecodable_cloud(path: Path, frames: list[Frame], bad: int) -> Path:
    """Clouds of ``frames`` on /points, written with rosbags; cloud ``bad`` has half its data missing."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from bevdiffloc_core.bags import TYPESTORE
    from bevdiffloc_core.pointcloud import make_pointcloud2

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=TYPESTORE)
        for f in frames:
            msg = make_pointcloud2(f.points, stamp_ns=f.stamp_ns)
            if f.index == bad:
                msg.data = msg.data[: len(msg.data) // 2]
            w.write(conn, f.stamp_ns, TYPESTORE.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
    return path


def test_cli_batched_run_matches_row_count_and_rerun_skips(tmp_path, tiny_checkpoint, capsys):
    bag = _bag_with_undecodable_cloud(tmp_path / "seq", make_frames(20, broken={12: "few"}), bad=3)
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(tiny_checkpoint.read_bytes())
    argv = [bag, "--out", tmp_path / "out", "--checkpoint", ckpt, "--batch-size", 8,
            "--threads", 1, "--no-progress", "--min-points", 50, "--tuple-fallback-tolerance", 0.0]
    rc, text, _ = run_cli(argv, capsys)
    assert rc == 0 and "seq: 20 scans, 11 poses, 9 without" in text
    rows = read_csv(tmp_path / "out" / "seq" / "poses.csv")
    assert len(rows) == 20 and {r["reason"] for r in rows if r["status"] != "pose"} == {
        "no_tuple_yet", "bad_cloud", "too_few_points", "tuple_frame_invalid"}
    assert all(np.isfinite(float(r["x"])) for r in rows if r["status"] == "pose")
    assert rows[3]["reason"] == "bad_cloud" and "PointCloud2" in rows[3]["detail"]
    rc, text, _ = run_cli(argv, capsys)
    assert rc == 0 and "already complete, skipped" in text
    payload = torch.load(ckpt, weights_only=True)  # retrained model at the same path: not skipped
    weights = payload["state_dict"]
    payload["state_dict"] = {k: v + 0.01 if v.is_floating_point() else v for k, v in weights.items()}
    torch.save(payload, ckpt)
    rc, _, err = run_cli(argv, capsys)
    assert rc == 2 and "--overwrite" in err
    rc, text, _ = run_cli([*argv, "--overwrite"], capsys)
    assert rc == 0 and "seq: 20 scans, 11 poses" in text and "skipped" not in text
    rc, _, err = run_cli([*argv, "--precision", "bfloat16"], capsys)  # other precision: not "complete"
    assert rc == 2 and "--overwrite" in err
    rc, text, _ = run_cli([*argv, "--precision", "bfloat16", "--overwrite"], capsys)
    assert rc == 0 and "seq: 20 scans, 11 poses" in text


def _raw_bag(path: Path, topics: dict[str, str]) -> Path:
    """A bag written with rosbags directly: each topic gets one message of its type."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from bevdiffloc_core.bags import TYPESTORE
    from bevdiffloc_core.pointcloud import make_pointcloud2

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for topic, msgtype in topics.items():
            conn = w.add_connection(topic, msgtype, typestore=TYPESTORE)
            if msgtype == "sensor_msgs/msg/PointCloud2":
                msg = make_pointcloud2(cloud(300, 0.0, 1), stamp_ns=1_000_000_000)
            else:
                msg = BagWriter.pose_message(np.eye(4), 1_000_000_000)
            w.write(conn, 1_000_000_000, TYPESTORE.serialize_cdr(msg, msgtype))
    return path


def test_cli_bad_bags_exit_2(tmp_path, tiny_checkpoint, capsys):
    ck = ["--checkpoint", tiny_checkpoint, "--no-progress", "--out", tmp_path / "out"]
    rc, _, err = run_cli([tmp_path / "missing", *ck], capsys)
    assert rc == 2 and "missing does not exist" in err

    bad = write_bag(tmp_path / "trunc", make_frames(6))
    mcap_file = next(bad.glob("*.mcap"))
    mcap_file.write_bytes(mcap_file.read_bytes()[: mcap_file.stat().st_size // 2])
    rc, _, err = run_cli([bad, *ck], capsys)
    assert rc == 2 and "trunc" in err and "truncated or corrupt" in err

    nocloud = _raw_bag(tmp_path / "nocloud", {"/ground_truth": "geometry_msgs/msg/PoseStamped"})
    rc, _, err = run_cli([nocloud, *ck], capsys)
    assert rc == 2 and "nocloud" in err and "no sensor_msgs/msg/PointCloud2 topic" in err

    two = _raw_bag(tmp_path / "two", {"/lidar_a": "sensor_msgs/msg/PointCloud2",
                                      "/lidar_b": "sensor_msgs/msg/PointCloud2"})
    rc, _, err = run_cli([two, *ck], capsys)
    assert rc == 2 and "several" in err and "/lidar_a, /lidar_b" in err and "--points-topic" in err
    rc, text, _ = run_cli([two, *ck, "--points-topic", "/lidar_b"], capsys)
    assert rc == 0 and "two: 1 scans, 0 poses, 1 without [no_tuple_yet 1]" in text
    assert not any(p.name.startswith(".") for p in (tmp_path / "out").iterdir())  # no partial left behind


def test_cli_bad_checkpoints_exit_2(tmp_path, tiny_checkpoint, capsys):
    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.estimator import Estimator

    bag = write_bag(tmp_path / "seq", make_frames(6), map_info={"map_frame": "map", "map_origin": [0, 0, 0]})
    common = [bag, "--no-progress", "--out", tmp_path / "out"]

    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    rc, _, err = run_cli([*common, "--checkpoint", junk], capsys)
    assert rc == 2 and "junk.pt" in err and "corrupt" in err

    payload = torch.load(tiny_checkpoint, weights_only=True)
    payload["config"]["den_layers"] = 2  # weights of a 1-layer denoiser under a 2-layer config
    torch.save(payload, tmp_path / "mismatch.pt")
    rc, _, err = run_cli([*common, "--checkpoint", tmp_path / "mismatch.pt"], capsys)
    assert rc == 2 and "mismatch.pt" in err and "do not match" in err

    rc, _, err = run_cli([*common, "--checkpoint", tiny_checkpoint, "--threads", -1], capsys)
    assert rc == 2 and "parameter threads" in err

    est = Estimator.from_checkpoint(tiny_checkpoint)
    other = save_checkpoint(tmp_path / "othermap.pt", est.model, pose_stats=est.codec,
                            map_info={"frame_id": "map", "origin": [620000.0, 5735000.0, 0.0]})
    rc, _, err = run_cli([*common, "--checkpoint", other], capsys)
    assert rc == 2 and "othermap.pt" in err and "another map" in err and "--checkpoint" in err
    assert not (tmp_path / "out" / "seq").exists()


# --------------------------------------------------------------------------- round trip on the sample bag

SAMPLE = ROOT / "bags" / "sample_test"


@pytest.fixture(scope="module")
def sample_checkpoint(tiny_checkpoint) -> Path:
    """The shipped model when it is there, else the random-init tiny one."""
    from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT

    return Path(DEFAULT_CHECKPOINT) if Path(DEFAULT_CHECKPOINT).is_file() else tiny_checkpoint


@pytest.mark.skipif(not SAMPLE.exists(), reason="bags/sample_test is not in this checkout")
def test_sample_bag_round_trip(tmp_path, sample_checkpoint, capsys):
    from bevdiffloc_core.estimator import Estimator
    from bevdiffloc_core.geometry import pose2d_of

    out = tmp_path / "out"
    argv = [SAMPLE, "--out", out, "--checkpoint", sample_checkpoint, "--threads", 1, "--no-progress"]
    rc, text, _ = run_cli(argv, capsys)
    assert rc == 0
    with BagReader(SAMPLE) as reader:
        frames = list(reader)
        map_info = reader.map_info
    n = len(frames)
    assert f"sample_test: {n} scans, {n - 4} poses, 4 without [no_tuple_yet 4]" in text
    rows = read_csv(out / "sample_test" / "poses.csv")
    assert len(rows) == n and [int(r["stamp_ns"]) for r in rows] == [f.stamp_ns for f in frames]
    gt = np.array([[float(r[c]) for c in ("gt_x", "gt_y", "gt_yaw")] for r in rows])
    np.testing.assert_allclose(gt, pose2d_of(np.stack([f.pose for f in frames])), atol=1e-9)
    posed = [r for r in rows if r["status"] == "pose"]
    assert [int(r["index"]) for r in posed] == list(range(4, n))
    assert all(r["tuple"] == f"{int(r['index']) - 4};{int(r['index']) - 2};{r['index']}" for r in posed)

    # the pose bag as rosbags and mcap read it = the CSV; the TUM stamps = the scans'
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    from bevdiffloc_core.bags import TYPESTORE

    with AnyReader([out / "sample_test" / "poses"], default_typestore=TYPESTORE) as r:
        msgs = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages()]
    assert [(m.pose.pose.position.x, m.pose.pose.position.y) for m in msgs] == [
        (float(p["x"]), float(p["y"])) for p in posed]
    with open(next((out / "sample_test" / "poses").glob("*.mcap")), "rb") as fh:
        logs = [msg.log_time for _, _, msg in make_reader(fh).iter_messages()]
    assert logs == [int(p["stamp_ns"]) for p in posed]
    meta = yaml.safe_load((out / "sample_test" / "poses" / "metadata.yaml").read_text())
    assert meta["rosbag2_bagfile_information"]["custom_data"]["bevdiffloc.sequence"] == map_info["sequence"]
    stamps, _, _ = read_tum_like_evo(out / "sample_test" / "poses.tum")
    assert [writers.tum_stamp(int(p["stamp_ns"])) for p in posed] == [
        line.split()[0] for line in (out / "sample_test" / "poses.tum").read_text().splitlines()[1:]]
    summary = json.loads((out / "sample_test" / "summary.json").read_text())
    assert summary["metrics"]["frames"] == n - 4
    assert (out / "sample_test" / "trajectory_yaw_error.png").stat().st_size > 0

    # poses equal the Estimator's on the same tuples with the same seed, batched (first 14 scans)
    est = Estimator.from_checkpoint(sample_checkpoint)
    loc = Localizer(est, LocalizerParams(seed=3))
    some = list(localize_frames(loc, frames[:14], BatchOptions(batch_size=4)))
    codes = est.code_batch([f.points for f in frames[:14]])  # features + database neighbours
    feats = torch.stack([c.feature for c in codes])
    for r in some[4:]:
        guide = est.guide_of([[codes[i] for i in r.tuple]])
        ref = est.localize(feats[list(r.tuple)], num_samples=8, steps=LocalizerParams().steps, seed=3,
                           neighbours=tuple(g[0] for g in guide))
        ref = est.fuse(ref, codes[r.tuple[-1]])  # the default model_pose: fused
        assert (r.estimate.x, r.estimate.y, r.estimate.yaw) == pytest.approx((ref.x, ref.y, ref.yaw), 1e-4)
        np.testing.assert_allclose(r.estimate.samples, ref.samples, atol=1e-4)


def test_pipelined_batches_run_in_a_second_thread_and_errors_reach_the_caller():
    import threading

    class Recording(ArithmeticEstimator):
        def localize_batch(self, features, num_samples=8, steps=10, seed=None):
            self.threads_seen.add(threading.current_thread().name.split("_")[0])
            return super().localize_batch(features, num_samples, steps, seed)

    for pipe, where in ((True, "denoiser"), (False, threading.current_thread().name.split("_")[0])):
        est = Recording()
        est.threads_seen = set()
        rows = run(est, make_frames(20), BatchOptions(batch_size=4, pipelined=pipe))
        assert len(rows) == 20 and est.threads_seen == {where}

    class Broken(ArithmeticEstimator):
        def localize_batch(self, features, num_samples=8, steps=10, seed=None):
            raise RuntimeError("device lost")

    with pytest.raises(RuntimeError, match="device lost"):
        run(Broken(), make_frames(20), BatchOptions(batch_size=4))
