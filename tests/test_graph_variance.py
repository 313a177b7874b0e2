"""A-posteriori variance components of the solved graph (``processing.graph.variance_components``).

A synthetic chain of poses with odometry edges and ALS priors whose errors are drawn from known
Gaussians: where a group's errors are 3 times its model's sigma, Förstner's estimate of its variance
factor is about 9 and the other group's about 1; the group redundancies add up to the graph's; ``inflate``
never makes a group surer than its model, and a factor that every group shares scales the released
covariances by itself and leaves the solution where it was.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from agloc.config import GraphParams, ImuSensor
from agloc.graph.factor_graph import (
    AerialPrior,
    GraphInputs,
    RelativePose,
    _solve,
    group_redundancy,
    optimize,
)

PRIORS = 2
"""ALS priors on every keyframe (two registrations each): with fewer, a 3-times noisy odometry leaves the priors
little redundancy of their own and the two groups' factors trade off along a ridge (one prior on every
keyframe: 9.8 / 0.76 on one draw; on every other one: 8.2-9.1 for the odometry but 1.0-2.4 for the priors over
five draws), which is the estimator's own scatter there, not a fault of the fixed point."""

SIGMA_ROT, SIGMA_TRANS = 2e-3, 0.01
"""The noise models' 1-sigma of every odometry edge and ALS prior: rad per axis, m per axis."""

PLAIN = {"use_imu": False, "use_gnss": False, "use_loops": False, "odometry_noise": "increments",
         "aerial_noise": "independent", "aerial_information_scale": 1.0, "odometry_information_scale": 1.0,
         "odometry_rotation_information_scale": 1.0, "odometry_translation_information_scale": 1.0,
         "aerial_rotation_information_scale": 1.0}
"""Independent odometry increments and ALS priors with the information given: two groups whose models the test
sets exactly."""


def _noisy(T: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    """``T @ Exp(xi)``, xi (6,) GTSAM order [rot, trans] with sigmas ``scale`` times the models'."""
    xi = rng.normal(size=6) * scale * np.r_[np.full(3, SIGMA_ROT), np.full(3, SIGMA_TRANS)]
    return T @ gtsam.Pose3.Expmap(xi).matrix()


def _chain(K: int, odometry_scale: float, aerial_scale: float, seed: int = 7) -> GraphInputs:
    """K poses along a winding 1 m-step track; odometry between consecutive ones and ``PRIORS`` ALS priors on
    each, their errors ``odometry_scale`` / ``aerial_scale`` times the sigmas their information says."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0.0, 0.05, K))
    T = np.tile(np.eye(4), (K, 1, 1))
    for k in range(1, K):
        step = np.eye(4)
        step[:3, :3] = gtsam.Rot3.Ypr(yaw[k] - yaw[k - 1], rng.normal(0, 0.01), rng.normal(0, 0.01)).matrix()
        step[:3, 3] = [1.0, 0.0, 0.0]
        T[k] = T[k - 1] @ step
    info = np.diag(np.r_[np.full(3, SIGMA_ROT**-2), np.full(3, SIGMA_TRANS**-2)])
    odometry = [RelativePose(k, k + 1, _noisy(np.linalg.inv(T[k]) @ T[k + 1], rng, odometry_scale), info)
                for k in range(K - 1)]
    aerial = [AerialPrior(k, _noisy(T[k], rng, aerial_scale), info) for k in range(K) for _ in range(PRIORS)]
    init = np.stack([_noisy(t, rng, 3.0) for t in T])
    return GraphInputs(stamps=np.arange(K) * 0.5, T_map_lidar_init=init, odometry=odometry, loops=[], aerial=aerial,
                       gnss=None, imu=None, imu_params=ImuSensor(topic="/imu"))


def test_a_group_three_times_noisier_than_its_model_reads_about_nine() -> None:
    inputs = _chain(300, odometry_scale=3.0, aerial_scale=1.0)
    res = optimize(inputs, GraphParams(variance_components="scale", **PLAIN))
    v = res.variance
    assert v is not None and v.converged
    assert 7.5 < v.factors["odometry"] < 10.8, v.factors
    assert 0.8 < v.factors["aerial"] < 1.3, v.factors
    assert v.factors["gnss"] == v.factors["loop"] == v.factors["imu"] == 1.0  # absent groups stay at their model
    off = optimize(inputs, GraphParams(variance_components="off", **PLAIN))
    assert off.variance is None
    # the odometry's covariance grew ninefold: the keyframes between two priors are less sure
    assert np.median(res.sigma_position_m / off.sigma_position_m) > 1.1
    # variance_component_poses "model": the poses are the noise model's, only their covariances change
    np.testing.assert_array_equal(res.trajectory.poses, off.trajectory.poses)
    rew = optimize(inputs, GraphParams(variance_components="scale", variance_component_poses="reweighted", **PLAIN))
    assert rew.variance is not None and rew.variance.factors == pytest.approx(v.factors)
    assert np.abs(rew.trajectory.poses[:, :3, 3] - off.trajectory.poses[:, :3, 3]).max() > 1e-4
    # the same covariances either way (the two linearisation points differ by millimetres)
    np.testing.assert_allclose(rew.sigma_position_m, res.sigma_position_m, rtol=0.02)
    # no marginals to release (the ablation's solves): the model's poses, no estimate spent on them
    bare = optimize(inputs, GraphParams(variance_components="scale", compute_marginals=False, **PLAIN))
    assert bare.variance is None
    np.testing.assert_array_equal(bare.trajectory.poses, off.trajectory.poses)


def test_the_noisy_group_can_be_the_aerial_one() -> None:
    v = optimize(_chain(300, odometry_scale=1.0, aerial_scale=3.0), GraphParams(variance_components="inflate",
                                                                                  **PLAIN)).variance
    assert v is not None
    assert 7.0 < v.factors["aerial"] < 11.5, v.factors
    assert 1.0 <= v.factors["odometry"] < 1.25, v.factors


def test_inflate_never_makes_a_group_surer_than_its_model() -> None:
    inputs = _chain(300, odometry_scale=1.0 / 3.0, aerial_scale=1.0)
    scaled = optimize(inputs, GraphParams(variance_components="scale", **PLAIN)).variance
    assert scaled is not None
    # both ways: about 1/9 (0.19 on this draw: a group much surer than the priors around it has little
    # redundancy of its own, so its factor is the least sure of the estimates)
    assert 0.06 < scaled.factors["odometry"] < 0.3, scaled.factors
    inflated = optimize(inputs, GraphParams(variance_components="inflate", **PLAIN)).variance
    assert inflated is not None
    assert inflated.factors["odometry"] == 1.0 and inflated.estimates["odometry"] < 0.7  # held at the model
    assert inflated.factors["aerial"] >= 1.0


def test_a_shared_factor_scales_the_covariances_and_keeps_the_solution() -> None:
    inputs = _chain(300, odometry_scale=3.0, aerial_scale=3.0)
    off = optimize(inputs, GraphParams(variance_components="off", **PLAIN))
    res = optimize(inputs, GraphParams(variance_components="inflate", variance_component_poses="reweighted", **PLAIN))
    assert res.variance is not None and off.covariance is not None and res.covariance is not None
    f = res.variance.factors
    assert 7.5 < f["odometry"] < 10.8 and 7.5 < f["aerial"] < 10.8, f
    # equal factors leave the relative weights, hence the solution, and scale every covariance by them
    ratio = np.sqrt(f["odometry"] / f["aerial"])
    assert 0.85 < ratio < 1.18
    np.testing.assert_allclose(res.trajectory.poses[:, :3, 3], off.trajectory.poses[:, :3, 3], atol=2e-3)
    s = np.median(res.sigma_position_m / off.sigma_position_m)
    assert 2.6 < s < 3.4, s


def test_group_redundancies_add_up_to_the_graphs() -> None:
    """sum over groups of (rows - their share of the hat matrix' trace) = rows - unknowns, whatever the noise."""
    inputs = _chain(60, odometry_scale=2.0, aerial_scale=0.5, seed=3)
    _, graph, solution, meta = _solve(inputs, GraphParams(variance_components="off", **PLAIN))
    omega, red, rows = group_redundancy(graph, solution, meta["groups"])
    assert set(rows) == {"odometry", "aerial"}
    assert rows["odometry"] == 6 * 59 and rows["aerial"] == 6 * len(inputs.aerial)
    assert sum(red.values()) == pytest.approx(rows["odometry"] + rows["aerial"] - 6 * 60, abs=1e-6)
    assert 0 < red["aerial"] < rows["aerial"] and 0 < red["odometry"] < rows["odometry"]
    assert sum(omega.values()) == pytest.approx(2 * graph.error(solution), rel=1e-6)  # v'Pv of the whole graph
