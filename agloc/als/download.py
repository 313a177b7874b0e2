"""Fetching ALS tiles into a local cache: http(s), file:// and s3://, verified and resumable.

The cache path of a tile is derived by agloc from a hash of its URL and expected sha256, never from
the URL or a file name: ``<cache>/<h[:2]>/<h>.<las|laz|bin>``. A download goes to ``<h>.part`` first
(resumed with an HTTP Range or S3 Range request after a cut connection), is checked against the size
limit and the sha256, and only then renamed to its final name, so a cached file is always complete.
A second build finds it and downloads nothing. A tile the index gives no sha256 for has no identity
but its source: its cached copy is checked against it on every use (an HTTP/S3 conditional request
with the ETag and Last-Modified it had, the size, mtime and inode of a local file; ``<h>.source.json``
keeps them), so a tile replaced under the same URL is fetched again.

Failure policy: HTTP 5xx, 429, cut connections and timeouts are retried with exponential backoff
(``backoff_s * 2**attempt``); 4xx other than 429 are not (a 404 stays a 404). A checksum mismatch
deletes the file and downloads it once more from scratch; a second mismatch is a ``DownloadError``.
Size limit, scheme and cache symlinks are ``SecurityError``s.

Every transfer has an overall deadline: after ``timeout_s`` (connecting, the first byte) it must
keep an average of at least ``min_bytes_per_s`` (the city's ``als.min_download_bytes_per_s``), so a
tile of ``size`` bytes has ``timeout_s + size / min_bytes_per_s`` seconds in all. Reads return as
soon as any bytes arrive, so a server that trickles a byte every few seconds is caught within one
read of the floor, not after the socket timeout of each read. A refused download (too slow, too
large, not found) deletes its ``.part``; only a transient failure keeps it for the resume.

Local tiles (``file://``) are read only from regular files (a FIFO would block forever, a device
never ends) whose real path, symlinks resolved, lies inside ``local_roots`` (the tile index's
folder and the city's ``als.local_tile_roots``).

S3 uses boto3 with the standard AWS credential chain (environment, profile, instance role); no
credentials are ever taken from a city file. ``request_checksum_calculation="when_required"`` keeps
boto3 compatible with S3-like stores (MinIO, Ceph) that reject its default CRC headers.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import http.client
import logging
import os
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any, BinaryIO, Protocol, Required, TypedDict, TypeVar
from urllib.parse import unquote, urlsplit

from agloc.als.urls import check_local_path, check_url, open_regular_file, url_scheme
from agloc.config import MIN_DOWNLOAD_BYTES_PER_S
from agloc.errors import AglocError, DownloadError, SecurityError, TileError
from agloc.io.digest import sha256_file
from agloc.redact import redact
from agloc.types import JsonObject

if TYPE_CHECKING:
    from agloc.config import CityConfig

log = logging.getLogger(__name__)

T = TypeVar("T", bound="TileSource")

_BLOCK = 1 << 20
_MAX_BACKOFF_S = 30.0
_SUFFIXES = (".laz", ".las")
_USER_AGENT = "agloc-tile-fetch/0.1"



class _RetryableError(Exception):
    """A transient failure (5xx, cut connection, timeout): try again after a pause; ``restart``:
    the partial file cannot be resumed and is started again from byte 0."""

    def __init__(self, message: str, *, restart: bool = False) -> None:
        super().__init__(message)
        self.restart = restart


class _NotModifiedError(Exception):
    """The source still holds what the cache has (HTTP/S3 304, a local tile unchanged since its copy)."""


@dataclass(frozen=True)
class _SourceStamp:
    """What a sha-less tile's source said of the bytes it served: the ETag and Last-Modified of
    http(s) and S3, the (size, mtime_ns, inode) of a local file; and, once cached, the copy's sha256.
    Kept beside the copy as ``<h>.source.json`` (:meth:`to_json`, None members left out)."""

    etag: str | None = None
    last_modified: str | None = None
    file: tuple[int, int, int] | None = None
    sha256: str | None = None

    def to_json(self) -> JsonObject:
        doc: JsonObject = {"etag": self.etag, "last_modified": self.last_modified,
                           "file": list(self.file) if self.file is not None else None, "sha256": self.sha256}
        return {k: v for k, v in doc.items() if v is not None}

    @classmethod
    def from_json(cls, doc: JsonObject) -> _SourceStamp:
        """The stamp of a ``.source.json``; a member of the wrong type counts as absent (the source is
        then asked without it, or the tile fetched again), since the file is only a cache."""
        def text(key: str) -> str | None:
            v = doc.get(key)
            return v if isinstance(v, str) else None

        f = doc.get("file")
        ok = isinstance(f, list) and len(f) == 3 and all(isinstance(x, int) and not isinstance(x, bool) for x in f)
        file = (int(f[0]), int(f[1]), int(f[2])) if ok and f is not None else None
        return cls(text("etag"), text("last_modified"), file, text("sha256"))


@dataclass
class _Validators:
    """How a tile without a sha256 is recognised at its source: what a transfer learned of it
    (``seen``) and, for a cached copy, what it had then (``ask``: sent as If-None-Match /
    If-Modified-Since, or compared with the local file's)."""

    ask: _SourceStamp | None = None
    seen: _SourceStamp = field(default_factory=_SourceStamp)


class _GetObjectArgs(TypedDict, total=False):
    """The keyword arguments of boto3's ``get_object`` a tile transfer sends."""

    Bucket: Required[str]
    Key: Required[str]
    Range: str
    IfNoneMatch: str


class _Pace:
    """The overall deadline of one transfer: ``grace_s`` to start, then at least ``min_bytes_per_s``
    on average, so ``size`` bytes are due ``grace_s + size / min_bytes_per_s`` after the start."""

    def __init__(self, url: str, min_bytes_per_s: float, grace_s: float) -> None:
        self.url = url
        self.min_rate = float(min_bytes_per_s)
        self.grace_s = float(grace_s)
        self.start = time.monotonic()
        self.size: int | None = None  # bytes this transfer should bring, once the server said

    def check(self, received: int) -> None:
        elapsed = time.monotonic() - self.start
        if elapsed > self.grace_s and received < self.min_rate * (elapsed - self.grace_s):
            due = "" if self.size is None else (
                f"; {self.size} bytes were due within {self.grace_s + self.size / self.min_rate:.1f} s")
            raise DownloadError(
                f"{redact(self.url)}: {received} bytes in {elapsed:.1f} s, slower than the "
                f"{self.min_rate:g} bytes/s allowed after {self.grace_s:g} s{due}; refused (the server is "
                "stalling, or lower als.min_download_bytes_per_s for this link)")


@dataclass(frozen=True)
class FetchLimits:
    """What a download may do: the limits and permissions every fetch of a city applies.

    allowed_schemes: URL schemes that may be fetched (the city's ``als.allowed_schemes``).
    max_bytes: largest file accepted, bytes (``als.max_tile_bytes``).
    retries: further attempts after a transient failure (5xx, 429, cut connection, timeout).
    backoff_s: the first pause between attempts, seconds (doubled each time, at most 30 s).
    s3_endpoint_url: an S3-compatible store's endpoint (None: AWS).
    timeout_s: per read, and the time a transfer has before ``min_bytes_per_s`` applies, seconds.
    min_bytes_per_s: the average rate a transfer must keep after ``timeout_s``, bytes/s.
    local_roots: folders a ``file://`` tile must resolve into (None: anywhere).
    ``city_fetch_limits(cfg)`` gives a city's.
    """

    allowed_schemes: tuple[str, ...]
    max_bytes: int
    retries: int = 4
    backoff_s: float = 0.5
    s3_endpoint_url: str | None = None
    timeout_s: float = 60.0
    min_bytes_per_s: float = MIN_DOWNLOAD_BYTES_PER_S
    local_roots: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        # lists given by callers and YAML become tuples: the limits are hashable and cannot change
        object.__setattr__(self, "allowed_schemes", tuple(self.allowed_schemes))
        if self.local_roots is not None:
            object.__setattr__(self, "local_roots", tuple(str(r) for r in self.local_roots))


class TileSource(Protocol):
    """What :func:`fetch_all` needs of a tile (``agloc.als.tiles.TileEntry`` has it)."""

    id: str
    url: str
    sha256: str | None


@dataclass(frozen=True)
class FetchStats:
    """What one ``fetch`` did: bytes transferred and whether the cache already had the file."""

    url: str
    path: Path
    cached: bool
    bytes_downloaded: int
    attempts: int


# ----------------------------------------------------------------------------------------------
# Cache paths


def cache_key(url: str, sha256: str | None) -> str:
    """The hex digest naming a cached tile: sha256 of the URL and the expected checksum."""
    return hashlib.sha256(f"{url}\n{(sha256 or '').lower()}".encode()).hexdigest()


def cache_path(url: str, sha256: str | None, cache_dir: str | Path) -> Path:
    """Where ``fetch`` keeps the tile: ``<cache>/<h[:2]>/<h><suffix>``; no part comes from the URL
    except a ``.las``/``.laz`` suffix chosen from a fixed list."""
    key = cache_key(url, sha256)
    suffix = PurePosixPath(unquote(urlsplit(url).path)).suffix.lower()
    return Path(cache_dir) / key[:2] / f"{key}{suffix if suffix in _SUFFIXES else '.bin'}"


def _checked_dir(cache_dir: Path, shard: Path) -> None:
    """Create the shard folder, refusing symlinks planted in the cache."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    if shard.is_symlink():
        raise SecurityError(f"{shard}: the cache folder is a symlink; refused (delete it)")
    shard.mkdir(exist_ok=True)
    if shard.resolve().parent != cache_dir.resolve():
        raise SecurityError(f"{shard}: the cache folder resolves outside {cache_dir}; refused")


def _refuse_symlink(p: Path) -> None:
    if p.is_symlink():
        raise SecurityError(f"{p}: a symlink in the tile cache; refused (delete it)")


_locks: dict[str, threading.Lock] = {}
_locks_guard = threading.Lock()


@contextlib.contextmanager
def _exclusive(final: Path) -> Iterator[None]:
    """One fetch of a cache entry at a time: a thread lock plus ``flock`` across processes."""
    with _locks_guard:
        lock = _locks.setdefault(str(final), threading.Lock())
    with lock:
        lock_path = final.with_name(final.name + ".lock")
        _refuse_symlink(lock_path)
        with lock_path.open("a+b") as fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


# ----------------------------------------------------------------------------------------------
# Transports: each writes the bytes from ``offset`` on into ``out`` and returns the bytes written.


class _SchemeRedirects(urllib.request.HTTPRedirectHandler):
    """Follow redirects only to allowed schemes (no https -> http downgrade unless http is allowed)."""

    def __init__(self, allowed: Sequence[str]) -> None:
        self.allowed = [s.lower() for s in allowed]

    def redirect_request(self, req: Any, fp: Any, code: int, msg: str, headers: Any, newurl: str) -> Any:
        scheme = url_scheme(newurl)
        if scheme not in self.allowed or scheme not in ("http", "https"):
            raise SecurityError(f"{redact(req.full_url)}: redirected to {redact(newurl)!r}, whose scheme is not "
                                f"allowed (allowed: {', '.join(self.allowed)}); refused")
        return super().redirect_request(req, fp, code, msg, headers, newurl)


def _reader(src: Any) -> Callable[[int], bytes]:
    """A read returning as soon as some bytes arrived (one system call): ``read1`` of an HTTP
    response or of the raw urllib3 stream under botocore's body; ``read`` for files."""
    for obj in (src, getattr(src, "_raw_stream", None)):
        read1 = getattr(obj, "read1", None)
        if callable(read1):
            return read1  # type: ignore[no-any-return]
    return src.read  # type: ignore[no-any-return]


def _copy_limited(read: Callable[[int], bytes], out: BinaryIO, limit: int, url: str, already: int,
                  pace: _Pace) -> int:
    written = 0
    while block := read(_BLOCK):
        written += len(block)
        if already + written > limit:
            raise SecurityError(f"{redact(url)}: more than the {limit} bytes allowed per tile "
                                "(als.max_tile_bytes); refused")
        out.write(block)
        pace.check(written)
    return written


class _HeaderDeadline:
    """Cuts the connections of one request when its response headers have not all arrived within
    ``seconds``. The socket timeout bounds each read, not the whole: a server trickling a header byte
    every few seconds (or a slow-loris proxy) would hold the download forever, and the pace check
    (``_Pace``) only starts with the body. urllib's requests (``handlers``) and a boto3 S3 client's
    (``watch_s3``) are watched alike."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.socks: list[Any] = []
        self.fired = False
        self._timer = threading.Timer(seconds, self._fire)
        self._timer.daemon = True

    def _fire(self) -> None:
        self.fired = True
        for sock in list(self.socks):
            self._cut(sock)

    @staticmethod
    def _cut(sock: Any) -> None:
        import socket

        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_RDWR)

    def add(self, sock: Any) -> None:
        """Watch a connection's socket; one opened after the deadline (a client's own reconnect:
        botocore opens a second connection once the first is cut) is cut at once."""
        self.socks.append(sock)
        if self.fired:
            self._cut(sock)

    def __enter__(self) -> _HeaderDeadline:
        self._timer.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._timer.cancel()

    def handlers(self) -> list[urllib.request.BaseHandler]:
        deadline = self

        def watched(base: type[http.client.HTTPConnection]) -> type[http.client.HTTPConnection]:
            class Watched(base):  # type: ignore[valid-type, misc]
                def connect(self) -> None:
                    super().connect()
                    deadline.add(self.sock)

            return Watched

        class Http(urllib.request.HTTPHandler):
            def http_open(self, req: urllib.request.Request) -> http.client.HTTPResponse:
                return self.do_open(watched(http.client.HTTPConnection), req)

        class Https(urllib.request.HTTPSHandler):
            def https_open(self, req: urllib.request.Request) -> http.client.HTTPResponse:
                return self.do_open(watched(http.client.HTTPSConnection), req,
                                    context=self._context)  # type: ignore[attr-defined]

        return [Http(), Https()]

    def watch_s3(self, client: Any) -> None:
        """Route a fresh boto3 client's connections through this deadline: botocore offers no hook on
        its sockets, so its connection pools (``AWSHTTP(S)ConnectionPool``, botocore's own classes)
        are replaced by ones whose connections report their socket here. Through a proxy (botocore's
        proxy managers) the sockets go unwatched, and the read timeout alone applies."""
        from botocore.awsrequest import (
            AWSHTTPConnection,
            AWSHTTPConnectionPool,
            AWSHTTPSConnection,
            AWSHTTPSConnectionPool,
        )

        deadline = self

        def watched(base: type[Any]) -> type[Any]:
            class Watched(base):  # type: ignore[valid-type, misc]
                def connect(self) -> None:
                    super().connect()
                    deadline.add(self.sock)

            return Watched

        class Pool(AWSHTTPConnectionPool):  # type: ignore[misc]
            ConnectionCls = watched(AWSHTTPConnection)

        class Pools(AWSHTTPSConnectionPool):  # type: ignore[misc]
            ConnectionCls = watched(AWSHTTPSConnection)

        client._endpoint.http_session._manager.pool_classes_by_scheme = {"http": Pool, "https": Pools}


def _http_fetch(url: str, out: BinaryIO, offset: int, *, limit: int, timeout_s: float,
                allowed: Sequence[str], pace: _Pace, validators: _Validators) -> tuple[int, bool]:
    """(bytes written, whether the server resumed at ``offset``)."""
    req = urllib.request.Request(url, headers={"User-Agent": _USER_AGENT})
    if offset:
        req.add_header("Range", f"bytes={offset}-")
    elif validators.ask:
        if validators.ask.etag:
            req.add_header("If-None-Match", validators.ask.etag)
        if validators.ask.last_modified:
            req.add_header("If-Modified-Since", validators.ask.last_modified)
    deadline = _HeaderDeadline(timeout_s)
    opener = urllib.request.build_opener(_SchemeRedirects(allowed), *deadline.handlers())
    try:
        with deadline:
            resp = opener.open(req, timeout=timeout_s)
        if deadline.fired:  # the headers were complete just as the deadline cut the socket
            resp.close()
            raise OSError("deadline")
    except urllib.error.HTTPError as exc:
        exc.close()
        if exc.code == 304 and not offset and validators.ask:
            raise _NotModifiedError() from None
        if exc.code == 416 and offset:
            raise _RetryableError("416 range not satisfiable for the partial file", restart=True) from None
        if exc.code >= 500 or exc.code == 429:
            raise _RetryableError(f"HTTP {exc.code} {exc.reason}") from None
        raise DownloadError(f"{redact(url)}: HTTP {exc.code} {exc.reason}; check the tile index url") from None
    except (urllib.error.URLError, http.client.HTTPException, OSError) as exc:
        if deadline.fired:
            raise _RetryableError(f"the response headers did not arrive within {timeout_s:g} s "
                                  "(a server trickling its headers)") from None
        raise _RetryableError(f"{type(exc).__name__}: {exc}") from None
    with resp:
        validators.seen = replace(validators.seen, etag=resp.headers.get("ETag"),
                                  last_modified=resp.headers.get("Last-Modified"))
        resumed = offset > 0 and resp.status == 206
        if offset and not resumed:
            out.seek(0)
            out.truncate()
        length = resp.headers.get("Content-Length")
        start = offset if resumed else 0
        if length is not None and length.isdigit() and start + int(length) > limit:
            raise SecurityError(f"{redact(url)}: the server announces {start + int(length)} bytes, more than "
                                f"the {limit} allowed per tile (als.max_tile_bytes); refused")
        if length is not None and length.isdigit():
            pace.size = int(length)
        try:
            n = _copy_limited(_reader(resp), out, limit, url, start, pace)
        except (http.client.HTTPException, OSError) as exc:
            out.flush()
            raise _RetryableError(f"connection cut after {out.tell()} bytes: {type(exc).__name__}") from None
        # http.client returns b"" on a premature close instead of raising, so count the bytes
        if length is not None and length.isdigit() and n != int(length):
            out.flush()
            raise _RetryableError(f"connection cut after {start + n} of {start + int(length)} bytes")
        return n, resumed


def _file_fetch(url: str, out: BinaryIO, offset: int, *, limit: int, pace: _Pace,
                local_roots: Sequence[str | Path] | None, validators: _Validators) -> tuple[int, bool]:
    src = Path(urllib.request.url2pathname(urlsplit(url).path))
    real = check_local_path(src, local_roots, where=redact(url))
    try:
        with open_regular_file(real) as fh:
            st = os.fstat(fh.fileno())
            size = st.st_size
            identity = (st.st_size, st.st_mtime_ns, st.st_ino)
            if validators.ask and validators.ask.file == identity:
                raise _NotModifiedError()
            validators.seen = replace(validators.seen, file=identity)
            if size > limit:
                raise SecurityError(f"{src}: {size} bytes, more than the {limit} allowed per tile; refused")
            pace.size = size
            out.seek(0)
            out.truncate()
            return _copy_limited(fh.read, out, limit, url, 0, pace), False
    except PermissionError as exc:
        raise DownloadError(f"{src}: cannot read tile file: {exc}") from None
    except OSError as exc:
        raise _RetryableError(f"{type(exc).__name__}: {exc}") from None


def s3_client(endpoint_url: str | None = None, region: str | None = None, timeout_s: float = 60.0) -> Any:
    """An S3 client without boto3's own retries: downloads retry and resume themselves."""
    from agloc.io.s3 import s3_client as _make

    return _make(endpoint_url, region, timeout_s=timeout_s, max_attempts=1)


def _s3_split(url: str) -> tuple[str, str]:
    parts = urlsplit(url)
    key = parts.path.lstrip("/")
    if not parts.netloc or not key:
        raise TileError(f"{url}: an s3 url needs a bucket and a key (s3://bucket/key)")
    return parts.netloc, unquote(key)


def _s3_fetch(url: str, out: BinaryIO, offset: int, *, limit: int, endpoint_url: str | None,
              timeout_s: float, pace: _Pace, validators: _Validators) -> tuple[int, bool]:
    from botocore.exceptions import BotoCoreError, ClientError, NoCredentialsError

    bucket, key = _s3_split(url)
    client = s3_client(endpoint_url, timeout_s=timeout_s)
    deadline = _HeaderDeadline(timeout_s)  # as for http: each read has timeout_s, the headers too in all
    deadline.watch_s3(client)
    try:
        kwargs: _GetObjectArgs = {"Bucket": bucket, "Key": key}
        if offset:
            kwargs["Range"] = f"bytes={offset}-"
        elif validators.ask and validators.ask.etag:
            kwargs["IfNoneMatch"] = validators.ask.etag
        with deadline:
            resp = client.get_object(**kwargs)
        if deadline.fired:  # the headers were complete just as the deadline cut the socket
            resp["Body"].close()
            raise _RetryableError(f"the response headers did not arrive within {timeout_s:g} s "
                                  "(a server trickling its headers)")
    except NoCredentialsError:
        raise DownloadError(f"{url}: no AWS credentials found; provide them through the standard AWS "
                            "chain (environment, profile or role), never in the city file") from None
    except ClientError as exc:
        err = exc.response.get("Error", {})
        status = int(exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0) or 0)
        if status == 304 and "IfNoneMatch" in kwargs:
            raise _NotModifiedError() from None
        if err.get("Code") == "InvalidRange" and offset:
            raise _RetryableError("range not satisfiable for the partial file", restart=True) from None
        if status >= 500 or status == 429 or err.get("Code") in ("SlowDown", "RequestTimeout"):
            raise _RetryableError(f"S3 {status} {err.get('Code')}") from None
        raise DownloadError(f"{url}: S3 {err.get('Code', status)}: {redact(str(err.get('Message', '')))}") from None
    except BotoCoreError as exc:
        if deadline.fired:
            raise _RetryableError(f"the response headers did not arrive within {timeout_s:g} s "
                                  "(a server trickling its headers)") from None
        raise _RetryableError(f"{type(exc).__name__}: {redact(str(exc))}") from None
    body = resp["Body"]
    validators.seen = replace(validators.seen, etag=resp.get("ETag"))
    resumed = offset > 0 and "ContentRange" in resp
    if offset and not resumed:
        out.seek(0)
        out.truncate()
    start = offset if resumed else 0
    length = int(resp.get("ContentLength", 0))
    if start + length > limit:
        body.close()
        raise SecurityError(f"{redact(url)}: {start + length} bytes, more than the {limit} allowed "
                            "per tile (als.max_tile_bytes); refused")
    pace.size = length
    try:
        n = _copy_limited(_reader(body), out, limit, url, start, pace)
        if "ContentLength" in resp and n != length:  # the raw stream ends early on a cut connection
            out.flush()
            raise _RetryableError(f"connection cut after {start + n} of {start + length} bytes")
        return n, resumed
    except (BotoCoreError, OSError) as exc:
        raise _RetryableError(f"connection cut after {out.tell()} bytes: {type(exc).__name__}") from None
    finally:
        body.close()


def _transfer(url: str, out: BinaryIO, offset: int, limits: FetchLimits, validators: _Validators) -> int:
    scheme = url_scheme(url)
    limit, timeout_s = limits.max_bytes, limits.timeout_s
    pace = _Pace(url, limits.min_bytes_per_s, timeout_s)
    if scheme in ("http", "https"):
        n, _ = _http_fetch(url, out, offset, limit=limit, timeout_s=timeout_s, allowed=limits.allowed_schemes,
                           pace=pace, validators=validators)
    elif scheme == "file":
        n, _ = _file_fetch(url, out, offset, limit=limit, pace=pace, local_roots=limits.local_roots,
                           validators=validators)
    elif scheme == "s3":
        n, _ = _s3_fetch(url, out, offset, limit=limit, endpoint_url=limits.s3_endpoint_url, timeout_s=timeout_s,
                         pace=pace, validators=validators)
    else:  # check_url ran first; this is a scheme in the allow-list agloc cannot fetch
        raise SecurityError(f"{url}: agloc cannot fetch scheme {scheme!r}")
    return n


def _download(url: str, part: Path, limits: FetchLimits,
              validators: _Validators | None = None) -> tuple[int, int]:
    """Download into ``part`` (resuming what is there); (bytes downloaded, attempts). With
    ``validators.ask``, ``_NotModifiedError`` when the source still holds the cached copy.

    A refusal (``AglocError``: too large, too slow, not found, not allowed) deletes ``part``: it
    cannot be resumed and would otherwise keep up to ``max_bytes`` bytes per tile in the cache.
    """
    if limits.min_bytes_per_s <= 0:
        raise TileError(f"min_bytes_per_s must be positive, got {limits.min_bytes_per_s}")
    retries, backoff_s = limits.retries, limits.backoff_s
    validators = validators or _Validators()
    downloaded = 0
    last = ""
    for attempt in range(retries + 1):
        _refuse_symlink(part)
        with part.open("ab") as out:
            offset = out.tell()
            try:
                downloaded += _transfer(url, out, offset, limits, validators)
                return downloaded, attempt + 1
            except _RetryableError as exc:
                last = str(exc)
                if exc.restart:
                    out.truncate(0)
            except (AglocError, _NotModifiedError):
                out.close()
                part.unlink(missing_ok=True)
                raise
        if attempt < retries:
            pause = min(backoff_s * 2**attempt, _MAX_BACKOFF_S)
            log.info("%s: %s; retry %d of %d in %.1f s", redact(url), last, attempt + 1, retries, pause)
            time.sleep(pause)
    raise DownloadError(f"{redact(url)}: download failed after {retries + 1} attempt(s): {last}")


# ----------------------------------------------------------------------------------------------
# Public API


def fetch(url: str, cache_dir: str | Path, *, sha256: str | None, limits: FetchLimits) -> Path:
    """Fetch ``url`` into the cache and return the verified file; a cached file is not downloaded again."""
    return fetch_with_stats(url, cache_dir, sha256=sha256, limits=limits).path


def _require_las_signature(part: Path, url: str) -> None:
    """Only LAS/LAZ (COPC included) enters the tile cache: an error page or garbage served with
    200 OK by an index without checksums (a 2 GB all-zero file was cached as a tile) is refused
    here, naming the URL, and nothing is kept."""
    with open(part, "rb") as fh:
        head = fh.read(4)
    if head != b"LASF":
        part.unlink()
        raise DownloadError(f"{redact(url)}: the server sent {head[:4]!r}... , not a LAS/LAZ file (no 'LASF' "
                            "signature); nothing was cached. Check the tile index url")


def fetch_with_stats(url: str, cache_dir: str | Path, *, sha256: str | None, limits: FetchLimits) -> FetchStats:
    """``fetch``, also saying whether the cache had the file and how many bytes were transferred."""
    check_url(url, limits.allowed_schemes, where="tile")
    max_bytes = limits.max_bytes
    if sha256 is not None and (len(sha256) != 64 or any(c not in "0123456789abcdefABCDEF" for c in sha256)):
        raise TileError(f"{redact(url)}: expected sha256 must be 64 hexadecimal digits")
    if max_bytes <= 0:
        raise TileError(f"max_bytes must be positive, got {max_bytes}")
    expected = None if sha256 is None else sha256.lower()
    cache = Path(cache_dir)
    final = cache_path(url, expected, cache)
    _checked_dir(cache, final.parent)
    part = final.with_name(final.name + ".part")
    with _exclusive(final):
        _refuse_symlink(final)
        if final.exists():
            if expected is None:
                return _revalidated(url, final, part, limits)
            if sha256_file(final) == expected:
                return FetchStats(url, final, True, 0, 0)
            log.warning("%s: cached copy %s fails its sha256; downloading again", redact(url), final)
            final.unlink()
        total, attempts = 0, 0
        for round_ in range(2):
            validators = _Validators()
            n, a = _download(url, part, limits, validators)
            total, attempts = total + n, attempts + a
            got = sha256_file(part) if expected is not None else None
            if got == expected:
                _require_las_signature(part, url)
                os.replace(part, final)
                if expected is None:
                    _write_source(final, validators.seen, sha256_file(final))
                return FetchStats(url, final, False, total, attempts)
            part.unlink()
            if round_ == 0:
                log.warning("%s: sha256 %s does not match the index's %s; downloading once more",
                            redact(url), got, expected)
        raise DownloadError(f"{redact(url)}: sha256 mismatch after one re-download (got {got}, the index says "
                            f"{expected}); the server's file or the index's checksum is wrong")


def _source_file(final: Path) -> Path:
    return final.with_name(final.name + ".source.json")


def _read_source(final: Path) -> _SourceStamp | None:
    """What the cache knows of a sha-less tile's source (its validators and the copy's sha256), or None."""
    import json

    f = _source_file(final)
    _refuse_symlink(f)
    try:
        doc = json.loads(f.read_text())
    except (OSError, ValueError):
        return None
    return _SourceStamp.from_json(doc) if isinstance(doc, dict) else None


def _write_source(final: Path, seen: _SourceStamp, sha256: str) -> None:
    import json

    f = _source_file(final)
    _refuse_symlink(f)
    tmp = f.with_name(f.name + ".tmp")
    tmp.write_text(json.dumps(replace(seen, sha256=sha256).to_json()))
    os.replace(tmp, f)


def _revalidated(url: str, final: Path, part: Path, limits: FetchLimits) -> FetchStats:
    """A cached tile the index gives no sha256 for, checked against its source: a tile edited or
    replaced there under the same URL must not be served from the cache (the ALS of every later build
    would be the old one). Its source is asked whether it changed since the copy: an HTTP or S3
    conditional request (If-None-Match / If-Modified-Since: 304 costs no transfer) or, for a local
    file, its size, mtime and inode; a source that cannot tell (no ETag or Last-Modified) is fetched
    again. New bytes equal to the copy's leave the copy (and its mtime, which large-file cache keys
    use) as it is; other bytes replace it. An unreachable source leaves the copy in use, with a warning."""
    known = _read_source(final)
    validators = _Validators(ask=known)
    try:
        n, attempts = _download(url, part, limits, validators)
    except _NotModifiedError:
        return FetchStats(url, final, True, 0, 0)
    except DownloadError as exc:
        log.warning("%s: could not ask the source whether the cached tile changed (%s); using the cached copy",
                    redact(url), exc)
        return FetchStats(url, final, True, 0, 0)
    got = sha256_file(part)
    before = known.sha256 if known else sha256_file(final)
    if got == before:
        part.unlink()
        _write_source(final, validators.seen, got)
        return FetchStats(url, final, True, n, attempts)
    _require_las_signature(part, url)
    os.replace(part, final)
    _write_source(final, validators.seen, got)
    log.info("%s: changed at its source since it was cached; the cached copy is replaced", redact(url))
    return FetchStats(url, final, False, n, attempts)


def fetch_all(entries: Sequence[T], cache_dir: str | Path, *, concurrency: int, limits: FetchLimits,
              on_done: Callable[[T, FetchStats], None] | None = None) -> list[Path]:
    """Fetch tiles with at most ``concurrency`` downloads at once; paths in the order of ``entries``.

    Every tile is attempted; the ones that fail are reported together in one ``DownloadError`` after
    the others finished, so the verified files already in the cache are kept for the next run.
    ``on_done`` is called (from a worker thread) after each tile succeeds.
    """
    if concurrency < 1:
        raise TileError(f"concurrency must be >= 1, got {concurrency}")

    def one(entry: T) -> FetchStats:
        stats = fetch_with_stats(entry.url, cache_dir, sha256=entry.sha256, limits=limits)
        if on_done is not None:
            on_done(entry, stats)
        return stats

    with ThreadPoolExecutor(max_workers=concurrency, thread_name_prefix="agloc-fetch") as pool:
        futures = [pool.submit(one, e) for e in entries]
    paths: list[Path] = []
    failures: list[str] = []
    for entry, fut in zip(entries, futures, strict=True):
        exc = fut.exception()
        if exc is None:
            paths.append(fut.result().path)
        elif isinstance(exc, TileError | SecurityError):
            failures.append(f"tile {entry.id}: {exc}")
        else:
            raise exc
    if failures:
        raise DownloadError(f"{len(failures)} of {len(entries)} tile(s) failed:\n  " + "\n  ".join(failures))
    return paths


def read_url_bytes(url: str, *, limits: FetchLimits) -> bytes:
    """The whole content of a small remote file (a tile index), at most ``limits.max_bytes``, with
    retries, no cache; a remote file never reads local ones (``local_roots`` does not apply)."""
    import tempfile

    check_url(url, limits.allowed_schemes, where="download")
    with tempfile.TemporaryDirectory(prefix="agloc-get-") as tmp:
        part = Path(tmp) / "data.part"
        _download(url, part, replace(limits, local_roots=None))
        return part.read_bytes()


def city_local_roots(cfg: CityConfig) -> list[str]:
    """Folders the city's local tiles may resolve into: the tile index's own folder (when the index is
    local) and ``als.local_tile_roots`` (relative to the city file), as absolute paths."""
    roots = []
    index = cfg.resolve(cfg.als.tile_index)
    scheme = url_scheme(index)
    if scheme is None or scheme == "file":
        local = urllib.request.url2pathname(urlsplit(index).path) if scheme == "file" else index
        roots.append(os.path.dirname(os.path.abspath(local)))
    roots += [os.path.abspath(cfg.resolve(r)) for r in cfg.als.local_tile_roots]
    return roots


def city_fetch_limits(cfg: CityConfig) -> FetchLimits:
    """The limits of every fetch of the city's tiles (``fetch``, ``fetch_all``, ``tasks.tiles.fetch_tile``),
    from its ``als`` section, so every caller applies the same."""
    als = cfg.als
    return FetchLimits(allowed_schemes=tuple(als.allowed_schemes), max_bytes=als.max_tile_bytes, retries=als.retries,
                       s3_endpoint_url=als.s3_endpoint_url, min_bytes_per_s=als.min_download_bytes_per_s,
                       local_roots=tuple(city_local_roots(cfg)))
