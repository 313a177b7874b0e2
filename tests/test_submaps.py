"""Submaps: cutting with overlap, aggregation in the anchor frame, labels, content-addressed cache."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from _scene_frontend import Drive, SpinningLidar, Street, make_street, simulate_scan
from shapely.geometry import Point

from agloc.config import SubmapParams
from agloc.errors import AglocError
from agloc.frontend.odometry import OdometryResult
from agloc.frontend.submaps import _cut, build_submaps, load_submap_points
from agloc.io.atomic import save_npz_atomic
from agloc.trajectory import Trajectory, invert_T, transform_points

LIDAR = SpinningLidar(columns=256)


@pytest.fixture(scope="module")
def street() -> Street:
    return make_street(seed=21, grade=0.05, grade_start_m=30.0)


@pytest.fixture(scope="module")
def odom(street: Street, tmp_path_factory: pytest.TempPathFactory) -> OdometryResult:
    """Keyframes every 2 m over about 70 m at the true poses, clouds deskewed exactly, truth ground labels."""
    drive = Drive(street, speed_m_s=10.0)
    rng = np.random.default_rng(7)
    kdir = tmp_path_factory.mktemp("kf")
    stamps = np.arange(0.0, 7.0, 0.2)
    paths = []
    for k, t in enumerate(stamps):
        scan, ground = simulate_scan(street, drive, float(t), LIDAR, rng)
        T_s_t = invert_T(drive.poses(np.array([t]))[0]) @ drive.poses(t + scan.time_offset)
        pts = np.einsum("nij,nj->ni", T_s_t[:, :3, :3], scan.points_lidar.astype(np.float64)) + T_s_t[:, :3, 3]
        path = kdir / f"keyframe_{k:06d}.npz"
        save_npz_atomic(path, points_lidar=pts.astype(np.float32), ground=ground)
        paths.append(path)
    traj = drive.trajectory(stamps)
    return OdometryResult(traj, [], paths, {})


def test_cut_windows_overlap_and_cover() -> None:
    dist = np.arange(0.0, 101.0, 1.0)
    w = _cut(dist, 40.0, 10.0)
    starts = [dist[i[0]] for i in w]
    assert starts == [0.0, 30.0, 60.0]
    assert all(dist[i[-1]] - dist[i[0]] == 40.0 for i in w)
    assert w[-1][-1] == 100  # the last one is stretched back to end at the sequence's end
    covered = np.unique(np.concatenate(w))
    np.testing.assert_array_equal(covered, np.arange(101))
    assert len(np.intersect1d(w[0], w[1])) == 11  # 10 m of 1 m keyframes, ends included
    assert len(_cut(dist[:20], 40.0, 10.0)) == 1
    # the end submaps: half a window at each end, around the full ones
    e = _cut(dist, 40.0, 10.0, ends=True)
    assert len(e) == len(w) + 2 and all(np.array_equal(a, b) for a, b in zip(e[1:-1], w, strict=True))
    assert (dist[e[0][0]], dist[e[0][-1]]) == (0.0, 20.0) and (dist[e[-1][0]], dist[e[-1][-1]]) == (80.0, 100.0)
    assert len(_cut(dist[:20], 40.0, 10.0, ends=True)) == 1


def test_submaps_lengths_overlap_and_anchor(odom: OdometryResult, tmp_path: Path) -> None:
    params = SubmapParams(length_m=30.0, overlap_m=10.0, voxel_size_m=0.2)
    subs = build_submaps(odom, params, tmp_path)
    assert len(subs) >= 3
    dist = odom.keyframes.distances()
    assert 13.0 <= subs[0].length_m <= 17.0 and 13.0 <= subs[-1].length_m <= 17.0  # the end submaps
    assert subs[0].keyframes[0] == 0 and subs[-1].keyframes[-1] == len(dist) - 1
    for k, s in enumerate(subs):
        assert s.keyframes == sorted(s.keyframes)
        assert s.anchor in s.keyframes
        assert k in (0, len(subs) - 1) or 28.0 <= s.length_m <= 32.0
        mid = 0.5 * (dist[s.keyframes[0]] + dist[s.keyframes[-1]])
        assert abs(dist[s.anchor] - mid) <= 2.1
        np.testing.assert_allclose(s.T_map_anchor, odom.keyframes.poses[s.anchor])
        assert s.footprint.contains(Point(odom.keyframes.positions[s.anchor, :2]))
    for a, b in zip(subs[:-1], subs[1:], strict=True):
        assert set(a.keyframes) & set(b.keyframes)  # overlap


def test_submap_points_lie_on_the_scene_in_anchor_frame(odom: OdometryResult, street: Street,
                                                        tmp_path: Path) -> None:
    subs = build_submaps(odom, SubmapParams(length_m=30.0, overlap_m=10.0, voxel_size_m=0.2), tmp_path)
    s = subs[1]
    pts, ground = load_submap_points(s)
    assert pts.dtype == np.float32 and ground.dtype == bool and len(pts) == len(ground)
    # voxelized: far fewer points than the keyframes hold together
    raw = sum(len(np.load(odom.keyframe_clouds[j])["ground"]) for j in s.keyframes)
    assert len(pts) < 0.5 * raw
    pw = transform_points(s.T_map_anchor, pts.astype(np.float64)).astype(np.float32)
    d = street.scene.compute_distance(o3d.core.Tensor.from_numpy(np.ascontiguousarray(pw))).numpy()
    assert np.median(d) < 0.05
    # ground points lie on the ground surface, non-ground mostly above it
    gz = street.ground_height(pw[:, 0], pw[:, 1])
    assert np.abs(pw[ground, 2] - gz[ground]).max() < 0.3
    assert 0.2 < ground.mean() < 0.8
    with np.load(s.path) as z:
        np.testing.assert_array_equal(z["keyframes"], s.keyframes)


def test_cache_hit_on_second_build_and_miss_on_changed_input(odom: OdometryResult, tmp_path: Path) -> None:
    params = SubmapParams(length_m=30.0, overlap_m=10.0, voxel_size_m=0.2)
    first = build_submaps(odom, params, tmp_path)
    assert not any(s.from_cache for s in first)
    mtimes = {s.path: os.stat(s.path).st_mtime_ns for s in first}
    second = build_submaps(odom, params, tmp_path)
    assert all(s.from_cache for s in second)
    assert [s.path for s in second] == [s.path for s in first]
    assert {s.path: os.stat(s.path).st_mtime_ns for s in second} == mtimes
    assert [s.footprint.area for s in second] == pytest.approx([s.footprint.area for s in first])
    # another voxel size, or a moved keyframe, is another content address
    other = build_submaps(odom, SubmapParams(length_m=30.0, overlap_m=10.0, voxel_size_m=0.3), tmp_path)
    assert not set(s.path for s in other) & set(mtimes)
    poses = odom.keyframes.poses.copy()
    poses[2, 0, 3] += 0.05
    moved = OdometryResult(Trajectory(odom.keyframes.stamps, poses), [], odom.keyframe_clouds, {})
    m = build_submaps(moved, params, tmp_path)
    assert m[0].path != first[0].path and not m[0].from_cache
    assert m[-1].path == first[-1].path  # keyframe 2 is only in the first submap


def test_errors(odom: OdometryResult, tmp_path: Path) -> None:
    no_clouds = OdometryResult(odom.keyframes, [], [], {})
    with pytest.raises(AglocError, match="keyframe_dir"):
        build_submaps(no_clouds, SubmapParams(), tmp_path)
    missing = OdometryResult(odom.keyframes, [], [tmp_path / "nope.npz"] * len(odom.keyframes), {})
    with pytest.raises(AglocError, match="nope.npz"):
        build_submaps(missing, SubmapParams(), tmp_path)
    with pytest.raises(ValueError, match="overlap_m must be smaller"):
        SubmapParams(length_m=10.0, overlap_m=10.0)


def test_a_footprint_is_one_polygon_where_geos_buffers_the_track_into_pieces() -> None:
    """The last four track points of a submap of a 1 km synthetic drive (seed 10): two of them 2 mm apart,
    and GEOS buffers the line into a MultiPolygon (the footprint failed with "'MultiPolygon' object is not
    iterable"). The footprint is the buffer's real part."""
    from shapely.geometry import LineString

    from agloc.frontend.submaps import _footprint

    track = np.array([[403.17164, -214.158941], [404.172191, -214.152201],
                      [404.486799, -214.151071], [404.489094, -214.150774]])
    assert LineString(track).buffer(40.0).geom_type == "MultiPolygon"  # the GEOS artefact, still there
    rng = np.random.default_rng(3)
    points = track[0] + rng.uniform(-30, 30, size=(500, 2))
    zone_m2 = max(g.area for g in LineString(track).buffer(40.0).geoms)
    for pts in (points, points[:2]):  # the hull clipped to the zone, and the zone itself (< 3 points)
        fp = _footprint(pts, track, 40.0)
        assert fp.geom_type == "Polygon" and fp.is_valid and 0 < fp.area <= zone_m2 + 1e-6
    assert _footprint(points[:2], track, 40.0).area == pytest.approx(zone_m2)


def test_voxel_centroids_are_open3d_voxel_down_sample_s() -> None:
    """The submaps' voxelization (small_gicp, for speed) keeps Open3D's cells and centroids, so a
    submap holds the points it held with Open3D's voxel_down_sample, in another order."""
    import open3d as o3d

    from agloc.frontend.submaps import _voxelize

    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.uniform([-30, -20, -2], [30, 20, 8], (60_000, 3)),
                          np.repeat(rng.uniform(-5, 5, (300, 3)), 20, axis=0)])  # many points per cell too
    for voxel in (0.2, 0.5):
        got = _voxelize(pts, voxel)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        want = np.asarray(pc.voxel_down_sample(voxel).points)
        origin = pts.min(axis=0) - 0.5 * voxel

        def by_cell(x: np.ndarray, origin: np.ndarray = origin, voxel: float = voxel) -> np.ndarray:
            ijk = np.floor((x - origin) / voxel).astype(np.int64)
            return x[np.lexsort(ijk.T[::-1])]

        assert got.shape == want.shape
        np.testing.assert_allclose(by_cell(got), by_cell(want), rtol=0, atol=1e-9)
    assert _voxelize(np.zeros((0, 3)), 0.2).shape == (0, 3)
