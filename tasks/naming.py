"""Run names that never carry a credential: Prefect stores them in ``task_run.name`` /
``flow_run.name`` and in every event row, and prints them on the console.

``agloc.redact.run_name`` formats a template with the run's parameters redacted (URL user-info and
query values masked). Tasks pass it as ``task_run_name``, which Prefect calls with ``parameters=``;
a flow's ``flow_run_name`` callable gets no arguments, so ``flow_run_name`` reads the parameters
from ``prefect.runtime``.
"""

from __future__ import annotations

from collections.abc import Callable

from agloc.redact import run_name

task_run_name = run_name
"""``task_run_name=task_run_name("fetch tile {url}")``: the template with the parameters redacted."""


def flow_run_name(template: str) -> Callable[[], str]:
    """``flow_run_name=flow_run_name("agloc-{version} to {publish_to}")``: the template formatted with
    the flow run's parameters, each redacted."""
    name = run_name(template)

    def flow_name() -> str:
        from prefect.runtime import flow_run

        return name(parameters=dict(flow_run.parameters))

    flow_name.__name__ = flow_name.__qualname__ = f"flow_run_name({template!r})"
    return flow_name
