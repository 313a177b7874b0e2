"""The hostile-input findings of issue #17, each as a test that failed before its fix, bounded in time.

Servers run on 127.0.0.1 only: a trickling and an endless HTTP server, moto's real S3 server; the
presigned-URL case runs a flow against a real Prefect server (``prefect_test_harness``) and reads
back what the server stored. A case that used to hang (a FIFO) runs in a thread with a join timeout,
so a regression fails instead of blocking the suite.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import socket
import sqlite3
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _bags import BagBuilder
from _release_scene import tiny_city
from typer.testing import CliRunner

from agloc.als.download import FetchLimits, city_local_roots, fetch, fetch_with_stats
from agloc.als.tiles import load_tile_index
from agloc.cli import app
from agloc.config import city_from_dict
from agloc.errors import DownloadError, SecurityError, StorageError, TileError
from agloc.geo import EnuFrame
from agloc.io.las import check_las_header, read_las_enu, write_las
from agloc.io.rosbag import bag_summary, check_profile
from agloc.redact import redact_url, run_name
from agloc.release.storage import LocalBackend, S3Backend, publish, publish_to, s3_client
from agloc.release.storage import verify as verify_s3
from agloc.release.tree import verify_release
from agloc.sensors.profiles import get_profile

CRS = "EPSG:2326"
JOIN_S = 120.0  # the longest any case here may run before it counts as hung (a loaded 2-core machine took > 20 s)


# ----------------------------------------------------------------------------------------------
# HTTP servers that misbehave


class _Server:
    """``/trickle``: announces 100 kB, sends one byte every 0.1 s, gives up after 8 s (so the old,
    deadline-free client ended in bounded time too, with a different error); ``/endless``: bytes
    without a length until the client hangs up; anything else: ``files``, ignoring the query."""

    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: object) -> None:
                pass

            def do_GET(self) -> None:  # noqa: N802 - http.server API
                path = self.path.split("?", 1)[0]
                try:
                    if path == "/trickle":
                        self.send_response(200)
                        self.send_header("Content-Length", "100000")
                        self.end_headers()
                        for _ in range(80):
                            self.wfile.write(b"x")
                            self.wfile.flush()
                            time.sleep(0.1)
                        self.close_connection = True
                    elif path == "/endless":
                        self.send_response(200)
                        self.send_header("Connection", "close")
                        self.end_headers()
                        block = bytes(65536)
                        for _ in range(2000):  # 128 MiB at most, far above the test's limit
                            self.wfile.write(block)
                        self.close_connection = True
                    elif path in server.files:
                        body = server.files[path]
                        self.send_response(200)
                        self.send_header("Content-Length", str(len(body)))
                        self.end_headers()
                        self.wfile.write(body)
                    else:
                        self.send_response(404)
                        self.send_header("Content-Length", "0")
                        self.end_headers()
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up, as it should

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}"


@pytest.fixture
def server() -> Iterator[_Server]:
    s = _Server()
    s.thread.start()
    yield s
    s.httpd.shutdown()
    s.httpd.server_close()


def _parts(cache: Path) -> list[Path]:
    return sorted(cache.rglob("*.part"))


# ----------------------------------------------------------------------------------------------
# 2. downloads that never end


def test_trickling_server_is_dropped_by_the_rate_floor(server: _Server, tmp_path: Path) -> None:
    with pytest.raises(DownloadError, match=r"slower than the 2000 bytes/s allowed after 0.5 s; 100000 bytes were "
                                            r"due within 50.5 s"):
        fetch(server.base + "/trickle", tmp_path, sha256=None,
              limits=FetchLimits(("http",), max_bytes=10**6, retries=0, timeout_s=0.5, min_bytes_per_s=2000))
    assert _parts(tmp_path) == []  # a refused download leaves no partial file


def test_endless_body_is_refused_and_its_part_deleted(server: _Server, tmp_path: Path) -> None:
    with pytest.raises(SecurityError, match="more than the 300000 bytes allowed per tile"):
        fetch(server.base + "/endless", tmp_path, sha256=None,
              limits=FetchLimits(("http",), max_bytes=300_000, retries=0, timeout_s=5))
    assert _parts(tmp_path) == []


def test_rate_floor_is_a_city_setting() -> None:
    cfg = tiny_city()
    assert cfg.als.min_download_bytes_per_s > 0
    data = cfg.model_dump()
    data["als"]["min_download_bytes_per_s"] = 0
    with pytest.raises(Exception, match="min_download_bytes_per_s"):
        city_from_dict(data)


def _in_thread(fn: Any) -> BaseException | None:
    """Run ``fn`` in a daemon thread; its exception (None if it returned); fails if it hangs."""
    box: list[BaseException | None] = []

    def run() -> None:
        try:
            fn()
            box.append(None)
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            box.append(exc)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(JOIN_S)
    return box[0] if box else AssertionError(f"still blocked after {JOIN_S} s")


def _unblock(fifo: Path) -> None:
    """Open the FIFO for writing (non-blocking): a reader blocked in open() by an old build returns."""
    with contextlib.suppress(OSError):
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))


def test_fifo_tile_is_refused_not_waited_on(tmp_path: Path) -> None:
    fifo = tmp_path / "t.laz"
    os.mkfifo(fifo)
    try:
        exc = _in_thread(lambda: fetch(fifo.as_uri(), tmp_path / "cache", sha256=None,
                                       limits=FetchLimits(("file",), max_bytes=10**6, retries=0)))
    finally:
        _unblock(fifo)
    assert isinstance(exc, SecurityError) and "a FIFO (named pipe), not a regular file" in str(exc), exc
    assert _parts(tmp_path / "cache") == []


def test_device_and_fifo_tile_index_refused(tmp_path: Path) -> None:
    fifo = tmp_path / "index.geojson"
    os.mkfifo(fifo)
    try:
        exc = _in_thread(lambda: load_tile_index(str(fifo), default_crs=CRS, allowed_schemes=["file"]))
    finally:
        _unblock(fifo)
    assert isinstance(exc, SecurityError) and "the tile index is a FIFO" in str(exc), exc
    with pytest.raises(SecurityError, match="a character device"):
        fetch("file:///dev/zero", tmp_path / "cache", sha256=None, limits=FetchLimits(("file",), max_bytes=10**6))


# ----------------------------------------------------------------------------------------------
# 3. local reads that escape the index's folder


def _index(folder: Path, urls: list[str]) -> Path:
    feats = [{"type": "Feature", "properties": {"id": f"t{i}", "url": u},
              "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]]]}}
             for i, u in enumerate(urls)]
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / "index.geojson"
    p.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    return p


def test_file_url_outside_the_index_folder_refused(tmp_path: Path) -> None:
    idx = _index(tmp_path / "als", ["file:///etc/passwd"])
    with pytest.raises(SecurityError, match="resolves to '/etc/passwd', outside the folders local tiles may be read"):
        load_tile_index(str(idx), default_crs=CRS, allowed_schemes=["file"])


def test_relative_symlink_out_of_the_index_folder_refused(tmp_path: Path) -> None:
    secret = tmp_path / "private" / "key.txt"
    secret.parent.mkdir()
    secret.write_text("not a tile")
    idx = _index(tmp_path / "als", ["t.laz"])
    (tmp_path / "als" / "t.laz").symlink_to(secret)
    with pytest.raises(SecurityError, match="outside the folders local tiles may be read from"):
        load_tile_index(str(idx), default_crs=CRS, allowed_schemes=["file"])
    # the city may allow another folder, and then the same index loads
    tiles = load_tile_index(str(idx), default_crs=CRS, allowed_schemes=["file"],
                            local_roots=[tmp_path / "als", secret.parent]).tiles
    assert len(tiles) == 1


def test_fetch_rechecks_a_symlink_swapped_in_after_the_index_loaded(tmp_path: Path) -> None:
    als = tmp_path / "als"
    als.mkdir()
    tile = als / "t.laz"
    tile.write_bytes(b"LASF" + bytes(100))
    url = tile.as_uri()
    tile.unlink()
    tile.symlink_to("/etc/hostname" if Path("/etc/hostname").exists() else "/etc/passwd")
    with pytest.raises(SecurityError, match="outside the folders local tiles may be read from"):
        fetch(url, tmp_path / "cache", sha256=None, limits=FetchLimits(("file",), max_bytes=10**6, local_roots=(str(als),)))


def test_city_local_roots_are_the_index_folder_and_the_config_field(tmp_path: Path) -> None:
    data = tiny_city().model_dump()
    data["als"]["tile_index"] = str(tmp_path / "als" / "index.geojson")
    data["als"]["local_tile_roots"] = [str(tmp_path / "more")]
    cfg = city_from_dict(data)
    assert city_local_roots(cfg) == [str(tmp_path / "als"), str(tmp_path / "more")]


# ----------------------------------------------------------------------------------------------
# 1. secrets in run names and in what the Prefect server stores

SIGNATURE = "d3adb33fc0ffee5ignature0123456789abcdef0123456789abcdef01234567"
TOKEN = "IQoJb3JpZ2luX2VjEXAMPLEsessiontoken0000secret"


def _presigned(base: str, path: str) -> str:
    return (f"{base}{path}?X-Amz-Algorithm=AWS4-HMAC-SHA256&X-Amz-Credential=ASIAEXAMPLE%2F20240101&"
            f"X-Amz-Security-Token={TOKEN}&X-Amz-Signature={SIGNATURE}")


def test_run_name_redacts_query_and_userinfo() -> None:
    name = run_name("fetch tile {url}")(parameters={"url": _presigned("https://b.s3.amazonaws.com", "/t.laz")})
    assert SIGNATURE not in name and TOKEN not in name and "X-Amz-Signature=***" in name
    assert redact_url("https://u:pw@h/x.laz?X-Goog-Signature=abc#frag") == "https://***@h/x.laz?X-Goog-Signature=***#***"


def _db_rows(db: Path) -> list[str]:
    """Every row of every table of the server's SQLite database, as text."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        return [f"{t}: {row}" for t in tables for row in con.execute(f'SELECT * FROM "{t}"')]  # noqa: S608
    finally:
        con.close()


@pytest.mark.prefect
def test_presigned_url_never_reaches_the_prefect_server(server: _Server, tmp_path: Path, prefect_harness: str) -> None:
    import prefect.settings
    from prefect import flow
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    from tasks.tiles import fetch_tile

    blob = b"LASF" + bytes(2000)
    server.files["/t.laz"] = blob
    good, gone = _presigned(server.base, "/t.laz"), _presigned(server.base, "/missing.laz")
    opts: dict[str, Any] = {"cache_dir": str(tmp_path / "cache"),
                            "limits": FetchLimits(("http",), max_bytes=10**6, retries=0)}

    @flow(name="fault-presigned")
    def fetch_both() -> str:
        fetch_tile.with_options(retries=0)(url=gone, sha256=None, return_state=True, **opts)
        return fetch_tile(url=good, sha256=hashlib.sha256(blob).hexdigest(), **opts)

    # the suite's Prefect server (tests/conftest.py): its SQLite file is read back directly
    db = Path(prefect.settings.PREFECT_SERVER_DATABASE_CONNECTION_URL.value().split(":///", 1)[1])
    state = fetch_both(return_state=True)
    assert Path(state.result()).read_bytes() == blob

    def names() -> list[str]:
        with get_client(sync_client=True) as client:  # this flow's task runs (the server is the suite's)
            return [r.name for r in client.read_task_runs(flow_run_filter=FlowRunFilter(
                id=FlowRunFilterId(any_=[state.state_details.flow_run_id])))]

    # events reach the database through the server's event persister, in batches, and a task run's
    # name with them: until then a run read back may still carry its placeholder ("fetch-tile-26d")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        rows, task_names = _db_rows(db), names()
        if any(r.startswith("events:") and "fetch tile" in r for r in rows) and \
                any(r.startswith("log:") and "missing.laz" in r for r in rows) and \
                all(n.startswith("fetch tile ") for n in task_names) and len(task_names) == 2:
            break
        time.sleep(0.5)
    assert sorted(n.split("?")[0] for n in task_names) == [f"fetch tile {server.base}/missing.laz",
                                                          f"fetch tile {server.base}/t.laz"]
    assert all("X-Amz-Signature=***" in n for n in task_names)
    assert any(r.startswith("events:") and "fetch tile" in r for r in rows), "no event rows were stored"
    leaked = [r[:300] for r in rows if SIGNATURE in r or TOKEN in r]
    assert not leaked, leaked


# ----------------------------------------------------------------------------------------------
# 4. publishing: one winner, clear errors, buckets


class _PausedLocal(LocalBackend):
    """Stops in its first upload until ``go`` is set, so a second publish runs meanwhile."""

    def __init__(self, root: Path, inside: threading.Event, go: threading.Event) -> None:
        super().__init__(root)
        self.inside, self.go = inside, go

    def put_file(self, local: Path, key: str, sha256: str) -> None:
        if not self.inside.is_set():
            self.inside.set()
            self.go.wait(JOIN_S)
        super().put_file(local, key, sha256)


def _race(first: Any, second: Any, inside: threading.Event, go: threading.Event) -> tuple[Any, BaseException]:
    """Run ``first`` in a thread until it is inside its publish, then ``second`` here; (first's
    result, second's exception)."""
    out: list[Any] = []
    t = threading.Thread(target=lambda: out.append(_capture(first)), daemon=True)
    t.start()
    assert inside.wait(JOIN_S), "the first publish never started uploading"
    try:
        err = _capture(second)
    finally:
        go.set()
    t.join(JOIN_S)
    assert out, "the first publish hung"
    assert isinstance(err, BaseException), "the second publish was let through"
    return out[0], err


def _capture(fn: Any) -> Any:
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001 - compared by the test
        return exc


def test_concurrent_local_publishes_one_wins(tiny_release: Path, tmp_path: Path) -> None:
    target = tmp_path / "target"
    inside, go = threading.Event(), threading.Event()
    rep, err = _race(lambda: publish_to(_PausedLocal(target, inside, go), tiny_release),
                     lambda: publish(tiny_release, str(target)), inside, go)
    assert not isinstance(rep, BaseException), rep
    assert isinstance(err, StorageError) and "another publish of agloc-1.0.0 holds this lock" in str(err)
    assert verify_release(target / "agloc-1.0.0").ok and not (target / "_staging").exists()
    assert publish(tiny_release, str(target)).already_published  # afterwards: found published, nothing uploaded


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def s3_endpoint() -> Iterator[str]:
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)
    port = _free_port()
    srv = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    srv.start()
    yield f"http://127.0.0.1:{port}"
    srv.stop()


@pytest.fixture
def aws(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing-secret")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.delenv("AWS_PROFILE", raising=False)


class _PausedS3(S3Backend):
    def __init__(self, bucket: str, prefix: str, client: Any, inside: threading.Event, go: threading.Event) -> None:
        super().__init__(bucket, prefix, client)
        self.inside, self.go = inside, go

    def put_file(self, local: Path, key: str, sha256: str) -> None:
        if not self.inside.is_set():
            self.inside.set()
            self.go.wait(JOIN_S)
        super().put_file(local, key, sha256)


def test_concurrent_s3_publishes_one_wins(tiny_release: Path, s3_endpoint: str, aws: None) -> None:
    client = s3_client(s3_endpoint)
    bucket = f"race-{_free_port()}"
    client.create_bucket(Bucket=bucket)
    inside, go = threading.Event(), threading.Event()
    rep, err = _race(lambda: publish_to(_PausedS3(bucket, "d", client, inside, go), tiny_release),
                     lambda: publish(tiny_release, f"s3://{bucket}/d", endpoint_url=s3_endpoint), inside, go)
    assert not isinstance(rep, BaseException), rep
    assert isinstance(err, StorageError) and "another publish of agloc-1.0.0 holds this claim" in str(err)
    assert f"s3://{bucket}/d/_staging/agloc-1.0.0.claim" in str(err)
    keys = [o["Key"] for o in client.list_objects_v2(Bucket=bucket)["Contents"]]
    assert "d/agloc-1.0.0/MANIFEST.sha256" in keys and not [k for k in keys if "_staging" in k]
    assert verify_s3(f"s3://{bucket}/d", endpoint_url=s3_endpoint).ok


def test_missing_bucket_is_one_line_and_create_bucket_creates_it(tiny_release: Path, s3_endpoint: str, aws: None,
                                                                 tmp_path: Path) -> None:
    bucket = f"absent-{_free_port()}"
    with pytest.raises(StorageError, match=rf"^s3://{bucket}: the bucket does not exist; create it, or publish "
                                           r"with --create-bucket"):
        publish(tiny_release, f"s3://{bucket}/x", endpoint_url=s3_endpoint)
    # an upload that meets the missing bucket (boto3's S3UploadFailedError): one line, bucket and key
    client = s3_client(s3_endpoint)
    with pytest.raises(StorageError) as info:
        S3Backend(bucket, "x", client).put_file(tiny_release / "release.json", "agloc-1.0.0/release.json", "0" * 64)
    assert str(info.value).startswith(f"s3://{bucket}: the bucket does not exist (upload x/agloc-1.0.0/release.json)")
    assert "\n" not in str(info.value) and "Traceback" not in str(info.value)

    runner = CliRunner()
    args = ["publish", str(tiny_release), "--to", f"s3://{bucket}/x", "--endpoint-url", s3_endpoint]
    r = runner.invoke(app, args)
    assert r.exit_code == 1 and "--create-bucket" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, [*args, "--create-bucket"])
    assert r.exit_code == 0, r.output
    assert verify_s3(f"s3://{bucket}/x", endpoint_url=s3_endpoint).ok
    r = runner.invoke(app, [*args, "--create-bucket"])  # the bucket is ours already: nothing to create
    assert r.exit_code == 0 and "already published" in r.output, r.output


def test_endpoint_url_with_credentials_refused(tiny_release: Path) -> None:
    with pytest.raises(SecurityError, match=r"carries user-info, a query or a fragment") as info:
        publish(tiny_release, "s3://b/x", endpoint_url="https://AKIAX:hunter2hunter2@minio.example.org")
    assert "hunter2hunter2" not in str(info.value)


# ----------------------------------------------------------------------------------------------
# 5. LAS headers


def _las(tmp_path: Path, suffix: str = ".las") -> Path:
    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 50, (400, 3)) + [833_000.0, 816_000.0, 0.0]
    p = tmp_path / f"t{suffix}"
    write_las(p, pts, crs=CRS)
    return p


@pytest.mark.parametrize(("offset", "value", "message"), [
    (131, 0.0, "the header's X scale factor is 0, which would put every point on one coordinate"),
    (147, float("nan"), "the header's Z scale factor is nan, not a finite number"),
    (139, float("inf"), "the header's Y scale factor is inf, not a finite number"),
    (163, float("-inf"), "the header's Y offset is -inf, not a finite number"),
    (155, float("nan"), "the header's X offset is nan, not a finite number"),
])
def test_las_scale_and_offset_checked(tmp_path: Path, offset: int, value: float, message: str) -> None:
    p = _las(tmp_path)
    data = bytearray(p.read_bytes())
    struct.pack_into("<d", data, offset, value)
    p.write_bytes(bytes(data))
    with pytest.raises(TileError, match=message):
        check_las_header(p)


def test_laz_point_count_beyond_the_points_present(tmp_path: Path) -> None:
    p = _las(tmp_path, ".laz")
    data = bytearray(p.read_bytes())
    assert data[25] == 4  # LAS 1.4: the 64-bit count at byte 247 is the one read
    (n,) = struct.unpack_from("<Q", data, 247)
    struct.pack_into("<Q", data, 247, n + 300)
    p.write_bytes(bytes(data))
    with pytest.raises(TileError, match=rf"the header claims {n + 300} points but the compressed point data runs "
                                        r"out .*the header's point count exceeds the points present"):
        read_las_enu(p, EnuFrame(22.3, 114.17))


def test_las_point_count_beyond_the_points_present(tmp_path: Path) -> None:
    p = _las(tmp_path)
    data = bytearray(p.read_bytes())
    (n,) = struct.unpack_from("<Q", data, 247)
    struct.pack_into("<Q", data, 247, n + 1)
    p.write_bytes(bytes(data))
    with pytest.raises(TileError, match=rf"header claims {n + 1} points of \d+ bytes"):
        check_las_header(p)


# ----------------------------------------------------------------------------------------------
# 6. time gaps


T0 = 1_621_218_775.0


def _bag_with_imu_gap(path: Path, gap_s: float) -> Path:
    prof = get_profile("urbanloco")  # IMU at 100 Hz, limit 0.05 s
    b = BagBuilder()
    cols = {k: np.ones(4, np.float32) for k in ("x", "y", "z")}
    imu_t = np.concatenate([T0 + 0.01 * np.arange(100), T0 + 0.99 + gap_s + 0.01 * np.arange(100)])
    for t in imu_t:
        b.add(prof.imu.topic, "sensor_msgs/msg/Imu", float(t), b.imu(float(t), (0, 0, 9.8), (0, 0, 0)))
    for t in T0 + 0.1 * np.arange(int((imu_t[-1] - T0) / 0.1)):
        b.add(prof.lidar.topic, "sensor_msgs/msg/PointCloud2", float(t), b.pointcloud2(float(t), cols))
    return b.write(path)


def test_imu_gap_reported_and_flagged(tmp_path: Path) -> None:
    prof = get_profile("urbanloco")
    bag = _bag_with_imu_gap(tmp_path / "gap.bag", 5.0)
    summary = bag_summary(bag)
    assert summary.topics[prof.imu.topic]["max_gap_s"] == pytest.approx(5.0, abs=1e-6)
    checks = {c.role: c for c in check_profile(summary, prof)}
    assert checks["imu"].gap_flagged and checks["imu"].gap_limit_s == prof.imu.max_gap_s
    assert not checks["lidar"].gap_flagged and checks["lidar"].gap_limit_s == pytest.approx(0.3)
    r = CliRunner().invoke(app, ["bag", "info", str(bag), "--profile", "urbanloco"])
    assert "imu topic '/imu_raw': a gap of 5.000 s" in r.output and "GAP" in r.output, r.output
    steady = bag_summary(_bag_with_imu_gap(tmp_path / "ok.bag", 0.0))
    assert not {c.role: c for c in check_profile(steady, prof)}["imu"].gap_flagged


# ----------------------------------------------------------------------------------------------
# 2 and 3 through the city's own settings


def test_city_fetch_applies_the_rate_floor_and_roots(server: _Server, tmp_path: Path) -> None:
    from agloc.als.download import city_fetch_limits

    data = tiny_city().model_dump()
    data["als"]["tile_index"] = str(tmp_path / "als" / "index.geojson")
    data["als"]["allowed_schemes"] = ["http", "file"]
    data["als"]["min_download_bytes_per_s"] = 5000
    limits = city_fetch_limits(city_from_dict(data))
    assert limits.min_bytes_per_s == 5000 and limits.local_roots == (str(tmp_path / "als"),)
    with pytest.raises(DownloadError, match="slower than the 5000 bytes/s"):
        fetch_with_stats(server.base + "/trickle", tmp_path / "cache", sha256=None,
                         limits=replace(limits, retries=0, timeout_s=0.3))
    shutil.rmtree(tmp_path / "cache")
