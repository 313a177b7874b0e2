"""The graph's batched numerics against straightforward per-sample references (issue #30 item 3).

The IMU bridge between poses (``image_poses_at``'s ``scans_imu``, ``imu_poses_at``), the IMU's split into
keyframe intervals, ``scan_poses``, the variance components' joint covariances and ``radial_sigma``'s quantile
were rewritten for speed (one batched step per sample index instead of one Python step per sample); each must
give what the loop it replaced gave: the references here are those loops, run on small seeded cases with the
awkward parts a drive has (an IMU gap, an IMU ending before the last node, stamps on the nodes, stamps at an
epoch of 1.5e9 s where a sum of steps rounds).
"""

from __future__ import annotations

import subprocess
import sys

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from agloc.config import GraphParams, ImuSensor
from agloc.graph.factor_graph import (
    RADIAL_SHARE,
    GraphInputs,
    GraphResult,
    RelativePose,
    _imu_bridge,
    _imu_intervals,
    _joint_covariance,
    _midpoints,
    _so3_exp,
    _solve,
    image_poses_at,
    imu_poses_at,
    radial_sigma,
    scan_poses,
)
from agloc.sensors.data import ImuData
from agloc.trajectory import Trajectory, invert_T

EPOCH = 1.5e9
"""s: the stamps' offset, as a bag's (the bridge's step sums round there, and the batched one must round alike)."""


def _so3_exp_one(w: np.ndarray) -> np.ndarray:
    """The per-sample Rodrigues the bridge used."""
    th = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-9:
        return np.eye(3) + W
    return np.eye(3) + np.sin(th) / th * W + (1.0 - np.cos(th)) / th**2 * (W @ W)


def _intervals_reference(ts: np.ndarray, stamps: np.ndarray, max_gap_s: float,
                         only: np.ndarray | None = None) -> list[list[tuple[int, float]]]:
    """The interval split as a loop over samples (the former ``_imu_intervals``)."""
    n = len(ts)
    out: list[list[tuple[int, float]]] = []
    wanted = None if only is None else {int(k) for k in only}
    for k in range(len(stamps) - 1):
        ta, tb = stamps[k], stamps[k + 1]
        if (wanted is not None and k not in wanted) or n == 0 or ts[0] > ta + max_gap_s or ts[-1] < tb - max_gap_s:
            out.append([])
            continue
        i0 = max(int(np.searchsorted(ts, ta, side="right")) - 1, 0)
        i1 = int(np.searchsorted(ts, tb, side="left"))
        pieces: list[tuple[int, float]] = []
        ok = True
        for i in range(i0, min(i1, n)):
            s0 = max(ts[i], ta)
            s1 = min(ts[i + 1], tb) if i + 1 < n else tb
            if i + 1 < n and ts[i + 1] - ts[i] > max_gap_s and ts[i + 1] > ta and ts[i] < tb:
                ok = False
                break
            if s1 > s0:
                pieces.append((i, s1 - s0))
        covered = sum(dt for _, dt in pieces)
        out.append(pieces if ok and covered > (tb - ta) - max_gap_s else [])
    return out


def _bridge_reference(nodes: Trajectory, velocities: np.ndarray, biases: np.ndarray, inputs: GraphInputs,
                      q: np.ndarray) -> np.ndarray:
    """(N, 4, 4) the bridge as a loop over samples, one Rodrigues each (the former ``_imu_bridge``)."""
    assert inputs.imu is not None
    poses = nodes.interpolate(q).poses.copy()
    kf = nodes.stamps
    X = nodes.poses @ invert_T(inputs.T_imu_lidar)
    acc_mid, gyro_mid = _midpoints(inputs.imu.acc), _midpoints(inputs.imu.gyro)
    g = np.array([0.0, 0.0, -inputs.imu_params.gravity_m_s2])
    k_of = np.clip(np.searchsorted(kf, q, side="right") - 1, 0, len(kf) - 2)
    intervals = _intervals_reference(inputs.imu.stamps, kf, inputs.imu_params.max_gap_s, only=np.unique(k_of))
    for k in np.unique(k_of):
        pieces = intervals[int(k)]
        if not pieces:
            continue
        sel = np.flatnonzero(k_of == k)
        ta, tb = kf[k], kf[k + 1]
        targets = np.r_[q[sel], tb]
        order = np.argsort(targets, kind="stable")
        preds = np.tile(X[k], (len(targets), 1, 1))
        R, v, p = X[k, :3, :3].copy(), velocities[k].copy(), X[k, :3, 3].copy()
        n_done, t_cur = 0, ta
        for i, dt in pieces:
            a_w = R @ (acc_mid[i] - biases[k, :3]) + g
            w = gyro_mid[i] - biases[k, 3:]
            t_end = t_cur + dt
            last = i == pieces[-1][0]
            while n_done < len(order) and (targets[order[n_done]] <= t_end + 1e-12 or last):
                m = order[n_done]
                h = min(targets[m] - t_cur, dt) if not last else targets[m] - t_cur
                preds[m, :3, :3] = R @ _so3_exp_one(w * h)
                preds[m, :3, 3] = p + v * h + 0.5 * a_w * h * h
                n_done += 1
            p = p + v * dt + 0.5 * a_w * dt * dt
            v = v + a_w * dt
            R = R @ _so3_exp_one(w * dt)
            t_cur = t_end
        corr = gtsam.Pose3.Logmap(gtsam.Pose3(invert_T(preds[-1]) @ X[k + 1]))
        for m, n in enumerate(sel):
            poses[n] = preds[m] @ gtsam.Pose3.Expmap((q[n] - ta) / (tb - ta) * corr).matrix() @ inputs.T_imu_lidar
    return poses


def _random_pose(rng: np.random.Generator, scale_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = gtsam.Rot3.Expmap(rng.normal(0.0, 0.5, 3)).matrix()
    T[:3, 3] = rng.normal(0.0, scale_m, 3)
    return T


def _case(seed: int = 11) -> tuple[Trajectory, np.ndarray, np.ndarray, GraphInputs, np.ndarray]:
    """Nodes 0.05-0.3 s apart near a large epoch, a jittered 400 Hz IMU with a 0.1 s gap inside one interval,
    starting 0.02 s after the first node and ending 0.03 s before the last (both within ``max_gap_s``),
    random velocities and biases, and stamps anywhere in the span, on nodes and at the end."""
    rng = np.random.default_rng(seed)
    K = 14
    spacing = rng.uniform(0.05, 0.3, K - 1)
    spacing[6] = 0.3
    kf = EPOCH + np.cumsum(np.r_[0.0, spacing])
    poses = np.stack([_random_pose(rng, 20.0) for _ in range(K)])
    nodes = Trajectory(kf, poses, "lidar")
    ts = np.arange(kf[0] + 0.02, kf[-1] - 0.03, 0.0025) + rng.uniform(-3e-4, 3e-4, 1)
    ts = ts + np.r_[0.0, rng.uniform(-2e-4, 2e-4, len(ts) - 2), 0.0]
    mid = 0.5 * (kf[6] + kf[7])
    ts = ts[(ts < mid - 0.05) | (ts > mid + 0.05)]  # a 0.1 s gap inside interval 6
    imu = ImuData(ts, rng.normal([0.0, 0.0, 9.8], 0.7, (len(ts), 3)), rng.normal(0.0, 0.4, (len(ts), 3)))
    T_imu_lidar = _random_pose(rng, 0.5)
    inputs = GraphInputs(stamps=kf, T_map_lidar_init=poses, odometry=[], loops=[], aerial=[], gnss=None, imu=imu,
                         imu_params=ImuSensor(topic="/imu"), T_imu_lidar=T_imu_lidar)
    q = np.sort(np.r_[rng.uniform(kf[0], kf[-1], 60), kf[2], kf[5], kf[-1]])
    return nodes, rng.normal(0.0, 5.0, (K, 3)), rng.normal(0.0, 0.05, (K, 6)), inputs, q


def test_batched_rodrigues_matches_the_per_sample_one_and_gtsam() -> None:
    rng = np.random.default_rng(3)
    w = np.r_[rng.normal(0.0, 1.0, (50, 3)), rng.normal(0.0, 1e-10, (5, 3)), np.zeros((1, 3))]
    E = _so3_exp(w)
    assert E.shape == (56, 3, 3)
    for n in range(len(w)):
        np.testing.assert_allclose(E[n], _so3_exp_one(w[n]), rtol=0, atol=1e-15)
        np.testing.assert_allclose(E[n], gtsam.Rot3.Expmap(w[n]).matrix(), rtol=0, atol=1e-14)


@pytest.mark.parametrize("only", [None, np.array([0, 3, 6, 12, 40])])
def test_imu_intervals_match_the_sample_loop(only: np.ndarray | None) -> None:
    _, _, _, inputs, _ = _case()
    assert inputs.imu is not None
    got = _imu_intervals(inputs.imu, inputs.stamps, inputs.imu_params.max_gap_s, only=only)
    ref = _intervals_reference(inputs.imu.stamps, inputs.stamps, inputs.imu_params.max_gap_s, only=only)
    assert len(got) == len(ref) == len(inputs.stamps) - 1
    kept = {k for k, r in enumerate(ref) if r}  # the gap drops interval 6, ``only`` those not asked for (and 40)
    assert kept == ({0, 3, 12} if only is not None else set(range(13)) - {6})
    for (idx, dt), pieces in zip(got, ref, strict=True):
        assert idx.tolist() == [i for i, _ in pieces]
        assert dt.tolist() == [d for _, d in pieces]  # the same floats, not close ones


@pytest.mark.parametrize(("start", "kept"), [(0.0, True), (0.03, True), (0.05, None), (0.06, False)])
def test_imu_intervals_at_the_coverage_limit(start: float, kept: bool | None) -> None:
    """Samples from ``start`` s into a 0.2 s interval (the last one held to its end), ``max_gap_s`` 0.05: kept
    while they cover more than 0.15 s; at exactly 0.05 s the sum of the pieces decides, as in the loop."""
    ts = np.arange(start, 0.2, 0.0025)
    imu = ImuData(ts, np.zeros((len(ts), 3)), np.zeros((len(ts), 3)))
    stamps = np.array([0.0, 0.2])
    (idx, dt), = _imu_intervals(imu, stamps, 0.05)
    ref, = _intervals_reference(ts, stamps, 0.05)
    assert bool(len(idx)) is bool(ref)
    if kept is not None:
        assert bool(ref) is kept
    assert idx.tolist() == [i for i, _ in ref] and dt.tolist() == [d for _, d in ref]


def test_imu_bridge_matches_the_per_sample_integration() -> None:
    nodes, vel, bias, inputs, q = _case()
    got = _imu_bridge(nodes, vel, bias, inputs, q).poses
    ref = _bridge_reference(nodes, vel, bias, inputs, q)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)  # metres and rotation entries
    # the bridge did act: off SE(3) interpolation away from the nodes, on it at them and in the IMU gap
    lin = nodes.interpolate(q).poses
    in_gap = (q > nodes.stamps[6]) & (q < nodes.stamps[7])
    assert np.max(np.abs(got[~in_gap] - lin[~in_gap])) > 1e-3
    np.testing.assert_array_equal(got[in_gap], lin[in_gap])
    on_node = np.isin(q, nodes.stamps)
    np.testing.assert_allclose(got[on_node], nodes.poses[np.searchsorted(nodes.stamps, q[on_node])], atol=1e-9)


def test_imu_poses_and_scans_imu_image_poses_use_that_bridge() -> None:
    nodes, vel, bias, inputs, q = _case(seed=5)
    res = GraphResult(trajectory=nodes, sigma_position_m=np.zeros(len(nodes)), sigma_rotation_deg=np.zeros(len(nodes)),
                      velocities=vel, biases=bias, iterations=0, initial_error=0.0, final_error=0.0, time_s=0.0,
                      factor_counts={})
    np.testing.assert_allclose(imu_poses_at(res, inputs, q).poses, _bridge_reference(nodes, vel, bias, inputs, q),
                               rtol=0, atol=1e-12)
    # scans between the nodes: velocities interpolated, each scan the bias of its node
    scans = Trajectory(np.sort(np.r_[nodes.stamps, 0.5 * (nodes.stamps[1:] + nodes.stamps[:-1])]),
                       nodes.interpolate(np.sort(np.r_[nodes.stamps, 0.5 * (nodes.stamps[1:] + nodes.stamps[:-1])])).poses,
                       "lidar")
    got = image_poses_at(scans, q, result=res, inputs=inputs, method="scans_imu").poses
    k_of = np.clip(np.searchsorted(nodes.stamps, scans.stamps, side="right") - 1, 0, len(nodes) - 1)
    v_s = np.column_stack([np.interp(scans.stamps, nodes.stamps, vel[:, i]) for i in range(3)])
    np.testing.assert_allclose(got, _bridge_reference(scans, v_s, bias[k_of], inputs, q), rtol=0, atol=1e-12)


def test_scan_poses_match_the_per_scan_loop() -> None:
    rng = np.random.default_rng(8)
    K = 9
    kf = EPOCH + np.cumsum(np.r_[0.0, rng.uniform(0.2, 0.5, K - 1)])
    opt = Trajectory(kf, np.stack([_random_pose(rng, 30.0) for _ in range(K)]), "lidar")
    odo = Trajectory(kf, np.stack([_random_pose(rng, 30.0) for _ in range(K)]), "lidar")
    ts = np.sort(np.r_[kf, rng.uniform(kf[0] - 0.1, kf[-1] + 0.2, 40)])
    scans = Trajectory(ts, np.stack([_random_pose(rng, 30.0) for _ in range(len(ts))]), "lidar")
    got = scan_poses(opt, odo, scans).poses
    P, O = opt.poses, odo.poses
    k_of = np.clip(np.searchsorted(kf, ts + 1e-9, side="right") - 1, 0, K - 1)
    for n in range(len(ts)):
        k = int(k_of[n])
        ref = P[k] @ invert_T(O[k]) @ scans.poses[n]
        if k < K - 1 and ts[n] > kf[k]:
            D = invert_T(P[k] @ invert_T(O[k]) @ O[k + 1]) @ P[k + 1]
            f = min((ts[n] - kf[k]) / (kf[k + 1] - kf[k]), 1.0)
            ref = ref @ gtsam.Pose3.Expmap(f * gtsam.Pose3.Logmap(gtsam.Pose3(D))).matrix()
        np.testing.assert_allclose(got[n], ref, rtol=0, atol=1e-12)


def test_joint_covariance_reads_the_blocks_in_the_factors_key_order() -> None:
    """Read whole, the joint marginal is what reading it block by block gives, for keys of mixed size in an
    order that is not sorted (an IMU factor's X, V, X, V, B, B)."""
    rng = np.random.default_rng(2)
    nodes, _, _, inputs, _ = _case()
    K = len(nodes)
    edges = []
    for k in range(K - 1):
        T = invert_T(nodes.poses[k]) @ nodes.poses[k + 1]
        edges.append(RelativePose(k, k + 1, T, np.diag(rng.uniform(1e3, 1e5, 6))))
    inputs.odometry = edges
    inputs.T_map_lidar_init = nodes.poses
    inputs.T_imu_lidar = np.eye(4)
    _, graph, solution, meta = _solve(inputs, GraphParams(variance_components="off", compute_marginals=False,
                                                          use_gnss=False, use_aerial=False, use_loops=False))
    lin = graph.linearize(solution)
    marginals = gtsam.Marginals(lin, solution)
    seen = set()
    for i, g in enumerate(meta["groups"]):
        keys = list(lin.at(i).keys())
        if g not in ("imu", "odometry") or len(keys) in seen and len(keys) != 6:
            continue
        seen.add(len(keys))
        jm = marginals.jointMarginalCovariance(gtsam.KeyVector(keys))
        np.testing.assert_array_equal(_joint_covariance(marginals, keys),
                                      np.block([[jm.at(a, b) for b in keys] for a in keys]))
    assert 6 in seen and 2 in seen


def test_radial_sigma_quantile_is_scipy_stats_chi2() -> None:
    rng = np.random.default_rng(4)
    L = rng.normal(size=(200, 3, 3)) * rng.uniform(0.0, 2.0, (200, 1, 3))
    C = L @ np.swapaxes(L, 1, 2)
    lam = np.clip(np.linalg.eigvalsh(C), 0.0, None)
    s1, s2 = lam.sum(axis=1), (lam**2).sum(axis=1)
    ref = 0.5 * np.sqrt(s2 / s1 * chi2.ppf(RADIAL_SHARE, s1**2 / s2))
    np.testing.assert_array_equal(radial_sigma(C), ref)


def test_radial_sigma_leaves_scipy_stats_unimported() -> None:
    """Nothing else a build runs imports scipy.stats (1.1 s); the sigmas must not either."""
    code = ("import sys, numpy as np; from agloc.graph.factor_graph import radial_sigma; "
            "radial_sigma(np.eye(3)[None]); print('scipy.stats' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
