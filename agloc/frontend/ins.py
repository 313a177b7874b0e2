"""The initial trajectory: where the platform roughly was, from the reference INS or from GNSS.

Everything downstream (tile selection, the odometry's first pose, submap anchors) starts from it,
and it may be metres off in street canyons; the aerial-ground registration corrects that.

Attitude convention of ``InsSolution.rpy_deg`` (NovAtel INSPVAX / SPAN-CPT): roll, pitch,
heading (clockwise from north) in degrees of the SPAN body frame (x right, y forward, z up), composed
as NovAtel documents (``agloc.io.span.R_enu_body``). The IMU frame here is REP-103 (x forward,
y left, z up); ``R_IMU_SPAN`` maps between the two.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from agloc.errors import AglocError
from agloc.geo import EnuFrame
from agloc.sensors.data import GnssData, InsSolution
from agloc.trajectory import Trajectory

R_IMU_SPAN = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
"""SPAN body axes (x right, y forward, z up) expressed in the IMU frame (x forward, y left, z up)."""


def R_enu_imu(rpy_deg: np.ndarray) -> np.ndarray:
    """(N, 3) SPAN roll, pitch, heading (deg) -> (N, 3, 3) rotations IMU frame -> ENU."""
    from agloc.io.span import R_enu_body

    return R_enu_body(rpy_deg) @ R_IMU_SPAN.T


def rpy_from_R_enu_imu(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`R_enu_imu`: (N, 3, 3) -> (N, 3) SPAN roll, pitch, heading (deg, heading in [0, 360))."""
    Rs = np.asarray(R).reshape(-1, 3, 3) @ R_IMU_SPAN
    pitch = np.arcsin(np.clip(Rs[:, 2, 1], -1.0, 1.0))
    roll = np.arctan2(-Rs[:, 2, 0], Rs[:, 2, 2])
    heading = np.mod(np.arctan2(Rs[:, 0, 1], Rs[:, 1, 1]), 2 * np.pi)
    return np.degrees(np.column_stack([roll, pitch, heading]))


def ins_trajectory(ins: InsSolution, frame: EnuFrame) -> Trajectory:
    """``T_map_imu`` from an INS solution (the SPAN body frame rotated into the IMU frame's axes)."""
    if len(ins) < 2:
        raise AglocError("the reference INS trajectory has fewer than two epochs")
    p = frame.geodetic_to_enu(ins.lat, ins.lon, ins.h)
    poses = np.tile(np.eye(4), (len(ins), 1, 1))
    poses[:, :3, :3] = R_enu_imu(ins.rpy_deg)
    poses[:, :3, 3] = p
    order = np.argsort(ins.stamps, kind="stable")
    keep = np.concatenate([[True], np.diff(ins.stamps[order]) > 0])
    return Trajectory(ins.stamps[order][keep], poses[order][keep], frame="imu")


def gnss_trajectory(gnss: GnssData, frame: EnuFrame, *, min_speed_m_s: float = 0.5,
                    smooth_s: float = 5.0) -> Trajectory:
    """``T_map_imu`` guessed from GNSS fixes alone: positions, heading from the direction of travel.

    Heading during stops is carried over from the last moving epoch; roll and pitch are zero. Good to a
    few metres and degrees in canyons, which is what the registration's capture range is sized for.
    """
    if len(gnss) < 2:
        raise AglocError("fewer than two valid GNSS fixes: no initial trajectory can be formed")
    p = frame.geodetic_to_enu(gnss.lat, gnss.lon, gnss.h)
    t = gnss.stamps
    # Smooth positions with a moving average over ~smooth_s, robust enough for multipath jumps.
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    w = max(1, int(round(smooth_s / max(dt, 1e-3))))
    kernel = np.ones(w) / w
    ps = np.column_stack([np.convolve(np.pad(p[:, k], (w // 2, w - 1 - w // 2), mode="edge"), kernel, "valid")
                          for k in range(3)])
    v = np.gradient(ps, t, axis=0)
    speed = np.linalg.norm(v[:, :2], axis=1)
    yaw = np.arctan2(v[:, 1], v[:, 0])
    moving = speed > min_speed_m_s
    if not np.any(moving):
        yaw[:] = 0.0
    else:
        first = int(np.argmax(moving))
        yaw[:first] = yaw[first]
        for i in range(first + 1, len(yaw)):
            if not moving[i]:
                yaw[i] = yaw[i - 1]
    yaw = np.unwrap(yaw)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    poses[:, :3, 3] = ps
    return Trajectory(t, poses, frame="imu")
