"""The stage graph: a consistent declaration, the picture in the docs, cache keys from declared reads."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agloc.build.stages import (
    SEQUENCE_STAGES,
    STAGES,
    TIMED_STAGES,
    check_declaration,
    mermaid,
    missing_outputs,
    read_paths,
    reused_text,
    write_paths,
)

ROOT = Path(__file__).resolve().parents[1]


def test_declaration_is_a_dag_over_known_files() -> None:
    check_declaration()
    assert [s.name for s in SEQUENCE_STAGES][:2] == ["ingest", "select_tiles"]
    assert "odometry" in STAGES["als_features"].beside
    assert STAGES["register_submaps"].per == "ALS window"


def test_reused_column_names_declared_stages() -> None:
    """The build table's "reused" column: a timings entry names the cached stages inside it."""
    assert {s for stages in TIMED_STAGES.values() for s in stages} <= set(STAGES)
    reused: dict[str, bool | str] = {"ingest": True, "select_tiles": False, "register_submaps": "5/6",
                                     "loop_candidates": True, "register_loops": "0/2", "graph": False}
    assert reused_text("ingest", reused) == "yes"
    assert reused_text("tiles", reused) == ""
    assert reused_text("registration", reused) == "5/6"
    assert reused_text("loops", reused) == "loop_candidates"
    assert reused_text("loops", {"loop_candidates": True, "register_loops": "1/2"}) == "loop_candidates, register_loops 1/2"
    # every stage of an entry reused, every item of its mapped ones: "yes"
    assert reused_text("loops", {"loop_candidates": True, "register_loops": "2/2"}) == "yes"
    assert reused_text("odometry", {"plan_chunks": True, "odometry_chunk": "4/4", "odometry": True}) == "yes"
    assert reused_text("odometry", {"plan_chunks": True, "odometry_chunk": "3/4", "odometry": False}) == \
        "plan_chunks, odometry_chunk 3/4"
    assert reused_text("graph", reused) == reused_text("als_wait", reused) == ""


def test_every_stage_has_a_prefect_task_cached_as_declared() -> None:
    from agloc.build.context import SequenceContext
    from flows.build import PrefectRunner

    runner = PrefectRunner(SequenceContext(ROOT / "cities" / "synthetic.yaml", "seq01", ROOT / "data" / "work"))
    assert set(runner.tasks) == set(STAGES)
    for s in SEQUENCE_STAGES:
        # a cached stage's result persists for the next run; the others run every time
        assert bool(runner.tasks[s.name].persist_result) == s.cached, s.name
    assert runner.tasks["graph"].name == "pose-graph"  # the declared task, not one made around the function


TOY_FILE = "toy.json"


def count_keyframes(ctx) -> int:  # noqa: ANN001 - the toy stage of the next test
    """The whole of a new stage: read a work file, write one, return a summary."""
    from agloc.io.work_files import read_lidar_tum

    n = len(read_lidar_tum(ctx.layout.keyframes))
    (ctx.work / TOY_FILE).write_text(str(n))
    return n


@pytest.fixture
def toy_stage(monkeypatch: pytest.MonkeyPatch):  # noqa: ANN201
    """``SEQUENCE_STAGES`` with one more stage: its function and its declaration, nothing else."""
    from agloc.build import stages

    toy = stages.Stage("count_keyframes", "the odometry's keyframes counted", run=count_keyframes,
                       reads=("keyframes",), after=("odometry",))
    declared = (*stages.SEQUENCE_STAGES, toy)
    stages.check_declaration(declared)
    for name, value in (("SEQUENCE_STAGES", declared), ("STAGES", {s.name: s for s in declared}),
                        ("TIMED_STAGES", stages.timed_stages(declared)),
                        ("TIMINGS", tuple(dict.fromkeys(s.timed_as for s in declared)))):
        monkeypatch.setattr(stages, name, value)
    return toy


class _Canned:
    """A runner whose orchestrated stages answer from a table (their order recorded) and whose other
    stages run for real on the local runner."""

    def __init__(self, answers: dict[str, Any]) -> None:
        from agloc.build.pipeline import LocalRunner

        self.answers, self.local = answers, LocalRunner(1)
        self.order: list[str] = []

    def call(self, stage: str, *args: Any, **kwargs: Any) -> Any:
        self.order.append(stage)
        return self.answers[stage] if stage in self.answers else self.local.call(stage, *args, **kwargs)

    def submit(self, stage: str, *args: Any, **kwargs: Any) -> Any:
        from concurrent.futures import Future

        fut: Future[Any] = Future()
        fut.set_result(self.call(stage, *args, **kwargs))
        return fut

    def beside(self, branch: Any) -> Any:
        from concurrent.futures import Future

        fut: Future[Any] = Future()
        fut.set_result(branch())
        return fut

    def map(self, stage: str, mapped: dict[str, list[Any]], fixed: dict[str, Any], what: str) -> list[Any]:
        self.order.append(stage)
        return self.answers[stage]


def test_a_new_stage_is_its_function_and_its_declaration(toy_stage, tmp_path: Path) -> None:  # noqa: ANN001
    """The toy stage above runs after the odometry, on the local runner, timed and cached as declared,
    drawn in the graph, with a Prefect task made for it, without an edit anywhere else."""
    from types import SimpleNamespace

    from agloc.build import stages
    from agloc.build.pipeline import run_sequence_stages
    from agloc.io.work_files import write_tum
    from agloc.trajectory import Trajectory
    from tasks.stages import stage_tasks

    ctx = _ctx(tmp_path)
    ctx.layout.odometry.mkdir(parents=True)
    write_tum(ctx.layout.keyframes, Trajectory(np.arange(5.0), np.repeat(np.eye(4)[None], 5, axis=0), "lidar"))
    tile = SimpleNamespace(id="t", url="file:///t.laz", sha256=None)
    runner = _Canned({"ingest": {}, "select_tiles": [tile], "fetch_tile": ["/t.laz"],
                      "als_features": SimpleNamespace(time_s=1.0),
                      "plan_chunks": [], "odometry_chunk": [], "odometry": {}, "submaps": [SimpleNamespace(id=0)],
                      "plan_windows": [], "register_submaps": [], "loop_candidates": [], "register_loops": [], "loop_consistency": [],
                      "graph": {}, "package": {}, "copy_package": {}})
    build = run_sequence_stages(ctx, tmp_path / "release", runner)
    assert build.extra == {"count_keyframes": 5} and (ctx.work / TOY_FILE).read_text() == "5"
    assert runner.order.index("count_keyframes") == runner.order.index("odometry") + 1
    assert "count_keyframes" in build.timings and stages.TIMED_STAGES["count_keyframes"] == ("count_keyframes",)
    assert read_paths("count_keyframes", ctx) == [ctx.layout.keyframes]  # its cache key
    assert "odometry --> count_keyframes" in stages.mermaid(stages.SEQUENCE_STAGES)
    made = stage_tasks()["count_keyframes"]
    assert made.name == "count-keyframes" and made.persist_result


def test_architecture_doc_draws_the_declared_graph() -> None:
    doc = (ROOT / "docs" / "architecture.md").read_text()
    assert mermaid() in doc, "regenerate docs/architecture.md: python -m agloc.build.stages > the mermaid block"


def _ctx(tmp_path: Path):  # noqa: ANN202
    import shutil

    from agloc.build.context import SequenceContext

    city = tmp_path / "city.yaml"
    shutil.copy(ROOT / "cities" / "synthetic.yaml", city)
    return SequenceContext(city, "seq01", tmp_path / "work")


def test_stage_cache_keys_follow_the_files_a_stage_reads(tmp_path: Path) -> None:
    from agloc.build.records import SubmapRecord
    from tasks.caching import stage_digest

    ctx = _ctx(tmp_path)
    w = ctx.layout
    for name in ("keyframes", "edges", "clouds_index", "imu", "initial", "submap_index"):
        p = getattr(w, name)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(name)
    assert read_paths("submaps", ctx) == [w.keyframes, w.edges, w.clouds_index]
    k1 = stage_digest("submaps", {"ctx": ctx})
    assert k1 is not None and k1 == stage_digest("submaps", {"ctx": _ctx(tmp_path)})
    w.imu.write_text("other IMU")  # not read by the submaps: same key
    assert stage_digest("submaps", {"ctx": ctx}) == k1
    w.edges.write_text("new odometry")  # read: a new key
    k2 = stage_digest("submaps", {"ctx": ctx})
    assert k2 not in (None, k1)
    w.submap_index.unlink()  # an output gone: the runner sees it and runs the stage again
    assert write_paths("submaps", ctx) == [w.submap_index]
    assert missing_outputs("submaps", ctx) == [w.submap_index]
    w.edges.unlink()
    w.submap_index.write_text("x")
    assert stage_digest("submaps", {"ctx": ctx}) is None, "a missing input cannot be keyed"

    npz = tmp_path / "s.npz"
    np.savez(npz, points_anchor=np.zeros((3, 3)))
    w.als_features.parent.mkdir(parents=True, exist_ok=True)
    w.als_features.write_text("features")
    sub = SubmapRecord(0, 3, [1, 2, 3], np.eye(4), str(npz), 20.0, "POLYGON EMPTY")
    other = SubmapRecord(1, 5, [3, 4, 5], np.eye(4), str(npz), 20.0, "POLYGON EMPTY")
    assert missing_outputs("register_submaps", ctx, submaps=[sub, other]) == [w.registration_record(0),
                                                                              w.registration_record(1)]
    assert missing_outputs("register_submaps", ctx, [sub]) == [w.registration_record(0)]
    r1 = stage_digest("register_submaps", {"ctx": ctx, "submaps": [sub]})
    moved = SubmapRecord(0, 3, [1, 2, 3], np.diag([1.0, 1.0, 1.0, 1.0]) + np.eye(4, k=3) * 0.01, str(npz), 20.0,
                         "POLYGON EMPTY")
    assert r1 != stage_digest("register_submaps", {"ctx": ctx, "submaps": [moved]}), "the prior pose keys the cache"
    assert r1 != stage_digest("register_submaps", {"ctx": ctx, "submaps": [sub, other]}), "the batch keys the cache"
    np.savez(npz, points_anchor=np.ones((3, 3)))
    assert r1 != stage_digest("register_submaps", {"ctx": ctx, "submaps": [sub]}), "the submap's points key the cache"


@pytest.mark.parametrize("kind", ["registration", "loop", "submap"])
def test_records_round_trip_through_json(kind: str) -> None:
    import json

    from agloc.build.records import LoopRecord, RegistrationRecord, SubmapRecord

    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    rec: SubmapRecord | RegistrationRecord | LoopRecord
    if kind == "registration":
        rec = RegistrationRecord(4, 17, True, "ok", T, np.eye(6) * 3, 0.05, 0.8, True, ["t_x"],
                                 eigenvalues=np.arange(1.0, 7.0), iterations=12, time_s=0.5, structure_inlier_ratio=0.7,
                                 correction_m=0.3, extras={"gicp_converged": True})
    elif kind == "loop":
        rec = LoopRecord(1, 9, 10, 90, T, np.eye(6), 0.7, 0.04, False, "inconsistent", "fpfh-ransac")
    else:
        rec = SubmapRecord(3, 40, [38, 39, 40, 41], T, "/tmp/s.npz", 25.0, "POLYGON ((0 0, 1 0, 1 1, 0 0))")
    text = json.dumps(rec.to_json())
    back = type(rec).from_json(json.loads(text))
    assert back.to_json() == rec.to_json()
    with pytest.raises(ValueError, match="finite"):
        bad = rec.to_json()
        key = "T_i_j" if kind == "loop" else "T_map_anchor"
        bad[key] = [[float("nan")] * 4] * 4
        type(rec).from_json(bad)


def test_importing_agloc_changes_no_environment() -> None:
    """Thread limits are set where a process starts (agloc.runtime), never on import."""
    import subprocess
    import sys

    code = ("import os; before = dict(os.environ); "
            "import agloc, agloc.build.pipeline, agloc.build.stages, agloc.build.steps, agloc.release.tree, agloc.release.storage, agloc.als.tiles, agloc.als.download; "
            "changed = sorted(k for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k)); "
            "print(changed); assert not changed")
    env = {k: v for k, v in __import__("os").environ.items() if k != "OPENBLAS_NUM_THREADS"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


def test_no_import_circles_between_owners() -> None:
    """tiles uses download (never back); storage uses the release tree (never back); config uses the
    profiles, which use the sensor models, not config."""
    import ast

    def imports(mod: str) -> set[str]:
        tree = ast.parse((ROOT / "agloc" / f"{mod.replace('.', '/')}.py").read_text())
        out = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("agloc."):
                out.add(node.module.removeprefix("agloc."))
        return out

    assert "als.tiles" not in imports("als.download") or _only_type_checking("als.download", "agloc.als.tiles")
    assert "release.storage" not in imports("release.tree")
    assert "als.download" in imports("als.tiles") and "release.tree" in imports("release.storage")
    assert "config" not in imports("sensors.profiles") and "sensors.profiles" in imports("config")
    assert "config" not in imports("sensors.models")


def _only_type_checking(mod: str, target: str) -> bool:
    """``target`` is imported by ``mod`` only under ``if TYPE_CHECKING:``."""
    import ast

    tree = ast.parse((ROOT / "agloc" / f"{mod.replace('.', '/')}.py").read_text())
    guarded = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
               and getattr(node.test, "id", None) == "TYPE_CHECKING" for n in ast.walk(node)}
    return all(id(n) in guarded for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module == target)


def test_registration_is_mapped_over_runs_of_submaps_sharing_an_als_window(tmp_path: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """One registration task per ALS window: consecutive submaps with the same window share a task, a
    window that comes back later (a revisit) is a task of its own, and the records keep submap order."""
    from agloc.als import targets
    from agloc.build import steps
    from agloc.build.records import SubmapRecord

    ctx = _ctx(tmp_path)
    a, b = np.array([1, 2, 3]), np.array([3, 4])
    windows = {0: a, 1: a.copy(), 2: b, 3: b, 4: b, 5: a}
    monkeypatch.setattr(targets, "target_windows", lambda _ctx: windows)
    subs = [SubmapRecord(i, i, [i], np.eye(4), str(tmp_path / f"{i}.npz"), 20.0, "POLYGON EMPTY") for i in range(6)]
    assert [[s.id for s in batch] for batch in steps.window_batches(ctx, subs)] == [[0, 1], [2, 3, 4], [5]]
    assert steps.window_batches(ctx, []) == []
    seen: list[int] = []

    def register(_ctx: object, sub: SubmapRecord) -> int:
        seen.append(sub.id)
        return sub.id

    monkeypatch.setattr(steps, "register_one_submap", register)
    assert steps.register_window_submaps(ctx, subs[2:5]) == [2, 3, 4] and seen == [2, 3, 4]
