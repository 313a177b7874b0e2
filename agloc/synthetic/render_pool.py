"""Camera frames rendered in worker processes, delivered in order with a bounded number in flight.

At 10–15 Hz the camera is the simulator's largest cost: each frame is a ray cast of every pixel
plus texture and shading, and most of that is single-threaded numpy. Worker processes (spawned,
not forked: open3d's thread pool does not survive a fork) render frames ahead while the main
process simulates the LiDAR and writes the bag. Rendering has no randomness, so the frames are the
same bytes whatever the number of workers.

A frame whose pose equals the previous one (the vehicle standing at a junction) is not rendered
again: the renderer would return the same image.
"""

from __future__ import annotations

import io
import multiprocessing as mp
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Literal

import numpy as np

from agloc.synthetic.camera import CameraModel, Renderer
from agloc.synthetic.scene import CityLayout, SceneMesh

Encoding = Literal["rgb", "jpeg"]
"""What a frame is delivered as: "rgb" (H, W, 3) uint8, or "jpeg" bytes (quality 90)."""

_worker_renderer: Renderer | None = None


def _bare_mesh(mesh: SceneMesh) -> SceneMesh:
    """The mesh without its open3d ray caster (which cannot be pickled to a worker)."""
    return SceneMesh(mesh.vertices, mesh.triangles, mesh.material, mesh.object_id, mesh.tangent)


def _init_worker(mesh: SceneMesh, layout: CityLayout, camera: CameraModel) -> None:
    global _worker_renderer
    _worker_renderer = Renderer(mesh, layout, camera, cast_threads=1)


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 RGB image."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _frame(renderer: Renderer, T_map_cam: np.ndarray, encoding: Encoding) -> np.ndarray | bytes:
    rgb = renderer.render(T_map_cam, geometry=False).rgb
    return encode_jpeg(rgb) if encoding == "jpeg" else rgb


def _render_in_worker(T_map_cam: np.ndarray, encoding: Encoding) -> np.ndarray | bytes:
    assert _worker_renderer is not None, "render worker not initialised"
    return _frame(_worker_renderer, T_map_cam, encoding)


def render_frames(mesh: SceneMesh, layout: CityLayout, camera: CameraModel, poses_map_cam: np.ndarray, *,
                  encoding: Encoding = "rgb", workers: int = 0, in_flight: int = 8) -> Iterator[np.ndarray | bytes]:
    """The frames of camera poses ``poses_map_cam`` (N, 4, 4), in order.

    ``workers`` 0 renders in this process; otherwise that many spawned processes render up to
    ``in_flight`` frames ahead (so memory stays bounded however slowly the frames are consumed).
    """
    poses = np.asarray(poses_map_cam, np.float64)
    # frame k repeats frame src[k] when the pose is unchanged (a standing vehicle)
    same = np.zeros(len(poses), bool)
    if len(poses) > 1:
        same[1:] = np.all(poses[1:] == poses[:-1], axis=(1, 2))
    if workers <= 0:
        renderer = Renderer(mesh, layout, camera)
        last: np.ndarray | bytes | None = None
        for k in range(len(poses)):
            if not same[k] or last is None:
                last = _frame(renderer, poses[k], encoding)
            yield last
        return
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(_bare_mesh(mesh), layout, camera)) as pool:
        pending: deque[Future[np.ndarray | bytes] | None] = deque()
        nxt = 0
        last_future: Future[np.ndarray | bytes] | None = None
        for k in range(len(poses)):
            while nxt < len(poses) and len(pending) < in_flight:
                if same[nxt] and nxt > 0:
                    pending.append(None)  # the previous frame again
                else:
                    pending.append(pool.submit(_render_in_worker, poses[nxt], encoding))
                nxt += 1
            fut = pending.popleft()
            if fut is None:
                assert last_future is not None or k == 0
                fut = last_future
            assert fut is not None
            last_future = fut
            yield fut.result()
