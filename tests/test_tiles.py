"""Tile index parsing (GeoJSON, CSV), refusals of untrusted entries, selection, footprint checks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import box

from agloc.als.tiles import (
    TileEntry,
    TileIndex,
    load_tile_index,
    parse_tile_index,
    select_tiles,
    trajectory_to_index_crs,
    verify_footprint,
)
from agloc.errors import SecurityError, TileError
from agloc.geo import EnuFrame
from agloc.io.las import read_las_enu, write_las

CRS = "EPSG:32650"
ALLOWED = ["https", "s3", "file"]
SHA = "ab" * 32


def _feature(tid: str, url: str, b: tuple[float, float, float, float], **props: object) -> dict:
    x0, y0, x1, y1 = b
    ring = [[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]
    return {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]},
            "properties": {"id": tid, "url": url, **props}}


def _geojson(features: list[dict], crs: object = None) -> bytes:
    doc: dict = {"type": "FeatureCollection", "features": features}
    if crs is not None:
        doc["crs"] = crs
    return json.dumps(doc).encode()


def _grid_index(tmp_path: Path, crs: str = CRS, step: float = 500.0) -> TileIndex:
    """A 4 x 4 grid of 500 m tiles from (800000, 2460000) in ``crs`` units."""
    feats = [_feature(f"t{i}{j}", f"tiles/t{i}{j}.laz",
                      (800000 + i * step, 2460000 + j * step, 800000 + (i + 1) * step, 2460000 + (j + 1) * step))
             for i in range(4) for j in range(4)]
    f = tmp_path / "index.geojson"
    f.write_bytes(_geojson(feats, {"type": "name", "properties": {"name": crs}}))
    return load_tile_index(str(f), default_crs="EPSG:2326", allowed_schemes=ALLOWED)


def test_geojson_index_resolves_relative_urls(tmp_path: Path) -> None:
    idx = _grid_index(tmp_path)
    assert idx.crs == CRS and len(idx) == 16
    t = idx.tiles[0]
    assert t.id == "t00" and t.url == (tmp_path / "tiles" / "t00.laz").as_uri()
    assert t.footprint.bounds == (800000.0, 2460000.0, 800500.0, 2460500.0)


def test_geojson_fields_and_plain_crs(tmp_path: Path) -> None:
    data = _geojson([_feature("a", "https://example.org/als/a.laz", (0, 0, 10, 10), sha256=SHA.upper(),
                              point_count=1234)], crs="EPSG:2326")
    idx = parse_tile_index(data, source=str(tmp_path / "i.geojson"), default_crs=CRS, allowed_schemes=ALLOWED)
    t = idx.tiles[0]
    assert idx.crs == "EPSG:2326" and t.sha256 == SHA and t.point_count == 1234
    assert t.url == "https://example.org/als/a.laz"


def test_csv_index_box_and_wkt(tmp_path: Path) -> None:
    (tmp_path / "box.csv").write_text(
        "id,url,sha256,point_count,minx,miny,maxx,maxy\n"
        f"a,a.laz,{SHA},10,0,0,100,100\n"
        "b,s3://bucket/als/b.laz,,,100,0,200,100\n")
    idx = load_tile_index(str(tmp_path / "box.csv"), default_crs=CRS, allowed_schemes=ALLOWED)
    assert idx.crs == CRS and [t.id for t in idx.tiles] == ["a", "b"]
    assert idx.tiles[0].url == (tmp_path / "a.laz").as_uri() and idx.tiles[0].point_count == 10
    assert idx.tiles[1].sha256 is None and idx.tiles[1].point_count is None
    (tmp_path / "wkt.csv").write_text(
        'id,url,sha256,point_count,wkt\nc,https://h.example/c.laz,,,"POLYGON((0 0,5 0,5 5,0 5,0 0))"\n')
    idx = load_tile_index(f"file://{tmp_path / 'wkt.csv'}", default_crs=CRS, allowed_schemes=ALLOWED)
    assert idx.tiles[0].footprint.area == 25.0


@pytest.mark.parametrize(("url", "rule"), [
    ("../secret.laz", "climbs out of the index's folder"),
    ("tiles/../../x.laz", "climbs out of the index's folder"),
    ("/etc/passwd", "is an absolute path"),
    ("C:/tiles/a.laz", "is an absolute path"),
    ("tiles\\a.laz", "backslash"),
    ("tiles/a\x00.laz", "NUL or control characters"),
    ("tiles/a%00.laz", "NUL or control characters"),
    ("ftp://example.org/a.laz", "scheme 'ftp' is not allowed"),
    ("http://example.org/a.laz", "scheme 'http' is not allowed"),
    ("//evil.example/a.laz", "is an absolute path"),
])
def test_untrusted_urls_refused(tmp_path: Path, url: str, rule: str) -> None:
    data = _geojson([_feature("a", url, (0, 0, 1, 1))])
    with pytest.raises(SecurityError, match=rf"i\.geojson: feature 0 \(tile a\): .*{rule}"):
        parse_tile_index(data, source=str(tmp_path / "i.geojson"), default_crs=CRS, allowed_schemes=ALLOWED)


def test_http_allowed_only_where_the_city_says(tmp_path: Path) -> None:
    data = _geojson([_feature("a", "http://example.org/a.laz", (0, 0, 1, 1))])
    idx = parse_tile_index(data, source=str(tmp_path / "i.geojson"), default_crs=CRS,
                           allowed_schemes=["https", "http"])
    assert idx.tiles[0].url.startswith("http://")


def test_remote_index_may_not_point_at_local_files() -> None:
    data = _geojson([_feature("a", "file:///etc/passwd", (0, 0, 1, 1))])
    with pytest.raises(SecurityError, match="a remote index may not point at local files"):
        parse_tile_index(data, source="https://example.org/index.geojson", default_crs=CRS,
                         allowed_schemes=ALLOWED, base_is_local=False)
    rel = parse_tile_index(_geojson([_feature("a", "t/a.laz", (0, 0, 1, 1))]),
                           source="https://example.org/city/index.geojson", default_crs=CRS,
                           allowed_schemes=ALLOWED, base_is_local=False)
    assert rel.tiles[0].url == "https://example.org/city/t/a.laz"


@pytest.mark.parametrize(("doc", "rule"), [
    ({"type": "Feature"}, "must be a FeatureCollection"),
    ({"type": "FeatureCollection", "features": {}}, "'features' must be a list"),
    ({"type": "FeatureCollection", "features": []}, "lists no tiles"),
    ({"type": "FeatureCollection", "crs": "EPSG:999999", "features": []}, "unknown CRS"),
    ({"type": "FeatureCollection", "crs": "EPSG:4978", "features": []}, "geocentric"),
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"url": "a.laz"},
      "geometry": {"type": "Point", "coordinates": [0, 0]}}]}, "must be a Polygon or MultiPolygon"),
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"url": "a.laz"},
      "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [1, 1], [1, 0], [0, 1], [0, 0]]]}}]},
     "not a valid polygon"),
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"url": "a.laz"},
      "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 0]]]}}]}, None),
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"id": "x y", "url": "a"},
      "geometry": None}]}, "tile id 'x y' must be"),
])
def test_bad_geojson(tmp_path: Path, doc: dict, rule: str | None) -> None:
    src = str(tmp_path / "i.geojson")
    if rule is None:  # a valid triangle passes
        assert len(parse_tile_index(json.dumps(doc).encode(), source=src, default_crs=CRS,
                                    allowed_schemes=ALLOWED)) == 1
        return
    with pytest.raises(TileError, match=rule):
        parse_tile_index(json.dumps(doc).encode(), source=src, default_crs=CRS, allowed_schemes=ALLOWED)


@pytest.mark.parametrize(("text", "rule"), [
    ("", "no header row"),
    ("id,url\na,b\n", "CSV header must have columns"),
    ("id,url,sha256,point_count,minx,miny,maxx,maxy\na,a.laz,,,0,0,1\n", "row 2: 7 fields, the header has 8"),
    ("id,url,sha256,point_count,minx,miny,maxx,maxy\na,a.laz,zz,,0,0,1,1\n", "sha256 must be 64"),
    ("id,url,sha256,point_count,minx,miny,maxx,maxy\na,a.laz,,-3,0,0,1,1\n", "point_count must be"),
    ("id,url,sha256,point_count,minx,miny,maxx,maxy\na,a.laz,,,1,0,0,1\n", "minx < maxx"),
    ("id,url,sha256,point_count,minx,miny,maxx,maxy\na,a.laz,,,0,0,nan,1\n", "finite"),
    ("id,url,sha256,point_count,wkt\na,a.laz,,,POLYGON((0 0\n", "WKT cannot be parsed"),
    ("id,url,sha256,point_count,minx,miny,maxx,maxy\na,a.laz,,,0,0,1,1\na,b.laz,,,0,0,1,1\n",
     "ids must be unique; repeated: a"),
])
def test_bad_csv(tmp_path: Path, text: str, rule: str) -> None:
    with pytest.raises(TileError, match=rule):
        parse_tile_index(text.encode(), source=str(tmp_path / "i.csv"), default_crs=CRS, allowed_schemes=ALLOWED)


def test_index_not_found_and_not_text(tmp_path: Path) -> None:
    with pytest.raises(TileError, match="tile index not found"):
        load_tile_index(str(tmp_path / "nope.geojson"), default_crs=CRS, allowed_schemes=ALLOWED)
    with pytest.raises(TileError, match="not UTF-8"):
        parse_tile_index(b"\xff\xfe\x00", source="x.csv", default_crs=CRS, allowed_schemes=ALLOWED)
    with pytest.raises(SecurityError, match="scheme 'file' is not allowed"):
        load_tile_index(f"file://{tmp_path}/i.csv", default_crs=CRS, allowed_schemes=["https"])


# -- selection ---------------------------------------------------------------------------------


def test_select_tiles_along_a_trajectory(tmp_path: Path) -> None:
    idx = _grid_index(tmp_path)
    # along y = 2460250 (the middle of row j=0), from x = 800100 to 800700: tiles t00 and t10
    traj = np.column_stack([np.linspace(800100, 800700, 50), np.full(50, 2460250.0), np.zeros(50)])
    assert [t.id for t in select_tiles(idx, traj, buffer_m=100)] == ["t00", "t10"]
    # a 280 m buffer reaches into row j=1 (y >= 2460500) but not column i=2 (x >= 801000)
    assert [t.id for t in select_tiles(idx, traj[:, :2], buffer_m=280)] == ["t00", "t01", "t10", "t11"]
    # a single standing point
    assert [t.id for t in select_tiles(idx, traj[:1], buffer_m=0)] == ["t00"]


def test_buffer_in_metres_for_a_feet_crs(tmp_path: Path) -> None:
    """EPSG:2994 is in feet: 100 m is 328 ft, so a tile 200 ft away is selected and one 400 ft away is not."""
    feats = [_feature("near", "n.laz", (1200, 0, 2000, 1000)), _feature("far", "f.laz", (1400, 2000, 2000, 3000))]
    (tmp_path / "i.geojson").write_bytes(_geojson(feats, crs="EPSG:2994"))
    idx = load_tile_index(str(tmp_path / "i.geojson"), default_crs=CRS, allowed_schemes=ALLOWED)
    traj = np.array([[1000.0, 0.0], [1000.0, 1000.0]])
    assert [t.id for t in select_tiles(idx, traj, buffer_m=100)] == ["near"]


def test_no_tile_near_the_trajectory(tmp_path: Path) -> None:
    idx = _grid_index(tmp_path)
    far = np.array([[700000.0, 2460000.0, 0.0], [700100.0, 2460000.0, 0.0]])
    with pytest.raises(TileError, match=r"index\.geojson: no tile is near the trajectory \(none within 100 m\)"):
        select_tiles(idx, far, buffer_m=100)
    with pytest.raises(TileError, match="NaN or Inf"):
        select_tiles(idx, np.array([[np.nan, 0.0]]), buffer_m=100)


def test_trajectory_to_index_crs_roundtrip() -> None:
    frame = EnuFrame(22.30, 114.17, 5.0)
    enu = np.array([[0.0, 0.0, 0.0], [100.0, -50.0, 2.0]])
    pts = trajectory_to_index_crs(frame, enu, CRS)
    np.testing.assert_allclose(frame.crs_to_enu(pts, CRS), enu, atol=1e-6)


# -- footprint check ---------------------------------------------------------------------------


def test_points_outside_footprint_means_wrong_crs(tmp_path: Path, rng: np.random.Generator) -> None:
    frame = EnuFrame(22.30, 114.17, 0.0)
    enu = np.column_stack([rng.uniform(-100, 100, 2000), rng.uniform(-100, 100, 2000), rng.uniform(0, 20, 2000)])
    pts = frame.enu_to_crs(enu, CRS)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    entry = TileEntry("t", "file:///t.laz", box(lo[0], lo[1], hi[0], hi[1]))
    f = tmp_path / "t.laz"
    write_las(f, pts)  # no CRS in the file
    right = read_las_enu(f, frame, crs_fallback=CRS)
    verify_footprint(right, entry, frame, CRS)
    wrong = read_las_enu(f, frame, crs_fallback="EPSG:32651")  # the neighbouring UTM zone
    with pytest.raises(TileError, match=r"t\.laz: 100% of the tile's points fall outside the footprint of tile "
                                        r"'t' in the index — wrong CRS\?"):
        verify_footprint(wrong, entry, frame, CRS)


def test_read_tile_checks_count_footprint_and_clips(tmp_path: Path, rng: np.random.Generator) -> None:
    from agloc.als.tiles import read_tile

    frame = EnuFrame(22.30, 114.17, 0.0)
    enu = np.column_stack([rng.uniform(-100, 100, 3000), rng.uniform(-100, 100, 3000), rng.uniform(0, 20, 3000)])
    pts = frame.enu_to_crs(enu, CRS)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    f = tmp_path / "t.laz"
    write_las(f, pts, crs=CRS)
    entry = TileEntry("t", f.as_uri(), box(lo[0], lo[1], hi[0], hi[1]), point_count=3000)
    cloud = read_tile(entry, f, frame, CRS, footprint_enu=box(0, 0, 50, 50))
    assert 0 < len(cloud) < 3000 and cloud.points_enu[:, :2].min() >= 0
    stale = TileEntry("t", f.as_uri(), entry.footprint, point_count=2999)
    # named by the tile's id and URL first (the local path is the download cache's hash name)
    with pytest.raises(TileError, match=r"^tile 't' \(file://.*t\.laz, fetched to .*t\.laz\): the file holds 3000 "
                                        r"points but the index says tile 't' has 2999"):
        read_tile(stale, f, frame, CRS)
    f.write_bytes(bytes(4096))  # all zeros, as a server answering garbage with 200 OK sends it
    with pytest.raises(TileError, match=r"^tile 't' \(.*\): not a LAS/LAZ file"):
        read_tile(entry, f, frame, CRS)
    f.write_bytes(b"")
    write_las(f, pts, crs=CRS)
    moved = TileEntry("t", f.as_uri(), box(lo[0] + 5000, lo[1], hi[0] + 5000, hi[1]))
    with pytest.raises(TileError, match="fall outside the footprint of tile 't' in the index — wrong CRS"):
        read_tile(moved, f, frame, CRS)


def test_a_cached_copy_that_is_no_tile_is_dropped_from_the_cache(tmp_path):
    from agloc.als.corridor import drop_cached_tile

    cache = tmp_path / "cache"
    (cache / "ab").mkdir(parents=True)
    bad = cache / "ab" / "0123abcd.laz"
    bad.write_bytes(bytes(1024))
    drop_cached_tile(bad, cache)
    assert not bad.exists()
    in_place = tmp_path / "tiles" / "t.laz"  # a file:// tile outside the cache is the user's own file
    in_place.parent.mkdir()
    in_place.write_bytes(bytes(1024))
    drop_cached_tile(in_place, cache)
    assert in_place.exists()


def test_a_presigned_index_url_is_redacted_and_not_a_base_for_its_tiles():
    from agloc.als.tiles import parse_tile_index

    url = ("https://data.example.org/city/index.geojson?X-Amz-Credential=AKIAEXAMPLE%2F20261223&"
           "X-Amz-Security-Token=tok3n/with/slashes&X-Amz-Signature=5ec7e7")
    with pytest.raises(TileError) as err:
        parse_tile_index(b'{"type": "FeatureCollection", "features": 3}', source=url, default_crs=CRS,
                         allowed_schemes=["https"], base_is_local=False)
    msg = str(err.value)
    assert "'features' must be a list" in msg and "data.example.org/city/index.geojson" in msg
    assert "5ec7e7" not in msg and "tok3n" not in msg and "AKIAEXAMPLE" not in msg
    doc = ('{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"id": "t1", "url": '
           '"tiles/t1.laz"}, "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 1], '
           '[0, 0]]]}}]}')
    index = parse_tile_index(doc.encode(), source=url, default_crs=CRS, allowed_schemes=["https"],
                             base_is_local=False)
    assert index.tiles[0].url == "https://data.example.org/city/tiles/t1.laz"
    assert "5ec7e7" not in index.source and index.source.startswith("https://data.example.org/city/index.geojson?")
