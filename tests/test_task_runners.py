"""The flows' task runner does not wait for the stages a stop interrupts (#29 item 2: a SIGTERM stop
exited only through the 8 s watchdog, after Prefect retried the stopped odometry task, and the ALS
feature worker's death was reported as an out-of-memory ERROR)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from _procs import alive, gone_within

ROOT = Path(__file__).resolve().parents[1]


def test_stage_threads_run_and_cancel_like_a_thread_pool() -> None:
    from flows.task_runners import StageThreads

    pool = StageThreads(2)
    gate = threading.Event()
    running = [pool.submit(gate.wait, 60) for _ in range(2)]
    queued = pool.submit(lambda: 1)
    failing = pool.submit(lambda: 1 / 0)
    assert not queued.done()
    assert all(t.daemon for t in pool._threads) and len(pool._threads) == 2
    pool.shutdown(wait=False, cancel_futures=True)
    assert queued.cancelled() and failing.cancelled()
    with pytest.raises(RuntimeError, match="after shutdown"):
        pool.submit(lambda: 2)
    gate.set()
    assert [f.result(10) for f in running] == [True, True]

    again = StageThreads(3)
    futures = [again.submit(lambda k=k: k * k) for k in range(10)]
    bad = again.submit(lambda: 1 / 0)
    again.shutdown(wait=True)
    assert [f.result() for f in futures] == [k * k for k in range(10)]
    with pytest.raises(ZeroDivisionError):
        bad.result()
    assert len(again._threads) <= 3 and not any(t.is_alive() for t in again._threads)


def test_the_interpreter_exit_does_not_wait_for_an_abandoned_stage() -> None:
    script = textwrap.dedent("""
        import sys, time
        from flows.task_runners import StageThreads
        pool = StageThreads(1)
        pool.submit(time.sleep, 600)  # a stage still running when the process ends
        pool.shutdown(wait=False, cancel_futures=True)
        print("exiting", flush=True)
        sys.exit(3)
    """)
    res = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                         capture_output=True, text=True, timeout=120)
    assert res.stdout.strip() == "exiting" and res.returncode == 3, res.stderr


FLOW = textwrap.dedent('''
    import multiprocessing as mp, os, sys, time
    from concurrent.futures import ProcessPoolExecutor
    from prefect import flow, task
    from agloc.runtime import die_with_parent
    from agloc.build.stopping import StopRequestedError, check_stop, stop_requested
    from flows.task_runners import StopAwareThreadPoolTaskRunner
    from tasks.stopping import quiet_when_stopped

    def _work():
        time.sleep(600)

    @task(name="worker-stage", retries=1, retry_delay_seconds=0)
    @quiet_when_stopped
    def worker_stage():
        """Waits on a worker process, as the ALS features do."""
        pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=die_with_parent,
                                   initargs=(os.getpid(),))
        fut = pool.submit(_work)
        pids = list(pool._processes)
        print("worker", pids[0], flush=True)
        try:
            return fut.result()
        except Exception:
            if stop_requested():
                raise StopRequestedError("worker stage: stopped by a signal") from None
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    @task(name="loop-stage", retries=1, retry_delay_seconds=0)
    @quiet_when_stopped
    def loop_stage():
        """Checks for a stop between items, as the odometry does."""
        print("loop", flush=True)
        while True:
            check_stop("loop stage")
            time.sleep(0.05)

    @flow(name="stoppable", task_runner=StopAwareThreadPoolTaskRunner(max_workers=2))
    def stoppable():
        a = worker_stage.submit()
        b = loop_stage.submit()
        return a.result(), b.result()

    if __name__ == "__main__":
        stoppable()
''')


@pytest.mark.prefect
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_sigterm_ends_a_flow_run_without_failing_retrying_or_waiting(prefect_harness: str, tmp_path: Path) -> None:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        FlowFilter,
        FlowFilterName,
        FlowRunFilter,
        FlowRunFilterId,
        LogFilter,
        LogFilterFlowRunId,
    )

    script = tmp_path / "stoppable.py"
    script.write_text(FLOW)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PREFECT_API_URL": prefect_harness, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, str(script)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        seen: dict[str, str] = {}
        while len(seen) < 2:
            line = proc.stdout.readline()
            assert line, f"the flow ended before its stages ran: {proc.stderr.read() if proc.stderr else ''}"
            seen[line.split()[0]] = line
        worker = int(seen["worker"].split()[1])
        assert alive(worker)
        time.sleep(1.0)  # both stages inside their loops
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=120)  # a stage left running would hold it for 600 s
        took = time.monotonic() - t0
        stderr = proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
    print(f"SIGTERM to exit: {took:.2f} s")
    assert rc == -signal.SIGTERM, stderr  # Prefect re-raises the signal once the run is recorded
    assert "SIGTERM received: stopping" in stderr and "still running" not in stderr, stderr
    assert gone_within(worker, 10), "the stage's worker process outlived the stop"
    with get_client(sync_client=True) as client:
        runs = client.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=["stoppable"])))
        assert len(runs) == 1 and runs[0].state is not None
        assert runs[0].state.is_crashed(), runs[0].state  # a SIGTERM the orchestrator did not send
        tasks = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[runs[0].id])))
        logs = client.read_logs(log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=[runs[0].id])))
    states = {t.name: t.state for t in tasks}
    assert len(tasks) == 2, states  # run once each: no retry
    for name, state in states.items():
        assert state is not None and not state.is_failed() and state.name not in ("Retrying", "AwaitingRetry"), \
            (name, state)
    errors = [log.message for log in logs if log.level >= 40 and log.task_run_id is not None]
    assert not errors, errors
    assert not any("StopRequestedError" in log.message or "check memory" in log.message for log in logs)


def test_sequence_limit_bounds_the_sequences_built_at_once() -> None:
    """The operator's limit holds (at most the sequences there are); unset, every sequence at once only
    on an existing Dask cluster, one at a time on this machine; a limit below 1 is refused by name."""
    from agloc.errors import AglocError
    from flows.build import sequence_limit

    assert sequence_limit(3, "thread", None, 5) == 3
    assert sequence_limit(8, "thread", None, 2) == 2
    assert sequence_limit(None, "thread", None, 20) == 1
    assert sequence_limit(None, "dask", None, 20) == 1  # a temporary local cluster per sequence
    assert sequence_limit(None, "dask", "tcp://10.0.0.5:8786", 20) == 20
    assert sequence_limit(2, "dask", "tcp://10.0.0.5:8786", 20) == 2
    with pytest.raises(AglocError, match="max_parallel_sequences must be 1 or more.*--parallel-sequences"):
        sequence_limit(0, "thread", None, 3)
