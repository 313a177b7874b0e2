"""Setting up a Prefect server for agloc: work pool, concurrency limit, failure alerts, deployments.

``agloc deploy`` calls :func:`deploy`. Everything here is idempotent: running it again after
editing ``deployments/prefect.yaml`` updates the deployments, the alert and the limit in place.

Failure alerts go to the operator's webhook (``--notify-url``: Slack-compatible incoming webhooks,
a chat bridge or any HTTP endpoint taking JSON) through one notification block, ``agloc-alerts``,
by two routes, one per way a run can end badly:

- **Failed** (the flow raised: a bad input, a stage error): the deployment flows' own
  ``on_failure`` hook (:func:`notify_failed_run`) posts the run's name, state and message from the
  flow-run process, as soon as the run is Failed. It does not depend on the server's event
  pipeline, which in Prefect 3 does not deliver every state event to automations (seen here:
  the same failed run alerted in some runs and not in others; PrefectHQ/prefect#21932 describes
  flow-run events missing from trigger evaluation).
- **Crashed** (the process was killed, ran out of memory, or its worker vanished: no code of the
  run is left to report it): a Prefect automation, *agloc: deployment run crashed*, posts it from
  the server. The UI shows each firing under Automations and in the event feed.

Who records a run as Crashed when nothing of it is left to: the worker, when the flow-run process
it started exits without a final state (``kill -9``, an out-of-memory kill: seconds after the kill,
now that no orphan holds the process's output open), and, where the worker is gone too (its machine
or container lost) or the process hangs, a second automation, *agloc: flow run without heartbeat*
(:func:`ensure_heartbeat_watch`, Prefect's zombie-flow recipe): the deployments' runs send a heartbeat
every ``HEARTBEAT_S`` seconds (``PREFECT_FLOWS_HEARTBEAT_FREQUENCY`` in ``deployments/prefect.yaml``)
and a run that sends none for ``HEARTBEAT_GRACE_S`` seconds, without ending, is set Crashed, which
the crash alert then posts. ``agloc deploy`` creates it whether or not alerts are asked for.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from agloc.errors import AglocError
from agloc.redact import redact
from agloc.serve import DEFAULT_POOL, _prefect_cli, agloc_home, prepare_server

ALERT_AUTOMATION = "agloc: deployment run crashed"
OLD_ALERT_AUTOMATIONS = ("agloc: deployment run failed",)  # what earlier versions created
ALERT_BLOCK = "agloc-alerts"
HEARTBEAT_AUTOMATION = "agloc: flow run without heartbeat"
HEARTBEAT_S = 30
"""Seconds between a deployment run's heartbeats (Prefect's minimum; its default is 180); the value
``deployments/prefect.yaml`` gives ``PREFECT_FLOWS_HEARTBEAT_FREQUENCY`` (a test keeps them equal)."""
HEARTBEAT_GRACE_S = 90
"""Seconds without a heartbeat after which a run that has not ended is set Crashed: three missed
heartbeats (a stage holding the GIL for seconds delays one, never three)."""


def _is_private(url: str) -> bool:
    host = urlsplit(url).hostname or ""
    try:
        addrs = {str(ai[4][0]).split("%")[0] for ai in socket.getaddrinfo(host, None)}
    except OSError:
        return False
    return any(ipaddress.ip_address(a).is_private or ipaddress.ip_address(a).is_loopback for a in addrs)


def ensure_failure_alert(notify_url: str) -> str:
    """The webhook block (used by :func:`notify_failed_run` for failed runs) and the automation that
    posts every crashed deployment run to it; returns the automation's id."""
    from prefect.automations import Automation
    from prefect.blocks.notifications import CustomWebhookNotificationBlock
    from prefect.events.actions import SendNotification
    from prefect.events.schemas.automations import EventTrigger, Posture

    if urlsplit(notify_url).scheme not in ("http", "https"):
        raise AglocError(f"--notify-url {redact(notify_url)}: an http(s) URL is needed")
    block = CustomWebhookNotificationBlock(
        name="agloc", url=notify_url, method="POST",
        json_data={"text": "{{subject}}: {{body}}", "subject": "{{subject}}", "body": "{{body}}"},
        # an operator's own address on the private network or this machine is a deliberate target
        allow_private_urls=_is_private(notify_url))
    block_id = block.save(ALERT_BLOCK, overwrite=True)
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:  # replace, so a second deploy leaves one automation
        for name in (ALERT_AUTOMATION, *OLD_ALERT_AUTOMATIONS):
            for old in client.read_automations_by_name(name=name):
                client.delete_automation(old.id)
    automation: Any = Automation(
        name=ALERT_AUTOMATION,
        description="Posts every crashed agloc deployment run (scheduled or by hand) to the operator; failed "
                    "runs are posted by the flows' own failure hook.",
        trigger=EventTrigger(
            expect={"prefect.flow-run.Crashed"},
            match={"prefect.resource.id": "prefect.flow-run.*"},
            match_related={"prefect.resource.role": "deployment"},
            posture=Posture.Reactive, threshold=1),
        actions=[SendNotification(
            block_document_id=block_id,
            subject="agloc: {{ flow.name }} run {{ flow_run.name }} is {{ flow_run.state.name }}",
            body="Deployment {{ deployment.name }}, flow run {{ flow_run.name }} ({{ flow_run.id }}) ended "
                 "{{ flow_run.state.name }}: {{ flow_run.state.message }}")],
    ).create()
    return str(automation.id)


def ensure_heartbeat_watch() -> str:
    """The automation that sets Crashed a flow run that stopped sending heartbeats without ending
    (its process and its worker gone, or hung); returns its id. Replaces an earlier one of that name."""
    from datetime import timedelta

    from prefect.automations import Automation
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.objects import StateType
    from prefect.events.actions import ChangeFlowRunState
    from prefect.events.schemas.automations import EventTrigger, Posture

    with get_client(sync_client=True) as client:
        for old in client.read_automations_by_name(name=HEARTBEAT_AUTOMATION):
            client.delete_automation(old.id)
    ended = {f"prefect.flow-run.{s}" for s in ("Completed", "Failed", "Cancelled", "Crashed")}
    automation: Any = Automation(
        name=HEARTBEAT_AUTOMATION,
        description=f"Sets Crashed a flow run that sent no heartbeat for {HEARTBEAT_GRACE_S} s without ending "
                    "(its process and worker gone, or hung); the crash alert then posts it.",
        trigger=EventTrigger(
            after={"prefect.flow-run.heartbeat"},
            expect={"prefect.flow-run.heartbeat", *ended},
            match={"prefect.resource.id": "prefect.flow-run.*"},
            for_each={"prefect.resource.id"},
            posture=Posture.Proactive, threshold=1, within=timedelta(seconds=HEARTBEAT_GRACE_S)),
        actions=[ChangeFlowRunState(
            state=StateType.CRASHED,
            message=f"no heartbeat for {HEARTBEAT_GRACE_S} s: the flow-run process and its worker are gone, or "
                    "it hangs (agloc: flow run without heartbeat)")],
    ).create()
    return str(automation.id)


@dataclass(frozen=True)
class Deployed:
    """What :func:`deploy` registered: the server, the folder flow runs start in, the deployments'
    names and the automations' ids (the alert's None without a notify URL)."""

    api: str
    home: str
    deployments: list[str]
    alert_automation: str | None
    heartbeat_automation: str


def deploy(*, prefect_file: str | Path | None = None, pool: str = DEFAULT_POOL, tile_limit: int | None = None,
           notify_url: str | None = None) -> Deployed:
    """Pool, tile concurrency limit, every deployment of ``prefect.yaml`` with its schedule (registered
    from the repository root), the failure alert (with ``notify_url``) and the heartbeat watch."""
    from prefect.settings import PREFECT_API_URL

    api = PREFECT_API_URL.value()
    if not api:
        raise AglocError("PREFECT_API_URL is not set: deployments need a running server (agloc serve prints it)")
    home = agloc_home()
    pf = Path(prefect_file).resolve() if prefect_file else home / "deployments" / "prefect.yaml"
    env = {**os.environ, "PREFECT_API_URL": str(api), "AGLOC_HOME": str(home)}
    prepare_server(env, pool=pool, tile_limit=tile_limit)
    res = subprocess.run([*_prefect_cli(), "--no-prompt", "deploy", "--all", "--prefect-file", str(pf)], cwd=home,
                         env=env, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise AglocError(f"prefect deploy --prefect-file {pf} failed: {(res.stderr or res.stdout).strip()[-600:]}")
    names = _deployment_names(pf)
    alert = ensure_failure_alert(notify_url) if notify_url else None
    watch = ensure_heartbeat_watch()
    return Deployed(api=str(api), home=str(home), deployments=names, alert_automation=alert,
                    heartbeat_automation=watch)


def _deployment_names(prefect_file: Path) -> list[str]:
    import yaml

    doc = yaml.safe_load(prefect_file.read_text())
    return [d["name"] for d in doc.get("deployments", [])]


def notify_failed_run(flow: Any, flow_run: Any, state: Any) -> None:
    """Prefect ``on_failure`` hook of the deployment flows: post a failed deployment run to the
    operator's webhook block, when ``agloc deploy --notify-url`` saved one.

    Only a deployment's own run posts (a subflow's failure fails its parent, which posts once; an
    ``agloc build`` in a terminal has its user watching). The message is redacted like the logs."""
    if getattr(flow_run, "deployment_id", None) is None:
        return
    from prefect.blocks.notifications import CustomWebhookNotificationBlock

    try:
        block: Any = CustomWebhookNotificationBlock.load(ALERT_BLOCK)
    except ValueError:  # no block saved: nobody asked for alerts
        return
    deployment = ""
    try:
        from prefect.client.orchestration import get_client

        with get_client(sync_client=True) as client:
            deployment = client.read_deployment(flow_run.deployment_id).name
    except Exception:  # noqa: BLE001 - the alert matters more than the deployment's name
        deployment = str(flow_run.deployment_id)
    state_name = getattr(state, "name", "Failed")
    subject = f"agloc: {flow.name} run {flow_run.name} is {state_name}"
    body = redact(f"Deployment {deployment}, flow run {flow_run.name} ({flow_run.id}) ended {state_name}: "
                  f"{getattr(state, 'message', '') or ''}")
    block.notify(body=body, subject=subject)


def end_nested_runs(flow: Any, flow_run: Any, state: Any) -> None:
    """Prefect ``on_cancellation`` and ``on_crashed`` hook of the deployment flows: the flow runs
    nested in a stopped deployment run (build-city, build-sequence) and the task runs of the whole
    tree end as the run did, Cancelled or Crashed, instead of showing Running in the UI.

    The subflows run in the deployment run's own process. When that process ends the stop itself,
    their engines report Cancelled and this finds nothing left to do. When the worker has to kill
    it (a cancel the process did not answer within the worker's 30 s grace, ``kill -9``, an
    out-of-memory kill) nothing of them reports: the server's cleanup reaches a cancelled run's
    subflows a loop or two later, one level of nesting a loop, and a crashed run's never. The worker
    runs this hook once the process is gone, before it records the run's own final state; only a
    deployment's run acts (a subflow's ending is its parent's, and ``agloc build`` ends its own)."""
    if getattr(flow_run, "deployment_id", None) is None:
        return
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        FlowRunFilter,
        FlowRunFilterId,
        FlowRunFilterParentFlowRunId,
        TaskRunFilter,
        TaskRunFilterState,
        TaskRunFilterStateType,
    )
    from prefect.client.schemas.objects import StateType
    from prefect.states import Cancelled, Crashed

    cancelled = state.type in (StateType.CANCELLING, StateType.CANCELLED)
    reason = "" if cancelled else (state.message or "")
    message = redact(f"the deployment run {flow_run.name} was {'cancelled' if cancelled else 'crashed'}"
                     + (f": {reason}" if reason else ""))

    def ended() -> Any:
        return Cancelled(message=message) if cancelled else Crashed(message=message)

    open_types = [StateType.PENDING, StateType.RUNNING, StateType.SCHEDULED, StateType.PAUSED,
                  StateType.CANCELLING]
    with get_client(sync_client=True) as client:
        tree = [flow_run.id]
        parents = [flow_run.id]
        while parents:  # build-synthetic -> build-city -> build-sequence, one level a call
            children = client.read_flow_runs(flow_run_filter=FlowRunFilter(
                parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=parents)))
            parents = [r.id for r in children]
            tree += parents
            for run in children:
                if run.state is None or run.state.type in open_types:
                    client.set_flow_run_state(run.id, ended(), force=True)
        for task_run in client.read_task_runs(
                flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=tree)),
                task_run_filter=TaskRunFilter(state=TaskRunFilterState(type=TaskRunFilterStateType(any_=open_types)))):
            client.set_task_run_state(task_run.id, ended(), force=True)
