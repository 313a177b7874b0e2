"""Sequences in parallel through the operator's path (issue 30, items 1 and 5): ``agloc serve --dask N``
started here, then the same city of three drives built against that server twice in this run,
``--runner dask --dask-address`` with ``--parallel-sequences 1`` and then ``--parallel-sequences 3``,
each in a fresh work root, the Dask workers warmed up before the first (each imports what the tasks
need: the first build would otherwise pay the workers' start-up alone). Read back from the Prefect API: the sequence subflow runs' start and end
and every stage task run; from the Dask scheduler's task stream: which worker ran each task; from
/proc, sampled every ``--sample-s``: the CPU and memory of every Dask worker process (its children
included), of the build's process tree, of the rest of the stack (Prefect server and worker, Dask
scheduler) and of the whole machine (so the other users' load is known, not guessed).

    .venv/bin/python benchmarks/bench_sequences.py [--city DIR] [--out /tmp/agloc-bench-sequences]
        [--dask-workers 3] [--port 4290] [--dask-port 8796] [--report-only]

Prints, per build: wall, CPU by part (Dask workers, build process tree, server/scheduler), CPU
utilisation against the machine's cores, the load average; the sequence runs' start / end; a table
of stage spans per sequence; and writes under ``--out``:

- ``timeline.png``: one row per sequence, one bar per stage (the first task's start to the last
  one's end), serial above, parallel below, on one time axis each;
- ``raw.json``: everything read (task runs, task stream, the CPU samples), for ``--report-only``;
- ``timings.json``: the measured stage costs of the serial build per km of drive (CPU s, wall s,
  tasks, peak memory of the worker running a task), the input of ``agloc.build.schedule``;
- the scheduling model's prediction for the serial and the parallel build beside the measured
  wall times (``agloc.build.schedule.predict_release``), and for ``--plan-km`` km in
  ``--plan-sequences`` sequences on ``--plan-machines`` machines of ``--plan-cores`` cores.

The city (unless ``--city`` names one): ``agloc.synthetic.simulate(length_m=300, drives=3, seed=1,
pitch_m=40, camera_rate_hz=0.2, lidar_azimuth_step_deg=4, als_spacing_m=0.5)``, docs/scaling.md's.
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

# ruff: noqa: E402
import argparse
import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
_TICK = os.sysconf("SC_CLK_TCK")
_PAGE = os.sysconf("SC_PAGE_SIZE")

# ------------------------------------------------------------------------------------------
# /proc sampling


def _proc_table() -> dict[int, tuple[int, float, int]]:
    """pid -> (ppid, CPU s of it and its reaped children, resident bytes), for every process."""
    out: dict[int, tuple[int, float, int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            f = (d / "stat").read_text().rsplit(")", 1)[1].split()
            rss = int((d / "statm").read_text().split()[1]) * _PAGE
        except (OSError, IndexError, ValueError):
            continue
        # fields after the name: state ppid ... utime(11) stime(12) cutime(13) cstime(14)
        cpu = (int(f[11]) + int(f[12]) + int(f[13]) + int(f[14])) / _TICK
        out[int(d.name)] = (int(f[1]), cpu, rss)
    return out


def _tree(table: dict[int, tuple[int, float, int]], root: int, skip: set[int] | frozenset[int] = frozenset()
          ) -> tuple[float, int]:
    """CPU s and resident bytes of ``root`` and its descendants (not descending into ``skip``)."""
    kids: dict[int, list[int]] = {}
    for pid, (ppid, _, _) in table.items():
        kids.setdefault(ppid, []).append(pid)
    cpu, rss, todo = 0.0, 0, [root]
    while todo:
        pid = todo.pop()
        if pid in skip or pid not in table:
            continue
        cpu += table[pid][1]
        rss += table[pid][2]
        todo.extend(kids.get(pid, []))
    return cpu, rss


def _machine_busy_s() -> float:
    """CPU s the whole machine has been busy (all users), from /proc/stat."""
    f = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(x) for x in f[:8])
    return (user + nice + system + irq + softirq + steal) / _TICK


class Sampler:
    """Every ``interval_s``: per named root pid, the CPU s (monotone: a child's CPU moves to its parent
    when reaped) and resident bytes of its tree; the machine's busy CPU s and the load average."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self.roots: dict[str, int] = {}
        self.skip: dict[str, set[int]] = {}
        self.samples: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._thread = threading.Thread(target=self._run, daemon=True)

    def watch(self, name: str, pid: int, skip: set[int] | None = None) -> None:
        with self._lock:
            self.roots[name] = pid
            self.skip[name] = skip or set()

    def unwatch(self, name: str) -> None:
        with self._lock:
            self.roots.pop(name, None)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.is_set():
            t = time.time()
            table = _proc_table()
            row: dict[str, Any] = {"t": t, "busy": _machine_busy_s(), "load1": os.getloadavg()[0], "own": {}}
            with self._lock:
                roots = dict(self.roots)
            for name, pid in roots.items():
                cpu, rss = _tree(table, pid, self.skip.get(name, set()))
                cpu = max(cpu, self._last.get(name, 0.0))  # a process gone before its parent reaped it
                self._last[name] = cpu
                row["own"][name] = (round(cpu, 2), rss)
            self.samples.append(row)
            self._stop.wait(self.interval_s)


# ------------------------------------------------------------------------------------------
# the city, the stack, the builds


def ensure_city(city: Path) -> Path:
    if (city / "city.yaml").is_file():
        return city
    from agloc.synthetic.simulation import simulate

    t0 = time.perf_counter()
    print(f"simulating the three-drive city into {city}", flush=True)
    simulate(city, length_m=300.0, seed=1, drives=3, pitch_m=40.0, camera_rate_hz=0.2, lidar_azimuth_step_deg=4.0,
             als_spacing_m=0.5)
    print(f"  simulated in {time.perf_counter() - t0:.0f} s", flush=True)
    return city


def start_serve(out: Path, port: int, dask_port: int, n_workers: int) -> tuple[subprocess.Popen[str], str, str]:
    """``agloc serve --dask N`` on its own Prefect home (a fresh SQLite database); its API and Dask address."""
    home = out / "prefect-home"
    shutil.rmtree(home, ignore_errors=True)
    env = {**os.environ, "PREFECT_HOME": str(home)}
    env.pop("PREFECT_API_URL", None)
    log = (out / "serve.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "agloc.cli", "serve", "--port", str(port), "--dask", str(n_workers),
                             "--dask-port", str(dask_port)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=log, text=True, start_new_session=True)
    address = None
    assert proc.stdout is not None
    for line in proc.stdout:
        print(f"  serve: {line.rstrip()}", flush=True)
        m = re.search(r"Dask scheduler: (tcp://\S+)", line)
        if m:
            address = m.group(1)
            break
    if address is None:
        raise SystemExit(f"agloc serve exited (code {proc.wait()}) before printing the Dask address; see {out}/serve.log")
    threading.Thread(target=_drain, args=(proc.stdout,), daemon=True).start()  # serve keeps printing
    return proc, f"http://127.0.0.1:{port}/api", address


def _drain(stream: Any) -> None:
    for _ in stream:
        pass


def stop_serve(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _iso(dt: datetime | None) -> float | None:
    return dt.timestamp() if dt is not None else None


def read_runs(t0: float, t1: float) -> dict[str, Any]:
    """The flow runs started in [t0, t1] and all their task runs, from the Prefect API."""
    from prefect.client.orchestration import get_client

    from tasks.stages import stage_tasks

    by_fn = {t.fn.__qualname__: name for name, t in stage_tasks().items()}
    flows: list[dict[str, Any]] = []
    tasks: list[dict[str, Any]] = []
    with get_client(sync_client=True) as client:
        names = {f.id: f.name for f in client.read_flows()}
        offset = 0
        while True:
            page = client.read_flow_runs(limit=200, offset=offset)
            offset += len(page)
            for r in page:
                s = _iso(r.start_time)
                if s is not None and t0 - 1 <= s <= t1:
                    flows.append({"id": str(r.id), "name": r.name, "flow": names.get(r.flow_id, "?"), "start": s,
                                  "end": _iso(r.end_time), "state": r.state_name})
            if len(page) < 200:
                break
        ids = {f["id"] for f in flows}
        offset = 0
        while True:
            tpage = client.read_task_runs(limit=200, offset=offset)
            offset += len(tpage)
            for tr in tpage:
                if str(tr.flow_run_id) in ids and tr.start_time is not None:
                    fn = tr.task_key.rsplit("-", 1)[0]
                    tasks.append({"name": tr.name, "flow_run": str(tr.flow_run_id), "stage": by_fn.get(fn, fn),
                                  "start": _iso(tr.start_time), "end": _iso(tr.end_time), "state": tr.state_name})
            if len(tpage) < 200:
                break
    return {"flows": flows, "tasks": tasks}


def task_stream(address: str, t0: float, t1: float) -> list[dict[str, Any]]:
    """Each task the Dask scheduler ran in [t0, t1]: its worker and compute start / stop."""
    from distributed import Client

    rows = []
    with Client(address, timeout=60) as client:
        for e in client.get_task_stream(start=t0, stop=t1 + 5):
            for ss in e.get("startstops", []):
                if ss.get("action") == "compute":
                    rows.append({"key": str(e["key"]), "worker": e["worker"], "start": ss["start"], "stop": ss["stop"]})
    return rows


WARM = ("tasks.stages", "flows.build", "agloc.build.steps", "agloc.frontend.odometry", "agloc.frontend.registration",
        "agloc.frontend.loops", "agloc.frontend.submaps", "agloc.als.features", "agloc.als.corridor",
        "agloc.graph.factor_graph", "agloc.release.package", "agloc.bench.evaluation", "open3d", "small_gicp", "gtsam")
"""What a worker imports for its first tasks: imported in every worker before the first build, so the
serial build (the first) does not pay the workers' start-up that the parallel one (the second) skips."""


def _warm() -> list[str]:
    import importlib

    from tasks.stages import stage_tasks

    failed = []
    for name in WARM:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            failed.append(f"{name}: {exc}")
    stage_tasks()
    return failed


def worker_pids(address: str) -> dict[str, int]:
    """Each Dask worker's pid, after it imported what the tasks need (:data:`WARM`)."""
    from distributed import Client

    with Client(address, timeout=60) as client:
        client.get_task_stream()  # installs the scheduler's task stream plugin before the builds
        t0 = time.perf_counter()
        failed = {w: f for w, f in client.run(_warm).items() if f}
        print(f"  workers warmed up in {time.perf_counter() - t0:.1f} s" + (f" (failed: {failed})" if failed else ""),
              flush=True)
        return {str(k): int(v) for k, v in client.run(os.getpid).items()}


def run_build(city: Path, out: Path, mode: str, parallel: int, api: str, address: str,
              sampler: Sampler) -> dict[str, Any]:
    """``agloc build`` of ``city`` against the served stack, sampled; what the Prefect API and the Dask
    task stream say of it."""
    d = out / mode
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    env = {**os.environ, "PREFECT_API_URL": api}
    cmd = [sys.executable, "-m", "agloc.cli", "build", str(city / "city.yaml"), "--out", str(d / "out"),
           "--work", str(d / "work"), "--version", "0.1.0", "--runner", "dask", "--dask-address", address,
           "--parallel-sequences", str(parallel), "--truth", str(city / "truth")]
    print(f"building {mode}: --parallel-sequences {parallel}", flush=True)
    ru0 = os.times()
    own0 = ru0.user + ru0.system
    t0 = time.time()
    with (d / "build.out").open("w") as log:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        sampler.watch("build", proc.pid)
        rc = proc.wait()
    t1 = time.time()
    sampler.unwatch("build")
    ru1 = os.times()
    if rc != 0:
        raise SystemExit(f"the {mode} build failed (code {rc}): see {d / 'build.out'}")
    time.sleep(2.0)  # the last samples after the build
    print(f"  {t1 - t0:.1f} s wall", flush=True)
    return {"mode": mode, "parallel": parallel, "t0": t0, "t1": t1, "wall_s": t1 - t0,
            "build_cpu_s": (ru1.children_user - ru0.children_user) + (ru1.children_system - ru0.children_system),
            "bench_cpu_s": ru1.user + ru1.system - own0,
            "runs": read_runs(t0, t1), "stream": task_stream(address, t0, t1), "work": str(d / "work")}


def _stack_parts(serve_pid: int) -> dict[str, int]:
    """The Prefect server's and the Dask scheduler's pids among ``agloc serve``'s children."""
    parts = {}
    for pid, (ppid, _, _) in _proc_table().items():
        if ppid != serve_pid:
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if " server start" in cmd:
            parts["Prefect server"] = pid
        elif " scheduler " in cmd:
            parts["Dask scheduler"] = pid
    return parts


def measure(args: argparse.Namespace) -> dict[str, Any]:
    city = ensure_city(args.city)
    args.out.mkdir(parents=True, exist_ok=True)
    sampler = Sampler(args.sample_s)
    sampler.start()
    proc, api, address = start_serve(args.out, args.port, args.dask_port, args.dask_workers)
    try:
        wpids = worker_pids(address)
        for w, pid in wpids.items():
            sampler.watch(f"worker {w}", pid)
        parts = _stack_parts(proc.pid)
        for name, pid in parts.items():
            sampler.watch(name, pid)
        sampler.watch("stack", proc.pid, skip=set(wpids.values()) | set(parts.values()))
        os.environ["PREFECT_API_URL"] = api  # this process's own client (read_runs), before prefect is imported
        modes = [(m, n) for m, n in (("serial", 1), ("parallel", args.dask_workers)) if m in args.modes]
        builds = [run_build(city, args.out, mode, n, api, address, sampler) for mode, n in modes]
    finally:
        stop_serve(proc)
        sampler.stop()
    km = {}
    for s in sorted((Path(builds[0]["work"]) / _city_name(city)).iterdir()):
        if (s / "ingest" / "initial_lidar.tum").is_file():
            _, xyz = _tum_xyz(s / "ingest" / "initial_lidar.tum")
            km[s.name] = float(sum(((b[0] - a[0]) ** 2 + (b[1] - a[1]) ** 2 + (b[2] - a[2]) ** 2) ** 0.5
                                   for a, b in zip(xyz[:-1], xyz[1:], strict=True)) / 1000.0)
    raw = {"city": str(city), "dask_workers": args.dask_workers, "cores": os.cpu_count(), "workers": wpids,
           "builds": builds, "samples": sampler.samples, "km": km}
    (args.out / "raw.json").write_text(json.dumps(raw))
    return raw


def _city_name(city: Path) -> str:
    from agloc.config import load_city

    return load_city(city / "city.yaml").name


def _tum_xyz(path: Path) -> tuple[list[float], list[tuple[float, float, float]]]:
    t, xyz = [], []
    for line in path.read_text().splitlines():
        f = line.split()
        if len(f) >= 4 and not line.startswith("#"):
            t.append(float(f[0]))
            xyz.append((float(f[1]), float(f[2]), float(f[3])))
    return t, xyz


# ------------------------------------------------------------------------------------------
# what was measured


THREADS = {"odometry_chunk": 2.0, "register_submaps": 2.0, "register_loops": 2.0}
"""Cores one task of a stage keeps busy when it has them, from the configuration (not measurable on a
loaded 2-core machine, where every task gets less than a core): an odometry chunk's scan-to-map chain
and its keyframe worker process; the registrations' two small_gicp threads (``num_threads``); one
core for the rest (the ALS features' task waits on its own worker process)."""


class _Series:
    """Cumulative CPU s and resident bytes of one sampled group, interpolated in time."""

    def __init__(self, samples: list[dict[str, Any]], name: str) -> None:
        rows = [(s["t"], s["own"][name][0], s["own"][name][1]) for s in samples if name in s["own"]]
        self.t = [r[0] for r in rows]
        self.cpu = [r[1] for r in rows]
        self.rss = [r[2] for r in rows]

    def cpu_at(self, t: float) -> float:
        import bisect

        if not self.t:
            return 0.0
        i = bisect.bisect_left(self.t, t)
        if i <= 0:
            return self.cpu[0]
        if i >= len(self.t):
            return self.cpu[-1]
        t0, t1 = self.t[i - 1], self.t[i]
        return self.cpu[i - 1] + (self.cpu[i] - self.cpu[i - 1]) * (t - t0) / max(t1 - t0, 1e-9)

    def rss_max(self, t0: float, t1: float) -> int:
        inside = [r for t, r in zip(self.t, self.rss, strict=True) if t0 - 0.5 <= t <= t1 + 0.5]
        return max(inside, default=0)


def _busy_at(samples: list[dict[str, Any]], t: float) -> float:
    import bisect

    ts = [s["t"] for s in samples]
    i = min(max(bisect.bisect_left(ts, t), 1), len(ts) - 1)
    a, b = samples[i - 1], samples[i]
    return a["busy"] + (b["busy"] - a["busy"]) * (t - a["t"]) / max(b["t"] - a["t"], 1e-9)


def _union_s(intervals: list[tuple[float, float]]) -> float:
    total, end = 0.0, -1e300
    for a, b in sorted(intervals):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def analyse(raw: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """One build's figures: CPU by part, utilisation, load, the sequence runs, every stage task with
    the worker that ran it, its CPU and its worker's peak memory."""
    samples = raw["samples"]
    series = {name: _Series(samples, name) for name in {n for s in samples for n in s["own"]}}
    t0, t1 = b["t0"], b["t1"]
    wnames = [f"worker {w}" for w in raw["workers"]]
    cpu_workers = sum(series[w].cpu_at(t1) - series[w].cpu_at(t0) for w in wnames if w in series)
    cpu_stack = series["stack"].cpu_at(t1) - series["stack"].cpu_at(t0)
    parts = {p: series[p].cpu_at(t1) - series[p].cpu_at(t0) for p in ("Prefect server", "Dask scheduler")
             if p in series}  # runs before these were sampled apart have them in the stack's
    cpu_stack += sum(parts.values())
    busy = _busy_at(samples, t1) - _busy_at(samples, t0)
    ours = cpu_workers + cpu_stack + b["build_cpu_s"] + b["bench_cpu_s"]
    loads = [s["load1"] for s in samples if t0 <= s["t"] <= t1]
    seqs = sorted((f for f in b["runs"]["flows"] if f["flow"] == "build-sequence"), key=lambda f: f["start"])
    seq_of = {f["id"]: f["name"].split("/")[-1] for f in seqs}
    stream = b["stream"]
    rows = []
    for tr in b["runs"]["tasks"]:
        if tr["flow_run"] not in seq_of or tr["end"] is None:
            continue
        best, overlap = None, 0.0
        for e in stream:
            ov = min(e["stop"], tr["end"]) - max(e["start"], tr["start"])
            if ov > overlap:
                best, overlap = e, ov
        row = {"sequence": seq_of[tr["flow_run"]], "stage": tr["stage"], "name": tr["name"], "start": tr["start"],
               "end": tr["end"], "state": tr["state"], "worker": None, "cpu_s": None, "rss": None,
               "run_start": tr["start"], "run_end": tr["end"]}
        if best is not None:
            w = f"worker {best['worker']}"
            row.update(worker=best["worker"], run_start=min(best["start"], tr["start"]),
                       run_end=max(best["stop"], tr["end"]))
            if w in series:
                row["cpu_s"] = series[w].cpu_at(row["run_end"]) - series[w].cpu_at(row["run_start"])
                row["rss"] = series[w].rss_max(row["run_start"], row["run_end"])
        rows.append(row)
    per_seq = {}
    for f in seqs:
        name = seq_of[f["id"]]
        mine = [r for r in rows if r["sequence"] == name]
        busy_s = _union_s([(r["run_start"], r["run_end"]) for r in mine])
        first = min((r["run_start"] for r in mine), default=f["start"])
        last = max((r["run_end"] for r in mine), default=f["end"])
        per_seq[name] = {"start": f["start"], "end": f["end"], "wall_s": f["end"] - f["start"],
                         "tasks_busy_s": busy_s, "idle_inside_s": (last - first) - busy_s,
                         "edges_s": (first - f["start"]) + (f["end"] - last)}
    return {"mode": b["mode"], "parallel": b["parallel"], "wall_s": b["wall_s"], "t0": t0,
            "cpu": {"dask workers": cpu_workers, "build process tree": b["build_cpu_s"],
                    "Prefect server, worker, Dask scheduler": cpu_stack, "this script (sampling, API reads)":
                    b["bench_cpu_s"]},
            "stack_parts": parts,
            "cpu_ours_s": ours, "cpu_others_s": max(0.0, busy - ours), "cores": raw["cores"],
            "load": (min(loads, default=0.0), sum(loads) / max(len(loads), 1), max(loads, default=0.0)),
            "sequences": per_seq, "tasks": rows,
            "seq_span_s": (max(f["end"] for f in seqs) - min(f["start"] for f in seqs)) if seqs else 0.0}


def stage_costs(a: dict[str, Any], km: dict[str, float]) -> dict[str, Any]:
    """The stage costs of one build per km of drive, and its orchestration overheads: the timings file."""
    from agloc.build.schedule import CHAIN

    total_km = sum(km[s] for s in a["sequences"])
    stages: dict[str, dict[str, float]] = {}
    for stage in [s for step in CHAIN for s in step]:
        mine = [r for r in a["tasks"] if r["stage"] == stage and r["state"] in ("Completed", "Cached")]
        if not mine:
            continue
        cpu = sum(r["cpu_s"] or 0.0 for r in mine)
        wall = sum(r["run_end"] - r["run_start"] for r in mine)
        stages[stage] = {"cpu_s_per_km": cpu / total_km, "wall_s_per_km": wall / total_km,
                         "tasks_per_km": len(mine) / total_km, "threads": THREADS.get(stage, 1.0),
                         "measured_cpu_per_wall": cpu / wall if wall > 0 else 0.0,
                         "memory_gib": max((r["rss"] or 0) for r in mine) / 1024**3,
                         "split_overhead": 0.1 if stage == "odometry_chunk" else 0.0, "tasks": len(mine),
                         "cpu_s": cpu, "wall_s": wall}
    seqs = a["sequences"].values()
    steps = sum(1 for step in CHAIN if any(s in stages for s in step if s != "als_features"))
    overheads = {"task_latency_s": sum(s["idle_inside_s"] for s in seqs) / len(seqs) / max(steps, 1),
                 "sequence_overhead_s": sum(s["edges_s"] for s in seqs) / len(seqs),
                 "release_overhead_s": a["wall_s"] - a["seq_span_s"] if a["parallel"] == 1 else None,
                 "orchestration_cpu_s_per_task": (a["cpu"]["build process tree"]
                                                  + a["cpu"]["Prefect server, worker, Dask scheduler"])
                 / max(len(a["tasks"]), 1),
                 # each one process: the floor of a release of many tasks (agloc.build.schedule.Profile)
                 "flow_cpu_s_per_task": a["cpu"]["build process tree"] / max(len(a["tasks"]), 1),
                 "server_cpu_s_per_task": a["stack_parts"].get("Prefect server",
                                                               a["cpu"]["Prefect server, worker, Dask scheduler"])
                 / max(len(a["tasks"]), 1)}
    return {"km": total_km, "sequences": {k: km[k] for k in a["sequences"]}, "stages": stages,
            "overheads": overheads, "measured": {"mode": a["mode"], "wall_s": a["wall_s"], "load": a["load"],
                                                "cpu_ours_s": a["cpu_ours_s"], "cpu_others_s": a["cpu_others_s"]}}


def plot_timeline(analyses: list[dict[str, Any]], path: Path) -> None:
    """One row per sequence, a bar per stage (its first task's start to its last one's end), per build."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from agloc.build.schedule import CHAIN

    order = [s for step in CHAIN for s in step]
    colours = {s: plt.get_cmap("tab20")(i % 20) for i, s in enumerate(order)}
    tmax = max(a["wall_s"] for a in analyses)
    fig, axes = plt.subplots(len(analyses), 1, figsize=(12, 2.0 + 1.1 * sum(len(a["sequences"]) for a in analyses)),
                             sharex=True, squeeze=False)
    for ax, a in zip(axes[:, 0], analyses, strict=True):
        names = list(a["sequences"])
        for y, name in enumerate(names):
            s = a["sequences"][name]
            ax.barh(y, s["end"] - s["start"], left=s["start"] - a["t0"], height=0.9, color="none",
                    edgecolor="black", linewidth=0.8)
            for stage in order:
                mine = [r for r in a["tasks"] if r["sequence"] == name and r["stage"] == stage]
                if not mine:
                    continue
                lo = min(r["start"] for r in mine) - a["t0"]
                hi = max(r["end"] for r in mine) - a["t0"]
                beside = stage == "als_features"  # beside the odometry: the lower half of the row
                ax.barh(y - 0.2 if beside else y + 0.15, hi - lo, left=lo, height=0.35 if beside else 0.5,
                        color=colours[stage], label=stage)
        ax.set_yticks(range(len(names)), names)
        ax.invert_yaxis()
        ax.set_xlim(0, tmax * 1.02)
        cpu = a["cpu_ours_s"]
        ax.set_title(f"--parallel-sequences {a['parallel']}: {a['wall_s']:.0f} s wall, {cpu:.0f} CPU s "
                     f"({100 * cpu / a['wall_s']:.0f} % of a core), load {a['load'][0]:.1f}-{a['load'][2]:.1f}",
                     fontsize=10)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    seen = dict(zip(labels, handles, strict=True))
    fig.legend(seen.values(), seen.keys(), loc="lower center", ncol=8, fontsize=8)
    axes[-1, 0].set_xlabel("s since the build started (agloc build, Prefect start-up included)")
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _predict_here(profile: Any, km: list[float], a: dict[str, Any], workers: int, orch_cpu_s: float,
                  alone: bool = False) -> Any:
    """The model on this machine during build ``a``: its cores less the other users' CPU (measured in
    that build; none when ``alone``) and the orchestration's (its CPU per task from the serial build,
    spread over the predicted wall time: a fixed point)."""
    from agloc.build.schedule import Cluster, predict_release

    others = 0.0 if alone else a["cpu_others_s"] / a["wall_s"]
    wall = a["wall_s"]
    pred = None
    for _ in range(20):
        cores = max(0.05, a["cores"] - others - orch_cpu_s / wall)
        pred = predict_release(profile, km, Cluster(1, cores, workers), max_parallel_sequences=a["parallel"])
        if abs(pred.wall_s - wall) < 0.05:
            break
        wall = pred.wall_s
    return pred, cores


def report(raw: dict[str, Any], args: argparse.Namespace) -> None:
    from agloc.build.schedule import (
        Cluster,
        critical_path_s,
        load_profile,
        predict_release,
    )

    analyses = [analyse(raw, b) for b in raw["builds"]]
    km = raw["km"]
    for a in analyses:
        print(f"\n## {a['mode']} (--parallel-sequences {a['parallel']}), {raw['dask_workers']} Dask workers on "
              f"{a['cores']} cores")
        print(f"wall {a['wall_s']:.1f} s; CPU {a['cpu_ours_s']:.1f} s = "
              + ", ".join(f"{k} {v:.1f}" for k, v in a["cpu"].items()))
        if a["stack_parts"]:
            print("  of the stack's: " + ", ".join(f"{k} {v:.1f}" for k, v in a["stack_parts"].items()))
        print(f"CPU utilisation: {100 * a['cpu_ours_s'] / a['wall_s']:.0f} % of a core "
              f"({100 * a['cpu_ours_s'] / a['wall_s'] / a['cores']:.0f} % of the machine); other users "
              f"{a['cpu_others_s']:.0f} CPU s ({a['cpu_others_s'] / a['wall_s']:.2f} cores); load average (1 min) "
              f"{a['load'][0]:.1f} / {a['load'][1]:.1f} / {a['load'][2]:.1f} min / mean / max")
        print("| sequence run | start (s) | end (s) | wall (s) | task CPU (s) | tasks busy (s) | idle between tasks (s) |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for name, s in a["sequences"].items():
            cpu = sum(r["cpu_s"] or 0.0 for r in a["tasks"] if r["sequence"] == name)
            print(f"| {name} | {s['start'] - a['t0']:.1f} | {s['end'] - a['t0']:.1f} | {s['wall_s']:.1f} | {cpu:.1f} | "
                  f"{s['tasks_busy_s']:.1f} | {s['idle_inside_s']:.1f} |")
        print("\n| stage | " + " | ".join(f"{n} start-end (s)" for n in a["sequences"]) + " | tasks | CPU (s) |")
        print("|---|" + "---|" * len(a["sequences"]) + "---:|---:|")
        from agloc.build.schedule import CHAIN

        for stage in [s for step in CHAIN for s in step]:
            cells, n, cpu = [], 0, 0.0
            for name in a["sequences"]:
                mine = [r for r in a["tasks"] if r["sequence"] == name and r["stage"] == stage]
                n += len(mine)
                cpu += sum(r["cpu_s"] or 0.0 for r in mine)
                cells.append(f"{min(r['start'] for r in mine) - a['t0']:.0f}-{max(r['end'] for r in mine) - a['t0']:.0f}"
                             if mine else "-")
            if n:
                print(f"| {stage} | " + " | ".join(cells) + f" | {n} | {cpu:.1f} |")
    plot_timeline(analyses, args.out / "timeline.png")
    print(f"\ntimeline: {args.out / 'timeline.png'}")

    serial = next(a for a in analyses if a["parallel"] == 1)
    timings = stage_costs(serial, km)
    (args.out / "timings.json").write_text(json.dumps(timings, indent=2))
    print(f"stage costs per km (the serial build, {timings['km']:.3f} km): {args.out / 'timings.json'}")
    print("| stage | tasks per km | CPU s per km | task wall s per km | CPU / wall | worker peak (GiB) |")
    print("|---|---:|---:|---:|---:|---:|")
    for stage, c in timings["stages"].items():
        print(f"| {stage} | {c['tasks_per_km']:.1f} | {c['cpu_s_per_km']:.1f} | {c['wall_s_per_km']:.1f} | "
              f"{c['measured_cpu_per_wall']:.2f} | {c['memory_gib']:.2f} |")
    o = timings["overheads"]
    print(f"overheads: {o['task_latency_s']:.2f} s a step, {o['sequence_overhead_s']:.1f} s a sequence, "
          f"{o['release_overhead_s']:.1f} s the release; orchestration {o['orchestration_cpu_s_per_task']:.2f} "
          "CPU s a task")

    profile = load_profile(args.out / "timings.json")
    lengths = [km[s] for s in serial["sequences"]]
    n_tasks = len(serial["tasks"])
    orch = o["orchestration_cpu_s_per_task"] * n_tasks
    print("\n| build | measured wall (s) | predicted wall (s) | error | cores left to the build (model input) | "
          "predicted without the other users (s) |")
    print("|---|---:|---:|---:|---:|---:|")
    for a in analyses:
        pred, cores = _predict_here(profile, lengths, a, raw["dask_workers"], orch)
        free, _ = _predict_here(profile, lengths, a, raw["dask_workers"], orch, alone=True)
        err = (pred.wall_s - a["wall_s"]) / a["wall_s"]
        print(f"| --parallel-sequences {a['parallel']} | {a['wall_s']:.1f} | {pred.wall_s:.1f} | {100 * err:+.0f} % | "
              f"{cores:.2f} | {free.wall_s:.1f} |")

    # the plan: --plan-km in --plan-sequences sequences on --plan-machines machines of --plan-cores cores
    per_seq = args.plan_km / args.plan_sequences
    plan_km = [per_seq] * args.plan_sequences
    print(f"\nplan: {args.plan_km:g} km in {args.plan_sequences} sequences of {per_seq:.2f} km, "
          f"{args.plan_machines} machines of {args.plan_cores} cores")
    single = dataclasses.replace(profile, stages={k: dataclasses.replace(v, threads=1.0)
                                                  for k, v in profile.stages.items()})
    print("| workers per machine | threads | wall (s) | the schedule (s) | orchestration floor (s) | utilisation | "
          "peak task memory per machine (GiB) |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    for w in (args.plan_cores // 2, args.plan_cores):
        for label, prof in (("configured", profile), ("1 a task", single)):
            p = predict_release(prof, plan_km, Cluster(args.plan_machines, args.plan_cores, w))
            print(f"| {w} | {label} | {p.wall_s:.0f} | {p.schedule_s:.0f} | {p.orchestration_s:.0f} | "
                  f"{100 * p.utilisation:.0f} % | {p.peak_memory_gib:.1f} |")
    print(f"{p.tasks} tasks; the flow's process {profile.flow_cpu_s_per_task:.2f} and the Prefect server "
          f"{profile.server_cpu_s_per_task:.2f} CPU s a task (measured), each one process")
    print(f"one sequence's critical path: {critical_path_s(profile, per_seq):.0f} s; all CPU on all cores: "
          f"{sum(c.cpu_s_per_km for c in profile.stages.values()) * args.plan_km / (args.plan_machines * args.plan_cores):.0f} s")


def _stopped(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--city", type=Path, default=None, help="a three-drive city folder (default: simulated into OUT/city)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/agloc-bench-sequences"))
    ap.add_argument("--dask-workers", type=int, default=3, help="agloc serve --dask N; the parallel build's --parallel-sequences")
    ap.add_argument("--port", type=int, default=4290, help="the Prefect server's port (not another user's 4200)")
    ap.add_argument("--dask-port", type=int, default=8796)
    ap.add_argument("--modes", default="serial,parallel",
                    help="the builds to run: serial (--parallel-sequences 1), parallel (--dask-workers at once)")
    ap.add_argument("--sample-s", type=float, default=0.5)
    ap.add_argument("--report-only", action="store_true", help="report OUT/raw.json of an earlier run")
    ap.add_argument("--plan-km", type=float, default=60.0)
    ap.add_argument("--plan-sequences", type=int, default=40)
    ap.add_argument("--plan-machines", type=int, default=4)
    ap.add_argument("--plan-cores", type=int, default=16)
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, _stopped)  # the stack started here stops with this script
    args.city = args.city or args.out / "city"
    args.modes = set(args.modes.split(","))
    if "serial" not in args.modes:
        raise SystemExit("--modes needs serial: the stage costs and the model's inputs come from it")
    raw = json.loads((args.out / "raw.json").read_text()) if args.report_only else measure(args)
    report(raw, args)


if __name__ == "__main__":
    main()
