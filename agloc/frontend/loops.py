"""Loop closures between revisited submaps (paper section 4.3).

Candidates are submap pairs whose footprints overlap (IoU over a threshold) and that were
recorded at least ``min_time_gap_s`` apart; each submap keeps only its few best-IoU partners, so a
block driven many times costs pairs in proportion to its submaps, not to their square. Each
candidate is first refined from the odometry prior by small_gicp GICP; when that passes every check
and moved the prior by less than the RANSAC inlier distance (an ambiguity the global stage could not
resolve either), it is the answer. Otherwise the pair is registered globally, without trusting the
prior: ISS keypoints, Open3D FPFH descriptors and feature-matching RANSAC
(``open3d.pipelines.registration``), refined by GICP; the better fit of the two hypotheses wins.
A loop is accepted on overlap fitness, inlier RMSE and its distance from the prior;
:func:`reject_inconsistent` then keeps the largest set of loops whose corrections of the prior agree
with each other, within each revisit (:func:`revisit_groups`; the build's loop-consistency step).

Every submap takes part in several pairs, so its downsampled cloud, normals, GICP clouds and
(only when a pair needs them) keypoints and descriptors are computed once per process and cached
by content (:func:`prepare_submap`).

Relative poses are ``T_i_j`` (maps points of submap j's anchor frame into submap i's), with
information in GTSAM Pose3 tangent order ``[rot_x, rot_y, rot_z, t_x, t_y, t_z]`` for a right
perturbation ``T_i_j * Exp(xi)``.
"""

from __future__ import annotations

import copy
import hashlib
import logging
import threading
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from agloc.build.records import LoopRecord
from agloc.cache import BoundedCache
from agloc.config import LoopParams
from agloc.errors import RegistrationError

log = logging.getLogger(__name__)

# Why the defaults of LoopParams.max_pairs_per_submap (2) and prior_trust_deg (2.0):
# On the 1 km city the revisit of a block gave every submap ~5 overlapping partners, the outer ones at
# IoU ~0.4 and fitness ~0.55; keeping 2 (13 of 17 pairs) moved the graph's keyframe ATE from 0.0183 to
# 0.0186 m RMS, while all of them grow with the square of the passes over a block. A prior-refined
# loop skips the global stage only if GICP rotated the prior by less than prior_trust_deg (and moved
# it by less than ransac_distance_m): 2 deg moves a point 25 m away (half a submap) ~0.9 m.

CACHE_SUBMAPS = 12
"""Prepared submaps kept per process (~14 MB each for a 100k-point submap): pairs come sorted by i,
so the j's recur within a few rows. :func:`clear_cache` frees them after the loop stage."""


_FROM_PARAMS: Any = object()


def find_candidates(footprints: list[Any], stamps: list[float], params: LoopParams, *,
                    max_per_submap: int | None = _FROM_PARAMS) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, whose footprints overlap by IoU >= threshold and whose stamps differ enough.

    footprints: shapely Polygons in the map frame (ENU metres), one per submap. stamps: (S,) seconds.
    max_per_submap: a pair is kept only if it is among the ``max_per_submap`` highest-IoU pairs of i
    or of j (ties by index), so every submap with a revisit keeps its best ones and the number of pairs
    stays linear in the number of submaps; None keeps them all (default: ``params.max_pairs_per_submap``).
    """
    from shapely.strtree import STRtree

    if max_per_submap is _FROM_PARAMS:
        max_per_submap = params.max_pairs_per_submap
    if len(footprints) != len(stamps):
        raise RegistrationError(f"find_candidates: {len(footprints)} footprints but {len(stamps)} stamps")
    if max_per_submap is not None and max_per_submap < 1:
        raise RegistrationError(f"find_candidates: max_per_submap must be >= 1 or None, got {max_per_submap}")
    if not footprints:
        return []
    tree = STRtree(footprints)
    iou: dict[tuple[int, int], float] = {}
    for a, fa in enumerate(footprints):
        if fa.is_empty:
            continue
        for b in tree.query(fa):
            b = int(b)
            if b <= a or abs(stamps[b] - stamps[a]) < params.min_time_gap_s:
                continue
            fb = footprints[b]
            union = fa.union(fb).area
            if union > 0 and (v := fa.intersection(fb).area / union) >= params.iou_threshold:
                iou[(a, b)] = v
    if max_per_submap is None:
        return sorted(iou)
    partners: dict[int, list[tuple[float, tuple[int, int]]]] = {}
    for pair, v in iou.items():
        for end in pair:
            partners.setdefault(end, []).append((-v, pair))
    keep: set[tuple[int, int]] = set()
    for lst in partners.values():
        keep.update(pair for _, pair in sorted(lst)[:max_per_submap])
    return sorted(keep)


# --------------------------------------------------------------------------------------------


@dataclass(eq=False)
class PreparedSubmap:
    """What the loop registration needs of one submap, computed once however many pairs it is in.

    cloud: Open3D cloud voxelised at ``voxel_m`` with normals (the fit is measured on it).
    points, normals: (M, 3) float64 views of it, submap anchor frame. tree: cKDTree over ``points``.
    gicp: per GICP level (coarse, fine), small_gicp (PointCloud, KdTree) of the raw points.
    Keypoints and FPFH descriptors are made on first use (:meth:`features`): most pairs never need them.
    """

    cloud: Any
    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree
    gicp: list[tuple[Any, Any]]
    params: LoopParams
    _features: tuple[Any, Any] | RegistrationError | None = field(default=None, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def features(self) -> tuple[Any, Any]:
        """(keypoint cloud, FPFH feature) of the ISS keypoints; raises RegistrationError (cached) if too few."""
        with self._lock:
            if self._features is None:
                try:
                    self._features = _keypoints_and_features(self.cloud, self.params)
                except RegistrationError as exc:
                    self._features = exc
            if isinstance(self._features, RegistrationError):
                raise self._features
            return self._features


def _gicp_levels(params: LoopParams) -> tuple[tuple[float, float], ...]:
    """(voxel, correspondence distance) per GICP level, coarse to fine."""
    return ((2 * params.gicp_voxel_m, 4 * params.gicp_max_correspondence_m),
            (params.gicp_voxel_m, params.gicp_max_correspondence_m))


def _prepare(points: np.ndarray, params: LoopParams) -> PreparedSubmap:
    import open3d as o3d
    import small_gicp

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd = pcd.voxel_down_sample(params.voxel_m)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * params.voxel_m, max_nn=30))
    pts = np.asarray(pcd.points)
    gicp = [small_gicp.preprocess_points(points, downsampling_resolution=voxel, num_neighbors=10,
                                         num_threads=params.num_threads)
            for voxel, _ in _gicp_levels(params)]
    return PreparedSubmap(pcd, pts, np.asarray(pcd.normals), cKDTree(pts), gicp, params)


_PREPARED: BoundedCache[str, PreparedSubmap] = BoundedCache(CACHE_SUBMAPS)


def prepare_submap(points: np.ndarray, params: LoopParams) -> PreparedSubmap:
    """The prepared submap for ``points`` ((N, 3) float64, anchor frame), from a per-process cache.

    Keyed by the points' bytes and the parameters, so a changed submap or setting never reuses a stale
    entry; threads asking for the same submap at once compute it once (a Prefect thread pool maps
    all the loop tasks together).
    """
    p = np.ascontiguousarray(points, dtype=np.float64)
    h = hashlib.blake2b(params.model_dump_json().encode(), digest_size=16)
    h.update(str(p.shape).encode())
    h.update(p.tobytes())
    return _PREPARED.get(h.hexdigest(), lambda: _prepare(p, params))


def clear_cache() -> None:
    """Forget every prepared submap (frees their memory)."""
    _PREPARED.clear()


def _keypoints_and_features(pcd: Any, params: LoopParams) -> tuple[Any, Any]:
    import open3d as o3d

    reg = o3d.pipelines.registration
    kp = o3d.geometry.keypoint.compute_iss_keypoints(pcd, salient_radius=params.iss_salient_radius_m,
                                                     non_max_radius=params.iss_non_max_radius_m)
    pts = np.asarray(pcd.points)
    kpts = np.asarray(kp.points)
    if len(kpts) < 3:
        raise RegistrationError(f"only {len(kpts)} ISS keypoints; the submap has too little structure")
    _, idx = cKDTree(pts).query(kpts)
    # descriptors at the keypoints only, from their neighbourhoods in the whole cloud
    feat = reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=params.fpfh_radius_m,
                                                                               max_nn=100), idx.tolist())
    kp_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[idx]))
    return kp_cloud, feat


def _gicp(tgt: PreparedSubmap, src: PreparedSubmap, T_init: np.ndarray, params: LoopParams) -> np.ndarray:
    import small_gicp

    T = T_init
    for (_, corr), (t_pc, t_tree), (s_pc, _) in zip(_gicp_levels(params), tgt.gicp, src.gicp, strict=True):
        res = small_gicp.align(t_pc, s_pc, t_tree, init_T_target_source=T, max_correspondence_distance=corr,
                               max_iterations=30, num_threads=params.num_threads)
        T = np.asarray(res.T_target_source)
    return T


def _fit(T: np.ndarray, src: np.ndarray, tgt_tree: cKDTree, tgt_normals: np.ndarray, tgt: np.ndarray,
         dist: float) -> tuple[float, float, np.ndarray]:
    """(fitness, point-to-plane rmse, information before scaling) of src under T against tgt."""
    q = src @ T[:3, :3].T + T[:3, 3]
    d, idx = tgt_tree.query(q, k=1, distance_upper_bound=dist)
    ok = np.isfinite(d)
    if not ok.any():
        return 0.0, float("inf"), np.zeros((6, 6))
    n = tgt_normals[idx[ok]]
    r = np.sum(n * (q[ok] - tgt[idx[ok]]), axis=1)
    m = n @ T[:3, :3]
    J = np.concatenate([np.cross(src[ok], m), m], axis=1)
    return float(ok.mean()), float(np.sqrt(np.mean(r**2))), J.T @ J


def _deviation(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(A) @ B
    return float(np.linalg.norm(E[:3, 3])), float(np.rad2deg(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())))


def _problems(fitness: float, rmse: float, dev_m: float, dev_deg: float, params: LoopParams) -> list[str]:
    problems = []
    if fitness < params.min_fitness:
        problems.append(f"fitness {fitness:.2f} < {params.min_fitness}")
    if rmse > params.max_rmse_m:
        problems.append(f"rmse {rmse:.3f} m > {params.max_rmse_m}")
    if dev_m > params.max_deviation_m or dev_deg > params.max_deviation_deg:
        problems.append(f"{dev_m:.1f} m / {dev_deg:.1f} deg from the prior (max {params.max_deviation_m} m / "
                        f"{params.max_deviation_deg} deg)")
    return problems


def _ransac(prep_i: PreparedSubmap, prep_j: PreparedSubmap, T0: np.ndarray, params: LoopParams,
            seed: int) -> np.ndarray | None:
    """The FPFH + RANSAC hypothesis of T_i_j, or None where there is none."""
    import open3d as o3d

    ki, fi = prep_i.features()
    kj, fj = prep_j.features()
    reg = o3d.pipelines.registration
    # FPFH matches (k nearest in descriptor space) gated by the prior: a street looks much the same
    # driven the other way, and ungated RANSAC then finds the 180-degree twin
    Pi, Pj = np.asarray(ki.points), np.asarray(kj.points)
    _, nn = cKDTree(np.asarray(fi.data).T).query(np.asarray(fj.data).T, k=min(params.fpfh_matches, len(Pi)))
    nn = np.asarray(nn).reshape(len(Pj), -1)
    qj = Pj @ T0[:3, :3].T + T0[:3, 3]
    a = np.repeat(np.arange(len(Pj)), nn.shape[1])
    b = nn.ravel()
    gate = np.linalg.norm(qj[a] - Pi[b], axis=1) < params.max_deviation_m
    if gate.sum() < 3:
        return None
    o3d.utility.random.seed(seed)
    corres = o3d.utility.Vector2iVector(np.c_[a[gate], b[gate]].astype(np.int32))
    ransac = reg.registration_ransac_based_on_correspondence(
        kj, ki, corres, params.ransac_distance_m, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(params.ransac_distance_m)],
        reg.RANSACConvergenceCriteria(params.ransac_iterations, 0.999))
    return np.asarray(ransac.transformation) if len(ransac.correspondence_set) >= 3 else None


def register_loop(
    points_i: np.ndarray,
    points_j: np.ndarray,
    T_i_j_init: np.ndarray,
    params: LoopParams,
    *,
    i: int = -1,
    j: int = -1,
    seed: int = 0,
    prior_first: bool = True,
) -> LoopRecord:
    """Relative pose of submap j in submap i from their points, with a quality verdict (its record's
    anchors are left -1).

    points_i, points_j: (N, 3) float64, metres, in each submap's anchor frame. T_i_j_init: (4, 4)
    prior from the initial trajectory. Never raises for a poor fit: ``accepted`` says it.
    prior_first: accept the prior's GICP refinement without the global stage when it passes every
    check and moved the prior by less than ``ransac_distance_m`` / ``prior_trust_deg`` (RANSAC,
    with that inlier distance, could not tell such poses apart); False always runs both hypotheses.
    ``method`` says which hypothesis won: "prior" (global stage run and lost, or skipped: "prior-only")
    or "fpfh-ransac".
    """
    pi = np.asarray(points_i, dtype=np.float64)
    pj = np.asarray(points_j, dtype=np.float64)
    T0 = np.asarray(T_i_j_init, dtype=np.float64)
    for name, p in (("points_i", pi), ("points_j", pj)):
        if p.ndim != 2 or p.shape[1] != 3:
            raise RegistrationError(f"register_loop: {name} must have shape (N, 3), got {p.shape}")
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise RegistrationError("register_loop: T_i_j_init must be a finite (4, 4) matrix")

    if len(pi) < 100 or len(pj) < 100:
        return LoopRecord(i, j, -1, -1, T0.copy(), np.zeros((6, 6)), 0.0, float("inf"), False,
                          f"too few points ({len(pi)}, {len(pj)})")
    prep_i, prep_j = prepare_submap(pi, params), prepare_submap(pj, params)

    def refine(name: str, Th: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray, str]:
        Tr = _gicp(prep_i, prep_j, Th, params)
        fitness, rmse, H = _fit(Tr, prep_j.points, prep_i.tree, prep_i.normals, prep_i.points,
                                params.gicp_max_correspondence_m)
        log.debug("loop %d-%d: %s fitness %.2f rmse %.3f", i, j, name, fitness, rmse)
        return fitness, rmse, Tr, H, name

    best = refine("prior", T0)
    dev = _deviation(T0, best[2])
    trusted = (prior_first and not _problems(best[0], best[1], *dev, params)
               and dev[0] <= params.ransac_distance_m and dev[1] <= params.prior_trust_deg)
    if trusted:
        best = (*best[:4], "prior-only")
    else:
        try:
            T_global = _ransac(prep_i, prep_j, T0, params, seed)
        except RegistrationError as exc:
            log.debug("loop %d-%d: no global hypothesis: %s", i, j, exc)
            T_global = None
        if T_global is not None:
            cand = refine("fpfh-ransac", T_global)
            if cand[0] > best[0] + 0.02 or (abs(cand[0] - best[0]) <= 0.02 and cand[1] < best[1]):
                best = cand
    fitness, rmse, T, H, method = best
    sigma = max(rmse, 0.03)
    info = 0.5 * (H + H.T) * (0.1 / sigma**2)
    problems = _problems(fitness, rmse, *_deviation(T0, T), params)
    return LoopRecord(i, j, -1, -1, T, info, fitness, rmse, not problems, "; ".join(problems) or "ok", method)


def reject_inconsistent(loops: list[LoopRecord], T_map_submaps_init: list[np.ndarray] | np.ndarray,
                        params: LoopParams | None = None) -> list[LoopRecord]:
    """The accepted loops that agree with each other; the others come back marked rejected.

    Each loop corrects the prior relative pose ``inv(T_map_i) T_map_j`` by ``D = inv(prior) T_i_j``;
    expressed in the map frame, the correction's translation of two true loops differs by little
    (the drift between them), while a false loop stands alone. The largest set of loops whose
    corrections agree pairwise within ``consistency_m`` (greedy maximum clique) is kept.
    T_map_submaps_init: (S, 4, 4) initial submap anchor poses in the map frame.
    Returns every input loop (copies), rejected ones with ``accepted=False`` and the reason.
    """
    params = params if params is not None else LoopParams()
    Ts = np.asarray(T_map_submaps_init, dtype=np.float64)
    out = [copy.deepcopy(lp) for lp in loops]
    cand = [k for k, lp in enumerate(out) if lp.accepted]
    if len(cand) < 2:
        return out
    corr = []
    for k in cand:
        lp = out[k]
        if not (0 <= lp.i < len(Ts) and 0 <= lp.j < len(Ts)):
            raise RegistrationError(f"loop ({lp.i}, {lp.j}) names a submap outside 0..{len(Ts) - 1}")
        prior = np.linalg.inv(Ts[lp.i]) @ Ts[lp.j]
        D = np.linalg.inv(prior) @ lp.T_i_j
        corr.append(Ts[lp.j][:3, :3] @ D[:3, 3])  # correction of j's position, map axes
    C = np.asarray(corr)
    A = np.linalg.norm(C[:, None, :] - C[None, :, :], axis=2) <= params.consistency_m
    # greedy maximum clique: start from the loop with most agreeing partners
    order = np.argsort(-A.sum(axis=1), kind="stable")
    clique: list[int] = []
    for a in order:
        if all(A[a, b] for b in clique):
            clique.append(int(a))
    keep = {cand[a] for a in clique}
    if len(keep) == 1 and len(cand) > 2:
        keep = set()  # no two loops agree: none can be trusted
    for k in cand:
        if k not in keep:
            out[k].accepted = False
            out[k].reason = f"inconsistent with the other loops (agrees with {int(A[cand.index(k)].sum()) - 1})"
    return out


def revisit_groups(pairs: list[tuple[int, int]], gap: int) -> list[list[int]]:
    """Indices of ``pairs`` (i, j) grouped by revisit: two loops belong to one revisit when their i
    and their j each lie within ``gap`` submaps (single linkage). Loops of one revisit correct nearly
    the same drift; loops of different revisits may correct very different drifts."""
    parent = list(range(len(pairs)))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, (ia, ja) in enumerate(pairs):
        for b in range(a):
            ib, jb = pairs[b]
            if abs(ia - ib) <= gap and abs(ja - jb) <= gap:
                parent[root(a)] = root(b)
    groups: dict[int, list[int]] = {}
    for a in range(len(pairs)):
        groups.setdefault(root(a), []).append(a)
    return sorted(groups.values())


REVISIT_GAP = 3
"""Submaps two loops' ends may lie apart and still be of one revisit (:func:`revisit_groups`): the loop
check's unit, and the build's unit of loop registration tasks."""


def reject_inconsistent_records(records: list[LoopRecord], T_map_anchor: dict[int, np.ndarray],
                                params: LoopParams | None = None, *, revisit_gap: int | None = REVISIT_GAP,
                                ) -> list[LoopRecord]:
    """:func:`reject_inconsistent` over loop records, for the stage after all pairs.

    records: the loops (submap ids ``i``, ``j``, ``T_i_j``, information, fit, verdict).
    T_map_anchor: submap id -> (4, 4) prior pose of its anchor in the map frame (what each loop
    corrects). Returns new records, those that disagree with the consensus with ``accepted`` False
    and the reason; the inputs are untouched.
    revisit_gap: the check runs within each revisit (:func:`revisit_groups`), not across the whole
    sequence, where the drift each revisit corrects may differ by more than ``consistency_m``;
    None checks all loops together.
    """
    ids = sorted(T_map_anchor)
    pos = {sid: k for k, sid in enumerate(ids)}
    missing = sorted({int(e) for r in records for e in (r.i, r.j)} - pos.keys())
    if missing:
        raise RegistrationError(f"loop records name submaps {missing[:5]} that are not in the submap index")
    Ts = np.asarray([T_map_anchor[sid] for sid in ids], dtype=np.float64).reshape(-1, 4, 4)
    loops = [replace(r, i=pos[r.i], j=pos[r.j]) for r in records]  # i, j: positions among the submaps
    groups = ([list(range(len(loops)))] if revisit_gap is None
              else revisit_groups([(lp.i, lp.j) for lp in loops], revisit_gap))
    checked: list[LoopRecord | None] = [None] * len(loops)
    for g in groups:
        for k, lp in zip(g, reject_inconsistent([loops[k] for k in g], Ts, params), strict=True):
            checked[k] = lp
    out = []
    for r, verdict in zip(records, checked, strict=True):
        assert verdict is not None
        out.append(r.with_verdict(verdict.accepted, verdict.reason))
    return out
