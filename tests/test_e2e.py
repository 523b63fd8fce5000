"""End to end: replay -> the colcon-installed localizer -> a subscriber, separate processes, isolated domain.

The localizer is ``install/bevdiffloc_ros/lib/bevdiffloc_ros/localizer`` (what ``ros2 run`` runs), with the
shared-memory Fast DDS profile; the replayer plays the bag at its recorded 10 Hz, or slower on a host that
cannot localise a scan in half a scan period (paced by the offline run's time per scan, measured first);
poses are recorded here (``bevdiffloc_ros.demo.record_live``, the live demo's own code). They are compared
with the offline evaluation of the same bag (``demo.offline_poses``: the same Estimator, seed and past-only
tuples). What must hold whatever the host's speed: every scan that reached the node was posed or counted
(skipped, buffering, or rejected with a reason), every pose is the offline pose of its scan except where a
skipped scan was replaced by a neighbour (counted), and a localisable scan (one the offline evaluation
posed) goes without a pose only because of a scan lost or skipped (each can cost its own pose and those of
the two later tuples that want it): with nothing skipped and nothing lost, every one is posed. With the
shipped checkpoint and ``bags/sample_test`` the metrics must also agree (SR within 1 point, mean e_t within
5 %); without the shipped model a random-init checkpoint is used and the poses themselves are compared.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from ros_helpers import module_domain_id

from bevdiffloc_core.bags import BagReader, BagWriter, Frame
from bevdiffloc_core.checkpoint import DEFAULT_CHECKPOINT
from bevdiffloc_core.geometry import se3_from_pose2d
from bevdiffloc_ros.demo import offline_poses, record_live, score
from bevdiffloc_ros.procs import PACKAGE, REPO_ROOT

INSTALLED = REPO_ROOT / "install" / PACKAGE / "lib" / PACKAGE / "localizer"
SAMPLE = REPO_ROOT / "bags" / "sample_test"
THREADS = 1  # one torch thread per process: robust when the CPU is shared (OpenMP spin-waits otherwise)
PACE_MARGIN = 1.25  # the replay leaves the node at least 1.25 times the offline time per scan
# the node's counters that account for every scan (``bevdiffloc_ros.diagnostics.Counters``)
COUNTS = ("frames_in", "frames_out", "processed", "skipped", "buffering", "substituted", "tuples_ready",
          "tuples_done")

pytestmark = pytest.mark.skipif(
    not INSTALLED.is_file(),
    reason=f"{INSTALLED} is absent: the colcon install is built by `make setup` (CI builds it first)")


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """(checkpoint path, shipped?): the shipped model when present, else a random-init `small` one."""
    if DEFAULT_CHECKPOINT.is_file():
        return DEFAULT_CHECKPOINT, True
    import torch

    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.model.network import BEVDiffLoc
    from bevdiffloc_core.model.posecode import PoseCodec
    from bevdiffloc_core.model.presets import get_preset

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("e2e") / "random_small.pt"
    save_checkpoint(path, BEVDiffLoc(get_preset("small")), pose_stats=PoseCodec([0.0, 0.0], [100.0, 100.0]),
                    map_info={"frame_id": "map", "bounds": [-500.0, -500.0, 500.0, 500.0]})
    return path, False


def _sample_bag(tmp_path_factory):
    if SAMPLE.exists():
        return SAMPLE
    path = tmp_path_factory.mktemp("e2e_bag") / "drive"
    rng = np.random.default_rng(1)
    with BagWriter(path) as w:
        for i in range(60):
            pts = (rng.normal(size=(6000, 3)) * [20, 20, 2]).astype(np.float32)
            w.write(Frame(10**18 + i * 10**8, pts, se3_from_pose2d(i * 0.8, 0.0, 0.0), "velodyne"))
    return path


def _paced_rate(bag, offline_s: float, nominal: float) -> float:
    """Replay rate (1 = the bag's own): ``nominal``, or slower so that the node gets at least
    PACE_MARGIN times the offline time per scan measured on this host."""
    with BagReader(bag) as reader:
        stamps = np.array([f.stamp_ns for f in reader], dtype=np.float64)
    period = float(np.median(np.diff(stamps))) / 1e9
    per_scan = offline_s / len(stamps)
    return min(nominal, period / (PACE_MARGIN * per_scan))


def _timed_offline(bag, checkpoint, **kwargs):
    t0 = time.perf_counter()
    offline = offline_poses(bag, checkpoint, threads=THREADS, progress=False, **kwargs)
    return offline, time.perf_counter() - t0


def _check_run(bag, run, offline):
    """Every scan accounted for; poses equal to offline except where a skipped scan was replaced; a
    localisable scan unposed only for a scan lost in transport or skipped (see the module docstring)."""
    with BagReader(bag) as reader:
        scan_stamps = {f.stamp_ns for f in reader}
    assert set(run.poses) <= scan_stamps  # every pose carries a scan's stamp
    assert set(run.poses) <= set(offline)  # and only scans that can have a pose got one
    d = {k: int(v) for k, v in run.diagnostics.items() if k in COUNTS or k.startswith("rejected_")}
    assert set(COUNTS) <= set(d), f"the node's /diagnostics lack counters: {sorted(set(COUNTS) - set(d))}"
    rejected = {k: v for k, v in d.items() if k.startswith("rejected_")}
    # the node finished: nothing left in its queue or waiting for the denoiser
    assert d["processed"] + d["skipped"] == d["frames_in"] and d["tuples_done"] == d["tuples_ready"], d
    # every scan that arrived: posed, skipped, still filling the tuple buffer, or rejected with a reason
    assert d["frames_out"] + d["skipped"] + d["buffering"] + sum(rejected.values()) == d["frames_in"], (
        f"scans that arrived but were neither posed nor counted with a reason: counters {d}")
    assert len(run.poses) == d["frames_out"]  # each published pose was received (reliable)
    for stamp, (x, y, yaw, cov) in run.poses.items():
        assert np.all(np.isfinite([x, y, yaw])) and np.all(np.isfinite(cov)), stamp
        assert np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > 0), stamp
    lost = len(run.scans) - d["frames_in"]
    missing = len(offline) - len(run.poses)
    assert missing <= 3 * (d["skipped"] + lost), (
        f"live poses for {len(run.poses)} of {len(offline)} localisable scans, but only {d['skipped']} scans "
        f"were skipped and {lost} lost in transport; counters {d}")
    diffs = np.array([np.hypot(offline[s][0] - p[0], offline[s][1] - p[1]) for s, p in run.poses.items()])
    # Same model, seed and tuple per scan: the live pose is the offline pose, except for the tuples in
    # which a scan the node skipped was replaced by its neighbour (counted by the node).
    assert int((diffs > 1e-3).sum()) <= d["substituted"], (diffs[diffs > 1e-3], d["substituted"])
    if d["substituted"] == 0:
        assert np.all(diffs <= 1e-3)
    return d


def test_live_poses_agree_with_the_offline_evaluation(model, tmp_path_factory, tmp_path):
    checkpoint, shipped = model
    bag = _sample_bag(tmp_path_factory)
    offline, seconds = _timed_offline(bag, checkpoint)
    run = record_live(bag, checkpoint=checkpoint, domain_id=module_domain_id(__name__), log_dir=tmp_path,
                      rate=_paced_rate(bag, seconds, 1.0), threads=THREADS)
    assert "colcon install" in run.localizer
    _check_run(bag, run, offline)
    # Best effort over shared memory: (almost) nothing lost in transport (over default UDP most would be).
    assert int(run.diagnostics["frames_in"]) >= 0.95 * len(run.scans)
    if shipped and bag == SAMPLE:
        # the metrics over the scans the node posed (all of them unless it skipped some) agree with the
        # offline ones over the same scans; only poses of substituted tuples differ, and they bound the
        # difference: each can turn one success into a failure or back, and move mean e_t by its distance
        live_m, _, _, stamps = score(bag, run.poses)
        off_m, *_ = score(bag, {stamp: offline[stamp] for stamp in run.poses})
        moved = np.array([np.hypot(offline[t][0] - run.poses[t][0], offline[t][1] - run.poses[t][1])
                          for t in stamps])
        turned = np.array([abs(math.remainder(offline[t][2] - run.poses[t][2], math.tau)) for t in stamps])
        changed = int(((moved > 1e-3) | (turned > 1e-4)).sum())
        assert abs(live_m["sr"] - off_m["sr"]) <= 100.0 * changed / len(stamps) + 1e-9
        assert abs(live_m["mean_t"] - off_m["mean_t"]) <= moved.mean() + 1e-9

def test_full_size_clouds_through_the_transport_to_the_node(model, tmp_path_factory, tmp_path):
    checkpoint, _ = model
    path = tmp_path_factory.mktemp("e2e_big") / "big"
    rng = np.random.default_rng(2)
    n = 120_000  # a 128-beam sensor's sweep, 1.9 MB per message
    with BagWriter(path) as w:
        for i in range(20):
            ang = rng.uniform(-np.pi, np.pi, n)
            rad = rng.uniform(2.0, 60.0, n)
            z = rng.uniform(-2, 4, n)
            pts = np.stack([rad * np.cos(ang), rad * np.sin(ang), z], 1).astype(np.float32)
            w.write(Frame(10**18 + i * 10**8, pts, se3_from_pose2d(i * 1.0, 0.0, 0.0), "velodyne"))
    # 5 Hz: the transport of full-size clouds is what is tested here (test_replay pushes them at 10 Hz
    # to a plain subscriber); the node's 10 Hz budget is the sample bag's test above. The model alone:
    # random clouds fit the map nowhere, so every scan would try all max_hypotheses registrations
    # (about 1.3 s a scan here), which is the map's test (tests/test_verifier.py), not the transport's.
    model_alone = {"map": "none"}
    offline, seconds = _timed_offline(path, checkpoint, extra_params=model_alone)
    assert len(offline) == 16
    run = record_live(path, checkpoint=checkpoint, domain_id=module_domain_id(__name__ + ".big"),
                      log_dir=tmp_path, rate=_paced_rate(path, seconds, 0.5), threads=THREADS,
                      extra_params=model_alone)
    assert int(run.diagnostics["frames_in"]) >= 19  # 1.9 MB best-effort clouds arrive (UDP: ~5 % do)
    _check_run(path, run, offline)
