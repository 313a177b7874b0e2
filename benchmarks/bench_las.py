"""LAZ read + reproject throughput (points/s) next to laspy's own raw decode of the same file.

    .venv/bin/python benchmarks/bench_las.py [--points 2000000] [--repeat 3] [--file some.laz]

Without ``--file`` a seeded synthetic tile is written (LAS 1.4 pf6, LAZ, EPSG:32650) in a temporary
folder. "raw decode" is ``laspy.read`` (decompress every point, nothing else); "agloc" is
``read_las_enu`` (streamed decode, scaled coordinates, CRS -> ECEF -> ENU with pyproj, classes kept).
Goal: agloc >= 60 % of raw decode.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _best(fn, repeat: int) -> float:  # noqa: ANN001 - a benchmark helper
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    import laspy

    from agloc.geo import EnuFrame
    from agloc.io.las import check_las_header, read_las_enu, write_las

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=2_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--file", type=Path, default=None, help="an existing LAS/LAZ file with a CRS")
    ap.add_argument("--chunk", type=int, default=2_000_000)
    ap.add_argument("--crs", default=None, help="CRS for a file without a usable one (lone-star: EPSG:32612)")
    args = ap.parse_args()

    frame = EnuFrame(22.30, 114.17, 0.0)
    with tempfile.TemporaryDirectory(prefix="agloc-bench-") as tmp:
        path = args.file
        if path is None:
            rng = np.random.default_rng(0)
            centre = frame.enu_to_crs(np.zeros((1, 3)), "EPSG:32650")[0]
            n = args.points
            pts = centre + np.column_stack([rng.uniform(-500, 500, n), rng.uniform(-500, 500, n),
                                            rng.uniform(0, 40, n)])
            path = Path(tmp) / "bench.laz"
            write_las(path, pts, rng.choice(np.array([1, 2, 6], np.uint8), n), crs="EPSG:32650")
        else:
            from pyproj import CRS, Transformer

            from agloc.io.las import las_crs

            with laspy.open(path) as r:
                c = (r.header.mins + r.header.maxs) / 2
            src = CRS(args.crs) if args.crs else CRS(las_crs(path))
            lon, lat = Transformer.from_crs(src, "EPSG:4326", always_xy=True).transform(c[0], c[1])
            frame = EnuFrame(lat, lon, 0.0)
        n = check_las_header(path).point_count
        t_raw = _best(lambda: laspy.read(path), args.repeat)
        t_xyz = _best(lambda: laspy.read(path).xyz, args.repeat)
        t_agloc = _best(lambda: read_las_enu(path, frame, chunk_size=args.chunk, crs_fallback=args.crs), args.repeat)
        print(f"file: {path} ({n} points, {path.stat().st_size / 1e6:.1f} MB), laz backend "
              f"{laspy.LazBackend.detect_available()[0].name}")
        print(f"laspy raw decode (laspy.read):          {n / t_raw / 1e6:7.2f} Mpts/s  ({t_raw:.3f} s)")
        print(f"laspy decode + scaled xyz:              {n / t_xyz / 1e6:7.2f} Mpts/s  ({t_xyz:.3f} s)")
        print(f"agloc read_las_enu (decode+reproject):  {n / t_agloc / 1e6:7.2f} Mpts/s  ({t_agloc:.3f} s)")
        print(f"agloc / raw decode: {t_raw / t_agloc:.0%} (goal >= 60 %)")


if __name__ == "__main__":
    main()
