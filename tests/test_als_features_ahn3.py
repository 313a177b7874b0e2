"""Completed façades on real ALS: the AHN3 tile pair of Delft's centre (#27 item 4).

``../shared/realdata/als/ahn3_delft_{1,2}.laz``: a dense Dutch town centre (terraced blocks with
stepped and pitched roofs, courtyards, trees, canals), two tiles with a seam at RD x = 85000, no CRS
in their headers (RD New, declared as a city file's ``als.tile_crs: EPSG:28992`` declares it), and an
ASPRS building class (6), which serves as the reference here. The tiles are read into an ENU frame
as the ALS stage reads them and cropped to a square that cuts blocks on all four sides.

Figures of the code before #27 item 4 (roof outlines as hulls, completed down to the ground) on
this crop: 18.8 % of the building points farther than 2 m from any roof or façade feature, 10,800
façade points along the crop's edge, 2,843 along the tile seam, 39.6 % of the façade points inside a
block (under the roof next door), 46.5 % of the tall outer walls farther than 1 m from a façade.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from agloc.als.features import KIND_FACADE, KIND_ROOF, AlsFeatures, extract_als_features

RD_ORIGIN = (84940.0, 447527.0)
"""The ENU frame's origin, RD New metres: the middle of the tile pair."""
CROP = (-95.0, -95.0, 95.0, 95.0)
"""The crop, (xmin, ymin, xmax, ymax) in the ENU frame, metres."""
SPACING = 0.3
"""AHN3 is about 14 points a square metre: 0.27 m, above the 0.25 m thinning."""
BUILDING, GROUND = 6, 2


@pytest.fixture(scope="module")
def delft(realdata: Path) -> dict[str, np.ndarray]:
    """Both tiles in the ENU frame, cropped: points (N, 3), classes (N,), tile index (N,) 1 or 2."""
    from pyproj import Transformer

    from agloc.geo import EnuFrame
    from agloc.io.las import read_las_enu

    lon, lat = Transformer.from_crs("EPSG:28992", "EPSG:4326", always_xy=True).transform(*RD_ORIGIN)
    frame = EnuFrame(lat, lon, 0.0)
    pts, cls, tile = [], [], []
    for i in (1, 2):
        cloud = read_las_enu(realdata / "als" / f"ahn3_delft_{i}.laz", frame, crs_fallback="EPSG:28992")
        p = cloud.points_enu
        m = (p[:, 0] >= CROP[0]) & (p[:, 0] < CROP[2]) & (p[:, 1] >= CROP[1]) & (p[:, 1] < CROP[3])
        pts.append(p[m])
        cls.append(cloud.classification[m])
        tile.append(np.full(int(m.sum()), i, np.int8))
    # the seam, RD x = 85000, in the ENU frame: a point on it and its normal towards tile 2
    ends = frame.crs_to_enu(np.array([[85000.0, 447400.0, 0.0], [85000.0, 447650.0, 0.0]]), "EPSG:28992")[:, :2]
    along = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
    return {"points": np.concatenate(pts), "classes": np.concatenate(cls), "tile": np.concatenate(tile),
            "seam_point": ends[0], "seam_normal": np.array([along[1], -along[0]])}


@pytest.fixture(scope="module")
def features(delft: dict[str, np.ndarray]) -> AlsFeatures:
    return extract_als_features(delft["points"], delft["classes"], spacing_m=SPACING)


def _facades(f: AlsFeatures) -> tuple[np.ndarray, np.ndarray]:
    sel = f.kind == KIND_FACADE
    return f.points[sel], f.normals[sel]


def test_building_points_are_covered(delft: dict[str, np.ndarray], features: AlsFeatures) -> None:
    """Steep pitched roofs are roofs and walls are completed: few building points stay far from a feature."""
    b = delft["points"][delft["classes"] == BUILDING]
    f = features
    d, _ = cKDTree(f.points[(f.kind == KIND_ROOF) | (f.kind == KIND_FACADE)]).query(b, distance_upper_bound=2.0)
    assert np.mean(~np.isfinite(d)) < 0.02  # measured 0.3 % (18.8 % before)
    roof = f.points[f.kind == KIND_ROOF]
    d_roof, _ = cKDTree(b).query(roof, distance_upper_bound=0.5)
    assert np.isfinite(d_roof).all()  # roofs are building points


def test_no_facade_along_the_crop_edge(features: AlsFeatures) -> None:
    """Where the data ends nothing says there is a wall: no façade runs along the crop's edge."""
    fp, fn = _facades(features)
    dist = np.c_[fp[:, 0] - CROP[0], fp[:, 1] - CROP[1], CROP[2] - fp[:, 0], CROP[3] - fp[:, 1]]
    out = np.array([[-1.0, 0.0], [0.0, -1.0], [1.0, 0.0], [0.0, 1.0]])  # each edge's outward normal
    k = np.argmin(dist, axis=1)
    along = (dist[np.arange(len(fp)), k] < 1.0) & (np.sum(fn[:, :2] * out[k], axis=1) > np.cos(np.deg2rad(20)))
    assert len(fp) > 50_000
    assert np.count_nonzero(along) <= 50  # measured 0 (10,800 before)


def test_no_facade_along_the_tile_seam(delft: dict[str, np.ndarray]) -> None:
    """Tile 1 alone: no wall is completed along its edge at the seam with tile 2."""
    one = delft["tile"] == 1
    f = extract_als_features(delft["points"][one], delft["classes"][one], spacing_m=SPACING)
    fp, fn = _facades(f)
    d = (fp[:, :2] - delft["seam_point"]) @ delft["seam_normal"]
    across = (np.abs(d) < 1.0) & (fn[:, :2] @ delft["seam_normal"] > np.cos(np.deg2rad(20)))
    assert len(fp) > 50_000
    assert np.count_nonzero(across) <= 50  # measured 0 (2,843 before)


def test_no_wall_inside_a_block(delft: dict[str, np.ndarray], features: AlsFeatures) -> None:
    """A façade point faces out of its building, so the building class does not stand above it 1.5 m
    beyond (a wall between two roof segments of a block, or completed down past a lower roof, does)."""
    b = delft["points"][delft["classes"] == BUILDING]
    fp, fn = _facades(features)
    near = cKDTree(b[:, :2]).query_ball_point(fp[:, :2] + 1.5 * fn[:, :2], 0.5)
    hidden = np.array([len(i) > 0 and float(np.median(b[i, 2])) > z + 0.5 for i, z in zip(near, fp[:, 2], strict=True)])
    assert np.mean(hidden) < 0.02  # measured 0.5 % (39.6 % before)


def test_facades_follow_the_outer_walls(delft: dict[str, np.ndarray], features: AlsFeatures) -> None:
    """Along the building class's outline where it meets open ground at least 4 m below (0.5 m cells),
    a façade lies within 1 m (the outline is the eaves', the façade the wall's, up to ~0.6 m under
    them): outlines keep their corners and follow the walls between them."""
    p, c = delft["points"], delft["classes"]
    g = 0.5
    lo = np.floor(p[:, :2].min(axis=0) / g) * g
    ij = np.floor((p[:, :2] - lo) / g).astype(np.int64)
    shape = tuple(ij.max(axis=0) + 1)
    top = np.full(shape, -np.inf)
    ground = np.full(shape, np.inf)
    np.maximum.at(top, tuple(ij[c == BUILDING].T), p[c == BUILDING, 2])
    np.minimum.at(ground, tuple(ij[c == GROUND].T), p[c == GROUND, 2])
    is_b, open_ground = np.isfinite(top), np.isfinite(ground) & ~np.isfinite(top)
    mids = []
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        # building cell (i, j) beside an open-ground cell (i + dx, j + dy): the middle of their shared side
        a = (slice(max(0, -dx), shape[0] - max(0, dx)), slice(max(0, -dy), shape[1] - max(0, dy)))
        b = (slice(max(0, dx), shape[0] - max(0, -dx)), slice(max(0, dy), shape[1] - max(0, -dy)))
        hit = is_b[a] & open_ground[b] & (top[a] - ground[b] > 4.0)
        i, j = np.nonzero(hit)
        i, j = i + a[0].start, j + a[1].start
        mids.append(np.c_[lo[0] + (i + 0.5 + 0.5 * dx) * g, lo[1] + (j + 0.5 + 0.5 * dy) * g])
    m = np.concatenate(mids)
    m = m[np.minimum.reduce([m[:, 0] - CROP[0], m[:, 1] - CROP[1], CROP[2] - m[:, 0], CROP[3] - m[:, 1]]) > 2.0]
    assert len(m) > 1000
    fp, _ = _facades(features)
    d, _ = cKDTree(fp[:, :2]).query(m)
    assert np.mean(d > 1.0) < 0.15  # measured 6.3 % (46.5 % before)
