"""Exports of a release in the on-disk layout of a public image-to-point-cloud (I2P) code base.

A method author of DeepI2P / CorrI2P / CoFiI2P-style registration trains on folders that a
KITTI-odometry pre-processing wrote; writing a new data loader for every dataset is the chore
that keeps a new benchmark untried. ``export_release`` writes the release's images with a
camera-centred ALS crop each in exactly the layout such a loader reads, so the repository's own
loader runs on it unchanged.

Format ``corri2p`` (the only one so far; ``FORMATS`` is the registry) follows the KITTI loader of
CorrI2P, ``kitti_pc_img_dataloader.py`` at rsy6318/CorrI2P@4f4a755, which CoFiI2P's
``data/kitti.py`` (WHU-USI3DV/CoFiI2P@ed90edf) reads identically. Under the export root::

    calib/NN/calib.txt                         P0..P3 and Tr lines, 12 numbers each (KITTI text)
    sequences/NN/img_P2/%06d.npy               (H, W, 3) uint8 RGB, undistorted (pinhole K)
    sequences/NN/K_P2/%06d.npy                 (3, 3) float32 intrinsics of that image
    sequences/NN/pc_npy_with_normal/%06d.npy   (7, N) float32: x y z, intensity, nx ny nz
    sequences/NN/img_P3/, K_P3/                the same files again (hard links): the loader
                                               lists every frame for KITTI's two colour cameras

with NN = 00..08 the loader's ``train`` mode and 09, 10 its ``val`` mode (both hard-coded in
the loader). How the loader uses them (``__getitem__``): it reads the cloud's rows 0:3 as points,
3:4 as intensity, 4: as normals, maps points and normals into the camera with
``P_Tr = P2_translation · Tr`` from ``calib.txt``, voxel-downsamples at 0.1 m, samples
``num_pc`` points, halves the image (``cv2.resize`` ×0.5, ``K`` scaled by 0.5) and crops
``img_H x img_W`` = 160 x 512, so an image must be at least 320 x 1024 px; it then draws a random
rotation about the camera's y axis (down) and translation, and its ground truth ``P`` is that
draw's inverse. agloc's pose therefore lives in ``Tr``: the cloud of a frame is stored in the
frame ``Tr`` maps into the camera (``pc = Tr⁻¹ · points_cam``); ``P2``/``P3`` carry no
translation (agloc has one camera). ``Tr`` of a slot is ``T_cam_lidar`` of the slot's first
sequence, so the stored frame is that platform's LiDAR frame (z up for a level LiDAR), as
KITTI's velodyne frame is.

Everything the loader does not read goes where it does not look: ``README.md`` and
``agloc_export.json`` at the root, ``sequences/NN/agloc_keys.txt`` (the release key of every
frame) and ``sequences/NN/agloc_T_map_cam.txt`` (its camera pose in the map frame, 12 numbers a
line as KITTI's ``poses/NN.txt``). ``calib/`` holds nothing else: the loader turns every entry
of it into a sequence number.

Frames: map = the city ENU frame; camera x right, y down, z forward; ``T_a_b`` maps b into a.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from agloc.errors import ConfigError, ReleaseError, StorageError
from agloc.types import JsonObject

log = logging.getLogger(__name__)

__all__ = ["FORMATS", "SPLIT_MODES", "ExportSummary", "LoaderLayout", "export_release", "split_image_keys"]


@dataclass(frozen=True)
class LoaderLayout:
    """An I2P repository's on-disk layout: which loader file at which commit it follows.

    modes: the loader's modes and the sequence numbers each reads (hard-coded in the loader).
    crop_hw: the loader's default ``img_H, img_W`` crop after it scales the image by
    ``loader_scale``; an exported image is at least ``crop_hw / loader_scale`` pixels.
    """

    name: str
    repository: str
    commit: str
    loader_file: str
    also_read_by: tuple[tuple[str, str, str], ...]
    modes: dict[str, tuple[int, ...]]
    crop_hw: tuple[int, int]
    loader_scale: float


CORRI2P = LoaderLayout(
    name="corri2p",
    repository="rsy6318/CorrI2P",
    commit="4f4a7550543ed4fb0e77dff9b0aecad0e42ad227",
    loader_file="kitti_pc_img_dataloader.py",
    also_read_by=(("WHU-USI3DV/CoFiI2P", "ed90edf51cca540ee76152d91133c7e79b63256c", "data/kitti.py"),),
    modes={"train": tuple(range(9)), "val": (9, 10)},
    crop_hw=(160, 512),
    loader_scale=0.5,
)

FORMATS: dict[str, LoaderLayout] = {CORRI2P.name: CORRI2P}
"""Export formats by ``--format`` name."""

SPLIT_MODES: dict[str, str] = {"train": "train", "val": "val", "test": "val", "eval": "val"}
"""The loader mode a release split is written for: the loaders know ``train`` and ``val`` only
(their evaluation scripts test on ``val``), so ``val`` and ``test`` (``eval`` in releases from
before the train/val/test splits) share the held-out slots and one export holds at most one of
them."""


class _CameraCloud(Protocol):
    points_cam: np.ndarray
    intensity: np.ndarray
    T_map_cam: np.ndarray


class _ReleaseLike(Protocol):
    """What the exporter uses of ``agloc.dataset.Release``."""

    url: str
    version: str
    sequences: Any

    def index_of(self, key: str) -> int: ...

    def keys(self) -> list[str]: ...

    def sample_meta(self, key: str) -> Any: ...

    def sample(self, n: int) -> Any: ...

    def camera_cloud(self, key: str, radius_m: float = 50.0) -> Any: ...


@dataclass
class ExportSummary:
    """What an export wrote: frames per split, loader slots, skipped frames (key, reason)."""

    out: str
    format: str
    frames: dict[str, int]
    slots: dict[str, list[str]]
    skipped: list[tuple[str, str]] = field(default_factory=list)
    zero_intensity_frames: int = 0
    image_size: dict[str, list[int]] = field(default_factory=dict)

    def to_dict(self) -> JsonObject:
        return asdict(self)


# ---- which images ------------------------------------------------------------------------------
def split_image_keys(release: _ReleaseLike, split: str) -> list[str]:
    """Keys ``city/sequence/NNNNNN`` of the images of ``split``, in release order.

    Every image of the split (``Sample.split``: ``splits/<split>/images.txt``, or the sequence's
    split in older releases), not only the place-recognition queries: registration trains on
    every image. Images in no split (the guard band around held-out places) are never exported."""
    all_keys = release.keys()  # a Release iterates over samples, not keys
    splits = {k: release.sample_meta(k).split for k in all_keys}
    keys = [k for k, sp in splits.items() if sp == split]
    if not keys:
        have = sorted(set(splits.values()))
        raise ReleaseError(f"{release.url}: no image in split {split!r} (the release's splits: "
                           f"{', '.join(have) or 'none'})")
    return keys


def _slot_plan(layout: LoaderLayout, splits: Sequence[str], release: _ReleaseLike
               ) -> tuple[dict[int, list[str]], dict[str, int]]:
    """Release keys per loader sequence number, and frames per split.

    A split's sequences fill its mode's slots in release order, one sequence a slot while they
    last, else consecutive sequences share a slot (frames renumbered from 0 in each)."""
    modes: dict[str, str] = {}
    for sp in splits:
        if sp not in SPLIT_MODES:
            raise ConfigError(f"split {sp!r}: the {layout.name} format writes train, val, test (or eval)")
        mode = SPLIT_MODES[sp]
        if mode in modes.values():
            other = next(k for k, v in modes.items() if v == mode)
            raise ConfigError(f"splits {other!r} and {sp!r} both go to the loader's {mode!r} sequences "
                              f"{', '.join(f'{n:02d}' for n in layout.modes[mode])}; export them into separate folders")
        modes[sp] = mode
    plan: dict[int, list[str]] = {n: [] for m in layout.modes.values() for n in m}
    frames: dict[str, int] = {}
    for sp, mode in modes.items():
        keys = split_image_keys(release, sp)
        frames[sp] = len(keys)
        seqs = list(dict.fromkeys(k.rsplit("/", 1)[0] for k in keys))
        slots = layout.modes[mode]
        slot_of = {s: slots[i * len(slots) // len(seqs)] if len(seqs) > len(slots) else slots[i]
                   for i, s in enumerate(seqs)}
        for k in keys:
            plan[slot_of[k.rsplit("/", 1)[0]]].append(k)
    return plan, frames


# ---- images ------------------------------------------------------------------------------------
def pinhole_size(width: int, height: int, crop_hw: tuple[int, int], loader_scale: float) -> tuple[int, int, float, float]:
    """(W', H', sx, sy): the exported image size, at least the loader's crop before its scaling.

    The loader crops ``crop_hw`` after scaling by ``loader_scale`` and fails on a smaller image
    (``random.randint`` of a negative range), so a small image is enlarged by one factor (no
    aspect change); a large one keeps its size."""
    s = max(1.0, crop_hw[0] / loader_scale / height, crop_hw[1] / loader_scale / width)
    w2, h2 = math.ceil(width * s - 1e-9), math.ceil(height * s - 1e-9)
    return w2, h2, w2 / width, h2 / height


def scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy), pixel centres at integer coordinates (u' =
    sx (u + 0.5) - 0.5)."""
    out = np.array(K, dtype=np.float64)
    out[0, :] = [K[0, 0] * sx, K[0, 1] * sx, sx * (K[0, 2] + 0.5) - 0.5]
    out[1, 1:] = [K[1, 1] * sy, sy * (K[1, 2] + 0.5) - 0.5]
    return out


class PinholeRemap:
    """The resampling of one calibration's images into the exported pinhole image, computed once.

    Every output pixel (intrinsics ``K_out``, size ``size_out`` (W', H')) is mapped forward through
    the release's lens model (``agloc.io.undistort.distort_pixels``: plumb_bob, no iteration) to
    where the real lens put it, and read there bilinearly; pixels that fall outside the source are
    black. The same result as ``agloc.io.undistort.undistort_image`` with ``K_new``/``size``, with
    the map kept: all images of a sequence share it, and computing it is most of the work.
    """

    def __init__(self, K: np.ndarray, distortion: np.ndarray, model: str, src_hw: tuple[int, int],
                 K_out: np.ndarray, size_out: tuple[int, int]) -> None:
        from agloc.io.undistort import distort_pixels

        w2, h2 = size_out
        h, w = src_hw
        vv, uu = np.mgrid[0:h2, 0:w2].astype(np.float64)
        src = distort_pixels(np.stack([uu, vv], axis=-1), K, distortion, model, K_out)
        x, y = src[..., 0], src[..., 1]
        self.inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
        x, y = np.clip(x, 0, w - 1), np.clip(y, 0, h - 1)
        x0 = np.minimum(np.floor(x).astype(np.intp), max(w - 2, 0))
        y0 = np.minimum(np.floor(y).astype(np.intp), max(h - 2, 0))
        x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
        self.idx = [(yy * w + xx).ravel() for yy, xx in ((y0, x0), (y0, x1), (y1, x0), (y1, x1))]
        fx, fy = (x - x0).ravel()[:, None], (y - y0).ravel()[:, None]
        self.weights = [((1 - fx) * (1 - fy)).astype(np.float32), (fx * (1 - fy)).astype(np.float32),
                        ((1 - fx) * fy).astype(np.float32), (fx * fy).astype(np.float32)]
        self.src_hw, self.size_out = (h, w), (w2, h2)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 source -> (H', W', 3) uint8 pinhole image."""
        if image.shape[:2] != self.src_hw:
            raise ReleaseError(f"an image of {image.shape[1]}x{image.shape[0]} px where the calibration says "
                               f"{self.src_hw[1]}x{self.src_hw[0]}")
        flat = image.reshape(-1, image.shape[2]).astype(np.float32)
        out = sum(flat[i] * wgt for i, wgt in zip(self.idx, self.weights, strict=True))
        w2, h2 = self.size_out
        img = np.clip(np.rint(out), 0, 255).astype(np.uint8).reshape(h2, w2, -1)
        img[~self.inside] = 0
        return img


def pinhole_image(smp: Any, crop_hw: tuple[int, int], loader_scale: float,
                  cache: dict[bytes, PinholeRemap] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """((H', W', 3) uint8 pinhole image, (3, 3) its K) of a release ``Sample``.

    The I2P loaders project with ``K`` alone, so the lens distortion is removed, and the image is
    enlarged where the loader's crop needs it, in one bilinear resampling (``PinholeRemap``, kept
    in ``cache`` per calibration)."""
    w2, h2, sx, sy = pinhole_size(int(smp.width), int(smp.height), crop_hw, loader_scale)
    K = np.asarray(smp.K, dtype=np.float64)
    K2 = scaled_K(K, sx, sy)
    dist = np.asarray(smp.distortion, dtype=np.float64)
    if (w2, h2) == (smp.width, smp.height) and (smp.distortion_model == "none" or not np.any(dist)):
        return np.ascontiguousarray(smp.image, dtype=np.uint8), K2
    key = K.tobytes() + dist.tobytes() + str((smp.distortion_model, smp.width, smp.height, w2, h2)).encode()
    remap = cache.get(key) if cache is not None else None
    if remap is None:
        remap = PinholeRemap(K, dist, smp.distortion_model, (int(smp.height), int(smp.width)), K2, (w2, h2))
        if cache is not None:
            cache[key] = remap
    return remap(np.asarray(smp.image, dtype=np.uint8)), K2


# ---- point clouds ------------------------------------------------------------------------------
def surface_normals(points: np.ndarray, up: np.ndarray, radius_m: float, max_nn: int) -> np.ndarray:
    """(N, 3) unit normals of points (N, 3), oriented to ``up`` (3,), in the points' frame.

    As the KITTI pre-processing the loaders were trained on (Open3D ``estimate_normals`` with a
    hybrid search, then ``orient_normals_to_align_with_direction([0, 0, 1])`` in the velodyne
    frame): the smallest-eigenvalue direction of the covariance of up to ``max_nn`` nearest points
    within ``radius_m``, flipped to point up. A point with fewer than 3 neighbours gets ``up``."""
    from scipy.spatial import cKDTree

    n = len(points)
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    out = np.tile(up, (n, 1))
    if n < 3:
        return out
    tree = cKDTree(points)
    k = min(max_nn, n)
    for a in range(0, n, 8192):
        p = points[a:a + 8192]
        d, idx = tree.query(p, k=k, distance_upper_bound=radius_m)
        d, idx = d.reshape(len(p), k), idx.reshape(len(p), k)
        valid = np.isfinite(d)
        cnt = valid.sum(axis=1)
        nb = points[np.where(valid, idx, 0)]
        w = valid[..., None]
        mean = (nb * w).sum(axis=1) / np.maximum(cnt, 1)[:, None]
        dev = (nb - mean[:, None, :]) * w
        cov = np.einsum("nki,nkj->nij", dev, dev)
        _, vecs = np.linalg.eigh(cov)
        nrm = vecs[:, :, 0]
        nrm = np.where((nrm @ up)[:, None] < 0, -nrm, nrm)
        ok = cnt >= 3
        out[a:a + 8192][ok] = nrm[ok]
    return out


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def cloud_array(cloud: _CameraCloud, T_cam_pc: np.ndarray, normal_radius_m: float, normal_max_nn: int) -> np.ndarray:
    """The loader's ``(7, N) float32`` array of a camera cloud, points in the frame ``pc``.

    Rows: x y z (m, frame pc = T_cam_pc⁻¹ · camera frame), intensity (the source's uint16 / 65535,
    KITTI's 0..1 range), nx ny nz (unit normals in frame pc, oriented to the map's up)."""
    T_pc_cam = _inv(T_cam_pc)
    pc = cloud.points_cam @ T_pc_cam[:3, :3].T + T_pc_cam[:3, 3]
    R_pc_map = T_pc_cam[:3, :3] @ np.asarray(cloud.T_map_cam)[:3, :3].T
    sn = surface_normals(pc, R_pc_map[:, 2], normal_radius_m, normal_max_nn)
    intensity = np.asarray(cloud.intensity, dtype=np.float64) / 65535.0
    return np.concatenate((pc.T, intensity[None, :], sn.T), axis=0).astype(np.float32)


# ---- files -------------------------------------------------------------------------------------
def _calib_text(P: np.ndarray, Tr: np.ndarray) -> str:
    """KITTI odometry ``calib.txt``: ``P0:`` .. ``P3:`` (3x4 projections) and ``Tr:`` (3x4
    velodyne -> camera 0), row-major, 12 numbers each (the loader parses ``line[4:]``)."""
    def row(key: str, M: np.ndarray) -> str:
        return f"{key}: " + " ".join(f"{v:.12e}" for v in np.asarray(M, dtype=np.float64)[:3, :4].ravel())
    return "\n".join([*(row(f"P{i}", P) for i in range(4)), row("Tr", Tr)]) + "\n"


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:  # a file system without hard links
        shutil.copyfile(src, dst)


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise StorageError(f"{out}: exists and is not a folder; give --out a new or empty folder")
    if out.is_dir() and any(out.iterdir()):
        raise StorageError(f"{out}: the folder is not empty; an export writes a new folder (remove it or choose another)")


def export_release(release: _ReleaseLike, out: str | os.PathLike[str], splits: Sequence[str], *,
                   fmt: str = "corri2p", radius_m: float = 50.0, crop_hw: tuple[int, int] | None = None,
                   normal_radius_m: float = 1.0, normal_max_nn: int = 30, min_points: int = 1024,
                   progress: Callable[[int, int, str], None] | None = None) -> ExportSummary:
    """Write ``splits`` of ``release`` into ``out`` in the layout of format ``fmt``.

    release: an ``agloc.dataset.Release`` opened with images (patches are not needed).
    radius_m: horizontal radius of each image's ALS crop about its camera
    (``Release.camera_cloud``). crop_hw: the loader's ``img_H, img_W`` (default: the format's);
    images are enlarged to at least ``crop_hw / loader_scale``. normal_radius_m, normal_max_nn:
    the normals' neighbourhood (the KITTI pre-processing used 0.6 m / 30 on 0.1 m voxels; the
    release's ALS is sparser, hence 1 m). min_points: images whose crop holds fewer points are
    skipped (the loaders' resampling loops forever on an empty cloud) and listed in the summary.
    progress: called with (done, total, key) after each image.

    The export is written into a temporary sibling folder and renamed to ``out`` when complete,
    so ``out`` never holds half an export.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"format {fmt!r}: not known (formats: {', '.join(sorted(FORMATS))})")
    layout = FORMATS[fmt]
    crop = tuple(crop_hw) if crop_hw is not None else layout.crop_hw
    if len(crop) != 2 or min(crop) < 1:
        raise ConfigError(f"crop {crop!r}: needs two positive sizes img_H, img_W")
    if not splits:
        raise ConfigError("no split to export: give one or more of train, val, test")
    if radius_m <= 0 or normal_radius_m <= 0 or normal_max_nn < 3 or min_points < 1:
        raise ConfigError("radius_m and normal_radius_m must be > 0, normal_max_nn >= 3, min_points >= 1")
    out = Path(out)
    _check_out(out)
    plan, frames = _slot_plan(layout, list(dict.fromkeys(splits)), release)
    total = sum(len(v) for v in plan.values())
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    summary = ExportSummary(out=out.name, format=fmt, frames={}, slots={})
    remaps: dict[bytes, PinholeRemap] = {}
    try:
        done = 0
        for slot, keys in plan.items():
            seq_dir = tmp / "sequences" / f"{slot:02d}"
            for sub in ("img_P2", "img_P3", "K_P2", "K_P3", "pc_npy_with_normal"):
                (seq_dir / sub).mkdir(parents=True)
            (tmp / "calib" / f"{slot:02d}").mkdir(parents=True)
            P = np.hstack([np.eye(3), np.zeros((3, 1))])
            Tr = np.eye(4)
            written: list[str] = []
            poses: list[np.ndarray] = []
            for key in keys:
                smp = release.sample(release.index_of(key))
                if smp.image is None:
                    raise ReleaseError(f"{release.url}: {key}: no image (open the release with images=True)")
                if not written:
                    Tr = np.asarray(smp.T_cam_lidar, dtype=np.float64)
                cloud = release.camera_cloud(key, radius_m)
                n_pts = len(cloud.points_cam)
                if n_pts < min_points:
                    summary.skipped.append((key, f"{n_pts} ALS points within {radius_m:g} m (< {min_points})"))
                else:
                    img, K2 = pinhole_image(smp, (int(crop[0]), int(crop[1])), layout.loader_scale, remaps)
                    data = cloud_array(cloud, Tr, normal_radius_m, normal_max_nn)
                    if not np.any(data[3]):
                        summary.zero_intensity_frames += 1
                    name = f"{len(written):06d}.npy"
                    np.save(seq_dir / "img_P2" / name, img)
                    np.save(seq_dir / "K_P2" / name, K2.astype(np.float32))
                    np.save(seq_dir / "pc_npy_with_normal" / name, data)
                    _link_or_copy(seq_dir / "img_P2" / name, seq_dir / "img_P3" / name)
                    _link_or_copy(seq_dir / "K_P2" / name, seq_dir / "K_P3" / name)
                    if not written:
                        P = np.hstack([K2, np.zeros((3, 1))])
                        summary.image_size[f"{slot:02d}"] = [img.shape[1], img.shape[0]]
                    written.append(key)
                    poses.append(np.asarray(smp.T_map_cam, dtype=np.float64))
                done += 1
                if progress is not None:
                    progress(done, total, key)
            (tmp / "calib" / f"{slot:02d}" / "calib.txt").write_text(_calib_text(P, Tr), encoding="utf-8")
            (seq_dir / "agloc_keys.txt").write_text("".join(f"{k}\n" for k in written), encoding="utf-8")
            (seq_dir / "agloc_T_map_cam.txt").write_text(
                "".join(" ".join(f"{v:.9f}" for v in T[:3, :4].ravel()) + "\n" for T in poses), encoding="utf-8")
            summary.slots[f"{slot:02d}"] = sorted(dict.fromkeys(k.rsplit("/", 1)[0] for k in written))
        skipped_keys = {k for k, _ in summary.skipped}
        for sp in frames:
            summary.frames[sp] = sum(1 for k in split_image_keys(release, sp) if k not in skipped_keys)
        _write_docs(tmp, release, layout, summary, crop, radius_m, normal_radius_m, normal_max_nn, min_points)
        if out.is_dir():
            out.rmdir()  # empty (checked above)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


def _write_docs(root: Path, release: _ReleaseLike, layout: LoaderLayout, s: ExportSummary, crop: tuple[int, ...],
                radius_m: float, normal_radius_m: float, normal_max_nn: int, min_points: int) -> None:
    """``agloc_export.json`` (machine-readable) and ``README.md`` (what each file holds)."""
    modes = {sp: SPLIT_MODES[sp] for sp in s.frames}
    manifest = {
        "format": layout.name, "repository": f"https://github.com/{layout.repository}", "commit": layout.commit,
        "loader_file": layout.loader_file,
        "also_read_by": [{"repository": f"https://github.com/{r}", "commit": c, "loader_file": f}
                         for r, c, f in layout.also_read_by],
        "release_version": release.version, "splits": {sp: {"loader_mode": m, "frames": s.frames[sp],
                                                            "sequences": [f"{n:02d}" for n in layout.modes[m]]}
                                                       for sp, m in modes.items()},
        "slots": s.slots, "image_size_wh": s.image_size,
        "parameters": {"radius_m": radius_m, "crop_hw": list(crop), "loader_scale": layout.loader_scale,
                       "normal_radius_m": normal_radius_m, "normal_max_nn": normal_max_nn, "min_points": min_points},
        "skipped": [{"key": k, "reason": r} for k, r in s.skipped], "zero_intensity_frames": s.zero_intensity_frames,
    }
    (root / "agloc_export.json").write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    split_lines = "\n".join(
        f"- `{sp}` ({s.frames[sp]} frames) → the loader's `{m}` mode, sequences "
        f"{', '.join(f'{n:02d}' for n in layout.modes[m])}" for sp, m in modes.items())
    slot_lines = "\n".join(f"- `{k}`: {', '.join(v) or '(empty)'}" for k, v in s.slots.items())
    also = "; ".join(f"{f} of https://github.com/{r} at {c[:7]}" for r, c, f in layout.also_read_by)
    h, w = int(crop[0] / layout.loader_scale), int(crop[1] / layout.loader_scale)
    text = f"""# agloc release {release.version}: export for {layout.repository}

This folder is an image/point-cloud export of agloc release {release.version} in the layout that
`{layout.loader_file}` of https://github.com/{layout.repository} at commit {layout.commit[:7]}
reads (also {also}). Point the loader's data path (`--data_path`, `opt.data_path`) here.

{split_lines}

Release sequences per loader sequence (`sequences/NN/agloc_keys.txt` lists each frame's key):

{slot_lines}

## Files the loader reads

- `calib/NN/calib.txt`: KITTI odometry text, lines `P0:`..`P3:` and `Tr:`, 12 numbers each
  (row-major 3x4). `Tr` maps the stored point-cloud frame into the camera (agloc's `T_cam_lidar` of
  the first release sequence in NN); `P0`..`P3` are `[K | 0]` of NN's first image (no translation:
  one camera). The loader uses only the translation of `P2`/`P3` and reads `K` per frame.
- `sequences/NN/img_P2/%06d.npy`: (H, W, 3) uint8 RGB, undistorted (the lens distortion of the
  release's JPEG removed) and enlarged where needed to at least {h} x {w} px: the loader halves it
  (`cv2.resize`, K x 0.5) and crops {crop[0]} x {crop[1]} (its `img_H`, `img_W`).
- `sequences/NN/K_P2/%06d.npy`: (3, 3) float32 pinhole intrinsics of that image, pixel centres at
  integer coordinates.
- `sequences/NN/pc_npy_with_normal/%06d.npy`: (7, N) float32; rows 0:3 x y z (metres, the frame
  `Tr` maps into the camera: `pc = Tr^-1 · X_cam`), row 3 intensity (ALS intensity / 65535), rows
  4:7 unit surface normals (PCA of up to {normal_max_nn} neighbours within {normal_radius_m:g} m, oriented to
  the map's up). The points are the release's ALS (0.5 m resolution) within {radius_m:g} m
  horizontally of the camera, all around it (the loader labels the ones in view itself).
- `sequences/NN/img_P3/`, `K_P3/`: hard links to the P2 files. The loader lists every frame once
  for each of KITTI's colour cameras, so each frame is drawn twice per epoch (with independent
  augmentation).

The loader's ground truth `P` is the inverse of its own random augmentation: the pose of the
camera in the augmented cloud. `camera x right, y down, z forward`; `T_a_b` maps points from b to a.

## Files only agloc writes (the loader does not look at them)

- `sequences/NN/agloc_keys.txt`: line i is the release key `city/sequence/NNNNNN` of frame i.
- `sequences/NN/agloc_T_map_cam.txt`: line i is frame i's camera pose `T_map_cam` in the city ENU
  map frame (12 numbers, row-major 3x4, as KITTI's `poses/NN.txt`). The stored cloud's frame sits at
  `T_map_pc = T_map_cam · Tr` in the map, so a method's estimate `T_cam_pc` (the pose the loader's
  `P` holds, for the unaugmented cloud) gives the camera in the map as `T_map_pc · T_cam_pc^-1`.
- `agloc_export.json`: format, repository, commit, loader file, parameters, counts, skipped frames.

Skipped: {len(s.skipped)} image(s) with fewer than {min_points} ALS points in the crop (listed in
`agloc_export.json`). Frames whose crop has no intensity at all: {s.zero_intensity_frames} (the
loader divides by the crop's largest intensity).
"""
    (root / "README.md").write_text(text, encoding="utf-8")
