"""Bag ingestion, tile selection and ALS feature tasks (stages of ``agloc.build.stages``)."""

from __future__ import annotations

from prefect import get_run_logger, task

from agloc.als.tiles import TileEntry
from agloc.build import steps
from agloc.build.context import SequenceContext
from agloc.build.summaries import AlsSummary, IngestSummary
from tasks.artifacts import stage_progress
from tasks.caching import stage_cache
from tasks.stopping import quiet_when_stopped


@task(name="ingest-bag", task_run_name="ingest {ctx.sequence}", retries=1, retry_delay_seconds=5,
      cache_policy=stage_cache("ingest"), persist_result=True)
def ingest(ctx: SequenceContext) -> IngestSummary:
    """IMU, GNSS, camera stamps and the initial trajectory from the bag (its content keys the cache)."""
    summary = steps.stage_ingest(ctx)
    get_run_logger().info("ingested %s: %d IMU samples, %d GNSS fixes (%d NO_FIX dropped), %d images, "
                          "initial trajectory from %s, %.0f m", ctx.bag.name, summary.imu_samples,
                          summary.gnss_fixes, summary.gnss_no_fix, summary.camera_frames,
                          summary.initial_source, summary.length_m)
    return summary


@task(name="select-tiles", task_run_name="select tiles {ctx.sequence}", retries=2, retry_delay_seconds=[2, 10],
      cache_policy=stage_cache("select_tiles"), persist_result=True)
def select_tiles(ctx: SequenceContext) -> list[TileEntry]:
    """Tiles intersecting the buffered initial trajectory."""
    chosen = steps.stage_select_tiles(ctx)
    get_run_logger().info("%d tile(s) cover the trajectory of %s", len(chosen), ctx.sequence)
    return chosen


@task(name="als-features", task_run_name="ALS features {ctx.sequence}", cache_policy=stage_cache("als_features"),
      persist_result=True)
@quiet_when_stopped  # its worker process is terminated by a stop
def als_features(ctx: SequenceContext, tiles_fetched: list[tuple[str, str]]) -> AlsSummary:
    """ALS of the fetched tiles ((id, path) pairs; their content keys the cache) -> features."""
    summary = steps.stage_als(ctx, tiles_fetched, progress=stage_progress(
        ctx.city.name, ctx.sequence, "als-features", f"ALS features of {ctx.sequence}"))
    get_run_logger().info("ALS: %d points, %d roof and %d completed façade feature points; feature regions: "
                          "%d from the region cache, %d computed", summary.points, summary.roof_points,
                          summary.facade_points, summary.cached_regions, summary.computed_regions)
    return summary
