"""Benchmark splits: train, val and test over held-out places, with the city map as the database.

Every released image and every map item (``agloc.release.citymap``) gets one split by one rule:

1. inside a region of ``processing.splits.regions``: the region's split;
2. else within ``negative_radius_m`` of a region of another split: none (the *guard band*: what
   lies there could be a positive, or a near negative, of a held-out query);
3. else an image takes its sequence's ``split``, a map item ``train`` — unless it lies within
   ``negative_radius_m`` of a val or test image, then none (the guard band of a held-out sequence).

Queries of a split are its images, one per ``query_spacing_m`` of travel (``train_query_spacing_m``
for train: every released image by default, the training pairs). The database of ``val`` and
``test`` is the whole city map: a method localizes a held-out query against every map item of its
city, as it would in the field; the database of ``train`` is the map items of ``train`` only, so
nothing a method trains on comes from a held-out place. Positives are database items within
``positive_radius_m`` (3-D, map frame) of the query; items beyond ``negative_radius_m`` are
negatives, those in between neither.

No leakage: no train image or train map item lies within ``negative_radius_m`` of a val or test
image. The rule guarantees it for map items and around regions; a train *sequence* that passes
within that distance of a val or test sequence's images outside every region cannot be fixed by
dropping images silently, and is refused with the places named (declare the shared place a
region, or give both sequences one split).

Written per split: ``splits/<split>/queries.txt``, ``database.txt``, ``positives.txt``,
``regions.txt`` (the region of each query, ``-`` for none), ``images.txt`` (every image of the
split, the queries' source; fine localization scores these); ``splits/splits.json`` holds the rule,
the parameters, the counts and the chance level of recall@k for each split.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agloc.config import CityConfig, SplitParams, SplitRegion
from agloc.errors import ConfigError, ReleaseError
from agloc.io import release_files as rf
from agloc.release.citymap import MAP_DIR
from agloc.types import JsonObject

SPLITS = ("train", "val", "test")
HELD_OUT = ("val", "test")
GUARD = "guard"
RULE = ("region split inside a region; none within negative_radius_m of a region of another split (guard band); "
        "else the sequence's split for an image, train for a map item unless within negative_radius_m of a val or "
        "test image; queries one per query_spacing_m of travel (train: train_query_spacing_m); database: the "
        "city map's items (train: its train items only); positives within positive_radius_m (3-D)")
KS = (1, 5, 20)


def point_regions(xy: np.ndarray, regions: Sequence[SplitRegion]) -> tuple[np.ndarray, np.ndarray]:
    """Where points (N, 2) lie against the regions: (N,) index of the first region holding each
    point (-1 for none), and (N, 3) distance to the nearest region of each split (train, val, test;
    inf where the city has none), metres."""
    import shapely

    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    inside = np.full(len(xy), -1, dtype=np.int64)
    near = np.full((len(xy), len(SPLITS)), np.inf)
    if len(xy) == 0:
        return inside, near
    pts = shapely.points(xy)
    for r, reg in enumerate(regions):
        poly = shapely.Polygon(reg.polygon_m)
        shapely.prepare(poly)
        hit = shapely.contains_xy(poly, xy[:, 0], xy[:, 1]) & (inside < 0)
        inside[hit] = r
        col = SPLITS.index(reg.split)
        near[:, col] = np.minimum(near[:, col], shapely.distance(poly, pts))
    return inside, near


def assign(xy: np.ndarray, default: Sequence[str], regions: Sequence[SplitRegion], guard_m: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """(N,) split of each point by the rule (``guard`` for none) and (N,) its region name (``-``)."""
    inside, near = point_regions(xy, regions)
    split = np.asarray(list(default), dtype=object)
    region = np.full(len(split), "-", dtype=object)
    for i in range(len(split)):
        if inside[i] >= 0:
            split[i] = regions[inside[i]].split
            region[i] = regions[inside[i]].name
            continue
        for col, name in enumerate(SPLITS):
            if name != split[i] and near[i, col] < guard_m:
                split[i] = GUARD
                break
    return split, region


@dataclass
class _CityItems:
    """One city's images (all sequences) and map items with their splits."""

    keys: list[str] = field(default_factory=list)
    pos: list[np.ndarray] = field(default_factory=list)
    seq: list[str] = field(default_factory=list)
    split: list[str] = field(default_factory=list)
    region: list[str] = field(default_factory=list)


def _spaced(positions: np.ndarray, spacing_m: float) -> np.ndarray:
    from agloc.release.package import _spaced as spaced

    return spaced(positions, spacing_m)


def _params(cities: Sequence[CityConfig]) -> SplitParams:
    first = cities[0].processing.splits
    shared = ("query_spacing_m", "train_query_spacing_m", "positive_radius_m", "negative_radius_m")
    for c in cities[1:]:
        other = c.processing.splits
        diff = [f for f in shared if getattr(other, f) != getattr(first, f)]
        if diff:
            raise ConfigError(f"cities {cities[0].name!r} and {c.name!r} differ in splits.{', '.join(diff)}; one "
                              "release scores every city with the same protocol")
    return first


@dataclass
class _SplitLists:
    """One split's queries and database as :func:`write_splits` gathers them over the cities.

    q_pos, d_pos: (N_i, 3) float64 arrays, metres, city ENU frame (camera centres, map items), one a
    sequence or city; q_t: (N_i,) float64 image stamps, seconds; q_reg: each query's region name;
    per_sequence: ``city/sequence`` -> its query and image counts (splits.json's ``per_sequence``)."""

    q_keys: list[str] = field(default_factory=list)
    q_pos: list[np.ndarray] = field(default_factory=list)
    q_t: list[np.ndarray] = field(default_factory=list)
    q_reg: list[str] = field(default_factory=list)
    d_keys: list[str] = field(default_factory=list)
    d_pos: list[np.ndarray] = field(default_factory=list)
    per_sequence: dict[str, dict[str, int]] = field(default_factory=dict)
    images: list[str] = field(default_factory=list)


def write_splits(release_dir: Path, cities: Sequence[CityConfig]) -> JsonObject:
    """Write ``splits/`` for the packaged sequences and city maps of ``cities``; returns splits.json.

    Needs each city's ``<city>/map/items.txt`` (``agloc.release.citymap.write_city_map``) and the packaged
    sequences' poses.txt, times.txt, patch_index.txt and calib/.
    """
    from scipy.spatial import cKDTree

    from agloc.bench.global_localization import chance_recall, positives_within

    root = Path(release_dir)
    if not cities:
        raise ReleaseError(f"{root}: write_splits needs at least one city")
    params = _params(cities)
    per_split = {s: _SplitLists() for s in SPLITS}
    counts: JsonObject = {}
    for city in cities:
        sp = city.processing.splits
        guard = sp.negative_radius_m
        mk, mp = rf.read_keyed_positions(root / city.name / MAP_DIR / "items.txt")
        seqs = [s for s in city.sequences if (root / city.name / s.name / "poses.txt").is_file()]
        if not seqs:
            raise ReleaseError(f"{root}: city {city.name!r} has no packaged sequence")
        images: list[tuple[str, np.ndarray, np.ndarray, list[str], np.ndarray, np.ndarray]] = []
        for s in seqs:
            base = root / city.name / s.name
            poses = rf.read_poses(base / "poses.txt")
            stamps = rf.read_times(base / "times.txt")
            names = [r.image for r in rf.read_patch_index(base / "patch_index.txt")]
            if not len(names) == len(poses) == len(stamps):
                raise ReleaseError(f"{base}: patch_index.txt, poses.txt and times.txt disagree on the image count")
            cam = (poses @ np.linalg.inv(rf.read_calibration(base / "calib").T_cam_lidar))[:, :3, 3]
            split, region = assign(cam[:, :2], [s.split] * len(cam), sp.regions, guard)
            images.append((s.name, cam, stamps, names, split, region))
        held = np.vstack([cam[np.isin(split, HELD_OUT)] for _, cam, _, _, split, _ in images]).reshape(-1, 3)
        held_tree = cKDTree(held[:, :2]) if len(held) else None
        # leakage: a train image near a held-out image (outside every region) is refused
        for name, cam, _, _, split, _ in images:
            tr = split == "train"
            if held_tree is None or not tr.any():
                continue
            d, j = held_tree.query(cam[tr, :2], k=1)
            bad = d < guard
            if bad.any():
                first = cam[tr][bad][0]
                raise ConfigError(
                    f"city {city.name!r}: {int(bad.sum())} image(s) of train sequence {name!r} lie within "
                    f"negative_radius_m ({guard} m) of val/test images (the first at x={first[0]:.1f}, "
                    f"y={first[1]:.1f} m): the split would leak. Declare the shared place a held-out region "
                    "(processing.splits.regions) or give the sequences one split")
        m_split, m_region = assign(mp[:, :2], ["train"] * len(mp), sp.regions, guard)
        if held_tree is not None and len(mp):
            d, _ = held_tree.query(mp[:, :2], k=1)
            m_split[(m_split == "train") & (d < guard)] = GUARD
        counts[city.name] = {"map_items": len(mk), "map_items_by_split": {
            k: int(np.sum(m_split == k)) for k in (*SPLITS, GUARD)}, "images_by_split": {
            k: int(sum(np.sum(sp_ == k) for *_, sp_, _ in images)) for k in (*SPLITS, GUARD)}}
        for sname in SPLITS:
            out = per_split[sname]
            db = np.ones(len(mk), bool) if sname in HELD_OUT else (m_split == "train")
            out.d_keys += [k for k, m in zip(mk, db, strict=True) if m]
            out.d_pos.append(mp[db])
            spacing = sp.train_query_spacing_m if sname == "train" else sp.query_spacing_m
            for name, cam, stamps, names, split, region in images:
                idx = np.nonzero(split == sname)[0]
                if idx.size == 0:
                    continue
                out.images += [rf.item_key(city.name, name, names[i]) for i in idx]
                q = idx[_spaced(cam[idx], spacing)]
                keys = [rf.item_key(city.name, name, names[i]) for i in q]
                out.q_keys += keys
                out.q_pos.append(cam[q])
                out.q_t.append(stamps[q])
                out.q_reg += [str(region[i]) for i in q]
                out.per_sequence[f"{city.name}/{name}"] = {"queries": len(q), "images": int(idx.size)}
    doc: JsonObject = {"format": "agloc-splits-2", "rule": RULE, "query_spacing_m": params.query_spacing_m,
                           "train_query_spacing_m": params.train_query_spacing_m,
                           "positive_radius_m": params.positive_radius_m,
                           "negative_radius_m": params.negative_radius_m,
                           "exclusion_window_s": params.exclusion_window_s,
                           "database": "map", "cities": counts,
                           "regions": {c.name: [r.model_dump(mode="json") for r in c.processing.splits.regions]
                                       for c in cities},
                           "item_clouds": {c.name: {"radius_m": c.processing.splits.item_radius_m,
                                                    "resolution_m": c.processing.packaging.als_resolution_m}
                                           for c in cities},
                           "splits": {}}
    sroot = root / "splits"
    import shutil

    for stale in (*SPLITS, "eval"):  # a rewrite leaves no split of an earlier rule behind
        if (sroot / stale).is_dir():
            shutil.rmtree(sroot / stale)
    for sname in SPLITS:
        out = per_split[sname]
        if not out.q_keys:
            continue
        Q = np.vstack(out.q_pos).reshape(-1, 3)
        D = np.vstack(out.d_pos).reshape(-1, 3)
        hits = positives_within(out.q_keys, Q, np.concatenate(out.q_t), out.d_keys, D,
                                np.full(len(D), np.nan), params.positive_radius_m, 0.0)
        sdir = sroot / sname
        rf.write_keyed_positions(sdir / "queries.txt", out.q_keys, Q)
        rf.write_keyed_positions(sdir / "database.txt", out.d_keys, D)
        rf.write_key_lists(sdir / "positives.txt",
                           [(k, [out.d_keys[h] for h in hs]) for k, hs in zip(out.q_keys, hits, strict=True)])
        rf.write_key_lists(sdir / "images.txt", [(k, []) for k in out.images])
        rf.write_keyed_names(sdir / "regions.txt", out.q_keys, out.q_reg)
        n_pos = np.array([len(h) for h in hits])
        per_city_db = {c: sum(1 for k in out.d_keys if k.split("/", 1)[0] == c) for c in counts}
        cand = np.array([per_city_db[k.split("/", 1)[0]] for k in out.q_keys])
        ans = n_pos > 0
        chance = {f"recall@{k}": float(chance_recall(n_pos[ans], cand[ans], k).mean()) if ans.any() else float("nan")
                  for k in KS}
        regions: dict[str, int] = {}
        for r in out.q_reg:
            regions[r] = regions.get(r, 0) + 1
        doc["splits"][sname] = {"sequences": sorted(out.per_sequence), "queries": len(out.q_keys),
                                "database": len(out.d_keys), "per_sequence": out.per_sequence,
                                "queries_per_region": regions, "queries_without_positive": int((~ans).sum()),
                                "positives_per_query": {"mean": float(n_pos[ans].mean()) if ans.any() else 0.0,
                                                        "median": float(np.median(n_pos[ans])) if ans.any() else 0.0},
                                "chance": chance}
    if not doc["splits"]:
        raise ReleaseError(f"{root}: no split has a query")
    rf.write_text_atomic(sroot / "splits.json", json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return doc
