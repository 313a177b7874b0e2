"""Airborne LiDAR of the synthetic city: flight lines, a ±20° line scanner, noise and classes.

The aircraft flies east-west lines at a fixed altitude with side overlap; each scan line sweeps
across track with an angular step that gives the configured ground spacing at nadir, and the
lines advance by the same spacing along track. Steep walls are seen at grazing angles only, so
façades get few points, as in real ALS. A crown hit lets a fraction of pulses through to a last
return below (vegetation penetration). Classes come from the surface each pulse hit: 2 ground,
5 vegetation, 6 building, 1 for the rest (the overpass and the viaduct).

Points are in the city ENU frame here; ``writer`` puts them into the projected CRS.

Random draws are made per pulse, from a stream of each block of pulses (flight line, block), so a
pulse's jitter, penetration and noise do not depend on what other pulses hit, and the flying
height is set by the ground alone: a change to one part of the scene (a block of terraces instead
of towers) changes the ALS only where its pulses land, not the noise of every point drawn after
them (one stream for the whole survey did) nor the height of every pulse (the median of all the
mesh's vertices did).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agloc.synthetic.scene import CLASS_OF_MATERIAL, MAT_CROWN, REFLECTIVITY, SceneMesh


@dataclass(frozen=True)
class AlsParams:
    """Survey settings: metres, degrees, m/s; ``gps_time_start`` adjusted standard GPS time, s."""

    spacing_m: float = 0.25
    altitude_m: float = 600.0
    scan_angle_deg: float = 20.0
    side_overlap: float = 0.3
    speed_m_s: float = 60.0
    sigma_z_m: float = 0.05
    sigma_xy_m: float = 0.03
    penetration: float = 0.35
    gps_time_start: float = 2.89e8
    chunk_rays: int = 2_000_000


@dataclass
class AlsPoints:
    """ALS returns.

    points_enu: (N, 3) float64, metres, city ENU frame. classification: (N,) uint8 ASPRS.
    intensity: (N,) uint16. gps_time: (N,) float64 adjusted standard GPS time, s.
    scan_angle_deg: (N,) float32. return_number, number_of_returns: (N,) uint8.
    point_source_id: (N,) uint16 flight line number.
    """

    points_enu: np.ndarray
    classification: np.ndarray
    intensity: np.ndarray
    gps_time: np.ndarray
    scan_angle_deg: np.ndarray
    return_number: np.ndarray
    number_of_returns: np.ndarray
    point_source_id: np.ndarray

    def __len__(self) -> int:
        return int(self.points_enu.shape[0])


def flight_lines(extent: tuple[float, float, float, float], p: AlsParams) -> np.ndarray:
    """(L,) northings (ENU y, m) of the east-west flight lines covering ``extent`` with overlap."""
    half = p.altitude_m * np.tan(np.radians(p.scan_angle_deg))
    step = 2.0 * half * (1.0 - p.side_overlap)
    ymin, ymax = extent[1], extent[3]
    n = max(1, int(np.ceil((ymax - ymin) / step)))
    mid = 0.5 * (ymin + ymax)
    return mid + (np.arange(n + 1) - n / 2.0) * step


def scan_als(mesh: SceneMesh, extent: tuple[float, float, float, float], rng: np.random.Generator,
             params: AlsParams | None = None) -> AlsPoints:
    """Simulate the survey of ``mesh`` over ``extent`` (xmin, ymin, xmax, ymax, ENU metres)."""
    p = params or AlsParams()
    xmin, ymin, xmax, ymax = extent
    d_theta = p.spacing_m / p.altitude_m
    theta = np.arange(-np.radians(p.scan_angle_deg), np.radians(p.scan_angle_deg) + 1e-12, d_theta)
    # flying height above the typical ground: the ground's own vertices, so that a building more or
    # less does not lift the aircraft (and move every pulse of the survey)
    ground_tris = mesh.triangles[mesh.classification == 2]
    z_ground = float(np.median(mesh.vertices[np.unique(ground_tris), 2] if len(ground_tris) else mesh.vertices[:, 2]))
    z_air = z_ground + p.altitude_m
    xs = np.arange(xmin, xmax, p.spacing_m)
    survey_seed = int(rng.integers(0, 2**63 - 1))  # the caller's stream gives one number: the survey's
    out: list[dict[str, np.ndarray]] = []
    for k, y_line in enumerate(flight_lines(extent, p)):
        forward = 1.0 if k % 2 == 0 else -1.0
        along = xs if forward > 0 else xs[::-1]
        # ground footprint on a flat plane decides which pulses land in the survey area
        reach = p.altitude_m * np.tan(theta)
        keep_th = (y_line + reach > ymin) & (y_line + reach < ymax)
        th = theta[keep_th]
        if th.size == 0:
            continue
        n_line = len(along) * len(th)
        t_line0 = p.gps_time_start + 600.0 * k
        for c0 in range(0, n_line, p.chunk_rays):
            idx = np.arange(c0, min(n_line, c0 + p.chunk_rays))
            ia, it = np.divmod(idx, len(th))
            draws = _PulseDraws(np.random.default_rng([survey_seed, k, c0]), len(idx))
            ang = th[it] + 0.05 * d_theta * draws.jitter[:, 0]
            ax = along[ia] + 0.02 * draws.jitter[:, 1]
            origins = np.column_stack([ax, np.full(len(idx), y_line), np.full(len(idx), z_air)])
            dirs = np.column_stack([np.zeros(len(idx)), np.sin(ang), -np.cos(ang)])
            t, tri, nrm = mesh.cast(origins, dirs)
            ok = np.isfinite(t)
            pts = origins[ok] + dirs[ok] * t[ok, None].astype(np.float64)
            inside = (pts[:, 0] >= xmin) & (pts[:, 0] < xmax) & (pts[:, 1] >= ymin) & (pts[:, 1] < ymax)
            sel = np.flatnonzero(ok)[inside]
            pts = pts[inside]
            tri_s = tri[sel]
            mat = mesh.material[tri_s]
            cosi = np.abs(np.sum(nrm[sel] * dirs[sel], axis=1))
            gps = t_line0 + (ax[sel] - along[0]) * forward / p.speed_m_s
            nret = np.ones(len(sel), np.uint8)
            pen = (mat == MAT_CROWN) & (draws.penetrate[sel] < p.penetration)
            extra: dict[str, np.ndarray] | None = None
            if pen.any():
                extra = _last_returns(mesh, pts[pen], dirs[sel][pen])
                nret[pen] = np.where(extra["hit"], 2, 1).astype(np.uint8)
            out.append(_returns(pts, mat, cosi, gps, np.degrees(ang[sel]), np.ones(len(sel), np.uint8), nret,
                                k + 1, draws.noise[sel, 0], p))
            if extra is not None and extra["hit"].any():
                h = extra["hit"]
                out.append(_returns(extra["points"][h], extra["material"][h], extra["cos"][h], gps[pen][h],
                                    np.degrees(ang[sel][pen][h]), np.full(int(h.sum()), 2, np.uint8),
                                    np.full(int(h.sum()), 2, np.uint8), k + 1, draws.noise[sel[pen][h], 1], p))
    cols = {key: np.concatenate([o[key] for o in out]) for key in out[0]} if out else None
    if cols is None:
        e = np.zeros(0)
        return AlsPoints(np.zeros((0, 3)), e.astype(np.uint8), e.astype(np.uint16), e, e.astype(np.float32),
                         e.astype(np.uint8), e.astype(np.uint8), e.astype(np.uint16))
    return AlsPoints(cols["points"], cols["classification"], cols["intensity"], cols["gps_time"],
                     cols["scan_angle"], cols["return_number"], cols["number_of_returns"], cols["source"])


class _PulseDraws:
    """Every random number a block of n pulses may need, drawn whether used or not, indexed by pulse:
    jitter (n, 2) of scan angle and along-track position, penetrate (n,) uniform, noise (n, 2, 4) of the
    first and the last return (x, y, z, intensity), standard normal, float32 (a 2 M-pulse block: 88 MB)."""

    def __init__(self, rng: np.random.Generator, n: int) -> None:
        self.jitter = rng.standard_normal((n, 2), dtype=np.float32)
        self.penetrate = rng.random(n, dtype=np.float32)
        self.noise = rng.standard_normal((n, 2, 4), dtype=np.float32)


def _last_returns(mesh: SceneMesh, first: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    """Follow pulses through crowns (up to three crown surfaces) to the surface below."""
    origin = first + dirs * 0.05
    n = len(first)
    hit = np.zeros(n, bool)
    points = np.zeros((n, 3))
    material = np.zeros(n, np.uint8)
    cos = np.zeros(n)
    active = np.arange(n)
    for _ in range(3):
        t, tri, nrm = mesh.cast(origin[active], dirs[active])
        ok = np.isfinite(t)
        mat = np.where(ok, mesh.material[np.maximum(tri, 0)], 0)
        done = ok & (mat != MAT_CROWN)
        ids = active[done]
        points[ids] = origin[ids] + dirs[ids] * t[done, None]
        material[ids] = mat[done]
        cos[ids] = np.abs(np.sum(nrm[done] * dirs[ids], axis=1))
        hit[ids] = True
        again = ok & (mat == MAT_CROWN)
        nxt = active[again]
        origin[nxt] = origin[nxt] + dirs[nxt] * (t[again, None] + 0.05)
        active = nxt
        if active.size == 0:
            break
    return {"hit": hit, "points": points, "material": material, "cos": cos}


def _returns(pts: np.ndarray, mat: np.ndarray, cosi: np.ndarray, gps: np.ndarray, angle_deg: np.ndarray,
             ret: np.ndarray, nret: np.ndarray, line: int, noise: np.ndarray, p: AlsParams,
             ) -> dict[str, np.ndarray]:
    """The returns' columns; noise: (n, 4) standard normal draws of these pulses (x, y, z, intensity)."""
    n = len(pts)
    sigma = np.array([p.sigma_xy_m, p.sigma_xy_m, p.sigma_z_m])
    noisy = pts + noise[:, :3].astype(np.float64) * sigma
    inten = REFLECTIVITY[mat] * (0.35 + 0.65 * cosi) * 42000.0 * np.where(ret > 1, 0.5, 1.0)
    inten = np.clip(inten * (1.0 + 0.08 * noise[:, 3].astype(np.float64)), 0, 65535).astype(np.uint16)
    return {"points": noisy, "classification": CLASS_OF_MATERIAL[mat], "intensity": inten,
            "gps_time": gps.astype(np.float64), "scan_angle": angle_deg.astype(np.float32),
            "return_number": ret, "number_of_returns": nret, "source": np.full(n, line, np.uint16)}
