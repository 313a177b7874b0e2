"""The released tree of one sequence: images, ALS patches, poses, times, calibration, projections.

``package_sequence`` writes ``<out>/<city>/<sequence>/`` (layout in docs/release-format.md):
ALS voxel-downsampled to ``packaging.als_resolution_m`` and cut into square patches of side
``packaging.als_patch_size_m`` on a grid aligned to multiples of that side in the city ENU frame
(the paper's "patches of 100 m²" read as 100 m patches, i.e. a side of 100 m); each image is paired
with the patch holding most of the ALS points inside its view frustum up to
``packaging.pairing_range_m`` (a street along a patch boundary sees the neighbouring patch more than
the one under the camera). Patches keep the source tiles' intensity and return numbers and carry
the map frame's WKT2 in their LAS header. Images are downscaled by the camera's ``downscale`` and
keep their lens distortion; the intrinsics are scaled to match. Beside ``poses.txt`` (the paper's
``T_map_lidar``), the camera poses ``T_map_cam`` are written as TUM and KITTI files.

The same inputs give the same bytes (fixed number formats, fixed LAS header date, deterministic
JPEG encoding), so a release's manifest is reproducible. The sequence is written under a temporary
name and renamed into place, so an interrupted run leaves the previous tree intact.
"""

from __future__ import annotations

import contextvars
import io
import logging
import os
import shutil
import tempfile
import threading
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agloc.config import CityConfig, as_matrix
from agloc.errors import ReleaseError
from agloc.io import release_files as rf
from agloc.sensors.data import ImageFrame
from agloc.trajectory import Trajectory, invert_T
from agloc.types import JsonObject

if TYPE_CHECKING:
    from PIL.Image import Image as PILImage

log = logging.getLogger(__name__)

_STAMP_TOL_S = 1e-6


@dataclass
class SequenceSummary:
    """What ``package_sequence`` wrote for one sequence (its row of the paper's Table of pairs).

    bbox_enu: [xmin, ymin, zmin, xmax, ymax, zmax] of the patches written, metres, city ENU frame.
    t_start, t_end: first and last image stamp, s, sensor clock.
    """

    city: str
    sequence: str
    split: str
    path: str
    n_images: int
    n_patches: int
    n_pairs: int
    n_als_points: int
    n_skipped_no_als: int
    length_m: float
    bbox_enu: list[float]
    t_start: float
    t_end: float
    patch_format: str
    has_sigmas: bool
    has_gnss_prior: bool
    patch_size_m: float
    als_resolution_m: float
    image_size: list[int] = field(default_factory=list)
    pairing_range_m: float = 0.0
    n_paired_off_camera_cell: int = 0

    def to_dict(self) -> JsonObject:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: JsonObject) -> SequenceSummary:
        try:
            return cls(**d)
        except TypeError as exc:
            raise ReleaseError(f"release.json: a sequence entry does not match the summary format: {exc}") from None


# ----------------------------------------------------------------------------------------------
# Sampling


def select_image_stamps(lidar_at_camera: Trajectory, spacing_m: float) -> np.ndarray:
    """Indices of frames one per ``spacing_m`` of travel along the trajectory.

    lidar_at_camera: the LiDAR poses at the camera stamps. The first frame is kept, then each
    frame whose travelled distance is at least ``spacing_m`` past the last kept one, so a stop
    (no travel) yields no new frames. Returns (M,) int64 indices, increasing.
    """
    if spacing_m <= 0:
        raise ReleaseError(f"image spacing must be positive, got {spacing_m} m")
    if len(lidar_at_camera) == 0:
        return np.zeros(0, np.int64)
    dist = lidar_at_camera.distances()
    out = [0]
    last = dist[0]
    while True:
        # the first frame past the next threshold; searchsorted keeps this O(M log N)
        j = int(np.searchsorted(dist, last + spacing_m - 1e-9, side="left"))
        if j >= len(dist):
            break
        out.append(j)
        last = dist[j]
    return np.asarray(out, dtype=np.int64)


def _spaced(positions: np.ndarray, spacing_m: float) -> np.ndarray:
    traj = Trajectory(np.arange(len(positions), dtype=float),
                      np.tile(np.eye(4), (len(positions), 1, 1)))
    traj.poses[:, :3, 3] = positions
    return select_image_stamps(traj, spacing_m)


# ----------------------------------------------------------------------------------------------
# ALS preparation


@dataclass
class VoxelCloud:
    """ALS points after voxel downsampling, one per occupied voxel, sorted by voxel.

    points: (M, 3) float64 metres, the centroid of the voxel's points. classification: (M,) uint8,
    the voxel's most frequent class (lowest on ties). intensity: (M,) uint16, the mean of the
    voxel's points. return_number, number_of_returns: (M,) uint8, those of the point of the
    majority class nearest the centroid (a return number does not average).
    """

    points: np.ndarray
    classification: np.ndarray
    intensity: np.ndarray
    return_number: np.ndarray
    number_of_returns: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def subset(self, idx: np.ndarray) -> VoxelCloud:
        return VoxelCloud(self.points[idx], self.classification[idx], self.intensity[idx],
                          self.return_number[idx], self.number_of_returns[idx])


def _attribute(values: np.ndarray | None, n: int, name: str, dtype: type) -> np.ndarray:
    if values is None:
        return np.zeros(n, dtype)
    a = np.asarray(values)
    if a.shape != (n,):
        raise ReleaseError(f"ALS {name} needs shape ({n},) like the points, got {a.shape}")
    return a


def voxel_downsample_cloud(points: np.ndarray, classification: np.ndarray, voxel_m: float, *,
                           intensity: np.ndarray | None = None, return_number: np.ndarray | None = None,
                           number_of_returns: np.ndarray | None = None) -> VoxelCloud:
    """One point per occupied voxel with its attributes (see ``VoxelCloud``).

    points: (N, 3) float64 metres; classification: (N,) uint8; intensity (N,) uint16 and return
    numbers (N,) uint8, each None for zeros. Voxels are aligned to multiples of ``voxel_m`` so
    patches cut from different runs agree. Output is sorted by voxel (deterministic).
    """
    return _voxel_downsample(points, classification, voxel_m, intensity=intensity, return_number=return_number,
                             number_of_returns=number_of_returns)[0]


_VOTE_TABLE_MAX = 1 << 24  # (voxel, class) vote counts held as one table up to this many entries (128 MiB)


def _voxel_downsample(points: np.ndarray, classification: np.ndarray, voxel_m: float, *,
                      intensity: np.ndarray | None = None, return_number: np.ndarray | None = None,
                      number_of_returns: np.ndarray | None = None) -> tuple[VoxelCloud, np.ndarray, np.ndarray]:
    """``voxel_downsample_cloud`` and the voxel indices it spans: (cloud, lo (3,) int64, hi (3,) int64),
    the lowest and highest ``floor(point / voxel_m)`` per axis (zeros for no point), which tell
    whether the voxels of a cell's points all nest in that cell (``_CellClouds``).

    The packager's largest cost on a long drive, so written for speed, every step giving the bytes the
    plain formulation gives (test_voxel_downsample_matches_a_per_voxel_reading_with_ties): voxel
    indices per axis (a column reduction over (N, 3) is several times slower), one unstable sort of
    the voxel code packed with the input index (which makes the order stable: points of a voxel stay in
    input order) instead of a stable argsort, and the majority class from a table of per-voxel class
    counts instead of sorting (voxel, class) pairs.
    """
    pts = np.asarray(points, dtype=np.float64)
    cls = np.asarray(classification).astype(np.int64)
    n = len(pts)
    inten = _attribute(intensity, n, "intensity", np.uint16).astype(np.float64)
    ret = _attribute(return_number, n, "return_number", np.uint8)
    nret = _attribute(number_of_returns, n, "number_of_returns", np.uint8)
    if n == 0:
        z = np.zeros(0, np.uint8)
        zero = np.zeros(3, np.int64)
        return VoxelCloud(pts.reshape(0, 3), z, np.zeros(0, np.uint16), z.copy(), z.copy()), zero, zero.copy()
    axes = [np.floor(pts[:, a] / voxel_m).astype(np.int64) for a in range(3)]
    lo = np.array([int(q.min()) for q in axes], np.int64)
    hi = np.array([int(q.max()) for q in axes], np.int64)
    dims = hi - lo + 1
    if float(np.prod(dims.astype(np.float64))) > 2.0**62:
        raise ReleaseError(f"ALS extent too large for voxel {voxel_m} m")
    # the voxel's row-major code over the occupied box (np.ravel_multi_index's numbering)
    lin = ((axes[0] - lo[0]) * dims[1] + (axes[1] - lo[1])) * dims[2] + (axes[2] - lo[2])
    del axes
    # group the points by voxel (voxels in increasing order), keeping input order inside each voxel,
    # which the tie rules below rely on: the input index packed under the code makes every key distinct
    shift = max(1, (n - 1).bit_length())
    if int(np.prod(dims)).bit_length() + shift <= 63:
        key = (lin << shift) | np.arange(n, dtype=np.int64)
        key.sort()
        perm = key & ((1 << shift) - 1)
        sorted_lin = key >> shift
        del key
    else:
        perm = np.argsort(lin, kind="stable")
        sorted_lin = lin[perm]
    del lin
    new = np.ones(n, bool)
    new[1:] = sorted_lin[1:] != sorted_lin[:-1]
    starts = np.nonzero(new)[0]
    n_vox = len(starts)
    counts = np.diff(np.append(starts, n))
    group = np.cumsum(new) - 1  # the voxel of each sorted point
    inv = np.empty(n, np.int64)
    inv[perm] = group
    centroid = np.column_stack([np.bincount(inv, weights=pts[:, k]) for k in range(3)]) / counts[:, None]
    vox_cls = _majority_class(inv, cls, n_vox)
    mean_int = np.rint(np.bincount(inv, weights=inten) / counts)
    # the representative point: of the majority class, nearest the centroid (then the first in input);
    # the squared distance summed over x, y, z in that order, as a row sum adds them
    d2 = np.zeros(n)
    for k in range(3):
        dk = pts[:, k] - centroid[:, k][inv]
        d2 += dk * dk
    d2[cls != vox_cls[inv]] = np.inf
    d2s = d2[perm]
    at_min = np.nonzero(d2s == np.minimum.reduceat(d2s, starts)[group])[0]
    rep = perm[at_min[np.r_[True, group[at_min][1:] != group[at_min][:-1]]]]  # one per voxel, in voxel order
    cloud = VoxelCloud(centroid, vox_cls.astype(np.uint8), np.clip(mean_int, 0, 65535).astype(np.uint16),
                       ret[rep].astype(np.uint8), nret[rep].astype(np.uint8))
    return cloud, lo, hi


def _majority_class(inv: np.ndarray, cls: np.ndarray, n_vox: int) -> np.ndarray:
    """(n_vox,) int64: per voxel the class of most of its points, the lowest on ties.

    inv: (N,) the voxel of each point; cls: (N,) int64 classes. A table of counts (voxel, class
    present) where it is small (a survey uses a handful of classes), else the pairs sorted.
    """
    used = np.unique(cls) if cls.min() < 0 or cls.max() > 255 else np.flatnonzero(np.bincount(cls, minlength=256))
    if len(used) == 1:
        return np.full(n_vox, used[0], np.int64)
    if used[0] >= 0 and used[-1] <= 255 and n_vox * len(used) <= _VOTE_TABLE_MAX:
        code = np.zeros(256, np.int64)
        code[used] = np.arange(len(used))
        votes = np.bincount(inv * len(used) + code[cls], minlength=n_vox * len(used)).reshape(n_vox, len(used))
        return used[np.argmax(votes, axis=1)]  # argmax: the first of the largest, the lowest class
    pair, pair_counts = np.unique(inv * 256 + cls, return_counts=True)
    vox, pcls = pair // 256, pair % 256
    order = np.lexsort((pcls, -pair_counts, vox))  # per voxel: most points, then lowest class
    first = np.ones(len(order), bool)
    first[1:] = vox[order][1:] != vox[order][:-1]
    out = np.zeros(n_vox, np.int64)
    out[vox[order][first]] = pcls[order][first]
    return out


def voxel_downsample(points: np.ndarray, classification: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel: the centroid, with the voxel's most frequent class.

    points: (N, 3) float64 metres; classification: (N,) uint8. See ``voxel_downsample_cloud``.
    """
    v = voxel_downsample_cloud(points, classification, voxel_m)
    return v.points, v.classification


def _cell(xy: np.ndarray, size_m: float) -> np.ndarray:
    return np.floor(np.asarray(xy) / size_m).astype(np.int64)


def _every_image_kept(reader: AlsReader, cam_cells: np.ndarray, size_m: float, voxel_m: float) -> bool:
    """Whether every image is kept whatever the pairing gives it: each camera cell holds a point of a
    voxel inside the cell, not on its border layer of voxels.

    cam_cells: (K, 2) int64, the images' camera cells. An image is left out only when it is paired with
    (falls back to) its camera cell and that cell holds no downsampled point. A point x in cell i has
    the voxel index ``floor(x / voxel_m)`` of the cell's own range give or take one (one rounding), so
    a voxel of an inner index holds points of that cell alone and its centroid lies in the cell, in a
    region's cloud however it is downsampled (``_CellClouds``): the cell holds a point, the image is
    kept. False where ``voxel_m`` does not divide ``size_m`` (the argument needs whole voxels a cell).
    """
    ratio = size_m / voxel_m
    r = round(ratio)
    if r < 3 or abs(ratio - r) > 1e-9 * ratio:
        return False
    for c0, c1 in np.unique(np.asarray(cam_cells, dtype=np.int64), axis=0).tolist():
        pts = np.asarray(reader(_range_box((c0, c1, c0 + 1, c1 + 1), size_m))["points_enu"], dtype=np.float64)
        i = np.floor(pts[:, 0] / voxel_m).astype(np.int64)  # as _voxel_downsample numbers the voxels
        j = np.floor(pts[:, 1] / voxel_m).astype(np.int64)
        inner = (i > c0 * r) & (i < (c0 + 1) * r - 1) & (j > c1 * r) & (j < (c1 + 1) * r - 1)
        if not inner.any():
            return False
    return True


def _occupied_cells(points: np.ndarray, size_m: float) -> set[tuple[int, int]]:
    """The patch cells holding points (N, 3), metres, map frame; through one int64 code a cell, as a
    row-wise unique over (N, 2) cells is several times slower."""
    if len(points) == 0:
        return set()
    pc = _cell(points[:, :2], size_m)
    lo = pc.min(axis=0)
    span = int(pc[:, 1].max() - lo[1]) + 1
    codes = np.unique((pc[:, 0] - lo[0]) * span + (pc[:, 1] - lo[1]))
    return {(int(a), int(b)) for a, b in zip((codes // span + lo[0]).tolist(), (codes % span + lo[1]).tolist(),
                                             strict=True)}


def _group_by_cell(pt_cells: np.ndarray, wanted_cells: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """{cell: indices of the points in it} for the wanted cells that hold points (sorted indices)."""
    if len(pt_cells) == 0:
        return {}

    def code(c: np.ndarray) -> np.ndarray:
        return (c[:, 0].astype(np.int64) << 32) + (c[:, 1].astype(np.int64) + (1 << 31))

    pc = code(pt_cells)
    order = np.argsort(pc, kind="stable")
    sorted_pc = pc[order]
    out: dict[tuple[int, int], np.ndarray] = {}
    for c in np.unique(wanted_cells, axis=0):
        k = code(c[None])[0]
        lo, hi = np.searchsorted(sorted_pc, [k, k + 1])
        if hi > lo:
            out[(int(c[0]), int(c[1]))] = order[lo:hi]
    return out


_MIN_DEPTH_M = 0.5  # project_points' default: what "in front of the camera" means for pairing
_PAIR_BOX_M = (8.0, 2.0)  # sides of the coarse and fine boxes pair_by_view decides whole (_ViewBoxes)
_PAIR_BATCH = 32  # images whose boxes are decided in one vectorised pass
# Margins of the whole-box decisions, far above the rounding of the per-point arithmetic (~1e-13 of
# the values): a box that close to a boundary of the view has its points tested one by one instead.
_REL_EPS = 1e-9
_ABS_EPS = 1e-6


def _box_ranges(start: np.ndarray, count: np.ndarray) -> np.ndarray:
    """The indices start[b], ..., start[b] + count[b] - 1 of every b, one range after the other."""
    before = np.cumsum(count) - count
    return np.arange(int(count.sum()), dtype=np.int64) + np.repeat(start - before, count)


def _row_key(rows: np.ndarray) -> np.ndarray:
    """(N,) int64 codes of (N, D) int64 rows, equal exactly where the rows are (ordered as the rows are)."""
    rel = rows - rows.min(axis=0)
    dims = rel.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) < 2.0**62:
        return np.ravel_multi_index(rel.T, dims)
    return np.unique(rows, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)


@dataclass
class _ViewBoxes:
    """The ALS points sorted into coarse boxes split into fine boxes, each box in one patch cell.

    A view takes or drops a box whole where it can (``_classify_boxes``). Fine box f holds
    ``points[start[f]:start[f] + count[f]]`` (``code``: the cell of each sorted point); coarse box c
    holds fine boxes ``first[c]:first[c] + n_fine[c]``. lo, hi: (B, 3) float64 m, map frame, the
    bounding box of each box's own points, so a box holds its points exactly whatever rounding put
    a point in it. reach: the largest half diagonal of a coarse box, for the neighbour query.
    """

    points: np.ndarray
    code: np.ndarray
    start: np.ndarray
    count: np.ndarray
    cell: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    first: np.ndarray
    n_fine: np.ndarray
    c_count: np.ndarray
    c_cell: np.ndarray
    c_lo: np.ndarray
    c_hi: np.ndarray
    reach: float

    @classmethod
    def build(cls, points: np.ndarray, code: np.ndarray, coarse_m: float, fine_m: float) -> _ViewBoxes:
        ckey = _row_key(np.column_stack([code, np.floor(points / coarse_m).astype(np.int64)]))
        fkey = _row_key(np.floor(points / fine_m).astype(np.int64))
        order = np.lexsort((fkey, ckey))
        ckey, fkey = ckey[order], fkey[order]
        c_new = np.ones(len(order), bool)
        c_new[1:] = ckey[1:] != ckey[:-1]
        f_new = c_new.copy()
        f_new[1:] |= fkey[1:] != fkey[:-1]
        start, c_start = np.nonzero(f_new)[0], np.nonzero(c_new)[0]
        pts, scode = points[order], code[order]
        first = np.searchsorted(start, c_start)
        c_lo = np.minimum.reduceat(pts, c_start, axis=0)
        c_hi = np.maximum.reduceat(pts, c_start, axis=0)
        return cls(points=pts, code=scode, start=start, count=np.diff(np.append(start, len(pts))),
                   cell=scode[start], lo=np.minimum.reduceat(pts, start, axis=0),
                   hi=np.maximum.reduceat(pts, start, axis=0), first=first,
                   n_fine=np.diff(np.append(first, len(start))), c_count=np.diff(np.append(c_start, len(pts))),
                   c_cell=scode[c_start], c_lo=c_lo, c_hi=c_hi,
                   reach=float(0.5 * np.sqrt(((c_hi - c_lo) ** 2).sum(axis=1)).max()))


def _imul(alo: np.ndarray, ahi: np.ndarray, blo: np.ndarray, bhi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.stack([alo * blo, alo * bhi, ahi * blo, ahi * bhi])
    return p.min(axis=0), p.max(axis=0)


def _isq(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    l2, h2 = lo * lo, hi * hi
    return np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(l2, h2)), np.maximum(l2, h2)


def _iscale(c: float, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (c * lo, c * hi) if c >= 0 else (c * hi, c * lo)


def _widen(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = _ABS_EPS + _REL_EPS * np.maximum(np.abs(lo), np.abs(hi))
    return lo - m, hi + m


def _tiles_in_view(a_edges: np.ndarray, b_edges: np.ndarray, calib: rf.Calibration) -> tuple[np.ndarray, np.ndarray]:
    """(surely (nb, na) bool, maybe (nb, na) bool): tiles of normalised image coordinates (x/z, y/z)
    every point of which projects inside the image, and those of which some point may.

    a_edges (na + 1,), b_edges (nb + 1,): the tile edges, increasing. Interval arithmetic through
    ``project_points``' lens model (plumb_bob, points at a normalised radius of 2 or more dropped),
    with margins, so "surely" and "not maybe" hold for the per-point arithmetic too.
    """
    a0, b0 = np.meshgrid(a_edges[:-1], b_edges[:-1])
    a1, b1 = np.meshgrid(a_edges[1:], b_edges[1:])
    alo, ahi = _widen(a0, a1)
    blo, bhi = _widen(b0, b1)
    inside_r: np.ndarray | bool = True
    outside_r: np.ndarray | bool = False
    dist = calib.distortion
    if dist is not None and np.any(dist):
        k1, k2, p1, p2, k3 = (float(x) for x in dist)
        a2, b2 = _isq(alo, ahi), _isq(blo, bhi)
        rr = (a2[0] + b2[0], a2[1] + b2[1])
        rr4 = (rr[0] * rr[0], rr[1] * rr[1])  # r2 >= 0: its powers are monotone
        rr6 = (rr4[0] * rr[0], rr4[1] * rr[1])
        t1, t2, t3 = _iscale(k1, *rr), _iscale(k2, *rr4), _iscale(k3, *rr6)
        radial = (1 + t1[0] + t2[0] + t3[0], 1 + t1[1] + t2[1] + t3[1])
        ab = _imul(alo, ahi, blo, bhi)
        x1, x2 = _imul(alo, ahi, *radial), _iscale(2 * p1, *ab)
        x3 = _iscale(p2, rr[0] + 2 * a2[0], rr[1] + 2 * a2[1])
        y1, y3 = _imul(blo, bhi, *radial), _iscale(2 * p2, *ab)
        y2 = _iscale(p1, rr[0] + 2 * b2[0], rr[1] + 2 * b2[1])
        alo, ahi = x1[0] + x2[0] + x3[0], x1[1] + x2[1] + x3[1]
        blo, bhi = y1[0] + y2[0] + y3[0], y1[1] + y2[1] + y3[1]
        inside_r = rr[1] < 4.0 - 1e-6
        outside_r = rr[0] > 4.0 + 1e-6
    Km = calib.K
    u0, u1 = _iscale(float(Km[0, 0]), alo, ahi)
    s0, s1 = _iscale(float(Km[0, 1]), blo, bhi)
    ulo, uhi = _widen(u0 + s0 + Km[0, 2], u1 + s1 + Km[0, 2])
    v0, v1 = _iscale(float(Km[1, 1]), blo, bhi)
    vlo, vhi = _widen(v0 + Km[1, 2], v1 + Km[1, 2])
    w, h = calib.width - 0.5, calib.height - 0.5
    surely = inside_r & (ulo >= -0.5) & (uhi < w) & (vlo >= -0.5) & (vhi < h)
    maybe = ~(outside_r | (uhi < -0.5) | (ulo >= w) | (vhi < -0.5) | (vlo >= h))
    return np.asarray(surely), np.asarray(maybe)


def _inner_rectangle(surely: np.ndarray) -> tuple[int, int, int, int] | None:
    """(r0, r1, c0, c1): rows r0:r1 and columns c0:c1 all True, a large such rectangle (None if none).

    Starts from the bounding box of the True tiles and drops, one at a time, the border row or
    column with the largest share of False ones: the view's tiles are nearly a rectangle (a lens
    bends its edges a little), so this keeps nearly all of them.
    """
    rows, cols = np.nonzero(surely.any(axis=1))[0], np.nonzero(surely.any(axis=0))[0]
    if rows.size == 0:
        return None
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    while r0 < r1 and c0 < c1:
        sub = surely[r0:r1, c0:c1]
        if sub.all():
            return r0, r1, c0, c1
        bad = [(~sub[0]).mean(), (~sub[-1]).mean(), (~sub[:, 0]).mean(), (~sub[:, -1]).mean()]
        side = int(np.argmax(bad))
        r0, r1, c0, c1 = (r0 + (side == 0), r1 - (side == 1), c0 + (side == 2), c1 - (side == 3))
    return None


@dataclass(frozen=True)
class _ViewCone:
    """The image's view as planes through the camera centre, for deciding boxes whole.

    Every point that projects inside the image has normalised coordinates (x/z, y/z) in the outer
    rectangle ``outer`` = (a_lo, a_hi, b_lo, b_hi); every point in front of the camera whose
    normalised coordinates lie in ``inner`` projects inside (``inner`` None: no such rectangle).
    ``planes``: (9, 3), or (5, 3) without an inner rectangle: the camera-frame linear forms whose
    signs decide a box: z, then x - a z and y - b z at the outer bounds, then at the inner ones.
    """

    outer: tuple[float, float, float, float]
    inner: tuple[float, float, float, float] | None
    planes: np.ndarray

    @classmethod
    def of(cls, calib: rf.Calibration) -> _ViewCone | None:
        """The cone of ``calib``'s image, from tiles of normalised coordinates decided by interval
        arithmetic (``_tiles_in_view``): a coarse pass over every place a visible point can be, a
        fine pass over the outer rectangle it finds. None if no point can be in view."""
        dist = calib.distortion
        if dist is not None and np.any(dist):
            box = (-2.0, 2.0, -2.0, 2.0)  # project_points drops normalised radii of 2 and more
        else:  # the image rectangle through the inverse of K (no lens): its bounding box
            Ki = np.linalg.inv(calib.K)
            uv = np.array([[u, v, 1.0] for u in (-0.5, calib.width - 0.5) for v in (-0.5, calib.height - 0.5)])
            ab = uv @ Ki.T
            ab = ab[:, :2] / ab[:, 2:]
            pad = 0.01 * (np.ptp(ab, axis=0) + 1e-3)
            box = (ab[:, 0].min() - pad[0], ab[:, 0].max() + pad[0], ab[:, 1].min() - pad[1], ab[:, 1].max() + pad[1])
        for n in (128, 256):
            a_edges = np.linspace(box[0], box[1], n + 1)
            b_edges = np.linspace(box[2], box[3], n + 1)
            surely, maybe = _tiles_in_view(a_edges, b_edges, calib)
            rows, cols = np.nonzero(maybe.any(axis=1))[0], np.nonzero(maybe.any(axis=0))[0]
            if rows.size == 0:
                return None
            box = (a_edges[cols[0]], a_edges[cols[-1] + 1], b_edges[rows[0]], b_edges[rows[-1] + 1])
        rect = _inner_rectangle(surely)
        inner = None if rect is None else (a_edges[rect[2]], a_edges[rect[3]], b_edges[rect[0]], b_edges[rect[1]])
        forms = [(0.0, 0.0, 1.0)]
        for a_lo, a_hi, b_lo, b_hi in [box] + ([inner] if inner is not None else []):
            forms += [(1.0, 0.0, -a_hi), (1.0, 0.0, -a_lo), (0.0, 1.0, -b_hi), (0.0, 1.0, -b_lo)]
        def four(r: Sequence[float]) -> tuple[float, float, float, float]:
            return float(r[0]), float(r[1]), float(r[2]), float(r[3])

        return cls(four(box), None if inner is None else four(inner), np.array(forms))


def _classify_boxes(lo: np.ndarray, hi: np.ndarray, owner: np.ndarray, cam: np.ndarray, T_cam_map: np.ndarray,
                    cone: _ViewCone, range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(all_in (B,) bool, all_out (B,) bool): boxes whose every point is in view, or none is.

    lo, hi: (B, 3) float64 m, map frame, bounding boxes; owner: (B,) int, non-decreasing, the image
    each box is seen from, indexing cam: (K, 3) the camera centres and T_cam_map: (K, 4, 4) the
    camera poses. The view is ``pair_by_view``'s: within ``range_m`` of the camera, in front of it
    (camera z above ``_MIN_DEPTH_M``), projecting inside the image (``cone``). A linear form's
    range over a box is its value at the centre plus or minus the half extents weighted by its
    coefficients' magnitudes, so each test is exact; each keeps a margin far above rounding, so a
    box near a boundary of the view is neither in nor out, and its points are tested one by one.
    """
    if len(lo) == 0:
        return np.zeros(0, bool), np.zeros(0, bool)
    r2 = range_m * range_m
    c = cam[owner]
    dlo, dhi = lo - c, hi - c
    far2 = np.maximum(dlo * dlo, dhi * dhi).sum(axis=1)
    gap = np.maximum(np.maximum(dlo, -dhi), 0.0)
    all_in = far2 < r2 * (1 - 1e-7)
    all_out = (gap * gap).sum(axis=1) > r2 * (1 + 1e-7)
    cen, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    P = cone.planes
    mid = np.empty((len(lo), len(P)))  # each form at the box centre
    rad = np.empty((len(lo), len(P)))  # and its half range over the box
    ks, first = np.unique(owner, return_index=True)
    for k, s, e in zip(ks.tolist(), first.tolist(), [*first[1:].tolist(), len(owner)], strict=True):
        PR = P @ T_cam_map[k, :3, :3]  # the forms on map-frame offsets
        mid[s:e] = cen[s:e] @ PR.T + P @ T_cam_map[k, :3, 3]
        rad[s:e] = half[s:e] @ np.abs(PR).T
    m = _ABS_EPS + _REL_EPS * (np.abs(mid) + rad)
    lo_f, hi_f = mid - rad - m, mid + rad + m
    # in front, or wholly behind the nearest depth counted
    all_in &= lo_f[:, 0] > _MIN_DEPTH_M
    all_out |= hi_f[:, 0] < _MIN_DEPTH_M
    # beyond one of the outer planes: a point in front there has x/z or y/z outside the outer rectangle
    all_out |= (lo_f[:, 1] > 0) | (hi_f[:, 2] < 0) | (lo_f[:, 3] > 0) | (hi_f[:, 4] < 0)
    if cone.inner is None:
        return np.zeros(len(lo), bool), all_out
    all_in &= (hi_f[:, 5] < 0) & (lo_f[:, 6] > 0) & (hi_f[:, 7] < 0) & (lo_f[:, 8] > 0)
    return all_in & ~all_out, all_out


def pair_by_view(lidar_poses: np.ndarray, calib: rf.Calibration, points: np.ndarray, size_m: float,
                 range_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The patch cell each image sees most of: the cell holding most ALS points inside its view.

    lidar_poses: (K, 4, 4) ``T_map_lidar`` at the image stamps. points: (N, 3) float64 metres, map
    frame (the released, downsampled ALS). A point is in view when it lies within ``range_m`` of the
    camera centre (squared distance at most ``range_m**2``), in front of the camera and projects
    inside the image (``project_points``, lens distortion included); occlusion is not modelled. Ties
    go to the cell under the camera, then to the lowest (i, j). An image with no point in view falls
    back to the cell under its camera. Returns cells (K, 2) int64, in_view (K,) int64 points seen,
    in_cell (K,) int64 of them in the chosen cell (0 and 0 for a fallback).

    The counts are exact, but few points are projected, which makes pairing several times faster
    than projecting every point within range: the points are held in boxes (``_ViewBoxes``, of
    ``_PAIR_BOX_M``: 8 m split into 2 m), a box wholly inside the view counts all its points at once
    and a box wholly outside drops them (``_classify_boxes``, exact tests with margins far above
    rounding); only the points of fine boxes across a boundary of the view get the per-point test.
    tests/test_package_pairing.py holds this to the plain definition on scenes full of close calls.
    """
    from scipy.spatial import cKDTree

    from agloc.release.projection import project_points

    poses = np.asarray(lidar_poses, dtype=np.float64)
    K = len(poses)
    T_cam_map = calib.T_cam_lidar @ invert_T(poses)
    cam_pos = (poses @ invert_T(calib.T_cam_lidar))[:, :3, 3]
    cam_cells = _cell(cam_pos[:, :2], size_m)
    cells = cam_cells.copy()
    in_view = np.zeros(K, np.int64)
    in_cell = np.zeros(K, np.int64)
    if len(points) == 0:
        return cells, in_view, in_cell
    # cells as one int64 code each, ordered as (i, j) lexicographically, so a 1-D unique counts them
    pc = _cell(points[:, :2], size_m)
    lo = np.minimum(pc.min(axis=0), cam_cells.min(axis=0))
    span = int(max(pc[:, 1].max(), cam_cells[:, 1].max()) - lo[1]) + 1
    code = (pc[:, 0] - lo[0]) * span + (pc[:, 1] - lo[1])
    cam_code = (cam_cells[:, 0] - lo[0]) * span + (cam_cells[:, 1] - lo[1])
    n_codes = int(max(code.max(), cam_code.max())) + 1
    cone = _ViewCone.of(calib)
    if cone is None:
        return cells, in_view, in_cell
    boxes = _ViewBoxes.build(np.asarray(points, dtype=np.float64), code, *_PAIR_BOX_M)
    tree = cKDTree(0.5 * (boxes.c_lo + boxes.c_hi))
    r2 = range_m * range_m
    for b0 in range(0, K, _PAIR_BATCH):
        b1 = min(K, b0 + _PAIR_BATCH)
        lists = tree.query_ball_point(cam_pos[b0:b1], range_m + boxes.reach + _ABS_EPS, workers=-1)
        img = np.repeat(np.arange(b0, b1), [len(x) for x in lists])
        cand = np.concatenate([np.asarray(x, dtype=np.int64) for x in lists])
        # coarse boxes: counted whole, dropped, or opened into their fine boxes
        c_in, c_out = _classify_boxes(boxes.c_lo[cand], boxes.c_hi[cand], img, cam_pos, T_cam_map, cone,
                                      range_m)
        mixed = ~(c_in | c_out)
        fine = _box_ranges(boxes.first[cand[mixed]], boxes.n_fine[cand[mixed]])
        f_img = np.repeat(img[mixed], boxes.n_fine[cand[mixed]])
        f_in, f_out = _classify_boxes(boxes.lo[fine], boxes.hi[fine], f_img, cam_pos, T_cam_map, cone,
                                      range_m)
        # the points of fine boxes across a boundary, one by one: the definition's own tests
        f_mixed = ~(f_in | f_out)
        pidx = _box_ranges(boxes.start[fine[f_mixed]], boxes.count[fine[f_mixed]])
        p_img = np.repeat(f_img[f_mixed], boxes.count[fine[f_mixed]])
        d = boxes.points[pidx] - cam_pos[p_img]
        near = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2] <= r2
        pidx, p_img = pidx[near], p_img[near]
        bounds = np.searchsorted(p_img, np.arange(b0, b1 + 1))
        seen = []
        for k in range(b0, b1):
            sel = pidx[bounds[k - b0]:bounds[k - b0 + 1]]
            if sel.size:
                _, _, idx = project_points(boxes.points[sel], poses[k], calib.T_cam_lidar, calib.K,
                                           calib.distortion, calib.width, calib.height, _MIN_DEPTH_M)
                seen.append((np.full(idx.size, k), boxes.code[sel[idx]]))
        # (image, cell) counts of the batch, then per image the most seen cell with the tie rules
        imgs = np.concatenate([img[c_in], f_img[f_in], *(s[0] for s in seen)])
        codes = np.concatenate([boxes.c_cell[cand[c_in]], boxes.cell[fine[f_in]], *(s[1] for s in seen)])
        weights = np.concatenate([boxes.c_count[cand[c_in]], boxes.count[fine[f_in]],
                                  *(np.ones(s[1].size, np.int64) for s in seen)])
        if imgs.size == 0:
            continue
        uniq, inv = np.unique(imgs.astype(np.int64) * n_codes + codes, return_inverse=True)
        counts = np.bincount(inv.reshape(-1), weights=weights).astype(np.int64)
        u_img, u_code = uniq // n_codes, uniq % n_codes
        order = np.lexsort((u_code, u_code != cam_code[u_img], -counts, u_img))
        head = order[np.r_[True, u_img[order][1:] != u_img[order][:-1]]]
        k_img = u_img[head]
        cells[k_img] = np.column_stack([u_code[head] // span + lo[0], u_code[head] % span + lo[1]])
        in_cell[k_img] = counts[head]
        in_view[b0:b1] = np.bincount(u_img - b0, weights=counts, minlength=b1 - b0).astype(np.int64)
    return cells, in_view, in_cell


def map_crs_wkt2(city: CityConfig) -> str:
    """WKT2 of the city's ENU (map) frame, as the patches, release.json and STAC carry it."""
    from agloc.geo import enu_crs_wkt2, frame_from_config

    return enu_crs_wkt2(frame_from_config(city.enu_origin), f"agloc {city.name} ENU")


def patch_name(cell: tuple[int, int], fmt: str) -> str:
    """File name of the patch of grid cell (i, j): covers [i*s, (i+1)*s) x [j*s, (j+1)*s) in ENU."""
    return f"patch_{cell[0]}_{cell[1]}.{fmt}"


# ----------------------------------------------------------------------------------------------
# Images


def _scaled_size(width: int, height: int, scale: float) -> tuple[int, int]:
    return max(1, round(width * scale)), max(1, round(height * scale))


def release_calibration(city: CityConfig) -> rf.Calibration:
    """Camera calibration at the release resolution (intrinsics scaled by the downscale factor)."""
    cam = city.sensors.camera
    w, h = _scaled_size(cam.width, cam.height, cam.downscale)
    sx, sy = w / cam.width, h / cam.height
    K = np.array([[cam.fx * sx, 0.0, (cam.cx + 0.5) * sx - 0.5],
                  [0.0, cam.fy * sy, (cam.cy + 0.5) * sy - 0.5],
                  [0.0, 0.0, 1.0]])
    dist = np.asarray(cam.distortion, dtype=float) if cam.distortion_model == "plumb_bob" else np.zeros(5)
    return rf.Calibration(w, h, K, cam.distortion_model, dist, as_matrix(city.sensors.T_cam_lidar))


_ENCODE_AHEAD = 8  # images handed to the encoding thread and not yet written, at most


def _pil_image(image: np.ndarray) -> PILImage:
    """``image`` (H, W, 3) uint8 RGB as a Pillow image of its own pixels (a copy)."""
    from PIL import Image

    return Image.fromarray(image)


def _write_jpeg(path: Path, im: PILImage, size: tuple[int, int], quality: int, want_pixels: bool) -> np.ndarray | None:
    """Write ``im`` scaled to ``size`` as the JPEG ``path`` of the sequence's temporary tree; return the
    (h, w, 3) uint8 pixels encoded where ``want_pixels`` (a sampled image's projection draws on them).

    Encoded straight into the file, where Pillow encodes without the interpreter lock (into memory it
    holds it); the bytes are the same. The file gets the mode the atomic writers give (0644) but no
    atomic write of its own: the tree is renamed into place whole once complete, and on a thousand
    images a temporary sibling and a rename each is most of the time spent writing them.
    """
    from PIL import Image

    if im.size != size:
        im = im.resize(size, Image.Resampling.LANCZOS)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    with os.fdopen(fd, "wb") as f:
        os.fchmod(fd, 0o644)
        im.save(f, format="JPEG", quality=quality, optimize=False, progressive=False)
    return np.asarray(im) if want_pixels else None


def _collect(job: tuple[Future[np.ndarray | None], int, str], samples: list[tuple[int, str, np.ndarray]]) -> None:
    """Wait for one image's encoding (raising its error) and keep its pixels if it is sampled."""
    fut, k, name = job
    pixels = fut.result()
    if pixels is not None:
        samples.append((k, name, pixels))


# ----------------------------------------------------------------------------------------------
# Packaging


AlsReader = Callable[[tuple[float, float, float, float]], dict[str, np.ndarray]]
"""ALS of a plan box (xmin, ymin, xmax, ymax), ENU metres, xmin <= x < xmax: ``points_enu`` (N, 3),
``classification``, ``intensity``, ``return_number``, ``number_of_returns`` (N,). Rows come in one
fixed order of the source (a box's rows are the larger box's rows that lie in it, in the same order),
so a voxel's points are summed in the same order whichever box they are read in."""


def array_reader(points_enu: np.ndarray, classification: np.ndarray, *, intensity: np.ndarray | None = None,
                 return_number: np.ndarray | None = None, number_of_returns: np.ndarray | None = None) -> AlsReader:
    """An :data:`AlsReader` over arrays held in memory (small scenes, tests)."""
    n = len(points_enu)
    cols = {"points_enu": np.asarray(points_enu, dtype=np.float64), "classification": np.asarray(classification),
            "intensity": _attribute(intensity, n, "intensity", np.uint16),
            "return_number": _attribute(return_number, n, "return_number", np.uint8),
            "number_of_returns": _attribute(number_of_returns, n, "number_of_returns", np.uint8)}
    xy = cols["points_enu"][:, :2]

    def read(box: tuple[float, float, float, float]) -> dict[str, np.ndarray]:
        m = (xy[:, 0] >= box[0]) & (xy[:, 0] < box[2]) & (xy[:, 1] >= box[1]) & (xy[:, 1] < box[3])
        return {k: v[m] for k, v in cols.items()}

    return read


def image_regions(cam_xy: np.ndarray, region_m: float) -> list[np.ndarray]:
    """Consecutive images in runs whose camera positions (K, 2) fit a square of ``region_m``."""
    out: list[np.ndarray] = []
    start = 0
    lo = hi = None
    for k, p in enumerate(np.asarray(cam_xy, dtype=np.float64)):
        nlo = p if lo is None else np.minimum(lo, p)
        nhi = p if hi is None else np.maximum(hi, p)
        if k > start and np.any(nhi - nlo > region_m):
            out.append(np.arange(start, k))
            start, nlo, nhi = k, p, p
        lo, hi = nlo, nhi
    if len(cam_xy):
        out.append(np.arange(start, len(cam_xy)))
    return out


def _cells_range(cam_xy: np.ndarray, range_m: float, size_m: float) -> tuple[int, int, int, int]:
    """(i0, j0, i1, j1): the whole patch cells i0 <= i < i1, j0 <= j < j1 around cameras (K, 2) out to
    ``range_m``: what pairing them can touch."""
    lo = np.floor((cam_xy.min(axis=0) - range_m) / size_m)
    hi = np.floor((cam_xy.max(axis=0) + range_m) / size_m) + 1
    return int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])


def _range_box(r: tuple[int, int, int, int], size_m: float) -> tuple[float, float, float, float]:
    """The plan box (xmin, ymin, xmax, ymax) of the cells of ``r`` (``_cells_range``); a cell's edges are
    these same products, so a box's rows are exactly its cells' rows."""
    return r[0] * size_m, r[1] * size_m, r[2] * size_m, r[3] * size_m


class _CellClouds:
    """The downsampled ALS of patch cells, each read and downsampled once from its own cell's box.

    A released patch is the downsample of its own cell, and a region's pairing cloud the downsample
    of the region's box of whole cells. Where every cell of the box nests its voxels (the voxel
    indices of its points lie in the cell's own range, ``size_m / voxel_m`` per cell and axis), no
    voxel holds points of two cells, so the region's voxels are its cells' voxels, of the same points
    in the same order (``AlsReader``), with the same centroids to the bit: the region cloud is its
    cells' clouds together, and a cell shared by two regions and its patch cost one downsample, not
    three. A box with a cell that does not nest (a voxel size that does not divide the patch size,
    rounding at a cell edge) is downsampled whole, as each region was before. Cells are kept while
    the current or the last region's box holds them (``retain``), so a worker holds two regions, not
    the corridor.
    """

    def __init__(self, reader: AlsReader, size_m: float, voxel_m: float) -> None:
        self._reader = reader
        self._size_m = size_m
        self._voxel_m = voxel_m
        self._ratio = max(1, round(size_m / voxel_m))  # voxel indices per cell and axis (disjoint ranges)
        self._cells: dict[tuple[int, int], tuple[VoxelCloud, bool]] = {}

    def cell(self, c: tuple[int, int]) -> tuple[VoxelCloud, bool]:
        """(the downsampled ALS of cell c, whether its voxels nest in it)."""
        got = self._cells.get(c)
        if got is None:
            cols = self._reader(_range_box((c[0], c[1], c[0] + 1, c[1] + 1), self._size_m))
            v, lo, hi = _voxel_downsample(cols["points_enu"], cols["classification"], self._voxel_m,
                                          intensity=cols["intensity"], return_number=cols["return_number"],
                                          number_of_returns=cols["number_of_returns"])
            r = self._ratio
            nested = len(v) == 0 or bool(lo[0] >= c[0] * r and hi[0] < (c[0] + 1) * r
                                         and lo[1] >= c[1] * r and hi[1] < (c[1] + 1) * r)
            got = self._cells[c] = (v, nested)
        return got

    def retain(self, cells: Iterable[tuple[int, int]]) -> None:
        """Forget every cell but ``cells``."""
        keep = set(cells)
        for c in [c for c in self._cells if c not in keep]:
            del self._cells[c]

    def region(self, r: tuple[int, int, int, int]) -> VoxelCloud:
        """The downsampled ALS of the box of cells ``r`` (``_cells_range``), in no particular order."""
        parts = [self.cell((i, j)) for i in range(r[0], r[2]) for j in range(r[1], r[3])]
        if not all(nested for _, nested in parts):
            return _downsampled(self._reader(_range_box(r, self._size_m)), self._voxel_m)
        clouds = [v for v, _ in parts]
        return VoxelCloud(*(np.concatenate([getattr(v, f) for v in clouds]) for f in
                            ("points", "classification", "intensity", "return_number", "number_of_returns")))

    def patch(self, c: tuple[int, int]) -> VoxelCloud:
        """The released patch of cell c: the cell's downsample less any voxel whose centroid lies outside."""
        v = self.cell(c)[0]
        inside = np.all(_cell(v.points[:, :2], self._size_m) == np.asarray(c), axis=1)
        return v.subset(np.nonzero(inside)[0])


class _PatchSpill:
    """Patches cut while their region's cells are at hand, kept on disk until the tree is written.

    The packager pairs a region at a time and writes the patches afterwards; holding the cut patches
    would hold the released ALS of the whole drive, and cutting them again would downsample every
    cell twice. ``folder``: a scratch folder (inside the sequence's temporary tree, removed with it).
    """

    _FIELDS = ("points", "classification", "intensity", "return_number", "number_of_returns")

    def __init__(self, folder: Path) -> None:
        self._folder = folder
        self._folder.mkdir()
        self._held: set[tuple[int, int]] = set()

    def __contains__(self, c: object) -> bool:
        return c in self._held

    def _path(self, c: tuple[int, int]) -> Path:
        return self._folder / f"{c[0]}_{c[1]}.npz"

    def put(self, c: tuple[int, int], v: VoxelCloud) -> None:
        np.savez(self._path(c), **{f: getattr(v, f) for f in self._FIELDS})
        self._held.add(c)

    def get(self, c: tuple[int, int]) -> VoxelCloud | None:
        """The patch of cell c as put, to the bit; None if it was not."""
        if c not in self._held:
            return None
        with np.load(self._path(c)) as z:
            return VoxelCloud(*(z[f] for f in self._FIELDS))


def _downsampled(cols: dict[str, np.ndarray], res: float) -> VoxelCloud:
    return voxel_downsample_cloud(cols["points_enu"], cols["classification"], res, intensity=cols["intensity"],
                                  return_number=cols["return_number"], number_of_returns=cols["number_of_returns"])


def package_sequence(
    out_dir: Path,
    *,
    city: CityConfig,
    sequence: str,
    lidar_poses: Trajectory,
    sigmas: np.ndarray | None,
    images: Iterable[ImageFrame],
    als_points_enu: np.ndarray | None,
    als_classification: np.ndarray | None,
    gnss_prior_enu: np.ndarray | None,
    sample_projections: int = 12,
    als_intensity: np.ndarray | None = None,
    als_return_number: np.ndarray | None = None,
    als_number_of_returns: np.ndarray | None = None,
    quality: tuple[np.ndarray, list[list[str]]] | None = None,
    spans: JsonObject | None = None,
    als_reader: AlsReader | None = None,
) -> SequenceSummary:
    """Write ``<out_dir>/<city>/<sequence>/`` and return its summary.

    lidar_poses: ``T_map_lidar`` at the selected image stamps (K poses), city ENU frame.
    sigmas: (K, 2) 1-sigma position (m) and rotation (deg) per pose, or None.
    images: K frames, same order and stamps as ``lidar_poses``, full sensor resolution RGB.
    als_points_enu: (N, 3) float64 metres, city ENU; als_classification: (N,) ASPRS classes.
    als_intensity (N,) uint16, als_return_number and als_number_of_returns (N,) uint8: the source
    tiles' values, kept in the patches (None writes zeros: a source without them).
    gnss_prior_enu: (K, 3) noisy GNSS position per image, ENU metres, or None.
    quality: ((K,) bool flags, span kinds per image) written as ``quality.txt`` (``agloc.graph.quality``);
    spans: the sequence's degraded spans by kind (``[[start, end], ...]`` unix s) as ``spans.json``.
    Each image is paired with the patch holding most ALS points in its view (``pair_by_view``);
    images that see no ALS point and whose own cell holds none are left out (``n_skipped_no_als``).
    als_reader: where the ALS comes from instead of the arrays (``read(box)``, e.g. a cell store's
    ``read_box``): the images are paired a region of ``packaging.region_m`` at a time and each patch
    is cut from its own cell, so the corridor is never held whole. Both give the same release: voxels
    nest in patch cells, a region's box holds every point within ``pairing_range_m`` of its images.
    """
    seq_cfg = city.sequence(sequence)
    pk = city.processing.packaging
    cam = city.sensors.camera
    K = len(lidar_poses)
    if K == 0:
        raise ReleaseError(f"{city.name}/{sequence}: no image poses to package")
    for name, arr, cols in (("sigmas", sigmas, 2), ("gnss_prior_enu", gnss_prior_enu, 3)):
        if arr is not None and np.asarray(arr).shape != (K, cols):
            raise ReleaseError(f"{city.name}/{sequence}: {name} must have shape ({K}, {cols}), "
                               f"got {np.asarray(arr).shape}")
    for k, T in enumerate(lidar_poses.poses):
        why = rf.rotation_problem(T)
        if why:
            raise ReleaseError(f"{city.name}/{sequence}: pose {k} {why}")
    if als_reader is None:
        if als_points_enu is None or als_classification is None:
            raise ReleaseError(f"{city.name}/{sequence}: no ALS given (arrays or a reader)")
        als = np.asarray(als_points_enu, dtype=np.float64)
        als_cls = np.asarray(als_classification)
        if als.ndim != 2 or als.shape[1] != 3 or als_cls.shape != (als.shape[0],):
            raise ReleaseError(f"{city.name}/{sequence}: ALS needs (N, 3) points and (N,) classes, "
                               f"got {als.shape} and {als_cls.shape}")
        als_reader = array_reader(als, als_cls, intensity=als_intensity, return_number=als_return_number,
                                  number_of_returns=als_number_of_returns)

    calib = release_calibration(city)
    T_cam_lidar = calib.T_cam_lidar
    cam_pos = (lidar_poses.poses @ invert_T(T_cam_lidar))[:, :3, 3]
    cam_cells = _cell(cam_pos[:, :2], pk.als_patch_size_m)

    size_m, res = pk.als_patch_size_m, pk.als_resolution_m
    regions = image_regions(cam_pos[:, :2], pk.region_m)
    seq_root = Path(out_dir) / city.name
    seq_root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{sequence}.", suffix=".part", dir=seq_root))
    cancel = threading.Event()
    pool: ThreadPoolExecutor | None = None
    try:
        (tmp / "images").mkdir()
        write_images = partial(_write_images, tmp, where=f"{city.name}/{sequence}", stamps=lidar_poses.stamps,
                               images=images, size=(calib.width, calib.height), sensor_size=(cam.width, cam.height),
                               jpeg_quality=pk.jpeg_quality)
        early: Future[list[tuple[int, str, np.ndarray]]] | None = None
        # the camera cells as pair_by_view computes them a region at a time, too: its fallback cells
        region_cells = [_cell((lidar_poses.poses[idx] @ invert_T(T_cam_lidar))[:, :3, 3][:, :2], size_m)
                        for idx in regions]
        if _every_image_kept(als_reader, np.vstack([cam_cells, *region_cells]), size_m, res):
            # Then the images' names and the sampled ones are known before the pairing: they are decoded,
            # encoded and written by other threads while this one pairs them. The two take about half of
            # the stage each, and ran one after the other on one core.
            pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="agloc-images")
            early = pool.submit(contextvars.copy_context().run, write_images, keep=np.ones(K, bool),
                                sample=_sample_positions(K, sample_projections), cancel=cancel)
        cells = cam_cells.copy()
        occupied: set[tuple[int, int]] = set()
        clouds = _CellClouds(als_reader, size_m, res)
        spill = _PatchSpill(tmp / ".patches")
        last_box: set[tuple[int, int]] = set()
        for idx in regions:
            if early is not None and early.done():
                early.result()  # an image's error now, not after the pairing
            r = _cells_range(cam_pos[idx, :2], pk.pairing_range_m, size_m)
            in_box = {(i, j) for i in range(r[0], r[2]) for j in range(r[1], r[3])}
            clouds.retain(in_box | last_box)  # a box's edge wavers with the cameras' sway: keep the last one's
            last_box = in_box
            cloud = clouds.region(r)
            cells[idx], _, _ = pair_by_view(lidar_poses.poses[idx], calib, cloud.points, size_m, pk.pairing_range_m)
            occupied.update(_occupied_cells(cloud.points, size_m))
            del cloud
            # the patches its images are paired with, cut while the region's cells are at hand
            for c in {(int(a), int(b)) for a, b in cells[idx].tolist()}:
                if c in in_box and c not in spill:
                    spill.put(c, clouds.patch(c))
        clouds.retain(())
        keep = np.array([tuple(c) in occupied for c in cells.tolist()], dtype=bool)

        def patch_cloud(c: tuple[int, int]) -> VoxelCloud:
            """The released patch of cell c: the downsampled ALS of that cell alone (its voxels nest in it)."""
            got = spill.get(c)
            return got if got is not None else _CellClouds(als_reader, size_m, res).patch(c)

        n_skipped = int((~keep).sum())
        if not keep.any():
            raise ReleaseError(f"{city.name}/{sequence}: no image sees or lies over ALS points; check the ALS tiles "
                               "cover the trajectory and share its ENU frame")
        if n_skipped:
            log.warning("%s/%s: %d image(s) seeing no ALS point and over cells without any left out", city.name,
                        sequence, n_skipped)
        n_off = int(np.sum(keep & np.any(cells != cam_cells, axis=1)))
        sample = _sample_positions(int(keep.sum()), sample_projections)
        samples: Callable[[], list[tuple[int, str, np.ndarray]]]
        if early is None:
            samples = partial(list, write_images(keep=keep, sample=sample))
        elif n_skipped:
            raise ReleaseError(f"{city.name}/{sequence}: {n_skipped} image(s) left out although every camera cell "
                               "holds ALS points inside it; this is a bug of the packager, please report it")
        else:
            samples = early.result  # the patches are written while the last images are
        summary = _write_tree(tmp, city=city, sequence=sequence, split=seq_cfg.split, lidar_poses=lidar_poses,
                              sigmas=sigmas, sample=sample, samples=samples, keep=keep, cells=cells,
                              patch_cloud=patch_cloud,
                              gnss_prior_enu=gnss_prior_enu, calib=calib, jpeg_quality=pk.jpeg_quality,
                              patch_format=pk.patch_format, size=(calib.width, calib.height),
                              crs_wkt=map_crs_wkt2(city))
        if quality is not None:
            kept = np.nonzero(keep)[0]
            rf.write_quality(tmp / "quality.txt", np.asarray(quality[0], dtype=bool)[kept],
                             [quality[1][k] for k in kept])
        if spans is not None:
            from agloc.io.atomic import write_json_atomic

            write_json_atomic(tmp / "spans.json", spans)
        summary.n_skipped_no_als = n_skipped
        summary.n_paired_off_camera_cell = n_off
        shutil.rmtree(tmp / ".patches")
        final = seq_root / sequence
        old = None
        if final.exists():
            old = seq_root / f".{sequence}.old"
            if old.exists():
                shutil.rmtree(old)
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        cancel.set()  # the images' thread stops at its next image; wait for it before removing its folder
        if pool is not None:
            pool.shutdown(wait=True)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
    log.info("%s/%s: packaged %d images, %d patches", city.name, sequence, summary.n_images, summary.n_patches)
    return summary


def _sample_positions(n: int, sample_projections: int) -> set[int]:
    """Positions among the n kept images whose projections are drawn: evenly spread, first and last."""
    if sample_projections <= 0 or n == 0:
        return set()
    return set(np.unique(np.linspace(0, n - 1, min(sample_projections, n)).round().astype(int)).tolist())


class _CancelledError(Exception):
    """The images' thread was told to stop (the packaging failed elsewhere)."""


def _write_images(root: Path, *, where: str, stamps: np.ndarray, images: Iterable[ImageFrame], keep: np.ndarray,
                  sample: set[int], size: tuple[int, int], sensor_size: tuple[int, int], jpeg_quality: int,
                  cancel: threading.Event | None = None) -> list[tuple[int, str, np.ndarray]]:
    """Write ``root/images/<i>.jpg`` for the kept images (i counts them) and return (k, name, (h, w, 3)
    uint8 pixels) of those at the ``sample`` positions, for their projections.

    stamps: (K,) the poses' stamps, which the images must match in order; keep: (K,) bool. The images
    are scaled, encoded and written by a second thread while this one decodes the next (Pillow leaves
    the interpreter lock off while it resamples and encodes into a file): on a thousand images the two
    halves of the work are of a size. ``cancel`` set stops the loop between images (``_CancelledError``).
    """
    samples: list[tuple[int, str, np.ndarray]] = []
    n_seen = 0
    out_i = 0
    pending: deque[tuple[Future[np.ndarray | None], int, str]] = deque()
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="agloc-jpeg") as encoder:
        for k, frame in enumerate(images):
            if cancel is not None and cancel.is_set():
                raise _CancelledError
            if k >= len(stamps):
                raise ReleaseError(f"{where}: more images than poses ({len(stamps)})")
            n_seen += 1
            if abs(frame.stamp - stamps[k]) > _STAMP_TOL_S:
                raise ReleaseError(f"{where}: image {k} has stamp {frame.stamp:.9f} but its pose "
                                   f"{stamps[k]:.9f}; images and poses must be in the same order")
            if not keep[k]:
                continue
            img = np.asarray(frame.image)
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise ReleaseError(f"{where}: image {k} must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
            if (img.shape[1], img.shape[0]) != sensor_size:
                raise ReleaseError(f"{where}: image {k} is {img.shape[1]}x{img.shape[0]} px but the camera "
                                   f"calibration is for {sensor_size[0]}x{sensor_size[1]}")
            name = f"{out_i:06d}.jpg"
            # Image.fromarray copies the pixels (Pillow holds RGB in 4 bytes a pixel), here, before the
            # source may reuse its buffer for the next frame
            pending.append((encoder.submit(_write_jpeg, root / "images" / name, _pil_image(img), size,
                                           jpeg_quality, out_i in sample), k, name))
            out_i += 1
            while len(pending) > _ENCODE_AHEAD or (pending and pending[0][0].done()):
                _collect(pending.popleft(), samples)
        while pending:
            _collect(pending.popleft(), samples)
    if n_seen != len(stamps):
        raise ReleaseError(f"{where}: {n_seen} images for {len(stamps)} poses")
    return samples


def _write_tree(root: Path, *, city: CityConfig, sequence: str, split: str, lidar_poses: Trajectory,
                sigmas: np.ndarray | None, sample: set[int],
                samples: Callable[[], list[tuple[int, str, np.ndarray]]], keep: np.ndarray,
                cells: np.ndarray, patch_cloud: Callable[[tuple[int, int]], VoxelCloud],
                gnss_prior_enu: np.ndarray | None, calib: rf.Calibration, jpeg_quality: int, patch_format: str,
                size: tuple[int, int], crs_wkt: str) -> SequenceSummary:
    """Everything of the tree but the images (``_write_images``): patches, the patch index, poses,
    times, calibration, then the projections of the images at the ``sample`` positions, whose pixels
    ``samples()`` gives once the images are written (they may still be being written until then)."""
    from agloc.release.projection import contact_sheet, overlay, project_points

    kept = np.nonzero(keep)[0]
    n = len(kept)
    (root / "als_patches").mkdir()
    (root / "calib").mkdir()

    # patches: only those an image is paired with
    used = sorted({tuple(c) for c in cells[kept].tolist()})
    centers: dict[tuple[int, int], tuple[float, float, float]] = {}
    size_m = city.processing.packaging.als_patch_size_m
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    sample_cells = {tuple(cells[kept[i]].tolist()) for i in sample}
    sample_points: dict[tuple[int, int], np.ndarray] = {}
    n_als_points = 0
    for c in used:
        v = patch_cloud(c)
        p = v.points
        rf.write_patch(root / "als_patches" / patch_name(c, patch_format), p, v.classification,
                       intensity=v.intensity, return_number=v.return_number,
                       number_of_returns=v.number_of_returns, crs_wkt=crs_wkt)
        n_als_points += len(p)
        if c in sample_cells:
            sample_points[c] = p
        zc = 0.5 * (float(p[:, 2].min()) + float(p[:, 2].max()))
        centers[c] = ((c[0] + 0.5) * size_m, (c[1] + 0.5) * size_m, zc)
        lo = np.minimum(lo, [c[0] * size_m, c[1] * size_m, p[:, 2].min()])
        hi = np.maximum(hi, [(c[0] + 1) * size_m, (c[1] + 1) * size_m, p[:, 2].max()])

    rows: list[rf.PatchIndexRow] = []
    for i, c in enumerate(map(tuple, cells[kept].tolist())):
        rows.append(rf.PatchIndexRow(f"{i:06d}.jpg", patch_name(c, patch_format), centers[c]))  # type: ignore[arg-type]
    poses = lidar_poses.poses[kept]
    rf.write_poses(root / "poses.txt", poses)
    rf.write_times(root / "times.txt", lidar_poses.stamps[kept])
    # the camera poses a localization method is scored on, in the formats evo and KITTI tools read
    T_map_cam = poses @ invert_T(calib.T_cam_lidar)
    rf.write_poses_tum(root / "poses_cam.tum", lidar_poses.stamps[kept], T_map_cam)
    rf.write_poses_kitti(root / "poses_cam_kitti.txt", T_map_cam)
    rf.write_patch_index(root / "patch_index.txt", rows)
    if sigmas is not None:
        rf.write_poses_sigma(root / "poses_sigma.txt", np.asarray(sigmas)[kept])
    if gnss_prior_enu is not None:
        rf.write_positions(root / "gnss_prior.txt", np.asarray(gnss_prior_enu)[kept])
    rf.write_calibration(root / "calib", calib)

    drawn = samples()
    if drawn:
        (root / "projections").mkdir()
        from PIL import Image

        sheet = []
        for k, name, small in drawn:
            p = sample_points[tuple(cells[k].tolist())]  # type: ignore[index]
            uv, depth, _ = project_points(p, lidar_poses.poses[k], calib.T_cam_lidar, calib.K,
                                          calib.distortion, calib.width, calib.height)
            ov = overlay(small, uv, depth)
            buf = io.BytesIO()
            Image.fromarray(ov).save(buf, format="JPEG", quality=jpeg_quality)
            rf.write_bytes_atomic(root / "projections" / name, buf.getvalue())
            sheet.append(ov)
        buf = io.BytesIO()
        Image.fromarray(contact_sheet(sheet)).save(buf, format="JPEG", quality=jpeg_quality)
        rf.write_bytes_atomic(root / "projections" / "contact_sheet.jpg", buf.getvalue())

    length = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()) if n > 1 else 0.0
    return SequenceSummary(
        city=city.name, sequence=sequence, split=split, path=f"{city.name}/{sequence}", n_images=n,
        n_patches=len(used), n_pairs=n, n_als_points=n_als_points,
        n_skipped_no_als=0, length_m=round(length, 3), bbox_enu=[round(float(v), 3) for v in (*lo, *hi)],
        t_start=float(lidar_poses.stamps[kept[0]]), t_end=float(lidar_poses.stamps[kept[-1]]),
        patch_format=patch_format, has_sigmas=sigmas is not None, has_gnss_prior=gnss_prior_enu is not None,
        patch_size_m=size_m, als_resolution_m=city.processing.packaging.als_resolution_m,
        image_size=[size[0], size[1]], pairing_range_m=city.processing.packaging.pairing_range_m)
