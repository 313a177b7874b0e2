"""ALS cell stores: written part by part, read by cell and region; registration target windows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from als_scene import make_city, perturb, pose, sample_als, sample_mls

from agloc.als.cells import CellStore, CellStoreWriter, dilate, key_ij, plan_windows, points_cells
from agloc.als.features import (
    KIND_FACADE,
    KIND_GROUND,
    KIND_ROOF,
    AlsFeatures,
    extract_als_features,
    feature_store_writer,
    features_of_cells,
)
from agloc.config import RegistrationParams
from agloc.errors import AglocError
from agloc.frontend.registration import pose_error, prepare_target, register_submap

COLS = {"points": ("f8", 3), "cls": ("u1", 0)}


def _part(rng: np.random.Generator, n: int, lo: float, hi: float) -> dict[str, np.ndarray]:
    return {"points": rng.uniform(lo, hi, (n, 3)), "cls": rng.integers(0, 10, n).astype(np.uint8)}


def test_store_round_trip_by_cell_and_box(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    parts = [_part(rng, 500, -35.0, 20.0), _part(rng, 0, 0.0, 1.0), _part(rng, 300, 5.0, 60.0)]
    with CellStoreWriter(tmp_path / "s", 10.0, COLS) as w:
        for p in parts:
            w.add(p)
    store = CellStore(tmp_path / "s" / "index.npz")
    allp = np.concatenate([p["points"] for p in parts])
    allc = np.concatenate([p["cls"] for p in parts])
    assert store.n_rows == len(allp) and sum(store.cell_counts().values()) == len(allp)
    got = store.read_all()
    # every row once, each with its own class (rows sorted by cell, not lost or mixed)
    order_in = np.lexsort(allp.T)
    order_out = np.lexsort(got["points"].T)
    assert np.array_equal(got["points"][order_out], allp[order_in])
    assert np.array_equal(got["cls"][order_out], allc[order_in])
    box = (-12.0, 3.0, 17.5, 41.0)
    m = (allp[:, 0] >= box[0]) & (allp[:, 0] < box[2]) & (allp[:, 1] >= box[1]) & (allp[:, 1] < box[3])
    b = store.read_box(box)
    assert len(b["points"]) == int(m.sum()) > 0
    assert np.array_equal(np.sort(b["points"][:, 2]), np.sort(allp[m, 2]))
    # one cell: exactly its rows
    key = int(store.keys()[3])
    i, j = key_ij(np.array([key]))[0]
    c = store.read_cells([key, 12345])  # an unknown key adds nothing
    inside = (np.floor(allp[:, 0] / 10) == i) & (np.floor(allp[:, 1] / 10) == j)
    assert len(c["points"]) == int(inside.sum()) > 0


def test_store_is_whole_or_absent_and_damage_is_named(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    with pytest.raises(RuntimeError), CellStoreWriter(tmp_path / "s", 10.0, COLS) as w:
        w.add(_part(rng, 50, 0.0, 30.0))
        raise RuntimeError("killed part-way")
    assert not (tmp_path / "s").exists() and not list(tmp_path.iterdir())
    with CellStoreWriter(tmp_path / "s", 10.0, COLS) as w:
        w.add(_part(rng, 50, 0.0, 30.0))
        with pytest.raises(AglocError, match="column 'cls' has shape"):
            w.add({"points": np.zeros((3, 3)), "cls": np.zeros(2, np.uint8)})
        with pytest.raises(AglocError, match="columns"):
            w.add({"points": np.zeros((3, 3))})
    f = tmp_path / "s" / "points.bin"
    f.write_bytes(f.read_bytes()[:-8])
    with pytest.raises(AglocError, match=r"points\.bin.*damaged"):
        CellStore(tmp_path / "s")
    with pytest.raises(AglocError, match="not found"):
        CellStore(tmp_path / "none")


def test_a_rewritten_store_replaces_the_old_one(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    for n in (40, 70):
        with CellStoreWriter(tmp_path / "s", 5.0, COLS) as w:
            w.add(_part(rng, n, 0.0, 20.0))
    assert CellStore(tmp_path / "s").n_rows == 70
    assert [p.name for p in tmp_path.iterdir()] == ["s"]


def test_cells_and_windows() -> None:
    xy = np.array([[0.5, 0.5], [25.0, 3.0]])
    k = points_cells(xy, 10.0, 10.0)  # cells (0,0) and (2,0), each with its ring of 8
    assert len(k) == 15 and np.array_equal(dilate(k, 0), k)
    assert len(dilate(np.array([int(k[0])]), 1)) == 9
    counts = {int(c): 10 for c in k}
    a = points_cells(np.array([[0.5, 0.5]]), 10.0, 0.0)
    b = points_cells(np.array([[15.0, 0.5]]), 10.0, 0.0)
    far = points_cells(np.array([[500.0, 0.5]]), 10.0, 0.0)
    counts.update({int(far[0]): 10})
    w = plan_windows([a, b, far], counts, max_points=25)
    assert np.array_equal(w[0], w[1]) and set(a.tolist()) | set(b.tolist()) <= set(w[0].tolist())
    assert np.array_equal(w[2], far)  # the budget starts a new window
    w1 = plan_windows([a, b], counts, max_points=10)
    assert np.array_equal(w1[0], a) and np.array_equal(w1[1], b)  # a need over the budget alone


@pytest.mark.slow
def test_a_window_target_registers_as_the_whole_corridor(tmp_path: Path) -> None:
    """The window holds every feature within target_margin_m of the submap's cells, and its cells cut no
    voxel: the registration against it is the one against the whole corridor's target."""
    scene = make_city(seed=7, half_length_m=60.0)
    pts, cls = sample_als(scene, spacing_m=0.3, x_range=(-200.0, 200.0), seed=3)
    params = RegistrationParams()
    features = extract_als_features(pts, cls, spacing_m=0.3, params=params)
    with feature_store_writer(tmp_path / "f", params.store_cell_m, 0.3) as w:
        w.add(features.columns())
    store = CellStore(tmp_path / "f")
    whole = prepare_target(features, params)
    T = pose(scene, 0.0)
    src, ground = sample_mls(scene, T, seed=21)
    T_init = perturb(T, np.random.default_rng(5), horiz_m=2.0, vert_m=0.5, yaw_deg=1.0)
    src_map = src @ T_init[:3, :3].T + T_init[:3, 3]
    window = points_cells(src_map[:, :2], store.cell_m, params.target_margin_m)
    part = features_of_cells(store, window)
    assert 0 < len(part) < len(features)
    a = register_submap(src, T_init, whole, params, ground_mask=ground)
    b = register_submap(src, T_init, prepare_target(part, params), params, ground_mask=ground)
    assert a.accepted and b.accepted
    et, er = pose_error(b.T_map_anchor, a.T_map_anchor)
    # the same up to summation order (voxel means over the same points in another order)
    assert et < 1e-5 and er < 1e-5, (et, er)
    # each entry against the scale of its row and column: an off-diagonal entry 1e6 times below the
    # diagonal moves by more than its own 1e-4 between two poses a few micrometres apart
    scale = np.sqrt(np.outer(np.diag(a.information), np.diag(a.information)))
    assert np.all(np.abs(a.information - b.information) <= 1e-4 * scale)
    # and a window that misses the submap's surroundings does not: the check can fail
    far = features_of_cells(store, points_cells(src_map[:, :2] + 60.0, store.cell_m, 0.0))
    c = register_submap(src, T_init, prepare_target(far, params), params, ground_mask=ground)
    assert not c.accepted or pose_error(c.T_map_anchor, a.T_map_anchor)[0] > 1e-3


def test_a_submap_beyond_the_als_is_rejected_not_the_build(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A window with no features (the drive left the tiles' coverage) gives a rejected registration
    record naming the cause; the other submaps of the sequence still register."""
    import json
    from types import SimpleNamespace

    from agloc.als import targets
    from agloc.build import steps
    from agloc.build.records import SubmapRecord

    with feature_store_writer(tmp_path / "features", 10.0, 0.3) as w:
        w.add(features_of_cells_empty())
    npz = tmp_path / "s.npz"
    np.savez(npz, points_anchor=np.random.default_rng(0).uniform(-20, 20, (500, 3)).astype(np.float32))
    layout = SimpleNamespace(als_features=tmp_path / "features" / "index.npz",
                             registration_record=lambda i: tmp_path / "registration" / f"{i}.json")
    ctx = SimpleNamespace(layout=layout, city=SimpleNamespace(processing=SimpleNamespace(
        registration=RegistrationParams())))
    monkeypatch.setattr(targets, "target_windows", lambda _ctx: {0: np.array([12345], dtype=np.int64)})
    sub = SubmapRecord(0, 3, [1, 2, 3], np.eye(4), str(npz), 20.0, "POLYGON EMPTY")
    rec = steps.register_one_submap(ctx, sub)  # type: ignore[arg-type]
    assert not rec.accepted and "no ALS target around the submap" in rec.reason
    assert json.loads((tmp_path / "registration" / "0.json").read_text())["accepted"] is False
    targets.clear()


def features_of_cells_empty() -> dict[str, np.ndarray]:
    return {"points": np.zeros((0, 3)), "normals": np.zeros((0, 3), np.float32), "kind": np.zeros(0, np.uint8),
            "weight": np.zeros(0, np.float32)}


def test_read_box_returns_the_columns_asked_for(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    with CellStoreWriter(tmp_path / "s", 10.0, COLS) as w:
        w.add(_part(rng, 200, 0.0, 40.0))
    store = CellStore(tmp_path / "s")
    box = (5.0, 5.0, 25.0, 30.0)
    both = store.read_box(box)
    only = store.read_box(box, names=("cls",))
    assert set(only) == {"cls"} and np.array_equal(only["cls"], both["cls"]) and len(both["cls"]) > 0


def _features_box(rng: np.random.Generator, n: int, lo: float, hi: float) -> AlsFeatures:
    pts = np.column_stack([rng.uniform(lo, hi, (n, 2)), rng.normal(0.0, 3.0, n)])
    normals = np.tile([0.0, 0.0, 1.0], (n, 1)).astype(np.float32)
    kind = rng.choice([KIND_GROUND, KIND_ROOF, KIND_FACADE], n).astype(np.uint8)
    return AlsFeatures(pts, normals, kind, rng.uniform(0.5, 1.0, n).astype(np.float32), 0.3)


def _level_sets(target: object) -> list[np.ndarray]:
    return [np.unique(np.asarray(pc.points())[:, :3], axis=0) for pc, _ in target.levels]  # type: ignore[attr-defined]


def test_a_target_is_its_cells_pieces_made_once_per_cell(tmp_path: Path) -> None:
    """Two overlapping windows read from a store: the shared cells are prepared once (the second window
    makes only its own cells), each target equals the one made without the kept pieces, every level is
    the exact voxel means of the window (a cell cuts no voxel), and preparing twice gives the same arrays
    in the same order (small_gicp's parallel downsampling split voxels at its blocks and ordered its output
    by thread timing)."""
    import small_gicp

    from agloc.frontend.registration import CellPrep, cell_digest

    rng = np.random.default_rng(4)
    params = RegistrationParams()
    feats = _features_box(rng, 40_000, -25.0, 35.0)
    with feature_store_writer(tmp_path / "f", params.store_cell_m, 0.3) as w:
        w.add(feats.columns())
    store = CellStore(tmp_path / "f")
    keys = store.keys()
    ij = key_ij(keys)
    win_a, win_b = keys[ij[:, 0] <= 1], keys[ij[:, 0] >= 0]  # share the cells of column 0 and 1
    shared = np.intersect1d(win_a, win_b)
    assert 0 < len(shared) < min(len(win_a), len(win_b))
    kept: dict[bytes, CellPrep] = {}
    made: list[bytes] = []

    def memo(digest: bytes, make: object) -> CellPrep:
        if digest not in kept:
            made.append(digest)
            kept[digest] = make()  # type: ignore[operator]
        return kept[digest]

    def digests(keys: np.ndarray) -> set[bytes]:
        return {cell_digest(c["points"], c["kind"]) for c in (store.read_cells([k]) for k in keys.tolist())}

    a = prepare_target(features_of_cells(store, win_a), params, memo=memo)
    assert sorted(made) == sorted(digests(win_a)) and len(made) == len(win_a)
    made.clear()
    b = prepare_target(features_of_cells(store, win_b), params, memo=memo)
    assert sorted(made) == sorted(digests(np.setdiff1d(win_b, win_a)))  # the shared cells came from a
    plain = prepare_target(features_of_cells(store, win_b), params)
    for x, y in zip(b.levels, plain.levels, strict=True):
        assert np.array_equal(np.asarray(x[0].points()), np.asarray(y[0].points()))
    assert np.array_equal(b.fine_points, plain.fine_points) and np.array_equal(b.ground_z, plain.ground_z)
    again = prepare_target(features_of_cells(store, win_a), params)
    for x, y in zip(a.levels, again.levels, strict=True):
        assert np.array_equal(np.asarray(x[0].points()), np.asarray(y[0].points()))
    # exact voxel means of the whole window, no voxel split or repeated
    fa = features_of_cells(store, win_a)
    for got, v in zip(_level_sets(a), params.voxel_schedule_m, strict=True):
        want = np.asarray(small_gicp.voxelgrid_sampling(fa.points, v, num_threads=1).points())[:, :3]
        assert len(got) == len(want) and np.allclose(got, np.unique(want, axis=0), atol=1e-9)
    # features made in memory (rows in no cell order) give the same target, their rows grouped by cell
    shuffled = fa.select(rng.permutation(len(fa)))
    c = prepare_target(shuffled, params)
    for got, want in zip(_level_sets(c), _level_sets(a), strict=True):
        assert len(got) == len(want) and np.allclose(got, want, atol=1e-9)
    # the fine level keeps one real point a voxel (the first in row order): another point, the same voxels
    fine_v = min(params.voxel_schedule_m) / 2
    assert np.array_equal(np.unique(np.floor(c.fine_points / fine_v), axis=0),
                          np.unique(np.floor(a.fine_points / fine_v), axis=0))
    assert len(c.fine_points) == len(a.fine_points)


def test_a_cell_two_stores_hold_alike_is_prepared_once_in_a_process(tmp_path: Path) -> None:
    """agloc.als.targets keeps a cell's prepared piece by its content: a second sequence whose feature store
    holds some cells alike (whole regions shared by two drives) prepares only the cells that differ, and its
    target is the one made without the kept pieces."""
    from types import SimpleNamespace

    from agloc.als import targets
    from agloc.frontend import registration

    rng = np.random.default_rng(8)
    params = RegistrationParams()
    feats = _features_box(rng, 30_000, -25.0, 35.0)
    other = feats.select(np.ones(len(feats), bool))
    moved = other.points[:, 0] > 20.0  # the cells east of x = 20 m differ in the second store
    other.points[moved, 2] += 0.01
    ctxs = []
    for name, f in (("one", feats), ("two", other)):
        with feature_store_writer(tmp_path / name / "features", params.store_cell_m, 0.3) as w:
            w.add(f.columns())
        layout = SimpleNamespace(als_features=tmp_path / name / "features" / "index.npz")
        ctxs.append(SimpleNamespace(layout=layout, city=SimpleNamespace(processing=SimpleNamespace(registration=params))))
    keys = CellStore(tmp_path / "one" / "features").keys()
    made = 0
    real = registration.prepare_cell

    def counted(*args: object, **kw: object) -> object:
        nonlocal made
        made += 1
        return real(*args, **kw)  # type: ignore[arg-type]

    targets.clear()
    try:
        registration.prepare_cell = counted  # type: ignore[assignment]
        targets.target(ctxs[0], keys)  # type: ignore[arg-type]
        first = made
        made = 0
        second = targets.target(ctxs[1], keys)  # type: ignore[arg-type]
    finally:
        registration.prepare_cell = real  # type: ignore[assignment]
        targets.clear()
    east = {int(k) for k in keys.tolist() if (key_ij(np.array([k]))[0, 0] + 1) * params.store_cell_m > 20.0}
    assert first == len(keys) and 0 < made <= len(east) < len(keys)
    plain = prepare_target(features_of_cells(CellStore(tmp_path / "two" / "features"), keys), params)
    for x, y in zip(second.levels, plain.levels, strict=True):
        assert np.array_equal(np.asarray(x[0].points()), np.asarray(y[0].points()))
    assert np.array_equal(second.fine_points, plain.fine_points)
