"""Pose graph speed and accuracy: LM scaling over 1k/5k/10k keyframes, linear solvers, 1 km accuracy.

Run: ``.venv/bin/python benchmarks/bench_graph.py [--sizes 1000 5000 10000] [--solvers]``.
The scenes come from ``tests/test_graph.py::make_scene`` (1 keyframe a metre, IMU 200 Hz, GNSS 2 Hz
with correlated multipath, outliers and an outage, odometry, ALS priors every 50 m, loops).
Prints figures; asserts nothing (speed targets are not test assertions).
"""

from __future__ import annotations

from agloc.runtime import configure_process

configure_process()  # one OpenBLAS thread, as agloc's command line sets (before numpy loads)

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_graph import make_scene  # noqa: E402

from agloc.bench.evaluation import evaluate  # noqa: E402
from agloc.config import GraphParams  # noqa: E402
from agloc.graph.factor_graph import _build, _lm_params, ablation, camera_trajectory, imu_poses_at, optimize  # noqa: E402


def _solve_only(inputs, params: GraphParams) -> tuple[float, int, float]:  # noqa: ANN001
    import gtsam

    graph, values, _, _ = _build(inputs, params)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, _lm_params(params))
    t0 = time.perf_counter()
    res = opt.optimize()
    return time.perf_counter() - t0, int(opt.iterations()), float(graph.error(res))


def scaling(sizes: list[int], solvers: bool) -> None:
    print(f"{'keyframes':>9} {'factors':>8} {'build s':>8} {'LM s':>7} {'iters':>5} {'marg s':>7} "
          f"{'pos mean m':>10} {'rot mean deg':>12}")
    for size in sizes:
        s = make_scene(seed=11, length_m=float(size))
        res = optimize(s.inputs, GraphParams())
        m = evaluate(res.trajectory, s.truth)
        n_f = sum(res.factor_counts.values())
        t = res.timings
        print(f"{len(s.inputs.stamps):>9} {n_f:>8} {t['build_s']:>8.2f} {t['solve_s']:>7.2f} {res.iterations:>5} "
              f"{t['marginals_s']:>7.2f} {m['position_error_m']['mean']:>10.4f} "
              f"{m['rotation_error_deg']['mean']:>12.4f}")
        if solvers and size == max(sizes):
            print(f"\nlinear solvers on {len(s.inputs.stamps)} keyframes (LM solve only, same graph):")
            for solver in ("multifrontal_cholesky", "multifrontal_qr", "sequential_cholesky", "cholmod"):
                for ordering in ("colamd", "metis"):
                    if solver == "cholmod" and ordering == "metis":
                        continue
                    p = GraphParams(linear_solver=solver, ordering=ordering, compute_marginals=False)
                    try:
                        dt, it, err = _solve_only(s.inputs, p)
                    except RuntimeError as exc:
                        print(f"  {solver:>22} {ordering:>6}: failed ({str(exc).splitlines()[0][:60]})")
                        continue
                    print(f"  {solver:>22} {ordering:>6}: {dt:6.2f} s, {it} iterations, final error {err:.1f}")
            print()


def accuracy_1km() -> None:
    s = make_scene(seed=5, length_m=1000.0)
    # checkpoints: ALS points 8 m beside every 50th keyframe, 3 m up (roof corners, poles)
    side = np.einsum("nij,j->ni", s.truth.poses[::50, :3, :3], np.array([0.0, 8.0, 3.0]))
    cps = s.truth.positions[::50] + side
    rows = ablation(s.inputs, GraphParams(), reference=s.truth, checkpoints=cps)
    print(f"1 km scene: {len(s.inputs.stamps)} keyframes; ablation (keyframe poses against the truth)")
    print(f"{'row':>10} {'pos mean':>9} {'pos max':>8} {'rot mean':>9} {'rot max':>8} {'cp avg':>7} "
          f"{'cp max':>7} {'RPE %':>6} {'s':>5}")
    for r in rows:
        m = r["metrics"]
        print(f"{r['name']:>10} {m['position_error_m']['mean']:>9.4f} {m['position_error_m']['max']:>8.4f} "
              f"{m['rotation_error_deg']['mean']:>9.4f} {m['rotation_error_deg']['max']:>8.4f} "
              f"{m['checkpoint_error_m']['avg']:>7.4f} {m['checkpoint_error_m']['max']:>7.4f} "
              f"{m['rpe_100m']['translation_pct']:>6.3f} {r['time_s']:>5.2f}")
    # image poses: 15 Hz camera stamps, transferred from the optimised keyframes (LiDAR frame poses)
    full = rows[-1]["result"]
    img = np.arange(full.trajectory.stamps[0], full.trajectory.stamps[-1], 1 / 15.0)
    truth = s.truth_dense.interpolate(img)
    for name, lidar in (("SE(3) interpolation", full.trajectory), ("IMU integration", imu_poses_at(full, s.inputs, img))):
        poses = camera_trajectory(lidar, img, np.eye(4))
        m = evaluate(poses, truth, checkpoints=cps)
        print(f"image poses by {name} ({len(img)} at 15 Hz): position mean {m['position_error_m']['mean']:.4f} m, "
              f"max {m['position_error_m']['max']:.4f} m; rotation mean {m['rotation_error_deg']['mean']:.4f} deg, "
              f"max {m['rotation_error_deg']['max']:.4f} deg; checkpoints avg {m['checkpoint_error_m']['avg']:.4f} m, "
              f"max {m['checkpoint_error_m']['max']:.4f} m")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000, 10000])
    ap.add_argument("--solvers", action="store_true", help="compare linear solvers at the largest size")
    ap.add_argument("--skip-accuracy", action="store_true")
    a = ap.parse_args()
    if not a.skip_accuracy:
        accuracy_1km()
        print()
    scaling(a.sizes, a.solvers)


if __name__ == "__main__":
    main()
