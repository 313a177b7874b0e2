"""``agloc serve --dask N``'s Dask part: a scheduler and N worker processes from the ``dask`` command
line, workers that import the build's tasks from the repository, a stop that leaves no process behind."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from agloc.errors import AglocError

pytest.importorskip("distributed")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_dask_scheduler_and_workers_start_run_and_stop(tmp_path: Path) -> None:
    import psutil
    from distributed import Client

    from agloc.serve import _stop, agloc_home, start_dask

    home = agloc_home()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    scheduler, workers, address = start_dask(2, host="127.0.0.1", port=_free_port(), env=env, cwd=home,
                                             run_dir=tmp_path, startup_timeout_s=120.0)
    try:
        assert address.startswith("tcp://127.0.0.1:")
        with Client(address, timeout=60) as client:
            assert len(client.scheduler_info(n_workers=-1)["workers"]) == 2
            threads = client.nthreads()
            # what a Prefect task submitted by the DaskTaskRunner needs: the repository's modules
            # (an expression, not a function of this test module: the workers cannot import tests/)
            where = client.run(eval, "__import__('tasks.frontend', fromlist=['odometry']).__file__")
            pids = client.run(os.getpid)
        assert sorted(threads.values()) == [1, 1], "one thread per worker process"
        assert all(Path(f).resolve().is_relative_to(home) for f in where.values()), where
        family = [psutil.Process(scheduler.pid), psutil.Process(workers.pid),
                  *psutil.Process(workers.pid).children(recursive=True)]
        assert set(pids.values()) <= {p.pid for p in family}
    finally:
        _stop(workers)
        _stop(scheduler)
    assert scheduler.poll() is not None and workers.poll() is not None
    _gone, alive = psutil.wait_procs(family, timeout=20)
    assert not alive, f"left running after the stop: {alive}"


def test_dask_start_refuses_no_workers_and_a_taken_port(tmp_path: Path) -> None:
    from agloc.serve import agloc_home, start_dask

    with pytest.raises(AglocError, match="number of Dask workers"):
        start_dask(0, host="127.0.0.1", port=_free_port(), env=dict(os.environ), cwd=agloc_home(), run_dir=tmp_path)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = int(taken.getsockname()[1])
        with pytest.raises(AglocError, match="port"):
            start_dask(1, host="127.0.0.1", port=port, env=dict(os.environ), cwd=agloc_home(), run_dir=tmp_path,
                       startup_timeout_s=60.0)


def test_the_scheduler_file_is_read_only_once_whole(tmp_path: Path) -> None:
    """The scheduler writes its file in place; start_dask read it once it existed and failed on an empty
    one (JSONDecodeError, seen in a full run). Missing, empty or half written: not yet an address."""
    from agloc.serve import _scheduler_address

    f = tmp_path / "dask-scheduler.json"
    assert _scheduler_address(f) is None
    f.write_text("")
    assert _scheduler_address(f) is None
    f.write_text('{"type": "Scheduler", "addr')
    assert _scheduler_address(f) is None
    f.write_text('{"type": "Scheduler", "id": "x"}')
    assert _scheduler_address(f) is None
    f.write_text('{"type": "Scheduler", "address": "tcp://127.0.0.1:8786"}')
    assert _scheduler_address(f) == "tcp://127.0.0.1:8786"
