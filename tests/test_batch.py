"""``batch.localize_frames``, the offline scheduler: one result per scan, in order, equal to the node's
``Localizer.feed`` whatever the batch sizes, with failures as rows and the denoiser in a second thread.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from frames import ArithmeticEstimator, make_frames, run

from bevdiffloc_core import batch
from bevdiffloc_core.batch import BatchOptions, localize_frames
from bevdiffloc_core.localizer import Localizer
from bevdiffloc_core.params import LocalizerParams

torch.set_num_threads(1)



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
