"""Running a flow from the command line: its environment, its log file, its Prefect server.

``agloc build`` runs the release flow in its own process. Three things make that robust for an
operator, and they live here rather than in the CLI so a script can do the same:

- Prefect's console output (tracebacks of failed tasks, state changes) goes to a log file unless
  asked for, so a failure reads as one line: Prefect's own logging configuration file
  (``PREFECT_LOGGING_SETTINGS_PATH``) is written with its console handlers replaced by a file.
- Without ``PREFECT_API_URL`` Prefect starts a temporary server and waits
  ``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS`` (default 20 s) for it; on a loaded 2-core
  machine that was too short. The build sets it to 180 s unless the user did, starts the server
  before the flow, and tries once more with a clear message if it still did not answer. The
  server's process is launched before Prefect is imported here (``launch_early_server``), so its
  start-up overlaps the build's own imports.
- With ``PREFECT_API_URL`` set, the server is asked for its health first, so an unreachable one
  is one line instead of minutes of client retries.

``configure_environment`` must run before Prefect is imported (Prefect reads its settings and
logging configuration at import).
"""

from __future__ import annotations

import atexit
import os
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from agloc.errors import AglocError
from agloc.redact import redact

EPHEMERAL_STARTUP_TIMEOUT_S = 180
"""How long a build waits for its temporary Prefect server (Prefect's default of 20 s is too short
for a busy 2-core machine)."""


def _prefect_logging_yaml() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("prefect")
    if spec is None or spec.origin is None:
        raise AglocError("prefect is not installed in this environment: pip install 'agloc[pipeline]'")
    return Path(spec.origin).parent / "logging" / "logging.yml"


def write_logging_config(log_file: Path, out: Path) -> Path:
    """Prefect's logging configuration with every console handler writing to ``log_file`` instead."""
    import yaml

    doc = yaml.safe_load(_prefect_logging_yaml().read_text())
    for name in ("console", "debug"):
        handler = doc["handlers"][name]
        doc["handlers"][name] = {"level": handler.get("level", 0), "class": "logging.FileHandler",
                                 "formatter": "debug" if name == "debug" else "standard",
                                 "filename": str(log_file), "encoding": "utf-8"}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def configure_environment(work_root: Path, *, verbose: bool) -> Path | None:
    """Prefect settings for a command-line build (before Prefect is imported); the log file, if any."""
    # Results persist beside the work files, so a killed build resumes from its cached tasks.
    os.environ.setdefault("PREFECT_LOCAL_STORAGE_PATH", str(work_root / "prefect-results"))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    # the client's usage telemetry notice would be the first thing a build prints (set DO_NOT_TRACK=0 to allow)
    os.environ.setdefault("DO_NOT_TRACK", "1")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", str(EPHEMERAL_STARTUP_TIMEOUT_S))
    if verbose:
        os.environ.setdefault("PREFECT_LOGGING_LEVEL", "INFO")
        return None
    logs = work_root / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    log_file = logs / f"build-{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}.log"
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "INFO")
    if "PREFECT_LOGGING_SETTINGS_PATH" not in os.environ:
        cfg = write_logging_config(log_file, logs / "prefect-logging.yml")
        os.environ["PREFECT_LOGGING_SETTINGS_PATH"] = str(cfg)
    return log_file


def check_remote_server(api_url: str, wait_s: float = 15.0) -> None:
    """The server at ``api_url`` answers ``/health`` within ``wait_s`` seconds, or one clear error."""
    deadline = time.monotonic() + wait_s
    last: Exception | None = None
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{api_url.rstrip('/')}/health", timeout=5) as resp:  # noqa: S310
                if resp.status == 200:
                    return
        except (urllib.error.URLError, OSError) as exc:
            last = exc
        time.sleep(1.0)
    raise AglocError(f"cannot reach the Prefect server at PREFECT_API_URL={redact(api_url)} ({last}); start it "
                     "(agloc serve) or unset PREFECT_API_URL to let the build start a temporary one")


def _temporary_server() -> Any:
    """Prefect's temporary server, started so that it dies with this process however this process
    ends: Prefect stops it on a normal exit, but after ``kill -9`` of ``agloc build`` (an out-of-memory
    kill) its uvicorn process kept running, with its database, until someone found it. On Linux the
    server process asks the kernel for SIGKILL when its parent dies (``PR_SET_PDEATHSIG``), set
    between fork and exec; Prefect's own launch is kept (its arguments and environment), only its
    ``Popen`` gets that ``preexec_fn``."""
    import functools
    import subprocess
    import types
    from unittest import mock

    import prefect.server.api.server as server_module
    from prefect.server.api.server import SubprocessASGIServer

    preexec = _die_with_this_process()

    class TemporaryServer(SubprocessASGIServer):
        # Prefect keeps one server per port in the base class's _instances: created first, this one is
        # the instance Prefect's own clients then find and reuse (no second server is started)

        def _run_uvicorn_command(self) -> subprocess.Popen[Any]:
            if preexec is None:
                return super()._run_uvicorn_command()
            shim = types.SimpleNamespace(**{**vars(subprocess),
                                            "Popen": functools.partial(subprocess.Popen, preexec_fn=preexec)})
            with mock.patch.object(server_module, "subprocess", shim):
                return super()._run_uvicorn_command()

    return TemporaryServer()


def _die_with_this_process() -> Callable[[], None] | None:
    """A ``preexec_fn`` making a child get SIGKILL when this process dies (Linux), or None. Only a
    foreign call and a comparison run in the child: everything is looked up here, before the fork."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes
    import signal

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    parent, sigkill = os.getpid(), int(signal.SIGKILL)

    def preexec() -> None:
        prctl(1, sigkill, 0, 0, 0)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died before the request took effect
            os._exit(1)

    return preexec


_EARLY: dict[str, Any] = {}
"""The temporary server launched by :func:`launch_early_server` (its ``process`` and ``port``), until
:func:`ensure_server` adopts it."""


def launch_early_server() -> None:
    """Start the temporary Prefect server's process now, before Prefect is imported here, so that its
    start-up (uvicorn importing Prefect's server, its database migrations: about 8 s of a 1 km build
    on 2 cores) overlaps this process's own imports instead of following them; :func:`ensure_server`
    adopts it. The command and environment are the ones Prefect's ``SubprocessASGIServer`` uses; no
    launch with ``PREFECT_API_URL`` set. Call it after :func:`configure_environment`."""
    import importlib.util
    import random
    import socket
    import subprocess

    if os.environ.get("PREFECT_API_URL") or _EARLY:
        return
    spec = importlib.util.find_spec("prefect")
    if spec is None or spec.origin is None:
        return  # ensure_server reports it
    port = None
    for candidate in random.sample(range(8000, 9000), 20):  # Prefect's own range for its temporary server
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            try:
                sock.bind(("127.0.0.1", candidate))
            except OSError:
                continue
        port = candidate
        break
    if port is None:
        return
    env = {**os.environ, "PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT__SERVER_FINAL": "1"}
    args = [sys.executable, "-m", "uvicorn", "--app-dir", str(Path(spec.origin).parent.parent), "--factory",
            "prefect.server.api.server:create_app", "--host", "127.0.0.1", "--port", str(port),
            "--log-level", "error", "--lifespan", "on"]
    _EARLY.update(process=subprocess.Popen(args, env=env, preexec_fn=_die_with_this_process()), port=port)
    atexit.register(_stop_unadopted)


def _stop_unadopted() -> None:
    """The early server's process if nothing adopted it: at exit (the build failed before it needed the
    server; where the kernel cannot kill it with this process, not Linux, it would outlive the build), or
    when a profile's URL means the build needs no temporary server."""
    proc = _EARLY.pop("process", None)
    _EARLY.clear()
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()


def _adopt_early_server(server: Any, timeout_s: float) -> str:
    """Make the process :func:`launch_early_server` started ``server``'s own (Prefect's clients then
    find it running, as if ``server.start`` had started it) once it answers ``/health``: "adopted".
    Otherwise the process is gone and ``ensure_server`` starts one the usual way: "none" (there was
    none, or it exited: its port taken, say) or "silent" (it ran but did not answer within
    ``timeout_s``: that was the first of the two tries)."""
    proc, port = _EARLY.pop("process", None), _EARLY.pop("port", None)
    if proc is None:
        return "none"
    waited = not server.running  # a server already running (started by someone else) needs none of it
    if waited:
        server.port, server.server_process, server.running = port, proc, True
        atexit.register(server.stop)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with urllib.request.urlopen(f"{server.api_url}/health", timeout=5) as resp:  # noqa: S310
                    if resp.status == 200:
                        return "adopted"
            except (urllib.error.URLError, OSError):
                pass
            time.sleep(0.1)
        server.server_process, server.running, server.port = None, False, None
    silent = waited and proc.poll() is None
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    return "silent" if silent else "none"


def ensure_server() -> str:
    """The API URL the flow will use: the configured server (checked) or a started temporary one."""
    from prefect.settings import PREFECT_API_URL

    url = PREFECT_API_URL.value()
    if url:
        _stop_unadopted()  # the URL came from a profile: no temporary server after all
        check_remote_server(str(url))
        return str(url)
    from prefect.settings import PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS

    timeout = int(PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS.value())
    server = _temporary_server()
    early = _adopt_early_server(server, timeout)
    if early == "adopted":
        return str(server.api_url)
    if early == "silent":
        print(f"agloc: the temporary Prefect server did not answer within {timeout} s (busy machine?); "
              "trying once more", file=sys.stderr, flush=True)
    for attempt in (2,) if early == "silent" else (1, 2):
        try:
            server.start(timeout=timeout)
            return server.api_url
        except RuntimeError as exc:
            proc = getattr(server, "server_process", None)
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
            if attempt == 2:
                raise AglocError(f"the temporary Prefect server did not answer within {timeout} s, twice "
                                 f"({str(exc).splitlines()[0][:200]}); the machine may be overloaded: raise "
                                 "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS, or run a server (agloc serve) "
                                 "and set PREFECT_API_URL") from None
            print(f"agloc: the temporary Prefect server did not answer within {timeout} s (busy machine?); "
                  "trying once more", file=sys.stderr, flush=True)
    raise AssertionError("unreachable")
