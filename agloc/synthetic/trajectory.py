"""The synthetic drive: a route on the street grid, a speed profile, and the true smooth motion.

A route is a walk on the grid of street centre lines (grid coordinates, metres, before the city's
warp): first once around a block, then once more along the first street (the revisit that gives
the pipeline a loop), then a seeded walk until the requested length. The vehicle keeps to its
lane (left in Hong Kong, right elsewhere), rounds corners on arcs, drives at about 5 m/s, slows
for curves and stops at some junctions. The true motion is sampled at the IMU rate; every other
sensor interpolates it.

Frames: the moving "body" frame is the IMU frame (x forward, y left, z up). Positions are in the
city ENU frame (``map``), metres.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from agloc.errors import ConfigError

if TYPE_CHECKING:
    from agloc.trajectory import Trajectory

_DIRS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # east, north, west, south (grid steps)


@dataclass
class Route:
    """A walk on the street grid.

    nodes: (K, 2) int, grid node indices in order (street crossings at ``nodes * pitch_m``).
    start_frac: where on the first edge the drive starts (0..1 of the edge).
    pitch_m: distance between parallel street centre lines, m.
    street_width_m: kerb-to-kerb width, m.
    lane_offset_m: lateral offset of the driven lane from the centre line, m; positive = left of
        the direction of travel (left-hand traffic).
    """

    nodes: np.ndarray
    start_frac: float
    pitch_m: float
    street_width_m: float
    lane_offset_m: float

    def edges(self) -> list[tuple[tuple[int, int], tuple[int, int]]]:
        """Undirected grid edges the route drives, in order (with repeats)."""
        out = []
        for a, b in zip(self.nodes[:-1], self.nodes[1:], strict=True):
            ka, kb = (int(a[0]), int(a[1])), (int(b[0]), int(b[1]))
            out.append((min(ka, kb), max(ka, kb)))
        return out


def pitch_for_length(length_m: float) -> float:
    """Block pitch so that one block loop fits in about 80 % of the drive, m (40..110)."""
    return float(np.clip(length_m / 5.0, 40.0, 110.0))


def plan_route(length_m: float, rng: np.random.Generator, *, pitch_m: float | None = None,
               street_width_m: float = 16.0, left_hand_traffic: bool = False,
               max_extent_blocks: int = 4) -> Route:
    """A seeded route of at least ``length_m`` metres: a block loop, a revisit, then a walk."""
    if length_m < 50.0:
        raise ConfigError(f"synthetic drive length must be at least 50 m, got {length_m}")
    P = pitch_for_length(length_m) if pitch_m is None else float(pitch_m)
    if street_width_m + 20.0 > P:
        raise ConfigError(f"block pitch {P} m leaves no room for buildings beside {street_width_m} m streets")
    nodes = [(0, 0), (1, 0), (1, 1), (0, 1), (0, 0), (1, 0)]
    used = {((0, 0), (1, 0)), ((1, 0), (1, 1)), ((0, 1), (1, 1)), ((0, 0), (0, 1))}
    start_frac = 0.2
    total = P * (5 - start_frac)
    heading = 0  # east, the direction of the last step
    while total < length_m + P:
        cur = nodes[-1]
        options = []
        for turn, w in ((0, 0.5), (1, 0.25), (3, 0.25)):  # straight, left, right
            d = (heading + turn) % 4
            nxt = (cur[0] + int(_DIRS[d, 0]), cur[1] + int(_DIRS[d, 1]))
            if max(abs(nxt[0]), abs(nxt[1])) > max_extent_blocks:
                continue
            e = (min(cur, nxt), max(cur, nxt))
            # at the extent limit one of left/right always stays inside, so options is never empty
            options.append((d, nxt, w * (0.15 if e in used else 1.0)))
        weights = np.array([o[2] for o in options])
        k = int(rng.choice(len(options), p=weights / weights.sum()))
        heading, nxt, _ = options[k]
        used.add((min(cur, nxt), max(cur, nxt)))
        nodes.append(nxt)
        total += P
    side = 1.0 if left_hand_traffic else -1.0
    return Route(np.array(nodes, dtype=np.int64), start_frac, P, street_width_m, side * 3.5)


def _lane_polyline(route: Route) -> np.ndarray:
    """(K, 2) lane corner points in grid metres (centre-line nodes shifted into the lane)."""
    pts = route.nodes.astype(np.float64) * route.pitch_m
    pts[0] = pts[0] + route.start_frac * (pts[1] - pts[0])
    d = np.diff(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n = np.column_stack([-d[:, 1], d[:, 0]])  # left normals
    out = np.empty_like(pts)
    out[0] = pts[0] + route.lane_offset_m * n[0]
    out[-1] = pts[-1] + route.lane_offset_m * n[-1]
    for k in range(1, len(pts) - 1):
        n1, n2 = n[k - 1], n[k]
        # the miter point of the two offset lines (routes never turn back, so 1 + n1.n2 > 0)
        out[k] = pts[k] + route.lane_offset_m * (n1 + n2) / (1.0 + float(n1 @ n2))
    return out


def _filleted_path(corners: np.ndarray, radius_m: float, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Dense (M, 2) points along the corner polyline with arcs at the corners, and (K-2,) indices
    of the dense points at each corner's arc middle (the junction)."""
    pieces: list[np.ndarray] = []
    mids: list[int] = []
    count = 0
    p_prev = corners[0]
    for k in range(1, len(corners)):
        a = corners[k]
        if k == len(corners) - 1:
            seg = np.linspace(p_prev, a, max(2, int(np.ceil(np.linalg.norm(a - p_prev) / step_m)) + 1))
            pieces.append(seg[1:] if pieces else seg)
            count += len(pieces[-1])
            break
        d1 = a - corners[k - 1]
        d2 = corners[k + 1] - a
        d1 /= np.linalg.norm(d1)
        d2 /= np.linalg.norm(d2)
        cosang = float(np.clip(d1 @ d2, -1.0, 1.0))
        theta = np.arccos(cosang)
        if theta < 1e-3:  # straight through the junction
            seg = np.linspace(p_prev, a, max(2, int(np.ceil(np.linalg.norm(a - p_prev) / step_m)) + 1))
            pieces.append(seg[1:] if pieces else seg)
            count += len(pieces[-1])
            mids.append(count - 1)
            p_prev = a
            continue
        r = radius_m if theta < 2.5 else radius_m * 0.6
        tl = r * np.tan(theta / 2.0)
        tl = min(tl, 0.45 * np.linalg.norm(a - p_prev), 0.45 * np.linalg.norm(corners[k + 1] - a))
        r = tl / np.tan(theta / 2.0)
        t1 = a - d1 * tl
        t2 = a + d2 * tl
        seg = np.linspace(p_prev, t1, max(2, int(np.ceil(np.linalg.norm(t1 - p_prev) / step_m)) + 1))
        pieces.append(seg[1:] if pieces else seg)
        count += len(pieces[-1])
        turn = np.sign(d1[0] * d2[1] - d1[1] * d2[0])
        nrm = np.array([-d1[1], d1[0]]) * turn
        centre = t1 + nrm * r
        a0 = np.arctan2(t1[1] - centre[1], t1[0] - centre[0])
        n_arc = max(4, int(np.ceil(r * theta / step_m)))
        ang = a0 + turn * theta * np.linspace(0.0, 1.0, n_arc + 1)[1:]
        arc = centre + r * np.column_stack([np.cos(ang), np.sin(ang)])
        pieces.append(arc)
        mids.append(count + n_arc // 2)
        count += len(arc)
        p_prev = t2
    return np.concatenate(pieces), np.array(mids, dtype=np.int64)


@dataclass
class DriveParams:
    """Driving style. Speeds m/s, accelerations m/s^2, times s.

    body_oscillation_deg: RMS roll and (each) pitch of the body's sway on its suspension or a
    walker's gait, deg (0: none, the default, whose drives are the same bytes as before it
    existed), a sum of sinusoids at seeded frequencies within ``body_oscillation_hz``;
    vibration_deg: RMS of an engine / road vibration about all three axes, deg, band-limited
    noise within ``vibration_hz``. Why: a body that rolls a few tenths of a degree at 0.1-1 Hz is
    what real cars and helmets do (issue 27's acceptance city) and what a graph whose rotation
    sigmas were calibrated on a rigid-body drive had never seen.
    """

    max_speed: float = 5.5
    lateral_acc: float = 1.5
    accel: float = 0.8
    decel: float = 1.2
    corner_radius_m: float = 7.0
    stop_probability: float = 0.35
    stop_dwell_s: tuple[float, float] = (3.0, 8.0)
    start_rest_s: float = 4.0
    end_rest_s: float = 2.0
    mount_height_m: float = 0.9
    smoothing_s: float = 0.3
    head_motion: bool = False
    body_oscillation_deg: float = 0.0
    body_oscillation_hz: tuple[float, float] = (0.1, 1.0)
    vibration_deg: float = 0.0
    vibration_hz: tuple[float, float] = (8.0, 20.0)

    @classmethod
    def for_platform(cls, platform: str) -> DriveParams:
        if platform == "helmet":
            return cls(max_speed=1.4, lateral_acc=0.6, accel=0.5, decel=0.8, corner_radius_m=3.0,
                       stop_probability=0.2, stop_dwell_s=(2.0, 5.0), mount_height_m=1.75, head_motion=True)
        return cls()


@dataclass
class TrueMotion:
    """The true motion of the IMU (body) frame, sampled uniformly.

    stamps: (N,) float64 s, unix epoch. T_map_imu: (N, 4, 4). vel_map: (N, 3) m/s, acc_map: (N, 3)
    m/s^2 (kinematic, gravity not included), both in the city ENU frame. omega_imu: (N, 3) rad/s,
    angular rate in the IMU frame. arc_length: (N,) m travelled at each stamp.
    stops: (unix time the vehicle comes to rest, dwell s) for each junction stop.
    """

    stamps: np.ndarray
    T_map_imu: np.ndarray
    vel_map: np.ndarray
    acc_map: np.ndarray
    omega_imu: np.ndarray
    arc_length: np.ndarray
    stops: list[tuple[float, float]] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return float(self.stamps[-1] - self.stamps[0])

    def trajectory(self) -> Trajectory:
        """The true motion as ``T_map_imu`` poses."""
        from agloc.trajectory import Trajectory

        return Trajectory(self.stamps, self.T_map_imu, "imu")


def _speed_profile(s: np.ndarray, curvature: np.ndarray, stop_s: list[float], p: DriveParams) -> np.ndarray:
    v = np.minimum(p.max_speed, np.sqrt(p.lateral_acc / np.maximum(np.abs(curvature), 1e-6)))
    v[0] = 0.0
    v[-1] = 0.0
    for s0 in stop_s:
        v[int(np.searchsorted(s, s0))] = 0.0
    ds = np.diff(s)
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2.0 * p.accel * ds[i - 1]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2.0 * p.decel * ds[i]))
    return v


def drive(route: Route, warp: Callable[[np.ndarray], np.ndarray],
          terrain: Callable[[np.ndarray, np.ndarray], np.ndarray],
          terrain_gradient: Callable[[np.ndarray, np.ndarray], np.ndarray],
          length_m: float, rate_hz: float, t0: float, rng: np.random.Generator,
          params: DriveParams | None = None) -> TrueMotion:
    """The true motion along ``route`` for ``length_m`` metres, sampled at ``rate_hz`` from ``t0``.

    warp: grid metres (M, 2) -> city ENU (M, 2). terrain(x, y) -> ground height (ENU z, m),
    terrain_gradient(x, y) -> (M, 2) slope.
    """
    from scipy.interpolate import CubicSpline
    from scipy.ndimage import gaussian_filter1d
    from scipy.spatial.transform import Rotation

    p = params or DriveParams()
    corners = _lane_polyline(route)
    dense_grid, mids = _filleted_path(corners, p.corner_radius_m, 0.5)
    dense = warp(dense_grid)
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    dense, seg_s = dense[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-6])])
    remap = np.cumsum(keep) - 1
    mids = remap[mids]
    if seg_s[-1] < length_m:
        raise ConfigError(f"planned route is {seg_s[-1]:.0f} m, shorter than the {length_m:.0f} m asked for")
    spline = CubicSpline(seg_s, dense, axis=0)
    ds = 0.1
    s = np.arange(0.0, length_m + 1e-9, ds)
    d1 = spline(s, 1)
    d2 = spline(s, 2)
    curvature = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.linalg.norm(d1, axis=1) ** 3, 1e-9)
    curvature = gaussian_filter1d(curvature, 10.0)
    junction_s = [float(seg_s[m]) for m in mids if 15.0 < seg_s[m] < length_m - 15.0]
    stop_s: list[float] = []
    dwell: list[float] = []
    for js in junction_s:
        if rng.random() < p.stop_probability:
            stop_s.append(js - (route.street_width_m / 2.0 + 3.0))
            dwell.append(float(rng.uniform(*p.stop_dwell_s)))
    v = _speed_profile(s, curvature, stop_s, p)
    vm = 0.5 * (v[1:] + v[:-1])
    dt = ds / np.maximum(vm, 1e-3)
    t_of_s = np.concatenate([[0.0], np.cumsum(dt)])
    # insert the dwell times: the vehicle stands still at each stop
    knots_t = [0.0]
    knots_s = [0.0]
    shift = p.start_rest_s
    knots_t.append(shift)
    knots_s.append(0.0)
    stop_idx = [int(np.searchsorted(s, x)) for x in stop_s]
    stops: list[tuple[float, float]] = []
    last = 0
    for idx, dw in sorted(zip(stop_idx, dwell, strict=True)):
        knots_t.extend((t_of_s[last + 1:idx + 1] + shift).tolist())
        knots_s.extend(s[last + 1:idx + 1].tolist())
        stops.append((t0 + t_of_s[idx] + shift, dw))
        shift += dw
        knots_t.append(t_of_s[idx] + shift)
        knots_s.append(s[idx])
        last = idx
    knots_t.extend((t_of_s[last + 1:] + shift).tolist())
    knots_s.extend(s[last + 1:].tolist())
    knots_t.append(knots_t[-1] + p.end_rest_s)
    knots_s.append(s[-1])
    kt = np.asarray(knots_t)
    ks = np.asarray(knots_s)
    n = int(np.floor(kt[-1] * rate_hz)) + 1
    tt = np.arange(n) / rate_hz
    s_t = np.interp(tt, kt, ks)
    s_t = gaussian_filter1d(s_t, p.smoothing_s * rate_hz, mode="nearest")
    s_t = np.clip(s_t, 0.0, length_m)

    xy = spline(s_t)
    tangent = spline(s_t, 1)
    yaw = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    z = terrain(xy[:, 0], xy[:, 1]) + p.mount_height_m
    grad = terrain_gradient(xy[:, 0], xy[:, 1])
    fwd = np.column_stack([np.cos(yaw), np.sin(yaw)])
    left = np.column_stack([-np.sin(yaw), np.cos(yaw)])
    pitch = np.arctan(np.sum(grad * fwd, axis=1))
    roll = np.arctan(np.sum(grad * left, axis=1))
    if p.head_motion:  # a walker's head: slow look-around and step bobbing
        yaw = yaw + np.radians(8.0) * np.sin(2 * np.pi * tt / 7.0) * np.sin(2 * np.pi * tt / 23.0)
        pitch = pitch + np.radians(3.0) * np.sin(2 * np.pi * tt / 11.0)
        walking = np.gradient(s_t, tt) > 0.2
        z = z + 0.02 * np.sin(2 * np.pi * 1.8 * tt) * walking
        z = gaussian_filter1d(z, 0.05 * rate_hz, mode="nearest")
    else:
        roll = roll - 0.01 * gaussian_filter1d(np.gradient(yaw, tt) * np.gradient(s_t, tt), 0.2 * rate_hz)
    if p.body_oscillation_deg > 0 or p.vibration_deg > 0:
        # drawn after every other draw of the drive, so a drive without them keeps its bytes
        d_roll, d_pitch, d_yaw = _body_motion(tt, rate_hz, p, rng)
        roll, pitch, yaw = roll + d_roll, pitch + d_pitch, yaw + d_yaw
    pos = np.column_stack([xy, z])
    # body orientation: yaw about z, then pitch (nose up positive = negative rotation about y), then roll
    R = Rotation.from_euler("ZYX", np.column_stack([yaw, -pitch, roll])).as_matrix()
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = pos
    vel = np.gradient(pos, tt, axis=0)
    acc = np.gradient(vel, tt, axis=0)
    rot = Rotation.from_matrix(R)
    rel = (rot[:-1].inv() * rot[1:]).as_rotvec() * rate_hz  # body rates at the midpoints
    omega = np.empty((n, 3))
    omega[1:-1] = 0.5 * (rel[1:] + rel[:-1])
    omega[0] = rel[0]
    omega[-1] = rel[-1]
    return TrueMotion(t0 + tt, T, vel, acc, omega, s_t, stops)


def _body_motion(tt: np.ndarray, rate_hz: float, p: DriveParams,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N,) roll, pitch, yaw additions, rad, at the times ``tt`` (s from the start): the body's
    sway (``p.body_oscillation_deg`` RMS in roll and in pitch, 4 sinusoids each at log-uniform
    frequencies within ``p.body_oscillation_hz``, random phases and amplitudes) and vibration
    (``p.vibration_deg`` RMS on each axis, white noise band-passed to ``p.vibration_hz``)."""
    n = len(tt)
    out = [np.zeros(n), np.zeros(n), np.zeros(n)]
    if p.body_oscillation_deg > 0:
        lo, hi = p.body_oscillation_hz
        for axis in (0, 1):
            f = np.exp(rng.uniform(np.log(lo), np.log(hi), 4))
            a = rng.uniform(0.5, 1.0, 4)
            ph = rng.uniform(0.0, 2 * np.pi, 4)
            w = np.sum(a[:, None] * np.sin(2 * np.pi * f[:, None] * tt[None, :] + ph[:, None]), axis=0)
            out[axis] = w * np.radians(p.body_oscillation_deg) / np.sqrt(0.5 * np.sum(a**2))
    if p.vibration_deg > 0:
        lo, hi = p.vibration_hz
        freq = np.fft.rfftfreq(n, 1.0 / rate_hz)
        band = (freq >= lo) & (freq <= min(hi, 0.45 * rate_hz))
        for axis in range(3):
            spec = np.fft.rfft(rng.standard_normal(n))
            spec[~band] = 0.0
            v = np.fft.irfft(spec, n)
            rms = float(np.sqrt(np.mean(v**2)))
            if rms > 0:
                out[axis] = out[axis] + v * np.radians(p.vibration_deg) / rms
    return out[0], out[1], out[2]


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (N, 4) quaternions x y z w."""
    ax, ay, az, aw = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bx, by, bz, bw = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.column_stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def _quat_exp(rotvec: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions x y z w of rotation vectors (N, 3)."""
    ang = np.linalg.norm(rotvec, axis=1)
    half = 0.5 * ang
    k = np.where(ang > 1e-12, np.sin(half) / np.maximum(ang, 1e-300), 0.5 - ang**2 / 48.0)
    return np.column_stack([rotvec * k[:, None], np.cos(half)])


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of unit quaternions (N, 4) x y z w."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


class PoseSampler:
    """Fast pose look-up on the uniformly sampled true motion (slerp + linear, like
    ``Trajectory.interpolate``) for a sensor rigidly attached to the body: ``T_map_sensor =
    T_map_imu(t) @ T_imu_sensor``."""

    def __init__(self, motion: TrueMotion, T_imu_sensor: np.ndarray | None = None) -> None:
        from scipy.spatial.transform import Rotation

        self.t0 = float(motion.stamps[0])
        # from the span, not a median step: unix stamps carry only ~0.2 us of float64 resolution
        self.rate = (len(motion.stamps) - 1) / float(motion.stamps[-1] - motion.stamps[0])
        T = motion.T_map_imu if T_imu_sensor is None else motion.T_map_imu @ T_imu_sensor
        R = Rotation.from_matrix(T[:, :3, :3])
        self.q = R.as_quat()
        self.p = T[:, :3, 3]
        self.n = len(T)
        self.steps = (R[:-1].inv() * R[1:]).as_rotvec()

    def rotation_position(self, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3, 3) rotations ``R_map_sensor`` and (M, 3) positions at ``stamps`` (s)."""
        x = (np.asarray(stamps, np.float64) - self.t0) * self.rate
        if x.size and (x.min() < -1e-6 or x.max() > self.n - 1 + 1e-6):
            raise ConfigError("pose requested outside the simulated drive")
        i = np.clip(np.floor(x).astype(np.int64), 0, self.n - 2)
        f = np.clip(x - i, 0.0, 1.0)
        q = _quat_mul(self.q[i], _quat_exp(self.steps[i] * f[:, None]))
        p = self.p[i] + (self.p[i + 1] - self.p[i]) * f[:, None]
        return _quat_matrix(q), p

    def poses(self, stamps: np.ndarray) -> np.ndarray:
        """(M, 4, 4) ``T_map_sensor`` at ``stamps``."""
        R, p = self.rotation_position(stamps)
        T = np.tile(np.eye(4), (len(R), 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = p
        return T
