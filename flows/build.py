"""Prefect flows: a sequence, a city, a release.

``build_release`` -> per city ``build_city`` -> per sequence ``build_sequence`` (a subflow each):
tiles -> bag ingestion -> odometry and submaps -> per-submap registration (mapped in parallel) ->
loops -> graph -> packaging. Parameters are paths and plain values so the UI shows and validates them;
tasks pass file paths and small summaries, never large arrays.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, unmapped
from prefect.context import FlowRunContext
from prefect.task_runners import ThreadPoolTaskRunner

from agloc.loops import clear_cache as clear_loop_cache
from agloc.pipeline import SequenceContext, atomic_write_json, file_sha256
from agloc.redact import install_log_redaction, redact
from tasks import frontend, graph, ingest, package
from tasks.artifacts import artifact_key, markdown, table
from tasks.tiles import fetch_tile


@contextmanager
def _timed(timings: dict[str, float], stage: str):  # noqa: ANN202
    t0 = time.perf_counter()
    yield
    timings[stage] = round(time.perf_counter() - t0, 3)


@flow(name="build-sequence", flow_run_name="{city_file}:{sequence}", log_prints=False)
def build_sequence(city_file: str, sequence: str, work_root: str, release_dir: str,
                   truth_dir: str | None = None) -> dict[str, Any]:
    """Build one sequence into ``release_dir``; returns its summary, per-stage timings and accuracy."""
    install_log_redaction()
    log = get_run_logger()
    ctx = SequenceContext(Path(city_file).resolve(), sequence, Path(work_root).resolve())
    ctx.ensure_generation()
    city = ctx.city
    key = artifact_key(city.name, sequence)
    timings: dict[str, float] = {}

    with _timed(timings, "ingest"):
        ing = ingest.ingest(ctx, bag=str(ctx.bag))
    initial = str(ctx.work / "ingest" / "initial_lidar.tum")

    with _timed(timings, "tiles"):
        chosen = ingest.select_tiles(ctx, initial)
        table(f"{key}-tiles", chosen, f"ALS tiles selected for {city.name}/{sequence}")
        tile_paths = [f.result() for f in fetch_tile.map(
            url=[t["url"] for t in chosen], sha256=[t.get("sha256") for t in chosen],
            cache_dir=unmapped(str(ctx.tile_cache)), allowed_schemes=unmapped(list(city.als.allowed_schemes)),
            max_bytes=unmapped(city.als.max_tile_bytes), s3_endpoint_url=unmapped(city.als.s3_endpoint_url),
            retries=unmapped(city.als.retries))]
        fetched = [(t["id"], p) for t, p in zip(chosen, tile_paths, strict=True)]
        tile_inputs = [{"kind": "tile", "city": city.name, "id": t["id"], "url": redact(t["url"]),
                        "sha256": t.get("sha256") or file_sha256(p)} for t, p in zip(chosen, tile_paths, strict=True)]

    # ALS features and LiDAR odometry are independent: the ALS task runs on the task runner while the
    # odometry runs here, and registration waits for both
    t_als = time.perf_counter()
    als_future = ingest.als_features.submit(ctx, fetched)
    with _timed(timings, "odometry"):
        odo = frontend.odometry(ctx, bag=str(ctx.bag), initial=initial)
    als = als_future.result()
    elapsed = time.perf_counter() - t_als
    # the task's own duration (concurrent with the odometry); a cached result reports its first run's
    timings["als_features"] = round(min(float(als.get("time_s", elapsed)), elapsed), 3)
    timings["als_wait"] = round(max(0.0, elapsed - timings["odometry"]), 3)
    features = str(ctx.work / "als" / "features.npz")
    # on the thread runner the registrations share this process's ALS target: prepare it while the
    # submaps are cut (another runner's workers each prepare their own)
    warm = None
    if isinstance(getattr(FlowRunContext.get(), "task_runner", None), ThreadPoolTaskRunner):
        warm = frontend.warm_target.submit(ctx, features)
    with _timed(timings, "submaps"):
        subs = frontend.submaps(ctx, keyframes=str(ctx.work / "odometry" / "keyframes.tum"))

    with _timed(timings, "registration"):
        if warm is not None:
            warm.result()
        regs = [f.result() for f in frontend.register_submap.map(ctx=unmapped(ctx), submap=subs,
                                                                  features=unmapped(features))]
    table(f"{key}-registration", [_reg_row(r) for r in regs],
          f"Per-submap MLS->ALS registration of {city.name}/{sequence}")

    with _timed(timings, "loops"):
        loops: list[dict[str, Any]] = []
        if city.processing.loops.enabled and city.processing.graph.use_loops:
            pairs = frontend.loop_candidates(ctx, subs)
            by_id = {s["id"]: s for s in subs}
            loops = [f.result() for f in frontend.register_loop.map(
                ctx=unmapped(ctx), sub_i=[by_id[i] for i, _ in pairs], sub_j=[by_id[j] for _, j in pairs])]
            clear_loop_cache()  # the prepared submaps of the thread runner's loop tasks (bounded LRU)
            loops = frontend.check_loops(ctx, subs, loops)
        table(f"{key}-loops", [{k: v for k, v in lp.items() if k not in ("T_i_j", "information")} for lp in loops]
              or [{"loops": "none found"}], f"Loop closures of {city.name}/{sequence}")

    with _timed(timings, "graph"):
        g = graph.pose_graph(ctx, regs, loops)
    with _timed(timings, "package"):
        pkg = package.package_sequence(ctx, release_dir, trajectory=str(ctx.work / "graph" / "lidar.tum"))

    accuracy = None
    if truth_dir:
        with _timed(timings, "evaluate"):
            seq_dir = Path(release_dir) / city.name / sequence
            accuracy = package.evaluate_against_truth(ctx, str(seq_dir), truth_dir)
    atomic_write_json(ctx.work / "timings.json", timings)
    report = _report(city.name, sequence, ing, als, odo, regs, loops, g, pkg, accuracy, timings)
    markdown(f"{key}-report", report, f"Build report of {city.name}/{sequence}")
    log.info("built %s/%s in %.1f s", city.name, sequence, sum(timings.values()))
    return {"city": city.name, "sequence": sequence, "package": pkg, "accuracy": accuracy, "timings": timings,
            "tiles": tile_inputs,
            "graph": g, "registration": {"submaps": len(regs), "accepted": sum(r["accepted"] for r in regs)}}


def _reg_row(r: dict[str, Any]) -> dict[str, Any]:
    return {"submap": r["submap"], "accepted": r["accepted"], "reason": r.get("reason", ""),
            "rmse_m": round(float(r.get("rmse_m", float("nan"))), 4),
            "inlier_ratio": round(float(r.get("inlier_ratio", float("nan"))), 3),
            "degenerate": r.get("degenerate", False), "weak": ",".join(r.get("weak_directions", []))}


def _report(city: str, sequence: str, ing: dict, als: dict, odo: dict, regs: list, loops: list, g: dict,
            pkg: dict, accuracy: dict | None, timings: dict[str, float]) -> str:
    lines = [f"# {city} / {sequence}", "",
             f"- bag: {ing['length_m']:.0f} m, {ing['camera_frames']} camera frames, "
             f"{ing['gnss_fixes']} GNSS fixes ({ing['gnss_no_fix']} NO_FIX dropped)",
             f"- ALS: {als['tiles']} tiles, {als['points']} points, {als['facade_points']} completed façade points",
             f"- odometry: {odo['keyframes']} keyframes",
             f"- registration: {sum(r['accepted'] for r in regs)}/{len(regs)} submaps accepted",
             f"- loops: {sum(lp['accepted'] for lp in loops)}/{len(loops)} accepted",
             f"- graph: {g['iterations']} LM iterations, error {g['initial_error']:.4g} -> {g['final_error']:.4g}",
             f"- released: {pkg.get('n_images')} images, {pkg.get('n_patches')} ALS patches, "
             f"{pkg.get('n_pairs')} image-ALS pairs", ""]
    if accuracy:
        lines += ["## Accuracy against the reference", "", "| metric | mean | median | max | rmse |",
                  "|---|---|---|---|---|"]
        for name in ("position_error_m", "rotation_error_deg"):
            m = accuracy.get(name, {})
            lines.append(f"| {name} | {m.get('mean', float('nan')):.4f} | {m.get('median', float('nan')):.4f} | "
                         f"{m.get('max', float('nan')):.4f} | {m.get('rmse', float('nan')):.4f} |")
        cp = accuracy.get("checkpoint_error_m")
        if cp:
            lines.append(f"\nCheckpoint error (m): avg {cp['avg']:.3f}, min {cp['min']:.3f}, max {cp['max']:.3f}")
        for png in accuracy.get("plots", []):
            lines.append(f"\n![{Path(png).stem}]({Path(png).as_uri()})")
    lines += ["", "## Stage timings (s)", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in timings.items()]
    return "\n".join(lines)


def task_runner(kind: str = "thread", *, workers: int | None = None, dask_address: str | None = None) -> Any:
    """The task runner for the per-submap work: threads (default; small_gicp releases the GIL), processes,
    or an existing Dask cluster (``prefect-dask``, the ``dask`` extra)."""
    import os

    from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner

    # Bounded by default: every registration holds its submap and work arrays in memory.
    workers = workers or os.cpu_count() or 2
    if kind == "thread":
        return ThreadPoolTaskRunner(max_workers=workers)
    if kind == "process":
        return ProcessPoolTaskRunner(max_workers=workers)
    if kind == "dask":
        try:
            from prefect_dask import DaskTaskRunner
        except ImportError as exc:
            from agloc.errors import ConfigError

            raise ConfigError("runner 'dask' needs the dask extra: pip install 'agloc[dask]'") from exc
        return DaskTaskRunner(address=dask_address) if dask_address else DaskTaskRunner(
            cluster_kwargs={"n_workers": workers or 2, "threads_per_worker": 1})
    from agloc.errors import ConfigError

    raise ConfigError(f"unknown task runner {kind!r}: use thread, process or dask")


@flow(name="build-city", flow_run_name="{city_file}")
def build_city(city_file: str, work_root: str, release_dir: str, truth_dir: str | None = None,
               runner: str = "thread", workers: int | None = None,
               dask_address: str | None = None) -> list[dict[str, Any]]:
    """Every sequence of a city, one subflow each, on the chosen task runner."""
    from agloc.config import load_city

    city = load_city(city_file)
    seq_flow = build_sequence.with_options(task_runner=task_runner(runner, workers=workers,
                                                                   dask_address=dask_address))
    return [seq_flow(city_file, s.name, work_root, release_dir, truth_dir) for s in city.sequences]


@flow(name="build-release", flow_run_name="agloc-{version}")
def build_release(city_files: list[str], version: str, out_root: str, work_root: str,
                  truth_dirs: dict[str, str] | None = None, publish_to: str | None = None,
                  endpoint_url: str | None = None, runner: str = "thread", workers: int | None = None,
                  dask_address: str | None = None) -> dict[str, Any]:
    """All cities -> the versioned release tree (manifest, STAC, splits) -> verified -> published."""
    install_log_redaction()
    from agloc.config import load_city
    from agloc.package import write_splits

    log = get_run_logger()
    release_dir = Path(out_root).resolve() / f"agloc-{version}"
    if (release_dir / "release.json").exists():
        from agloc.errors import ReleaseError

        raise ReleaseError(f"{release_dir}: release {version} already exists and releases are immutable; "
                           "choose a new version")
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    inputs: list[dict[str, Any]] = []
    for cf in city_files:
        city = load_city(cf)
        truth = (truth_dirs or {}).get(city.name)
        city_results = build_city(str(Path(cf).resolve()), work_root, str(release_dir), truth, runner, workers,
                                  dask_address)
        results += city_results
        seen = {(i["city"], i.get("id")) for i in inputs}
        inputs += [t for r in city_results for t in r["tiles"] if (t["city"], t["id"]) not in seen]
        for s in city.sequences:
            bag = Path(city.resolve(s.bag))
            inputs.append({"kind": "bag", "city": city.name, "sequence": s.name, "path": bag.name,
                           "sha256": file_sha256(bag)})
    cities = [load_city(cf) for cf in city_files]
    write_splits(release_dir, [(c, s) for c in cities for s in c.sequences], cities[0].processing.splits)
    accuracy = {f"{r['city']}/{r['sequence']}": r["accuracy"] for r in results if r.get("accuracy")}
    package.write_release(str(release_dir), version, [str(Path(c).resolve()) for c in city_files],
                          [r["package"] for r in results], inputs, accuracy or None)
    report = package.verify_release(str(release_dir))
    published = package.publish_release(str(release_dir), publish_to, endpoint_url) if publish_to else None
    log.info("release %s written to %s in %.1f s", version, release_dir, time.perf_counter() - t0)
    return {"release": str(release_dir), "verify": report, "published": published, "sequences": results}
