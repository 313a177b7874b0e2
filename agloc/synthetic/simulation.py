"""``simulate``: the whole synthetic city written in the real formats (what ``agloc synth`` runs).

Output folder::

    city.yaml                       the city file the build uses as is
    als/index.geojson, als/tiles/   LAZ tiles in the profile city's projected CRS
    bags/<sequence>.bag             ROS1 bag: LiDAR, IMU, GNSS, camera (+ INSPVAX for urbannav)
    bags/<sequence>_span.txt        SPAN-CPT reference trajectory text file
    truth/                          true poses, extrinsics, checkpoints (never read by the build)
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agloc.errors import ConfigError
from agloc.geo import EnuFrame
from agloc.sensors.data import STATUS_NO_FIX
from agloc.synthetic.als import AlsParams, scan_als
from agloc.synthetic.camera import CameraModel, Lighting
from agloc.synthetic.drives import (
    MAX_DRIVES,
    DriveStats,
    Region,
    choose_regions,
    coverage,
    drive_lighting,
    drive_start_unix,
    drive_stats,
    plan_later_route,
    sun_direction_enu,
)
from agloc.synthetic.gnss import simulate_gnss, simulate_ins
from agloc.synthetic.imu import IMU_GRADES, ImuNoise, simulate_imu
from agloc.synthetic.mls import LidarParams, simulate_sweeps
from agloc.synthetic.render_pool import FrameSource
from agloc.synthetic.scene import (
    CityLayout,
    ParkedCar,
    Scene,
    SceneMesh,
    build_scene,
    park_cars,
    with_parked_cars,
)
from agloc.synthetic.trajectory import DriveParams, PoseSampler, Route, TrueMotion, drive, plan_route
from agloc.synthetic.writer import MessageFactory, Stream, _ns, write_als_tiles, write_bag, write_text

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]
"""progress(stage, done, total): called as each stage advances."""

START_UNIX = 1558069200.0
"""2019-05-17 05:00:00 UTC, when the synthetic drive starts (UrbanNav-HK was recorded in May 2019)."""


@dataclass(frozen=True)
class CitySite:
    """Where a profile's city lies: projected CRS, ENU origin, geoid undulation, traffic side."""

    crs: str
    lat: float
    lon: float
    h: float
    undulation_m: float
    left_hand_traffic: bool
    gnss_topic: str


SITES: dict[str, CitySite] = {
    "urbannav": CitySite("EPSG:2326", 22.3000, 114.1710, 0.0, -2.6, True, "/ublox_node/fix"),
    "urbanloco": CitySite("EPSG:6339", 37.7937, -122.3965, 0.0, -32.2, False, "/ublox_node/fix"),
    "helmet": CitySite("EPSG:4547", 30.5900, 114.2800, 20.0, -13.6, False, "/gnss/fix"),
}
"""Registry of the synthetic city sites by sensor profile name (Tsim Sha Tsui, San Francisco, Hankou)."""


DEFAULT_CAMERA_RATE_HZ = 10.0
"""The synthetic camera's default frame rate, or the profile camera's if lower. UrbanNav's ZED2
records at 15 Hz; 10 Hz (a frame every 0.5 m at the drive's 5 m/s, the spacing the release samples
images at) keeps a 1 km city within 3 minutes on two cores, where rendering is most of the work.
``camera_rate_hz=15`` simulates the ZED2's real rate."""


def _rot(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", [roll_deg, pitch_deg, yaw_deg], degrees=True).as_matrix()


def _T(R: np.ndarray, t: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@dataclass
class _Rig:
    """What the simulator's sensors really are (written into city.yaml as overrides)."""

    platform: str
    lidar: LidarParams
    lidar_topic: str
    lidar_msgtype: str
    lidar_time_field: str
    lidar_time_relative: bool
    lidar_time_scale: float
    lidar_frame: str
    imu_topic: str
    imu_rate_hz: float
    imu_noise: ImuNoise
    gnss_topic: str
    gnss_rate_hz: float
    camera_topic: str
    camera_msgtype: str
    camera: CameraModel
    camera_rate_hz: float
    camera_downscale: float
    camera_time_offset_s: float
    inspvax_topic: str | None
    T_imu_lidar: np.ndarray
    T_cam_lidar: np.ndarray
    lever_arm_m: list[float]


def _rig(profile: str, camera_rate_hz: float | None, azimuth_step_deg: float, imu_grade: str | None = None,
         camera_time_offset_s: float = 0.0) -> _Rig:
    from agloc.sensors.profiles import get_profile

    prof = get_profile(profile)
    if imu_grade is not None and imu_grade not in IMU_GRADES:
        raise ConfigError(f"unknown IMU grade {imu_grade!r}; known: {', '.join(sorted(IMU_GRADES))}")
    if not -1.0 <= camera_time_offset_s <= 1.0:
        raise ConfigError(f"camera_time_offset_s must be within -1..1 s, got {camera_time_offset_s}")
    if camera_rate_hz is None:
        camera_rate_hz = min(prof.camera.rate_hz, DEFAULT_CAMERA_RATE_HZ)
    if not camera_rate_hz > 0:
        raise ConfigError(f"camera_rate_hz must be positive, got {camera_rate_hz}")
    T_cam_lidar_nominal = np.asarray(prof.T_cam_lidar, np.float64)
    # the camera is mounted a little off the nominal rotation, as a real calibration finds it
    T_cam_lidar = _T(_rot(0.6, -0.8, 0.4), [0.0, 0.0, 0.0]) @ T_cam_lidar_nominal
    T_cam_lidar[:3, 3] = [0.02, 0.11, -0.28]
    dist = (-0.04, 0.012, 0.0006, -0.0004, 0.0)
    if imu_grade is None:  # the profile's own IMU
        noise = ImuNoise(accel_noise_density=prof.imu.accel_noise_density,
                         gyro_noise_density=prof.imu.gyro_noise_density,
                         accel_bias_random_walk=prof.imu.accel_bias_random_walk,
                         gyro_bias_random_walk=prof.imu.gyro_bias_random_walk, gravity_m_s2=prof.imu.gravity_m_s2)
    else:
        noise = IMU_GRADES[imu_grade]
    site = SITES[profile]
    if profile == "urbannav":
        lidar = LidarParams(azimuth_step_deg=azimuth_step_deg, max_range_m=prof.lidar.max_range_m,
                            min_range_m=prof.lidar.min_range_m)
        cam = CameraModel(prof.camera.width, prof.camera.height, prof.camera.fx, prof.camera.fy,
                          prof.camera.cx + 1.7, prof.camera.cy - 1.2, dist)
        T_imu_lidar = _T(_rot(0.3, -0.4, 1.2), [0.12, 0.0, 0.95])
        downscale = 1.0
    elif profile == "urbanloco":
        vert = tuple(float(a) for a in np.round(np.linspace(-25.0, 15.0, 32), 3))
        lidar = LidarParams(vertical_deg=vert, azimuth_step_deg=azimuth_step_deg,
                            max_range_m=prof.lidar.max_range_m, min_range_m=prof.lidar.min_range_m)
        cam = CameraModel(640, 512, 425.0, 425.0, 321.3, 255.1, dist)
        T_imu_lidar = _T(_rot(-0.2, 0.5, -0.9), [0.05, 0.02, 1.05])
        downscale = 0.5
    elif profile == "helmet":
        # the Mid-360's 200,000 points a second at a 1 degree step; coarser steps thin it alike
        lidar = LidarParams(pattern="livox", max_range_m=prof.lidar.max_range_m, min_range_m=prof.lidar.min_range_m,
                            livox_lines=prof.lidar.rings, livox_points=int(round(20000 / azimuth_step_deg)))
        cam = CameraModel(720, 540, 500.0, 500.0, 361.2, 269.4, dist)
        T_imu_lidar = _T(_rot(0.0, 0.0, 0.0), [-0.011, -0.02344, 0.04412])  # Mid-360's built-in IMU offset
        downscale = 1.0
    else:
        raise ConfigError(f"unknown synthetic profile {profile!r}; known: {', '.join(sorted(SITES))}")
    return _Rig(prof.platform, lidar, prof.lidar.topic, prof.lidar.msgtype, prof.lidar.time_field,
                prof.lidar.time_relative, prof.lidar.time_scale, "velodyne" if profile == "urbannav" else "lidar",
                prof.imu.topic, prof.imu.rate_hz, noise, site.gnss_topic, 1.0, prof.camera.topic,
                prof.camera.msgtype, cam, camera_rate_hz, downscale, float(camera_time_offset_s),
                prof.reference.inspvax_topic,
                T_imu_lidar, T_cam_lidar, [0.05, -0.02, 1.0] if prof.platform == "vehicle" else [0.0, 0.0, 0.25])


@dataclass
class Drive:
    """One drive of the city on its own day: its sequence, route, true motion, generators (route,
    drive, mls, imu, gnss, ins), start, light, parked cars, and how its streets relate to the
    earlier drives' (``shares_with``: the earlier drive whose stretch it runs, ``backwards``: in
    the opposite direction)."""

    index: int
    sequence: str
    route: Route
    motion: TrueMotion
    rngs: dict[str, np.random.Generator]
    start_unix: float
    lighting: Lighting
    cars: list[ParkedCar]
    stats: DriveStats
    shares_with: int | None = None
    backwards: bool = False


@dataclass
class World:
    """The simulated world before any sensor file is written: the site, the rig, the city, the
    true motion, and the generators the sensors draw from (one per sensor, from the seed).

    ``route``, ``motion`` and ``rngs`` are drive 1's; ``drives`` lists every drive (one for a
    single-drive city) and ``regions`` the held-out regions of a multi-drive city."""

    profile: str
    site: CitySite
    rig: _Rig
    frame: EnuFrame
    route: Route
    scene: Scene
    motion: TrueMotion
    rngs: dict[str, np.random.Generator]
    drives: list[Drive] = field(default_factory=list)
    regions: list[Region] = field(default_factory=list)


_DRIVE_STREAMS = ("route", "drive", "mls", "imu", "gnss", "ins", "cars", "light")


def drive_rngs(seed: int, k: int) -> dict[str, np.random.Generator]:
    """Drive k's own generators, from the seed and k (drive 1 of a multi-drive city draws its cars
    here; its route and sensors keep the single-drive city's generators)."""
    seqs = np.random.SeedSequence([seed, k]).spawn(len(_DRIVE_STREAMS))
    return {n: np.random.default_rng(q) for n, q in zip(_DRIVE_STREAMS, seqs, strict=True)}


def make_world(length_m: float, seed: int, profile: str, *, camera_rate_hz: float | None = None,
               lidar_azimuth_step_deg: float = 1.0, pitch_m: float | None = None, margin_m: float = 120.0,
               epoch_change: float = 0.0, imu_grade: str | None = None, camera_time_offset_s: float = 0.0,
               drives: int = 1, body_oscillation_deg: float = 0.0, vibration_deg: float = 0.0) -> World:
    """The deterministic world of ``simulate`` (the same arguments give the same city and drives).

    ``drives`` > 1: drive 1 plans the single-drive route; drives 2..N plan theirs on the same
    grid (``agloc.synthetic.drives``), one scene is built around them all, and each drive gets
    its day, light and parked cars; the held-out regions are chosen from the union.
    ``body_oscillation_deg``, ``vibration_deg``: the body's sway and vibration
    (:class:`agloc.synthetic.trajectory.DriveParams`; 0, the default, leaves the drive as it was)."""
    if profile not in SITES:
        raise ConfigError(f"unknown synthetic profile {profile!r}; known: {', '.join(sorted(SITES))}")
    if not (isinstance(drives, int) and 1 <= drives <= MAX_DRIVES):
        raise ConfigError(f"drives must be a whole number within 1..{MAX_DRIVES}, got {drives!r}")
    site = SITES[profile]
    rig = _rig(profile, camera_rate_hz, lidar_azimuth_step_deg, imu_grade, camera_time_offset_s)
    frame = EnuFrame(site.lat, site.lon, site.h)
    # (a new stream goes last: SeedSequence.spawn's first children do not depend on how many there are)
    names = ("route", "scene", "drive", "als", "mls", "imu", "gnss", "ins", "terraces")
    rngs = {n: np.random.default_rng(s) for n, s in zip(names, np.random.SeedSequence(seed).spawn(len(names)),
                                                        strict=True)}
    route = plan_route(length_m, rngs["route"], pitch_m=pitch_m, left_hand_traffic=site.left_hand_traffic)
    params = DriveParams.for_platform(rig.platform)
    for name, value in (("body_oscillation_deg", body_oscillation_deg), ("vibration_deg", vibration_deg)):
        if not (np.isfinite(value) and 0.0 <= value <= 2.0):
            raise ConfigError(f"{name} must be within 0..2 deg, got {value}")
    params.body_oscillation_deg, params.vibration_deg = float(body_oscillation_deg), float(vibration_deg)
    if drives == 1:
        scene = build_scene(route, rngs["scene"], margin_m=margin_m, epoch_change=epoch_change,
                            terraces=rngs["terraces"])
        motion = drive(route, scene.layout.warp, scene.layout.terrain, scene.layout.terrain_gradient, length_m,
                       rig.imu_rate_hz, START_UNIX, rngs["drive"], params)
        one = Drive(1, "seq01", route, motion, rngs, START_UNIX, Lighting(), [], drive_stats(coverage(route, length_m, params.corner_radius_m), []))
        return World(profile, site, rig, frame, route, scene, motion, rngs, [one])
    extra = [drive_rngs(seed, k) for k in range(1, drives + 1)]
    cr = params.corner_radius_m
    planned: list[tuple[Route, DriveStats, int | None, bool]] = []
    last: ConfigError | None = None
    for _ in range(12):  # a plan whose union admits no held-out regions is planned again
        planned = [(route, drive_stats(coverage(route, length_m, cr), []), None, False)]
        for k in range(2, drives + 1):
            planned.append(plan_later_route(k, [p[0] for p in planned], length_m, extra[k - 1]["route"],
                                            corner_radius_m=cr))
        try:
            covs = [coverage(p[0], length_m, cr) for p in planned]
            choose_regions(covs, CityLayout(pitch_m=route.pitch_m, street_width_m=route.street_width_m))
            break
        except ConfigError as exc:
            last = exc
    else:
        assert last is not None
        raise last
    routes = [p[0] for p in planned]
    scene = build_scene(routes, rngs["scene"], margin_m=margin_m, epoch_change=epoch_change,
                        terraces=rngs["terraces"])
    regions = choose_regions([coverage(r, length_m, cr) for r in routes], scene.layout)
    out: list[Drive] = []
    for k, (r, stats, j, back) in enumerate(planned, start=1):
        own = extra[k - 1]
        if k == 1:
            t0, light, gen = START_UNIX, Lighting(), rngs
        else:
            t0 = drive_start_unix(k, site.lon, float(own["light"].uniform(8.0, 16.5)), START_UNIX)
            light = drive_lighting(sun_direction_enu(site.lat, t0, site.lon), float(own["light"].random()))
            gen = own
        cars = park_cars(scene, own["cars"], float(own["cars"].uniform(0.25, 0.6)))
        motion = drive(r, scene.layout.warp, scene.layout.terrain, scene.layout.terrain_gradient, length_m,
                       rig.imu_rate_hz, t0, gen["drive"], params)
        out.append(Drive(k, f"seq{k:02d}", r, motion, gen, t0, light, cars, stats, j, back))
    return World(profile, site, rig, frame, route, scene, out[0].motion, rngs, out, regions)


@dataclass
class SequenceSummary:
    """What ``simulate`` wrote for one drive: its sequence, bag, span file, truth folder, start,
    duration, street sharing with the earlier drives and message counts."""

    name: str
    bag: Path
    span_file: Path
    truth_dir: Path
    start_unix: float
    duration_s: float
    shared_fraction: float
    opposite_fraction: float
    new_street_m: float
    parked_cars: int
    counts: dict[str, int] = field(default_factory=dict)


@dataclass
class SimulationSummary:
    """What ``simulate`` wrote: paths, counts and per-stage timings (s).

    ``bag``, ``span_file`` and ``duration_s`` are the first sequence's; ``sequences`` lists every
    one; ``counts`` adds the bags' message counts up. ``regions`` and ``distinct_street_m`` (the
    union of the drives' streets, centre-line metres) describe a multi-drive city."""

    out_dir: Path
    city_file: Path
    bag: Path
    span_file: Path
    tile_index: Path
    tiles: list[Path]
    truth_dir: Path
    length_m: float
    duration_s: float
    counts: dict[str, int] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    sequences: list[SequenceSummary] = field(default_factory=list)
    regions: list[Region] = field(default_factory=list)
    distinct_street_m: float = 0.0


def simulate(out_dir: Path, length_m: float = 1000.0, seed: int = 0, profile: str = "urbannav", drives: int = 1,
             **options: Any) -> SimulationSummary:
    """Simulate a city and ``drives`` drives through it (1..8, each ``length_m`` long, on its own
    day), and write everything under ``out_dir``: one bag, span file and truth folder per drive,
    sequences seq01..seqNN in city.yaml (docs/synthetic.md, "Several drives").

    Options (defaults sized for a 1 km drive in under 3 minutes on two cores):
      als_spacing_m (0.25), als_offset_enu (0, 0, 0) m: shift of the ALS georeferencing,
      epoch_change (0.0): fraction of buildings in only one epoch, camera_rate_hz (10, or the profile camera's if lower),
      lidar_azimuth_step_deg (1.0), margin_m (120): ALS and city beyond the route's blocks,
      imu_grade (None: the profile's IMU; "tactical" or "mems", ``agloc.synthetic.imu.IMU_GRADES``),
      camera_time_offset_s (0.0): the camera's clock runs this much behind the LiDAR's (a frame
      captured at LiDAR time t carries header stamp t - offset; city.yaml records it as
      ``camera.time_offset_s``, as a calibration would),
      imu_gaps, lidar_gaps (()): (start s after the drive's start, duration s) spans in which the
      bag has no IMU samples / no LiDAR sweeps (a driver that stalled; the truth keeps every stamp;
      single-drive cities only),
      gnss_outages (()): the same spans in which every GNSS fix is NO_FIX (a tunnel, a covered
      market, a receiver that lost lock; single-drive cities only),
      body_oscillation_deg (0.0): RMS roll and pitch of the body's sway at 0.1-1 Hz, deg,
      vibration_deg (0.0): RMS vibration at 8-20 Hz on each axis, deg (``DriveParams``),
      pitch_m (from the length): block pitch, tile_m (250), sequence ("seq01"; single-drive cities),
      render_workers (auto: up to 2 processes when there are 200 frames or more, else 0 = render
      in this process; the images are the same bytes either way),
      progress (callable(stage, done, total); a multi-drive city's per-drive stages are named
      "lidar seqNN", "camera seqNN").
    """
    known = {"als_spacing_m", "als_offset_enu", "epoch_change", "camera_rate_hz", "lidar_azimuth_step_deg",
             "margin_m", "pitch_m", "tile_m", "sequence", "progress", "render_workers", "imu_grade",
             "camera_time_offset_s", "imu_gaps", "lidar_gaps", "gnss_outages", "body_oscillation_deg",
             "vibration_deg"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ConfigError(f"simulate: unknown option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    if not (isinstance(drives, int) and 1 <= drives <= MAX_DRIVES):
        raise ConfigError(f"drives must be a whole number within 1..{MAX_DRIVES}, got {drives!r}")
    if drives > 1:
        given = sorted(k for k in ("sequence", "imu_gaps", "lidar_gaps", "gnss_outages") if options.get(k))
        if given:
            raise ConfigError(f"simulate: {', '.join(given)} apply to a single-drive city only; with drives={drives} "
                              "the sequences are seq01..seqNN and no drive has gaps")
    spacing = float(options.get("als_spacing_m", 0.25))
    if not 0.1 <= spacing <= 0.5:
        raise ConfigError(f"als_spacing_m must be within 0.1..0.5 m, got {spacing}")
    offset = tuple(float(v) for v in options.get("als_offset_enu", (0.0, 0.0, 0.0)))
    if len(offset) != 3:
        raise ConfigError(f"als_offset_enu needs 3 values (east, north, up metres), got {offset}")
    epoch_change = float(options.get("epoch_change", 0.0))
    camera_rate = options.get("camera_rate_hz")
    camera_rate = None if camera_rate is None else float(camera_rate)
    az_step = float(options.get("lidar_azimuth_step_deg", 1.0))
    margin = float(options.get("margin_m", 120.0))
    tile_m = float(options.get("tile_m", 250.0))
    seq = str(options.get("sequence", "seq01"))
    progress: Progress = options.get("progress") or (lambda stage, done, total: None)
    gaps = {k: _spans(options.get(k, ()), k) for k in ("imu_gaps", "lidar_gaps")}
    if options.get("gnss_outages"):  # only when given: truth/<seq>/gaps.yaml keeps its bytes without
        gaps["gnss_outages"] = _spans(options["gnss_outages"], "gnss_outages")

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + now - clock
        clock = now

    progress("scene", 0, 1)
    grade = options.get("imu_grade")
    w = make_world(length_m, seed, profile, camera_rate_hz=camera_rate, lidar_azimuth_step_deg=az_step,
                   pitch_m=options.get("pitch_m"), margin_m=margin, epoch_change=epoch_change,
                   imu_grade=None if grade is None else str(grade),
                   camera_time_offset_s=float(options.get("camera_time_offset_s", 0.0)), drives=drives,
                   body_oscillation_deg=float(options.get("body_oscillation_deg", 0.0)),
                   vibration_deg=float(options.get("vibration_deg", 0.0)))
    if drives == 1:
        w.drives[0].sequence = seq
    site, rig, frame, scene = w.site, w.rig, w.frame, w.scene
    r_als = w.rngs["als"]
    mesh_base = scene.mesh("mls")
    mesh_als = scene.mesh("als")
    progress("scene", 1, 1)
    lap("scene")
    render_workers = options.get("render_workers")
    raw_image = rig.camera_msgtype == "sensor_msgs/msg/Image"

    def camera_of(d: Drive, mesh: SceneMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray, FrameSource]:
        """The drive's frame capture times, header stamps, poses, and its frame source (rendering
        starts in worker processes as soon as it is made)."""
        t_first, t_last = float(d.motion.stamps[0]), float(d.motion.stamps[-1])
        # frames are captured at cam_capture (LiDAR/IMU clock) and stamped on the camera's own clock
        cam_capture = np.arange(t_first + 0.033, t_last - 1e-3, 1.0 / rig.camera_rate_hz)
        cam_stamps = cam_capture - rig.camera_time_offset_s
        T_lidar_cam = np.linalg.inv(rig.T_cam_lidar)
        cam_poses = PoseSampler(d.motion, rig.T_imu_lidar @ T_lidar_cam).poses(cam_capture)
        workers = render_workers
        if workers is None:
            workers = min(2, os.cpu_count() or 1) if len(cam_stamps) >= 200 else 0
        frames = FrameSource(mesh, scene.layout, rig.camera, cam_poses, encoding="rgb" if raw_image else "jpeg",
                             workers=int(workers), lighting=d.lighting)
        return cam_capture, cam_stamps, cam_poses, frames

    def mesh_of(d: Drive) -> SceneMesh:
        return with_parked_cars(mesh_base, scene.layout, d.cars)

    # the camera frames render in worker processes from here on, while the ALS is scanned and the
    # LiDAR simulated in this one (the frames are the dearest part of the simulation)
    first_mesh = mesh_of(w.drives[0])
    first_camera = camera_of(w.drives[0], first_mesh)
    try:
        progress("als", 0, 1)
        als = scan_als(mesh_als, scene.extent, r_als, AlsParams(spacing_m=spacing))
        lap("als_scan")
        tiles = write_als_tiles(als, frame, site.crs, out / "als", tile_m=tile_m, offset_enu=offset,
                                survey_date=_dt.date(2020, 11, 16), progress=lambda d, t: progress("als", d, t))
        lap("als_tiles")
        n_als = len(als)
        del als
        truth_dir = out / "truth"
        seqs: list[SequenceSummary] = []
        seen = np.zeros(len(scene.checkpoint_candidates), dtype=bool)
        for d in w.drives:
            mesh = first_mesh if d.index == 1 else mesh_of(d)
            cam = first_camera if d.index == 1 else camera_of(d, mesh)
            try:
                summary, lidar_positions, truth_args = _write_drive(
                    out, w, d, mesh, cam, gaps if drives == 1 else {k: [] for k in gaps}, progress,
                    "" if drives == 1 else f" {d.sequence}", lap)
            finally:
                cam[3].close()
            seqs.append(summary)
            if drives == 1:
                from agloc.synthetic.truth import write_truth

                write_truth(truth_dir, d.sequence, **truth_args, T_cam_lidar=rig.T_cam_lidar,
                            T_imu_lidar=rig.T_imu_lidar, lever_arm_m=rig.lever_arm_m, scene=scene, mesh=mesh,
                            als_offset_enu=offset, profile=profile, seed=seed, length_m=length_m,
                            camera_time_offset_s=rig.camera_time_offset_s,
                            imu_grade=None if grade is None else str(grade))
            else:
                from agloc.synthetic.truth import visible_checkpoint_mask, write_sequence_truth

                write_sequence_truth(truth_dir, d.sequence, **truth_args)
                seen |= visible_checkpoint_mask(scene, mesh, lidar_positions)
                _write_drive_truth(truth_dir, d, summary)
            _write_gaps(truth_dir / d.sequence / "gaps.yaml", float(d.motion.stamps[0]),
                        gaps if drives == 1 else {k: [] for k in gaps})
            lap("truth")
        city_file = out / "city.yaml"
        distinct = 0.0
        if drives == 1:
            _write_city(city_file, profile, site, rig, seqs[0].name, spacing, seqs[0].bag, seqs[0].span_file)
        else:
            cps = [cp for cp, s in zip(scene.checkpoint_candidates, seen, strict=True) if s]
            distinct = _write_city_truth_files(truth_dir, w, seqs, cps, offset, seed, length_m, grade)
            _write_city(city_file, profile, site, rig, seqs[0].name, spacing, seqs[0].bag, seqs[0].span_file,
                        sequences=seqs, regions=w.regions)
        lap("truth_city")
        counts: dict[str, int] = {}
        for sq in seqs:
            for key, v in sq.counts.items():
                counts[key] = counts.get(key, 0) + v
        counts = {**counts, "als_points": n_als, "tiles": len(tiles)}
        return SimulationSummary(out, city_file, seqs[0].bag, seqs[0].span_file, out / "als" / "index.geojson",
                                 [t.path for t in tiles], truth_dir, length_m, seqs[0].duration_s, counts, timings,
                                 seqs, list(w.regions), distinct)
    finally:
        first_camera[3].close()


def _write_drive(out: Path, w: World, d: Drive, mesh_mls: SceneMesh,
                 cam: tuple[np.ndarray, np.ndarray, np.ndarray, FrameSource],
                 gaps: dict[str, list[tuple[float, float]]], progress: Progress, suffix: str,
                 lap: Callable[[str], None]) -> tuple[SequenceSummary, np.ndarray, dict[str, Any]]:
    """One drive's bag and span file; returns its summary, its LiDAR positions (N, 3) and the
    arguments of its truth files."""
    site, rig, frame, motion = w.site, w.rig, w.frame, d.motion
    r_mls, r_imu, r_gnss, r_ins = (d.rngs[k] for k in ("mls", "imu", "gnss", "ins"))
    cam_capture, cam_stamps, cam_poses, frames = cam
    t_first, t_last = float(motion.stamps[0]), float(motion.stamps[-1])
    raw_image = rig.camera_msgtype == "sensor_msgs/msg/Image"
    seq = d.sequence

    # sensor stamps: LiDAR sweeps start at 10 Hz, camera frames and GNSS fixes on their own clocks
    period = 1.0 / rig.lidar.rate_hz
    lidar_stamps = np.arange(t_first + 0.05, t_last - period - 1e-3, period)
    lidar_sent = lidar_stamps[~_in_spans(lidar_stamps - t_first, gaps["lidar_gaps"])]
    imu_sent = ~_in_spans(motion.stamps - t_first, gaps["imu_gaps"])
    gnss_stamps = np.arange(np.ceil(t_first), t_last - 1e-3, 1.0 / rig.gnss_rate_hz)
    imu_sampler = PoseSampler(motion)
    lidar_sampler = PoseSampler(motion, rig.T_imu_lidar)

    imu = simulate_imu(motion, rig.imu_noise, r_imu)
    T_gnss = imu_sampler.poses(gnss_stamps)
    antenna = T_gnss[:, :3, :3] @ np.asarray(rig.lever_arm_m) + T_gnss[:, :3, 3]
    fixes = simulate_gnss(mesh_mls, gnss_stamps, antenna, frame, r_gnss)
    outage = _in_spans(gnss_stamps - t_first, gaps.get("gnss_outages", []))
    if outage.any():
        fixes.status[outage] = STATUS_NO_FIX
        fixes.lat[outage] = fixes.lon[outage] = fixes.h[outage] = np.nan
    ins_stamps = gnss_stamps
    vel_ins = np.column_stack([np.interp(ins_stamps, motion.stamps, motion.vel_map[:, k]) for k in range(3)])
    ins = simulate_ins(mesh_mls, ins_stamps, imu_sampler.poses(ins_stamps), vel_ins, frame, r_ins)
    lap("imu_gnss")

    fac = MessageFactory()
    topics: dict[str, str] = {rig.lidar_topic: rig.lidar_msgtype, rig.imu_topic: "sensor_msgs/msg/Imu",
                              rig.gnss_topic: "sensor_msgs/msg/NavSatFix", rig.camera_topic: rig.camera_msgtype}
    if rig.inspvax_topic:
        topics[rig.inspvax_topic] = "novatel_msgs/msg/INSPVAX"

    def imu_stream() -> Iterator[tuple[int, str, bytes]]:
        nz = rig.imu_noise
        acc_var = (nz.accel_noise_density**2) * rig.imu_rate_hz
        gyro_var = (nz.gyro_noise_density**2) * rig.imu_rate_hz
        sent = np.flatnonzero(imu_sent)
        for k0 in range(0, len(sent), 4096):
            sl = sent[k0:k0 + 4096]
            msgs = fac.imu_batch(imu.stamps[sl], "imu_link", imu.acc[sl], imu.gyro[sl], acc_var, gyro_var)
            for t, data in zip(imu.stamps[sl], msgs, strict=True):
                yield _ns(float(t)), rig.imu_topic, data

    def gnss_stream() -> Iterator[tuple[int, str, bytes]]:
        for k in range(len(fixes.stamps)):
            t = float(fixes.stamps[k])
            yield _ns(t), rig.gnss_topic, fac.navsatfix(t, "gps", fixes.lat[k], fixes.lon[k], fixes.h[k],
                                                         fixes.cov_enu[k], int(fixes.status[k]))

    def ins_stream() -> Iterator[tuple[int, str, bytes]]:
        s = ins.solution
        assert s.vel_enu is not None and s.std_enu is not None and rig.inspvax_topic is not None
        for k in range(len(s)):
            t = float(s.stamps[k])
            yield _ns(t), rig.inspvax_topic, fac.inspvax(t, "novatel", s.lat[k], s.lon[k], s.h[k],
                                                         site.undulation_m, s.vel_enu[k], s.rpy_deg[k], s.std_enu[k])

    n_points = [0]

    def lidar_stream() -> Iterator[tuple[int, str, bytes]]:
        for k, sw in enumerate(simulate_sweeps(mesh_mls, lidar_sampler, lidar_sent, rig.lidar, r_mls)):
            n_points[0] += len(sw.points_lidar)
            if rig.lidar_msgtype == "sensor_msgs/msg/PointCloud2":
                cols: dict[str, np.ndarray] = {"x": sw.points_lidar[:, 0], "y": sw.points_lidar[:, 1],
                                               "z": sw.points_lidar[:, 2], "intensity": sw.intensity,
                                               "ring": sw.ring.astype(np.uint16)}
                if rig.lidar_time_relative:
                    cols[rig.lidar_time_field] = (sw.time_offset / rig.lidar_time_scale).astype(np.float32)
                else:
                    cols[rig.lidar_time_field] = ((sw.stamp + sw.time_offset) / rig.lidar_time_scale)
                data = fac.pointcloud2(sw.stamp, rig.lidar_frame, cols)
            else:
                data = fac.livox(sw.stamp, rig.lidar_frame, sw.points_lidar,
                                 np.round(sw.time_offset / rig.lidar_time_scale).astype(np.uint32),
                                 np.clip(sw.intensity, 0, 255).astype(np.uint8), sw.ring.astype(np.uint8))
            progress("lidar" + suffix, k + 1, len(lidar_sent))
            yield _ns(sw.stamp), rig.lidar_topic, data

    def camera_stream() -> Iterator[tuple[int, str, bytes]]:
        for k, (t, image) in enumerate(zip(cam_stamps, frames, strict=True)):
            if raw_image:
                assert isinstance(image, np.ndarray)
                data = fac.image(float(t), "camera", image)
            else:
                data = fac.compressed_image(float(t), "camera", image)
            progress("camera" + suffix, k + 1, len(cam_stamps))
            yield _ns(float(t)), rig.camera_topic, data

    streams: list[Stream] = [imu_stream(), gnss_stream(), lidar_stream(), camera_stream()]
    if rig.inspvax_topic:
        streams.append(ins_stream())
    bag = out / "bags" / f"{seq}.bag"
    counts = write_bag(bag, topics, streams, fac)
    lap("bag")

    from agloc.io.span import write_span_file

    span = out / "bags" / f"{seq}_span.txt"
    write_span_file(span, ins.solution)
    lidar_poses = lidar_sampler.poses(lidar_stamps)
    truth_args: dict[str, Any] = {"motion": motion, "imu": imu, "lidar_stamps": lidar_stamps,
                                  "lidar_poses": lidar_poses, "cam_stamps": cam_stamps, "cam_poses": cam_poses,
                                  "gnss": fixes, "ins": ins}
    summary = SequenceSummary(seq, bag, span, out / "truth" / seq, t_first, motion.duration_s,
                              d.stats.shared_fraction, d.stats.opposite_fraction, d.stats.new_m, len(d.cars),
                              {**counts, "lidar_points": n_points[0]})
    return summary, lidar_poses[:, :3, 3], truth_args


def _write_gaps(path: Path, t_first: float, gaps: dict[str, list[tuple[float, float]]]) -> None:
    import yaml

    write_text(path, yaml.safe_dump({k: [[t_first + a, t_first + a + b] for a, b in v] for k, v in gaps.items()}))


def _write_drive_truth(truth_dir: Path, d: Drive, summary: SequenceSummary) -> None:
    """``truth/<seq>/drive.yaml`` of a multi-drive city: the drive's day, light, parked cars,
    planned route and how its streets relate to the earlier drives'."""
    import yaml

    doc = {"sequence": d.sequence, "drive": d.index, "start_unix": float(d.start_unix),
           "start_utc": _dt.datetime.fromtimestamp(d.start_unix, _dt.UTC).isoformat(),
           "duration_s": float(summary.duration_s),
           "lighting": {"sun_enu": [round(float(v), 6) for v in d.lighting.sun], "diffuse": float(d.lighting.diffuse),
                        "ambient": float(d.lighting.ambient)},
           "parked_cars": [[c.id, *(round(float(v), 3) for v in c.box), round(c.base_z, 3), round(c.height_m, 3)]
                           for c in d.cars],
           "route_nodes": d.route.nodes.tolist(), "route_start_frac": float(d.route.start_frac),
           "shared_fraction": round(d.stats.shared_fraction, 4), "opposite_fraction": round(d.stats.opposite_fraction, 4),
           "new_street_m": round(d.stats.new_m, 1), "shares_stretch_of_drive": d.shares_with,
           "stretch_backwards": d.backwards,
           "stops": [[float(t), float(dw)] for t, dw in d.motion.stops]}
    write_text(truth_dir / d.sequence / "drive.yaml", yaml.safe_dump(doc, sort_keys=False, default_flow_style=None,
                                                                      width=110))


def _write_city_truth_files(truth_dir: Path, w: World, seqs: list[SequenceSummary],
                            checkpoints: list[tuple[str, np.ndarray]], offset: tuple[float, ...], seed: int,
                            length_m: float, grade: Any) -> float:
    """The shared truth files of a multi-drive city and ``truth/drives.yaml`` (the drives' streets
    and the held-out regions); returns the distinct street length, m."""
    import yaml

    from agloc.synthetic.truth import README, README_DRIVES, scene_document, write_city_truth

    cr = DriveParams.for_platform(w.rig.platform).corner_radius_m
    covs = [coverage(d.route, length_m, cr) for d in w.drives]
    distinct = float(len(np.unique(np.concatenate([c.key for c in covs]))) * covs[0].bin_m)
    doc = scene_document(w.scene, {"seed": seed, "length_m": float(length_m), "drives": len(w.drives)},
                         {"sequences": {s.name: {"start_unix": s.start_unix, "duration_s": s.duration_s}
                                        for s in seqs}})
    rig = w.rig
    write_city_truth(truth_dir, T_cam_lidar=rig.T_cam_lidar, T_imu_lidar=rig.T_imu_lidar,
                     lever_arm_m=rig.lever_arm_m, checkpoints=checkpoints,
                     als_offset_enu=(float(offset[0]), float(offset[1]), float(offset[2])), profile=w.profile,
                     scene_doc=doc, camera_time_offset_s=rig.camera_time_offset_s,
                     imu_grade=None if grade is None else str(grade), readme=README + README_DRIVES)
    drives_doc = {
        "distinct_street_m": round(distinct, 1),
        "drives": [{"sequence": s.name, "length_m": float(length_m), "shared_fraction": round(s.shared_fraction, 4),
                    "opposite_fraction": round(s.opposite_fraction, 4), "new_street_m": round(s.new_street_m, 1),
                    "parked_cars": s.parked_cars} for s in seqs],
        "regions": [{**r.document(), "box_grid_m": [round(v, 2) for v in r.box_uv], "street_m": round(r.street_m, 1),
                     "fraction": round(r.fraction, 4), "drive_m": {f"seq{k:02d}": round(v, 1) for k, v in r.drive_m.items()},
                     "opposite_m": round(r.opposite_m, 1)} for r in w.regions],
    }
    write_text(truth_dir / "drives.yaml", yaml.safe_dump(drives_doc, sort_keys=False, default_flow_style=None,
                                                          width=110))
    return distinct


def _spans(value: Any, name: str) -> list[tuple[float, float]]:
    """``[(start_s, duration_s), ...]`` checked: finite, start >= 0, duration > 0."""
    try:
        spans = [(float(a), float(b)) for a, b in value]
    except (TypeError, ValueError):
        raise ConfigError(f"{name} needs (start_s, duration_s) pairs, got {value!r}") from None
    for a, b in spans:
        if not (np.isfinite(a) and np.isfinite(b) and a >= 0 and b > 0):
            raise ConfigError(f"{name}: span ({a}, {b}) needs a start >= 0 s and a duration > 0 s")
    return spans


def _in_spans(t_rel: np.ndarray, spans: list[tuple[float, float]]) -> np.ndarray:
    """(N,) bool: which of the times (s after the drive's start) fall inside one of the spans."""
    out = np.zeros(len(t_rel), dtype=bool)
    for a, b in spans:
        out |= (t_rel >= a) & (t_rel < a + b)
    return out


def city_document(profile: str, site: CitySite, rig: _Rig, seq: str, spacing: float, bag_rel: str,
                  span_rel: str, *, sequences: list[tuple[str, str, str]] | None = None,
                  regions: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The city file as a dict: the profile plus overrides for what the simulator really produced.

    A single-drive city has the one sequence ``seq``; a multi-drive city gives ``sequences``
    (name, bag, span file; every one ``split: train``) and its held-out ``regions``
    (``processing.splits.regions``)."""
    cam = rig.camera
    nz = rig.imu_noise
    sensors: dict[str, Any] = {
        "profile": profile,
        "lidar": {"rate_hz": rig.lidar.rate_hz, "max_range_m": rig.lidar.max_range_m,
                  "min_range_m": rig.lidar.min_range_m},
        "imu": {"rate_hz": rig.imu_rate_hz, "accel_noise_density": nz.accel_noise_density,
                "gyro_noise_density": nz.gyro_noise_density, "accel_bias_random_walk": nz.accel_bias_random_walk,
                "gyro_bias_random_walk": nz.gyro_bias_random_walk, "gravity_m_s2": nz.gravity_m_s2},
        "gnss": {"source": "fix", "topic": rig.gnss_topic, "rate_hz": rig.gnss_rate_hz},
        "camera": {"rate_hz": rig.camera_rate_hz, "width": cam.width, "height": cam.height, "fx": cam.fx,
                   "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "distortion_model": "plumb_bob",
                   "distortion": list(cam.distortion), "downscale": rig.camera_downscale,
                   "time_offset_s": rig.camera_time_offset_s},
        "T_cam_lidar": np.round(rig.T_cam_lidar, 12).tolist(),
        "T_imu_lidar": np.round(rig.T_imu_lidar, 12).tolist(),
        "gnss_lever_arm_m": list(rig.lever_arm_m),
    }
    doc: dict[str, Any] = {
        "name": "synthetic",
        "crs": site.crs,
        "enu_origin": {"lat": site.lat, "lon": site.lon, "h": site.h},
        "als": {"tile_index": "als/index.geojson", "buffer_m": 100.0, "point_spacing_m": spacing,
                "allowed_schemes": ["file", "https", "s3"]},
        "sensors": sensors,
        "sequences": [{"name": seq, "bag": bag_rel, "span_file": span_rel, "split": "test"}],
    }
    if sequences is not None:
        doc["sequences"] = [{"name": n, "bag": b, "span_file": sp, "split": "train"} for n, b, sp in sequences]
    if regions is not None:
        doc["processing"] = {"splits": {"regions": regions}}
    # a simulated city is the project's own data, under the project's licence (pyproject.toml)
    doc["als"].update(source="agloc synth (simulated ALS survey)", license=dict(SYNTHETIC_LICENSE))
    for s in doc["sequences"]:
        s.update(source="agloc synth (simulated drive)", license=dict(SYNTHETIC_LICENSE))
    return doc


SYNTHETIC_LICENSE = {"id": "BSD-3-Clause", "name": "agloc's licence (BSD 3-Clause): the synthetic city is simulated "
                     "by agloc and holds no third-party data", "url": "https://spdx.org/licenses/BSD-3-Clause.html",
                     "attribution": "Simulated by agloc (agloc synth)"}
"""The licence the synthetic city file gives its ALS and its drives."""


def _write_city(path: Path, profile: str, site: CitySite, rig: _Rig, seq: str, spacing: float, bag: Path,
                span: Path, *, sequences: list[SequenceSummary] | None = None,
                regions: list[Region] | None = None) -> None:
    import yaml

    from agloc.config import city_from_dict

    def rel(p: Path) -> str:
        return p.relative_to(path.parent).as_posix()

    doc = city_document(profile, site, rig, seq, spacing, rel(bag), rel(span),
                        sequences=None if sequences is None else [(s.name, rel(s.bag), rel(s.span_file))
                                                                  for s in sequences],
                        regions=None if regions is None else [r.document() for r in regions])
    city_from_dict(doc, where=str(path))  # what we write must load
    text = ("# Synthetic city written by `agloc synth` (agloc.synthetic). The truth/ folder beside this\n"
            "# file holds the true poses; nothing in the build reads it.\n"
            + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=110))
    write_text(path, text)
