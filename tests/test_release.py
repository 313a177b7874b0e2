"""Release metadata and verification: alterations caught with a reason, hostile trees refused, no secrets."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from _release_scene import build_release, tiny_city
from typer.testing import CliRunner

from agloc.cli import app
from agloc.errors import ReleaseError, SecurityError
from agloc.release import tree as release_mod
from agloc.release.tree import MANIFEST, REDACTED, redact_text, scrub, verify_release, write_release

SEQ = "testcity/loop1"


@pytest.fixture
def release(tiny_release, tmp_path):
    dst = tmp_path / tiny_release.name
    shutil.copytree(tiny_release, dst)
    return dst


def _rewrite_manifest(root: Path, text: str) -> None:
    """Replace the manifest and record its hash in release.json, as a careful attacker would."""
    (root / MANIFEST).write_text(text)
    doc = json.loads((root / "release.json").read_text())
    doc["manifest"]["sha256"] = hashlib.sha256(text.encode()).hexdigest()
    (root / "release.json").write_text(json.dumps(doc))


def test_verify_passes_and_counts(release):
    rep = verify_release(release)
    assert rep.ok, rep.problems
    assert rep.version == "1.0.0"
    assert rep.sequences[SEQ]["images"] == 21 and rep.sequences[SEQ]["pairs"] == 21
    doc = json.loads((release / "release.json").read_text())
    assert doc["pairs"] == {"testcity": {"loop1": 21, "loop2": 21, "loop3": 21}} and doc["total_pairs"] == 63
    assert doc["cities"][0]["sha256"] and doc["inputs"][0]["sha256"] == "0" * 64
    assert doc["accuracy"]["testcity/loop1"]["position_error_m"] == {"mean": 0.05}
    assert doc["manifest"]["sha256"] == hashlib.sha256((release / MANIFEST).read_bytes()).hexdigest()
    assert "| testcity | loop1 | train | 21 |" in (release / "README.md").read_text()
    assert "## 1.0.0" in (release / "CHANGELOG.md").read_text()


def test_altered_image_fails(release):
    p = release / SEQ / "images" / "000003.jpg"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    rep = verify_release(release)
    assert not rep.ok
    assert any("images/000003.jpg: sha256" in m and "altered" in m for m in rep.problems)


def test_verify_after_writing_hashes_every_file_again(tmp_path, monkeypatch):
    """Verifying the release just written reads and hashes every file it lists, so a file altered since,
    even of the same size and with its times put back, is caught."""
    root = build_release(tmp_path)
    listed = [line.split("  ", 1)[1] for line in (root / "MANIFEST.sha256").read_text().splitlines()]
    hashed: list[str] = []
    real = release_mod.sha256_file

    def counting(p):
        hashed.append(Path(p).relative_to(root).as_posix())
        return real(p)

    monkeypatch.setattr(release_mod, "sha256_file", counting)
    assert verify_release(root).ok and sorted(hashed) == sorted(listed)
    p = root / SEQ / "images" / "000003.jpg"
    st = p.stat()
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    rep = verify_release(root)
    assert any("images/000003.jpg: sha256" in m and "altered" in m for m in rep.problems)


def test_altered_patch_fails_and_says_it_does_not_open(release):
    p = next((release / SEQ / "als_patches").glob("*.las"))
    p.write_bytes(p.read_bytes()[:200])
    rep = verify_release(release)
    msgs = "\n".join(rep.problems)
    assert f"als_patches/{p.name}: sha256" in msgs and "does not open as LAS" in msgs


def test_altered_pose_line_fails(release):
    p = release / SEQ / "poses.txt"
    lines = p.read_text().splitlines()
    vals = lines[4].split(" ")
    vals[0] = "0.5"  # the rotation is no longer orthonormal
    lines[4] = " ".join(vals)
    p.write_text("\n".join(lines) + "\n")
    msgs = "\n".join(verify_release(release).problems)
    assert f"{SEQ}/poses.txt: sha256" in msgs
    assert f"{SEQ}/poses.txt:5: pose rotation block is not orthonormal" in msgs


def test_non_finite_pose_fails(release):
    p = release / SEQ / "poses.txt"
    lines = p.read_text().splitlines()
    lines[0] = lines[0].replace("1.800000000", "nan", 1)
    p.write_text("\n".join(lines) + "\n")
    assert any("poses.txt:1" in m and "not a decimal number" in m for m in verify_release(release).problems)


def test_altered_manifest_line_fails(release):
    m = release / MANIFEST
    lines = m.read_text().splitlines()
    lines[2] = ("f" * 64) + lines[2][64:]
    m.write_text("\n".join(lines) + "\n")
    msgs = verify_release(release).problems
    assert any("does not match the hash recorded in release.json" in x for x in msgs)
    assert any("does not match the manifest" in x for x in msgs)


def test_missing_and_unlisted_files_and_unpaired_image(release):
    (release / SEQ / "images" / "000001.jpg").unlink()
    (release / "extra.txt").write_text("x")
    msgs = "\n".join(verify_release(release).problems)
    assert "images/000001.jpg: listed in the manifest but missing" in msgs
    assert "extra.txt: present but not in the manifest" in msgs
    assert "does not list images/ in order" in msgs and "poses for 20 images" in msgs


def test_release_json_counts_checked(release):
    doc = json.loads((release / "release.json").read_text())
    doc["sequences"][0]["n_images"] = 99
    (release / "release.json").write_text(json.dumps(doc))
    assert any("n_images = 99" in m for m in verify_release(release).problems)


# ----------------------------------------------------------------------------------------------
# Hostile releases: refused before anything outside is read


@pytest.fixture
def no_outside_reads(monkeypatch, release):
    """Fail the test if verification hashes a file outside the release."""
    real = release_mod.sha256_file
    root = release.resolve()

    def guarded(path):
        assert Path(path).resolve().is_relative_to(root), f"read outside the release: {path}"
        return real(path)

    monkeypatch.setattr(release_mod, "sha256_file", guarded)


@pytest.mark.parametrize("path, rule", [
    ("../secret.txt", "climbs out with '..'"),
    ("testcity/../../secret.txt", "climbs out with '..'"),
    ("/etc/passwd", "is absolute"),
    ("C:/Windows/win.ini", "is absolute"),
    ("testcity\\..\\x", "backslash"),
    (".hidden/x", "not a plain name"),
])
def test_hostile_manifest_paths_refused(release, no_outside_reads, path, rule):
    (release.parent / "secret.txt").write_text("outside")
    text = (release / MANIFEST).read_text() + f"{'0' * 64}  {path}\n"
    _rewrite_manifest(release, text)
    with pytest.raises(SecurityError, match=rule):
        verify_release(release)


def test_manifest_listing_a_file_twice_refused(release, no_outside_reads):
    lines = (release / MANIFEST).read_text().splitlines()
    _rewrite_manifest(release, "\n".join([*lines, lines[3]]) + "\n")
    with pytest.raises(SecurityError, match="listed twice"):
        verify_release(release)


def test_symlink_pointing_outside_refused(release, no_outside_reads):
    outside = release.parent / "outside.txt"
    outside.write_text("not yours")
    img = release / SEQ / "images" / "000002.jpg"
    img.unlink()
    os.symlink(outside, img)
    with pytest.raises(SecurityError, match="symlink"):
        verify_release(release)


def test_symlinked_folder_refused(release, no_outside_reads, tmp_path):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    shutil.rmtree(release / "splits")
    os.symlink(outside, release / "splits")
    with pytest.raises(SecurityError, match="symlink"):
        verify_release(release)


def test_cli_refuses_a_hostile_release_in_one_line(release):
    _rewrite_manifest(release, (release / MANIFEST).read_text() + f"{'0' * 64}  ../../etc/passwd\n")
    res = CliRunner().invoke(app, ["verify", str(release)])
    assert res.exit_code == 1 and "climbs out with '..'; refused" in res.output


def test_release_folder_given_through_a_link_verifies(release, tmp_path):
    link = tmp_path / "link"
    os.symlink(release, link)
    assert verify_release(link).ok


def test_manifest_garbage_is_a_release_error(release):
    _rewrite_manifest(release, "not a manifest\n")
    with pytest.raises(ReleaseError, match="not a sha256sum line"):
        verify_release(release)


# ----------------------------------------------------------------------------------------------
# Credentials


def test_secrets_never_reach_release_json(tmp_path, monkeypatch):
    secret = "wJalrXUtnFEMI/K7MDENG/bPxRfiCYzzSECRET"
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", secret)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "AKIAIOSFODNN7EXAMPLE")
    rel = build_release(tmp_path)
    city = tiny_city()
    city.release.s3 = {"url": "s3://agloc-bucket/releases", "endpoint_url": "http://127.0.0.1:9000"}
    inputs = [{"kind": "tile", "url": f"https://user:{secret}@example.org/t.laz?X-Amz-Signature=abc123&x=1",
               "sha256": "0" * 64},
              {"kind": "tile", "url": "https://example.org/t2.laz", "aws_secret_access_key": secret,
               "note": "key AKIAIOSFODNN7EXAMPLE"}]
    summaries = [release_mod.SequenceSummary.from_dict(s)
                 for s in json.loads((rel / "release.json").read_text())["sequences"]]
    write_release(rel, version="1.0.0", cities=[city], summaries=summaries, inputs=inputs, accuracy=None)
    for p in rel.rglob("*"):
        if p.is_file():
            data = p.read_bytes()
            assert secret.encode() not in data and b"AKIAIOSFODNN7EXAMPLE" not in data, p
            assert b"abc123" not in data, p
    doc = json.loads((rel / "release.json").read_text())
    assert doc["inputs"][0]["url"].startswith(f"https://{REDACTED}@example.org/t.laz?X-Amz-Signature={REDACTED}")
    assert doc["inputs"][1]["aws_secret_access_key"] == REDACTED
    assert doc["cities"][0]["config"]["release"]["s3"]["url"] == "s3://agloc-bucket/releases"
    assert verify_release(rel).ok


def test_scrub_and_redact():
    assert scrub({"password": "hunter22", "n": 3, "ok": "x"}) == {"password": REDACTED, "n": 3, "ok": "x"}
    assert "tok" not in redact_text("https://tok@host/x")


# ----------------------------------------------------------------------------------------------
# STAC and the CLI


def test_stac_catalog_reads_back(release):
    import pystac

    cat = pystac.Catalog.from_file(str(release / "stac" / "catalog.json"))
    cols = list(cat.get_children())
    assert [c.id for c in cols] == ["testcity"]
    items = sorted(cols[0].get_items(), key=lambda i: i.id)
    assert [i.id for i in items] == ["testcity-loop1", "testcity-loop2", "testcity-loop3"]
    it = items[0]
    assert any("pointcloud" in e for e in it.stac_extensions) and any("projection" in e for e in it.stac_extensions)
    assert it.properties["pc:count"] > 0
    assert Path(it.assets["poses"].get_absolute_href()).resolve() == (release / SEQ / "poses.txt").resolve()
    # every patch and image of the sequence is an asset, beside the text files
    patches = sorted(p.name for p in (release / SEQ / "als_patches").iterdir())
    images = sorted(p.name for p in (release / SEQ / "images").iterdir())
    got = {Path(a.get_absolute_href()).resolve() for a in it.assets.values()}
    assert {(release / SEQ / "als_patches" / p).resolve() for p in patches} <= got
    assert {(release / SEQ / "images" / i).resolve() for i in images} <= got
    assert (release / SEQ / "poses_cam.tum").resolve() in got
    assert it.assets[f"als_{Path(patches[0]).stem}"].media_type == "application/vnd.las"
    # licences: the items carry their inputs' licences, the collection their SPDX conjunction
    assert it.properties["license"] == "other"  # two licences: STAC's schema takes no SPDX expression
    assert it.properties["agloc:licenses"] == ["CC-BY-4.0", "CC-BY-NC-SA-4.0"]
    assert {lk.get_absolute_href() for lk in it.links if lk.rel == "license"} == {
        "https://spdx.org/licenses/CC-BY-4.0.html", "https://spdx.org/licenses/CC-BY-NC-SA-4.0.html"}
    assert items[2].properties["license"] == "other"  # loop3's bag licence is unknown
    assert {"kind": "bag", "source": None, "license": "unknown"} in items[2].properties["agloc:inputs"]
    assert cols[0].license == "other" and [p.name for p in cols[0].providers] == ["Test ground dataset",
                                                                                 "Test survey office"]


def test_stac_wkt2_transforms_to_geodetic(release):
    """proj:wkt2 is a CRS PROJ can transform: the bbox corners land where agloc puts them."""
    import pystac
    from pyproj import CRS, Transformer

    from agloc.geo import frame_from_config
    from agloc.release.package import map_crs_wkt2

    item = next(i for i in pystac.Catalog.from_file(str(release / "stac" / "catalog.json")).get_items(recursive=True))
    wkt = item.properties["proj:wkt2"]
    city = tiny_city()
    assert wkt == map_crs_wkt2(city) == json.loads((release / "release.json").read_text())["cities"][0]["map_crs_wkt2"]
    t = Transformer.from_crs(CRS.from_wkt(wkt), "EPSG:4979", always_xy=True)
    x0, y0, z0, x1, y1, z1 = item.properties["proj:bbox"]
    lon, lat, h = t.transform([x0, x1], [y0, y1], [z0, z1])
    ref = frame_from_config(city.enu_origin).enu_to_geodetic(np.array([[x0, y0, z0], [x1, y1, z1]]))
    assert np.allclose(lat, ref[:, 0], atol=1e-9) and np.allclose(lon, ref[:, 1], atol=1e-9)
    assert np.allclose(h, ref[:, 2], atol=1e-4)
    # and the item's footprint (lon, lat) is that bbox in WGS 84
    assert item.bbox == pytest.approx([min(lon), min(lat), max(lon), max(lat)], abs=1e-7)


def test_inputs_carry_source_and_license_from_the_city_file(release):
    doc = json.loads((release / "release.json").read_text())
    tile, bag1, bag3 = doc["inputs"]
    assert (tile["source"], tile["license"]) == ("Test survey office", "CC-BY-4.0")
    assert (bag1["source"], bag1["license"]) == ("Test ground dataset", "CC-BY-NC-SA-4.0")
    assert (bag3["source"], bag3["license"]) == (None, "unknown")  # the default: never guessed
    assert doc["cities"][0]["config"]["als"]["license"] == {"id": "CC-BY-4.0", "name": None, "url": None,
                                                            "attribution": None}
    readme = (release / "README.md").read_text()
    assert ("| als | testcity |  | Test survey office | CC-BY-4.0 | https://spdx.org/licenses/CC-BY-4.0.html |"
            in readme)
    assert "| ground | testcity | loop3 | unknown | unknown |  |  |  |" in readme
    # what a caller sets wins over the city file
    entry = release_mod.with_provenance([{"kind": "tile", "city": "testcity", "license": "ODbL-1.0"}],
                                        [tiny_city()])[0]
    assert entry["license"] == "ODbL-1.0" and entry["source"] == "Test survey office"


def test_no_machine_paths_in_the_release(release, tiny_release):
    """The build's work folder (where the accuracy plots were) and the build's output folder
    appear in no released file; the plots are copied in and referenced relative to the release."""
    work = (tiny_release.parent / "work").resolve()
    assert work.is_dir()
    needles = [str(work).encode(), str(tiny_release.parent.resolve()).encode(), b"file://"]
    for p in release.rglob("*"):
        if p.is_file():
            data = p.read_bytes()
            for n in needles:
                assert n not in data, (p, n)
    doc = json.loads((release / "release.json").read_text())
    plots = doc["accuracy"]["testcity/loop1"]["plots"]
    assert plots == ["evaluation/testcity/loop1/trajectory.png", "evaluation/testcity/loop1/error_histogram.png"]
    assert all((release / p).is_file() for p in plots)
    assert doc["accuracy"]["testcity/loop1"]["reference"] == "T_map_lidar.tum"
    readme = (release / "README.md").read_text()
    assert "](evaluation/testcity/loop1/trajectory.png)" in readme
    assert "evaluation/testcity/loop1/trajectory.png" in (release / MANIFEST).read_text()


def test_verify_catches_camera_pose_files_that_disagree(release):
    p = release / SEQ / "poses_cam_kitti.txt"
    lines = p.read_text().splitlines()
    vals = lines[2].split(" ")
    vals[3] = f"{float(vals[3]) + 0.5:.9f}"
    lines[2] = " ".join(vals)
    p.write_text("\n".join(lines) + "\n")
    assert any(f"{SEQ}/poses_cam_kitti.txt:3: T_map_cam differs" in m for m in verify_release(release).problems)


def test_cli_verify_ok_and_failure(release):
    runner = CliRunner()
    res = runner.invoke(app, ["verify", str(release)])
    assert res.exit_code == 0, res.output
    assert "ok (version 1.0.0" in res.output
    (release / SEQ / "times.txt").write_text("1.0\n")
    res = runner.invoke(app, ["verify", str(release)])
    assert res.exit_code == 1
    assert "times.txt" in res.output and "verification failed" in res.output


# ----------------------------------------------------------------------------------------------
# The city map and the split files under verify


def _reseal(root: Path, rel: str) -> None:
    """Record ``rel``'s new hash in the manifest (and the manifest's in release.json): a consistent
    but wrong release, which only the content checks can catch."""
    digest = hashlib.sha256((root / rel).read_bytes()).hexdigest()
    lines = [f"{digest}  {rel}" if line.endswith(f"  {rel}") else line
             for line in (root / MANIFEST).read_text().splitlines()]
    _rewrite_manifest(root, "\n".join(lines) + "\n")


def test_verify_checks_the_city_map_cells(release):
    from agloc.io import release_files as rf

    cells = sorted((release / "testcity" / "map" / "cells").iterdir())
    assert cells and verify_release(release).ok
    cell = cells[0]
    pp = rf.read_patch_points(cell)
    moved = pp.points.copy()
    moved[0, 0] += 500.0  # a point of another place, in this cell's file
    rf.write_patch(cell, moved, pp.classification, intensity=pp.intensity)
    _reseal(release, cell.relative_to(release).as_posix())
    rep = verify_release(release)
    assert any(f"map/cells/{cell.name}: 1 of {len(moved)} points lie outside the grid square" in p
               for p in rep.problems), rep.problems


def test_verify_checks_the_map_items_and_the_split_keys(release):
    items = release / "testcity" / "map" / "items.txt"
    lines = items.read_text().splitlines()
    items.write_text("\n".join(lines[:-1]) + "\n")  # the last item dropped: map.json's count and a database key
    _reseal(release, "testcity/map/items.txt")
    rep = verify_release(release)
    assert any(p.startswith(f"testcity/map/items.txt: {len(lines) - 1} items, map.json says {len(lines)}")
               for p in rep.problems), rep.problems
    assert any(p.startswith("splits/test/database.txt: 1 keys name no image or map item") for p in rep.problems)


def test_verify_refuses_a_patch_moved_out_of_its_square(release):
    """A patch whose LAS offsets were altered (its points 1e6 m away) with the manifest recomputed."""
    import struct

    patch = sorted((release / SEQ / "als_patches").iterdir())[0]
    data = bytearray(patch.read_bytes())
    (x_offset,) = struct.unpack_from("<d", data, 155)  # the public header's X offset (LAS 1.2-1.4)
    struct.pack_into("<d", data, 155, x_offset + 1e6)
    patch.write_bytes(bytes(data))
    _reseal(release, patch.relative_to(release).as_posix())
    rep = verify_release(release)
    assert any(f"als_patches/{patch.name}: " in p and "outside the grid square" in p for p in rep.problems), rep.problems
