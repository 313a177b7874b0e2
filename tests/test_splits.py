"""The benchmark's splits and city map on the tiny release: held-out places, no leakage, map items
with their own point clouds, and the build refusing a configuration that would leak."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _release_scene import TEST_REGION, als_attributes, boxes_als, tiny_city
from scipy.spatial import cKDTree

from agloc.config import city_from_dict
from agloc.dataset import Release
from agloc.errors import ConfigError
from agloc.io import release_files as rf
from agloc.release.package import voxel_downsample_cloud


def _released_cloud():
    als, cls = boxes_als(np.random.default_rng(7))
    inten, ret, nret = als_attributes(len(als))
    return voxel_downsample_cloud(als, cls, 0.5, intensity=inten, return_number=ret, number_of_returns=nret)


def test_no_training_item_within_the_negative_radius_of_a_test_query(release):
    tq, tp = rf.read_keyed_positions(release / "splits" / "test" / "queries.txt")
    trq, trp = rf.read_keyed_positions(release / "splits" / "train" / "queries.txt")
    trd, trdp = rf.read_keyed_positions(release / "splits" / "train" / "database.txt")
    assert len(tq) and len(trq) and len(trd)
    for train in (trp, trdp):
        d = np.linalg.norm(train[:, None, :2] - tp[None, :, :2], axis=2)
        assert d.min() >= 16.0  # negative_radius_m of the tiny city
    # the held-out queries lie in the region, the training ones west of its 16 m guard band
    assert np.all(tp[:, 0] >= TEST_REGION[0][0]) and np.all(trp[:, 0] < TEST_REGION[0][0] - 16.0)
    doc = json.loads((release / "splits" / "splits.json").read_text())
    city = doc["cities"]["testcity"]
    assert city["map_items_by_split"]["guard"] > 0 and city["images_by_split"]["guard"] > 0
    assert sum(city["map_items_by_split"].values()) == city["map_items"]
    assert doc["splits"]["test"]["queries_per_region"] == {"east": len(tq)}


def test_positives_are_the_map_items_within_the_radius(release):
    qk, qp = rf.read_keyed_positions(release / "splits" / "test" / "queries.txt")
    dk, dp = rf.read_keyed_positions(release / "splits" / "test" / "database.txt")
    pos = dict(rf.read_key_lists(release / "splits" / "test" / "positives.txt"))
    for k, p in zip(qk, qp, strict=True):
        want = {d for d, x in zip(dk, dp, strict=True) if np.linalg.norm(x - p) <= 8.0}
        assert set(pos[k]) == want and want
    # test queries are one per 6 m of travel of each pass inside the region
    for seq in ("loop1", "loop2", "loop3"):
        q = qp[[k.split("/")[1] == seq for k in qk]]
        assert len(q) >= 2 and np.all(np.linalg.norm(np.diff(q, axis=0), axis=1) >= 6.0 - 1e-6)


def test_map_items_stand_on_ground_near_a_drive(release):
    """Every item: a 4 m square with ground points and no building point, within 6 m of an image."""
    cloud = _released_cloud()
    keys, pos = rf.read_keyed_positions(release / "testcity" / "map" / "items.txt")
    doc = json.loads((release / "testcity" / "map" / "map.json").read_text())
    cams = np.vstack([(rf.read_poses(release / "testcity" / s / "poses.txt")
                       @ np.linalg.inv(rf.read_calibration(release / "testcity" / s / "calib").T_cam_lidar))[:, :3, 3]
                      for s in ("loop1", "loop2", "loop3")])
    sq = np.floor(cloud.points[:, :2] / 4.0).astype(int)
    for p in pos:
        mine = np.all(sq == np.floor(p[:2] / 4.0).astype(int), axis=1)
        assert np.any(cloud.classification[mine] == 2) and not np.any(cloud.classification[mine] == 6)
        assert np.linalg.norm(cams[:, :2] - p[:2], axis=1).min() <= 6.0
        # at camera height above the square's ground
        assert p[2] - cloud.points[mine & (cloud.classification == 2), 2].mean() == pytest.approx(
            doc["camera_height_m"], abs=1e-3)
    assert doc["camera_height_m"] == pytest.approx(1.9, abs=0.15)  # LiDAR at 1.8 m, camera 0.1 m above it
    assert doc["n_not_standable"] > 0  # the squares over the boxes' roofs


def test_item_cloud_is_the_map_within_the_item_radius(release):
    cloud = _released_cloud()
    rel = Release(release, images=False, patches=False)
    keys, pos = rel.map_items("testcity")
    for n in (0, len(keys) // 2, len(keys) - 1):
        ic = rel.item_cloud(keys[n])
        want = np.linalg.norm(cloud.points[:, :2] - pos[n][:2], axis=1) <= 10.0
        assert len(ic) == int(want.sum()) > 0 and ic.radius_m == 10.0
        d, j = cKDTree(cloud.points[want]).query(ic.points)
        assert d.max() <= 1e-3 and len(set(j.tolist())) == len(ic)  # one to one, at the LAS millimetre scale
    # a map cell holds exactly the points of the sequence patch of the same cell
    cell = rf.read_patch_points(release / "testcity" / "map" / "cells" / "cell_1_0.las")
    patch = rf.read_patch_points(release / "testcity" / "loop1" / "als_patches" / "patch_1_0.las")
    assert np.array_equal(np.sort(cell.points, axis=0), np.sort(patch.points, axis=0))


def test_camera_cloud_in_map_and_camera_frames(release):
    rel = Release(release, images=False, patches=False)
    key = rel.split("test").queries[0]
    cc = rel.camera_cloud(key, radius_m=12.0)
    smp = rel.sample_meta(key)
    assert np.allclose(cc.T_map_cam, smp.T_map_cam)
    back = cc.points_cam @ cc.T_map_cam[:3, :3].T + cc.T_map_cam[:3, 3]
    assert np.allclose(back, cc.points_map, atol=1e-9)
    assert np.linalg.norm(cc.points_map[:, :2] - smp.T_map_cam[:2, 3], axis=1).max() <= 12.0
    vis = cc.points_cam[cc.in_image]
    assert len(vis) > 0 and np.all(vis[:, 2] > 0)
    with pytest.raises(Exception, match="larger than the 15.0 m"):
        rel.camera_cloud(key, radius_m=40.0)


def test_sample_split_is_the_image_split(release):
    rel = Release(release, images=False, patches=False)
    splits = {s.key: s.split for s in rel}
    test_images = [k for k, _ in rf.read_key_lists(release / "splits" / "test" / "images.txt")]
    assert test_images and all(splits[k] == "test" for k in test_images)
    assert {splits[k] for k in rel.split("train").queries} == {"train"}


def test_a_train_sequence_over_a_test_sequence_is_refused(tmp_path):
    """Sequence-level splits whose drives share places would leak: the build names the fix."""
    from agloc.release.citymap import write_city_map
    from agloc.release.package import array_reader, package_sequence, select_image_stamps
    from agloc.release.splits import write_splits

    doc = tiny_city().model_dump(mode="json")
    doc["processing"]["splits"]["regions"] = []
    doc["sequences"][1]["split"] = "test"
    city = city_from_dict(doc)
    from _release_scene import SEQUENCES, drive, images_for

    rng = np.random.default_rng(7)
    als, cls = boxes_als(rng)
    for name, dy, t0 in SEQUENCES[:2]:
        full = drive(dy, t0)
        idx = select_image_stamps(full, 2.0)
        from agloc.trajectory import Trajectory

        package_sequence(tmp_path, city=city, sequence=name, lidar_poses=Trajectory(full.stamps[idx], full.poses[idx]),
                         sigmas=None, images=[images_for(full, rng)[i] for i in idx], als_points_enu=als,
                         als_classification=cls, gnss_prior_enu=None, sample_projections=0)
    write_city_map(tmp_path, city, ["loop1", "loop2"], array_reader(als, cls))
    with pytest.raises(ConfigError, match="train sequence 'loop1' lie within negative_radius_m .* would leak"):
        write_splits(tmp_path, [city])


def test_region_rules_in_the_city_file():
    doc = tiny_city().model_dump(mode="json")
    sp = doc["processing"]["splits"]
    sp["regions"] = [{"name": "a", "split": "test", "polygon_m": [[0, 0], [10, 0], [10, 10]]},
                     {"name": "b", "split": "val", "polygon_m": [[20, 0], [30, 0], [30, 10]]}]
    with pytest.raises(ConfigError, match="lie 10.0 m apart, closer than negative_radius_m"):
        city_from_dict(doc)
    sp["regions"][1] = {"name": "a", "split": "test", "polygon_m": [[50, 0], [60, 0], [60, 10]]}
    with pytest.raises(ConfigError, match="region names must be unique"):
        city_from_dict(doc)
    sp["regions"] = [{"name": "a", "split": "test", "polygon_m": [[0, 0], [10, 0], [20, 0]]}]
    with pytest.raises(ConfigError, match="a region needs an area"):
        city_from_dict(doc)
    sp["regions"] = []
    doc["sequences"][1]["split"] = "eval"  # the name of earlier releases
    assert city_from_dict(doc).sequences[1].split == "test"
    doc["sequences"][1]["name"] = "map"
    with pytest.raises(ConfigError, match="may not be named 'map'"):
        city_from_dict(doc)
    sp["database_spacing_m"] = 3.0  # does not divide the 20 m patches
    doc["sequences"][1]["name"] = "loop2"
    with pytest.raises(ConfigError, match="must divide"):
        city_from_dict(doc)


def test_map_cells_come_in_order_and_an_error_at_its_cell():
    """The city map's cells, prepared two at a time, come back in order; a cell's error is raised at
    that cell, and no cell more than twice the threads ahead of it was started."""
    from agloc.release.citymap import _in_order

    started: list[int] = []

    def square(x: int) -> int:
        started.append(x)
        if x == 5:
            raise ValueError("cell 5 unreadable")
        return x * x

    it = _in_order(square, list(range(20)), 2)
    assert [next(it) for _ in range(5)] == [0, 1, 4, 9, 16]
    with pytest.raises(ValueError, match="cell 5 unreadable"):
        next(it)
    assert sorted(started) == list(range(9))
