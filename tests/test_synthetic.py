"""The synthetic city: its files read back with rosbags and laspy only, and its physics checked.

One small city (a 160 m drive) is simulated once per session; smaller runs check determinism,
the ALS offset, the command line and the other two profiles.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from agloc.config import as_matrix, load_city
from agloc.geo import EnuFrame, frame_from_config
from agloc.trajectory import Trajectory, invert_T, transform_points

SMALL: dict[str, Any] = {"camera_rate_hz": 0.5, "lidar_azimuth_step_deg": 2.0, "margin_m": 40.0}
LENGTH, SEED = 160.0, 3


@pytest.fixture(scope="session")
def city(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from agloc.synthetic import simulate
    from agloc.synthetic.simulation import make_world

    out = tmp_path_factory.mktemp("synthetic_city")
    summary = simulate(out, length_m=LENGTH, seed=SEED, profile="urbannav", als_spacing_m=0.3, **SMALL)
    world = make_world(LENGTH, SEED, "urbannav", **SMALL)
    return {"dir": out, "summary": summary, "world": world, "cfg": load_city(out / "city.yaml")}


def _messages(bag: Path, topic: str, limit: int | None = None) -> list[tuple[int, Any]]:
    from rosbags.rosbag1 import Reader

    from agloc.io.msgdefs import typestore

    store = typestore()
    out = []
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, t, raw in reader.messages(connections=conns):
            out.append((t, store.deserialize_ros1(raw, conn.msgtype)))
            if limit is not None and len(out) >= limit:
                break
    return out


def _stamp(msg: Any) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _read_als_enu(city_dir: Path, cfg: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import laspy

    frame = frame_from_config(cfg.enu_origin)
    pts, cls, gps = [], [], []
    index = json.loads((city_dir / "als" / "index.geojson").read_text())
    for feat in index["features"]:
        las = laspy.read(city_dir / "als" / feat["properties"]["url"])
        pts.append(np.column_stack([las.x, las.y, las.z]))
        cls.append(np.asarray(las.classification))
        gps.append(np.asarray(las.gps_time))
    p = frame.crs_to_enu(np.concatenate(pts), cfg.crs)
    return p, np.concatenate(cls), np.concatenate(gps)


# --------------------------------------------------------------------------------------------
# city file and tiles


def test_city_file_is_usable_as_is(city: dict[str, Any]) -> None:
    cfg = city["cfg"]
    assert cfg.crs == "EPSG:2326" and cfg.sensors.name == "urbannav"
    assert cfg.sensors.gnss.source == "fix" and cfg.sensors.gnss.topic == "/ublox_node/fix"
    assert "file" in cfg.als.allowed_schemes
    assert Path(cfg.resolve(cfg.als.tile_index)).is_file()
    seq = cfg.sequences[0]
    assert seq.name == "seq01" and Path(cfg.resolve(seq.bag)).is_file()
    assert seq.span_file is not None and Path(cfg.resolve(seq.span_file)).is_file()
    ext = yaml.safe_load((city["dir"] / "truth" / "extrinsics.yaml").read_text())
    np.testing.assert_allclose(as_matrix(cfg.sensors.T_cam_lidar), ext["T_cam_lidar"], atol=1e-9)
    np.testing.assert_allclose(as_matrix(cfg.sensors.T_imu_lidar), ext["T_imu_lidar"], atol=1e-9)
    assert cfg.sensors.gnss_lever_arm_m == ext["gnss_lever_arm_m"]


def test_tiles_match_their_index(city: dict[str, Any]) -> None:
    import laspy
    from pyproj import CRS

    als_dir = city["dir"] / "als"
    index = json.loads((als_dir / "index.geojson").read_text())
    assert index["type"] == "FeatureCollection" and index["crs"]["properties"]["name"] == "EPSG:2326"
    assert len(index["features"]) >= 1
    classes: set[int] = set()
    for feat in index["features"]:
        props = feat["properties"]
        path = als_dir / props["url"]
        assert not Path(props["url"]).is_absolute() and path.is_file()
        assert hashlib.sha256(path.read_bytes()).hexdigest() == props["sha256"]
        las = laspy.read(path)
        h = las.header
        assert (h.version.major, h.version.minor) == (1, 4) and h.point_format.id >= 6
        assert h.point_count == props["point_count"] > 0
        assert np.all(h.scales <= 0.01 + 1e-12)
        assert CRS.from_user_input(h.parse_crs()).to_epsg() == 2326
        assert any(v.record_id == 2112 for v in h.vlrs)  # the OGC WKT VLR
        ring = np.asarray(feat["geometry"]["coordinates"][0])
        x0, y0 = ring.min(axis=0)
        x1, y1 = ring.max(axis=0)
        assert x1 - x0 == pytest.approx(250.0) and y1 - y0 == pytest.approx(250.0)
        assert x0 % 250.0 == 0 and y0 % 250.0 == 0 and x0 > 1e5 and y0 > 1e5  # hundreds of km
        assert np.all((las.x >= x0) & (las.x < x1) & (las.y >= y0) & (las.y < y1))
        classes |= set(np.unique(np.asarray(las.classification)).tolist())
    assert classes <= {1, 2, 5, 6} and {2, 5, 6} <= classes


def test_als_ground_lies_on_the_terrain_with_realistic_noise(city: dict[str, Any]) -> None:
    pts, cls, _ = _read_als_enu(city["dir"], city["cfg"])
    lay = city["world"].scene.layout
    ground = pts[cls == 2]
    dz = ground[:, 2] - lay.terrain(ground[:, 0], ground[:, 1])
    assert abs(np.median(dz)) < 0.02
    assert 0.035 < np.std(dz[np.abs(dz) < 0.5]) < 0.07  # sigma 0.05 m vertical, plus 1 cm quantisation


def test_als_sees_few_facade_points(city: dict[str, Any]) -> None:
    pts, cls, _ = _read_als_enu(city["dir"], city["cfg"])
    mesh = city["world"].scene.mesh("als")
    b = pts[cls == 6]
    import open3d as o3d

    ans = mesh.raycaster().compute_closest_points(o3d.core.Tensor.from_numpy(b.astype(np.float32)))
    tri = ans["primitive_ids"].numpy()
    on_wall = mesh.is_wall[tri]
    v = mesh.vertices[mesh.triangles]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    building = mesh.classification == 6
    wall_density = on_wall.sum() / area[building & mesh.is_wall].sum()
    roof_density = (~on_wall).sum() / area[building & ~mesh.is_wall].sum()
    # a ±20° scanner sees walls at grazing angles: a few points a square metre, against ~10 on roofs
    assert 0.0 < wall_density < 0.25 * roof_density
    assert roof_density > 0.5 / 0.3**2


# --------------------------------------------------------------------------------------------
# bag


def test_bag_topics_types_and_rates(city: dict[str, Any]) -> None:
    from rosbags.rosbag1 import Reader

    cfg = city["cfg"]
    s = cfg.sensors
    want = {s.lidar.topic: ("sensor_msgs/msg/PointCloud2", 10.0), s.imu.topic: ("sensor_msgs/msg/Imu", 400.0),
            s.gnss.topic: ("sensor_msgs/msg/NavSatFix", 1.0), s.camera.topic: ("sensor_msgs/msg/Image", 0.5),
            s.reference.inspvax_topic: ("novatel_msgs/msg/INSPVAX", 1.0)}
    with Reader(city["summary"].bag) as reader:
        got = {c.topic: c.msgtype for c in reader.connections}
        assert got == {t: v[0] for t, v in want.items()}
        counts = {t: 0 for t in got}
        times: dict[str, list[int]] = {t: [] for t in got}
        for conn, t, _ in reader.messages():
            counts[conn.topic] += 1
            times[conn.topic].append(t)
    for topic, (_, rate) in want.items():
        ts = np.asarray(times[topic]) * 1e-9
        assert np.all(np.diff(ts) > 0)
        assert np.median(np.diff(ts)) == pytest.approx(1.0 / rate, rel=1e-3)
    start = np.min([t[0] for t in times.values()]) * 1e-9
    assert 1558051200 <= start < 1558137600  # 2019-05-17, UTC


def test_pointcloud_layout_rings_and_times(city: dict[str, Any]) -> None:
    cfg = city["cfg"]
    msgs = _messages(city["summary"].bag, cfg.sensors.lidar.topic, limit=20)
    t, msg = msgs[10]
    assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == t  # bag time = header stamp
    layout = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    assert layout == [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1),
                      ("ring", 16, 4, 1), ("time", 18, 7, 1)]
    assert msg.point_step == 22 and msg.row_step == 22 * msg.width and msg.height == 1
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"], "offsets": [0, 4, 8, 12, 16, 18],
                   "itemsize": 22})
    pts = np.frombuffer(msg.data.tobytes(), dt)
    assert len(pts) > 1000
    assert set(np.unique(pts["ring"])) <= set(range(32)) and len(np.unique(pts["ring"])) >= 28
    assert pts["time"].min() >= 0.0 and pts["time"].max() < 0.1
    r = np.sqrt(pts["x"] ** 2 + pts["y"] ** 2 + pts["z"] ** 2)
    assert r.min() >= cfg.sensors.lidar.min_range_m and r.max() <= cfg.sensors.lidar.max_range_m + 0.1
    el = np.degrees(np.arcsin(pts["z"] / r))
    assert el.min() > -31.5 and el.max() < 11.5  # HDL-32E: -30.67 .. +10.67 degrees
    assert pts["intensity"].min() >= 0 and pts["intensity"].max() <= 255


def test_lidar_points_lie_on_the_scene_at_their_own_time(city: dict[str, Any]) -> None:
    """Each point, mapped with the true pose at its per-point time, lands on the mesh (motion
    inside the sweep included); mapped with the sweep-start pose only, the moving points miss."""
    import open3d as o3d

    cfg = city["cfg"]
    world = city["world"]
    mesh = world.scene.mesh("mls")
    truth = Trajectory.load_tum(city["dir"] / "truth" / "seq01" / "T_map_imu.tum", "imu")
    T_imu_lidar = as_matrix(cfg.sensors.T_imu_lidar)
    msgs = _messages(city["summary"].bag, cfg.sensors.lidar.topic)
    yaw = np.unwrap(np.arctan2(truth.poses[:, 1, 0], truth.poses[:, 0, 0]))
    yaw_rate = np.abs(np.gradient(yaw, truth.stamps))
    _, msg = msgs[int(np.argmax(np.interp([_stamp(m) for _, m in msgs], truth.stamps, yaw_rate)))]  # in a turn
    dt = np.dtype({"names": ["x", "y", "z", "time"], "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 18],
                   "itemsize": 22})
    pts = np.frombuffer(msg.data.tobytes(), dt)
    p_l = np.column_stack([pts["x"], pts["y"], pts["z"]]).astype(np.float64)
    times, inv = np.unique(_stamp(msg) + pts["time"].astype(np.float64), return_inverse=True)
    T = (truth.interpolate(times).poses @ T_imu_lidar)[inv]
    p_map = np.einsum("nij,nj->ni", T[:, :3, :3], p_l) + T[:, :3, 3]
    T0 = truth.interpolate(np.array([_stamp(msg)])).poses[0] @ T_imu_lidar
    p_map0 = transform_points(T0, p_l)

    def dist(p: np.ndarray) -> np.ndarray:
        return mesh.raycaster().compute_distance(o3d.core.Tensor.from_numpy(p.astype(np.float32))).numpy()

    d = dist(p_map)
    assert np.median(d) < 0.03 and np.mean(d < 0.1) > 0.97  # 2 cm range noise
    assert np.mean(dist(p_map0) > 0.1) > 3 * np.mean(d > 0.1) + 0.05


def test_imu_integration_reproduces_the_truth(city: dict[str, Any]) -> None:
    """Strapdown integration of the bag's IMU (true biases removed) between two true poses lands
    within the configured white-noise levels."""
    from scipy.spatial.transform import Rotation

    cfg = city["cfg"]
    imu_cfg = cfg.sensors.imu
    msgs = _messages(city["summary"].bag, imu_cfg.topic)
    stamps = np.array([_stamp(m) for _, m in msgs])
    acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for _, m in msgs])
    gyro = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for _, m in msgs])
    bias = np.loadtxt(city["dir"] / "truth" / "seq01" / "imu_bias.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(bias[:, 0], stamps, atol=1e-6)
    truth = Trajectory.load_tum(city["dir"] / "truth" / "seq01" / "T_map_imu.tum", "imu")
    np.testing.assert_allclose(truth.stamps, stamps, atol=1e-6)
    # at rest before the drive: the accelerometer reads +g up, the gyroscope nothing
    rest = slice(100, 1000)
    n_rest = 900
    sa_k = imu_cfg.accel_noise_density * np.sqrt(imu_cfg.rate_hz) / np.sqrt(n_rest)  # sigma of the mean
    sg_k = imu_cfg.gyro_noise_density * np.sqrt(imu_cfg.rate_hz) / np.sqrt(n_rest)
    f_rest = (acc[rest] - bias[rest, 1:4]).mean(axis=0)
    assert np.linalg.norm(f_rest) == pytest.approx(imu_cfg.gravity_m_s2, abs=5 * sa_k)
    assert f_rest[2] > 0.99 * imu_cfg.gravity_m_s2  # +g on the z (up) axis
    assert np.abs((gyro[rest] - bias[rest, 4:7]).mean(axis=0)).max() < 5 * sg_k

    rate = imu_cfg.rate_hz
    duration = 2.0
    speed = np.linalg.norm(np.gradient(truth.positions, stamps, axis=0), axis=1)
    yaw_rate = np.abs(gyro[:, 2])
    i0 = int(np.argmax(yaw_rate * (speed > 2.0)))  # in a turn, where errors in frames show
    i0 = max(i0 - int(rate * duration / 2), 10)
    i1 = i0 + int(rate * duration)
    g = np.array([0.0, 0.0, -imu_cfg.gravity_m_s2])
    R = truth.poses[i0, :3, :3].copy()
    p = truth.positions[i0].copy()
    v = (truth.positions[i0 + 1] - truth.positions[i0 - 1]) * rate / 2.0
    dt = 1.0 / rate
    for k in range(i0, i1):
        a_k = acc[k] - bias[k, 1:4]
        a_n = acc[k + 1] - bias[k + 1, 1:4]
        w = 0.5 * ((gyro[k] - bias[k, 4:7]) + (gyro[k + 1] - bias[k + 1, 4:7]))
        R_n = R @ Rotation.from_rotvec(w * dt).as_matrix()
        f = 0.5 * (R @ a_k + R_n @ a_n) + g
        p = p + v * dt + 0.5 * f * dt * dt
        v = v + f * dt
        R = R_n
    T = duration
    sa = imu_cfg.accel_noise_density
    sg = imu_cfg.gyro_noise_density
    sigma_p = sa * np.sqrt(T**3 / 3.0) + imu_cfg.gravity_m_s2 * sg * np.sqrt(T**5 / 20.0)
    sigma_r = sg * np.sqrt(T)
    err_p = np.linalg.norm(p - truth.positions[i1])
    err_r = np.linalg.norm(Rotation.from_matrix(truth.poses[i1, :3, :3].T @ R).as_rotvec())
    assert err_p < 5 * sigma_p + 2e-3
    assert err_r < 5 * sigma_r + 1e-4


def test_gnss_fixes_follow_the_sky(city: dict[str, Any]) -> None:
    cfg = city["cfg"]
    frame = frame_from_config(cfg.enu_origin)
    msgs = _messages(city["summary"].bag, cfg.sensors.gnss.topic)
    gt = np.loadtxt(city["dir"] / "truth" / "seq01" / "gnss.csv", delimiter=",", skiprows=1, ndmin=2)
    assert len(msgs) == len(gt)
    status = np.array([m.status.status for _, m in msgs])
    np.testing.assert_array_equal(status, gt[:, 1].astype(int))
    fix = status >= 0
    assert fix.sum() >= 0.5 * len(status)
    for _, m in msgs:
        if m.status.status < 0:
            assert np.isnan(m.latitude) and m.position_covariance_type == 0
        else:
            cov = np.asarray(m.position_covariance).reshape(3, 3)
            assert m.position_covariance_type == 2 and np.all(np.diag(cov) > 0.5)
    llh = np.array([[m.latitude, m.longitude, m.altitude] for _, m in msgs])[fix]
    enu = frame.geodetic_to_enu(llh[:, 0], llh[:, 1], llh[:, 2])
    np.testing.assert_allclose(enu, gt[fix, 3:6] + gt[fix, 6:9], atol=1e-3)
    open_sky = gt[fix, 2] > 0.8
    if open_sky.any():
        assert np.sqrt(np.mean(np.sum(gt[fix][open_sky, 6:8] ** 2, axis=1))) < 5.0


def test_inspvax_and_span_file_follow_the_truth(city: dict[str, Any]) -> None:
    from agloc.io.span import R_enu_body, parse_span_file

    cfg = city["cfg"]
    frame = frame_from_config(cfg.enu_origin)
    msgs = _messages(city["summary"].bag, cfg.sensors.reference.inspvax_topic)
    truth = Trajectory.load_tum(city["dir"] / "truth" / "seq01" / "T_map_imu.tum", "imu")
    st = np.array([_stamp(m) for _, m in msgs])
    h = np.array([m.altitude + m.undulation for _, m in msgs])
    enu = frame.geodetic_to_enu(np.array([m.latitude for _, m in msgs]), np.array([m.longitude for _, m in msgs]), h)
    true = truth.interpolate(st)
    err = np.linalg.norm(enu - true.positions, axis=1)
    assert err.max() < 2.5 and np.median(err) < 1.0  # INS grade: 0.1..1 m, worse in canyons
    span = parse_span_file(cfg.resolve(cfg.sequences[0].span_file))
    np.testing.assert_allclose(span.stamps, st, atol=1e-5)
    enu_span = frame.geodetic_to_enu(span.lat, span.lon, span.h)
    np.testing.assert_allclose(enu_span, enu, atol=0.01)
    # SPAN body (x right, y forward, z up) -> the truth's IMU frame (x forward, y left, z up)
    R_imu_span = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R = R_enu_body(span.rpy_deg) @ R_imu_span.T
    cos = (np.einsum("nij,nij->n", R, true.poses[:, :3, :3]) - 1.0) / 2.0
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 1.0


def test_camera_images_are_textured_and_sized(city: dict[str, Any]) -> None:
    cam = city["cfg"].sensors.camera
    msgs = _messages(city["summary"].bag, cam.topic)
    _, msg = msgs[len(msgs) // 2]
    assert (msg.width, msg.height, msg.encoding, msg.step) == (672, 376, "rgb8", 672 * 3)
    img = msg.data.reshape(msg.height, msg.width, 3)
    assert img.std() > 20
    # texture: neighbouring pixels differ (not flat-shaded facets)
    assert np.mean(np.abs(np.diff(img.astype(float), axis=1)) > 3) > 0.05


def test_truth_poses_at_every_stamp(city: dict[str, Any]) -> None:
    cfg = city["cfg"]
    d = city["dir"] / "truth" / "seq01"
    lidar = Trajectory.load_tum(d / "T_map_lidar.tum", "lidar")
    camera = Trajectory.load_tum(d / "T_map_camera.tum", "camera")
    imu = Trajectory.load_tum(d / "T_map_imu.tum", "imu")
    lid_st = [_stamp(m) for _, m in _messages(city["summary"].bag, cfg.sensors.lidar.topic)]
    cam_st = [_stamp(m) for _, m in _messages(city["summary"].bag, cfg.sensors.camera.topic)]
    np.testing.assert_allclose(lidar.stamps, lid_st, atol=1e-6)
    np.testing.assert_allclose(camera.stamps, cam_st, atol=1e-6)
    T_imu_lidar = as_matrix(cfg.sensors.T_imu_lidar)
    T_cam_lidar = as_matrix(cfg.sensors.T_cam_lidar)
    np.testing.assert_allclose(imu.interpolate(lidar.stamps).poses @ T_imu_lidar, lidar.poses, atol=2e-5)
    expect = imu.interpolate(camera.stamps).poses @ T_imu_lidar @ invert_T(T_cam_lidar)
    np.testing.assert_allclose(expect, camera.poses, atol=2e-5)
    readme = (city["dir"] / "truth" / "README.md").read_text()
    for name in ("T_map_lidar.tum", "T_map_camera.tum", "checkpoints.csv", "extrinsics.yaml"):
        assert name in readme


def test_checkpoints_are_on_surfaces_near_the_drive(city: dict[str, Any]) -> None:
    import open3d as o3d

    lines = (city["dir"] / "truth" / "checkpoints.csv").read_text().splitlines()
    assert lines[0] == "id,kind,x,y,z"
    rows = [ln.split(",") for ln in lines[1:]]
    kinds = {r[1] for r in rows}
    assert kinds == {"building_corner", "overpass_corner"}
    p = np.array([[float(v) for v in r[2:]] for r in rows])
    mesh = city["world"].scene.mesh("mls")
    d = mesh.raycaster().compute_distance(o3d.core.Tensor.from_numpy(p.astype(np.float32))).numpy()
    assert d.max() < 0.1
    lidar = Trajectory.load_tum(city["dir"] / "truth" / "seq01" / "T_map_lidar.tum", "lidar")
    near = np.min(np.linalg.norm(p[:, None, :2] - lidar.positions[None, :, :2], axis=2), axis=1)
    assert near.max() < 45.0


def _depth_residuals(city: dict[str, Any], shift_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, int]:
    from agloc.synthetic.camera import CameraModel, Renderer

    cfg = city["cfg"]
    c = cfg.sensors.camera
    cam = CameraModel(c.width, c.height, c.fx, c.fy, c.cx, c.cy, tuple(c.distortion))  # type: ignore[arg-type]
    cams = Trajectory.load_tum(city["dir"] / "truth" / "seq01" / "T_map_camera.tum", "camera")
    pts, cls, _ = _read_als_enu(city["dir"], cfg)
    world = city["world"]
    renderer = Renderer(world.scene.mesh("mls"), world.scene.layout, cam)
    front, consistent, total = [], [], 0
    for k in range(2, len(cams), max(1, len(cams) // 6)):
        T = cams.poses[k].copy()
        T[:3, 3] += T[:3, 0] * shift_m  # a wrong pose for the negative control
        r = renderer.render(cams.poses[k])
        p_cam = transform_points(invert_T(T), pts[cls == 6])
        ok = (p_cam[:, 2] > 1.0) & (p_cam[:, 2] < 40.0)
        uv, z = cam.project(p_cam[ok])
        ui = np.round(uv).astype(int)
        inside = (ui[:, 0] >= 1) & (ui[:, 0] < c.width - 1) & (ui[:, 1] >= 1) & (ui[:, 1] < c.height - 1)
        ui, z = ui[inside], z[inside]
        win = np.stack([r.depth[ui[:, 1] + dv, ui[:, 0] + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=1)
        front.append(z < win.min(axis=1) - 0.2)  # floating in front of everything rendered there
        consistent.append(np.min(np.abs(win - z[:, None]), axis=1) < 0.2)
        total += len(z)
    return np.concatenate(front), np.concatenate(consistent), total


def test_als_projects_onto_the_rendered_buildings(city: dict[str, Any]) -> None:
    """ALS building points seen through the true camera pose agree with the rendered depth to
    0.2 m (or are hidden behind it); a camera pose 1 m off puts many in front of the surfaces."""
    front, consistent, total = _depth_residuals(city)
    assert total > 500
    visible = front | consistent
    assert front.mean() < 0.02
    assert consistent.sum() > 0.15 * total and consistent[visible].mean() > 0.95
    front_bad, _, _ = _depth_residuals(city, shift_m=1.0)
    assert front_bad.mean() > 3 * max(front.mean(), 0.005)


# --------------------------------------------------------------------------------------------
# determinism, offset, command line, other profiles


def _digests(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


TINY: dict[str, Any] = {"camera_rate_hz": 0.2, "lidar_azimuth_step_deg": 4.0, "margin_m": 20.0, "als_spacing_m": 0.5}


def test_same_seed_same_bytes_and_the_als_offset(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from agloc.cli import app
    from agloc.synthetic import simulate

    a = tmp_path / "a"
    res = CliRunner().invoke(app, ["synth", "--out", str(a), "--length-m", "60", "--seed", "5",
                                   "--camera-rate-hz", "0.2", "--als-spacing-m", "0.5", "--margin-m", "20"])
    assert res.exit_code == 0, res.output
    assert "ALS tiles" in res.output
    b = simulate(tmp_path / "b", length_m=60, seed=5, camera_rate_hz=0.2, als_spacing_m=0.5, margin_m=20.0).out_dir
    assert _digests(a) == _digests(b)
    off = (1.5, -2.0, 0.5)
    c = simulate(tmp_path / "c", length_m=60, seed=5, camera_rate_hz=0.2, als_spacing_m=0.5, margin_m=20.0,
                 als_offset_enu=off).out_dir
    d = simulate(tmp_path / "d", length_m=60, seed=6, camera_rate_hz=0.2, als_spacing_m=0.5, margin_m=20.0).out_dir
    assert _digests(d)["bags/seq01.bag"] != _digests(a)["bags/seq01.bag"]
    da, dc = _digests(a), _digests(c)
    assert da["bags/seq01.bag"] == dc["bags/seq01.bag"]
    cfg = load_city(a / "city.yaml")
    pa, _, ga = _read_als_enu(a, cfg)
    pc, _, gc = _read_als_enu(c, cfg)
    oa, oc = np.lexsort((pa[:, 2], ga)), np.lexsort((pc[:, 2], gc))  # pulse time, then first/last return
    np.testing.assert_allclose(pc[oc] - pa[oa], np.tile(off, (len(pa), 1)), atol=0.02)
    assert yaml.safe_load((c / "truth" / "als.yaml").read_text())["als_offset_enu_m"] == list(off)


def test_cli_refuses_a_bad_offset(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from agloc.cli import app

    res = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "x"), "--als-offset", "1,2"])
    assert res.exit_code == 1 and "DX,DY,DZ" in res.output
    assert not (tmp_path / "x").exists()


def test_urbanloco_profile_formats(tmp_path: Path) -> None:
    from PIL import Image

    from agloc.synthetic import simulate

    s = simulate(tmp_path, length_m=60, seed=1, profile="urbanloco", **TINY)
    cfg = load_city(s.city_file)
    assert cfg.crs == "EPSG:6339"
    _, cloud = _messages(s.bag, cfg.sensors.lidar.topic, limit=3)[2]
    names = [f.name for f in cloud.fields]
    assert names == ["x", "y", "z", "intensity", "ring", "timestamp"]
    assert [f.datatype for f in cloud.fields][-1] == 8  # float64 absolute time
    dt = np.dtype({"names": ["timestamp"], "formats": ["<f8"], "offsets": [18], "itemsize": cloud.point_step})
    ts = np.frombuffer(cloud.data.tobytes(), dt)["timestamp"]
    assert ts.min() >= _stamp(cloud) and ts.max() < _stamp(cloud) + 0.1
    _, img = _messages(s.bag, cfg.sensors.camera.topic, limit=1)[0]
    assert img.format == "jpeg"
    im = Image.open(io.BytesIO(img.data.tobytes()))
    assert im.size == (cfg.sensors.camera.width, cfg.sensors.camera.height)


def test_helmet_profile_livox_messages(tmp_path: Path) -> None:
    from agloc.io.pointcloud2 import decode_livox_custom
    from agloc.synthetic import simulate

    s = simulate(tmp_path, length_m=60, seed=2, profile="helmet", **TINY)
    cfg = load_city(s.city_file)
    assert cfg.crs == "EPSG:4547" and cfg.sensors.lidar.msgtype == "livox_ros_driver2/msg/CustomMsg"
    msgs = _messages(s.bag, cfg.sensors.lidar.topic, limit=3)
    _, msg = msgs[2]
    assert msg.point_num == len(msg.points) > 1000
    assert msg.timebase == msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
    off = np.array([p.offset_time for p in msg.points])
    assert off.min() >= 0 and off.max() < 100_000_000
    assert {p.line for p in msg.points} == set(range(cfg.sensors.lidar.rings))
    from rosbags.rosbag1 import Reader

    with Reader(s.bag) as reader:
        conn = next(c for c in reader.connections if c.topic == cfg.sensors.lidar.topic)
        raw = next(r for _, _, r in reader.messages(connections=[conn]))
    cloud = decode_livox_custom(raw, cdr=False)
    assert len(cloud) > 1000


# --------------------------------------------------------------------------------------------
# units


def test_imu_batch_serialization_matches_rosbags() -> None:
    from agloc.synthetic.writer import MessageFactory

    acc = np.array([[0.1, -0.2, 9.81], [0.0, 0.3, 9.7]])
    gyro = np.array([[0.01, 0.02, -0.3], [0.0, 0.0, 0.1]])
    one, many = MessageFactory(), MessageFactory()
    st = np.array([1558069200.0025, 1558069200.005])
    singles = [one.imu(float(t), "imu_link", a, g, 1e-3, 2e-5) for t, a, g in zip(st, acc, gyro, strict=True)]
    assert many.imu_batch(st, "imu_link", acc, gyro, 1e-3, 2e-5) == singles


def test_camera_projection_inverts_pixel_rays() -> None:
    from agloc.synthetic.camera import CameraModel

    cam = CameraModel(64, 48, 40.0, 41.0, 31.7, 24.2, (-0.04, 0.012, 0.0006, -0.0004, 0.0))
    rays = cam.pixel_rays().reshape(-1, 3)
    uv, z = cam.project(rays * 7.0)
    u, v = np.meshgrid(np.arange(64.0), np.arange(48.0))
    np.testing.assert_allclose(uv, np.column_stack([u.ravel(), v.ravel()]), atol=1e-6)
    np.testing.assert_allclose(z, 7.0)


def test_span_attitude_round_trip(rng: np.random.Generator) -> None:
    from scipy.spatial.transform import Rotation

    from agloc.frontend.ins import R_IMU_SPAN
    from agloc.frontend.ins import rpy_from_R_enu_imu as span_rpy_deg
    from agloc.io.span import R_enu_body

    R = Rotation.random(50, random_state=rng).as_matrix()
    np.testing.assert_allclose(R_enu_body(span_rpy_deg(R)), R @ R_IMU_SPAN, atol=1e-12)


def test_route_revisits_and_the_city_has_every_kind() -> None:
    from agloc.synthetic.scene import build_scene
    from agloc.synthetic.trajectory import plan_route

    rng = np.random.default_rng(0)
    route = plan_route(1000.0, rng)
    edges = route.edges()
    assert edges[0] == edges[4]  # once around the block, then the first street again
    scene = build_scene(route, rng)
    kinds = {b.kind for b in scene.buildings}
    assert kinds == {"box", "L", "courtyard", "pitched"}  # no terraces without their generator
    heights = np.array([b.top_z - b.base_z for b in scene.buildings])
    assert heights.min() >= 8.0 and heights.max() <= 121.0 + 15.0 and heights.max() > 60.0
    x = np.linspace(scene.extent[0], scene.extent[2], 200)
    X, Y = np.meshgrid(x, np.linspace(scene.extent[1], scene.extent[3], 200))
    slope = np.linalg.norm(scene.layout.terrain_gradient(X.ravel(), Y.ravel()), axis=1)
    assert slope.max() <= 0.10 and slope.max() > 0.04
    assert len(scene.trees) > 50


def test_terraced_blocks_step_by_storeys_around_a_courtyard_and_leave_the_rest_as_it_was() -> None:
    """A terraced block (#27 item 4): houses wall to wall around a courtyard, roofs stepping by whole
    storeys from house to house; its corners are the block outline's, never a party wall's; every
    other building, tree and id is the one the scene without terraces has."""
    from agloc.synthetic.scene import STOREY_M, build_scene
    from agloc.synthetic.trajectory import plan_route

    def scene(terraces: bool) -> Any:
        rng = np.random.default_rng(3)
        return build_scene(plan_route(600.0, rng), rng, margin_m=80.0, epoch_change=0.1,
                           terraces=np.random.default_rng(39) if terraces else None, terrace_share=0.5)

    plain, terraced = scene(False), scene(True)
    houses = [b for b in terraced.buildings if b.kind == "terrace"]
    blocks = {b.terrace for b in houses}
    assert len(blocks) >= 2 and not any(b.kind == "terrace" for b in plain.buildings)
    detached = [b for b in terraced.buildings if b.kind != "terrace"]
    assert all(b in plain.buildings for b in detached) and len(detached) < len(plain.buildings)
    assert {t.id for t in terraced.trees} <= {t.id for t in plain.trees}
    assert not {b.id for b in houses} & {b.id for b in plain.buildings}
    steps = 0
    for k in blocks:
        row = [b for b in houses if b.terrace == k]
        boxes = np.array([b.boxes[0] for b in row])
        u0, v0, u1, v1 = boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max()
        # the courtyard: the block's middle is open
        mid = np.array([0.5 * (u0 + u1), 0.5 * (v0 + v1)])
        assert not ((boxes[:, 0] < mid[0]) & (boxes[:, 2] > mid[0]) & (boxes[:, 1] < mid[1]) & (boxes[:, 3] > mid[1])).any()
        area = float(np.sum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])))
        assert area < 0.8 * (u1 - u0) * (v1 - v0)
        # wall to wall: every house shares an edge (a party wall) with at least one neighbour, no gap
        for i, a in enumerate(boxes):
            touching = [j for j, b in enumerate(boxes) if j != i and (
                (abs(a[2] - b[0]) < 1e-9 or abs(b[2] - a[0]) < 1e-9) and min(a[3], b[3]) - max(a[1], b[1]) > 1.0
                or (abs(a[3] - b[1]) < 1e-9 or abs(b[3] - a[1]) < 1e-9) and min(a[2], b[2]) - max(a[0], b[0]) > 1.0)]
            assert touching, (k, i)
            for j in touching:
                dz = row[j].top_z - row[i].top_z - (row[j].base_z - row[i].base_z)
                steps += abs(dz) > 0.5 * STOREY_M
        storeys = np.array([(b.top_z - 0.6 - (b.base_z + 1.0)) for b in row])
        assert storeys.min() > 2 * STOREY_M - 3.0 and storeys.max() < 6 * STOREY_M + 1.0
    assert steps >= 4  # roofs step between neighbours
    # checkpoint candidates: no point on a party wall (inside a terrace's outline, away from its corners)
    for _kind, p in terraced.checkpoint_candidates:
        uv = terraced.layout.unwarp(p[None, :2])[0]
        for k in blocks:
            boxes = np.array([b.boxes[0] for b in houses if b.terrace == k])
            probe = uv + 0.05 * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
            covered = ((probe[:, None, 0] > boxes[None, :, 0]) & (probe[:, None, 0] < boxes[None, :, 2])
                       & (probe[:, None, 1] > boxes[None, :, 1]) & (probe[:, None, 1] < boxes[None, :, 3])).any(axis=1)
            assert int(covered.sum()) in (0, 1, 3), (k, uv)


def test_speed_profile_stops_at_junctions() -> None:
    from agloc.synthetic.scene import build_scene
    from agloc.synthetic.trajectory import drive, plan_route

    rng = np.random.default_rng(4)
    route = plan_route(600.0, rng)
    scene = build_scene(route, rng, margin_m=10.0)
    lay = scene.layout
    m = drive(route, lay.warp, lay.terrain, lay.terrain_gradient, 600.0, 100.0, 0.0, rng)
    speed = np.linalg.norm(m.vel_map, axis=1)
    assert speed.max() < 5.7 and 4.0 < np.median(speed[speed > 0.5]) < 5.6
    assert len(m.stops) >= 1
    for t_stop, dwell in m.stops:
        k = np.searchsorted(m.stamps, t_stop + dwell / 2)
        assert speed[k] < 0.05
    assert m.arc_length[-1] == pytest.approx(600.0, abs=0.5)


def test_sky_visibility_open_and_covered() -> None:
    from agloc.synthetic.gnss import sky_visibility
    from agloc.synthetic.scene import CityLayout, _MeshBuilder

    b = _MeshBuilder(CityLayout(pitch_m=100.0, warp_amp_m=0.0))
    b.box(-5, -5, 5, 5, 10.0, 11.0, 6, 6, 1, bottom=True)  # a roof on no walls, 10 m up
    mesh = b.finish()
    vis, zen = sky_visibility(mesh, np.array([[0.0, 0.0, 2.0], [200.0, 0.0, 2.0]]))
    assert zen.tolist() == [True, False]
    assert vis[1] == 1.0 and vis[0] < 0.9


def test_geo_frame_is_the_ecef_one(city: dict[str, Any]) -> None:
    cfg = city["cfg"]
    frame = frame_from_config(cfg.enu_origin)
    assert isinstance(frame, EnuFrame) and city["world"].frame == frame


def test_epoch_change_removes_adds_and_grows() -> None:
    from agloc.synthetic.scene import MAT_CROWN, build_scene
    from agloc.synthetic.trajectory import plan_route

    rng = np.random.default_rng(7)
    scene = build_scene(plan_route(400.0, rng), rng, margin_m=40.0, epoch_change=0.3)
    epochs = [b.epoch for b in scene.buildings]
    assert "als" in epochs and "mls" in epochs and "both" in epochs
    als, mls = scene.mesh("als"), scene.mesh("mls")
    only_als = {b.id for b in scene.buildings if b.epoch == "als"}
    only_mls = {b.id for b in scene.buildings if b.epoch == "mls"}
    assert only_als <= set(np.unique(als.object_id)) and not only_als & set(np.unique(mls.object_id))
    assert only_mls <= set(np.unique(mls.object_id)) and not only_mls & set(np.unique(als.object_id))

    def crown_extent(m: Any) -> float:
        v = m.vertices[np.unique(m.triangles[m.material == MAT_CROWN])]
        return float(np.ptp(v[:, 2]))

    assert crown_extent(mls) > crown_extent(als)  # vegetation grew between the epochs
    # no change asked, no change made
    rng = np.random.default_rng(7)
    same = build_scene(plan_route(400.0, rng), rng, margin_m=40.0)
    assert {b.epoch for b in same.buildings} == {"both"} and same.vegetation_growth == 0.0


def test_gnss_in_a_street_canyon_is_visibly_wrong() -> None:
    from agloc.sensors.data import STATUS_NO_FIX
    from agloc.synthetic.gnss import simulate_gnss
    from agloc.synthetic.scene import CityLayout, _MeshBuilder

    b = _MeshBuilder(CityLayout(pitch_m=100.0, warp_amp_m=0.0))
    b.box(-400, -100, 400, 100, -1.0, 0.0, 2, 2, -1)  # ground
    for y0 in (-30.0, 9.0):  # two rows of 60 m towers 18 m apart, from x = 0 on
        b.box(0, y0, 400, y0 + 21.0, -1.0, 60.0, 2, 3, 1)
    mesh = b.finish()
    x = np.linspace(-300.0, 300.0, 601)
    antenna = np.column_stack([x, np.zeros_like(x), np.full_like(x, 2.0)])
    fixes = simulate_gnss(mesh, np.arange(601.0), antenna, EnuFrame(22.3, 114.17, 0.0), np.random.default_rng(1))
    open_sky = (x < -60) & (fixes.status != STATUS_NO_FIX)
    canyon = x > 60
    err_open = np.linalg.norm(fixes.error_enu[open_sky, :2], axis=1)
    assert 0.5 < np.sqrt(np.mean(err_open**2)) < 4.0  # 1-3 m in the open
    assert fixes.visibility[canyon].max() < fixes.visibility[open_sky].min()
    fixed_in_canyon = canyon & (fixes.status != STATUS_NO_FIX)
    bad = np.linalg.norm(fixes.error_enu[fixed_in_canyon, :2], axis=1)
    assert np.mean(fixes.status[canyon] == STATUS_NO_FIX) > 0.3 or np.percentile(bad, 90) > 5.0
    if fixed_in_canyon.any():
        assert np.percentile(bad, 90) > 5.0 and bad.max() < 60.0  # multipath 5-30 m


def test_dead_reckoning_drifts_metres_within_a_minute(city: dict[str, Any]) -> None:
    from scipy.spatial.transform import Rotation

    cfg = city["cfg"]
    msgs = _messages(city["summary"].bag, cfg.sensors.imu.topic)
    acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for _, m in msgs])
    gyro = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for _, m in msgs])
    truth = Trajectory.load_tum(city["dir"] / "truth" / "seq01" / "T_map_imu.tum", "imu")
    rate = cfg.sensors.imu.rate_hz
    i0 = 10
    n = min(int(60.0 * rate), len(acc) - i0 - 2)  # up to a minute (the small drive is ~55 s)
    assert n > 40 * rate
    R = truth.poses[i0, :3, :3].copy()
    p = truth.positions[i0].copy()
    v = (truth.positions[i0 + 1] - truth.positions[i0 - 1]) * rate / 2.0
    g = np.array([0.0, 0.0, -cfg.sensors.imu.gravity_m_s2])
    dt = 1.0 / rate
    steps = Rotation.from_rotvec(gyro[i0:i0 + n] * dt).as_matrix()
    for k in range(n):
        f = R @ acc[i0 + k] + g
        p = p + v * dt + 0.5 * f * dt * dt
        v = v + f * dt
        R = R @ steps[k]
    assert np.linalg.norm(p - truth.positions[i0 + n]) > 2.0


def test_imu_grades_set_the_noise_the_bag_carries() -> None:
    """``imu_grade`` replaces the profile's densities: the gyro white noise the MEMS grade writes is
    about twelve times the tactical one, each at its density * sqrt(rate)."""
    from agloc.errors import ConfigError
    from agloc.synthetic.imu import IMU_GRADES, simulate_imu, true_specific_force
    from agloc.synthetic.simulation import make_world

    spread = {}
    for grade in ("tactical", "mems"):
        w = make_world(60.0, 4, "urbanloco", imu_grade=grade, margin_m=20.0)
        nz = w.rig.imu_noise
        assert nz == IMU_GRADES[grade]
        imu = simulate_imu(w.motion, nz, np.random.default_rng(1))
        rate = w.rig.imu_rate_hz
        e_g = imu.gyro - imu.gyro_bias - w.motion.omega_imu
        e_a = imu.acc - imu.acc_bias - true_specific_force(w.motion, nz.gravity_m_s2)
        assert e_g.std() == pytest.approx(nz.gyro_noise_density * np.sqrt(rate), rel=0.05)
        assert e_a.std() == pytest.approx(nz.accel_noise_density * np.sqrt(rate), rel=0.05)
        spread[grade] = e_g.std()
    assert spread["mems"] / spread["tactical"] == pytest.approx(2.0e-3 / 1.7e-4, rel=0.1)
    with pytest.raises(ConfigError, match="unknown IMU grade"):
        make_world(60.0, 4, "urbanloco", imu_grade="navigation")


def test_camera_clock_offset_is_stamped_and_recorded(tmp_path: Path) -> None:
    """With ``--camera-time-offset`` the frames carry header stamps ``capture - offset``; the truth
    keys each camera pose by that stamp (the pose at its capture time), and city.yaml and the truth
    record the offset, which the build adds back."""
    from typer.testing import CliRunner

    from agloc.cli import app

    out = tmp_path / "c"
    res = CliRunner().invoke(app, ["synth", "--out", str(out), "--length-m", "60", "--seed", "5",
                                   "--camera-rate-hz", "2", "--als-spacing-m", "0.5", "--margin-m", "20",
                                   "--camera-time-offset", "0.037", "--imu-grade", "mems"])
    assert res.exit_code == 0, res.output
    cfg = load_city(out / "city.yaml")
    assert cfg.sensors.camera.time_offset_s == pytest.approx(0.037)
    assert cfg.sensors.imu.gyro_noise_density == pytest.approx(2.0e-3)
    ext = yaml.safe_load((out / "truth" / "extrinsics.yaml").read_text())
    assert ext["camera_time_offset_s"] == pytest.approx(0.037) and ext["imu_grade"] == "mems"
    stamps = np.array([_stamp(m) for _, m in _messages(out / "bags" / "seq01.bag", cfg.sensors.camera.topic)])
    cam = Trajectory.load_tum(out / "truth" / "seq01" / "T_map_camera.tum", "camera")
    np.testing.assert_allclose(cam.stamps, stamps, atol=1e-6)
    imu = Trajectory.load_tum(out / "truth" / "seq01" / "T_map_imu.tum", "imu")
    # the first frame is captured 0.033 s into the drive, on the LiDAR/IMU clock
    assert stamps[0] == pytest.approx(imu.stamps[0] + 0.033 - 0.037, abs=1e-6)
    T_imu_cam = as_matrix(cfg.sensors.T_imu_lidar) @ invert_T(as_matrix(cfg.sensors.T_cam_lidar))
    moving = np.linalg.norm(np.diff(cam.positions, axis=0), axis=1) > 0.5
    k = int(np.flatnonzero(moving)[0]) + 1
    at_capture = imu.interpolate(np.array([stamps[k] + 0.037])).poses[0] @ T_imu_cam
    at_stamp = imu.interpolate(np.array([stamps[k]])).poses[0] @ T_imu_cam
    assert np.linalg.norm(cam.poses[k, :3, 3] - at_capture[:3, 3]) < 1e-3
    assert np.linalg.norm(cam.poses[k, :3, 3] - at_stamp[:3, 3]) > 0.02


def test_imu_and_lidar_gaps_leave_holes_in_the_bag(tmp_path: Path) -> None:
    """``imu_gaps`` / ``lidar_gaps`` drop the messages of those spans (the truth keeps every stamp and
    lists the spans in gaps.yaml); a malformed span is a ConfigError."""
    from agloc.errors import ConfigError
    from agloc.synthetic import simulate

    s = simulate(tmp_path / "g", length_m=60, seed=5, imu_gaps=[(6.0, 2.0)], lidar_gaps=[(9.0, 1.0)], **TINY)
    cfg = load_city(s.city_file)
    gaps = yaml.safe_load((s.truth_dir / "seq01" / "gaps.yaml").read_text())
    t0 = Trajectory.load_tum(s.truth_dir / "seq01" / "T_map_imu.tum", "imu").stamps[0]
    np.testing.assert_allclose(gaps["imu_gaps"], [[t0 + 6.0, t0 + 8.0]])
    imu = np.array([_stamp(m) for _, m in _messages(s.bag, cfg.sensors.imu.topic)]) - t0
    assert not np.any((imu >= 6.0) & (imu < 8.0)) and np.diff(imu).max() == pytest.approx(2.0, abs=0.01)
    lidar = np.array([_stamp(m) for _, m in _messages(s.bag, cfg.sensors.lidar.topic)]) - t0
    assert not np.any((lidar >= 9.0) & (lidar < 10.0)) and np.diff(lidar).max() == pytest.approx(1.1, abs=0.01)
    with pytest.raises(ConfigError, match="imu_gaps"):
        simulate(tmp_path / "h", length_m=60, seed=5, imu_gaps=[(1.0, -2.0)], **TINY)
