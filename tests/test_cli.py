"""The CLI: fast help, one-line errors, and a library that never imports Prefect."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from agloc.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def test_help_lists_config() -> None:
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    assert "config" in res.output


def test_validate_ok_and_broken(tmp_path: Path) -> None:
    res = runner.invoke(app, ["config", "validate", str(ROOT / "cities" / "hongkong.yaml")])
    assert res.exit_code == 0, res.output
    assert "ok" in res.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\n")
    res = runner.invoke(app, ["config", "validate", str(bad)])
    assert res.exit_code == 1
    assert "bad.yaml" in res.output and "field 'crs'" in res.output


def test_show_prints_defaults() -> None:
    res = runner.invoke(app, ["config", "show", str(ROOT / "cities" / "wuhan.yaml")])
    assert res.exit_code == 0
    assert "image_spacing_m: 0.5" in res.output


def test_library_never_imports_prefect_or_heavy_libs_at_import() -> None:
    code = (
        "import sys, agloc, agloc.cli, agloc.config, agloc.geo, agloc.trajectory;"
        "bad = [m for m in ('prefect', 'open3d', 'gtsam') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_no_prefect_in_library_sources() -> None:
    offenders = [
        str(p.relative_to(ROOT))
        for p in (ROOT / "agloc").rglob("*.py")
        if any(line.lstrip().startswith(("import prefect", "from prefect")) for line in p.read_text().splitlines())
    ]
    assert offenders == []


@pytest.mark.parametrize(("args", "message"), [
    (["--length-m", "nan"], "--length-m nan: must lie within 50..50000 m"),
    (["--length-m", "1e12"], "--length-m 1000000000000.0: must lie within 50..50000 m"),
    (["--epoch-change", "5"], "--epoch-change 5.0: must lie within 0..1"),
    (["--als-offset", "inf,0,0"], "each shift must be finite and within 100 m"),
])
def test_synth_refuses_numbers_it_cannot_simulate(tmp_path, args, message):
    res = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "c"), *args])
    assert res.exit_code == 1 and message in res.output and not (tmp_path / "c").exists()
    (tmp_path / "file").write_text("x")
    res = runner.invoke(app, ["synth", "--out", str(tmp_path / "file")])
    assert res.exit_code == 1 and "exists and is not a folder" in res.output


def test_the_command_serve_prints_runs_without_the_venv_on_path():
    """`agloc serve` prints the deploy command to paste into another shell, where the venv may not be
    on PATH (it printed a bare `agloc deploy`: "env: 'agloc': No such file or directory")."""
    import os
    import shlex

    from agloc.serve import agloc_command

    cmd = shlex.split(agloc_command())
    res = subprocess.run([*cmd, "--version"], capture_output=True, text=True, timeout=60,
                         env={k: v for k, v in os.environ.items() if k != "PATH"} | {"PATH": "/usr/bin:/bin"})
    assert res.returncode == 0 and res.stdout.strip(), res.stderr


def test_config_show_masks_a_presigned_index_url(tmp_path):
    import yaml

    doc = yaml.safe_load((ROOT / "cities" / "synthetic.yaml").read_text())
    doc["als"]["tile_index"] = ("https://data.example.org/index.geojson?X-Amz-Credential=AKIAEXAMPLE&"
                                "X-Amz-Signature=5ec7e75ec7e7")
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(doc))
    res = runner.invoke(app, ["config", "show", str(tmp_path / "c.yaml")])
    assert res.exit_code == 0, res.output
    assert "data.example.org/index.geojson" in res.output
    assert "5ec7e75ec7e7" not in res.output and "AKIAEXAMPLE" not in res.output


def test_a_finished_build_leaves_after_every_exit_hook_without_the_teardown(tmp_path: Path) -> None:
    """``_exit_without_teardown`` (main's first exit hook, so the last to run): hooks registered later still
    run (Prefect's server stop, spare children), logs are flushed, and the exit code is the command's."""
    script = (
        "import atexit, logging, sys\n"
        "import agloc.cli as c\n"
        "atexit.register(c._exit_without_teardown)\n"
        f"h = logging.FileHandler({str(tmp_path / 'log.txt')!r}); logging.getLogger().addHandler(h)\n"
        f"atexit.register(lambda: open({str(tmp_path / 'hook.txt')!r}, 'w').write('ran'))\n"
        "logging.getLogger().warning('kept')\n"
        "if sys.argv[1] == 'done': c._DONE.append(0)\n"
        "sys.exit(int(sys.argv[2]))\n")
    done = subprocess.run([sys.executable, "-c", script, "done", "0"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "hook.txt").read_text() == "ran" and "kept" in (tmp_path / "log.txt").read_text()
    (tmp_path / "hook.txt").unlink()
    failed = subprocess.run([sys.executable, "-c", script, "failed", "3"], capture_output=True, text=True, timeout=60)
    assert failed.returncode == 3 and (tmp_path / "hook.txt").read_text() == "ran"  # a failure exits as before
