"""The initial trajectory: where the platform roughly was, from the reference INS or from GNSS.

Everything downstream (tile selection, the odometry's first pose, submap anchors) starts from it,
and it may be metres off in street canyons; the aerial-ground registration corrects that.

Attitude convention of ``InsSolution.rpy_deg`` (NovAtel INSPVAX / SPAN): roll about the body's
forward axis, pitch about its left axis, azimuth clockwise from north, degrees; the body frame is
REP-103 (x forward, y left, z up). ENU yaw (counter-clockwise from east) = 90 deg - azimuth.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from agloc.errors import AglocError
from agloc.geo import EnuFrame
from agloc.sensors import GnssData, InsSolution
from agloc.trajectory import Trajectory


def R_enu_body(rpy_deg: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, azimuth (deg) -> (N, 3, 3) rotations body -> ENU."""
    rpy = np.atleast_2d(np.asarray(rpy_deg, dtype=np.float64))
    yaw = np.radians(90.0 - rpy[:, 2])
    # Pitch positive nose-up; with y to the left, nose-up is a negative rotation about y.
    return Rotation.from_euler("ZYX", np.column_stack([yaw, -np.radians(rpy[:, 1]), np.radians(rpy[:, 0])])).as_matrix()


def rpy_from_R_enu_body(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`R_enu_body`: (N, 3, 3) -> (N, 3) roll, pitch, azimuth (deg, azimuth in [0, 360))."""
    zyx = Rotation.from_matrix(np.asarray(R).reshape(-1, 3, 3)).as_euler("ZYX")
    azimuth = np.mod(90.0 - np.degrees(zyx[:, 0]), 360.0)
    return np.column_stack([np.degrees(zyx[:, 2]), -np.degrees(zyx[:, 1]), azimuth])


def ins_trajectory(ins: InsSolution, frame: EnuFrame) -> Trajectory:
    """``T_map_imu`` from an INS solution, assuming the INS body frame is the IMU frame."""
    if len(ins) < 2:
        raise AglocError("the reference INS trajectory has fewer than two epochs")
    p = frame.geodetic_to_enu(ins.lat, ins.lon, ins.h)
    poses = np.tile(np.eye(4), (len(ins), 1, 1))
    poses[:, :3, :3] = R_enu_body(ins.rpy_deg)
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
