"""Oxford Radar RobotCar converter on fixtures written in the real byte formats (REFERENCE §7, §9)."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from bevdiffloc_core.bags import BagReader
from bevdiffloc_core.cli import convert_oxford
from bevdiffloc_core.datasets import DatasetError
from bevdiffloc_core.datasets.oxford import (
    OXFORD_EXTRINSICS,
    OxfordSequence,
    extrinsic_matrix,
    load_velodyne_png,
)
from bevdiffloc_core.geometry import euler_to_matrix, inv_se3, yaw_of

HEADER = (
    "timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
    "velocity_north,velocity_east,velocity_down,roll,pitch,yaw\n"
)
E0, N0 = 620000.0, 5735000.0  # the converter's default origin
ZERO = ["0"] * 6
T0 = 1547131046000000  # µs


def _png_bytes(rows: list[list[int]]) -> bytes:
    """8-bit grayscale PNG from rows of ints, encoded by hand (filter type 0 on every row)."""
    h, w = len(rows), len(rows[0])

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    raw = b"".join(b"\x00" + bytes(r) for r in rows)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
    )


def _hand_png_rows() -> list[list[int]]:
    """Four firings (columns), bytes written by hand from the REFERENCE §7 layout."""
    rows = [[0] * 4 for _ in range(106)]
    # column 0: azimuth 90.00 deg = 9000 = 0x2328; laser 8 (elevation 0) range 5000 = 0x1388 -> 10 m
    rows[96][0], rows[97][0] = 0x28, 0x23
    rows[32 + 16][0], rows[33 + 16][0] = 0x88, 0x13
    rows[8][0] = 77
    # column 1: azimuth 0; laser 31 (elevation 0.5353) range 2500 = 0x09C4 -> 5 m
    rows[32 + 62][1], rows[33 + 62][1] = 0xC4, 0x09
    rows[31][1] = 12
    # column 2: azimuth 45.00 deg = 4500 = 0x1194; laser 0 (elevation -0.1862) range 5000 -> 10 m
    rows[96][2], rows[97][2] = 0x94, 0x11
    rows[32][2], rows[33][2] = 0x88, 0x13
    rows[0][2] = 200
    # column 3: laser 5 range 400 = 0x0190 -> 0.8 m, under the 1 m minimum: dropped
    rows[32 + 10][3], rows[33 + 10][3] = 0x90, 0x01
    for r in range(98, 106):  # int64 LE µs stamp per column (unused by the decoder)
        rows[r] = [(T0 >> (8 * (r - 98))) & 0xFF] * 4
    return rows


# Expected points (sensor frame, z down) worked out by hand from x = sin(az) r cos(el),
# y = -cos(az) r cos(el), z = r sin(el) - 0.090805:
HAND_PNG_POINTS = np.array(
    [
        [10.0, 0.0, -0.090805],  # az 90, el 0, r 10
        [0.0, -4.300578191265666, 2.459690485353802],  # az 0, el 0.5353, r 5: -5 cos(.5353), 5 sin(.5353) - h
        [6.948843040933169, -6.94884304093317, -1.9420642430422361],  # az 45, el -0.1862, r 10
    ]
)
HAND_PNG_INTENSITY = np.array([77.0, 12.0, 200.0])


def _ins_row(t_us, north, east, down, roll, pitch, yaw):
    return (
        f"{t_us},INS_SOLUTION_GOOD,51.76,-1.26,110.0,{N0 + north:.4f},{E0 + east:.4f},{down},30U,"
        f"0.0,0.0,0.0,{roll},{pitch},{yaw}\n"
    )


def _write_bin(path: Path, xyz: np.ndarray, intensity: np.ndarray) -> None:
    planar = np.concatenate([np.asarray(xyz, "<f4").T, np.asarray(intensity, "<f4")[None]])
    path.write_bytes(planar.astype("<f4").tobytes())  # x..., y..., z..., i...


def _sequence(
    root: Path, scans: dict[int, tuple], ins_rows: list[str], sensor="velodyne_left", timestamps=True
) -> Path:
    (root / sensor).mkdir(parents=True, exist_ok=True)
    (root / "gps").mkdir(exist_ok=True)
    for t, (xyz, inten) in scans.items():
        _write_bin(root / sensor / f"{t}.bin", xyz, inten)
    if timestamps:
        (root / f"{sensor}.timestamps").write_text("".join(f"{t} 1\n" for t in sorted(scans)))
    (root / "gps" / "ins.csv").write_text(HEADER + "".join(ins_rows))
    return root


def _identity_extrinsics():
    return {"ins": ZERO, "velodyne_left": ZERO, "velodyne_right": ZERO}


WALL = np.array([[10.0, -2.0, 0.5], [10.0, 0.0, 0.0], [10.0, 3.0, -1.0], [0.0, 5.0, 2.0]], np.float32)


def test_hand_written_png_matches_the_formula(tmp_path):
    p = tmp_path / "1.png"
    p.write_bytes(_png_bytes(_hand_png_rows()))
    xyz, inten = load_velodyne_png(p)
    np.testing.assert_allclose(xyz, HAND_PNG_POINTS, atol=1e-5)
    np.testing.assert_array_equal(inten, HAND_PNG_INTENSITY)


def test_heading_north_is_enu_yaw_plus_90_and_wall_lands_where_the_pose_says(tmp_path):
    # Vehicle 100 m north and 50 m east of the origin, heading north (NED yaw 0), level.
    t = T0 + 200_000
    rows = [_ins_row(T0, 100.0, 50.0, -3.0, 0, 0, 0), _ins_row(T0 + 400_000, 100.0, 50.0, -3.0, 0, 0, 0)]
    root = _sequence(tmp_path / "seq", {t: (WALL, np.arange(4.0))}, rows)
    seq = OxfordSequence(root, extrinsics=_identity_extrinsics())
    (f,) = list(seq)
    assert f.frame_id == "velodyne_left" and f.stamp_ns == t * 1000
    assert yaw_of(f.pose) == pytest.approx(np.pi / 2, abs=1e-9)
    np.testing.assert_allclose(f.pose[:3, 3], [50.0, 100.0, 3.0], atol=1e-9)  # ENU, up = -down
    # z-up sensor frame: (x, -y, -z)
    np.testing.assert_allclose(f.points, WALL * [1, -1, -1], atol=1e-6)
    world = f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3]
    # 10 m forward = 10 m north; +y (right, FRD) = east; +z (down) = lower
    expect = np.array([[50 - 2, 110, 2.5], [50, 110, 3], [53, 110, 4], [55, 100, 1]])
    np.testing.assert_allclose(world, expect, atol=1e-4)
    np.testing.assert_array_equal(f.intensity, np.arange(4.0, dtype=np.float32))


def test_heading_east_default_extrinsics_and_interpolation(tmp_path):
    # INS from heading north-east-ish to east, 20 ms apart (50 Hz); scan halfway.
    rows = [
        _ins_row(T0, 0.0, 0.0, 0.0, 0.01, -0.02, 1.50),
        _ins_row(T0 + 20_000, 0.2, 0.4, 0.0, 0.01, -0.02, 1.54),
    ]
    t = T0 + 10_000
    root = _sequence(tmp_path / "seq", {t: (WALL, np.zeros(4))}, rows)
    (f,) = list(OxfordSequence(root))
    # Independent path: NED point = INS(t) · inv(T_ins) · T_vel · p_sensor, then ENU (e, n, -d).
    T_ins_world = np.eye(4)
    T_ins_world[:3, :3] = euler_to_matrix(0.01, -0.02, 1.52)  # same roll/pitch: slerp = yaw average
    T_ins_world[:3, 3] = [0.1, 0.2, 0.0]
    G = inv_se3(extrinsic_matrix(OXFORD_EXTRINSICS["ins"])) @ extrinsic_matrix(
        OXFORD_EXTRINSICS["velodyne_left"]
    )
    p_ned = (T_ins_world @ G @ np.c_[WALL, np.ones(4)].T).T[:, :3]
    expect = np.c_[p_ned[:, 1], p_ned[:, 0], -p_ned[:, 2]]
    world = f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3]
    np.testing.assert_allclose(world, expect, atol=1e-4)
    # velodyne_left faces backwards: its ENU yaw ~ (pi/2 - 1.52) + pi - (~3.13)
    ins_yaw_enu = np.pi / 2 - 1.52
    assert abs(np.angle(np.exp(1j * (yaw_of(f.pose) - ins_yaw_enu - np.pi)))) < 0.05


def test_cli_png_scans_drops_and_metadata(tmp_path, capsys):
    root = tmp_path / "2019-01-15-13-06-37-radar-oxford-10k"
    (root / "velodyne_left").mkdir(parents=True)
    (root / "gps").mkdir()
    stamps = [T0 - 100_000, T0 + 50_000, T0 + 100_000, T0 + 2_000_000]  # first and last outside INS
    for t in stamps:
        (root / "velodyne_left" / f"{t}.png").write_bytes(_png_bytes(_hand_png_rows()))
    (root / "velodyne_left.timestamps").write_text("".join(f"{t} 0\n" for t in stamps))
    rows = [_ins_row(T0 + k * 20_000, 0.1 * k, 0.0, 0.0, 0, 0, 0.0) for k in range(51)]  # 1 s at 50 Hz
    (root / "gps" / "ins.csv").write_text(HEADER + "".join(rows))
    out = tmp_path / "bag"
    argv = [str(root), str(out), "--format", "png", "--origin", "619990", "5735000", "1.5"]
    for name in ("ins", "velodyne_left"):
        argv += ["--extrinsic", name, *ZERO]
    assert convert_oxford.main(argv) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert ": 2/4 scans (50 %)" in captured.err  # the progress (a plain line: stderr is no terminal)
    assert convert_oxford.main([argv[0], str(tmp_path / "quiet"), *argv[2:], "--no-progress"]) == 0
    assert capsys.readouterr().err == ""
    assert (
        "wrote 2 scans" in printed
        and "dropped 2" in printed
        and "outside the INS time range or in an INS gap: 2" in printed
    )
    with BagReader(out) as r:
        assert r.map_info["map_origin"] == [619990.0, 5735000.0, 1.5]
        assert r.map_info["dataset"] == "oxford" and r.map_info["sequence"] == "2019-01-15-13-06-37"
        frames = list(r)
    assert [f.stamp_ns for f in frames] == [(T0 + 50_000) * 1000, (T0 + 100_000) * 1000]
    np.testing.assert_allclose(frames[0].points, HAND_PNG_POINTS * [1, -1, -1], atol=1e-5)
    # 50 ms after T0 at 0.1 m per 20 ms north: 0.25 m north; east 620000 - 619990 = 10; up -1.5
    np.testing.assert_allclose(frames[0].pose[:3, 3], [10.0, 0.25, -1.5], atol=1e-6)
    assert yaw_of(frames[1].pose) == pytest.approx(np.pi / 2, abs=1e-9)


def test_merge_right_paired_by_nearest_stamp(tmp_path):
    rows = [_ins_row(T0, 0, 0, 0, 0, 0, 0), _ins_row(T0 + 400_000, 0, 0, 0, 0, 0, 0)]
    left = {T0 + 100_000: (WALL[:1], [1.0]), T0 + 150_000: (WALL[:1], [1.0]), T0 + 300_000: (WALL[:1], [1.0])}
    right = {
        T0 + 103_000: (np.array([[4.0, 0.0, 0.0]]), [9.0]),
        T0 + 140_000: (np.array([[5.0, 0.0, 0.0]]), [8.0]),
    }
    root = _sequence(tmp_path / "seq", left, rows)
    _sequence(root, right, rows, sensor="velodyne_right")
    ext = _identity_extrinsics()
    ext["velodyne_right"] = ["0", "1.0", "0", "0", "0", "0"]  # 1 m to the right of the left sensor
    seq = OxfordSequence(root, merge_right=True, extrinsics=ext)
    frames = list(seq)
    assert len(frames) == 3 and seq.unpaired == 1
    np.testing.assert_allclose(frames[0].points, [[10, 2, -0.5], [4, -1, 0]], atol=1e-6)
    np.testing.assert_allclose(frames[1].points, [[10, 2, -0.5], [5, -1, 0]], atol=1e-6)  # nearest: 140 ms
    np.testing.assert_allclose(frames[2].points, [[10, 2, -0.5]], atol=1e-6)
    np.testing.assert_array_equal(frames[0].intensity, [1.0, 9.0])


# ------------------------------------------------------------------ malformed input


def _good(root: Path) -> Path:
    rows = [_ins_row(T0, 0, 0, 0, 0, 0, 0), _ins_row(T0 + 400_000, 1, 0, 0, 0, 0, 0)]
    return _sequence(root, {T0 + 1000: (WALL, np.zeros(4)), T0 + 2000: (WALL, np.zeros(4))}, rows)


def _fails(tmp_path, root, match, capsys):
    out = tmp_path / "out"
    assert convert_oxford.main([str(root), str(out)]) == 2
    err = capsys.readouterr().err
    assert match in err, err
    assert not out.exists() and not any(p.name.startswith(".out") for p in tmp_path.iterdir())


def test_truncated_bin(tmp_path, capsys):
    root = _good(tmp_path / "seq")
    f = root / "velodyne_left" / f"{T0 + 2000}.bin"
    f.write_bytes(f.read_bytes()[:-3])
    _fails(tmp_path, root, f"{T0 + 2000}.bin: 61 bytes is not a multiple of 16", capsys)


def test_missing_ins_and_columns(tmp_path, capsys):
    root = _good(tmp_path / "seq")
    (root / "gps" / "ins.csv").write_text("timestamp,northing,easting,down,roll,pitch\n1,2,3,4,5,6\n")
    _fails(tmp_path, root, "ins.csv:1: missing column(s) yaw", capsys)
    (root / "gps" / "ins.csv").unlink()
    _fails(tmp_path, root, "ins.csv: INS file not found", capsys)


def test_non_monotonic_stamps_and_bad_rows(tmp_path, capsys):
    root = _good(tmp_path / "seq")
    rows = [
        _ins_row(T0, 0, 0, 0, 0, 0, 0),
        _ins_row(T0 + 20, 0, 0, 0, 0, 0, 0),
        _ins_row(T0 + 10, 0, 0, 0, 0, 0, 0),
    ]
    (root / "gps" / "ins.csv").write_text(HEADER + "".join(rows))
    _fails(tmp_path, root, "ins.csv:4: timestamp", capsys)
    (root / "gps" / "ins.csv").write_text(HEADER + rows[0] + rows[1].replace(",30U,", ",30U,x,"))
    _fails(tmp_path, root, "ins.csv:3: 16 columns", capsys)
    bad = f"{T0 + 20},INS_SOLUTION_GOOD,51.7,-1.2,110.0,5735000.0,abc,0.0,30U,0,0,0,0,0,0\n"
    (root / "gps" / "ins.csv").write_text(HEADER + rows[0] + bad)
    _fails(tmp_path, root, "ins.csv:3: could not convert string to float: 'abc'", capsys)
    _good(tmp_path / "seq2")
    (tmp_path / "seq2" / "velodyne_left.timestamps").write_text(f"{T0 + 2000} 1\n{T0 + 1000} 1\n")
    _fails(tmp_path, tmp_path / "seq2", "velodyne_left.timestamps:2: timestamp", capsys)


def test_empty_folder_and_no_scan_in_range(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    _fails(tmp_path, tmp_path / "empty", "is this an Oxford sequence folder?", capsys)
    root = _good(tmp_path / "seq")
    rows = [_ins_row(T0 + 10**7, 0, 0, 0, 0, 0, 0), _ins_row(T0 + 2 * 10**7, 0, 0, 0, 0, 0, 0)]
    (root / "gps" / "ins.csv").write_text(HEADER + "".join(rows))
    _fails(tmp_path, root, "no scan could be converted", capsys)
    with pytest.raises(DatasetError, match="unknown extrinsic"):
        OxfordSequence(root, extrinsics={"radar": ZERO})


def test_help_exits_zero():
    with pytest.raises(SystemExit) as exc:
        convert_oxford.main(["--help"])
    assert exc.value.code == 0
