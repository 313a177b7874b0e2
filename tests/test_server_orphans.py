"""The temporary Prefect server of `agloc build` dies with the build, however the build ends
(#29: after kill -9 of agloc build its uvicorn server kept running)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from _procs import alive, gone_within

ROOT = Path(__file__).resolve().parents[1]

PARENT = textwrap.dedent('''
    import os, sys, time
    from flows.local import ensure_server, launch_early_server, _EARLY
    if "--early" in sys.argv:  # as agloc build does: the process launched before Prefect is imported
        launch_early_server()
        assert "prefect" not in sys.modules
        early = _EARLY["process"]
        if "--early-dies" in sys.argv:  # it cannot serve (its port taken, say): ensure_server starts one
            early.kill()
            early.wait()
    from prefect.server.api.server import SubprocessASGIServer
    url = ensure_server()
    server = SubprocessASGIServer()  # what Prefect's clients look up: the same, started server
    assert server.server_process is not None and server.api_url == url
    if "--early" in sys.argv:
        assert (server.server_process is early) is ("--early-dies" not in sys.argv), "early process adopted?"
    print(server.server_process.pid, flush=True)
    time.sleep(600)
''')


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.parametrize("how", [[], ["--early"], ["--early", "--early-dies"]],
                         ids=["started-by-ensure_server", "launched-early-and-adopted", "launched-early-died"])
def test_the_temporary_server_dies_with_a_killed_build(tmp_path: Path, how: list[str]) -> None:
    """The server answers and dies with its build however it was started: by ``ensure_server``, or
    launched before Prefect's import (agloc build) and adopted, or, that one gone, started anew."""
    script = tmp_path / "build.py"
    script.write_text(PARENT)
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(PYTHONPATH=str(ROOT), PREFECT_HOME=str(tmp_path / "prefect"),
               PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="180", PREFECT_SERVER_ANALYTICS_ENABLED="false")
    parent = subprocess.Popen([sys.executable, str(script), *how], stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        assert parent.stdout is not None
        line = parent.stdout.readline()
        assert line.strip().isdigit(), f"the script did not start a server ({parent.poll()})"
        server = int(line)
        assert alive(server)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        assert gone_within(server, 15), f"the temporary server {server} outlived its killed build"
    finally:
        parent.kill()


UNUSED = textwrap.dedent('''
    import sys
    import flows.local as local
    local._die_with_this_process = lambda: None  # as where the kernel cannot tie it to this process
    local.launch_early_server()
    print(local._EARLY["process"].pid, flush=True)
    sys.exit(1)  # the build fails before it needs the server (an import error, say)
''')


def test_an_early_server_nothing_adopted_is_stopped_at_exit(tmp_path: Path) -> None:
    """The server launched before Prefect's import goes with a build that ends before adopting it, even
    without the kernel's parent-death signal (not Linux)."""
    script = tmp_path / "fails.py"
    script.write_text(UNUSED)
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(PYTHONPATH=str(ROOT), PREFECT_HOME=str(tmp_path / "prefect"), PREFECT_SERVER_ANALYTICS_ENABLED="false")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, cwd=ROOT, timeout=60)
    assert run.returncode == 1, run.stderr
    pid = int(run.stdout.strip())
    assert gone_within(pid, 15), f"the early server {pid} outlived the build that did not use it"
