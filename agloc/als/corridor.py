"""The ALS corridor of a sequence: its points held in a cell store, its features made in a worker process.

The ``als_features`` stage (``agloc.build.steps.stage_als``) reads the fetched tiles a tile at a time into
the corridor's cell store (``agloc.als.cells``: never the whole corridor in memory), keeping the
points within ``als.buffer_m`` of the initial trajectory (``als.feature_area: corridor``) or those of
the whole regions of the city's grid that the buffered trajectory meets (``regions``, with their
margins: :mod:`agloc.als.regions`), then extracts the registration features region by region into a
second store, in a spawned process (:func:`features_in_process`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

ALS_POINT_COLUMNS: dict[str, tuple[str, int]] = {
    "points_enu": ("f8", 3), "classification": ("u1", 0), "intensity": ("u2", 0), "return_number": ("u1", 0),
    "number_of_returns": ("u1", 0)}
"""The corridor's ALS columns in its cell store (dtype, width)."""


Bounds = tuple[float, float, float, float]

FeaturesJob = tuple[str, str, float, tuple[int, ...], tuple[int, ...], str, str | None, tuple[Bounds, ...] | None]
""":func:`features_job`'s arguments, in order (a tuple, for a process pool)."""


def features_job(als_index: str, features_index: str, spacing_m: float, ground_classes: tuple[int, ...],
                 building_classes: tuple[int, ...], params_json: str, cache_dir: str | None = None,
                 cores: tuple[Bounds, ...] | None = None) -> dict[str, int]:
    """ALS features of the corridor's cell store, region by region (``extract_als_features_streaming``:
    memory bounded by one region and its margin), into the features' cell store; the feature counts and
    the regions found in and added to the region cache at ``cache_dir`` (:mod:`agloc.als.region_cache`;
    None: no cache). The store is the same byte for byte with or without the cache. cores: the regions
    (ENU boxes) of the city's fixed grid the store holds whole (``als.feature_area: regions``,
    :mod:`agloc.als.regions`); None: a grid from the store's corner."""
    from agloc.als.cells import CellStore
    from agloc.als.features import extract_als_features_streaming, feature_store_writer, region_cache_settings
    from agloc.als.region_cache import RegionCache
    from agloc.config import RegistrationParams

    params = RegistrationParams.model_validate_json(params_json)
    # the parameters as validated (defaults filled in, one spelling), so equal settings give one key
    cache = None if cache_dir is None else RegionCache(
        cache_dir, region_cache_settings(spacing_m, ground_classes, building_classes, params))
    als = CellStore(als_index)
    c = als.cell_m
    x0, y0, x1, y1 = als.bounds
    # region cores on multiples of the cell size, so each stored feature cell lies in one region
    bounds = (np.floor(x0 / c) * c, np.floor(y0 / c) * c, (np.floor(x1 / c) + 1) * c, (np.floor(y1 / c) + 1) * c)

    def read_region(b: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray]:
        cols = als.read_box(b, names=("points_enu", "classification"))
        return cols["points_enu"], cols["classification"]

    counts = {"feature_points": 0, "facade_points": 0, "roof_points": 0}
    with feature_store_writer(Path(features_index).parent, c, spacing_m) as out:
        for part in extract_als_features_streaming(read_region, bounds, spacing_m=spacing_m,
                                                   ground_classes=ground_classes, building_classes=building_classes,
                                                   params=params, workers=1, cache=cache,
                                                   cores=cores):
            out.add(part.columns())
            n = part.counts()
            counts["feature_points"] += len(part)
            counts["facade_points"] += n["facade"]
            counts["roof_points"] += n["roof"]
    counts["cached_regions"] = cache.hits if cache is not None else 0
    counts["computed_regions"] = cache.misses if cache is not None else 0
    return counts


def features_in_process(job: FeaturesJob) -> dict[str, int]:
    """:func:`features_job` in a spawned process. The build runs the ALS features while the LiDAR
    odometry runs; Open3D and small_gicp hold the GIL for their whole calls, so in threads of one
    process the two stages would mostly take turns (1 km: 60 s for both in one process). The child is
    :func:`agloc.build.child.run_in_child`'s, as the odometry chunks' are: it ends with this process, a
    stop terminates it (StopRequestedError, no failure), a death is an AglocError naming the corridor's
    store; where no process can be started (a daemonic worker of some task runners), it runs here."""
    from agloc.build.child import run_in_child

    return run_in_child(features_job, *job, progress=None, what=f"the ALS features of {job[0]}")


_GRID_MAX_CELLS = 4_000_000
"""Cells of the raster :func:`corridor_filter` classifies a batch of points with, at most."""


def corridor_filter(track_xy: np.ndarray, radius: float) -> Callable[[np.ndarray], np.ndarray]:
    """A test of (N, 2) ENU points, metres: within ``radius`` of the track ((T, 2) positions) -> (N,) bool.

    A tile holds millions of points and a nearest-neighbour query of each took most of the corridor's
    reading (1 km city: 4.2 of 9 CPU s). So a batch is first rastered: a cell whose centre lies
    more than half its diagonal inside (outside) the radius holds only points inside (outside) it, by
    the triangle inequality; only the points of the cells the corridor's edge crosses are queried
    one by one. The answer is exactly the per-point query's."""
    from scipy.spatial import cKDTree

    # Densify the track so the corridor has no gaps between sparse poses.
    seg = np.linalg.norm(np.diff(track_xy, axis=0), axis=1)
    dense = [track_xy[:1]]
    for a, b, d in zip(track_xy[:-1], track_xy[1:], seg, strict=False):
        n = max(1, int(np.ceil(d / 2.0)))
        dense.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    tree = cKDTree(np.concatenate(dense))

    def exact(xy: np.ndarray) -> np.ndarray:
        d, _ = tree.query(xy, distance_upper_bound=radius)
        return np.isfinite(d)

    def keep(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        if len(xy) < 4096 or not np.all(np.isfinite(xy)):
            return exact(xy)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        cell = max(2.0, float(np.sqrt(np.prod(hi - lo + 1.0) / _GRID_MAX_CELLS)))
        shape = (np.floor((hi - lo) / cell).astype(np.int64) + 1)
        ij = np.minimum(np.floor((xy - lo) / cell).astype(np.int64), shape - 1)
        code = ij[:, 0] * shape[1] + ij[:, 1]
        centres = lo + (np.stack(np.unravel_index(np.arange(int(shape[0] * shape[1])), tuple(shape)), axis=1)
                        + 0.5) * cell
        half = 0.5 * np.sqrt(2.0) * cell + 1e-6
        dc, _ = tree.query(centres, distance_upper_bound=radius + 2.0 * half)
        state = np.where(dc <= radius - half, 1, np.where(dc > radius + half, 0, 2)).astype(np.int8)[code]
        out = state == 1
        edge = np.flatnonzero(state == 2)
        out[edge] = exact(xy[edge])
        return out

    return keep


def drop_cached_tile(path: Path, cache_dir: Path) -> None:
    """Remove a download-cache copy that is no tile (garbage a server sent with 200 OK, an index
    without sha256 to catch it): the next build downloads it again instead of failing on the same
    cached bytes. A tile outside the cache (a file:// tile read in place) is never touched."""
    try:
        if path.resolve().is_relative_to(Path(cache_dir).resolve()) and path.is_file():
            path.unlink()
            log.warning("removed %s from the tile cache: it failed the tile checks", path)
    except OSError:
        log.debug("could not remove %s from the tile cache", path, exc_info=True)
