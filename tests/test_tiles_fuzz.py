"""Property-based fuzzing of the tile-index parser: arbitrary input gives an AglocError, nothing else.

CI runs a bounded number of examples; ``AGLOC_FUZZ_EXAMPLES=5000`` (or ``AGLOC_FUZZ_PROFILE=...-long``)
runs many more locally.
"""

from __future__ import annotations

import json
import os

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agloc.als.tiles import TileIndex, parse_tile_index
from agloc.errors import AglocError

# CI: a bounded run of fixed examples (derandomized: a failure is a change, not chance). Long local run: AGLOC_FUZZ_EXAMPLES=<n> (as the other fuzz tests), or
# AGLOC_FUZZ_PROFILE=...-long (5000 examples).
_LONG = os.environ.get("AGLOC_FUZZ_EXAMPLES")
settings.register_profile("agloc-tiles-ci", max_examples=100, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("agloc-tiles-long", max_examples=int(_LONG or 5000), deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
_LONG_RUN = bool(_LONG) or os.environ.get("AGLOC_FUZZ_PROFILE", "").endswith("long")
PROFILE = settings.get_profile("agloc-tiles-long" if _LONG_RUN else "agloc-tiles-ci")

CRS = "EPSG:32650"
ALLOWED = ["https", "s3", "file"]


def _parse(data: bytes, source: str) -> None:
    try:
        idx = parse_tile_index(data, source=source, default_crs=CRS, allowed_schemes=ALLOWED)
    except AglocError as exc:
        assert source in str(exc)  # the message names the index
        return
    assert isinstance(idx, TileIndex) and idx.tiles  # a parse that succeeds has tiles


@settings(PROFILE)
@given(st.binary(max_size=2048), st.sampled_from(["/c/i.geojson", "/c/i.csv", "/c/index"]))
def test_arbitrary_bytes(data: bytes, source: str) -> None:
    _parse(data, source)


_numbers = st.one_of(st.integers(-10**20, 10**20), st.floats(allow_nan=True, allow_infinity=True), st.booleans())
_json = st.recursive(
    st.none() | _numbers | st.text(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=5),
    max_leaves=30,
)
_position = st.lists(_numbers, min_size=0, max_size=4)
_ring = st.lists(_position, min_size=0, max_size=6)
_geometry = st.one_of(
    _json,
    st.fixed_dictionaries({"type": st.sampled_from(["Polygon", "MultiPolygon", "Point"]),
                           "coordinates": st.one_of(st.lists(_ring, max_size=3),
                                                    st.lists(st.lists(_ring, max_size=2), max_size=2), _json)}),
)
_props = st.fixed_dictionaries(
    {},
    optional={"id": st.one_of(st.text(max_size=12), st.integers(), _json),
              "url": st.one_of(st.sampled_from(["a.laz", "../a.laz", "/abs.laz", "s3://b/k.laz", "https://h/x.laz",
                                                "file:///x.laz", "ftp://h/x", "a\x00.laz", "C:\\x.laz"]),
                               st.text(max_size=30), _json),
              "sha256": st.one_of(st.text(alphabet="0123456789abcdef", min_size=63, max_size=65), _json),
              "point_count": _json},
)
_feature = st.one_of(_json, st.fixed_dictionaries({"type": st.just("Feature"), "geometry": _geometry,
                                                   "properties": st.one_of(_props, _json)}))
_collection = st.fixed_dictionaries(
    {"type": st.sampled_from(["FeatureCollection", "Feature"]), "features": st.one_of(st.lists(_feature, max_size=4),
                                                                                       _json)},
    optional={"crs": st.one_of(st.sampled_from(["EPSG:2326", "EPSG:4978", "nonsense", ""]),
                               st.fixed_dictionaries({"type": st.just("name"),
                                                      "properties": st.fixed_dictionaries({"name": _json})}),
                               _json)},
)


@settings(PROFILE)
@given(_collection)
def test_structured_geojson(doc: dict) -> None:
    _parse(json.dumps(doc).encode(), "/c/i.geojson")


_cell = st.one_of(st.text(max_size=12), st.sampled_from(["", "0", "1e400", "nan", "-1", "a.laz", "../x",
                                                         "POLYGON((0 0,1 0,1 1,0 0))", "POLYGON((0 0"]))
_header = st.sampled_from(["id,url,sha256,point_count,minx,miny,maxx,maxy", "id,url,sha256,point_count,wkt",
                           "id,url", ""])


@settings(PROFILE)
@given(_header, st.lists(st.lists(_cell, min_size=0, max_size=9), max_size=5))
def test_structured_csv(header: str, rows: list[list[str]]) -> None:
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    for r in rows:
        w.writerow(r)
    _parse(f"{header}\n{buf.getvalue()}".encode(), "/c/i.csv")
