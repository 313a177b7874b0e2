"""The ALS targets the submaps register against: one window of feature cells per run of submaps.

A submap needs the feature cells its points cover (at its prior pose) and ``target_margin_m`` around
them; consecutive submaps share a window while the union holds at most ``target_max_points``
features (``agloc.als.cells.plan_windows``). The windows are deterministic, so every worker of a
build computes the same ones and reuses a target it prepared for the neighbouring submaps it gets.
Both the windows and the prepared targets are kept per process (``agloc.cache``), keyed by the
features and submaps files of the moment. Neighbouring windows share about half their cells (the
submaps' margins overlap): a cell's downsampled levels and thinned rows (``CellPrep``) are made once
and kept by the cell's content, so each cell is prepared once however many windows (or sequences whose
feature stores hold it alike: ``als.feature_area: regions``) hold it (1 km city: 0.68-0.70x the CPU of
the per-window preparation, docs/scaling.md); covariances and KD-trees span a window and are made per target.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agloc.cache import BoundedCache

if TYPE_CHECKING:
    from agloc.build.context import SequenceContext
    from agloc.frontend.registration import AlsTarget, CellPrep

TARGETS_KEPT = 3
"""Prepared windows a process keeps: registration threads on neighbouring windows share them, and two
sequences built at once in one process each keep theirs."""

CELLS_KEPT = 2048
"""Cells' prepared pieces a process keeps: two and a half windows' worth at the default 2 M points a window
(about 800 cells of 10 m each; a window shares most of its cells with the next), some 40 kB a cell
(1 km city: 39 kB on average, 155 kB at most), so about 80 MB."""

_CELLS: BoundedCache[tuple[bytes, str], CellPrep] = BoundedCache(CELLS_KEPT)
_WINDOWS: BoundedCache[str, dict[int, np.ndarray]] = BoundedCache(1)
_TARGETS: BoundedCache[tuple[str, bytes], AlsTarget] = BoundedCache(TARGETS_KEPT, one_at_a_time=True)
"""One target is prepared at a time: a thread pool starts its registrations at once, and each
preparing its own copy of a target exhausted the machine's memory when the target was the whole
corridor."""


def _store_stamp(path: Path) -> str:
    return f"{path}:{os.path.getmtime(path)}"


def target_windows(ctx: SequenceContext) -> dict[int, np.ndarray]:
    """Submap id -> the feature cells (sorted keys) of the ALS target it registers against."""
    stamp = f"{_store_stamp(ctx.layout.als_features)}|{_store_stamp(ctx.layout.submap_index)}"
    return _WINDOWS.get(stamp, lambda: _plan(ctx))


def _plan(ctx: SequenceContext) -> dict[int, np.ndarray]:
    from agloc.als.cells import CellStore, plan_windows, points_cells
    from agloc.io.work_files import read_submap_index

    p = ctx.city.processing.registration
    store = CellStore(ctx.layout.als_features)
    needs = []
    subs = read_submap_index(ctx.layout.submap_index)
    for sub in subs:
        with np.load(sub.path) as d:
            pts = d["points_anchor"].astype(np.float64)
        pts_map = pts @ sub.T_map_anchor[:3, :3].T + sub.T_map_anchor[:3, 3]
        needs.append(points_cells(pts_map[:, :2], store.cell_m, p.target_margin_m))
    windows = plan_windows(needs, store.cell_counts(), p.target_max_points)
    return {sub.id: w for sub, w in zip(subs, windows, strict=True)}


def target(ctx: SequenceContext, window: np.ndarray) -> AlsTarget:
    """The ALS target of one window of feature cells, prepared once per process and shared by its
    threads (the last ``TARGETS_KEPT`` windows are kept). Raises ``RegistrationError`` where the
    window holds too few features."""
    key = (_store_stamp(ctx.layout.als_features), np.asarray(window, dtype=np.int64).tobytes())
    return _TARGETS.get(key, lambda: _prepare(ctx, window))


def _prepare(ctx: SequenceContext, window: np.ndarray) -> AlsTarget:
    from agloc.als.cells import CellStore
    from agloc.als.features import features_of_cells
    from agloc.frontend.registration import prepare_target

    params = ctx.city.processing.registration
    # a piece depends on the cell's rows (their content, whichever store and sequence they come from) and on
    # what is made of them
    made_by = f"{params.voxel_schedule_m}|{params.use_facades}"

    def memo(digest: bytes, make: Callable[[], CellPrep]) -> CellPrep:
        return _CELLS.get((digest, made_by), make)

    return prepare_target(features_of_cells(CellStore(ctx.layout.als_features), window), params, memo=memo)


def clear() -> None:
    """Drop this process's prepared targets, cells and windows (a sequence's registrations are done)."""
    _TARGETS.clear()
    _CELLS.clear()
    _WINDOWS.clear()
