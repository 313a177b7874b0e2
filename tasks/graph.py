"""The pose-graph task (a stage of ``agloc.build.stages``)."""

from __future__ import annotations

from prefect import get_run_logger, task

from agloc.build import steps
from agloc.build.context import SequenceContext
from agloc.build.records import LoopRecord, RegistrationRecord
from agloc.build.summaries import GraphSummary
from tasks.caching import stage_cache


@task(name="pose-graph", task_run_name="graph {ctx.sequence}", cache_policy=stage_cache("graph"),
      persist_result=True)
def pose_graph(ctx: SequenceContext, registrations: list[RegistrationRecord],
               loops: list[LoopRecord]) -> GraphSummary:
    summary = steps.stage_graph(ctx, registrations, loops)
    get_run_logger().info("graph: %d keyframes, %d aerial and %d loop factors, error %.3g -> %.3g in %d iterations",
                          summary.keyframes, summary.aerial_factors, summary.loop_factors,
                          summary.initial_error, summary.final_error, summary.iterations)
    wider = {g: f for g, f in summary.variance_factors.items() if f > 1.0}
    if wider:
        get_run_logger().info("graph: sigmas widened by the residuals' variance factors: %s",
                              ", ".join(f"{g} x{f:.2f}" for g, f in sorted(wider.items())))
    return summary
