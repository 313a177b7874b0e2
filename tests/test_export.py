"""agloc export: the files CorrI2P's / CoFiI2P's KITTI loader reads, read back the way it reads them.

The loader functions below copy the numpy calls of ``kitti_pc_img_dataloader.py`` at
rsy6318/CorrI2P@4f4a755 (``KittiCalibHelper.read_calib_files``, ``make_kitti_dataset``, the start
of ``__getitem__`` and its ``val``-mode image scaling and crop), without torch, cv2 and open3d.
"""

# ruff: noqa: UP031, SIM300  (the loader's own lines, copied as they are)
from __future__ import annotations

import json
import os

import numpy as np
import pytest
from typer.testing import CliRunner

from agloc.cli import app
from agloc.dataset import Release
from agloc.errors import ConfigError, ReleaseError, StorageError
from agloc.release.export import CORRI2P, export_release, pinhole_image, pinhole_size
from agloc.synthetic.camera import CameraModel

SMALL_CROP = (16, 48)  # img_H, img_W: exported images of 96 x 64 px instead of the loader's 1024 x 683


RADIUS = 15.0  # the tiny city's map covers 15 m around every camera (camera_radius_m)


@pytest.fixture(scope="module")
def exported(release, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "kitti"
    rel = Release(release, patches=False)
    summary = export_release(rel, out, ["train"], radius_m=RADIUS, crop_hw=SMALL_CROP, min_points=100)
    return rel, out, summary


# ---- the loader's own reading code (numpy part) -------------------------------------------------
def loader_calib(root_path):
    """``KittiCalibHelper.read_calib_files``."""
    seq_folders = [name for name in os.listdir(os.path.join(root_path, 'calib'))]
    calib_matrix_dict = {}
    for seq in seq_folders:
        calib_file_path = os.path.join(root_path, 'calib', seq, 'calib.txt')
        with open(calib_file_path) as f:
            for line in f.readlines():
                seq_int = int(seq)
                if calib_matrix_dict.get(seq_int) is None:
                    calib_matrix_dict[seq_int] = {}
                key = line[0:2]
                mat = np.fromstring(line[4:], sep=' ').reshape((3, 4)).astype(np.float32)
                if 'Tr' == key:
                    P = np.identity(4)
                    P[0:3, :] = mat
                    calib_matrix_dict[seq_int][key] = P
                else:
                    K = mat[0:3, 0:3]
                    calib_matrix_dict[seq_int][key + '_K'] = K
                    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
                    tz = mat[2, 3]
                    tx = (mat[0, 3] - cx * tz) / fx
                    ty = (mat[1, 3] - cy * tz) / fy
                    P = np.identity(4)
                    P[0:3, 3] = np.asarray([tx, ty, tz])
                    calib_matrix_dict[seq_int][key] = P
    return calib_matrix_dict


def loader_dataset(root_path, mode):
    """``make_kitti_dataset``."""
    dataset = []
    if mode == 'train':
        seq_list = list(range(9))
    elif 'val' == mode:
        seq_list = [9, 10]
    else:
        raise Exception('Invalid mode.')
    for seq in seq_list:
        img2_folder = os.path.join(root_path, 'sequences', '%02d' % seq, 'img_P2')
        img3_folder = os.path.join(root_path, 'sequences', '%02d' % seq, 'img_P3')
        pc_folder = os.path.join(root_path, 'sequences', '%02d' % seq, 'pc_npy_with_normal')
        K2_folder = os.path.join(root_path, 'sequences', '%02d' % seq, 'K_P2')
        K3_folder = os.path.join(root_path, 'sequences', '%02d' % seq, 'K_P3')
        sample_num = round(len(os.listdir(img2_folder)))
        for i in range(sample_num):
            dataset.append((img2_folder, pc_folder, K2_folder, seq, i, 'P2', sample_num))
            dataset.append((img3_folder, pc_folder, K3_folder, seq, i, 'P3', sample_num))
    return dataset


def loader_item(calib, entry, img_H, img_W):
    """The numpy steps of ``__getitem__`` up to the in-picture mask (``val`` mode: centre crop)."""
    img_folder, pc_folder, K_folder, seq, seq_i, key, _ = entry
    img = np.load(os.path.join(img_folder, '%06d.npy' % seq_i))
    data = np.load(os.path.join(pc_folder, '%06d.npy' % seq_i))
    intensity = data[3:4, :]
    sn = data[4:, :]
    pc = data[0:3, :]
    P_Tr = np.dot(calib[seq][key], calib[seq]['Tr'])
    pc = np.dot(P_Tr[0:3, 0:3], pc) + P_Tr[0:3, 3:]
    sn = np.dot(P_Tr[0:3, 0:3], sn)
    K = np.load(os.path.join(K_folder, '%06d.npy' % seq_i))
    # cv2.resize(img, (round(W*0.5), round(H*0.5))); only the size matters below
    img = img[::2, ::2][:int(round(img.shape[0] * 0.5)), :int(round(img.shape[1] * 0.5))]
    K_s = 0.5 * K
    K_s[2, 2] = 1
    img_crop_dx = int((img.shape[1] - img_W) / 2)
    img_crop_dy = int((img.shape[0] - img_H) / 2)
    img = img[img_crop_dy:img_crop_dy + img_H, img_crop_dx:img_crop_dx + img_W, :]
    K_c = np.copy(K_s)
    K_c[0, 2] -= img_crop_dx
    K_c[1, 2] -= img_crop_dy
    K_4 = 0.25 * K_c
    K_4[2, 2] = 1
    pc_ = np.dot(K_4, pc)
    pc_[0:2, :] = pc_[0:2, :] / pc_[2:, :]
    xy = np.floor(pc_[0:2, :])
    is_in_picture = ((xy[0, :] >= 0) & (xy[0, :] <= (img_W * 0.25 - 1)) & (xy[1, :] >= 0)
                     & (xy[1, :] <= (img_H * 0.25 - 1)) & (pc_[2, :] > 0))
    return {"img": img, "pc": pc, "intensity": intensity, "sn": sn, "K": K, "raw": data, "in_picture": is_in_picture}


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    x0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    ax, ay = (u - x0)[:, None], (v - y0)[:, None]
    f = img.astype(np.float64)
    return ((f[y0, x0] * (1 - ax) + f[y0, x0 + 1] * ax) * (1 - ay)
            + (f[y0 + 1, x0] * (1 - ax) + f[y0 + 1, x0 + 1] * ax) * ay)


# ---- tests --------------------------------------------------------------------------------------
def _split_keys(rel: Release, split: str) -> list[str]:
    all_keys = rel.keys()
    return [k for k in all_keys if rel.sample_meta(k).split == split]


def test_layout_is_what_the_loader_lists_and_reads(exported):
    rel, out, summary = exported
    assert sorted(os.listdir(out / "calib")) == [f"{n:02d}" for n in range(11)]
    calib = loader_calib(out)
    train, val = loader_dataset(out, "train"), loader_dataset(out, "val")
    keys = _split_keys(rel, "train")
    assert summary.frames == {"train": len(keys)} and not summary.skipped and len(keys) >= 30
    assert len(train) == 2 * len(keys) and val == []  # P2 and P3 entries of every frame
    # the tiny release's three sequences, one loader sequence each; the rest there and empty
    assert [summary.slots[f"{n:02d}"] for n in range(4)] == [["testcity/loop1"], ["testcity/loop2"],
                                                             ["testcity/loop3"], []]
    exported_keys = [k for n in range(9) for k in (out / "sequences" / f"{n:02d}" / "agloc_keys.txt").read_text().split()]
    assert exported_keys == keys
    w2, h2, _, _ = pinhole_size(48, 32, SMALL_CROP, 0.5)
    for entry in train[::9]:
        item = loader_item(calib, entry, *SMALL_CROP)
        raw = item["raw"]
        assert raw.dtype == np.float32 and raw.ndim == 2 and raw.shape[0] == 7 and raw.shape[1] >= 100
        img = np.load(os.path.join(entry[0], "%06d.npy" % entry[4]))
        assert img.dtype == np.uint8 and img.shape == (h2, w2, 3)
        assert item["img"].shape == (SMALL_CROP[0], SMALL_CROP[1], 3)  # the crop fits
        assert item["K"].shape == (3, 3) and item["K"].dtype == np.float32
        assert np.all((raw[3] >= 0) & (raw[3] <= 1)) and np.any(raw[3] > 0)
        assert np.allclose(np.linalg.norm(raw[4:7], axis=0), 1.0, atol=1e-5)
        assert item["in_picture"].sum() > 20 and (~item["in_picture"]).sum() > 20  # a view, and points around it
    # P3 files are P2's (hard links), and calib.txt's P2/P3 carry no translation
    p2, p3 = out / "sequences/01/img_P2/000003.npy", out / "sequences/01/img_P3/000003.npy"
    assert np.array_equal(np.load(p3), np.load(p2)) and os.stat(p2).st_nlink == 2
    assert np.allclose(calib[1]["P2"], np.eye(4)) and np.allclose(calib[1]["P3"], np.eye(4))
    man = json.loads((out / "agloc_export.json").read_text())
    assert man["commit"] == CORRI2P.commit and man["loader_file"] == "kitti_pc_img_dataloader.py"
    assert man["splits"]["train"] == {"loader_mode": "train", "frames": len(keys),
                                      "sequences": [f"{n:02d}" for n in range(9)]}
    readme = (out / "README.md").read_text()
    assert "rsy6318/CorrI2P" in readme and "pc_npy_with_normal" in readme and str(out.parent) not in readme


def test_loader_pose_puts_the_crop_in_the_camera_frame(exported):
    """The loader's ``P_Tr · pc`` is the ALS crop in the camera frame of the release's T_map_cam,
    and the stored cloud is in the platform's LiDAR frame (Tr = T_cam_lidar)."""
    rel, out, _ = exported
    calib = loader_calib(out)
    for slot in ("00", "02"):
        keys = (out / "sequences" / slot / "agloc_keys.txt").read_text().split()
        T_rows = np.loadtxt(out / "sequences" / slot / "agloc_T_map_cam.txt")
        for entry in [e for e in loader_dataset(out, "train") if e[3] == int(slot) and e[5] == "P2"][::4]:
            key = keys[entry[4]]
            smp = rel.sample_meta(key)
            assert np.allclose(T_rows[entry[4]].reshape(3, 4), smp.T_map_cam[:3], atol=1e-8)
            item = loader_item(calib, entry, *SMALL_CROP)
            cloud = rel.camera_cloud(key, RADIUS)
            T_cam_map = np.linalg.inv(smp.T_map_cam)
            expect = cloud.points_map @ T_cam_map[:3, :3].T + T_cam_map[:3, 3]
            assert item["pc"].shape[1] == len(expect)
            assert np.abs(item["pc"].T - expect).max() < 1e-3
            T_lidar_map = np.linalg.inv(smp.T_map_lidar)
            lidar = cloud.points_map @ T_lidar_map[:3, :3].T + T_lidar_map[:3, 3]
            assert np.abs(item["raw"][0:3].T - lidar).max() < 1e-3
            # ground normals point up (camera -y) in the camera frame
            up_cam = T_cam_map[:3, :3] @ np.array([0.0, 0.0, 1.0])
            ground = cloud.classification == 2
            assert ground.sum() > 100 and np.median(item["sn"].T[ground] @ up_cam) > 0.99


def test_points_land_on_the_pixels_they_were_seen_at(release, tmp_path):
    """Exported image + K_P2 + the loader's pose show each ALS point where the release's own
    (distorted) camera model saw it: the same colour at both places, not a random one."""
    rel = Release(release, patches=False, sequences=["testcity/loop3"])
    out = tmp_path / "full"
    summary = export_release(rel, out, ["test"], radius_m=RADIUS, min_points=100)  # the loader's 160 x 512 crop
    assert summary.image_size["09"] == [1024, 683]
    calib = loader_calib(out)
    diffs, shuffled = [], []
    for entry in [e for e in loader_dataset(out, "val") if e[5] == "P2"][::2]:
        keys = (out / "sequences" / f"{entry[3]:02d}" / "agloc_keys.txt").read_text().split()
        item = loader_item(calib, entry, *CORRI2P.crop_hw)
        smp = rel.sample(rel.index_of(keys[entry[4]]))
        img = np.load(os.path.join(entry[0], "%06d.npy" % entry[4]))
        cam = CameraModel(smp.width, smp.height, *smp.K[[0, 1, 0, 1], [0, 1, 2, 2]], tuple(smp.distortion))
        uv, z = cam.project(item["pc"].T.astype(np.float64))
        uvk = item["K"].astype(np.float64) @ item["pc"].astype(np.float64)
        uvk = (uvk[:2] / uvk[2]).T
        seen = (z > 1) & (uv[:, 0] > 1) & (uv[:, 0] < smp.width - 2) & (uv[:, 1] > 1) & (uv[:, 1] < smp.height - 2)
        assert seen.sum() > 50
        assert np.all((uvk[seen, 0] >= 0) & (uvk[seen, 0] < img.shape[1]) & (uvk[seen, 1] >= 0)
                      & (uvk[seen, 1] < img.shape[0]))
        a = _bilinear(img, uvk[seen, 0], uvk[seen, 1])
        b = _bilinear(smp.image, uv[seen, 0], uv[seen, 1])
        diffs.append(np.abs(a - b).mean())
        shuffled.append(np.abs(a - b[np.random.default_rng(0).permutation(len(b))]).mean())
    assert len(diffs) >= 3 and max(diffs) < 1.0 and min(shuffled) > 10.0


def test_one_resampling_map_per_calibration_is_the_readers_undistortion(release):
    """The cached remap gives what ``agloc.io.undistort.undistort_image`` gives for the same K and size."""
    from agloc.io.undistort import undistort_image

    rel = Release(release, patches=False, sequences=["testcity/loop2"])
    cache: dict = {}
    for n in (0, 7):
        smp = rel.sample(n)
        img, K2 = pinhole_image(smp, CORRI2P.crop_hw, 0.5, cache)
        ref = undistort_image(smp.image, smp.K, smp.distortion, smp.distortion_model, K_new=K2,
                              size=(img.shape[1], img.shape[0]))
        assert img.shape == ref.shape == (683, 1024, 3) and np.abs(img.astype(int) - ref).max() <= 1
        # the principal point moves with the pixel-centre convention: u' = s (u + 0.5) - 0.5
        sxy = np.array([1024 / 48, 683 / 32])
        assert np.allclose(K2[:2, 2], sxy * (smp.K[:2, 2] + 0.5) - 0.5)
        assert np.allclose([K2[0, 0], K2[1, 1]], sxy * [smp.K[0, 0], smp.K[1, 1]])
    assert len(cache) == 1


def test_train_and_held_out_split_in_one_folder(release, tmp_path):
    """The loaders build both modes from one data path; three held-out sequences share the two val
    sequences (consecutive release sequences in one)."""
    rel = Release(release, patches=False)
    out = tmp_path / "both"
    summary = export_release(rel, out, ["train", "test"], radius_m=RADIUS, crop_hw=SMALL_CROP, min_points=100)
    assert summary.slots["09"] == ["testcity/loop1", "testcity/loop2"] and summary.slots["10"] == ["testcity/loop3"]
    n_test, n_train = len(_split_keys(rel, "test")), len(_split_keys(rel, "train"))
    assert summary.frames == {"train": n_train, "test": n_test}
    val = loader_dataset(out, "val")
    assert len(val) == 2 * n_test and len(loader_dataset(out, "train")) == 2 * n_train
    assert (out / "sequences/09/agloc_keys.txt").read_text().split() == [
        k for k in _split_keys(rel, "test") if not k.startswith("testcity/loop3/")]
    item = loader_item(loader_calib(out), val[-1], *SMALL_CROP)
    assert item["in_picture"].any()


def test_errors(release, tmp_path, exported):
    rel = Release(release, patches=False)
    with pytest.raises(ReleaseError, match=r"no image in split 'val' \(the release's splits: test, train\)"):
        export_release(rel, tmp_path / "a", ["val"], radius_m=RADIUS, crop_hw=SMALL_CROP)
    with pytest.raises(ConfigError, match="'val' and 'test' both go to the loader's 'val' sequences 09, 10"):
        export_release(rel, tmp_path / "b", ["val", "test"], crop_hw=SMALL_CROP)
    with pytest.raises(ConfigError, match="split 'dev': the corri2p format writes train, val, test"):
        export_release(rel, tmp_path / "b", ["dev"], crop_hw=SMALL_CROP)
    with pytest.raises(ConfigError, match="format 'deepi2p': not known"):
        export_release(rel, tmp_path / "c", ["train"], fmt="deepi2p")
    _, out, _ = exported
    with pytest.raises(StorageError, match="the folder is not empty"):
        export_release(rel, out, ["train"], crop_hw=SMALL_CROP)
    with pytest.raises(ReleaseError, match="larger than the 15.0 m the city map of testcity covers"):
        export_release(rel, tmp_path / "d", ["train"], radius_m=50.0, crop_hw=SMALL_CROP)
    # crops under min_points are skipped and listed, not written
    s = export_release(rel, tmp_path / "e", ["train"], radius_m=RADIUS, crop_hw=SMALL_CROP, min_points=10 ** 7)
    assert s.frames == {"train": 0} and len(s.skipped) == len(_split_keys(rel, "train"))
    assert loader_dataset(tmp_path / "e", "train") == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e"]  # failed exports leave nothing behind


def test_cli(release, tmp_path):
    runner = CliRunner()
    out = tmp_path / "cli"
    r = runner.invoke(app, ["export", str(release), "--format", "corri2p", "--split", "test", "--out", str(out),
                            "--crop", "16x48", "--min-points", "100", "--radius-m", "15"])
    assert r.exit_code == 0, r.output
    assert "test: 24 frames" in r.output and (out / "sequences/10/pc_npy_with_normal/000007.npy").is_file()
    r = runner.invoke(app, ["export", str(release), "--split", "test", "--out", str(out)])
    assert r.exit_code == 1 and "the folder is not empty" in r.output
    r = runner.invoke(app, ["export", str(release), "--split", "val", "--out", str(tmp_path / "x")])
    assert r.exit_code == 1 and "no image in split 'val'" in r.output
    r = runner.invoke(app, ["export", str(release), "--split", "train", "--crop", "16", "--out", str(tmp_path / "y")])
    assert r.exit_code == 1 and "--crop '16'" in r.output
    r = runner.invoke(app, ["export", str(tmp_path / "nothing"), "--split", "train", "--out", str(tmp_path / "z")])
    assert r.exit_code == 1 and "no release.json" in r.output
