"""Train the learned global-localization baseline on a release, choose it on ``val``, rank ``test``.

``train_global(release_dir, out_dir, settings)`` is what ``agloc bench train-global`` runs:

1. inputs (``agloc.bench.baselines.learned.inputs``, cached in ``out_dir/cache``): every database item
   of the three splits rendered along ``spec.headings`` headings, every query image downscaled,
   the view from each train image's own camera (the image tower's dense target);
2. ``epochs`` passes over the ``train`` pairs (each query with a view of one of its near
   positives, drawn anew each epoch, flipped and turned at random), AdamW with a cosine schedule,
   the image tower's dense loss plus the symmetric InfoNCE loss of ``model.info_nce``;
3. after each epoch the ``val`` queries are ranked, by the moving average of the weights
   (``ema_decay``), and scored by ``agloc.bench.global_localization.score_global``; the epoch with the best val
   recall (R@1 + R@5 + R@20) is the checkpoint;
4. that checkpoint ranks ``test`` (an item's score: its best view's cosine similarity to the
   image), the ranking is scored beside the chance level, the random ranking and the GNSS prior
   (``agloc.bench.global_localization``'s own baselines), and the curve, checkpoint and table are written.

Seeded and deterministic on a CPU: ``torch.manual_seed``, ``torch.use_deterministic_algorithms``
and a fixed thread count (the previous settings come back afterwards); the pairs, flips and batch
order come from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

import copy
import csv
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agloc.bench import global_localization as bench
from agloc.bench.baselines.learned.inputs import (
    InputSpec,
    ItemViews,
    QueryImages,
    TrainPairs,
    cached_item_views,
    cached_query_images,
    cached_query_views,
    train_pairs,
)
from agloc.bench.baselines.learned.model import (
    POOL,
    DualEncoder,
    dense_loss,
    image_tensor,
    info_nce,
    pooled_views,
)
from agloc.dataset import Release
from agloc.errors import ReleaseError
from agloc.io import release_files as rf

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]
"""Called with (stage, done, total): rendering, images, each epoch's batches, ranking."""

METHOD = "learned (LIPLoc-style)"


@dataclass(frozen=True)
class TrainSettings:
    """The baseline's settings; the defaults are those docs/learned-baseline.md reports figures for.

    negatives: views of random train items at random headings added to each batch as negatives.
    dense_weight: weight of the image tower's dense loss beside InfoNCE. ema_decay: the model that
    is validated, kept and ranks test is the exponential moving average of the weights over the
    steps (this decay a step; 0: the weights themselves).
    pair_radius_m: a train query is paired with its positives this near (horizontally; the nearest
    positive where none is). max_pairs: train on at most this many pairs (evenly spaced; tests).
    k: items ranked per query (the benchmark's largest k).
    """

    epochs: int = 10
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    width: int = 32
    dim: int = 128
    pair_radius_m: float = 7.5
    negatives: int = 64
    dense_weight: float = 1.0
    ema_decay: float = 0.98
    seed: int = 0
    threads: int = 2
    k: int = 20
    max_pairs: int | None = None
    train_split: str = "train"
    val_split: str = "val"
    test_split: str = "test"
    spec: InputSpec = field(default_factory=InputSpec)


@dataclass
class TrainReport:
    """What ``train_global`` wrote and measured (``report.json`` holds the same)."""

    out_dir: Path
    checkpoint: Path
    curve_csv: Path
    curve_png: Path | None
    ranking: Path
    scores: Path
    table: Path
    best_epoch: int
    val: dict[str, float]
    test: dict[str, float]
    timings_s: dict[str, float]
    cpu_share: float
    cached: dict[str, bool]
    curve: list[dict[str, float]] = field(default_factory=list)


# ----------------------------------------------------------------------------------------------
# Embedding and ranking


@torch.no_grad()
def embed_views(model: DualEncoder, pooled: np.ndarray, rows: np.ndarray, batch: int = 2048) -> torch.Tensor:
    """(len(rows), A, dim) embeddings of every view of the items ``rows`` of ``pooled``
    ((M, A, C, h, w) pooled views, ``model.pooled_views`` of ``ItemViews``)."""
    model.eval()
    flat = pooled[rows].reshape(-1, *pooled.shape[2:])
    out = [model.embed_view(torch.from_numpy(flat[i:i + batch])) for i in range(0, len(flat), batch)]
    emb = torch.cat(out) if out else torch.zeros((0, model.dim))
    return emb.reshape(len(rows), pooled.shape[1], -1)


def item_pooled_views(views: ItemViews) -> np.ndarray:
    """(M, A, C, H / POOL, W / POOL) float32 pooled views of every item and heading."""
    M, A, H, W = views.depth.shape
    flat = pooled_views(views.depth.reshape(-1, H, W), views.classes.reshape(-1, H, W))
    return flat.reshape(M, A, *flat.shape[1:])


@torch.no_grad()
def embed_images(model: DualEncoder, images: np.ndarray, batch: int = 512) -> torch.Tensor:
    """(Q, dim) embeddings of (Q, H, W, 3) uint8 images."""
    model.eval()
    out = [model.embed_image(image_tensor(images[i:i + batch])) for i in range(0, len(images), batch)]
    return torch.cat(out) if out else torch.zeros((0, model.dim))


def rank_split(model: DualEncoder, release: Release, split: str, views: ItemViews, pooled: np.ndarray,
               images: QueryImages, k: int, *, mirror: bool = True) -> list[tuple[str, list[str]]]:
    """Per query of ``split``, its ``k`` best database items of its city, best first.

    An item scores its best view's cosine similarity to the image; with ``mirror`` the similarity
    of a view is the mean of the image against the view and of the mirrored image against the
    mirrored view (training flips pairs at random, so both are pairs to the model; on the benchmark
    city the mean raised R@1 for each of three seeds' checkpoints). Nothing but the image and the
    items' views is used.
    """
    view = release.split(split)
    row_of, img_of = views.index(), {q: i for i, q in enumerate(images.keys)}
    missing = [d for d in view.database if d not in row_of]
    if missing:
        raise ReleaseError(f"{release.url}: database item {missing[0]!r} of the {split!r} split has no view")
    db_rows = np.asarray([row_of[d] for d in view.database], dtype=np.int64)
    db_emb = embed_views(model, pooled, db_rows)                                   # (D, A, dim)
    imgs = images.images[[img_of[q] for q in view.queries]]
    q_emb = embed_images(model, imgs)                                              # (Q, dim)
    if mirror:
        db_flip = embed_views(model, np.ascontiguousarray(pooled[..., ::-1]), db_rows)
        q_flip = embed_images(model, np.ascontiguousarray(imgs[:, :, ::-1]))
    cities = np.asarray([d.split("/", 1)[0] for d in view.database])
    rows: list[tuple[str, list[str]]] = []
    for start in range(0, len(view.queries), 256):
        qs = view.queries[start:start + 256]
        sim_views = torch.einsum("qd,mad->qma", q_emb[start:start + 256], db_emb)
        if mirror:
            sim_views = 0.5 * (sim_views + torch.einsum("qd,mad->qma", q_flip[start:start + 256], db_flip))
        sim = sim_views.amax(dim=2).numpy()
        for q, s in zip(qs, sim, strict=True):
            same = np.nonzero(cities == q.split("/", 1)[0])[0]
            top = same[np.argsort(-s[same], kind="stable")[:k]]
            rows.append((q, [view.database[i] for i in top]))
    return rows


# ----------------------------------------------------------------------------------------------
# Training


def _batches(pairs: TrainPairs, batch_size: int, rng: np.random.Generator) -> list[np.ndarray]:
    order = rng.permutation(len(pairs))
    return [order[i:i + batch_size] for i in range(0, len(order), batch_size) if len(order[i:i + batch_size]) >= 2]


def _pair_batch(idx: np.ndarray, pairs: TrainPairs, pooled: np.ndarray, images: QueryImages,
                rng: np.random.Generator, radius_m: float, positions: np.ndarray, extra: np.ndarray | None = None,
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Images (B), their pooled target views (B), pooled views (B + E) and the (B, B + E)
    not-negative mask of one batch.

    Each query gets a view of one of its positives drawn at random; the pair is flipped left-right
    with probability 1/2 and shifted sideways together by one pooled cell (``POOL`` pixels, about
    6 degrees: a small turn of the camera) with probability 1/2; the image's brightness, contrast
    and colour balance are jittered. ``extra``: E item rows whose view at a random heading joins
    the batch as a negative only (retrieval compares an image with every view of every item, most
    of them at headings no query looks along). positions: (M, 3) the items' positions.
    """
    B = len(idx)
    assert pairs.target_pooled is not None
    items = np.asarray([pairs.positives[i][rng.integers(len(pairs.positives[i]))] for i in idx], dtype=np.int64)
    img = images.images[pairs.image_rows[idx]].astype(np.float32)
    view = pooled[items, pairs.bins[idx]].copy()
    target = pairs.target_pooled[idx].copy()
    for b in range(B):
        if rng.random() < 0.5:
            img[b], view[b], target[b] = img[b, :, ::-1], view[b, :, :, ::-1], target[b, :, :, ::-1]
        if rng.random() < 0.5:
            sh = 1 if rng.random() < 0.5 else -1
            img[b] = _shift(img[b], sh * POOL, img[b].mean(axis=(0, 1)), axis=1)
            view[b], target[b] = _shift(view[b], sh, 0.0, axis=2), _shift(target[b], sh, 0.0, axis=2)
    gain = rng.uniform(0.7, 1.3, (B, 1, 1, 1)) * rng.uniform(0.85, 1.15, (B, 1, 1, 3))
    bias = rng.uniform(-25, 25, (B, 1, 1, 1))
    mean = img.mean(axis=(1, 2, 3), keepdims=True)
    img = np.clip((img - mean) * gain + mean + bias, 0, 255).astype(np.uint8)
    pos = positions[items]
    if extra is not None and len(extra):
        ebins = rng.integers(pooled.shape[1], size=len(extra))
        view = np.concatenate([view, pooled[extra, ebins]])
        pos = np.concatenate([pos, positions[extra]])
    d = np.linalg.norm(pairs.positions[idx][:, None, :] - pos[None, :, :], axis=2)
    return (image_tensor(img), torch.from_numpy(target), torch.from_numpy(np.ascontiguousarray(view)),
            torch.from_numpy(d <= radius_m))


def _shift(a: np.ndarray, n: int, fill: Any, axis: int) -> np.ndarray:
    """``a`` shifted by ``n`` along ``axis`` (towards higher indices for n > 0), the uncovered part ``fill``."""
    out = np.empty_like(a)
    out[...] = fill
    src = [slice(None)] * a.ndim
    dst = [slice(None)] * a.ndim
    src[axis], dst[axis] = (slice(None, -n), slice(n, None)) if n > 0 else (slice(-n, None), slice(None, n))
    out[tuple(dst)] = a[tuple(src)]
    return out


@torch.no_grad()
def _ema_update(ema: DualEncoder, model: DualEncoder, decay: float) -> None:
    """ema <- decay · ema + (1 − decay) · model for every float weight and statistic (integer
    buffers, the batch-norm step counts, are copied)."""
    for e, m in zip(ema.state_dict().values(), model.state_dict().values(), strict=True):
        if e.dtype.is_floating_point:
            e.mul_(decay).add_(m, alpha=1.0 - decay)
        else:
            e.copy_(m)


def _score(release_dir: Path, ranking: Path, split: str) -> dict[str, Any]:
    return bench.score_global(release_dir, ranking, split=split)


def _recalls(res: dict[str, Any]) -> dict[str, float]:
    return {f"recall@{k}": float(res["overall"][f"recall@{k}"]) for k in res["ks"]}


def _plot(curve: list[dict[str, float]], path: Path, best_epoch: int) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed: no %s (the curve is in the CSV)", path.name)
        return None
    ep = [c["epoch"] for c in curve]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    a.plot(ep, [c["train_loss"] for c in curve], marker="o")
    a.set_xlabel("epoch")
    a.set_ylabel("train loss (dense + InfoNCE)")
    for key in ("val_recall@1", "val_recall@5", "val_recall@20"):
        b.plot(ep, [100 * c[key] for c in curve], marker="o", label=key.replace("val_recall", "val R"))
    b.axvline(best_epoch, color="grey", linestyle=":", label=f"checkpoint (epoch {best_epoch})")
    b.set_xlabel("epoch")
    b.set_ylabel("recall (%)")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _cpu_seconds() -> float:
    t = os.times()
    return float(t.user + t.system)


def train_global(release_dir: Path, out_dir: Path, settings: TrainSettings | None = None, *,
                 progress: Progress | None = None) -> TrainReport:
    """Train, validate, rank and score (the module docstring); writes into ``out_dir``."""
    s = settings or TrainSettings()
    if s.epochs < 1 or s.batch_size < 2:
        raise ReleaseError(f"train-global: epochs {s.epochs} must be >= 1 and batch size {s.batch_size} >= 2")
    root, out = Path(release_dir), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start, cpu_start = time.monotonic(), _cpu_seconds()
    release = Release(root)
    have = release.split_names()
    for sp in (s.train_split, s.val_split, s.test_split):
        if sp not in have:
            raise ReleaseError(f"{root}: no {sp!r} split (it has: {', '.join(have) or 'none'}); the learned "
                               "baseline trains on train, chooses its checkpoint on val and ranks test")
    splits = {sp: release.split(sp) for sp in (s.train_split, s.val_split, s.test_split)}
    for sp, v in splits.items():
        if v.database and v.database[0].rsplit("/", 1)[0].split("/")[-1] != "map":
            raise ReleaseError(f"{root}: the {sp!r} split's database is images; the learned baseline ranks "
                               "city-map items (releases built since the map-database benchmark)")
    # every database item of the three splits, in city-map order; every query of the three
    wanted = {d for v in splits.values() for d in v.database}
    item_keys = [k for city in sorted({d.split('/', 1)[0] for d in wanted}) for k in release.map_items(city)[0]
                 if k in wanted]
    query_keys = list(dict.fromkeys(q for v in splits.values() for q in v.queries))
    cache = out / "cache"
    views, views_cached = cached_item_views(release, item_keys, s.spec, cache, progress)
    t_views = time.monotonic()
    images, images_cached = cached_query_images(release, query_keys, s.spec, cache, progress)
    t_inputs = time.monotonic()
    pairs = train_pairs(release, s.train_split, images, views, s.pair_radius_m)
    if s.max_pairs is not None and len(pairs) > s.max_pairs:
        keep = np.unique(np.linspace(0, len(pairs) - 1, s.max_pairs).round().astype(np.int64))
        pairs = TrainPairs([pairs.queries[i] for i in keep], pairs.image_rows[keep],
                           [pairs.positives[i] for i in keep], pairs.bins[keep], pairs.positions[keep])
    tdep, tcls, targets_cached = cached_query_views(release, pairs.queries, s.spec, cache, progress)
    pairs.target_pooled = pooled_views(tdep, tcls)
    pooled = item_pooled_views(views)
    t_targets = time.monotonic()
    radius = float(splits[s.train_split].positive_radius_m)
    row_of = views.index()
    train_rows = np.asarray([row_of[d] for d in splits[s.train_split].database], dtype=np.int64)

    prev_threads, prev_det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(s.threads)
    torch.use_deterministic_algorithms(True)
    try:
        torch.manual_seed(s.seed)
        rng = np.random.default_rng(s.seed)
        model = DualEncoder((s.spec.height, s.spec.width), width=s.width, dim=s.dim)
        # val recall over 93 queries jumps by several points between epochs; the average of the
        # weights moves less, so the epoch val picks depends less on chance
        ema = copy.deepcopy(model)
        opt = torch.optim.AdamW(model.parameters(), lr=s.lr, weight_decay=s.weight_decay)
        n_batches = len(_batches(pairs, s.batch_size, np.random.default_rng(0)))
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, s.epochs * n_batches))
        curve: list[dict[str, float]] = []
        best: tuple[float, int, dict[str, Any], dict[str, float]] | None = None
        val_ranking = out / f"{s.val_split}-ranking.txt"
        t_train = 0.0
        for epoch in range(1, s.epochs + 1):
            t0 = time.monotonic()
            model.train()
            total, n = 0.0, 0
            batches = _batches(pairs, s.batch_size, rng)
            for b, idx in enumerate(batches, start=1):
                extra = rng.choice(train_rows, size=min(s.negatives, len(train_rows)), replace=False)
                img, target, vw, not_neg = _pair_batch(idx, pairs, pooled, images, rng, radius, views.positions,
                                                       extra)
                logits = model.predict_view(img)
                # the InfoNCE gradient stops at the predicted view: trained through it as well, the
                # image-to-view network served the embedding and its views got worse than the mean
                # view (benchmark city val, mean absolute error 0.18-0.27 a channel against 0.09-0.16)
                loss = s.dense_weight * dense_loss(logits, target) + info_nce(
                    model.embed_image(img, logits.detach()), model.embed_view(vw), model.scale(), not_neg)
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                _ema_update(ema, model, s.ema_decay)
                total, n = total + loss.item() * len(idx), n + len(idx)
                if progress is not None:
                    progress(f"epoch {epoch}/{s.epochs}", b, len(batches))
            t_train += time.monotonic() - t0
            rows = rank_split(ema, release, s.val_split, views, pooled, images, s.k)
            tmp = out / f".{s.val_split}-ranking.epoch.txt"
            rf.write_key_lists(tmp, rows)
            val = _recalls(_score(root, tmp, s.val_split))
            row = {"epoch": epoch, "train_loss": total / max(n, 1),
                   **{f"val_{k}": v for k, v in val.items()}, "seconds": time.monotonic() - t0}
            curve.append(row)
            log.info("epoch %d: loss %.4f, val %s", epoch, row["train_loss"], val)
            value = sum(val.values())
            if best is None or value > best[0]:
                best = (value, epoch, {k: v.detach().clone() for k, v in ema.state_dict().items()}, val)
                tmp.replace(val_ranking)
            else:
                tmp.unlink()
        assert best is not None
        _, best_epoch, state, best_val = best
        model.load_state_dict(state)
        checkpoint = out / "checkpoint.pt"
        torch.save({"state_dict": state, "epoch": best_epoch, "val": best_val,
                    "settings": {**asdict(s), "spec": asdict(s.spec)}, "release": release.version,
                    "format": "agloc-learned-global-1"}, checkpoint)
        t_rank0 = time.monotonic()
        rows = rank_split(model, release, s.test_split, views, pooled, images, s.k)
        t_rank = time.monotonic() - t_rank0
    finally:
        torch.set_num_threads(prev_threads)
        torch.use_deterministic_algorithms(prev_det)

    test_split = s.test_split
    ranking = out / f"{test_split}-ranking.txt"
    rf.write_key_lists(ranking, rows)
    results: dict[str, dict[str, Any]] = {}
    for name, path in (("random", bench.baseline_random(root, out / f"{test_split}-random.txt", split=test_split,
                                                        k=s.k)),
                       ("GNSS prior", bench.baseline_gnss(root, out / f"{test_split}-gnss.txt", split=test_split,
                                                          k=s.k)),
                       (METHOD, ranking)):
        results[name] = _score(root, path, test_split)
    scores = out / f"{test_split}-scores.json"
    scores.write_text(json.dumps(results[METHOD], indent=2, sort_keys=True) + "\n", encoding="utf-8")
    (out / f"{test_split}-scores.md").write_text(bench.global_markdown(results[METHOD], METHOD), encoding="utf-8")
    table = out / f"{test_split}-table.md"
    table.write_text(bench.recall_table(results), encoding="utf-8")

    curve_csv = out / "curve.csv"
    with curve_csv.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(curve[0]))
        w.writeheader()
        w.writerows(curve)
    curve_png = _plot(curve, out / "curve.png", best_epoch)
    wall = time.monotonic() - t_start
    cpu = _cpu_seconds() - cpu_start
    timings = {"item_views": t_views - t_start, "query_images": t_inputs - t_views,
               "train_targets": t_targets - t_inputs, "training": t_train,
               "validation": sum(c["seconds"] for c in curve) - t_train, "test_ranking": t_rank, "total": wall}
    report = TrainReport(out, checkpoint, curve_csv, curve_png, ranking, scores, table, best_epoch, best_val,
                         _recalls(results[METHOD]), timings, cpu / max(wall, 1e-9) / s.threads,
                         {"item_views": views_cached, "query_images": images_cached,
                          "train_targets": targets_cached}, curve)
    doc = {"method": METHOD, "release": str(root), "version": release.version,
           "settings": {**asdict(s), "spec": asdict(s.spec)}, "pairs": len(pairs), "items": len(views),
           "queries": len(images), "best_epoch": best_epoch, "val": best_val,
           "test": {name: _recalls(r) for name, r in results.items()},
           "test_chance": {k: float(v) for k, v in results[METHOD]["overall"]["chance"].items()},
           "timings_s": timings, "cpu_seconds": cpu,
           "cpu_share": report.cpu_share, "threads": s.threads, "cached": report.cached, "curve": curve}
    (out / "report.json").write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return report


def format_report(report: TrainReport) -> str:
    """The scored table and what the run cost, as the CLI prints them."""
    t = report.timings_s
    lines = [report.table.read_text(encoding="utf-8").rstrip("\n"), "",
             f"checkpoint: epoch {report.best_epoch} (best val R@1+R@5+R@20: "
             + ", ".join(f"{k.replace('recall@', 'R@')} {100 * v:.1f} %" for k, v in report.val.items()) + ")",
             f"time: item views {t['item_views']:.0f} s"
             + (" (cached)" if report.cached["item_views"] else "")
             + f", query images {t['query_images']:.0f} s" + (" (cached)" if report.cached["query_images"] else "")
             + f", train targets {t['train_targets']:.0f} s" + (" (cached)" if report.cached["train_targets"] else "")
             + f", training {t['training']:.0f} s, validation {t['validation']:.0f} s, test ranking "
             f"{t['test_ranking']:.0f} s; total {t['total']:.0f} s wall at {100 * report.cpu_share:.0f} % of "
             "the threads' CPU time"]
    return "\n".join(lines) + "\n"

