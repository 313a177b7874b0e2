"""Benchmark scoring on a release: global localization recall@k beside its chance level.

Global localization (the paper's recall tables): for each query image of a split, a method
submits database items ranked best first, at least as many as the largest k (or the whole
database of the query's city when it is smaller). The database is the city map's items
(``city/map/NNNNNN``, ``agloc.release.citymap``; each has its own point cloud, ``Release.item_cloud``);
releases of the earlier rule have images as items. A query is correct at k when one of its first
k items is a positive: a database item within ``positive_radius_m`` of the query's ground-truth
camera position (same city). Image items of the query's own sequence taken within
``exclusion_window_s`` of it (the neighbouring frames of the same pass) are neither positives nor
scored (a ranking's excluded items are skipped); map items have no time and are never excluded.
Queries with no positive cannot be answered and are left out (counted in ``without_positive``).

**Chance level**: beside each recall@k the score gives what a uniformly random ranking reaches on
the same queries, exactly: a query with ``p`` positives among the ``D`` items it is ranked over is
right at k with probability ``1 − C(D − p, k) / C(D, k)`` (``chance_recall``); the chance level of a
group is the mean over its answerable queries. A method's recall means something only well above it.
Scores are given per sequence, per region (``splits/<split>/regions.txt``, the held-out places of
the city file), per city and overall.

Two reference baselines need no learning and run on a CPU: a random ranking, and a GNSS-prior
ranking (the database items nearest to the image's noisy GNSS fix, ``gnss_prior.txt``). Fine
localization (RRE/RTE, registration recall) is ``agloc.bench.fine_localization``. Submission formats are
in docs/release-format.md.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agloc.bench.fine_localization import coverage
from agloc.errors import ReleaseError
from agloc.io import release_files as rf
from agloc.types import JsonObject

DEFAULT_KS = (1, 5, 20)
SPLITS = ("train", "val", "test", "eval")
"""Split names a release may hold (``eval``: releases before the train/val/test rule)."""
MAP_DIR = "map"


def _city(key: str) -> str:
    return key.split("/", 1)[0]


def _seq(key: str) -> str:
    return key.rsplit("/", 1)[0]


def _is_map_key(key: str) -> bool:
    return _seq(key).endswith(f"/{MAP_DIR}")


def chance_recall(positives: np.ndarray, candidates: np.ndarray, k: int) -> np.ndarray:
    """(Q,) recall@k of a uniformly random ranking: ``1 − C(D − p, k) / C(D, k)`` per query.

    positives (Q,): positives of each query; candidates (Q,): the items it is ranked over (D).
    """
    p = np.asarray(positives, dtype=np.float64)
    d = np.asarray(candidates, dtype=np.float64)
    miss = np.ones(len(p))
    for i in range(int(k)):
        miss *= np.clip((d - p - i) / np.maximum(d - i, 1.0), 0.0, 1.0)
    return 1.0 - miss


# ----------------------------------------------------------------------------------------------
# Positives and the exclusion window


def excluded_mask(query_seq: str, query_stamp: float, database_seqs: Sequence[str], database_stamps: np.ndarray,
                  window_s: float) -> np.ndarray:
    """(D,) bool: the database items of the query's sequence within ``window_s`` seconds of it
    (an item without a time, NaN, never is)."""
    if window_s <= 0 or len(database_seqs) == 0:
        return np.zeros(len(database_seqs), bool)
    same = np.asarray([d == query_seq for d in database_seqs], dtype=bool)
    with np.errstate(invalid="ignore"):
        return same & (np.abs(np.asarray(database_stamps, dtype=np.float64) - query_stamp) <= window_s)


def positives_within(query_keys: Sequence[str], query_positions: np.ndarray, query_stamps: np.ndarray,
                     database_keys: Sequence[str], database_positions: np.ndarray, database_stamps: np.ndarray,
                     radius_m: float, window_s: float) -> list[list[int]]:
    """Per query, the database indices (sorted) that are positives.

    A positive lies within ``radius_m`` (3D, map frame, metres) of the query, belongs to the query's
    city (one ENU frame per city) and is outside its exclusion window (``excluded_mask``).
    query_positions (Q, 3), database_positions (D, 3) metres; stamps (Q,), (D,) seconds (NaN: none).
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
) -> JsonObject:
    """Recall@k of a ranking, and its chance level.

    query_positions: (Q, 3) metres; database_positions: (D, 3) metres, same frame (a non-finite row
    is an item the query cannot match: another city's).
    ranking: (Q, R) int indices into the database, best first; -1 pads a shorter list.
    excluded: per query, database indices neither positive nor scored (skipped in the ranking).
    Returns ``{"recall@k": fraction, ..., "chance": {"recall@k": ...}, "queries": scored,
    "without_positive": left out}``; a query with no (non-excluded) database item within
    ``radius_m`` is left out.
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
    n_pos = np.zeros(len(Q), np.int64)
    n_cand = np.zeros(len(Q), np.int64)
    for q in range(len(Q)):
        ex = excluded[q] if excluded is not None else set()
        near = set(fi[np.asarray(tree.query_ball_point(Q[q], radius_m), dtype=np.int64)].tolist()) \
            if tree is not None else set()
        pos = near - ex
        answerable[q] = bool(pos)
        n_pos[q] = len(pos)
        n_cand[q] = int(fi.size) - sum(1 for e in ex if finite[e])
        r = [int(x) for x in rank[q] if x >= 0 and int(x) not in ex]
        for j, item in enumerate(r):
            if item in pos:
                first_hit[q] = j
                break
    n = int(answerable.sum())
    out: JsonObject = {"queries": n, "without_positive": int(len(Q) - n), "chance": {}}
    for k in ks:
        out[f"recall@{k}"] = float(np.mean(first_hit[answerable] < k)) if n else float("nan")
        out["chance"][f"recall@{k}"] = (float(chance_recall(n_pos[answerable], n_cand[answerable], k).mean())
                                        if n else float("nan"))
    return out


# ----------------------------------------------------------------------------------------------
# Release access


def _split_params(root: Path) -> JsonObject:
    try:
        params = json.loads((root / "splits" / "splits.json").read_text(encoding="utf-8"))
        float(params["positive_radius_m"])
        return dict(params)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ReleaseError(f"{root}/splits/splits.json: missing or invalid ({exc})") from None


def split_names(release_dir: Path) -> list[str]:
    """The splits a release holds (``train``, ``val``, ``test``; ``eval`` in older releases)."""
    root = Path(release_dir)
    return [s for s in SPLITS if (root / "splits" / s / "queries.txt").is_file()]


def _split(release_dir: Path, split: str) -> tuple[list[str], np.ndarray, list[str], np.ndarray, float]:
    root = Path(release_dir)
    sdir = root / "splits" / split
    if not sdir.is_dir():
        have = ", ".join(split_names(root)) or "none"
        raise ReleaseError(f"{root}: no splits/{split}/ (the release has no {split!r} split; it has: {have})")
    qk, qp = rf.read_keyed_positions(sdir / "queries.txt")
    dk, dp = rf.read_keyed_positions(sdir / "database.txt")
    return qk, qp, dk, dp, float(_split_params(root)["positive_radius_m"])


def _query_regions(root: Path, split: str, queries: Sequence[str]) -> dict[str, str]:
    """query key -> region name (``-`` for none) from ``splits/<split>/regions.txt`` (older releases: none)."""
    path = root / "splits" / split / "regions.txt"
    if not path.is_file():
        return {}
    out = rf.read_keyed_names(path)
    unknown = sorted(set(out) - set(queries))
    if unknown:
        raise ReleaseError(f"{path}: {unknown[0]!r} is not a query of the {split!r} split")
    return out


def _stamps(root: Path, keys: Sequence[str]) -> np.ndarray:
    """(len(keys),) image stamps of ``city/sequence/NNNNNN`` keys, from each sequence's times.txt
    (NaN for a map item, which has no time)."""
    cache: dict[str, dict[str, float]] = {}
    out = np.empty(len(keys))
    for i, k in enumerate(keys):
        seq, stem = k.rsplit("/", 1)
        if _is_map_key(k):
            out[i] = np.nan
            continue
        if seq not in cache:
            stems, _ = rf.read_sequence_images(root / seq)
            t = rf.read_times(root / seq / "times.txt")
            if len(t) != len(stems):
                raise ReleaseError(f"{root / seq}: times.txt and patch_index.txt disagree on the image count")
            cache[seq] = dict(zip(stems, t.tolist(), strict=True))
        try:
            out[i] = cache[seq][stem]
        except KeyError:
            raise ReleaseError(f"{root / seq}: split key {k!r} names no image of the sequence") from None
    return out


def _refuse_partial(what: str, submission: Path, scored: int, expected: int, missing: Sequence[str]) -> None:
    shown = ", ".join(missing[:3]) + (", ..." if len(missing) > 3 else "")
    raise ReleaseError(f"{submission}: {scored} of {expected} {what} submitted, {expected - scored} missing "
                       f"({shown}); a partial submission is not scored unless --allow-partial is given "
                       "(then missing queries count as misses, missing images are left out and the result is "
                       "marked partial)")


# ----------------------------------------------------------------------------------------------
# Global localization


def _pooled(groups: Sequence[JsonObject], ks: Sequence[int]) -> JsonObject:
    """Recall and chance of several disjoint query groups together (weighted by scored queries)."""
    scored = sum(g["queries"] for g in groups)
    out: JsonObject = {"queries": scored, "without_positive": sum(g["without_positive"] for g in groups),
                           "chance": {}}
    for k in ks:
        key = f"recall@{k}"
        out[key] = (sum(g[key] * g["queries"] for g in groups if g["queries"]) / scored) if scored else float("nan")
        out["chance"][key] = (sum(g["chance"][key] * g["queries"] for g in groups if g["queries"]) / scored
                              if scored else float("nan"))
    return out


def score_global(release_dir: Path, ranking_file: Path, *, split: str = "test",
                 ks: Sequence[int] = DEFAULT_KS, allow_partial: bool = False) -> JsonObject:
    """Recall@k beside its chance level per sequence, region, city and overall for a ranking file
    (``query db1 db2 ...`` per line).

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
        if q in submitted:
            raise ReleaseError(f"{ranking_file}: line {n}: query {q!r} is ranked on two lines")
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
    regions = _query_regions(root, split, qk)
    out: JsonObject = {"split": split, "positive_radius_m": radius, "exclusion_window_s": window,
                           "ks": list(ks), "queries_submitted": len(submitted), "queries_total": len(qk),
                           "database_items": len(dk), "database": "map" if dk and _is_map_key(dk[0]) else "images",
                           "coverage": coverage(len(submitted), len(qk)), "partial": bool(missing),
                           "per_sequence": {}, "per_region": {}, "per_city": {}}
    far = np.full((1, 3), np.inf)  # index len(dk) stands for "an item of another city"

    def group(sel: np.ndarray, city: str) -> JsonObject:
        # positives and candidates only among database items of the query's city (one ENU frame per city)
        cmask = np.array([_city(k) == city for k in dk], dtype=bool).reshape(-1, 1)
        r = rank[sel].copy()
        r[r == -2] = len(dk)
        res = recall_at_k(qp[sel], np.vstack([np.where(cmask, dp, np.inf), far]), r, ks, radius,
                          [excluded[i] for i in sel])
        res["coverage"] = coverage(sum(1 for i in sel if qk[i] in submitted), len(sel))
        return res

    for seq in sorted({_seq(k) for k in qk}):
        sel = np.array([i for i, k in enumerate(qk) if _seq(k) == seq], dtype=np.int64)
        out["per_sequence"][seq] = group(sel, _city(seq))
    if regions:
        for city, reg in sorted({(_city(k), regions.get(k, "-")) for k in qk}):
            sel = np.array([i for i, k in enumerate(qk) if _city(k) == city and regions.get(k, "-") == reg],
                           dtype=np.int64)
            out["per_region"][f"{city}/{reg}"] = group(sel, city)
    for city in sorted({_city(k) for k in qk}):
        parts = [v for s, v in out["per_sequence"].items() if _city(s) == city]
        out["per_city"][city] = _pooled(parts, ks)
    overall = _pooled(list(out["per_sequence"].values()), ks)
    overall["coverage"] = out["coverage"]
    out["overall"] = overall
    return out


def global_markdown(result: JsonObject, method: str = "submission") -> str:
    """A scored ranking as Markdown: recall@k beside its chance level per group, overall last."""
    ks = result["ks"]
    head = " | ".join(f"R@{k}" for k in ks)
    chance = " | ".join(f"chance R@{k}" for k in ks)
    lines = [f"### {method}: global localization, split `{result['split']}`", "",
             f"{result['queries_submitted']} of {result['queries_total']} queries submitted"
             + (" (partial)" if result["partial"] else "")
             + f", {result['database_items']} database items, positives within {result['positive_radius_m']:g} m.",
             "", f"| group | queries | without positive | {head} | {chance} |",
             "|---|---:|---:|" + "---:|" * (2 * len(ks))]
    groups = [*(("region " + n, r) for n, r in result.get("per_region", {}).items()),
              *(("sequence " + n, r) for n, r in result["per_sequence"].items()),
              ("**overall**", result["overall"])]
    for name, r in groups:
        vals = " | ".join(f"{100 * r[f'recall@{k}']:.1f}" for k in ks)
        ch = " | ".join(f"{100 * r['chance'][f'recall@{k}']:.1f}" for k in ks)
        lines.append(f"| {name} | {r['queries']} | {r['without_positive']} | {vals} | {ch} |")
    return "\n".join(lines) + "\n"


def recall_table(results: dict[str, JsonObject]) -> str:
    """Several methods' scores on one split in the paper's table shape: a row per method (and the
    chance level first), recall@k per region (city) and overall, percent."""
    if not results:
        raise ReleaseError("recall_table: no results to tabulate")
    first = next(iter(results.values()))
    ks = first["ks"]
    split = first["split"]
    for name, r in results.items():
        if r["split"] != split or r["ks"] != ks or r["queries_total"] != first["queries_total"]:
            raise ReleaseError(f"recall_table: {name!r} was scored on another split or query set "
                               f"({r['split']}, {r['queries_total']} queries) than {split!r} "
                               f"({first['queries_total']} queries)")
    groups = [*first["per_city"], "overall"]

    def cell(r: JsonObject, g: str, chance: bool) -> list[str]:
        src = r["overall"] if g == "overall" else r["per_city"][g]
        src = src["chance"] if chance else src
        return [f"{100 * src[f'recall@{k}']:.1f}" for k in ks]

    head = " | ".join(f"{g} R@{k}" for g in groups for k in ks)
    lines = [f"Global localization on split `{split}`: recall@k (%), {first['queries_total']} queries.", "",
             f"| method | {head} |", "|---|" + "---:|" * (len(groups) * len(ks)),
             "| chance level | " + " | ".join(v for g in groups for v in cell(first, g, True)) + " |"]
    for name, r in results.items():
        lines.append(f"| {name} | " + " | ".join(v for g in groups for v in cell(r, g, False)) + " |")
    return "\n".join(lines) + "\n"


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


def baseline_random(release_dir: Path, out_file: Path, *, split: str = "test", k: int = 20, seed: int = 0) -> Path:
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


def baseline_gnss(release_dir: Path, out_file: Path, *, split: str = "test", k: int = 20) -> Path:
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
        stems, _ = rf.read_sequence_images(root / seq)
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
# Fine localization: agloc.bench.fine_localization (re-exported so `from agloc.bench.global_localization import score_fine` works)

from agloc.bench.fine_localization import pose_errors as pose_errors  # noqa: E402
from agloc.bench.fine_localization import score_fine as score_fine  # noqa: E402
