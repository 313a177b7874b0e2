"""Dataset-level release files and their verification.

``write_release`` adds to a packaged tree: ``README.md`` (the datasheet), ``CHANGELOG.md``, a STAC
catalog under ``stac/`` (a collection per city, an item per sequence with the projection and
point-cloud extensions), ``MANIFEST.sha256`` (``sha256sum`` format, every file but itself and
``release.json``) and, last, ``release.json`` (version, creation time, the city configs and their
hashes, the inputs and their hashes, counts, accuracy, and the manifest's own hash). Only
``release.json`` carries a timestamp, so the same inputs and version give the same manifest.

``verify_release`` treats the tree as untrusted: manifest paths with ``..``, absolute paths, drive
letters or odd characters, a file listed twice, or a symlink anywhere in the tree are refused with
a ``SecurityError`` before any file is opened, so nothing outside the release is read.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import stat
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agloc.config import CityConfig
from agloc.errors import ReleaseError, SecurityError
from agloc.io import release_files as rf
from agloc.io.digest import sha256_regular_file as sha256_file
from agloc.release.package import SequenceSummary
from agloc.types import JsonObject

if TYPE_CHECKING:
    from agloc.als.tiles import TileEntry

log = logging.getLogger(__name__)

MANIFEST = "MANIFEST.sha256"
RELEASE_JSON = "release.json"
FORMAT_VERSION = 1
MAX_MANIFEST_BYTES = 64 * 1024 * 1024
_MANIFEST_LINE = re.compile(r"^([0-9a-f]{64}) [ *](.+)$")
_COMPONENT = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$")
_HASH_CHUNK = 1 << 20


# ----------------------------------------------------------------------------------------------
# Credentials never reach release.json

_SECRET_KEY = re.compile(r"(secret|passw|token|credential|access[_-]?key|api[_-]?key|private[_-]?key|"
                         r"session|signature|auth)", re.IGNORECASE)
REDACTED = "***"  # the mask agloc.redact uses, so one marker means "removed" everywhere


def redact_text(text: str, extra: Sequence[str] = ()) -> str:
    """``text`` through ``agloc.redact.redact`` (key ids, secrets, URL user-info, signed queries), plus ``extra``."""
    from agloc.redact import redact

    return redact(text, tuple(extra))


def scrub(obj: Any) -> Any:
    """A JSON-able copy of ``obj`` with credential-named keys and credential-looking strings redacted."""
    if isinstance(obj, dict):
        return {str(k): (REDACTED if _SECRET_KEY.search(str(k)) and v not in (None, "", [], {})
                         else scrub(v)) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [scrub(v) for v in obj]
    if isinstance(obj, str):
        return redact_text(obj)
    return obj


# ----------------------------------------------------------------------------------------------
# Manifest


def check_relpath(rel: str, where: str, *, manifest_entry: bool = True) -> str:
    """A manifest path must stay inside the release: relative, ``/``-separated, plain components.

    ``manifest_entry``: also refuse the two files a manifest never lists (itself, release.json).
    """
    if "\x00" in rel or any(ord(c) < 32 for c in rel):
        raise SecurityError(f"{where}: path {rel[:80]!r} holds a control or NUL character; refused")
    if rel.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", rel):
        raise SecurityError(f"{where}: path {rel[:80]!r} is absolute; manifest paths are relative to the "
                            "release; refused")
    if "\\" in rel:
        raise SecurityError(f"{where}: path {rel[:80]!r} uses a backslash; manifest paths use '/'; refused")
    parts = rel.split("/")
    if any(p == ".." for p in parts):
        raise SecurityError(f"{where}: path {rel[:80]!r} climbs out with '..'; refused")
    for p in parts:
        if not _COMPONENT.match(p):
            raise SecurityError(f"{where}: path {rel[:80]!r} has component {p[:40]!r} that is not a plain name "
                                "(letters, digits, _ . -, not starting with '.'); refused")
    if manifest_entry and rel in (MANIFEST, RELEASE_JSON):
        raise SecurityError(f"{where}: the manifest may not list {rel}")
    return rel


def parse_manifest(data: bytes, where: str = MANIFEST) -> list[tuple[str, str]]:
    """(sha256 hex, relative path) per line of a ``sha256sum`` file; hostile paths raise SecurityError."""
    if len(data) > MAX_MANIFEST_BYTES:
        raise SecurityError(f"{where}: {len(data)} bytes exceeds the {MAX_MANIFEST_BYTES}-byte manifest limit")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ReleaseError(f"{where}: not UTF-8 text") from None
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    out = []
    seen: dict[str, int] = {}
    for i, line in enumerate(lines, start=1):
        m = _MANIFEST_LINE.match(line)
        if not m:
            raise ReleaseError(f"{where}:{i}: not a sha256sum line ('<64 hex digits>  <path>')")
        rel = check_relpath(m.group(2), f"{where}:{i}")
        folded = rel.lower()  # two names differing in case only collide on macOS and Windows
        if folded in seen:
            raise SecurityError(f"{where}:{i}: {rel!r} is listed twice (first on line {seen[folded]}); refused")
        seen[folded] = i
        out.append((m.group(1), rel))
    return out


def _walk(root: Path) -> Iterator[tuple[str, os.stat_result]]:
    """(relative posix path, lstat) of every entry below ``root``; symlinks and special files refused."""
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in sorted(dirnames + filenames):
            p = Path(dirpath) / name
            st = os.lstat(p)
            rel = p.relative_to(root).as_posix()
            if stat.S_ISLNK(st.st_mode):
                raise SecurityError(f"{root}: {rel} is a symlink (to {os.readlink(p)!r}); a release holds no "
                                    "links, since one could point outside it; refused")
            if stat.S_ISDIR(st.st_mode):
                continue
            if not stat.S_ISREG(st.st_mode):
                raise SecurityError(f"{root}: {rel} is not a regular file; refused")
            yield rel, st
        dirnames.sort()


_HASH_THREADS = 2  # files hashed at once: reading and hashlib leave the interpreter lock off

def _hash_files(paths: Sequence[Path]) -> list[tuple[str, int]]:
    """(sha256, size) of each regular file (``sha256_regular_file``), in order, a few at a time."""
    if len(paths) < 2 * _HASH_THREADS:
        return [sha256_file(p) for p in paths]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=_HASH_THREADS, thread_name_prefix="agloc-sha256") as pool:
        return list(pool.map(sha256_file, paths))


def build_manifest(release_dir: Path) -> bytes:
    """``MANIFEST.sha256`` bytes of every file but the manifest and ``release.json``, sorted by path."""
    files = []
    for rel, _ in sorted(_walk(release_dir)):
        if rel in (MANIFEST, RELEASE_JSON):
            continue
        check_relpath(rel, str(release_dir))
        files.append(rel)
    digests = _hash_files([release_dir / rel for rel in files])
    return "".join(f"{digest}  {rel}\n" for rel, (digest, _) in zip(files, digests, strict=True)).encode("utf-8")


# ----------------------------------------------------------------------------------------------
# Writing


def _canonical_sha256(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


UNKNOWN_LICENSE = "unknown"


def with_provenance(inputs: Sequence[JsonObject], cities: Sequence[CityConfig]) -> list[JsonObject]:
    """``inputs`` with ``source`` and ``license`` on every entry, from the city files where missing.

    A tile (``kind: tile``) takes its city's ``als.source`` / ``als.license``, a bag (``kind: bag``)
    its sequence's ``source`` / ``license``; the city is the entry's ``city`` (or the only city).
    What a caller already set wins; what nobody knows stays ``unknown`` (never guessed).
    """
    by_name = {c.name: c for c in cities}
    out = []
    for entry in inputs:
        e = dict(entry)
        city = by_name.get(str(e.get("city"))) or (cities[0] if len(cities) == 1 else None)
        src: str | None = None
        lic = UNKNOWN_LICENSE
        if city is not None and e.get("kind") == "tile":
            src, lic = city.als.source, city.als.license.id
        elif city is not None and e.get("kind") == "bag":
            seq = next((s for s in city.sequences if s.name == e.get("sequence")), None)
            if seq is not None:
                src, lic = seq.source, seq.license.id
        e.setdefault("source", src)
        e.setdefault("license", lic)
        out.append(e)
    return out


def release_provenance(cities: Sequence[CityConfig], summaries: Sequence[SequenceSummary],
                       inputs: Sequence[JsonObject]) -> list[JsonObject]:
    """One entry per data source of the release (``release.json``'s ``provenance``): each city's ALS
    survey (``data: als``, with the survey dates of the tiles used and where each date was read) and
    each released sequence's ground data (``data: ground``), with the full licence of the city file
    (``id``, ``name``, ``url``, ``attribution``; ``unknown`` where it states none)."""
    out: list[JsonObject] = []
    released = {(s.city, s.sequence) for s in summaries}
    for c in sorted(cities, key=lambda c: c.name):
        tiles = [i for i in inputs if i.get("kind") == "tile" and i.get("city") in (c.name, None)]
        dates = sorted({(str(i["survey_date"]), str(i.get("survey_date_source") or "unknown"))
                        for i in tiles if i.get("survey_date")})
        out.append({"city": c.name, "data": "als", "sequence": None, "source": c.als.source,
                    "license": c.als.license.model_dump(mode="json"), "tiles": len(tiles),
                    "survey_dates": sorted({d for d, _ in dates}),
                    "survey_date_sources": sorted({src for _, src in dates})})
        for s in c.sequences:
            if (c.name, s.name) in released:
                out.append({"city": c.name, "data": "ground", "sequence": s.name, "source": s.source,
                            "license": s.license.model_dump(mode="json")})
    return out


_ABSOLUTE = re.compile(r"^(?:file://|/|[A-Za-z]:[\\/])")


def _local_path(value: str) -> Path:
    """The local path an absolute path or ``file://`` URL names."""
    if value.startswith("file://"):
        from urllib.parse import urlsplit
        from urllib.request import url2pathname

        return Path(url2pathname(urlsplit(value).path))
    return Path(value)


def portable_paths(obj: Any) -> Any:
    """``obj`` with every absolute local path (or ``file://`` URL) cut to its file name: the build
    machine's folders mean nothing to a reader, and can say more than they should."""
    if isinstance(obj, dict):
        return {k: portable_paths(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [portable_paths(v) for v in obj]
    if isinstance(obj, str) and _ABSOLUTE.match(obj):
        return _local_path(obj).name
    return obj


def portable_inputs(inputs: Sequence[JsonObject], cities: Sequence[CityConfig]) -> list[JsonObject]:
    """``inputs`` without machine paths. A local tile (``file://`` URL) keeps no URL: its ``path`` is
    relative to its city file's folder (as a city folder written by ``agloc synth`` holds it: the
    same city folder elsewhere finds the file there), or the file name where the tile lies outside
    that folder; its ``id`` and ``sha256`` identify it either way. Remote URLs (https, s3) stay, so
    a reader can fetch the same tile."""
    by_name = {c.name: c for c in cities}
    out = []
    for entry in inputs:
        e = dict(entry)
        url = e.get("url")
        if e.get("kind") == "tile" and isinstance(url, str) and url.startswith("file://"):
            path = _local_path(url)
            city = by_name.get(str(e.get("city"))) or (cities[0] if len(cities) == 1 else None)
            base = city.source.parent if city is not None and city.source is not None else None
            rel = None
            if base is not None:
                try:
                    rel = Path(os.path.normpath(path)).relative_to(base).as_posix()
                except ValueError:
                    rel = None
            e.pop("url")
            e["path"] = rel or path.name
            e["path_base"] = "city_file" if rel else "file_name"
        out.append(portable_paths(e))
    return out
_PLOT_SUFFIXES = (".png", ".jpg", ".jpeg", ".svg", ".pdf")


def _portable(obj: Any, root: Path, dest: str, copied: dict[str, str]) -> Any:
    """``obj`` with every absolute path made portable: a plot file is copied into the release under
    ``dest`` and referenced by its path relative to the release; any other path keeps its name only
    (a build machine's folders mean nothing to a user, and can say more than they should)."""
    if isinstance(obj, dict):
        return {k: _portable(v, root, dest, copied) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_portable(v, root, dest, copied) for v in obj]
    if not isinstance(obj, str) or not _ABSOLUTE.match(obj):
        return obj
    path = Path(obj[7:] if obj.startswith("file://") else obj)
    if path.suffix.lower() in _PLOT_SUFFIXES and path.is_file():
        if obj not in copied:
            name = path.name if rf.SAFE_NAME.match(path.name) else f"plot{len(copied)}{path.suffix.lower()}"
            rel = f"{dest}/{name}"
            rf.write_bytes_atomic(root / rel, path.read_bytes())
            copied[obj] = rel
        return copied[obj]
    if path.suffix.lower() in _PLOT_SUFFIXES:
        log.warning("accuracy plot %s is missing; left out of the release", path.name)
        return None
    return path.name


def portable_accuracy(root: Path, accuracy: JsonObject | None) -> JsonObject | None:
    """Accuracy figures with their plots copied to ``evaluation/<key>/`` and referenced relative to
    the release (``key`` is ``city/sequence`` as the build gives it); other machine paths become
    file names. Plots that are gone are dropped from their list."""
    if accuracy is None:
        return None
    out: JsonObject = {}
    for key, value in accuracy.items():
        parts = [p for p in str(key).split("/") if p]
        if not parts or not all(rf.SAFE_NAME.match(p) for p in parts):
            parts = [re.sub(r"[^A-Za-z0-9_.-]", "_", str(key)).lstrip("._") or "accuracy"]
        v = _portable(value, root, "evaluation/" + "/".join(parts), {})
        if isinstance(v, dict) and isinstance(v.get("plots"), list):
            v["plots"] = [x for x in v["plots"] if x is not None]
        out[str(key)] = v
    return out


def _plot_lines(accuracy: JsonObject | None) -> list[str]:
    lines = []
    for key, v in sorted((accuracy or {}).items()):
        plots = v.get("plots") if isinstance(v, dict) else None
        for rel in plots or []:
            if isinstance(rel, str) and not _ABSOLUTE.match(rel):
                lines.append(f"![{key}: {Path(rel).stem}]({rel})")
    return lines


def _readme(version: str, cities: list[CityConfig], summaries: list[SequenceSummary],
            accuracy: JsonObject | None, splits: JsonObject | None,
            inputs: Sequence[JsonObject] = (), provenance: Sequence[JsonObject] = ()) -> str:
    lines = [
        f"# agloc aerial-ground cross-modal localization dataset, version {version}",
        "",
        "Ground images with accurate 6-DoF poses, paired with patches of public airborne LiDAR (ALS).",
        "The file layout and every convention are described in the agloc documentation",
        "(`docs/release-format.md`); the essentials are repeated here so this file stands alone.",
        "",
        "## Contents: image–ALS pairs per sequence",
        "",
        "| City | Sequence | Split | Images (pairs) | Patches | Length (m) |",
        "|---|---|---|---:|---:|---:|",
    ]
    for s in sorted(summaries, key=lambda s: (s.city, s.sequence)):
        lines.append(f"| {s.city} | {s.sequence} | {s.split} | {s.n_pairs} | {s.n_patches} | {s.length_m:.1f} |")
    lines += ["", f"Total pairs: {sum(s.n_pairs for s in summaries)}", ""]
    lines += ["## Per sequence (`<city>/<sequence>/`)", "",
              "- `images/NNNNNN.jpg`: ground images, downscaled by the city's factor, lens distortion kept.",
              "- `als_patches/patch_I_J.las|laz`: ALS at the release resolution, square cells of the release",
              "  side (the paper's \"100 m²\" read as a 100 m side) on a grid aligned to multiples of the side;",
              "  LAS 1.4 point format 6 with the map frame's WKT2 in the header, classification, intensity and",
              "  return numbers of the source tiles. An image is paired with the patch holding most of the ALS",
              "  points in its view (`patch_index.txt`).",
              "- `poses.txt`: 16 values a line, row-major 4x4 `T_map_lidar` (ground LiDAR in the city ENU frame).",
              "- `poses_cam.tum`: `timestamp tx ty tz qx qy qz qw`, the camera pose `T_map_cam` (TUM format:",
              "  `evo_traj tum poses_cam.tum`).",
              "- `poses_cam_kitti.txt`: 12 values a line, the first three rows of `T_map_cam` (KITTI format,",
              "  stamps in `times.txt`: `evo_traj kitti poses_cam_kitti.txt`).",
              "- `poses_sigma.txt`: sigma of each pose's position (m) and rotation (deg) from the graph marginals: "
              "2 sigma is the radius holding 95.45 % of its 3-D error (docs/release-format.md).",
              "- `times.txt`: image stamps, seconds, sensor clock, 9 decimals.",
              "- `patch_index.txt`: `image patch cx cy cz` (patch centre, ENU metres).",
              "- `calib/`: `intrinsics.txt` and `T_cam_lidar.txt`, conventions in their headers.",
              "- `projections/`: ALS projected onto sample images (blue near, red far), `contact_sheet.jpg`.",
              "- `gnss_prior.txt`: the noisy GNSS position of each image (for the GNSS-prior baseline).",
              "",
              "Projection of an ALS point: `p_img = P · T_cam_lidar · T⁻¹ · p_als` with `T` the line of",
              "`poses.txt`, `P` the intrinsics and plumb_bob distortion of `calib/intrinsics.txt`.", ""]
    lines += ["## Frames", "",
              "Each city's map frame is a local ENU frame, given as a WKT2 that PROJ transforms (a topocentric",
              "conversion on WGS 84) in every patch header, in `release.json` (`cities[].map_crs_wkt2`) and in",
              "the STAC items (`proj:wkt2`): `pyproj.Transformer.from_crs(wkt, \"EPSG:4979\")` gives latitude,",
              "longitude and ellipsoidal height.", ""]
    for c in cities:
        o = c.enu_origin
        lines.append(f"- {c.name}: ENU origin lat {o.lat:.7f}, lon {o.lon:.7f}, h {o.h:.3f} m (ellipsoidal); "
                     f"ALS source CRS {c.crs}; patch side {c.processing.packaging.als_patch_size_m:g} m, "
                     f"ALS resolution {c.processing.packaging.als_resolution_m:g} m, image scale "
                     f"{c.sensors.camera.downscale:g}.")
    lines += ["", "## Reading it", "",
              "```python",
              "from agloc.dataset import Release   # needs numpy, laspy and pillow only",
              "",
              "rel = Release(\"path/to/this/folder\")",
              "item = rel[0]                        # image, K, distortion, T_map_cam, T_cam_lidar, patch",
              "test = rel.split(\"test\")             # queries (images), database (map items), positives",
              "cloud = rel.item_cloud(test.database[0])   # a map item's ALS crop, (N, 3) map frame",
              "```", ""]
    if splits:
        lines += _splits_lines(splits)
    if accuracy:
        lines += ["## Ground-truth accuracy", "", "```json", json.dumps(accuracy, indent=2, sort_keys=True),
                  "```", ""]
        plots = _plot_lines(accuracy)
        if plots:
            lines += [*plots, ""]
    lines += ["## Integrity", "",
              "`sha256sum -c MANIFEST.sha256` checks every file; `agloc verify <this folder>` also checks",
              "counts, pairing and pose validity. `release.json` records the manifest's hash, the inputs",
              "(ALS tiles, bags) with their hashes and the city configurations.", "",
              "## Licence and provenance", "",
              "The ALS patches derive from airborne surveys and the images from ground datasets; each keeps",
              "the licence of its source, below and in `release.json` (`provenance`; every input file with",
              "its hash under `inputs`). `unknown` means the city file states none: check the source's terms",
              "before redistributing.", ""]
    if provenance:
        lines += ["| Data | City | Sequence | Source | Licence | Terms | Attribution | ALS survey date(s) |",
                  "|---|---|---|---|---|---|---|---|"]
        for e in provenance:
            lic = e.get("license") or {}
            name = lic.get("id") or UNKNOWN_LICENSE
            if lic.get("name"):
                name += f" ({lic['name']})"
            dates = ", ".join(e.get("survey_dates") or [])
            if dates:
                dates += f" (from {', '.join(e.get('survey_date_sources') or [])})"
            cells = [e.get("data"), e.get("city"), e.get("sequence") or "", e.get("source") or "unknown", name,
                     license_url(lic) or "", lic.get("attribution") or "", dates]
            lines.append("| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _splits_lines(splits: JsonObject) -> list[str]:
    """The datasheet's benchmark section: the rule, the parameters, the counts and the chance level."""
    if splits.get("database") != "map":  # a release of the image-database rule (format 1)
        window = float(splits.get("exclusion_window_s", 0.0))
        lines = ["## Benchmark splits (`splits/`)", "",
                 f"Queries every {splits['query_spacing_m']:g} m, positives within {splits['positive_radius_m']:g} m, "
                 f"negatives beyond {splits['negative_radius_m']:g} m; database items of the query's own sequence "
                 f"within {window:g} s of it are excluded.", "", "| Split | Query | Database |", "|---|---:|---:|"]
        lines += [f"| {n} | {s['queries']} | {s['database']} |" for n, s in sorted(splits.get("splits", {}).items())]
        return [*lines, ""]
    lines = ["## Benchmark splits (`splits/`)", "",
             f"Rule: {splits['rule']}.", "",
             f"Queries every {splits['query_spacing_m']:g} m of travel (train: every "
             f"{splits['train_query_spacing_m']:g} m); positives are map items within "
             f"{splits['positive_radius_m']:g} m of the query camera, negatives those beyond "
             f"{splits['negative_radius_m']:g} m. The database is the city map (`<city>/map/items.txt`): "
             "`Release.item_cloud(key)` gives an item's ALS crop.", ""]
    for city, reg in sorted((splits.get("regions") or {}).items()):
        for r in reg:
            pts = ", ".join(f"({x:.0f}, {y:.0f})" for x, y in r["polygon_m"])
            lines.append(f"- {city}: held-out region `{r['name']}` ({r['split']}): polygon {pts} m (map frame)")
    for city, c in sorted((splits.get("cities") or {}).items()):
        ms, im = c["map_items_by_split"], c["images_by_split"]
        lines.append(f"- {city}: {c['map_items']} map items (train {ms['train']}, val {ms['val']}, test {ms['test']}, "
                     f"guard band {ms['guard']}); images train {im['train']}, val {im['val']}, test {im['test']}, "
                     f"guard band {im['guard']}")
    lines += ["", "| Split | Queries | Database | Without positive | Positives per query | Chance R@1 | "
              "Chance R@5 | Chance R@20 |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name in ("train", "val", "test"):
        s = (splits.get("splits") or {}).get(name)
        if s is None:
            continue
        ch = s["chance"]
        lines.append(f"| {name} | {s['queries']} | {s['database']} | {s['queries_without_positive']} | "
                     f"{s['positives_per_query']['mean']:.1f} | {100 * ch['recall@1']:.2f} % | "
                     f"{100 * ch['recall@5']:.2f} % | {100 * ch['recall@20']:.2f} % |")
    return [*lines, ""]


def _changelog(release_dir: Path, version: str, summaries: list[SequenceSummary], notes: str | None) -> str:
    path = release_dir / "CHANGELOG.md"
    old = path.read_text(encoding="utf-8") if path.is_file() else "# Changelog\n"
    head = f"## {version}\n"
    if head in old:
        return old
    body = notes.strip() + "\n" if notes else (
        f"- {len(summaries)} sequence(s) in {len({s.city for s in summaries})} city(ies), "
        f"{sum(s.n_pairs for s in summaries)} image–ALS pairs.\n")
    rest = old.split("\n", 1)[1] if old.startswith("# Changelog") else old
    return f"# Changelog\n\n{head}\n{body}{rest}"


_SPDX_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9.+-]*$")


def stac_license(licenses: Sequence[str]) -> str:
    """A STAC ``license``: the SPDX id where every licence is that one id, else ``other`` (several
    licences, an unknown one, or terms without an SPDX id), which STAC asks to follow by a ``license``
    link per licence (``_license_links``); the ids themselves are in ``agloc:licenses``.

    Several licences are not joined into an SPDX expression (``A AND B``): STAC 1.1's text allows one,
    but its JSON schema (``licensing.json``, pattern ``^[\\w\\-\\.\\+]+$``) refuses the spaces, so every
    schema validator would fail the catalog."""
    ids = sorted(set(licenses))
    if len(ids) != 1 or ids[0] in (UNKNOWN_LICENSE, "other", "proprietary") or not _SPDX_ID.match(ids[0]):
        return "other"
    return ids[0]


def license_url(lic: JsonObject) -> str | None:
    """Where a licence's terms are published: the city file's ``url``, else SPDX's page of an SPDX id."""
    if lic.get("url"):
        return str(lic["url"])
    lid = str(lic.get("id") or UNKNOWN_LICENSE)
    if lid not in (UNKNOWN_LICENSE, "other") and _SPDX_ID.match(lid):
        return f"https://spdx.org/licenses/{lid}.html"
    return None


def _with_input_licenses(licenses: list[JsonObject], inputs: Sequence[JsonObject]) -> list[JsonObject]:
    """``licenses`` (the provenance's, full) and the ids of ``inputs`` that none of them has (a licence a
    caller set on one input), so that every licence of an item or collection gets its link."""
    have = {str(lic.get("id") or UNKNOWN_LICENSE) for lic in licenses}
    extra = sorted({str(i.get("license") or UNKNOWN_LICENSE) for i in inputs} - have)
    return [*licenses, *({"id": x} for x in extra)]


def _license_links(pystac: Any, licenses: Sequence[JsonObject], readme_href: str) -> list[Any]:
    """STAC ``license`` links of ``licenses``: the published terms (``license_url``), else the release's
    README (``readme_href``, relative to the STAC file), whose licence section says what is known
    (STAC asks for a link whenever ``license`` is ``other``)."""
    links, seen = [], set()
    for lic in licenses:
        url = license_url(lic)
        lid = str(lic.get("id") or UNKNOWN_LICENSE)
        href = url or readme_href
        title = f"{lid}: {lic['name']}" if lic.get("name") else lid
        if url is None:
            title += " (see the README's licence and provenance section)"
        if href not in seen:
            seen.add(href)
            links.append(pystac.Link(rel="license", target=href, title=title,
                                     media_type="text/html" if url else "text/markdown"))
    return links


_MEDIA_TYPES = {".txt": "text/plain", ".tum": "text/plain", ".json": "application/json", ".md": "text/markdown",
                ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png", ".csv": "text/csv",
                ".las": "application/vnd.las", ".laz": "application/vnd.laszip", ".sha256": "text/plain",
                ".npy": "application/x-npy"}


def _media_type(name: str) -> str:
    return _MEDIA_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")


def _add_remaining_assets(pystac: Any, owner: Any, folder: Path, done: set[str], *, prefix: str = "",
                          role: str = "data") -> None:
    """Every file under ``folder`` not in ``done`` (paths relative to it) as an asset of ``owner``.

    ``folder`` is resolved (absolute, links followed), as the asset hrefs are made relative to the
    catalog's resolved folder; what lies below it is taken as is (a release holds no links, which
    its manifest checks).
    """
    if not folder.is_dir():
        return
    folder = folder.resolve()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        rel = path.relative_to(folder).as_posix()
        if rel in done:
            continue
        # '-' stays: cell_-1_0 and cell_1_0 are two cells
        key = prefix + re.sub(r"[^A-Za-z0-9-]+", "_", rel).strip("_")
        while key in owner.assets:
            key += "_"
        kind = role if role != "data" else ("overview" if rel.startswith("projections/") else
                                            "metadata" if rel.endswith((".json", ".md")) else "data")
        owner.add_asset(key, pystac.Asset(href=str(path), media_type=_media_type(rel), roles=[kind]))


def _release_level_files(release_dir: Path, skip: set[str]) -> list[tuple[str, str, str]]:
    """(path relative to the release, STAC link rel, title) of the release's files outside ``skip``
    (top-level names: the cities, ``evaluation/`` and ``stac/``, whose files are collection and item
    assets or the catalog itself): the catalog links them. The manifest and release.json are written
    after the catalog, and always exist in a finished release."""
    fixed = [("README.md", "describedby", "datasheet"), ("CHANGELOG.md", "related", "changelog"),
             (MANIFEST, "related", "sha256 of every file but itself and release.json"),
             (RELEASE_JSON, "related", "release metadata: cities, inputs, provenance, counts, accuracy")]
    out = list(fixed)
    named = {rel for rel, _, _ in fixed}
    # the skipped folders (the cities' thousands of images) are not walked at all
    found = [p for top in release_dir.iterdir() if top.name not in skip
             for p in ([top] if top.is_file() else top.rglob("*")) if p.is_file()]
    for path in sorted(found):
        rel = path.relative_to(release_dir).as_posix()
        if rel not in named:
            out.append((rel, "related", f"release file {rel}"))
    return out


def _write_stac(release_dir: Path, version: str, cities: list[CityConfig], summaries: list[SequenceSummary],
                inputs: Sequence[JsonObject] = (), provenance: Sequence[JsonObject] = ()) -> None:
    import datetime

    import pystac
    from pystac.extensions.pointcloud import PointcloudExtension, Schema, SchemaType
    from pystac.extensions.projection import ProjectionExtension

    from agloc.geo import frame_from_config
    from agloc.release.package import map_crs_wkt2

    def when(t: float) -> datetime.datetime:
        return datetime.datetime.fromtimestamp(t, tz=datetime.UTC)

    cat = pystac.Catalog(id=f"agloc-{version}", description=f"agloc release {version}: ground images with "
                         "6-DoF poses paired with airborne LiDAR patches")
    release_files = _release_level_files(release_dir, {"stac", "evaluation", *(c.name for c in cities)})
    for city in sorted(cities, key=lambda c: c.name):
        frame = frame_from_config(city.enu_origin)
        wkt = map_crs_wkt2(city)
        city_inputs = [i for i in inputs if i.get("city") in (city.name, None)]
        items = []
        for s in sorted((s for s in summaries if s.city == city.name), key=lambda s: s.sequence):
            x0, y0, z0, x1, y1, z1 = s.bbox_enu
            import numpy as np

            corners = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0]])
            llh = frame.enu_to_geodetic(corners)
            lat, lon = llh[:, 0], llh[:, 1]
            ring = [[round(float(a), 8), round(float(b), 8)] for a, b in zip(lon, lat, strict=True)]
            geom = {"type": "Polygon", "coordinates": [[*ring, ring[0]]]}
            bbox = [min(r[0] for r in ring), min(r[1] for r in ring), max(r[0] for r in ring),
                    max(r[1] for r in ring)]
            seq_inputs = [i for i in city_inputs if i.get("kind") != "bag" or i.get("sequence") == s.sequence]
            seq_prov = [e for e in provenance if e.get("city") == city.name and
                        (e.get("data") == "als" or e.get("sequence") == s.sequence)]
            licenses = sorted({str(i.get("license") or UNKNOWN_LICENSE) for i in seq_inputs} |
                              {str(e["license"].get("id") or UNKNOWN_LICENSE) for e in seq_prov})
            item = pystac.Item(id=f"{s.city}-{s.sequence}", geometry=geom, bbox=bbox, datetime=None,
                               start_datetime=when(s.t_start), end_datetime=when(s.t_end),
                               properties={"agloc:split": s.split, "agloc:pairs": s.n_pairs,
                                           "agloc:patches": s.n_patches, "agloc:length_m": s.length_m,
                                           "agloc:patch_size_m": s.patch_size_m, "license": stac_license(licenses),
                                           "agloc:inputs": sorted(
                                               ({"kind": str(i.get("kind")), "source": i.get("source"),
                                                 "license": str(i.get("license") or UNKNOWN_LICENSE)}
                                                for i in seq_inputs),
                                               key=lambda d: json.dumps(d, sort_keys=True))})
            uniq: list[JsonObject] = []
            for d in item.properties["agloc:inputs"]:
                if d not in uniq:
                    uniq.append(d)
            item.properties["agloc:inputs"] = uniq
            als_dates = sorted({d for e in seq_prov for d in e.get("survey_dates") or []})
            if als_dates:
                item.properties["agloc:als_survey_dates"] = als_dates
            item.properties["agloc:licenses"] = licenses
            for link in _license_links(pystac, _with_input_licenses([e["license"] for e in seq_prov], seq_inputs),
                                       "../../../README.md"):
                item.add_link(link)
            proj = ProjectionExtension.ext(item, add_if_missing=True)
            proj.apply(wkt2=wkt, bbox=[float(v) for v in s.bbox_enu])
            pc = PointcloudExtension.ext(item, add_if_missing=True)
            pc.apply(count=s.n_als_points, type="lidar",
                     encoding="application/vnd.laszip" if s.patch_format == "laz" else "application/vnd.las",
                     schemas=[Schema.create("X", 4, SchemaType.SIGNED), Schema.create("Y", 4, SchemaType.SIGNED),
                              Schema.create("Z", 4, SchemaType.SIGNED),
                              Schema.create("Intensity", 2, SchemaType.UNSIGNED),
                              Schema.create("ReturnNumber", 1, SchemaType.UNSIGNED),
                              Schema.create("NumberOfReturns", 1, SchemaType.UNSIGNED),
                              Schema.create("Classification", 1, SchemaType.UNSIGNED)],
                     density=s.n_als_points / max((x1 - x0) * (y1 - y0), 1e-9))
            base = release_dir / s.path
            base_abs = base.resolve()  # the asset hrefs: absolute here, made relative to the catalog on saving
            files = [("poses", "poses.txt", "text/plain", "data"),
                     ("poses_cam_tum", "poses_cam.tum", "text/plain", "data"),
                     ("poses_cam_kitti", "poses_cam_kitti.txt", "text/plain", "data"),
                     ("times", "times.txt", "text/plain", "data"),
                     ("patch_index", "patch_index.txt", "text/plain", "data"),
                     ("poses_sigma", "poses_sigma.txt", "text/plain", "data"),
                     ("gnss_prior", "gnss_prior.txt", "text/plain", "data"),
                     ("intrinsics", "calib/intrinsics.txt", "text/plain", "metadata"),
                     ("T_cam_lidar", "calib/T_cam_lidar.txt", "text/plain", "metadata"),
                     ("contact_sheet", "projections/contact_sheet.jpg", "image/jpeg", "overview")]
            patch_mt = "application/vnd.laszip" if s.patch_format == "laz" else "application/vnd.las"
            if (base / "als_patches").is_dir():
                files += [(f"als_{p.stem}", f"als_patches/{p.name}", patch_mt, "data")
                          for p in sorted((base / "als_patches").iterdir()) if p.is_file()]
            if (base / "images").is_dir():
                files += [(f"image_{p.stem}", f"images/{p.name}", "image/jpeg", "data")
                          for p in sorted((base / "images").iterdir()) if p.is_file()]
            for key, rel, mt, role in files:
                if (base / rel).is_file():
                    item.add_asset(key, pystac.Asset(href=str(base_abs / rel), media_type=mt, roles=[role]))
            # every other file of the sequence (quality.txt, spans.json, projections, ...) and its
            # evaluation plots: a STAC client that mirrors the assets gets the whole tree
            _add_remaining_assets(pystac, item, base, {rel for _, rel, _, _ in files})
            _add_remaining_assets(pystac, item, release_dir / "evaluation" / s.path, set(), prefix="evaluation_",
                                  role="overview")
            items.append(item)
        if not items:
            continue
        bb = [min(i.bbox[0] for i in items), min(i.bbox[1] for i in items),  # type: ignore[index]
              max(i.bbox[2] for i in items), max(i.bbox[3] for i in items)]  # type: ignore[index]
        t0 = min(s.t_start for s in summaries if s.city == city.name)
        t1 = max(s.t_end for s in summaries if s.city == city.name)
        city_prov = [e for e in provenance if e.get("city") == city.name]
        sources = sorted({str(i["source"]) for i in city_inputs if i.get("source")} |
                         {str(e["source"]) for e in city_prov if e.get("source")})
        city_licenses = sorted({str(i.get("license") or UNKNOWN_LICENSE) for i in city_inputs} |
                               {str(e["license"].get("id") or UNKNOWN_LICENSE) for e in city_prov})
        col = pystac.Collection(
            id=city.name, description=f"{city.name}: ground images and ALS patches (source CRS {city.crs})",
            extent=pystac.Extent(pystac.SpatialExtent([bb]), pystac.TemporalExtent([[when(t0), when(t1)]])),
            license=stac_license(city_licenses), extra_fields={
                "agloc:licenses": city_licenses,
                **({"agloc:als_survey_dates": dates} if (dates := sorted(
                    {d for e in city_prov for d in e.get("survey_dates") or []})) else {})},
            providers=[pystac.Provider(name=src, roles=[pystac.ProviderRole.PRODUCER]) for src in sources] or None)
        for link in _license_links(pystac, _with_input_licenses([e["license"] for e in city_prov], city_inputs),
                                   "../../README.md"):
            col.add_link(link)
        for item in items:
            col.add_item(item)
        # the city's files outside its sequences (the city map: map/items.txt, map/cells/...)
        seq_dirs = {s.sequence for s in summaries if s.city == city.name}
        for sub in sorted((release_dir / city.name).iterdir()) if (release_dir / city.name).is_dir() else []:
            if sub.is_dir() and sub.name not in seq_dirs:
                _add_remaining_assets(pystac, col, sub, set(), prefix=f"{sub.name}_")
        # the release's own files (datasheet, manifest, release.json, the splits over every city) are
        # assets of each city's collection too: a client that mirrors one collection's assets gets a
        # release that reads and verifies (a STAC catalog holds no assets, only links)
        for rel, _, title in release_files:
            key = "release_" + re.sub(r"[^A-Za-z0-9]+", "_", rel).strip("_")
            role = "data" if rel.startswith("splits/") and rel.endswith(".txt") else "metadata"
            col.add_asset(key, pystac.Asset(href=str((release_dir / rel).resolve()), title=title,
                                            media_type=_media_type(rel), roles=[role]))
        cat.add_child(col)
    # and links of the catalog
    for rel, rel_type, title in release_files:
        cat.add_link(pystac.Link(rel=rel_type, target=f"../{rel}", media_type=_media_type(rel), title=title))
    stac_dir = release_dir / "stac"
    cat.normalize_hrefs(str(stac_dir.resolve()))
    cat.make_all_asset_hrefs_relative()
    cat.save(catalog_type=pystac.CatalogType.SELF_CONTAINED)


def write_release(
    release_dir: Path,
    *,
    version: str,
    cities: list[CityConfig],
    summaries: Sequence[SequenceSummary],
    inputs: list[JsonObject],
    accuracy: JsonObject | None,
    notes: str | None = None,
) -> Path:
    """Write README.md, CHANGELOG.md, stac/, MANIFEST.sha256 and (last) release.json; returns its path.

    inputs: one dict per input tile or bag (``kind`` ``tile`` or ``bag``, ``city``, ``sequence`` for a
    bag, ``path`` or ``url``, ``sha256``, anything else useful); ``source`` and ``license`` come from
    the city files where an entry lacks them (``with_provenance``); credential-looking keys and
    values are redacted. accuracy: ground-truth accuracy figures per ``city/sequence``; plot files
    they name are copied under ``evaluation/`` and referenced relative to the release.
    """
    return _write_release(Path(release_dir), version, cities, list(summaries), inputs, accuracy, notes)


def _write_release(root: Path, version: str, cities: list[CityConfig], summaries: list[SequenceSummary],
                   inputs: list[JsonObject], accuracy: JsonObject | None, notes: str | None) -> Path:
    import datetime

    import agloc
    from agloc.release.package import map_crs_wkt2

    if not rf.SEMVER.match(version):
        raise ReleaseError(f"release version {version!r} is not MAJOR.MINOR.PATCH")
    if not root.is_dir():
        raise ReleaseError(f"{root}: release folder does not exist; package the sequences first")
    for s in summaries:
        if not (root / s.path / "poses.txt").is_file():
            raise ReleaseError(f"{root}: sequence {s.path} has no poses.txt; package it before writing the release")
    splits_path = root / "splits" / "splits.json"
    splits = json.loads(splits_path.read_text(encoding="utf-8")) if splits_path.is_file() else None

    inputs = scrub(with_provenance(portable_inputs(inputs, cities), cities))
    provenance = scrub(release_provenance(cities, summaries, inputs))
    accuracy = portable_accuracy(root, accuracy)
    rf.write_text_atomic(root / "README.md", _readme(version, cities, summaries, accuracy, splits, inputs,
                                                     provenance))
    rf.write_text_atomic(root / "CHANGELOG.md", _changelog(root, version, summaries, notes))
    _write_stac(root, version, cities, summaries, inputs, provenance)
    manifest = build_manifest(root)
    rf.write_bytes_atomic(root / MANIFEST, manifest)

    city_entries = []
    for c in sorted(cities, key=lambda c: c.name):
        dump = portable_paths(scrub(c.model_dump(mode="json")))
        city_entries.append({"name": c.name, "sha256": _canonical_sha256(dump), "config": dump,
                             "map_crs_wkt2": map_crs_wkt2(c)})
    pairs: dict[str, dict[str, int]] = {}
    for s in summaries:
        pairs.setdefault(s.city, {})[s.sequence] = s.n_pairs
    doc: JsonObject = {
        "format": "agloc-release",
        "format_version": FORMAT_VERSION,
        "version": version,
        "created_utc": datetime.datetime.now(tz=datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "agloc_version": agloc.__version__,
        "cities": city_entries,
        "inputs": inputs,
        "provenance": provenance,
        "sequences": [s.to_dict() for s in sorted(summaries, key=lambda s: (s.city, s.sequence))],
        "pairs": pairs,
        "total_pairs": sum(s.n_pairs for s in summaries),
        "accuracy": scrub(accuracy) if accuracy is not None else None,
        "splits": splits,
        "manifest": {"path": MANIFEST, "sha256": hashlib.sha256(manifest).hexdigest(),
                     "files": manifest.count(b"\n"), "bytes": sum(
                         (root / line.split("  ", 1)[1]).stat().st_size
                         for line in manifest.decode().splitlines())},
    }
    text = redact_text(json.dumps(doc, indent=2, sort_keys=True)) + "\n"
    rf.write_text_atomic(root / RELEASE_JSON, text)
    log.info("release %s written to %s (%d files)", version, root, doc["manifest"]["files"])
    return root / RELEASE_JSON


# ----------------------------------------------------------------------------------------------
# Verification


@dataclass
class VerifyReport:
    """Outcome of ``verify_release``: ``ok`` when ``problems`` is empty."""

    path: str
    version: str | None = None
    files: int = 0
    bytes: int = 0
    sequences: dict[str, dict[str, int]] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> JsonObject:
        return {"path": self.path, "ok": self.ok, "version": self.version, "files": self.files,
                "bytes": self.bytes, "sequences": self.sequences, "problems": list(self.problems)}

    def raise_if_failed(self) -> None:
        if self.problems:
            shown = "\n  ".join(self.problems[:20])
            more = f"\n  ... and {len(self.problems) - 20} more" if len(self.problems) > 20 else ""
            raise ReleaseError(f"{self.path}: release verification failed ({len(self.problems)} problem(s)):"
                               f"\n  {shown}{more}")


def _read_small(path: Path, limit: int) -> bytes:
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISREG(st.st_mode):
        raise SecurityError(f"{path}: not a regular file; refused")
    if st.st_size > limit:
        raise SecurityError(f"{path}: {st.st_size} bytes exceeds the {limit}-byte limit; refused")
    return path.read_bytes()


def verify_release(path: str | Path) -> VerifyReport:
    """Check a release folder (or a publish target folder with ``latest.json``); a release on S3 is
    checked by ``agloc.release.storage.verify``, which fetches it first.

    Checks: the manifest (every listed file present with its hash, nothing unlisted), release.json
    (the manifest's hash, per-sequence counts), per sequence: poses (finite, orthonormal rotations,
    last row 0 0 0 1), times, sigmas, patch index (one row per image, in the order of ``images/``,
    every image paired with a patch that exists and opens with laspy), calibration, image sizes;
    per city map: items.txt against map.json, every cell opening with its points inside its square;
    the split files' keys naming images and map items of the release. Hostile manifests and symlinks raise ``SecurityError``; other findings are ``problems``.
    """
    target = str(path)
    if "://" in target:
        raise ReleaseError(f"{redact_text(target)}: a URL; verify it with agloc.release.storage.verify (agloc verify does)")
    root = Path(target)
    if not (root / MANIFEST).exists() and (root / "latest.json").is_file():
        # a publish target folder: follow its pointer to the latest version
        v = rf.pointer_version(_read_small(root / "latest.json", 1 << 20), f"{root}/latest.json")
        root = root / f"agloc-{v}"
        target = str(root)
    return _verify_local(root, shown=target)


def verify_local_as(root: Path, shown: str) -> VerifyReport:
    """``verify_release`` of the folder ``root``, reported under the name ``shown`` (e.g. its S3 URL)."""
    return _verify_local(root, shown)


def _verify_local(root: Path, shown: str) -> VerifyReport:
    rep = VerifyReport(path=shown)
    if not root.is_dir():
        raise ReleaseError(f"{shown}: not a release folder")
    root = root.resolve()  # the folder the user named may be a link; what lies inside it may not
    mpath = root / MANIFEST
    if not mpath.exists():
        rep.problems.append(f"{MANIFEST} is missing")
        return rep
    manifest_bytes = _read_small(mpath, MAX_MANIFEST_BYTES)
    entries = parse_manifest(manifest_bytes, f"{shown}/{MANIFEST}")
    present = dict(_walk(root))  # refuses symlinks before any file is opened
    listed = {rel for _, rel in entries}

    doc: JsonObject | None = None
    if (root / RELEASE_JSON).exists():
        try:
            doc = rf.load_release_json(_read_small(root / RELEASE_JSON, rf.MAX_RELEASE_JSON_BYTES), RELEASE_JSON)
            rep.version = doc["version"]
            want = (doc.get("manifest") or {}).get("sha256")
            if want != hashlib.sha256(manifest_bytes).hexdigest():
                rep.problems.append(f"{MANIFEST} does not match the hash recorded in {RELEASE_JSON} "
                                    "(the manifest was altered)")
        except ReleaseError as exc:
            rep.problems.append(str(exc))
    else:
        rep.problems.append(f"{RELEASE_JSON} is missing (an unfinished publish?)")

    # every listed file read and hashed again (a verify that trusted the writer's digests would not
    # check what is on the disk), two at a time
    todo = [rel for _, rel in entries if rel in present]
    fresh = dict(zip(todo, _hash_files([root / rel for rel in todo]), strict=True))
    for digest, rel in entries:
        if rel not in present:
            rep.problems.append(f"{rel}: listed in the manifest but missing")
            continue
        got, size = fresh[rel]
        rep.files += 1
        rep.bytes += size
        if got != digest:
            rep.problems.append(f"{rel}: sha256 {got[:12]}… does not match the manifest's {digest[:12]}… "
                                "(file altered)")
    for rel in sorted(set(present) - listed - {MANIFEST, RELEASE_JSON}):
        rep.problems.append(f"{rel}: present but not in the manifest")

    seq_dirs = sorted({rel.rsplit("/", 1)[0] for rel in listed if rel.count("/") == 2 and
                       rel.endswith("/poses.txt")})
    declared: dict[str, JsonObject] = {}
    if doc is not None:
        for s in doc.get("sequences") or []:
            if isinstance(s, dict) and isinstance(s.get("path"), str):
                declared[s["path"]] = s
        for p in sorted(set(declared) - set(seq_dirs)):
            rep.problems.append(f"{RELEASE_JSON}: sequence {p!r} has no poses.txt in the manifest")
    sizes = _patch_sizes(doc)
    for sd in seq_dirs:
        rep.sequences[sd] = _verify_sequence(root, sd, declared.get(sd), rep.problems, sizes.get(sd.split("/")[0]))
    if not seq_dirs:
        rep.problems.append("the release holds no sequence (no <city>/<sequence>/poses.txt)")
    map_items: dict[str, set[str]] = {}
    for city in sorted({rel.split("/", 1)[0] for rel in listed if rel.count("/") == 2
                        and rel.endswith("/map/map.json")}):
        map_items[city] = _verify_city_map(root, city, listed, rep.problems)
    images = {f"{sd}/{Path(rel).stem}" for sd in seq_dirs for rel in listed
              if rel.startswith(sd + "/images/") and rel.count("/") == 3}
    _verify_split_keys(root, listed, images, set().union(*map_items.values()) if map_items else set(), rep.problems)
    return rep


def _outside_square(where: str, pts: Any, name: str, cell_m: float | None) -> str | None:
    """A problem line when points of the file ``name`` (``patch_<i>_<j>.*`` or ``cell_<i>_<j>.*``)
    lie outside its grid square [i*s, (i+1)*s) x [j*s, (j+1)*s): a patch whose offsets were
    altered would otherwise hand a reader points of another place, or 1e300 m away."""
    import numpy as np

    if cell_m is None:
        return None
    try:
        i, j = (int(t) for t in name.split(".", 1)[0].split("_")[1:3])
    except ValueError:
        return f"{where}: not named <patch|cell>_<i>_<j>.<las|laz>"
    tol = 1e-3  # LAS stores coordinates on a 1 mm grid
    lo, hi = np.array([i, j]) * cell_m, (np.array([i, j]) + 1) * cell_m
    out = int(np.sum(np.any((pts[:, :2] < lo - tol) | (pts[:, :2] > hi + tol), axis=1)))
    if out:
        return (f"{where}: {out} of {len(pts)} points lie outside the grid square "
                f"[{lo[0]:g}, {hi[0]:g}) x [{lo[1]:g}, {hi[1]:g}) m its name gives")
    return None


def _patch_sizes(doc: JsonObject | None) -> dict[str, float]:
    """Per city of release.json, its ALS patch (and map cell) size, m."""
    out: dict[str, float] = {}
    for c in (doc or {}).get("cities") or []:
        try:
            cfg = c["config"]
            out[str(cfg["name"])] = float(cfg["processing"]["packaging"]["als_patch_size_m"])
        except (KeyError, TypeError, ValueError):
            continue
    return out


def _verify_city_map(root: Path, city: str, listed: set[str], problems: list[str]) -> set[str]:
    """Check ``<city>/map/``: map.json's counts against items.txt and cells/, item keys in order
    and positions finite, every cell opening with points that lie inside the cell's square (a cell
    cut wrongly would hand ``item_cloud`` points of another place). Returns the item keys."""
    import numpy as np

    from agloc.release.citymap import MAP_FORMAT, item_key

    base = f"{city}/map"
    try:
        doc = json.loads((root / base / "map.json").read_text(encoding="utf-8"))
        if doc.get("format") != MAP_FORMAT:
            problems.append(f"{base}/map.json: format {doc.get('format')!r}, expected {MAP_FORMAT!r}")
            return set()
        cell_m = float(doc["cell_m"])
        cells, n_items = list(doc["cells"]), int(doc["n_items"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        problems.append(f"{base}/map.json: not a valid city map description ({type(exc).__name__}: {exc})")
        return set()
    keys: list[str] = []
    try:
        keys, pos = rf.read_keyed_positions(root / base / "items.txt")
        if len(keys) != n_items:
            problems.append(f"{base}/items.txt: {len(keys)} items, map.json says {n_items}")
        if keys != [item_key(city, n) for n in range(len(keys))]:
            problems.append(f"{base}/items.txt: keys are not {city}/map/000000, 000001, ... in order")
        if not np.all(np.isfinite(pos)):
            problems.append(f"{base}/items.txt: holds non-finite positions")
    except ReleaseError as exc:
        problems.append(str(exc).replace(str(root) + "/", ""))
    on_disk = sorted(rel.rsplit("/", 1)[1] for rel in listed if rel.startswith(f"{base}/cells/"))
    if sorted(cells) != on_disk:
        missing, extra = sorted(set(cells) - set(on_disk)), sorted(set(on_disk) - set(cells))
        problems.append(f"{base}/cells: map.json lists {len(cells)} cells, the folder holds {len(on_disk)}"
                        + (f" (missing: {', '.join(missing[:3])})" if missing else "")
                        + (f" (not in map.json: {', '.join(extra[:3])})" if extra else ""))
    for name in on_disk:
        where = f"{base}/cells/{name}"
        try:
            pts, _ = rf.read_patch(root / where)
        except ReleaseError as exc:
            problems.append(f"{where}: {str(exc).split(': ', 1)[-1]}")
            continue
        if len(pts) == 0:
            problems.append(f"{where}: holds no points")
        elif not np.all(np.isfinite(pts)):
            problems.append(f"{where}: holds non-finite coordinates")
        elif (why := _outside_square(where, pts, name, cell_m)) is not None:
            problems.append(why)
    return set(keys)


def _verify_split_keys(root: Path, listed: set[str], images: set[str], items: set[str],
                       problems: list[str]) -> None:
    """Every key of ``splits/<split>/`` names an image or a map item of the release, and every
    positive is an item of its split's database (a benchmark scored against keys that do not exist
    would fail a method author late, in ``agloc bench``)."""
    known = images | items
    for split_dir in sorted({rel.split("/")[1] for rel in listed if rel.startswith("splits/") and rel.count("/") == 2}):
        base = f"splits/{split_dir}"
        try:
            db = set(rf.read_keyed_positions(root / base / "database.txt")[0]) \
                if f"{base}/database.txt" in listed else set()
            if f"{base}/queries.txt" in listed:
                qk = rf.read_keyed_positions(root / base / "queries.txt")[0]
                bad_q = [k for k in qk if k not in images]
                if bad_q:
                    problems.append(f"{base}/queries.txt: {len(bad_q)} queries are not images of the release "
                                    f"(first: {bad_q[0]})")
            if f"{base}/images.txt" in listed:
                bad_i = [k for k, _ in rf.read_key_lists(root / base / "images.txt") if k not in images]
                if bad_i:
                    problems.append(f"{base}/images.txt: {len(bad_i)} keys are not images of the release "
                                    f"(first: {bad_i[0]})")
            if f"{base}/positives.txt" in listed:
                for q, pos in rf.read_key_lists(root / base / "positives.txt"):
                    bad_p = [k for k in pos if k not in db]
                    if bad_p:
                        problems.append(f"{base}/positives.txt: query {q} lists {bad_p[0]}, which is not in "
                                        "the split's database")
                        break
        except ReleaseError as exc:
            problems.append(str(exc).replace(str(root) + "/", ""))
            continue
        unknown = sorted(k for k in db if k not in known)
        if unknown:
            problems.append(f"{base}/database.txt: {len(unknown)} keys name no image or map item of the release "
                            f"(first: {unknown[0]})")


def _verify_sequence(root: Path, sd: str, declared: JsonObject | None, problems: list[str],
                     patch_m: float | None = None) -> dict[str, int]:
    import numpy as np
    from PIL import Image

    base = root / sd
    counts: dict[str, int] = {}

    def attempt(fn, *args):  # noqa: ANN001, ANN202 - small local helper
        try:
            return fn(*args)
        except ReleaseError as exc:
            problems.append(str(exc).replace(str(root) + "/", ""))
            return None

    poses = attempt(rf.read_poses, base / "poses.txt")
    times = attempt(rf.read_times, base / "times.txt")
    rows = attempt(rf.read_patch_index, base / "patch_index.txt")
    calib = attempt(rf.read_calibration, base / "calib")
    sig = attempt(rf.read_poses_sigma, base / "poses_sigma.txt") if (base / "poses_sigma.txt").exists() else None
    gnss = attempt(rf.read_positions, base / "gnss_prior.txt") if (base / "gnss_prior.txt").exists() else None
    images = sorted(p.name for p in (base / "images").iterdir()) if (base / "images").is_dir() else []
    patches = sorted(p.name for p in (base / "als_patches").iterdir()) if (base / "als_patches").is_dir() else []
    counts["images"] = len(images)
    counts["patches"] = len(patches)
    n = len(images)
    if poses is not None:
        counts["poses"] = len(poses)
        if len(poses) != n:
            problems.append(f"{sd}/poses.txt: {len(poses)} poses for {n} images")
        for k, T in enumerate(poses):
            why = rf.rotation_problem(T)
            if why:
                problems.append(f"{sd}/poses.txt:{k + 1}: pose {why}")
    for name, arr in (("times.txt", times), ("poses_sigma.txt", sig), ("gnss_prior.txt", gnss)):
        if arr is not None and len(arr) != n:
            problems.append(f"{sd}/{name}: {len(arr)} lines for {n} images")
    if poses is not None and calib is not None:
        # the camera pose files must say what poses.txt and the calibration say
        want = poses @ np.linalg.inv(calib.T_cam_lidar)
        tum = attempt(rf.read_poses_tum, base / "poses_cam.tum") if (base / "poses_cam.tum").exists() else None
        kitti = (attempt(rf.read_poses_kitti, base / "poses_cam_kitti.txt")
                 if (base / "poses_cam_kitti.txt").exists() else None)
        for name, got in (("poses_cam.tum", None if tum is None else tum[1]), ("poses_cam_kitti.txt", kitti)):
            if got is None:
                continue
            if len(got) != len(want):
                problems.append(f"{sd}/{name}: {len(got)} poses for {len(want)} in poses.txt")
            elif not np.allclose(got, want, atol=1e-6):
                k = int(np.argmax(np.abs(got - want).reshape(len(want), -1).max(axis=1)))
                problems.append(f"{sd}/{name}:{k + 1}: T_map_cam differs from poses.txt · T_cam_lidar⁻¹")
        if tum is not None and times is not None and len(tum[0]) == len(times) and \
                not np.allclose(tum[0], times, atol=1e-6):
            problems.append(f"{sd}/poses_cam.tum: its stamps differ from times.txt")
    if rows is not None:
        counts["pairs"] = len(rows)
        if [r.image for r in rows] != images:
            problems.append(f"{sd}/patch_index.txt: its image column does not list images/ in order "
                            f"({len(rows)} rows, {n} images)")
        paired = {r.patch for r in rows}
        for r in rows:
            if r.patch not in patches:
                problems.append(f"{sd}/patch_index.txt: image {r.image} is paired with {r.patch}, which is "
                                "not in als_patches/")
        for p in patches:
            if p not in paired:
                problems.append(f"{sd}/als_patches/{p}: not paired with any image")
    for p in patches:
        try:
            pts, _ = rf.read_patch(base / "als_patches" / p)
            if len(pts) == 0:
                problems.append(f"{sd}/als_patches/{p}: holds no points")
            elif not np.all(np.isfinite(pts)):
                problems.append(f"{sd}/als_patches/{p}: holds non-finite coordinates")
            elif (why := _outside_square(f"{sd}/als_patches/{p}", pts, p, patch_m)) is not None:
                problems.append(why)
        except ReleaseError as exc:
            problems.append(f"{sd}/als_patches/{p}: {str(exc).split(': ', 1)[-1]}")
    for name in images:
        try:
            with Image.open(base / "images" / name) as im:
                im.verify()
                size = im.size
        except Exception as exc:  # PIL raises many types on corrupt data
            problems.append(f"{sd}/images/{name}: does not open as an image ({type(exc).__name__})")
            continue
        if calib is not None and size != (calib.width, calib.height):
            problems.append(f"{sd}/images/{name}: {size[0]}x{size[1]} px, calibration says "
                            f"{calib.width}x{calib.height}")
    if declared is not None:
        for key, have in (("n_images", len(images)), ("n_patches", len(patches))):
            if declared.get(key) != have:
                problems.append(f"{sd}: {RELEASE_JSON} says {key} = {declared.get(key)}, the tree has {have}")
    return counts


# ----------------------------------------------------------------------------------------------
# Provenance


def tile_inputs(city: str, tiles: Sequence[TileEntry], paths: list[str]) -> list[JsonObject]:
    """``release.json`` input entries of a sequence's ALS tiles: id, URL (credentials redacted), the
    sha256 of the file used (the index's, else computed) and the survey date: the index's
    ``survey_date`` where it gives one, else the LAS header's file creation date (``survey_date_source``
    says which; producers often write the acquisition day there, sometimes the processing day)."""
    from agloc.io.digest import sha256_file
    from agloc.io.las import las_creation_date

    out = []
    for t, p in zip(tiles, paths, strict=True):
        e = {"kind": "tile", "city": city, "id": t.id, "url": redact_text(t.url),
             "sha256": t.sha256 or sha256_file(p)}
        date, source = t.survey_date, "tile_index"
        if not date:
            date, source = las_creation_date(p), "las_header"
        if date:
            e["survey_date"], e["survey_date_source"] = date, source
        out.append(e)
    return out


def release_inputs(cities: list[CityConfig], tiles: list[JsonObject]) -> list[JsonObject]:
    """Every input of a release once: the tiles (first mention of each city/id) and each sequence's bag
    with its sha256 (source and licence are filled in from the city files when the release is written)."""
    from agloc.io.digest import sha256_file

    out: list[JsonObject] = []
    seen: set[tuple[str, str]] = set()
    for t in tiles:
        if (t["city"], t["id"]) not in seen:
            seen.add((t["city"], t["id"]))
            out.append(t)
    for city in cities:
        for s in city.sequences:
            bag = Path(city.resolve(s.bag))
            out.append({"kind": "bag", "city": city.name, "sequence": s.name, "path": bag.name,
                        "sha256": sha256_file(bag)})
    return out
