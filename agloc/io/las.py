"""LAS/LAZ files: write (LAS 1.4, point format 6) and stream-read into the city ENU frame.

Reading goes through laspy with the lazrs backend, chunk by chunk (``chunk_iterator``), so a tile is
never held in memory twice: each chunk is filtered (classes, footprint), reprojected and appended.

CRS: from the file's WKT VLR or GeoTIFF keys (``header.parse_crs()``, WKT preferred), else the
caller's ``crs_fallback`` (the city's ``als.tile_crs``), else a ``TileError`` naming the file. A file
whose CRS is geocentric is refused as a tile CRS (ALS tiles are projected or geographic; writers that
tag projected coordinates as geocentric exist, the COPC ``lone-star`` sample is one) and the fallback
is used in its place.

Heights: a 2D projected CRS carries no vertical axis, so z is taken to be an ellipsoidal height in
the CRS's horizontal linear unit (US survey feet for Oregon Lambert, as in PDAL's ``autzen``), and is
converted to metres with that unit before reprojection. A compound CRS carries its own vertical unit
and datum and pyproj handles both (an orthometric datum needs the geoid grid installed).

Untrusted files: ``check_las_header`` compares the point count the header claims with the bytes the
file holds *before* anything is allocated, so a header claiming 10^9 points in a 2 MB file is refused.
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agloc.errors import GeoError, TileError

if TYPE_CHECKING:

    pass

log = logging.getLogger(__name__)

_INT32_MAX = 2**31 - 1
# A LAZ chunk of 50,000 format-6 points compresses to no less than about 2 bytes a point in practice;
# 0.5 bytes a point is a floor no honest file goes under (constant-coordinate points still cost bits).
_MIN_LAZ_BYTES_PER_POINT = 0.5


@dataclass
class AlsCloud:
    """ALS points of one tile in the city ENU frame.

    points_enu: (N, 3) float64, metres, city ENU frame.
    classification: (N,) uint8, ASPRS LAS classes.
    intensity: (N,) uint16.
    source: the file the points were read from.
    """

    points_enu: np.ndarray
    classification: np.ndarray
    intensity: np.ndarray
    source: str

    def __len__(self) -> int:
        return int(self.points_enu.shape[0])


# ----------------------------------------------------------------------------------------------
# Writing


def write_las(
    path: str | Path,
    points: np.ndarray,
    classification: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    crs: str | None = None,
    scale: float = 0.01,
) -> None:
    """Write a LAS 1.4 point-format-6 file (``.laz`` suffix: LAZ via lazrs), atomically.

    points: (N, 3) float64 in the CRS's units (metres for a metric CRS).
    classification: (N,) uint8 ASPRS classes, default all 1 (unclassified).
    intensity: (N,) uint16, default 0.
    crs: any pyproj-readable CRS, stored as a WKT VLR; None writes no CRS.
    scale: coordinate resolution in CRS units (0.01 = 1 cm for a metric CRS).
    """
    import laspy

    p = Path(path)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise TileError(f"{p}: points must be an (N, 3) array, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise TileError(f"{p}: points contain NaN or Inf; LAS stores finite coordinates only")
    if not scale > 0:
        raise TileError(f"{p}: scale must be positive, got {scale}")
    n = pts.shape[0]
    cls = np.ones(n, np.uint8) if classification is None else np.asarray(classification)
    inten = np.zeros(n, np.uint16) if intensity is None else np.asarray(intensity)
    if cls.shape != (n,) or inten.shape != (n,):
        raise TileError(f"{p}: classification and intensity need shape ({n},), "
                        f"got {cls.shape} and {inten.shape}")

    header = laspy.LasHeader(point_format=6, version="1.4")
    offsets = np.floor(pts.min(axis=0)) if n else np.zeros(3)
    header.offsets = offsets
    header.scales = np.array([scale, scale, scale])
    if n and np.any((pts.max(axis=0) - offsets) / scale > _INT32_MAX):
        raise TileError(f"{p}: coordinates span more than 2^31 steps of scale {scale}; use a coarser scale")
    if crs is not None:
        from pyproj import CRS
        from pyproj.exceptions import CRSError

        try:
            header.add_crs(CRS.from_user_input(crs))
        except CRSError as exc:
            raise GeoError(f"{p}: cannot write CRS {crs!r}: {exc}") from None

    las = laspy.LasData(header)
    las.x = pts[:, 0]
    las.y = pts[:, 1]
    las.z = pts[:, 2]
    las.classification = cls.astype(np.uint8)
    las.intensity = inten.astype(np.uint16)

    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            las.write(fh, do_compress=p.suffix.lower() == ".laz")
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
