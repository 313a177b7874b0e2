"""The procedural city: streets, terrain, buildings, trees, an overpass and a viaduct, as one mesh.

The street grid lives in "grid coordinates" (metres, street centre lines every ``pitch_m``); a
smooth warp bends the north-south streets into gentle curves when the grid is placed in the city
ENU frame. The terrain is a hill (slopes under 10 %) on a slight tilt. Buildings (8 to 120 m,
flat or pitched roofs, boxes, L-shapes and courtyards) fill the blocks, and about a quarter of
the blocks are terraced (``TERRACE_BLOCK_SHARE``): a ring of narrow houses wall to wall around a
courtyard garden, their roofs stepping by storeys from house to house; trees line the
sidewalks and fill small parks; a pedestrian overpass crosses the first street of the drive and
an elevated road runs along the street the drive takes back west.

Every triangle carries a material (texture and LiDAR reflectivity), an object id (building or
tree) and an ASPRS class (2 ground, 5 vegetation, 6 building, 1 other), so the ALS, MLS and
camera simulators all read one description. Two epochs can differ (buildings demolished or new,
trees grown) for the ALS-vs-MLS change test.

Coordinates: ``vertices`` (V, 3) float64, metres, city ENU frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from agloc.errors import ConfigError
from agloc.synthetic.trajectory import Route

MAT_ROAD, MAT_SIDEWALK, MAT_FACADE, MAT_ROOF, MAT_CROWN, MAT_TRUNK, MAT_CONCRETE, MAT_GRASS, MAT_CAR = range(9)
CLASS_OF_MATERIAL = np.array([2, 2, 6, 6, 5, 5, 1, 2, 1], dtype=np.uint8)
"""ASPRS LAS class of each material (ground 2, high vegetation 5, building 6, unclassified 1)."""
REFLECTIVITY = np.array([0.12, 0.28, 0.45, 0.30, 0.55, 0.25, 0.40, 0.50, 0.35])
"""Near-infrared reflectivity of each material (LiDAR intensity), 0..1."""

TERRACE_BLOCK_SHARE = 0.25
"""Share of the city's blocks that are terraced (``build_scene``'s default)."""
TERRACE_ID_BASE = 500_000
"""Object ids of terraced houses: 500,000 + 1000 k + n for house n of terraced block k (detached
buildings and trees count up from 1, parked cars from ``CAR_ID_BASE``)."""
STOREY_M = 3.2
"""Storey height of a terraced house, m: the roofs of a terrace step by whole storeys."""

Epoch = Literal["als", "mls"]


@dataclass(frozen=True)
class CityLayout:
    """The analytic parts of the city: grid, warp and terrain."""

    pitch_m: float
    street_width_m: float = 16.0
    setback_m: float = 3.0
    warp_amp_m: float = 8.0
    warp_wavelength_m: float = 520.0
    hill_xy: tuple[float, float] = (0.0, 0.0)
    hill_height_m: float = 20.0
    hill_sigma_m: float = 160.0
    tilt: tuple[float, float] = (0.006, -0.004)

    def warp(self, uv: np.ndarray) -> np.ndarray:
        """Grid metres (M, 2) -> city ENU x, y (M, 2): x bends with y (curved north-south streets)."""
        uv = np.asarray(uv, dtype=np.float64)
        out = uv.copy()
        out[..., 0] = uv[..., 0] + self.warp_amp_m * np.sin(2 * np.pi * uv[..., 1] / self.warp_wavelength_m)
        return out

    def unwarp(self, xy: np.ndarray) -> np.ndarray:
        """City ENU x, y (M, 2) -> grid metres (M, 2); exact, the warp only shifts x by a function of y."""
        xy = np.asarray(xy, dtype=np.float64)
        out = xy.copy()
        out[..., 0] = xy[..., 0] - self.warp_amp_m * np.sin(2 * np.pi * xy[..., 1] / self.warp_wavelength_m)
        return out

    def terrain(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height (ENU z, m) at ENU x, y."""
        dx = np.asarray(x) - self.hill_xy[0]
        dy = np.asarray(y) - self.hill_xy[1]
        hill = self.hill_height_m * np.exp(-(dx**2 + dy**2) / (2 * self.hill_sigma_m**2))
        return hill + self.tilt[0] * np.asarray(x) + self.tilt[1] * np.asarray(y)

    def terrain_gradient(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(M, 2) slope dz/dx, dz/dy of the terrain."""
        dx = np.asarray(x) - self.hill_xy[0]
        dy = np.asarray(y) - self.hill_xy[1]
        hill = self.hill_height_m * np.exp(-(dx**2 + dy**2) / (2 * self.hill_sigma_m**2))
        g = -hill / self.hill_sigma_m**2
        return np.column_stack([g * dx + self.tilt[0], g * dy + self.tilt[1]])

    def max_slope(self) -> float:
        """Steepest terrain slope, dimensionless (the hill's steepest flank plus the tilt)."""
        return self.hill_height_m / self.hill_sigma_m * np.exp(-0.5) + float(np.hypot(*self.tilt))


@dataclass
class Building:
    """A building: one or more boxes (grid coordinates u0, v0, u1, v1) sharing base and top."""

    id: int
    kind: Literal["box", "L", "courtyard", "pitched", "terrace"]
    boxes: list[tuple[float, float, float, float]]
    base_z: float
    top_z: float
    ridge_m: float = 0.0
    epoch: Literal["both", "als", "mls"] = "both"
    terrace: int = 0
    """The terraced block a ``terrace`` house belongs to (its neighbours share its walls), 0 for none."""


@dataclass
class Tree:
    id: int
    xy: tuple[float, float]
    base_z: float
    trunk_m: float
    crown_m: float


@dataclass
class SceneMesh:
    """One epoch of the city as a triangle mesh with per-triangle labels.

    vertices: (V, 3) float64, metres, ENU. triangles: (T, 3) int32. material: (T,) uint8.
    object_id: (T,) int32 (building or tree id, -1 for ground and structures).
    tangent: (T, 3) float32, a horizontal unit vector along each wall (texture axis).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    material: np.ndarray
    object_id: np.ndarray
    tangent: np.ndarray
    _raycaster: Any = field(default=None, repr=False)
    _is_wall: np.ndarray | None = field(default=None, repr=False)

    @property
    def is_wall(self) -> np.ndarray:
        """(T,) bool: the triangle is steeper than 60 degrees (textured along the wall)."""
        if self._is_wall is None:
            v = self.vertices[self.triangles]
            n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
            self._is_wall = np.abs(n[:, 2]) < 0.5 * np.linalg.norm(n, axis=1)
        return self._is_wall

    @property
    def classification(self) -> np.ndarray:
        """(T,) uint8 ASPRS class of each triangle."""
        return CLASS_OF_MATERIAL[self.material]

    def raycaster(self) -> Any:
        """An open3d ``RaycastingScene`` holding the mesh (built once)."""
        if self._raycaster is None:
            import open3d as o3d

            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(o3d.core.Tensor.from_numpy(np.ascontiguousarray(self.vertices, np.float32)),
                             o3d.core.Tensor.from_numpy(np.ascontiguousarray(self.triangles, np.uint32)))
            self._raycaster = rc
        return self._raycaster

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hits of rays: (t (N,) float32 distance in units of |direction|, inf on a miss;
        triangle (N,) int64, -1 on a miss; normal (N, 3) float32, unit, as wound)."""
        import open3d as o3d

        rays = np.concatenate([np.asarray(origins, np.float32).reshape(-1, 3),
                               np.asarray(directions, np.float32).reshape(-1, 3)], axis=1)
        ans = self.raycaster().cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays)))
        t = ans["t_hit"].numpy()
        tri = ans["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        tri[~hit] = -1
        return t, tri, ans["primitive_normals"].numpy()

    def occluded(self, origins: np.ndarray, targets: np.ndarray, tolerance_m: float = 0.3) -> np.ndarray:
        """(N,) bool: something lies between each origin and target (more than ``tolerance_m`` short)."""
        d = np.asarray(targets, np.float64) - np.asarray(origins, np.float64)
        dist = np.linalg.norm(d, axis=1)
        t, _, _ = self.cast(origins, d / dist[:, None])
        return t < dist - tolerance_m


@dataclass
class Scene:
    """The city description from which every epoch's mesh is built.

    extent: (xmin, ymin, xmax, ymax), metres, ENU: the area with buildings and ALS coverage.
    checkpoint_candidates: (kind, (3,) ENU point) of building and overpass corners; the simulator
    keeps the ones visible from the drive.
    """

    layout: CityLayout
    extent: tuple[float, float, float, float]
    buildings: list[Building]
    trees: list[Tree]
    parks: list[tuple[float, float, float, float]]
    overpass: tuple[float, float, float, float, float, float]
    viaduct_v: float
    ground_cell_m: float
    vegetation_growth: float
    checkpoint_candidates: list[tuple[str, np.ndarray]] = field(default_factory=list)
    _meshes: dict[str, SceneMesh] = field(default_factory=dict, repr=False)

    def mesh(self, epoch: Epoch = "mls") -> SceneMesh:
        """The mesh of the city as the ``epoch`` sensor saw it (built once per epoch)."""
        if epoch not in self._meshes:
            self._meshes[epoch] = _build_mesh(self, epoch)
        return self._meshes[epoch]


class _MeshBuilder:
    def __init__(self, layout: CityLayout) -> None:
        self.layout = layout
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.mat: list[np.ndarray] = []
        self.obj: list[np.ndarray] = []
        self.tan: list[np.ndarray] = []
        self.n = 0

    def add(self, verts: np.ndarray, tris: np.ndarray, mat: np.ndarray | int, obj: int,
            tangent: np.ndarray | None = None) -> None:
        tris = np.asarray(tris, dtype=np.int64)
        k = len(tris)
        self.v.append(np.asarray(verts, dtype=np.float64))
        self.f.append(tris + self.n)
        self.mat.append(np.broadcast_to(np.asarray(mat, np.uint8), (k,)).copy())
        self.obj.append(np.full(k, obj, np.int32))
        if tangent is None:
            tangent = np.tile([1.0, 0.0, 0.0], (k, 1))
        self.tan.append(np.asarray(tangent, np.float32).reshape(k, 3))
        self.n += len(verts)

    def box(self, u0: float, v0: float, u1: float, v1: float, z0: float, z1: float, side: int, top: int,
            obj: int, bottom: bool = False) -> None:
        """A box on the grid (warped corners), walls labelled ``side``, roof ``top``."""
        xy = self.layout.warp(np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]]))
        verts = np.concatenate([np.column_stack([xy, np.full(4, z0)]), np.column_stack([xy, np.full(4, z1)])])
        tris, mats, tans = [], [], []
        for k in range(4):
            a, b = k, (k + 1) % 4
            tris += [[a, b, b + 4], [a, b + 4, a + 4]]
            e = xy[b] - xy[a]
            e = np.array([e[0], e[1], 0.0]) / np.linalg.norm(e)
            tans += [e, e]
            mats += [side, side]
        tris += [[4, 5, 6], [4, 6, 7]]
        mats += [top, top]
        tans += [[1.0, 0, 0]] * 2
        if bottom:
            tris += [[0, 2, 1], [0, 3, 2]]
            mats += [side, side]
            tans += [[1.0, 0, 0]] * 2
        self.add(verts, np.array(tris), np.array(mats), obj, np.array(tans))

    def gable(self, u0: float, v0: float, u1: float, v1: float, z_eave: float, ridge: float, obj: int) -> None:
        """A pitched roof on a box footprint, ridge along the longer side."""
        if (u1 - u0) >= (v1 - v0):
            vm = 0.5 * (v0 + v1)
            g = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1], [u0, vm], [u1, vm]])
            tris = [[0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2], [0, 4, 3], [1, 2, 5]]
        else:
            um = 0.5 * (u0 + u1)
            g = np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1], [um, v0], [um, v1]])
            tris = [[0, 4, 5], [0, 5, 3], [1, 2, 5], [1, 5, 4], [0, 1, 4], [3, 5, 2]]
        xy = self.layout.warp(g)
        z = np.array([z_eave] * 4 + [z_eave + ridge] * 2)
        mats = [MAT_ROOF] * 4 + [MAT_FACADE] * 2
        verts = np.column_stack([xy, z])
        tans = []
        for t in tris:
            e = verts[t[1]] - verts[t[0]]
            e[2] = 0.0
            nrm = np.linalg.norm(e)
            tans.append(e / nrm if nrm > 1e-9 else np.array([1.0, 0, 0]))
        self.add(verts, np.array(tris), np.array(mats), obj, np.array(tans))

    def strip(self, centre_uv: np.ndarray, half_width: float, z_bottom: np.ndarray, thickness: float,
              mat: int, obj: int) -> None:
        """A deck (viaduct, overpass) following a grid centre line (M, 2) with bottoms (M,)."""
        c = np.asarray(centre_uv, np.float64)
        d = np.gradient(c, axis=0)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        nrm = np.column_stack([-d[:, 1], d[:, 0]])
        left = self.layout.warp(c + half_width * nrm)
        right = self.layout.warp(c - half_width * nrm)
        m = len(c)
        zb, zt = z_bottom, z_bottom + thickness
        ring = np.stack([np.column_stack([left, zb]), np.column_stack([right, zb]),
                         np.column_stack([right, zt]), np.column_stack([left, zt])], axis=1)  # (M, 4, 3)
        verts = ring.reshape(-1, 3)
        tris, tans = [], []
        for i in range(m - 1):
            e = verts[4 * (i + 1)] - verts[4 * i]
            e[2] = 0.0
            e /= np.linalg.norm(e)
            for k in range(4):
                a, b = 4 * i + k, 4 * i + (k + 1) % 4
                tris += [[a, b, b + 4], [a, b + 4, a + 4]]
                tans += [e, e]
        for base in (0, 4 * (m - 1)):
            tris += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
            tans += [[1.0, 0, 0]] * 2
        self.add(verts, np.array(tris), mat, obj, np.array(tans))

    def tree(self, t: Tree, growth: float, unit_sphere: tuple[np.ndarray, np.ndarray], rng: np.random.Generator,
             ) -> None:
        x, y = t.xy
        ang = np.linspace(0, 2 * np.pi, 7)[:-1]
        r = 0.18 * (1.0 + growth)
        ring = np.column_stack([x + r * np.cos(ang), y + r * np.sin(ang)])
        h = t.trunk_m * (1.0 + 0.5 * growth)
        verts = np.concatenate([np.column_stack([ring, np.full(6, t.base_z - 0.3)]),
                                np.column_stack([ring, np.full(6, t.base_z + h + 0.5)])])
        tris = []
        tans = []
        for k in range(6):
            a, b = k, (k + 1) % 6
            tris += [[a, b, b + 6], [a, b + 6, a + 6]]
            e = np.array([ring[b, 0] - ring[a, 0], ring[b, 1] - ring[a, 1], 0.0])
            tans += [e / np.linalg.norm(e)] * 2
        self.add(verts, np.array(tris), MAT_TRUNK, t.id, np.array(tans))
        sv, sf = unit_sphere
        cr = t.crown_m * (1.0 + growth)
        bumps = 1.0 + 0.18 * rng.standard_normal(len(sv))
        centre = np.array([x, y, t.base_z + h + 0.8 * cr])
        cv = centre + sv * (cr * bumps)[:, None] * np.array([1.0, 1.0, 0.85])
        self.add(cv, sf, MAT_CROWN, t.id)

    def finish(self) -> SceneMesh:
        return SceneMesh(np.concatenate(self.v), np.concatenate(self.f).astype(np.int32),
                         np.concatenate(self.mat), np.concatenate(self.obj), np.concatenate(self.tan))


def _unit_sphere() -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(1)
    v = np.asarray(m.vertices)
    return v / np.linalg.norm(v, axis=1, keepdims=True), np.asarray(m.triangles)


def street_distance(layout: CityLayout, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For grid points (M, 2): distance to the nearest centre line, the coordinate along that
    street, and whether the nearest street runs along u (east-west)."""
    P = layout.pitch_m
    du = np.abs(uv[:, 0] - P * np.round(uv[:, 0] / P))  # distance to a north-south street
    dv = np.abs(uv[:, 1] - P * np.round(uv[:, 1] / P))  # distance to an east-west street
    ew = dv < du
    dist = np.where(ew, dv, du)
    along = np.where(ew, uv[:, 0], uv[:, 1])
    return dist, along, ew


def _build_mesh(scene: Scene, epoch: Epoch) -> SceneMesh:
    lay = scene.layout
    b = _MeshBuilder(lay)
    # ground: a regular grid over the extent, pad so MLS rays near the edge still find ground
    xmin, ymin, xmax, ymax = scene.extent
    pad = 60.0
    cell = scene.ground_cell_m
    xs = np.arange(xmin - pad, xmax + pad + cell, cell)
    ys = np.arange(ymin - pad, ymax + pad + cell, cell)
    X, Y = np.meshgrid(xs, ys)
    verts = np.column_stack([X.ravel(), Y.ravel(), lay.terrain(X.ravel(), Y.ravel())])
    nx = len(xs)
    ii, jj = np.meshgrid(np.arange(len(ys) - 1), np.arange(nx - 1), indexing="ij")
    a = (ii * nx + jj).ravel()
    quads = np.stack([a, a + 1, a + nx + 1, a + nx], axis=1)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    cen = verts[tris].mean(axis=1)[:, :2]
    dist, _, _ = street_distance(lay, lay.unwarp(cen))
    mat = np.where(dist < lay.street_width_m / 2.0, MAT_ROAD, MAT_SIDEWALK).astype(np.uint8)
    if scene.parks:
        uvc = lay.unwarp(cen)
        for (u0, v0, u1, v1) in scene.parks:
            inside = (uvc[:, 0] > u0) & (uvc[:, 0] < u1) & (uvc[:, 1] > v0) & (uvc[:, 1] < v1)
            mat[inside] = MAT_GRASS
    b.add(verts, tris, mat, -1)
    for bd in scene.buildings:
        if bd.epoch not in ("both", epoch):
            continue
        for (u0, v0, u1, v1) in bd.boxes:
            b.box(u0, v0, u1, v1, bd.base_z, bd.top_z, MAT_FACADE, MAT_ROOF, bd.id)
            if bd.kind == "pitched":
                b.gable(u0, v0, u1, v1, bd.top_z, bd.ridge_m, bd.id)
    growth = scene.vegetation_growth if epoch == "mls" else 0.0
    rng = np.random.default_rng(9173)  # crown shapes: the same in both epochs
    sphere = _unit_sphere()
    for t in scene.trees:
        b.tree(t, growth, sphere, rng)
    _structures(scene, b)
    return b.finish()


def _structures(scene: Scene, b: _MeshBuilder) -> None:
    """The pedestrian overpass and the viaduct (elevated road) with their piers."""
    lay = scene.layout
    P, sw = lay.pitch_m, lay.street_width_m
    u0, v0, u1, v1, zb, zt = scene.overpass
    b.box(u0, v0, u1, v1, zb, zt, MAT_CONCRETE, MAT_CONCRETE, -2, bottom=True)
    for uu in (u0, u1 - 0.15):  # parapets along the deck
        b.box(uu, v0, uu + 0.15, v1, zt, zt + 1.1, MAT_CONCRETE, MAT_CONCRETE, -2)
    for vv in (v0, v1 - 0.8):  # piers on the sidewalks at both ends
        g = lay.warp(np.array([[0.5 * (u0 + u1), vv + 0.4]]))[0]
        ptz = float(lay.terrain(g[0], g[1]))
        b.box(u0 + 0.6, vv, u1 - 0.6, vv + 0.8, ptz - 0.5, zb, MAT_CONCRETE, MAT_CONCRETE, -2)
    # viaduct along the east-west street v = viaduct_v over the whole extent
    xmin, _, xmax, _ = scene.extent
    us = np.arange(xmin - 40.0, xmax + 40.0, 5.0)
    centre = np.column_stack([us, np.full(len(us), scene.viaduct_v)])
    xy = lay.warp(centre)
    zb_v = lay.terrain(xy[:, 0], xy[:, 1]) + 7.5
    b.strip(centre, 6.0, zb_v, 1.2, MAT_CONCRETE, -3)
    b.strip(centre + [0.0, 5.9], 0.1, zb_v + 1.2, 1.0, MAT_CONCRETE, -3)
    b.strip(centre - [0.0, 5.9], 0.1, zb_v + 1.2, 1.0, MAT_CONCRETE, -3)
    for up in np.arange(np.ceil((xmin - 40.0) / 30.0) * 30.0, xmax + 40.0, 30.0):
        if abs(up - P * np.round(up / P)) < sw / 2.0 + 3.0:
            continue  # no pier in a junction
        g = lay.warp(np.array([[up, scene.viaduct_v]]))[0]
        zb_p = float(lay.terrain(g[0], g[1]))
        for side in (-1.0, 1.0):
            vc = scene.viaduct_v + side * (sw / 2.0 + 1.6)
            b.box(up - 0.5, vc - 0.5, up + 0.5, vc + 0.5, zb_p - 0.5, zb_p + 7.5, MAT_CONCRETE, MAT_CONCRETE, -3)
        b.box(up - 0.6, scene.viaduct_v - sw / 2.0 - 2.3, up + 0.6, scene.viaduct_v + sw / 2.0 + 2.3,
              zb_p + 6.7, zb_p + 7.5, MAT_CONCRETE, MAT_CONCRETE, -3, bottom=True)


def build_scene(route: Route | Sequence[Route], rng: np.random.Generator, *, margin_m: float = 120.0,
                ground_cell_m: float = 2.0, epoch_change: float = 0.0, vegetation_growth: float = 0.15,
                terraces: np.random.Generator | None = None, terrace_share: float = TERRACE_BLOCK_SHARE) -> Scene:
    """A seeded city around ``route`` (or around every route of a multi-drive city: one city, one
    ALS flight, sized by the union of the routes' grid nodes; the routes share one grid).

    margin_m: how far buildings and ALS coverage reach beyond the route's blocks, m.
    epoch_change: fraction of buildings that exist in only one epoch (half demolished before the
    MLS drive, half built after the ALS flight); with it, trees grow by ``vegetation_growth``.
    terraces: the generator of the terraced blocks (``terrace_share`` of the blocks; none without
    it). A generator of its own, so the detached blocks, trees and ids of a city stay what they were
    without terraces: a terraced block still draws its lots from ``rng`` and drops them.
    """
    routes = [route] if isinstance(route, Route) else list(route)
    P, sw = routes[0].pitch_m, routes[0].street_width_m
    if any(r.pitch_m != P or r.street_width_m != sw for r in routes):
        raise ConfigError("build_scene: the routes of one city must share its grid (pitch and street width)")
    nodes = np.concatenate([r.nodes for r in routes])
    lo = nodes.min(axis=0) * P
    hi = nodes.max(axis=0) * P
    span = float(np.linalg.norm(hi - lo))
    hill = lo + (hi - lo) * np.array([0.75, 0.7]) + rng.uniform(-0.1, 0.1, 2) * max(span, 50.0)
    layout = CityLayout(pitch_m=P, street_width_m=sw, hill_xy=(float(hill[0]), float(hill[1])),
                        hill_height_m=float(rng.uniform(14.0, 20.0)))
    ext_lo = lo - margin_m - layout.warp_amp_m
    ext_hi = hi + margin_m + layout.warp_amp_m
    extent = (float(ext_lo[0]), float(ext_lo[1]), float(ext_hi[0]), float(ext_hi[1]))
    sb = layout.setback_m
    # structures: the overpass over the first street, the viaduct along the loop's north street
    ov_u = 0.55 * P
    ov_half = sw / 2.0 + 2.0
    g = layout.warp(np.array([[ov_u, 0.0]]))[0]
    z_ground = float(layout.terrain(g[0], g[1]))
    overpass = (ov_u - 1.6, -ov_half, ov_u + 1.6, ov_half, z_ground + 5.5, z_ground + 6.3)
    viaduct_v = 1.0 * P

    buildings: list[Building] = []
    trees: list[Tree] = []
    parks: list[tuple[float, float, float, float]] = []
    next_id = 1
    i_range = range(int(np.floor((ext_lo[0] + layout.warp_amp_m) / P)) - 1,
                    int(np.ceil((ext_hi[0] - layout.warp_amp_m) / P)) + 1)
    j_range = range(int(np.floor(ext_lo[1] / P)) - 1, int(np.ceil(ext_hi[1] / P)) + 1)
    inner = P - sw - 2 * sb
    n_lots = max(1, int(round(inner / 40.0)))
    gap = 4.0 if n_lots > 1 else 0.0
    lot = (inner - gap * (n_lots - 1)) / n_lots
    centre = 0.5 * (lo + hi)
    n_terraces = 0
    for i in i_range:
        for j in j_range:
            bu0 = i * P + sw / 2 + sb
            bv0 = j * P + sw / 2 + sb
            terraced = terraces is not None and terraces.random() < terrace_share
            kept = (len(buildings), len(trees), len(parks))
            for a in range(n_lots):
                for c in range(n_lots):
                    u0 = bu0 + a * (lot + gap)
                    v0 = bv0 + c * (lot + gap)
                    u1, v1 = u0 + lot, v0 + lot
                    mid = layout.warp(np.array([[0.5 * (u0 + u1), 0.5 * (v0 + v1)]]))[0]
                    if not (extent[0] < mid[0] < extent[2] and extent[1] < mid[1] < extent[3]):
                        continue
                    near = np.linalg.norm(np.array([0.5 * (u0 + u1), 0.5 * (v0 + v1)]) - centre)
                    r = rng.random()
                    if r < 0.1:  # a small park: grass and a few trees
                        parks.append((u0, v0, u1, v1))
                        for _ in range(int(rng.integers(3, 7))):
                            uv = np.array([rng.uniform(u0 + 3, u1 - 3), rng.uniform(v0 + 3, v1 - 3)])
                            xy = layout.warp(uv[None])[0]
                            trees.append(Tree(next_id, (float(xy[0]), float(xy[1])),
                                              float(layout.terrain(xy[0], xy[1])),
                                              float(rng.uniform(2.5, 4.5)), float(rng.uniform(2.0, 3.5))))
                            next_id += 1
                        continue
                    # tall towers near the drive make street canyons; heights 8..120 m
                    tall = np.exp(-near / max(2.0 * P, 120.0))
                    h = float(8.0 + 112.0 * rng.random() ** (3.0 - 1.5 * tall))
                    ins = rng.uniform(0.0, 3.0, 4)  # set the footprint in from the lot edges
                    fu0, fv0, fu1, fv1 = u0 + ins[0], v0 + ins[1], u1 - ins[2], v1 - ins[3]
                    kind_r = rng.random()
                    kind: Literal["box", "L", "courtyard", "pitched", "terrace"]
                    side = min(fu1 - fu0, fv1 - fv0)
                    boxes: list[tuple[float, float, float, float]]
                    ridge = 0.0
                    if kind_r < 0.2 and h < 30.0:
                        kind = "pitched"
                        boxes = [(fu0, fv0, fu1, fv1)]
                        ridge = float(rng.uniform(2.5, 5.0))
                    elif kind_r < 0.45 and side > 14.0:
                        kind = "L"
                        w = float(rng.uniform(0.4, 0.55)) * side
                        corner = int(rng.integers(4))
                        if corner == 0:
                            boxes = [(fu0, fv0, fu1, fv0 + w), (fu0, fv0 + w, fu0 + w, fv1)]
                        elif corner == 1:
                            boxes = [(fu0, fv0, fu1, fv0 + w), (fu1 - w, fv0 + w, fu1, fv1)]
                        elif corner == 2:
                            boxes = [(fu0, fv1 - w, fu1, fv1), (fu0, fv0, fu0 + w, fv1 - w)]
                        else:
                            boxes = [(fu0, fv1 - w, fu1, fv1), (fu1 - w, fv0, fu1, fv1 - w)]
                    elif kind_r < 0.65 and side > 26.0:
                        kind = "courtyard"
                        w = float(rng.uniform(7.0, 10.0))
                        boxes = [(fu0, fv0, fu1, fv0 + w), (fu0, fv1 - w, fu1, fv1),
                                 (fu0, fv0 + w, fu0 + w, fv1 - w), (fu1 - w, fv0 + w, fu1, fv1 - w)]
                        h = min(h, 45.0)
                    else:
                        kind = "box"
                        boxes = [(fu0, fv0, fu1, fv1)]
                    corners = layout.warp(np.array([[fu0, fv0], [fu1, fv0], [fu1, fv1], [fu0, fv1]]))
                    zc = layout.terrain(corners[:, 0], corners[:, 1])
                    epoch: Literal["both", "als", "mls"] = "both"
                    if epoch_change > 0 and rng.random() < epoch_change:
                        epoch = "als" if rng.random() < 0.5 else "mls"
                    buildings.append(Building(next_id, kind, boxes, float(zc.min()) - 1.0, float(zc.max()) + h,
                                              ridge, epoch))
                    next_id += 1
            if terraced and terraces is not None:
                houses = _terraced_block(layout, (bu0, bv0, bu0 + inner, bv0 + inner), extent, terraces,
                                         TERRACE_ID_BASE + 1000 * (n_terraces + 1),
                                         n_terraces + 1, epoch_change)
                if houses:
                    del buildings[kept[0]:], trees[kept[1]:], parks[kept[2]:]
                    buildings.extend(houses)
                    n_terraces += 1
    # street trees along the sidewalks, not in junctions, under the viaduct or at the overpass
    for i in i_range:
        for j in j_range:
            for horizontal in (True, False):
                for s_along in np.arange(0.0, P, 12.0):
                    if abs(s_along - 0.0) < sw / 2 + 4.0 or abs(s_along - P) < sw / 2 + 4.0:
                        continue
                    for lateral in (-1.0, 1.0):
                        if rng.random() > 0.55:
                            continue
                        off = lateral * (sw / 2 + 1.8)
                        if horizontal:
                            uv = np.array([i * P + s_along + rng.uniform(-1.5, 1.5), j * P + off])
                            if abs(j * P - viaduct_v) < 1.0:
                                continue
                        else:
                            uv = np.array([i * P + off, j * P + s_along + rng.uniform(-1.5, 1.5)])
                        if abs(uv[0] - ov_u) < 8.0 and abs(uv[1]) < sw:
                            continue
                        xy = layout.warp(uv[None])[0]
                        if not (extent[0] < xy[0] < extent[2] and extent[1] < xy[1] < extent[3]):
                            continue
                        trees.append(Tree(next_id, (float(xy[0]), float(xy[1])), float(layout.terrain(xy[0], xy[1])),
                                          float(rng.uniform(2.6, 3.6)), float(rng.uniform(1.6, 2.6))))
                        next_id += 1
    scene = Scene(layout, extent, buildings, trees, parks, overpass, viaduct_v, ground_cell_m,
                  vegetation_growth if epoch_change > 0 else 0.0)
    scene.checkpoint_candidates = _checkpoint_candidates(scene)
    return scene


def _terraced_block(layout: CityLayout, block: tuple[float, float, float, float],
                    extent: tuple[float, float, float, float], rng: np.random.Generator, first_id: int,
                    terrace: int, epoch_change: float) -> list[Building]:
    """A perimeter block of terraced houses (grid coordinates ``block`` = u0, v0, u1, v1 of the
    block inside its setbacks): the north and south rows run the block's whole width, the west and
    east rows between them, every house 9-13 m deep (one depth a block) and 5-11 m wide, wall to
    wall with its neighbours, 2-6 storeys; a house keeps its neighbour's height with probability
    0.4, so the roofs step by storeys in runs. The middle is the houses' courtyard garden (open
    ground no street scanner sees). None when the block is not wholly inside the city's extent."""
    bu0, bv0, bu1, bv1 = block
    corners = layout.warp(np.array([[bu0, bv0], [bu1, bv0], [bu1, bv1], [bu0, bv1]]))
    if not ((corners[:, 0] > extent[0]).all() and (corners[:, 0] < extent[2]).all()
            and (corners[:, 1] > extent[1]).all() and (corners[:, 1] < extent[3]).all()):
        return []
    depth = float(rng.uniform(9.0, 13.0))
    if min(bu1 - bu0, bv1 - bv0) < 2.0 * depth + 8.0:
        return []  # no room for a courtyard

    def widths(span: float) -> list[float]:
        cuts = [0.0]
        while span - cuts[-1] > 16.0:
            cuts.append(cuts[-1] + float(rng.uniform(5.0, 11.0)))
        rest = span - cuts[-1]  # 5..16 m: one house, or two when there is room for two
        if rest > 11.0:
            cuts.append(cuts[-1] + 0.5 * rest)
        cuts.append(span)
        return [b - a for a, b in zip(cuts[:-1], cuts[1:], strict=True)]

    boxes: list[tuple[float, float, float, float]] = []
    for row_v0 in (bv0, bv1 - depth):  # south and north rows: the whole width, corners included
        u = bu0
        for w in widths(bu1 - bu0):
            boxes.append((u, row_v0, u + w, row_v0 + depth))
            u += w
    for col_u0 in (bu0, bu1 - depth):  # west and east rows, between them
        v = bv0 + depth
        for w in widths(bv1 - bv0 - 2.0 * depth):
            boxes.append((col_u0, v, col_u0 + depth, v + w))
            v += w
    houses: list[Building] = []
    storeys = int(rng.integers(2, 7))
    for n, (u0, v0, u1, v1) in enumerate(boxes):
        if n == 0 or rng.random() >= 0.4:
            storeys = int(rng.integers(2, 7))
        xy = layout.warp(np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]]))
        zc = layout.terrain(xy[:, 0], xy[:, 1])
        epoch: Literal["both", "als", "mls"] = "both"
        if epoch_change > 0 and rng.random() < epoch_change:
            epoch = "als" if rng.random() < 0.5 else "mls"
        houses.append(Building(first_id + n, "terrace", [(u0, v0, u1, v1)], float(zc.min()) - 1.0,
                               float(zc.max()) + STOREY_M * storeys + 0.6, 0.0, epoch, terrace))
    return houses


@dataclass(frozen=True)
class ParkedCar:
    """A car parked at a kerb on the day of one drive (not there when the ALS was flown).

    box: footprint (u0, v0, u1, v1) in grid metres; base_z: ground under it (ENU z, m);
    height_m: roof height above the ground; id: object id of its triangles (paint colour)."""

    id: int
    box: tuple[float, float, float, float]
    base_z: float
    height_m: float


CAR_ID_BASE = 1_000_000
"""Object ids of parked cars start here (buildings and trees count up from 1)."""


def park_cars(scene: Scene, rng: np.random.Generator, occupancy: float) -> list[ParkedCar]:
    """Cars along both kerbs of every street of the city, each parking slot (6.5 m) taken with
    probability ``occupancy``: 4.0-4.8 m long, 1.7-1.9 m wide, 1.4-1.7 m high (one in ten a 2 m
    van), their centres 14 m or more from a junction's centre (clear of the turning drives), inside
    the city's extent.

    One draw per drive: parked cars are what changes most between the days of a city's drives,
    and they are in the MLS and the camera's world, never in the ALS (flown on another day)."""
    lay = scene.layout
    P, sw = lay.pitch_m, lay.street_width_m
    xmin, ymin, xmax, ymax = scene.extent
    lo = lay.unwarp(np.array([[xmin, ymin]]))[0]
    hi = lay.unwarp(np.array([[xmax, ymax]]))[0]
    i_range = range(int(np.floor(lo[0] / P)) - 1, int(np.ceil(hi[0] / P)) + 1)
    j_range = range(int(np.floor(lo[1] / P)) - 1, int(np.ceil(hi[1] / P)) + 1)
    slots = np.arange(14.0, P - 14.0 + 1e-9, 6.5)  # along the street from its lower junction's centre
    cars: list[ParkedCar] = []
    for i in i_range:
        for j in j_range:
            for horizontal in (True, False):
                for side in (-1.0, 1.0):
                    for s_along in slots:
                        if rng.random() >= occupancy:
                            continue
                        van = rng.random() < 0.1
                        length = float(rng.uniform(4.8, 5.4) if van else rng.uniform(4.0, 4.8))
                        width = float(rng.uniform(1.9, 2.0) if van else rng.uniform(1.7, 1.9))
                        height = float(rng.uniform(1.9, 2.2) if van else rng.uniform(1.4, 1.7))
                        along = float(s_along + rng.uniform(-0.5, 0.5))
                        lateral = side * (sw / 2.0 - 0.3 - width / 2.0)
                        if horizontal:
                            cu, cv, hu, hv = i * P + along, j * P + lateral, length / 2, width / 2
                        else:
                            cu, cv, hu, hv = i * P + lateral, j * P + along, width / 2, length / 2
                        box = (cu - hu, cv - hv, cu + hu, cv + hv)
                        corners = lay.warp(np.array([[box[0], box[1]], [box[2], box[1]], [box[2], box[3]],
                                                     [box[0], box[3]]]))
                        if not (np.all(corners[:, 0] > xmin) and np.all(corners[:, 0] < xmax)
                                and np.all(corners[:, 1] > ymin) and np.all(corners[:, 1] < ymax)):
                            continue
                        z = lay.terrain(corners[:, 0], corners[:, 1])
                        cars.append(ParkedCar(CAR_ID_BASE + len(cars), box, float(z.min()) - 0.05,
                                              height + float(z.max() - z.min())))
    return cars


def with_parked_cars(mesh: SceneMesh, layout: CityLayout, cars: Sequence[ParkedCar]) -> SceneMesh:
    """``mesh`` plus the cars (a body box and a shorter cabin box each, material ``MAT_CAR``): a
    new mesh with its own ray caster; ``mesh`` itself is left as it is (the other drives' days)."""
    if not cars:
        return mesh
    b = _MeshBuilder(layout)
    for c in cars:
        u0, v0, u1, v1 = c.box
        body_top = c.base_z + 0.45 * c.height_m + 0.35
        b.box(u0, v0, u1, v1, c.base_z, body_top, MAT_CAR, MAT_CAR, c.id)
        du, dv = 0.18 * (u1 - u0), 0.18 * (v1 - v0)
        long_u = (u1 - u0) >= (v1 - v0)
        cu0, cu1 = (u0 + du, u1 - du * 0.6) if long_u else (u0 + 0.08, u1 - 0.08)
        cv0, cv1 = (v0 + 0.08, v1 - 0.08) if long_u else (v0 + dv, v1 - dv * 0.6)
        b.box(cu0, cv0, cu1, cv1, body_top, c.base_z + c.height_m, MAT_CAR, MAT_CAR, c.id)
    extra = b.finish()
    return SceneMesh(np.concatenate([mesh.vertices, extra.vertices]),
                     np.concatenate([mesh.triangles, extra.triangles + np.int32(len(mesh.vertices))]).astype(np.int32),
                     np.concatenate([mesh.material, extra.material]), np.concatenate([mesh.object_id, extra.object_id]),
                     np.concatenate([mesh.tangent, extra.tangent]))


def _checkpoint_candidates(scene: Scene) -> list[tuple[str, np.ndarray]]:
    """Footprint corners (convex or concave) of every building at ground and roof-edge height,
    and the overpass deck corners."""
    lay = scene.layout
    out: list[tuple[str, np.ndarray]] = []
    probe = 0.05 * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
    # a terraced house's corners are those of its block's outline, in both epochs (a neighbour
    # demolished or new makes its shared wall an outer one in one epoch only: no checkpoint there)
    rows: dict[int, list[tuple[float, float, float, float]]] = {}
    rows_both: dict[int, list[tuple[float, float, float, float]]] = {}
    for bd in scene.buildings:
        if bd.terrace:
            rows.setdefault(bd.terrace, []).extend(bd.boxes)
            if bd.epoch == "both":
                rows_both.setdefault(bd.terrace, []).extend(bd.boxes)
    for bd in scene.buildings:
        if bd.epoch != "both":
            continue
        boxes = np.array(rows_both[bd.terrace] if bd.terrace else bd.boxes)
        every = np.array(rows[bd.terrace]) if bd.terrace else boxes
        seen: set[tuple[float, float]] = set()
        for (u0, v0, u1, v1) in bd.boxes:
            for uv in ((u0, v0), (u1, v0), (u1, v1), (u0, v1)):
                key = (round(uv[0], 3), round(uv[1], 3))
                if key in seen:
                    continue
                seen.add(key)
                q = np.asarray(uv) + probe
                covered = ((q[:, None, 0] > boxes[None, :, 0]) & (q[:, None, 0] < boxes[None, :, 2])
                           & (q[:, None, 1] > boxes[None, :, 1]) & (q[:, None, 1] < boxes[None, :, 3])).any(axis=1)
                if int(covered.sum()) not in (1, 3):  # on a straight wall or inside: not a corner
                    continue
                near = ((q[:, None, 0] > every[None, :, 0]) & (q[:, None, 0] < every[None, :, 2])
                        & (q[:, None, 1] > every[None, :, 1]) & (q[:, None, 1] < every[None, :, 3])).any(axis=1)
                if int(near.sum()) != int(covered.sum()):  # a corner in one epoch only
                    continue
                xy = lay.warp(np.array([uv]))[0]
                zg = float(lay.terrain(xy[0], xy[1]))
                out.append(("building_corner", np.array([xy[0], xy[1], zg])))
                out.append(("building_corner", np.array([xy[0], xy[1], bd.top_z])))
    u0, v0, u1, v1, zb, zt = scene.overpass
    for uv in ((u0, v0), (u1, v0), (u1, v1), (u0, v1)):
        xy = lay.warp(np.array([uv]))[0]
        for z in (zb, zt):
            out.append(("overpass_corner", np.array([xy[0], xy[1], z])))
    return out
