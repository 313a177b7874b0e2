"""The corridor test of ALS points (agloc.als.corridor.corridor_filter): its raster is only a shortcut,
so its answer must be the per-point nearest-neighbour query's, at the corridor's edge too."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from agloc.als.corridor import corridor_filter


def _reference(track_xy: np.ndarray, radius: float, xy: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(track_xy, axis=0), axis=1)
    dense = [track_xy[:1]]
    for a, b, d in zip(track_xy[:-1], track_xy[1:], seg, strict=False):
        n = max(1, int(np.ceil(d / 2.0)))
        dense.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    d, _ = cKDTree(np.concatenate(dense)).query(xy, distance_upper_bound=radius)
    return np.isfinite(d)


def test_corridor_filter_equals_the_per_point_query() -> None:
    rng = np.random.default_rng(3)
    t = np.linspace(0, 6 * np.pi, 400)
    track = np.stack([40 * t, 80 * np.sin(t)], axis=1)  # a winding 750 m drive
    for radius in (0.0, 1.5, 30.0, 100.0):
        xy = rng.uniform([-150, -250], [900, 250], size=(200_000, 2))
        # and points a hair either side of the edge, where a wrong shortcut would show
        near = track[rng.integers(0, len(track), 20_000)]
        ang = rng.uniform(0, 2 * np.pi, 20_000)
        off = radius + rng.choice([-1e-7, 1e-7, -0.3, 0.3], 20_000)
        xy = np.concatenate([xy, near + off[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)])
        got = corridor_filter(track, radius)(xy)
        want = _reference(track, radius, xy)
        assert got.dtype == bool and got.shape == (len(xy),)
        assert np.array_equal(got, want), f"radius {radius}: {int(np.sum(got != want))} points differ"
        assert 0 < want.sum() < len(xy) or radius == 0.0


def test_corridor_filter_small_and_far_batches() -> None:
    track = np.array([[0.0, 0.0], [10.0, 0.0]])
    keep = corridor_filter(track, 5.0)
    assert keep(np.array([[6.0, 4.9], [6.0, 5.1], [-4.0, 0.0]])).tolist() == [True, False, True]
    far = np.random.default_rng(0).uniform(1e5, 1e5 + 50, size=(10_000, 2))  # a tile far from the drive
    assert not keep(far).any()
    assert keep(np.zeros((0, 2))).shape == (0,)
