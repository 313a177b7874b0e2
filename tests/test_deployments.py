"""Deployments and containers: Docker does not run here, so the files are parsed and cross-checked."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def test_prefect_yaml_deployments_point_at_real_flows_and_cities() -> None:
    doc = yaml.safe_load((ROOT / "deployments" / "prefect.yaml").read_text())
    deps = doc["deployments"]
    names = {d["name"] for d in deps}
    assert {"synthetic-nightly", "hongkong-weekly", "sanfrancisco-weekly", "wuhan-weekly", "full-release"} <= names
    flows_src = ast.parse((ROOT / "flows" / "build.py").read_text())
    defined = {n.name for n in ast.walk(flows_src) if isinstance(n, ast.FunctionDef)}
    for d in deps:
        path, func = d["entrypoint"].split(":")
        assert (ROOT / path).is_file(), d["entrypoint"]
        assert func in defined, d["entrypoint"]
        assert d["work_pool"]["name"] == "agloc-process"
        params = d["parameters"]
        for cf in [params.get("city_file"), *params.get("city_files", [])]:
            if cf:
                assert (ROOT / cf).is_file(), cf
        for sched in d.get("schedules", []):
            assert len(sched["cron"].split()) == 5
    text = (ROOT / "deployments" / "prefect.yaml").read_text().lower()
    assert "secret_access_key" not in text and "password" not in text


def test_dockerfile_installs_what_setup_installs() -> None:
    docker = (ROOT / "docker" / "Dockerfile").read_text()
    setup = (ROOT / "scripts" / "setup").read_text()
    # one list of system packages, installed by the same script in both (tests/test_system_libs.py checks it)
    assert "scripts/system-libs" in docker and "system-libs" in setup
    assert re.search(r"pip install [^\n]*\.\[", docker), "the image installs the agloc package itself"
    for src in re.findall(r"^COPY (\S+)", docker, flags=re.M):
        assert (ROOT / src).exists(), f"Dockerfile copies missing {src}"
    for pkg in ("agloc", "flows", "tasks"):
        assert f"COPY {pkg} " in docker


def test_compose_references_existing_files_and_keeps_secrets_out() -> None:
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert {"postgres", "prefect-server", "seaweedfs", "bucket-init", "worker", "dask-scheduler", "dask-worker"} <= set(services)
    assert "postgresql" in services["prefect-server"]["environment"]["PREFECT_API_DATABASE_CONNECTION_URL"]
    build = services["worker"]["build"]
    assert (ROOT / "docker" / build["context"] / build["dockerfile"]).resolve().is_file()
    for svc in services.values():
        for vol in svc.get("volumes", []):
            src = vol.split(":")[0]
            if src.startswith("."):
                assert (ROOT / "docker" / src).resolve().exists(), vol
        for value in (svc.get("environment") or {}).values():
            assert "change-me" not in str(value)
    assert ".env" in (ROOT / ".gitignore").read_text()
    assert (ROOT / "docker" / "env.example").is_file()
    assert "PREFECT_SERVER_API_AUTH_STRING" in (ROOT / "docker" / "compose.yaml").read_text()
