"""Built-in sensor profiles: the topics, message types and calibrations of the real datasets.

A city file can start from one of these with ``sensors: {profile: urbannav, ...overrides}``.
Values come from the datasets' published descriptions; the extrinsics of a real sequence must
come from that dataset's calibration files and are set in the city file.
"""

from __future__ import annotations

import numpy as np

from agloc.sensors.models import (
    CameraSensor,
    GnssSensor,
    ImuSensor,
    LidarSensor,
    ReferenceTrajectory,
    SensorProfile,
)

# Rotation of a forward-looking camera (z forward, x right, y down) from a LiDAR with x forward,
# y left, z up, and the camera mounted 0.1 m above and 0.3 m ahead of the LiDAR origin.
_T_CAM_LIDAR_FORWARD = [
    [0.0, -1.0, 0.0, 0.0],
    [0.0, 0.0, -1.0, 0.1],
    [1.0, 0.0, 0.0, -0.3],
    [0.0, 0.0, 0.0, 1.0],
]

URBANNAV = SensorProfile(
    name="urbannav",
    platform="vehicle",
    lidar=LidarSensor(topic="/velodyne_points", model="HDL-32E", rate_hz=10.0, rings=32,
                      time_field="time", time_relative=True),
    imu=ImuSensor(topic="/imu/data", rate_hz=400.0),
    gnss=GnssSensor(source="inspvax", rate_hz=1.0),
    camera=CameraSensor(topic="/zed2/camera/left/image_raw", msgtype="sensor_msgs/msg/Image",
                        rate_hz=15.0, width=672, height=376, fx=264.0, fy=264.0, cx=336.0, cy=188.0,
                        downscale=1.0),
    reference=ReferenceTrajectory(inspvax_topic="/novatel_data/inspvax"),
    T_cam_lidar=_T_CAM_LIDAR_FORWARD,
    gnss_lever_arm_m=[0.0, 0.0, 1.0],
)

# UrbanLoco California cam0 (front camera), from calibration_CA/calibration_CA.txt of the
# UrbanLoco repository: the file's "Extrinsic [to LIDAR]" maps camera points into the LiDAR frame
# (camera z lands on LiDAR x forward), so T_cam_lidar below is its inverse.
_URBANLOCO_CA_T_LIDAR_CAM0 = np.array([
    [-4.7324731432882849e-03, 1.2489446573634877e-02, 9.9991080473321836e-01, 1.8499563388803192e-01],
    [-9.9990518155032682e-01, -1.2990043852130206e-02, -4.5701935984787667e-03, -2.4227446820327757e-02],
    [1.2931806012923930e-02, -9.9983762305936663e-01, 1.2549737377333781e-02, -3.3589470159409335e-01],
    [0.0, 0.0, 0.0, 1.0],
])


def _inverse_rigid(T: np.ndarray) -> list[list[float]]:
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return [[float(v) for v in row] for row in inv]


URBANLOCO = SensorProfile(
    name="urbanloco",
    platform="vehicle",
    lidar=LidarSensor(topic="/rslidar_points", model="RS-LiDAR-32", rate_hz=10.0, rings=32,
                      time_field="timestamp", time_relative=False),
    imu=ImuSensor(topic="/imu_raw", rate_hz=100.0),
    gnss=GnssSensor(source="fix", topic="/ublox_node/fix", rate_hz=1.0),
    camera=CameraSensor(topic="/camera_array/cam0/image_raw/compressed",
                        msgtype="sensor_msgs/msg/CompressedImage", rate_hz=10.0, width=1024, height=768,
                        fx=928.73763988079941, fy=934.60779548808728, cx=519.84632940552206,
                        cy=369.66811314970727,
                        distortion=[-0.30451652061637519, 0.038894492749157322, 0.0010517466490567872,
                                    -0.00055095449411338973, 0.17054732639063463],
                        downscale=0.25),
    reference=ReferenceTrajectory(inspvax_topic="/novatel_data/inspvax"),
    T_cam_lidar=_inverse_rigid(_URBANLOCO_CA_T_LIDAR_CAM0),
    gnss_lever_arm_m=[0.0, 0.0, 1.2],
)

HELMET = SensorProfile(
    name="helmet",
    platform="helmet",
    lidar=LidarSensor(topic="/livox/lidar", msgtype="livox_ros_driver2/msg/CustomMsg", model="Mid360",
                      rate_hz=10.0, rings=4, max_range_m=70.0, min_range_m=0.5,
                      time_field="offset_time", time_scale=1e-9, time_relative=True),
    imu=ImuSensor(topic="/livox/imu", rate_hz=200.0, accel_noise_density=4.0e-3,
                  gyro_noise_density=3.0e-4),
    gnss=GnssSensor(source="fix", topic="/gnss/fix", rate_hz=1.0),
    camera=CameraSensor(topic="/camera/image/compressed", msgtype="sensor_msgs/msg/CompressedImage",
                        rate_hz=10.0, width=1440, height=1080, fx=1000.0, fy=1000.0, cx=720.0, cy=540.0,
                        downscale=0.5),
    reference=ReferenceTrajectory(),
    T_cam_lidar=_T_CAM_LIDAR_FORWARD,
    gnss_lever_arm_m=[0.0, 0.0, 0.25],
)

PROFILES: dict[str, SensorProfile] = {p.name: p for p in (URBANNAV, URBANLOCO, HELMET)}
"""Registry of built-in profiles by name."""

PLATFORM_PROCESSING: dict[str, dict[str, dict[str, float]]] = {
    "vehicle": {},
    "helmet": {"graph": {"odometry_information_scale": 64.0, "aerial_information_scale": 0.25,
                         "odometry_rotation_information_scale": 2.5, "odometry_translation_information_scale": 0.18,
                         "aerial_rotation_information_scale": 1.0, "aerial_shared_sigma_horizontal_m": 0.0015,
                         "aerial_shared_sigma_height_m": 0.001}},
}
"""Processing defaults that depend on what carries the sensors (``sensors.platform``), by section of
``processing``; a city file's own value for a field always wins (``agloc.config.CityConfig``).

Why the helmet differs, measured against the truth of the synthetic cities of
``benchmarks/bench_accuracy.py`` (README, "Accuracy across platforms"): a walker at 1.3 m/s gives
the odometry ~8 sweeps per 1 m keyframe, each moving 0.13 m, against ~2.5 sweeps of 0.44 m on a
vehicle at 4.4 m/s, so the scan-to-map registration works against a denser local map with less
motion inside each sweep. Over 1 to 50 keyframes the helmet odometry's relative-pose error is
0.06-0.23 (median ~0.1) of the graph's model of it (``OdometryParams.min_sigma_translation_m`` /
``min_sigma_rotation_deg`` on the GICP Hessian's shape, plus the scan-to-map drift share), at every
lag, on the 200 m and 600 m walks; a vehicle's is 0.1-0.75 at one keyframe and 0.4-1.5 at 50 (the
model is right where the graph needs it). ``odometry_information_scale`` 64 puts the helmet's
odometry sigmas at 1/8 of the model. The ALS priors err like a vehicle's (600 m walk: 10.5 / 8.1 mm
per horizontal axis, neighbouring priors correlated 0.45-0.59; vehicles 9-12.9 mm, 0.25-0.61), but
with an odometry that holds the walk rigid the position sigma is the ALS priors' alone: one by one
their registration information fits their errors at a scale of 0.67, which shrunk for the
correlation between priors (/ (1 + 2 x the summed lag correlations, 0.5-0.85)) is 0.25-0.35; 0.25
was picked on the 600 m walk (0.2: 99.8 % of its image positions within 2 sigma, 0.25: 97.8 %,
0.3: 93.1 %). On a vehicle the aerial scale 0.12 also absorbs the odometry drift its model
under-states at 50 keyframes.

The correlated model's shared ALS error (``aerial_shared_sigma_*``) was 3 mm per horizontal axis and
1 mm in height on a helmet (1.5 mm horizontal since, below), against a vehicle's 10 / 3 mm (5 / 3 mm since 2026-12-24): since the registration refuses matches to
surfaces facing away from the scanner (d31eb9c) the calibration walks' image positions erred 0.39 of
their released sigmas (RMS; 100 % within 2 sigma), the hold-out walks' 0.51; chosen on the two
calibration walks' image errors (``benchmarks/bench_accuracy.py --calibration --regraph``; 5 / 1.5 mm:
0.58, 3 / 1 mm: 0.69, 2 / 1 mm: 0.75, their mean error 3.3 -> 3.4 -> 3.5 -> 3.5 mm; what is left of
the width is the priors' own information, whose scale costs accuracy: own x4 0.86, 3.7 mm). The shared
rotation sigmas stay the vehicle's (3 / 8 mdeg moved the walks' rotation RMS 0.53 -> 0.66 only).

The helmet's ``odometry_rotation_information_scale`` is 2.5: the 0.31 fitted by maximum likelihood to the walks'
keyframe edges left the calibration walks' image rotations at 0.55 / 0.71 of their released sigmas (RMS,
tactical / MEMS, after the MEMS rates were denoised) because the images' rotation sigma also carries the scans'
odometry error (``image_rotation_covariance``'s part 2, from the same scale). Grid on those two walks
(``--calibration --regraph``): 0.31: 0.55 / 0.71 (pooled 0.63, 99.1 % within 2 sigma), 0.62: 0.72, 1.24: 0.77, 2.5:
0.69 / 0.92 (0.81, 98.0 %), 5: 0.83; rotation mean 0.0047 -> 0.0046 deg, positions unchanged.

With that scale the shared ALS error went from 3 to 1.5 mm per horizontal axis (height 1 mm kept): on the two
calibration walks (``--regraph``) 3 mm: position RMS error / sigma 0.61, rotation 0.81 (98.0 % within 2 sigma);
2 mm: 0.66 / 0.88; 1.5 mm: 0.69 / 0.92 (98.0 %); 1 mm: 0.72 / 0.97; 1.5 mm with 0.5 mm in height 0.70 / 0.93;
with the priors' own information x 1.5 0.76 / 0.96 but the position mean 3.0 -> 3.1 mm. Accuracy is the same at
every value (position 2.9 / 3.1 mm, rotation 0.0046 deg). What keeps the walks' position sigmas wide is the
priors' own information, whose scale costs accuracy.
"""


MEMS_GYRO_DENSITY = 5.0e-4
"""rad/s/sqrt(Hz): a gyro noisier than this is a MEMS one (``imu_grade``): the simulator's MEMS grade has
2e-3, its tactical grade 1.7e-4, the helmet's Mid-360 IMU 3e-4 (``agloc.synthetic.imu.IMU_GRADES``)."""

IMU_GRADE_PROCESSING: dict[str, dict[str, dict[str, float | bool]]] = {
    "tactical": {},
    "mems": {"odometry": {"gyro_denoise": True},
             "graph": {"image_gyro_denoise": True}},
}
"""Processing defaults that depend on the IMU's grade (``imu_grade`` of ``sensors.imu.gyro_noise_density``), by
section of ``processing``; a city file's own value always wins (``agloc.config.CityConfig``).

``gyro_denoise`` (odometry) and ``image_gyro_denoise`` (graph): a MEMS gyro's rates with its white noise taken
out where the motion is weaker than it (``agloc.sensors.gyro_denoise``: a Wiener gain per frequency and time from
the record's own spectrum and the datasheet's density), for the deskewing and for the image poses between scans
(which then go through the IMU, ``image_poses`` ``auto``); the graph's IMU factors keep the raw rates. Before,
a MEMS gyro's deskewing took a quadratic fitted over 0.3 s (which averages the noise away but also the 8-20 Hz
vibration, leaving every sweep bent by it) and its image poses a cubic through the 10 Hz scans (which cannot
follow the vibration either). Chosen on the calibration drives of ``benchmarks/bench_accuracy.py``
(docs/accuracy.md): with the true scan poses as anchors the rotation at the images of the vibrating urbannav
MEMS drive errs 0.0434 deg mean through a cubic, 0.0229 through the raw rates, 0.0140 through the denoised ones;
built end to end, the five MEMS drives' rotation means 0.0408 / 0.0349 / 0.0256 / 0.0195 / 0.0049 (helmet) ->
0.0220 / 0.0219 / 0.0235 / 0.0170 / 0.0055 deg, position means unchanged or lower. On the tactical drives the
denoising changed nothing that stands out of the builds' scatter (rotation 0.0172 -> 0.0180, 0.0165 -> 0.0163,
0.0143 -> 0.0143, 0.0039 -> 0.0036 deg; the vibrating drive's position 0.0062 -> 0.0077 m), so a tactical gyro
keeps its raw rates.

``odometry_rotation_information_scale`` (the field's default, 2.7, was fitted by maximum likelihood to the
calibration vehicles' keyframe edges against the truth with a tactical gyro's raw rates): with the denoised rates
a MEMS drive's sweeps are deskewed about as well, and the grade's former 0.65 (fitted for the 0.3 s fit) left its
image rotation sigmas 1.6 times too wide (the four vehicle MEMS calibration drives' RMS error / sigma 0.64 at
0.65, 0.79 at 1.3, 1.00 at 2.6; 0.96 and 97.5 % within 2 sigma at 2.7), so MEMS takes the default (4.0 since the
calibration drives' LiDAR has the simulator's 1 deg azimuth step, for both grades). The helmet's (2.5, its
platform's) wins on a helmet."""


def imu_grade(gyro_noise_density: float) -> str:
    """``"mems"`` for a gyro noisier than ``MEMS_GYRO_DENSITY`` rad/s/sqrt(Hz), else ``"tactical"``."""
    return "mems" if gyro_noise_density > MEMS_GYRO_DENSITY else "tactical"


def get_profile(name: str) -> SensorProfile:
    """A copy of a built-in profile, so callers may modify it freely."""
    from agloc.errors import ConfigError

    if name not in PROFILES:
        raise ConfigError(f"unknown sensor profile {name!r}; known: {', '.join(sorted(PROFILES))}")
    return PROFILES[name].model_copy(deep=True)
