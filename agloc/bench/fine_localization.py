"""Fine-localization scoring on a release: RRE/RTE, registration recall, sweep, wrong-frame check.

For each scored image a method submits an estimated ``T_map_lidar`` (or ``T_map_cam`` with
``frame="camera"``). Two rotation errors are reported, because the field uses both:

* ``RRE`` (the paper family: the agloc paper; DeepI2P and CorrI2P sum the ``xzy`` angles of the
  camera-frame relative pose): with ``r`` the Euler angles (scipy ``xyz``, degrees) of
  ``R_gt⁻¹ · R_e``, ``RRE = Σ|r_i|``. It depends on the axis order and the frame, and exceeds the
  rotation angle (up to about √3 times for small errors);
* ``RRE_geodesic``: the angle of ``R_gt⁻¹ · R_e`` (``arccos((tr − 1) / 2)``), the metric of
  point-cloud registration benchmarks (3DMatch, KITTI).

``RTE = ‖t_gt − t_e‖`` (metres, map frame). **Registration recall** is the share of scored images
with ``RTE < τt`` and ``RRE < τr``; the defaults ``τt = 2 m``, ``τr = 5°`` (Euler-sum RRE) are the
success criterion of the I2P registration code bases (DeepI2P, CorrI2P; docs/release-format.md
cites the files). A **sweep** of the thresholds gives the recall as a curve.

A split's images are those ``splits/<split>/images.txt`` lists (``eval``, the name before the
train/val/test rule, is read as ``test``). The scored set (``queries``) is either every image of
the split (``images``) or the benchmark protocol's windows (``windows``: one query image per
``window_spacing_m`` of travel, ``select_windows``), the query set of the reference baseline;
``auto`` takes ``windows`` when the submission holds exactly the protocol's queries. A submission missing part of its set is refused
unless ``allow_partial`` (then it is marked ``partial`` and the missing images are left out).

A submission in the wrong frame (``T_map_cam`` scored as ``T_map_lidar`` or the reverse) sits a
constant ``T_cam_lidar`` away from the truth; ``frame_check`` finds it and the result carries a
warning instead of a silent RRE of 180°.

Pure numpy/scipy (matplotlib only for the sweep's PNG); never imports the pipeline's packages.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agloc.errors import ConfigError, ReleaseError
from agloc.io import release_files as rf
from agloc.types import JsonObject

# Registration-recall thresholds of the I2P papers' code (DeepI2P, CorrI2P): RTE < 2 m, RRE < 5°.
DEFAULT_RTE_THRESHOLD_M = 2.0
DEFAULT_RRE_THRESHOLD_DEG = 5.0
# The benchmark protocol's windows (docs/fine-baseline.md); the SfM baseline uses the same defaults.
WINDOW_SPACING_M = 100.0
WINDOW_RADIUS_M = 15.0
MAX_WINDOW_IMAGES = 15
# Sweep: RTE thresholds 0..10 m; the RRE threshold keeps the defaults' ratio (2.5° a metre).
SWEEP_RTE_M = tuple(float(x) for x in np.round(np.arange(0.0, 10.0001, 0.25), 2))
QUERY_SETS = ("auto", "images", "windows")
RRE_DEFINITIONS = ("euler", "geodesic")
# Evaluation split when none is named: the newest layout's name first, then the old one.
EVAL_SPLITS = ("test", "eval")


def _city(key: str) -> str:
    return key.split("/", 1)[0]


# ----------------------------------------------------------------------------------------------
# Errors of one pose


def pose_errors(T_gt: np.ndarray, T_e: np.ndarray) -> tuple[float, float]:
    """(RRE degrees, RTE metres) of one estimate, as the paper defines them.

    ``r`` = the Euler angles of ``R_gt⁻¹ · R_e`` (scipy ``xyz``: extrinsic rotations about x, y, z,
    degrees), ``RRE = Σ|r_i|``; ``RTE = ‖t_gt − t_e‖₂`` (metres, map frame).
    """
    from scipy.spatial.transform import Rotation

    R_rel = T_gt[:3, :3].T @ T_e[:3, :3]
    r = Rotation.from_matrix(R_rel).as_euler("xyz", degrees=True)
    return float(np.abs(r).sum()), float(np.linalg.norm(T_gt[:3, 3] - T_e[:3, 3]))


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle(s), degrees, of (3, 3) or (N, 3, 3) rotation matrices (``arccos((tr − 1) / 2)``)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def geodesic_rre(T_gt: np.ndarray, T_e: np.ndarray) -> float:
    """Geodesic rotation error, degrees: the angle of ``R_gt⁻¹ · R_e`` (both (4, 4))."""
    return float(rotation_angle_deg(np.asarray(T_gt)[:3, :3].T @ np.asarray(T_e)[:3, :3]))


def registration_recall(rre_deg: np.ndarray, rte_m: np.ndarray, rre_max_deg: float = DEFAULT_RRE_THRESHOLD_DEG,
                        rte_max_m: float = DEFAULT_RTE_THRESHOLD_M) -> float:
    """Share of images with ``RTE < rte_max_m`` and ``RRE < rre_max_deg`` (NaN for none)."""
    rre = np.asarray(rre_deg, dtype=np.float64)
    rte = np.asarray(rte_m, dtype=np.float64)
    if rre.size == 0:
        return float("nan")
    return float(np.mean((rte < rte_max_m) & (rre < rre_max_deg)))


def threshold_sweep(rre_deg: np.ndarray, rre_geodesic_deg: np.ndarray, rte_m: np.ndarray,
                    rte_thresholds_m: Sequence[float] = SWEEP_RTE_M,
                    deg_per_m: float = DEFAULT_RRE_THRESHOLD_DEG / DEFAULT_RTE_THRESHOLD_M) -> list[dict[str, float]]:
    """Recall at each RTE threshold ``τt`` with ``τr = deg_per_m · τt``: one row a threshold.

    Columns: ``rte_threshold_m``, ``rre_threshold_deg``, ``recall`` (RTE and Euler-sum RRE under
    both), ``recall_geodesic`` (RTE and geodesic RRE), ``rte_only``, ``rre_only`` (Euler sum) and
    ``rre_geodesic_only``: the shares under one threshold alone.
    """
    rre = np.asarray(rre_deg, dtype=np.float64)
    geo = np.asarray(rre_geodesic_deg, dtype=np.float64)
    rte = np.asarray(rte_m, dtype=np.float64)
    n = max(len(rte), 1)
    rows = []
    for t in rte_thresholds_m:
        r = deg_per_m * float(t)
        rows.append({"rte_threshold_m": float(t), "rre_threshold_deg": r,
                     "recall": float(np.sum((rte < t) & (rre < r)) / n),
                     "recall_geodesic": float(np.sum((rte < t) & (geo < r)) / n),
                     "rte_only": float(np.sum(rte < t) / n), "rre_only": float(np.sum(rre < r) / n),
                     "rre_geodesic_only": float(np.sum(geo < r) / n)})
    return rows


# ----------------------------------------------------------------------------------------------
# Wrong-frame check


def frame_check(T_gt: np.ndarray, T_e: np.ndarray, T_cam_lidar: np.ndarray, frame: str = "lidar",
                improvement: float = 0.5, min_share: float = 0.8) -> JsonObject:
    """Whether the estimates sit a constant ``T_cam_lidar`` away from the truth (the wrong frame).

    T_gt, T_e: (N, 4, 4) truth and estimates in the scored frame (``frame``); T_cam_lidar: (4, 4) or
    (N, 4, 4), each image's calibration. Both directions are tried: ``E · T_cam_lidar`` (a
    ``T_map_cam`` submitted as ``T_map_lidar``) and ``E · T_cam_lidar⁻¹`` (a ``T_map_lidar``
    submitted as ``T_map_cam``). A direction is flagged when moving the estimates by it at least
    halves (``improvement``) the median geodesic RRE and brings at least ``min_share`` of the images
    closer in rotation; for an offset without rotation (under 0.1°) the same of the RTE (offsets
    under 1 cm and 0.1° are never flagged). A random error or a good estimate is not brought closer by a fixed
    offset, so it is never flagged. Returns ``{"suspect": bool, "direction": ..., "message": ...,
    "median_rre_geodesic_deg": raw, "median_rte_m": raw, "corrected": {...}}``.
    """
    G = np.asarray(T_gt, dtype=np.float64).reshape(-1, 4, 4)
    E = np.asarray(T_e, dtype=np.float64).reshape(-1, 4, 4)
    X = np.broadcast_to(np.asarray(T_cam_lidar, dtype=np.float64), G.shape)
    out: JsonObject = {"suspect": False, "direction": None, "message": "", "corrected": {}}
    if len(G) == 0:
        return out

    def errs(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rot = rotation_angle_deg(np.transpose(G[:, :3, :3], (0, 2, 1)) @ A[:, :3, :3])
        return rot, np.linalg.norm(G[:, :3, 3] - A[:, :3, 3], axis=1)

    rot0, t0 = errs(E)
    out["median_rre_geodesic_deg"] = float(np.median(rot0))
    out["median_rte_m"] = float(np.median(t0))
    has_rot = bool(np.median(rotation_angle_deg(X[:, :3, :3])) > 0.1)
    has_t = bool(np.median(np.linalg.norm(X[:, :3, 3], axis=1)) > 0.01)
    if not (has_rot or has_t):
        return out
    # which file a submission in the other frame would have been, and what to do about it
    told = {"times_T_cam_lidar": ("T_map_cam (camera poses, as poses_cam.tum)", "--frame camera"),
            "times_T_lidar_cam": ("T_map_lidar (LiDAR poses, as poses.txt)", "--frame lidar")}
    for name, A in (("times_T_cam_lidar", E @ X), ("times_T_lidar_cam", E @ np.linalg.inv(X))):
        rot1, t1 = errs(A)
        closer = np.ones(len(G), bool)
        ok = True
        if has_rot:
            # a calibration's rotation (tens of degrees) is the signature; its lever arm (decimetres)
            # moves a position by at most its length, often less than a method's own position error
            ok &= bool(np.median(rot1) <= improvement * np.median(rot0))
            closer &= rot1 < rot0
        else:
            ok &= bool(np.median(t1) <= improvement * np.median(t0))
            closer &= t1 < t0
        share = float(np.mean(closer))
        out["corrected"][name] = {"median_rre_geodesic_deg": float(np.median(rot1)),
                                  "median_rte_m": float(np.median(t1)), "share_closer": share}
        if ok and share >= min_share and not out["suspect"]:
            what, fix = told[name]
            out["suspect"], out["direction"] = True, name
            out["message"] = (f"the poses sit a constant T_cam_lidar away from the truth: they look like {what} "
                              f"scored as {'T_map_lidar' if frame == 'lidar' else 'T_map_cam'} (median geodesic "
                              f"RRE {np.median(rot0):.1f} deg / RTE {np.median(t0):.2f} m as submitted, "
                              f"{np.median(rot1):.2f} deg / {np.median(t1):.2f} m in the other frame); "
                              f"score them with {fix}")
    return out


# ----------------------------------------------------------------------------------------------
# Benchmark protocol: evaluation windows


def travel(positions: np.ndarray) -> np.ndarray:
    """(K,) cumulative travelled distance, metres, along (K, 3) positions."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def select_windows(positions: np.ndarray, spacing_m: float, radius_m: float, max_images: int) -> list[tuple[int, np.ndarray]]:
    """Evaluation windows of a sequence: (query index, (n,) increasing image indices holding it).

    positions: (K, 3) metres, the images' positions in travel order. Query images lie at travel
    ``s0 + k * spacing_m`` with ``s0 = min(radius_m, total / 2)`` (so the first window is not cut
    short by the start); each window holds the images within ``radius_m`` of travel of its query,
    thinned evenly to at most ``max_images`` (the query always kept).
    """
    if spacing_m <= 0 or radius_m <= 0 or max_images < 1:
        raise ConfigError(f"window spacing ({spacing_m} m), radius ({radius_m} m) and size ({max_images}) must be positive")
    s = travel(positions)
    if len(s) == 0:
        return []
    total = float(s[-1])
    out: list[tuple[int, np.ndarray]] = []
    target = min(radius_m, total / 2.0)
    last_q = -1
    while target <= total + 1e-9:
        q = int(np.searchsorted(s, target - 1e-9, side="left"))
        q = min(q, len(s) - 1)
        if q != last_q:
            members = np.nonzero(np.abs(s - s[q]) <= radius_m)[0]
            if len(members) > max_images:
                pick = np.unique(np.linspace(0, len(members) - 1, max_images).round().astype(np.int64))
                members = np.union1d(members[pick], [q])
            out.append((q, members.astype(np.int64)))
            last_q = q
        target += spacing_m
    return out


@dataclass(frozen=True)
class WindowProtocol:
    """The protocol's windows: one query per ``spacing_m`` of camera travel (``select_windows``)."""

    spacing_m: float = WINDOW_SPACING_M
    radius_m: float = WINDOW_RADIUS_M
    max_images: int = MAX_WINDOW_IMAGES

    def describe(self) -> str:
        return (f"protocol windows: one query per {self.spacing_m:g} m of travel, images within "
                f"{self.radius_m:g} m, at most {self.max_images}")


# ----------------------------------------------------------------------------------------------
# Release access: which images a split holds


@dataclass
class SplitSequence:
    """One sequence's part in a split.

    path: ``city/sequence``. stems: (K,) image stems; T_map_lidar: (K, 4, 4) truth (poses.txt);
    T_cam_lidar: (4, 4); members: (K,) bool, the images of the split.
    """

    path: str
    stems: list[str]
    T_map_lidar: np.ndarray
    T_cam_lidar: np.ndarray
    members: np.ndarray

    @property
    def camera_positions(self) -> np.ndarray:
        """(K, 3) camera centres, metres, city ENU frame."""
        return (self.T_map_lidar @ np.linalg.inv(self.T_cam_lidar))[:, :3, 3]


def _release_sequences(root: Path) -> list[tuple[str, str]]:
    where = f"{root}/release.json"
    try:
        doc = rf.load_release_json((root / "release.json").read_bytes(), where)
        return [(str(s["path"]), str(s["split"])) for s in doc["sequences"]]
    except (OSError, KeyError, TypeError) as exc:
        raise ReleaseError(f"{where}: missing or without sequences ({exc})") from None


def _image_lists(root: Path) -> dict[str, Path]:
    """split name -> ``splits/<split>/images.txt`` (train/val/test releases; none in older ones)."""
    sroot = Path(root) / "splits"
    if not sroot.is_dir():
        return {}
    return {p.parent.name: p for p in sorted(sroot.glob("*/images.txt"))}


def release_splits(root: Path) -> list[str]:
    """The split names of a release, sorted: those with ``splits/<split>/images.txt`` (train/val/test
    releases), else its sequences' ``split`` (release.json; ``eval`` in older releases)."""
    root = Path(root)
    lists = _image_lists(root)
    if lists:
        return sorted(lists)
    return sorted({sp for _, sp in _release_sequences(root)})


def resolve_split(root: Path, split: str) -> str:
    """``split`` as the release names it: ``eval`` (the name before the train/val/test rule) is
    ``test`` in a release that has a test split and no eval split; ``all`` stays ``all``."""
    if split == "eval":
        names = release_splits(Path(root))
        if "eval" not in names and "test" in names:
            return "test"
    return split


def default_split(root: Path) -> str:
    """The evaluation split of a release: ``test`` (train/val/test releases), else ``eval`` (older ones)."""
    names = release_splits(Path(root))
    for name in EVAL_SPLITS:
        if name in names:
            return name
    raise ReleaseError(f"{root}/release.json: no evaluation split ({' or '.join(EVAL_SPLITS)}); its splits are "
                       f"{', '.join(names) or 'none'}: name one with --split")


def split_sequences(root: Path, split: str) -> list[SplitSequence]:
    """The sequences holding images of ``split`` (a split of ``release_splits``, or ``all``).

    Membership is read, never re-derived: in a train/val/test release ``splits/<split>/images.txt``
    lists every image of the split (``agloc.release.splits`` wrote it by the release's rule: a held-out
    region's images of a train drive are in the region's split, those of a guard band in none); an
    older release gives each image its sequence's ``split`` (release.json). Reading the list keeps
    scoring free of the pipeline's geometry packages (the reader-only install).
    """
    root = Path(root)
    lists: dict[str, Path] = {}
    if split == "all" and not (root / "release.json").is_file():
        # a packaged tree before its release metadata: every sequence folder
        paths = [(f"{p.parent.parent.name}/{p.parent.name}", "") for p in sorted(root.glob("*/*/poses.txt"))]
    else:
        paths = _release_sequences(root)
        if split != "all":
            split = resolve_split(root, split)
            names = release_splits(root)
            if split not in names:
                raise ReleaseError(f"{root}: no image of split {split!r}; the release's splits are "
                                   f"{', '.join(names) or 'none'} (or all)")
            lists = _image_lists(root)
    listed: dict[str, set[str]] | None = None
    if split != "all" and lists:
        listed = {}
        for key, _ in rf.read_key_lists(lists[split]):
            seq, stem = key.rsplit("/", 1)
            listed.setdefault(seq, set()).add(stem)
        unknown = sorted(set(listed) - {p for p, _ in paths})
        if unknown:
            raise ReleaseError(f"{lists[split]}: names sequence {unknown[0]!r}, which release.json does not list")
    out = []
    for path, seq_split in sorted(paths):
        if listed is not None and path not in listed:
            continue
        stems, poses = rf.read_sequence_images(root / path)
        T_cam_lidar = rf.read_calibration(root / path / "calib").T_cam_lidar
        if split == "all":
            members = np.ones(len(stems), bool)
        elif listed is not None:
            members = np.asarray([st in listed[path] for st in stems], dtype=bool)
            if int(members.sum()) != len(listed[path]):
                extra = sorted(listed[path] - set(stems))[0]
                raise ReleaseError(f"{lists[split]}: {path}/{extra} names no image of the sequence")
        else:
            members = np.full(len(stems), seq_split == split)
        if members.any():
            out.append(SplitSequence(path, stems, poses, T_cam_lidar, members))
    return out


def protocol_windows(seq: SplitSequence, protocol: WindowProtocol) -> list[tuple[int, np.ndarray]]:
    """The protocol's windows of a sequence's images in a split: (query index, (n,) image indices).

    Windows are drawn (``select_windows``) on each run of consecutive member images, on camera
    travel from poses.txt: the truth picks the places, as it picks the benchmark splits, and
    nothing else. The query is always a member; the other images of a window are the run's.
    """
    idx = np.nonzero(seq.members)[0]
    if idx.size == 0:
        return []
    runs = np.split(idx, np.nonzero(np.diff(idx) > 1)[0] + 1)
    cam = seq.camera_positions
    out = []
    for run in runs:
        for q, members in select_windows(cam[run], protocol.spacing_m, protocol.radius_m, protocol.max_images):
            out.append((int(run[q]), run[members]))
    return out


def coverage(scored: int, expected: int) -> JsonObject:
    """How much of what a split expects a submission scored (the coverage every score carries)."""
    return {"scored": scored, "expected": expected, "missing": expected - scored,
            "fraction": (scored / expected) if expected else float("nan")}


def _stats(values: Sequence[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "median": float("nan")}
    return {"mean": float(a.mean()), "std": float(a.std()), "median": float(np.median(a))}


# ----------------------------------------------------------------------------------------------
# Scoring


def score_fine(release_dir: Path, poses_file: Path, *, split: str | None = None, allow_partial: bool = False,
               frame: str = "lidar", queries: str = "auto", protocol: WindowProtocol | None = None,
               rte_threshold_m: float = DEFAULT_RTE_THRESHOLD_M,
               rre_threshold_deg: float = DEFAULT_RRE_THRESHOLD_DEG, rre_definition: str = "euler") -> JsonObject:
    """RRE/RTE and registration recall per region (city), per sequence and overall for a pose file.

    poses_file: ``key`` + 16 row-major values a line. split: a split of release.json (``test``,
    ``val``, ``train``, ``eval`` in older releases) or ``all``; ``None`` takes ``default_split``.
    frame: ``lidar`` (``T_map_lidar``, the convention of poses.txt) or ``camera`` (``T_map_cam``,
    poses_cam.tum). queries: ``images`` (every image of the split's sequences), ``windows`` (the
    protocol's query images, ``protocol``) or ``auto`` (``windows`` when the submission holds
    exactly those). rre_definition: which RRE the recall thresholds (``euler``: the paper family's
    Σ|Euler|; ``geodesic``). A key outside the scored set is an error; a submission missing part of
    it is refused unless ``allow_partial``. The result holds ``per_image`` rows (key, both RREs,
    RTE, success), ``sweep`` rows (``threshold_sweep``), ``frame_check`` and ``warnings``.
    """
    if frame not in ("lidar", "camera"):
        raise ReleaseError(f"unknown pose frame {frame!r}; use lidar (T_map_lidar) or camera (T_map_cam)")
    if queries not in QUERY_SETS:
        raise ReleaseError(f"unknown query set {queries!r}; use {', '.join(QUERY_SETS)}")
    if rre_definition not in RRE_DEFINITIONS:
        raise ReleaseError(f"unknown RRE definition {rre_definition!r}; use {' or '.join(RRE_DEFINITIONS)}")
    if rte_threshold_m <= 0 or rre_threshold_deg <= 0:
        raise ReleaseError("registration-recall thresholds must be positive")
    root = Path(release_dir)
    split = default_split(root) if split is None else resolve_split(root, split)
    protocol = protocol or WindowProtocol()
    seqs = split_sequences(root, split)
    if not seqs:
        raise ReleaseError(f"{root}: the release holds no sequence of split {split!r}")
    names = [s.path for s in seqs]
    est = rf.read_keyed_poses(poses_file)
    gt: dict[str, dict[str, np.ndarray]] = {}
    members: dict[str, set[str]] = {}
    calib: dict[str, np.ndarray] = {}
    windows: dict[str, list[str]] = {}
    for sq in seqs:
        poses = sq.T_map_lidar @ np.linalg.inv(sq.T_cam_lidar) if frame == "camera" else sq.T_map_lidar
        gt[sq.path] = dict(zip(sq.stems, poses, strict=True))
        members[sq.path] = {st for st, m in zip(sq.stems, sq.members, strict=True) if m}
        calib[sq.path] = sq.T_cam_lidar
        if queries != "images":
            windows[sq.path] = [sq.stems[q] for q, _ in protocol_windows(sq, protocol)]
    window_keys = {f"{seq}/{st}" for seq, sts in windows.items() for st in sts}
    query_set = queries
    if queries == "auto":
        query_set = "windows" if window_keys and set(est) == window_keys else "images"
    expected_keys = ([f"{seq}/{st}" for seq in names for st in windows[seq]] if query_set == "windows"
                     else [f"{sq.path}/{st}" for sq in seqs for st, m in zip(sq.stems, sq.members, strict=True) if m])
    expected_set = set(expected_keys)
    rows: list[JsonObject] = []
    G, E, X = [], [], []
    for key, T_e in sorted(est.items()):
        seq, stem = key.rsplit("/", 1)
        if seq not in gt:
            other = "" if not (root / seq / "poses.txt").is_file() else f" (it is not in the {split!r} split)"
            raise ReleaseError(f"{poses_file}: {key!r} names sequence {seq!r}, which is not scored{other}; "
                               f"the {split!r} split holds {', '.join(names)}")
        if stem not in gt[seq]:
            raise ReleaseError(f"{poses_file}: {key!r}: sequence {seq!r} has no image {stem!r}")
        if stem not in members[seq]:
            raise ReleaseError(f"{poses_file}: {key!r} is not an image of the {split!r} split (a held-out region's "
                               "rule puts it in another split or in a guard band)")
        if key not in expected_set:
            raise ReleaseError(f"{poses_file}: {key!r} is not a query of the {protocol.describe()}; score every "
                               "image with --queries images")
        T_gt = gt[seq][stem]
        rre, rte = pose_errors(T_gt, T_e)
        geo = geodesic_rre(T_gt, T_e)
        used = rre if rre_definition == "euler" else geo
        rows.append({"key": key, "rre_deg": rre, "rre_geodesic_deg": geo, "rte_m": rte,
                     "success": bool(rte < rte_threshold_m and used < rre_threshold_deg)})
        G.append(T_gt)
        E.append(T_e)
        X.append(calib[seq])
    if len(rows) < len(expected_keys) and not allow_partial:
        missing = [k for k in expected_keys if k not in est]
        shown = ", ".join(missing[:3]) + (", ..." if len(missing) > 3 else "")
        what = "protocol-window queries" if query_set == "windows" else "images"
        raise ReleaseError(f"{poses_file}: {len(rows)} of {len(expected_keys)} {what} submitted, "
                           f"{len(expected_keys) - len(rows)} missing ({shown}); a partial submission is not scored "
                           "unless --allow-partial is given (then missing images are left out and the result is "
                           "marked partial)")
    check = frame_check(np.asarray(G).reshape(-1, 4, 4), np.asarray(E).reshape(-1, 4, 4),
                        np.asarray(X).reshape(-1, 4, 4), frame=frame)
    thresholds = {"rte_m": rte_threshold_m, "rre_deg": rre_threshold_deg, "rre_definition": rre_definition}
    out: JsonObject = {
        "split": split, "frame": frame, "queries": query_set,
        "protocol": ({"spacing_m": protocol.spacing_m, "radius_m": protocol.radius_m,
                      "max_images": protocol.max_images, "description": protocol.describe()}
                     if query_set == "windows" else None),
        "thresholds": thresholds, "coverage": coverage(len(rows), len(expected_keys)),
        "partial": len(rows) < len(expected_keys), "frame_check": check,
        "warnings": [check["message"]] if check["suspect"] else [],
        "per_region": {}, "per_sequence": {}, "per_image": rows}
    expected_per_seq = {seq: sum(1 for k in expected_keys if k.rsplit("/", 1)[0] == seq) for seq in names}
    for seq in names:
        out["per_sequence"][seq] = _group([r for r in rows if r["key"].rsplit("/", 1)[0] == seq],
                                          expected_per_seq[seq], thresholds)
    for city in sorted({_city(s) for s in names}):
        out["per_region"][city] = _group([r for r in rows if _city(r["key"]) == city],
                                         sum(n for s, n in expected_per_seq.items() if _city(s) == city), thresholds)
    out["overall"] = _group(rows, len(expected_keys), thresholds)
    out["sweep"] = threshold_sweep(np.asarray([r["rre_deg"] for r in rows]),
                                   np.asarray([r["rre_geodesic_deg"] for r in rows]),
                                   np.asarray([r["rte_m"] for r in rows]))
    return out


def _group(rows: list[JsonObject], expected: int, thresholds: JsonObject) -> JsonObject:
    rre = np.asarray([r["rre_deg"] for r in rows])
    geo = np.asarray([r["rre_geodesic_deg"] for r in rows])
    rte = np.asarray([r["rte_m"] for r in rows])
    used = rre if thresholds["rre_definition"] == "euler" else geo
    return {"n": len(rows), "images": expected, "coverage": coverage(len(rows), expected),
            "rre_deg": _stats(rre.tolist()), "rre_geodesic_deg": _stats(geo.tolist()), "rte_m": _stats(rte.tolist()),
            "recall": registration_recall(used, rte, thresholds["rre_deg"], thresholds["rte_m"])}


# ----------------------------------------------------------------------------------------------
# Outputs: JSON, Markdown, per-image CSV, sweep CSV and curve


def per_image_csv(result: JsonObject) -> str:
    """The per-image rows as CSV: key, rre_euler_deg, rre_geodesic_deg, rte_m, success (0/1)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["key", "rre_euler_deg", "rre_geodesic_deg", "rte_m", "success"])
    for r in result["per_image"]:
        w.writerow([r["key"], f"{r['rre_deg']:.6f}", f"{r['rre_geodesic_deg']:.6f}", f"{r['rte_m']:.6f}",
                    int(r["success"])])
    return buf.getvalue()


def sweep_csv(result: JsonObject) -> str:
    """The threshold sweep as CSV, one row a threshold pair (columns of ``threshold_sweep``)."""
    cols = ["rte_threshold_m", "rre_threshold_deg", "recall", "recall_geodesic", "rte_only", "rre_only",
            "rre_geodesic_only"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for row in result["sweep"]:
        w.writerow([f"{row[c]:.6g}" for c in cols])
    return buf.getvalue()


def markdown_table(result: JsonObject, title: str = "Fine localization") -> str:
    """The paper's table shape (RRE / RTE mean ± std per region) with the recall and coverage."""
    th = result["thresholds"]
    rre_name = "RRE" if th["rre_definition"] == "euler" else "geodesic RRE"
    lines = [f"## {title}", "",
             f"Split `{result['split']}`, {result['frame']} poses, query set `{result['queries']}`"
             + (f" ({result['protocol']['description']})" if result.get("protocol") else "")
             + f"; {result['coverage']['scored']}/{result['coverage']['expected']} scored"
             + (" (PARTIAL)" if result["partial"] else "")
             + f". Recall: RTE < {th['rte_m']:g} m and {rre_name} < {th['rre_deg']:g}°.", ""]
    for w in result.get("warnings", []):
        lines += [f"**Warning:** {w}", ""]
    lines += ["| region / sequence | n / images | RRE (°) | geodesic RRE (°) | RTE (m) | recall (%) |",
              "|---|---|---|---|---|---|"]
    for name, g in [*result["per_region"].items(), *result["per_sequence"].items(), ("overall", result["overall"])]:
        lines.append(f"| {name} | {g['n']}/{g['images']} | {g['rre_deg']['mean']:.2f} ± {g['rre_deg']['std']:.2f} | "
                     f"{g['rre_geodesic_deg']['mean']:.2f} ± {g['rre_geodesic_deg']['std']:.2f} | "
                     f"{g['rte_m']['mean']:.2f} ± {g['rte_m']['std']:.2f} | {100 * g['recall']:.1f} |")
    return "\n".join(lines) + "\n"


def plot_sweep(result: JsonObject, path: Path) -> Path:
    """The sweep as a PNG: recall against the RTE threshold (RRE threshold in proportion), both RREs,
    and the RTE-only and RRE-only shares. Needs matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["sweep"]
    t = [r["rte_threshold_m"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.0, 4.0), dpi=120)
    ax.plot(t, [100 * r["recall"] for r in rows], label="RTE and RRE (Σ|Euler|)", lw=2)
    ax.plot(t, [100 * r["recall_geodesic"] for r in rows], label="RTE and geodesic RRE", lw=1.5)
    ax.plot(t, [100 * r["rte_only"] for r in rows], "--", label="RTE only", lw=1)
    ax.plot(t, [100 * r["rre_only"] for r in rows], ":", label="RRE (Σ|Euler|) only", lw=1)
    th = result["thresholds"]
    ax.axvline(th["rte_m"], color="grey", lw=0.8)
    ratio = rows[1]["rre_threshold_deg"] / rows[1]["rte_threshold_m"] if len(rows) > 1 and rows[1]["rte_threshold_m"] else 0
    ax.set_xlabel(f"RTE threshold (m); RRE threshold = {ratio:g}°/m × RTE threshold")
    ax.set_ylabel("registration recall (%)")
    ax.set_ylim(0, 100)
    ax.set_title(f"split {result['split']}, {result['coverage']['scored']} images ({result['queries']})")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def write_outputs(result: JsonObject, out_dir: Path, stem: str = "fine") -> dict[str, Path]:
    """Write ``stem.json``, ``stem.md``, ``stem_images.csv``, ``stem_sweep.csv`` and
    ``stem_sweep.png`` (when matplotlib imports) into ``out_dir``; returns what was written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / f"{stem}.json", "markdown": out / f"{stem}.md", "images_csv": out / f"{stem}_images.csv",
             "sweep_csv": out / f"{stem}_sweep.csv"}
    rf.write_text_atomic(paths["json"], json.dumps(result, indent=2, sort_keys=True) + "\n")
    rf.write_text_atomic(paths["markdown"], markdown_table(result))
    rf.write_text_atomic(paths["images_csv"], per_image_csv(result))
    rf.write_text_atomic(paths["sweep_csv"], sweep_csv(result))
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return paths  # a reader-only install: the sweep stays a CSV
    paths["sweep_png"] = plot_sweep(result, out / f"{stem}_sweep.png")
    return paths
