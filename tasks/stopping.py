"""Stages that a stop interrupts end without reporting a failure.

When a flow run is cancelled or gets a SIGTERM, the flows' task runner asks the stages to stop
(``agloc.build.stopping.request_stop``: the odometry's loop raises ``StopRequestedError``, the ALS feature
and keyframe worker processes are terminated) and leaves their threads behind
(``flows.task_runners``). A stage that then failed would report it as its own failure: Prefect
would log an ERROR for it, retry the odometry chunk, or tell the operator that "the ALS feature
worker process died ... check memory". Such a failure is the stop's doing, so the stage's thread
waits instead, unreported, until the process ends a moment later; the server then marks the task
run Cancelled with its flow run, and the cache keeps nothing of it.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from typing import ParamSpec, TypeVar

from agloc.build.stopping import stop_requested

P = ParamSpec("P")
R = TypeVar("R")

_never = threading.Event()


def _wait_for_exit() -> None:
    """Block this thread until the process ends. A module-level function, so that a wrapped task
    pickled by value for a Dask worker refers to it by name instead of carrying the Event (a lock
    cannot be pickled)."""
    _never.wait()


def quiet_when_stopped(fn: Callable[P, R]) -> Callable[P, R]:
    """Wrap a task function: an exception raised after a stop was requested is not reported (the
    thread waits for the process to end). Before any stop, exceptions pass as they are."""

    @functools.wraps(fn)
    def run(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return fn(*args, **kwargs)
        except Exception:
            if not stop_requested() or threading.current_thread() is threading.main_thread():
                raise
            _wait_for_exit()  # the process ends with this thread: nothing of the stopped stage is reported
            raise

    return run
