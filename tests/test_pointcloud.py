"""PointCloud2 <-> numpy: driver layouts, byte order, organized clouds, errors, rclpy and rosbags messages."""

from __future__ import annotations

import array
from types import SimpleNamespace

import numpy as np
import pytest

from bevdiffloc_core.pointcloud import (
    PointCloudError,
    cloud_dtype,
    make_pointcloud2,
    pointcloud_from_cdr,
    pointcloud_to_cdr,
    read_fields,
    read_xyz,
)

FLOAT32, FLOAT64, UINT16, UINT8 = 7, 8, 4, 2
_CODE = {"f4": FLOAT32, "f8": FLOAT64, "u2": UINT16, "u1": UINT8}


def _field(name, offset, datatype, count=1):
    return SimpleNamespace(name=name, offset=offset, datatype=datatype, count=count)


def _message(records: np.ndarray, height: int = 1, row_pad: int = 0, data_kind: str = "ndarray"):
    """Duck-typed PointCloud2 from a structured array (layout = its dtype's offsets and itemsize)."""
    dt = records.dtype
    fields = [_field(name, dt.fields[name][1], _CODE[dt.fields[name][0].str[1:]]) for name in dt.names]
    width = len(records) // height
    point_step = dt.itemsize
    row_step = point_step * width + row_pad
    rows = np.zeros((height, row_step), dtype=np.uint8)
    rows[:, : point_step * width] = records.view(np.uint8).reshape(height, point_step * width)
    raw = rows.reshape(-1)
    data = {"ndarray": raw, "bytes": raw.tobytes(), "array": array.array("B", raw.tobytes())}[data_kind]
    return SimpleNamespace(fields=fields, point_step=point_step, row_step=row_step, height=height,
                           width=width, is_bigendian=dt.fields[dt.names[0]][0].byteorder == ">",
                           data=data)


def _points(n=50, seed=0):
    return np.random.default_rng(seed).uniform(-40, 40, (n, 3)).astype(np.float32)


LAYOUTS = {
    "xyzi_16": ({"names": ["x", "y", "z", "intensity"], "formats": ["<f4"] * 4,
                 "offsets": [0, 4, 8, 12], "itemsize": 16}),
    "velodyne_xyzirt_22": ({"names": ["x", "y", "z", "intensity", "ring", "time"],
                            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                            "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22}),
    "pcl_padded_32": ({"names": ["x", "y", "z", "intensity", "ring", "time"],
                       "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                       "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32}),
    "big_endian_xyzi": ({"names": ["x", "y", "z", "intensity"], "formats": [">f4"] * 4,
                         "offsets": [0, 4, 8, 12], "itemsize": 16}),
    "float64_xyz": ({"names": ["x", "y", "z", "intensity"], "formats": ["<f8", "<f8", "<f8", "<f4"],
                     "offsets": [0, 8, 16, 24], "itemsize": 32}),
    "shuffled_offsets": ({"names": ["intensity", "z", "y", "x"], "formats": ["<f4"] * 4,
                          "offsets": [0, 4, 8, 12], "itemsize": 20}),
}


def _records(layout: str, pts: np.ndarray) -> np.ndarray:
    rec = np.zeros(len(pts), dtype=np.dtype(LAYOUTS[layout]))
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["intensity"] = np.arange(len(pts))
    if "ring" in rec.dtype.names:
        rec["ring"] = np.arange(len(pts)) % 32
        rec["time"] = np.arange(len(pts)) * 1e-5
    return rec


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("data_kind", ["ndarray", "bytes", "array"])
def test_read_xyz_driver_layouts(layout, data_kind):
    pts = _points()
    msg = _message(_records(layout, pts), data_kind=data_kind)
    xyz = read_xyz(msg)
    assert xyz.dtype == np.float32 and xyz.shape == (50, 3)
    np.testing.assert_array_equal(xyz, pts)


def test_velodyne_fields_read_by_offset():
    pts = _points()
    msg = _message(_records("velodyne_xyzirt_22", pts))
    rec = read_fields(msg, ["ring", "time", "intensity"])
    assert rec.dtype.names == ("ring", "time", "intensity")
    np.testing.assert_array_equal(rec["ring"], np.arange(50) % 32)
    np.testing.assert_allclose(rec["time"], np.arange(50) * 1e-5, rtol=1e-6)
    np.testing.assert_array_equal(rec["intensity"], np.arange(50))


def test_big_endian_fields_come_back_native():
    pts = _points()
    rec = read_fields(_message(_records("big_endian_xyzi", pts)))
    assert all(rec.dtype.fields[name][0].isnative for name in rec.dtype.names)
    np.testing.assert_array_equal(rec["x"], pts[:, 0])
    np.testing.assert_array_equal(rec["intensity"], np.arange(50))


def test_float64_precision_kept_until_float32():
    pts = np.array([[1.0 + 1e-9, -2.5, 3.25]])
    rec = np.zeros(1, dtype=np.dtype(LAYOUTS["float64_xyz"]))
    rec["x"], rec["y"], rec["z"] = pts.T
    msg = _message(rec)
    assert read_fields(msg, ["x"])["x"][0] == 1.0 + 1e-9
    np.testing.assert_array_equal(read_xyz(msg), pts.astype(np.float32))


def test_organized_cloud_with_row_padding_and_nans():
    height, width = 4, 6
    pts = _points(height * width, seed=3)
    pts[[2, 7, 19]] = np.nan
    pts[11, 2] = np.inf
    msg = _message(_records("pcl_padded_32", pts), height=height, row_pad=40)
    assert msg.row_step > msg.point_step * msg.width
    keep = np.isfinite(pts).all(axis=1)
    np.testing.assert_array_equal(read_xyz(msg), pts[keep])
    rec = read_fields(msg, ["intensity"])
    np.testing.assert_array_equal(rec["intensity"], np.arange(height * width)[keep])


def test_last_row_padding_may_be_absent():
    height, width = 3, 5
    pts = _points(height * width, seed=4)
    msg = _message(_records("xyzi_16", pts), height=height, row_pad=8)
    msg.data = msg.data[:-8]  # some producers do not pad the final row
    np.testing.assert_array_equal(read_xyz(msg), pts)


def test_view_is_zero_copy():
    msg = _message(_records("velodyne_xyzirt_22", _points()))
    view = np.frombuffer(msg.data, dtype=cloud_dtype(msg, ["x", "ring"]))
    assert np.shares_memory(view, msg.data)
    assert cloud_dtype(msg).itemsize == 22
    assert cloud_dtype(msg, ["ring"]).fields["ring"][1] == 16


def test_count_greater_than_one_is_a_subarray():
    rec = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "u1", (3,))])
    rec["x"] = [1, 2, 3]
    rec["rgb"] = [[1, 2, 3], [4, 5, 6], [7, 8, 9]]
    msg = SimpleNamespace(
        fields=[_field("x", 0, FLOAT32), _field("y", 4, FLOAT32), _field("z", 8, FLOAT32),
                _field("rgb", 12, UINT8, count=3)],
        point_step=15, row_step=45, height=1, width=3, is_bigendian=False,
        data=rec.view(np.uint8).reshape(-1))
    out = read_fields(msg)
    np.testing.assert_array_equal(out["rgb"], [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    np.testing.assert_array_equal(read_xyz(msg)[:, 0], [1, 2, 3])


def test_empty_cloud():
    msg = make_pointcloud2(np.zeros((0, 3), np.float32))
    assert read_xyz(msg).shape == (0, 3)
    assert len(read_fields(msg)) == 0


# --- errors name the problem and the field ---------------------------------------------------

def _xyzi_message(n=4):
    return _message(_records("xyzi_16", _points(n)))


def test_missing_coordinate_field():
    msg = _xyzi_message()
    msg.fields = [f for f in msg.fields if f.name != "z"]
    with pytest.raises(PointCloudError, match=r"lacks coordinate field\(s\) z"):
        read_xyz(msg)


def test_truncated_data():
    msg = _xyzi_message()
    msg.data = msg.data[:-1]
    with pytest.raises(PointCloudError, match=r"63 bytes.*row_step \* height = 64 \* 1"):
        read_xyz(msg)


def test_field_past_point_step():
    msg = _xyzi_message()
    msg.fields[3].offset = 14
    with pytest.raises(PointCloudError, match=r"field 'intensity'.*past point_step 16"):
        read_fields(msg)
    msg.fields[2].offset = 13
    with pytest.raises(PointCloudError, match=r"field 'z'.*past point_step 16"):
        read_xyz(msg)


def test_unsupported_datatype():
    msg = _xyzi_message()
    msg.fields[1].datatype = 9
    with pytest.raises(PointCloudError, match=r"field 'y' has unsupported datatype 9"):
        read_xyz(msg)


def test_coordinate_count_must_be_one():
    msg = _xyzi_message()
    msg.fields[0].count = 2
    with pytest.raises(PointCloudError, match=r"coordinate field 'x' has count 2"):
        read_xyz(msg)


def test_unknown_field_name_and_short_row_step():
    msg = _xyzi_message()
    with pytest.raises(PointCloudError, match=r"no field 'ring'"):
        read_fields(msg, ["ring"])
    msg.row_step = 10
    with pytest.raises(PointCloudError, match=r"row_step 10 is smaller"):
        read_xyz(msg)


def test_not_a_message():
    with pytest.raises(PointCloudError, match=r"missing attribute 'height'"):
        read_xyz(SimpleNamespace(fields=[], data=b""))


def test_errors_are_value_errors():
    assert issubclass(PointCloudError, ValueError)


# --- make_pointcloud2, CDR, rosbags and rclpy messages ---------------------------------------

def test_make_pointcloud2_layout_and_values():
    pts = _points(10)
    msg = make_pointcloud2(pts, np.arange(10), frame_id="lidar", stamp_ns=12_000_000_345)
    assert msg.__msgtype__ == "sensor_msgs/msg/PointCloud2"
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1)]
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 10, 16, 160)
    assert msg.is_bigendian is False and msg.is_dense is True
    assert isinstance(msg.data, np.ndarray) and msg.data.dtype == np.uint8 and msg.data.size == 160
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (12, 345, "lidar")
    np.testing.assert_array_equal(read_xyz(msg), pts)
    np.testing.assert_array_equal(read_fields(msg, ["intensity"])["intensity"], np.arange(10))


def test_make_pointcloud2_non_finite_and_defaults():
    pts = _points(5)
    pts[1, 0] = np.nan
    msg = make_pointcloud2(pts)
    assert msg.is_dense is False and msg.header.frame_id == "velodyne"
    np.testing.assert_array_equal(read_fields(msg)["intensity"], np.zeros(4))
    np.testing.assert_array_equal(read_xyz(msg), pts[[0, 2, 3, 4]])


def test_make_pointcloud2_rejects_bad_input():
    with pytest.raises(PointCloudError, match=r"shape \(N, 3\)"):
        make_pointcloud2(np.zeros((4, 2)))
    with pytest.raises(PointCloudError, match="intensity has 3 values for 4 points"):
        make_pointcloud2(np.zeros((4, 3)), np.zeros(3))
    with pytest.raises(PointCloudError, match="stamp_ns"):
        make_pointcloud2(np.zeros((4, 3)), stamp_ns=-1)


def test_cdr_round_trip():
    pts = _points(20)
    stamp = 1_700_000_000_123_456_789
    msg = make_pointcloud2(pts, np.linspace(0, 1, 20), frame_id="velodyne", stamp_ns=stamp)
    raw = pointcloud_to_cdr(msg)
    assert isinstance(raw, bytes) and len(raw) > 320
    back = pointcloud_from_cdr(raw)
    assert back.header.stamp.sec == 1_700_000_000 and back.header.stamp.nanosec == 123_456_789
    np.testing.assert_array_equal(read_xyz(back), pts)
    np.testing.assert_array_equal(read_fields(back)["intensity"], np.linspace(0, 1, 20).astype(np.float32))


def test_rclpy_message():
    sensor_msgs = pytest.importorskip("sensor_msgs.msg")
    pts = _points(30, seed=7)
    pts[4] = np.nan
    rec = _records("velodyne_xyzirt_22", pts)
    msg = sensor_msgs.PointCloud2()
    msg.height, msg.width = 1, 30
    msg.point_step, msg.row_step = 22, 22 * 30
    msg.is_bigendian = False
    names = rec.dtype.names
    types = [7, 7, 7, 7, 4, 7]
    msg.fields = [sensor_msgs.PointField(name=n, offset=rec.dtype.fields[n][1], datatype=t, count=1)
                  for n, t in zip(names, types, strict=True)]
    msg.data = array.array("B", rec.tobytes())
    assert isinstance(msg.data, array.array)
    keep = np.ones(30, bool)
    keep[4] = False
    np.testing.assert_array_equal(read_xyz(msg), pts[keep])
    np.testing.assert_array_equal(read_fields(msg, ["ring"])["ring"], (np.arange(30) % 32)[keep])


def test_rclpy_message_from_rosbags_bytes():
    """A cloud written by make_pointcloud2 and deserialized by rclpy reads back identically."""
    serialization = pytest.importorskip("rclpy.serialization")
    sensor_msgs = pytest.importorskip("sensor_msgs.msg")
    pts = _points(12, seed=8)
    raw = pointcloud_to_cdr(make_pointcloud2(pts, stamp_ns=5))
    msg = serialization.deserialize_message(raw, sensor_msgs.PointCloud2)
    np.testing.assert_array_equal(read_xyz(msg), pts)
