"""The steps of a sequence build: one function for each stage declared in ``agloc.build.stages``.

Each reads files of the sequence's work folder (``ctx.layout``, :mod:`agloc.build.work`), writes files
there, and returns a small summary or record (:mod:`agloc.build.summaries`, :mod:`agloc.build.records`): paths,
never arrays, so an orchestrator (the Prefect flows in ``flows/``, or :func:`agloc.build.pipeline.run_sequence`
without Prefect) can cache, retry and resume each one and run the per-submap work in parallel or on
other machines. Every output is written with a temporary name and renamed, so a killed build leaves
complete files or none (the formats: :mod:`agloc.io.work_files`).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from agloc.build.context import SequenceContext
from agloc.build.progress import ProgressFn
from agloc.build.records import LoopRecord, OdometryChunk, RegistrationRecord, SubmapRecord
from agloc.build.summaries import (
    AlsSummary,
    ChunkFiles,
    GraphSummary,
    IngestSummary,
    OdometryChunkSummary,
    OdometrySummary,
)
from agloc.config import as_matrix
from agloc.errors import AglocError, TileError
from agloc.frontend.odometry import OdometryResult
from agloc.io import work_files as wf
from agloc.io.atomic import write_json_atomic
from agloc.trajectory import Trajectory
from agloc.types import JsonObject

if TYPE_CHECKING:
    from agloc.als.download import FetchLimits
    from agloc.als.tiles import TileEntry, TileIndex
    from agloc.config import CityConfig
    from agloc.graph.factor_graph import GraphInputs, GraphResult
    from agloc.release.package import SequenceSummary
    from agloc.sensors.data import ImuData, LidarScan
    from agloc.sensors.gyro_denoise import DenoisedGyro

log = logging.getLogger(__name__)

T = TypeVar("T")


def _noop_progress(_fraction: float, _message: str) -> None:
    return None


# ------------------------------------------------------------------------------------------
# Stage 1: ingestion of the bag's small streams and the initial trajectory


def stage_ingest(ctx: SequenceContext) -> IngestSummary:
    """IMU, GNSS, camera stamps and the initial LiDAR trajectory, from the bag (and SPAN file)."""
    from agloc.frontend.ins import gnss_trajectory, ins_trajectory
    from agloc.io import rosbag

    cfg, seq, w = ctx.city, ctx.seq, ctx.layout
    bag = ctx.bag
    if not bag.exists():
        raise AglocError(f"{bag}: bag of sequence {seq.name!r} not found (city file {ctx.city_file})")
    t0 = time.perf_counter()
    span = cfg.resolve(seq.span_file) if seq.span_file else None
    source = "gnss"
    ins = None
    with rosbag.open_bag(bag) as opened:  # one index read for the four topics
        imu = rosbag.read_imu(opened, cfg.sensors.imu)
        gnss = rosbag.read_gnss(opened, cfg.sensors, span_file=span)
        cam_stamps = rosbag.image_stamps(opened, cfg.sensors.camera)
        if cfg.sensors.reference.inspvax_topic:
            try:
                ins = rosbag.read_inspvax(opened, cfg.sensors.reference.inspvax_topic)
                source = "inspvax"
            except AglocError as exc:
                log.warning("reference INS not usable, falling back to GNSS: %s", exc)
    frame = ctx.frame
    T_imu_lidar = as_matrix(cfg.sensors.T_imu_lidar)
    if ins is None and span:
        from agloc.io.span import parse_span_file

        ins = parse_span_file(span)
        source = "span"
    traj_imu = ins_trajectory(ins, frame) if ins is not None else gnss_trajectory(gnss, frame)
    initial = traj_imu.transformed(T_imu_lidar, "lidar")
    wf.write_imu(w.imu, imu)
    wf.write_gnss(w.gnss, gnss)
    wf.write_camera_stamps(w.camera_stamps, cam_stamps)
    wf.write_tum(w.initial, initial)
    summary = IngestSummary(
        bag=str(bag), imu_samples=len(imu), gnss_fixes=len(gnss), gnss_no_fix=gnss.n_no_fix,
        camera_frames=len(cam_stamps), initial_source=source,
        duration_s=float(imu.stamps[-1] - imu.stamps[0]) if len(imu) else 0.0,
        length_m=float(initial.distances()[-1]) if len(initial) else 0.0,
        time_s=time.perf_counter() - t0)
    write_json_atomic(w.ingest_summary, summary.to_json())
    return summary


def _denoised(imu: ImuData, cfg: CityConfig) -> tuple[ImuData, DenoisedGyro]:
    """The IMU with its gyro's white noise taken out where the motion is weaker (agloc.sensors.gyro_denoise)."""
    from agloc.sensors.gyro_denoise import denoised_imu

    return denoised_imu(imu, cfg.sensors.imu.gyro_noise_density, max_gap_s=cfg.sensors.imu.gap_limit_s())


def image_inputs(ctx: SequenceContext, inputs: GraphInputs) -> GraphInputs:
    """The graph's inputs as the image poses between scans use them: with the denoised gyro and its error
    spectrum where ``processing.graph.image_gyro_denoise`` says so (the graph itself keeps the raw rates)."""
    if not ctx.city.processing.graph.image_gyro_denoise or inputs.imu is None or len(inputs.imu) < 2:
        return inputs
    imu, d = _denoised(inputs.imu, ctx.city)
    return replace(inputs, imu=imu, gyro_error_psd=(d.freqs_hz, d.error_psd), deskew_sweep_s=_deskew_sweep_s(ctx))


def _deskew_sweep_s(ctx: SequenceContext) -> float | None:
    """The sweeps' duration (the odometry's median scan spacing), s, where the odometry deskewed them with the
    rates the image poses use (the denoised gyro, no fit): their deskewing errors are then shared with the gyro
    bridge between scans (``agloc.graph.factor_graph.GraphInputs.deskew_sweep_s``); None otherwise."""
    odo = ctx.city.processing.odometry
    if not (odo.deskew and odo.gyro_denoise and odo.gyro_fit_window_s == 0) or not ctx.layout.odometry_scans.is_file():
        return None
    stamps = wf.read_lidar_tum(ctx.layout.odometry_scans).stamps
    return float(np.median(np.diff(stamps))) if len(stamps) >= 2 else None


def _initial(ctx: SequenceContext) -> Trajectory:
    return wf.read_lidar_tum(ctx.layout.initial)


# ------------------------------------------------------------------------------------------
# Stage 2: ALS tiles


def _tile_index(ctx: SequenceContext) -> TileIndex:
    from agloc.als.tiles import city_tile_index

    return city_tile_index(ctx.city)


def stage_select_tiles(ctx: SequenceContext) -> list[TileEntry]:
    """The tiles of the city's index that cover the initial trajectory plus the buffer (with
    ``als.feature_area: regions``, the whole regions it meets: ``agloc.als.regions``)."""
    from agloc.als import tiles

    return tiles.select_track_tiles(_tile_index(ctx), ctx.frame, ctx.city, [_initial(ctx).positions])


def fetch_tile(url: str, sha256: str | None, cache_dir: str, limits: FetchLimits) -> str:
    """One tile of the index downloaded into ``cache_dir`` (or found there) and verified; its local path.
    ``limits``: ``agloc.als.download.city_fetch_limits(city)``."""
    from agloc.als.download import fetch

    return str(fetch(url, cache_dir, sha256=sha256, limits=limits))


def stage_als(ctx: SequenceContext, tiles_fetched: list[tuple[str, str]],
              progress: ProgressFn = _noop_progress) -> AlsSummary:
    """Read the fetched tiles ((tile id, local path) pairs) into the ENU frame, each checked against
    its index entry (point count, footprint: a wrong CRS is caught here), keep the corridor around
    the trajectory (or the whole grid regions it meets, ``als.feature_area``), and extract the
    registration features. Progress: reading the tiles is the
    first 40 %, the features (one call in a worker process) the rest."""
    from agloc.als import corridor, regions
    from agloc.als.cells import CellStoreWriter
    from agloc.als.tiles import read_tile
    from agloc.build.work import WorkRoot

    cfg, w = ctx.city, ctx.layout
    t0 = time.perf_counter()
    index = _tile_index(ctx)
    entries = {t.id: t for t in index.tiles}
    traj = _initial(ctx)
    reg = cfg.processing.registration
    cores: tuple[regions.Bounds, ...] | None = None
    if cfg.als.feature_area == "regions":  # whole regions of the city's grid: the same windows for every drive
        met = regions.corridor_regions([traj.positions[:, :2]], cfg.als.buffer_m, reg.region_size_m)
        near = regions.windows_filter(met, reg.region_size_m, reg.region_margin_m)
        cores = tuple(regions.region_cores(met, reg.region_size_m))
        where = f"in the {len(met)} ALS region(s) within {cfg.als.buffer_m} m"
    else:
        near = corridor.corridor_filter(traj.positions[:, :2], cfg.als.buffer_m)
        where = f"within {cfg.als.buffer_m} m"
    # a tile at a time into the cell store: the corridor is never held whole (agloc.als.cells)
    with CellStoreWriter(w.als_points.parent, reg.store_cell_m, corridor.ALS_POINT_COLUMNS,
                         xy_column="points_enu") as store:
        for k, (tile_id, path) in enumerate(sorted(tiles_fetched)):
            progress(0.4 * k / max(1, len(tiles_fetched)), f"reading tile {k + 1}/{len(tiles_fetched)}")
            if tile_id not in entries:
                raise AglocError(f"{path}: tile {tile_id!r} is no longer in the index {index.source}")
            try:
                cloud = read_tile(entries[tile_id], path, ctx.frame, index.crs,
                                  crs_fallback=cfg.als.tile_crs or cfg.crs)
            except TileError:
                corridor.drop_cached_tile(Path(path), ctx.tile_cache)
                raise
            keep = near(cloud.points_enu[:, :2])
            n_keep = int(np.count_nonzero(keep))
            part = {"points_enu": cloud.points_enu[keep], "classification": cloud.classification[keep]}
            for name in ("intensity", "return_number", "number_of_returns"):
                col = getattr(cloud, name)
                # intensity and returns travel to the released patches (the features use points and classes)
                part[name] = col[keep] if col is not None else np.zeros(n_keep, corridor.ALS_POINT_COLUMNS[name][0])
            store.add(part)
            del cloud, part
        n_points = store.n_rows
        if n_points == 0:
            raise AglocError(f"no ALS point of the {len(tiles_fetched)} tile(s) lies {where} "
                             f"of the trajectory of {ctx.sequence}")
    # regions cached by content under the work root, shared by every sequence and release (agloc.als.region_cache)
    job: corridor.FeaturesJob = (
        str(w.als_points), str(w.als_features), float(cfg.als.point_spacing_m),
        tuple(int(c) for c in cfg.als.ground_classes), tuple(int(c) for c in cfg.als.building_classes),
        reg.model_dump_json(), str(WorkRoot(ctx.work_root).als_region_cache), cores)
    progress(0.4, f"roof, façade and ground features of {n_points} points")
    counts = corridor.features_in_process(job) if (os.cpu_count() or 1) >= 2 else corridor.features_job(*job)
    log.info("ALS features of %s: %d regions from the cache, %d computed", ctx.sequence, counts["cached_regions"],
             counts["computed_regions"])
    summary = AlsSummary(tiles=len(tiles_fetched), points=int(n_points), feature_points=counts["feature_points"],
                         facade_points=counts["facade_points"], roof_points=counts["roof_points"],
                         time_s=time.perf_counter() - t0, cached_regions=counts["cached_regions"],
                         computed_regions=counts["computed_regions"])
    write_json_atomic(w.als_summary, summary.to_json())
    progress(1.0, f"{counts['feature_points']} feature points")
    return summary


# ------------------------------------------------------------------------------------------
# Stage 3: odometry and submaps


def stage_odometry_plan(ctx: SequenceContext) -> list[OdometryChunk]:
    """The odometry's chunks along the initial trajectory (``processing.odometry.chunk_length_m``)."""
    from agloc.frontend.chunks import plan_chunks

    p = ctx.city.processing.odometry
    return plan_chunks(_initial(ctx), p.chunk_length_m, p.chunk_overlap_m)


def stage_odometry_chunk(ctx: SequenceContext, chunk: OdometryChunk,
                         progress: ProgressFn = _noop_progress) -> OdometryChunkSummary:
    """The LiDAR odometry of one chunk's scans, written to its folder (``WorkLayout.odometry_chunk``);
    returns its summary with the chunk and its files (whose content keys the join's cache).

    Called from a thread other than the main one (a thread task runner's, ``LocalRunner``'s pool:
    other chunks in threads beside it), the chunk runs in a child process of its own
    (:func:`agloc.build.child.run_in_child`): small_gicp holds the GIL for its whole calls, so chunks in
    threads of one process took turns in their registrations. The child writes its keyframe clouds
    itself, one thread fewer registering (as many as beside a keyframe worker: the same files), so
    no chunk starts a keyframe worker process of its own."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        from agloc.build.child import run_in_child

        return run_in_child(odometry_chunk_here, ctx, chunk, inline_keyframes=True, progress=progress,
                            what=f"odometry chunk {chunk.index}")
    return odometry_chunk_here(ctx, chunk, progress=progress)


def odometry_chunk_here(ctx: SequenceContext, chunk: OdometryChunk, inline_keyframes: bool = False,
                        progress: ProgressFn = _noop_progress) -> OdometryChunkSummary:
    """:func:`stage_odometry_chunk` in this process; ``inline_keyframes``: the keyframe clouds written
    here between registrations, with ``num_threads - 1`` registration threads (no keyframe worker)."""
    from agloc.frontend.odometry import run_odometry
    from agloc.io import rosbag

    cfg = ctx.city
    c = ctx.layout.odometry_chunk(chunk.index)
    t0 = time.perf_counter()
    imu = wf.read_imu(ctx.layout.imu)
    if cfg.processing.odometry.gyro_denoise:
        imu = _denoised(imu, cfg)[0]
    initial = _initial(ctx)
    c.summary.unlink(missing_ok=True)  # written last: a chunk without it is unfinished
    if c.clouds.is_dir():  # an earlier run of this chunk (another plan) may have left more keyframes
        for old in c.clouds.glob("*.npz"):
            old.unlink()
    scans = rosbag.iter_scans(ctx.bag, cfg.sensors.lidar, start=chunk.start, end=chunk.end)
    lo = float(initial.stamps[0]) if chunk.start is None else chunk.start
    hi = float(initial.stamps[-1]) if chunk.end is None else chunk.end
    span = max(hi - lo, 1e-6)

    def tracked() -> Iterator[LidarScan]:
        k = -1
        for k, scan in enumerate(scans):
            if k % 50 == 0:
                progress(min(1.0, max(0.0, (scan.stamp - lo) / span)), f"odometry chunk {chunk.index}: scan {k}")
            yield scan
        if k < 0 and (chunk.start is not None or chunk.end is not None):
            raise AglocError(f"{ctx.bag}: odometry chunk {chunk.index} has no LiDAR scan between "
                             f"{lo:.3f} and {hi:.3f} s (a LiDAR gap longer than the chunk?); set "
                             "processing.odometry.chunk_length_m longer, or 0 for one chain")

    params = cfg.processing.odometry
    if inline_keyframes and params.num_threads >= 2:
        params = params.model_copy(update={"num_threads": params.num_threads - 1})
    res = run_odometry(tracked(), imu=imu, T_imu_lidar=as_matrix(cfg.sensors.T_imu_lidar), initial=initial,
                       params=params, keyframe_dir=c.clouds, keyframe_worker=not inline_keyframes)
    wf.write_odometry(res, c.keyframes, c.scans, c.edges, c.clouds_index)
    summary = OdometryChunkSummary(
        chunk=chunk, keyframes=len(res.keyframes), edges=len(res.edges), time_s=time.perf_counter() - t0,
        files=ChunkFiles(keyframes=str(c.keyframes), scans=str(c.scans), edges=str(c.edges),
                         clouds_index=str(c.clouds_index)),
        stats={k: v for k, v in res.stats.items() if isinstance(v, int | float | str)})
    write_json_atomic(c.summary, summary.to_json())
    progress(1.0, f"odometry chunk {chunk.index} done")
    return summary


def stage_odometry(ctx: SequenceContext, chunks: list[OdometryChunkSummary] | None = None,
                   progress: ProgressFn = _noop_progress) -> OdometrySummary:
    """The odometry of the sequence: its chunks' results (``stage_odometry_chunk`` summaries, in order)
    joined into one chain of keyframes (``agloc.frontend.chunks.join_chunks``), written as a single run's files.
    ``chunks`` None plans and runs every chunk here, one after the other."""
    from agloc.frontend.chunks import join_chunks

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
    specs = [s.chunk for s in chunks]
    if [s.index for s in specs] != list(range(len(specs))):
        raise AglocError(f"odometry: chunks {[s.index for s in specs]} are not 0..{len(specs) - 1} in order")
    parts = []
    for spec in specs:
        c = w.odometry_chunk(spec.index)
        parts.append(wf.read_odometry(c.keyframes, c.scans, c.edges, c.clouds_index))
    joined, junctions = join_chunks(parts)
    wf.write_odometry(joined, w.keyframes, w.odometry_scans, w.edges, w.clouds_index)
    time_s = time.perf_counter() - t0
    summary = OdometrySummary(
        keyframes=len(joined.keyframes), edges=len(joined.edges),
        scans=len(joined.scans) if joined.scans is not None else sum(s.count("scans") for s in chunks),
        chunks=len(chunks), time_s=time_s,
        # the odometry's critical path with a worker per chunk: the longest chunk, then the join
        critical_path_s=max(s.time_s for s in chunks) + time.perf_counter() - t_join,
        chunk_time_s=[round(s.time_s, 3) for s in chunks],
        chunk_scans=sum(s.count("scans") for s in chunks),
        chunk_not_converged=sum(s.count("not_converged") for s in chunks),
        chunk_large_corrections=sum(s.count("large_corrections") for s in chunks),
        chunk_redeskewed=sum(s.count("redeskewed") for s in chunks),
        junctions=junctions,
        overlap_position_m=max(j.overlap_position_m for j in junctions) if junctions else None,
        overlap_rotation_deg=max(j.overlap_rotation_deg for j in junctions) if junctions else None)
    write_json_atomic(w.odometry_summary, summary.to_json())
    progress(1.0, "odometry done")
    return summary


def load_odometry(ctx: SequenceContext) -> OdometryResult:
    """The joined odometry of a finished odometry stage (keyframes, edges, scans, keyframe clouds)."""
    w = ctx.layout
    return wf.read_odometry(w.keyframes, w.odometry_scans, w.edges, w.clouds_index)


def stage_submaps(ctx: SequenceContext, progress: ProgressFn = _noop_progress) -> list[SubmapRecord]:
    """Cut the odometry into submaps; returns one small record per submap (paths, not points)."""
    from agloc.frontend.submaps import build_submaps

    w = ctx.layout
    subs = build_submaps(load_odometry(ctx), ctx.city.processing.submaps, w.submaps, progress=progress)
    records = [SubmapRecord(s.id, s.anchor, [int(k) for k in s.keyframes], np.asarray(s.T_map_anchor, np.float64),
                            str(s.path), float(s.length_m), s.footprint.wkt) for s in subs]
    wf.write_submap_index(w.submap_index, records)
    return records


def load_submaps(ctx: SequenceContext) -> list[SubmapRecord]:
    """The submap records of a finished submap stage (``submaps/index.json``)."""
    return wf.read_submap_index(ctx.layout.submap_index)


def register_one_submap(ctx: SequenceContext, submap: SubmapRecord) -> RegistrationRecord:
    """Register one submap to the ALS window around it; the result (accepted or not, with reason) is
    written as JSON."""
    from agloc.als import targets
    from agloc.errors import RegistrationError
    from agloc.frontend.registration import register_submap, rejected

    windows = targets.target_windows(ctx)
    if submap.id not in windows:
        raise AglocError(f"{ctx.layout.submap_index}: submap {submap.id} is not among the sequence's submaps; "
                         "run the submap stage again")
    d = np.load(submap.path)
    ground = d["ground"] if "ground" in d.files else None
    try:
        target = targets.target(ctx, windows[submap.id])
    except RegistrationError as exc:  # a submap beyond the ALS coverage is rejected, not the build
        res = rejected(submap.T_map_anchor, f"no ALS target around the submap: {exc}")
    else:
        res = register_submap(d["points_anchor"].astype(np.float64), submap.T_map_anchor, target,
                              ctx.city.processing.registration, ground_mask=ground,
                              viewpoints_anchor=d["viewpoints_anchor"] if "viewpoints_anchor" in d.files else None)
    rec = replace(res, submap=submap.id, anchor=submap.anchor)
    write_json_atomic(ctx.layout.registration_record(submap.id), rec.to_json())
    return rec


def window_batches(ctx: SequenceContext, submaps: list[SubmapRecord]) -> list[list[SubmapRecord]]:
    """The submaps in runs that share an ALS target window (``agloc.als.targets.target_windows``), in order:
    the unit the registration is mapped over. One task per window rather than per submap: a Prefect task
    costs about 0.45 CPU s of orchestration (flow process and server, docs/scaling.md), the 1 km city's
    42 submaps share 6 windows (at the default 2 M-feature bound), and a worker that gets a window prepares it once."""
    from agloc.als import targets

    windows = targets.target_windows(ctx)
    batches: list[list[SubmapRecord]] = []
    prev: np.ndarray | None = None
    for sub in submaps:
        w = windows.get(sub.id)
        if batches and w is not None and prev is not None and np.array_equal(w, prev):
            batches[-1].append(sub)
        else:
            batches.append([sub])
        prev = w
    return batches


def register_window_submaps(ctx: SequenceContext, submaps: list[SubmapRecord]) -> list[RegistrationRecord]:
    """The submaps of one ALS window (:func:`window_batches`) registered one after the other; each
    submap's record is written as JSON, as :func:`register_one_submap` does."""
    return [register_one_submap(ctx, sub) for sub in submaps]


def stage_loop_candidates(ctx: SequenceContext, submaps: list[SubmapRecord]) -> list[tuple[int, int]]:
    from shapely import wkt

    from agloc.frontend.loops import find_candidates

    odom = wf.read_lidar_tum(ctx.layout.keyframes)
    footprints = [wkt.loads(s.footprint_wkt) for s in submaps]
    stamps = [float(odom.stamps[s.anchor]) for s in submaps]
    pairs = find_candidates(footprints, stamps, ctx.city.processing.loops)
    return [(int(i), int(j)) for i, j in pairs]


def register_one_loop(ctx: SequenceContext, sub_i: SubmapRecord, sub_j: SubmapRecord) -> LoopRecord:
    """Register submap j to submap i from their odometry prior; the record is written as JSON."""
    from agloc.frontend.loops import register_loop
    from agloc.trajectory import invert_T

    pi = np.load(sub_i.path)["points_anchor"].astype(np.float64)
    pj = np.load(sub_j.path)["points_anchor"].astype(np.float64)
    T_i_j0 = invert_T(sub_i.T_map_anchor) @ sub_j.T_map_anchor
    res = register_loop(pi, pj, T_i_j0, ctx.city.processing.loops, i=sub_i.id, j=sub_j.id)
    rec = replace(res, anchor_i=sub_i.anchor, anchor_j=sub_j.anchor)
    write_json_atomic(ctx.layout.loop_record(sub_i.id, sub_j.id), rec.to_json())
    return rec


def register_revisit_loops(ctx: SequenceContext,
                           pairs: list[tuple[SubmapRecord, SubmapRecord]]) -> list[LoopRecord]:
    """The loop pairs of one revisit (``agloc.frontend.loops.revisit_groups``) registered one after the
    other, each record written as :func:`register_one_loop` does: one task per revisit rather than per
    pair (a Prefect task costs about 0.45 CPU s of orchestration; a pair about 0.3 s of work)."""
    return [register_one_loop(ctx, sub_i, sub_j) for sub_i, sub_j in pairs]


def check_loops(ctx: SequenceContext, submaps: list[SubmapRecord], loops: list[LoopRecord]) -> list[LoopRecord]:
    """The loop records after the consistency check within each revisit
    (:func:`agloc.frontend.loops.reject_inconsistent_records`); a verdict it changes is written back to the
    loop's file, which the graph and the ablation read."""
    from agloc.frontend.loops import reject_inconsistent_records

    checked = reject_inconsistent_records(loops, {s.id: s.T_map_anchor for s in submaps}, ctx.city.processing.loops)
    for before, after in zip(loops, checked, strict=True):
        if before.accepted != after.accepted:
            log.warning("loop %d-%d rejected: %s", after.i, after.j, after.reason)
            write_json_atomic(ctx.layout.loop_record(after.i, after.j), after.to_json())
    return checked


# ------------------------------------------------------------------------------------------
# Stage 5: graph


def graph_inputs(ctx: SequenceContext, registrations: list[RegistrationRecord],
                 loops: list[LoopRecord]) -> GraphInputs:
    """The factor graph's inputs from the work files: odometry, accepted aerial and loop results, IMU, GNSS."""
    from agloc.frontend.odometry import RelativePose
    from agloc.graph.factor_graph import AerialPrior, GraphInputs, gnss_to_enu

    cfg = ctx.city
    odom = load_odometry(ctx)
    kf = odom.keyframes
    aerial = [AerialPrior(r.anchor, r.T_map_anchor, r.information) for r in registrations if r.accepted]
    loop_edges = [RelativePose(lp.anchor_i, lp.anchor_j, lp.T_i_j, lp.information) for lp in loops if lp.accepted]
    return GraphInputs(
        stamps=kf.stamps, T_map_lidar_init=kf.poses, odometry=odom.edges, loops=loop_edges, aerial=aerial,
        gnss=gnss_to_enu(wf.read_gnss(ctx.layout.gnss), ctx.frame, default_sigma_m=cfg.sensors.gnss.default_sigma_m),
        imu=wf.read_imu(ctx.layout.imu), imu_params=cfg.sensors.imu, T_imu_lidar=as_matrix(cfg.sensors.T_imu_lidar),
        lever_arm_imu=np.asarray(cfg.sensors.gnss_lever_arm_m),
    )


def load_registrations(ctx: SequenceContext) -> list[RegistrationRecord]:
    """The registration records of a finished registration stage, in submap order."""
    return wf.read_records(ctx.layout.registration, RegistrationRecord)


def load_loops(ctx: SequenceContext) -> list[LoopRecord]:
    """The loop records of a finished loop stage, in pair order."""
    return wf.read_records(ctx.layout.loops, LoopRecord)


def stage_graph(ctx: SequenceContext, registrations: list[RegistrationRecord],
                loops: list[LoopRecord]) -> GraphSummary:
    """The factor graph over the odometry, IMU, GNSS, accepted loops and aerial registrations; the
    optimised keyframes, every image's pose and each pose's sigmas and quality flag, written."""
    from agloc.graph.factor_graph import optimize

    cfg, w = ctx.city, ctx.layout
    inputs = graph_inputs(ctx, registrations, loops)
    aerial, loop_edges = inputs.aerial, inputs.loops
    res = optimize(inputs, cfg.processing.graph)
    wf.write_tum(w.lidar, res.trajectory)
    img_inputs = image_inputs(ctx, inputs)
    at_cam = image_poses(ctx, res, img_inputs)
    if at_cam is not None:
        wf.write_tum(w.lidar_at_camera, at_cam)
    wf.write_sigmas(w.sigmas, res.sigma_position_m, res.sigma_rotation_deg)
    flagged, span_counts = write_quality(ctx, res, registrations, img_inputs)
    summary = GraphSummary(keyframes=len(res.trajectory), aerial_factors=len(aerial), loop_factors=len(loop_edges),
                           flagged_images=flagged, spans=span_counts,
                           rejected_submaps=sum(1 for r in registrations if not r.accepted),
                           iterations=int(res.iterations), initial_error=float(res.initial_error),
                           final_error=float(res.final_error), time_s=float(res.time_s),
                           factor_counts=dict(res.factor_counts),
                           variance_factors={k: float(v) for k, v in res.variance.factors.items()}
                           if res.variance is not None else {})
    write_json_atomic(w.graph_summary, summary.to_json())
    return summary


def image_rotation_covariances(ctx: SequenceContext, res: GraphResult, inputs: GraphInputs, odom: OdometryResult,
                               capture: np.ndarray) -> np.ndarray | None:
    """(M, 3, 3) rad^2, LiDAR frame: the rotation covariance of the image poses at ``capture`` (M,) s, each its
    pose's own (``agloc.graph.factor_graph.image_rotation_covariance`` between the optimised scans that
    ``image_poses`` wrote, with the image poses' ``inputs``: :func:`image_inputs`); None where the images are the
    keyframes' bridge or the scans are not there (the keyframes' marginals are then the images'). What the release's
    rotation sigmas are made of, so the benchmark's honest draws take it from here too."""
    g = ctx.city.processing.graph
    if odom.scans is None or not len(capture) or g.image_poses == "keyframes_imu" or not ctx.layout.graph_scans.is_file():
        return None
    from agloc.graph.factor_graph import image_rotation_covariance

    return image_rotation_covariance(res, inputs, g, odom.keyframes, wf.read_lidar_tum(ctx.layout.graph_scans), capture)


def write_quality(ctx: SequenceContext, res: GraphResult, registrations: list[RegistrationRecord],
                  inputs: GraphInputs | None = None) -> tuple[int, dict[str, int]]:
    """The sequence's gap and degraded spans and every camera frame's sigmas and flag
    (``agloc.graph.quality``), written to ``graph/quality.json``; returns the images flagged and the spans
    found by kind. With the graph's ``inputs`` and the optimised scans (``graph/scans.tum``) each image's
    rotation sigma is its pose's own (``agloc.graph.factor_graph.image_rotation_covariance``: the keyframes'
    marginal plus the scans' odometry error and the interpolation between scans, which arise after the graph)."""
    from agloc.graph.quality import image_quality, sequence_spans
    from agloc.sensors.data import STATUS_NO_FIX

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
    at_cam = wf.read_lidar_tum(w.lidar_at_camera) if w.lidar_at_camera.is_file() else None
    stamps = at_cam.stamps if at_cam is not None else np.zeros(0)
    g = cfg.processing.graph
    image_sigma_rotation_deg = None
    cov = (image_rotation_covariances(ctx, res, inputs, odom, stamps + cfg.sensors.camera.time_offset_s)
           if inputs is not None else None)
    if cov is not None:
        from agloc.graph.factor_graph import radial_sigma

        image_sigma_rotation_deg = np.degrees(radial_sigma(cov))
    q = image_quality(stamps + cfg.sensors.camera.time_offset_s, stamps, res.trajectory.stamps,
                      res.sigma_position_m, res.sigma_rotation_deg, scans, spans,
                      lidar_limit_s=cfg.sensors.lidar.gap_limit_s(), bar_position_m=g.quality_position_m,
                      bar_rotation_deg=g.quality_rotation_deg, image_sigma_rotation_deg=image_sigma_rotation_deg)
    doc = {"spans": spans.to_json(), "bar": {"position_m": g.quality_position_m, "rotation_deg": g.quality_rotation_deg},
           "images": {"stamps": q.stamps.tolist(), "sigma_position_m": q.sigma_position_m.tolist(),
                      "sigma_rotation_deg": q.sigma_rotation_deg.tolist(), "flagged": q.flagged.tolist(),
                      "spans": q.spans}}
    write_json_atomic(w.quality, doc)
    return int(q.flagged.sum()), {k: len(v) for k, v in spans.spans.items()}


def image_poses(ctx: SequenceContext, res: GraphResult, inputs: GraphInputs,
                method: str | None = None) -> Trajectory | None:
    """``T_map_lidar`` at every camera frame's capture time (header stamp + ``camera.time_offset_s``),
    keyed by the frame's header stamp, or None when no frame lies within the optimised scans.

    Every scan gets an optimised pose (keyframe pose + the odometry's scan-to-keyframe motion,
    ``graph/scans.tum``) and each image is interpolated between the two scans around it
    (``processing.graph.image_poses``; ``method`` overrides it, for measurements).
    """
    from agloc.graph.factor_graph import image_poses_at, imu_poses_at, scan_poses

    cfg = ctx.city
    method = method or cfg.processing.graph.image_poses
    cam = wf.read_camera_stamps(ctx.layout.camera_stamps)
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
        wf.write_tum(ctx.layout.graph_scans, scans)
        keep = (capture >= scans.stamps[0]) & (capture <= scans.stamps[-1])
        if not keep.any():
            return None
        poses = image_poses_at(scans, capture[keep], result=res, inputs=inputs, method=method)
    return Trajectory(cam[keep], poses.poses, "lidar")


# ------------------------------------------------------------------------------------------
# Stage 6: packaging


def _counted(items: Iterator[T], total: int, progress: ProgressFn, what: str) -> Iterator[T]:
    """``items`` passed through, reporting each one's arrival as a fraction of ``total``."""
    for k, item in enumerate(items):
        progress(k / max(1, total), f"{what} {k + 1}/{total}")
        yield item


def stage_package(ctx: SequenceContext, release_dir: str | Path,
                  progress: ProgressFn = _noop_progress) -> SequenceSummary:
    """Images every 0.5 m with their LiDAR poses, ALS patches, projections: the released sequence tree.
    Progress follows the images as the packager consumes them."""
    from agloc.io import rosbag
    from agloc.release.package import package_sequence, select_image_stamps

    cfg = ctx.city
    lidar = wf.read_lidar_tum(ctx.layout.lidar)
    sig_position_m, sig_rotation_deg = wf.read_sigmas(ctx.layout.sigmas)
    at_cam_file = ctx.layout.lidar_at_camera
    if not at_cam_file.is_file():
        raise AglocError(f"{at_cam_file}: no camera frame lies within the optimised trajectory of {ctx.sequence}")
    at_cam = wf.read_lidar_tum(at_cam_file)
    idx = select_image_stamps(at_cam, cfg.processing.packaging.image_spacing_m)
    stamps = at_cam.stamps[idx]
    poses = Trajectory(stamps, at_cam.poses[idx], "lidar")
    sigmas = np.column_stack([np.interp(stamps, lidar.stamps, sig_position_m),
                              np.interp(stamps, lidar.stamps, sig_rotation_deg)])
    quality = spans = None
    if ctx.layout.quality.is_file():  # the per-image sigmas, grown where the image lies in a LiDAR gap
        qdoc = json.loads(ctx.layout.quality.read_text())
        iq = qdoc["images"]
        j = np.searchsorted(np.asarray(iq["stamps"]), stamps)
        sigmas = np.column_stack([np.asarray(iq["sigma_position_m"])[j], np.asarray(iq["sigma_rotation_deg"])[j]])
        quality = (np.asarray(iq["flagged"], dtype=bool)[j], [iq["spans"][k] for k in j])
        spans = {"spans": qdoc["spans"], "accuracy_bar": qdoc["bar"]}
    gnss_prior = _gnss_prior(ctx, stamps)
    from agloc.als.cells import CellStore

    store = CellStore(ctx.layout.als_points)
    images = _counted(rosbag.iter_images(ctx.bag, cfg.sensors.camera, stamps=list(stamps)), len(stamps), progress,
                      "image")
    summary = package_sequence(Path(release_dir), city=cfg, sequence=ctx.sequence, lidar_poses=poses, sigmas=sigmas,
                               images=images, als_points_enu=None, als_classification=None,
                               gnss_prior_enu=gnss_prior, quality=quality, spans=spans,
                               als_reader=store.read_box)  # a region of the corridor at a time
    progress(1.0, f"{len(stamps)} images packaged")
    return summary


def stage_package_work(ctx: SequenceContext, progress: ProgressFn = _noop_progress) -> SequenceSummary:
    """The sequence's released tree packaged into its work folder (``package/<city>/<sequence>/``, then
    ``package/summary.json``), not into a release: packaging depends only on the sequence's graph,
    ALS, bag and configuration, never on the release it goes into, so the package stage is cached on
    those like every other stage and each release that holds the sequence copies the tree
    (:func:`copy_package`). A release that adds a drive packages only the new drive."""
    summary = stage_package(ctx, ctx.layout.package, progress=progress)
    write_json_atomic(ctx.layout.package_summary, summary.to_dict())
    return summary


def copy_package(ctx: SequenceContext, release_dir: str | Path) -> SequenceSummary:
    """The packaged tree of the sequence (:func:`stage_package_work`) copied into
    ``release_dir/<city>/<sequence>/``, byte for byte (under a temporary name, then renamed: a killed
    copy leaves no half sequence), and its summary as written beside the tree, so a release's row of the
    sequence always describes the files it holds. Copies, not links: a published release shares no
    file with a work folder that a later build or an operator may change."""
    import shutil
    import tempfile

    from agloc.release.package import SequenceSummary

    tree, summary_file = ctx.layout.package_tree, ctx.layout.package_summary
    if not tree.is_dir() or not summary_file.is_file():
        raise AglocError(f"{tree}: the packaged sequence is missing from the work folder; run the build again "
                         "(its package stage writes it)")
    summary = SequenceSummary.from_dict(json.loads(summary_file.read_text(encoding="utf-8")))
    seq_root = Path(release_dir) / ctx.city.name
    seq_root.mkdir(parents=True, exist_ok=True)
    final = seq_root / ctx.sequence
    tmp = Path(tempfile.mkdtemp(prefix=f".{ctx.sequence}.", suffix=".copy", dir=seq_root))
    try:
        part = tmp / "tree"
        shutil.copytree(tree, part, copy_function=shutil.copyfile)
        if final.exists():  # a rerun into the same unfinished release folder
            shutil.rmtree(final)
        os.replace(part, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return summary


def _gnss_prior(ctx: SequenceContext, stamps: np.ndarray) -> np.ndarray | None:
    gnss = wf.read_gnss(ctx.layout.gnss)
    if len(gnss) < 2:
        return None
    p = ctx.frame.geodetic_to_enu(gnss.lat, gnss.lon, gnss.h)
    j = np.clip(np.searchsorted(gnss.stamps, stamps), 0, len(gnss) - 1)
    return p[j]


def stage_ablation(ctx: SequenceContext, truth_dir: Path | None = None) -> list[JsonObject]:
    """The paper's factor ablation on a built sequence: GNSS+IMU only, +odometry, +aerial, +loops.

    Uses the work files of a finished build (registration/ and loops/ records); with a truth folder
    each row carries the keyframe pose errors against it.
    """
    from agloc.bench.evaluation import load_checkpoints, reference_lidar
    from agloc.graph.factor_graph import ablation

    inputs = graph_inputs(ctx, load_registrations(ctx), load_loops(ctx))
    reference = checkpoints = None
    if truth_dir is not None:
        # the dense truth where there is one, in the release's (ALS) frame, as the image evaluation's
        reference = reference_lidar(truth_dir, ctx.sequence, inputs.stamps)
        cp = Path(truth_dir) / "checkpoints.csv"
        checkpoints = load_checkpoints(cp)[2] if cp.is_file() else None
    rows = ablation(inputs, ctx.city.processing.graph, reference=reference, checkpoints=checkpoints)
    out = [{k: v for k, v in r.items() if k != "result"} for r in rows]
    write_json_atomic(ctx.layout.ablation, out)
    return out


# ------------------------------------------------------------------------------------------
# Evaluation


def stage_evaluate(ctx: SequenceContext, sequence_dir: str | Path, truth_dir: str | Path) -> JsonObject:
    """Accuracy of a released sequence against a reference (the synthetic truth, or a survey's), with
    plots beside ``evaluation/accuracy.json`` in the work folder."""
    from agloc.bench.evaluation import evaluate_release_sequence

    w = ctx.layout
    before = Trajectory.load_tum(w.initial)
    return evaluate_release_sequence(Path(sequence_dir), Path(truth_dir), json_out=w.accuracy,
                                     plots_dir=w.evaluation, before=before)


