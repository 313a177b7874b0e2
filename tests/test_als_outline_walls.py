"""A roof edge moves onto its wall where the ALS saw part of the wall (agloc.als.features._unit_rings).

A wall the flight lines meet nearly edge-on gets a few grazing returns over part of its length; their
line is the wall. Left on the roof's edge line instead (the outermost points of each bin: the returns'
noise tail where there are returns, the roof's last row elsewhere), the edge misses the wall by
centimetres: here 3.4-6.5 cm inside at the returns (8 seeds; with the wall line within 1.4 cm), on hold-out
drive 101 a tower's west wall 58 mm outside (its returns in 8 of 26 bins; the wall line 1 mm).
"""

from __future__ import annotations

import numpy as np
import pytest

from agloc.als.features import _PLAN_CELL_SPACINGS, _unit_rings

SPACING = 0.35
LENGTH = 20.0  # the west wall, x = 0, along y


def _west_edge_x(share: float, seed: int) -> float:
    """x of the regularised west edge of a 12 x 20 m roof whose west wall shows returns over ``share`` of
    its length (6 per 0.7 m bin, 3 cm noise); roof points on the along-track grid, the first row 0.05 m in."""
    rng = np.random.default_rng(seed)
    xs = np.arange(0.05, 12.0, SPACING)
    ys = np.arange(0.1, LENGTH, SPACING)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    roof = np.c_[gx.ravel(), gy.ravel()] + rng.normal(0.0, 0.03, (gx.size, 2))
    n_wall = int(6 * share * LENGTH / (2 * SPACING))
    wall = np.c_[rng.normal(0.0, 0.03, n_wall), rng.uniform(2.0, 2.0 + share * LENGTH, n_wall)]
    pts = np.concatenate([roof, wall])
    is_wall = np.r_[np.zeros(len(roof), bool), np.ones(n_wall, bool)]
    rings = _unit_rings(pts, is_wall, _PLAN_CELL_SPACINGS * SPACING, SPACING, 10.0)
    assert len(rings) == 1
    ring = rings[0][:-1]
    west = ring[ring[:, 0] < 1.0]
    assert len(west) == 2  # the two west corners
    # the edge's x where the returns are (y 2 m to 2 m + share * 20 m): there a wall line is measured
    (x0, y0), (x1, y1) = west
    y = 2.0 + 0.5 * share * LENGTH
    return float(x0 + (x1 - x0) * (y - y0) / (y1 - y0))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_wall_seen_over_a_quarter_of_its_length_places_the_edge(seed: int) -> None:
    x = _west_edge_x(0.25, seed)
    assert abs(x) < 0.015, x


def test_a_wall_unseen_leaves_the_edge_on_the_roof_points() -> None:
    # no wall return: the edge line through the outermost roof points (0.05 m in), moved out by their spread
    x = _west_edge_x(0.0, 4)
    assert -0.05 < x < 0.08, x
