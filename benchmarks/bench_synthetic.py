"""Benchmark: simulate the default 1 km synthetic city and print wall time and peak memory.

Target (issue 3): a 1 km sequence with defaults in <= 3 minutes and <= 4 GiB peak memory on the
2-core build machine. Usage: ``.venv/bin/python benchmarks/bench_synthetic.py [--length-m 1000]
[--profile urbannav] [--out DIR]`` (a temporary folder, removed afterwards, by default).
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

import argparse
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--length-m", type=float, default=1000.0)
    ap.add_argument("--profile", default="urbannav")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="keep the city here (default: temporary)")
    args = ap.parse_args()

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _memory import PeakTreeMemory

    from agloc.synthetic import simulate

    out = args.out or Path(tempfile.mkdtemp(prefix="bench_synthetic_"))
    try:
        t0 = time.perf_counter()
        c0 = time.process_time()
        with PeakTreeMemory() as mem:
            s = simulate(out, length_m=args.length_m, seed=args.seed, profile=args.profile)
        wall = time.perf_counter() - t0
        cpu_main = time.process_time() - c0
        cpu_children = sum(resource.getrusage(resource.RUSAGE_CHILDREN)[:2])
        peak_gib = mem.peak_gib
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1024**2
        print(f"synthetic city: profile {args.profile}, {args.length_m:.0f} m drive ({s.duration_s:.0f} s)")
        print(f"  wall time       {wall:7.1f} s   (target <= 180 s)")
        print(f"  peak memory     {peak_gib:7.2f} GiB (target <= 4 GiB; this process and its render workers)")
        print(f"  CPU             {cpu_main + cpu_children:7.1f} s   ({cpu_main:.1f} s main, {cpu_children:.1f} s workers)")
        print(f"  output size     {size:7.0f} MiB")
        for stage, sec in s.timings.items():
            print(f"  stage {stage:<10} {sec:7.1f} s")
        for key, n in s.counts.items():
            print(f"  count {key:<28} {n}")
    finally:
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
