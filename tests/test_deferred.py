"""The later-answered model check (``deferred.DeferredCheck``): when its answer is due, what waits,
what drops it, errors raised where the answer is taken, and the parameter rule."""

from __future__ import annotations

import threading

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
