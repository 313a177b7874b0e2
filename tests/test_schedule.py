"""The scheduling model of a release (agloc.build.schedule) on toy inputs whose answers are known by hand."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agloc.build.schedule import (
    Cluster,
    Profile,
    StageCost,
    critical_path_s,
    load_profile,
    predict_release,
    sequence_tasks,
)
from agloc.errors import AglocError

# a sequence of 1 km: ingest 2 s, the ALS features 30 s beside plan 1 s + one chunk 20 s + join 3 s,
# submaps 4 s, 10 registrations of 1 s each, graph 5 s, package 6 s (one core a task)
CHAIN = {"ingest": StageCost(2.0), "als_features": StageCost(30.0), "plan_chunks": StageCost(1.0),
         "odometry_chunk": StageCost(20.0, tasks_per_km=1.0), "odometry": StageCost(3.0), "submaps": StageCost(4.0),
         "register_submaps": StageCost(10.0, tasks_per_km=10.0), "graph": StageCost(5.0), "package": StageCost(6.0)}
# by hand: 2 + max(30, 1 + 20 + 3) + 4 + 10 x 1 s (on one worker) + 5 + 6
ONE_WORKER = 2 + 30 + 4 + 10 + 5 + 6


def test_three_equal_sequences_on_three_workers_take_one_sequence() -> None:
    # a sequence that is one chain (one task a step): 2 + 1 + 20 + 3 + 4 + 10 + 5 + 6 s
    chain = Profile({k: StageCost(v.cpu_s_per_km, tasks_per_km=1.0 if v.tasks_per_km else 0.0)
                     for k, v in CHAIN.items() if k != "als_features"})
    three = predict_release(chain, [1.0, 1.0, 1.0], Cluster(machines=3, cores=1, workers=1))
    assert three.wall_s == pytest.approx(51.0) == critical_path_s(chain, 1.0)
    assert [(s, round(e, 9)) for s, e in three.sequences] == [(0.0, 51.0)] * 3
    # on one machine of 3 cores and 3 workers the same; on one worker, one after the other
    assert predict_release(chain, [1.0] * 3, Cluster(1, 3, 3)).wall_s == pytest.approx(51.0)
    assert predict_release(chain, [1.0] * 3, Cluster(1, 1, 1)).wall_s == pytest.approx(3 * 51.0)


def test_one_sequence_with_work_beside_and_mapped() -> None:
    # one worker: the ALS features, then the odometry's 24 s, then 10 registrations one by one
    one = predict_release(Profile(CHAIN), [1.0], Cluster(machines=1, cores=1, workers=1))
    assert one.wall_s == pytest.approx(ONE_WORKER + 24)
    # 3 machines: the ALS features (30 s) beside the odometry (24 s); 10 registrations on 3 = 4 rounds
    alone = predict_release(Profile(CHAIN), [1.0], Cluster(machines=3, cores=1, workers=1))
    assert alone.wall_s == pytest.approx(2 + 30 + 4 + 4 + 5 + 6)
    assert alone.stage_spans[0]["register_submaps"] == (pytest.approx(36.0), pytest.approx(40.0))


def test_serial_sequences_add_up_and_the_cpu_is_the_same() -> None:
    p = Profile(CHAIN, task_latency_s=0.5, sequence_overhead_s=2.0, release_overhead_s=10.0)
    cluster = Cluster(machines=3, cores=1, workers=1)
    serial = predict_release(p, [1.0, 1.0, 1.0], cluster, max_parallel_sequences=1)
    parallel = predict_release(p, [1.0, 1.0, 1.0], cluster)
    alone = predict_release(p, [1.0], cluster)
    assert serial.wall_s == pytest.approx(3 * (alone.wall_s - 10.0) + 10.0)
    assert serial.cpu_s == parallel.cpu_s == pytest.approx(3 * alone.cpu_s)
    assert parallel.wall_s < serial.wall_s
    starts = sorted(s for s, _ in serial.sequences)
    ends = sorted(e for _, e in serial.sequences)
    assert all(s >= e for s, e in zip(starts[1:], ends[:-1], strict=True))  # one after the other


def test_critical_path_is_the_floor_of_any_cluster() -> None:
    p = Profile(CHAIN, task_latency_s=0.25, sequence_overhead_s=1.0, release_overhead_s=3.0)
    floor = critical_path_s(p, 1.0)
    # by hand: the sequence's 1 s, ingest, the ALS features (30 s: longer than the odometry's 3 x 0.25 + 24),
    # submaps, the registrations side by side, graph and package, each after 0.25 s; the release's 3 s
    assert floor == pytest.approx(1 + 0.25 + 2 + 0.25 + 30 + 0.25 + 4 + 0.25 + 1 + 0.25 + 5 + 0.25 + 6 + 3)
    huge = predict_release(p, [1.0] * 4, Cluster(machines=8, cores=64, workers=64))
    assert huge.wall_s == pytest.approx(floor)


def test_cores_are_shared_when_workers_outnumber_them() -> None:
    # two sequences of one 10 s task each on one core with two workers: both run, at half speed
    p = Profile({"ingest": StageCost(10.0)})
    shared = predict_release(p, [1.0, 1.0], Cluster(machines=1, cores=1, workers=2))
    assert shared.sequences == [(0.0, pytest.approx(20.0)), (0.0, pytest.approx(20.0))]
    # a task of two threads on two cores takes half its CPU time; beside another it gets 4/3 cores
    wide = Profile({"ingest": StageCost(12.0, threads=2.0)})
    assert predict_release(wide, [1.0], Cluster(1, 2, 2)).wall_s == pytest.approx(6.0)
    mixed = predict_release(Profile({"ingest": StageCost(12.0, threads=2.0)}), [1.0, 1.0], Cluster(1, 3, 2))
    assert mixed.wall_s == pytest.approx(8.0)  # 3 cores, demand 4: each gets 1.5 cores
    assert mixed.utilisation == pytest.approx(24.0 / (8.0 * 3))


def test_the_flow_process_and_the_server_bound_a_release_of_many_tasks() -> None:
    # 4 sequences of 1 + 10 tasks; 0.5 CPU s of the server a task, one core: at least 44 x 0.5 s
    p = Profile({"ingest": StageCost(1.0), "register_submaps": StageCost(10.0, tasks_per_km=10.0)},
                flow_cpu_s_per_task=0.2, server_cpu_s_per_task=0.5, release_overhead_s=3.0)
    big = predict_release(p, [1.0] * 4, Cluster(machines=4, cores=16, workers=16))
    assert big.tasks == 44
    assert big.schedule_s == pytest.approx(1 + 1 + 3)
    assert big.orchestration_s == pytest.approx(44 * 0.5 + 3) == big.wall_s
    small = predict_release(p, [1.0] * 4, Cluster(machines=1, cores=1, workers=1))
    assert small.wall_s == small.schedule_s == pytest.approx(44 + 3)  # the cores bound it, not the server


def test_mapped_stages_split_by_length_with_their_overhead() -> None:
    p = Profile({"odometry_chunk": StageCost(100.0, tasks_per_km=4.0, split_overhead=0.1)})
    chunks = sequence_tasks(p, 1.5, 0)
    assert len(chunks) == 6
    assert sum(t.cpu_s for t in chunks) == pytest.approx(150.0 * 1.1)
    assert [t.cpu_s for t in sequence_tasks(p, 0.1, 0)] == [pytest.approx(10.0)]  # one chunk: no overlap


def test_memory_bounds_the_tasks_a_machine_runs() -> None:
    p = Profile({"ingest": StageCost(10.0, memory_gib=3.0)})
    roomy = predict_release(p, [1.0, 1.0], Cluster(1, 2, 2, memory_gib=8.0))
    tight = predict_release(p, [1.0, 1.0], Cluster(1, 2, 2, memory_gib=4.0))
    assert (roomy.wall_s, roomy.peak_memory_gib) == (pytest.approx(10.0), 6.0)
    assert (tight.wall_s, tight.peak_memory_gib) == (pytest.approx(20.0), 3.0)


def test_the_chain_holds_every_declared_stage() -> None:
    from agloc.build.schedule import CHAIN
    from agloc.build.stages import STAGES

    chain = [s for step in CHAIN for s in step]
    assert len(chain) == len(set(chain))
    missing = set(STAGES) - set(chain)
    assert not missing, f"place {missing} in agloc.build.schedule.CHAIN"  # a stage added to the build
    order = {s: k for k, step in enumerate(CHAIN) for s in step}
    for stage in STAGES.values():  # and after what it is declared to need
        assert all(order[a] < order[stage.name] for a in stage.after), stage.name


def test_bad_inputs_are_refused(tmp_path: Path) -> None:
    with pytest.raises(AglocError, match="at least one machine"):
        Cluster(0, 4, 4)
    with pytest.raises(AglocError, match="no sequences"):
        predict_release(Profile(CHAIN), [], Cluster(1, 1, 1))
    with pytest.raises(AglocError, match="more than 0 km"):
        sequence_tasks(Profile(CHAIN), 0.0, 0)
    bad = tmp_path / "timings.json"
    bad.write_text("{}")
    with pytest.raises(AglocError, match="bench_sequences.py"):
        load_profile(bad)
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"stages": {"ingest": {"cpu_s_per_km": 2.0, "tasks_per_km": 0, "wall_s_per_km": 9}},
                                "overheads": {"task_latency_s": 0.5, "sequence_overhead_s": 1,
                                              "release_overhead_s": 7, "server_cpu_s_per_task": 0.25}}))
    prof = load_profile(good)
    assert prof.stages["ingest"] == StageCost(2.0)
    assert (prof.server_cpu_s_per_task, prof.flow_cpu_s_per_task) == (0.25, 0.0)
    assert predict_release(prof, [1.0], Cluster(1, 1, 1)).wall_s == pytest.approx(1 + 0.5 + 2 + 7)
