"""The map's registration in a process of its own (``mapping.remote``): every answer the in-process
verifier's, settings followed, a killed process started again with no call lost, errors named, and
the process stopped with its owner."""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from scenes import wall_scene

from bevdiffloc_core.mapping import MapError, PointMap
from bevdiffloc_core.mapping.matcher import MapMatcher, MatcherConfig
from bevdiffloc_core.mapping.remote import KEEP_SCANS, MapProcess, RemoteVerifier
from bevdiffloc_core.mapping.verifier import MapVerifier, VerifierConfig


def _T(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1.0]])


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    world = wall_scene(3, walls=40, extent=30, half_length=4, points=400, height=4)
    path = tmp_path_factory.mktemp("remote") / "walls.map.npz"
    poses = np.array([[0.0, 0.0, 0.0, 0, 0, 0]])
    PointMap(points=world, voxel=0.4, info={"map_origin": [0.0, 0.0, 0.0]}, poses=poses).save(path)
    pm = PointMap.load(path)
    rng = np.random.default_rng(1)
    scans = []
    for k in range(KEEP_SCANS + 2):  # sensor points of the world seen from a few poses
        T = _T(1.0 * k, -0.5 * k, 0.1 * k)
        near = world[np.linalg.norm(world[:, :2] - T[:2, 3], axis=1) < 25]
        local = (near - T[:3, 3]) @ T[:3, :3]
        scans.append((T, (local + rng.normal(0, 0.02, local.shape)).astype(np.float32)))
    return path, pm, scans


def _same(a, b) -> None:
    assert (a is None) == (b is None)
    if a is None:
        return
    np.testing.assert_array_equal(a.T, b.T)
    np.testing.assert_array_equal(a.cov3, b.cov3)
    assert (a.inlier_ratio, a.verified, a.source, a.tried) == (b.inlier_ratio, b.verified, b.source, b.tried)


def test_every_answer_is_the_in_process_verifiers_and_settings_follow(scene):
    path, pm, scans = scene
    cfg = VerifierConfig()
    local = MapVerifier(MapMatcher(pm), cfg)
    remote = RemoteVerifier(path, pm, MatcherConfig(), cfg)
    try:
        assert remote.wait_ready() > 0 and remote.matcher.target_points == local.matcher.target_points
        assert remote.matcher.map is pm and remote.pid != os.getpid()
        for T, pts in scans:
            start = T @ _T(0.6, -0.4, math.radians(4))
            a, b = local.matcher.prepare(pts), remote.matcher.prepare(pts)
            _same(local.track(a, start), remote.track(b, start))
            hyps = [(np.array([T[0, 3] + 2.0, T[1, 3], math.atan2(T[1, 0], T[0, 0])]), "model"),
                    (np.array([T[0, 3] - 9.0, T[1, 3] + 5, 1.0]), "neighbour")]
            _same(local.global_step(a, hyps), remote.global_step(b, hyps))  # the same scan again
            assert remote.track(b, start).verified
        # a first scan asked again after the process let it go: its points are sent again
        a, b = local.matcher.prepare(scans[0][1]), remote.matcher.prepare(scans[0][1])
        remote.track(b, scans[0][0])
        for _, pts in scans[1:]:
            remote.track(remote.matcher.prepare(pts), scans[0][0])
        _same(local.track(a, scans[0][0]), remote.track(b, scans[0][0]))
        # this process's copy of the points may go: the process registers against its own
        remote.matcher.release_points()
        assert len(remote.matcher.map) == 0 and len(remote.matcher.map.poses) == len(pm.poses)
        _same(local.track(a, scans[0][0]), remote.track(b, scans[0][0]))
        # new settings reach the process: nothing is verified at a ratio above 1
        strict = dataclasses.replace(cfg, accept_ratio=1.01)
        remote.config = strict
        assert remote.config == strict and not remote.track(b, scans[0][0]).verified
    finally:
        remote.close()
    assert remote._proc.proc.poll() is not None  # stopped with its owner, and not started again
    with pytest.raises(MapError, match="stopped"):
        remote.track(remote.matcher.prepare(scans[0][1]), scans[0][0])


def test_the_process_prepares_and_registers_on_the_calls_threads(scene):
    """A scan first sent with a two-thread call (its threads go to the process's preparation and
    registration) is answered within rounding of the in-process verifier's one-thread answer."""
    path, pm, scans = scene
    local = MapVerifier(MapMatcher(pm))
    remote = RemoteVerifier(path, pm, MatcherConfig(), VerifierConfig())
    try:
        for T, pts in scans[:3]:
            start = T @ _T(0.6, -0.4, math.radians(4))
            one = local.track(local.matcher.prepare(pts, 1), start, threads=1)
            two = remote.track(remote.matcher.prepare(pts, 2), start, threads=2)
            assert two.verified == one.verified and abs(two.inlier_ratio - one.inlier_ratio) < 0.01
            assert np.abs(two.T[:3, 3] - one.T[:3, 3]).max() < 5e-3
    finally:
        remote.close()


def test_a_killed_process_is_started_again_and_the_call_still_answered(scene):
    path, pm, scans = scene
    told: list[str] = []
    local = MapVerifier(MapMatcher(pm))
    remote = RemoteVerifier(path, pm, MatcherConfig(), VerifierConfig(), log=told.append)
    try:
        remote.wait_ready()
        first = remote.pid
        os.kill(first, signal.SIGKILL)
        remote._proc.proc.wait()
        T, pts = scans[1]
        _same(local.track(local.matcher.prepare(pts), T), remote.track(remote.matcher.prepare(pts), T))
        assert remote.restarts == 1 and remote.pid != first
        assert len(told) == 1 and "killed by signal 9" in told[0] and "starting it again" in told[0]
    finally:
        remote.close()


def test_a_map_the_process_cannot_build_is_a_map_error_naming_it(tmp_path):
    path = tmp_path / "tiny.map.npz"
    pm = PointMap(points=np.zeros((5, 3)), voxel=0.4, info={"map_origin": [0.0, 0.0, 0.0]})
    pm.save(path)
    remote = RemoteVerifier(path, PointMap.load(path), MatcherConfig(), VerifierConfig())
    with pytest.raises(MapError, match="too few"):
        remote.wait_ready()
    assert remote._proc.proc.poll() is not None  # wait_ready stopped it


def test_the_process_exits_when_its_parent_closes_the_socket(scene):
    proc = MapProcess(scene[0], MatcherConfig())
    proc.ready()
    proc.conn.close()  # as when the parent dies: the child reads the end of the stream
    assert proc.proc.wait(timeout=30) == 0


def test_the_process_imports_no_torch():
    code = ("import sys, bevdiffloc_core.mapping.remote, bevdiffloc_core.mapping.verifier; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_process_that_cannot_start_is_a_map_error_naming_the_way_out(scene, monkeypatch):
    def refuse(*args, **kwargs):
        raise OSError("no such interpreter")

    monkeypatch.setattr(subprocess, "Popen", refuse)
    with pytest.raises(MapError, match="map_process to false"):
        MapProcess(scene[0], MatcherConfig())
