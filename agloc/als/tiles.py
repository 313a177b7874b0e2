"""ALS tile indexes: the model, the GeoJSON and CSV parsers, and the selection along a trajectory.

A tile index lists a city's ALS tiles with their footprints (in the index CRS), where to fetch them,
and optionally their sha256 and point count. docs/tile-index.md describes the format. An index is
untrusted input (it may come from a public server): every field is checked, a relative ``url`` may
not climb out of the index's folder (``..``), absolute paths, drive letters, backslashes, NUL and
control characters are refused, URL schemes are allow-listed by the city file, a remote index
may not point at local files, and a local tile (relative or ``file://``) must resolve, symlinks
included, inside the index's folder or another folder the city allows (``als.local_tile_roots``).
Anything wrong is a ``TileError`` (or ``SecurityError``) naming the index and the feature or row;
URLs in messages are redacted (a presigned URL's signature never reaches a log).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any
from urllib.parse import unquote, urlsplit

import numpy as np

from agloc.als.download import FetchLimits, city_local_roots, read_url_bytes
from agloc.als.urls import CONTROL, check_local_path, check_url, open_regular_file, url_scheme
from agloc.config import MIN_DOWNLOAD_BYTES_PER_S
from agloc.errors import AglocError, GeoError, SecurityError, TileError
from agloc.redact import redact, redact_url
from agloc.types import JsonObject

if TYPE_CHECKING:
    from shapely.geometry.base import BaseGeometry

    from agloc.config import CityConfig
    from agloc.geo import EnuFrame
    from agloc.io.las import AlsCloud

log = logging.getLogger(__name__)

MAX_INDEX_BYTES = 64 * 1024 * 1024
"""Largest tile index accepted, bytes (a million tiles fit in far less)."""
MAX_TILES = 1_000_000
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,127}$")
_SHA256 = re.compile(r"^[0-9a-fA-F]{64}$")
KNOWN_SCHEMES = ("https", "http", "s3", "file")


@dataclass
class TileEntry:
    """One ALS tile of an index.

    footprint: shapely Polygon or MultiPolygon in the index CRS (its units).
    url: absolute URL (https://, http://, s3://, file://) the tile is fetched from.
    survey_date: ISO date (YYYY-MM-DD) the index gives for the tile's survey, if any (the release
        records it; without it the LAS header's creation date is taken, see ``agloc.release.tree.tile_inputs``).
    """

    id: str
    url: str
    footprint: BaseGeometry
    sha256: str | None = None
    point_count: int | None = None
    survey_date: str | None = None


@dataclass
class TileIndex:
    """A parsed tile index: ``crs`` of the footprints, the tiles, and where the index came from."""

    crs: str
    tiles: list[TileEntry]
    source: str

    def __len__(self) -> int:
        return len(self.tiles)


# ----------------------------------------------------------------------------------------------
# URLs


def _check_relative(ref: str, where: str) -> None:
    """A relative tile reference stays below the index's folder: no '..', no absolute path."""
    if CONTROL.search(ref) or "\x00" in unquote(ref):
        raise SecurityError(f"{where}: url contains NUL or control characters; refused")
    if "\\" in ref:
        raise SecurityError(f"{where}: url {ref!r} contains a backslash; use '/' in relative urls")
    if ref.startswith("/") or re.match(r"^[A-Za-z]:", ref):
        raise SecurityError(f"{where}: url {ref!r} is an absolute path; tile urls are absolute URLs "
                            "with a scheme or paths relative to the index")
    path = unquote(urlsplit(ref).path)
    if any(part == ".." for part in PurePosixPath(path).parts) or ".." in path.split("/"):
        raise SecurityError(f"{where}: url {ref!r} climbs out of the index's folder with '..'; refused")
    if not path or path.endswith("/"):
        raise TileError(f"{where}: url {ref!r} names no file")


def _resolve_url(ref: str, base: str, base_is_local: bool, allowed: Sequence[str], where: str,
                 local_roots: Sequence[str | Path] | None = None) -> str:
    """An index ``url`` made absolute against the index location ``base``, then checked.

    A local tile must resolve (symlinks included) inside ``local_roots``; None means the folder of
    a local index ``base``.
    """
    roots = [os.path.dirname(os.path.abspath(base))] if local_roots is None else list(local_roots)
    scheme = url_scheme(ref)
    if scheme is None:
        _check_relative(ref, where)
        if base_is_local:
            path = (Path(base).parent / unquote(ref)).absolute()
            check_local_path(path, roots, where=where)
            return check_url(path.as_uri(), allowed, where=where)
        # against the index's folder: its query (a presigned index's signature, which may hold '/')
        # is no part of the folder, and does not sign the tiles anyway
        parts = urlsplit(base)
        folder = parts.path.rpartition("/")[0]
        return check_url(f"{parts.scheme}://{parts.netloc}{folder}/{ref}", allowed, where=where)
    if scheme == "file" and not base_is_local:
        raise SecurityError(f"{where}: a remote index may not point at local files ({redact(ref)!r}); refused")
    url = check_url(ref, allowed, where=where)
    if scheme == "file":
        from urllib.request import url2pathname

        check_local_path(url2pathname(urlsplit(url).path), roots, where=where)
    return url


# ----------------------------------------------------------------------------------------------
# Field checks


def _check_crs(value: Any, where: str) -> str:
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    if not isinstance(value, str) or not value.strip() or len(value) > 20_000:
        raise TileError(f"{where}: crs must be a CRS string such as 'EPSG:2326'")
    try:
        crs = CRS.from_user_input(value)
    except (CRSError, ValueError, TypeError) as exc:
        raise TileError(f"{where}: unknown CRS {value!r}: {exc}") from None
    if crs.is_geocentric:
        raise TileError(f"{where}: CRS {value!r} is geocentric; footprints need a projected CRS")
    return value


def _check_id(value: Any, where: str) -> str:
    if isinstance(value, int) and not isinstance(value, bool):
        value = str(value)
    if not isinstance(value, str) or not _ID.match(value):
        raise TileError(f"{where}: tile id {value!r} must be 1-128 characters of letters, digits, '_.+-', "
                        "starting with a letter or digit")
    return value


def _check_sha(value: Any, where: str) -> str | None:
    if value is None or value == "":
        return None
    if not isinstance(value, str) or not _SHA256.match(value):
        raise TileError(f"{where}: sha256 must be 64 hexadecimal digits, got {str(value)[:80]!r}")
    return value.lower()


def _check_count(value: Any, where: str) -> int | None:
    if value is None or value == "":
        return None
    if isinstance(value, str):
        if not value.strip().isdigit():
            raise TileError(f"{where}: point_count must be a whole number >= 0, got {value[:40]!r}")
        value = int(value.strip())
    if isinstance(value, bool) or not isinstance(value, int) or value < 0 or value > 2**64 - 1:
        raise TileError(f"{where}: point_count must be a whole number >= 0, got {value!r}")
    return int(value)


def _check_footprint(geom: BaseGeometry, where: str) -> BaseGeometry:
    if geom.geom_type not in ("Polygon", "MultiPolygon"):
        raise TileError(f"{where}: footprint must be a Polygon or MultiPolygon, got {geom.geom_type}")
    if not geom.is_valid:
        raise TileError(f"{where}: footprint is not a valid polygon (self-intersecting ring?)")
    if geom.is_empty or not math.isfinite(geom.area) or geom.area <= 0:
        raise TileError(f"{where}: footprint is empty or has no area")
    return geom


def _ring(coords: Any, where: str) -> list[tuple[float, float]]:
    if not isinstance(coords, list) or len(coords) < 4:
        raise TileError(f"{where}: a polygon ring needs at least 4 positions")
    out = []
    for pos in coords:
        if (not isinstance(pos, list) or len(pos) < 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in pos[:3])):
            raise TileError(f"{where}: a position must be a list of 2 or 3 numbers")
        x, y = float(pos[0]), float(pos[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise TileError(f"{where}: positions must be finite numbers")
        out.append((x, y))
    return out


def _geojson_geometry(geom: Any, where: str) -> BaseGeometry:
    from shapely.geometry import MultiPolygon, Polygon

    if not isinstance(geom, dict):
        raise TileError(f"{where}: 'geometry' must be a GeoJSON Polygon or MultiPolygon object")
    kind, coords = geom.get("type"), geom.get("coordinates")

    def polygon(rings: Any) -> Polygon:
        if not isinstance(rings, list) or not rings:
            raise TileError(f"{where}: a polygon needs at least one ring")
        return Polygon(_ring(rings[0], where), [_ring(r, where) for r in rings[1:]])

    if kind == "Polygon":
        return _check_footprint(polygon(coords), where)
    if kind == "MultiPolygon":
        if not isinstance(coords, list) or not coords:
            raise TileError(f"{where}: a MultiPolygon needs at least one polygon")
        return _check_footprint(MultiPolygon([polygon(c) for c in coords]), where)
    raise TileError(f"{where}: footprint must be a Polygon or MultiPolygon, got {str(kind)[:40]!r}")


# ----------------------------------------------------------------------------------------------
# Parsers


def _geojson_crs(doc: JsonObject, where: str) -> str | None:
    crs = doc.get("crs")
    if crs is None:
        return None
    if isinstance(crs, str):
        return _check_crs(crs, f"{where}: member 'crs'")
    if isinstance(crs, dict) and isinstance(crs.get("properties"), dict):
        return _check_crs(crs["properties"].get("name"), f"{where}: member 'crs'")
    raise TileError(f"{where}: member 'crs' must be a string or "
                    "{'type': 'name', 'properties': {'name': ...}}")


def parse_geojson_index(text: str, *, source: str, default_crs: str, allowed_schemes: Sequence[str],
                        base_is_local: bool, local_roots: Sequence[str | Path] | None = None) -> TileIndex:
    """Parse a GeoJSON FeatureCollection tile index (see docs/tile-index.md)."""
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, RecursionError, ValueError) as exc:
        raise TileError(f"{source}: not valid JSON: {str(exc)[:200]}") from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise TileError(f"{source}: a GeoJSON tile index must be a FeatureCollection")
    crs = _geojson_crs(doc, source) or default_crs
    features = doc.get("features")
    if not isinstance(features, list):
        raise TileError(f"{source}: 'features' must be a list")
    if len(features) > MAX_TILES:
        raise SecurityError(f"{source}: {len(features)} features, more than the {MAX_TILES} accepted")
    tiles = []
    for i, feat in enumerate(features):
        where = f"{source}: feature {i}"
        if not isinstance(feat, dict) or feat.get("type") != "Feature":
            raise TileError(f"{where}: must be a GeoJSON Feature")
        props = feat.get("properties")
        if not isinstance(props, dict):
            raise TileError(f"{where}: 'properties' must be an object with at least 'url'")
        tid = _check_id(props.get("id", feat.get("id", f"tile{i}")), where)
        where = f"{source}: feature {i} (tile {tid})"
        url = props.get("url")
        if not isinstance(url, str) or not url:
            raise TileError(f"{where}: property 'url' is missing or not a string")
        tiles.append(TileEntry(
            id=tid,
            url=_resolve_url(url, source, base_is_local, allowed_schemes, where, local_roots),
            footprint=_geojson_geometry(feat.get("geometry"), where),
            sha256=_check_sha(props.get("sha256"), where),
            point_count=_check_count(props.get("point_count"), where),
            survey_date=_check_date(props.get("survey_date"), where),
        ))
    return _finish(TileIndex(crs=crs, tiles=tiles, source=source))


_CSV_BASE = ("id", "url", "sha256", "point_count")
_CSV_BOX = ("minx", "miny", "maxx", "maxy")


def parse_csv_index(text: str, *, source: str, default_crs: str, allowed_schemes: Sequence[str],
                    base_is_local: bool, local_roots: Sequence[str | Path] | None = None) -> TileIndex:
    """Parse a CSV tile index: ``id,url,sha256,point_count,wkt`` or ``...,minx,miny,maxx,maxy``."""
    from shapely import wkt as shapely_wkt
    from shapely.errors import ShapelyError
    from shapely.geometry import box

    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as exc:
        raise TileError(f"{source}: not valid CSV: {exc}") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise TileError(f"{source}: the CSV tile index is empty (no header row)")
    header = [c.strip().lower() for c in rows[0]]
    missing = [c for c in _CSV_BASE if c not in header]
    has_wkt, has_box = "wkt" in header, all(c in header for c in _CSV_BOX)
    if missing or not (has_wkt or has_box):
        raise TileError(f"{source}: CSV header must have columns {','.join(_CSV_BASE)} and either wkt or "
                        f"{','.join(_CSV_BOX)}; got {','.join(header)[:200]}")
    if len(rows) - 1 > MAX_TILES:
        raise SecurityError(f"{source}: {len(rows) - 1} rows, more than the {MAX_TILES} accepted")
    col = {name: header.index(name) for name in header}
    tiles = []
    for line, row in enumerate(rows[1:], start=2):
        where = f"{source}: row {line}"
        if len(row) != len(header):
            raise TileError(f"{where}: {len(row)} fields, the header has {len(header)}")
        tid = _check_id(row[col["id"]].strip(), where)
        where = f"{source}: row {line} (tile {tid})"
        if has_wkt:
            try:
                geom = shapely_wkt.loads(row[col["wkt"]])
            except (ShapelyError, ValueError, TypeError, AttributeError) as exc:
                raise TileError(f"{where}: footprint WKT cannot be parsed: {str(exc)[:200]}") from None
        else:
            try:
                minx, miny, maxx, maxy = (float(row[col[c]]) for c in _CSV_BOX)
            except ValueError:
                raise TileError(f"{where}: minx, miny, maxx, maxy must be numbers") from None
            if not all(map(math.isfinite, (minx, miny, maxx, maxy))) or minx >= maxx or miny >= maxy:
                raise TileError(f"{where}: the box needs finite minx < maxx and miny < maxy")
            geom = box(minx, miny, maxx, maxy)
        url = row[col["url"]].strip()
        if not url:
            raise TileError(f"{where}: url is empty")
        tiles.append(TileEntry(
            id=tid,
            url=_resolve_url(url, source, base_is_local, allowed_schemes, where, local_roots),
            footprint=_check_footprint(geom, where),
            sha256=_check_sha(row[col["sha256"]].strip(), where),
            point_count=_check_count(row[col["point_count"]].strip(), where),
            survey_date=_check_date(row[col["survey_date"]].strip() if "survey_date" in col else None, where),
        ))
    return _finish(TileIndex(crs=default_crs, tiles=tiles, source=source))


def _check_date(value: object, where: str) -> str | None:
    """An optional ``survey_date``: an ISO date (YYYY-MM-DD), returned as that string."""
    import datetime

    if value in (None, ""):
        return None
    if isinstance(value, str):
        try:
            return datetime.date.fromisoformat(value).isoformat()
        except ValueError:
            pass
    raise TileError(f"{where}: survey_date {str(value)[:40]!r} is not an ISO date YYYY-MM-DD")


def _finish(index: TileIndex) -> TileIndex:
    ids = [t.id for t in index.tiles]
    if len(set(ids)) != len(ids):
        dupes = sorted({i for i in ids if ids.count(i) > 1})[:10]
        raise TileError(f"{index.source}: tile ids must be unique; repeated: {', '.join(dupes)}")
    if not index.tiles:
        raise TileError(f"{index.source}: the tile index lists no tiles")
    return index


def parse_tile_index(data: bytes, *, source: str, default_crs: str, allowed_schemes: Sequence[str],
                     base_is_local: bool = True, local_roots: Sequence[str | Path] | None = None) -> TileIndex:
    """Parse tile-index bytes (GeoJSON or CSV, told apart by suffix, else by the first character).

    ``source`` names the index in messages and is the base relative ``url``s resolve against.
    ``local_roots``: folders local tiles may resolve into (None: the folder of ``source``).
    Every failure is an ``AglocError`` subclass naming ``source``.
    """
    shown = redact_url(source) if url_scheme(source) else source
    if shown == source:
        return _parse_tile_index(data, source=source, default_crs=default_crs, allowed_schemes=allowed_schemes,
                                 base_is_local=base_is_local, local_roots=local_roots)
    # a presigned index URL: its signature and token must not reach a console, a log or the Prefect
    # database through an error message or the index's ``source``
    try:
        index = _parse_tile_index(data, source=source, default_crs=default_crs, allowed_schemes=allowed_schemes,
                                  base_is_local=base_is_local, local_roots=local_roots)
    except AglocError as exc:
        raise type(exc)(str(exc).replace(source, shown)) from None
    index.source = shown
    return index


def _parse_tile_index(data: bytes, *, source: str, default_crs: str, allowed_schemes: Sequence[str],
                      base_is_local: bool, local_roots: Sequence[str | Path] | None) -> TileIndex:
    if len(data) > MAX_INDEX_BYTES:
        raise SecurityError(f"{source}: tile index is {len(data)} bytes, more than {MAX_INDEX_BYTES}")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise TileError(f"{source}: tile index is not UTF-8 text: {exc}") from None
    if "\x00" in text:
        raise TileError(f"{source}: tile index contains NUL bytes; not a text file")
    _check_crs(default_crs, f"{source}: default CRS")
    suffix = PurePosixPath(urlsplit(source).path if url_scheme(source) else source).suffix.lower()
    is_json = suffix in (".geojson", ".json") or (suffix != ".csv" and text.lstrip().startswith("{"))
    parse = parse_geojson_index if is_json else parse_csv_index
    try:
        return parse(text, source=source, default_crs=default_crs, allowed_schemes=allowed_schemes,
                      base_is_local=base_is_local, local_roots=local_roots)
    except AglocError:
        raise
    except RecursionError:
        raise TileError(f"{source}: tile index is nested too deeply") from None


def load_tile_index(
    source: str,
    *,
    default_crs: str,
    allowed_schemes: Sequence[str],
    s3_endpoint_url: str | None = None,
    timeout_s: float = 60.0,
    min_bytes_per_s: float | None = None,
    local_roots: Sequence[str | Path] | None = None,
) -> TileIndex:
    """Load a tile index from a path, ``file://``, ``http(s)://`` or ``s3://`` URL.

    default_crs: CRS of the footprints when the index names none (the city's ``als.index_crs``).
    allowed_schemes: URL schemes the index and its tiles may use (the city's ``als.allowed_schemes``);
        a plain path always loads (it comes from the city file), its tiles' schemes are still checked.
    min_bytes_per_s: rate floor of a remote index's download (None: the library default).
    local_roots: folders local tiles may resolve into (None: the index's own folder;
        ``agloc.als.download.city_local_roots`` gives a city's).
    """
    scheme = url_scheme(source)
    if scheme is None or scheme == "file":
        if scheme == "file":
            check_url(source, allowed_schemes, where="tile index")
            from urllib.request import url2pathname

            path = Path(url2pathname(urlsplit(source).path))
        else:
            path = Path(source)
        try:
            # the index may be a symlink (it is named by the city file); a FIFO would block forever
            with open_regular_file(os.path.realpath(path), what="tile index") as fh:
                size = os.fstat(fh.fileno()).st_size
                if size > MAX_INDEX_BYTES:
                    raise SecurityError(f"{path}: tile index is {size} bytes, more than {MAX_INDEX_BYTES}")
                data = fh.read(MAX_INDEX_BYTES + 1)
        except OSError as exc:
            raise TileError(f"{path}: cannot read tile index: {exc}") from None
        return parse_tile_index(data, source=str(path.absolute()), default_crs=default_crs,
                                allowed_schemes=allowed_schemes, base_is_local=True, local_roots=local_roots)
    check_url(source, allowed_schemes, where="tile index")
    data = read_url_bytes(source, limits=FetchLimits(
        allowed_schemes=tuple(allowed_schemes), max_bytes=MAX_INDEX_BYTES, s3_endpoint_url=s3_endpoint_url,
        timeout_s=timeout_s, min_bytes_per_s=MIN_DOWNLOAD_BYTES_PER_S if min_bytes_per_s is None else min_bytes_per_s))
    return parse_tile_index(data, source=source, default_crs=default_crs, allowed_schemes=allowed_schemes,
                            base_is_local=False)


# ----------------------------------------------------------------------------------------------
# Selection


def trajectory_to_index_crs(frame: EnuFrame, positions_enu: np.ndarray, crs: str) -> np.ndarray:
    """positions_enu (N, 3) metres, city ENU frame -> (N, 3) in the index CRS and its units."""
    return frame.enu_to_crs(np.asarray(positions_enu, dtype=np.float64), crs)


def _metres_to_crs_units(metres: float, crs: str) -> float:
    from agloc.geo import crs_linear_unit_m

    try:
        return metres / crs_linear_unit_m(crs)
    except GeoError as exc:
        raise TileError(f"index CRS {crs!r}: {exc}") from None


def select_tiles(index: TileIndex, points_index_crs: np.ndarray, buffer_m: float) -> list[TileEntry]:
    """The tiles whose footprints intersect the trajectory line buffered by ``buffer_m`` metres.

    points_index_crs: (N, 2) or (N, 3) trajectory positions in the index CRS (its units; z unused).
    buffer_m: metres, converted to the CRS's linear unit (US survey feet, feet, metres).
    Returns the selected entries in index order; none is a ``TileError``.
    """
    import shapely

    from agloc.als.regions import track_line

    pts = np.asarray(points_index_crs, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3) or len(pts) == 0:
        raise TileError(f"{index.source}: trajectory must be an (N, 2) or (N, 3) array with N >= 1, "
                        f"got shape {pts.shape}")
    xy = pts[:, :2]
    if not np.all(np.isfinite(xy)):
        raise TileError(f"{index.source}: trajectory positions contain NaN or Inf")
    if buffer_m < 0:
        raise TileError(f"buffer_m must be >= 0, got {buffer_m}")
    corridor = track_line(xy).buffer(max(_metres_to_crs_units(buffer_m, index.crs), 1e-9))
    tree = shapely.STRtree([t.footprint for t in index.tiles])
    hits = sorted(int(i) for i in tree.query(corridor, predicate="intersects"))
    if not hits:
        bx = shapely.total_bounds([t.footprint for t in index.tiles])
        raise TileError(
            f"{index.source}: no tile is near the trajectory (none within {buffer_m:g} m); the index covers "
            f"x {bx[0]:.1f}..{bx[2]:.1f}, y {bx[1]:.1f}..{bx[3]:.1f} and the trajectory spans "
            f"x {xy[:, 0].min():.1f}..{xy[:, 0].max():.1f}, y {xy[:, 1].min():.1f}..{xy[:, 1].max():.1f} "
            f"in {index.crs}; check the index, its CRS and the city's enu_origin")
    return [index.tiles[i] for i in hits]


def select_region_tiles(index: TileIndex, frame: EnuFrame, regions: Sequence[tuple[int, int]], size_m: float,
                        margin_m: float) -> list[TileEntry]:
    """The tiles whose footprints meet the windows of the city's grid ``regions`` (grid indices of
    ``size_m`` squares in the ENU frame, each grown by ``margin_m``: ``agloc.als.regions``), in index order.

    The windows' outline is carried into the index CRS at 10 m steps (a projection bends a straight ENU
    edge by far less than a millimetre over 10 m) and grown by a metre there, so no tile a window
    touches is missed; a tile that meets only that metre adds no point (the points are cut to the windows)."""
    import shapely

    from agloc.als.regions import windows_outline

    if not regions:
        raise TileError(f"{index.source}: no ALS region to select tiles for")
    outline = shapely.segmentize(windows_outline(regions, size_m, margin_m), 10.0)

    def to_crs(xy: np.ndarray) -> np.ndarray:
        enu = np.column_stack([xy, np.zeros(len(xy))])
        return np.asarray(frame.enu_to_crs(enu, index.crs))[:, :2]

    area = shapely.transform(outline, to_crs).buffer(_metres_to_crs_units(1.0, index.crs))
    tree = shapely.STRtree([t.footprint for t in index.tiles])
    hits = sorted(int(i) for i in tree.query(area, predicate="intersects"))
    if not hits:
        bx, ax = shapely.total_bounds([t.footprint for t in index.tiles]), area.bounds
        raise TileError(
            f"{index.source}: no tile meets the {len(regions)} ALS region(s) of the trajectory; the index covers "
            f"x {bx[0]:.1f}..{bx[2]:.1f}, y {bx[1]:.1f}..{bx[3]:.1f} and the regions x {ax[0]:.1f}..{ax[2]:.1f}, "
            f"y {ax[1]:.1f}..{ax[3]:.1f} in {index.crs}; check the index, its CRS and the city's enu_origin")
    return [index.tiles[i] for i in hits]


def select_track_tiles(index: TileIndex, frame: EnuFrame, cfg: CityConfig,
                       tracks_enu: Sequence[np.ndarray]) -> list[TileEntry]:
    """The tiles a build over the trajectories ``tracks_enu`` ((N, 3) metres each, city ENU) reads, in
    index order: those within ``als.buffer_m`` of a track, or with ``als.feature_area: regions`` those
    meeting the windows of every grid region within that buffer (:func:`select_region_tiles`)."""
    from agloc.als.regions import corridor_regions

    als, reg = cfg.als, cfg.processing.registration
    if als.feature_area == "regions":
        regions = corridor_regions([np.asarray(t)[:, :2] for t in tracks_enu], als.buffer_m, reg.region_size_m)
        return select_region_tiles(index, frame, regions, reg.region_size_m, reg.region_margin_m)
    chosen: set[str] = set()
    for t in tracks_enu:  # each track its own line: no corridor between one's end and the next's start
        chosen.update(e.id for e in select_tiles(index, trajectory_to_index_crs(frame, t, index.crs), als.buffer_m))
    return [e for e in index.tiles if e.id in chosen]


# ----------------------------------------------------------------------------------------------
# Footprint check after reading


def verify_footprint(
    cloud: AlsCloud,
    entry: TileEntry,
    frame: EnuFrame,
    index_crs: str,
    *,
    tolerance_m: float = 5.0,
    max_outside_fraction: float = 0.01,
    sample: int = 20_000,
) -> None:
    """Check that a tile's points fall inside its index footprint (buffered by ``tolerance_m``).

    cloud: the tile read into the city ENU frame; up to ``sample`` evenly spaced points are taken
    back into the index CRS. More than ``max_outside_fraction`` outside is a ``TileError``: the file's
    CRS (or the fallback ``als.tile_crs``) does not match the data, or the index is wrong.
    """
    import shapely

    n = len(cloud.points_enu)
    if n == 0:
        return
    idx = np.unique(np.linspace(0, n - 1, min(n, sample)).astype(np.int64))
    try:
        pts = frame.enu_to_crs(cloud.points_enu[idx], index_crs)
    except GeoError as exc:
        raise TileError(f"{cloud.source}: {exc}") from None
    region = entry.footprint.buffer(_metres_to_crs_units(tolerance_m, index_crs))
    shapely.prepare(region)
    finite = np.all(np.isfinite(pts[:, :2]), axis=1)
    inside = np.zeros(len(pts), bool)
    inside[finite] = shapely.intersects_xy(region, pts[finite, 0], pts[finite, 1])
    outside = 1.0 - inside.mean()
    if outside > max_outside_fraction:
        c = np.nanmedian(pts[:, :2], axis=0)
        b = entry.footprint.bounds
        raise TileError(
            f"{cloud.source}: {outside:.0%} of the tile's points fall outside the footprint of tile "
            f"{entry.id!r} in the index — wrong CRS? The points centre on ({c[0]:.1f}, {c[1]:.1f}) and the "
            f"footprint spans x {b[0]:.1f}..{b[2]:.1f}, y {b[1]:.1f}..{b[3]:.1f} in {index_crs}; check the "
            "file's CRS VLR or the city's als.tile_crs")


def read_tile(
    entry: TileEntry,
    path: str | Path,
    frame: EnuFrame,
    index_crs: str,
    *,
    crs_fallback: str | None = None,
    classes: set[int] | None = None,
    footprint_enu: BaseGeometry | None = None,
    tolerance_m: float = 5.0,
) -> AlsCloud:
    """Read a fetched tile into the city ENU frame and check it against its index entry.

    The header's point count must match the entry's ``point_count`` (when the index gives one) and
    the points must fall inside the entry's footprint (``verify_footprint``); only then are they
    clipped to ``footprint_enu`` (a shapely geometry in ENU metres), if given.
    Returns an ``AlsCloud`` (points_enu (N, 3) float64 metres, city ENU frame).
    """
    from agloc.io.las import check_las_header, points_inside, read_las_enu

    try:
        info = check_las_header(path)
        if entry.point_count is not None and info.point_count != entry.point_count:
            raise TileError(f"{path}: the file holds {info.point_count} points but the index says tile "
                            f"{entry.id!r} has {entry.point_count}; the index or the file is out of date")
        cloud = read_las_enu(path, frame, crs_fallback=crs_fallback, classes=classes)
        verify_footprint(cloud, entry, frame, index_crs, tolerance_m=tolerance_m)
    except TileError as exc:
        # the local path is the download cache's hash name: say which tile of the index it is
        reason = str(exc)
        reason = reason[len(str(path)) + 2:] if reason.startswith(f"{path}: ") else reason
        raise TileError(f"tile {entry.id!r} ({redact_url(entry.url)}, fetched to {path}): {reason}") from None
    if footprint_enu is not None:
        keep = points_inside(cloud.points_enu, footprint_enu)
        cloud = cloud.subset(keep)
    return cloud


# ----------------------------------------------------------------------------------------------
# A city's index


def city_tile_index(cfg: CityConfig) -> TileIndex:
    """The city's tile index, loaded with its schemes, endpoint, rate floor and local folders."""
    als = cfg.als
    return load_tile_index(cfg.resolve(als.tile_index), default_crs=als.index_crs or cfg.crs,
                           allowed_schemes=als.allowed_schemes, s3_endpoint_url=als.s3_endpoint_url,
                           min_bytes_per_s=als.min_download_bytes_per_s, local_roots=city_local_roots(cfg))


def select_city_tiles(cfg: CityConfig, tracks_enu: Sequence[np.ndarray]) -> list[TileEntry]:
    """The city's index tiles a build over the trajectories ``tracks_enu`` ((N, 3) metres each, city
    ENU) reads (:func:`select_track_tiles`)."""
    from agloc.geo import frame_from_config

    return select_track_tiles(city_tile_index(cfg), frame_from_config(cfg.enu_origin), cfg, tracks_enu)
