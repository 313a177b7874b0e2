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
   (``calib/``) held fixed. The cloud is the triangulated points (track length >=
   ``min_track_length``, reprojection error <= ``max_reprojection_error_px``) in front of the
   query camera, semi-dense: pycolmap's MVS needs CUDA.
4. *Target*: the ALS patches within ``als_radius_m`` of the initial camera, with **walls**
   (``facade_target``): a nadir ALS samples roofs and ground and few walls, a street-level SfM
   cloud is mostly walls, so every edge cell of the building footprint (class 6 rastered at
   ``icp_voxel_m``) gets a column of points from the ALS ground to the roof. Without them GICP
   pulls façades onto the ground and no ALS fit can tell the scale (issue #31).
5. *Metric scale*: the release ships no IMU (the paper used VINS-Mono), and ``gnss_prior.txt``
   fixes (1 Hz, errors of tens of metres in the street canyon) over a 30 m window gave scales off
   by x0.4-5.8. The scale comes from the ALS instead: ``depth_scale`` projects the target and the
   SfM cloud into coarse image cells from a pose and takes the median ratio of their depths over
   the farther half of the cells (within about x0.7-1.4 from the protocol's initial pose).
   ``scale_source="gnss"`` keeps the GNSS scale (``metric_scale``) as the starts' centre.
6. *Registration* (``register_to_als``): GICP (small_gicp, single-threaded so that a run repeats
   exactly) of the SfM points, placed by the initial pose, from ``scale_steps`` scales over
   ``x1/scale_search .. x scale_search`` of that scale, coarse to fine over ``icp_distances_m``;
   each start then ``refine_steps`` times takes the depth-ratio scale seen from where it arrived
   and registers again (``refine_distances_m``). The start whose cloud agrees best with the target
   (share of the points within ``agreement_distance_m``, over one fixed set of points for every
   start) wins; the correction gives the camera pose, submitted as
   ``T_map_lidar = T_map_cam · T_cam_lidar``.

A window that fails a check keeps its initial pose in the submission (a method always answers)
and is reported failed with its reason, never ``ok``: SfM without the query image
(``sfm_failed``), no scale (``scale_failed``: the cloud and the ALS share too few image cells, or
GNSS fixes that do not move), or ``icp_failed``: fewer than ``min_icp_inlier_ratio`` of the
points agreeing with the target, a correction beyond ``max_correction_m`` /
``max_correction_deg`` (three times the protocol's initial error), or a registered camera outside
``camera_height_m`` above the ALS ground (a ground camera). Nothing of ``poses.txt`` enters a
check. pycolmap is optional (the ``sfm`` extra): the module imports without it;
``is_available()`` tells, and the entry points raise an error naming the package.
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

from agloc.bench.fine_localization import (
    MAX_WINDOW_IMAGES,
    WINDOW_RADIUS_M,
    WINDOW_SPACING_M,
    SplitSequence,
    WindowProtocol,
    default_split,
    protocol_windows,
    score_fine,
    split_sequences,
)
from agloc.bench.fine_localization import select_windows as select_windows
from agloc.bench.fine_localization import travel as travel
from agloc.errors import RegistrationError, ReleaseError
from agloc.io import release_files as rf
from agloc.trajectory import invert_T, make_T, transform_points

log = logging.getLogger(__name__)


SCALE_SOURCE_ALS = ("als_depth: ALS depth over SfM depth per image cell, seen from the pose (the initial pose, then "
                    "each registration's)")
SCALE_SOURCE_GNSS = "gnss_prior: GNSS baselines (gnss_prior.txt) over SfM baselines (no IMU in the release)"
SCALE_SOURCES = ("als_depth", "gnss")


def scale_source(params: BaselineParams) -> str:
    """The metric-scale source the report names for these settings."""
    base = SCALE_SOURCE_ALS if params.scale_source == "als_depth" else SCALE_SOURCE_GNSS
    if params.scale_steps > 1:
        return (f"{base}; registered from x1/{params.scale_search:g}..x{params.scale_search:g} of it "
                f"({params.scale_steps} starts), the start whose cloud agrees best with the ALS kept")
    return base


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

    window_spacing_m: float = WINDOW_SPACING_M
    window_radius_m: float = WINDOW_RADIUS_M
    max_window_images: int = MAX_WINDOW_IMAGES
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
    scale_source: str = "als_depth"
    depth_cell_px: int = 8
    min_depth_cells: int = 30
    walls: bool = True
    icp_voxel_m: float = 0.5
    icp_distances_m: tuple[float, ...] = (8.0, 4.0, 2.0, 1.0)
    refine_distances_m: tuple[float, ...] = (2.0, 1.0)
    refine_steps: int = 2
    icp_iterations: int = 30
    min_icp_inlier_ratio: float = 0.15
    agreement_distance_m: float = 0.5
    scale_search: float = 2.0
    scale_steps: int = 11
    distinct_m: float = 2.0
    distinct_deg: float = 5.0
    camera_height_m: tuple[float, float] = (0.3, 5.0)
    camera_height_tolerance_m: float = 0.3
    min_height_windows: int = 3
    height_starts: int = 3
    max_correction_m: float = 15.0
    max_correction_deg: float = 30.0
    num_threads: int = 2

    def protocol(self) -> WindowProtocol:
        """The benchmark protocol's windows these settings draw (and ``agloc bench fine`` scores)."""
        return WindowProtocol(self.window_spacing_m, self.window_radius_m, self.max_window_images)

    def __post_init__(self) -> None:
        if self.window_spacing_m <= 0 or self.window_radius_m <= 0:
            raise RegistrationError("window_spacing_m and window_radius_m must be positive")
        if self.max_window_images < 3 or self.min_registered < 2:
            raise RegistrationError("a window needs max_window_images >= 3 and min_registered >= 2")
        if self.init_translation_m < 0 or self.init_rotation_deg < 0:
            raise RegistrationError("initial-pose noise levels must be non-negative")
        if self.scale_search < 1.0 or self.scale_steps < 1:
            raise RegistrationError("scale_search must be >= 1 and scale_steps >= 1")
        if self.scale_source not in SCALE_SOURCES:
            raise RegistrationError(f"scale_source must be one of {', '.join(SCALE_SOURCES)}, got {self.scale_source!r}")
        if self.refine_steps < 0 or self.depth_cell_px < 1 or self.min_depth_cells < 1 or self.icp_iterations < 1:
            raise RegistrationError("refine_steps must be >= 0; depth_cell_px, min_depth_cells and icp_iterations >= 1")
        if not 0.0 < self.camera_height_m[0] < self.camera_height_m[1]:
            raise RegistrationError(f"camera_height_m must be (low, high) with 0 < low < high, got {self.camera_height_m}")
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
    scale_initial: float = float("nan")  # the scale the starts spread about (depth ratio at the initial pose)
    ambiguity: float = float("nan")  # best distinct start's agreement over the winner's
    camera_height_m: float = float("nan")  # the estimate's height above the nearest ALS ground point
    camera_height_ref_m: float = float("nan")  # the drive's camera height the starts were held to (NaN: none)
    T_map_lidar_fit: np.ndarray | None = None
    """The registration's pose, also where a check failed (then not submitted); None before registering."""
    fits: list[AlsFit] = field(default_factory=list, repr=False)
    """Every registration start's result, the best agreeing first (``register_to_als``)."""
    points_cam: np.ndarray | None = field(default=None, repr=False)  # the SfM cloud, query camera frame
    members: np.ndarray | None = field(default=None, repr=False)  # the window's image indices
    seconds: float = 0.0
    message: str = ""
    errors: dict[str, float] = field(default_factory=dict)
    """Scores once known: ``rre_deg``, ``rte_m`` of the estimate and ``*_initial`` of the initial pose."""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("points_cam")
        d.pop("members")
        d["fits"] = [{"scale": f.scale, "agreement": f.agreement, "camera_height_m": f.camera_height_m}
                     for f in self.fits]
        d["T_map_lidar_init"] = self.T_map_lidar_init.tolist()
        d["T_map_lidar_est"] = self.T_map_lidar_est.tolist()
        d["T_map_lidar_fit"] = None if self.T_map_lidar_fit is None else self.T_map_lidar_fit.tolist()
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
    scale_source: str = SCALE_SOURCE_ALS
    sequences: list[str] = field(default_factory=list)
    split: str = "all"

    @property
    def success_rate(self) -> float:
        """Share of windows whose registration passed every check (status ``ok``); NaN for none."""
        return float(np.mean([w.status == "ok" for w in self.windows])) if self.windows else float("nan")


# ----------------------------------------------------------------------------------------------
# Benchmark protocol: windows and initial poses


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


# Building footprints as walls: a nadir ALS samples roofs and the ground and few walls, while a
# street-level SfM cloud is mostly walls. Without them GICP pulls the walls onto the ground and
# an ALS fit cannot tell a scale (issue #31: inlier ratios of 7-24 %, every window's scale off).
GROUND_CLASS = 2
BUILDING_CLASS = 6


def facade_target(als_enu: np.ndarray, classes: np.ndarray | None, resolution_m: float = 0.5) -> np.ndarray:
    """The ALS with walls: its points, plus vertical columns of points on the building footprints' edges.

    als_enu: (N, 3) float64, metres, city ENU frame; classes: (N,) ASPRS classes (or None). Building
    points (class 6) are rastered at ``resolution_m``; every edge cell of that footprint (a building
    cell with a non-building neighbour) gets points every ``resolution_m`` from the ground (the
    lowest class-2 point of the nearest cell that has one) up to the highest roof point around
    it. Returns (N + M, 3) float64, ENU. Without building points (an unclassified ALS) the ALS is
    returned as it is.
    """
    from scipy import ndimage

    pts = np.asarray(als_enu, dtype=np.float64).reshape(-1, 3)
    if classes is None or len(pts) == 0:
        return pts
    cls = np.asarray(classes).reshape(-1)
    bld = cls == BUILDING_CLASS
    if not bld.any():
        return pts
    lo = pts[:, :2].min(axis=0)
    ij = np.floor((pts[:, :2] - lo) / resolution_m).astype(np.int64)
    shape = tuple(int(v) for v in ij.max(axis=0) + 1)
    roof = np.full(shape, -np.inf)
    np.maximum.at(roof, (ij[bld, 0], ij[bld, 1]), pts[bld, 2])
    mask = ndimage.binary_closing(np.isfinite(roof), iterations=1)
    edge = mask & ~ndimage.binary_erosion(mask, border_value=1)  # no walls along the crop's border
    roof = ndimage.maximum_filter(roof, size=3)
    gnd = cls == GROUND_CLASS
    if not gnd.any():
        gnd = ~bld
    ground = np.full(shape, np.inf)
    np.minimum.at(ground, (ij[gnd, 0], ij[gnd, 1]), pts[gnd, 2])
    if not np.isfinite(ground).any():
        return pts
    _, (gi, gj) = ndimage.distance_transform_edt(~np.isfinite(ground), return_indices=True)
    ground = ground[gi, gj]
    ei, ej = np.nonzero(edge & np.isfinite(roof))
    z0 = ground[ei, ej] + 0.5 * resolution_m
    n = np.maximum(np.ceil((roof[ei, ej] - z0) / resolution_m).astype(np.int64), 0)
    if n.sum() == 0:
        return pts
    cell = np.repeat(np.arange(len(ei)), n)
    step = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    walls = np.column_stack([lo[0] + (ei[cell] + 0.5) * resolution_m, lo[1] + (ej[cell] + 0.5) * resolution_m,
                             z0[cell] + step * resolution_m])
    return np.vstack([pts, walls])


def _depth_cells(points_cam: np.ndarray, calib: rf.Calibration, cell_px: int) -> np.ndarray:
    """(rows, cols) nearest depth per ``cell_px`` image cell of camera-frame points (inf: none)."""
    K = calib.K
    p = np.asarray(points_cam, dtype=np.float64)
    p = p[p[:, 2] > 0.1]
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    inside = (u >= 0) & (u < calib.width) & (v >= 0) & (v < calib.height)
    shape = (calib.height // cell_px + 1, calib.width // cell_px + 1)
    flat = (v[inside] // cell_px).astype(np.int64) * shape[1] + (u[inside] // cell_px).astype(np.int64)
    z = p[inside, 2]
    depth = np.full(shape[0] * shape[1], np.inf)
    if len(z):
        order = np.lexsort((z, flat))  # by cell, nearest first
        cells = flat[order]
        first = np.r_[True, cells[1:] != cells[:-1]]
        depth[cells[first]] = z[order][first]
    return depth.reshape(shape)


def depth_scale(points_cam: np.ndarray, T_map_cam: np.ndarray, target_enu: np.ndarray, calib: rf.Calibration,
                cell_px: int = 8, min_cells: int = 30) -> float:
    """Metric scale of an up-to-scale camera-frame cloud from the ALS seen from ``T_map_cam``.

    points_cam: (M, 3) SfM cloud in the query camera frame (SfM units); target_enu: (N, 3) the ALS
    (with walls), ENU. Both are projected (pinhole K) into ``cell_px`` cells of the image; in each
    cell both reach, the nearest ALS depth over the nearest cloud depth is one estimate; the
    median of the estimates over the farther half of those cells (by ALS depth) is returned (NaN
    when fewer than ``min_cells`` cells have both). The farther half, because a pose metres off
    moves near walls by a large fraction of their depth and far ones by a small one: on the demo
    release from the protocol's initial poses (seed 1, 12 windows) the estimate lies within
    x0.69-1.37 of the true scale (x0.37-1.28 over all cells); from the true poses x0.96-1.01.
    """
    als_cam = transform_points(invert_T(np.asarray(T_map_cam, dtype=np.float64)), target_enu)
    a = _depth_cells(als_cam, calib, cell_px)
    b = _depth_cells(points_cam, calib, cell_px)
    both = np.isfinite(a) & np.isfinite(b)
    if int(both.sum()) < min_cells:
        return float("nan")
    a, b = a[both], b[both]
    far = a >= np.median(a)  # a position error of metres changes far depths least
    return float(np.median(a[far] / b[far]))


@dataclass
class AlsFit:
    """One start of ``register_to_als``: the pose it ended at, its scale and how well the cloud fits.

    T_map_cam: (4, 4) estimate. scale: metres per SfM unit. agreement: share of the cloud's points
    within ``params.agreement_distance_m`` of a target point after alignment. scale_initial: the
    scale the starts spread about (``depth_scale`` from the initial pose, or the GNSS scale).
    camera_height_m: the camera's height above the nearest ALS ground point (set by
    ``localize_window``; NaN without ground points).
    """

    T_map_cam: np.ndarray
    scale: float
    agreement: float
    scale_initial: float = float("nan")
    camera_height_m: float = float("nan")


def _turn_deg(A: np.ndarray, B: np.ndarray) -> float:
    cos = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


class AlsRegistration:
    """GICP of one window's up-to-scale cloud against its ALS target, at any scale and pose.

    points_cam: (M, 3) float64, SfM units, query camera frame. T_map_cam_init: (4, 4), the
    initial pose (its centre is the local frame's origin, which keeps the numbers small).
    target_enu: (N, 3) float64, metres, city ENU frame (``facade_target``); the points within
    ``params.als_radius_m`` of the initial camera are used. scale0: the scale of reference
    (default ``depth_scale`` from the initial pose); the cloud is cut to the points within
    ``max_point_range_m`` at that scale, one fixed set for every start so that a shrunken cloud is
    not favoured. Raises RegistrationError when a side has fewer than 20 points or no scale can
    be taken.
    """

    def __init__(self, points_cam: np.ndarray, T_map_cam_init: np.ndarray, target_enu: np.ndarray,
                 params: BaselineParams, calib: rf.Calibration, scale0: float | None = None) -> None:
        import small_gicp
        from scipy.spatial import cKDTree

        self.params, self.calib = params, calib
        self.T0 = np.asarray(T_map_cam_init, dtype=np.float64)
        c0 = self.T0[:3, 3]
        self.T_loc_map = make_T(np.eye(3), -c0)
        tgt = np.asarray(target_enu, dtype=np.float64) - c0
        tgt = tgt[np.linalg.norm(tgt[:, :2], axis=1) <= params.als_radius_m]
        base = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        if len(base) < 20 or len(tgt) < 20:
            raise RegistrationError(f"GICP needs points on both sides: {len(base)} image points, {len(tgt)} ALS "
                                    f"points within {params.als_radius_m} m")
        self.target_enu = tgt + c0
        self.base = base
        s0 = self.depth_ratio(self.T0) if scale0 is None else float(scale0)
        if not np.isfinite(s0) or s0 <= 0:
            raise RegistrationError(f"no scale: the ALS seen from the initial pose and the SfM cloud share fewer "
                                    f"than {params.min_depth_cells} image cells of {params.depth_cell_px} px")
        self.scale0 = s0
        self.base = base[np.linalg.norm(base, axis=1) * s0 <= params.max_point_range_m]
        if len(self.base) < 20:
            raise RegistrationError(f"{len(self.base)} image points within {params.max_point_range_m} m at the scale "
                                    f"{s0:.3g}; GICP needs 20")
        # one thread throughout: parallel sums and voxel orders vary from run to run, and a difference
        # of 1e-15 grows into another local optimum
        self._tgt_pc, self._tgt_tree = small_gicp.preprocess_points(tgt, downsampling_resolution=params.icp_voxel_m,
                                                                    num_neighbors=10, num_threads=1)
        self._nn = cKDTree(tgt)

    def depth_ratio(self, T_map_cam: np.ndarray) -> float:
        """``depth_scale`` of the cloud seen from ``T_map_cam`` (NaN when too few cells are shared)."""
        return depth_scale(self.base, T_map_cam, self.target_enu, self.calib, self.params.depth_cell_px,
                           self.params.min_depth_cells)

    def align(self, T_map_cam: np.ndarray, scale: float, distances: tuple[float, ...]) -> np.ndarray | None:
        """GICP of the cloud at ``scale`` placed by ``T_map_cam``, coarse to fine over ``distances``;
        the corrected (4, 4) ``T_map_cam``, or None when the cloud keeps fewer than 20 voxels."""
        import small_gicp

        p = self.params
        src = transform_points(self.T_loc_map @ T_map_cam, scale * self.base)
        src_pc, _ = small_gicp.preprocess_points(src, downsampling_resolution=p.icp_voxel_m, num_neighbors=10,
                                                 num_threads=1)
        if src_pc.size() < 20:
            return None
        T = np.eye(4)
        for d in distances:
            res = small_gicp.align(self._tgt_pc, src_pc, self._tgt_tree, init_T_target_source=T,
                                   registration_type="GICP", max_correspondence_distance=d, num_threads=1,
                                   max_iterations=p.icp_iterations)
            T = np.asarray(res.T_target_source)
        return invert_T(self.T_loc_map) @ T @ self.T_loc_map @ T_map_cam

    def agreement(self, T_map_cam: np.ndarray, scale: float) -> float:
        """Share of the cloud's points within ``agreement_distance_m`` of a target point."""
        d, _ = self._nn.query(transform_points(self.T_loc_map @ T_map_cam, scale * self.base),
                              distance_upper_bound=self.params.agreement_distance_m)
        return float(np.mean(np.isfinite(d)))

    def fit(self, T_map_cam: np.ndarray, scale: float, distances: tuple[float, ...], refine_steps: int,
            lo: float, hi: float) -> AlsFit | None:
        """Align at ``scale``, then ``refine_steps`` times at the depth-ratio scale seen from where
        it arrived (kept within ``[lo, hi]``)."""
        T = self.align(T_map_cam, scale, distances)
        if T is None:
            return None
        for _ in range(refine_steps):
            r = self.depth_ratio(T)
            if not np.isfinite(r):
                break
            scale = float(np.clip(r, lo, hi))
            T_next = self.align(T, scale, self.params.refine_distances_m)
            if T_next is None:
                break
            T = T_next
        return AlsFit(T, scale, self.agreement(T, scale), scale_initial=self.scale0)


def register_to_als(points_cam: np.ndarray, T_map_cam_init: np.ndarray, target_enu: np.ndarray,
                    params: BaselineParams, calib: rf.Calibration, scale0: float | None = None) -> list[AlsFit]:
    """Scale and pose of an up-to-scale camera-frame cloud against the ALS (with walls): GICP from
    several scales, each refined by the depth ratio seen from its own result.

    Arguments as ``AlsRegistration``. Each of ``params.scale_steps`` starts (``scale0`` times
    ``1/scale_search .. scale_search``) runs GICP coarse to fine (``icp_distances_m``) from the
    initial pose, then ``refine_steps`` times takes the depth-ratio scale from where it arrived
    (kept within the starts' range, widened by 1.2) and runs GICP again (``refine_distances_m``).
    Returns every start's result, the best agreeing first. Raises RegistrationError when no scale
    can be taken or no start keeps 20 voxels.
    """
    reg = AlsRegistration(points_cam, T_map_cam_init, target_enu, params, calib, scale0)
    s0 = reg.scale0
    lo, hi = s0 / (1.2 * params.scale_search), s0 * 1.2 * params.scale_search
    factors = (np.geomspace(1.0 / params.scale_search, params.scale_search, params.scale_steps)
               if params.scale_steps > 1 else np.ones(1))
    fits = [f for f in (reg.fit(reg.T0, float(s0 * k), params.icp_distances_m, params.refine_steps, lo, hi)
                        for k in factors) if f is not None]
    if not fits:
        raise RegistrationError("GICP: the image cloud keeps fewer than 20 voxels at every scale")
    fits.sort(key=lambda a: -a.agreement)
    return fits


def refit_at_height(reg: AlsRegistration, fits: list[AlsFit], ground_enu: np.ndarray, camera_height_ref_m: float,
                    params: BaselineParams) -> list[AlsFit]:
    """New starts from a window's fits, each rescaled so the camera stands at the drive's height.

    A fit whose cloud lies on the ALS ground at a wrong scale stands the camera too high or too
    low by that scale's factor, so ``scale * camera_height_ref_m / camera_height_m`` is the scale
    the drive's camera height asks for. The ``height_starts`` best agreeing fits with a plausible
    height (``camera_height_m``) are aligned again at that scale (``refine_distances_m``), twice,
    unless it leaves the starts' range of scales (``register_to_als``); returns the new fits with
    their camera heights (``ground_height``).
    """
    lo_h, hi_h = params.camera_height_m
    lo, hi = reg.scale0 / (1.2 * params.scale_search), reg.scale0 * 1.2 * params.scale_search
    seeds = [f for f in fits if np.isfinite(f.camera_height_m) and lo_h <= f.camera_height_m <= hi_h]
    out: list[AlsFit] = []
    for f in seeds[: params.height_starts]:
        T, scale, h = f.T_map_cam, f.scale, f.camera_height_m
        for _ in range(2):
            scale = scale * camera_height_ref_m / h
            if not lo <= scale <= hi:  # a cloud lying on roofs is not on the ground: its height says nothing
                break
            T_next = reg.align(T, scale, params.refine_distances_m)
            if T_next is None:
                break
            T = T_next
            h = float(T[2, 3] - ground_height(ground_enu, T[:3, 3][None])[0])
            if not lo_h <= h <= hi_h:
                break
        else:
            out.append(AlsFit(T, scale, reg.agreement(T, scale), scale_initial=reg.scale0, camera_height_m=h))
    return out


def localize_window(image_dir: Path, names: list[str], query: str, calib: rf.Calibration,
                    gnss_enu: np.ndarray | None, target_enu: np.ndarray, T_map_lidar_init: np.ndarray,
                    work_dir: Path, params: BaselineParams, key: str = "", ground_enu: np.ndarray | None = None,
                    ) -> WindowResult:
    """Run the method on one window; never reads ground truth.

    names: the window's image file names (in ``image_dir``), holding ``query``.
    gnss_enu: (n, 3) noisy GNSS fixes of ``names``, metres, ENU (used only with
    ``scale_source="gnss"``). target_enu: (N, 3) the ALS with walls (``facade_target``), ENU.
    ground_enu: (G, 3) ALS ground points (class 2) for the camera-height check (None: skipped).
    T_map_lidar_init: (4, 4) initial pose of the query. On failure the result keeps the initial
    pose and ``status`` says which check failed.
    """
    t0 = time.perf_counter()
    T_cam_lidar = calib.T_cam_lidar
    res = WindowResult(key=key or query, query_image=query, images=list(names), status="ok",
                       T_map_lidar_init=np.asarray(T_map_lidar_init, dtype=np.float64),
                       T_map_lidar_est=np.asarray(T_map_lidar_init, dtype=np.float64).copy())

    def failed(status: str, message: str) -> WindowResult:
        res.status, res.message = status, message
        res.seconds = time.perf_counter() - t0
        return res

    try:
        sfm = reconstruct_window(image_dir, names, calib, work_dir, params)
    except RegistrationError as exc:
        return failed("sfm_failed", str(exc))
    res.n_registered = len(sfm.T_cam_sfm)
    if query not in sfm.T_cam_sfm:
        return failed("sfm_failed", f"query image {query} not registered")
    scale0 = None
    if params.scale_source == "gnss":
        reg = [n for n in names if n in sfm.T_cam_sfm]
        centres = np.asarray([invert_T(sfm.T_cam_sfm[n])[:3, 3] for n in reg])
        if gnss_enu is None:
            return failed("scale_failed", "scale_source gnss needs the window's GNSS fixes (gnss_prior.txt)")
        fixes = np.asarray(gnss_enu, dtype=np.float64)[[names.index(n) for n in reg]]
        try:
            scale0, res.scale_rms_m = metric_scale(centres, fixes)
        except RegistrationError as exc:
            return failed("scale_failed", str(exc))
    pts_q = transform_points(sfm.T_cam_sfm[query], sfm.points_sfm)
    pts_q = pts_q[pts_q[:, 2] > 0]
    res.n_points = len(pts_q)
    res.points_cam = pts_q
    T_map_cam_init = res.T_map_lidar_init @ invert_T(T_cam_lidar)
    try:
        res.fits = register_to_als(pts_q, T_map_cam_init, target_enu, params, calib, scale0=scale0)
    except RegistrationError as exc:
        return failed("scale_failed" if str(exc).startswith("no scale") else "icp_failed", str(exc))
    if ground_enu is not None and len(ground_enu):
        for f, z in zip(res.fits, ground_height(ground_enu, np.asarray([f.T_map_cam[:3, 3] for f in res.fits])),
                        strict=True):
            f.camera_height_m = float(f.T_map_cam[2, 3] - z)
    choose_fit(res, T_cam_lidar, params)
    res.seconds = time.perf_counter() - t0
    return res


def ground_height(ground_enu: np.ndarray, xy: np.ndarray, radius_m: float = 2.0) -> np.ndarray:
    """(K,) ALS ground elevation under (K, 2+) positions: the median z of the ground points within
    ``radius_m`` (the nearest one where none is): one missing or stray point moves it little."""
    from scipy.spatial import cKDTree

    g = np.asarray(ground_enu, dtype=np.float64).reshape(-1, 3)
    p = np.asarray(xy, dtype=np.float64).reshape(len(xy), -1)[:, :2]
    tree = cKDTree(g[:, :2])
    _, nearest = tree.query(p)
    out = g[np.atleast_1d(nearest), 2].astype(np.float64)
    for k, idx in enumerate(tree.query_ball_point(p, radius_m)):
        if idx:
            out[k] = float(np.median(g[idx, 2]))
    return out


def choose_fit(res: WindowResult, T_cam_lidar: np.ndarray, params: BaselineParams,
               camera_height_ref_m: float | None = None) -> WindowResult:
    """Pick the window's estimate among its starts (``res.fits``) and run the documented checks.

    The start whose cloud agrees best with the ALS wins; with ``camera_height_ref_m`` (the drive's
    camera height, the median over its windows: a camera on a vehicle keeps its height above the
    road) only the starts that put the camera within ``camera_height_tolerance_m`` of it compete,
    since a start at a wrong scale stands the camera too high or too low. The winner is submitted
    only if it passes every check (agreement, correction, camera height); otherwise the window
    keeps its initial pose and ``status`` / ``message`` say which check failed. Sets ``res`` in
    place and returns it.
    """
    fits = res.fits
    res.T_map_lidar_est = res.T_map_lidar_init.copy()
    res.camera_height_ref_m = float("nan") if camera_height_ref_m is None else float(camera_height_ref_m)
    if not fits:
        return res
    candidates = fits
    if camera_height_ref_m is not None:
        candidates = [f for f in fits if not np.isfinite(f.camera_height_m)
                      or abs(f.camera_height_m - camera_height_ref_m) <= params.camera_height_tolerance_m]
    shown = candidates[0] if candidates else fits[0]
    T_map_cam = shown.T_map_cam
    res.T_map_lidar_fit = T_map_cam @ T_cam_lidar
    res.scale, res.scale_initial, res.icp_inlier_ratio = shown.scale, shown.scale_initial, shown.agreement
    res.camera_height_m = shown.camera_height_m
    runner = next((f.agreement for f in candidates[1:]
                   if np.linalg.norm(f.T_map_cam[:3, 3] - T_map_cam[:3, 3]) > params.distinct_m
                   or _turn_deg(f.T_map_cam, T_map_cam) > params.distinct_deg), 0.0)
    res.ambiguity = runner / shown.agreement if shown.agreement > 0 else float("nan")
    T_map_cam_init = res.T_map_lidar_init @ invert_T(T_cam_lidar)
    moved_m = float(np.linalg.norm(T_map_cam[:3, 3] - T_map_cam_init[:3, 3]))
    turned_deg = _turn_deg(T_map_cam_init, T_map_cam)
    lo_h, hi_h = params.camera_height_m
    res.status, res.message = "icp_failed", ""
    if not candidates:
        res.message = (f"no start puts the camera within {params.camera_height_tolerance_m:g} m of the drive's camera "
                       f"height ({camera_height_ref_m:.2f} m, the median over its windows); the best agreeing one "
                       f"stands {fits[0].camera_height_m:.2f} m above the ALS ground")
    elif res.icp_inlier_ratio < params.min_icp_inlier_ratio:
        res.message = (f"ALS agreement {res.icp_inlier_ratio:.3f} below {params.min_icp_inlier_ratio} (share of the "
                       f"cloud within {params.agreement_distance_m} m of the ALS with walls)")
    elif moved_m > params.max_correction_m or turned_deg > params.max_correction_deg:
        res.message = (f"GICP moved the pose {moved_m:.1f} m / {turned_deg:.1f} deg, beyond "
                       f"{params.max_correction_m} m / {params.max_correction_deg} deg of the initial pose")
    elif np.isfinite(res.camera_height_m) and not lo_h <= res.camera_height_m <= hi_h:
        res.message = (f"the registered camera stands {res.camera_height_m:.1f} m above the ALS ground, outside "
                       f"{lo_h:g}-{hi_h:g} m (a ground camera)")
    else:
        res.status = "ok"
        res.T_map_lidar_est = T_map_cam @ T_cam_lidar
    return res


# ----------------------------------------------------------------------------------------------
# Release driver


def _load_patches(seq_dir: Path, names: list[str], centres: dict[str, np.ndarray], near_enu: np.ndarray,
                  radius_m: float, patch_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """ALS points (N, 3) and their classes (N,) of the window: its images' patches and every patch
    of the sequence whose square (centre from patch_index.txt) comes within ``radius_m`` of
    ``near_enu`` (the initial camera centre), so a cloud reaching across a patch border finds the
    ALS on both sides."""
    want = set(names)
    half = 0.5 * patch_size_m
    for n, c in centres.items():
        gap = np.maximum(np.abs(np.asarray(near_enu[:2]) - c[:2]) - half, 0.0)
        if float(np.hypot(*gap)) <= radius_m:
            want.add(n)
    read = [rf.read_patch(seq_dir / "als_patches" / n) for n in sorted(want)]
    if not read:
        return np.zeros((0, 3)), np.zeros(0, np.uint8)
    return np.vstack([p for p, _ in read]), np.concatenate([c for _, c in read])


def _patch_size(centres: dict[str, np.ndarray]) -> float:
    """Side of the patch grid, from the spacing of the patch centres (100 m when there is one patch)."""
    xy = np.asarray([c[:2] for c in centres.values()])
    if len(xy) < 2:
        return 100.0
    d = np.abs(xy[:, None, :] - xy[None, :, :]).reshape(-1)
    d = d[d > 1e-6]
    return float(d.min()) if len(d) else 100.0


def run_sequence(release_dir: Path, seq: SplitSequence, params: BaselineParams, work_dir: Path,
                 max_windows: int | None = None) -> list[WindowResult]:
    """All protocol windows of one sequence's images in the split (``protocol_windows``), then the
    second pass that holds them to the drive's camera height (``_hold_camera_height``)."""
    root = Path(release_dir)
    seq_dir = root / seq.path
    city, sequence = seq.path.split("/", 1)
    rows = rf.read_patch_index(seq_dir / "patch_index.txt")
    gnss_path = seq_dir / "gnss_prior.txt"
    gnss = None
    if params.scale_source == "gnss":
        if not gnss_path.is_file():
            raise ReleaseError(f"{gnss_path}: missing; scale_source gnss takes the metric scale from the GNSS "
                               "fixes (the release has no IMU); use the default als_depth")
        gnss = rf.read_positions(gnss_path)
        if len(gnss) != len(rows):
            raise ReleaseError(f"{gnss_path}: {len(gnss)} fixes for {len(rows)} images")
    calib = rf.read_calibration(seq_dir / "calib")
    T_cam_lidar = calib.T_cam_lidar
    poses_true = seq.T_map_lidar  # protocol only: the windows' places and the initial poses
    windows = protocol_windows(seq, params.protocol())
    if max_windows is not None:
        windows = windows[:max_windows]
    centres = {r.patch: np.asarray(r.center, dtype=np.float64) for r in rows}
    patch_size = _patch_size(centres)

    def als_of(members: np.ndarray, T_init: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        als, cls = _load_patches(seq_dir, [rows[i].patch for i in members], centres,
                                 (T_init @ invert_T(T_cam_lidar))[:3, 3], params.als_radius_m, patch_size)
        ground = als[cls == GROUND_CLASS]
        return (facade_target(als, cls, params.icp_voxel_m) if params.walls else als), (ground if len(ground) else None)

    out = []
    for w, (q, members) in enumerate(windows):
        names = [rows[i].image for i in members]
        key = rf.item_key(city, sequence, rows[q].image)
        T_init = initial_pose(key, poses_true[q], T_cam_lidar, params)
        target, ground = als_of(members, T_init)
        r = localize_window(seq_dir / "images", names, rows[q].image, calib,
                            None if gnss is None else gnss[members], target, T_init,
                            Path(work_dir) / f"{city}_{sequence}_{w:04d}", params, key=key, ground_enu=ground)
        r.members = members
        log.info("%s: %s, %d/%d registered, %.1f s %s", key, r.status, r.n_registered, len(names), r.seconds,
                 r.message)
        out.append(r)
    _hold_camera_height(out, calib, params, lambda r: als_of(r.members, r.T_map_lidar_init))
    return out


def _hold_camera_height(results: list[WindowResult], calib: rf.Calibration, params: BaselineParams,
                        als_of: Any) -> None:
    """Second pass over one drive's windows: hold every window to the drive's camera height.

    The camera of a drive rides at one height above the road; a window registered at a wrong
    scale stands it too high or too low. The median height of the windows that passed their
    checks (at least ``min_height_windows`` of them) is the drive's. Every window then gets new
    starts rescaled to that height (``refit_at_height``) and picks again among the starts within
    ``camera_height_tolerance_m`` of it (``choose_fit``). Uses the method's own estimates only
    (``als_of(result)``: the window's ALS target and ground points, loaded again).
    """
    heights = [r.camera_height_m for r in results if r.status == "ok" and np.isfinite(r.camera_height_m)]
    if len(heights) < params.min_height_windows:
        return
    ref = float(np.median(heights))
    T_cam_lidar = calib.T_cam_lidar
    for r in results:
        if not r.fits or r.points_cam is None:
            continue
        t0 = time.perf_counter()
        target, ground = als_of(r)
        if ground is not None:
            try:
                reg = AlsRegistration(r.points_cam, r.T_map_lidar_init @ invert_T(T_cam_lidar), target, params, calib,
                                      scale0=r.fits[0].scale_initial)
                r.fits = sorted([*r.fits, *refit_at_height(reg, r.fits, ground, ref, params)],
                                key=lambda f: -f.agreement)
            except RegistrationError as exc:
                log.info("%s: no height-held starts (%s)", r.key, exc)
        choose_fit(r, T_cam_lidar, params, camera_height_ref_m=ref)
        r.seconds += time.perf_counter() - t0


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
                split: str | None = None, work_dir: Path | None = None,
                max_windows: int | None = None) -> BaselineReport:
    """Run the baseline on the protocol windows of a split; write the submission and a JSON report.

    split: a split of the release (``agloc.bench.fine_localization.release_splits``) or ``all``; ``None``
    takes the evaluation split (``test``, ``eval`` in older releases), or every sequence folder of
    a tree without release.json. out_file: the submission (``agloc bench fine`` format), one line
    per protocol window; ``agloc bench fine`` scores it over the protocol's windows. The report
    lands beside it as ``<out_file>.json`` with the parameters, the protocol, the scale source,
    per-window results and the scores of the estimates and of the initial poses.
    """
    _colmap()
    params = params or BaselineParams()
    root = Path(release_dir)
    t0 = time.perf_counter()
    out_file = Path(out_file)
    if split is None:
        split = default_split(root) if (root / "release.json").is_file() else "all"
    seqs = split_sequences(root, split)
    if not seqs:
        raise ReleaseError(f"{root}: no sequence folders (CITY/SEQUENCE/ with patch_index.txt, poses.txt, "
                           f"images/) in the release's {split!r} split")
    results: list[WindowResult] = []
    with tempfile.TemporaryDirectory(prefix="agloc-sfm-") as tmp:
        work = Path(work_dir) if work_dir is not None else Path(tmp)
        for seq in seqs:
            results += run_sequence(root, seq, params, work, max_windows=max_windows)
        text = format_submission(results)
        rf.parse_keyed_poses(text.encode("utf-8"), str(out_file))  # what we write must read back
        rf.write_text_atomic(out_file, text)
        init_file = Path(tmp) / "initial.txt"
        rf.write_text_atomic(init_file, format_submission(results, initial=True))
        # exactly the protocol's windows: scored as such, never as a partial submission (unless cut short)
        kw: dict[str, Any] = {"split": split, "queries": "windows", "protocol": params.protocol(),
                              "allow_partial": max_windows is not None}
        score = score_fine(root, out_file, **kw) if results else None
        score_init = score_fine(root, init_file, **kw) if results else None
        _window_errors(root, results)
    report_path = out_file.with_name(out_file.name + ".json")
    report = BaselineReport(submission=out_file, report=report_path, windows=results, params=params,
                            seconds=time.perf_counter() - t0, score=score, score_init=score_init,
                            scale_source=scale_source(params), sequences=[s.path for s in seqs], split=split)
    doc = {"method": "sfm_icp", "scale_source": report.scale_source, "params": asdict(params),
           "split": split, "protocol": params.protocol().describe(), "sequences": report.sequences,
           "seconds": round(report.seconds, 3), "status_counts": _status_counts(results),
           "success_rate": report.success_rate, "score": _without_images(score),
           "score_initial": _without_images(score_init), "windows": [r.to_dict() for r in results]}
    rf.write_text_atomic(report_path, json.dumps(doc, indent=2, sort_keys=True, default=float) + "\n")
    return report


def _without_images(score: dict[str, Any] | None) -> dict[str, Any] | None:
    """A score without its per-image rows and sweep (the report lists the windows itself)."""
    if score is None:
        return None
    return {k: v for k, v in score.items() if k not in ("per_image", "sweep")}


def _window_errors(release_dir: Path, results: list[WindowResult]) -> None:
    """Per-window RRE (both definitions) and RTE of the estimate and of the initial pose (scoring,
    after the method has run)."""
    from agloc.bench.fine_localization import geodesic_rre, pose_errors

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
        r.errors = {"rre_deg": rre, "rte_m": rte, "rre_deg_initial": rre0, "rte_m_initial": rte0,
                    "rre_geodesic_deg": geodesic_rre(T_gt, r.T_map_lidar_est),
                    "rre_geodesic_deg_initial": geodesic_rre(T_gt, r.T_map_lidar_init)}
        if r.T_map_lidar_fit is not None:  # what a failed check held back, to judge the checks by
            r.errors["rre_deg_fit"], r.errors["rte_m_fit"] = pose_errors(T_gt, r.T_map_lidar_fit)


def _status_counts(results: list[WindowResult]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in results:
        out[r.status] = out.get(r.status, 0) + 1
    return out


def format_table(report: BaselineReport) -> str:
    """The paper's table (RRE/RTE mean ± std per region) with the success rate (windows whose
    registration passed every check), the registration recall and the time per window, and the
    initial poses' row beside each region's."""
    head = (f"{'region':<14} {'rows':<9} {'windows':>7} {'success':>8} {'RRE (deg)':>15} {'RTE (m)':>13} "
            f"{'recall':>7} {'s/window':>8}")
    if report.score is None or report.score_init is None:
        return head + "\n(no windows)\n"
    th = report.score["thresholds"]
    lines = [head]
    for region, sc in report.score["per_region"].items():
        si = report.score_init["per_region"][region]
        wins = [r for r in report.windows if r.key.split("/", 1)[0] == region]
        n_ok = sum(1 for r in wins if r.status == "ok")
        secs = float(np.mean([r.seconds for r in wins])) if wins else float("nan")
        for label, g, rate, t in ((region, sc, f"{100 * n_ok / max(len(wins), 1):7.0f}%", f"{secs:8.1f}"),
                                  ("", si, f"{'':>8}", f"{'':>8}")):
            lines.append(f"{label:<14} {'estimate' if g is sc else 'initial':<9} {g['n']:>7} {rate} "
                         f"{g['rre_deg']['mean']:6.2f} ± {g['rre_deg']['std']:<6.2f} "
                         f"{g['rte_m']['mean']:5.2f} ± {g['rte_m']['std']:<5.2f} {100 * g['recall']:6.1f}% {t}")
    ok = [r for r in report.windows if r.status == "ok" and r.errors]
    if ok:
        rre = np.asarray([r.errors["rre_deg"] for r in ok])
        rte = np.asarray([r.errors["rte_m"] for r in ok])
        lines.append(f"{'(ok only)':<14} {'estimate':<9} {len(ok):>7} {'':>8} {rre.mean():6.2f} ± {rre.std():<6.2f} "
                     f"{rte.mean():5.2f} ± {rte.std():<5.2f}")
    failed = [r for r in report.windows if r.status != "ok"]
    for r in failed:
        lines.append(f"failed: {r.key}: {r.status}: {r.message}")
    lines.append(f"success: windows whose registration passed every check (docs/fine-baseline.md); failed ones "
                 f"keep their initial pose. recall: RTE < {th['rte_m']:g} m and RRE < {th['rre_deg']:g} deg")
    lines.append(f"split {report.split}; {report.params.protocol().describe()}")
    lines.append(f"scale: {report.scale_source}")
    lines.append(f"initial pose: {report.params.init_translation_m} m / {report.params.init_rotation_deg} deg, "
                 f"seed {report.params.seed}; {report.seconds:.1f} s")
    return "\n".join(lines) + "\n"
