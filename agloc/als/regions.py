"""A city's fixed grid of ALS feature regions, and the regions a drive's corridor meets.

The ALS features are made one square region at a time (``agloc.als.features.extract_als_features_streaming``),
each from the points of its window (the region and ``region_margin_m`` around it), and cached by the
window's content (``agloc.als.region_cache``). Where the window holds only the corridor's points (the
points within ``als.buffer_m`` of one drive), another drive over the same tiles has another corridor
edge inside nearly every window and finds nothing in the cache. With ``als.feature_area: regions`` the
regions lie on a grid fixed in the city's ENU frame (multiples of ``region_size_m``), a drive takes every
region its corridor meets whole, and fetches every tile its windows touch: a region's window then holds
the same points whatever drive asks, and a second drive, sequence or release over it pays nothing for
its features. The first drive pays for the whole regions instead of its corridor (docs/scaling.md).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from shapely.geometry.base import BaseGeometry

Bounds = tuple[float, float, float, float]
"""(xmin, ymin, xmax, ymax), ENU metres."""


def track_line(xy: np.ndarray) -> BaseGeometry:
    """A trajectory's plan positions (N, 2), N >= 1, finite, as the line through them (repeated
    positions dropped: a standing vehicle), or a point where it never moved.

    The positions are taken on a micrometre grid first: a track that comes back along itself within
    a subnormal distance (found by hypothesis: out to (1, 0) and back to (0, 3e-208)) made GEOS's
    buffer divide by zero."""
    from shapely.geometry import LineString, Point

    xy = np.round(np.asarray(xy, dtype=np.float64), 6)
    keep = np.ones(len(xy), bool)
    keep[1:] = np.any(np.diff(xy, axis=0) != 0, axis=1)
    xy = xy[keep]
    return Point(xy[0]) if len(xy) == 1 else LineString(xy)


def corridor_regions(tracks_xy: Iterable[np.ndarray], buffer_m: float, size_m: float) -> list[tuple[int, int]]:
    """Grid indices (i, j) of the regions [i size, (i+1) size) x [j size, (j+1) size) that come within
    ``buffer_m`` of any of the tracks ((T, 2) ENU metres each; a track is a line through its positions),
    sorted column by column (i, then j), the order the features are made in."""
    import shapely

    if size_m <= 0:
        raise ValueError(f"corridor_regions: size_m must be positive, got {size_m}")
    found: set[tuple[int, int]] = set()
    for xy in tracks_xy:
        xy = np.asarray(xy, dtype=np.float64)[:, :2]
        if len(xy) == 0:
            continue
        if not np.all(np.isfinite(xy)):
            raise ValueError("corridor_regions: a track holds NaN or Inf positions")
        area = track_line(xy).buffer(max(buffer_m, 1e-9))
        x0, y0, x1, y1 = area.bounds
        ii, jj = np.meshgrid(np.arange(np.floor(x0 / size_m), np.floor(x1 / size_m) + 1),
                             np.arange(np.floor(y0 / size_m), np.floor(y1 / size_m) + 1), indexing="ij")
        ij = np.column_stack([ii.ravel(), jj.ravel()]).astype(np.int64)
        boxes = shapely.box(ij[:, 0] * size_m, ij[:, 1] * size_m, (ij[:, 0] + 1) * size_m, (ij[:, 1] + 1) * size_m)
        hit = shapely.intersects(boxes, area)
        found.update((int(i), int(j)) for i, j in ij[hit])
    return sorted(found)


def region_cores(regions: Sequence[tuple[int, int]], size_m: float) -> list[Bounds]:
    """The regions' squares, in the given order."""
    return [(i * size_m, j * size_m, (i + 1) * size_m, (j + 1) * size_m) for i, j in regions]


def windows_filter(regions: Sequence[tuple[int, int]], size_m: float, margin_m: float
                   ) -> Callable[[np.ndarray], np.ndarray]:
    """A test of (N, 2) ENU points: inside some region's window (its square grown by ``margin_m``,
    half-open like the features' read) -> (N,) bool. Each point is tried against the regions whose
    windows can reach it (its own and, within the margin, its neighbours)."""
    if margin_m < 0 or size_m <= 0:
        raise ValueError(f"windows_filter: needs size_m > 0 and margin_m >= 0, got {size_m} and {margin_m}")
    have = np.unique(np.array([_code(int(i), int(j)) for i, j in regions], dtype=np.int64))
    reach = range(-int(np.ceil(margin_m / size_m)), int(np.ceil(margin_m / size_m)) + 1)

    def keep(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)[:, :2]
        out = np.zeros(len(xy), bool)
        if len(xy) == 0 or len(have) == 0:
            return out
        own = np.floor(xy / size_m).astype(np.int64)
        out = np.isin(_code(own[:, 0], own[:, 1]), have)  # a point in a met region lies in its window
        # the others may lie in a neighbour's margin: only those within the margin of their square's edge
        f = xy - own * size_m
        near = np.flatnonzero(~out & np.any((f < margin_m) | (f >= size_m - margin_m), axis=1))
        p, o = xy[near], own[near]
        for di in reach:
            for dj in reach:
                if di == dj == 0:
                    continue
                i, j = o[:, 0] + di, o[:, 1] + dj
                x0, y0 = i * size_m - margin_m, j * size_m - margin_m
                inside = ((p[:, 0] >= x0) & (p[:, 0] < x0 + size_m + 2 * margin_m)
                          & (p[:, 1] >= y0) & (p[:, 1] < y0 + size_m + 2 * margin_m))
                out[near] |= inside & np.isin(_code(i, j), have)
        return out

    return keep


_OFFSET = 1 << 30


def _code(i: np.ndarray | int, j: np.ndarray | int) -> np.ndarray | int:
    """One int64 per grid index (i, j), |i|, |j| < 2**30 (regions of 1 m would reach a million km)."""
    return (i + _OFFSET) * (1 << 31) + (j + _OFFSET)


def windows_outline(regions: Sequence[tuple[int, int]], size_m: float, margin_m: float) -> BaseGeometry:
    """The union of the regions' windows as one shapely geometry, ENU metres (for the tile selection)."""
    import shapely

    cores = region_cores(regions, size_m)
    boxes = [shapely.box(a - margin_m, b - margin_m, c + margin_m, d + margin_m) for a, b, c, d in cores]
    return shapely.union_all(boxes)
