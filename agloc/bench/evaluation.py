"""Accuracy of an estimated trajectory against a reference: APE, RPE per 100 m, checkpoints, plots.

The metrics follow evo's definitions without alignment (the dataset's frame is the ALS frame, so a
pose that is off in that frame is wrong, however consistent its shape): the absolute position error
of pose i is ``|t_est_i - t_ref_i|`` and its rotation error the angle of ``R_ref_i^T R_est_i``. The
relative pose error over 100 m (KITTI style) compares ``T_i^-1 T_j`` of both trajectories for every
pair whose reference travel between i and j first reaches 100 m.

Checkpoints (paper, Table of checkpoint errors): a checkpoint ``p`` is a point picked in the ALS.
Each scan observing it within ``observe_radius_m`` carries it into the MLS map through its estimated
pose, as ``T_est(t) @ T_ref(t)^-1 @ p`` (the world point seen in the true scan, mapped through the
estimated pose); its position in the MLS map is the mean over the observing scans (the point a
person picks in the accumulated map), and its error is the distance of that mean to ``p``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from agloc.errors import AglocError, ReleaseError
from agloc.trajectory import Trajectory, invert_T
from agloc.types import JsonObject

__all__ = [
    "als_offset",
    "evaluate",
    "load_checkpoints",
    "load_release_trajectory",
    "plot_error_histogram",
    "plot_trajectory",
    "position_errors",
    "reference_at",
    "reference_lidar",
    "rotation_errors_deg",
    "rpe",
]


def _stats(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "max": float("nan"), "rmse": float("nan")}
    return {"mean": float(x.mean()), "median": float(np.median(x)), "max": float(x.max()),
            "rmse": float(np.sqrt(np.mean(x**2)))}


def _angles_deg(R: np.ndarray) -> np.ndarray:
    """(N,) rotation angle of (N, 3, 3) rotations, degrees (robust near 0 and 180)."""
    c = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    skew = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = 0.5 * np.linalg.norm(skew, axis=1)
    return np.degrees(np.arctan2(s, c))


def _check_pair(estimate: Trajectory, reference: Trajectory) -> None:
    if len(estimate) != len(reference):
        raise AglocError(f"estimate has {len(estimate)} poses, reference {len(reference)}; evaluate them at "
                         "the same stamps (interpolate the reference first)")
    if len(estimate) and not np.allclose(estimate.stamps, reference.stamps, atol=1e-6):
        raise AglocError("estimate and reference stamps differ; interpolate the reference at the estimate's stamps")


def position_errors(estimate: Trajectory, reference: Trajectory) -> np.ndarray:
    """(N,) absolute position error per pose, metres."""
    _check_pair(estimate, reference)
    return np.linalg.norm(estimate.positions - reference.positions, axis=1)


def rotation_errors_deg(estimate: Trajectory, reference: Trajectory) -> np.ndarray:
    """(N,) absolute rotation error per pose, degrees."""
    _check_pair(estimate, reference)
    R = np.einsum("nji,njk->nik", reference.poses[:, :3, :3], estimate.poses[:, :3, :3])
    return _angles_deg(R)


def rpe(estimate: Trajectory, reference: Trajectory, delta_m: float = 100.0) -> dict[str, float]:
    """Relative pose error over ``delta_m`` of reference travel.

    Returns ``translation_pct`` (mean translational error, % of the distance), ``rotation_deg_per_100m``
    (mean rotation error scaled to 100 m), and ``n_pairs``; NaN when the reference is shorter.
    """
    _check_pair(estimate, reference)
    d = reference.distances()
    i = np.arange(len(d))
    j = np.searchsorted(d, d + delta_m, side="left")
    ok = j < len(d)
    i, j = i[ok], j[ok]
    if len(i) == 0:
        return {"translation_pct": float("nan"), "rotation_deg_per_100m": float("nan"), "n_pairs": 0}
    rel_ref = invert_T(reference.poses[i]) @ reference.poses[j]
    rel_est = invert_T(estimate.poses[i]) @ estimate.poses[j]
    E = invert_T(rel_ref) @ rel_est
    length = d[j] - d[i]
    t_pct = 100.0 * np.linalg.norm(E[:, :3, 3], axis=1) / length
    r_100 = _angles_deg(E[:, :3, :3]) * (100.0 / length)
    return {"translation_pct": float(t_pct.mean()), "rotation_deg_per_100m": float(r_100.mean()),
            "n_pairs": int(len(i))}


def _checkpoint_errors(estimate: Trajectory, reference: Trajectory, checkpoints: np.ndarray,
                       radius: float) -> np.ndarray:
    cps = np.asarray(checkpoints, dtype=np.float64).reshape(-1, 3)
    from scipy.spatial import cKDTree

    tree = cKDTree(reference.positions)
    T_delta = estimate.poses @ invert_T(reference.poses)  # T_est(t) T_ref(t)^-1, per pose
    out = np.full(len(cps), np.nan)
    for m, nbrs in enumerate(tree.query_ball_point(cps, r=radius)):
        if not nbrs:
            continue
        Td = T_delta[nbrs]
        p_est = np.einsum("nij,j->ni", Td[:, :3, :3], cps[m]) + Td[:, :3, 3]
        out[m] = float(np.linalg.norm(p_est.mean(axis=0) - cps[m]))
    return out


def evaluate(estimate: Trajectory, reference: Trajectory, *, checkpoints: np.ndarray | None = None,
             observe_radius_m: float = 40.0) -> JsonObject:
    """Metrics of ``estimate`` against ``reference`` at the same stamps (same moving frame).

    Returns a JSON-ready dict: ``n_poses``, ``position_error_m`` and ``rotation_error_deg`` (each
    mean/median/max/rmse), ``rpe_100m`` (translation_pct, rotation_deg_per_100m, n_pairs) and, with
    checkpoints (M, 3) metres in the map frame, ``checkpoint_error_m`` (avg/min/max, n_observed:
    checkpoints with at least one pose within ``observe_radius_m``; values NaN when none is).
    """
    pe = position_errors(estimate, reference)
    re = rotation_errors_deg(estimate, reference)
    out: JsonObject = {
        "n_poses": len(estimate),
        "position_error_m": _stats(pe),
        "rotation_error_deg": _stats(re),
        "rpe_100m": rpe(estimate, reference),
    }
    if checkpoints is not None:
        ce = _checkpoint_errors(estimate, reference, checkpoints, observe_radius_m)
        seen = ce[np.isfinite(ce)]
        out["checkpoint_error_m"] = {
            "avg": float(seen.mean()) if seen.size else float("nan"),
            "min": float(seen.min()) if seen.size else float("nan"),
            "max": float(seen.max()) if seen.size else float("nan"),
            "n_observed": int(seen.size),
            "n_total": int(len(ce)),
        }
    return out


# --------------------------------------------------------------------------------------------
# Release and truth files


def load_release_trajectory(sequence_dir: str | Path) -> Trajectory:
    """``poses.txt`` (16 values a line, row-major ``T_map_lidar``) and ``times.txt`` of a release sequence."""
    d = Path(sequence_dir)
    poses_f, times_f = d / "poses.txt", d / "times.txt"
    for f in (poses_f, times_f):
        if not f.is_file():
            raise ReleaseError(f"{f}: missing; a release sequence folder holds poses.txt and times.txt")
    try:
        P = np.loadtxt(poses_f, ndmin=2)
        t = np.loadtxt(times_f, ndmin=1)
    except ValueError as exc:
        raise ReleaseError(f"{d}: poses.txt / times.txt hold non-numeric values: {exc}") from None
    if P.shape[1] != 16:
        raise ReleaseError(f"{poses_f}: each line needs 16 values (row-major 4x4), got {P.shape[1]}")
    if len(P) != len(t):
        raise ReleaseError(f"{d}: poses.txt has {len(P)} lines but times.txt {len(t)}; they must match")
    poses = P.reshape(-1, 4, 4)
    if not np.allclose(poses[:, 3], [0, 0, 0, 1], atol=1e-6):
        raise ReleaseError(f"{poses_f}: last row of every pose must be 0 0 0 1")
    try:
        return Trajectory(t, poses, "lidar")
    except AglocError as exc:
        raise ReleaseError(f"{d}: {exc}") from None


def load_checkpoints(path: str | Path) -> tuple[list[str], list[str], np.ndarray]:
    """``checkpoints.csv`` with header ``id,kind,x,y,z`` -> (ids, kinds, (M, 3) metres map frame)."""
    import csv

    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise AglocError(f"{p}: cannot read checkpoints: {exc}") from None
    ids: list[str] = []
    kinds: list[str] = []
    xyz: list[list[float]] = []
    for n, r in enumerate(rows, start=2):
        try:
            ids.append(r["id"])
            kinds.append(r["kind"])
            xyz.append([float(r["x"]), float(r["y"]), float(r["z"])])
        except (KeyError, TypeError, ValueError):
            raise AglocError(f"{p}:{n}: checkpoint rows need id,kind,x,y,z with numeric x y z") from None
    return ids, kinds, np.asarray(xyz, dtype=np.float64).reshape(-1, 3)


# --------------------------------------------------------------------------------------------
# Plots


def _save_atomic(fig: Any, path: str | Path) -> None:
    from agloc.io.atomic import atomic_path

    p = Path(path)
    with atomic_path(p, suffix=p.suffix or ".png") as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight")


def plot_trajectory(before: Trajectory | None, after: Trajectory, reference: Trajectory,
                    path: str | Path) -> None:
    """Top view: reference (black), the trajectory before optimisation (grey) and after, coloured by
    its position error against the reference (same stamps), written as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    err = position_errors(after, reference)
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(reference.positions[:, 0], reference.positions[:, 1], "k--", lw=1, label="reference")
    if before is not None:
        ax.plot(before.positions[:, 0], before.positions[:, 1], color="0.6", lw=1, label="before")
    sc = ax.scatter(after.positions[:, 0], after.positions[:, 1], c=err, s=4, cmap="viridis", label="after")
    fig.colorbar(sc, ax=ax, label="position error (m)")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best")
    ax.set_title(f"position error mean {err.mean():.3f} m, max {err.max():.3f} m")
    _save_atomic(fig, path)
    plt.close(fig)


def plot_error_histogram(estimate: Trajectory, reference: Trajectory, path: str | Path, *,
                         before: Trajectory | None = None, before_reference: Trajectory | None = None) -> None:
    """Histograms of position (m) and rotation (deg) errors, after (and before, if given, against
    ``before_reference`` when its stamps are not the estimate's), as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    sets = [("after", estimate, reference)]
    if before is not None:
        sets.append(("before", before, before_reference if before_reference is not None else reference))
    errs = [(name, position_errors(tr, ref), rotation_errors_deg(tr, ref)) for name, tr, ref in sets]
    # shared bins from zero, so before and after compare and constant errors still plot
    top_p = max(float(e[1].max()) for e in errs) * 1.05 + 1e-6
    top_r = max(float(e[2].max()) for e in errs) * 1.05 + 1e-6
    for name, pe, re in errs:
        axes[0].hist(pe, bins=np.linspace(0.0, top_p, 51), alpha=0.6, label=name)
        axes[1].hist(re, bins=np.linspace(0.0, top_r, 51), alpha=0.6, label=name)
    axes[0].set_xlabel("position error (m)")
    axes[1].set_xlabel("rotation error (deg)")
    for a in axes:
        a.set_ylabel("poses")
        a.legend()
    _save_atomic(fig, path)
    plt.close(fig)


def _json_safe(obj: object) -> object:
    """NaN and infinities become null, so the JSON is strict."""
    import math

    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.floating):
        return _json_safe(float(obj))
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def reference_at(truth_dir: str | Path, sequence: str, stamps: np.ndarray) -> Trajectory:
    """True ``T_map_lidar`` at the release's image ``stamps`` (header stamps).

    Where the truth has the camera's own poses (``T_map_camera.tum``, keyed by header stamp, each the
    pose at the frame's capture time) and the extrinsics, and every stamp is one of its frames, the
    reference is ``T_map_camera @ T_cam_lidar`` at exactly those frames: exact at the capture time,
    also when the camera's clock is offset from the LiDAR's. Otherwise :func:`reference_lidar`'s. Either
    is moved by the truth's ALS georeferencing offset (:func:`als_offset`): the release's frame is the ALS
    frame, so that is where its poses belong.
    """
    import yaml

    truth = Path(truth_dir)
    shift = als_offset(truth)
    q = np.asarray(stamps, dtype=np.float64)
    cam_f, ext_f = truth / sequence / "T_map_camera.tum", truth / "extrinsics.yaml"
    if cam_f.is_file() and ext_f.is_file() and len(q):
        cam = Trajectory.load_tum(cam_f, frame="camera")
        j = np.clip(np.searchsorted(cam.stamps, q), 1, len(cam) - 1) if len(cam) > 1 else np.zeros(len(q), int)
        if len(cam) > 1:
            j = np.where(np.abs(cam.stamps[j - 1] - q) < np.abs(cam.stamps[j] - q), j - 1, j)
        if np.all(np.abs(cam.stamps[j] - q) < 2e-6):
            ext = yaml.safe_load(ext_f.read_text()) or {}
            if "T_cam_lidar" in ext:
                T_cam_lidar = np.asarray(ext["T_cam_lidar"], dtype=np.float64)
                poses = cam.poses[j] @ T_cam_lidar
                poses[:, :3, 3] += shift
                return Trajectory(q, poses, "lidar")
    return reference_lidar(truth, sequence, q)


def reference_lidar(truth_dir: str | Path, sequence: str, stamps: np.ndarray) -> Trajectory:
    """True ``T_map_lidar`` at any ``stamps`` (keyframes, scans, images), moved by the ALS offset
    (:func:`als_offset`) into the release's frame.

    Where the truth holds the body's dense motion (``T_map_imu.tum``: the simulator writes it at the IMU's
    rate) and ``extrinsics.yaml``'s ``T_imu_lidar``, the reference is ``T_map_imu @ T_imu_lidar``
    interpolated there: ``T_map_lidar.tum`` has one pose per sweep (10 Hz), and interpolated at the default
    city's keyframes it is off by 0.0028 deg on average and up to 0.20 deg (where the yaw rate changes
    within a sweep), and up to 2.8 mm: a quarter of the rotation errors it would measure.
    Otherwise (a survey's reference) ``T_map_lidar.tum`` is interpolated. Raises AglocError where the
    reference is missing or does not span the stamps."""
    import yaml

    truth = Path(truth_dir)
    q = np.asarray(stamps, dtype=np.float64)
    tum = truth / sequence / "T_map_lidar.tum"
    imu_f, ext_f = truth / sequence / "T_map_imu.tum", truth / "extrinsics.yaml"
    T_imu_lidar = None
    if imu_f.is_file() and ext_f.is_file():
        ext = yaml.safe_load(ext_f.read_text()) or {}
        if "T_imu_lidar" in ext:
            T_imu_lidar = np.asarray(ext["T_imu_lidar"], dtype=np.float64)
            if T_imu_lidar.shape != (4, 4) or not np.all(np.isfinite(T_imu_lidar)):
                raise AglocError(f"{ext_f}: T_imu_lidar must be a finite 4x4 matrix, got shape {T_imu_lidar.shape}")
    src = imu_f if T_imu_lidar is not None else tum
    if not src.is_file():
        raise AglocError(f"{tum}: reference trajectory missing (expected TRUTH/<sequence>/T_map_lidar.tum)")
    ref = Trajectory.load_tum(src)
    if len(q) and (q.min() < ref.stamps[0] - 1e-6 or q.max() > ref.stamps[-1] + 1e-6):
        raise AglocError(f"{src}: the reference spans {ref.stamps[0]:.3f}-{ref.stamps[-1]:.3f} s, not the stamps "
                         f"{q.min():.3f}-{q.max():.3f} s asked for")
    out = ref.interpolate(np.clip(q, ref.stamps[0], ref.stamps[-1]))
    poses = out.poses @ T_imu_lidar if T_imu_lidar is not None else out.poses
    poses[:, :3, 3] += als_offset(truth)
    return Trajectory(q, poses, "lidar")


def als_offset(truth_dir: str | Path) -> np.ndarray:
    """(3,) m: the ALS georeferencing offset of a truth folder (``als.yaml``'s ``als_offset_enu_m``;
    zeros without one). The synthetic tiles were written shifted by it, so poses registered to
    them, and checkpoints picked in them, lie shifted by it too."""
    import yaml

    f = Path(truth_dir) / "als.yaml"
    if not f.is_file():
        return np.zeros(3)
    doc = yaml.safe_load(f.read_text()) or {}
    off = np.asarray(doc.get("als_offset_enu_m", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(-1)
    if off.shape != (3,) or not np.all(np.isfinite(off)):
        raise AglocError(f"{f}: als_offset_enu_m needs three finite numbers (east, north, up m), got {off.tolist()}")
    return off


def evaluate_release_sequence(sequence_dir: str | Path, truth_dir: str | Path, *, json_out: str | Path | None = None,
                              plots_dir: str | Path | None = None, before: Trajectory | None = None,
                              observe_radius_m: float = 40.0) -> JsonObject:
    """Accuracy of a released sequence (``poses.txt``, ``times.txt``) against a truth folder.

    The truth folder holds ``<sequence>/T_map_lidar.tum`` and optionally ``checkpoints.csv``
    (``agloc synth`` writes both; a survey's reference can be brought in the same form). The
    reference at the release's image stamps is :func:`reference_at`'s. Returns the metrics of :func:`evaluate`
    plus ``sequence``, ``reference`` and ``plots`` (PNG paths written).
    """
    import json

    seq_dir, truth = Path(sequence_dir), Path(truth_dir)
    est = load_release_trajectory(seq_dir)
    seq = seq_dir.resolve().name
    tum = truth / seq / "T_map_lidar.tum"
    if not tum.is_file():
        raise AglocError(f"{tum}: reference trajectory missing (expected TRUTH/<sequence>/T_map_lidar.tum)")
    ref = reference_at(truth, seq, est.stamps)
    cp_file = truth / "checkpoints.csv"
    checkpoints = load_checkpoints(cp_file)[2] + als_offset(truth) if cp_file.is_file() else None
    metrics = evaluate(est, ref, checkpoints=checkpoints, observe_radius_m=observe_radius_m)
    metrics["sequence"] = seq
    metrics["reference"] = str(tum)
    metrics["plots"] = []
    if plots_dir is not None:
        pdir = Path(plots_dir)
        pre, ref_pre = None, None
        if before is not None:
            # an initial trajectory (a span file, an INS log) may start after the first image or end
            # before the last: the "before" curve covers the images inside its span only
            inside = (est.stamps >= before.stamps[0]) & (est.stamps <= before.stamps[-1])
            if inside.any():
                pre = before.interpolate(est.stamps[inside])
                ref_pre = Trajectory(ref.stamps[inside], ref.poses[inside], ref.frame)
        plot_trajectory(pre, est, ref, pdir / "trajectory.png")
        plot_error_histogram(est, ref, pdir / "error_histogram.png", before=pre, before_reference=ref_pre)
        metrics["plots"] = [str(pdir / "trajectory.png"), str(pdir / "error_histogram.png")]
    metrics = dict(_json_safe(metrics))  # type: ignore[call-overload]
    if json_out is not None:
        from agloc.io.atomic import write_text_atomic

        write_text_atomic(json_out, json.dumps(metrics, indent=2))
    return metrics
