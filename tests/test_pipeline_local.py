"""The library pipeline without Prefect, end to end: the released poses follow the ALS they were
registered to (the dataset's frame is the ALS frame), here with the ALS shifted by a known offset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from agloc.bench.evaluation import load_release_trajectory
from agloc.build.context import SequenceContext
from agloc.build.pipeline import run_sequence
from agloc.trajectory import Trajectory

pytestmark = pytest.mark.slow

OFFSET = np.array([1.5, -1.0, 0.4])  # east, north, up (m): a georeferencing error of the ALS


def test_poses_follow_a_shifted_als(tmp_path: Path) -> None:
    from agloc.synthetic import simulate

    city = tmp_path / "city"
    simulate(city, length_m=80.0, seed=2, margin_m=50.0, als_spacing_m=0.35, camera_rate_hz=2.0,
             als_offset_enu=tuple(OFFSET))
    doc = yaml.safe_load((city / "city.yaml").read_text())
    doc.setdefault("processing", {}).setdefault("submaps", {}).update({"length_m": 25.0, "overlap_m": 5.0})
    (city / "city.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))

    ctx = SequenceContext(city / "city.yaml", "seq01", tmp_path / "work")
    result = run_sequence(ctx, tmp_path / "release")
    assert result.package.n_images > 10
    assert sum(r.accepted for r in result.registrations) >= 2
    # the variance factors the released sigmas carry are in the graph's summary, for an operator to read
    factors = json.loads(ctx.layout.graph_summary.read_text())["variance_factors"]
    assert {"odometry", "aerial"} <= set(factors) and all(v >= 1.0 for v in factors.values()), factors

    est = load_release_trajectory(tmp_path / "release" / "synthetic" / "seq01")
    ref = Trajectory.load_tum(city / "truth" / "seq01" / "T_map_lidar.tum").interpolate(est.stamps)
    shift = est.positions - ref.positions
    # The poses moved with the ALS (GNSS, 1-3 m noisy, does not pull them back) ...
    np.testing.assert_allclose(np.median(shift, axis=0), OFFSET, atol=0.05)
    # ... rigidly: once the offset is taken out they are as accurate as without it.
    assert np.median(np.linalg.norm(shift - OFFSET, axis=1)) < 0.05
