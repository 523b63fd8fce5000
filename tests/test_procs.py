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
child = start_process([sys.executable, "-c", "import time; time.sleep(120)"])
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
    child = int(parent.stdout.readline())
    assert _alive(child)
    parent.send_signal(signal.SIGTERM)
    assert parent.wait(timeout=30) == 128 + signal.SIGTERM  # SystemExit, after its finally ran
    deadline = time.monotonic() + 10.0
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child), "the child outlived its parent's SIGTERM"
