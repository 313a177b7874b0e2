"""The per-sequence release tree: sampling, ALS patches, pairing, calibration, determinism, splits."""

from __future__ import annotations

import shutil
from collections import Counter

import numpy as np
import pytest
from _release_scene import boxes_als, build_release, drive, images_for, tiny_city

from agloc.errors import ReleaseError
from agloc.io import release_files as rf
from agloc.release.package import (
    map_crs_wkt2,
    package_sequence,
    pair_by_view,
    release_calibration,
    select_image_stamps,
    voxel_downsample,
    voxel_downsample_cloud,
)
from agloc.release.projection import project_points
from agloc.trajectory import Trajectory, invert_T


def test_select_image_stamps_spacing_and_stops():
    traj = drive()
    idx = select_image_stamps(traj, 2.0)
    d = traj.distances()[idx]
    assert idx[0] == 0 and np.all(np.diff(idx) > 0)
    assert np.all(np.diff(d) >= 2.0 - 1e-9) and np.all(np.diff(d) < 2.6)
    stop = np.nonzero(np.isclose(traj.positions[:, 0], 20.0))[0]  # the 1 s stop at x = 20 m
    assert len(set(idx.tolist()) & set(stop.tolist())) <= 1
    assert len(idx) == 21  # 40 m of travel at one frame per 2 m, plus the first
    with pytest.raises(ReleaseError, match="positive"):
        select_image_stamps(traj, 0.0)


def test_voxel_downsample_centroid_and_majority_class():
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [0.2, 0.2, 0.4], [1.2, 0.1, 0.1]])
    cls = np.array([2, 6, 6, 1])
    out, ocls = voxel_downsample(pts, cls, 0.5)
    assert len(out) == 2
    assert np.allclose(out[0], pts[:3].mean(axis=0)) and ocls[0] == 6
    assert np.allclose(out[1], pts[3]) and ocls[1] == 1


def test_tree_layout_counts_and_pairing(release):
    seq = release / "testcity" / "loop1"
    poses = rf.read_poses(seq / "poses.txt")
    rows = rf.read_patch_index(seq / "patch_index.txt")
    images = sorted(p.name for p in (seq / "images").iterdir())
    assert len(poses) == len(rows) == len(images) == len(rf.read_times(seq / "times.txt")) == 21
    assert [r.image for r in rows] == images == [f"{i:06d}.jpg" for i in range(21)]
    for r in rows:
        # the patch covers its 20 m cell, whose centre patch_index records
        pts, _ = rf.read_patch(seq / "als_patches" / r.patch)
        assert pts[:, 0].min() >= r.center[0] - 10 and pts[:, 0].max() < r.center[0] + 10
        assert pts[:, 1].min() >= r.center[1] - 10 and pts[:, 1].max() < r.center[1] + 10
    assert (seq / "projections" / "contact_sheet.jpg").is_file()
    assert len(list((seq / "projections").glob("0*.jpg"))) == 3
    assert len(rf.read_positions(seq / "gnss_prior.txt")) == 21


def test_als_patches_at_release_resolution(release):
    seq = release / "testcity" / "loop1"
    pts, _ = rf.read_patch(next((seq / "als_patches").glob("*.las")))
    vox = np.floor(pts / 0.5).astype(int)
    assert len(np.unique(vox, axis=0)) >= 0.95 * len(pts)  # about one point per 0.5 m voxel


def test_intrinsics_scaled_with_the_images():
    city = tiny_city()
    cal = release_calibration(city)
    cam = city.sensors.camera
    assert (cal.width, cal.height) == (48, 32)
    assert np.isclose(cal.K[0, 0], cam.fx * 0.5) and np.isclose(cal.K[0, 2], (cam.cx + 0.5) * 0.5 - 0.5)


def test_same_inputs_same_manifest(tmp_path, release):
    other = build_release(tmp_path)
    assert (other / "MANIFEST.sha256").read_bytes() == (release / "MANIFEST.sha256").read_bytes()


def _package(tmp_path, city, traj, images, als, cls, **kw):
    return package_sequence(tmp_path, city=city, sequence="loop1", lidar_poses=traj, sigmas=None, images=images,
                            als_points_enu=als, als_classification=cls, gnss_prior_enu=None, **kw)


def test_images_without_als_are_left_out_and_counted(tmp_path, rng):
    city = tiny_city()
    full = drive()
    idx = select_image_stamps(full, 2.0)
    traj = Trajectory(full.stamps[idx], full.poses[idx])
    als, cls = boxes_als(rng)
    keep = als[:, 0] < 20.0  # no ALS beyond x = 20 m
    s = _package(tmp_path, city, traj, [images_for(full, rng)[i] for i in idx], als[keep], cls[keep],
                 sample_projections=0)
    assert s.n_skipped_no_als > 0 and s.n_images + s.n_skipped_no_als == len(idx)
    assert not (tmp_path / "testcity" / "loop1" / "poses_sigma.txt").exists()


def test_bad_inputs_refused_and_previous_tree_kept(tmp_path, rng):
    city = tiny_city()
    full = drive()
    idx = select_image_stamps(full, 4.0)
    traj = Trajectory(full.stamps[idx], full.poses[idx])
    als, cls = boxes_als(rng)
    imgs = [images_for(full, rng)[i] for i in idx]
    _package(tmp_path, city, traj, imgs, als, cls, sample_projections=0)
    before = (tmp_path / "testcity" / "loop1" / "poses.txt").read_bytes()
    shifted = [type(f)(f.stamp + 0.05, f.image) for f in imgs]
    with pytest.raises(ReleaseError, match="same order"):
        _package(tmp_path, city, traj, shifted, als, cls)
    with pytest.raises(ReleaseError, match="camera calibration is for"):
        _package(tmp_path, city, traj, [type(f)(f.stamp, f.image[:10]) for f in imgs], als, cls)
    with pytest.raises(ReleaseError, match="images for"):
        _package(tmp_path, city, traj, imgs[:-1], als, cls)
    assert (tmp_path / "testcity" / "loop1" / "poses.txt").read_bytes() == before
    assert not [p for p in (tmp_path / "testcity").iterdir() if p.name.startswith(".")]
    with pytest.raises(ReleaseError, match="no image sees or lies over ALS"):
        _package(tmp_path, city, traj, imgs, als + 1000.0, cls)


def test_release_copy_still_verifies(tmp_path, release):
    from agloc.release.tree import verify_release

    dst = tmp_path / "copy"
    shutil.copytree(release, dst)
    assert verify_release(dst).ok


def _released_cloud():
    """The tiny release's downsampled ALS (what the patches are cut from), recomputed."""
    from _release_scene import als_attributes

    als, cls = boxes_als(np.random.default_rng(7))
    inten, ret, nret = als_attributes(len(als))
    return als, cls, voxel_downsample_cloud(als, cls, 0.5, intensity=inten, return_number=ret, number_of_returns=nret)


def test_each_image_paired_with_the_patch_it_sees_most_of(release):
    """Brute force over every cell: the paired patch holds the most ALS points in the view (60 m)."""
    seq = release / "testcity" / "loop1"
    poses = rf.read_poses(seq / "poses.txt")
    rows = rf.read_patch_index(seq / "patch_index.txt")
    calib = rf.read_calibration(seq / "calib")
    _, _, cloud = _released_cloud()
    cells = np.floor(cloud.points[:, :2] / 20.0).astype(int)
    cam_cells = np.floor((poses @ invert_T(calib.T_cam_lidar))[:, :2, 3] / 20.0).astype(int)
    off_camera = 0
    for k, (T, r) in enumerate(zip(poses, rows, strict=True)):
        cam = (T @ invert_T(calib.T_cam_lidar))[:3, 3]
        near = np.linalg.norm(cloud.points - cam, axis=1) <= 60.0
        _, _, idx = project_points(cloud.points[near], T, calib.T_cam_lidar, calib.K, calib.distortion,
                                   calib.width, calib.height)
        seen = cells[np.nonzero(near)[0][idx]]
        counts = {tuple(c): int(n) for c, n in zip(*np.unique(seen, axis=0, return_counts=True), strict=True)}
        i, j = (int(v) for v in r.patch[len("patch_"):-len(".las")].split("_"))
        assert counts[(i, j)] == max(counts.values()), (k, counts, r.patch)
        off_camera += (i, j) != tuple(cam_cells[k])
    # the camera looks along the drive, so most images see the next cell more than their own
    assert off_camera > 0
    doc = __import__("json").loads((release / "release.json").read_text())
    assert doc["sequences"][0]["n_paired_off_camera_cell"] == off_camera
    assert doc["sequences"][0]["pairing_range_m"] == 60.0


def test_street_along_a_patch_boundary_pairs_with_the_patch_in_view(rng):
    """A camera just south of the y = 0 boundary looking north sees the northern patch only."""
    from agloc.trajectory import make_T

    city = tiny_city()
    calib = release_calibration(city)
    # ground and a façade north of the camera, all in cell (0, 0); nothing in cell (0, -1) in view
    pts = np.column_stack([rng.uniform(0, 20, 4000), rng.uniform(0.0, 19.9, 4000), rng.uniform(0, 6, 4000)])
    # camera at y = -0.5 (cell (0, -1)) looking north (+y): optical axis z_cam = +y_map
    R_map_cam = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1.0, 0]])
    T_map_cam = make_T(R_map_cam, np.array([10.0, -0.5, 1.5]))
    T_map_lidar = T_map_cam @ calib.T_cam_lidar
    cells, in_view, in_cell = pair_by_view(T_map_lidar[None], calib, pts, 20.0, 60.0)
    assert tuple(cells[0]) == (0, 0) and in_view[0] > 100 and in_cell[0] == in_view[0]
    # looking south instead, nothing is in view: the fallback is the cell under the camera
    R_south = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1.0, 0]])
    T_south = make_T(R_south, np.array([10.0, -0.5, 1.5])) @ calib.T_cam_lidar
    cells, in_view, _ = pair_by_view(T_south[None], calib, pts, 20.0, 60.0)
    assert tuple(cells[0]) == (0, -1) and in_view[0] == 0


def test_patches_keep_source_attributes_and_carry_the_map_crs(release):
    from pyproj import CRS, Transformer

    from agloc.geo import frame_from_config

    seq = release / "testcity" / "loop1"
    _, _, cloud = _released_cloud()
    city = tiny_city()
    for path in sorted((seq / "als_patches").glob("*.las")):
        pp = rf.read_patch_points(path)
        # each patch point is one released voxel point, with its attributes
        lookup = {tuple(np.round(p, 3)): i for i, p in enumerate(cloud.points)}
        idx = np.array([lookup[tuple(np.round(p, 3))] for p in pp.points])
        assert np.array_equal(pp.classification, cloud.classification[idx])
        assert np.array_equal(pp.intensity, cloud.intensity[idx]) and pp.intensity.max() > 0
        assert np.array_equal(pp.return_number, cloud.return_number[idx]) and pp.return_number.min() >= 1
        assert np.array_equal(pp.number_of_returns, cloud.number_of_returns[idx])
        assert pp.crs_wkt == map_crs_wkt2(city)
    import laspy

    las = laspy.read(path)
    assert las.header.version.minor == 4 and las.header.point_format.id == 6
    assert las.header.global_encoding.wkt and las.header.parse_crs() is not None
    # PROJ takes the patch to geodetic coordinates exactly as agloc's own ENU -> geodetic does
    frame = frame_from_config(city.enu_origin)
    t = Transformer.from_crs(CRS.from_wkt(pp.crs_wkt), "EPSG:4979", always_xy=True)
    lon, lat, h = t.transform(pp.points[:, 0], pp.points[:, 1], pp.points[:, 2])
    ref = frame.enu_to_geodetic(pp.points)
    north_m = np.radians(lat - ref[:, 0]) * 6.378e6
    east_m = np.radians(lon - ref[:, 1]) * 6.378e6 * np.cos(np.radians(ref[:, 0]))
    assert np.abs(north_m).max() <= 1e-3 and np.abs(east_m).max() <= 1e-3 and np.abs(h - ref[:, 2]).max() <= 1e-3
    # far from the origin too (5 km), where a flat approximation would be metres off
    far = np.array([[5000.0, -4000.0, 120.0]])
    lon, lat, h = t.transform(far[:, 0], far[:, 1], far[:, 2])
    assert np.abs(frame.geodetic_to_enu(lat, lon, h) - far).max() <= 1e-3


def test_laz_patches_keep_attributes(tmp_path, rng):
    from agloc.config import city_from_dict

    d = tiny_city().model_dump(mode="json")
    d["processing"]["packaging"]["patch_format"] = "laz"
    city = city_from_dict(d, where="laz-city")
    full = drive()
    idx = select_image_stamps(full, 4.0)
    traj = Trajectory(full.stamps[idx], full.poses[idx])
    als, cls = boxes_als(rng)
    inten = np.arange(len(als)) % 1000
    s = package_sequence(tmp_path, city=city, sequence="loop1", lidar_poses=traj, sigmas=None,
                         images=[images_for(full, rng)[i] for i in idx], als_points_enu=als, als_classification=cls,
                         gnss_prior_enu=None, sample_projections=0, als_intensity=inten,
                         als_return_number=np.ones(len(als)), als_number_of_returns=np.full(len(als), 2))
    assert s.patch_format == "laz"
    pp = rf.read_patch_points(next((tmp_path / "testcity" / "loop1" / "als_patches").glob("*.laz")))
    assert pp.intensity.max() > 0 and set(pp.return_number.tolist()) == {1}
    assert set(pp.number_of_returns.tolist()) == {2} and pp.crs_wkt == map_crs_wkt2(city)


def test_voxel_attributes_mean_intensity_and_representative_returns():
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [0.2, 0.2, 0.25], [1.2, 0.1, 0.1]])
    cls = np.array([2, 6, 6, 1])
    v = voxel_downsample_cloud(pts, cls, 0.5, intensity=np.array([10, 20, 40, 7]),
                               return_number=np.array([1, 2, 1, 3]), number_of_returns=np.array([1, 2, 3, 3]))
    assert v.intensity.tolist() == [23, 7]  # mean of 10, 20, 40 (rounded); the lone point's own
    # the class-6 point nearest the centroid (0.2, 0.2, 0.217) is the third: its return numbers
    assert v.return_number.tolist() == [1, 3] and v.number_of_returns.tolist() == [3, 3]
    with pytest.raises(ReleaseError, match="intensity needs shape"):
        voxel_downsample_cloud(pts, cls, 0.5, intensity=np.zeros(3))


def test_camera_pose_files_match_poses_and_calibration(release):
    seq = release / "testcity" / "loop2"
    poses = rf.read_poses(seq / "poses.txt")
    calib = rf.read_calibration(seq / "calib")
    want = poses @ invert_T(calib.T_cam_lidar)
    t, tum = rf.read_poses_tum(seq / "poses_cam.tum")
    kitti = rf.read_poses_kitti(seq / "poses_cam_kitti.txt")
    assert np.allclose(t, rf.read_times(seq / "times.txt"), atol=1e-9)
    assert np.allclose(tum, want, atol=1e-8) and np.allclose(kitti, want, atol=1e-8)
    # the camera looks where the LiDAR's x axis points (the drive direction): z_cam ~ x_lidar
    assert np.all(np.einsum("ni,ni->n", want[:, :3, 2], poses[:, :3, 0]) > 0.9)


def _evo_stats(cmd: list[str], home) -> dict:
    """Run an evo command line with --save_results and return its stats.json."""
    import json
    import os
    import subprocess
    import sys
    import zipfile
    from pathlib import Path

    out = Path(home) / f"res{len(list(Path(home).glob('res*.zip')))}.zip"
    exe = Path(sys.executable).parent / cmd[0]
    env = {**os.environ, "HOME": str(home), "MPLBACKEND": "Agg"}  # evo keeps its settings under ~/.evo
    res = subprocess.run([str(exe), *cmd[1:], "--save_results", str(out), "--no_warnings"], capture_output=True,
                         text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    with zipfile.ZipFile(out) as z:
        return json.loads(z.read("stats.json"))


def test_evo_reads_the_camera_pose_files_and_agrees_with_agloc(release, tmp_path):
    """evo_ape on poses_cam.tum (and the KITTI file) against a truth folder in the synthetic truth's
    layout gives the errors agloc computes: the rotation agloc reports, the camera positions."""
    pytest.importorskip("evo")
    from scipy.spatial.transform import Rotation

    from agloc.bench.evaluation import evaluate, evaluate_release_sequence

    seq = release / "testcity" / "loop2"
    stamps = rf.read_times(seq / "times.txt")
    T_est = rf.read_poses(seq / "poses.txt")
    T_cam_lidar = rf.read_calibration(seq / "calib").T_cam_lidar
    r = np.random.default_rng(5)
    dR = Rotation.from_rotvec(r.normal(0, np.radians(0.4), (len(stamps), 3))).as_matrix()
    dT = np.tile(np.eye(4), (len(stamps), 1, 1))
    dT[:, :3, :3] = dR
    dT[:, :3, 3] = r.normal(0, 0.05, (len(stamps), 3))
    T_true = T_est @ dT  # the truth the release is wrong against
    truth = tmp_path / "truth" / "loop2"
    truth.mkdir(parents=True)
    # truth at the image stamps, in the synthetic truth's files (agloc synth writes it at every camera frame)
    Trajectory(stamps, T_true, "lidar").save_tum(truth / "T_map_lidar.tum")
    Trajectory(stamps, T_true @ invert_T(T_cam_lidar), "camera").save_tum(truth / "T_map_camera.tum")

    agloc_lidar = evaluate_release_sequence(seq, tmp_path / "truth")  # what agloc reports
    ref_cam = Trajectory.load_tum(truth / "T_map_camera.tum", frame="camera")
    agloc_cam = evaluate(Trajectory(stamps, T_est @ invert_T(T_cam_lidar), "camera"), ref_cam)

    ape_t = _evo_stats(["evo_ape", "tum", str(truth / "T_map_camera.tum"), str(seq / "poses_cam.tum")], tmp_path)
    ape_r = _evo_stats(["evo_ape", "tum", str(truth / "T_map_camera.tum"), str(seq / "poses_cam.tum"),
                        "-r", "angle_deg"], tmp_path)
    for stat in ("mean", "rmse", "max", "median"):
        assert ape_t[stat] == pytest.approx(agloc_cam["position_error_m"][stat], abs=1e-6)
        # the rotation error of a pose is the same in the camera and the LiDAR frame
        assert ape_r[stat] == pytest.approx(agloc_lidar["rotation_error_deg"][stat], abs=1e-6)
    assert agloc_lidar["n_poses"] == 21 and ape_t["rmse"] > 0.01

    # the KITTI file, through evo's own reader, against the truth in KITTI form
    from evo.core import metrics
    from evo.tools import file_interface

    rf.write_poses_kitti(tmp_path / "truth_kitti.txt", ref_cam.poses)
    ref_k = file_interface.read_kitti_poses_file(str(tmp_path / "truth_kitti.txt"))
    est_k = file_interface.read_kitti_poses_file(str(seq / "poses_cam_kitti.txt"))
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref_k, est_k))
    assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(ape_t["rmse"], abs=1e-6)
    print(f"evo_ape tum: translation rmse {ape_t['rmse']:.6f} m mean {ape_t['mean']:.6f} max {ape_t['max']:.6f}; "
          f"agloc camera rmse {agloc_cam['position_error_m']['rmse']:.6f}; angle rmse {ape_r['rmse']:.6f} deg, "
          f"agloc {agloc_lidar['rotation_error_deg']['rmse']:.6f} deg; agloc LiDAR position rmse "
          f"{agloc_lidar['position_error_m']['rmse']:.6f} m")


@pytest.mark.parametrize("path", ["vote table", "sorted pairs", "stable argsort"])
def test_voxel_downsample_matches_a_per_voxel_reading_with_ties(rng, monkeypatch, path):
    """Centroid, majority class (lowest on ties), mean intensity and the representative's return
    numbers (majority class, nearest the centroid, first in input on ties), voxel by voxel, whichever
    way the implementation takes: a table of class votes or sorted (voxel, class) pairs; the voxel
    codes packed with the input index and sorted, or (an extent too large to pack) a stable argsort."""
    from agloc.release import package

    n = 3000
    pts = np.round(rng.uniform(0, 3, (n, 3)), 1)  # coarse coordinates: duplicate points, equal distances
    cls = rng.integers(0, 4, n).astype(np.uint8)
    if path == "sorted pairs":
        monkeypatch.setattr(package, "_VOTE_TABLE_MAX", 0)
    if path == "stable argsort":  # two far points: 2^18 voxels an axis do not pack with 12 bits of index
        pts[:2] = [[-6e4, -6e4, -6e4], [7e4, 7e4, 7e4]]
        dims = np.ptp(np.floor(pts / 0.5), axis=0) + 1
        assert int(np.prod(dims)).bit_length() + (n - 1).bit_length() > 63
    inten, ret, nret = rng.integers(0, 65535, n), rng.integers(1, 4, n), rng.integers(1, 4, n)
    v = voxel_downsample_cloud(pts, cls, 0.5, intensity=inten, return_number=ret, number_of_returns=nret)
    keys = [tuple(k) for k in np.floor(pts / 0.5).astype(int).tolist()]
    order = sorted(set(keys))
    assert len(v) == len(order)
    ties = 0
    for m, key in enumerate(order):
        idx = [i for i, k in enumerate(keys) if k == key]
        c = pts[idx].mean(axis=0)
        assert np.allclose(v.points[m], c, atol=1e-12)
        votes = np.bincount(cls[idx], minlength=4)
        assert v.classification[m] == int(np.argmax(votes))
        ties += int(np.sum(votes == votes.max()) > 1)
        assert v.intensity[m] == int(np.rint(inten[idx].mean()))
        cand = [i for i in idx if cls[i] == v.classification[m]]
        d2 = [float(np.sum((pts[i] - v.points[m]) ** 2)) for i in cand]
        rep = cand[int(np.argmin(d2))]  # argmin: the first in input among the nearest
        assert (v.return_number[m], v.number_of_returns[m]) == (ret[rep], nret[rep])
    assert ties > 10


def _with_region(city, region_m):
    pk = city.processing.packaging.model_copy(update={"region_m": region_m})
    return city.model_copy(update={"processing": city.processing.model_copy(update={"packaging": pk})})


def test_packaging_in_regions_writes_the_tree_of_one_region(tmp_path, rng):
    """Paired a short run of images at a time, each run reading only the ALS around it, the release is
    byte for byte the one packaged from the whole corridor at once."""
    city = tiny_city()
    full = drive()
    idx = select_image_stamps(full, 1.0)
    traj = Trajectory(full.stamps[idx], full.poses[idx])
    als, cls = boxes_als(rng)
    imgs = [images_for(full, np.random.default_rng(3))[i] for i in idx]
    trees = {}
    for region_m in (1e6, 6.0):
        out = tmp_path / f"r{region_m:g}"
        s = _package(out, _with_region(city, region_m), traj, imgs, als, cls, sample_projections=4)
        root = out / "testcity" / "loop1"
        trees[region_m] = {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
        assert s.n_images > 0
    from agloc.release.package import image_regions

    cam = (traj.poses @ invert_T(release_calibration(city).T_cam_lidar))[:, :3, 3]
    assert len(image_regions(cam[:, :2], 6.0)) > 3  # the small regions are really several
    assert trees[1e6].keys() == trees[6.0].keys()
    assert [k for k in trees[1e6] if trees[1e6][k] != trees[6.0][k]] == []


def test_region_cloud_from_its_cells_is_the_region_downsampled(rng):
    """The region's pairing cloud put together from its cells' clouds holds, to the bit, the voxels
    of the region downsampled at once (points on the cell edges included); where a voxel size does not
    divide the cell, voxels straddle the edges and the region is downsampled whole."""
    from agloc.release.package import _CellClouds, _downsampled, array_reader

    n = 20000
    pts = np.column_stack([rng.uniform(-4, 8, n), rng.uniform(-4, 4, n), rng.uniform(0, 3, n)])
    pts[: n // 4, 0] = np.round(pts[: n // 4, 0])  # a quarter exactly on multiples of 1 m: the cell edges
    cls = rng.integers(1, 7, n).astype(np.uint8)
    reader = array_reader(pts, cls, intensity=rng.integers(0, 999, n), return_number=rng.integers(1, 4, n),
                          number_of_returns=rng.integers(1, 4, n))

    def rows(v):
        order = np.lexsort(v.points.T[::-1])
        return [getattr(v, f)[order].tobytes() for f in
                ("points", "classification", "intensity", "return_number", "number_of_returns")]

    r = (-1, -1, 2, 1)  # cells (-1..1) x (-1..0) of 4 m: x in [-4, 8), y in [-4, 4)
    clouds = _CellClouds(reader, 4.0, 0.5)
    assert all(clouds.cell((i, j))[1] for i in range(-1, 2) for j in range(-1, 1))
    whole = _downsampled(reader((-4.0, -4.0, 8.0, 4.0)), 0.5)
    assert rows(clouds.region(r)) == rows(whole)
    odd = _CellClouds(reader, 4.0, 0.3)  # 4 / 0.3 is no whole number of voxels
    assert not all(odd.cell((i, j))[1] for i in range(-1, 2) for j in range(-1, 1))
    assert rows(odd.region(r)) == rows(_downsampled(reader((-4.0, -4.0, 8.0, 4.0)), 0.3))


def _tree_bytes(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_images_written_while_pairing_make_the_tree_written_after(tmp_path, rng, monkeypatch):
    """Where every camera cell holds ALS points inside it, every image is kept and the images are
    written by other threads while the ALS is paired; the tree is byte for byte the one written after
    the pairing, and each cell is read once for its region and its patch (plus once for the check)."""
    from agloc.release import package

    city = _with_region(tiny_city(), 6.0)
    full = drive()
    idx = select_image_stamps(full, 1.0)
    traj = Trajectory(full.stamps[idx], full.poses[idx])
    als, cls = boxes_als(rng)
    imgs = [images_for(full, np.random.default_rng(3))[i] for i in idx]
    reads: list[tuple[float, ...]] = []
    reader = package.array_reader(als, cls)

    def counted(box):
        reads.append(box)
        return reader(box)

    cam_xy = (traj.poses @ invert_T(release_calibration(city).T_cam_lidar))[:, :2, 3]
    cam_cells = {tuple(c) for c in package._cell(cam_xy, 20.0).tolist()}
    assert package._every_image_kept(reader, package._cell(cam_xy, 20.0), 20.0, 0.5)
    trees = {}
    for mode in ("while pairing", "after pairing"):
        if mode == "after pairing":
            monkeypatch.setattr(package, "_every_image_kept", lambda *a: False)
        out = tmp_path / mode
        reads.clear()
        package_sequence(out, city=city, sequence="loop1", lidar_poses=traj, sigmas=None, images=imgs,
                         als_points_enu=None, als_classification=None, gnss_prior_enu=None, sample_projections=4,
                         als_reader=counted)
        trees[mode] = _tree_bytes(out / "testcity" / "loop1")
        if mode == "while pairing":  # whole cells, each once, the camera cells once more for the check
            assert all(b[2] - b[0] == 20.0 and b[3] - b[1] == 20.0 for b in reads)
            assert Counter(reads) == {b: 1 + ((round(b[0] / 20), round(b[1] / 20)) in cam_cells) for b in reads}
    assert trees["while pairing"].keys() == trees["after pairing"].keys()
    assert [k for k in trees["while pairing"] if trees["while pairing"][k] != trees["after pairing"][k]] == []
    assert any(k.parts[0] == "projections" for k in trees["while pairing"])


def test_every_image_kept_only_with_points_inside_each_camera_cell():
    """A camera cell whose points all lie in its border layer of voxels could lose them to its
    neighbours' voxels, so it does not count; nor does a voxel size that does not divide the cell."""
    from agloc.release.package import _every_image_kept, array_reader

    border = np.array([[0.1, 5.0, 0.0], [19.9, 5.0, 0.0], [5.0, 0.2, 0.0]])  # cell (0, 0) of 20 m, voxels 0.5
    inner = np.vstack([border, [[10.0, 10.0, 0.0]]])
    cells = np.array([[0, 0], [0, 0]])
    assert not _every_image_kept(array_reader(border, np.full(3, 2)), cells, 20.0, 0.5)
    assert _every_image_kept(array_reader(inner, np.full(4, 2)), cells, 20.0, 0.5)
    assert not _every_image_kept(array_reader(inner, np.full(4, 2)), cells, 20.0, 0.3)
    assert not _every_image_kept(array_reader(inner, np.full(4, 2)), np.array([[0, 0], [1, 0]]), 20.0, 0.5)


def test_a_pairing_failure_stops_the_images_thread_and_leaves_no_tree(tmp_path, rng):
    """An error of the pairing while the images are being written raises, and leaves neither a running
    thread nor a half tree; an image's error found by the images' thread raises as ever."""
    import threading

    from agloc.release.package import array_reader

    city = _with_region(tiny_city(), 6.0)
    full = drive()
    idx = select_image_stamps(full, 1.0)
    traj = Trajectory(full.stamps[idx], full.poses[idx])
    als, cls = boxes_als(rng)
    reader = array_reader(als, cls)
    calls = []

    def failing(box):
        calls.append(box)
        if len(calls) > 8:  # past the check of the camera cells: in the pairing
            raise ReleaseError("ALS store unreadable")
        return reader(box)

    def frames():
        yield from (images_for(full, np.random.default_rng(3))[i] for i in idx)

    with pytest.raises(ReleaseError, match="ALS store unreadable"):
        package_sequence(tmp_path, city=city, sequence="loop1", lidar_poses=traj, sigmas=None, images=frames(),
                         als_points_enu=None, als_classification=None, gnss_prior_enu=None, als_reader=failing)
    assert not [t for t in threading.enumerate() if t.name.startswith(("agloc-images", "agloc-jpeg"))]
    assert not list((tmp_path / "testcity").iterdir())
