"""The map's registration in a process of its own: :class:`RemoteVerifier`.

small_gicp holds the GIL through each call (measured: a Python thread beside an ``align`` call ran at a
sixth of its speed). In one process the global step's registration (about 50 ms a scan with the
shipped map) and the model (about 60 ms) therefore run one after the other, even on two threads. A
:class:`RemoteVerifier` keeps the :class:`~bevdiffloc_core.mapping.verifier.MapVerifier` in a child
process that holds the map's structures (its target, kd-trees, voxel map and occupied cells), so that
the model's thread and the registration run on two cores at once.

Every answer is the in-process verifier's: the child runs the same code on one small_gicp thread, and
the calls go one at a time, in the caller's order (one request, one reply, under a lock). A scan's
points travel once, with the first call that needs them (:class:`RemoteScan`); the child keeps the
last few prepared scans. The child exits when the parent's end of the socket closes, so it never
outlives the node. When it dies (killed, out of memory), the next call starts a new one (the map is
built again, about a second with the shipped map) and says so through ``log``; the call then runs
on the new one, so no scan is lost to it.

The child: ``python -m bevdiffloc_core.mapping.remote FD`` (FD: its end of a socket pair). It
imports numpy, scipy, pykdtree and small_gicp, never torch, so it starts in a few tenths of a
second, while the parent loads the model.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections import OrderedDict
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from bevdiffloc_core.mapping.pointmap import MapError, PointMap
from bevdiffloc_core.memory import release_free_heap

__all__ = ["RemoteVerifier", "RemoteScan", "RemoteError", "MapProcess"]

#: prepared scans the child keeps (the node asks for at most the current scan twice: track, then check)
KEEP_SCANS = 4
#: seconds the child may take to start and build the map before the parent gives up on it
START_TIMEOUT = 300.0


class RemoteError(RuntimeError):
    """An error raised in the map's process (its traceback in the message)."""


class RemoteScan:
    """A scan for :class:`RemoteVerifier`: its points, sent with the first call that needs them (the
    child prepares them there, as ``MapMatcher.prepare`` does), then named by ``sid``."""

    __slots__ = ("sid", "points", "sent_to")

    def __init__(self, sid: int, points: np.ndarray) -> None:
        self.sid, self.points, self.sent_to = sid, points, None


@dataclass
class _Info:
    build_seconds: float
    target_points: int
    target_voxel: float


class MapProcess:
    """The child process and its socket: start, one call at a time, stop."""

    def __init__(self, path: Path, matcher_config, build_threads: int = 0) -> None:
        self.path, self.matcher_config, self.build_threads = Path(path), matcher_config, int(build_threads)
        parent, child = socket.socketpair()
        try:
            env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
            self.proc = subprocess.Popen([sys.executable, "-m", "bevdiffloc_core.mapping.remote",
                                          str(child.fileno())], pass_fds=(child.fileno(),), env=env,
                                         stdin=subprocess.DEVNULL)
        except OSError as exc:
            parent.close()
            raise MapError(f"map {self.path}: could not start its registration process ({exc}); set "
                           "map_process to false to register in this process") from exc
        except BaseException:
            parent.close()
            raise
        finally:
            child.close()
        self.conn = Connection(parent.detach())
        self.info: _Info | None = None
        # the child loads and builds the map at once, while the caller goes on (loads the model)
        self.conn.send(("init", str(self.path), self.matcher_config, self.build_threads))

    def ready(self, timeout: float = START_TIMEOUT) -> _Info:
        """Wait for the child's build; raises its MapError (or a RemoteError) when it failed."""
        if self.info is None:
            if not self.conn.poll(timeout):
                self.stop()
                raise MapError(f"map {self.path}: its registration process did not finish building in "
                               f"{timeout:.0f} s")
            self.info = self.receive()
        return self.info

    def receive(self):
        try:
            kind, value = self.conn.recv()
        except (EOFError, OSError) as exc:
            raise _Died(self._gone()) from exc
        if kind == "error":
            raise value
        return value

    def call(self, *request):
        try:
            self.conn.send(request)
        except (BrokenPipeError, ConnectionResetError, OSError) as exc:
            raise _Died(self._gone()) from exc
        return self.receive()

    def _gone(self) -> str:
        try:
            code = self.proc.wait(1.0)
        except subprocess.TimeoutExpired:
            code = None
        how = ("closed its socket" if code is None else f"was killed by signal {-code}" if code < 0
               else f"exited with code {code}")
        return f"the map's registration process ({self.path}) {how}"

    def stop(self, timeout: float = 2.0) -> None:
        try:
            self.conn.send(("close",))
        except OSError:
            pass
        try:
            self.conn.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    @property
    def pid(self) -> int:
        return self.proc.pid


class _Died(RuntimeError):
    pass


class _RemoteMatcher:
    """What callers read of ``verifier.matcher``: the map, its settings and sizes, ``prepare``."""

    def __init__(self, owner: RemoteVerifier, point_map: PointMap, config) -> None:
        self._owner, self.map, self.config = owner, point_map, config

    @property
    def build_seconds(self) -> float:
        return self._owner._info().build_seconds

    @property
    def target_points(self) -> int:
        return self._owner._info().target_points

    @property
    def target_voxel(self) -> float:
        return self._owner._info().target_voxel

    def prepare(self, points: np.ndarray, threads: int = 1, tracking: bool = False) -> RemoteScan:
        # prepared in the child, on the threads of the first call that sends its points (a track: with
        # the tracking cloud at once)
        return RemoteScan(next(self._owner._ids), np.ascontiguousarray(np.asarray(points)[:, :3]))

    def wait_cells(self, timeout: float | None = None) -> bool:
        return bool(self._owner._call("wait_cells", timeout))

    def release_points(self) -> None:
        """Let this process's copy of the map's points go (the map's process registers against its own):
        for a caller that has used them (the node, once it has published the map) and needs only the
        map's metadata and poses from here on. ``map`` then holds no points (22 MiB with the shipped map)."""
        self.map = dataclasses.replace(self.map, points=np.zeros((0, 3), np.float32))


class RemoteVerifier:
    """A ``MapVerifier`` of the map file ``path`` in a process of its own (module docstring): the same
    ``config`` (settable), ``matcher`` (its ``map`` is ``point_map``, this process's copy),
    :meth:`track` and :meth:`global_step`. ``log``: where a restart of the process is told."""

    def __init__(self, path: Path, point_map: PointMap, matcher_config, config,
                 build_threads: int = 0, log=None, process: MapProcess | None = None) -> None:
        self.path = Path(path)
        self._config = config
        self.matcher = _RemoteMatcher(self, point_map, matcher_config)
        self._build_threads = build_threads
        self.log = log or (lambda msg: print(msg, file=sys.stderr))
        self._lock = threading.Lock()
        self._ids = itertools.count()
        self.restarts = 0
        self._proc = process or MapProcess(self.path, matcher_config, build_threads)
        self._send_config = True
        self._closed = False

    # ------------------------------------------------------------------ the process
    def _ready(self) -> _Info:
        """The child's build info, once its build is done and it holds this verifier's settings."""
        if self._closed:
            raise MapError(f"map {self.path}: its registration process was stopped (close())")
        info = self._proc.ready()
        if self._send_config:
            self._proc.call("config", self._config)
            self._send_config = False
        return info

    def _info(self) -> _Info:
        with self._lock:
            return self._ready()

    def wait_ready(self) -> float:
        """Wait for the child's build; returns its seconds. Raises the MapError of a map that failed."""
        try:
            return self._info().build_seconds
        except BaseException:
            self.close()
            raise

    @property
    def pid(self) -> int:
        return self._proc.pid

    def _restart(self, why: str) -> None:
        self.log(f"{why}; starting it again (the map is built anew)")
        self._proc.stop(timeout=0.5)
        self._proc = MapProcess(self.path, self.matcher.config, self._build_threads)
        self._send_config = True  # the next _ready gives the new child this verifier's settings
        self.restarts += 1

    def _retrying(self, send):
        """``send(process)`` under the lock, on a ready child; a child that died is started again
        once and asked again."""
        with self._lock:
            for attempt in (0, 1):
                try:
                    self._ready()
                    return send(self._proc)
                except _Died as exc:
                    if attempt:
                        raise MapError(f"{exc}, twice in a row; restart the node, or set map_process to "
                                       "false to register in its own process") from None
                    self._restart(str(exc))

    def _call(self, *request):
        return self._retrying(lambda proc: proc.call(*request))

    def _scan_call(self, kind: str, scan: RemoteScan, *args):
        def send(proc: MapProcess):
            out = proc.call(kind, scan.sid, None if scan.sent_to is proc else scan.points, *args)
            if isinstance(out, _Missing):  # the child let it go: send its points again
                out = proc.call(kind, scan.sid, scan.points, *args)
            scan.sent_to = proc
            return out

        return self._retrying(send)

    def close(self) -> None:
        """Stop the child (idempotent); later calls raise MapError."""
        with self._lock:
            self._closed = True
            self._proc.stop()

    def __del__(self) -> None:  # pragma: no cover - the child also exits on the socket's close
        try:
            self._proc.stop(timeout=0.2)
        except Exception:
            pass

    # ------------------------------------------------------------------ the verifier's interface
    @property
    def config(self):
        return self._config

    @config.setter
    def config(self, cfg) -> None:
        if cfg != self._config:
            self._config = cfg
            self._call("config", cfg)

    def track(self, scan: RemoteScan, T_pred: np.ndarray, threads: int = 1):
        return self._scan_call("track", scan, np.asarray(T_pred, dtype=np.float64), threads)

    def global_step(self, scan: RemoteScan, hypotheses, threads: int = 1, limit: int | None = None):
        return self._scan_call("global", scan, list(hypotheses), threads, limit)


class _Missing:
    """The child's answer for a scan it no longer holds."""


# ---------------------------------------------------------------------- the child
def _trim_after_cells(matcher) -> None:
    matcher.wait_cells()
    release_free_heap()


def _serve(conn: Connection) -> None:
    from bevdiffloc_core.mapping.matcher import MapMatcher
    from bevdiffloc_core.mapping.verifier import MapVerifier

    verifier = None
    scans: OrderedDict[int, object] = OrderedDict()
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone
        kind = request[0]
        if kind == "close":
            return
        try:
            if kind == "init":
                _, path, matcher_config, build_threads = request
                t0 = time.perf_counter()
                point_map = PointMap.load(Path(path))
                matcher = MapMatcher(point_map, matcher_config, build_threads=build_threads)
                verifier = MapVerifier(matcher)  # its settings follow ("config")
                out = _Info(time.perf_counter() - t0, matcher.target_points, float(matcher.target_voxel))
                release_free_heap()  # the build's arrays; again once the occupied cells are sorted
                threading.Thread(target=_trim_after_cells, args=(matcher,), daemon=True).start()
            elif kind == "config":
                verifier.config = request[1]
                out = True
            elif kind == "wait_cells":
                out = verifier.matcher.wait_cells(request[1])
            elif kind in ("track", "global"):
                _, sid, points, *args = request
                if points is not None:  # args[1]: the call's threads (track and global alike)
                    scans[sid] = verifier.matcher.prepare(points, args[1], tracking=kind == "track")
                    while len(scans) > KEEP_SCANS:
                        scans.popitem(last=False)
                scan = scans.get(sid)
                if scan is None:
                    out = _Missing()
                elif kind == "track":
                    out = verifier.track(scan, *args)
                else:
                    out = verifier.global_step(scan, *args)
            else:
                raise ValueError(f"unknown request {kind!r}")
        except Exception as exc:  # told to the parent, which raises it in the caller's thread
            err = exc if isinstance(exc, MapError) else RemoteError(
                "in the map's registration process:\n" + traceback.format_exc())
            conn.send(("error", err))
            continue
        conn.send(("ok", out))
        if kind == "global":  # after the answer: the arrays of its registrations, freed, given back
            release_free_heap()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    conn = Connection(int(argv[0]))
    try:
        _serve(conn)
    finally:
        conn.close()
    return 0


if __name__ == "__main__":  # run from the package's module, so what it sends unpickles in the parent
    from bevdiffloc_core.mapping import remote

    sys.exit(remote.main())
