"""``agloc bag info``: a bag's topics against what a sensor profile expects."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from _bags import BagBuilder
from typer.testing import CliRunner

from agloc.cli import app
from agloc.io.msgdefs import INSPVAX_TYPE
from agloc.io.rosbag import bag_summary, check_profile
from agloc.sensors.profiles import get_profile

T0 = 1621218775.0


def _urbannav_bag(path: Path, with_camera: bool = True, camera_type: str = "sensor_msgs/msg/Image") -> Path:
    prof = get_profile("urbannav")
    b = BagBuilder()
    cols = {k: np.ones(4, np.float32) for k in ("x", "y", "z")}
    for k in range(3):
        t = T0 + 0.1 * k
        b.add(prof.lidar.topic, "sensor_msgs/msg/PointCloud2", t, b.pointcloud2(t, cols))
        b.add(prof.imu.topic, "sensor_msgs/msg/Imu", t, b.imu(t, (0, 0, 9.8), (0, 0, 0)))
        b.add(str(prof.reference.inspvax_topic), INSPVAX_TYPE, t, b.inspvax(t, 22.3, 114.2, 3.0))
        if with_camera:
            img = np.zeros((4, 4, 3), np.uint8)
            msg = b.image(t, img) if camera_type.endswith("/Image") else b.compressed(t, img)
            b.add(prof.camera.topic, camera_type, t, msg)
    return b.write(path)


def test_check_profile_statuses(tmp_path: Path) -> None:
    prof = get_profile("urbannav")
    ok = {c.role: c.status for c in check_profile(bag_summary(_urbannav_bag(tmp_path / "a.bag")), prof)}
    assert ok == {"lidar": "ok", "imu": "ok", "camera": "ok", "gnss+reference": "ok"}
    bad = _urbannav_bag(tmp_path / "b.bag", camera_type="sensor_msgs/msg/CompressedImage")
    st = {c.role: c.status for c in check_profile(bag_summary(bad), prof)}
    assert st["camera"] == "wrong type: sensor_msgs/msg/CompressedImage"


def test_bag_info_table_and_exit_codes(tmp_path: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["bag", "info", str(_urbannav_bag(tmp_path / "a.bag")), "--profile", "urbannav"])
    assert r.exit_code == 0, r.output
    assert "/velodyne_points" in r.output and "gnss+reference" in r.output and "10.00" in r.output
    r = runner.invoke(app, ["bag", "info", str(_urbannav_bag(tmp_path / "b.bag", with_camera=False))])
    assert r.exit_code == 1
    assert "MISSING" in r.output and "camera topic '/zed2/camera/left/image_raw'" in r.output
    r = runner.invoke(app, ["bag", "info", str(tmp_path / "none.bag")])
    assert r.exit_code == 1 and "bag not found" in r.output
    r = runner.invoke(app, ["bag", "info", str(tmp_path / "a.bag"), "--profile", "nope"])
    assert r.exit_code == 1 and "unknown sensor profile" in r.output
