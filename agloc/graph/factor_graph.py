"""The tightly coupled multi-sensor pose graph (paper section 4.3) and its solution.

States, one set per LiDAR keyframe k:
  ``X_k`` gtsam ``Pose3`` = ``T_map_imu`` at the keyframe stamp (the IMU/body pose, so the IMU and the
  GNSS lever arm act on it directly), ``V_k`` velocity of the IMU in the map frame (m/s) and ``B_k``
  ``imuBias.ConstantBias`` (accelerometer m/s^2, gyroscope rad/s).
LiDAR measurements (odometry, loops, aerial priors) are about ``T_map_lidar`` and are moved onto the
body frame here with ``T_imu_lidar`` (measurement and information), so callers never see the body frame:
the result is ``T_map_lidar`` again.

Factors (each switchable in ``GraphParams``):
  IMU ``CombinedImuFactor`` between consecutive keyframes (noise and bias random walk from the profile),
  GNSS ``GPSFactorArm`` with the antenna lever arm under a robust kernel, odometry ``BetweenFactorPose3``,
  loops ``BetweenFactorPose3`` under a robust kernel, aerial-ground ``PriorFactorPose3`` carrying the ALS
  registration's information (degenerate directions weak). The map frame is the city ENU frame, i.e.
  the ALS frame, so the aerial priors tie the solution to the ALS.

Information matrices are (6, 6) in GTSAM's Pose3 tangent order ``[rot (rad), trans (m)]`` and in the
local (right) tangent space: a measured pose ``T`` with error ``xi`` means ``T_true = T @ Exp(xi)``.

Variance components (``GraphParams.variance_components``): after the solve, each factor group's a-posteriori
variance factor ``v'Pv / r`` is estimated from the drive's own residuals (:func:`group_redundancy`,
:class:`VarianceComponents`), and the released covariances are those of the graph with each group's noise
times its factor (``inflate``: only factors above 1).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from agloc.build.records import RelativePose
from agloc.errors import CalibrationError, GraphError
from agloc.sensors.profiles import MEMS_GYRO_DENSITY
from agloc.trajectory import Trajectory, invert_T

if TYPE_CHECKING:
    from agloc.config import GraphParams, ImuSensor
    from agloc.geo import EnuFrame
    from agloc.sensors.data import GnssData, ImuData

log = logging.getLogger(__name__)

__all__ = [
    "AerialPrior",
    "GnssPositions",
    "GraphInputs",
    "GraphResult",
    "RelativePose",
    "VarianceComponents",
    "ablation",
    "camera_trajectory",
    "gnss_to_enu",
    "group_redundancy",
    "image_poses_at",
    "image_rotation_covariance",
    "imu_poses_at",
    "lidar_poses_at",
    "optimize",
    "scan_poses",
]


# --------------------------------------------------------------------------------------------
# Input containers


@dataclass
class AerialPrior:
    """Pose of one keyframe measured by registering its submap to the ALS.

    T_map_lidar: (4, 4) measured ``T_map_lidar`` of that keyframe, city ENU (= ALS) frame.
    information: (6, 6) GTSAM order [rot, trans], local tangent; degenerate directions already weak.
    """

    keyframe: int
    T_map_lidar: np.ndarray
    information: np.ndarray


@dataclass
class GnssPositions:
    """GNSS antenna positions: stamps (N,) s; positions_enu (N, 3) m city ENU; cov (N, 3, 3) m^2 ENU."""

    stamps: np.ndarray
    positions_enu: np.ndarray
    cov: np.ndarray

    def __len__(self) -> int:
        return int(np.asarray(self.stamps).shape[0])


def _identity() -> np.ndarray:
    return np.eye(4)


def _zeros3() -> np.ndarray:
    return np.zeros(3)


@dataclass
class GraphInputs:
    """Everything the graph is built from.

    stamps: (K,) s keyframe stamps, strictly increasing. T_map_lidar_init: (K, 4, 4) initial poses
    (LiDAR odometry aligned to the map). odometry, loops: relative LiDAR poses (``agloc.build.records.RelativePose``).
    aerial: ALS registration priors. gnss: antenna positions or None. imu: IMU samples (IMU frame) or
    None. imu_params: the profile's IMU noise. T_imu_lidar: (4, 4) maps LiDAR points into the IMU
    frame. lever_arm_imu: (3,) m, GNSS antenna phase centre in the IMU frame. gyro_error_psd: for the image
    poses only, where ``imu``'s gyro rates are denoised (``agloc.sensors.gyro_denoise``): (freqs (F,) Hz, (F, 3)
    one-sided (rad/s)^2/Hz) the spectrum of the error they still carry; None: the raw rates, white noise of
    ``imu_params.gyro_noise_density``. deskew_sweep_s: where the scans were deskewed with these same denoised
    rates (``processing.odometry.gyro_denoise``), the sweep's duration, s: each scan's pose then carries the
    deskewing's share of their error, which the gyro bridge between scans shares (:func:`image_rotation_covariance`);
    None: the scans were deskewed otherwise.
    """

    stamps: np.ndarray
    T_map_lidar_init: np.ndarray
    odometry: list[Any]
    loops: list[Any]
    aerial: list[AerialPrior]
    gnss: GnssPositions | None
    imu: ImuData | None
    imu_params: ImuSensor
    T_imu_lidar: np.ndarray = field(default_factory=_identity)
    lever_arm_imu: np.ndarray = field(default_factory=_zeros3)
    gyro_error_psd: tuple[np.ndarray, np.ndarray] | None = None
    deskew_sweep_s: float | None = None


@dataclass
class GraphResult:
    """The solved graph.

    trajectory: ``T_map_lidar`` at the keyframe stamps. sigma_position_m: (K,) the LiDAR position's
    :func:`radial_sigma` (half the radius holding 95.45 % of its error, the 1-D 2-sigma share) from
    the marginal covariance, m (NaN if marginals were off). sigma_rotation_deg: (K,) the same of the
    rotation, degrees. covariance: (K, 6, 6) the marginal covariances themselves, GTSAM order [rot
    (rad), trans (m)], LiDAR frame, right tangent (NaN if marginals were off). velocities: (K, 3) IMU velocity, m/s, map
    frame (NaN without IMU). biases: (K, 6) [acc m/s^2 (3), gyro rad/s (3)] in the IMU frame.
    iterations, initial_error, final_error (GTSAM's 0.5 * sum of squared whitened errors), time_s
    (build + solve + marginals), factor_counts: factors per kind. variance: the a-posteriori variance
    components (:class:`VarianceComponents`) when ``GraphParams.variance_components`` is on, else None.
    """

    trajectory: Trajectory
    sigma_position_m: np.ndarray
    sigma_rotation_deg: np.ndarray
    velocities: np.ndarray
    biases: np.ndarray
    iterations: int
    initial_error: float
    final_error: float
    time_s: float
    factor_counts: dict[str, int]
    timings: dict[str, float] = field(default_factory=dict)
    covariance: np.ndarray | None = None
    variance: VarianceComponents | None = None


VARIANCE_GROUPS = ("imu", "odometry", "loop", "aerial", "gnss")
"""The factor groups whose variance factor :func:`estimate_variance_components` estimates (the bias prior,
the IMU-outage velocity priors and the fallback first-pose prior form the group ``prior``, held at 1)."""

MIN_GROUP_REDUNDANCY = 6.0
"""A group whose redundancy is below this keeps its factor: its estimate would scatter by sqrt(2 / r) (58 % at
6), and a group that the other groups barely check says little about its own noise."""


@dataclass
class VarianceComponents:
    """A-posteriori variance components of a solved graph, per factor group (:data:`VARIANCE_GROUPS`).

    factors: the variance factor applied to each group (its covariances times this; 1 where not
    estimated). estimates: each group's last estimate ``factor * v'Pv / r`` before clipping (NaN where its
    redundancy is under :data:`MIN_GROUP_REDUNDANCY`). weighted_residual: ``v'Pv`` of the group at the last
    estimate (whitened squared residuals, under the factors then applied). redundancy: the group's ``r``
    (its rows minus its share of the hat matrix' trace). rows: the group's residual rows. iterations: solves
    after the first. converged: the last estimate changed every applied factor by less than the tolerance.
    """

    factors: dict[str, float]
    estimates: dict[str, float]
    weighted_residual: dict[str, float]
    redundancy: dict[str, float]
    rows: dict[str, int]
    iterations: int
    converged: bool


def gnss_to_enu(gnss: GnssData, frame: EnuFrame, *, default_sigma_m: float = 3.0) -> GnssPositions:
    """Antenna fixes in the city ENU frame; NO_FIX samples are skipped.

    The NavSatFix covariance is already in local ENU axes; over a city the local and the city ENU
    axes differ by well under a milliradian, so it is used as is. A fix whose covariance is not
    positive definite (receivers that report none send zeros) gets ``default_sigma_m`` on each axis.
    """
    from agloc.sensors.data import STATUS_NO_FIX

    status = np.asarray(gnss.status)
    keep = status != STATUS_NO_FIX if status.size else np.ones(len(gnss), dtype=bool)
    stamps = np.asarray(gnss.stamps, dtype=np.float64)[keep]
    if len(stamps) == 0:
        return GnssPositions(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    positions = frame.geodetic_to_enu(np.asarray(gnss.lat)[keep], np.asarray(gnss.lon)[keep],
                                      np.asarray(gnss.h)[keep])
    cov = np.array(np.asarray(gnss.cov_enu, dtype=np.float64)[keep])
    bad = ~np.all(np.isfinite(cov), axis=(1, 2))
    bad[~bad] = np.linalg.eigvalsh(0.5 * (cov[~bad] + np.swapaxes(cov[~bad], 1, 2))).min(axis=1) <= 0
    cov[bad] = np.eye(3) * default_sigma_m**2
    return GnssPositions(stamps, np.asarray(positions, dtype=np.float64).reshape(-1, 3), cov)


# --------------------------------------------------------------------------------------------
# Pose transfer


def _check_rigid(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"{name} must be a finite (4, 4) matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or \
            not np.allclose(T[3], [0, 0, 0, 1]):
        raise CalibrationError(f"{name} is not a rigid transform (orthonormal rotation, last row 0 0 0 1)")
    return T


def lidar_poses_at(lidar: Trajectory, stamps: np.ndarray) -> Trajectory:
    """``T_map_lidar`` at ``stamps`` (inside the keyframe span) by SE(3) interpolation."""
    return lidar.interpolate(np.asarray(stamps, dtype=np.float64))


def camera_trajectory(lidar: Trajectory, stamps: np.ndarray, T_cam_lidar: np.ndarray) -> Trajectory:
    """Camera poses ``T_map_cam = T_map_lidar(t) @ T_cam_lidar^-1`` at the image ``stamps``.

    With these, an ALS point projects as ``p_img = K @ T_map_cam^-1 @ p_als``
    ``= K @ T_cam_lidar @ T_map_lidar^-1 @ p_als`` (the paper's projection equation).
    """
    T = _check_rigid(T_cam_lidar, "T_cam_lidar")
    return lidar_poses_at(lidar, stamps).transformed(invert_T(T), "camera")


def _so3_exp(w: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations of (N, 3) rotation vectors (rad), Rodrigues; under 1e-9 rad ``I + [w]x``.

    Batched because the IMU bridge exponentiates every sample's ``w * dt`` (10^5 a drive): one call per
    sample cost 2 s of the graph stage on a 1 km city."""
    w = np.asarray(w, dtype=np.float64).reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    W = np.zeros((len(w), 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    small = th < 1e-9
    t = np.where(small, 1.0, th)
    a = np.where(small, 1.0, np.sin(t) / t)
    b = np.where(small, 0.0, (1.0 - np.cos(t)) / t**2)
    return np.eye(3) + a[:, None, None] * W + b[:, None, None] * (W @ W)


def imu_poses_at(result: GraphResult, inputs: GraphInputs, stamps: np.ndarray) -> Trajectory:
    """``T_map_lidar`` at ``stamps`` by IMU integration between the optimised keyframes.

    From keyframe k's solved pose, velocity and bias, the bias-corrected IMU samples are integrated
    (zero-order hold, the preintegration's model) up to each stamp; the mismatch of that dead
    reckoning with keyframe k+1 is spread linearly in time (right-multiplied by
    ``Exp(s * Log(pred(t_k+1)^-1 X_k+1))``), so the poses meet both keyframes exactly. Intervals
    without IMU samples (an outage) fall back to SE(3) interpolation, as does everything when the
    result has no velocities (no IMU in the graph). The image poses of a build come from
    :func:`image_poses_at` (between every scan's optimised pose) instead; this is the keyframe
    variant it was measured against.
    """
    traj = result.trajectory
    q = np.asarray(stamps, dtype=np.float64)
    if inputs.imu is None or len(inputs.imu) < 2 or not np.all(np.isfinite(result.velocities)):
        return lidar_poses_at(traj, q)
    return _imu_bridge(traj, result.velocities, result.biases, inputs, q)


def _imu_bridge(nodes: Trajectory, velocities: np.ndarray, biases: np.ndarray, inputs: GraphInputs,
                stamps: np.ndarray) -> Trajectory:
    """``T_map_lidar`` at ``stamps`` by bias-corrected IMU integration from the node before each
    stamp, its mismatch with the next node spread linearly in time (see :func:`imu_poses_at`).

    nodes: ``T_map_lidar`` at the node stamps; velocities (K, 3) m/s map frame and biases (K, 6)
    [acc, gyro] of the IMU at those stamps.
    """
    import gtsam

    assert inputs.imu is not None
    q = np.asarray(stamps, dtype=np.float64)
    out = lidar_poses_at(nodes, q)  # also checks the span
    kf = nodes.stamps
    T_imu_lidar = _check_rigid(inputs.T_imu_lidar, "T_imu_lidar")
    X = nodes.poses @ invert_T(T_imu_lidar)
    acc_mid = _midpoints(np.asarray(inputs.imu.acc, dtype=np.float64))
    gyro_mid = _midpoints(np.asarray(inputs.imu.gyro, dtype=np.float64))
    g = np.array([0.0, 0.0, -inputs.imu_params.gravity_m_s2])
    k_of = np.clip(np.searchsorted(kf, q, side="right") - 1, 0, len(kf) - 2)
    needed = np.unique(k_of)
    intervals = _imu_intervals(inputs.imu, kf, inputs.imu_params.max_gap_s, only=needed)
    ks = np.array([k for k in needed if len(intervals[int(k)][0])], dtype=np.int64)
    poses = out.poses.copy()
    if len(ks) == 0:
        return Trajectory(q, poses, "lidar")
    # The intervals are independent: integrate them side by side, piece j of every interval in one batched
    # step (the same operations in the same order as one interval at a time, so the same numbers), the longest
    # intervals first so that those still running at step j are a prefix. 0.15 s instead of 3.5 s for the
    # 2472 scan intervals (99k samples) of a 1 km city.
    counts = np.array([len(intervals[int(k)][0]) for k in ks])
    by_len = np.argsort(-counts, kind="stable")
    ks, counts = ks[by_len], counts[by_len]
    off = np.r_[0, np.cumsum(counts)[:-1]]
    idx = np.concatenate([intervals[int(k)][0] for k in ks])  # (P,) sample of each piece, interval after interval
    dt = np.concatenate([intervals[int(k)][1] for k in ks])  # (P,) s
    seg = np.repeat(np.arange(len(ks)), counts)  # (P,) the piece's interval
    f_b = acc_mid[idx] - biases[ks, :3][seg]  # (P, 3) bias-corrected specific force, IMU frame
    w_b = gyro_mid[idx] - biases[ks, 3:][seg]  # (P, 3) bias-corrected rate, rad/s, IMU frame
    E = _so3_exp(w_b * dt[:, None])  # (P, 3, 3) each piece's rotation
    # state at each piece's start: R (map <- IMU), v, p (map frame), t (s); a_w the acceleration held over it
    R_s, v_s, p_s = np.empty((len(idx), 3, 3)), np.empty((len(idx), 3)), np.empty((len(idx), 3))
    a_s, t_s = np.empty((len(idx), 3)), np.empty(len(idx))
    R, v, p = X[ks, :3, :3].copy(), velocities[ks].copy(), X[ks, :3, 3].copy()
    t = kf[ks].copy()
    for j in range(int(counts[0])):
        n = int(np.count_nonzero(counts > j))
        pos = off[:n] + j
        Rj, vj, pj, dtj = R[:n], v[:n], p[:n], dt[pos][:, None]
        a_w = (Rj @ f_b[pos][:, :, None])[:, :, 0] + g
        R_s[pos], v_s[pos], p_s[pos], a_s[pos], t_s[pos] = Rj, vj, pj, a_w, t[:n]
        p[:n] = pj + vj * dtj + 0.5 * a_w * dtj * dtj
        v[:n] = vj + a_w * dtj
        R[:n] = Rj @ E[pos]
        t[:n] = t[:n] + dt[pos]
    # each interval's stamps (ascending) and, after them, its end (for the mismatch with the next node)
    by_k = np.argsort(k_of, kind="stable")
    first = np.searchsorted(k_of[by_k], ks, side="left")
    n_q = np.searchsorted(k_of[by_k], ks, side="right") - first
    tm = np.repeat(np.arange(len(ks)), n_q + 1)  # (T,) the target's interval
    local = np.arange(len(tm)) - (np.cumsum(n_q + 1) - (n_q + 1))[tm]
    is_end = local == n_q[tm]
    rows = by_k[np.minimum(first[tm] + local, len(by_k) - 1)][~is_end]  # the stamps' indices into q
    tt = kf[ks[tm] + 1]
    tt[~is_end] = q[rows]
    # each from the start of the piece it falls in: the first piece ending at or after it (within 1e-12 s), else
    # the last one, which extrapolates; i.e. the count of the interval's pieces ending before it, by one sort
    thr = t_s + dt + 1e-12
    srt = np.lexsort((np.r_[np.ones(len(thr)), np.zeros(len(tt))], np.r_[thr, tt], np.r_[seg, tm]))
    is_piece = srt < len(thr)
    ahead: np.ndarray = np.cumsum(is_piece) - is_piece  # pieces ahead of each entry in that order
    tgt = srt[~is_piece] - len(thr)  # the targets in that order
    n_before = np.empty(len(tt), dtype=np.int64)
    n_before[tgt] = ahead[~is_piece] - off[tm[tgt]]  # less the earlier intervals' pieces
    j = np.minimum(n_before, counts[tm] - 1)
    tp = off[tm] + j
    last = j == counts[tm] - 1
    h = np.where(last, tt - t_s[tp], np.minimum(tt - t_s[tp], dt[tp]))
    preds = np.tile(np.eye(4), (len(tt), 1, 1))
    preds[:, :3, :3] = R_s[tp] @ _so3_exp(w_b[tp] * h[:, None])
    preds[:, :3, 3] = p_s[tp] + v_s[tp] * h[:, None] + 0.5 * a_s[tp] * h[:, None] * h[:, None]
    # the dead reckoning's mismatch with the next node, spread linearly in time
    mismatch = invert_T(preds[is_end]) @ X[ks + 1]
    corr = np.stack([gtsam.Pose3.Logmap(gtsam.Pose3(M)) for M in mismatch])
    m_of = tm[~is_end]
    frac = (q[rows] - kf[ks[m_of]]) / (kf[ks[m_of] + 1] - kf[ks[m_of]])
    spread = np.stack([gtsam.Pose3.Expmap(f * corr[m]).matrix() for f, m in zip(frac, m_of, strict=True)])
    poses[rows] = preds[~is_end] @ spread @ T_imu_lidar
    return Trajectory(q, poses, "lidar")


def scan_poses(optimised: Trajectory, keyframes: Trajectory, scans: Trajectory) -> Trajectory:
    """Every scan's optimised ``T_map_lidar``: its keyframe's optimised pose plus the odometry's
    scan-to-keyframe motion.

    optimised: the graph's keyframe poses; keyframes: the same keyframes' odometry poses (same
    stamps); scans: the odometry pose of every scan (the keyframes among them). A scan between
    keyframes k and k+1 gets ``P_k @ (O_k^-1 @ O(t)) @ Exp(f * Log(D_k))`` with ``D_k`` the mismatch
    of the odometry's k -> k+1 motion with the optimised one and ``f`` the time fraction, so the
    scan poses meet both keyframes exactly and carry the registered motion in between; scans after
    the last keyframe (its partial last interval) follow the last keyframe rigidly, and scans
    before the first keyframe the first one.
    """
    import gtsam

    kf = np.asarray(optimised.stamps, dtype=np.float64)
    if len(keyframes) != len(kf) or not np.allclose(keyframes.stamps, kf, atol=1e-6):
        raise GraphError(f"scan poses: {len(kf)} optimised keyframes but {len(keyframes)} odometry keyframes "
                         "(or their stamps differ); the graph and the odometry files are from different runs")
    P, O = optimised.poses, keyframes.poses
    t = np.asarray(scans.stamps, dtype=np.float64)
    K = len(kf)
    k_of = np.clip(np.searchsorted(kf, t + 1e-9, side="right") - 1, 0, K - 1)
    P_O = P @ invert_T(O)  # (K, 4, 4) optimised <- odometry map frame, per keyframe
    D = invert_T(P_O[:-1] @ O[1:]) @ P[1:]  # (K - 1, 4, 4)
    logD = np.stack([gtsam.Pose3.Logmap(gtsam.Pose3(M)) for M in D]) if K > 1 else np.zeros((0, 6))
    out = P_O[k_of] @ np.asarray(scans.poses, dtype=np.float64)
    inside = np.flatnonzero((k_of < K - 1) & (t > kf[k_of]))
    if len(inside):
        k = k_of[inside]
        f = np.minimum((t[inside] - kf[k]) / (kf[k + 1] - kf[k]), 1.0)
        out[inside] = out[inside] @ np.stack([gtsam.Pose3.Expmap(fn * logD[kn]).matrix() for fn, kn in zip(f, k, strict=True)])
    return Trajectory(t, out, "lidar")


def cubic_poses_at(nodes: Trajectory, stamps: np.ndarray) -> Trajectory:
    """``T_map_lidar`` at ``stamps`` by cubic interpolation through the four nodes around each.

    In the frame of the node just before a stamp, the rotation vectors and positions of the nodes
    i-1 .. i+2 are interpolated by the cubic through them (Lagrange, any spacing); at the ends the
    four nearest nodes are used, and where their spacing is uneven (a gap: the longest of the three
    intervals over 2.5 times the shortest) slerp between the two around the stamp. Where scans are 0.1 s apart, slerp's constant-rate assumption is
    off by ``alpha * dt^2 / 8`` when the turn rate changes (0.05 deg entering a corner at
    0.7 rad/s^2); the cubic follows the change and is left with the third derivative.
    """
    import gtsam

    q = np.asarray(stamps, dtype=np.float64)
    out = lidar_poses_at(nodes, q)  # also checks the span
    n = len(nodes)
    if n < 4:
        return out
    ts, P = nodes.stamps, nodes.poses
    i_of = np.clip(np.searchsorted(ts, q, side="right") - 1, 0, n - 2)
    poses = out.poses.copy()
    for i in np.unique(i_of):
        sel = np.flatnonzero(i_of == i)
        j0 = int(np.clip(i - 1, 0, n - 4))
        idx = np.arange(j0, j0 + 4)
        gaps = np.diff(ts[idx])
        if gaps.max() > 2.5 * gaps.min():
            continue
        Ri = P[i, :3, :3]
        rv = np.stack([gtsam.Rot3.Logmap(gtsam.Rot3(Ri.T @ P[j, :3, :3])) for j in idx])
        pos = P[idx, :3, 3]
        tj = ts[idx] - ts[i]
        x = q[sel] - ts[i]
        # Lagrange basis of the four nodes at x: (len(sel), 4)
        L = np.ones((len(sel), 4))
        for a in range(4):
            for b in range(4):
                if a != b:
                    L[:, a] *= (x - tj[b]) / (tj[a] - tj[b])
        r = L @ rv
        for m, nn in enumerate(sel):
            poses[nn, :3, :3] = Ri @ gtsam.Rot3.Expmap(r[m]).matrix()
        poses[sel, :3, 3] = L @ pos
    return Trajectory(q, poses, nodes.frame)


AUTO_IMU_GYRO_DENSITY = MEMS_GYRO_DENSITY
"""rad/s/sqrt(Hz) (``agloc.sensors.profiles.MEMS_GYRO_DENSITY``): image poses use the IMU between scans (``scans_imu``) for gyros at most this noisy,
a cubic through the scans (``scans``) otherwise (method ``auto``). Measured on a 600 m city, the
same city with each IMU: tactical (1.7e-4) rotation mean / max 0.0187 / 0.056 deg with the IMU,
0.0193 / 0.103 with the cubic; MEMS (2e-3) 0.036 / 0.107 with the IMU, 0.024 / 0.076 with the cubic
(IMU integration between keyframes, the former method: 0.047 / 0.172). A MEMS gyro's rates denoised
(``processing.graph.image_gyro_denoise``, ``agloc.sensors.gyro_denoise``) take the IMU again: on the five MEMS
calibration drives of ``benchmarks/bench_accuracy.py`` the rotation means with the cubic through the scans
(as built before) and with the IMU through the denoised rates: 0.0408 -> 0.0220, 0.0349 -> 0.0219 (vibrating),
0.0256 -> 0.0235, 0.0195 -> 0.0170, helmet 0.0049 -> 0.0055 deg (the deskewing's rates denoised too; on the
former build's scans, deskewed with the 0.3 s fit, the vibrating drives err 0.0346 and 0.0273 through the
denoised IMU and 0.0399 and 0.0339 through the cubic: both halves count)."""


def image_poses_at(scans: Trajectory, stamps: np.ndarray, *, result: GraphResult | None = None,
                   inputs: GraphInputs | None = None, method: str = "auto") -> Trajectory:
    """``T_map_lidar`` at image ``stamps`` between the optimised scan poses around each.

    method ``auto``: ``scans_imu`` where the IMU's gyro noise density is at most
    :data:`AUTO_IMU_GYRO_DENSITY` or its rates are denoised (``inputs.gyro_error_psd``), else ``scans``; ``scans``: cubic through the four scans around the stamp (:func:`cubic_poses_at`);
    ``scans_linear``: SE(3) interpolation (slerp + linear) between the two scans; ``scans_imu``:
    the sub-scan remainder follows the bias-corrected IMU between the two scan poses
    (:func:`imu_poses_at`'s bridge, node velocities and biases from the keyframes; needs a graph
    result with velocities, else linear). Measured in benchmarks/bench_accuracy.py.
    """
    q = np.asarray(stamps, dtype=np.float64)
    if method == "auto":
        method = "scans_imu" if inputs is not None and _gyro_for_images(inputs) else "scans"
    if method == "scans":
        return cubic_poses_at(scans, q)
    if method not in ("scans_linear", "scans_imu"):
        raise GraphError(f"image poses: unknown method {method!r} (auto, scans, scans_linear, scans_imu)")
    if (method == "scans_linear" or result is None or inputs is None or inputs.imu is None or len(inputs.imu) < 2
            or not np.all(np.isfinite(result.velocities))):
        return lidar_poses_at(scans, q)
    kf = result.trajectory.stamps
    ts = np.clip(scans.stamps, kf[0], kf[-1])
    vel = np.column_stack([np.interp(ts, kf, result.velocities[:, i]) for i in range(3)])
    k_of = np.clip(np.searchsorted(kf, ts, side="right") - 1, 0, len(kf) - 1)
    return _imu_bridge(scans, vel, result.biases[k_of], inputs, q)


def _bridge_variance(gyro_density: float, tau: np.ndarray, span: np.ndarray) -> np.ndarray:
    """(N,) rad^2 per axis: the rotation error of a gyro bridge between two poses ``span`` s apart, ``tau`` s after
    the first: white rate noise of ``gyro_density`` rad/s/sqrt(Hz) integrated from the first pose, its mismatch at
    the second spread linearly in time (a Brownian bridge)."""
    t = np.clip(tau, 0.0, span)
    return gyro_density**2 * t * (span - t) / np.maximum(span, 1e-12)


def _gyro_for_images(inputs: GraphInputs) -> bool:
    """Whether ``auto`` takes the image poses through the IMU between scans: a gyro of at most
    :data:`AUTO_IMU_GYRO_DENSITY`, or a noisier one whose rates were denoised (``gyro_error_psd`` set)."""
    return (inputs.imu_params.gyro_noise_density <= AUTO_IMU_GYRO_DENSITY) or inputs.gyro_error_psd is not None


def _deskew_kernel_ft(w: np.ndarray, sweep_s: float) -> np.ndarray:
    """Fourier transform at angular frequencies ``w`` (> 0) of the deskewing's weight on the rate error about
    mid-sweep, ``K(u) = sign(u) (1/2 - |u| / sweep_s)`` for ``|u| < sweep_s / 2``: a sweep's points at ``u`` get
    the rates' error integrated from mid-sweep, and the registered pose takes minus their mean."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return -1j * (1.0 / w - 2.0 * np.sin(0.5 * w * sweep_s) / (sweep_s * w * w))


def _filtered_bridge_variance(freqs_hz: np.ndarray, psd: np.ndarray, tau: np.ndarray, span: np.ndarray,
                              sweep_s: float | None = None) -> np.ndarray:
    """(N, 3) rad^2 per axis: :func:`_bridge_variance` for rate errors of the one-sided spectrum ``psd`` (F, 3)
    (rad/s)^2/Hz at ``freqs_hz`` (F,) instead of white noise. The bridge's error is the rate error weighed by
    ``1[0, tau] - tau / span 1[0, span]``; its variance is the spectrum times that weight's squared Fourier
    transform, integrated (for a white spectrum ``2 N^2`` the Brownian bridge's ``N^2 tau (span - tau) / span``
    up to the part above the sampling's Nyquist frequency).

    ``sweep_s``: where the two poses are scans deskewed over sweeps that long with the same rates, the image's
    error is the bridge's plus the interpolation of the scans' deskewing errors ``D_s = -int K(s - t_s)
    rate_error(s) ds`` (:func:`_deskew_kernel_ft`): one functional of the rate error, whose weight is the sum.
    Why: on the swaying and vibrating MEMS calibration drives the scans' rotation errors follow ``D_s``
    (correlation 0.65-0.99 per axis against the truth's rates) and ``D`` of the scan before an image correlates
    -0.7 to -0.87 with the bridge after it, whose halves overlap the sweep's; taken as independent, the two made
    the images' rotation model 1.5 times their error (docs/accuracy.md)."""
    f = np.asarray(freqs_hz, dtype=np.float64)
    S = np.asarray(psd, dtype=np.float64)
    T_all = np.maximum(np.asarray(span, dtype=np.float64).reshape(-1), 1e-12)
    t_all = np.clip(np.asarray(tau, dtype=np.float64).reshape(-1), 0.0, T_all)
    w = 2.0 * np.pi * f[None, :]
    K = _deskew_kernel_ft(w, float(sweep_s)) if sweep_s else None
    out = np.empty((len(t_all), 3))
    for a in range(0, len(t_all), 1024):  # (N, F) complex at a time: a city's images would need gigabytes
        t, T = t_all[a:a + 1024, None], T_all[a:a + 1024, None]
        g = t / T
        with np.errstate(invalid="ignore", divide="ignore"):
            h = ((1.0 - np.exp(-1j * w * t)) - g * (1.0 - np.exp(-1j * w * T))) / (1j * w)
            if K is not None:
                h = h - (1.0 - g) * K - g * np.exp(-1j * w * T) * K
        h2 = np.where(w > 0, np.abs(h) ** 2, 0.0)  # the weight integrates to 0, so nothing at 0 Hz
        out[a:a + 1024] = np.trapezoid(h2[:, :, None] * S[None], f, axis=1)
    return out


def _gyro_bridge_covariance(inputs: GraphInputs, tau: np.ndarray, span: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rad^2: the rotation error of the gyro bridge between two poses ``span`` s apart, ``tau`` s after
    the first, for the rates ``inputs`` carries (denoised: their error spectrum; raw: white noise); with
    ``inputs.deskew_sweep_s``, together with the two poses' deskewing errors, which it shares."""
    if inputs.gyro_error_psd is not None:
        freqs, psd = inputs.gyro_error_psd
        v = _filtered_bridge_variance(freqs, psd, tau, span, inputs.deskew_sweep_s)  # per IMU axis
        R_lidar_imu = np.asarray(inputs.T_imu_lidar, dtype=np.float64)[:3, :3].T
        return np.einsum("ij,nj,kj->nik", R_lidar_imu, v, R_lidar_imu)
    return _bridge_variance(inputs.imu_params.gyro_noise_density, tau, span)[:, None, None] * np.eye(3)


def keyframe_rotation_covariance_at(result: GraphResult, capture: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rad^2, LiDAR frame: the keyframes' rotation marginals interpolated linearly in time at
    ``capture`` (N,) s, each element apart (part 1 of :func:`image_rotation_covariance`, and what
    ``agloc.graph.quality`` interpolates the sigmas as); NaN without marginals."""
    q = np.asarray(capture, dtype=np.float64)
    if result.covariance is None:
        return np.full((len(q), 3, 3), np.nan)
    kf = np.asarray(result.trajectory.stamps, dtype=np.float64)
    C = result.covariance[:, :3, :3]
    return np.stack([np.stack([np.interp(q, kf, C[:, a, b]) for b in range(3)], axis=1) for a in range(3)], axis=1)


def image_rotation_covariance(result: GraphResult, inputs: GraphInputs, params: GraphParams,
                              keyframes: Trajectory, scans: Trajectory, capture: np.ndarray,
                              method: str | None = None) -> np.ndarray:
    """(N, 3, 3) rad^2, LiDAR frame, right tangent: the rotation covariance of the image poses at ``capture``
    (:func:`image_poses_at` between the optimised ``scans``, :func:`scan_poses`), three parts.

    1. The graph's marginal of the keyframes around the image, interpolated (what was released before).
    2. The scans' own odometry error: a scan's pose is its keyframe's plus the odometry's scan-to-keyframe
       motion, so it carries that scan's registration error ``w_s`` against the local map, less the keyframes'
       own (``x_s = w_s - (1 - f) w_k - f w_k+1`` at time fraction f, 0 on a keyframe), which no factor of the
       graph sees. ``w`` is white with the covariance the scan-to-map model gives a keyframe's own error,
       ``(1 - odometry_drift_rotation) / 2`` of its edge's rotation covariance (with the odometry's scales and
       variance factor); an image between scans a and b (fraction g) carries ``(1 - g) x_a + g x_b``. Neighbouring
       scans register against the same local map, so their errors share most of it: with correlation
       ``odometry_scan_correlation`` between them, the shared part cancels in those combinations (their
       coefficients sum to zero) and the part is ``1 - odometry_scan_correlation`` of the white model's.
    3. The interpolation between the two scans. Through the IMU (``scans_imu``, ``keyframes_imu``) it is the
       gyro's noise over the bridge (:func:`_bridge_variance`); where the scans were deskewed with the same
       denoised rates (``inputs.deskew_sweep_s``), together with the two scans' deskewing errors, which share
       that noise and cancel part of it (:func:`_filtered_bridge_variance` with ``sweep_s``). Through the scans alone (``scans``,
       ``scans_linear``) it is the motion between scans that the interpolation cannot follow (vibration): the
       drive's own estimate, the mean squared angle between those poses and the gyro bridge's at the images
       less the bridge's share, per axis, one value for the drive (0 without an IMU).

    Why: on the calibration drives of ``benchmarks/bench_accuracy.py`` (docs/accuracy.md) the image rotation
    error beyond the interpolated keyframe error is 4-13 mdeg per axis on the steady and tactical drives
    (parts 2 and 3) and 22-33 mdeg on the vibrating MEMS ones (part 3: the cubic through 10 Hz scans), against
    keyframe sigmas of 12-48 mdeg; a sigma of the keyframes alone put the tactical rows' rotations at RMS
    error / sigma 1.3-1.6. Part 2 as white scan errors put the calibration drives' image rotation sigmas wide
    (at the LiDAR's 1 deg azimuth step 99 % within 2 sigma; 0.77 of their width would have held 95.45 %);
    ``odometry_scan_correlation`` 0.8 puts that part at a fifth.
    """
    q = np.asarray(capture, dtype=np.float64)
    kf = np.asarray(result.trajectory.stamps, dtype=np.float64)
    K = len(kf)
    if result.covariance is None or not np.all(np.isfinite(result.covariance)) or len(q) == 0:
        return np.full((len(q), 3, 3), np.nan)
    out = keyframe_rotation_covariance_at(result, q)
    method = method or params.image_poses
    if method == "auto":
        method = "scans_imu" if _gyro_for_images(inputs) else "scans"
    has_imu = (inputs.imu is not None and len(inputs.imu) >= 2 and np.all(np.isfinite(result.velocities)))
    if method == "keyframes_imu":
        if has_imu:
            j = np.clip(np.searchsorted(kf, q, side="right") - 1, 0, K - 2)
            out += _gyro_bridge_covariance(inputs, q - kf[j], kf[j + 1] - kf[j])
        return out
    # part 2: the scans' own registration error, as the scan-to-map model has it
    vc = 1.0 if result.variance is None else float(result.variance.factors.get("odometry", 1.0))
    S = np.diag(np.sqrt(np.r_[np.full(3, params.odometry_rotation_information_scale),
                              np.full(3, params.odometry_translation_information_scale)]))
    W = np.full((K, 3, 3), np.nan)
    for e in inputs.odometry:
        i = int(e.i)
        if 0 <= i < K and np.isnan(W[i, 0, 0]):
            H = S @ np.asarray(e.information, dtype=np.float64) @ S * params.odometry_information_scale
            W[i] = (np.linalg.inv(0.5 * (H + H.T))[:3, :3] * (1.0 - params.odometry_drift_rotation) / 2.0 * vc
                    * (1.0 - params.odometry_scan_correlation) * params.released_variance_factor_rotation)
    have = np.flatnonzero(np.isfinite(W[:, 0, 0]))
    if len(have) == 0 or not params.use_odometry:
        W[:] = 0.0
    else:  # a keyframe without its own edge (the last) takes the nearest one's
        near = have[np.clip(np.searchsorted(have, np.arange(K)), 0, len(have) - 1)]
        W = W[near]
    ts = np.asarray(scans.stamps, dtype=np.float64)
    if len(ts) >= 2:
        k_scan = np.clip(np.searchsorted(kf, ts + 1e-9, side="right") - 1, 0, K - 1)
        on_kf = np.abs(ts - kf[k_scan]) < 1e-6
        f = np.where(k_scan < K - 1, (ts - kf[k_scan]) / np.maximum(kf[np.minimum(k_scan + 1, K - 1)] - kf[k_scan],
                                                                      1e-12), 0.0)
        f = np.clip(f, 0.0, 1.0)
        j = np.clip(np.searchsorted(ts, q, side="right") - 1, 0, len(ts) - 2)
        g = np.clip((q - ts[j]) / np.maximum(ts[j + 1] - ts[j], 1e-12), 0.0, 1.0)
        for n in range(len(q)):
            coef: dict[tuple[str, int], float] = {}
            for s_idx, wgt in ((int(j[n]), 1.0 - g[n]), (int(j[n]) + 1, g[n])):
                if on_kf[s_idx] or wgt == 0.0:
                    continue
                k = int(k_scan[s_idx])
                terms = [(("s", s_idx), 1.0), (("k", k), -(1.0 - f[s_idx]))]
                if k < K - 1:
                    terms.append((("k", k + 1), -f[s_idx]))
                for key, c in terms:
                    coef[key] = coef.get(key, 0.0) + wgt * c
            kk = int(k_scan[int(j[n])])
            out[n] += sum(c * c for c in coef.values()) * W[kk]
        # part 3: the interpolation between the two scans
        tau, span = q - ts[j], ts[j + 1] - ts[j]
        if method == "scans_imu" and has_imu:
            out += _gyro_bridge_covariance(inputs, tau, span)
        elif method in ("scans", "scans_linear") and has_imu:
            est = image_poses_at(scans, q, method=method)
            imu = image_poses_at(scans, q, result=result, inputs=inputs, method="scans_imu")
            d = _rotation_logs(np.einsum("nji,njk->nik", est.poses[:, :3, :3], imu.poses[:, :3, :3]))
            per_axis = np.mean(d**2, axis=0) - np.mean(np.diagonal(_gyro_bridge_covariance(inputs, tau, span),
                                                                   axis1=1, axis2=2), axis=0)
            out += np.diag(np.clip(per_axis, 0.0, None))[None]
    return out


def _rotation_logs(R: np.ndarray) -> np.ndarray:
    """(N, 3) rad: the rotation vectors of (N, 3, 3) rotations."""
    import gtsam

    return np.stack([gtsam.Rot3.Logmap(gtsam.Rot3(r)) for r in np.asarray(R, dtype=np.float64)]) \
        if len(R) else np.zeros((0, 3))


# --------------------------------------------------------------------------------------------
# Graph construction


def _adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of a rigid transform in GTSAM order [rot, trans]."""
    R = T[:3, :3]
    t = T[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = tx @ R
    return A


def _robust(kernel: str, k: float, base: Any) -> Any:
    import gtsam

    if kernel == "none":
        return base
    m = gtsam.noiseModel.mEstimator
    est = m.Cauchy.Create(k) if kernel == "cauchy" else m.Huber.Create(k)
    return gtsam.noiseModel.Robust.Create(est, base)


def _information_model(info: np.ndarray, what: str) -> Any:
    import gtsam

    info = np.asarray(info, dtype=np.float64)
    if info.shape != (6, 6) or not np.all(np.isfinite(info)):
        raise GraphError(f"{what}: information must be a finite (6, 6) matrix, got shape {info.shape}")
    info = 0.5 * (info + info.T)
    if np.linalg.eigvalsh(info).min() <= 0:
        raise GraphError(f"{what}: information matrix must be positive definite (give degenerate "
                         "directions a small positive weight, not zero)")
    return gtsam.noiseModel.Gaussian.Information(info)


def _check_inputs(inputs: GraphInputs) -> tuple[np.ndarray, np.ndarray]:
    stamps = np.asarray(inputs.stamps, dtype=np.float64)
    T_init = np.asarray(inputs.T_map_lidar_init, dtype=np.float64)
    K = stamps.shape[0]
    if stamps.ndim != 1 or K < 2:
        raise GraphError(f"graph needs at least two keyframe stamps as a (K,) array, got shape {stamps.shape}")
    if np.any(np.diff(stamps) <= 0):
        raise GraphError("keyframe stamps must be strictly increasing")
    if T_init.shape != (K, 4, 4):
        raise GraphError(f"T_map_lidar_init must be (K, 4, 4) with K={K} keyframes, got {T_init.shape}")
    for name, edges in (("odometry", inputs.odometry), ("loops", inputs.loops)):
        for e in edges:
            if not (0 <= int(e.i) < K and 0 <= int(e.j) < K) or int(e.i) == int(e.j):
                raise GraphError(f"{name} edge ({e.i}, {e.j}) must join two different keyframes in [0, {K})")
    for a in inputs.aerial:
        if not 0 <= int(a.keyframe) < K:
            raise GraphError(f"aerial prior on keyframe {a.keyframe} outside [0, {K})")
    return stamps, T_init


def _velocities_init(stamps: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(K, 3) finite-difference velocities of the initial body positions, m/s."""
    return np.column_stack([np.gradient(positions[:, k], stamps) for k in range(3)])


def _imu_preintegration_params(p: ImuSensor, params: GraphParams) -> Any:
    import gtsam

    pp = gtsam.PreintegrationCombinedParams.MakeSharedU(p.gravity_m_s2)
    pp.setAccelerometerCovariance(np.eye(3) * p.accel_noise_density**2)
    pp.setGyroscopeCovariance(np.eye(3) * p.gyro_noise_density**2)
    pp.setIntegrationCovariance(np.eye(3) * params.imu_integration_sigma**2)
    pp.setBiasAccCovariance(np.eye(3) * p.accel_bias_random_walk**2)
    pp.setBiasOmegaCovariance(np.eye(3) * p.gyro_bias_random_walk**2)
    return pp


def _midpoints(x: np.ndarray) -> np.ndarray:
    """(N, 3) the mean of each sample and the next (the last one as is): the measurement held over
    [t_i, t_i+1] in the preintegration and the dead reckoning. Holding sample i alone lags the
    motion by half a sample: in a turn that grows the yaw rate by 1 rad/s^2 it puts 0.057 deg
    between keyframes 0.2 s apart at 100 Hz, which a tactical gyro's factor (0.004 deg) then
    forces onto the poses (measured on a 600 m UrbanLoco-like city: rotation p95 0.09 deg)."""
    out = x.copy()
    if len(x) > 1:
        out[:-1] = 0.5 * (x[:-1] + x[1:])
    return out


def _imu_intervals(imu: ImuData, stamps: np.ndarray, max_gap_s: float,
                   only: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per keyframe interval [t_k, t_k+1]: its pieces as (sample indices (P,) int, dt (P,) s), both empty if
    the IMU has a gap there (or, with ``only``, if k is not among those intervals).

    Piece i covers the stamp of sample i to the next sample's stamp, clipped to the interval (the
    measurement held over it is the mean of the two: :func:`_midpoints`). An interval is dropped where two
    samples inside it lie more than ``max_gap_s`` apart or its pieces cover less than its length less
    ``max_gap_s``.
    """
    ts = np.asarray(imu.stamps, dtype=np.float64)
    n = len(ts)
    K1 = max(len(stamps) - 1, 0)
    none = (np.zeros(0, dtype=np.int64), np.zeros(0))
    out: list[tuple[np.ndarray, np.ndarray]] = [none] * K1
    ks = np.arange(K1) if only is None else np.unique(np.asarray(only, dtype=np.int64))
    ks = ks[(ks >= 0) & (ks < K1)]
    if n == 0 or len(ks) == 0:
        return out
    ta, tb = stamps[ks], stamps[ks + 1]
    covers = ~((ts[0] > ta + max_gap_s) | (ts[-1] < tb - max_gap_s))
    i0 = np.maximum(np.searchsorted(ts, ta, side="right") - 1, 0)
    counts = np.where(covers, np.maximum(np.minimum(np.searchsorted(ts, tb, side="left"), n) - i0, 0), 0)
    seg = np.repeat(np.arange(len(ks)), counts)  # (P,) every candidate piece's interval
    start = np.cumsum(counts) - counts
    i = i0[seg] + np.arange(len(seg)) - start[seg]
    has_next = i + 1 < n
    t_next = ts[np.minimum(i + 1, n - 1)]
    s0 = np.maximum(ts[i], ta[seg])
    s1 = np.where(has_next, np.minimum(t_next, tb[seg]), tb[seg])
    gap = has_next & (t_next - ts[i] > max_gap_s) & (t_next > ta[seg]) & (ts[i] < tb[seg])
    broken = np.bincount(seg[gap], minlength=len(ks)) > 0
    keep = s1 > s0
    dt = s1 - s0
    for m in np.flatnonzero(covers & ~broken & (counts > 0)):
        sl = slice(int(start[m]), int(start[m] + counts[m]))
        use = keep[sl]
        d = dt[sl][use]
        # summed one by one, as the preintegration adds them up
        if sum(d.tolist()) > (tb[m] - ta[m]) - max_gap_s:
            out[int(ks[m])] = (i[sl][use], d)
    return out


def _add_scan_to_map_odometry(graph: Any, values: Any, edges: Sequence[RelativePose], T_init_body: np.ndarray,
                              T_imu_lidar: np.ndarray, to_body_info: Any, drift: tuple[float, float],
                              counts: dict[str, int], touched: np.ndarray) -> None:
    """Odometry edges as scan-to-map registrations: a chain of odometry poses ``Y_k`` beside the states.

    The odometry registers every scan to its local map, so a keyframe's error is mostly its own
    registration error ``w_k`` (white), and an edge's error is ``w_j - w_i`` plus the map's slow
    drift: consecutive edges are anti-correlated, and n edges chained err about as much as one, not
    sqrt(n) times more (measured on the 600 m synthetic cities against the truth: rotation error of
    the odometry over 1, 10 and 50 keyframes 0.030, 0.026, 0.028 deg; translation 7.0, 8.3, 14.5 mm).
    Independent increments (``BetweenFactor(X_i, X_j)``, ``odometry_noise: increments``) overstate
    the drift between aerial priors by that sqrt(n): with a MEMS gyro the marginals came out twice
    the errors, and the solution under-weighted the odometry over tens of metres.

    Here ``Y_k = X_k Exp(w_k)`` is the pose the odometry believes. ``Y_i -> Y_j`` carries the measured
    motion with the drift share ``f`` of the edge's covariance ``C`` (``S_f C S_f``, ``S_f`` the
    diagonal of ``sqrt(f)``, ``f = drift`` = (rotation, translation)); ``X_k -> Y_k`` (identity)
    carries ``w_k`` with ``S_w C S_w``, ``S_w = sqrt((1 - f) / 2)``, ``C`` the covariance of the edge
    ending at k (the first keyframe: the edge leaving it). One edge thus keeps its covariance, and n
    chained edges have about ``(1 - f) + n f`` times it. Loops, aerial priors, GNSS and the IMU act
    on ``X`` as before.
    """
    import gtsam
    from gtsam.symbol_shorthand import X

    f6 = np.clip(np.r_[np.full(3, drift[0]), np.full(3, drift[1])], 1e-6, 1.0 - 1e-6)
    S_d = np.diag(np.sqrt(f6))
    S_w = np.diag(np.sqrt((1.0 - f6) / 2.0))
    own: dict[int, np.ndarray] = {}
    for e in edges:
        own.setdefault(int(e.j), np.asarray(e.information, dtype=np.float64))
    for e in edges:
        own.setdefault(int(e.i), np.asarray(e.information, dtype=np.float64))
    T_lidar_imu = invert_T(T_imu_lidar)

    def covariance_of(info: np.ndarray, what: str) -> np.ndarray:
        _information_model(info, what)  # checks shape, finiteness, positive definiteness
        return np.linalg.inv(0.5 * (info + info.T))

    for e in edges:
        i, j = int(e.i), int(e.j)
        T_b = T_imu_lidar @ np.asarray(e.T_i_j, dtype=np.float64) @ T_lidar_imu
        C = covariance_of(np.asarray(e.information, dtype=np.float64), f"odometry edge ({i}, {j})")
        model = _information_model(to_body_info(np.linalg.inv(S_d @ C @ S_d)), f"odometry edge ({i}, {j})")
        graph.add(gtsam.BetweenFactorPose3(_odometry_key(i), _odometry_key(j), gtsam.Pose3(T_b), model))
        counts["odometry"] += 1
        touched[i] = touched[j] = True
    for k, info in sorted(own.items()):
        values.insert(_odometry_key(k), gtsam.Pose3(T_init_body[k]))
        C = covariance_of(info, f"odometry keyframe {k}")
        model = _information_model(to_body_info(np.linalg.inv(S_w @ C @ S_w)), f"odometry keyframe {k}")
        graph.add(gtsam.BetweenFactorPose3(X(k), _odometry_key(k), gtsam.Pose3(), model))


def aerial_shared_sigmas(params: GraphParams) -> np.ndarray:
    """(6,) the 1-sigma of the shared ALS registration error, GTSAM order [rot (rad), trans (m)] on the map's
    axes at the anchor: roll, pitch, yaw, east, north, up."""
    rp, yaw = np.radians(params.aerial_shared_sigma_tilt_deg), np.radians(params.aerial_shared_sigma_yaw_deg)
    h, v = params.aerial_shared_sigma_horizontal_m, params.aerial_shared_sigma_height_m
    return np.array([rp, rp, yaw, h, h, v], dtype=np.float64)


def shared_chain_precisions(rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit-variance AR(1) chain as node priors and neighbour differences: ((S,) node precisions, (S-1,)
    difference precisions) for neighbour correlations ``rho`` (S-1,) in [0, 1).

    Why: ``z_{i+1} = rho_i z_i + e_i`` has the quadratic form ``z_1^2 + sum (z_{i+1} - rho_i z_i)^2 /
    (1 - rho_i^2)``, and ``(b - rho a)^2 = rho (b - a)^2 + (1 - rho) b^2 - rho (1 - rho) a^2``: the same form
    from a prior on each node and a between factor on each neighbour pair (gtsam's own factors), every
    precision positive. Scaled by 1 / sigma^2 per axis.
    """
    r = np.clip(np.asarray(rho, dtype=np.float64), 0.0, 0.999)
    S = len(r) + 1
    node = np.zeros(S)
    node[0] += 1.0
    node[1:] += 1.0 / (1.0 + r)  # each pair's (1 - rho) b^2 / (1 - rho^2)
    node[:-1] -= r / (1.0 + r)  # and its - rho (1 - rho) a^2 / (1 - rho^2)
    return node, r / (1.0 - r**2)


def _add_correlated_aerial(graph: Any, values: Any, aerial: Sequence[AerialPrior], T_lidar_imu: np.ndarray,
                           to_body_info: Any, params: GraphParams, counts: dict[str, int],
                           touched: np.ndarray) -> None:
    """Aerial priors whose errors are the registration's own (white, its information) plus an error shared
    with the neighbouring submaps (``aerial_noise: correlated``).

    Why: a submap's registration error is not white. The ALS is the same surface for overlapping submaps
    (same flight lines, same sampling of the same walls and roofs), the submaps share half their scans, and
    a building changed since the survey biases every submap that sees it; measured against the truth the
    errors of neighbouring priors correlate 0.25-0.78, and they do not shrink as the registration sees more
    points (the façades completed along outer walls raised the registration's information several times and
    left its errors as they were). Independent priors let the graph average that error away over the priors
    it sees, so the released sigmas shrank where the error did not. Here each prior s on keyframe k is a
    between factor from a shared-error node ``A_s = C_s Z_s`` (``C_s`` the measured body position, identity
    rotation) to ``X_k`` with the registration's information (times ``aerial_own_information_scale``), and the
    ``Z_s`` (the shared error on the map's axes at the anchor) form an AR(1) chain in the priors' order, of
    standard deviations :func:`aerial_shared_sigmas` and neighbour correlation
    ``aerial_shared_correlation ** (gap / median gap)`` (gap in keyframes), built from gtsam's own prior and
    between factors (:func:`shared_chain_precisions`).
    """
    import gtsam
    from gtsam.symbol_shorthand import X

    order = sorted(range(len(aerial)), key=lambda i: int(aerial[i].keyframe))
    kfs = np.array([int(aerial[i].keyframe) for i in order])
    sig = aerial_shared_sigmas(params)
    if np.any(sig <= 0) or not np.all(np.isfinite(sig)):
        raise GraphError(f"aerial_noise correlated needs positive shared sigmas, got {sig.tolist()}")
    gaps = np.diff(kfs).astype(np.float64)
    ref = float(np.median(gaps[gaps > 0])) if np.any(gaps > 0) else 1.0
    rho = params.aerial_shared_correlation ** (np.maximum(gaps, 0.0) / ref)
    node, pair = shared_chain_precisions(rho)
    C: list[np.ndarray] = []
    for n, i in enumerate(order):
        a = aerial[i]
        k = int(a.keyframe)
        T_b = _check_rigid(a.T_map_lidar, f"aerial prior on keyframe {k}") @ T_lidar_imu
        Cs = np.eye(4)
        Cs[:3, 3] = T_b[:3, 3]
        C.append(Cs)
        key = _aerial_key(n)
        values.insert(key, gtsam.Pose3(Cs))
        info = _aerial_information(a.information, params.aerial_own_information_scale, params)
        model = _information_model(to_body_info(info), f"aerial prior on keyframe {k}")
        graph.add(gtsam.BetweenFactorPose3(key, X(k), gtsam.Pose3(invert_T(Cs) @ T_b), model))
        graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(Cs), gtsam.noiseModel.Diagonal.Sigmas(sig / np.sqrt(node[n]))))
        counts["aerial"] += 1
        touched[k] = True
    for n in range(len(order) - 1):
        if pair[n] <= 1e-9:
            continue
        D = invert_T(C[n]) @ C[n + 1]
        graph.add(gtsam.BetweenFactorPose3(_aerial_key(n), _aerial_key(n + 1), gtsam.Pose3(D),
                                           gtsam.noiseModel.Diagonal.Sigmas(sig / np.sqrt(pair[n]))))


def _aerial_information(information: np.ndarray, scale: float, params: GraphParams) -> np.ndarray:
    """(6, 6) an ALS prior's information as the graph uses it, GTSAM order [rot, trans], LiDAR tangent: the
    registration's times ``scale``, its rotation block (and the cross terms, as ``S H S``) times
    ``params.aerial_rotation_information_scale`` besides.

    Why a block of its own: against the truth of the calibration drives a vehicle's priors err in translation as
    their information says but in rotation 4.5 times its variance (0.010-0.028 deg per axis against 0.005-0.010;
    docs/accuracy.md): the GICP Hessian of a submap against the ALS is sure of a tilt that the submap's own
    shape (the odometry bends it by as much) does not keep. At one scale for both, the graph held each keyframe's
    rotation to the priors' and released rotation sigmas 1.3-1.5 times too narrow on the tactical drives.
    """
    S = np.diag(np.sqrt(np.r_[np.full(3, params.aerial_rotation_information_scale), np.ones(3)]))
    return S @ np.asarray(information, dtype=np.float64) @ S * scale


def _aerial_key(n: int) -> int:
    """The gtsam key of the n-th aerial prior's shared-error node (:func:`_add_correlated_aerial`)."""
    import gtsam

    return int(gtsam.symbol("a", n))


def _odometry_key(k: int) -> int:
    """The gtsam key of keyframe k's odometry pose ``Y_k`` (:func:`_add_scan_to_map_odometry`)."""
    import gtsam

    return int(gtsam.symbol("y", k))


def _build(inputs: GraphInputs, params: GraphParams) -> tuple[Any, Any, dict[str, int], dict[str, Any]]:
    import gtsam
    from gtsam.symbol_shorthand import B, V, X

    stamps, T_init = _check_inputs(inputs)
    K = len(stamps)
    T_imu_lidar = _check_rigid(inputs.T_imu_lidar, "T_imu_lidar")
    T_lidar_imu = invert_T(T_imu_lidar)
    # information in the LiDAR tangent -> body tangent: xi_b = Ad(T_imu_lidar) xi_l
    A_inv = _adjoint(T_lidar_imu)
    lever = np.asarray(inputs.lever_arm_imu, dtype=np.float64).reshape(3)

    def to_body_info(info: np.ndarray) -> np.ndarray:
        return A_inv.T @ np.asarray(info, dtype=np.float64) @ A_inv

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    counts = {"imu": 0, "gnss": 0, "odometry": 0, "loop": 0, "aerial": 0, "prior": 0}
    touched = np.zeros(K, dtype=bool)
    groups: list[str] = []  # the variance-component group of every factor, in the graph's order

    def tag(group: str) -> None:
        groups.extend([group] * (graph.size() - len(groups)))

    T_init_body = T_init @ T_lidar_imu
    for k in range(K):
        values.insert(X(k), gtsam.Pose3(T_init_body[k]))

    use_imu = params.use_imu and inputs.imu is not None and len(inputs.imu) > 1
    if use_imu:
        assert inputs.imu is not None
        imu = inputs.imu
        vel0 = _velocities_init(stamps, T_init_body[:, :3, 3])
        for k in range(K):
            values.insert(V(k), vel0[k])
            values.insert(B(k), gtsam.imuBias.ConstantBias())
        bias_sigmas = np.r_[np.full(3, params.bias_prior_acc_sigma), np.full(3, params.bias_prior_gyro_sigma)]
        graph.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(),
                                                gtsam.noiseModel.Diagonal.Sigmas(bias_sigmas)))
        counts["prior"] += 1
        tag("prior")
        pp = _imu_preintegration_params(inputs.imu_params, params)
        acc_mid = _midpoints(np.asarray(imu.acc, dtype=np.float64))
        gyro_mid = _midpoints(np.asarray(imu.gyro, dtype=np.float64))
        intervals = _imu_intervals(imu, stamps, inputs.imu_params.max_gap_s)
        weak_v = gtsam.noiseModel.Isotropic.Sigma(3, 30.0)
        for k, pieces in enumerate(intervals):
            if not len(pieces[0]):
                # an IMU outage: keep the bias chain and the velocities determined
                dt = stamps[k + 1] - stamps[k]
                rw = np.r_[np.full(3, inputs.imu_params.accel_bias_random_walk),
                           np.full(3, inputs.imu_params.gyro_bias_random_walk)] * np.sqrt(dt)
                graph.add(gtsam.BetweenFactorConstantBias(B(k), B(k + 1), gtsam.imuBias.ConstantBias(),
                                                          gtsam.noiseModel.Diagonal.Sigmas(np.maximum(rw, 1e-9))))
                for kk in (k, k + 1):
                    graph.add(gtsam.PriorFactorVector(V(kk), vel0[kk], weak_v))
                counts["prior"] += 2
                tag("prior")
                continue
            pim = gtsam.PreintegratedCombinedMeasurements(pp, gtsam.imuBias.ConstantBias())
            for i, dt in zip(pieces[0].tolist(), pieces[1].tolist(), strict=True):
                pim.integrateMeasurement(acc_mid[i], gyro_mid[i], dt)
            graph.add(gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim))
            counts["imu"] += 1
            tag("imu")
            touched[k] = touched[k + 1] = True

    # the odometry's information comes from the GICP Hessian at a fixed scale; the platform sets how
    # sure that scale is (GraphParams.odometry_information_scale, agloc.sensors.profiles.PLATFORM_PROCESSING)
    # and, per block, how far the GICP Hessian's rotation and translation shapes are from the registration's
    # errors (measured on the calibration drives, docs/accuracy.md)
    S_odo = np.diag(np.sqrt(np.r_[np.full(3, params.odometry_rotation_information_scale),
                                  np.full(3, params.odometry_translation_information_scale)]))
    odometry = [RelativePose(e.i, e.j, e.T_i_j, S_odo @ np.asarray(e.information, dtype=np.float64) @ S_odo
                             * params.odometry_information_scale) for e in inputs.odometry]
    if params.use_odometry and params.odometry_noise == "scan_to_map":
        _add_scan_to_map_odometry(graph, values, odometry, T_init_body, T_imu_lidar, to_body_info,
                                  (params.odometry_drift_rotation, params.odometry_drift_translation), counts,
                                  touched)
    elif params.use_odometry:
        for e in odometry:
            i, j = int(e.i), int(e.j)
            T_b = T_imu_lidar @ np.asarray(e.T_i_j, dtype=np.float64) @ T_lidar_imu
            model = _information_model(to_body_info(e.information), f"odometry edge ({i}, {j})")
            graph.add(gtsam.BetweenFactorPose3(X(i), X(j), gtsam.Pose3(T_b), model))
            counts["odometry"] += 1
            touched[i] = touched[j] = True
    tag("odometry")

    if params.use_loops:
        for e in inputs.loops:
            i, j = int(e.i), int(e.j)
            T_b = T_imu_lidar @ np.asarray(e.T_i_j, dtype=np.float64) @ T_lidar_imu
            base = _information_model(to_body_info(e.information), f"loop edge ({i}, {j})")
            model = _robust(params.loop_robust_kernel, params.loop_robust_k, base)
            graph.add(gtsam.BetweenFactorPose3(X(i), X(j), gtsam.Pose3(T_b), model))
            counts["loop"] += 1
    tag("loop")

    if params.use_aerial and params.aerial_noise == "correlated" and inputs.aerial:
        _add_correlated_aerial(graph, values, inputs.aerial, T_lidar_imu, to_body_info, params, counts, touched)
    elif params.use_aerial:
        for a in inputs.aerial:
            k = int(a.keyframe)
            T_b = _check_rigid(a.T_map_lidar, f"aerial prior on keyframe {k}") @ T_lidar_imu
            info = _aerial_information(a.information, params.aerial_information_scale, params)
            model = _information_model(to_body_info(info), f"aerial prior on keyframe {k}")
            graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(T_b), model))
            counts["aerial"] += 1
            touched[k] = True
    tag("aerial")

    if params.use_gnss and inputs.gnss is not None and len(inputs.gnss):
        g = inputs.gnss
        gs = np.asarray(g.stamps, dtype=np.float64)
        gp = np.asarray(g.positions_enu, dtype=np.float64).reshape(-1, 3)
        gc = np.asarray(g.cov, dtype=np.float64).reshape(-1, 3, 3)
        if not (len(gs) == len(gp) == len(gc)):
            raise GraphError(f"GNSS stamps {gs.shape}, positions {gp.shape} and cov {gc.shape} differ in length")
        vel_body = _velocities_init(stamps, T_init_body[:, :3, 3])
        idx = np.clip(np.searchsorted(stamps, gs), 1, K - 1)
        nearest = np.where(np.abs(gs - stamps[idx - 1]) <= np.abs(gs - stamps[idx]), idx - 1, idx)
        for n in range(len(gs)):
            k = int(nearest[n])
            dt = stamps[k] - gs[n]
            if abs(dt) > params.gnss_max_dt_s or not np.all(np.isfinite(gp[n])):
                continue
            # move the fix to the keyframe stamp along the initial velocity, and say so in its noise
            meas = gp[n] + vel_body[k] * dt
            cov = 0.5 * (gc[n] + gc[n].T) + np.eye(3) * (params.gnss_velocity_sigma_m_s * dt) ** 2
            if np.linalg.eigvalsh(cov).min() <= 0:
                raise GraphError(f"GNSS fix {n} at t={gs[n]:.3f}: covariance is not positive definite")
            base = gtsam.noiseModel.Gaussian.Covariance(cov)
            model = _robust(params.gnss_robust_kernel, params.gnss_robust_k, base)
            graph.add(gtsam.GPSFactorArm(X(k), meas, lever, model))
            counts["gnss"] += 1
            touched[k] = True
    tag("gnss")

    if counts["gnss"] == 0 and counts["aerial"] == 0:
        # no absolute information: hold the first pose where the initial trajectory puts it
        graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T_init_body[0]),
                                         gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
        counts["prior"] += 1
        touched[0] = True
    tag("prior")
    if not touched.all():
        missing = np.flatnonzero(~touched)
        raise GraphError(f"{len(missing)} keyframe(s) have no factor (first: {missing[:5].tolist()}); "
                         "enable odometry or IMU, or give those keyframes measurements")
    meta = {"use_imu": use_imu, "T_imu_lidar": T_imu_lidar, "K": K, "stamps": stamps, "groups": groups}
    return graph, values, counts, meta


RADIAL_SHARE = 0.9545
"""The share of a 1-D Gaussian within 2 sigma: a released sigma is half the radius that holds this share
of the 3-D error, so "within 2 sigma" means the same for a pose as for a scalar."""


def radial_sigma(cov: np.ndarray) -> np.ndarray:
    """(N,) half the radius that holds :data:`RADIAL_SHARE` of a zero-mean Gaussian 3-D error, from
    its (N, 3, 3) covariances.

    The squared norm of the error is a weighted sum of chi-square variables (weights the
    covariance's eigenvalues); its quantile is taken from the Welch-Satterthwaite match
    ``c * chi2(nu)`` with the same mean and variance (exact for isotropic and for one-dimensional
    errors). Why not ``sqrt(trace)`` (the RMS of the error norm): for an isotropic error that
    radius doubled holds 99.3 % of it, for a one-dimensional one 95.4 %, so the same honest
    covariance read as "99 % within 2 sigma" on one pose and "95 %" on the next; sigmas from
    this are 0.82 to 1 times ``sqrt(trace)``.

    The quantile is ``2 * gammaincinv(nu / 2, p)``, what ``scipy.stats.chi2.ppf(p, nu)`` computes, without
    importing ``scipy.stats`` (1.1 s of the graph stage, nothing else in a build imports it).
    """
    from scipy.special import gammaincinv

    C = np.asarray(cov, dtype=np.float64)
    out = np.full(C.shape[0], np.nan)
    ok = np.all(np.isfinite(C), axis=(1, 2))
    if not ok.any():
        return out
    lam = np.clip(np.linalg.eigvalsh(0.5 * (C[ok] + np.swapaxes(C[ok], 1, 2))), 0.0, None)
    s1, s2 = lam.sum(axis=1), (lam**2).sum(axis=1)
    pos = s1 > 0
    r = np.zeros(len(lam))
    c, nu = s2[pos] / s1[pos], s1[pos] ** 2 / s2[pos]
    r[pos] = 0.5 * np.sqrt(c * (2.0 * gammaincinv(nu / 2.0, RADIAL_SHARE)))
    out[ok] = r
    return out


def group_redundancy(graph: Any, solution: Any, groups: Sequence[str],
                     only: Sequence[str] | None = None) -> tuple[dict[str, float], dict[str, float], dict[str, int]]:
    """Per factor group: ``v'Pv`` (the sum of its whitened squared residuals at ``solution``), its redundancy
    ``r`` and its residual rows, from the graph linearised at the solution.

    graph: gtsam NonlinearFactorGraph; groups: (graph.size(),) the group of every factor; only: the groups to
    compute (default all). With ``A_f`` a factor's whitened Jacobian (robust factors: the kernel's weight
    at the solution baked in, as in the solver's last step) and ``Sigma_f`` the joint posterior covariance of
    its variables, the factor's redundancy is ``m_f - trace(A_f Sigma_f A_f')``: its diagonal share of
    ``I - A (A'A)^-1 A'``, the redundancy matrix. Summed over a group it is the exact ``r_g`` of Förstner's
    estimator ``sigma_g^2 = v_g' P_g v_g / r_g`` (unbiased when the other groups' weights are right), not an
    approximation: the joint marginals of each factor's keys cost about as much as the solve itself.
    """
    import gtsam

    want = set(groups if only is None else only)
    lin = graph.linearize(solution)
    try:
        marginals = gtsam.Marginals(lin, solution)  # the same linearisation, not a second one
    except RuntimeError as exc:
        raise GraphError(f"variance components: the joint covariances could not be computed ({exc}); "
                         "set processing.graph.variance_components: off for this sequence") from None
    omega: dict[str, float] = {}
    red: dict[str, float] = {}
    rows: dict[str, int] = {}
    for i, g in enumerate(groups):
        if g not in want:
            continue
        f = lin.at(i)
        if f is None:
            continue
        A, b = f.jacobian()
        keys = list(f.keys())
        S = _joint_covariance(marginals, keys)
        omega[g] = omega.get(g, 0.0) + float(b @ b)
        red[g] = red.get(g, 0.0) + float(A.shape[0] - np.sum((A @ S) * A))
        rows[g] = rows.get(g, 0) + int(A.shape[0])
    return omega, red, rows


def _joint_covariance(marginals: Any, keys: list[int]) -> np.ndarray:
    """(D, D) joint marginal covariance of ``keys``, blocks in the order of ``keys`` (a factor's Jacobian columns).

    The matrix is read whole (GTSAM 4.3 holds its blocks in the order asked for) rather than block by block with
    ``at`` (36 calls for an IMU factor's six keys): the same numbers, 0.06 s instead of 0.13 s for the 2892
    factors of a 1 km city. Where the diagonal blocks say the order is another (a GTSAM that sorts the keys),
    it is read block by block after all.
    """
    import gtsam

    jm = marginals.jointMarginalCovariance(gtsam.KeyVector(keys))
    F = np.asarray(jm.fullMatrix())
    at = 0
    for k in keys:
        D = np.asarray(jm.at(k, k))
        n = D.shape[0]
        if not np.array_equal(F[at:at + n, at:at + n], D):
            return np.block([[jm.at(ki, kj) for kj in keys] for ki in keys])
        at += n
    return F


def _scaled_graph(graph: Any, groups: Sequence[str], factors: dict[str, float]) -> Any:
    """The graph with every factor of group g carrying its noise covariance times ``factors[g]`` (a robust
    factor's base noise; its kernel width stays in sigmas)."""
    import gtsam

    out = gtsam.NonlinearFactorGraph()
    for i, g in enumerate(groups):
        f = graph.at(i)
        s = float(factors.get(g, 1.0))
        if s == 1.0:
            out.add(f)
            continue
        old: Any = f.noiseModel()
        if isinstance(old, gtsam.noiseModel.Robust):
            base: Any = old.noise()
            new: Any = gtsam.noiseModel.Robust.Create(old.robust(),
                                                      gtsam.noiseModel.Gaussian.Covariance(base.covariance() * s))
        else:
            new = gtsam.noiseModel.Gaussian.Covariance(old.covariance() * s)
        out.add(f.cloneWithNewNoiseModel(new))
    return out


def _estimated_groups(params: GraphParams) -> tuple[str, ...]:
    """The groups whose factor is estimated: the IMU, odometry and aerial groups, and loops and GNSS when
    they are not under a robust kernel (a kernel's down-weighted residuals are not chi-square: the
    Cauchy at 1 sigma leaves an honest 3-D fix about 0.6 of its rows, so such a group would read as too
    pessimistic; its kernel already answers its misfit)."""
    out = ["imu", "odometry", "aerial"]
    if params.loop_robust_kernel == "none":
        out.append("loop")
    if params.gnss_robust_kernel == "none":
        out.append("gnss")
    return tuple(out)


VARIANCE_TOLERANCE = 0.02
"""Variance components stop when every applied factor agrees with its own estimate to this share (the
estimate's statistical scatter, sqrt(2 / r), is 5-10 % for a group of a few hundred rows)."""

_ANDERSON_MEMORY = 3
"""Past passes the variance-component iteration extrapolates from (Anderson acceleration)."""

_MAX_STEP = 3.0
"""A pass changes no variance factor by more than this ratio: where a group's residuals vanish (the vehicles'
ALS priors under ``scale``: 0.003-0.02 of the model) the fixed point runs off to 0 and the extrapolation
with it (10^4 / 10^-4 factors, then an indeterminate system), so the steps are damped."""

VARIANCE_FACTOR_RANGE = (1e-2, 1e2)
"""Bounds of any variance factor (10 times the model's sigma at most, a tenth at least)."""


def _variance_component_solve(graph: Any, solution: Any, groups: Sequence[str],
                              params: GraphParams) -> tuple[Any, Any, VarianceComponents, int]:
    """Förstner's iterated variance component estimation on a solved graph: (the graph with each group's
    covariances scaled by its factor, its solution, the components, LM iterations spent).

    Why: the noise model of each factor group was chosen on the calibration drives; a drive whose odometry
    or registration fits worse than that (body sway and vibration bend its sweeps) shows it in its own
    residuals, and its released covariances should say so. The factors ``s_g`` are the fixed point of
    ``s_g = s_g v_g'P_g v_g / r_g`` (each group's residuals as large as its redundancy says, under the
    factors applied): each pass re-solves with the current factors and estimates again, until every factor
    agrees with its estimate (:data:`VARIANCE_TOLERANCE`) or after ``variance_component_iterations``
    passes. The plain iteration crawls where two groups explain the same residuals (a 3-times noisy
    odometry between priors on every other keyframe: 7.9 / 2.0 after 50 passes where the answer is 9 / 1),
    so the passes are Anderson-accelerated on the log factors (a least-squares extrapolation from the last
    :data:`_ANDERSON_MEMORY` passes; 5-8 passes there). ``inflate`` holds every factor at 1 or above (a group
    may only be less sure than its model), ``scale`` lets it fall below.
    """
    import gtsam

    estimable = _estimated_groups(params)
    present = [g for g in estimable if g in set(groups)]
    inflate = params.variance_components == "inflate"
    factors = {g: 1.0 for g in VARIANCE_GROUPS}
    estimates = {g: float("nan") for g in VARIANCE_GROUPS}
    current_graph, current = graph, solution
    lm_iterations, passes, converged = 0, 0, False
    omega: dict[str, float] = {}
    red: dict[str, float] = {}
    rows: dict[str, int] = {}
    x = np.zeros(len(present))  # log of the applied factors
    xs: list[np.ndarray] = []
    fs: list[np.ndarray] = []
    while True:
        try:
            omega, red, rows = group_redundancy(current_graph, current, groups, only=present)
        except GraphError as exc:
            # the joint covariances need Cholesky; where only QR survives (_bayes_tree) the factors stay as they are
            log.warning("graph: variance components stopped after %d re-solves: %s", passes, exc)
            converged = False
            break
        f = np.zeros(len(present))  # log(estimate / applied factor)
        for n, g in enumerate(present):
            if red.get(g, 0.0) >= MIN_GROUP_REDUNDANCY and omega.get(g, 0.0) > 0:
                estimates[g] = factors[g] * omega[g] / red[g]
                f[n] = np.log(omega[g] / red[g])
        if inflate:
            f = np.where((x <= 0.0) & (f < 0.0), 0.0, f)  # held at the model: no pull below it
        converged = bool(np.all(np.abs(f) < np.log1p(VARIANCE_TOLERANCE)))
        if converged or passes >= params.variance_component_iterations:
            break
        xs, fs = (xs + [x.copy()])[-(_ANDERSON_MEMORY + 1):], (fs + [f])[-(_ANDERSON_MEMORY + 1):]
        step = f.copy()
        if len(xs) > 1:
            dF = np.diff(np.stack(fs), axis=0).T  # (groups, memory)
            dG = np.diff(np.stack(xs) + np.stack(fs), axis=0).T
            gamma = np.linalg.lstsq(dF, f, rcond=None)[0]
            step = step - dG @ gamma
        lo, hi = np.log(VARIANCE_FACTOR_RANGE)
        x = np.clip(x + np.clip(step, -np.log(_MAX_STEP), np.log(_MAX_STEP)), 0.0 if inflate else lo, hi)
        factors = {**factors, **{g: float(np.exp(x[n])) for n, g in enumerate(present)}}
        current_graph = _scaled_graph(graph, groups, factors)
        optimizer = gtsam.LevenbergMarquardtOptimizer(current_graph, current, _lm_params(params))
        try:
            current = optimizer.optimize()
        except RuntimeError as exc:
            raise GraphError(f"pose graph could not be solved with the variance factors {factors}: {exc}") from None
        lm_iterations += int(optimizer.iterations())
        passes += 1
    log.info("graph: variance factors %s (estimates %s, %d re-solves%s)",
             {g: round(factors[g], 3) for g in present}, {g: round(estimates[g], 3) for g in present}, passes,
             "" if converged else ", not converged")
    vc = VarianceComponents(factors=factors, estimates=estimates, weighted_residual=omega, redundancy=red,
                            rows=rows, iterations=passes, converged=converged)
    return current_graph, current, vc, lm_iterations


def _lm_params(params: GraphParams) -> Any:
    import gtsam

    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(params.max_iterations)
    lm.setRelativeErrorTol(params.relative_error_tol)
    lm.setAbsoluteErrorTol(1e-9)
    lm.setLinearSolverType(params.linear_solver.upper())
    lm.setOrderingType(params.ordering.upper())
    return lm


def _bayes_tree(graph: Any, result: Any, params: GraphParams) -> Any:
    """Bayes tree of the graph linearised at the solution, for marginal covariances.

    Cholesky first (fast). IMU bias chains are stiff (information ~1e10) while a GNSS outage
    leaves drift directions weak (~1e-6), a condition number past 1e16 where Cholesky without LM's
    damping breaks down; QR works on the square root and survives that, so it is the fallback.
    """
    import gtsam

    lin = graph.linearize(result)
    if params.ordering == "metis":
        ordering = gtsam.Ordering.MetisGaussianFactorGraph(lin)
    else:
        ordering = gtsam.Ordering.ColamdGaussianFactorGraph(lin)
    try:
        return lin.eliminateMultifrontal(ordering)  # the default elimination: Cholesky
    except RuntimeError:
        log.info("graph: Cholesky marginals ill-conditioned, using QR")
    try:
        return lin.eliminateMultifrontal(ordering, gtsam.EliminateQR)
    except RuntimeError as exc:
        raise GraphError(f"marginal covariances could not be computed: {exc}") from None


def optimize(inputs: GraphInputs, params: GraphParams) -> GraphResult:
    """Build the graph, solve it with Levenberg-Marquardt, and keep per-keyframe marginal sigmas."""
    return _solve(inputs, params)[0]


def _solve(inputs: GraphInputs, params: GraphParams) -> tuple[GraphResult, Any, Any, dict[str, Any]]:
    """:func:`optimize`'s result with the factor graph (with variance components: each group's noise scaled by its
    factor, the graph of the released covariances), its solution (gtsam Values) and the build's meta, for
    callers that linearise the solved graph again (:func:`posterior_error_draws`)."""
    import gtsam
    from gtsam.symbol_shorthand import B, V, X

    t0 = time.perf_counter()
    graph, values, counts, meta = _build(inputs, params)
    t1 = time.perf_counter()
    initial_error = float(graph.error(values))
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, _lm_params(params))
    try:
        result = optimizer.optimize()
    except RuntimeError as exc:
        raise GraphError(f"pose graph could not be solved ({len(inputs.stamps)} keyframes, factors "
                         f"{counts}): {exc}") from None
    iterations = int(optimizer.iterations())
    variance = None
    covariance_graph = graph  # the graph whose linearisation at the solution gives the released covariances
    # without marginals the model's poses are all there is to release: the factors would change nothing
    if params.variance_components != "off" and (params.compute_marginals
                                                 or params.variance_component_poses == "reweighted"):
        covariance_graph, reweighted, variance, more = _variance_component_solve(graph, result, meta["groups"],
                                                                                 params)
        iterations += more
        if params.variance_component_poses == "reweighted":
            graph, result = covariance_graph, reweighted
    t2 = time.perf_counter()
    final_error = float(graph.error(result))
    if not np.isfinite(final_error):
        raise GraphError(f"pose graph solution is not finite (factors {counts})")

    K = meta["K"]
    T_imu_lidar = meta["T_imu_lidar"]
    poses = np.stack([result.atPose3(X(k)).matrix() for k in range(K)]) @ T_imu_lidar
    vel = np.full((K, 3), np.nan)
    bias = np.zeros((K, 6))
    if meta["use_imu"]:
        vel = np.stack([result.atVector(V(k)) for k in range(K)])
        bias = np.stack([result.atConstantBias(B(k)).vector() for k in range(K)])

    sig_p = np.full(K, np.nan)
    sig_r = np.full(K, np.nan)
    cov = np.full((K, 6, 6), np.nan)
    if params.compute_marginals:
        tree = _bayes_tree(covariance_graph, result, params)
        # body tangent -> LiDAR tangent: xi_l = Ad(T_lidar_imu) xi_b
        A = _adjoint(invert_T(T_imu_lidar))
        for k in range(K):
            cov[k] = A @ tree.marginalCovariance(X(k)) @ A.T
        cov *= np.outer(*(2 * [_released_scales(params)]))
        sig_r = np.degrees(radial_sigma(cov[:, :3, :3]))
        sig_p = radial_sigma(cov[:, 3:, 3:])
    t3 = time.perf_counter()
    log.info("graph: %d keyframes, factors %s, error %.3g -> %.3g in %d iterations (%.2f s)",
             K, counts, initial_error, final_error, iterations, t3 - t0)
    return GraphResult(
        trajectory=Trajectory(meta["stamps"], poses, "lidar"),
        sigma_position_m=sig_p,
        sigma_rotation_deg=sig_r,
        covariance=cov,
        velocities=vel,
        biases=bias,
        iterations=iterations,
        initial_error=initial_error,
        final_error=final_error,
        time_s=t3 - t0,
        factor_counts=counts,
        timings={"build_s": t1 - t0, "solve_s": t2 - t1, "marginals_s": t3 - t2},
        variance=variance,
    ), covariance_graph, result, meta


def _released_scales(params: GraphParams) -> np.ndarray:
    """(6,) the released covariance's scale per tangent axis, [rot, trans]: the roots of its variance factors."""
    return np.sqrt(np.r_[np.full(3, params.released_variance_factor_rotation),
                         np.full(3, params.released_variance_factor_position)])


def posterior_error_draws(inputs: GraphInputs, params: GraphParams, n_draws: int, *,
                          seed: int = 0) -> tuple[GraphResult, np.ndarray]:
    """The solved graph and (n_draws, K, 6) whole-sequence errors of its keyframe poses drawn from its own
    posterior: GTSAM order [rot (rad), trans (m)], LiDAR frame, right tangent, as ``GraphResult.covariance``.

    Why: the released sigmas are marginals, but one sequence's errors are one draw of a process
    correlated over tens of metres (the ALS priors hold stretches of the drive, the odometry holds it
    rigid between them), so the share of a sequence's images within 2 sigma scatters widely around
    95.45 % even when the covariance is exactly right. Each draw here is such a sequence under the
    graph's own model (``x = R^-1 z`` with ``R`` the square-root information of the graph linearised at
    the solution, ``z`` standard normal), so the spread of a statistic over the draws is how far a
    single sequence may stray from its expectation with honest sigmas
    (``benchmarks/bench_accuracy.py``'s "honest draws"). The marginals of the draws are
    ``GraphResult.covariance`` (tests/test_graph_sigma.py).
    """
    import gtsam
    from gtsam.symbol_shorthand import X

    if n_draws < 1:
        raise GraphError(f"posterior_error_draws needs at least one draw, got {n_draws}")
    res, graph, solution, meta = _solve(inputs, params)  # one solve: the draws linearise its solution
    lin = graph.linearize(solution)
    try:
        net = lin.eliminateSequential(gtsam.Ordering.ColamdGaussianFactorGraph(lin))
    except RuntimeError:
        net = lin.eliminateSequential(gtsam.Ordering.ColamdGaussianFactorGraph(lin), gtsam.EliminateQR)
    zero = net.optimize()
    keys = solution.keys()  # every variable: states, velocities, biases, odometry poses
    dims = [(int(key), zero.at(key).shape[0]) for key in keys]
    A = _adjoint(invert_T(meta["T_imu_lidar"]))  # body tangent -> LiDAR tangent, as the marginals
    rng = np.random.default_rng(seed)
    K = meta["K"]
    out = np.empty((n_draws, K, 6))
    for n in range(n_draws):
        z = gtsam.VectorValues()
        for key, dim in dims:
            z.insert(key, rng.standard_normal(dim))
        x = net.backSubstitute(z)
        out[n] = np.stack([A @ x.at(X(k)) for k in range(K)])
    return res, out * _released_scales(params)  # the released covariance's draws


def normalised_errors_of_draws(result: GraphResult, draws: np.ndarray, capture: np.ndarray,
                               sigma_position_m: np.ndarray, sigma_rotation_deg: np.ndarray, *,
                               extra_rotation_covariance: np.ndarray | None = None,
                               seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, M) position and (n, M) rotation errors of the images in each whole-drive draw of
    :func:`posterior_error_draws`, over their released sigmas (``|e| / sigma``; 2 is the 95.45 % bound).

    ``draws`` (n, K, 6) are keyframe errors (LiDAR right tangent); they are carried to the images'
    capture times ``capture`` (M,) s as the released sigmas are (agloc.graph.quality: linear in time between
    keyframes); ``sigma_position_m``, ``sigma_rotation_deg`` (M,) are the images' released sigmas.
    ``extra_rotation_covariance`` (M, 3, 3) rad^2, LiDAR frame: what an image's rotation covariance holds
    beyond the interpolated keyframes' (:func:`image_rotation_covariance` less its part 1: the scans' own
    odometry error and the interpolation between scans), drawn independently per image, so that the draws
    carry every part the released rotation sigma does and not the keyframes' alone (without it a drive
    whose image sigmas hold those parts shows honest draws far inside 2 sigma).

    Why: one drive's, or one set's, share within 2 sigma and RMS error / sigma scatter around their
    expectation by as much as the correlated errors allow; these draws are that scatter under the released
    model, the yardstick against which an observed statistic is wide or narrow (``bench_accuracy.py``'s honest
    draws).
    """
    t_kf = result.trajectory.stamps
    q = np.asarray(capture, dtype=np.float64)
    R = result.trajectory.poses[:, :3, :3]

    def at_images(e: np.ndarray) -> np.ndarray:  # (n, K, 3) -> (n, M, 3), linear in time per axis
        return np.stack([np.stack([np.interp(q, t_kf, d[:, i]) for i in range(3)], axis=1) for d in e])

    pos = np.linalg.norm(at_images(np.einsum("kij,nkj->nki", R, draws[:, :, 3:])), axis=2)
    rot_v = at_images(draws[:, :, :3])
    if extra_rotation_covariance is not None:
        C = np.asarray(extra_rotation_covariance, dtype=np.float64)
        if C.shape != (len(q), 3, 3):
            raise GraphError(f"extra rotation covariances: {C.shape} for {len(q)} images; give (M, 3, 3)")
        w, V = np.linalg.eigh(0.5 * (C + np.swapaxes(C, 1, 2)))
        L = V * np.sqrt(np.clip(w, 0.0, None))[:, None, :]  # L L^T = C, also where C is only semi-definite
        z = np.random.default_rng(seed).standard_normal((len(draws), len(q), 3))
        rot_v = rot_v + np.einsum("mij,nmj->nmi", L, z)
    rot = np.degrees(np.linalg.norm(rot_v, axis=2))
    return pos / np.asarray(sigma_position_m)[None], rot / np.asarray(sigma_rotation_deg)[None]


def coverage_of_draws(result: GraphResult, draws: np.ndarray, capture: np.ndarray, sigma_position_m: np.ndarray,
                      sigma_rotation_deg: np.ndarray, *,
                      extra_rotation_covariance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(n,) position and (n,) rotation shares of the images within 2 sigma in each whole-drive draw of
    :func:`posterior_error_draws` (:func:`normalised_errors_of_draws`, whose arguments these are). With
    honest sigmas these shares scatter around 95 % by as much as one sequence's correlated errors allow:
    their spread is the yardstick for one sequence's coverage.
    """
    zp, zr = normalised_errors_of_draws(result, draws, capture, sigma_position_m, sigma_rotation_deg,
                                        extra_rotation_covariance=extra_rotation_covariance)
    return np.mean(zp <= 2.0, axis=1), np.mean(zr <= 2.0, axis=1)


# --------------------------------------------------------------------------------------------
# Ablation

_ABLATION_STEPS: Sequence[tuple[str, dict[str, bool]]] = (
    ("GNSS+IMU", {"use_gnss": True, "use_imu": True, "use_odometry": False, "use_aerial": False,
                  "use_loops": False}),
    ("+odometry", {"use_gnss": True, "use_imu": True, "use_odometry": True, "use_aerial": False,
                   "use_loops": False}),
    ("+aerial", {"use_gnss": True, "use_imu": True, "use_odometry": True, "use_aerial": True,
                 "use_loops": False}),
    ("+loops", {"use_gnss": True, "use_imu": True, "use_odometry": True, "use_aerial": True,
                "use_loops": True}),
)


def ablation(inputs: GraphInputs, params: GraphParams, *, reference: Trajectory | None = None,
             checkpoints: np.ndarray | None = None) -> list[dict[str, Any]]:
    """Solve the same sequence with factors added one kind at a time.

    Rows, in order: ``GNSS+IMU``, ``+odometry``, ``+aerial``, ``+loops``; each holds ``name``,
    ``factor_counts``, ``iterations``, ``final_error``, ``time_s``, ``result`` (the GraphResult) and,
    with a ``reference`` trajectory, the ``agloc.bench.evaluation.evaluate`` metrics under ``metrics``.
    """
    from agloc.bench.evaluation import evaluate

    rows: list[dict[str, Any]] = []
    for name, switches in _ABLATION_STEPS:
        p = params.model_copy(update={**switches, "compute_marginals": False})
        res = optimize(replace(inputs), p)
        row: dict[str, Any] = {"name": name, "factor_counts": res.factor_counts, "iterations": res.iterations,
                               "final_error": res.final_error, "time_s": res.time_s, "result": res}
        if reference is not None:
            row["metrics"] = evaluate(res.trajectory, reference, checkpoints=checkpoints)
        rows.append(row)
    return rows
