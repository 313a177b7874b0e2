"""The per-sequence release tree: sampling, ALS patches, pairing, calibration, determinism, splits."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from _release_scene import boxes_als, build_release, drive, images_for, tiny_city

from agloc.errors import ReleaseError
from agloc.io import release_files as rf
from agloc.package import package_sequence, release_calibration, select_image_stamps, voxel_downsample
from agloc.trajectory import Trajectory, invert_T


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return build_release(tmp_path_factory.mktemp("pkg"))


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
    calib = rf.read_calibration(seq / "calib")
    cam_pos = (poses @ invert_T(calib.T_cam_lidar))[:, :3, 3]
    for r, c in zip(rows, cam_pos, strict=True):
        # the camera centre lies in the patch's 20 m cell, whose centre patch_index records
        assert abs(c[0] - r.center[0]) <= 10.0 and abs(c[1] - r.center[1]) <= 10.0
        pts, _ = rf.read_patch(seq / "als_patches" / r.patch)
        assert pts[:, 0].min() >= r.center[0] - 10 and pts[:, 0].max() < r.center[0] + 10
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
    with pytest.raises(ReleaseError, match="no image lies over ALS"):
        _package(tmp_path, city, traj, imgs, als + 1000.0, cls)


def test_splits_queries_spacing_and_positive_radius(release):
    keys, q = rf.read_keyed_positions(release / "splits" / "eval" / "queries.txt")
    dkeys, d = rf.read_keyed_positions(release / "splits" / "eval" / "database.txt")
    assert all(k.startswith("testcity/loop2/") for k in keys + dkeys)  # loop2 is the eval sequence
    assert not set(keys) & set(dkeys) and len(keys) + len(dkeys) == 21
    assert np.all(np.linalg.norm(np.diff(q, axis=0), axis=1) >= 6.0 - 1e-6)
    pos = dict(rf.read_key_lists(release / "splits" / "eval" / "positives.txt"))
    dpos = dict(zip(dkeys, d, strict=True))
    for k, p in zip(keys, q, strict=True):
        want = {dk for dk, dp in dpos.items() if np.linalg.norm(dp - p) <= 8.0}
        assert set(pos[k]) == want and want


def test_release_copy_still_verifies(tmp_path, release):
    from agloc.release import verify_release

    dst = tmp_path / "copy"
    shutil.copytree(release, dst)
    assert verify_release(dst).ok
