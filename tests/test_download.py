"""Tile downloads against a real HTTP server on 127.0.0.1 that injects faults, and a moto S3 server."""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Iterator
from dataclasses import replace
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agloc.als.download import FetchLimits, cache_key, cache_path, fetch, fetch_all, fetch_with_stats
from agloc.als.tiles import TileEntry, load_tile_index
from agloc.errors import DownloadError, SecurityError

ALLOWED = ("https", "http", "s3", "file")


class FaultServer:
    """Serves ``files`` by path; ``faults[path]`` is a queue of faults applied to successive requests:
    "500", "404", "cut" (send half of the announced body, then close), "wrong" (flipped bytes). With
    ``validators`` each answer carries an ETag (of the content) and honours If-None-Match (304)."""

    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}
        self.faults: dict[str, list[str]] = {}
        self.log: list[tuple[str, str | None, int]] = []  # (path, Range header, status)
        self.ranges = True
        self.redirects: dict[str, str] = {}
        self.validators = False
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: object) -> None:
                pass

            def _status(self, code: int) -> None:
                server.log.append((self.path, self.headers.get("Range"), code))
                self.send_response(code)

            def do_GET(self) -> None:  # noqa: N802 - http.server API
                fault = server.faults.get(self.path, [None]).pop(0) if server.faults.get(self.path) else None
                if self.path in server.redirects:
                    self._status(302)
                    self.send_header("Location", server.redirects[self.path])
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                if fault in ("500", "404") or self.path not in server.files:
                    code = int(fault) if fault else 404
                    self._status(code)
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                data = server.files[self.path]
                etag = f'"{hashlib.sha256(data).hexdigest()[:16]}"'
                if server.validators and self.headers.get("If-None-Match") == etag:
                    self._status(304)
                    self.send_header("ETag", etag)
                    self.end_headers()
                    return
                start = 0
                rng = self.headers.get("Range")
                if rng and server.ranges and rng.startswith("bytes=") and rng.endswith("-"):
                    start = int(rng[6:-1])
                    if start >= len(data):
                        self._status(416)
                        self.send_header("Content-Length", "0")
                        self.end_headers()
                        return
                    self._status(206)
                    self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
                else:
                    self._status(200)
                body = data[start:]
                if fault == "wrong":
                    body = bytes(b ^ 0xFF for b in body[:64]) + body[64:]
                self.send_header("Content-Length", str(len(body)))
                if server.validators:
                    self.send_header("ETag", etag)
                self.end_headers()
                if fault == "cut":
                    self.wfile.write(body[: len(body) // 2])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self.wfile.write(body)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def requests(self, path: str) -> list[tuple[str | None, int]]:
        return [(r, s) for p, r, s in self.log if p == path]


@pytest.fixture
def server() -> Iterator[FaultServer]:
    s = FaultServer()
    s.thread.start()
    yield s
    s.httpd.shutdown()
    s.httpd.server_close()


@pytest.fixture
def blob(rng: np.random.Generator) -> bytes:
    return b"LASF" + rng.integers(0, 256, 300_000, dtype=np.uint8).tobytes()  # a tile's signature, then noise


def _sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def _fetch(url: str, cache: Path, sha: str | None, **kw: Any) -> Path:
    limits = FetchLimits(allowed_schemes=ALLOWED, max_bytes=10**7, retries=3, backoff_s=0.01, timeout_s=5)
    return fetch(url, cache, sha256=sha, limits=replace(limits, **kw))


def test_download_verified_then_cached(server: FaultServer, blob: bytes, tmp_path: Path) -> None:
    server.files["/a.laz"] = blob
    url = server.base + "/a.laz"
    p = _fetch(url, tmp_path, _sha(blob))
    assert p.read_bytes() == blob and p == cache_path(url, _sha(blob), tmp_path)
    # the path comes from a hash, not the URL: <cache>/<key[:2]>/<key>.laz (a substring test on the URL's file
    # name failed whenever the hex digest, which depends on the server's random port, ended in "a")
    key = cache_key(url, _sha(blob))
    assert p.relative_to(tmp_path).parts == (key[:2], f"{key}.laz") and len(key) == 64
    stats = fetch_with_stats(url, tmp_path, sha256=_sha(blob), limits=FetchLimits(ALLOWED, max_bytes=10**7))
    assert stats.cached and stats.bytes_downloaded == 0 and stats.path == p
    assert len(server.requests("/a.laz")) == 1  # the second call downloaded nothing
    assert not list(tmp_path.rglob("*.part"))


def test_500s_then_success(server: FaultServer, blob: bytes, tmp_path: Path) -> None:
    server.files["/a.laz"] = blob
    server.faults["/a.laz"] = ["500", "500"]
    assert _fetch(server.base + "/a.laz", tmp_path, _sha(blob)).read_bytes() == blob
    assert [s for _, s in server.requests("/a.laz")] == [500, 500, 200]


def test_cut_connection_resumes_with_range(server: FaultServer, blob: bytes, tmp_path: Path) -> None:
    server.files["/a.laz"] = blob
    server.faults["/a.laz"] = ["cut"]
    assert _fetch(server.base + "/a.laz", tmp_path, _sha(blob)).read_bytes() == blob
    reqs = server.requests("/a.laz")
    assert reqs[0] == (None, 200)
    assert reqs[1] == (f"bytes={len(blob) // 2}-", 206)  # resumed where the cut left off


def test_cut_without_range_support_restarts(server: FaultServer, blob: bytes, tmp_path: Path) -> None:
    server.ranges = False
    server.files["/a.laz"] = blob
    server.faults["/a.laz"] = ["cut", "cut"]
    assert _fetch(server.base + "/a.laz", tmp_path, None).read_bytes() == blob
    assert [s for _, s in server.requests("/a.laz")] == [200, 200, 200]


def test_wrong_bytes_once_then_redownload(server: FaultServer, blob: bytes, tmp_path: Path) -> None:
    server.files["/a.laz"] = blob
    server.faults["/a.laz"] = ["wrong"]
    assert _fetch(server.base + "/a.laz", tmp_path, _sha(blob)).read_bytes() == blob
    assert server.requests("/a.laz") == [(None, 200), (None, 200)]


def test_wrong_checksum_fails_after_one_redownload(server: FaultServer, blob: bytes, tmp_path: Path) -> None:
    server.files["/a.laz"] = blob
    with pytest.raises(DownloadError, match=r"/a\.laz: sha256 mismatch after one re-download"):
        _fetch(server.base + "/a.laz", tmp_path, "0" * 64)
    assert len(server.requests("/a.laz")) == 2
    assert not [p for p in tmp_path.rglob("*") if p.is_file() and not p.name.endswith(".lock")]


def test_404_not_retried_and_500_after_retries(server: FaultServer, tmp_path: Path) -> None:
    with pytest.raises(DownloadError, match=r"/missing\.laz: HTTP 404"):
        _fetch(server.base + "/missing.laz", tmp_path, None)
    assert len(server.requests("/missing.laz")) == 1
    server.files["/down.laz"] = b"x"
    server.faults["/down.laz"] = ["500"] * 10
    with pytest.raises(DownloadError, match=r"/down\.laz: download failed after 4 attempt\(s\): HTTP 500"):
        _fetch(server.base + "/down.laz", tmp_path, None)
    assert len(server.requests("/down.laz")) == 4


def test_size_limit(server: FaultServer, blob: bytes, tmp_path: Path) -> None:
    server.files["/big.laz"] = blob
    with pytest.raises(SecurityError, match=r"more than the 1000 allowed per tile"):
        _fetch(server.base + "/big.laz", tmp_path, None, max_bytes=1000)
    assert not list(tmp_path.rglob("*.laz"))


def test_scheme_and_symlink_refusals(server: FaultServer, blob: bytes, tmp_path: Path) -> None:
    server.files["/a.laz"] = blob
    url = server.base + "/a.laz"
    with pytest.raises(SecurityError, match="scheme 'http' is not allowed"):
        fetch(url, tmp_path, sha256=None, limits=FetchLimits(("https", "s3"), max_bytes=10**7))
    with pytest.raises(SecurityError, match="NUL or control"):
        _fetch(url + "%00", tmp_path, None)
    target = cache_path(url, None, tmp_path)
    target.parent.mkdir(parents=True)
    secret = tmp_path / "secret.txt"
    secret.write_text("do not overwrite")
    target.symlink_to(secret)
    with pytest.raises(SecurityError, match="a symlink in the tile cache; refused"):
        _fetch(url, tmp_path, None)
    assert secret.read_text() == "do not overwrite"
    assert server.requests("/a.laz") == []


def test_file_urls(tmp_path: Path, blob: bytes) -> None:
    src = tmp_path / "src" / "t.laz"
    src.parent.mkdir()
    src.write_bytes(blob)
    p = _fetch(src.as_uri(), tmp_path / "cache", _sha(blob))
    assert p.read_bytes() == blob
    with pytest.raises(DownloadError, match="tile file not found"):
        _fetch((tmp_path / "nope.laz").as_uri(), tmp_path / "cache", None)


def test_fetch_all_concurrent_and_partial_failure(server: FaultServer, tmp_path: Path,
                                                  rng: np.random.Generator) -> None:
    from shapely.geometry import box

    entries = []
    for i in range(6):
        data = b"LASF" + rng.integers(0, 256, 20_000 + i, dtype=np.uint8).tobytes()
        server.files[f"/t{i}.laz"] = data
        entries.append(TileEntry(f"t{i}", f"{server.base}/t{i}.laz", box(i, 0, i + 1, 1), _sha(data)))
    server.faults["/t2.laz"] = ["500"]
    server.faults["/t4.laz"] = ["cut"]
    done: list[str] = []
    limits = FetchLimits(ALLOWED, max_bytes=10**6, backoff_s=0.01)
    paths = fetch_all(entries, tmp_path, concurrency=3, limits=limits, on_done=lambda e, s: done.append(e.id))
    assert [p.read_bytes() for p in paths] == [server.files[f"/t{i}.laz"] for i in range(6)]
    assert sorted(done) == [e.id for e in entries]
    n = len(server.log)
    assert fetch_all(entries, tmp_path, concurrency=3, limits=limits) == paths
    assert len(server.log) == n  # second run: nothing downloaded
    bad = [*entries, TileEntry("gone", f"{server.base}/gone.laz", box(0, 0, 1, 1))]
    with pytest.raises(DownloadError, match=r"1 of 7 tile\(s\) failed:\n  tile gone: .*HTTP 404"):
        fetch_all(bad, tmp_path, concurrency=2, limits=limits)


def test_index_over_http_resolves_relative_urls(server: FaultServer, blob: bytes, tmp_path: Path) -> None:
    server.files["/city/index.csv"] = (f"id,url,sha256,point_count,minx,miny,maxx,maxy\n"
                                       f"a,tiles/a.laz,{_sha(blob)},,0,0,10,10\n").encode()
    server.files["/city/tiles/a.laz"] = blob
    idx = load_tile_index(server.base + "/city/index.csv", default_crs="EPSG:32650", allowed_schemes=ALLOWED)
    assert idx.tiles[0].url == server.base + "/city/tiles/a.laz"
    assert _fetch(idx.tiles[0].url, tmp_path, idx.tiles[0].sha256).read_bytes() == blob


# -- S3 (moto server) --------------------------------------------------------------------------


@pytest.fixture
def s3(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[str, object]]:
    from moto.server import ThreadedMotoServer

    from agloc.als.download import s3_client

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    srv = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    srv.start()
    host, port = srv.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    client = s3_client(endpoint)
    client.create_bucket(Bucket="als")
    yield endpoint, client
    srv.stop()


def test_s3_fetch_verified_and_cached(s3: tuple[str, object], blob: bytes, tmp_path: Path) -> None:
    endpoint, client = s3
    client.put_object(Bucket="als", Key="city/t1.laz", Body=blob)  # type: ignore[attr-defined]
    p = _fetch("s3://als/city/t1.laz", tmp_path, _sha(blob), s3_endpoint_url=endpoint)
    assert p.read_bytes() == blob
    limits = FetchLimits(ALLOWED, max_bytes=10**7, s3_endpoint_url=endpoint)
    stats = fetch_with_stats("s3://als/city/t1.laz", tmp_path, sha256=_sha(blob), limits=limits)
    assert stats.cached and stats.bytes_downloaded == 0


def test_s3_resume_from_partial_file(s3: tuple[str, object], blob: bytes, tmp_path: Path) -> None:
    endpoint, client = s3
    client.put_object(Bucket="als", Key="t2.laz", Body=blob)  # type: ignore[attr-defined]
    final = cache_path("s3://als/t2.laz", _sha(blob), tmp_path)
    final.parent.mkdir(parents=True)
    final.with_name(final.name + ".part").write_bytes(blob[:1000])  # left by an interrupted run
    limits = FetchLimits(ALLOWED, max_bytes=10**7, s3_endpoint_url=endpoint)
    stats = fetch_with_stats("s3://als/t2.laz", tmp_path, sha256=_sha(blob), limits=limits)
    assert stats.path.read_bytes() == blob and stats.bytes_downloaded == len(blob) - 1000


def test_s3_tile_without_sha256_changed_at_its_source(s3: tuple[str, object], blob: bytes, tmp_path: Path) -> None:
    """S3's ETag through a conditional GET (IfNoneMatch): unchanged costs no transfer, a new object comes."""
    endpoint, client = s3
    client.put_object(Bucket="als", Key="t3.laz", Body=blob)  # type: ignore[attr-defined]
    limits = FetchLimits(ALLOWED, max_bytes=10**7, s3_endpoint_url=endpoint)
    first = fetch_with_stats("s3://als/t3.laz", tmp_path, sha256=None, limits=limits)
    again = fetch_with_stats("s3://als/t3.laz", tmp_path, sha256=None, limits=limits)
    assert not first.cached and again.cached and again.bytes_downloaded == 0
    new = b"LASF" + blob[4:][::-1]
    client.put_object(Bucket="als", Key="t3.laz", Body=new)  # type: ignore[attr-defined]
    changed = fetch_with_stats("s3://als/t3.laz", tmp_path, sha256=None, limits=limits)
    assert not changed.cached and changed.path.read_bytes() == new


def test_s3_missing_key_and_size_limit(s3: tuple[str, object], blob: bytes, tmp_path: Path) -> None:
    endpoint, client = s3
    with pytest.raises(DownloadError, match=r"s3://als/nope\.laz: S3 NoSuchKey"):
        _fetch("s3://als/nope.laz", tmp_path, None, s3_endpoint_url=endpoint)
    client.put_object(Bucket="als", Key="big.laz", Body=blob)  # type: ignore[attr-defined]
    with pytest.raises(SecurityError, match="more than the 100 allowed per tile"):
        _fetch("s3://als/big.laz", tmp_path, None, s3_endpoint_url=endpoint, max_bytes=100)


def test_s3_index(s3: tuple[str, object], blob: bytes, tmp_path: Path) -> None:
    endpoint, client = s3
    index = (b'{"type": "FeatureCollection", "crs": "EPSG:2326", "features": [{"type": "Feature", '
             b'"geometry": {"type": "Polygon", "coordinates": [[[0,0],[1,0],[1,1],[0,1],[0,0]]]}, '
             b'"properties": {"id": "x", "url": "tiles/x.laz"}}]}')
    client.put_object(Bucket="als", Key="hk/index.geojson", Body=index)  # type: ignore[attr-defined]
    idx = load_tile_index("s3://als/hk/index.geojson", default_crs="EPSG:32650", allowed_schemes=ALLOWED,
                          s3_endpoint_url=endpoint)
    assert idx.crs == "EPSG:2326" and idx.tiles[0].url == "s3://als/hk/tiles/x.laz"


def test_redirects_only_to_allowed_schemes(server: FaultServer, blob: bytes, tmp_path: Path) -> None:
    server.files["/real.laz"] = blob
    server.redirects["/moved.laz"] = server.base + "/real.laz"
    assert _fetch(server.base + "/moved.laz", tmp_path, _sha(blob)).read_bytes() == blob
    server.redirects["/up.laz"] = server.base.replace("http://", "https://") + "/real.laz"
    with pytest.raises(SecurityError, match=r"/up\.laz: redirected to 'https://.*whose scheme is not allowed"):
        fetch(server.base + "/up.laz", tmp_path, sha256=None, limits=FetchLimits(("http",), max_bytes=10**7))
    server.redirects["/evil.laz"] = "file:///etc/passwd"
    with pytest.raises(DownloadError, match=r"/evil\.laz: HTTP 302 .*file:///etc/passwd' is not allowed"):
        _fetch(server.base + "/evil.laz", tmp_path, None)


@pytest.fixture
def trickling_server() -> Iterator[str]:
    """A server sending its response headers one byte every 0.2 s (200 bytes: 40 s): each read gets
    a byte well within a 1 s socket timeout; its base URL."""
    import socket
    import time

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    stop = threading.Event()

    def serve() -> None:
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except OSError:
                continue
            with conn:
                conn.recv(65536)
                for ch in b"HTTP/1.1 200 OK\r\nX-Slow: " + b"a" * 200:
                    if stop.is_set():
                        break
                    try:
                        conn.sendall(bytes([ch]))
                    except OSError:
                        break
                    time.sleep(0.2)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.getsockname()[1]}"
    stop.set()
    srv.close()


def test_a_server_trickling_its_headers_is_dropped(trickling_server: str, tmp_path: Path) -> None:
    """One header byte every 0.2 s never trips the socket timeout (1 s here), yet the headers would
    take minutes: the request is cut when they are not all in after timeout_s (#29)."""
    with pytest.raises(DownloadError, match="headers did not arrive within 1 s"):
        fetch(f"{trickling_server}/slow.laz", tmp_path / "cache", sha256=None,
              limits=FetchLimits(("http",), max_bytes=1 << 20, retries=0, timeout_s=1.0))


def test_an_s3_endpoint_trickling_its_headers_is_dropped(trickling_server: str, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """The same for S3: boto3's read timeout bounds each read too, not the headers in all (#29 item 3:
    the S3 path had no deadline for them; the server's 40 s of headers ended in a cut connection)."""
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    limits = FetchLimits(("s3",), max_bytes=1 << 20, retries=1, backoff_s=0.01, timeout_s=1.0,
                         s3_endpoint_url=trickling_server)
    with pytest.raises(DownloadError, match=r"after 2 attempt\(s\): the response headers did not arrive within 1 s"):
        fetch("s3://als/slow.laz", tmp_path / "cache", sha256=None, limits=limits)


def test_a_tile_without_sha256_changed_at_its_http_source_is_fetched_again(server: FaultServer, blob: bytes,
                                                                         tmp_path: Path) -> None:
    """No sha256 in the index: the cached copy is checked with the server on every use (#29 item 1: a
    tile replaced under the same URL was served from the cache, and the ALS built from it)."""
    server.validators = True
    url = server.base + "/a.laz"
    server.files["/a.laz"] = blob
    first = fetch_with_stats(url, tmp_path, sha256=None, limits=FetchLimits(ALLOWED, max_bytes=10**7))
    assert not first.cached and first.path.read_bytes() == blob
    again = fetch_with_stats(url, tmp_path, sha256=None, limits=FetchLimits(ALLOWED, max_bytes=10**7))
    assert again.cached and again.bytes_downloaded == 0 and again.path == first.path
    assert server.requests("/a.laz")[-1] == (None, 304), "asked with If-None-Match, answered 304"
    server.files["/a.laz"] = new = b"LASF" + blob[4:][::-1]  # the agency's new survey, same URL
    changed = fetch_with_stats(url, tmp_path, sha256=None, limits=FetchLimits(ALLOWED, max_bytes=10**7))
    assert not changed.cached and changed.path == first.path and changed.path.read_bytes() == new


def test_a_source_without_validators_is_fetched_again_and_an_equal_copy_kept(server: FaultServer, blob: bytes,
                                                                             tmp_path: Path) -> None:
    """A server giving no ETag or Last-Modified cannot say "unchanged": the tile comes again, and the same
    bytes leave the cached copy (its mtime, which the cache keys of large tiles use) untouched."""
    import os

    url = server.base + "/a.laz"
    server.files["/a.laz"] = blob
    first = fetch_with_stats(url, tmp_path, sha256=None, limits=FetchLimits(ALLOWED, max_bytes=10**7))
    stamp = first.path.stat().st_mtime_ns
    os.utime(first.path, ns=(stamp - 10**9, stamp - 10**9))
    again = fetch_with_stats(url, tmp_path, sha256=None, limits=FetchLimits(ALLOWED, max_bytes=10**7))
    assert again.cached and again.bytes_downloaded == len(blob)
    assert again.path.stat().st_mtime_ns == stamp - 10**9
    assert [status for _, status in server.requests("/a.laz")] == [200, 200]


def test_an_unreachable_source_leaves_the_cached_copy_in_use(server: FaultServer, blob: bytes, tmp_path: Path,
                                                             caplog: pytest.LogCaptureFixture) -> None:
    url = server.base + "/a.laz"
    server.files["/a.laz"] = blob
    limits = FetchLimits(ALLOWED, max_bytes=10**7, retries=1, backoff_s=0.01)
    first = fetch_with_stats(url, tmp_path, sha256=None, limits=limits)
    server.faults["/a.laz"] = ["500", "500"]
    with caplog.at_level("WARNING", logger="agloc.als.download"):
        again = fetch_with_stats(url, tmp_path, sha256=None, limits=limits)
    assert again.cached and again.path.read_bytes() == blob and again.path == first.path
    assert "could not ask the source whether the cached tile changed" in caplog.text


def test_a_local_tile_edited_in_place_is_copied_again(tmp_path: Path) -> None:
    """A file:// tile without sha256: the copy is renewed when the file's size, mtime or inode changed."""
    import os

    src = tmp_path / "tiles" / "t.laz"
    src.parent.mkdir()
    src.write_bytes(b"LASF" + bytes(1000))
    limits = FetchLimits(("file",), max_bytes=10**6)
    first = fetch_with_stats(src.as_uri(), tmp_path / "cache", sha256=None, limits=limits)
    assert not first.cached
    again = fetch_with_stats(src.as_uri(), tmp_path / "cache", sha256=None, limits=limits)
    assert again.cached and again.bytes_downloaded == 0
    with open(src, "r+b") as fh:  # edited in place: same inode, same size, new bytes and mtime
        fh.seek(10)
        fh.write(b"edited")
    st = os.stat(src)
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    edited = fetch_with_stats(src.as_uri(), tmp_path / "cache", sha256=None, limits=limits)
    assert not edited.cached and edited.path.read_bytes() == src.read_bytes()



def test_a_source_stamp_of_the_wrong_shape_is_read_as_absent(tmp_path: Path) -> None:
    """``<h>.source.json`` is only a cache: members of the wrong type (an edit, another version) count as
    absent, so the tile is copied again and the stamp rewritten, where a wrong stamp must never make a
    changed tile look unchanged."""
    import json

    src = tmp_path / "tiles" / "t.laz"
    src.parent.mkdir()
    src.write_bytes(b"LASF" + bytes(1000))
    limits = FetchLimits(("file",), max_bytes=10**6)
    first = fetch_with_stats(src.as_uri(), tmp_path / "cache", sha256=None, limits=limits)
    stamp = first.path.with_name(first.path.name + ".source.json")
    doc = json.loads(stamp.read_text())
    st = src.stat()
    assert doc == {"file": [st.st_size, st.st_mtime_ns, st.st_ino],
                   "sha256": hashlib.sha256(src.read_bytes()).hexdigest()}
    stamp.write_text(json.dumps({"file": [str(v) for v in doc["file"]], "sha256": 5, "etag": ["x"]}))
    again = fetch_with_stats(src.as_uri(), tmp_path / "cache", sha256=None, limits=limits)
    assert not again.cached and again.bytes_downloaded == len(src.read_bytes()), "copied again: no stamp to compare"
    assert again.path.read_bytes() == src.read_bytes()
    assert json.loads(stamp.read_text()) == doc, "the stamp written anew"
    third = fetch_with_stats(src.as_uri(), tmp_path / "cache", sha256=None, limits=limits)
    assert third.cached and third.bytes_downloaded == 0

def test_only_las_enters_the_tile_cache(server: FaultServer, tmp_path: Path) -> None:
    """An index without checksums and a server answering with zeros (or an HTML error page) and 200:
    refused before it is cached, naming the URL (#29: a 2 GB all-zero file was cached as a tile)."""
    server.files["/zeros.laz"] = bytes(50_000)
    with pytest.raises(DownloadError, match=r"zeros\.laz: the server sent b'\\x00\\x00\\x00\\x00'.*not a LAS/LAZ"):
        fetch(f"{server.base}/zeros.laz", tmp_path, sha256=None, limits=FetchLimits(ALLOWED, max_bytes=10**6))
    assert not [p for p in tmp_path.rglob("*") if p.is_file() and not p.name.endswith(".lock")]
