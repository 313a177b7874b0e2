"""LAZ read + reproject throughput (points/s) next to laspy's own raw decode of the same file.

    .venv/bin/python benchmarks/bench_las.py [--points 2000000] [--repeat 5] [--file some.laz]

Without ``--file`` a seeded synthetic tile is written (LAS 1.4 pf6, LAZ, EPSG:32650) in a temporary
folder. "raw decode" is ``laspy.read`` (decompress every point, nothing else); "agloc" is
``read_las_enu`` (streamed decode of the fields it keeps, scaled coordinates, CRS -> city ENU through
the checked tile polynomial or PROJ, classes kept). Goal: agloc >= 60 % of raw decode.

Fair comparison: the same file, the same laspy LAZ backend (the one laspy picks, printed), measured
alternately raw / agloc in one process so that load from other processes hits both alike; each pair's
ratio is printed, then the best of N of each and the median pair ratio. CPU seconds
(``time.process_time``, all threads) are printed too: lazrs decodes on all cores (rayon; set
``RAYON_NUM_THREADS`` or run under ``taskset`` to change that), so wall time depends on how many
cores are free while CPU time does not.
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


def _timed(fn: Callable[[], object]) -> tuple[float, float]:
    """(wall s, CPU s of all threads) of one call."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    import laspy

    from agloc.geo import EnuFrame
    from agloc.io.las import _cached_polynomial, _needed_fields, check_las_header, read_las_enu, write_las

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=2_000_000)
    ap.add_argument("--repeat", type=int, default=5, help="alternating raw / agloc pairs")
    ap.add_argument("--file", type=Path, default=None, help="an existing LAS/LAZ file with a CRS")
    ap.add_argument("--chunk", type=int, default=2_000_000)
    ap.add_argument("--crs", default=None, help="CRS for a file without a usable one (lone-star: EPSG:32612)")
    ap.add_argument("--exact", action="store_true", help="also time read_las_enu(exact=True) (PROJ for every point)")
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
        def agloc() -> object:
            _cached_polynomial.cache_clear()  # fit the tile polynomial every time, as for a new tile
            return read_las_enu(path, frame, chunk_size=args.chunk, crs_fallback=args.crs)

        runs: dict[str, Callable[[], object]] = {
            "raw": lambda: laspy.read(path),
            "agloc": agloc,
            "xyz": lambda: laspy.read(path).xyz,
            "fields": lambda: laspy.read(path, decompression_selection=_needed_fields()),
        }
        if args.exact:
            runs["exact"] = lambda: read_las_enu(path, frame, chunk_size=args.chunk, crs_fallback=args.crs,
                                                 exact=True)
        for fn in runs.values():  # warm-up: imports, the PROJ database and its transformers
            fn()
        times: dict[str, list[tuple[float, float]]] = {k: [] for k in runs}
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        print(f"file: {path} ({n} points, {path.stat().st_size / 1e6:.1f} MB), laz backend "
              f"{laspy.LazBackend.detect_available()[0].name}, {cores} cores usable, "
              f"RAYON_NUM_THREADS={os.environ.get('RAYON_NUM_THREADS', 'unset')}")
        for i in range(args.repeat):
            for k, fn in runs.items():
                times[k].append(_timed(fn))
            (wr, cr), (wa, ca) = times["raw"][-1], times["agloc"][-1]
            print(f"pair {i + 1}: raw {wr:.3f} s ({cr:.3f} s CPU), agloc {wa:.3f} s ({ca:.3f} s CPU): "
                  f"agloc / raw {wr / wa:.0%} wall, {cr / ca:.0%} CPU")
        best = {k: min(w for w, _ in v) for k, v in times.items()}
        best_cpu = {k: min(c for _, c in v) for k, v in times.items()}
        labels = {"raw": "laspy raw decode (laspy.read)", "xyz": "laspy decode + scaled xyz",
                  "fields": "laspy decode of agloc's fields only", "agloc": "agloc read_las_enu (decode+ENU)",
                  "exact": "agloc read_las_enu(exact=True)"}
        for k in runs:
            print(f"{labels[k] + ':':40s}{n / best[k] / 1e6:7.2f} Mpts/s  (best {best[k]:.3f} s, "
                  f"{best_cpu[k]:.3f} s CPU)")
        pair = [r[0] / a[0] for r, a in zip(times["raw"], times["agloc"], strict=True)]
        print(f"agloc / raw decode: {best['raw'] / best['agloc']:.0%} best of {args.repeat}, "
              f"{np.median(pair):.0%} median pair, {best_cpu['raw'] / best_cpu['agloc']:.0%} CPU "
              "(goal >= 60 %)")


if __name__ == "__main__":
    main()
