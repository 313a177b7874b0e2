"""Gaps and degraded stretches of a sequence as data: time spans, and a quality flag per image.

A sequence's spans (unix s, ``[start, end]``) are listed per kind:

- ``imu_gap``: consecutive IMU samples further apart than ``imu.gap_limit_s()`` (the graph has no IMU
  factor across them, and deskewing falls back to a constant velocity);
- ``lidar_gap``: consecutive scans further apart than ``lidar.gap_limit_s()`` (no scan pose inside:
  the images there are interpolated across the hole);
- ``gnss_outage``: consecutive usable fixes (not NO_FIX) further apart than ``gnss.gap_limit_s()``;
- ``rejected_submap``: the keyframe time span of a submap whose ALS registration was rejected (no
  aerial prior there).

Each image gets a position and rotation sigma (the graph's marginal as ``agloc.graph.factor_graph.radial_sigma``:
half the radius holding 95.45 % of the error, interpolated at its stamp, grown inside a LiDAR gap by
the kinematic bound of interpolating across it) and a flag when its error may exceed the accuracy bar
(``GraphParams.quality_position_m`` / ``quality_rotation_deg``): when ``BAR_SIGMAS`` times either sigma
exceeds it. An unflagged image is then within the bar with the sigma's 95 % confidence, which is what a
reader of the flag takes it to say; a flag on the sigma alone (1 sigma above the bar) let images whose
2-sigma bound was 0.3 deg pass (docs/accuracy.md). It also gives the kinds of the spans the image lies
in. The release carries both (see docs/release-format.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agloc.errors import GraphError
from agloc.types import JsonObject

SPAN_KINDS = ("imu_gap", "lidar_gap", "gnss_outage", "rejected_submap")

BAR_SIGMAS = 2.0
"""An image is flagged when this many of its released sigmas exceed the bar: the released sigma is half the
radius holding 95.45 % of the error (``agloc.graph.factor_graph.radial_sigma``), so an image is left unflagged only where
its error is within the bar with that confidence."""

GAP_ACCEL_M_S2 = 2.0
"""Acceleration bound, m/s^2, for the position error of an image interpolated across a LiDAR gap:
``a * tau^2 / 2`` with tau the time to the nearest scan (a car brakes or pulls away at 1-2 m/s^2)."""

GAP_ANGULAR_ACCEL_RAD_S2 = 1.0
"""The same bound for rotation, rad/s^2 (entering a corner; a walker's head turns faster)."""


def gap_spans(stamps: np.ndarray, limit_s: float) -> list[tuple[float, float]]:
    """``(t_before, t_after)`` around every step of sorted ``stamps`` longer than ``limit_s``."""
    s = np.asarray(stamps, dtype=np.float64)
    if len(s) < 2:
        return []
    idx = np.flatnonzero(np.diff(s) > limit_s)
    return [(float(s[i]), float(s[i + 1])) for i in idx]


@dataclass
class SequenceSpans:
    """The spans of one sequence by kind (``SPAN_KINDS``), each a list of ``(start, end)`` unix s."""

    spans: dict[str, list[tuple[float, float]]] = field(default_factory=lambda: {k: [] for k in SPAN_KINDS})

    def to_json(self) -> JsonObject:
        return {k: [[float(a), float(b)] for a, b in v] for k, v in self.spans.items()}

    @classmethod
    def from_json(cls, d: JsonObject) -> SequenceSpans:
        return cls({k: [(float(a), float(b)) for a, b in d.get(k, [])] for k in SPAN_KINDS})

    def containing(self, t: np.ndarray) -> list[list[str]]:
        """For each stamp, the kinds of the spans it lies in."""
        q = np.asarray(t, dtype=np.float64)
        out: list[list[str]] = [[] for _ in range(len(q))]
        for kind in SPAN_KINDS:
            for a, b in self.spans.get(kind, []):
                for n in np.flatnonzero((q >= a) & (q <= b)):
                    if kind not in out[n]:
                        out[n].append(kind)
        return out


def sequence_spans(*, imu_stamps: np.ndarray, imu_limit_s: float, scan_stamps: np.ndarray, lidar_limit_s: float,
                   gnss_stamps: np.ndarray, gnss_usable: np.ndarray, gnss_limit_s: float,
                   rejected_submap_spans: list[tuple[float, float]], t_start: float, t_end: float) -> SequenceSpans:
    """Every span of a sequence. A stream missing at the start or end of [t_start, t_end] (GNSS that
    acquires late, IMU that stops early) counts as a gap from / to that end."""
    out = SequenceSpans()

    def with_ends(stamps: np.ndarray, limit: float) -> list[tuple[float, float]]:
        s = np.asarray(stamps, dtype=np.float64)
        if len(s) == 0:
            return [(t_start, t_end)]
        spans = gap_spans(s, limit)
        if s[0] - t_start > limit:
            spans.insert(0, (t_start, float(s[0])))
        if t_end - s[-1] > limit:
            spans.append((float(s[-1]), t_end))
        return spans

    out.spans["imu_gap"] = with_ends(imu_stamps, imu_limit_s)
    out.spans["lidar_gap"] = gap_spans(scan_stamps, lidar_limit_s)
    g = np.asarray(gnss_stamps, dtype=np.float64)[np.asarray(gnss_usable, dtype=bool)]
    out.spans["gnss_outage"] = with_ends(g, gnss_limit_s)
    out.spans["rejected_submap"] = sorted((float(a), float(b)) for a, b in rejected_submap_spans)
    return out


@dataclass
class ImageQuality:
    """Per image: stamps (N,) s; sigma_position_m, sigma_rotation_deg (N,); flagged (N,) bool (a sigma
    above the bar); spans: the kinds of the spans each image lies in."""

    stamps: np.ndarray
    sigma_position_m: np.ndarray
    sigma_rotation_deg: np.ndarray
    flagged: np.ndarray
    spans: list[list[str]]


def image_quality(capture: np.ndarray, stamps: np.ndarray, keyframe_stamps: np.ndarray, sigma_position_m: np.ndarray,
                  sigma_rotation_deg: np.ndarray, scan_stamps: np.ndarray, spans: SequenceSpans, *,
                  lidar_limit_s: float, bar_position_m: float, bar_rotation_deg: float,
                  bar_sigmas: float = BAR_SIGMAS,
                  image_sigma_rotation_deg: np.ndarray | None = None) -> ImageQuality:
    """Sigmas and flags of the images captured at ``capture`` (keyed by their header ``stamps``).

    The graph's keyframe sigmas are interpolated at the capture times, the rotation's replaced by
    ``image_sigma_rotation_deg`` (N,) where given: the image poses' own rotation sigma, with the error that
    arises after the graph (the scans' own odometry error, the interpolation between scans:
    ``agloc.graph.factor_graph.image_rotation_covariance``); an image further than
    ``lidar_limit_s / 2`` from its nearest scan lies in a LiDAR gap, and its sigmas grow by the
    kinematic bound of interpolating that far (``GAP_ACCEL_M_S2``, ``GAP_ANGULAR_ACCEL_RAD_S2``).
    An image is flagged where ``bar_sigmas`` times its position or rotation sigma exceeds the bar.
    """
    q = np.asarray(capture, dtype=np.float64)
    sp = np.interp(q, keyframe_stamps, sigma_position_m)
    sr = np.interp(q, keyframe_stamps, sigma_rotation_deg)
    if image_sigma_rotation_deg is not None:
        sr = np.asarray(image_sigma_rotation_deg, dtype=np.float64)
        if sr.shape != q.shape:
            raise GraphError(f"image rotation sigmas: {sr.shape} for {q.shape} images; give one per capture time")
    scans = np.asarray(scan_stamps, dtype=np.float64)
    if len(scans):
        j = np.clip(np.searchsorted(scans, q), 1, max(len(scans) - 1, 1))
        tau = np.minimum(np.abs(q - scans[j - 1]), np.abs(scans[np.minimum(j, len(scans) - 1)] - q))
        far = tau > 0.5 * lidar_limit_s
        sp = np.where(far, np.hypot(sp, 0.5 * GAP_ACCEL_M_S2 * tau**2), sp)
        sr = np.where(far, np.hypot(sr, np.degrees(0.5 * GAP_ANGULAR_ACCEL_RAD_S2 * tau**2)), sr)
    flagged = ~((bar_sigmas * sp <= bar_position_m) & (bar_sigmas * sr <= bar_rotation_deg))  # NaN sigmas (no marginals) flag too
    return ImageQuality(np.asarray(stamps, dtype=np.float64), sp, sr, flagged, spans.containing(q))
