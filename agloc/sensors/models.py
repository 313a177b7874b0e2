"""The ground platform's sensors as configuration models: LiDAR, IMU, GNSS, camera, reference INS.

A sensor profile (``SensorProfile``) is one platform's sensors with their topics, rates, intrinsics
and extrinsics; ``agloc.sensors.profiles`` holds the built-in ones (UrbanNav, UrbanLoco, WHU-Helmet) and
``agloc.config`` the city file that names one. Defaults live here, once; every model forbids
unknown keys, so a typo in a city file is an error.

Frames: a transform ``T_a_b`` is a 4x4 rigid matrix mapping points from frame b into frame a.
"""

from __future__ import annotations

import copy
from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

# --------------------------------------------------------------------------------------------
# Shared field types


def _check_rigid(value: list[list[float]]) -> list[list[float]]:
    m = np.asarray(value, dtype=float)
    if m.shape != (4, 4):
        raise ValueError(f"must be a 4x4 matrix (4 rows of 4 numbers), got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("must hold finite numbers only")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError("last row must be [0, 0, 0, 1]")
    R = m[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0:
        raise ValueError("rotation block must be orthonormal with determinant +1 (a rigid transform)")
    return [list(map(float, row)) for row in m]


Transform = Annotated[list[list[float]], AfterValidator(_check_rigid)]
"""A rigid 4x4 transform, row-major nested lists in YAML."""

IDENTITY: list[list[float]] = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]


def as_matrix(t: list[list[float]]) -> np.ndarray:
    """(4, 4) float64 array of a ``Transform`` field."""
    return np.asarray(t, dtype=np.float64)


class _Model(BaseModel):
    """Base of every config section: unknown keys are errors, so typos do not pass silently, and no
    number is NaN or infinite (YAML's ``.nan`` / ``.inf`` passed every range check and failed
    later, far from the file: ``buffer_m: .inf`` as a ValueError traceback in ``tiles fetch``)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


# --------------------------------------------------------------------------------------------
# Sensor profile

GAP_PERIODS: dict[str, float] = {"lidar": 3.0, "camera": 3.0, "gnss": 3.0}
"""Largest gap between a stream's messages, in nominal periods (1 / rate_hz), where a sensor's
``max_gap_s`` is not set: three missed scans, frames or fixes in a row are an outage worth a flag.
The IMU's limit is its own ``max_gap_s`` (a few samples; the graph breaks its IMU factors there)."""


def _gap_limit(kind: str, max_gap_s: float | None, rate_hz: float) -> float:
    return max_gap_s if max_gap_s is not None else GAP_PERIODS[kind] / rate_hz


class LidarSensor(_Model):
    """The LiDAR: topic, message type and the per-point time convention of its driver."""
    topic: str = Field(description="ROS topic of the LiDAR scans")
    msgtype: Literal["sensor_msgs/msg/PointCloud2", "livox_ros_driver2/msg/CustomMsg",
                     "livox_ros_driver/msg/CustomMsg"] = Field("sensor_msgs/msg/PointCloud2", description="ROS message type")
    model: str = Field("HDL-32E", description="sensor model, informative (HDL-32E, RS-32, Mid360)")
    rate_hz: float = Field(10.0, gt=0, description="scan rate, Hz")
    rings: int = Field(32, ge=1, description="number of laser rings (1 for non-repetitive Livox)")
    min_range_m: float = Field(1.0, ge=0, description="returns closer than this are dropped, m")
    max_range_m: float = Field(100.0, gt=0, description="returns farther than this are dropped, m")
    time_field: str = Field("time", description="PointCloud2 field holding per-point time")
    time_scale: float = Field(1.0, gt=0, description="seconds per unit of the per-point time field")
    time_relative: bool = Field(True, description="per-point time is relative to the header stamp")
    max_gap_s: float | None = Field(None, gt=0, description="a larger gap between scans is flagged as an outage, "
                                    "s; default GAP_PERIODS['lidar'] scan periods")

    def gap_limit_s(self) -> float:
        """Largest gap between scans before ``agloc bag info`` flags it, s."""
        return _gap_limit("lidar", self.max_gap_s, self.rate_hz)

    @model_validator(mode="after")
    def _range_window(self) -> LidarSensor:
        if self.min_range_m >= self.max_range_m:  # every return would be dropped
            raise ValueError(f"min_range_m ({self.min_range_m}) must be below max_range_m ({self.max_range_m})")
        return self


class ImuSensor(_Model):
    """The IMU: topic and noise model (continuous-time densities, as Kalibr reports them)."""
    topic: str = Field(description="ROS topic of sensor_msgs/Imu")
    msgtype: Literal["sensor_msgs/msg/Imu"] = Field("sensor_msgs/msg/Imu", description="ROS message type")
    rate_hz: float = Field(400.0, gt=0, description="nominal sample rate, Hz")
    accel_noise_density: float = Field(2.0e-3, gt=0, description="accelerometer white noise, m/s^2/sqrt(Hz)")
    gyro_noise_density: float = Field(1.7e-4, gt=0, description="gyroscope white noise, rad/s/sqrt(Hz)")
    accel_bias_random_walk: float = Field(3.0e-4, gt=0, description="accelerometer bias random walk, m/s^3/sqrt(Hz)")
    gyro_bias_random_walk: float = Field(2.0e-5, gt=0, description="gyroscope bias random walk, rad/s^2/sqrt(Hz)")
    gravity_m_s2: float = Field(9.80665, gt=9.7, lt=9.9, description="local gravity magnitude, m/s^2")
    max_gap_s: float = Field(0.05, gt=0, description="a larger gap between samples is reported as an outage, s")

    def gap_limit_s(self) -> float:
        """Largest gap between samples before it is an outage (flagged, and no IMU factor spans it), s."""
        return self.max_gap_s


class GnssSensor(_Model):
    """GNSS: the source of positions (NavSatFix topic, INSPVAX topic or SPAN file)."""
    source: Literal["fix", "inspvax", "span", "none"] = Field(
        "fix", description="where GNSS positions come from: a NavSatFix topic, the INSPVAX topic, "
        "the SPAN-CPT text file, or none")
    topic: str | None = Field(None, description="NavSatFix topic (source=fix)")
    msgtype: Literal["sensor_msgs/msg/NavSatFix"] = Field("sensor_msgs/msg/NavSatFix", description="ROS message type")
    rate_hz: float = Field(1.0, gt=0, description="nominal fix rate, Hz")
    default_sigma_m: float = Field(3.0, gt=0, description="1-sigma used when a fix carries no covariance, m")
    max_gap_s: float | None = Field(None, gt=0, description="a larger gap between fixes is flagged as an outage, s; "
                                    "default GAP_PERIODS['gnss'] fix periods")

    def gap_limit_s(self) -> float:
        """Largest gap between fixes before ``agloc bag info`` flags it, s."""
        return _gap_limit("gnss", self.max_gap_s, self.rate_hz)

    @model_validator(mode="after")
    def _topic_for_fix(self) -> GnssSensor:
        if self.source == "fix" and not self.topic:
            raise ValueError("source 'fix' needs 'topic' (the NavSatFix topic)")
        return self


class CameraSensor(_Model):
    """The released camera: topic, pinhole intrinsics at full resolution, plumb_bob distortion."""
    topic: str = Field(description="ROS topic of the camera used for the release")
    msgtype: Literal["sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"] = Field("sensor_msgs/msg/Image", description="ROS message type")
    rate_hz: float = Field(15.0, gt=0, description="frame rate, Hz")
    width: int = Field(672, gt=0, description="image width, px")
    height: int = Field(376, gt=0, description="image height, px")
    fx: float = Field(336.0, gt=0, description="focal length x, px")
    fy: float = Field(336.0, gt=0, description="focal length y, px")
    cx: float = Field(336.0, description="principal point x, px")
    cy: float = Field(188.0, description="principal point y, px")
    distortion_model: Literal["plumb_bob", "none"] = Field("plumb_bob", description="lens distortion model")
    distortion: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 0.0],
                                    description="plumb_bob k1 k2 p1 p2 k3")
    downscale: float = Field(1.0, gt=0, le=1.0, description="release image scale (Wuhan 0.5, California 0.25)")
    time_offset_s: float = Field(0.0, ge=-1.0, le=1.0, description="camera clock offset: a frame's capture time on "
                                 "the LiDAR/IMU clock minus its header stamp, s (Kalibr's timeshift_cam_imu)")
    max_gap_s: float | None = Field(None, gt=0, description="a larger gap between frames is flagged as an outage, "
                                    "s; default GAP_PERIODS['camera'] frame periods")

    def gap_limit_s(self) -> float:
        """Largest gap between frames before ``agloc bag info`` flags it, s."""
        return _gap_limit("camera", self.max_gap_s, self.rate_hz)

    @field_validator("distortion")
    @classmethod
    def _five(cls, v: list[float]) -> list[float]:
        if len(v) != 5:
            raise ValueError("plumb_bob distortion needs 5 values: k1 k2 p1 p2 k3")
        return v

    def K(self) -> np.ndarray:
        """(3, 3) pinhole intrinsic matrix at full resolution."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


class ReferenceTrajectory(_Model):
    """A reference INS trajectory shipped with the dataset (initial guess only, never ground truth)."""
    inspvax_topic: str | None = Field(None, description="NovAtel INSPVAX topic in the bag, if any")
    span_file: str | None = Field(None, description="SPAN-CPT text file (per sequence override possible)")


class SensorProfile(_Model):
    """The ground platform: sensors, extrinsics (T_a_b maps frame b into a) and the GNSS lever arm."""
    name: str = Field(description="profile name (urbannav, urbanloco, helmet, or a custom one)")
    platform: Literal["vehicle", "helmet"] = Field("vehicle", description="what carries the sensors")
    lidar: LidarSensor = Field(description="the LiDAR")
    imu: ImuSensor = Field(description="the IMU (its frame is the body frame)")
    gnss: GnssSensor = Field(description="GNSS positions and where they come from")
    camera: CameraSensor = Field(description="the camera whose images are released")
    reference: ReferenceTrajectory = Field(default_factory=ReferenceTrajectory,
                                           description="reference INS trajectory, if the dataset ships one")
    T_cam_lidar: Transform = Field(default_factory=lambda: copy.deepcopy(IDENTITY),
                                   description="LiDAR to camera extrinsic (maps LiDAR points into the camera frame)")
    T_imu_lidar: Transform = Field(default_factory=lambda: copy.deepcopy(IDENTITY),
                                   description="LiDAR to IMU extrinsic (maps LiDAR points into the IMU/body frame)")
    gnss_lever_arm_m: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                                          description="GNSS antenna phase centre in the IMU/body frame, m")

    @field_validator("gnss_lever_arm_m")
    @classmethod
    def _three(cls, v: list[float]) -> list[float]:
        if len(v) != 3 or not all(np.isfinite(v)):
            raise ValueError("lever arm needs 3 finite values x y z in metres")
        return v
