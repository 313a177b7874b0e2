"""The city's fixed grid of ALS feature regions (agloc.als.regions, als.feature_area: regions): which
regions a corridor meets, which points and tiles their windows take, and that a second drive over them
finds every shared region's features in the cache, the same as the first drive's."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, box

from agloc.als.regions import corridor_regions, region_cores, windows_filter, windows_outline
from agloc.config import RegistrationParams


def _brute_regions(track: np.ndarray, buffer_m: float, size_m: float) -> set[tuple[int, int]]:
    line = LineString(track)
    out = set()
    for i in range(-20, 21):
        for j in range(-20, 21):
            if line.distance(box(i * size_m, j * size_m, (i + 1) * size_m, (j + 1) * size_m)) <= buffer_m:
                out.add((i, j))
    return out


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-300, 300), st.floats(-300, 300)), min_size=2, max_size=6),
       st.floats(0.5, 120.0), st.sampled_from([50.0, 100.0, 250.0]))
def test_corridor_regions_are_the_squares_within_the_buffer(pts, buffer_m, size_m) -> None:  # type: ignore[no-untyped-def]
    track = np.asarray(pts)
    if np.all(np.diff(track, axis=0) == 0):
        return
    got = corridor_regions([track], buffer_m, size_m)
    assert got == sorted(got)
    # the buffer is a polygon of segments: allow its chord error at the boundary
    assert set(got) <= _brute_regions(track, buffer_m + 1e-6, size_m)
    assert _brute_regions(track, buffer_m * (1 - 1e-2), size_m) <= set(got)


def test_corridor_regions_of_several_tracks_and_bad_tracks() -> None:
    a = np.array([[10.0, 10.0], [290.0, 10.0]])
    b = np.array([[10.0, 410.0], [10.0, 420.0]])
    assert corridor_regions([a], 20.0, 100.0) == [(i, j) for i in range(-1, 4) for j in (-1, 0)]
    both = corridor_regions([a, b], 20.0, 100.0)
    # no corridor along the jump from a's end to b's start
    assert (2, 2) not in both and (0, 4) in both and len(both) == 10 + 4
    assert corridor_regions([np.array([[5.0, 5.0]])], 1.0, 100.0) == [(0, 0)]
    # back along itself to a subnormal distance (hypothesis's example): no division by zero in the buffer
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = np.array([[0.0, 1.0], [0.0, 0.0], [1.0, 0.0], [0.0, 3.0727964364535048e-208]])
        assert corridor_regions([back], 1.0, 50.0) == [(-1, -1), (-1, 0), (0, -1), (0, 0)]
    with pytest.raises(ValueError, match="NaN"):
        corridor_regions([np.array([[0.0, 0.0], [np.nan, 1.0]])], 1.0, 100.0)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31), st.sampled_from([0.0, 10.0, 30.0, 120.0]))
def test_windows_filter_is_membership_of_the_grown_squares(seed, margin_m) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    size = 100.0
    regions = sorted({(int(i), int(j)) for i, j in rng.integers(-3, 3, size=(6, 2))})
    xy = rng.uniform(-500, 500, size=(5000, 2))
    xy[:50] = np.round(xy[:50] / 10.0) * 10.0  # on window edges: half-open like the features' read
    want = np.zeros(len(xy), bool)
    for x0, y0, x1, y1 in region_cores(regions, size):
        want |= ((xy[:, 0] >= x0 - margin_m) & (xy[:, 0] < x1 + margin_m)
                 & (xy[:, 1] >= y0 - margin_m) & (xy[:, 1] < y1 + margin_m))
    np.testing.assert_array_equal(windows_filter(regions, size, margin_m)(xy), want)
    outline = windows_outline(regions, size, margin_m)
    inside = shapely.contains_xy(outline, xy[50:, 0], xy[50:, 1])
    np.testing.assert_array_equal(inside, want[50:])


def _region_tiles(tmp_path: Path):  # type: ignore[no-untyped-def]
    """A 6 x 6 grid of 100 m tiles in UTM 50N around an ENU origin in Hong Kong."""
    from agloc.als.tiles import load_tile_index
    from agloc.geo import EnuFrame

    frame = EnuFrame(22.30, 114.17, 5.0)
    ox, oy = frame.enu_to_crs(np.zeros((1, 3)), "EPSG:32650")[0, :2]
    x0, y0 = np.floor(ox / 100) * 100 - 300, np.floor(oy / 100) * 100 - 300
    feats = []
    for i in range(6):
        for j in range(6):
            b = (x0 + i * 100, y0 + j * 100, x0 + (i + 1) * 100, y0 + (j + 1) * 100)
            ring = [[b[0], b[1]], [b[2], b[1]], [b[2], b[3]], [b[0], b[3]], [b[0], b[1]]]
            feats.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]},
                          "properties": {"id": f"t{i}{j}", "url": f"tiles/t{i}{j}.laz"}})
    import json

    f = tmp_path / "index.geojson"
    f.write_text(json.dumps({"type": "FeatureCollection", "features": feats,
                             "crs": {"type": "name", "properties": {"name": "EPSG:32650"}}}))
    return frame, load_tile_index(str(f), default_crs="EPSG:32650", allowed_schemes=["file"])


def test_region_tiles_are_those_the_windows_meet(tmp_path: Path) -> None:
    """Checked the other way round: each tile's footprint carried into ENU against the windows there."""
    from agloc.als.tiles import select_region_tiles
    from agloc.errors import TileError

    frame, index = _region_tiles(tmp_path)
    regions = [(-1, 0), (0, 0), (0, 1)]
    size, margin = 80.0, 15.0
    got = {t.id for t in select_region_tiles(index, frame, regions, size, margin)}
    windows = windows_outline(regions, size, margin)
    want, near = set(), set()
    for t in index.tiles:
        ring = np.asarray(shapely.segmentize(t.footprint, 5.0).exterior.coords)
        enu = frame.crs_to_enu(np.column_stack([ring, np.zeros(len(ring))]), "EPSG:32650")[:, :2]
        foot = shapely.Polygon(enu)
        if foot.intersects(windows):
            want.add(t.id)
        if foot.distance(windows) <= 1.5:
            near.add(t.id)
    assert want <= got <= near and 0 < len(want) < len(index.tiles)
    with pytest.raises(TileError, match="no tile meets the 1 ALS region"):
        select_region_tiles(index, frame, [(40, 40)], size, margin)


def test_a_second_drive_finds_the_shared_regions_in_the_cache(tmp_path: Path) -> None:
    """Two drives over one town, each keeping its own ALS: with the corridor (points within the buffer
    of its track) the second finds none of the first's regions in the cache; with whole regions of the
    fixed grid it finds every region both drives meet, and those regions' features are the first
    drive's, byte for byte (and those of an uncached run)."""
    from als_scene import corridor_store, make_city, sample_als

    from agloc.als.cells import CellStore
    from agloc.als.corridor import corridor_filter, features_job

    spacing = 0.35
    scene = make_city(seed=11, half_length_m=60.0)
    pts, cls = sample_als(scene, spacing_m=spacing, seed=4)
    size, margin, buffer_m = 40.0, 12.0, 12.0
    params = RegistrationParams(region_size_m=size, region_margin_m=margin).model_dump_json()
    lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
    mid = 0.5 * (lo + hi)
    first = np.array([[lo[0] + 5, mid[1] - 10], [hi[0] - 5, mid[1] - 10]])  # along the town
    second = np.array([[lo[0] + 5, mid[1] + 6], [mid[0] + 10, mid[1] + 6]])  # a shorter, parallel drive
    cache = str(tmp_path / "cache")

    def build(name: str, keep: np.ndarray, cores: tuple | None, cache_dir: str | None = cache):  # type: ignore[no-untyped-def]
        store = corridor_store(tmp_path / name / "points", pts[keep], cls[keep])
        out = tmp_path / name / "features" / "index.npz"
        return out, features_job(str(store), str(out), spacing, (2,), (6,), params, cache_dir, cores)

    # the corridor: the second drive's windows hold other points than the first's
    build("c1", corridor_filter(first, buffer_m)(pts[:, :2]), None)
    _, c2 = build("c2", corridor_filter(second, buffer_m)(pts[:, :2]), None)
    assert c2["cached_regions"] == 0 and c2["computed_regions"] > 0

    met1 = corridor_regions([first], buffer_m, size)
    met2 = corridor_regions([second], buffer_m, size)
    shared = sorted(set(met1) & set(met2))
    assert shared and set(met2) - set(met1)

    def regions_build(name: str, met: list, cache_dir: str | None = cache):  # type: ignore[no-untyped-def]
        return build(name, windows_filter(met, size, margin)(pts[:, :2]), tuple(region_cores(met, size)), cache_dir)

    f1, r1 = regions_build("r1", met1)
    assert r1["cached_regions"] == 0 and r1["computed_regions"] == len(met1)
    f2, r2 = regions_build("r2", met2)
    assert (r2["cached_regions"], r2["computed_regions"]) == (len(shared), len(met2) - len(shared))
    fp, rp = regions_build("r2-plain", met2, None)
    assert rp["cached_regions"] == rp["computed_regions"] == 0

    def rows(store_index: Path, core: tuple) -> dict[str, np.ndarray]:
        return CellStore(store_index).read_box(core)

    for core in region_cores(shared, size):
        a, b, c = rows(f1, core), rows(f2, core), rows(fp, core)
        assert len(a["points"]) > 0
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
            np.testing.assert_array_equal(a[k], c[k])


@pytest.mark.slow
def test_two_drives_of_a_synthetic_city_share_their_regions(tmp_path: Path) -> None:
    """The build's own stages (tile selection, download, ALS stage) over two simulated drives with
    ``als.feature_area: regions``: the second drive computes only the regions the first did not make,
    its store holds every point of the tiles within their windows, and its shared regions' features
    are the first drive's."""
    import yaml

    from agloc.als.cells import CellStore
    from agloc.als.download import city_fetch_limits
    from agloc.build import steps
    from agloc.build.context import SequenceContext
    from agloc.synthetic import simulate

    city = tmp_path / "city"
    simulate(city, length_m=300.0, seed=1, drives=3, margin_m=30.0, pitch_m=40.0, als_spacing_m=0.5,
             camera_rate_hz=0.2, lidar_azimuth_step_deg=4.0)
    doc = yaml.safe_load((city / "city.yaml").read_text())
    doc["als"]["feature_area"] = "regions"
    doc.setdefault("processing", {}).setdefault("registration", {}).update(
        {"region_size_m": 50.0, "region_margin_m": 15.0})
    (city / "city.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    work = tmp_path / "work"
    got = {}
    for seq in ("seq01", "seq02"):
        ctx = SequenceContext(city / "city.yaml", seq, work)
        steps.stage_ingest(ctx)
        chosen = steps.stage_select_tiles(ctx)
        fetched = [(t.id, steps.fetch_tile(t.url, t.sha256, str(work / "cache" / "tiles"), city_fetch_limits(ctx.city)))
                   for t in chosen]
        summary = steps.stage_als(ctx, fetched)
        track = steps._initial(ctx).positions[:, :2]
        met = corridor_regions([track], ctx.city.als.buffer_m, 50.0)
        got[seq] = (ctx, met, summary)
    (c1, met1, s1), (c2, met2, s2) = got["seq01"], got["seq02"]
    shared = sorted(set(met1) & set(met2))
    assert shared and set(met2) - set(met1)
    # a region with no ALS in its window (beyond the city) is neither
    assert s1.cached_regions == 0 and 0 < s1.computed_regions <= len(met1)
    assert s2.cached_regions == len(shared) and s2.computed_regions <= len(met2) - len(shared)
    f1, f2 = CellStore(c1.layout.als_features), CellStore(c2.layout.als_features)
    for core in region_cores(shared, 50.0):
        a, b = f1.read_box(core), f2.read_box(core)
        assert len(a["points"]) > 0
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    # the store: every point within the windows, none outside (a point of the windows is in both drives')
    p1 = CellStore(c1.layout.als_points).read_all(names=("points_enu",))["points_enu"]
    assert windows_filter(met1, 50.0, 15.0)(p1[:, :2]).all()
    # a region's window is whole where the drives share it: the same points in both stores
    for x0, y0, x1, y1 in region_cores(shared, 50.0):
        w = (x0 - 15.0, y0 - 15.0, x1 + 15.0, y1 + 15.0)
        pa = CellStore(c1.layout.als_points).read_box(w, names=("points_enu",))["points_enu"]
        pb = CellStore(c2.layout.als_points).read_box(w, names=("points_enu",))["points_enu"]
        np.testing.assert_array_equal(pa, pb)
