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
    from agloc.build.stopping import install_stop_handler, hard_exit

    def busy():
        time.sleep(600)

    if __name__ == "__main__":
        install_stop_handler(deadline_s=5.0)
        child = mp.get_context("spawn").Process(target=busy)
        child.start()
        pool = ThreadPoolExecutor(max_workers=1)
        pool.submit(time.sleep, 600)          # a pool thread the interpreter would join on exit
        try:
            # inside the try: the parent may signal as soon as the line is out, before print returns
            print("ready", child.pid, flush=True)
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
    err = proc.stderr.read() if proc.stderr else ""
    assert rc == 130 and "interrupted" in out, f"rc {rc}, stdout {out!r}, stderr {err!r}"
    assert took < 10.0
    assert not child.is_running() or child.status() == psutil.STATUS_ZOMBIE
    assert "SIGTERM received" in err


RESENT = textwrap.dedent("""
    import multiprocessing as mp, os, signal, sys, time
    from agloc.build.stopping import install_stop_handler, hard_exit, request_stop, stop_requested

    def busy():
        time.sleep(600)

    if __name__ == "__main__":
        install_stop_handler(deadline_s=30.0)
        child = mp.get_context("spawn").Process(target=busy)
        child.start()
        print("child", child.pid, flush=True)
        # what the flows' task runner does when Prefect's handler raised for a SIGTERM
        assert request_stop("SIGTERM received") and not request_stop("again") and stop_requested()
        # terminated and reaped by request_stop (so not through multiprocessing's own bookkeeping)
        print("child gone", not os.path.exists(f"/proc/{child.pid}"), flush=True)
        try:
            os.kill(os.getpid(), signal.SIGTERM)  # the flow engine re-sends it to the handler it replaced
            time.sleep(30)
        except KeyboardInterrupt:
            print("interrupted", flush=True)
            hard_exit(130)
""")


def test_a_stop_requested_by_the_flows_still_ends_through_the_command_line_handler() -> None:
    """The command line's handler, reached by the signal once Prefect recorded the run, raises
    KeyboardInterrupt (the build's own exit, 130) although the stop was already requested: not the
    hard exit of a second signal, and the reason printed once."""
    proc = subprocess.run([sys.executable, "-c", RESENT], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 130, proc.stderr
    assert "child gone True" in proc.stdout and "interrupted" in proc.stdout, proc.stdout + proc.stderr
    assert proc.stderr.count("stopping (finished stages are kept") == 1, proc.stderr
    assert "still running" not in proc.stderr
