"""agloc city new: a validated file, refusals with reasons."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from agloc.cli import app
from agloc.config import load_city

runner = CliRunner()


def test_city_new_writes_valid_file(tmp_path: Path) -> None:
    out = tmp_path / "lisbon.yaml"
    res = runner.invoke(app, ["city", "new", "lisbon", "--crs", "EPSG:3763", "--origin", "38.71,-9.14,50",
                              "--tile-index", "https://example.org/index.geojson", "--profile", "urbanloco",
                              "--bag", "a=bags/a.bag", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "remote tile index not fetched here" in res.output
    cfg = load_city(out)
    assert cfg.name == "lisbon" and cfg.enu_origin.h == 50 and cfg.sequences[0].bag == "bags/a.bag"
    assert "feature_area" not in out.read_text()  # one drive: nothing to share
    two = tmp_path / "two.yaml"
    res = runner.invoke(app, ["city", "new", "lisbon", "--crs", "EPSG:3763", "--origin", "38.71,-9.14,50",
                              "--tile-index", "https://example.org/index.geojson", "--bag", "a=bags/a.bag",
                              "--bag", "b=bags/b.bag", "--out", str(two)])
    assert res.exit_code == 0, res.output
    assert "# Several drives" in two.read_text() and load_city(two).als.feature_area == "corridor"
    again = runner.invoke(app, ["city", "new", "lisbon", "--crs", "EPSG:3763", "--origin", "38.71,-9.14",
                                "--tile-index", "x.geojson", "--out", str(out)])
    assert again.exit_code == 1 and "--force" in again.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--crs", "EPSG:4326", "--origin", "1,2"], "not projected"),
        (["--crs", "EPSG:3763", "--origin", "north"], "LAT,LON"),
        (["--crs", "EPSG:3763", "--origin", "1,2", "--profile", "drone"], "unknown profile"),
    ],
)
def test_city_new_refuses(tmp_path: Path, args: list[str], message: str) -> None:
    out = tmp_path / "x.yaml"
    res = runner.invoke(app, ["city", "new", "x", "--tile-index", "i.geojson", "--out", str(out), *args])
    assert res.exit_code == 1
    assert message in res.output
    assert not out.exists()


def test_city_new_loads_a_local_tile_index(tmp_path: Path) -> None:
    args = ["city", "new", "lisbon", "--crs", "EPSG:3763", "--origin", "38.71,-9.14", "--out"]
    (tmp_path / "index.geojson").write_text('{"type": "FeatureCollection", "features": [')  # truncated
    res = runner.invoke(app, [*args, str(tmp_path / "a.yaml"), "--tile-index", "index.geojson"])
    assert res.exit_code == 1 and "not written: its tile index does not load" in res.output
    assert not (tmp_path / "a.yaml").exists()
    (tmp_path / "index.geojson").write_text(
        '{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"id": "t1", "url": '
        '"t1.laz"}, "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]]}}]}')
    res = runner.invoke(app, [*args, str(tmp_path / "a.yaml"), "--tile-index", "index.geojson"])
    assert res.exit_code == 0 and "its tile index loaded (1 tiles)" in res.output, res.output
