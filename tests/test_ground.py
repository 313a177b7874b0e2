"""MLS ground segmentation: precision and recall on ray-cast sloped streets, edge cases."""

from __future__ import annotations

import numpy as np
import pytest
from _scene_frontend import Drive, SpinningLidar, make_street, simulate_scan

from agloc.errors import AglocError
from agloc.frontend.ground import segment_ground

LIDAR = SpinningLidar(columns=768)


def _scores(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    tp = float((pred & truth).sum())
    return tp / max(float(pred.sum()), 1.0), tp / max(float(truth.sum()), 1.0)


@pytest.mark.parametrize(
    ("grade", "grade_start_m", "cross_slope", "t"),
    [
        (0.10, 20.0, 0.0, 0.0),   # a 10 % ramp starting 20 m ahead
        (-0.10, 10.0, 0.0, 0.5),  # going down a 10 % slope
        (0.10, -200.0, 0.03, 1.0),  # already on a 10 % grade with a 3 % camber
    ],
)
@pytest.mark.parametrize("hint", [None, 1.8])
def test_precision_recall_on_sloped_street(grade: float, grade_start_m: float, cross_slope: float,
                                           t: float, hint: float | None) -> None:
    street = make_street(seed=11, grade=grade, grade_start_m=grade_start_m, cross_slope=cross_slope)
    scan, truth = simulate_scan(street, Drive(street), t, LIDAR, np.random.default_rng(2))
    pred = segment_ground(scan.points_lidar, sensor_height_hint=hint)
    assert pred.shape == truth.shape and pred.dtype == bool
    precision, recall = _scores(pred, truth)
    assert precision > 0.95
    assert recall > 0.95


def test_local_planes_follow_a_change_of_grade() -> None:
    """With one global plane the far part of a ramp is lost; the local cells keep it."""
    street = make_street(seed=12, grade=0.10, grade_start_m=15.0)
    scan, truth = simulate_scan(street, Drive(street), 0.0, LIDAR, np.random.default_rng(3))
    far = np.linalg.norm(scan.points_lidar[:, :2], axis=1) > 35.0
    local = segment_ground(scan.points_lidar)
    single = segment_ground(scan.points_lidar, cell_m=1e4)
    _, rec_local = _scores(local[far], truth[far])
    _, rec_single = _scores(single[far], truth[far])
    assert rec_local > 0.75
    assert rec_local > rec_single + 0.05


def test_deterministic_for_a_seed_and_ignores_nan() -> None:
    street = make_street(seed=13)
    scan, truth = simulate_scan(street, Drive(street), 0.0, LIDAR, np.random.default_rng(4))
    pts = scan.points_lidar.astype(np.float64)
    pts[::97] = np.nan
    a = segment_ground(pts, rng_seed=5)
    b = segment_ground(pts, rng_seed=5)
    np.testing.assert_array_equal(a, b)
    assert not a[::97].any()
    precision, recall = _scores(a, truth)
    assert precision > 0.95 and recall > 0.95


def test_no_ground_in_a_cloud_of_walls_and_tiny_inputs() -> None:
    rng = np.random.default_rng(6)
    wall = np.column_stack([rng.uniform(-10, 10, 3000), np.full(3000, 5.0) + rng.normal(0, 0.01, 3000),
                            rng.uniform(-2, 10, 3000)])
    assert not segment_ground(wall).any()
    assert segment_ground(np.zeros((0, 3))).shape == (0,)
    assert not segment_ground(rng.normal(size=(10, 3))).any()


def test_bad_shape_is_an_error() -> None:
    with pytest.raises(AglocError, match=r"shape \(N, 3\)"):
        segment_ground(np.zeros((10, 2)))
