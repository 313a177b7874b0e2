"""The Prefect task of every stage declared in ``agloc.build.stages``: the stage's own (``Stage.task``), or one
made around its library function.

A stage with work of its own to log writes its task in a module here (``tasks/frontend.py``, ...)
and names it in its declaration. A stage without one gets a task here: its function, cached on what
it declares it reads (or never, when it is not ``cached``), reporting its declared progress as an
artifact.
"""

from __future__ import annotations

import importlib
from functools import cache
from typing import Any

from prefect import Task, task
from prefect.cache_policies import NO_CACHE

from agloc.build import stages
from agloc.build.context import SequenceContext
from agloc.build.stages import Stage
from tasks.artifacts import stage_progress
from tasks.caching import stage_cache


def stage_task(stage: Stage) -> Task[..., Any]:
    """The Prefect task that runs ``stage``."""
    if stage.task:
        module, _, name = stage.task.partition(":")
        found = getattr(importlib.import_module(module), name, None)
        if not isinstance(found, Task):
            raise TypeError(f"stage {stage.name}: {stage.task} is not a Prefect task")
        return found
    return _made_task(stage)


def _made_task(stage: Stage) -> Task[..., Any]:
    def run(ctx: SequenceContext, *args: Any, **kwargs: Any) -> Any:
        if stage.progress:
            kwargs["progress"] = stage_progress(ctx.city.name, ctx.sequence, stage.progress.format(**kwargs),
                                                f"{stage.name} of {ctx.sequence}")
        return stage.run(ctx, *args, **kwargs)

    run.__name__ = run.__qualname__ = stage.name
    run.__doc__ = stage.what
    made = task(name=stage.name.replace("_", "-"), task_run_name=f"{stage.name} {{ctx.sequence}}",
                cache_policy=stage_cache(stage.name) if stage.cached else NO_CACHE, persist_result=stage.cached)
    return made(run)


@cache
def _task_of(name: str, stage: Stage) -> Task[..., Any]:
    return stage_task(stage)


def stage_tasks() -> dict[str, Task[..., Any]]:
    """Stage name -> its Prefect task, for every declared stage (made once a process)."""
    return {name: _task_of(name, s) for name, s in stages.STAGES.items()}
