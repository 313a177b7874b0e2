"""SfM + GICP fine-localization baseline on a tiny ray-cast street (needs pycolmap; skips without it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agloc.bench.baselines import sfm_icp
from agloc.bench.global_localization import pose_errors
from agloc.errors import ConfigError, RegistrationError, ReleaseError
from agloc.io import release_files as rf
from agloc.trajectory import invert_T, make_T

W, H = 320, 240
OFFSET = np.array([300.0, -120.0, 15.0])  # the scene's place in the city ENU frame
# ground LiDAR frame x forward, y left, z up; camera x right, y down, z forward, 0.2 m above it
R_CAM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_CAM_LIDAR = make_T(R_CAM_LIDAR, R_CAM_LIDAR @ np.array([-0.1, 0.0, -0.2]))
BOXES = [  # (xmin, ymin, xmax, ymax, height) of box buildings along a street running along x
    (-4, 7, 6, 15, 9), (8, 6, 15, 12, 14), (18, 7, 30, 16, 7), (33, 6, 40, 13, 11),
    (-3, -14, 5, -6, 12), (7, -12, 17, -7, 8), (20, -15, 27, -6, 15), (30, -13, 42, -7, 9),
]


def _box_mesh(x0: float, y0: float, x1: float, y1: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x, y, z] for z in (0.0, z1) for y in (y0, y1) for x in (x0, x1)], dtype=np.float64)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.int32)
    return v, f


def _scene() -> object:
    import open3d as o3d

    verts = [np.array([[-40, -40, 0], [80, -40, 0], [80, 40, 0], [-40, 40, 0]], dtype=np.float64)]
    faces = [np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)]
    n = 4
    for b in BOXES:
        v, f = _box_mesh(*b)
        verts.append(v)
        faces.append(f + n)
        n += len(v)
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor((np.vstack(verts) + OFFSET).astype(np.float32))  # type: ignore[call-overload]
    mesh.triangle.indices = o3d.core.Tensor(np.vstack(faces))  # type: ignore[call-overload]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene


def _noise(uv: np.ndarray, cell: float, salt: np.ndarray) -> np.ndarray:
    """Bilinear value noise over a lattice of ``cell`` metres on 2-D surface coordinates."""
    g = uv / cell
    i = np.floor(g).astype(np.int64)
    f = g - i
    f = f * f * (3 - 2 * f)

    def h(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        x = (a * 73856093) ^ (b * 19349663) ^ (salt * 83492791)
        x = (x ^ (x >> 13)) * 1274126177
        return ((x ^ (x >> 16)) & 0xFFFF) / 65535.0

    a, b = i[:, 0], i[:, 1]
    top = h(a, b) * (1 - f[:, 0]) + h(a + 1, b) * f[:, 0]
    bot = h(a, b + 1) * (1 - f[:, 0]) + h(a + 1, b + 1) * f[:, 0]
    return top * (1 - f[:, 1]) + bot * f[:, 1]


def _render(scene: object, T_map_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    import open3d as o3d

    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    d_map = d_cam @ T_map_cam[:3, :3].T
    rays = np.hstack([np.broadcast_to(T_map_cam[:3, 3], d_map.shape), d_map]).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))  # type: ignore[attr-defined,call-overload]
    t = ans["t_hit"].numpy().astype(np.float64)
    nrm = ans["primitive_normals"].numpy().astype(np.float64)
    hit = np.isfinite(t)
    p = T_map_cam[:3, 3] + d_map * np.where(hit, t, 0.0)[:, None] - OFFSET
    axis = np.argmax(np.abs(nrm), axis=1)
    uv = np.where(axis[:, None] == 2, p[:, [0, 1]], np.where(axis[:, None] == 1, p[:, [0, 2]], p[:, [1, 2]]))
    # each plane its own pattern (salted by its offset along the normal): no two walls look alike
    plane = np.round(p[np.arange(len(p)), axis] * 4).astype(np.int64) * 8 + axis
    val = 0.5 * _noise(uv, 1.1, plane) + 0.3 * _noise(uv, 0.35, plane + 1) + 0.2 * _noise(uv, 0.12, plane + 2)
    shade = 0.55 + 0.45 * np.abs(nrm @ np.array([0.3, 0.5, 0.81]))
    rgb = np.column_stack([val, 0.8 * val + 0.2 * _noise(uv, 0.5, plane + 3), 0.6 * val + 0.1]) * shade[:, None]
    rgb[~hit] = [0.6, 0.75, 0.95]
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8).reshape(H, W, 3)


def _als(scene: object, rng: np.random.Generator) -> np.ndarray:
    """ALS-like points: oblique downward rays on a 0.6 m grid (roofs, ground and some façade)."""
    import open3d as o3d

    xy = np.stack(np.meshgrid(np.arange(-35, 75, 0.6), np.arange(-35, 35, 0.6)), axis=-1).reshape(-1, 2)
    tilt = rng.uniform(-0.35, 0.35, size=(len(xy), 2))
    d = np.column_stack([tilt, -np.ones(len(xy))])
    o = np.column_stack([xy, np.zeros(len(xy))]) + OFFSET - 400.0 * d
    ans = scene.cast_rays(o3d.core.Tensor(np.hstack([o, d]).astype(np.float32)))  # type: ignore[attr-defined,call-overload]
    t = ans["t_hit"].numpy().astype(np.float64)
    ok = np.isfinite(t)
    return o[ok] + d[ok] * t[ok, None] + rng.normal(0, 0.03, (int(ok.sum()), 3))


def write_street_release(root: Path, seed: int = 3, n_images: int = 12, yaw0: float = 0.25) -> Path:
    """A one-sequence release ``root/town/s1`` in the released layout; returns the release root."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    scene = _scene()
    K = np.array([[250.0, 0, (W - 1) / 2], [0, 250.0, (H - 1) / 2], [0, 0, 1]])
    calib = rf.Calibration(W, H, K, "none", np.zeros(5), T_CAM_LIDAR)
    seq = root / "town" / "s1"
    poses = []
    for i, x in enumerate(np.linspace(2.0, 20.0, n_images)):
        yaw = yaw0 + 0.04 * np.sin(i)  # looking a little left of the street's axis
        c, s = np.cos(yaw), np.sin(yaw)
        T_map_lidar = make_T(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), OFFSET + [x, -2.5 + 0.1 * i, 1.8])
        poses.append(T_map_lidar)
        img = _render(scene, T_map_lidar @ invert_T(T_CAM_LIDAR), K)
        (seq / "images").mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(seq / "images" / f"{i:06d}.jpg", quality=95)
    P = np.asarray(poses)
    rf.write_poses(seq / "poses.txt", P)
    rf.write_times(seq / "times.txt", 100.0 + np.arange(n_images, dtype=float))
    rf.write_positions(seq / "gnss_prior.txt", P[:, :3, 3] + rng.normal(0, 0.3, (n_images, 3)))
    rf.write_calibration(seq / "calib", calib)
    als = _als(scene, rng)
    cls = np.where(als[:, 2] - OFFSET[2] > 0.3, 6, 2).astype(np.uint8)  # roofs and walls: building; else ground
    rf.write_patch(seq / "als_patches" / "patch_3_-2.laz", als, cls)
    rows = [rf.PatchIndexRow(f"{i:06d}.jpg", "patch_3_-2.laz", (350.0, -150.0, 15.0)) for i in range(n_images)]
    rf.write_patch_index(seq / "patch_index.txt", rows)
    return root


# ----------------------------------------------------------------------------------------------
# Protocol (no pycolmap needed)


def test_windows_one_per_spacing_and_bounded() -> None:
    pos = np.column_stack([np.linspace(0.0, 300.0, 601), np.zeros(601), np.zeros(601)])
    w = sfm_icp.select_windows(pos, 100.0, 15.0, 15)
    assert [q for q, _ in w] == [30, 230, 430]  # travel 15, 115, 215 m
    for q, members in w:
        assert q in members and len(members) <= 15
        assert np.all(np.abs(pos[members, 0] - pos[q, 0]) <= 15.0 + 1e-9)
    short = sfm_icp.select_windows(pos[:21], 100.0, 15.0, 15)  # a 10 m drive: one window in the middle
    assert [q for q, _ in short] == [10]
    with pytest.raises(ConfigError, match="must be positive"):
        sfm_icp.select_windows(pos, 0.0, 15.0, 15)


def test_initial_pose_has_the_exact_noise_and_is_seeded_per_key() -> None:
    params = sfm_icp.BaselineParams(init_translation_m=5.0, init_rotation_deg=10.0, seed=4)
    T = make_T(np.eye(3), np.array([10.0, 20.0, 3.0]))
    a = sfm_icp.initial_pose("c/s/000001", T, T_CAM_LIDAR, params)
    b = sfm_icp.initial_pose("c/s/000001", T, T_CAM_LIDAR, params)
    c = sfm_icp.initial_pose("c/s/000002", T, T_CAM_LIDAR, params)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    T_cam = T @ invert_T(T_CAM_LIDAR)
    a_cam = a @ invert_T(T_CAM_LIDAR)
    assert np.linalg.norm(a_cam[:3, 3] - T_cam[:3, 3]) == pytest.approx(5.0)
    cos = (np.trace(T_cam[:3, :3].T @ a_cam[:3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) == pytest.approx(10.0)


def test_metric_scale_recovers_a_known_scale() -> None:
    rng = np.random.default_rng(1)
    centres = rng.normal(size=(8, 3))
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    s, rms = sfm_icp.metric_scale(centres, 3.5 * centres @ R.T + [5, 6, 7])
    assert s == pytest.approx(3.5, rel=1e-6) and rms < 1e-6
    with pytest.raises(RegistrationError, match="coincide"):
        sfm_icp.metric_scale(np.ones((4, 3)), rng.normal(size=(4, 3)))


def test_submission_reads_back_with_the_benchmark_reader() -> None:
    T = make_T(np.eye(3), np.array([1.0, -0.0, 2.0]))
    r = sfm_icp.WindowResult("town/s1/000003", "000003.jpg", ["000003.jpg"], "ok", T, T)
    got = rf.parse_keyed_poses(sfm_icp.format_submission([r]).encode(), "sub.txt")
    np.testing.assert_allclose(got["town/s1/000003"], T)


def test_without_pycolmap_the_module_imports_and_names_the_package(monkeypatch: pytest.MonkeyPatch,
                                                                     tmp_path: Path) -> None:
    import importlib
    import sys

    monkeypatch.setitem(sys.modules, "pycolmap", None)  # makes `import pycolmap` raise ImportError
    mod = importlib.reload(sfm_icp)
    assert not mod.is_available()
    with pytest.raises(RegistrationError, match="pip install pycolmap"):
        mod.run_release(tmp_path, tmp_path / "out.txt")


def test_release_without_sequences_is_refused(tmp_path: Path) -> None:
    if not sfm_icp.is_available():
        pytest.skip("pycolmap not installed")
    with pytest.raises(ReleaseError, match="no sequence folders"):
        sfm_icp.run_release(tmp_path, tmp_path / "out.txt")


# ----------------------------------------------------------------------------------------------
# The method on a tiny window


@pytest.fixture(scope="module")
def street(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_street_release(tmp_path_factory.mktemp("sfm") / "release")


def test_sfm_registers_the_window_and_gicp_beats_the_initial_pose(street: Path, tmp_path: Path) -> None:
    if not sfm_icp.is_available():
        pytest.skip("pycolmap not installed")
    params = sfm_icp.BaselineParams(window_radius_m=15.0, max_window_images=12, seed=0)
    report = sfm_icp.run_release(street, tmp_path / "fine.txt", params)
    assert len(report.windows) == 1
    w = report.windows[0]
    assert w.status == "ok", w.message
    assert w.n_registered >= 10  # of 12 images
    gt = rf.read_poses(street / "town" / "s1" / "poses.txt")[int(w.query_image[:6])]
    rre0, rte0 = pose_errors(gt, w.T_map_lidar_init)
    rre, rte = pose_errors(gt, w.T_map_lidar_est)
    assert rte < rte0 / 2 and rre < rre0 / 2, (rre0, rte0, rre, rte)
    sub = rf.read_keyed_poses(tmp_path / "fine.txt")
    np.testing.assert_allclose(sub[w.key], w.T_map_lidar_est, atol=1e-6)
    assert report.score is not None
    assert report.score["per_region"]["town"]["rte_m"]["mean"] == pytest.approx(rte)
    table = sfm_icp.format_table(report)
    assert "als_depth" in table and "initial" in table and "100%" in table, table
    assert report.success_rate == 1.0 and w.scale_initial > 0 and w.icp_inlier_ratio >= 0.15
    assert 0.3 <= w.camera_height_m <= 5.0  # the street's camera rides 2 m above the ground


def test_a_window_without_texture_keeps_its_initial_pose_and_is_flagged(street: Path, tmp_path: Path) -> None:
    if not sfm_icp.is_available():
        pytest.skip("pycolmap not installed")
    import shutil

    from PIL import Image

    flat = tmp_path / "flat"
    shutil.copytree(street, flat)
    for p in (flat / "town" / "s1" / "images").iterdir():
        Image.new("RGB", (W, H), (128, 128, 128)).save(p, quality=95)
    report = sfm_icp.run_release(flat, tmp_path / "fine.txt", sfm_icp.BaselineParams(max_window_images=12))
    w = report.windows[0]
    assert w.status == "sfm_failed" and w.message
    np.testing.assert_array_equal(w.T_map_lidar_est, w.T_map_lidar_init)
    assert rf.read_keyed_poses(tmp_path / "fine.txt")[w.key] == pytest.approx(w.T_map_lidar_init, abs=1e-6)
    assert report.score_init is not None
    assert report.score is not None
    assert report.score["per_region"]["town"]["rte_m"]["mean"] == pytest.approx(
        report.score_init["per_region"]["town"]["rte_m"]["mean"])


def test_neighbouring_patches_within_the_radius_are_loaded(tmp_path: Path) -> None:
    root = tmp_path / "als_patches"
    for i, x in enumerate((50.0, 150.0, 450.0)):
        rf.write_patch(root / f"p{i}.laz", np.array([[x, 50.0, 0.0], [x + 1, 50.0, 0.0]]), np.full(2, 2, np.uint8))
    centres = {f"p{i}.laz": np.array([x, 50.0, 0.0]) for i, x in enumerate((50.0, 150.0, 450.0))}
    assert sfm_icp._patch_size(centres) == pytest.approx(100.0)
    pts, cls = sfm_icp._load_patches(tmp_path, ["p0.laz"], centres, np.array([90.0, 50.0, 2.0]), 80.0, 100.0)
    assert sorted(set(pts[:, 0].round().tolist())) == [50.0, 51.0, 150.0, 151.0]  # p2 is 310 m away
    assert cls.shape == (4,) and set(cls.tolist()) == {2}


def test_walls_stand_on_the_footprint_edges_from_the_ground_to_the_roof() -> None:
    """A 10 m x 6 m building 12 m high on flat ground at z = 3: wall columns on its outline only."""
    g = np.stack(np.meshgrid(np.arange(-20, 20, 0.5), np.arange(-20, 20, 0.5)), -1).reshape(-1, 2)
    inside = (np.abs(g[:, 0]) < 5) & (np.abs(g[:, 1]) < 3)
    als = np.column_stack([g, np.where(inside, 15.0, 3.0)])
    cls = np.where(inside, 6, 2).astype(np.uint8)
    out = sfm_icp.facade_target(als, cls, 0.5)
    np.testing.assert_array_equal(out[: len(als)], als)
    walls = out[len(als):]
    assert len(walls) > 0
    assert walls[:, 2].min() == pytest.approx(3.25) and walls[:, 2].max() <= 15.0
    # on the outline: within one cell of the footprint's border, never in the open or the crop's edge
    edge = np.minimum(np.abs(np.abs(walls[:, 0]) - 5), np.abs(np.abs(walls[:, 1]) - 3))
    assert edge.max() <= 0.75 and np.all(np.abs(walls[:, :2]).max(axis=1) < 6)
    # an unclassified ALS has no footprint: returned as it is
    assert sfm_icp.facade_target(als, None).shape == als.shape
    assert sfm_icp.facade_target(als, np.ones(len(als), np.uint8)).shape == als.shape


def test_depth_scale_recovers_the_scale_of_a_cloud_seen_from_its_pose() -> None:
    rng = np.random.default_rng(4)
    K = np.array([[200.0, 0, 159.5], [0, 200.0, 119.5], [0, 0, 1]])
    calib = rf.Calibration(320, 240, K, "none", np.zeros(5), np.eye(4))
    T_map_cam = make_T(np.eye(3), np.array([100.0, 50.0, 2.0]))
    cam = np.column_stack([rng.uniform(-20, 20, 4000), rng.uniform(-10, 10, 4000), rng.uniform(5, 60, 4000)])
    als = cam + T_map_cam[:3, 3]
    assert sfm_icp.depth_scale(cam / 3.0, T_map_cam, als, calib) == pytest.approx(3.0)
    # the ALS behind the camera: no cell seen by both, no scale
    assert np.isnan(sfm_icp.depth_scale(cam / 3.0, T_map_cam, cam * [1, 1, -1] + T_map_cam[:3, 3], calib))


def test_choose_fit_holds_the_camera_height_and_keeps_the_initial_pose_on_a_failed_check() -> None:
    """The best agreeing start wins; held to the drive's camera height, a start standing the camera
    too high loses; a winner beyond the correction limit is reported failed, the initial pose kept."""
    params = sfm_icp.BaselineParams()
    T_init = make_T(np.eye(3), np.array([10.0, 0.0, 2.0])) @ T_CAM_LIDAR
    T_cam_init = T_init @ invert_T(T_CAM_LIDAR)

    def fit(dx: float, agreement: float, height: float) -> sfm_icp.AlsFit:
        return sfm_icp.AlsFit(make_T(np.eye(3), T_cam_init[:3, 3] + [dx, 0.0, 0.0]), 2.5, agreement,
                              scale_initial=2.4, camera_height_m=height)

    res = sfm_icp.WindowResult("c/s/000001", "000001.jpg", [], "ok", T_init, T_init.copy())
    res.fits = [fit(3.0, 0.6, 3.4), fit(1.0, 0.5, 2.0)]
    sfm_icp.choose_fit(res, T_CAM_LIDAR, params)
    assert res.status == "ok" and res.camera_height_m == 3.4
    np.testing.assert_allclose(res.T_map_lidar_est, res.fits[0].T_map_cam @ T_CAM_LIDAR)
    sfm_icp.choose_fit(res, T_CAM_LIDAR, params, camera_height_ref_m=1.9)
    assert res.status == "ok" and res.camera_height_m == 2.0 and res.camera_height_ref_m == 1.9
    np.testing.assert_allclose(res.T_map_lidar_est, res.fits[1].T_map_cam @ T_CAM_LIDAR)
    res.fits = [fit(3.0, 0.6, 3.4)]  # no start near the drive's height
    sfm_icp.choose_fit(res, T_CAM_LIDAR, params, camera_height_ref_m=1.9)
    assert res.status == "icp_failed" and "drive's camera height" in res.message
    np.testing.assert_array_equal(res.T_map_lidar_est, T_init)
    res.fits = [fit(40.0, 0.9, 2.0)]  # 40 m from the initial pose: beyond three times the protocol's 5 m
    sfm_icp.choose_fit(res, T_CAM_LIDAR, params)
    assert res.status == "icp_failed" and "beyond 15.0 m" in res.message
    np.testing.assert_array_equal(res.T_map_lidar_est, T_init)
    assert res.T_map_lidar_fit is not None  # what the check held back stays in the report
    res.fits = [fit(1.0, 0.05, 2.0)]
    sfm_icp.choose_fit(res, T_CAM_LIDAR, params)
    assert res.status == "icp_failed" and "agreement 0.050 below 0.15" in res.message


def test_the_command_line_baseline_is_scored_over_the_protocol_windows(street: Path, tmp_path: Path) -> None:
    """`bench fine-baseline` writes one pose a protocol window; `bench fine` scores that file as the
    protocol's query set, without --allow-partial, with the recall beside the means."""
    if not sfm_icp.is_available():
        pytest.skip("pycolmap not installed")
    from typer.testing import CliRunner

    from agloc.cli import app

    runner = CliRunner()
    out = runner.invoke(app, ["bench", "fine-baseline", "--release", str(street), "--out", str(tmp_path / "f.txt")])
    assert out.exit_code == 0, out.output
    assert "success" in out.output and "initial" in out.output and "--split all" in out.output
    assert len(rf.read_keyed_poses(tmp_path / "f.txt")) == 1
    out = runner.invoke(app, ["bench", "fine", "--release", str(street), "--poses", str(tmp_path / "f.txt"),
                              "--split", "all"])
    assert out.exit_code == 0, out.output
    assert "1/1 protocol-window queries scored" in out.output and "recall" in out.output
