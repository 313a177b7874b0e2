"""Builds of one work folder through the Prefect flows: nothing edited, every cached stage is reused;
a tile edited in place between two builds (same id, same URL, no sha256 in the index) reaches the
release, and only what was built from it is rebuilt (#29 item 1: the cached copy of such a tile was
served as it was, and the release built from the old ALS)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytestmark = [pytest.mark.prefect, pytest.mark.slow]

CACHED = ("ingest ", "select tiles ", "ALS features ", "odometry ", "submaps ", "register ", "loop candidates ",
          "loop seq", "graph ")
"""Task run names of the stages with a cache across builds (fetch tile, loop consistency, package and
evaluate run every time: agloc.build.stages.TIMED_STAGES)."""


def _stage_states(timeout_s: float = 30.0) -> dict[str, str]:
    """Task run name -> state name of the newest build-sequence run, read back until every run is in a final
    state: the server records states from events in batches, so under load a run that finished (as Cached)
    can still read back as Running for a moment (a fresh clone's full suite did)."""
    import time

    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName, FlowRunFilter, FlowRunFilterId
    from prefect.client.schemas.sorting import FlowRunSort

    deadline = time.monotonic() + timeout_s
    while True:
        with get_client(sync_client=True) as c:
            run = c.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=["build-sequence"])),
                                   sort=FlowRunSort.EXPECTED_START_TIME_DESC, limit=1)[0]
            tasks = c.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[run.id])))
        states = {t.name: str(t.state.name) for t in tasks if t.state is not None}
        if all(t.state is not None and t.state.is_final() for t in tasks) or time.monotonic() > deadline:
            return states
        time.sleep(0.5)


def _patch_intensities(release: Path) -> np.ndarray:
    import laspy

    patches = sorted((release / "synthetic" / "seq01" / "als_patches").glob("*.la[sz]"))
    assert patches, f"no ALS patch in {release}"
    return np.concatenate([np.asarray(laspy.read(p).intensity) for p in patches])


def test_an_edited_tile_is_rebuilt_from_and_nothing_else(prefect_harness: str, tmp_path: Path) -> None:
    import laspy

    from agloc.synthetic import simulate
    from flows.build import build_city

    city = tmp_path / "city"
    simulate(city, length_m=60.0, seed=3, margin_m=40.0, als_spacing_m=0.5, camera_rate_hz=1.0)
    index = city / "als" / "index.geojson"
    doc = json.loads(index.read_text())
    for feature in doc["features"]:  # an index without checksums: the tiles are known by their URL only
        feature["properties"].pop("sha256", None)
    index.write_text(json.dumps(doc))
    work = tmp_path / "work"

    def build(name: str) -> tuple[Path, dict[str, str]]:
        result: Any = build_city(str(city / "city.yaml"), out_root=str(tmp_path / name), work_root=str(work),
                                 workers=2)
        release = Path(result["release"] if isinstance(result, dict) else result.release)
        return release, _stage_states()

    first, _ = build("first")
    second, states = build("second")
    cached = {n: s for n, s in states.items() if n.startswith(CACHED)}
    assert cached and all(s == "Cached" for s in cached.values()), cached  # nothing edited: nothing rebuilt
    assert {n.split(" seq01")[0] for n in cached} >= {"ingest", "select tiles", "ALS features", "odometry",
                                                     "submaps", "register", "graph"}
    before = _patch_intensities(second)
    assert np.array_equal(before, _patch_intensities(first))

    for tile in sorted((city / "als" / "tiles").glob("*.la[sz]")):  # the survey re-delivered in place
        las = laspy.read(tile)
        las.intensity = np.full(len(las.points), 65001, dtype=las.intensity.dtype)
        las.write(tile)
    assert 65001 not in set(before.tolist())

    third, states = build("third")
    print({n: s for n, s in sorted(states.items())})
    assert states["ALS features seq01"] != "Cached", states
    for stage in ("ingest seq01", "select tiles seq01", "odometry seq01", "submaps seq01"):
        assert states[stage] == "Cached", (stage, states)  # the tile index and the bag did not change
    assert all(s == "Cached" for n, s in states.items() if n.startswith("odometry seq01 chunk")), states
    after = _patch_intensities(third)
    assert len(after) and set(after.tolist()) == {65001}, "the release carries the edited tiles"
