"""Packaging, release and publishing tasks."""

from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from agloc.build import steps
from agloc.build.context import SequenceContext
from agloc.release.package import SequenceSummary
from agloc.release.storage import PublishReport
from agloc.release.tree import VerifyReport
from agloc.types import JsonObject
from tasks.artifacts import stage_progress
from tasks.caching import stage_cache


@task(name="package-sequence", task_run_name="package {ctx.sequence}", cache_policy=stage_cache("package"),
      persist_result=True)
def package_sequence(ctx: SequenceContext) -> SequenceSummary:
    """Write the released tree of one sequence from the graph's outputs into its work folder, cached on
    what it reads like every stage (never on the release it goes into: a new release version of the
    same sequence reuses it; ``copy_package`` puts it into each release)."""
    summary = steps.stage_package_work(ctx, progress=stage_progress(
        ctx.city.name, ctx.sequence, "package", f"packaging {ctx.sequence}"))
    get_run_logger().info("packaged %s/%s: %s images, %s patches", ctx.city.name, ctx.sequence,
                          summary.n_images, summary.n_patches)
    return summary


@task(name="copy-package", task_run_name="copy package {ctx.sequence}", cache_policy=NO_CACHE)
def copy_package(ctx: SequenceContext, release_dir: str) -> SequenceSummary:
    """The packaged sequence copied into the release folder (every build: the release folder is new)."""
    summary = steps.copy_package(ctx, Path(release_dir))
    get_run_logger().info("copied %s/%s into %s", ctx.city.name, ctx.sequence, release_dir)
    return summary


@task(name="evaluate-sequence", task_run_name="evaluate {ctx.sequence}")
def evaluate_against_truth(ctx: SequenceContext, sequence_dir: str, truth_dir: str) -> JsonObject:
    """Accuracy of a released sequence against a reference (the synthetic truth, or a survey's), with plots."""
    metrics = steps.stage_evaluate(ctx, Path(sequence_dir), Path(truth_dir))
    p, r = metrics["position_error_m"], metrics["rotation_error_deg"]
    get_run_logger().info("accuracy of %s: position mean %.3f m (max %.3f), rotation mean %.3f deg (max %.3f)",
                          ctx.sequence, p["mean"], p["max"], r["mean"], r["max"])
    return metrics


@task(name="write-release")
def write_release(release_dir: str, version: str, city_files: list[str], summaries: list[SequenceSummary],
                  inputs: list[JsonObject], accuracy: JsonObject | None) -> str:
    from agloc.config import load_city
    from agloc.release.tree import write_release as _write

    path = _write(Path(release_dir), version=version, cities=[load_city(f) for f in city_files],
                  summaries=summaries, inputs=inputs, accuracy=accuracy)
    return str(path)


@task(name="verify-release")
def verify_release(release_dir: str) -> VerifyReport:
    from agloc.release.tree import verify_release as _verify

    return _verify(release_dir)


@task(name="publish-release", retries=3, retry_delay_seconds=[5, 30, 120])
def publish_release(release_dir: str, target: str, endpoint_url: str | None = None,
                    create_bucket: bool = False) -> PublishReport:
    """Publish a verified release (``agloc.release.storage.publish``); ``create_bucket`` creates a missing S3 bucket.

    Prefect's retries cover transient store failures; a second concurrent publish of the version
    fails at once on the lock or claim and its retries then find the version published (identical
    bytes: nothing uploaded) or still locked (the same clear error).
    """
    from agloc.release.storage import publish

    return publish(Path(release_dir), target, endpoint_url=endpoint_url, create_bucket=create_bucket)
