"""Writers of small ROS1/ROS2 bags for the bag-reader tests, through rosbags' own writers."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from agloc.io.msgdefs import typestore
from agloc.io.pointcloud2 import pack_pointcloud2


class BagBuilder:
    """Collects (topic, msgtype, stamp, message) and writes them as a ROS1 or ROS2 bag."""

    def __init__(self, ros2: bool = False) -> None:
        self.ros2 = ros2
        self.ts = typestore(ros2=ros2)
        self.items: list[tuple[str, str, float, Any, float | None]] = []
        self.T = self.ts.types

    # message builders -------------------------------------------------------------------------
    def header(self, stamp: float, frame: str = "base", seq: int = 0) -> Any:
        sec = int(np.floor(stamp))
        nsec = int(round((stamp - sec) * 1e9))
        if nsec >= 1_000_000_000:
            sec, nsec = sec + 1, nsec - 1_000_000_000
        t = self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        if self.ros2:
            return self.T["std_msgs/msg/Header"](stamp=t, frame_id=frame)
        return self.T["std_msgs/msg/Header"](seq=seq, stamp=t, frame_id=frame)

    def pointcloud2(self, stamp: float, columns: dict[str, np.ndarray], *, height: int = 1,
                    **override: Any) -> Any:
        specs, step, data = pack_pointcloud2(columns)
        n = len(next(iter(columns.values())))
        PF = self.T["sensor_msgs/msg/PointField"]
        fields = [PF(name=s.name, offset=s.offset, datatype=s.datatype, count=s.count) for s in specs]
        kw = dict(header=self.header(stamp, "lidar"), height=height, width=n // height, fields=fields,
                  is_bigendian=False, point_step=step, row_step=step * (n // height),
                  data=np.frombuffer(data, dtype=np.uint8), is_dense=False)
        kw.update(override)
        return self.T["sensor_msgs/msg/PointCloud2"](**kw)

    def livox(self, stamp: float, xyz: np.ndarray, offset_ns: np.ndarray, line: np.ndarray,
              pkg: str = "livox_ros_driver2", timebase_ns: int | None = None, point_num: int | None = None) -> Any:
        P = self.T[f"{pkg}/msg/CustomPoint"]
        pts = [P(offset_time=int(o), x=float(p[0]), y=float(p[1]), z=float(p[2]), reflectivity=7, tag=0,
                 line=int(li)) for p, o, li in zip(xyz, offset_ns, line, strict=True)]
        tb = int(round(stamp * 1e9)) if timebase_ns is None else timebase_ns
        return self.T[f"{pkg}/msg/CustomMsg"](header=self.header(stamp, "livox"), timebase=tb,
                                              point_num=len(pts) if point_num is None else point_num,
                                              lidar_id=0, rsvd=np.zeros(3, np.uint8), points=pts)

    def imu(self, stamp: float, acc: Iterable[float], gyro: Iterable[float],
            q: Iterable[float] = (0.0, 0.0, 0.0, 1.0), has_orientation: bool = True) -> Any:
        V = self.T["geometry_msgs/msg/Vector3"]
        Q = self.T["geometry_msgs/msg/Quaternion"]
        a, w, qq = list(acc), list(gyro), list(q)
        oc = np.zeros(9)
        if not has_orientation:
            oc[0] = -1.0
        return self.T["sensor_msgs/msg/Imu"](
            header=self.header(stamp, "imu"), orientation=Q(x=qq[0], y=qq[1], z=qq[2], w=qq[3]),
            orientation_covariance=oc, angular_velocity=V(x=w[0], y=w[1], z=w[2]),
            angular_velocity_covariance=np.zeros(9), linear_acceleration=V(x=a[0], y=a[1], z=a[2]),
            linear_acceleration_covariance=np.zeros(9))

    def fix(self, stamp: float, lat: float, lon: float, alt: float, status: int = 0,
            cov: Iterable[float] | None = None, cov_type: int = 2) -> Any:
        S = self.T["sensor_msgs/msg/NavSatStatus"]
        c = np.zeros(9) if cov is None else np.asarray(list(cov), dtype=np.float64)
        return self.T["sensor_msgs/msg/NavSatFix"](
            header=self.header(stamp, "gps"), status=S(status=status, service=1), latitude=lat,
            longitude=lon, altitude=alt, position_covariance=c,
            position_covariance_type=cov_type if cov is not None else 0)

    def inspvax(self, stamp: float, lat: float, lon: float, alt: float, und: float = 2.0,
                rpy: tuple[float, float, float] = (0.5, -1.0, 45.0), vel_neu: tuple[float, float, float] = (1, 2, 0),
                std: tuple[float, float, float] = (0.02, 0.03, 0.05), position_type: int = 56) -> Any:
        return self.T["novatel_msgs/msg/INSPVAX"](
            header=self.header(stamp, "ins"), ins_status=3, position_type=position_type, latitude=lat,
            longitude=lon, altitude=alt, undulation=und, north_velocity=vel_neu[0], east_velocity=vel_neu[1],
            up_velocity=vel_neu[2], roll=rpy[0], pitch=rpy[1], azimuth=rpy[2], latitude_std=std[0],
            longitude_std=std[1], altitude_std=std[2], north_velocity_std=0.01, east_velocity_std=0.01,
            up_velocity_std=0.01, roll_std=0.01, pitch_std=0.01, azimuth_std=0.05, extended_status=0,
            seconds_since_update=0)

    def image(self, stamp: float, rgb: np.ndarray, encoding: str = "rgb8", **override: Any) -> Any:
        h, w = rgb.shape[:2]
        if encoding == "bgr8":
            data = rgb[:, :, ::-1]
        elif encoding == "mono8":
            data = rgb[:, :, 0]
        elif encoding == "bgra8":
            data = np.dstack([rgb[:, :, ::-1], np.full((h, w), 255, np.uint8)])
        else:
            data = rgb
        ch = 1 if data.ndim == 2 else data.shape[2]
        kw = dict(header=self.header(stamp, "cam"), height=h, width=w, encoding=encoding, is_bigendian=0,
                  step=w * ch, data=np.ascontiguousarray(data).reshape(-1))
        kw.update(override)
        return self.T["sensor_msgs/msg/Image"](**kw)

    def compressed(self, stamp: float, rgb: np.ndarray, fmt: str = "jpeg", data: bytes | None = None) -> Any:
        import io

        from PIL import Image

        if data is None:
            b = io.BytesIO()
            Image.fromarray(rgb).save(b, format="JPEG" if fmt == "jpeg" else "PNG", quality=95)
            data = b.getvalue()
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(stamp, "cam"), format=fmt,
                                                          data=np.frombuffer(data, dtype=np.uint8))

    # collection --------------------------------------------------------------------------------
    def add(self, topic: str, msgtype: str, stamp: float, msg: Any, recv: float | None = None) -> None:
        """``recv``: the bag's receive (record) time, s; the stamp when None. Messages of one topic
        must be added in receive order."""
        self.items.append((topic, msgtype, stamp, msg, recv))

    def add_raw(self, topic: str, msgtype: str, stamp: float, raw: bytes, recv: float | None = None) -> None:
        self.items.append((topic, msgtype, stamp, raw, recv))

    def serialize(self, msg: Any, msgtype: str) -> bytes:
        if self.ros2:
            return bytes(self.ts.serialize_cdr(msg, msgtype))
        return bytes(self.ts.serialize_ros1(msg, msgtype))

    def write(self, path: Path, mutate: Callable[[str, bytes], bytes] | None = None) -> Path:
        """Write the bag; ``mutate(topic, raw)`` may damage serialized messages on the way."""
        if self.ros2:
            from rosbags.rosbag2 import Writer as Writer2

            writer: Any = Writer2(path, version=9)
        else:
            from rosbags.rosbag1 import Writer as Writer1

            writer = Writer1(path)
        conns: dict[tuple[str, str], Any] = {}
        with writer:
            for topic, msgtype, stamp, msg, recv in self.items:
                key = (topic, msgtype)
                if key not in conns:
                    conns[key] = writer.add_connection(topic, msgtype, typestore=self.ts)
                raw = bytes(msg) if isinstance(msg, bytes | bytearray) else bytes(self.serialize(msg, msgtype))
                if mutate is not None:
                    raw = mutate(topic, raw)
                writer.write(conns[key], int(round((stamp if recv is None else recv) * 1e9)), raw)
        return path
