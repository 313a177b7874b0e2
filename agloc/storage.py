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

Credentials come from boto3's standard chain (environment, shared files, instance roles); agloc
never takes or stores them, and error messages pass through ``redact_text``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import stat
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from agloc.errors import ReleaseError, SecurityError, StorageError
from agloc.release import (
    MANIFEST,
    MAX_MANIFEST_BYTES,
    MAX_RELEASE_JSON_BYTES,
    RELEASE_JSON,
    check_relpath,
    load_release_json,
    parse_manifest,
    redact_text,
    sha256_file,
    verify_release,
)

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
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=p.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                fill(fh)
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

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


# ----------------------------------------------------------------------------------------------
# S3


def s3_client(endpoint_url: str | None = None, region: str | None = None) -> Any:
    """An S3 client with retries (``agloc.s3``: checksums only when required, credential chain)."""
    from agloc.s3 import s3_client as _make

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
        check_relpath(prefix, url, manifest_entry=False)
    return bucket, prefix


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

    def _err(self, exc: Exception, what: str) -> StorageError:
        return StorageError(redact_text(f"{self.url}: {what} failed: {exc}"))

    def _call(self, what: str, fn: Callable[..., Any], **kw: Any) -> Any:
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            return fn(**kw)
        except (ClientError, BotoCoreError) as exc:
            raise self._err(exc, what) from None

    def head(self, key: str) -> ObjectInfo | None:
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            r = self.client.head_object(Bucket=self.bucket, Key=self._key(key))
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") in ("404", "NoSuchKey", "NotFound"):
                return None
            raise self._err(exc, f"head {key}") from None
        except BotoCoreError as exc:
            raise self._err(exc, f"head {key}") from None
        return ObjectInfo(int(r["ContentLength"]), (r.get("Metadata") or {}).get("sha256"))

    def put_file(self, local: Path, key: str, sha256: str) -> None:
        from boto3.s3.transfer import TransferConfig

        # multipart above 64 MiB, each part retried by botocore's standard retry mode
        tc = TransferConfig(multipart_threshold=_MULTIPART_BYTES, multipart_chunksize=_MULTIPART_BYTES)
        self._call(f"upload {key}", self.client.upload_file, Filename=str(local), Bucket=self.bucket,
                   Key=self._key(key), ExtraArgs={"Metadata": {"sha256": sha256}}, Config=tc)

    def put_bytes(self, key: str, data: bytes, *, if_absent: bool = False) -> None:
        from botocore.exceptions import ClientError

        kw: dict[str, Any] = {"Bucket": self.bucket, "Key": self._key(key), "Body": data,
                              "Metadata": {"sha256": hashlib.sha256(data).hexdigest()}}
        if if_absent:
            kw["IfNoneMatch"] = "*"  # conditional write where the store supports it
        try:
            self.client.put_object(**kw)
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") in ("PreconditionFailed", "412"):
                raise StorageError(f"{self.url}/{key}: already exists (another publish of this version?)") from None
            raise self._err(exc, f"put {key}") from None

    def read_bytes(self, key: str, limit: int) -> bytes | None:
        info = self.head(key)
        if info is None:
            return None
        if info.size > limit:
            raise SecurityError(f"{self.url}/{key}: {info.size} bytes exceeds the {limit}-byte limit")
        r = self._call(f"get {key}", self.client.get_object, Bucket=self.bucket, Key=self._key(key))
        data = r["Body"].read(limit + 1)
        if len(data) > limit:  # the object grew since the head request
            raise SecurityError(f"{self.url}/{key}: more than {limit} bytes")
        return data

    def sha256(self, key: str) -> str:
        r = self._call(f"get {key}", self.client.get_object, Bucket=self.bucket, Key=self._key(key))
        h = hashlib.sha256()
        for chunk in r["Body"].iter_chunks(1 << 20):
            h.update(chunk)
        return h.hexdigest()

    def download(self, key: str, dest: Path) -> None:
        dest.parent.mkdir(parents=True, exist_ok=True)
        self._call(f"download {key}", self.client.download_file, Bucket=self.bucket, Key=self._key(key),
                   Filename=str(dest))

    def promote(self, src: str, dst: str, sha256: str) -> None:
        self._call(f"copy {src}", self.client.copy, CopySource={"Bucket": self.bucket, "Key": self._key(src)},
                   Bucket=self.bucket, Key=self._key(dst),
                   ExtraArgs={"Metadata": {"sha256": sha256}, "MetadataDirective": "REPLACE"})

    def list(self, prefix: str) -> list[str]:
        full = self._key(prefix.rstrip("/")) + "/" if prefix else (f"{self.prefix}/" if self.prefix else "")
        out = []
        pages = self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=full)
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            for page in pages:
                for obj in page.get("Contents", []):
                    k = obj["Key"]
                    out.append(k[len(self.prefix) + 1:] if self.prefix else k)
        except (ClientError, BotoCoreError) as exc:
            raise self._err(exc, f"list {prefix}") from None
        return sorted(out)

    def delete_prefix(self, prefix: str) -> None:
        keys = self.list(prefix)
        for i in range(0, len(keys), 1000):
            batch = [{"Key": self._key(k)} for k in keys[i:i + 1000]]
            self._call("delete staging", self.client.delete_objects, Bucket=self.bucket,
                       Delete={"Objects": batch, "Quiet": True})

    def child(self, prefix: str) -> S3Backend:
        return S3Backend(self.bucket, self._key(prefix.rstrip("/")), self.client)


TARGETS: dict[str, Callable[[str, str | None], Backend]] = {
    "s3": lambda url, endpoint: S3Backend.from_url(url, endpoint),
    "file": lambda url, endpoint: LocalBackend(Path(url[len("file://"):] if url.startswith("file://") else url)),
}
"""Storage backends by URL scheme; a plain path is a ``file`` target."""


def open_target(target: str, endpoint_url: str | None = None) -> Backend:
    """The backend of ``s3://bucket/prefix``, ``file:///path`` or a plain folder path."""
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

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _semver_key(v: str) -> tuple[int, ...]:
    return tuple(int(x) for x in v.split("."))


def publish(release_dir: Path, target: str, *, endpoint_url: str | None = None) -> PublishReport:
    """Publish a verified release folder to a folder or ``s3://bucket/prefix`` (layout in the module doc)."""
    return publish_to(open_target(target, endpoint_url), Path(release_dir))


def publish_to(backend: Backend, release_dir: Path) -> PublishReport:
    """``publish`` on an opened backend (tests wrap a backend to interrupt a publish)."""
    root = Path(release_dir)
    verify_release(root).raise_if_failed()
    manifest_bytes = (root / MANIFEST).read_bytes()
    release_bytes = (root / RELEASE_JSON).read_bytes()
    version = load_release_json(release_bytes, str(root / RELEASE_JSON))["version"]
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
