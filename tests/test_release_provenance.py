"""Provenance in the release: per-source licences (release.json, the README, STAC links), the ALS
survey dates, no build-machine paths in any file, and every file of the tree a STAC asset or link."""

from __future__ import annotations

import datetime
import json
import os
from pathlib import Path

import numpy as np
import pytest
from _release_scene import build_release, tiny_city
from shapely.geometry import box

from agloc.als.tiles import TileEntry
from agloc.config import load_city
from agloc.errors import TileError
from agloc.io.las import las_creation_date
from agloc.release.package import SequenceSummary
from agloc.release.tree import tile_inputs, verify_release, write_release

ALS_LICENSE = {"id": "CC-BY-4.0", "name": "Creative Commons Attribution 4.0", "url": "https://example.org/als-terms",
               "attribution": "Test survey office, 2020 survey"}
GROUND_LICENSE = {"id": "other", "name": "the test dataset's own terms", "url": "https://example.org/ground-terms",
                  "attribution": "Doe J (2020) A test dataset"}


def _write_las(path: Path, date: datetime.date | None) -> None:
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.01, 0.01, 0.01])
    header.creation_date = date
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.arange(5.0), np.arange(5.0), np.zeros(5)
    path.parent.mkdir(parents=True, exist_ok=True)
    las.write(str(path))
    if date is None:  # laspy writes today's date for None: zero the header's day and year as some writers do
        data = bytearray(path.read_bytes())
        data[90:94] = b"\0\0\0\0"
        path.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The tiny release written again as a build does it from a city file in its own folder, with
    local (file://) tiles inside and outside that folder and a bag named by its absolute path."""
    root = tmp_path_factory.mktemp("prov")
    release = build_release(root, degraded=True)
    doc = json.loads((release / "release.json").read_text())
    city_dir = root / "cities" / "testcity"
    city_dir.mkdir(parents=True)
    cfg = tiny_city().model_dump(mode="json")
    cfg["als"]["license"] = ALS_LICENSE
    cfg["sequences"][1].update(license=GROUND_LICENSE, source="Test dataset, pass 2")
    (city_dir / "city.yaml").write_text(json.dumps(cfg))  # JSON is YAML
    city = load_city(city_dir / "city.yaml")
    t1, t2, t3 = (city_dir / "als" / "tiles" / "t1.las", city_dir / "als" / "tiles" / "t2.las",
                  root / "elsewhere" / "t3.las")
    _write_las(t1, datetime.date(2021, 3, 4))
    _write_las(t2, datetime.date(2019, 12, 31))
    _write_las(t3, None)
    tiles = [TileEntry("t1", t1.as_uri(), box(0, 0, 1, 1), survey_date="2020-11-16"),
             TileEntry("t2", t2.as_uri(), box(0, 0, 1, 1)), TileEntry("t3", t3.as_uri(), box(0, 0, 1, 1))]
    bag = root / "bags" / "a.bag"
    inputs = tile_inputs("testcity", tiles, [str(t1), str(t2), str(t3)]) + [
        {"kind": "bag", "city": "testcity", "sequence": "loop1", "path": str(bag), "sha256": "1" * 64}]
    write_release(release, version=doc["version"], cities=[city],
                  summaries=[SequenceSummary.from_dict(s) for s in doc["sequences"]], inputs=inputs,
                  accuracy=doc["accuracy"])
    return root, release


def test_the_rewritten_release_verifies(built):
    _, release = built
    rep = verify_release(release)
    assert rep.ok, rep.problems


def test_licences_reach_release_json_readme_and_stac(built):
    import pystac

    _, release = built
    doc = json.loads((release / "release.json").read_text())
    prov = {(e["data"], e["sequence"]): e for e in doc["provenance"]}
    assert prov[("als", None)]["license"] == ALS_LICENSE and prov[("als", None)]["source"] == "Test survey office"
    assert prov[("ground", "loop2")]["license"] == GROUND_LICENSE
    assert prov[("ground", "loop3")]["license"] == {"id": "unknown", "name": None, "url": None, "attribution": None}
    readme = (release / "README.md").read_text()
    assert ("| ground | testcity | loop2 | Test dataset, pass 2 | other (the test dataset's own terms) | "
            "https://example.org/ground-terms | Doe J (2020) A test dataset |  |") in readme
    assert "| ground | testcity | loop1 | Test ground dataset | CC-BY-NC-SA-4.0 | " \
           "https://spdx.org/licenses/CC-BY-NC-SA-4.0.html |" in readme
    cat = pystac.Catalog.from_file(str(release / "stac" / "catalog.json"))
    col = next(iter(cat.get_children()))
    items = {i.id: i for i in col.get_items()}
    links = {i: {(lk.get_absolute_href(), lk.title) for lk in it.links if lk.rel == "license"}
             for i, it in items.items()}
    assert items["testcity-loop2"].properties["license"] == "other"
    assert ("https://example.org/ground-terms", "other: the test dataset's own terms") in links["testcity-loop2"]
    assert ("https://example.org/als-terms", "CC-BY-4.0: Creative Commons Attribution 4.0") in links["testcity-loop2"]
    # an unknown licence is 'other' with a link to the README, which says what is known
    assert items["testcity-loop3"].properties["license"] == "other"
    readme_links = {h for h, _ in links["testcity-loop3"] if h.endswith("README.md")}
    assert readme_links and Path(next(iter(readme_links))).resolve() == (release / "README.md").resolve()
    assert items["testcity-loop1"].properties["license"] == "other"
    assert items["testcity-loop1"].properties["agloc:licenses"] == ["CC-BY-4.0", "CC-BY-NC-SA-4.0"]
    assert {lk.get_absolute_href() for lk in col.links if lk.rel == "license"} >= {
        "https://example.org/als-terms", "https://example.org/ground-terms"}
    # every item and collection whose licence is 'other' links its terms (STAC's rule)
    for obj in [col, *items.values()]:
        lic = obj.license if obj is col else obj.properties["license"]
        assert lic != "other" or any(lk.rel == "license" for lk in obj.links), obj.id


def test_als_survey_dates_from_the_index_or_the_las_header(built):
    _, release = built
    doc = json.loads((release / "release.json").read_text())
    tiles = {i["id"]: i for i in doc["inputs"] if i["kind"] == "tile"}
    assert (tiles["t1"]["survey_date"], tiles["t1"]["survey_date_source"]) == ("2020-11-16", "tile_index")
    assert (tiles["t2"]["survey_date"], tiles["t2"]["survey_date_source"]) == ("2019-12-31", "las_header")
    assert "survey_date" not in tiles["t3"]  # the header leaves it 0: nothing is made up
    als = next(e for e in doc["provenance"] if e["data"] == "als")
    assert als["survey_dates"] == ["2019-12-31", "2020-11-16"]
    assert als["survey_date_sources"] == ["las_header", "tile_index"]
    readme = (release / "README.md").read_text()
    assert "2019-12-31, 2020-11-16 (from las_header, tile_index)" in readme
    item = json.loads((release / "stac" / "testcity" / "testcity-loop1" / "testcity-loop1.json").read_text())
    assert item["properties"]["agloc:als_survey_dates"] == ["2019-12-31", "2020-11-16"]
    col = json.loads((release / "stac" / "testcity" / "collection.json").read_text())
    assert col["agloc:als_survey_dates"] == ["2019-12-31", "2020-11-16"]


def test_no_machine_paths_in_any_file_of_the_release(built):
    """The work folder, the city folder, the release's own absolute path, home, /tmp, the checkout
    and the interpreter's folders appear in no file of the release (text or binary: json, txt, md,
    LAS headers, ...); local tiles are named relative to their city file."""
    import sys
    import tempfile

    root, release = built
    repo = Path(__file__).resolve().parents[1]
    needles = {str(root.resolve()), str(release.resolve()), str(Path.home()), "/tmp/", "file://",
               os.path.realpath("/tmp") + "/", os.path.realpath(tempfile.gettempdir()) + "/", str(repo),
               os.getcwd(), sys.prefix, sys.base_prefix, "/work/"}
    files = [p for p in sorted(release.rglob("*")) if p.is_file()]
    assert {p.suffix for p in files} >= {".json", ".txt", ".md", ".tum", ".las", ".jpg", ".sha256"}
    for p in files:
        data = p.read_bytes()
        for n in needles:
            assert n.encode() not in data, (p.relative_to(release), n)
    doc = json.loads((release / "release.json").read_text())
    tiles = {i["id"]: i for i in doc["inputs"] if i["kind"] == "tile"}
    assert "url" not in tiles["t1"]
    assert (tiles["t1"]["path"], tiles["t1"]["path_base"]) == ("als/tiles/t1.las", "city_file")
    assert (tiles["t3"]["path"], tiles["t3"]["path_base"]) == ("t3.las", "file_name")
    assert all(len(t["sha256"]) == 64 for t in tiles.values())
    bag = next(i for i in doc["inputs"] if i["kind"] == "bag")
    assert bag["path"] == "a.bag"


def _stac_hrefs(release: Path) -> tuple[dict[Path, set[str]], set[Path]]:
    """(file -> ids of the STAC items and collections that hold it as an asset, files linked) of the
    release's STAC JSON files, local hrefs resolved against the file that names them."""
    assets: dict[Path, set[str]] = {}
    linked: set[Path] = set()
    for f in sorted((release / "stac").rglob("*.json")):
        doc = json.loads(f.read_text())
        for a in (doc.get("assets") or {}).values():
            assert "://" not in a["href"] and not a["href"].startswith("/"), (f.name, a["href"])
            assets.setdefault((f.parent / a["href"]).resolve(), set()).add(doc["id"])
        linked |= {(f.parent / lk["href"]).resolve() for lk in doc.get("links", []) if "://" not in lk["href"]}
    return assets, linked


def test_every_file_of_the_release_is_a_stac_asset(built):
    """Every file outside stac/ is an asset of an item or a collection (mirroring a collection's assets
    gets a release that reads), every STAC file is reached by a link; no href names a missing file."""
    _, release = built
    root = release.resolve()
    assets, linked = _stac_hrefs(release)
    files = {p.resolve() for p in release.rglob("*") if p.is_file()}
    rels = {p.relative_to(root).as_posix() for p in files}
    # the tree holds every kind of file the release has (else this test would prove little)
    assert {"testcity/loop1/quality.txt", "testcity/loop1/spans.json", "testcity/map/items.txt",
            "testcity/map/map.json", "splits/splits.json", "splits/test/queries.txt", "README.md",
            "release.json", "MANIFEST.sha256", "CHANGELOG.md"} <= rels
    assert any(r.startswith("testcity/map/cells/") for r in rels)
    data = {p for p in files if not p.relative_to(root).as_posix().startswith("stac/")}
    missing = sorted(p.relative_to(root).as_posix() for p in data - set(assets))
    assert not missing, missing
    unlinked = sorted(p.relative_to(root).as_posix() for p in files - data - linked)
    assert not unlinked, unlinked
    assert not {p for p in set(assets) | linked if not p.is_file()}
    # a sequence's files belong to its item, the map's and the release's to the city's collection
    holder = {p.relative_to(root).as_posix(): ids for p, ids in assets.items()}
    assert holder["testcity/loop1/quality.txt"] == holder["testcity/loop1/spans.json"] == {"testcity-loop1"}
    assert holder["testcity/map/items.txt"] == holder["splits/splits.json"] == holder["release.json"] == {"testcity"}
    col = json.loads((release / "stac" / "testcity" / "collection.json").read_text())
    cells = {k: a["href"] for k, a in col["assets"].items() if "/cells/" in a["href"]}
    assert all(k.endswith("_las") and not k.endswith("_") for k in cells), sorted(cells)  # one key a cell


def test_the_stac_catalog_passes_the_stac_json_schemas(built):
    """Catalog, collection and items against STAC 1.1's core JSON schemas (the copies pystac ships:
    nothing is fetched; the projection and point-cloud extensions' schemas are not shipped)."""
    from pystac import STACObjectType
    from pystac.validation import JsonSchemaSTACValidator

    _, release = built
    validator = JsonSchemaSTACValidator(allow_list=[])  # a schema not shipped raises instead of a download
    kinds = {"Catalog": STACObjectType.CATALOG, "Collection": STACObjectType.COLLECTION,
             "Feature": STACObjectType.ITEM}
    seen = []
    for f in sorted((release / "stac").rglob("*.json")):
        doc = json.loads(f.read_text())
        assert validator.validate_core(doc, kinds[doc["type"]], doc["stac_version"], href=str(f))
        seen.append(doc["type"])
    assert sorted(seen) == ["Catalog", "Collection", "Feature", "Feature", "Feature"]


def test_las_creation_date_and_the_index_survey_date(tmp_path):
    from agloc.als.tiles import parse_geojson_index

    p = tmp_path / "a.las"
    _write_las(p, datetime.date(2024, 2, 29))
    assert las_creation_date(p) == "2024-02-29"
    _write_las(p, None)
    assert las_creation_date(p) is None
    (tmp_path / "b.las").write_bytes(b"not a las file at all, just words" * 4)
    with pytest.raises(TileError, match="LASF"):
        las_creation_date(tmp_path / "b.las")
    feat = {"type": "Feature", "properties": {"id": "t", "url": "t.laz", "survey_date": "2020-11-16"},
            "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]]}}
    kw = {"source": str(tmp_path / "index.geojson"), "default_crs": "EPSG:2326", "allowed_schemes": ["file"],
          "base_is_local": True}
    (tmp_path / "t.laz").write_bytes(b"x")
    doc = {"type": "FeatureCollection", "features": [feat]}
    assert parse_geojson_index(json.dumps(doc), **kw).tiles[0].survey_date == "2020-11-16"
    feat["properties"]["survey_date"] = "16/11/2020"
    with pytest.raises(TileError, match="survey_date"):
        parse_geojson_index(json.dumps(doc), **kw)
    # a CSV index: an optional column, empty cells allowed
    from agloc.als.tiles import parse_csv_index

    head = "id,url,sha256,point_count,minx,miny,maxx,maxy,survey_date\n"
    rows = "t,t.laz,,,0,0,1,1,2020-11-16\nu,t.laz,,,1,0,2,1,\n"
    got = parse_csv_index(head + rows, **{**kw, "source": str(tmp_path / "index.csv")}).tiles
    assert [t.survey_date for t in got] == ["2020-11-16", None]
    with pytest.raises(TileError, match="survey_date"):
        parse_csv_index(head + "t,t.laz,,,0,0,1,1,2020-13-01\n", **{**kw, "source": str(tmp_path / "index.csv")})


def test_the_synthetic_tile_index_carries_the_survey_date(tmp_path):
    """``agloc synth``'s index gives the survey day it writes in the tiles' headers."""
    from agloc.als.tiles import parse_geojson_index
    from agloc.synthetic.writer import TileInfo, write_tile_index

    (tmp_path / "tiles").mkdir()
    (tmp_path / "tiles" / "tile_0.laz").write_bytes(b"x")
    info = TileInfo("tile_0", tmp_path / "tiles" / "tile_0.laz", (0.0, 0.0, 250.0, 250.0), "a" * 64, 1)
    kw = {"source": str(tmp_path / "index.geojson"), "default_crs": "EPSG:2326", "allowed_schemes": ["file"],
          "base_is_local": True}
    write_tile_index(tmp_path / "index.geojson", [info], "EPSG:2326", survey_date=datetime.date(2020, 11, 16))
    assert parse_geojson_index((tmp_path / "index.geojson").read_text(), **kw).tiles[0].survey_date == "2020-11-16"
    write_tile_index(tmp_path / "index.geojson", [info], "EPSG:2326")
    assert parse_geojson_index((tmp_path / "index.geojson").read_text(), **kw).tiles[0].survey_date is None
