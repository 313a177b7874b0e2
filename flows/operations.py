"""Setting up a Prefect server for agloc: work pool, concurrency limit, failure alerts, deployments.

``agloc deploy`` calls :func:`deploy`. Everything here is idempotent: running it again after
editing ``deployments/prefect.yaml`` updates the deployments, the alert and the limit in place.

Failure alerts are a Prefect automation: when a flow run of any deployment ends Failed or
Crashed (a scheduled run included), a notification block posts the run's name, state and message
to the operator's webhook (``--notify-url``: Slack-compatible incoming webhooks, a chat bridge or
any HTTP endpoint taking JSON). The UI shows each firing under Automations and in the event feed.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import subprocess
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from agloc.errors import AglocError
from agloc.redact import redact
from agloc.serve import DEFAULT_POOL, _prefect_cli, agloc_home, prepare_server

ALERT_AUTOMATION = "agloc: deployment run failed"
ALERT_BLOCK = "agloc-alerts"


def _is_private(url: str) -> bool:
    host = urlsplit(url).hostname or ""
    try:
        addrs = {str(ai[4][0]).split("%")[0] for ai in socket.getaddrinfo(host, None)}
    except OSError:
        return False
    return any(ipaddress.ip_address(a).is_private or ipaddress.ip_address(a).is_loopback for a in addrs)


def ensure_failure_alert(notify_url: str) -> str:
    """The webhook block and the automation that posts every failed or crashed deployment run to it;
    returns the automation's id."""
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
        for old in client.read_automations_by_name(name=ALERT_AUTOMATION):
            client.delete_automation(old.id)
    automation: Any = Automation(
        name=ALERT_AUTOMATION,
        description="Posts every failed or crashed agloc deployment run (scheduled or by hand) to the operator.",
        trigger=EventTrigger(
            expect={"prefect.flow-run.Failed", "prefect.flow-run.Crashed"},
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


def deploy(*, prefect_file: str | Path | None = None, pool: str = DEFAULT_POOL, tile_limit: int | None = None,
           notify_url: str | None = None) -> dict[str, Any]:
    """Pool, tile concurrency limit, failure alert (with ``notify_url``), then every deployment of
    ``prefect.yaml`` with its schedule, registered from the repository root."""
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
    return {"api": str(api), "home": str(home), "deployments": names, "alert_automation": alert}


def _deployment_names(prefect_file: Path) -> list[str]:
    import yaml

    doc = yaml.safe_load(prefect_file.read_text())
    return [d["name"] for d in doc.get("deployments", [])]
