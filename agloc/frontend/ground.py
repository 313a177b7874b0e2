"""Ground segmentation of mobile LiDAR scans (the paper's section 4.2).

Per scan, points with the highest planarity and the lowest verticality (eigenvalue features of
their neighbourhoods, ``agloc.features``) near the expected road height seed a RANSAC ground plane
(Open3D ``segment_plane``), refined by least squares. A single plane is wrong where the grade
changes within the scan's reach (a 10 % ramp 30 m ahead is 3 m off a flat plane at 60 m), so the
plane is then refined locally: XY cells are visited outwards from the sensor, each one fitting its
own plane to the points near its already-fitted neighbour's plane, with limits on tilt and on the
change of tilt between cells. A point is ground when it lies within ``distance_m`` of its cell's
plane and its own neighbourhood is not vertical (wall feet stay non-ground).

Frame: the LiDAR frame of the scan, z roughly up (the sensor sits on a vehicle).
"""

from __future__ import annotations

import logging

import numpy as np

from agloc.errors import AglocError

log = logging.getLogger(__name__)

_MIN_POINTS = 30
_MIN_CELL_POINTS = 10
_SUPPORT = 300
_MIN_CELL_SPREAD_M = 0.3
"""A cell's plane is fitted from at least this many points whose second principal spread (m) is at
least this: far cells hold only a ring or two, and points on one ring (a line) do not fix a plane."""


def _fit_plane(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares plane: (unit normal with n_z >= 0, offset d so that n.p + d = 0, spread), where
    spread is the second principal standard deviation of the points, m (0 for points on a line).
    One eigen decomposition gives both: the cell loop needs both for every cell."""
    c = points.mean(axis=0)
    dev = points - c
    evals, vecs = np.linalg.eigh(dev.T @ dev)
    n = vecs[:, 0]
    if n[2] < 0:
        n = -n
    spread = float(np.sqrt(max(float(evals[1]), 0.0) / max(len(points) - 1, 1)))
    return n, float(-n @ c), spread


def _tilt_deg(n: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(abs(n[2]), 0.0, 1.0))))


def _ransac_plane(points: np.ndarray, distance_m: float, rng_seed: int, max_tilt_deg: float,
                  tries: int = 3) -> tuple[np.ndarray, float] | None:
    """The largest near-horizontal plane among ``points`` by Open3D RANSAC (up to ``tries`` planes are
    peeled off when the largest is too steep)."""
    import open3d as o3d

    o3d.utility.random.seed(int(rng_seed))
    remaining = points
    for _ in range(tries):
        if len(remaining) < _MIN_POINTS:
            return None
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(remaining))
        model, inliers = pc.segment_plane(distance_threshold=distance_m, ransac_n=3, num_iterations=200)
        n = np.asarray(model[:3], dtype=np.float64)
        norm = float(np.linalg.norm(n))
        if norm == 0 or len(inliers) < _MIN_POINTS:
            return None
        n, d = n / norm, float(model[3]) / norm
        if n[2] < 0:
            n, d = -n, -d
        if _tilt_deg(n) <= max_tilt_deg:
            inl = remaining[np.asarray(inliers)]
            return _fit_plane(inl)[:2]
        keep = np.ones(len(remaining), bool)
        keep[np.asarray(inliers)] = False
        remaining = remaining[keep]
    return None


def segment_ground(
    points_lidar: np.ndarray,
    *,
    sensor_height_hint: float | None = None,
    rng_seed: int = 0,
    distance_m: float = 0.15,
    cell_m: float = 8.0,
    k: int = 10,
    max_tilt_deg: float = 15.0,
    max_cell_turn_deg: float = 6.0,
) -> np.ndarray:
    """Ground mask of one scan.

    points_lidar: (N, 3) float, metres, LiDAR frame (z up, roughly). sensor_height_hint: the LiDAR's
    height above the road, m, if known (else estimated from the scan). distance_m: point-to-plane
    distance of ground, m. cell_m: side of the local plane cells, m. k: neighbourhood size of the
    eigen features. max_tilt_deg: steepest ground (10 % grade = 5.7 deg, plus the vehicle's own pitch).
    max_cell_turn_deg: largest change of normal between neighbouring cells.
    Returns (N,) bool, True for ground.
    """
    from agloc.features import eigen_features

    pts = np.asarray(points_lidar, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise AglocError(f"segment_ground: points must have shape (N, 3), got {pts.shape}")
    n_pts = pts.shape[0]
    out = np.zeros(n_pts, bool)
    finite = np.all(np.isfinite(pts), axis=1)
    idx_f = np.flatnonzero(finite)
    if len(idx_f) < _MIN_POINTS:
        return out
    p = pts[idx_f]
    r_xy = np.hypot(p[:, 0], p[:, 1])
    # features only where ground can be: below the sensor's horizon tilted up by max_tilt_deg
    low = p[:, 2] < np.tan(np.radians(max_tilt_deg)) * r_xy - 0.3
    if low.sum() < _MIN_POINTS:
        return out
    # every point's features in one Open3D k-NN pass (cheaper than querying the low ones through a
    # cKDTree even when all of them are low, as for a spinning LiDAR's whole sweep)
    feats = eigen_features(p, k=min(k, len(p)))
    ver = np.where(low, np.nan_to_num(feats.verticality, nan=1.0), 1.0)
    pla = np.where(low, np.nan_to_num(feats.planarity, nan=0.0), 0.0)

    # seeds: horizontal and planar, below the sensor, near the expected road height
    flat = (ver < 1.0 - np.cos(np.radians(max_tilt_deg))) & (p[:, 2] < 0.0) & (r_xy < 40.0)
    if flat.sum() < _MIN_POINTS:
        return out
    if sensor_height_hint is None:
        near = flat & (r_xy < 20.0)
        z = p[near if near.sum() >= _MIN_POINTS else flat, 2]
        hist, edges = np.histogram(z, bins=np.arange(z.min(), z.max() + 0.2, 0.2))
        h = -float(0.5 * (edges[np.argmax(hist)] + edges[np.argmax(hist) + 1])) if len(hist) else -float(np.median(z))
    else:
        h = float(sensor_height_hint)
    band = 0.5 + np.tan(np.radians(max_tilt_deg)) * r_xy
    cand = flat & (np.abs(p[:, 2] + h) < band)
    if cand.sum() < _MIN_POINTS:
        return out
    # highest planarity among the candidates: the upper half by planarity
    thr_pla = float(np.quantile(pla[cand], 0.5))
    seeds = cand & (pla >= thr_pla)
    plane = _ransac_plane(p[seeds], distance_m, rng_seed, max_tilt_deg)
    if plane is None:
        log.debug("segment_ground: no near-horizontal plane among %d seeds", int(seeds.sum()))
        return out
    n0, d0 = plane
    not_wall = ver < 0.5
    for _ in range(2):  # refine on every non-vertical point near the plane
        near = not_wall & (np.abs(p @ n0 + d0) < 2 * distance_m) & (r_xy < 25.0)
        if near.sum() < _MIN_POINTS:
            break
        n0, d0, _ = _fit_plane(p[near])

    # local planes, grown outwards from the sensor's cell
    ij = np.floor(p[:, :2] / cell_m).astype(np.int64)
    # one int64 code per cell, ordered as (i, j) lexicographically (1-D sorting is far cheaper than
    # np.unique over rows)
    ij0 = ij.min(axis=0)
    ij -= ij0
    code = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    members = np.argsort(code, kind="stable")  # point indices grouped by cell, in input order per cell
    sorted_code = code[members]
    starts = np.flatnonzero(np.r_[True, sorted_code[1:] != sorted_code[:-1]])
    ends = np.r_[starts[1:], len(members)]
    keys = ij[members[starts]] + ij0
    order = np.argsort(np.hypot(keys[:, 0] + 0.5, keys[:, 1] + 0.5))
    # per fitted cell: its plane and up to _SUPPORT ground points, which help fit the next cell out
    # (far cells hold a single ring, which cannot fix a plane alone)
    planes: dict[tuple[int, int], tuple[np.ndarray, float, np.ndarray]] = {}
    ground_f = np.zeros(len(p), bool)
    search = 0.4 + np.tan(np.radians(max_cell_turn_deg)) * cell_m
    rng = np.random.default_rng(rng_seed)
    for c in order:
        key = (int(keys[c, 0]), int(keys[c, 1]))
        ref: tuple[np.ndarray, float, np.ndarray] | None = None
        best = 3
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                nb = planes.get((key[0] + di, key[1] + dj))
                if nb is not None and abs(di) + abs(dj) < best:
                    ref, best = nb, abs(di) + abs(dj)
        inherited = ref is not None
        if ref is None:
            ref = (n0, d0, np.zeros((0, 3)))
        sel = members[starts[c]:ends[c]]
        q = p[sel]
        cand_c = (np.abs(q @ ref[0] + ref[1]) < (search if inherited else 2 * distance_m)) & not_wall[sel]
        n_c, d_c = ref[0], ref[1]
        fitted = False
        if cand_c.sum() >= _MIN_CELL_POINTS:
            both = np.concatenate([q[cand_c], ref[2]])
            n_f, d_f, spread = _fit_plane(both)
            if spread >= _MIN_CELL_SPREAD_M:
                # a second pass on the points near the fitted plane removes kerbs and car bodies
                tight = np.abs(both @ n_f + d_f) < distance_m
                if tight.sum() >= _MIN_CELL_POINTS:
                    n_t, d_t, spread_t = _fit_plane(both[tight])
                    if spread_t >= _MIN_CELL_SPREAD_M:
                        n_f, d_f = n_t, d_t
                turn = float(np.degrees(np.arccos(np.clip(n_f @ ref[0], -1.0, 1.0))))
                if _tilt_deg(n_f) <= max_tilt_deg and turn <= max_cell_turn_deg:
                    n_c, d_c, fitted = n_f, d_f, True
        is_ground = (np.abs(q @ n_c + d_c) < distance_m) & not_wall[sel]
        ground_f[sel] = is_ground
        if fitted or inherited:
            own = q[is_ground]
            support = own if len(own) >= _MIN_CELL_POINTS else np.concatenate([own, ref[2]])
            if len(support) > _SUPPORT:
                support = support[rng.choice(len(support), _SUPPORT, replace=False)]
            planes[key] = (n_c, d_c, support)
    out[idx_f] = ground_f
    return out
