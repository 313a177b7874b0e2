"""``agloc tiles fetch``: select along a trajectory, download with progress, second run from the cache."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from agloc.cli import app
from agloc.geo import EnuFrame
from agloc.io.las import write_las

CRS = "EPSG:2326"
FRAME = EnuFrame(22.30, 114.171, 0.0)


def _city(tmp_path: Path, rng: np.random.Generator) -> Path:
    """Three 200 m tiles west to east along y = 0 (ENU), LAZ files beside a GeoJSON index."""
    feats = []
    (tmp_path / "als").mkdir()
    for i in range(3):
        enu = np.column_stack([rng.uniform(-300 + 200 * i, -100 + 200 * i, 500), rng.uniform(-100, 100, 500),
                               rng.uniform(0, 10, 500)])
        pts = FRAME.enu_to_crs(enu, CRS)
        f = tmp_path / "als" / f"t{i}.laz"
        write_las(f, pts, crs=CRS)
        corners = FRAME.enu_to_crs(np.array([[-300 + 200 * i, -100, 0], [-100 + 200 * i, -100, 0],
                                             [-100 + 200 * i, 100, 0], [-300 + 200 * i, 100, 0]], float), CRS)
        ring = [[float(x), float(y)] for x, y, _ in corners] + [[float(corners[0, 0]), float(corners[0, 1])]]
        feats.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]},
                      "properties": {"id": f"t{i}", "url": f"t{i}.laz",
                                     "sha256": hashlib.sha256(f.read_bytes()).hexdigest()}})
    (tmp_path / "als" / "index.geojson").write_text(json.dumps({"type": "FeatureCollection", "crs": CRS,
                                                               "features": feats}))
    city = tmp_path / "city.yaml"
    city.write_text(f"""name: testcity
crs: "{CRS}"
enu_origin: {{lat: {FRAME.lat0}, lon: {FRAME.lon0}, h: 0.0}}
als: {{tile_index: als/index.geojson, buffer_m: 20.0, allowed_schemes: [file]}}
sensors: {{profile: urbannav}}
sequences: [{{name: a, bag: a.bag}}]
""")
    return city


def _tum(path: Path, xy: list[tuple[float, float]]) -> Path:
    path.write_text("".join(f"{i:.1f} {x} {y} 0 0 0 0 1\n" for i, (x, y) in enumerate(xy)))
    return path


def test_tiles_fetch_then_cached(tmp_path: Path, rng: np.random.Generator) -> None:
    city = _city(tmp_path, rng)
    traj = _tum(tmp_path / "traj.tum", [(-250.0, 0.0), (-115.0, 0.0)])  # tile 0, and tile 1 15 m away
    cache = tmp_path / "cache"
    runner = CliRunner()
    res = runner.invoke(app, ["tiles", "fetch", str(city), "--cache", str(cache), "--trajectory", str(traj)])
    assert res.exit_code == 0, res.output
    assert "2 tile(s)" in res.output and "2 downloaded" in res.output
    res = runner.invoke(app, ["tiles", "fetch", str(city), "--cache", str(cache), "--trajectory", str(traj)])
    assert res.exit_code == 0 and "0 downloaded" in res.output and "2 already cached" in res.output
    res = runner.invoke(app, ["tiles", "fetch", str(city), "--cache", str(cache), "--all"])
    assert res.exit_code == 0 and "3 tile(s)" in res.output and "1 downloaded" in res.output


def test_tiles_fetch_errors(tmp_path: Path, rng: np.random.Generator) -> None:
    city = _city(tmp_path, rng)
    far = _tum(tmp_path / "far.tum", [(5000.0, 5000.0), (5100.0, 5000.0)])
    runner = CliRunner()
    res = runner.invoke(app, ["tiles", "fetch", str(city), "--cache", str(tmp_path / "c"), "--trajectory", str(far)])
    assert res.exit_code == 1 and "no tile is near the trajectory" in res.output
    res = runner.invoke(app, ["tiles", "fetch", str(city), "--cache", str(tmp_path / "c")])
    assert res.exit_code == 1 and "--trajectory FILE" in res.output


def test_tiles_fetch_takes_what_the_build_reads(tmp_path: Path, rng: np.random.Generator) -> None:
    """Each trajectory its own corridor (none along the jump from one's end to the next's start); with
    als.feature_area: regions the tiles of the whole grid regions the corridor meets."""
    city = _city(tmp_path, rng)
    runner = CliRunner()

    def fetched(*trajs: Path, cache: str) -> str:
        args = ["tiles", "fetch", str(city), "--cache", str(tmp_path / cache)]
        for t in trajs:
            args += ["--trajectory", str(t)]
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
        return res.output

    west = _tum(tmp_path / "west.tum", [(-250.0, 0.0), (-240.0, 0.0)])
    east = _tum(tmp_path / "east.tum", [(240.0, 0.0), (250.0, 0.0)])
    assert "2 tile(s)" in fetched(west, east, cache="a")  # t0 and t2, not t1 between them
    short = _tum(tmp_path / "short.tum", [(-250.0, 0.0), (-150.0, 0.0)])  # corridor to x = -130: t0 alone
    assert "1 tile(s)" in fetched(short, cache="b")
    city.write_text(city.read_text().replace("buffer_m: 20.0,", "buffer_m: 20.0, feature_area: regions,")
                    + "processing: {registration: {region_size_m: 100.0, region_margin_m: 30.0}}\n")
    # regions x -300..-100, their windows to x = -70: t1 as well
    assert "2 tile(s)" in fetched(short, cache="c")
