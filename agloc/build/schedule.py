"""How long a release takes on a cluster, before it runs: a scheduling model of the build.

An operator sizing tonight's cluster asks: N sequences of L km, W machines of C cores, how long?
This module answers from measured stage costs (``benchmarks/bench_sequences.py`` writes them:
CPU seconds per km, tasks per km, the cores a task keeps busy, the memory of the worker running it)
by simulating the build's own schedule rather than dividing CPU by cores, because a sequence is a
chain (ingest, odometry, submaps, registration, graph, package run one after the other, mapped
stages only spreading within a step) and the release's wall time is set by how those chains pack:

- **the graph of a sequence** (:func:`sequence_tasks`) is the one ``agloc.build.pipeline.
  run_sequence_stages`` runs: ingest -> select tiles -> the tiles (mapped) -> the ALS features
  beside (plan chunks -> the odometry chunks (mapped) -> the join) -> submaps -> the registrations
  (mapped) -> loop candidates -> the loop pairs (mapped) -> loop consistency -> graph -> package ->
  its copy into the release -> evaluate (``tests/test_schedule.py`` fails when a declared stage is missing). A mapped stage of L km has ``round(tasks_per_km * L)`` tasks (at least one) sharing its
  CPU; a single stage is one task of ``cpu_s_per_km * L``.
- **the workers**: each machine has ``workers`` slots (Dask worker processes of one thread, one
  task each) and ``cores`` cores; a ready task goes to the machine with a free slot (and the memory
  for it) whose cores are least in demand, in the order tasks became ready (Dask's FIFO, roughly).
- **the cores**: the tasks running on a machine share its cores (processor sharing): a task asking
  for ``threads`` cores gets ``threads * min(1, cores / demand)``, so oversubscribing the cores (more
  workers than cores, as on a 2-core machine with 3 workers) slows every task instead of idling one.
- **the orchestration**: each step of a chain waits ``task_latency_s`` (Prefect's state changes, the
  flow noticing a result) before its task starts, each sequence ``sequence_overhead_s`` (its subflow
  run's start and end), the release ``release_overhead_s`` once (start-up, preflight, the release
  files and verification), outside the cluster's cores.
- **the sequences**: at most ``max_parallel_sequences`` at once (``agloc build --parallel-sequences``),
  the next starting when one ends, in the release's order.

What it leaves out, which an operator's plan must state: the shared work root's bandwidth (every
task reads and writes it; it is assumed never to be the bottleneck), the Prefect server's own
capacity (one API for every task's state changes), and stages whose cost grows faster than the
drive (the graph, loops in a city that is driven many times over).
"""

from __future__ import annotations

import heapq
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from agloc.errors import AglocError

CHAIN: tuple[tuple[str, ...], ...] = (
    ("ingest",), ("select_tiles",), ("fetch_tile",), ("als_features", "plan_chunks"), ("odometry_chunk",),
    ("odometry",), ("submaps",), ("plan_windows",), ("register_submaps",), ("loop_candidates",), ("register_loops",),
    ("loop_consistency",), ("graph",), ("package",), ("copy_package",), ("evaluate",))
"""A sequence's steps in order (``run_sequence_stages``); the ALS features start with the odometry's
plan and run beside the chunks and the join (the submaps wait for both)."""

MAPPED = frozenset({"fetch_tile", "odometry_chunk", "register_submaps", "register_loops"})


@dataclass(frozen=True)
class StageCost:
    """The measured cost of one stage, per km of drive.

    cpu_s_per_km: CPU seconds of all its tasks per km of the sequence.
    tasks_per_km: a mapped stage's tasks per km (submaps, odometry chunks, tiles, loop pairs); a single
        stage has one task per sequence whatever this says.
    threads: cores one task keeps busy when it has them (its CPU over its wall time on a machine that
        had them; an odometry chunk uses its keyframe worker process beside itself).
    memory_gib: resident memory of the worker process while it runs one task.
    split_overhead: CPU added per task beyond the first, as a fraction of a task's share (the odometry
        chunks' overlaps are registered twice: ``chunk_overlap_m / chunk_length_m``).
    """

    cpu_s_per_km: float
    tasks_per_km: float = 0.0
    threads: float = 1.0
    memory_gib: float = 0.0
    split_overhead: float = 0.0


@dataclass(frozen=True)
class Profile:
    """Measured stage costs (by stage name of :data:`CHAIN`) and orchestration overheads.

    flow_cpu_s_per_task, server_cpu_s_per_task: CPU s the flow's process (``agloc build``: every
    sequence's subflow engine, in threads of one Python process) and the Prefect server spend per
    task. Each is one process, so a release of T tasks takes at least T times the larger of the two
    (:attr:`Prediction.orchestration_s`), however many workers run the tasks.
    """

    stages: Mapping[str, StageCost]
    task_latency_s: float = 0.0
    sequence_overhead_s: float = 0.0
    release_overhead_s: float = 0.0
    flow_cpu_s_per_task: float = 0.0
    server_cpu_s_per_task: float = 0.0


@dataclass(frozen=True)
class Cluster:
    """``machines`` machines of ``cores`` cores (those free for the build) and ``workers`` worker
    processes each; ``memory_gib`` per machine for the tasks (None: not a constraint)."""

    machines: int
    cores: float
    workers: int
    memory_gib: float | None = None

    def __post_init__(self) -> None:
        if self.machines < 1 or self.workers < 1 or self.cores <= 0:
            raise AglocError(f"a cluster needs at least one machine, one worker and some cores, not {self}")


@dataclass(frozen=True)
class Task:
    """One task of the simulated release: its sequence, stage, CPU s, cores, memory and what it waits for."""

    id: int
    sequence: int
    stage: str
    cpu_s: float
    threads: float
    memory_gib: float
    after: tuple[int, ...]


@dataclass(frozen=True)
class Prediction:
    """What :func:`predict_release` simulated.

    wall_s: the release's wall time, overheads included: the schedule's, or the orchestration's floor
        where that is longer. schedule_s: the schedule's alone. orchestration_s: the floor the flow's
        process and the Prefect server set (each one core; :class:`Profile`), release overhead included.
    sequences: (start, end) s of each sequence.
    cpu_s: CPU of every task. utilisation: cpu_s over wall_s times the cluster's cores.
    peak_memory_gib: the most memory the tasks of one machine held at once.
    """

    wall_s: float
    sequences: list[tuple[float, float]]
    cpu_s: float
    utilisation: float
    peak_memory_gib: float
    tasks: int
    schedule_s: float = 0.0
    orchestration_s: float = 0.0
    stage_spans: list[dict[str, tuple[float, float]]] = field(default_factory=list)


def sequence_tasks(profile: Profile, km: float, sequence: int, first_id: int = 0) -> list[Task]:
    """The tasks of one sequence of ``km`` km, ids from ``first_id``, each after its step's predecessors."""
    if km <= 0:
        raise AglocError(f"a sequence of {km} km: give its drive's length (more than 0 km)")
    tasks: list[Task] = []
    prev: tuple[int, ...] = ()
    als: tuple[int, ...] = ()  # the ALS features, beside the odometry: the first step after its join waits for them
    joined = False
    for step in CHAIN:
        made: list[int] = []
        for stage in step:
            cost = profile.stages.get(stage)
            if cost is None:
                continue  # a stage the measurement did not see (loops off, no truth): it costs nothing
            n = max(1, round(cost.tasks_per_km * km)) if stage in MAPPED else 1
            cpu = cost.cpu_s_per_km * km / n * (1.0 + (cost.split_overhead if n > 1 else 0.0))
            after = prev + als if joined else prev
            ids = list(range(first_id + len(tasks), first_id + len(tasks) + n))
            tasks += [Task(i, sequence, stage, cpu, max(cost.threads, 1e-3), cost.memory_gib, after) for i in ids]
            if stage == "als_features":
                als = tuple(ids)
            else:
                made += ids
        if made:
            prev = tuple(made)
            if joined:
                als, joined = (), False
        if step == ("odometry",):
            joined = bool(als)
    return tasks


def _shares(demands: list[float], cores: float) -> list[float]:
    total = sum(demands)
    scale = 1.0 if total <= cores else cores / total
    return [d * scale for d in demands]


def predict_release(profile: Profile, km: list[float], cluster: Cluster,
                    max_parallel_sequences: int | None = None) -> Prediction:
    """Simulate a release of ``len(km)`` sequences (each its drive's km) on ``cluster``.

    ``max_parallel_sequences`` bounds the sequences at once (None: all, as ``agloc build`` does with
    a Dask scheduler address). Deterministic: ties go to the lower sequence, task and machine.
    """
    if not km:
        raise AglocError("a release of no sequences: give each sequence's length in km")
    limit = len(km) if max_parallel_sequences is None else max(1, min(max_parallel_sequences, len(km)))
    seqs: list[list[Task]] = []
    n = 0
    for k, length in enumerate(km):
        seqs.append(sequence_tasks(profile, length, k, n))
        n += len(seqs[-1])
    tasks = {t.id: t for s in seqs for t in s}
    waiting_on = {t.id: set(t.after) for t in tasks.values()}
    children: dict[int, list[int]] = {}
    for t in tasks.values():
        for a in t.after:
            children.setdefault(a, []).append(t.id)
    left = {k: len(s) for k, s in enumerate(seqs)}
    seq_span: dict[int, list[float]] = {}
    stage_spans: list[dict[str, tuple[float, float]]] = [{} for _ in seqs]

    now = 0.0
    timers: list[tuple[float, int, int]] = []  # (time, order, task id) a task becomes ready
    order = 0
    ready: list[tuple[float, int, int]] = []  # (ready time, order, task id): FIFO
    running: list[dict[int, float]] = [{} for _ in range(cluster.machines)]  # task id -> CPU s left
    memory = [0.0] * cluster.machines
    peak_memory = 0.0
    started_seqs = 0

    def start_sequence(t: float) -> None:
        nonlocal started_seqs, order
        k = started_seqs
        started_seqs += 1
        seq_span[k] = [t + profile.sequence_overhead_s, math.nan]
        for task in seqs[k]:
            if not task.after:
                order += 1
                heapq.heappush(timers, (t + profile.sequence_overhead_s + profile.task_latency_s, order, task.id))

    for _ in range(limit):
        start_sequence(0.0)

    def place() -> None:
        nonlocal peak_memory
        kept: list[tuple[float, int, int]] = []
        for item in sorted(ready):
            task = tasks[item[2]]
            free = [m for m in range(cluster.machines) if len(running[m]) < cluster.workers
                    and (cluster.memory_gib is None or memory[m] + task.memory_gib <= cluster.memory_gib
                         or not running[m])]
            if not free:
                kept.append(item)
                continue
            m = min(free, key=lambda i: (sum(tasks[j].threads for j in running[i]) / cluster.cores, i))
            running[m][task.id] = task.cpu_s
            memory[m] += task.memory_gib
            peak_memory = max(peak_memory, memory[m])
            span = stage_spans[task.sequence].get(task.stage)
            stage_spans[task.sequence][task.stage] = (now if span is None else min(span[0], now),
                                                      now if span is None else span[1])
        ready[:] = kept

    def finish(tid: int, m: int) -> None:
        nonlocal order
        task = tasks[tid]
        del running[m][tid]
        memory[m] -= task.memory_gib
        s0, _ = stage_spans[task.sequence][task.stage]
        stage_spans[task.sequence][task.stage] = (s0, now)
        for c in children.get(tid, []):
            waiting_on[c].discard(tid)
            if not waiting_on[c]:
                order += 1
                heapq.heappush(timers, (now + profile.task_latency_s, order, c))
        left[task.sequence] -= 1
        if left[task.sequence] == 0:
            seq_span[task.sequence][1] = now
            if started_seqs < len(seqs):
                start_sequence(now)

    while timers or ready or any(running):
        while timers and timers[0][0] <= now + 1e-9:
            ready.append(heapq.heappop(timers))
        place()
        # the next event: a timer, or the first running task to finish at the current shares
        rates: list[tuple[int, int, float]] = []
        for m in range(cluster.machines):
            ids = sorted(running[m])
            for tid, share in zip(ids, _shares([tasks[i].threads for i in ids], cluster.cores), strict=True):
                rates.append((m, tid, share))
        done_in = min((running[m][tid] / r for m, tid, r in rates), default=math.inf)
        next_timer = timers[0][0] - now if timers else math.inf
        step = min(done_in, next_timer)
        if step is math.inf:
            raise AglocError("the simulated schedule is stuck: a task fits no machine (its memory_gib is more "
                             "than a machine has?)")
        now += step
        for m, tid, r in rates:
            running[m][tid] -= r * step
        for m, tid, _ in rates:
            if running[m][tid] <= 1e-9:
                finish(tid, m)
    cpu = sum(t.cpu_s for t in tasks.values())
    schedule = now + profile.release_overhead_s
    orchestration = len(tasks) * max(profile.flow_cpu_s_per_task, profile.server_cpu_s_per_task) \
        + profile.release_overhead_s
    wall = max(schedule, orchestration)
    return Prediction(wall_s=wall, sequences=[(a, b) for a, b in (seq_span[k] for k in range(len(seqs)))], cpu_s=cpu,
                      utilisation=cpu / (wall * cluster.cores * cluster.machines), peak_memory_gib=peak_memory,
                      tasks=len(tasks), schedule_s=schedule, orchestration_s=orchestration, stage_spans=stage_spans)


def critical_path_s(profile: Profile, km: float) -> float:
    """One sequence's chain on unlimited cores and workers: each task at its own threads, overheads
    included (the least a release can take, however many machines it gets)."""
    tasks = sequence_tasks(profile, km, 0)
    end: dict[int, float] = {}
    for t in tasks:  # ids are in an order where every task comes after what it waits for
        start = max((end[a] for a in t.after), default=profile.sequence_overhead_s) + profile.task_latency_s
        end[t.id] = start + t.cpu_s / t.threads
    return max(end.values()) + profile.release_overhead_s


def load_profile(path: Path) -> Profile:
    """The profile a measurement wrote (``benchmarks/bench_sequences.py``'s ``timings.json``)."""
    try:
        doc = json.loads(Path(path).read_text())
        stages = {name: StageCost(**{k: float(v) for k, v in row.items() if k in StageCost.__dataclass_fields__})
                  for name, row in doc["stages"].items()}
        o = doc["overheads"]
        return Profile(stages, float(o["task_latency_s"]), float(o["sequence_overhead_s"]),
                       float(o["release_overhead_s"]), float(o.get("flow_cpu_s_per_task", 0.0)),
                       float(o.get("server_cpu_s_per_task", 0.0)))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise AglocError(f"{path}: not a stage timings file of benchmarks/bench_sequences.py ({exc}); "
                         "measure one with that script") from exc


def main(argv: list[str] | None = None) -> None:
    """``python -m agloc.build.schedule TIMINGS.json --km 60 --sequences 40 --machines 4 --cores 16``:
    the predicted wall time of such a release from a measured timings file."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m agloc.build.schedule", description=main.__doc__)
    ap.add_argument("timings", type=Path, help="stage costs per km (benchmarks/bench_sequences.py's timings.json)")
    ap.add_argument("--km", type=float, required=True, help="the release's drives in all, km")
    ap.add_argument("--sequences", type=int, required=True, help="sequences, of equal length")
    ap.add_argument("--machines", type=int, default=1)
    ap.add_argument("--cores", type=float, default=16, help="cores of a machine free for the build")
    ap.add_argument("--workers", type=int, default=None, help="Dask worker processes a machine (default: its cores)")
    ap.add_argument("--memory-gib", type=float, default=None, help="memory of a machine for the tasks")
    ap.add_argument("--parallel-sequences", type=int, default=None, help="sequences at once (default: all)")
    a = ap.parse_args(argv)
    if a.sequences < 1 or a.km <= 0:
        raise SystemExit("give --sequences >= 1 and --km > 0")
    profile = load_profile(a.timings)
    cluster = Cluster(a.machines, a.cores, a.workers or max(1, int(a.cores)), a.memory_gib)
    p = predict_release(profile, [a.km / a.sequences] * a.sequences, cluster, a.parallel_sequences)
    print(f"{a.sequences} sequences of {a.km / a.sequences:.2f} km on {a.machines} x {a.cores:g} cores "
          f"({cluster.workers} workers each): {p.wall_s:.0f} s ({p.wall_s / 3600:.2f} h) wall, {p.cpu_s:.0f} CPU s "
          f"in {p.tasks} tasks, {100 * p.utilisation:.0f} % of the cores (the schedule {p.schedule_s:.0f} s, the "
          f"orchestration's floor {p.orchestration_s:.0f} s); one sequence's critical path "
          f"{critical_path_s(profile, a.km / a.sequences):.0f} s; tasks' peak memory on a machine "
          f"{p.peak_memory_gib:.1f} GiB")


if __name__ == "__main__":
    main()
