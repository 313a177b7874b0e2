"""A stage's work in a spawned child process, its progress and log records forwarded to this one.

small_gicp and Open3D hold the GIL for their whole calls, so two odometry chunks run by threads of one
process (the thread task runner, :class:`agloc.build.pipeline.LocalRunner`) take turns: the process
never keeps more than about one core busy, whatever the chunks' threads. :func:`run_in_child` runs one
call in a process of its own, so chunks on several threads use several cores. The child ends with
this process (``agloc.runtime.die_with_parent``) and is terminated by a stop like every child
(:func:`agloc.build.stopping.request_stop`).
"""

from __future__ import annotations

import logging
import os
import signal
import time
import traceback
from collections.abc import Callable
from typing import Any, TypeVar

from agloc.build.progress import ProgressFn
from agloc.errors import AglocError

log = logging.getLogger(__name__)

_GROUP_STOP_GRACE_S = 5.0
"""How long a child ended by SIGTERM or SIGINT waits for this process's own stop to be requested."""

R = TypeVar("R")


class _PipeHandler(logging.Handler):
    """Sends the child's log records (message formatted, no traceback object) to the parent."""

    def __init__(self, conn: Any) -> None:
        super().__init__(logging.INFO)
        self.conn = conn

    def emit(self, record: logging.LogRecord) -> None:
        try:
            record.msg = record.getMessage()
            record.args = None
            if record.exc_info:
                record.exc_text = "".join(traceback.format_exception(*record.exc_info))
                record.exc_info = None
            self.conn.send(("log", record))
        except Exception:  # noqa: BLE001 - a log record never fails the stage
            pass


def _child_main(conn: Any, parent_pid: int, fn: Callable[..., Any], args: tuple[Any, ...],
                kwargs: dict[str, Any], with_progress: bool = True) -> None:
    from agloc.runtime import die_with_parent

    die_with_parent(parent_pid)
    root = logging.getLogger()
    root.addHandler(_PipeHandler(conn))
    root.setLevel(logging.INFO)

    def progress(fraction: float, message: str) -> None:
        conn.send(("progress", fraction, message))

    try:
        result = fn(*args, **kwargs, progress=progress) if with_progress else fn(*args, **kwargs)
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises it
        tb = traceback.format_exc()
        try:
            conn.send(("error", exc, tb))
        except Exception:  # noqa: BLE001 - an exception that does not pickle goes as its text
            conn.send(("error", AglocError(f"{type(exc).__name__}: {exc}"), tb))
        return
    conn.send(("done", result))


def run_in_child(fn: Callable[..., R], *args: Any, progress: ProgressFn | None, what: str, **kwargs: Any) -> R:
    """``fn(*args, **kwargs, progress=...)`` in a spawned process; its result, or its exception raised
    here. ``fn`` must be importable by name (a module-level function) and its arguments and result
    picklable. ``progress`` receives the child's progress calls (None: ``fn`` takes no ``progress``
    and is called without it), and the child's log records of
    level INFO and above go to this process's loggers of the same names. ``what`` names the work in
    errors. Where no process can be started (a daemonic worker of some task runners), it runs here."""
    import multiprocessing as mp

    from agloc.build.stopping import StopRequestedError, stop_requested

    ctx = mp.get_context("spawn")
    reader, writer = ctx.Pipe(duplex=False)
    try:
        proc = ctx.Process(target=_child_main, args=(writer, os.getpid(), fn, args, kwargs, progress is not None),
                           daemon=False, name=f"agloc-{what}")
        proc.start()
    except (AssertionError, OSError, RuntimeError) as exc:
        log.warning("%s in this process (no child process: %s)", what, exc)
        reader.close()
        writer.close()
        return fn(*args, **kwargs, progress=progress) if progress is not None else fn(*args, **kwargs)
    writer.close()  # the child holds its end: EOF here once it exits
    try:
        while True:
            if stop_requested():
                proc.terminate()
                raise StopRequestedError(f"{what}: stopped by a signal")
            if not reader.poll(0.5):
                continue
            try:
                msg = reader.recv()
            except EOFError:
                break
            if msg[0] == "progress":
                if progress is not None:
                    progress(msg[1], msg[2])
            elif msg[0] == "log":
                record = msg[1]
                logging.getLogger(record.name).handle(record)
            elif msg[0] == "error":
                log.debug("%s failed in its child process:\n%s", what, msg[2])
                raise msg[1]
            else:
                return msg[1]  # type: ignore[no-any-return]
    finally:
        reader.close()
        proc.join(timeout=10.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
    code = proc.exitcode
    if code in (-signal.SIGTERM, -signal.SIGINT):
        # a stop of the whole process group (a worker cancelling the flow run, Ctrl-C) reaches the child
        # at the same time as this process, whose own stop may be requested a moment later (inside a
        # Prefect flow run, once its engine has handled the signal): wait for it before calling it a death
        deadline = time.monotonic() + _GROUP_STOP_GRACE_S
        while not stop_requested() and time.monotonic() < deadline:
            time.sleep(0.05)
    if stop_requested():
        raise StopRequestedError(f"{what}: stopped by a signal")
    if code in (-signal.SIGTERM, -signal.SIGINT):
        raise AglocError(f"{what}: its child process was ended by {signal.Signals(-code).name} before finishing "
                         "(not sent to this process); rerun")
    raise AglocError(f"{what}: its child process died (exit code {code}) before finishing; rerun, "
                     "or check memory")
