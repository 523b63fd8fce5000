"""sensor_msgs/PointCloud2 <-> numpy, without rclpy.

The readers are duck-typed on the message attributes ``fields, point_step, row_step, height, width,
is_bigendian, data``, so rclpy messages (``data`` an ``array.array``), rosbags messages (``data`` a
``uint8`` ndarray) and plain bytes all work. They build a structured numpy view from the message's own
field offsets and ``point_step`` (no copy of the payload), so any driver layout is read correctly:
16-byte x, y, z, intensity; Velodyne XYZIRT (22 B packed or 32 B padded); PCL-style padding;
float64 coordinates; big-endian data; organized clouds whose rows are padded (``row_step`` larger
than ``point_step * width``).

``make_pointcloud2`` goes the other way and builds a rosbags message (ROS 2 Jazzy typestore) with the
project's bag layout: fields x, y, z, intensity float32, point_step 16.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from rosbags.typesys import Stores, get_typestore

__all__ = [
    "PointCloudError",
    "TYPESTORE",
    "POINTCLOUD2_MSGTYPE",
    "DATATYPES",
    "read_xyz",
    "read_fields",
    "cloud_dtype",
    "make_pointcloud2",
    "pointcloud_to_cdr",
    "pointcloud_from_cdr",
]

#: rosbags typestore used for every message this project builds or serializes (ROS 2 Jazzy).
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
POINTCLOUD2_MSGTYPE = "sensor_msgs/msg/PointCloud2"

#: sensor_msgs/PointField datatype constant -> numpy type code (byte order added per message).
DATATYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_DATATYPE_NAMES = {1: "INT8", 2: "UINT8", 3: "INT16", 4: "UINT16", 5: "INT32", 6: "UINT32",
                   7: "FLOAT32", 8: "FLOAT64"}
_XYZ = ("x", "y", "z")


class PointCloudError(ValueError):
    """A PointCloud2 message cannot be decoded (the message names the field and the problem)."""


def _layout(msg) -> tuple[int, int, int, int]:
    """(height, width, point_step, row_step) as ints, validated against each other."""
    try:
        height, width = int(msg.height), int(msg.width)
        point_step, row_step = int(msg.point_step), int(msg.row_step)
    except AttributeError as exc:
        raise PointCloudError(
            f"not a PointCloud2 message ({type(msg).__name__}): missing attribute {exc.name!r}; "
            "need fields, point_step, row_step, height, width, is_bigendian, data"
        ) from None
    if height < 0 or width < 0:
        raise PointCloudError(f"PointCloud2 has a negative size (height={height}, width={width})")
    if height * width > 0:
        if point_step <= 0:
            raise PointCloudError(f"PointCloud2 point_step is {point_step}; it must be > 0")
        if row_step < point_step * width:
            raise PointCloudError(
                f"PointCloud2 row_step {row_step} is smaller than point_step * width = "
                f"{point_step} * {width} = {point_step * width}"
            )
    return height, width, point_step, row_step


def _field_table(msg) -> dict[str, tuple[int, int, int]]:
    """name -> (offset, datatype, count) for every field of the message."""
    table: dict[str, tuple[int, int, int]] = {}
    try:
        fields = msg.fields
    except AttributeError:
        raise PointCloudError(
            f"not a PointCloud2 message ({type(msg).__name__}): missing attribute 'fields'"
        ) from None
    for f in fields:
        name = str(f.name)
        if name in table:
            raise PointCloudError(f"PointCloud2 field {name!r} appears twice in fields")
        table[name] = (int(f.offset), int(f.datatype), int(f.count))
    return table


def cloud_dtype(msg, names: Sequence[str] | None = None) -> np.dtype:
    """Structured dtype of one point of ``msg``, restricted to ``names`` (all fields when None).

    Offsets are the message's own, ``itemsize`` is ``point_step``, byte order follows
    ``is_bigendian``. A field with ``count > 1`` becomes a sub-array of that length.
    Raises PointCloudError naming the field for an unknown name, an unsupported datatype, a count
    below 1 or a field that extends past ``point_step``.
    """
    _, _, point_step, _ = _layout(msg)
    table = _field_table(msg)
    if names is None:
        names = list(table)
    order = ">" if bool(msg.is_bigendian) else "<"
    out_names, formats, offsets = [], [], []
    for name in names:
        if name not in table:
            raise PointCloudError(
                f"PointCloud2 has no field {name!r} (fields: {', '.join(table) or 'none'})"
            )
        offset, datatype, count = table[name]
        if datatype not in DATATYPES:
            raise PointCloudError(
                f"PointCloud2 field {name!r} has unsupported datatype {datatype} "
                f"(supported: {', '.join(f'{k}={v}' for k, v in _DATATYPE_NAMES.items())})"
            )
        if count < 1:
            raise PointCloudError(f"PointCloud2 field {name!r} has count {count}; it must be >= 1")
        base = np.dtype(order + DATATYPES[datatype])
        size = base.itemsize * count
        if offset < 0 or offset + size > point_step:
            raise PointCloudError(
                f"PointCloud2 field {name!r} (offset {offset}, {size} bytes) extends past "
                f"point_step {point_step}"
            )
        out_names.append(name)
        formats.append(base if count == 1 else np.dtype((base, (count,))))
        offsets.append(offset)
    return np.dtype({"names": out_names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def _buffer(msg):
    """The payload as an object supporting the buffer protocol (no copy where possible)."""
    data = msg.data
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).view(np.uint8).reshape(-1)
    if isinstance(data, (bytes, bytearray, memoryview)):
        return data
    try:
        return memoryview(data).cast("B")  # array.array('B') from rclpy
    except TypeError:
        return np.asarray(data, dtype=np.uint8)  # a plain list of ints


def _view(msg, dtype: np.dtype) -> np.ndarray:
    """Flat (height * width,) structured view of the payload with ``dtype``; row padding skipped."""
    height, width, point_step, row_step = _layout(msg)
    n = height * width
    if n == 0:
        return np.empty(0, dtype=dtype)
    buf = _buffer(msg)
    nbytes = buf.nbytes if hasattr(buf, "nbytes") else len(buf)
    # The last row only needs its points, not its trailing padding.
    need = row_step * (height - 1) + point_step * width
    if nbytes < need:
        raise PointCloudError(
            f"PointCloud2 data has {nbytes} bytes, fewer than row_step * height = "
            f"{row_step} * {height} = {row_step * height} (height={height}, width={width}, "
            f"point_step={point_step}): the message is truncated"
        )
    if row_step == point_step * width:
        return np.frombuffer(buf, dtype=dtype, count=n)
    rows = np.ndarray(shape=(height, width), dtype=dtype, buffer=buf, strides=(row_step, point_step))
    return rows.reshape(-1)  # copies: padded rows are not one strided run


def _check_xyz_present(msg) -> None:
    table = _field_table(msg)
    missing = [k for k in _XYZ if k not in table]
    if missing:
        raise PointCloudError(
            f"PointCloud2 lacks coordinate field(s) {', '.join(missing)} "
            f"(fields: {', '.join(table) or 'none'}); x, y and z are required"
        )
    for k in _XYZ:
        if table[k][2] != 1:
            raise PointCloudError(
                f"PointCloud2 coordinate field {k!r} has count {table[k][2]}; x, y, z need count 1"
            )


def read_xyz(msg) -> np.ndarray:
    """Coordinates of a PointCloud2 as ``(N, 3) float32`` metres in the message's frame.

    Fields x, y, z may be FLOAT32 or FLOAT64 (integers are accepted too) at any offsets; points with
    a coordinate that is not finite in float32 are dropped (organized clouds mark missing returns
    with NaN). Rows keep the message's order (row-major for organized clouds).
    Raises PointCloudError when x, y or z is missing, the data is shorter than row_step * height,
    a field extends past point_step or a datatype is unsupported.
    """
    _layout(msg)
    _check_xyz_present(msg)
    view = _view(msg, cloud_dtype(msg, _XYZ))
    xyz = np.empty((len(view), 3), dtype=np.float32)
    for k, name in enumerate(_XYZ):
        xyz[:, k] = view[name]  # one strided pass per field (faster than a (3,) sub-array cast)
    if np.isfinite(xyz).all():  # flat check; reductions over a length-3 axis are slow in numpy
        return xyz
    return xyz[np.isfinite(xyz[:, 0]) & np.isfinite(xyz[:, 1]) & np.isfinite(xyz[:, 2])]


def read_fields(msg, names: Sequence[str] | None = None) -> np.ndarray:
    """Structured array of the named fields (all fields when None), native byte order, packed.

    When the cloud has x, y, z, points with a non-finite coordinate are dropped (the same points as
    ``read_xyz`` drops, so the rows line up). Fields with ``count > 1`` are sub-arrays.
    """
    _layout(msg)
    names = list(_field_table(msg)) if names is None else list(names)
    dtype = cloud_dtype(msg, names)
    view = _view(msg, dtype)
    keep = None
    table = _field_table(msg)
    if all(k in table for k in _XYZ):
        xyz_view = view if all(k in names for k in _XYZ) else _view(msg, cloud_dtype(msg, _XYZ))
        keep = np.ones(len(view), dtype=bool)
        for k in _XYZ:
            keep &= np.isfinite(xyz_view[k])
        if keep.all():
            keep = None
    packed = np.dtype([(name, dtype.fields[name][0].newbyteorder("=")) for name in names])
    out = np.empty(len(view) if keep is None else int(keep.sum()), dtype=packed)
    for name in names:
        out[name] = view[name] if keep is None else view[name][keep]
    return out


def make_pointcloud2(xyz, intensity=None, *, frame_id: str = "velodyne", stamp_ns: int = 0):
    """Build a rosbags ``sensor_msgs/msg/PointCloud2`` (Jazzy typestore) from points.

    xyz (N, 3) metres in the frame ``frame_id``; intensity (N,) or None (zeros). The message is
    unorganized (height 1, width N), little-endian, fields x, y, z, intensity FLOAT32 at offsets
    0, 4, 8, 12, point_step 16; ``data`` is a uint8 ndarray. ``stamp_ns`` is the header stamp in
    integer nanoseconds. ``is_dense`` is True when every coordinate is finite.
    """
    pts = np.asarray(xyz)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise PointCloudError(f"make_pointcloud2: xyz must have shape (N, 3), got {pts.shape}")
    n = len(pts)
    rec = np.empty(n, dtype=np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]))
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if intensity is None:
        rec["intensity"] = 0.0
    else:
        inten = np.asarray(intensity).reshape(-1)
        if len(inten) != n:
            raise PointCloudError(
                f"make_pointcloud2: intensity has {len(inten)} values for {n} points"
            )
        rec["intensity"] = inten
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise PointCloudError(f"make_pointcloud2: stamp_ns must be >= 0, got {stamp_ns}")
    t = TYPESTORE.types
    PointField = t["sensor_msgs/msg/PointField"]
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
        frame_id=str(frame_id),
    )
    fields = [PointField(name=name, offset=4 * k, datatype=PointField.FLOAT32, count=1)
              for k, name in enumerate(("x", "y", "z", "intensity"))]
    return t[POINTCLOUD2_MSGTYPE](
        header=header, height=1, width=n, fields=fields, is_bigendian=False, point_step=16,
        row_step=16 * n, data=rec.view(np.uint8).reshape(-1),
        is_dense=bool(np.isfinite(pts).all()),
    )


def pointcloud_to_cdr(msg) -> bytes:
    """Serialize a rosbags PointCloud2 to CDR bytes (what a bag stores and a raw publisher sends)."""
    return bytes(TYPESTORE.serialize_cdr(msg, POINTCLOUD2_MSGTYPE))


def pointcloud_from_cdr(raw) -> object:
    """Deserialize CDR bytes into a rosbags PointCloud2 (``data`` a uint8 ndarray)."""
    return TYPESTORE.deserialize_cdr(bytes(raw) if not isinstance(raw, bytes) else raw, POINTCLOUD2_MSGTYPE)
