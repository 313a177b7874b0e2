"""LiDAR clouds from their wire formats: ``sensor_msgs/PointCloud2`` and Livox ``CustomMsg``.

Both decoders are pure numpy and treat their input as untrusted: every size a message claims
(``point_step``, ``row_step``, field offsets and counts, Livox ``point_num`` and sequence length)
is checked against the length of the bytes actually present BEFORE anything is allocated, so a
hostile message gives a ``BagError`` naming the rule, never a crash, a hang or an out-of-memory.
Allocations are bounded by a small multiple of the message's own size.

PointCloud2 fields are read by their offsets and datatypes (sensor_msgs/PointField: INT8=1 ...
FLOAT64=8), honouring ``is_bigendian`` and row padding (``row_step`` > ``width * point_step``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from agloc.errors import BagError

POINTFIELD_DTYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
"""sensor_msgs/PointField datatype code -> numpy type (without byte order)."""

_DTYPE_CODES = {np.dtype(v).newbyteorder("<"): k for k, v in POINTFIELD_DTYPES.items()}

MAX_POINTS = 50_000_000
"""A cloud claiming more points than this is refused whatever its data length (a 10^9-point header)."""

MAX_FIELD_COUNT = 4096
"""Largest ``count`` of one PointField accepted."""


@dataclass(frozen=True)
class FieldSpec:
    """One PointField: name, byte offset in a point, datatype code, element count."""

    name: str
    offset: int
    datatype: int
    count: int = 1


def _as_int(value: Any, name: str, where: str) -> int:
    try:
        v = int(value)
    except (TypeError, ValueError, OverflowError):
        raise BagError(f"{where}: PointCloud2 {name} is not an integer ({value!r})") from None
    if v < 0:
        raise BagError(f"{where}: PointCloud2 {name} is negative ({v})")
    return v


def _field_specs(fields: Iterable[Any], point_step: int, where: str) -> list[FieldSpec]:
    specs: list[FieldSpec] = []
    seen: set[str] = set()
    for f in fields:
        name = str(getattr(f, "name", ""))
        off = _as_int(getattr(f, "offset", None), f"field {name!r} offset", where)
        dt = _as_int(getattr(f, "datatype", None), f"field {name!r} datatype", where)
        cnt = _as_int(getattr(f, "count", None), f"field {name!r} count", where)
        if dt not in POINTFIELD_DTYPES:
            raise BagError(f"{where}: PointCloud2 field {name!r} has datatype {dt}; "
                           "sensor_msgs/PointField defines 1 (INT8) to 8 (FLOAT64)")
        if cnt == 0:
            cnt = 1  # PCL's convention: count 0 written by some drivers means one element
        if cnt > MAX_FIELD_COUNT:
            raise BagError(f"{where}: PointCloud2 field {name!r} count {cnt} exceeds {MAX_FIELD_COUNT}")
        size = np.dtype(POINTFIELD_DTYPES[dt]).itemsize
        if off + size * cnt > point_step:
            raise BagError(f"{where}: PointCloud2 field {name!r} (offset {off}, {cnt} x {size} bytes) "
                           f"runs past point_step {point_step}")
        if name in seen:
            raise BagError(f"{where}: PointCloud2 names field {name!r} twice")
        seen.add(name)
        specs.append(FieldSpec(name, off, dt, cnt))
    return specs


def decode_pointcloud2(msg: Any, *, where: str = "<PointCloud2>", wanted: Iterable[str] | None = None,
                       ) -> dict[str, np.ndarray]:
    """Decode the fields of a PointCloud2 message (any object with its attributes).

    Returns name -> array: (N,) for count-1 fields, (N, count) otherwise, in the field's own
    numeric type (native byte order), N = width * height in row-major order. ``wanted`` limits
    decoding to those names (absent names are simply missing from the result). Raises BagError
    when the layout disagrees with the data length or the fields are malformed.
    """
    width = _as_int(getattr(msg, "width", None), "width", where)
    height = _as_int(getattr(msg, "height", None), "height", where)
    point_step = _as_int(getattr(msg, "point_step", None), "point_step", where)
    row_step = _as_int(getattr(msg, "row_step", None), "row_step", where)
    big = bool(getattr(msg, "is_bigendian", False))
    raw = getattr(msg, "data", None)
    try:
        data = memoryview(raw if raw is not None else b"").cast("B")
    except TypeError:
        raise BagError(f"{where}: PointCloud2 data is not a byte buffer") from None
    n = width * height
    if n > MAX_POINTS:
        raise BagError(f"{where}: PointCloud2 claims {width} x {height} = {n} points, over the "
                       f"{MAX_POINTS}-point limit")
    specs = _field_specs(getattr(msg, "fields", ()) or (), point_step, where)
    if n == 0:
        if len(data) != 0:
            raise BagError(f"{where}: PointCloud2 has no points (width {width}, height {height}) "
                           f"but {len(data)} data bytes")
        return {s.name: np.zeros((0,) if s.count == 1 else (0, s.count),
                                 dtype=np.dtype(POINTFIELD_DTYPES[s.datatype])) for s in specs}
    if point_step == 0:
        raise BagError(f"{where}: PointCloud2 point_step is 0 for {n} points")
    if row_step < width * point_step:
        raise BagError(f"{where}: PointCloud2 row_step {row_step} is smaller than width x point_step "
                       f"= {width} x {point_step}")
    if len(data) != row_step * height:
        raise BagError(f"{where}: PointCloud2 data holds {len(data)} bytes, row_step x height = "
                       f"{row_step} x {height} = {row_step * height}; the message is truncated or inconsistent")
    want = None if wanted is None else set(wanted)
    out: dict[str, np.ndarray] = {}
    order: Literal["<", ">"] = ">" if big else "<"
    for s in specs:
        if want is not None and s.name not in want:
            continue
        dt = np.dtype(POINTFIELD_DTYPES[s.datatype]).newbyteorder(order)
        shape: tuple[int, ...] = (height, width) if s.count == 1 else (height, width, s.count)
        strides: tuple[int, ...] = (row_step, point_step) if s.count == 1 else (row_step, point_step, dt.itemsize)
        view = np.ndarray(shape=shape, dtype=dt, buffer=data, offset=s.offset, strides=strides)
        arr = view.reshape((n,) if s.count == 1 else (n, s.count))
        out[s.name] = arr.astype(dt.newbyteorder("="), copy=True)
    return out


def pack_pointcloud2(columns: Mapping[str, np.ndarray]) -> tuple[list[FieldSpec], int, bytes]:
    """Pack (N,) columns into PointCloud2 layout: (fields, point_step, little-endian data bytes).

    The column order is kept; each column's numpy type must be one PointField knows.
    """
    arrays = {k: np.ascontiguousarray(v) for k, v in columns.items()}
    lengths = {a.shape[0] for a in arrays.values()}
    if len(lengths) > 1 or any(a.ndim != 1 for a in arrays.values()):
        raise BagError("pack_pointcloud2: columns must be 1-D arrays of one length")
    fields: list[FieldSpec] = []
    names, formats, offsets = [], [], []
    off = 0
    for k, a in arrays.items():
        dt = a.dtype.newbyteorder("<")
        if dt not in _DTYPE_CODES:
            raise BagError(f"pack_pointcloud2: column {k!r} has type {a.dtype}, which PointField lacks")
        fields.append(FieldSpec(k, off, _DTYPE_CODES[dt], 1))
        names.append(k)
        formats.append(dt)
        offsets.append(off)
        off += dt.itemsize
    rec = np.zeros(lengths.pop() if lengths else 0,
                   dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": off}))
    for k, a in arrays.items():
        rec[k] = a
    return fields, off, rec.tobytes()


# --------------------------------------------------------------------------------------------
# Livox CustomMsg (livox_ros_driver / livox_ros_driver2)


@dataclass
class LivoxCloud:
    """A decoded Livox CustomMsg.

    stamp: header stamp, s. timebase_ns: the message's base time, ns. offset_time_ns: (N,) uint32,
    ns after timebase. xyz: (N, 3) float32, m, LiDAR frame. reflectivity, tag, line: (N,) uint8.
    """

    stamp: float
    timebase_ns: int
    offset_time_ns: np.ndarray
    xyz: np.ndarray
    reflectivity: np.ndarray
    tag: np.ndarray
    line: np.ndarray

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


_LIVOX_POINT = [("offset_time", "<u4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                ("reflectivity", "u1"), ("tag", "u1"), ("line", "u1")]
_LIVOX_POINT_SIZE = 19


class _Cursor:
    """Bounds-checked reads from a serialized message."""

    def __init__(self, buf: memoryview, where: str, base: int = 0, endian: Literal["<", ">"] = "<") -> None:
        self.buf, self.where, self.base, self.pos, self.endian = buf, where, base, base, endian

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > len(self.buf):
            raise BagError(f"{self.where}: Livox CustomMsg truncated reading {what} "
                           f"(needs {n} bytes at offset {self.pos}, message has {len(self.buf)})")

    def align(self, k: int) -> None:
        rel = self.pos - self.base
        self.pos += (-rel) % k

    def read(self, fmt: str, what: str) -> int:
        dt = np.dtype(fmt).newbyteorder(self.endian)
        self.need(dt.itemsize, what)
        v = int(np.frombuffer(self.buf, dtype=dt, count=1, offset=self.pos)[0])
        self.pos += dt.itemsize
        return v

    def skip(self, n: int, what: str) -> None:
        self.need(n, what)
        self.pos += n


def decode_livox_custom(raw: bytes | memoryview, *, cdr: bool, where: str = "<CustomMsg>") -> LivoxCloud:
    """Decode a serialized Livox CustomMsg (ROS1 wire format, or ROS2 CDR when ``cdr``).

    ``point_num`` must equal the points sequence length, and the sequence must fit in the bytes
    present; otherwise BagError.
    """
    buf = memoryview(raw).cast("B")
    if cdr:
        if len(buf) < 4:
            raise BagError(f"{where}: CDR message shorter than its 4-byte encapsulation header")
        kind = buf[1]
        if buf[0] != 0 or kind not in (0, 1):
            raise BagError(f"{where}: unsupported CDR encapsulation {bytes(buf[:2]).hex()} (need plain CDR)")
        c = _Cursor(buf, where, base=4, endian="<" if kind == 1 else ">")
        sec = c.read("i4", "header.stamp.sec")
        nsec = c.read("u4", "header.stamp.nanosec")
        flen = c.read("u4", "header.frame_id length")
        c.skip(flen, "header.frame_id")
        c.align(8)
        timebase = c.read("u8", "timebase")
        point_num = c.read("u4", "point_num")
        c.skip(4, "lidar_id and rsvd")
        c.align(4)
        count = c.read("u4", "points length")
        stride = 20
        size = 0 if count == 0 else stride * (count - 1) + _LIVOX_POINT_SIZE
    else:
        c = _Cursor(buf, where)
        c.read("u4", "header.seq")
        sec = c.read("u4", "header.stamp.secs")
        nsec = c.read("u4", "header.stamp.nsecs")
        flen = c.read("u4", "header.frame_id length")
        c.skip(flen, "header.frame_id")
        timebase = c.read("u8", "timebase")
        point_num = c.read("u4", "point_num")
        c.skip(4, "lidar_id and rsvd")
        count = c.read("u4", "points length")
        stride = _LIVOX_POINT_SIZE
        size = stride * count
    if count != point_num:
        raise BagError(f"{where}: Livox CustomMsg point_num {point_num} disagrees with its {count} points")
    if count > MAX_POINTS:
        raise BagError(f"{where}: Livox CustomMsg claims {count} points, over the {MAX_POINTS}-point limit")
    c.need(size, f"{count} points")
    e: Literal["<", ">"] = c.endian
    # itemsize 19 with a 20-byte stride in CDR: the last element carries no trailing pad
    dt = np.dtype({"names": [n for n, _ in _LIVOX_POINT],  # type: ignore[call-overload]
                   "formats": [np.dtype(t).newbyteorder(e) for _, t in _LIVOX_POINT],
                   "offsets": [0, 4, 8, 12, 16, 17, 18], "itemsize": _LIVOX_POINT_SIZE})
    rec = np.ndarray(shape=(count,), dtype=dt, buffer=buf, offset=c.pos, strides=(stride,))
    xyz = np.empty((count, 3), dtype=np.float32)
    xyz[:, 0], xyz[:, 1], xyz[:, 2] = rec["x"], rec["y"], rec["z"]
    return LivoxCloud(stamp=float(sec) + float(nsec) * 1e-9, timebase_ns=int(timebase),
                      offset_time_ns=rec["offset_time"].astype(np.uint32),
                      xyz=xyz, reflectivity=rec["reflectivity"].astype(np.uint8),
                      tag=rec["tag"].astype(np.uint8), line=rec["line"].astype(np.uint8))

