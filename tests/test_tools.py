"""Report tools (tools/): each run on a tiny synthetic benchmark."""

from __future__ import annotations

import numpy as np
import pytest

from bevdiffloc_core.cli import make_benchmark
from bevdiffloc_core.evaluate import write_frame_csv
from tools import direction_split

FRAMES = 9  # frames per sequence


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("tools") / "synth"
    assert make_benchmark.main(["--out", str(out), "--town-size", "200", "--length", "150", "--max-frames",
                                str(FRAMES), "--n-train", "1", "--n-test", "1", "--vehicles", "1",
                                "--min-opposite", "0", "--no-progress"]) == 0
    return out


def test_direction_split_row_and_main(bench, tmp_path, capsys):
    flags = {"test_00": np.array([False, False, True, True])}
    rows = [{"sequence": "test_00", "index": k, "e_t": t, "e_y_deg": y}
            for k, (t, y) in enumerate([(1.0, 1.0), (3.0, 1.0), (1.0, 10.0), (50.0, 1.0)])]
    csv_path = write_frame_csv(tmp_path / "frames.csv", rows)
    assert direction_split.split_rows(csv_path, flags) == (
        "| frames.csv | 4 | 50.0 % | 50.0 / 0.0 | 2.0 / 25.5 | 1.0 / 5.5 | 100.0 / 50.0 | 100.0 / 50.0 |")
    with pytest.raises(ValueError, match="not a test frame"):
        direction_split.split_rows(csv_path, {"test_00": np.zeros(2, dtype=bool)})
    # end to end on the tiny benchmark: its protocol's flags for test_00
    real = direction_split.protocol_flags(bench / "benchmark.json")
    assert set(real) == {"test_00"} and len(real["test_00"]) == FRAMES
    assert direction_split.main(["--benchmark", str(bench / "benchmark.json"), str(csv_path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("| per-frame file |") and out[2].startswith("| frames.csv | 4 | ")
    assert direction_split.main(["--benchmark", str(tmp_path / "none.json"), str(csv_path)]) == 2
    assert "benchmark manifest" in capsys.readouterr().err

