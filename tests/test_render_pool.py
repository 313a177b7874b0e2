"""Camera frames rendered in worker processes are the same bytes, in the same order, as in-process."""

from __future__ import annotations

import io

import numpy as np
import pytest

from agloc.synthetic.render_pool import FrameSource
from agloc.synthetic.simulation import make_world
from agloc.synthetic.trajectory import PoseSampler


@pytest.fixture(scope="module")
def world_and_poses():  # noqa: ANN201 - a fixture
    w = make_world(60.0, 3, "urbannav", camera_rate_hz=2.0, margin_m=20.0)
    sampler = PoseSampler(w.motion, w.rig.T_imu_lidar @ np.linalg.inv(w.rig.T_cam_lidar))
    stamps = np.linspace(w.motion.stamps[0] + 1.0, w.motion.stamps[-1] - 1.0, 5)
    poses = sampler.poses(stamps)
    poses = np.concatenate([poses[:2], poses[1:2], poses[2:]])  # frame 2 repeats frame 1 (standing still)
    return w, poses


def test_workers_give_the_in_process_frames(world_and_poses) -> None:  # noqa: ANN001
    w, poses = world_and_poses
    mesh, layout, cam = w.scene.mesh("mls"), w.scene.layout, w.rig.camera
    local = list(FrameSource(mesh, layout, cam, poses, workers=0))
    with FrameSource(mesh, layout, cam, poses, workers=1, in_flight=2) as source:
        pooled = list(source)
    assert len(local) == len(pooled) == len(poses)
    for a, b in zip(local, pooled, strict=True):
        assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray)
        assert a.shape == (cam.height, cam.width, 3) and a.dtype == np.uint8
        assert np.array_equal(a, b)
    assert np.array_equal(local[1], local[2])  # the repeated pose, the same image
    assert not np.array_equal(local[0], local[1])  # the drive moved between frames 0 and 1


def test_jpeg_frames_decode_to_the_camera_size(world_and_poses) -> None:  # noqa: ANN001
    from PIL import Image

    w, poses = world_and_poses
    frames = list(FrameSource(w.scene.mesh("mls"), w.scene.layout, w.rig.camera, poses[:2], encoding="jpeg"))
    assert all(isinstance(f, bytes) and f[:2] == b"\xff\xd8" for f in frames)
    first = frames[0]
    assert isinstance(first, bytes)
    im = Image.open(io.BytesIO(first))
    assert im.size == (w.rig.camera.width, w.rig.camera.height)
