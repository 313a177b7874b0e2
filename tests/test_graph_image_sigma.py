"""The image poses' own rotation covariance (``agloc.graph.factor_graph.image_rotation_covariance``): the keyframes'
marginal plus what arises after the graph, the scans' own odometry error and the interpolation between scans.

Each part is checked against the errors it models, drawn and carried through the code that makes the image
poses (``scan_poses``, ``image_poses_at``): the covariance must be the one of those errors, not only grow.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agloc.config import GraphParams, ImuSensor
from agloc.graph.factor_graph import (
    GraphInputs,
    GraphResult,
    RelativePose,
    _rotation_logs,
    image_poses_at,
    image_rotation_covariance,
    scan_poses,
)
from agloc.graph.quality import SequenceSpans, image_quality
from agloc.trajectory import Trajectory


def _so3(w: np.ndarray) -> np.ndarray:
    import gtsam

    return gtsam.Rot3.Expmap(np.asarray(w, dtype=np.float64)).matrix()


def _truth(t: np.ndarray, vibration_rad: float = 0.0, seed: int = 0) -> np.ndarray:
    """(N, 4, 4) a slow turn at 2 m/s, plus (optionally) a rotation of ``vibration_rad`` RMS per axis at 13-17 Hz."""
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    freqs, phases = rng.uniform(13.0, 17.0, (3, 4)), rng.uniform(0, 2 * np.pi, (3, 4))
    for n, s in enumerate(t):
        w = np.array([0.0, 0.0, 0.05 * s])
        if vibration_rad:
            w = w + vibration_rad * np.sqrt(0.5) * np.sin(2 * np.pi * freqs * s + phases).sum(axis=1) / np.sqrt(2)
        T[n, :3, :3] = _so3(w)
        T[n, :3, 3] = [2.0 * s, 0.0, 0.0]
    return T


def _result(kf_t: np.ndarray, poses: np.ndarray, *, velocities: np.ndarray | None = None) -> GraphResult:
    K = len(kf_t)
    return GraphResult(trajectory=Trajectory(kf_t, poses, "lidar"), sigma_position_m=np.zeros(K),
                       sigma_rotation_deg=np.zeros(K), velocities=np.full((K, 3), np.nan) if velocities is None
                       else velocities, biases=np.zeros((K, 6)), iterations=0, initial_error=0.0, final_error=0.0,
                       time_s=0.0, factor_counts={}, covariance=np.zeros((K, 6, 6)))


PARAMS = GraphParams(odometry_rotation_information_scale=1.0, odometry_translation_information_scale=1.0,
                     odometry_information_scale=1.0, odometry_drift_rotation=0.2, image_poses="scans_linear",
                     odometry_scan_correlation=0.0, released_variance_factor_rotation=1.0)
# (the released covariance's variance factor at 1: these tests check the model it scales)


@pytest.mark.parametrize("rho", [0.0, 0.6])
def test_the_scans_own_odometry_error_is_carried_to_the_images(rho: float) -> None:
    """Scans every 0.1 s, a keyframe every third; each scan's odometry pose errs by its registration error (the
    covariance the scan-to-map model gives a keyframe's own error, (1 - f) / 2 of its edge's), of which the share
    ``rho`` is common to all the scans (the local map's, which they all register against) and the rest each
    scan's own. With exact keyframe poses from the graph, the images' rotation errors through scan_poses and
    image_poses_at have exactly the covariance the function gives with ``odometry_scan_correlation = rho``
    (the common part cancels); on a keyframe scan it is zero."""
    params = PARAMS.model_copy(update={"odometry_scan_correlation": rho})
    scan_t = np.arange(0.0, 3.05, 0.1)
    kf_idx = np.arange(0, len(scan_t), 3)
    kf_t = scan_t[kf_idx]
    truth_s = _truth(scan_t)
    sr = np.radians([0.02, 0.01, 0.005])  # the edge's rotation sigmas
    info = np.diag(np.r_[sr**-2, np.full(3, 1e4)])
    edges = [RelativePose(k, k + 1, np.eye(4), info) for k in range(len(kf_t) - 1)]
    inputs = GraphInputs(stamps=kf_t, T_map_lidar_init=truth_s[kf_idx], odometry=edges, loops=[], aerial=[], gnss=None,
                         imu=None, imu_params=ImuSensor(topic="/imu"))
    res = _result(kf_t, truth_s[kf_idx])
    capture = np.sort(np.r_[np.arange(0.02, 2.9, 0.07), kf_t[4]])
    on_kf = int(np.flatnonzero(capture == kf_t[4])[0])
    W = (1.0 - PARAMS.odometry_drift_rotation) / 2.0 * sr**2
    rng = np.random.default_rng(11)
    errs = []
    for _ in range(400):
        w = rng.normal(size=(len(scan_t), 3)) * np.sqrt((1.0 - rho) * W) + rng.normal(size=3) * np.sqrt(rho * W)
        odo = truth_s.copy()
        for n in range(len(scan_t)):
            odo[n, :3, :3] = truth_s[n, :3, :3] @ _so3(w[n])
        scans = scan_poses(res.trajectory, Trajectory(kf_t, odo[kf_idx], "lidar"), Trajectory(scan_t, odo, "lidar"))
        img = image_poses_at(scans, capture, method="scans_linear")
        errs.append(_rotation_logs(np.einsum("nji,njk->nik", _truth(capture)[:, :3, :3], img.poses[:, :3, :3])))
    e = np.stack(errs)  # (draws, images, 3)
    scans0 = scan_poses(res.trajectory, Trajectory(kf_t, truth_s[kf_idx], "lidar"), Trajectory(scan_t, truth_s, "lidar"))
    cov = image_rotation_covariance(res, inputs, params, Trajectory(kf_t, truth_s[kf_idx], "lidar"), scans0, capture)
    assert cov.shape == (len(capture), 3, 3)
    emp = np.einsum("dni,dnj->nij", e, e) / len(e)
    np.testing.assert_allclose(np.einsum("nii->ni", emp), np.einsum("nii->ni", cov), rtol=0.25, atol=1e-12)
    assert np.einsum("nii->n", cov)[on_kf] == pytest.approx(0.0, abs=1e-18)  # on a keyframe: its marginal only
    # between keyframes: about one scan's own error
    assert np.einsum("nii->n", cov).mean() > 0.5 * (1.0 - rho) * W.sum()
    if rho > 0:  # the white model would overstate it by 1 / (1 - rho)
        white = image_rotation_covariance(res, inputs, PARAMS, Trajectory(kf_t, truth_s[kf_idx], "lidar"), scans0,
                                          capture)
        np.testing.assert_allclose(cov, (1.0 - rho) * white, rtol=1e-12, atol=1e-20)
        assert np.einsum("nii->n", white).mean() > 2.0 * np.einsum("nii->n", emp).mean()
    # the keyframes' own marginal is carried as before
    assert res.covariance is not None
    res.covariance[:, :3, :3] = np.diag(np.radians([0.01, 0.01, 0.01]) ** 2)
    more = image_rotation_covariance(res, inputs, params, Trajectory(kf_t, truth_s[kf_idx], "lidar"), scans0, capture)
    np.testing.assert_allclose(more - cov, np.broadcast_to(res.covariance[0, :3, :3], cov.shape), atol=1e-15)


def test_the_interpolation_through_the_scans_misses_what_the_gyro_sees() -> None:
    """A body vibrating at 13-17 Hz between scans 0.1 s apart: a cubic through exact scan poses errs at the images
    by the vibration, which the gyro (noise-free here) measures; the function's third part is the images' mean
    squared error of the cubic per axis, and with the IMU between scans it is the gyro's noise over the bridge."""
    from agloc.sensors.data import ImuData

    vib = np.radians(0.02)
    scan_t = np.arange(0.0, 6.05, 0.1)
    kf_idx = np.arange(0, len(scan_t), 3)
    kf_t = scan_t[kf_idx]
    truth_s = _truth(scan_t, vib)
    imu_t = np.arange(-0.01, 6.1, 1 / 400)
    T_imu = _truth(imu_t, vib)
    gyro = np.stack([_rotation_logs((T_imu[n, :3, :3].T @ T_imu[n + 1, :3, :3])[None])[0] * 400
                     for n in range(len(imu_t) - 1)] + [np.zeros(3)])
    g = np.array([0.0, 0.0, 9.80665])
    acc = np.einsum("nji,j->ni", T_imu[:, :3, :3], g)
    imu = ImuData(imu_t, acc, gyro)
    sensor = ImuSensor(topic="/imu", gyro_noise_density=1e-7)
    edges = [RelativePose(k, k + 1, np.eye(4), np.eye(6) * 1e16) for k in range(len(kf_t) - 1)]  # no part 2
    inputs = GraphInputs(stamps=kf_t, T_map_lidar_init=truth_s[kf_idx], odometry=edges, loops=[], aerial=[], gnss=None,
                         imu=imu, imu_params=sensor)
    res = _result(kf_t, truth_s[kf_idx], velocities=np.tile([2.0, 0.0, 0.0], (len(kf_t), 1)))
    scans = Trajectory(scan_t, truth_s, "lidar")
    capture = np.arange(0.13, 5.9, 0.0731)
    e = _rotation_logs(np.einsum("nji,njk->nik", _truth(capture, vib)[:, :3, :3],
                                 image_poses_at(scans, capture, method="scans").poses[:, :3, :3]))
    cov = image_rotation_covariance(res, inputs, PARAMS, Trajectory(kf_t, truth_s[kf_idx], "lidar"), scans, capture,
                                    method="scans")
    want = np.mean(e**2, axis=0)
    assert want.min() > (0.3 * vib) ** 2  # the cubic misses the vibration
    np.testing.assert_allclose(np.einsum("nii->ni", cov).mean(axis=0), want, rtol=0.2)
    # through the IMU: the bridge's own noise only (a Brownian bridge of the gyro's white noise)
    noisy = GraphInputs(**{**inputs.__dict__, "imu_params": ImuSensor(topic="/imu", gyro_noise_density=2e-3)})
    c_imu = image_rotation_covariance(res, noisy, PARAMS, Trajectory(kf_t, truth_s[kf_idx], "lidar"), scans, capture,
                                      method="scans_imu")
    tau = capture - scan_t[np.searchsorted(scan_t, capture) - 1]
    np.testing.assert_allclose(c_imu[:, 0, 0], 2e-3**2 * tau * (0.1 - tau) / 0.1, rtol=1e-6)


def test_image_quality_takes_the_images_own_rotation_sigma() -> None:
    from agloc.errors import GraphError

    kf = np.arange(0.0, 10.0, 1.0)
    cap = np.array([2.5, 5.0])
    scans = np.arange(0.0, 10.0, 0.1)
    args = (cap, cap, kf, np.full(len(kf), 0.01), np.full(len(kf), 0.02), scans, SequenceSpans())
    kw: dict[str, Any] = {"lidar_limit_s": 0.3, "bar_position_m": 0.1, "bar_rotation_deg": 0.15}
    q = image_quality(*args, **kw, image_sigma_rotation_deg=np.array([0.02, 0.09]))
    np.testing.assert_allclose(q.sigma_rotation_deg, [0.02, 0.09])
    assert q.flagged.tolist() == [False, True]  # 2 x 0.09 deg exceeds the 0.15 deg bar
    assert image_quality(*args, **kw).sigma_rotation_deg.tolist() == pytest.approx([0.02, 0.02])
    with pytest.raises(GraphError, match="one per capture time"):
        image_quality(*args, **kw, image_sigma_rotation_deg=np.array([0.02]))
