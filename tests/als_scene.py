"""Small seeded city scenes for the ALS-feature, registration and loop tests (and the benchmark).

A street along the scene's x axis lined with box, L-shaped and pitched-roof buildings, plus an
optional bridge over a V-shaped valley and an open road. The whole scene is rotated by ``yaw_deg``
about z so that nothing lines up with voxel grids. ALS is simulated top-down (small across-track
scan angle, so few façade returns) with LAS classes; MLS submaps are ray-cast from a vehicle at
street level and returned in the submap's anchor frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

GROUND, BUILDING, BRIDGE = 2, 6, 17


def tensor(a: np.ndarray) -> o3d.core.Tensor:
    """An Open3D tensor of a numpy array (the stubs only know the dtype/device overloads)."""
    return o3d.core.Tensor(np.ascontiguousarray(a))  # type: ignore[call-overload]


def _rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _mesh(vertices: list[list[float]] | np.ndarray, triangles: list[list[int]]) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh()
    m.vertices = o3d.utility.Vector3dVector(np.asarray(vertices, float))
    m.triangles = o3d.utility.Vector3iVector(np.asarray(triangles, np.int32))
    return m


def _box(x0: float, y0: float, z0: float, dx: float, dy: float, dz: float) -> o3d.geometry.TriangleMesh:
    b = o3d.geometry.TriangleMesh.create_box(dx, dy, dz)
    b.translate((x0, y0, z0))
    return b


def _pitched(x0: float, y0: float, dx: float, dy: float, eave: float, ridge: float) -> o3d.geometry.TriangleMesh:
    """Walls to ``eave`` and a gable roof with its ridge along x at height ``ridge``."""
    walls = _box(x0, y0, -1.0, dx, dy, eave + 1.0)
    ym = y0 + dy / 2
    v = [[x0, y0, eave], [x0 + dx, y0, eave], [x0 + dx, y0 + dy, eave], [x0, y0 + dy, eave],
         [x0, ym, ridge], [x0 + dx, ym, ridge]]
    t = [[0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2], [0, 4, 3], [1, 2, 5]]
    return walls + _mesh(v, t)


@dataclass
class Scene:
    """Triangle meshes in the map frame with a LAS class per mesh."""

    meshes: list[o3d.geometry.TriangleMesh]
    classes: list[int]
    R_map_scene: np.ndarray  # (3, 3) rotation of the scene layout into the map frame
    street_half_length_m: float

    def raycasting(self) -> tuple[o3d.t.geometry.RaycastingScene, np.ndarray]:
        rc = o3d.t.geometry.RaycastingScene()
        cls = []
        for m, c in zip(self.meshes, self.classes, strict=True):
            rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
            cls.append(c)
        return rc, np.array(cls, np.uint8)

    def to_map(self, p_scene: np.ndarray) -> np.ndarray:
        return p_scene @ self.R_map_scene.T


def make_city(seed: int = 7, *, half_length_m: float = 90.0, yaw_deg: float = 20.0,
              bridge: bool = False, open_road: bool = False) -> Scene:
    """Street along scene-x from -half_length to +half_length, buildings on both sides.

    With ``bridge`` a 400 m bridge (deck at z = 0, parapets) continues the street east of the city,
    over a valley whose banks slope across y. With ``open_road`` the far west is a flat open area.
    """
    rng = np.random.default_rng(seed)
    meshes: list[o3d.geometry.TriangleMesh] = []
    classes: list[int] = []
    L = half_length_m
    x_end = L + (420.0 if bridge else 0.0)
    x_start = -L - (160.0 if open_road else 0.0)
    # ground: the city block at z = 0 with a slight tilt, the valley under the bridge
    g = 0.01
    ground = _mesh([[x_start - 60, -80, g * (x_start - 60)], [L + 5, -80, g * (L + 5)],
                    [L + 5, 80, g * (L + 5)], [x_start - 60, 80, g * (x_start - 60)]], [[0, 1, 2], [0, 2, 3]])
    meshes.append(ground)
    classes.append(GROUND)
    if bridge:
        zb = -14.0
        v = [[L + 5, -80, 10.0], [x_end + 60, -80, 10.0], [L + 5, 0, zb], [x_end + 60, 0, zb],
             [L + 5, 80, 10.0], [x_end + 60, 80, 10.0]]
        meshes.append(_mesh(v, [[0, 1, 3], [0, 3, 2], [2, 3, 5], [2, 5, 4]]))
        classes.append(GROUND)
        deck = _box(L + 5, -6.0, g * L - 0.8, x_end - L - 5, 12.0, 0.8)
        par_s = _box(L + 5, -6.0, g * L, x_end - L - 5, 0.3, 1.1)
        par_n = _box(L + 5, 5.7, g * L, x_end - L - 5, 0.3, 1.1)
        meshes.append(deck + par_s + par_n)
        classes.append(BRIDGE)
    for side in (-1.0, 1.0):
        x = -L + rng.uniform(0, 4)
        while x < L - 8:
            w = rng.uniform(9, 20)
            d = rng.uniform(10, 18)
            h = rng.uniform(6, 22)
            y0 = 9.0 + rng.uniform(0, 3) if side > 0 else -9.0 - rng.uniform(0, 3) - d
            kind = rng.choice(["box", "L", "pitched"], p=[0.4, 0.3, 0.3])
            if kind == "box":
                m = _box(x, y0, -1.0, w, d, h + 1.0)
            elif kind == "L":
                m = _box(x, y0, -1.0, w, d, h + 1.0)
                ext = rng.uniform(6, 10)
                ye = y0 + d if side > 0 else y0 - ext
                m += _box(x, ye, -1.0, w * 0.45, ext, h + 1.0)
            else:
                m = _pitched(x, y0, w, d, h, h + rng.uniform(2.5, 5.0))
            meshes.append(m)
            classes.append(BUILDING)
            x += w + rng.uniform(3, 9)
    R = _rot_z(yaw_deg)
    for m in meshes:
        m.rotate(R, center=(0.0, 0.0, 0.0))
    return Scene(meshes, classes, R, L)


def sample_als(scene: Scene, *, spacing_m: float = 0.3, x_range: tuple[float, float] | None = None,
               half_width_m: float = 45.0, max_angle_deg: float = 12.0, noise_m: float = 0.02,
               seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Airborne scan: jittered grid of top-down rays with an across-track scan angle.

    Returns points_map (N, 3) float64 and LAS classification (N,) uint8.
    """
    rng = np.random.default_rng(seed)
    x0, x1 = x_range if x_range is not None else (-scene.street_half_length_m - 20, scene.street_half_length_m + 20)
    xs = np.arange(x0, x1, spacing_m)
    ys = np.arange(-half_width_m, half_width_m, spacing_m)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    n = X.size
    P = np.c_[X.ravel(), Y.ravel(), np.zeros(n)] + np.c_[rng.uniform(-0.3, 0.3, (n, 2)) * spacing_m, np.zeros(n)]
    ang = np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg, n))
    d_scene = np.c_[np.zeros(n), np.sin(ang), -np.cos(ang)]
    o_scene = P - 600.0 * d_scene
    rays = np.c_[scene.to_map(o_scene), scene.to_map(d_scene)].astype(np.float32)
    rc, cls = scene.raycasting()
    ans = rc.cast_rays(tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    gid = ans["geometry_ids"].numpy()
    ok = np.isfinite(t)
    pts = rays[ok, :3].astype(np.float64) + t[ok, None] * rays[ok, 3:].astype(np.float64)
    pts += rng.normal(0, noise_m, pts.shape)
    return pts, cls[gid[ok]]


def pose(scene: Scene, x_scene: float, y_scene: float = 0.0, heading_deg: float = 0.0, z: float = 0.0) -> np.ndarray:
    """(4, 4) T_map_anchor of a vehicle at scene coordinates, x axis along the heading."""
    T = np.eye(4)
    T[:3, :3] = scene.R_map_scene @ _rot_z(heading_deg)
    T[:3, 3] = scene.to_map(np.array([x_scene, y_scene, z]))
    return T


def sample_mls(scene: Scene, T_map_anchor: np.ndarray, *, length_m: float = 50.0, step_m: float = 2.5,
               lane_y_m: float = 0.0, heading_deg: float = 0.0, sensor_height_m: float = 1.9,
               max_range_m: float = 60.0, noise_m: float = 0.015, voxel_m: float = 0.2,
               seed: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """A submap: 32-ring scans every ``step_m`` along the anchor's x axis, aggregated in the anchor frame.

    Returns points_anchor (M, 3) float64 (voxelized) and a ground mask (M,) bool (hits on ground or deck).
    """
    rng = np.random.default_rng(seed)
    rc, cls = scene.raycasting()
    elev = np.deg2rad(np.linspace(-25, 15, 32))
    az = np.deg2rad(np.arange(0, 360, 0.6))
    E, A = np.meshgrid(elev, az, indexing="ij")
    d_sensor = np.c_[(np.cos(E) * np.cos(A)).ravel(), (np.cos(E) * np.sin(A)).ravel(), np.sin(E).ravel()]
    R = T_map_anchor[:3, :3]
    out, lab = [], []
    for s in np.arange(-length_m / 2, length_m / 2 + 1e-9, step_m):
        o_anchor = np.array([s, lane_y_m, 0.0])
        o_map = R @ o_anchor + T_map_anchor[:3, 3]
        # the vehicle sits on the surface below it
        down = rc.cast_rays(tensor(np.r_[o_map + [0, 0, 5.0], [0, 0, -1.0]][None].astype(np.float32)))
        zg = o_map[2] + 5.0 - float(down["t_hit"].numpy()[0])
        o_map = np.r_[o_map[:2], zg + sensor_height_m]
        d_map = d_sensor @ R.T
        rays = np.c_[np.repeat(o_map[None], len(d_map), 0), d_map].astype(np.float32)
        ans = rc.cast_rays(tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        ok = np.isfinite(t) & (t < max_range_m) & (t > 1.0)
        p = o_map + t[ok, None] * d_map[ok]
        out.append(p + rng.normal(0, noise_m, p.shape))
        gid = ans["geometry_ids"].numpy()[ok]
        normal_z = np.abs(ans["primitive_normals"].numpy()[ok][:, 2])
        lab.append((cls[gid] == GROUND) | ((cls[gid] == BRIDGE) & (normal_z > 0.9)))
    pts_map = np.concatenate(out)
    ground = np.concatenate(lab)
    T_anchor_map = np.linalg.inv(T_map_anchor)
    pts = pts_map @ T_anchor_map[:3, :3].T + T_anchor_map[:3, 3]
    # voxelize (first point per voxel, keeps labels aligned)
    key = np.floor(pts / voxel_m).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return pts[first], ground[first]


def perturb(T: np.ndarray, rng: np.random.Generator, *, horiz_m: float = 5.0, vert_m: float = 2.0,
            yaw_deg: float = 3.0, tilt_deg: float = 0.3) -> np.ndarray:
    """T with a random error: horizontal offset of norm up to ``horiz_m``, vertical, heading, small tilt."""
    r = horiz_m * np.sqrt(rng.uniform(0.3, 1.0))
    phi = rng.uniform(0, 2 * np.pi)
    dz = rng.uniform(-vert_m, vert_m)
    rot = o3d.geometry.get_rotation_matrix_from_xyz(
        np.deg2rad([rng.uniform(-tilt_deg, tilt_deg), rng.uniform(-tilt_deg, tilt_deg), rng.uniform(-yaw_deg, yaw_deg)]))
    Tp = T.copy()
    Tp[:3, :3] = rot @ T[:3, :3]
    Tp[:3, 3] = T[:3, 3] + [r * np.cos(phi), r * np.sin(phi), dz]
    return Tp


def make_terrace(*, yaw_deg: float = 20.0) -> Scene:
    """A terraced block on open ground, along scene-x: houses A (x 0..10) and B (10..20) with flat roofs
    at 12 m, C (20..30) at 6 m, all 12 m deep (y 0..12); B and C share a wall whose part above C's roof
    is a real wall, A and B share one that nobody sees. Rotated by ``yaw_deg`` about z."""
    ground = _mesh([[-40, -40, 0.0], [70, -40, 0.0], [70, 52, 0.0], [-40, 52, 0.0]], [[0, 1, 2], [0, 2, 3]])
    block = _box(0.0, 0.0, -1.0, 10.0, 12.0, 13.0) + _box(10.0, 0.0, -1.0, 10.0, 12.0, 13.0) \
        + _box(20.0, 0.0, -1.0, 10.0, 12.0, 7.0)
    R = _rot_z(yaw_deg)
    meshes = [ground, block]
    for m in meshes:
        m.rotate(R, center=(0.0, 0.0, 0.0))
    return Scene(meshes, [GROUND, BUILDING], R, 15.0)


def corridor_store(folder: Path, pts: np.ndarray, cls: np.ndarray) -> Path:
    """ALS points (N, 3) and classes (N,) as a corridor cell store (the columns
    agloc.build.steps.stage_als writes); returns its index file."""
    from agloc.als.cells import CellStoreWriter
    from agloc.als.corridor import ALS_POINT_COLUMNS

    n = len(pts)
    with CellStoreWriter(folder, 10.0, ALS_POINT_COLUMNS, xy_column="points_enu") as w:
        w.add({"points_enu": pts, "classification": cls.astype(np.uint8), "intensity": np.zeros(n, np.uint16),
               "return_number": np.ones(n, np.uint8), "number_of_returns": np.ones(n, np.uint8)})
    return folder / "index.npz"
