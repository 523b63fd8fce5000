"""KITTI odometry converter on fixtures written from the format's specification (devkit readme).

velodyne/NNNNNN.bin: little-endian float32 x, y, z, reflectance per point. times.txt: one float
(seconds) per scan. calib.txt: ``P0:`` .. ``P3:`` and ``Tr:``, 12 numbers each, 3 x 4 row-major; Tr
maps Velodyne points into cam0. poses/NN.txt: 12 numbers a line, the 3 x 4 row-major pose of cam0
at scan i in cam0 of scan 0.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from bevdiffloc_core.bags import BagReader
from bevdiffloc_core.cli import convert_kitti
from bevdiffloc_core.datasets import DatasetError
from bevdiffloc_core.datasets.kitti import KITTISequence, load_velodyne_bin, stamp_ns

T0_NS = 1_317_646_800_000_000_000  # the default --t0, 2011-10-03 13:00 UTC
TIMES = "0.000000e+00\n1.036594e-01\n2.073198e-01\n"  # KITTI writes times.txt like this

# Tr (Velodyne -> cam0): KITTI's axis change cam x = -velo y, cam y = -velo z, cam z = velo x,
# then a lever arm (0.1, -0.2, 0.3) m in cam0.
TR = "0 -1 0 0.1 0 0 -1 -0.2 1 0 0 0.3"
# P_1: cam0 turned +90 deg about its y axis (down), moved (1, 0.5, 4) m in cam0 of scan 0.
P1 = "0 0 1 1.0 0 1 0 0.5 -1 0 0 4.0"
P_IDENTITY = "1 0 0 0 0 1 0 0 0 0 1 0"
P2 = "0.955336 0 0.295520 0.3 0 1 0 0.01 -0.295520 0 0.955336 8.0"  # 0.3 rad about y, 8 m ahead
CALIB = (
    "P0: 7.1885e+02 0 6.0719e+02 0 0 7.1885e+02 1.8521e+02 0 0 0 1 0\n"
    "P1: 7.1885e+02 0 6.0719e+02 -3.8614e+02 0 7.1885e+02 1.8521e+02 0 0 0 1 0\n"
    "P2: 7.1885e+02 0 6.0719e+02 4.5388e+01 0 7.1885e+02 1.8521e+02 -1.1303e-01 0 0 1 3.7780e-03\n"
    "P3: 7.1885e+02 0 6.0719e+02 -3.3791e+02 0 7.1885e+02 1.8521e+02 2.3300e+00 0 0 1 4.9151e-03\n"
    f"Tr: {TR}\n"
)

SCANS = [
    [(10.0, 2.0, 1.0, 0.25), (-4.5, 0.125, -1.75, 0.0), (0.5, 0.5, 0.5, 1.0)],
    # the landmark at (10, 2, 1) in scan 0's frame, seen from scan 1 (worked out in the test below)
    [(-3.2, 6.4, 1.5, 0.5), (1.0, -1.0, 0.0, 0.75)],
    [(3.0, 4.0, -1.0, 0.125), (7.5, -2.25, 0.25, 0.375), (0.0, 0.0, 2.0, 0.0), (1.5, 1.5, 1.5, 0.5)],
]


def _bin(points) -> bytes:
    return b"".join(struct.pack("<4f", *p) for p in points)


def _sequence(tmp_path: Path, name="00", poses: str | None = f"{P_IDENTITY}\n{P1}\n{P2}\n") -> Path:
    root = tmp_path / "dataset" / "sequences" / name
    (root / "velodyne").mkdir(parents=True)
    for k, pts in enumerate(SCANS):
        (root / "velodyne" / f"{k:06d}.bin").write_bytes(_bin(pts))
    (root / "times.txt").write_text(TIMES)
    (root / "calib.txt").write_text(CALIB)
    if poses is not None:
        (tmp_path / "dataset" / "poses").mkdir()
        (tmp_path / "dataset" / "poses" / f"{name}.txt").write_text(poses)
    return root


def _convert(root: Path, out: Path, *extra: str):
    assert convert_kitti.main([str(root), str(out), "--no-progress", *extra]) == 0
    with BagReader(out) as r:
        return list(r), r.map_info, r.ground_truth_stamps


def test_points_intensity_stamps_and_metadata(tmp_path, capsys):
    root = _sequence(tmp_path)
    frames, info, _ = _convert(root, tmp_path / "bag")
    out = capsys.readouterr()
    assert "wrote 3 scans (frame velodyne)" in out.out and "00.txt" in out.out
    assert out.err == ""  # --no-progress: no bar
    assert len(frames) == 3
    for f, pts in zip(frames, SCANS, strict=True):
        want = np.array(pts, dtype=np.float32)
        assert f.frame_id == "velodyne" and f.error is None
        np.testing.assert_array_equal(f.points, want[:, :3])
        np.testing.assert_array_equal(f.intensity, want[:, 3])
    # exact integers: float64 seconds would be off by up to ~120 ns at 1.3e9 s
    assert [f.stamp_ns for f in frames] == [T0_NS, T0_NS + 103_659_400, T0_NS + 207_319_800]
    assert info["dataset"] == "kitti" and info["sequence"] == "00"
    assert info["map_origin"] == [0.0, 0.0, 0.0] and info["map_frame"] == "map"
    assert info["points_frame"] == "velodyne"


def test_lidar_pose_worked_out_by_hand(tmp_path):
    frames, _, gt = _convert(_sequence(tmp_path), tmp_path / "bag")
    assert len(gt) == 3
    # Scan 0: P_0 = I, so the Velodyne pose is Tr^-1 Tr = I (the map frame is scan 0's Velodyne frame).
    np.testing.assert_allclose(frames[0].pose, np.eye(4), atol=1e-9)
    # Scan 1 by hand. Tr v = (-vy, -vz, vx) + t, t = (0.1, -0.2, 0.3); Tr^-1 c = (cz, -cx, -cy) of c - t.
    # Rotation Tr^-1 R_P Tr: v -> (-vy, -vz, vx) -> R_P (X, Y, Z) = (Z, Y, -X) = (vx, -vz, vy)
    #   -> (cz, -cx, -cy) = (vy, -vx, vz): a -90 deg turn about z, z stays up.
    # Translation R^T (R_P t + p - t): R_P t = (0.3, -0.2, -0.1); + (1, 0.5, 4) - t = (1.2, 0.5, 3.6)
    #   -> (3.6, -1.2, -0.5).
    want = np.array([[0.0, 1.0, 0.0, 3.6], [-1.0, 0.0, 0.0, -1.2], [0.0, 0.0, 1.0, -0.5], [0, 0, 0, 1]])
    np.testing.assert_allclose(frames[1].pose, want, atol=1e-6)
    # so scan 1's point (-3.2, 6.4, 1.5) is the landmark scan 0 sees at (10, 2, 1)
    p = frames[1].pose @ np.array([*frames[1].points[0].astype(np.float64), 1.0])
    np.testing.assert_allclose(p[:3], frames[0].points[0], atol=1e-5)
    # scan 2: P turned 0.3 rad about cam y (down) -> -0.3 rad about the Velodyne's z; x forward ~ 8 m
    R2 = frames[2].pose[:3, :3]
    assert np.arctan2(R2[1, 0], R2[0, 0]) == pytest.approx(-0.3, abs=1e-5)
    np.testing.assert_allclose(R2[:, 2], [0, 0, 1], atol=1e-6)


def test_t0_option_and_sqlite3(tmp_path):
    frames, info, _ = _convert(_sequence(tmp_path), tmp_path / "bag", "--t0", "0.5", "--storage", "sqlite3")
    assert [f.stamp_ns for f in frames] == [500_000_000, 603_659_400, 707_319_800]
    assert info["t0"] == "0.5"
    assert stamp_ns("1317646800.0", "1.036594e-01") == 1_317_646_800_103_659_400


def test_sequence_without_poses_has_no_ground_truth(tmp_path, capsys):
    root = _sequence(tmp_path, name="11", poses=None)
    frames, info, gt = _convert(root, tmp_path / "bag")
    assert "note: sequence 11 has no poses file" in capsys.readouterr().out
    assert len(frames) == 3 and all(f.pose is None for f in frames)
    assert len(gt) == 0 and info["sequence"] == "11" and info["ground_truth"] == "none"


def test_explicit_poses_and_calib_files(tmp_path):
    root = _sequence(tmp_path, poses=None)
    (tmp_path / "p.txt").write_text(f"{P_IDENTITY}\n{P1}\n{P2}\n")
    (root / "calib.txt").unlink()
    (tmp_path / "c.txt").write_text(CALIB)
    args = ["--poses", str(tmp_path / "p.txt"), "--calib", str(tmp_path / "c.txt")]
    frames, _, gt = _convert(root, tmp_path / "bag", *args)
    assert len(gt) == 3
    np.testing.assert_allclose(frames[1].pose[:3, 3], [3.6, -1.2, -0.5], atol=1e-6)


def test_progress_bar_by_default(tmp_path, capsys):
    assert convert_kitti.main([str(_sequence(tmp_path)), str(tmp_path / "bag")]) == 0
    assert "3/3" in capsys.readouterr().err


# ------------------------------------------------------------------ malformed input


def _fails(tmp_path, root, match, capsys, *extra):
    out = tmp_path / "out"
    assert convert_kitti.main([str(root), str(out), "--no-progress", *extra]) == 2
    err = capsys.readouterr().err
    assert match in err, err
    assert err.startswith("convert_kitti: error: ")
    assert not out.exists() and not any(p.name.startswith(".out") for p in tmp_path.iterdir())


def test_missing_scan_for_a_times_line(tmp_path, capsys):
    root = _sequence(tmp_path)
    (root / "velodyne" / "000002.bin").unlink()
    _fails(tmp_path, root, f"{root / 'velodyne' / '000002.bin'}: missing; {root / 'times.txt'}:3", capsys)


def test_truncated_scan(tmp_path, capsys):
    root = _sequence(tmp_path)
    path = root / "velodyne" / "000001.bin"
    path.write_bytes(_bin(SCANS[1])[:-3])
    _fails(tmp_path, root, f"{path}: 29 bytes is not a multiple of the 16-byte point record", capsys)
    with pytest.raises(DatasetError, match="16-byte"):
        load_velodyne_bin(path)


def test_times_and_scan_count_differ(tmp_path, capsys):
    root = _sequence(tmp_path)
    (root / "velodyne" / "000003.bin").write_bytes(_bin(SCANS[0]))
    _fails(tmp_path, root, f"{root / 'times.txt'}: 3 lines but {root / 'velodyne'} has 4 .bin scans", capsys)


def test_bad_times(tmp_path, capsys):
    root = _sequence(tmp_path)
    times = root / "times.txt"
    times.write_text("0.0\n0.2\n0.1\n")
    _fails(tmp_path, root, f"{times}:3: 0.1 s is not after", capsys)
    times.write_text("0.0\nabc\n0.2\n")
    _fails(tmp_path, root, f"{times}:2: 'abc' is not a number", capsys)
    times.write_text("0.0\n\n0.2\n")
    _fails(tmp_path, root, f"{times}:2: empty line", capsys)


def test_bad_poses(tmp_path, capsys):
    root = _sequence(tmp_path)
    poses = tmp_path / "dataset" / "poses" / "00.txt"
    poses.write_text(f"{P_IDENTITY}\n{P1}\n")
    _fails(tmp_path, root, f"{poses}: 2 poses but the sequence has 3 scans", capsys)
    poses.write_text(f"{P_IDENTITY}\n{P1} 7\n{P2}\n")
    _fails(tmp_path, root, f"{poses}:2: pose has 13 numbers, expected 12", capsys)
    poses.write_text(f"{P_IDENTITY}\n{P1}\n0 0 0 1 0 0 0 2 0 0 0\n")
    _fails(tmp_path, root, f"{poses}:3: pose has 11 numbers, expected 12", capsys)
    poses.write_text(f"{P_IDENTITY}\n{P1}\n0 0 0 1 0 0 0 2 0 0 0 x\n")
    _fails(tmp_path, root, f"{poses}:3: pose: could not convert", capsys)
    poses.write_text(f"{P_IDENTITY}\n{P1}\n0 0 0 1 0 0 0 2 0 0 0 3\n")
    _fails(tmp_path, root, f"{poses}:3: pose: the left 3 x 3 block is not a rotation", capsys)
    _fails(tmp_path, root, f"{tmp_path / 'nope.txt'}: poses file not found", capsys,
           "--poses", str(tmp_path / "nope.txt"))


def test_bad_calib(tmp_path, capsys):
    root = _sequence(tmp_path)
    calib = root / "calib.txt"
    calib.write_text(CALIB.replace(f"Tr: {TR}\n", ""))
    _fails(tmp_path, root, f"{calib}: no 'Tr:' line", capsys)
    calib.write_text(CALIB.replace(f"Tr: {TR}", "Tr: 0 -1 0 0.1 0 0 -1 -0.2 1 0 0"))
    _fails(tmp_path, root, f"{calib}:5: Tr has 11 numbers, expected 12", capsys)
    calib.unlink()
    _fails(tmp_path, root, f"{calib}: file not found; the LiDAR poses need Tr", capsys)


def test_missing_times_or_velodyne_folder(tmp_path, capsys):
    root = _sequence(tmp_path)
    (root / "times.txt").unlink()
    _fails(tmp_path, root, f"{root / 'times.txt'}: file not found", capsys)
    for p in (root / "velodyne").iterdir():
        p.unlink()
    (root / "velodyne").rmdir()
    _fails(tmp_path, root, f"{root / 'velodyne'}: folder not found", capsys)
    _fails(tmp_path, tmp_path / "nowhere", "sequence folder not found", capsys)


def test_reader_checks_everything_before_the_first_frame(tmp_path):
    root = _sequence(tmp_path)
    (root / "velodyne" / "000002.bin").write_bytes(b"\x00" * 17)
    with pytest.raises(DatasetError, match="000002.bin: 17 bytes"):
        KITTISequence(root)


def test_help_exits_zero(capsys):
    with pytest.raises(SystemExit) as exc:
        convert_kitti.main(["--help"])
    assert exc.value.code == 0
    assert "2011-10-03" in capsys.readouterr().out


def test_bad_t0_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        convert_kitti.main([str(_sequence(tmp_path)), str(tmp_path / "out"), "--t0", "soon"])
    assert exc.value.code == 2
    assert "'soon' is not a number of seconds" in capsys.readouterr().err
