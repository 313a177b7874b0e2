"""ALS points projected onto ground images: the release's qualitative check.

``p_img = P · T_cam_lidar · T_map_lidar⁻¹ · p_als``: an ALS point in the city ENU (map) frame goes
into the ground LiDAR frame at the image's pose, then into the camera frame, then through the
plumb_bob distortion and the intrinsic matrix onto the image (u right, v down, pixel centres at
integer coordinates). Points are coloured by depth with the ``jet`` colormap, blue near and red far,
and drawn far to near so nearer points stay on top.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from agloc.trajectory import invert_T, transform_points


def project_points(
    points_map: np.ndarray,
    T_map_lidar: np.ndarray,
    T_cam_lidar: np.ndarray,
    K: np.ndarray,
    distortion: np.ndarray | None,
    width: int,
    height: int,
    min_depth_m: float = 0.5,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project map-frame points into an image.

    points_map: (N, 3) float64, metres, city ENU frame. T_map_lidar: (4, 4) image pose.
    T_cam_lidar: (4, 4). K: (3, 3). distortion: (5,) plumb_bob k1 k2 p1 p2 k3 or None.
    Returns uv (M, 2) float64 px, depth (M,) m (camera z), index (M,) int into points_map, for
    the points in front of the camera (z > min_depth_m) that land inside the image.
    """
    T_cam_map = np.asarray(T_cam_lidar) @ invert_T(np.asarray(T_map_lidar, dtype=np.float64))
    pc = transform_points(T_cam_map, np.asarray(points_map, dtype=np.float64))
    front = np.nonzero(pc[:, 2] > min_depth_m)[0]
    pc = pc[front]
    a = pc[:, 0] / pc[:, 2]
    b = pc[:, 1] / pc[:, 2]
    if distortion is not None and np.any(distortion):
        from agloc.io.undistort import distort_normalized  # the one plumb_bob, shared with the reader

        # beyond this normalised radius the polynomial folds back; such points are far outside the view
        keep = a * a + b * b < 4.0
        a, b, pc, front = a[keep], b[keep], pc[keep], front[keep]
        ab = distort_normalized(np.column_stack([a, b]), distortion)
        a, b = ab[:, 0], ab[:, 1]
    u = K[0, 0] * a + K[0, 1] * b + K[0, 2]
    v = K[1, 1] * b + K[1, 2]
    inside = (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    return np.column_stack([u[inside], v[inside]]), pc[inside, 2], front[inside]


def depth_colors(depth: np.ndarray, near_m: float | None = None, far_m: float | None = None) -> np.ndarray:
    """(M,) depths in metres -> (M, 3) uint8 RGB, blue at ``near_m`` to red at ``far_m``.

    near/far default to the 2nd and 98th percentiles of ``depth``.
    """
    from matplotlib import colormaps

    d = np.asarray(depth, dtype=np.float64)
    if d.size == 0:
        return np.zeros((0, 3), np.uint8)
    lo = float(np.percentile(d, 2)) if near_m is None else near_m
    hi = float(np.percentile(d, 98)) if far_m is None else far_m
    s = np.clip((d - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    rgba = colormaps["jet"](s)
    return np.round(rgba[:, :3] * 255).astype(np.uint8)


def overlay(image: np.ndarray, uv: np.ndarray, depth: np.ndarray, radius_px: int = 1) -> np.ndarray:
    """A copy of image (H, W, 3) uint8 with points drawn as (2r+1)-px squares coloured by depth."""
    out = np.array(image, dtype=np.uint8, copy=True)
    if len(uv) == 0:
        return out
    h, w = out.shape[:2]
    colors = depth_colors(depth)
    order = np.argsort(-depth, kind="stable")  # far first, near drawn last on top
    ui = np.rint(uv[order, 0]).astype(int)
    vi = np.rint(uv[order, 1]).astype(int)
    c = colors[order]
    for dv in range(-radius_px, radius_px + 1):
        for du in range(-radius_px, radius_px + 1):
            uu, vv = ui + du, vi + dv
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            out[vv[ok], uu[ok]] = c[ok]
    return out


def contact_sheet(images: Sequence[np.ndarray], columns: int = 4, thumb_width: int = 320) -> np.ndarray:
    """Thumbnails of (H, W, 3) uint8 images on a grid, row-major, black background."""
    from PIL import Image

    if not images:
        return np.zeros((1, 1, 3), np.uint8)
    thumbs = []
    for im in images:
        h, w = im.shape[:2]
        tw = min(thumb_width, w)
        th = max(1, round(h * tw / w))
        thumbs.append(np.asarray(Image.fromarray(im).resize((tw, th), Image.Resampling.BILINEAR)))
    cols = max(1, min(columns, len(thumbs)))
    rows = -(-len(thumbs) // cols)
    cw = max(t.shape[1] for t in thumbs)
    ch = max(t.shape[0] for t in thumbs)
    sheet = np.zeros((rows * ch, cols * cw, 3), np.uint8)
    for i, t in enumerate(thumbs):
        r, c = divmod(i, cols)
        sheet[r * ch:r * ch + t.shape[0], c * cw:c * cw + t.shape[1]] = t
    return sheet
