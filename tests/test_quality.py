"""Gaps and degraded stretches as data: spans per kind and per-image sigmas and flags."""

from __future__ import annotations

import numpy as np
import pytest

from agloc.graph.quality import SequenceSpans, gap_spans, image_quality, sequence_spans


def test_spans_of_every_kind_with_missing_ends() -> None:
    imu = np.r_[np.arange(0.0, 10.0, 0.005), np.arange(15.0, 30.0, 0.005)]  # a 5 s IMU gap
    scans = np.r_[np.arange(0.05, 20.0, 0.1), np.arange(21.05, 30.0, 0.1)]  # a 1 s LiDAR gap
    gnss = np.arange(2.0, 25.0, 0.2)  # acquires late, stops early
    usable = ~((gnss > 8.1) & (gnss < 11.9))  # NO_FIX under a viaduct
    s = sequence_spans(imu_stamps=imu, imu_limit_s=0.05, scan_stamps=scans, lidar_limit_s=0.3, gnss_stamps=gnss,
                       gnss_usable=usable, gnss_limit_s=0.6, rejected_submap_spans=[(18.0, 24.0)],
                       t_start=0.0, t_end=30.0)
    assert s.spans["imu_gap"] == [(pytest.approx(9.995), 15.0)]
    assert [(round(a, 2), round(b, 2)) for a, b in s.spans["lidar_gap"]] == [(19.95, 21.05)]
    assert [(round(a, 1), round(b, 1)) for a, b in s.spans["gnss_outage"]] == [(0.0, 2.0), (8.0, 12.0), (24.8, 30.0)]
    assert s.spans["rejected_submap"] == [(18.0, 24.0)]
    assert SequenceSpans.from_json(s.to_json()).spans == s.spans
    assert s.containing(np.array([1.0, 13.0, 20.5, 26.0])) == [["gnss_outage"], ["imu_gap"],
                                                               ["lidar_gap", "rejected_submap"], ["gnss_outage"]]
    assert gap_spans(np.array([1.0]), 0.1) == []


def test_images_in_a_lidar_gap_get_the_sigma_of_the_hole_and_a_flag() -> None:
    kf = np.arange(0.0, 30.0, 0.2)
    sig_p = np.full(len(kf), 0.02)
    sig_r = np.full(len(kf), 0.02)
    sig_r[kf > 27.0] = 0.3  # the graph itself is unsure at the end
    scans = np.r_[np.arange(0.05, 20.0, 0.1), np.arange(21.05, 30.0, 0.1)]
    spans = sequence_spans(imu_stamps=np.arange(0, 30, 0.005), imu_limit_s=0.05, scan_stamps=scans,
                           lidar_limit_s=0.3, gnss_stamps=np.arange(0, 30, 0.2), gnss_usable=np.ones(150, bool),
                           gnss_limit_s=0.6, rejected_submap_spans=[], t_start=0.0, t_end=30.0)
    cap = np.array([5.03, 20.0, 20.5, 21.0, 28.0])
    q = image_quality(cap, cap - 0.01, kf, sig_p, sig_r, scans, spans, lidar_limit_s=0.3, bar_position_m=0.1,
                      bar_rotation_deg=0.15)
    np.testing.assert_allclose(q.stamps, cap - 0.01)
    assert q.sigma_position_m[0] == pytest.approx(0.02) and not q.flagged[0]
    # 0.55 s from the nearest scan: a * tau^2 / 2 = 0.30 m
    assert q.sigma_position_m[2] == pytest.approx(np.hypot(0.02, 0.5 * 2.0 * 0.55**2), rel=1e-6)
    assert q.flagged[2] and q.spans[2] == ["lidar_gap"]
    assert q.sigma_position_m[3] < 0.03  # 0.05 s from the first scan after the gap
    assert q.flagged[4] and not q.flagged[0]  # the graph's own rotation sigma is above the bar


def test_an_image_is_flagged_when_its_two_sigma_bound_passes_the_bar() -> None:
    """The flag says the error may exceed the bar: 2 sigma above it flags, though the sigma itself is below."""
    kf = np.arange(0.0, 10.0, 0.2)
    sig_p = np.where(kf < 5.0, 0.045, 0.06)  # 2 sigma 0.09 m (within 0.10) and 0.12 m
    sig_r = np.where((kf > 7.0) & (kf < 8.0), 0.08, 0.02)  # 2 sigma 0.16 deg from 7 to 8 s
    scans = np.arange(0.05, 10.0, 0.1)
    spans = sequence_spans(imu_stamps=np.arange(0, 10, 0.005), imu_limit_s=0.05, scan_stamps=scans,
                           lidar_limit_s=0.3, gnss_stamps=np.arange(0, 10, 0.2), gnss_usable=np.ones(50, bool),
                           gnss_limit_s=0.6, rejected_submap_spans=[], t_start=0.0, t_end=10.0)
    cap = np.array([2.0, 6.0, 7.4])
    q = image_quality(cap, cap, kf, sig_p, np.full(len(kf), 0.02), scans, spans, lidar_limit_s=0.3,
                      bar_position_m=0.1, bar_rotation_deg=0.15)
    assert q.flagged.tolist() == [False, True, True]
    q = image_quality(cap, cap, kf, np.full(len(kf), 0.045), sig_r, scans, spans, lidar_limit_s=0.3,
                      bar_position_m=0.1, bar_rotation_deg=0.15)
    assert q.flagged.tolist() == [False, False, True]
    q1 = image_quality(cap, cap, kf, sig_p, sig_r, scans, spans, lidar_limit_s=0.3, bar_position_m=0.1,
                       bar_rotation_deg=0.15, bar_sigmas=1.0)
    assert not q1.flagged.any()  # at one sigma none of them is above the bar


def test_quality_file_round_trip_and_refuses_garbage(tmp_path) -> None:  # noqa: ANN001
    from agloc.errors import ReleaseError
    from agloc.io import release_files as rf

    flags = np.array([False, True, True])
    spans = [[], ["lidar_gap"], ["imu_gap", "gnss_outage"]]
    rf.write_quality(tmp_path / "quality.txt", flags, spans)
    assert (tmp_path / "quality.txt").read_text() == "0 -\n1 lidar_gap\n1 imu_gap,gnss_outage\n"
    f, s = rf.read_quality(tmp_path / "quality.txt")
    np.testing.assert_array_equal(f, flags)
    assert s == spans
    with pytest.raises(ReleaseError, match="line 2"):
        rf.parse_quality(b"0 -\n2 imu_gap\n")
    with pytest.raises(ReleaseError, match="span lists"):
        rf.write_quality(tmp_path / "q.txt", flags, spans[:2])
