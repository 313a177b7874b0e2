"""A reader of released datasets for method authors: images, calibration, poses, patches, splits.

``Release(path)`` opens a release folder (``agloc-X.Y.Z/``, or a publish target holding
``latest.json``) or ``s3://bucket/prefix``, and behaves like a sequence of ``Sample``: one per
released image, in the order of ``release.json``'s sequences and of each sequence's ``images/``::

    from agloc.dataset import Release

    rel = Release("releases/agloc-1.0.0")
    s = rel[0]                       # Sample: s.image (H, W, 3) uint8, s.K, s.T_map_cam, s.patch.points
    ev = rel.split("eval")           # queries, database, positives, exclusion window of the split
    q = rel.subset(ev.queries)       # the query images as their own dataset

``__len__`` and ``__getitem__`` are all a PyTorch ``DataLoader`` needs; patches differ in size, so
batch with ``collate_fn=list`` (or a ``transform`` that returns tensors of fixed size). agloc does
not depend on torch.

Only numpy, laspy (with lazrs for ``.laz``) and pillow are imported, plus boto3 for an S3 URL when it
is installed: the reader runs where the pipeline's heavy stack (Prefect, Open3D, GTSAM, pydantic,
scipy, pyproj) is not installed. The text files go through the strict parsers of
``agloc.io.release_files``, so a broken file is a ``ReleaseError`` naming the file and the line.

Frames (docs/release-format.md): the map frame is the city's ENU frame, whose WKT2 is
``Release.cities[city]["map_crs_wkt2"]``; ``T_a_b`` maps points from b into a; the camera frame is
x right, y down, z forward; ``T_map_cam = T_map_lidar · T_cam_lidar⁻¹``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agloc.errors import ReleaseError
from agloc.io import release_files as rf

if TYPE_CHECKING:
    from agloc.types import JsonObject

__all__ = ["CameraCloud", "ItemCloud", "Release", "Sample", "SequenceInfo", "SplitView"]

_MANIFEST_LINE = re.compile(r"^([0-9a-f]{64}) [ *](.+)$")
_MAX_JSON_BYTES = 16 * 1024 * 1024
_PATCH_CACHE = 8
_CELL_CACHE = 16
MAP_DIR = "map"


def _inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


@dataclass
class Sample:
    """One released image with everything paired with it.

    image: (H, W, 3) uint8 RGB, lens distortion kept (None when opened with ``images=False``).
    K: (3, 3) intrinsics at the release resolution; distortion: (5,) plumb_bob k1 k2 p1 p2 k3.
    T_map_cam, T_map_lidar: (4, 4) camera and LiDAR poses in the map (city ENU) frame, metres.
    T_cam_lidar: (4, 4) LiDAR -> camera. sigma: (2,) 1-sigma position (m) and rotation (deg) of the
    pose, or None. gnss_prior: (3,) the noisy GNSS position (map frame), or None.
    patch: the paired ALS patch (points (N, 3) map frame, classification, intensity, return numbers),
    or None with ``patches=False``; patch_center: (3,) its centre from ``patch_index.txt``.
    split: the sequence's benchmark split (``train`` or ``eval``); role: ``query`` or ``database``
    in that split's ``splits/`` files, or None where the release has none.
    """

    key: str
    city: str
    sequence: str
    index: int
    image_name: str
    stamp: float
    image: np.ndarray | None
    width: int
    height: int
    K: np.ndarray
    distortion_model: str
    distortion: np.ndarray
    T_map_cam: np.ndarray
    T_map_lidar: np.ndarray
    T_cam_lidar: np.ndarray
    sigma: np.ndarray | None
    gnss_prior: np.ndarray | None
    patch_name: str
    patch_center: np.ndarray
    patch: rf.PatchPoints | None
    split: str
    role: str | None

    def to_dict(self) -> JsonObject:
        """The fields as a dict (the patch's arrays flattened to ``patch_points`` etc.)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "patch"}
        if self.patch is not None:
            d.update(patch_points=self.patch.points, patch_classification=self.patch.classification,
                     patch_intensity=self.patch.intensity, patch_return_number=self.patch.return_number,
                     patch_number_of_returns=self.patch.number_of_returns)
        return d

    def undistorted_image(self, K_new: np.ndarray | None = None) -> np.ndarray:
        """The image as an ideal pinhole camera with ``K_new`` (default ``K``) sees it (agloc.io.undistort)."""
        from agloc.io.undistort import undistort_image

        if self.image is None:
            raise ReleaseError(f"{self.key}: opened with images=False; there is no image to undistort")
        return undistort_image(self.image, self.K, self.distortion, self.distortion_model, K_new)

    def undistort_pixels(self, uv: np.ndarray, K_new: np.ndarray | None = None) -> np.ndarray:
        """(N, 2) pixels of ``image`` -> (N, 2) pixels of ``undistorted_image(K_new)``."""
        from agloc.io.undistort import undistort_pixels

        return undistort_pixels(uv, self.K, self.distortion, self.distortion_model, K_new)


@dataclass
class SequenceInfo:
    """A released sequence: ``city/sequence`` and its arrays, one row per image."""

    city: str
    name: str
    split: str
    images: list[str]
    stamps: np.ndarray
    T_map_lidar: np.ndarray
    T_map_cam: np.ndarray
    calibration: rf.Calibration
    patches: list[rf.PatchIndexRow]
    sigmas: np.ndarray | None
    gnss_prior: np.ndarray | None
    flagged: np.ndarray | None = None
    """(K,) bool from ``quality.txt``: the image's sigma is above the release's accuracy bar (None:
    a release without the file)."""
    in_spans: list[list[str]] | None = None
    """Per image, the kinds of the degraded spans it lies in (``imu_gap``, ``lidar_gap``,
    ``gnss_outage``, ``rejected_submap``); the spans themselves are in ``spans.json``."""

    @property
    def path(self) -> str:
        return f"{self.city}/{self.name}"

    def __len__(self) -> int:
        return len(self.images)


@dataclass
class SplitView:
    """Global localization split ``name``: queries, database, positives (``splits/<name>/``).

    query_positions, database_positions: (Q, 3), (D, 3) metres, map frame; query_stamps,
    database_stamps: (Q,), (D,) seconds. positives: database keys within ``positive_radius_m`` of
    each query, outside its exclusion window (``excluded``).
    """

    name: str
    queries: list[str]
    query_positions: np.ndarray
    query_stamps: np.ndarray
    database: list[str]
    database_positions: np.ndarray
    database_stamps: np.ndarray
    positives: dict[str, list[str]]
    positive_radius_m: float = float("nan")
    negative_radius_m: float = float("nan")
    exclusion_window_s: float = 0.0
    _qi: dict[str, int] = field(default_factory=dict, repr=False)

    def excluded(self, query: str) -> list[str]:
        """Database keys of the query's own sequence within ``exclusion_window_s`` of it: neither
        positives nor scored, so a ranking should leave them out (the benchmark skips them)."""
        if not self._qi:
            self._qi.update({k: i for i, k in enumerate(self.queries)})
        if query not in self._qi:
            raise ReleaseError(f"{query!r} is not a query of the {self.name!r} split")
        if self.exclusion_window_s <= 0:
            return []
        seq, t = query.rsplit("/", 1)[0], float(self.query_stamps[self._qi[query]])
        return [d for d, td in zip(self.database, self.database_stamps, strict=True)
                if d.rsplit("/", 1)[0] == seq and abs(float(td) - t) <= self.exclusion_window_s]


@dataclass
class ItemCloud:
    """A database item of the city map and its point cloud (``Release.item_cloud``).

    position: (3,) the item's place, map frame, metres (a lattice square's centre at camera height
    above its ground). points: (N, 3) float64, map frame: the city map's ALS within ``radius_m``
    (horizontally) of the position; classification (N,) uint8, intensity (N,) uint16,
    return_number / number_of_returns (N,) uint8 as in the source tiles.
    """

    key: str
    city: str
    position: np.ndarray
    radius_m: float
    points: np.ndarray
    classification: np.ndarray
    intensity: np.ndarray
    return_number: np.ndarray
    number_of_returns: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass
class CameraCloud:
    """The ALS around one released camera (``Release.camera_cloud``), the input of I2P methods.

    points_map: (N, 3) float64, map frame: the city map's ALS within ``radius_m`` (horizontally) of
    the camera centre; points_cam: (N, 3) the same points in the camera frame (x right, y down, z
    forward), ``T_cam_map · p``. in_image: (N,) bool, in front of the camera (z > 0.1 m) and
    projecting inside the image through K and the lens distortion. K (3, 3), distortion (5,),
    width, height: the released image's calibration; T_map_cam (4, 4) the ground-truth pose.
    """

    key: str
    radius_m: float
    T_map_cam: np.ndarray
    K: np.ndarray
    distortion: np.ndarray
    width: int
    height: int
    points_map: np.ndarray
    points_cam: np.ndarray
    in_image: np.ndarray
    classification: np.ndarray
    intensity: np.ndarray

    def __len__(self) -> int:
        return int(self.points_map.shape[0])


def _project(points_cam: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of camera-frame points through plumb_bob (k1 k2 p1 p2 k3); z must be > 0."""
    z = points_cam[:, 2]
    x, y = points_cam[:, 0] / z, points_cam[:, 1] / z
    k1, k2, p1, p2, k3 = (float(v) for v in dist)
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.column_stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]])


class _Local:
    """Files of a release folder."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.url = str(root)

    def path(self, rel: str) -> Path:
        return self.root / rel

    def exists(self, rel: str) -> bool:
        return (self.root / rel).is_file()


class _S3:
    """Objects of a published release, fetched on first use into a cache folder and checked
    against the release's manifest (the manifest is the authority, as for ``agloc verify``)."""

    def __init__(self, url: str, cache_dir: Path | None, endpoint_url: str | None) -> None:
        try:
            import boto3
        except ImportError:
            raise ReleaseError(f"{url}: reading a release from S3 needs boto3 (pip install boto3), or download "
                               "it first and open the folder") from None
        m = re.match(r"^s3://([a-z0-9][a-z0-9.-]{1,61}[a-z0-9])(?:/(.*))?$", url)
        if not m:
            raise ReleaseError(f"{url}: not an s3://bucket/prefix URL")
        self.bucket = m.group(1)
        self.prefix = (m.group(2) or "").strip("/")
        self.client = boto3.client("s3", endpoint_url=endpoint_url)
        if cache_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="agloc-release-")
            cache_dir = Path(self._tmp.name)
        self.root = Path(cache_dir)
        if self._get("release.json") is None:
            latest = self._get("latest.json")
            if latest is None:
                raise ReleaseError(f"{url}: neither release.json nor latest.json there")
            version = rf.pointer_version(latest, f"{url}/latest.json")
            self.prefix = f"{self.prefix}/agloc-{version}".strip("/")
        self.url = f"s3://{self.bucket}/{self.prefix}"
        manifest = self._get("MANIFEST.sha256")
        if manifest is None:
            raise ReleaseError(f"{self.url}: MANIFEST.sha256 is missing")
        self.hashes = _parse_manifest(manifest, f"{self.url}/MANIFEST.sha256")

    def _get(self, rel: str) -> bytes | None:
        key = f"{self.prefix}/{rel}".lstrip("/")
        try:
            return bytes(self.client.get_object(Bucket=self.bucket, Key=key)["Body"].read())
        except Exception as exc:  # botocore raises ClientError for a missing key, others for the network
            code = getattr(exc, "response", {}).get("Error", {}).get("Code")
            if code in ("NoSuchKey", "404", "NotFound"):
                return None
            raise ReleaseError(f"s3://{self.bucket}/{key}: cannot read: {type(exc).__name__}") from None

    def exists(self, rel: str) -> bool:
        return rel in self.hashes or rel == "release.json"

    def path(self, rel: str) -> Path:
        local = self.root / rel
        if local.is_file():
            return local
        if rel != "release.json" and rel not in self.hashes:
            raise ReleaseError(f"{self.url}/{rel}: not in the release's manifest")
        data = self._get(rel)
        if data is None:
            raise ReleaseError(f"{self.url}/{rel}: listed in the manifest but missing")
        if rel in self.hashes and hashlib.sha256(data).hexdigest() != self.hashes[rel]:
            raise ReleaseError(f"{self.url}/{rel}: sha256 does not match the manifest (object altered)")
        rf.write_bytes_atomic(local, data)
        return local


def _parse_manifest(data: bytes, where: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for i, line in enumerate(data.decode("utf-8", errors="replace").splitlines(), start=1):
        m = _MANIFEST_LINE.match(line)
        if not m:
            raise ReleaseError(f"{where}:{i}: not a sha256sum line")
        rel = m.group(2)
        if not all(rf.SAFE_NAME.match(p) for p in rel.split("/")):
            raise ReleaseError(f"{where}:{i}: path {rel[:80]!r} is not a plain relative path; refused")
        out[rel] = m.group(1)
    return out


def _stem(image: str) -> str:
    return image[:-4] if image.endswith(".jpg") else image


def _name(value: Any, what: str, where: str) -> str:
    if not isinstance(value, str) or not rf.SAFE_NAME.match(value):
        raise ReleaseError(f"{where}: {what} {str(value)[:60]!r} is not a plain name")
    return value


class Release:
    """A released dataset as a sequence of ``Sample`` (see the module docstring).

    target: a release folder, a folder holding ``latest.json``, or ``s3://bucket/prefix``.
    images / patches: False skips decoding the JPEGs / reading the LAS patches (poses only).
    transform: applied to each ``Sample`` before ``__getitem__`` returns it.
    sequences: ``city/sequence`` paths to keep (default: all). cache_dir: where S3 objects land
    (default: a temporary folder). endpoint_url: an S3-compatible endpoint.
    """

    def __init__(self, target: str | os.PathLike[str], *, images: bool = True, patches: bool = True,
                 transform: Callable[[Sample], Any] | None = None, sequences: Sequence[str] | None = None,
                 cache_dir: str | os.PathLike[str] | None = None, endpoint_url: str | None = None) -> None:
        t = str(target)
        if t.startswith("s3://"):
            self._src: _Local | _S3 = _S3(t, Path(cache_dir) if cache_dir else None, endpoint_url)
        else:
            root = Path(t)
            if not (root / "release.json").is_file() and (root / "latest.json").is_file():
                root = root / f"agloc-{rf.pointer_version((root / 'latest.json').read_bytes(), str(root / 'latest.json'))}"
            if not (root / "release.json").is_file():
                raise ReleaseError(f"{root}: no release.json; not a release folder (or an unfinished publish)")
            self._src = _Local(root)
        self.url = self._src.url
        self.load_images, self.load_patches, self.transform = images, patches, transform
        where = f"{self.url}/release.json"
        doc = rf.load_release_json(self._src.path("release.json").read_bytes(), where)
        self.meta: JsonObject = doc
        self.version: str = str(doc.get("version"))
        self.cities: dict[str, JsonObject] = {}
        for c in doc.get("cities") or []:
            name = _name(c.get("name"), "city", where)
            cfg = c.get("config") or {}
            self.cities[name] = {"map_crs_wkt2": c.get("map_crs_wkt2"), "enu_origin": cfg.get("enu_origin"),
                                 "crs": cfg.get("crs")}
        wanted = set(sequences) if sequences is not None else None
        self.sequences: list[SequenceInfo] = []
        for s in doc.get("sequences") or []:
            city, seq = _name(s.get("city"), "city", where), _name(s.get("sequence"), "sequence", where)
            if wanted is not None and f"{city}/{seq}" not in wanted:
                continue
            self.sequences.append(self._load_sequence(city, seq, str(s.get("split", ""))))
        if wanted is not None and len(self.sequences) != len(wanted):
            missing = sorted(wanted - {s.path for s in self.sequences})
            raise ReleaseError(f"{self.url}: no sequence {', '.join(missing)} in this release")
        self._index: list[tuple[int, int]] = [(si, i) for si, s in enumerate(self.sequences) for i in range(len(s))]
        self._keys: dict[str, int] = {}
        for n, (si, i) in enumerate(self._index):
            s = self.sequences[si]
            self._keys[rf.item_key(s.city, s.name, s.images[i])] = n
        self._roles: dict[str, str] = {}
        self._splits: dict[str, SplitView] = {}
        self._image_split: dict[str, str] = {}
        for name in self.split_names():
            view = self.split(name)
            self._roles.update({k: "query" for k in view.queries})
            self._roles.update({k: "database" for k in view.database})
            if self._src.exists(f"splits/{name}/images.txt"):
                self._image_split.update({k: name for k, _ in rf.read_key_lists(
                    self._src.path(f"splits/{name}/images.txt"))})
        self._patches: OrderedDict[str, rf.PatchPoints] = OrderedDict()
        self._cells: OrderedDict[str, rf.PatchPoints] = OrderedDict()
        self._maps: dict[str, tuple[JsonObject, dict[str, int], np.ndarray]] = {}

    # -- loading ---------------------------------------------------------------------------
    def _load_sequence(self, city: str, seq: str, split: str) -> SequenceInfo:
        base = f"{city}/{seq}"
        p = self._src.path
        poses = rf.read_poses(p(f"{base}/poses.txt"))
        stamps = rf.read_times(p(f"{base}/times.txt"))
        rows = rf.read_patch_index(p(f"{base}/patch_index.txt"))
        p(f"{base}/calib/T_cam_lidar.txt")  # fetched (from S3) before read_calibration opens the folder
        calib = rf.read_calibration(p(f"{base}/calib/intrinsics.txt").parent)
        sig = rf.read_poses_sigma(p(f"{base}/poses_sigma.txt")) if self._src.exists(f"{base}/poses_sigma.txt") else None
        gnss = rf.read_positions(p(f"{base}/gnss_prior.txt")) if self._src.exists(f"{base}/gnss_prior.txt") else None
        n = len(rows)
        for what, arr in (("poses.txt", poses), ("times.txt", stamps), ("poses_sigma.txt", sig),
                          ("gnss_prior.txt", gnss)):
            if arr is not None and len(arr) != n:
                raise ReleaseError(f"{self.url}/{base}/{what}: {len(arr)} lines for {n} images in patch_index.txt")
        flagged, in_spans = (rf.read_quality(p(f"{base}/quality.txt")) if self._src.exists(f"{base}/quality.txt")
                             else (None, None))
        if flagged is not None and len(flagged) != n:
            raise ReleaseError(f"{self.url}/{base}/quality.txt: {len(flagged)} lines for {n} images in patch_index.txt")
        T_lidar_cam = _inv(calib.T_cam_lidar)
        return SequenceInfo(city, seq, split, [r.image for r in rows], stamps, poses, poses @ T_lidar_cam, calib,
                            rows, sig, gnss, flagged, in_spans)

    def _patch(self, seq: SequenceInfo, name: str) -> rf.PatchPoints:
        # consecutive images share a patch: keep the last few
        return self._read_cached(self._patches, f"{seq.path}/als_patches/{name}", _PATCH_CACHE)

    def _read_cached(self, cache: OrderedDict[str, rf.PatchPoints], key: str, keep: int) -> rf.PatchPoints:
        """The patch or cell file ``key``, from ``cache`` (the ``keep`` last used) or read into it."""
        hit = cache.get(key)
        if hit is not None:
            cache.move_to_end(key)
            return hit
        pp = rf.read_patch_points(self._src.path(key))
        cache[key] = pp
        if len(cache) > keep:
            cache.popitem(last=False)
        return pp

    def _image(self, seq: SequenceInfo, name: str) -> np.ndarray:
        from PIL import Image

        path = self._src.path(f"{seq.path}/images/{name}")
        try:
            with Image.open(path) as im:
                return np.asarray(im.convert("RGB"))
        except OSError as exc:
            raise ReleaseError(f"{path}: does not open as an image: {exc}") from None

    # -- sequence protocol -----------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._index)

    def sample(self, n: int, *, image: bool | None = None, patch: bool | None = None) -> Sample:
        """The ``Sample`` of item ``n`` (no ``transform``); image / patch: decode them (default: as opened)."""
        load_image = self.load_images if image is None else image
        load_patch = self.load_patches if patch is None else patch
        if not -len(self) <= n < len(self):
            raise IndexError(f"item {n} of a release with {len(self)} images")
        si, i = self._index[n]
        s = self.sequences[si]
        c, row = s.calibration, s.patches[i]
        return Sample(
            key=rf.item_key(s.city, s.name, s.images[i]), city=s.city, sequence=s.name, index=i,
            image_name=s.images[i], stamp=float(s.stamps[i]),
            image=self._image(s, s.images[i]) if load_image else None,
            width=c.width, height=c.height, K=c.K.copy(), distortion_model=c.distortion_model,
            distortion=c.distortion.copy(), T_map_cam=s.T_map_cam[i].copy(), T_map_lidar=s.T_map_lidar[i].copy(),
            T_cam_lidar=c.T_cam_lidar.copy(), sigma=None if s.sigmas is None else s.sigmas[i].copy(),
            gnss_prior=None if s.gnss_prior is None else s.gnss_prior[i].copy(), patch_name=row.patch,
            patch_center=np.asarray(row.center, dtype=np.float64),
            patch=self._patch(s, row.patch) if load_patch else None,
            split=self._image_split.get(rf.item_key(s.city, s.name, s.images[i]), s.split),
            role=self._roles.get(rf.item_key(s.city, s.name, s.images[i])))

    def __getitem__(self, n: int) -> Any:
        smp = self.sample(int(n))
        return self.transform(smp) if self.transform is not None else smp

    def __iter__(self) -> Iterator[Any]:
        for n in range(len(self)):
            yield self[n]

    def index_of(self, key: str) -> int:
        """The item number of ``city/sequence/NNNNNN``."""
        try:
            return self._keys[key]
        except KeyError:
            raise ReleaseError(f"{self.url}: no image {key!r} in this release") from None

    def keys(self) -> list[str]:
        """Item keys ``city/sequence/NNNNNN`` in item order."""
        return list(self._keys)

    def subset(self, keys: Sequence[str]) -> ReleaseSubset:
        """The items of ``keys`` (e.g. a split's queries) as a dataset of their own."""
        return ReleaseSubset(self, [self.index_of(k) for k in keys])

    # -- the city map ----------------------------------------------------------------------
    def _map(self, city: str) -> tuple[JsonObject, dict[str, int], np.ndarray]:
        """(map.json, item key -> row, (M, 3) item positions) of a city's map (agloc.release.citymap)."""
        if city in self._maps:
            return self._maps[city]
        base = f"{city}/{MAP_DIR}"
        if city not in self.cities or not self._src.exists(f"{base}/map.json"):
            raise ReleaseError(f"{self.url}: no city map {base}/ (a release built before the map-database "
                               "benchmark has none; its database items are images)")
        raw = self._src.path(f"{base}/map.json").read_bytes()
        if len(raw) > _MAX_JSON_BYTES:
            raise ReleaseError(f"{self.url}/{base}/map.json: larger than {_MAX_JSON_BYTES} bytes")
        try:
            doc = json.loads(raw.decode("utf-8"))
            float(doc["cell_m"]), float(doc["item_radius_m"]), float(doc["camera_radius_m"])
            cells = [str(c) for c in doc["cells"]]
        except (UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
            raise ReleaseError(f"{self.url}/{base}/map.json: missing or invalid ({exc})") from None
        for c in cells:
            _name(c.rsplit(".", 1)[0], "map cell", f"{self.url}/{base}/map.json")
        keys, pos = rf.read_keyed_positions(self._src.path(f"{base}/items.txt"))
        doc["cells"] = cells
        self._maps[city] = (doc, {k: i for i, k in enumerate(keys)}, pos)
        return self._maps[city]

    def map_items(self, city: str) -> tuple[list[str], np.ndarray]:
        """(keys ``city/map/NNNNNN``, (M, 3) positions in the map frame) of a city map's items."""
        _, rows, pos = self._map(city)
        return list(rows), pos.copy()

    def _cell(self, city: str, name: str) -> rf.PatchPoints:
        # neighbouring items share cells: keep the last few
        return self._read_cached(self._cells, f"{city}/{MAP_DIR}/cells/{name}", _CELL_CACHE)

    def map_points(self, city: str, center_xy: Sequence[float] | np.ndarray, radius_m: float) -> rf.PatchPoints:
        """The city map's ALS within ``radius_m`` (horizontally) of ``center_xy`` (map frame, metres)."""
        doc, _, _ = self._map(city)
        if not (np.isfinite(radius_m) and radius_m > 0):
            raise ReleaseError(f"a crop radius must be a positive number of metres, got {radius_m}")
        cx, cy = float(center_xy[0]), float(center_xy[1])
        s = float(doc["cell_m"])
        have = set(doc["cells"])
        fmt = str(doc.get("cell_format", "las"))
        parts: list[rf.PatchPoints] = []
        for i in range(int(np.floor((cx - radius_m) / s)), int(np.floor((cx + radius_m) / s)) + 1):
            for j in range(int(np.floor((cy - radius_m) / s)), int(np.floor((cy + radius_m) / s)) + 1):
                name = f"cell_{i}_{j}.{fmt}"
                if name in have:
                    parts.append(self._cell(city, name))
        if not parts:
            z8, z16 = np.zeros(0, np.uint8), np.zeros(0, np.uint16)
            return rf.PatchPoints(np.zeros((0, 3)), z8, z16, z8, z8.copy())
        pts = np.vstack([p.points for p in parts])
        m = (pts[:, 0] - cx) ** 2 + (pts[:, 1] - cy) ** 2 <= radius_m * radius_m
        cat = {f: np.concatenate([getattr(p, f) for p in parts])[m]
               for f in ("classification", "intensity", "return_number", "number_of_returns")}
        return rf.PatchPoints(pts[m], cat["classification"], cat["intensity"], cat["return_number"],
                              cat["number_of_returns"], parts[0].crs_wkt)

    def item_cloud(self, key: str) -> ItemCloud:
        """The point cloud of database item ``city/map/NNNNNN``: the map's ALS within the release's
        ``item_radius_m`` of the item (one rule for every item; nothing is stored per item)."""
        city = key.split("/", 1)[0]
        doc, rows, pos = self._map(city)
        if key not in rows:
            raise ReleaseError(f"{self.url}: no map item {key!r} (items are {city}/map/NNNNNN of {city}/map/items.txt)")
        p = pos[rows[key]]
        r = float(doc["item_radius_m"])
        pp = self.map_points(city, p[:2], r)
        return ItemCloud(key, city, p.copy(), r, pp.points, pp.classification, pp.intensity, pp.return_number,
                         pp.number_of_returns)

    def camera_cloud(self, key: str, radius_m: float = 50.0) -> CameraCloud:
        """The ALS within ``radius_m`` (horizontally) of released image ``key``'s camera, in the map and
        in the camera frame, with the points that project into the image marked (fine localization).

        The map covers ``camera_radius_m`` (map.json) around every image; a larger radius is refused.
        """
        smp = self.sample_meta(key)
        doc, _, _ = self._map(smp.city)
        if radius_m > float(doc["camera_radius_m"]) + 1e-9:
            raise ReleaseError(f"camera_cloud: radius {radius_m} m is larger than the {doc['camera_radius_m']} m the "
                               f"city map of {smp.city} covers around every image")
        T = smp.T_map_cam
        pp = self.map_points(smp.city, T[:2, 3], radius_m)
        T_cam_map = _inv(T)
        pc = pp.points @ T_cam_map[:3, :3].T + T_cam_map[:3, 3]
        vis = pc[:, 2] > 0.1
        if vis.any():
            uv = _project(pc[vis], smp.K, smp.distortion)
            inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < smp.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < smp.height - 0.5)
            vis[np.nonzero(vis)[0][~inside]] = False
        return CameraCloud(key, float(radius_m), T.copy(), smp.K, smp.distortion, smp.width, smp.height, pp.points, pc,
                           vis, pp.classification, pp.intensity)

    def sample_meta(self, key: str) -> Sample:
        """The ``Sample`` of image ``key`` without its image or patch (poses and calibration only)."""
        return self.sample(self.index_of(key), image=False, patch=False)

    # -- splits ----------------------------------------------------------------------------
    def split_names(self) -> list[str]:
        """The benchmark splits this release has (``train``, ``val``, ``test``; ``eval`` in older releases)."""
        return [n for n in ("train", "val", "test", "eval") if self._src.exists(f"splits/{n}/queries.txt")]

    def split(self, name: str) -> SplitView:
        """Queries (image keys), database (map item keys; image keys in older releases) and positives of
        ``splits/<name>/``."""
        if name in self._splits:
            return self._splits[name]
        if not self._src.exists(f"splits/{name}/queries.txt"):
            raise ReleaseError(f"{self.url}: no splits/{name}/ (the release has no {name!r} split)")
        qk, qp = rf.read_keyed_positions(self._src.path(f"splits/{name}/queries.txt"))
        dk, dp = rf.read_keyed_positions(self._src.path(f"splits/{name}/database.txt"))
        pos = dict(rf.read_key_lists(self._src.path(f"splits/{name}/positives.txt")))
        params = (self.meta.get("splits") or {})
        view = SplitView(name, qk, qp, self._stamps(qk), dk, dp, self._stamps(dk), pos,
                         float(params.get("positive_radius_m", float("nan"))),
                         float(params.get("negative_radius_m", float("nan"))),
                         float(params.get("exclusion_window_s", 0.0)))
        self._splits[name] = view
        return view


    def _stamps(self, keys: Sequence[str]) -> np.ndarray:
        """Image stamps of item keys (sequences not opened are read from their times.txt)."""
        stamps: dict[str, dict[str, float]] = {
            s.path: dict(zip((_stem(n) for n in s.images), s.stamps.tolist(), strict=True)) for s in self.sequences}
        out = np.empty(len(keys))
        for i, k in enumerate(keys):
            seq, stem = k.rsplit("/", 1)
            if seq.endswith(f"/{MAP_DIR}"):  # a map item has no time: never in an exclusion window
                out[i] = np.nan
                continue
            if seq not in stamps:
                rows = rf.read_patch_index(self._src.path(f"{seq}/patch_index.txt"))
                t = rf.read_times(self._src.path(f"{seq}/times.txt"))
                if len(rows) != len(t):
                    raise ReleaseError(f"{self.url}/{seq}/times.txt: {len(t)} lines for {len(rows)} images")
                stamps[seq] = dict(zip((_stem(r.image) for r in rows), t.tolist(), strict=True))
            if stem not in stamps[seq]:
                raise ReleaseError(f"{self.url}/{seq}: split key {k!r} names no image of the sequence")
            out[i] = stamps[seq][stem]
        return out


class ReleaseSubset:
    """Some items of a ``Release`` (``Release.subset``), with the same ``__len__``/``__getitem__``."""

    def __init__(self, release: Release, indices: list[int]) -> None:
        self.release = release
        self.indices = indices

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, n: int) -> Any:
        return self.release[self.indices[n]]

    def __iter__(self) -> Iterator[Any]:
        for n in range(len(self)):
            yield self[n]
