"""Initial trajectories from INS attitude and from GNSS motion."""

from __future__ import annotations

import numpy as np
import pytest

from agloc.errors import AglocError
from agloc.frontend.ins import R_enu_imu, gnss_trajectory, ins_trajectory, rpy_from_R_enu_imu
from agloc.geo import EnuFrame
from agloc.sensors.data import GnssData, InsSolution

FRAME = EnuFrame(22.3, 114.17, 0.0)


def test_azimuth_convention() -> None:
    # Heading 0 = facing north: the IMU's x (forward) maps to ENU +y; heading 90 = east.
    np.testing.assert_allclose(R_enu_imu(np.array([[0.0, 0.0, 0.0]]))[0] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R_enu_imu(np.array([[0.0, 0.0, 90.0]]))[0] @ [1, 0, 0], [1, 0, 0], atol=1e-12)
    # Nose up (positive pitch) lifts the forward axis.
    assert (R_enu_imu(np.array([[0.0, 10.0, 90.0]]))[0] @ [1, 0, 0])[2] > 0.17
    # Positive roll (NovAtel: right side down) lifts the left axis.
    assert (R_enu_imu(np.array([[10.0, 0.0, 90.0]]))[0] @ [0, 1, 0])[2] > 0.17


def test_rpy_round_trip(rng: np.random.Generator) -> None:
    rpy = np.column_stack([rng.uniform(-20, 20, 50), rng.uniform(-20, 20, 50), rng.uniform(0, 360, 50)])
    back = rpy_from_R_enu_imu(R_enu_imu(rpy))
    np.testing.assert_allclose(back[:, :2], rpy[:, :2], atol=1e-9)
    np.testing.assert_allclose(np.mod(back[:, 2] - rpy[:, 2] + 180, 360) - 180, 0, atol=1e-9)


def test_ins_trajectory_positions() -> None:
    llh = FRAME.enu_to_geodetic(np.array([[0.0, 0, 0], [10.0, 0, 0], [20.0, 0, 1]]))
    ins = InsSolution(np.array([0.0, 1.0, 2.0]), llh[:, 0], llh[:, 1], llh[:, 2], np.array([[0, 0, 90.0]] * 3))
    traj = ins_trajectory(ins, FRAME)
    np.testing.assert_allclose(traj.positions, [[0, 0, 0], [10, 0, 0], [20, 0, 1]], atol=1e-6)
    with pytest.raises(AglocError, match="fewer than two"):
        ins_trajectory(InsSolution(np.zeros(1), llh[:1, 0], llh[:1, 1], llh[:1, 2], np.zeros((1, 3))), FRAME)


def test_gnss_heading_from_motion_and_stops() -> None:
    t = np.arange(0.0, 60.0, 1.0)
    x = np.where(t < 30, 5.0 * t, 150.0)  # drive east at 5 m/s, then stop
    p = np.column_stack([x, np.zeros_like(t), np.zeros_like(t)])
    llh = FRAME.enu_to_geodetic(p)
    g = GnssData(t, llh[:, 0], llh[:, 1], llh[:, 2], np.tile(np.eye(3), (len(t), 1, 1)), np.zeros(len(t), np.int8))
    traj = gnss_trajectory(g, FRAME)
    fwd = traj.poses[:, :3, 0]
    assert np.all(fwd[:, 0] > 0.99), "heading east while moving and kept during the stop"
    assert np.abs(traj.positions[10, 0] - 50.0) < 1.0
