"""pair_by_view against the plain reading of its definition, on seeded scenes full of close calls.

The fast path decides boxes of points whole and projects only the points of boxes across a boundary
of the view; these tests hold it to the definition point by point: points within a hair of the
image border, of the range sphere and of the nearest depth, clusters straddling those boundaries,
small cells (many close calls), exact ties made on purpose, three lenses.
"""

from __future__ import annotations

import numpy as np
import pytest

import agloc.release.package as pkg
from agloc.io import release_files as rf
from agloc.release.package import pair_by_view
from agloc.release.projection import project_points
from agloc.trajectory import invert_T, make_T

SIZE_M = 5.0  # small cells: a view holds many, so runners-up are often close
RANGE_M = 30.0


def _view_counts(poses: np.ndarray, calib: rf.Calibration, points: np.ndarray, size_m: float,
                 range_m: float) -> list[dict[tuple[int, int], int]]:
    """Per image, the in-view points of each cell: every point tested (range, then ``project_points``)."""
    out = []
    for T in poses:
        cam = (T @ invert_T(calib.T_cam_lidar))[:3, 3]
        d = points - cam
        near = np.nonzero(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2] <= range_m * range_m)[0]
        _, _, idx = project_points(points[near], T, calib.T_cam_lidar, calib.K, calib.distortion, calib.width,
                                   calib.height)
        seen, n_seen = np.unique(np.floor(points[near[idx], :2] / size_m).astype(np.int64), axis=0,
                                 return_counts=True)
        out.append({(int(i), int(j)): int(n) for (i, j), n in zip(seen, n_seen, strict=True)})
    return out


def reference(poses: np.ndarray, calib: rf.Calibration, points: np.ndarray, size_m: float, range_m: float,
              views: list[dict[tuple[int, int], int]] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The definition, plainly: every point tested, cells counted in a dict, ties broken in Python
    (``views``: the ``_view_counts`` of these inputs if already made)."""
    cells, in_view, in_cell = [], [], []
    if views is None:
        views = _view_counts(poses, calib, points, size_m, range_m)
    for T, counts in zip(poses, views, strict=True):
        cam = (T @ invert_T(calib.T_cam_lidar))[:3, 3]
        own = (int(np.floor(cam[0] / size_m)), int(np.floor(cam[1] / size_m)))
        if not counts:
            cells.append(own)
            in_view.append(0)
            in_cell.append(0)
            continue
        top = max(counts.values())
        tied = sorted(c for c, n in counts.items() if n == top)
        cells.append(own if own in tied else tied[0])
        in_view.append(sum(counts.values()))
        in_cell.append(top)
    return np.array(cells, np.int64).reshape(-1, 2), np.array(in_view), np.array(in_cell)


def _calib(kind: str) -> rf.Calibration:
    # the LiDAR looks along +x, the camera along the LiDAR's x axis (z_cam = x_lidar), as in the rigs
    T_cam_lidar = make_T(np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]), np.array([0.02, 0.11, -0.28]))
    if kind == "plumb_bob":  # a strong lens with every term, and skew
        K = np.array([[180.0, 0.8, 159.3], [0, 176.0, 121.9], [0, 0, 1]])
        return rf.Calibration(320, 240, K, "plumb_bob", np.array([-0.21, 0.05, 0.002, -0.0015, -0.004]), T_cam_lidar)
    if kind == "mild":  # the synthetic rigs' lens at a small size
        K = np.array([[66.0, 0, 83.9], [0, 66.0, 46.2], [0, 0, 1]])
        return rf.Calibration(168, 94, K, "plumb_bob", np.array([-0.04, 0.012, 0.0006, -0.0004, 0.0]), T_cam_lidar)
    K = np.array([[120.0, 0, 99.5], [0, 120.0, 74.5], [0, 0, 1]])
    return rf.Calibration(200, 150, K, "none", np.zeros(5), T_cam_lidar)


def _undistort(ad: np.ndarray, bd: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised coordinates whose plumb_bob image is (ad, bd) (fixed-point iteration)."""
    k1, k2, p1, p2, k3 = dist
    a, b = ad.copy(), bd.copy()
    for _ in range(100):
        r2 = a * a + b * b
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 ** 3
        a_new = (ad - 2 * p1 * a * b - p2 * (r2 + 2 * a * a)) / radial
        b_new = (bd - p1 * (r2 + 2 * b * b) - 2 * p2 * a * b) / radial
        done = max(np.abs(a_new - a).max(initial=0), np.abs(b_new - b).max(initial=0)) < 1e-15
        a, b = a_new, b_new
        if done:
            break
    return a, b


def _at_pixels(u: np.ndarray, v: np.ndarray, depth: np.ndarray, T_map_lidar: np.ndarray,
               calib: rf.Calibration) -> np.ndarray:
    """(N, 3) map points that project to pixels (u, v) at camera depths ``depth``."""
    Ki = np.linalg.inv(calib.K)
    ab = np.column_stack([u, v, np.ones_like(u)]) @ Ki.T
    a, b = ab[:, 0], ab[:, 1]
    if np.any(calib.distortion):
        a, b = _undistort(a, b, calib.distortion)
    p_cam = np.column_stack([a * depth, b * depth, depth])
    T_map_cam = T_map_lidar @ invert_T(calib.T_cam_lidar)
    return p_cam @ T_map_cam[:3, :3].T + T_map_cam[:3, 3]


def _poses(rng: np.random.Generator, n: int) -> np.ndarray:
    """LiDAR poses over the scene: random headings, some pitch and roll, some at cell corners."""
    out = []
    for k in range(n):
        xy = rng.uniform(5, 55, 2)
        if k % 4 == 0:
            xy = np.round(xy / SIZE_M) * SIZE_M + rng.normal(0, 0.05, 2)  # at a cell corner
        yaw, pitch, roll = rng.uniform(-np.pi, np.pi), rng.normal(0, 0.25), rng.normal(0, 0.1)
        cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        out.append(make_T(Rz @ Ry @ Rx, np.array([xy[0], xy[1], rng.uniform(1.2, 2.5)])))
    return np.asarray(out)


def _scene(rng: np.random.Generator, poses: np.ndarray, calib: rf.Calibration) -> np.ndarray:
    """A ground with box buildings, plus points on every boundary of some of the views."""
    ground = np.column_stack([rng.uniform(-20, 80, 9000), rng.uniform(-20, 80, 9000), rng.normal(0, 0.05, 9000)])
    parts = [ground]
    for _ in range(14):
        c = rng.uniform(0, 60, 2)
        half = rng.uniform(1, 4, 2)
        n = 700
        parts.append(np.column_stack([rng.uniform(c[0] - half[0], c[0] + half[0], n),
                                      rng.uniform(c[1] - half[1], c[1] + half[1], n), rng.uniform(0, 12, n)]))
    # points on cell boundaries exactly
    parts.append(np.column_stack([np.repeat(np.arange(0, 60, SIZE_M), 20), rng.uniform(0, 60, 240),
                                  rng.uniform(0, 5, 240)]))
    w, h = calib.width, calib.height
    n = 120
    for T in poses[::3]:
        u, v, depth = [], [], []
        for eps in (1e-3, 1e-6):
            for side in range(4):  # a hair inside and outside each image border
                s = rng.choice([-eps, eps], n)
                along_u, along_v = rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)
                u.append([-0.5 + s, w - 0.5 + s, along_u, along_u][side])
                v.append([along_v, along_v, -0.5 + s, h - 0.5 + s][side])
                depth.append(rng.uniform(0.6, RANGE_M, n))
        # a dense cluster straddling the right border at one depth (one box, half in, half out)
        u.append(w - 0.5 + rng.uniform(-0.01, 0.01, 300))
        v.append(rng.uniform(10, 20, 300))
        depth.append(8.0 + rng.uniform(0, 0.3, 300))
        # a hair either side of the nearest depth
        uu, vv = rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)
        u.append(uu)
        v.append(vv)
        depth.append(0.5 + rng.choice([-1e-9, 1e-9, 1e-6, -1e-6], n))
        parts.append(_at_pixels(np.concatenate(u), np.concatenate(v), np.concatenate(depth), T, calib))
        # a hair inside and outside the range sphere, on rays through the image
        cam = (T @ invert_T(calib.T_cam_lidar))[:3, 3]
        ray = parts[-1][-n:] - cam
        ray /= np.linalg.norm(ray, axis=1)[:, None]
        parts.append(cam + ray * (RANGE_M * (1 + rng.choice([-1e-9, 1e-9, -1e-12, 1e-12], n)))[:, None])
    return np.vstack(parts)


@pytest.mark.parametrize(("lens", "boxes"), [("plumb_bob", (8.0, 2.0)), ("mild", (8.0, 2.0)), ("none", (8.0, 2.0)),
                                             ("plumb_bob", (3.0, 0.5))])
def test_fast_pairing_equals_the_definition(lens, boxes, monkeypatch):
    rng = np.random.default_rng(19)
    calib = _calib(lens)
    poses = _poses(rng, 60)
    pts = _scene(rng, poses, calib)
    away = make_T(np.eye(3), np.array([200.0, 30.0, 1.5]))  # far east of the scene, looking east: sees nothing
    poses = np.concatenate([poses, away[None]])
    monkeypatch.setattr(pkg, "_PAIR_BOX_M", boxes)
    got = pair_by_view(poses, calib, pts, SIZE_M, RANGE_M)
    views = _view_counts(poses, calib, pts, SIZE_M, RANGE_M)
    want = reference(poses, calib, pts, SIZE_M, RANGE_M, views)
    for g, w in zip(got, want, strict=True):
        assert np.array_equal(g, w)
    # the scene holds what the test is for: views seeing many cells, close calls, fallbacks
    in_view = want[1]
    assert np.sum(in_view > 0) >= 40 and np.sum(in_view == 0) >= 1
    close = 0
    for counts in views:
        n = sorted(counts.values())
        close += len(n) > 1 and n[-1] - n[-2] <= 0.05 * n[-1]  # the runner-up within 5 %
    assert close >= 4


def _tie(points: np.ndarray, T: np.ndarray, calib: rf.Calibration, keep: tuple[tuple[int, int], tuple[int, int]],
         rng: np.random.Generator) -> np.ndarray:
    """``points`` less some points in view, so that cells ``keep`` tie as the most seen."""
    cam = (T @ invert_T(calib.T_cam_lidar))[:3, 3]
    near = np.nonzero(((points - cam) ** 2).sum(axis=1) <= RANGE_M ** 2)[0]
    _, _, idx = project_points(points[near], T, calib.T_cam_lidar, calib.K, calib.distortion, calib.width,
                               calib.height)
    seen = near[idx]
    cell = np.floor(points[seen, :2] / SIZE_M).astype(int)
    in_a = seen[np.all(cell == keep[0], axis=1)]
    in_b = seen[np.all(cell == keep[1], axis=1)]
    n = min(len(in_a), len(in_b))
    others = seen[~(np.all(cell == keep[0], axis=1) | np.all(cell == keep[1], axis=1))]
    # the two kept cells hold n each; every other cell keeps fewer than n
    drop = [rng.permutation(in_a)[n:], rng.permutation(in_b)[n:]]
    oc = np.floor(points[others, :2] / SIZE_M).astype(int)
    for c in np.unique(oc, axis=0):
        members = others[np.all(oc == c, axis=1)]
        drop.append(rng.permutation(members)[max(0, n - 1):])
    mask = np.ones(len(points), bool)
    mask[np.concatenate(drop)] = False
    return points[mask]


def test_exact_ties_go_to_the_camera_cell_then_the_lowest_cell():
    rng = np.random.default_rng(7)
    calib = _calib("mild")
    poses = _poses(rng, 60)
    pts = _scene(rng, poses, calib)
    cam_cells, _, _ = reference(poses, calib, np.zeros((0, 3)), SIZE_M, RANGE_M)  # the fallbacks: own cells
    done = {"camera cell": 0, "lowest": 0}
    for k, T in enumerate(poses):
        cam = (T @ invert_T(calib.T_cam_lidar))[:3, 3]
        near = np.nonzero(((pts - cam) ** 2).sum(axis=1) <= RANGE_M ** 2)[0]
        _, _, idx = project_points(pts[near], T, calib.T_cam_lidar, calib.K, calib.distortion, calib.width,
                                   calib.height)
        cells, counts = np.unique(np.floor(pts[near[idx], :2] / SIZE_M).astype(int), axis=0, return_counts=True)
        big = [tuple(c) for c, n in zip(cells.tolist(), counts, strict=True) if n >= 20]
        own = tuple(cam_cells[k].tolist())
        lower = [c for c in big if c < own]
        if own in big and lower and done["camera cell"] < 4:
            pair, case = (own, lower[0]), "camera cell"  # the lowest rule alone would pick lower[0]
        elif len([c for c in big if c != own]) >= 2 and done["lowest"] < 4:
            pair, case = tuple(sorted(c for c in big if c != own)[-2:]), "lowest"
        else:
            continue
        tied = _tie(pts, T, calib, pair, rng)  # type: ignore[arg-type]
        got = pair_by_view(T[None], calib, tied, SIZE_M, RANGE_M)
        want = reference(T[None], calib, tied, SIZE_M, RANGE_M)
        for g, w in zip(got, want, strict=True):
            assert np.array_equal(g, w)
        assert tuple(got[0][0].tolist()) == (own if case == "camera cell" else min(pair))
        done[case] += 1
    assert done == {"camera cell": 4, "lowest": 4}


def test_no_point_in_view_and_empty_cloud_fall_back_to_the_camera_cell():
    calib = _calib("plumb_bob")
    T = make_T(np.eye(3), np.array([12.0, 7.0, 1.5]))
    behind = np.array([[5.0, 7.0, 1.0], [11.0, 7.0, 1.5]])  # behind the camera (it looks along +x)
    for pts in (behind, np.zeros((0, 3))):
        cells, in_view, in_cell = pair_by_view(T[None], calib, pts, SIZE_M, RANGE_M)
        assert cells.tolist() == [[2, 1]] and in_view.tolist() == [0] and in_cell.tolist() == [0]
