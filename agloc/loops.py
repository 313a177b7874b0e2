"""Loop closures between revisited submaps (paper section 4.3).

Candidates are submap pairs whose footprints overlap (IoU over a threshold) and that were
recorded at least ``min_time_gap_s`` apart. Each candidate is registered globally, without
trusting the odometry prior: ISS keypoints, Open3D FPFH descriptors and feature-matching RANSAC
(``open3d.pipelines.registration``), then refined by small_gicp GICP. The prior is refined as a
second hypothesis; the better fit wins. A loop is accepted on overlap fitness, inlier RMSE and its
distance from the prior; :func:`reject_inconsistent` then keeps the largest set of loops whose
corrections of the prior agree with each other.

Relative poses are ``T_i_j`` (maps points of submap j's anchor frame into submap i's), with
information in GTSAM Pose3 tangent order ``[rot_x, rot_y, rot_z, t_x, t_y, t_z]`` for a right
perturbation ``T_i_j * Exp(xi)``.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from agloc.config import LoopParams
from agloc.errors import RegistrationError

log = logging.getLogger(__name__)


@dataclass
class LoopResult:
    """One loop-closure measurement between submaps i and j.

    T_i_j: (4, 4) float64, submap j anchor frame into submap i anchor frame.
    information: (6, 6) float64, GTSAM Pose3 tangent order, right perturbation.
    fitness: fraction of j's points with an i point within the correspondence distance.
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray
    fitness: float
    rmse: float
    accepted: bool
    reason: str
    method: str = ""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["T_i_j"] = np.asarray(self.T_i_j).tolist()
        d["information"] = np.asarray(self.information).tolist()
        return d


def find_candidates(footprints: list[Any], stamps: list[float], params: LoopParams) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, whose footprints overlap by IoU >= threshold and whose stamps differ enough.

    footprints: shapely Polygons in the map frame (ENU metres), one per submap. stamps: (S,) seconds.
    """
    from shapely.strtree import STRtree

    if len(footprints) != len(stamps):
        raise RegistrationError(f"find_candidates: {len(footprints)} footprints but {len(stamps)} stamps")
    if not footprints:
        return []
    tree = STRtree(footprints)
    out: set[tuple[int, int]] = set()
    for a, fa in enumerate(footprints):
        if fa.is_empty:
            continue
        for b in tree.query(fa):
            b = int(b)
            if b <= a or abs(stamps[b] - stamps[a]) < params.min_time_gap_s:
                continue
            fb = footprints[b]
            union = fa.union(fb).area
            if union > 0 and fa.intersection(fb).area / union >= params.iou_threshold:
                out.add((a, b))
    return sorted(out)


# --------------------------------------------------------------------------------------------


def _o3d_cloud(points: np.ndarray, params: LoopParams) -> Any:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd = pcd.voxel_down_sample(params.voxel_m)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * params.voxel_m, max_nn=30))
    return pcd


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


def _gicp(tgt: np.ndarray, src: np.ndarray, T_init: np.ndarray, params: LoopParams) -> np.ndarray:
    import small_gicp

    T = T_init
    for voxel, corr in ((2 * params.gicp_voxel_m, 4 * params.gicp_max_correspondence_m),
                        (params.gicp_voxel_m, params.gicp_max_correspondence_m)):
        t_pc, t_tree = small_gicp.preprocess_points(tgt, downsampling_resolution=voxel, num_neighbors=10)
        s_pc, _ = small_gicp.preprocess_points(src, downsampling_resolution=voxel, num_neighbors=10)
        res = small_gicp.align(t_pc, s_pc, t_tree, init_T_target_source=T, max_correspondence_distance=corr,
                               max_iterations=30)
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


def register_loop(
    points_i: np.ndarray,
    points_j: np.ndarray,
    T_i_j_init: np.ndarray,
    params: LoopParams,
    *,
    i: int = -1,
    j: int = -1,
    seed: int = 0,
) -> LoopResult:
    """Relative pose of submap j in submap i from their points, with a quality verdict.

    points_i, points_j: (N, 3) float64, metres, in each submap's anchor frame. T_i_j_init: (4, 4)
    prior from the initial trajectory. Never raises for a poor fit: ``accepted`` says it.
    """
    import open3d as o3d

    pi = np.asarray(points_i, dtype=np.float64)
    pj = np.asarray(points_j, dtype=np.float64)
    T0 = np.asarray(T_i_j_init, dtype=np.float64)
    for name, p in (("points_i", pi), ("points_j", pj)):
        if p.ndim != 2 or p.shape[1] != 3:
            raise RegistrationError(f"register_loop: {name} must have shape (N, 3), got {p.shape}")
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise RegistrationError("register_loop: T_i_j_init must be a finite (4, 4) matrix")

    def _reject(reason: str) -> LoopResult:
        return LoopResult(i, j, T0.copy(), np.zeros((6, 6)), 0.0, float("inf"), False, reason)

    if len(pi) < 100 or len(pj) < 100:
        return _reject(f"too few points ({len(pi)}, {len(pj)})")
    ci, cj = _o3d_cloud(pi, params), _o3d_cloud(pj, params)
    hyps: list[tuple[str, np.ndarray]] = [("prior", T0)]
    try:
        o3d.utility.random.seed(seed)
        ki, fi = _keypoints_and_features(ci, params)
        kj, fj = _keypoints_and_features(cj, params)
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
        if gate.sum() >= 3:
            corres = o3d.utility.Vector2iVector(np.c_[a[gate], b[gate]].astype(np.int32))
            ransac = reg.registration_ransac_based_on_correspondence(
                kj, ki, corres, params.ransac_distance_m, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                 reg.CorrespondenceCheckerBasedOnDistance(params.ransac_distance_m)],
                reg.RANSACConvergenceCriteria(params.ransac_iterations, 0.999))
            if len(ransac.correspondence_set) >= 3:
                hyps.append(("fpfh-ransac", np.asarray(ransac.transformation)))
    except RegistrationError as exc:
        log.debug("loop %d-%d: no global hypothesis: %s", i, j, exc)
    ti = np.asarray(ci.points)
    tn = np.asarray(ci.normals)
    tj = np.asarray(cj.points)
    tree = cKDTree(ti)
    best: tuple[float, float, np.ndarray, np.ndarray, str] | None = None
    for name, Th in hyps:
        Tr = _gicp(pi, pj, Th, params)
        fitness, rmse, H = _fit(Tr, tj, tree, tn, ti, params.gicp_max_correspondence_m)
        log.debug("loop %d-%d: %s fitness %.2f rmse %.3f", i, j, name, fitness, rmse)
        if best is None or fitness > best[0] + 0.02 or (abs(fitness - best[0]) <= 0.02 and rmse < best[1]):
            best = (fitness, rmse, Tr, H, name)
    assert best is not None
    fitness, rmse, T, H, method = best
    sigma = max(rmse, 0.03)
    info = 0.5 * (H + H.T) * (0.1 / sigma**2)
    dev_m, dev_deg = _deviation(T0, T)
    problems = []
    if fitness < params.min_fitness:
        problems.append(f"fitness {fitness:.2f} < {params.min_fitness}")
    if rmse > params.max_rmse_m:
        problems.append(f"rmse {rmse:.3f} m > {params.max_rmse_m}")
    if dev_m > params.max_deviation_m or dev_deg > params.max_deviation_deg:
        problems.append(f"{dev_m:.1f} m / {dev_deg:.1f} deg from the prior (max {params.max_deviation_m} m / "
                        f"{params.max_deviation_deg} deg)")
    return LoopResult(i, j, T, info, fitness, rmse, not problems, "; ".join(problems) or "ok", method)


def reject_inconsistent(loops: list[LoopResult], T_map_submaps_init: list[np.ndarray] | np.ndarray,
                        params: LoopParams | None = None) -> list[LoopResult]:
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
