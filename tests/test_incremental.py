"""Incremental releases (#30 item 2): the next version of a release that adds a drive rebuilds only
that drive. The stage caches key on the sequence's own configuration (the city file without the other
sequences, the release version or the splits), never on the whole city file, and the package stage
is cached in the work folder like every other stage, each release getting a copy of the tree."""

from __future__ import annotations

import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]

CACHED = ("ingest ", "select tiles ", "ALS features ", "odometry ", "submaps ", "register ", "loop candidates ",
          "loop seq", "graph ", "package ")
"""Task run names of the stages with a cache across builds (tests/test_rebuild.py's, and packaging)."""


def _city_doc() -> dict[str, Any]:
    return yaml.safe_load((ROOT / "cities" / "synthetic.yaml").read_text())


def _write(path: Path, doc: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_a_sequence_keys_on_its_own_configuration(tmp_path: Path) -> None:
    """Adding a sequence, reordering them, a new release version or new held-out regions leave a
    sequence's configuration digest and its stages' cache keys as they were; a processing parameter,
    the sequence's own split or its bag change them."""
    from agloc.build.context import SequenceContext
    from agloc.io.atomic import write_bytes_atomic
    from tasks.caching import stage_digest

    base = _city_doc()
    second = {**base["sequences"][0], "name": "seq02", "bag": "../data/synthetic/bags/seq02.bag", "split": "train"}
    grown = {**base, "sequences": [second, base["sequences"][0]], "release": {**base["release"], "version": "0.2.0"}}
    grown["processing"] = {"splits": {"regions": [{"name": "held", "split": "val",
                                                  "polygon_m": [[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]]}]}}
    variants = {
        "base": base,
        "grown": grown,
        "voxel": {**base, "processing": {"odometry": {"voxel_size_m": 0.4}}},
        "split": {**base, "sequences": [{**base["sequences"][0], "split": "train"}]},
        "bag": {**base, "sequences": [{**base["sequences"][0], "bag": "../data/synthetic/bags/other.bag"}]},
    }
    work = tmp_path / "work"
    digests, keys = {}, {}
    for name, doc in variants.items():
        ctx = SequenceContext(_write(tmp_path / f"{name}.yaml", doc), "seq01", work)
        if name == "base":
            ctx.ensure_generation()
            ctx.layout.ingest.mkdir(parents=True)
            write_bytes_atomic(ctx.layout.initial, b"# stamp x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n")
        digests[name] = ctx.config_digest
        keys[name] = stage_digest("plan_chunks", {"ctx": ctx})
    assert keys["base"] is not None
    assert digests["grown"] == digests["base"] and keys["grown"] == keys["base"]
    for changed in ("voxel", "split", "bag"):
        assert digests[changed] != digests["base"] and keys[changed] != keys["base"], changed


def _newest_sequence_runs(since: datetime) -> dict[str, Any]:
    """Sequence name -> its build-sequence flow run started after ``since`` (the newest of each)."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName
    from prefect.client.schemas.sorting import FlowRunSort

    with get_client(sync_client=True) as c:
        runs = c.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=["build-sequence"])),
                                sort=FlowRunSort.EXPECTED_START_TIME_DESC, limit=20)
    out: dict[str, Any] = {}
    for r in runs:
        if r.start_time is not None and r.start_time >= since:
            out.setdefault(r.name.split("/")[-1], r)
    return out


def _task_states(run_id: Any) -> dict[str, str]:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    with get_client(sync_client=True) as c:
        tasks = c.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[run_id])))
    return {t.name: str(t.state.name) for t in tasks if t.state is not None}


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.prefect
@pytest.mark.slow
def test_the_next_release_that_adds_a_drive_builds_only_that_drive(prefect_harness: str, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Release 0.1.0 of one drive, then 0.2.0 of the same city file with a second drive, in the same
    work root: in 0.2.0 every cached stage of seq01 (packaging included) is Cached in the Prefect API
    and none of seq02's; seq01's released files are byte for byte 0.1.0's; both releases verify, and
    0.1.0 is untouched."""
    from agloc.release.tree import verify_release
    from agloc.synthetic import simulate
    from flows.build import build_release

    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    city_dir = tmp_path / "city"
    simulate(city_dir, length_m=60.0, seed=2, margin_m=40.0, als_spacing_m=0.5, camera_rate_hz=1.0,
             lidar_azimuth_step_deg=2.0)
    bags = city_dir / "bags"
    os.link(bags / "seq01.bag", bags / "seq02.bag")  # the same drive under another name: its own work
    os.link(bags / "seq01_span.txt", bags / "seq02_span.txt")
    city_file = city_dir / "city.yaml"
    doc = yaml.safe_load(city_file.read_text())
    processing = doc.setdefault("processing", {})
    processing.setdefault("submaps", {}).update({"length_m": 25.0, "overlap_m": 5.0})
    processing.setdefault("odometry", {})["num_threads"] = 1
    processing.setdefault("registration", {})["num_threads"] = 1
    _write(city_file, doc)
    out, work = tmp_path / "releases", tmp_path / "work"

    first = build_release(city_files=[str(city_file)], version="0.1.0", out_root=str(out), work_root=str(work),
                          workers=1)
    v1 = Path(first.release)
    before = _files(v1)

    # the operator adds a drive to the same city file and builds the next version
    doc["sequences"].append({**doc["sequences"][0], "name": "seq02", "bag": "bags/seq02.bag",
                             "span_file": "bags/seq02_span.txt"})
    _write(city_file, doc)
    since = datetime.now(UTC)
    second = build_release(city_files=[str(city_file)], version="0.2.0", out_root=str(out), work_root=str(work),
                           workers=1)
    v2 = Path(second.release)

    runs = _newest_sequence_runs(since)
    assert set(runs) == {"seq01", "seq02"}, runs
    old, new = _task_states(runs["seq01"].id), _task_states(runs["seq02"].id)
    cached = {n: s for n, s in old.items() if n.startswith(CACHED)}
    print("seq01:", sorted(old.items()), "\nseq02:", sorted(new.items()))
    assert {n.split(" seq01")[0] for n in cached} >= {"ingest", "select tiles", "ALS features", "odometry",
                                                     "submaps", "register", "graph", "package"}
    assert all(s == "Cached" for s in cached.values()), cached
    assert not [n for n, s in new.items() if s == "Cached"], new  # the new drive is built
    reused = {s.sequence: s.reused for s in second.sequences}
    assert reused["seq01"]["package"] is True and reused["seq02"]["package"] is False, reused

    seq01 = "synthetic/seq01/"
    assert {p: b for p, b in _files(v2).items() if p.startswith(seq01)} == \
        {p: b for p, b in before.items() if p.startswith(seq01)}
    assert any(p.startswith("synthetic/seq02/") for p in _files(v2))
    assert verify_release(v2).ok, verify_release(v2).problems[:3]
    assert _files(v1) == before and verify_release(v1).ok  # the published 0.1.0 is never rewritten


def test_the_code_key_is_the_source_a_stage_can_run(tmp_path: Path) -> None:
    """The stages' code version covers every module they can run, a worker started by its module
    name included, and leaves out code no stage reaches: an edit to the command line or the
    benchmarks' scoring keeps every cache key, an edit to the odometry or the configuration's
    defaults changes them all."""
    import shutil

    import agloc
    from tasks.caching import code_digest, stage_code_modules

    used = set(stage_code_modules())
    assert {"agloc.build.steps", "agloc.config", "agloc.frontend.odometry", "agloc.als.features",
            "agloc.frontend.keyframe_worker", "agloc.release.package", "agloc"} <= used
    assert not {"agloc.cli", "agloc.serve", "agloc.bench.global_localization", "agloc.release.splits"} & used

    src = tmp_path / "agloc"
    shutil.copytree(Path(agloc.__file__).parent, src, ignore=shutil.ignore_patterns("__pycache__"))
    before = code_digest(src, agloc.__version__)
    for unused in ("cli.py", "bench/global_localization.py"):
        with open(src / unused, "a") as fh:
            fh.write("\n# an edit no stage runs\n")
    (src / "build" / "a_new_model.py").write_text('"""A module nothing imports."""\n')
    assert code_digest(src, agloc.__version__) == before
    assert code_digest(src, "0.0.0-other") != before
    for used_file in ("frontend/odometry.py", "config.py"):
        text = (src / used_file).read_text()
        (src / used_file).write_text(text + "\n# an edit a stage runs\n")
        assert code_digest(src, agloc.__version__) != before, used_file
        (src / used_file).write_text(text)
    assert code_digest(src, agloc.__version__) == before


def test_stage_results_persist_under_the_work_root_unless_the_operator_chose(tmp_path: Path,
                                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A deployment run's flow-run process keeps the sequence's stage results beside its work files
    (``WORK/prefect-results``); a place the operator set (``PREFECT_LOCAL_STORAGE_PATH``, as ``agloc build``
    and the worker image do) is left alone."""
    from flows.build import results_storage

    monkeypatch.delenv("PREFECT_LOCAL_STORAGE_PATH", raising=False)
    storage = results_storage(tmp_path / "work")
    assert storage == (tmp_path / "work" / "prefect-results").resolve()
    monkeypatch.setenv("PREFECT_LOCAL_STORAGE_PATH", str(tmp_path / "mine"))
    assert results_storage(tmp_path / "work") is None
