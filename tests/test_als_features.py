"""ALS features on seeded scenes: roofs found, façades completed on the true outer walls, formats."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import pytest
from als_scene import BUILDING, corridor_store, make_city, make_terrace, sample_als, tensor
from scipy.spatial import cKDTree

from agloc.als.features import (
    KIND_FACADE,
    KIND_GROUND,
    KIND_ROOF,
    extract_als_features,
    extract_als_features_streaming,
    load_features,
    plot_facades,
    save_features,
)
from agloc.config import RegistrationParams
from agloc.errors import AglocError, TileError

SPACING = 0.3


@pytest.fixture(scope="module")
def city():  # type: ignore[no-untyped-def]
    scene = make_city(seed=11, half_length_m=60.0)
    pts, cls = sample_als(scene, spacing_m=SPACING, seed=4)
    buildings = o3d.t.geometry.RaycastingScene()
    for m, c in zip(scene.meshes, scene.classes, strict=True):
        if c == BUILDING:
            buildings.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return scene, pts, cls, buildings


@pytest.fixture(scope="module")
def features(city):  # type: ignore[no-untyped-def]
    _, pts, cls, _ = city
    return extract_als_features(pts, cls, spacing_m=SPACING)


def _dist(rc: o3d.t.geometry.RaycastingScene, p: np.ndarray) -> np.ndarray:
    return rc.compute_distance(tensor(p.astype(np.float32))).numpy()


def test_kinds_and_roofs_on_buildings(city, features) -> None:  # type: ignore[no-untyped-def]
    _, pts, cls, buildings = city
    c = features.counts()
    assert c["ground"] > 0.5 * np.count_nonzero(cls == 2) * 0.5
    assert c["roof"] > 0.5 * np.count_nonzero(cls == BUILDING)
    roof = features.points[features.kind == KIND_ROOF]
    assert np.percentile(_dist(buildings, roof), 95) < 0.1
    assert np.all(np.abs(features.normals[features.kind == KIND_GROUND][:, 2]) > 0.9)


def test_facades_lie_on_true_walls(city, features) -> None:  # type: ignore[no-untyped-def]
    _, _, _, buildings = city
    fp = features.points[features.kind == KIND_FACADE]
    assert len(fp) > 1000
    mid = fp[(fp[:, 2] > 2.5) & (fp[:, 2] < 5.5)]  # away from the ground and the roof edges
    d = _dist(buildings, mid)
    # sub-spacing placement: the median façade point lies well within a sixth of the ALS spacing
    assert np.median(d) < SPACING / 6
    assert np.percentile(d, 75) < SPACING / 2


def test_facade_normals_are_horizontal_and_outward(features) -> None:  # type: ignore[no-untyped-def]
    f = features
    n = f.normals[f.kind == KIND_FACADE]
    p = f.points[f.kind == KIND_FACADE]
    np.testing.assert_allclose(n[:, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    roof = f.points[f.kind == KIND_ROOF]
    tree = cKDTree(roof[:, :2])
    d_in, _ = tree.query(p[:, :2] - 0.6 * n[:, :2])
    d_out, _ = tree.query(p[:, :2] + 0.6 * n[:, :2])
    assert np.mean(d_in < d_out) > 0.95


def test_outlines_follow_l_shaped_buildings(city, features) -> None:  # type: ignore[no-untyped-def]
    """Footprints are the buildings' own (alpha shapes, regularised), not hulls: no wall across an L."""
    _, _, _, buildings = city
    fp = features.points[features.kind == KIND_FACADE]
    d = _dist(buildings, fp[(fp[:, 2] > 2.5) & (fp[:, 2] < 5.5)])
    assert np.mean(d > 0.5) < 0.02
    assert d.max() < 1.0  # the convex or concave hull of an L put 0.5 % of them more than 1 m off


def test_step_between_roofs_stops_at_the_lower_roof() -> None:
    """A terrace: no wall between two equal roofs; the wall from a taller house down to its lower
    neighbour's roof only; outer walls down to the ground."""
    scene = make_terrace()
    pts, cls = sample_als(scene, spacing_m=SPACING, x_range=(-25.0, 55.0), half_width_m=30.0, seed=5)
    f = extract_als_features(pts, cls, spacing_m=SPACING)
    fp = f.points[f.kind == KIND_FACADE] @ scene.R_map_scene  # into the terrace's own axes
    inner = np.abs(fp[:, 1] - 6.0) < 5.0  # away from the block's front and back
    on = {x: fp[inner & (np.abs(fp[:, 0] - x) < 0.5)] for x in (0.0, 10.0, 20.0, 30.0)}
    assert len(on[10.0]) == 0  # A | B, both 12 m
    assert len(on[20.0]) > 100  # B (12 m) | C (6 m)
    assert on[20.0][:, 2].min() > 6.0 and on[20.0][:, 2].max() < 12.0
    for x in (0.0, 30.0):  # the ends of the block, facing open ground
        assert len(on[x]) > 300 and on[x][:, 2].min() < 0.5


def test_no_facade_along_a_crop_edge(city) -> None:  # type: ignore[no-untyped-def]
    """The ALS cut across the street's buildings (the edge of a tile, a region or the corridor): the
    cut ends the data, not the buildings, so no wall runs along it."""
    scene, pts, cls, _ = city
    ps = pts @ scene.R_map_scene
    keep = np.abs(ps[:, 0]) < 30.0  # across every building it meets, parallel to their end walls
    f = extract_als_features(pts[keep], cls[keep], spacing_m=SPACING)
    sel = f.kind == KIND_FACADE
    q, n = f.points[sel] @ scene.R_map_scene, f.normals[sel] @ scene.R_map_scene
    along = (30.0 - np.abs(q[:, 0]) < 1.0) & (np.sign(q[:, 0]) * n[:, 0] > np.cos(np.deg2rad(20.0)))
    assert np.count_nonzero(sel) > 10_000
    assert np.count_nonzero(along) == 0  # hull outlines completed 7,361 points along the cut


def test_without_facades(city) -> None:  # type: ignore[no-untyped-def]
    _, pts, cls, _ = city
    f = extract_als_features(pts, cls, spacing_m=SPACING, params=RegistrationParams(use_facades=False))
    assert f.counts()["facade"] == 0 and f.counts()["roof"] > 0


def _streamed(pts: np.ndarray, cls: np.ndarray) -> tuple[Any, tuple[float, float, float, float]]:
    """The streaming extraction's inputs over a scene's ALS points: a reader of a box, and the bounds."""

    def read(b: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray]:
        m = (pts[:, 0] >= b[0]) & (pts[:, 0] < b[2]) & (pts[:, 1] >= b[1]) & (pts[:, 1] < b[3])
        return pts[m], cls[m]

    return read, (float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()) + 1,
                  float(pts[:, 1].max()) + 1)


def test_streaming_matches_whole_area(city, features) -> None:  # type: ignore[no-untyped-def]
    _, pts, cls, _ = city

    read, bounds = _streamed(pts, cls)
    params = RegistrationParams(region_size_m=60.0, region_margin_m=30.0)
    parts = list(extract_als_features_streaming(read, bounds, spacing_m=SPACING, params=params))
    assert len(parts) > 2
    total = {k: sum(p.counts()[k] for p in parts) for k in ("ground", "roof", "facade")}
    whole = features.counts()
    for k, v in total.items():
        assert abs(v - whole[k]) <= 0.08 * whole[k], (k, v, whole[k])


def test_streaming_core_work_changes_nothing_in_the_core(city) -> None:  # type: ignore[no-untyped-def]
    """Dropping far ground, unconnected margin objects and their façades keeps the core's features exact."""
    from agloc.als.features import _extract

    _, pts, cls, _ = city
    core = (-30.0, -25.0, 20.0, 25.0)
    params = RegistrationParams()

    def in_core(f):  # type: ignore[no-untyped-def]
        p = f.points
        return f.select((p[:, 0] >= core[0]) & (p[:, 0] < core[2]) & (p[:, 1] >= core[1]) & (p[:, 1] < core[3]))

    # the thin-surface rule's wall scale is the core's in both (it is in streaming: each region its core's)
    full = in_core(_extract(pts, cls, SPACING, (2,), params, scale_core=core))
    lean = in_core(_extract(pts, cls, SPACING, (2,), params, core=core))
    assert full.counts() == lean.counts() and len(full) > 1000
    for f in (full, lean):
        order = np.lexsort(f.points.T)
        f.points, f.normals, f.kind = f.points[order], f.normals[order], f.kind[order]
    np.testing.assert_array_equal(full.points, lean.points)
    np.testing.assert_array_equal(full.kind, lean.kind)
    np.testing.assert_allclose(full.normals, lean.normals, atol=1e-6)


def test_streaming_workers_give_the_same_parts(city) -> None:  # type: ignore[no-untyped-def]
    _, pts, cls, _ = city

    read, bounds = _streamed(pts, cls)
    params = RegistrationParams(region_size_m=60.0, region_margin_m=30.0)
    one = list(extract_als_features_streaming(read, bounds, spacing_m=SPACING, params=params, workers=1))
    two = list(extract_als_features_streaming(read, bounds, spacing_m=SPACING, params=params, workers=2))
    assert len(one) == len(two) > 2
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.kind, b.kind)
    with pytest.raises(AglocError, match="workers"):
        list(extract_als_features_streaming(read, bounds, spacing_m=SPACING, params=params, workers=0))


def test_streaming_shared_outlines_change_no_byte(city, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A unit that reaches two cores takes its outline from the earlier region (_OutlineMemo): the parts
    are the same, byte for byte, as when every region draws every outline itself."""
    from agloc.als import features as als_features

    _, pts, cls, _ = city

    read, bounds = _streamed(pts, cls)
    params = RegistrationParams(region_size_m=40.0, region_margin_m=30.0)
    hits = []
    get = als_features._OutlineMemo.get

    def counted(self, key):  # type: ignore[no-untyped-def]
        hit = get(self, key)
        hits.append(hit is not None)
        return hit

    monkeypatch.setattr(als_features._OutlineMemo, "get", counted)
    shared = list(extract_als_features_streaming(read, bounds, spacing_m=SPACING, params=params, workers=1))
    assert sum(hits) > 0
    monkeypatch.setattr(als_features._OutlineMemo, "get", lambda self, key: None)
    own = list(extract_als_features_streaming(read, bounds, spacing_m=SPACING, params=params, workers=1))
    assert len(shared) == len(own) > 2
    for a, b in zip(shared, own, strict=True):
        for name, col in a.columns().items():
            assert col.tobytes() == b.columns()[name].tobytes(), name


def test_outline_memo_keys_and_forgets() -> None:
    from agloc.als.features import _outline_key, _OutlineMemo

    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 10, (50, 2))
    wall = rng.uniform(size=50) < 0.3
    key = _outline_key(xy, wall, 1.0, 0.5, 20.0)
    assert key == _outline_key(xy.copy(), wall.copy(), 1.0, 0.5, 20.0)
    flipped = wall.copy()
    flipped[7] = ~flipped[7]
    moved = xy.copy()
    moved[3, 1] = np.nextafter(moved[3, 1], np.inf)
    others = {_outline_key(xy, flipped, 1.0, 0.5, 20.0), _outline_key(moved, wall, 1.0, 0.5, 20.0),
              _outline_key(xy, wall, 1.0, 0.5, 21.0), _outline_key(xy[:-1], wall[:-1], 1.0, 0.5, 20.0)}
    assert key not in others and len(others) == 4
    memo = _OutlineMemo(keep=1)
    ring = [np.zeros((4, 2))]
    memo.put(b"a", 0, ring)
    memo.put(b"b", 1, [])
    assert memo.get(b"a") is ring and memo.get(b"b") == []
    memo.put(b"c", 2, [])
    assert memo.get(b"a") is None and memo.get(b"b") == [] and memo.get(b"c") == []


def test_save_load_plot_round_trip(tmp_path: Path, features) -> None:  # type: ignore[no-untyped-def]
    p = save_features(features, tmp_path / "f" / "als.npz")
    g = load_features(p)
    np.testing.assert_array_equal(g.points, features.points)
    np.testing.assert_array_equal(g.kind, features.kind)
    assert g.spacing_m == SPACING
    png = plot_facades(features, tmp_path / "facades.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.rglob("*.tmp*"))


def test_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(TileError, match="bad.npz: unreadable"):
        load_features(bad)
    with pytest.raises(TileError, match="not found"):
        load_features(tmp_path / "none.npz")
    with pytest.raises(TileError, match=r"shape \(N, 3\)"):
        extract_als_features(np.zeros((4, 2)), np.zeros(4, np.uint8), spacing_m=0.3)
    with pytest.raises(TileError, match="classification"):
        extract_als_features(np.zeros((4, 3)), np.zeros(3, np.uint8), spacing_m=0.3)
    with pytest.raises(AglocError, match="spacing_m"):
        extract_als_features(np.zeros((4, 3)), np.zeros(4, np.uint8), spacing_m=0.0)
    assert len(extract_als_features(np.zeros((0, 3)), np.zeros(0, np.uint8), spacing_m=0.3)) == 0


def _store_bytes(index: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(index.parent.glob("*.bin"))}


def test_region_cache_gives_the_uncached_store_byte_for_byte(tmp_path: Path, city) -> None:  # type: ignore[no-untyped-def]
    """The feature store from the region cache (every region a hit, or some) is the uncached one, and a
    region is recomputed exactly when its window's points, the parameters or a damaged entry say so."""
    from agloc.als.corridor import features_job

    _, pts, cls, _ = city
    params = RegistrationParams(region_size_m=60.0, region_margin_m=30.0).model_dump_json()
    cache = str(tmp_path / "cache")

    def run(name: str, p: np.ndarray, cache_dir: str | None, params_json: str = params) -> tuple[dict, dict]:
        als = corridor_store(tmp_path / name / "points", p, cls)
        out = tmp_path / name / "features" / "index.npz"
        counts = features_job(str(als), str(out), SPACING, (2,), (6,), params_json, cache_dir)
        return _store_bytes(out), counts

    plain, c0 = run("plain", pts, None)
    assert c0["cached_regions"] == c0["computed_regions"] == 0
    first, c1 = run("first", pts, cache)
    regions = c1["computed_regions"]
    assert c1["cached_regions"] == 0 and regions > 2
    again, c2 = run("again", pts, cache)
    assert (c2["cached_regions"], c2["computed_regions"]) == (regions, 0)
    assert first == plain and again == plain and c2["feature_points"] == c0["feature_points"]

    # one point moved: the regions whose window holds it are computed, the others come from the cache
    moved = pts.copy()
    k = int(np.argmin(np.abs(moved[:, 0] - moved[:, 0].min() - 5.0) + np.abs(moved[:, 1] - moved[:, 1].min() - 5.0)))
    moved[k, 2] += 0.5
    plain_moved, _ = run("plain-moved", moved, None)
    cached_moved, c3 = run("cached-moved", moved, cache)
    assert cached_moved == plain_moved and 1 <= c3["computed_regions"] < regions
    assert c3["cached_regions"] + c3["computed_regions"] == regions

    # damaged entries are computed again and rewritten (the store stays the same); other parameters miss
    for e in (tmp_path / "cache").rglob("*.npz"):
        e.write_bytes(e.read_bytes()[:100])
    damaged, c4 = run("damaged", pts, cache)
    assert damaged == plain and c4["computed_regions"] == regions
    assert run("repaired", pts, cache)[1]["cached_regions"] == regions
    other = RegistrationParams(region_size_m=60.0, region_margin_m=30.0, feature_k=12).model_dump_json()
    _, c5 = run("other-params", pts, cache, other)
    assert c5["cached_regions"] == 0
    # the registration's own settings (the ICP's, not the features') leave the entries valid
    icp = RegistrationParams(region_size_m=60.0, region_margin_m=30.0, max_iterations=7, num_threads=1,
                             robust_k_m=0.5).model_dump_json()
    assert run("icp-params", pts, cache, icp)[1]["cached_regions"] == regions


def test_region_cache_keys_on_every_parameter_the_features_read() -> None:
    """FEATURE_PARAMS is exactly the RegistrationParams fields agloc.als.features reads: one it reads
    but does not key on would serve stale features after a change of it."""
    import re

    import agloc.als.features as features_module
    from agloc.als.features import FEATURE_PARAMS

    source = Path(features_module.__file__).read_text()
    assert set(FEATURE_PARAMS) == set(re.findall(r"\bparams\.([a-z_0-9]+)", source)) - {"model_dump_json"}
    assert set(FEATURE_PARAMS) <= set(RegistrationParams.model_fields)


def _box_surface(lo: np.ndarray, hi: np.ndarray, step: float) -> np.ndarray:
    """Points on the top and the four sides of an axis-aligned box (a pier), as the ALS samples them."""
    out = []
    xs, ys, zs = (np.arange(a, b + 1e-9, step) for a, b in zip(lo, hi, strict=True))
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    out.append(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, hi[2])], 1))
    for x in (lo[0], hi[0]):
        gy, gz = np.meshgrid(ys, zs, indexing="ij")
        out.append(np.stack([np.full(gy.size, x), gy.ravel(), gz.ravel()], 1))
    for y in (lo[1], hi[1]):
        gx, gz = np.meshgrid(xs, zs, indexing="ij")
        out.append(np.stack([gx.ravel(), np.full(gx.size, y), gz.ravel()], 1))
    return np.concatenate(out)


def test_near_vertical_other_normals_turn_to_the_side_the_als_saw() -> None:
    """A pier's faces get outward normals and the side-known kind whatever sign the eigen-normal had; a
    lone wall, seen the same from both sides, keeps its side unknown; non-vertical normals are untouched."""
    from agloc.als.features import KIND_OTHER, KIND_OTHER_FACING, face_outward

    params = RegistrationParams()
    rng = np.random.default_rng(3)
    pier = _box_surface(np.array([0.0, 0.0, 0.0]), np.array([1.2, 4.0, 5.0]), 0.3)
    wall = np.stack([np.full(200, 20.0), rng.uniform(0, 6, 200), rng.uniform(0, 4, 200)], 1)
    pts = np.concatenate([pier, wall])
    centre = np.array([0.6, 2.0])
    # an eigen-normal of a vertical face has no meaningful sign: give every face +x / +y
    nrm = np.zeros((len(pts), 3), np.float32)
    on_x = np.isclose(pts[:, 0], 0.0) | np.isclose(pts[:, 0], 1.2) | (np.arange(len(pts)) >= len(pier))
    nrm[on_x, 0] = 1.0
    on_y = ~on_x & (np.isclose(pts[:, 1], 0.0) | np.isclose(pts[:, 1], 4.0))
    nrm[on_y, 1] = 1.0
    top = ~on_x & ~on_y
    nrm[top, 2] = 1.0
    faces = (on_x | on_y) & (np.arange(len(pts)) < len(pier))
    # the faces' middles: a corner or an edge point has its neighbours on two faces
    mid = faces & (pts[:, 2] > 1.0) & (pts[:, 2] < 4.0) & (pts[:, 1] > 0.5) & (pts[:, 1] < 3.5)
    mid |= faces & on_y & (pts[:, 2] > 1.0) & (pts[:, 2] < 4.0)
    out_n, kind = face_outward(pts, nrm, pts, params)
    outward = np.einsum("ij,ij->i", out_n[:, :2].astype(np.float64), pts[:, :2] - centre)
    assert np.all(kind[mid] == KIND_OTHER_FACING) and np.all(outward[mid] > 0), (
        np.count_nonzero(kind[mid] != KIND_OTHER_FACING), np.count_nonzero(outward[mid] <= 0))
    lone = np.arange(len(pts)) >= len(pier)
    assert np.all(kind[lone] == KIND_OTHER) and np.array_equal(out_n[lone], nrm[lone])
    assert np.all(kind[top] == KIND_OTHER) and np.array_equal(out_n[top], nrm[top])
    assert np.allclose(np.linalg.norm(out_n, axis=1), 1.0)


def _walls_and_a_parapet(rng: np.random.Generator, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ALS-like points (class 1) of six free-standing walls with 2 cm noise about their planes, and of a
    deck edge: its 1.2 m face at y = 0 and a parapet on top whose faces stand 8 and 18 cm back (the
    mix a neighbourhood sees at a viaduct's edge); a ground plane (class 2). Everything times ``scale``.
    Returns points, classes, and which points are the deck edge's."""
    walls = []
    for i in range(6):
        x0 = 30.0 + 6.0 * i
        u, z = rng.uniform(0.0, 5.0, 300), rng.uniform(0.3, 4.0, 300)
        walls.append(np.stack([np.full(300, x0) + rng.normal(0, 0.02, 300), 10.0 + u, z], 1))
    xs = np.arange(0.0, 12.0, 0.3)
    face = np.stack(np.meshgrid(xs, [0.0], np.arange(6.0, 7.2, 0.3), indexing="ij"), -1).reshape(-1, 3)
    back = [np.stack(np.meshgrid(xs, [y], np.arange(7.2, 8.2, 0.3), indexing="ij"), -1).reshape(-1, 3)
            for y in (0.08, 0.18)]
    edge = np.concatenate([face, *back])
    edge = edge + rng.normal(0, 0.02, edge.shape)
    gx, gy = np.meshgrid(np.arange(-5.0, 70.0, 0.5), np.arange(-5.0, 20.0, 0.5), indexing="ij")
    ground = np.stack([gx.ravel(), gy.ravel(), rng.normal(0, 0.02, gx.size)], 1)
    pts = np.concatenate([*walls, edge, ground]) * scale
    cls = np.concatenate([np.ones(len(pts) - len(ground), np.uint8), np.full(len(ground), 2, np.uint8)])
    is_edge = np.zeros(len(pts), bool)
    n_walls = sum(len(w) for w in walls)
    is_edge[n_walls:n_walls + len(edge)] = True
    return pts, cls, is_edge


def test_thick_other_surfaces_are_not_registration_planes_at_any_survey_noise() -> None:
    """A deck edge's face and parapet mixed in one neighbourhood is no plane a street scanner's face lies
    on: its points leave the 'other' kind, the walls stay; the same at three times the scale (a noisier
    survey: the limit is relative to the region's own surfaces, not a distance)."""
    from agloc.als.features import KIND_OTHER, KIND_OTHER_FACING, KIND_OTHER_MIXED

    for scale in (1.0, 3.0):
        pts, cls, is_edge = _walls_and_a_parapet(np.random.default_rng(5), scale)
        on = RegistrationParams(use_facades=False, als_voxel_m=0.05 * scale, ground_voxel_m=0.5 * scale)
        off = on.model_copy(update={"other_max_thickness_ratio": 0.0})
        tree = cKDTree(pts)
        n_edge = int(is_edge.sum())
        kept = {}
        for name, params in (("on", on), ("off", off)):
            f = extract_als_features(pts, cls, spacing_m=0.3 * scale, params=params)
            other = f.points[(f.kind == KIND_OTHER) | (f.kind == KIND_OTHER_FACING)]
            _, i = tree.query(other, k=1)
            kept[name] = (np.count_nonzero(is_edge[i]), np.count_nonzero(~is_edge[i] & (cls[i] == 1)))
            if name == "on":  # what the rule takes out of the refinement is kept, as mixed, for the coarse levels
                _, i = tree.query(f.points[f.kind == KIND_OTHER_MIXED], k=1)
                assert np.count_nonzero(is_edge[i]) > 0.5 * n_edge, (scale, np.count_nonzero(is_edge[i]))
            else:
                assert not np.any(f.kind == KIND_OTHER_MIXED)
        assert kept["off"][0] > 0.5 * n_edge, (scale, kept)  # without the rule the edge is an 'other' surface
        assert kept["on"][0] < 0.2 * kept["off"][0], (scale, kept)
        assert kept["on"][1] > 0.8 * kept["off"][1], (scale, kept)  # the walls stay


def test_thin_other_judges_against_the_candidates_median() -> None:
    """The limit is the ratio times the candidates' median thickness (of ``scale_from``'s where given); 0 is off."""
    from agloc.als.features import thin_other

    rng = np.random.default_rng(2)
    t = np.concatenate([rng.uniform(0.015, 0.035, 300), np.full(20, 0.1)])  # planes, then mixed edges
    ev = np.stack([np.ones_like(t), np.ones_like(t), t * t], 1)
    cand = np.ones(len(t), bool)
    cand[5] = False
    keep = thin_other(ev, cand, 1.25)
    assert np.array_equal(keep, cand & (t <= 1.25 * np.median(t[cand])))
    assert not keep[5] and not keep[300:].any() and keep[:300].mean() > 0.7
    assert np.array_equal(thin_other(ev, cand, 0.0), cand)
    # the scale from part of the candidates: the thinnest half alone makes the limit tighter
    thin_half = t <= np.median(t)
    tight = thin_other(ev, cand, 1.25, scale_from=thin_half)
    assert np.array_equal(tight, cand & (t <= 1.25 * np.median(t[cand & thin_half])))
    assert tight.sum() < keep.sum()
