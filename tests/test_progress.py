"""``bevdiffloc_core.progress``: a tqdm bar on a terminal, a plain line every few seconds elsewhere.

The line rate is checked with an injected clock (no sleeping); the end-to-end check runs
``bag_to_poses`` as a process with stderr on a pipe, on a small bag and a random-init tiny checkpoint.
"""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from frames import make_frames, tiny_checkpoint_at, write_bag

from bevdiffloc_core.progress import LineProgress, progress

ROOT = Path(__file__).resolve().parents[1]


class Clock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class TtyStream(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_pipe_gets_at_most_one_line_a_period_and_a_final_line():
    clock, out = Clock(), io.StringIO()
    bar = progress(range(1010), desc="bag_to_poses test_00", unit="scan", stream=out, clock=clock,
                   period_s=5.0)
    assert isinstance(bar, LineProgress) and bar.total == 1010
    for _ in bar:
        clock.t += 0.125  # 126.25 s in all
    text = out.getvalue()
    assert "\r" not in text and text.endswith("\n")
    lines = text.splitlines()
    assert len(lines) == 25 + 1  # one every 5 s, and the final one
    assert lines[0] == "bag_to_poses test_00: 40/1010 scans (4 %), 5 s, 8.0 scans/s"
    assert lines[-2] == "bag_to_poses test_00: 1000/1010 scans (99 %), 125 s, 8.0 scans/s"
    assert lines[-1] == "bag_to_poses test_00: 1010/1010 scans (100 %), 126 s, 8.0 scans/s"
    assert bar.n == 1010 and bar.closed


def test_updates_by_hand_postfix_description_and_context_manager():
    clock, out = Clock(), io.StringIO()
    with progress(total=None, desc="replay", unit="msg", stream=out, clock=clock) as bar:
        for _ in range(30):
            bar.update(2)
            bar.set_postfix(loss=0.123456, lr="1.00e-03")
            clock.t += 1.0
    lines = out.getvalue().splitlines()
    # updates at t = 0, 1, ..., 29 s: lines at 5, 10, 15, 20, 25 s, then the final one at 30 s
    assert len(lines) == 6
    assert lines[0] == "replay: 12 msgs, 5 s, 2.4 msgs/s, loss=0.123, lr=1.00e-03"
    assert lines[-1].startswith("replay: 60 msgs, 30 s, 2.0 msgs/s")
    bar.close()  # twice: no second final line
    assert len(out.getvalue().splitlines()) == 6

    out = io.StringIO()
    bar = progress(total=10, desc="a", unit="batch", stream=out, clock=clock)
    bar.set_description("b")
    bar.set_postfix_str("x=1")
    bar.update(4)
    bar.close()
    assert out.getvalue() == "b: 4/10 batches (40 %), 0 s, 0.0 batches/s, x=1\n"


def test_final_line_only_when_something_was_counted_and_resumed_rate():
    clock, out = Clock(), io.StringIO()
    progress(total=5, desc="empty", stream=out, clock=clock).close()
    for _ in progress([], desc="none", stream=out, clock=clock):
        pass
    assert out.getvalue() == ""
    bar = progress(range(50, 100), desc="stage", unit="step", initial=50, total=100, stream=out, clock=clock)
    for _ in bar:
        clock.t += 0.2
    assert out.getvalue().splitlines()[-1] == "stage: 100/100 steps (100 %), 10 s, 5.0 steps/s"


def test_a_transient_bar_without_a_terminal_is_silent_unless_it_lasted():
    clock, out = Clock(), io.StringIO()
    for _ in progress(range(10), desc="short", leave=False, stream=out, clock=clock):
        clock.t += 0.1
    assert out.getvalue() == ""
    for _ in progress(range(10), desc="long", leave=False, stream=out, clock=clock):
        clock.t += 1.0
    assert out.getvalue().splitlines() == ["long: 5/10 it (50 %), 5 s, 1.0 it/s",
                                           "long: 10/10 it (100 %), 10 s, 1.0 it/s"]


def test_disabled_writes_nothing_either_way():
    for stream in (io.StringIO(), TtyStream()):
        clock = Clock()
        bar = progress(range(100), desc="x", disable=True, stream=stream, clock=clock)
        assert list(bar) == list(range(100))
        bar.update(5)
        bar.set_postfix(a=1)
        bar.close()
        clock.t += 100
        assert stream.getvalue() == ""


def test_a_terminal_gets_a_tqdm_bar():
    from tqdm import tqdm

    stream = TtyStream()
    bar = progress(range(20), desc="tty", unit="scan", stream=stream, leave=True)
    assert isinstance(bar, tqdm)
    assert sum(1 for _ in bar) == 20
    assert "\r" in stream.getvalue() and "tty" in stream.getvalue()


def test_default_stream_is_stderr_at_call_time(capsys):
    bar = progress(total=3, desc="default")
    bar.update(3)
    bar.close()
    err = capsys.readouterr().err
    assert err.startswith("default: 3/3 it (100 %), ") and err.count("\n") == 1 and err.endswith("\n")


# --------------------------------------------------------------------------- a real tool, stderr on a pipe


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    return tiny_checkpoint_at(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


def test_bag_to_poses_on_a_pipe_writes_plain_lines(tmp_path, tiny_checkpoint, capsys):
    """The tool's own stderr when it is not a terminal (pytest's capture, as a pipe or a log file)."""
    from bevdiffloc_core.cli import bag_to_poses

    bags = [write_bag(tmp_path / f"drive_{k}", make_frames(12)) for k in range(3)]
    args = [*map(str, bags), "--checkpoint", str(tiny_checkpoint), "--threads", "1", "--batch-size", "4"]
    assert bag_to_poses.main([*args, "--out", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = [line for line in err.splitlines() if line.startswith("drive_")]
    assert [line.split(":")[0] for line in lines if "12/12 scans (100 %)" in line] == [
        "drive_0", "drive_1", "drive_2"]  # each bag's final line
    assert len(err.splitlines()) <= 12, err  # a few lines, not one per update

    assert bag_to_poses.main([*args, "--out", str(tmp_path / "quiet"), "--no-progress"]) == 0
    quiet = capsys.readouterr().err
    assert "scans (" not in quiet and (tmp_path / "quiet" / "drive_2" / "poses.csv").is_file()
