"""ALS points and features stored by square plan cell, read back by region.

A sequence's ALS corridor and its registration features grow with the length of the drive; held
whole, they put a 2 km sequence's feature extraction at 2.6 GiB and its registration target at
2.1 GiB (measured on the synthetic city), and a 10 km one past any worker's memory. Stored by cell
they are written a tile (or a streaming region) at a time and read back a region at a time, so a
worker holds what its region needs, whatever the city's size.

On disk a store is a folder: one raw little-endian file per column (``<name>.bin``, rows in the order
written, each written part sorted by cell) and ``index.npz``, which lists per part and cell the rows'
offset and count, the columns' dtypes and widths, the cell size and each column file's sha256 (so a
cache that hashes the index hashes the data). The folder is written under a temporary name and
renamed, so a store is either whole or absent. Columns are read through ``numpy.memmap`` and copied
out cell by cell: nothing but the cells asked for is read.

Cells are aligned on multiples of ``cell_m`` in the city ENU frame; with ``cell_m`` a multiple of
every voxel size the registration uses (2, 1, 0.5, 0.25 m), a union of cells cuts no voxel, so a
target prepared on it downsamples exactly as the whole corridor's would.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import uuid
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from agloc.errors import AglocError

FORMAT = "agloc-cell-store-1"
INDEX = "index.npz"
_X_OFFSET = 1 << 30  # keys stay positive int64: (i + 2^30) << 32 | (j + 2^31), |i| < 2^30 cells
_Y_OFFSET = 1 << 31


def cell_keys(xy: np.ndarray, cell_m: float) -> np.ndarray:
    """(N,) int64 key of each point's cell; xy: (N, 2) ENU metres."""
    ij = np.floor(np.asarray(xy, dtype=np.float64) / cell_m).astype(np.int64)
    return ij_keys(ij)


def key_ij(keys: np.ndarray) -> np.ndarray:
    """(K, 2) integer cell indices of (K,) keys (cell (i, j) spans [i, i+1) x [j, j+1) cells)."""
    k = np.asarray(keys, dtype=np.int64)
    return np.column_stack([(k >> 32) - _X_OFFSET, (k & 0xFFFFFFFF) - _Y_OFFSET])


def ij_keys(ij: np.ndarray) -> np.ndarray:
    """(K,) keys of (K, 2) integer cell indices."""
    a = np.asarray(ij, dtype=np.int64).reshape(-1, 2)
    return ((a[:, 0] + _X_OFFSET) << 32) | (a[:, 1] + _Y_OFFSET)


def dilate(keys: Iterable[int] | np.ndarray, cells: int) -> np.ndarray:
    """Sorted unique keys of the cells within ``cells`` cells (Chebyshev) of ``keys``."""
    k = np.unique(np.fromiter(keys, dtype=np.int64) if not isinstance(keys, np.ndarray) else keys)
    if cells <= 0 or len(k) == 0:
        return k
    ij = key_ij(k)
    r = np.arange(-cells, cells + 1)
    off = np.stack(np.meshgrid(r, r, indexing="ij"), axis=-1).reshape(-1, 2)
    return np.unique(ij_keys((ij[:, None, :] + off[None, :, :]).reshape(-1, 2)))


class CellStoreWriter:
    """Writes a store part by part (a tile, a region); ``close`` makes it visible at ``folder``.

    columns: name -> (dtype, width) with width 0 for a 1-D column. ``xy_column`` is the (N, >=2)
    column whose first two components place a row in its cell. attrs: numbers kept in the index
    (a feature store's ALS spacing).
    """

    def __init__(self, folder: str | Path, cell_m: float, columns: dict[str, tuple[str, int]],
                 xy_column: str = "points", attrs: dict[str, float] | None = None) -> None:
        if cell_m <= 0:
            raise AglocError(f"{folder}: cell size must be positive, got {cell_m}")
        if xy_column not in columns:
            raise AglocError(f"{folder}: the position column {xy_column!r} is not among {sorted(columns)}")
        self.folder = Path(folder)
        self.cell_m = float(cell_m)
        self.columns = dict(columns)
        self.xy_column = xy_column
        self.attrs = {k: float(v) for k, v in (attrs or {}).items()}
        self.tmp = self.folder.with_name(f".{self.folder.name}.{uuid.uuid4().hex[:8]}.tmp")
        self.tmp.mkdir(parents=True)
        self._files = {n: open(self.tmp / f"{n}.bin", "wb") for n in self.columns}  # noqa: SIM115
        self._hash = {n: hashlib.sha256() for n in self.columns}
        self._ranges: list[tuple[int, int, int, int]] = []  # part, key, offset, count
        self.n_rows = 0
        self.n_parts = 0
        self._lo = np.full(2, np.inf)
        self._hi = np.full(2, -np.inf)

    def add(self, cols: dict[str, np.ndarray]) -> None:
        """One part: every column with the same number of rows; rows are sorted by cell here."""
        if set(cols) != set(self.columns):
            raise AglocError(f"{self.folder}: a part has columns {sorted(cols)}, the store {sorted(self.columns)}")
        xy = np.asarray(cols[self.xy_column])[:, :2]
        n = len(xy)
        for name, (_dtype, width) in self.columns.items():
            shape = (n, width) if width else (n,)
            if np.asarray(cols[name]).shape != shape:
                raise AglocError(f"{self.folder}: column {name!r} has shape {np.asarray(cols[name]).shape}, "
                                 f"expected {shape}")
        part = self.n_parts
        self.n_parts += 1
        if n == 0:
            return
        keys = cell_keys(xy, self.cell_m)
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
        counts = np.diff(np.r_[starts, n])
        for s, c in zip(starts.tolist(), counts.tolist(), strict=True):
            self._ranges.append((part, int(keys[s]), self.n_rows + s, c))
        for name, (dtype, _w) in self.columns.items():
            data = np.ascontiguousarray(np.asarray(cols[name])[order], dtype=np.dtype(dtype).newbyteorder("<"))
            b = data.tobytes()
            self._files[name].write(b)
            self._hash[name].update(b)
        self._lo = np.minimum(self._lo, xy.min(axis=0))
        self._hi = np.maximum(self._hi, xy.max(axis=0))
        self.n_rows += n

    def close(self) -> Path:
        """Write the index, then move the folder into place (replacing an older store there)."""
        for f in self._files.values():
            f.close()
        r = np.asarray(self._ranges, dtype=np.int64).reshape(-1, 4)
        names = list(self.columns)
        np.savez(self.tmp / INDEX, format=np.array(FORMAT), cell_m=np.float64(self.cell_m),
                 n_rows=np.int64(self.n_rows), n_parts=np.int64(self.n_parts),
                 part=r[:, 0], key=r[:, 1], offset=r[:, 2], count=r[:, 3],
                 names=np.array(names), dtypes=np.array([np.dtype(self.columns[n][0]).str for n in names]),
                 widths=np.array([self.columns[n][1] for n in names], dtype=np.int64),
                 sha256=np.array([self._hash[n].hexdigest() for n in names]),
                 bounds=np.r_[self._lo, self._hi] if self.n_rows else np.zeros(4),
                 xy_column=np.array(self.xy_column),
                 attrs_keys=np.array(list(self.attrs), dtype=str),
                 attrs_values=np.array(list(self.attrs.values()), dtype=np.float64))
        if self.folder.exists():
            old = self.folder.with_name(f".{self.folder.name}.{uuid.uuid4().hex[:8]}.old")
            os.replace(self.folder, old)
            os.replace(self.tmp, self.folder)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self.tmp, self.folder)
        return self.folder / INDEX

    def abort(self) -> None:
        """Drop what was written (an error part-way leaves no store behind)."""
        for f in self._files.values():
            f.close()
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> CellStoreWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class CellStore:
    """A store written by :class:`CellStoreWriter`, opened by its folder or its ``index.npz``."""

    def __init__(self, path: str | Path) -> None:
        p = Path(path)
        self.folder = p.parent if p.name == INDEX else p
        index = self.folder / INDEX
        try:
            with np.load(index, allow_pickle=False) as z:
                if str(z["format"]) != FORMAT:
                    raise AglocError(f"{index}: not an agloc cell store (format {z['format']!s})")
                self.cell_m = float(z["cell_m"])
                self.n_rows = int(z["n_rows"])
                self._key = z["key"].astype(np.int64)
                self._offset = z["offset"].astype(np.int64)
                self._count = z["count"].astype(np.int64)
                names = [str(n) for n in z["names"]]
                self.columns = {n: (str(d), int(w)) for n, d, w in zip(names, z["dtypes"], z["widths"], strict=True)}
                self.bounds = tuple(float(v) for v in z["bounds"])
                self.xy_column = str(z["xy_column"])
                self.attrs = {str(k): float(v) for k, v in zip(z["attrs_keys"], z["attrs_values"], strict=True)}
        except FileNotFoundError:
            raise AglocError(f"{index}: ALS cell store not found; run the ALS stage again") from None
        except (KeyError, ValueError, OSError) as exc:
            raise AglocError(f"{index}: unreadable ALS cell store ({exc}); run the ALS stage again") from None
        for n, (dtype, width) in self.columns.items():
            f = self.folder / f"{n}.bin"
            want = self.n_rows * np.dtype(dtype).itemsize * max(width, 1)
            size = f.stat().st_size if f.is_file() else -1
            if size != want:
                raise AglocError(f"{f}: {size} bytes where the index says {want}; the store is damaged, "
                                 "run the ALS stage again")
        order = np.argsort(self._key, kind="stable")
        self._key, self._offset, self._count = self._key[order], self._offset[order], self._count[order]

    def cell_counts(self) -> dict[int, int]:
        """Rows per cell key."""
        keys, inv = np.unique(self._key, return_inverse=True)
        return dict(zip(keys.tolist(), np.bincount(inv, weights=self._count).astype(np.int64).tolist(), strict=True))

    def keys(self) -> np.ndarray:
        """Sorted unique keys of the cells holding rows."""
        return np.unique(self._key)

    def _memmap(self, name: str) -> np.memmap:
        dtype, width = self.columns[name]
        shape = (self.n_rows, width) if width else (self.n_rows,)
        return np.memmap(self.folder / f"{name}.bin", dtype=np.dtype(dtype), mode="r", shape=shape)

    def read_cells(self, keys: Sequence[int] | np.ndarray, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """The rows of the cells ``keys`` (unknown cells add nothing), as in-memory copies."""
        want = np.unique(np.asarray(keys, dtype=np.int64))
        lo = np.searchsorted(self._key, want, side="left")
        hi = np.searchsorted(self._key, want, side="right")
        sel = np.concatenate([np.arange(a, b) for a, b in zip(lo.tolist(), hi.tolist(), strict=True)]) \
            if len(want) else np.zeros(0, np.int64)
        sel = np.sort(sel.astype(np.int64))
        offs, cnts = self._offset[sel], self._count[sel]
        n = int(cnts.sum())
        out: dict[str, np.ndarray] = {}
        for name in (list(names) if names is not None else list(self.columns)):
            dtype, width = self.columns[name]
            if n == 0:  # nothing to read (an empty file cannot be mapped)
                out[name] = np.zeros((0, width) if width else (0,), dtype=np.dtype(dtype).newbyteorder("="))
                continue
            mm = self._memmap(name)
            dst = np.empty((n, *mm.shape[1:]), dtype=mm.dtype.newbyteorder("="))
            pos = 0
            for o, c in zip(offs.tolist(), cnts.tolist(), strict=True):
                dst[pos:pos + c] = mm[o:o + c]
                pos += c
            out[name] = dst
            del mm
        return out

    def box_keys(self, box: tuple[float, float, float, float]) -> np.ndarray:
        """Keys of the stored cells overlapping box (xmin, ymin, xmax, ymax)."""
        x0, y0, x1, y1 = box
        ij = key_ij(self.keys())
        c = self.cell_m
        m = (ij[:, 0] * c < x1) & ((ij[:, 0] + 1) * c > x0) & (ij[:, 1] * c < y1) & ((ij[:, 1] + 1) * c > y0)
        return ij_keys(ij[m])

    def read_box(self, box: tuple[float, float, float, float], names: Iterable[str] | None = None
                 ) -> dict[str, np.ndarray]:
        """The rows whose position lies inside box (xmin <= x < xmax, ymin <= y < ymax)."""
        wanted = list(self.columns) if names is None else list(dict.fromkeys([*names, self.xy_column]))
        cols = self.read_cells(self.box_keys(box), names=wanted)
        xy = cols[self.xy_column][:, :2]
        x0, y0, x1, y1 = box
        m = (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)
        keep = set(self.columns if names is None else names)
        return {k: v[m] for k, v in cols.items() if k in keep}

    def read_all(self, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Every row (a small store, a whole-corridor consumer)."""
        return self.read_cells(self.keys(), names=names)


def points_cells(xy: np.ndarray, cell_m: float, margin_m: float) -> np.ndarray:
    """Sorted keys of the cells holding ``xy`` (N, 2) ENU metres and every cell within ``margin_m``.

    The margin is rounded up to whole cells, so every place within ``margin_m`` of a point is covered.
    """
    return dilate(np.unique(cell_keys(xy, cell_m)), int(np.ceil(max(margin_m, 0.0) / cell_m)))


def plan_windows(needs: Sequence[np.ndarray], counts: dict[int, int], max_points: int) -> list[np.ndarray]:
    """One window (sorted cell keys) per need, consecutive needs sharing one while it holds at most
    ``max_points`` rows (``counts``: rows per cell).

    Submaps come in travel order and neighbours cover mostly the same cells, so a window prepared
    once serves several of them; the bound keeps a worker's target the same size whatever the
    length of the sequence. A single need above the bound gets a window of its own.
    """
    out: list[np.ndarray] = [np.zeros(0, np.int64)] * len(needs)

    def size(keys: np.ndarray) -> int:
        return int(sum(counts.get(int(k), 0) for k in keys.tolist()))

    group: list[int] = []
    union = np.zeros(0, np.int64)
    for i, need in enumerate(needs):
        grown = np.union1d(union, need)
        if group and size(grown) > max_points:
            for g in group:
                out[g] = union
            group, grown = [], np.asarray(need, dtype=np.int64)
        group.append(i)
        union = grown
    for g in group:
        out[g] = union
    return out
