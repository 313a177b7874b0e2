"""ALS -> image projection: p_img = P · T_cam_lidar · T_map_lidar⁻¹ · p_als, depth colours, overlay."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from agloc.release.projection import contact_sheet, depth_colors, overlay, project_points
from agloc.trajectory import invert_T, make_T

K = np.array([[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])
T_CAM_LIDAR = make_T(np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0.0]]), np.array([0.0, 0.1, -0.3]))


def test_matches_the_paper_formula(rng):
    T_map_lidar = make_T(Rotation.from_euler("z", 30, degrees=True).as_matrix(), np.array([100.0, -50.0, 2.0]))
    # points 5..30 m ahead of the camera, spread in view
    cam = np.column_stack([rng.uniform(-2, 2, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(5, 30, 50)])
    T_map_cam = T_map_lidar @ invert_T(T_CAM_LIDAR)
    pts_map = cam @ T_map_cam[:3, :3].T + T_map_cam[:3, 3]
    uv, depth, idx = project_points(pts_map, T_map_lidar, T_CAM_LIDAR, K, None, 128, 96)
    # the formula, in homogeneous coordinates
    ph = np.column_stack([pts_map, np.ones(len(pts_map))])
    p = (K @ (T_CAM_LIDAR @ np.linalg.inv(T_map_lidar) @ ph.T)[:3]).T
    expect = p[:, :2] / p[:, 2:3]
    assert np.allclose(uv, expect[idx], atol=1e-9)
    assert np.allclose(depth, cam[idx, 2])
    inside = (expect[:, 0] >= -0.5) & (expect[:, 0] < 127.5) & (expect[:, 1] >= -0.5) & (expect[:, 1] < 95.5)
    assert set(idx.tolist()) == set(np.nonzero(inside)[0].tolist())


def test_optical_axis_hits_principal_point_and_behind_is_dropped():
    T = np.eye(4)
    # LiDAR x forward: the camera sits 0.3 m ahead and 0.1 m above the LiDAR origin
    pts = np.array([[10.3, 0.0, 0.1], [-10.0, 0.0, 0.0]])
    uv, depth, idx = project_points(pts, T, T_CAM_LIDAR, K, np.array([-0.2, 0.05, 0, 0, 0]), 128, 96)
    assert idx.tolist() == [0]
    assert np.allclose(uv[0], [63.5, 47.5]) and np.isclose(depth[0], 10.0)


def test_plumb_bob_distortion_applied():
    dist = np.array([-0.2, 0.05, 0.001, -0.002, 0.0])
    T_cam = np.eye(4)
    a, b = 0.3, -0.2
    pts = np.array([[a * 10, b * 10, 10.0]])
    uv, _, _ = project_points(pts, np.eye(4), T_cam, K, dist, 128, 96)
    r2 = a * a + b * b
    radial = 1 + dist[0] * r2 + dist[1] * r2 ** 2
    ad = a * radial + 2 * dist[2] * a * b + dist[3] * (r2 + 2 * a * a)
    bd = b * radial + dist[2] * (r2 + 2 * b * b) + 2 * dist[3] * a * b
    assert np.allclose(uv[0], [100 * ad + 63.5, 100 * bd + 47.5])


def test_depth_colours_blue_near_red_far():
    c = depth_colors(np.array([1.0, 50.0, 100.0]), near_m=1.0, far_m=100.0)
    assert c[0, 2] > 100 and c[0, 0] < 50      # near: blue
    assert c[2, 0] > 100 and c[2, 2] < 50      # far: red


def test_overlay_draws_near_on_top_and_contact_sheet_tiles():
    img = np.zeros((20, 20, 3), np.uint8)
    uv = np.array([[10.0, 10.0], [10.0, 10.0]])
    out = overlay(img, uv, np.array([50.0, 2.0]), radius_px=0)
    assert out[10, 10, 2] > out[10, 10, 0]     # the near (blue) point wins
    assert img.sum() == 0                      # the input is not modified
    sheet = contact_sheet([out] * 5, columns=2, thumb_width=20)
    assert sheet.shape == (60, 40, 3)
