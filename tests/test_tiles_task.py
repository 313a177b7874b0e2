"""The Prefect tile-download task: its settings, and its logic through ``.fn()``."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from prefect.logging import disable_run_logger

from agloc.als.download import FetchLimits
from tasks.tiles import TILE_DOWNLOAD_TAG, FetchTileParameters, fetch_tile, tile_cache_path


def test_task_settings() -> None:
    assert TILE_DOWNLOAD_TAG in fetch_tile.tags
    # no Prefect timeout (it cannot interrupt a thread); the library's download deadline bounds a fetch
    assert fetch_tile.retries == 2 and fetch_tile.timeout_seconds is None
    name: Any = fetch_tile.task_run_name  # Prefect calls it with parameters=
    assert callable(name)
    shown = name(parameters={"url": "https://h/t.laz?X-Amz-Signature=abc123secret&X-Amz-Security-Token=tok987"})
    assert shown == "fetch tile https://h/t.laz?X-Amz-Signature=***&X-Amz-Security-Token=***"


def test_fetch_tile_fn_and_outputs(tmp_path: Path) -> None:
    src = tmp_path / "t.laz"
    src.write_bytes(b"LASF" + bytes(500))
    sha = hashlib.sha256(src.read_bytes()).hexdigest()
    params: FetchTileParameters = {"url": src.as_uri(), "sha256": sha, "cache_dir": str(tmp_path / "cache"),
                              "limits": FetchLimits(("file",), max_bytes=10_000)}
    expected = tile_cache_path(params)
    assert not expected.exists()
    with disable_run_logger():
        out = fetch_tile.fn(**params)
        assert fetch_tile.fn(**params) == out  # second call: from the library's cache
    assert Path(out) == expected and expected.read_bytes() == src.read_bytes()
