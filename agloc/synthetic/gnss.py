"""GNSS fixes and the reference INS, with errors that follow the sky the antenna sees.

Sky visibility is the fraction of rays above 15° elevation that leave the city mesh unblocked.
In the open a fix is off by 1-3 m of white noise; as the sky closes (street canyons, under the
viaduct) a slowly varying multipath bias of 5-30 m grows, and where too little sky is left (or
the zenith is covered) the receiver reports NO_FIX. The reported covariance grows with the
canyon but stays optimistic, as real receivers' do.

The reference INS (NovAtel SPAN-like) is the truth plus a slowly varying error of 0.1 m in the
open growing to about 1 m in canyons (3D), and small attitude errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from agloc.frontend.ins import rpy_from_R_enu_imu
from agloc.geo import EnuFrame
from agloc.sensors.data import STATUS_FIX, STATUS_NO_FIX, InsSolution
from agloc.synthetic.scene import SceneMesh


def sky_visibility(mesh: SceneMesh, positions: np.ndarray, n_azimuth: int = 24,
                   elevations_deg: tuple[float, ...] = (15.0, 30.0, 45.0, 60.0, 75.0)) -> tuple[np.ndarray, np.ndarray]:
    """(visible fraction (M,), zenith blocked (M,) bool) for antenna positions (M, 3) ENU."""
    az = np.linspace(0, 2 * np.pi, n_azimuth, endpoint=False)
    el = np.radians(np.asarray(elevations_deg))
    A, E = np.meshgrid(az, el)
    d = np.column_stack([(np.cos(E) * np.cos(A)).ravel(), (np.cos(E) * np.sin(A)).ravel(), np.sin(E).ravel()])
    d = np.vstack([d, [0.0, 0.0, 1.0]])
    m = len(positions)
    o = np.repeat(np.asarray(positions, np.float64), len(d), axis=0)
    t, _, _ = mesh.cast(o, np.tile(d, (m, 1)))
    free = ~np.isfinite(t).reshape(m, len(d))
    w = np.cos(np.append(E.ravel(), np.pi / 2)) + 0.2  # low rays cover more of the sky
    vis = (free * w).sum(axis=1) / w.sum()
    return vis, ~free[:, -1]


def _gauss_markov(n: int, dt: float, tau_s: float, sigma: float, rng: np.random.Generator, dims: int) -> np.ndarray:
    a = np.exp(-dt / tau_s)
    e = rng.standard_normal((n, dims)) * sigma * np.sqrt(1 - a * a)
    out = np.empty((n, dims))
    out[0] = rng.standard_normal(dims) * sigma
    for k in range(1, n):
        out[k] = a * out[k - 1] + e[k]
    return out


def canyon_factor(visibility: np.ndarray) -> np.ndarray:
    """0 in the open (visibility >= 0.75) rising to 1 in a deep canyon (visibility <= 0.35)."""
    return np.clip((0.75 - visibility) / 0.4, 0.0, 1.0)


@dataclass
class GnssFixes:
    """stamps (M,) s; lat, lon (deg), h (m ellipsoidal) (M,), NaN where status is NO_FIX;
    cov_enu (M, 3, 3) m^2 as reported; status (M,) int8; true_enu, error_enu (M, 3) antenna
    truth and error, m; visibility (M,)."""

    stamps: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    cov_enu: np.ndarray
    status: np.ndarray
    true_enu: np.ndarray
    error_enu: np.ndarray
    visibility: np.ndarray


def simulate_gnss(mesh: SceneMesh, stamps: np.ndarray, antenna_enu: np.ndarray, frame: EnuFrame,
                  rng: np.random.Generator, *, open_sigma_m: float = 1.5,
                  outage_visibility: float = 0.3) -> GnssFixes:
    """Fixes at ``stamps`` for true antenna positions (M, 3) ENU."""
    m = len(stamps)
    dt = float(np.median(np.diff(stamps))) if m > 1 else 1.0
    vis, zenith = sky_visibility(mesh, antenna_enu)
    c = gaussian_filter1d(canyon_factor(vis), 2.0 / dt, mode="nearest")
    white = rng.standard_normal((m, 3)) * open_sigma_m * np.array([1.0, 1.0, 1.8])
    gm = _gauss_markov(m, dt, 25.0, 1.0, rng, 3)
    # multipath: 5 m at the canyon's mouth, up to 30 m deep inside
    mag = c * (5.0 + 25.0 * c)
    mp = gm / np.maximum(np.linalg.norm(gm[:, :2], axis=1, keepdims=True), 0.3) * mag[:, None]
    mp[:, 2] *= 0.6
    err = white * (1.0 + c[:, None]) + mp
    status = np.where((vis < outage_visibility) | zenith, STATUS_NO_FIX, STATUS_FIX).astype(np.int8)
    meas = antenna_enu + err
    llh = frame.enu_to_geodetic(meas)
    no = status == STATUS_NO_FIX
    llh[no] = np.nan
    sig_h = open_sigma_m * (1.0 + 3.0 * c)
    cov = np.zeros((m, 3, 3))
    cov[:, 0, 0] = cov[:, 1, 1] = sig_h**2
    cov[:, 2, 2] = (1.8 * sig_h) ** 2
    return GnssFixes(np.asarray(stamps, np.float64), llh[:, 0], llh[:, 1], llh[:, 2], cov, status,
                     np.asarray(antenna_enu, np.float64), err, vis)


@dataclass
class InsReference:
    """The reference INS: ``solution`` as the SPAN exports it, plus its true errors (M, 3) m ENU."""

    solution: InsSolution
    error_enu: np.ndarray
    visibility: np.ndarray


def simulate_ins(mesh: SceneMesh, stamps: np.ndarray, T_map_imu: np.ndarray, vel_map: np.ndarray,
                 frame: EnuFrame, rng: np.random.Generator) -> InsReference:
    """The reference INS at ``stamps`` from true IMU poses (M, 4, 4) and velocities (M, 3)."""
    m = len(stamps)
    dt = float(np.median(np.diff(stamps))) if m > 1 else 1.0
    pos = T_map_imu[:, :3, 3]
    vis, _ = sky_visibility(mesh, pos + np.array([0.0, 0.0, 1.0]))
    c = gaussian_filter1d(canyon_factor(vis), 5.0 / dt, mode="nearest")
    sigma = 0.06 + 0.5 * c  # per axis: 0.1 m (3D) in the open, about 1 m deep in a canyon
    err = _gauss_markov(m, dt, 60.0, 1.0, rng, 3) * sigma[:, None] * np.array([1.0, 1.0, 1.3])
    llh = frame.enu_to_geodetic(pos + err)
    rpy = rpy_from_R_enu_imu(T_map_imu[:, :3, :3])
    rpy += _gauss_markov(m, dt, 100.0, 1.0, rng, 3) * np.array([0.02, 0.02, 0.08])
    rpy[:, 2] = np.mod(rpy[:, 2], 360.0)
    std = np.column_stack([sigma, sigma, 1.3 * sigma])
    vel = vel_map + 0.02 * rng.standard_normal((m, 3))
    sol = InsSolution(np.asarray(stamps, np.float64), llh[:, 0], llh[:, 1], llh[:, 2], rpy, vel, std)
    return InsReference(sol, err, vis)
