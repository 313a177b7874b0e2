"""Benchmark scoring on a release: global localization recall@k and fine localization RRE/RTE.

Global localization (the paper's recall tables): for each query image of a split, a method
submits database items ranked best first; a query is correct at k when one of its first k items
lies within ``positive_radius_m`` of the query's ground-truth position (same city). Queries with
no database item inside the radius cannot be answered and are left out of the recall (counted).

Fine localization (the paper's RRE/RTE table): for each image, a method submits an estimated
``T_map_lidar``; with ``r`` the Euler angles (scipy ``xyz``, degrees) of ``R_gt⁻¹ · R_e``,
``RRE = Σ|r_i|`` and ``RTE = ‖t_gt − t_e‖``; mean ± std per region (city) and per sequence.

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


def recall_at_k(
    query_positions: np.ndarray,
    database_positions: np.ndarray,
    ranking: np.ndarray,
    ks: Sequence[int] = DEFAULT_KS,
    radius_m: float = 20.0,
) -> dict[str, Any]:
    """Recall@k of a ranking.

    query_positions: (Q, 3) metres; database_positions: (D, 3) metres, same frame.
    ranking: (Q, R) int indices into the database, best first; -1 pads a shorter list.
    Returns ``{"recall@k": fraction, ..., "queries": scored, "without_positive": left out}``;
    a query with no database item within ``radius_m`` is left out.
    """
    Q = np.asarray(query_positions, dtype=np.float64).reshape(-1, 3)
    D = np.asarray(database_positions, dtype=np.float64).reshape(-1, 3)
    rank = np.asarray(ranking, dtype=np.int64).reshape(len(Q), -1)
    if rank.size and (rank.max() >= len(D) or rank.min() < -1):
        raise ReleaseError(f"ranking indices must lie in [-1, {len(D) - 1}]")
    if len(D):
        nearest = np.min(np.linalg.norm(Q[:, None, :] - D[None, :, :], axis=2), axis=1) if len(Q) else np.zeros(0)
    else:
        nearest = np.full(len(Q), np.inf)
    answerable = nearest <= radius_m
    first_hit = np.full(len(Q), np.iinfo(np.int64).max)
    for q in range(len(Q)):
        r = rank[q]
        valid = r >= 0
        if not valid.any():
            continue
        d = np.full(len(r), np.inf)
        d[valid] = np.linalg.norm(D[r[valid]] - Q[q], axis=1)
        hits = np.nonzero(d <= radius_m)[0]
        if hits.size:
            first_hit[q] = hits[0]
    n = int(answerable.sum())
    out: dict[str, Any] = {"queries": n, "without_positive": int(len(Q) - n)}
    for k in ks:
        out[f"recall@{k}"] = float(np.mean(first_hit[answerable] < k)) if n else float("nan")
    return out


# ----------------------------------------------------------------------------------------------
# Release access


def _split(release_dir: Path, split: str) -> tuple[list[str], np.ndarray, list[str], np.ndarray, float]:
    root = Path(release_dir)
    sdir = root / "splits" / split
    if not sdir.is_dir():
        raise ReleaseError(f"{root}: no splits/{split}/ (the release has no {split!r} split)")
    qk, qp = rf.read_keyed_positions(sdir / "queries.txt")
    dk, dp = rf.read_keyed_positions(sdir / "database.txt")
    try:
        params = json.loads((root / "splits" / "splits.json").read_text(encoding="utf-8"))
        radius = float(params["positive_radius_m"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ReleaseError(f"{root}/splits/splits.json: missing or invalid ({exc})") from None
    return qk, qp, dk, dp, radius


def _city(key: str) -> str:
    return key.split("/", 1)[0]


def _seq(key: str) -> str:
    return key.rsplit("/", 1)[0]


def _sequence_images(root: Path, seq: str) -> tuple[list[str], np.ndarray]:
    """(image stems, (K, 4, 4) poses) of ``city/sequence``."""
    base = root / seq
    rows = rf.read_patch_index(base / "patch_index.txt")
    poses = rf.read_poses(base / "poses.txt")
    if len(rows) != len(poses):
        raise ReleaseError(f"{base}: patch_index.txt and poses.txt disagree on the image count")
    return [r.image[:-4] if r.image.endswith(".jpg") else r.image for r in rows], poses


# ----------------------------------------------------------------------------------------------
# Global localization


def score_global(release_dir: Path, ranking_file: Path, *, split: str = "eval",
                 ks: Sequence[int] = DEFAULT_KS) -> dict[str, Any]:
    """Recall@k per sequence and overall for a ranking file (``query db1 db2 ...`` per line).

    Every query key must be a query of the split and every retrieved key a database item of the
    split; a query the file omits counts as a miss.
    """
    qk, qp, dk, dp, radius = _split(release_dir, split)
    qidx = {k: i for i, k in enumerate(qk)}
    didx = {k: i for i, k in enumerate(dk)}
    width = max(ks)
    rank = np.full((len(qk), width), -1, dtype=np.int64)
    submitted = 0
    for n, (q, items) in enumerate(rf.read_key_lists(ranking_file), start=1):
        if q not in qidx:
            raise ReleaseError(f"{ranking_file}: line {n}: {q!r} is not a query of the {split!r} split")
        row = []
        for it in items[:width]:
            if it not in didx:
                raise ReleaseError(f"{ranking_file}: line {n}: {it!r} is not a database item of the {split!r} split")
            # an item of another city is in another ENU frame: never within the radius
            row.append(didx[it] if _city(it) == _city(q) else -2)
        rank[qidx[q], :len(row)] = row
        submitted += 1
    out: dict[str, Any] = {"split": split, "positive_radius_m": radius, "ks": list(ks),
                           "queries_submitted": submitted, "queries_total": len(qk), "per_sequence": {}}
    far = np.full((1, 3), np.inf)  # index len(dk) stands for "an item of another city"
    for seq in sorted({_seq(k) for k in qk}):
        sel = np.array([i for i, k in enumerate(qk) if _seq(k) == seq], dtype=np.int64)
        # positives only among database items of the query's city (one ENU frame per city)
        cmask = np.array([_city(k) == _city(seq) for k in dk], dtype=bool).reshape(-1, 1)
        r = rank[sel].copy()
        r[r == -2] = len(dk)
        out["per_sequence"][seq] = recall_at_k(qp[sel], np.vstack([np.where(cmask, dp, np.inf), far]), r, ks,
                                               radius)
    scored = sum(s["queries"] for s in out["per_sequence"].values())
    overall: dict[str, Any] = {"queries": scored,
                               "without_positive": sum(s["without_positive"] for s in out["per_sequence"].values())}
    for k in ks:
        overall[f"recall@{k}"] = (sum(s[f"recall@{k}"] * s["queries"] for s in out["per_sequence"].values()
                                      if s["queries"]) / scored) if scored else float("nan")
    out["overall"] = overall
    return out


def _write_ranking(out_file: Path, rows: list[tuple[str, list[str]]]) -> Path:
    rf.write_key_lists(out_file, rows)
    return Path(out_file)


def baseline_random(release_dir: Path, out_file: Path, *, split: str = "eval", k: int = 20, seed: int = 0) -> Path:
    """A ranking of ``k`` database items of the query's city drawn at random (seeded)."""
    qk, _, dk, _, _ = _split(release_dir, split)
    rng = np.random.default_rng(seed)
    by_city: dict[str, list[str]] = {}
    for d in dk:
        by_city.setdefault(_city(d), []).append(d)
    rows = []
    for q in qk:
        pool = by_city.get(_city(q), [])
        pick = rng.permutation(len(pool))[:k]
        rows.append((q, [pool[i] for i in pick]))
    return _write_ranking(out_file, rows)


def baseline_gnss(release_dir: Path, out_file: Path, *, split: str = "eval", k: int = 20) -> Path:
    """A ranking of the ``k`` database items nearest (horizontally) to each query's noisy GNSS fix."""
    from scipy.spatial import cKDTree

    root = Path(release_dir)
    qk, _, dk, dp, _ = _split(root, split)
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
    for q in qk:
        fix = priors[_seq(q)][q.rsplit("/", 1)[1]]
        if _city(q) not in trees:
            rows.append((q, []))
            continue
        tree, idx = trees[_city(q)]
        kk = min(k, len(idx))
        _, nn = tree.query(fix[:2], k=kk)
        nn = np.atleast_1d(nn)
        rows.append((q, [dk[idx[int(j)]] for j in nn]))
    return _write_ranking(out_file, rows)


# ----------------------------------------------------------------------------------------------
# Fine localization


def pose_errors(T_gt: np.ndarray, T_e: np.ndarray) -> tuple[float, float]:
    """(RRE degrees, RTE metres) of one estimate: RRE = Σ|euler_xyz(R_gt⁻¹ R_e)|, RTE = ‖t_gt − t_e‖."""
    from scipy.spatial.transform import Rotation

    R_rel = T_gt[:3, :3].T @ T_e[:3, :3]
    r = Rotation.from_matrix(R_rel).as_euler("xyz", degrees=True)
    return float(np.abs(r).sum()), float(np.linalg.norm(T_gt[:3, 3] - T_e[:3, 3]))


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "median": float(np.median(a))}


def score_fine(release_dir: Path, poses_file: Path) -> dict[str, Any]:
    """RRE/RTE mean ± std per region (city) and per sequence for a pose file (``key`` + 16 values a line)."""
    root = Path(release_dir)
    est = rf.read_keyed_poses(poses_file)
    gt_cache: dict[str, dict[str, np.ndarray]] = {}
    per_seq: dict[str, dict[str, list[float]]] = {}
    for key, T_e in est.items():
        seq, stem = key.rsplit("/", 1)
        if seq not in gt_cache:
            if not (root / seq / "poses.txt").is_file():
                raise ReleaseError(f"{poses_file}: {key!r} names sequence {seq!r}, which the release does not hold")
            stems, poses = _sequence_images(root, seq)
            gt_cache[seq] = dict(zip(stems, poses, strict=True))
        if stem not in gt_cache[seq]:
            raise ReleaseError(f"{poses_file}: {key!r}: sequence {seq!r} has no image {stem!r}")
        rre, rte = pose_errors(gt_cache[seq][stem], T_e)
        d = per_seq.setdefault(seq, {"rre": [], "rte": []})
        d["rre"].append(rre)
        d["rte"].append(rte)
    out: dict[str, Any] = {"per_region": {}, "per_sequence": {}}
    regions: dict[str, dict[str, list[float]]] = {}
    for seq, d in sorted(per_seq.items()):
        out["per_sequence"][seq] = {"n": len(d["rre"]), "rre_deg": _stats(d["rre"]), "rte_m": _stats(d["rte"]),
                                    "images": len(gt_cache[seq])}
        r = regions.setdefault(_city(seq), {"rre": [], "rte": []})
        r["rre"] += d["rre"]
        r["rte"] += d["rte"]
    for city, d in sorted(regions.items()):
        out["per_region"][city] = {"n": len(d["rre"]), "rre_deg": _stats(d["rre"]), "rte_m": _stats(d["rte"])}
    return out
