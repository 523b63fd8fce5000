"""bevdiffloc_ros.procs: a SIGTERM to a process that started children stops them too."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

PARENT = """
import sys, time
from bevdiffloc_ros.procs import start_process, stop_process
# the child takes SIGINT whatever it inherited (a job started with & in a shell without job control
# ignores it, and stop_process would then wait 10 s before its SIGTERM), then says so on the stdout it
# shares with this parent
child = start_process([sys.executable, "-c", "import signal, time; "
                       "signal.signal(signal.SIGINT, signal.default_int_handler); "
                       "print('ready', flush=True); time.sleep(120)"])
try:  # the pid is told from inside the try: a SIGTERM right after it must find the finally armed
    print(child.pid, flush=True)
    time.sleep(120)
finally:
    stop_process(child)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by init) counts as gone
    with open(f"/proc/{pid}/stat") as fh:
        return fh.read().split(") ")[-1][0] != "Z"


def test_a_sigterm_to_the_parent_stops_the_child_it_started():
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True)
    lines = {parent.stdout.readline().strip() for _ in range(2)}  # the child's pid and its "ready"
    assert "ready" in lines
    child = int((lines - {"ready"}).pop())
    assert _alive(child)
    parent.send_signal(signal.SIGTERM)
    assert parent.wait(timeout=60) == 128 + signal.SIGTERM  # SystemExit, after its finally ran
    deadline = time.monotonic() + 30.0
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child), "the child outlived its parent's SIGTERM"
