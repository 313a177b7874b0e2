"""Mobile LiDAR: ray casting the city mesh from the moving sensor, one sweep at a time.

Spinning sensors (HDL-32E, RS-32): 32 rings at fixed elevations, one column of firings per
azimuth step; each column is fired from the pose the sensor has at that instant, so the sweep
carries the vehicle's motion (what deskewing undoes) and every point gets its time within the
sweep. Livox Mid-360 (helmet): a non-repetitive pattern of points spread over 360° x (-7°, 52°)
within each 0.1 s frame. Ranges get Gaussian noise; returns drop out more often on dark and
grazing surfaces; nothing is returned beyond the maximum range or from the sky.

Points: (N, 3) float32 metres in the LiDAR frame at each point's own time (not deskewed).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from agloc.synthetic.scene import REFLECTIVITY, SceneMesh
from agloc.synthetic.trajectory import PoseSampler

HDL32E_VERTICAL_DEG = tuple(float(a) for a in np.round(np.linspace(-30.67, 10.67, 32), 3))
"""The 32 laser elevations of a Velodyne HDL-32E, degrees, ring 0 lowest."""


@dataclass(frozen=True)
class LidarParams:
    """Sensor model. Angles degrees, ranges metres, rates Hz."""

    rate_hz: float = 10.0
    vertical_deg: tuple[float, ...] = HDL32E_VERTICAL_DEG
    azimuth_step_deg: float = 1.0
    min_range_m: float = 1.0
    max_range_m: float = 100.0
    range_sigma_m: float = 0.02
    dropout: float = 0.03
    pattern: str = "spinning"
    livox_points: int = 20000
    livox_lines: int = 4
    livox_elevation_deg: tuple[float, float] = (-7.0, 52.0)


@dataclass
class Sweep:
    """One LiDAR frame: stamp (s, start of sweep); points_lidar (N, 3) float32; time_offset (N,)
    float64 s after ``stamp``; intensity (N,) float32 0..255; ring (N,) uint16 (Livox: line)."""

    stamp: float
    points_lidar: np.ndarray
    time_offset: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray


def _beam_pattern(p: LidarParams, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unit directions (M, 3) in the LiDAR frame, time offsets (M,) s, ring/line (M,)) of sweep k."""
    period = 1.0 / p.rate_hz
    if p.pattern == "livox":
        i = np.arange(p.livox_points, dtype=np.float64) + k * p.livox_points
        az = 2 * np.pi * np.mod(i * 0.6180339887498949, 1.0)
        lo, hi = np.radians(p.livox_elevation_deg)
        el = lo + (hi - lo) * np.mod(i * 0.7548776662466927 + 0.5 * np.sin(i * 1e-3), 1.0)
        t = np.arange(p.livox_points) * (period / p.livox_points)
        ring = (np.arange(p.livox_points) % p.livox_lines).astype(np.uint16)
    else:
        ncol = int(round(360.0 / p.azimuth_step_deg))
        el_r = np.radians(np.asarray(p.vertical_deg))
        nring = len(el_r)
        col = np.repeat(np.arange(ncol), nring)
        # spinning clockwise seen from above, starting behind the sensor
        az = np.pi - 2 * np.pi * col / ncol
        el = np.tile(el_r, ncol)
        t = col * (period / ncol)
        ring = np.tile(np.arange(nring), ncol).astype(np.uint16)
    d = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return d, t, ring


def simulate_sweeps(mesh: SceneMesh, poses: PoseSampler, stamps: np.ndarray, params: LidarParams,
                    rng: np.random.Generator, batch: int = 8) -> Iterator[Sweep]:
    """Sweeps at header ``stamps`` (start of each sweep), from the LiDAR poses in ``poses``."""
    p = params
    fixed = _beam_pattern(p, 0) if p.pattern != "livox" else None  # a spinning pattern repeats
    for b0 in range(0, len(stamps), batch):
        st = stamps[b0:b0 + batch]
        pats = [fixed if fixed is not None else _beam_pattern(p, b0 + k) for k in range(len(st))]
        times = np.concatenate([s + pt[1] for s, pt in zip(st, pats, strict=True)])
        # one pose per firing instant (a spinning column shares one), repeated over its rays
        uniq, inv = np.unique(times, return_inverse=True)
        R_u, o_u = poses.rotation_position(uniq)
        R, o = R_u[inv], o_u[inv]
        d_l = np.concatenate([pt[0] for pt in pats])
        d_w = np.einsum("nij,nj->ni", R, d_l)
        t_hit, tri, nrm = mesh.cast(o, d_w)
        ok = np.isfinite(t_hit) & (t_hit >= p.min_range_m) & (t_hit <= p.max_range_m)
        rng_m = np.where(ok, t_hit, p.max_range_m).astype(np.float64)
        mat = mesh.material[np.maximum(tri, 0)]
        cosi = np.abs(np.sum(nrm * d_w, axis=1))
        refl = REFLECTIVITY[mat]
        p_drop = p.dropout + 0.25 * (1.0 - cosi) ** 4 + 0.1 * (rng_m / p.max_range_m) ** 2 * (refl < 0.2)
        ok &= rng.random(len(ok)) >= p_drop
        noisy = rng_m + rng.normal(0.0, p.range_sigma_m, len(rng_m))
        inten = np.clip(255.0 * refl * (0.3 + 0.7 * cosi) * (1.0 + 0.06 * rng.standard_normal(len(ok))), 0, 255)
        start = 0
        for k, s in enumerate(st):
            n = len(pats[k][1])
            sl = slice(start, start + n)
            m = ok[sl]
            pts = (d_l[sl][m] * noisy[sl][m, None]).astype(np.float32)
            yield Sweep(float(s), pts, pats[k][1][m].astype(np.float64), inten[sl][m].astype(np.float32),
                        pats[k][2][m])
            start += n
