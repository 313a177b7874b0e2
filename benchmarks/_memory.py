"""Peak resident memory of a whole process tree (this process or a child and all their
descendants), sampled from /proc: ``ru_maxrss`` reports one process only, and the simulator and the
build run work in child processes (render workers, process task runners)."""

from __future__ import annotations

import contextlib
import os
import resource
import subprocess
import threading
import time
from pathlib import Path
from typing import Self

_PAGE = os.sysconf("SC_PAGE_SIZE")


def _children() -> dict[int, list[int]]:
    tree: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        tree.setdefault(ppid, []).append(int(d.name))
    return tree


def tree_rss(root: int) -> dict[int, int]:
    """Current resident bytes of ``root`` and each of its descendants, by pid."""
    tree = _children()
    out: dict[int, int] = {}
    todo = [root]
    while todo:
        pid = todo.pop()
        with contextlib.suppress(OSError, IndexError, ValueError):
            out[pid] = int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * _PAGE
        todo.extend(tree.get(pid, []))
    return out


def tree_rss_bytes(root: int) -> int:
    """Current resident bytes of ``root`` and all its descendants."""
    return sum(tree_rss(root).values())


class _Sampler:
    """A context manager whose ``_run`` samples on a thread of its own from entry to exit (every
    ``interval_s``, waiting on ``_stop``); ``_finish`` runs after the thread has ended."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        raise NotImplementedError

    def _finish(self) -> None:
        pass

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._finish()


class PeakTreeMemory(_Sampler):
    """Context manager sampling the tree's resident memory every ``interval_s``; ``peak_gib`` after."""

    def __init__(self, root: int | None = None, interval_s: float = 0.25) -> None:
        super().__init__(interval_s)
        self.root = root or os.getpid()
        self.peak_bytes = 0
        self.peak_process_bytes = 0  # the largest single process of the tree (a worker's own memory)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            self._stop.wait(self.interval_s)

    def _sample(self) -> None:
        rss = tree_rss(self.root)
        self.peak_bytes = max(self.peak_bytes, sum(rss.values()))
        self.peak_process_bytes = max(self.peak_process_bytes, max(rss.values(), default=0))

    def _finish(self) -> None:
        self._sample()

    @property
    def peak_gib(self) -> float:
        return self.peak_bytes / 1024**3

    @property
    def peak_process_gib(self) -> float:
        return self.peak_process_bytes / 1024**3


class MachineCores(_Sampler):
    """Context manager sampling how many of the machine's cores are busy (``/proc/stat``, every
    ``interval_s``): ``samples`` is a list of (unix time at the interval's end, busy cores over it).
    Machine-wide, so the build's own only on an otherwise quiet machine; empty where /proc/stat is not."""

    def __init__(self, interval_s: float = 0.5) -> None:
        super().__init__(interval_s)
        self.samples: list[tuple[float, float]] = []

    @staticmethod
    def _read() -> tuple[int, int, int] | None:
        try:
            with open("/proc/stat") as f:
                fields = [int(v) for v in f.readline().split()[1:]]
        except (OSError, ValueError):
            return None
        return sum(fields), fields[3] + fields[4], os.cpu_count() or 1  # total, idle + iowait, cores

    def _run(self) -> None:
        last = self._read()
        while last is not None and not self._stop.wait(self.interval_s):
            now = self._read()
            if now is None:
                return
            dt = max(now[0] - last[0], 1)
            self.samples.append((time.time(), now[2] * (1.0 - (now[1] - last[1]) / dt)))
            last = now

    def mean(self, t0: float, t1: float) -> float:
        """Mean busy cores over the samples ending in (t0, t1 + half an interval]; NaN if none."""
        v = [c for t, c in self.samples if t0 < t <= t1 + 0.5 * self.interval_s]
        return sum(v) / len(v) if v else float("nan")


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_measured(cmd: list[str], cwd: str | Path | None = None,
                 cores: MachineCores | None = None) -> dict[str, float]:
    """Run ``cmd``; its wall s, CPU s (it and every descendant it waited for), peak GiB of its whole
    process tree and of the tree's largest process. ``cores``: a :class:`MachineCores` sampling the
    machine while it runs. Raises CalledProcessError when it fails."""
    cpu0, t0 = _children_cpu_s(), time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=cwd)
    with PeakTreeMemory(proc.pid) as mem, cores if cores is not None else contextlib.nullcontext():
        rc = proc.wait()
    wall = time.perf_counter() - t0
    if rc != 0:
        raise subprocess.CalledProcessError(rc, cmd)
    return {"wall_s": wall, "cpu_s": _children_cpu_s() - cpu0, "peak_tree_gib": mem.peak_gib,
            "peak_process_gib": mem.peak_process_gib}
