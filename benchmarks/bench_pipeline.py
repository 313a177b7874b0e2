"""End-to-end benchmark: simulate a synthetic city, build it through the Prefect flow, report time,
peak memory, the per-stage breakdown and the accuracy against the truth.

    .venv/bin/python benchmarks/bench_pipeline.py [--length-m 1000] [--out /tmp/agloc-bench] [--keep-city]
    .venv/bin/python benchmarks/bench_pipeline.py --city /tmp/agloc-bench-scaling/cities/scale-ref-1km-seed10

``--city`` builds a city written before (``agloc synth``'s folder, its ``truth/`` beside ``city.yaml``)
without simulating. ``--keep-cache`` keeps the work root's city-level cache (``WORK/cache``: the
fetched tiles, the ALS feature cells) from the previous run, so the build is a rebuild of the same
tiles; without it every run starts from an empty work root.

Targets (issues 3 and 8): simulation of 1 km <= 3 min, <= 4 GiB; build after simulation <= 2 min,
<= 4 GiB; a 2 km build <= 2.2x the 1 km one (run twice with --length-m 1000 and 2000). Issue 30: the
build >= 3x real time on 2 cores; the last line prints ``real-time factor = drive s / build s``, the
drive being the span of the bag's LiDAR messages.

While the build runs the machine's busy cores are sampled (``/proc/stat``, every 0.5 s: machine-wide, so the
build's own only on an otherwise quiet machine); after it, their mean between consecutive task ends of the
build log is printed, with the idle core-seconds, and drawn in ``--out/timeline.png``: where a core waits.
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

# ruff: noqa: E402
import argparse
import datetime
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
AGLOC = [sys.executable, "-m", "agloc.cli"]
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _run(cmd: list[str], cores: Any = None) -> tuple[float, float, float]:
    """Wall seconds, CPU seconds (user + system of the command and every descendant it waited for)
    and peak resident memory (GiB) of the command's whole process tree (render workers and process
    task runners included). ``cores``: a ``_memory.MachineCores`` sampling the machine meanwhile."""
    from _memory import run_measured

    r = run_measured(cmd, cwd=ROOT, cores=cores)
    return r["wall_s"], r["cpu_s"], r["peak_tree_gib"]


_ENDED = re.compile(r"^(\d\d):(\d\d):(\d\d(?:\.\d+)?) \| \w+ +\| (?:Task|Flow) run '([^']+)' - "
                    r"(Finished in state|Beginning flow run)")


def task_ends(log_file: Path, day: datetime.date) -> list[tuple[float, str]]:
    """(unix time, what ended) of every task and flow run of a build log (Prefect's console format,
    local times of ``day``; a time earlier than the one before it by hours is the next day's), the
    first flow's beginning included. The tiles' fetches are left out (dozens within a second)."""
    out: list[tuple[float, str]] = []
    shift = 0.0
    for line in log_file.read_text(errors="replace").splitlines():
        m = _ENDED.match(line)
        if not m or m.group(4).startswith("fetch tile"):
            continue
        h, mi, sec, name, what = m.groups()
        t = datetime.datetime.combine(day, datetime.time(int(h), int(mi))).timestamp() + float(sec) + shift
        if out and t < out[-1][0] - 12 * 3600:
            shift += 86400.0
            t += 86400.0
        out.append((t, name if what.startswith("Finished") else f"{name} (flow begins)"))
    return out


def utilisation(ends: list[tuple[float, str]], cores: Any, t_start: float, t_end: float,
                min_span_s: float = 0.4) -> list[tuple[float, float, float, str]]:
    """Spans between consecutive ends (at least ``min_span_s``), each with the machine's mean busy
    cores: (start, end, cores, what ended it), from the command's start to its end."""
    marks = [(t_start, "start")] + ends + [(t_end, "the command's exit (server stop)")]
    spans, prev = [], t_start
    for t, what in marks[1:]:
        if t - prev >= min_span_s:
            spans.append((prev, t, cores.mean(prev, t), what))
            prev = t
    return spans


def plot_timeline(spans: list[tuple[float, float, float, str]], cores: Any, t0: float, out: Path) -> Path:
    """The machine's busy cores over the build, each span's end marked with what ended it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(12, 4.5))
    ts = [t - t0 for t, _ in cores.samples]
    ax.step(ts, [c for _, c in cores.samples], where="post", color="tab:blue", lw=1.2, label="busy cores (machine)")
    for a, b, c, what in spans:
        ax.hlines(c, a - t0, b - t0, colors="tab:orange", lw=2.5)
        if b - a >= 2.0:
            ax.text(b - t0, 0.05, what[:28], rotation=90, fontsize=7, va="bottom", ha="right")
    ax.set_xlabel("seconds since the build started")
    ax.set_ylabel("cores busy")
    ax.set_ylim(0, (os.cpu_count() or 2) + 0.2)
    ax.set_title("agloc build: the machine's busy cores, and their mean between task ends (orange)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--length-m", type=float, default=1000.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/agloc-bench"))
    ap.add_argument("--keep-city", action="store_true", help="reuse a city simulated before in --out")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--city", type=Path, default=None,
                    help="build this city folder (city.yaml and truth/ inside) instead of simulating one")
    ap.add_argument("--keep-cache", action="store_true",
                    help="keep WORK/cache (tiles, ALS feature cells) of the previous run in --out")
    args = ap.parse_args()

    city = args.city if args.city is not None else args.out / f"city-{int(args.length_m)}m-seed{args.seed}"
    if args.city is not None:
        if not (city / "city.yaml").is_file() or not (city / "truth").is_dir():
            raise SystemExit(f"{city}: no city.yaml and truth/ there (agloc synth --out writes both)")
    elif not (args.keep_city and (city / "city.yaml").is_file()):
        shutil.rmtree(city, ignore_errors=True)
        sim_s, _, sim_gib = _run([*AGLOC, "synth", "--out", str(city), "--length-m", str(args.length_m),
                               "--seed", str(args.seed)])
        print(f"simulation: {sim_s:.1f} s, peak {sim_gib:.2f} GiB (process tree)")
    work, rel = args.out / "work", args.out / "releases"
    if args.keep_cache:  # everything but the city-level cache
        for d in work.iterdir() if work.is_dir() else []:
            if d.name != "cache":
                shutil.rmtree(d) if d.is_dir() else d.unlink()
    else:
        shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(rel, ignore_errors=True)
    from _memory import MachineCores

    cores = MachineCores()
    day, t_build = datetime.date.today(), time.time()
    build_s, build_cpu_s, build_gib = _run([*AGLOC, "build", str(city / "city.yaml"), "--out", str(rel), "--work",
                                            str(work), "--version", "0.1.0", "--truth", str(city / "truth"),
                                            "--workers", str(args.workers)], cores)
    seq_work = next(work.glob("*/seq01"))  # the city's name is the folder (``synthetic`` for agloc synth)
    timings = json.loads((seq_work / "timings.json").read_text())
    acc = json.loads((seq_work / "evaluation" / "accuracy.json").read_text())
    stages = {k: v for k, v in timings.items() if k != "evaluate"}
    print(f"build (incl. Prefect start-up, verify): {build_s:.1f} s wall, {build_cpu_s:.1f} CPU s "
          f"({build_cpu_s / max(build_s, 1e-9):.2f} cores busy on average), peak {build_gib:.2f} GiB")
    print(f"stages: {sum(stages.values()):.1f} s in all")
    for k, v in sorted(stages.items(), key=lambda kv: -kv[1]):
        print(f"  {k:14s} {v:8.2f} s  {100 * v / max(sum(stages.values()), 1e-9):5.1f} %")
    logs = sorted((work / "logs").glob("build-*.log"))
    if cores.samples and logs:
        spans = utilisation(task_ends(logs[-1], day), cores, t_build, t_build + build_s)
        print("the machine's busy cores between task ends (machine-wide: the build's own on a quiet machine):")
        for t_a, t_b, busy, what in spans:
            print(f"  {t_a - t_build:6.1f}-{t_b - t_build:6.1f} s {t_b - t_a:5.1f} s {busy:5.2f} cores  until {what[:60]}")
        idle = sum((t_b - t_a) * max((os.cpu_count() or 1) - busy, 0.0) for t_a, t_b, busy, _ in spans if busy == busy)
        print(f"  idle core-seconds: {idle:.1f}; timeline plot: "
              f"{plot_timeline(spans, cores, t_build, args.out / 'timeline.png')}")
    seq_rel = next(rel.glob("*/*/seq01"))
    print("floors (the same files decoded and encoded, nothing else):")
    floor = floors(city / "city.yaml", work, seq_rel)
    for k, v in floor.items():
        print(f"  {k:40s} {v:8.2f} s")
    floor_s = sum(floor.values())
    # the target (#19): the build within 2x the work no implementation can avoid, measured in this run
    print(f"floor: {floor_s:.1f} s in all; build / floor = {build_s / max(floor_s, 1e-9):.2f} (build wall incl. "
          f"Prefect start-up and verify), stages / floor = {sum(stages.values()) / max(floor_s, 1e-9):.2f}")
    p, r, c = acc["position_error_m"], acc["rotation_error_deg"], acc.get("checkpoint_error_m") or {}
    print(f"image poses: position mean {p['mean']:.4f} m, max {p['max']:.4f} m; rotation mean "
          f"{r['mean']:.4f} deg, max {r['max']:.4f} deg; checkpoints avg {c.get('avg', float('nan')):.4f} m, "
          f"max {c.get('max', float('nan')):.4f} m over {acc['n_poses']} poses")
    drive_s = lidar_span_s(city / "city.yaml")
    print(f"real-time factor = drive s / build s = {drive_s:.1f} / {build_s:.1f} = {drive_s / build_s:.2f}")


def lidar_span_s(city_file: Path) -> float:
    """Seconds between the first and the last LiDAR message of the city's first sequence's bag (record
    times, from the bag's index: nothing decoded): the drive the build's speed is compared with."""
    from agloc.config import load_city
    from agloc.io.rosbag import bag_summary

    city = load_city(city_file)
    topic = bag_summary(city.resolve(city.sequences[0].bag)).topics[city.sensors.lidar.topic]
    return float(topic["last_stamp"]) - float(topic["first_stamp"])


def floors(city_file: Path, work: Path, release_seq: Path) -> dict[str, float]:
    """Seconds of the work no implementation of a stage can avoid, measured here on the same files:
    decoding every LiDAR sweep of the bag (odometry's floor), decoding every LAZ tile the build
    fetched (ALS features' floor), decoding the released frames from the bag and JPEG-encoding them
    (packaging's floor)."""
    import io

    import laspy
    import numpy as np
    from PIL import Image

    from agloc.config import load_city
    from agloc.io import rosbag

    city = load_city(city_file)
    seq = city.sequences[0]
    bag = city.resolve(seq.bag)
    out: dict[str, float] = {}
    t0 = time.perf_counter()
    n = sum(1 for _ in rosbag.iter_scans(bag, city.sensors.lidar))
    out[f"bag decode, {n} LiDAR sweeps"] = time.perf_counter() - t0
    tiles = sorted((work / "cache" / "tiles").rglob("*.la[sz]"))
    t0 = time.perf_counter()
    pts = sum(len(laspy.read(p).points) for p in tiles)
    out[f"LAZ decode, {len(tiles)} tiles, {pts / 1e6:.1f} M points"] = time.perf_counter() - t0
    stamps = np.loadtxt(release_seq / "times.txt", ndmin=1)
    t0 = time.perf_counter()
    frames = [f.image for f in rosbag.iter_images(bag, city.sensors.camera, stamps.tolist())]
    out[f"bag decode, {len(frames)} released images"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for img in frames:
        Image.fromarray(img).save(io.BytesIO(), format="JPEG", quality=city.processing.packaging.jpeg_quality)
    out[f"JPEG encode, {len(frames)} images"] = time.perf_counter() - t0
    return out


if __name__ == "__main__":
    main()
