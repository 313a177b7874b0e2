"""Geodetic, projected and local ENU coordinates, through pyproj and ECEF.

The city ENU frame is the local tangent plane at the city's origin (lat0, lon0, h0): x east,
y north, z up, metres. Points go projected CRS -> ECEF (pyproj, the CRS promoted to 3D so z is
an ellipsoidal height in the CRS's vertical unit) -> ENU (a rotation and an offset). No flat-earth
shortcut: a 2 km city has ~0.3 m of earth curvature, which a flat shortcut would put in the data.

Heights: a projected CRS without a vertical component is taken to carry ellipsoidal heights.
A compound CRS with an orthometric datum needs the geoid grid installed for pyproj (PROJ_DATA);
without network access agloc cannot fetch it, and pyproj then raises, which we report.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from agloc.errors import GeoError

_ECEF = "EPSG:4978"
_GEODETIC_3D = "EPSG:4979"


def _rotation_enu_ecef(lat_deg: float, lon_deg: float) -> np.ndarray:
    """(3, 3) rotation mapping ECEF vectors into the ENU frame at (lat, lon)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    return np.array([
        [-so, co, 0.0],
        [-sl * co, -sl * so, cl],
        [cl * co, cl * so, sl],
    ])


@lru_cache(maxsize=64)
def _transformer(src: str, dst: str):  # noqa: ANN202 - pyproj Transformer
    from pyproj import CRS, Transformer
    from pyproj.exceptions import CRSError, ProjError

    try:
        s = CRS.from_user_input(src)
        d = CRS.from_user_input(dst)
        if s.is_projected or s.is_geographic:
            s = s.to_3d()
        return Transformer.from_crs(s, d, always_xy=True)
    except (CRSError, ProjError) as exc:
        raise GeoError(f"cannot build a transform from {src!r} to {dst!r}: {exc}") from None


def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise GeoError(f"{name} must be an (N, 3) array, got shape {a.shape}")
    return a


@dataclass(frozen=True)
class EnuFrame:
    """A local East-North-Up frame anchored at a geodetic origin (degrees, metres ellipsoidal)."""

    lat0: float
    lon0: float
    h0: float = 0.0

    @property
    def origin_ecef(self) -> np.ndarray:
        """(3,) ECEF position of the origin, metres."""
        t = _transformer(_GEODETIC_3D, _ECEF)
        x, y, z = t.transform(self.lon0, self.lat0, self.h0)
        return np.array([x, y, z])

    @property
    def R_enu_ecef(self) -> np.ndarray:
        """(3, 3) rotation from ECEF axes to ENU axes."""
        return _rotation_enu_ecef(self.lat0, self.lon0)

    # ECEF <-> ENU -------------------------------------------------------------------------
    def ecef_to_enu(self, points_ecef: np.ndarray) -> np.ndarray:
        """points_ecef (N, 3) metres -> points_enu (N, 3) metres."""
        p = _as_points(points_ecef, "points_ecef")
        # einsum, not `@`: a BLAS gemm on (N, 3) x (3, 3) can be 10x slower when BLAS threads compete
        return np.einsum("ij,nj->ni", self.R_enu_ecef, p - self.origin_ecef)

    def enu_to_ecef(self, points_enu: np.ndarray) -> np.ndarray:
        """points_enu (N, 3) metres -> points_ecef (N, 3) metres."""
        p = _as_points(points_enu, "points_enu")
        return np.einsum("ji,nj->ni", self.R_enu_ecef, p) + self.origin_ecef

    # geodetic <-> ENU ---------------------------------------------------------------------
    def geodetic_to_enu(self, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, h_m: npt.ArrayLike) -> np.ndarray:
        """Latitudes, longitudes (degrees) and ellipsoidal heights (m), each (N,) -> (N, 3) ENU."""
        lat, lon, h = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (lat_deg, lon_deg, h_m))
        if not (lat.shape == lon.shape == h.shape):
            raise GeoError("latitude, longitude and height arrays must have the same shape")
        if np.any(~np.isfinite(lat) | ~np.isfinite(lon) | ~np.isfinite(h)):
            raise GeoError("geodetic coordinates contain NaN or Inf")
        t = _transformer(_GEODETIC_3D, _ECEF)
        x, y, z = t.transform(lon, lat, h)
        return self.ecef_to_enu(np.column_stack([x, y, z]))

    def enu_to_geodetic(self, points_enu: np.ndarray) -> np.ndarray:
        """(N, 3) ENU -> (N, 3) columns lat (deg), lon (deg), ellipsoidal height (m)."""
        ecef = self.enu_to_ecef(points_enu)
        t = _transformer(_ECEF, _GEODETIC_3D)
        lon, lat, h = t.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
        return np.column_stack([lat, lon, h])

    # projected CRS <-> ENU ----------------------------------------------------------------
    def crs_to_enu(self, points_crs: np.ndarray, crs: str) -> np.ndarray:
        """points_crs (N, 3) in ``crs`` (its own horizontal and vertical units) -> (N, 3) ENU metres."""
        p = _as_points(points_crs, "points_crs")
        t = _transformer(crs, _ECEF)
        x, y, z = t.transform(p[:, 0], p[:, 1], p[:, 2])
        ecef = np.column_stack([x, y, z])
        if not np.all(np.isfinite(ecef[np.all(np.isfinite(p), axis=1)])):
            raise GeoError(f"points fall outside the valid area of {crs!r}: check the tile's CRS")
        return self.ecef_to_enu(ecef)

    def enu_to_crs(self, points_enu: np.ndarray, crs: str) -> np.ndarray:
        """(N, 3) ENU metres -> (N, 3) in ``crs``."""
        ecef = self.enu_to_ecef(points_enu)
        from pyproj import CRS

        dst = CRS.from_user_input(crs)
        t = _transformer(_ECEF, dst.to_3d().to_wkt() if dst.is_projected else crs)
        x, y, z = t.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
        return np.column_stack([x, y, z])

    def crs_to_enu_transform(self, crs: str) -> CrsToEnu:
        """A reusable vectorised transform from ``crs`` into this frame."""
        return CrsToEnu(self, crs)


@dataclass(frozen=True)
class CrsToEnu:
    """A projected CRS -> ENU mapping bound to one frame, for chunked streaming reads."""

    frame: EnuFrame
    crs: str

    def __call__(self, points_crs: np.ndarray) -> np.ndarray:
        return self.frame.crs_to_enu(points_crs, self.crs)


def frame_from_config(origin: object) -> EnuFrame:
    """The ENU frame of a city config's ``enu_origin`` section (anything with lat, lon, h)."""
    return EnuFrame(float(origin.lat), float(origin.lon), float(origin.h))  # type: ignore[attr-defined]


def crs_linear_unit_m(crs: str) -> float:
    """Metres per horizontal unit of a projected CRS (0.3048006 for US survey feet)."""
    from pyproj import CRS

    c = CRS.from_user_input(crs)
    for axis in c.axis_info:
        if axis.unit_conversion_factor:
            return float(axis.unit_conversion_factor)
    raise GeoError(f"CRS {crs!r} has no linear unit")


def enu_crs_wkt2(frame: EnuFrame, name: str) -> str:
    """WKT2 (ISO 19162:2019) of ``frame`` as a CRS that PROJ can transform.

    The city ENU frame is written as a projected CRS on WGS 84 (3D, EPSG:4979) whose conversion is
    EPSG method 9837 "Geographic/topocentric conversions" at the frame's origin: x east, y north,
    z up, metres, the same tangent plane ``EnuFrame`` computes through ECEF. An ``ENGCRS`` described
    only by name (what earlier releases carried) cannot be transformed; this one can, so
    ``pyproj.Transformer.from_crs(wkt, "EPSG:4979")`` takes released coordinates to latitude,
    longitude and ellipsoidal height. The values are written with ``repr`` so they round-trip.
    """
    if not (np.isfinite(frame.lat0) and np.isfinite(frame.lon0) and np.isfinite(frame.h0)):
        raise GeoError(f"ENU origin {frame} is not finite")
    label = name.replace('"', "'")
    deg = 'ANGLEUNIT["degree",0.0174532925199433]'
    metre = 'LENGTHUNIT["metre",1]'
    return (
        f'PROJCRS["{label}",'
        'BASEGEOGCRS["WGS 84",DATUM["World Geodetic System 1984",ELLIPSOID["WGS 84",6378137,298.257223563,'
        f'{metre}]],PRIMEM["Greenwich",0,{deg}],ID["EPSG",4979]],'
        f'CONVERSION["{label} topocentric origin",'
        'METHOD["Geographic/topocentric conversions",ID["EPSG",9837]],'
        f'PARAMETER["Latitude of topocentric origin",{float(frame.lat0)!r},{deg},ID["EPSG",8834]],'
        f'PARAMETER["Longitude of topocentric origin",{float(frame.lon0)!r},{deg},ID["EPSG",8835]],'
        f'PARAMETER["Ellipsoidal height of topocentric origin",{float(frame.h0)!r},{metre},ID["EPSG",8836]]],'
        f'CS[Cartesian,3],AXIS["topocentric East (U)",east,ORDER[1],{metre}],'
        f'AXIS["topocentric North (V)",north,ORDER[2],{metre}],'
        f'AXIS["topocentric height (W)",up,ORDER[3],{metre}]]'
    )
