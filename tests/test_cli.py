"""The CLI: fast help, one-line errors, and a library that never imports Prefect."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
