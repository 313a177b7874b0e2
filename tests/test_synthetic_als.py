"""The ALS simulator's random draws belong to the pulses: a local scene change stays local.

With one stream for the whole survey, a tree planted in one corner changed how many pulses passed
through crowns there, so every point drawn after it got another point's noise, over the whole city;
and the flying height, the median of all the mesh's vertices, moved with every building added (the
hold-out's terraced blocks moved registrations far from any terrace: docs/accuracy.md).
"""

from __future__ import annotations

import numpy as np

from agloc.synthetic.als import AlsParams, scan_als
from agloc.synthetic.scene import MAT_CROWN, MAT_GRASS, MAT_ROOF, SceneMesh

EXTENT = (0.0, 0.0, 120.0, 120.0)

_BOX_FACES = [(0, 1, 2), (0, 2, 3), (4, 6, 5), (4, 7, 6), (0, 4, 5), (0, 5, 1), (1, 5, 6), (1, 6, 2),
              (2, 6, 7), (2, 7, 3), (3, 7, 4), (3, 4, 0)]


def _box(x0: float, y0: float, x1: float, y1: float, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], np.float64)
    return v, np.array(_BOX_FACES, np.int32)


def _mesh(parts: list[tuple[tuple[np.ndarray, np.ndarray], int]]) -> SceneMesh:
    verts, tris, mats = [], [], []
    n = 0
    for (v, t), mat in parts:
        verts.append(v)
        tris.append(t + n)
        mats.append(np.full(len(t), mat, np.uint8))
        n += len(v)
    T = np.concatenate(tris)
    return SceneMesh(np.concatenate(verts), T, np.concatenate(mats), np.full(len(T), -1, np.int32),
                     np.tile(np.array([1.0, 0.0, 0.0], np.float32), (len(T), 1)))


def _scan(extra: list[tuple[tuple[np.ndarray, np.ndarray], int]], seed: int = 11) -> np.ndarray:
    ground = (np.array([[-50, -50, 0], [170, -50, 0], [170, 170, 0], [-50, 170, 0]], np.float64),
              np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    parts = [(ground, MAT_GRASS), (_box(80, 80, 100, 100, 0, 12), MAT_ROOF), (_box(60, 20, 70, 30, 4, 9), MAT_CROWN)]
    als = scan_als(_mesh(parts + extra), EXTENT, np.random.default_rng(seed),
                   AlsParams(spacing_m=0.5, altitude_m=300.0, chunk_rays=20_000))
    return np.column_stack([als.points_enu, als.intensity, als.return_number, als.gps_time])


def test_a_new_tree_changes_the_als_only_where_its_pulses_land() -> None:
    before = _scan([])
    after = _scan([(_box(5, 5, 15, 15, 3, 8), MAT_CROWN)])  # a tree in the first lines' first block
    assert len(before) != len(after)  # its crown lets second returns through

    def far(a: np.ndarray) -> np.ndarray:
        x = a[a[:, 0] > 30.0]  # well beyond the tree's pulses (its crown ends at x 15 m)
        return x[np.lexsort(x.T[::-1])]

    b, a = far(before), far(after)
    assert len(b) > 10_000
    np.testing.assert_array_equal(a, b)
    # the noise is still the survey seed's: another seed draws other noise for the same pulses
    c = far(_scan([], seed=12))
    assert not np.array_equal(c[:, :3], b[:, :3])
    # and it is the configured noise: heights on the flat ground scatter by sigma_z (0.05 m)
    g = b[(b[:, 2] < 1.0) & (b[:, 0] < 75.0) & (b[:, 1] < 75.0)]
    assert 0.045 < float(np.std(g[:, 2])) < 0.055
