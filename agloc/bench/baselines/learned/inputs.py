"""The learned baseline's inputs, made from a release's files only, and cached.

Two kinds of input, both small uint8 arrays held in memory while training:

- **item views** (``ItemViews``): every database item of the city map rendered by
  ``rendering.render_depth`` from its position (camera height above its ground, as
  ``items.txt`` gives it) along ``headings`` evenly spaced directions, in the field of view of the
  city's camera downscaled to ``width`` x ``height``. An item has no heading, so retrieval scores
  an item by its best-matching view.
- **query images** (``QueryImages``): each query image of a split, RGB, downscaled (box filter)
  to the same size. Lens distortion is kept: at this size it moves a pixel by less than a tenth of
  one.

Training pairs (``TrainPairs``) join a ``train`` query's image to a view of one of its positives
(``splits/train/positives.txt``) at the heading bin nearest the query's optical axis
(``poses_cam`` of the train sequence: ground truth of the train split, which a learned method
trains on). Nothing of a ``val`` or ``test`` query but its image enters a ranking.

The arrays are written under ``cache_dir`` keyed by the release's ``release.json`` and the
rendering settings, so a rerun loads them instead of rendering again.

No torch here; these are plain sequences (``__len__`` / ``__getitem__``) that a PyTorch
``DataLoader`` takes as they are (docs/learned-baseline.md).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agloc.bench.baselines.learned.rendering import CLASS_NONE, Camera, height_grid, render_depth
from agloc.dataset import Release
from agloc.errors import ReleaseError

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]
"""Called with (what, done, total) while inputs are made."""

CLASS_CODES = {2: 1, 3: 2, 4: 2, 5: 2, 6: 3}
"""LAS class -> view class code: 1 ground, 2 vegetation, 3 building; any other class hit is 4."""
N_CLASS_CODES = 5
DEPTH_MIN_M = 0.3
"""Nearest depth the uint8 log-depth code resolves (nearer is clipped to it)."""


@dataclass(frozen=True)
class InputSpec:
    """How the inputs are made; every field keys the cache.

    width, height: px of both the query images and the item views. headings: views per item,
    evenly spaced from east counter-clockwise. cell_m: plan cell of the height grid (the item
    clouds' 0.5 m resolution). image_format: version of this module's encoding.
    """

    width: int = 64
    height: int = 36
    headings: int = 12
    cell_m: float = 0.5
    image_format: int = 2

    def key(self, release: Release) -> str:
        """A short digest of these settings and the release's ``release.json``."""
        doc = json.dumps({"spec": asdict(self), "release": release.meta}, sort_keys=True, default=str)
        return hashlib.sha256(doc.encode("utf-8")).hexdigest()[:16]


def reference_camera(release: Release, city: str) -> Camera:
    """The camera a city's item views are rendered with: that of its first released sequence (a map
    item has no camera of its own; a city whose sequences have other cameras gets query images
    resized to the same size, and their field of view differs)."""
    for s in release.sequences:
        if s.city == city:
            c = s.calibration
            return Camera(int(c.width), int(c.height), float(c.K[0, 0]), float(c.K[1, 1]), float(c.K[0, 2]),
                          float(c.K[1, 2]))
    raise ReleaseError(f"{release.url}: no sequence of city {city!r}; its items have no camera to be rendered with")


def headings_rad(n: int) -> np.ndarray:
    """(n,) the item views' headings, radians counter-clockwise from east: 0, 2π/n, ..."""
    return 2 * np.pi * np.arange(n) / n


def heading_of(T_map_cam: np.ndarray) -> float:
    """The optical axis's direction in the map's plane, radians counter-clockwise from east
    (T_map_cam: (4, 4), camera z forward)."""
    z = np.asarray(T_map_cam)[:3, 2]
    return float(np.arctan2(z[1], z[0]))


def heading_bin(heading: float, n: int) -> int:
    """The index of the view heading nearest ``heading`` (radians) among ``headings_rad(n)``."""
    return int(np.round(heading / (2 * np.pi / n))) % n


def encode_depth(depth: np.ndarray, max_m: float) -> np.ndarray:
    """float depths (metres, ``inf`` for none) -> uint8: 0 none, 1..255 log depth from
    ``DEPTH_MIN_M`` to ``max_m``."""
    d = np.clip(np.asarray(depth, dtype=np.float64), DEPTH_MIN_M, max_m)
    span = np.log(max_m / DEPTH_MIN_M)
    code = 1 + np.round(254 * np.log(d / DEPTH_MIN_M) / span)
    return np.where(np.isfinite(depth), code, 0).astype(np.uint8)


def decode_depth(code: np.ndarray, max_m: float) -> np.ndarray:
    """The inverse of ``encode_depth`` (to within its 1.7 % steps): metres, ``inf`` for 0."""
    c = np.asarray(code, dtype=np.float64)
    d = DEPTH_MIN_M * np.exp((c - 1) / 254 * np.log(max_m / DEPTH_MIN_M))
    return np.where(c > 0, d, np.inf)


def class_code(classes: np.ndarray) -> np.ndarray:
    """LAS classes of ``render_depth`` -> uint8 codes (``CLASS_CODES``; 0 where nothing is hit)."""
    lut = np.full(256, 4, np.uint8)
    lut[CLASS_NONE] = 0
    for las, code in CLASS_CODES.items():
        lut[las] = code
    return lut[np.asarray(classes, dtype=np.uint8)]


@dataclass
class ItemViews:
    """The rendered views of database items.

    keys: M item keys ``city/map/NNNNNN``; positions: (M, 3) metres, map frame; depth: (M, A, H, W)
    uint8 log-depth codes (``encode_depth``, 0: nothing within the crop); classes: (M, A, H, W) uint8
    class codes; headings: (A,) radians; max_depth_m: the crop radius the codes run to.
    """

    keys: list[str]
    positions: np.ndarray
    depth: np.ndarray
    classes: np.ndarray
    headings: np.ndarray
    max_depth_m: float

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {"key": self.keys[i], "depth": self.depth[i], "classes": self.classes[i]}

    def index(self) -> dict[str, int]:
        return {k: i for i, k in enumerate(self.keys)}


@dataclass
class QueryImages:
    """Downscaled query images: keys (Q,), images (Q, H, W, 3) uint8 RGB."""

    keys: list[str]
    images: np.ndarray

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {"key": self.keys[i], "image": self.images[i]}


def render_items(release: Release, keys: Sequence[str], spec: InputSpec,
                 progress: Progress | None = None) -> ItemViews:
    """Render ``spec.headings`` views of every item of ``keys`` (``Release.item_cloud``)."""
    heads = headings_rad(spec.headings)
    cams: dict[str, Camera] = {}
    n = len(keys)
    depth = np.zeros((n, spec.headings, spec.height, spec.width), np.uint8)
    classes = np.zeros_like(depth)
    positions = np.zeros((n, 3))
    radius = float("nan")
    for i, key in enumerate(keys):
        item = release.item_cloud(key)
        if item.city not in cams:
            cams[item.city] = reference_camera(release, item.city).scaled(spec.width, spec.height)
        radius = item.radius_m
        grid = height_grid(item.points, item.classification, item.position[:2], item.radius_m, spec.cell_m)
        view = render_depth(grid, item.position, heads, cams[item.city], item.radius_m)
        depth[i] = encode_depth(view.depth, item.radius_m)
        classes[i] = class_code(view.classes)
        positions[i] = item.position
        if progress is not None:
            progress("rendering item views", i + 1, n)
    return ItemViews(list(keys), positions, depth, classes, heads, float(radius))


def _item_radius(release: Release, city: str) -> float:
    keys, _ = release.map_items(city)
    return release.item_cloud(keys[0]).radius_m


def load_query_images(release: Release, keys: Sequence[str], spec: InputSpec,
                      progress: Progress | None = None) -> QueryImages:
    """Each image of ``keys`` downscaled to ``spec.width`` x ``spec.height`` (box filter)."""
    from PIL import Image

    out = np.zeros((len(keys), spec.height, spec.width, 3), np.uint8)
    for i, key in enumerate(keys):
        smp = release.sample(release.index_of(key), image=True, patch=False)
        if smp.image is None:
            raise ReleaseError(f"{release.url}: image {key!r} did not load")
        im = Image.fromarray(smp.image)
        out[i] = np.asarray(im.resize((spec.width, spec.height), Image.Resampling.BOX))
        if progress is not None:
            progress("downscaling query images", i + 1, len(keys))
    return QueryImages(list(keys), out)


def render_query_views(release: Release, keys: Sequence[str], spec: InputSpec,
                       progress: Progress | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The view of the city map's ALS from each image of ``keys``'s own camera (``poses_cam``,
    ground truth: only ever asked for ``train`` images, as the image network's dense target).

    The crop is the map's ALS within the city's ``item_radius_m`` of the camera, the same radius as
    an item's (``Release.map_points``). Returns depth and class codes, (Q, H, W) uint8 each.
    """
    cams: dict[str, tuple[Camera, float]] = {}
    depth = np.zeros((len(keys), spec.height, spec.width), np.uint8)
    classes = np.zeros_like(depth)
    for i, key in enumerate(keys):
        smp = release.sample_meta(key)
        if smp.city not in cams:
            radius = _item_radius(release, smp.city)
            cams[smp.city] = (reference_camera(release, smp.city).scaled(spec.width, spec.height), radius)
        cam, radius = cams[smp.city]
        T = smp.T_map_cam
        pp = release.map_points(smp.city, T[:2, 3], radius)
        grid = height_grid(pp.points, pp.classification, T[:2, 3], radius, spec.cell_m)
        view = render_depth(grid, T[:3, 3], np.array([heading_of(T)]), cam, radius)
        depth[i] = encode_depth(view.depth[0], radius)
        classes[i] = class_code(view.classes[0])
        if progress is not None:
            progress("rendering train targets", i + 1, len(keys))
    return depth, classes


@dataclass
class TrainPairs:
    """The contrastive pairs of a training split.

    queries: Q query keys; positives: per query, the indices (into the item views) of its positives
    within ``pair_radius_m`` (the nearest positive where none is that near); bins: (Q,) the view
    heading nearest each query's optical axis; positions: (Q, 3) the queries' camera centres, map
    frame (used to tell which in-batch pairs are not negatives); target_pooled: (Q, C, h, w)
    float32, the pooled view from each query's own camera (``render_query_views``, then
    ``model.pooled_views``: set by the trainer, which has torch).
    """

    queries: list[str]
    image_rows: np.ndarray
    positives: list[np.ndarray]
    bins: np.ndarray
    positions: np.ndarray
    target_pooled: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.queries)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {"query": self.queries[i], "image_row": int(self.image_rows[i]), "positives": self.positives[i],
                "bin": int(self.bins[i])}


def train_pairs(release: Release, split: str, images: QueryImages, views: ItemViews,
                pair_radius_m: float) -> TrainPairs:
    """The pairs of ``split``'s queries that have positives among ``views`` (see ``TrainPairs``)."""
    view = release.split(split)
    row_of = views.index()
    img_of = {k: i for i, k in enumerate(images.keys)}
    qs, rows, pos, bins, xyz = [], [], [], [], []
    for q, qp in zip(view.queries, view.query_positions, strict=True):
        cand = np.asarray([row_of[p] for p in view.positives.get(q, []) if p in row_of], dtype=np.int64)
        if cand.size == 0 or q not in img_of:
            continue
        d = np.linalg.norm(views.positions[cand, :2] - qp[:2], axis=1)
        near = cand[d <= pair_radius_m]
        qs.append(q)
        rows.append(img_of[q])
        pos.append(near if near.size else cand[[int(np.argmin(d))]])
        bins.append(heading_bin(heading_of(release.sample_meta(q).T_map_cam), len(views.headings)))
        xyz.append(qp)
    if len(qs) < 2:
        raise ReleaseError(f"{release.url}: the {split!r} split has {len(qs)} query with a positive map item; "
                           "contrastive training needs at least two")
    return TrainPairs(qs, np.asarray(rows, np.int64), pos, np.asarray(bins, np.int64),
                      np.asarray(xyz, np.float64).reshape(-1, 3))


# ----------------------------------------------------------------------------------------------
# The cache


def _save(path: Path, **arrays: np.ndarray) -> None:
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez_compressed(tmp, allow_pickle=False, **arrays)
    tmp.replace(path)


def cached_item_views(release: Release, keys: Sequence[str], spec: InputSpec, cache_dir: Path,
                      progress: Progress | None = None) -> tuple[ItemViews, bool]:
    """``render_items`` through ``cache_dir/item_views-<key>.npz``; returns the views and whether they
    came from the cache."""
    path = Path(cache_dir) / f"item_views-{spec.key(release)}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if list(z["keys"]) == list(keys):
                return ItemViews(list(keys), z["positions"], z["depth"], z["classes"], z["headings"],
                                 float(z["max_depth_m"])), True
        log.info("%s: made for other items; rendering again", path)
    views = render_items(release, keys, spec, progress)
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    _save(path, keys=np.asarray(views.keys), positions=views.positions, depth=views.depth, classes=views.classes,
          headings=views.headings, max_depth_m=np.asarray(views.max_depth_m))
    return views, False


def cached_query_images(release: Release, keys: Sequence[str], spec: InputSpec, cache_dir: Path,
                        progress: Progress | None = None) -> tuple[QueryImages, bool]:
    """``load_query_images`` through ``cache_dir/query_images-<key>.npz``."""
    path = Path(cache_dir) / f"query_images-{spec.key(release)}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if list(z["keys"]) == list(keys):
                return QueryImages(list(keys), z["images"]), True
        log.info("%s: made for other images; loading again", path)
    imgs = load_query_images(release, keys, spec, progress)
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    _save(path, keys=np.asarray(imgs.keys), images=imgs.images)
    return imgs, False


def cached_query_views(release: Release, keys: Sequence[str], spec: InputSpec, cache_dir: Path,
                       progress: Progress | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
    """``render_query_views`` through ``cache_dir/query_views-<key>.npz``."""
    path = Path(cache_dir) / f"query_views-{spec.key(release)}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if list(z["keys"]) == list(keys):
                return z["depth"], z["classes"], True
        log.info("%s: made for other images; rendering again", path)
    depth, classes = render_query_views(release, keys, spec, progress)
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    _save(path, keys=np.asarray(list(keys)), depth=depth, classes=classes)
    return depth, classes, False
