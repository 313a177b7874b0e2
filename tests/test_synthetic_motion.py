"""The simulator's body sway, vibration and GNSS outages (issue 27's hold-out drives): each does what it says,
and a drive without them is the drive it was before they existed."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agloc.errors import ConfigError
from agloc.synthetic.trajectory import DriveParams, TrueMotion, drive, plan_route


def _drive(seed: int, **params: Any) -> TrueMotion:
    from agloc.synthetic.scene import build_scene

    rng = np.random.default_rng(seed)
    route = plan_route(200.0, rng)
    lay = build_scene(route, rng, margin_m=10.0).layout
    return drive(route, lay.warp, lay.terrain, lay.terrain_gradient, 200.0, 100.0, 0.0, rng, DriveParams(**params))


def _rpy_difference_deg(a: TrueMotion, b: TrueMotion) -> np.ndarray:
    """(N, 3) rotation of b relative to a in a's body axes, deg."""
    Ra, Rb = Rotation.from_matrix(a.T_map_imu[:, :3, :3]), Rotation.from_matrix(b.T_map_imu[:, :3, :3])
    return np.degrees((Ra.inv() * Rb).as_rotvec())


def test_sway_rolls_and_pitches_the_body_slowly_and_vibration_shakes_it() -> None:
    base = _drive(5)
    again = _drive(5, body_oscillation_deg=0.0, vibration_deg=0.0)
    np.testing.assert_array_equal(base.T_map_imu, again.T_map_imu)  # off: no extra draw, same drive

    sway = _drive(5, body_oscillation_deg=0.3)
    np.testing.assert_array_equal(sway.T_map_imu[:, :3, 3], base.T_map_imu[:, :3, 3])  # attitude only
    d = _rpy_difference_deg(base, sway)
    rms = np.sqrt(np.mean(d**2, axis=0))
    assert rms[0] == pytest.approx(0.3, rel=0.35) and rms[1] == pytest.approx(0.3, rel=0.35), rms
    assert rms[2] < 0.02, rms  # about the body's roll and pitch axes, not its yaw
    spec = np.abs(np.fft.rfft(d[:, 0])) ** 2
    f = np.fft.rfftfreq(len(d), 0.01)
    assert spec[(f >= 0.08) & (f <= 1.2)].sum() > 0.95 * spec.sum()  # 0.1-1 Hz

    shake = _drive(5, vibration_deg=0.02)
    v = _rpy_difference_deg(base, shake)
    np.testing.assert_allclose(np.sqrt(np.mean(v**2, axis=0)), 0.02, rtol=0.2)
    spec = np.abs(np.fft.rfft(v[:, 1])) ** 2
    f = np.fft.rfftfreq(len(v), 0.01)
    assert spec[(f >= 7.9) & (f <= 20.1)].sum() > 0.99 * spec.sum()
    # the rates the IMU measures follow the shaken attitude
    assert np.abs(shake.omega_imu - base.omega_imu).max() > 0.01


def test_motion_options_are_checked() -> None:
    from agloc.synthetic.simulation import make_world

    with pytest.raises(ConfigError, match="body_oscillation_deg must be within 0..2 deg"):
        make_world(100.0, 1, "urbannav", body_oscillation_deg=5.0)
    with pytest.raises(ConfigError, match="vibration_deg must be within 0..2 deg"):
        make_world(100.0, 1, "urbannav", vibration_deg=-0.1)


def test_gnss_outage_spans_have_no_fix(tmp_path: Path) -> None:
    import yaml

    from agloc.synthetic import simulate

    simulate(tmp_path, length_m=60.0, seed=3, profile="urbannav", margin_m=30.0, als_spacing_m=0.45,
             camera_rate_hz=1.0, lidar_azimuth_step_deg=3.0, render_workers=0, gnss_outages=[(5.0, 10.0)])
    gaps = yaml.safe_load((tmp_path / "truth" / "seq01" / "gaps.yaml").read_text())
    (a, b), = gaps["gnss_outages"]
    g = np.genfromtxt(tmp_path / "truth" / "seq01" / "gnss.csv", delimiter=",", names=True)
    inside = (g["t"] >= a) & (g["t"] < b)
    assert inside.sum() == 10 and (g["status"][inside] == -1).all()
    assert (g["status"][~inside] == 0).mean() > 0.5  # fixes outside, as the sky allows
