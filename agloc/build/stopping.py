"""Stopping a build promptly on SIGTERM or SIGINT, child processes included.

A worker cancelling a flow run, ``timeout``, systemd and Ctrl-C all send one signal and expect the
process to be gone within seconds. Python alone does not manage that for a build: the ALS features
and keyframe clouds run in child processes, the registrations in pool threads that cannot be
interrupted, and the interpreter joins those threads before it exits. :func:`request_stop` sets
the flag long loops check (:func:`check_stop`) and terminates the children; the command line's
handler (:func:`install_stop_handler`) calls it, raises ``KeyboardInterrupt`` in the main thread and
arms a deadline after which the process exits regardless; a second signal exits at once. Inside a
Prefect flow run Prefect's own SIGTERM handler stays in place (a cancel is acknowledged only while it
is installed: replaced, the run ended Crashed instead of Cancelled), and the flows' task runner
calls :func:`request_stop` when the run ends by the signal (``flows.task_runners``). Finished stage
outputs are complete files (every writer renames a finished temporary), so a resumed build starts
from them.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import time
from types import FrameType

log = logging.getLogger(__name__)

_stopping = threading.Event()
_lock = threading.Lock()
_keep_pids: set[int] = set()


def _is_prefect_server(proc: object) -> bool:
    try:
        cmd = " ".join(proc.cmdline())  # type: ignore[attr-defined]
    except Exception:  # noqa: BLE001 - a process that vanished or is not ours
        return False
    return "prefect.server" in cmd or ("prefect" in cmd and " server " in f" {cmd} ")


def terminate_children(*, keep_servers: bool = True, grace_s: float = 2.0) -> int:
    """Terminate every descendant process (then kill what is left after ``grace_s``); the count.

    ``keep_servers`` spares an ephemeral Prefect server this process started, so the run's final
    state can still be reported to it.
    """
    import psutil

    try:
        procs = psutil.Process().children(recursive=True)
    except psutil.Error:
        return 0
    if keep_servers:
        servers = [p for p in procs if _is_prefect_server(p)]
        spared = {p.pid for p in servers}
        for s in servers:
            with contextlib.suppress(psutil.Error):
                spared |= {c.pid for c in s.children(recursive=True)}
        procs = [p for p in procs if p.pid not in spared and p.pid not in _keep_pids]
    for p in procs:
        with contextlib.suppress(psutil.Error):
            p.terminate()
    _gone, alive = psutil.wait_procs(procs, timeout=grace_s)
    for p in alive:
        with contextlib.suppress(psutil.Error):
            p.kill()
    return len(procs)


def stop_requested() -> bool:
    """True once a stop signal arrived (long loops may check it between items)."""
    return _stopping.is_set()


def hard_exit(code: int) -> None:
    """Leave now: children terminated, no joining of pool threads that still run a stage."""
    try:
        terminate_children(keep_servers=False, grace_s=1.0)
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def request_stop(reason: str) -> bool:
    """Ask this process's work to stop: the flag :func:`check_stop` reads is set, the children are
    terminated (an ephemeral Prefect server this process started is spared, so the run's final state
    can still be reported), and the reason is printed once. True the first time."""
    with _lock:
        first = not _stopping.is_set()
        _stopping.set()
    if not first:
        return False
    print(f"agloc: {reason}: stopping (finished stages are kept; a rerun resumes)", file=sys.stderr, flush=True)
    try:
        terminate_children(keep_servers=True, grace_s=1.0)
    except Exception:  # noqa: BLE001 - stopping goes on whatever a child did
        log.debug("terminating children failed", exc_info=True)
    return True


def install_stop_handler(deadline_s: float = 8.0) -> bool:
    """Install the handler for SIGTERM and SIGINT (main thread only); False when not possible.

    For a process that runs agloc itself, the command line: the first signal calls
    :func:`request_stop`, arms the deadline and raises ``KeyboardInterrupt`` in the main thread; a
    second one exits at once. Not for a Prefect flow run: its engine owns SIGTERM there (it raises
    ``TerminationSignal`` and, for a cancel, acknowledges it to the worker only while its own handler
    is installed). A build started under this handler still gets it back: when the flow engine has
    recorded the run as crashed it restores the handler it replaced and sends the signal again.
    """
    if threading.current_thread() is not threading.main_thread():
        return False
    if getattr(signal.getsignal(signal.SIGTERM), "_agloc_stop_handler", False):
        return True
    received: list[int] = []

    def handler(signum: int, frame: FrameType | None) -> None:
        if received:
            hard_exit(128 + signum)
        received.append(signum)
        name = signal.Signals(signum).name

        def watchdog() -> None:
            time.sleep(deadline_s)
            print(f"agloc: still running {deadline_s:.0f} s after {name}: exiting now", file=sys.stderr, flush=True)
            hard_exit(128 + signum)

        threading.Thread(target=watchdog, name="agloc-stop-watchdog", daemon=True).start()
        request_stop(f"{name} received")
        raise KeyboardInterrupt(name)

    handler._agloc_stop_handler = True  # type: ignore[attr-defined]
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return True


class StopRequestedError(RuntimeError):
    """Raised by long loops (the odometry's sweeps) once a stop signal arrived."""


def check_stop(what: str) -> None:
    """Raise :class:`StopRequestedError` when a stop signal arrived; long loops call it between items."""
    if _stopping.is_set():
        raise StopRequestedError(f"{what}: stopped by a signal")
