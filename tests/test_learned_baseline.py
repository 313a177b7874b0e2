"""The learned global-localization baseline (agloc.bench.baselines.learned): the renderer against a wall at
a known distance, the input encodings, and a tiny training run on the tiny release whose loss falls
and whose ranking `agloc bench global` scores."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _release_scene import build_release
from typer.testing import CliRunner

from agloc.bench.baselines.learned import rendering as rd
from agloc.bench.baselines.learned.inputs import (
    decode_depth,
    encode_depth,
    heading_bin,
    heading_of,
    headings_rad,
)
from agloc.cli import app

CAM = rd.Camera(64, 36, 25.0, 25.0, 31.5, 17.5)
EYE = np.array([0.0, 0.0, 2.0])
WALL_X, WALL_TOP = 10.0, 6.0


def _wall_scene(rng: np.random.Generator) -> rd.HeightGrid:
    """A ground plane (class 2, z = 0) and a wall (class 6) on the plane x = 10 m, 6 m high, a
    point every 0.1 m as a terrestrial scan would give (a nadir ALS would see its top only)."""
    g = np.column_stack([rng.uniform(-30, 30, 40000), rng.uniform(-30, 30, 40000), np.zeros(40000)])
    yy, zz = np.meshgrid(np.arange(-30, 30, 0.1), np.arange(0, WALL_TOP + 1e-9, 0.1))
    w = np.column_stack([np.full(yy.size, WALL_X + 0.01), yy.ravel(), zz.ravel()])
    pts = np.vstack([g, w])
    cls = np.concatenate([np.full(len(g), 2), np.full(len(w), 6)]).astype(np.uint8)
    return rd.height_grid(pts, cls, EYE[:2], 30.0, 0.5)


@pytest.fixture(scope="module")
def wall() -> rd.HeightGrid:
    return _wall_scene(np.random.default_rng(3))


def test_a_wall_ahead_is_at_its_distance_in_every_column(wall):
    view = rd.render_depth(wall, EYE, np.array([0.0]), CAM, 30.0)   # facing east, at the wall
    depth, cls = view.depth[0], view.classes[0]
    ys = (np.arange(CAM.height) - CAM.cy) / CAM.fy                  # camera y (down) per row
    # rows whose ray rises less than the wall's top over 10 m and does not reach the ground first
    on_wall = (-ys < (WALL_TOP - EYE[2]) / WALL_X - 0.02) & (ys < EYE[2] / WALL_X - 0.02)
    assert on_wall.sum() >= 10
    # a plane facing the camera has one z-depth in every column; one ray step (0.25 m) of slack
    assert np.all(np.abs(depth[on_wall] - WALL_X) <= 0.3), depth[on_wall].min()
    assert np.all(cls[on_wall] == 6)
    above = -ys > (WALL_TOP - EYE[2]) / WALL_X + 0.05                # over the wall: nothing in the crop
    assert above.any() and np.all(np.isinf(depth[above])) and np.all(cls[above] == rd.CLASS_NONE)
    below = ys > EYE[2] / WALL_X + 0.05                              # the ground, in front of the wall
    expect = EYE[2] / ys[below]
    assert np.all(np.abs(depth[below] - expect[:, None]) <= 0.3) and np.all(cls[below] == 2)


def test_headings_turn_the_view_counter_clockwise_from_east(wall):
    """Facing north, the wall (east) is on the right at z-depth 10 / x; facing west it is not seen."""
    north, west = rd.render_depth(wall, EYE, np.array([np.pi / 2, np.pi]), CAM, 30.0).depth
    row = int(round(CAM.cy - 0.1 * CAM.fy))                          # a ray rising 0.1 m a metre
    xs = (np.arange(CAM.width) - CAM.cx) / CAM.fx
    seen = np.isfinite(north[row])
    assert seen.any() and np.all(xs[seen] > 0)                       # right half only
    hits_wall = xs * 30.0 / np.sqrt(1 + xs ** 2) > WALL_X + 0.5      # the ray reaches x = 10 within 30 m
    assert np.array_equal(seen, hits_wall)
    np.testing.assert_allclose(north[row, seen], WALL_X / xs[seen], atol=0.35)
    assert np.all(np.isinf(west[row]))


def test_a_single_cell_hole_in_a_roof_is_filled_but_not_the_open_ground():
    pts = np.array([[x, y, 5.0] for x in np.arange(-5, 5, 0.5) + 0.25 for y in np.arange(-5, 5, 0.5) + 0.25
                    if not (abs(x - 0.25) < 0.1 and abs(y - 0.25) < 0.1)])
    grid = rd.height_grid(pts, np.full(len(pts), 6, np.uint8), np.zeros(2), 8.0, 0.5)
    h, c = grid.lookup(np.array([[0.25, 0.25], [6.0, 6.0]]))
    assert h[0] == pytest.approx(5.0) and c[0] == 6
    assert np.isnan(h[1]) and c[1] == 0


def test_depth_codes_round_trip_and_heading_bins():
    d = np.array([0.3, 1.0, 7.5, 29.9, np.inf])
    back = decode_depth(encode_depth(d, 30.0), 30.0)
    np.testing.assert_allclose(back[:4], d[:4], rtol=0.01)
    assert np.isinf(back[4]) and encode_depth(d, 30.0)[4] == 0
    assert [heading_bin(h, 12) for h in (0.0, np.radians(14), np.radians(16), -np.radians(16))] == [0, 0, 1, 11]
    np.testing.assert_allclose(headings_rad(4), [0, np.pi / 2, np.pi, 3 * np.pi / 2])
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])    # camera z along +x (east)
    assert heading_of(T) == pytest.approx(0.0)


# ----------------------------------------------------------------------------------------------
# A tiny run on the tiny release (random-pixel images: it shows the mechanics, not a result)

@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return build_release(tmp_path_factory.mktemp("learned"))


def _settings(**kw):
    from agloc.bench.baselines.learned.inputs import InputSpec
    from agloc.bench.baselines.learned.training import TrainSettings

    # the tiny release holds one held-out region (test) and no val: the checkpoint is chosen on test
    # here, which a real run never does (it needs a val split)
    base = dict(epochs=20, batch_size=4, negatives=4, width=8, dim=16, threads=1, val_split="test",
                spec=InputSpec(width=32, height=16, headings=4))
    base.update(kw)
    return TrainSettings(**base)


@pytest.fixture(scope="module")
def tiny_run(release, tmp_path_factory):
    pytest.importorskip("torch")  # the learned extra (scripts/setup installs it; the renderer needs none)
    from agloc.bench.baselines.learned.training import train_global

    out = tmp_path_factory.mktemp("run")
    return train_global(release, out, _settings())


def test_a_tiny_run_lowers_its_loss_and_writes_everything(tiny_run):
    curve = tiny_run.curve
    assert len(curve) == 20 and curve[-1]["train_loss"] < 0.8 * curve[0]["train_loss"]
    for p in (tiny_run.checkpoint, tiny_run.curve_csv, tiny_run.ranking, tiny_run.scores, tiny_run.table):
        assert p.is_file() and p.stat().st_size > 0, p
    assert tiny_run.curve_png is None or tiny_run.curve_png.read_bytes()[:4] == b"\x89PNG"
    rows = tiny_run.curve_csv.read_text().splitlines()
    assert rows[0].startswith("epoch,train_loss,val_recall@1") and len(rows) == 21
    table = tiny_run.table.read_text()
    for name in ("chance level", "random", "GNSS prior", "learned (LIPLoc-style)"):
        assert f"| {name} |" in table
    report = json.loads((tiny_run.out_dir / "report.json").read_text())
    assert report["best_epoch"] == tiny_run.best_epoch and report["cpu_share"] > 0


def test_the_ranking_scores_with_bench_global(tiny_run, release, tmp_path):
    from agloc.dataset import Release

    view = Release(release).split("test")
    lines = tiny_run.ranking.read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == view.queries
    assert all(len(ln.split()) == 1 + min(20, len(view.database)) for ln in lines)
    res = CliRunner().invoke(app, ["bench", "global", "--release", str(release), "--ranking", str(tiny_run.ranking),
                                   "--json", str(tmp_path / "s.json")])
    assert res.exit_code == 0, res.output
    scored = json.loads((tmp_path / "s.json").read_text())
    assert scored["overall"]["recall@1"] == pytest.approx(tiny_run.test["recall@1"])


def test_a_rerun_reads_the_cache_and_repeats_exactly(tiny_run, release):
    from agloc.bench.baselines.learned.training import train_global

    again = train_global(release, tiny_run.out_dir / "again", _settings())
    assert not any(again.cached.values())  # another folder: made anew ...
    cached = train_global(release, tiny_run.out_dir, _settings())
    assert all(cached.cached.values())     # ... the same folder: read back
    for run in (again, cached):
        assert run.ranking.read_text() == tiny_run.ranking.read_text()
        assert [c["train_loss"] for c in run.curve] == [c["train_loss"] for c in tiny_run.curve]


def test_the_command_needs_a_val_split_and_says_so(release, tmp_path):
    pytest.importorskip("torch")
    res = CliRunner().invoke(app, ["bench", "train-global", str(release), "--out", str(tmp_path / "o")])
    assert res.exit_code == 1
    assert "no 'val' split" in res.output and "chooses its checkpoint on val" in res.output


def test_the_command_without_torch_names_the_extra(release, tmp_path, monkeypatch):
    import agloc.bench.baselines.learned as learned

    monkeypatch.setattr(learned, "is_available", lambda: False)
    res = CliRunner().invoke(app, ["bench", "train-global", str(release), "--out", str(tmp_path / "o")])
    assert res.exit_code == 1 and "agloc[learned]" in res.output


def test_torch_stays_out_of_agloc_until_the_baseline_runs():
    """Only agloc.bench.baselines.learned.model / .training import torch; the CLI, the reader, the renderer
    and the inputs do not (a method author's install has no torch)."""
    import subprocess
    import sys

    code = ("import sys, agloc.cli, agloc.dataset, agloc.bench.global_localization, agloc.bench.baselines.learned, "
            "agloc.bench.baselines.learned.rendering, agloc.bench.baselines.learned.inputs; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
