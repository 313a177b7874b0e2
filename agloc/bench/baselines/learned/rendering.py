"""A map item's ALS crop seen from street level: a depth image in a pinhole camera's field of view.

LIP-Loc matches a camera image against a LiDAR *range image* taken where the camera stands. A
database item of the city map has a position (at camera height above its ground) and an ALS crop
(``Release.item_cloud``), but no sensor of its own; this module makes the range image the item's
crop would give a level camera there, looking along a heading.

A nadir ALS samples roofs, canopies and the ground densely and walls hardly at all, so splatting
its points from street level would show the sky through every façade. The crop is therefore taken
as a 2.5-D surface first (``height_grid``: the highest return of each plan cell, its class kept),
and rays are cast against that surface (``render_depth``): a wall is where the surface rises, as a
camera in the street sees it. Beyond the crop (``radius_m``) there is nothing: such pixels have no
depth (``inf``), as sky does.

Pure numpy; no torch here (the learned baseline's encoders are in ``agloc.bench.baselines.learned.model``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agloc.errors import ReleaseError

CLASS_NONE = 0
"""``DepthImage.classes`` of a pixel whose ray meets no surface within the crop."""


@dataclass(frozen=True)
class HeightGrid:
    """The crop's highest return per plan cell.

    top: (R, C) float64 metres, map frame height of the highest point of each cell (NaN: no point);
    classes: (R, C) uint8, the LAS class of that point (0 where empty). Cell (i, j) covers
    x in [x0 + j·cell_m, x0 + (j+1)·cell_m), y in [y0 + i·cell_m, ...) of the map frame.
    """

    top: np.ndarray
    classes: np.ndarray
    x0: float
    y0: float
    cell_m: float

    def lookup(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) map-frame points -> heights (...,) (NaN off the grid or empty) and classes (...,)."""
        j = np.floor((xy[..., 0] - self.x0) / self.cell_m).astype(np.int64)
        i = np.floor((xy[..., 1] - self.y0) / self.cell_m).astype(np.int64)
        inside = (i >= 0) & (i < self.top.shape[0]) & (j >= 0) & (j < self.top.shape[1])
        ii, jj = np.where(inside, i, 0), np.where(inside, j, 0)
        return (np.where(inside, self.top[ii, jj], np.nan),
                np.where(inside, self.classes[ii, jj], 0).astype(np.uint8))


def height_grid(points: np.ndarray, classification: np.ndarray, center_xy: np.ndarray, radius_m: float,
                cell_m: float = 0.5) -> HeightGrid:
    """The highest return per ``cell_m`` plan cell of the points within ``radius_m`` of ``center_xy``.

    points: (N, 3) float64 metres, map frame; classification: (N,) LAS classes. An empty cell with
    at least 5 of its 8 neighbours filled takes the lowest of their tops (the release's 0.5 m
    thinning leaves single-cell holes in roofs that a ray would otherwise pass through; the lowest,
    so that a hole in the ground beside a wall stays ground and walls do not grow); nothing is
    filled outside the crop radius.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cls = np.asarray(classification).reshape(-1)
    if len(cls) != len(pts):
        raise ReleaseError(f"height_grid: {len(pts)} points but {len(cls)} classes")
    if not (cell_m > 0 and radius_m > 0):
        raise ReleaseError(f"height_grid: cell {cell_m} m and radius {radius_m} m must be positive")
    n = int(np.ceil(2 * radius_m / cell_m))
    x0, y0 = float(center_xy[0]) - n * cell_m / 2, float(center_xy[1]) - n * cell_m / 2
    top_flat = np.full(n * n, -np.inf)
    cl_flat = np.zeros(n * n, np.uint8)
    if len(pts):
        j = np.floor((pts[:, 0] - x0) / cell_m).astype(np.int64)
        i = np.floor((pts[:, 1] - y0) / cell_m).astype(np.int64)
        ok = (i >= 0) & (i < n) & (j >= 0) & (j < n)
        flat, z, c = i[ok] * n + j[ok], pts[ok, 2], cls[ok]
        np.maximum.at(top_flat, flat, z)
        # the class of each cell's highest point: the last write wins, so write in ascending height
        order = np.argsort(z, kind="stable")
        cl_flat[flat[order]] = c[order].astype(np.uint8)
    top = top_flat.reshape(n, n)
    cl = cl_flat.reshape(n, n)
    empty = ~np.isfinite(top)
    pad = np.pad(np.where(empty, np.inf, top), 1, constant_values=np.inf)
    pad_c = np.pad(cl, 1)
    neigh = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]
    stack = np.stack([pad[1 + di:1 + di + n, 1 + dj:1 + dj + n] for di, dj in neigh])
    cstack = np.stack([pad_c[1 + di:1 + di + n, 1 + dj:1 + dj + n] for di, dj in neigh])
    filled = np.isfinite(stack).sum(axis=0)
    best = np.argmin(stack, axis=0)
    centres = np.stack(np.meshgrid(y0 + (np.arange(n) + 0.5) * cell_m, x0 + (np.arange(n) + 0.5) * cell_m,
                                   indexing="ij"))
    in_crop = (centres[0] - center_xy[1]) ** 2 + (centres[1] - center_xy[0]) ** 2 <= radius_m ** 2
    fill = empty & (filled >= 5) & in_crop
    top = np.where(fill, np.take_along_axis(stack, best[None], 0)[0], top)
    cl = np.where(fill, np.take_along_axis(cstack, best[None], 0)[0], cl)
    top = np.where(np.isfinite(top), top, np.nan)
    return HeightGrid(top, cl.astype(np.uint8), x0, y0, float(cell_m))


@dataclass(frozen=True)
class Camera:
    """A level pinhole camera of ``width`` x ``height`` pixels (u right, v down, (0, 0) the centre of
    the top-left pixel): x = (u − cx) / fx, y = (v − cy) / fy in the camera frame (x right, y down,
    z forward)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera at another image size (the release's pixel-centre convention:
        ``cx' = (cx + 0.5) · s − 0.5``)."""
        sx, sy = width / self.width, height / self.height
        return Camera(int(width), int(height), self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                      (self.cy + 0.5) * sy - 0.5)


@dataclass(frozen=True)
class DepthImage:
    """A rendered view. depth: (..., H, W) float32 metres along the optical axis (z), ``inf`` where
    the ray meets nothing within the crop; classes: (..., H, W) uint8 LAS class of the surface hit
    (``CLASS_NONE`` for none)."""

    depth: np.ndarray
    classes: np.ndarray


def render_depth(grid: HeightGrid, eye: np.ndarray, headings_rad: np.ndarray, camera: Camera,
                 max_range_m: float, step_m: float | None = None) -> DepthImage:
    """Depth images of ``grid`` from a level camera at ``eye`` looking along each heading.

    eye: (3,) metres, map frame (the camera centre); headings_rad: (A,) the optical axis's direction
    in the map's xy plane, radians counter-clockwise from +x (east). Returns depth and classes of
    shape (A, H, W). A ray is marched in plan steps of ``step_m`` (default half a cell) out to
    ``max_range_m`` horizontally; it hits at the first step where the surface is at or above it
    (a monotone test per column, so one cumulative maximum of the surface's slope per column gives
    every row at once). Depth is exact to about one step.
    """
    eye = np.asarray(eye, dtype=np.float64).reshape(3)
    heads = np.atleast_1d(np.asarray(headings_rad, dtype=np.float64))
    step = float(step_m) if step_m is not None else grid.cell_m / 2
    if not (max_range_m > 0 and step > 0):
        raise ReleaseError(f"render_depth: range {max_range_m} m and step {step} m must be positive")
    xs = (np.arange(camera.width) - camera.cx) / camera.fx            # (W,) camera x per column
    ys = (np.arange(camera.height) - camera.cy) / camera.fy           # (H,) camera y per row (down)
    r = step * np.arange(1, int(np.floor(max_range_m / step)) + 1)    # (N,) horizontal distances
    norm = np.sqrt(1.0 + xs ** 2)                                    # (W,) horizontal length per unit z
    t = r[None, :] / norm[:, None]                                   # (W, N) z-depth of each sample
    fwd = np.stack([np.cos(heads), np.sin(heads)], axis=-1)          # (A, 2)
    right = np.stack([np.sin(heads), -np.cos(heads)], axis=-1)       # (A, 2): camera x in the map
    # sample points: eye + t * (fwd + x * right), shape (A, W, N, 2)
    d = fwd[:, None, :] + xs[None, :, None] * right[:, None, :]      # (A, W, 2)
    xy = eye[:2] + t[None, :, :, None] * d[:, :, None, :]
    h, c = grid.lookup(xy)                                           # (A, W, N)
    slope = np.where(np.isfinite(h), (h - eye[2]) / t[None], -np.inf)
    run = np.maximum.accumulate(slope, axis=-1)                      # (A, W, N) non-decreasing
    up = -ys                                                         # (H,) the row's rise per unit z
    # first sample whose running slope reaches the row's rise: the count of samples below it
    first = (run[:, :, :, None] < up[None, None, None, :]).sum(axis=2)   # (A, W, H)
    hit = first < len(r)
    k = np.minimum(first, len(r) - 1)
    depth = np.where(hit, np.take_along_axis(np.broadcast_to(t[None], run.shape), k, axis=2), np.inf)
    # the running maximum first reaches the row's rise at sample k itself (it was below before),
    # so the surface hit is that sample's cell
    cls = np.where(hit, np.take_along_axis(c, k, axis=2), CLASS_NONE)
    return DepthImage(np.ascontiguousarray(depth.transpose(0, 2, 1), dtype=np.float32),
                      np.ascontiguousarray(cls.transpose(0, 2, 1), dtype=np.uint8))

