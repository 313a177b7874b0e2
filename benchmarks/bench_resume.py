"""A build killed with SIGKILL part-way, then resumed: resume time / full build time, per odometry setting
(issue 19 item 3: chunks are the unit of resume; target <= 0.6 at a kill at 60 %).

    .venv/bin/python benchmarks/bench_resume.py --city /tmp/city400 [--chunk-m 0,100] [--kill-at 0.6]
        [--workers 2] [--out /tmp/agloc-bench-resume]

Per setting (``processing.odometry.chunk_length_m``; 0 is the single chain), side by side in one run
on one Prefect test server: a full ``agloc build`` from an empty work folder (wall time T), a second
build from an empty work folder killed (SIGKILL to its process group) at ``kill-at`` x T, and the same
command again, which resumes from the cache (wall time R). Prints T, R, R / T and the stage table's
"reused" column of the resumed build.
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()

# ruff: noqa: E402
import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_chunks import city_variant

ROOT = Path(__file__).resolve().parents[1]


def _build(city_file: Path, out: Path, work: Path, api_url: str, workers: int) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PREFECT_API_URL": api_url, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "agloc.cli", "build", str(city_file), "--out", str(out),
                             "--work", str(work), "--version", "0.1.0", "--workers", str(workers)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)


def _finish(proc: subprocess.Popen[bytes]) -> tuple[float, str]:
    t0 = time.perf_counter()
    text = proc.communicate()[0].decode(errors="replace")
    if proc.returncode != 0:
        raise SystemExit(f"build failed ({proc.returncode}):\n{text[-4000:]}")
    return time.perf_counter() - t0, text


def measure(city: Path, chunk_m: float, out: Path, api_url: str, kill_at: float, workers: int,
            in_odometry: bool = False, reuse_full: bool = False) -> dict[str, object]:
    city_file = city_variant(city, chunk_m)
    base = out / f"chunk{int(chunk_m)}"
    record = base / "full.json"
    if reuse_full and record.is_file():
        full_s = float(json.loads(record.read_text())["full_s"])
        for old in ("rel", "work"):
            shutil.rmtree(base / old, ignore_errors=True)
    else:
        shutil.rmtree(base, ignore_errors=True)
        t0 = time.perf_counter()
        _finish(_build(city_file, base / "full-rel", base / "full-work", api_url, workers))
        full_s = time.perf_counter() - t0
        record.write_text(json.dumps({"full_s": full_s}))
    t0 = time.perf_counter()
    proc = _build(city_file, base / "rel", base / "work", api_url, workers)
    if in_odometry:
        # kill_at of the full build's odometry after this build's odometry began (its first chunk folder)
        odo_s = float(json.loads(next((base / "full-work").rglob("timings.json")).read_text())["odometry"])
        while not any((base / "work").rglob("odometry/chunks/000")) and proc.poll() is None:
            time.sleep(0.05)
        time.sleep(kill_at * odo_s)
    else:
        time.sleep(kill_at * full_s)
    killed_at = time.perf_counter() - t0
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    chunks = sorted((base / "work").rglob("odometry/chunks/*/summary.json"))
    t0 = time.perf_counter()
    _, text = _finish(_build(city_file, base / "rel", base / "work", api_url, workers))
    resume_s = time.perf_counter() - t0
    rows = {m.group(1): m.group(2).strip() for m in re.finditer(r"^\W*(\w+)\s*│\s*[\d.]+\s*│([^│]*)│", text,
                                                              re.MULTILINE)}
    return {"setting": "one chain" if chunk_m <= 0 else f"{chunk_m:g} m chunks", "full_s": full_s,
            "killed_at": killed_at / full_s,
            "resume_s": resume_s, "ratio": resume_s / full_s, "chunks_done_at_kill": len(chunks),
            "reused": {k: v for k, v in rows.items() if k in ("ingest", "tiles", "odometry", "submaps",
                                                                "registration", "loops", "graph")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--city", type=Path, required=True, help="a synthetic city folder (agloc synth)")
    ap.add_argument("--chunk-m", default="0,100", help="comma-separated chunk lengths (0: one chain), m")
    ap.add_argument("--kill-at", type=float, default=0.6)
    ap.add_argument("--in-odometry", action="store_true", help="kill at --kill-at of the full build's odometry "
                    "time after the odometry began (the same point of its progress in every setting)")
    ap.add_argument("--reuse-full", action="store_true", help="take the full build's time from an earlier run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("/tmp/agloc-bench-resume"))
    args = ap.parse_args()
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        api = str(PREFECT_API_URL.value())
        rows = [measure(args.city, float(m), args.out, api, args.kill_at, args.workers, args.in_odometry,
                        args.reuse_full)
                for m in args.chunk_m.split(",") if m.strip()]
    where = "of the full build's odometry into the odometry" if args.in_odometry else "of the full build"
    print(f"\n{args.city}: killed at {args.kill_at:.0%} {where}, {args.workers} worker(s)")
    print(f"{'setting':<16}{'full s':>8}{'killed at':>10}{'resume s':>10}{'resume/full':>13}{'chunks done':>13}  reused")
    for r in rows:
        print(f"{r['setting']:<16}{r['full_s']:>8.1f}{r['killed_at']:>10.0%}{r['resume_s']:>10.1f}{r['ratio']:>13.2f}"
              f"{r['chunks_done_at_kill']:>13}  {r['reused']}")


if __name__ == "__main__":
    main()
