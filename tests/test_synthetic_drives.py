"""A synthetic city of several drives (``agloc synth --drives N``): overlapping routes on their own
days, one drive the other way over a shared stretch, parked cars and light that change between
drives, held-out regions, and drive 1 of a single-drive city unchanged.

The planned streets are checked against the true trajectories (positions and headings), not only
against the planner's own book-keeping."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from agloc.errors import ConfigError

LENGTH, SEED, PITCH = 300.0, 1, 40.0
"""300 m drives on 40 m blocks: the smallest city with room for a test and a val region 80 m apart."""
WORLD: dict[str, Any] = {"margin_m": 30.0, "pitch_m": PITCH}
TINY: dict[str, Any] = {"camera_rate_hz": 0.2, "lidar_azimuth_step_deg": 4.0, "als_spacing_m": 0.5, **WORLD}


@pytest.fixture(scope="module")
def world() -> Any:
    from agloc.synthetic.simulation import make_world

    return make_world(LENGTH, SEED, "urbannav", drives=3, **WORLD)


def _along(motion: Any, step_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) true positions every ``step_m`` of the drive and (M, 2) unit headings there."""
    s = motion.arc_length
    keep = np.searchsorted(s, np.arange(s[0], s[-1], step_m))
    keep = np.unique(np.clip(keep, 0, len(s) - 1))
    R = motion.T_map_imu[keep, :3, :3]
    return motion.T_map_imu[keep, :2, 3], R[:, :2, 0] / np.linalg.norm(R[:, :2, 0], axis=1, keepdims=True)


def _near(p: np.ndarray, h: np.ndarray, q: np.ndarray, g: np.ndarray, sign: float) -> np.ndarray:
    """(M,) bool: each point of (p, h) has a point of (q, g) within 9 m (the street's half width
    plus a lane) heading the same way (sign +1) or the other way (sign -1)."""
    from scipy.spatial import cKDTree

    out = np.zeros(len(p), dtype=bool)
    for i, idx in enumerate(cKDTree(q).query_ball_point(p, 9.0)):
        if idx:
            out[i] = bool(np.any(sign * (g[idx] @ h[i]) > 0.9))
    return out


def test_single_drive_city_is_unchanged() -> None:
    """Drive 1 of ``drives=1``: the planned route and the true trajectory are the ones the
    simulator made before several drives existed (hash taken on that code, commit 94707f9)."""
    from agloc.synthetic.simulation import make_world

    w = make_world(120.0, 3, "urbannav", margin_m=40.0)
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(w.route.nodes, np.int64).tobytes())
    h.update(np.round(w.motion.T_map_imu[::40, :3, 3], 4).tobytes())
    assert h.hexdigest() == "ed592f9e2eaedc884ebc00448cc1f78dad561443e4c661aad6cff609e8aa8f04"
    assert len(w.drives) == 1 and w.drives[0].cars == [] and w.regions == []


def test_later_drives_share_a_third_to_a_half_of_their_streets(world: Any) -> None:
    from agloc.synthetic.drives import SHARED_BAND

    tracks = [_along(d.motion) for d in world.drives]
    for k, d in enumerate(world.drives[1:], start=1):
        assert SHARED_BAND[0] <= d.stats.shared_fraction <= SHARED_BAND[1], d.sequence
        p, h = tracks[k]
        q = np.concatenate([t[0] for t in tracks[:k]])
        g = np.concatenate([t[1] for t in tracks[:k]])
        measured = float(np.mean(_near(p, h, q, g, +1.0) | _near(p, h, q, g, -1.0)))
        assert SHARED_BAND[0] - 0.03 <= measured <= SHARED_BAND[1], (d.sequence, measured, d.stats.shared_fraction)
        assert abs(measured - d.stats.shared_fraction) < 0.12
        # a different start: not where any earlier drive started
        for e in world.drives[:k]:
            assert np.linalg.norm(p[0] - tracks[e.index - 1][0][0]) > 20.0
    # the union grows: every drive adds streets nobody drove before
    assert all(d.stats.new_m > 0.35 * LENGTH for d in world.drives)


def test_drive_two_runs_a_long_stretch_of_drive_one_backwards(world: Any) -> None:
    d1, d2 = world.drives[0], world.drives[1]
    assert d2.shares_with == 1 and d2.backwards
    p, h = _along(d2.motion)
    q, g = _along(d1.motion)
    against = _near(p, h, q, g, -1.0)
    assert against.mean() > 0.25 and not _near(p, h, q, g, +1.0)[against].all()
    from scipy.ndimage import binary_closing

    joined = binary_closing(np.concatenate([[False] * 20, against, [False] * 20]), np.ones(20, bool))[20:-20]
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], joined.astype(int), [0]]))))[::2]
    assert runs.max() >= 2.5 * PITCH  # one long run against drive 1 (round its corners), not scattered metres


def test_each_drive_has_its_own_day_light_and_parked_cars(world: Any) -> None:
    from agloc.synthetic.camera import Renderer
    from agloc.synthetic.scene import MAT_CAR, with_parked_cars

    drives = world.drives
    starts = [d.start_unix for d in drives]
    assert len({int(t // 86400) for t in starts}) == len(drives)
    assert all(a.motion.stamps[-1] < b.motion.stamps[0] for a, b in zip(drives[:-1], drives[1:], strict=True))
    lights = {(d.lighting.sun, d.lighting.diffuse, d.lighting.ambient) for d in drives}
    assert len(lights) == len(drives) and all(d.lighting.sun[2] > 0.2 for d in drives)  # the sun is up

    base = world.scene.mesh("mls")
    als = world.scene.mesh("als")
    meshes = [with_parked_cars(base, world.scene.layout, d.cars) for d in drives]
    assert all(len(d.cars) > 20 for d in drives)
    boxes = [{c.box for c in d.cars} for d in drives]
    assert all(len(a & b) < 0.2 * min(len(a), len(b)) for i, a in enumerate(boxes) for b in boxes[i + 1:])
    for m, d in zip(meshes, drives, strict=True):
        assert int((m.material == MAT_CAR).sum()) == 20 * len(d.cars)  # two open-bottomed boxes of 10 triangles a car
    assert not np.any(als.material == MAT_CAR) and not np.any(base.material == MAT_CAR)
    # the LiDAR sees the cars: a ray from drive 1's start towards its nearest car hits a car
    c = drives[0].cars[int(np.argmin([np.linalg.norm(world.scene.layout.warp(np.array(
        [[0.5 * (x.box[0] + x.box[2]), 0.5 * (x.box[1] + x.box[3])]]))[0] - drives[0].motion.T_map_imu[0, :2, 3])
        for x in drives[0].cars]))]
    centre = world.scene.layout.warp(np.array([[0.5 * (c.box[0] + c.box[2]), 0.5 * (c.box[1] + c.box[3])]]))[0]
    target = np.array([centre[0], centre[1], c.base_z + 0.5 * c.height_m])
    origin = drives[0].motion.T_map_imu[0, :3, 3]
    direction = (target - origin) / np.linalg.norm(target - origin)
    _, tri, _ = meshes[0].cast(origin[None], direction[None])
    _, tri_als, _ = als.cast(origin[None], direction[None])
    assert meshes[0].material[tri[0]] == MAT_CAR and (tri_als[0] < 0 or als.material[tri_als[0]] != MAT_CAR)

    # the same view in drive 1's and drive 2's light: other shading, same geometry
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # looking east
    pose[:3, 3] = origin
    from agloc.synthetic.camera import CameraModel

    cam = CameraModel(96, 64, 60.0, 60.0, 48.0, 32.0)
    a = Renderer(base, world.scene.layout, cam, lighting=drives[0].lighting).render(pose)
    b = Renderer(base, world.scene.layout, cam, lighting=drives[1].lighting).render(pose)
    assert np.array_equal(a.triangle, b.triangle)
    hit = a.triangle >= 0
    assert np.abs(a.rgb[hit].astype(int) - b.rgb[hit].astype(int)).mean() > 3.0


def test_held_out_regions_hold_their_share_and_two_drives(world: Any) -> None:
    import shapely

    from agloc.synthetic.drives import REGION_GAP_M, TEST_BAND, VAL_BAND

    regions = {r.split: r for r in world.regions}
    assert set(regions) == {"test", "val"}
    assert TEST_BAND[0] <= regions["test"].fraction <= TEST_BAND[1]
    assert VAL_BAND[0] <= regions["val"].fraction <= VAL_BAND[1]
    polys = {k: shapely.Polygon(r.polygon_m) for k, r in regions.items()}
    assert all(p.is_valid and p.exterior.is_ccw for p in polys.values())
    assert shapely.distance(polys["test"], polys["val"]) >= REGION_GAP_M
    tracks = [_along(d.motion) for d in world.drives]
    for split, poly in polys.items():
        inside = [int(shapely.contains_xy(poly, t[0][:, 0], t[0][:, 1]).sum()) for t in tracks]
        assert sum(n >= 15 for n in inside) >= 2, (split, inside)  # 15 m or more of two drives each
    p, h = tracks[1]
    against = _near(p, h, *tracks[0], -1.0)
    assert shapely.contains_xy(polys["test"], p[against, 0], p[against, 1]).sum() >= 10


def test_the_regions_split_the_drives_without_a_leak(world: Any) -> None:
    """The drives' images, every one of a ``train`` sequence, split by ``agloc.release.splits``' own rule
    over the chosen regions: val and test images exist, and no train image lies within
    ``negative_radius_m`` of one (what ``write_splits`` refuses as a leak)."""
    from scipy.spatial import cKDTree

    from agloc.config import SplitParams, SplitRegion
    from agloc.release.splits import GUARD, HELD_OUT, assign

    params = SplitParams(regions=[SplitRegion(**r.document()) for r in world.regions])  # its validator: gaps
    xy = np.concatenate([_along(d.motion, 0.5)[0] for d in world.drives])
    split, region = assign(xy, ["train"] * len(xy), params.regions, params.negative_radius_m)
    counts = {s: int(np.sum(split == s)) for s in ("train", "val", "test", GUARD)}
    assert all(n > 0 for n in counts.values()), counts
    held = np.isin(split, HELD_OUT)
    d, _ = cKDTree(xy[held]).query(xy[split == "train"], k=1)
    assert d.min() >= params.negative_radius_m
    assert set(region[held]) == {"test", "val"} and set(region[~held]) == {"-"}


def test_the_city_file_lists_every_drive(tmp_path: Path) -> None:
    from agloc.config import load_city
    from agloc.synthetic import simulate

    s = simulate(tmp_path, length_m=LENGTH, seed=SEED, drives=3, **TINY)
    cfg = load_city(s.city_file)
    assert [q.name for q in cfg.sequences] == ["seq01", "seq02", "seq03"]
    assert all(q.split == "train" for q in cfg.sequences)
    for q, sq in zip(cfg.sequences, s.sequences, strict=True):
        assert Path(cfg.resolve(q.bag)) == sq.bag and sq.bag.is_file() and sq.bag.name == f"{q.name}.bag"
        assert q.span_file is not None and Path(cfg.resolve(q.span_file)) == sq.span_file and sq.span_file.is_file()
        for f in ("T_map_lidar.tum", "T_map_camera.tum", "drive.yaml", "gaps.yaml"):
            assert (s.truth_dir / q.name / f).is_file()
    assert s.bag == s.sequences[0].bag and s.span_file == s.sequences[0].span_file
    assert [r.split for r in cfg.processing.splits.regions] == ["test", "val"]
    drives = yaml.safe_load((s.truth_dir / "drives.yaml").read_text())
    assert drives["distinct_street_m"] == pytest.approx(s.distinct_street_m, abs=0.1)
    assert s.distinct_street_m > 1.8 * LENGTH
    # the bags lie on their own days: drive 2's first stamp a day or more after drive 1's last
    from agloc.trajectory import Trajectory

    t1 = Trajectory.load_tum(s.truth_dir / "seq01" / "T_map_imu.tum").stamps
    t2 = Trajectory.load_tum(s.truth_dir / "seq02" / "T_map_imu.tum").stamps
    assert t2[0] - t1[-1] > 12 * 3600


def test_drive_counts_and_options_are_checked(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from agloc.cli import app
    from agloc.synthetic import simulate

    for bad in (0, 9):
        with pytest.raises(ConfigError, match="1..8"):
            simulate(tmp_path / "x", length_m=LENGTH, drives=bad)
    with pytest.raises(ConfigError, match="single-drive"):
        simulate(tmp_path / "y", length_m=LENGTH, drives=2, sequence="mine")
    res = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "z"), "--drives", "9"])
    assert res.exit_code == 1 and "--drives 9" in res.output and not (tmp_path / "z").exists()
