"""The build of one sequence as stages over files: each stage reads files, writes files, returns a summary.

Stages pass paths, never arrays, so an orchestrator (the Prefect flows in ``flows/``, or
:func:`build_sequence` here without Prefect) can cache, retry and resume each one and run the
per-submap work in parallel or on other machines. Every output is written under the sequence's
work folder with a temporary name and renamed, so a killed build leaves complete files or none.

Work folder of a sequence (``<work>/<city>/<sequence>/``)::

    ingest/     imu.npz gnss.npz camera_stamps.npy initial_lidar.tum summary.json
    als/        als.npz features.npz tiles.json
    odometry/   keyframes.tum edges.npz clouds/*.npz summary.json
    submaps/    <sha256>.npz index.json
    registration/<submap id>.json
    loops/      loops.json
    graph/      lidar.tum (keyframes) lidar_at_camera.tum sigmas.npz summary.json
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from agloc.config import CityConfig, SequenceConfig, as_matrix
from agloc.errors import AglocError
from agloc.geo import EnuFrame, frame_from_config
from agloc.io.atomic import atomic_path, write_bytes_atomic
from agloc.trajectory import Trajectory

log = logging.getLogger(__name__)

ProgressFn = Callable[[float, str], None]
"""Called with a fraction in [0, 1] and a message while a long stage runs."""


def _noop_progress(_fraction: float, _message: str) -> None:
    return None


# ------------------------------------------------------------------------------------------
# Files


def atomic_write_json(path: Path, obj: Any) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n").encode())


def atomic_save_npz(path: Path, **arrays: Any) -> None:
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)  # type: ignore[arg-type]


def atomic_save_tum(path: Path, traj: Trajectory) -> None:
    with atomic_path(path) as tmp:
        traj.save_tum(tmp)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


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

    @property
    def seq(self) -> SequenceConfig:
        return self.city.sequence(self.sequence)

    @property
    def work(self) -> Path:
        return self.work_root / self.city.name / self.sequence

    @property
    def frame(self) -> EnuFrame:
        return frame_from_config(self.city.enu_origin)

    @property
    def bag(self) -> Path:
        return Path(self.city.resolve(self.seq.bag))

    @property
    def tile_cache(self) -> Path:
        return self.work_root / "cache" / "tiles"

    @property
    def generation(self) -> str:
        """Id of this work folder's life: a new one once the folder is deleted (resume caches key on it)."""
        try:
            return (self.work / ".generation").read_text().strip()
        except (OSError, AglocError):
            return ""

    def ensure_generation(self) -> str:
        """Create the work folder's generation id if it has none; returns it."""
        import uuid

        if not self.generation:
            self.work.mkdir(parents=True, exist_ok=True)
            write_bytes_atomic(self.work / ".generation", uuid.uuid4().hex.encode())
        return self.generation


# ------------------------------------------------------------------------------------------
# Stage 1: ingestion of the bag's small streams and the initial trajectory


def stage_ingest(ctx: SequenceContext) -> dict[str, Any]:
    """IMU, GNSS, camera stamps and the initial LiDAR trajectory, from the bag (and SPAN file)."""
    from agloc.ins import gnss_trajectory, ins_trajectory
    from agloc.io import rosbag

    cfg, seq, out = ctx.city, ctx.seq, ctx.work / "ingest"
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
    atomic_save_npz(out / "imu.npz", stamps=imu.stamps, acc=imu.acc, gyro=imu.gyro)
    atomic_save_npz(out / "gnss.npz", stamps=gnss.stamps, lat=gnss.lat, lon=gnss.lon, h=gnss.h,
                    cov_enu=gnss.cov_enu, status=gnss.status, n_no_fix=np.array(gnss.n_no_fix))
    atomic_save_npz(out / "camera_stamps.npz", stamps=np.asarray(cam_stamps, dtype=np.float64))
    atomic_save_tum(out / "initial_lidar.tum", initial)
    summary = {
        "bag": str(bag), "imu_samples": len(imu), "gnss_fixes": len(gnss), "gnss_no_fix": gnss.n_no_fix,
        "camera_frames": len(cam_stamps), "initial_source": source,
        "duration_s": float(imu.stamps[-1] - imu.stamps[0]) if len(imu) else 0.0,
        "length_m": float(initial.distances()[-1]) if len(initial) else 0.0,
        "time_s": time.perf_counter() - t0,
    }
    atomic_write_json(out / "summary.json", summary)
    return summary


def load_imu(ctx: SequenceContext) -> Any:
    from agloc.sensors import ImuData

    d = np.load(ctx.work / "ingest" / "imu.npz")
    return ImuData(d["stamps"], d["acc"], d["gyro"])


def load_gnss(ctx: SequenceContext) -> Any:
    from agloc.sensors import GnssData

    d = np.load(ctx.work / "ingest" / "gnss.npz")
    return GnssData(d["stamps"], d["lat"], d["lon"], d["h"], d["cov_enu"], d["status"], int(d["n_no_fix"]))


def load_initial(ctx: SequenceContext) -> Trajectory:
    return Trajectory.load_tum(ctx.work / "ingest" / "initial_lidar.tum", frame="lidar")


# ------------------------------------------------------------------------------------------
# Stage 2: ALS tiles


def _tile_index(ctx: SequenceContext) -> Any:
    from agloc.download import city_tile_index

    return city_tile_index(ctx.city)


def stage_select_tiles(ctx: SequenceContext) -> list[dict[str, Any]]:
    """The tiles of the city's index that cover the initial trajectory plus the buffer."""
    from agloc import tiles

    index = _tile_index(ctx)
    pts = tiles.trajectory_to_index_crs(ctx.frame, load_initial(ctx).positions, index.crs)
    chosen = tiles.select_tiles(index, pts, ctx.city.als.buffer_m)
    return [{"id": t.id, "url": t.url, "sha256": t.sha256, "point_count": t.point_count} for t in chosen]


def fetch_one_tile(ctx: SequenceContext, tile: dict[str, Any]) -> str:
    """Download (or find in the cache) one tile; returns the verified local path."""
    from agloc import download

    cfg = ctx.city
    path = download.fetch(tile["url"], ctx.tile_cache, sha256=tile.get("sha256"),
                          allowed_schemes=cfg.als.allowed_schemes, max_bytes=cfg.als.max_tile_bytes,
                          retries=cfg.als.retries, s3_endpoint_url=cfg.als.s3_endpoint_url)
    return str(path)


def stage_als(ctx: SequenceContext, tiles_fetched: list[tuple[str, str]],
              progress: ProgressFn = _noop_progress) -> dict[str, Any]:
    """Read the fetched tiles ((tile id, local path) pairs) into the ENU frame, each checked against
    its index entry (point count, footprint: a wrong CRS is caught here), keep the corridor around
    the trajectory, and extract the registration features. Progress: reading the tiles is the
    first 40 %, the features (one call in a worker process) the rest."""
    from agloc.tiles import read_tile

    cfg, out = ctx.city, ctx.work / "als"
    t0 = time.perf_counter()
    index = _tile_index(ctx)
    entries = {t.id: t for t in index.tiles}
    traj = load_initial(ctx)
    corridor = _corridor_filter(traj.positions[:, :2], cfg.als.buffer_m)
    pts: list[np.ndarray] = []
    cls: list[np.ndarray] = []
    extra: dict[str, list[np.ndarray]] = {"intensity": [], "return_number": [], "number_of_returns": []}
    for k, (tile_id, path) in enumerate(sorted(tiles_fetched)):
        progress(0.4 * k / max(1, len(tiles_fetched)), f"reading tile {k + 1}/{len(tiles_fetched)}")
        if tile_id not in entries:
            raise AglocError(f"{path}: tile {tile_id!r} is no longer in the index {index.source}")
        cloud = read_tile(entries[tile_id], path, ctx.frame, index.crs, crs_fallback=cfg.als.tile_crs or cfg.crs)
        keep = corridor(cloud.points_enu[:, :2])
        pts.append(cloud.points_enu[keep])
        cls.append(cloud.classification[keep])
        n_keep = int(np.count_nonzero(keep))
        for name, parts in extra.items():
            col = getattr(cloud, name)
            parts.append(col[keep] if col is not None else np.zeros(n_keep, np.uint16 if name == "intensity"
                                                                       else np.uint8))
    if not pts or sum(len(p) for p in pts) == 0:
        raise AglocError(f"no ALS point of the {len(tiles_fetched)} tile(s) lies within {cfg.als.buffer_m} m "
                         f"of the trajectory of {ctx.sequence}")
    points = np.concatenate(pts)
    classification = np.concatenate(cls)
    n_points = len(points)
    # intensity and returns travel to the released patches (the features use points and classes only)
    atomic_save_npz(out / "als.npz", points_enu=points, classification=classification,
                    **{name: np.concatenate(parts) for name, parts in extra.items()})
    del pts, cls, points, classification, extra
    job = (str(out / "als.npz"), str(out / "features.npz"), float(cfg.als.point_spacing_m),
           tuple(int(c) for c in cfg.als.ground_classes), cfg.processing.registration.model_dump_json())
    progress(0.4, f"roof, façade and ground features of {n_points} points")
    counts = _features_in_process(job) if (os.cpu_count() or 1) >= 2 else _features_job(*job)
    summary = {"tiles": len(tiles_fetched), "points": int(n_points), **counts, "time_s": time.perf_counter() - t0}
    atomic_write_json(out / "summary.json", summary)
    progress(1.0, f"{counts['feature_points']} feature points")
    return summary


def _features_job(als_npz: str, features_npz: str, spacing_m: float, ground_classes: tuple[int, ...],
                  params_json: str) -> dict[str, int]:
    """ALS features from ``als_npz`` into ``features_npz``; the feature counts."""
    from agloc.als_features import extract_als_features, save_features
    from agloc.config import RegistrationParams

    with np.load(als_npz) as d:
        points, classification = d["points_enu"], d["classification"]
    feats = extract_als_features(points, classification, spacing_m=spacing_m, ground_classes=ground_classes,
                                 params=RegistrationParams.model_validate_json(params_json))
    save_features(feats, features_npz)
    return {"feature_points": int(len(feats.points)), "facade_points": int(np.sum(feats.kind == 2)),
            "roof_points": int(np.sum(feats.kind == 1))}


def _features_in_process(job: tuple[str, str, float, tuple[int, ...], str]) -> dict[str, int]:
    """:func:`_features_job` in a spawned process. The build runs the ALS features while the LiDAR
    odometry runs; Open3D and small_gicp hold the GIL for their whole calls, so in threads of one
    process the two stages would mostly take turns (1 km: 60 s for both in one process). Where no
    process can be started (a daemonic worker of some task runners), it runs here."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    try:
        pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"))
        fut = pool.submit(_features_job, *job)
    except (AssertionError, OSError, RuntimeError) as exc:
        log.warning("ALS features in this process (no worker process: %s)", exc)
        return _features_job(*job)
    try:
        return fut.result()
    except BrokenProcessPool as exc:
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


def stage_odometry(ctx: SequenceContext, progress: ProgressFn = _noop_progress) -> dict[str, Any]:
    from agloc.io import rosbag
    from agloc.odometry import run_odometry

    cfg, out = ctx.city, ctx.work / "odometry"
    t0 = time.perf_counter()
    imu = load_imu(ctx)
    initial = load_initial(ctx)
    scans = rosbag.iter_scans(ctx.bag, cfg.sensors.lidar)
    span = max(float(initial.stamps[-1] - initial.stamps[0]), 1e-6)

    def tracked() -> Iterator[Any]:
        for k, scan in enumerate(scans):
            if k % 50 == 0:
                progress(min(1.0, (scan.stamp - initial.stamps[0]) / span), f"odometry: scan {k}")
            yield scan

    res = run_odometry(tracked(), imu=imu, T_imu_lidar=as_matrix(cfg.sensors.T_imu_lidar), initial=initial,
                       params=cfg.processing.odometry, keyframe_dir=out / "clouds")
    atomic_save_tum(out / "keyframes.tum", res.keyframes)
    if res.scans is not None:
        atomic_save_tum(out / "scans.tum", res.scans)
    atomic_save_npz(out / "edges.npz",
                    ij=np.array([[e.i, e.j] for e in res.edges], dtype=np.int64).reshape(-1, 2),
                    T=np.array([e.T_i_j for e in res.edges]).reshape(-1, 4, 4),
                    information=np.array([e.information for e in res.edges]).reshape(-1, 6, 6))
    atomic_write_json(out / "clouds.json", [str(p) for p in res.keyframe_clouds])
    summary = {"keyframes": len(res.keyframes), "edges": len(res.edges), "time_s": time.perf_counter() - t0,
               **{k: v for k, v in res.stats.items() if isinstance(v, int | float | str)}}
    atomic_write_json(out / "summary.json", summary)
    progress(1.0, "odometry done")
    return summary


def load_odometry(ctx: SequenceContext) -> Any:
    from agloc.odometry import OdometryResult, RelativePose

    out = ctx.work / "odometry"
    kf = Trajectory.load_tum(out / "keyframes.tum", frame="lidar")
    e = np.load(out / "edges.npz")
    edges = [RelativePose(int(i), int(j), T, info) for (i, j), T, info in zip(e["ij"], e["T"], e["information"],
                                                                              strict=True)]
    clouds = [Path(p) for p in json.loads((out / "clouds.json").read_text())]
    scans = Trajectory.load_tum(out / "scans.tum", frame="lidar") if (out / "scans.tum").is_file() else None
    return OdometryResult(keyframes=kf, edges=edges, keyframe_clouds=clouds, stats={}, scans=scans)


def stage_submaps(ctx: SequenceContext, progress: ProgressFn = _noop_progress) -> list[dict[str, Any]]:
    """Cut the odometry into submaps; returns one small record per submap (paths, not points)."""
    from agloc.submaps import build_submaps

    out = ctx.work / "submaps"
    subs = build_submaps(load_odometry(ctx), ctx.city.processing.submaps, out, progress=progress)
    records = [{"id": s.id, "anchor": s.anchor, "keyframes": list(map(int, s.keyframes)),
                "T_map_anchor": np.asarray(s.T_map_anchor).tolist(), "path": str(s.path),
                "length_m": float(s.length_m), "footprint_wkt": s.footprint.wkt} for s in subs]
    atomic_write_json(out / "index.json", records)
    return records


# ------------------------------------------------------------------------------------------
# Stage 4: per-submap registration, loops


_TARGET_CACHE: dict[str, Any] = {}
_TARGET_LOCK = threading.Lock()


def _target(ctx: SequenceContext) -> Any:
    """The ALS target, prepared once per process and shared by its threads.

    The lock matters: a thread pool starts all its registrations at once, and each preparing its own
    copy of a 1 km target (~1.4 GB) exhausted the machine's memory.
    """
    from agloc.als_features import load_features
    from agloc.registration import prepare_target

    key = str(ctx.work / "als" / "features.npz")
    stamp = f"{key}:{os.path.getmtime(key)}"
    with _TARGET_LOCK:
        if stamp not in _TARGET_CACHE:
            _TARGET_CACHE.clear()
            _TARGET_CACHE[stamp] = prepare_target(load_features(key), ctx.city.processing.registration)
        return _TARGET_CACHE[stamp]


def warm_target(ctx: SequenceContext) -> dict[str, Any]:
    """Prepare this process's ALS target now (downsampling, covariances, KD-trees of every level:
    ~8 s on 1 km), so that a build can do it beside the submap stage instead of in its first
    registration."""
    t0 = time.perf_counter()
    target = _target(ctx)
    return {"target_points": int(len(target.features)), "time_s": time.perf_counter() - t0}


def register_one_submap(ctx: SequenceContext, submap: dict[str, Any]) -> dict[str, Any]:
    """Register one submap to the ALS; the result (accepted or not, with reason) is written as JSON."""
    from agloc.registration import register_submap

    d = np.load(submap["path"])
    ground = d["ground"] if "ground" in d.files else None
    res = register_submap(d["points_anchor"].astype(np.float64), np.asarray(submap["T_map_anchor"]),
                          _target(ctx), ctx.city.processing.registration, ground_mask=ground)
    rec = {"submap": submap["id"], "anchor": submap["anchor"], **res.to_dict()}
    atomic_write_json(ctx.work / "registration" / f"{submap['id']:05d}.json", rec)
    return rec


def stage_loop_candidates(ctx: SequenceContext, submaps: list[dict[str, Any]]) -> list[tuple[int, int]]:
    from shapely import wkt

    from agloc.loops import find_candidates

    odom = Trajectory.load_tum(ctx.work / "odometry" / "keyframes.tum", frame="lidar")
    footprints = [wkt.loads(s["footprint_wkt"]) for s in submaps]
    stamps = [float(odom.stamps[s["anchor"]]) for s in submaps]
    pairs = find_candidates(footprints, stamps, ctx.city.processing.loops)
    return [(int(i), int(j)) for i, j in pairs]


def register_one_loop(ctx: SequenceContext, sub_i: dict[str, Any], sub_j: dict[str, Any]) -> dict[str, Any]:
    from agloc.loops import register_loop
    from agloc.trajectory import invert_T

    pi = np.load(sub_i["path"])["points_anchor"].astype(np.float64)
    pj = np.load(sub_j["path"])["points_anchor"].astype(np.float64)
    T_i_j0 = invert_T(np.asarray(sub_i["T_map_anchor"])) @ np.asarray(sub_j["T_map_anchor"])
    res = register_loop(pi, pj, T_i_j0, ctx.city.processing.loops)
    rec = {"i": sub_i["id"], "j": sub_j["id"], "anchor_i": sub_i["anchor"], "anchor_j": sub_j["anchor"],
           "T_i_j": np.asarray(res.T_i_j).tolist(), "information": np.asarray(res.information).tolist(),
           "fitness": float(res.fitness), "rmse": float(res.rmse), "accepted": bool(res.accepted),
           "reason": res.reason}
    atomic_write_json(ctx.work / "loops" / f"{sub_i['id']:05d}-{sub_j['id']:05d}.json", rec)
    return rec


def check_loops(ctx: SequenceContext, submaps: list[dict[str, Any]], loops: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The loop records after the consistency check within each revisit
    (:func:`agloc.loops.reject_inconsistent_records`); a verdict it changes is written back to the
    loop's file, which the graph and the ablation read."""
    from agloc.loops import reject_inconsistent_records

    checked = reject_inconsistent_records(loops, submaps, ctx.city.processing.loops)
    for before, after in zip(loops, checked, strict=True):
        if before["accepted"] != after["accepted"]:
            log.warning("loop %d-%d rejected: %s", after["i"], after["j"], after["reason"])
            atomic_write_json(ctx.work / "loops" / f"{after['i']:05d}-{after['j']:05d}.json", after)
    return checked


# ------------------------------------------------------------------------------------------
# Stage 5: graph


def graph_inputs(ctx: SequenceContext, registrations: list[dict[str, Any]], loops: list[dict[str, Any]]) -> Any:
    """The factor graph's inputs from the work files: odometry, accepted aerial and loop results, IMU, GNSS."""
    from agloc.graph import AerialPrior, GraphInputs, gnss_to_enu
    from agloc.odometry import RelativePose

    cfg = ctx.city
    odom = load_odometry(ctx)
    kf = odom.keyframes
    aerial = [AerialPrior(int(r["anchor"]), np.asarray(r["T_map_anchor"]), np.asarray(r["information"]))
              for r in registrations if r.get("accepted")]
    loop_edges = [RelativePose(int(lp["anchor_i"]), int(lp["anchor_j"]), np.asarray(lp["T_i_j"]),
                               np.asarray(lp["information"])) for lp in loops if lp.get("accepted")]
    return GraphInputs(
        stamps=kf.stamps, T_map_lidar_init=kf.poses, odometry=odom.edges, loops=loop_edges, aerial=aerial,
        gnss=gnss_to_enu(load_gnss(ctx), ctx.frame, default_sigma_m=cfg.sensors.gnss.default_sigma_m),
        imu=load_imu(ctx), imu_params=cfg.sensors.imu, T_imu_lidar=as_matrix(cfg.sensors.T_imu_lidar),
        lever_arm_imu=np.asarray(cfg.sensors.gnss_lever_arm_m),
    )


def load_json_records(folder: Path) -> list[dict[str, Any]]:
    """Every ``*.json`` record of a stage folder (registration/, loops/), in name order."""
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))] if folder.is_dir() else []


def stage_graph(ctx: SequenceContext, registrations: list[dict[str, Any]],
                loops: list[dict[str, Any]]) -> dict[str, Any]:
    from agloc.graph import optimize

    cfg, out = ctx.city, ctx.work / "graph"
    inputs = graph_inputs(ctx, registrations, loops)
    aerial, loop_edges = inputs.aerial, inputs.loops
    res = optimize(inputs, cfg.processing.graph)
    atomic_save_tum(out / "lidar.tum", res.trajectory)
    at_cam = image_poses(ctx, res, inputs)
    if at_cam is not None:
        atomic_save_tum(out / "lidar_at_camera.tum", at_cam)
    atomic_save_npz(out / "sigmas.npz", position_m=res.sigma_position_m, rotation_deg=res.sigma_rotation_deg)
    summary = {"keyframes": len(res.trajectory), "aerial_factors": len(aerial), "loop_factors": len(loop_edges),
               "rejected_submaps": sum(1 for r in registrations if not r.get("accepted")),
               "iterations": int(res.iterations), "initial_error": float(res.initial_error),
               "final_error": float(res.final_error), "time_s": float(res.time_s),
               "factor_counts": dict(res.factor_counts)}
    atomic_write_json(out / "summary.json", summary)
    return summary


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
    cam = np.load(ctx.work / "ingest" / "camera_stamps.npz")["stamps"]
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
        atomic_save_tum(ctx.work / "graph" / "scans.tum", scans)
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
    lidar = Trajectory.load_tum(ctx.work / "graph" / "lidar.tum", frame="lidar")
    sig = np.load(ctx.work / "graph" / "sigmas.npz")
    at_cam_file = ctx.work / "graph" / "lidar_at_camera.tum"
    if not at_cam_file.is_file():
        raise AglocError(f"{at_cam_file}: no camera frame lies within the optimised trajectory of {ctx.sequence}")
    at_cam = Trajectory.load_tum(at_cam_file, frame="lidar")
    idx = select_image_stamps(at_cam, cfg.processing.packaging.image_spacing_m)
    stamps = at_cam.stamps[idx]
    poses = Trajectory(stamps, at_cam.poses[idx], "lidar")
    sigmas = np.column_stack([np.interp(stamps, lidar.stamps, sig["position_m"]),
                              np.interp(stamps, lidar.stamps, sig["rotation_deg"])])
    gnss_prior = _gnss_prior(ctx, stamps)
    als = np.load(ctx.work / "als" / "als.npz")
    images = _counted(rosbag.iter_images(ctx.bag, cfg.sensors.camera, stamps=list(stamps)), len(stamps), progress,
                      "image")
    summary = package_sequence(release_dir, city=cfg, sequence=ctx.sequence, lidar_poses=poses, sigmas=sigmas,
                               images=images, als_points_enu=als["points_enu"],
                               als_classification=als["classification"], gnss_prior_enu=gnss_prior,
                               # an als.npz of an older build has no such columns: zeros in the patches
                               **{f"als_{name}": als[name] for name in ("intensity", "return_number",
                                                                        "number_of_returns") if name in als.files})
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

    inputs = graph_inputs(ctx, load_json_records(ctx.work / "registration"), load_json_records(ctx.work / "loops"))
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
    atomic_write_json(ctx.work / "graph" / "ablation.json", out)
    return out


# ------------------------------------------------------------------------------------------
# Without an orchestrator


def run_sequence(ctx: SequenceContext, release_dir: Path, progress: ProgressFn = _noop_progress) -> dict[str, Any]:
    """Every stage of one sequence in order, in this process, without Prefect.

    The same stages the ``build_sequence`` flow runs (the flow adds caching, retries, parallel
    registration and artifacts); for scripts, notebooks and tests. Returns per-stage summaries and
    timings.
    """
    timings: dict[str, float] = {}
    out: dict[str, Any] = {"timings": timings}

    def timed(name: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        progress(len(timings) / 9.0, name)
        result = fn()
        timings[name] = time.perf_counter() - t0
        out[name] = result
        return result

    ctx.ensure_generation()
    timed("ingest", lambda: stage_ingest(ctx))
    chosen = timed("tiles", lambda: [(t["id"], fetch_one_tile(ctx, t)) for t in stage_select_tiles(ctx)])
    # the ALS features (their heavy part in a process of their own) while the odometry runs here
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="als") as ex:
        t_als = time.perf_counter()
        als = ex.submit(stage_als, ctx, chosen)
        timed("odometry", lambda: stage_odometry(ctx))
        out["als_features"] = als.result()
        timings["als_features"] = float(out["als_features"].get("time_s", time.perf_counter() - t_als))
    subs = timed("submaps", lambda: stage_submaps(ctx))
    regs = timed("registration", lambda: [register_one_submap(ctx, s) for s in subs])
    loops: list[dict[str, Any]] = []
    if ctx.city.processing.loops.enabled and ctx.city.processing.graph.use_loops:
        by_id = {s["id"]: s for s in subs}
        loops = timed("loops", lambda: check_loops(ctx, subs, [register_one_loop(ctx, by_id[i], by_id[j])
                                                             for i, j in stage_loop_candidates(ctx, subs)]))
        from agloc.loops import clear_cache

        clear_cache()
    timed("graph", lambda: stage_graph(ctx, regs, loops))
    timed("package", lambda: stage_package(ctx, release_dir))
    progress(1.0, "done")
    return out
