"""LiDAR odometry: deskewing and scan-to-map GICP against an incremental Gaussian voxel map.

The pipeline follows KISS-ICP's structure with small_gicp's VGICP as the registration: each sweep
is undistorted with its per-point time (rotation from the IMU gyro where there is one, translation
from a constant-velocity model), downsampled, registered to a local ``small_gicp.GaussianVoxelMap``
starting from a motion prediction, then inserted into that map (old voxels expire by LRU, so memory
stays bounded). The first pose comes from the reference INS/GNSS trajectory ``initial`` (which may be
metres off: only relative motion is estimated here). Every ``keyframe_distance_m`` of travel a
keyframe is kept: its pose, an edge to the previous keyframe with a 6x6 information matrix shaped
like the GICP Hessian, and its deskewed cloud with ground labels written to an npz file (by a worker process
when there are two threads or more: see ``run_odometry``). Scans are consumed one at a time and
never held, so sequences of any length run in bounded memory.

Frames: map = the frame of ``initial`` (the city ENU frame) or of the first scan; lidar = the LiDAR
frame at a keyframe's stamp. Keyframe stamps are mid-sweep times (header stamp + the middle of the
per-point time span; the header stamp itself when a cloud has no per-point time), as in KISS-ICP:
estimated at mid-sweep, a velocity error stretches the deskewed cloud symmetrically instead of
shifting it, and the constant-velocity loop stays stable (at the sweep start it oscillates).
``deskew`` itself brings points to the header stamp.

Information matrices are in GTSAM ``Pose3`` tangent order ``[rot_x, rot_y, rot_z, t_x, t_y, t_z]``
with the perturbation on the right (``T_i_j * Exp(xi)``), which is also small_gicp's convention
(its update is ``T * se3_exp(delta)`` with ``delta = [omega, v]``); the Hessian is rescaled from
small_gicp's normalised covariances to metres and radians (see ``_edge_information``).
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from agloc.build.records import RelativePose
from agloc.build.stopping import check_stop
from agloc.config import OdometryParams
from agloc.errors import AglocError, RegistrationError
from agloc.io.atomic import save_npz_atomic
from agloc.sensors.data import ImuData, LidarScan
from agloc.trajectory import Trajectory, invert_T

log = logging.getLogger(__name__)

MotionModel = Callable[[np.ndarray], np.ndarray]
"""``f(t) -> T_start_t``: (N,) s since the scan stamp -> (N, 4, 4) maps LiDAR points at time t into
the LiDAR frame at the stamp."""

_TIME_QUANTUM_S = 1e-5
"""Per-point times are grouped to 10 us for deskewing: < 1 mm at 50 m range and 2 rad/s."""

_REDESKEW_RAD_S = 0.02
_REDESKEW_M_S = 0.2
"""A sweep is deskewed and registered again when its estimated twist differs from the one used by
more than this (rotation rate rad/s, or velocity m/s): 0.02 rad/s bends a 50 m return by 1 cm. The
rotation rate counts only where the gyro did not cover the sweep (with it, the gyro gives the
deskewing rotation and the twist only the velocity)."""

_INITIAL_MAX_GAP_S = 5.0
"""The first scan may lie this far outside ``initial`` (its end pose is then used)."""


@dataclass
class OdometryResult:
    """Keyframe poses ``T_map_lidar`` (at mid-sweep stamps), the edges between consecutive keyframes,
    one npz file per keyframe (points_lidar (M, 3) float32 in the keyframe's LiDAR frame, ground (M,)
    bool, stamp, T_map_lidar, index; see ``load_keyframe_cloud``; empty when no keyframe_dir was
    given), and run statistics (scans, keyframes, not_converged, large_corrections, scans_per_s, ...).

    scans: ``T_map_lidar`` of every scan at its mid-sweep stamp (the keyframes among them), the
    odometry's scan-to-map poses; with the keyframes' optimised poses they give every scan an
    optimised pose (``agloc.graph.factor_graph.scan_poses``), which the image poses are interpolated between.
    None where an older work folder has no scans file."""

    keyframes: Trajectory
    edges: list[RelativePose]
    keyframe_clouds: list[Path]
    stats: dict[str, Any] = field(default_factory=dict)
    scans: Trajectory | None = None


# --------------------------------------------------------------------------------------------
# Motion models and deskewing


def constant_velocity(twist: np.ndarray) -> MotionModel:
    """Motion model of a constant body twist ``[w_x, w_y, w_z, v_x, v_y, v_z]`` (rad/s, m/s, LiDAR frame
    at the start): ``T_start_t = (Exp_SO3(t w), t v)``."""
    xi = np.asarray(twist, dtype=np.float64).reshape(6)

    def model(t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        T = np.tile(np.eye(4), (t.shape[0], 1, 1))
        T[:, :3, :3] = Rotation.from_rotvec(t[:, None] * xi[None, :3]).as_matrix()
        T[:, :3, 3] = t[:, None] * xi[None, 3:]
        return T

    return model


class _GyroRotation:
    """``R_start_t`` of the LiDAR frame over [t0, t1] from gyro rates held constant between samples.

    grid: (K+1,) s since t0 (0, the IMU samples inside, t1 - t0); R: (K+1, 3, 3) ``R_start_grid``
    in the LiDAR frame; w: (K, 3) rad/s in the LiDAR frame, the rate over each interval. Between two
    grid times the rotation is ``R[k] Exp(w[k] (t - grid[k]))``: the value a Slerp between R[k] and
    R[k+1] gives (their relative rotation is that exponential at the interval's end), found without
    building one (a scipy Slerp and its evaluation cost 0.7 ms a sweep, as much as the deskew itself).
    """

    def __init__(self, grid: np.ndarray, R: np.ndarray, w: np.ndarray) -> None:
        self.grid, self.R, self.w = grid, R, w

    @property
    def span(self) -> float:
        return float(self.grid[-1])

    def end(self) -> np.ndarray:
        """(3, 3) ``R_start_end``."""
        return self.R[-1]

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """(N,) s since t0, clipped to [0, span] -> (N, 3, 3) ``R_start_t``."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.span)
        k = np.clip(np.searchsorted(self.grid, t, side="right") - 1, 0, len(self.w) - 1)
        dR = Rotation.from_rotvec(self.w[k] * (t - self.grid[k])[:, None]).as_matrix()
        return self.R[k] @ dR


def _gyro_rotation(imu: ImuData, R_lidar_imu: np.ndarray, t0: float, t1: float,
                   fit_window_s: float = 0.0) -> _GyroRotation | None:
    """Rotation of the LiDAR frame from t0 to t in [t0, t1] from integrated gyro rates.

    Returns ``R_start_t`` in the LiDAR frame over time offsets (s since t0), or None when the IMU
    does not cover [t0, t1]. The gyro is taken at interval midpoints (linear
    interpolation), or, with ``fit_window_s`` > 0, from a quadratic in time fitted per axis to the
    samples of a window that long centred on [t0, t1] (at least [t0, t1] itself): a MEMS gyro's white
    noise (2e-3 rad/s/sqrt(Hz): 0.03 deg over half a sweep) bends each deskewed sweep by as much as
    the registration's own error, the fit averages it away and keeps the turn rate's change.
    """
    if len(imu) < 2 or imu.stamps[0] > t0 or imu.stamps[-1] < t1 or t1 <= t0:
        return None
    pad = max(0.0, 0.5 * (fit_window_s - (t1 - t0)))
    # only the samples around [t0, t1] matter (linear interpolation between neighbours): slicing them
    # first keeps this O(log n) in the sequence's IMU length instead of O(n) per sweep
    lo = max(int(np.searchsorted(imu.stamps, t0 - pad, side="right")) - 1, 0)
    hi = min(int(np.searchsorted(imu.stamps, t1 + pad, side="left")) + 1, len(imu))
    stamps, gyro = imu.stamps[lo:hi], imu.gyro[lo:hi]
    inner = stamps[(stamps > t0) & (stamps < t1)]
    grid = np.concatenate([[t0], inner, [t1]])
    mid = 0.5 * (grid[1:] + grid[:-1])
    if fit_window_s > 0 and len(stamps) >= 8:
        tc = 0.5 * (t0 + t1)
        V = np.vander(stamps - tc, 3)
        coef, *_ = np.linalg.lstsq(V, gyro, rcond=None)
        w = np.vander(mid - tc, 3) @ coef
    else:
        w = np.column_stack([np.interp(mid, stamps, gyro[:, k]) for k in range(3)])
    # IMU-frame rates and rotations -> LiDAR frame: w_l = R_li w_i, R_l = R_li R_i R_li^T; a relative
    # rotation conjugated by R_li is the exponential of the rotated rate
    w_l = np.asarray(w, dtype=np.float64) @ R_lidar_imu.T
    cum = np.empty((len(grid), 3, 3))
    cum[0] = np.eye(3)
    cum[1:] = Rotation.from_rotvec(w_l * np.diff(grid)[:, None]).as_matrix()
    # running product cum[k] = steps[0] ... steps[k-1] as a prefix scan: log2(K) batched products
    # instead of K single ones (40 samples a sweep at 400 Hz: 54 instead of 190 us, twice a sweep)
    off = 1
    while off < len(cum):
        cum[off:] = cum[:-off] @ cum[off:]
        off *= 2
    return _GyroRotation(grid - t0, cum, w_l)


def imu_motion(imu: ImuData, T_imu_lidar: np.ndarray, t0: float, duration_s: float,
               velocity_lidar: np.ndarray, fit_window_s: float = 0.0) -> MotionModel | None:
    """Motion model over [t0, t0 + duration]: rotation from the gyro (fitted over ``fit_window_s``,
    see ``_gyro_rotation``), translation ``t * velocity_lidar`` (m/s in the LiDAR frame at t0). None
    when the IMU does not cover the interval."""
    R_lidar_imu = invert_T(np.asarray(T_imu_lidar, dtype=np.float64))[:3, :3]
    rot = _gyro_rotation(imu, R_lidar_imu, t0, t0 + max(duration_s, 1e-6), fit_window_s)
    if rot is None:
        return None
    v = np.asarray(velocity_lidar, dtype=np.float64).reshape(3)

    def model(t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        T = np.tile(np.eye(4), (t.shape[0], 1, 1))
        T[:, :3, :3] = rot(t)
        T[:, :3, 3] = t[:, None] * v[None, :]
        return T

    return model


def deskew(scan: LidarScan, T_start_t: MotionModel | np.ndarray) -> np.ndarray:
    """Undistort a sweep: every point moved into the LiDAR frame at ``scan.stamp``.

    T_start_t: a ``MotionModel`` (``f(t) -> (N, 4, 4)``), or a (6,) constant twist
    ``[w_x, w_y, w_z, v_x, v_y, v_z]`` (rad/s, m/s, LiDAR frame at the stamp).
    Returns (N, 3) float64, metres, LiDAR frame at the scan stamp.
    """
    pts = np.asarray(scan.points_lidar, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise AglocError(f"deskew: scan at {scan.stamp:.3f} needs (N, 3) points, got {pts.shape}")
    t = np.asarray(scan.time_offset, dtype=np.float64).reshape(-1)
    if t.shape[0] != pts.shape[0]:
        raise AglocError(f"deskew: scan at {scan.stamp:.3f} has {pts.shape[0]} points but "
                         f"{t.shape[0]} time offsets")
    if pts.shape[0] == 0 or not np.any(t):
        return pts.copy()
    model = T_start_t if callable(T_start_t) else constant_velocity(np.asarray(T_start_t))
    q = np.round(t / _TIME_QUANTUM_S).astype(np.int64)
    if np.all(q[1:] >= q[:-1]):  # a spinning LiDAR's points in firing order: no sort needed
        new = np.empty(len(q), dtype=bool)
        new[0] = True
        np.not_equal(q[1:], q[:-1], out=new[1:])
        uq, inv = q[new], np.cumsum(new) - 1
    else:
        uq, inv = np.unique(q, return_inverse=True)
    T = model(uq * _TIME_QUANTUM_S)
    if T.shape != (len(uq), 4, 4):
        raise AglocError(f"deskew: motion model returned shape {T.shape}, expected ({len(uq)}, 4, 4)")
    A = T[inv, :3, :]  # (N, 3, 4): each point's [R | t]; columns times coordinates beat a batched einsum
    return A[:, :, 0] * pts[:, 0:1] + A[:, :, 1] * pts[:, 1:2] + A[:, :, 2] * pts[:, 2:3] + A[:, :, 3]


# --------------------------------------------------------------------------------------------
# Keyframe clouds





def load_points_and_ground(path: str | Path, points_key: str, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(points (M, 3) float32, ground (M,) bool) from an npz holding ``points_key`` and ``ground``;
    a missing, unreadable or misshapen file is an AglocError naming it as ``what``."""
    p = Path(path)
    try:
        with np.load(p) as z:
            pts = np.asarray(z[points_key], dtype=np.float32)
            ground = np.asarray(z["ground"], dtype=bool)
    except (OSError, KeyError, ValueError) as exc:
        raise AglocError(f"{p}: not a {what} (needs arrays {points_key} and ground): {exc}") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or ground.shape != (pts.shape[0],):
        raise AglocError(f"{p}: {what} needs {points_key} (M, 3) and ground (M,), "
                         f"got {pts.shape} and {ground.shape}")
    return pts, ground


def load_keyframe_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A keyframe npz -> (points_lidar (M, 3) float32, metres, keyframe LiDAR frame; ground (M,) bool)."""
    return load_points_and_ground(path, "points_lidar", "keyframe cloud")


def _voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(pc.voxel_down_sample(voxel).points)


def write_keyframe_cloud(path: Path, points_lidar: np.ndarray, *, index: int, stamp: float,
                         T_map_lidar: np.ndarray, voxel_m: float, sensor_height_m: float | None) -> None:
    """Voxelize a deskewed sweep (N, 3) float64 (keyframe LiDAR frame), label its ground and write the
    keyframe npz (see ``load_keyframe_cloud``). The ground RANSAC is seeded with the keyframe index,
    so a keyframe's labels do not depend on where (which process) they were computed."""
    from agloc.frontend.ground import segment_ground

    kpts = _voxel_downsample(points_lidar, voxel_m)
    ground = segment_ground(kpts, sensor_height_hint=sensor_height_m, rng_seed=index)
    save_npz_atomic(path, points_lidar=kpts.astype(np.float32), ground=ground, stamp=np.float64(stamp),
                      T_map_lidar=T_map_lidar, index=np.int64(index))


class _KeyframeInline:
    """Keyframe clouds written in this process, one at a time."""

    def __init__(self, params: OdometryParams) -> None:
        self._params = params

    def add(self, path: Path, points_lidar: np.ndarray, index: int, stamp: float, T_map_lidar: np.ndarray) -> None:
        write_keyframe_cloud(path, points_lidar, index=index, stamp=stamp, T_map_lidar=T_map_lidar,
                             voxel_m=self._params.keyframe_voxel_m, sensor_height_m=self._params.sensor_height_m)

    def close(self) -> None:
        pass

    def abort(self) -> None:
        pass


class _KeyframeWorker:
    """Keyframe clouds written by a worker process (``agloc.frontend.keyframe_worker``) while this one registers.

    small_gicp and Open3D hold the GIL, so only a second process overlaps the two. Each sweep goes
    over as an ``.npy`` beside its keyframe (a pipe would block this process while the worker
    computes); at most ``max_pending`` keyframes are in flight, which bounds memory and disk.
    ``close`` waits for every keyframe and raises the worker's error, if any.
    """

    def __init__(self, params: OdometryParams, keyframe_dir: Path, max_pending: int = 8) -> None:
        self._params = params
        self._dir = keyframe_dir
        self._max = max_pending
        self._pending: list[tuple[int, Path]] = []
        env = dict(os.environ)
        env["OMP_NUM_THREADS"] = "1"  # one core for the worker, the rest for the registration
        root = str(Path(__file__).resolve().parents[2])  # the checkout (agloc/frontend/odometry.py)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._proc = subprocess.Popen([sys.executable, "-m", "agloc.frontend.keyframe_worker"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True, env=env)

    def add(self, path: Path, points_lidar: np.ndarray, index: int, stamp: float, T_map_lidar: np.ndarray) -> None:
        assert self._proc.stdin is not None
        src = self._dir / f".sweep_{index:06d}.npy"
        np.save(src, np.ascontiguousarray(points_lidar, dtype=np.float64))
        job = {"index": index, "points": str(src), "path": str(path), "stamp": stamp,
               "T_map_lidar": np.asarray(T_map_lidar, dtype=np.float64).tolist(),
               "voxel_m": self._params.keyframe_voxel_m, "sensor_height_m": self._params.sensor_height_m}
        try:
            self._proc.stdin.write(json.dumps(job) + "\n")
            self._proc.stdin.flush()
        except OSError:  # the worker is gone: report its error (or its exit)
            src.unlink(missing_ok=True)
            while self._pending:
                self._wait_one()
            self.abort()
            raise AglocError(f"odometry: keyframe worker exited with status {self._proc.returncode} "
                             f"before keyframe {index}") from None
        self._pending.append((index, src))
        while len(self._pending) > self._max:
            self._wait_one()

    def _wait_one(self) -> None:
        assert self._proc.stdout is not None
        line = self._proc.stdout.readline().strip()
        if not line.startswith("ok "):
            k = self._pending[0][0] if self._pending else -1
            self.abort()
            detail = line.split(" ", 2)[2] if line.startswith("error ") and line.count(" ") >= 2 else \
                f"the worker exited with status {self._proc.returncode}"
            raise AglocError(f"odometry: writing keyframe cloud {k} failed: {detail} (see the worker's "
                             "traceback above)")
        k = int(line.split()[1])
        if not self._pending or self._pending[0][0] != k:
            self.abort()
            raise AglocError(f"odometry: keyframe worker answered for keyframe {k} out of order")
        self._pending.pop(0)

    def close(self) -> None:
        assert self._proc.stdin is not None
        while self._pending:
            self._wait_one()
        self._proc.stdin.close()
        if self._proc.wait() != 0:
            raise AglocError(f"odometry: keyframe worker exited with status {self._proc.returncode}")

    def abort(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.wait()
        for _, src in self._pending:
            src.unlink(missing_ok=True)
        self._pending.clear()


# --------------------------------------------------------------------------------------------
# Information from the GICP Hessian


def _edge_information(H: np.ndarray, error: float, n_inliers: int, params: OdometryParams) -> np.ndarray:
    """(6, 6) information of a keyframe's pose from small_gicp's Hessian, GTSAM [rot, trans] order.

    small_gicp sums ``J^T M J`` with covariances normalised to a fixed shape, so H's scale is not
    metric; only its shape (which directions the scene constrains, and how much less the weak ones)
    is kept. It is scaled uniformly so that its surest direction has the sigma
    ``min_sigma_translation_m`` in translation or ``min_sigma_rotation_deg`` in rotation, whichever
    is reached first. The scale once came from the residuals (mean Mahalanobis residual 3 per
    inlier), which on the synthetic cities gave per-edge sigmas 5 to 10 times the edges' true errors
    (0.05 deg against 0.006-0.01 deg, 1-2 cm against 1-6 mm): harmless beside a tactical gyro,
    but a MEMS gyro then outweighed the odometry and its noise went into every pose (rotation mean
    0.06 deg instead of 0.02). ``error`` and ``n_inliers`` (the residuals) no longer enter it.
    """
    H = 0.5 * (np.asarray(H, dtype=np.float64) + np.asarray(H, dtype=np.float64).T)
    lam_r = float(np.linalg.eigvalsh(H[:3, :3]).max())
    lam_t = float(np.linalg.eigvalsh(H[3:, 3:]).max())
    s_t = params.min_sigma_translation_m
    s_r = np.radians(params.min_sigma_rotation_deg)
    scales = []
    if lam_t > 0:
        scales.append(1.0 / (s_t**2 * lam_t))
    if lam_r > 0:
        scales.append(1.0 / (s_r**2 * lam_r))
    return H * min(scales) if scales else H


# --------------------------------------------------------------------------------------------
# Odometry


def _initial_pose(initial: Trajectory, stamp: float) -> np.ndarray:
    lo, hi = float(initial.stamps[0]), float(initial.stamps[-1])
    if stamp < lo - _INITIAL_MAX_GAP_S or stamp > hi + _INITIAL_MAX_GAP_S:
        raise AglocError(f"odometry: first scan at {stamp:.3f} s is more than {_INITIAL_MAX_GAP_S} s outside "
                         f"the initial trajectory [{lo:.3f}, {hi:.3f}]; give an initial trajectory that "
                         "covers the sequence")
    if len(initial) == 1:
        return initial.poses[0].copy()
    return initial.interpolate(np.array([min(max(stamp, lo), hi)])).poses[0]


def _initial_twist(initial: Trajectory | None, t0: float, t1: float) -> np.ndarray | None:
    """Twist of the LiDAR over [t0, t1] from the initial trajectory (its relative motion is good even
    when its absolute position is metres off), or None outside it."""
    if initial is None or len(initial) < 2 or t0 < initial.stamps[0] or t1 > initial.stamps[-1] or t1 <= t0:
        return None
    T = initial.interpolate(np.array([t0, t1])).poses
    return _twist_of(invert_T(T[0]) @ T[1], t1 - t0)


def _twist_of(T_a_b: np.ndarray, dt: float) -> np.ndarray:
    """Constant twist (rad/s, m/s in frame a) that moves a to b in dt seconds (decoupled SO(3) x R^3)."""
    # a product of rigid transforms from small_gicp and the initial trajectory: already a rotation, so
    # scipy's orthonormalisation (an SVD, 0.1 ms a call, twice a sweep) is skipped
    w = Rotation.from_matrix(T_a_b[:3, :3], assume_valid=True).as_rotvec() / dt
    return np.concatenate([w, T_a_b[:3, 3] / dt])


def _predict(T_map_prev: np.ndarray, twist: np.ndarray, dt: float, R_prev_cur: np.ndarray | None) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_prev_cur if R_prev_cur is not None else Rotation.from_rotvec(twist[:3] * dt).as_matrix()
    T[:3, 3] = twist[3:] * dt
    return T_map_prev @ T


def _prepare_sweep(first: LidarScan, t_mid: float, twist: np.ndarray, imu: ImuData | None,
                   T_imu_lidar: np.ndarray, can_deskew: bool, params: OdometryParams,
                   num_threads: int) -> tuple[np.ndarray, Any, bool]:
    """Deskew a sweep into the LiDAR frame at ``t_mid`` (s after its first point) with the gyro (if it
    covers the sweep) and ``twist``, then downsample with covariances for GICP.

    first: the sweep with time offsets from its first point. Returns (points (N, 3) float64, LiDAR
    frame at mid-sweep; small_gicp.PointCloud downsampled; whether the deskewing rotation came from
    the gyro, so that only the twist's velocity entered it).
    """
    import small_gicp

    gyro = False
    if can_deskew:
        model: MotionModel | None = None
        duration = float(np.max(first.time_offset))
        if imu is not None:
            model = imu_motion(imu, T_imu_lidar, first.stamp, duration, twist[3:], params.gyro_fit_window_s)
            gyro = model is not None
        if model is None:
            model = constant_velocity(twist)
        T_mid_first = invert_T(model(np.array([t_mid]))[0])
        start_model = model

        def mid_model(t: np.ndarray) -> np.ndarray:
            # straight into the mid-sweep frame: one transform per firing time, not a second pass
            # over every point
            return T_mid_first @ start_model(t)

        p = deskew(first, mid_model)
    else:
        p = np.asarray(first.points_lidar, dtype=np.float64)
    pc, _ = small_gicp.preprocess_points(p, downsampling_resolution=params.voxel_size_m,
                                         num_neighbors=params.num_neighbors, num_threads=num_threads)
    if pc.size() < params.min_points:
        raise RegistrationError(f"odometry: scan at {first.stamp:.3f} s has {pc.size()} points after "
                                f"{params.voxel_size_m} m downsampling, fewer than min_points="
                                f"{params.min_points}; check the LiDAR topic and range limits")
    return p, pc, gyro


def run_odometry(
    scans: Iterable[LidarScan],
    *,
    imu: ImuData | None,
    T_imu_lidar: np.ndarray,
    initial: Trajectory | None,
    params: OdometryParams,
    keyframe_dir: Path | None = None,
    keyframe_worker: bool = True,
) -> OdometryResult:
    """Scan-to-map LiDAR odometry over a stream of sweeps.

    scans: sweeps in increasing stamp order, consumed one at a time. imu: gyro for deskewing and
    rotation prediction (None: constant velocity only). T_imu_lidar: (4, 4) maps LiDAR points into
    the IMU frame. initial: T_map_lidar reference trajectory (INS/GNSS) giving the first pose and the
    first velocity; None starts at the identity. keyframe_dir: where keyframe npz files go (None:
    no clouds written). Raises RegistrationError when a sweep has too few points to register.

    With ``params.num_threads >= 2`` and a keyframe_dir, the keyframe clouds (voxelizing, ground,
    writing: as much CPU as the registration) run in a worker process on one of those threads while
    this one registers the sweeps with the others; the files are the same as the inline ones for the
    same registration threads (tests/test_odometry.py). ``keyframe_worker`` False writes them inline
    with all ``num_threads`` registering (a caller that runs several odometries in processes side by
    side has the cores busy without a worker each).
    """
    T_imu_lidar = np.asarray(T_imu_lidar, dtype=np.float64)
    if T_imu_lidar.shape != (4, 4):
        raise AglocError(f"odometry: T_imu_lidar must be a (4, 4) matrix, got {T_imu_lidar.shape}")
    nt = params.num_threads
    keyframes: _KeyframeInline | _KeyframeWorker | None = None
    if keyframe_dir is not None:
        Path(keyframe_dir).mkdir(parents=True, exist_ok=True)
        if nt >= 2 and keyframe_worker:
            try:
                keyframes, nt = _KeyframeWorker(params, Path(keyframe_dir)), nt - 1
            except OSError as exc:  # no interpreter to start (embedded Python): everything inline
                log.warning("odometry: no keyframe worker process (%s); keyframe clouds are written inline", exc)
                keyframes = _KeyframeInline(params)
        else:
            keyframes = _KeyframeInline(params)
    try:
        return _odometry_loop(scans, imu, T_imu_lidar, initial, params, keyframe_dir, keyframes, nt)
    except BaseException:
        if keyframes is not None:
            keyframes.abort()
        raise


def _odometry_loop(scans: Iterable[LidarScan], imu: ImuData | None, T_imu_lidar: np.ndarray,
                   initial: Trajectory | None, params: OdometryParams, keyframe_dir: Path | None,
                   keyframes: _KeyframeInline | _KeyframeWorker | None, nt: int) -> OdometryResult:
    import small_gicp

    voxelmap = small_gicp.GaussianVoxelMap(params.map_voxel_m)
    voxelmap.set_lru(horizon=params.lru_horizon, clear_cycle=params.lru_clear_cycle)

    kf_stamps: list[float] = []
    kf_poses: list[np.ndarray] = []
    kf_paths: list[Path] = []
    scan_stamps: list[float] = []
    scan_poses: list[np.ndarray] = []
    edges: list[RelativePose] = []
    n_scans = 0
    n_not_converged = 0
    n_large = 0
    n_redeskewed = 0
    iterations: list[int] = []
    inlier_frac: list[float] = []
    t_start = time.perf_counter()
    t_register = 0.0

    T_map_prev: np.ndarray | None = None
    t_prev = 0.0
    twist = np.zeros(6)
    travel_since_kf = 0.0
    T_map_last_kf: np.ndarray | None = None
    R_lidar_imu = invert_T(T_imu_lidar)[:3, :3]

    for scan in scans:
        check_stop("odometry")  # a stop signal ends a chunk running in a task-runner thread promptly
        stamp = float(scan.stamp)
        pts_raw = np.asarray(scan.points_lidar, dtype=np.float64)
        if pts_raw.ndim != 2 or pts_raw.shape[1] != 3 or len(scan.time_offset) != len(pts_raw):
            raise AglocError(f"odometry: scan at {stamp:.3f} s needs (N, 3) points and N time offsets, got "
                             f"{pts_raw.shape} and {len(scan.time_offset)}")
        if not np.isfinite(pts_raw).all():  # the per-point mask only then (0.2 ms a sweep)
            finite = np.all(np.isfinite(pts_raw), axis=1)
            scan = LidarScan(stamp, scan.points_lidar[finite], np.asarray(scan.time_offset)[finite])
        t_off = np.asarray(scan.time_offset, dtype=np.float64)
        t_lo, t_hi = (float(t_off.min()), float(t_off.max())) if len(scan) else (0.0, 0.0)
        # The pose is estimated at mid-sweep (KISS-ICP's choice): a velocity error then stretches the
        # deskewed cloud symmetrically instead of shifting it, which would feed back into the next
        # velocity estimate and oscillate.
        mid = 0.5 * (t_lo + t_hi)
        t_ref = stamp + mid
        if T_map_prev is not None and t_ref <= t_prev:
            raise AglocError(f"odometry: scan times must increase, got a sweep at {t_ref:.6f} s after "
                             f"{t_prev:.6f} s (scan stamp {stamp:.6f})")
        if T_map_prev is None:
            cv = _initial_twist(initial, t_ref, t_ref + 0.1)
            if cv is not None:
                twist = cv

        can_deskew = params.deskew and len(scan) > 0 and t_hi > t_lo
        # motion runs from the sweep's first point (drivers that stamp the sweep end give negative offsets)
        first = LidarScan(stamp + t_lo, scan.points_lidar, t_off - t_lo)

        t0 = time.perf_counter()
        pts, src, gyro_deskew = _prepare_sweep(first, mid - t_lo, twist, imu, T_imu_lidar, can_deskew, params, nt)
        H = np.zeros((6, 6))
        err, n_in = 0.0, 0
        if T_map_prev is None:
            T_map_cur = (_initial_pose(initial, t_ref) if initial is not None else np.eye(4))
        else:
            dt = t_ref - t_prev
            R_pc = None
            if imu is not None:
                rot = _gyro_rotation(imu, R_lidar_imu, t_prev, t_ref)
                R_pc = None if rot is None else rot.end()
            T_guess = _predict(T_map_prev, twist, dt, R_pc)
            res = small_gicp.align(voxelmap, src, T_guess,
                                   max_correspondence_distance=params.max_correspondence_m,
                                   num_threads=nt, max_iterations=params.max_iterations)
            new_twist = _twist_of(invert_T(T_map_prev) @ np.asarray(res.T_target_source), dt)
            # the motion changed within a sweep (a turn begins, a stop): deskew again with the new
            # estimate and refine, so the sweep's cloud is not bent by the previous sweep's motion.
            # Where the gyro gave the deskewing rotation, only the velocity entered it: a changed
            # rotation rate alone would deskew the same cloud again (18 of the 66 re-deskewed sweeps
            # of a 300 m synthetic city: a second preprocessing and alignment each, for a velocity change
            # within the threshold).
            if can_deskew and ((not gyro_deskew and np.linalg.norm(new_twist[:3] - twist[:3]) > _REDESKEW_RAD_S)
                               or np.linalg.norm(new_twist[3:] - twist[3:]) > _REDESKEW_M_S):
                pts, src, _ = _prepare_sweep(first, mid - t_lo, new_twist, imu, T_imu_lidar, can_deskew,
                                             params, nt)
                res = small_gicp.align(voxelmap, src, np.asarray(res.T_target_source),
                                       max_correspondence_distance=params.max_correspondence_m,
                                       num_threads=nt, max_iterations=params.max_iterations)
                n_redeskewed += 1
            T_map_cur = np.asarray(res.T_target_source)
            H, err, n_in = np.asarray(res.H), float(res.error), int(res.num_inliers)
            iterations.append(int(res.iterations))
            inlier_frac.append(n_in / max(src.size(), 1))
            if not res.converged:
                n_not_converged += 1
            # a correction far beyond the prediction's typical error hints at a wrong local minimum
            corr = invert_T(T_guess) @ T_map_cur
            if (np.linalg.norm(corr[:3, 3]) > params.max_correspondence_m
                    or Rotation.from_matrix(corr[:3, :3], assume_valid=True).magnitude() > np.radians(5.0)):
                n_large += 1
                log.warning("odometry: scan at %.3f s moved %.2f m from its prediction", stamp,
                            float(np.linalg.norm(corr[:3, 3])))
            twist = _twist_of(invert_T(T_map_prev) @ T_map_cur, dt)
            travel_since_kf += float(np.linalg.norm(T_map_cur[:3, 3] - T_map_prev[:3, 3]))
        voxelmap.insert(src, T_map_cur)
        t_register += time.perf_counter() - t0

        # Keyframes by distance, and by time during stops: a pose only every metre would leave a stop's
        # seconds to interpolation between poses many seconds apart, which misplaces the images taken
        # while the vehicle pulls away.
        if (T_map_last_kf is None or travel_since_kf >= params.keyframe_distance_m
                or t_ref - kf_stamps[-1] >= params.keyframe_max_interval_s):
            k = len(kf_stamps)
            if T_map_last_kf is not None:
                edges.append(RelativePose(k - 1, k, invert_T(T_map_last_kf) @ T_map_cur,
                                          _edge_information(H, err, n_in, params)))
            kf_stamps.append(t_ref)
            kf_poses.append(T_map_cur.copy())
            if keyframes is not None:
                path = Path(keyframe_dir or ".") / f"keyframe_{k:06d}.npz"
                keyframes.add(path, pts, k, t_ref, T_map_cur.copy())
                kf_paths.append(path)
            T_map_last_kf = T_map_cur.copy()
            travel_since_kf = 0.0

        scan_stamps.append(t_ref)
        scan_poses.append(T_map_cur.copy())
        T_map_prev = T_map_cur
        t_prev = t_ref
        n_scans += 1

    if n_scans == 0:
        raise AglocError("odometry: no LiDAR scans were given")
    if keyframes is not None:
        keyframes.close()
    wall = time.perf_counter() - t_start
    stats: dict[str, Any] = {
        "scans": n_scans,
        "keyframes": len(kf_stamps),
        "not_converged": n_not_converged,
        "large_corrections": n_large,
        "redeskewed": n_redeskewed,
        "mean_iterations": float(np.mean(iterations)) if iterations else 0.0,
        "mean_inlier_fraction": float(np.mean(inlier_frac)) if inlier_frac else 0.0,
        "min_inlier_fraction": float(np.min(inlier_frac)) if inlier_frac else 0.0,
        "wall_s": wall,
        "register_s": t_register,
        "scans_per_s": n_scans / wall if wall > 0 else 0.0,
        "voxelmap_size": int(voxelmap.size()),
    }
    log.info("odometry: %d scans, %d keyframes, %.1f scans/s", n_scans, len(kf_stamps), stats["scans_per_s"])
    traj = Trajectory(np.asarray(kf_stamps), np.asarray(kf_poses).reshape(-1, 4, 4), "lidar")
    scans_traj = Trajectory(np.asarray(scan_stamps), np.asarray(scan_poses).reshape(-1, 4, 4), "lidar")
    return OdometryResult(traj, edges, kf_paths, stats, scans_traj)
