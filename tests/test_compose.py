"""The compose stack, checked statically (no Docker daemon here), and its bucket-init script on moto.

What is checked: no MinIO, every image pinned to a release (Prefect's to the installed version),
restart policies and healthchecks on long-running services, the worker waiting for healthy
dependencies and a completed bucket-init, every ``${VAR}`` defined by docker/env.example, and the
bucket that init creates being the one the deployments publish to. ``docker compose config`` runs
as well where a compose plugin exists.
"""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker" / "compose.yaml"
ENV_EXAMPLE = ROOT / "docker" / "env.example"
DOCKERFILE = ROOT / "docker" / "Dockerfile"
ONE_SHOT = "service_completed_successfully"


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    doc = yaml.safe_load(COMPOSE.read_text())
    assert isinstance(doc, dict) and isinstance(doc.get("services"), dict), f"{COMPOSE}: no services"
    return doc


def _services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return compose["services"]


def _one_shots(compose: dict[str, Any]) -> set[str]:
    """Services some other service waits on to complete (init jobs)."""
    out = set()
    for svc in _services(compose).values():
        deps = svc.get("depends_on", {})
        if isinstance(deps, dict):
            out |= {name for name, d in deps.items() if d.get("condition") == ONE_SHOT}
    return out


def _project_version() -> str:
    m = re.search(r'^version = "([^"]+)"', (ROOT / "pyproject.toml").read_text(), re.M)
    assert m, "pyproject.toml has no version"
    return m.group(1)


def test_no_minio_anywhere() -> None:
    for path in (COMPOSE, ENV_EXAMPLE, DOCKERFILE):
        assert "minio" not in path.read_text().lower(), f"{path} still mentions MinIO"


def test_every_image_is_pinned_to_a_release(compose: dict[str, Any]) -> None:
    version = _project_version()
    for name, svc in _services(compose).items():
        image = svc.get("image")
        assert image, f"service {name}: no image (a built service still names its image:tag)"
        repo, _, tag = image.rpartition(":")
        assert repo and "/" not in tag, f"service {name}: image {image!r} has no tag"
        assert tag != "latest" and "latest" not in tag, f"service {name}: {image!r} floats"
        if repo == "agloc-worker":
            assert tag == version, f"service {name}: the worker image is tagged with pyproject's version {version}"
        else:
            # an exact release (16.13, 4.44, 3.9.8-python3.11), not a moving major like postgres:16
            assert re.match(r"^v?\d+\.\d+", tag), f"service {name}: {image!r} is not an exact version"


def test_prefect_image_matches_the_installed_prefect(compose: dict[str, Any]) -> None:
    import prefect

    py = re.search(r"^FROM python:(\d+\.\d+)", DOCKERFILE.read_text(), re.M)
    assert py, f"{DOCKERFILE}: base image is not python:X.Y"
    images = [s["image"] for s in _services(compose).values() if s["image"].startswith("prefecthq/prefect:")]
    assert images == [f"prefecthq/prefect:{prefect.__version__}-python{py.group(1)}"]


def test_long_running_services_restart_and_have_healthchecks(compose: dict[str, Any]) -> None:
    one_shots = _one_shots(compose)
    for name, svc in _services(compose).items():
        if name in one_shots:
            assert svc.get("restart") == "no", f"one-shot {name} must not restart"
            continue
        assert svc.get("restart") in ("unless-stopped", "always"), f"service {name}: no restart policy"
        hc = svc.get("healthcheck")
        assert hc and isinstance(hc.get("test"), list) and hc["test"][0] in ("CMD", "CMD-SHELL"), \
            f"service {name}: no healthcheck"
        assert not hc.get("disable"), f"service {name}: healthcheck disabled"


def test_dependencies_wait_for_health(compose: dict[str, Any]) -> None:
    services = _services(compose)
    for name, svc in services.items():
        deps = svc.get("depends_on", {})
        assert isinstance(deps, dict), f"service {name}: depends_on as a list waits for nothing"
        for dep, cond in deps.items():
            assert dep in services, f"service {name} depends on unknown {dep}"
            c = cond.get("condition")
            assert c in ("service_healthy", ONE_SHOT), f"{name} -> {dep}: condition {c!r}"
            if c == "service_healthy":
                assert "healthcheck" in services[dep], f"{name} waits for {dep} to be healthy; it has no check"
    worker = services["worker"]["depends_on"]
    assert worker["prefect-server"]["condition"] == "service_healthy"
    store = re.match(r"https?://([^:/]+)", services["worker"]["environment"]["AWS_ENDPOINT_URL_S3"])
    assert store and store.group(1) in services, "the worker's S3 endpoint is not a service of the stack"
    assert worker[store.group(1)]["condition"] == "service_healthy"
    assert any(worker.get(s, {}).get("condition") == ONE_SHOT for s in _one_shots(compose))


def test_bucket_init_creates_the_bucket_the_deployments_publish_to(compose: dict[str, Any]) -> None:
    services = _services(compose)
    inits = [n for n in _one_shots(compose) if "docker/ensure_bucket.py" in services[n].get("command", [])]
    assert inits, "no one-shot service runs docker/ensure_bucket.py"
    init = services[inits[0]]
    assert "COPY docker/ensure_bucket.py ./docker/ensure_bucket.py" in DOCKERFILE.read_text()
    assert init["image"] == services["worker"]["image"]
    bucket = init["environment"]["AGLOC_RELEASE_BUCKET"]
    published = set(re.findall(r"s3://([a-z0-9.-]+)", (ROOT / "deployments" / "prefect.yaml").read_text()))
    assert published <= {bucket}, f"deployments publish to {published}, bucket-init creates {bucket}"


def test_agloc_containers_share_store_and_checksum_settings(compose: dict[str, Any]) -> None:
    for name, svc in _services(compose).items():
        if not svc["image"].startswith("agloc-worker:"):
            continue
        env = svc.get("environment", {})
        assert env.get("AWS_REQUEST_CHECKSUM_CALCULATION") == "when_required", name
        assert env.get("AWS_RESPONSE_CHECKSUM_VALIDATION") == "when_required", name
        assert env.get("PREFECT_API_URL") == "http://prefect-server:4200/api", name
    assert "ENV AGLOC_HOME=/opt/agloc" in DOCKERFILE.read_text()
    assert re.search(r"^WORKDIR /opt/agloc$", DOCKERFILE.read_text(), re.M)


def test_env_example_defines_every_variable(compose: dict[str, Any]) -> None:
    used = set(re.findall(r"\$\{([A-Z_][A-Z0-9_]*)", COMPOSE.read_text()))
    defined = {line.split("=", 1)[0] for line in ENV_EXAMPLE.read_text().splitlines()
               if line and not line.startswith("#") and "=" in line}
    assert used, "compose.yaml takes no settings from docker/.env?"
    assert used <= defined, f"{ENV_EXAMPLE} lacks {sorted(used - defined)}"


def test_ports_bind_to_loopback(compose: dict[str, Any]) -> None:
    for name, svc in _services(compose).items():
        for p in svc.get("ports", []):
            assert str(p).startswith("127.0.0.1:"), f"service {name} publishes {p} beyond this host"


def _docker_compose_available() -> bool:
    if not shutil.which("docker"):
        return False
    return subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30).returncode == 0


@pytest.mark.skipif(not _docker_compose_available(), reason="no docker compose plugin on this machine")
def test_docker_compose_config_accepts_the_file(tmp_path: Path) -> None:
    # `config` needs no daemon: it parses, interpolates and validates against the compose schema
    r = subprocess.run(["docker", "compose", "-f", str(COMPOSE), "--env-file", str(ENV_EXAMPLE),
                        "--profile", "dask", "config", "--quiet"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


# -- docker/ensure_bucket.py against moto on 127.0.0.1 ---------------------------------------------

def _ensure_bucket_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("ensure_bucket", ROOT / "docker" / "ensure_bucket.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    sys.modules["ensure_bucket"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_ensure_bucket_creates_once_then_leaves_it(monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from moto.server import ThreadedMotoServer

    from agloc.io.s3 import s3_client

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing-secret")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    srv = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    srv.start()
    try:
        host, port = srv.get_host_and_port()
        monkeypatch.setenv("AWS_ENDPOINT_URL_S3", f"http://{host}:{port}")  # as compose sets it
        monkeypatch.setenv("AGLOC_RELEASE_BUCKET", "agloc-releases")
        # moto's buckets live in the process, not in the server: other tests' buckets may be there already
        before = {b["Name"] for b in s3_client(f"http://{host}:{port}").list_buckets()["Buckets"]}
        assert "agloc-releases" not in before
        eb = _ensure_bucket_module()
        assert eb.main([]) == 0
        assert "s3://agloc-releases created" in capsys.readouterr().out
        assert eb.main([]) == 0  # every `docker compose up` runs it again
        assert "already exists" in capsys.readouterr().out
        names = [b["Name"] for b in s3_client(f"http://{host}:{port}").list_buckets()["Buckets"]]
        assert sorted(set(names) - before) == ["agloc-releases"] and len(names) == len(before) + 1
        assert eb.ensure_bucket("other-bucket") is True
        assert eb.ensure_bucket("other-bucket") is False
    finally:
        srv.stop()


def test_the_worker_image_pins_every_python_package() -> None:
    """The image installs with docker/constraints.txt: each dependency of the extras it installs
    has an exact pin, Prefect's equal to the one installed here (and to the server image's)."""
    import tomllib

    import prefect

    text = DOCKERFILE.read_text()
    assert "-c docker/constraints.txt" in text and re.search(r"^FROM python:\d+\.\d+\.\d+-", text, re.M)
    pins = {}
    for line in (DOCKERFILE.parent / "constraints.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            name, _, version = line.partition("==")
            assert version, f"constraints.txt: {line!r} is not an exact pin"
            pins[re.sub(r"[-_.]+", "-", name).lower()] = version
    project = tomllib.loads((DOCKERFILE.parents[1] / "pyproject.toml").read_text())["project"]
    wanted = list(project["dependencies"])
    for extra in ("pipeline", "dask"):
        wanted += project["optional-dependencies"][extra]
    for req in wanted:
        name = re.sub(r"[-_.]+", "-", re.split(r"[\[<>=!~; ]", req, maxsplit=1)[0]).lower()
        assert name in pins, f"{req}: not pinned in docker/constraints.txt"
    assert pins["prefect"] == prefect.__version__
