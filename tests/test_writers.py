"""bag_to_poses' writers: the TUM trajectory, the per-scan CSV and the pose bag."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from frames import ArithmeticEstimator, check_pose_bag, make_frames, read_tum_like_evo, run

from bevdiffloc_core import writers
from bevdiffloc_core.batch import BatchOptions


def _posed_rows(n: int = 9):
    frames = make_frames(n)
    return run(ArithmeticEstimator(), frames, BatchOptions(batch_size=4))



def test_tum_file(tmp_path):
    rows = _posed_rows()
    with writers.TumWriter(tmp_path / "p.tum") as w:
        for r in rows:
            w.write(r)
    stamps, xyz, wxyz = read_tum_like_evo(tmp_path / "p.tum")
    posed = [r for r in rows if r.ok]
    assert w.count == len(posed) == 5
    text = (tmp_path / "p.tum").read_text().splitlines()[1].split()[0]
    assert text == writers.tum_stamp(posed[0].stamp_ns) == "1.400000007"  # exact ns, not float-rounded
    np.testing.assert_allclose(stamps, [r.stamp_ns * 1e-9 for r in posed])
    np.testing.assert_allclose(xyz[:, :2], [r.pose[:2] for r in posed], rtol=0, atol=5e-7)
    yaw = 2 * np.arctan2(wxyz[:, 3], wxyz[:, 0])
    np.testing.assert_allclose(yaw, [r.pose[2] for r in posed], atol=1e-8)
    np.testing.assert_allclose(np.linalg.norm(wxyz, axis=1), 1.0)


def test_csv_has_one_row_per_scan_with_gt_errors(tmp_path):
    rows = _posed_rows()
    with writers.CsvWriter(tmp_path / "p.csv", with_gt=True) as w:
        for r in rows:
            w.write(r)
    with open(tmp_path / "p.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == len(rows) == 9
    assert list(table[0]) == writers.CSV_COLUMNS + writers.GT_COLUMNS
    assert [t["status"] for t in table] == ["buffering"] * 4 + ["pose"] * 5
    assert table[0]["reason"] == "no_tuple_yet" and table[0]["x"] == "" and table[0]["gt_x"] == "0.0"
    r, t = rows[6], table[6]
    assert float(t["x"]) == r.estimate.x and float(t["cov_x_yaw"]) == pytest.approx(0.01)
    assert float(t["cov_yaw_yaw"]) == pytest.approx(0.02) and t["tuple"] == "2;4;6" and t["in_bounds"] == "1"
    assert t["flags"] == ""  # confidence 0.75 >= the default threshold 0.5
    e_t = math.hypot(r.estimate.x - r.gt[0], r.estimate.y - r.gt[1])
    assert float(t["e_t_m"]) == pytest.approx(e_t)
    dyaw = math.degrees(abs((r.estimate.yaw - r.gt[2] + math.pi) % (2 * math.pi) - math.pi))
    assert float(t["e_yaw_deg"]) == pytest.approx(dyaw)


def test_pose_bag_readable_by_rosbags_and_mcap(tmp_path):
    rows = _posed_rows()
    posed = [r for r in rows if r.ok]
    info = {"dataset": "synth", "o": [1, 2]}
    with writers.PoseBagWriter(tmp_path / "poses", frame_id="map", map_info=info) as w:
        for r in rows:
            w.write(r)
    assert w.count == len(posed)
    check_pose_bag(tmp_path / "poses", posed, {"dataset": "synth", "o": [1, 2]})
