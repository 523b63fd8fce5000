"""NCLT converter on fixtures written in the real byte formats (REFERENCE §8, §9)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from bevdiffloc_core.bags import BagReader
from bevdiffloc_core.cli import convert_nclt
from bevdiffloc_core.datasets.nclt import (
    RECORD,
    NCLTSequence,
    body_to_velodyne_matrix,
    decode_records,
    load_sync_bin,
)
from bevdiffloc_core.geometry import euler_to_matrix, yaw_of

U0 = 1326030975000000  # µs


def _raw(m: float) -> int:
    return int(round((m + 100.0) / 0.005))


def _records(points, intensity=0, laser=0) -> bytes:
    return b"".join(struct.pack("<HHHBB", _raw(x), _raw(y), _raw(z), intensity, laser) for x, y, z in points)


def _gt_line(u, x, y, z, r, p, yw) -> str:
    return f"{u},{x},{y},{z},{r},{p},{yw}\n"


def _session(tmp_path: Path, scans: dict[int, bytes], gt_lines: list[str], name="2012-02-12") -> Path:
    root = tmp_path / name
    (root / "velodyne_sync").mkdir(parents=True)
    for u, data in scans.items():
        (root / "velodyne_sync" / f"{u}.bin").write_bytes(data)
    (root / f"groundtruth_{name}.csv").write_text("".join(gt_lines))
    return root


def test_hand_written_record_bytes():
    # x = 22000 * 0.005 - 100 = 10, y = 19000 * 0.005 - 100 = -5, z = 20400 * 0.005 - 100 = 2
    data = bytes(
        [0xF0, 0x55, 0x38, 0x4A, 0xB0, 0x4F, 50, 3]
    )  # 22000 = 0x55F0, 19000 = 0x4A38, 20400 = 0x4FB0
    xyz, inten = decode_records(np.frombuffer(data, dtype=RECORD))
    np.testing.assert_allclose(xyz, [[10.0, -5.0, 2.0]], atol=1e-5)
    assert inten.tolist() == [50.0]


def test_heading_north_wall_lands_where_the_pose_says(tmp_path):
    # body 100 m north, 50 m east, 2 m up (z = -2, NED), heading north; NaN row between
    gt = [
        _gt_line(U0, 100.0, 50.0, -2.0, 0, 0, 0),
        "1326030975010000,nan,nan,nan,nan,nan,nan\n",
        _gt_line(U0 + 20_000, 100.0, 50.0, -2.0, 0, 0, 0),
    ]
    wall = [(10.0, -3.0, 0.0), (10.0, 0.0, -1.5), (10.0, 4.0, 1.0)]  # FRD: 10 m ahead, right +, down +
    root = _session(tmp_path, {U0 + 5000: _records(wall, 9)}, gt)
    seq = NCLTSequence(root)
    (f,) = list(seq)
    assert seq.nan_rows == 1 and f.frame_id == "body" and f.stamp_ns == (U0 + 5000) * 1000
    assert yaw_of(f.pose) == pytest.approx(np.pi / 2, abs=1e-9)
    np.testing.assert_allclose(f.pose[:3, 3], [50.0, 100.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(f.points, np.array(wall) * [1, -1, -1], atol=1e-4)
    world = f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3]
    np.testing.assert_allclose(world, [[47, 110, 2], [50, 110, 3.5], [54, 110, 1]], atol=1e-4)
    np.testing.assert_array_equal(f.intensity, [9, 9, 9])


def test_slerp_across_nan_rows_not_nearest_neighbour(tmp_path):
    gt = [
        _gt_line(U0, 0, 0, 0, 0, 0, 0.0),
        "1326030975005000,nan,nan,nan,nan,nan,nan\n",
        _gt_line(U0 + 20_000, 2.0, 0, 0, 0, 0, 0.4),
    ]
    root = _session(tmp_path, {U0 + 6_000: _records([(1.0, 0.0, 0.0)])}, gt)
    (f,) = list(NCLTSequence(root))
    # 30 % of the way: north 0.6 m; NED yaw 0.12 -> ENU yaw pi/2 - 0.12 (nearest neighbour would say pi/2)
    np.testing.assert_allclose(f.pose[:3, 3], [0.0, 0.6, 0.0], atol=1e-9)
    assert yaw_of(f.pose) == pytest.approx(np.pi / 2 - 0.12, abs=1e-9)


def test_velodyne_extrinsic_option(tmp_path):
    gt = [_gt_line(U0, 5.0, 7.0, 0, 0.01, 0.02, 0.3), _gt_line(U0 + 20_000, 5.0, 7.0, 0, 0.01, 0.02, 0.3)]
    pts = [(3.0, 1.0, -0.5)]
    root = _session(tmp_path, {U0 + 10_000: _records(pts)}, gt)
    (f,) = list(NCLTSequence(root, velodyne_extrinsic=True))
    assert f.frame_id == "velodyne"
    # Independent path: NED point = T_body · T_body_velodyne · p, ENU = (y, x, -z).
    T_body = np.eye(4)
    T_body[:3, :3], T_body[:3, 3] = euler_to_matrix(0.01, 0.02, 0.3), [5.0, 7.0, 0.0]
    p = T_body @ body_to_velodyne_matrix() @ np.array([*pts[0], 1.0])
    world = f.pose[:3, :3] @ f.points[0].astype(np.float64) + f.pose[:3, 3]
    np.testing.assert_allclose(world, [p[1], p[0], -p[2]], atol=1e-4)
    np.testing.assert_allclose(body_to_velodyne_matrix()[:3, 3], [0.002, -0.004, -0.957])


def _packet(utime: int, points) -> bytes:
    return struct.pack("<4HIQ4x", 44444, 44444, 44444, 44444, len(points), utime) + _records(points)


def _hits_file(path: Path, n_packets=20, per_rev=8, start_deg=112.5):
    """Packets of 4 hits at 10 m, azimuth stepping 45 deg: 2 partial + 2 full sweeps + 2 partial."""
    out, expect = [], []
    for k in range(n_packets):
        a = np.radians(start_deg + k * 360.0 / per_rev)
        pts = [(10 * np.cos(a), 10 * np.sin(a), z) for z in (-1.0, 0.0, 1.0, 2.0)]
        out.append(_packet(U0 + k * 12_500, pts))
        expect.append(pts)
    path.write_bytes(b"".join(out))
    return expect


def test_hits_cut_into_sweeps_at_the_azimuth_wrap(tmp_path, capsys):
    root = tmp_path / "2012-02-19"
    root.mkdir()
    expect = _hits_file(root / "velodyne_hits.bin")
    (tmp_path / "groundtruth_2012-02-19.csv").write_text(
        _gt_line(U0, 0, 0, 0, 0, 0, 0) + _gt_line(U0 + 300_000, 3.0, 0, 0, 0, 0, 0)
    )
    out = tmp_path / "bag"
    assert convert_nclt.main([str(root), str(out)]) == 0
    captured = capsys.readouterr()
    assert "wrote 2 scans (hits, frame body)" in captured.out
    assert "2012-02-19: 2 scans," in captured.err  # the progress (a plain line: stderr is no terminal)
    assert convert_nclt.main([str(root), str(tmp_path / "quiet"), "--no-progress"]) == 0
    assert capsys.readouterr().err == ""
    with BagReader(out) as r:
        frames = list(r)
        assert r.map_info["dataset"] == "nclt" and r.map_info["map_origin"] == [0.0, 0.0, 0.0]
    # packets 0, 1 (112.5, 157.5 deg) are a partial sweep; 2..9 and 10..17 full; 18, 19 partial
    assert [f.stamp_ns for f in frames] == [(U0 + 2 * 12_500) * 1000, (U0 + 10 * 12_500) * 1000]
    for f, first in zip(frames, (2, 10), strict=True):
        want = np.array([p for k in range(first, first + 8) for p in expect[k]]) * [1, -1, -1]
        np.testing.assert_allclose(f.points, want, atol=0.003)  # 5 mm quantisation
        np.testing.assert_allclose(f.pose[:3, 3], [0.0, (f.stamp_ns / 1000 - U0) * 1e-5, 0.0], atol=1e-9)


# ------------------------------------------------------------------ malformed input


def _fails(tmp_path, argv, match, capsys):
    out = tmp_path / "out"
    assert convert_nclt.main([*argv, str(out)]) == 2
    err = capsys.readouterr().err
    assert match in err, err
    assert not out.exists() and not any(p.name.startswith(".out") for p in tmp_path.iterdir())


def _good(tmp_path):
    gt = [_gt_line(U0, 0, 0, 0, 0, 0, 0), _gt_line(U0 + 100_000, 1, 0, 0, 0, 0, 0)]
    return _session(tmp_path, {U0 + 1000: _records([(1, 2, 3)]), U0 + 2000: _records([(1, 2, 3)])}, gt)


def test_wrong_record_size(tmp_path, capsys):
    root = _good(tmp_path)
    (root / "velodyne_sync" / f"{U0 + 2000}.bin").write_bytes(_records([(1, 2, 3)])[:-1] + b"\x00\x00\x00")
    _fails(tmp_path, [str(root)], f"{U0 + 2000}.bin: 10 bytes is not a multiple of the 8-byte", capsys)
    with pytest.raises(ValueError, match="8-byte"):
        load_sync_bin(root / "velodyne_sync" / f"{U0 + 2000}.bin")


def test_bad_groundtruth(tmp_path, capsys):
    root = _good(tmp_path)
    gt = root / "groundtruth_2012-02-12.csv"
    gt.write_text(_gt_line(U0, 0, 0, 0, 0, 0, 0) + "1,2,3\n")
    _fails(tmp_path, [str(root)], "groundtruth_2012-02-12.csv:2: 3 columns, expected 7", capsys)
    gt.write_text(
        _gt_line(U0, 0, 0, 0, 0, 0, 0)
        + _gt_line(U0 + 10, 0, 0, 0, 0, 0, 0)
        + _gt_line(U0 + 5, 0, 0, 0, 0, 0, 0)
    )
    _fails(tmp_path, [str(root)], "groundtruth_2012-02-12.csv:3: utime", capsys)
    gt.write_text(_gt_line(U0, 0, 0, 0, 0, 0, 0) + _gt_line(U0 + 10, "zz", 0, 0, 0, 0, 0))
    _fails(tmp_path, [str(root)], "groundtruth_2012-02-12.csv:2: could not convert", capsys)
    gt.unlink()
    _fails(tmp_path, [str(root)], "no groundtruth_2012-02-12.csv found", capsys)


def test_bad_hits_and_empty_session(tmp_path, capsys):
    root = tmp_path / "2012-03-31"
    root.mkdir()
    (tmp_path / "groundtruth_2012-03-31.csv").write_text(
        _gt_line(U0, 0, 0, 0, 0, 0, 0) + _gt_line(U0 + 300_000, 3.0, 0, 0, 0, 0, 0)
    )
    _fails(tmp_path, [str(root)], "neither velodyne_sync/ nor velodyne_hits.bin", capsys)
    _hits_file(root / "velodyne_hits.bin")
    data = (root / "velodyne_hits.bin").read_bytes()
    (root / "velodyne_hits.bin").write_bytes(data[:-5])
    _fails(tmp_path, [str(root)], "declares 4 hits but the file ends after 3: truncated", capsys)
    bad = bytearray(data)
    bad[56:58] = b"\x00\x00"  # magic of the second packet (24 + 32 bytes per packet)
    (root / "velodyne_hits.bin").write_bytes(bytes(bad))
    _fails(tmp_path, [str(root)], "bad packet magic [0, 44444, 44444, 44444] at byte 56", capsys)
    (root / "velodyne_hits.bin").unlink()
    (root / "velodyne_sync").mkdir()
    _fails(tmp_path, [str(root)], "velodyne_sync: no <utime>.bin scans", capsys)


def test_help_exits_zero():
    with pytest.raises(SystemExit) as exc:
        convert_nclt.main(["--help"])
    assert exc.value.code == 0
