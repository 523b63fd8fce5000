"""bag_to_poses and its modules: ``writers``, ``outputs`` (resumable folder), the CLI (the scheduler,
``batch``: tests/test_batch.py).

The arithmetic stand-in (``frames.ArithmeticEstimator``) for the outputs, and the real Estimator from a
random-init tiny checkpoint (or the shipped model on the sample bag) for the round trip and the
checkpoint errors.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from frames import (
    ArithmeticEstimator,
    check_pose_bag,
    cloud,
    make_frames,
    read_tum_like_evo,
    tiny_checkpoint_at,
    write_bag,
)

from bevdiffloc_core import batch, outputs, writers
from bevdiffloc_core.bags import BagReader, BagWriter, Frame
from bevdiffloc_core.batch import BatchOptions, localize_frames
from bevdiffloc_core.localizer import Localizer, Result
from bevdiffloc_core.params import LocalizerParams

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]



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
    return tiny_checkpoint_at(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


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
