"""Image-to-patch pairing and the packaging stage on a built work folder, against their references.

    .venv/bin/python benchmarks/bench_pairing.py --city CITY.yaml --work-root WORK [--sequence seq01]
        [--images N] [--package [--baseline-rev REV]]

Reads (never writes) a finished build's work folder: the camera-stamp poses, the ALS of the
sequence, the bag's images. Runs, in one process and one after the other on the same inputs:

* ``pair_by_view`` (boxes decided whole, only boundary points projected) against
  ``pair_by_view_reference`` below, the plain reading of the definition (every point within range
  projected), prints both times and checks the two agree exactly (cells, points in view, points in
  the chosen cell); also how many images are close calls (top two cells within 1 % or 10 points);
* with ``--package``, the whole packaging stage (``stage_package`` into a temporary folder) with
  a baseline (agloc/release/package.py as it was at ``--baseline-rev``, e.g. a commit before a speed-up;
  without it, today's with the reference pairing) and with today's, whether the two trees agree
  byte for byte (and in file modes), the profile by phase, and the floor: decoding the released
  images from the bag and encoding their JPEGs, measured in the same run.

Absolute times depend on the machine and its load; compare the columns of one run.
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

# ruff: noqa: E402
import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from agloc.io import release_files as rf


def pair_by_view_reference(lidar_poses: np.ndarray, calib: rf.Calibration, points: np.ndarray, size_m: float,
                           range_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pair_by_view``'s definition read plainly: every point within range projected, per image.

    The neighbours within ``range_m`` come from a k-d tree (squared distance at most range²), the
    view test is ``project_points``; cells are counted and the tie rules applied as documented.
    This is the implementation agloc had before the boxes (9e5a00f), kept as the benchmark's baseline.
    """
    from scipy.spatial import cKDTree

    from agloc.release.package import _cell
    from agloc.release.projection import project_points
    from agloc.trajectory import invert_T

    K = len(lidar_poses)
    cam_pos = (np.asarray(lidar_poses) @ invert_T(calib.T_cam_lidar))[:, :3, 3]
    cam_cells = _cell(cam_pos[:, :2], size_m)
    cells = cam_cells.copy()
    in_view = np.zeros(K, np.int64)
    in_cell = np.zeros(K, np.int64)
    if len(points) == 0:
        return cells, in_view, in_cell
    tree = cKDTree(points)
    pc = _cell(points[:, :2], size_m)
    lo = np.minimum(pc.min(axis=0), cam_cells.min(axis=0))
    span = int(max(pc[:, 1].max(), cam_cells[:, 1].max()) - lo[1]) + 1
    code = (pc[:, 0] - lo[0]) * span + (pc[:, 1] - lo[1])
    cam_code = (cam_cells[:, 0] - lo[0]) * span + (cam_cells[:, 1] - lo[1])
    batch = 16
    for b0 in range(0, K, batch):
        lists = tree.query_ball_point(cam_pos[b0:b0 + batch], range_m, workers=-1)
        for k, near_list in zip(range(b0, min(K, b0 + batch)), lists, strict=True):
            if not near_list:
                continue
            near = np.asarray(near_list, dtype=np.int64)
            _, _, idx = project_points(points[near], lidar_poses[k], calib.T_cam_lidar, calib.K, calib.distortion,
                                       calib.width, calib.height)
            if idx.size == 0:
                continue
            uniq, counts = np.unique(code[near[idx]], return_counts=True)
            best = np.lexsort((uniq, uniq != cam_code[k], -counts))[0]
            cells[k] = [uniq[best] // span + lo[0], uniq[best] % span + lo[1]]
            in_view[k] = idx.size
            in_cell[k] = counts[best]
    return cells, in_view, in_cell


def _timed(fn: Any, *args: Any, **kw: Any) -> tuple[Any, float, float]:
    """(result, wall s, CPU s of this process, all threads)."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kw)
    return out, time.perf_counter() - w0, time.process_time() - c0


def _close_calls(poses: np.ndarray, calib: rf.Calibration, points: np.ndarray, size_m: float, range_m: float,
                 cells: np.ndarray, in_cell: np.ndarray, every: int) -> tuple[int, int]:
    """(images checked, of them close calls): the runner-up cell within 1 % or 10 points of the winner."""
    from agloc.release.package import _cell
    from agloc.release.projection import project_points
    from agloc.trajectory import invert_T

    cam = (poses @ invert_T(calib.T_cam_lidar))[:, :3, 3]
    pc = _cell(points[:, :2], size_m)
    n = close = 0
    for k in range(0, len(poses), every):
        near = np.nonzero(((points - cam[k]) ** 2).sum(axis=1) <= range_m ** 2)[0]
        _, _, idx = project_points(points[near], poses[k], calib.T_cam_lidar, calib.K, calib.distortion,
                                   calib.width, calib.height)
        n += 1
        if idx.size == 0:
            continue
        _, counts = np.unique(pc[near[idx]], axis=0, return_counts=True)
        second = np.sort(counts)[-2] if len(counts) > 1 else 0
        close += bool(in_cell[k] - second <= max(10, 0.01 * in_cell[k]))
    return n, close


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--city", type=Path, required=True, help="the city file of the build")
    ap.add_argument("--work-root", type=Path, required=True, help="the build's work root (read only)")
    ap.add_argument("--sequence", default=None, help="default: the city's first sequence")
    ap.add_argument("--images", type=int, default=0, help="pair only the first N images (0: all)")
    ap.add_argument("--package", action="store_true", help="also time the whole packaging stage and its floor")
    ap.add_argument("--baseline-rev", default=None,
                    help="git revision whose agloc/release/package.py is the packaging baseline (one after the "
                         "library was grouped by stage, so its imports resolve; default: today's "
                         "with the reference pairing)")
    args = ap.parse_args()

    from agloc.build.context import SequenceContext
    from agloc.release.package import (
        pair_by_view,
        release_calibration,
        select_image_stamps,
        voxel_downsample_cloud,
    )
    from agloc.trajectory import Trajectory

    seq = args.sequence
    ctx = SequenceContext(args.city.resolve(), seq or "", args.work_root.resolve())
    if seq is None:
        ctx = SequenceContext(args.city.resolve(), ctx.city.sequences[0].name, args.work_root.resolve())
    city = ctx.city
    pk = city.processing.packaging
    at_cam = Trajectory.load_tum(ctx.layout.lidar_at_camera, frame="lidar")
    idx = select_image_stamps(at_cam, pk.image_spacing_m)
    if args.images:
        idx = idx[:args.images]
    poses = at_cam.poses[idx]
    from agloc.als.cells import CellStore

    als = CellStore(ctx.layout.als_points).read_all()
    cloud, t_vox, _ = _timed(voxel_downsample_cloud, als["points_enu"], als["classification"], pk.als_resolution_m)
    calib = release_calibration(city)
    pair_args = (poses, calib, cloud.points, pk.als_patch_size_m, pk.pairing_range_m)
    print(f"{city.name}/{ctx.sequence}: {len(poses)} images {calib.width}x{calib.height}, ALS {len(cloud)} points "
          f"at {pk.als_resolution_m} m (downsampling {t_vox:.1f} s), patches {pk.als_patch_size_m} m, "
          f"range {pk.pairing_range_m} m")
    ref, w_ref, c_ref = _timed(pair_by_view_reference, *pair_args)
    new, w_new, c_new = _timed(pair_by_view, *pair_args)
    same = all(np.array_equal(a, b) for a, b in zip(ref, new, strict=True))
    print(f"pairing  reference {w_ref:7.2f} s wall {c_ref:7.2f} s CPU | fast {w_new:7.2f} s wall {c_new:7.2f} s CPU "
          f"| {w_ref / w_new:.1f}x wall, {c_ref / c_new:.1f}x CPU | identical: {same}")
    if not same:
        bad = np.nonzero(np.any(ref[0] != new[0], axis=1) | (ref[1] != new[1]) | (ref[2] != new[2]))[0]
        print(f"  DIFFER at {len(bad)} images, first {bad[:10].tolist()}")
    every = max(1, len(poses) // 100)
    n, close = _close_calls(*pair_args, ref[0], ref[2], every)
    print(f"  close calls (runner-up within 1 % or 10 points): {close} of {n} images checked; "
          f"{int(np.sum(ref[1] > 0))} images see ALS, {float(np.mean(ref[1])):.0f} points in view on average")
    if args.package:
        _package(ctx, args.baseline_rev)


def _baseline_module(rev: str) -> Any:
    """agloc/release/package.py as it was at git revision ``rev``, as a module of its own."""
    import importlib.util
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    src = subprocess.run(["git", "show", f"{rev}:agloc/release/package.py"], cwd=root, check=True, capture_output=True,
                         text=True).stdout
    path = Path(tempfile.mkdtemp(prefix="bench-pairing-src-")) / "package_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("agloc_package_baseline", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _tree(root: Path) -> dict[str, tuple[bytes, int]]:
    return {str(p.relative_to(root)): (p.read_bytes(), p.stat().st_mode) for p in sorted(root.rglob("*"))
            if p.is_file()}


class _PhaseTimers:
    """CPU seconds spent in the packaging stage's main calls, while in its ``with`` block.

    Wraps, in their modules, the calls the stage makes through module attributes: pairing, ALS
    downsampling, the bag's image iterator (time spent producing each image), JPEG encoding, the
    image, patch and overlay writers.
    """

    def __init__(self) -> None:
        import agloc.io.rosbag as rosbag
        import agloc.release.package as pkg
        import agloc.release.projection as projection

        self.cpu: dict[str, float] = {}
        self._patches: list[tuple[Any, str, Any]] = []
        for label, mod, name in (("pairing (pair_by_view)", pkg, "pair_by_view"),
                                 ("ALS downsampling", pkg, "voxel_downsample_cloud"),
                                 ("JPEG encode (+ resize)", pkg, "_encode_jpeg"),
                                 ("image files", pkg, "_write_new_file"), ("patch files", rf, "write_patch"),
                                 ("projection overlays", projection, "overlay")):
            self._wrap(label, mod, name)
        self._wrap("image decode (bag)", rosbag, "iter_images", generator=True)

    def _wrap(self, label: str, mod: Any, name: str, generator: bool = False) -> None:
        orig = getattr(mod, name)
        self.cpu[label] = 0.0
        cpu = self.cpu

        def call(*a: Any, **kw: Any) -> Any:
            c0 = time.process_time()
            try:
                return orig(*a, **kw)
            finally:
                cpu[label] += time.process_time() - c0

        def gen(*a: Any, **kw: Any) -> Any:
            it = orig(*a, **kw)
            while True:
                c0 = time.process_time()
                try:
                    item = next(it)
                except StopIteration:
                    return
                finally:
                    cpu[label] += time.process_time() - c0
                yield item

        self._patches.append((mod, name, orig))
        setattr(mod, name, gen if generator else call)

    def __enter__(self) -> _PhaseTimers:
        return self

    def __exit__(self, *exc: object) -> None:
        for mod, name, orig in self._patches:
            setattr(mod, name, orig)


def _package(ctx: Any, baseline_rev: str | None) -> None:
    """The packaging stage with the baseline, then today's; its profile; its floor."""
    import sys

    import agloc.release.package as pkg
    from agloc.build.steps import stage_package
    from agloc.io import rosbag
    from agloc.release.package import _encode_jpeg, release_calibration, select_image_stamps
    from agloc.trajectory import Trajectory

    with tempfile.TemporaryDirectory(prefix="bench-pairing-") as tmp:
        if baseline_rev is not None:
            label = f"agloc/release/package.py at {baseline_rev}"
            sys.modules["agloc.release.package"] = _baseline_module(baseline_rev)  # stage_package imports it per call
            try:
                _, w_old, c_old = _timed(stage_package, ctx, Path(tmp) / "old")
            finally:
                sys.modules["agloc.release.package"] = pkg
        else:
            label = "reference pairing"
            fast = pkg.pair_by_view
            try:
                pkg.pair_by_view = pair_by_view_reference  # type: ignore[assignment]
                _, w_old, c_old = _timed(stage_package, ctx, Path(tmp) / "old")
            finally:
                pkg.pair_by_view = fast  # type: ignore[assignment]
        with _PhaseTimers() as phases:
            summary, w_new, c_new = _timed(stage_package, ctx, Path(tmp) / "new")
        same = _tree(Path(tmp) / "old" / ctx.city.name / ctx.sequence) == \
            _tree(Path(tmp) / "new" / ctx.city.name / ctx.sequence)
    print(f"packaging stage ({summary.n_images} images, {summary.n_patches} patches): {label} "
          f"{w_old:.2f} s wall {c_old:.2f} s CPU | today {w_new:.2f} s wall {c_new:.2f} s CPU | "
          f"{w_old / w_new:.1f}x wall, {c_old / c_new:.1f}x CPU | same bytes and modes: {same}")
    print("  today's stage by phase, CPU s:")
    for phase, cpu in phases.cpu.items():
        print(f"    {phase:26s} {cpu:7.2f} s")
    print(f"    {'the rest':26s} {c_new - sum(phases.cpu.values()):7.2f} s")

    # the floor: decode the released images and encode their JPEGs, nothing else
    city = ctx.city
    at_cam = Trajectory.load_tum(ctx.layout.lidar_at_camera, frame="lidar")
    stamps = at_cam.stamps[select_image_stamps(at_cam, city.processing.packaging.image_spacing_m)]
    calib = release_calibration(city)
    t_dec = t_enc = c_dec = c_enc = 0.0
    t0, p0 = time.perf_counter(), time.process_time()
    for frame in rosbag.iter_images(ctx.bag, city.sensors.camera, stamps=list(stamps)):
        t1, p1 = time.perf_counter(), time.process_time()
        t_dec, c_dec = t_dec + t1 - t0, c_dec + p1 - p0
        _encode_jpeg(np.asarray(frame.image), (calib.width, calib.height), city.processing.packaging.jpeg_quality)
        t0, p0 = time.perf_counter(), time.process_time()
        t_enc, c_enc = t_enc + t0 - t1, c_enc + p0 - p1
    floor, c_floor = t_dec + t_enc, c_dec + c_enc
    print(f"floor: decode {t_dec:.2f} s + JPEG encode {t_enc:.2f} s = {floor:.2f} s wall ({c_dec:.2f} + {c_enc:.2f} "
          f"= {c_floor:.2f} s CPU); packaging stage today {w_new / floor:.2f}x floor wall, {c_new / c_floor:.2f}x CPU "
          f"({label}: {w_old / floor:.2f}x wall, {c_old / c_floor:.2f}x CPU)")


if __name__ == "__main__":
    main()
