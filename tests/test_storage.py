"""Publishing: local folder and a moto S3 server; interrupted and resumed; immutability; verify from S3."""

from __future__ import annotations

import json
import shutil
import socket

import pytest
from _release_scene import build_release

from agloc.errors import ReleaseError, SecurityError, StorageError
from agloc.release.storage import LocalBackend, S3Backend, open_target, publish, publish_to, s3_client
from agloc.release.storage import verify as verify_s3
from agloc.release.tree import MANIFEST, verify_release


@pytest.fixture
def release(tiny_release, tmp_path):
    dst = tmp_path / "src" / tiny_release.name
    shutil.copytree(tiny_release, dst)
    return dst


def _n_objects(release) -> int:
    return (release / MANIFEST).read_text().count("\n") + 1  # the files and the manifest itself


# ----------------------------------------------------------------------------------------------
# Local folder


def test_local_publish_verify_and_immutability(release, tmp_path):
    target = tmp_path / "target"
    rep = publish(release, str(target))
    assert rep.uploaded == _n_objects(release) and not rep.already_published
    assert verify_release(target / "agloc-1.0.0").ok
    assert verify_release(target).path.endswith("agloc-1.0.0")  # a target folder: follows latest.json
    assert json.loads((target / "latest.json").read_text())["version"] == "1.0.0"
    assert not (target / "_staging").exists()
    again = publish(release, str(target))  # byte-identical: allowed, nothing uploaded
    assert again.already_published and again.uploaded == 0
    (release / "testcity" / "loop1" / "times.txt").write_text(
        (release / "testcity" / "loop1" / "times.txt").read_text())  # same bytes: still identical
    # different bytes under the same version: refused
    changed = tmp_path / "changed"
    build_release(changed, seed=99)
    with pytest.raises(ReleaseError, match="already published with different content"):
        publish(changed / "agloc-1.0.0", str(target))


def test_publish_refuses_a_target_inside_the_release(release):
    before = sorted(p.relative_to(release).as_posix() for p in release.rglob("*"))
    with pytest.raises(StorageError, match="lies inside the release folder"):
        publish(release, str(release / "pub"))
    assert sorted(p.relative_to(release).as_posix() for p in release.rglob("*")) == before
    assert verify_release(release).ok


def test_publish_refuses_an_unverified_release(release, tmp_path):
    (release / "testcity" / "loop1" / "poses.txt").write_text("garbage\n")
    with pytest.raises(ReleaseError, match="verification failed"):
        publish(release, str(tmp_path / "t"))


def test_unknown_scheme_refused():
    with pytest.raises(StorageError, match="unsupported target scheme"):
        open_target("ftp://host/x")


class _InterruptError(RuntimeError):
    pass


class _FailingLocal(LocalBackend):
    def __init__(self, root, fail_after):
        super().__init__(root)
        self.fail_after = fail_after
        self.puts = 0

    def put_file(self, local, key, sha256):
        if self.puts >= self.fail_after:
            raise _InterruptError("connection lost")
        self.puts += 1
        super().put_file(local, key, sha256)


def test_local_interrupted_publish_resumes(release, tmp_path):
    target = tmp_path / "target"
    with pytest.raises(_InterruptError):
        publish_to(_FailingLocal(target, 10), release)
    assert not (target / "agloc-1.0.0" / "release.json").exists() and not (target / "latest.json").exists()
    rep = publish_to(LocalBackend(target), release)
    assert rep.skipped == 10 and rep.uploaded == _n_objects(release) - 10
    assert verify_release(target / "agloc-1.0.0").ok


# ----------------------------------------------------------------------------------------------
# S3 (moto server on 127.0.0.1)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3_endpoint():
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # one line per request otherwise
    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    yield f"http://127.0.0.1:{port}"
    server.stop()


@pytest.fixture
def s3(s3_endpoint, monkeypatch):
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing-secret")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    client = s3_client(s3_endpoint)
    bucket = f"agloc-{_free_port()}"
    client.create_bucket(Bucket=bucket)
    return client, bucket, s3_endpoint


class _FailingS3(S3Backend):
    def __init__(self, *a, fail_after, **kw):
        super().__init__(*a, **kw)
        self.fail_after = fail_after
        self.puts = 0

    def put_file(self, local, key, sha256):
        if self.puts >= self.fail_after:
            raise _InterruptError("connection lost")
        self.puts += 1
        super().put_file(local, key, sha256)


class _CountingS3(S3Backend):
    puts = 0

    def put_file(self, local, key, sha256):
        self.puts += 1
        super().put_file(local, key, sha256)


def test_s3_interrupt_resume_verify_immutable(release, s3, tmp_path, caplog):
    import logging

    client, bucket, endpoint = s3
    caplog.set_level(logging.DEBUG, logger="agloc")
    url = f"s3://{bucket}/datasets"
    n = _n_objects(release)
    with pytest.raises(_InterruptError):
        publish_to(_FailingS3(bucket, "datasets", client, fail_after=12), release)
    keys = [o["Key"] for o in client.list_objects_v2(Bucket=bucket).get("Contents", [])]
    assert len(keys) == 12 and all(k.startswith("datasets/_staging/agloc-1.0.0/") for k in keys)

    resumed = _CountingS3(bucket, "datasets", client)
    rep = publish_to(resumed, release)
    assert rep.skipped == 12 and rep.uploaded == n - 12 and resumed.puts == n - 12  # verified objects kept
    keys = [o["Key"] for o in client.list_objects_v2(Bucket=bucket)["Contents"]]
    assert not [k for k in keys if "_staging" in k]
    assert "datasets/agloc-1.0.0/release.json" in keys and "datasets/latest.json" in keys
    head = client.head_object(Bucket=bucket, Key="datasets/agloc-1.0.0/MANIFEST.sha256")
    assert head["Metadata"]["sha256"]
    for key in keys:  # the secret key of the credential chain is nowhere in the bucket or the logs
        assert b"testing-secret" not in client.get_object(Bucket=bucket, Key=key)["Body"].read(), key
    assert "testing-secret" not in caplog.text and "published 1.0.0" in caplog.text

    # verify straight from S3: by version prefix and through latest.json
    assert verify_s3(f"{url}/agloc-1.0.0", endpoint_url=endpoint).ok
    rep_latest = verify_s3(url, endpoint_url=endpoint)
    assert rep_latest.ok and rep_latest.path.endswith("agloc-1.0.0")

    # byte-identical republish is allowed and uploads nothing
    again = _CountingS3(bucket, "datasets", client)
    assert publish_to(again, release).already_published and again.puts == 0
    # different bytes under the same version: refused
    changed = tmp_path / "changed"
    build_release(changed, seed=99)
    with pytest.raises(ReleaseError, match="immutable"):
        publish(changed / "agloc-1.0.0", url, endpoint_url=endpoint)

    # an altered object in the bucket is caught by verify
    client.put_object(Bucket=bucket, Key="datasets/agloc-1.0.0/testcity/loop1/times.txt", Body=b"1.0\n")
    rep = verify_s3(f"{url}/agloc-1.0.0", endpoint_url=endpoint)
    assert any("times.txt: sha256" in p for p in rep.problems)


def test_s3_hostile_manifest_refused_before_download(s3, tmp_path):
    client, bucket, endpoint = s3
    client.put_object(Bucket=bucket, Key="evil/MANIFEST.sha256", Body=f"{'0' * 64}  ../../etc/passwd\n".encode())
    client.put_object(Bucket=bucket, Key="evil/release.json", Body=b"{}")
    with pytest.raises(SecurityError, match="climbs out"):
        verify_s3(f"s3://{bucket}/evil", endpoint_url=endpoint)


def test_s3_bad_url_and_no_credentials_in_url():
    with pytest.raises(StorageError, match="credentials never go in the URL"):
        open_target("s3://AKIAX:secret@bucket/x")


def test_latest_never_moves_back(release, tmp_path):
    target = tmp_path / "target"
    publish(release, str(target))
    older = build_release(tmp_path / "older", version="0.9.0")
    rep = publish(older, str(target))
    assert not rep.latest_updated
    assert json.loads((target / "latest.json").read_text())["version"] == "1.0.0"
    assert verify_release(target / "agloc-0.9.0").ok and verify_release(target / "agloc-1.0.0").ok
