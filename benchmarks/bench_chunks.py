"""Chunked against unchunked odometry on one synthetic city, side by side in one run (issue 19 item 3).

    .venv/bin/python benchmarks/bench_chunks.py [--length-m 300] [--seed 3] [--chunk-m 100]
        [--workers 2] [--out /tmp/agloc-bench-chunks] [--keep-city]

Builds the city's sequence without Prefect (``agloc.build.pipeline.run_sequence``: the LocalRunner runs
the chunks on ``--workers`` threads) once per setting, ``chunk_length_m: 0`` (one chain) and each
``--chunk-m``, and prints per setting: the odometry stage's wall time, its critical path with a
worker per chunk (the longest chunk plus the join), the chunks, the worst disagreement of two
chunks over an overlap, and the released image poses against the truth (position mean / max, m;
rotation mean / max, deg) next to the accuracy bars (0.03 / 0.10 m, 0.03 / 0.15 deg).
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

# ruff: noqa: E402
import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
BARS = {"pos_mean": 0.03, "pos_max": 0.10, "rot_mean": 0.03, "rot_max": 0.15}


def city_variant(city: Path, chunk_m: float) -> Path:
    """A copy of the city file beside it with ``processing.odometry.chunk_length_m`` set."""
    doc = yaml.safe_load((city / "city.yaml").read_text())
    doc.setdefault("processing", {}).setdefault("odometry", {})["chunk_length_m"] = float(chunk_m)
    out = city / f"city-chunk{int(chunk_m)}.yaml"
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def build(city: Path, chunk_m: float, out: Path, workers: int) -> dict[str, Any]:
    from agloc.bench.evaluation import (
        load_release_trajectory,
        position_errors,
        reference_at,
        rotation_errors_deg,
    )
    from agloc.build.context import SequenceContext
    from agloc.build.pipeline import run_sequence

    tag = f"chunk{int(chunk_m)}"
    work, rel = out / "work" / tag, out / "releases" / tag
    shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(rel, ignore_errors=True)
    ctx = SequenceContext(city_variant(city, chunk_m), "seq01", work)
    t0 = time.perf_counter()
    b = run_sequence(ctx, rel, workers=workers)
    build_s = time.perf_counter() - t0
    seq = rel / "synthetic" / "seq01"
    est = load_release_trajectory(seq)
    ref = reference_at(city / "truth", "seq01", est.stamps)
    pe, re = position_errors(est, ref), rotation_errors_deg(est, ref)
    odo = b.odometry
    return {"setting": "one chain" if chunk_m <= 0 else f"{chunk_m:g} m chunks", "chunks": odo.chunks,
            "odometry_s": b.timings["odometry"], "critical_s": odo.critical_path_s,
            "chunk_s": odo.chunk_time_s, "overlap_m": odo.overlap_position_m or 0.0,
            "overlap_deg": odo.overlap_rotation_deg or 0.0, "keyframes": odo.keyframes,
            "build_s": build_s, "images": int(len(pe)), "pos_mean": float(pe.mean()), "pos_max": float(pe.max()),
            "rot_mean": float(re.mean()), "rot_max": float(re.max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--length-m", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--chunk-m", default="100", help="comma-separated chunk lengths to compare with one chain, m")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--camera-rate-hz", type=float, default=5.0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/agloc-bench-chunks"))
    ap.add_argument("--city", type=Path, help="an existing synthetic city folder (instead of simulating one)")
    ap.add_argument("--keep-city", action="store_true", help="reuse the city simulated before in --out")
    args = ap.parse_args()

    city = args.city or args.out / f"city-{int(args.length_m)}m-seed{args.seed}"
    if args.city is None and not (args.keep_city and (city / "city.yaml").is_file()):
        shutil.rmtree(city, ignore_errors=True)
        subprocess.run([sys.executable, "-m", "agloc.cli", "synth", "--out", str(city), "--length-m",
                        str(args.length_m), "--seed", str(args.seed), "--camera-rate-hz", str(args.camera_rate_hz)],
                       check=True, cwd=ROOT)
    rows = [build(city, m, args.out, args.workers)
            for m in [0.0, *(float(x) for x in args.chunk_m.split(",") if x.strip())]]
    print(f"\n{city}: {args.workers} worker(s)")
    head = (f"{'setting':<16}{'chunks':>7}{'odometry s':>11}{'critical s':>11}{'overlap m/deg':>15}"
            f"{'pos mean/max m':>17}{'rot mean/max deg':>19}{'build s':>9}")
    print(head)
    for r in rows:
        print(f"{r['setting']:<16}{r['chunks']:>7}{r['odometry_s']:>11.1f}{r['critical_s']:>11.1f}"
              f"{r['overlap_m']:>8.4f}/{r['overlap_deg']:<6.4f}{r['pos_mean']:>9.4f}/{r['pos_max']:<7.4f}"
              f"{r['rot_mean']:>10.4f}/{r['rot_max']:<8.4f}{r['build_s']:>9.1f}")
    print("chunk times, s: " + "; ".join(f"{r['setting']}: {', '.join(f'{t:.1f}' for t in r['chunk_s'])}"
                                        for r in rows))
    ok = all(r[k] <= v for r in rows for k, v in BARS.items())
    print(f"accuracy bars {BARS}: {'met' if ok else 'NOT met'} by every setting; "
          f"max |chunked - one chain| position mean "
          f"{max(abs(r['pos_mean'] - rows[0]['pos_mean']) for r in rows):.4f} m")


if __name__ == "__main__":
    main()
