"""The Prefect flows end to end on a tiny synthetic city: state, task runs, artifacts, resume, Dask, secrets.

One Prefect test server for the whole module (it takes ~12 s to start); one tiny city simulated once.
Each build here is a real build: ingestion, tiles, odometry, registration, graph, packaging.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

pytestmark = [pytest.mark.prefect, pytest.mark.slow]

SECRET_KEY = "wJalrXUtnFEMIplantedK7MDENGbPxRfiCYEXAMPLE"
SECRET_TOKEN = "planted-token-4b8c1e2f9a7d"


@pytest.fixture(scope="module")
def tiny_city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from agloc.synthetic import simulate

    out = tmp_path_factory.mktemp("tiny-city")
    simulate(out, length_m=80.0, seed=1, margin_m=50.0, als_spacing_m=0.35, camera_rate_hz=2.0)
    # Short submaps so the 80 m drive has several registrations to run in parallel and to resume, each
    # its own ALS window (a registration task is one window's submaps; the smallest window bound)
    city_file = out / "city.yaml"
    doc = yaml.safe_load(city_file.read_text())
    doc.setdefault("processing", {}).setdefault("submaps", {}).update({"length_m": 25.0, "overlap_m": 5.0})
    doc["processing"].setdefault("registration", {})["target_max_points"] = 1000
    city_file.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


@pytest.fixture(scope="module")
def s3_server() -> Iterator[str]:
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


def _client() -> Any:
    from prefect.client.orchestration import get_client

    return get_client(sync_client=True)


def _flow_runs(name: str) -> list[Any]:
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName
    from prefect.client.schemas.sorting import FlowRunSort

    with _client() as c:
        return c.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=[name])),
                                sort=FlowRunSort.EXPECTED_START_TIME_DESC)


def _task_runs(flow_run_id: Any) -> list[Any]:
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    with _client() as c:
        return c.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])))


def test_build_release_through_prefect(prefect_harness: str, tiny_city: Path, s3_server: str, tmp_path: Path,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey, LogFilter

    from agloc.release.storage import verify as verify_s3
    from agloc.release.tree import verify_release
    from flows.build import build_release

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "AKIAPLANTEDEXAMPLE00")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", SECRET_KEY)
    monkeypatch.setenv("AGLOC_TEST_API_TOKEN", SECRET_TOKEN)
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    import boto3

    boto3.client("s3", endpoint_url=s3_server).create_bucket(Bucket="agloc-test")

    out = tmp_path / "releases"
    result = build_release(city_files=[str(tiny_city / "city.yaml")], version="0.1.0", out_root=str(out),
                           work_root=str(tmp_path / "work"), truth_dirs={"synthetic": str(tiny_city / "truth")},
                           publish_to="s3://agloc-test/releases", endpoint_url=s3_server, workers=2)
    release = Path(result.release)
    assert verify_release(release).ok
    # the patches carry the source tiles' intensity and returns, and a CRS pyproj understands
    import laspy

    patch = laspy.read(next((release / "synthetic" / "seq01" / "als_patches").glob("*.la[sz]")))
    assert patch.header.parse_crs() is not None
    assert int(patch.intensity.max()) > 0 and int(patch.return_number.min()) >= 1
    assert int(patch.number_of_returns.max()) >= 1
    seq = result.sequences[0]
    assert seq.accepted_submaps >= 1
    assert seq.accuracy is not None and seq.accuracy["position_error_m"]["mean"] < 0.5
    assert set(seq.timings) >= {"ingest", "tiles", "odometry", "registration", "graph", "package"}
    assert verify_s3("s3://agloc-test/releases", endpoint_url=s3_server).ok

    runs = _flow_runs("build-release")
    assert runs and runs[0].state.is_completed()
    seq_run = _flow_runs("build-sequence")[0]
    assert seq_run.state.is_completed()
    names = {tr.name for tr in _task_runs(seq_run.id)}
    assert any(n.startswith("register seq01 submap") for n in names)
    assert any(n.startswith("odometry") for n in names)

    keys = ["synthetic-seq01-registration", "synthetic-seq01-report", "synthetic-seq01-tiles",
            "synthetic-seq01-odometry-0-progress"]  # one progress artifact per odometry chunk
    with _client() as c:
        arts = c.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=keys)))
        logs = c.read_logs(log_filter=LogFilter())
    found = {a.key: a for a in arts}
    assert set(keys) <= set(found)
    assert "Accuracy against the reference" in str(found["synthetic-seq01-report"].data)
    assert "rmse_m" in str(found["synthetic-seq01-registration"].data)

    # The factor ablation on the same build: the ALS factors are what makes the poses accurate.
    from agloc.build.context import SequenceContext
    from agloc.build.steps import stage_ablation

    rows = stage_ablation(SequenceContext(tiny_city / "city.yaml", "seq01", tmp_path / "work"), tiny_city / "truth")
    assert [r["name"] for r in rows] == ["GNSS+IMU", "+odometry", "+aerial", "+loops"]
    gnss_only, with_aerial = rows[0]["metrics"]["position_error_m"], rows[2]["metrics"]["position_error_m"]
    assert gnss_only["mean"] > 5 * with_aerial["mean"]

    # The planted secrets appear nowhere: release files, artifacts, logs.
    for p in release.rglob("*"):
        if p.is_file() and p.suffix in {".json", ".txt", ".md", ".yaml", ".sha256"}:
            text = p.read_text(errors="replace")
            assert SECRET_KEY not in text and SECRET_TOKEN not in text, p
    for a in arts:
        assert SECRET_KEY not in str(a.data) and SECRET_TOKEN not in str(a.data)
    for line in logs:
        assert SECRET_KEY not in line.message and SECRET_TOKEN not in line.message


def _cli_build(city: Path, out: Path, work: Path, api_url: str, *extra: str) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PREFECT_API_URL": api_url, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "agloc.cli", "build", str(city / "city.yaml"), "--out", str(out),
                             "--work", str(work), "--version", "0.2.0", "--workers", "2", *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)


def test_resume_after_sigkill_recomputes_only_submaps_in_flight(prefect_harness: str, tiny_city: Path, tmp_path: Path) -> None:
    work, out = tmp_path / "work", tmp_path / "releases"
    reg_dir = work / "synthetic" / "seq01" / "registration"
    proc = _cli_build(tiny_city, out, work, prefect_harness)
    index = work / "synthetic" / "seq01" / "submaps" / "index.json"
    finished: set[str] = set()
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and proc.poll() is None:
        if reg_dir.is_dir() and any(reg_dir.glob("*.json")):
            # A result file exists: kill as soon as Prefect has recorded one registration as finished.
            runs = _flow_runs("build-sequence")
            finished = {tr.name for tr in _task_runs(runs[0].id)
                        if tr.name.startswith("register seq01 submap") and tr.state and tr.state.is_completed()}
            if finished:
                break
        time.sleep(0.1)
    assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    n_submaps = len(yaml.safe_load(index.read_text()))
    assert 1 <= len(finished) < n_submaps, "the kill must land mid-registration"

    again = _cli_build(tiny_city, out, work, prefect_harness)
    output = again.communicate(timeout=900)[0].decode()
    assert again.returncode == 0, output
    seq_run = _flow_runs("build-sequence")[0]
    runs = _task_runs(seq_run.id)
    regs = [tr for tr in runs if tr.name.startswith("register seq01 submaps")]
    assert len(regs) == n_submaps, "one registration task per ALS window, here one submap each"
    recomputed = {tr.name for tr in regs if tr.state.name != "Cached"}
    # Only the windows not finished before the kill (in flight or not started) are computed again.
    assert not recomputed & finished
    assert len(recomputed) <= n_submaps - len(finished)
    for stage in ("ingest seq01", "odometry seq01", "submaps seq01"):
        assert [tr.state.name for tr in runs if tr.name == stage] == ["Cached"], stage
    # the stage table says so: a "reused" column, "yes" for the cached stages, cached/all for registration
    import re

    rows = {m.group(1): m.group(2) for m in re.finditer(r"^\W*(\w+)\W+[\d.]+\W+(\S*)\W*$", output, re.MULTILINE)}
    for stage in ("ingest", "odometry", "submaps"):
        assert rows.get(stage) == "yes", (stage, output[-3000:])
    assert rows.get("registration") == f"{n_submaps - len(recomputed)}/{n_submaps}", output[-3000:]


def test_flow_on_a_dask_local_cluster(prefect_harness: str, tiny_city: Path, tmp_path: Path) -> None:
    pytest.importorskip("prefect_dask")
    from distributed import LocalCluster

    from flows.build import build_city

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        result = build_city(str(tiny_city / "city.yaml"), out_root=str(tmp_path / "release"),
                            work_root=str(tmp_path / "work"), runner="dask", workers=2,
                            dask_address=cluster.scheduler_address)
        n_workers = len(cluster.workers)
        prefixes = set(cluster.scheduler.task_prefixes)
    assert n_workers == 2
    assert any("register" in p for p in prefixes), f"no registration ran on the cluster: {sorted(prefixes)}"
    assert result.sequences[0].submaps >= 2
    # a city build is a complete release: verifiable on its own
    from agloc.release.tree import verify_release

    release = Path(result.release)
    assert release == tmp_path / "release" / "agloc-0.1.0"
    assert (release / "synthetic" / "seq01" / "poses.txt").is_file()
    assert verify_release(release).ok


@pytest.mark.parametrize("city_fixture, parallel", [("tiny_city", 1), ("two_drive_city", 2)])
def test_cli_build_stops_within_seconds_of_sigterm(prefect_harness: str, city_fixture: str, parallel: int,
                                                   tmp_path: Path, request: pytest.FixtureRequest) -> None:
    """A worker cancelling a run, ``timeout`` or systemd send one SIGTERM: the build, its child
    processes included, is gone within seconds, keeps its finished stages and leaves no release folder;
    with two sequences building at once as with one."""
    import psutil

    city: Path = request.getfixturevalue(city_fixture)
    work, out = tmp_path / "work", tmp_path / "releases"
    proc = _cli_build(city, out, work, prefect_harness, "--parallel-sequences", str(parallel))
    odometry = work / "synthetic" / "seq01" / "odometry"
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and proc.poll() is None:
        if odometry.is_dir() and any(odometry.rglob("*.npz")):
            break
        time.sleep(0.1)
    assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
    family = psutil.Process(proc.pid).children(recursive=True)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    took = time.monotonic() - t0
    output = proc.stdout.read().decode() if proc.stdout else ""
    print(f"SIGTERM to exit: {took:.2f} s")
    # the build's own stop (130), not the watchdog's exit 8 s after the signal (143, "still running")
    assert proc.returncode == 130, output
    assert "finished stages are kept" in output and "Traceback" not in output, output
    assert "still running" not in output, output
    # the stopped stages are neither retried nor reported failed (#29: Prefect retried the stopped odometry
    # chunk; the terminated ALS worker read as "check memory")
    log = "".join(f.read_text(errors="replace") for f in (work / "logs").glob("build-*.log"))
    for needle in (" - Retry ", "StopRequestedError", "check memory", "Finished in state Failed"):
        assert needle not in log, (needle, log[-3000:])
    _gone, alive = psutil.wait_procs(family, timeout=5)
    assert not [p for p in alive if p.status() != psutil.STATUS_ZOMBIE]
    # no sequence's run is left Running on the server (those built from tasks are ended by the release run)
    seq_runs = _flow_runs("build-sequence")[:parallel]
    assert all(r.state is not None and r.state.is_final() for r in seq_runs), [(r.name, r.state) for r in seq_runs]
    assert not (out / "agloc-0.2.0").exists()
    assert (work / "synthetic" / "seq01" / "ingest" / "summary.json").is_file(), "finished stages are kept"


@pytest.fixture(scope="module")
def two_drive_city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A city of two sequences, each a 60 m drive (the second the same bag under its own name, so a
    release's two sequences must come out alike), set up to build deterministically: one thread for
    the odometry and the registration (small_gicp's reductions), short submaps."""
    from agloc.synthetic import simulate

    out = tmp_path_factory.mktemp("two-drives")
    simulate(out, length_m=60.0, seed=2, margin_m=40.0, als_spacing_m=0.5, camera_rate_hz=1.0,
             lidar_azimuth_step_deg=2.0)
    bags = out / "bags"
    os.link(bags / "seq01.bag", bags / "seq02.bag")
    os.link(bags / "seq01_span.txt", bags / "seq02_span.txt")
    city_file = out / "city.yaml"
    doc = yaml.safe_load(city_file.read_text())
    # the same split as seq01 (a train copy of a test drive would leak, and the release refuses it)
    second = {**doc["sequences"][0], "name": "seq02", "bag": "bags/seq02.bag", "span_file": "bags/seq02_span.txt"}
    doc["sequences"].append(second)
    processing = doc.setdefault("processing", {})
    processing.setdefault("submaps", {}).update({"length_m": 25.0, "overlap_m": 5.0})
    processing.setdefault("odometry", {})["num_threads"] = 1
    processing.setdefault("registration", {})["num_threads"] = 1
    city_file.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def _manifest(release: Path) -> dict[str, str]:
    """MANIFEST.sha256 as {path: sha256}."""
    rows = (line.split(maxsplit=1) for line in (release / "MANIFEST.sha256").read_text().splitlines() if line)
    return {path.strip().lstrip("*"): sha for sha, path in rows}


def test_sequences_build_in_parallel_into_the_serial_release(prefect_harness: str, two_drive_city: Path,
                                                             tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With ``max_parallel_sequences`` 2 the two sequences' subflows run at once (their runs overlap in
    the Prefect API's start and end times) and the release holds what the serial build's does: the
    same files, the same poses (within 1e-6 m / rad: small_gicp is not bit-deterministic between
    runs), every other file byte for byte but release.json's build time."""
    import numpy as np
    from prefect.client.schemas.filters import (
        ArtifactFilter,
        ArtifactFilterKey,
        LogFilter,
        LogFilterFlowRunId,
    )
    from prefect.client.schemas.sorting import LogSort
    from prefect.logging.handlers import APILogWorker

    from agloc.release.tree import verify_release
    from flows.build import build_release

    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    city = str(two_drive_city / "city.yaml")
    built = {}
    for limit in (1, 2):
        built[limit] = build_release(city_files=[city], version="0.3.0", out_root=str(tmp_path / f"out{limit}"),
                                     work_root=str(tmp_path / f"work{limit}"), workers=1,
                                     max_parallel_sequences=limit)
        runs = _flow_runs("build-sequence")[:2]
        assert sorted(r.name for r in runs) == ["synthetic/seq01", "synthetic/seq02"]
        assert all(r.state.is_completed() for r in runs)
        first, second = sorted(runs, key=lambda r: r.start_time)
        overlap = first.end_time > second.start_time
        assert overlap == (limit == 2), (limit, [(r.start_time, r.end_time) for r in runs])
    # each sequence's report and log lines belong to its own subflow run, not to the release run
    with _client() as c:
        for run in runs:
            key = f"synthetic-{run.name.split('/')[1]}-report"
            reports = c.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=[key])))
            assert run.id in {a.flow_run_id for a in reports}, key
            # the subflow's last lines: newest first, so that a long log does not push them past the
            # API's page; log lines reach the server in batches, so wait for them a little
            deadline = time.monotonic() + 30
            while True:
                APILogWorker.drain_all(timeout=5)
                lines = c.read_logs(log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=[run.id])),
                                    sort=LogSort.TIMESTAMP_DESC, limit=200)
                if any(f"built {run.name} in" in line.message for line in lines) or time.monotonic() > deadline:
                    break
                time.sleep(1)
            assert any(f"built {run.name} in" in line.message for line in lines), run.name
    serial, parallel = (Path(built[k].release) for k in (1, 2))
    assert verify_release(parallel).ok
    assert [s.sequence for s in built[2].sequences] == ["seq01", "seq02"]  # the city file's order
    a, b = _manifest(serial), _manifest(parallel)
    assert set(a) == set(b)
    for seq in ("seq01", "seq02"):
        pa = np.loadtxt(serial / "synthetic" / seq / "poses.txt", ndmin=2)
        pb = np.loadtxt(parallel / "synthetic" / seq / "poses.txt", ndmin=2)
        assert pa.shape == pb.shape and len(pa) > 0
        np.testing.assert_allclose(pb, pa, rtol=0, atol=1e-6)
    differ = sorted(p for p in a if a[p] != b[p])
    print("differing files:", differ)
    # the poses' own files may differ in their last digits; the point clouds, images, splits may not
    assert all(p.endswith((".txt", ".json", ".csv")) for p in differ), differ


def test_a_stage_submitted_beside_others_does_not_hold_a_worker_thread(prefect_harness: str) -> None:
    """The ALS features run beside the odometry chunks on a thread of their own: on one worker thread
    the chunk still runs while they do (it held the only thread before, and the chunk waited)."""
    from prefect import flow, task

    from flows.task_runners import StopAwareThreadPoolTaskRunner

    chunk_ran = threading.Event()

    @task
    def features() -> bool:
        return chunk_ran.wait(30)  # False: the chunk never started beside it

    @task
    def chunk(k: int) -> int:
        chunk_ran.set()
        return k

    @flow(task_runner=StopAwareThreadPoolTaskRunner(max_workers=1))
    def sequence() -> tuple[bool, int]:
        runner = _runner_of({"als_features": features})
        side = runner.submit("als_features")
        k = chunk.submit(7).result()
        ran_beside = side.result()
        runner.close()
        return ran_beside, k

    assert sequence() == (True, 7)


def _runner_of(tasks: dict[str, Any]) -> Any:
    """A :class:`flows.build.PrefectRunner` without a sequence context whose stage tasks are ``tasks``."""
    from flows.build import PrefectRunner

    runner = PrefectRunner(None)  # type: ignore[arg-type]
    runner.tasks = tasks
    return runner


def test_the_tiles_download_while_the_odometry_chunks_hold_every_thread(prefect_harness: str) -> None:
    """The tiles' selection, downloads and ALS features (``PrefectRunner.beside``) run while the odometry
    chunks hold the flow's every worker thread: they ran before the chunks, and the odometry waited for
    the downloads (2.3 s of a 1 km build with local tiles; a public server's take minutes)."""
    from prefect import flow, task

    from flows.task_runners import StopAwareThreadPoolTaskRunner

    chunk_running, features_done = threading.Event(), threading.Event()
    during_chunk: list[bool] = []

    @task
    def select() -> list[str]:
        return ["a", "b", "c"]

    @task
    def fetch(url: str) -> str:
        during_chunk.append(chunk_running.wait(30))
        return url.upper()

    @task
    def features(paths: list[str]) -> str:
        features_done.set()
        return "".join(paths)

    @task
    def chunk(k: int) -> bool:
        chunk_running.set()
        return features_done.wait(30)  # False: the branch's stages queued behind this chunk

    @flow(task_runner=StopAwareThreadPoolTaskRunner(max_workers=1))
    def sequence() -> tuple[str, bool]:
        runner = _runner_of({"select_tiles": select, "fetch_tile": fetch, "als_features": features})

        def branch() -> str:
            urls = runner.call("select_tiles")
            paths = runner.map("fetch_tile", {"url": urls}, {}, "tiles fetched")
            return str(runner.call("als_features", paths))

        handle = runner.beside(branch)
        waited = chunk.submit(1).result()
        value = handle.result()
        runner.close()
        return value, waited

    assert sequence() == ("ABC", True)
    assert during_chunk == [True, True, True]


def test_a_branch_s_error_is_raised_by_its_handle() -> None:
    """A tile that fails its checksum fails the sequence (once the odometry beside it is done)."""
    runner = _runner_of({})
    handle = runner.beside(lambda: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        handle.result()
