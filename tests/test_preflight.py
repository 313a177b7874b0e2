"""A build checks its inputs before any work and fails in one line, leaving nothing behind."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from agloc.build.preflight import check_build, check_version, remove_partial_release
from agloc.errors import AglocError, ConfigError, ReleaseError

ROOT = Path(__file__).resolve().parents[1]


def _agloc(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "agloc.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


@pytest.mark.parametrize("bad", ["notaversion", "1.2", "1.2.3.4", "v1.2.3", ""])
def test_version_must_be_semver(bad: str) -> None:
    with pytest.raises(ReleaseError, match="MAJOR.MINOR.PATCH"):
        check_version(bad)
    assert check_version("0.2.10") == "0.2.10"


def test_cli_bad_version_is_one_line_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "releases"
    res = _agloc("build", str(ROOT / "cities" / "synthetic.yaml"), "--out", str(out), "--version", "notaversion",
                 "--work", str(tmp_path / "work"))
    assert res.returncode == 1
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert lines == ["agloc: error: release version 'notaversion' is not MAJOR.MINOR.PATCH (e.g. 0.2.0)"]
    assert "Traceback" not in res.stdout + res.stderr
    assert not out.exists() and not (tmp_path / "work").exists()


def _city_copy(tmp_path: Path, **changes: object) -> Path:
    doc = yaml.safe_load((ROOT / "cities" / "synthetic.yaml").read_text())
    doc.update(changes)
    f = tmp_path / "city.yaml"
    f.write_text(yaml.safe_dump(doc, sort_keys=False))
    return f


def test_missing_tile_index_is_named(tmp_path: Path) -> None:
    city = _city_copy(tmp_path)
    with pytest.raises(AglocError, match=r"index\.geojson"):
        check_build([city], out_root=tmp_path / "out", version="0.1.0", work_root=tmp_path / "work")
    res = _agloc("build", str(city), "--out", str(tmp_path / "out"), "--work", str(tmp_path / "work"))
    # the copy's bag is missing too: both named in one message, one line each, no traceback
    assert res.returncode == 1 and res.stderr.startswith("agloc: error: 2 inputs of the build are not usable:")
    assert res.stderr.count("\n") == 3 and "index.geojson" in res.stderr and "seq01.bag: bag of" in res.stderr


def test_missing_bag_is_named(tmp_path: Path) -> None:
    index = tmp_path / "index.geojson"
    index.write_text('{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": '
                     '{"id": "t1", "url": "t1.laz"}, "geometry": {"type": "Polygon", "coordinates": '
                     '[[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]]}}]}')
    doc = yaml.safe_load((ROOT / "cities" / "synthetic.yaml").read_text())
    doc["als"]["tile_index"] = str(index)
    doc["sequences"] = [{"name": "seq01", "bag": "nowhere/seq01.bag", "split": "eval"}]
    city = tmp_path / "city.yaml"
    city.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(ConfigError, match=r"nowhere/seq01\.bag: bag of city 'synthetic', sequence 'seq01' not found"):
        check_build([city], out_root=tmp_path / "out", version="0.1.0", work_root=tmp_path / "work")
    # the same plan without the input checks passes: the folders and version are fine
    plan = check_build([city], out_root=tmp_path / "out", version="0.1.0", work_root=tmp_path / "work",
                       check_inputs=False)
    assert plan.release_dir == (tmp_path / "out" / "agloc-0.1.0").resolve()


def test_every_missing_input_is_named_in_one_message(tmp_path: Path) -> None:
    doc = yaml.safe_load((ROOT / "cities" / "synthetic.yaml").read_text())
    doc["als"]["tile_index"] = "no/index.geojson"
    doc["sequences"] = [{"name": n, "bag": f"nowhere/{n}.bag", "split": "train"} for n in ("seq01", "seq02")]
    city = tmp_path / "city.yaml"
    city.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(AglocError) as err:
        check_build([city], out_root=tmp_path / "out", version="0.1.0", work_root=tmp_path / "work")
    msg = str(err.value)
    assert msg.startswith("3 inputs of the build are not usable:")
    assert "index.geojson" in msg and "nowhere/seq01.bag: bag of" in msg and "nowhere/seq02.bag: bag of" in msg


def test_existing_release_and_unwritable_folders(tmp_path: Path) -> None:
    city = _city_copy(tmp_path)
    rel = tmp_path / "out" / "agloc-0.1.0"
    rel.mkdir(parents=True)
    (rel / "release.json").write_text("{}")
    with pytest.raises(ReleaseError, match="immutable"):
        check_build([city], out_root=tmp_path / "out", version="0.1.0", work_root=tmp_path / "w", check_inputs=False)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ConfigError, match="is not a folder"):
        check_build([city], out_root=blocker / "sub", version="0.1.0", work_root=tmp_path / "w", check_inputs=False)
    with pytest.raises(ConfigError, match="more than once"):
        check_build([city, city], out_root=tmp_path / "o", version="0.1.0", work_root=tmp_path / "w",
                    check_inputs=False)
    with pytest.raises(ConfigError, match="truth folder"):
        check_build([city], out_root=tmp_path / "o", version="0.1.0", work_root=tmp_path / "w",
                    truth_dirs={"synthetic": str(tmp_path / "nope")}, check_inputs=False)


def test_work_and_publish_folders_inside_the_release_and_unknown_schemes(tmp_path: Path) -> None:
    city = _city_copy(tmp_path)
    kw = {"out_root": tmp_path / "o", "version": "0.1.0", "check_inputs": False}
    with pytest.raises(ConfigError, match="--work .*: lies inside the release folder"):
        check_build([city], work_root=tmp_path / "o" / "agloc-0.1.0" / "work", **kw)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="--publish .*: lies inside the release folder"):
        check_build([city], work_root=tmp_path / "w", publish_to=str(tmp_path / "o" / "agloc-0.1.0" / "pub"),
                    **kw)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="unsupported scheme 'ftp'"):
        check_build([city], work_root=tmp_path / "w", publish_to="ftp://host/releases", **kw)  # type: ignore[arg-type]
    for ok in (str(tmp_path / "pub"), "s3://bucket/releases", f"file://{tmp_path}/pub"):
        check_build([city], work_root=tmp_path / "w", publish_to=ok, **kw)  # type: ignore[arg-type]
    assert not (tmp_path / "o").exists()
    truth = tmp_path / "truth" / "seq01"
    truth.mkdir(parents=True)
    import os

    os.mkfifo(truth / "T_map_lidar.tum")
    with pytest.raises(ConfigError, match="T_map_lidar.tum: a FIFO"):
        check_build([city], work_root=tmp_path / "w", truth_dirs={"synthetic": str(tmp_path / "truth")},
                    **kw)  # type: ignore[arg-type]


def test_partial_release_removed_only_when_this_build_made_it(tmp_path: Path) -> None:
    made = tmp_path / "agloc-0.1.0"
    (made / "synthetic" / "seq01").mkdir(parents=True)
    remove_partial_release(made, existed_before=True)
    assert made.exists()
    remove_partial_release(made, existed_before=False)
    assert not made.exists()
    done = tmp_path / "agloc-0.2.0"
    done.mkdir()
    (done / "release.json").write_text("{}")
    remove_partial_release(done, existed_before=False)
    assert done.exists(), "a finished release is never removed"


def test_unreachable_server_is_one_clear_error() -> None:
    from flows.local import check_remote_server

    with pytest.raises(AglocError, match=r"cannot reach the Prefect server at PREFECT_API_URL=http://127\.0\.0\.1:9/api"):
        check_remote_server("http://127.0.0.1:9/api", wait_s=0.5)


def test_an_early_server_goes_when_the_api_url_comes_from_a_profile(monkeypatch: pytest.MonkeyPatch) -> None:
    """``agloc build`` launches the temporary server before Prefect is imported, when no
    ``PREFECT_API_URL`` is in the environment; a URL that Prefect then finds in the user's profile
    wins, and the launched process is ended, not left running beside the configured server."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    import flows.local as local

    early = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    checked: list[str] = []
    monkeypatch.setattr(local, "check_remote_server", lambda url, wait_s=15.0: checked.append(url))
    monkeypatch.setattr(local, "_EARLY", {"process": early, "port": 8999})
    try:
        with temporary_settings({PREFECT_API_URL: "http://127.0.0.1:4200/api"}):
            assert local.ensure_server() == "http://127.0.0.1:4200/api"
        assert checked == ["http://127.0.0.1:4200/api"]
        assert early.poll() is not None, "the early server's process still runs"
        assert local._EARLY == {}
    finally:
        early.kill()
        early.wait()


def test_temporary_server_gets_a_second_try(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from prefect.server.api import server as srv
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from flows.local import ensure_server

    calls: list[int | None] = []

    def start(self: object, timeout: int | None = None) -> None:
        calls.append(timeout)
        if len(calls) == 1:
            raise RuntimeError("Timed out while attempting to connect to ephemeral Prefect API server.")

    # Prefect keeps one server per port, the default (None) key included, which the suite's own test
    # server (conftest.prefect_harness) holds: without a registry of its own here, ensure_server would
    # get that instance and kill its process after the first failed start, and every later test using
    # the harness would find no server
    monkeypatch.setattr(srv.SubprocessASGIServer, "_instances", {})
    monkeypatch.setattr(srv.SubprocessASGIServer, "start", start)
    monkeypatch.setenv("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "7")
    with temporary_settings(restore_defaults={PREFECT_API_URL}):
        ensure_server()
        assert calls == [7, 7]
        assert "trying once more" in capsys.readouterr().err
        calls.clear()
        monkeypatch.setattr(srv.SubprocessASGIServer, "start", lambda self, timeout=None: (_ for _ in ()).throw(
            RuntimeError("Timed out while attempting to connect")))
        with pytest.raises(AglocError, match="did not answer within 7 s, twice"):
            ensure_server()


def test_an_early_server_that_does_not_answer_is_the_first_of_the_two_tries(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """A launched-early server that runs but never answers costs one timeout, then one more start is
    tried (two in all, as the error says), not two more."""
    from prefect.server.api import server as srv
    from prefect.settings import PREFECT_API_URL, temporary_settings

    import flows.local as local

    early = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    calls: list[int | None] = []

    def start(self: object, timeout: int | None = None) -> None:
        calls.append(timeout)
        raise RuntimeError("Timed out while attempting to connect to ephemeral Prefect API server.")

    monkeypatch.setattr(srv.SubprocessASGIServer, "_instances", {})  # not the suite's own server (see above)
    monkeypatch.setattr(srv.SubprocessASGIServer, "start", start)
    monkeypatch.setattr(local, "_EARLY", {"process": early, "port": 9})
    monkeypatch.setenv("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "2")
    try:
        with temporary_settings(restore_defaults={PREFECT_API_URL}), \
                pytest.raises(AglocError, match="did not answer within 2 s, twice"):
            local.ensure_server()
        assert calls == [2]
        assert early.poll() is not None, "the silent early server was left running"
        assert "trying once more" in capsys.readouterr().err
    finally:
        early.kill()
        early.wait()


def test_logging_config_sends_prefect_console_to_the_file(tmp_path: Path) -> None:
    import logging.config

    from flows.local import write_logging_config

    log_file = tmp_path / "build.log"
    cfg = write_logging_config(log_file, tmp_path / "logging.yml")
    doc = yaml.safe_load(cfg.read_text())
    assert doc["handlers"]["console"]["class"] == "logging.FileHandler"
    assert doc["handlers"]["console"]["filename"] == str(log_file)
    assert doc["root"]["handlers"] == ["console"]
    doc["loggers"] = {}  # the template's ${...} levels are filled by Prefect; the handlers alone here
    logging.config.dictConfig(doc)
    logging.getLogger("agloc.test").warning("to the file")
    for h in logging.getLogger().handlers:
        h.flush()
    assert "to the file" in log_file.read_text()
    logging.config.dictConfig({"version": 1, "disable_existing_loggers": False})
