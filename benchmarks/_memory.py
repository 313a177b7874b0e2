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


class PeakTreeMemory:
    """Context manager sampling the tree's resident memory every ``interval_s``; ``peak_gib`` after."""

    def __init__(self, root: int | None = None, interval_s: float = 0.25) -> None:
        self.root = root or os.getpid()
        self.interval_s = interval_s
        self.peak_bytes = 0
        self.peak_process_bytes = 0  # the largest single process of the tree (a worker's own memory)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            self._stop.wait(self.interval_s)

    def _sample(self) -> None:
        rss = tree_rss(self.root)
        self.peak_bytes = max(self.peak_bytes, sum(rss.values()))
        self.peak_process_bytes = max(self.peak_process_bytes, max(rss.values(), default=0))

    def __enter__(self) -> PeakTreeMemory:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()

    @property
    def peak_gib(self) -> float:
        return self.peak_bytes / 1024**3

    @property
    def peak_process_gib(self) -> float:
        return self.peak_process_bytes / 1024**3


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_measured(cmd: list[str], cwd: str | Path | None = None) -> dict[str, float]:
    """Run ``cmd``; its wall s, CPU s (it and every descendant it waited for), peak GiB of its whole
    process tree and of the tree's largest process. Raises CalledProcessError when it fails."""
    cpu0, t0 = _children_cpu_s(), time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=cwd)
    with PeakTreeMemory(proc.pid) as mem:
        rc = proc.wait()
    wall = time.perf_counter() - t0
    if rc != 0:
        raise subprocess.CalledProcessError(rc, cmd)
    return {"wall_s": wall, "cpu_s": _children_cpu_s() - cpu0, "peak_tree_gib": mem.peak_gib,
            "peak_process_gib": mem.peak_process_gib}
