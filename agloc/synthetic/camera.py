"""The camera: a pinhole with plumb_bob distortion, rendering the city by ray casting.

Each pixel's ray is the undistorted direction of the pixel centre (OpenCV convention: pixel
(u, v) centre at integer coordinates, camera frame x right, y down, z forward). A hit is shaded
by a sun (Lambert) plus ambient light and coloured by a procedural texture that is a function of
the 3D surface point (value noise at several scales, windows on façades, lane and crossing
markings on roads, paving on sidewalks, leaves on crowns), so the same point looks the same
from every frame and features can be matched between images.

Images: (H, W, 3) uint8 RGB. Depth: (H, W) float32, metres along the camera z axis, inf for sky.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agloc.synthetic.scene import (
    MAT_CONCRETE,
    MAT_CROWN,
    MAT_FACADE,
    MAT_GRASS,
    MAT_ROAD,
    MAT_ROOF,
    MAT_SIDEWALK,
    MAT_TRUNK,
    CityLayout,
    SceneMesh,
    street_distance,
)

_SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics in pixels and plumb_bob distortion (k1, k2, p1, p2, k3)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, p1, p2, k3 = self.distortion
        r2 = x * x + y * y
        radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points_cam (N, 3) camera frame -> (pixel coordinates (N, 2) float, depth z (N,))."""
        p = np.asarray(points_cam, np.float64)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = p[:, 0] / z, p[:, 1] / z
        xd, yd = self._distort(x, y)
        return np.column_stack([self.fx * xd + self.cx, self.fy * yd + self.cy]), z

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) float64 camera-frame ray directions with z = 1 through every pixel centre."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        xd = (u - self.cx) / self.fx
        yd = (v - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        for _ in range(30):  # fixed-point inversion of the distortion, converges for mild lenses
            dx, dy = self._distort(x, y)
            x = x + (xd - dx)
            y = y + (yd - dy)
        return np.stack([x, y, np.ones_like(x)], axis=-1)


@dataclass
class Render:
    """rgb (H, W, 3) uint8; depth (H, W) float32 z-depth m (inf = sky); normal (H, W, 3) float32
    unit surface normals in the map frame facing the camera (zeros for sky; an empty array when
    rendered without geometry); triangle (H, W) int64 (-1 = sky)."""

    rgb: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    triangle: np.ndarray


class Renderer:
    """Renders one camera model's view of a mesh from any pose (pixel rays cached)."""

    def __init__(self, mesh: SceneMesh, layout: CityLayout, camera: CameraModel) -> None:
        self.mesh = mesh
        self.layout = layout
        self.camera = camera
        rays = camera.pixel_rays().reshape(-1, 3)
        self._unit32 = (rays / np.linalg.norm(rays, axis=1, keepdims=True)).astype(np.float32)

    def render(self, T_map_cam: np.ndarray, geometry: bool = True) -> Render:
        """The view from the camera pose ``T_map_cam`` (4, 4); ``geometry=False`` skips the normal
        image (what the bag writer needs is the colour image only)."""
        import open3d as o3d

        cam = self.camera
        R = T_map_cam[:3, :3].astype(np.float32)
        origin = T_map_cam[:3, 3]
        rays = np.empty((len(self._unit32), 6), np.float32)
        rays[:, :3] = origin
        np.matmul(self._unit32, R.T, out=rays[:, 3:])
        ans = self.mesh.raycaster().cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        tri = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), -1)
        nrm = ans["primitive_normals"].numpy()
        d_w = rays[:, 3:]
        depth = np.where(hit, t * self._unit32[:, 2], np.float32(np.inf)).astype(np.float32)
        t0 = np.where(hit, t, 0.0).astype(np.float32)
        nrm *= -np.sign(np.einsum("ij,ij->i", nrm, d_w))[:, None]  # normals face the camera
        pts = origin + d_w * t0[:, None]
        albedo = surface_albedo(self.mesh, self.layout, pts, np.maximum(tri, 0))
        shade = (0.5 + 0.6 * np.clip(nrm @ _SUN.astype(np.float32), 0.0, 1.0))[:, None]
        up = np.clip(d_w[:, 2:3], 0.0, 1.0)  # sky: brighter towards the horizon
        sky = np.array([0.62, 0.75, 0.95], np.float32) - up * np.array([0.25, 0.2, 0.05], np.float32)
        rgb = np.where(hit[:, None], albedo * shade, sky)
        img = (np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8).reshape(cam.height, cam.width, 3)
        normal = np.zeros((0, 0, 3), np.float32)
        if geometry:
            normal = np.where(hit[:, None], nrm, 0.0).astype(np.float32).reshape(cam.height, cam.width, 3)
        return Render(img, depth.reshape(cam.height, cam.width), normal, tri.reshape(cam.height, cam.width))


_LATTICE = np.random.default_rng(20190517).random(1 << 16)


def _hash(ix: np.ndarray | int, iy: np.ndarray | int, iz: np.ndarray | int, seed: int) -> np.ndarray:
    """A pseudo-random value in [0, 1) for each integer lattice point (a table lookup)."""
    h = (np.asarray(ix, np.int64) * 73856093) ^ (np.asarray(iy, np.int64) * 19349663) \
        ^ (np.asarray(iz, np.int64) * 83492791) ^ (seed * 2654435761)
    return _LATTICE[(h ^ (h >> 16)) & 0xFFFF]


def value_noise(p: np.ndarray, scale_m: float, seed: int) -> np.ndarray:
    """(N,) smooth value noise in [0, 1] of 3D points (N, 3) with feature size ``scale_m``."""
    q = p / scale_m
    i = np.floor(q)
    f = q - i
    f = f * f * (3 - 2 * f)
    i = i.astype(np.int64)
    out = np.zeros(len(p))
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1 - f[:, 2]
                out += wx * wy * wz * _hash(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


def value_noise_2d(uv: np.ndarray, scale_m: float, seed: int) -> np.ndarray:
    """(N,) smooth value noise in [0, 1] of surface coordinates (N, 2) with feature size ``scale_m``."""
    q = uv / scale_m
    i = np.floor(q)
    f = q - i
    f = f * f * (3 - 2 * f)
    i = i.astype(np.int64)
    a = _hash(i[:, 0], i[:, 1], 0, seed)
    b = _hash(i[:, 0] + 1, i[:, 1], 0, seed)
    c = _hash(i[:, 0], i[:, 1] + 1, 0, seed)
    d = _hash(i[:, 0] + 1, i[:, 1] + 1, 0, seed)
    top = a + (b - a) * f[:, 0]
    bot = c + (d - c) * f[:, 0]
    return top + (bot - top) * f[:, 1]


_FACADE_COLOURS = np.array([[0.78, 0.74, 0.66], [0.62, 0.60, 0.58], [0.72, 0.56, 0.46], [0.85, 0.84, 0.80],
                            [0.55, 0.62, 0.66], [0.70, 0.68, 0.52], [0.60, 0.47, 0.42], [0.80, 0.77, 0.72]])


def surface_albedo(mesh: SceneMesh, layout: CityLayout, points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(N, 3) RGB albedo in [0, 1] of surface points (N, 3) on triangles (N,)."""
    mat = mesh.material[tri]
    points = np.asarray(points, np.float64)
    out = np.zeros((len(points), 3), np.float32)
    # texture coordinates on the surface: (along the wall, height) on walls, (x, y) elsewhere
    wall = mesh.is_wall[tri]
    s_wall = np.einsum("ij,ij->i", points, mesh.tangent[tri])
    uv = np.where(wall[:, None], np.column_stack([s_wall, points[:, 2]]), points[:, :2])
    n1 = value_noise_2d(uv, 0.15, 1)
    n2 = value_noise_2d(uv, 2.0, 2)

    m = mat == MAT_ROAD
    if m.any():
        p = points[m]
        uv = layout.unwarp(p[:, :2])
        dist, along, _ = street_distance(layout, uv)
        g = 0.26 + 0.10 * n1[m] + 0.08 * n2[m]
        half = layout.street_width_m / 2.0
        centre = (dist < 0.12) & (np.mod(along, 6.0) < 3.0)
        edge = np.abs(dist - (half - 0.6)) < 0.1
        P = layout.pitch_m
        to_junction = np.abs(along - P * np.round(along / P))
        zebra = (to_junction > half + 1.0) & (to_junction < half + 4.0) & (np.mod(dist, 1.2) < 0.6) & (dist < half - 1)
        g = np.where(centre | edge | zebra, 0.85 + 0.05 * n1[m], g)
        out[m] = g[:, None] * np.array([1.0, 1.0, 1.02])
    m = mat == MAT_SIDEWALK
    if m.any():
        p = points[m]
        tile = (np.mod(p[:, 0], 0.6) < 0.04) | (np.mod(p[:, 1], 0.6) < 0.04)
        g = 0.55 + 0.12 * n1[m] + 0.1 * n2[m] - 0.18 * tile
        out[m] = g[:, None] * np.array([1.0, 0.97, 0.92])
    m = mat == MAT_GRASS
    if m.any():
        out[m] = np.column_stack([0.25 + 0.1 * n1[m], 0.45 + 0.2 * n1[m] * n2[m], 0.18 + 0.05 * n2[m]])
    m = mat == MAT_FACADE
    if m.any():
        p = points[m]
        obj = mesh.object_id[tri[m]]
        base = _FACADE_COLOURS[np.mod(obj * 7 + 3, len(_FACADE_COLOURS))]
        s = s_wall[m]
        wpitch = 2.6 + 0.6 * _hash(obj, obj, obj, 5)
        fx = np.mod(s / wpitch, 1.0)
        fz = np.mod(p[:, 2] / 3.3, 1.0)
        window = (fx > 0.18) & (fx < 0.82) & (fz > 0.28) & (fz < 0.85)
        wid = _hash(np.floor(s / wpitch), np.floor(p[:, 2] / 3.3), obj, 11)
        glass = np.column_stack([0.18 + 0.3 * wid, 0.22 + 0.3 * wid, 0.28 + 0.3 * wid])
        wall = base * (0.8 + 0.25 * n2[m] + 0.1 * n1[m])[:, None]
        out[m] = np.where(window[:, None], glass, wall)
    m = mat == MAT_ROOF
    if m.any():
        out[m] = (0.42 + 0.15 * n1[m] + 0.15 * n2[m])[:, None] * np.array([0.95, 0.9, 0.88])
    m = mat == MAT_CROWN
    if m.any():
        leaf = value_noise(points[m], 0.12, 3)
        out[m] = np.column_stack([0.12 + 0.12 * leaf, 0.30 + 0.25 * leaf * n1[m], 0.10 + 0.06 * leaf])
    m = mat == MAT_TRUNK
    if m.any():
        out[m] = (0.3 + 0.1 * n1[m])[:, None] * np.array([1.0, 0.75, 0.5])
    m = mat == MAT_CONCRETE
    if m.any():
        out[m] = (0.62 + 0.15 * n1[m] + 0.12 * n2[m])[:, None] * np.array([1.0, 0.98, 0.95])
    return np.clip(out, 0.0, 1.0)
