"""Submaps: rigid pieces of the odometry map that are registered to the ALS one by one.

The keyframe sequence is cut every ``length_m - overlap_m`` metres of travel into pieces
``length_m`` long, so consecutive submaps share ``overlap_m`` of keyframes (a keyframe may belong to
several submaps). Each submap aggregates its keyframes' deskewed clouds in the frame of its anchor
keyframe (the one nearest the middle of its stretch, so rotation errors of the registration move
its ends least), voxelizes ground and non-ground points separately (the labels survive), and stores
the result in a content-addressed cache: the file name is the sha256 of every input (keyframe cloud
bytes, relative poses, voxel size), so a second build with the same inputs reads nothing new and
writes nothing.

Odometry drift inside a submap is not corrected by its registration: ``length_m`` trades that drift
(it grows with length) against the geometry a registration needs (see ``benchmarks/bench_odometry.py``).

Frames: map = the odometry map frame (city ENU when odometry started from the INS); anchor = the
LiDAR frame of the anchor keyframe.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from shapely.geometry import LineString, MultiPoint, Point, Polygon

from agloc.config import SubmapParams
from agloc.errors import AglocError
from agloc.frontend.odometry import OdometryResult, load_keyframe_cloud, load_points_and_ground
from agloc.io.atomic import save_npz_atomic
from agloc.trajectory import invert_T, transform_points

log = logging.getLogger(__name__)

_CACHE_VERSION = b"agloc-submap-v3"
"""v2: voxel centroids by small_gicp (the cells of v1's Open3D, in another order). v3: the keyframes'
LiDAR origins (``viewpoints_anchor``) stored beside the points."""


@dataclass
class Submap:
    """One rigid submap.

    anchor: keyframe index whose LiDAR frame the points are in. keyframes: keyframe indices it holds.
    T_map_anchor: (4, 4) the anchor's odometry pose (the initial value registration refines).
    path: npz in the cache with points_anchor (M, 3) float32 m, ground (M,) bool, keyframes (K,) int64,
    viewpoints_anchor (K, 3) float64 m (the keyframes' LiDAR origins in the anchor frame: where each
    point's scanner stood, for the registration's visibility test).
    length_m: travel between its first and last keyframe. footprint: map-XY polygon of its points
    near the track. from_cache: the npz already existed (same inputs) and was not rebuilt.
    """

    id: int
    anchor: int
    keyframes: list[int]
    T_map_anchor: np.ndarray
    path: Path
    length_m: float
    footprint: Polygon
    from_cache: bool = False


def load_submap_points(submap: Submap) -> tuple[np.ndarray, np.ndarray]:
    """(points_anchor (M, 3) float32, metres, anchor LiDAR frame; ground (M,) bool) of a submap."""
    return load_points_and_ground(submap.path, "points_anchor", "submap file")


def _cut(dist: np.ndarray, length: float, overlap: float, ends: bool = False) -> list[np.ndarray]:
    """Keyframe index ranges: windows [s, s + length] every (length - overlap) of travel.

    The last window is stretched back to full length when the sequence ends inside it, and a
    sequence shorter than one window is one submap. With ``ends``, a window of half the length
    opens and closes the list, ``[0, length / 2]`` and ``[total - length / 2, total]``: the full
    windows' anchors (their middles) lie half a window in from each end, so without these the
    first and last stretches hang on one anchor through the odometry alone.
    """
    total = float(dist[-1]) if len(dist) else 0.0
    step = length - overlap
    if total <= length:
        return [np.arange(len(dist))]
    if ends:
        inner = _cut(dist, length, overlap)
        first = np.flatnonzero(dist <= 0.5 * length + 1e-9)
        last = np.flatnonzero(dist >= total - 0.5 * length - 1e-9)
        return [first, *inner, last]
    out: list[np.ndarray] = []
    s = 0.0
    while True:
        e = s + length
        if e >= total:
            s = max(total - length, 0.0)
            idx = np.flatnonzero((dist >= s - 1e-9) & (dist <= total + 1e-9))
            if not out or not np.array_equal(idx, out[-1]):
                out.append(idx)
            break
        out.append(np.flatnonzero((dist >= s - 1e-9) & (dist <= e + 1e-9)))
        s += step
    return [o for o in out if len(o)]


def _voxelize(points: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) centroids of the occupied ``voxel`` cells of ``points`` (N, 3), anchor frame, on Open3D's
    ``voxel_down_sample`` grid (cells from the cloud's lower corner less half a voxel): the same cells and
    centroids to 1e-13 m, in another order, computed by small_gicp in a third of the time (a submap's
    350k points: 0.05 vs 0.12-0.2 s; Open3D's also holds the GIL), on the build's critical path."""
    import small_gicp

    if len(points) == 0:
        return np.zeros((0, 3))
    pts = np.asarray(points, dtype=np.float64)
    origin = pts.min(axis=0) - 0.5 * voxel
    down = small_gicp.voxelgrid_sampling(np.ascontiguousarray(pts - origin), voxel, num_threads=1)
    return np.asarray(down.points())[:, :3] + origin


def _file_digest(path: Path, cache: dict[Path, bytes]) -> bytes:
    if path not in cache:
        h = hashlib.sha256()
        try:
            with open(path, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
        except OSError as exc:
            raise AglocError(f"{path}: keyframe cloud cannot be read: {exc}; rerun odometry with a "
                             "keyframe_dir") from None
        cache[path] = h.digest()
    return cache[path]


def _largest_polygon(geom: Any) -> Polygon:
    """The polygon of a buffer that GEOS returned in pieces: a track whose last points are millimetres
    apart buffered to 8959 m² plus a 0.12 m² sliver (a 1 km synthetic drive, seed 10), a MultiPolygon
    the footprint could not be made of. The sliver is an artefact of the buffer, not area of the track."""
    if isinstance(geom, Polygon):
        return geom
    parts = [g for g in getattr(geom, "geoms", ()) if isinstance(g, Polygon) and not g.is_empty]
    return max(parts, key=lambda g: g.area) if parts else Polygon()


def _footprint(points_map_xy: np.ndarray, track_xy: np.ndarray, radius: float) -> Polygon:
    """Convex hull of the points clipped to the track buffered by ``radius``."""
    track = Point(track_xy[0]) if len(track_xy) == 1 else LineString(track_xy)
    zone = _largest_polygon(track.buffer(radius))
    if len(points_map_xy) < 3:
        return Polygon(zone)
    step = max(1, len(points_map_xy) // 20000)
    sample = np.asarray(points_map_xy[::step], dtype=np.float64)
    try:  # Qhull picks the hull's corners (GEOS made a geometry of all 20000 points first: 1 km, 1 of 7 s)
        from scipy.spatial import ConvexHull, QhullError

        sample = sample[ConvexHull(sample).vertices]
    except (QhullError, ValueError):  # points on a line: GEOS makes its hull of them as before
        pass
    hull = MultiPoint(sample).convex_hull.intersection(zone)
    if isinstance(hull, Polygon) and not hull.is_empty:
        return hull
    return Polygon(zone)


def build_submaps(odom: OdometryResult, params: SubmapParams, cache_dir: Path,
                  progress: Callable[[float, str], None] | None = None) -> list[Submap]:
    """Cut, aggregate, voxelize and cache the submaps of one odometry run.

    cache_dir: folder of the content-addressed npz files (created if missing). Raises AglocError
    when the odometry result has no keyframe clouds or a cloud file is missing or malformed.
    progress: called with the fraction of submaps done (a long sequence takes tens of seconds).
    """
    kf = odom.keyframes
    if len(kf) == 0:
        raise AglocError("build_submaps: the odometry result has no keyframes")
    if len(odom.keyframe_clouds) != len(kf):
        raise AglocError(f"build_submaps: {len(kf)} keyframes but {len(odom.keyframe_clouds)} keyframe clouds; "
                         "run odometry with keyframe_dir set")
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    dist = kf.distances()
    windows = _cut(dist, params.length_m, params.overlap_m, ends=params.end_submaps)
    digests: dict[Path, bytes] = {}
    clouds: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # the previous window's keyframe clouds (they overlap)
    out: list[Submap] = []
    for sid, idx in enumerate(windows):
        mid = 0.5 * (dist[idx[0]] + dist[idx[-1]])
        anchor = int(idx[np.argmin(np.abs(dist[idx] - mid))])
        T_map_anchor = kf.poses[anchor].copy()
        T_anchor_map = invert_T(T_map_anchor)
        rel = [T_anchor_map @ kf.poses[j] for j in idx]

        h = hashlib.sha256(_CACHE_VERSION)
        h.update(np.float64(params.voxel_size_m).tobytes())
        for j, T in zip(idx, rel, strict=True):
            h.update(np.int64(j).tobytes())
            h.update(np.round(T, 9).astype(np.float64).tobytes())
            h.update(_file_digest(Path(odom.keyframe_clouds[j]), digests))
        digest = h.hexdigest()
        path = cache / f"{digest}.npz"

        track_xy = kf.positions[idx, :2]
        if path.exists():
            pts, ground = load_submap_points(Submap(sid, anchor, [], T_map_anchor, path, 0.0, Polygon()))
            from_cache = True
        else:
            g_parts, n_parts = [], []
            clouds = {int(j): clouds[int(j)] if int(j) in clouds else load_keyframe_cloud(odom.keyframe_clouds[j])
                      for j in idx}
            for j, T in zip(idx, rel, strict=True):
                p, g = clouds[int(j)]
                pa = transform_points(T, p.astype(np.float64))
                g_parts.append(pa[g])
                n_parts.append(pa[~g])
            g_vox = _voxelize(np.concatenate(g_parts), params.voxel_size_m)
            n_vox = _voxelize(np.concatenate(n_parts), params.voxel_size_m)
            pts = np.concatenate([g_vox, n_vox]).astype(np.float32)
            ground = np.concatenate([np.ones(len(g_vox), bool), np.zeros(len(n_vox), bool)])
            save_npz_atomic(path, points_anchor=pts, ground=ground, keyframes=np.asarray(idx, np.int64),
                            anchor=np.int64(anchor), viewpoints_anchor=np.array([T[:3, 3] for T in rel]))
            from_cache = False
        pts_map = transform_points(T_map_anchor, pts.astype(np.float64))
        footprint = _footprint(pts_map[:, :2], track_xy, params.footprint_radius_m)
        out.append(Submap(id=sid, anchor=anchor, keyframes=[int(j) for j in idx], T_map_anchor=T_map_anchor,
                          path=path, length_m=float(dist[idx[-1]] - dist[idx[0]]), footprint=footprint,
                          from_cache=from_cache))
        if progress is not None:
            progress((sid + 1) / len(windows), f"submap {sid + 1}/{len(windows)}")
    log.info("build_submaps: %d submaps (%d from cache)", len(out), sum(s.from_cache for s in out))
    return out
