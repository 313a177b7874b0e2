"""Accuracy across platforms: for each profile (urbannav, urbanloco, helmet) and IMU grade (tactical,
MEMS), simulate a city with an ALS georeferencing offset, changed buildings and a camera clock offset,
build it without Prefect (``agloc.build.pipeline.run_sequence``) and compare the released image poses with
the truth.

    .venv/bin/python benchmarks/bench_accuracy.py [--length-m 600] [--profiles urbannav,urbanloco,helmet]
        [--grades tactical,mems] [--out /tmp/agloc-bench-accuracy] [--keep-city] [--seed 1]
        [--camera-rate-hz 5] [--helmet-length-m M] [--methods] [--json FILE]

Per row: position mean / p95 / max (m), rotation mean / p95 / max (deg) of every released image pose
(against ``truth/<seq>/T_map_camera.tum`` at its capture time, moved by the ALS offset: the release's
frame is the ALS frame), the share of images whose position error is within 2 sigma of the released
``poses_sigma.txt`` (and the same for rotation; a released sigma is half the radius holding 95.45 % of
the 3-D error, ``agloc.graph.factor_graph.radial_sigma``, so an honest covariance puts about 95 % inside), the error of the first 10 s and the last 2 s of the
drive, and the build time (all stages, packaging included). Target of every row (issue 16): position
mean <= 0.03 m and max <= 0.10 m, rotation mean <= 0.03 deg and max <= 0.15 deg, 2-sigma coverage
between 90 and 99 %.

``--method`` re-solves the graph of the built rows (no rebuild) and compares the image-pose methods
of ``processing.graph.image_poses`` on them: the measurement that chose ``scans``.

``--honest-draws N`` (200 by default) says how far one drive's 2-sigma share may stray with exactly honest
sigmas: N whole-drive errors drawn from the row's own graph posterior (``agloc.graph.factor_graph.posterior_error_draws``),
each carried to the released images, give the 5 / 50 / 95 % of the share and how many draws land in 90-99 %.
A 600 m drive's errors are correlated over tens of metres (a handful of independent stretches), so a row
outside 90-99 % is only evidence against its sigmas where few honest draws land where it did. The rotation
draws carry the image poses' own parts (the scans' odometry error, the interpolation between scans) beside the
keyframes', as the released rotation sigma does. With ``--holdout`` / ``--calibration`` the draws of every
drive are pooled per platform and over the set (draw k of each drive together), beside the set's observed share
within 2 sigma and RMS error / sigma: an exactly honest covariance gives about 95.5 % and an RMS of about 1.17
(the released sigma is half the radius holding 95.45 % of a 3-D error, so the RMS of error / sigma is
sqrt(E|e|^2) / sigma, 1 for a one-dimensional error and 1.22 for an isotropic one), and the table says how
often honest draws stray as far as the set did, and how often they meet issue 27's bands.

``--holdout`` (issue 27) builds and scores the hold-out set instead (``HOLDOUT``: 8 short drives over the three
platforms and both IMU grades, seeds 101-108, each with its own ALS offset and epoch change, body sway and
vibration, a camera clock offset, and most with a GNSS outage of 10-60 s) and prints the pooled table: position
and rotation separately, mean, max, share within 2 sigma, RMS error / sigma, per platform and pooled, with the
time it took, and how the true error of the images ``quality.txt`` flags compares with the others'.
``--calibration`` does the same on the calibration set (``CALIBRATION``: 15 drives, seeds 1-12: usual
motion, body sway and vibration, two 600 m at the full sizes, two swaying walks, two vehicles with their own ALS
offsets, outages and camera clock offsets), the only rows any weight or noise model may be chosen on.
``--regraph`` re-solves the graph and packages again
from the work folders a previous run left in ``--out`` (no simulation, no odometry or registration): a change to
the graph's noise model scored in seconds a row. ``--graph KEY=VALUE`` (repeatable) sets a ``processing.graph``
field over the city files' for those runs (``--graph variance_components=inflate``): before and after on the same
builds without editing a city file.

    .venv/bin/python benchmarks/bench_accuracy.py --holdout [--out /tmp/agloc-bench-holdout] [--regraph]
        [--graph KEY=VALUE ...]
"""

from __future__ import annotations

# ruff: noqa: E402
from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ALS_OFFSET = (1.2, -0.8, 0.3)
EPOCH_CHANGE = 0.1
CAMERA_TIME_OFFSET_S = 0.012
TARGET = {"pos_mean": 0.03, "pos_max": 0.10, "rot_mean": 0.03, "rot_max": 0.15, "cov_lo": 0.90, "cov_hi": 0.99}


def simulate_city(out: Path, profile: str, grade: str, length_m: float, seed: int, keep: bool,
                  camera_rate_hz: float | None = None) -> Path:
    """The city folder of one row (simulated again unless ``keep`` and it exists)."""
    from agloc.synthetic import simulate

    city = out / f"{profile}-{grade}-{int(length_m)}m-seed{seed}"
    if keep and (city / "city.yaml").is_file():
        return city
    shutil.rmtree(city, ignore_errors=True)
    t0 = time.perf_counter()
    simulate(city, length_m=length_m, seed=seed, profile=profile, imu_grade=grade, als_offset_enu=ALS_OFFSET,
             epoch_change=EPOCH_CHANGE, camera_time_offset_s=CAMERA_TIME_OFFSET_S, camera_rate_hz=camera_rate_hz)
    print(f"  simulated {city.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return city


def row_metrics(seq_dir: Path, truth: Path, duration_s: float | None = None) -> dict[str, Any]:
    """Image-pose errors of a released sequence against the truth, with the 2-sigma coverage."""
    return error_metrics(*release_errors(seq_dir, truth)[:5])


def release_errors(seq_dir: Path, truth: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                          np.ndarray]:
    """A released sequence's image stamps (M,) s, position errors (M,) m, rotation errors (M,) deg, released
    position and rotation sigmas (M,) and ``quality.txt`` flags (M,) bool, against the truth."""
    from agloc.bench.evaluation import (
        load_release_trajectory,
        position_errors,
        reference_at,
        rotation_errors_deg,
    )

    est = load_release_trajectory(seq_dir)
    ref = reference_at(truth, seq_dir.name, est.stamps)
    sig = np.loadtxt(seq_dir / "poses_sigma.txt", ndmin=2)
    flags = np.array([line.split()[0] == "1" for line in (seq_dir / "quality.txt").read_text().splitlines()],
                     dtype=bool)
    return (est.stamps, position_errors(est, ref), rotation_errors_deg(est, ref), sig[:, 0], sig[:, 1], flags)


def error_metrics(stamps: np.ndarray, pe: np.ndarray, re: np.ndarray, sig_p: np.ndarray,
                  sig_r: np.ndarray) -> dict[str, Any]:
    t = stamps - stamps[0]
    first, last = t < 10.0, t > t[-1] - 2.0
    return {
        "n": int(len(pe)),
        "pos_mean": float(pe.mean()), "pos_p95": float(np.percentile(pe, 95)), "pos_max": float(pe.max()),
        "rot_mean": float(re.mean()), "rot_p95": float(np.percentile(re, 95)), "rot_max": float(re.max()),
        "cov_pos": float(np.mean(pe <= 2 * sig_p)), "cov_rot": float(np.mean(re <= 2 * sig_r)),
        "first10s_pos_max": float(pe[first].max()), "last2s_pos_max": float(pe[last].max()),
        "first10s_rot_max": float(re[first].max()), "last2s_rot_max": float(re[last].max()),
    }


def with_graph(ctx: Any, graph: dict[str, str] | None) -> Any:
    """``ctx`` (a SequenceContext) whose city configuration has these ``processing.graph`` fields set (values
    as written on the command line, validated by the config model); a key ``SECTION.FIELD`` (``odometry.
    gyro_denoise``) sets that ``processing`` section's field instead."""
    if not graph:
        return ctx
    city = ctx.city
    sections: dict[str, dict[str, str]] = {}
    for key, value in graph.items():
        section, _, name = key.rpartition(".")
        sections.setdefault(section or "graph", {})[name] = value
    proc = city.processing
    for section, values in sections.items():
        current = getattr(proc, section)
        proc = proc.model_copy(update={section: type(current).model_validate({**current.model_dump(), **values})})
    ctx.__dict__["city"] = city.model_copy(update={"processing": proc})
    return ctx


def build_row(city: Path, out: Path, graph: dict[str, str] | None = None) -> tuple[dict[str, Any], float, Path, Path]:
    from agloc.build.pipeline import SequenceContext, run_sequence

    work, rel = out / "work" / city.name, out / "releases" / city.name
    shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(rel, ignore_errors=True)
    ctx = with_graph(SequenceContext(city / "city.yaml", "seq01", work), graph)
    t0 = time.perf_counter()
    run_sequence(ctx, rel)
    build_s = time.perf_counter() - t0
    seq = rel / "synthetic" / "seq01"
    return row_metrics(seq, city / "truth"), build_s, work, seq


def compare_methods(city: Path, work: Path) -> dict[str, dict[str, Any]]:
    """Every image-pose method on a built row's graph (re-solved), errors at every camera frame."""
    from agloc.bench.evaluation import position_errors, reference_at, rotation_errors_deg
    from agloc.build import steps as pl
    from agloc.graph.factor_graph import optimize

    ctx = pl.SequenceContext(city / "city.yaml", "seq01", work)
    inputs = pl.graph_inputs(ctx, pl.load_registrations(ctx), pl.load_loops(ctx))
    res = optimize(inputs, ctx.city.processing.graph)
    img = pl.image_inputs(ctx, inputs)  # the denoised gyro where the city's IMU grade has it, as the build
    out = {}
    for method in ("keyframes_imu", "scans_linear", "scans_imu", "scans"):
        est = pl.image_poses(ctx, res, img, method=method)
        assert est is not None
        ref = reference_at(city / "truth", "seq01", est.stamps)
        sp = np.interp(est.stamps, res.trajectory.stamps, res.sigma_position_m)
        sr = np.interp(est.stamps, res.trajectory.stamps, res.sigma_rotation_deg)
        out[method] = error_metrics(est.stamps, position_errors(est, ref), rotation_errors_deg(est, ref), sp, sr)
    return out


def honest_errors(city: Path, work: Path, seq_dir: Path, n_draws: int, seed: int = 0,
                  graph: dict[str, str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(n_draws, M) position and rotation errors / released sigma of a built row's M released images in
    whole-drive errors drawn from its graph's posterior (``agloc.graph.factor_graph.normalised_errors_of_draws``):
    what the row's images would show if its released covariance were exactly right. The rotation draws carry
    the image poses' own parts (the scans' odometry error, the interpolation between scans) beside the
    keyframes', as the released rotation sigma does."""
    from agloc.bench.evaluation import load_release_trajectory
    from agloc.build import steps as pl
    from agloc.graph.factor_graph import (
        keyframe_rotation_covariance_at,
        normalised_errors_of_draws,
        posterior_error_draws,
    )

    ctx = with_graph(pl.SequenceContext(city / "city.yaml", "seq01", work), graph)
    inputs = pl.graph_inputs(ctx, pl.load_registrations(ctx), pl.load_loops(ctx))
    g = ctx.city.processing.graph
    res, draws = posterior_error_draws(inputs, g, n_draws, seed=seed)
    capture = load_release_trajectory(seq_dir).stamps + ctx.city.sensors.camera.time_offset_s
    sig = np.loadtxt(seq_dir / "poses_sigma.txt", ndmin=2)
    full = pl.image_rotation_covariances(ctx, res, pl.image_inputs(ctx, inputs), pl.load_odometry(ctx), capture)
    extra = None if full is None else full - keyframe_rotation_covariance_at(res, capture)
    return normalised_errors_of_draws(res, draws, capture, sig[:, 0], sig[:, 1], extra_rotation_covariance=extra,
                                      seed=seed + 1)


def honest_coverage(city: Path, work: Path, seq_dir: Path, n_draws: int, observed: dict[str, float],
                    seed: int = 0) -> dict[str, Any]:
    """What 2-sigma coverage a built row could show with exactly honest sigmas: the 5 / 50 / 95 % and mean
    of the share of its released images within 2 sigma over ``n_draws`` whole-drive errors drawn from its
    graph's posterior (:func:`honest_errors`), the share of draws inside 90-99 % and the share at
    or above the row's own (``observed``: its ``cov_pos`` and ``cov_rot``)."""
    zp, zr = honest_errors(city, work, seq_dir, n_draws, seed)
    out: dict[str, Any] = {"draws": n_draws}
    for key, z in (("pos", zp), ("rot", zr)):
        cov = np.mean(z <= 2.0, axis=1)
        out[key] = {"p05": float(np.percentile(cov, 5)), "p50": float(np.median(cov)),
                    "p95": float(np.percentile(cov, 95)), "mean": float(cov.mean()),
                    "in_band": float(np.mean((cov >= TARGET["cov_lo"]) & (cov <= TARGET["cov_hi"]))),
                    "at_least_row": float(np.mean(cov >= observed[f"cov_{key}"] - 1e-12))}
    return out


SET_BANDS = {"cov": (0.90, 0.98), "z": (0.80, 1.25)}
"""Issue 27's bands for a set, pooled and per platform: share within 2 sigma, RMS error / sigma."""


def honest_set_stats(z: list[tuple[np.ndarray, np.ndarray]], observed: dict[str, float]) -> dict[str, Any]:
    """A group of drives' honest draws pooled (``z``: each drive's (n, M_i) position and rotation errors /
    sigma from :func:`honest_errors`, draw k of every drive taken together: the drives are independent), against
    the group's observed statistics (``observed``: :func:`pooled_stats`): per quantity the 5 / 50 / 95 % of the
    draws' share within 2 sigma and RMS error / sigma, the share of draws at or beyond the observed value on its
    side of the median (how often honest sigmas look as wide, or as narrow, as the set did) and the share of draws
    inside issue 27's bands (both bands at once: how often an exactly honest covariance would meet them)."""
    out: dict[str, Any] = {}
    for key, col in (("pos", 0), ("rot", 1)):
        zz = np.concatenate([d[col] for d in z], axis=1)
        cov = np.mean(zz <= 2.0, axis=1)
        rms = np.sqrt(np.mean(zz**2, axis=1))
        oc, oz = observed[f"cov_{key}"], observed[f"z_{key}"]
        out[key] = {
            "cov": [float(np.percentile(cov, p)) for p in (5, 50, 95)],
            "z": [float(np.percentile(rms, p)) for p in (5, 50, 95)],
            "cov_as_extreme": float(np.mean(cov >= oc - 1e-12) if oc >= np.median(cov) else np.mean(cov <= oc + 1e-12)),
            "z_as_extreme": float(np.mean(rms <= oz + 1e-12) if oz <= np.median(rms) else np.mean(rms >= oz - 1e-12)),
            "in_bands": float(np.mean((cov >= SET_BANDS["cov"][0]) & (cov <= SET_BANDS["cov"][1])
                                      & (rms >= SET_BANDS["z"][0]) & (rms <= SET_BANDS["z"][1]))),
        }
    return out


SMALL = {"margin_m": 50.0, "als_spacing_m": 0.35, "camera_rate_hz": 2.0, "lidar_azimuth_step_deg": 1.0}
"""Scene and sensor sizes of the calibration and hold-out drives: short drives a loaded 2-core machine
simulates and builds in a minute or two each (the rows above use the full sizes). The LiDAR keeps the
simulator's own azimuth step, 1 deg (an HDL-32E fires every 0.16 deg): at the 2 deg these sets had until
2026-12-24 the odometry's roll and pitch were biased by the sparse sampling itself (two sweeps of a car
standing in the town, each placed at its true pose, were "corrected" by 30-40 % of their true roll; the
MEMS vehicles' image rotation 0.022-0.025 deg mean against 0.017 at 1 deg on the same drive;
docs/accuracy.md), a bias a real sensor's sweeps do not have."""

FULL: dict[str, Any] = {"margin_m": 120.0, "als_spacing_m": 0.25, "camera_rate_hz": 2.0}
"""A calibration drive at the simulator's full scene and ALS sizes (the default city's, ``agloc synth``), only its
camera at the sets' 2 Hz: weights chosen on the ``SMALL`` drives alone (0.35 m ALS spacing, 50 m margin) left a
full-size city's image rotation sigmas narrow (the 600 m default city's RMS error / sigma 1.50 at the rotation scale
those drives gave; docs/accuracy.md)."""

_SET_FIELDS = ("name", "profile", "grade", "seed", "length_m", "options")
CALIBRATION: list[dict[str, Any]] = [dict(zip(_SET_FIELDS, r, strict=True)) for r in [
    ("cal-urbannav-tactical", "urbannav", "tactical", 1, 300.0, {}),
    ("cal-urbannav-mems", "urbannav", "mems", 2, 300.0, {}),
    ("cal-urbanloco-tactical", "urbanloco", "tactical", 3, 300.0, {}),
    ("cal-urbanloco-mems", "urbanloco", "mems", 1, 300.0, {}),
    ("cal-helmet-tactical", "helmet", "tactical", 2, 120.0, {}),
    ("cal-helmet-mems", "helmet", "mems", 3, 120.0, {}),
    ("cal-urbannav-mems-vib", "urbannav", "mems", 4, 300.0, {"body_oscillation_deg": 0.3, "vibration_deg": 0.02}),
    ("cal-urbannav-tactical-vib", "urbannav", "tactical", 5, 300.0,
     {"body_oscillation_deg": 0.25, "vibration_deg": 0.015}),
    ("cal-urbanloco-mems-vib", "urbanloco", "mems", 6, 300.0, {"body_oscillation_deg": 0.3, "vibration_deg": 0.015}),
    ("cal-urbannav-tactical-full", "urbannav", "tactical", 7, 600.0, FULL),
    ("cal-urbanloco-mems-full", "urbanloco", "mems", 8, 600.0, FULL),
    ("cal-helmet-tactical-sway", "helmet", "tactical", 9, 120.0,
     {"body_oscillation_deg": 0.35, "vibration_deg": 0.015}),
    ("cal-helmet-mems-sway", "helmet", "mems", 10, 140.0, {"body_oscillation_deg": 0.45, "vibration_deg": 0.02}),
    ("cal-urbannav-mems-outage", "urbannav", "mems", 11, 300.0,
     {"als_offset_enu": (1.2, -0.8, 0.3), "epoch_change": 0.1, "body_oscillation_deg": 0.3, "vibration_deg": 0.02,
      "camera_time_offset_s": 0.012, "gnss_outages": [(20.0, 40.0)]}),
    ("cal-urbanloco-tactical-outage", "urbanloco", "tactical", 12, 300.0,
     {"als_offset_enu": (-0.9, 1.6, -0.25), "epoch_change": 0.18, "body_oscillation_deg": 0.25,
      "vibration_deg": 0.015, "camera_time_offset_s": -0.015, "gnss_outages": [(10.0, 30.0)]}),
]]
"""The calibration set: the only drives a weight or noise model of the graph may be chosen on. Seeds 1-8, the
bench's ALS offset and epoch change, no camera clock offset; seeds 1-3 the simulator's usual motion, seeds 4-6
with body sway and 8-20 Hz vibration (added to choose the deskewing's gyro fit per IMU grade,
``agloc.sensors.profiles.IMU_GRADE_PROCESSING``; the graph's noise model was fitted on seeds 1-3), seeds 7-8 600 m
at the full sizes (``FULL``), seeds 9-10 walks with a walker's sway and vibration, seeds 11-12 vehicles with ALS
offsets and epoch changes of their own, sway, vibration, a camera clock offset and a GNSS outage (both added 2026-12-25: the
two steady walks were all the helmet's weights had been chosen on, and no calibration drive had the hold-out's
kinds of outage and offset, so the set stopped predicting the hold-out's sigma width once the registrations
improved; docs/accuracy.md)."""

HOLDOUT: list[dict[str, Any]] = [dict(zip(_SET_FIELDS, r, strict=True)) for r in [
    ("urbannav-tactical-101", "urbannav", "tactical", 101, 350.0,
     {"als_offset_enu": (-0.6, 1.4, -0.2), "epoch_change": 0.15, "body_oscillation_deg": 0.3,
      "vibration_deg": 0.02, "camera_time_offset_s": 0.008, "gnss_outages": [(20.0, 30.0)]}),
    ("urbannav-mems-102", "urbannav", "mems", 102, 300.0,
     {"als_offset_enu": (0.4, 0.3, 0.5), "epoch_change": 0.05, "body_oscillation_deg": 0.4,
      "vibration_deg": 0.03, "camera_time_offset_s": -0.01, "gnss_outages": [(15.0, 60.0)]}),
    ("urbanloco-tactical-103", "urbanloco", "tactical", 103, 250.0,
     {"als_offset_enu": (2.0, -1.1, 0.1), "epoch_change": 0.2, "body_oscillation_deg": 0.2,
      "vibration_deg": 0.01, "camera_time_offset_s": 0.02}),
    ("urbanloco-mems-104", "urbanloco", "mems", 104, 400.0,
     {"als_offset_enu": (-1.5, -0.4, 0.35), "epoch_change": 0.1, "body_oscillation_deg": 0.35,
      "vibration_deg": 0.02, "camera_time_offset_s": 0.015, "gnss_outages": [(30.0, 20.0)]}),
    ("urbannav-mems-105", "urbannav", "mems", 105, 250.0,
     {"als_offset_enu": (0.9, 0.9, -0.4), "epoch_change": 0.12, "body_oscillation_deg": 0.25,
      "vibration_deg": 0.015, "gnss_outages": [(10.0, 10.0), (40.0, 25.0)]}),
    ("helmet-tactical-106", "helmet", "tactical", 106, 120.0,
     {"als_offset_enu": (1.0, 0.5, 0.25), "epoch_change": 0.1, "body_oscillation_deg": 0.3,
      "vibration_deg": 0.01, "camera_time_offset_s": 0.01, "gnss_outages": [(15.0, 30.0)]}),
    ("helmet-mems-107", "helmet", "mems", 107, 140.0,
     {"als_offset_enu": (-0.7, -1.3, 0.15), "epoch_change": 0.15, "body_oscillation_deg": 0.4,
      "vibration_deg": 0.02, "camera_time_offset_s": -0.012, "gnss_outages": [(25.0, 40.0)]}),
    ("helmet-mems-108", "helmet", "mems", 108, 100.0,
     {"als_offset_enu": (0.3, -0.2, -0.3), "epoch_change": 0.05, "body_oscillation_deg": 0.5,
      "vibration_deg": 0.03}),
]]
"""The hold-out set (issue 27): no weight or noise model is chosen on these; they are scored once per change
and their figures are what the README reports. Seeds, routes, ALS offsets and epoch changes that no calibration
drive has, body sway of 0.2-0.5 deg RMS at 0.1-1 Hz, vibration, camera clock offsets and GNSS outages of
10-60 s (s after the drive's start, duration s)."""


SIMULATED_WITH = "bench_simulated_with.json"
"""The simulation settings of a calibration or hold-out city, written beside its ``city.yaml``."""


def simulate_set_row(out: Path, row: dict[str, Any], keep: bool) -> Path:
    """The city folder of one calibration or hold-out drive: simulated again unless ``keep`` and it exists with
    the row's simulation settings (``SIMULATED_WITH`` beside ``city.yaml``, so a city kept from before a change
    of the set, such as ``SMALL``'s azimuth step, is not scored as if it were the new one)."""
    from agloc.synthetic import simulate

    city = out / row["name"]
    sizes = {} if row["options"] is FULL else SMALL
    opts = {"als_offset_enu": ALS_OFFSET, "epoch_change": EPOCH_CHANGE, **sizes, **row["options"]}
    settings = json.dumps({"length_m": row["length_m"], "seed": row["seed"], "profile": row["profile"],
                           "grade": row["grade"], **opts}, sort_keys=True, default=list)
    if keep and (city / "city.yaml").is_file():
        marker = city / SIMULATED_WITH
        if marker.is_file() and marker.read_text() == settings:
            return city
        print(f"  {city.name}: kept city simulated with other settings ({marker.name} "
              f"{'differs' if marker.is_file() else 'missing'}): simulating again", flush=True)
    shutil.rmtree(city, ignore_errors=True)
    t0 = time.perf_counter()
    simulate(city, length_m=row["length_m"], seed=row["seed"], profile=row["profile"], imu_grade=row["grade"],
             **opts)
    (city / SIMULATED_WITH).write_text(settings)
    print(f"  simulated {city.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return city



def regraph_row(city: Path, out: Path, graph: dict[str, str] | None = None) -> tuple[float, Path]:
    """Solve the graph of a built row again from its work folder and package it again (the stages after the
    registrations and loops): the row as the current graph code and city file (and ``graph``'s fields, as
    :func:`with_graph`) release it; (seconds, sequence)."""
    from agloc.build import steps as pl

    work, rel = out / "work" / city.name, out / "releases" / city.name
    ctx = with_graph(pl.SequenceContext(city / "city.yaml", "seq01", work), graph)
    t0 = time.perf_counter()
    shutil.rmtree(rel, ignore_errors=True)
    pl.stage_graph(ctx, pl.load_registrations(ctx), pl.load_loops(ctx))
    pl.stage_package(ctx, rel)
    return time.perf_counter() - t0, rel / "synthetic" / "seq01"


def pooled_stats(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> dict[str, float]:
    """Mean, max, share within 2 sigma and RMS error / sigma of position and rotation over the images of
    several rows, each (position errors, rotation errors, position sigmas, rotation sigmas), (M,) each."""
    pe, re, sp, sr = (np.concatenate([p[k] for p in parts]) for k in range(4))
    return {"n": int(len(pe)), "pos_mean": float(pe.mean()), "pos_max": float(pe.max()),
            "cov_pos": float(np.mean(pe <= 2 * sp)), "z_pos": float(np.sqrt(np.mean((pe / sp) ** 2))),
            "rot_mean": float(re.mean()), "rot_max": float(re.max()),
            "cov_rot": float(np.mean(re <= 2 * sr)), "z_rot": float(np.sqrt(np.mean((re / sr) ** 2)))}


def run_set(rows: list[dict[str, Any]], out: Path, keep: bool, regraph: bool, label: str,
            graph: dict[str, str] | None = None, honest_draws: int = 0) -> dict[str, Any]:
    """Simulate (or reuse), build (or re-solve the graph of) and score every drive of a set; print its per-row
    and pooled tables and the time it took, and with ``honest_draws`` what the same statistics scatter to when
    every drive's errors are drawn from its own released covariance (:func:`honest_set_stats`)."""
    t_start = time.perf_counter()
    results: list[dict[str, Any]] = []
    for row in rows:
        print(f"{row['name']}:", flush=True)
        if regraph:
            city = out / row["name"]
            build_s, seq = regraph_row(city, out, graph)
        else:
            city = simulate_set_row(out, row, keep)
            _, build_s, _, seq = build_row(city, out, graph)
        stamps, pe, re, sp, sr, flags = release_errors(seq, city / "truth")
        m = {**error_metrics(stamps, pe, re, sp, sr), **pooled_stats([(pe, re, sp, sr)])}
        results.append({**row, "build_s": build_s, "metrics": m, "city": city, "seq": seq,
                        "errors": {"pe": pe, "re": re, "sp": sp, "sr": sr, "flags": flags}})
        print(f"  {'re-solved' if regraph else 'built'} in {build_s:.0f} s: position mean {m['pos_mean']:.4f} max "
              f"{m['pos_max']:.4f} m, {100 * m['cov_pos']:.1f} % within 2σ; rotation mean {m['rot_mean']:.4f} max "
              f"{m['rot_max']:.4f} deg, {100 * m['cov_rot']:.1f} %", flush=True)
    took = time.perf_counter() - t_start
    honest: dict[str, dict[str, Any]] = {}
    if honest_draws:
        t_h = time.perf_counter()
        for r in results:
            r["honest_z"] = honest_errors(r["city"], out / "work" / r["name"], r["seq"], honest_draws, graph=graph)
        honest_s = time.perf_counter() - t_h

    def fmt(name: str, s: dict[str, float]) -> str:
        return (f"| {name} | {s['n']} | {s['pos_mean']:.4f} / {s['pos_max']:.4f} | {100 * s['cov_pos']:.1f} % | "
                f"{s['z_pos']:.2f} | {s['rot_mean']:.4f} / {s['rot_max']:.4f} | {100 * s['cov_rot']:.1f} % | "
                f"{s['z_rot']:.2f} |")

    def parts(sel: list[dict[str, Any]]) -> list[tuple[np.ndarray, ...]]:
        return [tuple(r["errors"][k] for k in ("pe", "re", "sp", "sr")) for r in sel]

    print()
    print(f"{label}: {len(results)} drives, {'re-solved' if regraph else 'simulated and built'} in {took:.0f} s"
          + (f", processing.graph {graph}" if graph else ""))
    head = ("| {} | images | position mean / max (m) | within 2σ | RMS err/σ | rotation mean / max (deg) | "
            "within 2σ | RMS err/σ |")
    print(head.format("drive"))
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        print(fmt(r["name"], r["metrics"]))
    print()
    print(head.format("platform"))
    print("|---|---|---|---|---|---|---|---|")
    pooled: dict[str, dict[str, float]] = {}
    for platform in dict.fromkeys(r["profile"] for r in results):
        pooled[platform] = pooled_stats(parts([r for r in results if r["profile"] == platform]))
        print(fmt(platform, pooled[platform]))
    pooled["pooled"] = pooled_stats(parts(results))
    print(fmt("**pooled**", pooled["pooled"]))
    if honest_draws:
        print()
        print(f"honest draws ({honest_draws} per drive, drawn in {honest_s:.0f} s): each drive's errors drawn from its own "
              "released covariance, draw k of every drive pooled; 5 / 50 / 95 % of the draws' statistics, the share of "
              "draws as far from their median as the set (on its side), and the share meeting both of issue 27's bands "
              f"(within 2σ {100 * SET_BANDS['cov'][0]:.0f}-{100 * SET_BANDS['cov'][1]:.0f} %, RMS "
              f"{SET_BANDS['z'][0]}-{SET_BANDS['z'][1]})")
        print("| group | quantity | observed within 2σ | honest: 5 / 50 / 95 % | as far | observed RMS err/σ | "
              "honest: 5 / 50 / 95 % | as far | honest draws in both bands |")
        print("|---|---|---|---|---|---|---|---|---|")
        for group in pooled:
            sel = [r for r in results if group == "pooled" or r["profile"] == group]
            h = honest_set_stats([r["honest_z"] for r in sel], pooled[group])
            honest[group] = h
            for key, label_q in (("pos", "position"), ("rot", "rotation")):
                c, z = h[key]["cov"], h[key]["z"]
                print(f"| {group} | {label_q} | {100 * pooled[group][f'cov_{key}']:.1f} % | {100 * c[0]:.1f} / "
                      f"{100 * c[1]:.1f} / {100 * c[2]:.1f} | {100 * h[key]['cov_as_extreme']:.0f} % | "
                      f"{pooled[group][f'z_{key}']:.2f} | {z[0]:.2f} / {z[1]:.2f} / {z[2]:.2f} | "
                      f"{100 * h[key]['z_as_extreme']:.0f} % | {100 * h[key]['in_bands']:.0f} % |")
    flags = np.concatenate([r["errors"]["flags"] for r in results])
    pe = np.concatenate([r["errors"]["pe"] for r in results])
    re = np.concatenate([r["errors"]["re"] for r in results])
    print()
    for name, sel in (("flagged", flags), ("not flagged", ~flags)):
        if sel.any():
            print(f"quality.txt {name}: {int(sel.sum())} images, position mean / max {pe[sel].mean():.4f} / "
                  f"{pe[sel].max():.4f} m, rotation mean / max {re[sel].mean():.4f} / {re[sel].max():.4f} deg")
        else:
            print(f"quality.txt {name}: no image")
    return {"label": label, "time_s": took, "pooled": pooled, "honest": honest,
            "rows": [{k: v for k, v in r.items() if k not in ("errors", "honest_z")} for r in results]}


def _ok(m: dict[str, Any]) -> bool:
    return (m["pos_mean"] <= TARGET["pos_mean"] and m["pos_max"] <= TARGET["pos_max"]
            and m["rot_mean"] <= TARGET["rot_mean"] and m["rot_max"] <= TARGET["rot_max"]
            and all(TARGET["cov_lo"] <= m[k] <= TARGET["cov_hi"] for k in ("cov_pos", "cov_rot")))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--length-m", type=float, default=600.0)
    ap.add_argument("--profiles", default="urbannav,urbanloco,helmet")
    ap.add_argument("--grades", default="tactical,mems")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--camera-rate-hz", type=float, default=5.0,
                    help="camera rate of the simulated cities (rendering is most of a simulation; the release "
                    "samples an image every 0.5 m, every 1 m of a 5 m/s drive at 5 Hz)")
    ap.add_argument("--helmet-length-m", type=float, help="a shorter walk for the helmet rows (default: --length-m; "
                    "1.4 m/s: 600 m is 7 minutes of sweeps and frames, simulated in about 25 minutes on a loaded "
                    "2-core machine)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/agloc-bench-accuracy"))
    ap.add_argument("--keep-city", action="store_true", help="reuse cities simulated before in --out")
    ap.add_argument("--methods", action="store_true", help="also compare the image-pose methods on each row")
    ap.add_argument("--json", type=Path, help="write the rows as JSON here")
    ap.add_argument("--honest-draws", type=int, default=200,
                    help="whole-drive errors drawn from each row's graph posterior: the 2-sigma coverage the row "
                    "could show with honest sigmas (5 / 50 / 95 %% of the draws; 0: skip)")
    ap.add_argument("--holdout", action="store_true", help="build and score the hold-out set (HOLDOUT) and print "
                    "its pooled table; --out defaults to /tmp/agloc-bench-holdout")
    ap.add_argument("--calibration", action="store_true", help="the same for the calibration set (CALIBRATION)")
    ap.add_argument("--regraph", action="store_true", help="with --holdout / --calibration: re-solve the graph of "
                    "the drives built before in --out and package them again (no simulation or rebuild)")
    ap.add_argument("--graph", action="append", default=[], metavar="KEY=VALUE",
                    help="with --holdout / --calibration: set this processing.graph field over the city files' "
                    "(repeatable), e.g. variance_components=inflate; SECTION.FIELD=VALUE sets another processing "
                    "section's (odometry.gyro_denoise=true: a rebuild, not --regraph)")
    args = ap.parse_args()
    graph = dict(kv.split("=", 1) for kv in args.graph)
    if graph.get("variance_components", "off") != "off":  # each drive's variance factors, as the graph logs them
        import logging

        handler = logging.StreamHandler(sys.stdout)
        handler.addFilter(lambda r: r.getMessage().startswith("graph: variance factors"))
        logging.getLogger("agloc.graph.factor_graph").addHandler(handler)
        logging.getLogger("agloc.graph.factor_graph").setLevel(logging.INFO)

    if args.holdout or args.calibration:
        which = "holdout" if args.holdout else "calibration"
        out = args.out if args.out != ap.get_default("out") else Path(f"/tmp/agloc-bench-{which}")
        res = run_set(HOLDOUT if args.holdout else CALIBRATION, out, args.keep_city, args.regraph, which, graph,
                      args.honest_draws)
        if args.json:
            args.json.write_text(json.dumps(res, indent=2, default=str))
        return

    rows = []
    for profile in args.profiles.split(","):
        for grade in args.grades.split(","):
            print(f"{profile} / {grade}:", flush=True)
            length = args.helmet_length_m if profile == "helmet" and args.helmet_length_m else args.length_m
            city = simulate_city(args.out, profile, grade, length, args.seed, args.keep_city, args.camera_rate_hz)
            m, build_s, work, seq = build_row(city, args.out)
            row: dict[str, Any] = {"profile": profile, "imu": grade, "length_m": length, "build_s": build_s, **m}
            if args.methods:
                row["methods"] = compare_methods(city, work)
            if args.honest_draws:
                row["honest"] = honest_coverage(city, work, seq, args.honest_draws, m)
            rows.append(row)
            print(f"  built in {build_s:.0f} s: position mean {m['pos_mean']:.4f} max {m['pos_max']:.4f} m, "
                  f"rotation mean {m['rot_mean']:.4f} max {m['rot_max']:.4f} deg", flush=True)
    print()
    print(f"seed {args.seed}, camera {args.camera_rate_hz} Hz, ALS offset {ALS_OFFSET} m, epoch change {EPOCH_CHANGE}, "
          f"camera clock offset {CAMERA_TIME_OFFSET_S} s")
    print("| profile | IMU | length (m) | images | position mean / p95 / max (m) | rotation mean / p95 / max (deg) | "
          "within 2σ position / rotation | first 10 s / last 2 s max (m) | build (s) | target |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['profile']} | {r['imu']} | {r['length_m']:.0f} | {r['n']} | {r['pos_mean']:.3f} / {r['pos_p95']:.3f} / "
              f"{r['pos_max']:.3f} | {r['rot_mean']:.3f} / {r['rot_p95']:.3f} / {r['rot_max']:.3f} | "
              f"{100 * r['cov_pos']:.1f} / {100 * r['cov_rot']:.1f} % | {r['first10s_pos_max']:.3f} / "
              f"{r['last2s_pos_max']:.3f} | {r['build_s']:.0f} | {'met' if _ok(r) else 'missed'} |")
    if args.honest_draws:
        print()
        print("| profile | IMU | within 2σ position | honest draws: position 5 / 50 / 95 % | in 90-99 % | at or above "
              "the row | within 2σ rotation | honest draws: rotation 5 / 50 / 95 % | in 90-99 % | at or above the row |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            h = r["honest"]
            print(f"| {r['profile']} | {r['imu']} | {100 * r['cov_pos']:.1f} % | {100 * h['pos']['p05']:.1f} / "
                  f"{100 * h['pos']['p50']:.1f} / {100 * h['pos']['p95']:.1f} | {100 * h['pos']['in_band']:.0f} % | "
                  f"{100 * h['pos']['at_least_row']:.0f} % | {100 * r['cov_rot']:.1f} % | {100 * h['rot']['p05']:.1f} / "
                  f"{100 * h['rot']['p50']:.1f} / {100 * h['rot']['p95']:.1f} | {100 * h['rot']['in_band']:.0f} % | "
                  f"{100 * h['rot']['at_least_row']:.0f} % |")
    if args.methods:
        print()
        print("| profile | IMU | method | position mean / max (m) | rotation mean / p95 / max (deg) |")
        print("|---|---|---|---|---|")
        for r in rows:
            for name, m in r["methods"].items():
                print(f"| {r['profile']} | {r['imu']} | {name} | {m['pos_mean']:.4f} / {m['pos_max']:.4f} | "
                      f"{m['rot_mean']:.4f} / {m['rot_p95']:.4f} / {m['rot_max']:.4f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
