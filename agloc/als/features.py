"""ALS registration features: ground, building roofs and completed façades (paper section 4.2).

Airborne LiDAR sees roofs and ground well but walls hardly at all, while a street-level scanner
sees mostly walls. To give the aerial-ground registration something to hold on to, the buildings'
outer walls are completed from their outlines:

1. ground = points whose LAS class is a ground class;
2. roofs: where the region has a LAS building class, the building points that are planar
   (planarity > ``roof_min_planarity``) and not wall returns (verticality below
   ``building_wall_verticality``: steep pitched roofs are roofs). Without one, non-ground points
   are grouped into supervoxels merged across adjacent voxels when their normals agree and their
   centroids lie on each other's planes, and a segment with planarity > 0.5 and verticality < 0.3
   (eigenvalue features, :mod:`agloc.features`) is a roof plane;
3. the buildings (the class, or the roofs found) are rasterised in plan (cells of two spacings, the
   highest roof point of each) and split into roof units where the height jumps by more than
   ``facade_min_height_m``: a terrace of equal houses is one unit, a taller neighbour another;
4. each unit's footprint is the alpha shape of its points (courtyards are holes), simplified and
   regularised: its edges are fitted to the outermost points along them and meet where the fitted
   lines cross, so corners stay square;
5. each outline is sampled every ``facade_step_m``, and what it faces, probed just outside, decides
   the wall: ALS data and no building (a street, a yard) a wall from the roof edge down to the ground;
   a lower roof, a wall down to that roof; the same or a higher roof (a boundary inside a block) or no
   data at all (the edge of the tile, of a streaming region's window, of the corridor) no wall.
   Façade points carry their own weight for the registration.

Everything is in the city ENU frame. ``extract_als_features_streaming`` processes a large area in
square regions with a margin so memory stays bounded (two regions at a time, in threads), and in each
region does only the work its core needs.
"""

from __future__ import annotations

import hashlib
import io
import logging
import threading
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from agloc.als.cells import CellStore, CellStoreWriter
from agloc.als.region_cache import RegionCache
from agloc.config import RegistrationParams
from agloc.errors import AglocError, TileError
from agloc.features import eigen_features
from agloc.io.atomic import atomic_path, write_bytes_atomic

log = logging.getLogger(__name__)

KIND_GROUND, KIND_ROOF, KIND_FACADE, KIND_OTHER, KIND_OTHER_FACING, KIND_OTHER_MIXED = 0, 1, 2, 3, 4, 5
Bounds = tuple[float, float, float, float]
"""(xmin, ymin, xmax, ymax), metres, city ENU frame."""

_GROUND_MARGIN_M = 5.0
"""Ground read around a streaming core: ground features need ~1 m of neighbours (16 at 0.4 m) and the
feet of the core's façades the ground within ~1 m of them; roofs need the full margin, ground does not."""

KIND_NAMES = {KIND_GROUND: "ground", KIND_ROOF: "roof", KIND_FACADE: "facade", KIND_OTHER: "other",
              KIND_OTHER_FACING: "other-facing", KIND_OTHER_MIXED: "other-mixed"}
"""``other-facing``: an 'other' surface near vertical whose normal was turned to the side the ALS saw
(:func:`face_outward`), so the registration's back-facing rule can judge it as it judges façades.
``other-mixed``: an 'other' neighbourhood thicker than one surface (:func:`thin_other`): its points guide
the coarse registration levels (a bridge's parapets fix metres of lateral offset) but not the final
point-to-plane refinement, whose millimetres their mixed faces bias."""


@dataclass
class AlsFeatures:
    """The ALS side of the registration.

    points: (N, 3) float64, metres, city ENU frame.
    normals: (N, 3) float32, unit (façade normals horizontal, pointing out of the building).
    kind: (N,) uint8: 0 ground, 1 roof, 2 completed façade, 3 other non-ground kept, 4 the same near
        vertical with its normal pointing to its seen side (:func:`face_outward`), 5 an other
        neighbourhood of mixed surfaces, for the coarse levels only (:func:`thin_other`).
    weight: (N,) float32, relative weight of each point in the registration.
    spacing_m: nominal ALS point spacing the features were built for.
    """

    points: np.ndarray
    normals: np.ndarray
    kind: np.ndarray
    weight: np.ndarray
    spacing_m: float = 0.0

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def select(self, mask: np.ndarray) -> AlsFeatures:
        return AlsFeatures(self.points[mask], self.normals[mask], self.kind[mask], self.weight[mask], self.spacing_m)

    def counts(self) -> dict[str, int]:
        """Number of points of each kind, by name."""
        return {name: int(np.count_nonzero(self.kind == k)) for k, name in KIND_NAMES.items()}

    def columns(self) -> dict[str, np.ndarray]:
        """The arrays by column name of a feature cell store (:data:`FEATURE_COLUMNS`)."""
        return {"points": self.points, "normals": self.normals.astype(np.float32), "kind": self.kind.astype(np.uint8),
                "weight": self.weight.astype(np.float32)}

    @staticmethod
    def concatenate(parts: Iterable[AlsFeatures]) -> AlsFeatures:
        ps = list(parts)
        if not ps:
            return _empty(0.0)
        return AlsFeatures(np.concatenate([p.points for p in ps]), np.concatenate([p.normals for p in ps]),
                           np.concatenate([p.kind for p in ps]), np.concatenate([p.weight for p in ps]),
                           max(p.spacing_m for p in ps))


FEATURE_PARAMS = (
    "als_voxel_m",
    "back_facing_min_normal_z",
    "building_wall_verticality",
    "facade_max_height_m",
    "facade_min_height_m",
    "facade_offset_factor",
    "facade_step_m",
    "facade_weight",
    "facing_min_offset_m",
    "facing_radius_m",
    "feature_k",
    "ground_voxel_m",
    "ground_weight",
    "merge_angle_deg",
    "merge_distance_m",
    "other_exclude_classes",
    "other_max_scattering",
    "other_max_thickness_ratio",
    "other_weight",
    "region_margin_m",
    "region_size_m",
    "roof_link_m",
    "roof_max_verticality",
    "roof_min_area_m2",
    "roof_min_planarity",
    "roof_weight",
    "supervoxel_m",
    "use_facades",
)
"""The ``RegistrationParams`` fields this module reads (a test checks the list against its source): the
ones a region's features depend on, so the region cache keys on these and not on the ICP's settings."""


def region_cache_settings(spacing_m: float, ground_classes: Iterable[int], building_classes: Iterable[int],
                          params: RegistrationParams) -> str:
    """Everything besides a region's window and core that its features depend on, as one string (the
    ``settings`` of :class:`agloc.als.region_cache.RegionCache`): a change to the registration's own
    settings (iterations, kernels, threads) leaves the cached features valid."""
    used = params.model_dump_json(include=set(FEATURE_PARAMS))
    return f"{float(spacing_m)!r}|{sorted(int(c) for c in ground_classes)}|{sorted(int(c) for c in building_classes)}|{used}"


def _empty(spacing: float) -> AlsFeatures:
    return AlsFeatures(np.zeros((0, 3)), np.zeros((0, 3), np.float32), np.zeros(0, np.uint8),
                       np.zeros(0, np.float32), spacing)


# --------------------------------------------------------------------------------------------
# Building blocks


def thin_other(eigenvalues: np.ndarray, candidate: np.ndarray, ratio: float,
               scale_from: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: the ``candidate`` 'other' points that are one surface (the rest are ``KIND_OTHER_MIXED``,
    out of the final refinement): those whose neighbourhood lies as close to its plane as the region's
    'other' surfaces typically do: RMS distance from the plane (sqrt of the smallest covariance eigenvalue
    of ``eigenvalues`` (N, 3), m^2) at most ``ratio`` times the candidates' median (over those in
    ``scale_from`` where given: a streaming region's core, so the pruned and the whole work agree). All
    where ``ratio`` is 0.

    A point-to-plane match needs the ALS points to sample one surface. At a deck's edge the face, the
    top and a parapet a few centimetres back mix in one neighbourhood (a thin wall's two faces, a beam's
    end alike); the street scanner sees the face, the ALS points lie behind it by part of the
    neighbourhood's thickness, and from the street south of a viaduct such matches pulled hold-out
    drive 103's registrations 12-18 mm north and turned them 14 mdeg (docs/accuracy.md). The typical
    thickness is the survey's own noise (about 0.025 m on the simulator's walls, 0.14 m on AHN3 Delft's
    'other' points at 16 neighbours), so the limit is relative to the region's median."""
    keep = np.asarray(candidate, bool).copy()
    pool = keep if scale_from is None else keep & np.asarray(scale_from, bool)
    if ratio <= 0 or not pool.any():
        return keep
    thickness = np.sqrt(np.clip(np.asarray(eigenvalues, np.float64)[:, 2], 0.0, None))
    keep &= thickness <= ratio * float(np.median(thickness[pool]))
    return keep


def face_outward(points: np.ndarray, normals: np.ndarray, structure: np.ndarray,
                 params: RegistrationParams) -> tuple[np.ndarray, np.ndarray]:
    """Normals (N, 3) float32 and kinds (N,) uint8 of 'other' ALS points (N, 3), their near-vertical
    normals (``|n_z| < back_facing_min_normal_z``) turned away from their structure where it says which
    side is which: ``structure`` (S, 3), the region's non-ground points, city ENU, metres.

    An ALS normal is oriented up, so a near-vertical one (a wall's return, a pier's face, a deck's
    edge) has an arbitrary side, and the registration's back-facing rule had to keep every match to
    it: from the street below a viaduct a scanner sees the inner faces of piers and beams, the ALS
    their outer ones, a few decimetres apart, and those matches pulled a drive's registrations 7-9 mm
    north (docs/accuracy.md). The ALS sees a solid's faces from outside, so the rest of the structure
    within ``facing_radius_m`` in plan, at any height (a wall's roof, a pier's top, a deck), lies behind
    the seen face: where the mean plan offset of those points along the normal is beyond
    ``facing_min_offset_m`` the normal is turned to the open side and the point is
    ``KIND_OTHER_FACING``; where it is not (a free-standing wall, an isolated plane) the point stays
    ``KIND_OTHER``, side unknown."""
    nrm = np.asarray(normals, dtype=np.float32).copy()
    kind = np.full(len(points), KIND_OTHER, np.uint8)
    vertical = np.flatnonzero(np.abs(nrm[:, 2]) < params.back_facing_min_normal_z)
    if len(vertical) == 0 or len(structure) < 2:
        return nrm, kind
    # the structure summed on a plan grid of a quarter of the radius (count and coordinate sums per cell),
    # each point's disk taken as the cells whose centres lie within the radius of it: a mean needs no
    # neighbour lists (scipy's per-point lists cost a region's features 60-110 % more CPU, this 5-10 %)
    radius = params.facing_radius_m
    cell = 0.25 * radius
    origin = structure[:, :2].min(axis=0)
    local = structure[:, :2] - origin
    sij = np.floor(local / cell).astype(np.int64)
    span = sij.max(axis=0) + 1
    ucode, inv = np.unique(sij[:, 0] * span[1] + sij[:, 1], return_inverse=True)
    inv = inv.ravel()
    count = np.bincount(inv, minlength=len(ucode)).astype(np.float64)
    sum_x = np.bincount(inv, local[:, 0], len(ucode))
    sum_y = np.bincount(inv, local[:, 1], len(ucode))
    p = points[vertical, :2] - origin
    n = nrm[vertical, :2].astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    qij = np.floor(p / cell).astype(np.int64)
    total = np.zeros(len(vertical))
    along = np.zeros(len(vertical))
    steps = int(np.ceil(radius / cell)) + 1
    frac = p / cell - qij  # where in its cell each point lies, [0, 1)
    for di in range(-steps, steps + 1):
        for dj in range(-steps, steps + 1):
            if (max(abs(di) - 0.5, 0.0) ** 2 + max(abs(dj) - 0.5, 0.0) ** 2) * cell * cell > radius * radius:
                continue  # no point of a cell sees this cell's centre within the radius
            # a cell counts when its centre lies within the radius of the point itself (not of its cell)
            near = np.hypot(di + 0.5 - frac[:, 0], dj + 0.5 - frac[:, 1]) * cell <= radius
            ci, cj = qij[:, 0] + di, qij[:, 1] + dj
            cand = np.flatnonzero(near & (ci >= 0) & (ci < span[0]) & (cj >= 0) & (cj < span[1]))
            code = ci[cand] * span[1] + cj[cand]
            pos = np.minimum(np.searchsorted(ucode, code), len(ucode) - 1)
            found = ucode[pos] == code
            hit, k = cand[found], pos[found]
            total[hit] += count[k]
            along[hit] += (sum_x[k] - count[k] * p[hit, 0]) * n[hit, 0] + (sum_y[k] - count[k] * p[hit, 1]) * n[hit, 1]
    offset = along / np.maximum(total, 1.0)
    behind = offset > params.facing_min_offset_m  # the structure lies on the normal's side: turn it
    ahead = offset < -params.facing_min_offset_m
    nrm[vertical[behind]] *= -1.0
    kind[vertical[behind | ahead]] = KIND_OTHER_FACING
    return nrm, kind


def voxel_keep_one(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one input point per voxel (the first): keeps real positions, unlike averaging.

    An unstable (SIMD) argsort of the voxel codes and the smallest index of each run: the same
    indices as ``np.unique(code, return_index=True)`` at half its cost (that one sorts stably).
    """
    if voxel <= 0 or len(points) == 0:
        return np.arange(len(points))
    # a grid fixed in the ENU frame (not at the region's corner): overlapping streaming regions thin alike;
    # one column at a time, so the temporaries are (N,) and not (N, 3)
    code = np.zeros(len(points), np.int64)
    for i in range(3):
        k = np.floor(points[:, i] / voxel).astype(np.int64)
        k -= k.min()
        code *= int(k.max()) + 1
        code += k
        del k
    order = np.argsort(code)
    sc = code[order]
    start = np.flatnonzero(np.r_[True, sc[1:] != sc[:-1]])
    return np.sort(np.minimum.reduceat(order, start))


def _components(pairs: np.ndarray, n: int) -> np.ndarray:
    """Connected-component label (n,) of a graph on n nodes given by (M, 2) edges.

    The CSR matrix is built directly (no COO sum of duplicates, no index sort, float64 data as
    csgraph wants it); weak components of the directed graph are the undirected ones.
    """
    rows = pairs[:, 0]
    order = np.argsort(rows)
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    g = csr_matrix((np.ones(len(pairs)), pairs[order, 1], indptr), shape=(n, n))
    _, lab = connected_components(g, directed=True, connection="weak")
    return lab


def _class_mask(cls: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """``np.isin(cls, classes)``; a 256-entry table for uint8 LAS classes (several times faster)."""
    if cls.dtype == np.uint8:
        table = np.zeros(256, bool)
        table[classes[(classes >= 0) & (classes < 256)]] = True
        return table[cls]
    return np.isin(cls, classes)


def _supervoxel_segments(points: np.ndarray, normals: np.ndarray, params: RegistrationParams) -> np.ndarray:
    """Segment id per point: voxel-seeded clusters merged across neighbouring voxels on normals and centroids."""
    size = params.supervoxel_m
    key = np.floor(points / size).astype(np.int64)  # ENU-fixed grid, as in voxel_keep_one
    key -= key.min(axis=0)
    kspan = key.max(axis=0) + 1
    # a 1-D code sorts like the rows (np.unique(axis=0) is several times slower on the same keys)
    ucode, inv = np.unique((key[:, 0] * kspan[1] + key[:, 1]) * kspan[2] + key[:, 2], return_inverse=True)
    vox = np.stack([ucode // (kspan[1] * kspan[2]), (ucode // kspan[2]) % kspan[1], ucode % kspan[2]], 1)
    inv = inv.ravel()
    nv = len(vox)
    cnt = np.bincount(inv, minlength=nv).astype(np.float64)
    cen = np.stack([np.bincount(inv, points[:, i], nv) for i in range(3)], 1) / cnt[:, None]
    nsum = np.stack([np.bincount(inv, normals[:, i].astype(np.float64), nv) for i in range(3)], 1)
    nrm = nsum / np.maximum(np.linalg.norm(nsum, axis=1, keepdims=True), 1e-12)
    coherent = np.linalg.norm(nsum, axis=1) / cnt  # 1 when every normal in the voxel agrees

    # neighbour pairs among the 13 forward offsets of the 26-neighbourhood, via a hash of voxel keys
    span = vox.max(axis=0) + 3
    code = ((vox[:, 0] + 1) * span[1] + (vox[:, 1] + 1)) * span[2] + (vox[:, 2] + 1)
    order = np.argsort(code)
    sorted_code = code[order]
    rows, cols = [], []
    offs = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) > (0, 0, 0)]
    for a, b, o in offs:
        q = ((vox[:, 0] + 1 + a) * span[1] + (vox[:, 1] + 1 + b)) * span[2] + (vox[:, 2] + 1 + o)
        pos = np.clip(np.searchsorted(sorted_code, q), 0, nv - 1)
        hit = sorted_code[pos] == q
        rows.append(np.nonzero(hit)[0])
        cols.append(order[pos[hit]])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    cos_ang = np.abs(np.sum(nrm[r] * nrm[c], axis=1))
    d = cen[c] - cen[r]
    off_r = np.abs(np.sum(nrm[r] * d, axis=1))
    off_c = np.abs(np.sum(nrm[c] * d, axis=1))
    good = ((cos_ang > np.cos(np.deg2rad(params.merge_angle_deg)))
            & (np.maximum(off_r, off_c) < params.merge_distance_m)
            & (coherent[r] > 0.8) & (coherent[c] > 0.8))
    lab = _components(np.c_[r[good], c[good]], nv)
    return lab[inv]


def _within(points: np.ndarray, bounds: Bounds, grow: float = 0.0) -> np.ndarray:
    """(N,) bool: points (N, >=2) whose plan position lies in ``bounds`` (xmin, ymin, xmax, ymax) grown by
    ``grow`` metres on every side, max exclusive."""
    return ((points[:, 0] >= bounds[0] - grow) & (points[:, 0] < bounds[2] + grow)
            & (points[:, 1] >= bounds[1] - grow) & (points[:, 1] < bounds[3] + grow))


def _reaching(points: np.ndarray, core: Bounds, reach: float, params: RegistrationParams) -> np.ndarray:
    """Mask of the non-ground points (N, 3) that can shape a region core's features.

    Points are grouped by plan connectivity: cells of ``supervoxel_m`` (the supervoxel grid seen from
    above), joined when within ``ceil(roof_link_m / supervoxel_m)`` cells of each other. A supervoxel
    segment, a linked roof and a point's nearest neighbours (within a cell size) never span two
    groups, so a group none of whose points lies within ``reach`` of the core affects nothing that
    the core keeps: such groups (buildings and trees wholly inside the margin) are dropped before
    the eigen features. Only a point whose k nearest neighbours reach beyond a cell size (an isolated
    return) can see a dropped neighbour.
    """
    cell = params.supervoxel_m
    n_off = max(1, int(np.ceil(params.roof_link_m / cell)))
    kx = np.floor(points[:, 0] / cell).astype(np.int64)
    ky = np.floor(points[:, 1] / cell).astype(np.int64)
    kx -= kx.min()
    ky -= ky.min()
    sy = int(ky.max()) + 1
    ucode, inv = np.unique(kx * sy + ky, return_inverse=True)
    inv = inv.ravel()
    ux, uy = ucode // sy, ucode % sy
    rows, cols = [], []
    for a in range(n_off + 1):
        for b in range(-n_off, n_off + 1):
            if (a, b) <= (0, 0):
                continue  # the forward half of the neighbourhood
            qy = uy + b
            q = (ux + a) * sy + qy
            pos = np.minimum(np.searchsorted(ucode, q), len(ucode) - 1)
            hit = (qy >= 0) & (qy < sy) & (ucode[pos] == q)
            rows.append(np.nonzero(hit)[0])
            cols.append(pos[hit])
    lab = _components(np.c_[np.concatenate(rows), np.concatenate(cols)], len(ucode))
    near = _within(points, core, reach)
    keep = np.zeros(int(lab.max()) + 1, bool)
    keep[lab[inv[near]]] = True
    return keep[lab[inv]]


def _roofs(points: np.ndarray, planarity: np.ndarray, normals: np.ndarray, spacing: float,
           params: RegistrationParams) -> np.ndarray:
    """Roof id per non-ground point (-1: not a roof)."""
    n = len(points)
    if n == 0:
        return np.zeros(0, np.int64)
    seg = _supervoxel_segments(points, normals, params)
    nseg = int(seg.max()) + 1
    cnt = np.bincount(seg, minlength=nseg)
    pla = np.nan_to_num(planarity, nan=0.0).astype(np.float64)
    med_pla = np.bincount(seg, pla, nseg) / np.maximum(cnt, 1)
    nsum = np.stack([np.bincount(seg, normals[:, i].astype(np.float64), nseg) for i in range(3)], 1)
    seg_vert = 1.0 - np.abs(nsum[:, 2]) / np.maximum(np.linalg.norm(nsum, axis=1), 1e-12)
    min_pts = max(10, int(params.roof_min_area_m2 / max(spacing, 1e-3) ** 2))
    is_roof_seg = (med_pla > params.roof_min_planarity) & (seg_vert < params.roof_max_verticality) & (cnt >= min_pts)
    roof_pt = is_roof_seg[seg]
    roof_id = np.full(n, -1, np.int64)
    if not roof_pt.any():
        return roof_id
    # adjacent roof planes (a ridge, an L) make one roof: connectivity of roof points at ~2 spacings
    rp = points[roof_pt]
    tree = cKDTree(rp[:, :2])
    pairs = tree.query_pairs(params.roof_link_m, output_type="ndarray")
    lab = _components(pairs, len(rp))
    sizes = np.bincount(lab)
    lab = np.where(sizes[lab] >= min_pts, lab, -1)
    roof_id[roof_pt] = lab
    return roof_id


_PLAN_CELL_SPACINGS = 2.0
"""Plan cell of the façade raster, in ALS spacings: about four points a cell, so a roof has no empty
cell and the outline's staircase is no coarser than it must be."""

_ALPHA_SPACINGS = 3.0
"""Longest triangle edge of a footprint's alpha shape, in ALS spacings: bridges the gaps between the
scan lines of a roof, not a passage between two buildings."""

_MAX_EAVE_M = 0.6
"""Wall returns more than this inside a roof's edge are not its wall (a wall stands under the eaves)."""

_WALL_MIN_BIN_SHARE = 0.2
"""An edge is moved onto the line through its wall returns where they fill at least this share of its bins
(and 3): fewer leave it on the roof's edge line, whose outermost points are then the wall returns' noise tail
(a tower's west wall seen at grazing angles only: 8 of 26 bins, the edge line 58 mm out, the wall line 1 mm).
0.3 before; 0.2 chosen on the calibration drives' registrations (docs/accuracy.md). Fewer bins tilt the line
with the returns' noise (tests/test_als_outline_walls.py)."""

_PROBE_CELLS = 1.5
"""How far outside an outline (in plan cells) the façade probes what its wall faces: past the
outline's cell and its quantisation, not yet into the building across a narrow street."""


@dataclass
class _PlanRaster:
    """A plan grid over one region's points, anchored on multiples of the cell in the ENU frame (so
    overlapping streaming regions rasterise alike).

    top: (nx, ny) float64, highest building point of each cell, metres ENU z; NaN where no building.
    unit: (nx, ny) int64, roof unit of each building cell (cells joined where the height changes by
        less than ``facade_min_height_m``), -1 elsewhere.
    data: (nx, ny) bool, the cell holds any ALS point (any class): outside the survey, the tile, the
        region's window or the corridor it is False.
    """

    x0: float
    y0: float
    cell: float
    top: np.ndarray
    unit: np.ndarray
    data: np.ndarray

    def index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell indices (ix, iy) of plan points (M, 2) and whether each lies on the grid."""
        ix = np.floor((xy[:, 0] - self.x0) / self.cell).astype(np.int64)
        iy = np.floor((xy[:, 1] - self.y0) / self.cell).astype(np.int64)
        on = (ix >= 0) & (iy >= 0) & (ix < self.top.shape[0]) & (iy < self.top.shape[1])
        return np.where(on, ix, 0), np.where(on, iy, 0), on


def _plan_raster(roof: np.ndarray, all_xy: np.ndarray, cell: float, jump: float) -> _PlanRaster:
    """The façade raster of a region: roof points roof (R, 3) (building points that are not wall
    returns, which would make a wall's foot a unit of its own) and every point's plan position all_xy
    (N, 2), ENU metres; ``jump``: the height step that separates two roof units, m."""
    from scipy import ndimage

    lo = np.floor(all_xy.min(axis=0) / cell) * cell
    shape = tuple(int(v) for v in np.floor((all_xy.max(axis=0) - lo) / cell).astype(np.int64) + 1)
    r = _PlanRaster(float(lo[0]), float(lo[1]), cell, np.full(shape, -np.inf), np.full(shape, -1, np.int64),
                    np.zeros(shape, bool))
    ix, iy, _ = r.index(all_xy)
    r.data[ix, iy] = True
    # a cell the points happened to miss is closed; a cell on the data's edge, only partly covered, is
    # not data (what lies past it is unknown)
    square = np.ones((3, 3), bool)
    r.data = ndimage.binary_erosion(ndimage.binary_closing(r.data, structure=square) | r.data, structure=square,
                                    border_value=0)
    bx, by, _ = r.index(roof[:, :2])
    np.maximum.at(r.top, (bx, by), roof[:, 2])
    has = np.isfinite(r.top)
    # a cell the points happened to miss inside a roof (gaps under two cells wide) is still roof:
    # closing fills it, with its neighbours' height
    closed = ndimage.binary_closing(has, structure=square) | has
    filled = closed & ~has
    r.top[filled] = ndimage.maximum_filter(r.top, size=3)[filled]
    r.top[~closed] = np.nan
    # roof units: 4-neighbour building cells whose heights differ by less than a wall worth completing
    code = np.full(shape, -1, np.int64)
    code[closed] = np.arange(int(closed.sum()))
    pairs = []
    for sa, sb in (((slice(1, None), slice(None)), (slice(None, -1), slice(None))),
                   ((slice(None), slice(1, None)), (slice(None), slice(None, -1)))):
        a, b = code[sa], code[sb]
        ok = (a >= 0) & (b >= 0) & (np.abs(r.top[sa] - r.top[sb]) < jump)
        pairs.append(np.c_[a[ok], b[ok]])
    r.unit[closed] = _components(np.concatenate(pairs), int(closed.sum()))
    return r


def _unit_polygons(xy: np.ndarray, max_edge: float, min_area: float) -> list:  # type: ignore[type-arg]
    """A roof unit's footprint from its points xy (P, 2), ENU metres, as shapely Polygons oriented with
    the building on the left of every ring; parts smaller than ``min_area`` m^2 are dropped.

    The footprint is the union of the points' Delaunay triangles with no edge longer than
    ``max_edge`` (an alpha shape): its boundary runs through the outermost points, in any direction,
    and a courtyard is a hole. A union of a triangulation's triangles is a coverage, so GEOS's
    coverage union applies.
    """
    import shapely
    from scipy.spatial import Delaunay, QhullError
    from shapely.geometry.polygon import orient

    if len(xy) < 3:
        return []
    try:
        tri = Delaunay(xy).simplices
    except QhullError:  # all points on a line
        return []
    P = xy[tri]
    e = P - np.roll(P, 1, axis=1)
    longest = np.sqrt((e**2).sum(axis=2)).max(axis=1)
    area = 0.5 * np.abs(e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0])
    P = P[(longest < max_edge) & (area > 1e-9)]
    if len(P) == 0:
        return []
    # the triangles as one MultiPolygon from flat coordinates: an array of Polygons costs a GEOS object a
    # triangle, made and then cloned into the collection the coverage union takes (3x the time)
    n = len(P)
    triangles = shapely.from_ragged_array(shapely.GeometryType.MULTIPOLYGON,
                                          np.concatenate([P, P[:, :1]], axis=1).reshape(4 * n, 2),
                                          (np.arange(0, 4 * n + 1, 4), np.arange(n + 1), np.array([0, n])))[0]
    geom = shapely.coverage_union_all(triangles)
    parts = list(geom.geoms) if geom.geom_type == "MultiPolygon" else [geom]
    return [orient(p, sign=1.0) for p in parts
            if p.geom_type == "Polygon" and shapely.area(shapely.polygons(p.exterior)) >= min_area]


def _line(t: np.ndarray, o: np.ndarray) -> tuple[float, float]:
    """Least-squares line o = off + slope * t through (M,) samples: (slope, off); flat if t is constant."""
    tm, om = float(t.mean()), float(o.mean())
    var = float(((t - tm) ** 2).sum())
    slope = float(((t - tm) * (o - om)).sum()) / var if var > 0 else 0.0
    return slope, om - slope * tm


def _wall_line(t: np.ndarray, o: np.ndarray, bins: np.ndarray, min_bins: float,
               spacing: float) -> tuple[float, float] | None:
    """(slope, offset) of the line through an edge's wall returns ((M,) along-edge t, outward o, bin),
    or None where they fill fewer than ``min_bins`` bins: the mean of each bin, fitted, the bins off
    it by more than three robust sigmas (another wall's returns) dropped and the rest fitted again."""
    if len(t) == 0:
        return None
    ub, inv = np.unique(bins, return_inverse=True)
    if len(ub) < min_bins:
        return None
    cnt = np.bincount(inv).astype(np.float64)
    tb, ob = np.bincount(inv, t) / cnt, np.bincount(inv, o) / cnt
    slope, off = _line(tb, ob)
    res = ob - (off + slope * tb)
    sigma = 1.4826 * float(np.median(np.abs(res)))
    if sigma > 0.3 * spacing:
        return None  # steep points scattered over the roof (two levels, a railing, a tree), not one wall
    keep = np.abs(res) <= max(3.0 * sigma, 0.2 * spacing)
    if np.count_nonzero(keep) >= 3:
        slope, off = _line(tb[keep], ob[keep])
    return slope, off


def _edge_line(t: np.ndarray, o: np.ndarray, bins: np.ndarray, cell: float) -> tuple[float, float] | None:
    """(slope, offset) of an edge the ALS saw no wall of, from its outermost points ((M,) along-edge t,
    outward o, bin): the outermost point of each bin, a line through them (the bins far inside it, gaps
    in the roof, left out), moved out to the 90th percentile of their offsets (the outermost returns lie
    just inside the edge); None with fewer than three bins."""
    order = np.lexsort((-o, bins))
    first = order[np.r_[True, bins[order][1:] != bins[order][:-1]]] if len(order) else order
    if len(first) < 3:
        return None
    tb, ob = t[first], o[first]
    slope, off = _line(tb, ob)
    res = ob - (off + slope * tb)
    keep = res > -0.5 * cell
    if np.count_nonzero(keep) >= 3:
        slope, off = _line(tb[keep], ob[keep])
        res = ob[keep] - (off + slope * tb[keep])
    return slope, off + float(np.percentile(res, 90))


def _regularised_ring(ring: np.ndarray, pts_xy: np.ndarray, is_wall: np.ndarray, tree: cKDTree, cell: float,
                      spacing: float) -> np.ndarray:
    """A footprint ring (V+1, 2), closed, building on its left, moved onto the building's walls.

    The ring runs through outermost points, ragged at the point spacing; it is simplified to its edges
    (Douglas-Peucker at 3/4 of a plan cell). Each edge long enough to hold three bins of two spacings
    is fitted to the building points along it (pts_xy (P, 2), ENU metres, in ``tree``; is_wall (P,)
    marks the wall returns): to the roof's edge (:func:`_edge_line`), and then, where the ALS saw the
    wall (returns along a line within ``_MAX_EAVE_M`` inside that edge, :func:`_wall_line`), to the
    wall, which is what a street-level scanner sees. Consecutive edges meet where their lines
    intersect, so corners stay square instead of being cut; nearly parallel ones (a jog) or an
    intersection far from the vertex keep the vertex on the lines. Returns the closed ring (V'+1, 2).
    """
    from shapely.geometry import LinearRing

    simple = np.asarray(LinearRing(ring).simplify(0.75 * cell, preserve_topology=False).coords)
    if len(simple) < 4:
        return simple
    v = simple[:-1]
    nv = len(v)
    b = np.roll(v, -1, axis=0)
    e = b - v
    length = np.hypot(e[:, 0], e[:, 1])
    u = e / np.maximum(length, 1e-12)[:, None]
    n = np.c_[u[:, 1], -u[:, 0]]  # outward: the building is on the left
    c = v.copy()  # an edge too short to fit stays where the footprint put it
    d = u.copy()
    w = 2.0 * spacing
    near = tree.query_ball_point(0.5 * (v + b), 0.5 * length + 1.5 * cell)
    for k in range(nv):
        if length[k] < 3 * w or len(near[k]) < 3:
            continue
        idx = np.asarray(near[k])  # a list converted once, not for each array it indexes
        rel = pts_xy[idx] - v[k]
        t = rel @ u[k]
        o = rel @ n[k]
        s = (t > 0.5 * cell) & (t < length[k] - 0.5 * cell) & (o > -1.5 * cell) & (o < cell)
        t, o, on_wall = t[s], o[s], is_wall[idx[s]]
        bins = np.floor(t / w).astype(np.int64)
        fit = _edge_line(t, o, bins, cell)
        if fit is None:
            continue
        slope, off = fit
        # where the ALS saw the wall, its returns are the wall itself, under the eaves too
        below = o - (off + slope * t)
        under = on_wall & (below > -_MAX_EAVE_M) & (below < spacing)
        wall = _wall_line(t[under], o[under], bins[under], max(3.0, _WALL_MIN_BIN_SHARE * length[k] / w), spacing)
        if wall is not None:
            slope, off = wall
        c[k] = v[k] + off * n[k]
        dk = u[k] + slope * n[k]
        d[k] = dk / np.hypot(dk[0], dk[1])
    out = np.empty_like(v)
    for k in range(nv):
        j = k - 1  # edge j ends where edge k starts, at v[k]
        cross = d[j, 0] * d[k, 1] - d[j, 1] * d[k, 0]
        pj = c[j] + ((v[k] - c[j]) @ d[j]) * d[j]
        pk = c[k] + ((v[k] - c[k]) @ d[k]) * d[k]
        p = 0.5 * (pj + pk)
        if abs(cross) > np.sin(np.deg2rad(20.0)):
            s_ = ((c[k] - c[j])[0] * d[k, 1] - (c[k] - c[j])[1] * d[k, 0]) / cross
            q = c[j] + s_ * d[j]
            if np.hypot(*(q - v[k])) < 3.0 * cell:
                p = q
        out[k] = p
    return np.r_[out, out[:1]]


class _OutlineMemo:
    """Regularised outlines of roof units, by the content of the points they are drawn from.

    Streaming regions overlap by their margins, so a unit that reaches two cores has the same points
    (the same coordinates in the same order) in both windows, and so the same outline: the later region
    takes it from here instead of triangulating and fitting it again (1 km city: 13 of 94 units). An
    outline is kept while regions that can share its unit may still come: ``keep`` regions after the one
    that drew it (the next column's neighbours of a region come a column's length of regions later).
    Only work is saved; an outline dropped or never stored is drawn again, the same.
    """

    def __init__(self, keep: int) -> None:
        self._keep = keep
        self._lock = threading.Lock()
        self._rings: dict[bytes, tuple[int, list[np.ndarray]]] = {}

    def get(self, key: bytes) -> list[np.ndarray] | None:
        with self._lock:
            hit = self._rings.get(key)
        return None if hit is None else hit[1]

    def put(self, key: bytes, region: int, rings: list[np.ndarray]) -> None:
        with self._lock:
            self._rings[key] = (region, rings)
            stale = [k for k, (r, _) in self._rings.items() if r < region - self._keep]
            for k in stale:
                del self._rings[k]


def _outline_key(edge_xy: np.ndarray, is_wall: np.ndarray, cell: float, spacing: float, min_area: float) -> bytes:
    """A digest of everything a unit's regularised outline depends on (:func:`_unit_rings`)."""
    h = hashlib.blake2b(digest_size=32)
    h.update(np.array([len(edge_xy), cell, spacing, min_area]).tobytes())
    h.update(np.ascontiguousarray(edge_xy, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(is_wall, dtype=bool).tobytes())
    return h.digest()


def _unit_rings(edge_xy: np.ndarray, is_wall: np.ndarray, cell: float, spacing: float, min_area: float,
                memo: tuple[_OutlineMemo, int] | None = None) -> list[np.ndarray]:
    """The regularised rings (V+1, 2), closed, building on their left, of a roof unit's footprint
    (:func:`_unit_polygons`, :func:`_regularised_ring`: exteriors and courtyards) from the points
    edge_xy (P, 2), ENU metres, of its edge cells; is_wall (P,) marks the wall returns among them.
    memo: an :class:`_OutlineMemo` and the region being processed, to reuse a neighbour's outline."""
    key = b""
    if memo is not None:
        key = _outline_key(edge_xy, is_wall, cell, spacing, min_area)
        hit = memo[0].get(key)
        if hit is not None:
            return hit
    polygons = _unit_polygons(edge_xy, _ALPHA_SPACINGS * spacing, min_area)
    rings: list[np.ndarray] = []
    if polygons:
        etree = cKDTree(edge_xy)
        rings = [_regularised_ring(np.asarray(g.coords), edge_xy, is_wall, etree, cell, spacing)
                 for poly in polygons for g in (poly.exterior, *poly.interiors)]
    if memo is not None:
        memo[0].put(key, memo[1], rings)
    return rings


def _facades(bld: np.ndarray, tops: np.ndarray, ground_pts: np.ndarray, all_xy: np.ndarray, spacing: float,
             params: RegistrationParams, core: Bounds | None = None,
             memo: tuple[_OutlineMemo, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Completed façade points (F, 3) and outward normals (F, 3) on the walls of a region's buildings.

    bld: (B, 3) building points (the LAS building class, or the roof points of a tile without one),
    ENU metres; tops: (B,) bool, those that give a wall's top (not wall returns). ground_pts: (G, 3)
    ground points; all_xy: (N, 2) plan positions of every ALS point of the region (where there is data).
    Each roof unit's outline (:func:`_plan_raster`, :func:`_regularised_ring`) is sampled every
    ``facade_step_m``; what the wall faces, probed just outside it, decides the wall: ALS data and no
    building there (a street, a yard) gives a wall down to the ground; a lower roof, a wall down to that
    roof; the same or a higher roof (a boundary inside a block), or no data at all (the edge of the tile,
    the region's window or the corridor), no wall.
    core: (xmin, ymin, xmax, ymax) ENU; when given, units whose outline cannot reach it are skipped
    (a streaming region keeps only its core's points). memo: outlines shared between streaming regions
    (:class:`_OutlineMemo`) and this region's number.
    """
    from scipy import ndimage

    empty = np.zeros((0, 3)), np.zeros((0, 3))
    if len(bld) == 0 or len(ground_pts) == 0:
        return empty
    cell = _PLAN_CELL_SPACINGS * spacing
    r = _plan_raster(bld[tops], all_xy, cell, params.facade_min_height_m)
    if not (r.unit >= 0).any():
        return empty
    gtree = cKDTree(ground_pts[:, :2])
    step_h = params.facade_step_m if params.facade_step_m > 0 else spacing
    step_v = step_h
    offset = params.facade_offset_factor * spacing
    probe = _PROBE_CELLS * cell
    min_area = params.roof_min_area_m2
    # footprints and edge fits use the points of cells within two cells of another unit or of no building
    edge_cell = (ndimage.maximum_filter(r.unit, size=5, mode="constant", cval=-1)
                 != ndimage.minimum_filter(r.unit, size=5, mode="constant", cval=-1))
    unit_cells = np.bincount(r.unit[r.unit >= 0])
    bx, by, _ = r.index(bld[:, :2])
    p_unit = r.unit[bx, by]
    p_edge = edge_cell[bx, by]
    sel = np.nonzero(p_unit >= 0)[0]
    p_order = sel[np.argsort(p_unit[sel], kind="stable")]
    p_units, p_start = np.unique(p_unit[p_order], return_index=True)
    p_end = np.r_[p_start[1:], len(p_order)]
    reach = offset + cell + spacing  # how far outside its points a unit's façade can lie
    out_p, out_n = [], []
    for unit, a, b in zip(p_units, p_start, p_end, strict=True):
        ids = p_order[a:b]
        top_pts = bld[ids[tops[ids]]]
        if len(top_pts) < 4 or unit_cells[unit] * cell * cell < min_area:
            continue
        if core is not None:
            lo, hi = bld[ids, :2].min(axis=0) - reach, bld[ids, :2].max(axis=0) + reach
            if hi[0] < core[0] or hi[1] < core[1] or lo[0] >= core[2] or lo[1] >= core[3]:
                continue
        edge_ids = ids[p_edge[ids]]
        rings = _unit_rings(bld[edge_ids, :2], ~tops[edge_ids], cell, spacing, min_area, memo)
        if not rings:
            continue
        ttree = cKDTree(top_pts[:, :2])
        for ring in rings:
            fp, fn = _wall_samples(ring, int(unit), r, ttree, top_pts, gtree, ground_pts, spacing,
                                   step_h, step_v, offset, probe, params)
            out_p.append(fp)
            out_n.append(fn)
    if not out_p:
        return empty
    return np.concatenate(out_p), np.concatenate(out_n)


def _wall_samples(ring: np.ndarray, unit: int, r: _PlanRaster, ttree: cKDTree, top_pts: np.ndarray,
                  gtree: cKDTree, ground_pts: np.ndarray, spacing: float, step_h: float, step_v: float,
                  offset: float, probe: float, params: RegistrationParams) -> tuple[np.ndarray, np.ndarray]:
    """Façade points (F, 3) and outward normals (F, 3) of one regularised ring (V+1, 2) of a unit."""
    empty = np.zeros((0, 3)), np.zeros((0, 3))
    e = ring[1:] - ring[:-1]
    length = np.hypot(e[:, 0], e[:, 1])
    keep = length > 1e-6
    a0, e, length = ring[:-1][keep], e[keep], length[keep]
    if len(e) == 0:
        return empty
    nrm = np.c_[e[:, 1], -e[:, 0], np.zeros(len(e))] / length[:, None]
    m = np.maximum(1, np.ceil(length / step_h).astype(np.int64))
    edge = np.repeat(np.arange(len(e)), m)
    s = (np.arange(int(m.sum())) - np.repeat(np.cumsum(m) - m, m) + 0.5) / m[edge]
    xy = a0[edge] + s[:, None] * e[edge] + offset * nrm[edge, :2]
    # the wall top: the roof height just inside the edge
    kr = min(4, len(top_pts))
    _, ri = ttree.query(xy, k=kr)
    top = np.median(top_pts[np.asarray(ri).reshape(len(xy), kr), 2], axis=1)
    # what the wall faces, just outside it
    qx, qy, on = r.index(xy + probe * nrm[edge, :2])
    seen = on & r.data[qx, qy]
    q_unit = np.where(seen, r.unit[qx, qy], unit)
    q_top = r.top[qx, qy]
    lower_roof = (q_unit >= 0) & (q_unit != unit)
    open_ground = q_unit < 0
    kg = min(8, len(ground_pts))
    _, gi = gtree.query(xy, k=kg)
    foot = np.median(ground_pts[np.asarray(gi).reshape(len(xy), kg), 2], axis=1)
    foot = np.where(lower_roof, q_top, foot)
    h = top - foot - 0.5 * spacing
    ok = (lower_roof | open_ground) & (h >= params.facade_min_height_m)
    xy, top, foot, edge, h = xy[ok], top[ok], foot[ok], edge[ok], h[ok]
    nz = (h // step_v).astype(np.int64) + 1
    col = np.repeat(np.arange(len(xy)), nz)
    level = np.arange(int(nz.sum())) - np.repeat(np.cumsum(nz) - nz, nz)
    z = foot[col] + (level + 0.5) * step_v
    inside = (z < top[col] - 0.5 * spacing) & (z < foot[col] + params.facade_max_height_m)
    return np.c_[xy[col[inside]], z[inside]], nrm[edge[col[inside]]]


# --------------------------------------------------------------------------------------------
# Public API


def _checked(points_enu: np.ndarray, classification: np.ndarray, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """points (N, 3) float64 and classes (N,) of one region, or the error saying what is wrong with them."""
    pts = np.asarray(points_enu, dtype=np.float64)
    cls = np.asarray(classification)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise TileError(f"extract_als_features: points_enu must have shape (N, 3), got {pts.shape}")
    if cls.shape != (len(pts),):
        raise TileError(f"extract_als_features: classification must have shape ({len(pts)},), got {cls.shape}")
    if not np.all(np.isfinite(pts)):
        raise TileError("extract_als_features: points_enu holds NaN or inf; drop invalid returns first")
    if spacing_m <= 0:
        raise AglocError(f"extract_als_features: spacing_m must be positive, got {spacing_m}")
    return pts, cls


def extract_als_features(
    points_enu: np.ndarray,
    classification: np.ndarray,
    *,
    spacing_m: float,
    ground_classes: tuple[int, ...] | list[int] = (2,),
    building_classes: tuple[int, ...] | list[int] = (6,),
    params: RegistrationParams | None = None,
) -> AlsFeatures:
    """Ground, roof, completed-façade and other planar points of one ALS region.

    points_enu: (N, 3) float64, metres, city ENU frame. classification: (N,) uint8 LAS classes.
    spacing_m: nominal ALS point spacing (sets the roof-size threshold, the façade raster and offset).
    building_classes: LAS classes of buildings (the city's ``als.building_classes``); where the region
    has points of them, they give the roofs and the façade outlines, else roofs are segmented.
    Returns :class:`AlsFeatures`; with ``params.use_facades`` False no façade points are added.
    """
    params = params if params is not None else RegistrationParams()
    pts, cls = _checked(points_enu, classification, spacing_m)
    if len(pts) == 0:
        return _empty(spacing_m)
    return _extract(pts, cls, spacing_m, ground_classes, params, building_classes=building_classes)


def _extract(pts: np.ndarray, cls: np.ndarray, spacing_m: float, ground_classes: tuple[int, ...] | list[int],
             params: RegistrationParams, core: Bounds | None = None,
             building_classes: tuple[int, ...] | list[int] = (6,),
             memo: tuple[_OutlineMemo, int] | None = None, scale_core: Bounds | None = None) -> AlsFeatures:
    """:func:`extract_als_features` on checked input; ``core`` (streaming) limits the work to what a
    region's core needs: ground within ``_GROUND_MARGIN_M`` of it, non-ground points plan-connected
    to it (:func:`_reaching`), façades of roofs that reach it. memo: outlines shared with the
    neighbouring regions (:class:`_OutlineMemo`) and this region's number. scale_core: the area whose 'other'
    points set :func:`thin_other`'s scale (default ``core``; all points without one)."""
    ground_ids = np.asarray(list(ground_classes), dtype=np.int64)
    if core is not None:
        m = _GROUND_MARGIN_M
        far = ~_within(pts, core, m)
        drop = far & _class_mask(cls, ground_ids)
        if drop.any():
            pts, cls = pts[~drop], cls[~drop]
    keep = voxel_keep_one(pts, params.als_voxel_m)
    pts, cls = pts[keep], cls[keep]
    # decided on the region's whole window, before the core's pruning, so the lean work decides alike
    bld_ids = np.asarray(list(building_classes), dtype=np.int64)
    has_building = bool(len(bld_ids)) and bool(_class_mask(cls, bld_ids).any())
    spacing = max(spacing_m, params.als_voxel_m)
    is_ground = _class_mask(cls, ground_ids)
    g_pts, ng_pts = pts[is_ground], pts[~is_ground]
    ng_cls = cls[~is_ground]
    if core is not None and len(ng_pts):
        # reach: façade points lie up to the outline offset outside their building's points, and what a
        # wall faces is probed (and its cells closed) a few plan cells further out
        reach = params.facade_offset_factor * spacing + spacing + (_PROBE_CELLS + 2) * _PLAN_CELL_SPACINGS * spacing
        reach = max(reach, params.facing_radius_m)  # and the structure that gives a vertical face its side
        reaching = _reaching(ng_pts, core, reach, params)
        ng_pts, ng_cls = ng_pts[reaching], ng_cls[reaching]
    # the ground only needs the density of the finest registration level; roofs keep theirs for outlines
    g_pts = g_pts[voxel_keep_one(g_pts, params.ground_voxel_m)]
    k = params.feature_k
    parts: list[AlsFeatures] = []
    if len(g_pts) >= 3:
        fg = eigen_features(g_pts, k=min(k, len(g_pts)))
        ok = np.isfinite(fg.planarity)
        parts.append(AlsFeatures(g_pts[ok], fg.normals[ok], np.full(int(ok.sum()), KIND_GROUND, np.uint8),
                                 np.full(int(ok.sum()), params.ground_weight, np.float32), spacing_m))
    if len(ng_pts) >= 3:
        fn = eigen_features(ng_pts, k=min(k, len(ng_pts)))
        finite = np.isfinite(fn.planarity)
        wall = np.nan_to_num(fn.verticality, nan=1.0) >= params.building_wall_verticality
        if has_building:
            # the class says what is a building: its planar points are roofs (steep ones too), its
            # steepest ones walls (kept as 'other' surfaces below); segments would split real roofs
            is_bld = _class_mask(ng_cls, bld_ids)
            is_roof = is_bld & ~wall & (np.nan_to_num(fn.planarity, nan=0.0) > params.roof_min_planarity)
        else:
            is_roof = _roofs(ng_pts, fn.planarity, fn.normals, spacing, params) >= 0
            is_bld = is_roof
        parts.append(AlsFeatures(ng_pts[is_roof], fn.normals[is_roof], np.full(int(is_roof.sum()), KIND_ROOF, np.uint8),
                                 np.full(int(is_roof.sum()), params.roof_weight, np.float32), spacing_m))
        other = ~is_roof & finite & (np.nan_to_num(fn.scattering, nan=1.0) < params.other_max_scattering)
        # vegetation moves with wind and season, noise is noise: neither is a registration surface
        other &= ~_class_mask(ng_cls, np.asarray(params.other_exclude_classes, dtype=np.int64))
        # the scale from the core alone: its points and their neighbourhoods are the same however much
        # of the margin the lean work dropped
        scale_area = core if scale_core is None else scale_core
        thin = thin_other(fn.eigenvalues, other, params.other_max_thickness_ratio,
                          None if scale_area is None else _within(ng_pts, scale_area))
        o_pts = ng_pts[other]
        o_nrm, o_kind = face_outward(o_pts, fn.normals[other], ng_pts, params)
        o_kind[~thin[other]] = KIND_OTHER_MIXED
        parts.append(AlsFeatures(o_pts, o_nrm, o_kind, np.full(len(o_pts), params.other_weight, np.float32), spacing_m))
        if params.use_facades and len(g_pts):
            # outlines from whole buildings (the class: steep roofs and wall returns included), or from
            # the roofs found; a wall's top from its building's points that are not wall returns
            fp, fnrm = _facades(ng_pts[is_bld], ~wall[is_bld], g_pts, pts[:, :2], spacing, params, core, memo)
            parts.append(AlsFeatures(fp, fnrm.astype(np.float32), np.full(len(fp), KIND_FACADE, np.uint8),
                                     np.full(len(fp), params.facade_weight, np.float32), spacing_m))
    out = AlsFeatures.concatenate(parts)
    out.spacing_m = spacing_m
    log.debug("ALS features: %s", out.counts())
    return out


def extract_als_features_streaming(
    read_region: Callable[[Bounds], tuple[np.ndarray, np.ndarray]],
    bounds_enu: Bounds,
    *,
    spacing_m: float,
    ground_classes: tuple[int, ...] | list[int] = (2,),
    building_classes: tuple[int, ...] | list[int] = (6,),
    params: RegistrationParams | None = None,
    workers: int = 2,
    cache: RegionCache | None = None,
    cores: Sequence[Bounds] | None = None,
) -> Iterator[AlsFeatures]:
    """Features of a large area, one square region at a time (memory bounded by ``workers`` regions).

    read_region: given (xmin, ymin, xmax, ymax) in ENU metres, returns (points_enu (N, 3), classes (N,))
    of the ALS inside it (e.g. a COPC bounds query); it is called from one thread at a time, so it
    need not be thread-safe. bounds_enu: the area (xmin, ymin, xmax, ymax).
    Each region of ``params.region_size_m`` is read with ``params.region_margin_m`` around it so roofs
    crossing its border are whole (a building cut by the window's edge gets no wall there: no data lies
    beyond it); a region yields only the points inside its core. Work outside the core is limited to
    what the core needs: roofs (and so non-ground features) over the whole window, ground only within a
    few metres of the core, façades only of roof units that reach the core. ground_classes,
    building_classes: as for :func:`extract_als_features`.
    workers: regions processed at once, in threads (numpy, scipy and shapely release the GIL for most
    of their work; Open3D's calls hold it: two threads' covariances of 300k points took 1.57 s against
    1.49 s one after the other); results come in the same order as with one worker.
    cache: where a region's result is looked up by the content of its window, its core and
    ``cache``'s settings (:mod:`agloc.als.region_cache`), and stored when computed; the results are the
    same with or without it. The caller's settings string must hold spacing, classes and parameters.
    cores: the regions to make, instead of a grid from the corner of ``bounds_enu`` (a city's fixed
    region grid, ``agloc.als.regions``), column by column; each is read with the margin around it.
    """
    params = params if params is not None else RegistrationParams()
    x0, y0, x1, y1 = bounds_enu
    if not (x1 > x0 and y1 > y0):
        raise AglocError(f"extract_als_features_streaming: empty bounds {bounds_enu}")
    if spacing_m <= 0:
        raise AglocError(f"extract_als_features_streaming: spacing_m must be positive, got {spacing_m}")
    if workers < 1:
        raise AglocError(f"extract_als_features_streaming: workers must be at least 1, got {workers}")
    size, margin = params.region_size_m, params.region_margin_m
    if cores is None:
        column = np.arange(y0, y1, size)
        cores = [(float(xa), float(ya), min(float(xa) + size, x1), min(float(ya) + size, y1))
                 for xa in np.arange(x0, x1, size) for ya in column]
        per_column = len(column)
    else:
        cores = [tuple(float(v) for v in c) for c in cores]  # type: ignore[misc]
        if any(not (c[2] > c[0] and c[3] > c[1]) for c in cores):
            raise AglocError("extract_als_features_streaming: a region core is empty")
        per_column = max(Counter(c[0] for c in cores).values(), default=0)
    read_lock = threading.Lock()
    # a region's neighbours come at most a column and one region after it (the cores run column by column)
    outlines = _OutlineMemo(keep=per_column + 1)

    def one(region: int, core: Bounds) -> AlsFeatures | None:
        xa, ya, xb, yb = core
        with read_lock:
            pts, cls = read_region((xa - margin, ya - margin, xb + margin, yb + margin))
        if len(pts) == 0:
            return None
        pts, cls = _checked(pts, cls, spacing_m)
        key = cache.key(core, pts, cls) if cache is not None else ""
        if cache is not None and (hit := cache.get(key)) is not None:
            return AlsFeatures(hit["points"], hit["normals"], hit["kind"], hit["weight"], spacing_m)
        f = _extract(pts, cls, spacing_m, ground_classes, params, core=core, building_classes=building_classes,
                     memo=(outlines, region))
        p = f.points
        out = f.select((p[:, 0] >= xa) & (p[:, 0] < xb) & (p[:, 1] >= ya) & (p[:, 1] < yb))
        if cache is not None:
            cache.put(key, out.columns())
        return out

    if workers == 1:
        for i, core in enumerate(cores):
            part = one(i, core)
            if part is not None:
                yield part
        return
    ex = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="als-region")
    try:
        pending: deque[Future[AlsFeatures | None]] = deque()
        for i, core in enumerate(cores):
            pending.append(ex.submit(one, i, core))
            if len(pending) >= workers:
                part = pending.popleft().result()
                if part is not None:
                    yield part
        while pending:
            part = pending.popleft().result()
            if part is not None:
                yield part
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


FEATURE_COLUMNS: dict[str, tuple[str, int]] = {"points": ("f8", 3), "normals": ("f4", 3), "kind": ("u1", 0),
                                               "weight": ("f4", 0)}
"""Columns of a feature cell store (``agloc.als.cells``), as (dtype, width)."""


def feature_store_writer(folder: str | Path, cell_m: float, spacing_m: float) -> CellStoreWriter:
    """A cell store for features, written part by part (a streaming region each)."""
    return CellStoreWriter(folder, cell_m, FEATURE_COLUMNS, xy_column="points", attrs={"spacing_m": float(spacing_m)})


def features_of_cells(store: CellStore, keys: np.ndarray | list[int]) -> AlsFeatures:
    """The features stored in the cells ``keys`` of a feature cell store."""
    c = store.read_cells(keys)
    return AlsFeatures(c["points"], c["normals"], c["kind"], c["weight"], float(store.attrs.get("spacing_m", 0.0)))


def save_features(features: AlsFeatures, path: str | Path) -> Path:
    """Write features as an npz (atomically: temp name, then rename)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, points=features.points, normals=features.normals.astype(np.float32),
                        kind=features.kind.astype(np.uint8), weight=features.weight.astype(np.float32),
                        spacing_m=np.float64(features.spacing_m), format=np.array("agloc-als-features-1"))
    write_bytes_atomic(p, buf.getvalue())
    return p


def load_features(path: str | Path) -> AlsFeatures:
    """Read features written by :func:`save_features`."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            if str(z["format"]) != "agloc-als-features-1":
                raise TileError(f"{p}: not an agloc ALS feature file (format {z['format']!s})")
            f = AlsFeatures(z["points"].astype(np.float64), z["normals"], z["kind"], z["weight"], float(z["spacing_m"]))
    except FileNotFoundError:
        raise TileError(f"{p}: ALS feature file not found") from None
    except (KeyError, ValueError, OSError) as exc:
        raise TileError(f"{p}: unreadable ALS feature file ({exc}); rebuild it with extract_als_features") from None
    n = len(f.points)
    if f.points.shape != (n, 3) or f.normals.shape != (n, 3) or f.kind.shape != (n,) or f.weight.shape != (n,):
        raise TileError(f"{p}: ALS feature arrays disagree in length; rebuild the file")
    return f


def plot_facades(features: AlsFeatures, path_png: str | Path, *, max_points: int = 400_000) -> Path:
    """Top view of ground, roofs and completed façades, for the report (PNG, written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = Path(path_png)
    p.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    styles = {KIND_GROUND: ("0.82", 0.3, "ground"), KIND_OTHER: ("tab:green", 0.6, "other"),
              KIND_OTHER_FACING: ("tab:olive", 0.6, "other, side known"),
              KIND_OTHER_MIXED: ("tab:brown", 0.6, "other, mixed surfaces"),
              KIND_ROOF: ("tab:blue", 0.6, "roof"), KIND_FACADE: ("tab:red", 1.2, "completed façade")}
    for k, (color, size, label) in styles.items():
        sel = np.nonzero(features.kind == k)[0]
        total = len(sel)
        if total > max_points:
            sel = rng.choice(sel, max_points, replace=False)
        ax.scatter(features.points[sel, 0], features.points[sel, 1], s=size, c=color, label=f"{label} ({total})",
                   linewidths=0)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("ALS features: roofs and completed façades")
    ax.legend(loc="upper right", markerscale=8)
    try:
        with atomic_path(p, suffix=".png") as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)
    return p
