"""Benchmark scoring on a release: global localization recall@k and fine localization RRE/RTE.

Global localization (the paper's recall tables): for each query image of a split, a method
submits database items ranked best first, at least as many as the largest k (or the whole
database of the query's city when it is smaller). A query is correct at k when one of its first
k items is a positive: a database item within ``positive_radius_m`` of the query's ground-truth
position (same city) that is not in the query's exclusion window. The window
(``exclusion_window_s`` of ``splits.json``) holds the database items of the query's own sequence
taken within that many seconds of it: the neighbouring frames of the same pass, which any method
matches trivially. As in the usual place-recognition benchmarks they are neither positives nor
scored: a ranking's excluded items are skipped (they take no rank). Queries with no positive
cannot be answered and are left out of the recall (counted in ``without_positive``).

Fine localization (the paper's RRE/RTE table): for each image of a split, a method submits an
estimated ``T_map_lidar`` (or ``T_map_cam`` with ``frame="camera"``); with ``r`` the Euler angles
(scipy ``xyz``, degrees) of ``R_gt⁻¹ · R_e``, ``RRE = Σ|r_i|`` and ``RTE = ‖t_gt − t_e‖``; mean ± std
(and median) per region (city) and per sequence.

Both scores report their coverage (items scored of those the split expects) and refuse a partial
submission unless ``allow_partial`` is given (then the result is marked ``partial``; a missing
query counts as a miss, a missing image is left out of the means).

Two reference baselines need no learning and run on a CPU: a random ranking, and a GNSS-prior
ranking (the database items nearest to the image's noisy GNSS fix, ``gnss_prior.txt``).
Submission formats are in docs/release-format.md.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agloc.errors import ReleaseError
from agloc.io import release_files as rf

DEFAULT_KS = (1, 5, 20)
SPLITS = ("train", "eval")


def _city(key: str) -> str:
    return key.split("/", 1)[0]


def _seq(key: str) -> str:
    return key.rsplit("/", 1)[0]


# ----------------------------------------------------------------------------------------------
# Positives and the exclusion window


def excluded_mask(query_seq: str, query_stamp: float, database_seqs: Sequence[str], database_stamps: np.ndarray,
                  window_s: float) -> np.ndarray:
    """(D,) bool: the database items of the query's sequence within ``window_s`` seconds of it."""
    if window_s <= 0 or len(database_seqs) == 0:
        return np.zeros(len(database_seqs), bool)
    same = np.asarray([d == query_seq for d in database_seqs], dtype=bool)
    return same & (np.abs(np.asarray(database_stamps, dtype=np.float64) - query_stamp) <= window_s)


def positives_within(query_keys: Sequence[str], query_positions: np.ndarray, query_stamps: np.ndarray,
                     database_keys: Sequence[str], database_positions: np.ndarray, database_stamps: np.ndarray,
                     radius_m: float, window_s: float) -> list[list[int]]:
    """Per query, the database indices (sorted) that are positives.

    A positive lies within ``radius_m`` (3D, map frame, metres) of the query, belongs to the query's
    city (one ENU frame per city) and is outside its exclusion window (``excluded_mask``).
    query_positions (Q, 3), database_positions (D, 3) metres; stamps (Q,), (D,) seconds.
    """
    from scipy.spatial import cKDTree

    Q = np.asarray(query_positions, dtype=np.float64).reshape(-1, 3)
    D = np.asarray(database_positions, dtype=np.float64).reshape(-1, 3)
    d_city = [_city(k) for k in database_keys]
    d_seq = [_seq(k) for k in database_keys]
    out: list[list[int]] = [[] for _ in range(len(Q))]
    for city in sorted({_city(k) for k in query_keys}):
        di = np.asarray([i for i, c in enumerate(d_city) if c == city], dtype=np.int64)
        if di.size == 0:
            continue
        tree = cKDTree(D[di])
        for q, key in enumerate(query_keys):
            if _city(key) != city:
                continue
            hits = di[np.asarray(tree.query_ball_point(Q[q], radius_m), dtype=np.int64)]
            if hits.size and window_s > 0:
                ex = excluded_mask(_seq(key), float(query_stamps[q]), [d_seq[h] for h in hits],
                                   np.asarray(database_stamps)[hits], window_s)
                hits = hits[~ex]
            out[q] = sorted(int(h) for h in hits)
    return out


def recall_at_k(
    query_positions: np.ndarray,
    database_positions: np.ndarray,
    ranking: np.ndarray,
    ks: Sequence[int] = DEFAULT_KS,
    radius_m: float = 20.0,
    excluded: Sequence[set[int]] | None = None,
) -> dict[str, Any]:
    """Recall@k of a ranking.

    query_positions: (Q, 3) metres; database_positions: (D, 3) metres, same frame.
    ranking: (Q, R) int indices into the database, best first; -1 pads a shorter list.
    excluded: per query, database indices neither positive nor scored (skipped in the ranking).
    Returns ``{"recall@k": fraction, ..., "queries": scored, "without_positive": left out}``;
    a query with no (non-excluded) database item within ``radius_m`` is left out.
    """
    from scipy.spatial import cKDTree

    Q = np.asarray(query_positions, dtype=np.float64).reshape(-1, 3)
    D = np.asarray(database_positions, dtype=np.float64).reshape(-1, 3)
    rank = np.asarray(ranking, dtype=np.int64).reshape(len(Q), -1)
    if rank.size and (rank.max() >= len(D) or rank.min() < -1):
        raise ReleaseError(f"ranking indices must lie in [-1, {len(D) - 1}]")
    finite = np.all(np.isfinite(D), axis=1)
    fi = np.nonzero(finite)[0]
    tree = cKDTree(D[fi]) if fi.size else None
    answerable = np.zeros(len(Q), bool)
    first_hit = np.full(len(Q), np.iinfo(np.int64).max)
    for q in range(len(Q)):
        ex = excluded[q] if excluded is not None else set()
        near = set(fi[np.asarray(tree.query_ball_point(Q[q], radius_m), dtype=np.int64)].tolist()) \
            if tree is not None else set()
        pos = near - ex
        answerable[q] = bool(pos)
        r = [int(x) for x in rank[q] if x >= 0 and int(x) not in ex]
        for j, item in enumerate(r):
            if item in pos:
                first_hit[q] = j
                break
    n = int(answerable.sum())
    out: dict[str, Any] = {"queries": n, "without_positive": int(len(Q) - n)}
    for k in ks:
        out[f"recall@{k}"] = float(np.mean(first_hit[answerable] < k)) if n else float("nan")
    return out


# ----------------------------------------------------------------------------------------------
# Release access


def _split_params(root: Path) -> dict[str, Any]:
    try:
        params = json.loads((root / "splits" / "splits.json").read_text(encoding="utf-8"))
        float(params["positive_radius_m"])
        return dict(params)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ReleaseError(f"{root}/splits/splits.json: missing or invalid ({exc})") from None


def _split(release_dir: Path, split: str) -> tuple[list[str], np.ndarray, list[str], np.ndarray, float]:
    root = Path(release_dir)
    sdir = root / "splits" / split
    if not sdir.is_dir():
        raise ReleaseError(f"{root}: no splits/{split}/ (the release has no {split!r} split)")
    qk, qp = rf.read_keyed_positions(sdir / "queries.txt")
    dk, dp = rf.read_keyed_positions(sdir / "database.txt")
    return qk, qp, dk, dp, float(_split_params(root)["positive_radius_m"])


def _stamps(root: Path, keys: Sequence[str]) -> np.ndarray:
    """(len(keys),) image stamps of ``city/sequence/NNNNNN`` keys, from each sequence's times.txt."""
    cache: dict[str, dict[str, float]] = {}
    out = np.empty(len(keys))
    for i, k in enumerate(keys):
        seq, stem = k.rsplit("/", 1)
        if seq not in cache:
            stems, _ = _sequence_images(root, seq)
            t = rf.read_times(root / seq / "times.txt")
            if len(t) != len(stems):
                raise ReleaseError(f"{root / seq}: times.txt and patch_index.txt disagree on the image count")
            cache[seq] = dict(zip(stems, t.tolist(), strict=True))
        try:
            out[i] = cache[seq][stem]
        except KeyError:
            raise ReleaseError(f"{root / seq}: split key {k!r} names no image of the sequence") from None
    return out


def _sequence_images(root: Path, seq: str) -> tuple[list[str], np.ndarray]:
    """(image stems, (K, 4, 4) poses) of ``city/sequence``."""
    base = root / seq
    rows = rf.read_patch_index(base / "patch_index.txt")
    poses = rf.read_poses(base / "poses.txt")
    if len(rows) != len(poses):
        raise ReleaseError(f"{base}: patch_index.txt and poses.txt disagree on the image count")
    return [r.image[:-4] if r.image.endswith(".jpg") else r.image for r in rows], poses


def _coverage(scored: int, expected: int) -> dict[str, Any]:
    return {"scored": scored, "expected": expected, "missing": expected - scored,
            "fraction": (scored / expected) if expected else float("nan")}


def _refuse_partial(what: str, submission: Path, scored: int, expected: int, missing: Sequence[str]) -> None:
    shown = ", ".join(missing[:3]) + (", ..." if len(missing) > 3 else "")
    raise ReleaseError(f"{submission}: {scored} of {expected} {what} submitted, {expected - scored} missing "
                       f"({shown}); a partial submission is not scored unless --allow-partial is given "
                       "(then missing queries count as misses, missing images are left out and the result is "
                       "marked partial)")


# ----------------------------------------------------------------------------------------------
# Global localization


def score_global(release_dir: Path, ranking_file: Path, *, split: str = "eval",
                 ks: Sequence[int] = DEFAULT_KS, allow_partial: bool = False) -> dict[str, Any]:
    """Recall@k per sequence and overall for a ranking file (``query db1 db2 ...`` per line).

    Every query key must be a query of the split and every retrieved key a database item of the
    split, listed once; each line needs at least ``max(ks)`` items (or every database item of the
    query's city outside its exclusion window when there are fewer). A submission that omits queries is refused unless
    ``allow_partial``; then an omitted query counts as a miss and the result says ``partial``.
    """
    root = Path(release_dir)
    if not ks or min(ks) < 1:
        raise ReleaseError(f"ks must be positive integers, got {list(ks)}")
    qk, qp, dk, dp, radius = _split(root, split)
    params = _split_params(root)
    window = float(params.get("exclusion_window_s", 0.0))
    qidx = {k: i for i, k in enumerate(qk)}
    didx = {k: i for i, k in enumerate(dk)}
    per_city = {c: sum(1 for d in dk if _city(d) == c) for c in {_city(d) for d in dk}}
    q_t = _stamps(root, qk) if window > 0 else np.zeros(len(qk))
    d_t = _stamps(root, dk) if window > 0 else np.zeros(len(dk))
    d_seq = [_seq(k) for k in dk]
    excluded = [set(np.nonzero(excluded_mask(_seq(q), float(t), d_seq, d_t, window))[0].tolist())
                for q, t in zip(qk, q_t, strict=True)]
    width = max(ks)
    rows = rf.read_key_lists(ranking_file)
    rank = np.full((len(qk), max([width, *(len(items) for _, items in rows)])), -1, dtype=np.int64)
    submitted: set[str] = set()
    for n, (q, items) in enumerate(rows, start=1):
        if q not in qidx:
            raise ReleaseError(f"{ranking_file}: line {n}: {q!r} is not a query of the {split!r} split")
        need = min(width, per_city.get(_city(q), 0) - len(excluded[qidx[q]]))
        if len(items) < need:
            raise ReleaseError(f"{ranking_file}: line {n}: {len(items)} database items for query {q!r}; recall@"
                               f"{width} needs at least {need} (rank as many as the largest k)")
        if len(set(items)) != len(items):
            dup = next(it for i, it in enumerate(items) if it in items[:i])
            raise ReleaseError(f"{ranking_file}: line {n}: {dup!r} is ranked twice for query {q!r}")
        row = []
        for it in items:
            if it not in didx:
                raise ReleaseError(f"{ranking_file}: line {n}: {it!r} is not a database item of the {split!r} split")
            # an item of another city is in another ENU frame: never within the radius
            row.append(didx[it] if _city(it) == _city(q) else -2)
        rank[qidx[q], :len(row)] = row
        submitted.add(q)
    missing = [k for k in qk if k not in submitted]
    if missing and not allow_partial:
        _refuse_partial("queries", Path(ranking_file), len(submitted), len(qk), missing)
    out: dict[str, Any] = {"split": split, "positive_radius_m": radius, "exclusion_window_s": window,
                           "ks": list(ks), "queries_submitted": len(submitted), "queries_total": len(qk),
                           "coverage": _coverage(len(submitted), len(qk)), "partial": bool(missing),
                           "per_sequence": {}}
    far = np.full((1, 3), np.inf)  # index len(dk) stands for "an item of another city"
    for seq in sorted({_seq(k) for k in qk}):
        sel = np.array([i for i, k in enumerate(qk) if _seq(k) == seq], dtype=np.int64)
        # positives only among database items of the query's city (one ENU frame per city)
        cmask = np.array([_city(k) == _city(seq) for k in dk], dtype=bool).reshape(-1, 1)
        r = rank[sel].copy()
        r[r == -2] = len(dk)
        res = recall_at_k(qp[sel], np.vstack([np.where(cmask, dp, np.inf), far]), r, ks, radius,
                          [excluded[i] for i in sel])
        n_sub = sum(1 for i in sel if qk[i] in submitted)
        res["coverage"] = _coverage(n_sub, len(sel))
        out["per_sequence"][seq] = res
    scored = sum(s["queries"] for s in out["per_sequence"].values())
    overall: dict[str, Any] = {"queries": scored,
                               "without_positive": sum(s["without_positive"] for s in out["per_sequence"].values()),
                               "coverage": out["coverage"]}
    for k in ks:
        overall[f"recall@{k}"] = (sum(s[f"recall@{k}"] * s["queries"] for s in out["per_sequence"].values()
                                      if s["queries"]) / scored) if scored else float("nan")
    out["overall"] = overall
    return out


def _write_ranking(out_file: Path, rows: list[tuple[str, list[str]]]) -> Path:
    rf.write_key_lists(out_file, rows)
    return Path(out_file)


def _exclusions(root: Path, qk: list[str], dk: list[str]) -> list[set[int]]:
    """Per query, the database indices in its exclusion window (a method is expected not to rank them)."""
    window = float(_split_params(root).get("exclusion_window_s", 0.0))
    if window <= 0:
        return [set() for _ in qk]
    q_t, d_t = _stamps(root, qk), _stamps(root, dk)
    d_seq = [_seq(k) for k in dk]
    return [set(np.nonzero(excluded_mask(_seq(q), float(t), d_seq, d_t, window))[0].tolist())
            for q, t in zip(qk, q_t, strict=True)]


def baseline_random(release_dir: Path, out_file: Path, *, split: str = "eval", k: int = 20, seed: int = 0) -> Path:
    """A ranking of ``k`` database items of the query's city drawn at random (seeded), outside the
    query's exclusion window."""
    root = Path(release_dir)
    qk, _, dk, _, _ = _split(root, split)
    excl = _exclusions(root, qk, dk)
    rng = np.random.default_rng(seed)
    by_city: dict[str, list[int]] = {}
    for i, d in enumerate(dk):
        by_city.setdefault(_city(d), []).append(i)
    rows = []
    for q, ex in zip(qk, excl, strict=True):
        pool = [i for i in by_city.get(_city(q), []) if i not in ex]
        pick = rng.permutation(len(pool))[:k]
        rows.append((q, [dk[pool[i]] for i in pick]))
    return _write_ranking(out_file, rows)


def baseline_gnss(release_dir: Path, out_file: Path, *, split: str = "eval", k: int = 20) -> Path:
    """A ranking of the ``k`` database items nearest (horizontally) to each query's noisy GNSS fix,
    outside the query's exclusion window."""
    from scipy.spatial import cKDTree

    root = Path(release_dir)
    qk, _, dk, dp, _ = _split(root, split)
    excl = _exclusions(root, qk, dk)
    priors: dict[str, dict[str, np.ndarray]] = {}
    for seq in sorted({_seq(q) for q in qk}):
        path = root / seq / "gnss_prior.txt"
        if not path.is_file():
            raise ReleaseError(f"{path}: missing; the GNSS-prior baseline needs gnss_prior.txt in every "
                               "sequence of the split")
        stems, _ = _sequence_images(root, seq)
        fixes = rf.read_positions(path)
        if len(fixes) != len(stems):
            raise ReleaseError(f"{path}: {len(fixes)} fixes for {len(stems)} images")
        priors[seq] = {s: f for s, f in zip(stems, fixes, strict=True)}
    rows: list[tuple[str, list[str]]] = []
    trees: dict[str, tuple[Any, list[int]]] = {}
    for city in sorted({_city(d) for d in dk}):
        idx = [i for i, d in enumerate(dk) if _city(d) == city]
        trees[city] = (cKDTree(dp[idx, :2]), idx)
    for q, ex in zip(qk, excl, strict=True):
        fix = priors[_seq(q)][q.rsplit("/", 1)[1]]
        if _city(q) not in trees:
            rows.append((q, []))
            continue
        tree, idx = trees[_city(q)]
        kk = min(k + len(ex), len(idx))
        if kk == 0:
            rows.append((q, []))
            continue
        _, nn = tree.query(fix[:2], k=kk)
        picked = [idx[int(j)] for j in np.atleast_1d(nn) if idx[int(j)] not in ex][:k]
        rows.append((q, [dk[i] for i in picked]))
    return _write_ranking(out_file, rows)


# ----------------------------------------------------------------------------------------------
# Fine localization


def pose_errors(T_gt: np.ndarray, T_e: np.ndarray) -> tuple[float, float]:
    """(RRE degrees, RTE metres) of one estimate, as the paper defines them.

    ``r`` = the Euler angles of ``R_gt⁻¹ · R_e`` (scipy ``xyz``: extrinsic rotations about x, y, z,
    degrees), ``RRE = Σ|r_i|``; ``RTE = ‖t_gt − t_e‖₂`` (metres, map frame).
    """
    from scipy.spatial.transform import Rotation

    R_rel = T_gt[:3, :3].T @ T_e[:3, :3]
    r = Rotation.from_matrix(R_rel).as_euler("xyz", degrees=True)
    return float(np.abs(r).sum()), float(np.linalg.norm(T_gt[:3, 3] - T_e[:3, 3]))


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "median": float("nan")}
    return {"mean": float(a.mean()), "std": float(a.std()), "median": float(np.median(a))}


def _split_sequences(root: Path, split: str) -> list[str]:
    """``city/sequence`` paths of a split (``train``, ``eval``, or ``all``) from release.json."""
    if split not in (*SPLITS, "all"):
        raise ReleaseError(f"unknown split {split!r}; use train, eval or all")
    if split == "all" and not (root / "release.json").is_file():
        # a packaged tree before its release metadata: every sequence folder
        return sorted(f"{p.parent.parent.name}/{p.parent.name}" for p in root.glob("*/*/poses.txt"))
    try:
        doc = json.loads((root / "release.json").read_text(encoding="utf-8"))
        seqs = [(str(s["path"]), str(s["split"])) for s in doc["sequences"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ReleaseError(f"{root}/release.json: missing or without sequences ({exc})") from None
    return sorted(p for p, sp in seqs if split == "all" or sp == split)


def score_fine(release_dir: Path, poses_file: Path, *, split: str = "eval", allow_partial: bool = False,
               frame: str = "lidar") -> dict[str, Any]:
    """RRE/RTE per region (city) and per sequence for a pose file (``key`` + 16 values a line).

    split: the sequences scored (``train``, ``eval`` or ``all``); every image of them is expected,
    and a key of another sequence is an error. frame: ``lidar`` (the submission holds
    ``T_map_lidar``, the convention of poses.txt) or ``camera`` (``T_map_cam``, poses_cam.tum).
    A submission missing images is refused unless ``allow_partial`` (then marked ``partial``).
    """
    if frame not in ("lidar", "camera"):
        raise ReleaseError(f"unknown pose frame {frame!r}; use lidar (T_map_lidar) or camera (T_map_cam)")
    root = Path(release_dir)
    seqs = _split_sequences(root, split)
    if not seqs:
        raise ReleaseError(f"{root}: the release holds no sequence of split {split!r}")
    est = rf.read_keyed_poses(poses_file)
    gt: dict[str, dict[str, np.ndarray]] = {}
    for seq in seqs:
        stems, poses = _sequence_images(root, seq)
        if frame == "camera":
            T_cam_lidar = rf.read_calibration(root / seq / "calib").T_cam_lidar
            poses = poses @ np.linalg.inv(T_cam_lidar)
        gt[seq] = dict(zip(stems, poses, strict=True))
    per_seq: dict[str, dict[str, list[float]]] = {seq: {"rre": [], "rte": []} for seq in seqs}
    for key, T_e in est.items():
        seq, stem = key.rsplit("/", 1)
        if seq not in gt:
            other = "" if not (root / seq / "poses.txt").is_file() else f" (it is not in the {split!r} split)"
            raise ReleaseError(f"{poses_file}: {key!r} names sequence {seq!r}, which is not scored{other}; "
                               f"the {split!r} split holds {', '.join(seqs)}")
        if stem not in gt[seq]:
            raise ReleaseError(f"{poses_file}: {key!r}: sequence {seq!r} has no image {stem!r}")
        rre, rte = pose_errors(gt[seq][stem], T_e)
        per_seq[seq]["rre"].append(rre)
        per_seq[seq]["rte"].append(rte)
    expected = sum(len(v) for v in gt.values())
    if len(est) < expected and not allow_partial:
        missing = [f"{seq}/{st}" for seq in seqs for st in gt[seq] if f"{seq}/{st}" not in est]
        _refuse_partial("images", Path(poses_file), len(est), expected, missing)
    out: dict[str, Any] = {"split": split, "frame": frame, "coverage": _coverage(len(est), expected),
                           "partial": len(est) < expected, "per_region": {}, "per_sequence": {}}
    regions: dict[str, dict[str, list[float]]] = {}
    for seq, d in sorted(per_seq.items()):
        out["per_sequence"][seq] = {"n": len(d["rre"]), "rre_deg": _stats(d["rre"]), "rte_m": _stats(d["rte"]),
                                    "images": len(gt[seq]), "coverage": _coverage(len(d["rre"]), len(gt[seq]))}
        r = regions.setdefault(_city(seq), {"rre": [], "rte": [], "images": []})
        r["rre"] += d["rre"]
        r["rte"] += d["rte"]
        r["images"].append(float(len(gt[seq])))
    for city, d in sorted(regions.items()):
        n_img = int(sum(d["images"]))
        out["per_region"][city] = {"n": len(d["rre"]), "rre_deg": _stats(d["rre"]), "rte_m": _stats(d["rte"]),
                                   "images": n_img, "coverage": _coverage(len(d["rre"]), n_img)}
    return out
