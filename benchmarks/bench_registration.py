"""Benchmark of the aerial-ground registration and the ALS feature extraction (prints figures).

    .venv/bin/python benchmarks/bench_registration.py [--submaps 8] [--area-m 500] [--spacing 0.15]

Scenes are the seeded cities of ``tests/als_scene.py`` (and, with ``--synth DIR``, a city written by
``agloc synth``; its truth/ poses build the submaps, so that run measures registration alone). Figures:

1. ALS features of the street city: time, points/s;
2. registration of 50 m submaps from initial poses off by up to 5 m / 2 m / 3 deg: median time,
   errors, for three ALS targets: no façades, completed façades on the roof outline (default),
   and the outline pushed out by half the ALS spacing;
3. small_gicp against Open3D's generalized ICP on the same pairs, same schedule, same start;
4. streaming feature extraction over a large area (square ``--area-m``, ``--spacing``; ``--area-only``
   runs this alone): the area is simulated first as 50 m tiles on disk, then streamed in a fresh
   process (reads included): wall and CPU seconds, per km^2, peak RSS of that process.

``--windows CITY_YAML WORK_ROOT`` times only the preparation of a built sequence's registration windows
(``agloc.als.targets``; ``--sequence``, seq01 by default), each pass in this process, three ways: every
window alone (no piece kept between windows), the windows in order with the cells' pieces kept (what a
build does), and again with every piece already kept (what a disk cache of pieces could give a rebuild):

    .venv/bin/python benchmarks/bench_registration.py --windows CITY/city.yaml WORK
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

import argparse
import resource
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from als_scene import make_city, perturb, pose, sample_als, sample_mls  # noqa: E402

from agloc.als.features import extract_als_features, extract_als_features_streaming  # noqa: E402
from agloc.config import RegistrationParams  # noqa: E402
from agloc.frontend.registration import _level_on_ground, pose_error, prepare_target, register_submap  # noqa: E402


def _rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def _open3d_gicp(points: np.ndarray, ground: np.ndarray, T_init: np.ndarray, features, params: RegistrationParams,
                 target) -> tuple[np.ndarray, float]:  # type: ignore[no-untyped-def]
    """Open3D generalized ICP with the same levels, distances and ground levelling."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    g = points[ground]
    T = _level_on_ground(T_init, g[:: max(1, len(g) // 20000)], target)
    src_full = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    for voxel, corr, tgt in zip(params.voxel_schedule_m, params.max_correspondence_schedule_m, features, strict=True):
        src = src_full.voxel_down_sample(voxel)
        res = reg.registration_generalized_icp(
            src, tgt, corr, T, reg.TransformationEstimationForGeneralizedICP(),
            reg.ICPConvergenceCriteria(max_iteration=params.max_iterations))
        T = np.asarray(res.transformation)
    return T, time.perf_counter() - t0


def _synthetic_city(root: Path, variants: dict[str, RegistrationParams], stride: int = 2) -> None:
    """Submaps of 50 m (every 25 m) from the bag's sweeps, deskewed with the TRUE poses of truth/
    (a measurement of the registration alone, not of odometry), registered from perturbed poses."""
    import glob

    from rosbags.highlevel import AnyReader

    from agloc.config import load_city
    from agloc.geo import frame_from_config
    from agloc.io.las import read_las_enu
    from agloc.io.msgdefs import typestore
    from agloc.io.pointcloud2 import decode_pointcloud2
    from agloc.trajectory import Trajectory

    cfg = load_city(root / "city.yaml")
    frame = frame_from_config(cfg.enu_origin)
    clouds = [read_las_enu(t, frame, crs_fallback=cfg.crs) for t in sorted(glob.glob(str(root / "als/tiles/*.la[sz]")))]
    P = np.concatenate([c.points_enu for c in clouds])
    C = np.concatenate([c.classification for c in clouds])
    truth = Trajectory.load_tum(root / "truth" / cfg.sequences[0].name / "T_map_lidar.tum")
    lidar = cfg.sensors.lidar
    scans = []
    with AnyReader([Path(cfg.resolve(cfg.sequences[0].bag))], default_typestore=typestore()) as reader:
        con = [c for c in reader.connections if c.topic == lidar.topic]
        for i, (c, _, raw) in enumerate(reader.messages(connections=con)):
            if i % stride:
                continue
            m: Any = reader.deserialize(raw, c.msgtype)
            d = decode_pointcloud2(m)
            xyz = np.c_[d["x"], d["y"], d["z"]].astype(float)
            ok = np.isfinite(xyz).all(1)
            st = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
            tt = st + np.asarray(d[lidar.time_field], float) * lidar.time_scale
            scans.append((st, xyz[ok][::3], tt[ok][::3]))
    stamps = np.array([s[0] for s in scans])
    Tt = truth.interpolate(stamps).poses
    dist = np.r_[0, np.cumsum(np.linalg.norm(np.diff(Tt[:, :3, 3], axis=0), axis=1))]
    subs = []
    rng = np.random.default_rng(0)
    for s0 in np.arange(0, dist[-1] - 50, 25.0):
        sel = np.nonzero((dist >= s0) & (dist < s0 + 50))[0]
        TA = Tt[sel[len(sel) // 2]]
        iA = np.linalg.inv(TA)
        parts = []
        for k in sel:
            xyz, tt = scans[k][1], scans[k][2]
            bins = np.linspace(tt.min(), tt.max() + 1e-6, 11)
            b = np.clip(np.digitize(tt, bins) - 1, 0, 9)
            Tb = truth.interpolate(0.5 * (bins[:-1] + bins[1:])).poses
            for q in range(10):
                M = iA @ Tb[q]
                parts.append(xyz[b == q] @ M[:3, :3].T + M[:3, 3])
        pts = np.concatenate(parts)
        key = np.floor(pts / 0.2).astype(np.int64)
        _, first = np.unique(key, axis=0, return_index=True)
        pts = pts[first]
        views = np.array([(iA @ Tt[k])[:3, 3] for k in sel])  # the scans' LiDAR origins, anchor frame
        subs.append((TA, pts, pts[:, 2] < -1.5, perturb(TA, rng), views))
    print(f"== synthetic city {root}: {len(P):,} ALS points, {len(subs)} submaps of 50 m")
    for name, prm in variants.items():
        t0 = time.perf_counter()
        f = extract_als_features(P, C, spacing_m=cfg.als.point_spacing_m, params=prm)
        tf = time.perf_counter() - t0
        tg = prepare_target(f, prm)
        rows = []
        for TA, pts, g, Ti, views in subs:
            r = register_submap(pts, Ti, tg, prm, ground_mask=g, viewpoints_anchor=views)
            et, er = pose_error(r.T_map_anchor, TA)
            rows.append((et, er, r.accepted, r.time_s, et < 0.1 and er < 0.1))
        a = np.array(rows, float)
        bad_acc = int(np.sum((a[:, 2] == 1) & (a[:, 4] == 0)))
        print(f"  [{name:32s}] features {tf:.1f} s | error median {100 * np.median(a[:, 0]):.1f} cm max "
              f"{100 * a[:, 0].max():.1f} cm | accepted {int(a[:, 2].sum())}/{len(a)}, accepted but off: {bad_acc} | "
              f"time median {np.median(a[:, 3]):.2f} s")


def _windows(city_yaml: Path, sequence: str, work_root: Path) -> None:
    """The registration windows of a built sequence prepared alone, with kept pieces, and all kept."""
    from agloc.als import targets
    from agloc.build.context import SequenceContext
    from agloc.frontend.registration import prepare_target

    ctx = SequenceContext(city_yaml, sequence, work_root)
    per_submap = targets.target_windows(ctx)
    wins: dict[bytes, np.ndarray] = {}
    for sid in sorted(per_submap):
        wins.setdefault(per_submap[sid].tobytes(), per_submap[sid])
    cells = sum(len(w) for w in wins.values())
    distinct = len(np.unique(np.concatenate(list(wins.values()))))
    print(f"== {len(wins)} registration windows of {ctx.sequence}: {cells} window cells, {distinct} distinct")
    from agloc.als.cells import CellStore
    from agloc.als.features import features_of_cells

    store = CellStore(ctx.layout.als_features)
    params = ctx.city.processing.registration

    def alone() -> None:
        for w in wins.values():
            prepare_target(features_of_cells(store, w), params)

    def kept() -> None:
        for w in wins.values():
            targets._prepare(ctx, w)

    for name, fn, fresh in (("each window alone", alone, True), ("pieces kept between windows", kept, True),
                            ("every piece kept before", kept, False)):
        if fresh:
            targets.clear()
        t, c = time.perf_counter(), time.process_time()
        fn()
        print(f"  {name:28s} {time.perf_counter() - t:6.2f} s wall, {time.process_time() - c:6.2f} CPU s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--submaps", type=int, default=8)
    ap.add_argument("--area-m", type=float, default=500.0, help="side of the square streaming area, m")
    ap.add_argument("--spacing", type=float, default=0.15, help="ALS spacing of the streaming area, m")
    ap.add_argument("--skip-area", action="store_true")
    ap.add_argument("--area-only", action="store_true", help="only the streaming feature extraction (4.)")
    ap.add_argument("--region-m", type=float, default=0.0, help="streaming region side, m (0: the default)")
    ap.add_argument("--workers", type=int, default=2, help="streaming regions processed at once")
    ap.add_argument("--repeats", type=int, default=1, help="streaming runs (each in a fresh process)")
    ap.add_argument("--synth", type=Path, default=None, help="also run on a city written by `agloc synth`")
    ap.add_argument("--synth-only", action="store_true")
    ap.add_argument("--windows", nargs=2, type=Path, metavar=("CITY_YAML", "WORK_ROOT"), default=None,
                    help="only time the preparation of a built sequence's registration windows")
    ap.add_argument("--sequence", default="seq01")
    args = ap.parse_args()
    if args.windows is not None:
        _windows(args.windows[0], args.sequence, args.windows[1])
        return
    synth_variants = {"no facades": RegistrationParams(use_facades=False),
                      "facades (default)": RegistrationParams(),
                      "facades, refined at weight 0.5": RegistrationParams(facade_weight=0.5, other_weight=0.5)}
    if args.area_only:
        _streaming_area(args)
        return
    if args.synth is not None:
        _synthetic_city(args.synth, synth_variants)
        if args.synth_only:
            return
    import open3d as o3d

    print("== ALS features (street city, 0.25 m spacing)")
    scene = make_city(seed=7, half_length_m=120.0)
    pts, cls = sample_als(scene, spacing_m=0.25, seed=3)
    variants = {"no facades": RegistrationParams(use_facades=False),
                "facades (default)": RegistrationParams(),
                "facades, refined at weight 0.5": RegistrationParams(facade_weight=0.5, other_weight=0.5),
                "facades pushed out 0.5 spacing": RegistrationParams(facade_offset_factor=0.5)}
    t0 = time.perf_counter()
    feats = {k: extract_als_features(pts, cls, spacing_m=0.25, params=p) for k, p in variants.items()}
    dt = (time.perf_counter() - t0) / len(variants)
    print(f"  {len(pts)} points in {dt:.2f} s = {len(pts) / dt:,.0f} points/s; kinds {feats['facades (default)'].counts()}")
    targets = {}
    for k, p in variants.items():
        t0 = time.perf_counter()
        targets[k] = prepare_target(feats[k], p)
        print(f"  prepare_target [{k}]: {time.perf_counter() - t0:.2f} s")

    print(f"== registration of {args.submaps} submaps of 50 m (init off by <= 5 m / 2 m / 3 deg)")
    rng = np.random.default_rng(11)
    xs = np.linspace(-90, 90, args.submaps)
    subs = []
    for i, x in enumerate(xs):
        T = pose(scene, float(x), heading_deg=float(rng.uniform(-3, 3)))
        sub_pts, g = sample_mls(scene, T, seed=100 + i)
        subs.append((T, sub_pts, g, perturb(T, rng)))
    print(f"  submap size: median {int(np.median([len(s[1]) for s in subs]))} points (0.2 m voxels)")
    for k, p in variants.items():
        times, et, er, acc = [], [], [], []
        for T, sp, g, Ti in subs:
            r = register_submap(sp, Ti, targets[k], p, ground_mask=g)
            e = pose_error(r.T_map_anchor, T)
            times.append(r.time_s)
            et.append(e[0])
            er.append(e[1])
            acc.append(r.accepted)
        et_cm = 100 * np.array(et)
        print(f"  [{k:32s}] time median {np.median(times):.3f} s max {np.max(times):.3f} s | error median "
              f"{np.median(et_cm):.1f} cm max {et_cm.max():.1f} cm, rot median {np.median(er):.3f} deg | "
              f"accepted {sum(acc)}/{len(acc)}")

    print("== small_gicp vs Open3D generalized ICP (same pairs, levels, distances, ground levelling)")
    p = variants["facades (default)"]
    f = feats["facades (default)"]
    f_pts = f.points
    o3d_levels = []
    for voxel in p.voxel_schedule_m:
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(f_pts)).voxel_down_sample(voxel)
        o3d_levels.append(tgt)
    rows = []
    for T, sp, g, Ti in subs:
        r = register_submap(sp, Ti, targets["facades (default)"], p, ground_mask=g)
        T_o3d, t_o3d = _open3d_gicp(sp, g, Ti, o3d_levels, p, targets["facades (default)"])
        rows.append((r.time_s, pose_error(r.T_map_anchor, T)[0], t_o3d, pose_error(T_o3d, T)[0]))
    a = np.array(rows)
    print(f"  {'':12s} {'median time':>12s} {'median err':>11s} {'max err':>9s}")
    print(f"  {'small_gicp':12s} {np.median(a[:, 0]):10.3f} s {100 * np.median(a[:, 1]):8.1f} cm "
          f"{100 * a[:, 1].max():6.1f} cm")
    print(f"  {'open3d gicp':12s} {np.median(a[:, 2]):10.3f} s {100 * np.median(a[:, 3]):8.1f} cm "
          f"{100 * a[:, 3].max():6.1f} cm")

    if args.skip_area:
        return
    _streaming_area(args)


_TILE_M = 50.0  # the simulated ALS is stored as tiles of this side, read back like a tiled COPC


def _simulate_tiles(root: Path, side: float, spacing: float, margin: float) -> int:
    """Simulate the square area (plus margin) once, as .npy tiles under root; returns the point count.

    The 90 m wide street scene is repeated north to fill the square: each strip is rotated back into
    scene coordinates, so that strips meet without gaps and the area has the full density of
    ``spacing`` (1 / spacing^2 points per m^2 top-down).
    """
    big = make_city(seed=5, half_length_m=side / 2 + margin + 40)
    rows_y = 90.0
    lo, hi = -side / 2 - margin, side / 2 + margin
    n = 0
    for i, xa in enumerate(np.arange(lo, hi, _TILE_M)):
        xb = min(xa + _TILE_M, hi)
        strips_p, strips_c = [], []
        for k in range(int(np.floor(lo / rows_y)), int(np.ceil(hi / rows_y)) + 1):
            pp, cc = sample_als(big, spacing_m=spacing, x_range=(xa, xb), half_width_m=rows_y / 2,
                                seed=abs(k * 7919 + i * 31 + 100000))
            pp = pp @ big.R_map_scene  # map -> scene coordinates (row vectors)
            pp[:, 1] += k * rows_y
            strips_p.append(pp)
            strips_c.append(cc)
        p, c = np.concatenate(strips_p), np.concatenate(strips_c)
        keep = (p[:, 0] >= xa) & (p[:, 0] < xb) & (p[:, 1] >= lo) & (p[:, 1] < hi)
        p, c = p[keep], c[keep]
        j = np.floor((p[:, 1] - lo) / _TILE_M).astype(int)
        for jj in np.unique(j):
            m = j == jj
            np.save(root / f"p_{i}_{jj}.npy", p[m])
            np.save(root / f"c_{i}_{jj}.npy", c[m])
        n += len(p)
    return n


def _stream_child(root: str, side: float, spacing: float, margin: float, region_m: float, region_margin_m: float,
                  workers: int, queue: Any) -> None:
    """Streaming feature extraction over the tiles, in a fresh process so its peak RSS is its own."""
    import open3d  # noqa: F401  (imports out of the timing)
    import shapely.geometry  # noqa: F401

    lo = -side / 2 - margin
    read_s = [0.0]
    n_read = [0]

    def read_region(b: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        ps, cs = [], []
        for i in range(int((b[0] - lo) // _TILE_M), int((b[2] - lo) // _TILE_M) + 1):
            for j in range(int((b[1] - lo) // _TILE_M), int((b[3] - lo) // _TILE_M) + 1):
                f = Path(root) / f"p_{i}_{j}.npy"
                if f.exists():
                    p = np.load(f)
                    m = (p[:, 0] >= b[0]) & (p[:, 0] < b[2]) & (p[:, 1] >= b[1]) & (p[:, 1] < b[3])
                    ps.append(p[m])
                    cs.append(np.load(Path(root) / f"c_{i}_{j}.npy")[m])
        read_s[0] += time.perf_counter() - t0
        n_read[0] += sum(len(p) for p in ps)
        if not ps:
            return np.zeros((0, 3)), np.zeros(0, np.uint8)
        return np.concatenate(ps), np.concatenate(cs)

    params = RegistrationParams(region_size_m=region_m, region_margin_m=region_margin_m)
    t0, c0 = time.perf_counter(), time.process_time()
    n_out = 0
    for part in extract_als_features_streaming(read_region, (-side / 2, -side / 2, side / 2, side / 2),
                                               spacing_m=spacing, params=params, workers=workers):
        n_out += len(part)
    queue.put((time.perf_counter() - t0, time.process_time() - c0, read_s[0], n_read[0], n_out, _rss_gib()))


def _streaming_area(args: argparse.Namespace) -> None:
    """4. streaming features over a square area: wall and CPU seconds, per km^2, peak RSS of the streaming."""
    import multiprocessing as mp
    import tempfile

    side, spacing = args.area_m, args.spacing
    defaults = RegistrationParams()
    region_m = args.region_m if args.region_m else defaults.region_size_m
    margin_m = defaults.region_margin_m
    print(f"== streaming feature extraction: {side:.0f} m x {side:.0f} m at {spacing} m spacing, regions of "
          f"{region_m:.0f} m + {margin_m:.0f} m margin, {args.workers} worker(s)")
    with tempfile.TemporaryDirectory(prefix="agloc-bench-als-") as tmp:
        t0 = time.perf_counter()
        n = _simulate_tiles(Path(tmp), side, spacing, margin_m)
        print(f"  simulated {n:,} points as {_TILE_M:.0f} m tiles in {time.perf_counter() - t0:.0f} s (not timed below)")
        ctx = mp.get_context("spawn")
        for rep in range(args.repeats):
            q = ctx.Queue()
            proc = ctx.Process(target=_stream_child, args=(tmp, side, spacing, margin_m, region_m, margin_m,
                                                           args.workers, q))
            proc.start()
            wall, cpu, read_s, n_read, n_out, rss = q.get()
            proc.join()
            km2 = side**2 / 1e6
            print(f"  [{rep + 1}/{args.repeats}] {n_read:,} points read (margins included), {n_out:,} feature points "
                  f"out | wall {wall:.1f} s (reads {read_s:.1f} s), CPU {cpu:.1f} s | per km^2: wall "
                  f"{wall / km2:.0f} s, CPU {cpu / km2:.0f} s | peak RSS {rss:.2f} GiB")


if __name__ == "__main__":
    main()
