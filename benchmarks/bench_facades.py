"""How far the completed ALS façades lie from the walls a street scanner sees (prints a table per drive).

    .venv/bin/python benchmarks/bench_facades.py OUT [OUT ...]

OUT is a ``bench_accuracy.py --out`` folder (``--keep-city``: a city folder with ``truth/`` beside each
drive's work root under ``OUT/work/``). For every built drive, the non-ground points of every second submap
are put into the map at the truth's pose of their anchor (``agloc.bench.evaluation.reference_lidar``: the
ALS offset included, so the release's frame) and matched to the nearest completed façade point of the
drive's ALS features (``kind`` façade, within 0.6 m). The signed distance along that façade's outward
normal is positive where the scanned wall lies outside the completed one.

Why: the registration aligns the submaps' walls to these façades, so a façade off its wall moves every
submap that sees it, and a shift shared by the walls of a street is an error shared by all its
registrations. Printed per drive: the points matched, the median and the mean (within 0.4 m) of the
signed distance, the median and 90th percentile of its size, and the share beyond 0.1 m; then pooled.
Nothing here is asserted; the synthetic town's accuracy tests are in ``tests/``.
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agloc.als.cells import CellStore  # noqa: E402
from agloc.als.features import KIND_FACADE  # noqa: E402
from agloc.bench.evaluation import reference_lidar  # noqa: E402
from agloc.build.steps import SequenceContext, load_odometry  # noqa: E402
from agloc.frontend.odometry import load_points_and_ground  # noqa: E402

MATCH_M = 0.6
"""Farther than this from every completed façade a wall point is not counted (a wall the ALS has no
façade for: a building of one epoch only, a wall below the façade's minimum height)."""


def signed_offsets(city: Path, work: Path, sequence: str = "seq01", every: int = 2) -> np.ndarray:
    """(M,) m: the signed distance of each matched wall point of the drive to its nearest façade."""
    ctx = SequenceContext(city / "city.yaml", sequence, work)
    store = CellStore(ctx.layout.als_features)
    f = store.read_all(("points", "normals", "kind"))
    facade = f["kind"] == KIND_FACADE
    pts, nrm = f["points"][facade], f["normals"][facade].astype(np.float64)
    if len(pts) == 0:
        return np.zeros(0)
    tree = cKDTree(pts)
    stamps = load_odometry(ctx).keyframes.stamps
    out = []
    for path in sorted(ctx.layout.submaps.glob("*.npz"))[::every]:
        points_anchor, ground = load_points_and_ground(path, "points_anchor", "submap")
        with np.load(path) as z:
            anchor = int(z["anchor"])
        T_map_anchor = reference_lidar(city / "truth", sequence, stamps[[anchor]]).poses[0]
        q = points_anchor[~ground].astype(np.float64) @ T_map_anchor[:3, :3].T + T_map_anchor[:3, 3]
        dist, idx = tree.query(q, k=1, distance_upper_bound=MATCH_M)
        ok = np.isfinite(dist)
        out.append(np.einsum("ij,ij->i", q[ok] - pts[idx[ok]], nrm[idx[ok]]))
    return np.concatenate(out) if out else np.zeros(0)


def row(name: str, s: np.ndarray) -> str:
    a = np.abs(s)
    if len(s) == 0:
        return f"| {name} | 0 | | | | | |"
    return (f"| {name} | {len(s) / 1000:.0f}k | {1000 * np.median(s):+.0f} | {1000 * s[a < 0.4].mean():+.1f} | "
            f"{1000 * np.median(a):.0f} | {1000 * np.quantile(a, 0.9):.0f} | {100 * np.mean(a > 0.1):.1f} % |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", nargs="+", type=Path, help="bench_accuracy.py --out folders (built with --keep-city)")
    args = ap.parse_args()
    print("| drive | wall points | signed median (mm) | signed mean, within 0.4 m (mm) | size median (mm) | "
          "size p90 (mm) | beyond 0.1 m |")
    print("|---|---|---|---|---|---|---|")
    pooled = []
    for out in args.out:
        for work in sorted(p for p in (out / "work").iterdir() if p.is_dir()):
            city = out / work.name
            if not (city / "truth").is_dir():
                continue
            s = signed_offsets(city, work)
            pooled.append(s)
            print(row(work.name, s), flush=True)
    if pooled:
        print(row("**pooled**", np.concatenate(pooled)))


if __name__ == "__main__":
    main()
