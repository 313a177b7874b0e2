"""Optional PDAL backend: ``readers.copc`` and ``readers.ept`` behind the ``read_las_enu`` interface.

PDAL is an optional extra (``pip install agloc[pdal]``, which needs the PDAL C++ library). It adds
Entwine Point Tile (EPT) datasets, which laspy cannot read, and remote COPC/EPT bounds queries done by
PDAL itself. Points come back in the source's CRS and go to the city ENU frame through the same
path as ``agloc.io.las`` (``frame.crs_to_enu``, z in the horizontal unit for a 2D feet CRS).
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from agloc.errors import GeoError, TileError
from agloc.io.las import AlsCloud, plausible_crs, points_inside, z_unit_m
from agloc.types import JsonObject

if TYPE_CHECKING:
    from shapely.geometry.base import BaseGeometry

    from agloc.geo import EnuFrame

Reader = Literal["copc", "ept"]


def is_available() -> bool:
    """True when the ``pdal`` Python bindings (and so the PDAL library) can be imported."""
    try:
        import pdal  # noqa: F401
    except ImportError:
        return False
    return True


def _require() -> Any:
    try:
        import pdal
    except ImportError:
        raise TileError("the PDAL backend needs the 'pdal' package: pip install 'agloc[pdal]' "
                        "(and the PDAL library, e.g. from conda-forge)") from None
    return pdal


def guess_reader(source: str) -> Reader:
    """``ept`` for an ``ept.json`` source, ``copc`` for ``.copc.laz``; else a TileError."""
    low = source.lower().split("?", 1)[0]
    if low.endswith("ept.json"):
        return "ept"
    if low.endswith(".copc.laz"):
        return "copc"
    raise TileError(f"{source}: the PDAL backend reads COPC (.copc.laz) and EPT (ept.json) sources only")


def _srs_wkt(metadata: Any, stage: str) -> str | None:
    meta = json.loads(metadata) if isinstance(metadata, str) else metadata
    node = meta.get("metadata", meta).get(stage, {})
    if isinstance(node, list):
        node = node[0] if node else {}
    srs = node.get("srs", {})
    wkt = srs.get("compoundwkt") or srs.get("wkt") or node.get("comp_spatialreference") or node.get("spatialreference")
    return wkt or None


def read_pdal_enu(
    source: str,
    frame: EnuFrame,
    *,
    reader: Reader | None = None,
    crs_fallback: str | None = None,
    footprint: BaseGeometry | None = None,
    classes: set[int] | None = None,
) -> AlsCloud:
    """Read a COPC file or EPT dataset through PDAL into the city ENU frame.

    footprint: optional shapely geometry in the city ENU frame; its box (taken into the source CRS,
        which must then be known: from the source or ``crs_fallback``) bounds PDAL's query.
    Returns an ``AlsCloud`` as ``agloc.io.las.read_las_enu`` does.
    """
    pdal = _require()
    kind = reader or guess_reader(source)
    stage_type = f"readers.{kind}"
    stage: JsonObject = {"type": stage_type, "filename": source}
    if crs_fallback is not None:
        stage["default_srs"] = crs_fallback
    if footprint is not None:
        if crs_fallback is None:
            info = pdal.Pipeline(json.dumps([dict(stage)]))
            crs_for_bounds = _srs_wkt(info.quickinfo, stage_type)
        else:
            crs_for_bounds = crs_fallback
        if crs_for_bounds:
            minx, miny, maxx, maxy = footprint.bounds
            corners = frame.enu_to_crs(np.array([[x, y, 0.0] for x in (minx, maxx) for y in (miny, maxy)]),
                                       crs_for_bounds)
            lo, hi = corners[:, :2].min(axis=0), corners[:, :2].max(axis=0)
            pad = 0.01 * (hi - lo) + 1e-6
            stage["bounds"] = f"([{lo[0] - pad[0]}, {hi[0] + pad[0]}], [{lo[1] - pad[1]}, {hi[1] + pad[1]}])"
    pipeline = pdal.Pipeline(json.dumps([stage]))
    try:
        pipeline.execute()
    except RuntimeError as exc:
        raise TileError(f"{source}: PDAL {stage_type} failed: {exc}") from None
    arrays = pipeline.arrays
    from pyproj import CRS

    wkt = _srs_wkt(pipeline.metadata, stage_type)
    if wkt and arrays and sum(len(a) for a in arrays):
        xyz = np.concatenate([np.column_stack([a["X"], a["Y"], a["Z"]]) for a in arrays if len(a)])
        if not plausible_crs(CRS.from_user_input(wkt), xyz.min(axis=0), xyz.max(axis=0)):
            wkt = None  # as in agloc.io.las: a geocentric tag on projected numbers
    wkt = wkt or crs_fallback
    if wkt is None:
        raise TileError(f"{source}: the source has no usable CRS and no fallback was given; set als.tile_crs")
    z_unit = z_unit_m(CRS.from_user_input(wkt))
    parts, cls_parts, int_parts = [], [], []
    for arr in arrays:
        cls = np.asarray(arr["Classification"], dtype=np.uint8)
        inten = np.asarray(arr["Intensity"], dtype=np.uint16) if "Intensity" in arr.dtype.names else \
            np.zeros(len(arr), np.uint16)
        pts = np.column_stack([arr["X"], arr["Y"], np.asarray(arr["Z"], dtype=np.float64) * z_unit])
        if classes is not None:
            keep = np.isin(cls, np.fromiter(classes, dtype=np.int64))
            pts, cls, inten = pts[keep], cls[keep], inten[keep]
        try:
            enu = frame.crs_to_enu(pts, wkt)
        except GeoError as exc:
            raise TileError(f"{source}: {exc}") from None
        if footprint is not None:
            keep = points_inside(enu, footprint)
            enu, cls, inten = enu[keep], cls[keep], inten[keep]
        parts.append(enu)
        cls_parts.append(cls)
        int_parts.append(inten)
    if not parts:
        return AlsCloud(np.empty((0, 3)), np.empty(0, np.uint8), np.empty(0, np.uint16), source)
    return AlsCloud(np.concatenate(parts), np.concatenate(cls_parts), np.concatenate(int_parts), source)
