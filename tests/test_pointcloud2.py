"""PointCloud2 and Livox CustomMsg decoding: round trips, layouts, and hostile messages (hypothesis).

The fuzz tests run a bounded number of examples in CI; set AGLOC_FUZZ_EXAMPLES (e.g. 5000) for a
longer local run.
"""

from __future__ import annotations

import contextlib
import functools
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agloc.errors import AglocError, BagError
from agloc.io.msgdefs import typestore
from agloc.io.pointcloud2 import (
    MAX_POINTS,
    POINTFIELD_DTYPES,
    FieldSpec,
    decode_livox_custom,
    decode_pointcloud2,
    pack_pointcloud2,
)
from agloc.io.rosbag import StreamReport, _lidar_scan_from_fields
from agloc.sensors.profiles import get_profile

FUZZ = settings(max_examples=int(os.environ.get("AGLOC_FUZZ_EXAMPLES", "150")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


@dataclass
class Cloud:
    width: int
    height: int
    point_step: int
    row_step: int
    data: Any
    fields: list[Any] = field(default_factory=list)
    is_bigendian: bool = False


def _cloud(columns: dict[str, np.ndarray], height: int = 1, pad_row: int = 0) -> Cloud:
    specs, step, data = pack_pointcloud2(columns)
    n = len(next(iter(columns.values())))
    w = n // height
    raw = np.frombuffer(data, np.uint8).reshape(height, w * step)
    if pad_row:
        raw = np.hstack([raw, np.full((height, pad_row), 0xAB, np.uint8)])
    return Cloud(width=w, height=height, point_step=step, row_step=w * step + pad_row,
                 data=raw.reshape(-1).copy(), fields=specs)


def test_round_trip_every_datatype(rng: np.random.Generator) -> None:
    n = 37
    cols: dict[str, np.ndarray] = {f"f{code}": (rng.uniform(-100, 100, n) if np.dtype(t).kind == "f"
                         else rng.integers(0, 100, n)).astype(t) for code, t in POINTFIELD_DTYPES.items()}
    out = decode_pointcloud2(_cloud(cols))
    for k, v in cols.items():
        assert out[k].dtype == v.dtype
        np.testing.assert_array_equal(out[k], v)


def test_row_padding_organised_cloud_and_wanted(rng: np.random.Generator) -> None:
    cols: dict[str, np.ndarray] = {"x": rng.normal(size=24).astype(np.float32), "y": rng.normal(size=24).astype(np.float32),
                                   "z": rng.normal(size=24).astype(np.float32), "t": rng.normal(size=24).astype(np.float64)}
    c = _cloud(cols, height=4, pad_row=5)
    out = decode_pointcloud2(c, wanted={"x", "t", "absent"})
    assert set(out) == {"x", "t"}
    np.testing.assert_array_equal(out["x"], cols["x"])
    np.testing.assert_array_equal(out["t"], cols["t"])


def test_big_endian_and_multi_count_field() -> None:
    n = 5
    rec = np.zeros(n, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("rgb", ">u2", (3,))])
    rec["x"], rec["y"], rec["z"] = np.arange(n), -np.arange(n), 2.0
    rec["rgb"] = np.arange(3 * n).reshape(n, 3)
    c = Cloud(width=n, height=1, point_step=rec.dtype.itemsize, row_step=rec.dtype.itemsize * n,
              data=np.frombuffer(rec.tobytes(), np.uint8), is_bigendian=True,
              fields=[FieldSpec("x", 0, 7), FieldSpec("y", 4, 7), FieldSpec("z", 8, 7), FieldSpec("rgb", 12, 4, 3)])
    out = decode_pointcloud2(c)
    np.testing.assert_array_equal(out["y"], -np.arange(n, dtype=np.float32))
    assert out["rgb"].shape == (n, 3) and out["rgb"][4, 2] == 14


@pytest.mark.parametrize(("mutate", "match"), [
    (lambda c: setattr(c, "data", c.data[:-1]), "truncated or inconsistent"),
    (lambda c: setattr(c, "row_step", c.row_step - 1), "smaller than width x point_step"),
    (lambda c: setattr(c, "point_step", 0), "point_step is 0|runs past point_step"),
    (lambda c: setattr(c, "height", 10**9), f"over the {MAX_POINTS}-point limit"),
    (lambda c: c.fields.__setitem__(1, FieldSpec("y", 30, 7)), "field 'y' .* runs past point_step"),
    (lambda c: c.fields.__setitem__(1, FieldSpec("y", 4, 9)), "datatype 9"),
    (lambda c: c.fields.__setitem__(1, FieldSpec("x", 4, 7)), "names field 'x' twice"),
    (lambda c: c.fields.__setitem__(1, FieldSpec("y", -4, 7)), "is negative"),
    (lambda c: c.fields.__setitem__(1, FieldSpec("y", 4, 7, 10**6)), "count 1000000 exceeds"),
    (lambda c: setattr(c, "data", "not bytes"), "not a byte buffer"),
])
def test_inconsistent_layouts_refused(mutate: Any, match: str) -> None:
    c = _cloud({"x": np.ones(10, np.float32), "y": np.ones(10, np.float32), "z": np.ones(10, np.float32)})
    mutate(c)
    with pytest.raises(BagError, match=match):
        decode_pointcloud2(c, where="bag.bag: topic '/velodyne_points'")


def test_livox_decode_ros1_and_cdr(rng: np.random.Generator) -> None:
    for ros2 in (False, True):
        ts = typestore(ros2=ros2)
        P, M = ts.types["livox_ros_driver2/msg/CustomPoint"], ts.types["livox_ros_driver2/msg/CustomMsg"]
        H, T = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
        n = 7
        xyz = rng.normal(size=(n, 3)).astype(np.float32)
        pts = [P(offset_time=100 * i, x=float(p[0]), y=float(p[1]), z=float(p[2]), reflectivity=i, tag=1, line=i % 4)
               for i, p in enumerate(xyz)]
        hdr = H(stamp=T(sec=12, nanosec=500), frame_id="livox_frame") if ros2 else \
            H(seq=3, stamp=T(sec=12, nanosec=500), frame_id="livox_frame")
        msg = M(header=hdr, timebase=12_000_000_500, point_num=n, lidar_id=1, rsvd=np.zeros(3, np.uint8), points=pts)
        raw = ts.serialize_cdr(msg, M.__msgtype__) if ros2 else ts.serialize_ros1(msg, M.__msgtype__)
        c = decode_livox_custom(raw, cdr=ros2)
        assert c.stamp == pytest.approx(12.0000005) and c.timebase_ns == 12_000_000_500 and len(c) == n
        np.testing.assert_array_equal(c.xyz, xyz)
        np.testing.assert_array_equal(c.offset_time_ns, 100 * np.arange(n))
        np.testing.assert_array_equal(c.line, np.arange(n) % 4)
        with pytest.raises(BagError, match="truncated"):
            decode_livox_custom(bytes(raw)[:-1], cdr=ros2)


# --------------------------------------------------------------------------------------------
# fuzzing: arbitrary layouts and bytes give a result or an AglocError, nothing else

_names = st.sampled_from(["x", "y", "z", "intensity", "ring", "time", "t", ""])
_fields = st.lists(st.builds(FieldSpec, _names, st.integers(-2, 70), st.integers(-1, 10), st.integers(-1, 5)),
                   max_size=7)


@FUZZ
@given(fields=_fields, width=st.integers(-1, 64), height=st.integers(-1, 8), point_step=st.integers(-1, 70),
       row_step=st.integers(-1, 3000), data=st.binary(max_size=3000), big=st.booleans())
def test_fuzz_pointcloud2_layout(fields: list[FieldSpec], width: int, height: int, point_step: int,
                                 row_step: int, data: bytes, big: bool) -> None:
    c = Cloud(width=width, height=height, point_step=point_step, row_step=row_step,
              data=np.frombuffer(data, np.uint8), fields=fields, is_bigendian=big)
    try:
        out = decode_pointcloud2(c)
    except AglocError:
        return
    n = width * height
    for s in fields:
        assert out[s.name].shape[0] == n
    try:
        scan = _lidar_scan_from_fields(out, 100.0, get_profile("urbannav").lidar, "fuzz", StreamReport())
    except AglocError:
        return
    assert scan.points_lidar.shape[1] == 3 and np.all(np.isfinite(scan.points_lidar))
    assert scan.time_offset.shape == (len(scan),)


@FUZZ
@given(n=st.integers(1, 40), cut=st.integers(0, 200), flips=st.lists(st.tuples(st.integers(0, 10_000),
       st.integers(0, 255)), max_size=6))
def test_fuzz_pointcloud2_damaged_valid_cloud(n: int, cut: int, flips: list[tuple[int, int]]) -> None:
    c = _cloud({"x": np.arange(n, dtype=np.float32), "y": np.ones(n, np.float32), "z": np.ones(n, np.float32),
                "time": np.linspace(0, 0.1, n).astype(np.float32)})
    data = bytearray(np.asarray(c.data).tobytes())
    for pos, val in flips:
        if data:
            data[pos % len(data)] = val
    c.data = np.frombuffer(bytes(data[: max(0, len(data) - cut)]), np.uint8)
    try:
        out = decode_pointcloud2(c)
        _lidar_scan_from_fields(out, 0.0, get_profile("urbannav").lidar, "fuzz", StreamReport())
    except AglocError:
        pass


@FUZZ
@given(raw=st.binary(max_size=400), cdr=st.booleans())
def test_fuzz_livox_bytes(raw: bytes, cdr: bool) -> None:
    try:
        c = decode_livox_custom(raw, cdr=cdr)
    except AglocError:
        return
    assert c.xyz.shape == (len(c), 3)


@functools.cache
def _livox_message(cdr: bool) -> bytes:
    ts = typestore(ros2=cdr)
    P, M = ts.types["livox_ros_driver2/msg/CustomPoint"], ts.types["livox_ros_driver2/msg/CustomMsg"]
    H, T = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    pts = [P(offset_time=i, x=1.0, y=2.0, z=3.0, reflectivity=1, tag=0, line=0) for i in range(4)]
    hdr = H(stamp=T(sec=1, nanosec=0), frame_id="f") if cdr else H(seq=0, stamp=T(sec=1, nanosec=0), frame_id="f")
    msg = M(header=hdr, timebase=0, point_num=4, lidar_id=0, rsvd=np.zeros(3, np.uint8), points=pts)
    return bytes(ts.serialize_cdr(msg, M.__msgtype__) if cdr else ts.serialize_ros1(msg, M.__msgtype__))


@FUZZ
@given(cut=st.integers(0, 120), flips=st.lists(st.tuples(st.integers(0, 500), st.integers(0, 255)), max_size=4),
       cdr=st.booleans())
def test_fuzz_livox_damaged_message(cut: int, flips: list[tuple[int, int]], cdr: bool) -> None:
    raw = bytearray(_livox_message(cdr))
    for pos, val in flips:
        raw[pos % len(raw)] = val
    with contextlib.suppress(AglocError):
        decode_livox_custom(bytes(raw[: max(0, len(raw) - cut)]), cdr=cdr)
