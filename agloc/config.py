"""City configuration: pydantic models with every default in one place, loaded from YAML.

A city file names the CRS of its ALS, the local ENU origin, where the ALS tile index lives, the
ground sequences (ROS bags) with the sensor profile that recorded them, and the processing and
release settings. Relative paths in a city file are relative to the file's own folder, so a city
folder (as ``agloc synth`` writes it) can be moved as a whole.

Frames: a transform ``T_a_b`` is a 4x4 rigid matrix mapping points from frame b into frame a.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from agloc.errors import ConfigError
from agloc.sensors.models import (  # noqa: F401 - the sensor models belong to the city file's vocabulary
    GAP_PERIODS,
    IDENTITY,
    CameraSensor,
    GnssSensor,
    ImuSensor,
    LidarSensor,
    ReferenceTrajectory,
    SensorProfile,
    Transform,
    _Model,
    as_matrix,
)
from agloc.sensors.profiles import IMU_GRADE_PROCESSING, PLATFORM_PROCESSING, PROFILES, imu_grade

# --------------------------------------------------------------------------------------------
# City data sources


class EnuOrigin(_Model):
    """Origin of the city ENU frame (x east, y north, z up)."""
    lat: float = Field(ge=-90, le=90, description="geodetic latitude, degrees")
    lon: float = Field(ge=-180, le=180, description="geodetic longitude, degrees")
    h: float = Field(0.0, ge=-11_000.0, le=9_000.0, description="ellipsoidal height, m (between the deepest "
                     "trench and the highest summit)")


Scheme = Literal["https", "s3", "http", "file"]

MIN_DOWNLOAD_BYTES_PER_S = 32 * 1024
"""Default floor of a download's average rate after its first ``timeout_s`` (60 s), bytes/s: a 4 GiB
tile still gets 36 h, a server trickling a byte every few seconds is dropped within minutes."""


UNKNOWN_LICENSE = "unknown"


class DataLicense(_Model):
    """The licence of one data source: what a reader needs to reuse the data lawfully (which terms,
    where they are published, whom to credit). Carried into release.json (``provenance``), the
    release's README and its STAC catalog. A plain string in a city file is the ``id``."""
    id: str = Field(UNKNOWN_LICENSE, description="SPDX licence id (CC-BY-4.0, CC-BY-NC-SA-4.0, ODbL-1.0, ...); "
                    "'other' for terms without an SPDX id (give url); 'unknown' where the source states none "
                    "(never guessed)")
    name: str | None = Field(None, description="the licence or terms in words")
    url: str | None = Field(None, description="where the licence or terms are published (STAC's license link)")
    attribution: str | None = Field(None, description="the credit line or citation the source asks for")

    @model_validator(mode="before")
    @classmethod
    def _from_id(cls, v: Any) -> Any:
        return {"id": v} if isinstance(v, str) else v


class AlsSource(_Model):
    """The ALS tile index, how tiles may be fetched, and how to read their classes."""
    tile_index: str = Field(description="tile index (GeoJSON or CSV): a path, http(s):// or s3:// URL")
    index_crs: str | None = Field(None, description="CRS of the index footprints; default: the city CRS")
    tile_crs: str | None = Field(None, description="CRS for tiles whose files carry none; default: the city CRS")
    buffer_m: float = Field(100.0, ge=0, description="trajectory buffer for tile selection, m")
    feature_area: Literal["corridor", "regions"] = Field(
        "corridor", description="the ALS a sequence takes: corridor (the points within buffer_m of its trajectory, "
        "from the tiles that meet that buffer) or regions (every region of the city's fixed grid of processing."
        "registration.region_size_m that the buffer meets, whole with its region_margin_m, and every tile those "
        "windows touch). A region's features are cached by the content of its window (agloc.als.region_cache), so "
        "with regions a second sequence, rebuild or release over the same regions computes none of them again; "
        "with corridor only a rebuild of the same drive finds them, another drive's corridor edge crosses the "
        "windows elsewhere. regions costs the first drive the whole regions (the 1 km synthetic city: 1.73x the "
        "corridor's points; docs/scaling.md): worth it where drives overlap, as in a city of several sequences")
    allowed_schemes: list[Scheme] = Field(
        default_factory=lambda: list[Scheme](["https", "s3", "file"]),
        description="URL schemes tiles may be fetched with (http only where the city says so)")
    concurrency: int = Field(4, ge=1, le=64, description="concurrent tile downloads")
    max_tile_bytes: int = Field(4 * 1024**3, gt=0, description="largest tile accepted, bytes")
    retries: int = Field(4, ge=0, description="download retries per tile")
    min_download_bytes_per_s: float = Field(
        MIN_DOWNLOAD_BYTES_PER_S, gt=0, description="slowest average rate a download may keep after its first "
        "minute, bytes/s: a tile of S bytes has 60 s + S / this in all, a stalling server is dropped")
    local_tile_roots: list[str] = Field(
        default_factory=list, description="folders besides the tile index's own that local tiles (relative paths, "
        "file://) may resolve into, symlinks included; relative to the city file")
    s3_endpoint_url: str | None = Field(None, description="S3-compatible endpoint (MinIO), if not AWS")
    s3_region: str | None = Field(None, description="S3 region")

    @field_validator("s3_endpoint_url")
    @classmethod
    def _endpoint_without_credentials(cls, v: str | None) -> str | None:
        from agloc.errors import SecurityError
        from agloc.redact import refuse_url_credentials

        try:  # a city file travels into release.json and run parameters: no secret may ride in it
            return refuse_url_credentials(v, "als.s3_endpoint_url")
        except SecurityError as exc:
            raise ValueError(str(exc)) from None

    point_spacing_m: float = Field(0.25, gt=0, description="nominal ALS point spacing, m")
    ground_classes: list[int] = Field(default_factory=lambda: [2], description="LAS classes taken as ground")
    building_classes: list[int] = Field(default_factory=lambda: [6], description="LAS classes taken as building: "
                                        "where a tile has them they give the roofs and façade outlines")
    source: str | None = Field(None, description="who publishes the ALS survey (agency, programme, landing page); "
                               "recorded with each tile in release.json and STAC")
    license: DataLicense = Field(default_factory=DataLicense, description="licence of the ALS tiles (id, name, url, "
                                 "attribution; a plain string is the id); recorded in release.json, the README and STAC")


class SequenceConfig(_Model):
    """One ground sequence: its bag and benchmark split."""
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", description="sequence name, used as a folder name")
    bag: str = Field(description="ROS1/ROS2 bag: a path (relative to the city file) or a folder for ROS2")
    span_file: str | None = Field(None, description="SPAN-CPT reference trajectory text file, if shipped")
    split: Literal["train", "val", "test"] = Field(
        "train", description="benchmark split of the sequence's images outside every held-out region "
        "(processing.splits.regions); 'eval', the name of earlier releases, is read as 'test'")
    source: str | None = Field(None, description="where the bag comes from (dataset name, landing page); recorded "
                               "with the bag in release.json and STAC")
    license: DataLicense = Field(default_factory=DataLicense, description="licence of the bag's data (id, name, url, "
                                 "attribution; a plain string is the id); recorded in release.json, the README and STAC")

    @field_validator("split", mode="before")
    @classmethod
    def _eval_is_test(cls, v: Any) -> Any:
        return "test" if v == "eval" else v


# --------------------------------------------------------------------------------------------
# Processing


class OdometryParams(_Model):
    """Scan-to-map LiDAR odometry and keyframing."""
    voxel_size_m: float = Field(0.5, gt=0, description="scan downsampling for scan-to-map GICP, m")
    max_correspondence_m: float = Field(1.5, gt=0, description="GICP correspondence distance, m")
    keyframe_distance_m: float = Field(1.0, gt=0, description="distance between graph keyframes, m")
    keyframe_max_interval_s: float = Field(1.0, gt=0, description="a keyframe at least this often, also when "
                                           "standing still, s")
    deskew: bool = Field(True, description="undistort scans with per-point time and the IMU")
    gyro_fit_window_s: float = Field(0.0, ge=0, description="deskewing rotation from a quadratic fitted to the "
                                     "gyro over this window around each sweep (0: the raw samples), s: it averages "
                                     "a MEMS gyro's noise away but also the body's vibration, leaving every sweep "
                                     "bent; 0 (a MEMS gyro's rates are denoised instead: gyro_denoise)")
    gyro_denoise: bool = Field(False, description="deskew with the gyro's white noise taken out where the motion "
                               "is weaker than it (a Wiener gain from the record's own spectrum and sensors.imu."
                               "gyro_noise_density, agloc.sensors.gyro_denoise); the raw or fitted rates otherwise. "
                               "On for a MEMS gyro (agloc.sensors.profiles.IMU_GRADE_PROCESSING) unless set here")
    map_voxel_m: float = Field(1.0, gt=0, description="voxel of the local Gaussian voxel map (VGICP), m")
    num_neighbors: int = Field(10, ge=5, description="neighbours for the per-point GICP covariances")
    max_iterations: int = Field(20, ge=1, description="GICP iterations per scan")
    lru_horizon: int = Field(100, ge=1, description="voxels unseen for this many scans leave the local map")
    lru_clear_cycle: int = Field(10, ge=1, description="local map clean-up every this many scans")
    min_points: int = Field(100, ge=10, description="a scan with fewer points after downsampling is an error")
    keyframe_voxel_m: float = Field(0.2, gt=0, description="voxel of the stored keyframe clouds, m")
    sensor_height_m: float | None = Field(None, gt=0, description="LiDAR height above the road, a hint for "
                                          "ground segmentation, m (None: estimated per scan)")
    min_sigma_translation_m: float = Field(0.004, gt=0, description="sigma of the surest translation direction "
                                           "of each keyframe edge (the GICP Hessian gives the shape), m; the "
                                           "edges' true errors on the synthetic cities are 1-6 mm")
    min_sigma_rotation_deg: float = Field(0.008, gt=0, description="the same for rotation, degrees (true errors "
                                          "0.006-0.01 deg); whichever of the two is reached first sets the scale")
    num_threads: int = Field(2, ge=1, le=64, description="threads for small_gicp's calls (2 measured 16 % faster "
                             "than 1 on 2 cores); it holds the GIL for a whole call, so a chunk run from a task "
                             "runner's thread runs in a process of its own (agloc.build.child) and chunks use "
                             "several cores")
    chunk_length_m: float = Field(250.0, ge=0, description="the odometry runs as chunks of about this much travel "
                                  "along the initial trajectory, one task each (in parallel on a runner's workers, "
                                  "and each the unit of resume), joined through their overlaps "
                                  "(docs/architecture.md); 0: one chain over the whole sequence, m")
    chunk_overlap_m: float = Field(25.0, gt=0, description="each chunk after the first starts this far before its "
                                   "cut: the scans it registers to build its local map before the join, m")

    @model_validator(mode="after")
    def _chunk_overlap(self) -> OdometryParams:
        if self.chunk_length_m > 0 and not (2 * self.keyframe_distance_m <= self.chunk_overlap_m < self.chunk_length_m):
            raise ValueError("chunk_overlap_m must be at least 2 keyframe distances (the join needs keyframes "
                             "inside the overlap) and below chunk_length_m")
        return self


class SubmapParams(_Model):
    """Submaps registered rigidly to the ALS."""
    length_m: float = Field(50.0, gt=0, description="submap length along the trajectory, m; odometry drift "
                            "inside 50 m measured <= 3 cm / 0.08 deg (benchmarks/bench_odometry.py)")
    overlap_m: float = Field(25.0, ge=0, description="overlap between consecutive submaps, m (25: every keyframe "
                             "in two submaps, anchors every 25 m)")
    voxel_size_m: float = Field(0.2, gt=0, description="submap voxel size, m")
    end_submaps: bool = Field(True, description="also a half-length submap at each end of the sequence, anchored at "
                              "its middle, so the first and last half submaps are tied to the ALS near the ends "
                              "(without them only one anchor, half a submap in, holds each end)")
    footprint_radius_m: float = Field(40.0, gt=0, description="submap footprint: points within this of the "
                                      "keyframe track, m")

    @model_validator(mode="after")
    def _overlap_below_length(self) -> SubmapParams:
        if self.overlap_m >= self.length_m:
            raise ValueError("overlap_m must be smaller than length_m (submaps must advance)")
        return self


class RegistrationParams(_Model):
    """ALS feature extraction and MLS->ALS GICP registration."""
    # -- ALS features (agloc.als.features)
    als_voxel_m: float = Field(0.25, ge=0, description="ALS thinning before features, one real point a voxel, m")
    ground_voxel_m: float = Field(0.4, ge=0, description="ALS ground thinning (one real point a voxel), m")
    feature_k: int = Field(16, ge=5, description="neighbours for ALS eigenvalue features")
    supervoxel_m: float = Field(1.0, gt=0, description="supervoxel seed size for roof segmentation, m")
    merge_angle_deg: float = Field(12.0, gt=0, le=90, description="supervoxels merge below this normal angle, deg")
    merge_distance_m: float = Field(0.25, gt=0, description="...and when each centroid is this close to the "
                                    "other's plane, m")
    roof_min_planarity: float = Field(0.5, ge=0, le=1, description="a roof point's (or, without a building "
                                      "class, a roof segment's) planarity is above this")
    roof_max_verticality: float = Field(0.3, ge=0, le=1, description="without a building class: a roof segment's "
                                        "verticality is below this")
    building_wall_verticality: float = Field(0.7, gt=0, le=1, description="building-class points steeper than "
                                             "this are wall returns, not roof, nor a façade's top (1 - |n_z|; 0.7: "
                                             "slopes up to 72 deg are roof)")
    roof_min_area_m2: float = Field(12.0, gt=0, description="smaller roof segments are dropped, smaller "
                                    "roof units get no façade, m^2")
    roof_link_m: float = Field(0.8, gt=0, description="roof planes closer than this (in plan) form one roof, m")
    facade_offset_factor: float = Field(0.0, ge=0, le=2, description="outline pushed outward by this times the "
                                        "ALS spacing (expected gap of the outermost roof points to the wall)")
    facade_step_m: float = Field(0.0, ge=0, description="façade sampling step; 0 = the ALS spacing, m")
    facade_min_height_m: float = Field(2.0, ge=0, description="no façade below this wall height; roofs a step "
                                       "this high apart are separate units, the wall between them completed down "
                                       "to the lower roof, m")
    facade_max_height_m: float = Field(30.0, gt=0, description="façades completed up to this height above the "
                                       "ground only: a street-level LiDAR sees little of a wall above it, m")
    ground_weight: float = Field(1.0, gt=0, description="registration weight of ALS ground points")
    roof_weight: float = Field(1.0, gt=0, description="registration weight of roof points")
    facade_weight: float = Field(0.03, gt=0, description="weight of completed façade points in the final "
                                 "refinement (they guide the coarse levels; measured: benchmarks/bench_registration.py)")
    facade_information_weight: float = Field(0.5, gt=0, le=1, description="weight of façade residuals in the "
                                             "information matrix and the degeneracy test")
    other_weight: float = Field(1.0, gt=0, description="registration weight of other non-ground planar points")
    other_max_scattering: float = Field(0.15, gt=0, le=1, description="non-roof points kept below this scattering")
    other_max_thickness_ratio: float = Field(1.25, ge=0, description="an 'other' point is one surface (else "
                                             "'other-mixed': the coarse levels use it, the final refinement does "
                                             "not) where its "
                                             "neighbourhood's RMS distance from its plane (the square root of the "
                                             "smallest covariance eigenvalue, feature_k neighbours) is at most this "
                                             "times the median of the region's other points: thicker is no one "
                                             "surface (a deck's face with its top and parapet, a thin wall's two "
                                             "faces, an edge), whose points lie behind the face a street scanner "
                                             "sees (agloc.als.features.thin_other). A ratio, since the survey sets "
                                             "the scale (~0.025 m on the simulator's walls, 0.14 m in AHN3 Delft). "
                                             "1.25 chosen on the calibration drives of benchmarks/bench_accuracy.py "
                                             "(their registrations' horizontal RMS re-registered against the windows' "
                                             "features: 7.58 mm without, 6.90 at 1.25, 6.97 at 1.5; built: 7.13 at "
                                             "1.25; docs/accuracy.md); 0: off")
    other_exclude_classes: list[int] = Field(default_factory=lambda: [3, 4, 5, 7, 18],
                                             description="LAS classes never kept as 'other' (vegetation, noise)")
    region_size_m: float = Field(250.0, gt=0, description="streaming region side, m")
    region_margin_m: float = Field(30.0, ge=0, description="margin read around a streaming region, m")
    store_cell_m: float = Field(10.0, gt=0, description="plan cell of the ALS points and features on disk "
                                "(agloc.als.cells); a multiple of every registration voxel, so windows cut none, m")
    target_margin_m: float = Field(20.0, ge=0, description="a submap's ALS target holds the features within this "
                                   "of its points' cells (above the coarsest correspondence distance plus the "
                                   "coarse starts), m")
    target_max_points: int = Field(2_000_000, ge=1000, description="features a registration target window holds "
                                   "at most: neighbouring submaps share a window up to this size, which bounds a "
                                   "worker's memory whatever the city's size (2 M: about 0.42 GiB prepared; 3 M "
                                   "registered the 1 km city in 28 instead of 35 CPU s but, with a thread more, "
                                   "took the 4 km release's largest process to 3.68 GiB)")
    # -- registration (agloc.frontend.registration)
    voxel_schedule_m: list[float] = Field(default_factory=lambda: [2.0, 1.0, 0.5],
                                          description="coarse-to-fine voxel sizes, m")
    max_correspondence_schedule_m: list[float] = Field(default_factory=lambda: [6.0, 2.0, 1.0],
                                                       description="correspondence distances per level, m")
    max_iterations: int = Field(30, ge=1, description="GICP iterations per level")
    coarse_starts_m: float = Field(3.0, ge=0, description="extra coarse-level starts this far around the initial "
                                   "position (0: none) when the first fit is poor; the best by inlier count wins")
    coarse_retry_fraction: float = Field(0.6, ge=0, le=1, description="the coarse fit is poor when fewer than "
                                         "this fraction of points have an ALS point within the finest distance")
    ground_first: bool = Field(True, description="level the submap on the ALS ground (z) before GICP")
    use_facades: bool = Field(True, description="add completed façade points to the ALS target")
    robust_kernel: Literal["huber", "cauchy"] = Field("cauchy", description="robust kernel of the final refinement")
    robust_k_m: float = Field(0.1, gt=0, description="robust kernel width, m")
    refine_iterations: int = Field(15, ge=0, description="weighted robust point-to-plane refinement steps")
    refuse_back_facing: bool = Field(True, description="the refinement refuses a match whose ALS surface faces "
                                     "away from the scanner that saw the MLS point (the submap keyframe nearest "
                                     "to it): a footbridge deck's top seen by the ALS is not its underside seen "
                                     "from the street 0.7 m below, though it lies within the match distance")
    back_facing_min_normal_z: float = Field(0.3, ge=0, le=1, description="refuse_back_facing: an ALS normal's side "
                                            "is known for façades (outward) and, the others being oriented up, "
                                            "where its vertical part is at least this; steeper surfaces are kept")
    facing_radius_m: float = Field(2.0, gt=0, description="an 'other' ALS point near vertical is given the side "
                                   "the ALS saw from its structure's points within this radius in plan, "
                                   "which lie behind a seen face (agloc.als.features.face_outward), m")
    facing_min_offset_m: float = Field(0.1, ge=0, description="face_outward: the structure's mean plan offset "
                                       "along the normal must exceed this for the side to count as known, m")
    refine_max_points: int = Field(12000, ge=100, description="submap points (evenly thinned) used by the "
                                   "refinement and the quality figures")
    inlier_distance_m: float = Field(0.3, gt=0, description="a residual below this is an inlier, m")
    sigma_floor_m: float = Field(0.03, gt=0, description="smallest per-point sigma used for the information, m")
    information_scale: float = Field(0.1, gt=0, le=1, description="information shrink for correlated residuals")
    min_inlier_ratio: float = Field(0.5, ge=0, le=1, description="reject below this inlier ratio")
    min_structure_inlier_ratio: float = Field(0.35, ge=0, le=1, description="reject below this inlier ratio of the "
                                              "non-ground points (a horizontal mismatch hides behind the ground)")
    max_rmse_m: float = Field(0.12, gt=0, description="reject above this inlier RMSE, m")
    max_correction_m: float = Field(12.0, gt=0, description="reject a correction larger than this from the "
                                    "initial pose, m")
    degeneracy_ratio: float = Field(1e-3, gt=0, description="eigenvalue ratio flagging a weak direction")
    degeneracy_length_m: float = Field(10.0, gt=0, description="lever arm that puts rotation and translation "
                                       "eigenvalues on one scale, m")
    degenerate_shrink: float = Field(0.01, gt=0, le=1, description="weak-direction information is multiplied by this")
    num_threads: int = Field(2, ge=1, description="GICP threads")

    @model_validator(mode="after")
    def _cell_holds_whole_voxels(self) -> RegistrationParams:
        for v in [*self.voxel_schedule_m, min(self.voxel_schedule_m, default=1.0) / 2, 1.0]:
            q = self.store_cell_m / v
            if v > 0 and abs(q - round(q)) > 1e-9 * max(q, 1.0):
                raise ValueError(f"store_cell_m {self.store_cell_m} must be a multiple of every registration voxel "
                                 f"(voxel_schedule_m, half the finest, 1 m): {v} does not divide it")
        return self

    @model_validator(mode="after")
    def _same_length(self) -> RegistrationParams:
        if len(self.voxel_schedule_m) != len(self.max_correspondence_schedule_m):
            raise ValueError("voxel_schedule_m and max_correspondence_schedule_m need the same length")
        if not self.voxel_schedule_m:
            raise ValueError("voxel_schedule_m needs at least one level")
        return self


class LoopParams(_Model):
    """Loop closures between revisited submaps."""
    enabled: bool = Field(True, description="look for loop closures at all")
    iou_threshold: float = Field(0.3, gt=0, le=1, description="footprint IoU for a candidate pair")
    min_time_gap_s: float = Field(30.0, ge=0, description="a revisit must be at least this much later, s")
    voxel_m: float = Field(0.5, gt=0, description="downsampling before keypoints and descriptors, m")
    iss_salient_radius_m: float = Field(2.0, gt=0, description="ISS salient radius, m")
    iss_non_max_radius_m: float = Field(1.5, gt=0, description="ISS non-maximum suppression radius, m")
    fpfh_radius_m: float = Field(2.5, gt=0, description="FPFH feature radius, m")
    fpfh_matches: int = Field(8, ge=1, description="FPFH nearest matches per keypoint, gated by the prior")
    ransac_distance_m: float = Field(1.0, gt=0, description="RANSAC inlier distance, m")
    ransac_iterations: int = Field(100_000, ge=100, description="RANSAC iterations")
    gicp_voxel_m: float = Field(0.5, gt=0, description="GICP refinement voxel, m")
    gicp_max_correspondence_m: float = Field(1.0, gt=0, description="GICP refinement correspondence distance, m")
    min_fitness: float = Field(0.4, ge=0, le=1, description="reject below this overlap fitness after GICP")
    max_rmse_m: float = Field(0.15, gt=0, description="reject above this inlier RMSE, m")
    max_deviation_m: float = Field(10.0, gt=0, description="reject a loop this far from the odometry prior, m")
    max_deviation_deg: float = Field(10.0, gt=0, description="...or this much rotation away from it, deg")
    consistency_m: float = Field(1.0, gt=0, description="loops whose corrections disagree with the others' "
                                 "consensus by more than this are rejected, m")
    max_pairs_per_submap: int | None = Field(2, ge=1, description="candidate pairs kept per submap, its best by "
                                             "IoU (a pair stays if either end keeps it); null keeps all. Bounds "
                                             "the pairs to linear in the submaps")
    prior_trust_deg: float = Field(2.0, gt=0, description="a loop refined from its odometry prior skips the "
                                   "global (FPFH + RANSAC) stage if GICP moved the prior by less than "
                                   "ransac_distance_m and this rotation, deg")
    num_threads: int = Field(2, ge=1, le=64, description="threads for small_gicp's preprocessing and GICP calls "
                             "(a revisit's pairs are registered one after the other in one task: 2 took its 13 pairs "
                             "on the 1 km city from 2.7-3.0 to 2.0-2.2 s on 2 cores, the same CPU)")


class GraphParams(_Model):
    """The factor graph: which factors, robust kernels, solver."""
    use_imu: bool = Field(True, description="IMU preintegration factors (CombinedImuFactor)")
    use_gnss: bool = Field(True, description="GNSS factors with the lever arm, robust")
    use_odometry: bool = Field(True, description="LiDAR odometry between factors")
    use_aerial: bool = Field(True, description="aerial-ground (ALS registration) priors")
    use_loops: bool = Field(True, description="loop-closure between factors, robust")
    gnss_robust_kernel: Literal["huber", "cauchy", "none"] = Field("cauchy", description="robust kernel on GNSS factors")
    gnss_robust_k: float = Field(1.0, gt=0, description="robust kernel width, in sigmas")
    loop_robust_kernel: Literal["huber", "cauchy", "none"] = Field("cauchy", description="robust kernel on loop factors")
    loop_robust_k: float = Field(1.0, gt=0, description="loop-closure robust kernel width, in sigmas")
    gnss_max_dt_s: float = Field(0.25, gt=0, description="a fix farther than this from every keyframe is skipped, s")
    gnss_velocity_sigma_m_s: float = Field(0.5, ge=0, description="velocity uncertainty used to inflate a fix "
                                           "moved to its nearest keyframe's stamp, m/s")
    aerial_information_scale: float = Field(0.12, gt=0, le=1, description="the ALS registration priors' "
                                            "information is multiplied by this: overlapping submaps share keyframes "
                                            "and the ALS's own errors are correlated over tens of metres, so the "
                                            "priors are not independent (at 1 the released sigmas covered 57 % of "
                                            "the errors at 2 sigma on a tactical-IMU city; benchmarks/bench_accuracy.py); "
                                            "0.12 on a vehicle, 0.25 on a helmet (sensors.platform, "
                                            "agloc.sensors.profiles.PLATFORM_PROCESSING) unless set here")
    aerial_noise: Literal["correlated", "independent"] = Field(
        "correlated", description="how the ALS registration priors' errors are modelled: correlated (each prior's "
        "own error, its information times aerial_own_information_scale, plus an error shared with its neighbouring "
        "submaps, an AR(1) chain of the aerial_shared_* sigmas and correlation: agloc.graph.factor_graph._add_correlated_aerial) "
        "or independent (one prior factor each: the graph averages their common error away; the sigmas shrink as the "
        "registration's information grows, where its errors do not)")
    aerial_own_information_scale: float = Field(1.0, gt=0, le=100, description="correlated: each prior's own "
                                                "(white) error has the registration's information times this "
                                                "(aerial_information_scale is the independent model's). The "
                                                "correlated model's values were fitted by maximum likelihood to the "
                                                "ALS priors' errors on the calibration drives of "
                                                "benchmarks/bench_accuracy.py (docs/accuracy.md), the horizontal and height sigmas then "
                                                "widened from that fit's 5.6 / 1 mm to 10 / 3 mm on the same drives' image "
                                                "errors (the fit's left their positions at 94 %, urbannav 88 %, within 2 sigma); "
                                                "the horizontal one narrowed to 5 mm since the calibration drives' LiDAR "
                                                "has the simulator's 1 deg azimuth step")
    aerial_rotation_information_scale: float = Field(2.0, gt=0, le=100, description="the ALS priors' rotation "
                                                     "block (with its cross terms, as S H S) is multiplied by this on "
                                                     "top of aerial_own_information_scale (correlated) or "
                                                     "aerial_information_scale (independent): 2.0 on a vehicle, chosen "
                                                     "on the calibration drives of benchmarks/bench_accuracy.py (vehicle "
                                                     "image rotation mean 12.5 mdeg at 0.22, 12.0 at 1, 11.9 at 2, 11.7 "
                                                     "at 8, the sigmas' calibration the same at each): the odometry's relative "
                                                     "roll errs up to -0.13 mdeg per degree of a turn, which weak "
                                                     "rotation priors leave standing for hundreds of metres "
                                                     "(docs/accuracy.md); 1 on a helmet (sensors.platform, agloc.sensors."
                                                     "profiles.PLATFORM_PROCESSING) unless set here")
    aerial_shared_sigma_horizontal_m: float = Field(0.005, gt=0, description="correlated: 1-sigma of the shared ALS "
                                                    "registration error per horizontal axis, m: 0.005 on a vehicle, "
                                                    "chosen on the calibration vehicles' image positions (RMS error / "
                                                    "sigma 0.92, 97.9 % within 2 sigma; 0.010 before their LiDAR had "
                                                    "the simulator's 1 deg azimuth step: 0.67 and 100 % now; "
                                                    "docs/accuracy.md); 0.0015 on a helmet: "
                                                    "sensors.platform, agloc.sensors.profiles.PLATFORM_PROCESSING, "
                                                    "unless set here)")
    aerial_shared_sigma_height_m: float = Field(0.003, gt=0, description="correlated: the same in height, m (0.001 "
                                                "on a helmet)")
    aerial_shared_sigma_tilt_deg: float = Field(0.005, gt=0, description="correlated: the same in roll and in "
                                                "pitch (about the map's east and north axes), deg")
    aerial_shared_sigma_yaw_deg: float = Field(0.015, gt=0, description="correlated: the same in yaw, deg")
    aerial_shared_correlation: float = Field(0.41, ge=0, lt=1, description="correlated: correlation of the shared "
                                             "error between neighbouring priors (decaying with the gap over the "
                                             "median gap between priors)")
    odometry_information_scale: float = Field(1.0, gt=0, le=1e4, description="the odometry edges' information "
                                              "(the GICP Hessian's shape at the OdometryParams min_sigma scale) is "
                                              "multiplied by this: 1 on a vehicle, 64 on a helmet (sensors.platform, "
                                              "agloc.sensors.profiles.PLATFORM_PROCESSING: a walker's odometry errs 0.06-0.23 of "
                                              "the min_sigma model at every lag from 1 to 50 keyframes) unless set here")
    odometry_rotation_information_scale: float = Field(4.0, gt=0, le=1e4, description="the odometry edges' "
                                                       "rotation block (with its cross terms, as S H S) is multiplied "
                                                       "by this on top of odometry_information_scale: 4.0 on a "
                                                       "vehicle of either IMU grade, chosen on the calibration "
                                                       "vehicles' image rotations as the largest scale whose sigmas "
                                                       "are not narrow at either scene size (RMS error / sigma 0.92 "
                                                       "on the short drives, 0.95 on the full-size ones; 5.4: 1.02 "
                                                       "and 1.11, and 0.0006 deg more error on the full-size ones; "
                                                       "2.7, fitted by maximum likelihood to their keyframe edges "
                                                       "when their LiDAR had a 2 deg azimuth step: 0.81 and 0.78; "
                                                       "docs/accuracy.md), "
                                                       "the helmet's 2.5 (x 64) by its platform (agloc.sensors."
                                                       "profiles.PLATFORM_PROCESSING), unless set here")
    odometry_translation_information_scale: float = Field(2.4, gt=0, le=1e4, description="the same for the "
                                                          "translation block (vehicles: 0.22-0.43 of the model's "
                                                          "variance at one keyframe, with odometry_drift_translation "
                                                          "0.27; the helmet's 0.18 x 64 by its platform)")
    odometry_noise: Literal["scan_to_map", "increments"] = Field(
        "scan_to_map", description="how the odometry edges' errors are modelled: scan_to_map (each keyframe's "
        "own registration error plus a slow drift of the local map: a chain of odometry poses beside the states, "
        "agloc.graph.factor_graph._add_scan_to_map_odometry) or increments (independent between-factors: n chained edges err "
        "sqrt(n) times one, which the odometry does not)")
    odometry_drift_rotation: float = Field(0.01, gt=0, lt=1, description="scan_to_map: the share of an odometry "
                                           "edge's rotation covariance that accumulates from edge to edge (the "
                                           "rest is the keyframes' own registration error; measured on the 600 m "
                                           "synthetic cities: the rotation error of 50 chained edges is that of one)")
    odometry_scan_correlation: float = Field(0.8, ge=0, lt=1, description="the correlation of a scan's own "
                                             "rotation registration error with those of the scans and keyframes "
                                             "around it (they register against the same local map): the image "
                                             "rotation covariance's scan part (agloc.graph.factor_graph."
                                             "image_rotation_covariance, part 2) is (1 - this) of the white model's. "
                                             "0.8: the value at which the calibration drives of benchmarks/"
                                             "bench_accuracy.py (pooled, and their short and full-size vehicle drives "
                                             "apart) and the default and 1 km cities all hold 90-98 % of their image "
                                             "rotation errors within 2 sigma (the helmets' 98.8 % does not move with "
                                             "it; the likelihood of the calibration drives' errors peaks at 0.95, "
                                             "which leaves both full-size cities at 87 %; docs/accuracy.md)")
    odometry_drift_translation: float = Field(0.27, gt=0, lt=1, description="the same for translation (calibration "
                                              "drives: 30 chained edges err 1.1-1.8 times the model with 0.05; "
                                              "before: "
                                              "50 chained edges err 2 times one, 7 -> 14.5 mm)")
    bias_prior_acc_sigma: float = Field(0.1, gt=0, description="prior 1-sigma of the first accelerometer bias, m/s^2")
    bias_prior_gyro_sigma: float = Field(0.01, gt=0, description="prior 1-sigma of the first gyroscope bias, rad/s")
    imu_integration_sigma: float = Field(1e-4, gt=0, description="preintegration position integration noise")
    max_iterations: int = Field(100, ge=1, description="Levenberg-Marquardt iteration limit")
    relative_error_tol: float = Field(1e-6, gt=0, description="LM stops when the error changes less than this")
    linear_solver: Literal["multifrontal_cholesky", "multifrontal_qr", "sequential_cholesky", "sequential_qr",
                           "cholmod"] = Field("multifrontal_cholesky",
                                              description="LM linear solver (chosen by benchmarks/bench_graph.py)")
    ordering: Literal["colamd", "metis"] = Field("colamd", description="fill-reducing elimination ordering")
    compute_marginals: bool = Field(True, description="per-keyframe marginal sigmas for the release")
    released_variance_factor_position: float = Field(0.70, gt=0, description="a-posteriori variance factor "
                                                     "(sigma0^2) of the released position covariances (the graph's "
                                                     "marginals); the poses do not change. 0.70: chosen on the "
                                                     "calibration drives of benchmarks/bench_accuracy.py, the square "
                                                     "of their pooled RMS error / sigma (0.99) over what the same "
                                                     "statistic is when their errors are drawn from their own "
                                                     "released covariance (1.19: a released sigma is half the radius "
                                                     "holding 95.45 % of a 3-D error, so an honest RMS error / sigma "
                                                     "is 1 to 1.22, not 1, which the weights had been chosen to; "
                                                     "docs/accuracy.md)")
    released_variance_factor_rotation: float = Field(1.0, gt=0, description="the same for rotation: the graph's "
                                                     "marginals and the image rotations' scan part (agloc.graph."
                                                     "factor_graph.image_rotation_covariance, part 2; the "
                                                     "interpolation part, the gyro's or measured on the drive, "
                                                     "does not scale). 1: on the calibration drives the pooled "
                                                     "rotation RMS error / sigma is 1.00 against 1.14 honest (0.78 "
                                                     "would match it), but that is their short drives' (1.04 against "
                                                     "1.14); their full-size drives are honest at 1 (1.06 against "
                                                     "1.09) and narrow at 0.78 (1.19 against 1.10, 5 % of honest draws "
                                                     "as narrow), as the full-size default and 1 km cities are at 1 "
                                                     "already, so rotation sigmas are not narrowed")
    variance_components: Literal["off", "inflate", "scale"] = Field(
        "inflate", description="a-posteriori variance components per factor group (IMU, odometry, aerial; loops "
        "and GNSS where their kernel is none): each group's covariances times v'Pv / r from the sequence's own "
        "solved graph (Förstner; r its share of the redundancy), iterated and re-solved "
        "(agloc.graph.factor_graph.VarianceComponents). inflate: a factor below 1 is held at 1 (a group may be "
        "less sure than its model, never surer); scale: both ways; off: the noise model as configured. Chosen on "
        "the calibration drives of benchmarks/bench_accuracy.py (docs/accuracy.md): the residuals read the "
        "vehicles' ALS priors at 0.02-0.2 and their odometry at 0.2-0.9 of a model that their true errors fit, so "
        "scale released half of their positions outside 2 sigma; inflate widens only the vibrating MEMS drives' "
        "odometry (x 1.3-1.7)")
    variance_component_iterations: int = Field(10, ge=1, le=50, description="variance components: at most this "
                                               "many estimate-and-re-solve passes (they stop earlier, when every "
                                               "factor agrees with its estimate to 2 %)")
    variance_component_poses: Literal["model", "reweighted"] = Field(
        "model", description="variance components: the released poses are the solution under the noise model as "
        "configured (model; only their covariances carry the factors) or the solution re-weighted by the factors "
        "(reweighted)")
    quality_position_m: float = Field(0.10, gt=0, description="accuracy bar: an image whose position error may "
                                      "exceed this (twice its sigma does) is flagged in the release (agloc.graph.quality), m")
    quality_rotation_deg: float = Field(0.15, gt=0, description="the same bar for rotation, degrees")
    image_gyro_denoise: bool = Field(False, description="image poses through the IMU between scans (scans_imu, "
                                     "keyframes_imu) with the gyro's white noise taken out where the motion is "
                                     "weaker than it (agloc.sensors.gyro_denoise); the graph's IMU factors keep "
                                     "the raw rates. On for a MEMS gyro (agloc.sensors.profiles."
                                     "IMU_GRADE_PROCESSING) unless set here")
    image_poses: Literal["auto", "scans", "scans_linear", "scans_imu", "keyframes_imu"] = Field(
        "auto", description="image poses from every scan's optimised pose: a cubic through the four scans around "
        "each image (scans), SE(3) interpolation between the two (scans_linear), the latter with the IMU for the "
        "sub-scan remainder (scans_imu), auto: scans_imu for a gyro of at most 5e-4 rad/s/sqrt(Hz) or one whose "
        "rates are denoised (image_gyro_denoise), else scans; "
        "or IMU integration between graph keyframes (keyframes_imu, the former method); measured in "
        "benchmarks/bench_accuracy.py and agloc.graph.factor_graph.AUTO_IMU_GYRO_DENSITY")


class PackagingParams(_Model):
    """The released tree: image spacing, ALS patches."""
    image_spacing_m: float = Field(0.5, gt=0, description="one released image per this much travel, m")
    als_patch_size_m: float = Field(100.0, gt=0, description="side of a square ALS patch, m")
    als_resolution_m: float = Field(0.5, gt=0, description="ALS downsampling voxel for patches, m")
    patch_format: Literal["las", "laz"] = Field("las", description="ALS patch file format")
    pairing_range_m: float = Field(60.0, gt=0, description="an image is paired with the patch holding most of the "
                                   "ALS points in its view up to this depth, m")
    region_m: float = Field(200.0, gt=0, description="images are paired with their patches in runs whose cameras "
                            "fit a square of this side, each run reading only the ALS around it (memory bounded "
                            "whatever the sequence's length), m")
    jpeg_quality: int = Field(92, ge=50, le=100, description="JPEG quality of released images")


class SplitRegion(_Model):
    """A held-out place: every image and map item inside the polygon belongs to ``split``."""
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", description="region name (reported per region)")
    split: Literal["train", "val", "test"] = Field(description="the split of everything inside")
    polygon_m: list[tuple[float, float]] = Field(
        min_length=3, description="outline in the city ENU (map) frame, x east y north, metres; at least 3 "
        "vertices, not closed (the last joins the first)")

    @field_validator("polygon_m")
    @classmethod
    def _simple_polygon(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        import math

        if not all(math.isfinite(c) for p in v for c in p):
            raise ValueError("polygon vertices must be finite numbers")
        area = 0.5 * sum(v[i][0] * v[(i + 1) % len(v)][1] - v[(i + 1) % len(v)][0] * v[i][1] for i in range(len(v)))
        if abs(area) < 1.0:
            raise ValueError(f"polygon encloses {abs(area):.2f} m^2; a region needs an area")
        return v


class SplitParams(_Model):
    """Benchmark splits (the paper: queries every 3 m, 20 m positives, 40 m negatives) and the city map
    the database is drawn from (``agloc.release.citymap``, ``agloc.release.splits``)."""
    query_spacing_m: float = Field(3.0, gt=0, description="one query image per this much travel (val, test), m")
    train_query_spacing_m: float = Field(0.5, gt=0, description="one training query per this much travel: every "
                                         "released image at the default image spacing, m")
    regions: list[SplitRegion] = Field(default_factory=list, description="held-out places: images and map items "
                                       "inside a region take its split, those within negative_radius_m of a region "
                                       "of another split take none (a guard band), the rest their sequence's split")
    database_spacing_m: float = Field(5.0, gt=0, description="the database lattice: one map item per square of this "
                                      "side where a ground camera can stand, m")
    database_reach_m: float = Field(25.0, ge=0, description="map items lie within this horizontal distance of an "
                                    "image of any sequence of the city, m")
    item_radius_m: float = Field(30.0, gt=0, description="a map item's point cloud: the city map's ALS within this "
                                 "horizontal distance of the item's position, m")
    camera_radius_m: float = Field(50.0, gt=0, description="the city map covers at least this much around every "
                                   "image (Release.camera_cloud's largest crop), m")
    positive_radius_m: float = Field(20.0, gt=0, description="database items within are positives, m")
    negative_radius_m: float = Field(40.0, gt=0, description="database items beyond are negatives, m")
    exclusion_window_s: float = Field(30.0, ge=0, description="database items of the query's own sequence taken "
                                      "within this many seconds of it are neither positives nor scored (the "
                                      "neighbouring frames of the same pass); 0 keeps them, s")

    @model_validator(mode="after")
    def _ordered(self) -> SplitParams:
        if self.negative_radius_m <= self.positive_radius_m:
            raise ValueError("negative_radius_m must be larger than positive_radius_m")
        names = [r.name for r in self.regions]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"region names must be unique, repeated: {', '.join(dupes)}")
        import shapely

        for a, ra in enumerate(self.regions):
            pa = shapely.Polygon(ra.polygon_m)
            if not pa.is_valid:
                raise ValueError(f"region {ra.name!r}: the polygon crosses itself")
            for rb in self.regions[a + 1:]:
                d = float(shapely.distance(pa, shapely.Polygon(rb.polygon_m)))
                if ra.split != rb.split and d < self.negative_radius_m:
                    raise ValueError(f"regions {ra.name!r} ({ra.split}) and {rb.name!r} ({rb.split}) lie {d:.1f} m "
                                     f"apart, closer than negative_radius_m ({self.negative_radius_m} m): the "
                                     "items of one would be positives or near negatives of the other's queries")
        return self


class ProcessingParams(_Model):
    """All processing parameters, one section per stage."""
    odometry: OdometryParams = Field(default_factory=OdometryParams, description="LiDAR odometry")
    submaps: SubmapParams = Field(default_factory=SubmapParams, description="submap cutting")
    registration: RegistrationParams = Field(default_factory=RegistrationParams,
                                             description="ALS features and MLS->ALS registration")
    loops: LoopParams = Field(default_factory=LoopParams, description="loop closures")
    graph: GraphParams = Field(default_factory=GraphParams, description="the factor graph")
    packaging: PackagingParams = Field(default_factory=PackagingParams, description="the released sequence tree")
    splits: SplitParams = Field(default_factory=SplitParams, description="global-localization benchmark splits")

    @model_validator(mode="after")
    def _lattice_nests(self) -> ProcessingParams:
        """Map items are counted inside the map's cells (the ALS patch grid): the lattice must nest in it."""
        ratio = self.packaging.als_patch_size_m / self.splits.database_spacing_m
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"splits.database_spacing_m ({self.splits.database_spacing_m}) must divide "
                             f"packaging.als_patch_size_m ({self.packaging.als_patch_size_m}) evenly")
        return self


class S3Target(_Model):
    """An S3 (or S3-compatible) publishing target; credentials come from the AWS chain only."""
    url: str = Field(pattern=r"^s3://[a-z0-9][a-z0-9.-]{1,61}[a-z0-9](/.*)?$",
                     description="s3://bucket/prefix the release is published under")
    endpoint_url: str | None = Field(None, description="S3-compatible endpoint, if not AWS")
    region: str | None = Field(None, description="S3 region")


class ReleaseSettings(_Model):
    """Version and destination of the release."""
    version: str = Field("0.1.0", pattern=r"^\d+\.\d+\.\d+$", description="semantic version of the data")
    output_root: str = Field("releases", description="folder the release tree is written under")
    s3: S3Target | None = Field(None, description="optional S3 publishing target (credentials never here)")


# --------------------------------------------------------------------------------------------
# Root


class CityConfig(_Model):
    """A city: CRS, ENU origin, ALS source, sensors, sequences, processing and release settings."""
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]*$", description="city id, lower case")
    crs: str = Field(description="projected CRS of the ALS and the tile index, e.g. EPSG:2326")
    enu_origin: EnuOrigin = Field(description="origin of the city ENU (map) frame")
    als: AlsSource = Field(description="where the airborne LiDAR comes from")
    sensors: SensorProfile = Field(description="the ground platform's sensors (a profile plus overrides)")
    sequences: list[SequenceConfig] = Field(min_length=1, description="the ground sequences (bags)")
    processing: ProcessingParams = Field(default_factory=ProcessingParams, description="processing parameters")
    release: ReleaseSettings = Field(default_factory=ReleaseSettings, description="release settings")

    _source: Path | None = PrivateAttr(default=None)

    @field_validator("crs")
    @classmethod
    def _crs_resolves(cls, v: str) -> str:
        from pyproj import CRS
        from pyproj.exceptions import CRSError

        try:
            crs = CRS.from_user_input(v)
        except CRSError as exc:
            raise ValueError(f"unknown CRS {v!r}: {exc}") from None
        if not crs.is_projected and not (crs.sub_crs_list and crs.sub_crs_list[0].is_projected):
            raise ValueError(f"CRS {v!r} is not projected; ALS tiles need a projected CRS in metres or feet")
        return v

    @model_validator(mode="after")
    def _platform_defaults(self) -> CityConfig:
        """Fill the processing fields the city file leaves unset from its platform's defaults
        (``agloc.sensors.profiles.PLATFORM_PROCESSING``: a helmet's odometry and ALS weights differ from a
        vehicle's) and its IMU grade's (``IMU_GRADE_PROCESSING``: a MEMS gyro's rates denoised for the
        deskewing and the image poses); where both set a field the platform's wins (the helmet's odometry weights were fitted
        on walks of either grade), a value given in the file always wins, and ``agloc config show`` prints the
        result."""
        update: dict[str, _Model] = {}
        grade = IMU_GRADE_PROCESSING[imu_grade(self.sensors.imu.gyro_noise_density)]
        for table in (grade, PLATFORM_PROCESSING.get(self.sensors.platform, {})):  # the platform's wins
            for section, values in table.items():
                params = update.get(section, getattr(self.processing, section))
                unset = {k: v for k, v in values.items() if k not in getattr(self.processing, section).model_fields_set}
                if unset:
                    update[section] = params.model_copy(update=unset)
        if update:  # copies: a ProcessingParams handed in by the caller is left as it was
            object.__setattr__(self, "processing", self.processing.model_copy(update=update))
        return self

    @model_validator(mode="after")
    def _unique_sequences(self) -> CityConfig:
        names = [s.name for s in self.sequences]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"sequence names must be unique, repeated: {', '.join(dupes)}")
        if "map" in names:
            raise ValueError("a sequence may not be named 'map': <release>/<city>/map/ holds the city map")
        return self

    @property
    def source(self) -> Path | None:
        """The YAML file this config was loaded from, if any."""
        return self._source

    def resolve(self, path_or_url: str) -> str:
        """A path relative to the city file becomes absolute; URLs and absolute paths pass through."""
        if "://" in path_or_url:
            return path_or_url
        p = Path(path_or_url).expanduser()
        if not p.is_absolute() and self._source is not None:
            p = self._source.parent / p
        return os.path.normpath(p)

    def sequence(self, name: str) -> SequenceConfig:
        for s in self.sequences:
            if s.name == name:
                return s
        raise ConfigError(f"city {self.name!r} has no sequence {name!r}; it has {[s.name for s in self.sequences]}")


# --------------------------------------------------------------------------------------------
# Loading


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _expand_profile(sensors: Any, where: str) -> Any:
    """``sensors: {profile: urbannav, ...overrides}`` starts from a built-in profile."""
    if not isinstance(sensors, dict) or "profile" not in sensors:
        return sensors
    name = sensors["profile"]
    if not isinstance(name, str) or name not in PROFILES:
        raise ConfigError(f"{where}: field 'sensors.profile': unknown profile {name!r}; "
                          f"known: {', '.join(sorted(PROFILES))}")
    over = {k: v for k, v in sensors.items() if k != "profile"}
    return _deep_merge(PROFILES[name].model_dump(), over)


def _format_validation(exc: ValidationError, where: str) -> str:
    lines = [f"{where}: invalid city file ({exc.error_count()} problem(s))"]
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        lines.append(f"  field '{loc}': {err['msg']}")
    return "\n".join(lines)


def city_from_dict(data: Any, where: str = "<dict>") -> CityConfig:
    """Validate a parsed city document; ``where`` names it in error messages."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: a city file must be a YAML mapping at the top level")
    data = dict(data)
    if "sensors" in data:
        data["sensors"] = _expand_profile(data["sensors"], where)
    try:
        return CityConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation(exc, where)) from None


def _unique_key_loader() -> type:
    """PyYAML's SafeLoader refusing a mapping that repeats a key: YAML says keys are unique, and
    PyYAML's silent last-one-wins would let ``buffer_m: 100`` further down undo the one above."""
    import yaml

    class UniqueKeyLoader(yaml.SafeLoader):
        def construct_mapping(self, node: Any, deep: bool = False) -> Any:
            seen: set[Any] = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
                try:
                    dup = key in seen
                except TypeError:  # an unhashable key: SafeLoader's own error follows
                    dup = False
                if dup:
                    raise yaml.constructor.ConstructorError(
                        "while constructing a mapping", node.start_mark, f"found duplicate key {key!r}",
                        key_node.start_mark)
                seen.add(key)
            return super().construct_mapping(node, deep=deep)

    return UniqueKeyLoader




def load_city(path: str | Path) -> CityConfig:
    """Load and validate a city YAML file; errors name the file, the field and the rule."""
    import yaml

    from agloc.io.regular import require_regular_file

    p = Path(path)
    require_regular_file(p, "city file", ConfigError)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: city file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read city file: {exc}") from None
    try:
        data = yaml.load(text, Loader=_unique_key_loader())  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML: {exc}") from None
    cfg = city_from_dict(data, where=str(p))
    cfg._source = p.resolve()
    return cfg


def dump_city(cfg: CityConfig) -> str:
    """The city as YAML, defaults included (what ``agloc config show`` prints)."""
    import yaml

    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False, default_flow_style=None, width=100)
