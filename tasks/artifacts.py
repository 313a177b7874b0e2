"""Artifacts operators look at in the Prefect UI: progress, tables, reports. Keys are stable per
city and sequence so the UI shows each artifact's version history across builds."""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from uuid import UUID

from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)

from agloc.build import progress as events
from agloc.redact import redact
from agloc.types import JsonObject

PROGRESS_MIN_INTERVAL_S = 1.0
"""Seconds between two updates of one progress artifact: each is an API call, an event and a database
write on the server (the 1 km build made 233 of them; its temporary server spent 18 CPU s on about
1,200 such writes, on the 2 cores the build runs on), while the UI refreshes every few seconds."""

_DATA_URI = re.compile(r"(data:image/(?:png|jpeg);base64,[A-Za-z0-9+/=]+)")


def artifact_key(*parts: str) -> str:
    """Prefect artifact keys allow lower-case letters, digits and dashes only."""
    return re.sub(r"[^a-z0-9-]+", "-", "-".join(parts).lower()).strip("-")


def progress_reporter(key: str, description: str, *, scope: str = "", stage: str = "") -> Callable[[float, str], None]:
    """A progress callback for the library that updates one progress artifact, at most every 2 % and
    every ``PROGRESS_MIN_INTERVAL_S`` (the last update, 100 %, always), and tells the in-process watchers
    (the CLI's display, every call) through ``agloc.build.progress`` when ``stage`` is set."""
    artifact_id = create_progress_artifact(progress=0.0, key=key, description=redact(description))
    assert isinstance(artifact_id, UUID)  # the sync call returns the id, not a coroutine
    last = [0.0, time.monotonic()]

    def report(fraction: float, message: str) -> None:
        if stage:
            events.emit(scope, stage, fraction, message)
        pct = round(100.0 * max(0.0, min(1.0, fraction)), 1)
        now = time.monotonic()
        if (pct - last[0] >= 2.0 and now - last[1] >= PROGRESS_MIN_INTERVAL_S) or (pct >= 100.0 > last[0]):
            last[0], last[1] = pct, now
            update_progress_artifact(artifact_id=artifact_id, progress=pct,
                                     description=redact(f"{description}: {message}"))

    return report


def stage_progress(city: str, sequence: str, stage: str, description: str) -> Callable[[float, str], None]:
    """The progress artifact ``<city>-<sequence>-<stage>-progress`` of one stage, also fed to the CLI."""
    return progress_reporter(artifact_key(city, sequence, stage, "progress"), description,
                             scope=f"{city}/{sequence}", stage=stage)


def table(key: str, rows: list[JsonObject], description: str) -> None:
    clean = [{k: redact(v) if isinstance(v, str) else v for k, v in r.items()} for r in rows]
    create_table_artifact(table=clean, key=key, description=redact(description))


def markdown(key: str, text: str, description: str) -> None:
    """A Markdown artifact, redacted; embedded images (data URIs) pass untouched, since their base64
    could match a credential pattern by chance and a masked image is a broken one."""
    parts = _DATA_URI.split(text)
    clean = "".join(p if i % 2 else redact(p) for i, p in enumerate(parts))
    create_markdown_artifact(markdown=clean, key=key, description=redact(description))
