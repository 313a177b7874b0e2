"""The reader for method authors: items, splits, a DataLoader-style interface, light imports, S3."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from agloc.dataset import Release
from agloc.errors import ReleaseError
from agloc.io import release_files as rf
from agloc.trajectory import invert_T


def test_items_hold_image_calibration_poses_and_patch(release):
    rel = Release(release)
    assert len(rel) == 63 and rel.version == "1.0.0"
    assert [s.path for s in rel.sequences] == ["testcity/loop1", "testcity/loop2", "testcity/loop3"]
    s = rel[25]  # the fifth image of loop2
    seq = release / "testcity" / "loop2"
    assert (s.key, s.city, s.sequence, s.index, s.image_name) == ("testcity/loop2/000004", "testcity", "loop2", 4,
                                                                   "000004.jpg")
    assert s.image is not None and s.image.shape == (32, 48, 3) and s.image.dtype == np.uint8
    calib = rf.read_calibration(seq / "calib")
    T = rf.read_poses(seq / "poses.txt")[4]
    assert np.array_equal(s.K, calib.K) and np.array_equal(s.distortion, calib.distortion)
    assert np.array_equal(s.T_map_lidar, T) and np.allclose(s.T_map_cam, T @ invert_T(calib.T_cam_lidar), atol=1e-12)
    assert np.allclose(s.T_map_cam, rf.read_poses_tum(seq / "poses_cam.tum")[1][4], atol=1e-8)
    assert s.stamp == pytest.approx(rf.read_times(seq / "times.txt")[4])
    assert np.array_equal(s.sigma, [0.05, 0.1]) and s.gnss_prior is not None and s.gnss_prior.shape == (3,)
    row = rf.read_patch_index(seq / "patch_index.txt")[4]
    assert s.patch_name == row.patch and np.allclose(s.patch_center, row.center)
    pts, cls = rf.read_patch(seq / "als_patches" / row.patch)
    assert s.patch is not None and np.array_equal(s.patch.points, pts) and np.array_equal(s.patch.classification, cls)
    assert s.patch.intensity.shape == cls.shape and s.patch.crs_wkt == rel.cities["testcity"]["map_crs_wkt2"]
    assert s.split == "train" and s.role == "query"  # x = 8 m: west of the test region's guard band
    d = s.to_dict()
    assert d["patch_points"] is s.patch.points and "patch" not in d
    # a query of the test split says so; its database items are the city map's, not images
    ev = rel.split("test")
    assert rel[rel.index_of(ev.queries[0])].role == "query" and rel[rel.index_of(ev.queries[0])].split == "test"
    assert all(d.startswith("testcity/map/") for d in ev.database)


def test_poses_only_and_sequence_selection(release):
    rel = Release(release, images=False, patches=False, sequences=["testcity/loop3"])
    assert len(rel) == 21
    s = rel[-1]
    assert s.image is None and s.patch is None and s.key == "testcity/loop3/000020"
    with pytest.raises(IndexError):
        rel[21]
    with pytest.raises(ReleaseError, match="no sequence testcity/nope"):
        Release(release, sequences=["testcity/nope"])


def test_split_view_and_subsets(release):
    rel = Release(release, images=False)
    ev = rel.split("test")
    assert len(ev.queries) == 9 and len(ev.database) == 44 and ev.exclusion_window_s == 30.0
    assert ev.positive_radius_m == 8.0 and rel.split_names() == ["train", "test"]
    q = ev.queries[0]
    # map items have no time: none is in a query's exclusion window
    assert ev.excluded(q) == [] and np.all(np.isnan(ev.database_stamps)) and ev.positives[q]
    queries = rel.subset(ev.queries)
    assert len(queries) == 9 and [s.key for s in queries] == ev.queries
    # a query's position is its camera centre (the positives are measured from it)
    assert np.allclose(np.array([s.T_map_cam[:3, 3] for s in queries]), ev.query_positions, atol=1e-4)
    with pytest.raises(ReleaseError, match="no image 'testcity/loop2/999999'"):
        rel.index_of("testcity/loop2/999999")
    with pytest.raises(ReleaseError, match="not a query"):
        ev.excluded(ev.database[0])


def test_dataloader_style_batching_with_a_transform(release):
    """What torch's DataLoader does with a map-style dataset: len, then items by index, collated."""
    rel = Release(release, transform=lambda s: (s.image.astype(np.float32) / 255.0, s.T_map_cam, len(s.patch)))
    order = np.random.default_rng(0).permutation(len(rel))
    batches = [[rel[int(i)] for i in order[b:b + 8]] for b in range(0, len(rel), 8)]
    assert sum(len(b) for b in batches) == 63
    img, T, n = batches[0][0]
    assert img.dtype == np.float32 and img.shape == (32, 48, 3) and T.shape == (4, 4) and n > 0
    stacked = np.stack([x[0] for x in batches[0]])
    assert stacked.shape == (8, 32, 48, 3)


def test_a_folder_with_latest_json_opens_its_latest_release(release, tmp_path):
    import shutil

    target = tmp_path / "pub"
    shutil.copytree(release, target / "agloc-1.0.0")
    (target / "latest.json").write_text(json.dumps({"version": "1.0.0"}))
    assert len(Release(target, images=False, patches=False)) == 63
    with pytest.raises(ReleaseError, match="no release.json"):
        Release(tmp_path)


def test_reader_imports_only_numpy_laspy_pillow(release):
    """The reader runs with the pipeline's heavy stack absent: each of those imports is made to fail."""
    blocked = ["pydantic", "prefect", "open3d", "gtsam", "scipy", "pyproj", "matplotlib", "shapely", "small_gicp",
               "pystac", "typer", "yaml", "rosbags", "boto3", "botocore", "pandas", "torch", "cv2", "agloc.config"]
    code = textwrap.dedent(f"""
        import sys, importlib.abc
        BLOCKED = {blocked!r}
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if any(name == b or name.startswith(b + ".") for b in BLOCKED):
                    raise ModuleNotFoundError("not installed (blocked for the test): " + name)
                return None
        sys.meta_path.insert(0, Block())

        def third_party():
            return {{m.split(".")[0] for m in sys.modules
                    if not m.startswith(("agloc", "_")) and m.split(".")[0] not in sys.stdlib_module_names}}
        import numpy, laspy, lazrs, PIL.Image  # the three allowed, and what they bring themselves
        base = third_party()
        from agloc.dataset import Release
        rel = Release({str(release)!r})
        s = rel[30]
        assert s.image.shape == (32, 48, 3) and len(s.patch) > 0
        ev = rel.split("test")
        assert rel.subset(ev.queries)[0].role == "query"
        assert len(rel.item_cloud(ev.database[0])) > 0 and len(rel.camera_cloud(ev.queries[0], 10.0)) > 0
        print("EXTRA", " ".join(sorted(third_party() - base)))
        print("AGLOC", " ".join(sorted(m for m in sys.modules if m.startswith("agloc"))))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = dict(line.split(" ", 1) if " " in line else (line, "") for line in out.stdout.splitlines())
    assert lines["EXTRA"] == "", lines["EXTRA"]
    assert set(lines["AGLOC"].split()) <= {"agloc", "agloc.errors", "agloc.io", "agloc.io.atomic", "agloc.io.las",
                                           "agloc.io.regular", "agloc.io.release_files", "agloc.dataset"}, lines["AGLOC"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_open_a_published_release_from_s3(release, tmp_path, monkeypatch):
    pytest.importorskip("moto")
    boto3 = pytest.importorskip("boto3")
    from moto.server import ThreadedMotoServer

    from agloc.release.storage import publish

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        url = f"http://127.0.0.1:{port}"
        boto3.client("s3", endpoint_url=url).create_bucket(Bucket="agloc-ds")
        publish(release, "s3://agloc-ds/releases", endpoint_url=url)
        rel = Release("s3://agloc-ds/releases", endpoint_url=url, cache_dir=tmp_path / "cache")
        assert rel.url == "s3://agloc-ds/releases/agloc-1.0.0" and len(rel) == 63
        s = rel[rel.index_of(rel.split("test").queries[2])]
        local = Release(release)[rel.index_of(s.key)]
        assert np.array_equal(s.image, local.image) and np.array_equal(s.patch.points, local.patch.points)
        item = rel.split("test").database[5]
        assert np.array_equal(rel.item_cloud(item).points, Release(release).item_cloud(item).points)
        # objects are checked against the manifest: an altered one is refused
        client = boto3.client("s3", endpoint_url=url)
        client.put_object(Bucket="agloc-ds", Key="releases/agloc-1.0.0/testcity/loop1/images/000003.jpg",
                          Body=b"not the image")
        fresh = Release("s3://agloc-ds/releases", endpoint_url=url, cache_dir=tmp_path / "cache2", patches=False)
        with pytest.raises(ReleaseError, match="does not match the manifest"):
            fresh[3]
    finally:
        server.stop()


def test_broken_release_json_is_a_release_error(release, tmp_path):
    import shutil

    dst = tmp_path / "r"
    shutil.copytree(release, dst)
    (dst / "release.json").write_text("{not json")
    with pytest.raises(ReleaseError, match="not valid JSON"):
        Release(dst)
    doc = json.loads((release / "release.json").read_text())
    doc["sequences"][0]["city"] = "../etc"
    (dst / "release.json").write_text(json.dumps(doc))
    with pytest.raises(ReleaseError, match="is not a plain name"):
        Release(dst)
    shutil.copy(release / "release.json", dst / "release.json")
    (dst / "testcity" / "loop1" / "times.txt").write_text("1.0\n")
    with pytest.raises(ReleaseError, match=r"times.txt: 1 lines for 21 images"):
        Release(dst)


def test_readme_example_runs(release):
    """The README's reader example, as written there."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    start = readme.index("```python\nfrom agloc.dataset import Release")
    code = readme[start + len("```python\n"):readme.index("```", start + 10)]
    code = code.replace('"releases/agloc-1.0.0"', repr(str(release)))
    exec(compile(code, "README.md", "exec"), {})
