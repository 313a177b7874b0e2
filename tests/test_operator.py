"""The operator's path end to end, as the README tells it: ``agloc serve`` (a real Prefect server on
SQLite and a process worker, no test harness), ``agloc deploy`` of ``deployments/prefect.yaml``, the
synthetic deployment run through the worker to COMPLETED on a small city, then what the UI would
show read back through the Prefect client, a failing deployment run posted to the alert webhook,
and a clean stop of the stack on SIGTERM.

Run alone with ``pytest -m operator``. A few minutes on two cores.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest

pytestmark = [pytest.mark.operator, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
AGLOC = [sys.executable, "-m", "agloc.cli"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Hook(BaseHTTPRequestHandler):
    received: list[dict[str, Any]] = []

    def do_POST(self) -> None:  # noqa: N802 - http.server's name
        body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        _Hook.received.append(json.loads(body or b"{}"))
        self.send_response(200)
        self.end_headers()

    def log_message(self, *_args: Any) -> None:
        return None


@pytest.fixture(scope="module")
def webhook() -> Iterator[str]:
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Hook)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}/alert"
    server.shutdown()


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """``agloc serve`` in its own process group with a fresh PREFECT_HOME; stopped by the last test."""
    home = tmp_path_factory.mktemp("prefect-home")
    port = _free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_API_URL": api,
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PYTHONUNBUFFERED": "1"}
    env.pop("AGLOC_HOME", None)
    log = open(home / "serve.log", "w+b")  # noqa: SIM115 - read back by the tests
    proc = subprocess.Popen([*AGLOC, "serve", "--port", str(port), "--tile-limit", "2"], env=env, cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        text = (home / "serve.log").read_text(errors="replace")
        if "agloc deploy" in text:
            break
        assert proc.poll() is None, text
        time.sleep(0.5)
    else:
        raise AssertionError("agloc serve did not report ready: " + (home / "serve.log").read_text())
    # Prefect reads its settings once, at import (collecting the suite imports it): the test's own
    # client calls must reach this server, not a temporary one of their own on the same database,
    # whose events (a Cancelling, a Crashed) the worker and the automations never see.
    names = ("PREFECT_API_URL", "PREFECT_HOME", "PREFECT_SERVER_ALLOW_EPHEMERAL_MODE")
    old = {k: os.environ.get(k) for k in names}
    os.environ.update(PREFECT_API_URL=api, PREFECT_HOME=str(home), PREFECT_SERVER_ALLOW_EPHEMERAL_MODE="false")
    from prefect.context import refresh_global_settings_context
    from prefect.settings import get_current_settings

    refresh_global_settings_context()
    assert get_current_settings().api.url == api
    info = {"proc": proc, "api": api, "env": env, "home": home, "log": home / "serve.log"}
    yield info
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    refresh_global_settings_context()
    if proc.poll() is None:  # the SIGTERM test did not run or failed: stop everything serve started
        import psutil

        children = psutil.Process(proc.pid).children(recursive=True)
        os.killpg(proc.pid, signal.SIGKILL)
        for child in children:  # server and worker run in process groups of their own
            with contextlib.suppress(psutil.NoSuchProcess, ProcessLookupError):
                os.killpg(child.pid, signal.SIGKILL)
            with contextlib.suppress(psutil.NoSuchProcess):
                child.kill()
    log.close()


def _client() -> Any:
    from prefect.client.orchestration import get_client

    return get_client(sync_client=True)


def _wait_final(flow_run_id: Any, timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    with _client() as c:
        while time.monotonic() < deadline:
            run = c.read_flow_run(flow_run_id)
            if run.state is not None and run.state.is_final():
                return run
            time.sleep(2.0)
    raise AssertionError(f"flow run {flow_run_id} not finished within {timeout_s} s")


def test_deploy_registers_every_deployment_with_its_schedule(stack: dict[str, Any], webhook: str) -> None:
    res = subprocess.run([*AGLOC, "deploy", "--notify-url", webhook], env=stack["env"], cwd="/", text=True,
                         capture_output=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "5 deployment(s)" in res.stdout
    with _client() as c:
        deps = {d.name: d for d in c.read_deployments()}
        limit = c.read_concurrency_limit_by_tag("agloc-tile-download")
        autos = c.read_automations_by_name("agloc: deployment run crashed")
    assert {"synthetic-nightly", "hongkong-weekly", "sanfrancisco-weekly", "wuhan-weekly", "full-release"} <= set(deps)
    nightly = deps["synthetic-nightly"]
    assert nightly.work_pool_name == "agloc-process"
    assert [s.schedule.cron for s in nightly.schedules] == ["0 2 * * *"]  # type: ignore[union-attr]
    assert all(s.active for s in nightly.schedules)
    assert not any(s.active for s in deps["hongkong-weekly"].schedules), "real cities start paused"
    # the pull step's {{ $AGLOC_HOME }} is filled in at deploy time: the repository, wherever deploy ran from
    assert nightly.pull_steps == [{"prefect.deployments.steps.set_working_directory": {"directory": str(ROOT)}}]
    assert limit.concurrency_limit == 2, "deploy keeps the limit agloc serve --tile-limit set"
    assert len(autos) == 1
    # zombie runs (process and worker gone, or hung): heartbeats every HEARTBEAT_S, an automation on their absence
    from flows.operations import HEARTBEAT_AUTOMATION, HEARTBEAT_S

    with _client() as c:
        assert len(c.read_automations_by_name(HEARTBEAT_AUTOMATION)) == 1
    for d in deps.values():
        env = (d.job_variables or {}).get("env") or {}
        assert env.get("PREFECT_FLOWS_HEARTBEAT_FREQUENCY") == str(HEARTBEAT_S), (d.name, d.job_variables)
    # deploying again updates in place: still one alert automation
    again = subprocess.run([*AGLOC, "deploy", "--notify-url", webhook], env=stack["env"], text=True,
                           capture_output=True, timeout=300)
    assert again.returncode == 0, again.stderr
    with _client() as c:
        assert len(c.read_automations_by_name("agloc: deployment run crashed")) == 1
        assert len(c.read_automations_by_name(HEARTBEAT_AUTOMATION)) == 1


@pytest.fixture(scope="module")
def operator_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the synthetic deployment simulates its city (once) and builds it."""
    return tmp_path_factory.mktemp("operator-data")


def _synthetic_params(data: Path, name: str) -> dict[str, Any]:
    """Parameters of the synthetic deployment: the module's city, its own release and work folders."""
    return {"synthetic_dir": str(data / "synthetic"), "out_root": str(data / f"releases-{name}"),
            "work_root": str(data / f"work-{name}"), "length_m": 80.0, "seed": 1, "dated": False,
            "simulation": {"margin_m": 50.0, "als_spacing_m": 0.35, "camera_rate_hz": 2.0}}


def test_synthetic_deployment_runs_through_the_worker(stack: dict[str, Any], operator_data: Path) -> None:
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey, FlowFilter, FlowFilterName
    from prefect.deployments import run_deployment

    from agloc.release.tree import verify_release

    data = operator_data
    params = _synthetic_params(data, "first")
    run: Any = run_deployment("build-synthetic/synthetic-nightly", parameters=params, timeout=0)
    run = _wait_final(run.id, 900)
    assert run.state.is_completed(), f"{run.state}: {stack['log'].read_text()[-3000:]}"

    with _client() as c:
        seq_runs = c.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=["build-sequence"])))
        assert seq_runs and seq_runs[0].state.is_completed()
        assert seq_runs[0].name == "synthetic/seq01"
        from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

        names = {tr.name for tr in c.read_task_runs(
            flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[seq_runs[0].id])))}
        keys = ["synthetic-seq01-registration", "synthetic-seq01-report", "synthetic-seq01-tiles",
                "release-0-1-0-summary", "release-0-1-0-sequences"]
        stages = ["odometry-0", "als-features", "submaps", "registration", "package"]
        keys += [f"synthetic-seq01-{s}-progress" for s in stages]
        arts = c.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=keys)))
    assert any(n.startswith("register seq01 submap") for n in names), names
    assert {"odometry seq01", "submaps seq01", "package seq01"} <= names
    found: dict[str, Any] = {}
    for a in arts:  # newest of each key
        if a.key not in found or a.created > found[a.key].created:
            found[a.key] = a
    assert set(keys) <= set(found), sorted(set(keys) - set(found))
    for s in stages:
        assert float(found[f"synthetic-seq01-{s}-progress"].data) == pytest.approx(100.0), s
    report = str(found["synthetic-seq01-report"].data)
    assert "Accuracy against the reference" in report and "data:image/png;base64," in report
    assert "file://" not in report
    summary = str(found["release-0-1-0-summary"].data)
    assert "MANIFEST.sha256 sha256" in summary and "synthetic" in summary
    release = data / "releases-first" / "agloc-0.1.0"
    assert verify_release(release).ok
    # the stage results persist beside the work files (a fresh worker or another host finds them), not in
    # the flow-run process's Prefect home
    results = data / "work-first" / "prefect-results"
    assert results.is_dir() and len(list(results.iterdir())) > 10, "no stage results under the work root"
    import hashlib

    assert hashlib.sha256((release / "MANIFEST.sha256").read_bytes()).hexdigest() in summary


def test_failed_deployment_run_is_posted_to_the_operator(stack: dict[str, Any], webhook: str) -> None:
    from prefect.deployments import run_deployment

    run: Any = run_deployment("build-city/hongkong-weekly", timeout=0)
    run = _wait_final(run.id, 300)
    assert run.state.is_failed()
    assert "bag" in (run.state.message or "") or "not found" in (run.state.message or "")
    # the flow's failure hook posts from the flow-run process once the run is Failed
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not any("Failed" in json.dumps(m) for m in _Hook.received):
        time.sleep(0.5)
    time.sleep(2.0)  # and only once
    posted = [m for m in _Hook.received if "Failed" in json.dumps(m)]
    assert len(posted) == 1, f"one alert for the failed run, got: {_Hook.received}"
    assert set(posted[0]) == {"text", "subject", "body"}
    assert "build-city" in posted[0]["subject"] and "hongkong-weekly" in posted[0]["body"]
    assert str(run.id) in posted[0]["body"] and (run.state.message or "")[-40:] in posted[0]["body"]
    # the preflight artifact carries the reason (it stayed at "0 % checking the inputs")
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    with _client() as c:
        arts = c.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["preflight-hongkong"])))
    assert arts, "no preflight artifact"
    newest = max(arts, key=lambda a: a.created)
    assert newest.data == 100.0 and "checking the inputs: failed: " in (newest.description or "")
    assert "bag" in (newest.description or "") or "not found" in (newest.description or "")


# ------------------------------------------------------------------------------------------
# A run stopped from outside: cancelled, killed, terminated, hung (#29 item 2)


def _subflows(run_id: Any) -> list[Any]:
    """Every flow run nested in ``run_id`` (build-synthetic -> build-city -> build-sequence)."""
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterParentFlowRunId

    found: list[Any] = []
    parents = [run_id]
    with _client() as c:
        while parents:
            children = c.read_flow_runs(flow_run_filter=FlowRunFilter(
                parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=parents)))
            found += children
            parents = [r.id for r in children]
    return found


def _task_runs(run_ids: list[Any]) -> list[Any]:
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    with _client() as c:
        return c.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=run_ids)))


def _logs(run_ids: list[Any]) -> list[Any]:
    from prefect.client.schemas.filters import LogFilter, LogFilterFlowRunId

    with _client() as c:
        return c.read_logs(log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=run_ids)))


def _log_tail(stack: dict[str, Any], chars: int = 4000) -> str:
    """The end of ``agloc serve``'s log (the worker's lines and the flow-run processes' output), so that a
    failure on a CI machine says what the worker and the run did."""
    return "\n--- agloc serve log (tail) ---\n" + stack["log"].read_text(errors="replace")[-chars:]


def _settled(read: Callable[[], list[Any]], timeout_s: float, pause_s: float = 1.0) -> list[Any]:
    """The runs ``read`` returns once every one has ended (none Running or Pending), or as they are
    after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        runs = read()
        if all(r.state is not None and r.state.is_final() for r in runs) or time.monotonic() > deadline:
            return runs
        time.sleep(pause_s)


def _nested_final(run_id: Any, timeout_s: float) -> list[Any]:
    """The flow runs nested in ``run_id`` once all have ended, or as they are after ``timeout_s``."""
    return _settled(lambda: _subflows(run_id), timeout_s)


def _run_processes(stack: dict[str, Any], run_id: Any) -> list[Any]:
    """The processes of a flow run: those under ``agloc serve`` whose environment names the run, and
    their children (the ALS feature and keyframe workers)."""
    import psutil

    found: dict[int, Any] = {}
    for p in psutil.Process(stack["proc"].pid).children(recursive=True):
        with contextlib.suppress(psutil.Error):
            if p.environ().get("PREFECT__FLOW_RUN_ID") == str(run_id):
                found[p.pid] = p
                for c in p.children(recursive=True):
                    found[c.pid] = c
    return list(found.values())


def _engine_process(procs: list[Any]) -> Any:
    """The process running the flow engine (the outermost one that names the run)."""
    import psutil

    pids = {p.pid for p in procs}
    tops = [p for p in procs if p.ppid() not in pids]
    with contextlib.suppress(psutil.Error):
        engines = [p for p in procs if "prefect.engine" in " ".join(p.cmdline())]
        if engines:
            return engines[0]
    return tops[0]


def _start_mid_odometry(stack: dict[str, Any], data: Path, name: str) -> tuple[Any, Any, list[Any]]:
    """A synthetic deployment run of its own work folder, once its sequence's odometry runs (the ALS
    features beside it): the run, its sequence subflow and its processes then."""
    from prefect.deployments import run_deployment

    run: Any = run_deployment("build-synthetic/synthetic-nightly", parameters=_synthetic_params(data, name),
                              timeout=0)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        seq = [r for r in _subflows(run.id) if r.name == "synthetic/seq01"]
        if seq:
            running = {t.name for t in _task_runs([seq[0].id]) if t.state is not None and t.state.is_running()}
            if any(n.startswith("odometry seq01 chunk") for n in running):
                procs = _run_processes(stack, run.id)
                if procs:
                    return run, seq[0], procs
        with _client() as c:
            state = c.read_flow_run(run.id).state
        assert state is None or not state.is_final(), f"run ended before its odometry: {state}"
        time.sleep(0.5)
    raise AssertionError("the odometry did not start within 600 s")


def _all_gone(procs: list[Any], seconds: float) -> list[str]:
    """The processes of ``procs`` still running after ``seconds`` (zombies count as gone)."""
    import psutil

    _gone, alive = psutil.wait_procs(procs, timeout=seconds)
    left = []
    for p in alive:
        with contextlib.suppress(psutil.Error):
            if p.status() != psutil.STATUS_ZOMBIE:
                left.append(" ".join(p.cmdline())[:200])
    return left


def _tasks_settled(run_ids: list[Any], timeout_s: float) -> list[Any]:
    """The task runs of ``run_ids`` once none is Running or Pending (the server cancels those of a
    cancelled run), or as they are after ``timeout_s``."""
    return _settled(lambda: _task_runs(run_ids), timeout_s, 2.0)


def _cancelled_tree(stack: dict[str, Any], run: Any, sub: Any, procs: list[Any]) -> list[Any]:
    """Check a cancelled run ended with its tree: the run and every flow run nested in it Cancelled, its
    sequence subflow ``sub`` among them, and no process of it left 15 s on; the nested runs."""
    left = _all_gone(procs, 15)
    nested = _subflows(run.id)
    assert run.state.is_cancelled(), f"{run.state}{_log_tail(stack)}"
    assert sub.id in {r.id for r in nested}
    assert all(r.state is not None and r.state.is_cancelled() for r in nested), (
        f"{[(r.name, r.state) for r in nested]}{_log_tail(stack)}")
    assert not left, left
    return nested


def test_a_cancelled_run_ends_cancelled_without_an_error(stack: dict[str, Any], operator_data: Path) -> None:
    """The UI's Cancel (the run set Cancelling) mid-odometry: the run and its sequence subflow end
    Cancelled, no ERROR in their logs (the subflow ended Crashed with 'the ALS feature worker process
    died ... check memory'), no process of the run left."""
    from prefect.states import Cancelling

    run, sub, procs = _start_mid_odometry(stack, operator_data, "cancel")
    t0 = time.monotonic()
    with _client() as c:
        c.set_flow_run_state(run.id, Cancelling(message="cancelled by the operator test"))
    run = _wait_final(run.id, 180)
    print(f"cancel to Cancelled: {time.monotonic() - t0:.1f} s; {len(procs)} processes")
    nested = _cancelled_tree(stack, run, sub, procs)
    ids = [run.id, *(r.id for r in nested)]
    tasks = _tasks_settled(ids, 90)
    bad = [(t.name, t.state and t.state.name, t.state and (t.state.message or "")[:300]) for t in tasks
           if t.state is None or t.state.is_failed() or t.state.is_crashed()
           or not t.state.is_final()]
    assert not bad, bad
    errors = [(log.level, log.message[:300]) for log in _logs(ids) if log.level >= 40]
    assert not errors, errors


def test_a_killed_run_is_crashed_and_alerted(stack: dict[str, Any], operator_data: Path) -> None:
    """``kill -9`` of the flow-run process (an out-of-memory kill) mid-odometry: the run is Crashed and
    posted to the webhook within a minute, and no process of it is left 15 s later (the ALS feature
    worker kept it Running for minutes with no alert)."""

    run, _sub, procs = _start_mid_odometry(stack, operator_data, "kill")
    engine = _engine_process(procs)
    engine.send_signal(signal.SIGKILL)
    t0 = time.monotonic()
    left = _all_gone(procs, 15)
    assert not left, left
    crashed = alerted = None
    deadline = t0 + 60
    while time.monotonic() < deadline and alerted is None:
        if crashed is None:
            with _client() as c:
                state = c.read_flow_run(run.id).state
            if state is not None and state.is_final():
                assert state.is_crashed(), state
                crashed = time.monotonic() - t0
        if any(str(run.id) in json.dumps(m) and "Crashed" in json.dumps(m) for m in _Hook.received):
            alerted = time.monotonic() - t0
        time.sleep(0.5)
    print(f"kill -9 to Crashed: {crashed} s, to the alert: {alerted} s ({len(procs)} processes of the run)")
    assert crashed is not None, "the killed run was not Crashed within a minute"
    assert alerted is not None, f"no alert for the killed run within a minute: {_Hook.received}"
    # nothing of the killed process reports its subflows: the worker's crash hook ends them
    nested = _nested_final(run.id, 60)
    assert nested and all(r.state is not None and r.state.is_crashed() for r in nested), (
        f"{[(r.name, r.state) for r in nested]}{_log_tail(stack)}")
    assert all("crashed" in (r.state.message or "") for r in nested), [r.state.message for r in nested]
    running = [t.name for t in _task_runs([run.id, *(r.id for r in nested)]) if t.state is None
               or not t.state.is_final()]
    assert not running, running


def test_a_cancel_the_run_cannot_answer_still_ends_it_all_cancelled(stack: dict[str, Any],
                                                                    operator_data: Path) -> None:
    """Cancel of a run whose process cannot answer (stopped here; on a loaded CI machine its report did
    not reach the server within the worker's 30 s grace): the worker kills it, and the run, its
    subflows and its task runs all end Cancelled, none left Running (they were, with the parent
    Cancelled), and no process of it is left."""
    from prefect.states import Cancelling

    run, sub, procs = _start_mid_odometry(stack, operator_data, "deaf")
    engine = _engine_process(procs)
    engine.send_signal(signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        with _client() as c:
            c.set_flow_run_state(run.id, Cancelling(message="cancelled by the operator test"))
        run = _wait_final(run.id, 180)
    finally:
        with contextlib.suppress(Exception):
            engine.send_signal(signal.SIGCONT)
    print(f"cancel of a stopped run to Cancelled: {time.monotonic() - t0:.1f} s")
    nested = _cancelled_tree(stack, run, sub, procs)
    tasks = _tasks_settled([run.id, *(r.id for r in nested)], 90)
    bad = [(t.name, t.state and t.state.name) for t in tasks if t.state is None or not t.state.is_cancelled()
           and not t.state.is_completed()]
    assert not bad, bad


def test_a_terminated_run_stops_at_once_without_a_retry(stack: dict[str, Any], operator_data: Path) -> None:
    """SIGTERM to the flow-run process (not from the orchestrator: a ``kill``, a node draining): it
    ends Crashed within seconds, without the 8 s watchdog, no stopped stage retried or failed."""
    run, sub, procs = _start_mid_odometry(stack, operator_data, "term")
    engine = _engine_process(procs)
    t0 = time.monotonic()
    engine.send_signal(signal.SIGTERM)
    left = _all_gone(procs, 60)
    took = time.monotonic() - t0
    run = _wait_final(run.id, 120)
    print(f"SIGTERM to exit: {took:.1f} s")
    assert not left, left
    assert run.state.is_crashed(), run.state
    ids = [run.id, *(r.id for r in _subflows(run.id))]
    assert sub.id in ids
    tasks = _task_runs(ids)
    assert not [t.name for t in tasks if t.state is not None and t.state.name in ("Retrying", "AwaitingRetry")]
    chunks = [t for t in tasks if t.name.startswith("odometry seq01 chunk")]
    assert len(chunks) == len({t.name for t in chunks}), "an odometry chunk ran twice"
    assert not [(t.name, t.state) for t in tasks if t.state is not None and t.state.is_failed()]
    messages = [log.message for log in _logs(ids)]
    assert not [m for m in messages if "still running" in m or "check memory" in m or " - Retry " in m]
    assert "still running" not in stack["log"].read_text(errors="replace")


def test_a_hung_run_is_crashed_by_the_heartbeat_watch(stack: dict[str, Any], operator_data: Path) -> None:
    """A flow-run process that stops (SIGSTOP: a hung machine; its worker waits on) sends no heartbeat:
    the heartbeat automation sets it Crashed and the crash alert posts it."""
    from flows.operations import HEARTBEAT_GRACE_S, HEARTBEAT_S

    run, _sub, procs = _start_mid_odometry(stack, operator_data, "hung")
    engine = _engine_process(procs)
    engine.send_signal(signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        crashed = None
        deadline = t0 + HEARTBEAT_GRACE_S + 2 * HEARTBEAT_S + 60
        while time.monotonic() < deadline and crashed is None:
            with _client() as c:
                state = c.read_flow_run(run.id).state
            if state is not None and state.is_final():
                crashed = state
            time.sleep(2.0)
        took = time.monotonic() - t0
        assert crashed is not None and crashed.is_crashed(), crashed
        assert "heartbeat" in (crashed.message or ""), crashed.message
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(
                str(run.id) in json.dumps(m) and "Crashed" in json.dumps(m) for m in _Hook.received):
            time.sleep(0.5)
        alerted = time.monotonic() - t0
        print(f"SIGSTOP to Crashed by the heartbeat watch: {took:.0f} s, to the alert: {alerted:.0f} s")
        assert any(str(run.id) in json.dumps(m) and "Crashed" in json.dumps(m) for m in _Hook.received)
    finally:
        engine.send_signal(signal.SIGKILL)
    assert not _all_gone(procs, 15)


def test_serve_stops_server_and_worker_on_sigterm(stack: dict[str, Any]) -> None:
    import psutil

    proc = stack["proc"]
    children = psutil.Process(proc.pid).children(recursive=True)
    assert len(children) >= 2, "server and worker run as children of agloc serve"
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    _gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, [p.cmdline() for p in alive]
    assert time.monotonic() - t0 < 60
    assert "stopping worker and server" in stack["log"].read_text()
