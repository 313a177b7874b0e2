"""Accuracy of the released image poses on each platform the paper names, small and seeded.

A short city per platform (a vehicle with a tactical IMU whose bag has an IMU gap and a LiDAR gap, a
vehicle with a MEMS IMU and a camera whose clock is offset from the LiDAR's, the helmet with the
Mid-360's Livox CustomMsg clouds and a walker's head motion), built end to end without Prefect and compared with the truth at each
image's capture time, in the ALS frame (the ALS is shifted by a known offset). The full-size table
is ``benchmarks/bench_accuracy.py``; these keep each platform from regressing.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from agloc.bench.evaluation import load_release_trajectory, position_errors, reference_at, rotation_errors_deg
from agloc.build.context import SequenceContext
from agloc.build.pipeline import run_sequence

pytestmark = pytest.mark.slow

OFFSET = (1.2, -0.8, 0.3)
HELMET_M = 50.0  # a walk at ~1.4 m/s: 50 m is ~35 s of Mid-360 sweeps, two 25 m submaps and their overlap

# (profile, IMU grade, camera clock offset s, drive m, bounds: position mean/max m, rotation mean/max deg,
#  gaps: the urbannav drive also has a 3 s IMU gap and a 1.5 s LiDAR gap, checked as spans and flagged images)
CASES = [
    ("urbannav", "tactical", 0.0, 120.0, (0.04, 0.12, 0.05, 0.20), True),
    ("urbanloco", "mems", 0.015, 120.0, (0.04, 0.12, 0.06, 0.25), False),
    ("helmet", None, 0.01, HELMET_M, (0.02, 0.04, 0.03, 0.08), False),
]
# the lowest RMS error / sigma per profile (position, rotation): the helmet's odometry and ALS weights are its
# platform's (agloc.sensors.profiles.PLATFORM_PROCESSING). On this walk, with the ALS simulator's draws per pulse
# (its 3 registrations' errors decide it: the old single stream gave 0.77 / 0.95 here): 0.94 / 0.51, with a
# vehicle's weights (odometry 1, ALS 0.12, shared ALS error 10 mm) 0.53 / 0.37: sigmas too wide for the walker.
# Since near-vertical ALS surfaces have their seen side (2026-12-25) the walk's registrations err less (position
# mean 0.0031 -> 0.0022 m) against the same sigmas: 0.61 / 0.66 with its platform's weights, 0.47 / 0.49 with a
# vehicle's today (0.62 / 0.48 before), so the position floor moved from 0.65 to 0.55, between the two
RMS_FLOOR = {"helmet": (0.55, 0.45)}
IMU_GAP, LIDAR_GAP = (12.0, 3.0), (20.0, 1.5)  # (start s after the drive's start, duration s)


@pytest.mark.parametrize(("profile", "grade", "cam_offset", "length", "bounds", "gaps"), CASES,
                         ids=[c[0] + "-" + str(c[1]) for c in CASES])
def test_platform_accuracy(tmp_path: Path, profile: str, grade: str | None, cam_offset: float, length: float,
                           bounds: tuple[float, float, float, float], gaps: bool) -> None:
    from agloc.synthetic import simulate

    city = tmp_path / "city"
    extra: dict[str, Any] = {"imu_gaps": [IMU_GAP], "lidar_gaps": [LIDAR_GAP]} if gaps else {}
    simulate(city, length_m=length, seed=11, profile=profile, imu_grade=grade, margin_m=50.0, als_spacing_m=0.35,
             camera_rate_hz=4.0 if gaps else 2.0, lidar_azimuth_step_deg=2.0, als_offset_enu=OFFSET,
             epoch_change=0.1, camera_time_offset_s=cam_offset, **extra)
    doc = yaml.safe_load((city / "city.yaml").read_text())
    doc.setdefault("processing", {}).setdefault("submaps", {}).update({"length_m": 25.0, "overlap_m": 12.5})
    (city / "city.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    ctx = SequenceContext(city / "city.yaml", "seq01", tmp_path / "work")
    run_sequence(ctx, tmp_path / "release")

    seq = tmp_path / "release" / "synthetic" / "seq01"
    est = load_release_trajectory(seq)
    assert len(est) > 10
    ref = reference_at(city / "truth", "seq01", est.stamps)
    pe, re = position_errors(est, ref), rotation_errors_deg(est, ref)
    sig = np.loadtxt(seq / "poses_sigma.txt", ndmin=2)
    quality = json.loads(ctx.layout.quality.read_text())
    flagged = _flags_at(quality, est.stamps)
    if gaps:
        _check_gaps(city, quality, est.stamps, pe)
    else:
        assert not flagged.any(), quality["spans"]
    # accuracy and sigmas of the images the graph constrains (a flagged image's sigma says it is not)
    keep = ~flagged
    pe, re, sig = pe[keep], re[keep], sig[keep]
    p_mean, p_max, r_mean, r_max = bounds
    cov_p, cov_r = np.mean(pe <= 2 * sig[:, 0]), np.mean(re <= 2 * sig[:, 1])
    z_p, z_r = np.sqrt(np.mean((pe / sig[:, 0]) ** 2)), np.sqrt(np.mean((re / sig[:, 1]) ** 2))
    msg = (f"{profile}: position mean {pe.mean():.4f} max {pe.max():.4f}, rotation mean {re.mean():.4f} max "
           f"{re.max():.4f}; within 2 sigma {cov_p:.3f} / {cov_r:.3f}, rms error/sigma {z_p:.2f} / {z_r:.2f}")
    print(msg)
    assert pe.mean() <= p_mean and pe.max() <= p_max, msg
    assert re.mean() <= r_mean and re.max() <= r_max, msg
    # the released sigmas are neither far too narrow nor far too wide for the errors (the full-size rows'
    # 2-sigma shares are in benchmarks/bench_accuracy.py; a few dozen correlated images only bound them)
    assert cov_p >= 0.8 and cov_r >= 0.8, msg
    floor_p, floor_r = RMS_FLOOR.get(profile, (0.3, 0.3))
    assert floor_p <= z_p <= 2.0 and floor_r <= z_r <= 2.0, msg
    # the poses are in the ALS frame: against the true map frame they are shifted by the ALS offset
    # (the GNSS, metres off in the canyons, does not pull them back)
    true_map = ref.positions[keep] - np.asarray(OFFSET)
    np.testing.assert_allclose(np.median(est.positions[keep] - true_map, axis=0), OFFSET, atol=0.05)


def _check_gaps(city: Path, q: dict[str, Any], stamps: np.ndarray, pe: np.ndarray) -> None:
    """Both gaps are listed as spans of the sequence in graph/quality.json, the images inside the
    LiDAR gap carry a sigma that says so (flagged), and the images inside the IMU gap (the LiDAR
    carries on) stay accurate."""
    truth_gaps = yaml.safe_load((city / "truth" / "seq01" / "gaps.yaml").read_text())
    (imu_a, imu_b), = truth_gaps["imu_gaps"]
    (lid_a, lid_b), = truth_gaps["lidar_gaps"]
    assert any(a <= imu_a + 0.01 and b >= imu_b - 0.01 for a, b in q["spans"]["imu_gap"]), q["spans"]
    assert any(a <= lid_a + 0.15 and b >= lid_b - 0.15 for a, b in q["spans"]["lidar_gap"]), q["spans"]
    img = q["images"]
    t = np.asarray(img["stamps"])
    flagged = np.asarray(img["flagged"])
    in_lidar_gap = (t > lid_a + 0.4) & (t < lid_b - 0.4)
    assert in_lidar_gap.any() and flagged[in_lidar_gap].all()
    assert not flagged[(t < imu_a - 2.0)].any()
    assert all("lidar_gap" in s for s, inside in zip(img["spans"], in_lidar_gap, strict=True) if inside)
    in_imu_gap = (stamps > imu_a) & (stamps < imu_b)  # released images
    assert in_imu_gap.any() and pe[in_imu_gap].max() < 0.10, pe[in_imu_gap].max()


def _flags_at(q: dict[str, Any], stamps: np.ndarray) -> np.ndarray:
    """quality.json's flag of each released image (it lists every camera frame; the release samples them)."""
    t = np.asarray(q["images"]["stamps"], float)
    i = np.clip(np.searchsorted(t, stamps), 1, len(t) - 1)
    i = np.where(np.abs(t[i - 1] - stamps) < np.abs(t[i] - stamps), i - 1, i)
    np.testing.assert_allclose(t[i], stamps, atol=1e-6)
    return np.asarray(q["images"]["flagged"], bool)[i]
