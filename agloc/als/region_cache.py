"""A content-keyed cache of the ALS features of streaming regions, shared by every sequence of a work root.

The features of one region core (``agloc.als.features.extract_als_features_streaming``) are a pure
function of the points and classes of its window (core plus margin), the core's bounds, the feature
parameters and the feature code. The cache keys a region's result on the sha256 of exactly those,
so a rebuild after a change outside the feature code, a new release of the same drive, or another
sequence whose window holds the same points gets the region back from disk instead of recomputing it,
whatever sequence, release or version asks, and a changed input can never be served a stale result.

With ``als.feature_area: corridor`` (the default) the window is the corridor's points (those within
``als.buffer_m`` of the sequence's trajectory) inside the region's window, so an entry serves another
sequence only where both corridors hold the same points there: the same drive built again, in another
city file or release. A different drive over the same tiles has another corridor edge inside nearly
every window (a 310 m window is wider than the 200 m corridor), and misses. With ``regions`` a window
holds every point of the tiles it touches, on a grid fixed in the city frame (``agloc.als.regions``),
so every drive over a region finds the first one's entry.

On disk: ``<folder>/<key[:2]>/<key>.npz``, uncompressed, written under a temporary name and renamed
(two builds writing the same entry at once both leave a whole file). Nothing evicts entries; the
folder can be deleted at any time (the next build recomputes what it needs).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import io
import logging
import zipfile
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from agloc.io.atomic import write_bytes_atomic

log = logging.getLogger(__name__)

FORMAT = "agloc-als-region-1"

CODE_MODULES = ("agloc.als.features", "agloc.features")
"""The modules whose source computes a region's features (the cells store only moves them)."""

LIBRARIES = ("numpy", "scipy", "shapely", "open3d")
"""Libraries whose numerics the features depend on: their versions are part of the key."""


@cache
def code_version() -> str:
    """sha256 of the feature code's source and the versions of the libraries it computes with."""
    h = hashlib.sha256(FORMAT.encode())
    for name in CODE_MODULES:
        mod = importlib.import_module(name)
        h.update(name.encode())
        h.update(Path(str(mod.__file__)).read_bytes())
    for lib in LIBRARIES:
        try:
            v = importlib.metadata.version(lib)
        except importlib.metadata.PackageNotFoundError:
            v = "absent"
        h.update(f"{lib}={v}".encode())
    return h.hexdigest()


def _update(h: hashlib._Hash, a: np.ndarray) -> None:
    a = np.ascontiguousarray(a)
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.data.cast("B"))


class RegionCache:
    """Region results by content key in ``folder``; ``settings``: everything besides the window and
    the core that the features depend on (spacing, classes, parameters), as one string."""

    def __init__(self, folder: str | Path, settings: str) -> None:
        self.folder = Path(folder)
        self._salt = hashlib.sha256(f"{code_version()}|{settings}".encode()).digest()
        self.hits = 0
        self.misses = 0

    def key(self, core: tuple[float, float, float, float], points_enu: np.ndarray, classification: np.ndarray) -> str:
        """The entry's key. core: (xmin, ymin, xmax, ymax) ENU metres; points_enu: (N, 3) float64 and
        classification: (N,) of the region's window, in the order the features receive them."""
        h = hashlib.sha256(self._salt)
        _update(h, np.asarray(core, dtype=np.float64))
        _update(h, points_enu)
        _update(h, classification)
        return h.hexdigest()

    def _path(self, key: str) -> Path:
        return self.folder / key[:2] / f"{key}.npz"

    def get(self, key: str) -> dict[str, np.ndarray] | None:
        """The columns stored under ``key``, or None (absent, or unreadable: then recomputed and rewritten)."""
        p = self._path(key)
        try:
            with np.load(p, allow_pickle=False) as z:
                if str(z["format"]) != FORMAT:
                    raise ValueError(f"format {z['format']!s}")
                out = {n: z[n] for n in z.files if n != "format"}
        except FileNotFoundError:
            self.misses += 1
            return None
        except (KeyError, ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            log.warning("%s: unreadable ALS region cache entry (%s); computing it again", p, exc)
            self.misses += 1
            return None
        self.hits += 1
        return out

    def put(self, key: str, columns: dict[str, np.ndarray]) -> None:
        """Store ``columns`` (name -> array) under ``key``; a failed write is logged, never raised
        (the build has the result in hand)."""
        buf = io.BytesIO()
        arrays: dict[str, Any] = {"format": np.array(FORMAT), **columns}
        np.savez(buf, **arrays)
        try:
            p = self._path(key)
            p.parent.mkdir(parents=True, exist_ok=True)
            write_bytes_atomic(p, buf.getvalue())
        except OSError as exc:
            log.warning("%s: could not write the ALS region cache entry (%s)", self.folder, exc)
