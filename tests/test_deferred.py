"""The later-answered model check (``deferred.DeferredCheck``): when its answer is due, what waits,
what drops it, errors raised where the answer is taken, and the parameter rule."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from bevdiffloc_core.deferred import DeferredCheck
from bevdiffloc_core.params import LocalizerParams, ParamError


@pytest.mark.parametrize("thread", [True, False])
def test_the_answer_is_due_at_its_stamp_and_taken_once(thread):
    checks = DeferredCheck(thread=thread)
    checks.start(100, 400, "tracked", lambda: "answer")
    assert checks.pending
    assert checks.due(399) is None and checks.pending  # not yet due: still in flight
    assert checks.due(400) == ("answer", "tracked")
    assert not checks.pending and checks.due(500) is None
    checks.close()


def test_a_scan_that_takes_the_answer_waits_for_it():
    release, ran = threading.Event(), []
    checks = DeferredCheck(thread=True)

    def job():
        release.wait(5.0)
        ran.append(threading.current_thread().name)
        return 7

    checks.start(0, 10, None, job)
    threading.Timer(0.05, release.set).start()
    assert checks.due(10) == (7, None)  # waited for the job rather than skipping its answer
    assert ran and ran[0].startswith("localizer-check")
    checks.close()


@pytest.mark.parametrize("thread", [True, False])
def test_an_error_of_the_check_is_raised_where_the_answer_is_taken(thread):
    checks = DeferredCheck(thread=thread)

    def job():
        raise RuntimeError("the map's process died")

    checks.start(0, 10, None, job)  # never raises here
    with pytest.raises(RuntimeError, match="process died"):
        checks.due(20)
    assert not checks.pending
    checks.start(30, 40, None, job)
    checks.drop()  # a dropped check's error is discarded
    assert not checks.pending
    checks.close()


def test_stamps_that_go_back_drop_the_check_and_one_check_runs_at_a_time():
    checks = DeferredCheck(thread=False)
    checks.start(100, 400, None, lambda: 1)
    with pytest.raises(RuntimeError, match="already in flight"):
        checks.start(200, 500, None, lambda: 2)
    assert checks.due(50) is None and not checks.pending  # the stream went back: dropped
    checks.start(200, 500, None, lambda: 2)
    assert checks.due(600) == (2, None)


def test_the_delay_must_be_shorter_than_the_period():
    LocalizerParams(model_check_period=1.0, model_check_delay=0.3).validate()
    LocalizerParams(model_check_period=0.0, model_check_delay=0.0).validate()
    with pytest.raises(ParamError, match="model_check_delay"):
        LocalizerParams(model_check_period=0.2, model_check_delay=0.3).validate()
    with pytest.raises(ParamError, match="model_check_delay"):
        LocalizerParams(model_check_period=0.0, model_check_delay=0.3).validate()
    with pytest.raises(ParamError, match="model_check_delay"):
        LocalizerParams(model_check_delay=-0.1).validate()


class _OneAnswer:
    """A verifier whose tracking step answers ``verdict`` wherever it starts (records the start)."""

    def __init__(self, verdict) -> None:
        from types import SimpleNamespace

        from bevdiffloc_core.mapping.verifier import VerifierConfig

        self.config, self.matcher = VerifierConfig(), SimpleNamespace(map=None)
        self.verdict, self.starts = verdict, []

    def track(self, scan, T_pred, *args, **kwargs):
        self.starts.append(np.array(T_pred))
        return self.verdict


def _verdict(x: float, ratio: float):
    from bevdiffloc_core.mapping.verifier import Verdict

    T = np.eye(4)
    T[0, 3] = x
    return Verdict(T=T, inlier_ratio=ratio, verified=True, source="test", cov3=np.eye(3))


@pytest.mark.parametrize("now_ratio, alt_ratio, taken", [(0.5, 0.98, True), (0.98, 0.5, False),
                                                          (0.98, 0.99, False)])
def test_a_later_answer_replaces_the_track_only_where_it_fits_clearly_better(now_ratio, alt_ratio, taken):
    """MapStage.retrack: the track's prediction moved by what the check found (4 m here) is registered,
    and replaces the track's own verdict only by more than switch_margin; the track then moves too."""
    from fakes import FakeModel

    from bevdiffloc_core.mapping.stage import MapStage
    from bevdiffloc_core.result import Pending, Result

    verifier = _OneAnswer(_verdict(14.0, alt_ratio))
    stage = MapStage(verifier, FakeModel(), LocalizerParams())
    stage.tracker.update(_verdict(10.0, 0.5).T, 1_000_000_000)  # the track at x = 10 (one pose: no motion)
    work = Pending(Result(index=3, stamp_ns=1_100_000_000, kind="buffering"), scan=object())
    then, glob, now = _verdict(0.0, 0.5), _verdict(4.0, 0.98), _verdict(10.0, now_ratio)
    assert stage.switches(glob, then)
    out = stage.retrack(work, glob, then, now)
    np.testing.assert_allclose(verifier.starts[0][0, 3], 14.0)  # started where the check moved it
    assert (out is verifier.verdict) == taken
    assert stage.tracker.T[0, 3] == pytest.approx(14.0 if taken else 10.0)
    assert stage.retrack(work, glob, then, None) is None  # no track to move


def test_a_global_step_asked_for_during_a_tracked_scan_waits_for_the_next_scan():
    """``relocalize`` arrives from the service's thread while a scan is between its tracking step and
    its decision: that scan keeps its verified track (its model did not run, so it cannot take the
    global step), and the next scan takes the request."""
    from fakes import FakeModel

    from bevdiffloc_core.mapping.stage import MapStage
    from bevdiffloc_core.result import Pending, Result

    tracked = _verdict(10.0, 0.95)
    stage = MapStage(_OneAnswer(tracked), FakeModel(), LocalizerParams())
    stage.tracker.update(tracked.T, 1_000_000_000)
    stage.tracker.checked(1_000_000_000)  # the model check is not due for a second
    work = Pending(Result(index=3, stamp_ns=1_100_000_000, kind="buffering"), scan=object())
    verdict = stage.track(work)
    assert verdict is tracked and not stage.needs_model(verdict, work.stamp_ns)
    stage.request_global()  # the service thread, now
    assert stage.defers_check(work, verdict)  # this scan was read before the request: a plain check
    d = stage.decide(work, None, verdict)
    assert d.chosen is tracked and d.mode == "tracking"  # not "unverified": the track is kept
    assert stage.tracker.active
    nxt = Pending(Result(index=4, stamp_ns=1_200_000_000, kind="buffering"), scan=object())
    assert stage.track(nxt) is None and nxt.forced  # the next scan gets the global step
    stage.decide(nxt, None, None)
    later = Pending(Result(index=5, stamp_ns=1_300_000_000, kind="buffering"), scan=object())
    assert stage.forced(later) is False  # taken once


class _Rounds:
    """A verifier whose global step answers from ``answers`` in turn and records the hypotheses."""

    def __init__(self, *answers) -> None:
        from types import SimpleNamespace

        from bevdiffloc_core.mapping.verifier import VerifierConfig

        self.config, self.matcher = VerifierConfig(), SimpleNamespace(map=None, prepare=lambda *a: object())
        self.answers, self.given = list(answers), []

    def global_step(self, scan, hypotheses, threads=1, limit=None):
        self.given.append(([h for h, _ in hypotheses], [s for _, s in hypotheses], limit))
        return self.answers.pop(0)


class _Headed:
    """A FakeModel whose database gives the heading round ``poses`` (records its calls)."""

    def __init__(self, poses) -> None:
        from fakes import FakeModel

        self.model, self.poses, self.calls = FakeModel(), np.asarray(poses, float), []

    def __getattr__(self, name):
        return getattr(self.model, name)

    def headed_hypotheses(self, points, degrees, k):
        self.calls.append((tuple(degrees), k))
        return self.poses


def _unverified(x: float, ratio: float):
    v = _verdict(x, ratio)
    v.verified, v.hypotheses, v.tried, v.seconds = False, np.array([[x, 0.0, 0.0]]), 3, 0.25
    return v


def _estimate(x: float):
    from types import SimpleNamespace

    return SimpleNamespace(pose=np.array([x, 0.0, 0.0]), samples=np.zeros((0, 3)))


def test_a_global_step_that_verifies_nothing_asks_the_database_again_at_turned_headings():
    """MapStage.global_of: when the first round verifies nothing, the heading round registers the
    database's neighbours of the scan turned by ± heading_retry_deg, those away from every first-round
    hypothesis; the better verdict of the two is the step's, with both rounds' counts."""
    from bevdiffloc_core.mapping.stage import MapStage
    from bevdiffloc_core.mapping.verifier import VerifierConfig
    from bevdiffloc_core.result import Pending, Result

    first, second = _unverified(0.0, 0.6), _verdict(50.0, 0.97)
    second.hypotheses, second.tried, second.seconds = np.array([[50.0, 0.0, 0.0]]), 2, 0.5
    verifier = _Rounds(first, second)
    model = _Headed([[0.5, 0.0, 0.0], [50.0, 0.0, 0.0], [50.5, 0.0, 0.01], [80.0, 0.0, 0.0]])
    stage = MapStage(verifier, model, LocalizerParams())
    work = Pending(Result(index=3, stamp_ns=1, kind="buffering"), scan=object(), cloud=np.zeros((5, 3)))
    v = stage.global_of(work, _estimate(0.0))
    assert model.calls == [((30.0, -30.0), 24)]
    poses, sources, limit = verifier.given[1]
    # 0.5 m from the model's pose (tried in the first round) and 0.5 m from the kept 50 m one: dropped
    assert [p[0] for p in poses] == [50.0, 80.0] and set(sources) == {"heading"} and limit is None
    assert v.verified and v.T[0, 3] == 50.0 and v.tried == 5 and v.seconds == pytest.approx(0.75)
    assert len(v.hypotheses) == 2

    # a first round that verifies: no second round
    verifier, model = _Rounds(_verdict(1.0, 0.97)), _Headed([[80.0, 0.0, 0.0]])
    stage = MapStage(verifier, model, LocalizerParams())
    assert stage.global_of(work, _estimate(0.0)).verified and model.calls == []
    # the model check of a verified track: never a second round
    verifier, model = _Rounds(_unverified(30.0, 0.5)), _Headed([[80.0, 0.0, 0.0]])
    stage = MapStage(verifier, model, LocalizerParams())
    assert not stage.global_of(work, _estimate(30.0), track=_verdict(0.0, 0.95)).verified
    assert model.calls == [] and verifier.given[0][2] == VerifierConfig().check_hypotheses
    # heading_retry_deg 0: none; and a second round no better than the first keeps the first's pose
    stage = MapStage(_Rounds(_unverified(0.0, 0.6)), _Headed([[80.0, 0.0, 0.0]]),
                     LocalizerParams(heading_retry_deg=0.0))
    assert stage.global_of(work, _estimate(0.0)).T[0, 3] == 0.0 and stage.model.calls == []
    stage = MapStage(_Rounds(_unverified(0.0, 0.6), _unverified(80.0, 0.5)), _Headed([[80.0, 0.0, 0.0]]),
                     LocalizerParams())
    v = stage.global_of(work, _estimate(0.0))
    assert not v.verified and v.T[0, 3] == 0.0 and v.tried == 6
