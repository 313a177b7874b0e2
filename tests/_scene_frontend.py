"""Small ray-cast street scenes for the LiDAR front end tests (odometry, ground, submaps).

A street runs along +x: a ground height field (optionally with a change of grade), box buildings of
seeded random length, height and setback on both sides, poles and parked cars. A spinning
multi-beam LiDAR drives along a smooth known trajectory; every column of beams fires at its own
time within the sweep, so the scans carry real motion distortion and per-point time, exactly as a
Velodyne driver delivers them. Rays are cast with Open3D's ``RaycastingScene``.

Frames: world = the scene frame (z up); lidar = x forward, y left, z up on the vehicle.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation
from scipy.special import expit

from agloc.sensors.data import ImuData, LidarScan
from agloc.trajectory import Trajectory, invert_T

GRAVITY = 9.80665


@dataclass
class Street:
    """A ray-castable street. ground_height(x, y) -> z; ground_id: geometry id of the ground mesh."""

    scene: o3d.t.geometry.RaycastingScene
    ground_id: int
    grade: float
    grade_start_m: float
    grade_width_m: float
    cross_slope: float
    boxes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    def ground_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground z at (x, y), metres: a smooth change of grade from 0 to ``grade`` around grade_start_m."""
        u = (np.asarray(x, float) - self.grade_start_m) / self.grade_width_m
        along = self.grade * self.grade_width_m * np.logaddexp(0.0, u)
        return along + self.cross_slope * np.asarray(y, float)

    def ground_gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = (np.asarray(x, float) - self.grade_start_m) / self.grade_width_m
        gx = self.grade * expit(u)
        return gx, np.full_like(gx, self.cross_slope)


def _box(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], np.float32)
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]], np.uint32)
    return v, f


def make_street(
    seed: int = 0,
    x_range: tuple[float, float] = (-60.0, 160.0),
    half_width_m: float = 9.0,
    grade: float = 0.0,
    grade_start_m: float = 1e6,
    grade_width_m: float = 8.0,
    cross_slope: float = 0.0,
) -> Street:
    """A seeded street along x with buildings on both sides; ``grade`` is the rise per metre after
    ``grade_start_m`` (0.10 = 10 %), reached smoothly over about ``grade_width_m``."""
    rng = np.random.default_rng(seed)
    scene = o3d.t.geometry.RaycastingScene()
    street = Street(scene, -1, grade, grade_start_m, grade_width_m, cross_slope)

    xs = np.arange(x_range[0] - 20.0, x_range[1] + 20.0 + 1e-9, 1.0)
    ys = np.arange(-80.0, 80.0 + 1e-9, 1.0)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    gz = street.ground_height(gx, gy)
    verts = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()]).astype(np.float32)
    nx, ny = len(xs), len(ys)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    tris = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])]).astype(np.uint32)
    street.ground_id = int(scene.add_triangles(o3d.core.Tensor.from_numpy(verts), o3d.core.Tensor.from_numpy(tris)))

    def add_box(lo: np.ndarray, hi: np.ndarray) -> None:
        v, f = _box(lo, hi)
        scene.add_triangles(o3d.core.Tensor.from_numpy(v), o3d.core.Tensor.from_numpy(f))
        street.boxes.append((lo, hi))

    for side in (-1.0, 1.0):
        x = x_range[0]
        while x < x_range[1]:
            length = rng.uniform(8.0, 25.0)
            depth = rng.uniform(8.0, 15.0)
            height = rng.uniform(6.0, 25.0)
            setback = rng.uniform(0.0, 3.0)
            y_in = side * (half_width_m + setback)
            y_out = side * (half_width_m + setback + depth)
            xx = np.array([x, x + length])
            base = float(np.min(street.ground_height(xx, np.array([y_in, y_out])))) - 1.0
            top = float(np.max(street.ground_height(xx, np.array([y_in, y_out])))) + height
            lo = np.array([x, min(y_in, y_out), base])
            hi = np.array([x + length, max(y_in, y_out), top])
            add_box(lo, hi)
            x += length + rng.uniform(2.0, 8.0)
        # poles on the sidewalk and a few parked cars at the kerb
        for px in np.arange(x_range[0] + rng.uniform(0, 10), x_range[1], rng.uniform(12.0, 18.0)):
            py = side * (half_width_m - 1.0)
            g = float(street.ground_height(np.array([px]), np.array([py]))[0])
            add_box(np.array([px - 0.15, py - 0.15, g - 0.5]), np.array([px + 0.15, py + 0.15, g + 4.0]))
        for cx in rng.uniform(x_range[0], x_range[1], size=6):
            cy = side * (half_width_m - 3.0)
            g = float(street.ground_height(np.array([cx]), np.array([cy]))[0])
            add_box(np.array([cx - 2.2, cy - 0.9, g + 0.25]), np.array([cx + 2.2, cy + 0.9, g + 1.6]))
    return street


@dataclass
class Drive:
    """A smooth drive along the street: x = x0 + speed t, y = amplitude sin(2 pi x / wavelength),
    the LiDAR ``sensor_height_m`` above the ground, oriented with the road (pitch and roll follow it)."""

    street: Street
    speed_m_s: float = 8.0
    x0: float = 0.0
    amplitude_m: float = 1.5
    wavelength_m: float = 45.0
    sensor_height_m: float = 1.8

    def poses(self, t: np.ndarray) -> np.ndarray:
        """(N, 4, 4) T_world_lidar at times t (s)."""
        t = np.atleast_1d(np.asarray(t, float))
        x = self.x0 + self.speed_m_s * t
        k = 2.0 * np.pi / self.wavelength_m
        y = self.amplitude_m * np.sin(k * x)
        dy = self.amplitude_m * k * np.cos(k * x)
        z = self.street.ground_height(x, y) + self.sensor_height_m
        gx, gy = self.street.ground_gradient(x, y)
        fwd = np.column_stack([np.ones_like(x), dy, gx + gy * dy])
        fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
        normal = np.column_stack([-gx, -gy, np.ones_like(x)])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        left = np.cross(normal, fwd)
        left /= np.linalg.norm(left, axis=1, keepdims=True)
        up = np.cross(fwd, left)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = fwd, left, up
        T[:, :3, 3] = np.column_stack([x, y, z])
        return T

    def trajectory(self, stamps: np.ndarray) -> Trajectory:
        return Trajectory(np.asarray(stamps, float), self.poses(stamps), "lidar")


@dataclass
class SpinningLidar:
    """A 32-beam spinning LiDAR, ``columns`` firings per turn at ``rate_hz``."""

    rings: int = 32
    columns: int = 1024
    rate_hz: float = 10.0
    elevation_deg: tuple[float, float] = (-25.0, 15.0)
    min_range_m: float = 1.0
    max_range_m: float = 100.0
    range_noise_m: float = 0.01


def simulate_scan(
    street: Street, drive: Drive, stamp: float, lidar: SpinningLidar, rng: np.random.Generator
) -> tuple[LidarScan, np.ndarray]:
    """One sweep starting at ``stamp``: the scan (points in the LiDAR frame at each point's own time)
    and the truth ground mask (N,) bool (the ray hit the ground mesh)."""
    period = 1.0 / lidar.rate_hz
    col_t = np.arange(lidar.columns) / lidar.columns * period
    az = 2.0 * np.pi * np.arange(lidar.columns) / lidar.columns
    el = np.radians(np.linspace(lidar.elevation_deg[0], lidar.elevation_deg[1], lidar.rings))
    d_l = np.stack([np.cos(el)[None, :] * np.cos(az)[:, None],
                    np.cos(el)[None, :] * np.sin(az)[:, None],
                    np.broadcast_to(np.sin(el)[None, :], (lidar.columns, lidar.rings))], axis=-1)  # (C, R, 3)
    T = drive.poses(stamp + col_t)  # (C, 4, 4)
    d_w = np.einsum("cij,crj->cri", T[:, :3, :3], d_l)
    o_w = np.broadcast_to(T[:, None, :3, 3], d_w.shape)
    rays = np.concatenate([o_w, d_w], axis=-1).reshape(-1, 6).astype(np.float32)
    hit = street.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    r = hit["t_hit"].numpy().astype(np.float64)
    gid = hit["geometry_ids"].numpy()
    ok = np.isfinite(r) & (r > lidar.min_range_m) & (r < lidar.max_range_m)
    r = np.where(ok, r + rng.normal(0.0, lidar.range_noise_m, size=r.shape), 0.0)
    pts = d_l.reshape(-1, 3) * r[:, None]
    t_off = np.repeat(col_t, lidar.rings)
    ring = np.tile(np.arange(lidar.rings, dtype=np.uint16), lidar.columns)
    scan = LidarScan(stamp=float(stamp), points_lidar=pts[ok].astype(np.float32), time_offset=t_off[ok],
                     intensity=None, ring=ring[ok])
    return scan, (gid[ok] == street.ground_id)


def scans(street: Street, drive: Drive, n: int, lidar: SpinningLidar | None = None,
          seed: int = 0, t0: float = 0.0) -> Iterator[LidarScan]:
    """``n`` consecutive sweeps starting at t0, generated lazily (streaming)."""
    lidar = lidar or SpinningLidar()
    rng = np.random.default_rng(seed)
    for k in range(n):
        yield simulate_scan(street, drive, t0 + k / lidar.rate_hz, lidar, rng)[0]


def simulate_imu(drive: Drive, t0: float, t1: float, T_imu_lidar: np.ndarray, rate_hz: float = 200.0,
                 gyro_noise: float = 0.0, seed: int = 0) -> ImuData:
    """Gyro and specific force of an IMU rigidly mounted at ``T_imu_lidar`` (maps LiDAR points into the
    IMU frame), from central differences of the drive, over [t0, t1]."""
    rng = np.random.default_rng(seed)
    stamps = np.arange(t0, t1 + 1e-9, 1.0 / rate_hz)
    h = 1e-3
    T_l_i = invert_T(T_imu_lidar)
    Tm = drive.poses(stamps - h) @ T_l_i
    Tp = drive.poses(stamps + h) @ T_l_i
    T0 = drive.poses(stamps) @ T_l_i
    R_rel = np.einsum("nji,njk->nik", Tm[:, :3, :3], Tp[:, :3, :3])
    gyro = Rotation.from_matrix(R_rel).as_rotvec() / (2 * h)
    acc_w = (Tp[:, :3, 3] - 2 * T0[:, :3, 3] + Tm[:, :3, 3]) / h**2
    f_w = acc_w + np.array([0.0, 0.0, GRAVITY])
    acc = np.einsum("nji,nj->ni", T0[:, :3, :3], f_w)
    gyro = gyro + rng.normal(0.0, gyro_noise, size=gyro.shape)
    return ImuData(stamps, acc, gyro)


def offset_trajectory(traj: Trajectory, dx: float, dy: float, dyaw_deg: float) -> Trajectory:
    """The trajectory moved rigidly: rotated by dyaw about the vertical through its first position,
    then shifted by (dx, dy) — an INS/GNSS initial guess metres and degrees off."""
    E = np.eye(4)
    E[:3, :3] = Rotation.from_euler("z", dyaw_deg, degrees=True).as_matrix()
    p0 = traj.positions[0]
    E[:3, 3] = p0 - E[:3, :3] @ p0 + np.array([dx, dy, 0.0])
    return Trajectory(traj.stamps.copy(), E @ traj.poses, traj.frame)
