"""In-memory sensor data: the types every stage passes between the bag reader and the algorithms.

Times are seconds on the sensor clock (the bag's header stamps), float64. Arrays are numpy;
frames are named in the field names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class LidarScan:
    """One LiDAR sweep in the LiDAR frame.

    stamp: header stamp, s (start of sweep for Velodyne/RoboSense/Livox drivers).
    points_lidar: (N, 3) float32, metres, LiDAR frame at the time of each point (not deskewed).
    time_offset: (N,) float64, s, per-point time relative to ``stamp`` (zeros if the cloud has none).
    intensity: (N,) float32 or None.
    ring: (N,) uint16 or None.
    """

    stamp: float
    points_lidar: np.ndarray
    time_offset: np.ndarray
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.points_lidar.shape[0])


@dataclass
class ImuData:
    """IMU samples in the IMU frame.

    stamps: (N,) s, strictly increasing. acc: (N, 3) m/s^2 specific force. gyro: (N, 3) rad/s.
    orientation: (N, 4) quaternion x y z w, if the IMU reports one (Xsens does), else None.
    """

    stamps: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray
    orientation: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    def slice(self, t0: float, t1: float) -> ImuData:
        """Samples with t0 <= t <= t1."""
        i0, i1 = np.searchsorted(self.stamps, [t0, t1], side="left")
        i1 = min(int(i1) + 1, len(self)) if i1 < len(self) and self.stamps[i1] == t1 else int(i1)
        o = None if self.orientation is None else self.orientation[i0:i1]
        return ImuData(self.stamps[i0:i1], self.acc[i0:i1], self.gyro[i0:i1], o)


# NavSatStatus values (sensor_msgs/NavSatStatus)
STATUS_NO_FIX = -1
STATUS_FIX = 0
STATUS_SBAS_FIX = 1
STATUS_GBAS_FIX = 2


@dataclass
class GnssData:
    """GNSS antenna positions.

    stamps: (N,) s. lat, lon: (N,) degrees. h: (N,) m ellipsoidal.
    cov_enu: (N, 3, 3) m^2 position covariance in the local ENU axes (NavSatFix's convention).
    status: (N,) int8 NavSatStatus (NO_FIX samples are removed by the reader and counted).
    n_no_fix: number of NO_FIX messages dropped.
    """

    stamps: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    cov_enu: np.ndarray
    status: np.ndarray
    n_no_fix: int = 0

    def __len__(self) -> int:
        return int(self.stamps.shape[0])


@dataclass
class InsSolution:
    """A reference INS trajectory (NovAtel INSPVAX or SPAN-CPT text file).

    stamps: (N,) s on the sensor clock. lat, lon (deg), h (m ellipsoidal): (N,) each.
    rpy_deg: (N, 3) roll, pitch, azimuth (NovAtel: azimuth clockwise from north, degrees).
    vel_enu: (N, 3) m/s or None. std_enu: (N, 3) position 1-sigma, m, or None.
    """

    stamps: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    rpy_deg: np.ndarray
    vel_enu: np.ndarray | None = None
    std_enu: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.stamps.shape[0])


@dataclass
class ImageFrame:
    """One camera image: stamp (s), image (H, W, 3) uint8 RGB at the sensor's resolution."""

    stamp: float
    image: np.ndarray
    encoding: str = "rgb8"


@dataclass
class BagSummary:
    """What a bag holds, per topic: message type, count, first and last stamp, mean rate."""

    path: str
    duration_s: float
    topics: dict[str, dict[str, object]] = field(default_factory=dict)
