"""Odometry drift over submap lengths, odometry speed and submap build time.

A submap is rigid: the odometry drift inside it is not corrected by its ALS registration. This
script measures that drift against the truth for window lengths L, as

* ``end %``: error of the first-to-last keyframe motion over the window, % of L (classic drift);
* ``rigid``: largest position error of any keyframe of the window relative to the window's middle
  (anchor) keyframe, m — what a rigid submap anchored there carries into its registration; and the
  largest rotation error relative to the anchor, deg.

Scenes: the ray-cast test street of ``tests/_scene_frontend.py`` (always), and the synthetic city of
``agloc.synthetic`` (``--city DIR`` of a written city, or ``--synth-length-m`` to simulate one).

    .venv/bin/python benchmarks/bench_odometry.py [--street-length-m 300] [--city /tmp/x]

Against a peer (``--peer kiss-icp``, the ``bench`` extra): the city's sweeps are decoded once into
memory, then KISS-ICP and agloc's odometry run on the same sweeps one after the other in this
process, each timed alone (wall and CPU seconds, decoding not counted; the same number of threads
for both), and the drift of each per 50 m against the truth is printed beside its sweeps/s. Only the
city is run then (no street). ``--redeskew`` adds agloc's odometry with the re-deskew pass (a sweep
deskewed and registered a second time when its first estimate's twist differs from the prediction;
with the gyro covering the sweep, its velocity only) at wider thresholds and off, and off without the
IMU, on the same sweeps: how often it runs, what it costs, what it changes. The header prints the
OpenMP wait policy (``agloc.runtime``) and the load: on a shared machine both move the figures.

    .venv/bin/python benchmarks/bench_odometry.py --synth-length-m 300 --peer kiss-icp [--redeskew]

Measured (issue 19, README "Odometry against KISS-ICP"): agloc with the IMU 5.45x KISS-ICP's sweeps/s on
a 300 m urbannav city and 6.94x on a 200 m urbanloco one (RS-32, MEMS IMU), drift per 50 m 0.041 / 0.024
end % p95 against KISS-ICP's 6.13 / 2.20, on a shared 2-core machine at load 4-5.
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

# ruff: noqa: E402
import argparse
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from agloc.config import OdometryParams, SubmapParams  # noqa: E402
from agloc.frontend.odometry import OdometryResult, run_odometry  # noqa: E402
from agloc.frontend.submaps import build_submaps  # noqa: E402
from agloc.trajectory import Trajectory, invert_T  # noqa: E402

WINDOWS_M = (10.0, 25.0, 50.0, 75.0, 100.0)
R = TypeVar("R")


def drift_table(est: Trajectory, truth: Trajectory, windows: tuple[float, ...] = WINDOWS_M,
                step_m: float = 10.0) -> list[dict[str, float]]:
    """Per window length: median/p95/max of end-to-end % error, rigid-submap position and rotation error."""
    dist = truth.distances()
    rows = []
    for L in windows:
        end_pct, rigid_t, rigid_r = [], [], []
        s = 0.0
        while s + L <= dist[-1] + 1e-9:
            idx = np.flatnonzero((dist >= s) & (dist <= s + L))
            s += step_m
            if len(idx) < 3:
                continue
            a = idx[np.argmin(np.abs(dist[idx] - (s - step_m + L / 2)))]
            i, j = idx[0], idx[-1]
            E = invert_T(invert_T(truth.poses[i]) @ truth.poses[j]) @ (invert_T(est.poses[i]) @ est.poses[j])
            end_pct.append(100.0 * np.linalg.norm(E[:3, 3]) / max(dist[j] - dist[i], 1e-9))
            Te = invert_T(est.poses[a]) @ est.poses[idx]
            Tt = invert_T(truth.poses[a]) @ truth.poses[idx]
            rigid_t.append(float(np.linalg.norm(Te[:, :3, 3] - Tt[:, :3, 3], axis=1).max()))
            dR = np.einsum("nji,njk->nik", Tt[:, :3, :3], Te[:, :3, :3])
            rigid_r.append(float(np.degrees(Rotation.from_matrix(dR).magnitude()).max()))
        if not end_pct:
            continue
        rows.append({"L": L, "n": len(end_pct),
                     "end_med": float(np.median(end_pct)), "end_p95": float(np.percentile(end_pct, 95)),
                     "rigid_med": float(np.median(rigid_t)), "rigid_p95": float(np.percentile(rigid_t, 95)),
                     "rigid_max": float(np.max(rigid_t)), "rot_max": float(np.max(rigid_r))})
    return rows


def print_drift(title: str, rows: list[dict[str, float]]) -> None:
    print(f"\n{title}")
    print(f"{'L m':>6} {'windows':>7} {'end % med':>9} {'end % p95':>9} {'rigid m med':>11} {'rigid m p95':>11} "
          f"{'rigid m max':>11} {'rot deg max':>11}")
    for r in rows:
        print(f"{r['L']:6.0f} {r['n']:7d} {r['end_med']:9.3f} {r['end_p95']:9.3f} {r['rigid_med']:11.3f} "
              f"{r['rigid_p95']:11.3f} {r['rigid_max']:11.3f} {r['rot_max']:11.3f}")


def _timed_odometry(scans: Iterator, **kw: object) -> tuple[OdometryResult, float]:
    """Run and time the odometry; CPU seconds of this process and of its keyframe worker (children)
    go into ``stats["cpu_s"]`` and ``stats["worker_cpu_s"]`` (wall time alone misleads on a shared machine)."""
    import resource

    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    c, t = time.process_time(), time.perf_counter()
    res = run_odometry(scans, **kw)  # type: ignore[arg-type]
    wall = time.perf_counter() - t
    ch1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    res.stats["cpu_s"] = time.process_time() - c
    res.stats["worker_cpu_s"] = (ch1.ru_utime + ch1.ru_stime) - (ch.ru_utime + ch.ru_stime)
    return res, wall


def bench_street(length_m: float, keyframe_dir: Path) -> None:
    from _scene_frontend import Drive, SpinningLidar, make_street, offset_trajectory, scans, simulate_imu

    street = make_street(seed=5, x_range=(-60.0, length_m + 60.0), grade=0.06, grade_start_m=length_m / 3)
    drive = Drive(street, speed_m_s=10.0)
    lidar = SpinningLidar(columns=1024)
    n = int(length_m / drive.speed_m_s * lidar.rate_hz)
    T_il = np.eye(4)
    imu = simulate_imu(drive, -1.0, n / lidar.rate_hz + 1.0, T_il, gyro_noise=1e-3, seed=1)
    initial = offset_trajectory(drive.trajectory(np.arange(-1.0, n / lidar.rate_hz + 1.0, 0.05)), 3.0, 4.0, 3.0)
    # the scans are simulated once, outside the timing
    t = time.perf_counter()
    sweeps = list(scans(street, drive, n, lidar, seed=2))
    sim_s = time.perf_counter() - t
    pts = np.mean([len(s) for s in sweeps])
    print(f"\n== ray-cast street: {n} sweeps, {pts:.0f} points each (simulated in {sim_s:.1f} s)")
    for label, use_imu, kdir in [("imu, no clouds", True, None), ("no imu, no clouds", False, None),
                                 ("imu, keyframe clouds + ground", True, keyframe_dir)]:
        res, wall = _timed_odometry(iter(sweeps), imu=imu if use_imu else None, T_imu_lidar=T_il, initial=initial,
                                    params=OdometryParams(), keyframe_dir=kdir)
        print(f"odometry [{label}]: {res.stats['scans'] / wall:.1f} scans/s ({wall:.1f} s, registration "
              f"{res.stats['register_s']:.1f} s, CPU {res.stats['cpu_s']:.1f} s + keyframe worker "
              f"{res.stats['worker_cpu_s']:.1f} s), {res.stats['keyframes']} keyframes, "
              f"not converged {res.stats['not_converged']}")
        if kdir is None:
            print_drift(f"drift [{label}]", drift_table(res.keyframes, drive.trajectory(res.keyframes.stamps)))
        else:
            bench_submaps(res, keyframe_dir / "submaps")


def bench_submaps(res: OdometryResult, cache: Path) -> None:
    for L, ov in [(50.0, 10.0), (50.0, 25.0)]:
        params = SubmapParams(length_m=L, overlap_m=ov)
        t = time.perf_counter()
        subs = build_submaps(res, params, cache)
        cold = time.perf_counter() - t
        t = time.perf_counter()
        build_submaps(res, params, cache)
        warm = time.perf_counter() - t
        kf = np.mean([len(s.keyframes) for s in subs])
        print(f"submaps L={L:.0f} m overlap={ov:.0f} m: {len(subs)} submaps of {kf:.0f} keyframes, build "
              f"{cold / len(subs):.2f} s/submap cold, {warm / len(subs):.3f} s/submap cached")


def bench_city(city_dir: Path) -> None:
    from agloc.config import as_matrix, load_city
    from agloc.frontend.ins import ins_trajectory
    from agloc.geo import frame_from_config
    from agloc.io.rosbag import iter_scans, read_imu
    from agloc.io.span import parse_span_file

    cfg = load_city(city_dir / "city.yaml")
    seq = cfg.sequences[0]
    bag = cfg.resolve(seq.bag)
    span = seq.span_file or cfg.sensors.reference.span_file
    T_il = as_matrix(cfg.sensors.T_imu_lidar)
    frame = frame_from_config(cfg.enu_origin)
    imu = read_imu(bag, cfg.sensors.imu)
    initial = None
    if span:
        initial = ins_trajectory(parse_span_file(cfg.resolve(span)), frame).transformed(T_il, "lidar")
    # the 400 Hz IMU truth: interpolating the 10 Hz sweep-start truth to mid-sweep keyframe stamps
    # is off by up to 0.25 deg where a turn begins, more than the odometry's own error
    truth_file = city_dir / "truth" / seq.name / "T_map_imu.tum"
    print(f"\n== synthetic city {city_dir}, sequence {seq.name}")
    if not truth_file.is_file():
        print(f"no truth trajectory {truth_file}; drift not measured")
        return
    import yaml

    # evaluation only: the odometry above never saw the truth folder
    T_il_true = np.asarray(yaml.safe_load((city_dir / "truth" / "extrinsics.yaml").read_text())["T_imu_lidar"])
    truth = Trajectory.load_tum(truth_file, frame="imu").transformed(T_il_true, "lidar")
    with tempfile.TemporaryDirectory() as kdir:
        for label, use_imu, kd in [("imu, no clouds", True, None), ("no imu, no clouds", False, None),
                                   ("imu, keyframe clouds + ground", True, Path(kdir))]:
            res, wall = _timed_odometry(iter_scans(bag, cfg.sensors.lidar), imu=imu if use_imu else None,
                                        T_imu_lidar=T_il, initial=initial, params=OdometryParams(), keyframe_dir=kd)
            print(f"odometry [{label}]: {res.stats['scans'] / wall:.1f} scans/s incl. bag reading "
                  f"({res.stats['scans']} scans, {wall:.1f} s, CPU {res.stats['cpu_s']:.1f} s + keyframe worker "
                  f"{res.stats['worker_cpu_s']:.1f} s), {res.stats['keyframes']} keyframes, "
                  f"not converged {res.stats['not_converged']}")
            if kd is None:
                keep = (res.keyframes.stamps >= truth.stamps[0]) & (res.keyframes.stamps <= truth.stamps[-1])
                est = Trajectory(res.keyframes.stamps[keep], res.keyframes.poses[keep])
                print_drift(f"drift [synthetic city, {label}]", drift_table(est, truth.interpolate(est.stamps)))
            else:
                bench_submaps(res, kd / "submaps")


def _city_truth(city_dir: Path, sequence: str) -> Trajectory | None:
    """The true ``T_map_lidar`` from the 400 Hz IMU truth and the true extrinsics (the 10 Hz
    sweep-start truth, interpolated to other stamps, is off by up to 0.25 deg where a turn begins);
    None when the city has no truth folder. Evaluation only: no odometry sees it."""
    import yaml

    truth_file = city_dir / "truth" / sequence / "T_map_imu.tum"
    if not truth_file.is_file():
        return None
    T_il_true = np.asarray(yaml.safe_load((city_dir / "truth" / "extrinsics.yaml").read_text())["T_imu_lidar"])
    return Trajectory.load_tum(truth_file, frame="imu").transformed(T_il_true, "lidar")


def _drift_50(stamps: np.ndarray, poses: np.ndarray, truth: Trajectory) -> dict[str, float]:
    """The 50 m row of ``drift_table`` for poses (N, 4, 4) at stamps (N,) (inside the truth's span)."""
    keep = (stamps >= truth.stamps[0]) & (stamps <= truth.stamps[-1])
    est = Trajectory(stamps[keep], poses[keep])
    rows = drift_table(est, truth.interpolate(est.stamps), windows=(50.0,))
    if not rows:
        raise SystemExit(f"the drive is shorter than 50 m ({truth.distances()[-1]:.0f} m): no drift per 50 m")
    return rows[0]


def _kiss_icp(sweeps: list, lidar_min_m: float, lidar_max_m: float, threads: int) -> tuple[np.ndarray, np.ndarray]:
    """KISS-ICP (its defaults: voxel max_range/100, adaptive threshold, constant-velocity deskew) over
    decoded sweeps; its poses (N, 4, 4) ``T_first_lidar`` and their stamps (N,): KISS-ICP deskews to
    the sweep's last point (1.3; checked on a three-point sweep), so each pose is at that point's time."""
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError:
        raise SystemExit("--peer kiss-icp needs the bench extra: pip install -e '.[bench]'") from None
    from kiss_icp.config.parser import load_config

    base = load_config(None)  # fills voxel_size from max_range, as KISS-ICP's own pipeline does
    cfg = KISSConfig(data=base.data.model_copy(update={"min_range": lidar_min_m, "max_range": lidar_max_m}),
                     mapping=base.mapping.model_copy(update={"voxel_size": lidar_max_m / 100.0}),
                     registration=base.registration.model_copy(update={"max_num_threads": threads}),
                     adaptive_threshold=base.adaptive_threshold)
    odo = KissICP(cfg)
    poses = np.empty((len(sweeps), 4, 4))
    stamps = np.empty(len(sweeps))
    for k, s in enumerate(sweeps):
        t = np.asarray(s.time_offset, dtype=np.float64)
        odo.register_frame(np.asarray(s.points_lidar, dtype=np.float64), t)
        poses[k] = odo.last_pose
        stamps[k] = float(s.stamp) + (float(t.max()) if len(t) else 0.0)
    return poses, stamps


def _timed(fn: Callable[..., R], *args: Any, **kw: Any) -> tuple[R, float, float]:
    """fn's result, its wall seconds and this process's CPU seconds."""
    c, t = time.process_time(), time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t, time.process_time() - c


def bench_peer(city_dir: Path, peer: str, redeskew: bool) -> None:
    """agloc's odometry and a peer's on the same decoded sweeps, one after the other (see the module doc)."""
    import agloc.frontend.odometry as odometry_module
    from agloc.config import as_matrix, load_city
    from agloc.frontend.ins import ins_trajectory
    from agloc.geo import frame_from_config
    from agloc.io.rosbag import iter_scans, read_imu
    from agloc.io.span import parse_span_file

    cfg = load_city(city_dir / "city.yaml")
    seq = cfg.sequences[0]
    bag = cfg.resolve(seq.bag)
    truth = _city_truth(city_dir, seq.name)
    if truth is None:
        raise SystemExit(f"{city_dir}: no truth/{seq.name}/T_map_imu.tum; the peer comparison needs the truth")
    T_il = as_matrix(cfg.sensors.T_imu_lidar)
    imu = read_imu(bag, cfg.sensors.imu)
    span = seq.span_file or cfg.sensors.reference.span_file
    initial = (ins_trajectory(parse_span_file(cfg.resolve(span)), frame_from_config(cfg.enu_origin))
               .transformed(T_il, "lidar") if span else None)
    t = time.perf_counter()
    sweeps = list(iter_scans(bag, cfg.sensors.lidar))  # decoded once; neither odometry pays for it
    decode_s = time.perf_counter() - t
    params = OdometryParams()
    pts = float(np.mean([len(s) for s in sweeps]))
    import os

    print(f"\n== {peer} vs agloc on {city_dir} / {seq.name}: {len(sweeps)} sweeps of {pts:.0f} points, "
          f"{truth.distances()[-1]:.0f} m (decoded once in {decode_s:.1f} s, not timed); "
          f"{params.num_threads} threads each; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')} "
          f"(agloc.runtime; small_gicp's OpenMP, KISS-ICP's TBB does not read it); load {os.getloadavg()[0]:.1f}")

    rows: list[tuple[str, float, float, dict[str, float], str]] = []
    (kp, ks), wall, cpu = _timed(_kiss_icp, sweeps, cfg.sensors.lidar.min_range_m,
                                 cfg.sensors.lidar.max_range_m, params.num_threads)
    rows.append((peer, wall, cpu, _drift_50(ks, kp, truth), "no IMU"))

    def agloc_run(label: str, use_imu: bool, rad_s: float, m_s: float) -> OdometryResult:
        saved = odometry_module._REDESKEW_RAD_S, odometry_module._REDESKEW_M_S
        odometry_module._REDESKEW_RAD_S, odometry_module._REDESKEW_M_S = rad_s, m_s
        try:
            res, wall, cpu = _timed(run_odometry, iter(sweeps), imu=imu if use_imu else None,
                                    T_imu_lidar=T_il, initial=initial, params=params, keyframe_dir=None)
        finally:
            odometry_module._REDESKEW_RAD_S, odometry_module._REDESKEW_M_S = saved
        assert res.scans is not None
        rows.append((label, wall, cpu, _drift_50(res.scans.stamps, res.scans.poses, truth),
                     f"re-deskewed {res.stats['redeskewed']}/{res.stats['scans']}, "
                     f"not converged {res.stats['not_converged']}"))
        return res

    rad0, ms0 = odometry_module._REDESKEW_RAD_S, odometry_module._REDESKEW_M_S
    agloc_run("agloc (IMU)", True, rad0, ms0)
    agloc_run("agloc (no IMU)", False, rad0, ms0)
    if redeskew:
        for f in (2.0, 4.0):
            agloc_run(f"agloc (IMU), re-deskew at {f:.0f}x", True, f * rad0, f * ms0)
        agloc_run("agloc (IMU), re-deskew off", True, np.inf, np.inf)
        agloc_run("agloc (no IMU), re-deskew off", False, np.inf, np.inf)

    n = len(sweeps)
    print(f"{'odometry':<32} {'sweeps/s':>8} {'CPU s':>7} {'x peer':>6} {'end % med':>9} {'end % p95':>9} "
          f"{'rigid m p95':>11} {'rot deg max':>11}  notes")
    for label, wall, cpu, d, note in rows:
        print(f"{label:<32} {n / wall:8.1f} {cpu:7.1f} {rows[0][1] / wall:6.2f} {d['end_med']:9.3f} "
              f"{d['end_p95']:9.3f} {d['rigid_p95']:11.3f} {d['rot_max']:11.3f}  {note}")
    print(f"agloc (IMU) / {peer} sweeps/s = {rows[0][1] / rows[1][1]:.2f} (wall), "
          f"{rows[0][2] / rows[1][2]:.2f} (CPU); drift over 50 m windows (end %: first-to-last motion error, "
          "rigid: largest error about the window's middle)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--street-length-m", type=float, default=300.0)
    ap.add_argument("--city", type=Path, default=None, help="a synthetic city folder (agloc.synthetic output)")
    ap.add_argument("--synth-length-m", type=float, default=0.0, help="simulate a city of this length first")
    ap.add_argument("--peer", choices=["kiss-icp"], default=None,
                    help="compare with a peer odometry on the city's sweeps (needs --city or --synth-length-m)")
    ap.add_argument("--redeskew", action="store_true",
                    help="with --peer: also agloc with the re-deskew pass at wider thresholds and off")
    a = ap.parse_args()
    if a.peer is None:
        with tempfile.TemporaryDirectory() as d:
            bench_street(a.street_length_m, Path(d))
    elif a.city is None and a.synth_length_m <= 0:
        ap.error("--peer needs a city: --city DIR or --synth-length-m M")
    city = a.city
    if city is None and a.synth_length_m > 0:
        from agloc.synthetic import simulate

        city = Path(tempfile.mkdtemp(prefix="agloc_bench_city_"))
        simulate(city, length_m=a.synth_length_m, seed=0)
    if city is not None:
        if a.peer is not None:
            bench_peer(city, a.peer, a.redeskew)
        else:
            bench_city(city)


if __name__ == "__main__":
    main()
