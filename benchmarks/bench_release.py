"""Packaging, manifest, verification and local publishing speed on a synthetic sequence.

    .venv/bin/python benchmarks/bench_release.py [--images 300] [--width 640] [--height 480]

Prints images/s for packaging (JPEG encode, patches, projections), MB/s for verification (hashes,
parsing, every patch opened) and for a local publish (copy, read-back hash, promote).
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=200)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--als-points", type=int, default=1_000_000)
    args = ap.parse_args()

    from _release_scene import tiny_city

    from agloc.release.citymap import write_city_map
    from agloc.release.package import array_reader, package_sequence
    from agloc.release.splits import write_splits
    from agloc.release.storage import publish
    from agloc.release.tree import verify_release, write_release
    from agloc.sensors.data import ImageFrame
    from agloc.trajectory import Trajectory, make_T

    rng = np.random.default_rng(0)
    city = tiny_city()
    cam = city.sensors.camera
    cam.width, cam.height = args.width, args.height
    cam.fx = cam.fy = 0.8 * args.width
    cam.cx, cam.cy = args.width / 2 - 0.5, args.height / 2 - 0.5
    city.processing.packaging.als_patch_size_m = 100.0
    n = args.images
    length = 0.5 * n
    x = np.linspace(0, length, n)
    poses = np.stack([make_T(np.eye(3), np.array([xi, 0.0, 1.8])) for xi in x])
    traj = Trajectory(1000.0 + 0.1 * np.arange(n), poses)
    m = args.als_points
    als = np.column_stack([rng.uniform(-50, length + 50, m), rng.uniform(-60, 60, m), rng.uniform(0, 20, m)])
    cls = rng.integers(1, 7, m).astype(np.uint8)
    base = rng.integers(0, 256, (args.height, args.width, 3), dtype=np.uint8)
    images = (ImageFrame(float(t), np.roll(base, i, axis=1)) for i, t in enumerate(traj.stamps))

    with tempfile.TemporaryDirectory() as tmp:
        rel = Path(tmp) / "agloc-1.0.0"
        t0 = time.perf_counter()
        s = package_sequence(rel, city=city, sequence="loop1", lidar_poses=traj, sigmas=None, images=images,
                             als_points_enu=als, als_classification=cls, gnss_prior_enu=None)
        t_pkg = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_city_map(rel, city, ["loop1"], array_reader(als, cls))
        write_splits(rel, [city])
        t_map = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_release(rel, version="1.0.0", cities=[city], summaries=[s], inputs=[], accuracy=None)
        t_rel = time.perf_counter() - t0
        size_mb = sum(p.stat().st_size for p in rel.rglob("*") if p.is_file()) / 1e6
        t0 = time.perf_counter()
        rep = verify_release(rel)
        t_ver = time.perf_counter() - t0
        assert rep.ok, rep.problems
        t0 = time.perf_counter()
        publish(rel, str(Path(tmp) / "target"))
        t_pub = time.perf_counter() - t0

    print(f"images {n} at {args.width}x{args.height} (release {s.image_size[0]}x{s.image_size[1]}), "
          f"ALS {m} points -> {s.n_patches} patches, release {size_mb:.1f} MB")
    print(f"package_sequence: {t_pkg:.2f} s ({n / t_pkg:.1f} images/s)")
    print(f"city map + splits: {t_map:.2f} s")
    print(f"write_release (README, STAC, manifest): {t_rel:.2f} s")
    print(f"verify_release: {t_ver:.2f} s ({size_mb / t_ver:.1f} MB/s)")
    print(f"publish (local folder): {t_pub:.2f} s ({size_mb / t_pub:.1f} MB/s)")


if __name__ == "__main__":
    main()
