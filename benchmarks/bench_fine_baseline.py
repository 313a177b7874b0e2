"""Runtime and accuracy of the SfM + GICP fine-localization baseline, beside the paper's table.

    .venv/bin/python benchmarks/bench_fine_baseline.py RELEASE_DIR [--max-windows N] [--threads T]
    .venv/bin/python benchmarks/bench_fine_baseline.py --street   # the tests' ray-cast street, no release needed

Prints per-window status and time, then RRE/RTE mean ± std per region (agloc.bench.global_localization scoring)
for the estimates and for the initial poses, and the paper's figures.
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

import argparse
import sys
import tempfile
import time
from pathlib import Path

PAPER = {"Hong Kong": (4.06, 3.29, 2.87, 2.08), "Wuhan": (7.80, 2.21, 2.64, 1.25),
         "California": (14.54, 11.82, 4.59, 4.14)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("release", nargs="?", type=Path, help="release folder (agloc-X.Y.Z)")
    ap.add_argument("--street", action="store_true", help="run on the tests' synthetic street window instead")
    ap.add_argument("--max-windows", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--spacing-m", type=float, default=100.0)
    ap.add_argument("--scale-search", type=float, default=None, help="scale starts over x1/F..xF (default 2)")
    ap.add_argument("--scale-steps", type=int, default=None, help="scale starts (default 11; 1: the depth-ratio "
                    "scale alone)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from agloc.bench.baselines import sfm_icp

    if not sfm_icp.is_available():
        print("pycolmap is not installed (pip install pycolmap)", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory(prefix="bench-fine-") as tmp:
        release = args.release
        if args.street or release is None:
            sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
            from test_sfm_icp import write_street_release

            release = write_street_release(Path(tmp) / "release")
        extra = {k: v for k, v in (("scale_search", args.scale_search), ("scale_steps", args.scale_steps))
                 if v is not None}
        params = sfm_icp.BaselineParams(window_spacing_m=args.spacing_m, num_threads=args.threads, seed=args.seed,
                                        **extra)  # type: ignore[arg-type]
        t0 = time.perf_counter()
        report = sfm_icp.run_release(release, Path(tmp) / "fine.txt", params, max_windows=args.max_windows)
        wall = time.perf_counter() - t0
    for w in report.windows:
        print(f"{w.key:<40} {w.status:<12} {w.n_registered:>3}/{len(w.images):<3} images {w.n_points:>6} pts "
              f"scale {w.scale:7.3f} (from {w.scale_initial:7.3f}) agreement {w.icp_inlier_ratio:.2f} "
              f"camera {w.camera_height_m:4.2f} m above ground {w.seconds:6.1f} s"
              f"  RRE/RTE {w.errors.get('rre_deg_initial', float('nan')):5.2f}/{w.errors.get('rte_m_initial', float('nan')):4.2f}"
              f" -> {w.errors.get('rre_deg', float('nan')):5.2f}/{w.errors.get('rte_m', float('nan')):4.2f}")
    print()
    print(sfm_icp.format_table(report), end="")
    n = max(len(report.windows), 1)
    print(f"wall {wall:.1f} s for {len(report.windows)} window(s), {wall / n:.1f} s a window, "
          f"{args.threads} thread(s)")
    print("\npaper (section 6.2, Table I2P fine localization):")
    for region, (rre, rre_s, rte, rte_s) in PAPER.items():
        print(f"  {region:<12} RRE {rre:5.2f} ± {rre_s:5.2f} deg   RTE {rte:4.2f} ± {rte_s:4.2f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
