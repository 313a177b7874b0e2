"""A stage's work in a spawned child process, its progress and log records forwarded to this one.

small_gicp and Open3D hold the GIL for their whole calls, so two odometry chunks run by threads of one
process (the thread task runner, :class:`agloc.build.pipeline.LocalRunner`) take turns: the process
never keeps more than about one core busy, whatever the chunks' threads. :func:`run_in_child` runs one
call in a process of its own, so chunks on several threads use several cores. The child ends with
this process (``agloc.runtime.die_with_parent``) and is terminated by a stop like every child
(:func:`agloc.build.stopping.request_stop`).

A spawned child pays its imports (numpy, SciPy, Open3D, small_gicp, rosbags, agloc's stages: about 1.7 CPU s)
before it computes anything, and the odometry chunks and the ALS features all start at once, when both
cores are already busy. :func:`prestart` starts children that do those imports while this process runs a
one-core stage (``run_sequence_stages`` calls it before the ingest); :func:`run_in_child` hands its call to one
of them when one is waiting, else spawns as before. Each spare runs one call and exits, as a spawned child
does.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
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


SPARE_MODULES = ("numpy", "scipy.spatial", "open3d", "small_gicp", "agloc.build.steps", "agloc.frontend.odometry",
                 "agloc.frontend.ground", "agloc.io.rosbag", "agloc.als.corridor", "agloc.als.features")
"""What a spare child imports before it is given its call: the odometry chunks' and the ALS features'."""


@dataclass
class _Spare:
    proc: Any
    jobs: Any
    """This process's end of the pipe the call is sent on (closing it lets an unused spare exit)."""
    reader: Any
    """This process's end of the pipe the spare's progress, logs and result come back on."""


_spares: list[_Spare] = []
_spares_lock = threading.Lock()
_exit_hook = False


def _spare_main(jobs: Any, conn: Any, parent_pid: int, modules: tuple[str, ...]) -> None:
    from agloc.runtime import die_with_parent

    die_with_parent(parent_pid)
    for name in modules:  # an optional library missing: the call imports what it needs, or fails itself
        with contextlib.suppress(ImportError):
            importlib.import_module(name)
    try:
        fn, args, kwargs, with_progress = jobs.recv()
    except (EOFError, OSError):  # not needed: released, or this process is ending
        return
    _child_main(conn, parent_pid, fn, args, kwargs, with_progress)


def prestart(count: int, modules: tuple[str, ...] = SPARE_MODULES) -> int:
    """Start spare children until ``count`` wait (each importing ``modules``); how many were started.

    Call it from a thread that outlives the calls the spares will take (a spare ends with the thread
    that started it, as every child of :func:`run_in_child` does: ``agloc.runtime.die_with_parent``).
    Where no process can be started it starts none; :func:`run_in_child` then spawns or runs in place."""
    import atexit
    import multiprocessing as mp

    global _exit_hook
    if not _exit_hook:  # after multiprocessing's own exit hook, so it runs first: that one joins every child
        atexit.register(release_spares)
        _exit_hook = True
    ctx = mp.get_context("spawn")
    started = 0
    with _spares_lock:
        _spares[:] = [s for s in _spares if s.proc.is_alive()]
        while len(_spares) < count:
            job_reader, job_writer = ctx.Pipe(duplex=False)
            reader, writer = ctx.Pipe(duplex=False)
            try:
                proc = ctx.Process(target=_spare_main, args=(job_reader, writer, os.getpid(), tuple(modules)),
                                   daemon=False, name="agloc-spare")
                proc.start()
            except (AssertionError, OSError, RuntimeError) as exc:
                log.debug("no spare child process: %s", exc)
                for c in (job_reader, job_writer, reader, writer):
                    c.close()
                break
            job_reader.close()
            writer.close()
            _spares.append(_Spare(proc, job_writer, reader))
            started += 1
    return started


def release_spares() -> int:
    """End the spares nobody took (their pipes closed: each exits at once); how many there were."""
    with _spares_lock:
        left = list(_spares)
        _spares.clear()
    for s in left:
        for c in (s.jobs, s.reader):
            c.close()
    for s in left:
        s.proc.join(timeout=5.0)
        if s.proc.is_alive():
            s.proc.kill()
            s.proc.join()
    return len(left)


def _take_spare(job: tuple[Any, ...]) -> _Spare | None:
    """A waiting spare given ``job`` (fn, args, kwargs, with_progress), or None when none is alive."""
    while True:
        with _spares_lock:
            spare = _spares.pop(0) if _spares else None
        if spare is None:
            return None
        try:
            if not spare.proc.is_alive():
                raise BrokenPipeError("spare exited")
            spare.jobs.send(job)
        except BaseException as exc:
            for c in (spare.jobs, spare.reader):
                c.close()
            spare.proc.join(timeout=1.0)
            if isinstance(exc, OSError | EOFError):  # it died meanwhile: the next one, or a spawn
                continue
            raise  # the call does not pickle: as a spawn's start would
        spare.jobs.close()
        return spare


def run_in_child(fn: Callable[..., R], *args: Any, progress: ProgressFn | None, what: str, **kwargs: Any) -> R:
    """``fn(*args, **kwargs, progress=...)`` in a spawned process; its result, or its exception raised
    here. ``fn`` must be importable by name (a module-level function) and its arguments and result
    picklable. ``progress`` receives the child's progress calls (None: ``fn`` takes no ``progress``
    and is called without it), and the child's log records of
    level INFO and above go to this process's loggers of the same names. ``what`` names the work in
    errors. Where no process can be started (a daemonic worker of some task runners), it runs here."""
    import multiprocessing as mp

    from agloc.build.stopping import StopRequestedError, stop_requested

    spare = _take_spare((fn, args, kwargs, progress is not None))
    if spare is not None:
        proc, reader = spare.proc, spare.reader
    else:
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
