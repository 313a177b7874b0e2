"""Odometry, submaps, registration (a task per ALS window) and loop (per revisit) tasks (stages of ``agloc.build.stages``)."""

from __future__ import annotations

from typing import Any

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from agloc.build import steps
from agloc.build.context import SequenceContext
from agloc.build.records import LoopRecord, OdometryChunk, RegistrationRecord, SubmapRecord
from agloc.build.summaries import OdometryChunkSummary, OdometrySummary
from tasks.artifacts import stage_progress
from tasks.caching import stage_cache
from tasks.stopping import quiet_when_stopped


@task(name="plan-chunks", task_run_name="odometry chunks {ctx.sequence}", cache_policy=stage_cache("plan_chunks"),
      persist_result=True)
def plan_chunks(ctx: SequenceContext) -> list[OdometryChunk]:
    return steps.stage_odometry_plan(ctx)


@task(name="odometry-chunk", task_run_name="odometry {ctx.sequence} chunk {chunk.index}", retries=1,
      retry_delay_seconds=2, cache_policy=stage_cache("odometry_chunk"), persist_result=True)
@quiet_when_stopped  # a stop ends its loop and its keyframe worker: not a failure to retry
def odometry_chunk(ctx: SequenceContext, chunk: OdometryChunk) -> OdometryChunkSummary:
    """One chunk's odometry (the bag, IMU, initial trajectory and the chunk's stamps key the cache):
    a resumed build reruns only the chunks that had not finished."""
    summary = steps.stage_odometry_chunk(
        ctx, chunk, progress=stage_progress(ctx.city.name, ctx.sequence, f"odometry-{chunk.index}",
                                            f"LiDAR odometry of {ctx.sequence}, chunk {chunk.index}"))
    get_run_logger().info("odometry chunk %d: %d keyframes in %.1f s", chunk.index, summary.keyframes,
                          summary.time_s)
    return summary


@task(name="odometry", task_run_name="odometry {ctx.sequence}", cache_policy=stage_cache("odometry"),
      persist_result=True)
def odometry(ctx: SequenceContext, chunks: list[OdometryChunkSummary]) -> OdometrySummary:
    """The chunks joined (their files key the cache) into the sequence's keyframes and edges."""
    summary = steps.stage_odometry(ctx, chunks)
    get_run_logger().info("odometry: %d keyframes from %d chunk(s)", summary.keyframes, summary.chunks)
    return summary


@task(name="submaps", task_run_name="submaps {ctx.sequence}", cache_policy=stage_cache("submaps"),
      persist_result=True)
def submaps(ctx: SequenceContext) -> list[SubmapRecord]:
    recs = steps.stage_submaps(ctx, progress=stage_progress(ctx.city.name, ctx.sequence, "submaps",
                                                               f"submaps of {ctx.sequence}"))
    get_run_logger().info("%d submaps", len(recs))
    return recs


@task(name="plan-windows", task_run_name="ALS windows {ctx.sequence}", cache_policy=NO_CACHE)
def plan_windows(ctx: SequenceContext, submaps: list[SubmapRecord]) -> list[list[SubmapRecord]]:
    """The submaps grouped by the ALS window they register against: one registration task each (planned
    every run, in well under a second; the registrations are what is cached)."""
    batches = steps.window_batches(ctx, submaps)
    get_run_logger().info("%d submaps in %d ALS windows", len(submaps), len(batches))
    return batches


def _window_run_name(parameters: dict[str, Any]) -> str:
    subs = parameters["submaps"]
    ids = f"{subs[0].id}-{subs[-1].id}" if subs else "none"
    return f"register {parameters['ctx'].sequence} submaps {ids}"


def _revisit_run_name(parameters: dict[str, Any]) -> str:
    pairs = parameters["pairs"]
    first = f"{pairs[0][0].id}-{pairs[0][1].id}" if pairs else "none"
    return f"loop {parameters['ctx'].sequence} revisit {first} ({len(pairs)} pairs)"


@task(name="register-submaps", task_run_name=_window_run_name,  # type: ignore[arg-type]  # Prefect calls it with parameters=
      retries=1, retry_delay_seconds=2, cache_policy=stage_cache("register_submaps"), persist_result=True)
def register_submaps(ctx: SequenceContext, submaps: list[SubmapRecord]) -> list[RegistrationRecord]:
    """The submaps of one ALS window against it (their points files, prior poses and the ALS features key
    the cache)."""
    recs = steps.register_window_submaps(ctx, submaps)
    log = get_run_logger()
    for rec in recs:
        if rec.accepted:
            log.info("submap %d accepted: rmse %.3f m, inliers %.2f%s", rec.submap, rec.rmse_m, rec.inlier_ratio,
                     f", weak {rec.weak_directions}" if rec.degenerate else "")
        else:
            log.warning("submap %d rejected: %s", rec.submap, rec.reason)
    return recs


@task(name="loop-candidates", task_run_name="loop candidates {ctx.sequence}",
      cache_policy=stage_cache("loop_candidates"), persist_result=True)
def loop_candidates(ctx: SequenceContext, submaps: list[SubmapRecord]) -> list[tuple[int, int]]:
    return steps.stage_loop_candidates(ctx, submaps)


@task(name="register-loops", task_run_name=_revisit_run_name,  # type: ignore[arg-type]  # Prefect calls it with parameters=
      retries=1, cache_policy=stage_cache("register_loops"), persist_result=True)
def register_loops(ctx: SequenceContext, pairs: list[tuple[SubmapRecord, SubmapRecord]]) -> list[LoopRecord]:
    """The loop pairs of one revisit (their submaps' points files and prior poses key the cache)."""
    recs = steps.register_revisit_loops(ctx, pairs)
    log = get_run_logger()
    for rec in recs:
        log.info("loop %d-%d %s (%s)", rec.i, rec.j, "accepted" if rec.accepted else "rejected", rec.reason)
    return recs


@task(name="loop-consistency", task_run_name="loop consistency {ctx.sequence}", cache_policy=NO_CACHE)
def check_loops(ctx: SequenceContext, submaps: list[SubmapRecord], loops: list[LoopRecord]) -> list[LoopRecord]:
    """Loops that disagree with the other loops of their revisit are rejected (files updated)."""
    return steps.check_loops(ctx, submaps, loops)
