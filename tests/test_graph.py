"""Pose graph on seeded synthetic scenes: accuracy, robustness, ALS consistency, pose transfer.

``make_scene`` simulates a drive (turns, a revisit of the start), an IMU sampled at its stamps
(the graph's preintegration holds the mean of consecutive samples), biased noisy IMU samples, GNSS with
multipath outliers and an outage, LiDAR odometry, ALS registration priors (one degenerate)
and a loop closure. ``benchmarks/bench_graph.py`` builds its large scenes with it too.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Final

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agloc.config import GraphParams, ImuSensor
from agloc.errors import CalibrationError, GraphError
from agloc.graph.factor_graph import (
    AerialPrior,
    GnssPositions,
    GraphInputs,
    RelativePose,
    ablation,
    camera_trajectory,
    gnss_to_enu,
    image_poses_at,
    imu_poses_at,
    lidar_poses_at,
    optimize,
    scan_poses,
)
from agloc.sensors.data import STATUS_FIX, STATUS_NO_FIX, GnssData, ImuData
from agloc.trajectory import Trajectory, invert_T, make_T

GRAVITY = 9.80665
ODOMETRY_NOISE: Final = "increments"
"""make_scene draws each odometry edge's noise independently (errors that random-walk), so the graph is told
so; a scan-to-map odometry's edges (the build's default model) are in tests/test_graph_sigma.py."""
SCENE_WEIGHTS: Final = {"odometry_rotation_information_scale": 1.0, "odometry_translation_information_scale": 1.0,
                        "aerial_rotation_information_scale": 1.0}
"""make_scene draws the odometry's and ALS priors' errors from the information it hands the graph, so the full
graph takes it as it is (the default scales are fitted to the calibration drives' registrations)."""


def _exp_se3(xi: np.ndarray) -> np.ndarray:
    """Exp of a GTSAM-ordered tangent [rot, trans] (first order in the coupling, fine for noise)."""
    import gtsam

    return gtsam.Pose3.Expmap(np.asarray(xi, dtype=np.float64)).matrix()


@dataclass
class Scene:
    inputs: GraphInputs
    truth: Trajectory  # T_map_lidar at the keyframe stamps
    truth_dense: Trajectory  # T_map_lidar at the IMU stamps
    outlier_stamp: float
    T_imu_lidar: np.ndarray


def make_scene(seed: int = 7, length_m: float = 400.0, speed: float = 8.0, imu_hz: float = 200.0,
               kf_spacing_m: float = 1.0, gnss_sigma: float = 2.0, outlier_rate: float = 0.08,
               aerial_every: int = 50, aerial_sigma_t: float = 0.025, aerial_sigma_r: float = 4e-4,
               odo_sigma_t: float = 0.005, odo_sigma_r: float = 1e-4, with_outage: bool = True,
               bogus_loop: bool = True) -> Scene:
    rng = np.random.default_rng(seed)
    imu_p = ImuSensor(topic="/imu")
    dt = 1.0 / imu_hz
    duration = length_m / speed
    n = int(round(duration * imu_hz)) + 1
    t = np.arange(n) * dt
    # yaw: 90-degree turns every ~90 m (a rectangle-like block that revisits its start), smooth bumps
    turn_every = 90.0 / speed
    yaw_rate = np.zeros(n)
    width = 3.0
    for c in np.arange(turn_every, duration - 2, turn_every):
        bump = np.exp(-0.5 * ((t - c) / (width / 4)) ** 2)
        yaw_rate += bump / (bump.sum() * dt) * (np.pi / 2)
    yaw = np.cumsum(yaw_rate) * dt
    pitch = np.radians(1.0) * np.sin(2 * np.pi * t / 23.0)
    roll = np.radians(0.8) * np.sin(2 * np.pi * t / 17.0)
    v_fwd = speed + 1.0 * np.sin(2 * np.pi * t / 13.0)
    R = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()
    vel = v_fwd[:, None] * R[:, :, 0]
    pos = np.zeros((n, 3))
    pos[1:] = np.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt, axis=0)
    pos += [100.0, -50.0, 10.0]
    # IMU measurements at the sample stamps (the mean of the two intervals around each, as an IMU
    # samples the motion), whose midpoints the preintegration holds over each interval
    g = np.array([0.0, 0.0, -GRAVITY])
    gyro_i = Rotation.from_matrix(np.einsum("nji,njk->nik", R[:-1], R[1:])).as_rotvec() / dt
    acc_i = np.einsum("nji,nj->ni", R[:-1], (vel[1:] - vel[:-1]) / dt - g)
    gyro = np.vstack([gyro_i[:1], 0.5 * (gyro_i[:-1] + gyro_i[1:]), gyro_i[-1:]])
    acc = np.vstack([acc_i[:1], 0.5 * (acc_i[:-1] + acc_i[1:]), acc_i[-1:]])
    b_acc = rng.normal(0, 0.05, 3)
    b_gyro = rng.normal(0, 2e-3, 3)
    walk_a = np.cumsum(rng.normal(0, imu_p.accel_bias_random_walk * np.sqrt(dt), (n, 3)), axis=0)
    walk_g = np.cumsum(rng.normal(0, imu_p.gyro_bias_random_walk * np.sqrt(dt), (n, 3)), axis=0)
    acc_m = acc + b_acc + walk_a + rng.normal(0, imu_p.accel_noise_density / np.sqrt(dt), (n, 3))
    gyro_m = gyro + b_gyro + walk_g + rng.normal(0, imu_p.gyro_noise_density / np.sqrt(dt), (n, 3))
    imu = ImuData(t, acc_m, gyro_m)

    T_map_imu = np.tile(np.eye(4), (n, 1, 1))
    T_map_imu[:, :3, :3] = R
    T_map_imu[:, :3, 3] = pos
    T_imu_lidar = make_T(Rotation.from_euler("xyz", [0.5, -1.0, 2.0], degrees=True).as_matrix(),
                         np.array([0.2, 0.05, 0.35]))
    T_map_lidar = T_map_imu @ T_imu_lidar
    truth_dense = Trajectory(t, T_map_lidar)

    # keyframes every kf_spacing_m of travel
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
    kf_idx = np.unique(np.searchsorted(dist, np.arange(0.0, dist[-1] - 0.5, kf_spacing_m)))
    stamps = t[kf_idx]
    T_true = T_map_lidar[kf_idx]
    K = len(kf_idx)

    info_odo = np.diag(np.r_[np.full(3, odo_sigma_r**-2), np.full(3, odo_sigma_t**-2)])
    odometry = []
    for k in range(K - 1):
        T_rel = invert_T(T_true[k]) @ T_true[k + 1]
        noise = np.r_[rng.normal(0, odo_sigma_r, 3), rng.normal(0, odo_sigma_t, 3)]
        odometry.append(RelativePose(k, k + 1, T_rel @ _exp_se3(noise), info_odo))
    # initial guess: odometry dead reckoning from a wrong start (GNSS-level), as a front end gives it
    T0 = T_true[0] @ _exp_se3(np.r_[0.0, 0.0, np.radians(0.5), 1.0, -0.8, 0.3])
    T_init = [T0]
    for e in odometry:
        T_init.append(T_init[-1] @ e.T_i_j)
    T_init_arr = np.stack(T_init)

    # aerial priors on submap anchors; the one at index 2 is degenerate along its forward axis
    aerial = []
    for m, k in enumerate(range(aerial_every // 2, K, aerial_every)):
        sig = np.r_[np.full(3, aerial_sigma_r), np.full(3, aerial_sigma_t)]
        noise = np.asarray(rng.normal(0, sig, 6))
        if m == 2:
            sig = sig.copy()
            sig[3] = 10.0
            noise[3] = 3.0  # a 3 m error the registration could not see
        aerial.append(AerialPrior(int(k), T_true[k] @ _exp_se3(noise), np.diag(sig**-2.0)))

    # loop: the drive passes its start again
    loops = []
    later = np.flatnonzero(stamps > stamps[0] + 30.0)
    dd = np.linalg.norm(T_true[later, :3, 3][:, None, :] - T_true[:20, :3, 3][None], axis=2)
    a, b = np.unravel_index(np.argmin(dd), dd.shape) if dd.size else (0, 0)
    if dd.size and dd[a, b] < 3.0:
        i, j = int(b), int(later[a])
        noise = np.r_[rng.normal(0, odo_sigma_r, 3), rng.normal(0, odo_sigma_t, 3)]
        loops.append(RelativePose(i, j, invert_T(T_true[i]) @ T_true[j] @ _exp_se3(noise), info_odo))
    if bogus_loop:
        i, j = 5, K - 40
        loops.append(RelativePose(i, j, invert_T(T_true[i]) @ T_true[j] @ make_T(np.eye(3), np.array([4.0, 1.0, 0.0])),
                                  info_odo))

    # GNSS at 2 Hz, off the keyframe stamps, with multipath outliers, one 30 m outlier and an outage
    lever = np.array([-0.3, 0.1, 1.2])
    gs = np.arange(0.37, duration - 0.5, 0.5)
    gi = np.round(gs / dt).astype(int)
    ant = pos[gi] + np.einsum("nij,j->ni", R[gi], lever)
    sig_g = np.array([gnss_sigma, gnss_sigma, 1.5 * gnss_sigma])
    # urban GNSS error is correlated in time (multipath, satellite geometry): AR(1), tau = 15 s
    phi = np.exp(-0.5 / 15.0)
    slow = np.zeros((len(gs), 3))
    slow[0] = rng.normal(0, sig_g)
    for m in range(1, len(gs)):
        slow[m] = phi * slow[m - 1] + rng.normal(0, sig_g * np.sqrt(1 - phi**2))
    meas = ant + slow + rng.normal(0, 0.3 * sig_g, (len(gs), 3))
    bad = rng.random(len(gs)) < outlier_rate
    meas[bad] += rng.normal(0, 10.0, (int(bad.sum()), 3)) * [1, 1, 0.5]
    o = len(gs) // 3
    meas[o] = ant[o] + [30.0, 0.0, 0.0]
    keep = np.ones(len(gs), dtype=bool)
    if with_outage:
        keep &= ~((gs > 0.55 * duration) & (gs < 0.55 * duration + 10.0))
    cov = np.tile(np.diag(sig_g**2), (len(gs), 1, 1))
    gnss = GnssPositions(gs[keep], meas[keep], cov[keep])

    inputs = GraphInputs(stamps=stamps, T_map_lidar_init=T_init_arr, odometry=odometry, loops=loops,
                         aerial=aerial, gnss=gnss, imu=imu, imu_params=imu_p, T_imu_lidar=T_imu_lidar,
                         lever_arm_imu=lever)
    return Scene(inputs, Trajectory(stamps, T_true), truth_dense, float(gs[o]), T_imu_lidar)


def _errors(est: Trajectory, ref: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(est.positions - ref.positions, axis=1)
    R_err = np.einsum("nji,njk->nik", ref.poses[:, :3, :3], est.poses[:, :3, :3])
    ang = np.degrees(np.linalg.norm(Rotation.from_matrix(R_err).as_rotvec(), axis=1))
    return d, ang


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene()


@pytest.fixture(scope="module")
def full(scene: Scene):  # noqa: ANN201 - GraphResult
    return optimize(scene.inputs, GraphParams(odometry_noise=ODOMETRY_NOISE, **SCENE_WEIGHTS))


def test_full_graph_reaches_centimetre_accuracy(scene: Scene, full) -> None:  # noqa: ANN001
    d, ang = _errors(full.trajectory, scene.truth)
    init_d, _ = _errors(Trajectory(scene.inputs.stamps, scene.inputs.T_map_lidar_init), scene.truth)
    assert init_d.mean() > 0.5
    assert d.mean() <= 0.05 and d.max() <= 0.15, (d.mean(), d.max())
    assert ang.mean() <= 0.05 and ang.max() <= 0.2, (ang.mean(), ang.max())
    assert full.final_error < full.initial_error
    c = full.factor_counts
    assert c["imu"] == len(scene.inputs.stamps) - 1 and c["odometry"] == len(scene.inputs.odometry)
    assert c["aerial"] == len(scene.inputs.aerial) and c["loop"] == 2 and c["gnss"] > 50


def test_marginals_and_states_are_sensible(scene: Scene, full) -> None:  # noqa: ANN001
    sp, sr = full.sigma_position_m, full.sigma_rotation_deg
    assert np.all(np.isfinite(sp)) and np.all(sp > 0) and np.all(np.isfinite(sr)) and np.all(sr > 0)
    assert np.median(sp) < 0.1
    # without the ALS priors only GNSS fixes the position: the marginals must say so
    no_als = optimize(scene.inputs, GraphParams(use_aerial=False, odometry_noise=ODOMETRY_NOISE))
    assert np.median(no_als.sigma_position_m) > 3 * np.median(sp)
    # the error stays within a few sigma of what the marginals claim
    d, _ = _errors(full.trajectory, scene.truth)
    assert np.mean(d / sp) < 3.0
    # velocities match the truth's finite differences (IMU frame origin)
    T_map_imu = full.trajectory.poses @ invert_T(scene.T_imu_lidar)
    v_true = np.gradient(scene.truth.transformed(invert_T(scene.T_imu_lidar), "imu").positions,
                         scene.truth.stamps, axis=0)
    assert np.median(np.linalg.norm(full.velocities - v_true, axis=1)) < 0.1
    assert np.isfinite(T_map_imu).all()


def test_gnss_imu_only_is_metres_off_and_ablation_orders_rows(scene: Scene) -> None:
    rows = ablation(scene.inputs, GraphParams(odometry_noise=ODOMETRY_NOISE), reference=scene.truth)
    assert [r["name"] for r in rows] == ["GNSS+IMU", "+odometry", "+aerial", "+loops"]
    means = [r["metrics"]["position_error_m"]["mean"] for r in rows]
    assert means[0] > 0.3, means
    assert means[2] < 0.05 and means[3] < 0.05, means
    assert means[0] > 10 * means[3]
    assert rows[0]["factor_counts"]["odometry"] == 0 and rows[1]["factor_counts"]["aerial"] == 0
    assert rows[2]["factor_counts"]["loop"] == 0 and rows[3]["factor_counts"]["loop"] == 2


def test_robust_kernel_ignores_a_30m_multipath_fix() -> None:
    s = make_scene(seed=3, length_m=150.0, outlier_rate=0.0, with_outage=False, bogus_loop=False)
    base = GraphParams(use_aerial=False, use_loops=False, use_odometry=False, compute_marginals=False,
                       odometry_noise=ODOMETRY_NOISE)
    g = s.inputs.gnss
    assert g is not None
    clean_idx = np.flatnonzero(np.abs(g.stamps - s.outlier_stamp) > 1e-6)
    clean = replace(s.inputs, gnss=GnssPositions(g.stamps[clean_idx], g.positions_enu[clean_idx],
                                                 g.cov[clean_idx]))
    ref = optimize(clean, base)
    robust = optimize(s.inputs, base)
    plain = optimize(s.inputs, base.model_copy(update={"gnss_robust_kernel": "none"}))
    pull_robust = np.linalg.norm(robust.trajectory.positions - ref.trajectory.positions, axis=1).max()
    pull_plain = np.linalg.norm(plain.trajectory.positions - ref.trajectory.positions, axis=1).max()
    assert pull_plain > 1.0, pull_plain
    assert pull_robust < 0.25 * pull_plain and pull_robust < 0.3, (pull_robust, pull_plain)


def test_poses_follow_shifted_als(scene: Scene) -> None:
    T_off = make_T(Rotation.from_euler("z", 0.05, degrees=True).as_matrix(), np.array([1.2, -0.7, 0.4]))
    shifted = [AerialPrior(a.keyframe, T_off @ a.T_map_lidar, a.information) for a in scene.inputs.aerial]
    res = optimize(replace(scene.inputs, aerial=shifted),
                   GraphParams(compute_marginals=False, odometry_noise=ODOMETRY_NOISE))
    moved = Trajectory(scene.truth.stamps, T_off @ scene.truth.poses)
    d, ang = _errors(res.trajectory, moved)
    assert d.mean() <= 0.05, d.mean()
    assert ang.mean() <= 0.05


def test_camera_transfer_projects_als_points_consistently(scene: Scene, full) -> None:  # noqa: ANN001
    # camera looks along the LiDAR's forward x: cam x = -lidar y, cam y = -lidar z, cam z = lidar x
    R_cl = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    T_cam_lidar = make_T(R_cl, np.array([0.1, -0.2, 0.05]))
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    traj = full.trajectory
    img_stamps = np.linspace(traj.stamps[3], traj.stamps[-3], 57)
    cams = camera_trajectory(traj, img_stamps, T_cam_lidar)
    lid = lidar_poses_at(traj, img_stamps)
    assert cams.frame == "camera"
    for n in (0, 20, 56):
        # an ALS point 15 m in front of the LiDAR
        p_als = (lid.poses[n] @ np.r_[15.0, 1.0, 0.5, 1.0])[:3]
        uv_paper = K @ (T_cam_lidar @ invert_T(lid.poses[n]) @ np.r_[p_als, 1.0])[:3]
        uv_cam = K @ (invert_T(cams.poses[n]) @ np.r_[p_als, 1.0])[:3]
        assert uv_paper[2] > 0
        np.testing.assert_allclose(uv_cam[:2] / uv_cam[2], uv_paper[:2] / uv_paper[2], atol=1e-6)
    # at keyframe stamps the transfer returns the keyframe pose itself
    at_kf = lidar_poses_at(traj, traj.stamps[5:8])
    np.testing.assert_allclose(at_kf.poses, traj.poses[5:8], atol=1e-9)
    # between keyframes the interpolated image poses stay close to the dense truth
    truth_img = scene.truth_dense.interpolate(img_stamps)
    d, _ = _errors(lid, truth_img)
    assert d.mean() < 0.06
    with pytest.raises(CalibrationError, match="T_cam_lidar"):
        camera_trajectory(traj, img_stamps, np.diag([1.0, 1.0, 2.0, 1.0]))


def test_gnss_to_enu_skips_no_fix_and_round_trips() -> None:
    from agloc.geo import EnuFrame

    frame = EnuFrame(22.3, 114.17, 5.0)
    pts = np.array([[10.0, 20.0, 1.0], [-5.0, 3.0, 2.0], [100.0, -40.0, 0.0]])
    geo = frame.enu_to_geodetic(pts)
    data = GnssData(np.array([1.0, 2.0, 3.0]), geo[:, 0], geo[:, 1], geo[:, 2], np.tile(np.eye(3), (3, 1, 1)),
                    np.array([STATUS_FIX, STATUS_NO_FIX, STATUS_FIX], dtype=np.int8))
    out = gnss_to_enu(data, frame)
    np.testing.assert_allclose(out.stamps, [1.0, 3.0])
    np.testing.assert_allclose(out.positions_enu, pts[[0, 2]], atol=1e-4)
    assert out.cov.shape == (2, 3, 3)
    np.testing.assert_allclose(out.cov, np.tile(np.eye(3), (2, 1, 1)))
    data.cov_enu = np.zeros((3, 3, 3))
    np.testing.assert_allclose(gnss_to_enu(data, frame, default_sigma_m=2.0).cov, np.tile(4 * np.eye(3), (2, 1, 1)))


def test_bad_inputs_raise_graph_errors(scene: Scene) -> None:
    p = GraphParams(compute_marginals=False, odometry_noise=ODOMETRY_NOISE)
    with pytest.raises(GraphError, match="T_map_lidar_init"):
        optimize(replace(scene.inputs, T_map_lidar_init=scene.inputs.T_map_lidar_init[:-1]), p)
    with pytest.raises(GraphError, match="no factor"):
        optimize(scene.inputs, p.model_copy(update={"use_imu": False, "use_odometry": False,
                                                    "use_aerial": False}))
    bad = [RelativePose(0, 1, np.eye(4), np.zeros((6, 6)))]
    with pytest.raises(GraphError, match="positive definite"):
        optimize(replace(scene.inputs, odometry=bad), p)
    with pytest.raises(GraphError, match="outside"):
        optimize(replace(scene.inputs, aerial=[AerialPrior(10**6, np.eye(4), np.eye(6))]), p)


def test_accepts_odometry_module_edges(scene: Scene) -> None:
    from agloc.frontend.odometry import RelativePose as OdometryEdge

    edges = [OdometryEdge(e.i, e.j, e.T_i_j, e.information) for e in scene.inputs.odometry]
    p = GraphParams(compute_marginals=False, odometry_noise=ODOMETRY_NOISE)
    a = optimize(replace(scene.inputs, odometry=edges), p)
    b = optimize(scene.inputs, p)
    np.testing.assert_allclose(a.trajectory.poses, b.trajectory.poses, atol=1e-9)


def test_imu_transfer_beats_se3_interpolation_between_keyframes(scene: Scene, full) -> None:  # noqa: ANN001
    traj = full.trajectory
    img = np.arange(traj.stamps[0], traj.stamps[-1], 1 / 15.0)
    truth = scene.truth_dense.interpolate(img)
    by_imu = imu_poses_at(full, scene.inputs, img)
    by_se3 = lidar_poses_at(traj, img)
    d_imu, r_imu = _errors(by_imu, truth)
    d_se3, r_se3 = _errors(by_se3, truth)
    assert r_imu.max() < 0.6 * r_se3.max(), (r_imu.max(), r_se3.max())
    assert r_imu.max() <= 0.1 and d_imu.mean() <= 0.05 and d_imu.max() <= 0.15
    # it meets the keyframes exactly, and composes with the camera transfer
    at_kf = imu_poses_at(full, scene.inputs, traj.stamps[10:13])
    np.testing.assert_allclose(at_kf.poses, traj.poses[10:13], atol=1e-9)
    T_cam_lidar = make_T(np.eye(3), np.array([0.0, 0.1, -0.1]))
    cams = camera_trajectory(by_imu, img, T_cam_lidar)
    np.testing.assert_allclose(cams.poses, by_imu.poses @ invert_T(T_cam_lidar), atol=1e-12)


def test_scan_poses_carry_the_registered_motion_between_keyframes(scene: Scene) -> None:
    """Every scan gets its keyframe's optimised pose plus the odometry's scan-to-keyframe motion, with
    the odometry's drift against the next keyframe spread out: the scans meet the keyframes exactly,
    follow the truth in between to the odometry's own noise, and the images between two scans land
    within millimetres."""
    rng = np.random.default_rng(3)
    stamps = np.arange(scene.truth_dense.stamps[0], scene.truth_dense.stamps[-1], 0.1)
    truth = scene.truth_dense.interpolate(stamps)
    kf = stamps[:-3:2]  # keyframes among the scans, every 1.6 m; the last 0.2 s a partial interval
    optimised = Trajectory(kf, truth.poses[:-3:2])
    # odometry: the true scan-to-scan motion with a drift (0.3 % of the distance, 0.01 deg/s of yaw)
    # and a little noise on each step
    steps = invert_T(truth.poses[:-1]) @ truth.poses[1:]
    O = [truth.poses[0] @ _exp_se3(np.r_[0.0, 0.0, 0.01, 0.5, -0.3, 0.1])]  # the odometry's own frame
    for S in steps:
        xi = np.r_[rng.normal(0, 2e-5, 3), rng.normal(0, 3e-4, 3)]
        xi[2] += np.radians(0.01) * 0.1
        xi[3:] += 0.003 * S[:3, 3]
        O.append(O[-1] @ S @ _exp_se3(xi))
    odom = Trajectory(stamps, np.stack(O))
    odom_kf = Trajectory(kf, odom.poses[np.searchsorted(stamps, kf)])
    out = scan_poses(optimised, odom_kf, odom)
    at_kf = np.searchsorted(stamps, kf)
    np.testing.assert_allclose(out.poses[at_kf], optimised.poses, atol=1e-9)
    d, r = _errors(out, truth)
    tail = stamps > kf[-1]
    assert d[~tail].max() < 3e-3 and r.max() < 0.01, (d[~tail].max(), r.max())
    assert tail.any() and d[tail].max() < 1e-2  # after the last keyframe: the odometry (1.6 m) from the last one
    # images between the scans: the cubic through four scans follows the turns, where slerp between
    # two (0.1 s apart) cuts the corners
    img = np.arange(kf[0] + 0.013, stamps[-1], 1 / 15.0)
    ref = scene.truth_dense.interpolate(img)
    d_c, r_c = _errors(image_poses_at(out, img), ref)
    d_l, r_l = _errors(image_poses_at(out, img, method="scans_linear"), ref)
    assert d_c.max() < 1e-2 and r_c.max() < 0.01, (d_c.max(), r_c.max())
    assert r_c.max() < 0.5 * r_l.max(), (r_c.max(), r_l.max())
    np.testing.assert_allclose(image_poses_at(out, stamps[5:9]).poses, out.poses[5:9], atol=1e-9)
    with pytest.raises(GraphError, match="different runs"):
        scan_poses(optimised, Trajectory(kf[:-1], odom_kf.poses[:-1]), odom)
