"""agloc.build.child: a call in a spawned process, its result, progress, logs and errors brought back."""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path

import pytest

from agloc.build.child import run_in_child
from agloc.build.progress import ProgressFn
from agloc.errors import AglocError

log = logging.getLogger("agloc.test_child")


def _work(n: int, *, scale: float, progress: ProgressFn) -> tuple[int, float]:
    for k in range(n):
        progress(k / n, f"step {k}")
    log.warning("child says %d", n)
    return os.getpid(), n * scale


def _fails(*, progress: ProgressFn) -> None:
    raise AglocError("chunk 3: no LiDAR scan between 1.0 and 2.0 s")


def _dies(*, progress: ProgressFn) -> None:
    progress(0.5, "half")
    os._exit(3)


def test_result_progress_and_logs_come_back(caplog: pytest.LogCaptureFixture) -> None:
    seen: list[tuple[float, str]] = []
    with caplog.at_level(logging.INFO, logger="agloc.test_child"):
        pid, value = run_in_child(_work, 4, scale=0.5, progress=lambda f, m: seen.append((f, m)), what="test work")
    assert pid != os.getpid() and value == 2.0
    assert seen == [(0.0, "step 0"), (0.25, "step 1"), (0.5, "step 2"), (0.75, "step 3")]
    assert any(r.name == "agloc.test_child" and r.getMessage() == "child says 4" for r in caplog.records)


def test_errors_are_raised_here() -> None:
    with pytest.raises(AglocError, match="no LiDAR scan between"):
        run_in_child(_fails, progress=lambda f, m: None, what="test work")


def test_a_child_that_dies_is_an_error_naming_the_work() -> None:
    seen: list[str] = []
    with pytest.raises(AglocError, match=r"test work: its child process died \(exit code 3\)"):
        run_in_child(_dies, progress=lambda f, m: seen.append(m), what="test work")
    assert seen == ["half"]


def test_calls_from_threads_each_get_a_process() -> None:
    """What stage_odometry_chunk does from a task runner's threads: each call its own child process."""
    out: list[int] = []

    def one() -> None:
        out.append(run_in_child(_work, 2, scale=1.0, progress=lambda f, m: None, what="t")[0])

    threads = [threading.Thread(target=one) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(out)) == 2 and os.getpid() not in out


def _sigterm_self(*, progress: ProgressFn) -> None:
    import signal

    progress(0.5, "half")
    os.kill(os.getpid(), signal.SIGTERM)  # what a cancel's signal to the whole process group does here


def test_a_child_ended_by_a_group_stop_is_a_stop_once_this_process_stops_too(monkeypatch: pytest.MonkeyPatch) -> None:
    """A worker's cancel signals the flow run's process group: the child ends by SIGTERM while this process
    requests its own stop only a moment later (inside a Prefect run, once its engine handled the signal).
    That is a stop (StopRequestedError, which the stage's task does not report), not a death to check
    memory for; a SIGTERM this process never gets is an error that says which signal it was."""
    import agloc.build.child as child_mod
    from agloc.build import stopping

    state = {"stopped": False}
    monkeypatch.setattr(stopping, "stop_requested", lambda: state["stopped"])
    timer = threading.Timer(1.0, lambda: state.update(stopped=True))
    timer.start()
    try:
        with pytest.raises(stopping.StopRequestedError, match="test work: stopped by a signal"):
            run_in_child(_sigterm_self, progress=lambda f, m: None, what="test work")
    finally:
        timer.cancel()
    state["stopped"] = False
    monkeypatch.setattr(child_mod, "_GROUP_STOP_GRACE_S", 0.3)
    with pytest.raises(AglocError, match=r"test work: its child process was ended by SIGTERM before finishing"):
        run_in_child(_sigterm_self, progress=lambda f, m: None, what="test work")


def _imported(name: str, *, progress: ProgressFn) -> tuple[int, bool]:
    import sys

    return os.getpid(), name in sys.modules


def test_a_spare_takes_the_call_with_its_imports_done() -> None:
    """prestart's children import before they are needed (while the ingest keeps one core busy); the next
    call runs in one of them, with its progress and result as a spawned child's, and each spare runs once."""
    from agloc.build import child

    try:
        assert child.prestart(2, modules=("colorsys",)) == 2
        assert child.prestart(2, modules=("json",)) == 0  # two wait already
        spare_pids = {s.proc.pid for s in child._spares}
        seen: list[str] = []
        pid, had = run_in_child(_imported, "colorsys", progress=lambda f, m: seen.append(m), what="t")
        assert pid in spare_pids and had  # a spare's, its imports done before the call came
        pid2, _ = run_in_child(_work, 1, scale=1.0, progress=lambda f, m: seen.append(m), what="t")
        assert pid2 in spare_pids and pid2 != pid and seen == ["step 0"]
        pid3, had3 = run_in_child(_imported, "colorsys", progress=lambda f, m: None, what="t")
        assert pid3 not in spare_pids and not had3  # none left: a fresh spawn (which imports only its call's)
    finally:
        child.release_spares()


def test_unused_spares_end_and_a_dead_one_is_passed_over() -> None:
    import psutil

    from agloc.build import child

    try:
        child.prestart(2, modules=("json",))
        first, second = list(child._spares)
        first.proc.kill()
        first.proc.join()
        pid, value = run_in_child(_work, 1, scale=3.0, progress=lambda f, m: None, what="t")
        assert pid == second.proc.pid and value == 3.0  # the dead one skipped
        child.prestart(1, modules=("json",))
        waiting = child._spares[0].proc
    finally:
        assert child.release_spares() == 1
    assert not waiting.is_alive() and waiting.exitcode == 0  # ended by its closed pipe, not killed
    assert not any(p.name() == "agloc-spare" for p in psutil.Process().children(recursive=True))


def test_spares_are_asked_for_by_the_runner_and_bounded_by_the_cores(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The pipeline's gate (``agloc.build.pipeline._spare_children``): the runner's count, at most a core each
    and one more (a Prefect thread pool of default size reports sys.maxsize threads), none on one core, two for
    one odometry chain, none once the odometry and the ALS features exist."""
    import sys
    from types import SimpleNamespace
    from typing import Any

    from agloc.build.pipeline import _spare_children

    layout = SimpleNamespace(keyframes=tmp_path / "keyframes.tum", als_features=tmp_path / "als_features.npz")

    def ctx(chunk_m: float) -> Any:
        odo = SimpleNamespace(chunk_length_m=chunk_m)
        return SimpleNamespace(layout=layout, city=SimpleNamespace(processing=SimpleNamespace(odometry=odo)))

    def runner(**attrs: int) -> Any:
        return SimpleNamespace(**attrs)

    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    assert _spare_children(ctx(250.0), runner(spare_children=3)) == 3
    assert _spare_children(ctx(250.0), runner(spare_children=sys.maxsize + 1)) == 5
    assert _spare_children(ctx(250.0), runner()) == 0
    assert _spare_children(ctx(0.0), runner(spare_children=5)) == 2
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert _spare_children(ctx(250.0), runner(spare_children=3)) == 0
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    layout.keyframes.write_text("")
    layout.als_features.write_bytes(b"")
    assert _spare_children(ctx(250.0), runner(spare_children=3)) == 0
