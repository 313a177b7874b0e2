"""Incremental releases (#30 item 2): the next version of a release that adds a drive, against that
drive's build alone, side by side in one run.

    .venv/bin/python benchmarks/bench_incremental.py [--length-m 300] [--out /tmp/agloc-incremental]
        [--workers 2] [--keep-city]

A synthetic city of three drives (``agloc.synthetic.simulate(..., drives=3)``: two 300 m drives
leave no room for its held-out regions), of which seq01 and seq02 are built; every build is the
operator's command, ``agloc build`` (thread runner, a temporary Prefect server, verification
included), timed with ``/usr/bin/time`` (wall, user + system CPU of its process tree):

1. ``0.1.0``: the city file with seq01 only, into work root A;
2. seq02 alone: a city file with seq02 only, into a fresh work root B (what the new drive costs on
   its own);
3. ``0.2.0``: the same city file as in 1 with seq02 added, into work root A again.

Prints the three builds, the load average around them, ``3 / 2`` (the target: <= 1.3) and whether
seq01's released files in 0.2.0 are byte for byte 0.1.0's.
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

# ruff: noqa: E402
import argparse
import filecmp
import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
AGLOC = [sys.executable, "-m", "agloc.cli"]


@dataclass(frozen=True)
class Timed:
    """One command under ``/usr/bin/time``: wall and CPU seconds, the 1-minute load before and after."""

    wall_s: float
    user_s: float
    system_s: float
    load_before: float
    load_after: float

    @property
    def cpu_s(self) -> float:
        return self.user_s + self.system_s

    def line(self) -> str:
        return (f"{self.wall_s:7.1f} s wall, CPU {self.cpu_s:6.1f} s (user {self.user_s:.1f} + system "
                f"{self.system_s:.1f}), {100 * self.cpu_s / max(self.wall_s, 1e-9):3.0f} % of a core, "
                f"load {self.load_before:.1f} -> {self.load_after:.1f}")


def timed(cmd: list[str], log: Path) -> Timed:
    """``cmd`` under ``/usr/bin/time`` (its output to ``log``); raises if it fails."""
    with tempfile.NamedTemporaryFile("r", suffix=".time") as tf:
        load0 = os.getloadavg()[0]
        with open(log, "wb") as fh:
            r = subprocess.run(["/usr/bin/time", "-f", "%e %U %S", "-o", tf.name, *cmd], cwd=ROOT, stdout=fh,
                               stderr=subprocess.STDOUT, check=False)
        load1 = os.getloadavg()[0]
        if r.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}); see {log}")
        wall, user, system = (float(v) for v in tf.read().split()[-3:])
    return Timed(wall, user, system, load0, load1)


def simulate_city(city: Path, length_m: float, seed: int, keep: bool) -> dict[str, object]:
    """The three-drive city (reused with ``keep``); returns its city document (every sequence)."""
    if not (keep and (city / "city.full.yaml").is_file()):
        from agloc.synthetic import simulate

        shutil.rmtree(city, ignore_errors=True)
        simulate(city, length_m=length_m, seed=seed, drives=3, pitch_m=40.0, camera_rate_hz=0.2,
                 lidar_azimuth_step_deg=4.0, als_spacing_m=0.5)
        shutil.copy(city / "city.yaml", city / "city.full.yaml")
    return yaml.safe_load((city / "city.full.yaml").read_text())


def _with(doc: dict[str, object], names: list[str]) -> dict[str, object]:
    return {**doc, "sequences": [s for s in doc["sequences"] if s["name"] in names]}  # type: ignore[attr-defined]


def _write(path: Path, doc: dict[str, object]) -> Path:
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def same_tree(a: Path, b: Path) -> tuple[int, list[str]]:
    """Files under ``a`` and the relative paths that differ from (or are missing in) ``b``."""
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    extra = sorted(str(p.relative_to(b)) for p in b.rglob("*") if p.is_file() and not (a / p.relative_to(b)).exists())
    differ = [str(f) for f in files if not (b / f).is_file() or not filecmp.cmp(a / f, b / f, shallow=False)]
    return len(files), differ + extra


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--length-m", type=float, default=300.0, help="length of each drive, m")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("/tmp/agloc-incremental"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep-city", action="store_true", help="reuse the city simulated before in --out")
    args = ap.parse_args()

    out = args.out.resolve()
    city = out / "city"
    doc = simulate_city(city, args.length_m, args.seed, args.keep_city)
    for name in ("work-a", "work-b", "releases", "alone", "logs"):
        shutil.rmtree(out / name, ignore_errors=True)
    (out / "logs").mkdir(parents=True)
    city_file = city / "city.yaml"  # the operator's city file: seq01, then seq01 and seq02
    alone_file = _write(city / "seq02-alone.yaml", _with(doc, ["seq02"]))
    workers = ["--workers", str(args.workers)]

    def build(city_yaml: Path, release_root: Path, work: Path, version: str, what: str) -> Timed:
        t = timed([*AGLOC, "build", str(city_yaml), "--out", str(release_root), "--work", str(work),
                   "--version", version, *workers], out / "logs" / f"{what}.log")
        print(f"{what:34s} {t.line()}", flush=True)
        return t

    print(f"city: seq01, seq02 of 3 drives of {args.length_m:.0f} m (seed {args.seed}), --workers {args.workers}, "
          f"{os.cpu_count()} cores")
    _write(city_file, _with(doc, ["seq01"]))
    build(city_file, out / "releases", out / "work-a", "0.1.0", "1. release 0.1.0 (seq01)")
    alone = build(alone_file, out / "alone", out / "work-b", "0.1.0", "2. seq02 alone (fresh work root)")
    _write(city_file, _with(doc, ["seq01", "seq02"]))
    second = build(city_file, out / "releases", out / "work-a", "0.2.0", "3. release 0.2.0 (seq01 + seq02)")

    n, differ = same_tree(out / "releases" / "agloc-0.1.0" / "synthetic" / "seq01",
                          out / "releases" / "agloc-0.2.0" / "synthetic" / "seq01")
    timings = {s: json.loads((out / w / "synthetic" / s / "timings.json").read_text())
               for s, w in (("seq01", "work-a"), ("seq02", "work-a"))}
    print(f"seq01's released files, 0.1.0 vs 0.2.0: {n} files, {len(differ)} differ {differ[:5]}")
    print("stage seconds in 0.2.0 (a reused stage reports its lookup): " + "; ".join(
        f"{s} " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()) for s, t in timings.items()))
    print(f"second release / new sequence alone = {second.wall_s:.1f} / {alone.wall_s:.1f} s wall = "
          f"{second.wall_s / alone.wall_s:.2f}x (CPU {second.cpu_s:.1f} / {alone.cpu_s:.1f} s = "
          f"{second.cpu_s / max(alone.cpu_s, 1e-9):.2f}x; target <= 1.3x)")


if __name__ == "__main__":
    main()
