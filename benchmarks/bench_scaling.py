"""Cost per kilometre as a release grows (issue 19): a reference city of ``--reference-km`` and a
release of ``--cities`` cities of ``--km-per-city`` each, built one after the other in this run with
the same command (``agloc build``, thread runner, ephemeral Prefect server, verification included),
and printed per km: wall time, CPU time (every process of the build, children included), the peak
memory of the build's process tree and of its largest single process (a worker's own memory).

    .venv/bin/python benchmarks/bench_scaling.py [--km-per-city 2] [--cities 2] [--reference-km 1]
        [--out /tmp/agloc-bench-scaling] [--keep-city] [--simulate-only] [--camera-rate-hz HZ] [--workers 2]
        [--json FILE]

Targets: per-process memory under 3 GiB whatever the release size, and the 4 km release's wall time
per km within 1.2x the 1 km one's. Both builds run in the same run on the same machine, so the
ratio is comparable even where absolute times are not (a loaded machine shows it in the CPU
column: CPU per km moves less with load than wall per km).

Each city is its own simulation (seed ``--seed`` + i) with its own city name, as an operator adds a
city by config; the release holds every city's sequence and is scored against each truth.
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

# ruff: noqa: E402
import argparse
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
AGLOC = [sys.executable, "-m", "agloc.cli"]
sys.path.insert(0, str(Path(__file__).resolve().parent))


def simulate_city(out: Path, name: str, km: float, seed: int, keep: bool, camera_rate_hz: float | None) -> Path:
    """A synthetic city named ``name`` (its city file's ``name:``), simulated unless kept."""
    city = out / f"{name}-{km:g}km-seed{seed}"
    if not (keep and (city / "city.yaml").is_file()):
        shutil.rmtree(city, ignore_errors=True)
        cmd = [*AGLOC, "synth", "--out", str(city), "--length-m", str(km * 1000.0), "--seed", str(seed)]
        if camera_rate_hz:
            cmd += ["--camera-rate-hz", str(camera_rate_hz)]
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        print(f"  simulated {city.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    cfg = city / "city.yaml"
    text = cfg.read_text()
    renamed = re.sub(r"(?m)^name:\s*\S+\s*$", f"name: {name}", text, count=1)
    if renamed == text and f"name: {name}" not in text:
        raise SystemExit(f"{cfg}: no top-level 'name:' line to set the city name")
    cfg.write_text(renamed)
    return city


def build(cities: list[tuple[str, Path]], out: Path, workers: int) -> dict[str, Any]:
    work, rel = out / "work", out / "releases"
    shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(rel, ignore_errors=True)
    cmd = [*AGLOC, "build", *[str(c / "city.yaml") for _, c in cities], "--out", str(rel), "--work", str(work),
           "--version", "0.1.0", "--workers", str(workers)]
    for name, c in cities:
        cmd += ["--truth", f"{name}={c / 'truth'}"]
    from _memory import run_measured

    res: dict[str, Any] = run_measured(cmd, cwd=ROOT)
    acc = {}
    for name, _ in cities:
        for f in sorted((work / name).glob("*/evaluation/accuracy.json")):
            a = json.loads(f.read_text())
            acc[f"{name}/{f.parent.parent.name}"] = {"pos_mean": a["position_error_m"]["mean"],
                                                      "pos_max": a["position_error_m"]["max"],
                                                      "rot_mean": a["rotation_error_deg"]["mean"],
                                                      "rot_max": a["rotation_error_deg"]["max"], "n": a["n_poses"]}
    res["accuracy"] = acc
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--km-per-city", type=float, default=2.0)
    ap.add_argument("--cities", type=int, default=2)
    ap.add_argument("--reference-km", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path("/tmp/agloc-bench-scaling"))
    ap.add_argument("--keep-city", action="store_true", help="reuse cities simulated before in --out")
    ap.add_argument("--camera-rate-hz", type=float, default=None, help="simulated camera rate (default: the simulator's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    ap.add_argument("--simulate-only", action="store_true", help="simulate the cities and stop (build later with --keep-city)")
    args = ap.parse_args()
    if args.cities < 1 or args.km_per_city <= 0 or args.reference_km <= 0:
        raise SystemExit("--cities must be >= 1 and the lengths positive")

    args.out.mkdir(parents=True, exist_ok=True)
    print("simulating", flush=True)
    ref = ("scale-ref", simulate_city(args.out / "cities", "scale-ref", args.reference_km, args.seed, args.keep_city,
                                      args.camera_rate_hz))
    many = [(f"scale-{chr(ord('a') + i)}", simulate_city(args.out / "cities", f"scale-{chr(ord('a') + i)}",
                                                         args.km_per_city, args.seed + 1 + i, args.keep_city,
                                                         args.camera_rate_hz))
            for i in range(args.cities)]
    if args.simulate_only:
        return
    rows = []
    for label, cities, km in [(f"{args.reference_km:g} km, 1 city", [ref], args.reference_km),
                              (f"{args.km_per_city * args.cities:g} km, {args.cities} cities", many,
                               args.km_per_city * args.cities)]:
        print(f"building {label}", flush=True)
        r = build(cities, args.out / label.split(",")[0].replace(" ", ""), args.workers)
        r.update(label=label, km=km, sequences=len(r["accuracy"]))
        rows.append(r)
        print(f"  {r['wall_s']:.0f} s wall, {r['cpu_s']:.0f} s CPU, peak {r['peak_tree_gib']:.2f} GiB tree / "
              f"{r['peak_process_gib']:.2f} GiB largest process", flush=True)

    print("\n| release | sequences | wall (s) | wall per km (s) | CPU per km (s) | peak, tree (GiB) | "
          "peak, largest process (GiB) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['label']} | {r['sequences']} | {r['wall_s']:.0f} | {r['wall_s'] / r['km']:.0f} | "
              f"{r['cpu_s'] / r['km']:.0f} | {r['peak_tree_gib']:.2f} | {r['peak_process_gib']:.2f} |")
    a, b = rows
    ratio = (b["wall_s"] / b["km"]) / (a["wall_s"] / a["km"])
    cpu_ratio = (b["cpu_s"] / b["km"]) / (a["cpu_s"] / a["km"])
    worst = max(r["peak_process_gib"] for r in rows)
    print(f"\nwall per km, {b['label']} / {a['label']}: {ratio:.2f} (target <= 1.2); CPU per km: {cpu_ratio:.2f}; "
          f"largest process {worst:.2f} GiB (target < 3)")
    print("\n| sequence | images | position mean / max (m) | rotation mean / max (deg) |\n|---|---|---|---|")
    for r in rows:
        for k, v in r["accuracy"].items():
            print(f"| {k} | {v['n']} | {v['pos_mean']:.3f} / {v['pos_max']:.3f} | {v['rot_mean']:.3f} / "
                  f"{v['rot_max']:.3f} |")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "wall_per_km_ratio": ratio, "cpu_per_km_ratio": cpu_ratio},
                                        indent=2))


if __name__ == "__main__":
    main()
