"""The pose-graph task."""

from __future__ import annotations

from typing import Any

from prefect import get_run_logger, task

from agloc import pipeline
from agloc.pipeline import SequenceContext
from tasks.caching import content_key


@task(name="pose-graph", task_run_name="graph {ctx.sequence}",
      cache_policy=content_key(), persist_result=True)
def pose_graph(ctx: SequenceContext, registrations: list[dict[str, Any]], loops: list[dict[str, Any]]) -> dict[str, Any]:
    summary = pipeline.stage_graph(ctx, registrations, loops)
    get_run_logger().info("graph: %d keyframes, %d aerial and %d loop factors, error %.3g -> %.3g in %d iterations",
                          summary["keyframes"], summary["aerial_factors"], summary["loop_factors"],
                          summary["initial_error"], summary["final_error"], summary["iterations"])
    return summary
