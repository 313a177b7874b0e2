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
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

import argparse
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from agloc.config import OdometryParams, SubmapParams  # noqa: E402
from agloc.odometry import OdometryResult, run_odometry  # noqa: E402
from agloc.submaps import build_submaps  # noqa: E402
from agloc.trajectory import Trajectory, invert_T  # noqa: E402

WINDOWS_M = (10.0, 25.0, 50.0, 75.0, 100.0)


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
    from agloc.geo import frame_from_config
    from agloc.ins import ins_trajectory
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--street-length-m", type=float, default=300.0)
    ap.add_argument("--city", type=Path, default=None, help="a synthetic city folder (agloc.synthetic output)")
    ap.add_argument("--synth-length-m", type=float, default=0.0, help="simulate a city of this length first")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        bench_street(a.street_length_m, Path(d))
    city = a.city
    if city is None and a.synth_length_m > 0:
        from agloc.synthetic import simulate

        city = Path(tempfile.mkdtemp(prefix="agloc_bench_city_"))
        simulate(city, length_m=a.synth_length_m, seed=0)
    if city is not None:
        bench_city(city)


if __name__ == "__main__":
    main()
