"""The simulated IMU: specific force and angular rate from the true motion, with MEMS errors.

specific force ``f_imu = R_map_imu^T (a_map - g_map)`` with ``g_map = (0, 0, -g)`` (so a unit at
rest reads +g on its z axis), angular rate from the true attitude's derivative. Errors: white
noise of the configured densities (discrete sigma = density * sqrt(rate)), a turn-on bias, and a
bias random walk; with consumer-MEMS figures dead reckoning drifts metres within a minute.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agloc.synthetic.trajectory import TrueMotion


@dataclass(frozen=True)
class ImuNoise:
    """Noise densities (the city file's ``sensors.imu`` fields) and turn-on bias sigmas."""

    accel_noise_density: float = 2.0e-3  # m/s^2/sqrt(Hz)
    gyro_noise_density: float = 1.7e-4  # rad/s/sqrt(Hz)
    accel_bias_random_walk: float = 3.0e-4  # m/s^3/sqrt(Hz)
    gyro_bias_random_walk: float = 2.0e-5  # rad/s^2/sqrt(Hz)
    accel_bias_sigma: float = 0.03  # m/s^2, turn-on
    gyro_bias_sigma: float = 5.0e-4  # rad/s, turn-on
    gravity_m_s2: float = 9.80665


IMU_GRADES: dict[str, ImuNoise] = {
    # a fibre-optic / tactical unit (the default of the built-in profiles: an Xsens MTi-600 class
    # gyro, 0.01 deg/s/sqrt(Hz))
    "tactical": ImuNoise(),
    # a consumer MEMS chip (BMI088 / ICM-42688 class as a helmet or phone carries it): gyro 0.11
    # deg/s/sqrt(Hz), 12 times the tactical one, accelerometer 10 times, biases that wander
    "mems": ImuNoise(accel_noise_density=2.0e-2, gyro_noise_density=2.0e-3, accel_bias_random_walk=1.0e-3,
                     gyro_bias_random_walk=5.0e-5, accel_bias_sigma=0.08, gyro_bias_sigma=2.0e-3),
}
"""IMU grades of ``--imu-grade`` (docs/synthetic.md lists the figures); without a grade the
simulator uses the profile's own densities."""


@dataclass
class ImuSamples:
    """stamps (N,) s; acc (N, 3) m/s^2 and gyro (N, 3) rad/s as measured, IMU frame;
    acc_bias, gyro_bias (N, 3): the true biases inside those measurements."""

    stamps: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray
    acc_bias: np.ndarray
    gyro_bias: np.ndarray

    def __len__(self) -> int:
        return int(self.stamps.shape[0])


def true_specific_force(motion: TrueMotion, gravity_m_s2: float) -> np.ndarray:
    """(N, 3) error-free specific force in the IMU frame, m/s^2."""
    R = motion.T_map_imu[:, :3, :3]
    f_map = motion.acc_map + np.array([0.0, 0.0, gravity_m_s2])
    return np.einsum("nji,nj->ni", R, f_map)


def simulate_imu(motion: TrueMotion, noise: ImuNoise, rng: np.random.Generator) -> ImuSamples:
    """IMU samples at the motion's own stamps (the motion is sampled at the IMU rate)."""
    n = len(motion.stamps)
    dt = float(motion.stamps[-1] - motion.stamps[0]) / (n - 1)
    rate = 1.0 / dt
    ba = noise.accel_bias_sigma * rng.standard_normal(3) + np.cumsum(
        noise.accel_bias_random_walk * np.sqrt(dt) * rng.standard_normal((n, 3)), axis=0)
    bg = noise.gyro_bias_sigma * rng.standard_normal(3) + np.cumsum(
        noise.gyro_bias_random_walk * np.sqrt(dt) * rng.standard_normal((n, 3)), axis=0)
    acc = true_specific_force(motion, noise.gravity_m_s2) + ba
    acc += noise.accel_noise_density * np.sqrt(rate) * rng.standard_normal((n, 3))
    gyro = motion.omega_imu + bg + noise.gyro_noise_density * np.sqrt(rate) * rng.standard_normal((n, 3))
    return ImuSamples(motion.stamps.copy(), acc, gyro, ba, bg)
