"""Prefect flows: a sequence, a city, a release, the synthetic city.

``build_release`` (several cities) and ``build_city`` (one) each produce a complete, verified
release tree: per sequence a ``build_sequence`` subflow (tiles -> bag ingestion -> odometry and
submaps -> per-submap registration, mapped in parallel -> loops -> graph -> packaging), then the
splits, ``release.json``, the manifest and verification, optionally publishing. ``build_synthetic``
simulates the synthetic city when it is missing and builds it against its truth (the nightly
health check). Parameters are paths and plain values so the UI shows and validates them; tasks pass
file paths and small summaries, never large arrays. Relative paths resolve against the working
directory, which a deployment's pull step sets to the repository (``AGLOC_HOME``).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, unmapped
from prefect.context import FlowRunContext
from prefect.futures import as_completed
from prefect.task_runners import ThreadPoolTaskRunner

from agloc import progress as events
from agloc.download import city_fetch_options
from agloc.errors import AglocError
from agloc.loops import clear_cache as clear_loop_cache
from agloc.pipeline import SequenceContext, atomic_write_json, file_sha256
from agloc.preflight import BuildPlan, check_build, remove_partial_release
from agloc.redact import install_log_redaction, redact
from agloc.report import release_summary, release_summary_rows, sequence_report
from agloc.stopping import install_stop_handler
from tasks import frontend, graph, ingest, package
from tasks.artifacts import artifact_key, markdown, progress_reporter, stage_progress, table
from tasks.synthetic import simulate_city
from tasks.tiles import fetch_tile


@contextmanager
def _timed(timings: dict[str, float], scope: str, stage: str) -> Iterator[None]:
    """Time a stage and tell the in-process watchers (the CLI's display) when it starts and ends."""
    events.emit(scope, stage, 0.0, "started")
    t0 = time.perf_counter()
    yield
    timings[stage] = round(time.perf_counter() - t0, 3)
    events.emit(scope, stage, 1.0, f"{timings[stage]:.1f} s")


def _city_name(city_file: str) -> str:
    """The city's name for a run name (the file's stem if it does not load: the flow then says why)."""
    from agloc.config import load_city

    try:
        return load_city(city_file).name
    except AglocError:
        return Path(city_file).stem


def _sequence_run_name() -> str:
    from prefect.runtime import flow_run

    p = flow_run.parameters
    return redact(f"{_city_name(str(p.get('city_file', '?')))}/{p.get('sequence', '?')}")


def _city_run_name() -> str:
    from prefect.runtime import flow_run

    return redact(f"city {_city_name(str(flow_run.parameters.get('city_file', '?')))}")


def _mapped_in_order(futures: list[Any], report: Any, what: str) -> list[Any]:
    """Results of mapped task futures in submission order, reporting progress as each finishes."""
    index = {id(f): k for k, f in enumerate(futures)}
    results: list[Any] = [None] * len(futures)
    report(0.0, f"0/{len(futures)} {what}")
    for done, fut in enumerate(as_completed(futures), start=1):
        results[index[id(fut)]] = fut.result()
        report(done / len(futures), f"{done}/{len(futures)} {what}")
    return results


@flow(name="build-sequence", flow_run_name=_sequence_run_name, log_prints=False)
def build_sequence(city_file: str, sequence: str, work_root: str, release_dir: str,
                   truth_dir: str | None = None) -> dict[str, Any]:
    """Build one sequence into ``release_dir``; returns its summary, per-stage timings and accuracy."""
    install_log_redaction()
    log = get_run_logger()
    ctx = SequenceContext(Path(city_file).resolve(), sequence, Path(work_root).resolve())
    ctx.ensure_generation()
    city = ctx.city
    key = artifact_key(city.name, sequence)
    scope = f"{city.name}/{sequence}"
    timings: dict[str, float] = {}

    with _timed(timings, scope, "ingest"):
        ing = ingest.ingest(ctx, bag=str(ctx.bag))
    initial = str(ctx.work / "ingest" / "initial_lidar.tum")

    with _timed(timings, scope, "tiles"):
        chosen = ingest.select_tiles(ctx, initial)
        table(f"{key}-tiles", chosen, f"ALS tiles selected for {city.name}/{sequence}")
        limits: dict[str, Any] = {k: unmapped(v) for k, v in city_fetch_options(city).items()}
        tile_paths = [f.result() for f in fetch_tile.map(
            url=[t["url"] for t in chosen], sha256=[t.get("sha256") for t in chosen],
            cache_dir=unmapped(str(ctx.tile_cache)), **limits)]
        fetched = [(t["id"], p) for t, p in zip(chosen, tile_paths, strict=True)]
        tile_inputs = [{"kind": "tile", "city": city.name, "id": t["id"], "url": redact(t["url"]),
                        "sha256": t.get("sha256") or file_sha256(p)} for t, p in zip(chosen, tile_paths, strict=True)]

    # ALS features and LiDAR odometry are independent: the ALS task runs on the task runner while the
    # odometry runs here, and registration waits for both
    t_als = time.perf_counter()
    events.emit(scope, "als-features", 0.0, "started")
    als_future = ingest.als_features.submit(ctx, fetched)
    with _timed(timings, scope, "odometry"):
        odo = frontend.odometry(ctx, bag=str(ctx.bag), initial=initial)
    als = als_future.result()
    elapsed = time.perf_counter() - t_als
    events.emit(scope, "als-features", 1.0, "done")
    # the task's own duration (concurrent with the odometry); a cached result reports its first run's
    timings["als_features"] = round(min(float(als.get("time_s", elapsed)), elapsed), 3)
    timings["als_wait"] = round(max(0.0, elapsed - timings["odometry"]), 3)
    features = str(ctx.work / "als" / "features.npz")
    # on the thread runner the registrations share this process's ALS target: prepare it while the
    # submaps are cut (another runner's workers each prepare their own)
    warm = None
    if isinstance(getattr(FlowRunContext.get(), "task_runner", None), ThreadPoolTaskRunner):
        warm = frontend.warm_target.submit(ctx, features)
    with _timed(timings, scope, "submaps"):
        subs = frontend.submaps(ctx, keyframes=str(ctx.work / "odometry" / "keyframes.tum"))

    with _timed(timings, scope, "registration"):
        if warm is not None:
            warm.result()
        regs = _mapped_in_order(
            list(frontend.register_submap.map(ctx=unmapped(ctx), submap=subs, features=unmapped(features))),
            stage_progress(city.name, sequence, "registration", f"MLS->ALS registration of {sequence}"),
            "submaps registered")
    table(f"{key}-registration", [_reg_row(r) for r in regs],
          f"Per-submap MLS->ALS registration of {city.name}/{sequence}")

    with _timed(timings, scope, "loops"):
        loops: list[dict[str, Any]] = []
        if city.processing.loops.enabled and city.processing.graph.use_loops:
            pairs = frontend.loop_candidates(ctx, subs)
            by_id = {s["id"]: s for s in subs}
            loops = _mapped_in_order(
                list(frontend.register_loop.map(ctx=unmapped(ctx), sub_i=[by_id[i] for i, _ in pairs],
                                                sub_j=[by_id[j] for _, j in pairs])),
                stage_progress(city.name, sequence, "loops", f"loop closures of {sequence}"), "loop pairs")
            clear_loop_cache()  # the prepared submaps of the thread runner's loop tasks (bounded LRU)
            loops = frontend.check_loops(ctx, subs, loops)
        table(f"{key}-loops", [{k: v for k, v in lp.items() if k not in ("T_i_j", "information")} for lp in loops]
              or [{"loops": "none found"}], f"Loop closures of {city.name}/{sequence}")

    with _timed(timings, scope, "graph"):
        g = graph.pose_graph(ctx, regs, loops)
    with _timed(timings, scope, "package"):
        pkg = package.package_sequence(ctx, release_dir, trajectory=str(ctx.work / "graph" / "lidar.tum"))

    accuracy = None
    if truth_dir:
        with _timed(timings, scope, "evaluate"):
            seq_dir = Path(release_dir) / city.name / sequence
            accuracy = package.evaluate_against_truth(ctx, str(seq_dir), truth_dir)
    atomic_write_json(ctx.work / "timings.json", timings)
    report = sequence_report(city.name, sequence, ing, als, odo, regs, loops, g, pkg, accuracy, timings)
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


def _build_release(plan: BuildPlan, city_files: list[str], *, publish_to: str | None, endpoint_url: str | None,
                   create_bucket: bool, runner: str, workers: int | None,
                   dask_address: str | None) -> dict[str, Any]:
    """Every sequence of every city as a subflow, then the release files, verification, the summary
    artifact and publishing. A failure removes the release folder this build created (the work
    folder keeps every finished stage for the next run)."""
    from agloc.package import write_splits

    log = get_run_logger()
    release_dir = plan.release_dir
    existed_before = release_dir.exists()
    t0 = time.perf_counter()
    try:
        seq_flow = build_sequence.with_options(task_runner=task_runner(runner, workers=workers,
                                                                       dask_address=dask_address))
        results: list[dict[str, Any]] = []
        inputs: list[dict[str, Any]] = []
        for cf, city in zip(city_files, plan.cities, strict=True):
            truth = plan.truth_dirs.get(city.name)
            city_results = [seq_flow(cf, s.name, str(plan.work_root), str(release_dir), truth)
                            for s in city.sequences]
            results += city_results
            seen = {(i["city"], i.get("id")) for i in inputs}
            inputs += [t for r in city_results for t in r["tiles"] if (t["city"], t["id"]) not in seen]
            for s, bag in zip(city.sequences, [Path(city.resolve(s.bag)) for s in city.sequences], strict=True):
                inputs.append({"kind": "bag", "city": city.name, "sequence": s.name, "path": bag.name,
                               "sha256": file_sha256(bag)})
        write_splits(release_dir, [(c, s) for c in plan.cities for s in c.sequences],
                     plan.cities[0].processing.splits)
        accuracy = {f"{r['city']}/{r['sequence']}": r["accuracy"] for r in results if r.get("accuracy")}
        package.write_release(str(release_dir), plan.version, city_files, [r["package"] for r in results], inputs,
                              accuracy or None)
        report = package.verify_release(str(release_dir))
    except BaseException:
        remove_partial_release(release_dir, existed_before)
        raise
    manifest_sha = file_sha256(release_dir / "MANIFEST.sha256")
    published = (package.publish_release(str(release_dir), publish_to, endpoint_url, create_bucket=create_bucket)
                 if publish_to else None)
    key = artifact_key("release", plan.version)
    table(f"{key}-sequences", release_summary_rows(results), f"Sequences of release {plan.version}")
    markdown(f"{key}-summary", release_summary(plan.version, release_dir, results, manifest_sha, report, published),
             f"Summary of release {plan.version}")
    log.info("release %s written to %s in %.1f s (manifest sha256 %s)", plan.version, release_dir,
             time.perf_counter() - t0, manifest_sha)
    return {"release": str(release_dir), "version": plan.version, "manifest_sha256": manifest_sha, "verify": report,
            "published": published, "sequences": results}


def _preflight(city_files: list[str], out_root: str, version: str | None, work_root: str,
               truth_dirs: dict[str, str] | None, publish_to: str | None = None,
               endpoint_url: str | None = None) -> tuple[BuildPlan, list[str]]:
    install_log_redaction()
    install_stop_handler()  # main thread only: a worker's flow-run process stops on its SIGTERM
    files = [str(Path(f).resolve()) for f in city_files]
    bar = progress_reporter(artifact_key("preflight", *[Path(f).stem for f in files]), "checking the inputs")
    plan = check_build(files, out_root=out_root, version=version, work_root=work_root, truth_dirs=truth_dirs,
                       publish_to=publish_to, endpoint_url=endpoint_url)
    bar(1.0, f"{len(plan.cities)} city file(s), {len(plan.bags)} bag(s), tile indexes: ok")
    return plan, files


@flow(name="build-release", flow_run_name="agloc-{version}")
def build_release(city_files: list[str], version: str, out_root: str, work_root: str,
                  truth_dirs: dict[str, str] | None = None, publish_to: str | None = None,
                  endpoint_url: str | None = None, runner: str = "thread", workers: int | None = None,
                  dask_address: str | None = None, create_bucket: bool = False) -> dict[str, Any]:
    """All cities -> the versioned release tree (manifest, STAC, splits) -> verified -> published."""
    plan, files = _preflight(city_files, out_root, version, work_root, truth_dirs, publish_to, endpoint_url)
    return _build_release(plan, files, publish_to=publish_to, endpoint_url=endpoint_url, create_bucket=create_bucket,
                          runner=runner, workers=workers, dask_address=dask_address)


def dated_folder(out_root: str, now: datetime | None = None) -> str:
    """``out_root/YYYYmmddTHHMMSSZ``: a scheduled build's own folder, so tonight's release never
    collides with last night's (releases are immutable)."""
    stamp = (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")
    return str(Path(out_root) / stamp)


@flow(name="build-city", flow_run_name=_city_run_name)
def build_city(city_file: str, out_root: str, work_root: str, version: str | None = None,
               truth_dir: str | None = None, runner: str = "thread", workers: int | None = None,
               dask_address: str | None = None, dated: bool = False, publish_to: str | None = None,
               endpoint_url: str | None = None, create_bucket: bool = False) -> dict[str, Any]:
    """One city's sequences as a complete, verified release ``out_root/agloc-VERSION`` (version: the
    city file's by default; ``dated`` puts it under a timestamped folder, as the schedules do)."""
    from agloc.config import load_city

    root = dated_folder(out_root) if dated else out_root
    truth = {load_city(city_file).name: truth_dir} if truth_dir else None
    plan, files = _preflight([city_file], root, version, work_root, truth, publish_to, endpoint_url)
    return _build_release(plan, files, publish_to=publish_to, endpoint_url=endpoint_url, create_bucket=create_bucket,
                          runner=runner, workers=workers, dask_address=dask_address)


@flow(name="build-synthetic", flow_run_name="synthetic {length_m} m seed {seed}")
def build_synthetic(synthetic_dir: str = "data/synthetic", out_root: str = "data/releases/nightly",
                    work_root: str = "data/work", length_m: float = 600.0, seed: int = 0, profile: str = "urbannav",
                    version: str | None = None, dated: bool = True, runner: str = "thread",
                    workers: int | None = None, simulation: dict[str, Any] | None = None) -> dict[str, Any]:
    """The synthetic city end to end: simulated into ``synthetic_dir`` when it is not there yet, then
    built and scored against its truth. Its accuracy is the pipeline's nightly health check.
    ``simulation``: further options of ``agloc.synthetic.simulate`` (e.g. ``camera_rate_hz``)."""
    city_file = simulate_city(synthetic_dir, length_m=length_m, seed=seed, profile=profile, options=simulation)
    return build_city(city_file, out_root, work_root, version=version, truth_dir=str(Path(synthetic_dir) / "truth"),
                      runner=runner, workers=workers, dated=dated)
