"""Running the stages of one sequence: the order and the data handed from stage to stage, on a runner.

Two runners execute the same :func:`run_sequence_stages`: :class:`LocalRunner` (this process, a
thread pool; no Prefect; :func:`run_sequence` for scripts, notebooks and tests) and the Prefect
runner in ``flows/build.py`` (each stage a task with retries, caching and artifacts; per-submap work
mapped on the flow's task runner). A runner only decides *how* a stage runs; the order, what runs
beside what, the loop condition and the data handed from stage to stage live here, and what each
stage is lives in its declaration (:mod:`agloc.build.stages`), so a change to the graph is made once.

The stages in :data:`ORCHESTRATED` are run by :func:`run_sequence_stages` itself, each handed what
it needs. Any other declared stage is a plain one: called with the context alone as soon as every
stage it is declared ``after`` has run, timed under its timings entry, its result kept in
:attr:`SequenceBuild.extra`. So a stage that reads its inputs from the work folder is added by its
function and its declaration alone.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from agloc.build import child, stages
from agloc.build import progress as events
from agloc.build.context import SequenceContext
from agloc.build.progress import ProgressFn
from agloc.build.records import LoopRecord, RegistrationRecord, SubmapRecord
from agloc.build.summaries import AlsSummary, GraphSummary, IngestSummary, OdometrySummary
from agloc.types import JsonObject

if TYPE_CHECKING:
    from agloc.als.tiles import TileEntry
    from agloc.release.package import SequenceSummary


class Handle(Protocol):
    def result(self) -> Any: ...


class Runner(Protocol):
    """How stages run: each method takes a stage name of ``SEQUENCE_STAGES``."""

    def call(self, stage: str, *args: Any, **kwargs: Any) -> Any: ...

    def submit(self, stage: str, *args: Any, **kwargs: Any) -> Handle: ...

    def beside(self, branch: Callable[[], Any]) -> Handle:
        """``branch()`` (stages run through this runner's ``call`` and ``map``) at the same time as what the
        caller runs next; the handle's ``result`` is its value (or raises its error)."""
        ...

    def map(self, stage: str, mapped: dict[str, list[Any]], fixed: dict[str, object], what: str) -> list[Any]:
        """``stage`` once per item of ``mapped``'s equal-length lists, each with ``fixed`` too (keyword
        arguments the runner hands on unread: their types are the stage's); the results in order."""
        ...


@dataclass(frozen=True)
class SequenceBuild:
    """What one sequence's build produced: every stage's summary, the records, the timings.

    tiles: the index entries of the tiles read, tile_paths: where each was read from (in order).
    accuracy: the evaluation's metrics (``agloc.bench.evaluation.evaluate_release_sequence``, a JSON document),
    None without a reference. timings: seconds per entry of ``agloc.build.stages.TIMINGS`` (and ``als_wait``).
    """

    ingest: IngestSummary
    tiles: list[TileEntry]
    tile_paths: list[str]
    als: AlsSummary
    odometry: OdometrySummary
    submaps: list[SubmapRecord]
    registrations: list[RegistrationRecord]
    loops: list[LoopRecord]
    graph: GraphSummary
    package: SequenceSummary
    accuracy: JsonObject | None
    timings: dict[str, float]
    extra: dict[str, object] = field(default_factory=dict)
    """The results of the plain stages (declared, not in ``ORCHESTRATED``), by stage name: each its own
    stage's type, for the caller that declared the stage to narrow."""


ORCHESTRATED = frozenset({"ingest", "select_tiles", "fetch_tile", "als_features", "plan_chunks", "odometry_chunk",
                          "odometry", "submaps", "plan_windows", "register_submaps", "loop_candidates", "register_loops",
                          "loop_consistency", "graph", "package", "copy_package", "evaluate"})
"""The stages :func:`run_sequence_stages` runs itself, handing each what it needs."""


@contextmanager
def _timed(timings: dict[str, float], scope: str, stage: str) -> Iterator[None]:
    events.emit(scope, stage, 0.0, "started")
    t0 = time.perf_counter()
    yield
    timings[stage] = round(time.perf_counter() - t0, 3)
    events.emit(scope, stage, 1.0, f"{timings[stage]:.1f} s")


class _PlainStages:
    """The declared stages outside ``ORCHESTRATED``, each run with the context once its ``after`` have run."""

    def __init__(self, ctx: SequenceContext, runner: Runner, timings: dict[str, float]) -> None:
        self.ctx, self.runner, self.timings = ctx, runner, timings
        self.pending = [s for s in stages.SEQUENCE_STAGES if s.name not in ORCHESTRATED]
        self.done: set[str] = set()
        self.results: dict[str, object] = {}

    def ran(self, *names: str) -> None:
        """``names`` have run: every plain stage that waited only for them (and those after it) runs now."""
        self.done.update(names)
        ready = next((s for s in self.pending if set(s.after) <= self.done), None)
        while ready is not None:
            self.pending.remove(ready)
            before = self.timings.get(ready.timed_as, 0.0)
            with _timed(self.timings, self.ctx.scope, ready.timed_as):
                self.results[ready.name] = self.runner.call(ready.name, self.ctx)
            self.timings[ready.timed_as] = round(before + self.timings[ready.timed_as], 3)
            self.done.add(ready.name)
            ready = next((s for s in self.pending if set(s.after) <= self.done), None)


def run_sequence_stages(ctx: SequenceContext, release_dir: Path, runner: Runner,
                        truth_dir: str | None = None) -> SequenceBuild:
    """Every stage of one sequence, in the declared order, on ``runner``."""
    from agloc.als import targets
    from agloc.als.download import city_fetch_limits
    from agloc.frontend.loops import REVISIT_GAP, revisit_groups
    from agloc.frontend.loops import clear_cache as clear_loop_cache

    ctx.ensure_generation()
    city = ctx.city
    scope = ctx.scope
    timings: dict[str, float] = {}
    plain = _PlainStages(ctx, runner, timings)

    spares = _spare_children(ctx, runner)
    if spares:  # their imports overlap the ingest, which keeps one core busy (agloc.build.child)
        child.prestart(spares)
    with _timed(timings, scope, "ingest"):
        ing = runner.call("ingest", ctx)
    plain.ran("ingest")

    def tiles_and_features() -> tuple[list[TileEntry], list[str], AlsSummary]:
        with _timed(timings, scope, "tiles"):
            chosen = runner.call("select_tiles", ctx)
            tile_paths = runner.map("fetch_tile", {"url": [t.url for t in chosen],
                                                   "sha256": [t.sha256 for t in chosen]},
                                    {"cache_dir": str(ctx.tile_cache), "limits": city_fetch_limits(city)},
                                    "tiles fetched")
        fetched = [(t.id, p) for t, p in zip(chosen, tile_paths, strict=True)]
        events.emit(scope, "als-features", 0.0, "started")
        return chosen, list(tile_paths), runner.call("als_features", ctx, fetched)

    # the ALS tiles and their features are independent of the LiDAR odometry: both run at once, so the
    # odometry does not wait for the downloads (a city's tiles from a public server can take minutes)
    t_als = time.perf_counter()
    als_handle = runner.beside(tiles_and_features)
    with _timed(timings, scope, "odometry"):
        # chunks of the odometry on the runner's workers, joined here (agloc.frontend.chunks)
        plan = runner.call("plan_chunks", ctx)
        chunks = runner.map("odometry_chunk", {"chunk": plan}, {"ctx": ctx}, "odometry chunks")
        odo = runner.call("odometry", ctx, chunks)
    plain.ran("plan_chunks", "odometry_chunk", "odometry")
    with _timed(timings, scope, "submaps"):  # beside the features still, where they take longer
        subs = runner.call("submaps", ctx)
    plain.ran("submaps")
    chosen, tile_paths, als = als_handle.result()
    if spares:
        child.release_spares()  # those no chunk took (a shorter plan, cached chunks)
    elapsed = time.perf_counter() - t_als
    events.emit(scope, "als-features", 1.0, "done")
    # the stage's own duration (concurrent with the odometry); a cached result reports its first run's
    timings["als_features"] = round(min(float(als.time_s), elapsed), 3)
    timings["als_wait"] = round(max(0.0, elapsed - timings["odometry"] - timings["submaps"]), 3)
    plain.ran("select_tiles", "fetch_tile", "als_features")
    with _timed(timings, scope, "registration"):
        # a task per ALS window: it prepares the window once and registers the submaps that share it
        batches = runner.call("plan_windows", ctx, subs)
        regs = [rec for batch in runner.map("register_submaps", {"submaps": batches}, {"ctx": ctx},
                                            "ALS windows registered") for rec in batch]
        targets.clear()  # this process's prepared ALS windows (bounded LRU)
    plain.ran("plan_windows", "register_submaps")

    loops: list[LoopRecord] = []
    with _timed(timings, scope, "loops"):
        if city.processing.loops.enabled and city.processing.graph.use_loops:
            pairs = runner.call("loop_candidates", ctx, subs)
            by_id = {s.id: s for s in subs}
            # a task per revisit (the loop check's unit too), its pairs registered one after the other
            position = {s.id: k for k, s in enumerate(subs)}
            revisits = revisit_groups([(position[i], position[j]) for i, j in pairs], REVISIT_GAP)
            batches = [[(by_id[pairs[k][0]], by_id[pairs[k][1]]) for k in g] for g in revisits]
            loops = [rec for batch in runner.map("register_loops", {"pairs": batches}, {"ctx": ctx}, "revisits")
                     for rec in batch]
            clear_loop_cache()  # the prepared submaps of this process's loop registrations (bounded LRU)
            loops = runner.call("loop_consistency", ctx, subs, loops)
            plain.ran("loop_candidates", "register_loops", "loop_consistency")

    with _timed(timings, scope, "graph"):
        graph = runner.call("graph", ctx, regs, loops)
    plain.ran("graph")
    with _timed(timings, scope, "package"):
        # packaged once per content into the work folder (cached), copied into this release
        runner.call("package", ctx)
        pkg = runner.call("copy_package", ctx, str(release_dir))
    plain.ran("package", "copy_package")
    accuracy = None
    if truth_dir:
        with _timed(timings, scope, "evaluate"):
            accuracy = runner.call("evaluate", ctx, str(Path(release_dir) / city.name / ctx.sequence), truth_dir)
        plain.ran("evaluate")
    from agloc.io.atomic import write_json_atomic

    write_json_atomic(ctx.layout.timings, timings)
    return SequenceBuild(ing, chosen, tile_paths, als, odo, subs, regs, loops, graph, pkg, accuracy, timings,
                         plain.results)


def _spare_children(ctx: SequenceContext, runner: Runner) -> int:
    """Spare child processes worth starting before the ingest (:func:`agloc.build.child.prestart`): the
    runner's ``spare_children`` (those whose threads run the odometry chunks and the ALS features in child
    processes of this one; 0 elsewhere), at most one a core and one more (a thread pool sized by Prefect's
    default has sys.maxsize threads; a spare beyond the cores has no idle core to import on), none on one
    core, and none where the odometry and the features were made by an earlier run (a rebuild whose stages
    are cached would start them for nothing)."""
    import os

    cores = os.cpu_count() or 1
    n = min(int(getattr(runner, "spare_children", 0)), cores + 1)
    if n <= 0 or cores < 2:
        return 0
    w = ctx.layout
    if w.keyframes.is_file() and w.als_features.is_file():
        return 0
    return min(n, 2) if ctx.city.processing.odometry.chunk_length_m <= 0 else n  # one chain: it and the features


def _reporter(scope: str, stage: str) -> ProgressFn:
    def report(fraction: float, message: str) -> None:
        events.emit(scope, stage, fraction, message)

    return report


def local_call(stage: str) -> Callable[..., Any]:
    """The declared function of ``stage``, reporting its progress (if it declares any) to ``agloc.build.progress``
    under its progress name: what a runner calls, with the signature of the stage's Prefect task."""
    s = stages.STAGES[stage]
    if not s.progress:
        return s.run

    def call(*args: Any, **kwargs: Any) -> Any:
        ctx = kwargs["ctx"] if "ctx" in kwargs else args[0]
        return s.run(*args, **kwargs, progress=_reporter(ctx.scope, s.progress.format(**kwargs)))

    return call


class LocalRunner:
    """Stages as plain calls in this process; ``submit`` on a small thread pool, mapped stages in order.

    Progress goes to the ``agloc.build.progress`` hub (the CLI's display, a notebook's bar subscribe to it).
    """

    parallel = frozenset({"odometry_chunk"})
    """Mapped stages whose items run on ``workers`` threads at once (the others in order: each
    registration holds its submap and work arrays, and neighbours share a prepared ALS window)."""

    def __init__(self, workers: int = 2) -> None:
        self.workers = max(1, workers)
        self.pool = ThreadPoolExecutor(max_workers=max(2, workers), thread_name_prefix="agloc-stage")
        self.spare_children = self.workers + 1
        """Child processes started before the ingest: a chunk per worker thread and the ALS features."""

    def __enter__(self) -> LocalRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)

    def call(self, stage: str, *args: Any, **kwargs: Any) -> Any:
        return local_call(stage)(*args, **kwargs)

    def submit(self, stage: str, *args: Any, **kwargs: Any) -> Future[Any]:
        return self.pool.submit(local_call(stage), *args, **kwargs)

    def beside(self, branch: Callable[[], Any]) -> Future[Any]:
        return self.pool.submit(branch)

    def map(self, stage: str, mapped: dict[str, list[Any]], fixed: dict[str, object], what: str) -> list[Any]:
        fn = local_call(stage)
        n = len(next(iter(mapped.values()))) if mapped else 0
        items = [{k: v[i] for k, v in mapped.items()} for i in range(n)]
        if stage in self.parallel and n > 1:
            # a pool of its own: the shared one holds the ALS features beside the odometry
            with ThreadPoolExecutor(max_workers=min(n, self.workers), thread_name_prefix=f"agloc-{stage}") as pool:
                return list(pool.map(lambda item: fn(**item, **fixed), items))
        return [fn(**item, **fixed) for item in items]


# ------------------------------------------------------------------------------------------
# Without an orchestrator


def run_sequence(ctx: SequenceContext, release_dir: Path, progress: ProgressFn | None = None,
                 truth_dir: Path | None = None, workers: int = 2) -> SequenceBuild:
    """Every stage of one sequence in this process, without Prefect: :func:`run_sequence_stages` on a
    :class:`LocalRunner` (the flows run the same graph with caching, retries and artifacts). For
    scripts, notebooks and tests.

    progress: called with (fraction of the timings entries started, entry) as each entry of the
    build's timings (``agloc.build.stages.TIMINGS``) starts.
    Returns every stage's summary and records, and the timings.
    """
    names = stages.TIMINGS
    entry = {**{t: t for t in names},
             **{s.progress: s.timed_as for s in stages.SEQUENCE_STAGES if s.progress and "{" not in s.progress}}
    unsubscribe = None
    if progress is not None:
        report = progress
        started: set[str] = set()

        def on_event(_scope: str, stage: str, fraction: float, _message: str) -> None:
            timing = entry.get(stage)
            if fraction == 0.0 and timing is not None and timing not in started:
                started.add(timing)
                report(names.index(timing) / len(names), timing)

        unsubscribe = events.subscribe(on_event)
    try:
        with LocalRunner(workers) as runner:
            b = run_sequence_stages(ctx, Path(release_dir), runner, str(truth_dir) if truth_dir else None)
    finally:
        if unsubscribe is not None:
            unsubscribe()
    if progress is not None:
        progress(1.0, "done")
    return b
