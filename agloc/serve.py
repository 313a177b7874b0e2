"""A local Prefect stack for operators: server (SQLite) and a process worker, as subprocesses.

agloc itself never imports Prefect; this module drives Prefect's own command line, so the library
stays usable without it. For production use the compose stack in docker/ (PostgreSQL server).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request

from agloc.errors import AglocError


def _prefect_cli() -> list[str]:
    exe = shutil.which("prefect", path=os.path.dirname(sys.executable)) or shutil.which("prefect")
    if exe is None:
        raise AglocError("the prefect command is not installed in this environment (pip install prefect)")
    return [exe]


def wait_healthy(api_url: str, timeout_s: float = 60.0) -> None:
    """Poll ``{api_url}/health`` until the server answers."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{api_url}/health", timeout=2) as resp:  # noqa: S310 - loopback
                if resp.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            time.sleep(0.5)
    raise AglocError(f"the Prefect server at {api_url} did not become healthy within {timeout_s:.0f} s")


def run_local_stack(*, host: str = "127.0.0.1", port: int = 4200, pool: str = "agloc-process") -> None:
    """Start server and worker, print where the UI is, and stop both on Ctrl-C."""
    cli = _prefect_cli()
    api = f"http://{host}:{port}/api"
    env = {**os.environ, "PREFECT_API_URL": api}
    server = subprocess.Popen([*cli, "server", "start", "--host", host, "--port", str(port)], env=env)
    worker = None
    try:
        wait_healthy(api)
        subprocess.run([*cli, "work-pool", "create", pool, "--type", "process", "--overwrite"], env=env,
                       check=False, capture_output=True)
        worker = subprocess.Popen([*cli, "worker", "start", "--pool", pool], env=env)
        print(f"Prefect UI: http://{host}:{port}  (PREFECT_API_URL={api})")
        print(f"worker polling pool {pool!r}; deploy with: cd deployments && prefect deploy --all")
        server.wait()
    except KeyboardInterrupt:
        pass
    finally:
        for proc in (worker, server):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
