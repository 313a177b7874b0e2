"""LiDAR odometry: deskewing, gyro integration, scan-to-map accuracy, information matrices, real scans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from _scene_frontend import (
    Drive,
    SpinningLidar,
    Street,
    make_street,
    offset_trajectory,
    scans,
    simulate_imu,
    simulate_scan,
)
from scipy.spatial.transform import Rotation

from agloc.config import OdometryParams
from agloc.errors import AglocError, RegistrationError
from agloc.frontend.odometry import (
    OdometryResult,
    RelativePose,
    constant_velocity,
    deskew,
    imu_motion,
    load_keyframe_cloud,
    run_odometry,
)
from agloc.sensors.data import LidarScan
from agloc.trajectory import Trajectory, invert_T, transform_points

LIDAR = SpinningLidar(columns=512)
RATE = 10.0


def _T_imu_lidar() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [180.0, 0.0, 90.0], degrees=True).as_matrix()
    T[:3, 3] = [0.1, 0.2, -0.3]
    return T


def _rel_error(res: OdometryResult, drive: Drive) -> tuple[float, float, float]:
    """Translation error (m), rotation error (deg) and travel (m) of first-to-last keyframe motion."""
    truth = drive.trajectory(res.keyframes.stamps)
    T_e = invert_T(res.keyframes.poses[0]) @ res.keyframes.poses[-1]
    T_t = invert_T(truth.poses[0]) @ truth.poses[-1]
    E = invert_T(T_t) @ T_e
    return (float(np.linalg.norm(E[:3, 3])), float(np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude())),
            float(truth.distances()[-1]))


@pytest.fixture(scope="module")
def street() -> Street:
    return make_street(seed=3, grade=0.06, grade_start_m=25.0)


@pytest.fixture(scope="module")
def drive(street: Street) -> Drive:
    return Drive(street, speed_m_s=10.0)


@pytest.fixture(scope="module")
def odom_imu(street: Street, drive: Drive, tmp_path_factory: pytest.TempPathFactory) -> OdometryResult:
    """52 sweeps (about 52 m) with the IMU, started from an initial guess 5 m and 3 deg off."""
    n = 52
    T_il = _T_imu_lidar()
    truth_init = drive.trajectory(np.arange(-1.0, n / RATE + 1.0, 0.1))
    initial = offset_trajectory(truth_init, 3.0, 4.0, 3.0)
    imu = simulate_imu(drive, -1.0, n / RATE + 1.0, T_il, gyro_noise=1e-3, seed=1)
    params = OdometryParams(keyframe_distance_m=2.0)
    kdir = tmp_path_factory.mktemp("keyframes")
    return run_odometry(scans(street, drive, n, LIDAR, seed=4), imu=imu, T_imu_lidar=T_il, initial=initial,
                        params=params, keyframe_dir=kdir)


# --------------------------------------------------------------------------------------------
# deskewing


def test_deskew_with_exact_motion_recovers_static_geometry(street: Street, drive: Drive) -> None:
    scan, _ = simulate_scan(street, drive, 0.3, LIDAR, np.random.default_rng(0))
    T_w_start = drive.poses(np.array([scan.stamp]))[0]

    def exact(t: np.ndarray) -> np.ndarray:
        return invert_T(T_w_start) @ drive.poses(scan.stamp + t)

    out = deskew(scan, exact)
    # truth: each point at its own time, moved into the start frame point by point
    T_s_t = invert_T(T_w_start) @ drive.poses(scan.stamp + scan.time_offset)
    truth = np.einsum("nij,nj->ni", T_s_t[:, :3, :3], scan.points_lidar.astype(np.float64)) + T_s_t[:, :3, 3]
    raw_err = np.linalg.norm(scan.points_lidar - truth, axis=1)
    assert raw_err.max() > 0.5  # the sweep really is distorted (1 m of travel)
    assert np.abs(out - truth).max() < 2e-3  # 10 us time grouping at 10 m/s


def test_deskew_twist_matches_motion_model_and_keeps_zero_time_points() -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform(-20, 20, size=(500, 3)).astype(np.float32)
    t = rng.uniform(0, 0.1, size=500)
    t[:50] = 0.0
    scan = LidarScan(0.0, pts, t)
    twist = np.array([0.01, -0.02, 0.3, 8.0, 0.2, 0.05])
    a = deskew(scan, twist)
    b = deskew(scan, constant_velocity(twist))
    np.testing.assert_allclose(a, b)
    np.testing.assert_allclose(a[:50], pts[:50].astype(np.float64), atol=1e-6)
    # points in firing order (the usual case, grouped by time without a sort) deskew the same
    order = np.argsort(t, kind="stable")
    np.testing.assert_array_equal(deskew(LidarScan(0.0, pts[order], t[order]), twist), a[order])
    # a point fired at t moves by about v t forward
    moved = a[50:] - pts[50:]
    assert np.allclose(np.median(moved[:, 0] / t[50:]), 8.0, atol=1.0)


def test_deskew_rejects_mismatched_times() -> None:
    scan = LidarScan(1.0, np.zeros((10, 3), np.float32), np.zeros(9))
    with pytest.raises(AglocError, match="10 points but 9 time offsets"):
        deskew(scan, np.zeros(6))


def test_imu_motion_rotation_matches_truth_with_extrinsic(drive: Drive) -> None:
    T_il = _T_imu_lidar()
    imu = simulate_imu(drive, 0.0, 2.0, T_il, rate_hz=400.0)
    t0 = 0.7
    model = imu_motion(imu, T_il, t0, 0.1, np.zeros(3))
    assert model is not None
    ts = np.linspace(0.0, 0.1, 11)
    R_est = model(ts)[:, :3, :3]
    T_true = invert_T(drive.poses(np.array([t0]))[0]) @ drive.poses(t0 + ts)
    err = Rotation.from_matrix(np.einsum("nji,njk->nik", R_est, T_true[:, :3, :3])).magnitude()
    assert np.degrees(err).max() < 5e-3
    assert imu_motion(imu, T_il, 1.95, 0.1, np.zeros(3)) is None  # leaves the IMU's span


def test_gyro_rotation_between_samples_is_the_slerp_of_its_grid(drive: Drive) -> None:
    """Between two IMU samples the rate is constant: the rotation there is the Slerp between the
    integrated rotations at the two samples (what the odometry evaluated before, at 0.7 ms a sweep)."""
    from scipy.spatial.transform import Slerp

    from agloc.frontend.odometry import _gyro_rotation

    T_il = _T_imu_lidar()
    imu = simulate_imu(drive, 0.0, 2.0, T_il, rate_hz=400.0, gyro_noise=1e-2, seed=3)
    rot = _gyro_rotation(imu, invert_T(T_il)[:3, :3], 0.7013, 0.8013, fit_window_s=0.3)
    assert rot is not None and len(rot.grid) > 30
    ref = Slerp(rot.grid, Rotation.from_matrix(rot.R))
    ts = np.random.default_rng(0).uniform(-0.01, rot.span + 0.01, 500)  # outside: clipped to the ends
    np.testing.assert_allclose(rot(ts), ref(np.clip(ts, 0.0, rot.span)).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rot(np.array([rot.span]))[0], rot.end(), atol=1e-15)


def test_raw_gyro_follows_vibration_that_the_fit_smooths_away() -> None:
    """A sweep on a body vibrating at 15 Hz (0.02 deg): the raw rates (window 0) give its rotation to within
    interpolation, a quadratic over 0.3 s misses most of the vibration: the sweep stays bent by it."""
    from agloc.frontend.odometry import _gyro_rotation
    from agloc.sensors.data import ImuData

    f, amp = 15.0, np.radians(0.02)  # roll angle amp * sin(2 pi f t)
    t = np.arange(0.0, 2.0, 1 / 400.0)
    gyro = np.zeros((len(t), 3))
    gyro[:, 0] = amp * 2 * np.pi * f * np.cos(2 * np.pi * f * t)
    imu = ImuData(stamps=t, acc=np.zeros((len(t), 3)), gyro=gyro)
    ts = np.linspace(0.0, 0.1, 21)
    t0 = 0.7013
    true_roll = amp * (np.sin(2 * np.pi * f * (t0 + ts)) - np.sin(2 * np.pi * f * t0))
    errs = {}
    for w in (0.0, 0.3):
        rot = _gyro_rotation(imu, np.eye(3), t0, t0 + 0.1, fit_window_s=w)
        assert rot is not None
        roll = Rotation.from_matrix(rot(ts)).as_rotvec()[:, 0]
        errs[w] = np.degrees(np.abs(roll - true_roll).max())
    assert errs[0.0] < 0.002 < 0.02 < errs[0.3]


def test_the_imu_grade_sets_the_gyro_denoising_unless_the_city_does() -> None:
    """A MEMS gyro (noisier than agloc.sensors.profiles.MEMS_GYRO_DENSITY) gets its rates denoised for the deskewing
    and the image poses, a tactical one the raw rates (agloc.sensors.profiles.IMU_GRADE_PROCESSING); a value in
    the city file wins."""
    import yaml

    from agloc.config import GraphParams, city_from_dict
    from agloc.sensors.profiles import IMU_GRADE_PROCESSING, MEMS_GYRO_DENSITY

    doc = yaml.safe_load((Path(__file__).resolve().parents[1] / "cities" / "sanfrancisco.yaml").read_text())
    imu = doc.setdefault("sensors", {}).setdefault("imu", {})
    imu["gyro_noise_density"] = 0.5 * MEMS_GYRO_DENSITY
    cfg = city_from_dict(doc)
    assert cfg.processing.odometry.gyro_denoise is False is OdometryParams().gyro_denoise
    assert cfg.processing.graph.image_gyro_denoise is False is GraphParams().image_gyro_denoise
    assert cfg.processing.odometry.gyro_fit_window_s == 0.0
    imu["gyro_noise_density"] = 4 * MEMS_GYRO_DENSITY
    assert IMU_GRADE_PROCESSING["mems"]["odometry"]["gyro_denoise"] is True
    cfg = city_from_dict(doc)
    assert cfg.processing.odometry.gyro_denoise and cfg.processing.graph.image_gyro_denoise
    assert cfg.processing.odometry.gyro_fit_window_s == 0.0  # the denoised rates, not a fit, deskew the sweeps
    assert cfg.processing.odometry.voxel_size_m == OdometryParams().voxel_size_m  # the rest of the section kept
    doc.setdefault("processing", {}).setdefault("odometry", {})["gyro_denoise"] = False
    assert city_from_dict(doc).processing.odometry.gyro_denoise is False


# --------------------------------------------------------------------------------------------
# run_odometry


def test_odometry_drift_below_one_percent_from_offset_initial_guess(odom_imu: OdometryResult, drive: Drive) -> None:
    t_err, r_err, dist = _rel_error(odom_imu, drive)
    assert dist > 45.0
    assert t_err / dist < 0.01
    assert r_err < 0.3
    assert odom_imu.stats["not_converged"] == 0 and odom_imu.stats["large_corrections"] == 0


def test_odometry_first_pose_comes_from_initial_and_frame_is_map(odom_imu: OdometryResult, drive: Drive) -> None:
    initial = offset_trajectory(drive.trajectory(np.arange(-1.0, 6.3, 0.1)), 3.0, 4.0, 3.0)
    T0 = initial.interpolate(odom_imu.keyframes.stamps[:1]).poses[0]
    np.testing.assert_allclose(odom_imu.keyframes.poses[0], T0, atol=1e-9)
    # the whole trajectory is the truth moved by the initial guess's offset (odometry only fixes relative motion)
    truth = drive.trajectory(odom_imu.keyframes.stamps)
    E = T0 @ invert_T(truth.poses[0])
    moved = transform_points(E, truth.positions)
    assert np.linalg.norm(moved - odom_imu.keyframes.positions, axis=1).max() < 0.3


def test_odometry_keyframes_edges_and_clouds(odom_imu: OdometryResult) -> None:
    kf = odom_imu.keyframes
    steps = np.linalg.norm(np.diff(kf.positions, axis=0), axis=1)
    assert np.all(steps >= 2.0 - 1e-6) and np.all(steps < 3.1)  # 10 m/s sweeps, 2 m keyframes
    assert len(odom_imu.edges) == len(kf) - 1
    for e in odom_imu.edges:
        assert isinstance(e, RelativePose) and e.j == e.i + 1
        np.testing.assert_allclose(kf.poses[e.i] @ e.T_i_j, kf.poses[e.j], atol=1e-9)
        assert e.information.shape == (6, 6)
        np.testing.assert_allclose(e.information, e.information.T)
        assert np.linalg.eigvalsh(e.information).min() > 0
        # the Hessian's shape, scaled so its surest direction has the configured sigma (4 mm or
        # 0.008 deg, whichever comes first)
        lam_t = np.linalg.eigvalsh(e.information[3:, 3:]).max()
        lam_r = np.linalg.eigvalsh(e.information[:3, :3]).max()
        ratios = [lam_t * 0.004**2, lam_r * np.radians(0.008) ** 2]
        assert max(ratios) == pytest.approx(1.0, rel=1e-6) and min(ratios) <= 1.0 + 1e-6
    assert len(odom_imu.keyframe_clouds) == len(kf)
    pts, ground = load_keyframe_cloud(odom_imu.keyframe_clouds[3])
    assert pts.dtype == np.float32 and pts.shape[1] == 3 and ground.shape == (len(pts),)
    assert 0.2 < ground.mean() < 0.8
    with np.load(odom_imu.keyframe_clouds[3]) as z:
        np.testing.assert_allclose(z["T_map_lidar"], kf.poses[3])
        assert float(z["stamp"]) == kf.stamps[3]


def test_keyframe_clouds_are_deskewed_onto_the_scene(odom_imu: OdometryResult, street: Street, drive: Drive) -> None:
    """Keyframe points moved by the true pose at the keyframe stamp land on the scene's surfaces."""
    k = 10
    pts, _ = load_keyframe_cloud(odom_imu.keyframe_clouds[k])
    T_w_l = drive.poses(odom_imu.keyframes.stamps[k:k + 1])[0]
    pw = transform_points(T_w_l, pts.astype(np.float64)).astype(np.float32)
    d = street.scene.compute_distance(o3d.core.Tensor.from_numpy(pw)).numpy()
    # 0.2 m voxel centroids on 1 cm range noise: most within a few cm of a surface
    assert np.median(d) < 0.05


def test_odometry_without_imu_constant_velocity(street: Street, drive: Drive) -> None:
    n = 40
    initial = offset_trajectory(drive.trajectory(np.arange(-1.0, n / RATE + 1.0, 0.1)), -5.0, 0.0, -3.0)
    res = run_odometry(scans(street, drive, n, LIDAR, seed=5), imu=None, T_imu_lidar=np.eye(4), initial=initial,
                       params=OdometryParams(keyframe_distance_m=1.0))
    t_err, r_err, dist = _rel_error(res, drive)
    assert t_err / dist < 0.01 and r_err < 0.5
    assert res.keyframe_clouds == []


def test_redeskew_only_for_motion_the_deskewing_used(odom_imu: OdometryResult, street: Street,
                                                     drive: Drive) -> None:
    """The drive weaves at constant speed: its turn rate changes from sweep to sweep, its speed hardly.
    Without the IMU the twist's rotation deskews each sweep, so a changed turn rate deskews it again;
    with the gyro covering the sweeps only the twist's velocity enters, and nothing is done twice
    (before, 21 of 30 sweeps of this drive were deskewed and registered a second time)."""
    assert odom_imu.stats["redeskewed"] == 0
    n = 15
    initial = offset_trajectory(drive.trajectory(np.arange(-1.0, n / RATE + 1.0, 0.1)), -5.0, 0.0, -3.0)
    res = run_odometry(scans(street, drive, n, LIDAR, seed=5), imu=None, T_imu_lidar=np.eye(4), initial=initial,
                       params=OdometryParams(keyframe_distance_m=1.0))
    assert res.stats["redeskewed"] >= 5


def test_information_weak_direction_in_a_corridor() -> None:
    """Two long plain walls and a flat road: motion along the corridor (LiDAR x) is unobservable."""
    scene = o3d.t.geometry.RaycastingScene()
    street = Street(scene, -1, 0.0, 1e6, 8.0, 0.0)
    for y0, y1, z0, z1 in [(-60.0, 60.0, -2.0, -2.0), (-6.0, -6.0, -2.0, 15.0), (6.0, 6.0, -2.0, 15.0)]:
        if z0 == z1:  # ground quad
            v = np.array([[-500, y0, 0], [500, y0, 0], [500, y1, 0], [-500, y1, 0]], np.float32)
        else:
            v = np.array([[-500, y0, z0], [500, y0, z0], [500, y0, z1], [-500, y0, z1]], np.float32)
        f = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
        gid = scene.add_triangles(o3d.core.Tensor.from_numpy(v), o3d.core.Tensor.from_numpy(f))
        if street.ground_id < 0:
            street.ground_id = int(gid)
    drive = Drive(street, speed_m_s=5.0, amplitude_m=0.0)
    # (scan-pattern "stickiness" holds the estimate back along x, so keyframes are taken on any motion)
    res = run_odometry(scans(street, drive, 12, LIDAR, seed=6), imu=None, T_imu_lidar=np.eye(4),
                       initial=drive.trajectory(np.arange(-1.0, 3.0, 0.1)),
                       params=OdometryParams(keyframe_distance_m=1e-6))
    assert len(res.edges) >= 5
    info = res.edges[-1].information
    w, V = np.linalg.eigh(info)
    weak = np.abs(V[:, 0])
    assert int(np.argmax(weak)) == 3 and weak[3] > 0.9  # t_x in GTSAM [rot, trans] order
    assert w[0] < 1e-3 * w[-1]


def test_odometry_errors() -> None:
    with pytest.raises(AglocError, match="no LiDAR scans"):
        run_odometry(iter([]), imu=None, T_imu_lidar=np.eye(4), initial=None, params=OdometryParams())
    s = LidarScan(1.0, np.random.default_rng(0).uniform(-10, 10, (5000, 3)).astype(np.float32), np.zeros(5000))
    with pytest.raises(AglocError, match="must increase"):
        run_odometry([s, s], imu=None, T_imu_lidar=np.eye(4), initial=None, params=OdometryParams())
    few = LidarScan(1.0, np.zeros((3, 3), np.float32), np.zeros(3))
    with pytest.raises(RegistrationError, match="fewer than min_points"):
        run_odometry([few], imu=None, T_imu_lidar=np.eye(4), initial=None, params=OdometryParams())
    far = Trajectory(np.array([100.0, 101.0]), np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(AglocError, match="outside the initial trajectory"):
        run_odometry([s], imu=None, T_imu_lidar=np.eye(4), initial=far, params=OdometryParams())
    with pytest.raises(AglocError, match="N time offsets"):
        run_odometry([LidarScan(1.0, s.points_lidar, np.zeros(7))], imu=None, T_imu_lidar=np.eye(4), initial=None,
                     params=OdometryParams())
    with pytest.raises(AglocError, match="T_imu_lidar"):
        run_odometry([s], imu=None, T_imu_lidar=np.eye(3), initial=None, params=OdometryParams())


# --------------------------------------------------------------------------------------------
# real Velodyne scans


def _read_pcd(path: Path, stamp: float) -> LidarScan:
    pts = np.asarray(o3d.io.read_point_cloud(path).points, dtype=np.float32)
    return LidarScan(stamp, pts, np.zeros(len(pts)))


def test_real_velodyne_pair_recovers_reference_transform(realdata: Path) -> None:
    d = realdata / "scans"
    a = _read_pcd(d / "fast_gicp_251370668.pcd", 0.0)
    b = _read_pcd(d / "fast_gicp_251371071.pcd", 0.1)
    ref = np.loadtxt(d / "fast_gicp_relative.txt")
    params = OdometryParams(voxel_size_m=0.25, map_voxel_m=0.5, max_correspondence_m=1.0,
                            keyframe_distance_m=0.1, max_iterations=50)
    res = run_odometry([a, b], imu=None, T_imu_lidar=np.eye(4), initial=None, params=params)
    assert len(res.edges) == 1
    T = res.edges[0].T_i_j
    assert np.linalg.norm(T[:3, 3] - ref[:3, 3]) < 0.05
    ang = np.degrees(Rotation.from_matrix(T[:3, :3].T @ ref[:3, :3]).magnitude())
    assert ang < 0.5


def test_sweeps_stamped_at_their_end_give_the_same_keyframes(street: Street, drive: Drive) -> None:
    """Drivers that stamp the sweep end (negative per-point offsets) yield the same mid-sweep poses."""
    n = 12
    initial = drive.trajectory(np.arange(-1.0, 3.0, 0.05))
    imu = simulate_imu(drive, -1.0, 3.0, np.eye(4), seed=3)
    start = list(scans(street, drive, n, LIDAR, seed=8))
    end = [LidarScan(s.stamp + 0.1, s.points_lidar, s.time_offset - 0.1) for s in start]
    params = OdometryParams(keyframe_distance_m=1.0)
    a = run_odometry(start, imu=imu, T_imu_lidar=np.eye(4), initial=initial, params=params)
    b = run_odometry(end, imu=imu, T_imu_lidar=np.eye(4), initial=initial, params=params)
    np.testing.assert_allclose(a.keyframes.stamps, b.keyframes.stamps, atol=1e-9)
    np.testing.assert_allclose(a.keyframes.poses, b.keyframes.poses, atol=1e-6)
    truth = drive.trajectory(b.keyframes.stamps)
    assert np.linalg.norm(truth.positions - b.keyframes.positions, axis=1).max() < 0.05


def test_keyframe_worker_writes_the_same_clouds_as_inline(street: Street, drive: Drive, tmp_path: Path) -> None:
    """num_threads=2 hands the keyframe clouds to a worker process (registration keeps one thread);
    num_threads=1 writes them inline with the same one registration thread: the files must agree."""
    n = 20
    T_il = _T_imu_lidar()
    initial = offset_trajectory(drive.trajectory(np.arange(-1.0, n / RATE + 1.0, 0.1)), 1.0, 1.0, 1.0)
    imu = simulate_imu(drive, -1.0, n / RATE + 1.0, T_il, gyro_noise=1e-3, seed=1)
    sweeps = list(scans(street, drive, n, LIDAR, seed=6))
    out = {}
    for nt in (1, 2):
        kdir = tmp_path / f"nt{nt}"
        out[nt] = run_odometry(iter(sweeps), imu=imu, T_imu_lidar=T_il, initial=initial,
                               params=OdometryParams(keyframe_distance_m=2.0, num_threads=nt), keyframe_dir=kdir)
        assert sorted(p.name for p in kdir.iterdir()) == sorted(p.name for p in out[nt].keyframe_clouds)
    np.testing.assert_array_equal(out[1].keyframes.poses, out[2].keyframes.poses)
    assert len(out[1].keyframe_clouds) == len(out[2].keyframe_clouds) > 5
    for a, b in zip(out[1].keyframe_clouds, out[2].keyframe_clouds, strict=True):
        with np.load(a) as za, np.load(b) as zb:
            assert sorted(za.files) == sorted(zb.files)
            for key in za.files:
                np.testing.assert_array_equal(za[key], zb[key])


def test_keyframe_worker_false_writes_inline_with_every_thread(street: Street, drive: Drive, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """keyframe_worker=False (an odometry chunk in a process of its own) starts no worker process and
    registers with all num_threads; its clouds are the inline ones."""
    import agloc.frontend.odometry as om

    def no_worker(*_a: object, **_k: object) -> None:
        raise AssertionError("a keyframe worker was started")

    monkeypatch.setattr(om, "_KeyframeWorker", no_worker)
    sweeps = list(scans(street, drive, 8, LIDAR, seed=6))
    initial = offset_trajectory(drive.trajectory(np.arange(-1.0, 8 / RATE + 1.0, 0.1)), 1.0, 1.0, 1.0)
    res = run_odometry(iter(sweeps), imu=None, T_imu_lidar=_T_imu_lidar(), initial=initial,
                       params=OdometryParams(keyframe_distance_m=0.5, num_threads=2), keyframe_dir=tmp_path,
                       keyframe_worker=False)
    assert len(res.keyframe_clouds) > 2 and all(p.is_file() for p in res.keyframe_clouds)


def test_keyframe_worker_error_is_raised(tmp_path: Path) -> None:
    from agloc.frontend.odometry import _KeyframeWorker

    w = _KeyframeWorker(OdometryParams(), tmp_path)
    w.add(tmp_path / "keyframe_000000.npz", np.zeros((0, 2)), 0, 0.0, np.eye(4))  # (N, 2): not a cloud
    with pytest.raises(AglocError, match="keyframe cloud 0 failed"):
        w.close()
    assert not list(tmp_path.glob(".sweep_*"))
