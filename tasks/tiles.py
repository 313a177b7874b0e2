"""ALS tile download: one Prefect task per tile, over ``agloc.als.download.fetch``.

The ``agloc-tile-download`` tag carries a Prefect concurrency limit so that however many city builds
run, they do not flood a public server; create it once per Prefect server::

    prefect concurrency-limit create agloc-tile-download 4

Prefect retries come on top of the library's own (HTTP 5xx, cut connections, with Range resume): they
cover a whole failed fetch, e.g. a checksum that still fails after the library's one re-download
while the server is being fixed. The run name is the URL redacted (``agloc.redact.run_name``): a
presigned URL's signature and session token never reach the console or the server's
``task_run.name`` and event rows. The task keeps no Prefect result cache: the library's own cache
(keyed by URL and checksum, verified on every use) makes a second build download nothing, and a
Prefect cache could hand back the path of a cached file that has since been removed.
"""

from __future__ import annotations

from pathlib import Path
from typing import TypedDict

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from agloc.als.download import FetchLimits, cache_path, fetch_with_stats
from agloc.redact import redact, run_name

TILE_DOWNLOAD_TAG = "agloc-tile-download"


class FetchTileParameters(TypedDict):
    """:func:`fetch_tile`'s parameters, as a task run's bound arguments."""

    url: str
    sha256: str | None
    cache_dir: str
    limits: FetchLimits


def tile_cache_path(p: FetchTileParameters) -> Path:
    """Where the tile of task parameters ``p`` lands in the cache."""
    return cache_path(p["url"], p.get("sha256"), p["cache_dir"])


@task(name="fetch-tile", task_run_name=run_name("fetch tile {url}"), tags=[TILE_DOWNLOAD_TAG], retries=2,
      retry_delay_seconds=[30, 120], retry_jitter_factor=0.5,
      cache_policy=NO_CACHE)
def fetch_tile(url: str, sha256: str | None, cache_dir: str, limits: FetchLimits) -> str:
    """Fetch one tile into ``cache_dir`` (verified, resumable); returns the local path.

    ``limits`` are ``agloc.als.download.city_fetch_limits(city)``.
    """
    stats = fetch_with_stats(url, cache_dir, sha256=sha256, limits=limits)
    log = get_run_logger()
    if stats.cached:
        log.info("tile %s: in the cache (%s)", redact(url), stats.path.name)
    else:
        log.info("tile %s: downloaded %d bytes in %d attempt(s), sha256 %s", redact(url), stats.bytes_downloaded,
                 stats.attempts, "verified" if sha256 else "not given by the index")
    return str(stats.path)
