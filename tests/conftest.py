"""Shared fixtures: seeded generators, the real-data folder, temporary work dirs."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

from agloc.runtime import configure_process

configure_process()  # as the command line and the flows do, before numpy loads

import numpy as np  # noqa: E402
import pytest  # noqa: E402

# The test Prefect server must not try to reach the internet (CI has no network beyond registries).
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session", autouse=True)
def _stop_temporary_prefect_servers() -> Iterator[None]:
    """Stop any temporary Prefect server a test started (a client call without an API URL) at the end
    of the session, while pytest's output is still open: Prefect's own atexit stop logs its
    "Stopping temporary server" to a closed stream and prints a logging traceback instead."""
    import sys

    yield
    server_module = sys.modules.get("prefect.server.api.server")
    if server_module is not None:
        for server in list(server_module.SubprocessASGIServer._instances.values()):
            server.stop()


@pytest.fixture(scope="session")
def realdata() -> Path:
    """``../shared/realdata`` beside the checkout; tests using it skip when it is absent."""
    if not REALDATA.is_dir():
        pytest.skip(f"real sensor data folder not found at {REALDATA}")
    return REALDATA


@pytest.fixture(scope="session")
def tiny_release(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The tiny release of ``_release_scene`` (three sequences, 63 images), built once for the session.

    Shared, so read only: a test that changes a release copies it first (``shutil.copytree``). At the
    end it must still verify: a test that wrote into it fails there, naming the file."""
    from _release_scene import build_release

    from agloc.release.tree import verify_release

    path = build_release(tmp_path_factory.mktemp("tiny-release"))
    yield path
    report = verify_release(path)
    assert report.ok, f"a test changed the shared tiny release {path}: {report.problems[:3]}"


@pytest.fixture(scope="session")
def release(tiny_release: Path) -> Path:
    """The shared tiny release (``tiny_release``) under the name the reader, split, benchmark and
    export tests use; a module that changes its release defines its own ``release``, a copy."""
    return tiny_release


@pytest.fixture(scope="session")
def prefect_harness() -> Iterator[str]:
    """One Prefect test server (SQLite in a temporary folder) for every test that needs one; returns
    its API URL. Starting one takes ~12 s on a quiet 2-core machine and a minute or more under
    load, so the suite starts it once, when a test first asks for it."""
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=180):
        yield str(PREFECT_API_URL.value())
