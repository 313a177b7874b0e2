"""The work folder's file formats: what one stage writes and a later one reads (``agloc.build.work`` names them).

Writers are atomic (a temporary name, then a rename: a killed build leaves complete files or none).
Formats: trajectories TUM (``Trajectory.save_tum``: stamp, position, quaternion x y z w; ``T_map_lidar``
unless said otherwise); arrays npz; records JSON (``agloc.build.records``' round trips).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np

from agloc.build.records import LoopRecord, RegistrationRecord, RelativePose, SubmapRecord
from agloc.errors import AglocError
from agloc.frontend.odometry import OdometryResult
from agloc.io.atomic import atomic_path, save_npz_atomic, write_json_atomic
from agloc.sensors.data import GnssData, ImuData
from agloc.trajectory import Trajectory


def write_tum(path: Path, traj: Trajectory) -> None:
    """``traj`` as a TUM file, atomically."""
    with atomic_path(path) as tmp:
        traj.save_tum(tmp)


def read_lidar_tum(path: Path) -> Trajectory:
    """A work folder's TUM trajectory of ``T_map_lidar`` (frame "lidar")."""
    return Trajectory.load_tum(path, frame="lidar")


def write_imu(path: Path, imu: ImuData) -> None:
    """``ingest/imu.npz``: stamps (N,) s, acc (N, 3) m/s^2, gyro (N, 3) rad/s, IMU frame."""
    save_npz_atomic(path, stamps=imu.stamps, acc=imu.acc, gyro=imu.gyro)


def read_imu(path: Path) -> ImuData:
    d = np.load(path)
    return ImuData(d["stamps"], d["acc"], d["gyro"])


def write_gnss(path: Path, gnss: GnssData) -> None:
    """``ingest/gnss.npz``: the fixes (``GnssData``'s fields) and the count of NO_FIX messages dropped."""
    save_npz_atomic(path, stamps=gnss.stamps, lat=gnss.lat, lon=gnss.lon, h=gnss.h, cov_enu=gnss.cov_enu,
                    status=gnss.status, n_no_fix=np.array(gnss.n_no_fix))


def read_gnss(path: Path) -> GnssData:
    d = np.load(path)
    return GnssData(d["stamps"], d["lat"], d["lon"], d["h"], d["cov_enu"], d["status"], int(d["n_no_fix"]))


def write_camera_stamps(path: Path, stamps: Sequence[float] | np.ndarray) -> None:
    """``ingest/camera_stamps.npz``: every camera frame's header stamp (M,) float64 s."""
    save_npz_atomic(path, stamps=np.asarray(stamps, dtype=np.float64))


def read_camera_stamps(path: Path) -> np.ndarray:
    return np.load(path)["stamps"]


def write_sigmas(path: Path, position_m: np.ndarray, rotation_deg: np.ndarray) -> None:
    """``graph/sigmas.npz``: each keyframe's position (K,) m and rotation (K,) deg standard deviation."""
    save_npz_atomic(path, position_m=position_m, rotation_deg=rotation_deg)


def read_sigmas(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(position (K,) m, rotation (K,) deg) of :func:`write_sigmas`."""
    d = np.load(path)
    return d["position_m"], d["rotation_deg"]


def write_odometry(res: OdometryResult, keyframes: Path, scans: Path, edges: Path, clouds_index: Path) -> None:
    """An odometry run's files: keyframe and scan poses (TUM), edges (npz: ij (E, 2) int64, T (E, 4, 4)
    ``T_i_j``, information (E, 6, 6)), and the list of keyframe cloud files (JSON)."""
    write_tum(keyframes, res.keyframes)
    if res.scans is not None:
        write_tum(scans, res.scans)
    save_npz_atomic(edges,
                    ij=np.array([[e.i, e.j] for e in res.edges], dtype=np.int64).reshape(-1, 2),
                    T=np.array([e.T_i_j for e in res.edges]).reshape(-1, 4, 4),
                    information=np.array([e.information for e in res.edges]).reshape(-1, 6, 6))
    write_json_atomic(clouds_index, [str(p) for p in res.keyframe_clouds])


def read_odometry(keyframes: Path, scans: Path, edges: Path, clouds_index: Path) -> OdometryResult:
    """What :func:`write_odometry` wrote (no run statistics; ``scans`` None where that file is absent)."""
    kf = read_lidar_tum(keyframes)
    e = np.load(edges)
    rel = [RelativePose(int(i), int(j), T, info) for (i, j), T, info in zip(e["ij"], e["T"], e["information"],
                                                                            strict=True)]
    clouds = [Path(p) for p in json.loads(clouds_index.read_text())]
    sc = read_lidar_tum(scans) if scans.is_file() else None
    return OdometryResult(keyframes=kf, edges=rel, keyframe_clouds=clouds, stats={}, scans=sc)


def write_submap_index(path: Path, records: Sequence[SubmapRecord]) -> None:
    """``submaps/index.json``: the submap records, in id order."""
    write_json_atomic(path, [r.to_json() for r in records])


def read_submap_index(path: Path) -> list[SubmapRecord]:
    return [SubmapRecord.from_json(d) for d in json.loads(path.read_text())]


R = TypeVar("R", RegistrationRecord, LoopRecord)


def read_records(folder: Path, kind: type[R]) -> list[R]:
    """Every ``*.json`` record of a stage folder (registration/, loops/), in name order."""
    if not folder.is_dir():
        return []
    out = []
    for p in sorted(folder.glob("*.json")):
        try:
            out.append(kind.from_json(json.loads(p.read_text())))
        except (ValueError, KeyError, TypeError) as exc:
            raise AglocError(f"{p}: not a {kind.__name__} ({exc}); delete it to recompute that stage") from None
    return out
