"""The build of one sequence as stages over files: each stage reads files, writes files, returns a summary.

Stages pass paths, never arrays, so an orchestrator (the Prefect flows in ``flows/``, or
:func:`build_sequence` here without Prefect) can cache, retry and resume each one and run the
per-submap work in parallel or on other machines. Every output is written under the sequence's
work folder with a temporary name and renamed, so a killed build leaves complete files or none.

The work folder's files are named in :mod:`agloc.work` (``WorkLayout``); the stage graph that
reads and writes them is :mod:`agloc.stages`.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from agloc.config import CityConfig, SequenceConfig, as_matrix
from agloc.errors import AglocError, TileError
from agloc.geo import EnuFrame, frame_from_config
from agloc.io.atomic import atomic_path, save_npz_atomic, write_bytes_atomic, write_json_atomic
from agloc.records import LoopRecord, OdometryChunk, RegistrationRecord, SubmapRecord, load_records
from agloc.trajectory import Trajectory
from agloc.work import WorkLayout, WorkRoot

log = logging.getLogger(__name__)

ProgressFn = Callable[[float, str], None]
"""Called with a fraction in [0, 1] and a message while a long stage runs."""


def _noop_progress(_fraction: float, _message: str) -> None:
    return None


# ------------------------------------------------------------------------------------------
# Files


def atomic_save_tum(path: Path, traj: Trajectory) -> None:
    with atomic_path(path) as tmp:
        traj.save_tum(tmp)


# ------------------------------------------------------------------------------------------
# Context


@dataclass(frozen=True)
class SequenceContext:
    """Where one sequence's inputs come from and its intermediate files go.

    The city file is read and validated once per context (the first time a stage asks), so every
    stage of a build sees the same configuration even if the file is edited while it runs; the
    content digest of the file keys the caches (tasks/caching.py hashes the ``city_file`` field).
    """

    city_file: Path
    sequence: str
    work_root: Path

    @cached_property
    def city(self) -> CityConfig:
        from agloc.config import load_city

        return load_city(self.city_file)

    @cached_property
    def city_digest(self) -> str:
        """sha256 of the city file as it was read (cache keys include it)."""
        from agloc.io.digest import sha256_file

        _ = self.city  # read once: the digest and the configuration are of the same moment
        return sha256_file(self.city_file)

    @property
    def seq(self) -> SequenceConfig:
        return self.city.sequence(self.sequence)

    @property
    def work(self) -> Path:
        return self.layout.root

    @property
    def layout(self) -> WorkLayout:
        """Every intermediate file of this sequence (``agloc.work``)."""
        return WorkRoot(self.work_root).sequence(self.city.name, self.sequence)

    @property
    def frame(self) -> EnuFrame:
        return frame_from_config(self.city.enu_origin)

    @property
    def bag(self) -> Path:
        return Path(self.city.resolve(self.seq.bag))

    @property
    def tile_cache(self) -> Path:
        return WorkRoot(self.work_root).tile_cache

    @property
    def generation(self) -> str:
        """Id of this work folder's life: a new one once the folder is deleted (resume caches key on it)."""
        try:
            return self.layout.generation.read_text().strip()
        except (OSError, AglocError):
            return ""

    def ensure_generation(self) -> str:
        """Create the work folder's generation id if it has none; returns it."""
        import uuid

        if not self.generation:
            self.work.mkdir(parents=True, exist_ok=True)
            write_bytes_atomic(self.layout.generation, uuid.uuid4().hex.encode())
        return self.generation


# ------------------------------------------------------------------------------------------
# Stage 1: ingestion of the bag's small streams and the initial trajectory


def stage_ingest(ctx: SequenceContext) -> dict[str, Any]:
    """IMU, GNSS, camera stamps and the initial LiDAR trajectory, from the bag (and SPAN file)."""
    from agloc.ins import gnss_trajectory, ins_trajectory
    from agloc.io import rosbag

    cfg, seq, w = ctx.city, ctx.seq, ctx.layout
    bag = ctx.bag
    if not bag.exists():
        raise AglocError(f"{bag}: bag of sequence {seq.name!r} not found (city file {ctx.city_file})")
    t0 = time.perf_counter()
    imu = rosbag.read_imu(bag, cfg.sensors.imu)
    span = cfg.resolve(seq.span_file) if seq.span_file else None
    gnss = rosbag.read_gnss(bag, cfg.sensors, span_file=span)
    cam_stamps = rosbag.image_stamps(bag, cfg.sensors.camera)
    frame = ctx.frame
    T_imu_lidar = as_matrix(cfg.sensors.T_imu_lidar)
    source = "gnss"
    ins = None
    if cfg.sensors.reference.inspvax_topic:
        try:
            ins = rosbag.read_inspvax(bag, cfg.sensors.reference.inspvax_topic)
            source = "inspvax"
        except AglocError as exc:
            log.warning("reference INS not usable, falling back to GNSS: %s", exc)
    if ins is None and span:
        from agloc.io.span import parse_span_file

        ins = parse_span_file(span)
        source = "span"
    traj_imu = ins_trajectory(ins, frame) if ins is not None else gnss_trajectory(gnss, frame)
    initial = traj_imu.transformed(T_imu_lidar, "lidar")
    save_npz_atomic(w.imu, stamps=imu.stamps, acc=imu.acc, gyro=imu.gyro)
    save_npz_atomic(w.gnss, stamps=gnss.stamps, lat=gnss.lat, lon=gnss.lon, h=gnss.h,
                    cov_enu=gnss.cov_enu, status=gnss.status, n_no_fix=np.array(gnss.n_no_fix))
    save_npz_atomic(w.camera_stamps, stamps=np.asarray(cam_stamps, dtype=np.float64))
    atomic_save_tum(w.initial, initial)
    summary = {
        "bag": str(bag), "imu_samples": len(imu), "gnss_fixes": len(gnss), "gnss_no_fix": gnss.n_no_fix,
        "camera_frames": len(cam_stamps), "initial_source": source,
        "duration_s": float(imu.stamps[-1] - imu.stamps[0]) if len(imu) else 0.0,
        "length_m": float(initial.distances()[-1]) if len(initial) else 0.0,
        "time_s": time.perf_counter() - t0,
    }
    write_json_atomic(w.ingest_summary, summary)
    return summary


def load_imu(ctx: SequenceContext) -> Any:
    from agloc.sensors import ImuData

    d = np.load(ctx.layout.imu)
    return ImuData(d["stamps"], d["acc"], d["gyro"])


def load_gnss(ctx: SequenceContext) -> Any:
    from agloc.sensors import GnssData

    d = np.load(ctx.layout.gnss)
    return GnssData(d["stamps"], d["lat"], d["lon"], d["h"], d["cov_enu"], d["status"], int(d["n_no_fix"]))


def load_initial(ctx: SequenceContext) -> Trajectory:
    return Trajectory.load_tum(ctx.layout.initial, frame="lidar")


# ------------------------------------------------------------------------------------------
# Stage 2: ALS tiles


def _tile_index(ctx: SequenceContext) -> Any:
    from agloc.tiles import city_tile_index

    return city_tile_index(ctx.city)


def stage_select_tiles(ctx: SequenceContext) -> list[dict[str, Any]]:
    """The tiles of the city's index that cover the initial trajectory plus the buffer."""
    from agloc import tiles

    index = _tile_index(ctx)
    pts = tiles.trajectory_to_index_crs(ctx.frame, load_initial(ctx).positions, index.crs)
    chosen = tiles.select_tiles(index, pts, ctx.city.als.buffer_m)
    return [{"id": t.id, "url": t.url, "sha256": t.sha256, "point_count": t.point_count,
             **({"survey_date": t.survey_date} if t.survey_date else {})} for t in chosen]


def _drop_cached_tile(path: Path, cache_dir: Path) -> None:
    """Remove a download-cache copy that is no tile (garbage a server sent with 200 OK, an index
    without sha256 to catch it): the next build downloads it again instead of failing on the same
    cached bytes. A tile outside the cache (a file:// tile read in place) is never touched."""
    try:
        if path.resolve().is_relative_to(Path(cache_dir).resolve()) and path.is_file():
            path.unlink()
            log.warning("removed %s from the tile cache: it failed the tile checks", path)
    except OSError:
        log.debug("could not remove %s from the tile cache", path, exc_info=True)


def stage_als(ctx: SequenceContext, tiles_fetched: list[tuple[str, str]],
              progress: ProgressFn = _noop_progress) -> dict[str, Any]:
    """Read the fetched tiles ((tile id, local path) pairs) into the ENU frame, each checked against
    its index entry (point count, footprint: a wrong CRS is caught here), keep the corridor around
    the trajectory, and extract the registration features. Progress: reading the tiles is the
    first 40 %, the features (one call in a worker process) the rest."""
    from agloc.als_cells import CellStoreWriter
    from agloc.tiles import read_tile

    cfg, w = ctx.city, ctx.layout
    t0 = time.perf_counter()
    index = _tile_index(ctx)
    entries = {t.id: t for t in index.tiles}
    traj = load_initial(ctx)
    corridor = _corridor_filter(traj.positions[:, :2], cfg.als.buffer_m)
    # a tile at a time into the cell store: the corridor is never held whole (agloc.als_cells)
    with CellStoreWriter(w.als_points.parent, cfg.processing.registration.store_cell_m, ALS_POINT_COLUMNS,
                         xy_column="points_enu") as store:
        for k, (tile_id, path) in enumerate(sorted(tiles_fetched)):
            progress(0.4 * k / max(1, len(tiles_fetched)), f"reading tile {k + 1}/{len(tiles_fetched)}")
            if tile_id not in entries:
                raise AglocError(f"{path}: tile {tile_id!r} is no longer in the index {index.source}")
            try:
                cloud = read_tile(entries[tile_id], path, ctx.frame, index.crs,
                                  crs_fallback=cfg.als.tile_crs or cfg.crs)
            except TileError:
                _drop_cached_tile(Path(path), ctx.tile_cache)
                raise
            keep = corridor(cloud.points_enu[:, :2])
            n_keep = int(np.count_nonzero(keep))
            part = {"points_enu": cloud.points_enu[keep], "classification": cloud.classification[keep]}
            for name in ("intensity", "return_number", "number_of_returns"):
                col = getattr(cloud, name)
                # intensity and returns travel to the released patches (the features use points and classes)
                part[name] = col[keep] if col is not None else np.zeros(n_keep, ALS_POINT_COLUMNS[name][0])
            store.add(part)
            del cloud, part
        n_points = store.n_rows
        if n_points == 0:
            raise AglocError(f"no ALS point of the {len(tiles_fetched)} tile(s) lies within {cfg.als.buffer_m} m "
                             f"of the trajectory of {ctx.sequence}")
    job = (str(w.als_points), str(w.als_features), float(cfg.als.point_spacing_m),
           tuple(int(c) for c in cfg.als.ground_classes), cfg.processing.registration.model_dump_json())
    progress(0.4, f"roof, façade and ground features of {n_points} points")
    counts = _features_in_process(job) if (os.cpu_count() or 1) >= 2 else _features_job(*job)
    summary = {"tiles": len(tiles_fetched), "points": int(n_points), **counts, "time_s": time.perf_counter() - t0}
    write_json_atomic(w.als_summary, summary)
    progress(1.0, f"{counts['feature_points']} feature points")
    return summary


ALS_POINT_COLUMNS: dict[str, tuple[str, int]] = {
    "points_enu": ("f8", 3), "classification": ("u1", 0), "intensity": ("u2", 0), "return_number": ("u1", 0),
    "number_of_returns": ("u1", 0)}
"""The corridor's ALS columns in its cell store (dtype, width)."""


def _features_job(als_index: str, features_index: str, spacing_m: float, ground_classes: tuple[int, ...],
                  params_json: str) -> dict[str, int]:
    """ALS features of the corridor's cell store, region by region (``extract_als_features_streaming``:
    memory bounded by one region and its margin), into the features' cell store; the feature counts."""
    from agloc.als_cells import CellStore
    from agloc.als_features import extract_als_features_streaming, feature_store_writer
    from agloc.config import RegistrationParams

    params = RegistrationParams.model_validate_json(params_json)
    als = CellStore(als_index)
    c = als.cell_m
    x0, y0, x1, y1 = als.bounds
    # region cores on multiples of the cell size, so each stored feature cell lies in one region
    bounds = (np.floor(x0 / c) * c, np.floor(y0 / c) * c, (np.floor(x1 / c) + 1) * c, (np.floor(y1 / c) + 1) * c)

    def read_region(b: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray]:
        cols = als.read_box(b, names=("points_enu", "classification"))
        return cols["points_enu"], cols["classification"]

    counts = {"feature_points": 0, "facade_points": 0, "roof_points": 0}
    with feature_store_writer(Path(features_index).parent, c, spacing_m) as out:
        for part in extract_als_features_streaming(read_region, bounds, spacing_m=spacing_m,
                                                   ground_classes=ground_classes, params=params, workers=1):
            out.add(part.columns())
            n = part.counts()
            counts["feature_points"] += len(part)
            counts["facade_points"] += n["facade"]
            counts["roof_points"] += n["roof"]
    return counts


def _features_in_process(job: tuple[str, str, float, tuple[int, ...], str]) -> dict[str, int]:
    """:func:`_features_job` in a spawned process. The build runs the ALS features while the LiDAR
    odometry runs; Open3D and small_gicp hold the GIL for their whole calls, so in threads of one
    process the two stages would mostly take turns (1 km: 60 s for both in one process). Where no
    process can be started (a daemonic worker of some task runners), it runs here."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    try:
        from agloc.runtime import die_with_parent

        pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"), initializer=die_with_parent,
                                   initargs=(os.getpid(),))
        fut = pool.submit(_features_job, *job)
    except (AssertionError, OSError, RuntimeError) as exc:
        log.warning("ALS features in this process (no worker process: %s)", exc)
        return _features_job(*job)
    try:
        return fut.result()
    except BrokenProcessPool as exc:
        from agloc.stopping import StopRequestedError, stop_requested

        if stop_requested():  # terminated by the stop (agloc.stopping.request_stop), not out of memory
            raise StopRequestedError("ALS features: stopped by a signal") from None
        raise AglocError(f"{job[0]}: the ALS feature worker process died ({exc}); "
                         f"rerun, or check memory (it holds the corridor's points)") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _corridor_filter(track_xy: np.ndarray, radius: float) -> Callable[[np.ndarray], np.ndarray]:
    from scipy.spatial import cKDTree

    # Densify the track so the corridor has no gaps between sparse poses.
    seg = np.linalg.norm(np.diff(track_xy, axis=0), axis=1)
    dense = [track_xy[:1]]
    for a, b, d in zip(track_xy[:-1], track_xy[1:], seg, strict=False):
        n = max(1, int(np.ceil(d / 2.0)))
        dense.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    tree = cKDTree(np.concatenate(dense))

    def keep(xy: np.ndarray) -> np.ndarray:
        d, _ = tree.query(xy, distance_upper_bound=radius)
        return np.isfinite(d)

    return keep


# ------------------------------------------------------------------------------------------
# Stage 3: odometry and submaps


def stage_odometry_plan(ctx: SequenceContext) -> list[OdometryChunk]:
    """The odometry's chunks along the initial trajectory (``processing.odometry.chunk_length_m``)."""
    from agloc.chunks import plan_chunks

    p = ctx.city.processing.odometry
    return plan_chunks(load_initial(ctx), p.chunk_length_m, p.chunk_overlap_m)


def stage_odometry_chunk(ctx: SequenceContext, chunk: OdometryChunk,
                         progress: ProgressFn = _noop_progress) -> dict[str, Any]:
    """The LiDAR odometry of one chunk's scans, written to its folder (``WorkLayout.odometry_chunk``);
    returns its summary with the chunk and its files (whose content keys the join's cache)."""
    from agloc.io import rosbag
    from agloc.odometry import run_odometry

    cfg = ctx.city
    c = ctx.layout.odometry_chunk(chunk.index)
    t0 = time.perf_counter()
    imu = load_imu(ctx)
    initial = load_initial(ctx)
    c.summary.unlink(missing_ok=True)  # written last: a chunk without it is unfinished
    if c.clouds.is_dir():  # an earlier run of this chunk (another plan) may have left more keyframes
        for old in c.clouds.glob("*.npz"):
            old.unlink()
    scans = rosbag.iter_scans(ctx.bag, cfg.sensors.lidar, start=chunk.start, end=chunk.end)
    lo = float(initial.stamps[0]) if chunk.start is None else chunk.start
    hi = float(initial.stamps[-1]) if chunk.end is None else chunk.end
    span = max(hi - lo, 1e-6)

    def tracked() -> Iterator[Any]:
        k = -1
        for k, scan in enumerate(scans):
            if k % 50 == 0:
                progress(min(1.0, max(0.0, (scan.stamp - lo) / span)), f"odometry chunk {chunk.index}: scan {k}")
            yield scan
        if k < 0 and (chunk.start is not None or chunk.end is not None):
            raise AglocError(f"{ctx.bag}: odometry chunk {chunk.index} has no LiDAR scan between "
                             f"{lo:.3f} and {hi:.3f} s (a LiDAR gap longer than the chunk?); set "
                             "processing.odometry.chunk_length_m longer, or 0 for one chain")

    res = run_odometry(tracked(), imu=imu, T_imu_lidar=as_matrix(cfg.sensors.T_imu_lidar), initial=initial,
                       params=cfg.processing.odometry, keyframe_dir=c.clouds)
    _save_odometry(res, c.keyframes, c.scans, c.edges, c.clouds_index)
    summary = {"chunk": chunk.to_json(), "keyframes": len(res.keyframes), "edges": len(res.edges),
               "time_s": time.perf_counter() - t0,
               **{k: v for k, v in res.stats.items() if isinstance(v, int | float | str)},
               "files": {"keyframes": str(c.keyframes), "scans": str(c.scans), "edges": str(c.edges),
                         "clouds_index": str(c.clouds_index)}}
    write_json_atomic(c.summary, summary)
    progress(1.0, f"odometry chunk {chunk.index} done")
    return summary


def _save_odometry(res: Any, keyframes: Path, scans: Path, edges: Path, clouds_index: Path) -> None:
    atomic_save_tum(keyframes, res.keyframes)
    if res.scans is not None:
        atomic_save_tum(scans, res.scans)
    save_npz_atomic(edges,
                    ij=np.array([[e.i, e.j] for e in res.edges], dtype=np.int64).reshape(-1, 2),
                    T=np.array([e.T_i_j for e in res.edges]).reshape(-1, 4, 4),
                    information=np.array([e.information for e in res.edges]).reshape(-1, 6, 6))
    write_json_atomic(clouds_index, [str(p) for p in res.keyframe_clouds])


def _load_odometry_files(keyframes: Path, scans: Path, edges: Path, clouds_index: Path) -> Any:
    from agloc.odometry import OdometryResult, RelativePose

    kf = Trajectory.load_tum(keyframes, frame="lidar")
    e = np.load(edges)
    rel = [RelativePose(int(i), int(j), T, info) for (i, j), T, info in zip(e["ij"], e["T"], e["information"],
                                                                            strict=True)]
    clouds = [Path(p) for p in json.loads(clouds_index.read_text())]
    sc = Trajectory.load_tum(scans, frame="lidar") if scans.is_file() else None
    return OdometryResult(keyframes=kf, edges=rel, keyframe_clouds=clouds, stats={}, scans=sc)


def stage_odometry(ctx: SequenceContext, chunks: list[dict[str, Any]] | None = None,
                   progress: ProgressFn = _noop_progress) -> dict[str, Any]:
    """The odometry of the sequence: its chunks' results (``stage_odometry_chunk`` summaries, in order)
    joined into one chain of keyframes (``agloc.chunks.join_chunks``), written as a single run's files.
    ``chunks`` None plans and runs every chunk here, one after the other."""
    from agloc.chunks import join_chunks

    w = ctx.layout
    t0 = time.perf_counter()
    if chunks is None:
        plan = stage_odometry_plan(ctx)
        chunks = []
        for spec in plan:
            def part(fraction: float, message: str, k: int = spec.index) -> None:
                progress((k + fraction) / len(plan), message)

            chunks.append(stage_odometry_chunk(ctx, spec, progress=part))
    t_join = time.perf_counter()
    specs = [OdometryChunk.from_json(s["chunk"]) for s in chunks]
    if [s.index for s in specs] != list(range(len(specs))):
        raise AglocError(f"odometry: chunks {[s.index for s in specs]} are not 0..{len(specs) - 1} in order")
    parts = []
    for spec in specs:
        c = w.odometry_chunk(spec.index)
        parts.append(_load_odometry_files(c.keyframes, c.scans, c.edges, c.clouds_index))
    joined, junctions = join_chunks(parts)
    _save_odometry(joined, w.keyframes, w.odometry_scans, w.edges, w.clouds_index)
    summed = ("scans", "not_converged", "large_corrections", "redeskewed")
    summary: dict[str, Any] = {
        "keyframes": len(joined.keyframes), "edges": len(joined.edges),
        "scans": len(joined.scans) if joined.scans is not None else sum(int(s.get("scans", 0)) for s in chunks),
        "chunks": len(chunks), "time_s": time.perf_counter() - t0,
        # the odometry's critical path with a worker per chunk: the longest chunk, then the join
        "critical_path_s": max(float(s.get("time_s", 0.0)) for s in chunks) + time.perf_counter() - t_join,
        "chunk_time_s": [round(float(s.get("time_s", 0.0)), 3) for s in chunks],
        **{f"chunk_{k}": sum(int(s.get(k, 0)) for s in chunks) for k in summed},
        "junctions": [j.to_json() for j in junctions]}
    if junctions:
        summary["overlap_position_m"] = max(j.overlap_position_m for j in junctions)
        summary["overlap_rotation_deg"] = max(j.overlap_rotation_deg for j in junctions)
    write_json_atomic(w.odometry_summary, summary)
    progress(1.0, "odometry done")
    return summary


def load_odometry(ctx: SequenceContext) -> Any:
    w = ctx.layout
    return _load_odometry_files(w.keyframes, w.odometry_scans, w.edges, w.clouds_index)


def stage_submaps(ctx: SequenceContext, progress: ProgressFn = _noop_progress) -> list[SubmapRecord]:
    """Cut the odometry into submaps; returns one small record per submap (paths, not points)."""
    from agloc.submaps import build_submaps

    w = ctx.layout
    subs = build_submaps(load_odometry(ctx), ctx.city.processing.submaps, w.submaps, progress=progress)
    records = [SubmapRecord(s.id, s.anchor, [int(k) for k in s.keyframes], np.asarray(s.T_map_anchor, np.float64),
                            str(s.path), float(s.length_m), s.footprint.wkt) for s in subs]
    write_json_atomic(w.submap_index, [r.to_json() for r in records])
    return records


def load_submaps(ctx: SequenceContext) -> list[SubmapRecord]:
    """The submap records of a finished submap stage (``submaps/index.json``)."""
    return [SubmapRecord.from_json(d) for d in json.loads(ctx.layout.submap_index.read_text())]


# ------------------------------------------------------------------------------------------
# Stage 4: per-submap registration, loops


_TARGET_CACHE: OrderedDict[tuple[str, bytes], Any] = OrderedDict()
_WINDOWS: dict[str, dict[int, np.ndarray]] = {}
_TARGET_LOCK = threading.Lock()
_TARGETS_KEPT = 3
"""Prepared windows a process keeps: registration threads on neighbouring windows share them, and two
sequences built at once in one process each keep theirs."""


def _store_stamp(path: Path) -> str:
    return f"{path}:{os.path.getmtime(path)}"


def target_windows(ctx: SequenceContext) -> dict[int, np.ndarray]:
    """Submap id -> the feature cells (sorted keys) of the ALS target it registers against.

    A submap needs the cells its points cover (at its prior pose) and ``target_margin_m`` around
    them; consecutive submaps share a window while the union holds at most ``target_max_points``
    features (``agloc.als_cells.plan_windows``). Deterministic, so every worker of a build computes
    the same windows and reuses a prepared one for the neighbouring submaps it gets. Cached per
    process for the submaps and features files of the moment.
    """
    from agloc.als_cells import CellStore, plan_windows, points_cells

    p = ctx.city.processing.registration
    stamp = f"{_store_stamp(ctx.layout.als_features)}|{_store_stamp(ctx.layout.submap_index)}"
    with _TARGET_LOCK:
        if stamp in _WINDOWS:
            return _WINDOWS[stamp]
    store = CellStore(ctx.layout.als_features)
    needs = []
    subs = load_submaps(ctx)
    for sub in subs:
        with np.load(sub.path) as d:
            pts = d["points_anchor"].astype(np.float64)
        pts_map = pts @ sub.T_map_anchor[:3, :3].T + sub.T_map_anchor[:3, 3]
        needs.append(points_cells(pts_map[:, :2], store.cell_m, p.target_margin_m))
    windows = plan_windows(needs, store.cell_counts(), p.target_max_points)
    out = {sub.id: w for sub, w in zip(subs, windows, strict=True)}
    with _TARGET_LOCK:
        _WINDOWS.clear()
        _WINDOWS[stamp] = out
    return out


def _target(ctx: SequenceContext, window: np.ndarray) -> Any:
    """The ALS target of one window of feature cells, prepared once per process and shared by its
    threads (the last ``_TARGETS_KEPT`` windows are kept).

    The lock matters: a thread pool starts its registrations at once, and each preparing its own
    copy of a target exhausted the machine's memory when the target was the whole corridor.
    """
    from agloc.als_cells import CellStore
    from agloc.als_features import features_of_cells
    from agloc.registration import prepare_target

    key = (_store_stamp(ctx.layout.als_features), np.asarray(window, dtype=np.int64).tobytes())
    with _TARGET_LOCK:
        if key in _TARGET_CACHE:
            _TARGET_CACHE.move_to_end(key)
            return _TARGET_CACHE[key]
        target = prepare_target(features_of_cells(CellStore(ctx.layout.als_features), window),
                                ctx.city.processing.registration)
        _TARGET_CACHE[key] = target
        while len(_TARGET_CACHE) > _TARGETS_KEPT:
            _TARGET_CACHE.popitem(last=False)
        return target


def clear_targets() -> None:
    """Drop this process's prepared targets and windows (a sequence's registrations are done)."""
    with _TARGET_LOCK:
        _TARGET_CACHE.clear()
        _WINDOWS.clear()


def register_one_submap(ctx: SequenceContext, submap: SubmapRecord) -> RegistrationRecord:
    """Register one submap to the ALS window around it; the result (accepted or not, with reason) is
    written as JSON."""
    from agloc.errors import RegistrationError
    from agloc.registration import register_submap, rejected

    windows = target_windows(ctx)
    if submap.id not in windows:
        raise AglocError(f"{ctx.layout.submap_index}: submap {submap.id} is not among the sequence's submaps; "
                         "run the submap stage again")
    d = np.load(submap.path)
    ground = d["ground"] if "ground" in d.files else None
    try:
        target = _target(ctx, windows[submap.id])
    except RegistrationError as exc:  # a submap beyond the ALS coverage is rejected, not the build
        res = rejected(submap.T_map_anchor, f"no ALS target around the submap: {exc}")
    else:
        res = register_submap(d["points_anchor"].astype(np.float64), submap.T_map_anchor, target,
                              ctx.city.processing.registration, ground_mask=ground)
    rec = RegistrationRecord.from_json({"submap": submap.id, "anchor": submap.anchor, **res.to_dict()})
    write_json_atomic(ctx.layout.registration_record(submap.id), rec.to_json())
    return rec


def stage_loop_candidates(ctx: SequenceContext, submaps: list[SubmapRecord]) -> list[tuple[int, int]]:
    from shapely import wkt

    from agloc.loops import find_candidates

    odom = Trajectory.load_tum(ctx.layout.keyframes, frame="lidar")
    footprints = [wkt.loads(s.footprint_wkt) for s in submaps]
    stamps = [float(odom.stamps[s.anchor]) for s in submaps]
    pairs = find_candidates(footprints, stamps, ctx.city.processing.loops)
    return [(int(i), int(j)) for i, j in pairs]


def register_one_loop(ctx: SequenceContext, sub_i: SubmapRecord, sub_j: SubmapRecord) -> LoopRecord:
    """Register submap j to submap i from their odometry prior; the record is written as JSON."""
    from agloc.loops import register_loop
    from agloc.trajectory import invert_T

    pi = np.load(sub_i.path)["points_anchor"].astype(np.float64)
    pj = np.load(sub_j.path)["points_anchor"].astype(np.float64)
    T_i_j0 = invert_T(sub_i.T_map_anchor) @ sub_j.T_map_anchor
    res = register_loop(pi, pj, T_i_j0, ctx.city.processing.loops)
    rec = LoopRecord(sub_i.id, sub_j.id, sub_i.anchor, sub_j.anchor, np.asarray(res.T_i_j, np.float64),
                     np.asarray(res.information, np.float64), float(res.fitness), float(res.rmse),
                     bool(res.accepted), str(res.reason))
    write_json_atomic(ctx.layout.loop_record(sub_i.id, sub_j.id), rec.to_json())
    return rec


def check_loops(ctx: SequenceContext, submaps: list[SubmapRecord], loops: list[LoopRecord]) -> list[LoopRecord]:
    """The loop records after the consistency check within each revisit
    (:func:`agloc.loops.reject_inconsistent_records`); a verdict it changes is written back to the
    loop's file, which the graph and the ablation read."""
    from agloc.loops import reject_inconsistent_records

    checked = reject_inconsistent_records(loops, {s.id: s.T_map_anchor for s in submaps}, ctx.city.processing.loops)
    for before, after in zip(loops, checked, strict=True):
        if before.accepted != after.accepted:
            log.warning("loop %d-%d rejected: %s", after.i, after.j, after.reason)
            write_json_atomic(ctx.layout.loop_record(after.i, after.j), after.to_json())
    return checked


# ------------------------------------------------------------------------------------------
# Stage 5: graph


def graph_inputs(ctx: SequenceContext, registrations: list[RegistrationRecord], loops: list[LoopRecord]) -> Any:
    """The factor graph's inputs from the work files: odometry, accepted aerial and loop results, IMU, GNSS."""
    from agloc.graph import AerialPrior, GraphInputs, gnss_to_enu
    from agloc.odometry import RelativePose

    cfg = ctx.city
    odom = load_odometry(ctx)
    kf = odom.keyframes
    aerial = [AerialPrior(r.anchor, r.T_map_anchor, r.information) for r in registrations if r.accepted]
    loop_edges = [RelativePose(lp.anchor_i, lp.anchor_j, lp.T_i_j, lp.information) for lp in loops if lp.accepted]
    return GraphInputs(
        stamps=kf.stamps, T_map_lidar_init=kf.poses, odometry=odom.edges, loops=loop_edges, aerial=aerial,
        gnss=gnss_to_enu(load_gnss(ctx), ctx.frame, default_sigma_m=cfg.sensors.gnss.default_sigma_m),
        imu=load_imu(ctx), imu_params=cfg.sensors.imu, T_imu_lidar=as_matrix(cfg.sensors.T_imu_lidar),
        lever_arm_imu=np.asarray(cfg.sensors.gnss_lever_arm_m),
    )


def load_registrations(ctx: SequenceContext) -> list[RegistrationRecord]:
    """The registration records of a finished registration stage, in submap order."""
    return load_records(ctx.layout.registration, RegistrationRecord)


def load_loops(ctx: SequenceContext) -> list[LoopRecord]:
    """The loop records of a finished loop stage, in pair order."""
    return load_records(ctx.layout.loops, LoopRecord)


def stage_graph(ctx: SequenceContext, registrations: list[RegistrationRecord],
                loops: list[LoopRecord]) -> dict[str, Any]:
    from agloc.graph import optimize

    cfg, w = ctx.city, ctx.layout
    inputs = graph_inputs(ctx, registrations, loops)
    aerial, loop_edges = inputs.aerial, inputs.loops
    res = optimize(inputs, cfg.processing.graph)
    atomic_save_tum(w.lidar, res.trajectory)
    at_cam = image_poses(ctx, res, inputs)
    if at_cam is not None:
        atomic_save_tum(w.lidar_at_camera, at_cam)
    save_npz_atomic(w.sigmas, position_m=res.sigma_position_m, rotation_deg=res.sigma_rotation_deg)
    quality = write_quality(ctx, res, registrations)
    summary = {"keyframes": len(res.trajectory), "aerial_factors": len(aerial), "loop_factors": len(loop_edges),
               "flagged_images": quality["flagged_images"], "spans": quality["span_counts"],
               "rejected_submaps": sum(1 for r in registrations if not r.accepted),
               "iterations": int(res.iterations), "initial_error": float(res.initial_error),
               "final_error": float(res.final_error), "time_s": float(res.time_s),
               "factor_counts": dict(res.factor_counts)}
    write_json_atomic(w.graph_summary, summary)
    return summary


def write_quality(ctx: SequenceContext, res: Any, registrations: list[RegistrationRecord]) -> dict[str, Any]:
    """The sequence's gap and degraded spans and every camera frame's sigmas and flag
    (``agloc.quality``), written to ``graph/quality.json``; returns the counts for the summary."""
    from agloc.quality import image_quality, sequence_spans
    from agloc.sensors import STATUS_NO_FIX

    cfg, w = ctx.city, ctx.layout
    imu = np.load(w.imu)["stamps"]
    gnss = np.load(w.gnss)
    odom = load_odometry(ctx)
    scans = odom.scans.stamps if odom.scans is not None else odom.keyframes.stamps
    kf = odom.keyframes.stamps
    submaps = {s.id: s for s in load_submaps(ctx)}
    rejected = [(float(kf[min(submaps[r.submap].keyframes)]), float(kf[max(submaps[r.submap].keyframes)]))
                for r in registrations if not r.accepted and r.submap in submaps]
    t0, t1 = float(scans[0]), float(scans[-1])
    spans = sequence_spans(imu_stamps=imu, imu_limit_s=cfg.sensors.imu.gap_limit_s(), scan_stamps=scans,
                           lidar_limit_s=cfg.sensors.lidar.gap_limit_s(), gnss_stamps=gnss["stamps"],
                           gnss_usable=gnss["status"] != STATUS_NO_FIX, gnss_limit_s=cfg.sensors.gnss.gap_limit_s(),
                           rejected_submap_spans=rejected, t_start=t0, t_end=t1)
    at_cam = Trajectory.load_tum(w.lidar_at_camera, frame="lidar") if w.lidar_at_camera.is_file() else None
    stamps = at_cam.stamps if at_cam is not None else np.zeros(0)
    g = cfg.processing.graph
    q = image_quality(stamps + cfg.sensors.camera.time_offset_s, stamps, res.trajectory.stamps,
                      res.sigma_position_m, res.sigma_rotation_deg, scans, spans,
                      lidar_limit_s=cfg.sensors.lidar.gap_limit_s(), bar_position_m=g.quality_position_m,
                      bar_rotation_deg=g.quality_rotation_deg)
    doc = {"spans": spans.to_json(), "bar": {"position_m": g.quality_position_m, "rotation_deg": g.quality_rotation_deg},
           "images": {"stamps": q.stamps.tolist(), "sigma_position_m": q.sigma_position_m.tolist(),
                      "sigma_rotation_deg": q.sigma_rotation_deg.tolist(), "flagged": q.flagged.tolist(),
                      "spans": q.spans}}
    write_json_atomic(w.quality, doc)
    return {"flagged_images": int(q.flagged.sum()), "span_counts": {k: len(v) for k, v in spans.spans.items()}}


def image_poses(ctx: SequenceContext, res: Any, inputs: Any, method: str | None = None) -> Trajectory | None:
    """``T_map_lidar`` at every camera frame's capture time (header stamp + ``camera.time_offset_s``),
    keyed by the frame's header stamp, or None when no frame lies within the optimised scans.

    Every scan gets an optimised pose (keyframe pose + the odometry's scan-to-keyframe motion,
    ``graph/scans.tum``) and each image is interpolated between the two scans around it
    (``processing.graph.image_poses``; ``method`` overrides it, for measurements).
    """
    from agloc.graph import image_poses_at, imu_poses_at, scan_poses

    cfg = ctx.city
    method = method or cfg.processing.graph.image_poses
    cam = np.load(ctx.layout.camera_stamps)["stamps"]
    capture = cam + cfg.sensors.camera.time_offset_s
    odom = load_odometry(ctx)
    if method == "keyframes_imu" or odom.scans is None:
        span = res.trajectory
        keep = (capture >= span.stamps[0]) & (capture <= span.stamps[-1])
        if not keep.any():
            return None
        poses = imu_poses_at(res, inputs, capture[keep])
    else:
        scans = scan_poses(res.trajectory, odom.keyframes, odom.scans)
        atomic_save_tum(ctx.layout.graph_scans, scans)
        keep = (capture >= scans.stamps[0]) & (capture <= scans.stamps[-1])
        if not keep.any():
            return None
        poses = image_poses_at(scans, capture[keep], result=res, inputs=inputs, method=method)
    return Trajectory(cam[keep], poses.poses, "lidar")


# ------------------------------------------------------------------------------------------
# Stage 6: packaging


def _counted(items: Iterator[Any], total: int, progress: ProgressFn, what: str) -> Iterator[Any]:
    """``items`` passed through, reporting each one's arrival as a fraction of ``total``."""
    for k, item in enumerate(items):
        progress(k / max(1, total), f"{what} {k + 1}/{total}")
        yield item


def stage_package(ctx: SequenceContext, release_dir: Path, progress: ProgressFn = _noop_progress) -> dict[str, Any]:
    """Images every 0.5 m with their LiDAR poses, ALS patches, projections: the released sequence tree.
    Progress follows the images as the packager consumes them."""
    from agloc.io import rosbag
    from agloc.package import package_sequence, select_image_stamps

    cfg = ctx.city
    lidar = Trajectory.load_tum(ctx.layout.lidar, frame="lidar")
    sig = np.load(ctx.layout.sigmas)
    at_cam_file = ctx.layout.lidar_at_camera
    if not at_cam_file.is_file():
        raise AglocError(f"{at_cam_file}: no camera frame lies within the optimised trajectory of {ctx.sequence}")
    at_cam = Trajectory.load_tum(at_cam_file, frame="lidar")
    idx = select_image_stamps(at_cam, cfg.processing.packaging.image_spacing_m)
    stamps = at_cam.stamps[idx]
    poses = Trajectory(stamps, at_cam.poses[idx], "lidar")
    sigmas = np.column_stack([np.interp(stamps, lidar.stamps, sig["position_m"]),
                              np.interp(stamps, lidar.stamps, sig["rotation_deg"])])
    quality = spans = None
    if ctx.layout.quality.is_file():  # the per-image sigmas, grown where the image lies in a LiDAR gap
        qdoc = json.loads(ctx.layout.quality.read_text())
        iq = qdoc["images"]
        j = np.searchsorted(np.asarray(iq["stamps"]), stamps)
        sigmas = np.column_stack([np.asarray(iq["sigma_position_m"])[j], np.asarray(iq["sigma_rotation_deg"])[j]])
        quality = (np.asarray(iq["flagged"], dtype=bool)[j], [iq["spans"][k] for k in j])
        spans = {"spans": qdoc["spans"], "accuracy_bar": qdoc["bar"]}
    gnss_prior = _gnss_prior(ctx, stamps)
    from agloc.als_cells import CellStore

    store = CellStore(ctx.layout.als_points)
    images = _counted(rosbag.iter_images(ctx.bag, cfg.sensors.camera, stamps=list(stamps)), len(stamps), progress,
                      "image")
    summary = package_sequence(release_dir, city=cfg, sequence=ctx.sequence, lidar_poses=poses, sigmas=sigmas,
                               images=images, als_points_enu=None, als_classification=None,
                               gnss_prior_enu=gnss_prior, quality=quality, spans=spans,
                               als_reader=store.read_box)  # a region of the corridor at a time
    progress(1.0, f"{len(stamps)} images packaged")
    return summary if isinstance(summary, dict) else summary.to_dict()


def _gnss_prior(ctx: SequenceContext, stamps: np.ndarray) -> np.ndarray | None:
    gnss = load_gnss(ctx)
    if len(gnss) < 2:
        return None
    p = ctx.frame.geodetic_to_enu(gnss.lat, gnss.lon, gnss.h)
    j = np.clip(np.searchsorted(gnss.stamps, stamps), 0, len(gnss) - 1)
    return p[j]


def stage_ablation(ctx: SequenceContext, truth_dir: Path | None = None) -> list[dict[str, Any]]:
    """The paper's factor ablation on a built sequence: GNSS+IMU only, +odometry, +aerial, +loops.

    Uses the work files of a finished build (registration/ and loops/ records); with a truth folder
    each row carries the keyframe pose errors against it.
    """
    from agloc.evaluation import load_checkpoints
    from agloc.graph import ablation

    inputs = graph_inputs(ctx, load_registrations(ctx), load_loops(ctx))
    reference = checkpoints = None
    if truth_dir is not None:
        tum = Path(truth_dir) / ctx.sequence / "T_map_lidar.tum"
        if not tum.is_file():
            raise AglocError(f"{tum}: reference trajectory missing (expected TRUTH/<sequence>/T_map_lidar.tum)")
        ref = Trajectory.load_tum(tum)
        inside = (inputs.stamps >= ref.stamps[0]) & (inputs.stamps <= ref.stamps[-1])
        if not np.all(inside):
            raise AglocError(f"{tum}: the reference does not span the sequence's keyframes")
        reference = ref.interpolate(inputs.stamps)
        cp = Path(truth_dir) / "checkpoints.csv"
        checkpoints = load_checkpoints(cp)[2] if cp.is_file() else None
    rows = ablation(inputs, ctx.city.processing.graph, reference=reference, checkpoints=checkpoints)
    out = [{k: v for k, v in r.items() if k != "result"} for r in rows]
    write_json_atomic(ctx.layout.ablation, out)
    return out


# ------------------------------------------------------------------------------------------
# Evaluation


def stage_evaluate(ctx: SequenceContext, sequence_dir: Path, truth_dir: Path) -> dict[str, Any]:
    """Accuracy of a released sequence against a reference (the synthetic truth, or a survey's), with
    plots beside ``evaluation/accuracy.json`` in the work folder."""
    from agloc.evaluation import evaluate_release_sequence

    w = ctx.layout
    before = Trajectory.load_tum(w.initial)
    return evaluate_release_sequence(Path(sequence_dir), Path(truth_dir), json_out=w.accuracy,
                                     plots_dir=w.evaluation, before=before)


# ------------------------------------------------------------------------------------------
# Without an orchestrator


def run_sequence(ctx: SequenceContext, release_dir: Path, progress: ProgressFn | None = None,
                 truth_dir: Path | None = None, workers: int = 2) -> dict[str, Any]:
    """Every stage of one sequence in this process, without Prefect: the stage graph of
    :mod:`agloc.stages` on its :class:`~agloc.stages.LocalRunner` (the flows run the same graph with
    caching, retries and artifacts). For scripts, notebooks and tests.

    progress: called with (fraction of the stages done, stage name) as stages start.
    Returns per-stage summaries and records (``registration``, ``loops``) and ``timings``.
    """
    from agloc import progress as events
    from agloc.stages import LocalRunner, run_sequence_stages

    names = ("ingest", "tiles", "odometry", "submaps", "registration", "loops", "graph", "package", "evaluate")
    unsubscribe = None
    if progress is not None:
        report = progress

        def on_event(_scope: str, stage: str, fraction: float, _message: str) -> None:
            if fraction == 0.0 and stage in names:
                report(names.index(stage) / len(names), stage)

        unsubscribe = events.subscribe(on_event)
    try:
        with LocalRunner(workers) as runner:
            b = run_sequence_stages(ctx, Path(release_dir), runner, str(truth_dir) if truth_dir else None)
    finally:
        if unsubscribe is not None:
            unsubscribe()
    if progress is not None:
        progress(1.0, "done")
    return {"timings": b.timings, "ingest": b.ingest, "tiles": list(zip([t["id"] for t in b.tiles], b.tile_paths,
                                                                          strict=True)),
            "als_features": b.als, "odometry": b.odometry, "submaps": b.submaps, "registration": b.registrations,
            "loops": b.loops, "graph": b.graph, "package": b.package, "accuracy": b.accuracy}
