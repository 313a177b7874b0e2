"""The flows' thread task runner: a stopped or cancelled run does not wait for the stages it stops.

Prefect's ``ThreadPoolTaskRunner`` joins its threads when the flow run ends, however it ends. On a
cancel from the UI or the API, or a SIGTERM, that join held the flow-run process for as long as the
running stages took (a chunk of odometry, the ALS features), and the stages the stop interrupted
reported themselves as failed (with an ERROR such as "the ALS feature worker process died ... check
memory"), were retried, or were found by the 8 s watchdog of ``agloc.build.stopping``.

:class:`StopAwareThreadPoolTaskRunner` is that runner with one difference: when the flow run ends by
a ``BaseException`` that is not an ``Exception`` (Prefect's ``TerminationSignal`` for a cancel or a
SIGTERM, ``KeyboardInterrupt``) it does not join. It asks the stages to stop
(:func:`agloc.build.stopping.request_stop`: the flag long loops check, child processes terminated), cancels
what has not started, and leaves the running stages' threads behind. Those are daemon threads, so
the interpreter's exit does not wait for them either; a stage stopped that way never reports
(``tasks.stopping.quiet_when_stopped``), and the server marks its task run Cancelled with its flow
run ("The parent flow run was cancelled."). Finished stages are complete files, so a rerun resumes
from them. An ordinary end (completed, or a stage's exception) joins as before.

It relies on ``ThreadPoolTaskRunner``'s executor attribute and its worker-thread initializer
(Prefect 3.9, pinned in ``docker/constraints.txt``); ``tests/test_task_runners.py`` checks both.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from concurrent.futures import Executor, Future
from queue import SimpleQueue
from typing import Any

from prefect.task_runners import ThreadPoolTaskRunner


def _stopping(exc: BaseException | None) -> bool:
    """Whether the flow run is being ended by a stop (a signal, a cancel, an interrupt)."""
    return exc is not None and not isinstance(exc, Exception)


class StageThreads(Executor):
    """A thread pool of daemon threads: ``ThreadPoolExecutor``'s ``submit`` and ``shutdown`` (with
    ``cancel_futures``), but the interpreter's exit does not join its threads (the standard pool's
    threads are joined at exit even when a stop abandoned them)."""

    def __init__(self, max_workers: int, initializer: Callable[[], None] | None = None,
                 name: str = "agloc-stage") -> None:
        self._max = max(1, int(max_workers))
        self._initializer = initializer
        self._name = name
        self._queue: SimpleQueue[tuple[Future[Any], Callable[..., Any], tuple[Any, ...], dict[str, Any]] | None]
        self._queue = SimpleQueue()
        self._threads: list[threading.Thread] = []
        self._idle = 0
        self._lock = threading.Lock()
        self._shutdown = False

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        with self._lock:
            if self._shutdown:
                raise RuntimeError("cannot schedule new futures after shutdown")
            future: Future[Any] = Future()
            self._queue.put((future, fn, args, kwargs))
            if self._idle > 0:
                self._idle -= 1
            elif len(self._threads) < self._max:
                t = threading.Thread(target=self._work, name=f"{self._name}-{len(self._threads)}", daemon=True)
                self._threads.append(t)
                t.start()
        return future

    def _work(self) -> None:
        if self._initializer is not None:
            self._initializer()
        while True:
            item = self._queue.get()
            if item is None:
                return
            future, fn, args, kwargs = item
            if not future.set_running_or_notify_cancel():
                self._went_idle()
                continue
            try:
                result = fn(*args, **kwargs)
            except BaseException as exc:  # noqa: BLE001 - handed to the future, as ThreadPoolExecutor does
                future.set_exception(exc)
            else:
                future.set_result(result)
            del future, fn, args, kwargs, item
            self._went_idle()

    def _went_idle(self) -> None:
        with self._lock:
            self._idle += 1

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._lock:
            self._shutdown = True
            threads = list(self._threads)
        if cancel_futures:
            pending: list[Future[Any]] = []
            while True:
                try:
                    item = self._queue.get_nowait()
                except Exception:  # noqa: BLE001 - queue.Empty: nothing queued any more
                    break
                if item is not None:
                    pending.append(item[0])
            for future in pending:
                future.cancel()
        for _ in threads:
            self._queue.put(None)
        if wait:
            for t in threads:
                t.join()


class StopAwareThreadPoolTaskRunner(ThreadPoolTaskRunner):  # type: ignore[type-arg]
    """Prefect's thread task runner on :class:`StageThreads`, which does not wait for running stages
    when the flow run is stopped (see the module docstring)."""

    def __enter__(self) -> StopAwareThreadPoolTaskRunner:
        super().__enter__()
        unused = self._executor  # the runner's own pool: no thread started yet
        self._executor = StageThreads(self._max_workers, initializer=self._register_worker_thread)  # type: ignore[assignment]
        if unused is not None:
            unused.shutdown(wait=False)
        return self

    _ending_by: BaseException | None = None

    def cancel_all(self) -> None:
        exc = self._ending_by or sys.exc_info()[1]
        if not _stopping(exc):
            super().cancel_all()
            return
        from agloc.build.stopping import request_stop

        request_stop(stop_reason(exc))
        if self._executor is not None:
            # no cancel events: a stage told to cancel itself now would report a crash; queued ones
            # never start, running ones are left to end with the process
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None

    def __exit__(self, exc_type: Any, exc_value: Any, traceback: Any) -> None:
        self._ending_by = exc_value  # what cancel_all, called by the base class here, decides on
        try:
            super().__exit__(exc_type, exc_value, traceback)
        finally:
            self._ending_by = None


def stop_reason(exc: BaseException | None) -> str:
    """What ended a run, for a message: the signal's name, or the exception's type."""
    import signal

    signum = getattr(exc, "signal", None)
    if isinstance(signum, int):
        try:
            return f"{signal.Signals(signum).name} received"
        except ValueError:
            return f"signal {signum} received"
    return f"{type(exc).__name__} received" if exc is not None else "stop requested"
