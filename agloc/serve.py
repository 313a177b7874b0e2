"""A local Prefect stack for operators: server (SQLite) and a process worker, as subprocesses.

agloc itself never imports Prefect; this module drives Prefect's own command line, so the library
stays usable without it. For production use the compose stack in docker/ (PostgreSQL server).

What an operator gets from ``agloc serve``:

- the server, waited for as long as it is alive and starting (a busy machine can take minutes to
  migrate a new database), and given up on at once when it exits;
- the ``agloc-process`` work pool and the ``agloc-tile-download`` concurrency limit;
- a worker whose flow runs start in the repository (``AGLOC_HOME``: the pull step of
  ``deployments/prefect.yaml`` changes into it, so entry points and relative data paths resolve);
- with ``--dask N``, a Dask scheduler and N single-threaded Dask worker processes beside them
  (``dask scheduler``, ``dask worker`` of the ``dask`` extra) for ``agloc build --runner dask
  --dask-address``; the scheduler's address is printed (docs/scaling.md: workers on other machines);
- a clean stop: SIGINT or SIGTERM stops the Dask workers and scheduler, worker and server, each with
  its own children.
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
from collections.abc import Callable
from pathlib import Path
from types import FrameType

from agloc.errors import AglocError

TILE_DOWNLOAD_TAG = "agloc-tile-download"
"""Tag of the tile download tasks; its concurrency limit bounds downloads across all builds."""

DEFAULT_POOL = "agloc-process"


def agloc_command() -> str:
    """How to run this agloc from any shell: the ``agloc`` script beside this interpreter (a venv's
    ``bin/agloc``, which works with the venv not on PATH), else ``python -m agloc.cli``."""
    import shlex

    script = Path(sys.executable).parent / "agloc"
    if script.is_file() and os.access(script, os.X_OK):
        return shlex.quote(str(script))
    return f"{shlex.quote(sys.executable)} -m agloc.cli"


def _prefect_cli() -> list[str]:
    exe = shutil.which("prefect", path=os.path.dirname(sys.executable)) or shutil.which("prefect")
    if exe is None:
        raise AglocError("the prefect command is not installed in this environment: pip install 'agloc[pipeline]'")
    return [exe]


def agloc_home() -> Path:
    """The folder deployments run in: ``AGLOC_HOME``, else the checkout this package runs from."""
    env = os.environ.get("AGLOC_HOME")
    if env:
        home = Path(env).expanduser().resolve()
        if not (home / "deployments" / "prefect.yaml").is_file():
            raise AglocError(f"AGLOC_HOME={home}: no deployments/prefect.yaml there; point it at the agloc "
                             "repository (or the image's /opt/agloc)")
        return home
    here = Path(__file__).resolve().parents[1]
    for cand in (here, Path.cwd().resolve()):
        if (cand / "deployments" / "prefect.yaml").is_file() and (cand / "flows" / "build.py").is_file():
            return cand
    raise AglocError("cannot find the agloc repository (deployments/prefect.yaml, flows/build.py): run from it "
                     "or set AGLOC_HOME")


def wait_healthy(api_url: str, alive: Callable[[], bool] | None = None, timeout_s: float = 600.0,
                 say: Callable[[str], None] | None = None) -> float:
    """Poll ``{api_url}/health`` until the server answers; the seconds it took.

    Waits while ``alive()`` is true (the server process runs) up to ``timeout_s``, saying every
    15 s that it still waits; a server process that exits ends the wait at once.
    """
    t0 = time.monotonic()
    next_note = t0 + 15.0
    while True:
        try:
            with urllib.request.urlopen(f"{api_url}/health", timeout=5) as resp:  # noqa: S310 - loopback
                if resp.status == 200:
                    return time.monotonic() - t0
        except (urllib.error.URLError, OSError):
            pass
        now = time.monotonic()
        if alive is not None and not alive():
            raise AglocError(f"the Prefect server for {api_url} exited while starting (see its output above)")
        if now - t0 > timeout_s:
            raise AglocError(f"the Prefect server at {api_url} did not become healthy within {timeout_s:.0f} s; "
                             "raise --startup-timeout on a busy machine")
        if say is not None and now >= next_note:
            say(f"still waiting for the Prefect server ({now - t0:.0f} s)")
            next_note = now + 15.0
        time.sleep(0.5)


def _run(cli: list[str], args: list[str], env: dict[str, str], what: str) -> str:
    res = subprocess.run([*cli, *args], env=env, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise AglocError(f"{what} failed: {(res.stderr or res.stdout).strip()[-400:]}")
    return res.stdout


DEFAULT_TILE_LIMIT = 4


def prepare_server(env: dict[str, str], *, pool: str = DEFAULT_POOL, tile_limit: int | None = None) -> None:
    """The work pool and the tile download concurrency limit on the server of ``env`` (idempotent).

    ``tile_limit`` None keeps an existing limit (creating it at ``DEFAULT_TILE_LIMIT`` when there is none).
    """
    cli = _prefect_cli()
    _run(cli, ["work-pool", "create", pool, "--type", "process", "--overwrite"], env, f"creating work pool {pool}")
    if tile_limit is None:
        have = subprocess.run([*cli, "concurrency-limit", "inspect", TILE_DOWNLOAD_TAG], env=env, capture_output=True,
                              check=False)
        if have.returncode == 0:
            return
        tile_limit = DEFAULT_TILE_LIMIT
    _run(cli, ["concurrency-limit", "create", TILE_DOWNLOAD_TAG, str(tile_limit)], env,
         f"creating the {TILE_DOWNLOAD_TAG} concurrency limit")


def _stop(proc: subprocess.Popen[bytes] | None, timeout_s: float = 15.0) -> None:
    """SIGTERM to the process group of ``proc`` (it and its children), SIGKILL after ``timeout_s``."""
    if proc is None or proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _dask_cli() -> list[str]:
    exe = shutil.which("dask", path=os.path.dirname(sys.executable)) or shutil.which("dask")
    if exe is None:
        raise AglocError("the dask command is not installed in this environment: pip install 'agloc[pipeline,dask]'")
    return [exe]


def _scheduler_address(info_file: Path) -> str | None:
    """The address in a Dask scheduler file, or None while the file is missing or not yet whole."""
    import json

    try:
        address = json.loads(info_file.read_text()).get("address")
    except (OSError, ValueError, AttributeError):
        return None
    return str(address) if address else None


def start_dask(n_workers: int, *, host: str, port: int, env: dict[str, str], cwd: Path, run_dir: Path,
               startup_timeout_s: float = 120.0) -> tuple[subprocess.Popen[bytes], subprocess.Popen[bytes], str]:
    """A Dask scheduler on ``host:port`` and ``n_workers`` worker processes of one thread each (every
    registration holds its submap and ALS target: processes, not threads, bound the memory and the GIL).

    Each leads its own process group (``_stop`` stops a worker's nanny and processes together). The
    workers run in ``cwd`` with it on PYTHONPATH, so the ``tasks`` and ``flows`` a build submits import
    there. Returns (scheduler, workers, the scheduler's address) once all workers have joined.
    """
    if n_workers < 1:
        raise AglocError(f"--dask {n_workers}: give the number of Dask workers to start (1 or more)")
    cli = _dask_cli()
    run_dir.mkdir(parents=True, exist_ok=True)
    info_file = run_dir / "dask-scheduler.json"
    info_file.unlink(missing_ok=True)
    path = os.pathsep.join(p for p in (str(cwd), env.get("PYTHONPATH", "")) if p)
    denv = {**env, "PYTHONPATH": path}
    scheduler = subprocess.Popen([*cli, "scheduler", "--host", host, "--port", str(port), "--no-dashboard",
                                  "--scheduler-file", str(info_file)], env=denv, cwd=cwd, start_new_session=True)
    workers: subprocess.Popen[bytes] | None = None
    try:
        deadline = time.monotonic() + startup_timeout_s
        # the scheduler writes its file in place: it can exist, empty or half written, for a moment
        while (address := _scheduler_address(info_file)) is None:
            if scheduler.poll() is not None:
                raise AglocError(f"the Dask scheduler exited (code {scheduler.returncode}) while starting on "
                                 f"{host}:{port}; is the port taken? (--dask-port)")
            if time.monotonic() > deadline:
                raise AglocError(f"the Dask scheduler did not start within {startup_timeout_s:.0f} s")
            time.sleep(0.2)
        workers = subprocess.Popen([*cli, "worker", address, "--nworkers", str(n_workers), "--nthreads", "1",
                                    "--name", "agloc", "--no-dashboard"], env=denv, cwd=cwd,
                                   start_new_session=True)
        from distributed import Client

        with Client(address, timeout=startup_timeout_s) as client:
            while len(client.scheduler_info(n_workers=-1)["workers"]) < n_workers:
                if workers.poll() is not None:
                    raise AglocError(f"the Dask workers exited (code {workers.returncode}) while starting")
                if time.monotonic() > deadline:
                    raise AglocError(f"{n_workers} Dask workers did not join {address} within "
                                     f"{startup_timeout_s:.0f} s")
                time.sleep(0.2)
        return scheduler, workers, address
    except BaseException:
        _stop(workers)
        _stop(scheduler)
        raise


def run_local_stack(*, host: str = "127.0.0.1", port: int = 4200, pool: str = DEFAULT_POOL,
                    startup_timeout_s: float = 600.0, tile_limit: int = DEFAULT_TILE_LIMIT,
                    dask_workers: int = 0, dask_host: str | None = None, dask_port: int = 8786) -> None:
    """Start server and worker (and, with ``dask_workers``, a Dask scheduler and workers), print where
    the UI is and how to deploy, stop all of them on SIGINT/SIGTERM."""
    cli = _prefect_cli()
    home = agloc_home()
    api = f"http://{host}:{port}/api"
    from agloc.runtime import configure_process

    configure_process()  # the worker's flow-run processes inherit it
    env = {**os.environ, "PREFECT_API_URL": api, "AGLOC_HOME": str(home),
           "PREFECT_SERVER_ANALYTICS_ENABLED": os.environ.get("PREFECT_SERVER_ANALYTICS_ENABLED", "false")}

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, on_signal)
    server = worker = dask_scheduler = dask_workers_proc = None
    dask_dir: Path | None = None
    try:
        # each child leads its own process group, so stopping it stops what it started
        server = subprocess.Popen([*cli, "server", "start", "--host", host, "--port", str(port)], env=env,
                                  start_new_session=True)
        took = wait_healthy(api, alive=lambda: server is not None and server.poll() is None,
                            timeout_s=startup_timeout_s, say=lambda m: print(f"agloc serve: {m}", flush=True))
        prepare_server(env, pool=pool, tile_limit=tile_limit)
        worker = subprocess.Popen([*cli, "worker", "start", "--pool", pool, "--type", "process"], env=env, cwd=home,
                                  start_new_session=True)
        print(f"Prefect UI: http://{host}:{port}  (server healthy after {took:.0f} s; PREFECT_API_URL={api})",
              flush=True)
        print(f"worker polling pool {pool!r} in {home}; tile downloads limited to {tile_limit} at a time", flush=True)
        print(f"register the deployments and their schedules with:\n  PREFECT_API_URL={api} {agloc_command()} deploy",
              flush=True)
        children = {"Prefect server": server, "Prefect worker": worker}
        if dask_workers:
            import tempfile

            dask_dir = Path(tempfile.mkdtemp(prefix="agloc-dask-"))
            dask_scheduler, dask_workers_proc, address = start_dask(
                dask_workers, host=dask_host or host, port=dask_port, env=env, cwd=home, run_dir=dask_dir,
                startup_timeout_s=min(startup_timeout_s, 300.0))
            children.update({"Dask scheduler": dask_scheduler, "Dask workers": dask_workers_proc})
            print(f"Dask scheduler: {address} with {dask_workers} worker process(es); build on it with:\n"
                  f"  {agloc_command()} build CITY --runner dask --dask-address {address}", flush=True)
        while all(p.poll() is None for p in children.values()):
            time.sleep(0.5)
        dead = next(name for name, p in children.items() if p.poll() is not None)
        raise AglocError(f"the {dead} exited (code {children[dead].returncode}); stopping the stack")
    except KeyboardInterrupt:
        print("agloc serve: stopping " + ("the Dask workers and scheduler, " if dask_scheduler else "")
              + "worker and server", flush=True)
    finally:
        _stop(dask_workers_proc)
        _stop(dask_scheduler)
        _stop(worker)
        _stop(server)
        if dask_dir is not None:
            shutil.rmtree(dask_dir, ignore_errors=True)
        signal.signal(signal.SIGTERM, previous)
