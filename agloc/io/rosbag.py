"""Sensor streams from ROS1 and ROS2 bags, by the topics and message types of a sensor profile.

Every reader opens the bag with ``rosbags.highlevel.AnyReader`` and agloc's typestore
(``agloc.io.msgdefs.typestore``: the standard ROS types plus Livox CustomMsg and NovAtel INSPVAX,
registered from their text definitions), streams one message at a time, and treats the bag as
untrusted input: a missing topic, an empty topic, a message type the profile does not name, a
message that does not deserialize, NaN/Inf values, a cloud without x/y/z, or sizes that disagree
with the bytes present each raise ``BagError`` naming the bag and the topic.

Policies (see docs/sensor-profiles.md):

* LiDAR: points with a NaN/Inf coordinate or time (organised clouds mark missing returns so) and
  points outside ``[min_range_m, max_range_m]`` are dropped and counted in a ``StreamReport``.
* IMU: samples are sorted by header stamp. Samples whose stamp repeats an earlier one exactly are
  dropped and counted; small reorderings are sorted and counted; a step backwards larger than
  ``max_gap_s`` (a clock reset) is a ``BagError``. Gaps longer than ``max_gap_s`` are listed in
  the report and logged.
* GNSS: NavSatFix with status NO_FIX is kept out and counted in ``GnssData.n_no_fix``; covariance
  type UNKNOWN, or a non-positive diagonal, takes the profile's ``default_sigma_m``.

Times are header stamps in seconds (float64) on the sensor clock.
"""

from __future__ import annotations

import io
import logging
import struct
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agloc.config import CameraSensor, ImuSensor, LidarSensor, SensorProfile
from agloc.errors import AglocError, BagError
from agloc.io.pointcloud2 import decode_livox_custom, decode_pointcloud2
from agloc.sensors.data import (
    STATUS_FIX,
    STATUS_NO_FIX,
    BagSummary,
    GnssData,
    ImageFrame,
    ImuData,
    InsSolution,
    LidarScan,
)

log = logging.getLogger(__name__)

NAVSATFIX = "sensor_msgs/msg/NavSatFix"
IMU = "sensor_msgs/msg/Imu"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"

_COV_UNKNOWN = 0
_COV_DIAGONAL_KNOWN = 2
_STAMP_MATCH_S = 1e-6
_MAX_IMAGE_PIXELS = 100_000_000
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3}


@dataclass
class StreamReport:
    """What a reader dropped, reordered or found missing while reading one topic.

    gaps: (t_before, t_after) header stamps, s, around each gap longer than the allowed one.
    """

    bag: str = ""
    topic: str = ""
    n_messages: int = 0
    n_points: int = 0
    n_nonfinite: int = 0
    n_out_of_range: int = 0
    n_duplicates: int = 0
    n_reordered: int = 0
    n_no_fix: int = 0
    gaps: list[tuple[float, float]] = field(default_factory=list)


# --------------------------------------------------------------------------------------------
# opening and topic lookup


def _is_ros2(path: Path) -> bool:
    return path.suffix != ".bag"


def _require_regular_bag(path: Path) -> None:
    """A ROS 1 bag is a regular file; a ROS 2 bag a folder of regular files (metadata.yaml and its
    storage files) or one storage file: a FIFO or a device in their place would hang the reader."""
    from agloc.io.regular import require_regular_file

    if path.is_dir():
        for child in sorted(path.iterdir()):
            if not child.is_dir():
                require_regular_file(child, "ROS 2 bag's file", BagError)
    else:
        require_regular_file(path, "bag", BagError)


class _Bag:
    """An open AnyReader with bag-path-aware errors."""

    def __init__(self, path: str | Path) -> None:
        from rosbags.highlevel import AnyReader

        from agloc.io.msgdefs import typestore

        self.path = Path(path)
        self.where = str(self.path)
        if not self.path.exists():
            raise BagError(f"{self.where}: bag not found")
        self.ros2 = _is_ros2(self.path)
        _require_regular_bag(self.path)
        try:
            self.reader = AnyReader([self.path], default_typestore=typestore(ros2=self.ros2))
            self.reader.open()
        except Exception as exc:  # rosbags raises several types on corrupt or foreign files
            raise BagError(f"{self.where}: cannot open as a ROS{'2' if self.ros2 else '1'} bag: {exc}") from None

    def __enter__(self) -> _Bag:
        return self

    def __str__(self) -> str:  # error messages name the bag file
        return self.where

    def __fspath__(self) -> str:
        return str(self.path)

    def __exit__(self, *exc: object) -> None:
        try:
            self.reader.close()
        except Exception:  # noqa: S110 - closing a broken bag must not mask the first error
            log.debug("closing %s failed", self.where, exc_info=True)

    def topics(self) -> dict[str, tuple[str, int]]:
        return {t: (i.msgtype or "?", int(i.msgcount)) for t, i in self.reader.topics.items()}

    def connections(self, topic: str, msgtypes: Sequence[str], role: str) -> list[Any]:
        conns = [c for c in self.reader.connections if c.topic == topic]
        if not conns:
            have = ", ".join(f"{t} ({m})" for t, (m, _) in sorted(self.topics().items())) or "no topics"
            raise BagError(f"{self.where}: {role} topic {topic!r} not in the bag; the bag has: {have}")
        wrong = sorted({c.msgtype for c in conns if c.msgtype not in msgtypes})
        if wrong:
            raise BagError(f"{self.where}: topic {topic!r} carries {', '.join(wrong)}, but the profile's "
                           f"{role} expects {' or '.join(msgtypes)}")
        if sum(c.msgcount for c in conns) == 0:
            raise BagError(f"{self.where}: {role} topic {topic!r} has no messages")
        return conns

    def messages(self, conns: list[Any], topic: str, start_ns: int | None = None,
                 ) -> Iterator[tuple[Any, int, bytes]]:
        """The messages of ``conns`` in receive-time order, from receive time ``start_ns`` (ns) on:
        the readers skip what is before it by their index, without reading its data."""
        try:
            yield from self.reader.messages(connections=conns, start=start_ns)
        except AglocError:
            raise
        except Exception as exc:
            raise BagError(f"{self.where}: topic {topic!r}: reading the bag failed: {exc}") from None

    def deserialize(self, raw: bytes, msgtype: str, topic: str) -> Any:
        try:
            return self.reader.deserialize(raw, msgtype)
        except Exception as exc:
            raise BagError(f"{self.where}: topic {topic!r}: a {msgtype} message does not deserialize "
                           f"(truncated or malformed): {exc}") from None


BagSource = str | Path | _Bag
"""A bag's path, or a bag opened once with :func:`open_bag` for several reads."""


def open_bag(path: str | Path) -> _Bag:
    """The bag at ``path`` opened for several reads (a context manager): each read given a path opens
    the bag and reads its whole index (0.7 s for a 250 s drive's bag), so the ingest's four reads
    share one."""
    return _Bag(path)


@contextmanager
def _opened(source: BagSource) -> Iterator[_Bag]:
    """``source`` itself when it is an open bag (left open), else the bag at that path, closed after."""
    if isinstance(source, _Bag):
        yield source
        return
    with _Bag(source) as bag:
        yield bag


@contextmanager
def _msg_fields(where: str, msgtype: str) -> Iterator[None]:
    """Turn a message that lacks the fields agloc reads (a foreign definition) into a BagError."""
    try:
        yield
    except (AttributeError, TypeError, ValueError, IndexError, KeyError) as exc:
        raise BagError(f"{where}: a {msgtype} message lacks the fields agloc reads ({exc}); the bag's "
                       "message definition differs from the standard one") from None


def _stamp(msg: Any) -> float:
    st = msg.header.stamp
    return float(st.sec) + float(st.nanosec) * 1e-9


# --------------------------------------------------------------------------------------------
# summary


def _record_times(bag: _Bag) -> dict[str, np.ndarray]:
    """Per topic, the sorted record times (int64 ns) of all its messages.

    ROS1 bags index every message's record time per connection, so the times come without reading
    any message data; other bags are read through.
    """
    parts: dict[str, list[np.ndarray]] = {}
    owners: dict[int, Any] = {id(c.owner): c.owner for c in bag.reader.connections}
    if owners and all(isinstance(getattr(o, "indexes", None), dict) for o in owners.values()):
        for o in owners.values():
            for c in o.connections:
                idx = o.indexes.get(c.id) or []
                if idx:
                    parts.setdefault(c.topic, []).append(
                        np.fromiter((int(e.time) for e in idx), dtype=np.int64, count=len(idx)))
    else:
        seen: dict[str, list[int]] = {}
        for conn, t_ns, _raw in bag.messages(list(bag.reader.connections), "*"):
            seen.setdefault(conn.topic, []).append(int(t_ns))
        parts = {t: [np.asarray(v, dtype=np.int64)] for t, v in seen.items()}
    return {t: np.sort(np.concatenate(v)) for t, v in parts.items()}


def largest_gap(times_s: np.ndarray) -> tuple[float, float]:
    """(largest step between consecutive sorted ``times_s``, the time it starts at), s; (nan, nan)
    with fewer than two times."""
    t = np.asarray(times_s, dtype=np.float64)
    if t.size < 2:
        return float("nan"), float("nan")
    steps = np.diff(t)
    k = int(np.argmax(steps))
    return float(steps[k]), float(t[k])


def bag_summary(path: str | Path) -> BagSummary:
    """Per topic: message type, count, first/last bag record time (s), mean rate (Hz) and the
    largest gap between consecutive record times (``max_gap_s``, starting at ``max_gap_at``, s)."""
    with _Bag(path) as bag:
        topics: dict[str, dict[str, object]] = {}
        times = _record_times(bag)
        first = {t: int(v[0]) for t, v in times.items() if v.size}
        last = {t: int(v[-1]) for t, v in times.items() if v.size}
        for topic, (msgtype, count) in sorted(bag.topics().items()):
            t0 = first[topic] * 1e-9 if topic in first else float("nan")
            t1 = last[topic] * 1e-9 if topic in last else float("nan")
            rate = (count - 1) / (t1 - t0) if count > 1 and t1 > t0 else float("nan")
            # steps in integer ns first: float seconds of 1.6e9 carry only ~0.2 us
            ns = times.get(topic, np.empty(0, np.int64))
            gap, at = largest_gap((ns - ns[0]) * 1e-9) if ns.size else (float("nan"), float("nan"))
            topics[topic] = {"msgtype": msgtype, "count": count, "first_stamp": t0, "last_stamp": t1,
                             "rate_hz": rate, "max_gap_s": gap, "max_gap_at": at + t0 if ns.size else at}
        if not topics or all(v["count"] == 0 for v in topics.values()):
            raise BagError(f"{bag.where}: the bag is empty (no messages)")
        starts = [v for v in first.values()]
        ends = [v for v in last.values()]
        duration = (max(ends) - min(starts)) * 1e-9 if starts else 0.0
        return BagSummary(path=bag.where, duration_s=duration, topics=topics)


# --------------------------------------------------------------------------------------------
# LiDAR


def _lidar_scan_from_fields(f: dict[str, np.ndarray], stamp: float, lidar: LidarSensor, where: str,
                            report: StreamReport) -> LidarScan:
    missing = [k for k in ("x", "y", "z") if k not in f]
    if missing:
        raise BagError(f"{where}: cloud at {stamp:.6f} has no {'/'.join(missing)} field(s); "
                       f"fields present: {', '.join(sorted(f)) or 'none'}")
    for k in ("x", "y", "z"):
        if f[k].ndim != 1:
            raise BagError(f"{where}: cloud field {k!r} must have count 1")
    x, y, z = (f[k].astype(np.float64) for k in ("x", "y", "z"))
    n = x.shape[0]
    if lidar.time_field in f and f[lidar.time_field].ndim == 1:
        t = f[lidar.time_field].astype(np.float64) * lidar.time_scale
        offset = t if lidar.time_relative else t - stamp
    else:
        offset = np.zeros(n)
    r2 = x * x
    r2 += y * y
    r2 += z * z
    ok = np.isfinite(r2) & np.isfinite(offset)
    if not np.all(ok):
        # r2 also overflows for huge finite coordinates: count only true NaN/Inf as non-finite
        finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(z) & np.isfinite(offset)
        report.n_nonfinite += int(n - np.count_nonzero(finite))
        ok &= finite
    in_range = ok & (r2 >= lidar.min_range_m**2) & (r2 <= lidar.max_range_m**2)
    report.n_out_of_range += int(np.count_nonzero(ok) - np.count_nonzero(in_range))
    idx = np.flatnonzero(in_range)
    offset = offset[idx]
    if offset.size:
        limit = max(1.0, 5.0 / lidar.rate_hz)
        worst = float(np.max(np.abs(offset)))
        if worst > limit:
            raise BagError(f"{where}: per-point time field {lidar.time_field!r} puts points {worst:.3f} s from "
                           f"the header stamp (limit {limit:.1f} s); check time_relative/time_scale")
    points = np.empty((idx.size, 3), dtype=np.float32)
    points[:, 0], points[:, 1], points[:, 2] = f["x"][idx], f["y"][idx], f["z"][idx]
    inten = f.get("intensity", f.get("reflectivity"))
    ring = f.get("ring")
    if ring is not None and ring.ndim == 1:
        ring_kept = ring[idx]
        if ring_kept.size and (not np.all(np.isfinite(ring_kept)) or np.min(ring_kept) < 0
                               or np.max(ring_kept) > np.iinfo(np.uint16).max):
            raise BagError(f"{where}: ring values outside 0-65535 in cloud at {stamp:.6f}")
        ring_out: np.ndarray | None = ring_kept.astype(np.uint16)
    else:
        ring_out = None
    inten_out = None
    if inten is not None and inten.ndim == 1:
        inten_out = inten[idx].astype(np.float32)
        if not np.all(np.isfinite(inten_out)):
            raise BagError(f"{where}: intensity holds NaN/Inf in cloud at {stamp:.6f}")
    return LidarScan(stamp=stamp, points_lidar=points, time_offset=offset,
                     intensity=inten_out, ring=ring_out)


SEEK_GUARD_S = 2.0
"""A windowed LiDAR read (``iter_scans`` with start/end) starts reading where the header stamps are
at least this far before ``start`` and stops at the first stamps this far after ``end``. So it
gives exactly the scans a read of the whole topic gives as long as the topic's header stamps, in
receive order, never step back by more than this (a driver stamps its sweeps in order; 2 s is 20
sweeps at 10 Hz, far more than a recorder's queue reorders)."""
_SEEK_TRIES = 6
_RUN = 3  # a seek point and the stop are each judged on this many consecutive stamps, not one outlier
_PREFILTER_S = 1e-6  # the header bytes' stamp only skips a message this clearly outside the window


def _first_messages(messages: Iterator[tuple[Any, int, bytes]], n: int) -> list[tuple[Any, int, bytes]]:
    out: list[tuple[Any, int, bytes]] = []
    try:
        for m in messages:
            out.append(m)
            if len(out) >= n:
                break
    finally:
        close = getattr(messages, "close", None)
        if close is not None:
            close()
    return out


def _seek_ns(bag: _Bag, conns: list[Any], topic: str, start: float, where: str) -> int | None:
    """A receive time (int ns) from which reading ``topic`` misses no message with header stamp >=
    ``start`` (under ``SEEK_GUARD_S``'s assumption); None: read from the topic's first message.

    The receive (record) time and the header stamp differ by the transport's and driver's latency
    (a sweep is stamped at its start and received after its end), by a clock offset (a bag recorded
    on another machine's clock, a replayed bag) or not at all (a simulator). So the lag is measured
    on the topic's first message, the reader seeks to ``start - 2 guards`` plus that lag, and the
    messages found there must be stamped at least one guard before ``start``; if not (the lag
    shrank: stamps run ahead of receive times), the seek steps back by what it missed and tries
    again, and after a few tries reads from the top.
    """
    head = _first_messages(bag.messages(conns, topic), 1)
    if not head:
        return None
    t0_ns = int(head[0][1])
    s0 = _header_stamp(head[0][2], bag.ros2, where)
    if s0 >= start - SEEK_GUARD_S:
        return None  # the window begins within a guard of the topic's first message
    guard_ns = int(round(SEEK_GUARD_S * 1e9))
    seek = int(round((start - s0) * 1e9)) - 2 * guard_ns + t0_ns
    for k in range(_SEEK_TRIES):
        if seek <= t0_ns:
            return None
        found = _first_messages(bag.messages(conns, topic, start_ns=seek), _RUN)
        if found:
            s = max(_header_stamp(raw, bag.ros2, where) for _c, _t, raw in found)
            if s < start - SEEK_GUARD_S:
                return seek
            seek -= int(round((s - start) * 1e9)) + 2 * guard_ns + k * guard_ns
        else:  # nothing received after the seek: the window lies past the topic's end, or the lag shrank
            seek -= (2 + k) * guard_ns
    log.debug("%s: no seek point found for a read from %.3f s; reading from the first message", where, start)
    return None


def _window_messages(bag: _Bag, conns: list[Any], topic: str, start: float | None, end: float | None,
                     where: str) -> Iterator[tuple[Any, bytes]]:
    """(connection, raw) of the messages of ``topic`` that may have start <= header stamp <= end,
    read from the seek point of ``start`` and up to the first run of header stamps a guard past
    ``end`` (see ``SEEK_GUARD_S``; a run, so that one message's wrong stamp does not end the read).
    The stamp is read from the message's first bytes (its std_msgs/Header), so a message outside
    the window costs its read, not its deserialization or decode."""
    seek = None if start is None else _seek_ns(bag, conns, topic, start, where)
    lo = -np.inf if start is None else start - _PREFILTER_S
    hi = np.inf if end is None else end + _PREFILTER_S
    stop = np.inf if end is None else end + SEEK_GUARD_S
    latest = -np.inf
    warned = False
    past = 0
    for conn, _t, raw in bag.messages(conns, topic, start_ns=seek):
        s = _header_stamp(raw, bag.ros2, where)
        past = past + 1 if s > stop else 0
        if past >= _RUN:
            return  # receive order follows the stamps: nothing later is in the window
        if s < latest - SEEK_GUARD_S and not warned:
            warned = True
            log.warning("%s: header stamps step back from %.3f to %.3f s in receive order; a read of a time "
                        "window assumes steps back under %.0f s and may miss scans of this bag near the "
                        "window's ends", where, latest, s, SEEK_GUARD_S)
        latest = max(latest, s)
        if lo <= s <= hi:
            yield conn, raw


def iter_scans(path: str | Path, lidar: LidarSensor, *, start: float | None = None, end: float | None = None,
               report: StreamReport | None = None, seek: bool = True) -> Iterator[LidarScan]:
    """Stream the LiDAR scans of ``lidar.topic`` with start <= header stamp <= end.

    PointCloud2 or Livox CustomMsg by ``lidar.msgtype``. Per-point time becomes seconds relative
    to the header stamp (``time_field`` x ``time_scale``, minus the stamp when not
    ``time_relative``; Livox: ``timebase`` + ``offset_time`` when the timebase is within 1 s of the
    header stamp, else ``offset_time`` relative to the header). Dropped points are counted in
    ``report``.

    With ``start``/``end`` (an odometry chunk's window) the read seeks: the bag's reader skips, by its
    index, the messages received before the window's seek point, a message outside the window is
    skipped by the stamp in its header bytes before it is deserialized or decoded, and the read ends a
    guard after ``end`` (``SEEK_GUARD_S``: the scans are exactly those of the whole topic filtered by
    header stamp while its stamps never step back by more). ``seek=False`` reads and decodes every
    message from the topic's first, the reference the windowed read is tested and benchmarked against.
    """
    rep = report if report is not None else StreamReport()
    with _Bag(path) as bag:
        rep.bag, rep.topic = bag.where, lidar.topic
        where = f"{bag.where}: topic {lidar.topic!r}"
        conns = bag.connections(lidar.topic, [lidar.msgtype], "lidar")
        livox = lidar.msgtype != POINTCLOUD2
        wanted = {"x", "y", "z", lidar.time_field, "intensity", "reflectivity", "ring"}
        if seek and (start is not None or end is not None):
            stream: Iterator[tuple[Any, bytes]] = _window_messages(bag, conns, lidar.topic, start, end, where)
        else:
            stream = ((conn, raw) for conn, _t, raw in bag.messages(conns, lidar.topic))
        for conn, raw in stream:
            if livox:
                cloud = decode_livox_custom(raw, cdr=bag.ros2, where=where)
                stamp = cloud.stamp
                if (start is not None and stamp < start) or (end is not None and stamp > end):
                    continue
                base = cloud.timebase_ns * 1e-9
                shift = base - stamp if cloud.timebase_ns and abs(base - stamp) < 1.0 else 0.0
                fields = {"x": cloud.xyz[:, 0], "y": cloud.xyz[:, 1], "z": cloud.xyz[:, 2],
                          "intensity": cloud.reflectivity, "ring": cloud.line,
                          lidar.time_field: cloud.offset_time_ns.astype(np.float64) + shift / lidar.time_scale}
                sensor = lidar if lidar.time_relative else lidar.model_copy(update={"time_relative": True})
            else:
                msg = bag.deserialize(raw, conn.msgtype, lidar.topic)
                with _msg_fields(where, conn.msgtype):
                    stamp = _stamp(msg)
                if (start is not None and stamp < start) or (end is not None and stamp > end):
                    continue
                fields = decode_pointcloud2(msg, where=f"{where} at {stamp:.6f}", wanted=wanted)
                sensor = lidar
            if not np.isfinite(stamp):
                raise BagError(f"{where}: header stamp is not finite")
            rep.n_messages += 1
            scan = _lidar_scan_from_fields(fields, stamp, sensor, where, rep)
            rep.n_points += len(scan)
            yield scan
    if rep.n_nonfinite or rep.n_out_of_range:
        log.info("%s %s: dropped %d non-finite and %d out-of-range points over %d scans", rep.bag,
                 rep.topic, rep.n_nonfinite, rep.n_out_of_range, rep.n_messages)


# --------------------------------------------------------------------------------------------
# IMU


def imu_gaps(stamps: np.ndarray, max_gap_s: float) -> list[tuple[float, float]]:
    """(t_before, t_after) around every step of sorted ``stamps`` longer than ``max_gap_s``."""
    s = np.asarray(stamps, dtype=np.float64)
    idx = np.flatnonzero(np.diff(s) > max_gap_s)
    return [(float(s[i]), float(s[i + 1])) for i in idx]


_ROS1_IMU_MD5 = "6a62c6daae103f4ff57a132d6f95cec2"
"""The md5 of sensor_msgs/Imu's ROS1 definition, as a bag's connection records it."""

_ROS1_IMU_BODY = np.dtype([("q", "<f8", 4), ("q_cov", "<f8", 9), ("w", "<f8", 3), ("w_cov", "<f8", 9),
                           ("a", "<f8", 3), ("a_cov", "<f8", 9)])
"""A ROS1 sensor_msgs/Imu after its header (seq, stamp, frame_id): fixed-size float64 fields, in order."""


def _imu_message_row(bag: _Bag, raw: bytes, msgtype: str, topic: str) -> tuple[tuple[float, ...], bool]:
    """One Imu message through rosbags: its row [stamp, acc, gyro, orientation xyzw] and whether it
    carries an orientation (orientation_covariance[0] != -1); a field it lacks is a BagError naming the
    bag, the topic and the type."""
    m = bag.deserialize(raw, msgtype, topic)
    with _msg_fields(f"{bag.where}: topic {topic!r}", msgtype):
        q, a, w = m.orientation, m.linear_acceleration, m.angular_velocity
        return ((_stamp(m), float(a.x), float(a.y), float(a.z), float(w.x), float(w.y), float(w.z),
                 float(q.x), float(q.y), float(q.z), float(q.w)), float(m.orientation_covariance[0]) != -1.0)


def _ros1_imu_rows(raws: list[bytes], bag: _Bag, topic: str) -> tuple[np.ndarray, bool]:
    """(N, 11) rows [stamp, acc, gyro, orientation xyzw] of ROS1 Imu messages, and whether every one
    carries an orientation, decoded as arrays: rosbags' message objects took 2-4 s for the 99k samples
    of a 1 km drive, on the build's critical path. Messages of one frame_id length are decoded in one
    ``np.frombuffer``; a message whose size does not match its layout goes through rosbags (whose error
    names the bag). Equal to :meth:`_Bag.deserialize`'s fields, value for value (tests/test_rosbag.py)."""
    n = len(raws)
    out = np.empty((n, 11), np.float64)
    has_orientation = True
    by_len: dict[int, list[int]] = {}
    for k, raw in enumerate(raws):
        name_len = int.from_bytes(raw[12:16], "little") if len(raw) >= 16 else -1
        by_len.setdefault(name_len if len(raw) == 16 + name_len + _ROS1_IMU_BODY.itemsize else -1, []).append(k)
    for name_len, idx in by_len.items():
        if name_len < 0:
            for k in idx:
                row, oriented = _imu_message_row(bag, raws[k], IMU, topic)
                out[k] = row
                has_orientation &= oriented
            continue
        rec = np.dtype([("seq", "<u4"), ("sec", "<u4"), ("nsec", "<u4"), ("len", "<u4"), ("frame", "V", name_len)]
                       if name_len else [("seq", "<u4"), ("sec", "<u4"), ("nsec", "<u4"), ("len", "<u4")])
        full = np.dtype([("h", rec), ("b", _ROS1_IMU_BODY)])
        buf = np.frombuffer(b"".join(raws[k] for k in idx), dtype=full)
        h, b = buf["h"], buf["b"]
        ii = np.asarray(idx)
        out[ii, 0] = h["sec"].astype(np.float64) + h["nsec"].astype(np.float64) * 1e-9
        out[ii, 1:4] = b["a"]
        out[ii, 4:7] = b["w"]
        out[ii, 7:11] = b["q"]
        has_orientation &= bool(np.all(b["q_cov"][:, 0] != -1.0))
    return out, has_orientation


def read_imu(path: BagSource, imu: ImuSensor, *, report: StreamReport | None = None) -> ImuData:
    """All samples of ``imu.topic``, sorted by header stamp, duplicates dropped (counted).

    Returns ImuData with acc (m/s^2), gyro (rad/s) and orientation (x y z w) when every message
    carries one (orientation_covariance[0] != -1 and a unit quaternion). Gaps longer than
    ``imu.max_gap_s`` are logged and listed in ``report.gaps``.
    """
    rep = report if report is not None else StreamReport()
    with _opened(path) as bag:
        rep.bag, rep.topic = bag.where, imu.topic
        where = f"{bag.where}: topic {imu.topic!r}"
        conns = bag.connections(imu.topic, [imu.msgtype], "imu")
        rows: list[tuple[float, ...]] = []
        has_orientation = True
        # arrays for the standard ROS1 definition (its md5); any other goes message by message
        fast = not bag.ros2 and all(c.msgtype == IMU and getattr(c, "digest", "") == _ROS1_IMU_MD5 for c in conns)
        raws: list[bytes] = []
        for conn, _t, raw in bag.messages(conns, imu.topic):
            if fast:
                raws.append(raw)
                continue
            row, oriented = _imu_message_row(bag, raw, conn.msgtype, imu.topic)
            rows.append(row)
            has_orientation &= oriented
        if fast:
            data, has_orientation = _ros1_imu_rows(raws, bag, imu.topic)
        else:
            data = np.asarray(rows, dtype=np.float64).reshape(-1, 11)
    rep.n_messages = data.shape[0]
    if not np.all(np.isfinite(data[:, :7])):
        k = int(np.flatnonzero(~np.all(np.isfinite(data[:, :7]), axis=1))[0])
        raise BagError(f"{where}: IMU sample {k} (stamp {data[k, 0]!r}) holds NaN or Inf")
    back = np.diff(data[:, 0])
    if back.size and float(np.min(back)) < -imu.max_gap_s:
        k = int(np.argmin(back))
        raise BagError(f"{where}: IMU stamps jump back {-back[k]:.3f} s at sample {k + 1} "
                       f"(more than max_gap_s {imu.max_gap_s}); the clock was reset or bags were merged")
    rep.n_reordered = int(np.count_nonzero(back < 0))
    order = np.argsort(data[:, 0], kind="stable")
    data = data[order]
    keep = np.concatenate([[True], np.diff(data[:, 0]) > 0])
    rep.n_duplicates = int(np.count_nonzero(~keep))
    data = data[keep]
    if rep.n_duplicates or rep.n_reordered:
        log.warning("%s: %d duplicated IMU stamps dropped, %d out-of-order samples sorted",
                    where, rep.n_duplicates, rep.n_reordered)
    rep.gaps = imu_gaps(data[:, 0], imu.max_gap_s)
    for t0, t1 in rep.gaps[:20]:
        log.warning("%s: IMU gap of %.3f s from %.6f to %.6f", where, t1 - t0, t0, t1)
    orientation = None
    if has_orientation:
        qn = np.linalg.norm(data[:, 7:11], axis=1)
        if np.all(np.isfinite(data[:, 7:11])) and np.all(np.abs(qn - 1.0) < 1e-3):
            orientation = data[:, 7:11].copy()
    return ImuData(stamps=data[:, 0].copy(), acc=data[:, 1:4].copy(), gyro=data[:, 4:7].copy(),
                   orientation=orientation)


# --------------------------------------------------------------------------------------------
# GNSS and INS


def _navsatfix(bag: _Bag, topic: str, default_sigma_m: float, rep: StreamReport) -> GnssData:
    where = f"{bag.where}: topic {topic!r}"
    conns = bag.connections(topic, [NAVSATFIX], "gnss")
    stamps, lat, lon, h, cov, status = [], [], [], [], [], []
    n_no_fix = 0
    default = np.eye(3) * default_sigma_m**2
    for conn, _t, raw in bag.messages(conns, topic):
        m = bag.deserialize(raw, conn.msgtype, topic)
        rep.n_messages += 1
        with _msg_fields(where, conn.msgtype):
            st = int(m.status.status)
            if st == STATUS_NO_FIX:
                n_no_fix += 1
                continue
            t = _stamp(m)
            vals = (t, float(m.latitude), float(m.longitude), float(m.altitude))
            c = np.asarray(m.position_covariance, dtype=np.float64).reshape(3, 3)
            ctype = int(m.position_covariance_type)
        if not all(np.isfinite(vals)):
            raise BagError(f"{where}: fix at {t!r} (status {st}) holds NaN or Inf")
        if not (-90.0 <= vals[1] <= 90.0 and -180.0 <= vals[2] <= 180.0):
            raise BagError(f"{where}: fix at {t:.6f} has latitude {vals[1]} / longitude {vals[2]} out of range")
        if ctype == _COV_DIAGONAL_KNOWN:
            c = np.diag(np.diag(c))
        if ctype == _COV_UNKNOWN or not np.all(np.isfinite(c)) or np.any(np.diag(c) <= 0):
            c = default
        stamps.append(t)
        lat.append(vals[1])
        lon.append(vals[2])
        h.append(vals[3])
        cov.append(c)
        status.append(st)
    rep.n_no_fix = n_no_fix
    if n_no_fix:
        log.info("%s: %d NO_FIX messages kept out", where, n_no_fix)
    s = np.asarray(stamps, dtype=np.float64)
    order = np.argsort(s, kind="stable")
    keep = np.concatenate([[True], np.diff(s[order]) > 0]) if s.size else np.zeros(0, bool)
    rep.n_duplicates = int(np.count_nonzero(~keep))
    idx = order[keep]
    return GnssData(stamps=s[idx], lat=np.asarray(lat)[idx] if lat else np.zeros(0),
                    lon=np.asarray(lon)[idx] if lon else np.zeros(0), h=np.asarray(h)[idx] if h else np.zeros(0),
                    cov_enu=np.asarray(cov).reshape(-1, 3, 3)[idx], status=np.asarray(status, np.int8)[idx],
                    n_no_fix=n_no_fix)


INSPVAX_TYPES = ("novatel_msgs/msg/INSPVAX", "novatel_gps_msgs/msg/Inspvax")
"""INSPVAX message types read: novatel_span_driver's (UrbanNav, UrbanLoco) and novatel_gps_driver's."""


def _inspvax_stamp(m: Any, leap_seconds: int) -> tuple[float, str]:
    """Stamp of one INSPVAX message and where it came from ("header" or "gps")."""
    h = m.header
    if hasattr(h, "stamp"):
        return _stamp(m), "header"
    # novatel_span_driver's CommonHeader: GPS week and milliseconds of week, no ROS stamp
    from agloc.io.span import gps_to_unix

    return float(gps_to_unix(float(h.gps_week), float(h.gps_week_seconds) * 1e-3, leap_seconds)), "gps"


def _has_solution(m: Any) -> bool:
    pt = m.position_type
    if isinstance(pt, str):
        return pt.strip().upper() not in ("", "NONE")
    return int(pt) != 0


def read_inspvax(path: BagSource, topic: str, *, leap_seconds: int = 18) -> InsSolution:
    """NovAtel INSPVAX messages of ``topic`` as an InsSolution (sorted by stamp).

    The stamp is the ROS header stamp; messages of novatel_span_driver's definition (a NovAtel
    CommonHeader instead of a ROS header, as in UrbanNav's bags) are stamped with their GPS week and
    milliseconds of week converted to unix time (``leap_seconds``). h = altitude (above mean sea
    level) + undulation, so ellipsoidal; rpy_deg = roll, pitch, azimuth; vel_enu = east, north, up
    velocity; std_enu = longitude, latitude, altitude std. Messages with position_type NONE carry
    no solution and are skipped.
    """
    with _opened(path) as bag:
        where = f"{bag.where}: topic {topic!r}"
        conns = bag.connections(topic, INSPVAX_TYPES, "reference INSPVAX")
        rows = []
        sources: set[str] = set()
        for conn, _t, raw in bag.messages(conns, topic):
            m = bag.deserialize(raw, conn.msgtype, topic)
            try:
                if not _has_solution(m):
                    continue
                stamp, src = _inspvax_stamp(m, leap_seconds)
                rows.append((stamp, m.latitude, m.longitude, float(m.altitude) + float(m.undulation),
                             m.roll, m.pitch, m.azimuth, m.east_velocity, m.north_velocity, m.up_velocity,
                             m.longitude_std, m.latitude_std, m.altitude_std))
            except (AttributeError, TypeError, ValueError) as exc:
                raise BagError(f"{where}: a {conn.msgtype} message lacks the fields agloc reads ({exc}); "
                               "the bag's definition differs from NovAtel INSPVAX") from None
            sources.add(src)
        if "gps" in sources:
            log.info("%s: INSPVAX stamped from its GPS week/seconds (%d leap seconds)", where, leap_seconds)
    if not rows:
        raise BagError(f"{where}: no INSPVAX message carries a solution (all position_type NONE)")
    a = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise BagError(f"{where}: an INSPVAX message holds NaN or Inf")
    a = a[np.argsort(a[:, 0], kind="stable")]
    keep = np.concatenate([[True], np.diff(a[:, 0]) > 0])
    if not np.all(keep):
        log.warning("%s: %d duplicated INSPVAX stamps dropped", where, int(np.count_nonzero(~keep)))
    a = a[keep]
    return InsSolution(stamps=a[:, 0].copy(), lat=a[:, 1].copy(), lon=a[:, 2].copy(), h=a[:, 3].copy(),
                       rpy_deg=a[:, 4:7].copy(), vel_enu=a[:, 7:10].copy(), std_enu=np.abs(a[:, 10:13]))


def _gnss_from_ins(ins: InsSolution, default_sigma_m: float) -> GnssData:
    n = len(ins)
    if ins.std_enu is not None:
        var = np.maximum(ins.std_enu, 1e-3) ** 2
        cov = np.zeros((n, 3, 3))
        cov[:, [0, 1, 2], [0, 1, 2]] = var
    else:
        cov = np.repeat((np.eye(3) * default_sigma_m**2)[None], n, axis=0)
    return GnssData(stamps=ins.stamps.copy(), lat=ins.lat.copy(), lon=ins.lon.copy(), h=ins.h.copy(),
                    cov_enu=cov, status=np.full(n, STATUS_FIX, dtype=np.int8), n_no_fix=0)


def read_gnss(path: BagSource, profile: SensorProfile, *, span_file: str | None = None,
              report: StreamReport | None = None) -> GnssData:
    """GNSS positions as the profile sources them (``profile.gnss.source``).

    fix: the NavSatFix topic (NO_FIX kept out and counted); inspvax: the reference INSPVAX topic
    (std -> covariance); span: ``span_file`` or ``profile.reference.span_file`` (SPAN-CPT text);
    none: an empty GnssData.
    """
    rep = report if report is not None else StreamReport()
    g = profile.gnss
    if g.source == "fix":
        if not g.topic:
            raise BagError(f"{path}: profile {profile.name!r} sources GNSS from a fix topic but names none")
        with _opened(path) as bag:
            rep.bag, rep.topic = bag.where, g.topic
            return _navsatfix(bag, g.topic, g.default_sigma_m, rep)
    if g.source == "inspvax":
        topic = profile.reference.inspvax_topic
        if not topic:
            raise BagError(f"{path}: profile {profile.name!r} sources GNSS from INSPVAX but names no "
                           "reference.inspvax_topic")
        ins = read_inspvax(path, topic)
        rep.bag, rep.topic, rep.n_messages = str(path), topic, len(ins)
        return _gnss_from_ins(ins, g.default_sigma_m)
    if g.source == "span":
        from agloc.io.span import parse_span_file

        f = span_file or profile.reference.span_file
        if not f:
            raise BagError(f"{path}: profile {profile.name!r} sources GNSS from a SPAN file but none is given "
                           "(reference.span_file or the sequence's span_file)")
        ins = parse_span_file(f)
        rep.bag, rep.topic, rep.n_messages = str(f), "", len(ins)
        return _gnss_from_ins(ins, g.default_sigma_m)
    z = np.zeros(0)
    return GnssData(stamps=z, lat=z.copy(), lon=z.copy(), h=z.copy(), cov_enu=np.zeros((0, 3, 3)),
                    status=np.zeros(0, np.int8), n_no_fix=0)


# --------------------------------------------------------------------------------------------
# camera


def _header_stamp(raw: bytes, ros2: bool, where: str) -> float:
    """The header stamp (s) of a serialized message whose first field is a std_msgs/Header (Image,
    CompressedImage), read without deserializing the rest: a camera topic is most of a bag's bytes,
    and its stamps are needed for every frame, its pixels only for the frames released."""
    if len(raw) < 12:
        raise BagError(f"{where}: a message of {len(raw)} bytes is too short for its header (truncated)")
    if ros2:  # CDR: 4-byte encapsulation header (byte 1: 0 big, 1 little endian), then int32 sec, uint32 nanosec
        sec, nsec = struct.unpack("<iI" if raw[1] == 1 else ">iI", raw[4:12])
    else:  # ROS1: uint32 seq, uint32 sec, uint32 nsec
        _seq, sec, nsec = struct.unpack("<III", raw[:12])
    return float(sec) + float(nsec) * 1e-9


def image_stamps(path: BagSource, camera: CameraSensor) -> np.ndarray:
    """(N,) header stamps (s) of ``camera.topic`` in bag order; no image is decoded."""
    with _opened(path) as bag:
        conns = bag.connections(camera.topic, [camera.msgtype], "camera")
        where = f"{bag.where}: topic {camera.topic!r}"
        out = [_header_stamp(raw, bag.ros2, where) for _conn, _t, raw in bag.messages(conns, camera.topic)]
    s = np.asarray(out, dtype=np.float64)
    if not np.all(np.isfinite(s)):
        raise BagError(f"{path}: topic {camera.topic!r}: an image header stamp is not finite")
    return s


def _decode_raw_image(m: Any, camera: CameraSensor, where: str) -> np.ndarray:
    enc = str(m.encoding)
    ch = _CHANNELS.get(enc)
    if ch is None:
        raise BagError(f"{where}: image encoding {enc!r} is not supported (rgb8, bgr8, rgba8, bgra8, mono8)")
    w, h, step = int(m.width), int(m.height), int(m.step)
    if w <= 0 or h <= 0 or w * h > _MAX_IMAGE_PIXELS:
        raise BagError(f"{where}: image size {w} x {h} is empty or over {_MAX_IMAGE_PIXELS} pixels")
    data = np.asarray(m.data, dtype=np.uint8).reshape(-1)
    if step < w * ch or data.size != step * h:
        raise BagError(f"{where}: image {w} x {h} {enc} with step {step} needs {step * h} bytes "
                       f"(step >= {w * ch}), the buffer holds {data.size}")
    img = data.reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if enc in ("bgr8", "bgra8"):
        img = img[:, :, [2, 1, 0]]
    elif ch == 1:
        img = np.repeat(img, 3, axis=2)
    elif ch == 4:
        img = img[:, :, :3]
    elif enc == "8UC3":
        img = img[:, :, [2, 1, 0]]  # OpenCV's default channel order is BGR
    return np.ascontiguousarray(img)


def _decode_compressed_image(m: Any, camera: CameraSensor, where: str) -> np.ndarray:
    from PIL import Image

    fmt = str(m.format).lower()
    if "jpeg" not in fmt and "jpg" not in fmt and "png" not in fmt:
        raise BagError(f"{where}: compressed image format {m.format!r} is not jpeg or png")
    buf = np.asarray(m.data, dtype=np.uint8).tobytes()
    try:
        with Image.open(io.BytesIO(buf)) as im:
            if im.format not in ("JPEG", "PNG"):
                raise BagError(f"{where}: compressed image holds {im.format}, not JPEG/PNG")
            w, h = im.size
            if w * h > min(_MAX_IMAGE_PIXELS, 4 * camera.width * camera.height):
                raise BagError(f"{where}: compressed image claims {w} x {h} pixels; the camera is "
                               f"{camera.width} x {camera.height}")
            rgb = np.asarray(im.convert("RGB"), dtype=np.uint8)
    except AglocError:
        raise
    except Exception as exc:  # Pillow raises OSError, SyntaxError, ValueError, DecompressionBombError...
        raise BagError(f"{where}: compressed image does not decode: {exc}") from None
    return rgb


def iter_images(path: str | Path, camera: CameraSensor, stamps: Sequence[float] | None = None,
                ) -> Iterator[ImageFrame]:
    """Decode the images of ``camera.topic`` (only those whose header stamp is in ``stamps``).

    Yields ImageFrame with an (H, W, 3) uint8 RGB image at the camera's full resolution, in bag
    order. Raw Image (rgb8, bgr8, rgba8, bgra8, mono8) and CompressedImage (jpeg, png). An image
    whose size disagrees with its buffer or with the camera's width/height, or a requested stamp
    the topic lacks, is a BagError.
    """
    want = None if stamps is None else np.unique(np.asarray(stamps, dtype=np.float64))
    found = np.zeros(0 if want is None else want.size, dtype=bool)
    with _Bag(path) as bag:
        conns = bag.connections(camera.topic, [camera.msgtype], "camera")
        for conn, _t, raw in bag.messages(conns, camera.topic):
            if want is not None:  # skip the frames not asked for before deserializing them
                t = _header_stamp(raw, bag.ros2, f"{bag.where}: topic {camera.topic!r}")
                i = int(np.searchsorted(want, t - _STAMP_MATCH_S))
                if i >= want.size or abs(want[i] - t) > _STAMP_MATCH_S:
                    continue
                found[i] = True
            m = bag.deserialize(raw, conn.msgtype, camera.topic)
            with _msg_fields(f"{bag.where}: topic {camera.topic!r}", conn.msgtype):
                t = _stamp(m)
            where = f"{bag.where}: topic {camera.topic!r} at {t:.6f}"
            with _msg_fields(where, conn.msgtype):
                img = (_decode_compressed_image(m, camera, where) if conn.msgtype == COMPRESSED_IMAGE
                       else _decode_raw_image(m, camera, where))
            if img.shape[:2] != (camera.height, camera.width):
                raise BagError(f"{where}: image is {img.shape[1]} x {img.shape[0]}, the profile's camera is "
                               f"{camera.width} x {camera.height}; fix the profile (intrinsics depend on it)")
            yield ImageFrame(stamp=t, image=img, encoding="rgb8")
    if want is not None and not np.all(found):
        missing = want[~found]
        raise BagError(f"{path}: topic {camera.topic!r} has no image at {missing.size} requested stamp(s), "
                       f"first {missing[0]:.6f}")


# --------------------------------------------------------------------------------------------
# what a profile expects of a bag


@dataclass(frozen=True)
class TopicExpectation:
    """One topic a profile reads: its role, topic, message type, and how the bag matches it.

    max_gap_s: the largest gap between its messages' record times in the bag, s (nan: fewer than 2).
    gap_limit_s: the profile's limit for the role (``gap_limit_s()`` of the sensor; None: no limit).
    """

    role: str
    topic: str
    msgtype: str
    status: str  # "ok", "missing", "empty" or "wrong type: <type in the bag>"
    max_gap_s: float = float("nan")
    max_gap_at: float = float("nan")
    gap_limit_s: float | None = None

    @property
    def gap_flagged(self) -> bool:
        """The largest gap exceeds the profile's limit (an outage the pipeline will see)."""
        return self.gap_limit_s is not None and self.max_gap_s == self.max_gap_s and \
            self.max_gap_s > self.gap_limit_s


def profile_topics(profile: SensorProfile) -> list[tuple[str, str, str]]:
    """(role, topic, msgtype) of every topic ``profile`` reads from a bag."""
    from agloc.io.msgdefs import INSPVAX_TYPE

    out: list[tuple[str, str, str]] = [
        ("lidar", profile.lidar.topic, profile.lidar.msgtype), ("imu", profile.imu.topic, profile.imu.msgtype),
        ("camera", profile.camera.topic, profile.camera.msgtype)]
    if profile.gnss.source == "fix" and profile.gnss.topic:
        out.append(("gnss", profile.gnss.topic, profile.gnss.msgtype))
    if profile.reference.inspvax_topic:
        role = "gnss+reference" if profile.gnss.source == "inspvax" else "reference"
        out.append((role, profile.reference.inspvax_topic, INSPVAX_TYPE))
    return out


def role_gap_limit_s(profile: SensorProfile, role: str) -> float | None:
    """The profile's largest allowed gap for a topic role, s (None for a reference-only topic,
    whose rate the profile does not know)."""
    limits = {"lidar": profile.lidar.gap_limit_s(), "imu": profile.imu.gap_limit_s(),
              "camera": profile.camera.gap_limit_s(), "gnss": profile.gnss.gap_limit_s(),
              "gnss+reference": profile.gnss.gap_limit_s()}
    return limits.get(role)


def check_profile(summary: BagSummary, profile: SensorProfile) -> list[TopicExpectation]:
    """How the bag summarised in ``summary`` meets each topic ``profile`` expects, with each topic's
    largest gap against the profile's limit for its role."""
    result = []
    for role, topic, msgtype in profile_topics(profile):
        info = summary.topics.get(topic)
        if info is None:
            status = "missing"
        elif info["msgtype"] != msgtype and not (msgtype in INSPVAX_TYPES and info["msgtype"] in INSPVAX_TYPES):
            status = f"wrong type: {info['msgtype']}"
        elif not info["count"]:
            status = "empty"
        else:
            status = "ok"
        gap = float(info.get("max_gap_s", float("nan"))) if info is not None else float("nan")  # type: ignore[arg-type]
        at = float(info.get("max_gap_at", float("nan"))) if info is not None else float("nan")  # type: ignore[arg-type]
        result.append(TopicExpectation(role, topic, msgtype, status, gap, at, role_gap_limit_s(profile, role)))
    return result
