"""Aerial-ground registration: one MLS submap against the ALS features (paper section 4.3).

Scheme, measured on seeded scenes (tests/test_registration.py, benchmarks/bench_registration.py):

1. *ground first*: the submap's ground points are levelled on the ALS ground below them (a robust
   median of height differences), which removes a vertical error of metres before any ICP;
2. *coarse to fine GICP* with small_gicp over ``voxel_schedule_m`` (2.0 -> 1.0 -> 0.5 m) with a
   shrinking correspondence distance (6 -> 2 -> 1 m), the truncation acting as the first robust
   kernel; at the coarse level a few extra starts around the initial position widen the capture range
   and the start with the most fine inliers wins;
3. *weighted robust refinement*: a few Gauss-Newton steps of point-to-plane against the ALS points at
   the finest level, each residual weighted by the ALS point's own weight (completed façades are
   approximate) and a Cauchy/Huber kernel; a match to an ALS surface that faces away from the scanner
   that saw the point (a deck's top for its underside) is refused. The Hessian of this last step,
   divided by the residual variance, is the 6x6 information matrix.

Degeneracy: the information, with rotations put on a translation scale by a lever arm, is
eigen-decomposed; eigen-directions far weaker than the strongest are weak. Their information is
shrunk (kept, not dropped), no update is made along them, and the tangent axes spanning them are
named in ``weak_directions``. Tangent order is GTSAM's Pose3 ``[rot_x, rot_y, rot_z, t_x, t_y, t_z]``
with a right perturbation ``T_map_anchor * Exp(xi)``, so ``t_x`` is along the anchor's x axis.
"""

from __future__ import annotations

import io
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from agloc.als.features import (
    KIND_FACADE,
    KIND_GROUND,
    KIND_OTHER_FACING,
    KIND_OTHER_MIXED,
    AlsFeatures,
    voxel_keep_one,
)
from agloc.build.records import RegistrationRecord
from agloc.config import RegistrationParams
from agloc.errors import RegistrationError
from agloc.io.atomic import write_bytes_atomic
from agloc.types import JsonObject

log = logging.getLogger(__name__)

TANGENT_NAMES = ("rot_x", "rot_y", "rot_z", "t_x", "t_y", "t_z")


# --------------------------------------------------------------------------------------------
# Target


class _TargetState(TypedDict):
    """What an :class:`AlsTarget` pickles (for a process pool or a Dask worker): its inputs, not its
    KD-trees, which are rebuilt on load. ``params``: ``RegistrationParams.model_dump()``."""

    features: AlsFeatures
    params: JsonObject


@dataclass(frozen=True)
class CellPrep:
    """What a target keeps of one ALS feature cell: the voxel means of each GICP level (``levels``:
    (M_l, 3) float64, map frame, exact averages of the cell's points), and which of the cell's rows the
    finest point-to-plane level keeps (``fine``) and the ground levelling keeps (``ground``), (F,) and
    (G,) int32 indices into the cell's ``rows`` rows.

    A cell cuts no voxel of any level (``store_cell_m`` is a multiple of each, checked by the
    configuration), so a window's target is the concatenation of its cells' pieces: neighbouring
    windows, which share half their cells, compute each shared cell once (``agloc.als.targets``)."""

    levels: tuple[np.ndarray, ...]
    fine: np.ndarray
    ground: np.ndarray
    rows: int

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.levels) + self.fine.nbytes + self.ground.nbytes


def prepare_cell(points: np.ndarray, kind: np.ndarray, params: RegistrationParams) -> CellPrep:
    """The :class:`CellPrep` of one cell's feature rows: points (N, 3) float64 map frame, kind (N,).

    Single-threaded small_gicp voxel means (its parallel downsampling splits a voxel across blocks and
    orders its output by thread timing, so a target prepared twice differed in its points' order)."""
    import small_gicp

    pts = np.ascontiguousarray(points, dtype=np.float64)
    levels = tuple(np.ascontiguousarray(small_gicp.voxelgrid_sampling(pts, v, num_threads=1).points()[:, :3])
                   for v in params.voxel_schedule_m)
    # mixed 'other' neighbourhoods (a deck's face with its parapet) steer the coarse levels only: the
    # point-to-plane refinement would sit a few centimetres behind the face the scanner saw
    one = np.flatnonzero(kind != KIND_OTHER_MIXED)
    fine = one[voxel_keep_one(pts[one], min(params.voxel_schedule_m) / 2)].astype(np.int32)
    g = np.flatnonzero(kind == KIND_GROUND)
    ground = (g[voxel_keep_one(pts[g], 1.0)] if len(g) else g).astype(np.int32)
    return CellPrep(levels, fine, ground, len(pts))


CellMemo = Callable[[bytes, Callable[[], CellPrep]], CellPrep]
"""(cell digest, make) -> the cell's :class:`CellPrep`: a store of pieces kept between targets, keyed by
the content the piece is made of (:func:`cell_digest`), so a cell two sequences' feature stores hold
alike (``als.feature_area: regions``) is prepared once in a process, whichever store it was read from."""


def cell_digest(points: np.ndarray, kind: np.ndarray) -> bytes:
    """What a cell's :class:`CellPrep` is made of besides the parameters: its rows' points (M, 3) and
    kinds (M,), in order (about 40 kB a cell: 0.1 ms)."""
    import hashlib

    h = hashlib.blake2b(digest_size=20)
    h.update(np.ascontiguousarray(points, dtype=np.float64).data.cast("B"))
    h.update(np.ascontiguousarray(kind, dtype=np.uint8).data.cast("B"))
    return h.digest()


def _cell_runs(points: np.ndarray, cell_m: float) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """(order or None, run starts, run keys): the rows grouped by plan cell, each cell one run.

    Rows read from a cell store come grouped (a cell's rows are contiguous, cells in the order of the
    store's parts): then no order is needed. Otherwise (features made in memory) a stable sort by cell."""
    from agloc.als.cells import cell_keys

    keys = cell_keys(points[:, :2], cell_m)
    order = None
    change = np.flatnonzero(keys[1:] != keys[:-1]) + 1
    if len(np.unique(keys[np.r_[0, change]])) != len(change) + 1:  # a cell in two runs: group it
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        change = np.flatnonzero(keys[1:] != keys[:-1]) + 1
    starts = np.r_[0, change].astype(np.int64)
    return order, starts, keys[starts]


class AlsTarget:
    """The ALS side prepared once per region: per level small_gicp clouds, KD-trees, covariances.

    Built from per-cell pieces (:class:`CellPrep`; ``memo`` keeps them between the targets of
    neighbouring windows); covariances and trees span the whole region, so they are made per target
    (small_gicp takes covariances only from its own estimation). Picklable: it pickles as its features
    and parameters and rebuilds on unpickling, so a process pool can receive it (or each worker can
    :func:`load_target` the npz).
    """

    def __init__(self, features: AlsFeatures, params: RegistrationParams, memo: CellMemo | None = None) -> None:
        import small_gicp

        f = features if params.use_facades else features.select(features.kind != KIND_FACADE)
        if len(f) < 100:
            raise RegistrationError(f"ALS target has only {len(f)} points; at least 100 are needed "
                                    "(is the submap outside the ALS coverage?)")
        order, starts, keys = _cell_runs(f.points, params.store_cell_m)
        if order is not None:
            f = f.select(order)
        self.features = f
        self.params = params
        ends = np.r_[starts[1:], len(f)]
        pieces: list[CellPrep] = []
        for key, s, e in zip(keys.tolist(), starts.tolist(), ends.tolist(), strict=True):
            def make(s: int = s, e: int = e) -> CellPrep:
                return prepare_cell(f.points[s:e], f.kind[s:e], params)
            piece = make() if memo is None else memo(cell_digest(f.points[s:e], f.kind[s:e]), make)
            if piece.rows != e - s:  # a digest collision, or a memo that keys on something else
                raise RegistrationError(f"ALS target: the kept piece of cell {key} has {piece.rows} rows, the "
                                        f"features {e - s}")
            pieces.append(piece)
        self.levels: list[tuple[Any, Any]] = []
        for lvl in range(len(params.voxel_schedule_m)):
            pc = small_gicp.PointCloud(np.concatenate([p.levels[lvl] for p in pieces]))
            tree = small_gicp.KdTree(pc, num_threads=params.num_threads)
            small_gicp.estimate_covariances(pc, tree, num_neighbors=10, num_threads=params.num_threads)
            self.levels.append((pc, tree))
        fine = np.concatenate([p.fine.astype(np.int64) + s for p, s in zip(pieces, starts.tolist(), strict=True)])
        self.fine_points = f.points[fine]
        self.fine_normals = f.normals[fine].astype(np.float64)
        self.fine_weight = f.weight[fine].astype(np.float64)
        self.fine_kind = f.kind[fine]
        # a target is prepared per window of submaps: unbalanced trees build 2.4x faster and query as
        # fast (exact nearest neighbours either way; 5.8 M points: 2.6 -> 1.1 s)
        self.fine_tree = cKDTree(self.fine_points, balanced_tree=False, compact_nodes=False)
        gi = np.concatenate([p.ground.astype(np.int64) + s for p, s in zip(pieces, starts.tolist(), strict=True)])
        g = f.points[gi]
        self.ground_z = g[:, 2]
        self.ground_tree = cKDTree(g[:, :2], balanced_tree=False, compact_nodes=False) if len(g) else None

    def __getstate__(self) -> _TargetState:
        return {"features": self.features, "params": self.params.model_dump()}

    def __setstate__(self, state: _TargetState) -> None:
        self.__init__(state["features"], RegistrationParams(**state["params"]))  # type: ignore[misc]


def prepare_target(features: AlsFeatures, params: RegistrationParams, memo: CellMemo | None = None) -> AlsTarget:
    """Build the per-level target of one ALS region (downsampling, covariances, KD-trees); ``memo``
    keeps the cells' pieces for the next target (``agloc.als.targets``)."""
    return AlsTarget(features, params, memo)


def save_target(target: AlsTarget, path: str | Path) -> Path:
    """Write what rebuilds the target (its features and parameters) as npz, atomically."""
    import json

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    f = target.features
    buf = io.BytesIO()
    np.savez(buf, points=f.points, normals=f.normals, kind=f.kind, weight=f.weight, spacing_m=f.spacing_m,
             params=np.array(json.dumps(target.params.model_dump())), format=np.array("agloc-als-target-1"))
    write_bytes_atomic(p, buf.getvalue())
    return p


def load_target(path: str | Path) -> AlsTarget:
    """Rebuild a target saved by :func:`save_target` (trees and covariances are recomputed)."""
    import json

    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            if str(z["format"]) != "agloc-als-target-1":
                raise RegistrationError(f"{p}: not an agloc ALS target file")
            f = AlsFeatures(z["points"], z["normals"], z["kind"], z["weight"], float(z["spacing_m"]))
            params = RegistrationParams(**json.loads(str(z["params"])))
    except FileNotFoundError:
        raise RegistrationError(f"{p}: ALS target file not found") from None
    except (KeyError, ValueError, OSError) as exc:
        raise RegistrationError(f"{p}: unreadable ALS target file ({exc}); save it again") from None
    return AlsTarget(f, params)


# --------------------------------------------------------------------------------------------
# Steps


def _transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def _level_on_ground(T: np.ndarray, ground_anchor: np.ndarray, target: AlsTarget) -> np.ndarray:
    """Shift T vertically so the submap's ground meets the ALS ground (median height difference)."""
    if target.ground_tree is None or len(ground_anchor) < 50:
        return T
    g = _transform(T, ground_anchor)
    d, i = target.ground_tree.query(g[:, :2], k=3, distance_upper_bound=2.0)
    ok = np.all(np.isfinite(d), axis=1)
    if ok.sum() < 50:
        return T
    dz = np.median(target.ground_z[i[ok]], axis=1) - g[ok, 2]
    shift = float(np.median(dz))
    # a submap ground that is not the ALS ground (a bridge deck over a valley, a car park deck) gives
    # scattered differences: then leave the height to GICP
    if float(np.median(np.abs(dz - shift))) > 0.5:
        return T
    T = T.copy()
    T[2, 3] += shift
    return T


def _align_level(T: np.ndarray, src_pc: Any, tgt_pc: Any, tgt_tree: Any, corr: float, target: AlsTarget,
                 probe: np.ndarray, check_dist: float, params: RegistrationParams) -> tuple[int, Any]:
    """One small_gicp GICP level from T; scored by the probe points with an ALS point within check_dist."""
    import small_gicp

    res = small_gicp.align(tgt_pc, src_pc, tgt_tree, init_T_target_source=T, registration_type="GICP",
                           max_correspondence_distance=corr, num_threads=params.num_threads,
                           max_iterations=params.max_iterations)
    return _count_close(target.fine_tree, _transform(res.T_target_source, probe), check_dist), res


def _count_close(tree: cKDTree, pts: np.ndarray, dist: float) -> int:
    d, _ = tree.query(pts, k=1, distance_upper_bound=dist)
    return int(np.count_nonzero(np.isfinite(d)))


def _robust_weight(r: np.ndarray, kernel: str, k: float) -> np.ndarray:
    a = np.abs(r) / k
    if kernel == "huber":
        return np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
    return 1.0 / (1.0 + a * a)


@dataclass
class _Linear:
    H: np.ndarray
    H_info: np.ndarray  # the same system with the information weights (façades at facade_information_weight)
    g: np.ndarray
    residual: np.ndarray  # (M,) point-to-plane residual, m (inf where no correspondence)
    matched: np.ndarray  # (M,) bool
    kind: np.ndarray  # (M,) kind of the matched ALS point (255 if none)
    weight: np.ndarray  # (M,) total weight used


def _view_directions(src: np.ndarray, viewpoints_anchor: np.ndarray | None) -> np.ndarray | None:
    """(M, 3) from each point to the nearest keyframe origin, anchor frame: where the scanner that saw it
    stood (a submap's points are voxel centroids of several scans, so the nearest one stands for them)."""
    if viewpoints_anchor is None:
        return None
    v = np.asarray(viewpoints_anchor, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0:
        return None
    _, i = cKDTree(v).query(src, k=1)
    return v[i] - src


def _back_facing(T: np.ndarray, idx: np.ndarray, matched: np.ndarray, view: np.ndarray, target: AlsTarget,
                 params: RegistrationParams) -> np.ndarray:
    """(M,) bool: matched points whose ALS surface turns its back on the point's scanner.

    The ALS sees surfaces from above; a street scanner below a deck sees its underside, a different
    surface less than the match distance away, whose residual along the deck's tilted edge normals
    pulled a whole drive's registrations 26 mm one way (docs/accuracy.md). A normal's side means
    something for façades (outward), near-vertical 'other' surfaces turned to their seen side
    (``KIND_OTHER_FACING``, agloc.als.features.face_outward) and surfaces not near vertical (ALS normals
    are oriented up); the others are kept.
    """
    j = idx[matched]
    n_map = target.fine_normals[j]
    kind = target.fine_kind[j]
    side_known = ((kind == KIND_FACADE) | (kind == KIND_OTHER_FACING)
                  | (np.abs(n_map[:, 2]) >= params.back_facing_min_normal_z))
    back = np.zeros(len(matched), bool)
    back[matched] = side_known & (np.einsum("ij,ij->i", n_map @ T[:3, :3], view[matched]) < 0.0)
    return back


def _linearize(T: np.ndarray, src: np.ndarray, target: AlsTarget, params: RegistrationParams,
               max_dist: float, view: np.ndarray | None = None) -> _Linear:
    """Point-to-plane residuals and the weighted Gauss-Newton system at T (right perturbation).

    view: (M, 3) from each point towards its scanner, anchor frame (:func:`_view_directions`), or None:
    with it and ``refuse_back_facing``, matches to surfaces facing away from the scanner are refused.
    """
    q = _transform(T, src)
    d, idx = target.fine_tree.query(q, k=1, distance_upper_bound=max_dist, workers=params.num_threads)
    matched = np.isfinite(d)
    if view is not None and params.refuse_back_facing and matched.any():
        matched &= ~_back_facing(T, idx, matched, view, target, params)
    m = len(src)
    residual = np.full(m, np.inf)
    kind = np.full(m, 255, np.uint8)
    weight = np.zeros(m)
    H = np.zeros((6, 6))
    g = np.zeros(6)
    if not matched.any():
        return _Linear(H, H.copy(), g, residual, matched, kind, weight)
    j = idx[matched]
    n = target.fine_normals[j]
    r = np.sum(n * (q[matched] - target.fine_points[j]), axis=1)
    residual[matched] = r
    kind[matched] = target.fine_kind[j]
    robust = _robust_weight(r, params.robust_kernel, params.robust_k_m)
    w = target.fine_weight[j] * robust
    weight[matched] = w
    mloc = n @ T[:3, :3]  # normals in the anchor frame
    p = src[matched]
    J = np.concatenate([np.cross(p, mloc), mloc], axis=1)  # (K, 6): [rot, trans]
    Jw = J * w[:, None]
    H = J.T @ Jw
    g = Jw.T @ r
    # the estimate leans on the real ALS points, but what the façades observe (along a street: the
    # cross walls) still counts for the information and the degeneracy test
    w_info = robust * np.where(target.fine_kind[j] == KIND_FACADE, params.facade_information_weight, 1.0)
    H_info = J.T @ (J * w_info[:, None])
    return _Linear(H, H_info, g, residual, matched, kind, weight)


def _exp_right(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    D[:3, 3] = xi[3:]
    return T @ D


def _degeneracy(H: np.ndarray, params: RegistrationParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Scaled eigen-decomposition: (eigenvalues asc, eigenvectors, weak mask, weak axis names)."""
    D = np.diag([1.0 / params.degeneracy_length_m] * 3 + [1.0] * 3)
    Hs = D @ H @ D
    Hs = 0.5 * (Hs + Hs.T)
    lam, V = np.linalg.eigh(Hs)
    lam_max = max(float(lam[-1]), 1e-300)
    weak = lam < params.degeneracy_ratio * lam_max
    names: list[str] = []
    if weak.any():
        P = V[:, weak] @ V[:, weak].T
        names = [TANGENT_NAMES[i] for i in range(6) if P[i, i] > 0.5]
    return lam, V, weak, names


# --------------------------------------------------------------------------------------------
# Public


def register_submap(
    points_anchor: np.ndarray,
    T_map_anchor_init: np.ndarray,
    target: AlsTarget,
    params: RegistrationParams,
    *,
    ground_mask: np.ndarray | None = None,
    viewpoints_anchor: np.ndarray | None = None,
) -> RegistrationRecord:
    """Register one submap to the ALS target (its record's ``submap`` and ``anchor`` are left -1).

    points_anchor: (M, 3) float64, metres, submap anchor frame. T_map_anchor_init: (4, 4) initial
    pose (from odometry / INS). ground_mask: (M,) bool, the submap's ground points (used to level
    it on the ALS ground first). viewpoints_anchor: (K, 3) the LiDAR origins of the submap's keyframes,
    anchor frame: where given, the refinement refuses matches to ALS surfaces facing away from the
    scanner (``refuse_back_facing``). Never raises for a poor fit: the result says accepted=False and why.
    """
    import small_gicp

    t0 = time.perf_counter()
    src_all = np.asarray(points_anchor, dtype=np.float64)
    T0 = np.asarray(T_map_anchor_init, dtype=np.float64)
    if src_all.ndim != 2 or src_all.shape[1] != 3:
        raise RegistrationError(f"register_submap: points_anchor must have shape (M, 3), got {src_all.shape}")
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise RegistrationError("register_submap: T_map_anchor_init must be a finite (4, 4) matrix")
    if ground_mask is not None and np.asarray(ground_mask).shape != (len(src_all),):
        raise RegistrationError(f"register_submap: ground_mask must have shape ({len(src_all)},)")
    if viewpoints_anchor is not None:
        vp = np.asarray(viewpoints_anchor)
        if vp.ndim != 2 or vp.shape[1] != 3 or not np.all(np.isfinite(vp)):
            raise RegistrationError(f"register_submap: viewpoints_anchor must be finite with shape (K, 3), "
                                    f"got {vp.shape}")
    if len(src_all) < 100:
        return _rejected(T0, t0, f"submap has only {len(src_all)} points (< 100)")

    T = T0.copy()
    if params.ground_first and ground_mask is not None:
        gm = np.asarray(ground_mask, bool)
        g = src_all[gm]
        T = _level_on_ground(T, g[voxel_keep_one(g, 1.0)], target)

    iterations = 0
    gicp_converged = True
    converged = params.refine_iterations == 0
    levels = list(zip(params.voxel_schedule_m, params.max_correspondence_schedule_m, target.levels, strict=True))
    fine_idx = voxel_keep_one(src_all, min(params.voxel_schedule_m))
    if len(fine_idx) > params.refine_max_points:
        fine_idx = fine_idx[:: int(np.ceil(len(fine_idx) / params.refine_max_points))]
    fine_src = src_all[fine_idx]
    check_dist = params.max_correspondence_schedule_m[-1]
    probe = fine_src[:: max(1, len(fine_src) // 3000)]
    view = _view_directions(fine_src, viewpoints_anchor) if params.refuse_back_facing else None
    for li, (voxel, corr, (tgt_pc, tgt_tree)) in enumerate(levels):
        src_pc = small_gicp.voxelgrid_sampling(small_gicp.PointCloud(src_all), voxel)
        small_gicp.estimate_covariances(src_pc, num_neighbors=10, num_threads=params.num_threads)
        best = _align_level(T, src_pc, tgt_pc, tgt_tree, corr, target, probe, check_dist, params)
        iterations += int(best[1].iterations)
        if li == 0 and params.coarse_starts_m > 0 and best[0] < params.coarse_retry_fraction * len(probe):
            # a poor coarse fit: try starts around the initial position, keep the one with most inliers
            for ang in np.deg2rad(np.arange(0, 360, 60)):
                Ts = T.copy()
                Ts[:2, 3] += params.coarse_starts_m * np.array([np.cos(ang), np.sin(ang)])
                cand = _align_level(Ts, src_pc, tgt_pc, tgt_tree, corr, target, probe, check_dist, params)
                iterations += int(cand[1].iterations)
                if cand[0] > best[0]:
                    best = cand
        T = np.asarray(best[1].T_target_source)
        gicp_converged = bool(best[1].converged)

    # weighted robust refinement; no steps along weak directions
    lin = _linearize(T, fine_src, target, params, check_dist, view)
    for _ in range(params.refine_iterations):
        lam, V, weak, _ = _degeneracy(lin.H, params)
        if not lin.matched.any() or lam[-1] <= 0:
            break
        D = np.diag([1.0 / params.degeneracy_length_m] * 3 + [1.0] * 3)
        strong = V[:, ~weak]
        # solve in the scaled space restricted to strong directions
        ys = (strong.T @ (D @ lin.g)) / lam[~weak]
        xi = -(D @ (strong @ ys))
        T = _exp_right(T, xi)
        iterations += 1
        lin = _linearize(T, fine_src, target, params, check_dist, view)
        if np.linalg.norm(xi[3:]) < 1e-3 and np.linalg.norm(xi[:3]) < 1e-4:
            converged = True
            break
    if params.refine_iterations == 0:
        converged = gicp_converged

    m = len(fine_src)
    inl = lin.matched & (np.abs(lin.residual) < params.inlier_distance_m)
    inlier_ratio = float(inl.sum()) / m
    rmse = float(np.sqrt(np.mean(lin.residual[inl] ** 2))) if inl.any() else float("inf")
    if ground_mask is not None:
        src_ground = np.asarray(ground_mask, bool)[fine_idx]
    else:
        src_ground = lin.kind == KIND_GROUND
    structure = ~src_ground
    structure_ratio = float((inl & structure).sum()) / max(int(structure.sum()), 1)
    sigma = max(rmse if np.isfinite(rmse) else params.sigma_floor_m, params.sigma_floor_m)
    info = lin.H_info * (params.information_scale / sigma**2)
    lam, V, weak, weak_names = _degeneracy(info, params)
    if weak.any():
        D = np.diag([1.0 / params.degeneracy_length_m] * 3 + [1.0] * 3)
        Dinv = np.linalg.inv(D)
        lam_s = np.where(weak, np.maximum(lam, 0.0) * params.degenerate_shrink, lam)
        info = Dinv @ (V @ np.diag(lam_s) @ V.T) @ Dinv
    info = 0.5 * (info + info.T)
    correction = float(np.linalg.norm(T[:3, 3] - T0[:3, 3]))

    problems = []
    if not converged:
        problems.append("refinement did not converge")
    if inlier_ratio < params.min_inlier_ratio:
        problems.append(f"inlier ratio {inlier_ratio:.2f} < {params.min_inlier_ratio}")
    if structure.sum() >= 0.1 * m and structure_ratio < params.min_structure_inlier_ratio:
        problems.append(f"non-ground inlier ratio {structure_ratio:.2f} < {params.min_structure_inlier_ratio}")
    if rmse > params.max_rmse_m:
        problems.append(f"rmse {rmse:.3f} m > {params.max_rmse_m}")
    if correction > params.max_correction_m:
        problems.append(f"correction {correction:.1f} m > {params.max_correction_m}")
    accepted = not problems
    reason = "ok" if accepted else "; ".join(problems)
    if accepted and weak_names:
        reason = "ok (degenerate: " + ", ".join(weak_names) + ")"
    return RegistrationRecord(
        submap=-1, anchor=-1, T_map_anchor=T, inlier_ratio=inlier_ratio, rmse_m=rmse, information=info,
        eigenvalues=lam, degenerate=bool(weak.any()), weak_directions=weak_names, accepted=accepted, reason=reason,
        iterations=iterations, time_s=time.perf_counter() - t0, structure_inlier_ratio=structure_ratio,
        correction_m=correction, extras={"gicp_converged": gicp_converged})


def rejected(T_map_anchor_init: np.ndarray, reason: str) -> RegistrationRecord:
    """A registration that did not happen (no ALS around the submap, say): the prior pose, no information."""
    return _rejected(np.asarray(T_map_anchor_init, dtype=np.float64), time.perf_counter(), reason)


def _rejected(T0: np.ndarray, t0: float, reason: str) -> RegistrationRecord:
    return RegistrationRecord(submap=-1, anchor=-1, T_map_anchor=T0.copy(), inlier_ratio=0.0, rmse_m=float("inf"),
                              information=np.zeros((6, 6)), eigenvalues=np.zeros(6), degenerate=True,
                              weak_directions=list(TANGENT_NAMES), accepted=False, reason=reason, iterations=0,
                              time_s=time.perf_counter() - t0, correction_m=0.0)


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) between two (4, 4) poses."""
    E = np.linalg.inv(T_true) @ T_est
    ang = float(np.rad2deg(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())))
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])), ang
