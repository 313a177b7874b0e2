"""Prefect flows: a sequence, a city, a release, the synthetic city.

``build_release`` (several cities) and ``build_city`` (one) each produce a complete, verified
release tree: per sequence a ``build_sequence`` subflow (tiles -> bag ingestion -> odometry and
submaps -> per-submap registration, mapped in parallel -> loops -> graph -> packaging), then the
splits, ``release.json``, the manifest and verification, optionally publishing. The sequences'
subflows run at once, up to ``max_parallel_sequences`` of them (:func:`sequence_limit`): each is
called from a task of the release flow's task runner (Prefect 3 cannot submit a subflow itself),
so its logs, artifacts and task runs stay its own. Every piece of work of the outer flows runs on
that task runner too, never in the flow's own thread, where a cancel or a SIGTERM lands (a task
run there would be recorded as crashed, with an ERROR). ``build_synthetic``
simulates the synthetic city when it is missing and builds it against its truth (the nightly
health check). The stages of a sequence and their order are declared once in ``agloc.build.stages``;
``PrefectRunner`` runs each as a task. Parameters are paths and plain values so the UI shows and validates them; tasks pass
file paths and small summaries, never large arrays. Relative paths resolve against the working
directory, which a deployment's pull step sets to the repository (``AGLOC_HOME``).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task, unmapped
from prefect.cache_policies import NO_CACHE
from prefect.futures import PrefectFuture, as_completed
from prefect.task_runners import ThreadPoolTaskRunner

from agloc.build.context import SequenceContext
from agloc.build.pipeline import run_sequence_stages
from agloc.build.preflight import BuildPlan, check_build, remove_partial_release
from agloc.build.stages import STAGES, missing_outputs
from agloc.build.summaries import ReleaseResult, SequenceResult
from agloc.build.work import WorkRoot
from agloc.errors import AglocError
from agloc.io.digest import sha256_file as file_sha256
from agloc.redact import install_log_redaction, redact
from agloc.release.report import (
    loop_rows,
    registration_rows,
    release_summary,
    release_summary_rows,
    sequence_report,
    tile_rows,
)
from agloc.release.tree import release_inputs, tile_inputs
from agloc.types import JsonObject
from flows.operations import end_nested_runs, notify_failed_run
from flows.task_runners import StopAwareThreadPoolTaskRunner
from tasks import package
from tasks.artifacts import artifact_key, markdown, progress_reporter, stage_progress, table
from tasks.stages import stage_tasks
from tasks.stopping import quiet_when_stopped
from tasks.synthetic import simulate_city

StageKwargs = dict[str, Any]
"""A stage's keyword arguments (each stage's own types: the context, records, paths)."""

OUTER_THREADS = 64
"""Threads of the outer flows' task runner: more than any sequence limit needs (they are started on
demand); what runs at once is bounded by :func:`sequence_limit`, not by this."""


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


SIDE_THREADS = 4
"""Threads of :meth:`PrefectRunner._side_runner`: the tiles of a city download on up to this many at once (the
``agloc-tile-download`` tag's limit bounds them across builds, ``tasks/tiles.py``)."""


class PrefectRunner:
    """The stages of ``agloc.build.stages`` as Prefect tasks: ``call`` runs a task in the flow (waiting for
    the tasks its stage is declared to need, so the UI draws the real graph), ``submit`` and ``map``
    on the flow's task runner, mapped stages reporting progress as each item finishes."""

    def __init__(self, ctx: SequenceContext, spare_children: int = 0) -> None:
        self.ctx = ctx
        self.spare_children = spare_children
        """Child processes ``run_sequence_stages`` starts before the ingest (``agloc.build.child.prestart``):
        on a thread task runner a chunk per thread and the ALS features; 0 where tasks run elsewhere."""
        self.done: dict[str, list[Any]] = {}
        self.reused: dict[str, bool | str] = {}
        """Per stage: its result came from the cache of an earlier run (Prefect state "Cached", outputs
        still there); mapped stages as "cached/items". What ``agloc build``'s stage table shows."""
        self._ran_again: dict[str, int] = {}
        self.tasks = stage_tasks()  # every declared stage's task (agloc.build.stages, tasks/stages.py)
        self._side: StopAwareThreadPoolTaskRunner | None = None
        self._side_lock = threading.Lock()
        self._branch = threading.local()  # .active: this thread runs a branch of :meth:`beside`

    def _after(self, stage: str) -> list[Any]:
        return [h for name in STAGES[stage].after for h in self.done.get(name, [])]

    def _again_if_gone(self, stage: str, args: tuple[Any, ...], kwargs: StageKwargs, result: Any) -> Any:
        """A cached result whose output files were deleted since is computed again."""
        ctx = args[0] if args and isinstance(args[0], SequenceContext) else kwargs.get("ctx")
        if ctx is None:
            return result
        rest = args[1:] if args and args[0] is ctx else args
        gone = missing_outputs(stage, ctx, *rest, **{k: v for k, v in kwargs.items() if k != "ctx"})
        if not gone:
            return result
        get_run_logger().warning("%s: cached, but %s is gone: running it again", stage, gone[0])
        self._ran_again[stage] = self._ran_again.get(stage, 0) + 1
        return self.tasks[stage].with_options(refresh_cache=True).submit(*args, **kwargs).result()

    def _checked(self, stage: str, args: tuple[Any, ...], kwargs: StageKwargs, result: Any,
                 state: Any) -> tuple[Any, bool]:
        """``_again_if_gone``'s result, and whether it was reused: cached and not computed again."""
        before = self._ran_again.get(stage, 0)
        result = self._again_if_gone(stage, args, kwargs, result)
        return result, state.name == "Cached" and self._ran_again.get(stage, 0) == before

    def call(self, stage: str, *args: Any, **kwargs: Any) -> Any:
        # on the task runner too, not in this thread: a cancel or a SIGTERM lands in the main thread,
        # which then only waits (a task run in it would be recorded as crashed, with an ERROR)
        side = self._side_runner() if self._in_branch() else None
        if side is None:
            fut = self.tasks[stage].submit(*args, wait_for=self._after(stage), **kwargs)
        else:
            fut = self._side_submit(side, stage, args, kwargs)
        self.done[stage] = [fut]
        value = fut.result()
        result, self.reused[stage] = self._checked(stage, args, kwargs, value, fut.state)
        return result

    def _side_submit(self, side: StopAwareThreadPoolTaskRunner, stage: str, args: tuple[Any, ...],
                     kwargs: StageKwargs) -> PrefectFuture[Any]:
        from prefect.utilities.callables import get_call_parameters

        task_ = self.tasks[stage]
        return side.submit(task_, get_call_parameters(task_.fn, args, kwargs), self._after(stage))

    def _in_branch(self) -> bool:
        return bool(getattr(self._branch, "active", False))

    def beside(self, branch: Callable[[], Any]) -> Any:
        """``branch()`` on a thread of its own (the flow run's context copied into it), its stages on the side
        runner's threads (:meth:`_side_runner`): the flow's own threads are taken by the odometry chunks,
        behind which the tile downloads would wait. On another task runner its stages are the cluster's
        tasks, as any other."""
        import contextvars

        context = contextvars.copy_context()
        box: dict[str, Any] = {}

        def run() -> None:
            self._branch.active = True
            try:
                box["value"] = context.run(branch)
            except BaseException as exc:  # noqa: BLE001 - handed to the caller, who raises it
                box["error"] = exc

        thread = threading.Thread(target=run, name="agloc-beside", daemon=True)
        thread.start()

        class _Joined:
            def result(self) -> Any:
                thread.join()
                if "error" in box:
                    raise box["error"]
                return box["value"]

        return _Joined()

    def submit(self, stage: str, *args: Any, **kwargs: Any) -> Any:
        side = self._side_runner()
        if side is None:
            fut = self.tasks[stage].submit(*args, wait_for=self._after(stage), **kwargs)
        else:
            fut = self._side_submit(side, stage, args, kwargs)
        self.done[stage] = [fut]
        runner = self

        class _Checked:
            def result(self) -> Any:
                value = fut.result()  # the future's state is final from here
                value, runner.reused[stage] = runner._checked(stage, args, kwargs, value, fut.state)
                return value

        return _Checked()

    def _side_runner(self) -> StopAwareThreadPoolTaskRunner | None:
        """Threads of their own (``SIDE_THREADS``) for the stages that run beside others (the tiles' downloads
        and the ALS features beside the odometry chunks) when the flow runs on threads: on the flow's
        ``workers`` threads the features held one, and an odometry chunk waited for it (1 km city: chunk 1
        started 10 s late, and the last chunk ran alone for 10 s). Their work is I/O or runs in a child
        process of its own anyway. None on another task runner (on Dask the stage is a task of the
        cluster's, as any other)."""
        from prefect.context import FlowRunContext

        ctx = FlowRunContext.get()
        if ctx is None or not isinstance(ctx.task_runner, ThreadPoolTaskRunner):
            return None
        with self._side_lock:
            if self._side is None:
                self._side = StopAwareThreadPoolTaskRunner(max_workers=SIDE_THREADS).__enter__()
            return self._side

    def close(self, exc: BaseException | None = None) -> None:
        """Let the side thread go (:meth:`_side_runner`); ``exc``: what ends the sequence, if it fails or
        is stopped (a stopped build then does not wait for the side stage, as for the flow's own)."""
        if self._side is not None:
            side, self._side = self._side, None
            side.__exit__(type(exc) if exc is not None else None, exc, exc.__traceback__ if exc else None)

    def map(self, stage: str, mapped: dict[str, list[Any]], fixed: StageKwargs, what: str) -> list[Any]:
        results = self._map(stage, mapped, fixed, what)
        n_reused = 0
        for k, (res, fut) in enumerate(zip(results, self.done[stage], strict=True)):
            # an item's record deleted since it was cached: run it again
            item = {name: values[k] for name, values in mapped.items()}
            results[k], reused = self._checked(stage, (), {**fixed, **item}, res, fut.state)
            n_reused += reused
        self.reused[stage] = f"{n_reused}/{len(results)}"
        return results

    def _map(self, stage: str, mapped: dict[str, list[Any]], fixed: StageKwargs, what: str) -> list[Any]:
        side = self._side_runner() if self._in_branch() else None
        if side is None:
            params: StageKwargs = {**mapped, **{k: unmapped(v) for k, v in fixed.items()}}
            futures = list(self.tasks[stage].map(**params, wait_for=self._after(stage)))
        else:
            n = len(next(iter(mapped.values()))) if mapped else 0
            futures = [self._side_submit(side, stage, (), {**fixed, **{k: v[i] for k, v in mapped.items()}})
                       for i in range(n)]
        self.done[stage] = futures
        name = STAGES[stage].tally  # the progress of a mapped stage's finished items, where declared
        report = (stage_progress(self.ctx.city.name, self.ctx.sequence, name, f"{what}: {self.ctx.sequence}")
                  if name else None)
        index = {id(f): k for k, f in enumerate(futures)}
        results: list[Any] = [None] * len(futures)
        if report is not None:
            report(0.0 if futures else 1.0, f"0/{len(futures)} {what}")
        for n, fut in enumerate(as_completed(futures), start=1):
            results[index[id(fut)]] = fut.result()
            if report is not None:
                report(n / len(futures), f"{n}/{len(futures)} {what}")
        return results


@flow(name="build-sequence", flow_run_name=_sequence_run_name, log_prints=False)
def build_sequence(city_file: str, sequence: str, work_root: str, release_dir: str,
                   truth_dir: str | None = None) -> SequenceResult:
    """Build one sequence into ``release_dir`` (the stage graph of ``agloc.build.stages``); returns its
    summary, per-stage timings and accuracy."""
    install_log_redaction()
    log = get_run_logger()
    ctx = SequenceContext(Path(city_file).resolve(), sequence, Path(work_root).resolve())
    runner = PrefectRunner(ctx, spare_children=_task_runner_spares())
    try:
        b = run_sequence_stages(ctx, Path(release_dir), runner, truth_dir)
    except BaseException as exc:
        runner.close(exc)
        raise
    runner.close()
    city = ctx.city.name
    key = artifact_key(city, sequence)
    table(f"{key}-tiles", tile_rows(b.tiles), f"ALS tiles selected for {city}/{sequence}")
    table(f"{key}-registration", registration_rows(b.registrations),
          f"Per-submap MLS->ALS registration of {city}/{sequence}")
    table(f"{key}-loops", loop_rows(b.loops) or [{"loops": "none found"}], f"Loop closures of {city}/{sequence}")
    report = sequence_report(city, sequence, b.ingest, b.als, b.odometry, b.registrations, b.loops, b.graph,
                             b.package, b.accuracy, b.timings)
    markdown(f"{key}-report", report, f"Build report of {city}/{sequence}")
    log.info("built %s/%s in %.1f s", city, sequence, sum(b.timings.values()))
    return SequenceResult(city=city, sequence=sequence, package=b.package, accuracy=b.accuracy, timings=b.timings,
                          tiles=tile_inputs(city, b.tiles, b.tile_paths), graph=b.graph,
                          submaps=len(b.registrations), accepted_submaps=sum(r.accepted for r in b.registrations),
                          reused=runner.reused)


def _task_runner_spares() -> int:
    """This flow run's task runner's threads plus one when it is a thread pool (the odometry chunks and the
    ALS features then run in child processes of this process), else 0 (processes or Dask: elsewhere)."""
    from prefect.context import FlowRunContext
    from prefect.task_runners import ThreadPoolTaskRunner

    fr = FlowRunContext.get()
    tr = fr.task_runner if fr is not None else None
    return int(getattr(tr, "_max_workers", 1) or 1) + 1 if isinstance(tr, ThreadPoolTaskRunner) else 0


def task_runner(kind: str = "thread", *, workers: int | None = None, dask_address: str | None = None) -> Any:
    """The task runner for the per-submap work: threads (default; small_gicp and Open3D hold the GIL for a
    whole call, so a thread's registration runs its parallel part on ``num_threads`` of small_gicp's own
    threads, and the odometry chunks and ALS features run in child processes), processes,
    or an existing Dask cluster (``prefect-dask``, the ``dask`` extra). The threads are
    :class:`~flows.task_runners.StopAwareThreadPoolTaskRunner`'s: a cancelled or stopped run does not
    wait for the stages it stops."""
    import os

    from prefect.task_runners import ProcessPoolTaskRunner

    # Bounded by default: every registration holds its submap and work arrays in memory.
    workers = workers or os.cpu_count() or 2
    if kind == "thread":
        return StopAwareThreadPoolTaskRunner(max_workers=workers)
    if kind == "process":
        return ProcessPoolTaskRunner(max_workers=workers)
    if kind == "dask":
        try:
            from prefect_dask import DaskTaskRunner
        except ImportError as exc:
            from agloc.errors import ConfigError

            raise ConfigError("runner 'dask' needs the dask extra: pip install 'agloc[pipeline,dask]'") from exc
        return DaskTaskRunner(address=dask_address) if dask_address else DaskTaskRunner(
            cluster_kwargs={"n_workers": workers or 2, "threads_per_worker": 1})
    from agloc.errors import ConfigError

    raise ConfigError(f"unknown task runner {kind!r}: use thread, process or dask")


@dataclass(frozen=True)
class SequenceJob:
    """One sequence's subflow call: its city file, names and folders (plain values, Prefect parameters)."""

    city_file: str
    city: str
    sequence: str
    work_root: str
    release_dir: str
    truth_dir: str | None = None


@dataclass(frozen=True)
class SequenceRunner:
    """The task runner each sequence's subflow gets (:func:`task_runner`'s arguments)."""

    kind: str = "thread"
    workers: int | None = None
    dask_address: str | None = None


def sequence_limit(requested: int | None, runner: str, dask_address: str | None, n_sequences: int) -> int:
    """How many sequences' subflows run at once: ``requested`` (at least 1, at most the sequences), or
    by default all of them on an existing Dask cluster (its workers bound the work, and on W workers a
    release then takes about its longest sequence) and one elsewhere: on one machine a sequence's
    stages already keep every core busy (odometry chunks, registrations and the ALS features on
    ``workers`` threads), and each sequence at once adds its ALS feature worker process and its
    prepared ALS windows to the memory."""
    if requested is not None:
        if requested < 1:
            raise AglocError(f"max_parallel_sequences must be 1 or more, not {requested}: it bounds how many "
                             "sequences build at once (--parallel-sequences)")
        return max(1, min(requested, n_sequences))
    return max(1, n_sequences) if runner == "dask" and dask_address else 1


def results_storage(work_root: str | Path) -> Path | None:
    """Where a sequence's stage results persist: ``WORK/prefect-results`` (:class:`agloc.build.work.WorkRoot`),
    beside the work files they point to, unless the operator chose a place (``PREFECT_LOCAL_STORAGE_PATH``,
    as ``agloc build`` and the worker image set it, or a default storage block); None then.

    Why: a deployment run's flow-run process would otherwise keep them in its own Prefect home, so a
    fresh worker, another host or a Dask worker elsewhere would find the work files but none of the
    cached results, and redo every stage of an unchanged sequence (an incremental release included)."""
    from prefect.settings import get_current_settings

    if os.environ.get("PREFECT_LOCAL_STORAGE_PATH") or get_current_settings().results.default_storage_block:
        return None
    return WorkRoot(Path(work_root).resolve()).prefect_results  # Prefect makes a local file system of a Path


def _sequence_flow(runner: SequenceRunner, work_root: str) -> Any:
    """``build_sequence`` on the runner's task runner, its results in :func:`results_storage`."""
    seq_flow = build_sequence.with_options(task_runner=task_runner(runner.kind, workers=runner.workers,
                                                                   dask_address=runner.dask_address))
    storage = results_storage(work_root)
    return seq_flow if storage is None else seq_flow.with_options(result_storage=storage)


@task(name="sequence", task_run_name="sequence {job.city}/{job.sequence}", cache_policy=NO_CACHE,
      persist_result=False)
@quiet_when_stopped
def build_sequence_task(job: SequenceJob, runner: SequenceRunner) -> SequenceResult:
    """One sequence's ``build_sequence`` subflow, from a thread of the release flow's task runner, so
    several run at once; never cached itself (the subflow's stages are)."""
    from prefect.context import TaskRunContext

    seq_flow = _sequence_flow(runner, job.work_root)
    # Without this task's run context: Prefect's run logger and artifacts take a task run's context
    # before a flow run's, so the subflow's own log lines and artifacts (the sequence report, the
    # registration table) would belong to this task of the release run, not to the sequence's run.
    outside = TaskRunContext.__var__.set(None)  # type: ignore[arg-type]  # get() then reads None: no context
    try:
        return seq_flow(job.city_file, job.sequence, job.work_root, job.release_dir, job.truth_dir)
    finally:
        TaskRunContext.__var__.reset(outside)


def _run_sequences(jobs: list[SequenceJob], limit: int, runner: SequenceRunner) -> list[SequenceResult]:
    """Every job's subflow, ``limit`` at a time, in the jobs' order. After a failure no further
    sequence starts; the running ones finish (their stages are cached for the rerun) and the first
    failure is raised.

    One at a time the subflows are called in this thread, as before sequences ran in parallel: a
    cancel or a SIGTERM then lands in the running subflow's own engine, which ends it Cancelled (or
    Crashed) itself. Run from tasks, a stop lands here instead, and the subflows it leaves behind
    are ended by :func:`_end_running_sequences`."""
    if limit == 1:
        return [_sequence_flow(runner, j.work_root)(j.city_file, j.sequence, j.work_root, j.release_dir, j.truth_dir)
                for j in jobs]
    try:
        return _run_sequence_tasks(jobs, limit, runner)
    except BaseException as exc:
        if not isinstance(exc, Exception):  # a cancel, a SIGTERM, an interrupt: the subflows stop with this run
            _end_running_sequences(exc)
        raise


def _end_running_sequences(exc: BaseException) -> None:
    """End the sequence subflow runs still Running under this flow run as the stop ends it: Cancelled
    when the run is being cancelled, else Crashed. Their engines, in threads this stop leaves behind
    (:mod:`flows.task_runners`), never report again, and the server would show them running."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        FlowRunFilter,
        FlowRunFilterParentFlowRunId,
        FlowRunFilterState,
        FlowRunFilterStateType,
    )
    from prefect.client.schemas.objects import StateType
    from prefect.runtime import flow_run
    from prefect.states import Cancelled, Crashed

    from flows.task_runners import stop_reason

    try:
        with get_client(sync_client=True) as client:
            run_id = flow_run.id
            parent = client.read_flow_run(run_id)
            cancelling = parent.state is not None and parent.state.type in (StateType.CANCELLING,
                                                                           StateType.CANCELLED)
            running = client.read_flow_runs(flow_run_filter=FlowRunFilter(
                parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[run_id]),
                state=FlowRunFilterState(type=FlowRunFilterStateType(any_=[StateType.RUNNING, StateType.PENDING]))))
            message = f"the release run was stopped ({stop_reason(exc)})"
            for run in running:
                client.set_flow_run_state(run.id, Cancelled(message=message) if cancelling else
                                          Crashed(message=message), force=True)
    except Exception:  # noqa: BLE001 - the stop goes on; the server's cleanup ends them later
        get_run_logger().debug("could not end the running sequence subflows", exc_info=True)


def _run_sequence_tasks(jobs: list[SequenceJob], limit: int, runner: SequenceRunner) -> list[SequenceResult]:
    """:func:`_run_sequences` from tasks of this flow's task runner, ``limit`` at a time."""
    results: list[SequenceResult | None] = [None] * len(jobs)
    waiting = list(enumerate(jobs))
    running: dict[int, PrefectFuture[SequenceResult]] = {}
    failure: BaseException | None = None
    while running or (waiting and failure is None):
        while waiting and failure is None and len(running) < limit:
            k, job = waiting.pop(0)
            running[k] = build_sequence_task.submit(job, runner)
        done = next(as_completed(list(running.values())))
        k = next(i for i, f in running.items() if f is done)
        del running[k]
        try:
            results[k] = done.result()
        except Exception as exc:  # noqa: BLE001 - raised once the running sequences have finished
            failure = failure or exc
    if failure is not None:
        raise failure
    return [r for r in results if r is not None]


def _build_release(plan: BuildPlan, city_files: list[str], *, publish_to: str | None, endpoint_url: str | None,
                   create_bucket: bool, runner: str, workers: int | None, dask_address: str | None,
                   max_parallel_sequences: int | None = None) -> ReleaseResult:
    """Every sequence of every city as a subflow (up to ``max_parallel_sequences`` at once, see
    :func:`sequence_limit`), then the release files, verification, the summary artifact and
    publishing. A failure removes the release folder this build created (the work folder keeps every
    finished stage for the next run)."""
    from agloc.release.citymap import work_reader, write_city_map
    from agloc.release.splits import write_splits

    log = get_run_logger()
    release_dir = plan.release_dir
    existed_before = release_dir.exists()
    t0 = time.perf_counter()
    try:
        jobs = [SequenceJob(cf, city.name, s.name, str(plan.work_root), str(release_dir),
                            plan.truth_dirs.get(city.name))
                for cf, city in zip(city_files, plan.cities, strict=True) for s in city.sequences]
        limit = sequence_limit(max_parallel_sequences, runner, dask_address, len(jobs))
        log.info("%d sequence(s), %d at a time", len(jobs), limit)
        results = _run_sequences(jobs, limit, SequenceRunner(runner, workers, dask_address))
        inputs = release_inputs(plan.cities, [t for r in results for t in r.tiles])
        for city in plan.cities:  # the database: each city's map around all of its drives
            bar = progress_reporter(artifact_key("map", city.name), f"city map of {city.name}")

            def cells(done: int, total: int, bar: Callable[[float, str], None] = bar) -> None:
                bar(done / total, f"{done}/{total} map cells")

            write_city_map(release_dir, city, [s.name for s in city.sequences], work_reader(plan.work_root, city),
                           progress=cells)
        write_splits(release_dir, plan.cities)
        accuracy = {f"{r.city}/{r.sequence}": r.accuracy for r in results if r.accuracy}
        package.write_release.submit(str(release_dir), plan.version, city_files, [r.package for r in results],
                                     inputs, accuracy or None).result()
        report = package.verify_release.submit(str(release_dir)).result()
    except BaseException:
        remove_partial_release(release_dir, existed_before)
        raise
    manifest_sha = file_sha256(release_dir / "MANIFEST.sha256")
    published = (package.publish_release.submit(str(release_dir), publish_to, endpoint_url,
                                                create_bucket=create_bucket).result()
                 if publish_to else None)
    key = artifact_key("release", plan.version)
    table(f"{key}-sequences", release_summary_rows(results), f"Sequences of release {plan.version}")
    markdown(f"{key}-summary", release_summary(plan.version, release_dir, results, manifest_sha, report, published),
             f"Summary of release {plan.version}")
    log.info("release %s written to %s in %.1f s (manifest sha256 %s)", plan.version, release_dir,
             time.perf_counter() - t0, manifest_sha)
    return ReleaseResult(release=str(release_dir), version=plan.version, manifest_sha256=manifest_sha, verify=report,
                         published=published, sequences=results)


def _preflight(city_files: list[str], out_root: str, version: str | None, work_root: str,
               truth_dirs: dict[str, str] | None, publish_to: str | None = None,
               endpoint_url: str | None = None) -> tuple[BuildPlan, list[str]]:
    install_log_redaction()
    files = [str(Path(f).resolve()) for f in city_files]
    bar = progress_reporter(artifact_key("preflight", *[Path(f).stem for f in files]), "checking the inputs")
    try:
        plan = check_build(files, out_root=out_root, version=version, work_root=work_root, truth_dirs=truth_dirs,
                           publish_to=publish_to, endpoint_url=endpoint_url)
    except AglocError as exc:
        # the artifact an operator opens first says why, instead of staying at "0 % checking the inputs"
        bar(1.0, f"failed: {exc}")
        raise
    bar(1.0, f"{len(plan.cities)} city file(s), {len(plan.bags)} bag(s), tile indexes: ok")
    return plan, files


@flow(name="build-release", flow_run_name="agloc-{version}", on_failure=[notify_failed_run],
      on_cancellation=[end_nested_runs], on_crashed=[end_nested_runs],
      task_runner=StopAwareThreadPoolTaskRunner(max_workers=OUTER_THREADS))
def build_release(city_files: list[str], version: str, out_root: str, work_root: str,
                  truth_dirs: dict[str, str] | None = None, publish_to: str | None = None,
                  endpoint_url: str | None = None, runner: str = "thread", workers: int | None = None,
                  dask_address: str | None = None, create_bucket: bool = False,
                  max_parallel_sequences: int | None = None) -> ReleaseResult:
    """All cities -> the versioned release tree (manifest, STAC, splits) -> verified -> published.
    ``max_parallel_sequences``: sequences built at once (default: :func:`sequence_limit`)."""
    plan, files = _preflight(city_files, out_root, version, work_root, truth_dirs, publish_to, endpoint_url)
    return _build_release(plan, files, publish_to=publish_to, endpoint_url=endpoint_url, create_bucket=create_bucket,
                          runner=runner, workers=workers, dask_address=dask_address,
                          max_parallel_sequences=max_parallel_sequences)


def dated_folder(out_root: str, now: datetime | None = None) -> str:
    """``out_root/YYYYmmddTHHMMSSZ``: a scheduled build's own folder, so tonight's release never
    collides with last night's (releases are immutable)."""
    stamp = (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")
    return str(Path(out_root) / stamp)


@flow(name="build-city", flow_run_name=_city_run_name, on_failure=[notify_failed_run],
      on_cancellation=[end_nested_runs], on_crashed=[end_nested_runs],
      task_runner=StopAwareThreadPoolTaskRunner(max_workers=OUTER_THREADS))
def build_city(city_file: str, out_root: str, work_root: str, version: str | None = None,
               truth_dir: str | None = None, runner: str = "thread", workers: int | None = None,
               dask_address: str | None = None, dated: bool = False, publish_to: str | None = None,
               endpoint_url: str | None = None, create_bucket: bool = False,
               max_parallel_sequences: int | None = None) -> ReleaseResult:
    """One city's sequences as a complete, verified release ``out_root/agloc-VERSION`` (version: the
    city file's by default; ``dated`` puts it under a timestamped folder, as the schedules do).
    ``max_parallel_sequences``: sequences built at once (default: :func:`sequence_limit`)."""
    from agloc.config import load_city

    root = dated_folder(out_root) if dated else out_root
    truth = {load_city(city_file).name: truth_dir} if truth_dir else None
    plan, files = _preflight([city_file], root, version, work_root, truth, publish_to, endpoint_url)
    return _build_release(plan, files, publish_to=publish_to, endpoint_url=endpoint_url, create_bucket=create_bucket,
                          runner=runner, workers=workers, dask_address=dask_address,
                          max_parallel_sequences=max_parallel_sequences)


@flow(name="build-synthetic", flow_run_name="synthetic {length_m} m seed {seed}",
      on_failure=[notify_failed_run], on_cancellation=[end_nested_runs],
      on_crashed=[end_nested_runs], task_runner=StopAwareThreadPoolTaskRunner(max_workers=OUTER_THREADS))
def build_synthetic(synthetic_dir: str = "data/synthetic", out_root: str = "data/releases/nightly",
                    work_root: str = "data/work", length_m: float = 600.0, seed: int = 0, profile: str = "urbannav",
                    version: str | None = None, dated: bool = True, runner: str = "thread",
                    workers: int | None = None, simulation: JsonObject | None = None) -> ReleaseResult:
    """The synthetic city end to end: simulated into ``synthetic_dir`` when it is not there yet, then
    built and scored against its truth. Its accuracy is the pipeline's nightly health check.
    ``simulation``: further options of ``agloc.synthetic.simulate`` (e.g. ``camera_rate_hz``)."""
    city_file = simulate_city.submit(synthetic_dir, length_m=length_m, seed=seed, profile=profile,
                                     options=simulation).result()
    return build_city(city_file, out_root, work_root, version=version, truth_dir=str(Path(synthetic_dir) / "truth"),
                      runner=runner, workers=workers, dated=dated)
