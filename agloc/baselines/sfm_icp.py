"""Fine-localization reference baseline: SfM on a window of images, metric scale, GICP to the ALS.

The paper's fine-localization table (section 6.2) comes from structure from motion on images
sampled every 100 m of trajectory, scaled to metres, then ICP of the image point cloud against the
ALS. This module reproduces that method on a released sequence (layout in docs/release-format.md):

1. *Evaluation windows* (benchmark protocol): one query image per ``window_spacing_m`` of travel,
   and the images within ``window_radius_m`` of travel around it (at most ``max_window_images``,
   evenly spaced). Travel is measured on ``poses.txt``, as the benchmark splits are; the method
   itself never reads ``poses.txt``.
2. *Initial pose* (benchmark protocol): the query camera's true pose moved by exactly
   ``init_translation_m`` in a random direction and turned by exactly ``init_rotation_deg`` about a
   random axis through the camera centre, drawn from ``numpy.random.default_rng([seed, crc32(key)])``
   so every window's draw is reproducible on its own.
3. *SfM* with pycolmap: SIFT features, exhaustive matching (sequential for long windows),
   global mapping (GLOMAP; incremental mapping on request), with the released intrinsics
   (``calib/``) held fixed.
4. *Metric scale*: the release ships no IMU (the paper used VINS-Mono); the scale comes from the
   camera baselines of the noisy GNSS fixes in ``gnss_prior.txt`` (median ratio of long GNSS to
   SfM baselines; the fixes' positions are never used). Optionally (``scale_steps > 1``) the GICP
   runs at that many factors over ``[1/scale_search, scale_search]`` of it and keeps the one whose
   cloud agrees best with the ALS; off by default, since a sparse, façade-heavy cloud against a
   nadir ALS with few wall points often agrees best at a shrunken scale.
5. *Point cloud*: the triangulated SfM points (track length >= ``min_track_length``, reprojection
   error <= ``max_reprojection_error_px``), semi-dense; pycolmap's MVS needs CUDA, so no
   densification runs on a CPU.
6. *GICP* (small_gicp) of that cloud, placed by the initial pose, against the ALS patches within
   ``als_radius_m`` of the initial camera, coarse to fine over ``icp_distances_m``; the correction gives the camera pose estimate,
   submitted as ``T_map_lidar = T_map_cam · T_cam_lidar``.

A window whose SfM or registration fails keeps its initial pose in the submission (a method
always answers) and is flagged in the report: SfM without the query image, no GNSS baseline,
fewer than ``min_icp_inlier_ratio`` of the image points within ``agreement_distance_m`` of the
ALS after GICP (low by default: even at the true pose only about 10 % of a street-level cloud
lies on the nadir ALS, the rest are façade points under roof edges), or a correction beyond
``max_correction_m`` / ``max_correction_deg``. pycolmap is optional (the ``sfm`` extra): the
module imports without it; ``is_available()`` tells, and the entry points raise an error naming
the package.
"""

from __future__ import annotations

import json
import logging
import tempfile
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agloc.errors import RegistrationError, ReleaseError
from agloc.io import release_files as rf
from agloc.trajectory import invert_T, make_T, transform_points

log = logging.getLogger(__name__)


SCALE_SOURCE_GNSS = "gnss_prior: GNSS baselines (gnss_prior.txt) over SfM baselines (no IMU in the release)"


def scale_source(params: BaselineParams) -> str:
    """The metric-scale source the report names for these settings."""
    if params.scale_steps > 1:
        return (f"{SCALE_SOURCE_GNSS}, refined by the ALS fit over x1/{params.scale_search:g}..x{params.scale_search:g} "
                f"({params.scale_steps} steps)")
    return SCALE_SOURCE_GNSS


def is_available() -> bool:
    """True when pycolmap (the optional ``sfm`` extra) imports."""
    try:
        _colmap()
    except RegistrationError:
        return False
    return True


def _colmap() -> Any:
    try:
        import pycolmap
    except ImportError:
        raise RegistrationError("the SfM baseline needs pycolmap: install it with `pip install pycolmap` "
                                "(or the agloc[sfm] extra)") from None
    return pycolmap


@dataclass(frozen=True)
class BaselineParams:
    """Settings of the SfM + GICP baseline; the defaults are the ones documented in docs/fine-baseline.md."""

    window_spacing_m: float = 100.0
    window_radius_m: float = 15.0
    max_window_images: int = 15
    init_translation_m: float = 5.0
    init_rotation_deg: float = 10.0
    seed: int = 0
    max_image_size: int = 1024
    max_num_features: int = 4096
    min_registered: int = 3
    mapper: str = "global"
    colmap_log: bool = False
    min_track_length: int = 3
    max_reprojection_error_px: float = 2.0
    max_point_range_m: float = 80.0
    als_radius_m: float = 80.0
    icp_voxel_m: float = 0.5
    icp_distances_m: tuple[float, ...] = (8.0, 4.0, 2.0, 1.0)
    min_icp_inlier_ratio: float = 0.05
    agreement_distance_m: float = 0.75
    scale_search: float = 1.5
    scale_steps: int = 1
    max_correction_m: float = 15.0
    max_correction_deg: float = 30.0
    num_threads: int = 2

    def __post_init__(self) -> None:
        if self.window_spacing_m <= 0 or self.window_radius_m <= 0:
            raise RegistrationError("window_spacing_m and window_radius_m must be positive")
        if self.max_window_images < 3 or self.min_registered < 2:
            raise RegistrationError("a window needs max_window_images >= 3 and min_registered >= 2")
        if self.init_translation_m < 0 or self.init_rotation_deg < 0:
            raise RegistrationError("initial-pose noise levels must be non-negative")
        if self.scale_search < 1.0 or self.scale_steps < 1:
            raise RegistrationError("scale_search must be >= 1 and scale_steps >= 1")
        if self.mapper not in ("global", "incremental"):
            raise RegistrationError(f"mapper must be 'global' or 'incremental', got {self.mapper!r}")
        if not self.icp_distances_m or min(self.icp_distances_m) <= 0:
            raise RegistrationError("icp_distances_m must be a non-empty list of positive distances")


@dataclass
class SfmWindow:
    """A pycolmap reconstruction of one window.

    T_cam_sfm: image name -> (4, 4) pose of each registered image (maps SfM-frame points into the
    camera frame, arbitrary SfM scale). points_sfm: (M, 3) float64 triangulated points, SfM frame.
    """

    T_cam_sfm: dict[str, np.ndarray]
    points_sfm: np.ndarray
    n_images: int


@dataclass
class WindowResult:
    """Outcome of one evaluation window; poses are ``T_map_lidar`` (4, 4), metres, city ENU frame."""

    key: str
    query_image: str
    images: list[str]
    status: str
    T_map_lidar_init: np.ndarray
    T_map_lidar_est: np.ndarray
    n_registered: int = 0
    n_points: int = 0
    scale: float = float("nan")
    scale_rms_m: float = float("nan")
    icp_inlier_ratio: float = float("nan")  # share of image points within agreement_distance_m of the ALS
    seconds: float = 0.0
    message: str = ""
    errors: dict[str, float] = field(default_factory=dict)
    """Scores once known: ``rre_deg``, ``rte_m`` of the estimate and ``*_initial`` of the initial pose."""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["T_map_lidar_init"] = self.T_map_lidar_init.tolist()
        d["T_map_lidar_est"] = self.T_map_lidar_est.tolist()
        return d


@dataclass
class BaselineReport:
    """What ``run_release`` did: per-window results, the submission path, and the scores."""

    submission: Path
    report: Path
    windows: list[WindowResult]
    params: BaselineParams
    seconds: float
    score: dict[str, Any] | None = None
    score_init: dict[str, Any] | None = None
    scale_source: str = SCALE_SOURCE_GNSS
    sequences: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------------------------
# Benchmark protocol: windows and initial poses


def travel(positions: np.ndarray) -> np.ndarray:
    """(K,) cumulative travelled distance, metres, along (K, 3) positions."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def select_windows(positions: np.ndarray, spacing_m: float, radius_m: float, max_images: int) -> list[tuple[int, np.ndarray]]:
    """Evaluation windows of a sequence: (query index, (n,) increasing image indices holding it).

    positions: (K, 3) metres, the images' positions in travel order. Query images lie at travel
    ``s0 + k * spacing_m`` with ``s0 = min(radius_m, total / 2)`` (so the first window is not cut
    short by the start); each window holds the images within ``radius_m`` of travel of its query,
    thinned evenly to at most ``max_images`` (the query always kept).
    """
    if spacing_m <= 0 or radius_m <= 0 or max_images < 1:
        raise RegistrationError("window spacing, radius and size must be positive")
    s = travel(positions)
    if len(s) == 0:
        return []
    total = float(s[-1])
    out: list[tuple[int, np.ndarray]] = []
    target = min(radius_m, total / 2.0)
    last_q = -1
    while target <= total + 1e-9:
        q = int(np.searchsorted(s, target - 1e-9, side="left"))
        q = min(q, len(s) - 1)
        if q != last_q:
            members = np.nonzero(np.abs(s - s[q]) <= radius_m)[0]
            if len(members) > max_images:
                pick = np.unique(np.linspace(0, len(members) - 1, max_images).round().astype(np.int64))
                members = np.union1d(members[pick], [q])
            out.append((q, members.astype(np.int64)))
            last_q = q
        target += spacing_m
    return out


def perturb_pose(T_map_cam: np.ndarray, translation_m: float, rotation_deg: float,
                 rng: np.random.Generator) -> np.ndarray:
    """The pose moved by ``translation_m`` in a random direction, turned by ``rotation_deg`` about a
    random axis through the camera centre (both magnitudes exact). Returns (4, 4) ``T_map_cam``."""
    from scipy.spatial.transform import Rotation

    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    R_delta = Rotation.from_rotvec(a * np.deg2rad(rotation_deg)).as_matrix()
    T = np.asarray(T_map_cam, dtype=np.float64)
    return make_T(R_delta @ T[:3, :3], T[:3, 3] + translation_m * d)


def initial_pose(key: str, T_map_lidar_true: np.ndarray, T_cam_lidar: np.ndarray, params: BaselineParams) -> np.ndarray:
    """The benchmark's initial pose of image ``key``: its true camera pose perturbed (seeded per key).

    Returns (4, 4) ``T_map_lidar``, metres, city ENU frame.
    """
    rng = np.random.default_rng([params.seed, zlib.crc32(key.encode("utf-8"))])
    T_map_cam = np.asarray(T_map_lidar_true) @ invert_T(T_cam_lidar)
    return perturb_pose(T_map_cam, params.init_translation_m, params.init_rotation_deg, rng) @ T_cam_lidar


# ----------------------------------------------------------------------------------------------
# The method: SfM, scale, GICP


def _camera_model(calib: rf.Calibration) -> tuple[str, list[float]]:
    K = calib.K
    # COLMAP puts the origin at the corner of the top-left pixel; the release at its centre
    base = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5]
    d = np.asarray(calib.distortion, dtype=float)
    if calib.distortion_model == "none" or not np.any(d):
        return "PINHOLE", base
    if calib.distortion_model != "plumb_bob":
        raise RegistrationError(f"calib/intrinsics.txt: distortion model {calib.distortion_model!r} is not "
                                "supported by the SfM baseline (plumb_bob or none)")
    k1, k2, p1, p2, k3 = (float(v) for v in d[:5])
    if k3 == 0.0:
        return "OPENCV", base + [k1, k2, p1, p2]
    return "FULL_OPENCV", base + [k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]


def _matrix(rigid: Any) -> np.ndarray:
    r = rigid() if callable(rigid) else rigid
    T = np.eye(4)
    T[:3, :4] = np.asarray(r.matrix())
    return T


def _map(pc: Any, db: Path, image_dir: Path, out_dir: Path, params: BaselineParams) -> dict[int, Any]:
    if params.mapper == "global":
        g = pc.GlobalPipelineOptions()
        g.num_threads = params.num_threads
        g.random_seed = params.seed
        g.min_model_size = params.min_registered
        ba = g.mapper.bundle_adjustment
        ba.refine_focal_length = False
        ba.refine_principal_point = False
        ba.refine_extra_params = False
        ba.ceres.use_gpu = False
        g.mapper.global_positioning.use_gpu = False
        return dict(pc.global_mapping(db, image_dir, out_dir, options=g))
    opts = pc.IncrementalPipelineOptions()
    opts.num_threads = params.num_threads
    opts.random_seed = params.seed
    opts.min_model_size = params.min_registered
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.mapper.abs_pose_refine_focal_length = False
    opts.mapper.abs_pose_refine_extra_params = False
    return dict(pc.incremental_mapping(db, image_dir, out_dir, options=opts))


def reconstruct_window(image_dir: Path, names: list[str], calib: rf.Calibration, work_dir: Path,
                       params: BaselineParams) -> SfmWindow:
    """SfM (pycolmap) of ``names`` in ``image_dir`` with the released intrinsics held fixed.

    ``params.mapper``: ``global`` (COLMAP's global mapper, GLOMAP: rotation averaging, global
    positioning, bundle adjustment) or ``incremental``. On short street windows with mostly
    forward motion the incremental mapper often settles in a bent model with wrong relative
    rotations (several degrees per image, 1 px reprojection error where the true poses give
    0.25 px); the global mapper does not, so it is the default. Keeps the largest model; raises
    RegistrationError when no model registers ``params.min_registered`` images.
    """
    pc = _colmap()
    level = pc.logging.minloglevel
    pc.logging.minloglevel = 0 if params.colmap_log else 2  # COLMAP logs every step at INFO
    try:
        return _reconstruct(pc, Path(image_dir), names, calib, Path(work_dir), params)
    finally:
        pc.logging.minloglevel = level


def _reconstruct(pc: Any, image_dir: Path, names: list[str], calib: rf.Calibration, work_dir: Path,
                 params: BaselineParams) -> SfmWindow:
    work_dir.mkdir(parents=True, exist_ok=True)
    db = work_dir / "database.db"
    db.unlink(missing_ok=True)
    model, cam_params = _camera_model(calib)
    reader = pc.ImageReaderOptions()
    reader.camera_model = model
    reader.camera_params = ",".join(f"{v:.10g}" for v in cam_params)
    extract = pc.FeatureExtractionOptions()
    extract.max_image_size = params.max_image_size
    extract.num_threads = params.num_threads
    extract.sift.max_num_features = params.max_num_features
    pc.extract_features(db, image_dir, image_names=list(names), camera_mode=pc.CameraMode.SINGLE,
                        reader_options=reader, extraction_options=extract, device=pc.Device.cpu)
    # the released intrinsics are calibrated: flag them so pairs are verified as calibrated
    database = pc.Database.open(db)
    try:
        for camera in database.read_all_cameras():
            camera.has_prior_focal_length = True
            database.update_camera(camera)
    finally:
        database.close()
    match = pc.FeatureMatchingOptions()
    match.num_threads = params.num_threads
    if len(names) <= 20:
        pc.match_exhaustive(db, matching_options=match, device=pc.Device.cpu)
    else:
        pairing = pc.SequentialPairingOptions()
        pairing.overlap = 10
        pc.match_sequential(db, matching_options=match, pairing_options=pairing, device=pc.Device.cpu)
    out_dir = work_dir / "sparse"
    out_dir.mkdir(exist_ok=True)
    models = _map(pc, db, image_dir, out_dir, params)
    if not models:
        raise RegistrationError(f"{image_dir}: SfM registered no model from {len(names)} images")
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    if rec.num_reg_images() < params.min_registered:
        raise RegistrationError(f"{image_dir}: SfM registered {rec.num_reg_images()} of {len(names)} images, "
                                f"fewer than {params.min_registered}")
    poses = {img.name: _matrix(img.cam_from_world) for img in rec.images.values() if img.has_pose}
    pts = [p.xyz for p in rec.points3D.values()
           if p.track.length() >= params.min_track_length and p.error <= params.max_reprojection_error_px]
    points = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    return SfmWindow(T_cam_sfm=poses, points_sfm=points, n_images=len(names))


def metric_scale(centres_sfm: np.ndarray, positions_enu: np.ndarray) -> tuple[float, float]:
    """(scale, rms m) of SfM camera centres against metric positions, from pairwise distances.

    centres_sfm: (n, 3) SfM units; positions_enu: (n, 3) metres (the noisy GNSS fixes). The scale
    is the median ratio ``|g_i - g_j| / |c_i - c_j|`` over the pairs at least half the window's
    largest SfM baseline apart (long baselines dilute the GNSS error; a median shrugs off a
    multipath jump); rms is the residual ``|g_i - g_j| - scale |c_i - c_j|`` over those pairs.
    Raises RegistrationError when the camera centres do not span a baseline.
    """
    src = np.asarray(centres_sfm, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(positions_enu, dtype=np.float64).reshape(-1, 3)
    if len(src) < 2 or len(src) != len(dst):
        raise RegistrationError(f"metric scale needs matching camera centres and positions, got {len(src)} "
                                f"and {len(dst)}")
    i, j = np.triu_indices(len(src), k=1)
    dc = np.linalg.norm(src[i] - src[j], axis=1)
    dg = np.linalg.norm(dst[i] - dst[j], axis=1)
    if dc.max() <= 1e-9:
        raise RegistrationError("the SfM camera centres coincide; no baseline to take the scale from")
    use = dc >= 0.5 * dc.max()
    scale = float(np.median(dg[use] / dc[use]))
    if not np.isfinite(scale) or scale <= 0:
        raise RegistrationError("the GNSS fixes of the window do not move; no metric baseline")
    rms = float(np.sqrt(np.mean((dg[use] - scale * dc[use]) ** 2)))
    return scale, rms


@dataclass
class AlsFit:
    """Result of ``register_to_als``: the pose, the scale factor chosen and how well the cloud fits.

    T_map_cam: (4, 4) estimate. factor: the chosen multiple of the input scale. agreement: fraction
    of the cloud's points within ``params.agreement_distance_m`` of an ALS point after alignment.
    """

    T_map_cam: np.ndarray
    factor: float
    agreement: float


def register_to_als(points_cam: np.ndarray, T_map_cam_init: np.ndarray, als_enu: np.ndarray,
                    params: BaselineParams, factors: np.ndarray | None = None) -> AlsFit:
    """GICP of a camera-frame cloud, placed by the initial pose, against the ALS; scale refined.

    points_cam: (M, 3) float64, metres (up to the scale factor), query camera frame.
    T_map_cam_init: (4, 4). als_enu: (N, 3) float64, metres, city ENU frame. For each scale factor
    in ``factors`` (default ``[1]``) the cloud is scaled about the camera and aligned coarse to fine;
    the factor whose aligned cloud agrees best with the ALS (share of points within
    ``params.agreement_distance_m`` of an ALS point: scale-fair, unlike GICP's inlier count on a
    voxelised cloud) wins.
    """
    import small_gicp
    from scipy.spatial import cKDTree

    c0 = np.asarray(T_map_cam_init)[:3, 3]
    # a local frame at the initial camera centre keeps the rotation well conditioned
    T_loc_map = make_T(np.eye(3), -c0)
    base = np.asarray(points_cam, dtype=np.float64)
    tgt = np.asarray(als_enu, dtype=np.float64) - c0
    tgt = tgt[np.linalg.norm(tgt[:, :2], axis=1) <= params.als_radius_m]
    if len(base) < 20 or len(tgt) < 20:
        raise RegistrationError(f"GICP needs points on both sides: {len(base)} image points, {len(tgt)} ALS points "
                                f"within {params.als_radius_m} m")
    tgt_pc, tgt_tree = small_gicp.preprocess_points(tgt, downsampling_resolution=params.icp_voxel_m,
                                                    num_neighbors=10, num_threads=params.num_threads)
    nn = cKDTree(tgt)
    best: AlsFit | None = None
    for f in (np.asarray([1.0]) if factors is None else np.asarray(factors, dtype=np.float64)):
        src = transform_points(T_loc_map @ T_map_cam_init, f * base)
        src_pc, _ = small_gicp.preprocess_points(src, downsampling_resolution=params.icp_voxel_m,
                                                 num_neighbors=10, num_threads=params.num_threads)
        if src_pc.size() < 20:
            continue
        T = np.eye(4)
        for d in params.icp_distances_m:
            res = small_gicp.align(tgt_pc, src_pc, tgt_tree, init_T_target_source=T, registration_type="GICP",
                                   max_correspondence_distance=d, num_threads=params.num_threads,
                                   max_iterations=50)
            T = np.asarray(res.T_target_source)
        dist, _ = nn.query(transform_points(T, src), distance_upper_bound=params.agreement_distance_m)
        agreement = float(np.mean(np.isfinite(dist)))
        if best is None or agreement > best.agreement:
            best = AlsFit(invert_T(T_loc_map) @ T @ T_loc_map @ T_map_cam_init, float(f), agreement)
    if best is None:
        raise RegistrationError("GICP: the image cloud keeps fewer than 20 voxels at every scale")
    return best


def localize_window(image_dir: Path, names: list[str], query: str, calib: rf.Calibration,
                    gnss_enu: np.ndarray, als_enu: np.ndarray, T_map_lidar_init: np.ndarray,
                    work_dir: Path, params: BaselineParams, key: str = "") -> WindowResult:
    """Run the method on one window; never reads ground truth.

    names: the window's image file names (in ``image_dir``), holding ``query``.
    gnss_enu: (n, 3) noisy GNSS fixes of ``names``, metres, ENU. als_enu: (N, 3) ALS points, ENU.
    T_map_lidar_init: (4, 4) initial pose of the query. On failure the result keeps the initial pose
    and ``status`` says what failed.
    """
    t0 = time.perf_counter()
    T_cam_lidar = calib.T_cam_lidar
    res = WindowResult(key=key or query, query_image=query, images=list(names), status="ok",
                       T_map_lidar_init=np.asarray(T_map_lidar_init, dtype=np.float64),
                       T_map_lidar_est=np.asarray(T_map_lidar_init, dtype=np.float64).copy())
    try:
        sfm = reconstruct_window(image_dir, names, calib, work_dir, params)
    except RegistrationError as exc:
        res.status, res.message = "sfm_failed", str(exc)
        res.seconds = time.perf_counter() - t0
        return res
    res.n_registered = len(sfm.T_cam_sfm)
    if query not in sfm.T_cam_sfm:
        res.status, res.message = "sfm_failed", f"query image {query} not registered"
        res.seconds = time.perf_counter() - t0
        return res
    reg = [n for n in names if n in sfm.T_cam_sfm]
    centres = np.asarray([invert_T(sfm.T_cam_sfm[n])[:3, 3] for n in reg])
    fixes = np.asarray(gnss_enu, dtype=np.float64)[[names.index(n) for n in reg]]
    try:
        res.scale, res.scale_rms_m = metric_scale(centres, fixes)
    except RegistrationError as exc:
        res.status, res.message = "scale_failed", str(exc)
        res.seconds = time.perf_counter() - t0
        return res
    T_q_sfm = sfm.T_cam_sfm[query]
    pts_q = res.scale * transform_points(T_q_sfm, sfm.points_sfm)
    pts_q = pts_q[(pts_q[:, 2] > 0) & (np.linalg.norm(pts_q, axis=1) <= params.max_point_range_m)]
    res.n_points = len(pts_q)
    T_map_cam_init = res.T_map_lidar_init @ invert_T(T_cam_lidar)
    steps = max(1, params.scale_steps)
    factors = np.geomspace(1.0 / params.scale_search, params.scale_search, steps) if steps > 1 else None
    try:
        fit = register_to_als(pts_q, T_map_cam_init, als_enu, params, factors=factors)
        T_map_cam, res.icp_inlier_ratio = fit.T_map_cam, fit.agreement
        res.scale *= fit.factor
    except RegistrationError as exc:
        res.status, res.message = "icp_failed", str(exc)
        res.seconds = time.perf_counter() - t0
        return res
    moved_m = float(np.linalg.norm(T_map_cam[:3, 3] - T_map_cam_init[:3, 3]))
    cos = (np.trace(T_map_cam_init[:3, :3].T @ T_map_cam[:3, :3]) - 1.0) / 2.0
    turned_deg = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    if res.icp_inlier_ratio < params.min_icp_inlier_ratio:
        res.status = "icp_failed"
        res.message = f"GICP inlier ratio {res.icp_inlier_ratio:.2f} below {params.min_icp_inlier_ratio}"
    elif moved_m > params.max_correction_m or turned_deg > params.max_correction_deg:
        res.status = "icp_failed"
        res.message = (f"GICP moved the pose {moved_m:.1f} m / {turned_deg:.1f} deg, beyond "
                       f"{params.max_correction_m} m / {params.max_correction_deg} deg of the initial pose")
    else:
        res.T_map_lidar_est = T_map_cam @ T_cam_lidar
    res.seconds = time.perf_counter() - t0
    return res


# ----------------------------------------------------------------------------------------------
# Release driver


def _sequence_dirs(release_dir: Path) -> list[tuple[str, str, Path]]:
    root = Path(release_dir)
    out = []
    for p in sorted(root.glob("*/*/patch_index.txt")):
        seq_dir = p.parent
        if (seq_dir / "images").is_dir() and (seq_dir / "poses.txt").is_file():
            out.append((seq_dir.parent.name, seq_dir.name, seq_dir))
    if not out:
        raise ReleaseError(f"{root}: no sequence folders (CITY/SEQUENCE/ with patch_index.txt, poses.txt, "
                           "images/) in the release")
    return out


def _load_patches(seq_dir: Path, names: list[str], centres: dict[str, np.ndarray], near_enu: np.ndarray,
                  radius_m: float, patch_size_m: float) -> np.ndarray:
    """ALS points of the window: its images' patches and every patch of the sequence whose square
    (centre from patch_index.txt) comes within ``radius_m`` of ``near_enu`` (the initial camera
    centre), so a cloud reaching across a patch border finds the ALS on both sides."""
    want = set(names)
    half = 0.5 * patch_size_m
    for n, c in centres.items():
        gap = np.maximum(np.abs(np.asarray(near_enu[:2]) - c[:2]) - half, 0.0)
        if float(np.hypot(*gap)) <= radius_m:
            want.add(n)
    pts = [rf.read_patch(seq_dir / "als_patches" / n)[0] for n in sorted(want)]
    return np.vstack(pts) if pts else np.zeros((0, 3))


def _patch_size(centres: dict[str, np.ndarray]) -> float:
    """Side of the patch grid, from the spacing of the patch centres (100 m when there is one patch)."""
    xy = np.asarray([c[:2] for c in centres.values()])
    if len(xy) < 2:
        return 100.0
    d = np.abs(xy[:, None, :] - xy[None, :, :]).reshape(-1)
    d = d[d > 1e-6]
    return float(d.min()) if len(d) else 100.0


def run_sequence(seq_dir: Path, city: str, sequence: str, params: BaselineParams,
                 work_dir: Path, max_windows: int | None = None) -> list[WindowResult]:
    """All evaluation windows of one released sequence folder."""
    seq_dir = Path(seq_dir)
    rows = rf.read_patch_index(seq_dir / "patch_index.txt")
    poses_true = rf.read_poses(seq_dir / "poses.txt")  # protocol only: windows and initial poses
    if len(rows) != len(poses_true):
        raise ReleaseError(f"{seq_dir}: patch_index.txt and poses.txt disagree on the image count")
    gnss_path = seq_dir / "gnss_prior.txt"
    if not gnss_path.is_file():
        raise ReleaseError(f"{gnss_path}: missing; the SfM baseline takes its metric scale from the GNSS "
                           "fixes (the release has no IMU)")
    gnss = rf.read_positions(gnss_path)
    if len(gnss) != len(rows):
        raise ReleaseError(f"{gnss_path}: {len(gnss)} fixes for {len(rows)} images")
    calib = rf.read_calibration(seq_dir / "calib")
    T_cam_lidar = calib.T_cam_lidar
    cam_pos = (poses_true @ invert_T(T_cam_lidar))[:, :3, 3]
    windows = select_windows(cam_pos, params.window_spacing_m, params.window_radius_m, params.max_window_images)
    if max_windows is not None:
        windows = windows[:max_windows]
    centres = {r.patch: np.asarray(r.center, dtype=np.float64) for r in rows}
    patch_size = _patch_size(centres)
    out = []
    for w, (q, members) in enumerate(windows):
        names = [rows[i].image for i in members]
        key = rf.item_key(city, sequence, rows[q].image)
        T_init = initial_pose(key, poses_true[q], T_cam_lidar, params)
        als = _load_patches(seq_dir, [rows[i].patch for i in members], centres,
                            (T_init @ invert_T(T_cam_lidar))[:3, 3], params.als_radius_m, patch_size)
        r = localize_window(seq_dir / "images", names, rows[q].image, calib, gnss[members], als, T_init,
                            Path(work_dir) / f"{city}_{sequence}_{w:04d}", params, key=key)
        log.info("%s: %s, %d/%d registered, %.1f s", key, r.status, r.n_registered, len(names), r.seconds)
        out.append(r)
    return out


def format_submission(results: list[WindowResult], *, initial: bool = False) -> str:
    """The ``agloc bench fine`` submission text: ``key`` + 16 row-major values of ``T_map_lidar`` a line."""
    lines = []
    for r in results:
        T = r.T_map_lidar_init if initial else r.T_map_lidar_est
        vals = []
        for v in np.asarray(T, dtype=np.float64).reshape(16):
            s = f"{v:.9f}"
            vals.append(s[1:] if s.startswith("-") and float(s) == 0.0 else s)
        lines.append(r.key + " " + " ".join(vals) + "\n")
    return "".join(lines)


def run_release(release_dir: Path, out_file: Path, params: BaselineParams | None = None, *,
                work_dir: Path | None = None, max_windows: int | None = None) -> BaselineReport:
    """Run the baseline on every sequence of a release; write the submission and a JSON report.

    out_file: the submission (``agloc bench fine`` format). The report lands beside it as
    ``<out_file>.json`` with the parameters, the scale source, per-window results and the scores
    (estimates and, for comparison, the initial poses) from ``agloc.benchmark.score_fine``.
    """
    from agloc.benchmark import score_fine

    _colmap()
    params = params or BaselineParams()
    t0 = time.perf_counter()
    out_file = Path(out_file)
    results: list[WindowResult] = []
    seqs = _sequence_dirs(release_dir)
    with tempfile.TemporaryDirectory(prefix="agloc-sfm-") as tmp:
        work = Path(work_dir) if work_dir is not None else Path(tmp)
        for city, seq, seq_dir in seqs:
            results += run_sequence(seq_dir, city, seq, params, work, max_windows=max_windows)
        text = format_submission(results)
        rf.parse_keyed_poses(text.encode("utf-8"), str(out_file))  # what we write must read back
        rf.write_text_atomic(out_file, text)
        init_file = Path(tmp) / "initial.txt"
        rf.write_text_atomic(init_file, format_submission(results, initial=True))
        # the baseline localizes one window per 100 m of every sequence: a partial submission by design
        score = score_fine(Path(release_dir), out_file, split="all", allow_partial=True) if results else None
        score_init = score_fine(Path(release_dir), init_file, split="all", allow_partial=True) if results else None
        _window_errors(Path(release_dir), results)
    report_path = out_file.with_name(out_file.name + ".json")
    report = BaselineReport(submission=out_file, report=report_path, windows=results, params=params,
                            seconds=time.perf_counter() - t0, score=score, score_init=score_init,
                            scale_source=scale_source(params), sequences=[f"{c}/{s}" for c, s, _ in seqs])
    doc = {"method": "sfm_icp", "scale_source": report.scale_source, "params": asdict(params),
           "sequences": report.sequences, "seconds": round(report.seconds, 3),
           "status_counts": _status_counts(results), "score": score, "score_initial": score_init,
           "windows": [r.to_dict() for r in results]}
    rf.write_text_atomic(report_path, json.dumps(doc, indent=2, sort_keys=True, default=float) + "\n")
    return report


def _window_errors(release_dir: Path, results: list[WindowResult]) -> None:
    """Per-window RRE/RTE with agloc.benchmark's metric (scoring, after the method has run)."""
    from agloc.benchmark import pose_errors

    truth: dict[str, dict[str, np.ndarray]] = {}
    for r in results:
        seq, stem = r.key.rsplit("/", 1)
        if seq not in truth:
            rows = rf.read_patch_index(release_dir / seq / "patch_index.txt")
            poses = rf.read_poses(release_dir / seq / "poses.txt")
            truth[seq] = {row.image.removesuffix(".jpg"): T for row, T in zip(rows, poses, strict=True)}
        T_gt = truth[seq][stem]
        rre, rte = pose_errors(T_gt, r.T_map_lidar_est)
        rre0, rte0 = pose_errors(T_gt, r.T_map_lidar_init)
        r.errors = {"rre_deg": rre, "rte_m": rte, "rre_deg_initial": rre0, "rte_m_initial": rte0}


def _status_counts(results: list[WindowResult]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in results:
        out[r.status] = out.get(r.status, 0) + 1
    return out


def format_table(report: BaselineReport) -> str:
    """The paper's table (RRE/RTE mean ± std per region), estimates beside the initial poses."""
    lines = ["region       windows  ok   RRE (deg)         RTE (m)           initial RRE / RTE"]
    if report.score is None or report.score_init is None:
        return lines[0] + "\n(no windows)\n"
    for region, s in report.score["per_region"].items():
        si = report.score_init["per_region"][region]
        n_ok = sum(1 for r in report.windows if r.key.split("/", 1)[0] == region and r.status == "ok")
        lines.append(f"{region:<12} {s['n']:>7} {n_ok:>3}   {s['rre_deg']['mean']:6.2f} ± {s['rre_deg']['std']:<6.2f}"
                     f"   {s['rte_m']['mean']:6.2f} ± {s['rte_m']['std']:<6.2f}"
                     f"   {si['rre_deg']['mean']:.2f} / {si['rte_m']['mean']:.2f}")
    ok = [r for r in report.windows if r.status == "ok" and r.errors]
    if ok:
        rre = np.asarray([r.errors["rre_deg"] for r in ok])
        rte = np.asarray([r.errors["rte_m"] for r in ok])
        lines.append(f"{'(ok only)':<12} {len(ok):>7} {len(ok):>3}   {rre.mean():6.2f} ± {rre.std():<6.2f}"
                     f"   {rte.mean():6.2f} ± {rte.std():<6.2f}")
    lines.append(f"scale: {report.scale_source}")
    lines.append(f"initial pose: {report.params.init_translation_m} m / {report.params.init_rotation_deg} deg, "
                 f"seed {report.params.seed}; {report.seconds:.1f} s")
    return "\n".join(lines) + "\n"
