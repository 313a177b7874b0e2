"""The city map of a release: the ALS around every drive of a city, and the database lattice on it.

A cross-modal place-recognition database is a map, not a list of images: a method ranks point
clouds of the city against a query image. The release therefore carries, once per city, the ALS
around all of the city's drives (``<city>/map/cells/``, the patch grid at the release
resolution) and a lattice of **map items** over it (``<city>/map/items.txt``): one item per
``database_spacing_m`` square where a ground camera can stand, within ``database_reach_m`` of an
image of any sequence of the city. An item's point cloud is defined by one rule and never stored:
the map's ALS within ``item_radius_m`` (horizontally) of the item's position
(``agloc.dataset.Release.item_cloud``).

Where a ground camera can stand: a lattice square whose released ALS holds ground-class points
(``als.ground_classes``) and no building-class point (``als.building_classes``): streets,
squares, sidewalks and parks, also under trees; not roofs, not inside buildings. An ALS without
any ground-class point in the map (unclassified tiles) takes every square without building
points, its height from the lowest point. An item stands at the square's centre, at the mean
ground height of the square plus the city's camera height: the median height of its released
cameras above the ground square under them, so items and query cameras compare in 3-D.

The map covers every cell (``packaging.als_patch_size_m``) within ``max(database_reach_m +
item_radius_m, camera_radius_m)`` of an image (by the cell's centre and half diagonal), so every
item's crop and every camera crop up to ``camera_radius_m`` lie inside it. Cells are cut from the
ALS exactly as the sequences' patches are (``agloc.release.package``: voxels nest in cells), so a map
cell and a sequence patch of the same cell hold the same points.

Frames: everything is in the city ENU (map) frame, metres.
"""

from __future__ import annotations

import json
import logging
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

from agloc.config import CityConfig
from agloc.errors import ReleaseError
from agloc.io import release_files as rf
from agloc.types import JsonObject

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

MAP_DIR = "map"
"""The city map's folder inside ``<release>/<city>/`` (a sequence may not be named so)."""
MAP_FORMAT = "agloc-city-map-1"

AlsReader = Callable[[tuple[float, float, float, float]], dict[str, np.ndarray]]


def cell_name(cell: tuple[int, int], fmt: str) -> str:
    """File name of map cell (i, j): covers [i*s, (i+1)*s) x [j*s, (j+1)*s) in the map frame."""
    return f"cell_{cell[0]}_{cell[1]}.{fmt}"


def item_key(city: str, n: int) -> str:
    """``city/map/NNNNNN``: the key of map item ``n`` (the database's item keys)."""
    return rf.item_key(city, MAP_DIR, f"{n:06d}")


def is_map_key(key: str) -> bool:
    parts = key.split("/")
    return len(parts) == 3 and parts[1] == MAP_DIR


@dataclass(frozen=True)
class CityMapSummary:
    """What ``write_city_map`` wrote (also ``<city>/map/map.json``)."""

    format: str
    city: str
    cell_m: float
    resolution_m: float
    cell_format: str
    cells: list[str]
    n_points: int
    lattice_spacing_m: float
    reach_m: float
    item_radius_m: float
    camera_radius_m: float
    camera_height_m: float
    n_items: int
    n_candidates: int
    n_not_standable: int
    ground_rule: str

    def to_dict(self) -> JsonObject:
        return asdict(self)


def camera_positions(release_dir: Path, city: str, sequences: Sequence[str]) -> np.ndarray:
    """(M, 3) camera centres of every released image of the city's packaged ``sequences``, map frame."""
    out = []
    for seq in sequences:
        base = Path(release_dir) / city / seq
        poses = rf.read_poses(base / "poses.txt")
        T_cam_lidar = rf.read_calibration(base / "calib").T_cam_lidar
        out.append((poses @ np.linalg.inv(T_cam_lidar))[:, :3, 3])
    return np.vstack(out) if out else np.zeros((0, 3))


def union_reader(readers: Sequence[AlsReader]) -> AlsReader:
    """One reader over several (each sequence's corridor store): a point two corridors share is kept once.

    Both corridors hold it from the same tile through the same reprojection, so its rows are equal
    to the bit and a row-wise ``unique`` on the coordinates removes the copy.
    """
    if not readers:
        raise ReleaseError("union_reader: no ALS reader given")

    def read(box: tuple[float, float, float, float]) -> dict[str, np.ndarray]:
        parts = [r(box) for r in readers]
        if len(parts) == 1:
            return parts[0]
        cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        pts = np.ascontiguousarray(cols["points_enu"], dtype=np.float64)
        if len(pts) == 0:
            return cols
        _, first = np.unique(pts.view(np.dtype((np.void, 24))).ravel(), return_index=True)
        first.sort()
        return {k: v[first] for k, v in cols.items()}

    return read


def work_reader(work_root: Path, city: CityConfig) -> AlsReader:
    """The city's ALS from a build's work folder: every sequence's corridor store, as one reader."""
    from agloc.als.cells import CellStore
    from agloc.build.work import WorkRoot

    stores = []
    for s in city.sequences:
        index = WorkRoot(Path(work_root)).sequence(city.name, s.name).als_points
        if not index.is_file():
            raise ReleaseError(f"{index}: the ALS store of {city.name}/{s.name} is missing; build the sequence first")
        stores.append(CellStore(index).read_box)
    return union_reader(stores)


_CELL_THREADS = 2  # map cells prepared at once


def _in_order(fn: Callable[[T], R], items: Sequence[T], threads: int) -> Iterator[R]:
    """``fn`` of each item, in order, computed by ``threads`` threads at most ``2 * threads`` items
    ahead; an error is raised at its item, once the items in flight are done (no new one starts)."""
    from concurrent.futures import Future, ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="agloc-map") as pool:
        pending: deque[Future[R]] = deque()
        it = iter(items)
        for item in it:
            pending.append(pool.submit(fn, item))
            if len(pending) >= 2 * threads:
                break
        while pending:
            got = pending.popleft().result()
            for item in it:
                pending.append(pool.submit(fn, item))
                break
            yield got


def _covering_cells(cams_xy: np.ndarray, cover_m: float, cell_m: float) -> list[tuple[int, int]]:
    """Cells whose square may come within ``cover_m`` of a camera (centre within cover + half diagonal)."""
    from scipy.spatial import cKDTree

    lo = np.floor((cams_xy.min(axis=0) - cover_m) / cell_m).astype(int)
    hi = np.floor((cams_xy.max(axis=0) + cover_m) / cell_m).astype(int)
    ii, jj = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    cells = np.column_stack([ii.ravel(), jj.ravel()])
    centres = (cells + 0.5) * cell_m
    d, _ = cKDTree(cams_xy).query(centres, k=1)
    keep = d <= cover_m + cell_m * np.sqrt(0.5)
    return [(int(a), int(b)) for a, b in cells[keep]]


def write_city_map(release_dir: Path, city: CityConfig, sequences: Sequence[str], als_reader: AlsReader,
                   progress: Callable[[int, int], None] | None = None) -> CityMapSummary:
    """Write ``<release_dir>/<city>/map/`` (cells, items.txt, map.json) for the packaged ``sequences``.

    als_reader: the city's ALS by plan box (``agloc.release.package.AlsReader``), e.g. ``union_reader`` over
    the sequences' corridor stores. Returns the summary written to map.json.
    """
    from scipy.spatial import cKDTree

    from agloc.release.package import _downsampled, map_crs_wkt2

    root = Path(release_dir) / city.name / MAP_DIR
    sp = city.processing.splits
    pk = city.processing.packaging
    cell_m, res, s = pk.als_patch_size_m, pk.als_resolution_m, sp.database_spacing_m
    cams = camera_positions(release_dir, city.name, sequences)
    if len(cams) == 0:
        raise ReleaseError(f"{city.name}: no released image to build the city map around")
    cover = max(sp.database_reach_m + sp.item_radius_m, sp.camera_radius_m)
    cells = _covering_cells(cams[:, :2], cover, cell_m)
    ground_cls = np.asarray(city.als.ground_classes, dtype=np.uint8)
    building_cls = np.asarray(city.als.building_classes, dtype=np.uint8)
    wkt = map_crs_wkt2(city)
    if root.exists():
        import shutil

        shutil.rmtree(root)
    (root / "cells").mkdir(parents=True)
    # per lattice square: ground points, their height sum, building points, lowest point
    keys: list[np.ndarray] = []
    n_ground: list[np.ndarray] = []
    z_ground: list[np.ndarray] = []
    n_build: list[np.ndarray] = []
    z_low: list[np.ndarray] = []
    written: list[str] = []
    n_points = 0

    def one_cell(c: tuple[int, int]) -> tuple[str, int, tuple[np.ndarray, ...]] | None:
        """Cell c's file written, with its point count and lattice squares' sums (None: no point)."""
        box = (c[0] * cell_m, c[1] * cell_m, (c[0] + 1) * cell_m, (c[1] + 1) * cell_m)
        v = _downsampled(als_reader(box), res)
        inside = np.all(np.floor(v.points[:, :2] / cell_m).astype(np.int64) == np.asarray(c), axis=1)
        v = v.subset(np.nonzero(inside)[0])
        if len(v) == 0:
            return None
        name = cell_name(c, pk.patch_format)
        rf.write_patch(root / "cells" / name, v.points, v.classification, intensity=v.intensity,
                       return_number=v.return_number, number_of_returns=v.number_of_returns, crs_wkt=wkt)
        sq = np.floor(v.points[:, :2] / s).astype(np.int64)
        code = sq[:, 0] * (1 << 32) + (sq[:, 1] & 0xFFFFFFFF)
        u, inv = np.unique(code, return_inverse=True)
        is_g = np.isin(v.classification, ground_cls)
        is_b = np.isin(v.classification, building_cls)
        low = np.full(len(u), np.inf)
        np.minimum.at(low, inv, v.points[:, 2])
        return name, len(v), (u, np.bincount(inv, weights=is_g, minlength=len(u)),
                              np.bincount(inv, weights=np.where(is_g, v.points[:, 2], 0.0), minlength=len(u)),
                              np.bincount(inv, weights=is_b, minlength=len(u)), low)

    # two cells at a time: reading, downsampling and writing a cell is mostly numpy, laspy and file
    # work that leaves the interpreter lock off; the results are taken in cell order
    for k, got in enumerate(_in_order(one_cell, sorted(cells), _CELL_THREADS)):
        if progress is not None:
            progress(k + 1, len(cells))
        if got is None:
            continue
        name, n, (u, ng_c, zg_c, nb_c, low) = got
        written.append(name)
        n_points += n
        keys.append(u)
        n_ground.append(ng_c)
        z_ground.append(zg_c)
        n_build.append(nb_c)
        z_low.append(low)
    if not written:
        raise ReleaseError(f"{city.name}: the ALS holds no point around the city's images; the city map is empty")
    code = np.concatenate(keys)  # squares nest in cells: no square spans two cells
    ng, zg, nb, zl = (np.concatenate(a) for a in (n_ground, z_ground, n_build, z_low))
    sq_i = code >> 32
    sq_j = ((code & 0xFFFFFFFF) ^ 0x80000000) - 0x80000000
    classified = bool(ng.sum() > 0)
    if classified:
        standable = (ng > 0) & (nb == 0)
        height = np.where(ng > 0, zg / np.maximum(ng, 1), np.nan)
        rule = "ground-class points and no building-class point in the square; height: mean ground point"
    else:
        standable = nb == 0
        height = zl
        rule = "no ground class in the ALS: every square without building-class points; height: lowest point"
    centres = (np.column_stack([sq_i, sq_j]).astype(np.float64) + 0.5) * s
    # the camera height above the ground square under each camera
    lookup = {int(cd): n for n, cd in enumerate(code)}
    cam_sq = np.floor(cams[:, :2] / s).astype(np.int64)
    cam_code = cam_sq[:, 0] * (1 << 32) + (cam_sq[:, 1] & 0xFFFFFFFF)
    rows = np.array([lookup.get(int(cd), -1) for cd in cam_code])
    ok = rows >= 0
    ok[ok] &= np.isfinite(height[rows[ok]])
    if not ok.any():
        raise ReleaseError(f"{city.name}: no released camera stands over a lattice square with ground points; "
                           "the camera height above the ALS ground cannot be measured")
    cam_h = float(np.median(cams[ok, 2] - height[rows[ok]]))
    d, _ = cKDTree(cams[:, :2]).query(centres, k=1)
    near = d <= sp.database_reach_m
    sel = near & standable & np.isfinite(height)
    order = np.lexsort((sq_j[sel], sq_i[sel]))
    pos = np.column_stack([centres[sel], height[sel] + cam_h])[order]
    n_items = len(pos)
    if n_items == 0:
        raise ReleaseError(f"{city.name}: no lattice square within {sp.database_reach_m} m of an image is standable "
                           f"({rule}); the database would be empty")
    rf.write_keyed_positions(root / "items.txt", [item_key(city.name, n) for n in range(n_items)], pos)
    summary = CityMapSummary(MAP_FORMAT, city.name, cell_m, res, pk.patch_format, written, n_points, s,
                             sp.database_reach_m, sp.item_radius_m, sp.camera_radius_m, round(cam_h, 3), n_items,
                             int(near.sum()), int((near & ~sel).sum()), rule)
    rf.write_text_atomic(root / "map.json", json.dumps(summary.to_dict(), indent=2, sort_keys=True) + "\n")
    log.info("%s: city map of %d cells (%d points), %d map items", city.name, len(written), n_points, n_items)
    return summary
