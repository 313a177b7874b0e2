"""Bag decode throughput: LiDAR points/s and messages/s through agloc's readers.

Writes a temporary ROS1 bag (HDL-32E-like PointCloud2 scans with x y z intensity ring time, Livox
Mid360 CustomMsg scans, 400 Hz IMU) and times:

* ``iter_scans`` on PointCloud2 (full path: deserialize, decode by offsets, time, NaN and range
  filter) next to the raw floor (rosbags reading the messages and deserializing them, no decode),
* ``iter_scans`` on Livox CustomMsg (numpy decode of the serialized bytes),
* ``read_imu`` (messages/s),
* odometry chunks' windows (``--windows``): a sequence cut at equal time into ``--chunks`` windows
  overlapping by ``--overlap-s`` (chunk 0 from the top, the last to the end, as ``plan_chunks`` cuts
  them), each read with ``iter_scans(start=, end=)`` as before (``seek=False``: every message from the
  topic's first, decoded, filtered by stamp) and as now (seek), side by side: seconds from opening
  to the first scan, seconds for the whole window, and a check that both give the same scans
  (stamps and points). ``--bag`` reads a bag of your own (read only) with ``--profile``'s LiDAR.

Usage: .venv/bin/python benchmarks/bench_bag.py [--scans 60] [--points 60000] [--imu-seconds 30]
       .venv/bin/python benchmarks/bench_bag.py --windows --bag city/bags/seq01.bag [--chunks 4] [--overlap-s 6]
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

import argparse
import hashlib
import tempfile
import time
from pathlib import Path

import numpy as np

from agloc.config import LidarSensor
from agloc.io.msgdefs import typestore
from agloc.io.pointcloud2 import pack_pointcloud2
from agloc.io.rosbag import _Bag, _header_stamp, iter_scans, read_imu
from agloc.sensors.profiles import get_profile

T0 = 1621218775.0


def _header(T: dict, stamp: float) -> object:
    sec = int(stamp)
    return T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](
        sec=sec, nanosec=int((stamp - sec) * 1e9)), frame_id="lidar")


def write_bag(path: Path, scans: int, points: int, livox_scans: int, imu_seconds: float) -> dict[str, int]:
    from rosbags.rosbag1 import Writer

    ts = typestore()
    T = ts.types
    rng = np.random.default_rng(0)
    prof_v, prof_l, prof_i = get_profile("urbannav"), get_profile("helmet"), get_profile("urbannav")
    az = rng.uniform(0, 2 * np.pi, points)
    r = rng.uniform(1.5, 80.0, points)
    cols: dict[str, np.ndarray] = {"x": (r * np.cos(az)).astype(np.float32), "y": (r * np.sin(az)).astype(np.float32),
            "z": rng.uniform(-3, 8, points).astype(np.float32), "intensity": rng.uniform(0, 255, points).astype(np.float32),
            "ring": rng.integers(0, 32, points).astype(np.uint16),
            "time": np.linspace(0, 0.1, points).astype(np.float32)}
    cols["x"][:: 97] = np.nan
    specs, step, data = pack_pointcloud2(cols)
    PF = T["sensor_msgs/msg/PointField"]
    fields = [PF(name=s.name, offset=s.offset, datatype=s.datatype, count=s.count) for s in specs]
    P, M = T["livox_ros_driver2/msg/CustomPoint"], T["livox_ros_driver2/msg/CustomMsg"]
    n_l = 20000
    xyz = rng.uniform(-30, 30, (n_l, 3))
    pts = [P(offset_time=i * 5000, x=float(p[0]), y=float(p[1]), z=float(p[2]), reflectivity=10, tag=0, line=i % 4)
           for i, p in enumerate(xyz)]
    livox_raw = bytes(ts.serialize_ros1(M(header=_header(T, T0), timebase=int(T0 * 1e9), point_num=n_l, lidar_id=0,
                                           rsvd=np.zeros(3, np.uint8), points=pts), M.__msgtype__))
    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    n_imu = int(imu_seconds * 400)
    with Writer(path) as w:
        cv = w.add_connection(prof_v.lidar.topic, "sensor_msgs/msg/PointCloud2", typestore=ts)
        cl = w.add_connection(prof_l.lidar.topic, prof_l.lidar.msgtype, typestore=ts)
        ci = w.add_connection(prof_i.imu.topic, "sensor_msgs/msg/Imu", typestore=ts)
        for k in range(scans):
            t = T0 + 0.1 * k
            msg = T["sensor_msgs/msg/PointCloud2"](header=_header(T, t), height=1, width=points, fields=fields,
                                                   is_bigendian=False, point_step=step, row_step=step * points,
                                                   data=np.frombuffer(data, np.uint8), is_dense=False)
            w.write(cv, int(t * 1e9), bytes(ts.serialize_ros1(msg, msg.__msgtype__)))
        for k in range(livox_scans):
            w.write(cl, int((T0 + 0.1 * k) * 1e9), livox_raw)
        for k in range(n_imu):
            t = T0 + k / 400.0
            m = T["sensor_msgs/msg/Imu"](header=_header(T, t), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
                                         orientation_covariance=np.zeros(9), angular_velocity=V(x=0.01, y=0.0, z=0.0),
                                         angular_velocity_covariance=np.zeros(9),
                                         linear_acceleration=V(x=0.0, y=0.0, z=9.8),
                                         linear_acceleration_covariance=np.zeros(9))
            w.write(ci, int(t * 1e9), bytes(ts.serialize_ros1(m, m.__msgtype__)))
    return {"scans": scans, "points": points, "livox_scans": livox_scans, "livox_points": n_l, "imu": n_imu}


def raw_floor(path: Path, topic: str) -> tuple[float, int]:
    """Seconds to read and deserialize every message of ``topic`` with rosbags alone."""
    from rosbags.highlevel import AnyReader

    t = time.perf_counter()
    n = 0
    with AnyReader([path], default_typestore=typestore()) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for c, _ts, raw in r.messages(connections=conns):
            r.deserialize(raw, c.msgtype)
            n += 1
    return time.perf_counter() - t, n


def _topic_span(path: Path, lidar: LidarSensor) -> tuple[float, float, int]:
    """(first, last header stamp, message count) of the LiDAR topic, from its first and last message."""
    with _Bag(path) as bag:
        conns = bag.connections(lidar.topic, [lidar.msgtype], "lidar")
        c0, t0, raw0 = next(iter(bag.messages(conns, lidar.topic)))
        last_ns = max(int(c.owner.indexes[c.id][-1].time) for c in conns) if hasattr(conns[0].owner, "indexes") \
            else None
        last = raw0
        for _c, _t, raw in bag.messages(conns, lidar.topic, start_ns=last_ns):
            last = raw
        n = sum(int(c.msgcount) for c in conns)
        return _header_stamp(raw0, bag.ros2, ""), _header_stamp(last, bag.ros2, ""), n


def chunk_windows(first: float, last: float, chunks: int, overlap_s: float) -> list[tuple[float | None, float | None]]:
    """(start, end) header-stamp windows of ``chunks`` equal-time chunks, each after the first
    starting ``overlap_s`` before its cut (None: from the top / to the end, as plan_chunks)."""
    cuts = [first + (last - first) * k / chunks for k in range(1, chunks)]
    out: list[tuple[float | None, float | None]] = [(None, cuts[0] if cuts else None)]
    for k in range(1, chunks):
        out.append((cuts[k - 1] - overlap_s, cuts[k] if k < chunks - 1 else None))
    return out


def _bytes_read() -> float:
    """Bytes this process has read through read() so far (/proc/self/io rchar: page-cache hits
    included, so the figure does not depend on what the cache holds); nan where there is no /proc."""
    try:
        for line in Path("/proc/self/io").read_text().splitlines():
            if line.startswith("rchar:"):
                return float(line.split()[1])
    except OSError:
        pass
    return float("nan")


def _read_window(path: Path, lidar: LidarSensor, start: float | None, end: float | None,
                 seek: bool) -> tuple[float, float, float, int, str]:
    """(s to the first scan, s for the window, GB read, scans, digest of stamps and points) of one read."""
    h = hashlib.sha256()
    b0 = _bytes_read()
    t = time.perf_counter()
    first = float("nan")
    n = 0
    for scan in iter_scans(path, lidar, start=start, end=end, seek=seek):
        if n == 0:
            first = time.perf_counter() - t
        n += 1
        h.update(np.float64(scan.stamp).tobytes())
        h.update(scan.points_lidar.tobytes())
    return first, time.perf_counter() - t, (_bytes_read() - b0) / 1e9, n, h.hexdigest()[:12]


def windows_benchmark(path: Path, lidar: LidarSensor, chunks: int, overlap_s: float) -> None:
    first, last, n = _topic_span(path, lidar)
    print(f"windows: {path} ({path.stat().st_size / 1e9:.2f} GB), {lidar.topic}: {n} scans over "
          f"{last - first:.1f} s, {chunks} chunks at equal time, {overlap_s:.1f} s overlap")
    t = time.perf_counter()  # one raw pass first, so both readers meet the same page cache
    with _Bag(path) as bag:
        raw_n = sum(1 for _ in bag.messages(bag.connections(lidar.topic, [lidar.msgtype], "lidar"), lidar.topic))
    print(f"  raw read of the whole topic (rosbags, no deserialize): {time.perf_counter() - t:.2f} s, {raw_n} msgs")
    print(f"  {'chunk':>5} {'window (s after first)':>24} {'scans':>6} | {'first scan: before':>18} {'after':>7} | "
          f"{'window: before':>14} {'after':>7} | {'GB read: before':>15} {'after':>5} | same")
    tot_b = tot_a = gb_b = gb_a = 0.0
    firsts: list[tuple[float, float]] = []
    for k, (lo, hi) in enumerate(chunk_windows(first, last, chunks, overlap_s)):
        fb, wb, bb, nb, db = _read_window(path, lidar, lo, hi, seek=False)
        fa, wa, ba, na, da = _read_window(path, lidar, lo, hi, seek=True)
        if (nb, db) != (na, da):
            raise SystemExit(f"chunk {k}: the seeking read gave {na} scans ({da}), the full read {nb} ({db})")
        tot_b, tot_a, gb_b, gb_a = tot_b + wb, tot_a + wa, gb_b + bb, gb_a + ba
        firsts.append((fb, fa))
        span = f"{'top' if lo is None else f'{lo - first:.1f}'} - {'end' if hi is None else f'{hi - first:.1f}'}"
        print(f"  {k:>5} {span:>24} {na:>6} | {fb:>16.2f} s {fa:>5.2f} s | {wb:>12.2f} s {wa:>5.2f} s | "
              f"{bb:>15.2f} {ba:>5.2f} | yes")
    fb, fa = firsts[-1]
    print(f"  last chunk, opening to first scan: {fb:.2f} s -> {fa:.2f} s ({fb / fa:.1f}x); all windows: "
          f"{tot_b:.1f} s -> {tot_a:.1f} s ({tot_b / tot_a:.2f}x), {gb_b:.2f} GB -> {gb_a:.2f} GB read")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=60)
    ap.add_argument("--points", type=int, default=60000)
    ap.add_argument("--livox-scans", type=int, default=60)
    ap.add_argument("--imu-seconds", type=float, default=30.0)
    ap.add_argument("--windows", action="store_true", help="time odometry chunks' windows, before and after the seek")
    ap.add_argument("--bag", type=Path, help="with --windows: a bag of your own (read only) instead of a test bag")
    ap.add_argument("--profile", default="urbannav", help="with --bag: the sensor profile whose LiDAR topic is read")
    ap.add_argument("--chunks", type=int, default=4)
    ap.add_argument("--overlap-s", type=float, default=6.0)
    a = ap.parse_args()
    if a.windows and a.bag is not None:
        windows_benchmark(a.bag, get_profile(a.profile).lidar, a.chunks, a.overlap_s)
        return
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.bag"
        t = time.perf_counter()
        info = write_bag(path, a.scans, a.points, a.livox_scans, a.imu_seconds)
        print(f"wrote {path.stat().st_size / 1e6:.0f} MB test bag in {time.perf_counter() - t:.1f} s: {info}")

        lidar = get_profile("urbannav").lidar
        floor_s, n = raw_floor(path, lidar.topic)
        t = time.perf_counter()
        pts = sum(len(s) for s in iter_scans(path, lidar))
        dt = time.perf_counter() - t
        raw_pts = a.scans * a.points
        print(f"PointCloud2 iter_scans: {a.scans / dt:8.1f} msg/s  {raw_pts / dt / 1e6:6.2f} M points/s decoded "
              f"({pts} kept)  [{dt:.2f} s]")
        print(f"PointCloud2 rosbags read+deserialize floor: {n / floor_s:8.1f} msg/s  "
              f"{raw_pts / floor_s / 1e6:6.2f} M points/s  [{floor_s:.2f} s]  -> agloc at "
              f"{100 * floor_s / dt:.0f} % of the floor rate")

        livox = get_profile("helmet").lidar
        t = time.perf_counter()
        lpts = sum(len(s) for s in iter_scans(path, livox))
        dt = time.perf_counter() - t
        lraw = a.livox_scans * info["livox_points"]
        print(f"Livox CustomMsg iter_scans: {a.livox_scans / dt:8.1f} msg/s  {lraw / dt / 1e6:6.2f} M points/s "
              f"({lpts} kept)  [{dt:.2f} s]")

        imu = get_profile("urbannav").imu
        t = time.perf_counter()
        d_imu = read_imu(path, imu)
        dt = time.perf_counter() - t
        print(f"read_imu: {len(d_imu) / dt:10.0f} msg/s  ({len(d_imu)} samples, {len(d_imu) / 400:.0f} s at 400 Hz) "
              f"[{dt:.2f} s]")
        if a.windows:
            windows_benchmark(path, lidar, a.chunks, a.overlap_s)


if __name__ == "__main__":
    main()
