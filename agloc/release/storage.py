"""Publishing a release to a local folder or S3, atomically, resumably and immutably.

Layout under a target ``T`` (a folder, or ``s3://bucket/prefix``):

- ``T/_staging/agloc-<version>/...``: objects while a publish is in progress;
- ``T/agloc-<version>/...``: the published release; it exists once its ``release.json`` does;
- ``T/latest.json``: the pointer to the highest published version.

``publish`` verifies the release locally, uploads every manifest file to the staging prefix and
reads each one back to check its sha256 (the release's own manifest is the authority: S3 ETags
of multipart uploads are not content hashes), promotes them to the version prefix, then writes
``release.json`` and ``latest.json`` last. An interrupted publish resumes: staged objects whose
read-back hash matches are not uploaded again. A published version is immutable: publishing it
again is refused unless its manifest is byte-identical.

One publish of a version at a time: on a folder target an exclusive ``flock`` on
``T/_staging/agloc-<version>.lock`` (released by the kernel if the process dies), on S3 a claim
object ``T/_staging/agloc-<version>.claim`` created with ``If-None-Match: *`` (a conditional write
AWS S3 and moto honour) and deleted when the publish ends. The publish that does not get it stops
at once with a ``StorageError`` saying so; ``release.json`` is written with ``If-None-Match`` too.
A missing bucket is an error that names ``--create-bucket`` (``create_bucket=True`` creates it,
and is a no-op when the bucket is already yours). Every boto3/S3 failure becomes one
``StorageError`` line naming the bucket and key.

Credentials come from boto3's standard chain (environment, shared files, instance roles); agloc
never takes or stores them, and error messages pass through ``redact_text``.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import hashlib
import json
import logging
import os
import shutil
import socket
import stat
import tempfile
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Required, TypedDict

from agloc.errors import ReleaseError, SecurityError, StorageError
from agloc.io.atomic import atomic_path
from agloc.io.release_files import MAX_RELEASE_JSON_BYTES, load_release_json
from agloc.release.tree import (
    MANIFEST,
    MAX_MANIFEST_BYTES,
    RELEASE_JSON,
    VerifyReport,
    check_relpath,
    parse_manifest,
    redact_text,
    sha256_file,
    verify_local_as,
    verify_release,
)
from agloc.types import JsonObject

log = logging.getLogger(__name__)

STAGING = "_staging"
LATEST = "latest.json"
_MULTIPART_BYTES = 64 * 1024 * 1024


@dataclass
class ObjectInfo:
    """size in bytes; sha256 as recorded by agloc when it wrote the object (None if unknown)."""

    size: int
    sha256: str | None


class Backend(Protocol):
    """A storage target; keys are ``/``-separated and relative to the target's root."""

    url: str

    def head(self, key: str) -> ObjectInfo | None: ...
    def put_file(self, local: Path, key: str, sha256: str) -> None: ...
    def put_bytes(self, key: str, data: bytes, *, if_absent: bool = False) -> None: ...
    def read_bytes(self, key: str, limit: int) -> bytes | None: ...
    def sha256(self, key: str) -> str: ...
    def download(self, key: str, dest: Path) -> None: ...
    def promote(self, src: str, dst: str, sha256: str) -> None: ...
    def list(self, prefix: str) -> list[str]: ...
    def delete_prefix(self, prefix: str) -> None: ...
    def child(self, prefix: str) -> Backend: ...
    def prepare(self, *, create_bucket: bool = False) -> None: ...
    def exclusive(self, name: str) -> contextlib.AbstractContextManager[None]: ...


def _owner() -> JsonObject:
    """Who holds a publish lock or claim, for the message the other publish shows."""
    return {"host": socket.gethostname(), "pid": os.getpid(),
            "since": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}


def _busy(where: str, name: str, holder: JsonObject | None, how: str) -> StorageError:
    who = "" if not holder else (f" (host {holder.get('host', '?')}, pid {holder.get('pid', '?')}, since "
                                 f"{holder.get('since', '?')})")
    return StorageError(f"{where}: another publish of {name} holds this {how}{who}; it wins and this one "
                        "stops; run again when it has finished (an identical release then needs no upload)")


# ----------------------------------------------------------------------------------------------
# Local folder


class LocalBackend:
    """A folder; writes go to a temporary name and are renamed into place."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.url = str(self.root)

    def _path(self, key: str) -> Path:
        check_relpath(key, self.url, manifest_entry=False)
        p = self.root
        for part in key.split("/"):
            p = p / part
            if p.is_symlink():
                raise SecurityError(f"{p}: a symlink inside the publish target; refused")
        return p

    def head(self, key: str) -> ObjectInfo | None:
        p = self._path(key)
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            return None
        if not stat.S_ISREG(st.st_mode):
            raise StorageError(f"{p}: exists and is not a regular file")
        return ObjectInfo(st.st_size, None)

    def _write(self, p: Path, fill: Callable[[Any], None]) -> None:
        with atomic_path(p) as tmp, open(tmp, "wb") as fh:
            fill(fh)

    def put_file(self, local: Path, key: str, sha256: str) -> None:
        def fill(fh: Any) -> None:
            with open(local, "rb") as src:
                shutil.copyfileobj(src, fh, 1 << 20)

        self._write(self._path(key), fill)

    def put_bytes(self, key: str, data: bytes, *, if_absent: bool = False) -> None:
        p = self._path(key)
        if if_absent and p.exists():
            raise StorageError(f"{p}: already exists (another publish of this version?)")
        self._write(p, lambda fh: fh.write(data))

    def read_bytes(self, key: str, limit: int) -> bytes | None:
        info = self.head(key)
        if info is None:
            return None
        if info.size > limit:
            raise SecurityError(f"{self._path(key)}: {info.size} bytes exceeds the {limit}-byte limit")
        return self._path(key).read_bytes()

    def sha256(self, key: str) -> str:
        return sha256_file(self._path(key))[0]

    def download(self, key: str, dest: Path) -> None:
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(self._path(key), dest, follow_symlinks=False)

    def promote(self, src: str, dst: str, sha256: str) -> None:
        d = self._path(dst)
        d.parent.mkdir(parents=True, exist_ok=True)
        os.replace(self._path(src), d)

    def list(self, prefix: str) -> list[str]:
        base = self._path(prefix.rstrip("/")) if prefix else self.root
        if not base.is_dir():
            return []
        out = []
        for dirpath, _, files in os.walk(base, followlinks=False):
            for f in files:
                out.append((Path(dirpath) / f).relative_to(self.root).as_posix())
        return sorted(out)

    def delete_prefix(self, prefix: str) -> None:
        p = self._path(prefix.rstrip("/"))
        if p.is_dir():
            shutil.rmtree(p)
        parent = p.parent
        while parent != self.root and parent.is_dir() and not any(parent.iterdir()):
            parent.rmdir()
            parent = parent.parent

    def child(self, prefix: str) -> LocalBackend:
        return LocalBackend(self._path(prefix.rstrip("/")))

    def prepare(self, *, create_bucket: bool = False) -> None:
        """A folder target needs nothing up front (folders are created as objects are written)."""

    @contextlib.contextmanager
    def exclusive(self, name: str) -> Iterator[None]:
        """Hold ``_staging/<name>.lock`` (``flock``, not blocking) for one publish of ``name``.

        The lock file is unlinked by its holder when done, so a waiter may have locked an unlinked
        inode: after locking, the path must still name the locked file, else the lock is taken again.
        """
        path = self._path(f"{STAGING}/{name}.lock")
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        for _ in range(5):
            path.parent.mkdir(parents=True, exist_ok=True)
            try:
                fd = os.open(path, flags, 0o644)
            except FileNotFoundError:  # the staging folder was removed by a publish that just ended
                continue
            except OSError as exc:
                raise StorageError(f"{path}: cannot open the publish lock: {exc.strerror or exc}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = None
                with contextlib.suppress(OSError, ValueError):
                    holder = json.loads(os.pread(fd, 4096, 0).decode("utf-8") or "null")
                os.close(fd)
                raise _busy(str(path), name, holder if isinstance(holder, dict) else None, "lock") from None
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(path, follow_symlinks=False))
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, json.dumps(_owner()).encode(), 0)
                yield
            finally:
                path.unlink(missing_ok=True)
                with contextlib.suppress(OSError):  # not empty: other versions are staged there
                    path.parent.rmdir()
                os.close(fd)
            return
        raise StorageError(f"{path}: the publish lock kept changing hands; run again")


# ----------------------------------------------------------------------------------------------
# S3


def s3_client(endpoint_url: str | None = None, region: str | None = None) -> Any:
    """An S3 client with retries (``agloc.io.s3``: checksums only when required, credential chain)."""
    from agloc.io.s3 import s3_client as _make

    return _make(endpoint_url, region, max_attempts=8)


def parse_s3_url(url: str) -> tuple[str, str]:
    """``s3://bucket/prefix`` -> (bucket, prefix without leading or trailing '/')."""
    rest = url[len("s3://"):] if url.startswith("s3://") else None
    if not rest:
        raise StorageError(f"{url!r}: not an s3://bucket/prefix URL")
    bucket, _, prefix = rest.partition("/")
    if not bucket or "@" in bucket or ":" in bucket:
        raise StorageError(f"{redact_text(url)!r}: bad bucket name (credentials never go in the URL)")
    prefix = prefix.strip("/")
    if prefix:
        try:
            check_relpath(prefix, url, manifest_entry=False)
        except SecurityError as exc:  # the message quotes the prefix, which may hold a query
            raise SecurityError(redact_text(str(exc))) from None
    return bucket, prefix


class _PutObjectArgs(TypedDict, total=False):
    """The keyword arguments of boto3's ``put_object`` a publish sends (``IfNoneMatch="*"``: write only
    if absent, where the store supports the condition)."""

    Bucket: Required[str]
    Key: Required[str]
    Body: Required[bytes]
    Metadata: Required[dict[str, str]]
    IfNoneMatch: str


class _BucketLocation(TypedDict):
    LocationConstraint: str


class _CreateBucketArgs(TypedDict, total=False):
    """The keyword arguments of boto3's ``create_bucket`` (no location in us-east-1, which refuses one)."""

    Bucket: Required[str]
    CreateBucketConfiguration: _BucketLocation


class S3Backend:
    """An S3 bucket and prefix; objects carry their sha256 in the ``sha256`` user metadata."""

    def __init__(self, bucket: str, prefix: str, client: Any) -> None:
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.client = client
        self.url = f"s3://{bucket}/{self.prefix}".rstrip("/")

    @classmethod
    def from_url(cls, url: str, endpoint_url: str | None = None) -> S3Backend:
        bucket, prefix = parse_s3_url(url)
        return cls(bucket, prefix, s3_client(endpoint_url))

    def _key(self, key: str) -> str:
        check_relpath(key, self.url, manifest_entry=False)
        return f"{self.prefix}/{key}" if self.prefix else key

    def _err(self, exc: BaseException, what: str, key: str | None = None) -> StorageError:
        """One line naming the bucket and key for any boto3/botocore/s3transfer failure."""
        return s3_error(exc, self.bucket, self._key(key) if key else self.prefix, what)

    def _call(self, what: str, fn: Callable[..., Any], key: str | None = None, **kw: Any) -> Any:
        try:
            return fn(**kw)
        except _s3_errors() as exc:
            raise self._err(exc, what, key) from None

    def head(self, key: str) -> ObjectInfo | None:
        from botocore.exceptions import ClientError

        try:
            r = self.client.head_object(Bucket=self.bucket, Key=self._key(key))
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") in ("404", "NoSuchKey", "NotFound"):
                return None
            raise self._err(exc, "head", key) from None
        except _s3_errors() as exc:
            raise self._err(exc, "head", key) from None
        return ObjectInfo(int(r["ContentLength"]), (r.get("Metadata") or {}).get("sha256"))

    def put_file(self, local: Path, key: str, sha256: str) -> None:
        from boto3.s3.transfer import TransferConfig

        # multipart above 64 MiB, each part retried by botocore's standard retry mode
        tc = TransferConfig(multipart_threshold=_MULTIPART_BYTES, multipart_chunksize=_MULTIPART_BYTES)
        self._call("upload", self.client.upload_file, key, Filename=str(local), Bucket=self.bucket,
                   Key=self._key(key), ExtraArgs={"Metadata": {"sha256": sha256}}, Config=tc)

    def put_bytes(self, key: str, data: bytes, *, if_absent: bool = False) -> None:
        from botocore.exceptions import ClientError

        kw: _PutObjectArgs = {"Bucket": self.bucket, "Key": self._key(key), "Body": data,
                              "Metadata": {"sha256": hashlib.sha256(data).hexdigest()}}
        if if_absent:
            kw["IfNoneMatch"] = "*"  # conditional write where the store supports it
        try:
            self.client.put_object(**kw)
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") in ("PreconditionFailed", "412"):
                raise StorageError(f"{self.url}/{key}: already exists (another publish of this version?)") from None
            raise self._err(exc, "put", key) from None
        except _s3_errors() as exc:
            raise self._err(exc, "put", key) from None

    def read_bytes(self, key: str, limit: int) -> bytes | None:
        info = self.head(key)
        if info is None:
            return None
        if info.size > limit:
            raise SecurityError(f"{self.url}/{key}: {info.size} bytes exceeds the {limit}-byte limit")
        r = self._call("get", self.client.get_object, key, Bucket=self.bucket, Key=self._key(key))
        data = self._call("get", r["Body"].read, key, amt=limit + 1)
        if len(data) > limit:  # the object grew since the head request
            raise SecurityError(f"{self.url}/{key}: more than {limit} bytes")
        return data

    def sha256(self, key: str) -> str:
        r = self._call("get", self.client.get_object, key, Bucket=self.bucket, Key=self._key(key))
        h = hashlib.sha256()
        try:
            for chunk in r["Body"].iter_chunks(1 << 20):
                h.update(chunk)
        except _s3_errors() as exc:
            raise self._err(exc, "read", key) from None
        return h.hexdigest()

    def download(self, key: str, dest: Path) -> None:
        dest.parent.mkdir(parents=True, exist_ok=True)
        self._call("download", self.client.download_file, key, Bucket=self.bucket, Key=self._key(key),
                   Filename=str(dest))

    def promote(self, src: str, dst: str, sha256: str) -> None:
        self._call("copy", self.client.copy, src, CopySource={"Bucket": self.bucket, "Key": self._key(src)},
                   Bucket=self.bucket, Key=self._key(dst),
                   ExtraArgs={"Metadata": {"sha256": sha256}, "MetadataDirective": "REPLACE"})

    def list(self, prefix: str) -> list[str]:
        full = self._key(prefix.rstrip("/")) + "/" if prefix else (f"{self.prefix}/" if self.prefix else "")
        out = []
        pages = self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=full)
        try:
            for page in pages:
                for obj in page.get("Contents", []):
                    k = obj["Key"]
                    out.append(k[len(self.prefix) + 1:] if self.prefix else k)
        except _s3_errors() as exc:
            raise s3_error(exc, self.bucket, full, "list") from None
        return sorted(out)

    def delete_prefix(self, prefix: str) -> None:
        keys = self.list(prefix)
        for i in range(0, len(keys), 1000):
            batch = [{"Key": self._key(k)} for k in keys[i:i + 1000]]
            self._call("delete", self.client.delete_objects, prefix, Bucket=self.bucket,
                       Delete={"Objects": batch, "Quiet": True})

    def child(self, prefix: str) -> S3Backend:
        return S3Backend(self.bucket, self._key(prefix.rstrip("/")), self.client)

    def prepare(self, *, create_bucket: bool = False) -> None:
        """Check that the bucket exists and is reachable; create it when asked (a no-op if it is ours)."""
        from botocore.exceptions import ClientError

        try:
            self.client.head_bucket(Bucket=self.bucket)
            return
        except ClientError as exc:
            code = str(exc.response.get("Error", {}).get("Code", ""))
            if code not in ("404", "NoSuchBucket", "NotFound"):
                raise self._err(exc, "check bucket") from None
        except _s3_errors() as exc:
            raise self._err(exc, "check bucket") from None
        if not create_bucket:
            raise StorageError(f"s3://{self.bucket}: the bucket does not exist; create it, or publish with "
                               "--create-bucket (create_bucket=True)")
        region = self.client.meta.region_name
        kw: _CreateBucketArgs = {"Bucket": self.bucket}
        if region and region != "us-east-1":  # us-east-1 refuses an explicit LocationConstraint
            kw["CreateBucketConfiguration"] = {"LocationConstraint": region}
        try:
            self.client.create_bucket(**kw)
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") != "BucketAlreadyOwnedByYou":  # a concurrent create
                raise self._err(exc, "create bucket") from None
        except _s3_errors() as exc:
            raise self._err(exc, "create bucket") from None
        log.info("s3://%s: bucket created (region %s)", self.bucket, region or "default")

    @contextlib.contextmanager
    def exclusive(self, name: str) -> Iterator[None]:
        """Hold the claim object ``_staging/<name>.claim`` for one publish of ``name``.

        Created with ``If-None-Match: *``, so of two publishes exactly one gets it; read back, so a
        store that ignores the condition still cannot hand it to both unnoticed. Deleted at the end,
        whether the publish succeeded or raised; only a killed process leaves it behind (the message
        of the next publish says so and names the object).
        """
        from botocore.exceptions import ClientError

        key = f"{STAGING}/{name}.claim"
        body = json.dumps({**_owner(), "token": uuid.uuid4().hex}).encode()
        where = f"s3://{self.bucket}/{self._key(key)}"
        try:
            self.client.put_object(Bucket=self.bucket, Key=self._key(key), Body=body, IfNoneMatch="*")
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") not in ("PreconditionFailed", "412",
                                                                 "ConditionalRequestConflict", "409"):
                raise self._err(exc, "claim", key) from None
            raise self._claimed(where, name, key) from None
        except _s3_errors() as exc:
            raise self._err(exc, "claim", key) from None
        if self.read_bytes(key, 1 << 16) != body:
            raise self._claimed(where, name, key)
        try:
            yield
        finally:
            with contextlib.suppress(StorageError, *_s3_errors()):
                if self.read_bytes(key, 1 << 16) == body:
                    self.client.delete_object(Bucket=self.bucket, Key=self._key(key))

    def _claimed(self, where: str, name: str, key: str) -> StorageError:
        holder = None
        with contextlib.suppress(StorageError, ValueError, UnicodeDecodeError):
            raw = self.read_bytes(key, 1 << 16)
            holder = json.loads(raw.decode("utf-8")) if raw else None
        err = _busy(where, name, holder if isinstance(holder, dict) else None, "claim")
        return StorageError(f"{err} (if that publish was killed, delete {where} and run again)")


def _s3_errors() -> tuple[type[Exception], ...]:
    """The boto3, botocore and s3transfer exception bases, imported when an ``except`` needs them."""
    from boto3.exceptions import Boto3Error
    from botocore.exceptions import BotoCoreError, ClientError

    return (ClientError, BotoCoreError, Boto3Error)


def s3_error(exc: BaseException, bucket: str, key: str, what: str) -> StorageError:
    """One redacted line naming ``s3://bucket/key`` for a boto3, botocore or s3transfer failure.

    boto3's ``upload_file`` wraps the ``ClientError`` in an ``S3UploadFailedError`` whose text quotes
    the local file and the whole botocore message; the error code underneath is what a user acts on.
    """
    from botocore.exceptions import ClientError, NoCredentialsError

    where = f"s3://{bucket}/{key}".rstrip("/")
    client_error = next((e for e in (exc, exc.__cause__, exc.__context__) if isinstance(e, ClientError)), None)
    if isinstance(exc, NoCredentialsError):
        return StorageError(f"{where}: {what} failed: no AWS credentials found; provide them through the standard "
                            "AWS chain (environment, ~/.aws profile, instance role)")
    if client_error is not None:
        err = client_error.response.get("Error", {})
        code = str(err.get("Code") or client_error.response.get("ResponseMetadata", {}).get("HTTPStatusCode", "?"))
        message = str(err.get("Message") or "").strip()
        if code == "NoSuchBucket":
            return StorageError(f"s3://{bucket}: the bucket does not exist ({what} {key or '/'}); create it, or "
                                "publish with --create-bucket")
        hint = ("; check the credentials of the AWS chain and the bucket policy"
                if code in ("AccessDenied", "403", "Forbidden", "AllAccessDisabled") else "")
        text = f"{where}: {what} failed: {code}" + (f" ({message})" if message else "") + hint
    else:
        text = f"{where}: {what} failed: {type(exc).__name__}: {exc}"
    return StorageError(redact_text(" ".join(text.split())))


TARGETS: dict[str, Callable[[str, str | None], Backend]] = {
    "s3": lambda url, endpoint: S3Backend.from_url(url, endpoint),
    "file": lambda url, endpoint: LocalBackend(Path(url[len("file://"):] if url.startswith("file://") else url)),
}
"""Storage backends by URL scheme; a plain path is a ``file`` target."""


def open_target(target: str, endpoint_url: str | None = None) -> Backend:
    """The backend of ``s3://bucket/prefix``, ``file:///path`` or a plain folder path.

    An endpoint URL with user-info or a query is refused: credentials come from the AWS
    chain, and a URL holding them would be stored verbatim wherever it is a run parameter.
    """
    from agloc.redact import refuse_url_credentials

    refuse_url_credentials(endpoint_url, "endpoint url")  # an s3:// target: parse_s3_url refuses user-info
    scheme = target.split("://", 1)[0] if "://" in target else "file"
    if scheme not in TARGETS:
        raise StorageError(f"{redact_text(target)!r}: unsupported target scheme {scheme!r}; "
                           f"use one of {', '.join(sorted(TARGETS))} or a folder path")
    return TARGETS[scheme](target, endpoint_url)


# ----------------------------------------------------------------------------------------------
# Publishing


@dataclass
class PublishReport:
    """What ``publish`` did: objects uploaded, found already verified, promoted; the final URL."""

    target: str
    version: str
    url: str
    uploaded: int = 0
    skipped: int = 0
    promoted: int = 0
    bytes_uploaded: int = 0
    already_published: bool = False
    latest_updated: bool = False

    def to_dict(self) -> JsonObject:
        return dict(self.__dict__)


def _semver_key(v: str) -> tuple[int, ...]:
    return tuple(int(x) for x in v.split("."))


def publish(release_dir: Path, target: str, *, endpoint_url: str | None = None,
            create_bucket: bool = False) -> PublishReport:
    """Publish a verified release folder to a folder or ``s3://bucket/prefix`` (layout in the module doc).

    create_bucket: create a missing S3 bucket (a no-op when it exists and is yours); without it a
    missing bucket is a ``StorageError`` naming ``--create-bucket``.
    """
    return publish_to(open_target(target, endpoint_url), Path(release_dir), create_bucket=create_bucket)


def publish_to(backend: Backend, release_dir: Path, *, create_bucket: bool = False) -> PublishReport:
    """``publish`` on an opened backend (tests wrap a backend to interrupt a publish)."""
    root = Path(release_dir)
    if isinstance(backend, LocalBackend):
        # a target inside the release would become files the manifest does not list (the release then
        # fails verify); a release inside the target's own version folder would be overwritten by its copy
        tgt, rel = backend.root.resolve(), root.resolve()
        if tgt == rel or tgt.is_relative_to(rel):
            raise StorageError(f"{backend.url}: the publish target lies inside the release folder {root}; "
                               "publish to a folder outside it")
        if rel.is_relative_to(tgt / STAGING):
            raise StorageError(f"{root}: the release folder lies inside the staging area of the publish target "
                               f"{backend.url}; publish from the build folder")
    verify_release(root).raise_if_failed()
    manifest_bytes = (root / MANIFEST).read_bytes()
    release_bytes = (root / RELEASE_JSON).read_bytes()
    version = load_release_json(release_bytes, str(root / RELEASE_JSON))["version"]
    backend.prepare(create_bucket=create_bucket)
    with backend.exclusive(f"agloc-{version}"):
        return _publish_locked(backend, root, version, manifest_bytes, release_bytes)


def _publish_locked(backend: Backend, root: Path, version: str, manifest_bytes: bytes,
                    release_bytes: bytes) -> PublishReport:
    """The publish itself, run while this process alone holds the version's lock or claim."""
    final = f"agloc-{version}"
    staging = f"{STAGING}/agloc-{version}"
    rep = PublishReport(target=backend.url, version=version, url=f"{backend.url.rstrip('/')}/{final}")

    remote_manifest = backend.read_bytes(f"{final}/{MANIFEST}", MAX_MANIFEST_BYTES)
    if backend.head(f"{final}/{RELEASE_JSON}") is not None:
        if remote_manifest != manifest_bytes:
            raise ReleaseError(f"{rep.url}: version {version} is already published with different content; "
                               "a published version is immutable, publish this one as a new version")
        rep.already_published = True
        rep.latest_updated = _update_latest(backend, version, release_bytes, manifest_bytes)
        log.info("%s: version %s already published, byte-identical; nothing uploaded", backend.url, version)
        return rep
    if remote_manifest is not None and remote_manifest != manifest_bytes:
        raise ReleaseError(f"{rep.url}: an unfinished publish of version {version} with a different manifest is "
                           f"in the way; remove {rep.url} or publish as a new version")

    files = [(sha, rel, root / rel) for sha, rel in parse_manifest(manifest_bytes, str(root / MANIFEST))]
    files.append((hashlib.sha256(manifest_bytes).hexdigest(), MANIFEST, root / MANIFEST))
    to_promote = []
    for sha, rel, local in files:
        size = local.stat().st_size
        done = backend.head(f"{final}/{rel}")
        if done is not None and done.size == size and done.sha256 in (sha, None) \
                and backend.sha256(f"{final}/{rel}") == sha:
            rep.skipped += 1  # promoted by an interrupted run
            continue
        key = f"{staging}/{rel}"
        have = backend.head(key)
        if have is not None and have.size == size and have.sha256 in (sha, None) and backend.sha256(key) == sha:
            rep.skipped += 1
        else:
            for attempt in (1, 2):
                backend.put_file(local, key, sha)
                rep.uploaded += 1
                rep.bytes_uploaded += size
                if backend.sha256(key) == sha:
                    break
                if attempt == 2:
                    raise StorageError(f"{backend.url}/{key}: read-back sha256 differs from the manifest after "
                                       "two uploads; the store is corrupting data")
        to_promote.append((sha, rel, size))
    # every object is staged and verified: promote, then release.json and latest.json last
    for sha, rel, size in to_promote:
        backend.promote(f"{staging}/{rel}", f"{final}/{rel}", sha)
        info = backend.head(f"{final}/{rel}")
        if info is None or info.size != size or info.sha256 not in (sha, None):
            raise StorageError(f"{rep.url}/{rel}: promoted object does not match its staged copy")
        rep.promoted += 1
    backend.put_bytes(f"{final}/{RELEASE_JSON}", release_bytes, if_absent=True)
    if backend.read_bytes(f"{final}/{RELEASE_JSON}", MAX_RELEASE_JSON_BYTES) != release_bytes:
        raise StorageError(f"{rep.url}/{RELEASE_JSON}: read-back differs from what was written")
    rep.latest_updated = _update_latest(backend, version, release_bytes, manifest_bytes)
    backend.delete_prefix(staging)
    log.info("%s: published %s (%d uploaded, %d already verified)", backend.url, version, rep.uploaded, rep.skipped)
    return rep


def _update_latest(backend: Backend, version: str, release_bytes: bytes, manifest_bytes: bytes) -> bool:
    """Point ``latest.json`` at ``version`` unless it already points at a higher one."""
    cur = backend.read_bytes(LATEST, 1 << 20)
    if cur is not None:
        try:
            cur_v = json.loads(cur.decode("utf-8"))["version"]
            if _semver_key(cur_v) > _semver_key(version):
                return False
        except (ValueError, KeyError, TypeError, AttributeError):
            log.warning("%s/%s is not a valid pointer; rewriting it", backend.url, LATEST)
    doc = {"version": version, "path": f"agloc-{version}/",
           "release_json_sha256": hashlib.sha256(release_bytes).hexdigest(),
           "manifest_sha256": hashlib.sha256(manifest_bytes).hexdigest()}
    data = (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode()
    if cur == data:
        return False
    backend.put_bytes(LATEST, data)
    if backend.read_bytes(LATEST, 1 << 20) != data:
        raise StorageError(f"{backend.url}/{LATEST}: read-back differs from what was written")
    return True


def fetch_release(url: str, dest: Path, *, endpoint_url: str | None = None) -> tuple[str, list[str]]:
    """Download a published release into ``dest`` for verification; returns (its URL, unlisted objects).

    ``url`` is a release prefix (holding ``release.json``) or a target prefix holding ``latest.json``.
    The manifest is checked for hostile paths before anything else is downloaded, and objects are
    written only to paths derived from checked manifest entries.
    """
    backend = open_target(url, endpoint_url)
    if backend.head(RELEASE_JSON) is None and backend.head(MANIFEST) is None:
        latest = backend.read_bytes(LATEST, 1 << 20)
        if latest is None:
            raise ReleaseError(f"{url}: neither a release (no {RELEASE_JSON}) nor a target (no {LATEST})")
        try:
            v = json.loads(latest.decode("utf-8"))["version"]
        except (ValueError, KeyError, TypeError, AttributeError):
            raise ReleaseError(f"{url}/{LATEST}: not a valid pointer") from None
        if not isinstance(v, str) or not all(x.isdigit() for x in v.split(".")) or v.count(".") != 2:
            raise ReleaseError(f"{url}/{LATEST}: version {str(v)[:40]!r} is not MAJOR.MINOR.PATCH")
        backend = backend.child(f"agloc-{v}")
    manifest = backend.read_bytes(MANIFEST, MAX_MANIFEST_BYTES)
    if manifest is None:
        raise ReleaseError(f"{backend.url}: {MANIFEST} is missing")
    entries = parse_manifest(manifest, f"{backend.url}/{MANIFEST}")
    dest = Path(dest)
    (dest / MANIFEST).write_bytes(manifest)
    rj = backend.read_bytes(RELEASE_JSON, MAX_RELEASE_JSON_BYTES)
    if rj is not None:
        (dest / RELEASE_JSON).write_bytes(rj)
    listed = {rel for _, rel in entries}
    for _, rel in entries:
        if backend.head(rel) is not None:
            backend.download(rel, dest.joinpath(*rel.split("/")))
    extra = [k for k in backend.list("") if k not in listed and k not in (MANIFEST, RELEASE_JSON)]
    return backend.url, extra


def verify(target: str | Path, *, endpoint_url: str | None = None) -> VerifyReport:
    """Check a release folder, a publish target folder, or ``s3://bucket/prefix`` (a release, or a prefix
    with ``latest.json``): an S3 release is fetched to a temporary folder, verified object by object
    against its manifest, and objects the manifest does not list are problems."""

    text = str(target)
    if not text.startswith("s3://"):
        return verify_release(text)
    with tempfile.TemporaryDirectory(prefix="agloc-verify-") as tmp:
        url, extra = fetch_release(text, Path(tmp), endpoint_url=endpoint_url)
        report = verify_local_as(Path(tmp), shown=url)
        report.problems.extend(f"{url}: object {k} is not in the manifest" for k in extra)
        return report
