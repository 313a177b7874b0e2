"""Odometry chunks are the unit of resume: through the Prefect runner, a chunk that finished is reused
and only the unfinished one runs again (the SIGKILL build of tests/test_flows.py, at chunk level)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

pytestmark = [pytest.mark.prefect, pytest.mark.slow]


@pytest.fixture(scope="module")
def chunked_city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 70 m synthetic drive whose odometry runs as two chunks of ~35 m with a 10 m overlap."""
    from agloc.synthetic import simulate

    out = tmp_path_factory.mktemp("chunked-city")
    simulate(out, length_m=70.0, seed=2, margin_m=40.0, als_spacing_m=0.5, camera_rate_hz=1.0)
    city_file = out / "city.yaml"
    doc = yaml.safe_load(city_file.read_text())
    doc.setdefault("processing", {}).setdefault("odometry", {}).update(
        {"chunk_length_m": 35.0, "chunk_overlap_m": 10.0})
    city_file.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def _odometry_flow(city_file: str, work_root: str) -> dict[str, Any]:
    from prefect import flow

    from agloc.build.context import SequenceContext
    from flows.build import PrefectRunner

    @flow(name="odometry-chunks")
    def odometry_only() -> dict[str, Any]:
        """The odometry part of ``run_sequence_stages`` on the Prefect runner (ingest, plan, chunks, join)."""
        ctx = SequenceContext(Path(city_file), "seq01", Path(work_root))
        ctx.ensure_generation()
        runner = PrefectRunner(ctx)
        runner.call("ingest", ctx)
        plan = runner.call("plan_chunks", ctx)
        chunks = runner.map("odometry_chunk", {"chunk": plan}, {"ctx": ctx}, "odometry chunks")
        odo = runner.call("odometry", ctx, chunks)
        return {"reused": dict(runner.reused), "odometry": odo, "chunks": chunks}

    return odometry_only()


def test_resume_reruns_only_the_unfinished_chunk(prefect_harness: str, chunked_city: Path, tmp_path: Path) -> None:
    from agloc.build.context import SequenceContext
    from agloc.build.steps import load_odometry

    city_file, work = str(chunked_city / "city.yaml"), tmp_path / "work"
    first = _odometry_flow(city_file, str(work))
    assert first["odometry"].chunks == 2 and first["reused"]["odometry_chunk"] == "0/2"
    ctx = SequenceContext(Path(city_file), "seq01", work)
    w = ctx.layout
    before = load_odometry(ctx)
    c0, c1 = w.odometry_chunk(0), w.odometry_chunk(1)
    stamps0 = {p: p.stat().st_mtime_ns for p in [*c0.files(), *c0.clouds.glob("*.npz")]}

    # chunk 1 did not finish (a build killed while it ran): its summary, written last, is not there
    c1.summary.unlink()
    again = _odometry_flow(city_file, str(work))
    assert again["reused"]["ingest"] is True and again["reused"]["plan_chunks"] is True
    assert again["reused"]["odometry_chunk"] == "1/2", again["reused"]
    assert {p: p.stat().st_mtime_ns for p in stamps0} == stamps0, "the finished chunk is not run again"
    assert c1.summary.is_file()
    after = load_odometry(ctx)
    assert np.allclose(after.keyframes.stamps, before.keyframes.stamps)
    assert np.allclose(after.keyframes.poses, before.keyframes.poses, atol=1e-6)
    junction = json.loads(w.odometry_summary.read_text())["junctions"]
    assert len(junction) == 1 and junction[0]["overlap_scans"] > 10
    # the joined keyframes cite both chunks' clouds
    clouds = json.loads(w.clouds_index.read_text())
    assert any("/chunks/000/" in p for p in clouds) and any("/chunks/001/" in p for p in clouds)

    # nothing changed: every stage is served from the cache
    third = _odometry_flow(city_file, str(work))
    assert third["reused"]["odometry_chunk"] == "2/2" and third["reused"]["odometry"] is True
