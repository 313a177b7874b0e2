"""SIGTERM stops a process that runs pool threads and child processes within seconds."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

import psutil

SCRIPT = textwrap.dedent("""
    import multiprocessing as mp, sys, time
    from concurrent.futures import ThreadPoolExecutor
    from agloc.stopping import install_stop_handler, hard_exit

    def busy():
        time.sleep(600)

    if __name__ == "__main__":
        install_stop_handler(deadline_s=5.0)
        child = mp.get_context("spawn").Process(target=busy)
        child.start()
        pool = ThreadPoolExecutor(max_workers=1)
        pool.submit(time.sleep, 600)          # a pool thread the interpreter would join on exit
        print("ready", child.pid, flush=True)
        try:
            while True:
                time.sleep(0.05)
        except KeyboardInterrupt:
            print("interrupted", flush=True)
            hard_exit(130)
""")


def test_sigterm_stops_threads_and_children_quickly() -> None:
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.startswith("ready"), line + (proc.stderr.read() if proc.stderr else "")
    child = psutil.Process(int(line.split()[1]))
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=15)
    took = time.monotonic() - t0
    out = proc.stdout.read()
    assert rc == 130 and "interrupted" in out
    assert took < 10.0
    assert not child.is_running() or child.status() == psutil.STATUS_ZOMBIE
    assert "SIGTERM received" in (proc.stderr.read() if proc.stderr else "")
